"""Warp kernels of the seal objective (an optional design objective beyond the paper).

Per profile j of the contact surface (row j of the surface grid, columns i >= 1): the seal
strength of each node, its squared contact pressure over the squared seal pressure minus its
distance to the skin in units of g, r_ij = (|f_ij| / A_ij)^2 / p^2 - phi_ij / g (smooth where a
node leaves contact, unlike |f| / A; the distance term is what moves a profile that does not
touch, whose pressures are all zero).  A seal needs a sealed band on every profile and the
bands of neighbours to join, so the pair (j, j + 1) is scored at once: q_ij = softmin(r_ij,
r_i(j+1)) = -log(exp(-beta r_ij) + exp(-beta r_i(j+1))) / beta, strong only where both
neighbours are, its smooth maximum over the profile R_j = m_j + log(sum_i exp(beta (q_ij -
m_j))) / beta (m_j = max_i q_ij, a constant shift: the value and derivative do not depend on it),
and the pair's seal deficit softplus(kappa (1 + margin - R_j)) / kappa: about 0 where both
neighbours' contact pressure exceeds the seal pressure by the margin at a common u, about
1 + margin - R_j where it does not.  The design's deficit is the mean over the pairs.  The strap force the
equilibrium needs is the connector nodes' force along the mask axis plus p A_conn.

The held frame force (:mod:`warpmask.design.held_force`) reads the same connector force R and
adds w (R / R0 - 1)^2 with R0 the initial design's.
"""

import warp as wp


@wp.func
def strength(force: wp.vec3d, area: wp.float64, phi: wp.float64, target2: wp.float64, gap_scale: wp.float64):
    r = -phi / gap_scale
    if area > wp.float64(0.0):
        r += wp.dot(force, force) / (area * area * target2)
    return r


@wp.func
def pair_strength(
    surface_grid: wp.array2d(dtype=wp.int32),
    force: wp.array2d(dtype=wp.vec3d),
    area: wp.array2d(dtype=wp.float64),
    phi: wp.array2d(dtype=wp.float64),
    d: int,
    j: int,
    i: int,
    target2: wp.float64,
    gap_scale: wp.float64,
    beta: wp.float64,
):
    """q_ij: the smooth minimum of node i's strength on profile j and on profile j + 1."""
    a_node = surface_grid[j, i]
    b_node = surface_grid[(j + 1) % surface_grid.shape[0], i]
    a = strength(force[d, a_node], area[d, a_node], phi[d, a_node], target2, gap_scale)
    b = strength(force[d, b_node], area[d, b_node], phi[d, b_node], target2, gap_scale)
    low = wp.min(a, b)  # the shift keeps the exponentials <= 1; the value is the same either way
    return low - wp.log(wp.exp(-beta * (a - low)) + wp.exp(-beta * (b - low))) / beta


@wp.kernel
def profile_peak_kernel(
    # Model:
    surface_grid: wp.array2d(dtype=wp.int32),
    target2: wp.float64,
    gap_scale: wp.float64,
    beta: wp.float64,
    # Inputs:
    force: wp.array2d(dtype=wp.vec3d),
    area: wp.array2d(dtype=wp.float64),
    phi: wp.array2d(dtype=wp.float64),
    # Outputs:
    peak_out: wp.array2d(dtype=wp.float64),
):
    """m_j = max_i q_ij per design and profile pair (``peak_out`` zeroed; a shift, not differentiated)."""
    d, j, i = wp.tid()
    if i == 0:
        return
    wp.atomic_max(peak_out, d, j, pair_strength(surface_grid, force, area, phi, d, j, i, target2, gap_scale, beta))


@wp.kernel
def profile_softmax_sum_kernel(
    # Model:
    surface_grid: wp.array2d(dtype=wp.int32),
    target2: wp.float64,
    gap_scale: wp.float64,
    beta: wp.float64,
    peak: wp.array2d(dtype=wp.float64),
    # Inputs:
    force: wp.array2d(dtype=wp.vec3d),
    area: wp.array2d(dtype=wp.float64),
    phi: wp.array2d(dtype=wp.float64),
    # Outputs:
    sum_out: wp.array2d(dtype=wp.float64),
):
    """sum_i exp(beta (q_ij - m_j)) per design and profile pair (``sum_out`` zeroed)."""
    d, j, i = wp.tid()
    if i == 0:
        return
    q = pair_strength(surface_grid, force, area, phi, d, j, i, target2, gap_scale, beta)
    wp.atomic_add(sum_out, d, j, wp.exp(beta * (q - peak[d, j])))


@wp.kernel
def seal_deficit_kernel(
    # Model:
    beta: wp.float64,
    kappa: wp.float64,
    margin: wp.float64,
    profile_count: int,
    peak: wp.array2d(dtype=wp.float64),
    # Inputs:
    softmax_sum: wp.array2d(dtype=wp.float64),
    # Outputs:
    deficit_out: wp.array(dtype=wp.float64),
):
    """deficit[d] += softplus(kappa (1 + margin - R_j)) / (kappa n_t) (``deficit_out`` zeroed)."""
    d, j = wp.tid()
    smooth_peak = peak[d, j] + wp.log(softmax_sum[d, j]) / beta
    z = kappa * (wp.float64(1.0) + margin - smooth_peak)
    softplus = z
    if z < wp.float64(30.0):
        softplus = wp.log(wp.float64(1.0) + wp.exp(z))
    wp.atomic_add(deficit_out, d, softplus / (kappa * wp.float64(profile_count)))


@wp.kernel
def frame_force_kernel(
    # Model:
    fixed: wp.array(dtype=wp.int32),
    axis: wp.array(dtype=wp.vec3d),
    # Inputs:
    force: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    reaction_out: wp.array(dtype=wp.float64),
):
    """reaction[d] += the connector nodes' forces along the mask axis [N] (``reaction_out`` zeroed)."""
    d, i = wp.tid()
    if fixed[i] != 0:
        wp.atomic_add(reaction_out, d, wp.dot(force[d, i], axis[d]))


@wp.kernel
def seal_objective_kernel(
    # Model:
    strap_weight: wp.float64,
    seal_weight: wp.float64,
    opening_force: wp.array(dtype=wp.float64),
    strap_scale: wp.array(dtype=wp.float64),
    # Inputs:
    reaction: wp.array(dtype=wp.float64),
    deficit: wp.array(dtype=wp.float64),
    # Outputs:
    strap_out: wp.array(dtype=wp.float64),
    objective_out: wp.array(dtype=wp.float64),
):
    """strap = R + p A_conn [N]; objective[d] += w_strap strap / s + w_seal deficit."""
    d = wp.tid()
    strap = reaction[d] + opening_force[d]
    strap_out[d] = strap
    wp.atomic_add(objective_out, d, strap_weight * strap / strap_scale[d] + seal_weight * deficit[d])


@wp.kernel
def held_force_kernel(
    # Model:
    weight: wp.float64,
    initial: wp.array(dtype=wp.float64),
    # Inputs:
    reaction: wp.array(dtype=wp.float64),
    # Outputs:
    objective_out: wp.array(dtype=wp.float64),
):
    """objective[d] += w (R / R0 - 1)^2: the frame force held at the initial design's R0 [N]."""
    d = wp.tid()
    change = reaction[d] / initial[d] - wp.float64(1.0)
    wp.atomic_add(objective_out, d, weight * change * change)
