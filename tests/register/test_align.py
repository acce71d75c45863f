"""The placement's k-d tree queries (dhmlite.register.align) against scipy's unbounded
query."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dhmlite.register.align import BIG_QUERY, _query


@pytest.mark.parametrize("n", [300, BIG_QUERY + 1])  # one thread, and every core
def test_bounded_query_matches_the_unbounded_one_within_its_bound(n):
    rng = np.random.default_rng(0)
    data = rng.uniform(-50, 50, (5000, 3))
    points = rng.uniform(-60, 60, (n, 3))
    tree = cKDTree(data)
    d_ref, i_ref = tree.query(points)
    d, i = _query(tree, points, 5.0)
    near = d_ref < 5.0
    assert 0.2 < near.mean() < 0.8  # both kinds of point are tested
    np.testing.assert_array_equal(d[near], d_ref[near])
    np.testing.assert_array_equal(i[near], i_ref[near])
    assert np.isinf(d[~near]).all() and (i[~near] == 0).all()
    # what the callers do with them: capped at the bound, the same as capping the true distance
    np.testing.assert_array_equal(np.minimum(d, 5.0), np.minimum(d_ref, 5.0))
