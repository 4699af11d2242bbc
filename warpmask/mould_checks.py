"""Checks of a built mould (:mod:`warpmask.mould`), each independent of how the pieces were cut.

* every piece is a watertight, consistently wound solid of positive volume (trimesh on the
  piece's own mesh), with its genus and number of components;
* volume balance: block = cavity + pieces + the void left on purpose (channels, clearance gaps,
  rib sleeves, built apart from the pieces) + dropped slivers, to :data:`BALANCE_TOLERANCE` of
  the block's volume; the cavity is the cushion grown by ``SWEEP_RADIUS_MM`` (its extra volume
  reported); no two pieces overlap (their intersection's volume below
  :data:`OVERLAP_TOLERANCE` of the block's);
* release, per piece: rays cast from every leading triangle of the piece along its release direction
  against the cushion (Warp ray casts): the area of the piece that would run into the cushion,
  and the undercut volume, the piece's volume inside the cushion's sweep against that
  direction.  ``clean``: no undercut; ``flex``: an undercut whose mean depth (volume / blocked
  area) the silicone may flex over (``MouldSettings.max_flex``); ``blocked``: deeper;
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

from .mould import Mould, MouldError, MouldPiece, mesh_of, sweep, welds_watertight

BALANCE_TOLERANCE = 1e-4
OVERLAP_TOLERANCE = 1e-6
#: Undercut volumes below this fraction of the block's are boolean noise.
UNDERCUT_TOLERANCE = 1e-6
#: Offset of ray origins off a surface [mm] (the ray casts are float32).
RAY_OFFSET_MM = 0.02


class Release(Enum):
    CLEAN = "clean"
    FLEX = "flex"
    BLOCKED = "blocked"


@dataclass(kw_only=True)
class ReleaseCheck:
    """Release of one piece along ``direction`` (unit, head frame): ``samples`` triangles tested,
    ``blocked`` of them run into the cushion, over ``blocked_area`` of ``area`` [mm^2];
    ``undercut_volume`` [mm^3]; ``mean_depth`` [mm] = undercut volume / blocked area."""

    direction: np.ndarray
    samples: int
    blocked: int
    area: float
    blocked_area: float
    undercut_volume: float
    mean_depth: float
    status: Release

    def to_mapping(self) -> dict:
        return {
            "direction": self.direction.tolist(),
            "status": self.status.value,
            "ray_samples": self.samples,
            "blocked_samples": self.blocked,
            "blocked_area_mm2": self.blocked_area,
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
            f"{name}: the cushion is not a height field along n where the core forms it: {int(hit.sum())} of {hit.size} samples "
            "of the flap's face side are hidden from -n, so the core could not be drawn off. Fix: design it with "
            "`warpmask design` (its height-field constraint keeps the flap's x decreasing from the ridge to the free edge) "
            "and check the design's normal n"
        )


def solid_report(piece: MouldPiece) -> dict:
    """Watertight and consistently wound once written as STL, volume [mm^3] (manifold and
    trimesh), genus, components, triangles."""
    vertices, triangles = mesh_of(piece.solid)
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


def release_check(mould: Mould, piece: MouldPiece, direction: np.ndarray | None = None) -> ReleaseCheck:
    """Release of ``piece`` along ``direction`` (head frame; default: the piece's own)."""
    from .face import face_from_arrays

    d_head = piece.direction if direction is None else np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    d = mould.rotation @ d_head
    vertices, triangles = mesh_of(piece.solid)
    tri = vertices[triangles]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    # Only faces that lead as the piece moves can run into the cushion: a ray from a trailing
    # face leaves the piece through a leading one first.  Faces along d slide; slivers have no
    # reliable normal.
    safe = np.where(area > 0.0, 2.0 * area, 1.0)
    keep = (area > 1e-4) & (np.einsum("ij,j->i", cross / safe[:, None], d) > 1e-3)
    normal = cross[keep] / (2.0 * area[keep, None])
    centre = tri[keep].mean(axis=1)
    # Just inside the piece and a hair ahead.
    origins = centre - RAY_OFFSET_MM * normal + RAY_OFFSET_MM * d
    query = face_from_arrays(*mould.cushion_mesh, name=mould.design.name).to_device("cpu")
    hit, _, _ = query.raycast(origins, d, 1e4)
    blocked_area = float(area[keep][hit].sum())
    shadow = mould.below if np.allclose(d, [0, 0, 1]) else mould.above if np.allclose(d, [0, 0, -1]) else None
    if shadow is None:
        lo, hi = np.array(mould.block.bounding_box()[:3]), np.array(mould.block.bounding_box()[3:])
        shadow = sweep(mould.cushion, -d, float(np.linalg.norm(hi - lo)) + 1.0)
    undercut = float((piece.solid ^ shadow).volume())
    if undercut <= UNDERCUT_TOLERANCE * mould.block.volume() and not hit.any():
        status, depth = Release.CLEAN, 0.0
    else:
        depth = undercut / blocked_area if blocked_area > 0 else float("inf")
        status = Release.FLEX if depth <= mould.settings.max_flex else Release.BLOCKED
    return ReleaseCheck(
        direction=d_head,
        samples=int(keep.sum()),
        blocked=int(hit.sum()),
        area=float(area[keep].sum()),
        blocked_area=blocked_area,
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
