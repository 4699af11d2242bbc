"""Checks of a built mould (:mod:`warpmask.mould.build`), each independent of how the pieces were cut.

* every piece is a watertight, consistently wound solid of positive volume (trimesh on the
  piece's own mesh), with its genus and number of components;
* volume balance: block = cavity + pieces + the void left on purpose (channels, clearance gaps,
  rib sleeves, built apart from the pieces) + dropped slivers, to :data:`BALANCE_TOLERANCE` of
  the block's volume; the cavity is the cushion grown by ``SWEEP_RADIUS_MM`` (its extra volume
  reported); no two pieces overlap (their intersection's volume below
  :data:`OVERLAP_TOLERANCE` of the block's);
* release, per piece, in the order the pieces come off: rays cast from every leading triangle of
  the piece along its release direction against the cushion and the pieces still in place, and
  from every triangle of those that faces the piece back against it (Warp ray casts): the area
  that would run into something (both ways); and the undercut volume, the piece's volume inside the cushion's
  sweep against that direction.  ``clean``: an undercut volume within boolean noise (at most
  :data:`UNDERCUT_DEPTH_TOLERANCE_MM` deep over the piece's surface) and a blocked area below
  :data:`BLOCKED_AREA_TOLERANCE_MM2` (facets of the booleans below a printer's resolution);
  ``flex``: an undercut whose mean depth (volume / blocked area, or / leading area where no ray
  is blocked) the silicone may flex over (``MouldSettings.max_flex``); ``blocked``: deeper;
* before any piece is cut, :func:`check_height_field`: the flap's face side, which the rigid
  core forms, must be seen from -n (a height field along n), else :class:`MouldError`.

Units: mm, mm^2, mm^3.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from itertools import combinations

import numpy as np
import trimesh
import warp as wp

from warpmask.face.distance import mesh_raycast
from warpmask.mould.model import Mould, MouldPiece
from warpmask.mould.solids import MouldError, manifold3d, sweep, welds_watertight

BALANCE_TOLERANCE = 1e-4
OVERLAP_TOLERANCE = 1e-6
#: An undercut volume no deeper than this [mm] spread over the piece's surface is boolean noise.
#: The noise comes from the surfaces a piece shares with the cushion, so it scales with the
#: piece's area, not the block's volume: manifold3d 3.5 leaves 0.96 mm^3 (1.7e-4 mm deep) on
#: the default design's plug where 4.0 leaves none, both with no ray blocked.
UNDERCUT_DEPTH_TOLERANCE_MM = 1e-3
#: A blocked area below this [mm^2] is facets of the booleans below a printer's resolution.
BLOCKED_AREA_TOLERANCE_MM2 = 1.0
#: Offset of ray origins off a surface [mm] (the ray casts are float32).
RAY_OFFSET_MM = 0.02


class Release(Enum):
    CLEAN = "clean"
    FLEX = "flex"
    BLOCKED = "blocked"


@dataclass(kw_only=True)
class ReleaseCheck:
    """Release of one piece along ``direction`` (unit, head frame) past the cushion and the pieces
    named in ``obstacles``: ``samples`` leading triangles tested, ``blocked`` of them run into
    something, over ``blocked_area`` of ``area`` [mm^2]; ``met_area`` [mm^2]: the area of the
    cushion's and the obstacles' triangles the piece runs into (rays cast back from them);
    ``undercut_volume`` [mm^3] against the cushion; ``mean_depth`` [mm] = undercut volume /
    blocked area."""

    direction: np.ndarray
    obstacles: list
    samples: int
    blocked: int
    area: float
    blocked_area: float
    met_area: float
    undercut_volume: float
    mean_depth: float
    status: Release

    def to_mapping(self) -> dict:
        return {
            "direction": self.direction.tolist(),
            "obstacles": ["cushion"] + list(self.obstacles),
            "status": self.status.value,
            "ray_samples": self.samples,
            "blocked_samples": self.blocked,
            "blocked_area_mm2": self.blocked_area,
            "met_area_mm2": self.met_area,
            "surface_area_mm2": self.area,
            "undercut_volume_mm3": self.undercut_volume,
            "mean_undercut_depth_mm": self.mean_depth,
        }


def check_height_field(face_side: tuple, cushion_query, name: str) -> None:
    """Raise :class:`MouldError` unless every sample of the flap's face side (points (S, 3),
    outward normals (S, 3), local frame) sees -n: a ray from just off the surface along -n must
    not meet the cushion."""
    points, normals = face_side
    origins = points + RAY_OFFSET_MM * normals
    hit, _, _ = cushion_query.raycast(origins, np.array([0.0, 0.0, -1.0]), 1e4)
    if hit.any():
        raise MouldError(
            f"{name}: the cushion is not a height field along n where the core forms it: {int(hit.sum())} of "
            f"{hit.size} samples "
            "of the flap's face side are hidden from -n, so the core could not be drawn off. Fix: design it with "
            "`warpmask design` (its height-field constraint keeps the flap's x decreasing from the ridge to the free "
            "edge) "
            "and check the design's normal n"
        )


def solid_report(piece: MouldPiece) -> dict:
    """Watertight and consistently wound once written as STL, volume [mm^3] (manifold and
    trimesh), genus, components, triangles."""
    vertices, triangles = piece.mesh
    mesh = trimesh.Trimesh(vertices.astype(np.float32), triangles)  # as a slicer reads the STL
    return {
        "watertight": welds_watertight(piece.solid),
        "volume_mm3": float(piece.solid.volume()),
        "mesh_volume_mm3": float(mesh.volume),
        "genus": int(piece.solid.genus()),
        "components": len(piece.solid.decompose()),
        "triangles": int(triangles.shape[0]),
        "dropped_sliver_volume_mm3": piece.dropped_volume,
    }


def first_hits(vertices: np.ndarray, triangles: np.ndarray, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Whether each ray from ``origins`` (N, 3) along the unit ``direction`` (3,) meets the
    triangle soup (either side counts) [mm], on the CPU.  Booleans' meshes may have slivers, so
    the soup goes into a ``wp.Mesh`` as it is, without a face's validation."""
    if len(origins) == 0 or len(triangles) == 0:
        return np.zeros(len(origins), dtype=bool)
    mesh = wp.Mesh(
        points=wp.array(vertices.astype(np.float32), dtype=wp.vec3, device="cpu"),
        indices=wp.array(triangles.astype(np.int32).ravel(), dtype=wp.int32, device="cpu"),
    )
    return mesh_raycast(mesh, origins, np.broadcast_to(direction, origins.shape), 1e4, "cpu")[0]


def _facing(vertices: np.ndarray, triangles: np.ndarray, d: np.ndarray):
    """Centres, unit normals and areas of the triangles that face ``d`` (faces along d slide;
    slivers have no reliable normal), and the total area of those."""
    tri = vertices[triangles]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    safe = np.where(area > 0.0, 2.0 * area, 1.0)
    keep = (area > 1e-4) & (np.einsum("ij,j->i", cross / safe[:, None], d) > 1e-3)
    return tri[keep].mean(axis=1), cross[keep] / (2.0 * area[keep, None]), area[keep]


def _shadow(mould: Mould, solid, d: np.ndarray):
    """sweep(C, -d) [local frame] as far as it can meet ``solid`` moving along d: the cushion cut
    to the box the piece sweeps through until it is above the cushion's top."""
    if np.allclose(d, [0, 0, 1]):
        return mould.below
    if np.allclose(d, [0, 0, -1]):
        return mould.above
    m3d = manifold3d()
    lo, hi = np.array(solid.bounding_box()[:3]), np.array(solid.bounding_box()[3:])
    top = mould.cushion.bounding_box()[5]
    reach = max(0.0, (top - lo[2]) / d[2]) + 1.0 if d[2] > 0 else float(np.linalg.norm(hi - lo)) + 1.0
    box_lo, box_hi = np.minimum(lo, lo + reach * d) - 1.0, np.maximum(hi, hi + reach * d) + 1.0
    box = m3d.Manifold.cube(tuple(box_hi - box_lo)).translate(tuple(box_lo))
    local = mould.cushion ^ box
    return local if local.is_empty() else sweep(local, -d, reach)


def release_check(
    mould: Mould, piece: MouldPiece, direction: np.ndarray | None = None, obstacles: list | None = None
) -> ReleaseCheck:
    """Release of ``piece`` along ``direction`` (head frame; default: the piece's own) past the
    cushion and ``obstacles`` (default: the pieces still in place when it comes off)."""
    d_head = (
        piece.direction if direction is None else np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    )
    others = mould.after(piece) if obstacles is None else obstacles
    d = mould.rotation @ d_head
    vertices, triangles = piece.mesh
    soup_v, soup_t, offset = [mould.cushion_mesh[0]], [mould.cushion_mesh[1]], len(mould.cushion_mesh[0])
    for other in others:
        v, t = other.mesh
        soup_v.append(v)
        soup_t.append(t + offset)
        offset += len(v)
    soup_v, soup_t = np.vstack(soup_v), np.vstack(soup_t)
    # The piece's leading faces against everything in place, from just inside the piece and a
    # hair ahead; and everything's faces that face the piece back against the piece.
    centre, normal, area = _facing(vertices, triangles, d)
    hit = first_hits(soup_v, soup_t, centre - RAY_OFFSET_MM * normal + RAY_OFFSET_MM * d, d)
    back_centre, back_normal, back_area = _facing(soup_v, soup_t, -d)
    back_hit = first_hits(vertices, triangles, back_centre - RAY_OFFSET_MM * back_normal - RAY_OFFSET_MM * d, -d)
    blocked_area, met_area = float(area[hit].sum()), float(back_area[back_hit].sum())
    undercut = float((piece.solid ^ _shadow(mould, piece.solid, d)).volume())
    if (
        undercut <= UNDERCUT_DEPTH_TOLERANCE_MM * piece.solid.surface_area()
        and max(blocked_area, met_area) <= BLOCKED_AREA_TOLERANCE_MM2
    ):
        status, depth = Release.CLEAN, 0.0
    else:
        depth = undercut / (blocked_area if blocked_area > 0 else max(float(area.sum()), 1e-12))
        status = Release.FLEX if depth <= mould.settings.max_flex else Release.BLOCKED
    return ReleaseCheck(
        direction=d_head,
        obstacles=[o.name for o in others],
        samples=int(len(area)),
        blocked=int(hit.sum()),
        area=float(area.sum()),
        blocked_area=blocked_area,
        met_area=met_area,
        undercut_volume=undercut,
        mean_depth=depth,
        status=status,
    )


def volume_balance(mould: Mould) -> dict:
    """Block volume against cavity + pieces + void + dropped slivers [mm^3], and the largest
    pairwise overlap of the pieces."""
    block = float(mould.block.volume())
    cushion = float(mould.cushion.volume())
    cavity = float(mould.cavity.volume())
    pieces = {p.name: float(p.solid.volume()) for p in mould.pieces}
    void = float(mould.void.volume())
    dropped = float(sum(p.dropped_volume for p in mould.pieces))
    residual = block - cavity - sum(pieces.values()) - void - dropped
    overlaps = {f"{a.name}/{b.name}": float((a.solid ^ b.solid).volume()) for a, b in combinations(mould.pieces, 2)}
    worst = max(overlaps.values(), default=0.0)
    return {
        "block_mm3": block,
        "cushion_mm3": cushion,
        "cavity_mm3": cavity,
        "cavity_growth_mm3": cavity - cushion,
        "pieces_mm3": pieces,
        "void_mm3": void,
        "dropped_slivers_mm3": dropped,
        "residual_mm3": residual,
        "relative_error": abs(residual) / block,
        "tolerance": BALANCE_TOLERANCE,
        "balanced": abs(residual) <= BALANCE_TOLERANCE * block,
        "overlaps_mm3": overlaps,
        "overlap_tolerance_mm3": OVERLAP_TOLERANCE * block,
        "disjoint": worst <= OVERLAP_TOLERANCE * block,
    }
