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

Cost of the greedy.  Algorithm 1 as printed makes one maxATSP solve per robot per
cluster, each a heuristic ILS once ``|U^k| + 2 > exact_max_n``; on the Powerplant snapshots
that was 31-35 heuristic solves (20n kicks x 2 restarts each) per replan.  Two things cut
it (see :func:`_greedy`): a cluster only one robot can take -- every cluster of a
single-robot replan -- is decided without a solve, the solver running once on the
final set; and with ``marginal_tsp='insertion'`` a contested candidate that would need
the heuristic is valued by cheapest insertion into the robot's current route plus one
local-search descent (:func:`~fleetscan.agent.planning.tsp.polish_max_atsp_path`), the
solver running on the final routes only.  There is no memoisation across rounds: every
round adds a new cluster, so no (robot, cluster set) input repeats within a call.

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
from fleetscan.agent.planning.tsp import AUTO_EXACT_MAX_N, polish_max_atsp_path, solve_max_atsp_path
from fleetscan.common.errors import ConfigError

__all__ = ["RobotPlanningInput", "RobotPlan", "Allocation", "tsga", "dist_tsga", "nnb", "cluster_ranking",
           "MARGINAL_TSP", "FIRST_CLUSTER"]

#: how TSGA evaluates a contested candidate ``maxATSP(U^k | V)`` (see :func:`tsga`)
MARGINAL_TSP = ("full", "insertion")
#: which of a robot's clusters TSGA / dist-TSGA send it (see :func:`tsga`)
FIRST_CLUSTER = ("route", "best")
#: ILS kicks of the polish after a cheapest insertion ('insertion' mode; 0 = one descent)
POLISH_KICKS = 0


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


def _route_utility(dg: ClusterDigraph, route: np.ndarray) -> float:
    """Sum of ``f`` along ``q0 -> route`` (-inf if an edge is not reachable)."""
    path = np.r_[dg.start_node, np.asarray(route, np.int64)]
    if not dg.reachable[path[:-1], path[1:]].all():
        return -math.inf
    return float(dg.utility[path[:-1], path[1:]].sum())


def _insert(dg: ClusterDigraph, route: np.ndarray, v: int) -> np.ndarray | None:
    """Cheapest insertion of cluster ``v`` into the path ``q0 -> route`` (free end).

    Returns the route with ``v`` at the position of largest utility change among those
    whose two new edges are reachable (first such position on ties), or None when no
    position is.  ``route`` itself must use reachable edges only.
    """
    route = np.asarray(route, np.int64)
    prev = np.r_[dg.start_node, route]                      # (t + 1,) node before each slot
    nxt = np.r_[route, -1]                                  # node after it, -1 = the open end
    has_next = nxt >= 0
    nn = np.where(has_next, nxt, 0)
    f, ok = dg.utility, dg.reachable
    delta = f[prev, v] + np.where(has_next, f[v, nn] - f[prev, nn], 0.0)
    feasible = ok[prev, v] & (~has_next | ok[v, nn])
    if not feasible.any():
        return None
    i = int(np.argmax(np.where(feasible, delta, -np.inf)))
    return np.insert(route, i, v)


def _polished(dg: ClusterDigraph, route: np.ndarray, seed: int, kicks: int) -> tuple[np.ndarray, float]:
    """``route`` improved by the maxATSP local search on ``{q0} | route`` -> (cluster order, utility)."""
    nodes = np.r_[dg.start_node, np.sort(route)].astype(np.int64)
    local = np.r_[0, np.searchsorted(nodes[1:], route) + 1].astype(np.int64)
    sub = np.ix_(nodes, nodes)
    order, util = polish_max_atsp_path(dg.utility[sub], local, allowed=dg.reachable[sub], kicks=kicks, seed=seed)
    return nodes[order[1:]], util


def _best_first(dg: ClusterDigraph, route: np.ndarray, util: float) -> tuple[np.ndarray, float]:
    """The cluster of ``route`` with the largest ``f_{q0 V}`` (first on ties), alone -> (route, utility)."""
    route = np.asarray(route, np.int64)
    if len(route) == 0:
        return route, util
    f0 = np.where(dg.reachable[dg.start_node, route], dg.utility[dg.start_node, route], -np.inf)
    j = int(np.argmax(f0))
    if not math.isfinite(f0[j]):
        return route, util   # no cluster of the share is reachable from q0 alone: keep the route
    return route[j:j + 1], float(f0[j])


def _plan(robot: RobotPlanningInput, dg: ClusterDigraph, order: np.ndarray, util: float) -> RobotPlan:
    vs, inter, intra = expand_path(dg, order)
    return RobotPlan(robot_id=robot.robot_id, clusters=np.asarray(order, np.int64), utility=float(util),
                     viewpoint_sequence=vs, inter_lengths_m=inter, intra_lengths_m=intra,
                     path_length_m=float(inter.sum() + intra.sum()))


_SOLVED, _POLISHED, _INSERTED = 0, 1, 2


class _Routes:
    """Per-robot state of the greedy: cluster sets ``U^k``, best known routes, ``p^k``.

    ``state[k]`` says where robot ``k``'s route comes from: the full maxATSP solver on
    ``{q0} | U^k`` (``_SOLVED``), a cheapest insertion polished by the local search
    (``_POLISHED``) or a bare cheapest insertion (``_INSERTED``).  :meth:`settle` replaces a
    route by the solver's, or keeps it when the solver's is worse (a heuristic solver can
    miss what the insertion found), so settling never makes a route worse.
    """

    def __init__(self, dgs: list[ClusterDigraph], backend: str, seed: int):
        self.dgs = dgs
        self.backend = backend
        self.seed = seed
        n_rob = len(dgs)
        self.sets: list[list[int]] = [[] for _ in range(n_rob)]
        self.routes = [np.zeros(0, np.int64) for _ in range(n_rob)]
        self.utils = np.zeros(n_rob)
        self.state = np.full(n_rob, _SOLVED, dtype=np.int64)

    def full(self, k: int, cluster_set: list[int]) -> tuple[np.ndarray, float]:
        return _route(self.dgs[k], cluster_set, self.backend, self.seed)

    def settle(self, k: int) -> None:
        if self.state[k] == _SOLVED:
            return
        route, util = self.full(k, self.sets[k])
        if util >= self.utils[k]:
            self.routes[k], self.utils[k] = route, util
        self.state[k] = _SOLVED

    def polish(self, k: int, route: np.ndarray) -> tuple[np.ndarray, float]:
        return _polished(self.dgs[k], route, self.seed, POLISH_KICKS)

    def polish_base(self, k: int) -> None:
        """Bring a bare-insertion route to the polished level its candidates are compared at."""
        if self.state[k] == _INSERTED:
            self.routes[k], self.utils[k] = self.polish(k, self.routes[k])
            self.state[k] = _POLISHED

    def insert(self, k: int, v: int) -> np.ndarray | None:
        return _insert(self.dgs[k], self.routes[k], v)

    def assign(self, k: int, v: int, route: np.ndarray, util: float, state: int) -> None:
        self.sets[k].append(v)
        self.routes[k], self.utils[k] = route, util
        self.state[k] = state


def _greedy(robots, clusters, viewpoint_positions_W, gains, viewpoint_dist, backend, seed, marginal_tsp,
            finalise=None):
    """Algorithm 1's loop: returns (robots, digraphs, :class:`_Routes`, owner, unassignable).

    ``marginal_tsp``: how the candidate ``maxATSP(U^k | V)`` of a contested cluster is
    evaluated -- ``'full'``: the solver (the paper's); ``'insertion'``: cheapest insertion
    into robot ``k``'s current route plus the local-search polish, the solver itself only
    where it is exact (``{q0} | U^k | V`` within ``exact_max_n``) and on the final routes.

    In both modes a cluster only one robot can take (only its digraph has a reachable
    edge into it from ``{q0} | U^k``, e.g. always with a single robot) is not evaluated
    with the solver: the argmax is decided, and the solver's route for ``U^k`` is computed
    once when ``p^k`` is next needed (a later contested cluster, or the end): it is the
    same solve on the same set the per-cluster loop would have made last.  Feasibility
    is certified by a reachable cheapest insertion (else the solver runs now).  The only
    other difference: a settled route is the better of the solver's and the insertion
    route, i.e. never an infeasible solver answer where the insertion found a path.

    ``finalise``: indices of the robots whose final routes are needed (None = all).
    """
    robots = _check_robots(robots)
    ranking = cluster_ranking(robots, clusters, viewpoint_positions_W)
    dgs = _digraphs(robots, clusters, gains, viewpoint_dist, backend, seed)
    nc = len(ranking)
    n_rob = len(robots)
    st = _Routes(dgs, backend, seed)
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
        # robots with an edge into v from q0 or their own clusters: for any other robot every
        # path through U^k | V needs a missing edge, i.e. maxATSP = -inf
        cands = [k for k in range(n_rob)
                 if dgs[k].reachable[dgs[k].start_node, v] or dgs[k].reachable[st.sets[k], v].any()]
        best_k, best_gain, best, best_state = -1, -math.inf, None, _SOLVED
        if len(cands) == 1:
            k = cands[0]
            route = st.insert(k, v)
            if route is not None:
                best_k, best, best_state = k, (route, _route_utility(dgs[k], route)), _INSERTED
            else:
                route, util = st.full(k, st.sets[k] + [v])
                if util > -math.inf:
                    best_k, best = k, (route, util)
        else:
            for k in cands:
                n_nodes = len(st.sets[k]) + 2
                exact = backend == "exact" or (backend == "auto" and n_nodes <= AUTO_EXACT_MAX_N)
                cand, state = None, _SOLVED
                if marginal_tsp == "insertion" and not exact:
                    st.polish_base(k)
                    route = st.insert(k, v)
                    if route is not None:
                        cand, state = st.polish(k, route), _POLISHED
                if cand is None:
                    st.settle(k)  # p^k must be the solver's before a solver candidate is compared with it
                    cand = st.full(k, st.sets[k] + [v])
                gain = cand[1] - st.utils[k]
                if gain > best_gain:  # strict: ties keep the lowest robot index
                    best_k, best_gain, best, best_state = k, gain, cand, state
        if best_k < 0:  # every robot's candidate path needs a missing edge
            unassignable.append(v)
            continue
        st.assign(best_k, v, best[0], best[1], best_state)
        owner[v] = best_k
    for k in range(n_rob) if finalise is None else finalise:
        st.settle(k)
    return robots, dgs, st, owner, np.array(sorted(unassignable), dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------

def _check_marginal(marginal_tsp) -> str:
    if marginal_tsp not in MARGINAL_TSP:
        raise ConfigError(f"marginal_tsp must be one of {MARGINAL_TSP}, got {marginal_tsp!r}")
    return marginal_tsp


def _check_first(first_cluster) -> str:
    if first_cluster not in FIRST_CLUSTER:
        raise ConfigError(f"first_cluster must be one of {FIRST_CLUSTER}, got {first_cluster!r}")
    return first_cluster


def _sent(dg: ClusterDigraph, route: np.ndarray, util: float, first_cluster: str) -> tuple[np.ndarray, float]:
    return _best_first(dg, route, util) if first_cluster == "best" else (route, util)


def tsga(robots: list[RobotPlanningInput], clusters, viewpoint_positions_W: np.ndarray, gains: np.ndarray,
         viewpoint_dist: np.ndarray | None, *, backend: str = "auto", seed: int = 0,
         marginal_tsp: str = "full", finalise=None, first_cluster: str = "route") -> Allocation:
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
    marginal_tsp : {'full', 'insertion'}
        How the candidate ``maxATSP(U^k | V)`` of a cluster several robots can take is
        evaluated.  ``'full'``: with the maxATSP solver, as Algorithm 1 prints it.
        ``'insertion'``: where the solver would be heuristic (more than ``exact_max_n``
        nodes), by the cheapest insertion of ``V`` into robot ``k``'s current route polished
        by one local-search descent; every final route is then the better of that route and
        the solver's on ``{q0} | U^k``.  In both modes a cluster only one robot can take is
        given to it without a solve (see ``_greedy``).
    finalise : list of int or None
        Indices of the robots whose routes are used (None = all): only those are settled with
        the solver at the end; the others' plans keep the greedy's last route for their set
        (the same clusters, possibly a worse order).
    first_cluster : {'route', 'best'}
        What each plan holds.  ``'route'``: the robot's whole maxATSP route (the paper's).
        ``'best'``: only the cluster of its share with the largest ``f_{q0^k V}`` (the NNB rule
        within the share TSGA gave it; its utility is that ``f``), for a receding-horizon
        runtime that re-plans once it is visited: the maxATSP route values each hop
        alone, so its first cluster is where the best chain through the whole share starts,
        not necessarily where the robot should go now.  The allocation itself (``owner``,
        who gets what) is the same in both modes.

    Returns
    -------
    Allocation
        Every reachable cluster is owned by exactly one robot and, with ``first_cluster =
        'route'``, in its plan; the rest in ``unassignable``.
    """
    first_cluster = _check_first(first_cluster)
    if first_cluster == "best":
        finalise = []   # the pick depends on the shares only, not on their routes' order
    robots, dgs, st, owner, unassignable = _greedy(
        robots, clusters, viewpoint_positions_W, gains, viewpoint_dist, backend, seed, _check_marginal(marginal_tsp),
        finalise=finalise)
    plans = tuple(_plan(r, dg, *_sent(dg, route, u, first_cluster))
                  for r, dg, route, u in zip(robots, dgs, st.routes, st.utils))
    return Allocation(plans=plans, owner=owner, unassignable=unassignable)


def dist_tsga(robot_index: int, robots: list[RobotPlanningInput], clusters, viewpoint_positions_W: np.ndarray,
              gains: np.ndarray, viewpoint_dist: np.ndarray | None, *, backend: str = "auto",
              seed: int = 0, marginal_tsp: str = "full", first_cluster: str = "route") -> RobotPlan:
    """dist-TSGA (paper Algorithm 2) as run by robot ``robots[robot_index]`` on its own inputs.

    Parameters are those of :func:`tsga`, as known to that robot (clusters and gains from
    its own map estimate).  Returns only its share; teammates' shares are computed
    internally (Algorithm 2's argmax needs their ``p^k``) but their final routes are not
    re-solved and not expanded.
    """
    robots = _check_robots(robots)
    first_cluster = _check_first(first_cluster)
    if not 0 <= int(robot_index) < len(robots):
        raise ConfigError(f"robot_index {robot_index} out of range for {len(robots)} robots")
    i = int(robot_index)
    robots, dgs, st, _, _ = _greedy(robots, clusters, viewpoint_positions_W, gains, viewpoint_dist, backend, seed,
                                    _check_marginal(marginal_tsp), finalise=[] if first_cluster == "best" else [i])
    return _plan(robots[i], dgs[i], *_sent(dgs[i], st.routes[i], st.utils[i], first_cluster))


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
