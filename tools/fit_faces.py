"""Fit the shipped scenes and every shared face mesh, and tabulate the results.

    WARPMASK_DATA=/path/to/data python tools/bench.py faces --out docs/fit_results.md

Cases, in order:

* the shipped ``default`` scene (the synthetic medium headform, full-face template);
* the shipped ``face1_paper_generic`` and ``face1_paper_initial`` scenes (need ``WARPMASK_DATA``);
* every ``$WARPMASK_DATA/faces/*.ply`` mesh (or ``--faces-dir``) with the full-face template, each
  scene built with :func:`warpmask.io.scene.scene_from_mapping` from ``[face] path`` and
  ``[cushion] template = "full-face"`` alone, so the landmarks are detected from the geometry as
  a user's scene would have them.

Every case runs in its own Python process (``--isolate none`` runs them in this one), so an
exception, a crash inside a native kernel or a time-out (``--timeout``) of one face is recorded
in the table and the sweep goes on.  The solve is the library's default: the scene's ``[solver]``
table over :class:`warpmask.sim.solver.SolverSettings` (tolerance mode, w_c = DEFAULT_CONTACT_WEIGHT).

Writes the markdown table ``--out`` and a JSON of the same results beside it (same stem,
``.json``), both atomically; they are rewritten after each case (marked "in progress") so that
an interrupted sweep leaves the cases done so far.  Times are wall-clock seconds of a single
run (the machine's load average is recorded with them).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

from tools.common import (
    list_cases,
    load_average,
    public_path,
    run_header,
    study_env,
    study_parser,
    write_json,
    write_text,
)

STATUS_ERROR = "error"


# -- cases --------------------------------------------------------------------------------------
def reference_landmarks(face_file: str | None) -> dict:
    """The landmarks of ``landmarks.json`` beside a face file (the shared faces' own), by our names."""
    if not face_file:
        return {}
    path = Path(face_file).with_name("landmarks.json")
    try:
        entry = json.loads(path.read_text())["files"][Path(face_file).stem]["landmarks"]
    except (OSError, KeyError, ValueError, TypeError):
        return {}
    from warpmask.face.landmarks import Landmarks

    names = {f: f for f in Landmarks.names()} | dict(Landmarks.ALIASES)
    import numpy as np

    return {names[k]: np.asarray(v, dtype=float) for k, v in entry.items() if k in names}


def _where(exc: BaseException) -> str:
    """The innermost warpmask frame of a traceback (module:function:line), else the innermost."""
    frames = traceback.extract_tb(exc.__traceback__)
    for fr in reversed(frames):
        if f"{os.sep}warpmask{os.sep}" in fr.filename or f"{os.sep}kernels{os.sep}" in fr.filename:
            return f"{Path(fr.filename).name}:{fr.name}:{fr.lineno}"
    return f"{Path(frames[-1].filename).name}:{frames[-1].name}:{frames[-1].lineno}" if frames else ""


def run_case(case: dict, device: str) -> dict:
    """Set up, fit and measure one case; never raises (an error is part of the record)."""
    record = {
        "label": case["label"],
        "kind": case["kind"],
        "face": case["label"],
        "cushion": None,
        "status": STATUS_ERROR,
    }
    if "face_file" in case:
        record["face_file"] = case["face_file"]
    if "missing" in case:
        record["error"] = {"type": "MissingInput", "message": case["missing"], "stage": "inputs", "where": ""}
        return record
    stage = "scene"
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            import numpy as np
            import warp as wp

            wp.config.quiet = True
            wp.config.log_level = wp.LOG_WARNING
            from warpmask.commands.fit import fit, solver_settings
            from warpmask.commands.placement import setup_scene
            from warpmask.io.scene import load_scene, scene_from_mapping

            if "scene" in case:
                scene = load_scene(case["scene"])
            else:
                record["scene_mapping"] = case["mapping"]
                scene = scene_from_mapping(case["mapping"])
            record["scene"] = scene.name
            record["cushion"] = scene.cushion.source.value
            if scene.face.path is not None:
                record["face"] = Path(scene.face.path).stem
                record.setdefault("face_file", str(scene.face.path))
            else:
                record["face"] = f"headform {scene.face.headform}"
            stage = "setup (face, landmarks, cushion placement, tet mesh)"
            t0 = time.perf_counter()
            setup = setup_scene(scene, device=device)
            record["setup_time_s"] = time.perf_counter() - t0
            record["face"] = setup.face.name if "scene" in case else record["face"]
            record["cushion"] = setup.design.name
            record["tets"] = int(setup.model.tet_count)
            record["nodes"] = int(setup.model.node_count)
            if setup.landmarks is not None:
                found = {k: np.asarray(v, dtype=float) for k, v in setup.landmarks.to_mapping().items()}
                record["landmarks_mm"] = {k: v.round(3).tolist() for k, v in found.items()}
                ref = reference_landmarks(record.get("face_file"))
                if ref:
                    dev = {k: float(np.linalg.norm(found[k] - ref[k])) for k in found if k in ref}
                    record["landmark_deviation_mm"] = dev
            stage = "fit (grid, solve, measures)"
            settings = solver_settings(scene.solver)
            record["solver"] = {
                "mode": settings.mode.value,
                "contact_weight_N_per_mm": settings.contact_weight,
                "tolerance": settings.tolerance,
                "newton_iterations_max": settings.newton_iterations,
                "cg_iterations_max": settings.cg_iterations,
                "grid_spacing_mm": settings.grid_spacing,
            }
            t0 = time.perf_counter()
            result = fit(setup, settings)
            record["fit_time_s"] = time.perf_counter() - t0
            solve = result.report.to_mapping(0)
            meas = result.measures.to_mapping()
            record.update(
                status=solve["status"],
                relative_residual=solve["relative_residual"],
                max_penetration_mm=solve["max_penetration_mm"],
                newton_iterations=solve["newton_iterations"],
                pcg_iterations=solve["cg_iterations"],
                solve_time_s=solve["time_s"],
                contact_force_norm_N=solve["contact_force_norm_N"],
                energy_Nmm=solve["energy_Nmm"],
                E_leak=meas["E_leak"],
                E_comf=meas["E_comf"],
                total_force_N=meas["total_force_N"],
                max_pressure_MPa=meas["max_pressure_MPa"],
                contact=meas["status"],
            )
        except Exception as exc:  # every failure is a result of this case
            record["status"] = STATUS_ERROR
            record["error"] = {"type": type(exc).__name__, "message": str(exc), "stage": stage, "where": _where(exc)}
        record["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]
    record["total_time_s"] = time.perf_counter() - start
    return record


def run_isolated(case: dict, device: str, timeout: float) -> dict:
    """run_case in a child Python process: a crash or a time-out is recorded, not raised."""
    with tempfile.TemporaryDirectory(prefix="fit_faces_") as tmp:
        spec, out = Path(tmp) / "case.json", Path(tmp) / "result.json"
        spec.write_text(json.dumps(case))
        cmd = [sys.executable, "-m", "tools.fit_faces", "--worker", str(spec), str(out), "--device", device]
        start = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=study_env())
            why = None if proc.returncode == 0 else f"worker exited with code {proc.returncode}"
            tail = proc.stderr[-2000:]
        except subprocess.TimeoutExpired as exc:
            why = f"timed out after {timeout:.0f} s"
            tail = (exc.stderr or b"")[-2000:]
            tail = tail.decode(errors="replace") if isinstance(tail, bytes) else tail
        if out.is_file():
            record = json.loads(out.read_text())
            if why and record.get("status") != STATUS_ERROR:
                record["note"] = why
            return record
        return {
            "label": case["label"],
            "kind": case["kind"],
            "face": case["label"],
            "face_file": case.get("face_file"),
            "cushion": None,
            "status": STATUS_ERROR,
            "error": {
                "type": "WorkerFailed",
                "message": f"{why}; stderr: {tail.strip()[-600:]}",
                "stage": "process",
                "where": "",
            },
            "total_time_s": time.perf_counter() - start,
        }


# -- output -------------------------------------------------------------------------------------
def _num(value, fmt: str) -> str:
    if value is None:
        return "—"
    return format(value, fmt)


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def to_markdown(doc: dict) -> str:
    rows = doc["results"]
    m = doc["machine"]
    lines = ["# Fit results: shipped scenes and shared faces", ""]
    if not doc["complete"]:
        lines += [f"**Run in progress or interrupted: {len(rows)} of {doc['case_count']} cases done.**", ""]
    lines += [
        "Generated by `tools/fit_faces.py`; every number below was measured by that run (do not edit by hand).",
        "",
        f"- command: `{doc['command']}`",
        f"- date: {doc['date']} (run took {doc.get('wall_time_s', 0.0):.0f} s); code: {doc['provenance']}",
        f"- machine: {m['cpu_model']}, {m['logical_cpus']} logical CPUs ({m['usable_cpus']} usable), {m['platform']}",
        f"- software: Python {m['python']}, Warp {m['warp']}, device `{doc['device']}`",
        f"- load average (1, 5, 15 min) at start / end: {doc['load_start']} / {doc.get('load_end')}",
        f"- solver: the library default per scene (tolerance mode, relative residual <= {doc['tolerance']:g}, "
        f"w_c = {doc['contact_weight']:g} N/mm, at most {doc['newton_cap']} Newton iterations, unless a scene's "
        "[solver] says otherwise)",
        f"- isolation: {doc['isolation']}",
        "",
    ]
    ok = [r for r in rows if r["status"] != STATUS_ERROR]
    conv = [r for r in rows if r["status"] == "converged"]
    lines += [
        f"{len(rows)} cases: {len(conv)} converged, {len(ok) - len(conv)} solved without converging, "
        f"{len(rows) - len(ok)} failed.",
        "",
    ]
    head = [
        "face",
        "cushion",
        "#tets",
        "status",
        "rel. residual",
        "max pen. [mm]",
        "Newton / PCG",
        "solve [s]",
        "E_leak",
        "E_comf [MPa²]",
        "total force [N]",
        "max pressure [MPa]",
    ]
    align = ["---", "---", "---:", "---"] + ["---:"] * (len(head) - 4)
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
    for r in rows:
        if r["status"] == STATUS_ERROR:
            err = r["error"]
            cells = [
                r["face"],
                r.get("cushion") or "—",
                _num(r.get("tets"), "d"),
                f"**error**: {err['type']} (see Failures)",
            ] + ["—"] * 8
        else:
            status = r["status"] + (f" ({r['note']})" if r.get("note") else "")
            cells = [
                r["face"],
                r["cushion"],
                _num(r["tets"], "d"),
                status,
                _num(r["relative_residual"], ".2e"),
                _num(r["max_penetration_mm"], ".3f"),
                f"{r['newton_iterations']} / {r['pcg_iterations']}",
                _num(r["solve_time_s"], ".2f"),
                _num(r["E_leak"], ".4g"),
                _num(r["E_comf"], ".3e"),
                _num(r["total_force_N"], ".2f"),
                _num(r["max_pressure_MPa"], ".3f"),
            ]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    failed = [r for r in rows if r["status"] == STATUS_ERROR]
    if failed:
        lines += ["", "## Failures", ""]
        for r in failed:
            e = r["error"]
            where = f" at `{e['where']}`" if e.get("where") else ""
            lines.append(
                f"- **{r['face']}** ({r.get('face_file') or r['label']}): `{e['type']}` during {e['stage']}{where}: "
                f"{_cell(e['message'])}"
            )
    warned = [r for r in rows if r.get("warnings")]
    if warned:
        lines += ["", "## Warnings", ""]
        for r in warned:
            for w in r["warnings"]:
                lines.append(f"- {r['face']}: {_cell(w)}")
    detected = [r for r in rows if r.get("landmark_deviation_mm")]
    if detected:
        names = list(detected[0]["landmark_deviation_mm"])
        lines += [
            "",
            "## Detected landmarks against `landmarks.json`",
            "",
            "Distance [mm] between each landmark detected from the geometry (what the template was placed from) "
            "and the one listed for the file in the faces folder's `landmarks.json`.",
            "",
            "| face | " + " | ".join(names) + " | max |",
            "|---|" + "---:|" * (len(names) + 1),
        ]
        for r in detected:
            d = r["landmark_deviation_mm"]
            lines.append(
                f"| {r['face']} | " + " | ".join(_num(d.get(n), ".1f") for n in names) + f" | {max(d.values()):.1f} |"
            )
    lines += [
        "",
        "## Columns",
        "",
        "- **face**: the face mesh (file stem; `headform_medium` is the synthetic default face); face1 is the paper's "
        "face, "
        "pressed toward the connector as the paper's code does. **cushion**: the design placed on it.",
        "- **status**: the solve's `SolveStatus`; **rel. residual**: ||f_free|| / ||f_contact|| at the end of the "
        "solve.",
        "- **max pen.**: the deepest node below the skin (-min phi over free nodes, phi from the solver's distance "
        "grid).",
        "- **Newton / PCG**: Newton iterations and PCG iterations summed over them; **solve**: wall-clock time of the "
        "solve alone (the distance grid, the set-up and the measures are in the JSON: `setup_time_s`, `fit_time_s`).",
        "- **E_leak**, **E_comf**: the paper's Eq. 12 and 13 (`warpmask.sim.measures`); **total force**: the magnitude "
        "of the "
        "summed elastic nodal forces on the contact surface; **max pressure**: the largest nodal |f| / A there.",
        "",
        f"JSON with every field (landmarks, set-up and fit times, energies, errors): `{doc['json']}`.",
        "",
    ]
    return "\n".join(lines)


def write_outputs(doc: dict, md_path: Path, json_path: Path) -> None:
    write_json(json_path, doc)
    write_text(md_path, to_markdown(doc))


# -- main ---------------------------------------------------------------------------------------
def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", default="docs/fit_results.md", help="markdown file (the JSON goes beside it)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--faces-dir", default=None, help="folder of *.ply faces (default: $WARPMASK_DATA/faces)")
    parser.add_argument(
        "--only", nargs="+", default=None, help="run only the cases with these labels (scene names or face file stems)"
    )
    parser.add_argument(
        "--isolate",
        choices=["process", "none"],
        default="process",
        help="one Python process per case (default) or all in this one",
    )
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per case with --isolate process")
    parser.add_argument("--worker", nargs=2, metavar=("CASE_JSON", "RESULT_JSON"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        case = json.loads(Path(args.worker[0]).read_text())
        record = run_case(case, args.device)
        Path(args.worker[1]).write_text(json.dumps(record))
        return 0

    from warpmask.io.paths import data_root
    from warpmask.sim.solver import SolverSettings

    root = data_root()
    faces_dir = Path(args.faces_dir) if args.faces_dir else (root / "faces" if root is not None else None)
    cases = list_cases(faces_dir, root)
    if args.only:
        cases = [c for c in cases if c["label"] in args.only]
    md_path = Path(args.out)
    json_path = md_path.with_suffix(".json")
    defaults = SolverSettings()
    doc = {
        **run_header(args.device),
        "isolation": "one Python process per case" if args.isolate == "process" else "all cases in one process",
        "tolerance": defaults.tolerance,
        "contact_weight": defaults.contact_weight,
        "newton_cap": defaults.newton_iterations,
        "units": {"length": "mm", "force": "N", "pressure": "MPa", "energy": "N mm", "time": "s"},
        "load_start": load_average(),
        "case_count": len(cases),
        "complete": False,
        "json": str(json_path),
        "results": [],
    }
    start = time.perf_counter()
    for case in cases:
        print(f"[{len(doc['results']) + 1}/{len(cases)}] {case['label']} ...", flush=True)
        record = (
            run_isolated(case, args.device, args.timeout) if args.isolate == "process" else run_case(case, args.device)
        )
        if record.get("face_file"):
            record["face_file"] = public_path(record["face_file"])
        doc["results"].append(record)
        if record["status"] == STATUS_ERROR:
            print(f"    error: {record['error']['type']}: {record['error']['message'][:200]}", flush=True)
        else:
            print(
                f"    {record['status']}, residual {record['relative_residual']:.2e}, penetration "
                f"{record['max_penetration_mm']:.3f} mm, "
                f"{record['newton_iterations']}/{record['pcg_iterations']} it, {record['solve_time_s']:.2f} s",
                flush=True,
            )
        doc["wall_time_s"] = time.perf_counter() - start
        doc["load_end"] = load_average()
        write_outputs(doc, md_path, json_path)
    doc["complete"] = True
    write_outputs(doc, md_path, json_path)
    print(f"wrote {md_path} and {json_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
