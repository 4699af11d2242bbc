"""The exact linear solve of a swept shell: K + C factored as a periodic block band.

Each t-slice of the shell couples only to its two neighbours, so K + C (C the contact blocks) is
block cyclic tridiagonal in the slices (``kernels/band_solve.py``).  :class:`BandFactor` assembles
K's band once per rest shape, factors K + C once per Newton step (a block Cholesky by the
:class:`BandMethod` of the solver's settings: the serial walk on the CPU, cyclic reduction on a
GPU) and solves with the factor: the Newton step of the linear model is then exact, with no PCG
iteration.  The Neo-Hookean model's projected Hessian H+(x) is assembled into a band
of its own every Newton step and factored the same way (an exact step again); for its exact
Hessian the factor of K + C preconditions the PCG.

Shapes: D designs, S slices, P free nodes a slice, B = 3P unknowns a slice; blocks [N/mm].
"""

from __future__ import annotations

import enum
import functools

import numpy as np
import warp as wp

from warpmask.kernels import band_neohookean
from warpmask.kernels import band_solve as band_kernels

# The factor keeps six B x B float64 tiles in shared memory (a thread block's, 256 kB at most on
# the CPU, 227 kB on an H100): 64 unknowns a slice (21 free nodes) is the largest that fits.
BAND_MAX_UNKNOWNS = 64
# Threads of a band tile kernel's block (SolverSettings.band_block_dim): on an H200 the serial walk
# factors 1.8x faster with 128 than with 64 for one design and 1.9x for 256 designs, 256 threads
# slower than 128 (docs/bench/band_block_dims_h200.json); the cyclic reduction runs at 128 too,
# its other sizes not yet timed on a GPU.  On the CPU one thread runs a block whatever its size.
BLOCK_DIM = 128


class BandMethod(enum.Enum):
    """How a design's band is factored and solved (``kernels/band_solve.py``); both give the
    same factor to round-off."""

    AUTO = "auto"  # the cyclic reduction on a GPU, the serial walk on the CPU
    SERIAL = "serial"  # one thread block walks the S slices in order: fewest loads, one launch
    CYCLIC_REDUCTION = "cyclic-reduction"  # a level's slices in parallel: ceil(log2 S) levels


class BandLayout:
    """Which slot of which t-slice every free node of a swept shell fills (device arrays).

    ``slice_nodes`` (S, P) int32: the node of each slot (free nodes, in (h, u) order);
    ``node_slice`` and ``node_slot`` (N,) int32: each node's slice and slot (-1: fixed).
    """

    def __init__(self, topology, device):
        ijk = topology.node_ijk
        nodes = np.stack([_slice_nodes(topology, j) for j in range(topology.resolution.n_t)])  # (S, P)
        slot = np.full(ijk.shape[0], -1, dtype=np.int32)
        slot[nodes] = np.arange(nodes.shape[1])[None, :]
        self.slices, self.nodes_per_slice = nodes.shape
        self.unknowns = 3 * nodes.shape[1]
        self.slice_nodes_np = nodes
        self.slice_nodes = wp.array(nodes.astype(np.int32), dtype=wp.int32, device=device)
        self.node_slice = wp.array(ijk[:, 1].astype(np.int32), dtype=wp.int32, device=device)
        self.node_slot = wp.array(slot, dtype=wp.int32, device=device)


def band_fits(topology) -> bool:
    """Whether a swept shell's band can be factored: at least 3 slices (a cycle of neighbours)
    and at most :data:`BAND_MAX_UNKNOWNS` unknowns a slice."""
    return topology.resolution.n_t >= 3 and slice_unknowns(topology) <= BAND_MAX_UNKNOWNS


@functools.cache
def band_check(device: str, unknowns: int, method: BandMethod, block_dim: int = BLOCK_DIM) -> str | None:
    """None where the band's kernels (by ``method``, not AUTO, in thread blocks of ``block_dim``)
    factor and solve a random periodic band of 5 slices of ``unknowns`` on ``device`` to round-off
    (against LAPACK); else why not, in one line.

    A solver checks once per device and slice size before it relies on the band: a device on
    which the tile kernels do not build, launch or agree falls back to the block-Jacobi PCG
    instead of returning wrong steps.
    """
    rng = np.random.default_rng(0)
    dense, diagonal, upper, seam = random_band(rng, 1, 5, unknowns)  # 5: odd and even levels
    rhs = rng.normal(size=(1, 5, unknowns, 1))
    try:
        x = solve_band(device, diagonal, upper, seam, rhs, method=method, block_dim=block_dim)[0]
    except Exception as error:  # any failure to build or launch them means: do not use them here
        return f"the band kernels failed on {device}: {type(error).__name__}: {str(error).splitlines()[0]}"
    expected = np.linalg.solve(dense[0], rhs.reshape(-1))
    error = np.linalg.norm(x.reshape(-1) - expected) / np.linalg.norm(expected)
    if not error <= 1e-10:
        return f"the band kernels' solve on {device} is off by {error:.1e} (relative) from LAPACK's"
    return None


def random_band(rng, designs: int, slices: int, size: int, *, indefinite=()):
    """A random symmetric periodic block band, positive definite but for the designs in
    ``indefinite``: the dense matrices (D, n, n) and the diagonal, upper and seam blocks."""
    n = slices * size
    dense = np.zeros((designs, n, n))
    block = lambda j: slice(j * size, (j + 1) * size)  # noqa: E731
    for d in range(designs):
        for j in range(slices):
            a = rng.normal(size=(size, size))
            shift = -4.0 * size if d in indefinite and j == slices // 2 else 6.0 * size
            dense[d, block(j), block(j)] = a @ a.T + shift * np.eye(size)
            e = rng.normal(size=(size, size))
            k = (j + 1) % slices
            dense[d, block(k), block(j)] += e
            dense[d, block(j), block(k)] += e.T
    diagonal = np.stack([[dense[d, block(j), block(j)] for j in range(slices)] for d in range(designs)])
    upper = np.zeros_like(diagonal)
    for j in range(slices - 1):
        upper[:, j] = dense[:, block(j), block(j + 1)]
    return dense, diagonal, upper, dense[:, block(0), block(slices - 1)]


def solve_band(
    device, diagonal, upper, seam, rhs, running=None, method: BandMethod = BandMethod.AUTO, block_dim: int = BLOCK_DIM
):
    """Factor and solve bands given as NumPy blocks ((D, S, B, B), (D, S, B, B), (D, B, B),
    (D, S, B, 1)) with the band's kernels on ``device`` (by ``method``, thread blocks of
    ``block_dim``): x (D, S, B, 1; zero for a
    design not running) and per design (D,) 1 where it is running and its factor is finite and
    positive (``kernels/band_solve.py``'s ``finite_kernel``), else 0."""
    designs = diagonal.shape[0]
    f = lambda a: wp.array(np.ascontiguousarray(a), dtype=wp.float64, device=device)  # noqa: E731
    run = np.ones(designs, dtype=bool) if running is None else np.asarray(running, dtype=bool)
    run = wp.array(run.astype(np.int32), dtype=wp.int32, device=device)
    method = band_method(method, device)
    lower, x = f(diagonal), f(rhs)
    blocks = factor_blocks(method, *diagonal.shape[:3], device)
    factor_band(method, run, lower, f(upper), f(seam), blocks, block_dim=block_dim)
    solve_factored(method, run, lower, blocks, x, block_dim=block_dim)
    finite = wp.ones(designs, dtype=wp.int32, device=device)
    wp.launch(band_kernels.finite_kernel, dim=lower.shape[:3], inputs=[run, lower], outputs=[finite], device=device)
    return np.where(run.numpy()[:, None, None, None] != 0, x.numpy(), 0.0), finite.numpy()


def band_method(method: BandMethod, device) -> BandMethod:
    """The method that runs for ``method`` on ``device``: AUTO is the cyclic reduction on a GPU
    and the serial walk on the CPU."""
    if method is not BandMethod.AUTO:
        return method
    return BandMethod.CYCLIC_REDUCTION if wp.get_device(device).is_cuda else BandMethod.SERIAL


def factor_band(method: BandMethod, running, lower, upper, seam, blocks, *, block_dim=BLOCK_DIM, record_tape=True):
    """Factor the cyclic band M of every running design in place (``kernels/band_solve.py``):
    ``lower`` (D, S, B, B) holds M's diagonal blocks in and every slice's Cholesky factor L_j
    out; ``upper`` (D, S, B, B) and ``seam`` (D, B, B) M's other blocks; ``blocks`` the method's
    :func:`factor_blocks` (SERIAL: L's sub-diagonal and last-row blocks; CYCLIC_REDUCTION:
    [W_l | W_r] a slice, the couplings written in first).  The serial walk is one
    launch; the cyclic reduction two a level (``ceil(log2 S)`` levels) and one for the last slice."""
    designs, slices, size = lower.shape[:3]
    launch = functools.partial(wp.launch_tiled, block_dim=block_dim, device=lower.device, record_tape=record_tape)
    if method is BandMethod.SERIAL:
        serial = band_kernels.serial_kernels(size).factor
        launch(serial, dim=[designs], inputs=[running, upper, seam], outputs=[lower, *blocks])
        return
    kernels, (w,) = band_kernels.reduction_kernels(size), blocks
    wp.launch(
        band_kernels.band_coupling_kernel,
        dim=lower.shape[:3],
        inputs=[upper, seam],
        outputs=[w],
        device=lower.device,
        record_tape=record_tape,
    )
    for stride, count in band_kernels.reduction_levels(slices):
        level = [running, stride, count]
        launch(kernels.eliminate, dim=[designs, count // 2], inputs=level, outputs=[lower, w])
        launch(kernels.update, dim=[designs, (count + 1) // 2], inputs=level, outputs=[lower, w])
    launch(kernels.last, dim=[designs], inputs=[running, w], outputs=[lower])


def solve_factored(method: BandMethod, running, lower, blocks, x, *, block_dim=BLOCK_DIM, record_tape=True):
    """x <- M^-1 x in place (``x`` (D, S, B, 1), b in, x out) for the running designs, with the
    factor :func:`factor_band` left in ``lower`` and ``blocks`` by the same ``method``: one
    launch for the serial walk; for the cyclic reduction two launches a level down (the
    eliminated slices' forward substitution, then the kept slices' update), one for the last
    slice and one a level back up."""
    designs, slices, size = lower.shape[:3]
    launch = functools.partial(wp.launch_tiled, block_dim=block_dim, device=lower.device, record_tape=record_tape)
    if method is BandMethod.SERIAL:
        serial = band_kernels.serial_kernels(size).solve
        launch(serial, dim=[designs], inputs=[running, lower, *blocks], outputs=[x])
        return
    kernels, (w,) = band_kernels.reduction_kernels(size), blocks
    levels = band_kernels.reduction_levels(slices)
    for stride, count in levels:
        launch(kernels.substitute, dim=[designs, count // 2], inputs=[running, stride, lower], outputs=[x])
        launch(kernels.forward, dim=[designs, (count + 1) // 2], inputs=[running, stride, count, w], outputs=[x])
    launch(kernels.solve_last, dim=[designs], inputs=[running, lower], outputs=[x])
    for stride, count in reversed(levels):
        launch(kernels.backward, dim=[designs, count // 2], inputs=[running, stride, count, lower, w], outputs=[x])


def factor_blocks(method: BandMethod, designs: int, slices: int, size: int, device) -> tuple:
    """The zeroed blocks of a factor by ``method`` (not AUTO) beside ``lower``: the serial walk's
    two (D, S, B, B) (L's sub-diagonal and last-row blocks), the reduction's one (D, S, B, 2B)
    ([W_l | W_r] a slice)."""
    if method is BandMethod.SERIAL:
        return tuple(wp.zeros((designs, slices, size, size), dtype=wp.float64, device=device) for _ in range(2))
    return (wp.zeros((designs, slices, size, 2 * size), dtype=wp.float64, device=device),)


def slice_unknowns(topology) -> int:
    """Unknowns of one t-slice of a swept shell (every slice has the same free nodes)."""
    return 3 * _slice_nodes(topology, 0).size


def _slice_nodes(topology, j: int) -> np.ndarray:
    """The free nodes of t-slice j, in (h, u) order."""
    return np.flatnonzero(~topology.fixed & (topology.node_ijk[:, 1] == j))


def assemble_stiffness(
    solver, layout: BandLayout, diagonal: wp.array, upper: wp.array, seam: wp.array, *, taped: bool = False
) -> None:
    """K's band of the solver's rest shape into ``diagonal``, ``upper`` (D, S, B, B) and ``seam``
    (D, B, B) [N/mm] (zeroed).  ``taped``: with the kernel that has a backward, for a tape that
    records the launch, so gradients reach the rest shape."""
    m = solver.model
    wp.launch(
        band_kernels.band_stiffness_taped_kernel if taped else band_kernels.band_stiffness_kernel,
        dim=(m.design_count, m.tet_count),
        inputs=[*solver._tet_inputs(), layout.node_slice, layout.node_slot],
        outputs=[diagonal, upper, seam],
        device=m.device,
    )


class BandFactor:
    """K's band of a solver's rest shape (assembled again by :meth:`set_rest`), and the factor of
    K + C (preallocated buffers).

    ``diagonal`` (D, S, B, B) K's diagonal blocks, ``upper`` (D, S, B, B) K[j, j+1] (j < S-1),
    ``seam`` (D, B, B) K[0, S-1]; the factor's ``lower`` (D, S, B, B) and ``blocks``
    (:func:`factor_blocks`) as :func:`factor_band` leaves them by the solver's ``band_method``
    (``method``, resolved for the device); ``x`` (D, S, B, 1) a solve's right-hand side and
    solution.
    """

    def __init__(self, solver, layout: BandLayout):
        m = solver.model
        self.layout = layout
        self.device = m.device
        d, s, b = m.design_count, layout.slices, layout.unknowns
        blocks = lambda: wp.zeros((d, s, b, b), dtype=wp.float64, device=m.device)  # noqa: E731
        self.diagonal, self.upper = blocks(), blocks()
        self.seam = wp.zeros((d, b, b), dtype=wp.float64, device=m.device)
        self.method = band_method(solver.settings.band_method, m.device)
        self.block_dim = solver.settings.band_block_dim
        self.lower, self.blocks = blocks(), factor_blocks(self.method, d, s, b, m.device)
        self.x = wp.zeros((d, s, b, 1), dtype=wp.float64, device=m.device)
        self._projected = None  # (diagonal, upper, seam) of H+(x), allocated at first use
        self.set_rest(solver)

    def set_rest(self, solver) -> None:
        """K's band of the solver's current rest shape, in place (the factor's buffers stay)."""
        for blocks in (self.diagonal, self.upper, self.seam):
            blocks.zero_()
        assemble_stiffness(solver, self.layout, self.diagonal, self.upper, self.seam)

    def assemble_projected(self, solver, x: wp.array) -> None:
        """The band of the Neo-Hookean projected Hessian H+(x) (``x`` (D, N) vec3d [mm]) into
        this factor's second set of blocks, for :meth:`factor` with ``projected``."""
        if self._projected is None:
            shape = self.diagonal.shape
            self._projected = tuple(
                wp.zeros(s, dtype=wp.float64, device=self.device) for s in (shape, shape, self.seam.shape)
            )
        for blocks in self._projected:
            blocks.zero_()
        layout = self.layout
        wp.launch(
            band_neohookean.band_projected_hessian_kernel,
            dim=(x.shape[0], solver.model.tet_count),
            inputs=[*solver._tet_inputs(), layout.node_slice, layout.node_slot, x],
            outputs=list(self._projected),
            device=self.device,
        )

    def factor(self, contact_block: wp.array, running: wp.array, *, projected: bool = False) -> None:
        """Factor K + C (H+ + C with ``projected``: the band :meth:`assemble_projected` left) for
        the designs with ``running[d] != 0`` (C: (D, N) mat33d [N/mm]); a design whose matrix is
        not positive definite gets a non-finite factor, so a non-finite solve."""
        layout = self.layout
        diagonal, upper, seam = self._projected if projected else (self.diagonal, self.upper, self.seam)
        dims = self.lower.shape[:3]
        wp.launch(
            band_kernels.band_diagonal_kernel,
            dim=dims,
            inputs=[diagonal, contact_block, layout.slice_nodes],
            outputs=[self.lower],
            device=self.device,
        )
        factor_band(self.method, running, self.lower, upper, seam, self.blocks, block_dim=self.block_dim)

    def solve(self, r: wp.array, out: wp.array, running: wp.array) -> None:
        """``out`` = (K + C)^-1 ``r`` on the free nodes for the designs with ``running[d] != 0``
        (zero for the others; ``r`` and ``out`` (D, N) vec3d [N] and [mm]; fixed nodes of ``out``
        are left as they are)."""
        layout = self.layout
        dims = (r.shape[0], layout.slices, layout.nodes_per_slice)
        wp.launch(
            band_kernels.gather_kernel, dim=dims, inputs=[layout.slice_nodes, r], outputs=[self.x], device=self.device
        )
        solve_factored(self.method, running, self.lower, self.blocks, self.x, block_dim=self.block_dim)
        wp.launch(
            band_kernels.scatter_kernel,
            dim=dims,
            inputs=[running, layout.slice_nodes, self.x],
            outputs=[out],
            device=self.device,
        )
