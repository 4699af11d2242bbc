"""Periodic cubic B-splines and periodic spline interpolation: periodicity, C2, exactness."""

import numpy as np
import pytest

from warpmask.geometry.bspline import PeriodicKnots, periodic_interpolation_matrix


@pytest.fixture(params=["uniform", "nonuniform"])
def knots(request):
    if request.param == "uniform":
        return PeriodicKnots.uniform(20)
    rng = np.random.default_rng(3)
    gaps = rng.uniform(0.5, 1.5, 12)
    tau = np.cumsum(gaps) / gaps.sum()
    return PeriodicKnots(np.sort(np.mod(tau - 0.37, 1.0)))


def test_partition_of_unity_and_derivatives(knots):
    t = np.linspace(0.0, 1.0, 401)
    assert np.allclose(knots.matrix(t).sum(axis=1), 1.0, atol=1e-12)
    assert np.allclose(knots.matrix(t, 1).sum(axis=1), 0.0, atol=1e-9)
    assert np.allclose(knots.matrix(t, 2).sum(axis=1), 0.0, atol=1e-7)
    assert (knots.matrix(t) >= -1e-14).all()


def test_c2_continuity_everywhere_including_the_seam(knots):
    rng = np.random.default_rng(0)
    cp = rng.normal(size=(knots.count, 3)) * 30.0
    # At every knot (where pieces meet) and at the period seam t = 0 == 1.
    at = np.concatenate([knots.tau, [0.0]])
    eps = 1e-7
    for d in range(3):
        left = knots.evaluate(cp, at - eps, d)
        right = knots.evaluate(cp, at + eps, d)
        scale = np.abs(knots.evaluate(cp, at, d)).max() + 1.0
        assert np.abs(left - right).max() / scale < 1e-4, f"derivative {d} jumps"
    # The third derivative does jump at knots (a cubic spline is C2, not C3): a wrong degree would not.
    jump3 = np.abs(knots.matrix(knots.tau + 1e-4, 2) @ cp - knots.matrix(knots.tau - 1e-4, 2) @ cp)
    assert jump3.max() > 1e-3


def test_periodicity(knots):
    rng = np.random.default_rng(1)
    cp = rng.normal(size=(knots.count, 2))
    t = rng.uniform(0.0, 1.0, 50)
    for d in range(3):
        assert np.allclose(knots.evaluate(cp, t, d), knots.evaluate(cp, t + 1.0, d), atol=1e-9)
        assert np.allclose(knots.evaluate(cp, t, d), knots.evaluate(cp, t - 2.0, d), atol=1e-9)


def test_derivative_matches_finite_difference(knots):
    rng = np.random.default_rng(2)
    cp = rng.normal(size=(knots.count, 3))
    t = rng.uniform(0.0, 1.0, 30)
    h = 1e-6
    fd = (knots.evaluate(cp, t + h) - knots.evaluate(cp, t - h)) / (2 * h)
    assert np.allclose(knots.evaluate(cp, t, 1), fd, rtol=1e-5, atol=1e-5)
    fd2 = (knots.evaluate(cp, t + h, 1) - knots.evaluate(cp, t - h, 1)) / (2 * h)
    assert np.allclose(knots.evaluate(cp, t, 2), fd2, rtol=1e-4, atol=1e-3)


def test_least_squares_fit_recovers_a_spline(knots):
    rng = np.random.default_rng(4)
    cp = rng.normal(size=(knots.count, 3)) * 10.0
    t = np.linspace(0.0, 1.0, 500, endpoint=False)
    fitted = knots.fit(t, knots.evaluate(cp, t))
    assert np.allclose(fitted, cp, atol=1e-8)


def test_periodic_interpolation_reproduces_keys_and_is_c2():
    rng = np.random.default_rng(5)
    tk = (np.arange(9) + rng.uniform(-0.3, 0.3, 9)) / 9.0 + 0.05
    values = rng.normal(size=(9, 4))
    w_keys = periodic_interpolation_matrix(tk, tk)
    assert np.allclose(w_keys, np.eye(9), atol=1e-12)
    eps = 1e-4
    for t0 in np.append(tk, 0.0):
        f = [periodic_interpolation_matrix(tk, [t0 + s * eps]) @ values for s in (-2, -1, 0, 1, 2)]
        d2_left = (f[2] - 2 * f[1] + f[0]) / eps**2
        d2_right = (f[4] - 2 * f[3] + f[2]) / eps**2
        scale = np.abs(d2_left).max() + 1.0
        # One-sided slopes differ by ~eps f'' when f' is continuous, by O(1) at a kink.
        d1_left, d1_right = (f[2] - f[1]) / eps, (f[3] - f[2]) / eps
        assert np.abs(d1_left - d1_right).max() < 2.0 * eps * scale
        assert np.abs(d2_left - d2_right).max() < 0.02 * scale
    # Against SciPy's periodic cubic spline (an independent implementation).
    from scipy.interpolate import CubicSpline

    t = np.linspace(0.0, 1.0, 333)
    ref = CubicSpline(np.append(tk, tk[0] + 1.0), np.vstack([values, values[:1]]), bc_type="periodic")
    assert np.abs(periodic_interpolation_matrix(tk, t) @ values - ref(tk[0] + np.mod(t - tk[0], 1.0))).max() < 1e-10
    # A periodic function sampled densely is reproduced closely (spline accuracy).
    tk = np.arange(24) / 24
    t = np.linspace(0, 1, 200)
    approx = periodic_interpolation_matrix(tk, t) @ np.sin(2 * np.pi * tk)
    assert np.abs(approx - np.sin(2 * np.pi * t)).max() < 1e-4


def test_bad_knots_rejected():
    with pytest.raises(ValueError):
        PeriodicKnots(np.array([0.0, 0.2, 0.1, 0.5]))
    with pytest.raises(ValueError):
        PeriodicKnots(np.array([0.0, 0.5, 1.0]))
    with pytest.raises(ValueError):
        periodic_interpolation_matrix(np.array([0.1, 0.1, 0.5]), np.array([0.2]))
