"""The shipped clinical scene on the default headform and on shared faces: does its designed cushion
seal the seal target with less strap force and a lower peak pressure than the generic and
inverted-face cushions?

    WARPMASK_DATA=/path/to/data python tools/bench.py clinical --out docs/clinical.md

For each face of ``--faces`` (``default``: the scene's own medium headform; any other name: that
shared face, ``${WARPMASK_DATA}/faces/NAME.ply``, given to the scene as ``[face] path`` with the
landmarks read from it and the shared face model as the fallback), the shipped ``clinical``
scene (``warpmask/scenes/clinical.toml``: a 20 N strap, a 0.05 MPa, 5 mm soft-tissue layer, the
seal objective with a comfort term at the held strap force) goes through ``warpmask compare``:
its cushion designed, then the generic (the template as placed), inverted-face and designed
cushions evaluated by the fair protocol (:mod:`warpmask.therapy.protocol`) from rest, on the
soft-tissue layer and on the rigid face.  Each face's ``compare.json`` and ``compare.md`` go to
``--runs DIR/<face>/``; a face whose ``compare.json`` is there is read back (resumable).

The report (``--out`` and its JSON, rewritten after every face): per face and cushion, on the
soft-tissue layer, the least strap force that seals the target and the peak pressure there, and
at the equal 20 N strap the highest sealed pressure, the peak pressure and E_comf; on the rigid
face at the 20 N strap, E_leak, E_comf and the peak pressure.  *Wins* where the designed cushion
seals with less strap force and a lower peak pressure than both baselines.  Units: N, MPa,
cmH2O, MPa^2.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from tools.common import cell, public_path, run_header, run_lines, study_parser, write_json, write_text

SOFT, RIGID = "soft tissue", "rigid face"
EQUAL, SEALING = "equal_strap_force", "sealing_strap_force"
BASELINES = ("generic", "inverted-face")


def scene_for(face: str):
    """The clinical scene on ``face`` (``default``: its own headform)."""
    from warpmask.io.scene import load_scene_tables, scene_from_mapping

    tables = load_scene_tables("clinical")
    if face != "default":
        data = Path(os.environ.get("WARPMASK_DATA", "")) / "faces"
        tables["scene"]["name"] = f"clinical_{face}"
        tables["face"] = {"path": str(data / f"{face}.ply")}
        tables["landmarks"] = {
            "model": str(data / "ict_facekit_face_model.npz"),
            "expressions": str(data / "ict_facekit_face_expressions.npz"),
        }
    return scene_from_mapping(tables)


def run_face(face: str, runs: Path, device: str) -> dict:
    """The compare summary of the clinical scene on ``face`` (read back where it is in ``runs``)."""
    from warpmask.commands.compare import compare_scene, write_compare

    out = runs / face
    done, timed = out / "compare.json", out / "seconds.json"
    if not done.exists():
        start = time.perf_counter()
        comparison = compare_scene(scene_for(face), device=device)
        write_compare(comparison, out, plots=False)
        write_json(timed, {"seconds": time.perf_counter() - start})
    summary = json.loads(done.read_text())
    return {"face": face, "summary": summary, "seconds": json.loads(timed.read_text())["seconds"]}


def cushion_cells(cushion: dict) -> dict:
    """The report's columns of one cushion of a compare summary."""
    fair = cushion.get("fair") or {}

    def get(face, point, key):
        value = (fair.get(face) or {}).get(point, {}).get(key)
        return None if value is None or value != value or value == float("inf") else value

    return {
        "label": cushion["label"],
        "error": cushion.get("error"),
        "sealing_strap_N": get(SOFT, SEALING, "strap_force_N"),
        "sealing_peak_MPa": get(SOFT, SEALING, "max_pressure_MPa"),
        "sealing_error": (fair.get(SOFT) or {}).get(SEALING, {}).get("error"),
        "seal_notes": [
            note for point in (SEALING, EQUAL) if (note := (fair.get(SOFT) or {}).get(point, {}).get("note"))
        ],
        "soft_seal_cmH2O": get(SOFT, EQUAL, "seal_pressure_cmH2O"),
        "soft_peak_MPa": get(SOFT, EQUAL, "max_pressure_MPa"),
        "soft_E_comf": get(SOFT, EQUAL, "E_comf"),
        "rigid_E_leak": get(RIGID, EQUAL, "E_leak"),
        "rigid_E_comf": get(RIGID, EQUAL, "E_comf"),
        "rigid_peak_MPa": get(RIGID, EQUAL, "max_pressure_MPa"),
    }


def wins(cells: list) -> bool:
    """Whether the designed cushion seals with less strap force and a lower peak than every baseline
    (a baseline that does not seal is beaten on both)."""
    by = {c["label"]: c for c in cells}
    d = by.get("designed")
    if d is None or d["sealing_strap_N"] is None:
        return False
    for label in BASELINES:
        b = by.get(label)
        if b is None or b["sealing_strap_N"] is None:
            continue
        if not (d["sealing_strap_N"] < b["sealing_strap_N"] and d["sealing_peak_MPa"] < b["sealing_peak_MPa"]):
            return False
    return True


def markdown(header: dict, rows: list, finished: bool) -> str:
    won = sum(r["wins"] for r in rows)
    lines = [
        "# The clinical scene: seal and comfort at the patient's strap force",
        "",
        "Generated by `tools/clinical_study.py`; every number below was measured by that run (do not edit by hand).",
        "",
        *run_lines(header, finished),
        "- scene: `clinical` (`warpmask/scenes/clinical.toml`): a 20 N strap (force control), a 0.05 MPa, 5 mm "
        "soft-tissue layer, the seal objective at 20 cmH2O with E_comf at the held strap force, "
        f"{header['steps']} design steps; every cushion from rest by `warpmask compare`'s fair protocol",
        "- **sealing**: on the soft-tissue layer, the least strap force that seals 20 cmH2O and the peak contact "
        "pressure there; **at 20 N**: the highest pressure sealed at the 20 N strap, its peak pressure and E_comf "
        "(soft tissue), and E_leak, E_comf and the peak pressure on the rigid face; lower is better except the "
        "sealed pressure",
        f"- the designed cushion seals with less strap force and a lower peak pressure than the generic and "
        f"inverted-face cushions on **{won} of {len(rows)}** faces",
        "",
        "| face | cushion | sealing strap [N] | peak there [MPa] | sealed at 20 N [cmH2O] | peak at 20 N [MPa] | "
        "E_comf at 20 N [MPa²] | rigid E_leak | rigid E_comf [MPa²] | rigid peak [MPa] | notes |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        for c in r["cushions"]:
            notes = "; ".join(filter(None, [c["error"], c["sealing_error"], *c.get("seal_notes", [])]))
            if c["label"] == "designed":
                notes = "; ".join(filter(None, ["**wins**" if r["wins"] else "does not win", notes]))
            lines.append(
                f"| {r['face']} | {c['label']} | {cell(c['sealing_strap_N'], '.3g')} | "
                f"{cell(c['sealing_peak_MPa'], '.3g')} | {cell(c['soft_seal_cmH2O'], '.3g')} | "
                f"{cell(c['soft_peak_MPa'], '.3g')} | {cell(c['soft_E_comf'], '.3g')} | "
                f"{cell(c['rigid_E_leak'], '.4g')} | {cell(c['rigid_E_comf'], '.3g')} | "
                f"{cell(c['rigid_peak_MPa'], '.3g')} | {notes} |"
            )
    lines += ["", "Time per face: " + ", ".join(f"{r['face']} {r['seconds']:.0f} s" for r in rows) + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from warpmask.io.scene import load_scene

    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", type=Path, default=Path("docs/clinical.md"))
    parser.add_argument("--faces", nargs="*", default=["default"])
    parser.add_argument("--runs", type=Path, default=Path("out/clinical"), help="each face's compare output")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    shared = [f for f in args.faces if f != "default"]
    data = os.environ.get("WARPMASK_DATA")
    if shared and not (data and all((Path(data) / "faces" / f"{f}.ply").exists() for f in shared)):
        parser.error(f"the shared faces {shared} need WARPMASK_DATA with faces/NAME.ply")
    steps = load_scene("clinical").design.optimiser.max_steps
    header = run_header(args.device, steps=steps, faces=args.faces, runs=public_path(args.runs))
    rows = []
    for face in args.faces:
        run = run_face(face, args.runs, args.device)
        cushions = [cushion_cells(c) for c in run["summary"]["cushions"]]
        rows.append({"face": face, "cushions": cushions, "wins": wins(cushions), "seconds": run["seconds"]})
        print(f"clinical {face}: {'wins' if rows[-1]['wins'] else 'does not win'} ({run['seconds']:.0f} s)", flush=True)
        write_text(args.out, markdown(header, rows, finished=False))
        write_json(args.out.with_suffix(".json"), {"header": header, "finished": False, "faces": rows})
    write_text(args.out, markdown(header, rows, finished=True))
    write_json(args.out.with_suffix(".json"), {"header": header, "finished": True, "faces": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
