"""What a soft-tissue layer over the face changes and costs (``warpmask.therapy.tissue``).

    python tools/bench.py tissue --device cpu            # docs/bench/tissue_cpu.json + section
    python tools/bench.py tissue --render                # the section from the JSONs

The scene (``--scene``, default the shipped ``default``, with its solver settings) fitted on the
rigid face and on layers of thickness 5 mm and Young's moduli 0.02, 0.05 and 0.2 MPa (soft fat to
firm skin over bone), and on a layer so stiff it is nearly rigid (10 MPa, 0.5 mm).  For each: the
fit's time (best of ``--repeat``, after a warm-up that compiles the kernels) as a ratio to the rigid
fit's in the same run, its Newton and PCG iterations, the paper's measures, the peak pressure, the
contact area, the total force, the deepest penetration (the layer's indentation) and the seal check
at 0 cmH2O with the highest sealed pressure (the scene's fixed frame, 8 halvings over 0-40 cmH2O).

Writes ``--out`` (default ``docs/bench/tissue_<device>.json``), renders ``section_tissue.md`` from every
``tissue_*.json`` beside it and assembles ``benchmarks.md`` one folder up (``docs/benchmarks.md`` by default).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from tools.common import BENCH, assemble_benchmarks, public_path, run_header, study_parser, write_json

LAYERS = [None, (0.02, 5.0), (0.05, 5.0), (0.2, 5.0), (10.0, 0.5)]  # (E_t [MPa], h [mm])


def measure(scene_name: str, device: str, repeat: int) -> list:
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.io.scene import load_scene
    from warpmask.sim.measures import compute_measures
    from warpmask.sim.solver import SolverQuasiStatic
    from warpmask.therapy.seal import highest_sealed_pressure
    from warpmask.therapy.settings import TherapySettings
    from warpmask.therapy.tissue import TissueSettings, apply_tissue

    scene = load_scene(scene_name)
    setup = setup_scene(scene, device=device)
    model = setup.model
    rows = []

    def fit(layer):
        solver = SolverQuasiStatic(model, solver_settings(scene.solver))
        apply_tissue(solver, layer)
        state, report = solver.solve(model.state())
        return solver, state, report

    fit(None)  # warm-up: compiles the kernels
    for spec in LAYERS:
        layer = None if spec is None else TissueSettings(young=spec[0], thickness=spec[1])
        times = []
        for _ in range(repeat):
            start = time.perf_counter()
            solver, state, report = fit(layer)
            times.append(time.perf_counter() - start)
        forces, _ = solver.elastic_forces(state.positions)
        m = compute_measures(model, state.positions, forces)[0]
        search = highest_sealed_pressure(solver, model.state(), TherapySettings())
        rows.append(
            {
                "layer": "rigid" if spec is None else f"E_t {spec[0]:g} MPa, h {spec[1]:g} mm",
                "young_MPa": None if spec is None else spec[0],
                "thickness_mm": None if spec is None else spec[1],
                "fit_s": min(times),
                "status": report.status[0].value,
                "relative_residual": float(report.relative_residual[0]),
                "newton_iterations": report.newton_iterations,
                "cg_iterations": report.cg_iterations,
                "E_leak": m.e_leak,
                "E_comf": m.e_comf,
                "max_pressure_MPa": float(m.pressure.max()),
                "contact_area_mm2": float(m.area_sum.sum()),
                "total_force_N": m.total_force,
                "max_penetration_mm": float(report.max_penetration[0]),
                "highest_sealed_pressure_cmH2O": float(search.value[0]),
                "seal_search": search.status[0],
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    rigid = rows[0]["fit_s"]
    for r in rows:
        r["time_ratio_to_rigid"] = r["fit_s"] / rigid
    return rows


def render(bench: Path = BENCH) -> None:
    lines = [
        "## Soft-tissue layer (`tools/tissue_study.py`)",
        "",
        "The default scene (2,500 tets) on the rigid face and on a Winkler layer of thickness h and modulus E_t",
        "(`warpmask.therapy.tissue`): what the layer changes in the fit and what it costs (time as a ratio to the "
        "rigid",
        "fit measured in the same run). Penetration: the deepest node behind the undeformed skin (the layer's",
        "indentation; on the rigid face the penalty's). Highest sealed pressure: the scene's fixed frame.",
        "",
    ]
    for path in sorted(bench.glob("tissue_*.json")):
        data = json.loads(path.read_text())
        h = data["header"]
        lines += [
            f"- `{public_path(path)}`: `{h['command']}`; {h['date']}; code {h['provenance']}; {h['device_name']}",
            "",
        ]
        lines += [
            "| layer | fit [s] | time / rigid | Newton / CG | E_leak | E_comf [MPa²] | peak pressure [MPa] | contact "
            "area [mm²] | total force [N] | penetration [mm] | highest sealed [cmH2O] |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for r in data["rows"]:
            lines.append(
                f"| {r['layer']} | {r['fit_s']:.2f} | {r['time_ratio_to_rigid']:.2f} | {r['newton_iterations']} / "
                f"{r['cg_iterations']} | {r['E_leak']:.4g} | {r['E_comf']:.4g} "
                f"| {r['max_pressure_MPa']:.3g} | {r['contact_area_mm2']:.4g} | {r['total_force_N']:.3g} | "
                f"{r['max_penetration_mm']:.3g} | {r['highest_sealed_pressure_cmH2O']:.3g} |"
            )
        lines.append("")
    (bench / "section_tissue.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--scene", default="default")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", default=None)
    parser.add_argument("--render", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out or BENCH / f"tissue_{args.device.replace(':', '')}.json")
    if not args.render:
        rows = measure(args.scene, args.device, args.repeat)
        header = run_header(args.device, scene=args.scene, repeat=args.repeat)
        write_json(out, {"header": header, "rows": rows})
        print(f"wrote {out}")
    render(out.parent)
    return 0


if __name__ == "__main__":
    sys.exit(main())
