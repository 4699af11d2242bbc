"""Hertz contact study of the fit: mesh refinement, block size and Poisson's ratio.

    python tools/bench.py hertz --out docs/hertz.md

A rigid sphere (R = 10 mm) is pressed 0.4 mm into an elastic block whose bottom is fixed; the
total contact force and the contact radius are compared with Hertz's half-space solution
F = 4/3 E/(1 - nu^2) R^(1/2) d^(3/2), a = (R d)^(1/2).  Writes a markdown table and a JSON
beside it (``header``: the run's command, commit, date, device and Warp version; ``cases``).  The cases are those of
tests/test_hertz.py plus nu = 0.49, where linear tets lock (are too stiff) on coarse meshes; the
analytic reference is :mod:`tools.hertz`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import warp as wp

from tools.common import run_header, run_lines, study_parser, write_json, write_text
from tools.hertz import hertz_case


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", required=True)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--from-json", default=None, help="render the markdown from a JSON this script wrote")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text())
        header, cases = saved["header"], saved["cases"]
    else:
        header, cases = run_header(args.device), []
        for poisson in (0.3, 0.49):
            for cells, size in ((8, 20.0), (16, 20.0), (24, 20.0), (32, 20.0), (36, 30.0)):
                c = hertz_case(cells, size=size, poisson=poisson, device=args.device)
                c["force_ratio"] = c["force_N"] / c["hertz_force_N"]
                c["radius_ratio"] = c["contact_radius_mm"] / c["hertz_radius_mm"]
                cases.append(c)
                print(json.dumps(c))
    lines = [
        "# Hertz contact: a rigid sphere on an elastic block",
        "",
        *run_lines(header, True),
        f"- Warp {header['machine']['warp']}. R = 10 mm, approach 0.4 mm, E = 1.11 MPa, w_c = 100 N/mm; block "
        "[-s, s]^2 x [0, s] with its bottom fixed, graded toward the contact.",
        "",
        "| nu | cells | block s [mm] | tets | status | F / F_Hertz | a / a_Hertz | solve [s] |",
        "|---:|---:|---:|---:|---|---:|---:|---:|",
    ]
    for c in cases:
        lines.append(
            f"| {c['poisson']} | {c['cells']} | {c['size_mm']:.0f} | {c['tets']} | {c['status']} | "
            f"{c['force_ratio']:.3f} | "
            f"{c['radius_ratio']:.3f} | {c['time_s']:.2f} |"
        )
    by = {(c["poisson"], c["cells"], c["size_mm"]): c for c in cases}
    lines += [
        "",
        "Half-space limit (a finite block is stiffer by about 4 a / s; extrapolated from s = 20 and 30 mm):",
        "",
    ]
    for poisson in (0.3, 0.49):
        a, b = by[(poisson, 24, 20.0)], by[(poisson, 36, 30.0)]
        limit = (b["force_ratio"] * 30.0 - a["force_ratio"] * 20.0) / 10.0
        lines.append(f"- nu = {poisson}: F / F_Hertz -> {limit:.3f}")
    fine = {p: by[(p, 32, 20.0)]["force_ratio"] for p in (0.3, 0.49)}
    coarse = {p: by[(p, 8, 20.0)]["force_ratio"] for p in (0.3, 0.49)}
    lines += [
        "",
        f"Reading: on the finest 20 mm block the force is {fine[0.3]:.2f} x Hertz at nu = 0.3 and {fine[0.49]:.2f} x "
        "at",
        f"nu = 0.49 (coarsest mesh: {coarse[0.3]:.2f} x and {coarse[0.49]:.2f} x). The excess at nu = 0.3 is mostly "
        "the finite",
        "block (it shrinks with the block size); at nu = 0.49 linear tets also lock (are too stiff when nearly",
        "incompressible) and the force falls only slowly with refinement, so coarse cushion meshes over-predict",
        "contact forces in absolute terms.",
    ]
    out = Path(args.out)
    if not args.from_json:
        write_json(out.with_suffix(".json"), {"header": header, "cases": cases})
    write_text(out, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
