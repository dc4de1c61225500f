"""Cluster digraph (eq. 2-3), TSGA, dist-TSGA and NNB."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from fleetscan.agent.planning.allocation import RobotPlanningInput, dist_tsga, nnb, tsga
from fleetscan.agent.planning.digraph import build_cluster_digraph, expand_path
from fleetscan.common.errors import ConfigError


def _line(xs):
    x = np.asarray(xs, dtype=np.float64)
    return np.abs(x[:, None] - x[None, :])


def _robot(rid, start_x, xs, lam_tc=0.2, lam_ic=0.1, dist=None):
    x = np.asarray(xs, dtype=np.float64)
    return RobotPlanningInput(robot_id=rid, start_dist=np.abs(x - start_x), lambda_tc=lam_tc, lambda_ic=lam_ic,
                              start_position_W=np.array([start_x, 0.0, 0.0]), viewpoint_dist=dist)


# --- digraph, hand-computed ------------------------------------------------------------------
# viewpoints on a line: A = {0, 1} at x = 0, 1; B = {2} at x = 5; C = {3, 4, 5} at x = 10, 11, 13;
# q0 at x = -2.
XS = [0.0, 1.0, 5.0, 10.0, 11.0, 13.0]
CLUSTERS = [np.array([0, 1]), np.array([2]), np.array([3, 4, 5])]
GAINS = np.array([0.5, 0.2, 0.3])


def test_digraph_hand_computed_three_clusters():
    lt, li = 0.2, 0.1
    dg = build_cluster_digraph(_line(XS), CLUSTERS, GAINS, np.abs(np.array(XS) + 2.0), lt, li, seed=0)
    q0 = dg.start_node
    assert q0 == 3
    f = lambda g, inter, intra: g * math.exp(-lt * inter - li * intra)  # noqa: E731
    # q0 -> A: enter at 0 (2 m), intra 0 -> 1 (1 m)
    assert dg.entry_vp[q0, 0] == 0 and dg.inter_length_m[q0, 0] == 2.0 and dg.intra_length_m[q0, 0] == 1.0
    assert dg.utility[q0, 0] == pytest.approx(f(0.5, 2.0, 1.0))
    # A -> B: closest pair (1, 2), 4 m; B is a singleton
    assert dg.exit_vp[0, 1] == 1 and dg.entry_vp[0, 1] == 2
    assert dg.utility[0, 1] == pytest.approx(f(0.2, 4.0, 0.0))
    # B -> C: enter at 3 (5 m), intra 3 -> 4 -> 5 (3 m)
    assert dg.entry_vp[1, 2] == 3 and dg.intra_length_m[1, 2] == 3.0
    assert dg.utility[1, 2] == pytest.approx(f(0.3, 5.0, 3.0))
    # C -> A: closest pair (3, 1), 9 m, intra 1 -> 0
    assert dg.exit_vp[2, 0] == 3 and dg.entry_vp[2, 0] == 1
    assert dg.utility[2, 0] == pytest.approx(f(0.5, 9.0, 1.0))
    # q0 -> C: 12 m + 3 m
    assert dg.utility[q0, 2] == pytest.approx(f(0.3, 12.0, 3.0))
    assert not dg.reachable[:, q0].any() and not dg.reachable.diagonal().any()
    vs, inter, intra = expand_path(dg, [0, 1, 2])
    assert vs.tolist() == [0, 1, 2, 3, 4, 5]
    assert inter.tolist() == [2.0, 4.0, 5.0] and intra.tolist() == [1.0, 0.0, 3.0]
    # the actual drive from A's real exit (0, entered from the C side at 1) to B is 5 m, not 4
    vs, inter, _ = expand_path(dg, [2, 0, 1])
    assert vs.tolist() == [3, 4, 5, 1, 0, 2]
    assert inter.tolist() == [12.0, 12.0, 5.0]


def test_digraph_unreachable_cluster_has_zero_utility():
    d = _line(XS)
    d[5, :] = d[:, 5] = np.inf
    d[5, 5] = 0.0
    sd = np.abs(np.array(XS) + 2.0)
    sd[5] = np.inf
    dg = build_cluster_digraph(d, CLUSTERS, GAINS, sd, 0.2, 0.1, seed=0)
    assert not dg.reachable[:, 2].any() and (dg.utility[:, 2] == 0.0).all()
    assert dg.reachable[3, 0] and dg.reachable[0, 1]


def test_digraph_bad_inputs():
    sd = np.abs(np.array(XS) + 2.0)
    with pytest.raises(ConfigError):
        build_cluster_digraph(_line(XS), [np.array([0, 1]), np.array([1, 2])], GAINS[:2], sd, 0.1, 0.1)
    with pytest.raises(ConfigError):
        build_cluster_digraph(_line(XS), CLUSTERS, GAINS[:2], sd, 0.1, 0.1)
    with pytest.raises(ConfigError):
        build_cluster_digraph(_line(XS), CLUSTERS, GAINS, sd, -1.0, 0.1)
    with pytest.raises(ConfigError):
        build_cluster_digraph(_line(XS)[:5, :5], CLUSTERS, GAINS, sd, 0.1, 0.1)


# --- TSGA ------------------------------------------------------------------------------------

def _corridor(n_clusters=8):
    # two viewpoints per cluster, clusters 3 m apart along x
    xs = np.concatenate([[3.0 * c, 3.0 * c + 0.5] for c in range(n_clusters)])
    clusters = [np.array([2 * c, 2 * c + 1]) for c in range(n_clusters)]
    pos = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=1)
    return xs, clusters, pos


def test_tsga_corridor_robots_take_their_own_side():
    xs, clusters, pos = _corridor(8)
    robots = [_robot(0, -1.0, xs), _robot(1, 3.0 * 7 + 1.5, xs)]
    alloc = tsga(robots, clusters, pos, np.full(8, 0.1), _line(xs), seed=0)
    left, right = alloc.plans
    assert sorted(left.clusters.tolist()) + sorted(right.clusters.tolist()) == list(range(8))
    assert left.clusters.size and right.clusters.size
    assert max(left.clusters) < min(right.clusters)
    # each walks its side outwards-in, in order
    assert left.clusters.tolist() == sorted(left.clusters.tolist())
    assert right.clusters.tolist() == sorted(right.clusters.tolist(), reverse=True)
    assert left.viewpoint_sequence.tolist() == np.concatenate([clusters[c] for c in left.clusters]).tolist()
    assert alloc.unassignable.size == 0
    assert left.path_length_m == pytest.approx(left.inter_lengths_m.sum() + left.intra_lengths_m.sum())
    assert left.utility > 0 and right.utility > 0


def test_tsga_single_robot_takes_all_in_order():
    xs, clusters, pos = _corridor(5)
    alloc = tsga([_robot(7, -1.0, xs)], clusters, pos, np.full(5, 0.2), _line(xs), seed=0)
    (plan,) = alloc.plans
    assert plan.robot_id == 7 and plan.clusters.tolist() == [0, 1, 2, 3, 4]
    # 1 m to the first viewpoint, 2.5 m between clusters, 0.5 m inside each
    assert plan.path_length_m == pytest.approx(1.0 + 4 * 2.5 + 5 * 0.5)


def test_tsga_heterogeneous_roadmap_keeps_cluster_from_robot_that_cannot_reach_it():
    xs, clusters, pos = _corridor(4)
    d_ground = _line(xs)
    d_ground[0:2, :] = np.inf  # cluster 0 is off the ground robot's roadmap
    d_ground[:, 0:2] = np.inf
    d_ground[np.arange(len(xs)), np.arange(len(xs))] = 0.0
    start_dist = np.where(np.arange(len(xs)) < 2, np.inf, np.abs(xs + 1.0))
    ground = RobotPlanningInput(0, start_dist, 0.2, 0.1, np.array([-1.0, 0.0, 0.0]), d_ground)
    aerial = _robot(1, 20.0, xs)
    alloc = tsga([ground, aerial], clusters, pos, np.full(4, 0.3), _line(xs), seed=0)
    assert alloc.owner[0] == 1
    assert 0 not in alloc.plans[0].clusters.tolist()


def _random_instance(seed, n_robots, unreachable_cluster):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(6, 30))
    pts = rng.random((m, 3)) * 30.0
    pts[:, 2] = 0.0
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) * 1.2
    n_cl = int(rng.integers(2, min(8, m) + 1))
    labels = np.concatenate([np.arange(n_cl), rng.integers(0, n_cl, m - n_cl)])
    rng.shuffle(labels)
    clusters = [np.flatnonzero(labels == c) for c in range(n_cl)]
    gains = rng.random(n_cl) + 0.05
    dead = np.zeros(m, dtype=bool)
    if unreachable_cluster:
        dead[clusters[0]] = True
        d[dead, :] = np.inf
        d[:, dead] = np.inf
        d[clusters[0][:, None], clusters[0][None, :]] = 0.5
    robots = []
    for r in range(n_robots):
        s = rng.random(3) * 30.0
        s[2] = 0.0
        sd = np.linalg.norm(pts - s, axis=1) * 1.2
        sd[dead] = np.inf
        robots.append(RobotPlanningInput(r, sd, float(rng.uniform(0.01, 0.3)), float(rng.uniform(0.01, 0.3)), s))
    return robots, clusters, pts, gains, d


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 3), st.booleans())
def test_tsga_assigns_every_reachable_cluster_exactly_once(seed, n_robots, unreachable):
    robots, clusters, pts, gains, d = _random_instance(seed, n_robots, unreachable)
    alloc = tsga(robots, clusters, pts, gains, d, seed=1)
    got = np.concatenate([p.clusters for p in alloc.plans] + [alloc.unassignable])
    assert np.sort(got).tolist() == list(range(len(clusters)))
    assert alloc.unassignable.tolist() == ([0] if unreachable else [])
    for k, p in enumerate(alloc.plans):
        assert (alloc.owner[p.clusters] == k).all()
        assert np.sort(p.viewpoint_sequence).tolist() == np.sort(
            np.concatenate([clusters[c] for c in p.clusters] + [np.zeros(0, np.int64)])).tolist()
        assert np.isfinite(p.path_length_m)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 3))
def test_dist_tsga_share_equals_tsga_share(seed, n_robots):
    robots, clusters, pts, gains, d = _random_instance(seed, n_robots, False)
    central = tsga(robots, clusters, pts, gains, d, seed=2)
    for i in range(n_robots):
        share = dist_tsga(i, robots, clusters, pts, gains, d, seed=2)
        assert share.robot_id == robots[i].robot_id
        assert share.clusters.tolist() == central.plans[i].clusters.tolist()
        assert share.viewpoint_sequence.tolist() == central.plans[i].viewpoint_sequence.tolist()
        assert share.utility == central.plans[i].utility


def test_tsga_uses_heuristic_backend_on_larger_sets():
    xs, cl, pos = _corridor(14)  # 14 clusters + q0 = 15 nodes > exact_max_n for the last steps
    alloc = tsga([_robot(0, -1.0, xs)], cl, pos, np.full(14, 0.1), _line(xs), backend="heuristic", seed=0)
    assert alloc.plans[0].clusters.tolist() == list(range(14))


# --- NNB -------------------------------------------------------------------------------------

def test_nnb_picks_max_utility_cluster_and_serves_best_robot_first():
    xs, clusters, pos = _corridor(6)
    gains = np.array([0.1, 0.1, 0.9, 0.1, 0.1, 0.1])
    d = _line(xs)
    robots = [_robot(0, -1.0, xs), _robot(1, 6.0, xs)]
    alloc = nnb(robots, clusters, gains, d, seed=0)
    dgs = [build_cluster_digraph(d, clusters, gains, r.start_dist, r.lambda_tc, r.lambda_ic) for r in robots]
    f = np.stack([dg.utility[dg.start_node, :6] for dg in dgs])
    k, v = np.unravel_index(np.argmax(f), f.shape)
    assert alloc.plans[k].clusters.tolist() == [v]
    other = 1 - k
    rest = f[other].copy()
    rest[v] = -np.inf
    assert alloc.plans[other].clusters.tolist() == [int(np.argmax(rest))]
    assert alloc.plans[k].utility == pytest.approx(f[k, v])
    assert (alloc.owner >= 0).sum() == 2


def test_nnb_more_robots_than_clusters_and_unreachable():
    xs, clusters, pos = _corridor(2)
    d = _line(xs)
    r_far = RobotPlanningInput(2, np.full(len(xs), np.inf), 0.1, 0.1, np.zeros(3))
    alloc = nnb([_robot(0, -1.0, xs), _robot(1, 5.0, xs), r_far], clusters, np.ones(2), d)
    assert sorted(p.clusters.size for p in alloc.plans) == [0, 1, 1]
    assert alloc.plans[2].clusters.size == 0 and alloc.unassignable.size == 0


def test_allocation_bad_inputs():
    xs, clusters, pos = _corridor(3)
    r = _robot(0, -1.0, xs)
    with pytest.raises(ConfigError):
        tsga([], clusters, pos, np.ones(3), _line(xs))
    with pytest.raises(ConfigError):
        tsga([r, r], clusters, pos, np.ones(3), _line(xs))
    with pytest.raises(ConfigError):
        tsga([r], clusters, pos[:, :2], np.ones(3), _line(xs))
    with pytest.raises(ConfigError):
        tsga([r], clusters, pos, np.ones(3), None)
    with pytest.raises(ConfigError):
        dist_tsga(3, [r], clusters, pos, np.ones(3), _line(xs))
