"""Warp kernels of compressible Neo-Hookean tetrahedra (the option a scene may ask for).

W(F) = mu/2 (tr F^T F - 3) - mu ln J + lambda/2 (ln J)^2 per unit rest volume [N mm / mm^3],
F = Ds Dm^-1, J = det F.  First Piola stress P = mu (F - F^-T) + lambda ln J F^-T; nodal forces
f_a = -V P g_a with g_a the rest shape gradients (see :mod:`warpmask.kernels.elastic`).  The
Hessian-vector product uses dP = mu dF + (mu - lambda ln J) F^-T dF^T F^-T + lambda tr(F^-1 dF) F^-T.
For small strains this is the linear model with the same E and nu.
"""

import warp as wp

from .elastic import HALF, ONE, TWO, lame, shape_gradients


@wp.func
def deformation_gradient(x0: wp.vec3d, x1: wp.vec3d, x2: wp.vec3d, x3: wp.vec3d, inv_dm: wp.mat33d):
    ds = wp.matrix_from_cols(x1 - x0, x2 - x0, x3 - x0)
    return ds @ inv_dm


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
    i0 = tets[e, 0]
    i1 = tets[e, 1]
    i2 = tets[e, 2]
    i3 = tets[e, 3]
    f = deformation_gradient(x[d, i0], x[d, i1], x[d, i2], x[d, i3], inv_dm[d, e])
    mu, lam = lame(young, poisson)
    j = wp.determinant(f)
    log_j = wp.log(j)  # NaN for an inverted tet: the line search rejects such a step
    f_inv_t = wp.transpose(wp.inverse(f))
    p = mu * (f - f_inv_t) + lam * log_j * f_inv_t
    vol = volume[d, e]
    wp.atomic_add(energy_out, d, vol * (HALF * mu * (wp.ddot(f, f) - wp.float64(3.0)) - mu * log_j + HALF * lam * log_j * log_j))
    g0, g1, g2, g3 = shape_gradients(inv_dm[d, e])
    wp.atomic_sub(force_out, d, i0, vol * (p @ g0))
    wp.atomic_sub(force_out, d, i1, vol * (p @ g1))
    wp.atomic_sub(force_out, d, i2, vol * (p @ g2))
    wp.atomic_sub(force_out, d, i3, vol * (p @ g3))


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
    i0 = tets[e, 0]
    i1 = tets[e, 1]
    i2 = tets[e, 2]
    i3 = tets[e, 3]
    dm_inv = inv_dm[d, e]
    f = deformation_gradient(x[d, i0], x[d, i1], x[d, i2], x[d, i3], dm_inv)
    df = deformation_gradient(v[d, i0], v[d, i1], v[d, i2], v[d, i3], dm_inv)
    mu, lam = lame(young, poisson)
    log_j = wp.log(wp.determinant(f))
    f_inv = wp.inverse(f)
    f_inv_t = wp.transpose(f_inv)
    dp = mu * df + (mu - lam * log_j) * (f_inv_t @ wp.transpose(df) @ f_inv_t) + lam * wp.trace(f_inv @ df) * f_inv_t
    vol = volume[d, e]
    g0, g1, g2, g3 = shape_gradients(dm_inv)
    wp.atomic_sub(out, d, i0, vol * (dp @ g0))
    wp.atomic_sub(out, d, i1, vol * (dp @ g1))
    wp.atomic_sub(out, d, i2, vol * (dp @ g2))
    wp.atomic_sub(out, d, i3, vol * (dp @ g3))
