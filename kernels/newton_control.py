"""Warp kernels of the Newton loop's control on the device (:mod:`warpmask.sim.device_newton`).

The host loop of :meth:`warpmask.sim.solver.SolverQuasiStatic._newton` reads the residual back
every step to decide, per design, whether it still iterates, which contact blocks its step uses
and whether an exact step failed.  These kernels make the same decisions from device arrays, so a
whole tolerance solve runs as launches (or one graph with a device-side loop) and reads back once.

Per-design arrays are (D,); ``parts`` (D, 3) are the squared residual parts of
``kernels/pcg.py``'s ``residual_parts_kernel``; ``loop`` (5,) int32 holds the loop's condition
(1 while a design iterates and the step limit is not reached), the Newton steps taken, the
exact band solves made, the PCG iterations run and the designs that climbed the contact-weight
ladder; ``pcg`` (2,) int32 the inner PCG's condition and its iterations.  The tolerance of the
loop's current level is ``tolerances[level[0]]`` (the ladder's levels, then the solve's own).
"""

import warp as wp

from warpmask.kernels.contact import BLOCK_EXACT, BLOCK_GAUSS_NEWTON, BLOCK_PROJECTED
from warpmask.kernels.pcg import add_residual_parts

# Control flow only, never on a tape: no backward kernels to build.
wp.set_module_options({"enable_backward": False})

ZERO = wp.constant(wp.float64(0.0))


@wp.kernel
def newton_reset_kernel(
    # Settings:
    level: wp.int32,
    counts: wp.int32,
    # Outputs:
    curved_out: wp.array(dtype=wp.int32),
    exact_ok_out: wp.array(dtype=wp.int32),
    stalled_out: wp.array(dtype=wp.int32),
    kinds_out: wp.array(dtype=wp.int32),
    loop_out: wp.array(dtype=wp.int32),
    level_out: wp.array(dtype=wp.int32),
):
    """The state of a solve's (or a ladder level's) start: Gauss-Newton blocks, no exact step
    failed, none stalled, the loop at ``level``; with ``counts`` the loop's counts zeroed (a
    level goes on counting)."""
    d = wp.tid()
    curved_out[d] = 0
    exact_ok_out[d] = 1
    stalled_out[d] = 0
    kinds_out[d] = BLOCK_GAUSS_NEWTON
    if d == 0:
        loop_out[0] = 1
        level_out[0] = level
        if counts != 0:
            for k in range(1, loop_out.shape[0]):
                loop_out[k] = 0


@wp.kernel
def moved_from_rest_kernel(
    # Inputs:
    u: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    moved_out: wp.array(dtype=wp.int32),
):
    """Marks the designs with a node off its rest position (``u`` = x - X [mm]; ``moved_out`` zeroed)."""
    d, i = wp.tid()
    v = u[d, i]
    if v[0] != ZERO or v[1] != ZERO or v[2] != ZERO:
        moved_out[d] = 1


@wp.kernel
def ladder_choice_kernel(
    # Inputs:
    moved: wp.array(dtype=wp.int32),
    # Outputs:
    climbing_out: wp.array(dtype=wp.int32),
    any_out: wp.array(dtype=wp.int32),
    loop_out: wp.array(dtype=wp.int32),
):
    """The designs that start at rest climb the contact-weight ladder (one thread: their count in
    ``loop_out[4]``)."""
    count = int(0)
    for d in range(moved.shape[0]):
        climbing_out[d] = wp.where(moved[d] == 0, 1, 0)
        count += climbing_out[d]
    any_out[0] = wp.where(count > 0, 1, 0)
    loop_out[4] = count


@wp.kernel
def ladder_tolerances_kernel(
    # Settings:
    level_tolerance: wp.float64,
    tolerance: wp.float64,
    # Outputs:
    tolerances_out: wp.array(dtype=wp.float64),
):
    """Each level's tolerance: the ladder's levels ``level_tolerance``, the last the solve's own."""
    k = wp.tid()
    tolerances_out[k] = wp.where(k == tolerances_out.shape[0] - 1, tolerance, level_tolerance)


@wp.kernel
def ladder_weights_kernel(
    # Settings:
    factor: wp.float64,
    # Inputs:
    climbing: wp.array(dtype=wp.int32),
    base: wp.array2d(dtype=wp.float64),
    # Outputs:
    weights_out: wp.array2d(dtype=wp.float64),
):
    """A ladder level's contact weights [N/mm]: ``factor`` x the solve's own for the climbing
    designs, their own for the others."""
    d, i = wp.tid()
    weights_out[d, i] = wp.where(climbing[d] != 0, factor * base[d, i], base[d, i])


@wp.kernel
def newton_control_kernel(
    # Settings:
    tolerances: wp.array(dtype=wp.float64),
    level: wp.array(dtype=wp.int32),
    curvature_below: wp.float64,
    exact_below: wp.float64,
    # Inputs:
    parts: wp.array2d(dtype=wp.float64),
    stalled: wp.array(dtype=wp.int32),
    exact_ok: wp.array(dtype=wp.int32),
    # Outputs:
    relative_out: wp.array(dtype=wp.float64),
    residual_out: wp.array(dtype=wp.float64),
    curved_out: wp.array(dtype=wp.int32),
    running_out: wp.array(dtype=wp.int32),
    kinds_out: wp.array(dtype=wp.int32),
    changed_out: wp.array(dtype=wp.int32),
):
    """Per design: the relative residual ||f_free|| / ||f_contact|| (the reactions where nothing
    touches), whether it still iterates (above the level's tolerance and not stalled; a NaN
    residual does not iterate, as on the host) and the contact blocks of its next step: Gauss-Newton until the
    residual has once been below ``curvature_below``, then projected, exact below ``exact_below``
    unless an exact step of this design has failed; ``changed_out[0]`` (zeroed) is set where a
    design's blocks change (they were evaluated with the kinds before)."""
    d = wp.tid()
    res = wp.sqrt(parts[d, 0])
    contact = wp.sqrt(parts[d, 1])
    scale = wp.where(contact > ZERO, contact, wp.sqrt(parts[d, 2]))
    rel = wp.where(scale > ZERO, res / wp.where(scale > ZERO, scale, wp.float64(1.0)), res)
    relative_out[d] = rel
    residual_out[d] = res
    if rel <= curvature_below:
        curved_out[d] = 1
    running_out[d] = wp.where(rel > tolerances[level[0]] and stalled[d] == 0, 1, 0)
    kind = BLOCK_GAUSS_NEWTON
    if curved_out[d] != 0:
        kind = wp.where(rel <= exact_below and exact_ok[d] != 0, BLOCK_EXACT, BLOCK_PROJECTED)
    if kinds_out[d] != kind:
        changed_out[0] = 1
    kinds_out[d] = kind


@wp.kernel
def exact_check_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    slope: wp.array(dtype=wp.float64),
    # Outputs:
    kinds_out: wp.array(dtype=wp.int32),
    exact_ok_out: wp.array(dtype=wp.int32),
    failed_out: wp.array(dtype=wp.int32),
    any_failed_out: wp.array(dtype=wp.int32),
):
    """A running design whose exact step is not a descent direction (g . p not finite or >= 0:
    K plus the exact contact blocks is not positive definite there yet) goes back to the
    projected blocks for the rest of its solve and takes its step again (``failed_out``;
    ``any_failed_out[0]``, zeroed, set where one did)."""
    d = wp.tid()
    failed = 0
    if kinds_out[d] == BLOCK_EXACT and running[d] != 0:
        if not (wp.isfinite(slope[d]) and slope[d] < ZERO):
            failed = 1
            exact_ok_out[d] = 0
            kinds_out[d] = BLOCK_PROJECTED
            any_failed_out[0] = 1
    failed_out[d] = failed


@wp.kernel
def descent_slope_kernel(
    # Inputs:
    slope: wp.array(dtype=wp.float64),
    # Outputs:
    descent_out: wp.array(dtype=wp.float64),
):
    """min(g . p, 0) per design [N mm] (NaN stays NaN, as NumPy's minimum): the line search's slope."""
    d = wp.tid()
    s = slope[d]
    descent_out[d] = wp.where(s > ZERO, ZERO, s)


@wp.kernel
def newton_advance_kernel(
    # Settings:
    band: wp.int32,
    # Inputs:
    running: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.float64),
    failed: wp.array(dtype=wp.int32),
    # Outputs:
    stalled_out: wp.array(dtype=wp.int32),
    loop_out: wp.array(dtype=wp.int32),
):
    """After a step (one thread): a running design whose line search found no step that lowers
    the energy or the residual has stagnated and stops (the host loop stops when all have);
    counts the Newton step and, with the ``band``, its band solves (one, and one more where an
    exact step failed), unless no design was running (a step that changed nothing)."""
    again = int(0)
    any_running = int(0)
    for d in range(running.shape[0]):
        if running[d] != 0:
            any_running = 1
            if step[d] == ZERO:
                stalled_out[d] = 1
        if failed[d] != 0:
            again = 1
    if any_running != 0:
        loop_out[1] = loop_out[1] + 1
        loop_out[2] = loop_out[2] + band * (1 + again)


@wp.kernel
def newton_condition_kernel(
    # Settings:
    newton_iterations: wp.int32,
    # Inputs:
    running: wp.array(dtype=wp.int32),
    # Outputs:
    loop_out: wp.array(dtype=wp.int32),
):
    """The loop's condition (one thread): 1 while a design iterates and the step limit is not reached."""
    any_running = int(0)
    for d in range(running.shape[0]):
        if running[d] != 0:
            any_running = 1
    loop_out[0] = wp.where(any_running != 0 and loop_out[1] < newton_iterations, 1, 0)


@wp.kernel
def solve_summary_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=wp.float64),
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    g: wp.array2d(dtype=wp.vec3d),
    phi: wp.array2d(dtype=wp.float64),
    force: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    summary_out: wp.array2d(dtype=wp.float64),
):
    """A solve report's numbers per design, added into a zeroed (D, 6) table read back at once:
    the three squared residual parts of ``add_residual_parts`` [N^2], the least of 0 and phi
    over the free nodes [mm] (NaN left out) and the count of non-finite positions (column 5 is
    the caller's: the energy, ``copy_column_kernel``)."""
    d, i = wp.tid()
    if not (wp.isfinite(x[d, i][0]) and wp.isfinite(x[d, i][1]) and wp.isfinite(x[d, i][2])):
        wp.atomic_add(summary_out, d, 4, wp.float64(1.0))
    add_residual_parts(fixed, weights, g, phi, force, d, i, summary_out)
    if fixed[i] == 0 and wp.isfinite(phi[d, i]):
        wp.atomic_min(summary_out, d, 3, phi[d, i])


@wp.kernel
def copy_column_kernel(
    # Inputs:
    values: wp.array(dtype=wp.float64),
    column: wp.int32,
    # Outputs:
    table_out: wp.array2d(dtype=wp.float64),
):
    """table_out[d, column] = values[d]."""
    d = wp.tid()
    table_out[d, column] = values[d]


@wp.kernel
def inexact_tolerance_kernel(
    # Settings:
    lowest: wp.float64,
    highest: wp.float64,
    # Inputs:
    relative: wp.array(dtype=wp.float64),
    # Outputs:
    tolerance_out: wp.array(dtype=wp.float64),
):
    """The inner PCG's relative tolerance per design, Eisenstat-Walker: 0.1 x the Newton
    residual, clipped to [lowest, highest] (loose far from the solution)."""
    d = wp.tid()
    tolerance_out[d] = wp.clamp(wp.float64(0.1) * relative[d], lowest, highest)


@wp.kernel
def pcg_check_kernel(
    # Settings:
    chunk: wp.int32,
    iterations: wp.int32,
    # Inputs:
    rz: wp.array(dtype=wp.float64),
    rz_start: wp.array(dtype=wp.float64),
    tolerance: wp.array(dtype=wp.float64),
    # Outputs:
    running_out: wp.array(dtype=wp.int32),
    pcg_out: wp.array(dtype=wp.int32),
    loop_out: wp.array(dtype=wp.int32),
):
    """After a chunk of PCG iterations (one thread), as the host's check between chunks: a design
    whose r.z has fallen by ``tolerance``^2 from its start stops iterating; the PCG's loop goes
    on (``pcg_out[0]``) while one has not and fewer than ``iterations`` are done (``pcg_out[1]``);
    the chunk is added to the solve's PCG iterations (``loop_out[3]``)."""
    open_designs = int(0)
    for d in range(rz.shape[0]):
        if rz[d] <= tolerance[d] * tolerance[d] * wp.max(rz_start[d], wp.float64(1e-300)):
            running_out[d] = 0
        else:
            open_designs = 1
    pcg_out[1] = pcg_out[1] + chunk
    loop_out[3] = loop_out[3] + chunk
    pcg_out[0] = wp.where(open_designs != 0 and pcg_out[1] < iterations, 1, 0)


@wp.kernel
def pcg_reset_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    # Outputs:
    pcg_out: wp.array(dtype=wp.int32),
):
    """A PCG solve's start (one thread): none done yet; its loop runs a first chunk where a
    design is to be solved (as the host's, which is not called for none)."""
    any_running = int(0)
    for d in range(running.shape[0]):
        if running[d] != 0:
            any_running = 1
    pcg_out[0] = any_running
    pcg_out[1] = 0
