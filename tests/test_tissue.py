"""The soft-tissue layer over the face (issue: beyond the paper, 10): a series-spring block
against the analytic solution, the map, the scene table, what the layer changes on a cushion,
and the design gradient with the layer against central differences."""

from __future__ import annotations

import numpy as np
import pytest
from design_scenes import coarse_setup
from meshes import box_mesh, plane_face
from test_design_gradients import TIGHT, _directional_errors

from warpmask.design.map import DesignMap
from warpmask.geometry.tetmesh import boundary_faces
from warpmask.io.scene import SceneError, scene_from_mapping
from warpmask.sim.material import Material
from warpmask.sim.model import tet_mesh_model
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings
from warpmask.therapy.tissue import TissueError, TissueSettings, apply_tissue, contact_areas, tissue_weights


def test_block_on_a_tissue_layer_is_two_springs_in_series():
    """A 10 x 10 x 5 mm block (nu = 0: uniform strain), its top held, its base 1 mm behind a flat
    skin on a layer of k = E_t / h: the base rises u with E u / L = k (d - u), and the face
    carries F = k (d - u) A; the fit's penetration is the layer's indentation d - u."""
    young, length, d, area = 1.0, 5.0, 1.0, 100.0
    nodes, tets = box_mesh(size=(10.0, 10.0, length), cells=(4, 4, 3))
    top = nodes[:, 2] > length - 1e-9
    model = tet_mesh_model(nodes, tets, top, plane_face(d), material=Material(young=young, poisson=0.0), device="cpu")
    faces = boundary_faces(tets)
    base = faces[(nodes[faces][:, :, 2] < 1e-9).all(axis=1)]
    layer = TissueSettings(young=0.05, thickness=5.0)
    settings = SolverSettings(tolerance=1e-11, contact_weight=1.0e7)  # a stiff penalty: the layer alone is compliant
    solver = SolverQuasiStatic(model, settings)
    solver.set_contact_weights(tissue_weights(model, layer, settings.contact_weight, triangles=base))
    state, report = solver.solve(model.state())
    k, stiff = layer.stiffness, young / length
    indentation = d * stiff / (k + stiff)
    f, _ = solver.elastic_forces(state.positions)
    reaction = f.numpy()[0][top].sum(axis=0)
    assert reaction[2] == pytest.approx(k * indentation * area, rel=1e-6)
    assert report.max_penetration[0] == pytest.approx(indentation, rel=1e-6)
    rise = state.positions.numpy()[0][nodes[:, 2] < 1e-9, 2]
    assert np.allclose(rise, d - indentation, rtol=1e-6)  # uniform: the layer's pressure is uniform


def test_tissue_map_is_checked_and_a_uniform_map_is_the_uniform_layer(tmp_path):
    setup = coarse_setup()
    model = setup.model
    face = model.faces[0].face
    doubled = tmp_path / "moduli.npy"
    np.save(doubled, np.full(len(face.vertices), 0.1))
    mapped = tissue_weights(model, TissueSettings(map=doubled, thickness=5.0), 300.0)
    uniform = tissue_weights(model, TissueSettings(young=0.1, thickness=5.0), 300.0)
    assert np.array_equal(mapped, uniform)
    assert not np.allclose(uniform, tissue_weights(model, TissueSettings(young=0.05, thickness=5.0), 300.0))
    on = contact_areas(model) > 0.0
    assert np.all(uniform[~on] == 300.0) and np.all(uniform[on] < 10.0)  # k A_i / 2: far below the penalty
    short = tmp_path / "short.npy"
    np.save(short, np.full(10, 0.1))
    with pytest.raises(TissueError, match="short.npy: 10 values for a face of"):
        tissue_weights(model, TissueSettings(map=short), 300.0)
    stiff = tmp_path / "pascal.npy"
    np.save(stiff, np.full(len(face.vertices), 5.0e4))
    with pytest.raises(TissueError, match="in MPa"):
        tissue_weights(model, TissueSettings(map=stiff), 300.0)


def test_tissue_table_is_validated(tmp_path):
    base = {"face": {"headform": "medium"}}
    scene = scene_from_mapping({**base, "tissue": {"young": 0.03, "thickness": 4.0}})
    assert scene.tissue.stiffness == pytest.approx(0.03 / 4.0)
    assert scene_from_mapping(base).tissue is None
    with pytest.raises(SceneError, match="not soft tissue"):
        scene_from_mapping({**base, "tissue": {"young": 30000.0}})
    with pytest.raises(SceneError, match=r"\[tissue\] map"):
        scene_from_mapping({**base, "tissue": {"map": str(tmp_path / "none.npy")}}, source=tmp_path / "s.toml")


def test_a_soft_layer_spreads_the_contact():
    """On the cushion, a soft layer lowers the peak pressure and widens the contact; the rigid
    limit (a very stiff layer) gives back the rigid fit."""
    from warpmask.sim.measures import compute_measures

    setup = coarse_setup()
    model = setup.model

    def fit(layer):
        solver = SolverQuasiStatic(model, SolverSettings(tolerance=1e-9))
        apply_tissue(solver, layer)
        state, report = solver.solve(model.state())
        f, _ = solver.elastic_forces(state.positions)
        return compute_measures(model, state.positions, f)[0], report

    rigid, r0 = fit(None)
    soft, r1 = fit(TissueSettings(young=0.05, thickness=5.0))
    stiff, _ = fit(TissueSettings(young=10.0, thickness=0.01))
    assert soft.pressure.max() < 0.7 * rigid.pressure.max()
    assert soft.area_sum.sum() > rigid.area_sum.sum()
    assert r1.max_penetration[0] > 10.0 * r0.max_penetration[0]  # the layer's indentation, not the penalty's
    assert stiff.e_leak == pytest.approx(rigid.e_leak, rel=0.05)


def test_design_gradient_with_a_tissue_layer_matches_central_differences():
    setup = coarse_setup()
    weights = tissue_weights(setup.model, TissueSettings(young=0.05, thickness=5.0), TIGHT.contact_weight)
    design_map = DesignMap(setup.model, solver_settings=TIGHT, contact_weights=weights)
    rng = np.random.default_rng(0)
    z = 0.3 * rng.normal(size=design_map.variable_count)
    base, errors = _directional_errors(design_map, z, rng.normal(size=(2, z.size)))
    assert errors.max() < 1e-3, errors
    assert base.report.max_penetration[0] > 0.05  # the layer is indented
