"""Reading a design back: the cushion of a ``design.json`` (written by ``warpmask design``) or of a
bare :meth:`~warpmask.geometry.cushion.CushionDesign.to_mapping` JSON (lengths in mm, angles in rad)."""

from __future__ import annotations

import json
from pathlib import Path

from warpmask.geometry.cushion import CushionDesign


class DesignFileError(ValueError):
    """A design file is missing, not JSON or not a warpmask design; the message names the file."""


def load_design(path: Path) -> CushionDesign:
    """The optimised design of a ``design.json`` (or a bare ``CushionDesign.to_mapping`` JSON)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DesignFileError(f"{path}: cannot read a design ({exc})") from None
    try:
        return CushionDesign.from_mapping(data.get("design", data))
    except (KeyError, ValueError, TypeError) as exc:
        raise DesignFileError(
            f"{path}: not a warpmask design ({exc}); give a design.json written by `warpmask design`"
        ) from None


def load_design_dir(design_dir: Path) -> CushionDesign:
    """The optimised design in ``design_dir/design.json``."""
    path = Path(design_dir) / "design.json"
    if not path.is_file():
        raise DesignFileError(f"{design_dir}: no design.json; give a folder written by `warpmask design`")
    return load_design(path)
