"""A casting mould for a designed cushion (``warpmask mould``), in millimetres.

The cushion is cast in silicone with the demoulding direction n (the coronal normal, from the
face toward the connector) pointing up.  Its shell is rebuilt from the design (the watertight
shell of :func:`warpmask.io.export.shell_nodes`, sampled at :class:`MouldSettings`'
``profile_samples`` x ``trajectory_samples`` with the exported shell's frames) as a manifold3d
solid C inside a block B: C's bounding box grown by ``wall`` on every side, its axes e1 (the
head's left-right axis made normal to n), e2 = n x e1 and n.  The pieces, in the order they come
off the cast cushion, each along its own direction and none with an undercut:

* **core**, drawn off along -n: the cushion's face side (the flap's contact surface, the ridge and
  the wall out to its widest point).  This is where the design's height-field constraint holds
  (the paper's inner part I: the flap, a height field along n), so the core is a rigid piece with
  no undercut; a cushion whose flap is hidden from -n is a :class:`MouldError`.  It is exactly the
  part of B - C below C and not above any of it: B ∩ sweep(C, -n) - sweep(C, +n), where
  sweep(C, d) is C dragged along d (a Minkowski sum with a segment).  Its walls are the extruded
  silhouettes of C, so it sits in a groove of the other pieces that registers it.
* **plug**, **key_1..4**, **corner_1..4**: the chamber insert (:mod:`warpmask.mould.chamber`),
  everything on the chamber side of the shell's mid-surface.  The wall bulges out below the
  connector edge, so the chamber is bottle-shaped; the plug (off along +n) leaves a collapsible
  ring whose keys and then corners come off toward the centre, tilted ``ring_tilt`` from +n.
* **left**, **right**: the rest of B - C, outside the chamber, cut by the plane through C's
  centre normal to e1, each drawn off along +n: the wall's outer face above its widest point.

The pour channel leads from the top of the wall's connector edge (the highest point of the
cavity) up through the mould; vents from the flap's free edge (a high point where air would be
trapped) and from the connector edge opposite the pour.  Registration: a half-round rib along n
on the left half's parting face, at the front and the back of the block, in a groove of the right
half; the core's groove registers the core; lips in the top ``lip`` mm hang the ring on the
halves and the plug on the ring.  Every mating face has a gap of ``clearance``.

Units: mm and mm^3 throughout; STL files are in the head frame of the design, so the pieces sit
around the design's ``cushion_shell.stl``.
"""

from __future__ import annotations

import time

import numpy as np

from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import face_from_arrays
from warpmask.geometry.cushion import CushionDesign
from warpmask.geometry.sweep import EXPORT_RESOLUTION, ShellResolution
from warpmask.geometry.tetmesh import build_topology, checked_topology
from warpmask.io.export import shell_nodes
from warpmask.mould.chamber import split_chamber
from warpmask.mould.checks import check_height_field
from warpmask.mould.model import Channel, ChannelKind, Mould, MouldPiece, MouldSettings, Piece
from warpmask.mould.solids import (
    SWEEP_SOLID,
    MouldError,
    cylinder,
    drop_slivers,
    manifold3d,
    manifold_of,
    printable,
    sweep,
)


def mould_frame(normal: np.ndarray) -> np.ndarray:
    """Rows e1, e2, n (3, 3): e1 the head's x axis (left-right) made normal to n, e2 = n x e1."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    x = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = x - (x @ n) * n
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1), n])


def cast_shell(
    design: CushionDesign, settings: MouldSettings, device=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shell to cast: nodes (n_h=2, n_t, n_u, 3) [mm, head frame], unit surface normals of the
    same shape and the closed outward boundary triangles (T, 3) on the flattened nodes.

    Sampled with the exported shell's frames (n_t = 300) at ``profile_samples`` and every
    (300 / ``trajectory_samples``)-th profile, so its vertices lie on the exported shell's surface.
    """
    fine = ShellResolution(n_u=settings.profile_samples, n_t=EXPORT_RESOLUTION.n_t, n_h=2)
    nodes, normals, _ = shell_nodes(design, fine, device)
    stride = fine.n_t // settings.trajectory_samples
    grid = nodes.reshape(2, fine.n_t, fine.n_u, 3)[:, ::stride]
    normal_grid = normals.reshape(2, fine.n_t, fine.n_u, 3)[:, ::stride]
    coarse = ShellResolution(n_u=settings.profile_samples, n_t=settings.trajectory_samples, n_h=2)
    topology = checked_topology(grid.reshape(-1, 3), build_topology(coarse), name=design.name)
    return grid, normal_grid, topology.boundary_faces


def _channels(grid: np.ndarray, cushion_query, top: float, settings: MouldSettings, thickness: float) -> list:
    """Pour channel and vents [local frame]: vertical lines from the cavity's high points that
    reach the block's top without crossing the cushion."""
    mid = 0.5 * (grid[0] + grid[1])  # (n_t, n_u, 3): mid-thickness of the shell
    overlap = min(0.2, 0.25 * thickness)  # start inside the cavity so the channel joins it

    def clear(p: np.ndarray) -> bool:
        hit, _, _ = cushion_query.raycast(
            p[None, :] + [0.0, 0.0, 0.3], np.array([0.0, 0.0, 1.0]), float(top - p[2] + 1.0)
        )
        return not bool(hit[0])

    def channel(kind, p, diameter):
        return Channel(
            kind=kind, start=p - [0.0, 0.0, overlap], end=np.array([p[0], p[1], top + 1.0]), diameter=diameter
        )

    n_t = grid.shape[1]
    wall_end, flap_end = mid[:, 0], mid[:, -1]
    order = np.argsort(-wall_end[:, 2])
    pour_j = next((int(j) for j in order if clear(wall_end[j])), None)
    if pour_j is None:
        raise MouldError(
            "no point of the cushion's connector edge has a clear line up through the mould for the pour channel"
        )
    out = [channel(ChannelKind.POUR, wall_end[pour_j], settings.pour_diameter)]
    opposite = [(pour_j + n_t // 2 + s) % n_t for s in range(-n_t // 8, n_t // 8 + 1)]
    far = next((j for j in sorted(opposite, key=lambda j: -wall_end[j, 2]) if clear(wall_end[j])), None)
    if far is not None:
        out.append(channel(ChannelKind.VENT, wall_end[far], settings.vent_diameter))
    # Air gathers under the flap's free edge where it is locally highest: a vent at each such peak.
    height = flap_end[:, 2]
    window = max(1, n_t // 16)
    peaks = [j for j in range(n_t) if all(height[j] >= height[(j + k) % n_t] for k in range(-window, window + 1))]
    for j in sorted(peaks, key=lambda j: -height[j]):
        if len(out) >= settings.vent_count + 2:
            break
        if clear(flap_end[j]):
            out.append(channel(ChannelKind.VENT, flap_end[j], settings.vent_diameter))
    return out


def build_mould(design: CushionDesign, settings: MouldSettings = MouldSettings(), *, device=None) -> Mould:
    """Build the mould of ``design`` (see the module docstring).

    Raises :class:`MouldError` when the flap's face side is hidden from -n (the core could not be
    drawn off) or the settings do not fit.
    """
    start = time.perf_counter()
    m3d = manifold3d()
    rotation = mould_frame(design.normal)
    grid, normals, faces = cast_shell(design, settings, device)
    grid, normals = grid @ rotation.T, normals @ rotation.T  # local frame: z = n
    vertices = grid.reshape(-1, 3)
    cushion = manifold_of(vertices, faces)
    query = FaceQuery(face_from_arrays(vertices, faces, name=design.name), "cpu")
    flap = slice(settings.profile_samples // 2, None)  # u >= 0.5: the flap, contact side h = 0
    face_side = (grid[0][:, flap].reshape(-1, 3), normals[0][:, flap].reshape(-1, 3))
    check_height_field(face_side, query, design.name)

    lo, hi = np.array(cushion.bounding_box()[:3]), np.array(cushion.bounding_box()[3:])
    w, c = settings.wall, settings.clearance
    blo, bhi = lo - w, hi + w
    block = m3d.Manifold.cube(tuple(bhi - blo)).translate(tuple(blo))
    reach = float(np.linalg.norm(bhi - blo)) + 1.0  # any sweep longer than the block's diagonal
    z = np.array([0.0, 0.0, 1.0])
    cavity = cushion.minkowski_sum(m3d.Manifold.hull_points(SWEEP_SOLID))
    above, below = sweep(cushion, z, reach), sweep(cushion, -z, reach)
    core_region = (block - above) ^ below  # not above C and below it: free along -n only
    core = core_region - cavity
    # The core's groove in the halves is wider by the clearance all round its walls.
    groove = (block - above) ^ sweep(cushion, -z, reach, half_width=c) if c > 0 else core_region
    outer = block - cavity - groove

    channels = _channels(grid, query, bhi[2], settings, design.thickness)
    channel_solids = [cylinder(m3d, ch.start, ch.end[2] - ch.start[2], 0.5 * ch.diameter) for ch in channels]
    channel_union = m3d.Manifold.batch_boolean(channel_solids, m3d.OpType.Add)

    chamber = split_chamber(grid, outer, blo, bhi, settings, design.thickness)
    halves = chamber.halves
    cx = 0.5 * (lo[0] + hi[0])
    rib_y = (lo[1] - 0.5 * w, hi[1] + 0.5 * w)
    height = bhi[2] - blo[2] + 2.0
    ribs = m3d.Manifold.batch_boolean(
        [cylinder(m3d, (cx, y, blo[2] - 1.0), height, settings.key_radius) for y in rib_y], m3d.OpType.Add
    )
    sockets = m3d.Manifold.batch_boolean(
        [cylinder(m3d, (cx, y, blo[2] - 1.0), height, settings.key_radius + c) for y in rib_y], m3d.OpType.Add
    )
    left = halves.trim_by_plane((-1.0, 0.0, 0.0), -(cx - 0.5 * c)) + (ribs ^ halves)
    right = halves.trim_by_plane((1.0, 0.0, 0.0), cx + 0.5 * c) - sockets
    slab = (
        m3d.Manifold.cube((c, bhi[1] - blo[1] + 2.0, height)).translate((cx - 0.5 * c, blo[1] - 1.0, blo[2] - 1.0))
        if c > 0
        else m3d.Manifold()
    )
    cut = [(Piece.CORE, "core", core, -z)]
    counts = {}
    for part in chamber.parts:
        kind = Piece(part.kind)
        counts[kind] = counts.get(kind, 0) + 1
        cut.append(
            (kind, kind.value if kind is Piece.PLUG else f"{kind.value}_{counts[kind]}", part.solid, part.direction)
        )
    cut += [(Piece.LEFT, "left", left, z), (Piece.RIGHT, "right", right, z)]
    pieces = []
    for which, name, solid, direction in cut:
        kept, dropped = drop_slivers(printable(solid - channel_union), settings.min_component_volume)
        if kept.is_empty():
            raise MouldError(
                f"{design.name}: the {name} piece is empty; the wall ({w} mm) or the cushion is degenerate"
            )
        pieces.append(
            MouldPiece(
                piece=which,
                name=name,
                solid=kept,
                direction=np.asarray(direction, dtype=np.float64) @ rotation,
                dropped_volume=dropped,
            )
        )
    # The left half keeps its side of the sockets.  (No clearance, no gap: trimming an empty solid
    # gives non-finite vertices.)
    split_gap = (
        (((slab + sockets) - ribs) ^ halves).trim_by_plane((1.0, 0.0, 0.0), cx - 0.5 * c) if c > 0 else m3d.Manifold()
    )
    void = ((channel_union ^ block) + (groove - core_region) + split_gap + chamber.gaps) - cavity
    return Mould(
        design=design,
        settings=settings,
        rotation=rotation,
        cushion=cushion,
        cavity=cavity,
        block=block,
        above=above,
        below=below,
        pieces=pieces,
        channels=[
            Channel(kind=ch.kind, start=ch.start @ rotation, end=ch.end @ rotation, diameter=ch.diameter)
            for ch in channels
        ],
        void=void,
        cushion_mesh=(vertices, faces),
        flap_face_side=face_side,
        seconds=time.perf_counter() - start,
    )
