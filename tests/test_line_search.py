"""The Newton step's line search on the device (kernels/line_search.py: every trial at once, the
non-contact energy in closed form) against the host's trial-by-trial search it replaces for the
linear model: the same step at every stage of a fit, and a design left out gets none."""

import numpy as np
import pytest
import warp as wp
from design_scenes import coarse_setup

from warpmask.kernels import pcg as pcg_kernels
from warpmask.sim.solver import SolverQuasiStatic, SolverSettings, _slopes


@pytest.fixture(scope="module")
def solver():
    setup = coarse_setup()
    return SolverQuasiStatic(setup.model)


def _searches(solver, x, active):
    g, block, energy, phi, f = solver.gradient(x)
    _, res, _ = solver._residual(g, phi, f)
    r = wp.zeros_like(g)
    wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[solver.model.fixed, g], outputs=[r], device="cpu")
    p, _, _ = solver._cg(x, r, block, 400, 1e-8, band=True)
    slope = np.minimum(_slopes(g, p), 0.0)
    host = solver._line_search(x, p, energy.numpy(), res, slope, active=active).numpy()
    device = solver._line_search_on_device(x, p, f, energy, res, slope, active=active).numpy()
    return host, device, p


def test_the_device_line_search_takes_the_host_s_step_along_a_fit(solver):
    model = solver.model
    x = model.state().positions
    chosen = []
    for newton in range(8):  # from rest (deep in the skin) to near the equilibrium
        host, device, p = _searches(solver, x, np.ones(1, dtype=bool))
        assert device.tolist() == host.tolist(), newton
        chosen.append(float(device[0]))
        moved = wp.zeros_like(x)
        step = wp.array(device, dtype=wp.float64, device="cpu")
        wp.launch(pcg_kernels.axpy_kernel, dim=x.shape, inputs=[x, p, step], outputs=[moved], device="cpu")
        x = moved
    assert min(chosen) < 1.0 and max(chosen) == 1.0  # it backtracked, and took full steps
    host, device, _ = _searches(solver, x, np.zeros(1, dtype=bool))
    assert host.tolist() == device.tolist() == [0.0]


def test_a_fit_reads_back_three_times_a_newton_step_or_less():
    from warpmask.sim.counters import count_device_work

    setup = coarse_setup()
    solver = SolverQuasiStatic(setup.model, SolverSettings())
    with count_device_work() as work:
        _, report = solver.solve(setup.model.state())
    assert report.converged and report.newton_iterations > 2
    # The residual, the slope and the step taken a Newton step, the report's state at the end.
    assert work.read_backs <= 3 * (report.newton_iterations + 1) + 6, (work, report.newton_iterations)


def test_the_fixed_solve_s_closed_form_trial_energies_match_evaluated_ones(solver):
    """The fixed-iteration solve's table of trial energies (closed form but for the contact)
    against the energy evaluated at every trial point, from rest, where the steps cross the skin."""
    model = solver.model
    x = model.state().positions
    g, block, energy, phi, f = solver.gradient(x)
    r = wp.zeros_like(g)
    wp.launch(pcg_kernels.negate_masked_kernel, dim=r.shape, inputs=[model.fixed, g], outputs=[r], device="cpu")
    p, _, _ = solver._cg(x, r, block, 400, 1e-8, band=True)
    trials = [0.0] + [0.5**k for k in range(12)]
    steps = wp.array(trials, dtype=wp.float64)
    constant = [wp.full(model.design_count, a, dtype=wp.float64) for a in trials]
    closed = solver._trial_table(x, p, f, energy, steps).numpy()
    evaluated = solver._trial_table_evaluated(x, p, energy, constant).numpy()
    assert np.ptp(evaluated) > 1e-3 * np.abs(evaluated).max()  # the trials differ
    np.testing.assert_allclose(closed, evaluated, rtol=1e-10, atol=1e-10 * np.abs(evaluated).max())


def test_the_later_trials_are_asked_for_only_where_no_early_trial_meets_armijo():
    """``more_trials_kernel`` flags a batch whose active design met Armijo's condition in none of
    the first slots (then the device loop evaluates the later trials, which only then can change
    a choice): a design with an Armijo slot among them, or not active, asks for nothing; one
    whose only Armijo slot lies later, or whose early Armijo slot has a non-finite residual, does."""
    from warpmask.kernels import line_search as line_search_kernels

    steps = np.concatenate([[0.0], 0.5 ** np.arange(7)])  # slot 0: the current positions

    def flag(armijo_slot: int, active: int = 1, residual=1.0) -> int:
        # E(x + a p) = E(x) + c_k (no non-contact part): Armijo where c_k <= -1e-4 a (slope -1)
        contact = np.ones((1, steps.size))
        contact[0, 0] = 0.0
        contact[0, armijo_slot] = -1.0
        squared = np.ones((1, steps.size))
        squared[0, armijo_slot] = residual
        real = lambda a: wp.array(np.asarray(a, dtype=np.float64), dtype=wp.float64)  # noqa: E731
        more = wp.zeros(1, dtype=wp.int32)
        wp.launch(
            line_search_kernels.more_trials_kernel,
            dim=1,
            inputs=[
                real(steps),
                4,
                real([10.0]),
                real([0.0]),
                real([0.0]),
                wp.array(contact, dtype=wp.float64),
                wp.array(squared, dtype=wp.float64),
                real([-1.0]),
                wp.array([active], dtype=wp.int32),
            ],
            outputs=[more],
        )
        return int(more.numpy()[0])

    assert flag(2) == 0  # the step 1/2 meets Armijo: the later trials cannot change the choice
    assert flag(6) == 1  # only a later, smaller step does
    assert flag(6, active=0) == 0  # a design that no longer runs asks for nothing
    assert flag(2, residual=np.inf) == 1  # select_trial_kernel skips a non-finite trial: look further
