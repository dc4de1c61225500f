"""Route-level pruning of redundant stops (pipeline.prune_route) against hand-built cover cases."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetscan.agent.planning.pipeline import prune_route
from fleetscan.common.errors import ConfigError


def test_stops_that_add_nothing_to_earlier_stops_are_dropped():
    vis = [np.array([1, 2, 3]), np.array([2, 3]), np.array([3, 4, 5, 6]), np.array([6]), np.array([7])]
    assert prune_route([0, 1, 2, 3, 4], vis, 1) == [0, 2, 4]
    # the order matters: what a later stop sees does not make an earlier one redundant
    assert prune_route([1, 0, 3, 2], vis, 1) == [1, 0, 3, 2]
    # a stricter threshold: stop 2 adds 3 new ISEs (4, 5, 6), stop 4 only 1
    assert prune_route([0, 1, 2, 3, 4], vis, 3) == [0, 2]


def test_the_first_stop_is_always_kept_and_bad_thresholds_are_refused():
    vis = [np.array([], dtype=np.int64), np.array([1])]
    assert prune_route([0, 1], vis, 5) == [0]
    assert prune_route([], vis, 1) == []
    with pytest.raises(ConfigError):
        prune_route([0, 1], vis, 0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.integers(0, 15), max_size=6), min_size=1, max_size=12), st.integers(1, 4))
def test_pruned_route_is_an_ordered_subsequence_and_loses_at_most_threshold_per_dropped_stop(sets, k):
    vis = [np.array(v, dtype=np.int64) for v in sets]
    route = list(range(len(vis)))[::-1]
    kept = prune_route(route, vis, k)
    assert kept[0] == route[0] and kept == [q for q in route if q in kept]
    covered = set().union(*(set(vis[q].tolist()) for q in kept))
    everything = set().union(*(set(v.tolist()) for v in vis))
    dropped = [q for q in route if q not in kept]
    # every dropped stop had fewer than k ISEs outside what the stops before it covered
    assert len(everything - covered) <= (k - 1) * len(dropped)
    if k == 1:
        assert covered == everything
