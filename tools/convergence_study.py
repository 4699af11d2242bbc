"""The fit's measures under refinement: the contact field's spacing, the shell's resolution along
the surface and through its thickness, each with a Richardson estimate of the converged value.

    WARPMASK_DATA=/path/to/data python tools/bench.py convergence --out docs/convergence.md

Cases: the shipped ``default`` scene, ``face1_paper_initial`` (the paper's face and initial cushion)
and ``--faces`` shared faces with the full-face template (``$WARPMASK_DATA/faces/NAME.ply``), each
fitted from rest in tolerance mode at the library's solver settings.  Three refinement axes, each
from a base (by default the library's: n_u x n_t x n_h = 11 x 50 x 2, a 1 mm contact grid) by halvings
of one spacing:

* ``grid``: the contact distance grid's spacing h (``--spacings``, default 2, 1, 0.5 mm: 0.25 mm
  takes minutes a fit to set up on two CPU cores, for the grid spans the whole box of the shell);
* ``surface``: the shell's spacing along u and t together (n_u - 1, n_t) x 1, 2, 4;
* ``thickness``: the shell's layers, (n_h - 1) x 1, 2, 4.

Measured at each level: the paper's E_leak and E_comf; the total contact force [N]; the peak nodal
pressure [MPa]; the deepest penetration [mm] against the grid interpolant the solve used and against
the exact distance to the scan (:meth:`warpmask.face.distance.FaceQuery.signed_distance`, a
point-triangle distance query); and the refinement-converging measures of
:mod:`warpmask.sim.resolved_measures` (seal variation, RMS pressure, contact area).

Richardson: from the three levels f1, f2, f3 of an axis (spacing ratio 2), the observed order
p = log2((f1 - f2) / (f2 - f3)) and f_inf = f3 + (f3 - f2) / (2^p - 1), where the two differences
have the same sign and shrink (monotone convergence) with p >= 0.5 (a slower one would extrapolate
far beyond the levels); otherwise no estimate is made and the table gives the levels' spread
(max - min) / |f3| instead.  Each level's error is
|f - f_inf| / |f_inf|; the level at the library's defaults is starred.  An estimate from three levels
assumes the asymptotic range; the table gives the levels so the reader can judge.

Writes the markdown ``--out`` and a JSON beside it (same stem), rewritten after every case; a
``STEM_reading.md`` beside ``--out`` (the reading of the tables, written by hand) is included after
the header.  ``--render JSON`` rewrites the markdown from a stored JSON without fitting.
"""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path

from tools.common import (
    REPO_ROOT,
    cell,
    face_mapping,
    public_path,
    run_header,
    run_lines,
    study_parser,
    write_json,
    write_text,
)

BASE = {"n_u": 11, "n_t": 50, "n_h": 2, "grid_spacing": 1.0}  # the library's defaults
AXES = {  # axis: (what it refines, the level's settings from the base's and a refinement factor r = 1, 2, 4)
    "grid": ("contact grid spacing h [mm]", None),
    "surface": ("(n_u - 1, n_t) x r", lambda b, r: {"n_u": (b["n_u"] - 1) * r + 1, "n_t": b["n_t"] * r}),
    "thickness": ("(n_h - 1) x r", lambda b, r: {"n_h": (b["n_h"] - 1) * r + 1}),
}
MEASURES = (  # key in a level's row, label, number format
    ("E_leak", "E_leak", ".4g"),
    ("E_comf", "E_comf [MPa^2]", ".4g"),
    ("total_force_N", "total force [N]", ".4g"),
    ("max_pressure_MPa", "peak pressure [MPa]", ".4g"),
    ("penetration_exact_mm", "deepest penetration, exact distance [mm]", ".3g"),
    ("seal_variation", "seal variation [-]", ".4g"),
    ("rms_pressure_MPa", "RMS pressure [MPa]", ".4g"),
    ("contact_area_mm2", "contact area [mm^2]", ".4g"),
)
MIN_ORDER = 0.5  # below it the differences shrink too slowly to extrapolate from three levels
DEFAULT_FACES = ("ict_id01_neutral", "ict_id03_neutral", "niosh_medium_face")


def case_tables(case: dict) -> tuple[dict, Path | None]:
    from warpmask.io.scene import load_scene_tables, resolve_scene_path

    if "scene" in case:
        return load_scene_tables(case["scene"]), resolve_scene_path(case["scene"])
    return case["mapping"], None


def level_row(case: dict, settings: dict, device: str) -> dict:
    """Fit the case at one level's ``settings`` (n_u, n_t, n_h, grid_spacing) and measure it."""
    from warpmask.commands.fit import fit, solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.face.distance import FaceQuery
    from warpmask.io.scene import scene_from_mapping

    tables, source = case_tables(case)
    tables = copy.deepcopy(tables)
    tables.setdefault("discretisation", {}).update({k: settings[k] for k in ("n_u", "n_t", "n_h")})
    tables.setdefault("solver", {})["grid_spacing"] = settings["grid_spacing"]
    row = dict(settings)
    try:
        scene = scene_from_mapping(tables, source=source)
        setup = setup_scene(scene, device=device)
        start = time.perf_counter()
        result = fit(setup, solver_settings(scene.solver))
        row["fit_time_s"] = time.perf_counter() - start
        phi, _, rim = FaceQuery(setup.face, device=device).signed_distance(result.deformed)
        solve, meas = result.report.to_mapping(0), result.measures.to_mapping()
        row.update(
            tets=int(setup.model.tet_count),
            status=solve["status"],
            relative_residual=solve["relative_residual"],
            penetration_grid_mm=solve["max_penetration_mm"],
            penetration_exact_mm=float(max(0.0, -phi[~rim].min(initial=0.0))),
            **{k: meas[k] for k in ("E_leak", "E_comf", "total_force_N", "max_pressure_MPa")},
            **{k: meas["resolved"][k] for k in ("seal_variation", "rms_pressure_MPa", "contact_area_mm2")},
        )
    except Exception as exc:  # noqa: BLE001 - one level's failure is recorded, the study goes on
        row.update(status="error", error=f"{type(exc).__name__}: {exc}")
    return row


def richardson(values: list) -> dict | None:
    """The observed order and converged estimate of three levels at spacing ratio 2, and each
    level's relative error against the estimate; where the differences do not shrink
    monotonically or at an order below MIN_ORDER, no estimate but the levels' spread
    (max - min) / |f3|; None where a value is missing."""
    if len(values) != 3 or any(v is None or not math.isfinite(v) for v in values):
        return None
    f1, f2, f3 = values
    d1, d2 = f1 - f2, f2 - f3
    if d2 == 0.0:
        order, limit = None, f3
    elif d1 * d2 <= 0.0 or abs(d2) >= abs(d1):
        return {"order": None, "converged": None, "errors": [None] * 3, "spread": (max(values) - min(values)) / abs(f3)}
    else:
        order = math.log2(d1 / d2)
        if order < MIN_ORDER:  # barely shrinking differences: an extrapolation far beyond the levels
            return {
                "order": order,
                "converged": None,
                "errors": [None] * 3,
                "spread": (max(values) - min(values)) / abs(f3),
            }
        limit = f3 - d2 / (2.0**order - 1.0)
    errors = [abs(v - limit) / abs(limit) if limit else None for v in values]
    return {"order": order, "converged": limit, "errors": errors}


def study_case(case: dict, base: dict, spacings: list, device: str) -> dict:
    entry = {"case": case["label"], "axes": {}}
    base_row = None
    for axis, (_, levels) in AXES.items():
        rows = []
        factors = [1, 2, 4] if levels is not None else spacings
        for level in factors:
            settings = dict(base)
            if levels is None:
                settings["grid_spacing"] = float(level)
            else:
                settings.update(levels(base, level))
            if settings == base and base_row is not None:
                rows.append(base_row)
                continue
            row = level_row(case, settings, device)
            print(json.dumps({"case": case["label"], "axis": axis, **row}), flush=True)
            base_row = row if settings == base else base_row
            rows.append(row)
        entry["axes"][axis] = {"levels": rows, "richardson": _estimates(rows)}
    return entry


def _estimates(rows: list) -> dict:
    """Each measure's Richardson estimate over an axis's levels (None unless every level converged)."""
    ok = all(r.get("status") == "converged" for r in rows)
    return {k: richardson([r.get(k) for r in rows]) if ok else None for k, _, _ in MEASURES}


def write_report(entries: list, out: Path, header: dict, finished: bool) -> None:
    write_json(out.with_suffix(".json"), {"header": header, "finished": finished, "cases": entries})
    lines = [
        "# Convergence of the fit's measures under refinement",
        "",
        *run_lines(header, finished),
        "- generated by `tools/convergence_study.py` (its docstring defines every column);"
        " the base (level 1 of every axis) is n_u x n_t x n_h = {n_u} x {n_t} x {n_h} on a {grid_spacing:g} mm contact"
        " grid".format(**header["base"])
        + (" (the library's defaults)" if header["base"] == BASE else ""),
        "",
        "Each axis halves one spacing from the base: **grid** the contact field's spacing h; **surface** the"
        " shell's spacing along u and t ((n_u - 1, n_t) x r); **thickness** its layers ((n_h - 1) x r); the level at"
        " the library's defaults is starred. **Richardson**: the observed order and the converged estimate from the"
        " three levels, and in brackets each level's relative error against it; where the three levels do not"
        " converge monotonically no estimate is made, and the spread of the levels, (max - min) / |finest|, is"
        " given. The paper's E_leak and E_comf sum squared nodal forces and so fall with the node count by"
        " construction (surface axis); the seal variation,"
        " RMS pressure and contact area (`warpmask.sim.resolved_measures`) are their per-length, pressure-based"
        " analogues, reported beside them in every fit.",
        "",
    ]
    reading = out.with_name(f"{out.stem}_reading.md")  # the hand-written reading of the tables, if any
    if reading.is_file():
        lines += [reading.read_text().strip(), ""]
    for entry in entries:
        lines += [f"## {entry['case']}", ""]
        if "error" in entry:
            lines += [f"error: {entry['error']}", ""]
            continue
        for axis, data in entry["axes"].items():
            rows = data["levels"]
            labels = [_level_label(axis, r) for r in rows]
            lines += [
                f"### {axis}: {AXES[axis][0]}",
                "",
                "| measure | " + " | ".join(labels) + " | order | converged |",
                "|---" * (len(labels) + 3) + "|",
            ]
            for key, label, spec in MEASURES:
                rich = data["richardson"].get(key)
                cells = [cell(r.get(key), spec) for r in rows]
                if rich is not None:
                    cells = [c if e is None else f"{c} ({_percent(e)})" for c, e in zip(cells, rich["errors"])]
                if rich is None:
                    tail = ["–", "–"]
                elif rich["converged"] is None:
                    tail = ["–", f"– (spread {_percent(rich['spread'])})"]
                else:
                    tail = [cell(rich["order"], ".2f"), cell(rich["converged"], spec)]
                lines.append(f"| {label} | " + " | ".join(cells + tail) + " |")
            extra = [
                ("tets", "d"),
                ("status", "s"),
                ("relative_residual", ".1e"),
                ("penetration_grid_mm", ".3g"),
                ("fit_time_s", ".1f"),
            ]
            for key, spec in extra:
                lines.append(f"| {key} | " + " | ".join(cell(r.get(key), spec) for r in rows) + " | | |")
            errors = [f"{lab}: {r['error']}" for lab, r in zip(labels, rows) if "error" in r]
            lines += [""] + [f"- {e}" for e in errors] + ([""] if errors else [])
    write_text(out, "\n".join(lines) + "\n")


def _percent(e: float) -> str:
    return f"{100 * e:.2g} %" if e < 0.1 else f"{100 * e:.0f} %"


def _level_label(axis: str, row: dict) -> str:
    star = "*" if all(row.get(k) == v for k, v in BASE.items()) else ""
    if axis == "grid":
        return f"h = {row['grid_spacing']:g}{star}"
    if axis == "surface":
        return f"{row['n_u']} x {row['n_t']}{star}"
    return f"n_h = {row['n_h']}{star}"


def cases(names: list, data_root: Path | None, scene: str | None) -> list:
    if scene is not None:
        return [{"label": Path(scene).stem, "scene": scene}]
    out = [{"label": "default", "scene": "default"}]
    if data_root is None:
        return out
    out.append({"label": "face1_paper_initial", "scene": "face1_paper_initial"})
    for name in names:
        ply = data_root / "faces" / f"{name}.ply"
        out.append({"label": name, "mapping": face_mapping(ply, data_root)})
    return out


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    import os

    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "docs" / "convergence.md")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--faces", nargs="*", default=list(DEFAULT_FACES), help="shared face names (faces/NAME.ply)")
    parser.add_argument("--spacings", nargs=3, type=float, default=[2.0, 1.0, 0.5], help="grid spacings [mm]")
    parser.add_argument("--only", nargs="*", help="case labels to run (default: all)")
    parser.add_argument("--scene", help="one scene (a name or a file) instead of the cases above")
    parser.add_argument(
        "--base", nargs=3, type=int, metavar=("N_U", "N_T", "N_H"), help="the base shell (default 11 50 2)"
    )
    parser.add_argument("--render", type=Path, help="rewrite --out from this study JSON (no fits)")
    parser.add_argument("--base-spacing", type=float, default=BASE["grid_spacing"], help="the shell axes' grid [mm]")
    args = parser.parse_args(argv)
    if args.render:
        stored = json.loads(args.render.read_text())
        for entry in stored["cases"]:
            for data in entry.get("axes", {}).values():
                data["richardson"] = _estimates(data["levels"])
        write_report(stored["cases"], args.out, stored["header"], stored["finished"])
        print(public_path(str(args.out)))
        return 0
    data = os.environ.get("WARPMASK_DATA")
    todo = cases(args.faces, Path(data) if data else None, args.scene)
    if args.only:
        todo = [c for c in todo if c["label"] in args.only]
    base = dict(BASE, grid_spacing=args.base_spacing)
    if args.base:
        base.update(n_u=args.base[0], n_t=args.base[1], n_h=args.base[2])
    header = run_header(args.device, spacings_mm=args.spacings, base=base)
    entries = []
    for case in todo:
        entries.append(study_case(case, base, args.spacings, args.device))
        write_report(entries, args.out, header, finished=False)
    write_report(entries, args.out, header, finished=True)
    print(public_path(str(args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
