"""Warp kernels of the penalty contact between the cushion and the rigid face (paper Eq. 9).

C(x) = sum_{free i} w_i min(phi(x_i), 0)^2 with w_i the contact weight of node i [N/mm] (the
penalty w_c everywhere, or a soft-tissue layer's, see :mod:`warpmask.therapy.tissue`).  Its gradient is
2 w_i min(phi, 0) grad phi and its Gauss-Newton Hessian block 2 w_i grad phi grad phi^T where
phi < 0.  Nodes whose closest skin point lies on the scan's open rim feel no contact.

phi [mm] comes in two stages, as in the paper's code (which samples the face's signed distance
on a grid and interpolates it with cubic polynomials):

1. ``skin_distance``: the exact signed distance to the triangle mesh, |x - c| with c the closest
   point, signed by the angle-weighted pseudo-normal of the closest feature.  The float32
   ``wp.Mesh`` finds the closest triangle; the closest point on it is computed in float64.
2. ``grid_distance``: a tricubic Catmull-Rom interpolation of the exact distance sampled on a
   regular grid around the cushion.  The exact distance to a faceted surface has a kink behind
   every convex edge, where Newton's method stalls; the interpolant is C1 with a consistent
   gradient, and reproduces the samples exactly (error O(h^3) for a smooth skin).
"""

import warp as wp

ZERO = wp.constant(wp.float64(0.0))
ONE = wp.constant(wp.float64(1.0))
TWO = wp.constant(wp.float64(2.0))
TINY = wp.constant(wp.float64(1.0e-12))
# Marks grid samples whose closest skin point is on the open rim (and samples with no skin
# within the search radius): no contact near them.
RIM_VALUE = wp.constant(wp.float64(1.0e6))
# The contact block of a Newton step, per design (see contact_kernel).
BLOCK_GAUSS_NEWTON = wp.constant(0)
BLOCK_PROJECTED = wp.constant(1)
BLOCK_EXACT = wp.constant(2)


@wp.struct
class SkinField:
    """A face for the float64 contact query."""

    mesh: wp.uint64
    """``wp.Mesh`` (float32) of the skin, for the closest-triangle search."""
    points: wp.array(dtype=wp.vec3d)
    """(V,) vertices [mm]."""
    triangles: wp.array2d(dtype=wp.int32)
    """(T, 3) vertex ids, counter-clockwise seen from outside the head."""
    normals: wp.array(dtype=wp.vec3d)
    """(V,) unit angle-weighted vertex pseudo-normals."""
    edge_normals: wp.array2d(dtype=wp.vec3d)
    """(T, 3) unit pseudo-normal of edge e of each triangle."""
    tri_rim: wp.array(dtype=wp.int32)
    """(T,) bit e set when edge e = (v_e, v_{e+1}) is on the open rim."""
    vertex_rim: wp.array(dtype=wp.int32)
    """(V,) 1 for a vertex on the open rim."""


@wp.func
def closest_on_triangle(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d):
    """Barycentric (wa, wb, wc) of the point of triangle abc closest to p, and its feature:
    0 interior, 1/2/3 vertex a/b/c, 4/5/6 edge ab/bc/ca (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= ZERO and d2 <= ZERO:
        return wp.vec3d(ONE, ZERO, ZERO), 1
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= ZERO and d4 <= d3:
        return wp.vec3d(ZERO, ONE, ZERO), 2
    vc = d1 * d4 - d3 * d2
    if vc <= ZERO and d1 >= ZERO and d3 <= ZERO:
        v = d1 / (d1 - d3)
        return wp.vec3d(ONE - v, v, ZERO), 4
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= ZERO and d5 <= d6:
        return wp.vec3d(ZERO, ZERO, ONE), 3
    vb = d5 * d2 - d1 * d6
    if vb <= ZERO and d2 >= ZERO and d6 <= ZERO:
        w = d2 / (d2 - d6)
        return wp.vec3d(ONE - w, ZERO, w), 6
    va = d3 * d6 - d5 * d4
    if va <= ZERO and (d4 - d3) >= ZERO and (d5 - d6) >= ZERO:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3d(ZERO, ONE - w, w), 5
    denom = ONE / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return wp.vec3d(ONE - v - w, v, w), 0


@wp.func
def skin_distance(field: SkinField, x: wp.vec3d, max_dist: wp.float64):
    """(phi [mm], unit gradient of phi) at x; (max_dist, 0) on the rim or with no skin near."""
    query = wp.mesh_query_point_no_sign(field.mesh, wp.vec3(float(x[0]), float(x[1]), float(x[2])), float(max_dist))
    if not query.result:
        return max_dist, wp.vec3d()
    f = query.face
    i0 = field.triangles[f, 0]
    i1 = field.triangles[f, 1]
    i2 = field.triangles[f, 2]
    bary, feature = closest_on_triangle(x, field.points[i0], field.points[i1], field.points[i2])
    rim = 0
    if feature == 1:
        rim = field.vertex_rim[i0]
    elif feature == 2:
        rim = field.vertex_rim[i1]
    elif feature == 3:
        rim = field.vertex_rim[i2]
    elif feature >= 4:
        rim = (field.tri_rim[f] >> (feature - 4)) & 1
    if rim != 0:
        return max_dist, wp.vec3d()
    p0 = field.points[i0]
    p1 = field.points[i1]
    p2 = field.points[i2]
    closest = bary[0] * p0 + bary[1] * p1 + bary[2] * p2
    pseudo = wp.normalize(wp.cross(p1 - p0, p2 - p0))
    if feature == 1:
        pseudo = field.normals[i0]
    elif feature == 2:
        pseudo = field.normals[i1]
    elif feature == 3:
        pseudo = field.normals[i2]
    elif feature >= 4:
        pseudo = field.edge_normals[f, feature - 4]
    offset = x - closest
    dist = wp.length(offset)
    if dist < TINY:
        return ZERO, pseudo
    if wp.dot(offset, pseudo) < ZERO:
        return -dist, -offset / dist
    return dist, offset / dist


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
    w = wp.vec4d(h * (-t3 + TWO * t2 - t), h * (wp.float64(3.0) * t3 - wp.float64(5.0) * t2 + TWO), h * (wp.float64(-3.0) * t3 + wp.float64(4.0) * t2 + t), h * (t3 - t2))
    dw = wp.vec4d(h * (wp.float64(-3.0) * t2 + wp.float64(4.0) * t - ONE), h * (wp.float64(9.0) * t2 - wp.float64(10.0) * t), h * (wp.float64(-9.0) * t2 + wp.float64(8.0) * t + ONE), h * (wp.float64(3.0) * t2 - TWO * t))
    return w, dw


@wp.func
def grid_cell(grid: SkinGrid, x: wp.vec3d):
    """The grid cell (ix, iy, iz) holding x, x's fractions in it, and whether its 4^3 stencil
    lies inside the grid."""
    g = (x - grid.origin) * grid.inv_h
    ix = int(wp.floor(g[0]))
    iy = int(wp.floor(g[1]))
    iz = int(wp.floor(g[2]))
    inside = not (ix < 1 or iy < 1 or iz < 1 or ix > grid.values.shape[0] - 3 or iy > grid.values.shape[1] - 3 or iz > grid.values.shape[2] - 3)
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


@wp.kernel
def sample_grid_kernel(
    # Model:
    field: SkinField,
    origin: wp.vec3d,
    h: wp.float64,
    # Outputs:
    values_out: wp.array3d(dtype=wp.float64),
):
    """Exact signed distance [mm] at every grid sample; RIM_VALUE on the open rim."""
    i, j, k = wp.tid()
    x = origin + h * wp.vec3d(wp.float64(i), wp.float64(j), wp.float64(k))
    phi, n = skin_distance(field, x, RIM_VALUE)
    values_out[i, j, k] = phi


@wp.func
def catmull_rom_second(t: wp.float64):
    """Second derivatives of the Catmull-Rom weights of samples -1, 0, 1, 2 at t in [0, 1)."""
    h = wp.float64(0.5)
    return wp.vec4d(h * (wp.float64(-6.0) * t + wp.float64(4.0)), h * (wp.float64(18.0) * t - wp.float64(10.0)), h * (wp.float64(-18.0) * t + wp.float64(8.0)), h * (wp.float64(6.0) * t - TWO))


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
                    v * ddx[a] * wy[b] * wz[c], xy, xz,
                    xy, v * wx[a] * ddy[b] * wz[c], yz,
                    xz, yz, v * wx[a] * wy[b] * ddz[c],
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
        block = (TWO * weight) * (wp.outer(normal, normal) + phi * grid_distance_hessian(grids[design_face[d]], x[d, i]))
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


@wp.kernel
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
