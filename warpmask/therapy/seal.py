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

The mask seals at p when every margin is positive and the ring is closed (``SealCriterion.PRESSURE``,
the default).  That fails a whole ring on one profile that only grazes the skin, so each report
also estimates the leak: the air flowing under each profile through the gap h(s) [mm] between
the deformed contact surface and the skin (the exact distance to the scan, 0 where touching),
as Poiseuille flow between plates across the profile, Q_j = p w_j / (12 mu int ds / h^3) with w_j
the profile's share of the trajectory at its narrowest gap and mu the air's viscosity: a profile
touching anywhere leaks nothing, a gap of 0.1 mm under one 5 mm-wide, 5 mm-long band leaks about
0.5 L/min at 20 cmH2O and a gap of 0.4 mm about 35.  ``SealCriterion.LEAK`` calls the mask sealed
while the total is at most [therapy] ``leak_limit`` (L/min).  The weakest place is the profile
of the least margin.  The predicted highest sealed pressure for a strap force (and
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
from warpmask.sim.solver import SolverQuasiStatic, SolveStatus
from warpmask.therapy.fit import TherapyFit, solve_therapy
from warpmask.therapy.settings import CMH2O_MPA, SealCriterion, TherapySettings

AIR_VISCOSITY = 1.8e-11  # [MPa s]: air's 1.8e-5 Pa s
L_PER_MIN = 60.0e-6  # litres per minute in one mm^3/s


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
    leak: np.ndarray | None = None  # (n_t,) [mm^3/s] the air under each profile (None: no gaps given)
    criterion: SealCriterion = SealCriterion.PRESSURE
    leak_limit: float = TherapySettings.leak_limit  # [L/min] of the LEAK criterion

    @property
    def pressure_sealed(self) -> bool:
        """Every profile pressed above the air pressure and the sealed bands a closed ring."""
        return bool(np.all(self.margin > 0.0) and self.ring_closed)

    @property
    def leak_flow(self) -> float | None:
        """The estimated leak under the whole cushion [L/min] (None without gaps)."""
        return None if self.leak is None else float(self.leak.sum() * L_PER_MIN)

    @property
    def sealed(self) -> bool:
        """Sealed by the report's criterion."""
        if self.criterion is SealCriterion.LEAK:
            return self.leak_flow <= self.leak_limit
        return self.pressure_sealed

    @property
    def min_margin(self) -> float:
        return float(self.margin[self.weakest])

    def to_mapping(self) -> dict:
        return {
            "air_pressure_cmH2O": self.air_pressure / CMH2O_MPA,
            "sealed": self.sealed,
            "criterion": self.criterion.value,
            "pressure_sealed": self.pressure_sealed,
            "leak_flow_L_per_min": self.leak_flow,
            "leaking_profiles": None if self.leak is None else int(np.sum(self.leak > 0.0)),
            "leak_along_trajectory_L_per_min": None if self.leak is None else (self.leak * L_PER_MIN).tolist(),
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
    surface_grid: np.ndarray,
    pressure: np.ndarray,
    positions: np.ndarray,
    air_pressure: float,
    *,
    gap: np.ndarray | None = None,
    criterion: SealCriterion = SealCriterion.PRESSURE,
    leak_limit: float = TherapySettings.leak_limit,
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
    gap : (N,) float, optional
        Each node's distance to the skin [mm] (<= 0: touching); without it no leak is estimated
        and ``criterion`` must be ``PRESSURE``.
    criterion, leak_limit
        When the report calls the mask sealed (module docstring); ``leak_limit`` [L/min].
    """
    if gap is None and criterion is SealCriterion.LEAK:
        raise ValueError("the leak criterion needs each node's gap to the skin (seal_report(..., gap=))")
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
        leak=None if gap is None else profile_leaks(x, np.asarray(gap, dtype=np.float64)[grid], air_pressure),
        criterion=criterion,
        leak_limit=float(leak_limit),
    )


def profile_leaks(x: np.ndarray, gap: np.ndarray, air_pressure: float) -> np.ndarray:
    """(n_t,) [mm^3/s] the air under each profile (module docstring): ``x`` (n_t, n_u, 3) [mm]
    the deformed contact nodes along each profile, ``gap`` (n_t, n_u) [mm] their distance to the
    skin (<= 0: touching), ``air_pressure`` [MPa].  Along a segment of length s whose gap goes
    linearly from h_a to h_b, int ds / h^3 = s (h_a + h_b) / (2 h_a^2 h_b^2); a touching node
    closes the profile."""
    h = np.maximum(gap, 0.0)
    length = np.linalg.norm(np.diff(x, axis=1), axis=2)  # (n_t, n_u - 1)
    ha, hb = h[:, :-1], h[:, 1:]
    open_ = (ha > 0.0) & (hb > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        resistance = np.where(open_, length * (ha + hb) / (2.0 * ha**2 * hb**2), np.inf).sum(axis=1)  # [mm^-2]
    narrowest = np.argmin(h, axis=1)
    rows = np.arange(len(x))
    here = x[rows, narrowest]
    width = 0.5 * (
        np.linalg.norm(x[np.roll(rows, -1), narrowest] - here, axis=1)
        + np.linalg.norm(here - x[np.roll(rows, 1), narrowest], axis=1)
    )
    with np.errstate(divide="ignore"):
        return np.where(np.isfinite(resistance), air_pressure * width / (12.0 * AIR_VISCOSITY * resistance), 0.0)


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


def seal_reports(model, fit: TherapyFit, settings: TherapySettings | None = None) -> list:
    """The seal of every design of a therapy fit at its own pressure, with its leak through the
    gaps to the skin (the exact distance to each design's face), by the criterion of ``settings``
    (default: the contact pressure)."""
    settings = settings or TherapySettings()
    measures = compute_measures(model, fit.state.positions, fit.forces)
    x = fit.state.positions.numpy()
    grid = model.topology.surface_grid
    nodes = grid[:, 1:].ravel()
    reports = []
    for d in range(model.design_count):
        gap = np.zeros(model.node_count)
        gap[nodes], _, _ = model.faces[model.design_face[d]].signed_distance(x[d, nodes], max_dist=1.0e3)
        reports.append(
            seal_report(
                grid,
                measures[d].pressure,
                x[d],
                float(fit.pressure[d]),
                gap=gap,
                criterion=settings.seal_criterion,
                leak_limit=settings.leak_limit,
            )
        )
    return reports


@dataclass(kw_only=True)
class SealSearch:
    """A bisection's outcome per design: the bound found and what limited it."""

    value: np.ndarray  # (D,) highest sealed pressure [cmH2O] or least sealing strap force [N]
    bracket: np.ndarray  # (D, 2) the last sealed and unsealed values of the search
    status: list  # (D,) "found", "below-range" (never seals), "above-range" (seals everywhere searched), "failed: ..."
    fits: int  # therapy fits taken
    # (D,) the first scanned value past the answer where the seal changes back (a strap force
    # that opens the seal again, a higher pressure sealed again); nan where it does not
    changes_back_at: np.ndarray | None = None

    def to_mapping(self, design: int = 0, *, unit: str) -> dict:
        back = None if self.changes_back_at is None else float(self.changes_back_at[design])
        return {
            f"value_{unit}": float(self.value[design]),
            f"bracket_{unit}": self.bracket[design].tolist(),
            "status": self.status[design],
            f"changes_back_at_{unit}": None if back is None or np.isnan(back) else back,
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
    reports = seal_reports(solver.model, fit, settings)
    # An equilibrium off the face (no contact: the air lifted the mask) is a solved one that does not seal.
    converged = np.array([s in (SolveStatus.CONVERGED, SolveStatus.NO_CONTACT) for s in fit.report.status])
    sealed = np.array([r.sealed for r in reports]) & fit.balanced & converged
    failed = ["" if c else f"the fit did not converge ({s.value})" for c, s in zip(converged, fit.report.status)]
    return sealed, failed


SCAN_STEPS = 4  # evenly spaced steps scanned across a search's range before it bisects (a power of 2)


def _bisect(sealed_at, state: State, lo: float, hi: float, halvings: int, *, increasing: bool, solver) -> SealSearch:
    """A per-design seal test searched over [lo, hi], every fit from ``state`` (the same start for
    all: the contact problem may have more than one equilibrium).  ``increasing``: sealing needs a
    value above the answer (a strap force); else below it (a pressure).

    The seal need not be monotone in the value (a strap force can fold the flap open again), so
    the range is scanned first at ``SCAN_STEPS`` even steps from ``lo``: the answer lies in the
    first step where the seal changes (starts, for a strap force; fails, for a pressure), which is
    then bisected to the resolution of ``halvings`` halvings of the whole range.  A seal that
    changes back further up is reported (:attr:`SealSearch.changes_back_at`).  Every design keeps
    its own bracket; the trial values of a batch are tried together."""
    dc = solver.model.design_count
    fits = 0
    status = [""] * dc
    grid = np.linspace(lo, hi, SCAN_STEPS + 1)
    seals = np.zeros((grid.size, dc), dtype=bool)
    for i, value in enumerate(grid):
        seals[i], failed = sealed_at(np.full(dc, value), state)
        fits += 1
        for k, f in enumerate(failed):
            status[k] = status[k] or (f"failed: {f}" if f else "")
    good = seals if increasing else ~seals  # past the answer, going up from lo
    ok, fail = np.full(dc, np.nan), np.full(dc, np.nan)
    changes_back = np.full(dc, np.nan)
    for k in range(dc):
        if status[k]:
            continue
        if good[0, k]:
            status[k] = "above-range" if increasing else "below-range"  # sealed at no force, or not at 0 cmH2O
            continue
        first = np.flatnonzero(good[:, k])
        if first.size == 0:
            status[k] = "below-range" if increasing else "above-range"  # never seals, or seals everywhere
            continue
        i = first[0]
        back = np.flatnonzero(~good[i:, k])
        if back.size:
            changes_back[k] = grid[i + back[0]]
        ok[k], fail[k] = (grid[i], grid[i - 1]) if increasing else (grid[i - 1], grid[i])
    searching = np.array([not s for s in status])
    remaining = max(halvings - int(np.log2(SCAN_STEPS)), 0)  # the scan's steps are its first halvings
    for _ in range(remaining):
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
    return SealSearch(value=value, bracket=bracket, status=status, fits=fits, changes_back_at=changes_back)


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
    seals = seal_reports(solver.model, fit, settings)
    highest = highest_sealed_pressure(solver, state, settings)
    least = least_sealing_strap_force(solver, state, settings)
    return TherapyOutcome(fit=fit, seals=seals, highest=highest, least=least)
