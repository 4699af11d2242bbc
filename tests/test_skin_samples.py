"""The kept samples of a face's signed distance (warpmask.sim.skin_samples).

A box cut from kept samples must hold the very numbers a fresh sampling of that box gives (the
samples are lattice points, so nothing may differ, not even in the last bit), also after the kept
grid has grown for a box beyond it; the samples must be those of their own face (an analytic
sphere's distance here); and the cache stays bounded.

Samples within the exact band are those of the exact sampling, bit for bit; beyond it a sample
keeps its side of the skin, at least the band in magnitude, and within the Lipschitz bound of
its coarse cell (a 1-Lipschitz distance interpolated from corners sqrt(3) H away); and a fit on
banded samples is the fit on exact ones, bit for bit, also on a cushion placed 14 mm deep in the
paper's face.
"""

import math
from dataclasses import replace

import numpy as np
import pytest
import warp as wp
from meshes import sphere_face

from warpmask.commands.fit import solver_settings
from warpmask.commands.placement import setup_scene
from warpmask.face.distance import FaceQuery
from warpmask.geometry.sweep import ShellResolution
from warpmask.io.scene import load_scene
from warpmask.kernels import contact as contact_kernels
from warpmask.sim import skin_samples as samples_module
from warpmask.sim.skin_samples import KEEP, coarse_factor, exact_band, exact_distance_for, lattice_box, skin_samples
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings

SPACING = 0.5  # [mm]: not 1, so that a sample's position is not an integer


def _fresh(query, first, count, spacing=SPACING):
    """Exact samples of every lattice point of the box, with no kept samples and no band."""
    values = wp.empty(tuple(int(n) for n in count), dtype=wp.float64, device="cpu")
    wp.launch(
        contact_kernels.sample_grid_kernel,
        dim=values.shape,
        inputs=[query.field, wp.vec3i(*first.astype(np.int32)), wp.float64(spacing)],
        outputs=[values],
        device="cpu",
    )
    return values.numpy()


@pytest.fixture()
def empty_cache(monkeypatch):
    monkeypatch.setattr(samples_module, "_GRIDS", type(samples_module._GRIDS)())
    return samples_module


def test_a_box_cut_from_kept_samples_is_a_fresh_sampling_of_it(empty_cache):
    query = FaceQuery(sphere_face((0.0, 0.0, 0.0), 20.0, subdivisions=3), "cpu")
    first, count = lattice_box(np.array([-5.0, -5.0, 15.0]), np.array([5.0, 5.0, 25.0]), SPACING)
    a = skin_samples(query, first, count, SPACING).numpy()
    assert np.array_equal(a, _fresh(query, first, count))
    (kept,) = empty_cache._GRIDS.values()
    assert (kept[1] < first).all() and (kept[1] + np.array(kept[2].shape) > first + count).all()  # grown
    inside = skin_samples(query, first + 3, count - 5, SPACING).numpy()  # a hit: cut, not sampled
    assert empty_cache._GRIDS[next(iter(empty_cache._GRIDS))] is kept
    assert np.array_equal(inside, a[3:-2, 3:-2, 3:-2])
    beyond = first + np.array([0, 0, 40])  # 20 mm higher: past the kept grid, which grows to cover both
    far = skin_samples(query, beyond, count, SPACING).numpy()
    assert np.array_equal(far, _fresh(query, beyond, count))
    assert np.array_equal(skin_samples(query, first, count, SPACING).numpy(), a)
    # The samples are the sphere's signed distance (its facets lie within 0.2 mm of the sphere).
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in count], indexing="ij"), axis=-1)
    points = SPACING * (first + ijk)
    np.testing.assert_allclose(a, np.linalg.norm(points, axis=-1) - 20.0, atol=0.2)


def test_each_face_has_its_own_samples_and_the_cache_is_bounded(empty_cache):
    first, count = lattice_box(np.array([-2.0, -2.0, 18.0]), np.array([2.0, 2.0, 22.0]), SPACING)
    faces = [sphere_face((0.0, 0.0, 0.0), r, subdivisions=2) for r in 18.0 + np.arange(KEEP + 1)]
    queries = [FaceQuery(f, "cpu") for f in faces]
    values = [skin_samples(q, first, count, SPACING).numpy() for q in queries]
    for q, v in zip(queries, values):
        assert np.array_equal(v, _fresh(q, first, count))
    assert not np.array_equal(values[0], values[1])
    assert len(empty_cache._GRIDS) == KEEP
    assert (id(faces[0]), "cpu", SPACING, math.inf) not in empty_cache._GRIDS  # the least recently used went


def test_banded_samples_are_exact_near_the_skin_and_keep_their_side_beyond(empty_cache):
    query = FaceQuery(sphere_face((0.0, 0.0, 0.0), 20.0, subdivisions=3), "cpu")
    spacing, exact_distance = 1.0, 2.0
    first, count = lattice_box(np.full(3, -32.0), np.full(3, 32.0), spacing)
    banded = skin_samples(query, first, count, spacing, exact_distance).numpy()
    exact = _fresh(query, first, count, spacing)
    band = exact_band(exact_distance, spacing)
    coarse = coarse_factor(band, spacing)
    assert coarse == 3 and band == pytest.approx(2.0 + 2.0 * math.sqrt(3.0))
    near, far = np.abs(exact) < band, np.abs(exact) > band + 1e-9
    assert near.sum() > 10_000 and far.sum() > 100_000  # both kinds, inside and outside the sphere
    assert np.array_equal(banded[near], exact[near])
    assert (np.sign(banded[far]) == np.sign(exact[far])).all()
    assert (np.abs(banded[far]) >= band).all()
    assert np.abs(banded[far] - exact[far]).max() <= math.sqrt(3.0) * coarse * spacing
    assert (banded[far] != exact[far]).mean() > 0.5  # the far samples were not queried exactly


def test_the_exact_distance_reaches_below_the_deepest_rest_node():
    assert exact_distance_for(0.0, 4.0) == 4.0
    assert exact_distance_for(5.35, 4.0) == 8.0  # the default scene's deepest rest node
    assert exact_distance_for(14.4, 4.0) == 16.0
    assert exact_distance_for(50.0, math.inf) == math.inf
    assert coarse_factor(math.inf, 1.0) == 1


def _fits_on_banded_and_exact_samples(scene):
    scene = replace(scene, resolution=ShellResolution(n_u=7, n_t=30, n_h=2))
    setup = setup_scene(scene, device="cpu")
    out = []
    for exact_distance in (4.0, math.inf):
        settings = replace(solver_settings(scene.solver), grid_spacing=2.0, grid_exact_distance=exact_distance)
        solver = SolverQuasiStatic(setup.model, settings)
        state, report = solver.solve(setup.model.state())
        out.append((state.positions.numpy(), report, solver.contact.as_solved(0)))
    return out


@pytest.mark.parametrize("name", ["default", "face1_paper_initial"])
def test_a_fit_on_banded_samples_is_the_fit_on_exact_samples(name, maskdesign_dir):
    (x, report, field), (x_exact, report_exact, field_exact) = _fits_on_banded_and_exact_samples(load_scene(name))
    assert report.status == report_exact.status and report.status[0].value == "converged"
    assert np.array_equal(x, x_exact) and np.array_equal(report.relative_residual, report_exact.relative_residual)
    grid, grid_exact = field["contact_grid"], field_exact["contact_grid"]
    assert (grid != grid_exact).mean() > 0.2  # the far samples differ: the band did its work
    assert field["contact_grid_exact_mm"] <= np.abs(grid[grid != grid_exact]).min()
    assert field_exact["contact_grid_exact_mm"] == math.inf


def test_a_non_positive_exact_distance_is_a_clear_error():
    from warpmask.io.scene import SceneError, scene_from_mapping

    tables = {"face": {"headform": "medium"}, "cushion": {"template": "full-face"}}
    with pytest.raises(SceneError, match="grid_exact_distance"):
        scene_from_mapping({**tables, "solver": {"grid_exact_distance": -2.0}})
    setup = setup_scene(replace(load_scene("default"), resolution=ShellResolution(n_u=5, n_t=20, n_h=2)), device="cpu")
    with pytest.raises(ValueError, match="grid_exact_distance = 0.0 mm: it must be > 0"):
        SolverQuasiStatic(setup.model, SolverSettings(grid_spacing=2.0, grid_exact_distance=0.0))
