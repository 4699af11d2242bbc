"""The fit against a peer baseline: SciPy L-BFGS on the same energy and mesh, at equal error.

    python tools/bench.py baseline --scene default       # docs/bench/fit_baseline_cpu.json, section_fit_baseline.md

The baseline is what a user would write with NumPy and SciPy for the paper's method: the
linear-elastic stiffness K assembled as a sparse matrix (B^T D B per tet), the penalty contact
w_c sum_free min(phi, 0)^2 with phi and its gradient from the same contact field our solver uses
(:meth:`SolverQuasiStatic.contact_field`, so the energies are identical), and
``scipy.optimize.minimize(method="L-BFGS-B")`` with the analytic gradient over the free nodes.

The error of a state is its largest node distance [mm] to a reference equilibrium of the same
energy (our solver at a relative residual of 1e-11).  Ours: the tolerance solve at 1e-3 ... 1e-8,
each timed as the median of ``--repeat`` runs after a warm-up.  The baseline: one L-BFGS run
with a tight tolerance whose iterates are timed as it goes (the time of the callback's error
evaluation is left out).  At each of our error levels the ratio at equal error is the
baseline's time to first reach that error / ours, on the same CPU in the same run.  Our solves use the
scene's solver settings (its ``[solver]`` table over the library defaults) with the tolerance changed.

Writes ``--out`` and ``section_fit_baseline.md`` beside it, and assembles ``benchmarks.md`` one folder up
(``docs/benchmarks.md`` by default).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tools.common import BENCH, assemble_benchmarks, run_header, study_parser, write_json, write_text

TOLERANCES = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)


def assemble_stiffness(nodes: np.ndarray, tets: np.ndarray, young: float, poisson: float):
    """Sparse K (3N, 3N) [N/mm] of linear tets, vectorised NumPy (as a user would write it)."""
    import scipy.sparse as sp

    mu, lam = young / (2 * (1 + poisson)), young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    x = nodes[tets]  # (M, 4, 3)
    dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)  # (M, 3, 3) columns
    inv = np.linalg.inv(dm)
    volume = np.abs(np.linalg.det(dm)) / 6.0
    grads = np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1)  # (M, 4, 3): shape-function gradients
    # K_ab = V (lam g_a g_b^T + mu (g_b g_a^T + (g_a . g_b) I))
    ga, gb = grads[:, :, None, :], grads[:, None, :, :]
    blocks = lam * ga[..., :, None] * gb[..., None, :] + mu * gb[..., :, None] * ga[..., None, :]
    blocks = blocks + mu * np.einsum("mak,mbk->mab", grads, grads)[..., None, None] * np.eye(3)
    blocks *= volume[:, None, None, None, None]
    rows = (3 * tets[:, :, None, None, None] + np.arange(3)[None, None, None, :, None]) * np.ones(
        (1, 1, 4, 1, 3), dtype=int
    )
    cols = (3 * tets[:, None, :, None, None] + np.arange(3)[None, None, None, None, :]) * np.ones(
        (1, 4, 1, 3, 1), dtype=int
    )
    n = 3 * len(nodes)
    return sp.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(n, n))


def lbfgs_baseline(model, solver, reference: np.ndarray, time_limit: float) -> list:
    """L-BFGS-B on the same energy; returns (seconds, max error [mm]) after every iterate."""
    from scipy.optimize import minimize

    nodes = model.rest_numpy(0)
    fixed = model.topology.fixed
    free = np.flatnonzero(~fixed)
    k = assemble_stiffness(nodes, model.topology.tets, model.material.young, model.material.poisson)
    w = solver.settings.contact_weight

    def full(z):
        x = nodes.copy()
        x[free] = z.reshape(-1, 3)
        return x

    def energy(z):
        x = full(z)
        u = (x - nodes).ravel()
        phi, grad = solver.contact_field(x)
        pen = np.where(fixed, 0.0, np.minimum(phi, 0.0))
        ku = k @ u
        g = (ku + (2.0 * w * pen[:, None] * grad).ravel()).reshape(-1, 3)
        return 0.5 * u @ ku + w * np.sum(pen**2), g[free].ravel()

    trace = []
    clock = {"spent": 0.0, "start": 0.0}

    def callback(z):
        now = time.perf_counter()
        trace.append((now - clock["start"] - clock["spent"], float(np.abs(full(z) - reference).max())))
        clock["spent"] += time.perf_counter() - now
        if now - clock["start"] > time_limit:
            raise StopIteration

    clock["start"] = time.perf_counter()
    try:
        minimize(
            energy,
            nodes[free].ravel(),
            jac=True,
            method="L-BFGS-B",
            callback=callback,
            options={"maxiter": 200000, "maxcor": 20, "gtol": 1e-12, "ftol": 1e-16},
        )
    except StopIteration:
        pass
    return trace


def measure(scene_name: str, repeat: int, time_limit: float) -> dict:
    import warp as wp

    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.io.scene import load_scene
    from warpmask.sim.solver import SolverQuasiStatic, SolverSettings

    wp.config.log_level = wp.LOG_WARNING
    scene = load_scene(scene_name)
    setup = setup_scene(scene, device="cpu")
    model = setup.model
    base = solver_settings(scene.solver)
    tight = SolverQuasiStatic(model, replace(base, tolerance=1e-11, newton_iterations=400))
    state, report = tight.solve(model.state())
    reference = state.positions.numpy()[0]
    ours = []
    for tol in TOLERANCES:
        solver = SolverQuasiStatic(model, replace(base, tolerance=tol))
        times = []
        for _ in range(repeat + 1):
            t0 = time.perf_counter()
            st, rep = solver.solve(model.state())
            times.append(time.perf_counter() - t0)
        ours.append(
            {
                "tolerance": tol,
                "seconds": float(np.median(times[1:])),
                "error_mm": float(np.abs(st.positions.numpy()[0] - reference).max()),
                "relative_residual": float(rep.relative_residual[0]),
                "newton": rep.newton_iterations,
                "pcg": rep.cg_iterations,
            }
        )
        print(json.dumps(ours[-1]), flush=True)
    trace = lbfgs_baseline(model, tight, reference, time_limit)
    for o in ours:  # the baseline's first iterate at or below each of our error levels (None: never)
        o["lbfgs_seconds"] = next((t for t, e in trace if e <= o["error_mm"]), None)
        o["ratio"] = None if o["lbfgs_seconds"] is None else o["lbfgs_seconds"] / o["seconds"]
    default = next(r for r in ours if r["tolerance"] == SolverSettings().tolerance)
    return {
        "scene": scene_name,
        "tets": int(model.tet_count),
        "nodes": int(model.node_count),
        "reference_relative_residual": float(report.relative_residual[0]),
        "ours": ours,
        "lbfgs": {
            "iterations": len(trace),
            "seconds": trace[-1][0] if trace else None,
            "final_error_mm": trace[-1][1] if trace else None,
            "trace": trace[:: max(1, len(trace) // 400)],  # a thinned copy for plots
            "time_to_default_error_s": default["lbfgs_seconds"],
            "time_limit_s": time_limit,
        },
        "default_tolerance": SolverSettings().tolerance,
        "ratio_at_equal_error": default["ratio"],
        "ratio_is_lower_bound": default["ratio"] is None,
        "lower_bound_ratio": (trace[-1][0] if trace else time_limit) / default["seconds"],
    }


def markdown(doc: dict) -> str:
    r = doc["result"]
    b = r["lbfgs"]
    lines = [
        "## The fit against SciPy L-BFGS on the same energy (`tools/fit_baseline.py`)",
        "",
        f"- command: `{doc['header']['command']}`; {doc['header']['date']}; code {doc['header']['provenance']}",
        f"- scene `{r['scene']}`: {r['tets']} tets, {r['nodes']} nodes; the 2-core CPU; reference: our solve at a "
        f"relative residual of {r['reference_relative_residual']:.1e}",
        f"- SciPy L-BFGS-B (memory 20, analytic gradient) stopped by itself after {b['iterations']} iterations and "
        f"{b['seconds']:.1f} s at an error of {b['final_error_mm']:.1e} mm (its line search no longer lowers the "
        "energy in float64)",
        "",
        "| error level [mm] (our tolerance solve) | ours [s] | L-BFGS [s] to reach it | L-BFGS / ours | our tolerance "
        "| Newton / PCG |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for o in r["ours"]:
        lbfgs = "not reached" if o["lbfgs_seconds"] is None else f"{o['lbfgs_seconds']:.2f}"
        ratio = "-" if o["ratio"] is None else f"{o['ratio']:.2f}"
        lines.append(
            f"| {o['error_mm']:.1e} | {o['seconds']:.2f} | {lbfgs} | {ratio} | {o['tolerance']:.0e} | {o['newton']} / "
            f"{o['pcg']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--scene", default="default")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--time-limit", type=float, default=600.0, help="seconds the baseline may run")
    parser.add_argument("--out", default=str(BENCH / "fit_baseline_cpu.json"))
    args = parser.parse_args(argv)
    header = run_header("cpu", scene=args.scene)
    doc = {"header": header, "result": measure(args.scene, args.repeat, args.time_limit)}
    out = Path(args.out)
    write_json(out, doc)
    write_text(out.parent / "section_fit_baseline.md", markdown(doc))
    print(f"wrote {out} and {assemble_benchmarks(out.parent)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
