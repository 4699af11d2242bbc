"""The in-place linear solve of a solve that is not recorded on a tape: preallocated buffers,
fused kernels, CUDA graphs (CPU graphs on the CPU), and the swept shell's exact band solve.

:meth:`SolverQuasiStatic._cg` allocates new arrays every iteration so that a ``wp.Tape`` can
replay it backwards.  A solve that needs no tape (every tolerance solve, every adjoint solve,
a fixed-iteration solve without gradients) runs here instead: the same iteration with the same
arithmetic (see ``kernels/pcg.py``), four kernels and four memsets an iteration and nothing
allocated.  :data:`CHUNK` iterations are captured once into a graph and replayed (a CUDA graph,
or Warp's CPU graph on the CPU): a small cushion (a few thousand tets) is bound by the cost of
a launch, not by its arithmetic, and a graph launches the chunk's 80 operations at once.

With ``band`` (a swept shell whose slices are small enough, see
:class:`~warpmask.sim.solver.Preconditioner`), a system whose matrix is K + C is solved exactly
by the factor of its periodic block band (:mod:`warpmask.sim.band`), with no PCG iteration, and so
is one whose matrix is the Neo-Hookean model's projected Hessian H+(x) + C (its own band, assembled
every step); one with the exact Hessian H(x) + C runs the PCG preconditioned by the factor of K + C.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmask.kernels import elastic as elastic_kernels
from warpmask.kernels import neohookean as neohookean_kernels
from warpmask.kernels import newton_control as control_kernels
from warpmask.kernels import pcg as pcg_kernels
from warpmask.sim.band import BandFactor, BandLayout
from warpmask.sim.material import ElasticHessian

CHUNK = 10  # iterations per graph replay and per convergence check (even: r.z buffers ping-pong)
HESSIAN_KERNELS = {  # the Neo-Hookean model's -H v kernels
    ElasticHessian.EXACT: neohookean_kernels.neohookean_hessian_kernel,
    ElasticHessian.PROJECTED: neohookean_kernels.neohookean_projected_hessian_kernel,
}


class PcgWorkspace:
    """Buffers of one solver's PCG, for every rest shape the solver takes off a tape (:meth:`set_rest`).

    All arrays are (D, N) over designs and nodes, per-design scalars (D,), float64.
    ``band`` is the model's :class:`~warpmask.sim.band.BandLayout` or None (block-Jacobi only).
    ``band_solves`` counts the exact band solves made so far.
    """

    def __init__(self, solver, *, graphs: bool, band: BandLayout | None = None):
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
        self.rz_start = scalar()  # r.z at the start of a device-controlled solve
        self.pcg_loop = wp.zeros(2, dtype=wp.int32, device=m.device)  # its loop's condition and iterations
        self.graphs = graphs
        self._graph = {}  # per (preconditioner, elastic matrix): (True, REST_STIFFNESS) is the band and K
        self._warm = False
        self.band = BandFactor(solver, band) if band is not None else None
        self.band_solves = 0
        self.rest_shape = 0  # which of the solver's rest shapes K's band is of (the solver's count)

    def set_rest(self) -> None:
        """The solver's rest shape moved (its buffers rewritten in place): K's band again."""
        if self.band is not None:
            self.band.set_rest(self.solver)

    def solve(
        self,
        x,
        r0,
        block,
        iterations: int,
        tolerance,
        scale=None,
        *,
        band: bool = False,
        active=None,
        hessian: ElasticHessian = ElasticHessian.REST_STIFFNESS,
    ):
        """As :meth:`SolverQuasiStatic._cg` (with the band if ``band``: exact for K + C, else the
        PCG's preconditioner; ``hessian`` the elastic matrix, K or the Neo-Hookean H(x) or H+(x));
        returns a copy of the step, the PCG iterations (0 for an exact band solve) and the scale
        (this workspace's buffer: pass it back to the next call of the same solve).

        ``tolerance``: None (a fixed count), or the relative reduction of r.z's square root, one
        for all or one per design (D,).  With a tolerance, a design of a batch stops iterating (its kernels return at
        once)
        from the convergence check at which it has converged, so it takes the steps it would
        take alone and the batch costs the sum of its designs' work, not its slowest design's
        count times the batch; ``active`` (D,) bool leaves designs out from the start (their
        step is zero).
        """
        s = self.solver
        dev = self.device
        band = band and self.band is not None
        if hessian is not ElasticHessian.REST_STIFFNESS:
            wp.copy(self.x, x)
        rz = self._begin(r0, block)
        running = (
            np.ones(self.dims, dtype=bool)
            if active is None or tolerance is None
            else np.asarray(active, dtype=bool).copy()
        )
        if running.all():
            self.running_flags.fill_(1)  # a memset: a fixed solve may be inside a caller's capture
        else:
            self.running_flags.assign(running.astype(np.int32))
        if band and hessian is ElasticHessian.PROJECTED:
            # H+ + C is a band too: assembled and factored, it solves the step exactly.  Where
            # the clamping left a zero mode (no Cholesky factor), the PCG below takes the step.
            self.band.assemble_projected(s, x)
            self.band.factor(self.block, self.running_flags, projected=True)
            self.band.solve(self.r, self.step, self.running_flags)
            if np.isfinite(self.step.numpy()).all():
                self.band_solves += 1
                return wp.clone(self.step), 0, self.scale
            self.step.zero_()
        if band:
            self.band.factor(self.block, self.running_flags)
            if hessian is ElasticHessian.REST_STIFFNESS:  # the matrix is K + C: its band's factor solves it exactly
                self.band.solve(self.r, self.step, self.running_flags)
                self.band_solves += 1
                return wp.clone(self.step), 0, self.scale
            self._band_precondition(rz)
        else:
            self._block_jacobi_precondition(rz)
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
                key = (band, hessian)
                if key not in self._graph:
                    with wp.ScopedCapture(device=dev, force_module_load=False) as capture:
                        self._iterations(CHUNK, band, hessian)
                    self._graph[key] = capture.graph
                wp.capture_launch(self._graph[key])
            else:
                # Uncaptured: a remainder, inside a caller's capture, or the first chunk (which
                # loads the modules).
                self._iterations(chunk, band, hessian)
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

    def solve_on_device(self, r0, block, iterations: int, tolerance, running, counts, repeat_while) -> wp.array:
        """:meth:`solve` of the block-Jacobi PCG for K + C with every input on the device and no
        read-back: ``tolerance`` (D,) per design, ``running`` (D,) int32 the designs to solve (the
        others get a zero step), the iterations added into ``counts[3]``
        (``kernels/newton_control.py``'s loop array); the chunks run under ``repeat_while(flag,
        body)``, a loop on a device flag (a graph's loop node inside a capture).  The same
        arithmetic and checks as :meth:`solve` (``iterations`` a multiple of :data:`CHUNK`).
        Returns this workspace's step buffer (copy it before the next solve)."""
        dev = self.device
        rz = self._begin(r0, block)
        wp.copy(self.running_flags, running)
        self._block_jacobi_precondition(rz)
        wp.launch(
            pcg_kernels.mask_kernel, dim=self.shape, inputs=[self.running_flags], outputs=[self.z, rz], device=dev
        )
        wp.copy(self.p, self.z)
        self.rz0.zero_()  # zeros: no freeze, the tolerance stops it
        self.scale.zero_()
        wp.copy(self.rz_start, rz)
        wp.launch(control_kernels.pcg_reset_kernel, dim=1, inputs=[running], outputs=[self.pcg_loop], device=dev)

        def chunk():
            self._iterations(CHUNK, False, ElasticHessian.REST_STIFFNESS)
            wp.launch(
                control_kernels.pcg_check_kernel,
                dim=1,
                inputs=[wp.int32(CHUNK), wp.int32(iterations), self.rz[0], self.rz_start, tolerance],
                outputs=[self.running_flags, self.pcg_loop, counts],
                device=dev,
            )

        repeat_while(self.pcg_loop, chunk)
        return self.step

    def _begin(self, r0, block) -> wp.array:
        """A solve's start: its right-hand side and contact blocks in the buffers, a zero step;
        returns the r.z buffer of its first iteration, zeroed."""
        wp.copy(self.block, block)
        wp.copy(self.r, r0)
        self.step.zero_()
        rz = self.rz[0]
        rz.zero_()
        return rz

    def _block_jacobi_precondition(self, rz_out) -> None:
        """The block-Jacobi preconditioner of K + C inverted, z = M^-1 r and rz_out += r . z
        (``rz_out`` zeroed)."""
        m = self.solver.model
        dev = self.device
        wp.launch(
            pcg_kernels.invert_blocks_kernel,
            dim=self.shape,
            inputs=[m.fixed, self.solver.elastic_block, self.block],
            outputs=[self.inverse],
            device=dev,
        )
        wp.launch(
            pcg_kernels.precondition_kernel, dim=self.shape, inputs=[self.inverse, self.r], outputs=[self.z], device=dev
        )
        wp.launch(pcg_kernels.dot_kernel, dim=self.shape, inputs=[self.r, self.z], outputs=[rz_out], device=dev)

    def _band_precondition(self, rz_out) -> None:
        """z = M^-1 r with the band's factor and rz_out += r . z (``rz_out`` zeroed)."""
        self.band.solve(self.r, self.z, self.running_flags)
        wp.launch(pcg_kernels.dot_kernel, dim=self.shape, inputs=[self.r, self.z], outputs=[rz_out], device=self.device)

    def _iterations(self, count: int, band: bool, hessian: ElasticHessian) -> None:
        """``count`` PCG iterations in place (an odd count leaves r.z in the other buffer)."""
        s = self.solver
        m = s.model
        dev = self.device
        for k in range(count):
            rz, rz_next = self.rz[k % 2], self.rz[(k + 1) % 2]
            self.kp.zero_()
            if hessian is not ElasticHessian.REST_STIFFNESS:
                wp.launch(
                    HESSIAN_KERNELS[hessian],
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
            if band:
                wp.launch(
                    pcg_kernels.cg_step_kernel,
                    dim=self.shape,
                    inputs=[self.running_flags, self.step, self.r, self.p, self.hp, rz, self.php, self.rz0, self.scale],
                    outputs=[self.step, self.r],
                    device=dev,
                )
                self._band_precondition(rz_next)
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
