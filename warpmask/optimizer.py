"""Gradient descent with backtracking, preconditioned by a BFGS inverse Hessian (paper Sec. 5.2).

Generic over the function: ``evaluate(z, gradient)`` returns an object with ``objective`` (inf
where z is infeasible), ``valid`` and, with ``gradient``, ``gradient``.  Each step takes the
direction -H g with H the BFGS approximation of the inverse Hessian (reset to the identity where
that is not a descent direction), caps its largest entry at ``max_step``, backtracks by halves
until Armijo's condition holds (an infeasible trial counts as a failure), and updates H from the
step and the change of gradient where the curvature s.y is positive.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class StopReason(Enum):
    STEPS = "step count reached"
    RELATIVE_DECREASE = "relative decrease below tolerance"
    GRADIENT = "gradient norm below tolerance"
    LINE_SEARCH = "no step along the search direction lowers the objective"


@dataclass(kw_only=True, frozen=True)
class OptimiserSettings:
    """``max_steps`` accepted steps at most; stop when a step lowers the objective by less than
    ``relative_decrease`` of its value, or when ||g||_inf < ``gradient_tolerance``.  The first
    direction is scaled so that its largest entry is ``initial_step``; no step moves a variable
    by more than ``max_step`` (variables are scaled to about a millimetre each)."""

    max_steps: int = 30
    relative_decrease: float = 1e-4
    gradient_tolerance: float = 1e-6
    initial_step: float = 0.25
    max_step: float = 1.0
    backtracking_steps: int = 8
    armijo: float = 1e-4


@dataclass(kw_only=True)
class StepRecord:
    """One accepted step (step 0 is the start)."""

    step: int
    objective: float
    step_size: float
    gradient_norm: float
    evaluations: int
    seconds: float  # since the start of the optimisation
    evaluation: object = None  # the accepted evaluation


@dataclass(kw_only=True)
class OptimiserResult:
    z: np.ndarray
    best: object  # the last accepted evaluation
    history: list = field(default_factory=list)
    stop: StopReason = StopReason.STEPS
    evaluations: int = 0
    seconds: float = 0.0


def minimise(evaluate, z0: np.ndarray, settings: OptimiserSettings = OptimiserSettings(), *, on_step=None, on_accept=None) -> OptimiserResult:
    """Minimise from z0.  ``on_step(record)`` is called after every accepted step (progress);
    ``on_accept(evaluation)`` when an evaluation is accepted (e.g. to warm-start the next)."""
    start = time.perf_counter()
    z = np.asarray(z0, dtype=np.float64).copy()
    current = evaluate(z, True)
    if not current.valid:
        raise ValueError(f"the start point cannot be evaluated: {current.reason}")
    count = 1
    n = z.size
    h_inv = np.eye(n)
    scaled = False
    history = [StepRecord(step=0, objective=current.objective, step_size=0.0, gradient_norm=float(np.abs(current.gradient).max()), evaluations=count, seconds=time.perf_counter() - start, evaluation=current)]
    if on_step:
        on_step(history[-1])
    stop = StopReason.STEPS
    for k in range(1, settings.max_steps + 1):
        g = current.gradient
        if np.abs(g).max() < settings.gradient_tolerance:
            stop = StopReason.GRADIENT
            break
        p = -h_inv @ g
        if g @ p >= 0.0:
            h_inv, p = np.eye(n), -g
        if not scaled:
            p *= settings.initial_step / np.abs(p).max()
        p *= min(1.0, settings.max_step / np.abs(p).max())
        slope = float(g @ p)
        alpha, trial = 1.0, None
        for _ in range(settings.backtracking_steps + 1):
            candidate = evaluate(z + alpha * p, True)
            count += 1
            if candidate.valid and candidate.objective <= current.objective + settings.armijo * alpha * slope:
                trial = candidate
                break
            alpha *= 0.5
        if trial is None:
            stop = StopReason.LINE_SEARCH
            break
        s = alpha * p
        y = trial.gradient - g
        sy = float(s @ y)
        if sy > 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
            if not scaled:
                h_inv = np.eye(n) * (sy / float(y @ y))
                scaled = True
            rho = 1.0 / sy
            v = np.eye(n) - rho * np.outer(s, y)
            h_inv = v @ h_inv @ v.T + rho * np.outer(s, s)
        decrease = (current.objective - trial.objective) / max(abs(current.objective), 1e-300)
        z, current = z + s, trial
        if on_accept:
            on_accept(trial)
        history.append(StepRecord(step=k, objective=trial.objective, step_size=alpha, gradient_norm=float(np.abs(trial.gradient).max()), evaluations=count, seconds=time.perf_counter() - start, evaluation=trial))
        if on_step:
            on_step(history[-1])
        if decrease < settings.relative_decrease:
            stop = StopReason.RELATIVE_DECREASE
            break
    return OptimiserResult(z=z, best=current, history=history, stop=stop, evaluations=count, seconds=time.perf_counter() - start)
