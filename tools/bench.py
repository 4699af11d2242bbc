"""One command per benchmark study; each writes JSON under docs/bench and its section of
docs/benchmarks.md.

    python tools/bench.py STUDY [ARGS...]     # ARGS go to the study's script (see its --help)
    python tools/bench.py render              # docs/benchmarks.md from every stored result

Studies:
  fit        speed against error of the fit, fixed iterations and graphs (tools/bench_fit.py);
             its tables and the Pareto plot: tools/fit_speed_error.py
  baseline   SciPy L-BFGS on the same energy, the ratio at equal error (tools/fit_baseline.py)
  gradients  tape and adjoint gradients against central differences (tools/gradient_study.py)
  scaling    fit and design time against the tet count (tools/scaling.py)
  parts      what each optional part costs (tools/part_costs.py)
  batch      faces per hour against the batch size (tools/batch_throughput.py)
  ray        the batch through Ray against the plain batch, per worker count (tools/ray_throughput.py)
  mould      the casting mould of designed cushions: pieces, checks, time (tools/mould_study.py)
"""

from __future__ import annotations

import runpy
import subprocess
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
STUDIES = {
    "fit": "bench_fit.py",
    "speed-error": "fit_speed_error.py",
    "baseline": "fit_baseline.py",
    "gradients": "gradient_study.py",
    "scaling": "scaling.py",
    "parts": "part_costs.py",
    "batch": "batch_throughput.py",
    "ray": "ray_throughput.py",
    "mould": "mould_study.py",
}
RENDERS = [["fit_speed_error.py"], ["gradient_study.py", "--render"], ["scaling.py", "--render"], ["part_costs.py", "--render"], ["batch_throughput.py", "--render"], ["ray_throughput.py", "--render"], ["mould_study.py", "--render"]]


def main() -> int:
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__)
        return 0 if len(sys.argv) >= 2 else 2
    study, args = sys.argv[1], sys.argv[2:]
    if study == "render":
        for command in RENDERS:
            subprocess.run([sys.executable, f"tools/{command[0]}", *command[1:]], check=True, cwd=TOOLS.parent)
        return 0
    if study not in STUDIES:
        print(f"bench.py: unknown study {study!r}; one of {', '.join(STUDIES)} or render", file=sys.stderr)
        return 2
    script = TOOLS / STUDIES[study]
    sys.argv = [str(script), *args]
    runpy.run_path(str(script), run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main())
