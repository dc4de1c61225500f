"""Viewpoint clustering by path distance (Sect. V-B): hand-built cases and properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components

from fleetscan.agent.planning.clusters import (cluster_centroids, cluster_diameters, cluster_viewpoints,
                                               isolation_thresholds)
from fleetscan.common.errors import ConfigError, InputDataError


def _line_dist(x_m) -> np.ndarray:
    """Path lengths between viewpoints on a straight corridor at abscissae x_m."""
    x = np.asarray(x_m, dtype=np.float64)
    return np.abs(x[:, None] - x[None, :])


def _euclid(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)


def _as_sets(clusters) -> set[frozenset[int]]:
    return {frozenset(int(i) for i in c) for c in clusters}


def _reference_clusters(dist: np.ndarray, d_v: float, d_v_max: float) -> set[frozenset[int]]:
    """Independent union-find version of the rule in the module docstring."""
    m = dist.shape[0]
    sym = np.minimum(dist, dist.T)
    parent = list(range(m))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a in range(m):
        for b in range(a + 1, m):
            if sym[a, b] < d_v:
                parent[find(a)] = find(b)
    for a in range(m):
        others = [b for b in range(m) if b != a]
        if not others or min(sym[a, b] for b in others) < d_v:
            continue
        nearest = min(others, key=lambda b: (sym[a, b], b))
        if sym[a, nearest] < d_v_max:  # the last raised threshold is d_v_max itself, strict test
            parent[find(a)] = find(nearest)
    groups: dict[int, set[int]] = {}
    for a in range(m):
        groups.setdefault(find(a), set()).add(a)
    return {frozenset(g) for g in groups.values()}


def test_chain_spaced_below_threshold_is_one_cluster():
    clusters = cluster_viewpoints(_line_dist(np.arange(10) * 1.5), d_v_m=2.0, d_v_max_m=5.0)
    assert len(clusters) == 1
    assert clusters[0].tolist() == list(range(10))


def test_two_groups_far_apart_are_two_clusters():
    x = [0.0, 1.0, 2.0, 12.0, 13.0, 14.0]
    clusters = cluster_viewpoints(_line_dist(x), d_v_m=2.0, d_v_max_m=5.0)
    assert [c.tolist() for c in clusters] == [[0, 1, 2], [3, 4, 5]]


@pytest.mark.parametrize("d_v_max, joins", [(5.0, True), (3.0, False)])
def test_isolated_viewpoint_joins_only_within_d_v_max(d_v_max, joins):
    x = [0.0, 1.0, 2.0, 6.0]  # the last one is 4 m from the group
    clusters = cluster_viewpoints(_line_dist(x), d_v_m=2.0, d_v_max_m=d_v_max)
    if joins:
        assert [c.tolist() for c in clusters] == [[0, 1, 2, 3]]
    else:
        assert [c.tolist() for c in clusters] == [[0, 1, 2], [3]]


def test_isolation_thresholds_are_the_smallest_raised_step():
    x = [0.0, 1.0, 2.0, 6.0]
    t = isolation_thresholds(_line_dist(x), d_v_m=2.0, d_v_max_m=5.0, step_m=0.5)
    # 4 m needs a threshold strictly above 4: 2.5, 3, 3.5, 4, *4.5*
    np.testing.assert_allclose(t, [2.0, 2.0, 2.0, 4.5])
    assert isolation_thresholds(_line_dist(x), 2.0, 3.0)[3] == np.inf
    # The last step is clipped to d_v_max: 2.5, 3.0, 3.2
    t = isolation_thresholds(_line_dist([0.0, 3.1]), d_v_m=2.0, d_v_max_m=3.2, step_m=0.5)
    np.testing.assert_allclose(t, [3.2, 3.2])


def test_distance_equal_to_threshold_does_not_link():
    # The paper's test is strict: d < d_v, and at the raised level d < t.
    assert len(cluster_viewpoints(_line_dist([0.0, 2.0]), d_v_m=2.0, d_v_max_m=2.0)) == 2
    assert len(cluster_viewpoints(_line_dist([0.0, 5.0]), d_v_m=2.0, d_v_max_m=5.0)) == 2


def test_unreachable_viewpoints_never_join():
    d = _line_dist([0.0, 1.0, 2.0, 2.5])
    d[3, :] = np.inf
    d[:, 3] = np.inf
    d[3, 3] = 0.0
    clusters = cluster_viewpoints(d, d_v_m=2.0, d_v_max_m=50.0)
    assert [c.tolist() for c in clusters] == [[0, 1, 2], [3]]
    assert isolation_thresholds(d, 2.0, 50.0)[3] == np.inf


def test_one_way_path_links():
    d = np.array([[0.0, 1.0], [np.inf, 0.0]])  # directed roadmap: 0 -> 1 only
    assert [c.tolist() for c in cluster_viewpoints(d, 2.0, 5.0)] == [[0, 1]]


def test_raising_a_threshold_never_merges_two_clusters():
    # Group A at 0..1, group B at 7.5..8.5, a lone viewpoint at 4 (3 m from A, 3.5 m from B).
    x = [0.0, 1.0, 4.0, 7.5, 8.5]
    clusters = cluster_viewpoints(_line_dist(x), d_v_m=2.0, d_v_max_m=5.0)
    assert [c.tolist() for c in clusters] == [[0, 1, 2], [3, 4]]


def test_two_lone_viewpoints_gather():
    x = [0.0, 1.0, 30.0, 34.0]
    clusters = cluster_viewpoints(_line_dist(x), d_v_m=2.0, d_v_max_m=5.0)
    assert [c.tolist() for c in clusters] == [[0, 1], [2, 3]]


def test_output_is_deterministic_and_permutation_equivariant():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 20, (40, 2))
    d = _euclid(pts)
    a = cluster_viewpoints(d, 2.0, 5.0)
    b = cluster_viewpoints(d.copy(), 2.0, 5.0)
    assert [c.tolist() for c in a] == [c.tolist() for c in b]
    assert [int(c[0]) for c in a] == sorted(int(c[0]) for c in a)
    assert all(np.all(np.diff(c) > 0) for c in a)
    perm = rng.permutation(40)
    c_perm = cluster_viewpoints(d[np.ix_(perm, perm)], 2.0, 5.0)
    assert _as_sets([perm[c] for c in c_perm]) == _as_sets(a)


def test_diameter_split_cuts_a_long_chain():
    x = np.arange(20) * 1.5  # 28.5 m long wall
    d = _line_dist(x)
    assert len(cluster_viewpoints(d, 2.0, 5.0)) == 1
    clusters = cluster_viewpoints(d, 2.0, 5.0, max_cluster_diameter_m=6.0)
    assert len(clusters) > 1
    assert sorted(np.concatenate(clusters).tolist()) == list(range(20))
    assert np.all(cluster_diameters(d, clusters) <= 6.0)
    # Along a corridor the pieces are contiguous, maximal runs: 5 viewpoints span exactly 6 m.
    assert all(np.all(np.diff(c) == 1) for c in clusters)
    assert [c.size for c in clusters] == [5, 5, 5, 5]


def test_diameter_split_leaves_compact_clusters_alone():
    d = _line_dist([0.0, 1.0, 2.0, 12.0, 13.0])
    assert [c.tolist() for c in cluster_viewpoints(d, 2.0, 5.0, max_cluster_diameter_m=3.0)] == \
        [c.tolist() for c in cluster_viewpoints(d, 2.0, 5.0)]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(0, 30), d_v=st.floats(0.5, 4.0),
       extra=st.floats(0.0, 5.0), frac_inf=st.sampled_from([0.0, 0.2]))
def test_matches_union_find_reference(seed, m, d_v, extra, frac_inf):
    rng = np.random.default_rng(seed)
    d = _euclid(rng.uniform(0, 25, (m, 2))) * rng.uniform(1.0, 1.3, (m, m))  # detours, asymmetric
    d[rng.random((m, m)) < frac_inf] = np.inf
    np.fill_diagonal(d, 0.0)
    clusters = cluster_viewpoints(d, d_v, d_v + extra, step_m=0.25)
    assert _as_sets(clusters) == _reference_clusters(d, d_v, d_v + extra)
    assert sum(c.size for c in clusters) == m


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 40), max_diam=st.floats(1.0, 10.0))
def test_diameter_split_properties(seed, m, max_diam):
    rng = np.random.default_rng(seed)
    d = _euclid(rng.uniform(0, 20, (m, 2)))
    base = cluster_viewpoints(d, 2.0, 4.0)
    split = cluster_viewpoints(d, 2.0, 4.0, max_cluster_diameter_m=max_diam)
    assert sorted(np.concatenate(split).tolist()) == list(range(m))
    assert np.all(cluster_diameters(d, split) <= max_diam)
    # Every piece lies inside one paper cluster ...
    owner = np.empty(m, dtype=int)
    for i, c in enumerate(base):
        owner[c] = i
    assert all(np.unique(owner[c]).size == 1 for c in split)
    # ... and is connected by links below d_v (or is a rescued singleton chain at a raised threshold).
    th = isolation_thresholds(d, 2.0, 4.0)
    for c in split:
        if c.size < 2:
            continue
        sub = d[np.ix_(c, c)]
        link = (sub < 2.0) | (sub < np.maximum(th[c][:, None], th[c][None, :])) & np.isfinite(sub)
        assert connected_components(link, directed=False)[0] == 1


def test_centroids():
    pos = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [10.0, 4.0, 2.0]])
    np.testing.assert_allclose(cluster_centroids(pos, [np.array([0, 1]), np.array([2])]),
                               [[1.0, 0.0, 1.0], [10.0, 4.0, 2.0]])
    assert cluster_centroids(pos, []).shape == (0, 3)
    with pytest.raises(InputDataError, match="outside"):
        cluster_centroids(pos, [np.array([0, 3])])
    with pytest.raises(InputDataError, match="non-empty"):
        cluster_centroids(pos, [np.array([], dtype=int)])


def test_small_and_degenerate_inputs():
    assert cluster_viewpoints(np.zeros((0, 0)), 2.0, 5.0) == []
    assert [c.tolist() for c in cluster_viewpoints(np.zeros((1, 1)), 2.0, 5.0)] == [[0]]


@pytest.mark.parametrize("dist, exc, msg", [
    (np.zeros((2, 3)), InputDataError, "square"),
    (np.array([[0.0, np.nan], [1.0, 0.0]]), InputDataError, "NaN"),
    (np.array([[0.0, -1.0], [1.0, 0.0]]), InputDataError, "negative"),
])
def test_bad_matrices_raise(dist, exc, msg):
    with pytest.raises(exc, match=msg):
        cluster_viewpoints(dist, 2.0, 5.0)


@pytest.mark.parametrize("kw, msg", [
    (dict(d_v_m=0.0, d_v_max_m=5.0), "d_v_m"),
    (dict(d_v_m=2.0, d_v_max_m=1.0), "d_v_max_m"),
    (dict(d_v_m=2.0, d_v_max_m=5.0, step_m=0.0), "step_m"),
    (dict(d_v_m=2.0, d_v_max_m=5.0, max_cluster_diameter_m=0.0), "max_cluster_diameter_m"),
])
def test_bad_parameters_raise(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        cluster_viewpoints(_line_dist([0.0, 1.0]), **kw)


# ---------------------------------------------------------------------------
# issue 3: clustering from cut-off distances equals clustering from the dense matrix

from fleetscan.agent.planning import allocation as alloc  # noqa: E402
from fleetscan.agent.planning.clusters_bounded import (  # noqa: E402
    DenseViewpointDistances, ViewpointDistances, cluster_viewpoints_bounded, cutoff_for)


def _random_path_matrix(rng, m: int, spread_m: float, p_unreachable: float) -> np.ndarray:
    """Symmetric 'path length' matrix: Euclidean on a random 2-D layout times a detour factor, some inf."""
    p = rng.uniform(0, spread_m, (m, 2))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1) * (1.0 + 0.4 * rng.random((m, m)))
    d = np.minimum(d, d.T)
    cut = rng.random((m, m)) < p_unreachable
    d[cut | cut.T] = np.inf
    np.fill_diagonal(d, 0.0)
    if m > 3:
        d[1, 2] = d[2, 1] = 5.0  # exactly d_v_max: never a rescue
        d[0, 3] = d[3, 0] = 10.0  # exactly the diameter bound
    return d


def _short_pairs(d: np.ndarray, limit: float):
    r, c = np.nonzero((d < limit) & ~np.eye(d.shape[0], dtype=bool))
    return r, c, d[r, c]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), m=st.integers(0, 60), spread=st.floats(3.0, 40.0),
       p_inf=st.sampled_from([0.0, 0.05, 0.3]), diam=st.sampled_from([None, 4.0, 10.0]))
def test_bounded_clustering_equals_dense(seed, m, spread, p_inf, diam):
    rng = np.random.default_rng(seed)
    d = _random_path_matrix(rng, m, spread, p_inf)
    want = cluster_viewpoints(d, 2.0, 5.0, max_cluster_diameter_m=diam)
    limit = cutoff_for(5.0, diam)
    r, c, dist = _short_pairs(d, limit)
    calls = []

    def exact(members):
        calls.append(len(members))
        return d[np.ix_(members, members)]

    got = cluster_viewpoints_bounded(m, r, c, dist, 2.0, 5.0, complete_below_m=limit, max_cluster_diameter_m=diam,
                                     exact_among=exact)
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert a.dtype == np.int64 and np.array_equal(a, b)
    # extra (longer, exact) pairs listed do not change anything
    r2, c2, dist2 = _short_pairs(d, 2 * limit)
    got2 = cluster_viewpoints_bounded(m, r2, c2, dist2, 2.0, 5.0, complete_below_m=limit,
                                      max_cluster_diameter_m=diam, exact_among=exact)
    assert all(np.array_equal(a, b) for a, b in zip(got2, want)) and len(got2) == len(want)
    if diam is None:
        assert not calls


def test_bounded_clustering_rejects_a_cutoff_that_is_too_short():
    d = _random_path_matrix(np.random.default_rng(0), 10, 10.0, 0.0)
    r, c, dist = _short_pairs(d, 5.0)
    with pytest.raises(ConfigError):
        cluster_viewpoints_bounded(10, r, c, dist, 2.0, 5.0, complete_below_m=5.0)
    with pytest.raises(ConfigError):
        cluster_viewpoints_bounded(10, r, c, dist, 2.0, 5.0, complete_below_m=6.0, max_cluster_diameter_m=10.0,
                                   exact_among=lambda mem: d[np.ix_(mem, mem)])
    with pytest.raises(InputDataError):
        cluster_viewpoints_bounded(10, r, r, dist, 2.0, 5.0, complete_below_m=6.0)


def test_viewpoint_distances_on_a_roadmap_cluster_and_allocate_like_the_dense_matrix():
    from fleetscan.agent.mapping.grid import GridSpec
    from fleetscan.agent.mapping.occupancy import clearance_m
    from fleetscan.agent.planning.roadmap import Roadmap, RoadmapConfig, RobotGeometry

    spec = GridSpec.covering((0.0, 0.0, 0.0), (16.0, 10.0, 3.0), 0.25)
    occ = np.zeros(spec.shape, bool)
    occ[30:34, :28, :] = True  # a wall with a gap: detours longer than the straight line
    tsdf = np.where(occ, -1.0, 1.0).astype(np.float32)
    clear = clearance_m(tsdf, np.ones_like(tsdf), 0.5, 0.25)
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 0.4), (spec.origin_W, spec.upper_W), RoadmapConfig(seed=2))
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(0.5, 15.5, 90), rng.uniform(0.5, 9.5, 90), rng.uniform(0.5, 2.5, 90)])
    new, old = ViewpointDistances.of(rm, pts), DenseViewpointDistances.of(rm, pts)
    rows = np.flatnonzero(rng.random(90) < 0.8)
    new, old = new.take(rows), old.take(rows)
    assert len(new) == len(old) == rows.size
    for diam in (None, 4.0, 10.0):
        a, b = new.cluster(2.0, 5.0, diam), old.cluster(2.0, 5.0, diam)
        assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    clusters = old.cluster(2.0, 5.0, 10.0)
    assert 3 < len(clusters) < rows.size
    # the allocation on the clusters' sub-matrix (local numbering) is the allocation on the whole matrix
    chosen = clusters[1:6]
    members = np.unique(np.concatenate(chosen))
    assert np.array_equal(new.among(members), old.dist_m[np.ix_(members, members)])
    start = rm.shortest_paths_from(pts[[0, -1]], pts)[:, rows]
    gains = rng.uniform(0.1, 1.0, len(chosen))

    def plans(dist, cl, pos, sd):
        robots = [alloc.RobotPlanningInput(robot_id=k, start_dist=sd[k], lambda_tc=0.2, lambda_ic=0.1,
                                           start_position_W=pts[[0, -1][k]]) for k in range(2)]
        return alloc.tsga(robots, cl, pos, gains, dist, seed=3).plans

    full = plans(old.dist_m, chosen, pts[rows], start)
    local = [np.searchsorted(members, c) for c in chosen]
    sub = plans(new.among(members), local, pts[rows][members], start[:, members])
    assert [p.robot_id for p in full] == [p.robot_id for p in sub]
    for p, q in zip(full, sub):
        assert np.array_equal(p.clusters, q.clusters) and p.utility == q.utility
        assert np.array_equal(np.asarray(p.viewpoint_sequence), members[np.asarray(q.viewpoint_sequence, int)])
