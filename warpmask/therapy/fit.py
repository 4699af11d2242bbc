"""The therapy fit: the equilibrium under the CPAP pressure, at the frame position the strap
force balances (see :mod:`warpmask.therapy.settings` for the model).  Units: mm, N, MPa.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpmask.sim.model import State
from warpmask.sim.solver import SolveReport, SolverQuasiStatic
from warpmask.therapy.settings import CMH2O_MPA, PressureLoad, TherapySettings


@dataclass(kw_only=True)
class TherapyFit:
    """The equilibrium of a batch under therapy conditions (arrays per design)."""

    state: State
    report: SolveReport
    forces: wp.array  # (D, N) vec3d [N] elastic plus pressure forces at the equilibrium (the contact balances them)
    rest: wp.array  # (D, N) vec3d [mm] the rest shell at the solved frame position
    pressure: np.ndarray  # (D,) [MPa]
    offset: np.ndarray  # (D,) [mm] frame offset toward the face from the scene's placement
    reaction: np.ndarray  # (D,) [N] the cushion's push on the frame along the mask axis
    connector_area: np.ndarray  # (D,) [mm^2] the connector opening projected on the coronal plane
    strap_force: np.ndarray  # (D,) [N] the strap force this equilibrium needs: R + p A_conn
    balance_residual: np.ndarray  # (D,) [N] |given strap force - needed| (0 under displacement control)
    balanced: np.ndarray  # (D,) bool: the strap balance and the follower load converged
    solves: int  # Newton solves taken
    reason: list  # (D,) str: why a design did not balance ("" where it did)
    load: np.ndarray | None = None  # (D, N, 3) [N] the pressure's nodal forces of the last solve (None: no pressure)

    def to_mapping(self, design: int = 0) -> dict:
        k = design
        return {
            "pressure_cmH2O": float(self.pressure[k] / CMH2O_MPA),
            "frame_offset_mm": float(self.offset[k]),
            "reaction_N": float(self.reaction[k]),
            "connector_area_mm2": float(self.connector_area[k]),
            "strap_force_N": float(self.strap_force[k]),
            "strap_balance_residual_N": float(self.balance_residual[k]),
            "balanced": bool(self.balanced[k]),
            "reason": self.reason[k],
            "solves": self.solves,
        }


def mask_axes(model) -> np.ndarray:
    """(D, 3) unit mask axis of every design: its coronal normal, from the face to the connector."""
    return np.array([d.normal for d in model.designs], dtype=np.float64)


def connector_areas(model, rest: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(D,) [mm^2] area of the connector opening (the air-side u = 0 ring) projected along the axis."""
    res = model.resolution
    ring = res.node_index(0, np.arange(res.n_t), res.n_h - 1)
    p = rest[:, ring]  # (D, n_t, 3)
    q = np.roll(p, -1, axis=1)
    return 0.5 * np.abs(np.einsum("dtc,dc->d", np.cross(p, q), axes))


def frame_reactions(solver: SolverQuasiStatic, forces: wp.array, axes: np.ndarray) -> np.ndarray:
    """(D,) [N] the force the cushion puts on the frame along the mask axis: the sum over the
    connector nodes of the internal and pressure forces ``forces`` ((D, N) vec3d, the solver's
    elastic forces; the frame balances them)."""
    return np.einsum("dnc,dc->d", forces.numpy()[:, solver.fixed_mask], axes)


def solve_therapy(
    solver: SolverQuasiStatic, state: State, settings: TherapySettings, *, pressure=None, strap_force=None
) -> TherapyFit:
    """The equilibrium under the therapy pressure and, with a strap force, at the frame position
    that balances it, from ``state`` (the solver's current rest is the scene's placement).

    ``pressure`` [MPa] and ``strap_force`` [N] ((D,) or numbers) override the settings' (the
    seal bisections use them).  The solver's rest is back at the placement afterwards; its
    pressure load stays the last one solved with.
    """
    model = solver.model
    dc = model.design_count
    p = np.broadcast_to(
        np.asarray(settings.pressure * CMH2O_MPA if pressure is None else pressure, dtype=np.float64), (dc,)
    ).copy()
    strap = settings.strap_force if strap_force is None else strap_force
    axes = mask_axes(model)
    placed = solver.rest.numpy().copy()  # set_rest rewrites the solver's buffer (a CPU array's numpy() is a view)
    area = connector_areas(model, placed, axes)
    follower = settings.load is PressureLoad.FOLLOWER and np.any(p > 0.0)
    solver.set_pressure(p if np.any(p > 0.0) else None)
    offset = np.zeros(dc)
    x, report = solver.solve(state)
    forces, _ = solver.elastic_forces(x.positions)
    solves = 1
    strap = None if strap is None else np.broadcast_to(np.asarray(strap, dtype=np.float64), (dc,))
    target = None if strap is None else strap - p * area
    tolerance = 0.0 if strap is None else settings.strap_tolerance * np.maximum(np.abs(strap), 1.0)
    history = []  # (offset, reaction - target) per iteration, for the secant steps
    load = solver.load.numpy().copy() if follower else None  # the solver rewrites its load in place
    load_change = np.full(dc, np.inf) if follower else np.zeros(dc)
    reason = [""] * dc
    for _ in range(settings.iterations):
        reaction = frame_reactions(solver, forces, axes)
        misfit = np.zeros(dc) if target is None else reaction - target
        if target is not None:
            history.append((offset.copy(), misfit.copy()))
        at_jump = _bracket_width(history, dc) <= settings.offset_tolerance
        done = ((np.abs(misfit) <= tolerance) | at_jump) & (load_change <= settings.load_tolerance)
        if done.all():
            break
        moved = offset.copy()
        if target is not None:
            moved = _next_offset(history, settings.max_offset)
            pinned = (np.abs(moved) >= settings.max_offset) & (np.abs(offset) >= settings.max_offset)
            for k in np.flatnonzero(pinned & ~done):
                side = (
                    "press the mask deeper than"
                    if misfit[k] < 0
                    else "let the cushion and the air lift the mask more than"
                )
                reason[k] = (
                    f"the strap force {strap[k]:.3g} N would {side} {settings.max_offset} mm from the scene's "
                    f"placement (there the cushion pushes the frame off with {reaction[k]:.3g} N and the air with "
                    f"p A_conn = {p[k] * area[k]:.3g} N); change [alignment] compression or the strap force"
                )
            moved = np.where(done, offset, moved)
        shift = (moved - offset)[:, None, None] * -axes[:, None, :]
        if np.any(moved != offset):  # a follower load alone keeps the frame, and the solver's rest with it
            solver.set_rest(
                wp.array(placed - moved[:, None, None] * axes[:, None, :], dtype=wp.vec3d, device=model.device)
            )
        if follower:
            solver.set_pressure(p, on=x.positions)
        warm = wp.array(x.positions.numpy() + shift, dtype=wp.vec3d, device=model.device)
        offset = moved
        x, report = solver.solve(State(positions=solver.pin(warm)))
        forces, _ = solver.elastic_forces(x.positions)
        solves += 1
        if follower:
            new = solver.load.numpy().copy()
            scale = np.maximum(np.abs(new).max(axis=(1, 2)), 1e-300)
            load_change, load = np.abs(new - load).max(axis=(1, 2)) / scale, new
        if all(reason):
            break
    reaction = frame_reactions(solver, forces, axes)
    needed = reaction + p * area
    solved_rest = wp.clone(solver.rest)  # set_rest below writes the solver's own buffer
    if target is not None:
        solver.set_rest(wp.array(placed, dtype=wp.vec3d, device=model.device))
    residual = np.zeros(dc) if target is None else np.abs(reaction - target)
    if target is not None:
        history.append((offset.copy(), reaction - target))
    at_jump = _bracket_width(history, dc) <= settings.offset_tolerance
    balanced = ((residual <= tolerance) | at_jump) & (load_change <= settings.load_tolerance)
    for k in np.flatnonzero(~balanced):
        reason[k] = (
            reason[k]
            or f"not balanced after {settings.iterations} frame updates (strap residual {residual[k]:.3g} N, load "
            f"change {load_change[k]:.3g})"
        )
    return TherapyFit(
        state=x,
        report=report,
        forces=forces,
        rest=solved_rest,
        pressure=p,
        offset=offset,
        reaction=reaction,
        connector_area=area,
        strap_force=needed,
        balance_residual=residual,
        balanced=balanced,
        solves=solves,
        reason=[r if not b else "" for r, b in zip(reason, balanced)],
        load=None if solver.load is None else solver.load.numpy().copy(),
    )


def _bracket(history: list) -> tuple:
    """(below, above), each (D,) [mm]: the deepest frame offset tried so far that pressed too
    little (misfit = reaction - target < 0) and the shallowest that pressed too much; -inf and
    inf where there is none."""
    offsets = np.array([h[0] for h in history])  # (I, D)
    misfits = np.array([h[1] for h in history])
    below = np.where(misfits < 0.0, offsets, -np.inf).max(axis=0)
    above = np.where(misfits > 0.0, offsets, np.inf).min(axis=0)
    return below, above


def _bracket_width(history: list, count: int) -> np.ndarray:
    """(D,) [mm] how far apart the two sides of the balance's bracket lie (:func:`_bracket`); inf
    where the misfit has not changed sign.  Where it shrinks to nothing while the misfit does
    not, the reaction jumps across the strap force there."""
    if not history:
        return np.full(count, np.inf)
    below, above = _bracket(history)
    return np.where(np.isfinite(below) & np.isfinite(above), np.abs(above - below), np.inf)


def _next_offset(history: list, limit: float) -> np.ndarray:
    """The next frame offset of every design from the misfits (reaction - target [N]) at the
    offsets so far: a secant step of at most 2 mm, within +-limit mm, and bracketed once the
    misfit has changed sign.  The reaction grows as the frame presses in."""
    offsets = np.array([h[0] for h in history])  # (I, D)
    misfits = np.array([h[1] for h in history])
    o, r = offsets[-1], misfits[-1]
    step = np.where(r < 0.0, 0.5, -0.5)  # the first step: half a millimetre toward balance
    if len(history) > 1:
        do, dr = o - offsets[-2], r - misfits[-2]
        slope = np.where(np.abs(do) > 0.0, dr / np.where(do == 0.0, 1.0, do), 0.0)
        secant = np.where(slope > 1e-9, -r / np.where(slope > 1e-9, slope, 1.0), 2.0 * np.sign(-r))
        step = np.clip(secant, -2.0, 2.0)
    new = o + step
    # Inside the bracket (:func:`_bracket`), the secant step where it falls strictly inside, and
    # every other step the midpoint: the bracket at least halves every two steps even where
    # contact makes the reaction kinked.
    below, above = _bracket(history)
    bracketed = np.isfinite(below) & np.isfinite(above)
    inside = (np.minimum(below, above) < new) & (new < np.maximum(below, above))
    mid = 0.5 * (np.where(bracketed, below, new) + np.where(bracketed, above, new))  # new where unbracketed
    new = np.where(bracketed & ((len(history) % 2 == 0) | ~inside), mid, new)
    return np.clip(new, -limit, limit)
