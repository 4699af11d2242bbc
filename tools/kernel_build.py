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

import json
import tempfile
from pathlib import Path

from tools.common import (
    BENCH,
    assemble_benchmarks,
    load_average,
    public_path,
    result_section_head,
    run_header,
    study_parser,
    write_json,
)
from warpmask.prebuild import build, default_band_unknowns, kernel_modules


def measure(targets, only, unknowns: int) -> list[dict]:
    rows = []
    for entry in kernel_modules(unknowns):
        if only and not any(name in entry.label for name in only):
            continue
        row = {"module": entry.label, "kernels": entry.kernel_count, "with_backward": entry.backward_count}
        for target in targets:
            where = {"device": "cpu"} if target == "cpu" else {"arch": int(target.removeprefix("sm_"))}
            row[f"{target}_s"] = round(build(entry, **where), 2)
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
        rows = data["result"]
        for r in rows:
            cells = " | ".join(f"{r[f'{t}_s']:.1f}" for t in targets)
            lines.append(f"| {r['module']} | {r['kernels']} | {r['with_backward']} | {cells} |")
        totals = " | ".join(f"**{sum(r[f'{t}_s'] for r in rows):.0f}**" for t in targets)
        kernels, backward = sum(r["kernels"] for r in rows), sum(r["with_backward"] for r in rows)
        lines += [f"| all | {kernels} | {backward} | {totals} |", ""]
    (bench / "section_kernel_build.md").write_text("\n".join(lines))
    assemble_benchmarks(bench)


def main(argv=None, prog=None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--targets", nargs="+", default=["cpu", "sm_90"], help="'cpu' and/or GPU architectures sm_NN")
    parser.add_argument("--only", nargs="*", default=None, help="modules whose label contains one of these")
    parser.add_argument("--unknowns", type=int, default=None, help="the band's unknowns a slice (default shell's: 60)")
    parser.add_argument("--out", type=Path, default=BENCH / "kernel_build.json")
    parser.add_argument("--render", action="store_true", help="only write the section from the JSONs")
    args = parser.parse_args(argv)
    if args.render:
        render()
        return 0
    for target in args.targets:
        if target != "cpu" and not target.removeprefix("sm_").isdigit():
            parser.error(f"--targets: {target!r} is neither 'cpu' nor a GPU architecture such as sm_90")
    import warp as wp

    with tempfile.TemporaryDirectory() as cache:
        wp.config.kernel_cache_dir = cache  # the tile kernels' MathDx builds start empty too
        wp.config.quiet = True
        wp.init()
        unknowns = args.unknowns or default_band_unknowns()
        header = run_header("cpu", targets=args.targets, unknowns=unknowns, load_start=load_average())
        rows = measure(args.targets, args.only, unknowns)
    header["load_end"] = load_average()
    write_json(args.out, {"header": header, "result": rows})
    print(f"wrote {public_path(args.out)}")
    return 0
