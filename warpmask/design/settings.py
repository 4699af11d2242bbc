"""Settings of a design run: the objective's kind and weights, the constraints, the optimiser and
the gradient path (paper Sec. 5).  Frozen and keyword-only; a scene's [design] table maps onto
them (:func:`design_settings_from_table`), the command line overrides a few
(:func:`design_settings`)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

from warpmask.design.map import GradientMethod
from warpmask.design.optimizer import OptimiserSettings
from warpmask.design.weights import ConstraintSettings, ObjectiveWeights


class DesignObjective(Enum):
    """What the design minimises (the scene's [design] objective)."""

    PAPER = "paper"  # Eq. 14: E_leak, E_comf and the regularisation
    SEAL = "seal"  # the strap force needed and the seal deficit at the seal target (warpmask.design.seal_objective)


SEAL_WEIGHT = 10.0
"""The seal objective's default weight on the deficit (about 1 per leaking profile over n_t),
against 1 on the normalised strap force."""


@dataclass(kw_only=True, frozen=True)
class DesignSettings:
    """Settings of a design run.

    ``tolerance``: the relative residual of every equilibrium on the adjoint path (tighter than a
    fit's: the adjoint assumes equilibrium).  ``from_rest``: every step that passes the line
    search is solved again from its rest shell, and where it lands on another equilibrium than
    the warm-started one, that one stands for the step (:meth:`DesignMap.check_from_rest`; the
    adjoint path only: the tape's fixed-iteration solve does not reach one from rest).
    ``tape_newton_iterations``: the Newton steps of the fixed-iteration solve the tape path
    records, warm-started from the last accepted design (a swept shell: exact band steps, whose
    tape gradient agrees with the adjoint to 6e-7 at 16 on the default scene,
    docs/gradients.md); ``tape_cg_iterations``: the PCG iterations of each step where the band
    does not fit.
    """

    gradient: GradientMethod = GradientMethod.ADJOINT
    weights: ObjectiveWeights = ObjectiveWeights()
    constraints: ConstraintSettings = ConstraintSettings()
    optimiser: OptimiserSettings = OptimiserSettings()
    free_trajectory: bool = False
    tolerance: float = 1e-8
    from_rest: bool = True
    tape_newton_iterations: int = 10
    tape_cg_iterations: int = 100


def design_settings_from_table(values: dict) -> DesignSettings:
    """Design settings from a scene's validated [design] table (keys of
    :data:`warpmask.io.scene.DESIGN_KEYS`); a key left out takes its default, and the seal
    objective changes the weights' defaults (the strap force and the seal deficit instead of the
    paper's measures)."""
    seal = DesignObjective(values.get("objective", DesignObjective.PAPER.value)) is DesignObjective.SEAL
    weights = ObjectiveWeights(
        leak=values.get("leak_weight", 0.0 if seal else 1.0),
        comfort=values.get("comfort_weight", 0.0 if seal else 1.0),
        regularisation=values.get("regularisation_weight", 1.0),
        normalise=values.get("normalise", True),
        strap=values.get("strap_weight", 1.0 if seal else 0.0),
        seal=values.get("seal_weight", SEAL_WEIGHT if seal else 0.0),
        hold_force=values.get("hold_force_weight", 0.0),
    )
    base = DesignSettings()
    return replace(
        base,
        gradient=GradientMethod(values.get("gradient", base.gradient.value)),
        weights=weights,
        optimiser=replace(base.optimiser, max_steps=values.get("steps", base.optimiser.max_steps)),
        free_trajectory=values.get("free_trajectory", False),
        from_rest=values.get("from_rest", base.from_rest),
        tolerance=values.get("tolerance", base.tolerance),
        tape_newton_iterations=values.get("tape_newton_iterations", base.tape_newton_iterations),
        tape_cg_iterations=values.get("tape_cg_iterations", base.tape_cg_iterations),
    )


def design_settings(
    base: DesignSettings, *, steps: int | None = None, gradient: str | None = None, hold_force: float | None = None
) -> DesignSettings:
    """``base`` (a scene's design settings) with the command line's step count, gradient path and
    held-force weight."""
    if hold_force is not None:
        base = replace(base, weights=replace(base.weights, hold_force=hold_force))
    if steps is not None:
        base = replace(base, optimiser=replace(base.optimiser, max_steps=steps))
    if gradient is not None:
        base = replace(base, gradient=GradientMethod(gradient))
    return base
