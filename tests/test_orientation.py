"""Scans as they come: which way a scan looks, found from its geometry (warpmask.face.orientation),
and a scan exported in another axis convention turned into the head frame before the landmarks
are looked for."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from warpmask.commands.placement import scene_face, setup_scene
from warpmask.face.headform import HeadformSize, make_headform
from warpmask.face.mesh import FaceInputError, face_from_arrays, load_face
from warpmask.face.orientation import ROTATE_ABOVE_DEG, find_orientation, orient_face
from warpmask.io.scene import SceneError, scene_from_mapping

COARSE = {"n_u": 5, "n_t": 16, "n_h": 2}


def _rotation(axis, degrees: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    t = np.radians(degrees)
    return np.eye(3) + np.sin(t) * k + (1.0 - np.cos(t)) * (k @ k)


def _angle(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def _turned(face, r):
    return face_from_arrays(face.vertices @ r.T, face.triangles, name=face.name)


@pytest.fixture(scope="module")
def headform():
    return make_headform(HeadformSize.MEDIUM)


def test_a_face_in_the_head_frame_is_found_there_and_kept(headform):
    found = find_orientation(headform)
    assert found.snapped and found.angle_deg == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(found.forward, [0, 0, 1]) and np.allclose(found.up, [0, 1, 0])
    # Tilted less than the threshold: kept as it is (its frame is the scene's to say).
    tilted = _turned(headform, _rotation([0, 1, 0], 0.5 * ROTATE_ABOVE_DEG))
    assert orient_face(tilted).rotation is None


@pytest.mark.parametrize(
    "axis, degrees",
    [((1, 0, 0), 90.0), ((1, 0, 0), -90.0), ((0, 0, 1), 180.0), ((0, 1, 0), 90.0), ((1, 1, 1), 120.0)],
)
def test_a_scan_turned_by_quarter_turns_comes_back_exactly(headform, axis, degrees):
    """Z-up, Y-down, face-along-X exports: an axis-aligned frame, snapped, so the turned scan is
    the original to rounding."""
    r = _rotation(axis, degrees)
    back = orient_face(_turned(headform, r))
    assert back.rotation is not None and "turned by" in back.orientation_note
    assert np.allclose(back.rotation @ r, np.eye(3), atol=1e-12)
    assert np.allclose(back.vertices, headform.vertices, atol=1e-9)


def test_a_scan_at_any_angle_is_turned_to_within_a_few_degrees(headform):
    r = _rotation([1.0, 1.0, 0.0], 40.0)
    back = orient_face(_turned(headform, r))
    assert back.rotation is not None
    assert _angle(back.rotation @ r) < 12.0  # the mean normal's pitch is the residual


def test_every_shared_face_is_found_in_its_frame_and_comes_back_from_a_quarter_turn(faces_dir):
    """Each face in its own frame (+Z out, +Y up), and turned a quarter about X (up and forward both move)."""
    r = _rotation([1, 0, 0], 90.0)
    for path in sorted(faces_dir.glob("*.ply")):
        face = load_face(path)
        assert find_orientation(face).angle_deg == pytest.approx(0.0, abs=1e-9), face.name
        back = orient_face(_turned(face, r))
        assert back.rotation is not None and np.allclose(back.rotation @ r, np.eye(3), atol=1e-12), face.name


@pytest.mark.parametrize(
    ("seed", "sample", "shows"),
    [
        (1, 6, "funnel, cheek puff"),  # funnelled lips stand as far forward as the nose
        (1, 37, "upper lip up, pucker, funnel"),  # and pursed ones
        (2, 38, "squint"),  # a flat upper lip: no rebound below the nose, the columella tells
        # Lips rolled in: no rebound and a columella less than 4 mm steeper; the dorsum tells.
        (1, 129, "stretch, mouth sideways, eyes wide"),
        (1, 295, "dimple, lips roll in"),
    ],
)
def test_a_face_with_lips_as_far_forward_as_its_nose_is_found_upright(faces_dir, tmp_path, seed, sample, shows):
    from warpmask.commands.batch import sampled_faces

    job = sampled_faces(
        faces_dir / "ict_facekit_face_model.npz",
        sample + 1,
        seed=seed,
        out=tmp_path,
        expressions=faces_dir / "ict_facekit_face_expressions.npz",
        expression_scale=1.0,
    )[sample]
    assert job.source.endswith(f"(expressions: {shows})")
    face = load_face(job.path)
    found = find_orientation(face)
    assert found.angle_deg < ROTATE_ABOVE_DEG  # the file is in the head frame: kept, not turned upside down
    r = _rotation([0.3, 0.2, 1.0], 170.0)  # nearly upside down, off every axis
    turned = find_orientation(_turned(face, r))
    # Up, not down (180 degrees off), to within the mean normal's pitch (as above, under 12 degrees).
    assert np.degrees(np.arccos(np.clip(turned.up @ (r @ [0.0, 1.0, 0.0]), -1, 1))) < 12.0


def test_a_closed_surface_has_no_direction_it_looks_along():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    face = face_from_arrays(sphere.vertices, sphere.faces, name="sphere")
    with pytest.raises(FaceInputError, match=r"cannot tell which way the face looks .* \[alignment\] normal and up"):
        find_orientation(face)


def test_a_closed_whole_head_is_cropped_to_its_face_and_set_up_as_the_open_scan(faces_dir, tmp_path):
    from tools.robustness_study import closed_head

    mesh = trimesh.load(faces_dir / "ict_id01_neutral.ply", process=False)
    v, t = closed_head(mesh.vertices, mesh.faces)
    assert trimesh.Trimesh(v, t, process=False).is_watertight  # its normals cancel: no direction of its own
    tables = {"cushion": {"template": "full-face"}, "discretisation": COARSE}
    open_scan = setup_scene(scene_from_mapping({"face": {"path": str(faces_dir / "ict_id01_neutral.ply")}, **tables}))
    r = _rotation([1, 0, 0], 90.0)  # and exported Z-up
    for name, rotation in (("head.ply", np.eye(3)), ("head_z_up.ply", r)):
        path = tmp_path / name
        trimesh.Trimesh(v @ rotation.T, t, process=False).export(path)
        head = setup_scene(scene_from_mapping({"face": {"path": str(path)}, **tables}))
        assert "a closed surface (a whole head or a bust), cropped to its face" in head.face.orientation_note
        assert (head.face.rotation is None) == (name == "head.ply")
        if head.face.rotation is not None:
            assert np.allclose(head.face.rotation @ r, np.eye(3), atol=1e-12)
        # The crop keeps the front as scanned, so the landmarks are the open scan's.
        for key, value in open_scan.landmarks.to_mapping().items():
            assert np.allclose(head.landmarks.to_mapping()[key], value, atol=1e-6), key


def test_a_closed_surface_without_a_nose_is_an_error_naming_the_fix():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    face = face_from_arrays(sphere.vertices, sphere.faces, name="sphere")
    with pytest.raises(FaceInputError, match=r"a closed surface, and no side of it shows a nose.*\[alignment\] normal"):
        orient_face(face)


def test_a_scan_with_a_closed_back_of_the_head_is_read_from_its_open_face_piece(headform):
    # The face and, as a separate piece, a closed sphere behind it (the back of a head): all the
    # normals together nearly cancel, the face's own do not; turned a quarter, it comes back.
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=100.0)  # all normals together: 0.14 of one
    back = sphere.vertices + np.array([0.0, 20.0, -170.0])
    vertices = np.concatenate([headform.vertices, back])
    triangles = np.concatenate([headform.triangles, sphere.faces + len(headform.vertices)])
    whole = face_from_arrays(vertices, triangles, name="face and back of head")
    found = find_orientation(whole)
    assert found.angle_deg == pytest.approx(0.0, abs=1e-9)
    r = _rotation([1, 0, 0], 90.0)
    turned = orient_face(_turned(whole, r))
    assert turned.rotation is not None and np.allclose(turned.rotation @ r, np.eye(3), atol=1e-12)


def test_a_turned_scan_file_is_set_up_as_the_unturned_one_and_the_result_says_so(tmp_path, headform):
    r = _rotation([1, 0, 0], -90.0)  # a Z-up export: the face looks along -Y
    path = tmp_path / "z_up.ply"
    trimesh.Trimesh(headform.vertices @ r.T, headform.triangles, process=False).export(path)
    tables = {"cushion": {"template": "full-face"}, "discretisation": COARSE}
    turned = setup_scene(scene_from_mapping({"face": {"path": str(path)}, **tables}))
    plain = setup_scene(scene_from_mapping({"face": {"headform": "medium"}, **tables}))
    assert np.allclose(turned.face.rotation @ r, np.eye(3), atol=1e-12)
    for name, value in plain.landmarks.to_mapping().items():
        assert np.allclose(turned.landmarks.to_mapping()[name], value, atol=1e-6), name
    assert np.allclose(turned.design.control_points, plain.design.control_points, atol=1e-6)
    # As-is: the file's frame is kept (and the landmarks are not found in it).
    kept = scene_face(scene_from_mapping({"face": {"path": str(path), "orientation": "as-is"}, **tables}))
    assert kept.rotation is None
    with pytest.raises(SceneError, match=r"\[face\] orientation = 'sideways'; use auto"):
        scene_from_mapping({"face": {"path": str(path), "orientation": "sideways"}})
    # The command line notes it and the result records the rotation.
    import subprocess
    import sys

    scene = tmp_path / "z_up.toml"
    scene.write_text(
        f'[face]\npath = "{path.name}"\n[cushion]\ntemplate = "full-face"\n[discretisation]\n'
        + "\n".join(f"{k} = {v}" for k, v in COARSE.items())
        + "\n"
    )
    run = subprocess.run(
        [sys.executable, "-m", "warpmask.cli", "fit", str(scene), "--out", str(tmp_path / "fit")],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert "turned by 90 deg into the head frame" in run.stderr
    summary = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert np.allclose(np.array(summary["face_rotation"]) @ r, np.eye(3), atol=1e-12)
    assert "symmetry plane and nose" in summary["face_orientation_note"]
