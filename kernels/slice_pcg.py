"""Warp kernels of the slice preconditioner: the exact inverse of each t-slice's block of K + C.

A slice is the whole cross-section of the swept shell at one sample t_j: its free nodes (every
u_i but the fixed connector row, every h_k), P nodes and B = 3P unknowns.  Nearly
incompressible silicone couples those unknowns strongly (across the thin wall and along the
profile), which a 3x3 block-Jacobi preconditioner cannot see: inverting each slice's B x B
block exactly cuts the PCG iterations three to four-fold (``docs/benchmarks.md``).

Blocks are (D, S, B, B) float64 arrays [N/mm] (inverses [mm/N]) over designs and slices;
``slice_nodes`` (S, P) names the node of every slot, ``node_slot`` (N,) the slot of every node
(-1 for a fixed node) and ``node_slice`` (N,) its slice.
"""

import warp as wp

from .elastic import lame, shape_gradients, tet_nodes


@wp.func
def _gradient(g0: wp.vec3d, g1: wp.vec3d, g2: wp.vec3d, g3: wp.vec3d, a: int):
    if a == 0:
        return g0
    if a == 1:
        return g1
    if a == 2:
        return g2
    return g3


@wp.kernel
def slice_stiffness_kernel(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    node_slice: wp.array(dtype=wp.int32),
    node_slot: wp.array(dtype=wp.int32),
    # Outputs:
    block_out: wp.array4d(dtype=wp.float64),
):
    """Accumulate K_ab = V (lam g_a g_b^T + mu (g_a . g_b) I + mu g_b g_a^T) [N/mm] of every pair
    of free nodes of a tet in one slice into that slice's block (``block_out`` zeroed)."""
    d, e = wp.tid()
    t = tet_nodes(tets, e)
    g0, g1, g2, g3 = shape_gradients(inv_dm[d, e])
    mu, lam = lame(young, poisson)
    vol = volume[d, e]
    for a in range(4):
        sa = node_slot[t[a]]
        if sa >= 0:
            ga = _gradient(g0, g1, g2, g3, a)
            for b in range(4):
                sb = node_slot[t[b]]
                if sb >= 0 and node_slice[t[b]] == node_slice[t[a]]:
                    gb = _gradient(g0, g1, g2, g3, b)
                    k = vol * (
                        lam * wp.outer(ga, gb)
                        + mu * wp.dot(ga, gb) * wp.identity(n=3, dtype=wp.float64)
                        + mu * wp.outer(gb, ga)
                    )
                    s = node_slice[t[a]]
                    for r in range(3):
                        for c in range(3):
                            wp.atomic_add(block_out, d, s, 3 * sa + r, 3 * sb + c, k[r, c])


@wp.kernel
def slice_factor_kernel(
    # Inputs:
    stiffness: wp.array4d(dtype=wp.float64),
    contact_block: wp.array2d(dtype=wp.mat33d),
    slice_nodes: wp.array2d(dtype=wp.int32),
    # Outputs:
    factor_out: wp.array4d(dtype=wp.float64),
):
    """The Cholesky factor L (lower triangle) of each slice's K + C block, C the contact blocks."""
    d, s = wp.tid()
    n = factor_out.shape[2]
    for r in range(n):
        for c in range(r + 1):
            factor_out[d, s, r, c] = stiffness[d, s, r, c]
    for a in range(slice_nodes.shape[1]):
        cb = contact_block[d, slice_nodes[s, a]]
        for r in range(3):
            for c in range(r + 1):
                factor_out[d, s, 3 * a + r, 3 * a + c] += cb[r, c]
    for j in range(n):
        diag = factor_out[d, s, j, j]
        for k in range(j):
            diag -= factor_out[d, s, j, k] * factor_out[d, s, j, k]
        ljj = wp.sqrt(diag)  # NaN for a block that is not positive definite: the solve reports it
        factor_out[d, s, j, j] = ljj
        for r in range(j + 1, n):
            v = factor_out[d, s, r, j]
            for k in range(j):
                v -= factor_out[d, s, r, k] * factor_out[d, s, j, k]
            factor_out[d, s, r, j] = v / ljj


@wp.kernel
def slice_inverse_kernel(
    # Inputs:
    factor: wp.array4d(dtype=wp.float64),
    # Outputs:
    inverse_out: wp.array4d(dtype=wp.float64),
):
    """Column j of (L L^T)^-1 from the factor: forward then backward substitution of e_j."""
    d, s, j = wp.tid()
    n = factor.shape[2]
    for r in range(n):  # L y = e_j, y stored in column j
        v = wp.float64(0.0)
        if r == j:
            v = wp.float64(1.0)
        for k in range(j, r):
            v -= factor[d, s, r, k] * inverse_out[d, s, k, j]
        inverse_out[d, s, r, j] = wp.where(r < j, wp.float64(0.0), v / factor[d, s, r, r])
    for rr in range(n):  # L^T x = y
        r = n - 1 - rr
        v = inverse_out[d, s, r, j]
        for k in range(r + 1, n):
            v -= factor[d, s, k, r] * inverse_out[d, s, k, j]
        inverse_out[d, s, r, j] = v / factor[d, s, r, r]


@wp.kernel
def slice_precondition_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    inverse_block: wp.array4d(dtype=wp.float64),
    slice_nodes: wp.array2d(dtype=wp.int32),
    r: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    z_out: wp.array2d(dtype=wp.vec3d),
    rz_out: wp.array(dtype=wp.float64),
):
    """z = M^-1 r slice by slice and rz_out[d] += r . z (``rz_out`` zeroed; fixed nodes untouched),
    for the designs with ``running[d] != 0``."""
    d, s, a = wp.tid()
    if running[d] == 0:
        return
    z = wp.vec3d()
    for k in range(slice_nodes.shape[1]):
        rk = r[d, slice_nodes[s, k]]
        for c in range(3):
            row = 3 * a + c
            z[c] += (
                inverse_block[d, s, row, 3 * k] * rk[0]
                + inverse_block[d, s, row, 3 * k + 1] * rk[1]
                + inverse_block[d, s, row, 3 * k + 2] * rk[2]
            )
    i = slice_nodes[s, a]
    z_out[d, i] = z
    wp.atomic_add(rz_out, d, wp.dot(r[d, i], z))
