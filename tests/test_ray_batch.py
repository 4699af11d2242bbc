"""Batch design sharded into Ray tasks on a local cluster of CPU workers: the same results as
the single-process batch, and a worker killed mid-batch loses no finished face."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from test_batch import _coarse_tables, _faces, _results

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'warpmask[ray]')")

ARGS = ["--steps", "1", "--format", "none", "--quiet", "--batch-size", "1"]


def _cli(folder, out, tables, *extra):
    return [
        sys.executable,
        "-m",
        "warpmask.cli",
        "batch",
        str(folder),
        "--out",
        str(out),
        "--scene",
        str(tables),
        *ARGS,
        *extra,
    ]


def test_a_ray_batch_gives_the_single_process_results(tmp_path):
    folder, tables = _faces(tmp_path, n_good=2), _coarse_tables(tmp_path)  # one face a worker
    assert subprocess.run(_cli(folder, tmp_path / "single", tables), cwd=tmp_path, capture_output=True).returncode == 0
    run = subprocess.run(
        _cli(folder, tmp_path / "ray", tables, "--ray", "--workers", "2"), cwd=tmp_path, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr[-2000:]
    single, sharded = _results(tmp_path / "single"), _results(tmp_path / "ray")
    assert set(sharded) == set(single) == {"small", "medium"}
    for name, r in sharded.items():
        assert r["status"] == "done" and r["valid"]
        for key in ("initial_E_leak", "optimised_E_leak", "initial_E_comf", "optimised_E_comf"):
            assert r[key] == pytest.approx(single[name][key], rel=1e-9)
    summary = json.loads((tmp_path / "ray" / "summary.json").read_text())
    assert summary["totals"] == {"faces": 2, "done": 2, "failed": 0, "pending": 0}


def _kill_the_shards_after_a_face(root, out, deadline_s=600):
    """Wait for the first finished face under ``out``, then kill every running shard's worker
    (the descendant processes of ``root`` titled ray::_shard); returns the faces finished before.

    Every one, not one: the shard first listed may be the one that just finished its last face,
    and killing it would leave nothing pending."""
    import psutil

    deadline = time.monotonic() + deadline_s
    while not list((out / "faces").glob("*/result.json")) and time.monotonic() < deadline:
        time.sleep(0.2)
    finished = set(_results(out))
    shards = [p for p in psutil.Process(root).children(recursive=True) if "_shard" in " ".join(_cmdline(p))]
    assert shards and finished, "a shard's worker is running and a face has finished"
    for shard in shards:
        shard.kill()
    return finished


def test_a_killed_ray_worker_is_retried_without_redoing_finished_faces(tmp_path):
    """``warpmask batch --ray``: the shards whose workers are killed run again (Ray's retry), skip
    the faces already finished, and the run completes."""
    folder, tables = _faces(tmp_path, n_good=3), _coarse_tables(tmp_path)
    out = tmp_path / "out"
    driver = subprocess.Popen(
        _cli(folder, out, tables, "--ray", "--workers", "2"),
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    finished = _kill_the_shards_after_a_face(driver.pid, out)
    stamps = {name: (out / "faces" / name / "result.json").stat().st_mtime_ns for name in finished}
    _, err = driver.communicate(timeout=600)
    assert driver.returncode == 0, err[-2000:]
    final = _results(out)
    assert set(final) == {"small", "medium", "large"} and all(r["status"] == "done" for r in final.values())
    for name, stamp in stamps.items():
        assert (out / "faces" / name / "result.json").stat().st_mtime_ns == stamp


def test_a_lost_ray_shard_leaves_its_faces_pending_and_the_run_resumes(tmp_path):
    """Without retries the killed shards' unfinished faces stay pending (said on stderr, none
    of the finished ones lost), and running the same command again designs exactly those."""
    folder, tables = _faces(tmp_path, n_good=3), _coarse_tables(tmp_path)
    out = tmp_path / "out"
    argv = _cli(folder, out, tables, "--ray", "--workers", "2", "--ray-retries", "0")
    driver = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    finished = _kill_the_shards_after_a_face(driver.pid, out)
    _, err = driver.communicate(timeout=600)
    assert driver.returncode == 3  # the run did not finish: some faces are pending
    first = _results(out)
    stamps = {name: (out / "faces" / name / "result.json").stat().st_mtime_ns for name in first}
    pending = {r["face"] for r in json.loads((out / "summary.json").read_text())["faces"] if r["status"] == "pending"}
    assert pending and finished <= set(first) and finished.isdisjoint(pending)
    assert "a Ray worker was lost" in err and "run the same command again" in err
    rerun = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    final = _results(out)
    assert set(final) == {"small", "medium", "large"} and all(r["status"] == "done" for r in final.values())
    for name, stamp in stamps.items():
        assert (out / "faces" / name / "result.json").stat().st_mtime_ns == stamp


def _cmdline(process) -> list:
    try:
        return process.cmdline()
    except Exception:  # noqa: BLE001 - a process that is gone has no command line
        return []


def test_a_ray_batch_without_gpus_refuses_a_cuda_device(tmp_path):
    # With no CUDA device visible here the command line refuses the device before Ray starts (the
    # driver's own check, for a cluster without GPUs, is for a driver that has one).
    folder, tables = _faces(tmp_path, n_good=1), _coarse_tables(tmp_path)
    run = subprocess.run(
        _cli(folder, tmp_path / "out", tables, "--ray", "--device", "cuda:0"),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={**os.environ, "CUDA_VISIBLE_DEVICES": ""},
    )
    assert run.returncode == 2 and "--device cuda:0: this machine has no CUDA device" in run.stderr
