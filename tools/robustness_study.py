"""Scans as they come: shared faces perturbed as scans are, and faces drawn from the morphable
model with expressions, each designed or stopped with a clear error naming what is missing.

    WARPMASK_DATA=/path/to/data python tools/bench.py robustness --out docs/robustness.md

Each case is a face mesh written as a PLY file and given to a scene as a user would give it:
``[face] path`` and ``[cushion] template = "full-face"`` alone (the orientation, units and landmarks
are found from the geometry), then designed by :func:`warpmask.commands.design.run_design` with
``--steps`` optimiser steps (default 5: the set-up, the initial fit and the first steps are where a
scan fails; the rest of a design does not look at the scan again).

Perturbations of each ``--faces`` face (units: mm):

* ``rotation``: 90 and 180 degrees about x, y and z, and 45 and 135 degrees about a random axis;
* ``units``: the scan in metres and in centimetres;
* ``noise``: Gaussian noise of 0.1, 0.5 and 1 mm on every vertex;
* ``hole``: the triangles within 1, 5 and 20 mm of a point removed, on the forehead (off the
  cushion's path) and on the cheek beside the nose (on it);
* ``refined``: every triangle split in 4, once, twice and thrice (about 74,000, 295,000 and
  1.2 million triangles on the ICT faces);
* ``decimated``: simplified by quadric edge collapse to 8,000 and 2,000 triangles (trimesh's
  ``simplify_quadric_decimation``, which needs ``fast-simplification``: ``pip install ".[bench]"``);
* ``extra``: a sphere behind the face (the back of a head) and a cylinder below the chin (a neck),
  as separate pieces of the same mesh, and the face closed into one watertight surface (a whole
  head, :func:`closed_head`).

Open mouths: the shared jaw-open faces, as they are.  Sampled: ``--samples`` faces of the ICT-FaceKit
model (seed 1) with expressions drawn by ``--expression-sampler`` at intensities up to
``--expression-scale`` (:mod:`warpmask.face.expressions`: ``groups``, the default, shows up to three
of the groups a face makes together, jaw open, smiles, pucker and the rest, covering every shape of
the shared expression model; ``every`` sets all 53 at once), landmarks from the geometry as for a
scan.

Every scene names the shared morphable model as ``[landmarks] model`` (and its expressions), the
fallback where the landmarks cannot be read from the scan's profile nor from a smoothed copy
(:mod:`warpmask.face.model_fit`); ``--no-landmark-model`` leaves it out.  The sampled faces and
the perturbed ICT faces are faces of that model, so for them the fit is easier than for a scan of
a real person (the NIOSH headform is one).

``--shard K/N`` runs every N-th case from the K-th, to share a run between processes;
``--merge A.json B.json ...`` writes one report from the shards' JSONs (each shard's command,
commit and date listed).

Every case records ``designed`` (with its validity and its initial fit's status), or ``error``: a
clear error is one of the library's own (its message names the file and what is missing), any
other exception is a bug and is recorded as ``crash`` with its type.  Writes the markdown ``--out``
and a JSON beside it (same stem), rewritten after every case.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from tools.common import public_path, run_header, run_lines, study_parser, write_json, write_text

DEFAULT_FACES = ("ict_id01_neutral", "niosh_medium_face", "ict_id05_neutral")
OPEN_MOUTHS = ("ict_id01_jawopen050", "ict_id02_jawopen100", "ict_mean_jawopen050")


def _rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _without_ball(mesh, centre, radius):
    import trimesh

    near = np.linalg.norm(mesh.triangles_center - centre, axis=1) <= radius
    kept = trimesh.Trimesh(mesh.vertices, mesh.faces[~near], process=False)
    kept.remove_unreferenced_vertices()
    return kept


def closed_head(vertices, triangles, depth: float = 150.0):
    """An open face scan closed into one watertight surface (a whole head, as a scanner that
    goes around it gives): its rim extruded ``depth`` [mm] back along -z and capped by a fan, wound
    as the face is.  Returns vertices (N, 3) [mm] and triangles (M, 3)."""
    from warpmask.face.mesh import FaceMesh

    vertices, triangles = np.asarray(vertices, dtype=np.float64), np.asarray(triangles)
    rim = FaceMesh(vertices=vertices, triangles=triangles, name="face").boundary_edges  # directed as in its triangle
    ids = np.unique(rim)
    back = dict(zip(ids.tolist(), range(len(vertices), len(vertices) + len(ids)), strict=True))
    behind = vertices[ids] - [0.0, 0.0, depth]
    apex = len(vertices) + len(ids)
    rim = rim.tolist()
    walls = [[b, a, back[a]] for a, b in rim] + [[b, back[a], back[b]] for a, b in rim]
    cap = [[back[b], back[a], apex] for a, b in rim]
    return np.concatenate([vertices, behind, behind.mean(axis=0, keepdims=True)]), np.concatenate(
        [triangles, walls, cap]
    )


def _on_surface(mesh, point):
    return mesh.vertices[np.argmin(np.linalg.norm(mesh.vertices - point, axis=1))]


def perturbations(mesh, rng) -> list:
    """(kind, label, mesh) of every perturbation of a face (nose tip at the origin, +z out of it)."""
    import trimesh

    v, f = mesh.vertices, mesh.faces
    out = []
    for axis, name in ((0, "x"), (1, "y"), (2, "z")):
        for deg in (90, 180):
            out.append(("rotation", f"{deg} deg about {name}", v @ _rotation(np.eye(3)[axis], deg).T))
    random_axis = rng.normal(size=3)
    for deg in (45, 135):
        out.append(("rotation", f"{deg} deg about a random axis", v @ _rotation(random_axis, deg).T))
    out.append(("units", "metres", v * 1e-3))
    out.append(("units", "centimetres", v * 1e-1))
    for sigma in (0.1, 0.5, 1.0):
        out.append(("noise", f"{sigma} mm", v + rng.normal(scale=sigma, size=v.shape)))
    meshes = [(k, label, trimesh.Trimesh(x, f, process=False)) for k, label, x in out]
    forehead = _on_surface(mesh, np.array([0.0, 70.0, -20.0]))
    cheek = _on_surface(mesh, np.array([-30.0, -15.0, -20.0]))
    for where, centre in (("forehead, off the path", forehead), ("cheek, on the path", cheek)):
        for radius in (1.0, 5.0, 20.0):
            meshes.append(("hole", f"{radius:g} mm, {where}", _without_ball(mesh, centre, radius)))
    finer = mesh
    for level in (1, 2):
        finer = finer.subdivide()
        meshes.append(("refined", f"{len(finer.faces)} triangles", finer))
    for target in (8000, 2000):  # quadric edge collapse, as a scanner's export simplifies
        coarser = mesh.simplify_quadric_decimation(face_count=target)
        meshes.append(("decimated", f"{len(coarser.faces)} triangles", coarser))
    finest = finer.subdivide()  # not simplified down to 500,000: that leaves over 1 % slivers, a broken scan
    meshes.append(("refined", f"{len(finest.faces)} triangles", finest))
    back = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    back.apply_translation([0.0, 20.0, -150.0])
    neck = trimesh.creation.cylinder(radius=50.0, height=120.0)
    neck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    neck.apply_translation([0.0, -170.0, -90.0])
    meshes.append(("extra", "back of the head (a sphere)", trimesh.util.concatenate([mesh, back])))
    meshes.append(("extra", "a neck (a cylinder)", trimesh.util.concatenate([mesh, neck])))
    meshes.append(("extra", "closed into a whole head", trimesh.Trimesh(*closed_head(v, f), process=False)))
    return meshes


def clear_errors() -> tuple:
    from warpmask.design.map import DesignError
    from warpmask.face.landmarks import LandmarkError
    from warpmask.face.mesh import FaceInputError
    from warpmask.geometry.templates import TemplatePlacementError
    from warpmask.geometry.tetmesh import ShellGeometryError
    from warpmask.io.scene import SceneError

    return (SceneError, FaceInputError, LandmarkError, TemplatePlacementError, ShellGeometryError, DesignError)


def design_case(path: Path, steps: int, device: str, landmark_model: dict | None = None) -> dict:
    """Design the face file ``path`` as a user's scene would (``landmark_model``: its ``[landmarks]``
    model and expressions, the fallback where the profile cannot be read); the outcome as a row."""
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.design.settings import design_settings
    from warpmask.io.scene import scene_from_mapping

    row = {}
    start = time.perf_counter()
    try:
        scene = scene_from_mapping(
            {
                "scene": {"name": path.stem},
                "face": {"path": str(path)},
                "cushion": {"template": "full-face"},
                **({"landmarks": landmark_model} if landmark_model else {}),
            },
            source=path,
        )
        setup = setup_scene(scene, device=device)
        result = run_design(setup, design_settings(scene.design, steps=steps), solver_settings(scene.solver))
        face = result.setup.face  # placed again through the face model where the first placement could not start
        row["face_note"] = "; ".join(filter(None, [face.unit_note, face.orientation_note, face.landmark_note])) or None
        first, last = result.initial.terms[0], result.final.terms[0]
        row.update(
            outcome="designed",
            valid=not result.violations,
            violations=result.violations,
            initial_fit=result.initial.report.to_mapping(0)["status"] if result.initial.report else None,
            E_leak_change=last["E_leak"] / first["E_leak"] - 1.0 if first["E_leak"] else None,
        )
    except clear_errors() as exc:
        row.update(outcome="error", error=f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001 - anything else is a bug, recorded as such
        row.update(outcome="crash", error=f"{type(exc).__name__}: {exc}")
    row["seconds"] = time.perf_counter() - start
    return row


def write_report(rows: list, out: Path, header: dict, finished: bool, shards: list | None = None) -> None:
    """The markdown ``out`` and its JSON; ``shards``: the headers of the shard runs merged into ``rows``."""
    write_json(out.with_suffix(".json"), {"header": header, "finished": finished, "cases": rows, "shards": shards})
    kinds = {}
    for r in rows:
        k = kinds.setdefault(r["kind"], {"cases": 0, "designed": 0, "error": 0, "crash": 0})
        k["cases"] += 1
        k[r["outcome"]] += 1
    lines = [
        "# Scans as they come: the stress benchmark",
        "",
        *run_lines(header, finished),
        *[f"- shard {h['shard']}: `{h['command']}`, commit {h['commit']}, {h['date']}" for h in shards or []],
        f"- generated by `tools/robustness_study.py` (its docstring defines every case); {header['steps']} design steps"
        " a case",
        f"- sampled faces' expressions: `{header.get('expression_sampler', 'every')}` (up to"
        f" {header.get('expression_scale')}); landmark fallback `[landmarks] model`: "
        + ("the shared ICT-FaceKit model and its expressions" if header.get("landmark_model") else "none"),
        "",
        "Each case is a face file given to a scene with `[face] path` and the full-face template alone: orientation,"
        " units and landmarks found from the geometry. **designed**: set up, fitted and designed; **error**: stopped"
        " with one of the library's errors (its message below); **crash**: any other exception (a bug).",
        "",
        "| kind | cases | designed | error | crash |",
        "|---|---|---|---|---|",
    ]
    for kind, k in kinds.items():
        lines.append(f"| {kind} | {k['cases']} | {k['designed']} | {k['error']} | {k['crash']} |")
    lines += ["", "| face | kind | case | outcome | note or error | time [s] |", "|---|---|---|---|---|---|"]
    for r in rows:
        if r["outcome"] == "designed":
            note = ("valid" if r["valid"] else "violates " + "; ".join(r["violations"])) + (
                f"; {r['face_note']}" if r.get("face_note") else ""
            )
        else:
            note = r["error"].replace("|", "/").replace("\n", " ")
        lines.append(f"| {r['face']} | {r['kind']} | {r['case']} | {r['outcome']} | {note} | {r['seconds']:.1f} |")
    write_text(out, "\n".join(lines) + "\n")


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    import tempfile

    import trimesh

    parser = study_parser(__doc__, prog)
    parser.add_argument("--out", type=Path, default=Path("docs/robustness.md"))
    parser.add_argument("--faces", nargs="*", default=list(DEFAULT_FACES))
    parser.add_argument("--samples", type=int, default=64, help="faces drawn from the model with expressions")
    parser.add_argument("--expression-scale", type=float, default=1.0)
    parser.add_argument("--expression-sampler", choices=["groups", "every"], default="groups")
    parser.add_argument("--shard", default="0/1", help="K/N: run only every N-th case from the K-th (0-based)")
    parser.add_argument("--merge", nargs="+", type=Path, help="write --out from these shard JSONs (no designs)")
    parser.add_argument(
        "--no-landmark-model",
        action="store_true",
        help="no [landmarks] model: the landmarks from the scan's profile (or a smoothed copy) alone",
    )
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--kinds", nargs="*", default=None, help="only these kinds (rotation, units, ..., sampled)")
    args = parser.parse_args(argv)
    data = os.environ.get("WARPMASK_DATA")
    if not data:
        parser.error("the stress benchmark needs the shared faces: set WARPMASK_DATA")
    faces = Path(data) / "faces"
    if args.merge:
        stored = [json.loads(path.read_text()) for path in args.merge]
        shards = [{**part["header"], "finished": part["finished"]} for part in stored]
        rows = sorted(
            (row for part in stored for row in part["cases"]), key=lambda r: (r["kind"], r["face"], r["case"])
        )
        header = {**stored[0]["header"], **run_header(args.device), "shard": "merged"}
        write_report(rows, args.out, header, all(part["finished"] for part in stored), shards)
        print(public_path(str(args.out)))
        return 0
    shard, shards = (int(x) for x in args.shard.split("/"))
    try:
        import fast_simplification  # noqa: F401 - trimesh's quadric decimation, for the decimated scans
    except ImportError:
        parser.error('the decimated scans need fast-simplification: pip install ".[bench]"')
    header = run_header(
        args.device,
        steps=args.steps,
        samples=args.samples,
        expression_scale=args.expression_scale,
        expression_sampler=args.expression_sampler,
        landmark_model=not args.no_landmark_model,
        shard=args.shard,
    )
    model = None
    if not args.no_landmark_model:
        model = {
            "model": str(faces / "ict_facekit_face_model.npz"),
            "expressions": str(faces / "ict_facekit_face_expressions.npz"),
        }
    rows = []
    rng = np.random.default_rng(7)
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        cases = []
        for name in args.faces:
            mesh = trimesh.load(faces / f"{name}.ply", process=False)
            for k, (kind, label, perturbed) in enumerate(perturbations(mesh, rng)):
                cases.append((name, kind, label, perturbed, work / f"{name}_{k:02d}.ply"))
        for name in OPEN_MOUTHS:
            cases.append((name, "open mouth", "as shared", None, faces / f"{name}.ply"))
        if args.samples:
            from warpmask.commands.batch import sampled_faces
            from warpmask.face.expressions import ExpressionSampler

            jobs = sampled_faces(
                faces / "ict_facekit_face_model.npz",
                args.samples,
                seed=1,
                out=work / "sampled",
                expressions=faces / "ict_facekit_face_expressions.npz",
                expression_scale=args.expression_scale,
                expression_sampler=ExpressionSampler(args.expression_sampler),
            )
            cases += [(job.name, "sampled", job.source.partition("(")[2].rstrip(")"), None, job.path) for job in jobs]
        cases = [case for case in cases if not args.kinds or case[1] in args.kinds]
        for name, kind, label, perturbed, path in cases[shard::shards]:
            if perturbed is not None:
                perturbed.export(path, file_type="ply")
            row = {"face": name, "kind": kind, "case": label, **design_case(path, args.steps, args.device, model)}
            for key in ("error", "face_note"):  # the file's name, not this run's temporary folder
                if row.get(key):
                    row[key] = row[key].replace(str(path), path.name)
            rows.append(row)
            print(json.dumps(rows[-1]), flush=True)
            write_report(rows, args.out, header, finished=False)
    write_report(rows, args.out, header, finished=True)
    print(public_path(str(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
