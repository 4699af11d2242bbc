"""Warp kernels of the seal objective (an optional design objective beyond the paper).

Per profile j of the contact surface (row j of the surface grid, columns i >= 1): the seal
strength of each node, its squared contact pressure over the squared seal pressure minus its
distance to the skin in units of g, r_ij = (|f_ij| / A_ij)^2 / p^2 - phi_ij / g (smooth where a
node leaves contact, unlike |f| / A; the distance term is what moves a profile that does not
touch, whose pressures are all zero), its smooth maximum R_j = m_j + log(sum_i exp(beta (r_ij -
m_j))) / beta (m_j = max_i r_ij, a constant shift: the value and derivative do not depend on
it), and the seal deficit of the profile softplus(kappa (1 + margin - R_j)) / kappa: about 0
where the peak contact pressure exceeds the seal pressure by the margin, about 1 + margin - R_j
where it does not.  The design's deficit is the mean over the profiles.  The strap force the
equilibrium needs is the connector nodes' force along the mask axis plus p A_conn.
"""

import warp as wp


@wp.func
def strength(force: wp.vec3d, area: wp.float64, phi: wp.float64, target2: wp.float64, gap_scale: wp.float64):
    r = -phi / gap_scale
    if area > wp.float64(0.0):
        r += wp.dot(force, force) / (area * area * target2)
    return r


@wp.kernel
def profile_peak_kernel(
    # Model:
    surface_grid: wp.array2d(dtype=wp.int32),
    target2: wp.float64,
    gap_scale: wp.float64,
    # Inputs:
    force: wp.array2d(dtype=wp.vec3d),
    area: wp.array2d(dtype=wp.float64),
    phi: wp.array2d(dtype=wp.float64),
    # Outputs:
    peak_out: wp.array2d(dtype=wp.float64),
):
    """m_j = max_i r_ij per design and profile (``peak_out`` zeroed; a shift, not differentiated)."""
    d, j, i = wp.tid()
    if i == 0:
        return
    node = surface_grid[j, i]
    wp.atomic_max(peak_out, d, j, strength(force[d, node], area[d, node], phi[d, node], target2, gap_scale))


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
    """sum_i exp(beta (r_ij - m_j)) per design and profile (``sum_out`` zeroed)."""
    d, j, i = wp.tid()
    if i == 0:
        return
    node = surface_grid[j, i]
    r = strength(force[d, node], area[d, node], phi[d, node], target2, gap_scale)
    wp.atomic_add(sum_out, d, j, wp.exp(beta * (r - peak[d, j])))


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
