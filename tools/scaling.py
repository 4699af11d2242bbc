"""Fit and design time against the tet count (n_u x n_t x n_h), on one device.

    python tools/bench.py scaling --device cpu           # docs/bench/scaling_cpu.json
    python tools/bench.py scaling --device cuda:0        # docs/bench/scaling_cuda0.json
    python tools/bench.py scaling --device cpu --preconditioner block-jacobi --design-limit 0
    python tools/bench.py scaling --render               # docs/bench/section_scaling.md (+ PNG)

The default scene's cushion is meshed at every resolution of ``--sizes`` (1,000 to 50,000
tets; tets = 5 (n_u - 1) n_t (n_h - 1)).  At each:
* the fit: the tolerance solve (relative residual 1e-6) from rest, the median of ``--repeat``
  runs after a warm-up, with its Newton and PCG iterations and the time per PCG iteration;
* the design: ``--steps`` optimisation steps of the library's default design (adjoint
  gradients), after the set-up (the design map and its initial equilibrium): the set-up time
  and the time per step, each step being one or more evaluations (solve + adjoint).
Each size's row is written as soon as it is measured (a run cut short keeps what it has); a
size whose design exceeds ``--design-limit`` tets is left out of the design part.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from tools.common import BENCH, REPO_ROOT, assemble_benchmarks, run_header, study_parser, write_json

SIZES = {  # tets: (n_u, n_t, n_h)
    1000: (5, 50, 2),
    2500: (11, 50, 2),
    5000: (11, 100, 2),
    10000: (11, 100, 3),
    20000: (21, 200, 2),
    50000: (21, 250, 3),
}


def measure_size(scene, device: str, resolution, repeat: int, steps: int, design: bool, preconditioner: str) -> dict:
    import numpy as np
    import warp as wp

    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.design.settings import design_settings
    from warpmask.sim.solver import Preconditioner, SolverQuasiStatic

    scene = replace(scene, resolution=resolution)
    setup = setup_scene(scene, device=device)
    model = setup.model
    settings = solver_settings(scene.solver, preconditioner=Preconditioner(preconditioner))
    solver = SolverQuasiStatic(model, settings)
    state, report = solver.solve(model.state())  # warm-up (and the iteration counts)
    times = []
    for _ in range(repeat):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        solver.solve(model.state())
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    fit_s = float(np.median(times))
    row = {
        "n_u": resolution.n_u,
        "n_t": resolution.n_t,
        "n_h": resolution.n_h,
        "tets": model.tet_count,
        "nodes": model.node_count,
        "fit": {
            "time_s": fit_s,
            "status": report.status[0].value,
            "relative_residual": float(report.relative_residual[0]),
            "max_penetration_mm": float(report.max_penetration[0]),
            "newton_iterations": report.newton_iterations,
            "cg_iterations": report.cg_iterations,
            "ms_per_cg_iteration": 1e3 * fit_s / max(report.cg_iterations, 1),
        },
    }
    if design:
        result = run_design(setup, design_settings(scene.design, steps=steps), settings)
        history = result.optimiser.history
        row["design"] = {
            "steps": len(history) - 1,
            "setup_s": result.setup_seconds,
            "seconds_per_step": (result.seconds - result.setup_seconds) / max(len(history) - 1, 1),
            "evaluations": result.optimiser.evaluations,
            "E_leak_change": float(result.final.terms[0]["E_leak"] / result.initial.terms[0]["E_leak"] - 1.0),
        }
    return row


def render(bench: Path = BENCH) -> None:
    """docs/bench/section_scaling.md and docs/bench/scaling.png from every scaling_*.json."""
    runs = [json.loads(p.read_text()) | {"path": p} for p in sorted(bench.glob("scaling_*.json"))]
    lines = [
        "## Scaling with the tet count (`tools/scaling.py`)",
        "",
        "The default scene's cushion meshed from 1,000 to 50,000 tets. Fit: the tolerance solve from rest",
        "(relative residual 1e-6), median of repeats. Design: the set-up (design map, initial equilibrium)",
        "and the time per optimisation step of the default design (adjoint gradients).",
        "",
    ]
    for run in runs:
        h = run["header"]
        lines += [
            f"### {h['device_name']}, {h.get('preconditioner', 'slice')} preconditioner",
            "",
            f"- `{run['path'].relative_to(REPO_ROOT)}`: `{h['command']}`; {h['date']}; code {h['provenance']}",
            "",
        ]
        lines += [
            "| tets | n_u x n_t x n_h | fit [s] | Newton / PCG | ms / PCG iteration | fit status | design set-up [s] | "
            "s / design step |",
            "| ---: | :---: | ---: | ---: | ---: | :--- | ---: | ---: |",
        ]
        for r in run["rows"]:
            f, d = r["fit"], r.get("design")
            design = f"{d['setup_s']:.2f} | {d['seconds_per_step']:.2f}" if d else "- | -"
            lines.append(
                f"| {r['tets']} | {r['n_u']} x {r['n_t']} x {r['n_h']} | {f['time_s']:.3f} | {f['newton_iterations']} "
                f"/ {f['cg_iterations']} "
                f"| {f['ms_per_cg_iteration']:.3f} | {f['status']} | {design} |"
            )
        rows = run["rows"]
        if len(rows) >= 2:
            a, b = rows[0], rows[-1]
            growth = (b["fit"]["ms_per_cg_iteration"] / a["fit"]["ms_per_cg_iteration"]) / (b["tets"] / a["tets"])
            lines += [
                "",
                f"From {a['tets']} to {b['tets']} tets ({b['tets'] / a['tets']:.0f}x), the cost of a PCG iteration "
                f"grows {b['fit']['ms_per_cg_iteration'] / a['fit']['ms_per_cg_iteration']:.1f}x ({growth:.2f} of "
                "linear) and the PCG iterations of a fit "
                f"{b['fit']['cg_iterations'] / a['fit']['cg_iterations']:.1f}x.",
            ]
        lines.append("")
    if _plot(runs, bench / "scaling.png"):
        lines += ["![fit time and time per PCG iteration against tets](bench/scaling.png)", ""]
    (bench / "section_scaling.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def _plot(runs: list, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for run in runs:
        tets = [r["tets"] for r in run["rows"]]
        name = f"{run['header']['device_name']}, {run['header'].get('preconditioner', 'slice')}"
        axes[0].loglog(tets, [r["fit"]["time_s"] for r in run["rows"]], "o-", label=f"fit, {name}")
        design = [(r["tets"], r["design"]["seconds_per_step"]) for r in run["rows"] if r.get("design")]
        if design:
            axes[0].loglog(*zip(*design), "s--", label=f"design step, {name}")
        axes[1].loglog(tets, [r["fit"]["ms_per_cg_iteration"] for r in run["rows"]], "o-", label=name)
    for ax, ylabel in zip(axes, ["time [s]", "time per PCG iteration [ms]"]):
        ax.set_xlabel("tets")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scene", default="default")
    parser.add_argument("--sizes", type=int, nargs="+", default=sorted(SIZES), choices=sorted(SIZES))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--steps", type=int, default=3, help="design steps measured per size")
    parser.add_argument("--design-limit", type=int, default=50000, help="largest tet count whose design is measured")
    parser.add_argument("--preconditioner", default="auto", choices=["auto", "band", "block-jacobi"])
    parser.add_argument("--out", default=None)
    parser.add_argument("--render", action="store_true", help="only write the section from docs/bench/scaling_*.json")
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    import warp as wp

    from warpmask.geometry.sweep import ShellResolution
    from warpmask.io.scene import load_scene

    wp.config.quiet = True
    wp.init()
    header = run_header(args.device, steps=args.steps, preconditioner=args.preconditioner)
    suffix = "" if args.preconditioner == "auto" else f"_{args.preconditioner}"
    out = Path(args.out or BENCH / f"scaling_{args.device.replace(':', '')}{suffix}.json")
    scene = load_scene(args.scene)
    rows = []
    for tets in args.sizes:
        row = measure_size(
            scene,
            args.device,
            ShellResolution(**dict(zip(("n_u", "n_t", "n_h"), SIZES[tets]))),
            args.repeat,
            args.steps,
            tets <= args.design_limit,
            args.preconditioner,
        )
        rows.append(row)
        print(json.dumps(row), flush=True)
        write_json(out, {"header": header, "rows": rows})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
