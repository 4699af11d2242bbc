"""The refinement-converging measures against a closed form: a cylindrical band of radius R and
height H pressed with p(theta) = p0 (1 + cos(theta) / 2), the same at every height.

Then the line load is Q(theta) = p(theta) L and the contact width C = L, with L the band's height
beyond the connector column's half cell; var Q / mean(Q)^2 = (1/2)^2 / 2 = 1/8 for any count of
evenly spaced profiles, and the root-mean-square pressure is p0 sqrt(1 + 1/8), whatever the
resolution, while the paper's squared nodal force sums fall as the band is refined."""

from __future__ import annotations

import numpy as np
import pytest

from warpmask.sim.resolved_measures import SEAL_PRESSURE, resolved_measures

R, H, P0 = 40.0, 12.0, 0.05  # [mm], [mm], [MPa]


def _band(n_t: int, n_u: int):
    """Surface grid, positions, nodal forces and areas of the pressed band (n_t profiles of n_u nodes)."""
    theta = 2.0 * np.pi * np.arange(n_t) / n_t
    u = np.linspace(0.0, H, n_u)
    grid = np.arange(n_t * n_u).reshape(n_t, n_u)
    x = np.stack([R * np.cos(theta)[:, None] + 0 * u, R * np.sin(theta)[:, None] + 0 * u, 0 * theta[:, None] + u], -1)
    width = R * np.sin(2.0 * np.pi / n_t)  # half the chord to the neighbours on either side
    du = np.full(n_u, H / (n_u - 1))
    du[[0, -1]] *= 0.5
    area = width * du[None, :] * np.ones((n_t, 1))
    p = P0 * (1.0 + 0.5 * np.cos(theta))[:, None] * np.ones((1, n_u))
    normal = np.stack([np.cos(theta), np.sin(theta), 0 * theta], -1)[:, None, :]
    force = (p * area)[..., None] * normal
    return grid, x.reshape(-1, 3), force.reshape(-1, 3), area.ravel()


@pytest.mark.parametrize("n_t, n_u", [(24, 5), (50, 11), (200, 41)])
def test_the_resolved_measures_match_the_closed_form_at_every_resolution(n_t, n_u):
    m = resolved_measures(*_band(n_t, n_u))
    length = H - 0.5 * H / (n_u - 1)  # the connector column's half cell is left out
    touching = np.tanh((P0 * 0.5 / SEAL_PRESSURE) ** 2)  # ~1: the least pressure is 13 times the seal's
    assert touching > 1.0 - 1e-12
    theta = 2.0 * np.pi * np.arange(n_t) / n_t
    np.testing.assert_allclose(m.line_load, P0 * (1.0 + 0.5 * np.cos(theta)) * length, rtol=1e-12)
    np.testing.assert_allclose(m.contact_width, length, rtol=1e-12)
    assert m.seal_variation == pytest.approx(0.125, rel=1e-12)
    assert m.rms_pressure == pytest.approx(P0 * np.sqrt(1.125), rel=1e-12)
    assert m.contact_area == pytest.approx(2.0 * np.pi * R * np.sin(2.0 * np.pi / n_t) / (2 * np.pi / n_t) * length)


def test_the_paper_s_force_sums_fall_with_refinement_where_the_resolved_ones_stay():
    coarse, fine = _band(50, 11), _band(100, 21)
    paper = [np.sum(np.linalg.norm(f, axis=1) ** 2) / n_t for f, n_t in ((coarse[2], 50), (fine[2], 100))]  # mean F_j
    assert paper[0] / paper[1] == pytest.approx(8.0, rel=0.1)  # nodal forces halve twice; twice the nodes
    a, b = resolved_measures(*coarse), resolved_measures(*fine)
    assert b.line_load.mean() == pytest.approx(a.line_load.mean(), rel=0.05)
    assert b.rms_pressure == pytest.approx(a.rms_pressure, rel=1e-12)


def test_a_cushion_that_touches_nothing_has_no_seal_variation_or_rms_pressure():
    grid, x, force, area = _band(24, 5)
    m = resolved_measures(grid, x, 0.0 * force, area)
    assert m.seal_variation is None and m.rms_pressure is None and m.contact_area == 0.0
