"""Grouping viewpoints into clusters by roadmap path distance (Sect. V-B).

Theory of operation
-------------------
The paper's rule: a viewpoint ``q_l`` belongs to a cluster ``U`` if some
``q_j`` in ``U`` satisfies ``d(tau_l^j) < d_v``, where ``d(tau)`` is the path
length on the roadmap.  This is single linkage on the graph whose edges join
viewpoints closer than ``d_v``; its clusters are the connected components of
that graph.

The roadmap is directed, so ``viewpoint_dist`` may be asymmetric.  A pair is
linked when the path is short in *either* direction (the distance is
symmetrised with the element-wise minimum); unreachable pairs carry
``np.inf`` and never link.  The diagonal is ignored.

Viewpoints without any neighbour below ``d_v`` get their own threshold raised
in steps of ``step_m`` (``d_v + step, d_v + 2 step, ...``, the last step being
clipped to ``d_v_max``).  At the smallest raised threshold ``t`` for which its
nearest viewpoint lies at ``d < t`` (strict, like the base rule) the isolated
viewpoint joins the cluster of that nearest viewpoint (ties: lowest index).
Raising the threshold for one viewpoint never merges two clusters: each
isolated viewpoint adds exactly one link, so a component of the final graph
contains at most one cluster that existed at ``d_v`` (several isolated
viewpoints may, however, gather among themselves, e.g. a pair 4 m apart far
from everything else becomes a cluster of two).  A viewpoint with no other
viewpoint closer than ``d_v_max`` stays a singleton cluster.

Single linkage chains: a long wall of viewpoints spaced just under ``d_v``
becomes one huge cluster.  With ``max_cluster_diameter_m`` set, a cluster
whose internal path diameter (largest pairwise symmetrised distance) exceeds
it is cut by farthest-point peeling.  The first seed is one end of its
diameter; members of the seed's link component (among those not yet peeled)
are taken in order of path distance from the seed while the peel's diameter
stays within the bound (the first member that would break it stops the
peel).  The next seed is the remaining member nearest to the last peel, so
the cut sweeps across the cluster; every peel is finally split into its
connected components of the link graph, so a piece never consists of
viewpoints that are not linked to each other.  Every piece's diameter is
within the bound (a singleton always is).  On a corridor this cuts the chain
in order into maximal runs (a bisection would leave pieces down to half the
allowed length).  ``None`` (default) is the paper's rule.

Output order is deterministic: members of a cluster are sorted ascending and
clusters are ordered by their smallest member.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from fleetscan.common.errors import ConfigError, InputDataError

__all__ = ["cluster_viewpoints", "isolation_thresholds", "cluster_centroids", "cluster_diameters"]


def _check_distances(viewpoint_dist: np.ndarray) -> np.ndarray:
    """Validated (m, m) float64 copy with a symmetric (min) distance and an inf diagonal."""
    d = np.asarray(viewpoint_dist, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise InputDataError(f"viewpoint_dist must be a square (m, m) array, got shape {d.shape}")
    if np.isnan(d).any():
        raise InputDataError("viewpoint_dist contains NaN (use np.inf for unreachable pairs)")
    off = ~np.eye(d.shape[0], dtype=bool)
    if (d[off] < 0).any():
        raise InputDataError("viewpoint_dist contains negative path lengths")
    sym = np.minimum(d, d.T)
    np.fill_diagonal(sym, np.inf)
    return sym


def _check_params(d_v_m: float, d_v_max_m: float, step_m: float) -> None:
    if not (d_v_m > 0 and math.isfinite(d_v_m)):
        raise ConfigError(f"d_v_m must be a finite positive distance, got {d_v_m}")
    if not (math.isfinite(d_v_max_m) and d_v_max_m >= d_v_m):
        raise ConfigError(f"d_v_max_m must be finite and >= d_v_m = {d_v_m}, got {d_v_max_m}")
    if not (step_m > 0 and math.isfinite(step_m)):
        raise ConfigError(f"step_m must be a finite positive distance, got {step_m}")


def _raised_thresholds(d_v_m: float, d_v_max_m: float, step_m: float) -> np.ndarray:
    """Increasing thresholds d_v + k step (k >= 1) clipped to d_v_max, ending at d_v_max; may be empty."""
    if d_v_max_m <= d_v_m:
        return np.empty(0)
    # The small tolerance keeps d_v + k step == d_v_max from being emitted twice through rounding.
    # At least one step: a d_v_max a hair above d_v (rounding) still raises to d_v_max.
    n = max(1, int(math.ceil((d_v_max_m - d_v_m) / step_m - 1e-9)))
    t = d_v_m + step_m * np.arange(1, n + 1, dtype=np.float64)
    t[-1] = d_v_max_m
    return np.minimum(t, d_v_max_m)


def _thresholds_from_sym(sym: np.ndarray, d_v_m: float, d_v_max_m: float, step_m: float) -> np.ndarray:
    m = sym.shape[0]
    if m < 2:
        return np.full(m, np.inf)
    return thresholds_from_nearest(sym.min(axis=1), d_v_m, d_v_max_m, step_m)


def thresholds_from_nearest(nearest: np.ndarray, d_v_m: float, d_v_max_m: float, step_m: float) -> np.ndarray:
    """Per-viewpoint linking distance from its nearest neighbour's distance (at least 2 viewpoints).

    ``d_v`` where a neighbour is closer than ``d_v``; else the first raised threshold (steps of
    ``step_m`` up to ``d_v_max``) strictly above the nearest distance, or inf if none is.

    Parameters
    ----------
    nearest : (m,) float64
        Distance to each viewpoint's nearest other viewpoint (inf: none).

    Returns
    -------
    (m,) float64
    """
    out = np.full(nearest.shape[0], d_v_m)
    isolated = ~(nearest < d_v_m)
    raised = _raised_thresholds(d_v_m, d_v_max_m, step_m)
    # First raised threshold strictly above the nearest distance.
    k = np.searchsorted(raised, nearest[isolated], side="right")
    vals = np.full(k.shape, np.inf)
    ok = k < raised.size
    vals[ok] = raised[k[ok]]
    out[isolated] = vals
    return out


def isolation_thresholds(viewpoint_dist: np.ndarray, d_v_m: float, d_v_max_m: float,
                         step_m: float = 0.5) -> np.ndarray:
    """Linking threshold each viewpoint ends up with under the raised-threshold rule.

    Parameters
    ----------
    viewpoint_dist : (m, m) float64
        Path lengths on the roadmap, metres; ``np.inf`` = unreachable.
    d_v_m, d_v_max_m, step_m : float
        Base threshold, maximum threshold and raising step, metres.

    Returns
    -------
    threshold_m : (m,) float64
        ``d_v_m`` for a viewpoint with a neighbour closer than ``d_v_m``; the
        smallest raised threshold at which it finds one otherwise; ``inf``
        when it stays isolated even at ``d_v_max_m``.
    """
    _check_params(d_v_m, d_v_max_m, step_m)
    return _thresholds_from_sym(_check_distances(viewpoint_dist), d_v_m, d_v_max_m, step_m)


def _link_graph(sym: np.ndarray, d_v_m: float, thresholds: np.ndarray) -> csr_matrix:
    """Undirected link graph: base links below d_v plus one attachment link per rescued viewpoint."""
    m = sym.shape[0]
    rows, cols = np.nonzero(sym < d_v_m)
    rescued = np.flatnonzero((thresholds > d_v_m) & np.isfinite(thresholds))
    if rescued.size:
        # argmin returns the lowest index among equally near viewpoints.
        nearest = np.argmin(sym[rescued], axis=1)
        rows = np.concatenate([rows, rescued])
        cols = np.concatenate([cols, nearest])
    data = np.ones(rows.size, dtype=np.int8)
    return csr_matrix((data, (rows, cols)), shape=(m, m))


def _diameter(sym_sub: np.ndarray) -> float:
    """Largest off-diagonal entry of a symmetrised sub-matrix (0 for a singleton)."""
    if sym_sub.shape[0] < 2:
        return 0.0
    off = sym_sub[~np.eye(sym_sub.shape[0], dtype=bool)]
    return float(off.max())


def _components_of(members: np.ndarray, graph: csr_matrix) -> list[np.ndarray]:
    sub = graph[members][:, members]
    n, labels = connected_components(sub, directed=True, connection="weak")
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    return [members[order[bounds[c]:bounds[c + 1]]] for c in range(n)]


def _split_by_diameter(members: np.ndarray, sym: np.ndarray, graph: csr_matrix,
                       max_diameter_m: float) -> list[np.ndarray]:
    """Farthest-point peeling of one cluster until each piece's diameter <= bound (module docstring)."""
    sub = sym[np.ix_(members, members)]
    np.fill_diagonal(sub, 0.0)
    if sub.max() <= max_diameter_m:
        return [members]
    return _peel(members, sub, graph, max_diameter_m)


def _peel(members: np.ndarray, sub: np.ndarray, graph: csr_matrix, max_diameter_m: float) -> list[np.ndarray]:
    """The peeling of :func:`_split_by_diameter` given the cluster's exact symmetric distances ``sub`` (0 diagonal)."""
    local = graph[members][:, members]
    done: list[np.ndarray] = []
    alive = np.ones(members.size, dtype=bool)
    # Flat argmax -> the lowest-index end of the first pair realising the diameter (deterministic).
    seed = int(np.unravel_index(int(np.argmax(sub)), sub.shape)[0])
    while True:
        # Peel only inside the seed's link component of what is left, so peels stay linked.
        rest = np.flatnonzero(alive)
        _, labels = connected_components(local[rest][:, rest], directed=True, connection="weak")
        cand = rest[labels == labels[np.searchsorted(rest, seed)]]
        order = cand[np.lexsort((cand, sub[seed, cand]))]  # by distance from the seed, ties by index
        far_m = np.zeros(members.size)  # largest distance from each member to the growing peel
        taken: list[int] = []
        for x in order:
            if far_m[x] > max_diameter_m:
                break
            taken.append(int(x))
            np.maximum(far_m, sub[x], out=far_m)
        alive[taken] = False
        # A peel taken in distance order can still be split (a member whose link ran through a
        # member left behind), hence the components.
        done.extend(_components_of(members[np.sort(taken)], graph))
        if not alive.any():
            return done
        # Sweep on from the remaining member nearest to this peel (a corridor is cut in order).
        rest = np.flatnonzero(alive)
        seed = int(rest[np.argmin(sub[np.ix_(taken, rest)].min(axis=0))])


def cluster_viewpoints(viewpoint_dist: np.ndarray, d_v_m: float, d_v_max_m: float, step_m: float = 0.5,
                       max_cluster_diameter_m: float | None = None) -> list[np.ndarray]:
    """Cluster viewpoints by single linkage on roadmap path distances.

    See the module docstring for the exact rule (symmetrisation, raised
    thresholds for isolated viewpoints, optional diameter split).

    Parameters
    ----------
    viewpoint_dist : (m, m) float64
        ``viewpoint_dist[l, j]`` = length of the roadmap path from viewpoint
        ``l`` to viewpoint ``j``, metres; ``np.inf`` = unreachable.  Need not
        be symmetric; the diagonal is ignored.
    d_v_m : float
        Linking threshold ``d_v`` (Table II: 2.0 m Powerplant).
    d_v_max_m : float
        Largest threshold an isolated viewpoint may be given (``d_v^max``).
    step_m : float
        Increment of the raised threshold.
    max_cluster_diameter_m : float or None
        Split clusters whose path diameter exceeds this; ``None`` keeps the
        paper's pure single linkage.

    Returns
    -------
    clusters : list of (s_k,) int64
        Viewpoint indices of each cluster, sorted; clusters ordered by their
        smallest index.  Together they partition ``range(m)``.
    """
    _check_params(d_v_m, d_v_max_m, step_m)
    if max_cluster_diameter_m is not None and not (max_cluster_diameter_m > 0):
        raise ConfigError(f"max_cluster_diameter_m must be > 0 or None, got {max_cluster_diameter_m}")
    sym = _check_distances(viewpoint_dist)
    m = sym.shape[0]
    if m == 0:
        return []
    thresholds = _thresholds_from_sym(sym, d_v_m, d_v_max_m, step_m)
    graph = _link_graph(sym, d_v_m, thresholds)
    clusters = _components_of(np.arange(m, dtype=np.int64), graph)
    if max_cluster_diameter_m is not None:
        clusters = [p for c in clusters for p in _split_by_diameter(c, sym, graph, float(max_cluster_diameter_m))]
    clusters = [np.sort(c).astype(np.int64) for c in clusters]
    clusters.sort(key=lambda c: int(c[0]))
    return clusters


def _check_clusters(clusters, m: int) -> None:
    for i, c in enumerate(clusters):
        c = np.asarray(c)
        if c.ndim != 1 or c.size == 0:
            raise InputDataError(f"cluster {i} must be a non-empty 1-D index array, got shape {c.shape}")
        if not np.issubdtype(c.dtype, np.integer):
            raise InputDataError(f"cluster {i} holds non-integer indices ({c.dtype})")
        if c.min() < 0 or c.max() >= m:
            raise InputDataError(f"cluster {i} has a viewpoint index outside [0, {m})")


def cluster_centroids(positions_W: np.ndarray, clusters: list[np.ndarray]) -> np.ndarray:
    """Mean position of the viewpoints of each cluster.

    Parameters
    ----------
    positions_W : (m, 3) float64
        Viewpoint positions in the world frame, metres.
    clusters : list of (s_k,) int
        As returned by :func:`cluster_viewpoints`.

    Returns
    -------
    centroids_W : (k, 3) float64
    """
    p = np.asarray(positions_W, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputDataError(f"positions_W must be (m, 3), got shape {p.shape}")
    _check_clusters(clusters, p.shape[0])
    if not clusters:
        return np.empty((0, 3))
    return np.stack([p[np.asarray(c)].mean(axis=0) for c in clusters])


def cluster_diameters(viewpoint_dist: np.ndarray, clusters: list[np.ndarray]) -> np.ndarray:
    """Internal path diameter of each cluster (largest symmetrised pairwise distance).

    Parameters
    ----------
    viewpoint_dist : (m, m) float64
    clusters : list of (s_k,) int

    Returns
    -------
    diameter_m : (k,) float64
        0 for a singleton, ``inf`` when two members cannot reach each other.
    """
    sym = _check_distances(viewpoint_dist)
    _check_clusters(clusters, sym.shape[0])
    out = np.empty(len(clusters))
    for i, c in enumerate(clusters):
        sub = sym[np.ix_(np.asarray(c), np.asarray(c))]
        np.fill_diagonal(sub, 0.0)
        out[i] = _diameter(sub)
    return out
