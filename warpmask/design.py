"""Design a scene's cushion (``warpmask design``): optimise it and write the results.

``design.json`` (units: mm, N, MPa) holds the paper's Table 1 columns (face #tri, cushion #tri,
#tet, initial and optimised E_leak and E_comf, time), the initial and optimised evaluations
(every objective term, every constraint margin, the solve's residual and penetration), the
per-step history, the stop reason, the hard-constraint violations (none for a valid design) and
the optimised design's parameters (``CushionDesign.to_mapping``: reload with
:func:`load_design` to re-evaluate it with ``warpmask fit --design`` or to go on optimising it
with ``warpmask design --start``).  Beside it: the optimised cushion's surface and watertight
shell (STL by default), ``deformed.ply``, the optimised cushion at equilibrium with a
per-vertex ``pressure`` [MPa], and ``report.md`` (:mod:`warpmask.report`); on request the PNG
plots of :mod:`warpmask.plots`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import trimesh

from .cushion import CushionDesign
from .design_map import Coupling, DesignError, DesignMap, Evaluation, GradientMethod
from .export import EXPORT_RESOLUTION, atomic_write, export_cushion
from .objective import ConstraintSettings, ObjectiveWeights, hard_violations
from .optimizer import OptimiserResult, OptimiserSettings, StepRecord, minimise, minimise_batch
from .pipeline import SceneSetup
from .report import write_report
from .solver import SolveMode, SolverSettings
from .tetmesh import ShellGeometryError


@dataclass(kw_only=True, frozen=True)
class DesignSettings:
    """Settings of a design run.

    ``tolerance``: the relative residual of every equilibrium on the adjoint path (tighter than a
    fit's: the adjoint assumes equilibrium).  ``tape_newton_iterations`` x ``tape_cg_iterations``:
    the fixed-iteration solve the tape path records, warm-started from the last accepted design.
    """

    gradient: GradientMethod = GradientMethod.ADJOINT
    weights: ObjectiveWeights = ObjectiveWeights()
    constraints: ConstraintSettings = ConstraintSettings()
    optimiser: OptimiserSettings = OptimiserSettings()
    free_trajectory: bool = False
    tolerance: float = 1e-8
    tape_newton_iterations: int = 10
    tape_cg_iterations: int = 100


def design_settings(scene_design: dict, *, steps: int | None = None, gradient: str | None = None) -> DesignSettings:
    """Design settings from a scene's [design] table and command-line overrides."""
    values = dict(scene_design)
    if steps is not None:
        values["steps"] = steps
    if gradient is not None:
        values["gradient"] = gradient
    weights = ObjectiveWeights(
        leak=values.get("leak_weight", 1.0),
        comfort=values.get("comfort_weight", 1.0),
        regularisation=values.get("regularisation_weight", 1.0),
        normalise=values.get("normalise", True),
    )
    base = DesignSettings()
    return replace(
        base,
        gradient=GradientMethod(values.get("gradient", base.gradient.value)),
        weights=weights,
        optimiser=replace(base.optimiser, max_steps=values.get("steps", base.optimiser.max_steps)),
        free_trajectory=values.get("free_trajectory", False),
        tolerance=values.get("tolerance", base.tolerance),
        tape_newton_iterations=values.get("tape_newton_iterations", base.tape_newton_iterations),
        tape_cg_iterations=values.get("tape_cg_iterations", base.tape_cg_iterations),
    )


def design_solver_settings(base: SolverSettings, settings: DesignSettings) -> SolverSettings:
    """The solver settings a gradient path needs, from a scene's solver settings."""
    if settings.gradient is GradientMethod.ADJOINT:
        return replace(base, mode=SolveMode.TOLERANCE, tolerance=min(base.tolerance, settings.tolerance), newton_iterations=max(base.newton_iterations, 200))
    return replace(base, mode=SolveMode.FIXED, newton_iterations=settings.tape_newton_iterations, cg_iterations=settings.tape_cg_iterations)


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


def _design_map(model, settings: DesignSettings, solver_settings: SolverSettings, **kw) -> DesignMap:
    return DesignMap(
        model,
        solver_settings=design_solver_settings(solver_settings, settings),
        weights=settings.weights,
        constraints=settings.constraints,
        method=settings.gradient,
        free_trajectory=settings.free_trajectory,
        **kw,
    )


def _violations(evaluation: Evaluation, settings: DesignSettings) -> list:
    return sorted({v for margins in evaluation.margins for v in hard_violations(margins, settings.constraints)})


def run_design(setup: SceneSetup, settings: DesignSettings, solver_settings: SolverSettings, *, on_step=None) -> DesignResult:
    """Optimise the scene's cushion; ``on_step(StepRecord)`` reports progress."""
    start = time.perf_counter()
    design_map = _design_map(setup.model, settings, solver_settings, expression_weights=setup.expression_weights)
    setup_seconds = time.perf_counter() - start
    result = minimise(design_map.evaluate, design_map.z0, settings.optimiser, on_step=on_step, on_accept=design_map.accept)
    final = result.best
    violations = _violations(final, settings)
    design = design_map.design_at(result.z)
    design.name = f"{setup.design.name} (optimised)"
    return DesignResult(
        setup=setup,
        settings=settings,
        solver_settings=design_map.solver.settings,
        initial=result.history[0].evaluation,
        final=final,
        optimiser=result,
        design=design,
        violations=violations,
        setup_seconds=setup_seconds,
        seconds=time.perf_counter() - start,
    )


def run_design_batch(model, setups: list, settings: DesignSettings, solver_settings: SolverSettings, *, on_step=None) -> list:
    """Optimise one cushion per face of a batch ``model`` (design k on ``setups[k]``'s face, one
    template topology) together: the solves, gradients and line searches of all the faces run
    as one batch (:class:`Coupling.INDEPENDENT`, :func:`minimise_batch`).  ``on_step(k,
    StepRecord)`` reports face k's steps.  Returns one :class:`DesignResult` per face; its
    times are the batch's divided by the batch size (amortised).

    Raises :class:`DesignError` whose ``invalid`` names the faces that cannot start."""
    start = time.perf_counter()
    design_map = _design_map(model, settings, solver_settings, coupling=Coupling.INDEPENDENT)
    setup_seconds = time.perf_counter() - start
    results = minimise_batch(design_map.evaluate, design_map.z0, settings.optimiser, on_step=on_step, on_accept=design_map.accept)
    designs = design_map.designs_at(np.stack([r.z for r in results]))
    share = 1.0 / len(setups)
    seconds = time.perf_counter() - start
    out = []
    for setup, result, design in zip(setups, results, designs):
        design.name = f"{setup.design.name} (optimised)"
        out.append(
            DesignResult(
                setup=setup,
                settings=settings,
                solver_settings=design_map.solver.settings,
                initial=result.history[0].evaluation,
                final=result.best,
                optimiser=result,
                design=design,
                violations=_violations(result.best, settings),
                setup_seconds=setup_seconds * share,
                seconds=seconds * share,
            )
        )
    return out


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
    }


def _weighted(evaluation: Evaluation, key: str, weights) -> float:
    return float(sum(w * t[key] for w, t in zip(weights, evaluation.terms)))


def write_design(result: DesignResult, out: Path, *, formats=("stl",), plots: bool = False, records: dict | None = None) -> dict:
    """Write ``design.json``, the optimised cushion's meshes, ``deformed.ply`` and ``report.md``
    into ``out``; with ``plots`` also the PNGs of :mod:`warpmask.plots` (needs matplotlib).
    ``records``: {kind: path} of the Rerun and USD records written during the run."""
    out = Path(out)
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
        "time_s": result.seconds,
    }
    s = result.settings
    summary = {
        "scene": setup.scene.name,
        "device": str(model.device),
        "units": {"length": "mm", "force": "N", "pressure": "MPa", "E_comf": "MPa^2", "E_leak": "lambda N^4 + mm^4"},
        "faces": [f.name for f in setup.faces],
        "expression_weights": weights,
        "table1": table,
        "settings": {
            "gradient": s.gradient.value,
            "weights": {"leak": s.weights.leak, "comfort": s.weights.comfort, "regularisation": s.weights.regularisation, "normalise": s.weights.normalise},
            "regularisation_parts": vars(s.weights.regularisation_parts),
            "constraints": vars(s.constraints),
            "optimiser": vars(s.optimiser),
            "free_trajectory": s.free_trajectory,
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

    def write_summary():
        atomic_write(out / "design.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))

    write_summary()  # first: the run is never lost to a failing export
    deformed = result.final.positions.numpy()[0]
    shell = trimesh.Trimesh(deformed, model.topology.boundary_faces, process=False)
    shell.vertex_attributes["pressure"] = result.final.measures[0].pressure
    summary["files"]["deformed"] = str(atomic_write(out / "deformed.ply", lambda tmp: shell.export(tmp, file_type="ply", include_attributes=True)))
    try:
        summary["files"].update({k: str(v) for k, v in export_cushion(result.design, out, formats=formats, device=model.device).items()})
    except ShellGeometryError as exc:
        result.violations.append(f"the exported shell ({EXPORT_RESOLUTION.n_u} x {EXPORT_RESOLUTION.n_t}) is invalid: {exc}")
        summary["valid"], summary["violations"] = False, result.violations
    if plots:
        from .plots import write_plots

        summary["files"].update(write_plots(result, out))
    summary["files"]["report"] = str(out / "report.md")
    write_report(summary, out)
    write_summary()
    return summary


def load_design(path: Path) -> CushionDesign:
    """The optimised design of a ``design.json`` (or a bare ``CushionDesign.to_mapping`` JSON)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DesignError(f"{path}: cannot read a design ({exc})") from None
    try:
        return CushionDesign.from_mapping(data.get("design", data))
    except (KeyError, ValueError, TypeError) as exc:
        raise DesignError(f"{path}: not a warpmask design ({exc}); give a design.json written by `warpmask design`") from None
