"""Hard cases across faces and meshes: extreme identities of the face model, very small and very
large faces, a strongly misaligned mask, a flap so wide that the frames must relax, coarse and
fine shells.  Each gives a converged, finite result or a clear failure (a status or an error
that names the problem), never NaN and never a hang (every solve has an iteration cap)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from design_scenes import COARSE

from warpmask.cli import main
from warpmask.commands.placement import place_scene, setup_scene
from warpmask.face.headform import HeadformSize, make_headform
from warpmask.geometry.cushion import ProfileParam
from warpmask.geometry.tetmesh import ShellGeometryError, tet_volumes
from warpmask.io.scene import scene_from_mapping
from warpmask.sim.measures import compute_measures
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings, SolveStatus

FLAP = [ProfileParam.FLAP_LENGTH, ProfileParam.FLAP_END_X, ProfileParam.FLAP_END_Y]


def _solve(setup, settings=SolverSettings()):
    state, report = SolverQuasiStatic(setup.model, settings).solve(setup.model.state())
    return state.positions.numpy()[0], report


def _scene(face: dict, **tables):
    return scene_from_mapping({"scene": {"name": "hard"}, "face": face, "cushion": {"template": "full-face"}, **tables})


def _converged_and_finite(x, report):
    assert np.isfinite(x).all()
    assert report.status[0] is SolveStatus.CONVERGED, report.to_mapping()
    # Penalty contact penetrates by force / w_c: a tenth of the 3 mm shell at most, even on a coarse mesh.
    assert report.relative_residual[0] <= 1e-6 and report.max_penetration[0] < 0.3


def test_a_flap_too_wide_for_the_trajectory_relaxes_the_frames_or_fails_clearly():
    scene = _scene({"headform": "medium"})
    placed = place_scene(scene)

    def widened(factor):
        kp = placed.design.key_profiles.copy()
        kp[:, FLAP] *= factor
        builder = ModelBuilder()
        builder.add_cushion(placed.design.copy(key_profiles=kp), builder.add_face(placed.face))
        return builder.finalize(resolution=scene.resolution, material=scene.material)

    model = widened(3.0)  # the profile planes cross at the nose: the frames relax until they do not
    assert model.sweeps[0] > 10
    assert tet_volumes(model.rest_numpy(0), model.topology.tets).min() > 0.0
    state, report = SolverQuasiStatic(model, SolverSettings()).solve(model.state())
    _converged_and_finite(state.positions.numpy(), report)
    with pytest.raises(ShellGeometryError, match="smooth the trajectory or shorten the flap"):
        widened(5.0)  # no relaxation untangles this: a clear error


@pytest.mark.parametrize("scale", [0.7, 1.4])
def test_very_small_and_very_large_faces(tmp_path, scale):
    face = make_headform(HeadformSize.MEDIUM)
    path = tmp_path / f"face_{scale}.ply"
    trimesh.Trimesh(face.vertices * scale, face.triangles, process=False).export(path)
    x, report = _solve(setup_scene(_scene({"path": str(path)}, discretisation=dict(COARSE))))
    _converged_and_finite(x, report)


def test_a_strongly_misaligned_mask_converges_or_is_refused(tmp_path):
    from warpmask.face.landmarks import detect_landmarks

    face = make_headform(HeadformSize.MEDIUM)
    marks = {
        k: (np.asarray(v) + [12.0, 0.0, 0.0]).tolist() for k, v in detect_landmarks(face).to_mapping().items()
    }  # 12 mm to one side
    scene = _scene({"headform": "medium"}, landmarks=marks, discretisation=dict(COARSE))
    centred = setup_scene(_scene({"headform": "medium"}, discretisation=dict(COARSE)))
    shifted = setup_scene(scene)
    assert shifted.design.control_points[:, 0].mean() - centred.design.control_points[:, 0].mean() > 8.0
    x, report = _solve(shifted)
    _converged_and_finite(x, report)


def test_coarse_and_fine_shells_converge_and_the_contact_force_converges_under_refinement():
    shells = (
        ("coarse", COARSE),
        ("default", {"n_u": 11, "n_t": 50, "n_h": 2}),
        ("fine", {"n_u": 15, "n_t": 80, "n_h": 3}),
    )
    forces = {}
    for name, disc in shells:
        setup = setup_scene(_scene({"headform": "medium"}, discretisation=dict(disc)))
        solver = SolverQuasiStatic(setup.model, SolverSettings())
        state, report = solver.solve(setup.model.state())
        _converged_and_finite(state.positions.numpy(), report)
        f, _ = solver.elastic_forces(state.positions)
        forces[name] = compute_measures(setup.model, state.positions, f)[0].total_force  # [N] the summed contact force
    # Linear tets at nu = 0.49 are too stiff when coarse: the force falls as the shell refines,
    # by less each time (the default shell is within 20 % of the fine one).
    assert forces["coarse"] > forces["default"] > forces["fine"]
    assert forces["coarse"] - forces["default"] > forces["default"] - forces["fine"]
    assert forces["default"] == pytest.approx(forces["fine"], rel=0.2)


def test_extreme_identities_of_the_face_model(tmp_path, faces_dir):
    data = np.load(faces_dir / "ict_facekit_face_model.npz")
    mean, basis, tris = data["mean"].astype(np.float64), data["identity_basis"].astype(np.float64), data["triangles"]
    folder = tmp_path / "extremes"
    folder.mkdir()
    for mode in (0, 1):
        for sign in (-3.0, 3.0):  # +-3 sigma along the two largest identity modes
            v = mean + sign * basis[mode]
            v -= v[int(data["nose_tip_vertex"])]
            trimesh.Trimesh(v, tris, process=False).export(
                folder / f"mode{mode}_{'minus' if sign < 0 else 'plus'}3.ply"
            )
    tables = tmp_path / "coarse.toml"
    tables.write_text("[discretisation]\n" + "".join(f"{k} = {v}\n" for k, v in COARSE.items()))
    out = tmp_path / "out"
    code = main(["batch", str(folder), "--out", str(out), "--scene", str(tables), "--evaluate", "--quiet"])
    results = [json.loads(p.read_text()) for p in (out / "faces").glob("*/result.json")]
    # +-3 sigma along the two largest modes is still a face: each is placed, meshed and fitted.
    assert code == 0 and len(results) == 4
    for r in results:
        assert r["status"] == "done", r
        assert r["solve"]["status"] == "converged" and np.isfinite([r["initial_E_leak"], r["initial_E_comf"]]).all()


def test_a_flap_edge_in_the_nose_cheek_fold_converges_by_the_weight_continuation(tmp_path, faces_dir):
    # Sample 126 of the face model (seed 0), one of the 4 of 256 sampled faces whose initial fit
    # stalled at a relative residual of 0.98 (Newton finds no descent with the stiff penalty where
    # the flap's edge meets the fold); the continuation in the contact weight converges it, and
    # the ladder of a solve from rest (the same soft weights first) needs no restart.
    from warpmask.commands.batch import BatchSettings, _scene_of, sampled_faces

    job = sampled_faces(faces_dir / "ict_facekit_face_model.npz", 127, seed=0, out=tmp_path)[126]
    setup = setup_scene(_scene_of(job, BatchSettings()), device="cpu")
    x, report = _solve(setup, SolverSettings(ladder=False))
    _converged_and_finite(x, report)
    assert report.continued.tolist() == [True]  # the plain solve stalled; the continuation took it
    assert report.relative_residual[0] <= 1e-6
    x_ladder, report = _solve(setup)
    _converged_and_finite(x_ladder, report)
    assert report.ladder == 1 and not report.continued.any()
    assert report.relative_residual[0] <= 1e-6
