"""The stress benchmark's shards merge into one report: every shard's rows once, in face order,
each shard's run named, and finished only where every shard finished."""

from __future__ import annotations

import json

from tools import robustness_study
from tools.common import run_header


def _shard(path, shard, rows, finished):
    header = run_header("cpu", steps=1, samples=4, shard=shard)
    path.write_text(json.dumps({"header": header, "finished": finished, "cases": rows, "shards": None}))


def _row(face):
    return {
        "face": face,
        "kind": "sampled",
        "case": "expressions: neutral",
        "outcome": "designed",
        "valid": True,
        "violations": [],
        "seconds": 1.0,
    }


def test_shards_merge_into_one_report(tmp_path, monkeypatch):
    monkeypatch.setenv("WARPMASK_DATA", str(tmp_path))
    _shard(tmp_path / "a.json", "0/2", [_row("sample_1_00000"), _row("sample_1_00002")], True)
    _shard(tmp_path / "b.json", "1/2", [_row("sample_1_00001"), _row("sample_1_00003")], False)
    out = tmp_path / "merged.md"
    assert (
        robustness_study.main(["--merge", str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--out", str(out)]) == 0
    )
    merged = json.loads(out.with_suffix(".json").read_text())
    assert [r["face"] for r in merged["cases"]] == [f"sample_1_0000{k}" for k in range(4)]
    assert merged["finished"] is False and [s["shard"] for s in merged["shards"]] == ["0/2", "1/2"]
    text = out.read_text()
    assert "- shard 0/2:" in text and "- shard 1/2:" in text and "**in progress**" in text
    assert "| sampled | 4 | 4 | 0 | 0 |" in text
