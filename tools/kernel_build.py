"""What building the kernels costs: seconds per Warp module, on the CPU (LLVM) and for a GPU
architecture (NVRTC), from an empty kernel cache.

    python tools/bench.py build [--targets cpu sm_90] [--only MODULE ...] [--out FILE.json]
    python tools/bench.py build --render     # docs/bench/section_kernel_build.md from the JSON

A new install pays this once per device before its first fit (``warpmask fit`` says so); a GPU
machine that starts bare pays it on every start, unless ``warpmask kernels`` built them ahead.
Each module of ``warpmask.kernels`` is built ahead of time as that command does
(:mod:`warpmask.prebuild`), into this run's own empty cache, one after another, with the band factor's and
solve's tile kernels at the default shell's slice size (60 unknowns, ``--unknowns``) and block
size.  An ``sm_NN`` target needs no GPU: Warp's NVRTC builds for it here as it would on the GPU
(the tile kernels' MathDx routines on the way, once a run).  Each row says how many kernels the
module holds and how many of them also build a backward (adjoint) kernel, which only the kernels
a ``wp.Tape`` records need.  Writes ``docs/bench/kernel_build.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.common import (
    BENCH,
    assemble_benchmarks,
    load_average,
    public_path,
    result_section_head,
    run_header,
    study_env,
    study_parser,
    write_json,
)
from warpmask.commands.checks import gpu_arch_value
from warpmask.prebuild import build, default_band_unknowns, kernel_modules


def first_fit(entries) -> dict:
    """A first fit of the default scene on the CPU from an empty kernel cache, in a process of its
    own: its wall time [s] and the labels of the modules it built (what a fit needs)."""
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        command = [sys.executable, "-m", "warpmask.cli", "fit", "default", "--device", "cpu", "--quiet", "--out", out]
        start = time.perf_counter()
        subprocess.run(command, check=True, env={**study_env(), "WARP_CACHE_PATH": cache}, stdout=subprocess.DEVNULL)
        seconds = time.perf_counter() - start
        built = {path.name for path in Path(cache).glob("*/wp_*")}
    names = {e.label: e.module.name for e in entries}
    return {
        "seconds": round(seconds, 2),
        "modules": [label for label, name in names.items() if any(b.startswith(f"wp_{name}_") for b in built)],
    }


def measure(targets: dict, entries) -> list[dict]:
    """Each module of ``entries`` built for every target of ``targets`` (label: ``build``'s keywords)."""
    rows = []
    for entry in entries:
        row = {"module": entry.label, "kernels": entry.kernel_count, "with_backward": entry.backward_count}
        for label, where in targets.items():
            row[f"{label}_s"] = round(build(entry, **where), 2)
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def render(bench: Path = BENCH) -> None:
    lines = [
        "## Building the kernels: a first run's wait (`tools/kernel_build.py`)",
        "",
        "Seconds to build each Warp module from an empty kernel cache, as a new install or a bare GPU machine",
        "does before its first fit; an `sm_NN` column is NVRTC's build for that GPU, measured on a machine",
        "without one. Only kernels that a `wp.Tape` records build a backward kernel.",
        "",
    ]
    for path in sorted(bench.glob("kernel_build*.json")):
        data = json.loads(path.read_text())
        targets = data["header"]["targets"]
        lines += [
            *result_section_head(path, data["header"]),
            "| module | kernels | with backward | " + " | ".join(f"{t} [s]" for t in targets) + " |",
            "| :--- | ---: | ---: |" + " ---: |" * len(targets),
        ]
        rows, fit = data["result"], data.get("first_fit_cpu")
        for r in rows:
            cells = " | ".join(f"{r[f'{t}_s']:.1f}" for t in targets)
            mark = " (a fit)" if fit and r["module"] in fit["modules"] else ""
            lines.append(f"| {r['module']}{mark} | {r['kernels']} | {r['with_backward']} | {cells} |")

        def total(label, chosen):
            sums = " | ".join(f"**{sum(r[f'{t}_s'] for r in chosen):.0f}**" for t in targets)
            kernels, backward = sum(r["kernels"] for r in chosen), sum(r["with_backward"] for r in chosen)
            return f"| {label} | {kernels} | {backward} | {sums} |"

        lines.append(total("all", rows))
        if fit:
            lines.append(total("what a fit builds (marked)", [r for r in rows if r["module"] in fit["modules"]]))
            lines += [
                "",
                f"A first `warpmask fit default` on the CPU from an empty cache, in the same run: "
                f"{fit['seconds']:.0f} s (the build of the marked modules, the set-up and the solve).",
            ]
        lines.append("")
    (bench / "section_kernel_build.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv=None, prog=None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--targets", nargs="+", default=["cpu", "sm_90"], help="'cpu' and/or GPU architectures sm_NN")
    parser.add_argument("--only", nargs="*", default=None, help="modules whose label contains one of these")
    parser.add_argument("--unknowns", type=int, default=None, help="the band's unknowns a slice (default shell's: 60)")
    parser.add_argument("--out", type=Path, default=BENCH / "kernel_build.json")
    parser.add_argument(
        "--fit", action=argparse.BooleanOptionalAction, default=True, help="also time a first fit (what it builds)"
    )
    parser.add_argument("--render", action="store_true", help="only write the section from the JSONs")
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    targets = {}
    for target in args.targets:
        try:
            targets[target] = {"device": "cpu"} if target == "cpu" else {"arch": gpu_arch_value(target)}
        except argparse.ArgumentTypeError as exc:
            parser.error(f"--targets: {exc}")
    import warp as wp

    with tempfile.TemporaryDirectory() as cache:
        wp.config.kernel_cache_dir = cache  # the tile kernels' MathDx builds start empty too
        wp.config.quiet = True
        wp.init()
        unknowns = args.unknowns or default_band_unknowns()
        header = run_header("cpu", targets=args.targets, unknowns=unknowns, load_start=load_average())
        entries = kernel_modules(unknowns)
        chosen = [e for e in entries if not args.only or any(name in e.label for name in args.only)]
        rows = measure(targets, chosen)
        fit = first_fit(entries) if args.fit else None
    header["load_end"] = load_average()
    write_json(args.out, {"header": header, "result": rows, "first_fit_cpu": fit})
    print(f"wrote {public_path(args.out)}")
    return 0
