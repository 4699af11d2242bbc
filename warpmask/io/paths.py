"""Where external data lives.

Scene files may name external data through ``${WARPMASK_DATA}`` (for example face scans and the
reference data of the paper's code): the environment variable holds the folder.
"""

from __future__ import annotations

import os
from pathlib import Path

DATA_ENV = "WARPMASK_DATA"


def data_root() -> Path | None:
    """Root folder of external data (``$WARPMASK_DATA``), or ``None`` when it is unset."""
    env = os.environ.get(DATA_ENV)
    return Path(env).expanduser() if env else None


def expand(path: str, base: Path | None = None) -> Path:
    """Expand ``${WARPMASK_DATA}`` and ``~`` in ``path``; make it absolute relative to ``base``."""
    if "${" + DATA_ENV + "}" in path or "$" + DATA_ENV in path:
        root = data_root()
        if root is None:
            raise FileNotFoundError(
                f"{path!r} refers to ${{{DATA_ENV}}}, which is not set and no data folder was found; "
                f"set {DATA_ENV} to the folder that holds the face and reference data"
            )
        path = path.replace("${" + DATA_ENV + "}", str(root)).replace("$" + DATA_ENV, str(root))
    p = Path(path).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    return p
