"""Cushion templates of our own design, placed on a face from its landmarks.

A template is a closed trajectory sketched in the coronal plane relative to facial landmarks,
plus default key profiles.  Placement (the paper's Sec. 5.2 initialisation, with a sketch in
place of a scanned cushion):

1. the face frame: n the coronal normal (out of the face), ``up`` made orthogonal to n, and
   ``lateral = up x n`` (toward the subject's left);
2. the anchors, each ``(x / w, landmark, dy / H)`` with w the half mouth width and H the
   sellion-pogonion height, mirrored to both sides, are joined by a periodic cubic spline and
   projected onto the face along -n;
3. the projected curve, moved ``compression`` [mm] into the face along -n, is fitted by the
   periodic cubic B-spline trajectory (20 control points by default): the rest cushion's ridge
   then penetrates the skin by the compression (paper Fig. 6);
4. each key profile gets its wall end on the connector, ``standoff`` [mm] in front of the skin
   at the ridge, its flap end ``flap_clearance`` [mm] in front of the skin below it (within
   bounds), and a joint tangent along the skin's slope across the ridge.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from warpmask.geometry.bspline import PeriodicKnots, periodic_interpolation_matrix
from warpmask.geometry.cushion import (
    DEFAULT_THICKNESS_MM,
    PROFILE_PARAM_COUNT,
    CushionDesign,
    ProfileParam,
    coronal_frames,
)


class TemplateKind(Enum):
    """The cushion templates: around the nose, nose and mouth, or the whole face."""

    NASAL = "nasal"
    FULL_FACE = "full-face"
    TOTAL_FACE = "total-face"


@dataclass(kw_only=True, frozen=True)
class TemplateSpec:
    """A template's sketch and default profile.

    anchors : tuple of (x_over_w, landmark, dy_over_H)
        One side (+lateral) from the top (x = 0) to the bottom (x = 0), clockwise seen from +n.
    flap_width : float
        Inward reach of the flap end from the ridge [mm].
    wall_out : float
        Outward offset of the wall end (connector) from the ridge [mm].
    standoff : float
        Height of the connector in front of the skin at the ridge [mm].
    wall_length, flap_length : float
        Tangent lengths at the joint [mm].
    """

    anchors: tuple
    flap_width: float
    wall_out: float
    standoff: float
    wall_length: float
    flap_length: float


TEMPLATES: dict[TemplateKind, TemplateSpec] = {
    # Around the nose, sealing on the upper lip.
    TemplateKind.NASAL: TemplateSpec(
        anchors=(
            (0.0, "sellion", -0.03),
            (0.30, "sellion", -0.08),
            (0.62, "nose_tip", 0.15),
            (0.95, "nose_tip", 0.0),
            (0.95, "subnasale", -0.03),
            (0.60, "subnasale", -0.09),
            (0.0, "subnasale", -0.10),
        ),
        flap_width=7.0,
        wall_out=4.0,
        standoff=14.0,
        wall_length=4.0,
        flap_length=4.0,
    ),
    # Over the nasal bridge, beside the nose and the mouth, under the lower lip: the shape of the
    # paper's generic full-face cushion, measured relative to the landmarks.
    TemplateKind.FULL_FACE: TemplateSpec(
        anchors=(
            (0.0, "sellion", -0.025),
            (0.25, "sellion", -0.04),
            (0.50, "sellion", -0.115),
            (0.68, "nose_tip", 0.165),
            (1.15, "nose_tip", 0.0),
            (1.50, "mouth", 0.155),
            (1.58, "mouth", 0.0),
            (1.40, "pogonion", 0.20),
            (1.05, "pogonion", 0.13),
            (0.0, "pogonion", 0.125),
        ),
        flap_width=10.0,
        wall_out=6.0,
        standoff=18.0,
        wall_length=8.0,
        flap_length=6.0,
    ),
    # Around the face: forehead, temples, cheeks and the front of the chin (below it the skin
    # turns away from the coronal plane and a projection along -n no longer finds it).
    TemplateKind.TOTAL_FACE: TemplateSpec(
        anchors=(
            (0.0, "sellion", 0.22),
            (1.00, "sellion", 0.19),
            (1.75, "sellion", 0.10),
            (2.00, "nose_tip", 0.0),
            (1.90, "mouth", 0.0),
            (1.55, "pogonion", 0.10),
            (1.00, "pogonion", 0.05),
            (0.0, "pogonion", 0.03),
        ),
        flap_width=12.0,
        wall_out=7.0,
        standoff=22.0,
        wall_length=9.0,
        flap_length=7.0,
    ),
}


class CushionSize(Enum):
    """A template's size, as a mask comes in: the sketch scaled about the nose tip in the coronal
    plane by :attr:`scale` (the landmarks fit the medium one to the face)."""

    SMALL = "small"
    MEDIUM = "medium"
    LARGE = "large"

    @property
    def scale(self) -> float:
        return SIZE_SCALE[self]


SIZE_SCALE = {CushionSize.SMALL: 0.9, CushionSize.MEDIUM: 1.0, CushionSize.LARGE: 1.1}


@dataclass(kw_only=True, frozen=True)
class Alignment:
    """How a template sits on the face.

    compression : float
        Depth [mm] of the rest cushion's ridge behind the skin (the fit pushes it out).
    standoff : float or None
        Connector height in front of the skin at the ridge [mm]; ``None`` takes the template's.
    flap_clearance : float
        Least height of the flap end in front of the skin [mm].
    normal : (3,) float
        Coronal normal n, out of the face.
    up : (3,) float
        Head-up direction (made orthogonal to n).
    size : CushionSize
        The sketch's size (medium: as the landmarks place it).
    """

    compression: float = 2.0
    standoff: float | None = None
    flap_clearance: float = 1.0
    normal: tuple = (0.0, 0.0, 1.0)
    up: tuple = (0.0, 1.0, 0.0)
    size: CushionSize = CushionSize.MEDIUM


MAX_JOINT_ANGLE = 0.2  # [rad] bound of the joint tangent's tilt from the coronal plane
JOINT_TILT = 0.3  # fraction of the skin slope across the ridge taken by the joint tangent
FLAP_RISE = 0.8  # steepest rise of the flap end above the ridge, per mm of flap width


class TemplatePlacementError(ValueError):
    """A template could not be placed on a face (landmarks or projection failed)."""


def face_frame(alignment: Alignment) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit (lateral, up, normal) of the face frame."""
    n = np.asarray(alignment.normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    up = np.asarray(alignment.up, dtype=np.float64)
    up = up - (up @ n) * n
    if np.linalg.norm(up) < 1e-6:
        raise TemplatePlacementError("alignment: 'up' must not be parallel to the coronal normal")
    up /= np.linalg.norm(up)
    return np.cross(up, n), up, n


def sketch(kind: TemplateKind, landmarks, alignment: Alignment, samples: int = 240) -> np.ndarray:
    """The template's closed trajectory sketch in the coronal plane, (samples, 2) (lateral, up) [mm].

    Coordinates are relative to the nose tip, scaled by the alignment's size; the curve starts
    at the top and runs clockwise seen from +n.
    """
    lat, up, _ = face_frame(alignment)
    tip = np.asarray(landmarks.nose_tip, dtype=np.float64)

    def height(p):
        return float((np.asarray(p, dtype=np.float64) - tip) @ up)

    half_w = 0.5 * abs(float((np.asarray(landmarks.mouth_left) - np.asarray(landmarks.mouth_right)) @ lat))
    levels = {
        "sellion": height(landmarks.sellion),
        "nose_tip": 0.0,
        "subnasale": height(landmarks.subnasale),
        "mouth": 0.5 * (height(landmarks.mouth_left) + height(landmarks.mouth_right)),
        "pogonion": height(landmarks.pogonion),
    }
    face_h = levels["sellion"] - levels["pogonion"]
    if not (half_w > 5.0 and face_h > 30.0):
        raise TemplatePlacementError(
            f"landmarks give a half mouth width of {half_w:.1f} mm and a sellion-pogonion height of "
            f"{face_h:.1f} mm; check the landmarks (mm, +up, +out of the face)"
        )
    spec = TEMPLATES[kind]
    side = alignment.size.scale * np.array([[x * half_w, levels[ref] + dy * face_h] for x, ref, dy in spec.anchors])
    mirrored = side[-2:0:-1] * np.array([-1.0, 1.0])
    loop = np.vstack([side, mirrored])
    # Chord-length parameters of the anchors, then the periodic spline through them.
    seg = np.linalg.norm(np.diff(np.vstack([loop, loop[:1]]), axis=0), axis=1)
    t_anchor = np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()
    return periodic_interpolation_matrix(t_anchor, np.arange(samples) / samples) @ loop


def place_template(
    kind: TemplateKind,
    face_query,
    landmarks,
    *,
    alignment: Alignment = Alignment(),
    control_count: int = 20,
    key_count: int = 15,
    thickness: float = DEFAULT_THICKNESS_MM,
) -> CushionDesign:
    """A template's cushion design placed on a face.

    Parameters
    ----------
    kind : TemplateKind
    face_query : warpmask.face.distance.FaceQuery
        The face on a device (ray casts).
    landmarks : warpmask.face.landmarks.Landmarks
        Given or detected landmarks [mm].
    alignment : Alignment
    control_count, key_count : int
        Trajectory control points and key profiles.
    thickness : float
        Shell thickness [mm].
    """
    lat, up, n = face_frame(alignment)
    tip = np.asarray(landmarks.nose_tip, dtype=np.float64)
    plane = sketch(kind, landmarks, alignment)
    skin = _project(face_query, tip + plane[:, :1] * lat + plane[:, 1:] * up, n, kind.value)
    rail = skin - alignment.compression * n
    # Fit on the sketch's own parameter (chord length in the coronal plane): a 3-D chord length
    # would speed up where the skin turns away (jaw, temples) and make the fit wiggle there.
    t = np.arange(len(rail)) / len(rail)
    knots = PeriodicKnots.uniform(control_count)
    control = knots.fit(t, rail, smoothing=1e-6)
    key_t = np.arange(key_count) / key_count
    profiles = _key_profiles(kind, face_query, knots, control, key_t, alignment, n, thickness)
    return CushionDesign(
        knots=knots,
        control_points=control,
        key_t=key_t,
        key_profiles=profiles,
        normal=n,
        thickness=thickness,
        name=kind.value,
    )


def _project(face_query, points: np.ndarray, n: np.ndarray, label: str, reach: float = 150.0) -> np.ndarray:
    """Project points onto the skin along -n (first hit); fill the few misses along the loop."""
    hit, at, _ = face_query.raycast(points + reach * n, np.broadcast_to(-n, points.shape), 3.0 * reach)
    if hit.mean() < 0.8:
        raise TemplatePlacementError(
            f"{label}: only {100 * hit.mean():.0f}% of the template projects onto the face along -n; "
            "check the landmarks and the face's orientation (+up, +out of the face) or choose a smaller template"
        )
    if not hit.all():
        idx = np.arange(len(points))
        for c in range(3):
            at[~hit, c] = np.interp(idx[~hit], idx[hit], at[hit, c], period=len(points))
    return at


def _key_profiles(
    kind, face_query, knots, control, key_t, alignment: Alignment, n: np.ndarray, thickness: float
) -> np.ndarray:
    spec = TEMPLATES[kind]
    standoff = spec.standoff if alignment.standoff is None else alignment.standoff
    q, r1 = coronal_frames(knots, control, key_t, n)
    # Skin height (along n, relative to the ridge q) under the flap and wall ends.
    flap_xy = q - spec.flap_width * r1
    wall_xy = q + spec.wall_out * r1
    _, flap_skin, _ = face_query.raycast(flap_xy + 150.0 * n, np.broadcast_to(-n, q.shape), 450.0)
    _, wall_skin, _ = face_query.raycast(wall_xy + 150.0 * n, np.broadcast_to(-n, q.shape), 450.0)
    flap_h = (flap_skin - q) @ n
    wall_h = (wall_skin - q) @ n
    profiles = np.zeros((key_t.size, PROFILE_PARAM_COUNT))
    # The joint tangent tilts a little with the skin's slope across the ridge (flap side minus
    # wall side); a larger tilt would fold the wall below the ridge.
    slope = np.arctan2(flap_h - wall_h, spec.flap_width + spec.wall_out)
    profiles[:, ProfileParam.THETA] = np.clip(-JOINT_TILT * slope, -MAX_JOINT_ANGLE, MAX_JOINT_ANGLE)
    wall_y = np.maximum(max(alignment.compression, 0.0) + standoff, wall_h + 0.5 * standoff)
    # A flap climbing the side of the nose rises at most FLAP_RISE per mm of width: steeper, the
    # shell would fold at the joint; the fit presses the rest onto the skin.
    # (A negative compression lifts the whole cushion off the skin: the profile keeps its shape.)
    base = max(alignment.compression, 0.0)
    flap_y = np.clip(flap_h + alignment.flap_clearance, base + 1.0, base + FLAP_RISE * spec.flap_width)
    # Tangent lengths keep the radius of curvature at the joint at least twice the thickness
    # (a quadratic Bezier whose legs meet at a right angle there has radius l^2 / y_end).
    profiles[:, ProfileParam.WALL_LENGTH] = np.maximum(spec.wall_length, np.sqrt(thickness * wall_y))
    profiles[:, ProfileParam.FLAP_LENGTH] = np.clip(
        np.sqrt(thickness * flap_y), spec.flap_length, 0.9 * spec.flap_width
    )
    profiles[:, ProfileParam.WALL_END_X] = spec.wall_out
    profiles[:, ProfileParam.WALL_END_Y] = wall_y
    profiles[:, ProfileParam.FLAP_END_X] = -spec.flap_width
    profiles[:, ProfileParam.FLAP_END_Y] = flap_y
    return profiles
