"""The in-place PCG of a solve that is not recorded on a tape: preallocated buffers, fused
kernels, CUDA graphs (CPU graphs on the CPU) and the slice preconditioner.

:meth:`SolverQuasiStatic._cg` allocates new arrays every iteration so that a ``wp.Tape`` can
replay it backwards.  A solve that needs no tape (every tolerance solve, every adjoint solve,
a fixed-iteration solve without gradients) runs here instead: the same iteration with the same
arithmetic (see ``kernels/pcg.py``), four kernels and four memsets an iteration and nothing
allocated.  :data:`CHUNK` iterations are captured once into a graph and replayed (a CUDA graph,
or Warp's CPU graph on the CPU): a small cushion (a few thousand tets) is bound by the cost of
a launch, not by its arithmetic, and a graph launches the chunk's 80 operations at once.

With ``slices`` (a swept shell whose slices are small enough, see
:class:`~warpmask.sim.solver.Preconditioner`), the preconditioner is the exact inverse of each
t-slice's block of K + C (``kernels/slice_pcg.py``) instead of the 3x3 block-Jacobi one: more
work per iteration, three to four times fewer iterations.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmask.kernels import elastic as elastic_kernels
from warpmask.kernels import neohookean as neohookean_kernels
from warpmask.kernels import pcg as pcg_kernels
from warpmask.kernels import slice_pcg as slice_kernels

CHUNK = 10  # iterations per graph replay and per convergence check (even: r.z buffers ping-pong)


class PcgWorkspace:
    """Buffers of one solver's PCG for one rest shape (a new rest shape needs a new workspace).

    All arrays are (D, N) over designs and nodes, per-design scalars (D,), float64.
    ``slices`` is the model's :class:`SliceLayout` or None (block-Jacobi only).
    """

    def __init__(self, solver, *, graphs: bool, slices: "SliceLayout | None" = None):
        m = solver.model
        self.solver = solver
        self.device = m.device
        self.shape = (m.design_count, m.node_count)
        self.dims = (m.design_count,)
        vec = lambda: wp.zeros(self.shape, dtype=wp.vec3d, device=m.device)  # noqa: E731
        scalar = lambda: wp.zeros(self.dims, dtype=wp.float64, device=m.device)  # noqa: E731
        self.x = vec()  # [mm] where the exact Hessian is taken
        self.block = wp.zeros(self.shape, dtype=wp.mat33d, device=m.device)  # contact blocks [N/mm]
        self.inverse = wp.zeros(self.shape, dtype=wp.mat33d, device=m.device)  # block-Jacobi [mm/N]
        self.step, self.r, self.z, self.p, self.hp, self.kp = (vec() for _ in range(6))
        self.php, self.rz0, self.scale = (scalar() for _ in range(3))
        self.rz = (scalar(), scalar())  # r.z of the current and the next iteration (ping-pong)
        self.running_flags = wp.ones(self.dims, dtype=wp.int32, device=m.device)  # designs still iterating
        self.exact_hessian = solver._neo_hookean and solver.settings.exact_hessian  # H(x), not K
        self.graphs = graphs
        self._graph = {}  # per preconditioner (True: slices)
        self._warm = False
        self.slices = slices
        if slices is not None:  # (D, S, B, B) blocks [N/mm], inverses [mm/N]
            blocks = (m.design_count, *slices.block_shape)
            self.slice_stiffness = wp.zeros(blocks, dtype=wp.float64, device=m.device)
            self.slice_factor = (
                wp.zeros(blocks, dtype=wp.float64, device=m.device) if wp.get_device(m.device).is_cuda else None
            )
            self.slice_inverse = wp.zeros(blocks, dtype=wp.float64, device=m.device)
            wp.launch(
                slice_kernels.slice_stiffness_kernel,
                dim=(m.design_count, m.tet_count),
                inputs=[*solver._tet_inputs(), slices.node_slice, slices.node_slot],
                outputs=[self.slice_stiffness],
                device=m.device,
            )

    def solve(self, x, r0, block, iterations: int, tolerance, scale=None, *, slices: bool = False, active=None):
        """As :meth:`SolverQuasiStatic._cg` (with the slice preconditioner if ``slices``);
        returns a copy of the step, the iterations and the scale (this workspace's buffer: pass
        it back to the next call of the same solve).

        ``tolerance``: None (a fixed count), or the relative reduction of r.z's square root, one
        for all or one per design (D,).  With a tolerance, a design of a batch stops iterating (its kernels return at
        once)
        from the convergence check at which it has converged, so it takes the steps it would
        take alone and the batch costs the sum of its designs' work, not its slowest design's
        count times the batch; ``active`` (D,) bool leaves designs out from the start (their
        step is zero).
        """
        s = self.solver
        m = s.model
        dev = self.device
        slices = slices and self.slices is not None
        if self.exact_hessian:
            wp.copy(self.x, x)
        wp.copy(self.block, block)
        wp.copy(self.r, r0)
        self.step.zero_()
        rz = self.rz[0]
        rz.zero_()
        running = (
            np.ones(self.dims, dtype=bool)
            if active is None or tolerance is None
            else np.asarray(active, dtype=bool).copy()
        )
        if running.all():
            self.running_flags.fill_(1)  # a memset: a fixed solve may be inside a caller's capture
        else:
            self.running_flags.assign(running.astype(np.int32))
        if slices:
            self._invert_slices()
            self._slice_precondition(rz)
        else:
            wp.launch(
                pcg_kernels.invert_blocks_kernel,
                dim=self.shape,
                inputs=[m.fixed, s.elastic_block, self.block],
                outputs=[self.inverse],
                device=dev,
            )
            wp.launch(
                pcg_kernels.precondition_kernel,
                dim=self.shape,
                inputs=[self.inverse, self.r],
                outputs=[self.z],
                device=dev,
            )
            wp.launch(pcg_kernels.dot_kernel, dim=self.shape, inputs=[self.r, self.z], outputs=[rz], device=dev)
        if not running.all():  # a design left out keeps a zero step and a zero r.z
            wp.launch(
                pcg_kernels.mask_kernel, dim=self.shape, inputs=[self.running_flags], outputs=[self.z, rz], device=dev
            )
        wp.copy(self.p, self.z)
        if tolerance is not None:
            # A solve that reads back stops at its tolerance instead (zeros disable the freeze).
            self.rz0.zero_()
            self.scale.zero_()
            rz_start = rz.numpy().copy()
        else:
            wp.copy(self.rz0, rz)
            if scale is not self.scale:
                wp.copy(self.scale, rz if scale is None else scale)
        # Inside a caller's capture (a whole fixed solve as one graph), launch into that one.
        graphs = self.graphs and not wp.get_device(dev).is_capturing
        done = 0
        while done < iterations:
            chunk = min(CHUNK, iterations - done)
            if chunk == CHUNK and graphs and self._warm:
                if slices not in self._graph:
                    with wp.ScopedCapture(device=dev, force_module_load=False) as capture:
                        self._iterations(CHUNK, slices)
                    self._graph[slices] = capture.graph
                wp.capture_launch(self._graph[slices])
            else:
                # Uncaptured: a remainder, inside a caller's capture, or the first chunk (which
                # loads the modules).
                self._iterations(chunk, slices)
                self._warm = True
            done += chunk
            if tolerance is not None and done % CHUNK == 0:
                converged = self.rz[0].numpy() <= (tolerance**2) * rz_start.clip(min=1e-300)
                if converged.all():
                    break
                if (running & converged).any():
                    running &= ~converged
                    self.running_flags.assign(running.astype(np.int32))
        return wp.clone(self.step), done, self.scale

    def _invert_slices(self) -> None:
        """The inverse of every slice's block of K + C (K + C from ``self.block``).

        On a CUDA device: a Cholesky factor per slice and a column of the inverse per thread
        (Warp kernels).  On the CPU the arrays are host memory and LAPACK (NumPy, several
        threads) inverts the same blocks five times faster than a single-threaded Warp kernel.
        """
        layout = self.slices
        if wp.get_device(self.device).is_cuda:
            wp.launch(
                slice_kernels.slice_factor_kernel,
                dim=self.slice_factor.shape[:2],
                inputs=[self.slice_stiffness, self.block, layout.slice_nodes],
                outputs=[self.slice_factor],
                device=self.device,
            )
            wp.launch(
                slice_kernels.slice_inverse_kernel,
                dim=self.slice_factor.shape[:3],
                inputs=[self.slice_factor],
                outputs=[self.slice_inverse],
                device=self.device,
            )
            return
        a = self.slice_stiffness.numpy().copy()
        a[:, :, layout.rows, layout.cols] += self.block.numpy()[:, layout.slice_nodes_np]
        self.slice_inverse.numpy()[...] = np.linalg.inv(a)  # a view of the Warp array on the CPU

    def _slice_precondition(self, rz_out) -> None:
        """z = M^-1 r with the slice inverses and rz_out += r . z (``rz_out`` zeroed)."""
        layout = self.slices
        wp.launch(
            slice_kernels.slice_precondition_kernel,
            dim=(self.shape[0], *layout.slice_nodes.shape),
            inputs=[self.running_flags, self.slice_inverse, layout.slice_nodes, self.r],
            outputs=[self.z, rz_out],
            device=self.device,
        )

    def _iterations(self, count: int, slices: bool) -> None:
        """``count`` PCG iterations in place (an odd count leaves r.z in the other buffer)."""
        s = self.solver
        m = s.model
        dev = self.device
        for k in range(count):
            rz, rz_next = self.rz[k % 2], self.rz[(k + 1) % 2]
            self.kp.zero_()
            if self.exact_hessian:
                wp.launch(
                    neohookean_kernels.neohookean_hessian_kernel,
                    dim=(m.design_count, m.tet_count),
                    inputs=[*s._tet_inputs(), self.x, self.p],
                    outputs=[self.kp],
                    device=dev,
                )
            else:
                wp.launch(
                    elastic_kernels.elastic_product_kernel,
                    dim=(m.design_count, m.tet_count),
                    inputs=[*s._tet_inputs(), self.running_flags, self.p],
                    outputs=[self.kp],
                    device=dev,
                )
            self.php.zero_()
            wp.launch(
                pcg_kernels.apply_dot_kernel,
                dim=self.shape,
                inputs=[m.fixed, self.running_flags, self.p, self.kp, self.block],
                outputs=[self.hp, self.php],
                device=dev,
            )
            rz_next.zero_()
            if slices:
                wp.launch(
                    pcg_kernels.cg_step_kernel,
                    dim=self.shape,
                    inputs=[self.running_flags, self.step, self.r, self.p, self.hp, rz, self.php, self.rz0, self.scale],
                    outputs=[self.step, self.r],
                    device=dev,
                )
                self._slice_precondition(rz_next)
            else:
                wp.launch(
                    pcg_kernels.step_precondition_kernel,
                    dim=self.shape,
                    inputs=[self.running_flags, self.p, self.hp, rz, self.php, self.rz0, self.scale, self.inverse],
                    outputs=[self.step, self.r, self.z, rz_next],
                    device=dev,
                )
            wp.launch(
                pcg_kernels.cg_direction_kernel,
                dim=self.shape,
                inputs=[self.running_flags, self.z, self.p, rz_next, rz, self.rz0, self.scale],
                outputs=[self.p],
                device=dev,
            )


class SliceLayout:
    """Which slot of which t-slice every free node of a swept shell fills (device arrays).

    ``slice_nodes`` (S, P) int32: the node of each slot (free nodes, in (h, u) order);
    ``node_slice`` and ``node_slot`` (N,) int32: each node's slice and slot (-1: fixed).
    """

    def __init__(self, topology, device):
        ijk = topology.node_ijk
        nodes = np.stack([_slice_nodes(topology, j) for j in range(topology.resolution.n_t)])  # (S, P)
        slot = np.full(ijk.shape[0], -1, dtype=np.int32)
        slot[nodes] = np.arange(nodes.shape[1])[None, :]
        self.block_shape = (nodes.shape[0], 3 * nodes.shape[1], 3 * nodes.shape[1])
        # Where each slot's 3x3 contact block sits in its slice's block: rows, cols (P, 3, 3).
        k = 3 * np.arange(nodes.shape[1])[:, None, None]
        self.rows, self.cols = np.broadcast_arrays(k + np.arange(3)[None, :, None], k + np.arange(3)[None, None, :])
        self.slice_nodes_np = nodes
        self.slice_nodes = wp.array(nodes.astype(np.int32), dtype=wp.int32, device=device)
        self.node_slice = wp.array(ijk[:, 1].astype(np.int32), dtype=wp.int32, device=device)
        self.node_slot = wp.array(slot, dtype=wp.int32, device=device)


def slice_unknowns(topology) -> int:
    """Unknowns of one t-slice of a swept shell (every slice has the same free nodes)."""
    return 3 * _slice_nodes(topology, 0).size


def _slice_nodes(topology, j: int) -> np.ndarray:
    """The free nodes of t-slice j, in (h, u) order."""
    return np.flatnonzero(~topology.fixed & (topology.node_ijk[:, 1] == j))
