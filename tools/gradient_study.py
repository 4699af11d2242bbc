"""Gradients of the design objective: adjoint against tape, error against iterations, time, memory.

    python tools/bench.py gradients --out docs/gradients.md [--device cpu] [--scene default]

On one scene (default: the shipped ``default`` scene, 2,500 tets; its solver settings, the
``[solver]`` table over the library defaults, with the iterations set below) at a design point
away from the start (z = 0.2 N(0, 1), fixed seed, so every objective term is active):

* adjoint: dE/dz at an equilibrium solved to a relative residual of 1e-10, checked against
  central differences of the objective along random directions (each difference re-solves the
  equilibrium); its time and the adjoint solve's residual;
* tape: the gradient of the fixed-iteration solve (warm-started from the initial design's
  equilibrium), for a range of iteration counts (``--tape-iterations``: ``N`` for N Newton steps
  solved exactly by the band's factor, ``NxC`` for N steps of C block-Jacobi PCG iterations): its
  error against the adjoint gradient (what a truncated unrolled solve costs in accuracy), its
  consistency with central differences of the same truncated map, the truncated solve's residual,
  the time of one recorded evaluation with its backward pass, and the memory the tape holds (the
  bytes of the arrays the recorded solve allocated, gradients included).

Writes ``--out`` (markdown) and a JSON beside it; every number is measured by the run.

    python tools/bench.py gradients --render

writes the gradients section of ``docs/benchmarks.md`` (``docs/bench/section_gradients.md``,
with ``docs/bench/gradients.png``) from ``docs/gradients.json`` and every
``docs/bench/gradients_*.json`` (runs on other devices), and assembles ``docs/benchmarks.md``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tools.common import BENCH, REPO_ROOT, assemble_benchmarks, run_header, study_parser, write_json, write_text

# Newton steps solved exactly by the band ("N"), then Newton x PCG iterations a step ("NxC") to compare.
TAPE_ITERATIONS = ("1", "2", "4", "8", "12", "16", "24", "32", "8x100", "16x200")


def iteration_pair(text: str) -> tuple[int, int | None]:
    """``N`` (band steps: no PCG count) or ``NEWTONxPCG`` (e.g. ``8x100``) as the pair of iteration counts."""
    try:
        parts = [int(part) for part in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise ValueError(f"{text!r}: give band Newton steps as N or Newton x PCG iterations as NxC, e.g. 8x100")
    return parts[0], parts[1] if len(parts) == 2 else None


def _label(row: dict) -> str:
    """A tape row's solve: ``N band`` or ``N x C PCG`` (rows before the band path: PCG)."""
    if row.get("linear_solve", "pcg") == "band":
        return f"{row['newton_iterations']} (band)"
    return f"{row['newton_iterations']} x {row['cg_iterations']} (PCG)"


def directional_fd(design_map, z, directions, h):
    out = []
    for v in directions:
        out.append((design_map.evaluate(z + h * v).objective - design_map.evaluate(z - h * v).objective) / (2 * h))
    return np.array(out)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", type=Path, default=Path("docs/gradients.md"))
    parser.add_argument("--scene", default="default")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--directions", type=int, default=3)
    parser.add_argument(
        "--tape-iterations",
        type=iteration_pair,
        nargs="+",
        default=[iteration_pair(t) for t in TAPE_ITERATIONS],
        metavar="NxC",
        help=f"the tape's fixed-iteration solves, N band steps or NxC PCG (default: {' '.join(TAPE_ITERATIONS)})",
    )
    parser.add_argument(
        "--render", action="store_true", help="write docs/bench/section_gradients.md from the stored runs"
    )
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.design.map import DesignMap, GradientMethod
    from warpmask.io.scene import load_scene
    from warpmask.sim.solver import Preconditioner, SolveMode

    scene = load_scene(args.scene)
    setup = setup_scene(scene, device=args.device)
    base = solver_settings(scene.solver)
    rng = np.random.default_rng(0)
    adjoint = DesignMap(setup.model, solver_settings=replace(base, tolerance=1e-10, newton_iterations=300))
    z = 0.2 * rng.normal(size=adjoint.variable_count)
    directions = rng.normal(size=(args.directions, z.size))
    adjoint.evaluate(z, True)  # compile and warm up
    start = time.perf_counter()
    ref = adjoint.evaluate(z, True)
    adjoint_seconds = time.perf_counter() - start
    fd = directional_fd(adjoint, z, directions, 1e-4)
    adjoint_row = {
        "seconds": adjoint_seconds,
        "solve_seconds": ref.report.time_s,
        "newton_iterations": ref.report.newton_iterations,
        "relative_residual": float(ref.report.relative_residual.max()),
        "adjoint_residual": ref.adjoint_residual,
        "fd_relative_error": float(np.max(np.abs(directions @ ref.gradient - fd) / np.abs(fd))),
        "objective": ref.objective,
        "gradient": ref.gradient.tolist(),  # to compare devices
    }
    print("adjoint", {k: v for k, v in adjoint_row.items() if k != "gradient"}, flush=True)
    tape_rows = []
    for newton, cg in args.tape_iterations:
        linear = replace(base, cg_iterations=cg, preconditioner=Preconditioner.BLOCK_JACOBI) if cg else base
        settings = replace(linear, mode=SolveMode.FIXED, newton_iterations=newton)
        tape = DesignMap(setup.model, solver_settings=settings, method=GradientMethod.TAPE)
        solve = "band" if tape.solver.band is not None else "pcg"
        if cg is None and solve != "band":
            raise SystemExit(f"{args.scene}: the band does not fit this shell; give the tape rows as NxC (PCG)")
        tape.evaluate(z, True)
        start = time.perf_counter()
        result = tape.evaluate(z, True)
        seconds = time.perf_counter() - start
        own_fd = directional_fd(tape, z, directions[:1], 1e-5)
        row = {
            "newton_iterations": newton,
            "linear_solve": solve,
            "cg_iterations": cg or 0,
            "seconds": seconds,
            "tape_MB": result.tape_bytes / 1e6,
            "relative_residual": float(result.report.relative_residual.max()),
            "error_vs_adjoint": float(np.linalg.norm(result.gradient - ref.gradient) / np.linalg.norm(ref.gradient)),
            "objective_error_vs_equilibrium": float(abs(result.objective - ref.objective) / abs(ref.objective)),
            "fd_relative_error_same_map": float(abs(directions[0] @ result.gradient - own_fd[0]) / abs(own_fd[0])),
        }
        tape_rows.append(row)
        print("tape", row, flush=True)
    header = run_header(
        device=args.device, scene=args.scene, tets=setup.model.tet_count, variables=adjoint.variable_count
    )
    m = header["machine"]
    lines = [
        f"# Design gradients on `{args.scene}` ({header['tets']} tets, {header['variables']} variables)",
        "",
        "Generated by `tools/gradient_study.py`; every number below was measured by that run.",
        "",
        f"- command: `{header['command']}`; date: {header['date']}; code: {header['provenance']}",
        f"- machine: {m['cpu_model']}, {m['usable_cpus']} usable CPUs; Warp {m['warp']}, device `{args.device}`",
        "",
        "## Adjoint at equilibrium",
        "",
        f"One gradient (solve to a relative residual of {adjoint_row['relative_residual']:.1e}, "
        f"{adjoint_row['newton_iterations']} Newton iterations "
        f"from the last equilibrium, then the adjoint solve and two backward passes): {adjoint_row['seconds']:.2f} s, "
        f"of which the solve {adjoint_row['solve_seconds']:.2f} s. "
        f"Adjoint solve residual {adjoint_row['adjoint_residual']:.1e}. Largest relative error against central "
        "differences along "
        f"{args.directions} random directions: **{adjoint_row['fd_relative_error']:.1e}** (the issue asks for 1e-3).",
        "",
        "## Tape through the fixed-iteration solve",
        "",
        "Warm-started from the initial design's equilibrium; the point z is 0.2 σ away from it.",
        "",
        "| Newton steps (linear solve) | relative residual | objective error | gradient error vs adjoint "
        "| vs central differences of the same map | time [s] | tape memory [MB] |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in tape_rows:
        lines.append(
            f"| {_label(r)} | {r['relative_residual']:.1e} | "
            f"{r['objective_error_vs_equilibrium']:.1e} | "
            f"{r['error_vs_adjoint']:.1e} | {r['fd_relative_error_same_map']:.1e} | {r['seconds']:.2f} | "
            f"{r['tape_MB']:.0f} |"
        )
    lines += [
        "",
        "Reading: the tape differentiates the truncated map (the column against central differences of that same map "
        "says where",
        "that map is smooth: the contact set, and the line search's choice among its fixed trial steps, can switch "
        "between z - h and",
        "z + h). With the band's exact steps (`N (band)`) the map is that of Newton's method with exact linear solves: "
        "its derivative",
        "converges to the equilibrium's with the solve, step by step and to round-off. With truncated PCG steps "
        "(`N x C (PCG)`) the",
        "tape also differentiates the Krylov recursion: its error falls as the solve converges, then may grow again "
        "with many more",
        "iterations, at round-off. Memory grows linearly with the steps (each band step keeps its factor, about "
        "6 MB here, and the",
        "line search's trial evaluations). The adjoint needs one equilibrium and one linear solve whatever the "
        "convergence history,",
        "and is the default gradient of `warpmask design`.",
    ]
    write_text(args.out, "\n".join(lines) + "\n")
    write_json(args.out.with_suffix(".json"), {"header": header, "adjoint": adjoint_row, "tape": tape_rows})
    return 0


def render() -> None:
    """docs/bench/section_gradients.md (and gradients.png) from every stored gradient study."""
    runs = [REPO_ROOT / "docs" / "gradients.json", *sorted(BENCH.glob("gradients_*.json"))]
    runs = [(p, json.loads(p.read_text())) for p in runs if p.exists()]
    lines = [
        "## Gradients: error against time and memory (`tools/gradient_study.py`)",
        "",
        "The design objective's gradient on the default scene (105 variables) at a point 0.2 σ from the start: the "
        "adjoint at an",
        "equilibrium solved to 1e-10, and the tape through the fixed-iteration solve (band or PCG steps), each against "
        "central",
        "differences (the adjoint) or against the adjoint (the tape). The full tables and their reading: "
        "`docs/gradients.md`.",
        "",
    ]
    for path, data in runs:
        h, a = data["header"], data["adjoint"]
        lines += [
            f"### {h['device']} ({h['machine']['cpu_model'] if h['device'] == 'cpu' else 'GPU'}): "
            f"`{path.relative_to(REPO_ROOT)}`",
            "",
            f"- `{h['command']}`; {h['date']}; code {h['provenance']}",
            f"- adjoint: {a['seconds']:.2f} s a gradient (the solve {a['solve_seconds']:.2f} s), error against central "
            f"differences {a['fd_relative_error']:.1e}",
            "",
            "| tape: Newton steps (linear solve) | time [s] | tape memory [MB] | error vs adjoint |",
            "|---|---:|---:|---:|",
            *(
                f"| {_label(r)} | {r['seconds']:.2f} | {r['tape_MB']:.0f} | {r['error_vs_adjoint']:.1e} |"
                for r in data["tape"]
            ),
            "",
        ]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        lines.append("(no plot: matplotlib is not installed)")
    else:
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for k, (path, data) in enumerate(runs):
            label = data["header"]["device"]
            tape = data["tape"]
            ax.loglog(
                [r["seconds"] for r in tape],
                [r["error_vs_adjoint"] for r in tape],
                "o-",
                color=f"C{k}",
                label=f"tape, {label}",
            )
            ax.loglog(
                [data["adjoint"]["seconds"]],
                [data["adjoint"]["fd_relative_error"]],
                "*",
                ms=14,
                color=f"C{k}",
                label=f"adjoint, {label} (vs central differences)",
            )
        ax.set_xlabel("time of one gradient [s]")
        ax.set_ylabel("relative gradient error")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(BENCH / "gradients.png", dpi=110)
        plt.close(fig)
        lines.append("![gradient error against time, tape and adjoint, per device](bench/gradients.png)")
    (BENCH / "section_gradients.md").write_text("\n".join(lines) + "\n")
    assemble_benchmarks(BENCH)


if __name__ == "__main__":
    sys.exit(main())
