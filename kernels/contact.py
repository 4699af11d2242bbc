"""Warp kernels of the penalty contact between the cushion and the rigid face (paper Eq. 9).

C(x) = sum_{free i} w_i min(phi(x_i), 0)^2 with w_i the contact weight of node i [N/mm] (the
penalty w_c everywhere, or a soft-tissue layer's, see :mod:`warpmask.therapy.tissue`).  Its gradient is
2 w_i min(phi, 0) grad phi and its Gauss-Newton Hessian block 2 w_i grad phi grad phi^T where
phi < 0.  Nodes whose closest skin point lies on the scan's open rim feel no contact.

phi [mm] comes in two stages, as in the paper's code (which samples the face's signed distance
on a grid and interpolates it with cubic polynomials):

1. ``face_sample64``: the exact signed distance to the triangle mesh, |x - c| with c the closest
   point, signed by the angle-weighted pseudo-normal of the closest feature.  The float32
   ``wp.Mesh`` finds the closest triangle; the closest point on it is computed in float64.
   Samples farther than a band from the skin (``sample_band_kernel``), where no contact acts,
   are interpolated from coarser exact samples instead: the mesh query, the set-up's largest
   cost, then searches the band only.
2. ``grid_distance``: a tricubic Catmull-Rom interpolation of the exact distance sampled on a
   regular grid around the cushion.  The exact distance to a faceted surface has a kink behind
   every convex edge, where Newton's method stalls; the interpolant is C1 with a consistent
   gradient, and reproduces the samples exactly (error O(h^3) for a smooth skin).
"""

import warp as wp

from warpmask.kernels.face_distance import SAMPLE_RIM, SAMPLE_SKIN, FaceField, face_sample64

ZERO = wp.constant(wp.float64(0.0))
ONE = wp.constant(wp.float64(1.0))
TWO = wp.constant(wp.float64(2.0))
# Marks grid samples whose closest skin point is on the open rim (and samples with no skin
# within the search radius): no contact near them.
RIM_VALUE = wp.constant(wp.float64(1.0e6))
# The contact block of a Newton step, per design (see contact_kernel).
BLOCK_GAUSS_NEWTON = wp.constant(0)
BLOCK_PROJECTED = wp.constant(1)
BLOCK_EXACT = wp.constant(2)


@wp.struct
class SkinGrid:
    """The face's signed distance sampled on a regular grid (see ``grid_distance``)."""

    values: wp.array3d(dtype=wp.float64)
    """(nx, ny, nz) signed distance [mm] at origin + h (i, j, k); RIM_VALUE where the closest skin
    point lies on the open rim."""
    origin: wp.vec3d
    """Position of sample (0, 0, 0) [mm]."""
    inv_h: wp.float64
    """1 / spacing [1/mm]."""


@wp.func
def catmull_rom(t: wp.float64):
    """Catmull-Rom weights of samples -1, 0, 1, 2 at t in [0, 1), and their derivatives."""
    t2 = t * t
    t3 = t2 * t
    h = wp.float64(0.5)
    w = wp.vec4d(
        h * (-t3 + TWO * t2 - t),
        h * (wp.float64(3.0) * t3 - wp.float64(5.0) * t2 + TWO),
        h * (wp.float64(-3.0) * t3 + wp.float64(4.0) * t2 + t),
        h * (t3 - t2),
    )
    dw = wp.vec4d(
        h * (wp.float64(-3.0) * t2 + wp.float64(4.0) * t - ONE),
        h * (wp.float64(9.0) * t2 - wp.float64(10.0) * t),
        h * (wp.float64(-9.0) * t2 + wp.float64(8.0) * t + ONE),
        h * (wp.float64(3.0) * t2 - TWO * t),
    )
    return w, dw


@wp.func
def grid_cell(grid: SkinGrid, x: wp.vec3d):
    """The grid cell (ix, iy, iz) holding x, x's fractions in it, and whether its 4^3 stencil
    lies inside the grid."""
    g = (x - grid.origin) * grid.inv_h
    ix = int(wp.floor(g[0]))
    iy = int(wp.floor(g[1]))
    iz = int(wp.floor(g[2]))
    inside = not (
        ix < 1
        or iy < 1
        or iz < 1
        or ix > grid.values.shape[0] - 3
        or iy > grid.values.shape[1] - 3
        or iz > grid.values.shape[2] - 3
    )
    return ix, iy, iz, g - wp.vec3d(wp.float64(ix), wp.float64(iy), wp.float64(iz)), inside


@wp.func
def grid_distance(grid: SkinGrid, x: wp.vec3d, max_dist: wp.float64):
    """(phi [mm], grad phi) at x from the grid; (max_dist, 0) outside it or near the open rim."""
    ix, iy, iz, f, inside = grid_cell(grid, x)
    if not inside:
        return max_dist, wp.vec3d()
    wx, dx = catmull_rom(f[0])
    wy, dy = catmull_rom(f[1])
    wz, dz = catmull_rom(f[2])
    phi = ZERO
    grad = wp.vec3d()
    for a in range(4):
        for b in range(4):
            for c in range(4):
                v = grid.values[ix - 1 + a, iy - 1 + b, iz - 1 + c]
                if v >= RIM_VALUE:
                    return max_dist, wp.vec3d()
                phi += wx[a] * wy[b] * wz[c] * v
                grad += v * wp.vec3d(dx[a] * wy[b] * wz[c], wx[a] * dy[b] * wz[c], wx[a] * wy[b] * dz[c])
    return phi, grad * grid.inv_h


@wp.kernel(enable_backward=False)
def sample_grid_kernel(
    # Model:
    field: FaceField,
    first: wp.vec3i,
    h: wp.float64,
    # Outputs:
    values_out: wp.array3d(dtype=wp.float64),
):
    """Exact signed distance [mm] at every grid sample, the lattice point h (first + (i, j, k))
    (an integer times h: the same point whichever box it is sampled in); RIM_VALUE on the open rim."""
    i, j, k = wp.tid()
    x = h * wp.vec3d(wp.float64(first[0] + i), wp.float64(first[1] + j), wp.float64(first[2] + k))
    phi, n, found = face_sample64(field, x, RIM_VALUE)
    values_out[i, j, k] = phi


@wp.func
def far_value(
    coarse_values: wp.array3d(dtype=wp.float64), coarse_first: wp.vec3i, coarse: int, p: wp.vec3i, band: wp.float64
):
    """The signed distance [mm] at lattice point p, known to lie farther than ``band`` from the
    skin: the trilinear interpolation of the coarse samples around it, at least ``band`` in
    magnitude.  Its coarse cell's corners lie within ``band`` of p (the caller's choice of
    ``coarse``), where no skin is, so they share p's side of the skin, unless the way between
    passes the open rim: a corner on the rim, or corners on both sides, give RIM_VALUE."""
    c = wp.float64(coarse)
    g = wp.vec3d(
        wp.float64(p[0]) / c - wp.float64(coarse_first[0]),
        wp.float64(p[1]) / c - wp.float64(coarse_first[1]),
        wp.float64(p[2]) / c - wp.float64(coarse_first[2]),
    )
    ix = wp.min(int(wp.floor(g[0])), coarse_values.shape[0] - 2)
    iy = wp.min(int(wp.floor(g[1])), coarse_values.shape[1] - 2)
    iz = wp.min(int(wp.floor(g[2])), coarse_values.shape[2] - 2)
    f = g - wp.vec3d(wp.float64(ix), wp.float64(iy), wp.float64(iz))
    value = ZERO
    inside = 0
    outside = 0
    for a in range(2):
        wa = wp.where(a == 0, ONE - f[0], f[0])
        for b in range(2):
            wb = wp.where(b == 0, ONE - f[1], f[1])
            for d in range(2):
                v = coarse_values[ix + a, iy + b, iz + d]
                if v >= RIM_VALUE:
                    return RIM_VALUE
                if v < ZERO:
                    inside = 1
                else:
                    outside = 1
                value += wa * wb * wp.where(d == 0, ONE - f[2], f[2]) * v
    if inside == outside:
        return RIM_VALUE
    if inside == 1:
        return wp.min(value, -band)
    return wp.max(value, band)


@wp.kernel(enable_backward=False)
def sample_band_kernel(
    # Model:
    field: FaceField,
    first: wp.vec3i,
    h: wp.float64,
    band: wp.float64,
    # The exact samples at every ``coarse``-th lattice point, from lattice point coarse * coarse_first:
    coarse_values: wp.array3d(dtype=wp.float64),
    coarse_first: wp.vec3i,
    coarse: int,
    # Outputs:
    values_out: wp.array3d(dtype=wp.float64),
):
    """As ``sample_grid_kernel`` at the samples within ``band`` [mm] of the skin (the same
    numbers: the same query, searching the band only); ``far_value`` beyond."""
    i, j, k = wp.tid()
    p = wp.vec3i(first[0] + i, first[1] + j, first[2] + k)
    x = h * wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
    phi, n, found = face_sample64(field, x, band)
    if found == SAMPLE_SKIN:
        values_out[i, j, k] = phi
    elif found == SAMPLE_RIM:
        values_out[i, j, k] = RIM_VALUE
    else:
        values_out[i, j, k] = far_value(coarse_values, coarse_first, coarse, p, band)


@wp.func
def catmull_rom_second(t: wp.float64):
    """Second derivatives of the Catmull-Rom weights of samples -1, 0, 1, 2 at t in [0, 1)."""
    h = wp.float64(0.5)
    return wp.vec4d(
        h * (wp.float64(-6.0) * t + wp.float64(4.0)),
        h * (wp.float64(18.0) * t - wp.float64(10.0)),
        h * (wp.float64(-18.0) * t + wp.float64(8.0)),
        h * (wp.float64(6.0) * t - TWO),
    )


@wp.func
def grid_distance_hessian(grid: SkinGrid, x: wp.vec3d):
    """The Hessian of the tricubic phi at x [1/mm] (zero outside the grid or near the rim)."""
    ix, iy, iz, f, inside = grid_cell(grid, x)
    if not inside:
        return wp.mat33d()
    wx, dx = catmull_rom(f[0])
    wy, dy = catmull_rom(f[1])
    wz, dz = catmull_rom(f[2])
    ddx = catmull_rom_second(f[0])
    ddy = catmull_rom_second(f[1])
    ddz = catmull_rom_second(f[2])
    hess = wp.mat33d()
    for a in range(4):
        for b in range(4):
            for c in range(4):
                v = grid.values[ix - 1 + a, iy - 1 + b, iz - 1 + c]
                if v >= RIM_VALUE:
                    return wp.mat33d()
                xy = v * dx[a] * dy[b] * wz[c]
                xz = v * dx[a] * wy[b] * dz[c]
                yz = v * wx[a] * dy[b] * dz[c]
                hess += wp.mat33d(
                    v * ddx[a] * wy[b] * wz[c],
                    xy,
                    xz,
                    xy,
                    v * wx[a] * ddy[b] * wz[c],
                    yz,
                    xz,
                    yz,
                    v * wx[a] * wy[b] * ddz[c],
                )
    return hess * (grid.inv_h * grid.inv_h)


@wp.func
def psd_part(a: wp.mat33d):
    """The positive semi-definite part of a symmetric 3x3 matrix (negative eigenvalues to 0)."""
    q, ev = wp.eig3(a)
    return q @ wp.diag(wp.vec3d(wp.max(ev[0], ZERO), wp.max(ev[1], ZERO), wp.max(ev[2], ZERO))) @ wp.transpose(q)


@wp.kernel
def contact_kernel(
    # Model:
    grids: wp.array(dtype=SkinGrid),
    design_face: wp.array(dtype=wp.int32),
    fixed: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=wp.float64),
    margin: wp.float64,
    max_dist: wp.float64,
    block_kind: wp.array(dtype=wp.int32),
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    gradient_out: wp.array2d(dtype=wp.vec3d),
    block_out: wp.array2d(dtype=wp.mat33d),
    energy_out: wp.array(dtype=wp.float64),
    phi_out: wp.array2d(dtype=wp.float64),
):
    """Write the contact gradient [N] and Newton block [N/mm] of every node, add the contact
    energy [N mm] per design, write phi [mm].

    The block of design d is, by ``block_kind[d]``: BLOCK_GAUSS_NEWTON, 2 w_i n n^T (active for
    phi < margin [mm]); BLOCK_PROJECTED, where phi < 0 the positive semi-definite part of the
    exact Hessian 2 w_i (n n^T + phi Hess phi) (deep in the skin the curvature term is what
    keeps Newton's convergence fast); BLOCK_EXACT, that Hessian itself (near an equilibrium,
    where K plus it is positive definite: Newton's convergence is then quadratic).

    Each output entry is written once (never read back and updated), so the kernel's adjoint on
    a ``wp.Tape`` is exact.
    """
    d, i = wp.tid()
    if fixed[i] != 0:
        phi_out[d, i] = max_dist
        gradient_out[d, i] = wp.vec3d()
        block_out[d, i] = wp.mat33d()
        return
    weight = weights[d, i]
    phi, normal = grid_distance(grids[design_face[d]], x[d, i], max_dist)
    phi_out[d, i] = phi
    gradient = wp.vec3d()
    if phi < ZERO:
        wp.atomic_add(energy_out, d, weight * phi * phi)
        gradient = (TWO * weight * phi) * normal
    gradient_out[d, i] = gradient
    # The Gauss-Newton block is active a little before contact too: a node that the last step
    # put just outside the skin is held there by the next step instead of being pulled back in.
    block = wp.mat33d()
    if phi < margin:
        block = (TWO * weight) * wp.outer(normal, normal)
    kind = block_kind[d]
    if kind != BLOCK_GAUSS_NEWTON and phi < ZERO:
        block = (TWO * weight) * (
            wp.outer(normal, normal) + phi * grid_distance_hessian(grids[design_face[d]], x[d, i])
        )
        if kind == BLOCK_PROJECTED:
            block = psd_part(block)
    block_out[d, i] = block


@wp.kernel
def contact_hessian_kernel(
    # Model:
    grids: wp.array(dtype=SkinGrid),
    design_face: wp.array(dtype=wp.int32),
    fixed: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=wp.float64),
    max_dist: wp.float64,
    # Inputs:
    x: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    block_out: wp.array2d(dtype=wp.mat33d),
):
    """The exact contact Hessian block 2 w_i (grad phi grad phi^T + phi Hess phi) [N/mm] where
    phi < 0 (the adjoint of the equilibrium needs the true Hessian, not Gauss-Newton's)."""
    d, i = wp.tid()
    block = wp.mat33d()
    if fixed[i] == 0:
        grid = grids[design_face[d]]
        phi, normal = grid_distance(grid, x[d, i], max_dist)
        if phi < ZERO:
            block = (TWO * weights[d, i]) * (wp.outer(normal, normal) + phi * grid_distance_hessian(grid, x[d, i]))
    block_out[d, i] = block


@wp.kernel(enable_backward=False)
def grid_distance_kernel(
    # Model:
    grid: SkinGrid,
    max_dist: wp.float64,
    # Inputs:
    x: wp.array(dtype=wp.vec3d),
    # Outputs:
    phi_out: wp.array(dtype=wp.float64),
    gradient_out: wp.array(dtype=wp.vec3d),
):
    """phi [mm] and grad phi of the contact field at a point array (host queries and tests)."""
    i = wp.tid()
    phi, g = grid_distance(grid, x[i], max_dist)
    phi_out[i] = phi
    gradient_out[i] = g


@wp.kernel(enable_backward=False)
def copy_block_kernel(
    # Inputs:
    source: wp.array3d(dtype=wp.float64),
    offset: wp.vec3i,
    # Outputs:
    block_out: wp.array3d(dtype=wp.float64),
):
    """block_out[i, j, k] = source[offset + (i, j, k)]: a box of samples cut from a larger grid."""
    i, j, k = wp.tid()
    block_out[i, j, k] = source[offset[0] + i, offset[1] + j, offset[2] + k]
