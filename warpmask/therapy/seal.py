"""The seal check: does the contact hold the therapy pressure all around the mask?

Air leaks out under the cushion wherever the contact pressure stays below the air pressure all
the way across a profile.  For every profile j of the trajectory (row j of the contact
surface's node grid, u from the connector to the flap's tip) the check finds the contiguous
bands of nodes whose contact pressure exceeds the air pressure p, and reports

* the seal margin m_j = max_u p_contact(u, t_j) - p [MPa and cmH2O]: below 0 the profile leaks;
* the sealed band around that peak (its first and last u index, its width along the deformed
  surface [mm]);
* whether the sealed bands close into a ring around the mask: a chain of sealed runs (any of a
  profile's, not only the peak's), one per profile, each touching the next (their u ranges
  overlap within one node), back to where it started.

The mask seals at p when every margin is positive and the ring is closed.  The weakest place is
the profile of the least margin.  The predicted highest sealed pressure for a strap force (and
the least strap force that seals a target pressure) come from bisections over full therapy fits
(:func:`highest_sealed_pressure`, :func:`least_sealing_strap_force`): the pressure both pushes
the flap onto the skin and the mask off the face, so neither is read off a single fit.

Units: mm, N, MPa; pressures are also given in cmH2O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpmask.sim.measures import compute_measures
from warpmask.sim.model import State
from warpmask.sim.solver import SolverQuasiStatic
from warpmask.therapy.fit import TherapyFit, solve_therapy
from warpmask.therapy.settings import CMH2O_MPA, TherapySettings


@dataclass(kw_only=True)
class SealReport:
    """The seal of one design at one air pressure (arrays along the trajectory have n_t entries)."""

    air_pressure: float  # [MPa]
    margin: np.ndarray  # (n_t,) [MPa] peak contact pressure - air pressure, per profile
    band: np.ndarray  # (n_t, 2) int: first and last u index of the band at the peak (-1: none)
    band_width: np.ndarray  # (n_t,) [mm] its length along the deformed contact surface
    ring_closed: bool  # the bands of neighbouring profiles touch all around
    weakest: int  # profile of the least margin
    weakest_t: float  # its trajectory parameter
    weakest_point: np.ndarray  # (3,) [mm] the deformed position of its pressure peak

    @property
    def sealed(self) -> bool:
        return bool(np.all(self.margin > 0.0) and self.ring_closed)

    @property
    def min_margin(self) -> float:
        return float(self.margin[self.weakest])

    def to_mapping(self) -> dict:
        return {
            "air_pressure_cmH2O": self.air_pressure / CMH2O_MPA,
            "sealed": self.sealed,
            "ring_closed": self.ring_closed,
            "min_margin_MPa": self.min_margin,
            "min_margin_cmH2O": self.min_margin / CMH2O_MPA,
            "weakest_profile": self.weakest,
            "weakest_t": self.weakest_t,
            "weakest_point_mm": self.weakest_point.tolist(),
            "unsealed_profiles": int(np.sum(self.margin <= 0.0)),
            "margin_along_trajectory_MPa": self.margin.tolist(),
            "band_along_trajectory": self.band.tolist(),
            "band_width_along_trajectory_mm": self.band_width.tolist(),
        }


def seal_report(
    surface_grid: np.ndarray, pressure: np.ndarray, positions: np.ndarray, air_pressure: float
) -> SealReport:
    """The seal of one design.

    Parameters
    ----------
    surface_grid : (n_t, n_u) int
        Contact-surface node ids, row j = profile at t_j (column 0, the connector, is skipped).
    pressure : (N,) float
        Contact pressure of every node [MPa].
    positions : (N, 3) float
        Deformed node positions [mm].
    air_pressure : float
        [MPa].
    """
    grid = np.asarray(surface_grid)[:, 1:]
    n_t = grid.shape[0]
    pc = np.asarray(pressure, dtype=np.float64)[grid]  # (n_t, n_u)
    x = np.asarray(positions, dtype=np.float64)[grid]
    peak = np.argmax(pc, axis=1)
    margin = pc[np.arange(n_t), peak] - air_pressure
    sealed = pc > air_pressure
    band = np.full((n_t, 2), -1, dtype=np.int64)
    width = np.zeros(n_t)
    for j in range(n_t):
        for lo, hi in _runs(sealed[j]):
            if lo <= peak[j] <= hi:  # the run of the profile's peak
                band[j] = (lo + 1, hi + 1)  # indices of surface_grid's columns
                width[j] = float(np.linalg.norm(np.diff(x[j, lo : hi + 1], axis=0), axis=1).sum())
    weakest = int(np.argmin(margin))
    return SealReport(
        air_pressure=float(air_pressure),
        margin=margin,
        band=band,
        band_width=width,
        ring_closed=_ring_closed(sealed),
        weakest=weakest,
        weakest_t=weakest / n_t,
        weakest_point=x[weakest, peak[weakest]],
    )


def _runs(sealed: np.ndarray) -> list:
    """(first, last) u indices of the contiguous sealed runs of one profile."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], sealed.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2] - 1))


def _ring_closed(sealed: np.ndarray) -> bool:
    """Whether the sealed nodes ((n_t, n_u) bool) join into a ring around the trajectory: a
    chain of sealed runs, one per profile, each touching the next (u ranges overlapping within
    one node), that comes back to the run it started from."""
    runs = [_runs(row) for row in sealed]
    if not all(runs):
        return False

    def touch(a, b):
        return a[0] <= b[1] + 1 and b[0] <= a[1] + 1

    for start in runs[0]:
        reached = [start]
        for j in range(1, len(runs)):
            reached = [r for r in runs[j] if any(touch(r, q) for q in reached)]
            if not reached:
                break
        if any(touch(start, q) for q in reached):
            return True
    return False


def seal_reports(model, fit: TherapyFit) -> list:
    """The seal of every design of a therapy fit at its own pressure."""
    measures = compute_measures(model, fit.state.positions, fit.forces)
    x = fit.state.positions.numpy()
    grid = model.topology.surface_grid
    return [seal_report(grid, measures[d].pressure, x[d], float(fit.pressure[d])) for d in range(model.design_count)]


@dataclass(kw_only=True)
class SealSearch:
    """A bisection's outcome per design: the bound found and what limited it."""

    value: np.ndarray  # (D,) highest sealed pressure [cmH2O] or least sealing strap force [N]
    bracket: np.ndarray  # (D, 2) the last sealed and unsealed values of the search
    status: list  # (D,) "found", "below-range" (never seals), "above-range" (seals everywhere searched), "failed: ..."
    fits: int  # therapy fits taken

    def to_mapping(self, design: int = 0, *, unit: str) -> dict:
        return {
            f"value_{unit}": float(self.value[design]),
            f"bracket_{unit}": self.bracket[design].tolist(),
            "status": self.status[design],
        }


def highest_sealed_pressure(
    solver: SolverQuasiStatic, state: State, settings: TherapySettings, *, strap_force=None
) -> SealSearch:
    """The highest therapy pressure [cmH2O] each design seals under the strap force (the
    settings', or ``strap_force`` (D,) [N]; none: the scene's fixed frame), by bisection over
    [0, ``seal_pressure_max``] in ``bisections`` halvings."""
    strap = settings.strap_force if strap_force is None else strap_force

    def sealed_at(values, warm):
        return _sealed(solver, warm, settings, pressure=values * CMH2O_MPA, strap_force=strap)

    return _bisect(
        sealed_at, state, 0.0, settings.seal_pressure_max, settings.bisections, increasing=False, solver=solver
    )


def least_sealing_strap_force(
    solver: SolverQuasiStatic, state: State, settings: TherapySettings, *, pressure_cmh2o: float | None = None
) -> SealSearch:
    """The least strap force [N] with which each design seals ``pressure_cmh2o`` (default the
    settings' ``seal_target``), by bisection over (the force on the connector opening,
    ``strap_force_max``]."""
    p = (settings.seal_target if pressure_cmh2o is None else pressure_cmh2o) * CMH2O_MPA

    def sealed_at(values, warm):
        return _sealed(solver, warm, settings, pressure=p, strap_force=values)

    return _bisect(sealed_at, state, 0.0, settings.strap_force_max, settings.bisections, increasing=True, solver=solver)


def _sealed(solver, warm: State, settings: TherapySettings, *, pressure, strap_force):
    """(sealed (D,) bool, failure reasons (D,)) of one therapy fit from ``warm``.  A strap force
    that cannot hold the frame against the air leaves the mask off the face: not sealed, and not
    a failure of the search."""
    fit = solve_therapy(solver, warm, settings, pressure=pressure, strap_force=strap_force)
    reports = seal_reports(solver.model, fit)
    converged = np.array([s.value == "converged" for s in fit.report.status])
    sealed = np.array([r.sealed for r in reports]) & fit.balanced & converged
    failed = ["" if c else f"the fit did not converge ({s.value})" for c, s in zip(converged, fit.report.status)]
    return sealed, failed


def _bisect(sealed_at, state: State, lo: float, hi: float, halvings: int, *, increasing: bool, solver) -> SealSearch:
    """Bisection of a per-design seal test over [lo, hi], every fit from ``state`` (the same
    start for all: the contact problem may have more than one equilibrium).  ``increasing``:
    sealing needs a value above the answer (a strap force); else below it (a pressure).  Every
    design keeps its own bracket; the trial values of a batch are tried together."""
    dc = solver.model.design_count
    fits = 0
    status = [""] * dc
    ends = {}
    for value in (lo, hi):
        sealed, failed = sealed_at(np.full(dc, value), state)
        fits += 1
        ends[value] = sealed
        for k, f in enumerate(failed):
            status[k] = status[k] or (f"failed: {f}" if f else "")
    good_end, bad_end = (hi, lo) if increasing else (lo, hi)
    for k in range(dc):
        if status[k]:
            continue
        if not ends[good_end][k]:
            status[k] = "below-range"  # does not seal anywhere in the range
        elif ends[bad_end][k]:
            status[k] = "above-range"  # seals at every value of the range
    searching = np.array([not s for s in status])
    ok = np.where(searching, good_end, np.nan)
    fail = np.where(searching, bad_end, np.nan)
    for _ in range(halvings):
        if not searching.any():
            break
        mid = np.where(searching, 0.5 * (ok + fail), lo)
        sealed, failed = sealed_at(mid, state)
        fits += 1
        for k in np.flatnonzero(searching):
            if failed[k]:
                status[k], searching[k] = f"failed: {failed[k]}", False
            elif sealed[k]:
                ok[k] = mid[k]
            else:
                fail[k] = mid[k]
    value = np.empty(dc)
    for k in range(dc):
        if status[k] == "below-range":
            value[k] = np.inf if increasing else lo
        elif status[k] == "above-range":
            value[k] = lo if increasing else hi
        elif status[k].startswith("failed"):
            value[k] = np.nan
        else:
            status[k] = "found"
            value[k] = ok[k]
    bracket = np.stack([ok, fail], axis=1)
    return SealSearch(value=value, bracket=bracket, status=status, fits=fits)


@dataclass(kw_only=True)
class TherapyOutcome:
    """A therapy fit at a scene's conditions with its seal and the two seal searches."""

    fit: TherapyFit
    seals: list  # (D,) SealReport at the scene's pressure
    highest: SealSearch  # highest sealed pressure [cmH2O] under the scene's strap force (or fixed frame)
    least: SealSearch  # least strap force [N] sealing the seal target

    def to_mapping(self, settings: TherapySettings, design: int = 0) -> dict:
        return {
            "settings": settings.to_mapping(),
            "fit": self.fit.to_mapping(design),
            "solve": self.fit.report.to_mapping(design),
            "seal": self.seals[design].to_mapping(),
            "highest_sealed_pressure": {
                **self.highest.to_mapping(design, unit="cmH2O"),
                "strap_force_N": settings.strap_force,
            },
            "least_sealing_strap_force": {
                **self.least.to_mapping(design, unit="N"),
                "pressure_cmH2O": settings.seal_target,
            },
        }


def therapy_outcome(solver: SolverQuasiStatic, state: State, settings: TherapySettings) -> TherapyOutcome:
    """Fit every design of the solver at the settings' pressure and strap force from ``state``,
    check its seal, and search its highest sealed pressure and least sealing strap force (the
    solver keeps the last search trial's pressure load)."""
    fit = solve_therapy(solver, state, settings)
    seals = seal_reports(solver.model, fit)
    highest = highest_sealed_pressure(solver, state, settings)
    least = least_sealing_strap_force(solver, state, settings)
    return TherapyOutcome(fit=fit, seals=seals, highest=highest, least=least)
