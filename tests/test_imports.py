"""``import warpmask`` stays light: the viewers', USD's and Ray's packages are not imported by it,
and the bare package (its public names resolve on first use) imports neither Warp nor NumPy."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import warpmask


def _loaded(tmp_path, imports: str, packages: tuple) -> str:
    """The top-level packages of ``packages`` that a fresh interpreter has loaded after ``imports``."""
    code = f"import sys, {imports}; print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in {packages!r})))"
    # The package under test, wherever it is imported from (a checkout or an install).
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(
            [str(Path(warpmask.__file__).resolve().parent.parent), os.environ.get("PYTHONPATH", "")]
        ),
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_the_library_does_not_import_rerun_or_usd(tmp_path):
    modules = (
        "warpmask, warpmask.commands.design, warpmask.cli, warpmask.commands.fit, warpmask.commands.placement, "
        "warpmask.records.frame, warpmask.records.recorders, warpmask.records.report, warpmask.commands.ray, "
        "warpmask.commands.compare, warpmask.mould.build, warpmask.mould.checks, warpmask.mould.report"
    )
    assert _loaded(tmp_path, modules, ("rerun", "pxr", "matplotlib", "ray")) == ""


def test_import_warpmask_loads_no_warp(tmp_path):
    assert _loaded(tmp_path, "warpmask", ("warp", "numpy", "rerun", "pxr")) == ""
