"""Viewpoint clustering and allocation distances without the dense all-pairs matrix (issue 3).

Theory of operation
-------------------
:func:`fleetscan.agent.planning.clusters.cluster_viewpoints` reads a dense
(m, m) matrix of roadmap path lengths, and the pipeline used to compute it
with one Dijkstra per viewpoint over the whole roadmap (1.2 s of a 6 s replan
at 207 viewpoints on the Powerplant, measured with ``benchmarks/bench_replan.py``).
The clustering rule only looks at short paths:

* links need ``d < d_v``; an isolated viewpoint is rescued only by a neighbour
  at ``d < d_v_max`` (its nearest one, ties to the lowest index), otherwise it
  stays alone whatever the distance;
* the diameter split first asks whether a cluster's diameter exceeds
  ``max_cluster_diameter_m`` and, only for the clusters that do, needs their
  exact internal distances.

So :func:`cluster_viewpoints_bounded` takes every pair closer than a cut-off
``complete_below_m`` (at least ``d_v_max`` and above the diameter bound), as
found by Dijkstra searches cut off at that length
(:meth:`~fleetscan.agent.planning.roadmap.PointSetDistances.within`), plus a
callable giving the exact distances among the members of a cluster to split.
Its clusters are those of :func:`cluster_viewpoints` on the dense matrix, with
the same member and cluster order (tests compare both on generated maps).

The allocation then needs the distances among the viewpoints of the clusters
it considers (at most ``allocation_max_clusters`` of them, and pruned):
:meth:`ViewpointDistances.among` computes that sub-matrix, after the choice.

:class:`ViewpointDistances` is the façade the pipeline uses;
:class:`DenseViewpointDistances` is the same interface over a dense matrix
(the pre-issue-3 route, kept as the oracle of tests and benchmarks).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix

from fleetscan.agent.planning.clusters import (_check_params, _components_of, _peel, thresholds_from_nearest,
                                               cluster_viewpoints)
from fleetscan.common.errors import ConfigError, InputDataError

__all__ = ["cluster_viewpoints_bounded", "cutoff_for", "ViewpointDistances", "DenseViewpointDistances"]


def cutoff_for(d_v_max_m: float, max_cluster_diameter_m: float | None) -> float:
    """Smallest search cut-off that makes :func:`cluster_viewpoints_bounded` exact.

    Pairs at a distance ``<= max(d_v_max, max_cluster_diameter)`` must be
    listed; the next float above that bound is used as a strict limit.
    """
    bound = float(d_v_max_m) if max_cluster_diameter_m is None else max(float(d_v_max_m),
                                                                         float(max_cluster_diameter_m))
    return float(np.nextafter(bound, np.inf))


def _nearest_sparse(m: int, rows: np.ndarray, cols: np.ndarray, dist_m: np.ndarray):
    """Per point: smallest listed distance (inf if none) and the lowest column realising it (-1 if none)."""
    nearest = np.full(m, np.inf)
    arg = np.full(m, -1, dtype=np.int64)
    if rows.size:
        o = np.lexsort((cols, dist_m, rows))
        r = rows[o]
        first = np.r_[True, r[1:] != r[:-1]]
        nearest[r[first]] = dist_m[o][first]
        arg[r[first]] = cols[o][first]
    return nearest, arg


def cluster_viewpoints_bounded(m: int, rows: np.ndarray, cols: np.ndarray, dist_m: np.ndarray, d_v_m: float,
                               d_v_max_m: float, *, complete_below_m: float, step_m: float = 0.5,
                               max_cluster_diameter_m: float | None = None, exact_among=None) -> list[np.ndarray]:
    """:func:`~fleetscan.agent.planning.clusters.cluster_viewpoints` from the short pairs only.

    Parameters
    ----------
    m : int
        Number of viewpoints.
    rows, cols : (p,) int
        Off-diagonal pairs, both orientations listed.  Every pair whose
        symmetrised path length is below ``complete_below_m`` must be listed;
        longer pairs may be.
    dist_m : (p,) float64
        Their symmetrised path lengths (exact).
    d_v_m, d_v_max_m, step_m, max_cluster_diameter_m
        As in :func:`cluster_viewpoints`.
    complete_below_m : float
        Must exceed ``d_v_max_m`` and ``max_cluster_diameter_m``
        (:func:`cutoff_for` gives the smallest such value).
    exact_among : callable or None
        ``exact_among(members (k,) int64) -> (k, k) float64``: exact symmetric
        path lengths among ``members`` (0 diagonal).  Needed when
        ``max_cluster_diameter_m`` is set; called only for clusters to split.

    Returns
    -------
    clusters : list of (s_k,) int64
        Identical to ``cluster_viewpoints`` on the dense matrix.
    """
    _check_params(d_v_m, d_v_max_m, step_m)
    if max_cluster_diameter_m is not None:
        if not (max_cluster_diameter_m > 0):
            raise ConfigError(f"max_cluster_diameter_m must be > 0 or None, got {max_cluster_diameter_m}")
        if exact_among is None:
            raise ConfigError("max_cluster_diameter_m needs exact_among (distances of the clusters to split)")
    if not (complete_below_m > d_v_max_m and (max_cluster_diameter_m is None
                                              or complete_below_m > max_cluster_diameter_m)):
        raise ConfigError(f"complete_below_m = {complete_below_m} must exceed d_v_max_m and the diameter bound")
    m = int(m)
    rows = np.asarray(rows, dtype=np.int64).ravel()
    cols = np.asarray(cols, dtype=np.int64).ravel()
    dist_m = np.asarray(dist_m, dtype=np.float64).ravel()
    if not (rows.shape == cols.shape == dist_m.shape):
        raise InputDataError(f"rows, cols, dist_m must have one shape, got {rows.shape}, {cols.shape}, "
                             f"{dist_m.shape}")
    if rows.size and (rows.min() < 0 or cols.min() < 0 or max(rows.max(), cols.max()) >= m or (rows == cols).any()):
        raise InputDataError(f"pairs must be off-diagonal indices in [0, {m})")
    if np.isnan(dist_m).any() or (dist_m < 0).any():
        raise InputDataError("dist_m must be >= 0 without NaN")
    if m == 0:
        return []
    # raised thresholds exactly as _thresholds_from_sym (a pair not listed is >= d_v_max: no rescue)
    nearest, arg = _nearest_sparse(m, rows, cols, dist_m)
    thresholds = np.full(m, np.inf) if m < 2 else thresholds_from_nearest(nearest, d_v_m, d_v_max_m, step_m)
    link = dist_m < d_v_m
    r_l, c_l = rows[link], cols[link]
    rescued = np.flatnonzero((thresholds > d_v_m) & np.isfinite(thresholds))
    r_l = np.concatenate([r_l, rescued])
    c_l = np.concatenate([c_l, arg[rescued]])
    graph = csr_matrix((np.ones(r_l.size, dtype=np.int8), (r_l, c_l)), shape=(m, m))
    clusters = _components_of(np.arange(m, dtype=np.int64), graph)
    if max_cluster_diameter_m is not None:
        maxd = float(max_cluster_diameter_m)
        label = np.full(m, -1, dtype=np.int64)
        for c, members in enumerate(clusters):
            label[members] = c
        size = np.array([c.size for c in clusters], dtype=np.int64)
        same = label[rows] == label[cols]
        # a cluster's diameter is within the bound iff all its pairs are listed and none exceeds it
        n_listed = np.bincount(label[rows][same], minlength=len(clusters))
        too_far = np.bincount(label[rows][same & (dist_m > maxd)], minlength=len(clusters)) > 0
        split = (n_listed < size * (size - 1)) | too_far
        out = []
        for c, members in enumerate(clusters):
            if not split[c]:
                out.append(members)
                continue
            sub = np.asarray(exact_among(members), dtype=np.float64)
            if sub.shape != (members.size, members.size):
                raise InputDataError(f"exact_among returned shape {sub.shape} for {members.size} members")
            out.extend(_peel(members, sub, graph, maxd))
        clusters = out
    clusters = [np.sort(c).astype(np.int64) for c in clusters]
    clusters.sort(key=lambda c: int(c[0]))
    return clusters


class ViewpointDistances:
    """Roadmap distances among a pipeline's viewpoints, searched for only where used.

    Parameters
    ----------
    point_set : PointSetDistances
        :meth:`Roadmap.point_set` of the viewpoints as generated.
    rows : (k,) int64 or None
        The viewpoints still in play, as indices into the generated set (None = all).
    """

    def __init__(self, point_set, rows=None) -> None:
        self._ps = point_set
        self._rows = np.arange(point_set.n_points, dtype=np.int64) if rows is None else np.asarray(rows, np.int64)

    @classmethod
    def of(cls, roadmap, positions_W: np.ndarray) -> "ViewpointDistances":
        """Distances among ``positions_W`` (m, 3) on ``roadmap`` (no search yet)."""
        return cls(roadmap.point_set(positions_W))

    def __len__(self) -> int:
        return int(self._rows.size)

    def take(self, rows) -> "ViewpointDistances":
        """The same distances restricted to ``rows`` (k,) int of this set, renumbered 0 .. k-1."""
        return type(self)(self._ps, self._rows[np.asarray(rows, dtype=np.int64)])

    def among(self, idx=None) -> np.ndarray:
        """(k, k) float64 exact distances among ``idx`` (indices of this set; None = all)."""
        sel = self._rows if idx is None else self._rows[np.asarray(idx, dtype=np.int64)]
        return self._ps.among(sel)

    def cluster(self, d_v_m: float, d_v_max_m: float, max_cluster_diameter_m: float | None = None,
                step_m: float = 0.5) -> list[np.ndarray]:
        """:func:`cluster_viewpoints` of this set, from searches cut off at :func:`cutoff_for`."""
        limit = cutoff_for(d_v_max_m, max_cluster_diameter_m)
        r, c, d = self._ps.within(limit, self._rows)
        return cluster_viewpoints_bounded(len(self), r, c, d, d_v_m, d_v_max_m, complete_below_m=limit,
                                          step_m=step_m, max_cluster_diameter_m=max_cluster_diameter_m,
                                          exact_among=self.among)


class DenseViewpointDistances:
    """:class:`ViewpointDistances`' interface over the dense ``Roadmap.all_pairs`` matrix (the oracle)."""

    def __init__(self, dist_m: np.ndarray) -> None:
        self.dist_m = np.asarray(dist_m, dtype=np.float64)

    @classmethod
    def of(cls, roadmap, positions_W: np.ndarray) -> "DenseViewpointDistances":
        return cls(roadmap.all_pairs(positions_W))

    def __len__(self) -> int:
        return int(self.dist_m.shape[0])

    def take(self, rows) -> "DenseViewpointDistances":
        rows = np.asarray(rows, dtype=np.int64)
        return type(self)(self.dist_m[np.ix_(rows, rows)])

    def among(self, idx=None) -> np.ndarray:
        if idx is None:
            return self.dist_m.copy()
        idx = np.asarray(idx, dtype=np.int64)
        return self.dist_m[np.ix_(idx, idx)]

    def cluster(self, d_v_m: float, d_v_max_m: float, max_cluster_diameter_m: float | None = None,
                step_m: float = 0.5) -> list[np.ndarray]:
        return cluster_viewpoints(self.dist_m, d_v_m, d_v_max_m, step_m=step_m,
                                  max_cluster_diameter_m=max_cluster_diameter_m)

