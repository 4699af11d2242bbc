"""One read-back for many device arrays (warpmask.sim.read_back) and the design map's few reads."""

import numpy as np
import pytest
import warp as wp
from design_scenes import coarse_setup

from warpmask.design.map import DesignMap
from warpmask.sim.counters import count_device_work
from warpmask.sim.read_back import read_back
from warpmask.sim.solver import SolverSettings


def test_read_back_returns_what_numpy_does_with_one_read():
    rng = np.random.default_rng(0)
    arrays = [
        wp.array(rng.normal(size=(2, 5, 3)), dtype=wp.vec3d),
        None,
        wp.array(np.arange(7, dtype=np.int32), dtype=wp.int32),  # 28 bytes: the next starts aligned
        wp.array(rng.normal(size=(2, 4, 3, 3)), dtype=wp.mat33d),
        wp.array(rng.normal(size=(4, 6)))[:, 1:4],  # a strided view
        wp.zeros(0, dtype=wp.float64),
        wp.array(rng.normal(size=3).astype(np.float32), dtype=wp.float32),
    ]
    expected = [None if a is None else a.numpy().copy() for a in arrays]
    with count_device_work() as work:
        got = read_back(*arrays)
    assert work.read_backs == 1
    for g, e in zip(got, expected):
        if e is None:
            assert g is None
        else:
            assert g.dtype == e.dtype and g.shape == e.shape
            np.testing.assert_array_equal(g, e)
    got[0][0, 0, 0] = 1e9  # a copy, not a view of the device's memory
    assert arrays[0].numpy()[0, 0, 0] != 1e9
    assert read_back(None, None) == [None, None]


def test_a_design_evaluation_reads_back_five_times_with_its_gradient_and_three_without():
    # One for the solve (its counts with its report), one for the shell's checks, one for the
    # measures, objective and terms at the equilibrium; with the adjoint gradient one for the
    # adjoint solve's residual and one for the gradient.
    design_map = DesignMap(coarse_setup().model, solver_settings=SolverSettings(tolerance=1e-8))
    z = design_map.z0 + 0.01
    design_map.evaluate(z, True)  # loads the kernels
    with count_device_work() as with_gradient:
        result = design_map.evaluate(z + 0.001, True)
    with count_device_work() as without:
        plain = design_map.evaluate(z + 0.001)
    assert result.valid and plain.objective == pytest.approx(result.objective, rel=1e-9)
    assert (with_gradient.read_backs, without.read_backs) == (5, 3)
