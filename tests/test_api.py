"""The public API: every name of ``warpmask.__all__`` resolves from its one home, and the README's
API example runs as written (with 2 design steps).  That ``import warpmask`` stays light is
tests/test_imports.py's."""

from __future__ import annotations

import re
from pathlib import Path

import warpmask

README = Path(__file__).resolve().parent.parent / "README.md"


def test_every_public_name_resolves_to_its_home_module():
    for name in warpmask.__all__:
        value = getattr(warpmask, name)
        if name != "__version__":
            assert value.__module__ == warpmask._MODULE_OF[name], name
    assert set(dir(warpmask)) >= set(warpmask.__all__)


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
