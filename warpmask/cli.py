"""The ``warpmask`` command line: it parses arguments and hands them to the commands.

``warpmask mesh SCENE --out DIR`` builds the scene's cushion and writes its tet mesh, the cushion
surface and the watertight shell; ``warpmask fit SCENE --out DIR`` presses it onto the face and
measures leakage and comfort; ``warpmask design SCENE --out DIR`` optimises it; ``warpmask compare SCENE --out DIR``
evaluates it beside the generic and inverted-face baselines; ``warpmask mould DESIGN_DIR --out DIR`` builds a
casting mould for a designed cushion; ``warpmask batch FACES --out DIR`` designs
one template's cushion on many faces (``--ray``: on a Ray cluster); ``warpmask scenes`` lists the shipped scenes.
SCENE is a TOML
file or the name of a shipped scene (``default`` is the built-in headform with a full-face cushion).
Each subcommand's action is in :mod:`warpmask.commands.actions`; defaults and choices come from the settings
they fill (:class:`~warpmask.sim.solver.SolverSettings`, :class:`~warpmask.mould.model.MouldSettings`, ...).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import warp as wp

from warpmask.commands.actions import (
    batch_command,
    compare_command,
    design_command,
    fit_command,
    kernels_command,
    mesh_command,
    mould_command,
)
from warpmask.commands.batch import BatchError
from warpmask.commands.checks import (
    FlagError,
    check_device,
    check_out,
    default_device,
    fraction_value,
    gpu_arch_value,
    non_negative_int_value,
    non_negative_value,
    positive_int_value,
    positive_value,
)
from warpmask.commands.console import init_warp
from warpmask.design.map import DesignError, GradientMethod
from warpmask.design.optimizer import OptimiserSettings
from warpmask.face.expressions import ExpressionSampler
from warpmask.face.mesh import FaceInputError
from warpmask.face.model_fit import FaceModelError
from warpmask.geometry.templates import TemplateKind, TemplatePlacementError
from warpmask.geometry.tetmesh import ShellGeometryError
from warpmask.io.design_file import DesignFileError
from warpmask.io.export import MESH_FORMATS
from warpmask.io.scene import SceneError, builtin_scenes
from warpmask.mould.model import MouldSettings
from warpmask.records.frame import RecordError
from warpmask.sim.solver import SolverSettings

_SOLVER = SolverSettings()
_MOULD = MouldSettings()
_STEPS = OptimiserSettings().max_steps


class _Parser(argparse.ArgumentParser):
    """A bad flag is one line on stderr and exit 2 (the usage is for --help)."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def pressure_value(text: str) -> float:
    value = non_negative_value(text)
    if value > 100.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 100] cmH2O (CPAP runs at 4-20 cmH2O), got {text}")
    return value


def _therapy_args(p) -> None:
    p.add_argument(
        "--pressure",
        type=pressure_value,
        default=None,
        help="CPAP pressure [cmH2O] on the cushion's air side (sets the scene's [therapy] pressure)",
    )
    p.add_argument(
        "--strap-force",
        type=positive_value,
        default=None,
        help="strap force [N] along the mask axis: the frame slides until it balances (default: the scene's, else the "
        "frame stays placed)",
    )
    p.add_argument(
        "--tissue",
        type=positive_value,
        nargs=2,
        default=None,
        metavar=("E_T", "H"),
        help="a soft-tissue layer over the face: Young's modulus [MPa] and thickness [mm] (sets the scene's [tissue])",
    )


def _run_args(parser: argparse.ArgumentParser, quiet: str = "no notes on stderr") -> None:
    """The flags every working subcommand shares, with the same names everywhere."""
    parser.add_argument(
        "--device",
        default=None,
        help="Warp device, e.g. cpu or cuda:0 (default: cuda:0 where a CUDA device is present, else cpu)",
    )
    parser.add_argument("--quiet", action="store_true", help=quiet)
    parser.add_argument("--verbose", action="store_true", help="also Warp's own messages (e.g. a missing CUDA driver)")


def _plots_arg(parser: argparse.ArgumentParser, default: bool, what: str) -> None:
    parser.add_argument(
        "--plots",
        action=argparse.BooleanOptionalAction,
        default=default,
        help=f'{what} (needs matplotlib: pip install "warpmask[plots]"; default: {"on" if default else "off"})',
    )


def _format_arg(parser: argparse.ArgumentParser, *extra: str) -> None:
    parser.add_argument(
        "--format", nargs="+", default=["stl"], choices=[*MESH_FORMATS, *extra], help="mesh formats (default: stl)"
    )


def _record_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("records (see warpmask.records.rerun and warpmask.records.usd)")
    g.add_argument(
        "--rerun", metavar="FILE.rrd", default=None, help="write a Rerun recording (open it with `rerun FILE.rrd`)"
    )
    g.add_argument("--rerun-spawn", action="store_true", help="start a Rerun viewer and stream the run to it")
    g.add_argument(
        "--rerun-connect",
        metavar="ADDR",
        default=None,
        help="stream to a running Rerun viewer (host:port or a rerun+http:// URL)",
    )
    g.add_argument(
        "--usd", metavar="FILE.usd[a|c]", default=None, help="write a USD stage (mm, +Y up, one time code per step)"
    )


def _scenes_command(args) -> int:
    for name in builtin_scenes():
        print(name)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="warpmask", description="Design custom-fit CPAP mask cushions with Warp (units: mm, N, MPa).")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("mesh", help="build a scene's cushion and write its tet mesh, surface and watertight shell")
    p.add_argument("scene", help="scene TOML file or shipped scene name (see `warpmask scenes`)")
    p.add_argument("--out", required=True, help="output folder")
    _format_arg(p)
    _run_args(p)
    p.set_defaults(func=mesh_command)
    p = sub.add_parser(
        "fit", help="press a scene's cushion onto its face (quasi-static FEM) and measure leakage and comfort"
    )
    p.add_argument("scene", help="scene TOML file or shipped scene name")
    p.add_argument("--out", required=True, help="output folder (fit.json, deformed.ply)")
    p.add_argument(
        "--dump", action="store_true", help="also write fit.npz (rest, deformed, tets, face, material, forces)"
    )
    p.add_argument(
        "--contact-weight",
        type=positive_value,
        default=None,
        help=f"penalty weight w_c [N/mm] (default: the scene's or {_SOLVER.contact_weight:g})",
    )
    p.add_argument(
        "--tolerance",
        type=fraction_value,
        default=None,
        help=f"relative residual to reach (default: the scene's or {_SOLVER.tolerance:g})",
    )
    p.add_argument(
        "--design", default=None, help="a design.json (from `warpmask design`) whose cushion replaces the scene's"
    )
    _therapy_args(p)
    _record_args(p)
    _run_args(p)
    p.set_defaults(func=fit_command)
    p = sub.add_parser("design", help="optimise a scene's cushion for leakage and comfort (paper Sec. 5)")
    p.add_argument("scene", help="scene TOML file or shipped scene name")
    p.add_argument("--out", required=True, help="output folder (design.json, cushion meshes, deformed.ply)")
    p.add_argument(
        "--steps",
        type=positive_int_value,
        default=None,
        help=f"optimisation steps at most (default: the scene's or {_STEPS})",
    )
    p.add_argument(
        "--gradient",
        choices=[m.value for m in GradientMethod],
        default=None,
        help="gradient path (default: the scene's or adjoint)",
    )
    p.add_argument(
        "--start", default=None, help="start from the design in this design.json instead of the scene's cushion"
    )
    p.add_argument(
        "--hold-force",
        type=non_negative_value,
        default=None,
        metavar="W",
        help="weight of the held frame force: keep the initial cushion's push on the frame (sets the scene's [design] "
        "hold_force_weight; default: the scene's, else 0, off)",
    )
    p.add_argument(
        "--place",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="before the shape, choose the template's size and move and tilt the cushion on the face (the scene's "
        "[placement] settings; default: on unless the scene sets [placement] enabled = false); --no-place designs "
        "the shape from the cushion as placed",
    )
    _format_arg(p)
    _plots_arg(p, False, "also write PNG plots next to design.json")
    _therapy_args(p)
    _record_args(p)
    _run_args(p, "no progress bar and no notes on stderr")
    p.set_defaults(func=design_command)
    p = sub.add_parser(
        "compare", help="evaluate the generic, inverted-face and designed cushions (and a reference surface) in one FEM"
    )
    p.add_argument("scene", help="scene TOML file or shipped scene name")
    p.add_argument("--out", required=True, help="output folder (compare.json, compare.md, pressure.png)")
    p.add_argument(
        "--steps",
        type=positive_int_value,
        default=None,
        help=f"optimisation steps of the designed cushion (default: the scene's or {_STEPS})",
    )
    p.add_argument(
        "--design", default=None, help="a design.json whose optimised cushion is the designed one (no design is run)"
    )
    p.add_argument(
        "--reference-surface",
        default=None,
        help="a cushion surface OBJ to fit and evaluate too (the paper's output/custom_cushion_surface.obj; needs a "
        "scene on the paper's data)",
    )
    _plots_arg(p, True, "write the pressure picture, pressure.png")
    _therapy_args(p)
    _run_args(p, "no progress bar and no notes on stderr")
    p.set_defaults(func=compare_command)

    p = sub.add_parser(
        "mould",
        help="a casting mould (STL) for a designed cushion: core, chamber insert (plug, keys, corners), halves; every "
        "release checked",
    )
    p.add_argument("design_dir", help="folder written by `warpmask design` (its design.json)")
    p.add_argument("--out", required=True, help="output folder (mould_*.stl, cast_cushion.stl, mould.json, mould.md)")
    p.add_argument(
        "--wall",
        type=positive_value,
        default=_MOULD.wall,
        help=f"mould wall around the cushion [mm] (default {_MOULD.wall:g})",
    )
    p.add_argument(
        "--clearance",
        type=non_negative_value,
        default=_MOULD.clearance,
        help=f"gap between mating pieces [mm] (default {_MOULD.clearance:g})",
    )
    p.add_argument(
        "--pour-diameter",
        type=positive_value,
        default=_MOULD.pour_diameter,
        help=f"pour channel diameter [mm] (default {_MOULD.pour_diameter:g})",
    )
    p.add_argument(
        "--vent-diameter",
        type=positive_value,
        default=_MOULD.vent_diameter,
        help=f"vent diameter [mm] (default {_MOULD.vent_diameter:g})",
    )
    p.add_argument(
        "--profile-samples",
        type=positive_int_value,
        default=_MOULD.profile_samples,
        help=f"samples along each profile of the cast shell (odd, default {_MOULD.profile_samples})",
    )
    p.add_argument(
        "--trajectory-samples",
        type=positive_int_value,
        default=_MOULD.trajectory_samples,
        help=f"profiles of the cast shell (even, divides 300; default {_MOULD.trajectory_samples})",
    )
    p.add_argument(
        "--ring-width",
        type=positive_value,
        default=_MOULD.ring_width,
        help=f"width of the collapsible ring inside the connector opening [mm] (default {_MOULD.ring_width:g})",
    )
    p.add_argument(
        "--ring-tilt",
        type=positive_value,
        default=_MOULD.ring_tilt,
        help="angle from n toward the centre at which the ring's keys and corners come off [deg] (default "
        f"{_MOULD.ring_tilt:g})",
    )
    p.add_argument("--picture", action="store_true", help="also write mould.png, an exploded view (needs matplotlib)")
    _run_args(p)
    p.set_defaults(func=mould_command)
    p = sub.add_parser(
        "batch",
        help="design (or evaluate) one template's cushion on many faces in batches: resumable, failures isolated",
    )
    p.add_argument("faces", nargs="*", help="face meshes (OBJ, PLY, STL) and folders of them")
    p.add_argument("--out", required=True, help="output folder: faces/NAME/ per face, summary.{csv,json,md}")
    p.add_argument(
        "--template",
        default="full-face",
        choices=[k.value for k in TemplateKind],
        help="cushion template placed on every face (default: full-face)",
    )
    p.add_argument(
        "--batch-size",
        type=positive_int_value,
        default=None,
        help="faces solved together in one batch (default: 1 on the CPU, where a batch gains little and a killed run "
        "loses one face at most; 64 on a GPU): the slots of a design batch, each face leaving its slot when its "
        "design stops",
    )
    p.add_argument(
        "--refill",
        type=positive_int_value,
        default=None,
        help="free slots that let the next faces into a design batch (default: a quarter of --batch-size, at least "
        "1; --batch-size: the next faces wait for the whole batch)",
    )
    p.add_argument(
        "--setup-workers",
        type=non_negative_int_value,
        default=1,
        help="processes that set the next faces up (load, landmarks, size and placement search) while the slots "
        "design (default: 1; 0: each face set up in turn)",
    )
    p.add_argument(
        "--steps",
        type=positive_int_value,
        default=None,
        help=f"optimisation steps at most (default: the scene's or {_STEPS})",
    )
    p.add_argument(
        "--evaluate",
        action="store_true",
        help="evaluate the placed template only (no optimisation): a population study",
    )
    p.add_argument(
        "--scene",
        default=None,
        help="a scene file whose tables (discretisation, material, solver, design, ...) every face shares",
    )
    _format_arg(p, "none")
    p.add_argument(
        "--retry-failed",
        action="store_true",
        help="run the faces that failed before again (finished ones are always skipped)",
    )
    p.add_argument(
        "--place",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="choose each face's template size and move and tilt it before the shapes are designed (default: on "
        "unless --scene sets [placement] enabled = false); --no-place designs every face's shape from the template "
        "as placed (not with --evaluate, which evaluates it as placed)",
    )
    p.add_argument(
        "--sample",
        type=non_negative_int_value,
        default=0,
        metavar="N",
        help="also draw N faces from the --model face model",
    )
    p.add_argument(
        "--model", default=None, help="linear face model .npz (mean, identity_basis, triangles, landmark vertices)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of --sample (default: 0)")
    p.add_argument(
        "--sigma", type=positive_value, default=1.0, help="standard deviation of the identity weights (default: 1)"
    )
    p.add_argument(
        "--expressions", default=None, help="an .npz with expression_basis and expression_names, for --expression-scale"
    )
    p.add_argument(
        "--expression-scale",
        type=non_negative_value,
        default=0.0,
        help="expression intensities U(0, this) (default: 0, neutral)",
    )
    p.add_argument(
        "--expression-sampler",
        choices=[s.value for s in ExpressionSampler],
        default=ExpressionSampler.GROUPS.value,
        help="groups: up to 3 groups of shapes a face makes together (smile, jaw open, pucker, ...); every: every "
        "shape at once, a stress case (default: groups)",
    )
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="shard the faces into Ray tasks, one per GPU (or CPU): on the cluster at ADDRESS (e.g. auto), or on a "
        'local one started here; OUT must be visible to every node (pip install "warpmask[ray]")',
    )
    p.add_argument(
        "--workers",
        type=positive_int_value,
        default=None,
        help="Ray tasks (default: the cluster's GPUs with a CUDA --device, else its CPUs)",
    )
    p.add_argument(
        "--ray-retries",
        type=non_negative_int_value,
        default=2,
        help="times Ray runs a shard again whose worker died (default: 2; then its faces stay pending)",
    )
    _run_args(p, "no progress bar and no notes on stderr")
    p.set_defaults(func=batch_command)
    p = sub.add_parser(
        "kernels",
        help="build warpmask's kernels into Warp's kernel cache ahead of their first use (minutes on a GPU)",
        description="Build every kernel module of warpmask for --device, or for each --arch without a GPU, "
        "into Warp's kernel cache (WARP_CACHE_PATH moves it), so that the first fit does not wait for the build. "
        "Warp loads a GPU module as a cubin where the driver is older than Warp's CUDA toolkit, as PTX otherwise.",
    )
    p.add_argument(
        "--arch",
        type=gpu_arch_value,
        nargs="+",
        default=[],
        metavar="sm_NN",
        help="GPU architectures to build for on this machine (no GPU needed), e.g. sm_90; default: --device's",
    )
    p.add_argument("--ptx", action="store_true", help="with --arch: PTX in place of cubins (a driver as new as Warp's)")
    p.add_argument(
        "--band-unknowns",
        type=positive_int_value,
        default=None,
        help="the band's unknowns a slice, the tile kernels' size (default: the default shell's, 60)",
    )
    _run_args(p, "only the total on stdout")
    p.set_defaults(func=kernels_command)
    p = sub.add_parser("scenes", help="list the scenes shipped with warpmask")
    p.set_defaults(func=_scenes_command)
    return parser


def _first_compile(device: str) -> bool:
    """Whether Warp's kernel cache holds none of warpmask's kernels built for ``device`` yet (they
    build on first use: object files for the CPU, CUDA modules for a GPU)."""
    built = (".o",) if device == "cpu" else (".cubin", ".ptx")
    cache = Path(wp.config.kernel_cache_dir or "")
    return not any(path.suffix in built for path in cache.glob("wp_warpmask.kernels.*/*"))


# What the first run's build takes (docs/bench/kernel_build.json, measured on 2 CPU cores).
FIRST_BUILD_NOTE = {
    "cpu": "about 30 s",
    "cuda": "2-3 minutes of NVRTC; `warpmask kernels` builds them ahead",
}


def _check_run(args) -> None:
    """Every value a working subcommand needs, checked before any work (a :class:`FlagError`)."""
    if hasattr(args, "device"):
        args.device = check_device(args.device or default_device())
    if getattr(args, "out", None) is not None:
        check_out(args.out)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    init_warp(getattr(args, "verbose", False))
    try:
        _check_run(args)
    except FlagError as exc:
        print(f"warpmask {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if hasattr(args, "device") and not args.quiet and args.command != "kernels":
        kind = "cpu" if args.device == "cpu" else "cuda"
        note = (
            f" (building warpmask's kernels first: once per install and device, {FIRST_BUILD_NOTE[kind]})"
            if _first_compile(args.device)
            else ""
        )
        print(f"warpmask: running on {args.device}{note}", file=sys.stderr)
    try:
        return args.func(args)
    except (
        SceneError,
        FaceInputError,
        TemplatePlacementError,
        ShellGeometryError,
        DesignError,
        DesignFileError,
        RecordError,
        BatchError,
        FaceModelError,
        FlagError,
        FileNotFoundError,
    ) as exc:
        print(f"warpmask: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"warpmask {args.command}: interrupted; the files already written stay", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
