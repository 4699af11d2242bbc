"""Design the cushion of the shipped scenes and of every shared face; a Table-1-style report.

    WARPMASK_DATA=/path/to/data python tools/bench.py design-results --out docs/results.md

Cases (as ``tools/fit_faces.py``): the shipped ``default`` scene, the paper's face1 with its
generic cushion and with its Sec. 5.2 initial custom cushion (need ``WARPMASK_DATA``), and every
``$WARPMASK_DATA/faces/*.ply`` with the full-face template.  Each case runs ``warpmask design``
in its own process with the library's default design settings (``--steps``, ``--gradient``);
its outputs go to ``--runs DIR/<case>/`` and a case whose ``design.json`` is already there is
read, not rerun (delete the folder to rerun it), so an interrupted sweep resumes.  A case that
fails or times out is recorded with its error and the sweep goes on.

Each designed case is then compared (``warpmask compare --design``) with the generic cushion
(the scene's, placed) and the inverted-face baseline in the same FEM, and for the paper's face1
cases with the paper's own shipped design (``maskdesign/output/custom_cushion_surface.obj``,
our swept surface fitted to it); outputs in ``--runs DIR/<case>/compare/``, resumable the same
way.  The pressure pictures of the shipped scenes are copied to ``images/compare_<case>.png`` beside
``--out`` (``docs/images/`` by default).

Writes the markdown tables ``--out`` and a JSON of the same results beside it, atomically,
after every case.  Times are wall-clock seconds of the whole design (set-up, the initial
equilibrium and the optimisation), as the paper's "Optim." column.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tools.common import (
    PAPER_SURFACE,
    SHIPPED,
    list_cases,
    load_average,
    public_path,
    run_header,
    study_parser,
    write_json,
    write_text,
)
from warpmask.commands.compare import PATH_TOLERANCE

CUSHIONS = ("generic", "inverted-face", "designed", "reference")
TISSUE = (0.05, 5.0)  # [MPa], [mm]: the soft-tissue layer of the second seal table
PAPER_MEDIAN_REDUCTION = {"E_leak": 65.0, "E_comf": 26.0}  # [%], the paper's Table 1 (13 results)


def scene_argument(case: dict, work: Path) -> str:
    """The scene of a case: a shipped scene's name, or a face file's scene written as TOML."""
    if "scene" in case:
        return case["scene"]
    lines = []
    for table, values in case["mapping"].items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path = work / "scene.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def run_case(case: dict, runs: Path, args) -> dict:
    folder = runs / case["label"]
    done = folder / "design.json"
    row = {"label": case["label"], "kind": case["kind"]}
    if "missing" in case:
        return {**row, "status": "skipped", "error": case["missing"]}
    if not done.exists():
        folder.mkdir(parents=True, exist_ok=True)
        command = [
            sys.executable,
            "-m",
            "warpmask.cli",
            "design",
            scene_argument(case, folder),
            "--out",
            str(folder),
            "--steps",
            str(args.steps),
            "--gradient",
            args.gradient,
            *(["--hold-force", str(args.hold_force)] if args.hold_force else []),
            "--place" if args.place else "--no-place",
            "--quiet",
            "--device",
            args.device,
        ]
        start = time.perf_counter()
        try:
            proc = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            return {**row, "status": "error", "error": f"timed out after {args.timeout} s"}
        row["command"] = public_path(shlex.join(command))
        row["wall_s"] = time.perf_counter() - start
        if not done.exists():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            return {**row, "status": "error", "error": tail[0]}
    data = json.loads(done.read_text())
    t = data["table1"]
    row.update(
        status="valid" if data["valid"] else "violates: " + "; ".join(data["violations"]),
        face=", ".join(data["faces"]),
        steps=data["steps"],
        stop=data["stop"],
        evaluations=data["evaluations"],
        device=data["device"],
        **t,
    )
    for key in ("E_leak", "E_comf", "total_force_N"):
        if f"initial_{key}" in t:  # a design.json before the total force was reported has none
            row[f"{key}_reduction_pct"] = 100.0 * (1.0 - t[f"optimised_{key}"] / t[f"initial_{key}"])
    if "placement" in data:
        row["placement"] = placement_cells(data["placement"])
    if data.get("profile_s"):
        row["profile_s"] = data["profile_s"]
    if data.get("device_work"):
        row["device_work_per_step"] = data["device_work"]["per_step"]
    if args.no_compare:
        return row
    row["compare"] = run_compare(case, folder, args)
    if args.tissue is not None and (not args.tissue or case["label"] in args.tissue):
        row["compare_tissue"] = run_compare(case, folder, args, tissue=TISSUE)
    return row


def placement_cells(placement: dict) -> dict:
    """The chosen size and placement of a design.json, with the peak pressure and E_leak of the
    scene's size as placed and of the chosen placement [MPa]."""
    rows = {r["size"]: r for r in placement["candidates"] if "start" in r}
    own = placement["candidates"][0]["start"]
    chosen = rows[placement["size"]]["end"]
    return {
        "size": placement["size"],
        "shift_mm": float(np.linalg.norm(placement["translation_mm"])),
        "tilt_deg": float(np.degrees(np.abs(placement["tilt_rad"]).max())),
        "as_placed_peak_MPa": own["peak_pressure_MPa"],
        "placed_peak_MPa": chosen["peak_pressure_MPa"],
        "as_placed_E_leak": own["E_leak"],
        "placed_E_leak": chosen["E_leak"],
        "as_placed_frame_force_N": own["frame_force_N"],
        "placed_frame_force_N": chosen["frame_force_N"],
        "seconds": placement["seconds"],
    }


def placement_table(rows: list) -> list:
    """The size and placement chosen before each design, and the start it gave."""
    placed = [r for r in rows if "placement" in r]
    if not placed:
        return []
    lines = [
        "",
        "## Size and placement before the shape (`warpmask design`, on by default)",
        "",
        "Each template size (small, medium, large: the sketch scaled by 0.9, 1.0, 1.1) is placed from the landmarks "
        "and scored as placed; the best one is then moved (3 shifts) and tilted (3 angles) by the adjoint with the "
        "frame force held (`warpmask.commands.choose_placement`). The initial design of the table above is that "
        "placed cushion; 'as placed' is the scene's own size (medium) where the landmarks put it.",
        "",
        "| case | size | shift [mm] | largest tilt [deg] | peak pressure as placed [MPa] | chosen [MPa] | E_leak as "
        "placed | chosen | frame force as placed [N] | chosen [N] | search [s] |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in placed:
        p = r["placement"]
        lines.append(
            f"| {r['label']} | {p['size']} | {p['shift_mm']:.2f} | {p['tilt_deg']:.2f} | "
            f"{p['as_placed_peak_MPa']:.3g} | {p['placed_peak_MPa']:.3g} | "
            f"{p['as_placed_E_leak']:.4g} | {p['placed_E_leak']:.4g} | "
            f"{p['as_placed_frame_force_N']:.3g} | {p['placed_frame_force_N']:.3g} | {p['seconds']:.1f} |"
        )
    high = [sum(r["placement"][k] > 1.0 for r in placed) for k in ("as_placed_peak_MPa", "placed_peak_MPa")]
    sizes = {s: sum(r["placement"]["size"] == s for r in placed) for s in ("small", "medium", "large", "as given")}
    lines += [
        "",
        f"Starts with a peak pressure above 1 MPa: {high[0]} of {len(placed)} as placed, {high[1]} after the size and "
        "placement. Sizes chosen: " + ", ".join(f"{k} {v}" for k, v in sizes.items() if v) + ".",
    ]
    return lines


def run_compare(case: dict, folder: Path, args, *, tissue: tuple | None = None) -> dict:
    """The case's cushions side by side (``warpmask compare`` with the designed cushion given);
    with ``tissue`` (E_t [MPa], h [mm]) on that soft-tissue layer, in ``compare_tissue/``."""
    out = folder / ("compare" if tissue is None else "compare_tissue")
    done = out / "compare.json"
    if not done.exists():
        command = [
            sys.executable,
            "-m",
            "warpmask.cli",
            "compare",
            scene_argument(case, folder),
            "--design",
            str(folder / "design.json"),
            "--out",
            str(out),
            "--quiet",
            "--device",
            args.device,
        ]
        if tissue is not None:
            command += ["--tissue", *map(str, tissue), "--no-plots"]
        data = os.environ.get("WARPMASK_DATA")
        if case.get("scene", "").startswith("face1_paper") and data:
            command += ["--reference-surface", str(Path(data).joinpath(*PAPER_SURFACE))]
        try:
            proc = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            return {"status": "error", "error": f"timed out after {args.timeout} s"}
        if not done.exists():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            return {"status": "error", "error": tail[0]}
    summary = json.loads(done.read_text())
    if tissue is None and case["label"] in SHIPPED and (out / "pressure.png").exists():
        images = args.out.parent / "images"
        images.mkdir(parents=True, exist_ok=True)
        (images / f"compare_{case['label']}.png").write_bytes((out / "pressure.png").read_bytes())
    keys = ("E_leak", "E_comf", "total_force_N", "max_pressure_MPa", "error", "fit_error_mm", "design_run")
    cushions = {
        c["label"]: {**{k: c.get(k) for k in keys}, "seal": _seal_cells(c.get("therapy")), "fair": _fair_cells(c)}
        for c in summary["cushions"]
    }
    return {
        "status": "done",
        "winners": summary["winners"],
        "fair_winners": summary.get("fair_winners"),
        "therapy": summary.get("therapy"),
        "cushions": cushions,
    }


def _fair_cells(cushion: dict) -> dict | None:
    """A cushion's fair-protocol columns of compare.json (without the per-expression solves)."""
    fair = cushion.get("fair")
    if not fair:
        return None
    return {
        face: {point: {k: v for k, v in cells.items() if k != "solves"} for point, cells in points.items()}
        for face, points in fair.items()
    }


def _seal_cells(therapy: dict | None) -> dict | None:
    """A cushion's seal columns of compare.json (without the per-expression detail)."""
    if not therapy:
        return None
    return {k: v for k, v in therapy.items() if k != "per_expression"}


def _fmt(v, spec):
    return "–" if v is None else format(v, spec)


def write_report(rows: list, out: Path, header: dict, finished: bool) -> None:
    ok = [r for r in rows if "time_s" in r]
    lines = [
        "# Design results: shipped scenes and shared faces (Table 1 style)",
        "",
        "Generated by `tools/design_results.py`; every number below was measured by that run (do not edit by hand)."
        + ("" if finished else " **In progress.**"),
        "",
        f"- command: `{header['command']}`",
        f"- date: {header['date']}; code: {header['provenance']}"
        + (
            f" ({sum('command' not in r for r in ok)} of the designs were read from an earlier run's `--runs` folder, "
            "with the numbers that run measured)"
            if any("command" not in r for r in ok)
            else ""
        ),
        f"- machine: {header['machine']['cpu_model']}, {header['machine']['logical_cpus']} logical CPUs "
        f"({header['machine']['usable_cpus']} usable), {header['machine']['platform']}",
        f"- software: Python {header['machine']['python']}, Warp {header['machine']['warp']}, device "
        f"`{header['device']}`",
        f"- load average (1, 5, 15 min) at start: {header['load_start']}"
        + (f" / end: {header['load_end']}" if finished else ""),
        f"- design: the library defaults (`warpmask design --steps {header['steps']} --gradient "
        f"{header['gradient']}`): "
        "key-profile parameters (7 per key profile) with the trajectory and frames fixed, E = E_leak / E_leak0 + "
        "E_comf / E_comf0 + E_regu "
        "with the convexity penalty and the height-field and tet-volume barriers (see `warpmask.design.objective`); "
        "every equilibrium to a relative residual of 1e-8, each accepted step checked from its rest shell "
        "(`[design] from_rest`)",
        "- cushion #tri: the exported cushion surface (51 x 300 samples); #tet: the simulated shell (n_u x n_t x n_h = "
        "11 x 50 x 2 unless the scene says otherwise)",
        "",
        "- total force: the summed contact force [N] at the frame position the scene places the cushion; a cushion "
        "that presses less lowers E_leak (about as the force^4) and E_comf (as the force^2) by pressing less"
        + (
            f"; designed with the initial frame force held (`--hold-force {header['hold_force']:g}`)"
            if header.get("hold_force")
            else ""
        )
        + ("; each design starts from the size and placement chosen for it (below)" if header.get("place") else ""),
        "",
        "| case | face #tri | cushion #tri | #tet | initial E_leak | initial E_comf | optimised E_leak | optimised "
        "E_comf | E_leak change | E_comf change | total force change | steps | time [s] | status |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        if "time_s" in r:
            lines.append(
                f"| {r['label']} | {r['face_triangles']} | {r['cushion_triangles']} | {r['tets']} | "
                f"{r['initial_E_leak']:.4g} | {r['initial_E_comf']:.4g} | "
                f"{r['optimised_E_leak']:.4g} | {r['optimised_E_comf']:.4g} | {-r['E_leak_reduction_pct']:+.0f} % | "
                f"{-r['E_comf_reduction_pct']:+.0f} % | "
                + (f"{-r['total_force_N_reduction_pct']:+.0f} %" if "total_force_N_reduction_pct" in r else "–")
                + f" | {r['steps']} | {r['time_s']:.1f} | {r['status']} |"
            )
        else:
            lines.append(f"| {r['label']} | | | | | | | | | | | | | {r['status']}: {r.get('error', '')} |")
    if ok:
        import statistics

        med = {k: statistics.median(r[f"{k}_reduction_pct"] for r in ok) for k in ("E_leak", "E_comf")}
        both = sum(r["E_leak_reduction_pct"] > 0 and r["E_comf_reduction_pct"] > 0 for r in ok)
        valid = sum(r["status"] == "valid" for r in ok)
        lines += [
            "",
            f"{len(ok)} of {len(rows)} cases designed; E_leak and E_comf both fell in {both}, all constraints hold in "
            f"{valid}.",
            f"Median reduction from the initial design: E_leak {med['E_leak']:.0f} %, E_comf {med['E_comf']:.0f} % "
            f"(the paper's Table 1: {PAPER_MEDIAN_REDUCTION['E_leak']:.0f} % and "
            f"{PAPER_MEDIAN_REDUCTION['E_comf']:.0f} % over 13 results, in 30 to 294 minutes each on a laptop CPU).",
            *(
                [
                    "Median change of the total contact force: "
                    f"{-statistics.median(r['total_force_N_reduction_pct'] for r in forced):+.0f} %."
                ]
                if (forced := [r for r in ok if "total_force_N_reduction_pct" in r])
                else []
            ),
            f"Median time per design: {statistics.median(r['time_s'] for r in ok):.0f} s.",
            "",
            "Our E_leak and E_comf are the paper's Eq. 12-13 in our units (forces in N, areas in mm²); the paper's "
            "absolute values",
            "use scales of its own, so compare the reductions, not the values.",
        ]
    lines += placement_table(rows)
    lines += profile_table(rows)
    lines += compare_tables(rows)
    write_text(out, "\n".join(lines) + "\n")
    write_json(out.with_suffix(".json"), {"header": header, "finished": finished, "cases": rows})


def profile_table(rows: list) -> list:
    """Where each design's time went (``design.json``'s ``profile_s``, :mod:`warpmask.sim.profile`):
    the top-level parts with the solves and gradients inside them summed."""
    profiled = [r for r in rows if r.get("profile_s")]
    if not profiled:
        return []
    columns = ("placement search", "strap balance", "set-up", "optimisation", "therapy outcomes")
    inner = ("forward solve", "gradient")
    lines = [
        "",
        "## Where each design's time goes (`design.json` profile, `warpmask.sim.profile`)",
        "",
        "Seconds per part, the device synchronised at each part's boundaries; in brackets the forward solves and "
        "gradients inside the part (from-rest checks included). A step's device work: kernel launches, graph "
        "launches and host read-backs per optimisation step (`design.json`'s `device_work`, the GPU's latency floor).",
        "",
        "| case | " + " | ".join(columns) + " | other | total [s] | launches / graphs / read-backs a step |",
        "|---|" + "---:|" * (len(columns) + 3),
    ]
    for r in profiled:
        p = r["profile_s"]
        cells = []
        for c in columns:
            within = {k: v for k, v in p.items() if k == c or k.startswith(c + "/")}
            if not within:
                cells.append("-")
                continue
            parts = [sum(v for k, v in within.items() if k.endswith("/" + name)) for name in inner]
            cells.append(f"{sum(within.values()):.1f} ({parts[0]:.1f} solve, {parts[1]:.1f} gradient)")
        w = r.get("device_work_per_step")
        work = f"{w['kernel_launches']:.0f} / {w['graph_launches']:.0f} / {w['read_backs']:.0f}" if w else "-"
        lines.append(f"| {r['label']} | " + " | ".join(cells) + f" | {p['other']:.2f} | {p['total']:.1f} | {work} |")
    return lines


def compare_tables(rows: list) -> list:
    """The baselines tables: per case, E_leak and E_comf of each cushion and which one wins."""
    compared = [r for r in rows if r.get("compare", {}).get("status") == "done"]
    if not compared:
        return []
    lines = [
        "",
        "## Baselines side by side (`warpmask compare`)",
        "",
        "Every cushion of a case evaluated in the same FEM with the same measures, from rest, to a relative residual "
        "of 1e-8:",
        "**generic**: the scene's cushion as placed (the full-face template, or the paper's generic or initial "
        "cushion), not customised;",
        "**inverted-face**: the baseline of Martelly et al. 2021 as the paper describes it, the cushion's face side at "
        "rest being the face",
        "(flaps fitted to the skin's section, see `warpmask.commands.compare`); **designed**: our optimised cushion "
        "above;",
        "**paper**: for the paper's face1, the paper's own shipped design `output/custom_cushion_surface.obj`, our "
        "swept surface fitted",
        "to it (a key profile on each of the 50 frames; its distance to the mesh in the last column). – : the cushion "
        "could not be",
        "evaluated (the row's notes say why). The design run warm-starts every equilibrium from the last accepted one; "
        "where",
        "the cushion solved from rest lands elsewhere, the notes give both.",
        "",
        "| case | E_leak generic | inverted-face | designed | paper | least E_leak | E_comf generic | inverted-face | "
        "designed | paper | least E_comf | notes |",
        "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---|",
    ]
    wins = {"E_leak": {}, "E_comf": {}}
    for r in compared:
        c = r["compare"]["cushions"]
        cells = {key: [_fmt(c.get(label, {}).get(key), ".4g") for label in CUSHIONS] for key in ("E_leak", "E_comf")}
        w = r["compare"]["winners"]
        for key in wins:
            wins[key][w[key]] = wins[key].get(w[key], 0) + 1
        notes = [f"{label}: {v['error']}" for label, v in c.items() if v.get("error")]
        own, run = c.get("designed", {}).get("E_leak"), c.get("designed", {}).get("design_run")
        if own is not None and run and abs(own / run["E_leak"] - 1.0) > PATH_TOLERANCE:
            notes.append(
                f"designed from rest: E_leak {own:.4g}, where the design run's warm-started equilibrium had "
                f"{run['E_leak']:.4g} "
                "(this contact problem has more than one equilibrium)"
            )
        ref = c.get("reference", {}).get("fit_error_mm")
        if ref:
            notes.append(f"paper's design fitted: RMS {ref['surface_rms']:.2f} mm, max {ref['surface_max']:.2f} mm")
        name = lambda label: "paper" if label == "reference" else label  # noqa: E731
        lines.append(
            f"| {r['label']} | {' | '.join(cells['E_leak'])} | {name(w['E_leak'])} | {' | '.join(cells['E_comf'])} | "
            f"{name(w['E_comf'])} | {'; '.join(n.replace('|', '/') for n in notes)} |"
        )
    for key in wins:
        counts = ", ".join(
            f"{('paper' if k == 'reference' else k)} {v}" for k, v in sorted(wins[key].items(), key=lambda kv: -kv[1])
        )
        lines.append("")
        lines.append(f"Least {key} in {len(compared)} cases: {counts}.")
    tissue = [
        {**r, "compare": r["compare_tissue"]} for r in compared if r.get("compare_tissue", {}).get("status") == "done"
    ]
    return lines + fair_tables(compared) + seal_table(compared) + seal_table(tissue, tissue=TISSUE)


FAIR_FACES = ("rigid face", "soft tissue")  # warpmask.commands.compare.protocol_faces' labels


def fair_tables(compared: list) -> list:
    """The fair protocol's tables (``warpmask compare``, :mod:`warpmask.therapy.protocol`): per
    face, each cushion's E_leak and E_comf at equal strap force, and its least sealing strap force
    and peak pressure there."""
    fair = [r for r in compared if r["compare"].get("fair_winners")]
    if not fair:
        return []
    t = fair[0]["compare"]["therapy"]
    force, target = t["compare_strap_force_N"], t["seal_target_cmH2O"]
    lines = [
        "",
        "## The fair protocol (`warpmask compare`, `warpmask.therapy.protocol`)",
        "",
        "Every cushion from rest with its frame force-controlled along the mask axis, on the rigid face and on a "
        "soft-tissue layer of 0.05 MPa and 5 mm. **At equal strap force**: "
        f"{force:.3g} N for every cushion, no air, the paper's measures where each cushion carries that force. **At "
        f"the least strap force sealing {target:.3g} cmH2O**: that pressure on the air side, the strap force found by "
        "bisection over 0-60 N (– : none seals) and the peak contact pressure there. The tables above press every "
        "cushion to the same frame position (the paper's protocol), where a cushion that presses less wins by "
        "pressing less.",
    ]
    name = lambda label: "paper" if label == "reference" else (label or "none")  # noqa: E731
    for face in FAIR_FACES:
        rows = [r for r in fair if face in r["compare"]["fair_winners"]]
        if not rows:
            continue
        lines += [
            "",
            f"### On the {face}",
            "",
            f"| case | E_leak at {force:.3g} N generic | inverted-face | designed | paper | least | E_comf generic | "
            "inverted-face | designed | paper | least | strap [N] sealing generic | inverted-face | designed | paper | "
            "least | peak [MPa] sealed generic | inverted-face | designed | paper | lowest |",
            "|---|" + "---:|---:|---:|---:|---|" * 4,
        ]
        wins = {}
        for r in rows:
            c = r["compare"]["cushions"]
            w = r["compare"]["fair_winners"][face]

            def cell(label, point, key, spec):
                p = ((c.get(label) or {}).get("fair") or {}).get(face, {}).get(point) or {}
                if key == "strap_force_N" and p:
                    return _strap(p.get(key))
                return "–" if p.get("error") and key != "strap_force_N" else _fmt(p.get(key), spec)

            groups = [
                ("equal_strap_force", "E_leak", ".4g", "equal_strap_force:E_leak"),
                ("equal_strap_force", "E_comf", ".4g", "equal_strap_force:E_comf"),
                ("sealing_strap_force", "strap_force_N", ".3g", "sealing_strap_force:strap_force"),
                ("sealing_strap_force", "max_pressure_MPa", ".3g", "sealing_strap_force:peak_pressure"),
            ]
            cells = []
            for point, key, spec, winner in groups:
                cells += [cell(label, point, key, spec) for label in CUSHIONS] + [name(w.get(winner))]
                wins.setdefault(winner, {}).setdefault(name(w.get(winner)), 0)
                wins[winner][name(w.get(winner))] += 1
            lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
        said = {
            "equal_strap_force:E_leak": f"least E_leak at {force:.3g} N",
            "equal_strap_force:E_comf": f"least E_comf at {force:.3g} N",
            "sealing_strap_force:strap_force": f"seals {target:.3g} cmH2O with the least strap force",
            "sealing_strap_force:peak_pressure": "lowest peak pressure when sealed",
        }
        lines += [""] + [
            f"- {said[k]} in {len(rows)} cases: "
            + ", ".join(f"{label} {n}" for label, n in sorted(v.items(), key=lambda kv: -kv[1]))
            + "."
            for k, v in wins.items()
        ]
    return lines


def seal_table(compared: list, *, tissue: tuple | None = None) -> list:
    """Per case: each cushion's predicted highest sealed pressure and least strap force sealing
    the target (``warpmask compare``'s seal columns, :mod:`warpmask.therapy.seal`); ``tissue``: the
    fits were on that soft-tissue layer (E_t [MPa], h [mm])."""
    sealed = [r for r in compared if r["compare"].get("therapy")]
    if not sealed:
        return []
    t = sealed[0]["compare"]["therapy"]
    face = (
        "the rigid face"
        if tissue is None
        else f"a soft-tissue layer of {tissue[0]:g} MPa and {tissue[1]:g} mm over the face "
        f"(`--tissue {tissue[0]:g} {tissue[1]:g}`)"
    )
    frame = (
        "with the scene's frame where the scene places it (displacement control)"
        if t["strap_force_N"] is None
        else f"with a {t['strap_force_N']:.3g} N strap"
    )
    lines = [
        "",
        "## Seal under therapy (`warpmask compare`, `warpmask.therapy.seal`)"
        + ("" if tissue is None else ": on soft tissue"),
        "",
        f"The same cushions fitted on {face} under the CPAP pressure on their air side ({t['load']} load). **Highest "
        "sealed pressure**: the",
        "highest pressure [cmH2O] at which every profile's peak contact pressure exceeds the air pressure and the "
        "sealed bands close",
        f"into a ring, {frame}, by bisection over 0-40 cmH2O (0: it leaks at any pressure, because some profile has no "
        "contact",
        "pressure left). **Least strap force**: the least strap force [N] with which it seals "
        f"{t['seal_target_cmH2O']:.3g} cmH2O, the frame",
        "sliding along the mask axis until the strap force balances the cushion's reaction plus the air on the "
        "connector opening,",
        "by bisection over 0-60 N (– : it does not seal in that range). The designed cushion is optimised for the "
        "paper's",
        'measures on the rigid face, not for the seal; `[design] objective = "seal"` designs for the seal (README).',
        "",
        "| case | highest sealed [cmH2O] generic | inverted-face | designed | paper | least strap [N] for "
        f"{t['seal_target_cmH2O']:.3g} cmH2O generic | inverted-face | designed | paper | seals with least strap |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    wins = {}
    for r in sealed:
        c = r["compare"]["cushions"]
        seal = lambda label: (c.get(label) or {}).get("seal") or {}  # noqa: E731
        high = [_sealed(seal(label).get("highest_sealed_pressure_cmH2O")) for label in CUSHIONS]
        least = [_strap(seal(label).get("least_sealing_strap_force_N")) for label in CUSHIONS]
        w = r["compare"]["winners"].get("seal")
        wins[w] = wins.get(w, 0) + 1
        lines.append(
            f"| {r['label']} | {' | '.join(high)} | {' | '.join(least)} | "
            f"{('paper' if w == 'reference' else w) or 'none'} |"
        )
    counts = ", ".join(
        f"{('paper' if k == 'reference' else k) or 'none'} {v}" for k, v in sorted(wins.items(), key=lambda kv: -kv[1])
    )
    return lines + [
        "",
        f"Seals {t['seal_target_cmH2O']:.3g} cmH2O with the least strap force in {len(sealed)} cases: {counts}.",
    ]


def _sealed(value) -> str:
    """A highest sealed pressure: – where the cushion was not evaluated, 'fit failed' where a fit
    of the search did not converge (NaN)."""
    if value is None:
        return "–"
    return "fit failed" if value != value else format(value, ".3g")


def _strap(value) -> str:
    return "–" if value is None or value == float("inf") else format(value, ".3g")


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", type=Path, default=Path("docs/results.md"))
    parser.add_argument(
        "--runs", type=Path, default=Path("out/design_results"), help="folder of the per-case outputs (resumable)"
    )
    parser.add_argument("--faces-dir", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--gradient", choices=["adjoint", "tape"], default="adjoint")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--timeout", type=float, default=1800.0)
    parser.add_argument("--only", nargs="*", default=None, help="labels of the cases to run")
    parser.add_argument(
        "--hold-force",
        type=float,
        default=0.0,
        metavar="W",
        help="design with the initial frame force held at this weight (warpmask design --hold-force; 0: off)",
    )
    parser.add_argument(
        "--place",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="choose each cushion's size and placement before its shape (warpmask design's default; --no-place: "
        "design the shape from the cushion as placed, as before the placement search)",
    )
    parser.add_argument("--no-compare", action="store_true", help="design only: no `warpmask compare` of the cases")
    parser.add_argument(
        "--tissue",
        nargs="*",
        default=None,
        metavar="LABEL",
        help=f"also compare the cases LABEL (none given: every case) on a soft-tissue layer (E_t, h = {TISSUE}) "
        "for a second seal table",
    )
    args = parser.parse_args(argv)
    data = Path(os.environ["WARPMASK_DATA"]) if os.environ.get("WARPMASK_DATA") else None
    faces = args.faces_dir or (data / "faces" if data and (data / "faces").is_dir() else None)
    cases = list_cases(faces, data, SHIPPED)
    if args.only:
        cases = [c for c in cases if c["label"] in args.only]
    header = run_header(
        args.device,
        steps=args.steps,
        gradient=args.gradient,
        hold_force=args.hold_force,
        place=args.place,
        load_start=load_average(),
    )
    rows = []
    for case in cases:
        rows.append(run_case(case, args.runs, args))
        r = rows[-1]
        print(
            f"{r['label']}: {r['status']}"
            + (
                f" E_leak {-r['E_leak_reduction_pct']:+.0f} %, E_comf {-r['E_comf_reduction_pct']:+.0f} % in "
                f"{r['time_s']:.0f} s"
                if "time_s" in r
                else f" {r.get('error', '')}"
            ),
            flush=True,
        )
        write_report(rows, args.out, header, finished=False)
    header["load_end"] = load_average()
    write_report(rows, args.out, header, finished=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
