"""The cluster digraph of paper Sect. VI-A, eq. (2)-(3).

Nodes are the viewpoint clusters ``0 .. n_clusters-1`` plus the robot's start
configuration ``q0`` as the singleton cluster ``U0`` at index ``n_clusters`` (the last
node).  The weight of edge ``U -> V`` is the 6-tuple of eq. (2):

* ``tau_k^l`` / ``d(tau_k^l)``: the inter-cluster path from viewpoint ``k`` of ``U`` to the
  entry viewpoint ``l`` of ``V``, and its roadmap length;
* ``tau_l^m`` / ``d(tau_l^m)``: the shortest Hamiltonian path through ``V``'s viewpoints
  starting at ``l`` (free end ``m``), and its length;
* ``g(V)`` and ``f_UV = g(V) exp(-lambda_tc d(tau_k^l) - lambda_ic d(tau_l^m))``.

(The paper prints ``lambda_ic`` twice in eq. (3); the first one is the inter-cluster
penalty, here ``lambda_tc``.)

Choice of ``k`` and ``l``.  The exit of ``U`` really is the last viewpoint of ``U``'s own
intra-cluster path, which depends on where ``U`` was entered, i.e. on the predecessor of
``U`` in the route -- not a property of the edge ``U -> V``.  The edge therefore uses the
closest pair: ``(k, l) = argmin_{k in U, l in V} d(k, l)`` (first minimum in viewpoint
order).  From ``q0``, ``l = argmin_{l in V} start_dist[l]``.  :func:`expand_path` reports
the lengths the robot actually drives along the expanded viewpoint sequence.

Unreachable pairs (``d = inf`` between every ``k`` and ``l``, or a cluster whose
viewpoints cannot all be chained from ``l``) have ``f = 0`` and ``reachable = False``;
planners never use such edges.  Edges into ``q0`` do not exist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetscan.agent.planning.tsp import BACKENDS, solve_atsp_path
from fleetscan.common.errors import ConfigError

__all__ = ["ClusterGeometry", "ClusterDigraph", "build_cluster_digraph", "expand_path", "check_clusters"]


def check_clusters(clusters, n_viewpoints: int) -> list[np.ndarray]:
    """Validate a cluster list: non-empty, in-range, pairwise-disjoint viewpoint index arrays.

    Returns
    -------
    list of (n_i,) int64
    """
    out = []
    seen = np.zeros(n_viewpoints, dtype=bool)
    for ci, cl in enumerate(clusters):
        a = np.asarray(cl)
        if a.ndim != 1 or a.size == 0 or not np.issubdtype(a.dtype, np.integer):
            raise ConfigError(f"cluster {ci} must be a non-empty 1-D integer array of viewpoint indices")
        a = a.astype(np.int64)
        if a.min() < 0 or a.max() >= n_viewpoints:
            raise ConfigError(f"cluster {ci} has viewpoint indices outside [0, {n_viewpoints})")
        if np.unique(a).size != a.size or seen[a].any():
            raise ConfigError(f"cluster {ci} repeats a viewpoint or shares one with an earlier cluster")
        seen[a] = True
        out.append(a)
    if not out:
        raise ConfigError("at least one cluster is needed")
    return out


def _check_dist(viewpoint_dist) -> np.ndarray:
    d = np.asarray(viewpoint_dist, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise ConfigError(f"viewpoint_dist must be (m, m), got shape {d.shape}")
    if np.isnan(d).any() or (d < 0).any():
        raise ConfigError("viewpoint_dist must be >= 0 (np.inf = unreachable), no NaN")
    return d


class ClusterGeometry:
    """The parts of the digraph that depend only on the roadmap: closest viewpoint pairs
    between clusters and the intra-cluster paths (solved lazily, cached per ``(V, l)``).

    Robots that share a roadmap share one ``ClusterGeometry``; only the start row and the
    penalties differ between their digraphs.

    Parameters
    ----------
    viewpoint_dist : (m, m) float64
        Roadmap path length from viewpoint i to viewpoint j, metres; ``np.inf`` = unreachable.
    clusters : list of (n_i,) int
        Viewpoint indices of each cluster (disjoint).
    backend : str
        TSP backend of the intra-cluster paths (see :mod:`fleetscan.agent.planning.tsp`).
    seed : int
        Seed of the heuristic TSP backend.
    """

    def __init__(self, viewpoint_dist: np.ndarray, clusters, *, backend: str = "auto", seed: int = 0):
        if backend not in BACKENDS:
            raise ConfigError(f"unknown TSP backend {backend!r}; expected one of {BACKENDS}")
        self.viewpoint_dist = _check_dist(viewpoint_dist)
        self.clusters = check_clusters(clusters, self.viewpoint_dist.shape[0])
        self.backend = backend
        self.seed = int(seed)
        nc = len(self.clusters)
        # closest pairs between clusters, O(m^2): sort viewpoints by cluster, then one
        # row-min and one column-min per block via reduceat
        members = np.concatenate(self.clusters)
        bounds = np.cumsum([0] + [c.size for c in self.clusters])[:-1]
        d = self.viewpoint_dist[np.ix_(members, members)]
        #: (nc, nc) float64 min_{k in U, l in V} d(k, l)
        self.pair_length_m = np.full((nc, nc), np.inf)
        #: (nc, nc) int64 the exit viewpoint k of U / entry viewpoint l of V of that pair
        self.pair_exit = np.full((nc, nc), -1, dtype=np.int64)
        self.pair_entry = np.full((nc, nc), -1, dtype=np.int64)
        for u in range(nc):
            rows = d[bounds[u]: bounds[u] + self.clusters[u].size]          # (|U|, sum|V|)
            col_min = rows.min(axis=0)
            col_arg = rows.argmin(axis=0)
            for v in range(nc):
                if v == u:
                    continue
                sl = slice(bounds[v], bounds[v] + self.clusters[v].size)
                j = int(np.argmin(col_min[sl]))
                self.pair_length_m[u, v] = col_min[sl][j]
                self.pair_entry[u, v] = self.clusters[v][j]
                self.pair_exit[u, v] = self.clusters[u][col_arg[sl][j]]
        self._local = [{int(g): i for i, g in enumerate(c)} for c in self.clusters]
        self._intra: dict[tuple[int, int], tuple[np.ndarray, float]] = {}

    def intra_path(self, cluster: int, entry_vp: int) -> tuple[np.ndarray, float]:
        """Shortest Hamiltonian path through ``cluster``'s viewpoints from ``entry_vp``.

        Returns
        -------
        viewpoints : (n_i,) int64
            Global viewpoint indices, ``viewpoints[0] == entry_vp``.
        length_m : float
            Its roadmap length (inf if the viewpoints cannot be chained from ``entry_vp``).
        """
        key = (int(cluster), int(entry_vp))
        hit = self._intra.get(key)
        if hit is not None:
            return hit
        vps = self.clusters[cluster]
        if entry_vp not in self._local[cluster]:
            raise ConfigError(f"viewpoint {entry_vp} is not in cluster {cluster}")
        sub = self.viewpoint_dist[np.ix_(vps, vps)]
        order, length = solve_atsp_path(sub, self._local[cluster][int(entry_vp)], None,
                                        backend=self.backend, seed=self.seed)
        res = (vps[order], float(length))
        self._intra[key] = res
        return res


@dataclass(frozen=True, eq=False)
class ClusterDigraph:
    """Weighted digraph of eq. (2) for one robot.  Node ``n_clusters`` is the start ``q0``.

    Attributes
    ----------
    utility : (N, N) float64
        ``f_UV`` of eq. (3), ``N = n_clusters + 1``; 0 where not reachable.
    reachable : (N, N) bool
        Edge exists (finite inter- and intra-cluster lengths); never into ``q0``.
    exit_vp, entry_vp : (N, N) int64
        Viewpoints ``k`` (of U; -1 for ``q0``) and ``l`` (of V) of the edge.
    inter_length_m, intra_length_m : (N, N) float64
        ``d(tau_k^l)`` and ``d(tau_l^m)``; inf where not reachable.
    gains : (n_clusters,) float64
    lambda_tc, lambda_ic : float
    geometry : ClusterGeometry
        Roadmap-dependent part (intra paths: ``geometry.intra_path(V, l)``).
    start_dist : (m,) float64
        Roadmap length from ``q0`` to each viewpoint.
    """

    utility: np.ndarray
    reachable: np.ndarray
    exit_vp: np.ndarray
    entry_vp: np.ndarray
    inter_length_m: np.ndarray
    intra_length_m: np.ndarray
    gains: np.ndarray
    lambda_tc: float
    lambda_ic: float
    geometry: ClusterGeometry = field(repr=False)
    start_dist: np.ndarray = field(repr=False)

    @property
    def n_clusters(self) -> int:
        return self.gains.shape[0]

    @property
    def start_node(self) -> int:
        return self.gains.shape[0]


def build_cluster_digraph(viewpoint_dist: np.ndarray | None, clusters, gains: np.ndarray,
                          start_dist: np.ndarray, lambda_tc: float, lambda_ic: float, *,
                          seed: int = 0, backend: str = "auto", geometry: ClusterGeometry | None = None,
                          start_only: bool = False) -> ClusterDigraph:
    """Build the digraph of eq. (2) for a robot whose start configuration is ``q0``.

    Parameters
    ----------
    viewpoint_dist : (m, m) float64 or None
        Roadmap path lengths between viewpoints, metres (``np.inf`` = unreachable).  May be
        None when ``geometry`` is given (it then carries the roadmap).
    clusters : list of (n_i,) int
        Viewpoint indices per cluster (disjoint, non-empty).
    gains : (n_clusters,) float64
        ``g(V)`` of eq. (1), finite and >= 0.
    start_dist : (m,) float64
        Roadmap length from ``q0`` to each viewpoint, metres.
    lambda_tc, lambda_ic : float
        Inter- and intra-cluster penalties of eq. (3), 1/m, >= 0.
    seed : int
        Seed of the heuristic intra-cluster TSP backend.
    backend : str
        TSP backend of the intra-cluster paths (``'auto'``: exact up to 10 viewpoints).
    geometry : ClusterGeometry or None
        Reuse a roadmap-only part shared with other robots (must match ``clusters``).
    start_only : bool
        Only the edges out of ``q0`` (what the NNB baseline needs); other rows are left
        unreachable.

    Returns
    -------
    ClusterDigraph
    """
    if geometry is None:
        if viewpoint_dist is None:
            raise ConfigError("viewpoint_dist is needed when no geometry is given")
        geometry = ClusterGeometry(viewpoint_dist, clusters, backend=backend, seed=seed)
    elif len(geometry.clusters) != len(clusters) or not all(
            np.array_equal(a, np.asarray(b)) for a, b in zip(geometry.clusters, clusters)):
        raise ConfigError("geometry was built for different clusters")
    nc = len(geometry.clusters)
    m = geometry.viewpoint_dist.shape[0]
    g = np.asarray(gains, dtype=np.float64)
    if g.shape != (nc,) or not np.isfinite(g).all() or (g < 0).any():
        raise ConfigError(f"gains must be ({nc},) finite and >= 0, got shape {g.shape}")
    sd = np.asarray(start_dist, dtype=np.float64)
    if sd.shape != (m,) or np.isnan(sd).any() or (sd < 0).any():
        raise ConfigError(f"start_dist must be ({m},) >= 0 (np.inf = unreachable), no NaN")
    for name, lam in (("lambda_tc", lambda_tc), ("lambda_ic", lambda_ic)):
        if not (math.isfinite(lam) and lam >= 0):
            raise ConfigError(f"{name} must be finite and >= 0, got {lam}")

    big_n = nc + 1
    q0 = nc
    exit_vp = np.full((big_n, big_n), -1, dtype=np.int64)
    entry_vp = np.full((big_n, big_n), -1, dtype=np.int64)
    inter = np.full((big_n, big_n), np.inf)
    intra = np.full((big_n, big_n), np.inf)
    if not start_only:
        exit_vp[:nc, :nc] = geometry.pair_exit
        entry_vp[:nc, :nc] = geometry.pair_entry
        inter[:nc, :nc] = geometry.pair_length_m
    for v, vps in enumerate(geometry.clusters):
        j = int(np.argmin(sd[vps]))
        entry_vp[q0, v] = vps[j]
        inter[q0, v] = sd[vps[j]]
    for u in range(big_n):
        for v in range(nc):
            if u == v or not math.isfinite(inter[u, v]):
                continue
            _, length = geometry.intra_path(v, int(entry_vp[u, v]))
            intra[u, v] = length
    reachable = np.isfinite(inter) & np.isfinite(intra)
    np.fill_diagonal(reachable, False)
    utility = np.zeros((big_n, big_n))
    with np.errstate(invalid="ignore", over="ignore"):
        f = g[None, :] * np.exp(-lambda_tc * inter[:, :nc] - lambda_ic * intra[:, :nc])
    utility[:, :nc] = np.where(reachable[:, :nc], f, 0.0)
    return ClusterDigraph(utility=utility, reachable=reachable, exit_vp=exit_vp, entry_vp=entry_vp,
                          inter_length_m=inter, intra_length_m=intra, gains=g, lambda_tc=float(lambda_tc),
                          lambda_ic=float(lambda_ic), geometry=geometry, start_dist=sd)


def expand_path(digraph: ClusterDigraph, cluster_order) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expand a cluster route from ``q0`` into the robot's viewpoint sequence.

    Cluster ``V_t`` is entered at ``entry_vp[V_{t-1}, V_t]`` (``V_{-1} = q0``) and its
    viewpoints are visited along the cached intra-cluster path from there.

    Parameters
    ----------
    digraph : ClusterDigraph
    cluster_order : (t,) int
        Cluster indices in visiting order (``q0`` not included).

    Returns
    -------
    viewpoint_sequence : (sum |V_t|,) int64
    inter_lengths : (t,) float64
        Roadmap length driven to reach each cluster's entry: from ``q0`` for the first,
        then from the *actual* last viewpoint of the previous cluster's intra path (which
        may exceed the edge's ``d(tau_k^l)``, computed from the closest pair).
    intra_lengths : (t,) float64
        ``d(tau_l^m)`` of each cluster on the route.
    """
    order = np.asarray(cluster_order, dtype=np.int64).reshape(-1)
    nc = digraph.n_clusters
    if order.size and (order.min() < 0 or order.max() >= nc or np.unique(order).size != order.size):
        raise ConfigError(f"cluster_order must list distinct clusters in [0, {nc})")
    geo = digraph.geometry
    seq: list[np.ndarray] = []
    inter = np.empty(order.size)
    intra = np.empty(order.size)
    prev_node = digraph.start_node
    prev_vp = -1
    for t, v in enumerate(order):
        if prev_node == digraph.start_node:
            l_vp = int(digraph.entry_vp[prev_node, v])
        else:
            l_vp = int(geo.pair_entry[prev_node, v])
        path, length = geo.intra_path(int(v), l_vp)
        inter[t] = digraph.start_dist[l_vp] if prev_vp < 0 else geo.viewpoint_dist[prev_vp, l_vp]
        intra[t] = length
        seq.append(path)
        prev_node = int(v)
        prev_vp = int(path[-1])
    vs = np.concatenate(seq) if seq else np.zeros(0, np.int64)
    return vs.astype(np.int64), inter, intra
