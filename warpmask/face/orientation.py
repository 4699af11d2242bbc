"""Which way a scan looks: its forward and up directions found from the geometry, so that a scan
exported in another axis convention (Z up, a face looking along -Y, any rotation) is turned into
the head frame (+Z out of the face, +Y up) before landmarks are looked for.

0. **Crop** (a closed scan, a whole head or a bust, whose normals cancel): its sagittal plane is
   the plane it mirrors best across of those containing one of its principal axes (a head is not
   symmetric front to back nor top to bottom); seen from every ``CLOSED_VIEW_STEP_DEG`` in that
   plane, its midline profile shows a nose from the front only (the nose tip of step 3, standing
   ``MIN_NOSE_STAND_MM`` to ``MAX_NOSE_STAND_MM`` in front of the skin beside it, with a side found
   down); the scan is cropped to the skin within ``FACE_DEPTH_MM`` behind and ``FACE_RADIUS_MM``
   of that tip (its largest connected piece), an open face, and cropped again from the direction
   that crop looks along (step 1), as an open scan of the face would be cut; it goes on as one.
   A closed surface with no nose (a sphere) is an error.
1. **Forward** (the direction the face looks): the area-weighted mean of the triangle normals of
   the open scan (its triangles wound counter-clockwise seen from outside); of a scan in several
   pieces, of its largest open piece (a separate neck or back of the head is closed, or smaller).
2. **Symmetry plane**: of the planes containing that direction, the one across which the mirrored
   scan lies closest to itself (the mean distance of mirrored samples to the surface, each capped
   at ``MIRROR_CAP_MM``), over the plane's angle about the forward direction and its offset.  This
   fixes the lateral axis (PCA of the vertices alone cannot: a face is about as wide as it is high).
3. **Up**, in the symmetry plane: the nose tip is, of the peaks of the midline profile over the
   whole scan (the front-most skin along -forward in the plane, read as the landmarks read it),
   the one that stands farthest in front of the skin ``NOSE_HALF_WIDTH_MM`` to either side of it:
   with a forward direction pitched a few degrees, the chin or a pursed lip can stand as far
   forward as the nose along the midline, but they are wide and the nose is narrow.  Above the
   tip the nasal dorsum falls back steadily to the sellion (40-50 mm up); below it the profile
   falls into the hollow under the nose and rises again at the upper lip, within
   ``REBOUND_WINDOW_MM``.  Down is the side whose profile rises again (its rebound, after a
   running median that 0.5 mm noise does not beat); on the 17 shared faces the rebound is
   0.4-9.8 mm below the tip and 0 above.  Where the two rebounds do not differ (a flat upper
   lip), down is the side where the profile falls more steeply within ``COLUMELLA_MM`` of the tip
   (the columella, against the gentler nasal dorsum); where neither tells (lips rolled in), up is
   the side whose profile falls more between ``DORSUM_MM`` from the tip (the dorsum still falls
   there, the lip below the nose has levelled out: on 529 sampled and shared faces the difference
   is at least 8 mm, past the 3.7 mm the columella test missed by).
4. **Snap**: a frame within ``SNAP_DEG`` of an axis-aligned one (a scanner's axis convention) is
   taken as exactly that one, so a scan turned by quarter turns comes back to its own frame.

:func:`orient_face` crops a closed scan (step 0) and rotates the face about the origin into the
head frame where the found frame is more than ``ROTATE_ABOVE_DEG`` from it, and records the
rotation and a one-line note on the mesh; a scan already about in the head frame is not turned.  Units: mm, degrees.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from warpmask.face.distance import FaceQuery
from warpmask.face.landmarks import PROFILE_STEP_MM, front_depth
from warpmask.face.mesh import FaceInputError, FaceMesh

MIRROR_CAP_MM = 10.0  # a mirrored sample farther than this from the surface counts this much
SAMPLES = 1000  # vertices mirrored to score a symmetry plane
PROMINENCE_WINDOW_MM = 30.0  # a peak of the profile stands above it to both sides within this ...
MIN_PEAK_DROP_MM = 1.0  # ... by at least this
NOSE_HALF_WIDTH_MM = 25.0  # the skin this far to either side of the nose tip (past its alae) lies well behind it
REBOUND_WINDOW_MM = 32.0  # from the nose tip: the subnasale hollow and the upper lip lie within it
MIN_REBOUND_MM = 0.3  # least difference of the two sides' rebounds that tells them apart
COLUMELLA_MM = 15.0  # where the rebounds do not: the profile's fall within this of the tip on each side ...
MIN_COLUMELLA_DIFFERENCE_MM = 4.0  # ... differs by at least this, the steeper side down
DORSUM_MM = (20.0, 32.5)  # where neither does: the profile's fall between these distances from the tip ...
MIN_DORSUM_DIFFERENCE_MM = 4.0  # ... differs by at least this, the side falling more up
SNAP_DEG = 15.0
ROTATE_ABOVE_DEG = 30.0
MIN_MEAN_NORMAL = 0.2  # |mean unit normal| below which the scan has no direction it looks along
CLOSED_VIEW_STEP_DEG = 15.0  # a closed scan is looked at from every this many degrees in its sagittal plane
MIN_NOSE_STAND_MM = 8.0  # a nose stands at least this far in front of the skin beside it ...
MAX_NOSE_STAND_MM = 45.0  # ... and at most this far
FACE_DEPTH_MM = 100.0  # a closed scan is cropped to the skin within this depth behind its nose tip ...
FACE_RADIUS_MM = 160.0  # ... and within this distance of it


@dataclass(kw_only=True, frozen=True)
class FaceOrientation:
    """The head frame of a scan, in the file's coordinates."""

    forward: np.ndarray  # (3,) unit, out of the face
    up: np.ndarray  # (3,) unit, head up
    symmetry_error: float  # [mm] mean distance of the mirrored samples to the surface
    snapped: bool  # the frame is an axis-aligned one (within SNAP_DEG of the found one)

    @property
    def rotation(self) -> np.ndarray:
        """R (3, 3) taking file coordinates to the head frame: rows (left = up x forward, up, forward)."""
        return np.stack([np.cross(self.up, self.forward), self.up, self.forward])

    @property
    def angle_deg(self) -> float:
        """The angle of the rotation from the file's frame to the head frame [deg]."""
        return _angle_deg(self.rotation)


def _angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def find_orientation(face: FaceMesh, *, device=None) -> FaceOrientation:
    """The forward and up directions of ``face`` from its geometry (see the module docstring).

    Raises :class:`~warpmask.face.mesh.FaceInputError` where the scan has no direction it looks
    along (its normals cancel) or no profile to tell up from down."""
    v, t = face.vertices, face.triangles
    piece, mean = _mean_normal(face)
    if np.linalg.norm(mean) < MIN_MEAN_NORMAL:
        raise FaceInputError(
            f"{face.source or face.name}: cannot tell which way the face looks (its normals cancel: a closed head or "
            "a surface wound both ways); give [alignment] normal and up in the scene (out of the face, head up)"
        )
    forward = _unit(mean)
    query = FaceQuery(face, device)
    rng = np.random.default_rng(0)
    own = np.unique(t[piece])
    samples = v[rng.choice(own, size=min(SAMPLES, len(own)), replace=False)]
    lateral, offset, error = _symmetry_plane(query, samples, forward)
    forward = _unit(forward - (forward @ lateral) * lateral)
    up = _up(query, samples, forward, lateral, offset, face)
    frame = np.stack([np.cross(up, forward), up, forward])
    snapped = _snap(frame)
    if snapped is not None:
        frame = snapped
    return FaceOrientation(forward=frame[2], up=frame[1], symmetry_error=error, snapped=snapped is not None)


def _mean_normal(face: FaceMesh) -> tuple[np.ndarray, np.ndarray]:
    """The triangles the directions are read from (:func:`_face_piece`) and their area-weighted
    mean unit normal (its length: 1 for a flat piece, 0 where the normals cancel)."""
    v, t = face.vertices, face.triangles
    cross = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    piece = _face_piece(t, np.linalg.norm(cross, axis=1))
    area = np.linalg.norm(cross[piece], axis=1).sum()
    return piece, cross[piece].sum(axis=0) / max(area, 1e-300)


def _face_piece(triangles: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """The triangles (bool mask) the directions are read from: all of them for a scan in one piece;
    for one in several (a face with a separate neck or back of the head), its largest open piece
    by area (a closed piece has no direction it looks along, and the face is the open one)."""
    import trimesh

    labels = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(triangles), len(triangles))
    if labels.max() == 0:
        return np.ones(len(triangles), dtype=bool)
    best, best_area = None, -1.0
    for label in range(labels.max() + 1):
        mask = labels == label
        edges = np.sort(
            np.concatenate([triangles[mask][:, [0, 1]], triangles[mask][:, [1, 2]], triangles[mask][:, [2, 0]]]), axis=1
        )
        _, counts = np.unique(edges, axis=0, return_counts=True)
        open_piece = (counts == 1).any()  # a boundary edge: the piece is not closed
        if open_piece and areas[mask].sum() > best_area:
            best, best_area = mask, areas[mask].sum()
    return best if best is not None else np.ones(len(triangles), dtype=bool)


def _mirror_error(query: FaceQuery, samples: np.ndarray, normal: np.ndarray, offset: float) -> float:
    mirrored = samples - 2.0 * (samples @ normal - offset)[:, None] * normal
    phi, _, rim = query.signed_distance(mirrored, max_dist=MIRROR_CAP_MM)
    return float(np.where(rim, MIRROR_CAP_MM, np.minimum(np.abs(phi), MIRROR_CAP_MM)).mean())


def _symmetry_plane(query: FaceQuery, samples: np.ndarray, forward: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The plane containing ``forward`` across which the samples mirror best: (normal, offset, error)."""
    e1 = _unit(np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(forward, e1)

    def normal(theta):
        return np.cos(theta) * e1 + np.sin(theta) * e2

    def best_offset(n, centre, span, step):
        offsets = centre + np.arange(-span, span + 0.5 * step, step)
        scores = [_mirror_error(query, samples, n, d) for d in offsets]
        k = int(np.argmin(scores))
        return offsets[k], scores[k]

    candidates = []
    for theta in np.radians(np.arange(0.0, 180.0, 10.0)):
        n = normal(theta)
        d, score = best_offset(n, float(np.median(samples @ n)), 15.0, 5.0)
        candidates.append((score, theta, d))
    score, theta, d = min(candidates)
    for span, step in ((np.radians(10.0), np.radians(2.0)), (np.radians(2.0), np.radians(0.5))):
        local = []
        for th in theta + np.arange(-span, span + 0.5 * step, step):
            n = normal(th)
            dd, s = best_offset(n, d, 5.0, 1.0)
            local.append((s, th, dd))
        score, theta, d = min(local)
    return normal(theta), float(d), float(score)


def _up(
    query: FaceQuery, samples: np.ndarray, forward: np.ndarray, lateral: np.ndarray, offset: float, face: FaceMesh
) -> np.ndarray:
    """The head-up direction in the symmetry plane (see the module docstring, step 3)."""
    profile = _midline(face, query, samples, lateral, offset, forward)
    if profile is None:
        raise FaceInputError(
            f"{face.source or face.name}: no midline profile found to tell up from down; give [alignment] normal and "
            "up in the scene"
        )
    down = _down_side(profile.z, profile.tip)
    if down == 0:
        raise FaceInputError(
            f"{face.source or face.name}: cannot tell up from down (no lip below a nose in the midline profile); give "
            "[alignment] normal and up in the scene"
        )
    return -down * profile.axis


@dataclass(frozen=True)
class _Midline:
    """A midline profile: front depths ``z`` [mm] (running median) at heights ``s`` [mm] along
    ``axis`` from ``centre`` [mm], its nose tip's index and how far it stands [mm] (:func:`_nose_tip`)."""

    s: np.ndarray
    z: np.ndarray
    axis: np.ndarray
    centre: np.ndarray
    tip: int
    stand: float

    def tip_point(self, view: np.ndarray) -> np.ndarray:
        return self.centre + self.s[self.tip] * self.axis + self.z[self.tip] * view


def _midline(
    face: FaceMesh, query: FaceQuery, samples: np.ndarray, lateral: np.ndarray, offset: float, view: np.ndarray
) -> _Midline | None:
    """The midline profile of ``face`` in its symmetry plane (normal ``lateral``, ``offset`` [mm])
    seen along ``-view`` (in the plane), over the heights the ``samples`` span; None where fewer
    than 30 % of its rays see skin."""
    centre = samples.mean(axis=0)
    centre = centre - (centre @ lateral - offset) * lateral  # onto the plane
    axis = _unit(np.cross(lateral, view))
    heights = (samples - centre) @ axis
    s = np.arange(heights.min(), heights.max() + 0.25, PROFILE_STEP_MM)
    frame = np.stack([lateral, axis, view])
    z = front_depth(face, query, centre, frame, np.column_stack([np.zeros_like(s), s]))
    if np.isfinite(z).sum() < 0.3 * z.size:
        return None
    z = _running_median(z, 5)
    tip, stand = _nose_tip(z, s, lambda xy: front_depth(face, query, centre, frame, xy))
    return _Midline(s=s, z=z, axis=axis, centre=centre, tip=tip, stand=stand)


def _down_side(z: np.ndarray, tip: int) -> int:
    """Which side of the nose tip ``tip`` of the profile ``z`` (samples ``PROFILE_STEP_MM`` apart) is
    down: +1 the side of rising index, -1 the other, 0 where neither cue tells (see the module
    docstring, step 3)."""
    steps = int(REBOUND_WINDOW_MM / PROFILE_STEP_MM)
    near = int(COLUMELLA_MM / PROFILE_STEP_MM)
    rebound, drop = {}, {}
    for sign in (1, -1):
        side = z[tip::sign][: steps + 1]
        side = side[np.isfinite(side)]
        rebound[sign] = float(np.max(side - np.minimum.accumulate(side))) if side.size > 1 else 0.0
        drop[sign] = float(z[tip] - np.min(side[: near + 1])) if side.size > 1 else 0.0
    if abs(rebound[1] - rebound[-1]) >= MIN_REBOUND_MM:
        # The lips rise again below the hollow under the nose: that side is down.
        return 1 if rebound[1] > rebound[-1] else -1
    if abs(drop[1] - drop[-1]) >= MIN_COLUMELLA_DIFFERENCE_MM:
        # A flat upper lip that does not rise again: below the tip the profile falls steeply
        # (the columella), above it the nasal dorsum falls gently.
        return 1 if drop[1] > drop[-1] else -1
    near, far = (int(round(d / PROFILE_STEP_MM)) for d in DORSUM_MM)
    fall = {sign: z[tip + sign * near] - z[tip + sign * far] for sign in (1, -1) if 0 <= tip + sign * far < z.size}
    if len(fall) == 2 and np.isfinite([*fall.values()]).all() and abs(fall[1] - fall[-1]) >= MIN_DORSUM_DIFFERENCE_MM:
        # A lip rolled in, neither rising again nor leaving the columella steeper than a long
        # nose's dorsum: past the columella's reach, the dorsum still falls toward the sellion
        # where below the nose the profile has levelled out over the lip.
        return -1 if fall[1] > fall[-1] else 1
    return 0


def _nose_tip(z: np.ndarray, s: np.ndarray, depth) -> tuple[int, float]:
    """The index of the nose tip in the midline profile ``z`` at heights ``s`` [mm]: of the peaks
    that stand at least ``MIN_PEAK_DROP_MM`` above the profile to both sides within
    ``PROMINENCE_WINDOW_MM``, the one that stands farthest in front of the skin
    ``NOSE_HALF_WIDTH_MM`` to either side of it (``depth``: the front depth at (lateral, height)
    offsets (K, 2) [mm]).  A forward direction pitched a few degrees can lift a chin, or a pursed,
    shrugged or funnelled lip, as far forward as the nose along the midline; but lips and chin are
    wide and the nose is narrow, and the pitch does not tilt a line across the face.  Returns the
    index and how far the tip stands in front of the skin beside it [mm] (0 with no peak)."""
    window = int(PROMINENCE_WINDOW_MM / PROFILE_STEP_MM)
    peaks = []
    for i in np.flatnonzero(np.isfinite(z)):
        left, right = z[max(i - window, 0) : i], z[i + 1 : i + 1 + window]
        if not (np.isfinite(left).any() and np.isfinite(right).any()):
            continue
        if z[i] >= np.nanmax(z[max(i - 2, 0) : i + 3]) and min(z[i] - np.nanmin(left), z[i] - np.nanmin(right)) >= (
            MIN_PEAK_DROP_MM
        ):
            peaks.append(int(i))
    if not peaks:
        return int(np.nanargmax(z)), 0.0
    peaks = np.array(peaks)
    xy = np.concatenate(
        [np.column_stack([np.full(len(peaks), d), s[peaks]]) for d in (-NOSE_HALF_WIDTH_MM, NOSE_HALF_WIDTH_MM)]
    )
    sides = depth(xy).reshape(2, -1)
    stand = z[peaks] - np.nanmax(np.where(np.isfinite(sides), sides, -np.inf), axis=0)  # a side unseen: behind
    best = int(np.argmax(stand))
    return int(peaks[best]), float(stand[best])


def _running_median(z: np.ndarray, width: int) -> np.ndarray:
    """The median of each ``width`` neighbours (NaN where all are NaN): 0.5 mm noise does not make a rebound."""
    pad = width // 2
    padded = np.pad(z, pad, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, width)
    out = np.full(z.shape, np.nan)
    finite = np.isfinite(windows).any(axis=1)
    out[finite] = np.nanmedian(windows[finite], axis=1)
    return out


def _snap(frame: np.ndarray) -> np.ndarray | None:
    """The axis-aligned rotation (a signed permutation, det +1) within SNAP_DEG of ``frame``, or None."""
    best, angle = None, SNAP_DEG
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) < 0.0:
                continue
            a = _angle_deg(m @ frame.T)
            if a < angle:
                best, angle = m, a
    return best


def closed_scan_view(face: FaceMesh, *, device=None) -> tuple[np.ndarray, np.ndarray]:
    """The direction a closed scan (a whole head, a bust), whose normals cancel, is seen from the
    front, to within ``CLOSED_VIEW_STEP_DEG``, and its nose tip [mm] (see the module docstring,
    step 0).

    Raises :class:`~warpmask.face.mesh.FaceInputError` where no side of it shows a nose."""
    label = face.source or face.name
    v = face.vertices
    query = FaceQuery(face, device)
    rng = np.random.default_rng(0)
    samples = v[rng.choice(len(v), size=min(SAMPLES, len(v)), replace=False)]
    # The sagittal plane contains two of the head's principal axes (up, and front to back): of
    # the planes containing each axis, the one the scan mirrors best across.
    axes = np.linalg.svd(samples - samples.mean(axis=0), full_matrices=False)[2]
    lateral, offset, _ = min((_symmetry_plane(query, samples, a) for a in axes), key=lambda plane: plane[2])
    e1 = _unit(np.cross(lateral, axes[0] if abs(axes[0] @ lateral) < 0.9 else axes[1]))
    e2 = np.cross(lateral, e1)
    best = (0.0, None, None)
    for phi in np.radians(np.arange(0.0, 360.0, CLOSED_VIEW_STEP_DEG)):
        view = np.cos(phi) * e1 + np.sin(phi) * e2
        profile = _midline(face, query, samples, lateral, offset, view)
        # A nose has a lip or a columella below it, and stands no more than a nose can (an edge of
        # the scan seen end-on can stand farther).
        if (
            profile is not None
            and best[0] < profile.stand <= MAX_NOSE_STAND_MM
            and _down_side(profile.z, profile.tip) != 0
        ):
            best = (profile.stand, view, profile.tip_point(view))
    stand, view, tip = best
    if stand < MIN_NOSE_STAND_MM:
        raise FaceInputError(
            f"{label}: cannot tell which way the face looks (a closed surface, and no side of it shows a nose); give "
            "[alignment] normal and up in the scene (out of the face, head up)"
        )
    return view, tip


def _cropped(face: FaceMesh, view: np.ndarray, tip: np.ndarray) -> tuple[FaceMesh, str]:
    """``face`` cropped to its largest connected piece of skin within ``FACE_DEPTH_MM`` behind the
    nose tip ``tip`` [mm] along ``view`` and within ``FACE_RADIUS_MM`` of it, and a note."""
    import trimesh

    v, t = face.vertices, face.triangles
    centres = v[t].mean(axis=1)
    near = ((centres - tip) @ view >= -FACE_DEPTH_MM) & (np.linalg.norm(centres - tip, axis=1) <= FACE_RADIUS_MM)
    kept = np.flatnonzero(near)
    labels = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(t[kept]), len(kept))
    kept = kept[labels == np.argmax(np.bincount(labels))]  # the skin around the nose, not a bit of an ear
    used, triangles = np.unique(t[kept], return_inverse=True)
    cropped = replace(face, vertices=v[used], triangles=triangles.reshape(-1, 3).astype(t.dtype))
    note = (
        f"{face.source or face.name}: a closed surface (a whole head or a bust), cropped to its face: the "
        f"{len(kept)} of {len(t)} triangles within {FACE_DEPTH_MM:.0f} mm behind and {FACE_RADIUS_MM:.0f} mm of the "
        f"nose tip seen from {np.round(view, 2).tolist()}"
    )
    return cropped, note


def orient_face(face: FaceMesh, *, device=None) -> FaceMesh:
    """``face`` in the head frame: a closed scan cropped to its face (:func:`closed_scan_view`),
    then rotated about the origin where its found frame (:func:`find_orientation`) is more than
    ``ROTATE_ABOVE_DEG`` from the file's, with the rotation and a note recorded on the mesh; else
    ``face`` itself."""
    crop_note = None
    if np.linalg.norm(_mean_normal(face)[1]) < MIN_MEAN_NORMAL:
        closed = face
        view, tip = closed_scan_view(closed, device=device)
        face, _ = _cropped(closed, view, tip)
        # The first crop is seen from a view a step apart from the face's: cropped again from the
        # direction that crop looks along, the face is cut as an open scan of it would be.
        face, crop_note = _cropped(closed, find_orientation(face, device=device).forward, tip)
    found = find_orientation(face, device=device)
    if found.angle_deg <= ROTATE_ABOVE_DEG:
        return face if crop_note is None else replace(face, orientation_note=crop_note)
    r = found.rotation
    note = (
        (f"{crop_note}; " if crop_note else "")
        + f"{face.source or face.name}: the scan looks along {np.round(found.forward, 3).tolist()} with up "
        f"{np.round(found.up, 3).tolist()} (found from its symmetry plane and nose); turned by "
        f"{found.angle_deg:.0f} deg into the head frame (+Z out of the face, +Y up)"
        + (" (an axis-aligned frame)" if found.snapped else "")
        + '; give [alignment] normal and up, or [face] orientation = "as-is", to keep the file\'s frame'
    )
    return replace(
        face, vertices=face.vertices @ r.T, triangles=face.triangles.copy(), rotation=r, orientation_note=note
    )
