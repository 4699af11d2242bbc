"""Speed against error of the quasi-static fit on one device (results written to a JSON file).

    python tools/bench.py fit --device cuda:0 --out docs/bench/fit_cuda.json [--scene default]

Measures, on the scene's cushion, with the scene's solver settings (its ``[solver]`` table over the
library defaults, as ``warpmask fit``):
* the solve to tolerance (time, Newton and PCG iterations, relative residual, penetration);
* the fixed-iteration solve for a range of (Newton x PCG) iteration counts: time and the error
  of its equilibrium against a tightly converged reference (max node distance [mm] and the
  relative residual), plus, on CUDA, the same solve replayed as a captured CUDA graph;
* the equilibrium itself (``--save`` an .npz) so that devices can be compared.
Times are wall-clock medians over ``--repeat`` runs after one warm-up.  The JSON's ``header`` records
the command, date, commit and machine.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace

import numpy as np
import warp as wp

from tools.common import device_name, median_time, run_header, study_parser, write_json
from warpmask.commands.fit import solver_settings
from warpmask.commands.placement import setup_scene
from warpmask.io.scene import load_scene
from warpmask.sim.solver import Preconditioner, SolveMode, SolverQuasiStatic


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--scene", default="default")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", required=True)
    parser.add_argument("--save", default=None, help="write the converged equilibrium to this .npz")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--newton", type=int, nargs="+", default=[5, 10, 20, 30])
    parser.add_argument("--cg", type=int, nargs="+", default=[50, 200])
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    device = wp.get_device(args.device)
    scene = load_scene(args.scene)
    setup = setup_scene(scene, device=device)
    model = setup.model
    base = solver_settings(scene.solver)
    solver = SolverQuasiStatic(model, base)
    result = {
        "header": run_header(args.device),
        "scene": args.scene,
        "device": device_name(args.device),
        "tets": model.tet_count,
        "nodes": model.node_count,
        "contact_weight_N_per_mm": base.contact_weight,
        "warp": wp.__version__,
        "units": {"time": "s", "error": "mm"},
    }
    # Reference: solve far beyond the default tolerance.
    ref_solver = SolverQuasiStatic(
        model, replace(base, tolerance=1e-10, newton_iterations=80, cg_iterations=2000, cg_tolerance=1e-10)
    )
    ref_state, ref_report = ref_solver.solve(model.state())
    reference = ref_state.positions.numpy()[0]
    result["reference"] = ref_report.to_mapping()
    state, report = solver.solve(model.state())
    result["tolerance_solve"] = report.to_mapping()
    result["tolerance_solve"]["time_s"] = median_time(lambda: solver.solve(model.state()), args.repeat)
    result["tolerance_solve"]["error_mm"] = float(np.abs(state.positions.numpy()[0] - reference).max())
    if args.save:
        np.savez(args.save, deformed=state.positions.numpy()[0], reference=reference, rest=model.rest_numpy(0))
    rows = []
    # Per Newton count: the band's exact steps (PCG 0) where the band fits, then each PCG count.
    linear = [(0, base)] if solver.band is not None else []
    linear += [(c, replace(base, cg_iterations=c, preconditioner=Preconditioner.BLOCK_JACOBI)) for c in args.cg]
    for n in args.newton:
        for c, settings in linear:
            fixed = SolverQuasiStatic(model, replace(settings, mode=SolveMode.FIXED, newton_iterations=n))
            x0 = model.state().positions
            t = median_time(lambda: fixed.iterate_fixed(x0), args.repeat)
            out = fixed.iterate_fixed(x0)
            rep = fixed.report(out, n, n * c, t)
            row = {
                "newton": n,
                "cg": c,
                "linear_solve": "band" if c == 0 else "pcg",
                "time_s": t,
                "error_mm": float(np.nan_to_num(np.abs(out.numpy()[0] - reference).max(), nan=np.inf)),
                "relative_residual": float(rep.relative_residual[0]),
            }
            if device.is_cuda:
                with wp.ScopedCapture(device=device) as capture:
                    fixed.iterate_fixed(x0)
                row["graph_time_s"] = median_time(lambda: wp.capture_launch(capture.graph), args.repeat)
            rows.append(row)
            print(json.dumps(row))
    result["fixed_iterations"] = rows
    write_json(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k not in ("header", "fixed_iterations")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
