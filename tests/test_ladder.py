"""The contact-weight ladder of a solve from rest (warpmask.sim.ladder).

From rest the ladder must reach the direct solve's equilibrium (on the default cushion, which has
one) in fewer Newton steps, the device loop taking the host loop's steps to round-off; a warm
start near balance must not climb; in a batch only the designs that start far climb, each ending
where it ends alone; and the ladder must run inside the solve's one graph, read back once.
"""

from dataclasses import replace

import numpy as np
import pytest
import warp as wp

from warpmask.commands.placement import setup_scene
from warpmask.geometry.sweep import ShellResolution
from warpmask.io.scene import load_scene
from warpmask.sim.counters import count_device_work
from warpmask.sim.model import ModelBuilder, State
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings

RES = ShellResolution(n_u=7, n_t=30, n_h=2)
FAST = {"tolerance": 1e-8, "grid_spacing": 2.0}
ROUND_OFF = 1e-12  # [mm]
SAME = 1e-6  # [mm]: two solves to a relative residual of 1e-8 of one equilibrium lie this close


@pytest.fixture(scope="module")
def setup():
    return setup_scene(replace(load_scene("default"), resolution=RES), device="cpu")


def _solver(model, **settings):
    return SolverQuasiStatic(model, SolverSettings(**(FAST | settings)))


def test_from_rest_the_ladder_reaches_the_direct_equilibrium_in_fewer_steps(setup):
    model = setup.model
    x_direct, direct = _solver(model, ladder=False).solve(model.state())
    x_device, device = _solver(model).solve(model.state())
    x_host, host = _solver(model, device_control=False).solve(model.state())
    assert direct.converged and device.converged and host.converged
    assert (direct.ladder, device.ladder, host.ladder) == (0, 1, 1)
    np.testing.assert_allclose(x_device.positions.numpy(), x_direct.positions.numpy(), rtol=0, atol=SAME)
    assert device.newton_iterations < direct.newton_iterations
    # The device loop climbs as the host loop does: the same steps, to round-off.
    np.testing.assert_allclose(x_device.positions.numpy(), x_host.positions.numpy(), rtol=0, atol=ROUND_OFF)
    assert device.newton_iterations == host.newton_iterations
    assert device.control == "device-graph" and host.control == "host"


def test_a_warm_start_near_balance_does_not_climb(setup):
    model = setup.model
    solver = _solver(model)
    x, first = solver.solve(model.state())
    again, report = solver.solve(x)
    assert first.ladder == 1 and report.ladder == 0 and report.newton_iterations == 0
    # Moved a little off its equilibrium (a design step's warm start), it solves directly too.
    nudged = x.positions.numpy() + 0.01 * np.random.default_rng(0).normal(size=x.positions.shape + (3,))
    _, nudged_report = solver.solve(State(positions=solver.pin(wp.array(nudged, dtype=wp.vec3d, device="cpu"))))
    assert nudged_report.ladder == 0 and nudged_report.converged


def test_in_a_batch_only_the_designs_that_start_at_rest_climb(setup):
    builder = ModelBuilder()
    face = builder.add_face(setup.face)
    for _ in range(2):
        builder.add_cushion(setup.design, face)
    batch = builder.finalize(resolution=RES, material=setup.scene.material, device="cpu")
    solver = _solver(batch)
    alone, _ = _solver(setup.model).solve(setup.model.state())
    equilibrium = np.repeat(alone.positions.numpy(), 2, axis=0)
    start = batch.state().positions.numpy()
    start[1] = equilibrium[1]  # design 0 from rest, design 1 at its equilibrium
    x, report = solver.solve(State(positions=solver.pin(wp.array(start, dtype=wp.vec3d, device="cpu"))))
    assert report.ladder == 1 and report.converged
    x = x.positions.numpy()
    np.testing.assert_allclose(x[0], alone.positions.numpy()[0], rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(x[1], equilibrium[1], rtol=0, atol=ROUND_OFF)


def test_the_ladder_runs_in_the_solve_s_one_graph(setup):
    model = setup.model
    solver = _solver(model)
    solver.solve(model.state())  # captures the graph
    with count_device_work() as work:
        _, report = solver.solve(model.state())
    assert report.ladder == 1 and report.control == "device-graph"
    assert work.read_backs == 1 and work.graph_launches == 1
