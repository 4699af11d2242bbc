"""BFGS-preconditioned gradient descent with backtracking (warpmask.design.optimizer)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from warpmask.design.optimizer import (
    BatchProblem,
    OptimiserSettings,
    StopReason,
    iterate_batch,
    minimise,
    minimise_batch,
)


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


@dataclass
class _BatchEval:
    """A batch evaluation of independent quadratics, shaped as the design map's."""

    per_design: np.ndarray
    design_valid: np.ndarray
    design_gradient: np.ndarray
    design_reason: list

    def select(self, b, arrays=True):
        return _Eval(float(self.per_design[b]), bool(self.design_valid[b]), self.design_gradient[b])


def _problems(conditions):
    """One quadratic per condition number: their own evaluators and a batch evaluator of a list of them."""
    singles = [_quadratic(c)[0] for c in conditions]

    def batch_of(indices):
        def evaluate(z, gradient):
            rows = [singles[i](z[k], True) for k, i in enumerate(indices)]
            return _BatchEval(
                np.array([r.objective for r in rows]),
                np.array([r.valid for r in rows]),
                np.stack([r.gradient for r in rows]),
                ["" for _ in rows],
            )

        return evaluate

    return singles, batch_of


def test_a_batch_takes_each_problem_s_steps_exactly_as_alone():
    settings = OptimiserSettings(max_steps=40, relative_decrease=1e-10)
    conditions = (3.0, 1e2, 1e4)
    singles, batch_of = _problems(conditions)
    together = minimise_batch(batch_of([0, 1, 2]), np.zeros((3, 6)), settings)
    for single, result in zip(singles, together):
        alone = minimise(single, np.zeros(6), settings)
        # The same steps; the last bits differ where the batch forms a step as trial - z.
        assert len(result.history) == len(alone.history) and result.stop is alone.stop
        assert [r.step_size for r in result.history] == [r.step_size for r in alone.history]
        np.testing.assert_allclose(
            [r.objective for r in result.history], [r.objective for r in alone.history], rtol=1e-9, atol=1e-12
        )


def test_a_problem_that_joins_a_batch_late_and_one_that_goes_on_both_take_their_own_steps():
    """The slots' pattern: iterate until one problem stops, let it leave, let a new one join
    the one still going; each takes exactly the steps it takes alone (the BFGS state, line
    search and history travel with the problem, not the batch)."""
    settings = OptimiserSettings(max_steps=40, relative_decrease=1e-10)
    singles, batch_of = _problems((3.0, 1e4, 1e2))
    first = [BatchProblem(z=np.zeros(6)), BatchProblem(z=np.zeros(6))]
    iterate_batch(first, batch_of([0, 1]), settings, until=lambda ps: any(not p.active for p in ps))
    assert [p.active for p in first] == [False, True]  # the easy one stops first; the hard one goes on
    going, late = first[1], BatchProblem(z=np.zeros(6))
    iterate_batch([going, late], batch_of([1, 2]), settings)
    for k, problem in zip((0, 1, 2), (first[0], going, late)):
        alone = minimise_batch(batch_of([k]), np.zeros((1, 6)), settings)[0]
        result = problem.result()
        assert [r.objective for r in result.history] == [r.objective for r in alone.history]
        assert np.array_equal(result.z, alone.z) and result.stop is alone.stop
