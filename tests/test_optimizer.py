"""BFGS-preconditioned gradient descent with backtracking (warpmask.design.optimizer)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from warpmask.design.optimizer import OptimiserSettings, StopReason, minimise


@dataclass
class _Eval:
    objective: float
    valid: bool
    gradient: np.ndarray | None
    reason: str = ""


def _quadratic(condition: float, n: int = 6, feasible=None):
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    a = q @ np.diag(np.geomspace(1.0, condition, n)) @ q.T
    target = np.abs(rng.normal(size=n)) + 0.5
    calls = []

    def evaluate(z, gradient):
        calls.append(z.copy())
        if feasible is not None and not feasible(z):
            return _Eval(np.inf, False, None, "infeasible")
        d = z - target
        return _Eval(0.5 * d @ a @ d, True, a @ d if gradient else None)

    return evaluate, target, calls


def test_bfgs_solves_an_ill_conditioned_quadratic_in_few_steps():
    evaluate, target, _ = _quadratic(condition=1e3)
    settings = OptimiserSettings(
        max_steps=60, relative_decrease=0.0, gradient_tolerance=1e-9, initial_step=0.5, max_step=10.0
    )
    result = minimise(evaluate, np.zeros(6), settings)
    assert result.stop is StopReason.GRADIENT
    assert np.allclose(result.z, target, atol=1e-6)
    # Plain gradient descent needs ~condition x ln(1e12) = 3e4 steps here; BFGS's curvature
    # model takes a few dozen.
    assert len(result.history) - 1 <= 45
    objectives = [r.objective for r in result.history]
    assert all(b <= a for a, b in zip(objectives, objectives[1:]))  # monotone (Armijo)


def test_infeasible_trials_are_backtracked_and_never_accepted():
    evaluate, _, calls = _quadratic(condition=10.0, feasible=lambda z: z[0] <= 0.2)
    result = minimise(evaluate, np.zeros(6), OptimiserSettings(max_steps=20, initial_step=1.0, max_step=1.0))
    assert 0.0 < result.z[0] <= 0.2
    assert any(c[0] > 0.2 for c in calls)  # it did try beyond the barrier
    assert all(r.evaluation.valid for r in result.history)


def test_step_cap_and_stop_reasons():
    evaluate, _, _ = _quadratic(condition=5.0)
    result = minimise(evaluate, np.zeros(6), OptimiserSettings(max_steps=2, initial_step=0.1, max_step=0.1))
    assert result.stop is StopReason.STEPS and len(result.history) == 3
    assert np.abs(result.z).max() <= 0.2 + 1e-12  # two steps of at most 0.1 per variable

    def offset(z, gradient):  # a minimum of 100: the relative decrease vanishes near it
        e = evaluate(z, gradient)
        return _Eval(e.objective + 100.0, e.valid, e.gradient)

    result = minimise(offset, np.zeros(6), OptimiserSettings(max_steps=50, relative_decrease=1e-3))
    assert result.stop is StopReason.RELATIVE_DECREASE
    assert result.history[-2].objective - result.history[-1].objective < 1e-3 * result.history[-2].objective


def test_an_infeasible_start_is_refused():
    evaluate, _, _ = _quadratic(condition=5.0, feasible=lambda z: z[0] > 1.0)
    with pytest.raises(ValueError, match="start point"):
        minimise(evaluate, np.zeros(6))


def test_a_step_whose_verified_value_fails_the_line_search_is_refused():
    """``verify`` stands in for a trial that passed the line search (the design map's from-rest
    equilibrium): where its value is worse, the step is not taken on the trial's value; the search
    backtracks, and every accepted step carries a verified value."""
    evaluate, target, _ = _quadratic(condition=10.0)
    checked = []

    def verify(trial):
        checked.append(trial.objective)
        # The first trial "lands elsewhere": its verified value is above the start's.
        if len(checked) == 1:
            return _Eval(trial.objective + 1e3, True, trial.gradient), np.ones(1, dtype=bool)
        return trial, np.zeros(1, dtype=bool)

    start = evaluate(np.zeros(6), False).objective
    result = minimise(evaluate, np.zeros(6), OptimiserSettings(max_steps=5), verify=verify)
    assert len(checked) >= 2
    assert result.history[1].step_size == pytest.approx(0.5)  # the first trial refused, its half taken
    assert all(r.objective < start for r in result.history[1:])
    assert len(checked) == len(result.history) - 1 + 1  # every accepted step verified, plus the refused one
    assert np.linalg.norm(result.z - target) < np.linalg.norm(target)
