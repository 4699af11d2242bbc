"""Facial landmarks for fitting a mask cushion, and their detection from the face geometry.

:func:`detect_landmarks` needs no texture, no learned model and no mesh topology; it works on any
face surface (open scans with holes, whole heads, the synthetic headform) given the forward and up
directions of the face:

1. **Nose tip** (pronasale): the most forward vertex in the central region of the mesh (the middle
   half of its width and the middle 60 % of its height).
2. **Midline profile**: rays cast along ``-forward`` on the vertical plane through the nose tip
   (every ``PROFILE_STEP_MM``, with :meth:`warpmask.face.distance.FaceQuery.raycast_faces`) give the front-most profile
   depth ``z(s)`` at height ``s`` above the tip; hits on back faces count as misses (a ray that
   goes through the open mouth of a scan sees nothing or the inside).  The profile landmarks follow
   the geometric definitions of the shared face data (``faces/README.md``):

   * **sellion**: the deepest point of the nasal bridge 15-55 mm above the tip when a glabella rises
     at least ``GLABELLA_RISE_MM`` above it; on a flat or receding forehead, the profile point
     farthest behind the chord from the tip to the profile 70 mm above it (where the nasal dorsum
     meets the forehead);
   * **labrale superius**: the first local maximum below the tip, at least ``LIP_RISE_MM`` above
     the hollow between it and the tip; **subnasale**: the profile point between the tip and the
     labrale superius farthest behind the chord joining them;
   * **labrale inferius**: the most forward point of the lower lip, the first local maximum below
     the mouth (the first hollow or gap in the profile below the labrale superius);
   * **gnathion**: below the lower lip, once the profile has come down the lip's underside to the
     mentolabial sulcus (slope back below ``SULCUS_SLOPE``), the first point where the profile
     turns under the chin (slope ``CHIN_SLOPE`` = 1: a normal pointing 45 degrees down and
     forward), or where it ends (a miss, or a jump to the neck) while already turning under;
     a profile that ends above the chin is an error;
   * **pogonion**: the chin point below the sulcus farthest in front of the chord from the labrale
     inferius to the gnathion.

3. **Mouth corners** (cheilion): an **estimate**, not a detection.  The lip line of smooth or
   averaged surfaces (NIOSH headforms, the synthetic headform) is too faint to trace reliably, so
   the corners are placed at the height of the mouth (the deepest profile point between the lips,
   or the middle of the gap of an open mouth), ``MOUTH_HALF_WIDTH_RATIO`` times the nasal height
   (sellion to subnasale) to each side, on the skin seen from the front.  Adult mouth width
   (cheilion-cheilion, ~50 mm) is about 0.94 of the nasal height (~53 mm) in the ICT mean face
   (50.7 / 54.5), the NIOSH medium (49.5 / 52.8) and large (51.5 / 53.1) headforms and the
   MediaPipe canonical face (49.1 / 53.6); individual faces scatter by about +-5 mm.

All coordinates are in millimetres in the face's own frame.  "Right" is the subject's right, the
``-left`` side, with ``left = up x forward`` (``-x`` for the shared faces).  Detection fails with a
:class:`LandmarkError` that names the landmark and the face rather than return a bad point.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import FaceMesh

PROFILE_STEP_MM = 0.5
"""Spacing of the midline profile rays [mm]."""

PROFILE_RANGE_MM = (-160.0, 90.0)
"""Heights of the profile rays relative to the nose tip [mm] (down, up)."""

SELLION_WINDOW_MM = (15.0, 55.0)
"""Heights above the nose tip searched for the sellion [mm]."""

SELLION_CHORD_MM = 70.0
"""Height of the forehead end of the chord used on faces without a glabella [mm]."""

SELLION_CLEAR_MM = 15.0
"""Profile above the start of the sellion's window that a hole in the forehead must leave [mm]."""

GLABELLA_RISE_MM = 0.5
"""Least rise of the profile above the deepest bridge point that makes it a sellion [mm]."""

LIP_RISE_MM = 0.3
"""Least height of a lip above the hollow before it, along the profile [mm]."""

SULCUS_SLOPE = 0.5
"""Profile slope dz/ds below which the underside of the lower lip has reached the sulcus."""

CHIN_SLOPE = 1.0
"""Profile slope dz/ds where the chin turns under (a normal 45 degrees down and forward)."""

PROFILE_JUMP_MM = 3.0
"""A depth change larger than this between neighbouring profile rays is an occlusion edge [mm]."""

MOUTH_HALF_WIDTH_RATIO = 0.47
"""Half mouth width as a fraction of the nasal height (sellion-subnasale), see the module notes."""


class LandmarkError(ValueError):
    """A landmark could not be found; the message names the landmark and the face."""


@dataclass(kw_only=True)
class Landmarks:
    """Six facial landmarks [mm], each shape (3,), in the face's coordinates.

    ``mouth_right`` / ``mouth_left`` are the subject's right (-x in the shared faces) and left mouth
    corners (cheilion); ``pogonion`` is the most forward point of the chin.
    """

    nose_tip: np.ndarray
    sellion: np.ndarray
    subnasale: np.ndarray
    mouth_right: np.ndarray
    mouth_left: np.ndarray
    pogonion: np.ndarray

    ALIASES: ClassVar[dict[str, str]] = {
        "sellion_nasal_bridge": "sellion",
        "mouth_corner_right": "mouth_right",
        "mouth_corner_left": "mouth_left",
        "pogonion_chin_front": "pogonion",
    }
    """Other names accepted by :meth:`from_mapping` (those of the shared ``landmarks.json``)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = np.asarray(getattr(self, f.name), dtype=np.float64)
            if value.shape != (3,) or not np.isfinite(value).all():
                raise ValueError(f"landmark {f.name} must be 3 finite numbers [mm], got {getattr(self, f.name)!r}")
            setattr(self, f.name, value)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Field names, in order."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_mapping(cls, mapping) -> Landmarks:
        """Build from a mapping ``name -> (x, y, z)`` [mm]; names as the fields or :attr:`ALIASES`."""
        values: dict[str, object] = {}
        unknown = []
        for key, value in mapping.items():
            name = cls.ALIASES.get(key, key)
            if name not in cls.names():
                unknown.append(key)
            elif name in values:
                raise ValueError(f"landmark {name} given twice (as {key!r} and another name)")
            else:
                values[name] = value
        missing = [n for n in cls.names() if n not in values]
        if unknown or missing:
            raise ValueError(f"landmarks: unknown {unknown}, missing {missing}; give exactly {list(cls.names())}")
        return cls(**values)

    def to_mapping(self) -> dict[str, list[float]]:
        """Plain ``name -> [x, y, z]`` [mm] (JSON/TOML friendly)."""
        return {n: [float(c) for c in getattr(self, n)] for n in self.names()}


@dataclass(kw_only=True)
class _Profile:
    """Midline profile: heights ``s`` above the tip [mm] (ascending), depths ``z`` [mm] (NaN: miss)."""

    s: np.ndarray
    z: np.ndarray
    label: str

    def index(self, height: float) -> int:
        """Index of the sample nearest to ``height`` [mm], clipped to the profile."""
        return int(np.clip(round((height - self.s[0]) / PROFILE_STEP_MM), 0, len(self.s) - 1))

    def fail(self, landmark: str, why: str) -> LandmarkError:
        return LandmarkError(
            f"{self.label}: cannot find the {landmark}: {why}; check forward/up and that the face is complete there"
        )

    def turns(self, start: int, step: int, stop: int, *, seek_min: bool, delta: float) -> list[tuple[str, int, int]]:
        """Walk from ``start`` by ``step`` (+1 up, -1 down) to ``stop``: turning points and holes.

        A maximum (minimum) is reported once the profile has fallen (risen) ``delta`` [mm] from it,
        which ignores wiggles smaller than ``delta``; a run of misses (a hole in the profile, e.g.
        an open mouth) is reported as ``("gap", first, last)`` and also ends the pending turning
        point.  Events are ``("max", i, i)``, ``("min", i, i)`` or ``("gap", i0, i1)``.
        """
        z = self.z
        events: list[tuple[str, int, int]] = []
        best = start
        i = start + step
        while (i - stop) * step <= 0:
            if np.isnan(z[i]):
                j = i
                while (j + step - stop) * step <= 0 and np.isnan(z[j + step]):
                    j += step
                events.append(("min" if seek_min else "max", best, best))
                events.append(("gap", i, j))
                i, best, seek_min = j + step, j + step, False
                if (i - stop) * step > 0:
                    break
            elif seek_min and z[i] < z[best] or not seek_min and z[i] > z[best]:
                best = i
            elif abs(z[i] - z[best]) >= delta:
                events.append(("min" if seek_min else "max", best, best))
                best, seek_min = i, not seek_min
            i += step
        return events


def detect_landmarks(face: FaceMesh, *, forward=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0)) -> Landmarks:
    """Detect the six landmarks of :class:`Landmarks` from the geometry of ``face`` (see the module).

    The mouth corners are an anthropometric estimate placed on the skin, the other five are
    detected.  Results are points on the skin [mm] in the coordinates of ``face``.

    Parameters
    ----------
    face
        Face surface [mm]; an open scan, a whole head or the headform.
    forward
        Direction the face looks toward, shape (3,).
    up
        Up direction of the face, shape (3,); made orthogonal to ``forward``.

    Raises
    ------
    LandmarkError
        When a landmark cannot be found (the message names it and the face).
    """
    label = str(face.source) if face.source is not None else face.name
    frame = face_frame(forward, up)
    left, upv, fwd = frame

    tip = face.vertices[nose_tip_index(face.vertices @ frame.T, label)]
    query = FaceQuery(face)
    heights = np.arange(PROFILE_RANGE_MM[0], PROFILE_RANGE_MM[1] + PROFILE_STEP_MM / 2, PROFILE_STEP_MM)
    depth = front_depth(face, query, tip, frame, np.column_stack([np.zeros_like(heights), heights]))
    profile = _Profile(s=heights, z=depth, label=label)

    sellion_s = _sellion(profile)
    lower = _lower_face(profile)

    def on_profile(s: float) -> np.ndarray:
        return tip + s * upv + profile.z[profile.index(s)] * fwd

    half_width = MOUTH_HALF_WIDTH_RATIO * (sellion_s - lower.subnasale)
    xy = np.array([[-half_width, lower.mouth], [half_width, lower.mouth]])
    corner_depth = front_depth(face, query, tip, frame, xy)
    if np.isnan(corner_depth).any():
        raise LandmarkError(f"{label}: cannot find the mouth corners: no skin seen from the front at {xy.tolist()} mm")
    corners = tip + xy[:, :1] * left + xy[:, 1:] * upv + corner_depth[:, None] * fwd
    return Landmarks(
        nose_tip=tip,
        sellion=on_profile(sellion_s),
        subnasale=on_profile(lower.subnasale),
        mouth_right=corners[0],
        mouth_left=corners[1],
        pogonion=on_profile(lower.pogonion),
    )


def face_frame(forward, up) -> np.ndarray:
    """The face's frame (3, 3), rows: left (``up x forward``), up (made orthogonal to
    ``forward``) and forward, each a unit vector."""
    fwd = _unit(np.asarray(forward, dtype=np.float64), "forward")
    upv = np.asarray(up, dtype=np.float64)
    upv = _unit(upv - (upv @ fwd) * fwd, "up (orthogonal to forward)")
    return np.stack([np.cross(upv, fwd), upv, fwd])


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(v)
    if v.shape != (3,) or not np.isfinite(n) or n == 0.0:
        raise ValueError(f"{what} must be a non-zero 3-vector, got {v!r}")
    return v / n


def nose_tip_index(local: np.ndarray, label: str) -> int:
    """Most forward vertex (largest local z) in the middle half of the width, middle 60 % of the height."""
    lo, hi = local.min(axis=0), local.max(axis=0)
    centre, size = (lo + hi) / 2, hi - lo
    central = (np.abs(local[:, 0] - centre[0]) <= 0.25 * size[0]) & (np.abs(local[:, 1] - centre[1]) <= 0.3 * size[1])
    if not central.any():
        raise LandmarkError(f"{label}: cannot find the nose tip: no vertex in the central region of the mesh")
    idx = np.flatnonzero(central)
    return int(idx[np.argmax(local[idx, 2])])


def front_depth(face: FaceMesh, query: FaceQuery, tip: np.ndarray, frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Depth along forward [mm] of the front-most skin at local (left, up) offsets ``xy`` (K, 2) [mm]
    from the tip, shape (K,); NaN where a ray from the front misses or first meets a back face."""
    left, upv, fwd = frame
    depth = face.vertices @ fwd
    front = float(depth.max() - tip @ fwd) + 10.0
    reach = front + float(depth.max() - depth.min()) + 10.0
    origins = tip + xy[:, :1] * left + xy[:, 1:] * upv + front * fwd
    hit, points, _, tri = query.raycast_faces(origins, -fwd, reach)
    facing = hit & (face.face_normals[np.maximum(tri, 0)] @ fwd > 0.0)
    return np.where(facing, (points - tip) @ fwd, np.nan)


def _sellion(p: _Profile) -> float:
    lo, hi = p.index(SELLION_WINDOW_MM[0]), p.index(SELLION_WINDOW_MM[1])
    z = p.z
    tip = p.index(0.0)
    top = p.index(SELLION_CHORD_MM)
    holes = np.flatnonzero(np.isnan(z[tip : top + 1]))
    if holes.size and tip + holes[0] > p.index(SELLION_WINDOW_MM[0] + SELLION_CLEAR_MM):
        # A hole in the forehead (a scan's gap, a strap): the chord and the window end below it.
        top = tip + int(holes[0]) - 1
        hi = min(hi, top)
    elif holes.size:
        raise p.fail("sellion", "the nasal bridge has holes in the midline profile")
    hollows = [i for kind, i, _ in p.turns(tip, 1, top, seek_min=True, delta=GLABELLA_RISE_MM) if kind == "min"]
    hollows = [i for i in hollows if lo <= i <= hi]
    if hollows:
        return float(p.s[min(hollows, key=lambda i: z[i])])
    return float(p.s[_chord_extreme(p, tip, top, behind=True, search=(lo, top))])


def _chord_extreme(p: _Profile, a: int, b: int, *, behind: bool, search: tuple[int, int] | None = None) -> int:
    """Index farthest behind (or in front of) the chord from ``a`` to ``b``.

    ``search`` = (first, last) limits the candidates to that index range (default: ``a`` to ``b``).
    """
    i0, i1 = min(a, b), max(a, b)
    s, z = p.s[i0 : i1 + 1], p.z[i0 : i1 + 1]
    chord = z[0] + (z[-1] - z[0]) * (s - s[0]) / (s[-1] - s[0])
    gap = chord - z if behind else z - chord
    if search is not None:
        keep = np.zeros(len(gap), dtype=bool)
        keep[max(search[0] - i0, 0) : search[1] - i0 + 1] = True
        gap[~keep] = -np.inf
    return i0 + int(np.nanargmax(gap))


@dataclass(kw_only=True)
class _LowerFace:
    """Heights [mm] of the landmarks below the nose on the midline profile."""

    subnasale: float
    mouth: float
    pogonion: float


def _lower_face(p: _Profile) -> _LowerFace:
    z = p.z
    tip = p.index(0.0)
    events = p.turns(tip, -1, p.index(-110.0), seek_min=True, delta=LIP_RISE_MM)
    kinds = [e[0] for e in events]
    if kinds[:2] != ["min", "max"]:
        gap = next((e for e in events[:2] if e[0] == "gap"), None)
        where = f"a hole {-p.s[gap[1]]:.1f} mm below the tip" if gap else "no upper lip"
        raise p.fail("subnasale", f"{where} in the midline profile below the nose")
    ls = events[1][1]
    sn = _chord_extreme(p, tip, ls, behind=True)
    mouth_events = []
    for kind, i0, i1 in events[2:]:
        if kind == "max":
            li = i0
            break
        mouth_events.append((kind, i0, i1))
    else:
        raise p.fail("pogonion", "no lower lip below the upper lip in the midline profile")
    gaps = [(i0, i1) for kind, i0, i1 in mouth_events if kind == "gap"]
    mouth = 0.5 * (p.s[gaps[0][0]] + p.s[gaps[-1][1]]) if gaps else p.s[mouth_events[0][1]]

    # Chin: leave the underside of the lower lip (slope >= SULCUS_SLOPE, then below it: the
    # mentolabial sulcus), then find where the profile turns under the chin (slope >= CHIN_SLOPE),
    # or where it ends or jumps to the neck after the chin has begun to turn: the gnathion.
    slope = np.gradient(z, PROFILE_STEP_MM)
    phase = 0
    gn = sulcus = None
    for i in range(li - 1, p.index(p.s[li] - 70.0) - 1, -1):
        if np.isnan(z[i]) or abs(z[i] - z[i + 1]) > PROFILE_JUMP_MM:
            gn = i + 1
            back = min(gn + int(round(3.0 / PROFILE_STEP_MM)), li)
            if phase < 2 or (z[back] - z[gn]) / (p.s[back] - p.s[gn]) < SULCUS_SLOPE:
                raise p.fail("pogonion", f"the midline profile ends {-p.s[gn]:.1f} mm below the tip, above the chin")
            break
        if phase == 0 and slope[i] >= SULCUS_SLOPE:
            phase = 1
        elif phase == 1 and slope[i] < SULCUS_SLOPE:
            phase, sulcus = 2, i
        elif phase == 2 and slope[i] >= CHIN_SLOPE:
            gn = i
            break
    if gn is None or sulcus is None or sulcus <= gn:
        raise p.fail("pogonion", "the chin does not turn under within 70 mm below the lower lip")
    pog = _chord_extreme(p, li, gn, behind=False, search=(gn, sulcus))
    return _LowerFace(
        subnasale=float(p.s[sn]),
        mouth=float(mouth),
        pogonion=float(p.s[pog]),
    )
