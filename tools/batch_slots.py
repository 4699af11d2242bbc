"""A design batch whose faces leave their slots as they stop, against one whose faces wait for the whole batch;
and faces set up ahead in a process of their own, against faces set up in turn.

    WARPMASK_DATA=/path/to/data python tools/bench.py slots --device cpu --batch-size 4 --faces 8
    WARPMASK_DATA=/path/to/data python tools/bench.py slots --device cuda:0 --batch-size 64 --faces 256
    WARPMASK_DATA=/path/to/data python tools/bench.py slots --compare setup --device cpu --batch-size 1 --faces 4

The same ``--faces`` faces (drawn from the ICT-FaceKit model, ``--seed``) are designed twice by
``warpmask batch --batch-size B`` in fresh processes, as ``tools/batch_throughput.py`` runs it
(default discretisation and design settings, ``--steps`` at most, no size and placement search,
no meshes), after a one-face warm-up that compiles the kernels:

- **whole batch** (``--refill B``): the next faces join only when all B slots are free, so every
  face of a batch waits for its slowest (the batch as it ran before slots);
- **slots** (the default ``--refill``, a quarter of B): once that many designs have stopped, the
  next faces join the designs still going.

With ``--compare setup`` the two runs are instead ``--setup-workers 0`` (each face set up in
turn) and the default 1 (the next faces set up in a process of their own while the slots
design), both with the per-face size and placement search on (the set-up that costs most: about
20 s a face on a 2-core CPU) and the default refill.

Each run is timed by its wall clock; the ratio is the first run's time over the second's, from
the same invocation.  Each face's designs from the two runs are compared (optimised E_leak and
E_comf, steps): neither change computes anything else, so they agree to the solve's tolerance.
Writes ``--out`` (default ``docs/bench/batch_slots_<device>.json``, with ``--compare setup``
``docs/bench/batch_setup_ahead_<device>.json``).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from tools.batch_throughput import batch_command, face_model
from tools.common import BENCH, run_header, study_parser, write_json


def _run(model: Path, seed: int, faces: int, batch: int, steps: int, extra: tuple, out: Path, device: str, place: bool):
    command = batch_command(
        model, seed, faces=faces, batch_size=batch, steps=steps, out=out, device=device, extra=extra, place=place
    )
    start = time.perf_counter()
    done = subprocess.run(command, check=False, stdout=subprocess.DEVNULL)
    seconds = time.perf_counter() - start
    if done.returncode not in (0, 3):  # 3: some faces failed, each recorded
        raise SystemExit(f"slots: {' '.join(map(str, command))} exited with {done.returncode}")
    results = {p.parent.name: json.loads(p.read_text()) for p in sorted((out / "faces").glob("*/result.json"))}
    return seconds, results


def _row(label: str, extra: tuple, seconds: float, results: dict) -> dict:
    done = [r for r in results.values() if r["status"] == "done"]
    steps = sorted(r["steps"] for r in done)
    return {
        "run": label,
        "flags": " ".join(extra),
        "setup_seconds_per_face": sum(r["setup_time_s"] for r in done) / max(len(done), 1),
        "seconds": seconds,
        "done": len(done),
        "failed": len(results) - len(done),
        "faces_per_hour": 3600.0 * len(done) / seconds,
        "maps": max((r["batch"].get("maps", 1) for r in done), default=None),
        "carried": max((r["batch"].get("carried", 0) for r in done), default=None),
        "steps_min_median_max": [steps[0], steps[len(steps) // 2], steps[-1]] if steps else None,
    }


def _agreement(a: dict, b: dict) -> dict:
    """The largest relative difference of each face's optimised measures between two runs."""
    both = [k for k in a if a[k]["status"] == b.get(k, {}).get("status") == "done"]
    worst = {"faces_compared": len(both), "same_steps": all(a[k]["steps"] == b[k]["steps"] for k in both)}
    for key in ("optimised_E_leak", "optimised_E_comf"):
        worst[f"max_rel_diff_{key}"] = max(
            (abs(a[k][key] - b[k][key]) / max(abs(a[k][key]), 1e-300) for k in both), default=None
        )
    return worst


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--compare", choices=("refill", "setup"), default="refill")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--faces", type=int, default=8)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", default=None, help="face model .npz (default: $WARPMASK_DATA/faces/...)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    model = face_model(args.model)
    if not model.exists():
        print(f"slots: no face model at {model} (set WARPMASK_DATA)", flush=True)
        return 2
    stem = "batch_slots" if args.compare == "refill" else "batch_setup_ahead"
    out = Path(args.out or BENCH / f"{stem}_{args.device.replace(':', '')}.json")
    b = args.batch_size
    runs = {
        "refill": [("whole batch", ("--refill", str(b))), ("slots", ())],
        "setup": [("set up in turn", ("--setup-workers", "0")), ("set up ahead", ())],
    }[args.compare]
    place = args.compare == "setup"
    work = Path(tempfile.mkdtemp(prefix="batch_slots_"))
    try:
        _run(model, args.seed, 1, 1, 1, (), work / "warm_up", args.device, False)
        timed = [
            _run(model, args.seed, args.faces, b, args.steps, extra, work / f"run{k}", args.device, place)
            for k, (_, extra) in enumerate(runs)
        ]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    (first_s, first), (second_s, second) = timed
    data = {
        "header": run_header(
            args.device,
            compare=args.compare,
            place=place,
            batch_size=b,
            faces=args.faces,
            steps=args.steps,
            seed=args.seed,
            units={"time": "s"},
        ),
        "rows": [_row(label, extra, s, r) for (label, extra), (s, r) in zip(runs, timed)],
        "ratio_first_over_second": first_s / second_s,
        "agreement": _agreement(first, second),
    }
    write_json(out, data)
    print(json.dumps({k: v for k, v in data.items() if k != "header"}, indent=1), flush=True)
    return 0
