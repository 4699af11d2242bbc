"""The studies of tools/: each CPU study of ``all --quick`` runs and records where its numbers come from.

One run of ``python -m tools.bench all --quick --out TMP`` (tiny settings, no external data; about a
minute on 2 CPU cores): it must exit 0, write every study's results under TMP (none in docs/), and every
result JSON must carry the run header of tools.common: command, date, commit, device and Warp version.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
QUICK_RESULTS = (  # what each study of all --quick writes (tools/bench.py: outputs)
    "bench/fit_cpu.json",
    "bench/band_cpu.json",
    "fit_speed_error.md",
    "bench/fit_baseline_cpu.json",
    "gradients.json",
    "bench/scaling_cpu.json",
    "bench/tissue_cpu.json",
    "contact_weight.json",
    "fit_results.json",
    "convergence.json",
    "material_model.json",
    "bench/skin_grid_cpu.json",
    "bench/ladder_cpu.json",
    "bench/kernel_build.json",
    "strap_design_face1.json",
    "benchmarks.md",
)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench_quick")
    command = [sys.executable, "-m", "tools.bench", "all", "--quick", "--out", str(out)]
    proc = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    return proc, out


def test_all_quick_exits_cleanly(quick_run):
    proc, _ = quick_run
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]


def test_every_study_wrote_its_results(quick_run):
    _, out = quick_run
    missing = [name for name in QUICK_RESULTS if not (out / name).is_file()]
    assert not missing, f"not written: {missing}"


def test_every_result_records_its_run(quick_run):
    _, out = quick_run
    results = sorted(out.rglob("*.json"))
    assert results
    for path in results:
        data = json.loads(path.read_text())
        header = data.get("header", data)  # a header table, or its entries at the top level
        for key in ("command", "date", "commit", "device", "device_name"):
            assert header.get(key), f"{path.relative_to(out)}: no {key} in its run header"
        assert header["machine"]["warp"], f"{path.relative_to(out)}: no Warp version"
        assert "tools.bench" in header["command"], header["command"]


def test_fit_faces_worker_process_fits(quick_run):
    _, out = quick_run
    (case,) = json.loads((out / "fit_results.json").read_text())["results"]  # the default scene, in its own process
    assert case["status"] == "converged", case.get("error")


def test_bench_dispatches_every_study():
    from tools.bench import STUDIES

    shared = {"__init__", "bench", "common", "hertz"}  # the package's modules that are no study
    modules = {path.stem for path in (REPO_ROOT / "tools").glob("*.py")} - shared
    assert modules == {module for module, _ in STUDIES.values()}


def test_strap_design_beats_a_baseline_only_on_both_measures():
    from tools.strap_design import beaten

    def point(label, kind, leak, comf, error=None):
        return {"label": label, "kind": kind, "scored": {"E_leak": leak, "E_comf": comf, "error": error}}

    points = [
        point("paper", "baseline", 100.0, 1e-4),
        point("generic", "baseline", 300.0, 3e-4, error="not balanced"),  # unscored: no verdict against it
        point("start, 15 keys", "start", 50.0, 0.5e-4),  # a start is no design
        point("designed a=0.5", "design", 90.0, 2e-4),  # lower E_leak only
        point("designed a=0.7", "design", 80.0, 0.9e-4),  # both lower
        point("designed a=0.9", "design", 10.0, 0.1e-4, error="did not converge"),
    ]
    assert beaten(points) == {"paper": ["designed a=0.7"]}


def test_strap_design_seals_lighter_needs_less_strap_and_a_lower_peak():
    from tools.strap_design import seals_lighter

    def point(label, kind, soft):
        return {"label": label, "kind": kind, "scored": {"error": None, "soft": soft}}

    def sealed(strap, peak):
        return {"status": "found", "strap_force_N": strap, "peak_pressure_MPa": peak}

    points = [
        point("paper", "baseline", sealed(27.0, 0.033)),
        point("generic", "baseline", {"status": "below-range", "strap_force_N": None, "peak_pressure_MPa": None}),
        point("designed a=0.5", "design", sealed(25.0, 0.030)),  # both lower
        point("designed a=0.7", "design", sealed(24.0, 0.040)),  # less strap, higher peak
        point("designed a=0.9", "design", {"status": "below-range", "strap_force_N": None, "peak_pressure_MPa": None}),
    ]
    # a baseline that never seals is beaten by every design that seals
    assert seals_lighter(points) == {"paper": ["designed a=0.5"], "generic": ["designed a=0.5", "designed a=0.7"]}


def test_pareto_dominance_needs_both_measures_lower_and_a_cheaper_lighter_seal():
    from tools.pareto_front import EQUAL, RIGID, SEALING, SOFT, dominance

    def point(label, leak, comf, strap, peak, error=None):
        return {
            "label": label,
            "fair": {
                RIGID: {EQUAL: {"E_leak": leak, "E_comf": comf, "error": error}},
                SOFT: {SEALING: {"strap_force_N": strap, "max_pressure_MPa": peak, "error": None}},
            },
        }

    points = [
        point("paper", 100.0, 1e-4, 30.0, 0.5),
        point("designed a=0.1", 90.0, 2e-4, 25.0, 0.4),  # lower E_leak only; seals lighter
        point("designed a=0.5", 80.0, 0.9e-4, 35.0, 0.3),  # both lower; needs more strap
        point("designed a=0.9", 50.0, 0.5e-4, 20.0, 0.6, error="did not converge"),  # no equal-strap point
    ]
    d = dominance(points)["paper"]
    assert d["lower_E_leak_and_E_comf_at_equal_strap"] == ["designed a=0.5"]
    assert d["seals_with_less_strap_and_peak"] == ["designed a=0.1"]


def test_a_named_commit_wins_over_a_copied_checkout_s_git_and_both_are_said(monkeypatch):
    # A checkout copied to another machine may carry a .git older than its files: the commit the
    # run names ($WARPMASK_COMMIT) is recorded, with what that git says beside it.
    from tools import common

    answers = {("rev-parse", "--short", "HEAD"): "abc1234\n", ("status",): " M warpmask/sim/band.py\n"}
    monkeypatch.setattr(common, "_git", lambda *args: answers[args[:3] if args[0] == "rev-parse" else args[:1]])
    monkeypatch.setenv(common.COMMIT_VARIABLE, "def5678")
    assert common.commit() == "def5678"
    assert common.provenance() == (
        "commit def5678 (named by WARPMASK_COMMIT; the copy's own git says commit abc1234 with uncommitted "
        "changes to warpmask/sim/band.py)"
    )
    answers[("status",)] = ""
    monkeypatch.setenv(common.COMMIT_VARIABLE, "abc1234")  # the same commit, clean: the plain form
    assert common.provenance() == "commit abc1234 (library files clean)"
    monkeypatch.delenv(common.COMMIT_VARIABLE)
    assert common.commit() == "abc1234"
