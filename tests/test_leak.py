"""The seal check's leak estimate (warpmask.therapy.seal.profile_leaks, SealCriterion.LEAK):
Poiseuille flow between plates against its closed form and in SI units, the linear-gap segment
against a fine quadrature of the same gap, a touching node closing its profile.  On the FEM (a
ridge lifted off the skin leaks there, the cushion built to seal leaks nothing):
tests/test_therapy.py::test_seal_check_on_a_cushion_built_to_seal_and_one_built_to_leak."""

from __future__ import annotations

import numpy as np
import pytest

from warpmask.io.scene import SceneError, scene_from_mapping
from warpmask.therapy.seal import AIR_VISCOSITY, L_PER_MIN, profile_leaks
from warpmask.therapy.settings import CMH2O_MPA, SealCriterion

P20 = 20.0 * CMH2O_MPA  # [MPa]


def _ring(n_t=24, n_u=9, radius=40.0, length=6.0):
    """Profiles on a cylinder: (n_t, n_u, 3) [mm], each a straight line of ``length`` along z."""
    theta = 2.0 * np.pi * np.arange(n_t) / n_t
    z = np.linspace(0.0, length, n_u)
    x = np.stack(
        np.broadcast_arrays(radius * np.cos(theta)[:, None], radius * np.sin(theta)[:, None], z[None, :]), axis=-1
    )
    return x, 2.0 * radius * np.sin(np.pi / n_t)  # the nodes and the chord to a neighbour [mm]


def test_a_uniform_gap_leaks_the_plane_poiseuille_flow():
    x, chord = _ring()
    h = 0.2
    q = profile_leaks(x, np.full(x.shape[:2], h), P20)
    expected = P20 * chord * h**3 / (12.0 * AIR_VISCOSITY * 6.0)  # Q = p w h^3 / (12 mu L) [mm^3/s]
    assert q == pytest.approx(np.full(len(x), expected), rel=1e-12)
    # The same slit in SI units (Pa, m, Pa s): the unit conversions to L/min.
    si = 20.0 * 98.0665 * (chord * 1e-3) * (h * 1e-3) ** 3 / (12.0 * 1.8e-5 * 6.0e-3)  # [m^3/s]
    assert q[0] * L_PER_MIN == pytest.approx(si * 1e3 * 60.0, rel=1e-9)


def test_a_linear_gap_segment_matches_a_fine_quadrature_of_the_same_gap():
    coarse, _ = _ring(n_u=2)
    fine, _ = _ring(n_u=4001)
    gap = lambda x: 0.05 + 0.3 * x[..., 2] / 6.0  # noqa: E731 - linear from 0.05 to 0.35 mm
    assert profile_leaks(coarse, gap(coarse), P20) == pytest.approx(profile_leaks(fine, gap(fine), P20), rel=1e-6)


def test_a_touching_node_closes_its_profile_and_only_its_own():
    x, _ = _ring()
    gap = np.full(x.shape[:2], 0.3)
    gap[5, 4] = -0.01  # grazing: in contact, at any contact pressure
    q = profile_leaks(x, gap, P20)
    assert q[5] == 0.0 and np.all(q[np.arange(len(x)) != 5] > 0.0)


def test_seal_criterion_from_the_scene():
    scene = scene_from_mapping(
        {"face": {"headform": "medium"}, "therapy": {"seal_criterion": "leak", "leak_limit": 10.0}}
    )
    assert scene.therapy.seal_criterion is SealCriterion.LEAK and scene.therapy.leak_limit == 10.0
    with pytest.raises(SceneError, match="seal_criterion"):
        scene_from_mapping({"face": {"headform": "medium"}, "therapy": {"seal_criterion": "tight"}})
