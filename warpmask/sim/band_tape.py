"""The exact band solve of a swept shell as a step of a fixed-iteration solve, on a ``wp.Tape``.

A fixed number of full Newton steps x <- x + (K + C(x))^-1 r(x), each solved exactly with the
band's factor (:mod:`warpmask.sim.band`), is a smooth function of the design wherever the contact
set holds: no line search, no PCG truncation, no branch on data.  Its tape gradient therefore
tends to the equilibrium's (the adjoint's) as the steps converge.

The factor's tile kernels factor in place, so Warp cannot differentiate them; the solve
x = M^-1 b is recorded as one function of the tape instead.  Its backward pass solves with the
same factor, b_bar = M^-1 x_bar (M is symmetric), and gives the band's blocks -b_bar x^T
(``kernels/band_solve.py``'s ``band_matrix_grad_kernel``).  The gather of b into the band's
order, the contact blocks added to K's diagonal blocks and the scatter back onto the nodes are
plain launches that Warp differentiates, and K's band is assembled on the same tape from the
rest shape: the gradient reaches the positions through C(x) and the design through K.

Shapes: D designs, S slices, B unknowns a slice; blocks (D, S, B, B) [N/mm], vectors (D, S, B, 1).
"""

from __future__ import annotations

import warp as wp

from warpmask.kernels import band_solve as band_kernels
from warpmask.sim.band import BandLayout, assemble_stiffness, band_method, factor_band, factor_blocks, solve_factored


class TapedBand:
    """K's band of the solver's current rest shape and exact band solves that a tape can replay.

    Every :meth:`solve` allocates its own buffers (a tape keeps each step's factor for its
    backward pass), through the solver's allocator, so they count in its ``allocated_bytes``.
    """

    def __init__(self, solver, layout: BandLayout):
        m = solver.model
        self.solver, self.layout, self.device = solver, layout, m.device
        d, s, b = m.design_count, layout.slices, layout.unknowns
        self.shape = (d, s, b, b)
        self.diagonal = solver._zeros(wp.float64, self.shape)
        self.upper = solver._zeros(wp.float64, self.shape)
        self.seam = solver._zeros(wp.float64, (d, b, b))
        self.running = wp.ones(d, dtype=wp.int32, device=m.device)
        self.method = band_method(solver.settings.band_method, m.device)
        self.block_dim = solver.settings.band_block_dim
        assemble_stiffness(solver, layout, self.diagonal, self.upper, self.seam, taped=solver._grad)

    def solve(self, contact_block: wp.array, r: wp.array, tape: wp.Tape | None) -> wp.array:
        """(K + C)^-1 ``r`` on the free nodes (zero on the fixed ones): C ``contact_block``
        ((D, N) mat33d [N/mm]), ``r`` (D, N) vec3d [N]; returns (D, N) vec3d [mm].  With ``tape``
        (the one recording), the solve is recorded on it with its exact backward pass."""
        layout, dev, zeros = self.layout, self.device, self.solver._zeros
        d, s, b, _ = self.shape
        dims = (d, s, layout.nodes_per_slice)
        rhs, x = zeros(wp.float64, (d, s, b, 1)), zeros(wp.float64, (d, s, b, 1))
        shifted = zeros(wp.float64, self.shape)
        # The factor's buffers: no gradient (not differentiated).
        lower = wp.zeros(self.shape, dtype=wp.float64, device=dev)
        blocks = factor_blocks(self.method, d, s, b, dev)
        self.solver.allocated_bytes += lower.capacity + sum(block.capacity for block in blocks)
        gather, diagonal = band_kernels.gather_kernel, band_kernels.band_diagonal_kernel
        wp.launch(gather, dim=dims, inputs=[layout.slice_nodes, r], outputs=[rhs], device=dev)
        diagonal_inputs = [self.diagonal, contact_block, layout.slice_nodes]
        wp.launch(diagonal, dim=shifted.shape[:3], inputs=diagonal_inputs, outputs=[shifted], device=dev)
        # The same blocks and right-hand side again, off the tape, for the factor and the solve to
        # work on in place (the tape's rhs and shifted keep their values for the backward pass).
        wp.launch(gather, dim=dims, inputs=[layout.slice_nodes, r], outputs=[x], device=dev, record_tape=False)
        wp.launch(
            diagonal, dim=shifted.shape[:3], inputs=diagonal_inputs, outputs=[lower], device=dev, record_tape=False
        )
        factor_band(
            self.method, self.running, lower, self.upper, self.seam, blocks, block_dim=self.block_dim, record_tape=False
        )
        factor = (self.method, self.running, lower, blocks)
        solve_factored(*factor, x, block_dim=self.block_dim, record_tape=False)
        if tape is not None:

            def backward():
                rhs_bar = wp.clone(x.grad, requires_grad=False)
                solve_factored(*factor, rhs_bar, block_dim=self.block_dim, record_tape=False)
                wp.launch(
                    band_kernels.band_matrix_grad_kernel,
                    dim=(d, s, b),
                    inputs=[rhs_bar, x],
                    outputs=[rhs.grad, shifted.grad, self.upper.grad, self.seam.grad],
                    device=dev,
                    record_tape=False,
                )

            tape.record_func(backward, [rhs, x, shifted, self.upper, self.seam])
        p = zeros(wp.vec3d)
        wp.launch(
            band_kernels.scatter_kernel,
            dim=dims,
            inputs=[self.running, layout.slice_nodes, x],
            outputs=[p],
            device=dev,
        )
        return p
