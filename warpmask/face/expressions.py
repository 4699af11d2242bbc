"""Expression weights for faces drawn from a morphable model with an ARKit-style expression basis.

A face makes a few expressions at a time, mostly on both sides at once: a sleeping patient's jaw
drops, a smile pulls both mouth corners and squints the cheeks, a pucker purses the lips.
:attr:`ExpressionSampler.GROUPS` draws such faces: up to :data:`MAX_GROUPS` of the
:data:`EXPRESSION_GROUPS`, each at one intensity, the two sides of a paired shape within 30 % of
each other.  :attr:`ExpressionSampler.EVERY` sets every weight of the basis at once, U(0, scale):
a stress case that no face makes (a smile and a frown, jaw left and right, eyes shut and wide).

Weights are dimensionless in [0, 1] (the basis holds the change in mm at weight 1).
"""

from __future__ import annotations

from enum import Enum

import numpy as np


class ExpressionSampler(Enum):
    """How :func:`expression_weights` draws a face's expression weights."""

    GROUPS = "groups"  # a few co-activated groups of shapes, both sides together (a face's expressions)
    EVERY = "every"  # every shape at once, U(0, scale) each (a stress case)


#: Groups of ARKit shapes that act together, each a tuple of alternatives (one is drawn) of
#: shape-name tuples.  ``_L``/``_R`` pairs are the two sides of one movement.  Together the groups
#: name every shape of the ARKit set of 52 (and ICT-FaceKit's 53rd, the second cheek puff).
EXPRESSION_GROUPS: dict[str, tuple[tuple[str, ...], ...]] = {
    "jaw open": (("jawOpen",), ("jawOpen", "mouthClose")),  # the mouth falls open, or the lips stay closed
    "jaw forward": (("jawForward",),),
    "jaw sideways": (("jawLeft",), ("jawRight",)),
    "smile": (("mouthSmile_L", "mouthSmile_R", "cheekSquint_L", "cheekSquint_R"),),
    "frown": (("mouthFrown_L", "mouthFrown_R"),),
    "dimple": (("mouthDimple_L", "mouthDimple_R"),),
    "stretch": (("mouthStretch_L", "mouthStretch_R"),),
    "press": (("mouthPress_L", "mouthPress_R"),),
    "lower lip down": (("mouthLowerDown_L", "mouthLowerDown_R"),),
    "upper lip up": (("mouthUpperUp_L", "mouthUpperUp_R"),),
    "pucker": (("mouthPucker",),),
    "funnel": (("mouthFunnel",),),
    "lips roll in": (("mouthRollLower", "mouthRollUpper"),),
    "lips shrug": (("mouthShrugLower", "mouthShrugUpper"),),
    "mouth sideways": (("mouthLeft",), ("mouthRight",)),
    "cheek puff": (("cheekPuff_L", "cheekPuff_R"),),
    "sneer": (("noseSneer_L", "noseSneer_R"),),
    "brows up": (("browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"),),
    "brows down": (("browDown_L", "browDown_R"),),
    "blink": (("eyeBlink_L", "eyeBlink_R"),),
    "squint": (("eyeSquint_L", "eyeSquint_R"),),
    "eyes wide": (("eyeWide_L", "eyeWide_R"),),
    "gaze": (
        ("eyeLookUp_L", "eyeLookUp_R"),
        ("eyeLookDown_L", "eyeLookDown_R"),
        ("eyeLookIn_L", "eyeLookOut_R"),  # both eyes to the subject's right
        ("eyeLookOut_L", "eyeLookIn_R"),
    ),
}
#: The most groups one face shows at once (a face draws 0 to this many, each count as likely).
MAX_GROUPS = 3
#: The two sides of a paired shape differ by up to this fraction of the group's intensity.
ASYMMETRY = 0.3


def expression_weights(
    names, sampler: ExpressionSampler, scale: float, rng: np.random.Generator
) -> tuple[np.ndarray, list[str]]:
    """One face's expression weights (E,) in [0, ``scale``] for the basis shapes ``names`` (E,), and
    the groups it shows (for :attr:`ExpressionSampler.GROUPS`; empty for ``EVERY``).

    ``GROUPS`` draws the group count uniformly from 0 to :data:`MAX_GROUPS`, that many distinct
    groups, one alternative of each and an intensity U(0, ``scale``) per group; a shape's weight is
    the intensity times U(1 − :data:`ASYMMETRY`, 1) (so the two sides differ a little), capped at 1.
    Groups whose shapes are not all in ``names`` are never drawn."""
    names = [str(n) for n in names]
    weights = np.zeros(len(names))
    if sampler is ExpressionSampler.EVERY:
        return rng.uniform(0.0, scale, len(names)), []
    index = {n: i for i, n in enumerate(names)}
    usable = [g for g, alts in EXPRESSION_GROUPS.items() if all(s in index for alt in alts for s in alt)]
    count = min(int(rng.integers(0, MAX_GROUPS + 1)), len(usable))
    shown = [usable[i] for i in sorted(rng.choice(len(usable), size=count, replace=False))]
    for group in shown:
        alternatives = EXPRESSION_GROUPS[group]
        shapes = alternatives[int(rng.integers(len(alternatives)))]
        intensity = rng.uniform(0.0, scale)
        for shape in shapes:
            weights[index[shape]] = min(1.0, intensity * rng.uniform(1.0 - ASYMMETRY, 1.0))
    return weights, shown
