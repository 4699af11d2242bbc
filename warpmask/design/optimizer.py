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
Each problem's state is a :class:`BatchProblem`, so :func:`iterate_batch` can stop between
rounds, and a driver can let stopped problems leave and new ones join (the batch's slots).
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


@dataclass(kw_only=True)
class BatchProblem:
    """One problem of a batch between two batch evaluations: its point, BFGS matrix, line search,
    history and stop.  Each problem starts (its first evaluation is at ``z``) and stops on its
    own, so a driver may let a stopped problem leave a batch and a new one join it
    (:func:`iterate_batch`; the design batch's slots)."""

    z: np.ndarray  # (n,) its point: the start until its first evaluation, then the last accepted
    f: float = np.inf
    g: np.ndarray | None = None  # (n,) the gradient at z; None: not started
    h_inv: np.ndarray | None = None
    scaled: bool = False
    p: np.ndarray | None = None  # (n,) the search direction
    slope: float = 0.0
    alpha: float = 1.0
    tries: int = 0
    history: list = field(default_factory=list)
    best: object = None  # the last accepted evaluation (its arrays kept)
    source: tuple = ()  # (batch evaluation, row) that ``best`` came from
    stop: StopReason | None = None  # None: still iterating
    evaluations: int = 0  # batch evaluations it took part in, up to its stop
    began: float = field(default_factory=time.perf_counter)
    seconds: float = 0.0  # from its start to its stop

    @property
    def started(self) -> bool:
        return self.g is not None

    @property
    def active(self) -> bool:
        return self.stop is None

    def result(self) -> OptimiserResult:
        return OptimiserResult(
            z=self.z.copy(),
            best=self.best,
            history=self.history,
            stop=self.stop or StopReason.STEPS,
            evaluations=self.evaluations,
            seconds=self.seconds,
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
    """Minimise B independent problems from z0 (B, n) together (:func:`iterate_batch`).
    Returns one :class:`OptimiserResult` per problem; each counts the batch evaluations up to
    its stop."""
    problems = [BatchProblem(z=row) for row in np.array(z0, dtype=np.float64)]
    iterate_batch(problems, evaluate, settings, on_step=on_step, on_accept=on_accept, select=select, verify=verify)
    return [q.result() for q in problems]


def iterate_batch(
    problems: list,
    evaluate,
    settings: OptimiserSettings = OptimiserSettings(),
    *,
    on_step=None,
    on_accept=None,
    select=None,
    verify=None,
    until=None,
) -> None:
    """Iterate the :class:`BatchProblem` s (B of them, a row each) until every one has stopped,
    or until ``until(problems)`` is true after a batch evaluation.

    ``evaluate(z, gradient)`` takes all B points and returns an object with ``per_design`` (B,),
    ``design_valid`` (B,) and ``design_gradient`` (B, n); ``select(evaluation, b)`` gives the
    record of problem b (default: ``evaluation.select(b)``; the steps between the first and the
    last keep no device arrays, ``select(evaluation, b, arrays=False)``).  A problem not started
    is evaluated at its start; a problem that has stopped is evaluated at its accepted point
    (which costs no more in a batch) and left there.  ``on_step(b, record)`` reports problem b's
    accepted steps (step 0: its start); ``on_accept(evaluation, mask)`` the problems (B,) bool
    whose trial was accepted.  ``verify(evaluation, mask)`` checks the problems (B,) bool whose
    trial passed the line search and returns an evaluation and the mask of the problems for
    which that one stands (as :func:`minimise`'s): those are accepted only if it passes too.
    Each problem takes its steps exactly as :func:`minimise` would.  Raises ValueError where a
    start cannot be evaluated."""
    select = select or (lambda e, b, arrays=True: e.select(b, arrays=arrays))
    batch = len(problems)

    def stop(q, reason):
        q.stop, q.seconds = reason, time.perf_counter() - q.began

    def next_direction(q):
        if len(q.history) > settings.max_steps:
            stop(q, StopReason.STEPS)
        elif np.abs(q.g).max() < settings.gradient_tolerance:
            stop(q, StopReason.GRADIENT)
        else:
            q.p, q.h_inv = _direction(q.h_inv, q.g, q.scaled, settings)
            q.slope, q.alpha, q.tries = float(q.g @ q.p), 1.0, 0

    def record(q, evaluation, step_size):
        return StepRecord(
            step=len(q.history),
            objective=q.f,
            step_size=step_size,
            gradient_norm=float(np.abs(q.g).max()),
            evaluations=q.evaluations,
            seconds=time.perf_counter() - q.began,
            evaluation=evaluation,
        )

    while any(q.active for q in problems):
        moving = np.array([q.active and q.started for q in problems])
        trial = np.stack([q.z + q.alpha * q.p if moving[b] else q.z for b, q in enumerate(problems)])
        candidate = evaluate(trial, True)
        for q in problems:
            q.evaluations += q.active
        valid = np.asarray(candidate.design_valid)
        value = np.asarray(candidate.per_design, dtype=np.float64)
        starting = [b for b, q in enumerate(problems) if q.active and not q.started]
        bad = [b for b in starting if not valid[b]]
        if bad:
            raise ValueError(
                f"start points {bad} cannot be evaluated: " + "; ".join(candidate.design_reason[b] for b in bad)
            )
        for b in starting:
            q = problems[b]
            q.f, q.g = float(value[b]), np.array(candidate.design_gradient[b], dtype=np.float64)
            q.h_inv, q.scaled = np.eye(q.z.size), False
            q.best, q.source = select(candidate, b), (candidate, b)
            q.history.append(record(q, q.best, 0.0))
            if on_step:
                on_step(b, q.history[-1])
            next_direction(q)
        f = np.array([q.f for q in problems])
        alpha, slope = np.array([q.alpha for q in problems]), np.array([q.slope for q in problems])
        bound = f + settings.armijo * alpha * slope
        accepted = moving & valid & (value <= bound)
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
        for b in np.flatnonzero(moving):
            q = problems[b]
            if not accepted[b]:
                q.alpha *= 0.5
                q.tries += 1
                if q.tries > settings.backtracking_steps:
                    stop(q, StopReason.LINE_SEARCH)
                continue
            source = other if moved[b] else candidate
            s = trial[b] - q.z
            gb = np.asarray(source.design_gradient[b], dtype=np.float64)
            q.h_inv, q.scaled = _bfgs_update(q.h_inv, s, gb - q.g, q.scaled)
            fb = float(source.per_design[b])
            decrease = (q.f - fb) / max(abs(q.f), 1e-300)
            q.z, q.f, q.g = trial[b], fb, gb
            if len(q.history) > 1:  # the step before is no longer the best: keep its numbers only
                q.history[-1].evaluation = select(*q.source, arrays=False)
            q.best, q.source = select(source, b), (source, b)
            q.history.append(record(q, q.best, float(q.alpha)))
            if on_step:
                on_step(b, q.history[-1])
            if decrease < settings.relative_decrease:
                stop(q, StopReason.RELATIVE_DECREASE)
            else:
                next_direction(q)
        if until is not None and until(problems):
            return
