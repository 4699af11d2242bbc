"""Warp kernels of the leakage and comfort measures (paper Eq. 10-13), batched over designs.

On the contact surface (layer k = 0, profile rows j = 0..n_t-1, columns i = 1..n_u-1; the
connector column i = 0 is fixed and left out): f_ij = -dU/dx [N] the elastic nodal force,
A_ij one third of the deformed 1-ring triangle area [mm^2], s_ij = tanh(k |f_ij|^2) the smooth
contact indicator (k [1/N^2]).  Per profile: F_j = sum_i |f_ij|^2 [N^2], S_j = sum_i A_ij s_ij
[mm^2].  V_force = var_j F_j, V_contact = var_j S_j (population variances), E_leak = lambda
V_force + V_contact, E_comf = sum_j F_j / (sum_j S_j)^2 [N^2/mm^4 = MPa^2].
"""

import warp as wp


@wp.kernel
def vertex_area_kernel(
    # Model:
    triangles: wp.array2d(dtype=wp.int32),
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    area_out: wp.array2d(dtype=wp.float64),
):
    """Add one third of each triangle's area [mm^2] to its three nodes."""
    d, t = wp.tid()
    a = triangles[t, 0]
    b = triangles[t, 1]
    c = triangles[t, 2]
    third = wp.length(wp.cross(x[d, b] - x[d, a], x[d, c] - x[d, a])) / wp.float64(6.0)
    wp.atomic_add(area_out, d, a, third)
    wp.atomic_add(area_out, d, b, third)
    wp.atomic_add(area_out, d, c, third)


@wp.kernel
def profile_sums_kernel(
    # Model:
    surface_grid: wp.array2d(dtype=wp.int32),
    sharpness: wp.float64,
    # Inputs:
    force: wp.array2d(dtype=wp.vec3d),
    area: wp.array2d(dtype=wp.float64),
    # Outputs:
    force_sum_out: wp.array2d(dtype=wp.float64),
    area_sum_out: wp.array2d(dtype=wp.float64),
    pressure_out: wp.array2d(dtype=wp.float64),
):
    """F_j and S_j per profile j, and the contact pressure |f| / A [MPa] per surface node (the
    connector column's force is the mount's reaction, not contact: its pressure stays 0)."""
    d, j, i = wp.tid()
    if i == 0:
        return
    node = surface_grid[j, i]
    f2 = wp.dot(force[d, node], force[d, node])
    a = area[d, node]
    if a > wp.float64(0.0):
        pressure_out[d, node] = wp.sqrt(f2) / a
    wp.atomic_add(force_sum_out, d, j, f2)
    wp.atomic_add(area_sum_out, d, j, a * wp.tanh(sharpness * f2))


@wp.kernel
def profile_moments_kernel(
    # Inputs:
    force_sum: wp.array2d(dtype=wp.float64),
    area_sum: wp.array2d(dtype=wp.float64),
    # Outputs:
    moments_out: wp.array2d(dtype=wp.float64),
):
    """moments[d] += (F_j, F_j^2, S_j, S_j^2) over the profiles j (``moments_out`` zeroed)."""
    d, j = wp.tid()
    f = force_sum[d, j]
    a = area_sum[d, j]
    wp.atomic_add(moments_out, d, 0, f)
    wp.atomic_add(moments_out, d, 1, f * f)
    wp.atomic_add(moments_out, d, 2, a)
    wp.atomic_add(moments_out, d, 3, a * a)


@wp.kernel
def leakage_comfort_kernel(
    # Model:
    leak_weight: wp.float64,
    profile_count: int,
    # Inputs:
    moments: wp.array2d(dtype=wp.float64),
    # Outputs:
    v_force_out: wp.array(dtype=wp.float64),
    v_contact_out: wp.array(dtype=wp.float64),
    leak_out: wp.array(dtype=wp.float64),
    comfort_out: wp.array(dtype=wp.float64),
):
    """V_force, V_contact, E_leak and E_comf per design (E_comf = 0 where nothing touches).

    From the moments of :func:`profile_moments_kernel` (no loops, so the kernel's adjoint on a
    ``wp.Tape`` is exact): var = E[F^2] - E[F]^2, in float64 (F_j are O(1..100) N^2).
    """
    d = wp.tid()
    inv_n = wp.float64(1.0) / wp.float64(profile_count)
    fm = moments[d, 0] * inv_n
    am = moments[d, 2] * inv_n
    vf = moments[d, 1] * inv_n - fm * fm
    va = moments[d, 3] * inv_n - am * am
    v_force_out[d] = vf
    v_contact_out[d] = va
    leak_out[d] = leak_weight * vf + va
    a_total = moments[d, 2]
    if a_total > wp.float64(0.0):
        comfort_out[d] = moments[d, 0] / (a_total * a_total)
    else:
        comfort_out[d] = wp.float64(0.0)
