"""Small synthetic cushion designs for tests (no external data)."""

from __future__ import annotations

import numpy as np

from warpmask.geometry.bspline import PeriodicKnots
from warpmask.geometry.cushion import CushionDesign

#: b0_x, b0_y, theta, l_wall, l_flap, wall_end_x, wall_end_y, flap_end_x, flap_end_y [mm, rad]
PROFILE = np.array([0.0, 0.0, 0.1, 8.0, 6.0, 6.0, 20.0, -10.0, 3.0])


def oval_design(
    *,
    control_count: int = 20,
    key_count: int = 15,
    rx: float = 40.0,
    ry: float = 50.0,
    seed: int | None = None,
    squeeze: float = 0.0,
) -> CushionDesign:
    """An oval trajectory run clockwise seen from +z, with mildly varying key profiles.

    ``squeeze`` pinches the oval's sides inward (raising the curvature at the top and bottom).
    """
    a = 2 * np.pi * np.arange(control_count) / control_count
    x = rx * np.sin(a) * (1.0 - squeeze * np.cos(a) ** 2)
    y = ry * np.cos(a)
    z = -8.0 * np.sin(a) ** 2
    profiles = np.tile(PROFILE, (key_count, 1))
    if seed is not None:
        rng = np.random.default_rng(seed)
        profiles += rng.uniform(-1.0, 1.0, profiles.shape) * np.array([0.5, 0.5, 0.05, 1.0, 1.0, 0.5, 0.5, 0.5, 0.5])
    return CushionDesign(
        knots=PeriodicKnots.uniform(control_count),
        control_points=np.stack([x, y, z], axis=1),
        key_t=(np.arange(key_count) + 0.3) / key_count,
        key_profiles=profiles,
        name="oval",
    )
