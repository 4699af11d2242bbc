"""A scan with 1 mm of noise on every vertex (a phone's depth scan): its midline profile is too
rough to read the landmarks from, so they are read from a smoothed copy, and they land near the
shared reference landmarks."""

from __future__ import annotations

import json

import numpy as np
import trimesh

from warpmask.commands.placement import setup_scene
from warpmask.face.landmarks import Landmarks
from warpmask.io.scene import scene_from_mapping


def _setup(path):
    scene = scene_from_mapping(
        {"scene": {"name": "noisy"}, "face": {"path": str(path)}, "cushion": {"template": "full-face"}}
    )
    return setup_scene(scene, device="cpu")


def test_a_noisy_scan_is_placed_through_landmarks_read_from_a_smoothed_copy(tmp_path, faces_dir):
    mesh = trimesh.load(faces_dir / "ict_id01_neutral.ply", process=False)
    noisy = mesh.vertices + np.random.default_rng(0).normal(scale=1.0, size=mesh.vertices.shape)
    path = tmp_path / "noisy.ply"
    trimesh.Trimesh(noisy, mesh.faces, process=False).export(path)
    assert _setup(faces_dir / "ict_id01_neutral.ply").face.landmark_note is None
    rough = _setup(path)
    assert "smoothed copy of the scan" in rough.face.landmark_note and "noisy.ply" in rough.face.landmark_note
    assert np.allclose(rough.face.vertices, noisy)  # the contact keeps the scan as it is
    # Against the shared reference landmarks, with the clean detection's tolerances
    # (tests/test_landmarks.py) but for the nose tip (the most forward vertex of the smoothed
    # copy: 3 mm) and the sellion, the deepest point of a shallow valley, which 1 mm of noise moves
    # along the bridge (10 mm; the clean detection's sellion is within 5 mm of the reference).
    gt = json.loads((faces_dir / "landmarks.json").read_text())["files"]["ict_id01_neutral"]["landmarks"]
    reference = Landmarks.from_mapping({k: v for k, v in gt.items() if k != "menton_chin_bottom"}).to_mapping()
    tolerance = {
        "nose_tip": 3.0,
        "sellion": 10.0,
        "subnasale": 5.0,
        "pogonion": 5.0,
        "mouth_right": 9.0,
        "mouth_left": 9.0,
    }
    found = rough.landmarks.to_mapping()
    for name, tol in tolerance.items():
        assert np.linalg.norm(np.asarray(found[name]) - np.asarray(reference[name])) < tol, name
