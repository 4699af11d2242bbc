"""Hard cases of the fit: each converges to a finite equilibrium or fails clearly.

"Clearly" means a status of NOT_CONVERGED / NO_CONTACT or an error that says what is wrong, never
NaN positions and never a hang (every solve has an iteration cap).  Real faces use the shared
landmarks (landmarks.json) and a coarse shell (n_u = 7, n_t = 30) to keep the file fast on a CPU.
NaN face vertices are covered by tests/test_face.py::test_nan_vertex.
"""

import json
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import shared_landmarks
from designs import oval_design
from meshes import box_mesh, plane_face, sphere_face

from warpmask.cli import main
from warpmask.face.distance import FaceQuery
from warpmask.face.mesh import face_from_arrays, load_face
from warpmask.geometry.cushion import ProfileParam
from warpmask.geometry.sweep import ShellResolution
from warpmask.geometry.templates import Alignment, TemplateKind, place_template
from warpmask.geometry.tetmesh import ShellGeometryError, tet_volumes
from warpmask.sim.material import Material
from warpmask.sim.measures import compute_measures
from warpmask.sim.model import ModelBuilder, tet_mesh_model
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings, SolveStatus

RES = ShellResolution(n_u=7, n_t=30, n_h=2)
RES_SMALL = ShellResolution(n_u=7, n_t=24, n_h=2)
# Generous caps: a hard case may need more Newton steps than the default 40, never unbounded.
SETTINGS = SolverSettings()
# The small-mesh solves resolve the contact on a fine grid close to the obstacle.
BOX_SETTINGS = SolverSettings(
    newton_iterations=60, cg_iterations=2000, grid_spacing=0.25, grid_margin=1.0, grid_band=3.0
)


# -- helpers ----------------------------------------------------------------------------------
def _model(design, face, *, resolution=RES, material=Material()):
    builder = ModelBuilder()
    builder.add_cushion(design, builder.add_face(face))
    return builder.finalize(resolution=resolution, material=material, device="cpu")


def _solve(model, settings=SETTINGS):
    """Solve from rest; returns (solver, positions (N, 3), report, elastic forces (N, 3), measures or None)."""
    solver = SolverQuasiStatic(model, settings)
    state, report = solver.solve(model.state())
    assert report.newton_iterations <= settings.newton_iterations
    forces, _ = solver.elastic_forces(state.positions)
    measures = compute_measures(model, state.positions, forces)[0] if model.topology is not None else None
    return solver, state.positions.numpy()[0], report, forces.numpy()[0], measures


def _assert_converged_and_finite(report, x, measures=None):
    assert report.status == [SolveStatus.CONVERGED], report.to_mapping()
    assert np.isfinite(x).all()
    assert np.isfinite(report.relative_residual).all() and np.isfinite(report.energy).all()
    if measures is not None:
        assert measures.in_contact
        for value in (measures.e_leak, measures.e_comf, measures.v_force, measures.v_contact, measures.total_force):
            assert np.isfinite(value)
        assert np.isfinite(measures.pressure).all() and np.isfinite(measures.force_sum).all()


@pytest.fixture(scope="module")
def neutral(faces_dir):
    """ict_mean_neutral, its landmarks and the full-face template placed at the default compression."""
    face = load_face(faces_dir / "ict_mean_neutral.ply")
    landmarks = shared_landmarks(faces_dir, "ict_mean_neutral")
    design = place_template(TemplateKind.FULL_FACE, FaceQuery(face, "cpu"), landmarks)
    return SimpleNamespace(face=face, landmarks=landmarks, design=design)


# -- 1. initial penetration of two thicknesses --------------------------------------------------
def test_initial_penetration_of_two_thicknesses_is_pushed_out(neutral):
    design = place_template(
        TemplateKind.FULL_FACE, FaceQuery(neutral.face, "cpu"), neutral.landmarks, alignment=Alignment(compression=6.5)
    )
    model = _model(design, neutral.face)
    phi_rest, _, _ = model.faces[0].signed_distance(model.rest_numpy(0))
    assert -phi_rest.min() >= 2.0 * design.thickness  # the rest shell starts >= 2 tau inside the skin
    solver, x, report, _, measures = _solve(model)
    _assert_converged_and_finite(report, x, measures)
    # The penalty leaves a residual penetration |f_i| / (2 w_c) at the most loaded node (0.13 mm
    # at w_c = 100 N/mm here): 2 % of the initial 6.5 mm, under 5 % of the thickness.
    assert report.max_penetration[0] < 0.05 * design.thickness
    phi, _ = solver.contact_field(x)
    phi[model.fixed_mask] = np.inf
    assert report.max_penetration[0] == pytest.approx(-phi.min())


# -- 2. nearly incompressible material ----------------------------------------------------------
def test_nearly_incompressible_material_converges_to_a_similar_shape(neutral):
    fits = {}
    for nu in (0.49, 0.499):
        model = _model(neutral.design, neutral.face, material=Material(poisson=nu))
        solver, x, report, _, measures = _solve(model)
        _assert_converged_and_finite(report, x, measures)
        phi, _ = solver.contact_field(x)
        phi[model.fixed_mask] = np.inf
        fits[nu] = SimpleNamespace(x=x, report=report, touching=phi < 0.0)
    rest = model.rest_numpy(0)
    a, b = fits[0.49], fits[0.499]
    u_a, u_b = a.x - rest, b.x - rest
    # Same deformation up to the stiffer volumetric response: displacement fields within 25 % (L2),
    # the contact ridge within a third of the thickness, nearly the same nodes touching.
    assert np.linalg.norm(u_b - u_a) < 0.25 * np.linalg.norm(u_a)
    ridge = model.topology.surface_grid[:, RES.n_u // 2]
    assert np.linalg.norm(b.x[ridge] - a.x[ridge], axis=1).max() < neutral.design.thickness / 3.0
    overlap = (a.touching & b.touching).sum() / (a.touching | b.touching).sum()
    assert overlap > 0.8
    assert b.report.energy[0] > a.report.energy[0]  # nu -> 0.5 stiffens the shell


# -- 3. near-degenerate and inverted tets --------------------------------------------------------
def _flatten_one_tet(nodes, tets, fraction=1e-4):
    """Move one top node (nearest the top centre) toward the opposite face of one of its tets so
    that tet keeps ``fraction`` of the mean volume; every other tet keeps > 5 % of it."""
    vol = tet_volumes(nodes, tets)
    mean = vol.mean()
    top = np.flatnonzero(np.isclose(nodes[:, 2], nodes[:, 2].max()))
    centre = np.array([nodes[:, 0].mean(), nodes[:, 1].mean(), nodes[:, 2].max()])
    for i in top[np.argsort(np.linalg.norm(nodes[top] - centre, axis=1))]:
        for t in np.flatnonzero((tets == i).any(axis=1)):
            a, b, c = nodes[[k for k in tets[t] if k != i]]
            n = np.cross(b - a, c - a)
            n /= np.linalg.norm(n)
            height = (nodes[i] - a) @ n
            moved = nodes.copy()
            moved[i] = nodes[i] - (1.0 - fraction * mean / vol[t]) * height * n
            v = tet_volumes(moved, tets)
            if v[t] > 0.0 and np.delete(v, t).min() > 0.05 * mean:
                return moved, i, t
    raise AssertionError("no node flattens a single tet")


@pytest.mark.parametrize("obstacle", ["sphere", "plane"])
def test_near_degenerate_tet_converges(obstacle):
    nodes, tets = box_mesh((10.0, 10.0, 5.0), (4, 4, 2))
    moved, node, tet = _flatten_one_tet(nodes, tets)
    vol = tet_volumes(moved, tets)
    assert 0.0 < vol[tet] < 2e-4 * vol.mean()
    fixed = np.isclose(moved[:, 2], 0.0)
    if obstacle == "sphere":  # radius 10 mm, 0.5 mm into the top face above the flat tet
        face = sphere_face([moved[node, 0], moved[node, 1], 15.0 - 0.5], 10.0)
    else:  # the whole top face pressed 0.5 mm
        face = plane_face(4.5, up=False)
    model = tet_mesh_model(moved, tets, fixed, face, device="cpu")
    _, x, report, _, _ = _solve(model, BOX_SETTINGS)
    _assert_converged_and_finite(report, x)
    assert report.contact_force_norm[0] > 0.0
    assert tet_volumes(x, tets).min() > 0.0  # the sliver is squeezed, not inverted


def test_inverted_tet_mesh_is_refused():
    nodes, tets = box_mesh((10.0, 10.0, 5.0), (4, 4, 2))
    tets = tets.copy()
    tets[17] = tets[17][[0, 2, 1, 3]]
    with pytest.raises(ShellGeometryError, match="orient every tet positively"):
        tet_mesh_model(nodes, tets, np.isclose(nodes[:, 2], 0.0), plane_face(6.0, up=False), device="cpu")


def test_inverted_tet_mesh_error_names_the_tet():
    nodes, tets = box_mesh((10.0, 10.0, 5.0), (4, 4, 2))
    tets = tets.copy()
    tets[17] = tets[17][[0, 2, 1, 3]]
    with pytest.raises(ShellGeometryError, match=r"\btet 17\b"):
        tet_mesh_model(nodes, tets, np.isclose(nodes[:, 2], 0.0), plane_face(6.0, up=False), device="cpu")


def test_inverted_rest_shell_names_the_tet_through_the_builder():
    # Joint tangents of 2 mm on a 3 mm shell: the inner side of the joint folds (24 tets inverted
    # at every resolution tried) while no two profile planes cross.
    design = oval_design()
    design.key_profiles[:, ProfileParam.WALL_LENGTH] = 2.0
    design.key_profiles[:, ProfileParam.FLAP_LENGTH] = 2.0
    builder = ModelBuilder()
    builder.add_cushion(design, builder.add_face(plane_face(-30.0)))
    with pytest.raises(ShellGeometryError, match=r"oval: .*worst is tet \d+ \(cell i=\d+, j=\d+, k=\d+\)"):
        builder.finalize(resolution=RES_SMALL, device="cpu")


# -- 4. a hole in the scan under the ridge ------------------------------------------------------
def test_hole_in_the_scan_under_the_ridge(neutral):
    radius = 8.0
    # t = 0.3 is a profile of the n_t = 30 shell, on the cheek beside the nose.
    centre = neutral.design.trajectory(np.array([0.3]))[0]
    v, tri = neutral.face.vertices, neutral.face.triangles
    cut = (np.linalg.norm(v[tri] - centre, axis=2) < radius).any(axis=1)
    assert 0 < cut.sum() < 0.01 * len(tri)
    holed = face_from_arrays(v, tri[~cut], name="ict_mean_neutral_holed")
    model = _model(neutral.design, holed)  # the cushion placed on the intact face
    rest = model.rest_numpy(0)
    free = ~model.fixed_mask
    # On the intact skin some nodes over the hole start inside it: without the hole they would touch.
    phi_intact, _, _ = FaceQuery(neutral.face, "cpu").signed_distance(rest)
    over_rest = free & (np.linalg.norm(rest - centre, axis=1) < radius)
    assert (phi_intact[over_rest] < 0.0).any()

    solver, x, report, forces, measures = _solve(model)
    _assert_converged_and_finite(report, x, measures)
    over = free & (np.linalg.norm(x - centre, axis=1) < radius)
    assert over.sum() >= 3
    _, _, rim = FaceQuery(holed, "cpu").signed_distance(x[over])
    assert rim.all()  # their closest skin point is the hole's rim
    phi, grad = solver.contact_field(x)
    assert (phi[over] >= 0.0).all()  # the rim / no-contact value (max_distance), no penalty
    contact = 2.0 * solver.settings.contact_weight * np.minimum(phi, 0.0)[:, None] * grad
    assert np.abs(contact[over]).max() == 0.0
    # Nothing pushes them, so the elastic forces there balance to (nearly) nothing.
    touching = free & (phi < 0.0)
    assert np.linalg.norm(forces[over], axis=1).max() < 1e-3 * np.linalg.norm(forces[touching], axis=1).max()


# -- 5. an open jaw ---------------------------------------------------------------------------
def test_jaw_open_face_converges(faces_dir):
    name = "ict_id02_jawopen100"
    face = load_face(faces_dir / f"{name}.ply")
    design = place_template(TemplateKind.FULL_FACE, FaceQuery(face, "cpu"), shared_landmarks(faces_dir, name))
    model = _model(design, face)
    _, x, report, _, measures = _solve(model)
    _assert_converged_and_finite(report, x, measures)
    assert report.max_penetration[0] < 0.05 * design.thickness


# -- 6. no contact at all --------------------------------------------------------------------
def _assert_no_contact(model, x, report, measures):
    assert report.status == [SolveStatus.NO_CONTACT], report.to_mapping()
    assert np.isfinite(x).all()
    assert np.allclose(x, model.rest_numpy(0))
    assert report.contact_force_norm[0] == 0.0 and report.max_penetration[0] == 0.0
    assert measures.e_comf is None and not measures.in_contact
    mapping = measures.to_mapping()
    assert mapping["status"] == "no-contact" and mapping["E_comf"] is None
    assert np.isfinite(mapping["E_leak"]) and mapping["total_force_N"] == 0.0


def test_face_moved_away_reports_no_contact(neutral):
    model = _model(neutral.design, neutral.face.translated([0.0, 0.0, -50.0]), resolution=RES_SMALL)
    _, x, report, _, measures = _solve(model)
    _assert_no_contact(model, x, report, measures)


def test_negative_compression_is_placed_in_front_without_contact(neutral):
    # A negative compression lifts the whole cushion off the skin along -n, its profile unchanged
    # (geometry/templates.py): 15 mm in front of the face, nothing touches.
    design = place_template(
        TemplateKind.FULL_FACE,
        FaceQuery(neutral.face, "cpu"),
        neutral.landmarks,
        alignment=Alignment(compression=-15.0),
    )
    model = _model(design, neutral.face, resolution=RES_SMALL)
    _, x, report, _, measures = _solve(model)
    _assert_no_contact(model, x, report, measures)


def _check_cli_no_contact(scene, out, capsys, *, refusal_names=None):
    """`warpmask fit` on a scene without contact: exit 0 with fit.json saying no-contact, or (where
    ``refusal_names`` is given) exit 2 with an error message that names it."""
    rc = main(["fit", str(scene), "--out", str(out)])
    captured = capsys.readouterr()
    if rc != 0 and refusal_names is not None:  # a refusal must be a clear error, not a traceback
        assert rc == 2 and "warpmask: error:" in captured.err and refusal_names in captured.err, captured
        return None
    assert rc == 0, captured
    summary = json.loads((out / "fit.json").read_text())
    assert summary["solve"]["status"] == "no-contact"
    assert summary["measures"]["status"] == "no-contact" and summary["measures"]["E_comf"] is None
    assert "no-contact" in captured.out and "undefined (no contact)" in captured.out
    return summary


def test_cli_fit_with_the_face_moved_away(tmp_path, maskdesign_dir, capsys):
    # The paper's generic cushion keeps its own position, so the face offset takes the skin away.
    scene = tmp_path / "away.toml"
    scene.write_text(
        f'[face]\npath = "{maskdesign_dir / "data/human_face/face1.obj"}"\noffset = [0.0, 0.0, -50.0]\n'
        f'[cushion]\ntemplate = "paper-generic"\npaper_data = "{maskdesign_dir}"\n'
        "[discretisation]\nn_u = 7\nn_t = 24\nn_h = 2\n"
    )
    summary = _check_cli_no_contact(scene, tmp_path / "out", capsys)
    assert summary is not None  # this scene is valid: it must run and say no-contact
    assert summary["solve"]["newton_iterations"] == 0


def test_cli_fit_with_negative_compression(tmp_path, faces_dir, capsys):
    landmarks = "\n".join(f"{k} = {v}" for k, v in shared_landmarks(faces_dir, "ict_mean_neutral").to_mapping().items())
    scene = tmp_path / "hover.toml"
    scene.write_text(
        f'[face]\npath = "{faces_dir / "ict_mean_neutral.ply"}"\n[landmarks]\n{landmarks}\n'
        '[cushion]\ntemplate = "full-face"\n[alignment]\ncompression = -15.0\n'
        "[discretisation]\nn_u = 7\nn_t = 24\nn_h = 2\n"
    )
    _check_cli_no_contact(scene, tmp_path / "out", capsys, refusal_names="compression")
