"""The contact grid's samples: exact near the skin only (the library's default) against exact everywhere.

    python tools/bench.py skin-grid [--scenes NAME ...] [--faces STEM ...] [--fine-spacings 0.5]
                                    [--repeat 2] [--design-steps 30] [--design-repeat 2] [--out FILE.json]
    python tools/bench.py skin-grid --render     # docs/bench/section_skin_grid.md from the JSON

Each case (the shipped scenes, then faces of $WARPMASK_DATA/faces with the full-face template, then
the first scene on the finer grids of ``--fine-spacings``) is set up once; then the solver is built
with its grid sampled afresh (the kept samples of :mod:`warpmask.sim.skin_samples` emptied first),
once with the default ``grid_exact_distance`` and once with ``inf`` (exact samples everywhere), in
alternation, ``--repeat`` times each (the least time of each is kept), and each solver fits the
cushion from rest.  Recorded: the set-up
times and their ratio, the samples and the share that differ, the exact distance the solver chose
(it doubles until it reaches below the deepest rest node), and whether the two equilibria are the
same to the bit (else the largest node distance [mm]) with their residuals.  For the first case a
whole ``warpmask design`` (``--design-steps``, the scene's placement search on) runs with each
too, in alternation ``--design-repeat`` times (the least time of each): its time and whether the
designs agree.  The load averages at the start and the end are in the header (the machine may be
shared).  Writes ``docs/bench/skin_grid_cpu.json``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tools.common import (
    BENCH,
    assemble_benchmarks,
    case_scene,
    load_average,
    measure_cases,
    result_section_head,
    run_header,
    study_parser,
    write_json,
)

SHARED_FACES = ("ict_mean_neutral", "ict_id03_neutral", "niosh_medium_face")


def _solver(setup, settings):
    from warpmask.sim import skin_samples
    from warpmask.sim.solver import SolverQuasiStatic

    skin_samples._GRIDS.clear()  # a fresh sampling, as a new process's first solver on the face
    start = time.perf_counter()
    solver = SolverQuasiStatic(setup.model, settings)
    return solver, time.perf_counter() - start


def fit_case(label: str, face: bool, device: str, repeat: int, spacing: float | None = None) -> dict:
    """The set-up and fit of one case, banded against exact; on a grid of ``spacing`` [mm] where
    given (else the scene's)."""
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene

    scene = case_scene(label, face)
    setup = setup_scene(scene, device=device)
    banded = solver_settings(scene.solver)
    if spacing is not None:
        banded = replace(banded, grid_spacing=spacing)
    exact = replace(banded, grid_exact_distance=math.inf)
    times = {"banded": [], "exact": []}
    for _ in range(repeat):
        for kind, settings in (("banded", banded), ("exact", exact)):
            solver, seconds = _solver(setup, settings)
            times[kind].append(seconds)
    out = {
        "case": label,
        "grid_spacing_mm": banded.grid_spacing,
        "setup_banded_s": min(times["banded"]),
        "setup_exact_s": min(times["exact"]),
    }
    fits = {}
    for kind, settings in (("banded", banded), ("exact", exact)):
        solver, _ = _solver(setup, settings)
        start = time.perf_counter()
        state, report = solver.solve(setup.model.state())
        fits[kind] = (state.positions.numpy(), report, solver.contact, time.perf_counter() - start)
    (x, rb, cb, tb), (x_exact, re, ce, te) = fits["banded"], fits["exact"]
    grid, grid_exact = (c.as_solved(0)["contact_grid"] for c in (cb, ce))
    out.update(
        {
            "setup_ratio": out["setup_exact_s"] / out["setup_banded_s"],
            "exact_distance_mm": cb.exact_distances[0],
            "exact_band_mm": float(cb.as_solved(0)["contact_grid_exact_mm"]),
            "samples": int(grid.size),
            "samples_differing": float(np.mean(grid != grid_exact)),
            "fit_banded_s": tb,
            "fit_exact_s": te,
            "equilibria_identical": bool(np.array_equal(x, x_exact)),
            "largest_node_distance_mm": float(np.linalg.norm(x - x_exact, axis=-1).max()),
            "residual_banded": float(rb.relative_residual[0]),
            "residual_exact": float(re.relative_residual[0]),
            "status_banded": rb.status[0].value,
            "status_exact": re.status[0].value,
        }
    )
    return out


def design_case(label: str, device: str, steps: int, repeat: int) -> dict:
    from warpmask.commands.choose_placement import placement_for
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.design.settings import design_settings
    from warpmask.sim import skin_samples

    scene = case_scene(label, False)
    out = {"case": label, "steps": steps, "repeat": repeat}
    results, times = {}, {"banded": [], "exact": []}
    for _ in range(repeat):
        for kind, exact_distance in (("banded", None), ("exact", math.inf)):
            skin_samples._GRIDS.clear()
            settings = solver_settings(scene.solver)
            if exact_distance is not None:
                settings = replace(settings, grid_exact_distance=exact_distance)
            start = time.perf_counter()
            setup = setup_scene(scene, device=device)
            result = run_design(
                setup, design_settings(scene.design, steps=steps), settings, placement=placement_for(scene, None)
            )
            times[kind].append(time.perf_counter() - start)
            results[kind] = result
    out["design_banded_s"], out["design_exact_s"] = min(times["banded"]), min(times["exact"])
    a, b = results["banded"], results["exact"]
    out.update(
        {
            "design_ratio": out["design_exact_s"] / out["design_banded_s"],
            "designs_identical": bool(np.array_equal(a.optimiser.z, b.optimiser.z)),
            "E_leak_banded": float(a.final.terms[0]["E_leak"]),
            "E_leak_exact": float(b.final.terms[0]["E_leak"]),
            "E_comf_banded": float(a.final.terms[0]["E_comf"]),
            "E_comf_exact": float(b.final.terms[0]["E_comf"]),
        }
    )
    return out


def render(bench: Path = BENCH) -> None:
    lines = [
        "## The contact grid's samples (`tools/skin_grid_speed.py`)",
        "",
        "The solver's set-up samples the face's signed distance on its contact grid, the largest part of",
        "the set-up on the CPU. Exact near the skin only (the default: within the exact distance plus the",
        "tricubic stencil's reach, the rest interpolated from coarser exact samples, `warpmask.sim.skin_samples`)",
        "against exact everywhere (`grid_exact_distance = inf`), both in the same run; the fits from each.",
        "",
    ]
    for path in sorted(bench.glob("skin_grid_*.json")):
        data = json.loads(path.read_text())
        lines += [
            *result_section_head(path, data["header"]),
            "| case | grid [mm] | samples | exact within [mm] | set-up exact [s] | banded [s] | x faster "
            "| samples differing | equilibria | residual |",
            "| :--- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | :--- | ---: |",
        ]
        for r in data["fits"]:
            if "error" in r:
                lines.append(f"| {r['case']} | failed: {r['error']} | | | | | | | | |")
                continue
            same = "identical" if r["equilibria_identical"] else f"differ by {r['largest_node_distance_mm']:.1e} mm"
            lines.append(
                f"| {r['case']} | {r['grid_spacing_mm']:g} | {r['samples']:,} | {r['exact_band_mm']:.1f} "
                f"| {r['setup_exact_s']:.2f} | {r['setup_banded_s']:.2f} | {r['setup_ratio']:.1f} "
                f"| {100 * r['samples_differing']:.0f} % "
                f"| {same} | {r['residual_banded']:.1e} |"
            )
        for d in data.get("designs", []):
            same = "identical designs" if d["designs_identical"] else "designs differ"
            lines += [
                "",
                f"A whole design of `{d['case']}` ({d['steps']} steps, placement search on, set-up included): "
                f"{d['design_exact_s']:.1f} s with exact samples everywhere, {d['design_banded_s']:.1f} s banded "
                f"({d['design_ratio']:.2f}x); {same} (E_leak {d['E_leak_banded']:.4g} against "
                f"{d['E_leak_exact']:.4g}, E_comf {d['E_comf_banded']:.4g} against {d['E_comf_exact']:.4g}).",
            ]
        lines.append("")
    (bench / "section_skin_grid.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scenes", nargs="*", default=["default", "face1_paper_generic", "face1_paper_initial"])
    parser.add_argument("--faces", nargs="*", default=list(SHARED_FACES), help="stems of $WARPMASK_DATA/faces/*.ply")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument(
        "--fine-spacings", type=float, nargs="*", default=[0.5], help="grid spacings [mm] of the first scene too"
    )
    parser.add_argument("--design-steps", type=int, default=30, help="0: no design")
    parser.add_argument("--design-repeat", type=int, default=2)
    parser.add_argument("--out", default=None)
    parser.add_argument("--render", action="store_true", help="only write the section from docs/bench/skin_grid_*.json")
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    import warp as wp

    wp.config.quiet = True
    wp.init()
    out = Path(args.out or BENCH / f"skin_grid_{args.device.replace(':', '')}.json")
    data = {"header": run_header(args.device, repeat=args.repeat, load_start=load_average()), "fits": [], "designs": []}
    cases = [*((s, False, None) for s in args.scenes), *((f, True, None) for f in args.faces)]
    cases += [(args.scenes[0], False, h) for h in args.fine_spacings if args.scenes]
    measure_cases(out, data, cases, lambda label, face, h: fit_case(label, face, args.device, args.repeat, h))
    if args.design_steps > 0 and args.scenes:
        data["designs"].append(design_case(args.scenes[0], args.device, args.design_steps, args.design_repeat))
        print(json.dumps(data["designs"][-1]), flush=True)
    data["header"]["load_end"] = load_average()
    write_json(out, data)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
