"""Warp kernels of the exact linear solve of a swept shell: K + C as a periodic block band.

A t-slice is the whole cross-section of the shell at one sample t_j: its free nodes (every u_i
but the fixed connector row, every h_k), P of them, B = 3P unknowns.  A tet spans two
neighbouring slices and the slices close around the cushion, so with the unknowns ordered slice
by slice, M = K + C (C the 3x3 contact blocks of the nodes) is block cyclic tridiagonal: the
diagonal blocks A_j = M[j, j], the neighbour blocks E_j = M[j+1, j] for j < S-1 and the seam
E_{S-1} = M[0, S-1].  Its block Cholesky factor L has the diagonal blocks L_j, the
sub-diagonal blocks L[j+1, j] (j < S-2) and a dense last block row L[S-1, j] (the seam's fill):

    L_j L_j^T = A_j - L[j, j-1] L[j, j-1]^T                      (j < S-1)
    L[j+1, j] = E_j L_j^-T                                       (j < S-2)
    L[S-1, j] = (M[S-1, j] - L[S-1, j-1] L[j, j-1]^T) L_j^-T     (j < S-1)
    L_{S-1} L_{S-1}^T = A_{S-1} - sum_j L[S-1, j] L[S-1, j]^T

Two ways to factor it, the same factor to round-off (``warpmask.sim.band.BandMethod``):

* **The serial walk** (:func:`serial_kernels`): the recurrences above, each design one thread
  block walking its slices in order: about 4 S B^3 flops to factor and 6 S B^2 to solve, one
  launch each, its running blocks kept in shared memory.  S steps one after another: a GPU runs
  one design's factor on one multiprocessor.
* **Cyclic reduction** (:func:`reduction_kernels`): each level takes out the slices at odd
  positions of the cycle left (each of them independent of the others), by the Schur complement
  on their two kept neighbours:

      L_e L_e^T = D_e,   W_l = L_e^-1 R_l^T,   W_r = L_e^-1 R_e
      D_l -= W_l^T W_l,   D_r -= W_r^T W_r,   R_l' = -W_l^T W_r   (the new coupling l -> r)

  with R_j = M[j, next(j)] the cycle's couplings; ceil(log2 S) levels leave slice 0 with a
  coupling onto itself (L_0 L_0^T = D_0 + R_0 + R_0^T).  About the same flops as the walk, but
  a level's slices are thread blocks of one launch: 2 launches a level and one to factor, 3 a
  level and one to solve (the eliminated slices' forward substitution, the kept slices' update,
  and on the way back the eliminated slices' x), each slice of every design in parallel.

Arrays (float64, a leading design axis D): band blocks (D, S, B, B) [N/mm]; both methods work in
place: ``lower`` holds M's diagonal blocks in and every slice's L_j out, and a solve's vector
(D, S, B, 1) b in and x out [N] then [mm].  The serial walk's ``sub`` and ``row`` hold L[j+1, j]
and L[S-1, j] (stored transposed) at index j + 1; the reduction's ``w`` (D, S, B, 2B) holds
[W_l | W_r] of a slice once eliminated ([. | R_j] before).
``slice_nodes`` (S, P) names the node of every slot, ``node_slot`` (N,) the slot of every node
(-1 for a fixed node) and ``node_slice`` (N,) its slice.  A block that is not positive definite
(exact contact blocks far from the equilibrium) gives NaNs, which the caller detects.
"""

import functools
from typing import NamedTuple

import warp as wp

from .elastic import lame, shape_gradients, tet_nodes


@wp.func
def band_gradient(g0: wp.vec3d, g1: wp.vec3d, g2: wp.vec3d, g3: wp.vec3d, a: int):
    if a == 0:
        return g0
    if a == 1:
        return g1
    if a == 2:
        return g2
    return g3


@wp.func
def add_to_band(
    diagonal_out: wp.array4d(dtype=wp.float64),
    upper_out: wp.array4d(dtype=wp.float64),
    seam_out: wp.array3d(dtype=wp.float64),
    d: int,
    ja: int,
    jb: int,
    row: int,
    col: int,
    value: wp.float64,
):
    """Add entry (row, col) of the block coupling a node of slice ``ja`` (row) to one of slice
    ``jb`` (col) into the band: A_j where both lie in slice j, U_j = K[j, j+1] (stored as the
    transpose of K[j+1, j]) where ja is the slice after jb's, the seam K[0, S-1] where ja is 0."""
    if ja == jb:
        wp.atomic_add(diagonal_out, d, ja, row, col, value)
    elif ja == 0:
        wp.atomic_add(seam_out, d, row, col, value)
    else:
        wp.atomic_add(upper_out, d, jb, col, row, value)


def band_stiffness(
    # Model:
    tets: wp.array2d(dtype=wp.int32),
    inv_dm: wp.array2d(dtype=wp.mat33d),
    volume: wp.array2d(dtype=wp.float64),
    young: wp.float64,
    poisson: wp.float64,
    node_slice: wp.array(dtype=wp.int32),
    node_slot: wp.array(dtype=wp.int32),
    # Outputs:
    diagonal_out: wp.array4d(dtype=wp.float64),
    upper_out: wp.array4d(dtype=wp.float64),
    seam_out: wp.array3d(dtype=wp.float64),
):
    """Accumulate K_ab = V (lam g_a g_b^T + mu (g_a . g_b) I + mu g_b g_a^T) [N/mm] of every pair
    of free nodes of a tet into K's band: A_j where both lie in slice j, U_j = K[j, j+1] (stored
    as the transpose of K[j+1, j]) where a lies in the slice after b's, the seam K[0, S-1] where
    a lies in slice 0 and b in the last (outputs zeroed)."""
    d, e = wp.tid()
    t = tet_nodes(tets, e)
    g0, g1, g2, g3 = shape_gradients(inv_dm[d, e])
    mu, lam = lame(young, poisson)
    vol = volume[d, e]
    slices = diagonal_out.shape[1]
    for a in range(4):
        sa = node_slot[t[a]]
        if sa >= 0:
            ga = band_gradient(g0, g1, g2, g3, a)
            ja = node_slice[t[a]]
            for b in range(4):
                sb = node_slot[t[b]]
                jb = node_slice[t[b]]
                if sb >= 0 and (ja == jb or ja == (jb + 1) % slices):
                    gb = band_gradient(g0, g1, g2, g3, b)
                    k = vol * (
                        lam * wp.outer(ga, gb)
                        + mu * wp.dot(ga, gb) * wp.identity(n=3, dtype=wp.float64)
                        + mu * wp.outer(gb, ga)
                    )
                    for r in range(3):
                        for c in range(3):
                            add_to_band(diagonal_out, upper_out, seam_out, d, ja, jb, 3 * sa + r, 3 * sb + c, k[r, c])


# The Newton step's K: never differentiated.
band_stiffness_kernel = wp.kernel(band_stiffness, enable_backward=False)
# K on a tape, for the tape gradient through a fixed-iteration solve only: its backward kernel is
# most of this module's GPU build (NVRTC), so it lives in a module built only where a tape needs it.
band_stiffness_taped_kernel = wp.kernel(band_stiffness, module="warpmask.kernels.band_stiffness_taped")


@wp.kernel
def band_diagonal_kernel(
    # Inputs:
    stiffness: wp.array4d(dtype=wp.float64),
    contact_block: wp.array2d(dtype=wp.mat33d),
    slice_nodes: wp.array2d(dtype=wp.int32),
    # Outputs:
    diagonal_out: wp.array4d(dtype=wp.float64),
):
    """A_j = K_j + C_j: one row of a slice's diagonal block, its node's contact block added."""
    d, s, row = wp.tid()
    a = row // 3
    cb = contact_block[d, slice_nodes[s, a]]
    for c in range(diagonal_out.shape[3]):
        v = stiffness[d, s, row, c]
        if c // 3 == a:
            v += cb[row - 3 * a, c - 3 * a]
        diagonal_out[d, s, row, c] = v


@wp.kernel
def gather_kernel(
    # Inputs:
    slice_nodes: wp.array2d(dtype=wp.int32),
    r: wp.array2d(dtype=wp.vec3d),
    # Outputs:
    out: wp.array4d(dtype=wp.float64),
):
    """A nodal vector (D, N) in the band's order (D, S, B, 1)."""
    d, s, a = wp.tid()
    v = r[d, slice_nodes[s, a]]
    for c in range(3):
        out[d, s, 3 * a + c, 0] = v[c]


@wp.kernel
def scatter_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    slice_nodes: wp.array2d(dtype=wp.int32),
    x: wp.array4d(dtype=wp.float64),
    # Outputs:
    out: wp.array2d(dtype=wp.vec3d),
):
    """A vector in the band's order (D, S, B, 1) back on its nodes (D, N); zero for a design
    with ``running[d] == 0`` (fixed nodes are left as they are: zero)."""
    d, s, a = wp.tid()
    v = wp.vec3d()
    if running[d] != 0:
        v = wp.vec3d(x[d, s, 3 * a, 0], x[d, s, 3 * a + 1, 0], x[d, s, 3 * a + 2, 0])
    out[d, slice_nodes[s, a]] = v


@wp.kernel(enable_backward=False)
def finite_kernel(
    # Inputs:
    running: wp.array(dtype=wp.int32),
    lower: wp.array4d(dtype=wp.float64),
    # Outputs:
    finite_out: wp.array(dtype=wp.int32),
):
    """finite_out[d] = 0 where a diagonal entry of design d's factor is not finite (a block that
    was not positive definite) or design d is not running (``finite_out`` filled with 1)."""
    d, s, j = wp.tid()
    v = lower[d, s, j, j]
    if running[d] == 0 or not wp.isfinite(v) or v <= wp.float64(0.0):
        finite_out[d] = 0


class SerialKernels(NamedTuple):
    """The serial walk's tile kernels of one slice size (one Warp module)."""

    factor: wp.Kernel
    solve: wp.Kernel


@functools.cache
def serial_kernels(unknowns: int) -> SerialKernels:
    """The tile kernels that factor and solve each running design's band in one thread block,
    walking its slices in order, for slices of ``unknowns`` (never taped: TapedBand solves its
    adjoint).

    The factor keeps six B x B tiles in shared memory (28.8 kB each at B = 60), every transpose
    an alias of one: ``sub`` and ``row`` are stored transposed, and the factor and triangular
    solves work in place.  Both work in place on their blocks: ``lower`` holds M's diagonal
    blocks in and L's out, and the solve's ``x`` b in and x out (y, the forward substitution's
    result, in between)."""
    size = unknowns
    module = f"warpmask.kernels.band_serial_{size}"

    @wp.kernel(module=module, enable_backward=False)
    def factor_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        upper: wp.array4d(dtype=wp.float64),
        seam: wp.array3d(dtype=wp.float64),
        # Outputs (lower: the diagonal blocks in, L_j out):
        lower: wp.array4d(dtype=wp.float64),
        sub_out: wp.array4d(dtype=wp.float64),
        row_out: wp.array4d(dtype=wp.float64),
    ):
        d = wp.tid()
        if running[d] == 0:
            return
        slices = lower.shape[1]
        last = wp.tile_load(lower[d, slices - 1], shape=(size, size), storage="shared")
        x = wp.tile_zeros(shape=(size, size), dtype=wp.float64, storage="shared")
        y = wp.tile_zeros(shape=(size, size), dtype=wp.float64, storage="shared")
        for j in range(slices - 1):
            # L[j, j-1]^T and L[S-1, j-1]^T, zero for j = 0 (whatever index 0 holds).
            first = wp.where(j > 0, wp.float64(1.0), wp.float64(0.0))
            sub_t = wp.tile_load(sub_out[d, j], shape=(size, size), storage="shared")
            row_t = wp.tile_load(row_out[d, j], shape=(size, size), storage="shared")
            g = wp.tile_load(lower[d, j], shape=(size, size), storage="shared")
            wp.tile_matmul(wp.tile_transpose(sub_t), sub_t, g, alpha=-first, beta=wp.float64(1.0))
            wp.tile_cholesky_inplace(g)
            wp.tile_store(lower[d, j], g)
            # L[j+1, j]^T = L_j^-1 K[j, j+1]; K[S-2, S-1] lies in the last block column instead.
            wp.tile_assign(
                x,
                wp.tile_load(upper[d, j], shape=(size, size))
                * wp.where(j < slices - 2, wp.float64(1.0), wp.float64(0.0)),
            )
            wp.tile_lower_solve_inplace(g, x)
            wp.tile_store(sub_out[d, j + 1], x)
            # L[S-1, j]^T = L_j^-1 (M[j, S-1] - L[j, j-1] L[S-1, j-1]^T); M[j, S-1] is the seam for
            # j = 0, K[S-2, S-1] for j = S-2 and zero between.
            wp.tile_assign(
                y,
                wp.tile_load(seam[d], shape=(size, size)) * wp.where(j == 0, wp.float64(1.0), wp.float64(0.0))
                + wp.tile_load(upper[d, j], shape=(size, size))
                * wp.where(j == slices - 2, wp.float64(1.0), wp.float64(0.0)),
            )
            wp.tile_matmul(wp.tile_transpose(sub_t), row_t, y, alpha=-first, beta=wp.float64(1.0))
            wp.tile_lower_solve_inplace(g, y)
            wp.tile_store(row_out[d, j + 1], y)
            wp.tile_matmul(wp.tile_transpose(y), y, last, alpha=-1.0, beta=1.0)
        wp.tile_cholesky_inplace(last)
        wp.tile_store(lower[d, slices - 1], last)

    @wp.kernel(module=module, enable_backward=False)
    def solve_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        lower: wp.array4d(dtype=wp.float64),
        sub: wp.array4d(dtype=wp.float64),
        row: wp.array4d(dtype=wp.float64),
        # Outputs (b in, x out):
        x: wp.array4d(dtype=wp.float64),
    ):
        d = wp.tid()
        if running[d] == 0:
            return
        slices = lower.shape[1]
        # Forward: L y = b, slice by slice, y_j over b_j; the last slice gathers the seam's row.
        last = wp.tile_load(x[d, slices - 1], shape=(size, 1), storage="shared")
        for j in range(slices - 1):
            first = wp.where(j > 0, wp.float64(1.0), wp.float64(0.0))
            v = wp.tile_load(x[d, j], shape=(size, 1), storage="shared")
            y_prev = wp.tile_load(x[d, wp.max(j - 1, 0)], shape=(size, 1))  # y_{j-1}; weighted 0 for j = 0
            sub_t = wp.tile_load(sub[d, j], shape=(size, size), storage="shared")  # L[j, j-1]^T
            wp.tile_matmul(wp.tile_transpose(sub_t), y_prev, v, alpha=-first, beta=wp.float64(1.0))
            y = wp.tile_lower_solve(wp.tile_load(lower[d, j], shape=(size, size), storage="shared"), v)
            wp.tile_store(x[d, j], y)
            row_t = wp.tile_load(row[d, j + 1], shape=(size, size), storage="shared")  # L[S-1, j]^T
            wp.tile_matmul(wp.tile_transpose(row_t), y, last, alpha=-1.0, beta=1.0)
        l_last = wp.tile_load(lower[d, slices - 1], shape=(size, size), storage="shared")
        x_last = wp.tile_upper_solve(wp.tile_transpose(l_last), wp.tile_lower_solve(l_last, last))
        wp.tile_store(x[d, slices - 1], x_last)
        # Backward: L^T x = y, from the slice before the last down to the first.
        for k in range(slices - 1):
            j = slices - 2 - k
            v = wp.tile_load(x[d, j], shape=(size, 1), storage="shared")  # y_j
            x_next = wp.tile_load(x[d, j + 1], shape=(size, 1))  # x_{j+1} (sub is zero for j = S-2)
            wp.tile_matmul(wp.tile_load(sub[d, j + 1], shape=(size, size)), x_next, v, alpha=-1.0, beta=1.0)
            wp.tile_matmul(wp.tile_load(row[d, j + 1], shape=(size, size)), x_last, v, alpha=-1.0, beta=1.0)
            lj = wp.tile_load(lower[d, j], shape=(size, size), storage="shared")
            wp.tile_store(x[d, j], wp.tile_upper_solve(wp.tile_transpose(lj), v))

    return SerialKernels(factor_kernel, solve_kernel)


def reduction_levels(slices: int) -> list[tuple[int, int]]:
    """The cyclic reduction's levels for a cycle of ``slices``: (stride, count) per level, the
    ``count`` slices still in the cycle being those at multiples of ``stride``; each level takes
    out the ones at odd positions, ``count // 2`` of them, down to one slice."""
    levels, stride, count = [], 1, slices
    while count > 1:
        levels.append((stride, count))
        stride, count = 2 * stride, (count + 1) // 2
    return levels


class ReductionKernels(NamedTuple):
    """The cyclic reduction's tile kernels of one slice size (one Warp module): the factor's
    ``eliminate`` and ``update`` per level and ``last``; the solve's ``substitute`` and
    ``forward`` per level, ``solve_last``, and ``backward`` per level in reverse."""

    eliminate: wp.Kernel
    update: wp.Kernel
    last: wp.Kernel
    substitute: wp.Kernel
    forward: wp.Kernel
    solve_last: wp.Kernel
    backward: wp.Kernel


@functools.cache
def reduction_kernels(unknowns: int) -> ReductionKernels:
    """The cyclic reduction's tile kernels for slices of ``unknowns``, one module of their own
    (never taped: TapedBand solves its adjoint).  Each thread block handles one slice of one
    design; a level's slices are independent, so one design's factor takes a launch pair per
    level (ceil(log2 S) of them) instead of a walk of S steps in one thread block.

    ``w`` (D, S, B, 2B) holds a slice's [W_l | W_r] once it is eliminated and [. | R_j] while it
    is in the cycle: one triangular solve gives both W of a slice.  The solve first replaces an
    eliminated slice's b_e by y_e = L_e^-1 b_e (``substitute``), so that the kept slices'
    update and the way back need no other forward substitution."""
    size, double = unknowns, 2 * unknowns  # tile shapes are compile-time constants
    module = f"warpmask.kernels.band_reduction_{size}"  # offset (0, size): W_r and R_j in a slice's ``w``

    @wp.func
    def neighbours(p: int, stride: int, count: int):
        """Slice indices of the left and right neighbours of position p of a level's cycle."""
        return ((p + count - 1) % count) * stride, ((p + 1) % count) * stride

    @wp.func
    def eliminated_neighbours(p: int, stride: int, count: int):
        """The eliminated neighbours of even position p (slices, left and right) and whether
        each exists (1.0 or 0.0): the left of position 0 does not for an odd count, nor the right
        of the last.  A missing one is replaced by the other and weighted 0, so every block takes
        the same path and reads no slice that its launch writes."""
        left, right = neighbours(p, stride, count)
        right_exists = p + 1 < count
        left_exists = ((p + count - 1) % count) % 2 == 1
        return (
            wp.where(left_exists, left, right),
            wp.where(right_exists, right, left),
            wp.where(left_exists, wp.float64(1.0), wp.float64(0.0)),
            wp.where(right_exists, wp.float64(1.0), wp.float64(0.0)),
        )

    @wp.kernel(module=module, enable_backward=False)
    def eliminate_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        stride: int,
        count: int,
        # Outputs (lower: D_e in, L_e out; w: [. | R_e] in, [W_l | W_r] out):
        lower: wp.array4d(dtype=wp.float64),
        w: wp.array4d(dtype=wp.float64),
    ):
        """Slice e at an odd position: L_e L_e^T = D_e, [W_l | W_r] = L_e^-1 [R_l^T | R_e]."""
        d, k = wp.tid()
        if running[d] == 0:
            return
        p = 2 * k + 1
        e = p * stride
        left = (p - 1) * stride
        g = wp.tile_load(lower[d, e], shape=(size, size), storage="shared")
        wp.tile_cholesky_inplace(g)
        wp.tile_store(lower[d, e], g)
        rhs = wp.tile_zeros(shape=(size, double), dtype=wp.float64, storage="shared")
        r_left = wp.tile_load(w[d, left], shape=(size, size), offset=(0, size), storage="shared")
        wp.tile_assign(rhs, wp.tile_transpose(r_left))
        wp.tile_assign(rhs, wp.tile_load(w[d, e], shape=(size, size), offset=(0, size)), offset=(0, size))
        wp.tile_lower_solve_inplace(g, rhs)
        wp.tile_store(w[d, e], rhs)

    @wp.kernel(module=module, enable_backward=False)
    def update_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        stride: int,
        count: int,
        # Outputs (lower: D_i; w: the eliminated slices' [W_l | W_r] in, R_i' out):
        lower: wp.array4d(dtype=wp.float64),
        w: wp.array4d(dtype=wp.float64),
    ):
        """Slice i at an even position: the Schur complement of its eliminated neighbours,
        D_i -= W_l(e_r)^T W_l(e_r) + W_r(e_l)^T W_r(e_l), and its coupling to the next slice
        kept, R_i' = -W_l(e_r)^T W_r(e_r) (R_i itself where no slice follows at this level: the
        last position of an odd count)."""
        d, k = wp.tid()
        if running[d] == 0:
            return
        p = 2 * k
        i = p * stride
        left_slice, right_slice, has_left, has_right = eliminated_neighbours(p, stride, count)
        g = wp.tile_load(lower[d, i], shape=(size, size), storage="shared")
        a = wp.tile_load(w[d, right_slice], shape=(size, size), storage="shared")  # W_l(e_r)
        wp.tile_matmul(wp.tile_transpose(a), a, g, alpha=-has_right, beta=wp.float64(1.0))
        c = wp.tile_load(w[d, left_slice], shape=(size, size), offset=(0, size), storage="shared")  # W_r(e_l)
        wp.tile_matmul(wp.tile_transpose(c), c, g, alpha=-has_left, beta=wp.float64(1.0))
        wp.tile_store(lower[d, i], g)
        b = wp.tile_load(w[d, right_slice], shape=(size, size), offset=(0, size), storage="shared")  # W_r(e_r)
        r = wp.tile_load(w[d, i], shape=(size, size), offset=(0, size), storage="shared")
        wp.tile_matmul(wp.tile_transpose(a), b, r, alpha=-has_right, beta=wp.float64(1.0) - has_right)
        wp.tile_store(w[d, i], r, offset=(0, size))

    @wp.kernel(module=module, enable_backward=False)
    def last_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        w: wp.array4d(dtype=wp.float64),
        # Outputs:
        lower: wp.array4d(dtype=wp.float64),
    ):
        """The one slice left (slice 0), its coupling a loop onto itself: L_0 L_0^T = D_0 + R_0 + R_0^T."""
        d = wp.tid()
        if running[d] == 0:
            return
        g = wp.tile_load(lower[d, 0], shape=(size, size), storage="shared")
        r = wp.tile_load(w[d, 0], shape=(size, size), offset=(0, size), storage="shared")
        wp.tile_assign(g, g + r + wp.tile_transpose(r))
        wp.tile_cholesky_inplace(g)
        wp.tile_store(lower[d, 0], g)

    @wp.kernel(module=module, enable_backward=False)
    def substitute_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        stride: int,
        lower: wp.array4d(dtype=wp.float64),
        # Outputs (b_e in, y_e out):
        x: wp.array4d(dtype=wp.float64),
    ):
        """Slice e at an odd position: y_e = L_e^-1 b_e."""
        d, k = wp.tid()
        if running[d] == 0:
            return
        e = (2 * k + 1) * stride
        v = wp.tile_load(x[d, e], shape=(size, 1), storage="shared")
        wp.tile_lower_solve_inplace(wp.tile_load(lower[d, e], shape=(size, size), storage="shared"), v)
        wp.tile_store(x[d, e], v)

    @wp.kernel(module=module, enable_backward=False)
    def forward_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        stride: int,
        count: int,
        w: wp.array4d(dtype=wp.float64),
        # Outputs (b of the slices kept, in place):
        x: wp.array4d(dtype=wp.float64),
    ):
        """Slice i at an even position: b_i -= W_l(e_r)^T y_er + W_r(e_l)^T y_el."""
        d, k = wp.tid()
        if running[d] == 0:
            return
        p = 2 * k
        i = p * stride
        left_slice, right_slice, has_left, has_right = eliminated_neighbours(p, stride, count)
        v = wp.tile_load(x[d, i], shape=(size, 1), storage="shared")
        a = wp.tile_load(w[d, right_slice], shape=(size, size), storage="shared")
        y = wp.tile_load(x[d, right_slice], shape=(size, 1))
        wp.tile_matmul(wp.tile_transpose(a), y, v, alpha=-has_right, beta=wp.float64(1.0))
        c = wp.tile_load(w[d, left_slice], shape=(size, size), offset=(0, size), storage="shared")
        z = wp.tile_load(x[d, left_slice], shape=(size, 1))
        wp.tile_matmul(wp.tile_transpose(c), z, v, alpha=-has_left, beta=wp.float64(1.0))
        wp.tile_store(x[d, i], v)

    @wp.kernel(module=module, enable_backward=False)
    def solve_last_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        lower: wp.array4d(dtype=wp.float64),
        # Outputs:
        x: wp.array4d(dtype=wp.float64),
    ):
        """x_0 = (L_0 L_0^T)^-1 b_0."""
        d = wp.tid()
        if running[d] == 0:
            return
        v = wp.tile_load(x[d, 0], shape=(size, 1), storage="shared")
        wp.tile_cholesky_solve_inplace(wp.tile_load(lower[d, 0], shape=(size, size), storage="shared"), v)
        wp.tile_store(x[d, 0], v)

    @wp.kernel(module=module, enable_backward=False)
    def backward_kernel(
        # Inputs:
        running: wp.array(dtype=wp.int32),
        stride: int,
        count: int,
        lower: wp.array4d(dtype=wp.float64),
        w: wp.array4d(dtype=wp.float64),
        # Outputs (y_e in, x_e out):
        x: wp.array4d(dtype=wp.float64),
    ):
        """Slice e at an odd position: x_e = L_e^-T (y_e - W_l x_l - W_r x_r)."""
        d, k = wp.tid()
        if running[d] == 0:
            return
        p = 2 * k + 1
        e = p * stride
        e_left, e_right = neighbours(p, stride, count)
        v = wp.tile_load(x[d, e], shape=(size, 1), storage="shared")
        wp.tile_matmul(
            wp.tile_load(w[d, e], shape=(size, size)),
            wp.tile_load(x[d, e_left], shape=(size, 1)),
            v,
            alpha=wp.float64(-1.0),
            beta=wp.float64(1.0),
        )
        wp.tile_matmul(
            wp.tile_load(w[d, e], shape=(size, size), offset=(0, size)),
            wp.tile_load(x[d, e_right], shape=(size, 1)),
            v,
            alpha=wp.float64(-1.0),
            beta=wp.float64(1.0),
        )
        g = wp.tile_load(lower[d, e], shape=(size, size), storage="shared")
        wp.tile_upper_solve_inplace(wp.tile_transpose(g), v)
        wp.tile_store(x[d, e], v)

    return ReductionKernels(
        eliminate_kernel,
        update_kernel,
        last_kernel,
        substitute_kernel,
        forward_kernel,
        solve_last_kernel,
        backward_kernel,
    )


@wp.kernel(enable_backward=False)
def band_coupling_kernel(
    # Inputs:
    upper: wp.array4d(dtype=wp.float64),
    seam: wp.array3d(dtype=wp.float64),
    # Outputs:
    w_out: wp.array4d(dtype=wp.float64),
):
    """The cycle's couplings R_j = M[j, j+1 mod S] into the right half of the reduction's blocks
    (D, S, B, 2B): U_j for j < S-1 and the seam's transpose M[S-1, 0] for the last (one row of a
    slice a thread)."""
    d, s, row = wp.tid()
    slices, size = upper.shape[1], upper.shape[3]
    for c in range(size):
        if s < slices - 1:
            w_out[d, s, row, size + c] = upper[d, s, row, c]
        else:
            w_out[d, s, row, size + c] = seam[d, c, row]


@wp.kernel(enable_backward=False)  # itself a backward pass
def band_matrix_grad_kernel(
    # Inputs:
    rhs_grad: wp.array4d(dtype=wp.float64),
    x: wp.array4d(dtype=wp.float64),
    # Outputs:
    rhs_grad_out: wp.array4d(dtype=wp.float64),
    diagonal_grad: wp.array4d(dtype=wp.float64),
    upper_grad: wp.array4d(dtype=wp.float64),
    seam_grad: wp.array3d(dtype=wp.float64),
):
    """The adjoint of x = M^-1 b, given b_bar = M^-1 x_bar (``rhs_grad``, (D, S, B, 1)) and x
    (D, S, B, 1): b_bar added into ``rhs_grad_out`` and dL/dM = -b_bar x^T into the blocks M is
    stored in.  A_j gets
    -b_bar_j x_j^T; U_j = M[j, j+1] stands for M[j+1, j] = U_j^T too, so it gets
    -(b_bar_j x_{j+1}^T + x_j b_bar_{j+1}^T) (j < S-1); the seam M[0, S-1] likewise with slices
    0 and S-1.  One thread a row of a slice, added into the gradients."""
    d, s, row = wp.tid()
    slices = x.shape[1]
    b_row = rhs_grad[d, s, row, 0]
    x_row = x[d, s, row, 0]
    rhs_grad_out[d, s, row, 0] += b_row
    for c in range(x.shape[2]):
        diagonal_grad[d, s, row, c] -= b_row * x[d, s, c, 0]
        if s < slices - 1:
            upper_grad[d, s, row, c] -= b_row * x[d, s + 1, c, 0] + x_row * rhs_grad[d, s + 1, c, 0]
        if s == 0:
            seam_grad[d, row, c] -= b_row * x[d, slices - 1, c, 0] + x_row * rhs_grad[d, slices - 1, c, 0]
