"""The expression sampler: a face draws a few groups of shapes that act together, both sides of a
paired shape within the stated asymmetry, and every shape of the ARKit set is reachable."""

from __future__ import annotations

import numpy as np
import pytest

from warpmask.face.expressions import (
    ASYMMETRY,
    EXPRESSION_GROUPS,
    MAX_GROUPS,
    ExpressionSampler,
    expression_weights,
)

NAMES = sorted({s for alts in EXPRESSION_GROUPS.values() for alt in alts for s in alt})


def test_the_groups_name_the_fifty_three_shapes_of_the_shared_model_each_once():
    shapes = [s for alts in EXPRESSION_GROUPS.values() for alt in alts for s in alt]
    assert len(NAMES) == 53
    assert "jawOpen" in NAMES and "mouthSmile_L" in NAMES and "cheekPuff_R" in NAMES
    # a shape in two groups would be set twice (the second group overwriting the first)
    owner = {}
    for group, alts in EXPRESSION_GROUPS.items():
        for s in {s for alt in alts for s in alt}:
            assert owner.setdefault(s, group) == group
    assert len(set(shapes)) == 53


def test_a_face_shows_a_few_groups_at_one_intensity_each_with_sides_alike():
    rng = np.random.default_rng(3)
    index = {n: i for i, n in enumerate(NAMES)}
    seen_groups, seen_shapes, counts = set(), set(), set()
    for _ in range(3000):
        w, shown = expression_weights(NAMES, ExpressionSampler.GROUPS, 0.8, rng)
        assert len(shown) == len(set(shown)) <= MAX_GROUPS
        counts.add(len(shown))
        assert np.all((w >= 0.0) & (w <= 0.8))
        active = {NAMES[i] for i in np.flatnonzero(w)}
        allowed = {s for g in shown for alt in EXPRESSION_GROUPS[g] for s in alt}
        assert active <= allowed  # nothing outside the groups shown
        for g in shown:  # one alternative of each group, never two (jaw left and right)
            group_active = {s for alt in EXPRESSION_GROUPS[g] for s in alt if w[index[s]] > 0}
            assert any(group_active <= set(alt) for alt in EXPRESSION_GROUPS[g])
        for name in active:
            if name.endswith("_L") and name[:-2] + "_R" in active:
                left, right = w[index[name]], w[index[name[:-2] + "_R"]]
                assert min(left, right) >= (1.0 - ASYMMETRY) * max(left, right) - 1e-12
        seen_groups |= set(shown)
        seen_shapes |= active
    assert counts == set(range(MAX_GROUPS + 1))
    assert seen_groups == set(EXPRESSION_GROUPS)
    assert seen_shapes == set(NAMES)


def test_every_sets_all_shapes_and_a_group_missing_from_the_basis_is_never_drawn():
    rng = np.random.default_rng(0)
    w, shown = expression_weights(NAMES, ExpressionSampler.EVERY, 0.5, rng)
    assert shown == [] and np.all((w > 0.0) & (w < 0.5))
    partial = [n for n in NAMES if n != "mouthClose"]  # the jaw-open group names it in one alternative
    for _ in range(500):
        w, shown = expression_weights(partial, ExpressionSampler.GROUPS, 1.0, rng)
        assert "jaw open" not in shown and w[partial.index("jawOpen")] == 0.0


@pytest.mark.parametrize("scale", [0.0, 1.0])
def test_the_same_generator_state_gives_the_same_face(scale):
    a = expression_weights(NAMES, ExpressionSampler.GROUPS, scale, np.random.default_rng([1, 5]))
    b = expression_weights(NAMES, ExpressionSampler.GROUPS, scale, np.random.default_rng([1, 5]))
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
