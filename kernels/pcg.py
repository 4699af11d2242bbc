"""Warp kernels of a batched, block-Jacobi preconditioned conjugate gradient (matrix-free).

Every kernel works on arrays with a leading design axis and per-design scalars in (D,) arrays,
so a whole solve runs without reading anything back to the host (float64 throughout): it can be recorded on a
``wp.Tape`` and captured in a CUDA graph.  Fixed nodes are masked (their entries stay zero).
"""

import warp as wp

# A PCG solve freezes (alpha = beta = 0) once r.z is below CONVERGED of its own start (the
# residual cut 1e8-fold) or below SOLVED of the scale of the whole solve (a converged Newton
# step): past that the ratios are round-off, and so would their derivatives be on a tape.
CONVERGED = wp.constant(wp.float64(1.0e-16))
SOLVED = wp.constant(wp.float64(1.0e-20))


@wp.func
def active(rz: wp.float64, rz0: wp.float64, scale: wp.float64):
    return rz > CONVERGED * rz0 and rz > SOLVED * scale


@wp.func
def cg_alpha(rz: wp.float64, php: wp.float64, rz0: wp.float64, scale: wp.float64):
    """The step length alpha = (r.z) / (p.Hp) of a PCG iteration; 0 once converged."""
    alpha = wp.float64(0.0)
    if php > wp.float64(0.0) and active(rz, rz0, scale):
        alpha = rz / php
    return alpha


@wp.func
def apply_hessian(fixed: wp.int32, contact_block: wp.mat33d, p: wp.vec3d, minus_kp: wp.vec3d):
    """One node's row of (K + C) p from -K p and its contact block (zero on a fixed node)."""
    if fixed != 0:
        return wp.vec3d()
    return contact_block @ p - minus_kp


@wp.kernel
def dot_kernel(
    # Inputs:
    a: wp.array2d(dtype=wp.vec3d),
    b: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array(dtype=wp.float64),
):
    """out[d] += sum_i a[d, i] . b[d, i]  (``out`` zeroed by the caller)."""
    d, i = wp.tid()
    wp.atomic_add(out, d, wp.dot(a[d, i], b[d, i]))


@wp.kernel
def hessian_apply_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    # Inputs:
    p: wp.array2d(dtype=wp.vec3d),
    minus_kp: wp.array2d(dtype=wp.vec3d),
    contact_block: wp.array2d(dtype=wp.mat33d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """(K + C) p from -K p (the elastic force kernel applied to p) and the contact blocks C."""
    d, i = wp.tid()
    out[d, i] = apply_hessian(fixed[i], contact_block[d, i], p[d, i], minus_kp[d, i])


@wp.kernel
def invert_blocks_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    # Inputs:
    elastic_block: wp.array2d(dtype=wp.mat33d),
    contact_block: wp.array2d(dtype=wp.mat33d),
    # Outputs:
    inverse_out: wp.array2d(dtype=wp.mat33d),
):
    """Inverse of each node's diagonal block of K + C (zero on fixed nodes)."""
    d, i = wp.tid()
    if fixed[i] != 0:
        inverse_out[d, i] = wp.mat33d()
    else:
        inverse_out[d, i] = wp.inverse(elastic_block[d, i] + contact_block[d, i])


@wp.kernel
def precondition_kernel(
    # Inputs:
    inverse_block: wp.array2d(dtype=wp.mat33d),
    r: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    z_out: wp.array2d(dtype=wp.vec3d),
):
    """z = M^-1 r with the block-Jacobi preconditioner."""
    d, i = wp.tid()
    z_out[d, i] = inverse_block[d, i] @ r[d, i]


@wp.kernel
def cg_step_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    x: wp.array2d(dtype=wp.vec3d),
    r: wp.array2d(dtype=wp.vec3d),
    p: wp.array2d(dtype=wp.vec3d),
    hp: wp.array2d(dtype=wp.vec3d),
    rz: wp.array(dtype=wp.float64),
    php: wp.array(dtype=wp.float64),
    rz0: wp.array(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
    # Outputs:
    x_out: wp.array2d(dtype=wp.vec3d),
    r_out: wp.array2d(dtype=wp.vec3d),
):
    """x += alpha p, r -= alpha H p with alpha = (r.z) / (p.Hp); alpha = 0 once converged
    (designs with ``running[d] == 0`` are left as they are)."""
    d, i = wp.tid()
    if running[d] == 0:
        return
    alpha = cg_alpha(rz[d], php[d], rz0[d], scale[d])
    x_out[d, i] = x[d, i] + alpha * p[d, i]
    r_out[d, i] = r[d, i] - alpha * hp[d, i]


@wp.kernel
def cg_direction_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    z: wp.array2d(dtype=wp.vec3d),
    p: wp.array2d(dtype=wp.vec3d),
    rz_new: wp.array(dtype=wp.float64),
    rz_old: wp.array(dtype=wp.float64),
    rz0: wp.array(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
    # Outputs:
    p_out: wp.array2d(dtype=wp.vec3d),
):
    """p = z + beta p with beta = rz_new / rz_old (0 once converged, see ``cg_step_kernel``;
    designs with ``running[d] == 0`` are left as they are)."""
    d, i = wp.tid()
    if running[d] == 0:
        return
    beta = wp.float64(0.0)
    if active(rz_old[d], rz0[d], scale[d]):
        beta = rz_new[d] / rz_old[d]
    p_out[d, i] = z[d, i] + beta * p[d, i]


@wp.kernel
def negate_masked_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    # Inputs:
    g: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """out = -g on free nodes, 0 on fixed nodes."""
    d, i = wp.tid()
    if fixed[i] != 0:
        out[d, i] = wp.vec3d()
    else:
        out[d, i] = -g[d, i]


@wp.kernel
def axpy_kernel(
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    p: wp.array2d(dtype=wp.vec3d),
    step: wp.array(dtype=wp.float64),
    # Outputs:
    x_out: wp.array2d(dtype=wp.vec3d),
):
    """x_out = x + step[d] p; a zero step copies x (so a non-finite p never reaches x)."""
    d, i = wp.tid()
    if step[d] == wp.float64(0.0):
        x_out[d, i] = x[d, i]
    else:
        x_out[d, i] = x[d, i] + step[d] * p[d, i]


@wp.kernel
def store_energy_kernel(
    # Inputs:
    energy: wp.array(dtype=wp.float64),
    slot: int,
    # Outputs:
    table_out: wp.array2d(dtype=wp.float64),
):
    """table_out[d, slot] = energy[d] (energies of the trial steps of a line search)."""
    d = wp.tid()
    table_out[d, slot] = energy[d]


@wp.kernel
def select_step_kernel(
    # Inputs:
    table: wp.array2d(dtype=wp.float64),
    steps: wp.array(dtype=wp.float64),
    # Outputs:
    step_out: wp.array(dtype=wp.float64),
):
    """The largest trial step whose energy is the least up to round-off (slot 0: step 0, no move).

    Near the solution every trial's energy agrees to round-off; taking the largest of them (a
    full Newton step) rather than an arbitrary one keeps the iteration, and its derivative on a
    tape, that of Newton's method.
    """
    d = wp.tid()
    best = int(0)
    for k in range(1, table.shape[1]):
        if table[d, k] < table[d, best]:
            best = k
    tie = wp.float64(1.0e-12) * wp.abs(table[d, best])
    chosen = best
    for k in range(table.shape[1] - 1, 0, -1):
        if table[d, k] <= table[d, best] + tie:
            chosen = k
    step_out[d] = steps[chosen]


@wp.kernel
def difference_kernel(
    # Inputs:
    a: wp.array2d(dtype=wp.vec3d),
    b: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """out = a - b (displacements from positions and rest positions)."""
    d, i = wp.tid()
    out[d, i] = a[d, i] - b[d, i]


@wp.kernel
def balance_kernel(
    # Inputs:
    elastic_force: wp.array2d(dtype=wp.vec3d),
    contact_gradient: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """The energy gradient g = grad C - f_elastic [N] (zero at equilibrium on the free nodes)."""
    d, i = wp.tid()
    out[d, i] = contact_gradient[d, i] - elastic_force[d, i]


@wp.kernel
def pin_fixed_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    rest: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """Positions with the fixed nodes at their rest positions (which move with the design)."""
    d, i = wp.tid()
    if fixed[i] != 0:
        out[d, i] = rest[d, i]
    else:
        out[d, i] = x[d, i]


@wp.kernel
def negate_kernel(
    # Inputs:
    a: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """out = -a."""
    d, i = wp.tid()
    out[d, i] = -a[d, i]


@wp.kernel
def apply_dot_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    # Inputs:
    running: wp.array(dtype=wp.int32),
    p: wp.array2d(dtype=wp.vec3d),
    minus_kp: wp.array2d(dtype=wp.vec3d),
    contact_block: wp.array2d(dtype=wp.mat33d),
    # Outputs:
    hp_out: wp.array2d(dtype=wp.vec3d),
    php_out: wp.array(dtype=wp.float64),
):
    """hp = (K + C) p as ``hessian_apply_kernel`` and php[d] += p . hp (``php_out`` zeroed), for
    the designs with ``running[d] != 0``."""
    d, i = wp.tid()
    if running[d] == 0:
        return
    hp = apply_hessian(fixed[i], contact_block[d, i], p[d, i], minus_kp[d, i])
    hp_out[d, i] = hp
    wp.atomic_add(php_out, d, wp.dot(p[d, i], hp))


@wp.kernel
def step_precondition_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    p: wp.array2d(dtype=wp.vec3d),
    hp: wp.array2d(dtype=wp.vec3d),
    rz: wp.array(dtype=wp.float64),
    php: wp.array(dtype=wp.float64),
    rz0: wp.array(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
    inverse_block: wp.array2d(dtype=wp.mat33d),
    # Inputs and outputs (updated in place):
    x: wp.array2d(dtype=wp.vec3d),
    r: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    z_out: wp.array2d(dtype=wp.vec3d),
    rz_out: wp.array(dtype=wp.float64),
):
    """``cg_step_kernel`` in place, then z = M^-1 r and rz_out[d] += r . z (``rz_out`` zeroed),
    for the designs with ``running[d] != 0``."""
    d, i = wp.tid()
    if running[d] == 0:
        return
    alpha = cg_alpha(rz[d], php[d], rz0[d], scale[d])
    x[d, i] = x[d, i] + alpha * p[d, i]
    r_new = r[d, i] - alpha * hp[d, i]
    r[d, i] = r_new
    z = inverse_block[d, i] @ r_new
    z_out[d, i] = z
    wp.atomic_add(rz_out, d, wp.dot(r_new, z))


@wp.kernel
def mask_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    # Outputs:
    z_out: wp.array2d(dtype=wp.vec3d),
    rz_out: wp.array(dtype=wp.float64),
):
    """z = 0 and r.z = 0 for the designs with ``running[d] == 0`` (left out of a PCG solve)."""
    d, i = wp.tid()
    if running[d] == 0:
        z_out[d, i] = wp.vec3d()
        if i == 0:
            rz_out[d] = wp.float64(0.0)


@wp.kernel
def select_kernel(
    # Inputs:
    take_a: wp.array(dtype=wp.int32),
    a: wp.array2d(dtype=wp.vec3d),
    b: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """out[d] = a[d] where take_a[d] != 0, else b[d] (per design)."""
    d, i = wp.tid()
    if take_a[d] != 0:
        out[d, i] = a[d, i]
    else:
        out[d, i] = b[d, i]


@wp.func
def add_residual_parts(
    fixed: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.vec3d),
    phi: wp.array2d(dtype=wp.float64),
    force: wp.array2d(dtype=wp.vec3d),
    d: int,
    i: int,
    parts_out: wp.array2d(dtype=wp.float64),
):
    """Node i's share of design d's squared residual parts, added into columns 0-2 of
    ``parts_out``: |g|^2 over the free nodes [N^2], |2 w min(phi, 0)|^2 (the contact forces) over
    the free nodes, |f|^2 over the fixed nodes (their reactions)."""
    if fixed[i] != 0:
        wp.atomic_add(parts_out, d, 2, wp.dot(force[d, i], force[d, i]))
    else:
        wp.atomic_add(parts_out, d, 0, wp.dot(g[d, i], g[d, i]))
        c = wp.float64(2.0) * weights[d, i] * wp.min(phi[d, i], wp.float64(0.0))
        wp.atomic_add(parts_out, d, 1, c * c)


@wp.kernel
def residual_parts_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=wp.float64),
    # Inputs:
    g: wp.array2d(dtype=wp.vec3d),
    phi: wp.array2d(dtype=wp.float64),
    force: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    parts_out: wp.array2d(dtype=wp.float64),
):
    """Add per design the squares of the relative residual's parts into ``parts_out`` (D, 3)
    (zeroed): :func:`add_residual_parts`."""
    d, i = wp.tid()
    add_residual_parts(fixed, weights, g, phi, force, d, i, parts_out)
