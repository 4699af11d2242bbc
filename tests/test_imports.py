"""``import warpmask`` stays light: the viewers', USD's and Ray's packages are not imported by it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import warpmask


def test_the_library_does_not_import_rerun_or_usd(tmp_path):
    code = (
        "import sys, warpmask, warpmask.commands.design, warpmask.cli, warpmask.commands.fit, "
        "warpmask.commands.placement, warpmask.records.frame, warpmask.records.recorders, warpmask.records.report, "
        "warpmask.commands.ray, warpmask.commands.compare, warpmask.mould.build, warpmask.mould.checks, "
        "warpmask.mould.report; "
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('rerun', 'pxr', 'matplotlib', 'ray')); "
        "print(','.join(heavy))"
    )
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
    assert out.stdout.strip() == "", out.stdout
