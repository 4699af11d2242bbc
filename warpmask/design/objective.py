"""The design objective (paper Eq. 14) and constraints (Sec. 5.1), on the device.

E = w1 E_leak / s1 + w2 E_comf / s2 + w3 E_regu + P_convex + B_height + B_volume (+ P_boundary)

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

:func:`constraint_margins` reports each constraint's margin on the host (positive: satisfied).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpmask.geometry.cushion import ProfileParam
from warpmask.kernels import shape_terms as terms_kernels

#: Scale of each profile column in the regularisation: 1 mm, and 0.1 rad for theta.
PROFILE_SCALE = np.array([1.0, 1.0, 0.1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])

TERM_NAMES = ("length", "similarity", "neighbour", "size", "width", "convexity", "height_field", "volume", "boundary", "offset")


@dataclass(kw_only=True, frozen=True)
class RegularisationWeights:
    """Weights of the parts of E_regu (see the module docstring)."""

    length: float = 10.0
    similarity: float = 0.01
    neighbour: float = 0.1
    size: float = 1.0
    width: float = 0.1


@dataclass(kw_only=True, frozen=True)
class ConstraintSettings:
    """Weights and thresholds of the constraint terms.

    ``convex_margin``: sin(turn) below which the convexity penalty acts; ``height_threshold``
    [mm]: the flap's control-polygon x steps below which the height-field barrier acts;
    ``volume_threshold``: the ratio V / V0 of a tet's rest volume to its initial one below
    which the volume barrier acts; ``offset_threshold``: the value of 1 + tau kappa below which
    the offset barrier acts; ``boundary_tolerance`` [mm]: how far the connector edge may
    leave its curve in a final design (free trajectory only).
    """

    convexity_weight: float = 100.0
    convex_margin: float = 0.05
    height_weight: float = 1.0
    height_threshold: float = 0.5
    volume_weight: float = 1.0
    volume_threshold: float = 0.25
    offset_weight: float = 1.0
    offset_threshold: float = 0.5
    boundary_weight: float = 100.0
    boundary_tolerance: float = 0.05


@dataclass(kw_only=True, frozen=True)
class ObjectiveWeights:
    """w1, w2, w3 of Eq. 14, the measure constants, and whether to normalise the measures; with
    ``strap`` or ``seal`` > 0 also the seal objective's terms (beyond the paper)."""

    leak: float = 1.0
    comfort: float = 1.0
    regularisation: float = 1.0
    normalise: bool = True
    strap: float = 0.0  # the strap force an equilibrium needs (:mod:`warpmask.design.seal_objective`)
    seal: float = 0.0  # the seal deficit at the seal pressure
    regularisation_parts: RegularisationWeights = RegularisationWeights()

    @classmethod
    def paper(cls) -> "ObjectiveWeights":
        """The paper's weights (1.8e3, 1.11e-4, 1e-3) on the absolute measures."""
        return cls(leak=1.8e3, comfort=1.11e-4, regularisation=1.0e-3, normalise=False)


class ShapeTerms:
    """Launches the regularisation and constraint kernels for a batch of designs.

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
    ):
        self.device = device
        self.thickness = float(thickness)
        self.constraints = constraints
        self.weights = weights
        r = weights.regularisation_parts
        c = constraints
        column = np.zeros(terms_kernels.TERM_COUNT)
        column[[terms_kernels.LENGTH, terms_kernels.SIMILARITY, terms_kernels.NEIGHBOUR, terms_kernels.SIZE, terms_kernels.WIDTH]] = [r.length, r.similarity, r.neighbour, r.size, r.width]
        column[[terms_kernels.CONVEXITY, terms_kernels.HEIGHT_FIELD, terms_kernels.VOLUME, terms_kernels.BOUNDARY, terms_kernels.OFFSET]] = [
            c.convexity_weight,
            c.height_weight,
            c.volume_weight,
            c.boundary_weight,
            c.offset_weight,
        ]
        self.term_weights = wp.array(column, dtype=wp.float64, device=device)
        self.initial = wp.array(np.asarray(initial_profiles, dtype=np.float64), dtype=wp.float64, device=device)
        self.scale = wp.array(PROFILE_SCALE, dtype=wp.float64, device=device)
        self.initial_volume = initial_volume
        self.edge_nodes = wp.array(np.asarray(edge_nodes, dtype=np.int32), dtype=wp.int32, device=device)
        self.curve = None if connector_curve is None else wp.array(np.asarray(connector_curve, dtype=np.float64), dtype=wp.vec3d, device=device)
        self.fine_initial = fine_initial_volume
        self.fine_sign = float(fine_sign)

    @property
    def design_count(self) -> int:
        return int(self.initial.shape[0])

    def launch(self, profiles: wp.array, sample_profiles: wp.array, volume: wp.array, rest: wp.array, fine_volume: wp.array | None = None, *, requires_grad: bool = False) -> tuple[wp.array, wp.array, wp.array | None]:
        """The weighted terms (D, TERM_COUNT), 1 + tau kappa along the sampled profiles
        (D, n_t, 2 OFFSET_SAMPLES) and the connector-edge squared distances (D, E) [mm^2] (None
        with a fixed trajectory)."""
        dev = self.device
        d, p = int(profiles.shape[0]), int(profiles.shape[1])
        c = self.constraints
        terms = wp.zeros((d, terms_kernels.TERM_COUNT), dtype=wp.float64, device=dev, requires_grad=requires_grad)
        means = wp.zeros((d, 2), dtype=wp.float64, device=dev, requires_grad=requires_grad)
        wp.launch(terms_kernels.key_profile_terms_kernel, dim=(d, p), inputs=[self.initial, self.scale, self.term_weights, wp.float64(c.convex_margin), profiles], outputs=[terms, means], device=dev)
        wp.launch(terms_kernels.mean_terms_kernel, dim=d, inputs=[self.term_weights, means], outputs=[terms], device=dev)
        wp.launch(terms_kernels.height_field_kernel, dim=(d, sample_profiles.shape[1]), inputs=[self.term_weights, wp.float64(c.height_threshold), sample_profiles], outputs=[terms], device=dev)
        wp.launch(terms_kernels.volume_barrier_kernel, dim=volume.shape, inputs=[self.term_weights, wp.float64(c.volume_threshold), wp.float64(1.0), self.initial_volume, volume], outputs=[terms], device=dev)
        if fine_volume is not None and self.fine_initial is not None:
            wp.launch(
                terms_kernels.volume_barrier_kernel,
                dim=fine_volume.shape,
                inputs=[self.term_weights, wp.float64(c.volume_threshold), wp.float64(self.fine_sign), self.fine_initial, fine_volume],
                outputs=[terms],
                device=dev,
            )
        n_t = sample_profiles.shape[1]
        ratio = wp.zeros((d, n_t, 2 * terms_kernels.OFFSET_SAMPLES), dtype=wp.float64, device=dev, requires_grad=requires_grad)
        wp.launch(
            terms_kernels.offset_barrier_kernel,
            dim=ratio.shape,
            inputs=[self.term_weights, wp.float64(c.offset_threshold), wp.float64(self.thickness), sample_profiles],
            outputs=[terms, ratio],
            device=dev,
        )
        if self.curve is None:
            return terms, ratio, None
        e = self.edge_nodes.shape[0]
        segment = wp.zeros((d, e), dtype=wp.int32, device=dev)
        wp.launch(terms_kernels.closest_segment_kernel, dim=(d, e), inputs=[self.edge_nodes, self.curve, rest], outputs=[segment], device=dev)
        distance = wp.zeros((d, e), dtype=wp.float64, device=dev, requires_grad=requires_grad)
        wp.launch(terms_kernels.boundary_penalty_kernel, dim=(d, e), inputs=[self.term_weights, self.edge_nodes, self.curve, segment, rest], outputs=[terms, distance], device=dev)
        return terms, ratio, distance


def convexity_margins(profiles: np.ndarray) -> np.ndarray:
    """(P, 2) sin(turn) of the wall and flap corners of each key profile (> 0: convex, Eq. 15-16)."""
    p = np.asarray(profiles, dtype=np.float64)
    b0 = p[:, [ProfileParam.B0_X, ProfileParam.B0_Y]]
    t = np.stack([np.cos(p[:, ProfileParam.THETA]), np.sin(p[:, ProfileParam.THETA])], axis=1)
    w2 = p[:, [ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]]
    w1 = b0 + p[:, [ProfileParam.WALL_LENGTH]] * t
    f1 = b0 - p[:, [ProfileParam.FLAP_LENGTH]] * t
    f2 = p[:, [ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]]

    def turn(a, b):
        return -(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))

    return np.stack([turn(b0 - w1, w2 - w1), turn(f2 - f1, b0 - f1)], axis=1)


def flap_steps(sample_profiles: np.ndarray) -> np.ndarray:
    """(S, 2) the flap's control-polygon x steps [mm] of each sampled profile (> 0: height field)."""
    p = np.asarray(sample_profiles, dtype=np.float64)
    b1x = p[:, ProfileParam.B0_X] - p[:, ProfileParam.FLAP_LENGTH] * np.cos(p[:, ProfileParam.THETA])
    return np.stack([p[:, ProfileParam.B0_X] - b1x, b1x - p[:, ProfileParam.FLAP_END_X]], axis=1)


def constraint_margins(profiles: np.ndarray, sample_profiles: np.ndarray, volume_ratio: np.ndarray, offset_ratio: np.ndarray, boundary_distance: np.ndarray | None) -> dict:
    """Each constraint's margin for one design (positive where it holds).

    ``convexity``: least sin(turn) of the key profiles' corners (Eq. 15-16); ``height_field_mm``:
    least x step of the sampled flaps; ``volume_ratio``: least V / V0 over the rest tets (> 0 means
    no tet is inverted); ``offset``: least 1 + tau kappa along the sampled profiles (> 0: the
    shell's offset does not fold); ``boundary_mm``: the connector edge's largest distance from its curve
    (0 with a fixed trajectory; the margin is tolerance - distance).
    """
    return {
        "convexity": float(convexity_margins(profiles).min()),
        "height_field_mm": float(flap_steps(sample_profiles).min()),
        "volume_ratio": float(np.min(volume_ratio)),
        "offset": float(np.min(offset_ratio)),
        "boundary_mm": 0.0 if boundary_distance is None else float(np.sqrt(np.max(boundary_distance))),
    }


def hard_violations(margins: dict, constraints: ConstraintSettings) -> list[str]:
    """The hard constraints a design violates, in words (empty when it is valid)."""
    out = []
    if margins["convexity"] <= 0.0:
        out.append(f"a key profile's control polygon is not convex (sin(turn) {margins['convexity']:.3g} <= 0, Eq. 15-16)")
    if margins["height_field_mm"] <= 0.0:
        out.append(f"the flap is not a height field along the demoulding direction (x step {margins['height_field_mm']:.3g} mm <= 0)")
    if margins["volume_ratio"] <= 0.0:
        out.append(f"a rest tet is inverted (V / V0 = {margins['volume_ratio']:.3g})")
    if margins["offset"] <= 0.0:
        out.append(f"a profile bends tighter than the shell thickness (1 + tau kappa = {margins['offset']:.3g} <= 0): the shell folds")
    if margins["boundary_mm"] > constraints.boundary_tolerance:
        out.append(f"the connector edge leaves the connector curve by {margins['boundary_mm']:.3g} mm (> {constraints.boundary_tolerance} mm, Eq. 17)")
    return out

