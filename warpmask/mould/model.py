"""The mould's data: its settings, pieces, channels and the built :class:`Mould` (mm, local frame
x = e1, y = e2, z = n unless a field says otherwise)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from functools import cached_property

import numpy as np

from warpmask.geometry.cushion import CushionDesign
from warpmask.geometry.sweep import EXPORT_RESOLUTION, ShellResolution
from warpmask.mould.solids import MouldError, mesh_of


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
        for name in (
            "wall",
            "pour_diameter",
            "vent_diameter",
            "key_radius",
            "max_flex",
            "ring_width",
            "key_width",
            "lip",
        ):
            if not getattr(self, name) > 0.0:
                raise MouldError(f"mould setting {name} must be positive [mm], got {getattr(self, name)}")
        if self.clearance < 0.0:
            raise MouldError(f"mould setting clearance must be >= 0 [mm], got {self.clearance}")
        if 2.0 * (self.key_radius + self.clearance) + 1.0 > self.wall:
            raise MouldError(
                f"the registration ribs (radius {self.key_radius} mm + clearance {self.clearance} mm) need a wall of "
                f"at least {2 * (self.key_radius + self.clearance) + 1:.3g} mm, got {self.wall} mm"
            )
        if not 0.0 < self.ring_tilt < 90.0:
            raise MouldError(f"ring_tilt must be between 0 and 90 degrees from n, got {self.ring_tilt}")
        if self.lip + self.clearance + 1.0 > self.wall:
            raise MouldError(
                f"the lips ({self.lip} mm + clearance {self.clearance} mm) need a wall of at least "
                f"{self.lip + self.clearance + 1:.3g} mm above the cushion, got {self.wall} mm"
            )
        if self.vent_count < 0:
            raise MouldError(f"vent_count must be >= 0, got {self.vent_count}")
        n_t = EXPORT_RESOLUTION.n_t
        if self.trajectory_samples < 6 or n_t % self.trajectory_samples or self.trajectory_samples % 2:
            raise MouldError(
                f"trajectory_samples must be even and divide {n_t} (the exported shell's samples), got "
                f"{self.trajectory_samples}"
            )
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
        return {
            "kind": self.kind.value,
            "start_mm": self.start.tolist(),
            "end_mm": self.end.tolist(),
            "diameter_mm": self.diameter,
        }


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
