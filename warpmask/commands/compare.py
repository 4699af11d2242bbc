"""Baselines side by side (``warpmask compare``): the generic cushion, the inverted-face cushion,
our designed cushion and, where given, a reference cushion surface (the paper's own result),
all evaluated in one FEM with one set of measures.

* **generic**: the scene's cushion as placed on the face, not customised (the template, or the
  paper's generic or initial cushion);
* **inverted-face**: the approach of Martelly et al. 2021 that the paper compares with (its
  Sec. 6): the cushion's face side at rest is the face's own shape.  Within our swept shell
  (same trajectory, connector end and wall as the generic cushion) every key profile's flap is
  fitted to the skin's section under it, pressed into the skin by as much as the generic
  cushion's ridge is, and the joint's tangent follows the skin's slope: a U whose bottom is the
  face, concave wherever the skin is (our convexity constraint does not apply to a baseline);
* **designed**: the cushion optimised by :func:`warpmask.commands.design.run_design`, from the size
  and placement the scene's ``[placement]`` search chooses (on by default), or one given;
* **reference** (``--reference-surface``): a cushion surface mesh, e.g. the paper's shipped
  ``output/custom_cushion_surface.obj``; our swept surface is fitted to it (the rail of the
  paper's initialisation, key profiles cut from the mesh, :func:`maskdesign.fit_initial_custom`)
  and the fit's RMS and largest distance [mm] are reported with it.

Every cushion is solved in one batch (one design per cushion and face expression) with the same
solver settings (the design's tolerance), from rest, by two protocols:

* **fair** (:mod:`warpmask.therapy.protocol`), on the rigid face and on a soft-tissue layer (the
  scene's ``[tissue]``, else the default one): the frame force-controlled, at one strap force for
  every cushion ([therapy] ``compare_strap_force``) and at each cushion's least strap force that
  seals [therapy] ``seal_target``, with seal pressure, peak pressure, E_comf, E_leak, contact area
  and strap force;
* **equal displacement**, the paper's: every cushion pressed to the frame position the scene
  places it at (a cushion that presses less wins there by pressing less), with the seal under
  the scene's therapy conditions.

``compare.json`` (units: mm, N, MPa, cmH2O where named) and ``compare.md`` hold the tables;
``pressure.png`` the front views of the cushions at equal displacement on one pressure scale.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from warpmask.commands.design import design_solver_settings, run_design
from warpmask.commands.fit import solver_settings
from warpmask.commands.placement import ScenePlacement, scene_face, setup_scene
from warpmask.design.settings import design_settings
from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import FaceMesh
from warpmask.geometry.cushion import (
    CushionDesign,
    ProfileParam,
    coronal_frames,
    profile_points,
)
from warpmask.geometry.sweep import EXPORT_RESOLUTION, SweptSurface
from warpmask.geometry.templates import FLAP_RISE
from warpmask.geometry.tetmesh import ShellGeometryError, build_topology
from warpmask.io import maskdesign
from warpmask.io.export import atomic_write
from warpmask.io.maskdesign import MAX_LEG_RATIO
from warpmask.sim.measures import compute_measures
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings
from warpmask.therapy.protocol import EQUAL_STRAP, SEALING_STRAP, protocol_points
from warpmask.therapy.seal import therapy_outcome
from warpmask.therapy.settings import TherapySettings
from warpmask.therapy.tissue import TissueSettings, apply_tissue

INVERTED_FACE_SAMPLES = 16  # skin samples across each flap for the fit
MIN_OFFSET = 0.3  # least 1 + tau kappa of an inverted-face profile (a designed one keeps > 0)
PATH_TOLERANCE = 0.05  # a designed cushion's E_leak from rest vs its design run's, noted beyond this
REFERENCE_KEYS = 50  # key profiles of a fitted reference surface (one per frame)
SKIN_REACH = 150.0  # [mm] rays start this far above the profile plane's points


class CompareError(ValueError):
    """A cushion of the comparison cannot be built (the message names it and why)."""


@dataclass(kw_only=True)
class Candidate:
    """One cushion of the comparison."""

    label: str  # generic | inverted-face | designed | reference
    design: CushionDesign | None
    source: str  # how it was built
    error: str = ""  # why it could not be built or meshed ('' where it was)
    fit_error_mm: dict = field(default_factory=dict)  # {rms, max} of a fitted reference
    reported: dict = field(default_factory=dict)  # {E_leak, E_comf} its design run reported


@dataclass(kw_only=True)
class CandidateResult:
    candidate: Candidate
    terms: dict = field(default_factory=dict)  # weighted over the expressions: E_leak, E_comf, ...
    solves: list = field(default_factory=list)  # per expression: status, residual, penetration
    positions: list = field(default_factory=list)  # per expression (N, 3) [mm]
    pressure: list = field(default_factory=list)  # per expression (N,) [MPa]
    therapy: dict = field(default_factory=dict)  # the seal under therapy (see evaluate_candidates)
    fair: dict = field(default_factory=dict)  # {face: {protocol point: columns}} (see evaluate_candidates)


@dataclass(kw_only=True)
class Comparison:
    scene_name: str
    results: list  # CandidateResult per cushion
    topology: object  # the shells' ShellTopology (None where nothing could be built)
    placement: ScenePlacement
    settings: SolverSettings
    therapy: TherapySettings | None = None  # the therapy conditions of the seal columns
    design_seconds: float | None = None  # the designed cushion's optimisation (None: given)
    protocol_faces: dict = field(default_factory=dict)  # {label: TissueSettings or None} of the fair protocol


def compare_scene(
    scene,
    *,
    device=None,
    steps: int | None = None,
    designed: CushionDesign | None = None,
    reported: dict | None = None,
    reference_surface=None,
    on_step=None,
    on_stage=None,
) -> Comparison:
    """Build the generic, inverted-face and designed cushions of ``scene`` (and the reference,
    for a scene on the paper's data) and evaluate them together.  ``designed``: an optimised
    cushion to use instead of running the design (``steps`` at most, ``on_step`` progress),
    with ``reported`` the {E_leak, E_comf} its design run ended with (compared with its
    equilibrium from rest).  ``on_stage(text)`` says what comes next."""
    stage = on_stage or (lambda text: None)
    if reference_surface is not None and scene.cushion.paper_data is None:
        raise CompareError(
            f"{scene.source}: a reference surface is fitted on the paper's rail: the scene's [cushion] needs "
            "paper_data (e.g. scenes/face1_paper_initial.toml)"
        )
    stage("placing the cushion on the face")
    setup = setup_scene(scene, device=device)
    placement = setup.placed()
    ds = design_settings(scene.design, steps=steps)
    base = solver_settings(scene.solver)
    candidates = [
        Candidate(
            label="generic",
            design=setup.design,
            source=f"the scene's cushion as placed ({setup.design.name}), not customised",
        )
    ]
    stage("building the inverted-face cushion")
    try:
        baseline = inverted_face_design(setup.design, FaceQuery(setup.face, device))
        candidates.append(
            Candidate(
                label="inverted-face",
                design=baseline,
                source=(
                    "flaps fitted to the face's own section, pressed in as deep as the generic ridge (Martelly et "
                    "al. 2021)"
                ),
            )
        )
    except CompareError as exc:
        candidates.append(Candidate(label="inverted-face", design=None, source="Martelly et al. 2021", error=str(exc)))
    seconds = None
    if designed is None:
        stage(f"designing the cushion ({ds.optimiser.max_steps} steps at most)")
        start = time.perf_counter()
        result = run_design(setup, ds, base, on_step=on_step, placement=scene.placement, on_stage=on_stage)
        seconds = time.perf_counter() - start
        designed = result.design
        reported = {"E_leak": result.final.terms[0]["E_leak"], "E_comf": result.final.terms[0]["E_comf"]}
        source = (
            f"optimised by warpmask design ({len(result.optimiser.history) - 1} steps, {result.optimiser.stop.value})"
        )
        if result.placement is not None:
            source += f", from the {result.placement.size} size as placed by the placement search"
        if result.violations:
            source += "; violates " + "; ".join(result.violations)
    else:
        source = f"given ({designed.name})"
    candidates.append(Candidate(label="designed", design=designed, source=source, reported=dict(reported or {})))
    if reference_surface is not None:
        stage(f"fitting our surface to {Path(reference_surface).name}")
        candidates.append(
            reference_candidate(
                scene.cushion.paper_data,
                FaceQuery(scene_face(scene), device),
                reference_surface,
                thickness=setup.design.thickness,
                device=device,
            )
        )
    settings = design_solver_settings(base, ds)
    therapy = scene.therapy or TherapySettings()
    faces = protocol_faces(scene.tissue)
    stage(f"fitting the {len(candidates)} cushions from rest at the scene's placement, with their seal checks")
    results, topology = evaluate_candidates(
        placement,
        candidates,
        settings,
        resolution=scene.resolution,
        material=scene.material,
        device=device,
        therapy=therapy,
        tissue=scene.tissue,
        protocol_faces=tuple(faces.items()),
        on_stage=stage,
    )
    return Comparison(
        scene_name=scene.name,
        results=results,
        topology=topology,
        placement=placement,
        settings=settings,
        therapy=therapy,
        design_seconds=seconds,
        protocol_faces=faces,
    )


def protocol_faces(tissue: TissueSettings | None) -> dict:
    """{label: layer} of the faces the fair protocol runs on: the rigid face (None) and a
    soft-tissue layer (the scene's, else the default :class:`TissueSettings`)."""
    return {"rigid face": None, "soft tissue": tissue or TissueSettings()}


def inverted_face_design(design: CushionDesign, face, *, samples: int = INVERTED_FACE_SAMPLES) -> CushionDesign:
    """The inverted-face (Martelly et al. 2021) cushion on ``face`` from a placed ``design``.

    Each key profile keeps its ridge point b0, wall end and wall length; its flap runs from b0
    to the skin under the flap end, pressed in by the ridge's depth (the rest penetration at
    b0), and the joint tangent and flap length are the pair (on a grid) whose flap best fits
    the skin's section pressed in as deep: the cushion's face side at rest is the face.  Only
    profiles a shell can follow are considered: no offset of the shell's thickness folds
    (1 + tau kappa >= ``MIN_OFFSET`` along the profile) and no tangent leg reaches its chord;
    where the skin climbs steeper (the side of the nose) the flap end is capped as the
    templates cap it (``FLAP_RISE`` per mm of flap width).  Profile planes: q(t), r1 = n x r3
    and n with r3 the trajectory's tangent projected on the coronal plane (unrelaxed frames).
    """
    n = design.normal
    q, r1 = coronal_frames(design.knots, design.control_points, design.key_t, n)
    profiles = design.key_profiles.copy()
    for k, prm in enumerate(profiles):
        b0 = prm[[ProfileParam.B0_X, ProfileParam.B0_Y]]
        end_x = prm[ProfileParam.FLAP_END_X]
        xs = np.linspace(b0[0], end_x, samples + 1)
        points = q[k] + xs[:, None] * r1[k] + b0[1] * n
        hit, skin, _ = face.raycast(points + SKIN_REACH * n, np.broadcast_to(-n, points.shape), 3.0 * SKIN_REACH)
        if not hit.all():
            raise CompareError(
                f"{design.name}: key profile {k} (t = {design.key_t[k]:.3f}): the skin is missing under its flap; no "
                "inverted-face cushion"
            )
        height = (skin - q[k]) @ n  # skin height across the flap, relative to the ridge's plane
        depth = height[0] - b0[1]  # how far the ridge is pressed into the skin at rest
        width = abs(end_x - b0[0])
        section = np.stack(
            [xs, np.minimum(height - depth, b0[1] + FLAP_RISE * width)], axis=1
        )  # the face, pressed in as deep
        profiles[k] = _fitted_flap(prm, section, design.thickness)
    return design.copy(key_profiles=profiles, name=f"{design.name} (inverted face)", frame_sweeps={})


def _fitted_flap(prm: np.ndarray, section: np.ndarray, thickness: float) -> np.ndarray:
    """``prm`` with its flap end on the section's last point and the (joint tangent, flap
    length) that fit the section best among the shell-valid ones (``prm`` unchanged but for the
    flap end where none is valid)."""
    best, best_misfit = prm.copy(), np.inf
    best[ProfileParam.FLAP_END_Y] = section[-1, 1]
    b0 = prm[[ProfileParam.B0_X, ProfileParam.B0_Y]]
    chord = np.linalg.norm(section[-1] - b0)
    if prm[ProfileParam.WALL_LENGTH] >= MAX_LEG_RATIO * np.linalg.norm(
        prm[[ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]] - b0
    ):
        return best  # the wall's own leg reaches its chord: no flap makes this profile valid
    u = np.linspace(0.0, 1.0, 201)
    for theta in prm[ProfileParam.THETA] + np.linspace(-0.6, 0.6, 25):
        for length in np.linspace(0.1, MAX_LEG_RATIO, 33) * chord:
            trial = best.copy()
            trial[ProfileParam.THETA], trial[ProfileParam.FLAP_LENGTH] = theta, length
            curve = profile_points(trial, u)
            if _offset_margin(curve, thickness) < MIN_OFFSET:
                continue
            flap = curve[u >= 0.5]
            order = np.argsort(flap[:, 0])
            misfit = float(np.mean((np.interp(section[:, 0], flap[order, 0], flap[order, 1]) - section[:, 1]) ** 2))
            if misfit < best_misfit:
                best_misfit, chosen = misfit, trial
    return chosen if np.isfinite(best_misfit) else best


def _offset_margin(curve: np.ndarray, thickness: float) -> float:
    """Least 1 + tau kappa along a sampled profile (S, 2) [mm] (<= 0: the shell's offset folds)."""
    d1 = np.gradient(curve, axis=0)
    d2 = np.gradient(d1, axis=0)
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1), 1e-12) ** 3
    return float((1.0 + thickness * kappa).min())


def reference_candidate(
    paper_data, face_query, surface_path, *, thickness: float, keys: int = REFERENCE_KEYS, device=None
) -> Candidate:
    """Our swept surface fitted to a reference cushion surface (the paper's 300 x 51 grid OBJ),
    with a key profile on each of the rail's 50 frames (15 keys leave 0.8 mm RMS between them
    on the paper's face1 result, 50 keys 0.08 mm)."""
    grid = maskdesign.read_reference_surface(surface_path)[:, ::-1]  # (rail, profile wall -> flap)
    # The fitted joint stays where the mesh has it (anchor "cut"): moving it onto the rail, as the
    # initialisation does, would change the shape being evaluated.
    fitted = maskdesign.fit_initial_custom(
        paper_data, face_query, keys=keys, thickness=thickness, surface=grid, anchor="cut", device=device
    )
    design = fitted.design.copy(name=f"reference: {Path(surface_path).name}")
    distance = surface_distance(design, grid.reshape(-1, 3), device=device)
    return Candidate(
        label="reference",
        design=design,
        source=(
            f"our swept surface fitted to {Path(surface_path).name} (the paper initialisation's rail, {keys} key "
            "profiles cut from the mesh)"
        ),
        fit_error_mm={
            "surface_rms": float(np.sqrt(np.mean(distance**2))),
            "surface_max": float(distance.max()),
            "key_profile_rms": float(np.sqrt(np.mean(fitted.key_rms**2))),
            "key_profile_max": float(fitted.key_max.max()),
        },
    )


def surface_distance(design: CushionDesign, points: np.ndarray, *, device=None) -> np.ndarray:
    """Distance [mm] of points (M, 3) [mm] to ``design``'s contact surface (h = 0), sampled at
    the export resolution (51 x 300) -> (M,)."""
    topology = build_topology(EXPORT_RESOLUTION)
    nodes, _, _ = SweptSurface.for_design(design, EXPORT_RESOLUTION, device).evaluate_design(design)
    surface = FaceMesh(vertices=nodes, triangles=topology.contact_faces, name=design.name)
    phi, _, _ = FaceQuery(surface, device).signed_distance(np.asarray(points, dtype=np.float64), max_dist=100.0)
    return np.abs(phi)


def evaluate_candidates(
    placement: ScenePlacement,
    candidates: list,
    settings: SolverSettings,
    *,
    resolution,
    material,
    device=None,
    therapy: TherapySettings | None = None,
    tissue=None,
    protocol_faces: tuple = (),
    on_stage=None,
) -> tuple:
    """Solve every buildable candidate on every face of ``placement``, one batch per key-profile
    layout (cushions with the same knots and key parameters share a batch); returns a
    :class:`CandidateResult` per candidate (a candidate whose shell cannot be meshed carries the
    error and no measures) and the shells' topology (None where nothing could be built).

    The paper's measures come from the fit without air (the frame where the scene places it:
    equal displacement).  With ``therapy``, each candidate also gets its seal under those
    conditions (:func:`warpmask.therapy.seal.therapy_outcome`): its highest sealed pressure (the
    least over the expressions) and least strap force sealing the target (the largest).
    ``tissue``: the scene's soft-tissue layer (:class:`warpmask.therapy.tissue.TissueSettings`),
    for every fit.  ``protocol_faces``: (label, layer or None for the rigid face) pairs on which
    each candidate is also evaluated by the fair protocol (:mod:`warpmask.therapy.protocol`, needs
    ``therapy``): at equal strap force and at its least sealing strap force.  ``on_stage(text)``
    says which protocol face comes next."""
    usable = [c for c in candidates if c.design is not None and not c.error]
    for c in usable:  # a shell that cannot be meshed fails alone, before the batch
        try:
            _builder([c], placement).finalize(resolution=resolution, material=material, device=device)
        except ShellGeometryError as exc:
            c.error = f"the shell cannot be meshed: {exc}"
    groups = {}
    for c in usable:
        if not c.error:
            groups.setdefault((tuple(np.round(c.design.key_t, 9)), tuple(np.round(c.design.knots.tau, 9))), []).append(
                c
            )
    results = {id(c): CandidateResult(candidate=c) for c in candidates}
    topology = None
    weights = np.asarray(placement.expression_weights, dtype=float)
    weights = weights / weights.sum()
    faces = len(placement.faces)
    for group in groups.values():
        model = _builder(group, placement).finalize(resolution=resolution, material=material, device=device)
        topology = model.topology
        solver = SolverQuasiStatic(model, settings)
        apply_tissue(solver, tissue)
        state, report = solver.solve(model.state())
        forces, _ = solver.elastic_forces(state.positions)
        measures = compute_measures(model, state.positions, forces)
        x = state.positions.numpy()
        outcome = None if therapy is None else therapy_outcome(solver, model.state(), therapy)
        fair = {}
        for label, layer in protocol_faces:
            if on_stage is not None:
                on_stage(
                    f"the fair protocol on the {label}: {len(group)} cushions at a {therapy.compare_strap_force:.3g} N "
                    f"strap, then at the least strap force sealing {therapy.seal_target:.3g} cmH2O"
                )
            solver.set_contact_weights(None)
            apply_tissue(solver, layer)
            fair[label] = protocol_points(solver, therapy, least=outcome.least if layer == tissue else None)
        for c_index, c in enumerate(group):
            r = results[id(c)]
            rows = range(c_index * faces, (c_index + 1) * faces)
            m = [measures[d] for d in rows]
            r.solves = [report.select(d).to_mapping() for d in rows]
            r.positions = [x[d] for d in rows]
            r.pressure = [mm.pressure for mm in m]
            touching = all(mm.in_contact for mm in m)
            if outcome is not None:
                r.therapy = _seal_columns(outcome, therapy, rows)
            r.terms = _terms(m, weights)
            r.fair = {label: _fair_columns(points, rows, weights) for label, points in fair.items()}
            if not touching:
                c.error = "the cushion does not touch the face"
            elif not all(s["status"] == "converged" for s in r.solves):
                c.error = (
                    "the fit did not converge ("
                    + ", ".join(f"{s['status']} at {s['relative_residual']:.2e}" for s in r.solves)
                    + ")"
                )
    return [results[id(c)] for c in candidates], topology


def _terms(measures: list, weights: np.ndarray) -> dict:
    """A candidate's measures over its expressions (``measures``, one per face): the weighted
    means of E_leak, E_comf, the total force and the contact area, the largest peak pressure, and
    the weighted means of the refinement-converging seal variation and RMS pressure."""
    touching = all(m.in_contact for m in measures)
    resolved = lambda get: float(sum(w * get(m.resolved) for w, m in zip(weights, measures))) if touching else None  # noqa: E731
    return {
        "seal_variation": resolved(lambda r: r.seal_variation),
        "rms_pressure_MPa": resolved(lambda r: r.rms_pressure),
        "E_leak": float(sum(w * m.e_leak for w, m in zip(weights, measures))),
        "E_comf": float(sum(w * m.e_comf for w, m in zip(weights, measures))) if touching else None,
        "total_force_N": float(sum(w * m.total_force for w, m in zip(weights, measures))),
        "max_pressure_MPa": float(max(m.pressure.max() for m in measures)),
        "contact_area_mm2": float(sum(w * m.area_sum.sum() for w, m in zip(weights, measures))),
    }


def _fair_columns(points: dict, rows, weights: np.ndarray) -> dict:
    """A candidate's two points of the fair protocol over its expressions (rows of the batch):
    the measures as :func:`_terms`, the strap force the largest and the seal pressure the least
    over the expressions; an expression's error is the candidate's."""
    out = {}
    for key, per_design in points.items():
        p = [per_design[d] for d in rows]
        errors = [q.error for q in p if q.error]
        notes = [q.note for q in p if q.note]
        out[key] = {
            "strap_force_N": float(max(q.strap_force for q in p)),
            "air_pressure_cmH2O": float(p[0].pressure),
            "seal_pressure_cmH2O": float(min(q.seal_pressure for q in p)),
            "leak_L_per_min": None
            if any(q.leak_flow is None for q in p)
            else float(sum(w * q.leak_flow for w, q in zip(weights, p))),
            **(_terms([q.measures for q in p], weights) if all(q.measures is not None for q in p) else {}),
            "frame_offset_mm": [q.fit.get("frame_offset_mm") for q in p],
            "error": errors[0] if errors else None,
            "note": notes[0] if notes else None,
            "solves": [q.solve for q in p],
        }
    return out


def _seal_columns(outcome, therapy: TherapySettings, rows) -> dict:
    """A candidate's seal over its expressions (rows of the batch): the worst of them."""
    maps = [outcome.to_mapping(therapy, d) for d in rows]
    return {
        "sealed_at_scene_pressure": all(m["seal"]["sealed"] for m in maps),
        "min_margin_cmH2O": min(m["seal"]["min_margin_cmH2O"] for m in maps),
        "highest_sealed_pressure_cmH2O": min(m["highest_sealed_pressure"]["value_cmH2O"] for m in maps),
        "least_sealing_strap_force_N": max(m["least_sealing_strap_force"]["value_N"] for m in maps),
        "per_expression": maps,
    }


def _builder(candidates: list, placement: ScenePlacement) -> ModelBuilder:
    builder = ModelBuilder()
    faces = [builder.add_face(f) for f in placement.faces]
    for c in candidates:
        for f in faces:
            builder.add_cushion(c.design, f)
    return builder


def winners(results: list) -> dict:
    """{measure: label} of the cushion with the least E_leak and the least E_comf (among the
    cushions that were evaluated without error)."""
    ok = [r for r in results if not r.candidate.error and r.terms]
    out = {}
    for key in ("E_leak", "E_comf"):
        scored = [r for r in ok if r.terms.get(key) is not None]
        out[key] = min(scored, key=lambda r: r.terms[key]).candidate.label if scored else None
    # The seal: the cushion that seals the target pressure with the least strap force.
    sealing = [r for r in ok if r.therapy and np.isfinite(r.therapy["least_sealing_strap_force_N"])]
    out["seal"] = (
        min(sealing, key=lambda r: r.therapy["least_sealing_strap_force_N"]).candidate.label if sealing else None
    )
    return out


def fair_winners(results: list, face: str) -> dict:
    """The fair protocol's winners on ``face`` (a label of :func:`protocol_faces`): at equal strap
    force the least E_leak and E_comf; at the least sealing strap force the cushion that needs the
    least and the one of lowest peak pressure (among the points evaluated without error)."""
    out = {}
    for point, keys in (
        (EQUAL_STRAP, {"E_leak": "E_leak", "E_comf": "E_comf"}),
        (SEALING_STRAP, {"strap_force": "strap_force_N", "peak_pressure": "max_pressure_MPa"}),
    ):
        ok = [
            (r.candidate.label, r.fair[face][point])
            for r in results
            if not r.candidate.error and face in r.fair and not r.fair[face][point]["error"]
        ]
        for name, key in keys.items():
            scored = [(label, c[key]) for label, c in ok if c.get(key) is not None and np.isfinite(c[key])]
            out[f"{point}:{name}"] = min(scored, key=lambda lc: lc[1])[0] if scored else None
    return out


def write_compare(comparison: Comparison, out: Path, *, plots: bool = True) -> dict:
    """Write ``compare.json``, ``compare.md`` and (``plots``) ``pressure.png`` into ``out``;
    returns the summary mapping (``compare.json``'s)."""
    out = Path(out)
    results, topology, settings = comparison.results, comparison.topology, comparison.settings
    best = winners(results)
    summary = {
        "scene": comparison.scene_name,
        "units": {
            "length": "mm",
            "force": "N",
            "pressure": "MPa",
            "E_leak": "N^4 + mm^4 (paper Eq. 12)",
            "E_comf": "MPa^2",
        },
        "solver": {"tolerance": settings.tolerance, "contact_weight_N_per_mm": settings.contact_weight},
        "protocols": {
            "equal_displacement": (
                "the paper's: every cushion pressed to the frame position the scene places it at, no air; the "
                "top-level measures and 'winners'"
            ),
            "fair": (
                "every cushion from rest with its frame force-controlled (warpmask.therapy.protocol), on each face: "
                f"'{EQUAL_STRAP}' at the same strap force for all, no air; '{SEALING_STRAP}' at the least strap "
                "force that seals the seal target, that pressure on the air side; per cushion under 'fair'"
            ),
            "fair_faces": {
                label: None if layer is None else layer.to_mapping()
                for label, layer in comparison.protocol_faces.items()
            },
        },
        "winners": best,
        "fair_winners": {face: fair_winners(results, face) for face in comparison.protocol_faces},
        "therapy": None if comparison.therapy is None else comparison.therapy.to_mapping(),
        "cushions": [
            {
                "label": r.candidate.label,
                "name": r.candidate.design.name if r.candidate.design is not None else None,
                "source": r.candidate.source,
                "status": "failed" if r.candidate.error else "evaluated",
                "error": r.candidate.error or None,
                "fit_error_mm": r.candidate.fit_error_mm or None,
                "design_run": r.candidate.reported or None,
                **r.terms,
                "solves": r.solves,
                "therapy": r.therapy or None,
                "fair": r.fair or None,
            }
            for r in results
        ],
        "design_time_s": comparison.design_seconds,
    }
    if plots and topology is not None:
        from warpmask.records.plots import comparison_figure, save_figure

        shown = [r for r in results if r.positions]
        panels = [
            (
                r.candidate.label,
                r.positions[0],
                r.pressure[0],
                f"E_leak {r.terms['E_leak']:.4g}, E_comf {_fmt(r.terms['E_comf'], '.3g')}",
            )
            for r in shown
        ]
        summary["pressure_picture"] = Path(
            save_figure(
                comparison_figure(comparison.placement.faces[0], topology.contact_faces, panels), out / "pressure.png"
            )
        ).name
    atomic_write(out / "compare.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))
    atomic_write(out / "compare.md", lambda tmp: tmp.write_text(compare_markdown(summary)))
    return summary


def compare_markdown(summary: dict, *, heading: bool = True) -> str:
    """The comparison table of ``compare.json``'s mapping."""
    lines = [f"# {summary['scene']}: generic, inverted-face and designed cushions", ""] if heading else []
    lines += fair_markdown(summary)
    lines += [
        "Equal displacement (the paper's protocol): every cushion pressed to the frame position the scene places it "
        "at, no air. A cushion that presses less wins E_leak and E_comf here by pressing less; the tables above "
        "compare at equal strap force.",
        "",
        "| cushion | E_leak | E_comf [MPa²] | total force [N] | peak pressure [MPa] | contact area [mm²] | seal "
        "variation | RMS pressure [MPa] | fit residual | status |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for c in summary["cushions"]:
        residual = max((s["relative_residual"] for s in c["solves"]), default=None)
        status = c["error"] or "evaluated"
        run = c.get("design_run")
        if run and c.get("E_leak") is not None and abs(c["E_leak"] / run["E_leak"] - 1.0) > PATH_TOLERANCE:
            status += (
                " (its design run, each step warm-started from the last, ended on another equilibrium: E_leak "
                f"{run['E_leak']:.4g})"
            )
        if c.get("fit_error_mm"):
            status += (
                f" (our surface to the mesh: RMS {c['fit_error_mm']['surface_rms']:.2f} mm, max "
                f"{c['fit_error_mm']['surface_max']:.2f} mm)"
            )
        lines.append(
            f"| {c['label']} | {_fmt(c.get('E_leak'), '.4g')} | {_fmt(c.get('E_comf'), '.4g')} | "
            f"{_fmt(c.get('total_force_N'), '.3g')} | "
            f"{_fmt(c.get('max_pressure_MPa'), '.3g')} | {_fmt(c.get('contact_area_mm2'), '.4g')} | "
            f"{_fmt(c.get('seal_variation'), '.3g')} | {_fmt(c.get('rms_pressure_MPa'), '.3g')} | "
            f"{_fmt(residual, '.1e')} | {status} |"
        )
    w = summary["winners"]
    lines += ["", f"Least E_leak: **{w['E_leak']}**; least E_comf: **{w['E_comf']}**.", ""]
    t = summary.get("therapy")
    if t is not None:
        strap = "the scene's fixed frame" if t["strap_force_N"] is None else f"a {t['strap_force_N']:.3g} N strap"
        lines += [
            f"Seal under therapy ({t['pressure_cmH2O']:.3g} cmH2O on the air side, {t['load']} load; highest sealed "
            f"pressure with {strap}; "
            f"least strap force sealing {t['seal_target_cmH2O']:.3g} cmH2O):",
            "",
            f"| cushion | seals at {t['pressure_cmH2O']:.3g} cmH2O | least seal margin [cmH2O] | highest sealed "
            f"pressure [cmH2O] | least strap force sealing {t['seal_target_cmH2O']:.3g} cmH2O [N] |",
            "| --- | --- | ---: | ---: | ---: |",
        ]
        for c in summary["cushions"]:
            s = c.get("therapy")
            if s:
                lines.append(
                    f"| {c['label']} | {'yes' if s['sealed_at_scene_pressure'] else 'no'} | "
                    f"{s['min_margin_cmH2O']:.3g} | {s['highest_sealed_pressure_cmH2O']:.3g} | "
                    f"{_strap(s['least_sealing_strap_force_N'])} |"
                )
        lines += [
            "",
            f"Seals {t['seal_target_cmH2O']:.3g} cmH2O with the least strap force: "
            f"**{w.get('seal') or 'none of them'}**.",
            "",
        ]
    return "\n".join(lines)


_MEASURE_COLUMNS = (
    ("peak pressure [MPa]", "max_pressure_MPa", ".3g"),
    ("E_comf [MPa²]", "E_comf", ".4g"),
    ("E_leak", "E_leak", ".4g"),
    ("contact area [mm²]", "contact_area_mm2", ".4g"),
    ("total force [N]", "total_force_N", ".3g"),
)


def _fair_table(summary: dict, face: str, point: str, columns: tuple, fine: str) -> list:
    """One fair-protocol table: a row per cushion with ``columns`` ((heading, key, format); the
    format ``strap`` for a strap force that may be inf) and its status (``fine`` without error)."""
    lines = [
        "| cushion | " + " | ".join(c[0] for c in columns) + " | status |",
        "| --- | " + "---: | " * len(columns) + "--- |",
    ]
    for c in summary["cushions"]:
        p = (c.get("fair") or {}).get(face, {}).get(point)
        if p:
            cells = [_strap(p[key]) if spec == "strap" else _fmt(p.get(key), spec) for _, key, spec in columns]
            lines.append(f"| {c['label']} | " + " | ".join(cells) + f" | {p['error'] or fine} |")
    return lines


def fair_markdown(summary: dict) -> list:
    """The fair protocol's tables of ``compare.json``'s mapping, one pair per face (no lines
    where the comparison has none)."""
    faces = summary.get("protocols", {}).get("fair_faces") or {}
    t = summary.get("therapy") or {}
    target = t.get("seal_target_cmH2O", 0)
    equal = (
        ("strap force [N]", "strap_force_N", ".3g"),
        ("seal pressure [cmH2O]", "seal_pressure_cmH2O", ".3g"),
        (f"leak at {target:.3g} cmH2O [L/min]", "leak_L_per_min", ".3g"),
        *_MEASURE_COLUMNS,
    )
    sealing = (("strap force [N]", "strap_force_N", "strap"), *_MEASURE_COLUMNS)
    lines = []
    for face, layer in faces.items():
        where = face if layer is None else f"{face} ({layer['young_MPa']} MPa, {layer['thickness_mm']} mm)"
        w = summary["fair_winners"][face]
        lines += [
            f"## Fair protocol on the {where}",
            "",
            "From rest, the frame force-controlled along the mask axis. "
            f"At equal strap force ({t.get('compare_strap_force_N', 0):.3g} N for every cushion, no air); seal "
            f"pressure: the highest therapy pressure sealed at that strap force ({t.get('seal_criterion', 'pressure')}"
            " criterion); leak: the air estimated to escape through the gaps under the cushion at the seal target "
            "with that strap force:",
            "",
            *_fair_table(summary, face, EQUAL_STRAP, equal, "evaluated"),
            "",
            f"Least E_leak: **{w[EQUAL_STRAP + ':E_leak']}**; least E_comf: **{w[EQUAL_STRAP + ':E_comf']}**.",
            "",
            f"At the least strap force sealing {target:.3g} cmH2O (that pressure on the air side):",
            "",
            *_fair_table(summary, face, SEALING_STRAP, sealing, "sealed"),
            "",
            f"Seals with the least strap force: **{w[SEALING_STRAP + ':strap_force'] or 'none of them'}**; lowest "
            f"peak pressure when sealed: **{w[SEALING_STRAP + ':peak_pressure'] or 'none of them'}**.",
            "",
        ]
    return lines


def _strap(value: float) -> str:
    return "does not seal" if not np.isfinite(value) else f"{value:.3g}"


def _fmt(value, spec: str) -> str:
    return "–" if value is None else format(value, spec)
