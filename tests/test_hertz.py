"""Hertz contact: a rigid sphere pressed into an elastic block, against the analytic solution."""

import pytest

from tools.hertz import hertz_case


@pytest.fixture(scope="module")
def cases():
    mesh = [hertz_case(c, size=20.0) for c in (8, 16, 24)]
    return {"mesh": mesh, "size": [mesh[2], hertz_case(36, size=30.0)]}  # the same cell size, a bigger block


def test_every_case_converges(cases):
    for case in cases["mesh"] + cases["size"]:
        assert case["status"] == "converged", case


def test_refinement_converges(cases):
    ratios = [c["force_N"] / c["hertz_force_N"] for c in cases["mesh"]]
    # Refining settles the force: each refinement changes it less, the last within a few per cent.
    assert abs(ratios[2] - ratios[1]) < abs(ratios[1] - ratios[0])
    assert abs(ratios[2] - ratios[1]) < 0.05 * ratios[2]
    radius = [c["contact_radius_mm"] / c["hertz_radius_mm"] for c in cases["mesh"]]
    assert abs(radius[2] - 1.0) < abs(radius[0] - 1.0)


def test_half_space_limit_matches_hertz(cases):
    (a, b) = cases["size"]
    ra, rb = (c["force_N"] / c["hertz_force_N"] for c in (a, b))
    assert rb < ra  # a bigger block is closer to the half-space
    # Stiffening ~ 1 / size: extrapolate the two finest meshes to the half-space.
    limit = (rb * b["size_mm"] - ra * a["size_mm"]) / (b["size_mm"] - a["size_mm"])
    assert abs(limit - 1.0) < 0.10, f"half-space force / Hertz = {limit:.3f}"
    assert abs(rb - 1.0) < 0.15
    assert abs(b["contact_radius_mm"] / b["hertz_radius_mm"] - 1.0) < 0.15
