"""Faces designed per hour against the batch size (``warpmask batch``), on one device.

    WARPMASK_DATA=/path/to/data python tools/bench.py batch --device cpu --batch-sizes 1 4
    WARPMASK_DATA=/path/to/data python tools/bench.py batch --device cuda:0 --batch-sizes 1 16 64 256
    python tools/bench.py batch --render               # docs/benchmarks.md from docs/bench/batch_*.json

For every batch size B the command ``warpmask batch --sample B --batch-size B`` runs in a fresh
process and folder: B faces drawn from the ICT-FaceKit model (``--seed``; the first B of one
draw, so the same faces for every B), the default discretisation (2,500 tets), the library's
default design settings (``--steps`` at most, 30 by default) without the per-face size and
placement search (``--no-place``: this measures the batched shape design; the search runs per
face before it, about 20 s a face on a 2-core CPU), no STL meshes.  The time is the
command's wall clock (start-up, set-up of each face, the batched design, writing every result),
after a one-face warm-up run that compiles the kernels into Warp's cache.  Faces per hour = faces
done / time x 3600.  On CUDA the peak of Warp's memory pool (from the faces' ``result.json``) is
recorded too.

Writes ``--out`` (default ``docs/bench/batch_<device>.json``); ``--render`` writes the batch
section of ``docs/benchmarks.md`` (``docs/bench/section_batch.md``) from every
``docs/bench/batch_*.json`` and assembles ``docs/benchmarks.md``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.common import BENCH, REPO_ROOT, assemble_benchmarks, run_header, study_parser, write_json


def measure(
    device: str, batch_sizes: list, steps: int, seed: int, model: Path, on_row=None, keep: Path | None = None
) -> list:
    """Time ``warpmask batch --sample B`` (a fresh process and folder) for every batch size B;
    with ``keep``, each run's summary table (CSV, JSON, markdown) is kept in ``keep/b<B>/``."""
    rows = []
    work = Path(tempfile.mkdtemp(prefix="batch_throughput_"))

    def run(b: int, steps: int, out: Path) -> float:
        command = batch_command(model, seed, faces=b, batch_size=b, steps=steps, out=out, device=device)
        start = time.perf_counter()
        subprocess.run(command, check=False, stdout=subprocess.DEVNULL)
        return time.perf_counter() - start

    try:
        run(1, 1, work / "warm_up")  # compiles the kernels into the cache the timed runs load
        for b in batch_sizes:
            out = work / f"b{b}"
            seconds = run(b, steps, out)
            results = [json.loads(p.read_text()) for p in sorted((out / "faces").glob("*/result.json"))]
            done = [r for r in results if r["status"] == "done"]
            row = {
                "batch_size": b,
                "faces": b,
                "done": len(done),
                "failed": b - len(done),
                "seconds": seconds,
                "faces_per_hour": 3600.0 * len(done) / seconds,
                "seconds_per_face": seconds / max(len(done), 1),
                "setup_seconds_per_face": sum(r["setup_time_s"] for r in done) / max(len(done), 1),
                "batch_wall_s": max((r["batch"]["wall_s"] for r in done), default=None),
                "median_E_leak_change": _median([r["optimised_E_leak"] / r["initial_E_leak"] - 1.0 for r in done]),
                "median_E_comf_change": _median([r["optimised_E_comf"] / r["initial_E_comf"] - 1.0 for r in done]),
                "median_steps": _median([r["steps"] for r in done]),
                "mempool_peak_GiB": max((r["batch"].get("mempool_peak_GiB", 0.0) for r in done), default=None)
                if device.startswith("cuda")
                else None,
                "errors": sorted({r["error"] for r in results if r["status"] == "failed"}),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
            if on_row:
                on_row(rows)
            if keep is not None:
                (keep / f"b{b}").mkdir(parents=True, exist_ok=True)
                for summary in out.glob("summary.*"):
                    shutil.copy2(summary, keep / f"b{b}" / summary.name)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def batch_command(
    model: Path,
    seed: int,
    *,
    faces: int,
    batch_size: int,
    steps: int,
    out: Path,
    device: str,
    extra: tuple = (),
    place: bool = False,
) -> list:
    """``warpmask batch`` on ``faces`` faces drawn from ``model`` (``seed``), no meshes, quiet;
    the per-face size and placement search only with ``place``."""
    command = [
        sys.executable,
        "-m",
        "warpmask.cli",
        "batch",
        "--sample",
        str(faces),
        "--model",
        str(model),
        "--seed",
        str(seed),
    ]
    return command + [
        "--batch-size",
        str(batch_size),
        "--steps",
        str(steps),
        "--out",
        str(out),
        "--format",
        "none",
        "--place" if place else "--no-place",
        "--quiet",
        "--device",
        device,
        *extra,
    ]


def face_model(path: str | None) -> Path:
    """``path``, or the ICT-FaceKit model under $WARPMASK_DATA."""
    return Path(
        path
        or Path(os.environ.get("WARPMASK_DATA", REPO_ROOT.parent / "shared")) / "faces" / "ict_facekit_face_model.npz"
    )


def _median(values: list):
    values = sorted(v for v in values if v is not None)
    return values[len(values) // 2] if values else None


def render(bench: Path = BENCH) -> None:
    """The batch-throughput section of docs/benchmarks.md (``docs/bench/section_batch.md``),
    from the JSON of every device, and docs/benchmarks.md from every section."""
    lines = [
        "## Batch design throughput (`tools/batch_throughput.py`)",
        "",
        "Faces drawn from the ICT-FaceKit model, the default discretisation (2,500 tets per face), the",
        "library's default design settings; the time covers set-up, the batched design and writing every",
        "result (STL meshes off). Faces per hour = faces done / wall time.",
        "",
    ]
    runs = {}
    # batch_<device>.json and batch_<device>_steps<N>.json (a run with --steps N): this study's files (the
    # other batch_*_<device>.json are other studies').
    for path in sorted(
        p for p in bench.glob("batch_*.json") if re.fullmatch(r"batch_[a-z0-9]+(_steps\d+)?\.json", p.name)
    ):
        data = json.loads(path.read_text())
        runs.setdefault(data["header"]["device_name"], []).append((path, data))
    for device_name, group in runs.items():
        lines += [f"### {device_name}", ""]
        for path, data in group:  # a table a file: its runs share a commit and a step limit
            h = data["header"]
            m = h["machine"]
            machine = f"{m['cpu_model']}, {m['usable_cpus']} usable CPUs, Python {m['python']}, Warp {m['warp']}"
            lines += [
                f"- `{path.relative_to(REPO_ROOT)}`: `{h['command']}`; {h['date']}; code {h['provenance']}; {machine}; "
                f"steps at most {h['steps']}",
                "",
                "| batch size | faces done | wall [s] | faces / hour | s / face | set-up s / face | median ΔE_leak | "
                "median ΔE_comf | GPU pool peak [GiB] |",
                "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
            ]
            for r in sorted(data["rows"], key=lambda r: r["batch_size"]):
                pool = r.get("mempool_peak_GiB")
                lines.append(
                    f"| {r['batch_size']} | {r['done']} / {r['faces']} | {r['seconds']:.1f} | "
                    f"{r['faces_per_hour']:.0f} | "
                    f"{r['seconds_per_face']:.2f} | {r['setup_seconds_per_face']:.2f} "
                    f"| {_pct(r['median_E_leak_change'])} | {_pct(r['median_E_comf_change'])} | "
                    f"{'-' if pool is None else f'{pool:.2f}'} |"
                )
            lines.append("")
    lines += _paired_runs(bench)
    (bench / "section_batch.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def _paired_runs(bench: Path) -> list:
    """The table of ``tools/batch_slots.py``'s paired runs (whole batches against slots, set-up in
    turn against ahead): each pair from one invocation, its ratio and the largest difference of
    the designs."""
    lines = [
        "### Slots and set-up ahead (`tools/batch_slots.py`)",
        "",
        "Each pair ran in one invocation, on the same faces; ratio = the first run's wall time / the second's.",
        "",
        "| file | device | B / faces | first run | s | second run | s | ratio | designs: largest rel. difference |",
        "| --- | --- | ---: | --- | ---: | --- | ---: | ---: | ---: |",
    ]
    for path in sorted([*bench.glob("batch_slots_*.json"), *bench.glob("batch_setup_ahead_*.json")]):
        data = json.loads(path.read_text())
        h, (a, b), agree = data["header"], data["rows"], data["agreement"]
        ratio = data.get("ratio_first_over_second", data.get("ratio_whole_over_slots"))
        worst = max(v for k, v in agree.items() if k.startswith("max_rel_diff") and v is not None)
        lines.append(
            f"| `{path.name}` | {h['device_name']} | {h['batch_size']} / {h['faces']} | {a['run']} | "
            f"{a['seconds']:.0f} | {b['run']} | {b['seconds']:.0f} | {ratio:.2f} | {worst:.1e} |"
        )
    return lines + [""]


def _pct(x) -> str:
    return "-" if x is None else f"{100.0 * x:+.0f} %"


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--model", default=None, help="face model .npz (default: $WARPMASK_DATA/faces/ict_facekit_face_model.npz)"
    )
    parser.add_argument("--out", default=None)
    parser.add_argument("--keep", default=None, help="keep each batch size's summary table in KEEP/b<B>/")
    parser.add_argument(
        "--render", action="store_true", help="only write docs/benchmarks.md from docs/bench/batch_*.json"
    )
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    model = face_model(args.model)
    header = run_header(args.device, steps=args.steps, batch_sizes=args.batch_sizes, seed=args.seed)
    out = Path(args.out or BENCH / f"batch_{args.device.replace(':', '')}.json")

    def write(rows):  # after every batch size: a run cut short keeps what it measured
        write_json(out, {"header": header, "rows": rows})

    measure(
        args.device,
        args.batch_sizes,
        args.steps,
        args.seed,
        model,
        on_row=write,
        keep=Path(args.keep) if args.keep else None,
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
