"""A solve from rest with the contact-weight ladder (the library's default) against the direct solve.

    python tools/bench.py ladder [--scenes NAME ...] [--faces STEM ...] [--repeat 2]
                                 [--design-steps 30] [--design-repeat 2] [--out FILE.json]
    python tools/bench.py ladder --render     # docs/bench/section_ladder.md from the JSON

Each case (the shipped scenes, then every face of $WARPMASK_DATA/faces with the full-face template,
or the ``--faces`` given) is set up once and fitted from rest to the scene's tolerance by one
solver with ``ladder`` on (:mod:`warpmask.sim.ladder`) and one with it off, in alternation,
``--repeat`` times each after a first solve that captures the graphs (the least time of each is
kept).  Recorded: the Newton steps and times, the status, relative residual and energy [N mm] of
each equilibrium, and the largest distance between the two [mm]: below 1e-3 mm the two reach the
same equilibrium (the solve's tolerance moves a node by far less), above it another one, and the
energies say which is lower.  For the first scene a whole ``warpmask design`` (``--design-steps``,
its placement search on: every step is checked from rest) runs with each, in alternation
``--design-repeat`` times: its time and result.  Writes ``docs/bench/ladder_cpu.json``.
"""

from __future__ import annotations

import json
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

SAME = 1e-3  # [mm] two equilibria this close are the same one


def fit_case(label: str, face: bool, device: str, repeat: int) -> dict:
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.sim.solver import SolverQuasiStatic

    setup = setup_scene(case_scene(label, face), device=device)
    settings = solver_settings(setup.scene.solver)
    solvers = {
        kind: SolverQuasiStatic(setup.model, replace(settings, ladder=kind == "ladder"))
        for kind in ("ladder", "direct")
    }
    results = {kind: solver.solve(setup.model.state()) for kind, solver in solvers.items()}  # captures the graphs
    times = {kind: [] for kind in solvers}
    for _ in range(repeat):
        for kind, solver in solvers.items():
            start = time.perf_counter()
            results[kind] = solver.solve(setup.model.state())
            times[kind].append(time.perf_counter() - start)
    out = {"case": label}
    for kind, (state, report) in results.items():
        out[kind] = {
            "newton_iterations": report.newton_iterations,
            "time_s": min(times[kind]),
            "status": report.status[0].value,
            "relative_residual": float(report.relative_residual[0]),
            "energy_Nmm": float(report.energy[0]),
            "climbed": report.ladder,
        }
    x, x_direct = (results[kind][0].positions.numpy() for kind in ("ladder", "direct"))
    distance = float(np.linalg.norm(x - x_direct, axis=-1).max())
    out.update(
        {
            "largest_node_distance_mm": distance,
            "same_equilibrium": distance < SAME,
            "newton_ratio": out["direct"]["newton_iterations"] / max(out["ladder"]["newton_iterations"], 1),
            "time_ratio": out["direct"]["time_s"] / out["ladder"]["time_s"],
        }
    )
    return out


def design_case(label: str, device: str, steps: int, repeat: int) -> dict:
    from warpmask.commands.choose_placement import placement_for
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.design.settings import design_settings

    scene = case_scene(label, False)
    out = {"case": label, "steps": steps, "repeat": repeat}
    times = {"ladder": [], "direct": []}
    for _ in range(repeat):
        for kind in times:
            start = time.perf_counter()
            setup = setup_scene(scene, device=device)
            settings = replace(solver_settings(scene.solver), ladder=kind == "ladder")
            result = run_design(
                setup, design_settings(scene.design, steps=steps), settings, placement=placement_for(scene, None)
            )
            times[kind].append(time.perf_counter() - start)
            out[kind] = {
                "time_s": min(times[kind]),
                "steps": len(result.optimiser.history) - 1,
                "E_leak": float(result.final.terms[0]["E_leak"]),
                "E_comf": float(result.final.terms[0]["E_comf"]),
                "E_leak_initial": float(result.initial.terms[0]["E_leak"]),
                "E_comf_initial": float(result.initial.terms[0]["E_comf"]),
            }
    out["time_ratio"] = out["direct"]["time_s"] / out["ladder"]["time_s"]
    return out


def render(bench: Path = BENCH) -> None:
    lines = [
        "## A solve from rest: the contact-weight ladder (`tools/ladder_study.py`)",
        "",
        "Each case fitted from rest with the ladder (the default: the contact weights at 1/30, 1/10 and 1/3",
        "of their own, each level to a relative residual of 0.3, then the full weights to the tolerance,",
        "`warpmask.sim.ladder`) and directly at the full weights, both in the same run. Equilibria: the same",
        "where no node is 1e-3 mm apart; else the energies say which the ladder found.",
        "",
    ]
    for path in sorted(bench.glob("ladder_*.json")):
        data = json.loads(path.read_text())
        lines += [
            *result_section_head(path, data["header"]),
            "| case | Newton direct | ladder | fit direct [s] | ladder [s] | x faster | equilibrium | energy direct "
            "/ ladder [N mm] | status |",
            "| :--- | ---: | ---: | ---: | ---: | ---: | :--- | ---: | :--- |",
        ]
        fits = [r for r in data["fits"] if "error" not in r]
        for r in data["fits"]:
            if "error" in r:
                lines.append(f"| {r['case']} | failed: {r['error']} | | | | | | | |")
                continue
            a, b = r["direct"], r["ladder"]
            same = "same" if r["same_equilibrium"] else f"another ({r['largest_node_distance_mm']:.2g} mm)"
            lines.append(
                f"| {r['case']} | {a['newton_iterations']} | {b['newton_iterations']} | {a['time_s']:.3f} "
                f"| {b['time_s']:.3f} | {r['time_ratio']:.2f} | {same} | {a['energy_Nmm']:.6g} / {b['energy_Nmm']:.6g} "
                f"| {a['status']} / {b['status']} |"
            )
        if fits:
            other = [r for r in fits if not r["same_equilibrium"]]
            lower = sum(r["ladder"]["energy_Nmm"] < r["direct"]["energy_Nmm"] for r in other)
            newton = {kind: np.median([r[kind]["newton_iterations"] for r in fits]) for kind in ("direct", "ladder")}
            lines += [
                "",
                f"Over {len(fits)} cases: median Newton steps {newton['direct']:g} direct, {newton['ladder']:g} with "
                "the ladder; median time "
                f"ratio {np.median([r['time_ratio'] for r in fits]):.2f}x; the same equilibrium in "
                f"{len(fits) - len(other)}, another in {len(other)} (of lower energy in {lower}).",
            ]
        for d in data.get("designs", []):
            a, b = d["direct"], d["ladder"]
            lines += [
                "",
                f"A whole design of `{d['case']}` ({d['steps']} steps at most, placement search on, every step checked "
                f"from rest, set-up included): {a['time_s']:.1f} s direct, {b['time_s']:.1f} s with the ladder "
                f"({d['time_ratio']:.2f}x); E_leak {a['E_leak_initial']:.4g} -> {a['E_leak']:.4g} direct, "
                f"{b['E_leak_initial']:.4g} -> {b['E_leak']:.4g} with the ladder; E_comf {a['E_comf_initial']:.4g} -> "
                f"{a['E_comf']:.4g} and {b['E_comf_initial']:.4g} -> {b['E_comf']:.4g}.",
            ]
        lines.append("")
    (bench / "section_ladder.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scenes", nargs="*", default=["default", "face1_paper_generic", "face1_paper_initial"])
    parser.add_argument("--faces", nargs="*", default=None, help="stems of $WARPMASK_DATA/faces/*.ply (default: all)")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--design-steps", type=int, default=30, help="0: no design")
    parser.add_argument("--design-repeat", type=int, default=2)
    parser.add_argument("--out", default=None)
    parser.add_argument("--render", action="store_true", help="only write the section from docs/bench/ladder_*.json")
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    import warp as wp

    from warpmask.io.paths import data_root

    wp.config.quiet = True
    wp.init()
    faces = args.faces
    if faces is None:
        root = data_root()
        faces = [] if root is None else sorted(p.stem for p in (root / "faces").glob("*.ply"))
    out = Path(args.out or BENCH / f"ladder_{args.device.replace(':', '')}.json")
    data = {"header": run_header(args.device, repeat=args.repeat, load_start=load_average()), "fits": [], "designs": []}
    cases = [*((s, False) for s in args.scenes), *((f, True) for f in faces)]
    measure_cases(out, data, cases, lambda label, face: fit_case(label, face, args.device, args.repeat))
    if args.design_steps > 0 and args.scenes:
        data["designs"].append(design_case(args.scenes[0], args.device, args.design_steps, args.design_repeat))
        print(json.dumps(data["designs"][-1]), flush=True)
    data["header"]["load_end"] = load_average()
    write_json(out, data)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
