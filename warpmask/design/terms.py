"""The terms of the design objective (paper Eq. 14), each declared once, in :data:`TERMS`.

A :class:`Term` declares its name, where its weight comes from in the settings
(:class:`~warpmask.design.weights.ObjectiveWeights`, :class:`~warpmask.design.weights.ConstraintSettings`),
the launch that computes it, its :class:`TermRole` and, for a constraint, its :class:`Margin`:

    E = w1 E_leak / s1 + w2 E_comf / s2 + w3 E_regu + (CONSTRAINT terms) + (GOAL terms),

E_regu the sum of the REGULARISER terms (E_leak and E_comf, the measures of
:mod:`warpmask.sim.measures`, are no registered terms).  A launch is of one of two stages:

* :class:`ShapeLaunch`: terms of the rest shell alone (key profiles, sampled profiles, tet volumes),
  each written, weighted, into its column of the (D, T) terms array; column k is the k-th shape term
  of the registry.  They are evaluated for every design (their by-products are the margins) and are
  held while the equilibrium varies (the adjoint's dE/dx tape).
* :class:`EquilibriumLaunch`: terms of the deformed state (elastic forces, nodal areas, distances to
  the skin), built for a model only where one of its terms is weighted (> 0): the objective's kind
  (the seal objective's strap and seal weights); they add, weighted, into the objective and report
  their own quantities in the evaluation's rows.

Adding a term is one entry here (and its kernel): :class:`~warpmask.design.objective.ShapeTerms` and
:class:`~warpmask.design.map.DesignMap` take the registry (``terms``) and derive the columns, the
weights, E_regu and the margins from it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable, Iterable, Protocol

import numpy as np
import warp as wp

from warpmask.design.held_force import HeldForce
from warpmask.design.seal_objective import SealObjective
from warpmask.design.weights import ConstraintSettings, ObjectiveWeights
from warpmask.geometry.cushion import ProfileParam
from warpmask.kernels import shape_terms as shape_kernels
from warpmask.sim.model import Model


class TermRole(Enum):
    """Where a term enters Eq. 14 (the values are the kernels' role-sum columns)."""

    REGULARISER = shape_kernels.REGULARISER  # a part of E_regu, weighted by w3 too
    CONSTRAINT = shape_kernels.CONSTRAINT  # a penalty or a barrier, with its margin
    GOAL = shape_kernels.GOAL  # an objective of its own, weighted by its weight alone


class ShapeContext(Protocol):
    """What a shape launch reads of the objective it runs in
    (:class:`~warpmask.design.objective.ShapeTerms` is one): the device, the thickness tau [mm],
    the constraint settings, each term's column and weight, the initial key profiles and tet
    volumes, the profile scales, the connector-edge nodes and curve, the fine shell's initial
    volumes and orientation."""

    device: object
    thickness: float
    constraints: ConstraintSettings
    columns: dict
    term_weights: wp.array
    initial: wp.array
    scale: wp.array
    initial_volume: wp.array
    edge_nodes: wp.array
    curve: wp.array | None
    fine_initial: wp.array | None
    fine_sign: float


@dataclass(kw_only=True, frozen=True)
class ShapeInputs:
    """What the shape launches read, batched over D designs (device arrays, float64)."""

    profiles: wp.array  # (D, P, 9) key profiles [mm, rad]
    sample_profiles: wp.array  # (D, n_t, 9) every sampled profile [mm, rad]
    volume: wp.array  # (D, M) rest tet volumes [mm^3]
    rest: wp.array | None  # (D, N) vec3d rest nodes [mm]; read only with a free trajectory
    fine_volume: wp.array | None  # (D, M_fine) the fine shell's signed rest volumes [mm^3]; None: no fine shell
    requires_grad: bool


@dataclass(kw_only=True)
class ShapeOutputs:
    """What the shape launches write: the weighted terms and the by-products the margins read."""

    terms: wp.array  # (D, T) one column per shape term (zeroed: each launch adds into its columns)
    offset_ratio: wp.array | None = None  # (D, n_t, 2 OFFSET_SAMPLES) 1 + tau kappa along the sampled profiles
    boundary_distance: wp.array | None = None  # (D, E) connector-edge squared distances [mm^2]; free trajectory


@dataclass(kw_only=True, frozen=True)
class ShapeLaunch:
    """Kernels of terms of the rest shell: ``run(shape, inputs, outputs)`` adds each of its terms,
    weighted (``shape.term_weights`` (T,)), into its column (``shape.columns[name]``) of
    ``outputs.terms``.  One launch may compute several terms; it runs once."""

    run: Callable[[ShapeContext, ShapeInputs, ShapeOutputs], None]


class EquilibriumTerms(Protocol):
    """A model's launcher of equilibrium terms (what :attr:`EquilibriumLaunch.build` returns)."""

    reported: tuple[str, ...]  # names of the (D,) quantities ``launch`` returns, reported in the rows

    def launch(
        self, forces: wp.array, area: wp.array, phi: wp.array, objective: wp.array, *, requires_grad: bool
    ) -> tuple:
        """Add the weighted terms to ``objective`` (D,) from the elastic forces [N], the deformed nodal
        areas [mm^2] and the distances to the skin [mm] ((D, N) each); return the ``reported`` arrays."""

    def normalise(self, rows: list) -> None:
        """Scale the terms by the initial design's: ``rows`` are its evaluation's terms, one per design."""


@dataclass(kw_only=True, frozen=True)
class EquilibriumLaunch:
    """Terms of the deformed state: ``build(model, pressure=, weights=)`` gives the model's
    :class:`EquilibriumTerms` (``pressure``: the target pressure [MPa]; ``weights``: {name: weight}
    of its terms)."""

    build: Callable[..., EquilibriumTerms]


@dataclass(kw_only=True, frozen=True)
class MarginInputs:
    """One design's host arrays the margins read."""

    profiles: np.ndarray  # (P, 9) key profiles [mm, rad]
    sample_profiles: np.ndarray  # (S, 9) sampled profiles [mm, rad]
    volume_ratio: np.ndarray  # least V / V0 of the rest tets (the fine shell's too)
    offset_ratio: np.ndarray  # 1 + tau kappa along the sampled profiles
    boundary_distance: np.ndarray | None  # (E,) connector-edge squared distances [mm^2]; None: fixed trajectory


@dataclass(kw_only=True, frozen=True)
class Margin:
    """A constraint's margin: ``key`` its name in the margins (with its unit), ``value`` its value
    for one design, ``violated(value, constraints)`` whether a final design breaks the hard
    constraint, and ``message`` why in words (a ``str.format`` template of ``value`` and
    ``constraints``)."""

    key: str
    value: Callable[[MarginInputs], float]
    violated: Callable[[float, ConstraintSettings], bool]
    message: str


@dataclass(kw_only=True, frozen=True)
class Term:
    """One term of the objective: ``weight(weights, constraints)`` its weight, from the settings;
    ``launch`` what computes it (the terms of one launch share it); ``margin`` a constraint's."""

    name: str
    role: TermRole
    weight: Callable[[ObjectiveWeights, ConstraintSettings], float]
    launch: ShapeLaunch | EquilibriumLaunch
    margin: Margin | None = None


def check_terms(terms: tuple[Term, ...]) -> None:
    """Raise ValueError where ``terms`` is not a registry: names unique, a margin exactly on the
    shape constraints, equilibrium terms goals (they have no column for E_regu or a margin)."""
    names = [t.name for t in terms]
    if len(set(names)) != len(names):
        raise ValueError(f"term names must be unique: {names}")
    for t in terms:
        shape = isinstance(t.launch, ShapeLaunch)
        if (t.margin is not None) != (shape and t.role is TermRole.CONSTRAINT):
            raise ValueError(f"term {t.name!r}: a margin belongs to every shape constraint and to nothing else")
        if not shape and t.role is not TermRole.GOAL:
            raise ValueError(f"term {t.name!r}: an equilibrium term is a goal")


def shape_terms(terms: tuple[Term, ...]) -> tuple[Term, ...]:
    """The terms of the rest shell, in column order."""
    return tuple(t for t in terms if isinstance(t.launch, ShapeLaunch))


def launches(terms: Iterable[Term]) -> tuple:
    """The distinct launches of ``terms``, in the order of their first term."""
    return tuple(dict.fromkeys(t.launch for t in terms))


def build_equilibrium_terms(
    terms: tuple[Term, ...],
    model: Model,
    *,
    weights: ObjectiveWeights,
    constraints: ConstraintSettings,
    pressure: float,
) -> list:
    """The :class:`EquilibriumTerms` of ``terms`` on ``model`` with a weighted (> 0) term, at the
    target ``pressure`` [MPa]."""
    built = []
    for launch in launches(t for t in terms if isinstance(t.launch, EquilibriumLaunch)):
        w = {t.name: t.weight(weights, constraints) for t in terms if t.launch is launch}
        if any(v > 0.0 for v in w.values()):
            built.append(launch.build(model, pressure=pressure, weights=w))
    return built


# -- shape launches ----------------------------------------------------------------------------
def _key_profile_terms(shape: ShapeContext, inputs: ShapeInputs, out: ShapeOutputs) -> None:
    """length, similarity, neighbour and convexity per key profile, then size and width from the
    profiles' mean changes."""
    p, c, dev = inputs.profiles, shape.columns, shape.device
    d = int(p.shape[0])
    means = wp.zeros((d, 2), dtype=wp.float64, device=dev, requires_grad=inputs.requires_grad)
    wp.launch(
        shape_kernels.key_profile_terms_kernel,
        dim=(d, int(p.shape[1])),
        inputs=[
            shape.initial,
            shape.scale,
            shape.term_weights,
            wp.float64(shape.constraints.convex_margin),
            c["length"],
            c["similarity"],
            c["neighbour"],
            c["convexity"],
            p,
        ],
        outputs=[out.terms, means],
        device=dev,
    )
    wp.launch(
        shape_kernels.mean_terms_kernel,
        dim=d,
        inputs=[shape.term_weights, c["size"], c["width"], means],
        outputs=[out.terms],
        device=dev,
    )


def _height_field(shape: ShapeContext, inputs: ShapeInputs, out: ShapeOutputs) -> None:
    s = inputs.sample_profiles
    threshold = wp.float64(shape.constraints.height_threshold)
    wp.launch(
        shape_kernels.height_field_kernel,
        dim=(s.shape[0], s.shape[1]),
        inputs=[shape.term_weights, shape.columns["height_field"], threshold, s],
        outputs=[out.terms],
        device=shape.device,
    )


def _volume(shape: ShapeContext, inputs: ShapeInputs, out: ShapeOutputs) -> None:
    """The barrier on the simulated shell's tets and, where it is on, on the fine shell's."""
    head = [shape.term_weights, shape.columns["volume"], wp.float64(shape.constraints.volume_threshold)]
    shells = [(inputs.volume, 1.0, shape.initial_volume)]
    if inputs.fine_volume is not None and shape.fine_initial is not None:
        shells.append((inputs.fine_volume, shape.fine_sign, shape.fine_initial))
    for volume, sign, initial in shells:
        wp.launch(
            shape_kernels.volume_barrier_kernel,
            dim=volume.shape,
            inputs=[*head, wp.float64(sign), initial, volume],
            outputs=[out.terms],
            device=shape.device,
        )


def _boundary(shape: ShapeContext, inputs: ShapeInputs, out: ShapeOutputs) -> None:
    """The connector edge on its curve; nothing with a fixed trajectory (Eq. 17 holds exactly)."""
    if shape.curve is None:
        return
    dev = shape.device
    d, e = int(inputs.profiles.shape[0]), shape.edge_nodes.shape[0]
    segment = wp.zeros((d, e), dtype=wp.int32, device=dev)
    wp.launch(
        shape_kernels.closest_segment_kernel,
        dim=(d, e),
        inputs=[shape.edge_nodes, shape.curve, inputs.rest],
        outputs=[segment],
        device=dev,
    )
    out.boundary_distance = wp.zeros((d, e), dtype=wp.float64, device=dev, requires_grad=inputs.requires_grad)
    wp.launch(
        shape_kernels.boundary_penalty_kernel,
        dim=(d, e),
        inputs=[shape.term_weights, shape.columns["boundary"], shape.edge_nodes, shape.curve, segment, inputs.rest],
        outputs=[out.terms, out.boundary_distance],
        device=dev,
    )


def _offset(shape: ShapeContext, inputs: ShapeInputs, out: ShapeOutputs) -> None:
    s = inputs.sample_profiles
    dims = (s.shape[0], s.shape[1], 2 * shape_kernels.OFFSET_SAMPLES)
    out.offset_ratio = wp.zeros(dims, dtype=wp.float64, device=shape.device, requires_grad=inputs.requires_grad)
    threshold, thickness = wp.float64(shape.constraints.offset_threshold), wp.float64(shape.thickness)
    wp.launch(
        shape_kernels.offset_barrier_kernel,
        dim=dims,
        inputs=[shape.term_weights, shape.columns["offset"], threshold, thickness, s],
        outputs=[out.terms, out.offset_ratio],
        device=shape.device,
    )


KEY_PROFILES = ShapeLaunch(run=_key_profile_terms)
HEIGHT_FIELD = ShapeLaunch(run=_height_field)
VOLUME = ShapeLaunch(run=_volume)
BOUNDARY = ShapeLaunch(run=_boundary)
OFFSET = ShapeLaunch(run=_offset)


# -- equilibrium launches ----------------------------------------------------------------------
def _seal_objective(model: Model, *, pressure: float, weights: dict) -> SealObjective:
    return SealObjective(model, pressure=pressure, strap_weight=weights["strap"], seal_weight=weights["seal"])


SEAL = EquilibriumLaunch(build=_seal_objective)


def _held_force(model: Model, *, pressure: float, weights: dict) -> HeldForce:
    return HeldForce(model, weight=weights["hold_force"])


HOLD_FORCE = EquilibriumLaunch(build=_held_force)


# -- margins (host) ----------------------------------------------------------------------------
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


def _not_positive(value: float, constraints: ConstraintSettings) -> bool:
    return value <= 0.0


def _boundary_mm(m: MarginInputs) -> float:
    return 0.0 if m.boundary_distance is None else float(np.sqrt(np.max(m.boundary_distance)))


# -- the registry --------------------------------------------------------------------------------
#: Every term of the objective; the shape terms' order is their column order.
TERMS: tuple[Term, ...] = (
    # The control-polygon length change of each key profile.
    Term(
        name="length",
        role=TermRole.REGULARISER,
        weight=lambda w, c: w.regularisation_parts.length,
        launch=KEY_PROFILES,
    ),
    # The change of each key profile from the initial one.
    Term(
        name="similarity",
        role=TermRole.REGULARISER,
        weight=lambda w, c: w.regularisation_parts.similarity,
        launch=KEY_PROFILES,
    ),
    # The change of the difference between neighbouring key profiles.
    Term(
        name="neighbour",
        role=TermRole.REGULARISER,
        weight=lambda w, c: w.regularisation_parts.neighbour,
        launch=KEY_PROFILES,
    ),
    # The mean ridge height change (what keeps the squeeze onto the face).
    Term(
        name="size",
        role=TermRole.REGULARISER,
        weight=lambda w, c: w.regularisation_parts.size,
        launch=KEY_PROFILES,
    ),
    # The mean flap width change.
    Term(
        name="width",
        role=TermRole.REGULARISER,
        weight=lambda w, c: w.regularisation_parts.width,
        launch=KEY_PROFILES,
    ),
    # Quadratic penalty: convex key-profile control polygons (Eq. 15-16).
    Term(
        name="convexity",
        role=TermRole.CONSTRAINT,
        weight=lambda w, c: c.convexity_weight,
        launch=KEY_PROFILES,
        margin=Margin(
            key="convexity",
            value=lambda m: float(convexity_margins(m.profiles).min()),
            violated=_not_positive,
            message="a key profile's control polygon is not convex (sin(turn) {value:.3g} <= 0, Eq. 15-16)",
        ),
    ),
    # Barrier: the flap a height field over the coronal plane (demouldable along n).
    Term(
        name="height_field",
        role=TermRole.CONSTRAINT,
        weight=lambda w, c: c.height_weight,
        launch=HEIGHT_FIELD,
        margin=Margin(
            key="height_field_mm",
            value=lambda m: float(flap_steps(m.sample_profiles).min()),
            violated=_not_positive,
            message="the flap is not a height field along the demoulding direction (x step {value:.3g} mm <= 0)",
        ),
    ),
    # Barrier: a positive rest volume of every tet (the fine shell's too).
    Term(
        name="volume",
        role=TermRole.CONSTRAINT,
        weight=lambda w, c: c.volume_weight,
        launch=VOLUME,
        margin=Margin(
            key="volume_ratio",
            value=lambda m: float(np.min(m.volume_ratio)),
            violated=_not_positive,
            message="a rest tet is inverted (V / V0 = {value:.3g})",
        ),
    ),
    # Quadratic penalty: the connector edge on its curve (free trajectory only; Eq. 17).
    Term(
        name="boundary",
        role=TermRole.CONSTRAINT,
        weight=lambda w, c: c.boundary_weight,
        launch=BOUNDARY,
        # The connector edge's largest distance [mm] from its curve (0 with a fixed trajectory).
        margin=Margin(
            key="boundary_mm",
            value=_boundary_mm,
            violated=lambda value, c: value > c.boundary_tolerance,
            message="the connector edge leaves the connector curve by {value:.3g} mm"
            " (> {constraints.boundary_tolerance} mm, Eq. 17)",
        ),
    ),
    # Barrier: the shell's thickness offset does not fold (1 + tau kappa > 0).
    Term(
        name="offset",
        role=TermRole.CONSTRAINT,
        weight=lambda w, c: c.offset_weight,
        launch=OFFSET,
        margin=Margin(
            key="offset",
            value=lambda m: float(np.min(m.offset_ratio)),
            violated=_not_positive,
            message="a profile bends tighter than the shell thickness (1 + tau kappa = {value:.3g} <= 0):"
            " the shell folds",
        ),
    ),
    # The seal objective (:mod:`warpmask.design.seal_objective`): the strap force an equilibrium needs
    # and its seal deficit at the target pressure, reported as strap_N and seal_deficit.
    Term(name="strap", role=TermRole.GOAL, weight=lambda w, c: w.strap, launch=SEAL),
    Term(name="seal", role=TermRole.GOAL, weight=lambda w, c: w.seal, launch=SEAL),
    # The held frame force (:mod:`warpmask.design.held_force`): the initial design's push on the
    # frame kept, reported as frame_force_N.
    Term(name="hold_force", role=TermRole.GOAL, weight=lambda w, c: w.hold_force, launch=HOLD_FORCE),
)
check_terms(TERMS)
