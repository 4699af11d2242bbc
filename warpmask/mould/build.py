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
from dataclasses import dataclass, field
from enum import Enum
from functools import cached_property

import numpy as np

from warpmask.geometry.cushion import CushionDesign
from warpmask.io.export import EXPORT_RESOLUTION, shell_nodes
from warpmask.mould.chamber import split_chamber
from warpmask.geometry.sweep import ShellResolution

#: Radius [mm] of the octahedron every sweep is dragged with (a Minkowski sum needs a solid):
#: the cavity is the cushion grown by at most this, below a printer's resolution.  Finer (0.01 mm
#: and less) leaves features that merge into non-manifold edges once an STL rounds them to float32.
SWEEP_RADIUS_MM = 0.025
_SWEEP_SOLID = SWEEP_RADIUS_MM * np.vstack([np.eye(3), -np.eye(3)])
#: Simplification tolerances [mm] tried, finest first, until a piece's mesh stays manifold once
#: an STL rounds it to float32 (booleans can leave vertices a few nanometres apart).
PRINT_TOLERANCES_MM = (0.0, 1e-4, 1e-3, 1e-2)
CHANNEL_SEGMENTS = 32


class MouldError(ValueError):
    """The cushion cannot be cast in this mould (not a height field where the core forms it), or
    the mould settings do not fit the cushion."""


class Piece(Enum):
    """The kinds of mould piece, in the order they come off the cast cushion."""

    CORE = "core"
    PLUG = "plug"
    KEY = "key"
    CORNER = "corner"
    LEFT = "left"
    RIGHT = "right"


class ChannelKind(Enum):
    POUR = "pour"
    VENT = "vent"


@dataclass(kw_only=True, frozen=True)
class MouldSettings:
    """Mould settings, all lengths in mm.

    ``wall``: the block's margin around the cushion (the thinnest outer wall of the mould);
    ``clearance``: the gap between mating pieces and around the registration ribs;
    ``pour_diameter``, ``vent_diameter``, ``vent_count``: the channels (vents on at most
    ``vent_count`` local peaks of the flap's free edge, one more on the connector edge opposite
    the pour); ``key_radius``:
    radius of the registration ribs; ``profile_samples`` x ``trajectory_samples``: the sampling
    of the cast shell (``trajectory_samples`` divides the exported shell's 300 so the exported
    frames are used); ``min_component_volume`` [mm^3]: boolean slivers of a piece below it are
    dropped (and reported); ``max_flex``: the mean depth of undercut [mm] the cured silicone may
    flex over as a piece comes off (a check's threshold between ``flex`` and ``blocked``; the
    pieces themselves have none); ``ring_width``: the collapsible ring's width inside the
    connector opening; ``ring_tilt`` [deg]: the angle from +n toward the centre at which the
    ring's keys and corners come off; ``key_width``: the widest key; ``lip``: the height and
    overhang of the lips that hang the ring on the halves (the plug's overhang is half the ring).
    """

    wall: float = 6.0
    clearance: float = 0.2
    pour_diameter: float = 6.0
    vent_diameter: float = 2.0
    vent_count: int = 4
    key_radius: float = 1.5
    profile_samples: int = 25
    trajectory_samples: int = 150
    min_component_volume: float = 1.0
    max_flex: float = 3.0
    ring_width: float = 4.0
    ring_tilt: float = 30.0
    key_width: float = 16.0
    lip: float = 3.0

    def __post_init__(self):
        for name in ("wall", "pour_diameter", "vent_diameter", "key_radius", "max_flex", "ring_width", "key_width", "lip"):
            if not getattr(self, name) > 0.0:
                raise MouldError(f"mould setting {name} must be positive [mm], got {getattr(self, name)}")
        if self.clearance < 0.0:
            raise MouldError(f"mould setting clearance must be >= 0 [mm], got {self.clearance}")
        if 2.0 * (self.key_radius + self.clearance) + 1.0 > self.wall:
            raise MouldError(f"the registration ribs (radius {self.key_radius} mm + clearance {self.clearance} mm) need a wall of at least {2 * (self.key_radius + self.clearance) + 1:.3g} mm, got {self.wall} mm")
        if not 0.0 < self.ring_tilt < 90.0:
            raise MouldError(f"ring_tilt must be between 0 and 90 degrees from n, got {self.ring_tilt}")
        if self.lip + self.clearance + 1.0 > self.wall:
            raise MouldError(f"the lips ({self.lip} mm + clearance {self.clearance} mm) need a wall of at least {self.lip + self.clearance + 1:.3g} mm above the cushion, got {self.wall} mm")
        if self.vent_count < 0:
            raise MouldError(f"vent_count must be >= 0, got {self.vent_count}")
        n_t = EXPORT_RESOLUTION.n_t
        if self.trajectory_samples < 6 or n_t % self.trajectory_samples or self.trajectory_samples % 2:
            raise MouldError(f"trajectory_samples must be even and divide {n_t} (the exported shell's samples), got {self.trajectory_samples}")
        ShellResolution(n_u=self.profile_samples, n_t=self.trajectory_samples)  # odd n_u >= 3

    def to_mapping(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(kw_only=True)
class Channel:
    """A pour channel or vent: a cylinder along n from ``start`` (just inside the cavity) to
    ``end`` (beyond the block's top face) [mm, head frame]."""

    kind: ChannelKind
    start: np.ndarray
    end: np.ndarray
    diameter: float

    def to_mapping(self) -> dict:
        return {"kind": self.kind.value, "start_mm": self.start.tolist(), "end_mm": self.end.tolist(), "diameter_mm": self.diameter}


@dataclass(kw_only=True)
class MouldPiece:
    """One piece: its kind, name (``key_2``), solid (local frame), release direction (unit, head
    frame) and the volume of the boolean slivers dropped from it [mm^3]."""

    piece: Piece
    name: str
    solid: object  # manifold3d.Manifold, local frame
    direction: np.ndarray
    dropped_volume: float = 0.0

    @cached_property
    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`mesh_of` the solid, once: the checks and the writer all read it."""
        return mesh_of(self.solid)


@dataclass(kw_only=True)
class Mould:
    """The built mould.  Solids are manifold3d Manifolds in the local frame (x = e1, y = e2,
    z = n, origin at the head frame's); :meth:`to_head` maps local points (N, 3) to the head frame.
    ``pieces`` are in the order they come off the cast cushion.

    ``cavity``: the cushion as cast (C grown by :data:`SWEEP_RADIUS_MM`); ``above`` and ``below``:
    sweep(C, +n) and sweep(C, -n) within reach of the block; ``void``: what of B - C should be
    left empty by construction (channels, clearance gaps, rib sleeves), built apart from the
    pieces so the volume balance can check them.
    """

    design: CushionDesign
    settings: MouldSettings
    rotation: np.ndarray  # (3, 3), rows e1, e2, n
    cushion: object
    cavity: object
    block: object
    above: object
    below: object
    pieces: list
    channels: list
    void: object
    cushion_mesh: tuple  # (vertices (N, 3) local, triangles (T, 3)) of C
    flap_face_side: tuple  # (points (S, 3), outward normals (S, 3)), local: the face side the core forms
    seconds: float = 0.0
    notes: list = field(default_factory=list)

    def to_head(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.rotation

    def piece(self, which: Piece) -> MouldPiece:
        """The first piece of a kind."""
        return next(p for p in self.pieces if p.piece is which)

    def pieces_of(self, which: Piece) -> list:
        """The pieces of a kind, in order."""
        return [p for p in self.pieces if p.piece is which]

    def after(self, piece: MouldPiece) -> list:
        """The pieces still in place while ``piece`` comes off."""
        return self.pieces[next(i for i, p in enumerate(self.pieces) if p is piece) + 1 :]


def _m3d():
    try:
        import manifold3d
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise MouldError('the mould needs manifold3d; install it with `pip install "warpmask[mould]"`') from None
    return manifold3d


def mould_frame(normal: np.ndarray) -> np.ndarray:
    """Rows e1, e2, n (3, 3): e1 the head's x axis (left-right) made normal to n, e2 = n x e1."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    x = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = x - (x @ n) * n
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1), n])


def manifold_of(vertices: np.ndarray, triangles: np.ndarray):
    """A manifold3d solid from a closed, outward-wound triangle mesh [mm]."""
    m3d = _m3d()
    solid = m3d.Manifold(m3d.Mesh64(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(triangles, dtype=np.uint64)))
    if solid.status() != m3d.Error.NoError or solid.is_empty():
        raise MouldError(f"the cushion shell is not a valid closed solid ({solid.status()})")
    return solid


def mesh_of(solid) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) float64 [mm] and triangles (T, 3) int64 of a manifold3d solid."""
    mesh = solid.to_mesh64()
    return np.asarray(mesh.vert_properties)[:, :3].astype(np.float64), np.asarray(mesh.tri_verts).astype(np.int64)


def cast_shell(design: CushionDesign, settings: MouldSettings, device=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    from warpmask.geometry.tetmesh import build_topology, checked_topology

    coarse = ShellResolution(n_u=settings.profile_samples, n_t=settings.trajectory_samples, n_h=2)
    topology = checked_topology(grid.reshape(-1, 3), build_topology(coarse), name=design.name)
    return grid, normal_grid, topology.boundary_faces


def _needle(m3d, direction: np.ndarray, length: float, half_width: float):
    """A thin prism from the origin along ``direction`` x ``length``; cross-section: a square of
    ``half_width`` for a clearance sweep, the :data:`SWEEP_RADIUS_MM` octahedron otherwise."""
    if half_width > 0.0:
        a, r = max(half_width, SWEEP_RADIUS_MM), SWEEP_RADIUS_MM
        base = np.array([[sx * a, sy * a, sz * r] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    else:
        base = _SWEEP_SOLID
    return m3d.Manifold.hull_points(np.vstack([base, base + length * np.asarray(direction, dtype=np.float64)]))


def sweep(solid, direction, length: float, *, half_width: float = 0.0):
    """``solid`` dragged along ``direction`` by ``length`` [mm] (its Minkowski sum with a needle):
    every point some point of ``solid`` passes through."""
    return solid.minkowski_sum(_needle(_m3d(), direction, length, half_width))


def welds_watertight(solid) -> bool:
    """Whether ``solid``'s mesh is closed and consistently wound as a slicer reads its STL
    (float32 coordinates, coincident vertices welded)."""
    import trimesh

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


def _cylinder(m3d, start: np.ndarray, height: float, radius: float):
    # The segment count is passed by position: manifold3d 3.x names it ``circular_segments``,
    # 4.x ``quality`` (an int is a segment count in both).
    return m3d.Manifold.cylinder(height, radius, radius, CHANNEL_SEGMENTS).translate(tuple(start))


def _drop_slivers(solid, min_volume: float):
    """The components of ``solid`` of at least ``min_volume`` [mm^3], and the volume dropped."""
    m3d = _m3d()
    parts = solid.decompose()
    kept = [p for p in parts if p.volume() >= min_volume]
    dropped = max(0.0, float(sum(p.volume() for p in parts if p.volume() < min_volume)))
    # A union of the disjoint components (manifold3d 4 dropped ``Manifold.compose``).
    return (m3d.Manifold.batch_boolean(kept, m3d.OpType.Add) if kept else m3d.Manifold()), dropped


def _channels(grid: np.ndarray, cushion_query, top: float, settings: MouldSettings, thickness: float) -> list:
    """Pour channel and vents [local frame]: vertical lines from the cavity's high points that
    reach the block's top without crossing the cushion."""
    mid = 0.5 * (grid[0] + grid[1])  # (n_t, n_u, 3): mid-thickness of the shell
    overlap = min(0.2, 0.25 * thickness)  # start inside the cavity so the channel joins it

    def clear(p: np.ndarray) -> bool:
        hit, _, _ = cushion_query.raycast(p[None, :] + [0.0, 0.0, 0.3], np.array([0.0, 0.0, 1.0]), float(top - p[2] + 1.0))
        return not bool(hit[0])

    def channel(kind, p, diameter):
        return Channel(kind=kind, start=p - [0.0, 0.0, overlap], end=np.array([p[0], p[1], top + 1.0]), diameter=diameter)

    n_t = grid.shape[1]
    wall_end, flap_end = mid[:, 0], mid[:, -1]
    order = np.argsort(-wall_end[:, 2])
    pour_j = next((int(j) for j in order if clear(wall_end[j])), None)
    if pour_j is None:
        raise MouldError("no point of the cushion's connector edge has a clear line up through the mould for the pour channel")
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
    from warpmask.face.mesh import face_from_arrays

    start = time.perf_counter()
    m3d = _m3d()
    rotation = mould_frame(design.normal)
    grid, normals, faces = cast_shell(design, settings, device)
    grid, normals = grid @ rotation.T, normals @ rotation.T  # local frame: z = n
    vertices = grid.reshape(-1, 3)
    cushion = manifold_of(vertices, faces)
    query = face_from_arrays(vertices, faces, name=design.name).to_device("cpu")
    flap = slice(settings.profile_samples // 2, None)  # u >= 0.5: the flap, contact side h = 0
    face_side = (grid[0][:, flap].reshape(-1, 3), normals[0][:, flap].reshape(-1, 3))
    from warpmask.mould.checks import check_height_field

    check_height_field(face_side, query, design.name)

    lo, hi = np.array(cushion.bounding_box()[:3]), np.array(cushion.bounding_box()[3:])
    w, c = settings.wall, settings.clearance
    blo, bhi = lo - w, hi + w
    block = m3d.Manifold.cube(tuple(bhi - blo)).translate(tuple(blo))
    reach = float(np.linalg.norm(bhi - blo)) + 1.0  # any sweep longer than the block's diagonal
    z = np.array([0.0, 0.0, 1.0])
    cavity = cushion.minkowski_sum(m3d.Manifold.hull_points(_SWEEP_SOLID))
    above, below = sweep(cushion, z, reach), sweep(cushion, -z, reach)
    core_region = (block - above) ^ below  # not above C and below it: free along -n only
    core = core_region - cavity
    # The core's groove in the halves is wider by the clearance all round its walls.
    groove = (block - above) ^ sweep(cushion, -z, reach, half_width=c) if c > 0 else core_region
    outer = block - cavity - groove

    channels = _channels(grid, query, bhi[2], settings, design.thickness)
    channel_solids = [_cylinder(m3d, ch.start, ch.end[2] - ch.start[2], 0.5 * ch.diameter) for ch in channels]
    channel_union = m3d.Manifold.batch_boolean(channel_solids, m3d.OpType.Add)

    chamber = split_chamber(grid, outer, blo, bhi, settings, design.thickness)
    halves = chamber.halves
    cx = 0.5 * (lo[0] + hi[0])
    rib_y = (lo[1] - 0.5 * w, hi[1] + 0.5 * w)
    height = bhi[2] - blo[2] + 2.0
    ribs = m3d.Manifold.batch_boolean([_cylinder(m3d, (cx, y, blo[2] - 1.0), height, settings.key_radius) for y in rib_y], m3d.OpType.Add)
    sockets = m3d.Manifold.batch_boolean([_cylinder(m3d, (cx, y, blo[2] - 1.0), height, settings.key_radius + c) for y in rib_y], m3d.OpType.Add)
    left = halves.trim_by_plane((-1.0, 0.0, 0.0), -(cx - 0.5 * c)) + (ribs ^ halves)
    right = halves.trim_by_plane((1.0, 0.0, 0.0), cx + 0.5 * c) - sockets
    slab = m3d.Manifold.cube((c, bhi[1] - blo[1] + 2.0, height)).translate((cx - 0.5 * c, blo[1] - 1.0, blo[2] - 1.0)) if c > 0 else m3d.Manifold()
    cut = [(Piece.CORE, "core", core, -z)]
    counts = {}
    for part in chamber.parts:
        kind = Piece(part.kind)
        counts[kind] = counts.get(kind, 0) + 1
        cut.append((kind, kind.value if kind is Piece.PLUG else f"{kind.value}_{counts[kind]}", part.solid, part.direction))
    cut += [(Piece.LEFT, "left", left, z), (Piece.RIGHT, "right", right, z)]
    pieces = []
    for which, name, solid, direction in cut:
        kept, dropped = _drop_slivers(printable(solid - channel_union), settings.min_component_volume)
        if kept.is_empty():
            raise MouldError(f"{design.name}: the {name} piece is empty; the wall ({w} mm) or the cushion is degenerate")
        pieces.append(MouldPiece(piece=which, name=name, solid=kept, direction=np.asarray(direction, dtype=np.float64) @ rotation, dropped_volume=dropped))
    # The left half keeps its side of the sockets.  (No clearance, no gap: trimming an empty solid
    # gives non-finite vertices.)
    split_gap = (((slab + sockets) - ribs) ^ halves).trim_by_plane((1.0, 0.0, 0.0), cx - 0.5 * c) if c > 0 else m3d.Manifold()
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
        channels=[Channel(kind=ch.kind, start=ch.start @ rotation, end=ch.end @ rotation, diameter=ch.diameter) for ch in channels],
        void=void,
        cushion_mesh=(vertices, faces),
        flap_face_side=face_side,
        seconds=time.perf_counter() - start,
    )
