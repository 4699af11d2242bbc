"""CPU against GPU on the default scene: the fit and a whole design, on both devices in one run.

    python tools/bench.py device-agreement --device cuda:0 [--steps 30] [--out FILE.json]
    (in a copy of the tree on another machine, with or without .git: WARPMASK_COMMIT=HASH names the code's commit)
    python tools/bench.py device-agreement --render     # docs/bench/section_device_agreement.md
    # where one machine lacks a device (a GPU machine with no CPU backend), each half on its own:
    python tools/bench.py device-agreement --half cpu --out cpu.npz          # on a CPU machine
    python tools/bench.py device-agreement --half cuda:0 --out cuda.npz      # on the GPU machine
    python tools/bench.py device-agreement --combine cpu.npz cuda.npz [--out FILE.json]

For the fit: E_leak, E_comf, the total contact force [N], the relative residual and the deepest
penetration [mm] on each device, their relative differences and the largest distance [mm] between
the two equilibria's nodes.  For the design (``--steps`` steps from the placed template): the
initial and optimised E_leak and E_comf on each device and their relative differences, the largest
difference of the optimised design variables (about a millimetre each), and the times.  Both
devices run in float64; the fit is one deterministic Newton solve, so its difference is round-off,
while a design is a non-convex descent whose accepted steps can part on round-off (the drift).
Writes ``docs/bench/device_agreement_<card>.json`` (``--out``), with the run's header.  Run in
halves, each half keeps its own header (its commit, date and machine); the two must share a commit.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

import warpmask as wm
from tools.common import (
    BENCH,
    REPO_ROOT,
    assemble_benchmarks,
    command_line,
    run_header,
    study_parser,
    write_json,
    write_text,
)


def _run(device: str, steps: int) -> dict:
    """The default scene's fit and design on ``device``: measures, equilibrium, design, times."""
    scene = wm.load_scene("default")
    setup = wm.setup_scene(scene, device=device)
    start = time.perf_counter()
    fitted = wm.fit(setup, scene.solver)
    fit_s = time.perf_counter() - start
    settings = wm.DesignSettings(optimiser=wm.OptimiserSettings(max_steps=steps))
    start = time.perf_counter()
    result = wm.run_design(setup, settings, scene.solver)
    design_s = time.perf_counter() - start
    report = fitted.report
    return {
        "fit": {
            "E_leak": fitted.measures.e_leak,
            "E_comf": fitted.measures.e_comf,
            "total_force_N": fitted.measures.total_force,
            "relative_residual": float(report.relative_residual[0]),
            "max_penetration_mm": float(report.max_penetration[0]),
            "newton_iterations": report.newton_iterations,
            "time_s": fit_s,
        },
        "design": {
            "initial_E_leak": result.initial.terms[0]["E_leak"],
            "initial_E_comf": result.initial.terms[0]["E_comf"],
            "optimised_E_leak": result.final.terms[0]["E_leak"],
            "optimised_E_comf": result.final.terms[0]["E_comf"],
            "steps": len(result.optimiser.history) - 1,
            "time_s": design_s,
        },
        "deformed": fitted.deformed,
        "variables": np.asarray(result.optimiser.z),
    }


def _relative(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), 1e-300)


def measure(device: str, steps: int) -> dict:
    """Both devices' runs and their differences (the GPU's against the CPU's)."""
    return compare({"cpu": _run("cpu", steps), device: _run(device, steps)}, device)


def save_half(path: Path, run: dict, header: dict) -> None:
    """One device's run as an ``.npz``: its measures and header as JSON, its equilibrium [mm] and design."""
    summary = json.dumps({"header": header, "fit": run["fit"], "design": run["design"]})
    np.savez(path, summary=np.array(summary), deformed=run["deformed"], variables=run["variables"])


def load_half(path: Path) -> tuple[dict, dict]:
    """The run and header saved by :func:`save_half`."""
    with np.load(path) as data:
        summary = json.loads(str(data["summary"]))
        run = {"fit": summary["fit"], "design": summary["design"], "deformed": data["deformed"]}
        run["variables"] = data["variables"]
    return run, summary["header"]


def compare(runs: dict, device: str) -> dict:
    """The runs of ``cpu`` and ``device`` and their differences (the GPU's against the CPU's)."""
    cpu, gpu = runs["cpu"], runs[device]
    keys = {
        "fit": ("E_leak", "E_comf", "total_force_N"),
        "design": ("initial_E_leak", "initial_E_comf", "optimised_E_leak", "optimised_E_comf"),
    }
    return {
        "runs": {name: {"fit": r["fit"], "design": r["design"]} for name, r in runs.items()},
        "relative_difference": {
            part: {k: _relative(cpu[part][k], gpu[part][k]) for k in names} for part, names in keys.items()
        },
        "fit_max_node_distance_mm": float(np.linalg.norm(cpu["deformed"] - gpu["deformed"], axis=1).max()),
        "design_max_variable_difference": float(np.abs(cpu["variables"] - gpu["variables"]).max()),
    }


def render(bench=BENCH) -> None:
    """``section_device_agreement.md`` from every ``device_agreement_*.json``, then benchmarks.md."""
    results = sorted(bench.glob("device_agreement_*.json"))
    if not results:  # no GPU run yet: no section
        return
    lines = ["## CPU against GPU on the default scene (`tools/device_agreement.py`)", ""]
    for path in results:
        data = json.loads(path.read_text())
        h, r = data["header"], data["result"]
        gpu = h["device"]
        d = r["relative_difference"]
        half = h.get("cpu_half")  # run in halves: the CPU's on a machine of its own
        where = f"(the CPU's on {half['device_name']}, {half['date']})" if half else "on that machine"
        lines += [
            f"- `{path.relative_to(REPO_ROOT)}`: `{h['command']}`; {h['date']}; code {h['provenance']}; "
            f"{h['device_name']}; Warp {h['machine'].get('warp')}",
            "",
            "| quantity | CPU | GPU | relative difference |",
            "| --- | ---: | ---: | ---: |",
        ]
        for part, names in d.items():
            for k, rel in names.items():
                a, b = r["runs"]["cpu"][part][k], r["runs"][gpu][part][k]
                lines.append(f"| {part} {k} | {a:.10g} | {b:.10g} | {rel:.1e} |")
        lines += [
            "",
            f"The two fits' equilibria differ by at most {r['fit_max_node_distance_mm']:.1e} mm at a node; the "
            f"optimised design variables by at most {r['design_max_variable_difference']:.1e}. Times "
            f"{where}: "
            f"fit {r['runs']['cpu']['fit']['time_s']:.2f} s (CPU) and {r['runs'][gpu]['fit']['time_s']:.2f} s (GPU), "
            f"design {r['runs']['cpu']['design']['time_s']:.1f} s and {r['runs'][gpu]['design']['time_s']:.1f} s "
            "(kernel compilation included).",
            "",
        ]
    write_text(bench / "section_device_agreement.md", "\n".join(lines))
    assemble_benchmarks(bench)


def main(argv=None, prog=None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cuda:0", help="the GPU to hold against the CPU (default: cuda:0)")
    parser.add_argument("--steps", type=int, default=30, help="design steps (default: 30)")
    parser.add_argument("--out", default=None, help="the JSON file (default: docs/bench/device_agreement_<card>.json)")
    parser.add_argument("--render", action="store_true", help="only write the section from the stored results")
    parser.add_argument("--half", metavar="DEVICE", help="run on DEVICE alone and save it to --out (.npz)")
    parser.add_argument("--combine", nargs=2, type=Path, metavar=("CPU.npz", "GPU.npz"), help="compare two halves")
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    if args.half:
        if not args.out:
            parser.error("--half needs --out FILE.npz")
        save_half(Path(args.out), _run(args.half, args.steps), run_header(args.half, steps=args.steps))
        print(f"wrote {args.out}")
        return 0
    if args.combine:
        (cpu, cpu_header), (gpu, header) = (load_half(path) for path in args.combine)
        if cpu_header["device"] != "cpu" or not header["device"].startswith("cuda"):
            parser.error("--combine takes the CPU's half first, then the GPU's")
        if cpu_header["commit"] != header["commit"] or cpu["design"]["steps"] != gpu["design"]["steps"]:
            parser.error("--combine: the halves ran other code or other step counts; run both at one commit")
        header = {**header, "cpu_half": cpu_header, "command": f"{command_line()} (halves: {header['command']})"}
        result = compare({"cpu": cpu, header["device"]: gpu}, header["device"])
    else:
        if not args.device.startswith("cuda"):
            parser.error(f"--device {args.device}: give the GPU to compare with the CPU (cuda or cuda:N)")
        header = run_header(args.device)
        result = measure(args.device, args.steps)
    card = header["device_name"].split("(")[0].strip().replace(" ", "_") or args.device.replace(":", "")
    out = args.out or BENCH / f"device_agreement_{card}.json"
    write_json(out, {"header": header, "result": result})
    print(json.dumps(result["relative_difference"], indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
