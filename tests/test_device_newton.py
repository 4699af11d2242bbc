"""The Newton loop with its control on the device (warpmask.sim.device_newton) against the host loop.

The host loop (``device_control=False``) is the reference: the same kernels and the same
decisions made in Python from read-back residuals.  The device loop must take the same steps
to round-off (on the CPU the arithmetic is the same, so the equilibria agree to 1e-12 mm), on a
batch whose designs need different step counts, through an exact step that fails and is taken
again, and after the inputs a captured graph reads have been replaced; and it must read back
twice per solve, not once per Newton step.
"""

from dataclasses import replace

import numpy as np
import pytest

from warpmask.commands.placement import setup_scene
from warpmask.geometry.sweep import ShellResolution
from warpmask.io.scene import load_scene
from warpmask.sim.counters import count_device_work
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import Preconditioner, SolverQuasiStatic, SolverSettings

RES = ShellResolution(n_u=7, n_t=30, n_h=2)  # 36 unknowns a slice: the band solves every step
ROUND_OFF = 1e-12  # [mm]
FAST = {"tolerance": 1e-8, "grid_spacing": 2.0}  # a 2 mm contact grid: sampling it is most of a solve here
DIRECT = {"ladder": False}  # from rest at the full contact weights: the step counts differ between designs


@pytest.fixture(scope="module")
def setup():
    return setup_scene(replace(load_scene("default"), resolution=RES), device="cpu")


def _solved(model, **settings):
    solver = SolverQuasiStatic(model, SolverSettings(**(FAST | settings)))
    state, report = solver.solve(model.state())
    return solver, state.positions.numpy(), report


def _assert_same_solve(device, host):
    (_, x_device, r_device), (_, x_host, r_host) = device, host
    np.testing.assert_allclose(x_device, x_host, rtol=0, atol=ROUND_OFF)
    assert r_device.newton_iterations == r_host.newton_iterations > 0
    assert r_device.band_solves == r_host.band_solves
    assert r_device.cg_iterations == r_host.cg_iterations
    np.testing.assert_allclose(r_device.relative_residual, r_host.relative_residual, rtol=1e-9, atol=1e-15)
    assert r_device.status == r_host.status


@pytest.mark.parametrize("preconditioner", [Preconditioner.AUTO, Preconditioner.BLOCK_JACOBI])
def test_the_device_loop_takes_the_host_loops_steps_and_reads_back_twice(setup, preconditioner):
    # AUTO: every step an exact band solve; BLOCK_JACOBI: an inexact PCG whose checks between
    # its chunks are made on the device too.
    model = setup.model
    host = _solved(model, device_control=False, preconditioner=preconditioner)
    device = _solved(model, preconditioner=preconditioner)
    _assert_same_solve(device, host)
    assert host[2].control == "host" and device[2].control == "device-graph"
    assert (device[2].cg_iterations == 0) == (preconditioner is Preconditioner.AUTO)
    solver = device[0]
    with count_device_work() as graph:  # the second solve replays the captured loop
        x, report = solver.solve(model.state())
    np.testing.assert_allclose(x.positions.numpy(), host[1], rtol=0, atol=ROUND_OFF)
    with count_device_work() as stepwise:
        host[0].solve(model.state())
    # The host loop reads the residual, the slopes and the step back every Newton step; the device
    # loop reads its counts and the report's table back together, once.
    assert stepwise.read_backs >= 3 * report.newton_iterations
    assert graph.read_backs == 1 and graph.graph_launches == 1
    assert graph.kernel_launches < stepwise.kernel_launches / 10


def test_without_graphs_the_device_loop_runs_as_launches_to_the_same_equilibrium(setup):
    device = _solved(setup.model, cuda_graphs=False)
    _assert_same_solve(device, _solved(setup.model, device_control=False, cuda_graphs=False))
    assert device[2].control == "device-launches"


def test_each_design_of_a_batch_stops_on_its_own_with_the_steps_it_takes_alone(setup):
    # The same cushion pressed 0 and 1 mm deeper: different contact, different step counts.
    faces = [setup.face.translated(np.array([0.0, 0.0, dz])) for dz in (0.0, 1.0)]

    def model(which):
        builder = ModelBuilder()
        for f in which:
            builder.add_cushion(setup.design, builder.add_face(faces[f]))
        return builder.finalize(resolution=RES, material=setup.scene.material, device="cpu")

    batch = model([0, 1])
    _, x_batch, r_batch = _solved(batch, **DIRECT)
    _assert_same_solve((None, x_batch, r_batch), _solved(batch, device_control=False, **DIRECT))
    counts = []
    for d in range(2):
        _, x_alone, r_alone = _solved(model([d]), **DIRECT)
        np.testing.assert_allclose(x_batch[d], x_alone[0], rtol=0, atol=ROUND_OFF)
        counts.append(r_alone.newton_iterations)
    assert len(set(counts)) > 1, counts  # the designs do need different step counts
    assert r_batch.newton_iterations == max(counts)


def test_an_exact_step_that_is_not_a_descent_is_taken_again_with_projected_blocks(setup):
    # Exact contact blocks from the first step: far from the equilibrium K plus them is not
    # positive definite somewhere along the way, and that step is solved a second time.
    early = {"exact_below": 1.0, "curvature_below": 1.0}
    device, host = _solved(setup.model, **early), _solved(setup.model, device_control=False, **early)
    _assert_same_solve(device, host)
    assert device[2].band_solves > device[2].newton_iterations  # a step was solved again
    assert device[2].converged
    pcg = {"preconditioner": Preconditioner.BLOCK_JACOBI, **early}
    _assert_same_solve(_solved(setup.model, **pcg), _solved(setup.model, device_control=False, **pcg))


def test_replaced_weights_and_a_therapy_load_are_solved_with_not_a_stale_graph(setup):
    model = setup.model
    device = SolverQuasiStatic(model, SolverSettings(**FAST))
    host = SolverQuasiStatic(model, SolverSettings(**FAST, device_control=False))
    device.solve(model.state())  # captures its graph on the default weights and no load
    soft = np.full((model.design_count, model.node_count), 30.0)  # [N/mm]
    for solver in (device, host):
        solver.set_contact_weights(soft)
        solver.set_pressure(2e-3)  # [MPa], 20 cmH2O
    (x_device, r_device), (x_host, r_host) = device.solve(model.state()), host.solve(model.state())
    np.testing.assert_allclose(x_device.positions.numpy(), x_host.positions.numpy(), rtol=0, atol=ROUND_OFF)
    assert r_device.control == "device-graph" and r_device.converged
    assert r_device.newton_iterations == r_host.newton_iterations
    stiff = _solved(model)[1]
    assert np.abs(x_device.positions.numpy() - stiff).max() > 0.1  # the new inputs did change the fit
