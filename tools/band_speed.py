"""The band factor and solve kernels alone: time per batch size and error against LAPACK.

    python tools/bench.py band --device cuda:0 [--batch-sizes 1 16 64 256] [--block-dims 64 128 256]
        [--methods serial cyclic-reduction] [--out FILE.json]

A random symmetric positive definite periodic block band of the default shell's shape (50 slices
of 60 unknowns, ``--slices``/``--unknowns``) for every design of a batch; the factor
(``kernels/band_solve.py``, its diagonal blocks copied in first as ``BandFactor.factor`` does)
and one solve timed by each of ``--methods`` (``warpmask.sim.band.BandMethod``; wall clock,
medians of ``--repeat`` after a warm-up, device synchronised; on a GPU also as replays of a
captured graph, as a fit's Newton loop runs them), and the solve's relative error against
``numpy.linalg.solve`` of the dense matrix for the first design.  ``--block-dims``: the threads
of the thread block that factors or solves one design, each size timed in the same run (the
library's is ``warpmask.sim.band.BLOCK_DIM``; on the CPU one thread runs a block whatever its
size, so only a GPU tells them apart).  Writes ``docs/bench/band_<device>.json`` (``--out``).
"""

from __future__ import annotations

import json

import numpy as np
import warp as wp

from tools.common import BENCH, median_time, run_header, study_parser, write_json
from warpmask.sim.band import (
    BLOCK_DIM,
    BandMethod,
    band_method,
    factor_band,
    factor_blocks,
    random_band,
    solve_factored,
)


def measure(
    device: str, batch_sizes, slices: int, size: int, repeat: int, block_dim: int = BLOCK_DIM, method=BandMethod.AUTO
) -> list[dict]:
    rng = np.random.default_rng(0)
    dense, diagonal, upper, seam = (a[0] for a in random_band(rng, 1, slices, size))
    rhs = rng.normal(size=(slices, size, 1))
    expected = np.linalg.solve(dense, rhs.reshape(-1))
    method = band_method(method, device)
    rows = []
    for d in batch_sizes:

        def array(a, shape=None):
            data = np.broadcast_to(a, (d, *a.shape)) if shape is None else np.zeros(shape)
            return wp.array(np.ascontiguousarray(data), dtype=wp.float64, device=device)

        running = wp.ones(d, dtype=wp.int32, device=device)
        diag, up, sm, b = array(diagonal), array(upper), array(seam), array(rhs)
        lower, blocks = array(None, (d, slices, size, size)), factor_blocks(method, d, slices, size, device)
        x = array(None, (d, slices, size, 1))

        def run_factor():  # as BandFactor.factor: the diagonal blocks copied in, then factored in place
            wp.copy(lower, diag)
            factor_band(method, running, lower, up, sm, blocks, block_dim=block_dim)

        def run_solve():  # as BandFactor.solve: the right-hand side copied in, then solved in place
            wp.copy(x, b)
            solve_factored(method, running, lower, blocks, x, block_dim=block_dim)

        factor_s = median_time(run_factor, repeat)
        solve_s = median_time(run_solve, repeat)
        graphs = {}
        if wp.get_device(device).is_cuda:  # as the fit runs them: inside a captured graph
            for name, fn in (("factor", run_factor), ("solve", run_solve)):
                with wp.ScopedCapture(device=device) as capture:
                    fn()
                graphs[f"{name}_graph_s"] = median_time(lambda g=capture.graph: wp.capture_launch(g), repeat)
        got = x.numpy()[0].reshape(-1)
        rows.append(
            {
                "method": method.value,
                "block_dim": block_dim,
                "designs": d,
                "factor_s": factor_s,
                "solve_s": solve_s,
                "factor_per_design_s": factor_s / d,
                "solve_per_design_s": solve_s / d,
                **graphs,
                "relative_error": float(np.linalg.norm(got - expected) / np.linalg.norm(expected)),
                "designs_agree": bool(np.array_equal(x.numpy()[-1], x.numpy()[0])),
            }
        )
        print(json.dumps(rows[-1]))
    return rows


def main(argv=None, prog=None) -> int:
    parser = study_parser(__doc__, prog)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--slices", type=int, default=50)
    parser.add_argument("--unknowns", type=int, default=60)
    parser.add_argument("--block-dims", type=int, nargs="+", default=[BLOCK_DIM])
    parser.add_argument(
        "--methods",
        nargs="+",
        type=BandMethod,
        default=[BandMethod.AUTO],
        help="serial, cyclic-reduction or auto (the device's), each timed in the same run",
    )
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    header = run_header(args.device, slices=args.slices, unknowns=args.unknowns, block_dim=BLOCK_DIM)
    rows = [
        row
        for method in args.methods
        for block_dim in args.block_dims
        for row in measure(args.device, args.batch_sizes, args.slices, args.unknowns, args.repeat, block_dim, method)
    ]
    out = args.out or BENCH / f"band_{args.device.replace(':', '')}.json"
    write_json(out, {"header": header, "result": rows})
    print(f"wrote {out}")
    return 0
