"""The objective's term registry (warpmask.design.terms): a term added in a few lines enters the
objective, E_regu and the adjoint gradient.

On the coarse cushion of the built-in headform (320 tets), float64 throughout, as in
test_design_gradients.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from design_scenes import coarse_setup
from test_design_gradients import TIGHT, _directional_errors

from warpmask.design.map import VARIABLE_COLUMNS, DesignMap
from warpmask.design.terms import TERMS, ShapeLaunch, Term, TermRole
from warpmask.geometry.cushion import ProfileParam

KEY = 2  # the key profile the toy term pulls
PULL_WEIGHT = 2.0
PULL_TARGET = 1.0  # [mm] the ridge height change it pulls toward


@wp.kernel
def pull_kernel(
    # Model:
    weights: wp.array(dtype=wp.float64),
    column: int,
    initial: wp.array3d(dtype=wp.float64),
    key: int,
    param: int,
    target: wp.float64,
    # Inputs:
    profiles: wp.array3d(dtype=wp.float64),
    # Outputs:
    terms_out: wp.array2d(dtype=wp.float64),
):
    """w (p - p0 - target)^2 of column ``param`` of key profile ``key`` (into ``column``)."""
    d = wp.tid()
    r = profiles[d, key, param] - initial[d, key, param] - target
    terms_out[d, column] = weights[column] * r * r


def _pull(shape, inputs, out):
    wp.launch(
        pull_kernel,
        dim=inputs.profiles.shape[0],
        inputs=[
            shape.term_weights,
            shape.columns["pull"],
            shape.initial,
            KEY,
            int(ProfileParam.B0_Y),
            wp.float64(PULL_TARGET),
            inputs.profiles,
        ],
        outputs=[out.terms],
        device=shape.device,
    )


#: The registry with the toy term: a regulariser, so E_regu and w3 take it in.
PULL = Term(name="pull", role=TermRole.REGULARISER, weight=lambda w, c: PULL_WEIGHT, launch=ShapeLaunch(run=_pull))
REGISTRY = TERMS + (PULL,)


@pytest.fixture(scope="module")
def setup():
    return coarse_setup()


@pytest.fixture(scope="module")
def pull_map(setup):
    return DesignMap(setup.model, solver_settings=TIGHT, terms=REGISTRY)


def _z(design_map, seed):
    return 0.3 * np.random.default_rng(seed).normal(size=design_map.variable_count)


def test_an_added_term_has_the_adjoint_gradient_of_central_differences(setup, pull_map):
    z = _z(pull_map, 0)
    ridge = KEY * len(VARIABLE_COLUMNS) + VARIABLE_COLUMNS.index(ProfileParam.B0_Y)
    directions = np.concatenate([np.random.default_rng(1).normal(size=(2, z.size)), np.eye(z.size)[[ridge]]])
    base, errors = _directional_errors(pull_map, z, directions)
    pull = PULL_WEIGHT * (z[ridge] - PULL_TARGET) ** 2  # b0_y moves z mm (scale 1)
    assert base.terms[0]["pull"] == pytest.approx(pull, rel=1e-12)
    assert errors.max() < 1e-3, errors
    # The term's share of the gradient is its own: 2 w (b0_y - b0_y0 - target) on the ridge height.
    plain = DesignMap(setup.model, solver_settings=TIGHT).evaluate(z, True)
    expected = np.zeros(z.size)
    expected[ridge] = 2.0 * PULL_WEIGHT * (z[ridge] - PULL_TARGET)
    assert np.abs(base.gradient - plain.gradient - expected).max() < 1e-6 * np.abs(expected).max()


def test_e_regu_is_the_sum_of_the_terms_marked_regulariser(pull_map):
    evaluation = pull_map.evaluate(_z(pull_map, 2))
    assert evaluation.valid, evaluation.reason
    row = evaluation.terms[0]
    regularisers = [t.name for t in REGISTRY if t.role is TermRole.REGULARISER]
    assert "pull" in regularisers and row["pull"] > 0.0
    assert row["E_regu"] == pytest.approx(sum(row[name] for name in regularisers), rel=1e-14)
    # The device objective (role sums) agrees: E_leak / s1 + E_comf / s2 + w3 E_regu + the constraints.
    scale = pull_map.leak_scale.numpy()[0], pull_map.comfort_scale.numpy()[0]
    constraints = sum(row[t.name] for t in REGISTRY if t.role is TermRole.CONSTRAINT)
    expected = row["E_leak"] / scale[0] + row["E_comf"] / scale[1] + row["E_regu"] + constraints
    assert evaluation.objective == pytest.approx(expected, rel=1e-12)
