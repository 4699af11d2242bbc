"""The seal objective: the strap force an equilibrium needs and its seal deficit at a target
pressure, as design terms (an option beyond the paper; the kernels are
:mod:`warpmask.kernels.seal_terms`).

Minimising w_strap (R + p A_conn) / s + w_seal deficit over the design, with the frame where the
scene places it and the target pressure p on the air side, asks for the cushion that seals p all
around (deficit 0: every two neighbouring profiles exceed p by the margin at a common place
across them, so the sealed bands join) with the least strap force (R: the cushion's push on the frame along the mask
axis; s: its initial value
when the measures are normalised).  A_conn is the connector opening's area of the initial
design.  The paper's E_leak and E_comf stay reported (and weighted by w1, w2 if asked).
Units: N, MPa.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmask.kernels import seal_terms as seal_kernels
from warpmask.therapy.fit import connector_areas, mask_axes

SHARPNESS = 10.0  # beta of the smooth maximum over a profile (on squared pressure ratios)
STEEPNESS = 10.0  # kappa of the softplus deficit
MARGIN = 0.1  # the peak's squared pressure must exceed the target's by 10 %
GAP_SCALE = 1.0  # [mm] g: a node 1 mm from the skin counts as a squared pressure ratio of -1


class SealObjective:
    """The two seal terms of a batch of designs on ``model`` at ``pressure`` [MPa] (> 0): the
    equilibrium terms ``strap`` and ``seal`` of :data:`warpmask.design.terms.TERMS`."""

    reported = ("strap_N", "seal_deficit")  # what launch returns, in the evaluation's rows

    def __init__(self, model, *, pressure: float, strap_weight: float, seal_weight: float):
        if not pressure > 0.0:
            raise ValueError("the seal objective needs a target pressure > 0 [MPa] (the scene's [therapy] seal_target)")
        self.model = model
        dev = model.device
        axes = mask_axes(model)
        self.pressure = float(pressure)
        self.strap_weight, self.seal_weight = float(strap_weight), float(seal_weight)
        self.axis = wp.array(axes, dtype=wp.vec3d, device=dev)
        self.opening = wp.array(
            pressure * connector_areas(model, model.rest.numpy(), axes), dtype=wp.float64, device=dev
        )
        self.scale = wp.ones(model.design_count, dtype=wp.float64, device=dev)
        self.grid = wp.array(model.topology.surface_grid, dtype=wp.int32, device=dev)

    def normalise(self, rows: list) -> None:
        """Normalise the strap term by the initial design's strap force (``rows``: its evaluation's
        terms, one per design)."""
        strap = np.array([row["strap_N"] for row in rows])
        self.scale = wp.array(np.maximum(np.abs(strap), 1e-9), dtype=wp.float64, device=self.model.device)

    def launch(
        self, forces: wp.array, area: wp.array, phi: wp.array, objective: wp.array, *, requires_grad: bool
    ) -> tuple[wp.array, wp.array]:
        """Add the terms to ``objective`` (D,) from the elastic forces, the deformed nodal areas
        and the distances to the skin phi ((D, N) [mm]); returns the strap force (D,) [N] and the
        deficit (D,)."""
        m = self.model
        dev = m.device
        n_t, n_u = m.topology.surface_grid.shape
        d = m.design_count
        kw = dict(dtype=wp.float64, device=dev, requires_grad=requires_grad)
        target2 = wp.float64(self.pressure**2)
        gap = wp.float64(GAP_SCALE)
        peak = wp.zeros((d, n_t), dtype=wp.float64, device=dev)  # the shift m_j: a constant
        beta = wp.float64(SHARPNESS)
        wp.launch(
            seal_kernels.profile_peak_kernel,
            dim=(d, n_t, n_u),
            inputs=[self.grid, target2, gap, beta, forces, area, phi],
            outputs=[peak],
            device=dev,
        )
        sums = wp.zeros((d, n_t), **kw)
        wp.launch(
            seal_kernels.profile_softmax_sum_kernel,
            dim=(d, n_t, n_u),
            inputs=[self.grid, target2, gap, beta, peak, forces, area, phi],
            outputs=[sums],
            device=dev,
        )
        deficit = wp.zeros(d, **kw)
        wp.launch(
            seal_kernels.seal_deficit_kernel,
            dim=(d, n_t),
            inputs=[beta, wp.float64(STEEPNESS), wp.float64(MARGIN), n_t, peak, sums],
            outputs=[deficit],
            device=dev,
        )
        reaction = frame_force(m, self.axis, forces, requires_grad=requires_grad)
        strap = wp.zeros(d, **kw)
        wp.launch(
            seal_kernels.seal_objective_kernel,
            dim=d,
            inputs=[
                wp.float64(self.strap_weight),
                wp.float64(self.seal_weight),
                self.opening,
                self.scale,
                reaction,
                deficit,
            ],
            outputs=[strap, objective],
            device=dev,
        )
        return strap, deficit


def frame_force(model, axis: wp.array, forces: wp.array, *, requires_grad: bool) -> wp.array:
    """(D,) [N] the connector nodes' forces ``forces`` ((D, N) vec3d) along each design's mask
    ``axis`` ((D,) vec3d): the cushion's push on the frame."""
    reaction = wp.zeros(model.design_count, dtype=wp.float64, device=model.device, requires_grad=requires_grad)
    wp.launch(
        seal_kernels.frame_force_kernel,
        dim=(model.design_count, model.node_count),
        inputs=[model.fixed, axis, forces],
        outputs=[reaction],
        device=model.device,
    )
    return reaction
