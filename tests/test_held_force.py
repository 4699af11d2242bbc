"""The held frame force (warpmask.design.held_force): its gradient against central differences,
its force against the therapy fit's strap force, and a design that holds it where a free
design lets it fall.  On the coarse cushion of the built-in headform."""

from __future__ import annotations

import numpy as np
import pytest
from design_scenes import coarse_setup
from test_design_gradients import TIGHT, _directional_errors

from warpmask.design.map import DesignMap
from warpmask.design.weights import ObjectiveWeights
from warpmask.io.scene import SceneError, scene_from_mapping
from warpmask.sim.solver import SolverQuasiStatic
from warpmask.therapy.fit import solve_therapy
from warpmask.therapy.settings import TherapySettings

HOLD = 10.0


@pytest.fixture(scope="module")
def setup():
    return coarse_setup()


def test_held_force_gradient_matches_central_differences(setup):
    weights = ObjectiveWeights(leak=0.0, comfort=0.0, hold_force=HOLD)
    design_map = DesignMap(setup.model, solver_settings=TIGHT, weights=weights)
    start = design_map.evaluate(design_map.z0)
    r0 = start.terms[0]["frame_force_N"]
    assert r0 > 1.0
    # At the start the term is 0 (R = R0); away from it, w (R / R0 - 1)^2 of the reported R.
    rng = np.random.default_rng(0)
    z = 0.3 * rng.normal(size=design_map.variable_count)
    base, errors = _directional_errors(design_map, z, rng.normal(size=(3, z.size)))
    assert errors.max() < 1e-4, errors
    r = base.terms[0]["frame_force_N"]
    held = HOLD * (r / r0 - 1.0) ** 2
    assert abs(r / r0 - 1.0) > 1e-3  # the term and its gradient are not 0
    free = DesignMap(setup.model, solver_settings=TIGHT, weights=ObjectiveWeights(leak=0.0, comfort=0.0))
    assert base.objective - free.evaluate(z).objective == pytest.approx(held, rel=1e-6)


def test_frame_force_is_the_strap_force_the_placed_frame_needs(setup):
    """R, summed in the design's kernel, is the strap force of a displacement-controlled therapy
    fit without air (summed on the host from the same equilibrium's forces)."""
    weights = ObjectiveWeights(leak=0.0, comfort=0.0, hold_force=HOLD)
    design_map = DesignMap(setup.model, solver_settings=TIGHT, weights=weights)
    r = design_map.evaluate(design_map.z0).terms[0]["frame_force_N"]
    solver = SolverQuasiStatic(setup.model, TIGHT)
    fit = solve_therapy(solver, setup.model.state(), TherapySettings())
    assert fit.strap_force[0] == pytest.approx(r, rel=1e-7)


def test_a_design_holding_the_force_keeps_it_where_a_free_one_lets_it_fall(setup):
    from warpmask.commands.design import run_design
    from warpmask.commands.fit import solver_settings
    from warpmask.design.settings import design_settings_from_table

    changes = {}
    for weight in (0.0, 100.0):
        ds = design_settings_from_table({"steps": 6, "hold_force_weight": weight})
        result = run_design(setup, ds, solver_settings(setup.scene.solver))
        r0, r1 = result.initial.terms[0]["total_force_N"], result.final.terms[0]["total_force_N"]
        changes[weight] = r1 / r0 - 1.0
        assert result.final.terms[0]["E_leak"] < result.initial.terms[0]["E_leak"]
    assert changes[0.0] < -0.05, changes  # the free design presses less
    assert abs(changes[100.0]) < 0.5 * abs(changes[0.0]), changes


def test_held_force_needs_normalised_measures():
    with pytest.raises(SceneError, match="normalise"):
        scene_from_mapping({"face": {"headform": "medium"}, "design": {"hold_force_weight": 1.0, "normalise": False}})
    with pytest.raises(ValueError, match="normalise"):
        ObjectiveWeights(hold_force=1.0, normalise=False)
