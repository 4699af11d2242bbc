"""Face input: load and validate a face scan (host side, NumPy).

A face is an open triangle surface in millimetres with +Y up, +Z out of the face and +X toward the
subject's left; triangles wind counter-clockwise seen from outside the head, so their normals point
out of the skin.  :func:`load_face` reads OBJ, PLY or STL; :func:`face_from_arrays` takes arrays.
Both validate the input and raise :class:`FaceInputError` with the file name and the fix.

Degenerate triangles (zero area, or slivers thinner than ``DEGENERATE_RATIO`` of their size) have no
normal and no closest point; Warp's BVH queries skip them silently.  The loaders drop them when they
are at most ``MAX_DEGENERATE_FRACTION`` of the triangles *and* dropping them opens no crack (no
interior edge becomes a boundary edge), warning with :class:`FaceInputWarning`.  More of them, or
degenerate triangles inside the surface whose removal would open cracks, are an error: a crack would
read as open rim (no contact) in the middle of the skin.

Its device view, a :class:`warpmask.face.distance.FaceQuery`, holds the ``wp.Mesh`` of the skin
plus the rim flags and pseudo-normals its signed distance needs.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh

SUPPORTED_SUFFIXES = (".obj", ".ply", ".stl")
"""File types :func:`load_face` reads."""

DEGENERATE_RATIO = 1.0e-5
"""A triangle is degenerate when ``|e0 x e1| / (|e0|^2 + |e1|^2 + |e2|^2)`` is below this.

An equilateral triangle has 0.29; Warp skips triangles below 1e-6 in its closest-point queries.
"""

MAX_DEGENERATE_FRACTION = 0.01
"""At most this fraction of degenerate triangles is dropped (with a warning); more is an error."""

FACE_DIAGONAL_MM = (80.0, 800.0)
"""Plausible bounding-box diagonal of a face scan [mm] (a face front is ~250 mm, a head ~450 mm)."""

ARRAYS_NAME = "<arrays>"
"""Name used in messages for faces built from arrays."""


class FaceInputError(ValueError):
    """Invalid face input; the message names the file (or ``<arrays>``) and says the fix."""


class FaceInputWarning(UserWarning):
    """Face input was repaired (degenerate triangles dropped); the message names the file."""


@dataclass(frozen=True, eq=False)
class Rim:
    """One boundary loop of a scan (:attr:`FaceMesh.rims`): its ``vertices`` (indices), its
    ``length`` [mm] and ``extent`` [mm] (twice the largest distance of its vertices from their
    mean: a hole's diameter)."""

    vertices: np.ndarray
    length: float
    extent: float


@dataclass(kw_only=True, eq=False)
class FaceMesh:
    """Triangle surface of a face, in millimetres.

    Parameters
    ----------
    vertices
        Vertex positions [mm], shape (V, 3), float64.
    triangles
        Vertex indices of the triangles, shape (T, 3), int32, counter-clockwise seen from outside.
    name
        Short name for messages (the file stem, or a label).
    source
        File the face was read from, or ``None``.
    scale
        The factor that took the file's coordinates to millimetres (1 for a file in mm).
    unit_note
        Where the scale was found from the scan's size (no ``scale`` given), the one-line note
        saying so; ``None`` where the file was in millimetres or the scale was given.
    rotation, orientation_note
        Where the scan was turned into the head frame (:func:`warpmask.face.orientation.orient_face`):
        the rotation R (3, 3) applied to the file's coordinates (after the scale) and the note
        saying so; ``None`` where the file's frame was kept.
    landmark_note
        Where the landmarks were read from a smoothed copy of the scan (the scan itself too noisy
        for them, :func:`warpmask.commands.placement.place_scene`), the note saying so.
    surface_note
        Where the scan was too rough to press a cushion on (its :attr:`roughness`: measurement
        noise) and a smoothed copy of it is the contact surface, the note saying so.

    Use :func:`load_face` or :func:`face_from_arrays` to get a validated mesh; the constructor
    only converts types.  Derived topology (boundary edges, rim flags, pseudo-normals) is cached:
    do not modify the arrays in place, build a new mesh (e.g. :meth:`translated`).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    name: str
    source: Path | None = None
    scale: float = 1.0
    unit_note: str | None = None
    rotation: np.ndarray | None = None
    orientation_note: str | None = None
    landmark_note: str | None = None
    surface_note: str | None = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int32)

    # -- geometry ---------------------------------------------------------------------------
    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounding box [mm], shape (2, 3): ``[min, max]``."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal [mm]."""
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    @cached_property
    def face_normals(self) -> np.ndarray:
        """Unit triangle normals (right-hand rule), shape (T, 3)."""
        return _unit(_triangle_cross(self.vertices, self.triangles))

    @cached_property
    def edge_lengths(self) -> np.ndarray:
        """Length of edge e of each triangle [mm], shape (T, 3) (edge order as in the rim flags)."""
        v = self.vertices[self.triangles]
        return np.linalg.norm(v[:, [1, 2, 0]] - v, axis=2)

    @cached_property
    def roughness(self) -> float:
        """The median distance [mm] of an interior vertex from the mean of its neighbours, along its
        normal: about the measurement noise of a scan (a clean ICT-FaceKit or NIOSH face 0.11,
        with 0.5 mm of Gaussian noise 0.5, with 1 mm 1.1), plus a curvature term that grows with
        the square of the edge length (0.77 on MediaPipe's 7.7 mm edges)."""
        t = self.triangles
        edges = np.unique(np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1), axis=0)
        total = np.zeros_like(self.vertices)
        count = np.zeros(len(self.vertices))
        for a, b in ((0, 1), (1, 0)):
            np.add.at(total, edges[:, a], self.vertices[edges[:, b]])
            np.add.at(count, edges[:, a], 1.0)
        interior = ~self.boundary_vertices & (count > 0)
        if not interior.any():
            return 0.0
        offset = total[interior] / count[interior, None] - self.vertices[interior]
        return float(np.median(np.abs(np.einsum("ij,ij->i", offset, self.vertex_pseudo_normals[interior]))))

    # -- topology ---------------------------------------------------------------------------
    @cached_property
    def _rim(self) -> tuple[np.ndarray, np.ndarray]:
        return _boundary_edges(self.triangles)

    @property
    def boundary_edges(self) -> np.ndarray:
        """Edges used by one triangle only, shape (B, 2), as ordered in their triangle."""
        return self._rim[0]

    @property
    def rim_flags(self) -> np.ndarray:
        """Per-triangle rim bits, shape (T,), int32.

        Bit ``e`` is set when edge ``e`` of the triangle (0 = (v0, v1), 1 = (v1, v2),
        2 = (v2, v0)) is a boundary edge.
        """
        return self._rim[1]

    @property
    def notes(self) -> list:
        """The one-line notes on how the scan was read where not as given: its units, its
        orientation, its landmarks and its surface, in that order (those it has)."""
        return [n for n in (self.unit_note, self.orientation_note, self.landmark_note, self.surface_note) if n]

    @cached_property
    def rims(self) -> list:
        """The scan's boundary loops (:class:`Rim`), longest first: the first is its outer edge
        (of its largest piece), the others are holes (an eye or mouth left open, a patch the
        scanner missed) or the edges of other pieces."""
        edges = self.boundary_edges
        if not len(edges):
            return []
        label = np.arange(len(self.vertices))
        while True:  # connected pieces of the boundary: propagate the least label along its edges
            low = np.minimum(label[edges[:, 0]], label[edges[:, 1]])
            changed = (label[edges[:, 0]] != low) | (label[edges[:, 1]] != low)
            if not changed.any():
                break
            np.minimum.at(label, edges[:, 0], low)
            np.minimum.at(label, edges[:, 1], low)
            label = label[label]
        lengths = np.linalg.norm(self.vertices[edges[:, 0]] - self.vertices[edges[:, 1]], axis=1)
        rims = []
        for root in np.unique(label[edges[:, 0]]):
            on = label[edges[:, 0]] == root
            index = np.unique(edges[on])
            p = self.vertices[index]
            extent = float(np.max(np.linalg.norm(p - p.mean(axis=0), axis=1))) * 2.0
            rims.append(Rim(vertices=index, length=float(lengths[on].sum()), extent=extent))
        return sorted(rims, key=lambda r: -r.length)

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        """Boundary-vertex flags, shape (V,), bool: True for a vertex on a boundary edge."""
        flags = np.zeros(len(self.vertices), dtype=bool)
        flags[self.boundary_edges.ravel()] = True
        return flags

    @cached_property
    def vertex_pseudo_normals(self) -> np.ndarray:
        """Angle-weighted vertex pseudo-normals (unit), shape (V, 3)."""
        v = self.vertices[self.triangles]
        n = self.face_normals
        out = np.zeros_like(self.vertices)
        for k in range(3):
            a = _unit(v[:, (k + 1) % 3] - v[:, k])
            b = _unit(v[:, (k + 2) % 3] - v[:, k])
            angle = np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0))
            np.add.at(out, self.triangles[:, k], angle[:, None] * n)
        return _unit(out)

    @cached_property
    def edge_pseudo_normals(self) -> np.ndarray:
        """Pseudo-normal of edge e of each triangle (unit), shape (T, 3, 3).

        The normalised sum of the unit normals of all triangles using the edge (the triangle's
        own normal on a boundary edge).
        """
        t = self.triangles
        nt = len(t)
        edges = np.stack([t, np.roll(t, -1, axis=1)], axis=2).reshape(-1, 2)
        key = np.sort(edges, axis=1)
        _, inverse = np.unique(key, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        summed = np.zeros((inverse.max() + 1, 3))
        np.add.at(summed, inverse, np.repeat(self.face_normals, 3, axis=0))
        return _unit(summed[inverse]).reshape(nt, 3, 3)

    # -- transforms -------------------------------------------------------------------------
    def translated(self, offset) -> FaceMesh:
        """Copy moved by ``offset`` [mm], shape (3,)."""
        offset = np.asarray(offset, dtype=np.float64).reshape(3)
        return replace(self, vertices=self.vertices + offset, triangles=self.triangles.copy())

    def scaled(self, s: float) -> FaceMesh:
        """Copy scaled by ``s`` about the origin (e.g. ``1000`` for a mesh in metres)."""
        return replace(
            self, vertices=self.vertices * float(s), triangles=self.triangles.copy(), scale=self.scale * float(s)
        )

    # -- device -----------------------------------------------------------------------------


def load_face(path: str | Path, *, scale: float | None = None) -> FaceMesh:
    """Load and validate a face surface from an OBJ, PLY or STL file.

    Parameters
    ----------
    path
        File to read; its vertex order is kept (``trimesh.load(..., process=False)``).
    scale
        Factor applied to the vertices before validation, to convert to millimetres (1000 for a
        file in metres, 10 for centimetres, 25.4 for inches); ``None``: found from the scan's size
        (:func:`unit_scale`: millimetres, centimetres or metres), with a ``unit_note``.

    Raises
    ------
    FaceInputError
        Missing, unreadable, empty or non-triangle file, non-finite vertices, bad indices,
        too many degenerate triangles, or a size that is not a face in millimetres (or, without
        a ``scale``, in any unit it can tell).
    """
    path = Path(path)
    label = str(path)
    if not path.is_file():
        raise FaceInputError(f"{label}: file not found; check the path (and ${{WARPMASK_DATA}} in the scene)")
    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise FaceInputError(f"{label}: unsupported file type {path.suffix!r}; convert the scan to OBJ, PLY or STL")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for malformed files
        raise FaceInputError(
            f"{label}: cannot be read as a triangle mesh ({type(exc).__name__}: {exc}); "
            "re-export it as binary PLY or OBJ"
        ) from exc
    vertices = getattr(mesh, "vertices", None)
    faces = getattr(mesh, "faces", None)
    if vertices is None or faces is None:
        raise FaceInputError(f"{label}: holds no triangle mesh; export the scan surface as a mesh")
    return _validated(np.asarray(vertices), np.asarray(faces), name=path.stem, source=path, label=label, scale=scale)


def face_from_arrays(vertices, triangles, *, name: str, scale: float | None = 1.0) -> FaceMesh:
    """Validate arrays as a face surface (same checks as :func:`load_face`).

    Parameters
    ----------
    vertices
        Vertex positions [mm], shape (V, 3).
    triangles
        Triangle vertex indices, shape (T, 3), counter-clockwise seen from outside.
    name
        Name of the face (messages say ``<arrays>``).
    scale
        Factor applied to the vertices before validation; ``None``: found from their size, as
        :func:`load_face` does.
    """
    return _validated(
        np.asarray(vertices), np.asarray(triangles), name=name, source=None, label=ARRAYS_NAME, scale=scale
    )


def _validated(
    vertices: np.ndarray, triangles: np.ndarray, *, name: str, source: Path | None, label: str, scale: float | None
) -> FaceMesh:
    if scale is not None and (not np.isfinite(scale) or scale <= 0.0):
        raise FaceInputError(f"{label}: scale must be a positive number, got {scale!r}")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.issubdtype(vertices.dtype, np.number):
        raise FaceInputError(f"{label}: vertices must be numbers of shape (V, 3), got shape {vertices.shape}")
    if triangles.size == 0 and triangles.ndim != 2:
        triangles = triangles.reshape(0, 3)
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise FaceInputError(
            f"{label}: faces must be triangles, shape (T, 3), got shape {triangles.shape}; triangulate the mesh"
        )
    if len(vertices) == 0 or len(triangles) == 0:
        raise FaceInputError(
            f"{label}: empty mesh ({len(vertices)} vertices, {len(triangles)} triangles); "
            "export the scan surface with its faces"
        )
    if not np.issubdtype(triangles.dtype, np.integer):
        raise FaceInputError(f"{label}: triangle indices must be integers, got {triangles.dtype}")
    vertices = vertices.astype(np.float64)
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise FaceInputError(
            f"{label}: {int(bad.sum())} vertices are NaN or infinite (first: vertex {int(np.argmax(bad))}); "
            "remove or repair them in the scan"
        )
    note = None
    if scale is None:
        scale, note = unit_scale(vertices, label)
    vertices = vertices * float(scale)
    lo, hi = int(triangles.min()), int(triangles.max())
    if lo < 0 or hi >= len(vertices):
        raise FaceInputError(
            f"{label}: triangle indices must lie in [0, {len(vertices) - 1}], found {lo}..{hi}; "
            "the faces do not match the vertices (re-export the mesh)"
        )
    triangles = triangles.astype(np.int32)
    _check_size(vertices, label)
    triangles = _drop_degenerate(vertices, triangles, label)
    return FaceMesh(vertices=vertices, triangles=triangles, name=name, source=source, scale=scale, unit_note=note)


# Sizes [mm] a face or head scan spans (bounding-box diagonal) in the units a scan can tell by
# its size.  Below 15 a centimetre scan could as well be in inches (a 25 cm face is 10 in): say so.
UNIT_DIAGONALS = (("millimetres", 1.0, 80.0, 800.0), ("centimetres", 10.0, 15.0, 80.0), ("metres", 1000.0, 0.08, 0.8))


def unit_scale(vertices: np.ndarray, label: str) -> tuple[float, str | None]:
    """The factor to millimetres of a scan from its size, and the note that says so (None for a
    scan already in millimetres); :class:`FaceInputError` where the size tells no unit."""
    diag = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    for unit, factor, lo, hi in UNIT_DIAGONALS:
        if lo <= diag <= hi:
            if factor == 1.0:
                return 1.0, None
            return factor, (
                f"{label}: a bounding-box diagonal of {diag:.4g} says the scan is in {unit}: scaled by {factor:g} "
                f"to millimetres (set [face] scale to say otherwise)"
            )
    if 8.0 <= diag < 15.0:
        raise FaceInputError(
            f"{label}: bounding-box diagonal is {diag:.4g}: a face in centimetres or in inches? "
            "set [face] scale = 10 or 25.4"
        )
    lo, hi = FACE_DIAGONAL_MM
    raise FaceInputError(
        f"{label}: bounding-box diagonal is {diag:.4g}, which is a face ({lo:g}-{hi:g} mm) in no unit: "
        "check that it is a face scan, or set [face] scale to its factor to millimetres"
    )


def _check_size(vertices: np.ndarray, label: str) -> None:
    diag = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    lo, hi = FACE_DIAGONAL_MM
    if lo <= diag <= hi:
        return
    what = f"{label}: bounding-box diagonal is {diag:.4g} mm, a face is {lo:g}-{hi:g} mm"
    if lo / 1000.0 <= diag <= hi / 1000.0:
        raise FaceInputError(f"{what}; it looks like metres: scale by 1000 (scale = 1000 in the scene)")
    if lo / 10.0 <= diag <= hi / 10.0:
        raise FaceInputError(
            f"{what}; it looks like centimetres: scale by 10 (scale = 10 in the scene; 25.4 if it is inches)"
        )
    raise FaceInputError(f"{what}; give the scan in millimetres (set scale in the scene) or check that it is a face")


def _drop_degenerate(vertices: np.ndarray, triangles: np.ndarray, label: str) -> np.ndarray:
    cross = np.linalg.norm(_triangle_cross(vertices, triangles), axis=1)
    v = vertices[triangles]
    size_sq = (np.diff(v[:, [0, 1, 2, 0]], axis=1) ** 2).sum(axis=(1, 2))
    degenerate = cross <= DEGENERATE_RATIO * size_sq
    count = int(degenerate.sum())
    if count == 0:
        return triangles
    total = len(triangles)
    first = int(np.argmax(degenerate))
    what = (
        f"{label}: {count} of {total} triangles ({100.0 * count / total:.3g} %) are degenerate "
        f"(zero area or sliver; first: triangle {first})"
    )
    if count > MAX_DEGENERATE_FRACTION * total:
        raise FaceInputError(
            f"{what}, more than {100 * MAX_DEGENERATE_FRACTION:g} %; merge duplicate vertices and remesh the scan"
        )
    kept = triangles[~degenerate]
    cracks = _open_edges(kept) - _open_edges(triangles)
    if cracks:
        raise FaceInputError(
            f"{what}; dropping them would open {len(cracks)} cracks in the surface (first at vertex "
            f"{min(cracks)[0]}); merge duplicate vertices (trimesh: mesh.merge_vertices()) or remesh the scan"
        )
    warnings.warn(f"{what}; dropped them", FaceInputWarning, stacklevel=3)
    return kept


# -- helpers -----------------------------------------------------------------------------------
def _triangle_cross(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    v = vertices[triangles]
    return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def _unit(a: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a / np.where(n > 0.0, n, 1.0)


def _boundary_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundary edges (B, 2) and per-triangle rim bits (T,) of a triangle list."""
    t = np.asarray(triangles)
    edges = np.stack([t, np.roll(t, -1, axis=1)], axis=2).reshape(-1, 2)
    _, inverse, counts = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True, return_counts=True)
    on_rim = (counts[inverse.ravel()] == 1).reshape(-1, 3)
    bits = (on_rim * np.array([1, 2, 4])).sum(axis=1).astype(np.int32)
    return edges[on_rim.ravel()], bits


def _open_edges(triangles: np.ndarray) -> set[tuple[int, int]]:
    """Edges (i < j) where the oriented triangles do not cancel: boundary of the surface as a chain.

    A triangle with a repeated vertex (i, i, j) runs along (i, j) both ways and adds nothing, so
    dropping it opens nothing; a zero-area sliver with three distinct vertices closes its edges.
    """
    edges = np.stack([triangles, np.roll(triangles, -1, axis=1)], axis=2).reshape(-1, 2)
    sign = np.sign(edges[:, 1] - edges[:, 0])
    keys, inverse = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
    net = np.zeros(len(keys), dtype=np.int64)
    np.add.at(net, inverse.ravel(), sign)
    return {(int(i), int(j)) for i, j in keys[net != 0]}
