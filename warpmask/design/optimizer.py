"""Gradient descent with backtracking, preconditioned by a BFGS inverse Hessian (paper Sec. 5.2).

Generic over the function: ``evaluate(z, gradient)`` returns an object with ``objective`` (inf
where z is infeasible), ``valid`` and, with ``gradient``, ``gradient``.  Each step takes the
direction -H g with H the BFGS approximation of the inverse Hessian (reset to the identity where
that is not a descent direction), caps its largest entry at ``max_step``, backtracks by halves
until Armijo's condition holds (an infeasible trial counts as a failure), and updates H from the
step and the change of gradient where the curvature s.y is positive.

:func:`minimise_batch` runs independent problems side by side on a leading axis (a batch of
faces, one cushion each): one call of ``evaluate`` per round serves every problem's trial, each
with its own direction, step, BFGS matrix and stop, exactly as :func:`minimise` would take them.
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
    INTERRUPTED = "interrupted (Ctrl-C): the last accepted step is the result"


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


def _direction(
    h_inv: np.ndarray, g: np.ndarray, scaled: bool, settings: OptimiserSettings
) -> tuple[np.ndarray, np.ndarray]:
    """The search direction -H g (H reset where it is not a descent direction), scaled and capped."""
    p = -h_inv @ g
    if g @ p >= 0.0:
        h_inv, p = np.eye(g.size), -g
    if not scaled:
        p *= settings.initial_step / np.abs(p).max()
    p *= min(1.0, settings.max_step / np.abs(p).max())
    return p, h_inv


def _bfgs_update(h_inv: np.ndarray, s: np.ndarray, y: np.ndarray, scaled: bool) -> tuple[np.ndarray, bool]:
    """H from the step s and the change of gradient y where the curvature s.y is positive."""
    sy = float(s @ y)
    if sy > 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
        if not scaled:
            h_inv = np.eye(s.size) * (sy / float(y @ y))
            scaled = True
        rho = 1.0 / sy
        v = np.eye(s.size) - rho * np.outer(s, y)
        h_inv = v @ h_inv @ v.T + rho * np.outer(s, s)
    return h_inv, scaled


def minimise(
    evaluate,
    z0: np.ndarray,
    settings: OptimiserSettings = OptimiserSettings(),
    *,
    on_step=None,
    on_accept=None,
    verify=None,
) -> OptimiserResult:
    """Minimise from z0.  ``on_step(record)`` is called after every accepted step (progress);
    ``on_accept(evaluation)`` when an evaluation is accepted (e.g. to warm-start the next).
    ``verify(evaluation)`` checks a trial that passed the line search and returns the evaluation
    that stands for it (itself, or e.g. the design map's equilibrium from rest) and a mask of
    what it changed: the step is accepted only if that one passes too, so no step is taken on a
    value that does not hold."""
    start = time.perf_counter()
    z = np.asarray(z0, dtype=np.float64).copy()
    current = evaluate(z, True)
    if not current.valid:
        raise ValueError(f"the start point cannot be evaluated: {current.reason}")
    count = 1
    h_inv = np.eye(z.size)
    scaled = False
    history = [
        StepRecord(
            step=0,
            objective=current.objective,
            step_size=0.0,
            gradient_norm=float(np.abs(current.gradient).max()),
            evaluations=count,
            seconds=time.perf_counter() - start,
            evaluation=current,
        )
    ]
    if on_step:
        on_step(history[-1])
    stop = StopReason.STEPS
    try:
        for k in range(1, settings.max_steps + 1):
            g = current.gradient
            if np.abs(g).max() < settings.gradient_tolerance:
                stop = StopReason.GRADIENT
                break
            p, h_inv = _direction(h_inv, g, scaled, settings)
            slope = float(g @ p)
            alpha, trial = 1.0, None
            for _ in range(settings.backtracking_steps + 1):
                candidate = evaluate(z + alpha * p, True)
                count += 1
                bound = current.objective + settings.armijo * alpha * slope
                if candidate.valid and candidate.objective <= bound and verify is not None:
                    candidate, _ = verify(candidate)
                if candidate.valid and candidate.objective <= bound:
                    trial = candidate
                    break
                alpha *= 0.5
            if trial is None:
                stop = StopReason.LINE_SEARCH
                break
            s = alpha * p
            h_inv, scaled = _bfgs_update(h_inv, s, trial.gradient - g, scaled)
            decrease = (current.objective - trial.objective) / max(abs(current.objective), 1e-300)
            z, current = z + s, trial
            if on_accept:
                on_accept(trial)
            history.append(
                StepRecord(
                    step=k,
                    objective=trial.objective,
                    step_size=alpha,
                    gradient_norm=float(np.abs(trial.gradient).max()),
                    evaluations=count,
                    seconds=time.perf_counter() - start,
                    evaluation=trial,
                )
            )
            if on_step:
                on_step(history[-1])
            if decrease < settings.relative_decrease:
                stop = StopReason.RELATIVE_DECREASE
                break
    except KeyboardInterrupt:
        # Ctrl-C ends the run on the last accepted step, a valid design (reported as interrupted).
        stop = StopReason.INTERRUPTED
    return OptimiserResult(
        z=z, best=current, history=history, stop=stop, evaluations=count, seconds=time.perf_counter() - start
    )


def minimise_batch(
    evaluate,
    z0: np.ndarray,
    settings: OptimiserSettings = OptimiserSettings(),
    *,
    on_step=None,
    on_accept=None,
    select=None,
    verify=None,
) -> list:
    """Minimise B independent problems from z0 (B, n) together.

    ``evaluate(z, gradient)`` takes all B points and returns an object with ``per_design`` (B,),
    ``design_valid`` (B,) and ``design_gradient`` (B, n); ``select(evaluation, b)`` gives the
    record of problem b (default: ``evaluation.select(b)``; the steps between the first and the
    last keep no device arrays, ``select(evaluation, b, arrays=False)``).  A problem that has stopped is
    evaluated at its accepted point (which costs no more in a batch) and left there.
    ``on_step(b, record)`` reports problem b's accepted steps; ``on_accept(evaluation, mask)``
    the problems (B,) bool whose trial was accepted.  ``verify(evaluation, mask)`` checks the
    problems (B,) bool whose trial passed the line search and returns an evaluation and the mask
    of the problems for which that one stands (as :func:`minimise`'s): those are accepted only if
    it passes too.  Returns one :class:`OptimiserResult` per problem; each counts the batch
    evaluations up to its stop.
    """
    start = time.perf_counter()
    select = select or (lambda e, b, arrays=True: e.select(b, arrays=arrays))
    z = np.array(z0, dtype=np.float64)
    batch, n = z.shape
    current = evaluate(z, True)
    if not np.all(current.design_valid):
        bad = np.flatnonzero(~np.asarray(current.design_valid))
        raise ValueError(
            f"start points {bad.tolist()} cannot be evaluated: " + "; ".join(current.design_reason[b] for b in bad)
        )
    count = 1
    f, g = np.array(current.per_design, dtype=np.float64), np.array(current.design_gradient, dtype=np.float64)
    h_inv, scaled = np.repeat(np.eye(n)[None], batch, axis=0), np.zeros(batch, dtype=bool)
    best = [select(current, b) for b in range(batch)]
    candidate_of = [current] * batch  # the batch evaluation each problem's best came from
    histories = [
        [
            StepRecord(
                step=0,
                objective=f[b],
                step_size=0.0,
                gradient_norm=float(np.abs(g[b]).max()),
                evaluations=count,
                seconds=time.perf_counter() - start,
                evaluation=best[b],
            )
        ]
        for b in range(batch)
    ]
    stops, ended = [StopReason.STEPS] * batch, [0] * batch
    active = np.ones(batch, dtype=bool)
    p, slope, alpha, tries = np.zeros((batch, n)), np.zeros(batch), np.ones(batch), np.zeros(batch, dtype=int)

    def stop(b, reason):
        active[b], stops[b], ended[b] = False, reason, count

    def next_direction(b):
        if len(histories[b]) > settings.max_steps:
            stop(b, StopReason.STEPS)
        elif np.abs(g[b]).max() < settings.gradient_tolerance:
            stop(b, StopReason.GRADIENT)
        else:
            p[b], h_inv[b] = _direction(h_inv[b], g[b], bool(scaled[b]), settings)
            slope[b], alpha[b], tries[b] = g[b] @ p[b], 1.0, 0

    for b in range(batch):
        if on_step:
            on_step(b, histories[b][0])
        next_direction(b)
    while active.any():
        trial = z + np.where(active[:, None], alpha[:, None] * p, 0.0)
        candidate = evaluate(trial, True)
        count += 1
        valid = np.asarray(candidate.design_valid)
        value = np.asarray(candidate.per_design, dtype=np.float64)
        bound = f + settings.armijo * alpha * slope
        accepted = active & valid & (value <= bound)
        other, moved = candidate, np.zeros(batch, dtype=bool)
        if verify is not None and accepted.any():
            other, moved = verify(candidate, accepted)
            moved = moved & accepted
            verified = np.asarray(other.design_valid) & (np.asarray(other.per_design, dtype=np.float64) <= bound)
            accepted &= ~moved | verified
        if on_accept and (accepted & ~moved).any():
            on_accept(candidate, accepted & ~moved)
        if on_accept and (accepted & moved).any():
            on_accept(other, accepted & moved)
        for b in np.flatnonzero(active):
            if not accepted[b]:
                alpha[b] *= 0.5
                tries[b] += 1
                if tries[b] > settings.backtracking_steps:
                    stop(b, StopReason.LINE_SEARCH)
                continue
            source = other if moved[b] else candidate
            s = trial[b] - z[b]
            gb = np.asarray(source.design_gradient[b], dtype=np.float64)
            h_inv[b], scaled[b] = _bfgs_update(h_inv[b], s, gb - g[b], bool(scaled[b]))
            fb = float(source.per_design[b])
            decrease = (f[b] - fb) / max(abs(f[b]), 1e-300)
            z[b], f[b], g[b] = trial[b], fb, gb
            if len(histories[b]) > 1:  # the step before is no longer the best: keep its numbers only
                histories[b][-1].evaluation = select(candidate_of[b], b, arrays=False)
            best[b], candidate_of[b] = select(source, b), source
            histories[b].append(
                StepRecord(
                    step=len(histories[b]),
                    objective=f[b],
                    step_size=float(alpha[b]),
                    gradient_norm=float(np.abs(gb).max()),
                    evaluations=count,
                    seconds=time.perf_counter() - start,
                    evaluation=best[b],
                )
            )
            if on_step:
                on_step(b, histories[b][-1])
            if decrease < settings.relative_decrease:
                stop(b, StopReason.RELATIVE_DECREASE)
            else:
                next_direction(b)
    seconds = time.perf_counter() - start
    return [
        OptimiserResult(
            z=z[b].copy(),
            best=best[b],
            history=histories[b],
            stop=stops[b],
            evaluations=ended[b] or count,
            seconds=seconds,
        )
        for b in range(batch)
    ]
