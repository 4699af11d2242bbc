"""The cushion's rigid placement on the face as six design variables, optimised with the design
map's adjoint before the shape is (beyond the paper, whose placement is fixed by hand).

The trajectory's control points move as p(v) = c + R(v) (p0 - c) + t(v), c their centroid:

* t = v0 lateral + v1 up + v2 n [mm], along the axes of the face frame;
* R = R_lateral(v3 / L) R_up(v4 / L) R_n(v5 / L), rotations about those axes through c, with L
  the loop's mean distance from c [mm]: each variable is then about a millimetre of motion at
  the rim, so that one step size suits all six.

The key profiles keep their coronal frames (the mask axis n stays the frame's): a tilt tilts the
loop and the connector edge with it, and sets the cushion deeper on one side than on the other.
The design map must vary the trajectory (``free_trajectory``) with the connector-edge term off,
since the placement moves that edge on purpose.  The objective is the design's with the
initial frame force held (:mod:`warpmask.design.held_force`), so that a placement wins by
spreading the force, not by pressing less, and a quadratic wall beyond ``max_shift`` [mm] and
``max_tilt`` [rad] keeps the search where the contact field reaches (its grid extends 10 mm
beyond the rest shell).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from warpmask.design.map import DesignMap, Evaluation
from warpmask.design.optimizer import OptimiserSettings, minimise
from warpmask.geometry.templates import CushionSize

BOUND_WEIGHT = 10.0  # of the wall beyond the bounds, against about 2 for the normalised measures


@dataclass(kw_only=True, frozen=True)
class PlacementSettings:
    """Settings of the placement and size search (a scene's ``[placement]`` table).

    ``sizes``: the template sizes tried (a cushion that is not a template keeps its own);
    ``steps``: optimiser steps per size; ``hold_force_weight``: the held frame force's weight;
    ``max_shift`` [mm] and ``max_tilt`` [rad]: the search's bounds.
    """

    sizes: tuple = (CushionSize.SMALL, CushionSize.MEDIUM, CushionSize.LARGE)
    steps: int = 15
    hold_force_weight: float = 100.0
    max_shift: float = 6.0
    max_tilt: float = 0.1

    def __post_init__(self):
        problems = []
        if not self.sizes:
            problems.append("sizes must name at least one size")
        if self.steps < 1:
            problems.append(f"steps must be at least 1, got {self.steps}")
        if not (self.hold_force_weight > 0.0):
            problems.append(f"hold_force_weight must be > 0 (the search holds the force), got {self.hold_force_weight}")
        if not (self.max_shift > 0.0 and self.max_tilt > 0.0):
            problems.append(f"max_shift and max_tilt must be > 0, got {self.max_shift} and {self.max_tilt}")
        if problems:
            raise ValueError("; ".join(problems))


def _axis_rotation(axis: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """R(angle) about a unit axis and its derivative dR/dangle = K R (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    r = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)
    return r, k @ r


class RigidPlacement:
    """The map v (6,) -> control points (K, 3) [mm] of the module docstring, and its chain rule.

    Parameters
    ----------
    control_points : (K, 3) float
        The trajectory's control points as placed [mm].
    frame : tuple of three (3,) float
        Unit lateral, up and normal of the face frame.
    """

    def __init__(self, control_points: np.ndarray, frame: tuple):
        self.p0 = np.asarray(control_points, dtype=np.float64)
        self.axes = np.array(frame, dtype=np.float64)  # rows: lateral, up, n
        self.centre = self.p0.mean(axis=0)
        self.radius = float(np.linalg.norm(self.p0 - self.centre, axis=1).mean())

    def _rotation(self, v: np.ndarray) -> tuple[np.ndarray, list]:
        """R(v) and dR/dv_{3,4,5}."""
        parts = [_axis_rotation(self.axes[i], v[3 + i] / self.radius) for i in range(3)]
        (ra, da), (rb, db), (rc, dc) = parts
        scale = 1.0 / self.radius
        return ra @ rb @ rc, [scale * da @ rb @ rc, scale * ra @ db @ rc, scale * ra @ rb @ dc]

    def control_points(self, v: np.ndarray) -> np.ndarray:
        """p(v) (K, 3) [mm]."""
        v = np.asarray(v, dtype=np.float64)
        r, _ = self._rotation(v)
        return self.centre + (self.p0 - self.centre) @ r.T + v[:3] @ self.axes

    def chain(self, v: np.ndarray, grad_points: np.ndarray) -> np.ndarray:
        """dE/dv (6,) from dE/dp (K, 3)."""
        v = np.asarray(v, dtype=np.float64)
        g = np.asarray(grad_points, dtype=np.float64)
        _, dr = self._rotation(v)
        arm = self.p0 - self.centre
        shift = self.axes @ g.sum(axis=0)
        turn = [float(np.sum(g * (arm @ d.T))) for d in dr]
        return np.concatenate([shift, turn])

    def translation(self, v: np.ndarray) -> np.ndarray:
        """(lateral, up, n) shift [mm]."""
        return np.asarray(v[:3], dtype=np.float64).copy()

    def tilt(self, v: np.ndarray) -> np.ndarray:
        """Rotations about (lateral, up, n) [rad]."""
        return np.asarray(v[3:], dtype=np.float64) / self.radius


@dataclass(kw_only=True)
class PlacedCushion:
    """The placement a search found: the variables, the cushion, and its start and end."""

    v: np.ndarray  # (6,) the variables of RigidPlacement
    translation: np.ndarray  # (3,) (lateral, up, n) [mm]
    tilt: np.ndarray  # (3,) about (lateral, up, n) [rad]
    design: object  # the placed CushionDesign
    start: Evaluation
    end: Evaluation
    steps: int
    stop: str


def _bounds(v: np.ndarray, settings: PlacementSettings, radius: float) -> tuple[float, np.ndarray]:
    """The quadratic wall beyond the bounds and its gradient."""
    limit = np.array([settings.max_shift] * 3 + [settings.max_tilt * radius] * 3)
    over = np.maximum(np.abs(v) / limit - 1.0, 0.0)
    return BOUND_WEIGHT * float(over @ over), BOUND_WEIGHT * 2.0 * over * np.sign(v) / limit


class PlacementObjective:
    """v (6,) -> the map's objective and dE/dv at the cushion placed by ``rigid`` (the map's
    key profiles stay), plus the wall beyond the settings' bounds."""

    def __init__(self, design_map: DesignMap, rigid: RigidPlacement, settings: PlacementSettings):
        if not design_map.free_trajectory or design_map.model.design_count != 1:
            raise ValueError("the placement search needs a map of one design with a free trajectory")
        self.design_map, self.rigid, self.settings = design_map, rigid, settings
        self.profile_count = design_map.variable_count - rigid.p0.size
        self.cp0 = design_map.control_points0[0]

    def variables(self, v: np.ndarray) -> np.ndarray:
        """The map's variables z of placement v."""
        return np.concatenate([np.zeros(self.profile_count), (self.rigid.control_points(v) - self.cp0).ravel()])

    def __call__(self, v: np.ndarray, gradient: bool = False) -> Evaluation:
        e = self.design_map.evaluate(self.variables(v), gradient)
        if not e.valid:
            return e
        wall, wall_grad = _bounds(v, self.settings, self.rigid.radius)
        g = None
        if e.gradient is not None:
            g = self.rigid.chain(v, e.gradient[self.profile_count :].reshape(-1, 3)) + wall_grad
        return replace(e, objective=e.objective + wall, gradient=g)


def optimise_placement(
    design_map: DesignMap, rigid: RigidPlacement, settings: PlacementSettings, *, on_step=None
) -> PlacedCushion:
    """Minimise the map's objective over the six placement variables from v = 0 (the cushion as
    placed); ``design_map`` is of one design with a free trajectory."""
    objective = PlacementObjective(design_map, rigid, settings)
    optimiser = OptimiserSettings(max_steps=settings.steps, initial_step=0.5, max_step=2.0)
    result = minimise(objective, np.zeros(6), optimiser, on_step=on_step, on_accept=design_map.accept)
    v = result.z
    return PlacedCushion(
        v=v,
        translation=rigid.translation(v),
        tilt=rigid.tilt(v),
        design=design_map.design_at(objective.variables(v)),
        start=result.history[0].evaluation,
        end=result.best,
        steps=len(result.history) - 1,
        stop=result.stop.value,
    )
