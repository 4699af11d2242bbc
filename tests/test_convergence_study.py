"""The convergence study's Richardson estimate (tools/convergence_study.py) on sequences whose limit
and order are known."""

from __future__ import annotations

import pytest

from tools.convergence_study import richardson


@pytest.mark.parametrize("order", [1.0, 2.0, 3.3])
def test_richardson_recovers_the_limit_and_order_of_a_power_law(order):
    levels = [3.0 + 2.0 * h**order for h in (1.0, 0.5, 0.25)]  # spacing halved twice
    rich = richardson(levels)
    assert rich["order"] == pytest.approx(order, rel=1e-12)
    assert rich["converged"] == pytest.approx(3.0, rel=1e-12)
    assert rich["errors"] == pytest.approx([2.0 * h**order / 3.0 for h in (1.0, 0.5, 0.25)], rel=1e-9)


def test_richardson_makes_no_estimate_where_the_levels_do_not_converge_monotonically():
    rich = richardson([68.18, 62.68, 65.98])  # the total force of one cushion: down, then up
    assert rich["converged"] is None and rich["order"] is None
    assert rich["spread"] == pytest.approx((68.18 - 62.68) / 65.98)
    assert richardson([1.0, 1.5, 1.6]) is not None and richardson([1.0, 1.1, 1.3])["converged"] is None
    assert richardson([1.0, None, 2.0]) is None


def test_richardson_makes_no_estimate_from_barely_shrinking_differences():
    rich = richardson([4.288e-4, 2.686e-4, 1.508e-4])  # order 0.44: the extrapolation would go negative
    assert rich["converged"] is None and rich["spread"] == pytest.approx((4.288e-4 - 1.508e-4) / 1.508e-4)
