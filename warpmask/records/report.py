"""``report.md``: a design's ``design.json`` as a page a person reads (no plotting needed).

Table 1's columns, how the optimisation stopped, every objective term and constraint margin
initial vs optimised, the solves' residuals and penetrations, and the plots where they were
written (``warpmask design --plots``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from warpmask.io.export import atomic_write


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _change(a, b) -> str:
    if a is None or b is None or not isinstance(a, float) or a == 0.0:
        return ""
    return f"{100.0 * (b / a - 1.0):+.1f} %"


#: One line per measure of the report: what it is, its unit, and which way is better.
MEASURE_NOTES = [
    "* E_leak (paper Eq. 12): how unevenly the contact is spread along the cushion's trajectory: lambda times "
    "the variance of each profile's summed squared contact forces [N^4] (lambda = 111) plus the variance of its "
    "contact area [mm^4]. Lower: the contact is even all round, so air is less likely to leak.",
    "* E_comf (Eq. 13) [MPa^2]: the summed squared nodal forces over the squared contact area, a mean squared "
    "contact pressure. Lower: the face carries less pressure.",
    "* E_regu: the regulariser that keeps a cushion-like shape (no unit). The objective E divides E_leak and "
    "E_comf by their initial values (each counts 1 at the start) and adds E_regu and the constraint terms.",
    "* relative_residual: out-of-balance force on the free nodes over the contact force (the solve's error; "
    "converged below 1e-6). max_penetration_mm [mm]: the deepest node behind the skin.",
    "* A constraint margin of 0 or more holds.",
]


def design_report(summary: dict) -> str:
    """The markdown of a ``design.json`` summary (a dict from :func:`warpmask.commands.design.write_design`)."""
    t = summary["table1"]
    lines = [
        f"# Design of {summary['scene']}",
        "",
        f"Device `{summary['device']}`; faces: {', '.join(summary['faces'])}; units: mm, N, MPa.",
        "",
        "| face #tri | cushion #tri | #tet | initial E_leak | optimised E_leak | initial E_comf [MPa^2] | optimised "
        "E_comf [MPa^2] | initial total force [N] | optimised total force [N] | time [s] |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        f"| {t['face_triangles']} | {t['cushion_triangles']} | {t['tets']} | {_fmt(t['initial_E_leak'])} | "
        f"{_fmt(t['optimised_E_leak'])} "
        f"| {_fmt(t['initial_E_comf'])} | {_fmt(t['optimised_E_comf'])} | {_fmt(t['initial_total_force_N'])} | "
        f"{_fmt(t['optimised_total_force_N'])} | {t['time_s']:.1f} |",
        "",
        "At the frame position the scene places the cushion (the paper's protocol), a cushion that presses less "
        "lowers E_leak and E_comf by pressing less (a force scaled by s scales E_leak by about s^4 and E_comf by s^2): "
        f"the total contact force changed by {_change(t['initial_total_force_N'], t['optimised_total_force_N'])}. "
        "`[design] hold_force_weight` holds it; `warpmask compare` compares at equal strap force.",
        "",
        f"Stopped after {summary['steps']} steps ({summary['stop']}), {summary['evaluations']} evaluations; "
        f"set-up {summary['setup_time_s']:.1f} s, optimisation {summary['optimisation_time_s']:.1f} s; gradient: "
        f"{summary['settings']['gradient']}.",
        "",
        "**Valid**: every hard constraint holds."
        if summary["valid"]
        else "**Invalid**: " + "; ".join(summary["violations"]),
    ]
    lines += ["", "What the measures say (lower is better for each):", "", *MEASURE_NOTES]
    initial, final = summary["initial"]["designs"], summary["optimised"]["designs"]
    for d, (a, b) in enumerate(zip(initial, final)):
        face = summary["faces"][d] if d < len(summary["faces"]) else str(d)
        lines += [
            "",
            f"## {face}" + (f" (weight {summary['expression_weights'][d]:.3g})" if len(initial) > 1 else ""),
            "",
        ]
        lines += ["| objective term | initial | optimised | change |", "| --- | ---: | ---: | ---: |"]
        for key, value in a["terms"].items():
            lines.append(
                f"| {key} | {_fmt(value)} | {_fmt(b['terms'].get(key))} | {_change(value, b['terms'].get(key))} |"
            )
        lines += ["", "| constraint margin (>= 0 holds) | initial | optimised |", "| --- | ---: | ---: |"]
        for key, value in a["margins"].items():
            lines.append(f"| {key} | {_fmt(value)} | {_fmt(b['margins'].get(key))} |")
        lines += ["", "| solve | initial | optimised |", "| --- | ---: | ---: |"]
        for key in (
            "status",
            "relative_residual",
            "max_penetration_mm",
            "contact_force_norm_N",
            "newton_iterations",
            "cg_iterations",
        ):
            if a["solve"] and key in a["solve"]:
                lines.append(f"| {key} | {_fmt(a['solve'][key])} | {_fmt(b['solve'].get(key))} |")
    if summary.get("placement"):
        lines += placement_lines(summary["placement"])
    if summary.get("therapy"):
        lines += therapy_lines(summary["therapy"])
    pictures = [(k, v) for k, v in summary["files"].items() if k.startswith("plot_")]
    if pictures:
        lines += ["", "## Plots", ""]
        lines += [f"![{k[5:]}]({Path(v).name})" for k, v in pictures]
    return "\n".join(lines) + "\n"


def placement_lines(placement: dict) -> list:
    """The placement section: every size as placed, and the chosen one moved and tilted."""
    shift = ", ".join(f"{x:+.2f}" for x in placement["translation_mm"])
    tilt = ", ".join(f"{np.degrees(x):+.2f}" for x in placement["tilt_rad"])
    lines = [
        "",
        "## Size and placement (before the shape)",
        "",
        f"Chosen: the **{placement['size']}** size, moved ({shift}) mm and tilted ({tilt}) deg about (lateral, up, "
        "out of the face); the initial design above is that placed cushion.  Objective: the design's, normalised by "
        "the scene's size as placed, with its frame force held (lower is better).",
        "",
        "| size | objective | E_leak | E_comf [MPa^2] | total force [N] | peak pressure [MPa] |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in placement["candidates"]:
        if "error" in row:
            lines.append(f"| {row['size']} | {row['error']} | | | | |")
            continue
        for when in ("start", "end"):
            if when in row:
                m = row[when]
                label = row["size"] + (" as placed" if when == "start" else " moved")
                lines.append(
                    f"| {label} | {_fmt(m['objective'])} | {_fmt(m['E_leak'])} | {_fmt(m['E_comf'])} | "
                    f"{_fmt(m['total_force_N'])} | {_fmt(m['peak_pressure_MPa'])} |"
                )
    return lines


def therapy_lines(therapy: dict) -> list:
    """The seal section of a report: the initial and optimised cushions under therapy."""
    a, b = therapy["initial"], therapy["optimised"]
    t = a["settings"]
    strap = "the scene's fixed frame" if t["strap_force_N"] is None else f"a {t['strap_force_N']:.3g} N strap"
    lines = ["", "## Seal under therapy", ""]
    lines.append(
        f"{t['pressure_cmH2O']:.3g} cmH2O on the air side ({t['load']} load), {strap}"
        + (
            f", frame offset {therapy['frame_offset_mm']:.3f} mm toward the face."
            if therapy.get("frame_offset_mm") is not None
            else "."
        )
    )
    lines += ["", "| | initial | optimised |", "| --- | ---: | ---: |"]
    rows = [
        ("seals", lambda m: "yes" if m["seal"]["sealed"] else "no"),
        ("unsealed profiles", lambda m: str(m["seal"]["unsealed_profiles"])),
        ("least seal margin [cmH2O]", lambda m: f"{m['seal']['min_margin_cmH2O']:.3g}"),
        ("weakest place (t)", lambda m: f"{m['seal']['weakest_t']:.2f}"),
        ("strap force needed [N]", lambda m: f"{m['fit']['strap_force_N']:.3g}"),
        (
            "highest sealed pressure [cmH2O]",
            lambda m: f"{m['highest_sealed_pressure']['value_cmH2O']:.3g} ({m['highest_sealed_pressure']['status']})",
        ),
        (
            f"least strap force sealing {t['seal_target_cmH2O']:.3g} cmH2O [N]",
            lambda m: f"{m['least_sealing_strap_force']['value_N']:.3g} ({m['least_sealing_strap_force']['status']})",
        ),
    ]
    lines += [f"| {name} | {get(a)} | {get(b)} |" for name, get in rows]
    return lines


def write_report(summary: dict, out: Path) -> Path:
    return atomic_write(Path(out) / "report.md", lambda tmp: tmp.write_text(design_report(summary)))
