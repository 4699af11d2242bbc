"""The band of the Neo-Hookean projected Hessian H+(x) of a swept shell (``kernels/band_solve.py``
lays the band out; ``kernels/neohookean.py`` projects the stress derivative).

A module of its own so that the linear material, the default, never builds it: its Newton step's
matrix is the band's stiffness K alone.  Never on a tape (the Newton step's matrix only): no
backward kernel.  Units: mm, N, MPa; blocks (D, S, B, B) [N/mm] as in ``kernels/band_solve.py``.
"""

import warp as wp

from .band_solve import add_to_band, band_gradient
from .elastic import lame, shape_gradients, tet_nodes
from .neohookean import apply_projection, deformation_gradient, projection

wp.set_module_options({"enable_backward": False})


@wp.kernel
def band_projected_hessian_kernel(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    node_slice: wp.array(dtype=wp.int32),
    node_slot: wp.array(dtype=wp.int32),
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    diagonal_out: wp.array4d(dtype=wp.float64),
    upper_out: wp.array4d(dtype=wp.float64),
    seam_out: wp.array3d(dtype=wp.float64),
):
    """As ``kernels/band_solve.py``'s ``band_stiffness_kernel``, the Neo-Hookean projected Hessian
    H+(x) in place of K: column c of H+_ab is V dP+(e_c g_b^T) g_a [N/mm] (``kernels/neohookean.py``;
    outputs zeroed)."""
    d, e = wp.tid()
    t = tet_nodes(tets, e)
    dm_inv = inv_dm[d, e]
    g0, g1, g2, g3 = shape_gradients(dm_inv)
    mu, lam = lame(young, poisson)
    u, v, a_plus, sym, twist = projection(deformation_gradient(x, d, t, dm_inv), mu, lam)
    vol = volume[d, e]
    slices = diagonal_out.shape[1]
    for b in range(4):
        sb = node_slot[t[b]]
        if sb >= 0:
            gb = band_gradient(g0, g1, g2, g3, b)
            jb = node_slice[t[b]]
            for c in range(3):
                unit = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
                unit[c] = wp.float64(1.0)
                dp = vol * apply_projection(u, v, a_plus, sym, twist, wp.outer(unit, gb))
                for a in range(4):
                    sa = node_slot[t[a]]
                    ja = node_slice[t[a]]
                    if sa >= 0 and (ja == jb or ja == (jb + 1) % slices):
                        column = dp @ band_gradient(g0, g1, g2, g3, a)
                        for r in range(3):
                            add_to_band(diagonal_out, upper_out, seam_out, d, ja, jb, 3 * sa + r, 3 * sb + c, column[r])
