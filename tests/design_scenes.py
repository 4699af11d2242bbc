"""Small design problems for tests: the built-in headform with a coarse full-face cushion."""

from __future__ import annotations

from warpmask.pipeline import setup_scene
from warpmask.scene import scene_from_mapping

#: A coarse shell (5 x 16 x 2 samples, 320 tets) of the default scene: fast, still in contact
#: along the whole trajectory.
COARSE = {"n_u": 5, "n_t": 16, "n_h": 2}


def coarse_setup(device: str = "cpu", **tables):
    """The default scene on a coarse shell, with extra or replaced tables."""
    data = {"scene": {"name": "coarse"}, "face": {"headform": "medium"}, "cushion": {"template": "full-face"}, "discretisation": dict(COARSE)}
    data.update(tables)
    return setup_scene(scene_from_mapping(data), device=device)
