"""Landmark detection from geometry, against the landmarks shipped with the shared faces.

Tolerances (3-D distance to ``faces/landmarks.json``, whose midline landmarks are geometric
definitions good to about +-2-3 mm, and whose ICT sellion is one fixed model vertex):

* nose tip: 0.01 mm (both are the most forward vertex);
* sellion, subnasale, pogonion: 5 mm on every face, MediaPipe included (measured: at most 3.8 mm,
  on flat nasal bridges where the deepest point is ill-defined);
* mouth corners: 9 mm per corner and 4.5 mm on average: they are an anthropometric estimate
  (0.47 x nasal height to each side of the midline at the mouth height; measured mean 3.6 mm,
  at most 8.4 mm on the ICT identity with the widest mouth for its nose).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from warpmask.face.distance import FaceQuery
from warpmask.face.landmarks import LandmarkError, Landmarks, detect_landmarks
from warpmask.face.mesh import FaceMesh, face_from_arrays, load_face

FACES = [
    "ict_mean_neutral",
    "ict_id01_neutral",
    "ict_id02_neutral",
    "ict_id03_neutral",
    "ict_id04_neutral",
    "ict_id05_neutral",
    "ict_id06_neutral",
    "ict_id07_neutral",
    "ict_id08_neutral",
    "ict_id09_neutral",
    "ict_id10_neutral",
    "ict_mean_jawopen050",
    "ict_id01_jawopen050",
    "ict_id02_jawopen100",
    "niosh_medium_face",
    "niosh_large_face",
    "mediapipe_canonical_face",
]
MIDLINE_TOL_MM = 5.0
CORNER_TOL_MM = 9.0
CORNER_MEAN_TOL_MM = 4.5


def _reference(faces_dir, name: str) -> Landmarks:
    gt = json.loads((faces_dir / "landmarks.json").read_text())["files"][name]["landmarks"]
    return Landmarks.from_mapping({k: v for k, v in gt.items() if k != "menton_chin_bottom"})


@pytest.fixture(scope="module")
def detections(faces_dir) -> dict[str, tuple[Landmarks, Landmarks]]:
    """Detected and reference landmarks of every shared face."""
    out = {}
    for name in FACES:
        path = faces_dir / f"{name}.ply"
        if not path.is_file():
            pytest.skip(f"{path} not found")
        out[name] = (detect_landmarks(load_face(path)), _reference(faces_dir, name))
    return out


def _error(a: Landmarks, b: Landmarks, field: str) -> float:
    return float(np.linalg.norm(getattr(a, field) - getattr(b, field)))


@pytest.mark.parametrize("name", FACES)
def test_detection_matches_reference(detections, name):
    found, ref = detections[name]
    assert _error(found, ref, "nose_tip") <= 0.01
    for field in ("sellion", "subnasale", "pogonion"):
        assert _error(found, ref, field) <= MIDLINE_TOL_MM, (field, getattr(found, field), getattr(ref, field))
    for field in ("mouth_right", "mouth_left"):
        assert _error(found, ref, field) <= CORNER_TOL_MM, (field, getattr(found, field), getattr(ref, field))
    assert found.mouth_right[0] < found.nose_tip[0] < found.mouth_left[0]  # right = -x


def test_mouth_corner_estimate_on_average(detections):
    errors = [_error(f, r, k) for f, r in detections.values() for k in ("mouth_right", "mouth_left")]
    assert np.mean(errors) <= CORNER_MEAN_TOL_MM


def test_face1_whole_head_not_at_origin(maskdesign_dir):
    face = load_face(maskdesign_dir / "data" / "human_face" / "face1.obj")
    lm = detect_landmarks(face)
    np.testing.assert_allclose(lm.nose_tip, [2.2336, 17.1012, 25.5710], atol=1e-3)
    rel = {k: np.asarray(v) - lm.nose_tip for k, v in lm.to_mapping().items()}
    assert 30 < rel["sellion"][1] < 50 and -30 < rel["sellion"][2] < -15
    assert -22 < rel["subnasale"][1] < -8 and -22 < rel["subnasale"][2] < -10
    assert -80 < rel["pogonion"][1] < -45 and -35 < rel["pogonion"][2] < -10
    width = rel["mouth_left"][0] - rel["mouth_right"][0]
    assert 40 < width < 60 and abs(rel["mouth_left"][0] + rel["mouth_right"][0]) < 5
    assert rel["pogonion"][1] < rel["mouth_left"][1] < rel["subnasale"][1]
    phi, _, _ = FaceQuery(face, "cpu").signed_distance(np.array(list(lm.to_mapping().values())))
    np.testing.assert_allclose(phi, 0.0, atol=1e-3)  # every landmark lies on the skin


def test_detection_follows_forward_and_up(faces_dir):
    """A rotated and moved face gives the rotated and moved landmarks."""
    face = load_face(faces_dir / "niosh_medium_face.ply")
    base = detect_landmarks(face)
    # forward -> +x, up -> +z, left -> +y; then move by an offset
    rot = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    offset = np.array([120.0, -40.0, 75.0])
    moved = FaceMesh(vertices=face.vertices @ rot.T + offset, triangles=face.triangles, name="moved")
    lm = detect_landmarks(moved, forward=(1.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    for name in Landmarks.names():
        np.testing.assert_allclose(getattr(lm, name), getattr(base, name) @ rot.T + offset, atol=0.01)


def test_mapping_round_trip_and_errors():
    values = {n: [float(i), 2.0 * i, -3.0] for i, n in enumerate(Landmarks.names())}
    lm = Landmarks.from_mapping(values)
    assert lm.to_mapping() == values
    aliased = dict(values)
    aliased["sellion_nasal_bridge"] = aliased.pop("sellion")
    assert Landmarks.from_mapping(aliased).to_mapping() == values
    with pytest.raises(ValueError, match=r"unknown \['menton'\], missing \['pogonion'\]"):
        Landmarks.from_mapping({**{k: v for k, v in values.items() if k != "pogonion"}, "menton": [0, 0, 0]})
    with pytest.raises(ValueError, match=r"landmark sellion must be 3 finite numbers"):
        Landmarks.from_mapping({**values, "sellion": [0.0, np.nan, 0.0]})


def _plate() -> FaceMesh:
    x, y = np.meshgrid(np.linspace(-80, 80, 41), np.linspace(-100, 100, 51))
    v = np.column_stack([x.ravel(), y.ravel(), -(x.ravel() ** 2) / 400.0])
    i = np.arange(v.shape[0]).reshape(51, 41)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return face_from_arrays(v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])]), name="plate")


def test_fails_clearly_without_a_face():
    message = r"^plate: cannot find the subnasale: .* in the midline profile below the nose; check forward/up"
    with pytest.raises(LandmarkError, match=message):
        detect_landmarks(_plate())


def test_fails_clearly_without_a_chin(faces_dir):
    face = load_face(faces_dir / "niosh_medium_face.ply")
    keep = (face.vertices[face.triangles][:, :, 1] > -58.0).all(axis=1)  # cut through the chin
    cut = FaceMesh(vertices=face.vertices, triangles=face.triangles[keep], name="no_chin")
    with pytest.raises(LandmarkError, match=r"^no_chin: cannot find the pogonion: the midline profile ends"):
        detect_landmarks(cut)


@pytest.mark.parametrize("name", ["ict_id01_neutral", "niosh_medium_face"])
def test_a_hole_in_the_forehead_leaves_the_sellion_where_it_was(faces_dir, name):
    # A hole of 10 or 20 mm 70 mm above the nose tip, above the sellion: the profile's chord and
    # the sellion's window end below it; a hole on the nasal bridge still stops with a clear error.
    face = load_face(faces_dir / f"{name}.ply")
    clean = detect_landmarks(face)

    def holed(height: float, radius: float = 10.0) -> FaceMesh:
        centre = face.vertices[np.argmin(np.linalg.norm(face.vertices - [0.0, height, -20.0], axis=1))]
        keep = np.linalg.norm(face.vertices[face.triangles].mean(axis=1) - centre, axis=1) > radius
        return FaceMesh(vertices=face.vertices, triangles=face.triangles[keep], name=f"{name}_holed")

    for radius in (10.0, 20.0):  # the larger reaches 50 mm, into the sellion's window
        found = detect_landmarks(holed(70.0, radius))
        assert np.linalg.norm(found.sellion - clean.sellion) < 1.0, radius
    with pytest.raises(LandmarkError, match=r"cannot find the sellion: the nasal bridge has holes"):
        detect_landmarks(holed(30.0))
