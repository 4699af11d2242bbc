"""What each subcommand of the command line does: read the scene, set up, run, record, write the
files and print one line (or a line per face); exit 0 on success, 2 on bad input, 3 where the run
finished but its result is not valid.  Every function takes the parsed command line
(:func:`warpmask.cli.build_parser`); the work itself is in the command modules beside this one.
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from warpmask.commands.batch import BatchSettings, face_jobs, run_batch, sampled_faces
from warpmask.commands.choose_placement import placement_for
from warpmask.commands.compare import CompareError, compare_scene, write_compare
from warpmask.commands.console import (
    BatchProgress,
    DesignProgress,
    check_records,
    design_from_file,
    face_notes,
    open_records,
    placement_line,
    reported_measures,
    stage_notes,
    therapy_line,
    with_therapy,
)
from warpmask.commands.design import run_design, write_design
from warpmask.commands.fit import fit, solver_settings, write_fit
from warpmask.commands.placement import missing_skin_note, setup_scene
from warpmask.commands.ray import run_batch_ray
from warpmask.design.optimizer import StopReason
from warpmask.design.settings import design_settings
from warpmask.face.expressions import ExpressionSampler
from warpmask.geometry.tetmesh import tet_volumes
from warpmask.io.export import atomic_write, export_cushion, write_tetmesh
from warpmask.io.scene import load_scene, load_scene_tables, resolve_scene_path, scene_from_mapping
from warpmask.mould.model import MouldSettings
from warpmask.mould.report import mould_design_dir
from warpmask.mould.solids import MouldError
from warpmask.records.frame import frame_from_fit
from warpmask.sim.profile import profile_parts


def mesh_command(args) -> int:
    """``warpmask mesh``: write the scene's cushion meshes and ``mesh.json``, print one line."""
    start = time.perf_counter()
    scene = load_scene(args.scene)
    setup = setup_scene(scene, device=args.device)
    face_notes(setup, args.quiet)
    model = setup.model
    out = Path(args.out)
    rest = model.rest_numpy(0)
    files = {"tetmesh": str(write_tetmesh(out / "tetmesh.npz", rest, model.topology, setup.design.thickness))}
    files.update(
        {k: str(v) for k, v in export_cushion(setup.design, out, formats=args.format, device=args.device).items()}
    )
    vol = tet_volumes(rest, model.topology.tets)
    grid = model.topology.surface_grid
    phi, _, rim = model.faces[0].signed_distance(rest[grid.ravel()])
    ridge = model.topology.surface_grid[:, model.resolution.n_u // 2]
    ridge_phi, _, _ = model.faces[0].signed_distance(rest[ridge])
    report = {
        "scene": scene.name,
        "device": str(model.device),
        "units": {"length": "mm", "volume": "mm^3"},
        "face": {
            "name": setup.face.name,
            "scale_to_mm": setup.face.scale,
            "unit_note": setup.face.unit_note,
            "rotation": None if setup.face.rotation is None else setup.face.rotation.tolist(),
            "orientation_note": setup.face.orientation_note,
            "landmark_note": setup.face.landmark_note,
            "surface_note": setup.face.surface_note,
            "vertices": int(setup.face.vertices.shape[0]),
            "triangles": int(setup.face.triangles.shape[0]),
        },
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
        "landmarks_mm": None
        if setup.landmarks is None
        else {k: np.asarray(v).tolist() for k, v in setup.landmarks.to_mapping().items()},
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


def fit_command(args) -> int:
    """``warpmask fit``: press the scene's cushion onto its face, record it, write and print the result."""
    start = time.perf_counter()
    check_records(args)
    scene = with_therapy(load_scene(args.scene), args)
    setup = setup_scene(scene, device=args.device, design=design_from_file(args.design))
    face_notes(setup, args.quiet)
    settings = solver_settings(scene.solver, contact_weight=args.contact_weight, tolerance=args.tolerance)
    recorders = open_records(args, setup, "fit")
    result = fit(setup, settings)
    if recorders:
        recorders.step(frame_from_fit(result))
    records = recorders.close()
    summary = write_fit(
        result, Path(args.out), dump=args.dump, extra={"time_total_s": time.perf_counter() - start}, records=records
    )
    solve, meas = summary["solve"], summary["measures"]
    comf = "undefined (no contact)" if meas["E_comf"] is None else f"{meas['E_comf']:.4g}"
    print(
        f"{scene.name}: {solve['status']}, relative residual {solve['relative_residual']:.2e}, "
        f"max penetration {solve['max_penetration_mm']:.3f} mm, {solve['newton_iterations']} Newton / "
        f"{solve['cg_iterations']} CG iterations in {solve['time_s']:.2f} s; E_leak {meas['E_leak']:.4g}, E_comf "
        f"{comf} -> {args.out}"
    )
    if "therapy" in summary:
        print(therapy_line(summary["therapy"]))
    if not result.report.converged:
        note = missing_skin_note(setup.face, setup.model.rest_numpy(0))  # the likely cause, where so
        if note is not None:
            print(f"warpmask: {note}", file=sys.stderr)
    if result.report.status[0].value == "non-finite":
        print("warpmask: error: the solve produced non-finite values", file=sys.stderr)
        return 3
    return 0


def design_command(args) -> int:
    """``warpmask design``: optimise the scene's cushion with a progress bar, record it, write and print the result."""
    if args.plots and importlib.util.find_spec("matplotlib") is None:
        print(
            'warpmask: error: --plots needs matplotlib; install it with `pip install "warpmask[plots]"`',
            file=sys.stderr,
        )
        return 2
    check_records(args)
    scene = with_therapy(load_scene(args.scene), args)
    try:
        settings = design_settings(scene.design, steps=args.steps, gradient=args.gradient, hold_force=args.hold_force)
    except ValueError as exc:
        where = scene.source or scene.name
        print(f"warpmask: error: --hold-force {args.hold_force:g} on {where}: {exc}", file=sys.stderr)
        return 2
    note = stage_notes("design", args.quiet)
    placement = placement_for(scene, args.place)
    if placement is not None and args.start:
        note("placement: off for a --start design (it starts where its file put it)")
        placement = None
    note("placing the cushion on the face")
    setup = setup_scene(scene, device=args.device, design=design_from_file(args.start))
    face_notes(setup, args.quiet)
    recorders = open_records(args, setup, "design")
    progress = None if args.quiet else DesignProgress(settings.optimiser.max_steps)

    def on_step(record):
        recorders.on_step(record)
        if progress is not None:
            progress(record)

    try:
        note("setting up the objective and solving the start")
        with profile_parts(setup.model.device) as times:
            result = run_design(
                setup, settings, solver_settings(scene.solver), on_step=on_step, placement=placement, on_stage=note
            )
        result.profile = times.to_mapping()
    finally:
        if progress is not None:
            progress.close()
        records = recorders.close()
    summary = write_design(result, Path(args.out), formats=args.format, plots=args.plots, records=records)
    t = summary["table1"]
    print(
        f"{scene.name}: {summary['steps']} steps ({summary['stop']}) in {t['time_s']:.1f} s; "
        f"E_leak {t['initial_E_leak']:.4g} -> {t['optimised_E_leak']:.4g}, E_comf {t['initial_E_comf']:.4g} -> "
        f"{t['optimised_E_comf']:.4g}, total force {t['initial_total_force_N']:.3g} -> "
        f"{t['optimised_total_force_N']:.3g} N -> {args.out}"
    )
    if "placement" in summary:
        print(placement_line(summary["placement"]))
    if "therapy" in summary:
        print(therapy_line(summary["therapy"]["initial"]).replace("therapy:", "therapy, initial:"))
        print(therapy_line(summary["therapy"]["optimised"]).replace("therapy:", "therapy, optimised:"))
    if result.optimiser.stop is StopReason.INTERRUPTED:
        print(
            f"warpmask design: interrupted; the last accepted design (step {summary['steps']}) is in {args.out}, "
            "marked 'interrupted'",
            file=sys.stderr,
        )
        return 130
    if result.violations:
        print("warpmask: error: the optimised design violates: " + "; ".join(result.violations), file=sys.stderr)
        return 3
    return 0


def compare_command(args) -> int:
    """``warpmask compare``: the baselines and the designed cushion in one FEM, written and printed."""
    if args.plots and importlib.util.find_spec("matplotlib") is None:
        print(
            'warpmask: error: the pressure picture needs matplotlib; install it with `pip install "warpmask[plots]"` '
            "or pass --no-plots",
            file=sys.stderr,
        )
        return 2
    scene = with_therapy(load_scene(args.scene), args)
    progress = None if args.quiet or args.design else DesignProgress(args.steps or scene.design.optimiser.max_steps)
    try:
        comparison = compare_scene(
            scene,
            device=args.device,
            steps=args.steps,
            designed=design_from_file(args.design),
            reported=reported_measures(args.design),
            reference_surface=args.reference_surface,
            on_step=progress,
            on_stage=stage_notes("compare", args.quiet, progress),
        )
    except CompareError as exc:
        print(f"warpmask: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if progress is not None:
            progress.close()
    summary = write_compare(comparison, Path(args.out), plots=args.plots)
    for c in summary["cushions"]:
        state = c["error"] or f"E_leak {c['E_leak']:.4g}, E_comf {c['E_comf']:.4g}"
        print(f"{scene.name} {c['label']}: {state}")
    w = summary["winners"]
    print(f"{scene.name}: least E_leak {w['E_leak']}, least E_comf {w['E_comf']} -> {args.out}")
    return 0


def mould_command(args) -> int:
    if importlib.util.find_spec("manifold3d") is None:
        print(
            'warpmask: error: the mould needs manifold3d; install it with `pip install "warpmask[mould]"`',
            file=sys.stderr,
        )
        return 2
    if args.picture and importlib.util.find_spec("matplotlib") is None:
        print(
            'warpmask: error: --picture needs matplotlib; install it with `pip install "warpmask[plots]"`',
            file=sys.stderr,
        )
        return 2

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
        summary = mould_design_dir(
            Path(args.design_dir),
            Path(args.out),
            settings,
            picture=args.picture,
            device=args.device,
            on_stage=stage_notes("mould", args.quiet),
        )
    except MouldError as exc:
        print(f"warpmask: error: {exc}", file=sys.stderr)
        return 2
    for p in summary["pieces"]:
        r = p["release"]
        print(
            f"{p['name']}: {p['volume_mm3']:.0f} mm^3, watertight {p['watertight']}, release {r['status']} (blocked "
            f"{r['blocked_area_mm2']:.1f} mm^2, undercut {r['undercut_volume_mm3']:.1f} mm^3)"
        )
    b = summary["balance"]
    print(
        f"volume balance: relative error {b['relative_error']:.2e} (tolerance {b['tolerance']:.0e}); "
        f"{'valid' if summary['valid'] else 'INVALID'} -> {args.out}"
    )
    return 0 if summary["valid"] else 3


def kernels_command(args) -> int:
    """Build every kernel module ahead of its first use, for ``--device`` or for each ``--arch``, into
    Warp's kernel cache: one line per module with its seconds, then the total."""
    from warpmask import prebuild

    targets = [(f"sm_{a}", {"arch": a, "ptx": args.ptx}) for a in args.arch] or [(args.device, {"device": args.device})]
    cache = wp.config.kernel_cache_dir
    for name, target in targets:
        total = 0.0
        gpu = "arch" in target or wp.get_device(args.device).is_cuda
        for entry in prebuild.kernel_modules(args.band_unknowns, gpu=gpu):
            seconds = prebuild.build(entry, **target)
            total += seconds
            if not args.quiet:
                print(f"{name}: {entry.label}: {entry.kernel_count} kernels in {seconds:.1f} s", file=sys.stderr)
        print(f"{name}: warpmask's kernels built in {total:.1f} s into {cache}")
    return 0


def batch_tables(path) -> dict:
    """The tables of a scene file that every face of a batch shares (not its face or expressions)."""
    if path is None:
        return {}
    tables = load_scene_tables(path)
    for key in ("scene", "expressions", "landmarks"):
        tables.pop(key, None)
    face = {k: v for k, v in tables.get("face", {}).items() if k not in ("path", "headform", "landmarks", "offset")}
    tables["face"] = face
    tables.get("cushion", {}).pop("template", None)
    # Checked once here, so that a bad table is one clear error, not one failure per face.
    scene_from_mapping({**tables, "face": {**face, "headform": "medium"}}, source=resolve_scene_path(path))
    return tables


def batch_command(args) -> int:
    """``warpmask batch``: design (or evaluate) many faces, resumable; a line per failed face."""
    out = Path(args.out)
    jobs = face_jobs(args.faces) if args.faces else []
    if args.sample:
        if args.model is None:
            print("warpmask: error: --sample needs --model FILE.npz (a linear face model)", file=sys.stderr)
            return 2
        jobs += sampled_faces(
            args.model,
            args.sample,
            seed=args.seed,
            out=out,
            sigma=args.sigma,
            expressions=args.expressions,
            expression_scale=args.expression_scale,
            expression_sampler=ExpressionSampler(args.expression_sampler),
        )
    if not jobs:
        print("warpmask: error: give face files or folders, or --sample N --model FILE.npz", file=sys.stderr)
        return 2
    if args.batch_size is None:
        args.batch_size = 1 if args.device == "cpu" else 64
    formats = tuple(f for f in args.format if f != "none")
    settings = BatchSettings(
        template=args.template,
        batch_size=args.batch_size,
        refill=args.refill,
        setup_workers=args.setup_workers,
        evaluate_only=args.evaluate,
        retry_failed=args.retry_failed,
        tables=batch_tables(args.scene),
        steps=args.steps,
        place=args.place,
        formats=formats,
    )
    progress = None if args.quiet else BatchProgress()
    start = time.perf_counter()
    if args.ray is not None:
        rows = run_batch_ray(
            jobs,
            out,
            settings,
            address=args.ray or None,
            device=args.device,
            workers=args.workers,
            retries=args.ray_retries,
            progress=progress,
        )
    else:
        rows = run_batch(jobs, out, settings, device=args.device, progress=progress)
    failed = [r for r in rows if r["status"] == "failed"]
    pending = [r for r in rows if r["status"] == "pending"]  # a Ray shard lost with its faces
    invalid = [r for r in rows if r["status"] == "done" and r["valid"] is False]
    done = len(rows) - len(failed) - len(pending)
    print(
        f"{len(rows)} faces: {done} done ({len(invalid)} invalid), {len(failed)} failed, {len(pending)} pending, in "
        f"{time.perf_counter() - start:.1f} s -> {out / 'summary.md'}"
    )
    for r in failed:
        print(f"warpmask: {r['face']} failed at {r['stage']}: {r['error']}", file=sys.stderr)
    return 3 if failed or invalid or pending else 0
