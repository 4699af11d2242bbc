"""manifold3d solids of the mould, in millimetres: loading the optional package, meshes in and out,
sweeps (Minkowski sums with a needle), the watertight-STL test and the small solids the pieces are
cut with.  Every module of :mod:`warpmask.mould` builds its solids through here."""

from __future__ import annotations

import numpy as np
import trimesh

#: Radius [mm] of the octahedron every sweep is dragged with (a Minkowski sum needs a solid):
#: the cavity is the cushion grown by at most this, below a printer's resolution.  Finer (0.01 mm
#: and less) leaves features that merge into non-manifold edges once an STL rounds them to float32.
SWEEP_RADIUS_MM = 0.025
SWEEP_SOLID = SWEEP_RADIUS_MM * np.vstack([np.eye(3), -np.eye(3)])
#: Simplification tolerances [mm] tried, finest first, until a piece's mesh stays manifold once
#: an STL rounds it to float32 (booleans can leave vertices a few nanometres apart).
PRINT_TOLERANCES_MM = (0.0, 1e-4, 1e-3, 1e-2)
CHANNEL_SEGMENTS = 32


class MouldError(ValueError):
    """The cushion cannot be cast in this mould (not a height field where the core forms it), or
    the mould settings do not fit the cushion."""


def manifold3d():
    """The manifold3d module (an optional extra), or a :class:`MouldError` naming the install."""
    try:
        import manifold3d
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise MouldError('the mould needs manifold3d; install it with `pip install "warpmask[mould]"`') from None
    return manifold3d


def manifold_of(vertices: np.ndarray, triangles: np.ndarray):
    """A manifold3d solid from a closed, outward-wound triangle mesh [mm]."""
    m3d = manifold3d()
    solid = m3d.Manifold(
        m3d.Mesh64(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(triangles, dtype=np.uint64))
    )
    if solid.status() != m3d.Error.NoError or solid.is_empty():
        raise MouldError(f"the cushion shell is not a valid closed solid ({solid.status()})")
    return solid


def mesh_of(solid) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) float64 [mm] and triangles (T, 3) int64 of a manifold3d solid."""
    mesh = solid.to_mesh64()
    return np.asarray(mesh.vert_properties)[:, :3].astype(np.float64), np.asarray(mesh.tri_verts).astype(np.int64)


def _needle(m3d, direction: np.ndarray, length: float, half_width: float):
    """A thin prism from the origin along ``direction`` x ``length``; cross-section: a square of
    ``half_width`` for a clearance sweep, the :data:`SWEEP_RADIUS_MM` octahedron otherwise."""
    if half_width > 0.0:
        a, r = max(half_width, SWEEP_RADIUS_MM), SWEEP_RADIUS_MM
        base = np.array([[sx * a, sy * a, sz * r] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    else:
        base = SWEEP_SOLID
    return m3d.Manifold.hull_points(np.vstack([base, base + length * np.asarray(direction, dtype=np.float64)]))


def sweep(solid, direction, length: float, *, half_width: float = 0.0):
    """``solid`` dragged along ``direction`` by ``length`` [mm] (its Minkowski sum with a needle):
    every point some point of ``solid`` passes through."""
    return solid.minkowski_sum(_needle(manifold3d(), direction, length, half_width))


def welds_watertight(solid) -> bool:
    """Whether ``solid``'s mesh is closed and consistently wound as a slicer reads its STL
    (float32 coordinates, coincident vertices welded)."""
    vertices, triangles = mesh_of(solid)
    mesh = trimesh.Trimesh(vertices.astype(np.float32), triangles)
    return bool(mesh.is_watertight and mesh.is_winding_consistent)


def printable(solid):
    """``solid`` simplified by the finest of :data:`PRINT_TOLERANCES_MM` that keeps it watertight
    as an STL (the surface moves by less than that tolerance); the coarsest if none does (the
    checks then report it)."""
    for tolerance in PRINT_TOLERANCES_MM:
        candidate = solid.simplify(tolerance) if tolerance else solid
        if welds_watertight(candidate):
            return candidate
    return candidate


def cylinder(m3d, start: np.ndarray, height: float, radius: float):
    # The segment count is passed by position: manifold3d 3.x names it ``circular_segments``,
    # 4.x ``quality`` (an int is a segment count in both).
    return m3d.Manifold.cylinder(height, radius, radius, CHANNEL_SEGMENTS).translate(tuple(start))


def drop_slivers(solid, min_volume: float):
    """The components of ``solid`` of at least ``min_volume`` [mm^3], and the volume dropped."""
    m3d = manifold3d()
    parts = solid.decompose()
    kept = [p for p in parts if p.volume() >= min_volume]
    dropped = max(0.0, float(sum(p.volume() for p in parts if p.volume() < min_volume)))
    # A union of the disjoint components (manifold3d 4 dropped ``Manifold.compose``).
    return (m3d.Manifold.batch_boolean(kept, m3d.OpType.Add) if kept else m3d.Manifold()), dropped
