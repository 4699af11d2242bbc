"""The mould's chamber insert: a plug and a collapsible ring of keys and corners (mm, local frame).

The cushion's wall bulges out below the connector edge, so the chamber (inside the wall, above
the flap) is bottle-shaped: no rigid piece that fills it comes out along +n.  The insert fills it
in pieces that do, in the order they come off:

* **plug**: the chamber inside the connector opening shrunk by ``ring_width`` (and the face
  opening below it), drawn off along +n.  Nothing of the cushion is above it.
* **keys** (4), then **corners** (4): the ring between the plug and the wall, cut across at the
  opening's extreme points along +-e1 and +-e2 into keys with parallel sides, the corners between
  them.  Each is drawn off toward the centre, tilted ``ring_tilt`` from +n: first inward, out of
  the bulge's undercut into the room the plug left, and up through the opening.  A key's sides
  are parallel to its direction, so it slides out between the corners; a corner then has free
  sides where the keys were.

The insert is the part of the mould on the chamber side of the cushion's mid-surface, closed
above the connector edge by that edge's vertical extrusion (the "sock", :func:`sock_solid`); the
rest of the mould outside the core forms the halves.  Lips in the top ``lip`` mm of the block
hold the insert in height: the ring's lip rests on the halves, the plug's on the ring.  Every
boundary between insert pieces and the halves is vertical or parallel to the piece's direction,
and every mating face has a gap of ``clearance``.

Units: mm; points are in the mould's local frame (x = e1, y = e2, z = n).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpmask.mould.solids import MouldError, manifold3d

#: The axes the keys sit on: the connector opening's extreme points along +-e1, +-e2.
KEY_AXES = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))
#: Largest angle [deg] between a key's axis and the opening's outward normal within the key: its
#: parallel sides then cut the ring nearly square.
KEY_MAX_TURN_DEG = 35.0
#: Reach of a key's box beyond the ring's cross-section [mm] (it must not reach the ring elsewhere).
KEY_BOX_MARGIN_MM = 10.0


@dataclass(kw_only=True)
class InsertPart:
    """One insert piece: ``kind`` ("plug", "key", "corner"), its solid (local frame) and its
    release direction (unit, local frame)."""

    kind: str
    solid: object
    direction: np.ndarray


@dataclass(kw_only=True)
class ChamberSplit:
    """The mould outside the core split into the halves' region and the insert pieces (in release
    order: plug, keys, corners), with ``gaps``: the clearance left empty between them."""

    halves: object
    parts: list
    gaps: object


def signed_area(polygon: np.ndarray) -> float:
    """Signed area [mm^2] of a closed polygon (N, 2): positive counter-clockwise."""
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def outward_normals(polygon: np.ndarray) -> np.ndarray:
    """Unit outward normals (N, 2) at the vertices of a counter-clockwise polygon (N, 2)."""
    e = np.roll(polygon, -1, axis=0) - np.roll(polygon, 1, axis=0)
    n = np.stack([e[:, 1], -e[:, 0]], axis=1)
    return n / np.linalg.norm(n, axis=1)[:, None]


def sock_solid(grid: np.ndarray, z_bottom: float, z_top: float, grow: float = 0.0):
    """The chamber side of the cushion: a closed solid bounded by the shell's mid-surface from the
    connector edge to the free edge, the free edge's mid-line dropped to ``z_bottom``, the
    connector edge's mid-line raised to ``z_top`` [mm], and flat caps.  ``grow`` [mm] moves the
    connector edge's line outward across the shell's end face (the halves' side of a clearance).

    ``grid``: the cast shell's nodes (2, n_t, n_u, 3), local frame, h = 0 the face and outer side.
    """
    m3d = manifold3d()
    mid = 0.5 * (grid[0] + grid[1])
    across = grid[0][:, 0] - grid[1][:, 0]  # the connector edge's end face, chamber side to outer side
    rim = mid[:, 0] + grow * across / np.linalg.norm(across, axis=1)[:, None]
    top = np.column_stack([rim[:, :2], np.full(len(rim), z_top)])
    bottom = np.column_stack([mid[:, -1, :2], np.full(len(rim), z_bottom)])
    rings = [top, rim] + [mid[:, i] for i in range(1, mid.shape[1])] + [bottom]
    if signed_area(top[:, :2]) < 0.0:
        rings = [r[::-1] for r in rings]
    n_t, n_r = len(rim), len(rings)
    vertices = np.concatenate(rings)
    j = np.arange(n_t)
    a = np.arange(n_r - 1)[:, None] * n_t + j
    b = np.arange(n_r - 1)[:, None] * n_t + (j + 1) % n_t
    quads = np.stack([a, b, b + n_t, a + n_t], axis=-1).reshape(-1, 4)
    triangles = [quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]
    triangles.append(np.asarray(m3d.triangulate([vertices[:n_t, :2]]), dtype=np.int64)[:, ::-1])
    triangles.append(np.asarray(m3d.triangulate([vertices[-n_t:, :2]]), dtype=np.int64) + (n_r - 1) * n_t)
    triangles = np.concatenate(triangles)
    corners = vertices[triangles]
    if np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() < 0.0:
        triangles = triangles[:, ::-1]
    solid = m3d.Manifold(
        m3d.Mesh64(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(triangles, dtype=np.uint64))
    )
    if solid.status() != m3d.Error.NoError or solid.is_empty():
        raise MouldError(
            f"the chamber side of the cushion is not a simple solid ({solid.status()}): its connector edge or free "
            "edge folds over itself seen along n"
        )
    return solid


def _prism(section, z_bottom: float, z_top: float):
    return manifold3d().Manifold.extrude(section, z_top - z_bottom).translate((0.0, 0.0, z_bottom))


def _section(polygon: np.ndarray, offset: float):
    m3d = manifold3d()
    section = m3d.CrossSection([polygon])
    return section.offset(offset, m3d.JoinType.Round) if offset else section


def _box(axis: np.ndarray, centre: np.ndarray, a_range: tuple, s_range: tuple, z_range: tuple):
    """A box in the frame (axis, z x axis, z) about ``centre`` (2,) over the given ranges [mm]."""
    m3d = manifold3d()
    cube = m3d.Manifold.cube((a_range[1] - a_range[0], s_range[1] - s_range[0], z_range[1] - z_range[0]))
    cube = cube.translate((a_range[0], s_range[0], z_range[0]))
    frame = np.zeros((3, 4))
    frame[:2, 0], frame[:2, 1], frame[2, 2] = axis, (-axis[1], axis[0]), 1.0
    frame[:2, 3] = centre
    return cube.transform(frame)


def _key_half_width(opening: np.ndarray, normals: np.ndarray, j: int, axis: np.ndarray, limit: float) -> float:
    """Half the width [mm] of the key at vertex j: at most ``limit``, and no wider than the arc
    about j where the opening's normal turns less than :data:`KEY_MAX_TURN_DEG` from ``axis``."""
    side = np.array([-axis[1], axis[0]])
    cos_max = np.cos(np.radians(KEY_MAX_TURN_DEG))
    half = limit
    for step in (1, -1):
        k = j
        for _ in range(len(opening)):
            k = (k + step) % len(opening)
            reach = abs((opening[k] - opening[j]) @ side)
            if normals[k] @ axis < cos_max or reach > limit:
                half = min(half, reach)
                break
    return half


def split_chamber(
    grid: np.ndarray, outer, block_lo: np.ndarray, block_hi: np.ndarray, settings, thickness: float
) -> ChamberSplit:
    """Split ``outer`` (the block less the cavity and the core's groove) into the halves' region
    and the insert (module docstring).  Raises :class:`warpmask.mould.build.MouldError` where the
    connector opening is too small for the ring or the ring does not part into keys and corners."""
    m3d = manifold3d()
    c, lip, width = settings.clearance, settings.lip, settings.ring_width
    z_lo, z_hi = block_lo[2] - 1.0, block_hi[2] + 1.0
    lip_lo = block_hi[2] - lip
    slab = m3d.Manifold.cube(
        (block_hi[0] - block_lo[0] + 2.0, block_hi[1] - block_lo[1] + 2.0, z_hi - lip_lo)
    ).translate((block_lo[0] - 1.0, block_lo[1] - 1.0, lip_lo))

    def with_clearance(build):
        """A region (``build(0)``) and the same grown by the clearance all round (``build(c)``)."""
        inner = build(0.0)
        return inner, (build(c) if c > 0 else inner)

    edge_mid = 0.5 * (grid[0][:, 0, :2] + grid[1][:, 0, :2])  # the connector edge's mid-line
    opening = grid[1][:, 0, :2]  # the connector opening (the edge's chamber side)
    if signed_area(opening) < 0.0:
        opening, edge_mid = opening[::-1], edge_mid[::-1]
    gaps = []

    # The insert: the sock, with the ring's lip over the halves.
    insert_in, insert_out = with_clearance(
        lambda g: (
            sock_solid(grid, z_lo, z_hi, grow=g)
            + (slab.translate((0.0, 0.0, -g)) ^ _prism(_section(edge_mid, lip + g), z_lo, z_hi))
        )
    )
    halves = outer - insert_out
    insert = outer ^ insert_in
    gaps.append(outer ^ (insert_out - insert_in))

    # The plug, with its lip over the ring.
    plug_section = _section(opening, -width)
    if plug_section.is_empty() or len(plug_section.decompose()) != 1:
        raise MouldError(
            f"the connector opening is too small for a {width} mm collapsible ring inside it (ring_width); lower "
            "ring_width"
        )

    def plug_region(g: float):
        body = _prism(plug_section.offset(g, m3d.JoinType.Round) if g else plug_section, z_lo, z_hi)
        return body + (
            slab.translate((0.0, 0.0, -g))
            ^ _prism(plug_section.offset(0.5 * width + g, m3d.JoinType.Round), z_lo, z_hi)
        )

    plug_in, plug_out = with_clearance(plug_region)
    plug = insert ^ plug_in
    ring = insert - plug_out
    gaps.append(insert ^ (plug_out - plug_in))

    # Keys at the opening's extreme points, with sides parallel to their directions.
    tilt = np.radians(settings.ring_tilt)
    normals = outward_normals(opening)
    keys, boxes, key_at = [], [], []
    a_range = (-(width + KEY_BOX_MARGIN_MM), thickness + lip + KEY_BOX_MARGIN_MM)
    for axis in np.array(KEY_AXES):
        j = int(np.argmax(opening @ axis))
        half = _key_half_width(opening, normals, j, axis, 0.5 * settings.key_width)
        box, grown = with_clearance(lambda g: _box(axis, opening[j], a_range, (-half - g, half + g), (z_lo, z_hi)))
        direction = np.array([-axis[0] * np.sin(tilt), -axis[1] * np.sin(tilt), np.cos(tilt)])
        keys.append(InsertPart(kind="key", solid=ring ^ box, direction=direction))
        boxes.append(grown)
        gaps.append(ring ^ (grown - box))
        key_at.append(j)
    rest = ring - m3d.Manifold.batch_boolean(boxes, m3d.OpType.Add)
    pieces = [p for p in rest.decompose() if p.volume() >= settings.min_component_volume]
    if len(pieces) != len(KEY_AXES):
        raise MouldError(
            f"the collapsible ring parted into {len(pieces)} corners instead of {len(KEY_AXES)} between its keys; "
            "change key_width or ring_width"
        )
    # A corner leaves along the mean inward normal of the opening along it.
    corners = []
    for p in pieces:
        vertices = np.asarray(p.to_mesh64().vert_properties)[:, :2]
        nearest = np.argmin(np.linalg.norm(vertices[:, None, :] - opening[None, :, :], axis=2), axis=1)
        inward = -normals[np.unique(nearest)].sum(axis=0)
        inward /= np.linalg.norm(inward)
        corners.append(
            (
                int(np.bincount(nearest).argmax()),
                InsertPart(
                    kind="corner",
                    solid=p,
                    direction=np.array([inward[0] * np.sin(tilt), inward[1] * np.sin(tilt), np.cos(tilt)]),
                ),
            )
        )
    corners = [part for _, part in sorted(corners, key=lambda item: item[0])]
    keys = [keys[k] for k in np.argsort(key_at)]
    gap = (
        m3d.Manifold.batch_boolean([g for g in gaps if not g.is_empty()], m3d.OpType.Add)
        if any(not g.is_empty() for g in gaps)
        else m3d.Manifold()
    )
    return ChamberSplit(
        halves=halves,
        parts=[InsertPart(kind="plug", solid=plug, direction=np.array([0.0, 0.0, 1.0]))] + keys + corners,
        gaps=gap,
    )
