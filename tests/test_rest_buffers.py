"""A solver's buffers across rest shapes (warpmask.sim.solver.set_rest): off a tape the rest,
Dm^-1, the volumes and the elastic blocks are rewritten in place, so the in-place PCG's workspace
(the band's K reassembled) and the device Newton loop with its captured graph serve the next
shape; the solve must equal a fresh solver's at that shape to the bit.  On a tape the arrays are
the tape's own, and the buffers come back off it."""

from dataclasses import replace

import numpy as np
import pytest
import warp as wp

from warpmask.commands.placement import setup_scene
from warpmask.geometry.sweep import ShellResolution
from warpmask.io.scene import load_scene
from warpmask.sim.model import State
from warpmask.sim.solver import SolverQuasiStatic

RES = ShellResolution(n_u=7, n_t=30, n_h=2)


@pytest.fixture(scope="module")
def shell():
    return setup_scene(replace(load_scene("default"), resolution=RES), device="cpu").model


def _moved(shell, mm: float) -> wp.array:
    """The rest shell moved rigidly by ``mm`` along z (a frame pushed in or let out)."""
    return wp.array(shell.rest_numpy(0)[None] + np.array([0.0, 0.0, mm]), dtype=wp.vec3d, device="cpu")


def test_a_new_rest_shape_replays_the_solver_s_graph_and_solves_as_a_fresh_solver(shell):
    solver = SolverQuasiStatic(shell)
    start, _ = solver.solve(shell.state())
    solver.set_rest(_moved(shell, 0.3))
    solver.solve(State(positions=solver.pin(start.positions)))  # a warm solve: its loop's graph captured
    loop = solver._device_newton
    graphs = {slot: graph for slot, (_, graph) in loop._graphs.items()}
    buffers = (solver.rest.ptr, solver.inv_dm.ptr, solver.volume.ptr, solver._workspace.band.diagonal.ptr)
    later = _moved(shell, -0.4)
    solver.set_rest(later)
    got, report = solver.solve(State(positions=solver.pin(start.positions)))
    assert report.converged
    assert solver._device_newton is loop
    assert all(loop._graphs[slot][1] is graph for slot, graph in graphs.items())  # replayed, not captured again
    assert (solver.rest.ptr, solver.inv_dm.ptr, solver.volume.ptr, solver._workspace.band.diagonal.ptr) == buffers
    fresh = SolverQuasiStatic(shell)
    fresh.set_rest(later)
    expected, _ = fresh.solve(State(positions=fresh.pin(start.positions)))
    assert np.abs(got.positions.numpy() - start.positions.numpy()).max() > 0.1  # another equilibrium
    assert np.array_equal(got.positions.numpy(), expected.positions.numpy())
    # The caller's array is copied, not kept: moving it afterwards moves nothing.
    later.fill_(0.0)
    assert np.array_equal(solver.rest.numpy(), fresh.rest.numpy())


def test_a_taped_rest_shape_has_arrays_of_its_own_and_the_buffers_come_back_off_the_tape(shell):
    solver = SolverQuasiStatic(shell)
    own = solver.rest
    taped = wp.clone(_moved(shell, 0.2), requires_grad=True)
    solver.set_rest(taped, requires_grad=True)
    assert solver.rest is taped and solver.volume.requires_grad and solver.volume.ptr != own.ptr
    solver.set_rest(_moved(shell, 0.2))
    assert solver.rest is own and not solver.volume.requires_grad
    np.testing.assert_array_equal(own.numpy(), _moved(shell, 0.2).numpy())


def test_a_solve_off_the_tape_after_a_taped_rest_shape_solves_that_shape(shell):
    # A design's tape gradient sets its rest shape on the tape, then solves off it: the solve must
    # be that shape's, not the solver's buffers' last shape.
    solver = SolverQuasiStatic(shell)
    start, _ = solver.solve(shell.state())
    solver.set_rest(_moved(shell, 0.3))
    solver.solve(State(positions=solver.pin(start.positions)))  # the buffers hold this shape
    solver.set_rest(wp.clone(_moved(shell, -0.4), requires_grad=True), requires_grad=True)
    solver.requires_grad = False
    got, report = solver.solve(State(positions=solver.pin(start.positions)))
    assert report.converged
    fresh = SolverQuasiStatic(shell)
    fresh.set_rest(_moved(shell, -0.4))
    expected, _ = fresh.solve(State(positions=fresh.pin(start.positions)))
    assert np.array_equal(got.positions.numpy(), expected.positions.numpy())
