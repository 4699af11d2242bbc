"""What each optional part of a fit and a design costs, so that a scene can leave it off.

    python tools/bench.py parts --device cpu             # docs/bench/parts_cpu.json
    python tools/bench.py parts --device cuda:0          # docs/bench/parts_cuda0.json
    python tools/bench.py parts --render                 # docs/bench/section_parts.md

On the default scene, each against the library's default in the same run:
* the fit (tolerance solve from rest; median of ``--repeat``, the repeats taken round the
  variants in turn): the material model (linear, Neo-Hookean with Newton steps on the rest
  stiffness, Neo-Hookean with its exact Hessian), the linear solver (the exact band solve, the
  block-Jacobi PCG), graph replay (on, off) and the line search's trials (the first few, the
  rest where needed; or all at once);
* the design (``--steps`` steps, set-up included): with no records, a Rerun recording, a USD
  stage, both.
float32 is not a part one can switch: at nu = 0.49 it cannot resolve a relative residual of
1e-6 (``kernels/elastic.py``), so every kernel of the fit is float64.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from tools.common import BENCH, REPO_ROOT, assemble_benchmarks, run_header, study_parser, write_json


def fit_variants(scene, device: str, repeat: int) -> list:
    import numpy as np
    import warp as wp

    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.sim.band import BandMethod
    from warpmask.sim.counters import count_device_work
    from warpmask.sim.material import ElasticHessian, MaterialModel
    from warpmask.sim.solver import Preconditioner, SolverQuasiStatic

    base = solver_settings(scene.solver)
    cyclic = lambda n: replace(base, band_method=BandMethod.CYCLIC_REDUCTION, band_block_dim=n)  # noqa: E731
    variants = [
        ("default (linear, band solve by auto, graphs)", scene.material, base),
        ("Neo-Hookean, projected-Hessian Newton", replace(scene.material, model=MaterialModel.NEO_HOOKEAN), base),
        (
            "Neo-Hookean, rest-stiffness Newton",
            replace(scene.material, model=MaterialModel.NEO_HOOKEAN),
            replace(base, hessian=ElasticHessian.REST_STIFFNESS),
        ),
        (
            "Neo-Hookean, exact Hessian",
            replace(scene.material, model=MaterialModel.NEO_HOOKEAN),
            replace(base, hessian=ElasticHessian.EXACT),
        ),
        ("block-Jacobi PCG", scene.material, replace(base, preconditioner=Preconditioner.BLOCK_JACOBI)),
        ("band by the serial walk", scene.material, replace(base, band_method=BandMethod.SERIAL)),
        ("band by cyclic reduction", scene.material, replace(base, band_method=BandMethod.CYCLIC_REDUCTION)),
        *(
            (f"band by cyclic reduction, {n} threads a block", scene.material, cyclic(n))
            for n in (64, 256)
            if wp.get_device(device).is_cuda  # the CPU runs a block on one thread, whatever its size
        ),
        ("Newton control on the host", scene.material, replace(base, device_control=False)),
        (
            "line search: every trial at once",
            scene.material,
            replace(base, line_search_first_trials=base.line_search_steps + 1),
        ),
        ("no graph replay", scene.material, replace(base, cuda_graphs=False)),
        ("host control, no graph replay", scene.material, replace(base, device_control=False, cuda_graphs=False)),
        (
            "block-Jacobi, no graph replay",
            scene.material,
            replace(base, preconditioner=Preconditioner.BLOCK_JACOBI, cuda_graphs=False),
        ),
    ]
    rows, solvers = [], []
    setups = {}  # one placed and meshed cushion per material
    for label, material, settings in variants:
        if material not in setups:
            setups[material] = setup_scene(replace(scene, material=material), device=device)
        setup = setups[material]
        solver = SolverQuasiStatic(setup.model, settings)
        solver.solve(setup.model.state())  # warm: kernels loaded, graphs captured
        with count_device_work() as work:
            _, report = solver.solve(setup.model.state())
        solvers.append((solver, setup))
        rows.append(
            {
                "part": label,
                "status": report.status[0].value,
                "relative_residual": float(report.relative_residual[0]),
                "newton_iterations": report.newton_iterations,
                "cg_iterations": report.cg_iterations,
                "band_solves": report.band_solves,
                "newton_control": report.control,
                "device_work": work.to_mapping(),
            }
        )
    # The repeats go round the variants in turn, so that a machine's drift reaches them alike.
    times = [[] for _ in rows]
    for _ in range(repeat):
        for k, (solver, setup) in enumerate(solvers):
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            solver.solve(setup.model.state())
            wp.synchronize_device(device)
            times[k].append(time.perf_counter() - t0)
    for row, t in zip(rows, times):
        row["time_s"] = float(np.median(t))
        print(json.dumps(row), flush=True)
    return rows


def design_variants(scene, device: str, steps: int) -> list:
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.design.settings import design_settings
    from warpmask.records.frame import RecordError
    from warpmask.records.recorders import open_recorders

    rows = []
    with tempfile.TemporaryDirectory(prefix="part_costs_") as tmp:
        for label, records in [
            ("no records", {}),
            ("Rerun .rrd", {"rerun": f"{tmp}/run.rrd"}),
            ("USD stage", {"usd": f"{tmp}/run.usdc"}),
            ("Rerun and USD", {"rerun": f"{tmp}/both.rrd", "usd": f"{tmp}/both.usdc"}),
        ]:
            setup = setup_scene(scene, device=device)
            start = time.perf_counter()
            try:
                recorders = open_recorders(setup, kind="design", **records)
            except RecordError as exc:  # a machine without the record packages measures the rest
                rows.append({"part": label, "time_s": None, "steps": None, "skipped": str(exc)})
                print(json.dumps(rows[-1]), flush=True)
                continue
            try:
                result = run_design(
                    setup,
                    design_settings(scene.design, steps=steps),
                    solver_settings(scene.solver),
                    on_step=recorders.on_step,
                )
            finally:
                recorders.close()
            rows.append(
                {"part": label, "time_s": time.perf_counter() - start, "steps": len(result.optimiser.history) - 1}
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


def render(bench: Path = BENCH) -> None:
    lines = [
        "## What each optional part costs (`tools/part_costs.py`)",
        "",
        "The default scene; each variant against the default in the same run. float32 is not offered: at",
        "nu = 0.49 it cannot resolve a relative residual of 1e-6, so every kernel of the fit is float64.",
        "",
    ]
    for path in sorted(bench.glob("parts_*.json")):
        data = json.loads(path.read_text())
        h = data["header"]
        lines += [
            f"### {h['device_name']}",
            "",
            f"- `{path.relative_to(REPO_ROOT)}`: `{h['command']}`; {h['date']}; code {h['provenance']}",
            "",
        ]
        base = data["fit"][0]["time_s"]
        lines += [
            "| fit variant | time [s] | x default | Newton / PCG / band solves | Newton control "
            "| launches / graphs / read-backs | status |",
            "| :--- | ---: | ---: | ---: | :--- | ---: | :--- |",
        ]
        for r in data["fit"]:
            work = r.get("device_work")
            counts = (
                "-" if work is None else f"{work['kernel_launches']} / {work['graph_launches']} / {work['read_backs']}"
            )
            lines.append(
                f"| {r['part']} | {r['time_s']:.3f} | {r['time_s'] / base:.2f} | {r['newton_iterations']} / "
                f"{r['cg_iterations']} / {r.get('band_solves', 0)} | {r.get('newton_control', 'host')} | {counts} "
                f"| {r['status']} |"
            )
        base = data["design"][0]["time_s"]
        lines += [
            "",
            f"| design ({data['design'][0]['steps']} steps, set-up included) | time [s] | x no records |",
            "| :--- | ---: | ---: |",
        ]
        for r in data["design"]:
            if r["time_s"] is None:
                lines.append(f"| {r['part']} | not measured: {r['skipped']} | |")
            else:
                lines.append(f"| {r['part']} | {r['time_s']:.2f} | {r['time_s'] / base:.2f} |")
        lines.append("")
    (bench / "section_parts.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scene", default="default")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--out", default=None)
    parser.add_argument("--render", action="store_true", help="only write the section from docs/bench/parts_*.json")
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    import warp as wp

    from warpmask.io.scene import load_scene

    wp.config.quiet = True
    wp.init()
    scene = load_scene(args.scene)
    data = {"header": run_header(args.device), "fit": fit_variants(scene, args.device, args.repeat)}
    data["design"] = design_variants(scene, args.device, args.steps)
    out = Path(args.out or BENCH / f"parts_{args.device.replace(':', '')}.json")
    write_json(out, data)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
