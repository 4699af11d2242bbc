"""Warp kernels of the Newton step's backtracking line search on the device, for the linear model.

With U(x) = 1/2 (x - X)^T K (x - X) - load . (x - X) the non-contact energy is a quadratic along
the step p: U(x + a p) = U(x) - a f . p + a^2 (1/2 p^T K p) and its forces f(x + a p) = f + a (-K p)
(f = -K (x - X) + load).  So one product K p gives every trial's non-contact energy and forces in
closed form, one launch evaluates the contact at every trial step of every design, and a kernel
picks the step: no trial is read back to the host.

Tables are (D, T) over designs and trial steps (slot 0: the step 0, the current positions) [N mm]
or [N^2]; per-design scalars are (D,).
"""

import warp as wp

from warpmask.kernels.contact import ZERO, SkinGrid, grid_distance

# A step's choice has no derivative and is never taped: no backward kernels to build.
wp.set_module_options({"enable_backward": False})

ARMIJO = wp.constant(wp.float64(1.0e-4))  # sufficient decrease: E(x + a p) <= E(x) + 1e-4 a g . p


@wp.func
def trial_energy(
    energy: wp.float64,
    contact_at_x: wp.float64,
    contact_at_trial: wp.float64,
    force_dot_p: wp.float64,
    half_pkp: wp.float64,
    a: wp.float64,
):
    """E(x + a p) [N mm]: the non-contact part U(x) = E(x) - its contact energy, in closed form
    along p, plus the contact energy at the trial."""
    base = energy - contact_at_x
    return base - a * force_dot_p + a * a * half_pkp + contact_at_trial


@wp.func
def meets_armijo(e: wp.float64, residual_squared: wp.float64, energy: wp.float64, a: wp.float64, slope: wp.float64):
    """Trial a's energy ``e`` [N mm] makes a sufficient decrease from ``energy`` along ``slope``
    (min(g . p, 0)), and the trial is finite (its energy and its squared residual [N^2])."""
    return wp.isfinite(e) and wp.isfinite(residual_squared) and e <= energy + ARMIJO * a * slope


@wp.kernel
def trial_contact_kernel(
    # Model:
    grids: wp.array(dtype=SkinGrid),
    design_face: wp.array(dtype=wp.int32),
    fixed: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=wp.float64),
    max_dist: wp.float64,
    steps: wp.array(dtype=wp.float64),
    first: int,
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    p: wp.array2d(dtype=wp.vec3d),
    force: wp.array2d(dtype=wp.vec3d),
    minus_kp: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    contact_energy_out: wp.array2d(dtype=wp.float64),
    residual_out: wp.array2d(dtype=wp.float64),
):
    """At x + a_k p for the trials k = first, first + 1, ... (the launch's second dimension): add
    the contact energy w min(phi, 0)^2 [N mm] and the squared out-of-balance force
    |f + a_k (-K p) - 2 w min(phi, 0) grad phi|^2 [N^2] of every free node (outputs zeroed)."""
    d, j, i = wp.tid()
    k = first + j
    if fixed[i] != 0:
        return
    a = steps[k]
    phi, normal = grid_distance(grids[design_face[d]], x[d, i] + a * p[d, i], max_dist)
    contact = wp.vec3d()
    if phi < ZERO:
        w = weights[d, i]
        wp.atomic_add(contact_energy_out, d, k, w * phi * phi)
        contact = (wp.float64(2.0) * w * phi) * normal
    g = contact - (force[d, i] + a * minus_kp[d, i])
    wp.atomic_add(residual_out, d, k, wp.dot(g, g))


@wp.kernel
def select_trial_kernel(
    # Inputs:
    steps: wp.array(dtype=wp.float64),
    energy: wp.array(dtype=wp.float64),
    force_dot_p: wp.array(dtype=wp.float64),
    half_pkp: wp.array(dtype=wp.float64),
    contact_energy: wp.array2d(dtype=wp.float64),
    residual_squared: wp.array2d(dtype=wp.float64),
    residual: wp.array(dtype=wp.float64),
    slope: wp.array(dtype=wp.float64),
    active: wp.array(dtype=wp.int32),
    # Outputs:
    step_out: wp.array(dtype=wp.float64),
):
    """Per design the largest trial step (steps[1] > steps[2] > ...) that meets Armijo's condition
    on the energy; where none does, the largest that lowers the residual norm; else 0 (and 0 for
    a design that is not active).  ``energy`` is E(x) [N mm], ``slope`` min(g . p, 0) [N mm]."""
    d = wp.tid()
    chosen = wp.float64(0.0)
    if active[d] != 0:
        armijo = wp.float64(0.0)
        lower = wp.float64(0.0)
        for k in range(1, steps.shape[0]):
            a = steps[k]
            e = trial_energy(energy[d], contact_energy[d, 0], contact_energy[d, k], force_dot_p[d], half_pkp[d], a)
            r = wp.sqrt(residual_squared[d, k])
            finite = wp.isfinite(e) and wp.isfinite(r)
            if armijo == ZERO and meets_armijo(e, residual_squared[d, k], energy[d], a, slope[d]):
                armijo = a
            if lower == ZERO and finite and r < residual[d]:
                lower = a
        chosen = wp.where(armijo > ZERO, armijo, lower)
    step_out[d] = chosen


@wp.kernel
def more_trials_kernel(
    # Inputs:
    steps: wp.array(dtype=wp.float64),
    evaluated: int,
    energy: wp.array(dtype=wp.float64),
    force_dot_p: wp.array(dtype=wp.float64),
    half_pkp: wp.array(dtype=wp.float64),
    contact_energy: wp.array2d(dtype=wp.float64),
    residual_squared: wp.array2d(dtype=wp.float64),
    slope: wp.array(dtype=wp.float64),
    active: wp.array(dtype=wp.int32),
    # Outputs:
    more_out: wp.array(dtype=wp.int32),
):
    """more_out[0] = 1 where an active design has no trial among the first ``evaluated`` slots
    that meets Armijo's condition (:func:`meets_armijo`, as :func:`select_trial_kernel` tests it):
    only then can its choice depend on the trials after them (``more_out`` zeroed)."""
    d = wp.tid()
    if active[d] == 0:
        return
    for k in range(1, evaluated):
        a = steps[k]
        e = trial_energy(energy[d], contact_energy[d, 0], contact_energy[d, k], force_dot_p[d], half_pkp[d], a)
        if meets_armijo(e, residual_squared[d, k], energy[d], a, slope[d]):
            return
    more_out[0] = 1


@wp.kernel
def trial_energy_kernel(
    # Inputs:
    steps: wp.array(dtype=wp.float64),
    energy: wp.array(dtype=wp.float64),
    force_dot_p: wp.array(dtype=wp.float64),
    half_pkp: wp.array(dtype=wp.float64),
    contact_energy: wp.array2d(dtype=wp.float64),
    # Outputs:
    table_out: wp.array2d(dtype=wp.float64),
):
    """E(x + a_k p) [N mm] of every trial k (slot 0: E(x) itself), in closed form for the
    non-contact part and from ``contact_energy`` (D, T) for the contact (the fixed-iteration
    solve's table of trial energies)."""
    d, k = wp.tid()
    if k == 0:
        table_out[d, k] = energy[d]
    else:
        table_out[d, k] = trial_energy(
            energy[d], contact_energy[d, 0], contact_energy[d, k], force_dot_p[d], half_pkp[d], steps[k]
        )
