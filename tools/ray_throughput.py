"""Faces designed per hour through Ray (``warpmask batch --ray``) against the plain batch, on one machine.

    WARPMASK_DATA=/path/to/data python tools/bench.py ray --device cpu --faces 8 --workers 1 2
    WARPMASK_DATA=/path/to/data python tools/bench.py ray --device cuda:0 --faces 64 --workers 1
    python tools/bench.py ray --render           # docs/benchmarks.md from docs/bench/ray_*.json

The same ``--faces`` faces (drawn from the ICT-FaceKit model with ``--seed``) are designed by the
plain batch (one process, ``--batch-size FACES``) and through a local Ray cluster started by the
command with W workers for every W in ``--workers`` (W shards of FACES / W faces, each a Ray task
with one CPU, or one GPU on CUDA).  Each run is a fresh process and folder, after a one-face
warm-up that compiles the kernels into Warp's cache; the time is the command's wall clock (Ray's
start-up included).  Every face's optimised E_leak and E_comf are compared with the plain run's:
the largest relative difference is recorded, so the table shows that Ray changes the speed, not
the results.

Writes ``--out`` (default ``docs/bench/ray_<device>.json``); ``--render`` writes
``docs/bench/section_ray.md`` and assembles ``docs/benchmarks.md``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.batch_throughput import batch_command, face_model
from tools.common import BENCH, REPO_ROOT, assemble_benchmarks, run_header, study_parser, write_json


def _results(out: Path) -> dict:
    """Each face's result.json under a batch folder, by face name."""
    return {p.parent.name: json.loads(p.read_text()) for p in sorted((out / "faces").glob("*/result.json"))}


def _largest_difference(a: dict, b: dict) -> float | None:
    """The largest relative difference of the optimised E_leak and E_comf over the faces both did."""
    diffs = []
    for name, ra in a.items():
        rb = b.get(name)
        if ra["status"] != "done" or not rb or rb["status"] != "done":
            continue
        for key in ("optimised_E_leak", "optimised_E_comf"):
            diffs.append(abs(ra[key] - rb[key]) / max(abs(ra[key]), 1e-300))
    return max(diffs) if diffs else None


def measure(device: str, faces: int, workers: list, steps: int, seed: int, model: Path, on_row=None) -> list:
    """The plain batch and one Ray run per worker count, each timed in a fresh process."""
    work = Path(tempfile.mkdtemp(prefix="ray_throughput_"))

    def run(out: Path, n: int, batch: int, extra: list, run_steps: int = steps) -> float:
        command = batch_command(
            model, seed, faces=n, batch_size=batch, steps=run_steps, out=out, device=device, extra=tuple(extra)
        )
        start = time.perf_counter()
        subprocess.run(
            command, check=False, stdout=subprocess.DEVNULL, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
        )
        return time.perf_counter() - start

    rows = []
    try:
        run(work / "warm_up", 1, 1, [], 1)
        plain = None
        for label, w in [("plain", None)] + [("ray", w) for w in workers]:
            out = work / (label if w is None else f"ray{w}")
            extra = [] if w is None else ["--ray", "--workers", str(w)]
            seconds = run(out, faces, faces if w is None else math.ceil(faces / w), extra)
            results = _results(out)
            done = sum(r["status"] == "done" for r in results.values())
            if w is None:
                plain = results
            rows.append(
                {
                    "run": label,
                    "workers": w,
                    "faces": faces,
                    "done": done,
                    "seconds": seconds,
                    "faces_per_hour": 3600.0 * done / seconds,
                    "largest_difference_to_plain": None if w is None else _largest_difference(plain, results),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
            if on_row:
                on_row(rows)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def render(bench: Path = BENCH) -> None:
    """``docs/bench/section_ray.md`` from every ``docs/bench/ray_*.json``, then docs/benchmarks.md."""
    lines = [
        "## Batch design through Ray (`tools/ray_throughput.py`)",
        "",
        "The same faces designed by the plain batch and through a local Ray cluster with W workers",
        "(`warpmask batch --ray --workers W`, one shard of faces per worker). The time includes Ray's",
        "start-up; the speed-up is against the plain batch of the same run; the last column is the",
        "largest relative difference of a face's optimised E_leak or E_comf from the plain batch's.",
        "Scaling over several GPUs is not measured: no machine with more than one GPU was available.",
        "",
    ]
    for path in sorted(bench.glob("ray_*.json")):
        data = json.loads(path.read_text())
        h = data["header"]
        m = h["machine"]
        lines += [
            f"### {h['device_name']}",
            "",
            f"- `{path.relative_to(REPO_ROOT)}`: `{h['command']}`; {h['date']}; code {h['provenance']}; "
            f"{m['cpu_model']}, {m['usable_cpus']} usable CPUs, Python {m['python']}, Warp {m['warp']}; steps at most "
            f"{h['steps']}",
            "",
            "| run | workers | faces done | wall [s] | faces / hour | speed-up | largest difference |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        base = next(r["seconds"] for r in data["rows"] if r["run"] == "plain")
        for r in data["rows"]:
            diff = r["largest_difference_to_plain"]
            lines.append(
                f"| {r['run']} | {r['workers'] or '-'} | {r['done']} / {r['faces']} | {r['seconds']:.1f} | "
                f"{r['faces_per_hour']:.0f} | "
                f"{base / r['seconds']:.2f} | {'-' if diff is None else f'{diff:.1e}'} |"
            )
        lines.append("")
    (bench / "section_ray.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--faces", type=int, default=8)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--model", default=None, help="face model .npz (default: $WARPMASK_DATA/faces/ict_facekit_face_model.npz)"
    )
    parser.add_argument("--out", default=None)
    parser.add_argument(
        "--render", action="store_true", help="only write docs/benchmarks.md from docs/bench/ray_*.json"
    )
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    model = face_model(args.model)
    header = run_header(args.device, steps=args.steps, faces=args.faces, workers=args.workers, seed=args.seed)
    out = Path(args.out or BENCH / f"ray_{args.device.replace(':', '')}.json")

    def write(rows):  # after every run: a study cut short keeps what it measured
        write_json(out, {"header": header, "rows": rows})

    measure(args.device, args.faces, args.workers, args.steps, args.seed, model, on_row=write)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
