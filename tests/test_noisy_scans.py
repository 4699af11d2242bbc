"""Noisy scans (a phone's depth scan).  With 0.7 mm of noise on every vertex the midline profile
is too rough to read the landmarks from, so they are read from a smoothed copy, and they land
near the shared reference landmarks, while the cushion is pressed on the scan as it is; with 1 mm
the scan is too rough to press a cushion on, and a smoothed copy is the contact surface."""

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
    noisy = mesh.vertices + np.random.default_rng(0).normal(scale=0.7, size=mesh.vertices.shape)
    path = tmp_path / "noisy.ply"
    trimesh.Trimesh(noisy, mesh.faces, process=False).export(path)
    assert _setup(faces_dir / "ict_id01_neutral.ply").face.landmark_note is None
    rough = _setup(path)
    assert "smoothed copy of the scan" in rough.face.landmark_note and "noisy.ply" in rough.face.landmark_note
    assert rough.face.surface_note is None and np.allclose(rough.face.vertices, noisy)  # pressed on as it is
    # Against the shared reference landmarks, with the clean detection's tolerances
    # (tests/test_landmarks.py) but for the nose tip (the most forward vertex of the smoothed
    # copy: 3 mm) and the sellion, the deepest point of a shallow valley, which the noise moves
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


def test_a_rough_scan_is_pressed_on_a_smoothed_copy_and_its_fit_converges(tmp_path, faces_dir):
    # 1 mm of noise on the NIOSH headform (4.2 mm edges): the cushion pressed on the raw scan
    # meets bumps that are not skin and its fit stalls (relative residual 0.6 with this noise);
    # the scan's roughness says it is noisy, and the contact surface is a smoothed copy.
    from warpmask.commands.fit import fit, solver_settings
    from warpmask.commands.placement import ROUGH_MM, denoised
    from warpmask.face.mesh import load_face
    from warpmask.sim.solver import SolveStatus

    mesh = trimesh.load(faces_dir / "niosh_medium_face.ply", process=False)
    noisy = mesh.vertices + np.random.default_rng(1).normal(scale=1.0, size=mesh.vertices.shape)
    path = tmp_path / "noisy.ply"
    trimesh.Trimesh(noisy, mesh.faces, process=False).export(path)
    clean = load_face(faces_dir / "niosh_medium_face.ply")
    assert denoised(clean) is clean and clean.roughness < 0.2 * ROUGH_MM  # a clean scan is pressed as it is
    assert load_face(path).roughness > ROUGH_MM
    setup = _setup(path)
    assert "the scan is rough" in setup.face.surface_note and "noisy.ply" in setup.face.surface_note
    # The copy moves the scan's vertices by less than the noise moved them (the median length of
    # a 3-D Gaussian offset of 1 mm per axis is 1.54 mm): it takes out noise, not the face.
    moved = np.linalg.norm(setup.face.vertices - noisy, axis=1)
    assert np.median(moved) < 1.54
    result = fit(setup, solver_settings(setup.scene.solver))
    assert result.report.status == [SolveStatus.CONVERGED]
