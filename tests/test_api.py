"""The public API: every name of ``warpmask.__all__`` resolves from its one home, ``import
warpmask`` imports no Warp, and the README's API example runs as written (with 2 design steps)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import warpmask

README = Path(__file__).resolve().parent.parent / "README.md"


def test_every_public_name_resolves_to_its_home_module():
    for name in warpmask.__all__:
        value = getattr(warpmask, name)
        if name != "__version__":
            assert value.__module__ == warpmask._MODULE_OF[name], name
    assert set(dir(warpmask)) >= set(warpmask.__all__)


def test_import_warpmask_loads_no_warp(tmp_path):
    code = (
        "import sys, warpmask; print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('warp', "
        "'numpy', 'rerun', 'pxr'))))"
    )
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(
            [str(Path(warpmask.__file__).resolve().parent.parent), os.environ.get("PYTHONPATH", "")]
        ),
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == ""


def test_the_readme_example_runs(tmp_path, monkeypatch):
    text = README.read_text()
    block = re.search(r"<!-- api-example[^\n]*-->\n```python\n(.*?)```", text, re.S)
    assert block, "README.md lost its API example"
    code = block.group(1)
    assert code.count("max_steps=30") == 1
    monkeypatch.chdir(tmp_path)
    exec(compile(code.replace("max_steps=30", "max_steps=2"), "README.md", "exec"), {})
    out = tmp_path / "out" / "api"
    assert (out / "design.json").is_file() and (out / "report.md").is_file()
    assert (out / "design.usda").read_text().count("timeSamples") > 0
