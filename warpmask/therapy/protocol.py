"""The fair protocol of a comparison (beyond the paper): cushions side by side as a patient wears them.

The paper compares cushions pressed the same distance into the face (equal displacement), so a
cushion that presses less wins E_leak and E_comf by pressing less.  A patient tightens the strap
until the mask seals.  Here every design of a batch is solved from rest with its frame
force-controlled (:attr:`~warpmask.therapy.settings.FrameControl.FORCE`) at two strap forces:

* **equal strap force**: the same strap force for every cushion ([therapy] ``compare_strap_force``,
  20 N unless the scene says otherwise) and no air pressure, so the paper's measures are taken where
  each cushion balances the same force; its seal pressure is the highest therapy pressure it seals
  under that force (:func:`~warpmask.therapy.seal.highest_sealed_pressure`), and its leak the air
  that would escape under it at the seal target with that force (:func:`~warpmask.therapy.seal.profile_leaks`);
* **sealing strap force**: the least strap force that seals the target pressure ([therapy]
  ``seal_target``), with that pressure on the air side; the measures are those of the equilibrium
  at the sealed end of the bisection's bracket (within ``strap_force_max / 2**bisections`` N of
  the least force).

The caller chooses the face (rigid, or a soft-tissue layer through the solver's contact weights).
Units: mm, N, MPa; pressures in cmH2O where a name says so.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from warpmask.sim.measures import Measures, compute_measures
from warpmask.sim.solver import SolverQuasiStatic
from warpmask.therapy.fit import TherapyFit, solve_therapy
from warpmask.therapy.seal import SealSearch, highest_sealed_pressure, least_sealing_strap_force, seal_reports
from warpmask.therapy.settings import CMH2O_MPA, TherapySettings

EQUAL_STRAP = "equal_strap_force"
SEALING_STRAP = "sealing_strap_force"


@dataclass(kw_only=True)
class StrapPoint:
    """One design's equilibrium at one strap force of the protocol."""

    strap_force: float  # [N] the strap force held (inf: no force in the range seals)
    pressure: float  # [cmH2O] the air pressure on the cushion
    seal_pressure: float  # [cmH2O] the highest pressure it seals at this strap force
    measures: Measures | None  # at the equilibrium (None: no strap force seals)
    fit: dict  # the therapy fit's mapping (frame offset, strap balance), {} without one
    solve: dict  # the solve report's mapping, {} without one
    error: str = ""  # why the point is missing or not balanced ('' where it is fine)
    note: str = ""  # a seal that changes back further up the search's range ('' where it does not)
    leak_flow: float | None = None  # [L/min] the estimated leak at the seal target with this strap force


def protocol_points(
    solver: SolverQuasiStatic, settings: TherapySettings, *, least: SealSearch | None = None
) -> dict[str, list[StrapPoint]]:
    """Both points of the protocol for every design of ``solver``'s batch, each solved from rest:
    {``EQUAL_STRAP``: [StrapPoint] * D, ``SEALING_STRAP``: [StrapPoint] * D}.  ``least``: the
    least sealing strap force search already run from rest on the same solver and face (reused,
    not repeated)."""
    model = solver.model
    dc = model.design_count
    rest = model.state()
    force = settings.compare_strap_force
    equal_settings = replace(settings, pressure=0.0, strap_force=force)
    fit = solve_therapy(solver, rest, equal_settings)
    equal = _points(solver, fit, np.full(dc, force))  # before the next solve reuses the fit's arrays
    highest = highest_sealed_pressure(solver, rest, equal_settings)
    for p, value, status, back in zip(equal, highest.value, highest.status, highest.changes_back_at):
        p.seal_pressure = float(value)
        if not p.error and status.startswith("failed"):
            p.error = f"the seal search {status}"
        if np.isfinite(back):
            p.note = f"sealed again at {back:.3g} cmH2O, above the highest sealed pressure"
    target = settings.seal_target * CMH2O_MPA
    at_target = solve_therapy(solver, rest, equal_settings, pressure=target)
    for p, report in zip(equal, seal_reports(model, at_target, settings)):
        p.leak_flow = report.leak_flow
    if least is None:
        least = least_sealing_strap_force(solver, rest, settings)
    found = np.array([s == "found" or s == "above-range" for s in least.status])
    sealing = np.where(found, least.value, settings.strap_force_max)
    if found.any():
        fit = solve_therapy(solver, rest, settings, pressure=target, strap_force=sealing)
        reports = seal_reports(model, fit, settings)
        points = _points(solver, fit, sealing, seal=settings.seal_target)
        for p, report in zip(points, reports):
            p.leak_flow = report.leak_flow
    else:  # nothing to solve: every point is the search's verdict below
        reports, points = [None] * dc, [None] * dc
    for k, p in enumerate(points):
        if not found[k]:
            reason = least.status[k]
            points[k] = StrapPoint(
                strap_force=float("inf") if reason == "below-range" else float("nan"),
                pressure=settings.seal_target,
                seal_pressure=float("nan"),
                measures=None,
                fit={},
                solve={},
                error=(
                    f"no strap force up to {settings.strap_force_max:.3g} N seals {settings.seal_target:.3g} cmH2O"
                    if reason == "below-range"
                    else reason
                ),
            )
        elif not reports[k].sealed and not p.error:
            p.error = "the re-solved equilibrium at the least sealing strap force does not seal (another equilibrium)"
        if found[k] and np.isfinite(least.changes_back_at[k]):
            points[k].note = f"the seal opens again at {least.changes_back_at[k]:.3g} N, a harder strap"
    return {EQUAL_STRAP: equal, SEALING_STRAP: points}


def _points(solver, fit: TherapyFit, strap: np.ndarray, *, seal: float = float("nan")) -> list[StrapPoint]:
    """The points of a fit's designs: its measures now (the fit's arrays are the solver's)."""
    measures = compute_measures(solver.model, fit.state.positions, fit.forces)
    out = []
    for k, m in enumerate(measures):
        solve = fit.report.to_mapping(k)
        error = fit.reason[k]
        if not error and solve["status"] != "converged":
            error = f"the fit did not converge ({solve['status']} at {solve['relative_residual']:.2e})"
        if not error and not m.in_contact:
            error = "the cushion does not touch the face"
        out.append(
            StrapPoint(
                strap_force=float(strap[k]),
                pressure=float(fit.pressure[k] / CMH2O_MPA),
                seal_pressure=float(seal),
                measures=m,
                fit=fit.to_mapping(k),
                solve=solve,
                error=error,
            )
        )
    return out
