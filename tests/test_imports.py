"""``import warpmask`` stays light: the viewers', USD's and Ray's packages are not imported by it."""

from __future__ import annotations

import subprocess
import sys


def test_the_library_does_not_import_rerun_or_usd(tmp_path):
    code = (
        "import sys, warpmask, warpmask.design, warpmask.cli, warpmask.fit, warpmask.pipeline, warpmask.records, warpmask.report, warpmask.ray_batch, warpmask.compare; "
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('rerun', 'pxr', 'matplotlib', 'ray')); "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", out.stdout
