"""Warp kernels of compressible Neo-Hookean tetrahedra (the option a scene may ask for).

W(F) = mu/2 (tr F^T F - 3) - mu ln J + lambda/2 (ln J)^2 per unit rest volume [N mm / mm^3],
F = Ds Dm^-1, J = det F.  First Piola stress P = mu (F - F^-T) + lambda ln J F^-T; nodal forces
f_a = -V P g_a with g_a the rest shape gradients (see :mod:`warpmask.kernels.elastic`).  The
Hessian-vector product uses dP = mu dF + (mu - lambda ln J) F^-T dF^T F^-T + lambda tr(F^-1 dF) F^-T.
For small strains this is the linear model with the same E and nu.

The projected Hessian H+ (the Newton steps' matrix) keeps each tet's Hessian positive semi-definite
by clamping the negative eigenvalues of its dP/dF at 0, from the analytic eigensystem of an
isotropic energy (Smith, de Goes and Kim 2019): with F = U diag(s) V^T (rotations U, V) and
dF^ = U^T dF V, dP/dF is block diagonal in dF^ -- a 3x3 block on the diagonal entries,
A_ii = mu + (mu + lambda - lambda ln J) / s_i^2, A_ij = lambda / (s_i s_j), and for each pair i < j
the symmetric mode (dF^_ij + dF^_ji) / 2 with eigenvalue mu + (mu - lambda ln J) / (s_i s_j) and the
antisymmetric (twist) mode (dF^_ij - dF^_ji) / 2 with mu - (mu - lambda ln J) / (s_i s_j).  Where
every eigenvalue is >= 0, H+ is H.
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


@wp.func
def _clamped(value: wp.float64):
    return wp.max(value, wp.float64(0.0))


@wp.func
def projection(f: wp.mat33d, mu: wp.float64, lam: wp.float64):
    """The eigensystem of dP/dF at F, clamped: (U, V, A+, the symmetric and the twist eigenvalues of
    the pairs (0, 1), (0, 2), (1, 2) clamped at 0); see :func:`apply_projection`."""
    u, s, v = wp.svd3(f)
    flip = wp.diag(wp.vec3d(wp.float64(1.0), wp.float64(1.0), wp.float64(-1.0)))
    if wp.determinant(u) < wp.float64(0.0):  # rotations, not reflections: s[2] carries the sign
        u = u @ flip
        s = flip @ s
    if wp.determinant(v) < wp.float64(0.0):
        v = v @ flip
        s = flip @ s
    log_j = wp.log(s[0] * s[1] * s[2])
    c = mu + lam - lam * log_j
    a = wp.mat33d(
        mu + c / (s[0] * s[0]),
        lam / (s[0] * s[1]),
        lam / (s[0] * s[2]),
        lam / (s[0] * s[1]),
        mu + c / (s[1] * s[1]),
        lam / (s[1] * s[2]),
        lam / (s[0] * s[2]),
        lam / (s[1] * s[2]),
        mu + c / (s[2] * s[2]),
    )
    q, eig = wp.eig3(a)
    a_plus = q @ wp.diag(wp.vec3d(_clamped(eig[0]), _clamped(eig[1]), _clamped(eig[2]))) @ wp.transpose(q)
    m = mu - lam * log_j
    pairs = wp.vec3d(s[0] * s[1], s[0] * s[2], s[1] * s[2])
    sym = wp.vec3d(_clamped(mu + m / pairs[0]), _clamped(mu + m / pairs[1]), _clamped(mu + m / pairs[2]))
    twist = wp.vec3d(_clamped(mu - m / pairs[0]), _clamped(mu - m / pairs[1]), _clamped(mu - m / pairs[2]))
    return u, v, a_plus, sym, twist


@wp.func
def apply_projection(u: wp.mat33d, v: wp.mat33d, a_plus: wp.mat33d, sym: wp.vec3d, twist: wp.vec3d, df: wp.mat33d):
    """dP+ : dF, the clamped dP/dF of :func:`projection` applied to dF."""
    g = wp.transpose(u) @ df @ v
    out = wp.diag(a_plus @ wp.vec3d(g[0, 0], g[1, 1], g[2, 2]))
    for i in range(3):
        for j in range(i + 1, 3):
            k = i + j - 1  # the pair's index: (0, 1) 0, (0, 2) 1, (1, 2) 2
            even = HALF * (g[i, j] + g[j, i]) * sym[k]
            odd = HALF * (g[i, j] - g[j, i]) * twist[k]
            out[i, j] = even + odd
            out[j, i] = even - odd
    return u @ out @ wp.transpose(v)


@wp.kernel
def neohookean_projected_hessian_kernel(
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
    """Accumulate -H+(x) v [N], H+ the projected Hessian (positive semi-definite per tet)."""
    d, e = wp.tid()
    t = tet_nodes(tets, e)
    dm_inv = inv_dm[d, e]
    mu, lam = lame(young, poisson)
    u, w, a_plus, sym, twist = projection(deformation_gradient(x, d, t, dm_inv), mu, lam)
    dp = apply_projection(u, w, a_plus, sym, twist, deformation_gradient(v, d, t, dm_inv))
    scatter_stress(out, d, t, volume[d, e], dp, dm_inv)
