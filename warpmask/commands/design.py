"""Design a scene's cushion (``warpmask design``): optimise it and write the results.

``design.json`` (units: mm, N, MPa) holds the paper's Table 1 columns (face #tri, cushion #tri,
#tet, initial and optimised E_leak and E_comf, time), the initial and optimised evaluations
(every objective term, every constraint margin, the solve's residual and penetration), the
per-step history, the stop reason, the hard-constraint violations (none for a valid design) and
the optimised design's parameters (``CushionDesign.to_mapping``: reload with
:func:`warpmask.io.design_file.load_design` to re-evaluate it with ``warpmask fit --design`` or to go on optimising it
with ``warpmask design --start``).  Beside it: the optimised cushion's surface and watertight
shell (STL by default), ``deformed.ply``, the optimised cushion at equilibrium with a
per-vertex ``pressure`` [MPa], and ``report.md`` (:mod:`warpmask.records.report`); on request the PNG
plots of :mod:`warpmask.records.plots`.  With a placement search (``--place``, a scene's
``[placement]``), ``placement`` holds the chosen size, the shift (lateral, up, n) [mm] and tilt
[rad] and every size's start; the initial design is then the placed one.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from warpmask.commands.choose_placement import PlacementChoice, choose_placement
from warpmask.commands.placement import SceneSetup, missing_skin_note, placed_through_model, with_design
from warpmask.design.map import FROM_REST_TOLERANCE, Coupling, DesignError, DesignMap, Evaluation, GradientMethod
from warpmask.design.objective import hard_violations
from warpmask.design.optimizer import OptimiserResult, StepRecord, minimise, minimise_batch
from warpmask.design.rigid_placement import PlacementSettings
from warpmask.design.settings import DesignSettings
from warpmask.geometry.cushion import CushionDesign
from warpmask.geometry.sweep import EXPORT_RESOLUTION
from warpmask.geometry.tetmesh import ShellGeometryError
from warpmask.io.export import atomic_write, shell_nodes, write_deformed, write_shell_meshes
from warpmask.records.report import write_report
from warpmask.sim.counters import count_device_work
from warpmask.sim.model import ModelBuilder
from warpmask.sim.profile import part
from warpmask.sim.solver import SolveMode, SolverQuasiStatic, SolverSettings
from warpmask.therapy.fit import solve_therapy
from warpmask.therapy.seal import therapy_outcome
from warpmask.therapy.settings import CMH2O_MPA, PressureLoad, TherapySettings
from warpmask.therapy.tissue import apply_tissue, tissue_weights


def design_solver_settings(base: SolverSettings, settings: DesignSettings) -> SolverSettings:
    """The solver settings a gradient path needs, from a scene's solver settings."""
    if settings.gradient is GradientMethod.ADJOINT:
        return replace(
            base,
            mode=SolveMode.TOLERANCE,
            tolerance=min(base.tolerance, settings.tolerance),
            newton_iterations=max(base.newton_iterations, 200),
        )
    return replace(
        base,
        mode=SolveMode.FIXED,
        newton_iterations=settings.tape_newton_iterations,
        cg_iterations=settings.tape_cg_iterations,
    )


@dataclass(kw_only=True)
class DesignResult:
    setup: SceneSetup
    settings: DesignSettings
    solver_settings: SolverSettings
    initial: Evaluation
    final: Evaluation
    optimiser: OptimiserResult
    design: CushionDesign
    violations: list
    setup_seconds: float  # building the design map (the initial equilibrium included)
    seconds: float  # the whole design: set-up and optimisation
    therapy: dict | None = None  # the scene's [therapy]: frame offset, initial and optimised seal
    placement: PlacementChoice | None = None  # the size and placement chosen before the shape
    from_rest: dict | None = None  # the from-rest checks of the steps: checked, checks, switches, tolerance
    device_work: dict | None = None  # the optimisation's launches and read-backs (sim.counters), in all and per step
    profile: dict | None = None  # [s] per part of the run, where profiled (sim.profile; `warpmask design` does)


def design_map_for(model, settings: DesignSettings, solver_settings: SolverSettings, **kw) -> DesignMap:
    return DesignMap(
        model,
        solver_settings=design_solver_settings(solver_settings, settings),
        weights=settings.weights,
        constraints=settings.constraints,
        method=settings.gradient,
        free_trajectory=settings.free_trajectory,
        **kw,
    )


def checks_from_rest(settings: DesignSettings) -> bool:
    """Whether a design's steps are checked from rest (the adjoint path with ``from_rest``)."""
    return settings.from_rest and settings.gradient is GradientMethod.ADJOINT


def optimiser_hooks(design_map: DesignMap, settings: DesignSettings) -> dict:
    """The optimiser's hooks on a design map: accepted steps warm-start the next solves, and are
    checked from rest where the settings ask for it."""
    return {
        "on_accept": design_map.accept,
        "verify": design_map.check_from_rest if checks_from_rest(settings) else None,
    }


def _violations(evaluation: Evaluation, settings: DesignSettings) -> list:
    return sorted({v for margins in evaluation.margins for v in hard_violations(margins, settings.constraints)})


def run_design(
    setup: SceneSetup,
    settings: DesignSettings,
    solver_settings: SolverSettings,
    *,
    on_step=None,
    placement: PlacementSettings | None = None,
    on_stage=None,
) -> DesignResult:
    """Optimise the scene's cushion; ``on_step(StepRecord)`` reports progress.

    With ``placement``, the size and rigid placement are chosen first
    (:mod:`warpmask.commands.choose_placement`, ``on_stage(text)`` hears of each size) and the
    shape is designed from there; a scene with expressions is designed as placed, with a note.
    With the scene's ``[therapy]``, every solve of the design carries the therapy pressure (the
    seal objective's: its seal target) on each step's rest air side, a dead load, so that the
    gradient stays exact (a follower load would make the adjoint system non-symmetric; the final
    fits use the scene's load); with a strap force, the cushion
    is first moved along the mask axis to the frame position where the strap force balances the
    initial design (the design then keeps that frame).  The initial and the optimised cushions
    are then fitted under the full therapy conditions, with their seal and seal searches."""
    began = time.perf_counter()
    therapy = setup.scene.therapy
    sealing = settings.weights.strap > 0.0 or settings.weights.seal > 0.0
    if sealing and therapy is None:
        therapy = TherapySettings(pressure=TherapySettings().seal_target)  # report the seal it is designed for
    # The seal objective's solves carry the target pressure whose seal it designs for.
    pressure = 0.0 if therapy is None else (therapy.seal_target if sealing else therapy.pressure) * CMH2O_MPA
    tissue = setup.scene.tissue

    def build_map(s: SceneSetup, design_settings: DesignSettings, **kw) -> DesignMap:
        weights = None if tissue is None else tissue_weights(s.model, tissue, solver_settings.contact_weight)
        return design_map_for(
            s.model,
            design_settings,
            solver_settings,
            expression_weights=s.expression_weights,
            pressure=pressure,
            contact_weights=weights,
            seal_pressure=pressure if sealing else None,
            **kw,
        )

    def start(s: SceneSetup, design_settings: DesignSettings, **kw) -> tuple:
        return _started(s, lambda x: build_map(x, design_settings, **kw), on_stage)

    def at_strap(s: SceneSetup) -> SceneSetup:
        return _strap_placed(s, therapy, solver_settings)[0]

    forced = therapy is not None and therapy.strap_force is not None
    choice = None
    if placement is not None and setup.model.design_count != 1:
        if on_stage is not None:
            on_stage("placement: off for a scene with expressions (one cushion on several faces is designed as placed)")
        placement = None
    if placement is not None:
        with part("placement search"):
            setup, choice = choose_placement(
                setup, settings, placement, start, at_strap=at_strap if forced else None, on_stage=on_stage
            )
    offset = None
    if forced:  # with a placement search, from where it left the cushion (each size was balanced there first)
        with part("strap balance"):
            setup, offset = _strap_placed(setup, therapy, solver_settings)
    with part("set-up"):
        design_map, setup = start(setup, settings)
    setup_seconds = time.perf_counter() - began
    with count_device_work() as work, part("optimisation"):
        result = minimise(
            design_map.evaluate,
            design_map.z0,
            settings.optimiser,
            on_step=on_step,
            **optimiser_hooks(design_map, settings),
        )
    steps = len(result.history) - 1
    device_work = {
        "total": work.to_mapping(),
        "per_step": work.per(steps),
        "per_evaluation": work.per(result.evaluations),
    }
    final = result.best
    violations = _violations(final, settings)
    design = design_map.design_at(result.z)
    design.name = f"{setup.design.name} (optimised)"
    outcome = None
    if therapy is not None:
        with part("therapy outcomes"):
            outcome = {
                "frame_offset_mm": offset,
                "design_pressure_cmH2O": pressure / CMH2O_MPA,
                **_therapy_outcomes(setup, [setup.design, design], therapy, solver_settings, ("initial", "optimised")),
            }
    return DesignResult(
        placement=choice,
        therapy=outcome,
        setup=setup,
        settings=settings,
        solver_settings=design_map.solver.settings,
        initial=result.history[0].evaluation,
        final=final,
        optimiser=result,
        design=design,
        violations=violations,
        setup_seconds=setup_seconds,
        seconds=time.perf_counter() - began,
        device_work=device_work,
        from_rest={
            "checked": checks_from_rest(settings),
            "checks": design_map.from_rest_checks,
            "switches": design_map.from_rest_switches,
            "tolerance": FROM_REST_TOLERANCE,
        },
    )


def _strap_placed(setup: SceneSetup, therapy: TherapySettings, solver_settings: SolverSettings) -> tuple:
    """The scene moved to the frame position where the strap force balances its initial
    cushion (under the design's pressure load, on the rest air side), and that offset [mm]."""
    solver = SolverQuasiStatic(setup.model, solver_settings)
    apply_tissue(solver, setup.scene.tissue)
    fit = solve_therapy(solver, setup.model.state(), replace(therapy, load=PressureLoad.REST))
    if not fit.balanced[0]:
        raise DesignError(
            f"{setup.scene.source}: the strap force cannot be balanced for the initial cushion: {fit.reason[0]}"
        )
    offset = float(fit.offset[0])
    moved = setup.design.copy(control_points=setup.design.control_points - offset * setup.design.normal)
    return with_design(setup, moved), offset


def _therapy_outcomes(
    setup: SceneSetup, designs: list, therapy: TherapySettings, solver_settings: SolverSettings, labels: tuple
) -> dict:
    """{label: seal summary} of each design on the scene's [face], fitted together under the
    therapy conditions (:func:`warpmask.therapy.seal.therapy_outcome`)."""
    builder = ModelBuilder()
    face = builder.add_face(setup.face)
    for d in designs:
        builder.add_cushion(d, face)
    model = builder.finalize(
        resolution=setup.scene.resolution, material=setup.scene.material, device=setup.model.device
    )
    solver = SolverQuasiStatic(model, solver_settings)
    apply_tissue(solver, setup.scene.tissue)
    outcome = therapy_outcome(solver, model.state(), therapy)
    return {label: outcome.to_mapping(therapy, k) for k, label in enumerate(labels)}


def _started(setup: SceneSetup, build, on_stage=None) -> tuple:
    """The design map ``build(setup)`` and its set-up; where its initial design cannot be
    evaluated (a fit that does not converge: the flap's edge caught in a crease the scan's
    landmarks misplaced), built again on the scene placed through its face model where it names
    one (:func:`~warpmask.commands.placement.placed_through_model`; ``on_stage(text)`` hears of it)."""
    try:
        return build(setup), setup
    except DesignError as exc:
        if not exc.invalid:
            raise  # not the start's equilibrium: the settings' error, as it is
        again = placed_through_model(setup, str(exc), device=setup.model.device)
        if again is None:
            raise _with_missing_skin(exc, setup) from None
        if on_stage is not None:
            on_stage(
                f"the cushion placed through the scan's landmarks cannot start the design ({exc}): placed again "
                "through the face model"
            )
        try:
            return build(again), again
        except DesignError as second:
            both = DesignError(f"{exc}; placed again through the face model: {second}", invalid=second.invalid)
            raise _with_missing_skin(both, again) from None


def _with_missing_skin(exc: DesignError, setup: SceneSetup) -> DesignError:
    """``exc`` with, where the scan ends under the cushion, the note saying so (the likely cause)."""
    note = missing_skin_note(setup.face, setup.model.rest_numpy(0))
    return exc if note is None else DesignError(f"{exc}; {note}", invalid=exc.invalid)


def place_for_batch(
    setup: SceneSetup, settings: DesignSettings, solver_settings: SolverSettings, placement: PlacementSettings
) -> tuple:
    """One face of a batch placed before its shape: (the set-up with the chosen size and
    placement, its :class:`PlacementChoice`), by :func:`choose_placement` on the face's own model
    with the batch's objective (no therapy or tissue terms, as :func:`run_design_batch`); a start
    that cannot be evaluated is placed again through the face model as in :func:`run_design`."""

    def start(s: SceneSetup, design_settings: DesignSettings, **kw) -> tuple:
        return _started(s, lambda x: design_map_for(x.model, design_settings, solver_settings, **kw))

    return choose_placement(setup, settings, placement, start)


def run_design_batch(
    model, setups: list, settings: DesignSettings, solver_settings: SolverSettings, *, on_step=None
) -> list:
    """Optimise one cushion per face of a batch ``model`` (design k on ``setups[k]``'s face, one
    template topology) together: the solves, gradients and line searches of all the faces run
    as one batch (:class:`Coupling.INDEPENDENT`, :func:`minimise_batch`).  ``on_step(k,
    StepRecord)`` reports face k's steps.  Returns one :class:`DesignResult` per face; its
    times are the batch's divided by the batch size (amortised).

    Raises :class:`DesignError` whose ``invalid`` names the faces that cannot start."""
    start = time.perf_counter()
    design_map = design_map_for(model, settings, solver_settings, coupling=Coupling.INDEPENDENT)
    setup_seconds = time.perf_counter() - start
    results = minimise_batch(
        design_map.evaluate, design_map.z0, settings.optimiser, on_step=on_step, **optimiser_hooks(design_map, settings)
    )
    designs = design_map.designs_at(np.stack([r.z for r in results]))
    share = 1.0 / len(setups)
    seconds = time.perf_counter() - start
    return [
        batch_result(
            setup,
            result,
            design,
            settings,
            design_map.solver.settings,
            setup_seconds=setup_seconds * share,
            seconds=seconds * share,
            batch_checks=design_map.from_rest_checks,
        )
        for setup, result, design in zip(setups, results, designs)
    ]


def batch_result(
    setup: SceneSetup,
    result: OptimiserResult,
    design: CushionDesign,
    settings: DesignSettings,
    solver_settings: SolverSettings,
    *,
    setup_seconds: float,
    seconds: float,
    batch_checks: int,
) -> DesignResult:
    """The :class:`DesignResult` of one design of a batch: its optimiser's result and its design at
    the result's variables; ``setup_seconds`` and ``seconds`` are its share of the batch's [s];
    ``batch_checks`` the from-rest checks of the batch it was designed in."""
    design.name = f"{setup.design.name} (optimised)"
    return DesignResult(
        setup=setup,
        settings=settings,
        solver_settings=solver_settings,
        initial=result.history[0].evaluation,
        final=result.best,
        optimiser=result,
        design=design,
        violations=_violations(result.best, settings),
        setup_seconds=setup_seconds,
        seconds=seconds,
        from_rest={
            "checked": checks_from_rest(settings),
            "switches": sum(r.evaluation.tracked_objective is not None for r in result.history),
            "batch_checks": batch_checks,
            "tolerance": FROM_REST_TOLERANCE,
        },
    )


def _step_row(record: StepRecord) -> dict:
    e = record.evaluation
    return {
        "step": record.step,
        "objective": record.objective,
        "step_size": record.step_size,
        "gradient_norm_inf": record.gradient_norm,
        "evaluations": record.evaluations,
        "time_s": record.seconds,
        "terms": e.terms,
        "margins": e.margins,
        "solve": [
            {
                "relative_residual": float(e.report.relative_residual[d]),
                "max_penetration_mm": float(e.report.max_penetration[d]),
                "newton_iterations": e.report.newton_iterations,
            }
            for d in range(len(e.terms))
        ],
        # Where the step's from-rest equilibrium differed from the warm-started one (which had this E).
        "tracked_objective": e.tracked_objective,
    }


def _weighted(evaluation: Evaluation, key: str, weights) -> float:
    return float(sum(w * t[key] for w, t in zip(weights, evaluation.terms)))


def write_design(
    result: DesignResult, out: Path, *, formats=("stl",), plots: bool = False, records: dict | None = None
) -> dict:
    """Write ``design.json``, the optimised cushion's meshes, ``deformed.ply`` and ``report.md``
    into ``out``; with ``plots`` also the PNGs of :mod:`warpmask.records.plots` (needs matplotlib).
    ``records``: {kind: path} of the Rerun and USD records written during the run."""
    outputs = design_outputs(result, formats=formats, records=records)
    if not plots:
        return outputs.write(out)
    from warpmask.records.plots import write_plots

    return outputs.write(out, plots=lambda folder: write_plots(result, folder))


def design_outputs(result: DesignResult, *, formats=("stl",), records: dict | None = None) -> "DesignOutputs":
    """What :func:`write_design` writes but the plots, read from the device (the exported shell
    sampled and checked); :meth:`DesignOutputs.write` writes it."""
    began = time.perf_counter()
    setup = result.setup
    model = setup.model
    weights = list(np.asarray(setup.expression_weights, dtype=float) / np.sum(setup.expression_weights))
    initial, final = result.initial, result.final
    grid = EXPORT_RESOLUTION
    table = {
        "face_triangles": int(setup.face.triangles.shape[0]),
        "cushion_triangles": int(2 * (grid.n_u - 1) * grid.n_t),
        "tets": int(model.tet_count),
        "initial_E_leak": _weighted(initial, "E_leak", weights),
        "initial_E_comf": _weighted(initial, "E_comf", weights),
        "optimised_E_leak": _weighted(final, "E_leak", weights),
        "optimised_E_comf": _weighted(final, "E_comf", weights),
        "initial_total_force_N": _weighted(initial, "total_force_N", weights),
        "optimised_total_force_N": _weighted(final, "total_force_N", weights),
        "time_s": result.seconds,
    }
    s = result.settings
    summary = {
        "scene": setup.scene.name,
        "device": str(model.device),
        "units": {"length": "mm", "force": "N", "pressure": "MPa", "E_comf": "MPa^2", "E_leak": "lambda N^4 + mm^4"},
        "faces": [f.name for f in setup.faces],
        "face_scale_to_mm": setup.face.scale,  # found from the scan's size unless the scene gave it
        "face_unit_note": setup.face.unit_note,
        "face_rotation": None if setup.face.rotation is None else setup.face.rotation.tolist(),
        "face_orientation_note": setup.face.orientation_note,
        "face_landmark_note": setup.face.landmark_note,
        "face_surface_note": setup.face.surface_note,
        "expression_weights": weights,
        "table1": table,
        "settings": {
            "gradient": s.gradient.value,
            "weights": {
                "leak": s.weights.leak,
                "comfort": s.weights.comfort,
                "regularisation": s.weights.regularisation,
                "normalise": s.weights.normalise,
                "strap": s.weights.strap,
                "seal": s.weights.seal,
                "hold_force": s.weights.hold_force,
            },
            "regularisation_parts": vars(s.weights.regularisation_parts),
            "constraints": vars(s.constraints),
            "optimiser": vars(s.optimiser),
            "free_trajectory": s.free_trajectory,
            "from_rest": s.from_rest,
            "solver": {
                "mode": result.solver_settings.mode.value,
                "tolerance": result.solver_settings.tolerance,
                "newton_iterations": result.solver_settings.newton_iterations,
                "cg_iterations": result.solver_settings.cg_iterations,
                "contact_weight_N_per_mm": result.solver_settings.contact_weight,
            },
        },
        "stop": result.optimiser.stop.value,
        "steps": len(result.optimiser.history) - 1,
        "evaluations": result.optimiser.evaluations,
        "setup_time_s": result.setup_seconds,
        "optimisation_time_s": result.optimiser.seconds,
        "device_work": result.device_work,
        "profile_s": result.profile,
        "from_rest": result.from_rest,
        "valid": not result.violations,
        "violations": result.violations,
        "initial": initial.summary(),
        "optimised": final.summary(),
        "history": [_step_row(r) for r in result.optimiser.history],
        "variables": result.optimiser.z.tolist(),
        "initial_design": setup.design.to_mapping(),
        "design": result.design.to_mapping(),
        "files": dict(records or {}),
    }
    if result.placement is not None:
        summary["placement"] = result.placement.to_mapping()
    if result.therapy is not None:
        summary["therapy"] = result.therapy
    if setup.scene.tissue is not None:
        summary["tissue"] = setup.scene.tissue.to_mapping()

    shell, failed = None, None
    try:  # checked with no mesh format too
        shell = shell_nodes(result.design, EXPORT_RESOLUTION, model.device)
    except ShellGeometryError as exc:
        result.violations.append(
            f"the exported shell ({EXPORT_RESOLUTION.n_u} x {EXPORT_RESOLUTION.n_t}) is invalid: {exc}"
        )
        summary["valid"], summary["violations"] = False, result.violations
    except Exception as exc:  # noqa: BLE001 - raised after design.json is written: the run is never lost
        failed = exc
    return DesignOutputs(
        summary=summary,
        deformed=result.final.positions.numpy()[0],
        boundary_faces=model.topology.boundary_faces,
        pressure=np.asarray(result.final.measures[0].pressure),
        shell=shell,
        formats=tuple(formats),
        began=began,
        failed=failed,
    )


@dataclass(kw_only=True)
class DesignOutputs:
    """What :func:`write_design` writes, read from the device: ``design.json``'s summary, the
    equilibrium (N, 3) [mm] with its boundary triangles and nodal pressure [MPa], and the
    exported shell (:func:`~warpmask.io.export.shell_nodes`, sampled and checked whatever the
    mesh formats; None: invalid, its violation in the summary, or ``failed``).
    :meth:`write` is host work only, so a batch's writer thread can run it beside the next
    design step (Warp's tape and graph capture are process-wide: a thread must not launch)."""

    summary: dict
    deformed: np.ndarray
    boundary_faces: np.ndarray
    pressure: np.ndarray
    shell: tuple | None
    formats: tuple
    began: float  # when the writing began (perf_counter) [s]
    failed: BaseException | None = None  # sampling the exported shell failed so: raised once design.json is written

    def write(self, out: Path, *, plots=None) -> dict:
        """Write ``design.json`` first (the run is never lost to a failing export), the meshes,
        the plots (``plots(out)``: their files) and ``report.md``, then ``design.json`` again with
        the files and the writing time."""
        out, summary = Path(out), self.summary

        def write_summary():
            atomic_write(out / "design.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))

        write_summary()
        if self.failed is not None:
            raise self.failed
        summary["files"]["deformed"] = str(
            write_deformed(out / "deformed.ply", self.deformed, self.boundary_faces, self.pressure)
        )
        if self.shell is not None:
            nodes, _, topology = self.shell
            summary["files"].update(
                {k: str(v) for k, v in write_shell_meshes(nodes, topology, out, formats=self.formats).items()}
            )
        if plots is not None:
            summary["files"].update(plots(out))
        summary["files"]["report"] = str(out / "report.md")
        write_report(summary, out)
        summary["writing_time_s"] = time.perf_counter() - self.began  # the exports, plots and report (before this file)
        write_summary()
        return summary
