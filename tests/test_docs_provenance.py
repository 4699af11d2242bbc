"""Every result file under docs/ says where its numbers come from: the command, the date, the
code (a commit, or the tree it ran from), the device and the Warp version.  A file written before
the tools recorded their run carries a header filled in afterwards, which says so (``recovered``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"
RESULTS = sorted(DOCS.rglob("*.json"))


def _header(data) -> dict:
    """The run header of a result file: its ``header`` table, or its entries at the top level."""
    if not isinstance(data, dict):
        return {}
    return data.get("header", data)


def _warp(header: dict) -> str | None:
    machine = header.get("machine")
    return machine.get("warp") if isinstance(machine, dict) else header.get("warp")


def test_docs_hold_result_files():
    assert len(RESULTS) > 20  # the check below has something to check


@pytest.mark.parametrize("path", RESULTS, ids=[str(p.relative_to(DOCS)) for p in RESULTS])
def test_every_result_file_records_its_run(path):
    header = _header(json.loads(path.read_text()))
    missing = [key for key in ("command", "date", "device") if not header.get(key)]
    if not (header.get("commit") or header.get("provenance")):
        missing.append("commit or provenance")
    if not _warp(header):
        missing.append("Warp version")
    assert not missing, f"{path.relative_to(DOCS)} does not record its {', '.join(missing)}"
