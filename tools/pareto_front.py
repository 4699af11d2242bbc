"""E_leak against E_comf over the objective's weights, at equal strap force: the Pareto front.

    WARPMASK_DATA=/path/to/data python tools/bench.py pareto --out docs/pareto.md

For each scene (default: the shipped ``default`` and ``face1_paper_initial``) the cushion is designed
once per weight a of ``--weights`` with E = 2a E_leak / E_leak0 + 2(1 - a) E_comf / E_comf0 +
E_regu (a = 0.5 is the library's default objective; unless ``--no-place``, from the size and placement
chosen first), each design checked from rest (the library default).  Every design and the
baselines (the scene's cushion as placed, the inverted-face cushion, and for face1 the paper's
shipped design fitted by our swept surface) are then evaluated together by ``warpmask compare``'s
fair protocol (:mod:`warpmask.therapy.protocol`): from rest with the frame force-controlled at
the scene's ``compare_strap_force`` (20 N) on the rigid face, and on the soft-tissue layer at the
least strap force sealing the seal target (20 cmH2O).  A design *dominates* a baseline where its
E_leak and E_comf at equal strap force are both lower.

Writes ``--out`` (markdown), its JSON beside it and one picture per scene
(``images/pareto_<scene>.png`` beside ``--out``; needs matplotlib), atomically, after every scene.
Not in ``bench.py all --quick``: a scene's designs and seal searches take minutes even on the
coarsest shell.  Units: N, MPa, mm, cmH2O.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from tools.common import baseline_candidates, load_average, run_header, study_parser, write_json, write_text

RIGID, SOFT = "rigid face", "soft tissue"
EQUAL, SEALING = "equal_strap_force", "sealing_strap_force"


def design_at_weight(setup, scene, a: float, steps: int, placement):
    """The scene's cushion designed with leak weight 2a and comfort weight 2(1 - a)."""
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.design.settings import design_settings

    base = design_settings(scene.design, steps=steps)
    settings = replace(base, weights=replace(base.weights, leak=2.0 * a, comfort=2.0 * (1.0 - a)))
    return run_design(setup, settings, solver_settings(scene.solver), placement=placement)


def scene_front(
    name: str, weights: list, steps: int, place: bool, device: str, max_offset: float | None = None
) -> dict:
    """Every weight's design and the baselines of scene ``name``, by the fair protocol (the frame
    moved at most ``max_offset`` mm from the scene's placement: the scene's [therapy] value where None)."""
    from warpmask.commands.compare import (
        Candidate,
        evaluate_candidates,
        protocol_faces,
    )
    from warpmask.commands.design import design_solver_settings
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.design.rigid_placement import PlacementSettings
    from warpmask.design.settings import DesignSettings
    from warpmask.io.scene import load_scene
    from warpmask.therapy.settings import TherapySettings

    scene = load_scene(name)
    setup = setup_scene(scene, device=device)
    candidates = baseline_candidates(scene, setup, device)
    runs = []
    placement = (scene.placement or PlacementSettings()) if place else None
    for a in weights:
        start = time.perf_counter()
        result = design_at_weight(setup, scene, a, steps, placement)
        runs.append(
            {
                "a": a,
                "steps": len(result.optimiser.history) - 1,
                "stop": result.optimiser.stop.value,
                "valid": not result.violations,
                "from_rest": result.from_rest,
                "size": None if result.placement is None else result.placement.size,
                "seconds": time.perf_counter() - start,
            }
        )
        candidates.append(Candidate(label=f"designed a={a:g}", design=result.design, source="warpmask design"))
        print(f"{name}: a = {a:g} designed in {runs[-1]['seconds']:.0f} s", flush=True)
    placed = setup.placed()
    therapy = scene.therapy or TherapySettings()
    if max_offset is not None:
        therapy = replace(therapy, max_offset=max_offset)
    start = time.perf_counter()
    results, _ = evaluate_candidates(
        placed,
        candidates,
        design_solver_settings(solver_settings(scene.solver), DesignSettings()),
        resolution=scene.resolution,
        material=scene.material,
        device=device,
        therapy=therapy,
        tissue=scene.tissue,
        protocol_faces=tuple(protocol_faces(scene.tissue).items()),
    )
    points = []
    for r in results:
        c = r.candidate
        points.append({"label": c.label, "error": c.error or None, "fair": _cells(r.fair)})
    return {
        "scene": scene.name,
        "max_offset_mm": therapy.max_offset,
        "designs": runs,
        "points": points,
        "evaluation_s": time.perf_counter() - start,
        "dominance": dominance(points),
    }


def _cells(fair: dict) -> dict:
    """The fair protocol's columns without the per-expression solves."""
    return {
        face: {point: {k: v for k, v in cell.items() if k != "solves"} for point, cell in points.items()}
        for face, points in fair.items()
    }


def _value(point: dict, face: str, when: str, key: str):
    cell = point["fair"].get(face, {}).get(when, {})
    return None if cell.get("error") else cell.get(key)


def dominance(points: list) -> dict:
    """{baseline: [designs whose E_leak and E_comf at equal strap force on the rigid face are both
    lower]}; and for the soft-tissue layer, the designs that seal with less strap force and a lower
    peak pressure than each baseline."""
    designs = [p for p in points if p["label"].startswith("designed")]
    out = {}
    for base in (p for p in points if not p["label"].startswith("designed")):
        leak, comf = _value(base, RIGID, EQUAL, "E_leak"), _value(base, RIGID, EQUAL, "E_comf")
        strap, peak = _value(base, SOFT, SEALING, "strap_force_N"), _value(base, SOFT, SEALING, "max_pressure_MPa")
        both, seal = [], []
        for d in designs:
            dl, dc = _value(d, RIGID, EQUAL, "E_leak"), _value(d, RIGID, EQUAL, "E_comf")
            if None not in (leak, comf, dl, dc) and dl < leak and dc < comf:
                both.append(d["label"])
            ds, dp = _value(d, SOFT, SEALING, "strap_force_N"), _value(d, SOFT, SEALING, "max_pressure_MPa")
            if None not in (ds, dp) and (strap is None or (ds < strap and dp < peak)):
                seal.append(d["label"])
        out[base["label"]] = {"lower_E_leak_and_E_comf_at_equal_strap": both, "seals_with_less_strap_and_peak": seal}
    return out


def _fmt(v, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def markdown(header: dict, fronts: list, finished: bool) -> str:
    lines = [
        "# The Pareto front: E_leak against E_comf over the objective's weights",
        "",
        "Generated by `tools/pareto_front.py`; every number below was measured by that run (do not edit by hand)."
        + ("" if finished else " **In progress.**"),
        "",
        f"- command: `{header['command']}`",
        f"- date: {header['date']}; code: {header['provenance']}",
        f"- machine: {header['machine']['cpu_model']}, {header['machine']['logical_cpus']} logical CPUs; Warp "
        f"{header['machine']['warp']}, device `{header['device']}`",
        f"- designs: E = 2a E_leak / E_leak0 + 2(1 - a) E_comf / E_comf0 + E_regu, {header['steps']} steps at most, "
        "each step checked from rest"
        + ("; from the size and placement chosen first (`--place`)" if header["place"] else ""),
        "- protocol (`warpmask compare`'s fair one): every cushion from rest, its frame force-controlled; rigid face "
        "at the equal strap force (no air), soft-tissue layer (E = 0.05 MPa, 5 mm) at the least strap force sealing "
        "20 cmH2O; lower is better in every column",
        "",
    ]
    for front in fronts:
        lines += [
            f"## {front['scene']}",
            "",
            f"The force-controlled frame moves at most {front.get('max_offset_mm', 6.0):g} mm from the scene's "
            "placement.",
            "",
            f"![pareto](images/pareto_{front['scene']}.png)",
            "",
            "| cushion | E_leak at equal strap (rigid) | E_comf [MPa²] | peak [MPa] | least sealing strap, soft "
            "tissue [N] | peak there [MPa] | notes |",
            "|---|---:|---:|---:|---:|---:|---|",
        ]
        for p in front["points"]:
            notes = [p["error"]] if p["error"] else []
            for face in (RIGID, SOFT):
                for when, cell in p["fair"].get(face, {}).items():
                    if cell.get("error") and (face, when) in ((RIGID, EQUAL), (SOFT, SEALING)):
                        notes.append(f"{face}, {when.replace('_', ' ')}: {cell['error']}")
            lines.append(
                f"| {p['label']} | {_fmt(_value(p, RIGID, EQUAL, 'E_leak'), '.4g')} | "
                f"{_fmt(_value(p, RIGID, EQUAL, 'E_comf'), '.4g')} | "
                f"{_fmt(_value(p, RIGID, EQUAL, 'max_pressure_MPa'), '.3g')} | "
                f"{_fmt(_value(p, SOFT, SEALING, 'strap_force_N'), '.3g')} | "
                f"{_fmt(_value(p, SOFT, SEALING, 'max_pressure_MPa'), '.3g')} | {'; '.join(notes)} |"
            )
        lines.append("")
        for base, d in front["dominance"].items():
            both = ", ".join(d["lower_E_leak_and_E_comf_at_equal_strap"]) or "none"
            seal = ", ".join(d["seals_with_less_strap_and_peak"]) or "none"
            lines.append(
                f"- against **{base}**: lower E_leak and E_comf at equal strap force: {both}; seals 20 cmH2O on the "
                f"soft layer with less strap force and a lower peak: {seal}"
            )
        times = ", ".join(f"a = {r['a']:g}: {r['seconds']:.0f} s ({r['steps']} steps)" for r in front["designs"])
        lines += ["", f"Designs: {times}; evaluation of all cushions: {front['evaluation_s']:.0f} s.", ""]
    return "\n".join(lines) + "\n"


def picture(front: dict, path: Path) -> Path | None:
    """E_comf against E_leak at equal strap force on the rigid face: the designs as a line, the
    baselines as markers (log axes)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(6, 4.5))
    designs = [
        (_value(p, RIGID, EQUAL, "E_leak"), _value(p, RIGID, EQUAL, "E_comf"), p["label"][len("designed ") :])
        for p in front["points"]
        if p["label"].startswith("designed")
    ]
    designs = [d for d in designs if None not in d[:2]]
    if designs:
        ax.plot([d[0] for d in designs], [d[1] for d in designs], "o-", label="designed (weight a)")
        for x, y, label in designs:
            ax.annotate(label, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    for p, marker in zip((p for p in front["points"] if not p["label"].startswith("designed")), "s^Dv"):
        x, y = _value(p, RIGID, EQUAL, "E_leak"), _value(p, RIGID, EQUAL, "E_comf")
        if None not in (x, y):
            ax.plot([x], [y], marker, markersize=9, label=p["label"])
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("E_leak at equal strap force (rigid face)")
    ax.set_ylabel("E_comf [MPa²] at equal strap force")
    ax.set_title(f"{front['scene']}: lower left is better")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", type=Path, default=Path("docs/pareto.md"))
    parser.add_argument("--scenes", nargs="*", default=["default", "face1_paper_initial"])
    parser.add_argument("--weights", nargs="*", type=float, default=[0.1, 0.3, 0.5, 0.7, 0.9])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument(
        "--place",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="designs from the size and placement chosen first (warpmask design's default; --no-place: from the "
        "cushion as placed)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--max-offset",
        type=float,
        default=None,
        metavar="MM",
        help="how far the force-controlled frame may move from the scene's placement [mm] (default: the scene's "
        "[therapy] max_offset, else 6)",
    )
    args = parser.parse_args(argv)
    from warpmask.sim.solver import SolverSettings

    reach = SolverSettings().grid_margin
    if args.max_offset is not None and not 0.0 < args.max_offset <= reach:
        parser.error(
            f"--max-offset must lie in (0, {reach:g}] mm: the contact field reaches that far, got {args.max_offset}"
        )
    bad = [a for a in args.weights if not 0.0 < a < 1.0]
    if bad:
        parser.error(f"--weights must lie strictly between 0 and 1, got {bad}")
    header = run_header(
        args.device, steps=args.steps, place=args.place, max_offset=args.max_offset, load_start=load_average()
    )
    fronts = []
    for name in args.scenes:
        fronts.append(scene_front(name, args.weights, args.steps, args.place, args.device, args.max_offset))
        picture(fronts[-1], args.out.parent / "images" / f"pareto_{fronts[-1]['scene']}.png")
        write_text(args.out, markdown(header, fronts, finished=False))
        write_json(args.out.with_suffix(".json"), {"header": header, "finished": False, "scenes": fronts})
    header["load_end"] = load_average()
    write_text(args.out, markdown(header, fronts, finished=True))
    write_json(args.out.with_suffix(".json"), {"header": header, "finished": True, "scenes": fronts})
    return 0
