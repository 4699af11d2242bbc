"""The weights of the design objective (paper Eq. 14) and the constraints' weights and thresholds:
frozen settings the objective terms (:mod:`warpmask.design.terms`) read their weights from.
Lengths in mm; see :mod:`warpmask.design.objective` for what each term is."""

from __future__ import annotations

from dataclasses import dataclass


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
    ``strap`` or ``seal`` > 0 also the seal objective's terms (beyond the paper; the registry's
    equilibrium terms, :mod:`warpmask.design.terms`)."""

    leak: float = 1.0
    comfort: float = 1.0
    regularisation: float = 1.0
    normalise: bool = True
    strap: float = 0.0  # the strap force an equilibrium needs (:mod:`warpmask.design.seal_objective`)
    seal: float = 0.0  # the seal deficit at the seal pressure
    hold_force: float = 0.0  # the initial frame force held (:mod:`warpmask.design.held_force`)
    regularisation_parts: RegularisationWeights = RegularisationWeights()

    def __post_init__(self):
        if self.hold_force > 0.0 and not self.normalise:
            raise ValueError(
                "the held frame force is relative to the initial design's: it needs the measures normalised "
                "([design] normalise = true)"
            )

    @classmethod
    def paper(cls) -> "ObjectiveWeights":
        """The paper's weights (1.8e3, 1.11e-4, 1e-3) on the absolute measures."""
        return cls(leak=1.8e3, comfort=1.11e-4, regularisation=1.0e-3, normalise=False)
