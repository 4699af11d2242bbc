"""The kept samples of a face's signed distance (warpmask.sim.skin_samples).

A box cut from kept samples must hold the very numbers a fresh sampling of that box gives (the
samples are lattice points, so nothing may differ, not even in the last bit), also after the kept
grid has grown for a box beyond it; the samples must be those of their own face (an analytic
sphere's distance here); and the cache stays bounded.
"""

import numpy as np
import pytest
import warp as wp
from meshes import sphere_face

from warpmask.face.distance import FaceQuery
from warpmask.kernels import contact as contact_kernels
from warpmask.sim import skin_samples as samples_module
from warpmask.sim.skin_samples import KEEP, lattice_box, skin_samples

SPACING = 0.5  # [mm]: not 1, so that a sample's position is not an integer


def _fresh(query, first, count):
    values = wp.empty(tuple(int(n) for n in count), dtype=wp.float64, device="cpu")
    wp.launch(
        contact_kernels.sample_grid_kernel,
        dim=values.shape,
        inputs=[query.field, wp.vec3i(*first.astype(np.int32)), wp.float64(SPACING)],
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
    assert (id(faces[0]), "cpu", SPACING) not in empty_cache._GRIDS  # the least recently used went
