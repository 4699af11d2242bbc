"""Warp kernels of linear elasticity on first-order tetrahedra (paper Eq. 8), batched over designs.

Per tet, with rest shape matrix Dm = [X1-X0, X2-X0, X3-X0] and shape gradients
g_a = dN_a/dX (rows of Dm^-1, g_0 = -(g_1 + g_2 + g_3)): the displacement gradient is
H = sum_a u_a g_a^T, the strain eps = (H + H^T)/2, the stress sigma = lambda tr(eps) I + 2 mu eps,
the energy V (mu eps:eps + lambda/2 tr(eps)^2) [N mm] and the nodal force f_a = -V sigma g_a [N].
The energy is quadratic, so the same kernel gives K v for any v (a Hessian-vector product).
Lengths in mm, moduli in MPa (N/mm^2).  The fit runs in float64: at nu = 0.49 the stiffness
spans many orders of magnitude and float32 cannot resolve a relative residual of 1e-6.
"""

import warp as wp

HALF = wp.constant(wp.float64(0.5))
ONE = wp.constant(wp.float64(1.0))
TWO = wp.constant(wp.float64(2.0))
SIXTH = wp.constant(wp.float64(1.0 / 6.0))


@wp.func
def lame(young: wp.float64, poisson: wp.float64):
    """(mu, lambda) [MPa] from Young's modulus [MPa] and Poisson's ratio."""
    mu = young / (TWO * (ONE + poisson))
    lam = young * poisson / ((ONE + poisson) * (ONE - TWO * poisson))
    return mu, lam


@wp.kernel
def rest_shape_kernel(
    # Inputs:
    rest: wp.array2d(dtype=wp.vec3d),
    tets: wp.array2d(dtype=wp.int32),
    # Outputs:
    inv_dm_out: wp.array2d(dtype=wp.mat33d),
    volume_out: wp.array2d(dtype=wp.float64),
):
    """Dm^-1 and the rest volume [mm^3] of every tet of every design."""
    d, e = wp.tid()
    x0 = rest[d, tets[e, 0]]
    dm = wp.matrix_from_cols(rest[d, tets[e, 1]] - x0, rest[d, tets[e, 2]] - x0, rest[d, tets[e, 3]] - x0)
    volume_out[d, e] = wp.determinant(dm) * SIXTH
    inv_dm_out[d, e] = wp.inverse(dm)


@wp.func
def shape_gradients(inv_dm: wp.mat33d):
    """Shape gradients g_0..g_3; g_1..g_3 are the rows of Dm^-1."""
    g1 = wp.vec3d(inv_dm[0, 0], inv_dm[0, 1], inv_dm[0, 2])
    g2 = wp.vec3d(inv_dm[1, 0], inv_dm[1, 1], inv_dm[1, 2])
    g3 = wp.vec3d(inv_dm[2, 0], inv_dm[2, 1], inv_dm[2, 2])
    return -(g1 + g2 + g3), g1, g2, g3


@wp.func
def scatter_stress(
    force_out: wp.array2d(dtype=wp.vec3d),
    d: int,
    tet: wp.vec4i,
    vol: wp.float64,
    stress: wp.mat33d,
    inv_dm: wp.mat33d,
):
    """Subtract V P g_a from the force of each node a of a tet (f_a = -V P g_a)."""
    g0, g1, g2, g3 = shape_gradients(inv_dm)
    wp.atomic_sub(force_out, d, tet[0], vol * (stress @ g0))
    wp.atomic_sub(force_out, d, tet[1], vol * (stress @ g1))
    wp.atomic_sub(force_out, d, tet[2], vol * (stress @ g2))
    wp.atomic_sub(force_out, d, tet[3], vol * (stress @ g3))


@wp.func
def tet_nodes(tets: wp.array2d(dtype=wp.int32), e: int):
    return wp.vec4i(tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3])


@wp.func
def strain(u: wp.array2d(dtype=wp.vec3d), d: int, t: wp.vec4i, inv_dm: wp.mat33d):
    """The small strain (H + H^T) / 2 of a tet from its nodes' displacements u."""
    g0, g1, g2, g3 = shape_gradients(inv_dm)
    h = wp.outer(u[d, t[0]], g0) + wp.outer(u[d, t[1]], g1) + wp.outer(u[d, t[2]], g2) + wp.outer(u[d, t[3]], g3)
    return HALF * (h + wp.transpose(h))


@wp.kernel
def elastic_forces_kernel(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    # Inputs:
    u: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    force_out: wp.array2d(dtype=wp.vec3d),
    energy_out: wp.array(dtype=wp.float64),
):
    """Accumulate f = -K u [N] into ``force_out`` and the energy 1/2 u^T K u [N mm] per design."""
    d, e = wp.tid()
    t = tet_nodes(tets, e)
    eps = strain(u, d, t, inv_dm[d, e])
    mu, lam = lame(young, poisson)
    tr = wp.trace(eps)
    vol = volume[d, e]
    wp.atomic_add(energy_out, d, vol * (mu * wp.ddot(eps, eps) + HALF * lam * tr * tr))
    scatter_stress(force_out, d, t, vol, lam * tr * wp.identity(n=3, dtype=wp.float64) + TWO * mu * eps, inv_dm[d, e])


@wp.kernel
def elastic_product_kernel(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    # Inputs:
    running: wp.array(dtype=wp.int32),
    u: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    force_out: wp.array2d(dtype=wp.vec3d),
):
    """Accumulate f = -K u [N] into ``force_out`` for the designs with ``running[d] != 0`` (the
    PCG's product: no energy, whose one sum per design every tet would add to)."""
    d, e = wp.tid()
    if running[d] == 0:
        return
    t = tet_nodes(tets, e)
    eps = strain(u, d, t, inv_dm[d, e])
    mu, lam = lame(young, poisson)
    scatter_stress(
        force_out,
        d,
        t,
        volume[d, e],
        lam * wp.trace(eps) * wp.identity(n=3, dtype=wp.float64) + TWO * mu * eps,
        inv_dm[d, e],
    )


@wp.func
def node_block(g: wp.vec3d, vol: wp.float64, mu: wp.float64, lam: wp.float64):
    """The 3x3 diagonal block K_aa of one tet for shape gradient g."""
    return vol * (mu * wp.dot(g, g) * wp.identity(n=3, dtype=wp.float64) + (mu + lam) * wp.outer(g, g))


@wp.kernel
def elastic_diagonal_kernel(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    # Outputs:
    block_out: wp.array2d(dtype=wp.mat33d),
):
    """Accumulate the 3x3 diagonal blocks of K [N/mm] (for block-Jacobi preconditioning)."""
    d, e = wp.tid()
    g0, g1, g2, g3 = shape_gradients(inv_dm[d, e])
    mu, lam = lame(young, poisson)
    vol = volume[d, e]
    wp.atomic_add(block_out, d, tets[e, 0], node_block(g0, vol, mu, lam))
    wp.atomic_add(block_out, d, tets[e, 1], node_block(g1, vol, mu, lam))
    wp.atomic_add(block_out, d, tets[e, 2], node_block(g2, vol, mu, lam))
    wp.atomic_add(block_out, d, tets[e, 3], node_block(g3, vol, mu, lam))
