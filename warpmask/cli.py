"""The ``warpmask`` command line.

``warpmask mesh SCENE --out DIR`` builds the scene's cushion and writes its tet mesh, the cushion
surface and the watertight shell; ``warpmask fit SCENE --out DIR`` presses it onto the face and
measures leakage and comfort; ``warpmask design SCENE --out DIR`` optimises it; ``warpmask compare SCENE --out DIR``
evaluates it beside the generic and inverted-face baselines; ``warpmask mould DESIGN_DIR --out DIR`` builds a
casting mould for a designed cushion; ``warpmask batch FACES --out DIR`` designs
one template's cushion on many faces (``--ray``: on a Ray cluster); ``warpmask scenes`` lists the shipped scenes.  SCENE is a TOML
file or the name of a shipped scene (``default`` is the built-in headform with a full-face cushion).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np


def _therapy_args(p) -> None:
    p.add_argument("--pressure", type=float, default=None, help="CPAP pressure [cmH2O] on the cushion's air side (sets the scene's [therapy] pressure)")
    p.add_argument("--strap-force", type=float, default=None, help="strap force [N] along the mask axis: the frame slides until it balances (default: the scene's, else the frame stays placed)")
    p.add_argument("--tissue", type=float, nargs=2, default=None, metavar=("E_T", "H"), help="a soft-tissue layer over the face: Young's modulus [MPa] and thickness [mm] (sets the scene's [tissue])")


def _device_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cpu", help="Warp device, e.g. cpu or cuda:0 (default: cpu)")


def _record_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("records (see warpmask.records.rerun and warpmask.records.usd)")
    g.add_argument("--rerun", metavar="FILE.rrd", default=None, help="write a Rerun recording (open it with `rerun FILE.rrd`)")
    g.add_argument("--rerun-spawn", action="store_true", help="start a Rerun viewer and stream the run to it")
    g.add_argument("--rerun-connect", metavar="ADDR", default=None, help="stream to a running Rerun viewer (host:port or a rerun+http:// URL)")
    g.add_argument("--usd", metavar="FILE.usd[a|c]", default=None, help="write a USD stage (mm, +Y up, one time code per step)")


def _check_records(args) -> None:
    from warpmask.records.base import check_record_paths

    check_record_paths(rerun=args.rerun, usd=args.usd)


def _open_recorders(args, setup, kind: str):
    from warpmask.records.base import open_recorders

    return open_recorders(setup, kind=kind, rerun=args.rerun, rerun_spawn=args.rerun_spawn, rerun_connect=args.rerun_connect, usd=args.usd)


def _cmd_scenes(args) -> int:
    from warpmask.io.scene import builtin_scenes

    for name in builtin_scenes():
        print(name)
    return 0


def _cmd_mesh(args) -> int:
    from warpmask.io.export import atomic_write, export_cushion, write_tetmesh
    from warpmask.commands.placement import setup_scene
    from warpmask.io.scene import load_scene
    from warpmask.geometry.tetmesh import tet_volumes

    start = time.perf_counter()
    scene = load_scene(args.scene)
    setup = setup_scene(scene, device=args.device)
    model = setup.model
    out = Path(args.out)
    rest = model.rest_numpy(0)
    files = {"tetmesh": str(write_tetmesh(out / "tetmesh.npz", rest, model.topology, setup.design.thickness))}
    files.update({k: str(v) for k, v in export_cushion(setup.design, out, formats=args.format, device=args.device).items()})
    vol = tet_volumes(rest, model.topology.tets)
    grid = model.topology.surface_grid
    phi, _, rim = model.faces[0].signed_distance(rest[grid.ravel()])
    ridge = model.topology.surface_grid[:, model.resolution.n_u // 2]
    ridge_phi, _, _ = model.faces[0].signed_distance(rest[ridge])
    report = {
        "scene": scene.name,
        "device": str(model.device),
        "units": {"length": "mm", "volume": "mm^3"},
        "face": {"name": setup.face.name, "vertices": int(setup.face.vertices.shape[0]), "triangles": int(setup.face.triangles.shape[0])},
        "cushion": setup.design.name,
        "resolution": {"n_u": model.resolution.n_u, "n_t": model.resolution.n_t, "n_h": model.resolution.n_h},
        "nodes": int(model.node_count),
        "tets": int(model.topology.tet_count),
        "fixed_nodes": int(model.topology.fixed.sum()),
        "frame_relaxation_sweeps": int(model.sweeps[0]),
        "rest_volume_min_mm3": float(vol.min()),
        "rest_volume_total_mm3": float(vol.sum()),
        "ridge_signed_distance_mm": {"min": float(ridge_phi.min()), "max": float(ridge_phi.max())},
        "rest_penetration_max_mm": float(max(0.0, -phi[~rim].min())) if (~rim).any() else 0.0,
        "landmarks_mm": None if setup.landmarks is None else {k: np.asarray(v).tolist() for k, v in setup.landmarks.to_mapping().items()},
        "design": setup.design.to_mapping(),
        "files": files,
        "time_s": time.perf_counter() - start,
    }
    atomic_write(out / "mesh.json", lambda tmp: tmp.write_text(json.dumps(report, indent=2)))
    print(
        f"{scene.name}: {report['tets']} tets, {report['nodes']} nodes, min rest volume {vol.min():.3g} mm^3, "
        f"ridge {ridge_phi.min():+.2f}..{ridge_phi.max():+.2f} mm from the skin -> {out}"
    )
    return 0


def _cmd_fit(args) -> int:
    from warpmask.commands.fit import fit, solver_settings, write_fit
    from warpmask.commands.placement import setup_scene
    from warpmask.io.scene import load_scene

    start = time.perf_counter()
    _check_records(args)
    scene = _with_therapy(load_scene(args.scene), args)
    setup = setup_scene(scene, device=args.device, design=_design_file(args.design))
    settings = solver_settings(scene.solver, contact_weight=args.contact_weight, tolerance=args.tolerance)
    recorders = _open_recorders(args, setup, "fit")
    result = fit(setup, settings)
    if recorders:
        from warpmask.records.base import frame_from_fit

        recorders.step(frame_from_fit(result))
    records = recorders.close()
    summary = write_fit(result, Path(args.out), dump=args.dump, extra={"time_total_s": time.perf_counter() - start}, records=records)
    solve, meas = summary["solve"], summary["measures"]
    comf = "undefined (no contact)" if meas["E_comf"] is None else f"{meas['E_comf']:.4g}"
    print(
        f"{scene.name}: {solve['status']}, relative residual {solve['relative_residual']:.2e}, "
        f"max penetration {solve['max_penetration_mm']:.3f} mm, {solve['newton_iterations']} Newton / "
        f"{solve['cg_iterations']} CG iterations in {solve['time_s']:.2f} s; E_leak {meas['E_leak']:.4g}, E_comf {comf} -> {args.out}"
    )
    if "therapy" in summary:
        print(_therapy_line(summary["therapy"]))
    if result.report.status[0].value == "non-finite":
        print("warpmask: error: the solve produced non-finite values", file=sys.stderr)
        return 3
    return 0


def _with_therapy(scene, args):
    """The scene with ``--pressure`` and ``--strap-force`` put into its [therapy] table and
    ``--tissue E_T H`` into its [tissue] table."""
    from dataclasses import replace

    from warpmask.therapy.settings import TherapySettings
    from warpmask.therapy.tissue import TissueSettings

    if args.tissue is not None:
        young, thickness = args.tissue
        if not (0.0 < young <= 10.0 and thickness > 0.0):
            raise SystemExit(f"warpmask: error: --tissue {young} {thickness}: give the layer's Young's modulus in MPa (0-10, skin and fat 0.005-0.5) and its thickness in mm")
        scene = replace(scene, tissue=TissueSettings(young=young, thickness=thickness))
    if args.pressure is None and args.strap_force is None:
        return scene
    if args.pressure is not None and not 0.0 <= args.pressure <= 100.0:
        raise SystemExit(f"warpmask: error: --pressure {args.pressure} must be in [0, 100] cmH2O")
    if args.strap_force is not None and not args.strap_force > 0.0:
        raise SystemExit(f"warpmask: error: --strap-force {args.strap_force} must be a positive force [N]")
    therapy = scene.therapy or TherapySettings()
    changes = {k: v for k, v in (("pressure", args.pressure), ("strap_force", args.strap_force)) if v is not None}
    return replace(scene, therapy=replace(therapy, **changes))


def _therapy_line(t: dict) -> str:
    """One line on a therapy fit: the seal and the two searches."""
    seal, high, least = t["seal"], t["highest_sealed_pressure"], t["least_sealing_strap_force"]
    strap = "the scene's fixed frame" if high["strap_force_N"] is None else f"{high['strap_force_N']:.3g} N strap"
    verdict = "seals" if seal["sealed"] else f"leaks at {seal['unsealed_profiles']} profiles (weakest t = {seal['weakest_t']:.2f})"
    return (
        f"  therapy: at {seal['air_pressure_cmH2O']:.3g} cmH2O the cushion {verdict}, least margin {seal['min_margin_cmH2O']:.3g} cmH2O; "
        f"highest sealed pressure with {strap} {high['value_cmH2O']:.3g} cmH2O ({high['status']}); "
        f"least strap force sealing {least['pressure_cmH2O']:.3g} cmH2O {least['value_N']:.3g} N ({least['status']})"
    )


def _design_file(path):
    """The cushion of a design.json given on the command line, or None."""
    if path is None:
        return None
    from warpmask.commands.design import load_design

    return load_design(path)


def _reported(path):
    """{E_leak, E_comf} a design.json's run ended with (weighted over its faces), or None."""
    if path is None:
        return None
    table = json.loads(Path(path).read_text()).get("table1")
    return None if table is None else {"E_leak": table["optimised_E_leak"], "E_comf": table["optimised_E_comf"]}


class _Bar:
    """A one-line progress bar on stderr, redrawn in place."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr

    def draw(self, label: str, fraction: float, text: str) -> None:
        done = int(30 * min(max(fraction, 0.0), 1.0))
        self.stream.write(f"\r{label} [{'#' * done}{'.' * (30 - done)}] {text}")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


class _Progress(_Bar):
    """A design's steps done and its current objective."""

    def __init__(self, total: int, stream=None):
        super().__init__(stream)
        self.total = total
        self.first = None

    def __call__(self, record) -> None:
        terms = record.evaluation.terms[0]
        if self.first is None:
            self.first = terms
        change = [f"{name} {100.0 * (terms[key] / self.first[key] - 1.0):+.0f}%" for name, key in (("E_leak", "E_leak"), ("E_comf", "E_comf")) if self.first[key]]
        self.draw("design", record.step / max(self.total, 1), f"step {record.step}/{self.total} E {record.objective:.4g} ({', '.join(change)}) {record.seconds:.1f} s")


def _cmd_design(args) -> int:
    from warpmask.commands.design import design_settings, run_design, write_design
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import setup_scene
    from warpmask.io.scene import load_scene

    if args.plots and importlib.util.find_spec("matplotlib") is None:
        print('warpmask: error: --plots needs matplotlib; install it with `pip install "warpmask[plots]"`', file=sys.stderr)
        return 2
    _check_records(args)
    scene = _with_therapy(load_scene(args.scene), args)
    setup = setup_scene(scene, device=args.device, design=_design_file(args.start))
    settings = design_settings(scene.design, steps=args.steps, gradient=args.gradient)
    recorders = _open_recorders(args, setup, "design")
    progress = None if args.quiet else _Progress(settings.optimiser.max_steps)

    def on_step(record):
        recorders.on_step(record)
        if progress is not None:
            progress(record)

    try:
        result = run_design(setup, settings, solver_settings(scene.solver), on_step=on_step)
    finally:
        if progress is not None:
            progress.close()
        records = recorders.close()
    summary = write_design(result, Path(args.out), formats=args.format, plots=args.plots, records=records)
    t = summary["table1"]
    print(
        f"{scene.name}: {summary['steps']} steps ({summary['stop']}) in {t['time_s']:.1f} s; "
        f"E_leak {t['initial_E_leak']:.4g} -> {t['optimised_E_leak']:.4g}, E_comf {t['initial_E_comf']:.4g} -> {t['optimised_E_comf']:.4g} -> {args.out}"
    )
    if "therapy" in summary:
        print(_therapy_line(summary["therapy"]["initial"]).replace("therapy:", "therapy, initial:"))
        print(_therapy_line(summary["therapy"]["optimised"]).replace("therapy:", "therapy, optimised:"))
    if result.violations:
        print("warpmask: error: the optimised design violates: " + "; ".join(result.violations), file=sys.stderr)
        return 3
    return 0


def _cmd_compare(args) -> int:
    from warpmask.commands.compare import CompareError, compare_scene, write_compare
    from warpmask.io.scene import load_scene

    if not args.no_plots and importlib.util.find_spec("matplotlib") is None:
        print('warpmask: error: the pressure picture needs matplotlib; install it with `pip install "warpmask[plots]"` or pass --no-plots', file=sys.stderr)
        return 2
    scene = _with_therapy(load_scene(args.scene), args)
    progress = None if args.quiet or args.design else _Progress(args.steps or scene.design.get("steps", 30))
    try:
        comparison = compare_scene(scene, device=args.device, steps=args.steps, designed=_design_file(args.design), reported=_reported(args.design), reference_surface=args.reference_surface, on_step=progress)
    except CompareError as exc:
        print(f"warpmask: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if progress is not None:
            progress.close()
    summary = write_compare(comparison, Path(args.out), plots=not args.no_plots)
    for c in summary["cushions"]:
        state = c["error"] or f"E_leak {c['E_leak']:.4g}, E_comf {c['E_comf']:.4g}"
        print(f"{scene.name} {c['label']}: {state}")
    w = summary["winners"]
    print(f"{scene.name}: least E_leak {w['E_leak']}, least E_comf {w['E_comf']} -> {args.out}")
    return 0


def _cmd_mould(args) -> int:
    if importlib.util.find_spec("manifold3d") is None:
        print('warpmask: error: the mould needs manifold3d; install it with `pip install "warpmask[mould]"`', file=sys.stderr)
        return 2
    if args.picture and importlib.util.find_spec("matplotlib") is None:
        print('warpmask: error: --picture needs matplotlib; install it with `pip install "warpmask[plots]"`', file=sys.stderr)
        return 2
    from warpmask.mould.build import MouldError, MouldSettings
    from warpmask.mould.report import mould_design_dir

    try:
        settings = MouldSettings(
            wall=args.wall,
            clearance=args.clearance,
            pour_diameter=args.pour_diameter,
            vent_diameter=args.vent_diameter,
            profile_samples=args.profile_samples,
            trajectory_samples=args.trajectory_samples,
            ring_width=args.ring_width,
            ring_tilt=args.ring_tilt,
        )
        summary = mould_design_dir(Path(args.design_dir), Path(args.out), settings, picture=args.picture, device=args.device)
    except MouldError as exc:
        print(f"warpmask: error: {exc}", file=sys.stderr)
        return 2
    for p in summary["pieces"]:
        r = p["release"]
        print(f"{p['name']}: {p['volume_mm3']:.0f} mm^3, watertight {p['watertight']}, release {r['status']} (blocked {r['blocked_area_mm2']:.1f} mm^2, undercut {r['undercut_volume_mm3']:.1f} mm^3)")
    b = summary["balance"]
    print(f"volume balance: relative error {b['relative_error']:.2e} (tolerance {b['tolerance']:.0e}); {'valid' if summary['valid'] else 'INVALID'} -> {args.out}")
    return 0 if summary["valid"] else 3


class _BatchProgress(_Bar):
    """Faces finished / total, failures, and the current batch's optimisation step."""

    def __init__(self, stream=None):
        super().__init__(stream)
        self.total = self.done = self.failed = 0
        self.step_text = ""

    def start(self, total: int, already: int) -> None:
        self.total, self.done = total, already
        self._draw()

    def face(self, ok: bool) -> None:
        self.done += 1
        self.failed += not ok
        self.step_text = ""
        self._draw()

    def step(self, step: int, total: int) -> None:
        text = f", batch at step {step}/{total}"
        if text != self.step_text:  # every face of the batch reports its steps
            self.step_text = text
            self._draw()

    def _draw(self) -> None:
        self.draw("batch", self.done / max(self.total, 1), f"{self.done}/{self.total} faces ({self.failed} failed{self.step_text})   ")


def _batch_tables(path) -> dict:
    """The tables of a scene file that every face of a batch shares (not its face or expressions)."""
    if path is None:
        return {}
    from warpmask.io.scene import load_scene_tables

    tables = load_scene_tables(path)
    for key in ("scene", "expressions", "landmarks"):
        tables.pop(key, None)
    face = {k: v for k, v in tables.get("face", {}).items() if k not in ("path", "headform", "landmarks", "offset")}
    tables["face"] = face
    tables.get("cushion", {}).pop("template", None)
    from warpmask.io.scene import resolve_scene_path, scene_from_mapping

    # Checked once here, so that a bad table is one clear error, not one failure per face.
    scene_from_mapping({**tables, "face": {**face, "headform": "medium"}}, source=resolve_scene_path(path))
    return tables


def _cmd_batch(args) -> int:
    from warpmask.commands.batch import BatchSettings, face_jobs, run_batch, sampled_faces

    out = Path(args.out)
    jobs = face_jobs(args.faces) if args.faces else []
    if args.sample:
        if args.model is None:
            print("warpmask: error: --sample needs --model FILE.npz (a linear face model)", file=sys.stderr)
            return 2
        jobs += sampled_faces(args.model, args.sample, seed=args.seed, out=out, sigma=args.sigma, expressions=args.expressions, expression_scale=args.expression_scale)
    if not jobs:
        print("warpmask: error: give face files or folders, or --sample N --model FILE.npz", file=sys.stderr)
        return 2
    if args.batch_size is None:
        args.batch_size = 1 if args.device == "cpu" else 64
    if args.batch_size < 1:
        print("warpmask: error: --batch-size must be at least 1", file=sys.stderr)
        return 2
    formats = tuple(f for f in args.format if f != "none")
    settings = BatchSettings(
        template=args.template, batch_size=args.batch_size, evaluate_only=args.evaluate, retry_failed=args.retry_failed, tables=_batch_tables(args.scene), steps=args.steps, formats=formats
    )
    progress = None if args.quiet else _BatchProgress()
    start = time.perf_counter()
    if args.ray is not None:
        from warpmask.commands.ray import run_batch_ray

        rows = run_batch_ray(jobs, out, settings, address=args.ray or None, device=args.device, workers=args.workers, retries=args.ray_retries, progress=progress)
    else:
        rows = run_batch(jobs, out, settings, device=args.device, progress=progress)
    failed = [r for r in rows if r["status"] == "failed"]
    pending = [r for r in rows if r["status"] == "pending"]  # a Ray shard lost with its faces
    invalid = [r for r in rows if r["status"] == "done" and r["valid"] is False]
    done = len(rows) - len(failed) - len(pending)
    print(f"{len(rows)} faces: {done} done ({len(invalid)} invalid), {len(failed)} failed, {len(pending)} pending, in {time.perf_counter() - start:.1f} s -> {out / 'summary.md'}")
    for r in failed:
        print(f"warpmask: {r['face']} failed at {r['stage']}: {r['error']}", file=sys.stderr)
    return 3 if failed or invalid or pending else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="warpmask", description="Design custom-fit CPAP mask cushions with Warp (units: mm, N, MPa).")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("mesh", help="build a scene's cushion and write its tet mesh, surface and watertight shell")
    p.add_argument("scene", help="scene TOML file or shipped scene name (see `warpmask scenes`)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--format", nargs="+", default=["stl"], choices=["stl", "ply", "obj"], help="mesh formats (default: stl)")
    _device_arg(p)
    p.set_defaults(func=_cmd_mesh)
    p = sub.add_parser("fit", help="press a scene's cushion onto its face (quasi-static FEM) and measure leakage and comfort")
    p.add_argument("scene", help="scene TOML file or shipped scene name")
    p.add_argument("--out", required=True, help="output folder (fit.json, deformed.ply)")
    p.add_argument("--dump", action="store_true", help="also write fit.npz (rest, deformed, tets, face, material, forces)")
    p.add_argument("--contact-weight", type=float, default=None, help="penalty weight w_c [N/mm] (default: the scene's or 100)")
    p.add_argument("--tolerance", type=float, default=None, help="relative residual to reach (default: the scene's or 1e-6)")
    p.add_argument("--design", default=None, help="a design.json (from `warpmask design`) whose cushion replaces the scene's")
    _therapy_args(p)
    _record_args(p)
    _device_arg(p)
    p.set_defaults(func=_cmd_fit)
    p = sub.add_parser("design", help="optimise a scene's cushion for leakage and comfort (paper Sec. 5)")
    p.add_argument("scene", help="scene TOML file or shipped scene name")
    p.add_argument("--out", required=True, help="output folder (design.json, cushion meshes, deformed.ply)")
    p.add_argument("--steps", type=int, default=None, help="optimisation steps at most (default: the scene's or 30)")
    p.add_argument("--gradient", choices=["adjoint", "tape"], default=None, help="gradient path (default: the scene's or adjoint)")
    p.add_argument("--start", default=None, help="start from the design in this design.json instead of the scene's cushion")
    p.add_argument("--format", nargs="+", default=["stl"], choices=["stl", "ply", "obj"], help="mesh formats (default: stl)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--plots", action="store_true", help='also write PNG plots next to design.json (needs matplotlib: pip install "warpmask[plots]")')
    _therapy_args(p)
    _record_args(p)
    _device_arg(p)
    p.set_defaults(func=_cmd_design)
    p = sub.add_parser("compare", help="evaluate the generic, inverted-face and designed cushions (and a reference surface) in one FEM")
    p.add_argument("scene", help="scene TOML file or shipped scene name")
    p.add_argument("--out", required=True, help="output folder (compare.json, compare.md, pressure.png)")
    p.add_argument("--steps", type=int, default=None, help="optimisation steps of the designed cushion (default: the scene's or 30)")
    p.add_argument("--design", default=None, help="a design.json whose optimised cushion is the designed one (no design is run)")
    p.add_argument("--reference-surface", default=None, help="a cushion surface OBJ to fit and evaluate too (the paper's output/custom_cushion_surface.obj; needs a scene on the paper's data)")
    p.add_argument("--no-plots", action="store_true", help="no pressure picture (no matplotlib needed)")
    _therapy_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _device_arg(p)
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("mould", help="a casting mould (STL) for a designed cushion: core, chamber insert (plug, keys, corners), halves; every release checked")
    p.add_argument("design_dir", help="folder written by `warpmask design` (its design.json)")
    p.add_argument("--out", required=True, help="output folder (mould_*.stl, cast_cushion.stl, mould.json, mould.md)")
    p.add_argument("--wall", type=float, default=6.0, help="mould wall around the cushion [mm] (default 6)")
    p.add_argument("--clearance", type=float, default=0.2, help="gap between mating pieces [mm] (default 0.2)")
    p.add_argument("--pour-diameter", type=float, default=6.0, help="pour channel diameter [mm] (default 6)")
    p.add_argument("--vent-diameter", type=float, default=2.0, help="vent diameter [mm] (default 2)")
    p.add_argument("--profile-samples", type=int, default=25, help="samples along each profile of the cast shell (odd, default 25)")
    p.add_argument("--trajectory-samples", type=int, default=150, help="profiles of the cast shell (even, divides 300; default 150)")
    p.add_argument("--ring-width", type=float, default=4.0, help="width of the collapsible ring inside the connector opening [mm] (default 4)")
    p.add_argument("--ring-tilt", type=float, default=30.0, help="angle from n toward the centre at which the ring's keys and corners come off [deg] (default 30)")
    p.add_argument("--picture", action="store_true", help="also write mould.png, an exploded view (needs matplotlib)")
    _device_arg(p)
    p.set_defaults(func=_cmd_mould)
    p = sub.add_parser("batch", help="design (or evaluate) one template's cushion on many faces in batches: resumable, failures isolated")
    p.add_argument("faces", nargs="*", help="face meshes (OBJ, PLY, STL) and folders of them")
    p.add_argument("--out", required=True, help="output folder: faces/NAME/ per face, summary.{csv,json,md}")
    p.add_argument("--template", default="full-face", choices=["nasal", "full-face", "total-face"], help="cushion template placed on every face")
    p.add_argument("--batch-size", type=int, default=None, help="faces solved together in one batch (default: 1 on the CPU, where a batch gains little and a killed run loses one face at most; 64 on a GPU)")
    p.add_argument("--steps", type=int, default=None, help="optimisation steps at most (default: the scene's or 30)")
    p.add_argument("--evaluate", action="store_true", help="evaluate the placed template only (no optimisation): a population study")
    p.add_argument("--scene", default=None, help="a scene file whose tables (discretisation, material, solver, design, ...) every face shares")
    p.add_argument("--format", nargs="+", default=["stl"], choices=["stl", "ply", "obj", "none"], help="formats of each optimised cushion (default: stl; none: no meshes)")
    p.add_argument("--retry-failed", action="store_true", help="run the faces that failed before again (finished ones are always skipped)")
    p.add_argument("--sample", type=int, default=0, metavar="N", help="also draw N faces from the --model face model")
    p.add_argument("--model", default=None, help="linear face model .npz (mean, identity_basis, triangles, landmark vertices)")
    p.add_argument("--seed", type=int, default=0, help="seed of --sample (default: 0)")
    p.add_argument("--sigma", type=float, default=1.0, help="standard deviation of the identity weights (default: 1)")
    p.add_argument("--expressions", default=None, help="an .npz with expression_basis, for --expression-scale")
    p.add_argument("--expression-scale", type=float, default=0.0, help="expression weights U(0, this) (default: 0, neutral)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS", help='shard the faces into Ray tasks, one per GPU (or CPU): on the cluster at ADDRESS (e.g. auto), or on a local one started here; OUT must be visible to every node (pip install "warpmask[ray]")')
    p.add_argument("--workers", type=int, default=None, help="Ray tasks (default: the cluster's GPUs with a CUDA --device, else its CPUs)")
    p.add_argument("--ray-retries", type=int, default=2, help="times Ray runs a shard again whose worker died (default: 2; then its faces stay pending)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _device_arg(p)
    p.set_defaults(func=_cmd_batch)
    p = sub.add_parser("scenes", help="list the scenes shipped with warpmask")
    p.set_defaults(func=_cmd_scenes)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # Warp's start-up banner and module loads are not our output
    from warpmask.face.mesh import FaceInputError
    from warpmask.io.scene import SceneError
    from warpmask.design.map import DesignError
    from warpmask.geometry.templates import TemplatePlacementError
    from warpmask.geometry.tetmesh import ShellGeometryError
    from warpmask.records.base import RecordError
    from warpmask.commands.batch import BatchError

    try:
        return args.func(args)
    except (SceneError, FaceInputError, TemplatePlacementError, ShellGeometryError, DesignError, RecordError, BatchError, FileNotFoundError) as exc:
        print(f"warpmask: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
