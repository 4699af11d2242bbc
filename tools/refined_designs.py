"""Does a design's result hold under refinement?  Each case's start and designed cushion, re-fitted
from rest on the default shell and on a refined one.

    WARPMASK_DATA=/path/to/data python tools/bench.py refined --runs out/design_results \\
        --out docs/results_refined.md

Cases: those of ``tools/design_results.py`` (the shipped scenes, then every shared face with the
full-face template) whose ``--runs`` folder holds a ``design.json`` of ``warpmask design``.  For
each, the design's start (``initial_design``: the placed template, after the size and placement
search where the run had one) and its result (``design``) are meshed at the scene's resolution and
at ``--resolution`` (default 21 x 100 x 3: the surface spacing halved and two elements through the
wall, 8x the tets), fitted together from rest at the scene's frame (the paper's protocol: equal
displacement; the scene's solver settings, tissue layer where it has one) and measured.  A case
whose design run ended with the cushion moved or resized is judged on that same placement, for
both cushions.

The table gives, per resolution, the change from start to design of the paper's E_leak and E_comf
(their absolute values fall with the node count, their ratio between two cushions at one
resolution need not), of the refinement-converging seal variation and RMS pressure
(:mod:`warpmask.sim.resolved_measures`) and of the total force, and whether the design still
lowers E_leak and E_comf at the refined resolution.

Writes the markdown ``--out`` and a JSON beside it (same stem), rewritten after every case.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from tools.common import SHIPPED, list_cases, public_path, run_header, run_lines, study_parser, write_json, write_text

MEASURES = (  # key of a fit's measures, label
    ("E_leak", "E_leak"),
    ("E_comf", "E_comf"),
    ("seal_variation", "seal variation"),
    ("rms_pressure_MPa", "RMS pressure"),
    ("total_force_N", "total force"),
)


def case_scene(case: dict):
    from warpmask.io.scene import load_scene, scene_from_mapping

    return load_scene(case["scene"]) if "scene" in case else scene_from_mapping(case["mapping"])


def measure_pair(scene, placement, designs: list, resolution, device: str) -> list:
    """The measures of ``designs`` (start, result) fitted together from rest at ``resolution``,
    each weighted over the scene's expressions (:func:`warpmask.commands.compare.evaluate_candidates`)."""
    from warpmask.commands.compare import Candidate, evaluate_candidates
    from warpmask.commands.fit import solver_settings

    candidates = [Candidate(label=k, design=d, source="design.json") for k, d in zip(("start", "designed"), designs)]
    results, topology = evaluate_candidates(
        placement,
        candidates,
        solver_settings(scene.solver),
        resolution=resolution,
        material=scene.material,
        device=device,
        tissue=scene.tissue,
    )
    rows = []
    for r in results:
        if not r.terms:
            raise ValueError(f"the {r.candidate.label} cushion: {r.candidate.error}")
        rows.append(
            {
                "tets": int(topology.tet_count),
                "status": ", ".join(sorted({s["status"] for s in r.solves})),
                "relative_residual": max(s["relative_residual"] for s in r.solves),
                **{k: r.terms[k] for k in ("E_leak", "E_comf", "seal_variation", "rms_pressure_MPa", "total_force_N")},
            }
        )
    return rows


def run_case(case: dict, runs: Path, resolution, device: str) -> dict:
    from warpmask.commands.placement import place_scene
    from warpmask.geometry.cushion import CushionDesign

    row = {"label": case["label"]}
    path = runs / case["label"] / "design.json"
    if "missing" in case or not path.is_file():
        return {**row, "status": "skipped", "error": case.get("missing", f"no {path.name} in {path.parent}")}
    try:
        data = json.loads(path.read_text())
        designs = [CushionDesign.from_mapping(data[key]) for key in ("initial_design", "design")]
        scene = case_scene(case)
        placement = place_scene(scene, device=device)
        row["placement"] = (data.get("placement") or {}).get("size")
        row["levels"] = {}
        for name, res in (("default", scene.resolution), ("refined", resolution)):
            start, designed = measure_pair(scene, placement, designs, res, device)
            row["levels"][name] = {"resolution": [res.n_u, res.n_t, res.n_h], "start": start, "designed": designed}
        row["status"] = "done"
    except Exception as exc:  # noqa: BLE001 - one case's failure is recorded, the study goes on
        row.update(status="error", error=f"{type(exc).__name__}: {exc}")
    return row


def change(level: dict, key: str):
    a, b = level["start"].get(key), level["designed"].get(key)
    return None if a in (None, 0) or b is None else b / a - 1.0


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:+.0f} %"


def write_report(rows: list, out: Path, header: dict, finished: bool) -> None:
    write_json(out.with_suffix(".json"), {"header": header, "finished": finished, "cases": rows})
    res = header["resolution"]
    lines = [
        "# Design results under refinement",
        "",
        *run_lines(header, finished),
        f"- designs: the `design.json` files of `{header['runs']}`; generated by `tools/refined_designs.py`"
        " (its docstring defines every column)",
        "",
        "Each case's start (the placed template) and design, fitted together from rest at the scene's frame on the"
        f" default shell (11 x 50 x 2, 2,500 tets) and on a refined one ({res[0]} x {res[1]} x {res[2]}). Each cell:"
        " the design's change against the start at that resolution, default → refined. **holds**: the design"
        " still lowers both E_leak and E_comf on the refined shell.",
        "",
        "| case | size | " + " | ".join(f"{label} change" for _, label in MEASURES) + " | holds | status |",
        "|---" * (len(MEASURES) + 4) + "|",
    ]
    held = 0
    done = 0
    for r in rows:
        if r["status"] != "done":
            lines.append(f"| {r['label']} | | " + " | " * len(MEASURES) + f" | {r.get('error', r['status'])} |")
            continue
        d, f = r["levels"]["default"], r["levels"]["refined"]
        cells = [f"{_pct(change(d, k))} → {_pct(change(f, k))}" for k, _ in MEASURES]
        ok = all((change(f, k) or 0.0) < 0.0 for k in ("E_leak", "E_comf"))
        done += 1
        held += ok
        status = "; ".join(sorted({x["status"] for lv in (d, f) for x in (lv["start"], lv["designed"])}))
        lines.append(
            f"| {r['label']} | {r.get('placement') or '–'} | "
            + " | ".join(cells)
            + f" | {'yes' if ok else 'no'} | {status} |"
        )
    lines += ["", f"The design still lowers both E_leak and E_comf on the refined shell in {held} of {done} cases.", ""]
    write_text(out, "\n".join(lines))


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from warpmask.geometry.sweep import ShellResolution

    parser = study_parser(__doc__, prog)
    parser.add_argument("--runs", type=Path, required=True, help="a tools/design_results.py --runs folder")
    parser.add_argument("--out", type=Path, default=Path("docs/results_refined.md"))
    parser.add_argument("--resolution", nargs=3, type=int, default=[21, 100, 3], metavar=("N_U", "N_T", "N_H"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--only", nargs="*", default=None, help="labels of the cases to run")
    args = parser.parse_args(argv)
    data = Path(os.environ["WARPMASK_DATA"]) if os.environ.get("WARPMASK_DATA") else None
    faces = data / "faces" if data and (data / "faces").is_dir() else None
    cases = list_cases(faces, data, SHIPPED)
    if args.only:
        cases = [c for c in cases if c["label"] in args.only]
    resolution = ShellResolution(n_u=args.resolution[0], n_t=args.resolution[1], n_h=args.resolution[2])
    header = run_header(args.device, resolution=args.resolution, runs=public_path(str(args.runs)))
    rows = []
    for case in cases:
        rows.append(run_case(case, args.runs, resolution, args.device))
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "levels"}), flush=True)
        write_report(rows, args.out, header, finished=False)
    write_report(rows, args.out, header, finished=True)
    print(public_path(str(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
