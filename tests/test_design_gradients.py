"""Gradients of the design objective against central finite differences (issue: design, 3).

All on a coarse cushion of the built-in headform (320 tets), in float64 end to end, so central
differences resolve the derivative to about 1e-7.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from design_scenes import coarse_setup

from warpmask.design.map import DesignMap, GradientMethod
from warpmask.design.objective import ShapeTerms
from warpmask.design.weights import ConstraintSettings, ObjectiveWeights
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import Preconditioner, SolveMode, SolverSettings

TIGHT = SolverSettings(tolerance=1e-10, newton_iterations=200)


@pytest.fixture(scope="module")
def setup():
    return coarse_setup()


@pytest.fixture(scope="module")
def adjoint_map(setup):
    return DesignMap(setup.model, solver_settings=TIGHT)


def _directional_errors(design_map, z, directions, h=1e-4):
    base = design_map.evaluate(z, True)
    assert base.valid, base.reason
    errors = []
    for v in directions:
        fd = (design_map.evaluate(z + h * v).objective - design_map.evaluate(z - h * v).objective) / (2 * h)
        errors.append(abs(base.gradient @ v - fd) / max(abs(fd), 1e-12))
    return base, np.array(errors)


def test_adjoint_gradient_matches_central_differences(adjoint_map):
    design_map = adjoint_map
    rng = np.random.default_rng(0)
    # Away from the start, so every regularisation term is active and non-zero.
    z = 0.3 * rng.normal(size=design_map.variable_count)
    base, errors = _directional_errors(design_map, z, rng.normal(size=(3, z.size)))
    assert base.terms[0]["E_regu"] > 1e-3
    assert base.adjoint_residual < 1e-8
    assert errors.max() < 1e-3, errors
    # Single coordinates too: the ridge height and flap end of the first key profile.
    _, errors = _directional_errors(design_map, z, np.eye(z.size)[[1, 5, 6]])
    assert errors.max() < 1e-3, errors


def test_step_study_puts_the_adjoint_s_error_below_the_central_difference_floor(adjoint_map):
    """The gap between the adjoint and a central difference is the difference's own error: it
    falls as h^2 (100-fold a decade of h), and a fourth-order difference agrees with the adjoint
    to better than any central difference can (at h = 1e-5 round-off holds it at about 3e-7)."""
    design_map = adjoint_map
    rng = np.random.default_rng(0)
    z = 0.3 * rng.normal(size=design_map.variable_count)
    v = rng.normal(size=z.size)
    exact = design_map.evaluate(z, True).gradient @ v

    def objective(t):
        return design_map.evaluate(z + t * v).objective

    def central(h):
        return (objective(h) - objective(-h)) / (2 * h)

    errors = {h: abs(central(h) - exact) / abs(exact) for h in (1e-2, 1e-3)}
    assert 50.0 < errors[1e-2] / errors[1e-3] < 200.0, errors  # second order: the difference's error
    h = 1e-3
    fourth = (8.0 * (objective(h) - objective(-h)) - (objective(2 * h) - objective(-2 * h))) / (12.0 * h)
    assert abs(fourth - exact) / abs(exact) < 1e-7


def test_adjoint_gradient_with_a_free_trajectory(setup):
    design_map = DesignMap(setup.model, solver_settings=TIGHT, free_trajectory=True)
    rng = np.random.default_rng(1)
    # Profiles 0.2 mm off, trajectory control points 0.02 mm (a wiggly trajectory folds the shell).
    z = 0.2 * rng.normal(size=design_map.variable_count)
    z[setup.design.key_profiles.shape[0] * 7 :] *= 0.1
    base, errors = _directional_errors(design_map, z, rng.normal(size=(2, z.size)))
    assert base.terms[0]["boundary"] > 0.0  # the connector edge left its curve: the penalty acts
    assert errors.max() < 1e-3, errors


def test_multi_expression_objective_is_the_weighted_sum_and_its_gradient_matches(setup):
    builder = ModelBuilder()
    for dz in (0.0, 0.6):
        builder.add_cushion(setup.design, builder.add_face(setup.face.translated(np.array([0.0, 0.0, dz]))))
    model = builder.finalize(resolution=setup.model.resolution, device="cpu")
    weights = np.array([0.25, 0.75])
    design_map = DesignMap(model, solver_settings=TIGHT, expression_weights=weights)
    rng = np.random.default_rng(2)
    z = 0.2 * rng.normal(size=design_map.variable_count)
    base, errors = _directional_errors(design_map, z, rng.normal(size=(2, z.size)))
    assert np.isclose(base.objective, weights @ base.per_design)
    assert base.per_design[1] != pytest.approx(base.per_design[0], rel=1e-3)  # the faces differ
    assert errors.max() < 1e-3, errors


@pytest.mark.parametrize("preconditioner", [Preconditioner.AUTO, Preconditioner.BLOCK_JACOBI])
def test_tape_gradient_is_the_derivative_of_the_truncated_solve(setup, preconditioner):
    # AUTO: the exact band steps; BLOCK_JACOBI: truncated PCG steps (20 iterations a step).
    solver = SolverSettings(mode=SolveMode.FIXED, newton_iterations=3, cg_iterations=20, preconditioner=preconditioner)
    design_map = DesignMap(setup.model, solver_settings=solver, method=GradientMethod.TAPE)
    assert (design_map.solver.band is not None) == (preconditioner is Preconditioner.AUTO)
    rng = np.random.default_rng(3)
    z = 0.03 * rng.normal(size=design_map.variable_count)
    base, errors = _directional_errors(design_map, z, rng.normal(size=(2, z.size)), h=1e-5)
    assert base.tape_bytes > 0
    assert errors.max() < 1e-4, errors


def test_tape_gradient_of_exact_steps_tends_to_the_adjoint_as_the_solve_converges(setup, adjoint_map):
    """With the band's exact steps the fixed-iteration solve is a smooth map: its tape gradient
    approaches the equilibrium's step by step (no erratic PCG truncation), to round-off."""
    adjoint = adjoint_map
    rng = np.random.default_rng(4)
    z = 0.2 * rng.normal(size=adjoint.variable_count)
    reference = adjoint.evaluate(z, True).gradient
    errors, memory = [], []
    for newton in (1, 3, 6, 12):
        tape = DesignMap(
            setup.model,
            solver_settings=SolverSettings(mode=SolveMode.FIXED, newton_iterations=newton),
            method=GradientMethod.TAPE,
        )
        result = tape.evaluate(z, True)
        errors.append(np.linalg.norm(result.gradient - reference) / np.linalg.norm(reference))
        memory.append(result.tape_bytes)
    assert errors[0] > 1e-2, errors  # one step's map is not the equilibrium's
    assert all(b < a for a, b in zip(errors, errors[1:])), errors  # monotone: a smooth map
    assert errors[-1] < 1e-8, errors
    assert memory == sorted(memory) and memory[0] < memory[-1]


def test_constraint_terms_match_central_differences_where_active():
    """The convexity penalty and the three barriers, each pushed into its active range."""
    rng = np.random.default_rng(5)
    profiles = np.tile([0.0, 0.0, 0.1, 8.0, 6.0, 6.0, 20.0, -10.0, 3.0], (6, 1))[None] + 0.1 * rng.normal(
        size=(1, 6, 9)
    )
    samples = profiles.copy()
    volume0 = wp.array(np.full((1, 4), 2.0), dtype=wp.float64)
    # Margins and thresholds above the values, so every term is active.
    constraints = ConstraintSettings(
        convex_margin=0.99, height_threshold=20.0, volume_threshold=1.5, offset_threshold=5.0
    )
    terms = ShapeTerms(
        initial_profiles=profiles - 0.05,
        initial_volume=volume0,
        edge_nodes=np.zeros(1, dtype=int),
        connector_curve=None,
        weights=ObjectiveWeights(),
        constraints=constraints,
        thickness=3.0,
        device="cpu",
    )
    volume = np.array([[1.0, 1.5, 2.5, 0.5]])

    def total(p, s, v, grad=False):
        arrays = [wp.array(a, dtype=wp.float64, requires_grad=grad) for a in (p, s, v)]
        tape = wp.Tape()
        with tape:
            out, _, _ = terms.launch(*arrays, None, requires_grad=grad)
        if grad:
            tape.backward(grads={out: wp.ones(out.shape, dtype=wp.float64)})
            return out.numpy(), [a.grad.numpy() for a in arrays]
        return out.numpy()

    values, grads = total(profiles, samples, volume, True)
    assert np.all(values[0, [5, 6, 7, 9]] > 0.0)  # convexity, height field, volume, offset all active
    h = 1e-6
    for k, base in enumerate((profiles, samples, volume)):
        v = rng.normal(size=base.shape)
        args = [profiles, samples, volume]
        plus, minus = list(args), list(args)
        plus[k], minus[k] = base + h * v, base - h * v
        fd = (total(*plus).sum() - total(*minus).sum()) / (2 * h)
        assert np.isclose(np.sum(grads[k] * v), fd, rtol=1e-6), (k, np.sum(grads[k] * v), fd)


def test_offset_ratio_is_one_plus_thickness_times_the_profile_curvature():
    """1 + tau kappa from the kernel against the curvature of the profile curve (host formula,
    central differences in u), on both halves."""
    from warpmask.geometry.cushion import profile_points
    from warpmask.kernels.shape_terms import OFFSET_SAMPLES

    rng = np.random.default_rng(6)
    profiles = np.tile([0.3, -0.2, 0.15, 8.0, 6.0, 6.0, 20.0, -10.0, 3.0], (1, 3, 1)) + 0.3 * rng.normal(size=(1, 3, 9))
    terms = ShapeTerms(
        initial_profiles=profiles,
        initial_volume=wp.ones((1, 1), dtype=wp.float64),
        edge_nodes=np.zeros(1, dtype=int),
        connector_curve=None,
        weights=ObjectiveWeights(),
        constraints=ConstraintSettings(),
        thickness=3.0,
        device="cpu",
    )
    p = wp.array(profiles, dtype=wp.float64)
    _, ratio, _ = terms.launch(p, p, wp.ones((1, 1), dtype=wp.float64), None)
    s = np.linspace(0.0, 1.0, OFFSET_SAMPLES)
    u = np.concatenate([0.5 * s, 0.5 + 0.5 * s])
    inner = np.r_[1 : OFFSET_SAMPLES - 1, OFFSET_SAMPLES + 1 : 2 * OFFSET_SAMPLES - 1]  # differences stay on one half
    h = 1e-5
    for j in range(3):
        a, b, c = (profile_points(profiles[0, j], u[inner] + k * h) for k in (-1, 0, 1))
        d1, d2 = (c - a) / (2 * h), (c - 2 * b + a) / h**2
        kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
        err = np.abs(ratio.numpy()[0, j, inner] - (1.0 + 3.0 * kappa))
        assert err.max() < 1e-4, (np.argmax(err), err.max())


def test_adjoint_gradient_of_a_neo_hookean_cushion_matches_central_differences():
    # The adjoint solves with the exact Neo-Hookean Hessian (the Newton steps use the projected
    # one): with the rest stiffness there, as before, this gradient was off.
    design_map = DesignMap(coarse_setup(material={"model": "neo-hookean"}).model, solver_settings=TIGHT)
    rng = np.random.default_rng(0)
    z = 0.3 * rng.normal(size=design_map.variable_count)
    base, errors = _directional_errors(design_map, z, rng.normal(size=(3, z.size)))
    assert base.adjoint_residual < 1e-8
    assert errors.max() < 1e-4, errors
