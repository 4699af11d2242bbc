"""Batch design on a Ray cluster (``warpmask batch --ray [ADDRESS]``).

The faces still to do are dealt round-robin into one shard per worker, and each shard runs as
one Ray task: :func:`warpmask.commands.batch.run_batch` on that worker, with one GPU (``num_gpus=1``;
Ray sets the task's ``CUDA_VISIBLE_DEVICES``, so it designs on ``cuda:0``) where the cluster has
GPUs and the batch asks for a CUDA device, or one CPU. The output layout, the atomic per-face
``result.json``, failure isolation and resume are the single-machine batch's: a task writes
each face's folder under ``OUT`` as it finishes it, so ``OUT`` must be a folder every node sees
at the same path (one machine, or a shared filesystem). A worker that dies loses only the face
it was designing: Ray runs its shard again (which skips the faces already finished), and once
the retries are spent its unfinished faces stay pending, the driver says so, and running the
same command again designs exactly those. The driver draws the progress of the whole
cluster from the ``result.json`` files and writes ``OUT/summary.*`` at the end.

``ray`` is an optional extra (``pip install "warpmask[ray]"``), imported only here.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import warp as wp

from warpmask.commands.batch import (
    BatchError,
    BatchSettings,
    _finished,
    result_status,
    run_batch,
    write_summary,
)

POLL_S = 1.0  # how often the driver counts finished faces for the progress bar


def run_batch_ray(
    jobs: list,
    out: Path,
    settings: BatchSettings,
    *,
    address: str | None = None,
    device: str = "cpu",
    workers: int | None = None,
    retries: int = 2,
    progress=None,
) -> list:
    """Design (or evaluate) every face of ``jobs`` on a Ray cluster (``address``: a running
    cluster's, or None for a local one started here); returns the summary rows (one per job).

    ``workers``: the number of shards (default: the cluster's GPUs for a CUDA ``device``, else
    its CPUs). A shard whose worker dies is run again up to ``retries`` times (Ray's task retry;
    the retry skips the faces already finished), after that its unfinished faces stay pending."""
    try:
        import ray
    except ImportError:
        raise BatchError('--ray needs the ray package; install it with `pip install "warpmask[ray]"`') from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    resources = ray.cluster_resources()
    gpus = int(resources.get("GPU", 0)) if str(device).startswith("cuda") else 0
    if str(device).startswith("cuda") and not gpus:
        raise BatchError(f"--device {device} with --ray: the cluster has no GPU; give --device cpu")
    count = workers or (gpus if gpus else max(int(resources.get("CPU", 1)), 1))
    todo = [j for j in jobs if not _finished(out, j, settings.retry_failed)]
    if progress:
        progress.start(len(jobs), len(jobs) - len(todo))
    shards = [todo[k::count] for k in range(count) if todo[k::count]]
    task = ray.remote(_shard).options(
        max_retries=retries, **({"num_gpus": 1, "num_cpus": 0} if gpus else {"num_cpus": 1})
    )
    pending = {task.remote(shard, str(out), settings, "cuda:0" if gpus else "cpu"): shard for shard in shards}
    lost = []
    seen = {j.name for j in jobs} - {j.name for j in todo}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
        for ref in ready:
            shard = pending.pop(ref)
            try:
                ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - a lost worker loses its shard's unfinished faces only
                unfinished = [j.name for j in shard if result_status(out, j) is None]
                lost += unfinished
                print(
                    f"warpmask: a Ray worker was lost ({type(exc).__name__}); {len(unfinished)} of its faces stay "
                    "pending",
                    file=sys.stderr,
                )
        if progress:
            for j in jobs:
                status = None if j.name in seen else result_status(out, j)
                if status is not None:
                    seen.add(j.name)
                    progress.face(status == "done")
    rows = write_summary(out, jobs)
    if progress:
        progress.close()
    if lost:
        print(
            f"warpmask: {len(lost)} faces were not designed "
            f"({', '.join(lost[:5])}{', ...' if len(lost) > 5 else ''}); run the same command again to resume",
            file=sys.stderr,
        )
    return rows


def _shard(jobs: list, out: str, settings: BatchSettings, device: str) -> int:
    """One worker's faces, as the single-machine batch designs them (no summary: the driver
    writes it for the whole run)."""
    wp.config.log_level = wp.LOG_WARNING
    start = time.perf_counter()
    run_batch(jobs, Path(out), settings, device=device, summary=False)
    return int(time.perf_counter() - start)
