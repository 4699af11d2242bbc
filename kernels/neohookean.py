"""Warp kernels of compressible Neo-Hookean tetrahedra (the option a scene may ask for).

W(F) = mu/2 (tr F^T F - 3) - mu ln J + lambda/2 (ln J)^2 per unit rest volume [N mm / mm^3],
F = Ds Dm^-1, J = det F.  First Piola stress P = mu (F - F^-T) + lambda ln J F^-T; nodal forces
f_a = -V P g_a with g_a the rest shape gradients (see :mod:`warpmask.kernels.elastic`).  The
Hessian-vector product uses dP = mu dF + (mu - lambda ln J) F^-T dF^T F^-T + lambda tr(F^-1 dF) F^-T.
For small strains this is the linear model with the same E and nu.
"""

import warp as wp

from .elastic import HALF, lame, scatter_stress, tet_nodes


@wp.func
def deformation_gradient(x: wp.array2d(dtype=wp.vec3d), d: int, t: wp.vec4i, inv_dm: wp.mat33d):
    """F = Ds Dm^-1 of tet t (node ids) of design d (also dF for a direction field x)."""
    x0 = x[d, t[0]]
    return wp.matrix_from_cols(x[d, t[1]] - x0, x[d, t[2]] - x0, x[d, t[3]] - x0) @ inv_dm


@wp.kernel
def neohookean_forces_kernel(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    force_out: wp.array2d(dtype=wp.vec3d),
    energy_out: wp.array(dtype=wp.float64),
):
    """Accumulate -dU/dx [N] and U [N mm] (NaN where a tet is inverted, J <= 0)."""
    d, e = wp.tid()
    t = tet_nodes(tets, e)
    f = deformation_gradient(x, d, t, inv_dm[d, e])
    mu, lam = lame(young, poisson)
    log_j = wp.log(wp.determinant(f))  # NaN for an inverted tet: the line search rejects such a step
    f_inv_t = wp.transpose(wp.inverse(f))
    p = mu * (f - f_inv_t) + lam * log_j * f_inv_t
    vol = volume[d, e]
    wp.atomic_add(
        energy_out, d, vol * (HALF * mu * (wp.ddot(f, f) - wp.float64(3.0)) - mu * log_j + HALF * lam * log_j * log_j)
    )
    scatter_stress(force_out, d, t, vol, p, inv_dm[d, e])


@wp.kernel
def neohookean_hessian_kernel(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    v: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """Accumulate -H(x) v [N] (the sign of the force kernels)."""
    d, e = wp.tid()
    t = tet_nodes(tets, e)
    dm_inv = inv_dm[d, e]
    f = deformation_gradient(x, d, t, dm_inv)
    df = deformation_gradient(v, d, t, dm_inv)
    mu, lam = lame(young, poisson)
    log_j = wp.log(wp.determinant(f))
    f_inv = wp.inverse(f)
    f_inv_t = wp.transpose(f_inv)
    dp = mu * df + (mu - lam * log_j) * (f_inv_t @ wp.transpose(df) @ f_inv_t) + lam * wp.trace(f_inv @ df) * f_inv_t
    scatter_stress(out, d, t, volume[d, e], dp, dm_inv)
