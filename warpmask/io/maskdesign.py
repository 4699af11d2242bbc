"""Reader of the paper code's data (Lu et al. 2024, "MaskDesign") and the designs built from it.

The official code of the paper ships a generic cushion (a rail B-spline and 17 key profiles), a
connector rim, a centre line of the generic cushion, a face scan and its result; the formats are
summarised in the README beside that data.  This module reads every file into our conventions
(millimetres; world frame +y up, +z out of the face; profile columns as
:class:`warpmask.geometry.cushion.ProfileParam`) and builds two designs from it:

* :func:`generic_cushion` - the generic cushion "placed, not customised": the rail as the
  trajectory, the 17 key profiles, and each key's wall end moved onto the connector rim.
* :func:`initial_custom_design` - the paper's Sec. 5.2 initialisation for a face: the centre line
  projected on the face and fitted with a periodic cubic B-spline, then 15 key profiles fitted to
  cuts of the generic cushion by the new frame planes.  The Nelder-Mead rail adjustment of the
  paper code is **skipped** (the rail is the plain least-squares fit of the projected centre line).

Mapping of the paper code's profile to ours: its half 1 (v in [0, 1], inner flap) is our flap, its
half 2 (v in [1, 2], outer wall) our wall, ``u = 1 - v / 2``; its theta, L1, L2, P0, E1, E2 are our
theta, flap_length, wall_length, b0, flap end, wall end.  Both codes put profile x along
r1 = z x r3 (outward) and y along +z.

Frames.  A key profile is a 2-D curve in its frame plane (through q(t), spanned by r1 and n = +z).
We use the *relaxed* frames our :class:`warpmask.geometry.sweep.SweptSurface` computes, at the frame count
the paper code uses for the design (300 for the generic cushion, 50 for the custom one, see
:data:`GENERIC_FRAME_COUNT`, :data:`CUSTOM_FRAME_COUNT`) and with the sweep count
:meth:`~warpmask.geometry.sweep.SweptSurface.relaxation_sweeps` picks at the default profile resolution
``n_u = 11``.  Those are the frames a shell of that resolution is built with, so the key profiles
are exact there (wall ends on the rim, cut fits in the plane the shell uses).  The sweep count
depends on the profiles being fitted, so the fit is repeated until the counts agree (or, on a
cycle, differ by a sweep; see :func:`_fit_on_own_frames`).  ``frames="unrelaxed"`` uses P_n q'
instead (resolution independent; :func:`frame_tangents`); on face1 it leaves wall ends up to
0.5 mm off the rim at the keys and an inverted flap-edge tet, so it is not the default.

This data is GPL-3.0: it is read at run time from a folder given by the caller (tests: the
``maskdesign_dir`` fixture) and never copied into the project.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import FaceMesh
from warpmask.geometry.bspline import PeriodicKnots
from warpmask.geometry.cushion import (
    DEFAULT_THICKNESS_MM,
    PROFILE_PARAM_COUNT,
    CushionDesign,
    ProfileParam,
    profile_points,
)
from warpmask.geometry.sweep import ShellResolution, SweptSurface

# -- constants of the paper code -----------------------------------------------------------------

GENERIC_KEY_T = np.array(
    [0.0266667, 0.0633333, 0.12, 0.18, 0.23, 0.32, 0.403333, 0.463333, 0.506667,
     0.536667, 0.576667, 0.663333, 0.723333, 0.803333, 0.866667, 0.92, 0.98]
)  # fmt: skip
"""Rail parameters of the 17 generic key profiles (file i belongs to entry i; = k/300 to 6 digits)."""

GENERIC_KEY_COUNT = 17
"""Number of generic key profile files ``GenericCushion_KeyCrossSection<i>.txt``."""

CENTERLINE_PIECE_BOUNDARIES = (
    0, 96, 224, 374, 489, 628, 772, 897, 1028, 1101, 1176, 1245, 1335, 1464, 1597, 1728, 1870, 1990, 2132, 2271,
)  # fmt: skip
"""Centre-line polyline indices where the 20 polynomial pieces of the custom rail start."""

CUSTOM_KEY_TARGETS_300 = (1, 18, 36, 60, 84, 108, 131, 146, 160, 175, 197, 226, 253, 276, 294)
"""Target rail parameters of the 15 custom key profiles, in units of 1/300."""

GENERIC_FRAME_COUNT = 300
"""Frames the paper code samples the generic cushion with (u = k/300)."""

CUSTOM_FRAME_COUNT = 50
MAX_LEG_RATIO = 0.9  # longest tangent leg of a fitted profile, per mm of its chord
"""Frames of the custom design during the optimisation (u = k/50); custom keys sit on them."""

FRAME_PROFILE_SAMPLES = 11
"""Profile samples n_u with which the relaxation sweep count is chosen (the default shell's)."""

PARAMETER_NAMES = (
    "cushion_max_iterations",
    "rail_face_distance_variance_weight",
    "rail_width_weight",
    "rail_curvature_weight",
    "rail_symmetry_weight",
    "rail_alignment_weight",
    "rail_angle_weight",
    "youngs_modulus_mpa",
    "poisson_ratio",
    "layer_count",
    "thickness_mm",
    "comfort_pressure_weight",
    "leakage_force_variance_weight",
    "leakage_area_variance_weight",
    "convexity_weight",
    "inversion_barrier_weight",
    "height_field_barrier_weight",
    "regularization_width_weight",
    "regularization_length_weight",
    "regularization_similarity_weight",
    "regularization_size_weight",
)
"""Names of the 21 numbers of ``parameters.txt``, in file order."""

_INTEGER_PARAMETERS = ("cushion_max_iterations", "layer_count")

REFERENCE_GRID = (300, 51)
"""(u, v) sample counts of the authors' output ``custom_cushion_surface.obj``."""

Z_AXIS = np.array([0.0, 0.0, 1.0])


class MaskdesignFormatError(ValueError):
    """A file of the paper code's data is malformed; the message names the file."""


# -- file layout ---------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class MaskdesignData:
    """Paths of the paper code's data files under one root folder (see :meth:`from_root`)."""

    root: Path
    rail: Path
    key_cross_sections: tuple[Path, ...]
    outside_boundary: Path
    inside_boundary: Path
    centerline: Path
    parameters: Path
    reference_surface: Path
    face: Path
    connector: Path

    @classmethod
    def from_root(cls, root: str | Path) -> "MaskdesignData":
        """Paths under ``root`` (the folder holding ``data/``, ``output/`` and ``parameters.txt``).

        Raises ``FileNotFoundError`` listing every missing file.
        """
        root = Path(root)
        raw = root / "data" / "generic_cushion" / "raw"
        data = cls(
            root=root,
            rail=raw / "GenericCushion_rail.txt",
            key_cross_sections=tuple(raw / f"GenericCushion_KeyCrossSection{i}.txt" for i in range(GENERIC_KEY_COUNT)),
            outside_boundary=root / "data" / "connector" / "outside_boundary.txt",
            inside_boundary=root / "data" / "connector" / "inside_boundary.txt",
            centerline=root / "data" / "generic_cushion" / "extracted_centerline_curve.obj",
            parameters=root / "parameters.txt",
            reference_surface=root / "output" / "custom_cushion_surface.obj",
            face=root / "data" / "human_face" / "face1.obj",
            connector=root / "data" / "connector" / "connector.obj",
        )
        missing = [str(p.relative_to(root)) for p in data.files() if not p.is_file()]
        if missing:
            raise FileNotFoundError(
                f"MaskDesign data under {root}: missing {len(missing)} file(s): {', '.join(missing)}; "
                "point to the folder that holds data/, output/ and parameters.txt"
            )
        return data

    def files(self) -> list[Path]:
        """Every path of the layout."""
        return [
            self.rail, *self.key_cross_sections, self.outside_boundary, self.inside_boundary, self.centerline,
            self.parameters, self.reference_surface, self.face, self.connector,
        ]  # fmt: skip


def _as_data(root) -> MaskdesignData:
    return root if isinstance(root, MaskdesignData) else MaskdesignData.from_root(root)


# -- parsers -------------------------------------------------------------------------------------


def _read_text(path: Path) -> str:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    return path.read_text()


def _labelled_fields(path: Path, text: str) -> dict[str, list[str]]:
    """``label: value value ...`` tokens -> {label: [values]} (a label is a token ending in ':')."""
    fields: dict[str, list[str]] = {}
    label = None
    for tok in text.split():
        if tok.endswith(":"):
            label = tok[:-1]
            if label in fields:
                raise MaskdesignFormatError(f"{path}: field '{tok}' appears twice")
            fields[label] = []
        elif label is None:
            raise MaskdesignFormatError(f"{path}: expected a 'label:' token first, found {tok!r}")
        else:
            fields[label].append(tok)
    return fields


def _numbers(path: Path, fields: dict[str, list[str]], label: str, count: int | None = None) -> np.ndarray:
    if label not in fields:
        raise MaskdesignFormatError(f"{path}: missing field '{label}:'")
    try:
        values = np.array([float(v) for v in fields[label]])
    except ValueError as exc:
        raise MaskdesignFormatError(f"{path}: field '{label}:' holds a non-number ({exc})") from None
    if count is not None and values.size != count:
        raise MaskdesignFormatError(f"{path}: field '{label}:' needs {count} number(s), found {values.size}")
    return values


def _integer(path: Path, fields, label: str) -> int:
    value = float(_numbers(path, fields, label, 1)[0])
    if value != int(value):
        raise MaskdesignFormatError(f"{path}: field '{label}:' must be an integer, found {value}")
    return int(value)


def read_rail(path: str | Path) -> tuple[PeriodicKnots, np.ndarray]:
    """Read the generic rail: a periodic cubic B-spline -> (knots, control points (K, 3) [mm]).

    File format: whitespace-separated ``label: values`` fields ``domain_`` (0 1), ``degree_`` (3),
    ``order_`` (4), ``dim_space_`` (K), ``is_periodic_`` (1), ``number_of_all_knots_`` (K + 8),
    ``all_knots_`` (the padded knot vector y_0..y_{K+7}; y_4..y_{K+3} are the knots in (0, 1)),
    ``dim_point_`` (3) and ``control_points_`` (K + 4 rows x y z in mm, the last 4 repeating the
    first 4).  Raises :class:`MaskdesignFormatError` naming the file when a count, the knot padding
    or the wrap rows are inconsistent.
    """
    path = Path(path)
    f = _labelled_fields(path, _read_text(path))
    if _integer(path, f, "degree_") != 3 or _integer(path, f, "order_") != 4:
        raise MaskdesignFormatError(f"{path}: the rail must be a cubic B-spline (degree_ 3, order_ 4)")
    if _integer(path, f, "is_periodic_") != 1:
        raise MaskdesignFormatError(f"{path}: the rail must be periodic (is_periodic_ 1)")
    if _integer(path, f, "dim_point_") != 3:
        raise MaskdesignFormatError(f"{path}: the rail control points must be 3-D (dim_point_ 3)")
    domain = _numbers(path, f, "domain_", 2)
    if not np.allclose(domain, [0.0, 1.0]):
        raise MaskdesignFormatError(f"{path}: domain_ must be 0 1, found {domain.tolist()}")
    k = _integer(path, f, "dim_space_")
    count = _integer(path, f, "number_of_all_knots_")
    if count != k + 8:
        raise MaskdesignFormatError(f"{path}: number_of_all_knots_ {count} must be dim_space_ + 8 = {k + 8}")
    y = _numbers(path, f, "all_knots_")
    if y.size != count:
        raise MaskdesignFormatError(f"{path}: all_knots_ has {y.size} knots, number_of_all_knots_ says {count}")
    try:
        knots = PeriodicKnots(y[4 : 4 + k])
    except ValueError as exc:
        raise MaskdesignFormatError(f"{path}: inner knots y_4..y_{k + 3}: {exc}") from None
    pad = np.abs(knots.extended() - y)
    if pad.max() > 1e-5:
        m = int(np.argmax(pad))
        raise MaskdesignFormatError(
            f"{path}: knot y_{m} = {y[m]} breaks the periodic padding (expected {knots.extended()[m]:.6g}: "
            "y_0..y_3 are the last four inner knots - 1, the last four the first four + 1)"
        )
    cp = _numbers(path, f, "control_points_")
    if cp.size != 3 * (k + 4):
        raise MaskdesignFormatError(
            f"{path}: control_points_ needs {k + 4} rows of x y z (dim_space_ + order_), found {cp.size} numbers"
        )
    cp = cp.reshape(k + 4, 3)
    wrap = np.abs(cp[k:] - cp[:4]).max()
    if wrap > 1e-6:
        raise MaskdesignFormatError(
            f"{path}: control point rows {k}..{k + 3} must repeat rows 0..3 (off by {wrap:.3g} mm)"
        )
    return knots, cp[:k].copy()


def read_key_cross_section(path: str | Path) -> np.ndarray:
    """Read one key profile file -> profile parameters (9,) ordered as :class:`ProfileParam` [mm, rad].

    File format: ``label: values`` fields ``point0`` (P0 x y, optional: 0 0 when absent),
    ``half1_point1_length_`` (L1), ``tangent_angle_`` (theta), ``half2_point1_length_`` (L2),
    ``half1_degree_`` and ``half2_degree_`` (both must be 2), ``half1_rest_size`` /
    ``half1_rest_`` (1 point x y: E1, the free flap edge), ``half2_rest_size`` / ``half2_rest_``
    (1 point: E2, the wall end).  Maps to b0 = P0, theta, wall_length = L2, flap_length = L1,
    wall end = E2, flap end = E1.
    """
    path = Path(path)
    f = _labelled_fields(path, _read_text(path))
    p0 = _numbers(path, f, "point0", 2) if "point0" in f else np.zeros(2)
    d1, d2 = _integer(path, f, "half1_degree_"), _integer(path, f, "half2_degree_")
    if d1 != 2 or d2 != 2:
        raise MaskdesignFormatError(
            f"{path}: both profile halves must be quadratic Bezier curves (degree 2), found half1_degree_ {d1} "
            f"and half2_degree_ {d2}; warpmask's profile model has two quadratic halves"
        )
    for half in ("half1", "half2"):
        size = _integer(path, f, f"{half}_rest_size")
        if size != 1:
            raise MaskdesignFormatError(f"{path}: {half}_rest_size must be degree - 1 = 1, found {size}")
    e1 = _numbers(path, f, "half1_rest_", 2)
    e2 = _numbers(path, f, "half2_rest_", 2)
    row = np.zeros(PROFILE_PARAM_COUNT)
    row[[ProfileParam.B0_X, ProfileParam.B0_Y]] = p0
    row[ProfileParam.THETA] = _numbers(path, f, "tangent_angle_", 1)[0]
    row[ProfileParam.WALL_LENGTH] = _numbers(path, f, "half2_point1_length_", 1)[0]
    row[ProfileParam.FLAP_LENGTH] = _numbers(path, f, "half1_point1_length_", 1)[0]
    row[[ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]] = e2
    row[[ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]] = e1
    if row[ProfileParam.WALL_LENGTH] <= 0.0 or row[ProfileParam.FLAP_LENGTH] <= 0.0:
        raise MaskdesignFormatError(f"{path}: the point-1 lengths L1, L2 must be positive [mm]")
    return row


_BRACE_POINT = re.compile(r"^\{\s*([^,{}]+),\s*([^,{}]+),\s*([^,{}]+)\}$")


def read_boundary(path: str | Path) -> np.ndarray:
    """Read a Rhino connector rim polygon -> points (M, 3) [mm] in the world frame.

    File format: one point per line ``{x, y, z}`` in Rhino's z-up frame, the last line repeating
    the first (closed polygon).  Rotated to the world frame as ``world = (x, z, -y)``; the closing
    duplicate is removed.
    """
    path = Path(path)
    pts = []
    for n, line in enumerate(_read_text(path).splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        m = _BRACE_POINT.match(s)
        try:
            if m is None:
                raise ValueError
            pts.append([float(g) for g in m.groups()])
        except ValueError:
            raise MaskdesignFormatError(f"{path}: line {n} is not a point '{{x, y, z}}': {s[:60]!r}") from None
    p = np.array(pts, dtype=np.float64).reshape(-1, 3)
    if len(p) > 1 and np.allclose(p[0], p[-1], atol=1e-9):
        p = p[:-1]
    if len(p) < 3:
        raise MaskdesignFormatError(f"{path}: a boundary polygon needs at least 3 points, found {len(p)}")
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)


def _read_obj_vertices(path: Path) -> tuple[np.ndarray, int | None]:
    """``v x y z`` lines of an OBJ -> (V, 3), and the vertex count of a ``# N vertices`` header."""
    verts, header = [], None
    for n, line in enumerate(_read_text(path).splitlines(), start=1):
        if line.startswith("v "):
            parts = line.split()
            try:
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            except (ValueError, IndexError):
                raise MaskdesignFormatError(f"{path}: line {n} is not a vertex 'v x y z': {line[:60]!r}") from None
        elif header is None and line.startswith("#"):
            m = re.match(r"#\s*(\d+)\s+vertices", line)
            if m:
                header = int(m.group(1))
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    if header is not None and header != len(v):
        raise MaskdesignFormatError(f"{path}: header says {header} vertices, found {len(v)}")
    return v, header


def read_centerline(path: str | Path) -> np.ndarray:
    """Read the generic cushion's centre line -> ordered closed polyline (M, 3) [mm], world frame.

    File format: an OBJ point cloud (``v x y z`` lines, no faces), in polyline order, the first
    point not repeated at the end; it runs clockwise seen from +z, starting at the top.
    """
    path = Path(path)
    v, _ = _read_obj_vertices(path)
    if len(v) <= max(CENTERLINE_PIECE_BOUNDARIES):
        raise MaskdesignFormatError(
            f"{path}: the centre line has {len(v)} points; its piece boundaries need more than "
            f"{max(CENTERLINE_PIECE_BOUNDARIES)}"
        )
    return v


_LEADING_NUMBER = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


def read_parameters(path: str | Path) -> dict[str, float]:
    """Read ``parameters.txt`` -> {name: value} of the 21 design numbers (:data:`PARAMETER_NAMES`).

    File format: a line starting with a number gives its leading number (the rest of the line is a
    comment); other lines (blank, ``#...``) are skipped.  The numbers are used by position.
    Weights are dimensionless; ``youngs_modulus_mpa`` in MPa = N/mm^2, ``thickness_mm`` in mm.
    """
    path = Path(path)
    values = []
    for line in _read_text(path).splitlines():
        m = _LEADING_NUMBER.match(line.strip())
        if m:
            values.append(float(m.group(0)))
    if len(values) != len(PARAMETER_NAMES):
        raise MaskdesignFormatError(
            f"{path}: expected {len(PARAMETER_NAMES)} numbered lines (the design parameters), found {len(values)}"
        )
    out: dict[str, float] = {}
    for name, value in zip(PARAMETER_NAMES, values):
        out[name] = int(value) if name in _INTEGER_PARAMETERS else value
    return out


def read_reference_surface(path: str | Path) -> np.ndarray:
    """Read the authors' output cushion surface -> grid (300, 51, 3) [mm] indexed (iu, iv).

    File format: OBJ with 300 x 51 vertices, vertex ``iu * 51 + iv`` at rail parameter u = iu/300
    and profile parameter v = iv/25 (iv = 0 inner flap edge, 25 contact ridge, 50 connector rim;
    our profile u = 1 - iv/50); faces are the two triangles of every grid quad (not read).
    """
    path = Path(path)
    v, _ = _read_obj_vertices(path)
    nu, nv = REFERENCE_GRID
    if len(v) != nu * nv:
        raise MaskdesignFormatError(f"{path}: expected {nu} x {nv} = {nu * nv} grid vertices, found {len(v)}")
    return v.reshape(nu, nv, 3)


# -- geometry helpers ----------------------------------------------------------------------------


def plane_polygon_intersection(polygon: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Crossing of a closed polygon (M, 3) [mm] with a plane, the one closest to ``point`` -> (3,).

    The plane passes through ``point`` [mm] with normal ``normal`` (any length).  Raises
    ``ValueError`` when the polygon does not cross the plane.
    """
    p = np.asarray(polygon, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    f = (p - point) @ (n / np.linalg.norm(n))
    g = np.roll(f, -1)
    cross = (f == 0.0) | (f * g < 0.0)
    if not np.any(cross):
        raise ValueError("the polygon does not cross the frame plane")
    i = np.nonzero(cross)[0]
    s = np.where(f[i] == 0.0, 0.0, f[i] / np.where(f[i] == g[i], 1.0, f[i] - g[i]))
    hits = p[i] + s[:, None] * (np.roll(p, -1, axis=0)[i] - p[i])
    return hits[np.argmin(np.linalg.norm(hits - point, axis=1))]


def polyline_distance(points: np.ndarray, polygon: np.ndarray, *, closed: bool = True) -> np.ndarray:
    """Distance [mm] of each point (N, 3) to a polyline (M, 3) (closed: last joins first) -> (N,)."""
    x = np.asarray(points, dtype=np.float64)
    a = np.asarray(polygon, dtype=np.float64)
    b = np.roll(a, -1, axis=0)
    if not closed:
        a, b = a[:-1], b[:-1]
    ab = b - a
    out = np.empty(len(x))
    for s in range(0, len(x), 256):
        q = x[s : s + 256, None, :] - a[None]
        w = np.clip(np.einsum("nmc,mc->nm", q, ab) / np.maximum(np.einsum("mc,mc->m", ab, ab), 1e-300), 0.0, 1.0)
        out[s : s + 256] = np.linalg.norm(q - w[..., None] * ab[None], axis=2).min(axis=1)
    return out


@dataclass
class Frames:
    """Frames of a trajectory at t_j = j / count: q [mm] (count, 3), tangent r3 and r1 = n x r3 (unit)."""

    positions: np.ndarray
    tangents: np.ndarray
    outward: np.ndarray
    sweeps: int

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])

    def index(self, t: np.ndarray) -> np.ndarray:
        """Frame indices of parameters ``t`` that must lie on the grid j / count (to 1e-4 of a step)."""
        x = np.asarray(t, dtype=np.float64) * self.count
        j = np.rint(x)
        if np.abs(x - j).max() > 1e-4:
            raise ValueError(f"parameters {np.asarray(t)[np.abs(x - j) > 1e-4]} are not frames j/{self.count}")
        return np.mod(j.astype(int), self.count)


def frame_tangents(
    design: CushionDesign, count: int, *, frames: str = "relaxed", sweeps: int | None = None, device: str = "cpu"
) -> Frames:
    """Frames of ``design`` at t_j = j / count.

    ``frames="relaxed"``: the relaxed tangents of :class:`SweptSurface` at resolution
    ``(n_u = FRAME_PROFILE_SAMPLES, n_t = count)`` after ``sweeps`` sweeps, by default the count
    :meth:`SweptSurface.relaxation_sweeps` chooses (the frames a shell of that resolution uses);
    ``"unrelaxed"``: r3 = P_n q' / |P_n q'| (Eq. 3, no relaxation).  Positions are evaluated in
    float64 on the host.
    """
    t = np.arange(count) / count
    q = design.trajectory(t)
    n = design.normal
    if frames == "relaxed":
        surface = SweptSurface.for_design(design, ShellResolution(n_u=FRAME_PROFILE_SAMPLES, n_t=count, n_h=2), device)
        sweeps = surface.relaxation_sweeps(design) if sweeps is None else int(sweeps)
        cp, kp = surface.design_arrays([design])
        r3 = surface.evaluate(cp, kp, np.array([sweeps])).tangents.numpy()[0].astype(np.float64)
    elif frames == "unrelaxed":
        d = design.trajectory(t, 1)
        r3 = d - np.outer(d @ n, n)
        sweeps = 0
    else:
        raise ValueError(f"frames must be 'relaxed' or 'unrelaxed', got {frames!r}")
    r3 /= np.linalg.norm(r3, axis=1, keepdims=True)
    r1 = np.cross(n[None, :], r3)
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    return Frames(positions=q, tangents=r3, outward=r1, sweeps=int(sweeps))


def shell_sweeps(design: CushionDesign, count: int, device: str = "cpu") -> int:
    """Relaxation sweeps a shell of ``design`` with ``count`` frames (and n_u = 11) uses."""
    res = ShellResolution(n_u=FRAME_PROFILE_SAMPLES, n_t=count, n_h=2)
    return SweptSurface.for_design(design, res, device).relaxation_sweeps(design)


def _fit_on_own_frames(start: CushionDesign, count: int, frames: str, refit, device: str):
    """Key profiles fitted on the frames that the resulting design's own shell uses.

    The relaxed frames depend (through the sweep count) on the profiles being fitted, so
    ``refit(frames) -> design`` is repeated on the frames of its last result until the sweep
    counts agree.  On a cycle (e.g. fitted at 3 -> needs 4, fitted at 4 -> needs 3) the fit whose
    own shell relaxes most is kept (more sweeps: healthier tets at the flap edge); its frames then
    differ from the shell's by one sweep or so.  Returns (design, frames used).
    """
    fr = frame_tangents(start, count, frames=frames, device=device)
    tried = []
    for _ in range(5):
        design = refit(fr)
        if frames != "relaxed":
            return design, fr
        own = shell_sweeps(design, count, device)
        tried.append((fr.sweeps, own, design, fr))
        if own == fr.sweeps:
            return design, fr
        seen = [k for k, item in enumerate(tried) if item[0] == own]
        if seen:
            _, _, design, fr = max(tried[seen[0] :], key=lambda item: item[1])
            return design, fr
        fr = frame_tangents(design, count, frames=frames, sweeps=own, device=device)
    _, _, design, fr = tried[-1]
    return design, fr


def rim_points(frames: Frames, index: np.ndarray, boundary: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Wall ends on the connector rim for frames ``index`` -> profile coordinates (P, 2) [mm].

    Each frame plane (through q, normal r3) is intersected with the rim polygon ``boundary``
    (M, 3) [mm]; the crossing closest to q is expressed as (x along r1, y along n).
    """
    out = np.zeros((len(index), 2))
    for k, j in enumerate(np.asarray(index)):
        q = frames.positions[j]
        try:
            p = plane_polygon_intersection(boundary, q, frames.tangents[j])
        except ValueError:
            raise ValueError(f"frame {j} (t = {j / frames.count:.4f}): its plane misses the connector rim") from None
        out[k] = [(p - q) @ frames.outward[j], (p - q) @ normal]
    return out


# -- the generic cushion -------------------------------------------------------------------------


def generic_key_profiles(root) -> np.ndarray:
    """The 17 generic key profiles as stored (wall ends not yet on the rim) -> (17, 9) [mm, rad]."""
    data = _as_data(root)
    return np.stack([read_key_cross_section(p) for p in data.key_cross_sections])


def generic_cushion(
    root,
    *,
    thickness: float = DEFAULT_THICKNESS_MM,
    frames: str = "relaxed",
    frame_count: int = GENERIC_FRAME_COUNT,
    device: str = "cpu",
) -> CushionDesign:
    """The generic cushion placed on the connector, not customised (paper code's generic cushion).

    Trajectory = the generic rail, key profiles = the 17 files at :data:`GENERIC_KEY_T`, and each
    key's wall end replaced by the crossing of its frame plane (through q(t_k), spanned by r1 and
    n = +z) with the rotated ``outside_boundary`` polygon, the crossing closest to q(t_k),
    expressed in the frame's profile coordinates [mm] (as the paper code does; it interpolates
    100 such points along u, we keep them at the 17 keys).  Frames: see :func:`frame_tangents`
    (relaxed at ``frame_count`` = 300 frames by default; the relaxation depends on the profiles, so
    the replacement is repeated until the sweep count is stable).

    ``root`` is the data folder or a :class:`MaskdesignData`.
    """
    data = _as_data(root)
    knots, cp = read_rail(data.rail)
    boundary = read_boundary(data.outside_boundary)
    profiles = generic_key_profiles(data)
    design = CushionDesign(
        knots=knots, control_points=cp, key_t=GENERIC_KEY_T.copy(), key_profiles=profiles,
        normal=Z_AXIS, thickness=thickness, name="generic",
    )  # fmt: skip
    if np.abs(GENERIC_KEY_T * frame_count - np.rint(GENERIC_KEY_T * frame_count)).max() > 1e-3:
        raise ValueError(f"generic key parameters are not on a {frame_count}-frame grid; use frame_count = 300")

    def refit(fr: Frames) -> CushionDesign:
        profiles = design.key_profiles.copy()
        ends = rim_points(fr, fr.index(np.rint(GENERIC_KEY_T * frame_count) / frame_count), boundary, design.normal)
        profiles[:, [ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]] = ends
        return design.copy(key_profiles=profiles)

    return _fit_on_own_frames(design, frame_count, frames, refit, device)[0]


def face_push(face, boundary: np.ndarray) -> float:
    """The contact push of the paper code, d / 4 [mm] (the face is translated by +d/4 along z).

    d is the minimum signed distance [mm] from the rim points ``boundary`` (M, 3) to the face.
    ``face``: a :class:`warpmask.face.distance.FaceQuery` or :class:`warpmask.face.mesh.FaceMesh` (distance to the
    triangle surface, as the paper code) or an array of face vertices (V, 3) [mm] (distance to the
    nearest vertex: an upper bound of the surface distance, off by at most about an edge length).
    """
    b = np.asarray(boundary, dtype=np.float64)
    if isinstance(face, FaceMesh):
        face = FaceQuery(face, "cpu")
    if hasattr(face, "signed_distance"):
        phi, _, _ = face.signed_distance(b)
        return float(phi.min()) / 4.0
    v = np.asarray(face, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"face must be a FaceQuery, a FaceMesh or vertices (V, 3) [mm], got shape {v.shape}")
    d = min(float(np.sqrt(((v[None] - b[s : s + 32, None]) ** 2).sum(-1)).min()) for s in range(0, len(b), 32))
    return d / 4.0


# -- the initial custom design (paper Sec. 5.2) --------------------------------------------------


def project_along_z(face_query, points: np.ndarray, *, max_dist: float = 1000.0) -> np.ndarray:
    """Project points (N, 3) [mm] onto the face along the vertical line through each -> (N, 3).

    As the paper code (``LineMeshIntersection``): rays along -z and +z, the nearer hit wins (a
    point in front of the skin goes down onto it, one that dips behind it comes up).  Raises
    ``ValueError`` when a line misses the face (bad mask-face alignment).
    """
    p = np.asarray(points, dtype=np.float64)
    down = face_query.raycast(p, np.broadcast_to(-Z_AXIS, p.shape), max_dist)
    up = face_query.raycast(p, np.broadcast_to(Z_AXIS, p.shape), max_dist)
    if not np.all(down[0] | up[0]):
        miss = np.nonzero(~(down[0] | up[0]))[0]
        raise ValueError(
            f"{miss.size} centre-line points miss the face along z (first: point {miss[0]} at {p[miss[0]]}); "
            "the face is not aligned with the generic mask"
        )
    t_down = np.where(down[0], down[2], np.inf)
    t_up = np.where(up[0], up[2], np.inf)
    out = p.copy()
    out[:, 2] = np.where(t_down <= t_up, p[:, 2] - t_down, p[:, 2] + t_up)
    return out


def centerline_parameters(
    points: np.ndarray, boundaries=CENTERLINE_PIECE_BOUNDARIES, *, parametrization: str = "index"
) -> tuple[np.ndarray, np.ndarray]:
    """Rail parameters (M,) of a closed polyline and the knots (K,) at its piece boundaries.

    ``"index"`` (the paper code): t_i = ((i - s) mod M) / M, with the origin s the middle index of
    the last piece, so that no knot falls on t = 0; ``"chord"``: cumulative chord length from
    point s over the total length.  Returns (t, knots) with the knots sorted (piece order).
    """
    p = np.asarray(points, dtype=np.float64)
    m = len(p)
    b = np.asarray(boundaries, dtype=int)
    s = ((b[-1] + m + b[0] - 1) // 2) % m
    if parametrization == "index":
        t = np.mod(np.arange(m) - s, m) / m
    elif parametrization == "chord":
        seg = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
        order = np.mod(s + np.arange(m), m)
        cum = np.concatenate([[0.0], np.cumsum(seg[order])[:-1]]) / seg.sum()
        t = np.empty(m)
        t[order] = cum
    else:
        raise ValueError(f"parametrization must be 'index' or 'chord', got {parametrization!r}")
    return t, np.sort(t[b])


def custom_key_t(keys: int = 15, frame_count: int = CUSTOM_FRAME_COUNT) -> np.ndarray:
    """Key parameters of the custom design: targets snapped to the first frame k/frame_count at or after.

    ``keys = 15``: the paper code's targets :data:`CUSTOM_KEY_TARGETS_300`; otherwise targets
    spread evenly, (i + 0.5)/keys.  Duplicates after snapping are dropped (as the paper code).
    """
    if keys == len(CUSTOM_KEY_TARGETS_300):
        k = [-(-n * frame_count // 300) for n in CUSTOM_KEY_TARGETS_300]  # ceil, in integers
    elif 3 <= keys <= frame_count:
        k = np.ceil((np.arange(keys) + 0.5) * frame_count / keys - 1e-9).astype(int).tolist()
    else:
        raise ValueError(f"keys must lie in 3..{frame_count}, got {keys}")
    k = np.unique(np.mod(k, frame_count))
    return k / frame_count


def cut_surface(grid: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Cut a periodic surface grid (n_t, n_u, 3) [mm] with a plane -> polyline (n_u, 3) along u.

    Every u-column (a closed loop in t) is crossed with the plane (through ``point``, normal
    ``normal``); the crossing nearest ``point`` is kept, linearly interpolated between rows.
    """
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    f = (grid - point) @ n  # (n_t, n_u)
    g = np.roll(f, -1, axis=0)
    nxt = np.roll(grid, -1, axis=0)
    cross = (f * g < 0.0) | (f == 0.0)
    s = np.where(cross, f / np.where(f == g, 1.0, f - g), 0.0)
    hits = grid + s[..., None] * (nxt - grid)
    dist = np.where(cross, np.linalg.norm(hits - point, axis=2), np.inf)
    j = np.argmin(dist, axis=0)
    if not np.all(np.isfinite(dist[j, np.arange(grid.shape[1])])):
        raise ValueError("the frame plane misses a profile column of the generic surface")
    return hits[j, np.arange(grid.shape[1])]


def _resample(poly: np.ndarray, count: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(u, s, poly[:, c]) for c in range(poly.shape[1])], axis=1)


_FIT_U = np.linspace(0.0, 1.0, 201)
_FREE = [ProfileParam.B0_X, ProfileParam.B0_Y, ProfileParam.THETA, ProfileParam.WALL_LENGTH,
         ProfileParam.FLAP_LENGTH, ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]  # fmt: skip


def _foot_points(params: np.ndarray, data: np.ndarray):
    """Closest curve parameters u, signed normal distances [mm] and unit normals of points (N, 2).

    Nearest of 201 curve samples, then Newton steps on (c(u) - x) . c'(u) = 0 within the half.
    """
    c = profile_points(params, _FIT_U)
    u = _FIT_U[np.argmin(((data[:, None, :] - c[None]) ** 2).sum(2), axis=1)]
    h = 1e-5
    for _ in range(4):
        lo = np.where(u <= 0.5, 0.0, 0.5)
        hi = np.where(u <= 0.5, 0.5, 1.0)
        a, b = np.maximum(u - h, lo), np.minimum(u + h, hi)
        ca, cb, cu = profile_points(params, a), profile_points(params, b), profile_points(params, u)
        d1 = (cb - ca) / (b - a)[:, None]
        d2 = (cb - 2 * cu + ca) / (0.5 * (b - a))[:, None] ** 2
        g = ((cu - data) * d1).sum(1)
        dg = (d1 * d1).sum(1) + ((cu - data) * d2).sum(1)
        u = np.clip(u - g / np.where(dg > 0.0, dg, (d1 * d1).sum(1)), lo, hi)
    a, b = np.maximum(u - h, 0.0), np.minimum(u + h, 1.0)
    tangent = profile_points(params, b) - profile_points(params, a)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return u, ((profile_points(params, u) - data) * normal).sum(1), normal


def _legs_ok(prm: np.ndarray) -> bool:
    """Whether both tangent legs are positive and at most MAX_LEG_RATIO of their chords: near
    the chord the Bezier's middle control point reaches its end, the curve stalls there (its
    samples bunch up and the shell's end tets degenerate), and beyond it doubles back."""
    b0 = prm[[ProfileParam.B0_X, ProfileParam.B0_Y]]
    wall = np.linalg.norm(prm[[ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]] - b0)
    flap = np.linalg.norm(prm[[ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]] - b0)
    return bool(
        0.0 < prm[ProfileParam.WALL_LENGTH] < MAX_LEG_RATIO * wall
        and 0.0 < prm[ProfileParam.FLAP_LENGTH] < MAX_LEG_RATIO * flap
    )


def fit_profile(
    polyline: np.ndarray, wall_end: np.ndarray, initial: np.ndarray, *, iterations: int = 30, end_weight: float = 3.0
) -> tuple[np.ndarray, float, float]:
    """Least-squares fit of our two-quadratic profile to a 2-D polyline [mm] ordered wall -> flap.

    The wall end is fixed at ``wall_end`` (2,) [mm]; b0, theta, l_wall, l_flap and the flap end
    are fitted (Levenberg-Marquardt on the orthogonal point-to-curve distances of the polyline
    resampled at equal arc length, plus ``end_weight`` times the flap-end mismatch to the
    polyline's last point; each tangent leg kept shorter than its chord).  Returns (params (9,), rms distance [mm], max
    distance [mm]).
    """
    data = _resample(np.asarray(polyline, dtype=np.float64), 200)
    p = np.asarray(initial, dtype=np.float64).copy()
    p[[ProfileParam.WALL_END_X, ProfileParam.WALL_END_Y]] = wall_end
    end = data[-1]

    def residuals(prm, u=None, normal=None):
        if u is None:
            u, r, normal = _foot_points(prm, data)
        else:
            r = ((profile_points(prm, u) - data) * normal).sum(1)
        e = end_weight * (profile_points(prm, np.array([1.0]))[0] - end)
        return np.concatenate([r, e]), u, normal

    r, u, normal = residuals(p)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iterations):
        jac = np.empty((r.size, len(_FREE)))
        for k, col in enumerate(_FREE):
            h = 1e-6 if col == ProfileParam.THETA else 1e-5
            pp = p.copy()
            pp[col] += h
            jac[:, k] = (residuals(pp, u, normal)[0] - r) / h
        jtj, jtr = jac.T @ jac, jac.T @ r
        improved = False
        for _ in range(10):
            step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jtr)
            trial = p.copy()
            trial[_FREE] += step
            if _legs_ok(trial):
                rt, ut, nt = residuals(trial)
                if float(rt @ rt) < cost:
                    p, r, u, normal, cost = trial, rt, ut, nt, float(rt @ rt)
                    lam = max(lam / 3.0, 1e-9)
                    improved = True
                    break
            lam *= 10.0
        if not improved or np.abs(step).max() < 1e-8:
            break
    _, dist, _ = _foot_points(p, data)
    return p, float(np.sqrt(np.mean(dist**2))), float(np.abs(dist).max())


@dataclass
class InitialCustomFit:
    """Result of :func:`fit_initial_custom`, with the fit errors [mm]."""

    design: CushionDesign
    projected_centerline: np.ndarray  # (M, 3) [mm], the centre line on the face
    centerline_t: np.ndarray  # (M,) rail parameter of each projected point
    rail_rms: float  # RMS distance of the projected points to the fitted rail at their t [mm]
    rail_max: float
    key_rms: np.ndarray  # (P,) RMS orthogonal distance of each fitted key profile to its cut [mm]
    key_max: np.ndarray  # (P,)
    joint_offset: np.ndarray  # (P, 2) fitted b0 before anchoring on the rail [mm]
    cuts: list = field(default_factory=list)  # (P,) cut polylines in profile coordinates (n, 2) [mm]
    sweeps: int = 0  # relaxation sweeps of the frames used (n_t = CUSTOM_FRAME_COUNT)


def fit_initial_custom(
    root,
    face_query,
    *,
    keys: int = 15,
    thickness: float = DEFAULT_THICKNESS_MM,
    parametrization: str = "index",
    anchor: str = "rail",
    frames: str = "relaxed",
    frame_count: int = CUSTOM_FRAME_COUNT,
    generic: CushionDesign | None = None,
    surface: np.ndarray | None = None,
    device: str = "cpu",
) -> InitialCustomFit:
    """The paper's Sec. 5.2 initialisation for a face, with its fit errors (see :func:`initial_custom_design`).

    ``surface``: a cushion surface grid (n_t, n_u, 3) [mm], periodic in t, each profile ordered
    from the connector rim to the flap edge with the ridge in the middle column, to cut the key
    profiles from instead of the generic cushion (e.g. the paper's shipped result,
    :func:`read_reference_surface` with its profile axis reversed).
    """
    if anchor not in ("rail", "cut"):
        raise ValueError(f"anchor must be 'rail' or 'cut', got {anchor!r}")
    data = _as_data(root)
    generic = generic_cushion(data, thickness=thickness, device=device) if generic is None else generic
    boundary = read_boundary(data.outside_boundary)
    # 1. Rail: the centre line projected on the face along z, least-squares periodic cubic fit.
    line = project_along_z(face_query, read_centerline(data.centerline))
    t, tau = centerline_parameters(line, parametrization=parametrization)
    knots = PeriodicKnots(tau)
    cp = knots.fit(t, line)
    err = np.linalg.norm(knots.evaluate(cp, t) - line, axis=1)
    # 2. Dense generic surface (its own frames at GENERIC_FRAME_COUNT, contact layer h = 0).
    if surface is None:
        gres = ShellResolution(n_u=101, n_t=GENERIC_FRAME_COUNT, n_h=2)
        gsurf = SweptSurface.for_design(generic, gres, device)
        gsweeps = shell_sweeps(generic, GENERIC_FRAME_COUNT, device) if frames == "relaxed" else 0
        gcp, gkp = gsurf.design_arrays([generic])
        grid = gsurf.evaluate(gcp, gkp, np.array([gsweeps])).nodes.numpy()[0][: gres.n_t * gres.n_u]
        grid = grid.astype(np.float64).reshape(gres.n_t, gres.n_u, 3)
    else:
        grid = np.asarray(surface, dtype=np.float64)
    ridge = grid.shape[1] // 2
    # 3. Key profiles on the new rail's frames (the frames depend on the profiles: iterate).
    key_t = custom_key_t(keys, frame_count)
    nearest = np.argmin(np.abs(((key_t[:, None] - generic.key_t[None, :]) + 0.5) % 1.0 - 0.5), axis=1)
    face_name = getattr(getattr(face_query, "face", None), "name", "face")
    start = CushionDesign(
        knots=knots, control_points=cp, key_t=key_t, key_profiles=generic.key_profiles[nearest],
        normal=Z_AXIS, thickness=thickness, name=f"initial_custom:{face_name}",
    )  # fmt: skip
    stats: dict[int, tuple] = {}

    def refit(fr: Frames) -> CushionDesign:
        index = fr.index(key_t)
        ends = rim_points(fr, index, boundary, Z_AXIS)
        profiles, rms, mx, joint, cuts = [], [], [], [], []
        for k, j in enumerate(index):
            q, r1 = fr.positions[j], fr.outward[j]
            cut3 = cut_surface(grid, q, fr.tangents[j])
            cut = np.stack([(cut3 - q) @ r1, (cut3 - q) @ Z_AXIS], axis=1)
            guess = generic.key_profiles[nearest[k]].copy()
            guess[[ProfileParam.B0_X, ProfileParam.B0_Y]] = cut[ridge]
            guess[[ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]] = cut[-1]
            prm, e_rms, e_max = fit_profile(cut, ends[k], guess)
            b0 = prm[[ProfileParam.B0_X, ProfileParam.B0_Y]].copy()
            if anchor == "rail":
                # As the paper code: move the joint onto the rail, the wall end stays on the rim.
                prm[[ProfileParam.B0_X, ProfileParam.B0_Y]] = 0.0
                prm[[ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]] -= b0
            profiles.append(prm)
            rms.append(e_rms)
            mx.append(e_max)
            joint.append(b0)
            cuts.append(cut)
        out = start.copy(key_profiles=np.array(profiles))
        stats[id(out)] = (np.array(rms), np.array(mx), np.array(joint), cuts)
        return out

    design, fr = _fit_on_own_frames(start, frame_count, frames, refit, device)
    rms, mx, joint, cuts = stats[id(design)]
    return InitialCustomFit(
        design=design,
        projected_centerline=line,
        centerline_t=t,
        rail_rms=float(np.sqrt(np.mean(err**2))),
        rail_max=float(err.max()),
        key_rms=rms,
        key_max=mx,
        joint_offset=joint,
        cuts=cuts,
        sweeps=fr.sweeps,
    )


def initial_custom_design(
    root, face_query, *, keys: int = 15, thickness: float = DEFAULT_THICKNESS_MM, **options
) -> CushionDesign:
    """The paper's Sec. 5.2 initial cushion for a face (rail on the face, key profiles from the generic).

    1. The generic centre line is projected on the face along z (:func:`project_along_z`) and a
       periodic cubic B-spline with 20 pieces, knots at :data:`CENTERLINE_PIECE_BOUNDARIES`, is
       fitted by least squares, parametrised by index (t_i = (i - s)/M, as the paper code; the
       same knots as the generic rail).  The Nelder-Mead rail adjustment is skipped.
    2. ``keys`` key profiles at the paper's targets snapped to the 50 relaxed frames
       (:func:`custom_key_t`), each fitted (:func:`fit_profile`) to the cut of the generic cushion
       surface by the new frame plane, with the wall end fixed on the connector rim.  With
       ``anchor="rail"`` (default, the paper code) the fitted joint b0 is then moved onto the rail
       (b0 = 0, flap end moved with it, wall end kept), so the rail lies on the cushion surface;
       ``anchor="cut"`` keeps the fitted b0.

    ``face_query`` is a :class:`warpmask.face.distance.FaceQuery` of the unpushed face.  Options
    (``parametrization``, ``anchor``, ``frames``, ``frame_count``, ``generic``, ``device``) as in
    :func:`fit_initial_custom`, which also returns the fit errors.
    """
    return fit_initial_custom(root, face_query, keys=keys, thickness=thickness, **options).design
