"""Cluster allocation: TSGA (Algorithm 1), dist-TSGA (Algorithm 2) and the NNB baseline.

Paper Sect. VI-A / VI-C and Sect. VII.  Every robot has its own cluster digraph
(:mod:`fleetscan.agent.planning.digraph`): its start node, penalties and -- for robots of
different kinds -- roadmap differ.  ``maxATSP(S)`` for robot ``k`` is the maximum-utility
Hamiltonian path from ``q0^k`` through the clusters ``S`` on robot ``k``'s digraph
restricted to ``{q0^k} | S`` (:func:`fleetscan.agent.planning.tsp.solve_max_atsp_path`).

TSGA.  Clusters are ranked by ascending shortest Euclidean distance to the robots (min
over robots and over the cluster's viewpoints; ties by cluster index) and each, in turn,
goes to ``argmax_k maxATSP(U^k | V) - p^k`` (ties: lowest robot index), after which
``p^k = maxATSP(U^k)`` (the value just computed for the winning candidate).

Unassignable clusters.  A cluster that no robot can reach (no reachable edge into it on
any robot's digraph), or for which no robot has a Hamiltonian path of reachable edges
through ``U^k | V`` at its turn, is not assigned and is reported in
``Allocation.unassignable``.  With symmetric roadmaps reachability is an equivalence, so
the second case only arises with one-way roadmap edges.

dist-TSGA.  Algorithm 2 as printed updates only agent ``i``'s share, which would leave
every other ``p^k = 0`` and ``U^k`` empty and make agent ``i`` compare against phantom
idle teammates; the text says each agent "performs its own cluster allocation" for the
team.  :func:`dist_tsga` therefore runs the full greedy on agent ``i``'s own inputs
(its map's clusters and gains, the teammates' start distances as it knows them) and
keeps only agent ``i``'s share; with identical inputs it equals agent ``i``'s TSGA share.

No clock is read here: callers time the calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetscan.agent.planning.digraph import (ClusterDigraph, ClusterGeometry, build_cluster_digraph,
                                              check_clusters, expand_path)
from fleetscan.agent.planning.tsp import solve_max_atsp_path
from fleetscan.common.errors import ConfigError

__all__ = ["RobotPlanningInput", "RobotPlan", "Allocation", "tsga", "dist_tsga", "nnb", "cluster_ranking"]


@dataclass(frozen=True, eq=False)
class RobotPlanningInput:
    """What the allocator needs to know about one robot.

    Attributes
    ----------
    robot_id : int
        The robot's id (reported back in its :class:`RobotPlan`).
    start_dist : (m,) float64
        Roadmap path length from the robot's current configuration to each viewpoint,
        metres (``np.inf`` = unreachable).
    lambda_tc, lambda_ic : float
        Inter- and intra-cluster penalties of eq. (3), 1/m.
    start_position_W : (3,) float64
        Robot position in the world frame (for the Euclidean cluster ranking).
    viewpoint_dist : (m, m) float64 or None
        This robot's roadmap lengths between viewpoints (ground and aerial roadmaps
        differ); None = the shared matrix passed to the allocator.
    """

    robot_id: int
    start_dist: np.ndarray
    lambda_tc: float
    lambda_ic: float
    start_position_W: np.ndarray
    viewpoint_dist: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class RobotPlan:
    """One robot's share.

    Attributes
    ----------
    robot_id : int
    clusters : (t,) int64
        Assigned clusters in visiting order.
    utility : float
        ``p^k``: utility of the route (sum of ``f`` along ``q0 -> clusters``).
    viewpoint_sequence : (s,) int64
        Viewpoints to visit, in order (see :func:`~fleetscan.agent.planning.digraph.expand_path`).
    inter_lengths_m, intra_lengths_m : (t,) float64
        Roadmap length driven to reach each cluster / inside each cluster.
    path_length_m : float
        Estimated total roadmap length of the viewpoint sequence.
    """

    robot_id: int
    clusters: np.ndarray
    utility: float
    viewpoint_sequence: np.ndarray
    inter_lengths_m: np.ndarray
    intra_lengths_m: np.ndarray
    path_length_m: float


@dataclass(frozen=True, eq=False)
class Allocation:
    """Result of an allocation round.

    Attributes
    ----------
    plans : tuple of RobotPlan
        One per robot, in the order of the ``robots`` argument.
    owner : (n_clusters,) int64
        Index (into ``robots``) of the robot each cluster went to; -1 = not assigned.
    unassignable : (u,) int64
        Clusters no robot can reach (see module docstring), ascending.
    """

    plans: tuple[RobotPlan, ...]
    owner: np.ndarray
    unassignable: np.ndarray


# ----------------------------------------------------------------------------------------------
# preparation
# ----------------------------------------------------------------------------------------------

def _check_robots(robots) -> list[RobotPlanningInput]:
    robots = list(robots)
    if not robots:
        raise ConfigError("at least one robot is needed")
    ids = [r.robot_id for r in robots]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"robot ids must be unique, got {ids}")
    for r in robots:
        if not isinstance(r, RobotPlanningInput):
            raise ConfigError(f"robots must be RobotPlanningInput, got {type(r).__name__}")
    return robots


def _digraphs(robots, clusters, gains, viewpoint_dist, backend, seed, start_only=False) -> list[ClusterDigraph]:
    """One digraph per robot; robots whose roadmap is the same object share its geometry."""
    geometries: dict[int, ClusterGeometry] = {}
    out = []
    for r in robots:
        roadmap = viewpoint_dist if r.viewpoint_dist is None else r.viewpoint_dist
        if roadmap is None:
            raise ConfigError(f"robot {r.robot_id}: no viewpoint_dist (neither its own nor a shared one)")
        geo = geometries.get(id(roadmap))
        if geo is None:
            geo = ClusterGeometry(roadmap, clusters, backend=backend, seed=seed)
            geometries[id(roadmap)] = geo
        out.append(build_cluster_digraph(None, clusters, gains, r.start_dist, r.lambda_tc, r.lambda_ic,
                                         seed=seed, backend=backend, geometry=geo, start_only=start_only))
    return out


def cluster_ranking(robots, clusters, viewpoint_positions_W: np.ndarray) -> np.ndarray:
    """Clusters by ascending shortest Euclidean distance to the robots.

    Parameters
    ----------
    robots : list of RobotPlanningInput
    clusters : list of (n_i,) int
    viewpoint_positions_W : (m, 3) float64
        Viewpoint positions, world frame, metres.

    Returns
    -------
    (n_clusters,) int64
        Cluster indices, nearest first (stable: ties keep index order).
    """
    robots = _check_robots(robots)
    p = np.asarray(viewpoint_positions_W, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise ConfigError(f"viewpoint_positions_W must be finite (m, 3), got shape {p.shape}")
    cl = check_clusters(clusters, p.shape[0])
    starts = np.stack([np.asarray(r.start_position_W, dtype=np.float64).reshape(-1) for r in robots])
    if starts.shape[1] != 3 or not np.isfinite(starts).all():
        raise ConfigError("every start_position_W must be a finite (3,) vector")
    d_vp = np.linalg.norm(p[:, None, :] - starts[None, :, :], axis=-1).min(axis=1)   # (m,)
    d_cl = np.array([d_vp[c].min() for c in cl])
    return np.argsort(d_cl, kind="stable").astype(np.int64)


def _route(dg: ClusterDigraph, cluster_set: list[int], backend: str, seed: int) -> tuple[np.ndarray, float]:
    """maxATSP on ``dg`` restricted to ``{q0} | cluster_set`` -> (cluster order, utility)."""
    nodes = np.array([dg.start_node] + sorted(cluster_set), dtype=np.int64)
    sub = np.ix_(nodes, nodes)
    order, util = solve_max_atsp_path(dg.utility[sub], 0, allowed=dg.reachable[sub], backend=backend, seed=seed)
    return nodes[order[1:]], util


def _plan(robot: RobotPlanningInput, dg: ClusterDigraph, order: np.ndarray, util: float) -> RobotPlan:
    vs, inter, intra = expand_path(dg, order)
    return RobotPlan(robot_id=robot.robot_id, clusters=np.asarray(order, np.int64), utility=float(util),
                     viewpoint_sequence=vs, inter_lengths_m=inter, intra_lengths_m=intra,
                     path_length_m=float(inter.sum() + intra.sum()))


def _greedy(robots, clusters, viewpoint_positions_W, gains, viewpoint_dist, backend, seed):
    """Algorithm 1's loop: returns (digraphs, routes, utilities, owner, unassignable)."""
    robots = _check_robots(robots)
    ranking = cluster_ranking(robots, clusters, viewpoint_positions_W)
    dgs = _digraphs(robots, clusters, gains, viewpoint_dist, backend, seed)
    nc = len(ranking)
    n_rob = len(robots)
    sets: list[list[int]] = [[] for _ in range(n_rob)]
    routes = [np.zeros(0, np.int64) for _ in range(n_rob)]
    utils = np.zeros(n_rob)
    owner = np.full(nc, -1, dtype=np.int64)
    unassignable = []
    # a cluster without any reachable in-edge on every robot's digraph is skipped outright
    reach_any = np.zeros(nc, dtype=bool)
    for dg in dgs:
        reach_any |= dg.reachable[:, :nc].any(axis=0)
    for v in ranking:
        v = int(v)
        if not reach_any[v]:
            unassignable.append(v)
            continue
        best_k = -1
        best_gain = -math.inf
        best_route = None
        best_util = 0.0
        for k in range(n_rob):
            route, util = _route(dgs[k], sets[k] + [v], backend, seed)
            gain = util - utils[k]
            if gain > best_gain:  # strict: ties keep the lowest robot index
                best_k, best_gain, best_route, best_util = k, gain, route, util
        if best_k < 0:  # every robot's candidate path needs a missing edge
            unassignable.append(v)
            continue
        sets[best_k].append(v)
        routes[best_k] = best_route
        utils[best_k] = best_util
        owner[v] = best_k
    return robots, dgs, routes, utils, owner, np.array(sorted(unassignable), dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------

def tsga(robots: list[RobotPlanningInput], clusters, viewpoint_positions_W: np.ndarray, gains: np.ndarray,
         viewpoint_dist: np.ndarray | None, *, backend: str = "auto", seed: int = 0) -> Allocation:
    """TSP-Greedy Allocation (paper Algorithm 1).

    Parameters
    ----------
    robots : list of RobotPlanningInput
    clusters : list of (n_i,) int
        Viewpoint indices per cluster (disjoint, non-empty).
    viewpoint_positions_W : (m, 3) float64
        Viewpoint positions, world frame (only for the Euclidean ranking).
    gains : (n_clusters,) float64
        ``g(V)`` of eq. (1).
    viewpoint_dist : (m, m) float64 or None
        Shared roadmap lengths between viewpoints (``np.inf`` = unreachable); robots with
        their own ``viewpoint_dist`` ignore it.
    backend : str
        TSP backend for the maxATSP and intra-cluster paths (``'auto'``: exact up to 10 nodes).
    seed : int
        Seed of the heuristic TSP backend (results are deterministic per seed).

    Returns
    -------
    Allocation
        Every reachable cluster is in exactly one plan; the rest in ``unassignable``.
    """
    robots, dgs, routes, utils, owner, unassignable = _greedy(
        robots, clusters, viewpoint_positions_W, gains, viewpoint_dist, backend, seed)
    plans = tuple(_plan(r, dg, route, u) for r, dg, route, u in zip(robots, dgs, routes, utils))
    return Allocation(plans=plans, owner=owner, unassignable=unassignable)


def dist_tsga(robot_index: int, robots: list[RobotPlanningInput], clusters, viewpoint_positions_W: np.ndarray,
              gains: np.ndarray, viewpoint_dist: np.ndarray | None, *, backend: str = "auto",
              seed: int = 0) -> RobotPlan:
    """dist-TSGA (paper Algorithm 2) as run by robot ``robots[robot_index]`` on its own inputs.

    Parameters are those of :func:`tsga`, as known to that robot (clusters and gains from
    its own map estimate).  Returns only its share; teammates' shares are computed
    internally (Algorithm 2's argmax needs their ``p^k``) but not expanded.
    """
    robots = _check_robots(robots)
    if not 0 <= int(robot_index) < len(robots):
        raise ConfigError(f"robot_index {robot_index} out of range for {len(robots)} robots")
    robots, dgs, routes, utils, _, _ = _greedy(
        robots, clusters, viewpoint_positions_W, gains, viewpoint_dist, backend, seed)
    i = int(robot_index)
    return _plan(robots[i], dgs[i], routes[i], utils[i])


def nnb(robots: list[RobotPlanningInput], clusters, gains: np.ndarray, viewpoint_dist: np.ndarray | None, *,
        backend: str = "auto", seed: int = 0) -> Allocation:
    """Nearest-Neighbour baseline (paper Sect. VII): at most one cluster per robot.

    Repeatedly, among the robots not yet served and the clusters not yet taken, the pair
    ``(k, V)`` with the largest ``f_{q0^k V}`` is assigned (ties: lowest robot index, then
    lowest cluster index), until robots or reachable clusters run out.  Clusters left
    over are simply not planned this round (``owner == -1``); ``unassignable`` lists only
    those no robot can reach.

    Parameters
    ----------
    robots, clusters, gains, viewpoint_dist, backend, seed
        As in :func:`tsga`.

    Returns
    -------
    Allocation
    """
    robots = _check_robots(robots)
    dgs = _digraphs(robots, clusters, gains, viewpoint_dist, backend, seed, start_only=True)
    nc = dgs[0].n_clusters
    f = np.stack([dg.utility[dg.start_node, :nc] for dg in dgs])         # (n_rob, nc)
    ok = np.stack([dg.reachable[dg.start_node, :nc] for dg in dgs])
    score = np.where(ok, f, -np.inf)
    owner = np.full(nc, -1, dtype=np.int64)
    chosen = [-1] * len(robots)
    for _ in range(min(len(robots), nc)):
        flat = int(np.argmax(score))  # row-major first maximum: lowest robot, then lowest cluster
        k, v = divmod(flat, nc)
        if not math.isfinite(score[k, v]):
            break
        chosen[k] = v
        owner[v] = k
        score[k, :] = -np.inf
        score[:, v] = -np.inf
    plans = []
    for k, (r, dg) in enumerate(zip(robots, dgs)):
        v = chosen[k]
        if v < 0:
            plans.append(_plan(r, dg, np.zeros(0, np.int64), 0.0))
        else:
            plans.append(_plan(r, dg, np.array([v], np.int64), float(f[k, v])))
    unassignable = np.flatnonzero(~ok.any(axis=0)).astype(np.int64)
    return Allocation(plans=tuple(plans), owner=owner, unassignable=unassignable)
