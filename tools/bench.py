"""One command for every study of the ``tools`` package; each writes JSON results with a run header
(command, date, commit, device, Warp version) and, for the benchmarks, its section of docs/benchmarks.md.

    python tools/bench.py STUDY [ARGS...]          # or: python -m tools.bench STUDY [ARGS...]
    python tools/bench.py STUDY --help             # the study's own options (ARGS)
    python tools/bench.py render                   # docs/benchmarks.md from every stored result
    python tools/bench.py all [--quick] [--out DIR]

``all`` runs every CPU study in turn, each in a process of its own (one that fails is reported and
the rest still run): at the studies' own settings, into docs/ or ``--out DIR``; with ``--quick`` at
tiny settings into ``--out DIR``, to check that every study runs and records its run, not to measure:
a 400-tet cushion (5 x 20 x 2) on a 2 mm contact grid, one repeat, one design step, two weights (one
for ``strap-design``), one kernel module built for the CPU alone (``build``), and for ``faces`` the
default scene alone (tests/test_tools.py; 90-110 s on 2 busy CPU cores).

Left out of ``all``: ``device-agreement`` (needs a GPU), ``ray`` (needs the Ray extra and starts a
cluster), ``mould`` (needs the manifold3d extra and cushions designed beforehand) and ``refined``
(needs the designs of a ``design-results`` run: ``--runs``); ``batch``, ``slots`` and ``robustness``
where the ICT-FaceKit model is not found under WARPMASK_DATA. Left out of ``all --quick``, each too
slow even at its smallest (2-core CPU): ``parts`` (its rest-stiffness Neo-Hookean variant runs to
the Newton cap: about 45 s), ``batch`` (two ``warpmask batch`` processes at the default 2,500 tets:
about 35 s), ``slots`` (two batches of 8 faces, 30 steps each: minutes), ``design-results`` (one
design and ``warpmask compare``'s seal searches on four cushions: about 2 minutes), ``hertz`` (ten
blocks of up to 117,000 tets: about 70 s; tests/test_hertz.py checks five of the same cases),
``pareto`` (a design per weight and the seal searches of every cushion: minutes), ``clinical`` (a
design and the seal searches of three cushions: about 8 minutes a face) and ``robustness`` (a design
per perturbed face: about 15 s each)."""

from __future__ import annotations

import sys
from pathlib import Path

if not __package__:
    # Run as a file (python tools/bench.py), Python puts tools/ on sys.path but not the checkout, which the
    # studies need (they import tools.common): this is the one place that adds it.
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import importlib  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

from tools.common import REPO_ROOT  # noqa: E402

STUDIES = {  # command name: (module of tools, what it measures)
    "fit": ("bench_fit", "speed against error of the fit: tolerance and fixed-iteration solves, CUDA graphs"),
    "band": ("band_speed", "the band factor and solve kernels alone: time per batch size, error against LAPACK"),
    "speed-error": ("fit_speed_error", "the fit's tables and Pareto plot from the fit JSONs (docs/fit_speed_error.md)"),
    "baseline": ("fit_baseline", "SciPy L-BFGS on the same energy: the time ratio at equal error"),
    "gradients": ("gradient_study", "tape and adjoint gradients against central differences; time, memory"),
    "scaling": ("scaling", "fit and design time against the tet count"),
    "parts": ("part_costs", "what each optional part of a fit and a design costs"),
    "tissue": ("tissue_study", "what a soft-tissue layer changes in the fit and costs"),
    "contact-weight": ("contact_weight_study", "the penalty weight: penetration against cost, and the measures"),
    "faces": ("fit_faces", "the fit on the shipped scenes and every shared face (docs/fit_results.md)"),
    "batch": ("batch_throughput", "faces designed per hour against the batch size"),
    "slots": ("batch_slots", "a design batch whose faces leave their slots as they stop, against whole batches"),
    "design-results": ("design_results", "Table-1-style designs beside the baselines (docs/results.md)"),
    "hertz": ("hertz_study", "Hertz contact: refinement, block size, Poisson's ratio (docs/hertz.md)"),
    "convergence": ("convergence_study", "the fit's measures under refinement of the contact grid and the shell"),
    "material": ("material_model_study", "model error: the linear material against Neo-Hookean, every shipped scene"),
    "refined": ("refined_designs", "each design's start and result re-fitted from rest on a refined shell"),
    "robustness": ("robustness_study", "scans as they come: perturbed shared faces and sampled faces with expressions"),
    "pareto": ("pareto_front", "E_leak against E_comf over the objective's weights, equal strap (docs/pareto.md)"),
    "clinical": ("clinical_study", "the clinical scene: the seal and comfort at a 20 N strap (docs/clinical.md)"),
    "strap-design": ("strap_design", "designs made at the strap force, against the baselines at that force"),
    "ray": ("ray_throughput", "the batch through Ray against the plain batch, per worker count"),
    "mould": ("mould_study", "the casting mould of designed cushions: pieces, checks, time"),
    "ladder": ("ladder_study", "a solve from rest with the contact-weight ladder against the direct solve"),
    "skin-grid": ("skin_grid_speed", "the contact grid's samples: exact near the skin only against everywhere"),
    "build": ("kernel_build", "what building the kernels costs on the CPU and for a GPU, from an empty cache"),
    "device-agreement": ("device_agreement", "the fit and a design on the CPU and a GPU: their differences"),
}
CPU_STUDIES = tuple(name for name in STUDIES if name not in ("ray", "mould", "device-agreement", "refined"))
RENDERS = [
    ["speed-error"],
    ["gradients", "--render"],
    ["scaling", "--render"],
    ["parts", "--render"],
    ["tissue", "--render"],
    ["batch", "--render"],
    ["ray", "--render"],
    ["mould", "--render"],
    ["device-agreement", "--render"],
    ["skin-grid", "--render"],
    ["ladder", "--render"],
    ["build", "--render"],
]
# The tiny scene of --quick: the default scene's cushion at 5 x 20 x 2 samples (400 tets), its contact
# distance grid at 2 mm (the default 1 mm grid takes about 1.5 s to sample on a new face).
QUICK_SCENE = """\
[scene]
name = "quick"

[face]
headform = "medium"

[cushion]
template = "full-face"
thickness = 3.0

[alignment]
compression = 2.0

[material]
young = 1.11
poisson = 0.49

[discretisation]
n_u = 5
n_t = 20
n_h = 2

[solver]
grid_spacing = 2.0
"""


def help_text() -> str:
    width = max(map(len, STUDIES))
    table = "\n".join(f"  {name:<{width}}  {what} (tools/{module}.py)" for name, (module, what) in STUDIES.items())
    return f"{__doc__}\nStudies:\n{table}\n"


def run_study(study: str, args: list[str]) -> int:
    """A study in this process, its usage lines naming ``bench.py STUDY``."""
    module = importlib.import_module(f"tools.{STUDIES[study][0]}")
    return module.main(args, prog=f"bench.py {study}")


def child(command: list[str]) -> int:
    """``python -m tools.bench COMMAND`` in a process of its own, in the checkout (the studies' default
    outputs are relative to it; -m finds the package there); its exit code."""
    return subprocess.run([sys.executable, "-m", "tools.bench", *command], cwd=REPO_ROOT).returncode


def outputs(docs: Path) -> dict[str, list[str]]:
    """Each CPU study's output options, its files laid out under ``docs`` as they are under docs/."""
    bench = docs / "bench"
    return {
        "fit": ["--out", str(bench / "fit_cpu.json")],
        "band": ["--out", str(bench / "band_cpu.json")],
        "speed-error": [str(bench / "fit_cpu.json"), "--out", str(docs / "fit_speed_error.md")],
        "baseline": ["--out", str(bench / "fit_baseline_cpu.json")],
        "gradients": ["--out", str(docs / "gradients.md")],
        "scaling": ["--out", str(bench / "scaling_cpu.json")],
        "parts": ["--out", str(bench / "parts_cpu.json")],
        "tissue": ["--out", str(bench / "tissue_cpu.json")],
        "contact-weight": ["--out", str(docs / "contact_weight.md")],
        "faces": ["--out", str(docs / "fit_results.md")],
        "batch": ["--out", str(bench / "batch_cpu.json")],
        "slots": ["--out", str(bench / "batch_slots_cpu.json")],
        "skin-grid": ["--out", str(bench / "skin_grid_cpu.json")],
        "ladder": ["--out", str(bench / "ladder_cpu.json")],
        "build": ["--out", str(bench / "kernel_build.json")],
        "design-results": ["--out", str(docs / "results.md"), "--runs", str(docs / "design_results")],
        "hertz": ["--out", str(docs / "hertz.md")],
        "pareto": ["--out", str(docs / "pareto.md")],
        "clinical": ["--out", str(docs / "clinical.md")],
        "strap-design": ["--out", str(docs / "strap_design_face1.md")],
        "convergence": ["--out", str(docs / "convergence.md")],
        "robustness": ["--out", str(docs / "robustness.md")],
        "material": ["--out", str(docs / "material_model.md")],
    }


def quick_settings(scene: str) -> dict[str, list[str]]:
    """The tiny settings of each study of ``all --quick`` on the scene file ``scene`` (the CPU studies
    not named here are left out: the module docstring says why)."""
    return {
        "fit": ["--scene", scene, "--repeat", "1", "--newton", "2", "4", "--cg", "10"],
        "band": ["--batch-sizes", "1", "--slices", "4", "--unknowns", "6", "--repeat", "1"],
        "speed-error": [],
        "baseline": ["--scene", scene, "--repeat", "1", "--time-limit", "1"],
        "gradients": ["--scene", scene, "--directions", "1", "--tape-iterations", "1x10", "2x20"],
        "scaling": ["--scene", scene, "--sizes", "1000", "--repeat", "1", "--steps", "1"],
        "tissue": ["--scene", scene, "--repeat", "1"],
        "contact-weight": ["--scenes", scene, "--weights", "100", "1000", "--repeat", "1", "--newton-cap", "0"],
        "faces": ["--only", "default"],
        "skin-grid": ["--scenes", scene, "--faces", "--fine-spacings", "--repeat", "1", "--design-steps", "1"]
        + ["--design-repeat", "1"],
        "ladder": ["--scenes", scene, "--faces", "--repeat", "1", "--design-steps", "1", "--design-repeat", "1"],
        "build": ["--targets", "cpu", "--only", "pressure", "--no-fit"],
        "strap-design": ["--scene", scene, "--keys", "15", "--weights", "0.5", "--steps", "1", "--max-offset", "6"],
        "material": ["--scenes", scene],
        "convergence": ["--scene", scene, "--base", "5", "20", "2", "--base-spacing", "2", "--spacings", "4", "2", "1"],
    }


def cpu_runs(out: Path | None, quick: bool) -> list[tuple[str, list[str]]]:
    """The (study, arguments) of ``all``: outputs under ``out`` laid out as docs/, or each study's
    default outputs in docs/ (``out`` None; the two studies without one are given theirs)."""
    if quick:
        out.mkdir(parents=True, exist_ok=True)
        scene = out / "quick_scene.toml"
        scene.write_text(QUICK_SCENE)
        where = outputs(out)
        return [(study, where[study] + settings) for study, settings in quick_settings(str(scene)).items()]
    from tools.batch_throughput import face_model

    where = outputs(out) if out else {"fit": ["--out", "docs/bench/fit_cpu.json"], "hertz": ["--out", "docs/hertz.md"]}
    runs = [(study, where.get(study, [])) for study in CPU_STUDIES]
    if not face_model(None).is_file():
        print(
            f"all: batch, slots and robustness skipped: no face model at {face_model(None)} (set WARPMASK_DATA)",
            flush=True,
        )
        runs = [run for run in runs if run[0] not in ("batch", "slots", "robustness")]
    return runs


def run_all(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="bench.py all", description="Every CPU study in turn (see bench.py --help).")
    parser.add_argument("--quick", action="store_true", help="tiny settings: checks that each study runs (needs --out)")
    parser.add_argument("--out", type=Path, default=None, help="folder for every output, laid out as docs/ is")
    args = parser.parse_args(argv)
    if args.quick and args.out is None:
        parser.error("--quick results are no benchmark: give --out DIR so that they stay out of docs/")
    out = args.out.resolve() if args.out else None
    failed = []
    for study, study_args in cpu_runs(out, args.quick):
        print(f"all: {study} {' '.join(study_args)}", flush=True)
        start = time.perf_counter()
        code = child([study, *study_args])
        print(f"all: {study} exited {code} after {time.perf_counter() - start:.1f} s", flush=True)
        if code != 0:
            failed.append(study)
    if failed:
        print(f"all: failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(help_text())
        return 0 if argv else 2
    command, args = argv[0], argv[1:]
    if command == "render":
        return max([child(render) for render in RENDERS])  # every render runs, whichever fails
    if command == "all":
        return run_all(args)
    if command not in STUDIES:
        print(f"bench.py: unknown study {command!r}; one of {', '.join(STUDIES)}, render or all", file=sys.stderr)
        return 2
    return run_study(command, args)


if __name__ == "__main__":
    sys.exit(main())
