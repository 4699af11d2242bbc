"""Small design problems for tests: the built-in headform with a coarse full-face cushion."""

from __future__ import annotations

import json

from warpmask.commands.placement import setup_scene
from warpmask.io.scene import scene_from_mapping

#: A coarse shell (5 x 16 x 2 samples, 320 tets) of the default scene: fast, still in contact
#: along the whole trajectory.
COARSE = {"n_u": 5, "n_t": 16, "n_h": 2}


def coarse_setup(device: str = "cpu", **tables):
    """The default scene on a coarse shell, with extra or replaced tables."""
    data = {
        "scene": {"name": "coarse"},
        "face": {"headform": "medium"},
        "cushion": {"template": "full-face"},
        "discretisation": dict(COARSE),
    }
    data.update(tables)
    return setup_scene(scene_from_mapping(data), device=device)


def scene_file(tmp_path, *, place: bool = False, **tables):
    """The coarse scene as a TOML file in ``tmp_path``, with extra tables.  Its placement search is
    off unless ``place`` or a ``placement`` table is given: on by default in the library, it would
    add about 20 s to every design of a test that is not about it."""
    lines = [
        '[scene]\nname = "coarse"\n[face]\nheadform = "medium"\n[cushion]\ntemplate = "full-face"\n[discretisation]'
    ]
    lines += [f"{k} = {v}" for k, v in COARSE.items()]
    if not place and "placement" not in tables:
        lines.append("[placement]\nenabled = false")
    for table, values in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path = tmp_path / "coarse.toml"
    path.write_text("\n".join(lines) + "\n")
    return path
