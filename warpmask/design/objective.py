"""The design objective (paper Eq. 14) and constraints (Sec. 5.1), on the device.

E = w1 E_leak / s1 + w2 E_comf / s2 + w3 E_regu + P_convex + B_height + B_volume + B_offset (+ P_boundary)
    (+ the seal objective's goals, :mod:`warpmask.design.seal_objective`)

* E_leak, E_comf: the measures of Eq. 12-13 at equilibrium (:mod:`warpmask.sim.measures`).  With
  ``normalise`` (the default) s1, s2 are the initial design's values, so w1 = w2 = 1 weighs a
  relative change of either measure alike; the paper's absolute weights (1.8e3, 1.11e-4, 1e-3,
  :meth:`ObjectiveWeights.paper`) belong to its own force and area scales, not to ours.
* E_regu keeps a cushion-like shape.  The paper defers it to a supplement we do not have, so it is
  our design, with the parts the paper and its code name (:class:`RegularisationWeights`):

  - ``length``: (1/P) sum_k ((L_k - L0_k) / L0_k)^2, L_k the length of key profile k's control
    polygon (wall end, wall b1, b0, flap b1, flap end);
  - ``similarity``: (1/P) sum_k sum_c ((p_kc - p0_kc) / s_c)^2, each key profile near its
    initial shape (s_c = 1 mm for lengths, 0.1 rad for theta);
  - ``neighbour``: (1/P) sum_k sum_c ((p_k+1,c - p_kc - (p0_k+1,c - p0_kc)) / s_c)^2: neighbouring
    profiles change alike, so the cushion stays smooth along the trajectory;
  - ``size``: (mean_k (b0_y,k - b0_y0,k) / 1 mm)^2, the mean ridge height.  Without it the cheapest
    way to lower both measures is to lift the whole ridge off the face (E_leak = 0, E_comf
    undefined once nothing touches): this term is what keeps the squeeze, and the contact;
  - ``width``: (mean_k (w_k - w0_k) / 1 mm)^2, w = b0_x - flap_end_x the mean flap width.

* Constraints: convex key-profile control polygons (Eq. 15-16) as a quadratic penalty on
  sin(turn) below ``convex_margin``; the flap a height field over the coronal plane (its x
  decreasing from the ridge to the free edge, so a mould piece can be drawn off along n) and a
  positive rest volume of every tet, both as IPC-style log barriers; the shell's thickness
  offset not folding, 1 + tau kappa > 0 along every sampled profile (the curvature kappa of the
  profile toward its offset side below 1 / tau: the tets of a finer sampling, e.g. the exported
  51 x 300 shell, stay positive), a log barrier too; the connector edge on the
  connector curve (Eq. 17): exact while the trajectory is fixed (the wall end b2 is not a
  variable), a quadratic penalty when the trajectory is free.

Each term is declared once, in :data:`warpmask.design.terms.TERMS` (its weight, its kernels, its
role, its margin): :class:`ShapeTerms` launches the shape terms' kernels, E_regu is the sum of the
terms marked regulariser, and :func:`constraint_margins` reports each constraint's margin on the host
(positive: satisfied).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmask.design.terms import (
    TERMS,
    MarginInputs,
    ShapeInputs,
    ShapeOutputs,
    Term,
    check_terms,
    launches,
    shape_terms,
)
from warpmask.design.weights import ConstraintSettings, ObjectiveWeights

#: Scale of each profile column in the regularisation: 1 mm, and 0.1 rad for theta.
PROFILE_SCALE = np.array([1.0, 1.0, 0.1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])


class ShapeTerms:
    """Launches the kernels of the registry's shape terms for a batch of designs.

    Parameters
    ----------
    initial_profiles : (D, P, 9) float
        Key profiles of the initial designs [mm, rad].
    initial_volume : wp.array2d(float64), (D, M)
        Rest volumes of the initial tets [mm^3].
    edge_nodes : (E,) int
        The connector-edge nodes (fixed).
    connector_curve : (D, C, 3) float or None
        The connector curve (closed polyline) [mm]; only for designs with a free trajectory.
    fine_initial_volume : wp.array2d(float64), (D, M_fine), or None
        Initial rest volumes (times ``fine_sign``, the mesh's orientation) of a finer shell (the
        exported one) whose tets the volume barrier keeps positive too; None: no fine shell.
    terms : tuple of Term
        The registry; its shape terms are the columns of :meth:`launch`'s terms, in order.
    """

    def __init__(
        self,
        *,
        initial_profiles: np.ndarray,
        initial_volume: wp.array,
        edge_nodes: np.ndarray,
        connector_curve: np.ndarray | None,
        weights: ObjectiveWeights,
        constraints: ConstraintSettings,
        thickness: float,
        device,
        fine_initial_volume: wp.array | None = None,
        fine_sign: float = 1.0,
        terms: tuple[Term, ...] = TERMS,
    ):
        check_terms(terms)
        self.device = device
        self.thickness = float(thickness)
        self.constraints = constraints
        self.weights = weights
        self.terms = shape_terms(terms)
        self.columns = {t.name: k for k, t in enumerate(self.terms)}
        self.launches = launches(self.terms)
        weight = [t.weight(weights, constraints) for t in self.terms]
        self.term_weights = wp.array(weight, dtype=wp.float64, device=device)
        self.roles = wp.array([t.role.value for t in self.terms], dtype=wp.int32, device=device)
        self.initial = wp.array(np.asarray(initial_profiles, dtype=np.float64), dtype=wp.float64, device=device)
        self.scale = wp.array(PROFILE_SCALE, dtype=wp.float64, device=device)
        self.initial_volume = initial_volume
        self.edge_nodes = wp.array(np.asarray(edge_nodes, dtype=np.int32), dtype=wp.int32, device=device)
        curve = None if connector_curve is None else np.asarray(connector_curve, dtype=np.float64)
        self.curve = None if curve is None else wp.array(curve, dtype=wp.vec3d, device=device)
        self.fine_initial = fine_initial_volume
        self.fine_sign = float(fine_sign)

    @property
    def design_count(self) -> int:
        return int(self.initial.shape[0])

    def launch(
        self,
        profiles: wp.array,
        sample_profiles: wp.array,
        volume: wp.array,
        rest: wp.array | None,
        fine_volume: wp.array | None = None,
        *,
        requires_grad: bool = False,
    ) -> tuple[wp.array, wp.array, wp.array | None]:
        """The weighted terms (D, T), 1 + tau kappa along the sampled profiles (D, n_t, 2
        OFFSET_SAMPLES) and the connector-edge squared distances (D, E) [mm^2] (None with a fixed
        trajectory)."""
        inputs = ShapeInputs(
            profiles=profiles,
            sample_profiles=sample_profiles,
            volume=volume,
            rest=rest,
            fine_volume=fine_volume,
            requires_grad=requires_grad,
        )
        shape = (int(profiles.shape[0]), len(self.terms))
        out = ShapeOutputs(terms=wp.zeros(shape, dtype=wp.float64, device=self.device, requires_grad=requires_grad))
        for launch in self.launches:
            launch.run(self, inputs, out)
        return out.terms, out.offset_ratio, out.boundary_distance


def constraint_margins(inputs: MarginInputs, terms: tuple[Term, ...] = TERMS) -> dict:
    """Each constraint's margin for one design, {key: value} in the order of ``terms``: positive
    where it holds, but ``boundary_mm``, a distance held below its tolerance (the registry's
    :class:`~warpmask.design.terms.Margin` of each constraint says what it measures)."""
    return {t.margin.key: t.margin.value(inputs) for t in terms if t.margin is not None}


def hard_violations(margins: dict, constraints: ConstraintSettings, terms: tuple[Term, ...] = TERMS) -> list[str]:
    """The hard constraints a design violates, in words (empty when it is valid)."""
    out = []
    for t in terms:
        m = t.margin
        if m is not None and m.violated(margins[m.key], constraints):
            out.append(m.message.format(value=margins[m.key], constraints=constraints))
    return out
