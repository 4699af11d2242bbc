"""The held frame force: a design term that keeps the force the cushion puts on the frame at
the initial design's (an option beyond the paper, for like-for-like reductions).

At the frame position the scene places it (the paper's displacement control), a cushion that
presses less lowers E_leak and E_comf by pressing less: a force scaled by s scales E_leak by
about s^4 and E_comf by s^2.  With ``[design] hold_force_weight`` w > 0 the objective gains
w (R / R0 - 1)^2, R the cushion's push on the frame along the mask axis at the equilibrium (the
strap force it needs without air, [N]) and R0 the initial design's, so the design's reductions
are at (about) the initial strap force.  It is relative to the initial design, so it needs the
measures normalised (``normalise = true``, the default).  The kernels are
:mod:`warpmask.kernels.seal_terms`.  Units: N.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmask.design.seal_objective import frame_force
from warpmask.kernels import seal_terms as seal_kernels
from warpmask.therapy.fit import mask_axes


class HeldForce:
    """The ``hold_force`` equilibrium term of :data:`warpmask.design.terms.TERMS` on ``model``."""

    reported = ("frame_force_N",)  # R of every design [N], in the evaluation's rows

    def __init__(self, model, *, weight: float):
        self.model = model
        self.weight = float(weight)
        self.axis = wp.array(mask_axes(model), dtype=wp.vec3d, device=model.device)
        self.initial = wp.ones(model.design_count, dtype=wp.float64, device=model.device)

    def normalise(self, rows: list) -> None:
        """Hold the initial design's frame force (``rows``: its evaluation's terms, one per design)."""
        initial = np.array([row["frame_force_N"] for row in rows])
        if not np.all(initial > 0.0):
            raise ValueError(
                f"the held frame force needs the initial cushion to push on the frame (R0 = {initial.tolist()} N); "
                "set [design] hold_force_weight = 0 or press the cushion onto the face ([alignment] compression)"
            )
        self.initial = wp.array(initial, dtype=wp.float64, device=self.model.device)

    def launch(
        self, forces: wp.array, area: wp.array, phi: wp.array, objective: wp.array, *, requires_grad: bool
    ) -> tuple[wp.array]:
        """Add w (R / R0 - 1)^2 to ``objective`` (D,) from the elastic forces ((D, N) vec3d [N]);
        returns R (D,) [N]."""
        m = self.model
        reaction = frame_force(m, self.axis, forces, requires_grad=requires_grad)
        wp.launch(
            seal_kernels.held_force_kernel,
            dim=m.design_count,
            inputs=[wp.float64(self.weight), self.initial, reaction],
            outputs=[objective],
            device=m.device,
        )
        return (reaction,)
