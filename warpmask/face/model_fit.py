"""Landmarks read from a linear morphable face model fitted to a scan: the fallback where the
scan's midline profile cannot be read (an open or pursed mouth, a dimpled chin, holes on the
midline).

The model (``.npz``, mm, the layout of the ICT-FaceKit model) holds ``mean`` (V, 3),
``identity_basis`` (K, V, 3) (the change per unit weight, weights ~ N(0, 1)), ``triangles`` (T, 3),
``nose_tip_vertex``, ``sellion_vertex`` and ``landmark68_vertices`` (68,), and optionally
``narrow_face_vertex_count`` (the vertices of the face's front come first); an expression file
adds ``expression_basis`` (E, V, 3) (the change at weight 1, weights in [0, 1]) and
``expression_names`` (E,).

:func:`fit_face_model` is an iterative closest point fit, point to plane: the model's nose tip is
put on the scan's from several starts (:data:`START_OFFSETS_MM`, :data:`START_JAW`), each refined by
its rigid pose alone, and the closest start goes on to :data:`ITERATIONS` rounds of pose and shape
(the identity alone for the first :data:`IDENTITY_ROUNDS`).  Each round takes the closest scan
point of every front vertex of the model, keeps the pairs within the trim distance
(:data:`TRIM_MM`, shrinking) and not on the scan's open rim, and solves for a small rotation, a
shift and the weights in one linearised ridge solve (the prior :data:`PRIOR_MM2`; expression
weights clipped to [0, 1]).  The landmarks are the model's landmark vertices, each moved to its
closest scan point.  A fit that leaves fewer than :data:`MIN_INLIERS` of the front vertices on the
scan, or an RMS distance above :data:`MAX_RMS_MM`, is an error, not a result.

On the shared faces it reads the landmarks within about 5 mm of their reference (``tests/test_model_fit.py``):
a fallback that places the template, not a measurement.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from warpmask.face.distance import FaceQuery
from warpmask.face.landmarks import LandmarkError, Landmarks, detect_landmarks, face_frame, nose_tip_index
from warpmask.face.mesh import FaceMesh, face_from_arrays

#: Landmarks given by vertex index in the model file.
MODEL_LANDMARKS = {"nose_tip": "nose_tip_vertex", "sellion": "sellion_vertex"}
#: 68-point (Multi-PIE) indices: subnasale (33), the subject's right (48) and left (54) mouth corners.
LANDMARK68 = {"subnasale": 33, "mouth_right": 48, "mouth_left": 54}
#: Starts of the fit: the model's nose tip on the scan's, shifted up by each of these [mm] (the
#: scan's most forward point can be a pursed lip) ...
START_OFFSETS_MM = (0.0, 20.0, 40.0)
#: ... each with the model's ``jawOpen`` at these weights (where it has one): an open jaw is too far
#: from a closed one for the closest points to find.
START_JAW = (0.0, 0.5, 1.0)
#: ... each refined by this many rounds of the pose alone; the closest start goes on to
#: ``ITERATIONS`` rounds of pose and shape.
RIGID_ROUNDS = 8
#: Rounds of the closest-point fit and the trim distance of each [mm] (wide first, then tight).
ITERATIONS = 30
TRIM_MM = (20.0, 5.0)
#: The weights' prior, per pair of points kept [mm² per unit weight²]: a weight of 1 (one standard
#: deviation of an identity shape, a full expression) costs as much as this squared distance over
#: every pair, so the shape follows what the whole front shows, not a patch of it.
PRIOR_MM2 = (0.02, 0.02)  # identity, expression
#: Rounds of the shape fit that fit the identity alone, before the expressions join.
IDENTITY_ROUNDS = 10
#: A fit is accepted with at least this fraction of the front vertices on the scan ...
MIN_INLIERS = 0.5
#: ... and an RMS distance of those at most this [mm].
MAX_RMS_MM = 2.0


class _NoFit(Exception):
    """Too few of the model's vertices near the scan to go on (the message says how many)."""


class FaceModelError(ValueError):
    """A face model file cannot be read (the message names the file and what is missing)."""


@dataclass(frozen=True, kw_only=True)
class FaceModel:
    """A linear morphable face model [mm] and the vertex of each landmark of :class:`Landmarks`."""

    name: str
    mean: np.ndarray  # (V, 3) [mm]
    basis: np.ndarray  # (K + E, V, 3) [mm per unit weight]: identity, then expression shapes
    identity_count: int  # K
    triangles: np.ndarray  # (T, 3) int
    front: np.ndarray  # (V,) bool: the vertices of the face's front, fitted to a scan
    landmark_vertices: dict  # Landmarks name -> vertex index
    expression_names: tuple = ()  # (E,) the expression shapes' names

    @property
    def expression_count(self) -> int:
        return len(self.basis) - self.identity_count

    def vertices(self, weights: np.ndarray) -> np.ndarray:
        """The model's vertices (V, 3) [mm] at ``weights`` (K + E,)."""
        return self.mean + np.tensordot(weights, self.basis, axes=1)


@functools.lru_cache(maxsize=2)
def load_face_model(path, expressions=None) -> FaceModel:
    """The model file ``path`` and, where given, the expression file ``expressions`` (see the module).
    Kept for the next call with the same paths (a batch places every face through one model; its
    arrays are not to be written to).

    The pogonion has no vertex in the file: it is detected once on the mean face and carried to
    every fit by its nearest vertex (the fits share the mean's topology)."""
    path = Path(path)
    try:
        data = np.load(path)
        mean = data["mean"].astype(np.float64)
        basis = data["identity_basis"].astype(np.float64)  # once, not per use (the file stores float16)
        triangles = data["triangles"].astype(np.int32)
        index = {k: int(data[v]) for k, v in MODEL_LANDMARKS.items()}
        l68 = data["landmark68_vertices"]
        index.update({k: int(l68[i]) for k, i in LANDMARK68.items()})
        front_count = int(data["narrow_face_vertex_count"]) if "narrow_face_vertex_count" in data else len(mean)
    except (OSError, KeyError, ValueError, IndexError) as exc:
        raise FaceModelError(
            f"{path}: not a face model with mean, identity_basis, triangles, nose_tip_vertex, sellion_vertex "
            f"and landmark68_vertices ({exc})"
        ) from None
    if basis.ndim != 3 or basis.shape[1:] != mean.shape or triangles.max() >= len(mean):
        raise FaceModelError(f"{path}: identity_basis {basis.shape} and triangles do not match mean {mean.shape}")
    identity_count = len(basis)
    names = ()
    if expressions is not None:
        try:
            edata = np.load(expressions)
            ebasis = edata["expression_basis"].astype(np.float64)
            names = tuple(str(n) for n in edata["expression_names"])
        except (OSError, KeyError, ValueError) as exc:
            raise FaceModelError(f"{expressions}: no expression_basis and expression_names ({exc})") from None
        if ebasis.shape[1:] != mean.shape or len(names) != len(ebasis):
            raise FaceModelError(
                f"{expressions}: expression_basis {ebasis.shape} and {len(names)} expression_names do not match "
                f"{path}'s mean {mean.shape}"
            )
        basis = np.concatenate([basis, ebasis])
    chin = detect_landmarks(face_from_arrays(mean, triangles, name=f"{path.stem} mean")).pogonion
    index["pogonion"] = int(np.argmin(np.linalg.norm(mean - chin, axis=1)))
    front = np.arange(len(mean)) < front_count
    return FaceModel(
        name=path.name,
        mean=mean,
        basis=basis,
        identity_count=identity_count,
        triangles=triangles,
        front=front,
        landmark_vertices=index,
        expression_names=names,
    )


@dataclass(frozen=True, kw_only=True)
class ModelFit:
    """The outcome of :func:`fit_face_model`: landmarks on the scan [mm], the weights (K + E,),
    the RMS distance [mm] and fraction of the model's front vertices that fit the scan."""

    landmarks: Landmarks
    weights: np.ndarray
    rms_mm: float
    inliers: float

    def note(self, model: FaceModel) -> str:
        return (
            f"the face model {model.name} fitted to the scan (RMS {self.rms_mm:.2f} mm over "
            f"{100 * self.inliers:.0f} % of its front)"
        )


def fit_face_model(
    model: FaceModel, face: FaceMesh, *, forward=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0), device=None
) -> ModelFit:
    """Fit ``model`` to the scan ``face`` (its frame given by ``forward`` and ``up``, as for
    :func:`warpmask.face.landmarks.detect_landmarks`) and read the landmarks from it (see the module).

    Raises :class:`LandmarkError` where the model does not fit the scan."""
    label = str(face.source) if face.source is not None else face.name
    frame = face_frame(forward, up)  # rows: the model's x (left), y (up), z (out) in the scan
    upv = frame[1]
    query = FaceQuery(face, device)
    tip = face.vertices[nose_tip_index(face.vertices @ frame.T, label)]
    front = np.flatnonzero(model.front)
    basis = model.basis[:, front].transpose(1, 2, 0)  # (F, 3, K + E)
    mean = model.mean[front]
    best, why = None, None
    jaw = (
        model.identity_count + model.expression_names.index("jawOpen") if "jawOpen" in model.expression_names else None
    )
    starts = [(o, j) for o in START_OFFSETS_MM for j in (START_JAW if jaw is not None else (0.0,))]
    for offset, opening in starts:  # the scan's nose tip may be a lip pushed forward, its jaw open
        rotation = frame.T  # model coordinates to scan coordinates
        shift = tip + offset * upv - rotation @ model.mean[model.landmark_vertices["nose_tip"]]
        weights = np.zeros(len(model.basis))
        if jaw is not None:
            weights[jaw] = opening
        try:
            for _ in range(RIGID_ROUNDS):
                rotation, shift, weights, rms = _round(query, mean, basis, rotation, shift, weights, model, 0.0, False)
        except _NoFit as exc:
            why = exc
            continue
        if best is None or rms < best[3]:
            best = (rotation, shift, weights, rms)
    try:
        if best is None:
            raise why
        rotation, shift, weights, _ = best
        for round_ in range(ITERATIONS):
            trim = TRIM_MM[0] + (TRIM_MM[1] - TRIM_MM[0]) * min(1.0, round_ / (0.5 * ITERATIONS))
            shape = "identity" if round_ < IDENTITY_ROUNDS else "all"
            rotation, shift, weights, _ = _round(query, mean, basis, rotation, shift, weights, model, trim, shape)
    except _NoFit as exc:
        raise LandmarkError(f"{label}: the face model {model.name} does not fit the scan: {exc}") from None
    points = (mean + basis @ weights) @ rotation.T + shift
    phi, closest, rim = query.signed_distance(points, max_dist=TRIM_MM[1])
    keep = ~rim & (np.abs(phi) < TRIM_MM[1])
    rms = float(np.sqrt(np.mean(phi[keep] ** 2))) if keep.any() else np.inf
    inliers = float(keep.mean())
    if inliers < MIN_INLIERS or rms > MAX_RMS_MM:
        raise LandmarkError(
            f"{label}: the face model {model.name} does not fit the scan: {100 * inliers:.0f} % of its front within "
            f"{TRIM_MM[1]:.0f} mm at an RMS of {rms:.2f} mm (needs {100 * MIN_INLIERS:.0f} % and {MAX_RMS_MM} mm); "
            "give the [landmarks] in the scene"
        )
    fitted = model.vertices(weights) @ rotation.T + shift
    names = list(model.landmark_vertices)
    _, on_scan, _ = query.signed_distance(fitted[[model.landmark_vertices[k] for k in names]])
    return ModelFit(
        landmarks=Landmarks(**dict(zip(names, on_scan, strict=True))), weights=weights, rms_mm=rms, inliers=inliers
    )


def _round(query, mean, basis, rotation, shift, weights, model, trim, shape):
    """One closest-point round, point to plane: the rigid pose (a small rotation about the points'
    centroid and a shift) and, with ``shape``, the weights, by one linearised ridge solve.  ``trim``
    [mm] (0: :data:`TRIM_MM`'s first) bounds the pairs kept.  Returns the new pose, weights and the
    RMS distance [mm] of the pairs kept."""
    trim = trim or TRIM_MM[0]
    points = (mean + basis @ weights) @ rotation.T + shift
    phi, closest, rim = query.signed_distance(points, max_dist=trim)
    keep = ~rim & (np.abs(phi) < trim)
    if keep.sum() < 3 * len(weights):
        raise _NoFit(f"{keep.sum()} of its {len(points)} front vertices come within {trim:.0f} mm of the scan")
    x, c = points[keep], closest[keep]
    n = np.where((np.linalg.norm(x - c, axis=1) > 1e-9)[:, None], x - c, 0.0)
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]
    centre = x.mean(axis=0)
    rigid = np.column_stack([np.cross(x - centre, n), n])  # n . (omega x (x - centre) + t)
    rows = [rigid]
    prior = [np.zeros(6)]
    free = slice(0, model.identity_count if shape == "identity" else len(weights))  # the expressions held, or not
    if shape:
        rows.append(np.einsum("fi,ij,fjk->fk", n, rotation, basis[keep][:, :, free]))
        per = np.full(len(weights), PRIOR_MM2[1])
        per[: model.identity_count] = PRIOR_MM2[0]
        prior.append(len(x) * per[free])
    a = np.column_stack(rows)
    b = -np.einsum("fi,fi->f", n, x - c)
    lam = np.concatenate(prior)
    w_now = np.concatenate([np.zeros(6), weights[free] if shape else []])
    step = np.linalg.solve(a.T @ a + np.diag(lam) + 1e-9 * np.eye(len(lam)), a.T @ b - lam * w_now)
    omega, t = step[:3], step[3:6]
    angle = np.linalg.norm(omega)
    k = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    turn = np.eye(3) + (np.sin(angle) / angle * k + (1 - np.cos(angle)) / angle**2 * k @ k if angle > 0 else 0.0)
    rotation, shift = turn @ rotation, turn @ (shift - centre) + centre + t
    if shape:
        weights = weights.copy()
        weights[free] += step[6:]
        weights[model.identity_count :] = np.clip(weights[model.identity_count :], 0.0, 1.0)
    return rotation, shift, weights, float(np.sqrt(np.mean(phi[keep] ** 2)))
