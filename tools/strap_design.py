"""Designs made at the patient's strap force, against the baselines at that same force.

    WARPMASK_DATA=/path/to/data python tools/bench.py strap-design --out docs/strap_design_face1.md

The fair protocol (:mod:`warpmask.therapy.protocol`) scores every cushion from rest with its frame
force-controlled at one strap force.  A design made at the scene's frame position (the paper's
displacement control) optimises another equilibrium than the one it is scored at.  Here each
design is made where it is scored: the cushion is first moved along the mask axis to where
``--strap-force`` balances it (``warpmask design --strap-force``), and the design holds that
frame force (``--hold-force``, :mod:`warpmask.design.held_force`), so it cannot win by pressing
less.  Designs run for every key-profile count of ``--keys`` (the template cut into that many key
profiles; the scene's own count is its ``[cushion] key_count``) and every leak weight a of
``--weights`` (E = 2a E_leak / E_leak0 + 2(1 - a) E_comf / E_comf0 + E_regu), at most ``--steps``
steps each, every accepted step checked from rest.

Every cushion is then solved from rest on the rigid face, no air, its frame force-controlled at
the strap force (each cushion in a batch of its own, to a relative residual of 1e-8): the scene's
cushion as placed (generic), the inverted-face cushion, the paper's shipped design fitted by our
swept surface (a scene on the paper's data, where WARPMASK_DATA holds it), each design's start
(the template at its key count) and each design.  A design *beats* a baseline where its E_leak
and its E_comf are both lower.  The soft-tissue layer and the seal searches are left to
``pareto`` and ``design-results`` unless ``--tissue E_T H``: then every baseline and design
(not the starts) is also searched on that soft-tissue layer for its least strap force sealing the
seal target (20 cmH2O; :func:`warpmask.therapy.seal.least_sealing_strap_force`, a bisection over
0-60 N, minutes a cushion on a 2-core CPU) and scored there with that pressure on its air side.

A design's time is its ``run_design`` alone: the template is placed once per key-profile count.
Writes ``--out`` (markdown) and its JSON beside it, atomically, after every design.
Units: N, MPa, mm.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from tools.common import baseline_candidates, load_average, run_header, study_parser, write_json, write_text


def strapped(scene, strap_force: float, max_offset: float):
    """``scene`` with its frame held by ``strap_force`` [N] and no air: where the design is made
    and every cushion scored."""
    from warpmask.therapy.settings import TherapySettings

    therapy = scene.therapy or TherapySettings()
    return replace(scene, therapy=replace(therapy, strap_force=strap_force, pressure=0.0, max_offset=max_offset))


def keyed_setup(scene, keys: int, device: str):
    """The scene placed with its template cut into ``keys`` key profiles (a template with key
    profiles of its own keeps them): the start of that count's designs."""
    from warpmask.commands.placement import setup_scene

    return setup_scene(replace(scene, cushion=replace(scene.cushion, key_count=keys)), device=device)


def design_at_strap(setup, a: float, steps: int, hold: float):
    """The design from ``setup`` at the strap force with leak weight 2a and comfort weight
    2(1 - a), the frame force held with weight ``hold``."""
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.design.settings import design_settings

    scene = setup.scene
    base = design_settings(scene.design, steps=steps)
    weights = replace(base.weights, leak=2.0 * a, comfort=2.0 * (1.0 - a), hold_force=hold)
    return run_design(setup, replace(base, weights=weights), solver_settings(scene.solver), placement=None)


def score(scene, placed, candidate, device: str, tissue=None) -> dict:
    """``candidate`` from rest on the rigid face of ``placed`` (the scene's placement) at the
    scene's strap force, no air; with ``tissue`` (a :class:`~warpmask.therapy.tissue.TissueSettings`)
    also its least sealing strap force on that layer (``soft``)."""
    from warpmask.commands.compare import _builder
    from warpmask.commands.design import design_solver_settings
    from warpmask.commands.fit import solver_settings
    from warpmask.design.settings import DesignSettings
    from warpmask.sim.measures import compute_measures
    from warpmask.sim.solver import SolverQuasiStatic
    from warpmask.therapy.fit import solve_therapy

    model = _builder([candidate], placed).finalize(resolution=scene.resolution, material=scene.material, device=device)
    solver = SolverQuasiStatic(model, design_solver_settings(solver_settings(scene.solver), DesignSettings()))
    fit = solve_therapy(solver, model.state(), scene.therapy)
    m = compute_measures(model, fit.state.positions, fit.forces)[0]
    solve = fit.report.to_mapping(0)
    error = fit.reason[0] or ("" if solve["status"] == "converged" else f"the fit did not converge ({solve['status']})")
    if not error and not m.in_contact:
        error = "the cushion does not touch the face"
    soft = None if tissue is None else sealing_on_tissue(solver, scene.therapy, tissue)
    return {
        "soft": soft,
        "E_leak": float(m.e_leak),
        "E_comf": float(m.e_comf),
        "peak_pressure_MPa": float(m.pressure.max()),
        "total_force_N": float(m.total_force),
        "strap_force_N": float(fit.strap_force[0]),
        "frame_offset_mm": float(fit.offset[0]),
        "relative_residual": float(solve["relative_residual"]),
        "max_penetration_mm": float(solve.get("max_penetration_mm", float("nan"))),
        "error": error or None,
    }


def sealing_on_tissue(solver, therapy, tissue) -> dict:
    """The least strap force [N] sealing ``therapy.seal_target`` on the ``tissue`` layer, from
    rest, and the peak contact pressure [MPa] of the equilibrium there (None where none seals)."""
    from warpmask.sim.measures import compute_measures
    from warpmask.therapy.fit import solve_therapy
    from warpmask.therapy.seal import least_sealing_strap_force
    from warpmask.therapy.settings import CMH2O_MPA
    from warpmask.therapy.tissue import apply_tissue

    solver.set_contact_weights(None)
    apply_tissue(solver, tissue)
    rest = solver.model.state()
    least = least_sealing_strap_force(solver, rest, therapy)
    status = least.status[0]
    out = {"status": status, "strap_force_N": None, "peak_pressure_MPa": None}
    if status in ("found", "above-range"):
        strap = float(least.value[0])
        fit = solve_therapy(solver, rest, therapy, pressure=therapy.seal_target * CMH2O_MPA, strap_force=strap)
        m = compute_measures(solver.model, fit.state.positions, fit.forces)[0]
        out.update(strap_force_N=strap, peak_pressure_MPa=float(m.pressure.max()))
    return out


def beaten(points: list) -> dict:
    """{baseline: [designs whose E_leak and E_comf are both lower]} over the baselines scored."""
    ok = [p for p in points if not p["scored"]["error"]]
    bases = [p for p in ok if p["kind"] == "baseline"]
    designs = [p for p in ok if p["kind"] == "design"]
    return {
        b["label"]: [
            d["label"]
            for d in designs
            if d["scored"]["E_leak"] < b["scored"]["E_leak"] and d["scored"]["E_comf"] < b["scored"]["E_comf"]
        ]
        for b in bases
    }


def seals_lighter(points: list) -> dict:
    """{baseline: [designs sealing on the soft layer with less strap force and a lower peak]}; a
    baseline that seals nowhere in the range is beaten by any design that seals."""

    def sealed(p):
        t = (p["scored"].get("soft") or {}) if not p["scored"]["error"] else {}
        return None if t.get("strap_force_N") is None else (t["strap_force_N"], t["peak_pressure_MPa"])

    designs = [(p["label"], sealed(p)) for p in points if p["kind"] == "design" and sealed(p)]
    out = {}
    for b in (p for p in points if p["kind"] == "baseline" and p["scored"].get("soft") is not None):
        base = sealed(b)
        out[b["label"]] = [
            label for label, (strap, peak) in designs if base is None or (strap < base[0] and peak < base[1])
        ]
    return out


def markdown(header: dict, scene_name: str, points: list, finished: bool) -> str:
    soft = header.get("tissue") is not None
    lines = [
        "# Designs made at the patient's strap force",
        "",
        "Generated by `tools/strap_design.py`; every number below was measured by that run (do not edit by hand).",
        "",
        f"- command: `{header['command']}`",
        f"- date: {header['date']}; code: {header['provenance']}",
        f"- machine: {header['machine'].get('cpu_model')}, {header['machine'].get('usable_cpus')} usable CPUs; "
        f"Warp {header['machine'].get('warp')}, device `{header['device']}`",
        f"- load average (1, 5, 15 min) at start: {header.get('load_start')}"
        + (f" / end: {header.get('load_end')}" if finished else " (running)"),
        f"- scene `{scene_name}`; designs made with the frame where a {header['strap_force_N']:g} N strap balances "
        f"the start, that frame force held (weight {header['hold_force']:g}); E = 2a E_leak / E_leak0 + "
        f"2(1 - a) E_comf / E_comf0 + E_regu, {header['steps']} steps at most, each accepted step checked from rest",
        f"- scored: every cushion from rest on the rigid face, no air, its frame force-controlled at "
        f"{header['strap_force_N']:g} N (moving at most {header['max_offset_mm']:g} mm from the scene's placement); "
        "lower is better in every column; the frame offset is from the cushion's own placement (a design's: "
        "where its start balanced the strap)",
        "",
        "| cushion | key profiles | a | steps | design [s] | E_leak | E_comf [MPa²] | peak [MPa] | strap [N] "
        "| frame offset [mm] | rel. residual | notes |"
        + (" least sealing strap, soft [N] | peak there [MPa] |" if soft else ""),
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|" + ("---:|---:|" if soft else ""),
    ]
    for p in points:
        s = p["scored"]
        design = p.get("design") or {}
        cells = [
            p["label"],
            str(p.get("keys", "–")),
            "–" if design.get("a") is None else f"{design['a']:g}",
            "–" if design.get("steps") is None else str(design["steps"]),
            "–" if design.get("seconds") is None else f"{design['seconds']:.0f}",
        ]
        if s["error"]:
            cells += ["–"] * 7 + [s["error"]]
        else:
            cells += [
                f"{s['E_leak']:.4g}",
                f"{s['E_comf']:.4g}",
                f"{s['peak_pressure_MPa']:.3g}",
                f"{s['strap_force_N']:.3g}",
                f"{s['frame_offset_mm']:.2f}",
                f"{s['relative_residual']:.1e}",
                p.get("note", ""),
            ]
        if soft:
            t = s.get("soft") or {}
            if t.get("strap_force_N") is None:
                cells += [t.get("status", "–"), "–"]
            else:
                cells += [f"{t['strap_force_N']:.3g}", f"{t['peak_pressure_MPa']:.3g}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for base, designs in beaten(points).items():
        lines.append(f"- lower E_leak and lower E_comf than **{base}**: {', '.join(designs) or 'none'}")
    if soft:
        layer = header["tissue"]
        lines.append(
            f"- soft tissue ({layer['young']:g} MPa, {layer['thickness']:g} mm): seals {header['seal_target']:g} cmH2O "
            "with less strap force and a lower peak pressure than"
        )
        for base, designs in seals_lighter(points).items():
            lines.append(f"  - **{base}**: {', '.join(designs) or 'none'}")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", type=Path, default=Path("docs/strap_design_face1.md"))
    parser.add_argument("--scene", default="face1_paper_initial", help="scene TOML file or shipped scene name")
    parser.add_argument("--keys", nargs="+", type=int, default=[15, 50], help="key-profile counts of the designs")
    parser.add_argument("--weights", nargs="+", type=float, default=[0.5, 0.7], help="leak weights a, in (0, 1)")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--strap-force", type=float, default=20.0, help="the strap force [N] (default 20)")
    parser.add_argument("--hold-force", type=float, default=10.0, help="weight of the held frame force (default 10)")
    parser.add_argument(
        "--max-offset", type=float, default=10.0, metavar="MM", help="how far the frame may move [mm] (default 10)"
    )
    parser.add_argument(
        "--tissue",
        nargs=2,
        type=float,
        metavar=("E_T", "H"),
        default=None,
        help="also the least strap force sealing the seal target on a soft-tissue layer: Young's modulus [MPa], "
        "thickness [mm]",
    )
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    from warpmask.io.scene import load_scene
    from warpmask.sim.solver import SolverSettings

    reach = SolverSettings().grid_margin
    if not 0.0 < args.max_offset <= reach:
        parser.error(f"--max-offset must lie in (0, {reach:g}] mm: the contact field reaches that far")
    bad = [a for a in args.weights if not 0.0 < a < 1.0]
    if bad:
        parser.error(f"--weights must lie strictly between 0 and 1, got {bad}")
    if min(args.keys) < 3:
        parser.error("--keys: at least 3 key profiles")
    if args.strap_force <= 0.0:
        parser.error("--strap-force must be positive [N]")
    if args.tissue is not None and min(args.tissue) <= 0.0:
        parser.error("--tissue: the layer's Young's modulus [MPa] and thickness [mm] must be positive")
    from warpmask.therapy.tissue import TissueSettings

    tissue = None if args.tissue is None else TissueSettings(young=args.tissue[0], thickness=args.tissue[1])
    header = run_header(
        args.device,
        scene=args.scene,
        strap_force_N=args.strap_force,
        hold_force=args.hold_force,
        max_offset_mm=args.max_offset,
        steps=args.steps,
        tissue=None if tissue is None else {"young": tissue.young, "thickness": tissue.thickness},
        load_start=load_average(),
    )
    scene = strapped(load_scene(args.scene), args.strap_force, args.max_offset)
    header["seal_target"] = scene.therapy.seal_target
    points = []

    def save(finished: bool) -> None:
        write_text(args.out, markdown(header, scene.name, points, finished))
        write_json(args.out.with_suffix(".json"), {"header": header, "finished": finished, "points": points})

    from warpmask.commands.compare import Candidate
    from warpmask.commands.placement import setup_scene

    setup = setup_scene(scene, device=args.device)
    placed = setup.placed()
    for c in baseline_candidates(scene, setup, args.device):
        points.append({"label": c.label, "kind": "baseline", "keys": len(c.design.key_t), "source": c.source})
        points[-1]["scored"] = score(scene, placed, c, args.device, tissue)
        save(False)
    for keys in args.keys:
        start = keyed_setup(scene, keys, args.device)
        n = len(start.design.key_t)  # a template with key profiles of its own keeps its count
        note = "" if n == keys else f"{keys} key profiles asked for; the template has its own {n}"
        points.append({"label": f"start, {n} keys", "kind": "start", "keys": n, "note": note})
        begins = Candidate(label="start", design=start.design, source="")
        points[-1]["scored"] = score(scene, placed, begins, args.device)
        for a in args.weights:
            t0 = time.perf_counter()
            result = design_at_strap(start, a, args.steps, args.hold_force)
            seconds = time.perf_counter() - t0
            points.append(
                {
                    "label": f"designed, {n} keys, a={a:g}",
                    "kind": "design",
                    "keys": n,
                    "design": {
                        "a": a,
                        "steps": len(result.optimiser.history) - 1,
                        "stop": result.optimiser.stop.value,
                        "seconds": seconds,
                        "violations": result.violations,
                    },
                    "note": "; ".join([*([note] if note else []), *result.violations]),
                }
            )
            designed = Candidate(label="designed", design=result.design, source="")
            points[-1]["scored"] = score(scene, placed, designed, args.device, tissue)
            print(f"{points[-1]['label']}: {points[-1]['scored']} in {seconds:.0f} s", flush=True)
            save(False)
    header["load_end"] = load_average()
    save(True)
    return 0
