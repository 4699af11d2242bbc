"""The face-model fallback for landmarks: the shared morphable model fitted to a scan reads the
landmarks where the scan's midline profile cannot be read, and says when it does not fit.

Tolerance: 5 mm, the scatter the profile detector itself allows its mouth-corner estimate
(``warpmask.face.landmarks``: individual faces scatter by about +-5 mm about the anthropometric
ratio); a fallback no worse than that places the template as well as the detector does."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from warpmask.commands.batch import sampled_faces
from warpmask.commands.placement import setup_scene
from warpmask.face.expressions import ExpressionSampler
from warpmask.face.landmarks import LandmarkError, Landmarks, detect_landmarks
from warpmask.face.mesh import face_from_arrays, load_face
from warpmask.face.model_fit import FaceModelError, fit_face_model, load_face_model
from warpmask.io.scene import SceneError, scene_from_mapping

TOLERANCE_MM = 5.0


@pytest.fixture(scope="module")
def model(faces_dir):
    return load_face_model(faces_dir / "ict_facekit_face_model.npz", faces_dir / "ict_facekit_face_expressions.npz")


def _distances(a: Landmarks, b: Landmarks) -> dict:
    return {k: float(np.linalg.norm(getattr(a, k) - getattr(b, k))) for k in a.to_mapping()}


def test_the_model_fitted_to_a_real_headform_reads_its_reference_landmarks(model, faces_dir):
    # The NIOSH headform is an average of real scans, not a face of the model: an honest fit.
    gt = json.loads((faces_dir / "landmarks.json").read_text())["files"]["niosh_medium_face"]["landmarks"]
    reference = Landmarks.from_mapping({k: v for k, v in gt.items() if k != "menton_chin_bottom"})
    fit = fit_face_model(model, load_face(faces_dir / "niosh_medium_face.ply"))
    assert max(_distances(fit.landmarks, reference).values()) < TOLERANCE_MM
    assert fit.rms_mm < 2.0 and fit.inliers > 0.9
    assert np.all(fit.weights[model.identity_count :] >= 0.0) and np.all(fit.weights[model.identity_count :] <= 1.0)


def test_a_sampled_face_whose_profile_cannot_be_read_is_placed_through_the_model(model, faces_dir, tmp_path):
    # Sample 15 (seed 1, a dimpled chin): the profile ends above the chin; its true landmarks are
    # the model's own vertices.
    job = sampled_faces(
        faces_dir / "ict_facekit_face_model.npz",
        16,
        seed=1,
        out=tmp_path,
        expressions=faces_dir / "ict_facekit_face_expressions.npz",
        expression_scale=1.0,
        expression_sampler=ExpressionSampler.GROUPS,
    )[15]
    assert job.source.endswith("(expressions: dimple)")
    with pytest.raises(LandmarkError, match="pogonion"):
        detect_landmarks(load_face(job.path))
    tables = {"scene": {"name": "dimple"}, "face": {"path": str(job.path)}, "cushion": {"template": "full-face"}}
    with pytest.raises(LandmarkError, match="pogonion"):  # without a model, the scan's own error
        setup_scene(scene_from_mapping(tables), device="cpu")
    tables["landmarks"] = {
        "model": str(faces_dir / "ict_facekit_face_model.npz"),
        "expressions": str(faces_dir / "ict_facekit_face_expressions.npz"),
    }
    setup = setup_scene(scene_from_mapping(tables), device="cpu")
    assert "cannot find the pogonion" in setup.face.landmark_note
    assert "face model ict_facekit_face_model.npz fitted to the scan" in setup.face.landmark_note
    truth = Landmarks.from_mapping(job.landmarks)
    assert max(_distances(setup.landmarks, truth).values()) < TOLERANCE_MM


def test_a_surface_that_is_no_face_is_an_error_naming_the_model(model):
    ball = trimesh.creation.icosphere(subdivisions=4, radius=90.0)
    keep = ball.triangles_center[:, 2] > 0.0  # an open cap, looking along +z
    cap = face_from_arrays(ball.vertices, ball.faces[keep], name="cap")
    with pytest.raises(LandmarkError, match="ict_facekit_face_model.npz does not fit the scan"):
        fit_face_model(model, cap)


def test_bad_model_files_and_tables_are_clear_errors(tmp_path, faces_dir):
    bad = tmp_path / "bad.npz"
    np.savez(bad, mean=np.zeros((3, 3)))
    with pytest.raises(FaceModelError, match="bad.npz: not a face model"):
        load_face_model(bad)
    with pytest.raises(FaceModelError, match="bad.npz: no expression_basis"):
        load_face_model(faces_dir / "ict_facekit_face_model.npz", bad)
    tables = {
        "scene": {"name": "x"},
        "face": {"path": str(faces_dir / "ict_id01_neutral.ply")},
        "landmarks": {"expressions": str(faces_dir / "ict_facekit_face_expressions.npz")},
    }
    with pytest.raises(SceneError, match=r"\[landmarks\] expressions needs \[landmarks\] model"):
        scene_from_mapping(tables)
    tables["landmarks"] = {"model": str(tmp_path / "missing.npz")}
    with pytest.raises(SceneError, match=r"\[landmarks\] model"):
        scene_from_mapping(tables)


def test_a_face_whose_first_fit_stalls_is_placed_again_through_the_model(faces_dir, tmp_path):
    # Sample 287 (seed 1): jaw open with funnelled lips rolled in.  The landmarks read from its
    # profile set the flap's edge in the crease beside the nose and the initial fit stalls; the
    # face model's landmarks place it where the fit converges, in `design` and in `batch` alike.
    from warpmask.commands.batch import BatchSettings, FaceJob, run_batch
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.commands.placement import LandmarkSource
    from warpmask.design.map import DesignError
    from warpmask.design.settings import design_settings

    job = sampled_faces(
        faces_dir / "ict_facekit_face_model.npz",
        288,
        seed=1,
        out=tmp_path / "sampled",
        expressions=faces_dir / "ict_facekit_face_expressions.npz",
        expression_scale=1.0,
    )[287]
    assert job.source.endswith("(expressions: jaw open, funnel, lips roll in)")
    tables = {"scene": {"name": "stall"}, "face": {"path": str(job.path)}, "cushion": {"template": "full-face"}}
    scene = scene_from_mapping(tables)
    setup = setup_scene(scene, device="cpu")
    assert setup.landmark_source is LandmarkSource.SCAN
    with pytest.raises(DesignError, match="did not converge"):  # without a model: the stall, as a clear error
        run_design(setup, design_settings(scene.design, steps=1), solver_settings(scene.solver))

    model_files = {
        "model": str(faces_dir / "ict_facekit_face_model.npz"),
        "expressions": str(faces_dir / "ict_facekit_face_expressions.npz"),
    }
    scene = scene_from_mapping({**tables, "landmarks": model_files})
    heard = []
    result = run_design(
        setup_scene(scene, device="cpu"),
        design_settings(scene.design, steps=1),
        solver_settings(scene.solver),
        on_stage=heard.append,
    )
    assert result.setup.landmark_source is LandmarkSource.FACE_MODEL
    assert result.initial.report.converged and not result.violations
    note = result.setup.face.landmark_note
    assert "cannot start the design" in note and "did not converge" in note and "face model" in note
    assert any("placed again through the face model" in h for h in heard)

    out = tmp_path / "batch"
    run_batch(
        [FaceJob(name="stall", path=job.path)],
        out,
        BatchSettings(tables={"landmarks": model_files}, steps=1, place=False, formats=()),
        device="cpu",
        summary=False,
    )
    record = json.loads((out / "faces" / "stall" / "result.json").read_text())
    assert record["status"] == "done", record
    assert any("cannot start the design" in n and "face model" in n for n in record["face_notes"]), record
