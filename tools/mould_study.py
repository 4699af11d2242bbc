"""The casting mould of designed cushions (``warpmask mould``): pieces, checks and time.

    python tools/bench.py mould --design default=out/default face1=out/design_results/face1_paper_initial
    python tools/bench.py mould --render      # docs/benchmarks.md from docs/bench/mould_*.json

Each ``LABEL=DIR`` is a folder written by ``warpmask design`` (its ``design.json``).  For each,
the mould is built and every check run (:func:`warpmask.mould.report.mould_summary`) at the
default settings, timed on this machine; the pieces' volumes, the volume balance, every piece's
release and the largest blocked facets and undercut are recorded in
``docs/bench/mould_cpu_manifold3d-<version>.json`` (``--out``; one file per manifold3d version,
since the checks must give the same verdict on every supported one), and ``--render`` writes
``docs/bench/section_mould.md`` and assembles ``docs/benchmarks.md``.  Units: mm, mm^2, mm^3, s.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from tools.common import BENCH, REPO_ROOT, assemble_benchmarks, public_path, run_header, study_parser, write_json


def measure(label: str, folder: Path) -> dict:
    """Build and check the mould of the design in ``folder``: one row."""
    from warpmask.io.design_file import load_design_dir
    from warpmask.mould.build import build_mould
    from warpmask.mould.report import mould_summary

    design = load_design_dir(folder)
    start = time.perf_counter()
    mould = build_mould(design)
    built = time.perf_counter()
    summary = mould_summary(mould)
    done = time.perf_counter()
    pieces = summary["pieces"]
    volume = {p["name"]: p["volume_mm3"] for p in pieces}
    return {
        "label": label,
        "design": public_path(str(folder)),
        "block_mm": summary["block"]["size_mm"],
        "pieces": len(pieces),
        "core_mm3": volume["core"],
        "plug_mm3": volume["plug"],
        "ring_mm3": sum(v for k, v in volume.items() if k.startswith(("key_", "corner_"))),
        "left_mm3": volume["left"],
        "right_mm3": volume["right"],
        "balance_relative_error": summary["balance"]["relative_error"],
        "largest_overlap_mm3": max(summary["balance"]["overlaps_mm3"].values()),
        "releases": sorted({p["release"]["status"] for p in pieces}),
        "largest_blocked_mm2": max(max(p["release"]["blocked_area_mm2"], p["release"]["met_area_mm2"]) for p in pieces),
        "largest_undercut_mm3": max(p["release"]["undercut_volume_mm3"] for p in pieces),
        "valid": summary["valid"],
        "build_s": built - start,
        "checks_s": done - built,
    }


def render(bench: Path = BENCH) -> None:
    """``docs/bench/section_mould.md`` from every ``docs/bench/mould_*.json``, then docs/benchmarks.md."""
    lines = [
        "## Casting mould (`tools/mould_study.py`)",
        "",
        "`warpmask mould` at its default settings: 12 pieces (core, plug, 4 keys, 4 corners, two halves), every",
        "check of `mould.json`; time to build the pieces and to run the checks.",
        "",
    ]
    for path in sorted(bench.glob("mould_*.json")):
        data = json.loads(path.read_text())
        h = data["header"]
        m = h["machine"]
        lines += [
            f"### manifold3d {h.get('manifold3d', 'unrecorded')}; {m['cpu_model']}, {m['usable_cpus']} usable CPUs",
            "",
            f"- `{path.relative_to(REPO_ROOT)}`: `{h['command']}`; {h['date']}; code {h['provenance']}; Python "
            f"{m['python']}, Warp {m['warp']}",
            "",
            "| design | block [mm] | core / plug / ring / left / right [cm³] | balance error | releases | largest "
            "blocked facets [mm²] | largest undercut [mm³] | valid | build [s] | checks [s] |",
            "| --- | --- | --- | ---: | --- | ---: | ---: | --- | ---: | ---: |",
        ]
        for r in data["rows"]:
            volumes = " / ".join(
                f"{r[k] / 1e3:.1f}" for k in ("core_mm3", "plug_mm3", "ring_mm3", "left_mm3", "right_mm3")
            )
            lines.append(
                f"| {r['label']} | {' × '.join(f'{s:.0f}' for s in r['block_mm'])} | {volumes} | "
                f"{r['balance_relative_error']:.1e} | {', '.join(r['releases'])} | "
                f"{r['largest_blocked_mm2']:.2f} | {r['largest_undercut_mm3']:.2f} | {r['valid']} | {r['build_s']:.0f} "
                f"| {r['checks_s']:.0f} |"
            )
        lines.append("")
    (bench / "section_mould.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument(
        "--design", nargs="+", default=[], metavar="LABEL=DIR", help="folders written by `warpmask design`"
    )
    parser.add_argument("--out", default=None)
    parser.add_argument(
        "--render", action="store_true", help="only write docs/benchmarks.md from docs/bench/mould_*.json"
    )
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    pairs = [item.split("=", 1) for item in args.design]
    if not pairs or any(len(p) != 2 for p in pairs):
        parser.error("give --design LABEL=DIR ...")
    from importlib.metadata import version as installed

    version = installed("manifold3d")
    header = run_header(device="cpu", manifold3d=version)
    out = Path(args.out or BENCH / f"mould_cpu_manifold3d-{version}.json")
    rows = []
    for label, folder in pairs:
        rows.append(measure(label, Path(folder)))
        print(json.dumps(rows[-1]), flush=True)
        write_json(out, {"header": header, "rows": rows})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
