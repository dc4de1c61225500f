"""Cluster digraph (eq. 2-3), TSGA, dist-TSGA and NNB."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from fleetscan.agent.planning import allocation as alloc_mod
from fleetscan.agent.planning.allocation import RobotPlanningInput, cluster_ranking, dist_tsga, nnb, tsga
from fleetscan.agent.planning.digraph import build_cluster_digraph, expand_path
from fleetscan.agent.planning.tsp import solve_max_atsp_path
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
@given(st.integers(0, 2**32 - 1), st.integers(2, 3), st.sampled_from(["full", "insertion"]))
def test_dist_tsga_share_equals_tsga_share(seed, n_robots, marginal):
    robots, clusters, pts, gains, d = _random_instance(seed, n_robots, False)
    central = tsga(robots, clusters, pts, gains, d, seed=2, marginal_tsp=marginal)
    for i in range(n_robots):
        share = dist_tsga(i, robots, clusters, pts, gains, d, seed=2, marginal_tsp=marginal)
        assert share.robot_id == robots[i].robot_id
        assert share.clusters.tolist() == central.plans[i].clusters.tolist()
        assert share.viewpoint_sequence.tolist() == central.plans[i].viewpoint_sequence.tolist()
        assert share.utility == central.plans[i].utility


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 3), st.booleans())
def test_tsga_best_first_sends_the_shares_best_cluster_and_keeps_the_allocation(seed, n_robots, unreachable):
    robots, clusters, pts, gains, d = _random_instance(seed, n_robots, unreachable)
    whole = tsga(robots, clusters, pts, gains, d, seed=1)
    best = tsga(robots, clusters, pts, gains, d, seed=1, first_cluster="best")
    assert best.owner.tolist() == whole.owner.tolist()
    assert best.unassignable.tolist() == whole.unassignable.tolist()
    for r, pw, pb in zip(robots, whole.plans, best.plans):
        if pw.clusters.size == 0:
            assert pb.clusters.size == 0
            continue
        dg = build_cluster_digraph(d, clusters, gains, r.start_dist, r.lambda_tc, r.lambda_ic)
        f0 = np.where(dg.reachable[dg.start_node, pw.clusters], dg.utility[dg.start_node, pw.clusters], -np.inf)
        assert pb.clusters.tolist() == [int(pw.clusters[np.argmax(f0)])]
        assert pb.utility == pytest.approx(f0.max())
        assert np.sort(pb.viewpoint_sequence).tolist() == np.sort(clusters[pb.clusters[0]]).tolist()
        if n_robots > 1:
            share = dist_tsga(robots.index(r), robots, clusters, pts, gains, d, seed=1, first_cluster="best")
            assert share.clusters.tolist() == pb.clusters.tolist()
    if n_robots == 1:   # one robot owns every cluster: the share's best is the NNB pick
        assert best.plans[0].clusters.tolist() == nnb(robots, clusters, gains, d, seed=1).plans[0].clusters.tolist()


def test_tsga_best_first_goes_where_the_route_does_not_start():
    # the robot stands between two groups; the route sweeps the right one (x = 2, 5), jumps 10 m to
    # the far left and works back inwards (-5, -4, -2): each hop is valued alone, so the one long hop
    # costs the same wherever it falls. 'best' sends the cluster of largest f from where it stands
    xs = [2.0, -4.0, 5.0, -2.0, -5.0]
    clusters = [np.array([i]) for i in range(5)]
    pos = np.stack([xs, np.zeros(5), np.zeros(5)], axis=1)
    gains = np.array([0.4, 0.5, 0.3, 0.5, 0.3])
    robot = _robot(0, 0.0, xs, lam_tc=0.3, lam_ic=0.03)
    whole = tsga([robot], clusters, pos, gains, _line(xs), seed=0)
    assert whole.plans[0].clusters.tolist() == [0, 2, 4, 1, 3]
    best = tsga([robot], clusters, pos, gains, _line(xs), seed=0, first_cluster="best")
    assert best.plans[0].clusters.tolist() == [3]
    assert best.plans[0].utility == pytest.approx(0.5 * math.exp(-0.3 * 2.0))
    with pytest.raises(ConfigError):
        tsga([robot], clusters, pos, gains, _line(xs), first_cluster="nearest")


def test_tsga_uses_heuristic_backend_on_larger_sets():
    xs, cl, pos = _corridor(14)  # 14 clusters + q0 = 15 nodes > exact_max_n for the last steps
    alloc = tsga([_robot(0, -1.0, xs)], cl, pos, np.full(14, 0.1), _line(xs), backend="heuristic", seed=0)
    assert alloc.plans[0].clusters.tolist() == list(range(14))


# --- marginal evaluation: 'full' vs 'insertion', deferred solves ----------------------------------

def _algorithm1_reference(robots, clusters, pts, gains, d, backend="auto", seed=0):
    """Algorithm 1 literally: one maxATSP solve per robot per cluster -> (owner, per-robot utilities)."""
    dgs = [build_cluster_digraph(d, clusters, gains, r.start_dist, r.lambda_tc, r.lambda_ic, seed=seed,
                                 backend=backend) for r in robots]
    sets = [[] for _ in robots]
    utils = np.zeros(len(robots))
    owner = np.full(len(clusters), -1)
    for v in cluster_ranking(robots, clusters, pts):
        best_k, best_gain, best_u = -1, -np.inf, 0.0
        for k, dg in enumerate(dgs):
            nodes = np.array([dg.start_node] + sorted(sets[k] + [int(v)]))
            sub = np.ix_(nodes, nodes)
            _, u = solve_max_atsp_path(dg.utility[sub], 0, allowed=dg.reachable[sub], backend=backend, seed=seed)
            if u - utils[k] > best_gain:
                best_k, best_gain, best_u = k, u - utils[k], u
        if best_k >= 0:
            sets[best_k].append(int(v))
            utils[best_k] = best_u
            owner[v] = best_k
    return owner, utils


def _wide_instance(seed, n_clusters, n_robots):
    """Up to 30 clusters of 1-3 viewpoints in a 40 m square: sets beyond the exact solver's size."""
    rng = np.random.default_rng(seed)
    per = rng.integers(1, 4, n_clusters)
    centres = rng.random((n_clusters, 3)) * [40.0, 40.0, 0.0]
    pts = np.repeat(centres, per, axis=0) + rng.normal(0.0, 1.0, (per.sum(), 3)) * [1.0, 1.0, 0.0]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) * 1.15
    clusters = np.split(np.arange(per.sum()), np.cumsum(per)[:-1])
    gains = rng.random(n_clusters) * 0.05 + 0.01
    robots = []
    for r in range(n_robots):
        s = np.r_[20.0 + rng.normal(0.0, 3.0, 2), 0.0]
        robots.append(RobotPlanningInput(r, np.linalg.norm(pts - s, axis=1) * 1.15, 0.05, 0.03, s))
    return robots, clusters, pts, gains, d


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 3), st.booleans())
def test_full_mode_is_algorithm1_and_insertion_equals_it_in_the_exact_regime(seed, n_robots, unreachable):
    robots, clusters, pts, gains, d = _random_instance(seed, n_robots, unreachable)
    owner, utils = _algorithm1_reference(robots, clusters, pts, gains, d, seed=1)
    full = tsga(robots, clusters, pts, gains, d, seed=1, marginal_tsp="full")
    assert full.owner.tolist() == owner.tolist()
    assert [p.utility for p in full.plans] == pytest.approx(utils.tolist(), abs=1e-12)
    # <= 8 clusters: every maxATSP has <= 9 nodes, solved exactly in both modes
    ins = tsga(robots, clusters, pts, gains, d, seed=1, marginal_tsp="insertion")
    assert ins.owner.tolist() == full.owner.tolist()
    assert [p.utility for p in ins.plans] == pytest.approx([p.utility for p in full.plans], abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_full_mode_equals_algorithm1_on_heuristic_sized_sets(seed):
    robots, clusters, pts, gains, d = _wide_instance(seed, 22, 3)
    owner, utils = _algorithm1_reference(robots, clusters, pts, gains, d, seed=4)
    full = tsga(robots, clusters, pts, gains, d, seed=4, marginal_tsp="full")
    assert full.owner.tolist() == owner.tolist()
    # the final routes are the solver's or better (a settled route keeps an insertion that beats it)
    assert all(p.utility >= u - 1e-12 for p, u in zip(full.plans, utils))


def test_single_robot_makes_one_solve(monkeypatch):
    xs, cl, pos = _corridor(14)
    calls = []
    real = alloc_mod.solve_max_atsp_path

    def counting(u, *a, **kw):
        calls.append(u.shape[0])
        return real(u, *a, **kw)

    monkeypatch.setattr(alloc_mod, "solve_max_atsp_path", counting)
    for marginal in ("full", "insertion"):
        calls.clear()
        plan = tsga([_robot(0, -1.0, xs)], cl, pos, np.full(14, 0.1), _line(xs), backend="heuristic", seed=0,
                    marginal_tsp=marginal).plans[0]
        assert calls == [15]  # no robot to compare with: only the final route is solved
        assert plan.clusters.tolist() == list(range(14))


@pytest.mark.parametrize("seed", [2, 3])
def test_insertion_mode_on_large_sets_is_consistent_and_close_to_full(seed):
    robots, clusters, pts, gains, d = _wide_instance(seed, 28, 3)
    full = tsga(robots, clusters, pts, gains, d, seed=0, marginal_tsp="full")
    ins = tsga(robots, clusters, pts, gains, d, seed=0, marginal_tsp="insertion")
    got = np.sort(np.concatenate([p.clusters for p in ins.plans]))
    assert got.tolist() == list(range(len(clusters))) and ins.unassignable.size == 0
    for k, (r, p) in enumerate(zip(robots, ins.plans)):
        dg = build_cluster_digraph(d, clusters, gains, r.start_dist, r.lambda_tc, r.lambda_ic, seed=0)
        path = np.r_[dg.start_node, p.clusters]
        assert p.utility == pytest.approx(dg.utility[path[:-1], path[1:]].sum(), abs=1e-12)
        nodes = np.array([dg.start_node] + sorted(p.clusters.tolist()))
        _, u_solver = solve_max_atsp_path(dg.utility[np.ix_(nodes, nodes)], 0, seed=0)
        assert p.utility >= u_solver - 1e-12  # the final route is at least the solver's on that set
    # a different allocation is allowed (the greedy compares estimates), a clearly worse one is not
    assert sum(p.utility for p in ins.plans) >= 0.99 * sum(p.utility for p in full.plans)


def test_one_way_edges_fall_back_to_the_solver_when_no_insertion_fits():
    # singletons A (x=1), C (x=2), B (x=3); one-way roadmap: only A->C, C->A, B->C between them.
    # The greedy takes A, then C as [A, C]; B fits nowhere in q0 -> A -> C (no B->A, A->B, C->B),
    # but q0 -> B -> C -> A exists: the solver has to find it.
    xs = np.array([1.0, 3.0, 2.0])  # viewpoint 0 = A, 1 = B, 2 = C
    d = np.full((3, 3), np.inf)
    np.fill_diagonal(d, 0.0)
    d[0, 2], d[2, 0], d[1, 2] = 1.0, 1.0, 1.0
    pos = np.stack([xs, np.zeros(3), np.zeros(3)], axis=1)
    clusters = [np.array([0]), np.array([1]), np.array([2])]
    for marginal in ("full", "insertion"):
        alloc = tsga([_robot(0, 0.0, xs)], clusters, pos, np.ones(3), d, marginal_tsp=marginal)
        assert alloc.plans[0].clusters.tolist() == [1, 2, 0] and alloc.unassignable.size == 0
        assert np.isfinite(alloc.plans[0].utility)


def test_cheapest_insertion_hand_computed():
    dg = build_cluster_digraph(_line(XS), CLUSTERS, GAINS, np.abs(np.array(XS) + 2.0), 0.2, 0.1, seed=0)
    # B (x = 5) between A (x = 0..1) and C (x = 10..13) on the line
    assert alloc_mod._insert(dg, np.array([0, 2]), 1).tolist() == [0, 1, 2]
    assert alloc_mod._insert(dg, np.zeros(0, np.int64), 2).tolist() == [2]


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
    with pytest.raises(ConfigError):
        tsga([r], clusters, pos, np.ones(3), _line(xs), marginal_tsp="lazy")
