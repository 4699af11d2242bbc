"""The measures of Eq. 10-13 against an independent NumPy evaluation (issue: fit, design)."""

from __future__ import annotations

import numpy as np
import warp as wp
from design_scenes import coarse_setup

from warpmask.sim.measures import DEFAULT_LEAK_WEIGHT, DEFAULT_SHARPNESS, compute_measures


def _reference(topology, x, f, leak_weight=DEFAULT_LEAK_WEIGHT, k=DEFAULT_SHARPNESS):
    """Eq. 10-13 from the definitions: one third of each contact triangle's deformed area to
    each of its nodes; F_j, S_j over the columns i >= 1 of profile j; population variances."""
    area = np.zeros(x.shape[0])
    for tri in topology.contact_faces:
        a, b, c = x[tri]
        area[tri] += 0.5 * np.linalg.norm(np.cross(b - a, c - a)) / 3.0
    grid = topology.surface_grid[:, 1:]
    f2 = np.sum(f[grid] ** 2, axis=-1)
    force_sum = f2.sum(axis=1)
    area_sum = (area[grid] * np.tanh(k * f2)).sum(axis=1)
    leak = leak_weight * force_sum.var() + area_sum.var()
    comfort = force_sum.sum() / area_sum.sum() ** 2
    return force_sum, area_sum, leak, comfort, area


def test_measures_match_an_independent_evaluation():
    setup = coarse_setup()
    model = setup.model
    rng = np.random.default_rng(0)
    rest = model.rest_numpy(0)
    x = rest + rng.normal(scale=0.3, size=rest.shape)
    f = rng.normal(scale=0.2, size=rest.shape)  # [N]: tanh(k f^2) spans its range
    m = compute_measures(model, wp.array(x[None], dtype=wp.vec3d), wp.array(f[None], dtype=wp.vec3d))[0]
    force_sum, area_sum, leak, comfort, area = _reference(model.topology, x, f)
    assert np.allclose(m.force_sum, force_sum, rtol=1e-12)
    assert np.allclose(m.area_sum, area_sum, rtol=1e-12)
    assert np.isclose(m.e_leak, leak, rtol=1e-9)
    assert np.isclose(m.e_comf, comfort, rtol=1e-12)
    surface = model.topology.surface_grid[:, 1:].ravel()
    assert np.allclose(m.pressure[surface], np.linalg.norm(f[surface], axis=1) / area[surface], rtol=1e-12)
    others = np.setdiff1d(np.arange(model.node_count), surface)  # the connector column's force is the mount's reaction
    assert np.all(m.pressure[others] == 0.0)


def test_no_force_means_no_contact_and_zero_leakage():
    setup = coarse_setup()
    model = setup.model
    zero = wp.zeros((1, model.node_count), dtype=wp.vec3d)
    m = compute_measures(model, wp.clone(model.rest), zero)[0]
    assert m.e_leak == 0.0 and m.e_comf is None and not m.in_contact
