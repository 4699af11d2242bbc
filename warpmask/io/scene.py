"""Scenes: one validated TOML loader for face, cushion, alignment, material and discretisation.

A scene names only what it needs; every table and key is optional except ``[face]``.  Lengths
are in millimetres, moduli in MPa (N/mm^2).  Paths are relative to the scene file and may use
``${WARPMASK_DATA}`` (see :mod:`warpmask.io.paths`).  Example::

    [scene]
    name = "default"

    [face]
    headform = "medium"            # or: path = "${WARPMASK_DATA}/faces/ict_mean_neutral.ply"
    # scale = 1.0                  # multiply the file's coordinates to get mm (default: from its size)
    # offset = [0.0, 0.0, 0.0]     # [mm] translation applied after scaling
    # orientation = "auto"         # or "as-is": keep the file's frame (auto turns a scan far off +Z out, +Y up)

    # [landmarks]                  # [mm]; detected from the geometry where not given
    # sellion = [0.0, 40.8, -24.5]
    # model = "${WARPMASK_DATA}/faces/ict_facekit_face_model.npz"   # where the scan's profile cannot be
    # expressions = "${WARPMASK_DATA}/faces/ict_facekit_face_expressions.npz"  # read: fit it (warpmask.face.model_fit)

    [cushion]
    template = "full-face"         # nasal | full-face | total-face | paper-generic | paper-initial
    # paper_data = "${WARPMASK_DATA}/maskdesign"   # for the paper-* cushions
    thickness = 3.0                # [mm]

    [alignment]
    compression = 2.0              # [mm] ridge depth behind the skin at rest
    # standoff = 18.0              # [mm] connector height in front of the skin
    # size = "medium"              # or small, large: the template's sketch scaled by 0.9, 1.0, 1.1

    # [placement]                  # before a design: choose the size, then move and tilt the cushion
    # enabled = true               # on by default; false: design the shape from the cushion as placed
    # sizes = ["small", "medium", "large"]   # scored as placed, on the scale of [alignment] size
    # steps = 15                   # optimiser steps of the rigid placement (3 shifts, 3 tilts)
    # hold_force_weight = 100.0    # the frame force held at the scene's size's (warpmask.design.rigid_placement)
    # max_shift = 6.0              # [mm] the search's bounds
    # max_tilt = 0.1               # [rad]

    [material]
    young = 1.11                   # [MPa]
    poisson = 0.49

    [discretisation]
    n_u = 11
    n_t = 50
    n_h = 2

    # [expressions]                # more faces of the same person: one cushion designed for all
    # paths = ["${WARPMASK_DATA}/faces/ict_id01_jawopen050.ply"]   # same scale and offset as [face]
    # weights = [1.0, 1.0]         # [face] first, then each path (normalised to sum 1)

    # [design]                     # see warpmask.design.settings.DesignSettings
    # steps = 30                   # optimisation steps at most
    # gradient = "adjoint"         # or "tape" (through the fixed-iteration solve)
    # leak_weight = 1.0            # w1, w2, w3 of Eq. 14 (on the measures over their initial values)
    # comfort_weight = 1.0
    # regularisation_weight = 1.0
    # free_trajectory = false      # also move the trajectory (the connector edge is then a penalty)
    # from_rest = true             # each accepted step checked from its rest shell (another equilibrium stands in)
    # objective = "paper"          # or "seal": the strap force needed to seal [therapy] seal_target
    # strap_weight = 1.0           # the seal objective's weights (strap force / initial, seal deficit)
    # seal_weight = 10.0
    # hold_force_weight = 0.0      # > 0: keep the initial design's frame force (warpmask.design.held_force)

    # [therapy]                    # see warpmask.therapy.settings.TherapySettings (off when absent)
    # pressure = 12.0              # [cmH2O] CPAP pressure on the cushion's air side
    # strap_force = 20.0           # [N] along the mask axis; absent: the frame stays placed
    # load = "follower"            # or "rest" (the pressure on the rest shell)
    # seal_target = 20.0           # [cmH2O] report the least strap force sealing this
    # compare_strap_force = 20.0   # [N] `warpmask compare` sets every cushion side by side at this strap force
    # seal_criterion = "pressure"  # or "leak": sealed while the estimated leak is at most leak_limit
    # leak_limit = 24.0            # [L/min]
    # max_offset = 6.0             # [mm] how far a force-controlled frame may move from the placement (<= 10)

    # [tissue]                     # see warpmask.therapy.tissue (off when absent: a rigid face)
    # young = 0.05                 # [MPa] the layer's modulus (or map = "moduli.npy", one per face vertex)
    # thickness = 5.0              # [mm]

    # [solver]                     # see warpmask.sim.solver.SolverSettings
    # contact_weight = 300.0       # [N/mm]
    # tolerance = 1e-6             # relative residual ||f_free|| / ||f_contact||
    # mode = "tolerance"           # or "fixed" (fixed iteration counts)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from enum import Enum
from importlib import resources
from pathlib import Path

import numpy as np

from warpmask.design.rigid_placement import PlacementSettings
from warpmask.design.settings import DesignSettings, design_settings_from_table
from warpmask.geometry.sweep import ShellResolution
from warpmask.geometry.templates import Alignment, CushionSize, TemplateKind
from warpmask.io.paths import expand
from warpmask.sim.material import Material, MaterialModel
from warpmask.sim.solver import SolveMode, SolverSettings
from warpmask.therapy.settings import PressureLoad, SealCriterion, TherapySettings
from warpmask.therapy.tissue import TissueSettings

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

ORIENTATIONS = ("auto", "as-is")

LANDMARK_NAMES = ("nose_tip", "sellion", "subnasale", "mouth_right", "mouth_left", "pogonion")


class SceneError(ValueError):
    """A scene file is missing, malformed or inconsistent; the message names the file and key."""


class CushionSource(Enum):
    """Where the cushion's initial design comes from."""

    NASAL = "nasal"
    FULL_FACE = "full-face"
    TOTAL_FACE = "total-face"
    PAPER_GENERIC = "paper-generic"  # the paper's generic cushion as scanned, placed, not customised
    PAPER_INITIAL = "paper-initial"  # the paper's Sec. 5.2 initialisation from its generic cushion

    @property
    def template(self) -> TemplateKind | None:
        try:
            return TemplateKind(self.value)
        except ValueError:
            return None


@dataclass(kw_only=True, frozen=True)
class FaceSpec:
    """The face: a mesh file or the built-in headform, with units and pose fixes."""

    path: Path | None = None
    headform: str | None = None
    scale: float | None = None  # to mm; None: found from the scan's size (mm, cm or m)
    offset: tuple = (0.0, 0.0, 0.0)
    landmarks: dict = field(default_factory=dict)
    landmark_model: Path | None = None  # a morphable face model fitted where the landmarks cannot be read
    landmark_expressions: Path | None = None  # its expression shapes
    orientation: str = "auto"  # auto: a scan far off the head frame is turned into it (warpmask.face.orientation)


@dataclass(kw_only=True, frozen=True)
class CushionSpec:
    source: CushionSource = CushionSource.FULL_FACE
    paper_data: Path | None = None
    thickness: float = 3.0
    control_count: int = 20
    key_count: int = 15


@dataclass(kw_only=True, frozen=True)
class Scene:
    """A loaded scene (see the module docstring for the file format)."""

    name: str
    source: Path | None
    face: FaceSpec
    cushion: CushionSpec
    alignment: Alignment
    material: Material
    resolution: ShellResolution
    solver: SolverSettings = SolverSettings()  # [solver], the defaults for keys it leaves out
    design: DesignSettings = DesignSettings()  # [design], likewise
    expressions: tuple = ()  # (path, weight) of each further face of the same person
    face_weight: float = 1.0  # the [face]'s weight among the expressions
    therapy: TherapySettings | None = None  # [therapy]: pressure and strap force (None: the paper's fit)
    tissue: TissueSettings | None = None  # [tissue]: a soft layer over the face (None: rigid, the paper's)
    # [placement]: size and placement chosen before a design (None: off, ``enabled = false``)
    placement: PlacementSettings | None = PlacementSettings()


DESIGN_KEYS = {
    "steps": int,
    "gradient": str,
    "leak_weight": float,
    "comfort_weight": float,
    "regularisation_weight": float,
    "normalise": bool,
    "free_trajectory": bool,
    "from_rest": bool,
    "tolerance": float,
    "tape_newton_iterations": int,
    "tape_cg_iterations": int,
    "objective": str,
    "strap_weight": float,
    "seal_weight": float,
    "hold_force_weight": float,
}

_TABLES = {
    "scene": {"name"},
    "face": {"path", "headform", "scale", "offset", "orientation"},
    "landmarks": {*LANDMARK_NAMES, "model", "expressions"},
    "cushion": {"template", "paper_data", "thickness", "control_count", "key_count"},
    "alignment": {"compression", "standoff", "flap_clearance", "normal", "up", "size"},
    "placement": {"enabled", "sizes", "steps", "hold_force_weight", "max_shift", "max_tilt"},
    "material": {"young", "poisson", "model"},
    "discretisation": {"n_u", "n_t", "n_h"},
    "solver": {
        "contact_weight",
        "tolerance",
        "mode",
        "newton_iterations",
        "cg_iterations",
        "grid_spacing",
        "grid_exact_distance",
    },
    "expressions": {"paths", "weights"},
    "design": set(DESIGN_KEYS),
    "tissue": {"young", "thickness", "map"},
    "therapy": {
        "pressure",
        "strap_force",
        "load",
        "seal_target",
        "seal_pressure_max",
        "strap_force_max",
        "compare_strap_force",
        "seal_criterion",
        "leak_limit",
        "max_offset",
    },
}


def builtin_scenes() -> list[str]:
    """Names of the scenes shipped with the package."""
    return sorted(p.name[:-5] for p in resources.files("warpmask.scenes").iterdir() if p.name.endswith(".toml"))


def resolve_scene_path(name_or_path: str | Path) -> Path:
    """A scene file path: an existing file, or the name of a shipped scene."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    shipped = resources.files("warpmask.scenes") / f"{p.name.removesuffix('.toml')}.toml"
    if p.suffix in ("", ".toml") and len(p.parts) == 1 and shipped.is_file():
        return Path(str(shipped))
    raise SceneError(f"{name_or_path}: no such scene file; shipped scenes are {', '.join(builtin_scenes())}")


def load_scene_tables(name_or_path: str | Path) -> dict:
    """The parsed tables of a scene file (or a shipped scene by name), not yet validated."""
    path = resolve_scene_path(name_or_path)
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML ({exc})") from None


def load_scene(name_or_path: str | Path) -> Scene:
    """Load and validate a scene file (or a shipped scene by name)."""
    return scene_from_mapping(load_scene_tables(name_or_path), source=resolve_scene_path(name_or_path))


def scene_from_mapping(data: dict, *, source: Path | None = None) -> Scene:
    """Validate a parsed scene mapping; ``source`` is used in messages and for relative paths."""
    where = str(source) if source else "<scene>"
    base = source.parent if source else Path.cwd()
    for table, value in data.items():
        if table not in _TABLES:
            raise SceneError(f"{where}: unknown table [{table}]; known tables are {', '.join(sorted(_TABLES))}")
        if not isinstance(value, dict):
            raise SceneError(f"{where}: [{table}] must be a table")
        unknown = set(value) - _TABLES[table]
        if unknown:
            raise SceneError(
                f"{where}: unknown key(s) {', '.join(sorted(unknown))} in [{table}]; known keys are "
                f"{', '.join(sorted(_TABLES[table]))}"
            )
    get = _Getter(where, data)
    if "face" not in data:
        raise SceneError(f"{where}: a scene needs a [face] table with 'path' or 'headform'")
    path = get.str("face", "path", None)
    headform = get.str("face", "headform", None)
    if (path is None) == (headform is None):
        raise SceneError(
            f"{where}: [face] needs exactly one of 'path' (a mesh file) or 'headform' (small|medium|large)"
        )
    if headform is not None and headform not in ("small", "medium", "large"):
        raise SceneError(f"{where}: [face] headform = {headform!r}; use small, medium or large")
    face_path = None
    if path is not None:
        try:
            face_path = expand(path, base)
        except FileNotFoundError as exc:
            raise SceneError(f"{where}: [face] path: {exc}") from None
    model_paths = {}
    for key in ("model", "expressions"):
        if key in data.get("landmarks", {}):
            try:
                model_paths[key] = expand(get.str("landmarks", key, None), base)
            except FileNotFoundError as exc:
                raise SceneError(f"{where}: [landmarks] {key}: {exc}") from None
            if not model_paths[key].is_file():
                raise SceneError(f"{where}: [landmarks] {key}: no file {model_paths[key]}")
    if "expressions" in model_paths and "model" not in model_paths:
        raise SceneError(f"{where}: [landmarks] expressions needs [landmarks] model (the face model they belong to)")
    face = FaceSpec(
        path=face_path,
        headform=headform,
        scale=get.positive("face", "scale", None),
        offset=get.vec3("face", "offset", (0.0, 0.0, 0.0)),
        landmarks={k: get.vec3("landmarks", k, None) for k in data.get("landmarks", {}) if k in LANDMARK_NAMES},
        landmark_model=model_paths.get("model"),
        landmark_expressions=model_paths.get("expressions"),
        orientation=get.str("face", "orientation", "auto"),
    )
    if face.orientation not in ORIENTATIONS:
        raise SceneError(
            f"{where}: [face] orientation = {face.orientation!r}; use auto (a scan far off the head frame is turned "
            "into it) or as-is (the file's frame is the head frame)"
        )
    src = get.choice("cushion", "template", CushionSource.FULL_FACE, CushionSource)
    template = src.value
    paper = get.str("cushion", "paper_data", None)
    if src in (CushionSource.PAPER_GENERIC, CushionSource.PAPER_INITIAL) and paper is None:
        raise SceneError(
            f"{where}: [cushion] template = {template!r} needs paper_data (the folder of the paper's data)"
        )
    try:
        paper_path = expand(paper, base) if paper is not None else None
    except FileNotFoundError as exc:
        raise SceneError(f"{where}: [cushion] paper_data: {exc}") from None
    cushion = CushionSpec(
        source=src,
        paper_data=paper_path,
        thickness=get.positive("cushion", "thickness", 3.0),
        control_count=get.int("cushion", "control_count", 20, minimum=4),
        key_count=get.int("cushion", "key_count", 15, minimum=3),
    )
    standoff = get.number("alignment", "standoff", None)
    alignment = Alignment(
        compression=get.number("alignment", "compression", 2.0),
        standoff=None if standoff is None else get.positive("alignment", "standoff", None),
        flap_clearance=get.number("alignment", "flap_clearance", 1.0),
        normal=get.vec3("alignment", "normal", (0.0, 0.0, 1.0)),
        up=get.vec3("alignment", "up", (0.0, 1.0, 0.0)),
        size=get.choice("alignment", "size", CushionSize.MEDIUM, CushionSize),
    )
    young = get.positive("material", "young", 1.11)
    if young > 1.0e3:
        raise SceneError(
            f"{where}: [material] young = {young} MPa is not a soft cushion; give E in MPa (N/mm^2), e.g. 1.11 for "
            "silicone"
        )
    poisson = get.number("material", "poisson", 0.49)
    if not 0.0 <= poisson < 0.5:
        raise SceneError(f"{where}: [material] poisson = {poisson} must lie in [0, 0.5)")
    model = get.str("material", "model", MaterialModel.LINEAR.value)
    try:
        material = Material(young=young, poisson=poisson, model=MaterialModel(model))
    except ValueError:
        raise SceneError(f"{where}: [material] model = {model!r}; use linear or neo-hookean") from None
    try:
        resolution = ShellResolution(
            n_u=get.int("discretisation", "n_u", 11, minimum=3),
            n_t=get.int("discretisation", "n_t", 50, minimum=6),
            n_h=get.int("discretisation", "n_h", 2, minimum=2),
        )
    except ValueError as exc:
        raise SceneError(f"{where}: [discretisation] {exc}") from None
    solver = {}
    for key in ("contact_weight", "tolerance", "grid_spacing", "grid_exact_distance"):
        if key in data.get("solver", {}):
            solver[key] = get.positive("solver", key, None)
    for key in ("newton_iterations", "cg_iterations"):
        if key in data.get("solver", {}):
            solver[key] = get.int("solver", key, None, minimum=1)
    mode = get.str("solver", "mode", None)
    if mode is not None:
        if mode not in ("tolerance", "fixed"):
            raise SceneError(f"{where}: [solver] mode = {mode!r}; use tolerance or fixed")
        solver["mode"] = SolveMode(mode)
    expressions, face_weight = _expressions(where, base, data.get("expressions", {}))
    design = {}
    for key, kind in DESIGN_KEYS.items():
        if key not in data.get("design", {}):
            continue
        value = data["design"][key]
        if kind is bool and not isinstance(value, bool):
            raise SceneError(f"{where}: [design] {key} = {value!r} must be true or false")
        if kind is int:
            value = get.int("design", key, None, minimum=1)
        elif kind is float:
            value = get.positive("design", key, None) if key == "tolerance" else get.number("design", key, None)
            if value < 0.0:
                raise SceneError(f"{where}: [design] {key} = {value!r} must be >= 0")
        elif kind is str:
            value = get.str("design", key, None)
        design[key] = value
    if design.get("objective", "paper") not in ("paper", "seal"):
        raise SceneError(
            f"{where}: [design] objective = {design['objective']!r}; use paper (Eq. 14) or seal (the strap force "
            "needed to seal [therapy] seal_target)"
        )
    if design.get("gradient", "adjoint") not in ("adjoint", "tape"):
        raise SceneError(f"{where}: [design] gradient = {design['gradient']!r}; use adjoint or tape")
    if design.get("hold_force_weight", 0.0) > 0.0 and design.get("normalise") is False:
        raise SceneError(
            f"{where}: [design] hold_force_weight holds the initial design's frame force, relative to it: it needs "
            "normalise = true"
        )
    name = get.str("scene", "name", source.stem if source else "scene")
    therapy = _therapy(where, get, data.get("therapy"))
    return Scene(
        therapy=therapy,
        tissue=_tissue(where, base, get, data.get("tissue")),
        placement=_placement(where, get, data.get("placement")),
        name=name,
        source=source,
        face=face,
        cushion=cushion,
        alignment=alignment,
        material=material,
        resolution=resolution,
        solver=replace(SolverSettings(), **solver),
        design=design_settings_from_table(design),
        expressions=expressions,
        face_weight=face_weight,
    )


def _tissue(where: str, base: Path, get: "_Getter", table: dict | None) -> TissueSettings | None:
    """The [tissue] table: a soft layer of Young's modulus [MPa] (or a per-vertex map) and thickness [mm]."""
    if table is None:
        return None
    young = get.positive("tissue", "young", 0.05)
    if young > 10.0:
        raise SceneError(
            f"{where}: [tissue] young = {young} MPa is not soft tissue; give E in MPa (skin and fat: 0.005-0.5 MPa)"
        )
    path = get.str("tissue", "map", None)
    try:
        mapped = None if path is None else expand(path, base)
    except FileNotFoundError as exc:
        raise SceneError(f"{where}: [tissue] map: {exc}") from None
    if mapped is not None and not mapped.is_file():
        raise SceneError(
            f"{where}: [tissue] map {mapped} does not exist; give a .npy file of one Young's modulus [MPa] per face "
            "vertex"
        )
    return TissueSettings(young=young, thickness=get.positive("tissue", "thickness", 5.0), map=mapped)


def _placement(where: str, get: "_Getter", table: dict | None) -> PlacementSettings | None:
    """The [placement] table: the sizes tried and the rigid placement's search; on unless
    ``enabled = false`` (None)."""
    table = table or {}
    if not get.bool("placement", "enabled", True):
        others = sorted(set(table) - {"enabled"})
        if others:
            raise SceneError(
                f"{where}: [placement] enabled = false turns the search off, so {', '.join(others)} would have no "
                "effect; remove them or set enabled = true"
            )
        return None
    d = PlacementSettings()
    names = table.get("sizes", [s.value for s in d.sizes])
    known = [s.value for s in CushionSize]
    if not isinstance(names, list) or not names or not all(n in known for n in names):
        raise SceneError(f"{where}: [placement] sizes = {names!r} must be a non-empty list of {', '.join(known)}")
    return PlacementSettings(
        sizes=tuple(CushionSize(n) for n in names),
        steps=get.int("placement", "steps", d.steps, minimum=1),
        hold_force_weight=get.positive("placement", "hold_force_weight", d.hold_force_weight),
        max_shift=get.positive("placement", "max_shift", d.max_shift),
        max_tilt=get.positive("placement", "max_tilt", d.max_tilt),
    )


def _therapy(where: str, get: "_Getter", table: dict | None) -> TherapySettings | None:
    """The [therapy] table: CPAP pressure [cmH2O], strap force [N] and the seal searches."""
    if table is None:
        return None
    pressure = get.number("therapy", "pressure", 0.0)
    if pressure < 0.0 or pressure > 100.0:
        raise SceneError(
            f"{where}: [therapy] pressure = {pressure} must be in [0, 100] cmH2O (CPAP runs at 4-20 cmH2O; 1 cmH2O = "
            "98.07 Pa)"
        )
    d = TherapySettings()
    max_offset = get.positive("therapy", "max_offset", d.max_offset)
    reach = SolverSettings().grid_margin
    if max_offset > reach:
        raise SceneError(
            f"{where}: [therapy] max_offset = {max_offset:g} mm must be at most {reach:g} mm: the contact field "
            "reaches that far beyond the cushion as placed"
        )
    load = get.choice("therapy", "load", d.load, PressureLoad, "follower or rest")
    criterion = get.choice(
        "therapy",
        "seal_criterion",
        d.seal_criterion,
        SealCriterion,
        "pressure (every profile pressed above the air pressure) or leak (the estimated leak at most leak_limit L/min)",
    )
    return TherapySettings(
        pressure=pressure,
        strap_force=get.positive("therapy", "strap_force", None),
        load=load,
        seal_target=get.positive("therapy", "seal_target", d.seal_target),
        seal_pressure_max=get.positive("therapy", "seal_pressure_max", d.seal_pressure_max),
        strap_force_max=get.positive("therapy", "strap_force_max", d.strap_force_max),
        compare_strap_force=get.positive("therapy", "compare_strap_force", d.compare_strap_force),
        seal_criterion=criterion,
        leak_limit=get.positive("therapy", "leak_limit", d.leak_limit),
        max_offset=max_offset,
    )


def _expressions(where: str, base: Path, table: dict) -> tuple[tuple, float]:
    """The [expressions] table: further faces and the weights of all faces."""
    paths = table.get("paths", [])
    if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
        raise SceneError(f"{where}: [expressions] paths must be a list of mesh file paths")
    weights = table.get("weights", [1.0] * (len(paths) + 1))
    if (
        not isinstance(weights, list)
        or len(weights) != len(paths) + 1
        or not all(isinstance(w, (int, float)) and not isinstance(w, bool) and w >= 0 for w in weights)
        or sum(weights) <= 0
    ):
        raise SceneError(
            f"{where}: [expressions] weights must be {len(paths) + 1} non-negative numbers ([face] first, then each "
            "path), not all zero"
        )
    resolved = []
    for p in paths:
        try:
            resolved.append(expand(p, base))
        except FileNotFoundError as exc:
            raise SceneError(f"{where}: [expressions] paths: {exc}") from None
    return tuple(zip(resolved, (float(w) for w in weights[1:]))), float(weights[0])


class _Getter:
    """Typed access to scene values with messages that name the file, table and key."""

    def __init__(self, where: str, data: dict):
        self.where = where
        self.data = data

    def _raw(self, table, key, default):
        return self.data.get(table, {}).get(key, default)

    def _fail(self, table, key, want, value):
        raise SceneError(f"{self.where}: [{table}] {key} = {value!r} must be {want}")

    def str(self, table, key, default):
        v = self._raw(table, key, default)
        if v is not None and not isinstance(v, str):
            self._fail(table, key, "a string", v)
        return v

    def bool(self, table, key, default):
        v = self._raw(table, key, default)
        if not isinstance(v, bool):
            self._fail(table, key, "true or false", v)
        return v

    def choice(self, table, key, default, kind, hint: str = ""):
        """A member of the enum ``kind`` named by its value (``default`` a member); else one line
        naming the choices (``hint``: what they mean, instead of their bare list)."""
        v = self.str(table, key, default.value)
        try:
            return kind(v)
        except ValueError:
            raise SceneError(
                f"{self.where}: [{table}] {key} = {v!r}; use {hint or 'one of ' + ', '.join(m.value for m in kind)}"
            ) from None

    def number(self, table, key, default):
        v = self._raw(table, key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            self._fail(table, key, "a finite number", v)
        return float(v)

    def positive(self, table, key, default):
        v = self.number(table, key, default)
        if v is not None and v <= 0.0:
            self._fail(table, key, "a positive number", v)
        return v

    def int(self, table, key, default, *, minimum):
        v = self._raw(table, key, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            self._fail(table, key, f"an integer >= {minimum}", v)
        return v

    def vec3(self, table, key, default):
        v = self._raw(table, key, default)
        if v is None:
            return None
        arr = np.asarray(v, dtype=object)
        if arr.shape != (3,) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in arr
        ):
            self._fail(table, key, "a list of 3 finite numbers [mm]", v)
        return tuple(float(x) for x in arr)
