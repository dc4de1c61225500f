"""Asymmetric TSP solvers: exact Held-Karp for small instances, an iterated local search otherwise.

Used by the high-level planner (paper Sect. VI-A) for two problems:

* the intra-cluster shortest Hamiltonian path ``tau_l^m`` through the viewpoints of a
  cluster, starting at its entry viewpoint (free end) -- :func:`solve_atsp_path`;
* the maximum-utility Hamiltonian path on the cluster digraph from the robot's start
  node (the maxATSP linear program of Sect. VI-A) -- :func:`solve_max_atsp_path`.

Conventions
-----------
* ``cost[i, j]`` is the cost of the directed edge ``i -> j``; the diagonal is ignored.
  ``np.inf`` marks a missing edge.  Missing edges are replaced internally by a penalty
  larger than any tour made of real edges, so a solution that avoids them is always
  preferred; the reported cost is recomputed on the caller's matrix and is therefore
  ``inf`` when no solution avoids them.
* An open path with a fixed start ``s`` is solved as a tour on the same ``n`` nodes after
  setting every edge into ``s`` to 0 (free end) or every edge into ``s`` but ``e -> s`` to
  the penalty (fixed end ``e``).  Every tour enters ``s`` exactly once, so this changes
  each tour's cost by the cost of its closing edge only and the optimal tour is the
  optimal path closed by ``e -> s``.
* Backends: ``'exact'`` (Held-Karp DP, ``n <= EXACT_LIMIT_N``), ``'heuristic'`` (ours,
  see below), ``'jv'`` (the Jonker-Volgenant 2n-node symmetric transform solved by the
  same local search -- kept for the comparison in ``benchmarks/bench_tsp.py``),
  ``'lkh'`` (LKH through the optional ``elkai`` package, non-commercial licence; costs
  are scaled to integers here), ``'auto'`` (exact for ``n <= exact_max_n``, else
  ``'heuristic'``).

The heuristic
-------------
Greedy-edge construction (first restart) or nearest neighbour from a seeded random
node (further restarts), then a local search that works directly on the asymmetric
instance with don't-look bits and K-nearest neighbour lists:

* asymmetric 2-opt: the reversed segment's cost comes from prefix sums of the forward
  and backward edge costs along the tour, so a move is evaluated in O(1);
* or-3opt (segment exchange ``a->b..c->d..e->f`` => ``a->d..e->b..c->f``): the only pure
  3-opt move that keeps every edge's direction, the one that matters on ATSP;
* Or-opt of segments of 1-3 nodes, inserted forward or reversed.

Improvement continues with an iterated local search: a seeded random segment exchange
(a "double bridge": it reorders segments without reversing any) kicks the best tour,
only its six endpoints are re-queued, and the result is kept if it is not worse.

Why not the JV transform by default: on the 2n-node symmetric instance every 2-opt
move joins two nodes of the same kind (two "in" or two "out" copies), which costs the
penalty, so 2-opt is dead there and only >= 3-opt moves improve -- exactly the
direction-preserving moves above, on twice as many nodes.  ``benchmarks/bench_tsp.py``
measures both.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fleetscan.common.errors import ConfigError

#: largest instance the Held-Karp DP accepts ((2^(n-1), n-1) float64 table: 17.8 MB at n = 18)
EXACT_LIMIT_N = 18
#: default ``exact_max_n``: backend 'auto' solves instances up to this size exactly
AUTO_EXACT_MAX_N = 10
#: neighbour-list size of the local search
NEIGHBOURS_K = 10
#: longest segment a kick moves
MAX_KICK_SEGMENT = 10
BACKENDS = ("auto", "exact", "heuristic", "jv", "lkh")

__all__ = [
    "EXACT_LIMIT_N", "AUTO_EXACT_MAX_N", "BACKENDS", "solve_atsp_tour", "solve_atsp_path", "solve_max_atsp_path",
    "atsp_to_stsp", "stsp_tour_to_atsp", "tour_cost", "path_cost", "lkh_available", "polish_max_atsp_path",
]


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------

def tour_cost(cost: np.ndarray, order: np.ndarray) -> float:
    """Cost of the closed tour ``order[0] -> ... -> order[-1] -> order[0]``.

    Parameters
    ----------
    cost : (n, n) float64
    order : (n,) int64
    """
    order = np.asarray(order, dtype=np.int64)
    if order.size < 2:
        return 0.0
    return float(cost[order, np.roll(order, -1)].sum())


def path_cost(cost: np.ndarray, order: np.ndarray) -> float:
    """Cost of the open path ``order[0] -> ... -> order[-1]``.

    Parameters
    ----------
    cost : (n, n) float64
    order : (k,) int64
    """
    order = np.asarray(order, dtype=np.int64)
    if order.size < 2:
        return 0.0
    return float(cost[order[:-1], order[1:]].sum())


def lkh_available() -> bool:
    """True when the optional ``elkai`` (LKH) backend can be imported."""
    try:
        import elkai  # noqa: F401
    except ImportError:
        return False
    return True


def _check_cost(cost, name: str = "cost") -> np.ndarray:
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] < 1:
        raise ConfigError(f"{name} must be a square (n, n) matrix with n >= 1, got shape {c.shape}")
    off = ~np.eye(c.shape[0], dtype=bool)
    if np.isnan(c[off]).any():
        raise ConfigError(f"{name} contains NaN")
    if np.isneginf(c[off]).any():
        raise ConfigError(f"{name} contains -inf (no negative cycles allowed: use finite costs)")
    return c


def _check_node(v, n: int, what: str) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ConfigError(f"{what} must be an int node index, got {v!r}")
    v = int(v)
    if not 0 <= v < n:
        raise ConfigError(f"{what} = {v} is out of range for {n} nodes")
    return v


def _penalised(c: np.ndarray) -> tuple[np.ndarray, float]:
    """Copy of ``c`` with a zero diagonal and every +inf replaced by a penalty.

    The penalty exceeds the cost span of any Hamiltonian cycle of finite edges, so a
    solution using fewer missing edges always wins.
    """
    n = c.shape[0]
    out = c.copy()
    np.fill_diagonal(out, 0.0)
    finite = np.isfinite(out)
    fin = out[finite]
    span = float(np.abs(fin).max()) if fin.size else 1.0
    penalty = (n + 1) * (2.0 * span + 1.0)
    out[~finite] = penalty
    return out, penalty


def _path_as_tour(c: np.ndarray, start: int, end: int, penalty: float) -> np.ndarray:
    """Tour matrix whose optimal tours, cut before ``start``, are optimal ``start``-paths."""
    t = c.copy()
    if end < 0:
        t[:, start] = 0.0
    else:
        t[:, start] = penalty
        t[end, start] = 0.0
    t[start, start] = 0.0
    return t


def _rotate_to(order: np.ndarray, first: int) -> np.ndarray:
    k = int(np.flatnonzero(order == first)[0])
    return np.ascontiguousarray(np.roll(order, -k))


# ----------------------------------------------------------------------------------------------
# exact: Held-Karp
# ----------------------------------------------------------------------------------------------

@njit(cache=True)
def _held_karp(c, start, end, closed):
    """Held-Karp DP over subsets of the nodes other than ``start``.

    ``closed``: optimal tour through ``start``; else optimal path from ``start`` ending
    at ``end`` (``end < 0``: free end).  Returns the node order (starting at ``start``).
    """
    n = c.shape[0]
    m = n - 1
    others = np.empty(m, np.int64)
    t = 0
    for v in range(n):
        if v != start:
            others[t] = v
            t += 1
    order = np.empty(n, np.int64)
    order[0] = start
    if m == 0:
        return order
    full = (1 << m) - 1
    dp = np.full((full + 1, m), np.inf)
    par = np.full((full + 1, m), -1, np.int8)
    for j in range(m):
        dp[1 << j, j] = c[start, others[j]]
    for mask in range(1, full + 1):
        for j in range(m):
            if not (mask >> j) & 1:
                continue
            v = dp[mask, j]
            if v == np.inf:
                continue
            oj = others[j]
            for k in range(m):
                if (mask >> k) & 1:
                    continue
                nm = mask | (1 << k)
                w = v + c[oj, others[k]]
                if w < dp[nm, k]:
                    dp[nm, k] = w
                    par[nm, k] = j
    best = np.inf
    last = 0
    for j in range(m):
        if end >= 0 and not closed and others[j] != end:
            continue
        w = dp[full, j]
        if closed:
            w += c[others[j], start]
        if w < best:
            best = w
            last = j
    mask = full
    j = last
    for pos in range(n - 1, 0, -1):
        order[pos] = others[j]
        pj = par[mask, j]
        mask ^= 1 << j
        j = pj
    return order


# ----------------------------------------------------------------------------------------------
# heuristic: asymmetric iterated local search
# ----------------------------------------------------------------------------------------------

@njit(cache=True)
def _neighbour_lists(c, k):
    """``out_nb[i]``: the k cheapest heads j of edges i->j; ``in_nb[j]``: the k cheapest tails."""
    n = c.shape[0]
    out_nb = np.empty((n, k), np.int64)
    in_nb = np.empty((n, k), np.int64)
    row = np.empty(n)
    for i in range(n):
        for j in range(n):
            row[j] = c[i, j]
        row[i] = np.inf
        idx = np.argsort(row, kind="mergesort")
        out_nb[i, :] = idx[:k]
        for j in range(n):
            row[j] = c[j, i]
        row[i] = np.inf
        idx = np.argsort(row, kind="mergesort")
        in_nb[i, :] = idx[:k]
    return out_nb, in_nb


@njit(cache=True)
def _greedy_edge_tour(c):
    """Greedy matching construction: cheapest edges first, no node with two outs/ins, no subtour."""
    n = c.shape[0]
    flat = np.empty(n * n)
    for i in range(n):
        for j in range(n):
            flat[i * n + j] = np.inf if i == j else c[i, j]
    idx = np.argsort(flat, kind="mergesort")
    succ = np.full(n, -1, np.int64)
    has_in = np.zeros(n, np.bool_)
    # fragment bookkeeping: tail_of[head] / head_of[tail] of each path fragment
    frag_tail = np.arange(n)  # for a fragment head h: its tail
    frag_head = np.arange(n)  # for a fragment tail t: its head
    added = 0
    for e in idx:
        if added == n - 1:
            break
        i = e // n
        j = e % n
        if i == j or succ[i] >= 0 or has_in[j]:
            continue
        # i must be a fragment tail and j a fragment head; reject closing a cycle
        h = frag_head[i]
        if h == j:
            continue
        t = frag_tail[j]
        succ[i] = j
        has_in[j] = True
        frag_tail[h] = t
        frag_head[t] = h
        added += 1
    # close: the unique node without successor links to the unique node without predecessor
    tail = 0
    head = 0
    for v in range(n):
        if succ[v] < 0:
            tail = v
        if not has_in[v]:
            head = v
    succ[tail] = head
    tour = np.empty(n, np.int64)
    v = 0
    for p in range(n):
        tour[p] = v
        v = succ[v]
    return tour


@njit(cache=True)
def _nearest_neighbour_tour(c, first):
    n = c.shape[0]
    used = np.zeros(n, np.bool_)
    tour = np.empty(n, np.int64)
    v = first
    for p in range(n):
        tour[p] = v
        used[v] = True
        best = np.inf
        nxt = -1
        for j in range(n):
            if not used[j] and c[v, j] < best:
                best = c[v, j]
                nxt = j
        if nxt < 0:  # every remaining edge is +inf-free by construction; keep the first unused
            for j in range(n):
                if not used[j]:
                    nxt = j
                    break
        v = nxt
    return tour


@njit(cache=True)
def _tour_cost_nb(c, tour):
    n = tour.shape[0]
    s = 0.0
    for p in range(n):
        s += c[tour[p], tour[(p + 1) % n]]
    return s


@njit(cache=True)
def _rebuild(c, tour, pos, fwd, bwd):
    """Positions and prefix sums: fwd[p] = sum of edges t0->t1..t(p-1)->tp, bwd the reversed edges."""
    n = tour.shape[0]
    fwd[0] = 0.0
    bwd[0] = 0.0
    for p in range(n):
        pos[tour[p]] = p
    for p in range(n):
        a = tour[p]
        b = tour[(p + 1) % n]
        fwd[p + 1] = fwd[p] + c[a, b]
        bwd[p + 1] = bwd[p] + c[b, a]


@njit(cache=True)
def _chain(pref, p, q, n):
    """Sum of per-edge values along positions p -> p+1 -> ... -> q (cyclic)."""
    if p <= q:
        return pref[q] - pref[p]
    return pref[n] - pref[p] + pref[q]


@njit(cache=True)
def _push(queue, inq, head_tail, v):
    n = inq.shape[0]
    if not inq[v]:
        inq[v] = True
        queue[head_tail[1] % n] = v
        head_tail[1] += 1


@njit(cache=True)
def _apply_reverse(tour, buf, i, oj, n):
    """Reverse the tour positions i+1 .. i+oj (cyclic)."""
    for t in range(oj):
        buf[t] = tour[(i + 1 + t) % n]
    for t in range(oj):
        tour[(i + 1 + t) % n] = buf[oj - 1 - t]


@njit(cache=True)
def _apply_exchange(tour, buf, i, oj, ok, rev_second, n):
    """Positions i+1..i+oj (S1) and i+oj+1..i+ok (S2) become S2, S1 (S1 reversed if asked)."""
    t = 0
    for o in range(oj + 1, ok + 1):
        buf[t] = tour[(i + o) % n]
        t += 1
    if rev_second:
        for o in range(oj, 0, -1):
            buf[t] = tour[(i + o) % n]
            t += 1
    else:
        for o in range(1, oj + 1):
            buf[t] = tour[(i + o) % n]
            t += 1
    for o in range(ok):
        tour[(i + 1 + o) % n] = buf[o]


@njit(cache=True)
def _local_search(c, tour, pos, fwd, bwd, out_nb, in_nb, queue, inq, head_tail, buf, eps):
    """Descent with don't-look bits over asym 2-opt, or-3opt and Or-opt; returns tour cost."""
    n = tour.shape[0]
    k_nb = out_nb.shape[1]
    _rebuild(c, tour, pos, fwd, bwd)
    while head_tail[0] < head_tail[1]:
        a = queue[head_tail[0] % n]
        head_tail[0] += 1
        inq[a] = False
        i = pos[a]
        b = tour[(i + 1) % n]
        cab = c[a, b]
        best = eps
        kind = 0  # 1: 2-opt, 2: or-3opt / Or-opt forward, 3: Or-opt reversed (via exchange)
        bi = 0
        bj = 0
        bk = 0
        # --- asymmetric 2-opt, a = t_i, new edge a -> cc = t_j, reverse b..cc, then b -> d
        for q in range(k_nb):
            cc = out_nb[a, q]
            g1 = cab - c[a, cc]
            if g1 <= 0.0:
                break
            j = pos[cc]
            oj = (j - i) % n
            if oj < 2:
                continue
            d = tour[(j + 1) % n]
            delta = (c[a, cc] + c[b, d] - cab - c[cc, d]
                     + _chain(bwd, (i + 1) % n, j, n) - _chain(fwd, (i + 1) % n, j, n))
            if -delta > best:
                best = -delta
                kind = 1
                bi = i
                bj = oj
        # --- asymmetric 2-opt seen from the other new edge: a = t_j+1, new edge bb -> a with
        # bb = t_i+1, reverse bb..t_j, then t_i -> t_j
        pa0 = tour[(i - 1) % n]
        for q in range(k_nb):
            bb = in_nb[a, q]
            g1 = c[pa0, a] - c[bb, a]
            if g1 <= 0.0:
                break
            ib = (pos[bb] - 1) % n  # position of t_i
            oj = (i - 1 - ib) % n   # offset of t_j = pred(a) from t_i
            if oj < 2 or oj >= n - 1:
                continue
            ti = tour[ib]
            delta = (c[ti, pa0] + c[bb, a] - c[ti, bb] - c[pa0, a]
                     + _chain(bwd, (ib + 1) % n, (i - 1) % n, n) - _chain(fwd, (ib + 1) % n, (i - 1) % n, n))
            if -delta > best:
                best = -delta
                kind = 1
                bi = ib
                bj = oj
        # --- or-3opt: a=t_i, b=t_i+1; new a -> d (d = t_j+1, cc = t_j), e -> b (e = t_k), cc -> f
        for q in range(k_nb):
            d = out_nb[a, q]
            g1 = cab - c[a, d]
            if g1 <= 0.0:
                break
            jd = pos[d]
            oj = (jd - 1 - i) % n  # offset of cc = pred(d)
            if oj < 1 or oj >= n - 1:
                continue
            cc = tour[(jd - 1) % n]
            ccd = c[cc, d]
            for r in range(k_nb):
                e = in_nb[b, r]
                g2 = g1 + ccd - c[e, b]
                if g2 <= 0.0:
                    break
                ok = (pos[e] - i) % n
                if ok <= oj or ok >= n:
                    continue
                f = tour[(pos[e] + 1) % n]
                gain = g2 + c[e, f] - c[cc, f]
                if gain > best:
                    best = gain
                    kind = 2
                    bi = i
                    bj = oj
                    bk = ok
        # --- Or-opt: segment s1..sL starting at a, inserted between p and p+ (forward / reversed)
        pa = tour[(i - 1) % n]
        for L in range(1, 4):
            if L > n - 3:
                break
            sL = tour[(i + L - 1) % n]
            nx = tour[(i + L) % n]
            internal_f = _chain(fwd, i, (i + L - 1) % n, n) if L > 1 else 0.0
            internal_b = _chain(bwd, i, (i + L - 1) % n, n) if L > 1 else 0.0
            removed = c[pa, a] + c[sL, nx] - c[pa, nx]
            for orient in range(2):
                head = a if orient == 0 else sL  # first node of the inserted piece
                for q in range(k_nb):
                    p = in_nb[head, q]
                    if removed - c[p, head] <= 0.0:
                        break
                    op = (pos[p] - (i - 1)) % n  # offset of p after pa
                    if op <= L or op >= n:  # p inside the segment or p == pa
                        continue
                    pq = tour[(pos[p] + 1) % n]
                    if orient == 0:
                        added = c[p, a] + c[sL, pq] - c[p, pq]
                    else:
                        added = c[p, sL] + c[a, pq] - c[p, pq] + internal_b - internal_f
                    gain = removed - added
                    if gain > best:
                        best = gain
                        kind = 2 if orient == 0 else 3
                        bi = (i - 1) % n
                        bj = L
                        bk = op
        if kind == 0:
            continue
        # push the endpoints of every edge touched, then apply
        if kind == 1:
            j = (bi + bj) % n
            touched = (tour[bi], tour[(bi + 1) % n], tour[j], tour[(j + 1) % n], a, a, a)
            _apply_reverse(tour, buf, bi, bj, n)
        else:
            touched = (tour[bi], tour[(bi + 1) % n], tour[(bi + bj) % n], tour[(bi + bj + 1) % n],
                       tour[(bi + bk) % n], tour[(bi + bk + 1) % n], a)
            # exchange expects S1 = i+1..i+oj, S2 = i+oj+1..i+ok -> S2 S1
            # kind 3 (Or-opt reversed): the segment S1 goes behind S2, reversed
            _apply_exchange(tour, buf, bi, bj, bk, kind == 3, n)
        _rebuild(c, tour, pos, fwd, bwd)
        for v in touched:
            _push(queue, inq, head_tail, v)
    return fwd[n]


@njit(cache=True)
def _ils(c, init, n_kicks, seed, max_seg, k_nb, use_nb_kick=True):
    """Local search from ``init`` then ``n_kicks`` segment-exchange kicks; returns the best tour."""
    np.random.seed(seed)
    n = c.shape[0]
    k_nb = min(n - 1, k_nb)
    out_nb, in_nb = _neighbour_lists(c, k_nb)
    tour = init.copy()
    pos = np.empty(n, np.int64)
    fwd = np.empty(n + 1)
    bwd = np.empty(n + 1)
    queue = np.empty(n, np.int64)
    inq = np.zeros(n, np.bool_)
    head_tail = np.zeros(2, np.int64)
    buf = np.empty(n, np.int64)
    scale = 0.0
    for i in range(n):
        for j in range(n):
            if abs(c[i, j]) > scale:
                scale = abs(c[i, j])
    eps = 1e-12 * (scale + 1.0)
    for v in range(n):
        _push(queue, inq, head_tail, tour[v])
    best_cost = _local_search(c, tour, pos, fwd, bwd, out_nb, in_nb, queue, inq, head_tail, buf, eps)
    best = tour.copy()
    if n < 8:
        return best, best_cost
    for _ in range(n_kicks):
        # double bridge (segment exchange S1 = i+1..i+l1, S2 = i+l1+1..i+l2 -> S2 S1).  Prefer
        # one whose new edges a -> d and e -> b join neighbour-list pairs: a local kick is
        # far more often repaired into an improvement than a random one
        i = np.random.randint(0, n)
        l1 = 0
        l2 = 0
        if use_nb_kick:
            a = tour[i]
            b = tour[(i + 1) % n]
            d = out_nb[a, np.random.randint(0, k_nb)]
            e = in_nb[b, np.random.randint(0, k_nb)]
            l1 = (pos[d] - 1 - i) % n
            l2 = (pos[e] - i) % n
            if not (1 <= l1 < l2 <= n - 1):
                l1 = 0
        if l1 == 0:
            lim = min(max_seg, (n - 2) // 2)
            l1 = np.random.randint(1, lim + 1)
            l2 = l1 + np.random.randint(1, lim + 1)
        touched = (tour[i], tour[(i + 1) % n], tour[(i + l1) % n], tour[(i + l1 + 1) % n],
                   tour[(i + l2) % n], tour[(i + l2 + 1) % n])
        _apply_exchange(tour, buf, i, l1, l2, False, n)
        for v in touched:
            _push(queue, inq, head_tail, v)
        cost = _local_search(c, tour, pos, fwd, bwd, out_nb, in_nb, queue, inq, head_tail, buf, eps)
        if cost <= best_cost + eps:
            if cost < best_cost - eps:
                best_cost = cost
            best[:] = tour
        else:
            tour[:] = best
            for p in range(n):  # the next kick reads positions
                pos[tour[p]] = p
    return best, _tour_cost_nb(c, best)


def _heuristic_tour(c: np.ndarray, seed: int, restarts: int, kicks: int | None) -> np.ndarray:
    """Best of ``restarts`` seeded ILS runs on the (finite) tour matrix ``c``."""
    n = c.shape[0]
    if n <= 3:
        return _held_karp(c, 0, -1, True)
    n_kicks = int(kicks) if kicks is not None else 20 * n
    rng = np.random.default_rng(seed)
    best = None
    best_cost = math.inf
    for r in range(max(1, restarts)):
        if r == 0:
            init = _greedy_edge_tour(c)
        else:
            init = _nearest_neighbour_tour(c, int(rng.integers(n)))
        tour, cost = _ils(c, init, n_kicks, int(rng.integers(2**31 - 1)), MAX_KICK_SEGMENT, NEIGHBOURS_K)
        if best is None or cost < best_cost - 1e-12 * abs(best_cost):
            best, best_cost = tour, cost
    return best


# ----------------------------------------------------------------------------------------------
# Jonker-Volgenant transform
# ----------------------------------------------------------------------------------------------

def atsp_to_stsp(cost: np.ndarray) -> np.ndarray:
    """Jonker-Volgenant transform of an ATSP into a symmetric TSP on 2n nodes.

    Node ``i`` (``< n``) is the "in" copy of city ``i``, node ``n + i`` its "out" copy.
    ``w(i, n+i) = 0`` (the tie), ``w(n+i, j) = w(j, n+i) = cost[i, j] + M`` and every
    in-in / out-out pair costs ``3 M``.  With ``M`` larger than the span of any ATSP tour,
    every optimal symmetric tour alternates ties and cross edges, and reading it in the
    direction ``i -> n+i`` gives an optimal ATSP tour of cost ``sym_cost - n M``.

    Parameters
    ----------
    cost : (n, n) float64, finite off the diagonal.

    Returns
    -------
    (2n, 2n) float64 symmetric matrix.
    """
    c = _check_cost(cost)
    n = c.shape[0]
    c = c.copy()
    np.fill_diagonal(c, 0.0)
    if not np.isfinite(c).all():
        raise ConfigError("atsp_to_stsp needs finite costs (replace +inf by a penalty first)")
    span = float(np.abs(c).max()) if n > 1 else 1.0
    big_m = 2.0 * n * (span + 1.0)
    w = np.full((2 * n, 2 * n), 3.0 * big_m)
    cross = c + big_m
    np.fill_diagonal(cross, 3.0 * big_m)
    w[n:, :n] = cross          # out_i -> in_j  = edge i -> j
    w[:n, n:] = cross.T
    w[np.arange(n), n + np.arange(n)] = 0.0
    w[n + np.arange(n), np.arange(n)] = 0.0
    np.fill_diagonal(w, 0.0)
    return w


def stsp_tour_to_atsp(tour_2n: np.ndarray, n: int) -> np.ndarray:
    """ATSP order of the cities encoded by a JV symmetric tour (see :func:`atsp_to_stsp`).

    Raises
    ------
    ConfigError
        If the tour does not alternate tied in/out copies (then it is not the image of an
        ATSP tour).
    """
    t = np.asarray(tour_2n, dtype=np.int64)
    if t.shape != (2 * n,) or np.unique(t).size != 2 * n:
        raise ConfigError(f"a JV tour must be a permutation of 2n = {2 * n} nodes")
    t = _rotate_to(t, 0)
    if t[1] != n:  # read in the direction in_0 -> out_0
        t = np.concatenate([t[:1], t[1:][::-1]])
    ins = t[0::2]
    outs = t[1::2]
    if not (np.all(ins < n) and np.array_equal(outs, ins + n)):
        raise ConfigError("JV tour is not alternating tied in/out copies")
    return ins.astype(np.int64)


# ----------------------------------------------------------------------------------------------
# LKH via elkai
# ----------------------------------------------------------------------------------------------

def _lkh_tour(c: np.ndarray, runs: int) -> np.ndarray:
    try:
        import elkai
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        raise ConfigError("backend 'lkh' needs the optional 'elkai' package (pip install fleetscan[lkh])") from exc
    n = c.shape[0]
    if n <= 3:
        return _held_karp(c, 0, -1, True)
    lo = float(c.min())
    shifted = c - lo  # LKH wants non-negative integers
    top = float(shifted.max())
    # LKH truncates costs to int and adds its own big-M for the ATSP transform: keep the
    # largest scaled cost at 1e6 (relative rounding error <= 5e-7 of the largest edge)
    scale = 1e6 / top if top > 0 else 1.0
    ints = np.rint(shifted * scale).astype(np.int64)
    np.fill_diagonal(ints, 0)
    tour = elkai.DistanceMatrix(ints.tolist()).solve_tsp(runs=runs)
    tour = np.asarray(tour[:n], dtype=np.int64)
    return _rotate_to(tour, 0)


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------

def _solve_tour_matrix(t: np.ndarray, backend: str, seed: int, exact_max_n: int,
                       restarts: int, kicks: int | None) -> np.ndarray:
    n = t.shape[0]
    if backend == "auto":
        backend = "exact" if n <= exact_max_n else "heuristic"
    if backend == "exact":
        if n > EXACT_LIMIT_N:
            raise ConfigError(f"exact backend is limited to n <= {EXACT_LIMIT_N}, got n = {n}")
        return _held_karp(t, 0, -1, True)
    if backend == "heuristic":
        return _heuristic_tour(t, seed, restarts, kicks)
    if backend == "jv":
        w = atsp_to_stsp(t)
        init = _greedy_edge_tour(t)
        init2 = np.empty(2 * n, np.int64)
        init2[0::2] = init
        init2[1::2] = init + n
        tour2, _ = _ils(w, init2, int(kicks) if kicks is not None else 20 * n, int(seed),
                        MAX_KICK_SEGMENT, NEIGHBOURS_K)
        return stsp_tour_to_atsp(tour2, n)
    if backend == "lkh":
        return _lkh_tour(t, runs=max(1, restarts))
    raise ConfigError(f"unknown TSP backend {backend!r}; expected one of {BACKENDS}")


def _check_common(backend, seed, exact_max_n, restarts):
    if backend not in BACKENDS:
        raise ConfigError(f"unknown TSP backend {backend!r}; expected one of {BACKENDS}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
    if not 0 <= int(exact_max_n) <= EXACT_LIMIT_N:
        raise ConfigError(f"exact_max_n must be in [0, {EXACT_LIMIT_N}], got {exact_max_n}")
    if int(restarts) < 1:
        raise ConfigError(f"restarts must be >= 1, got {restarts}")


def solve_atsp_tour(cost: np.ndarray, *, backend: str = "auto", seed: int = 0, exact_max_n: int = AUTO_EXACT_MAX_N,
                    restarts: int = 2, kicks: int | None = None) -> tuple[np.ndarray, float]:
    """Shortest (or short, for the heuristics) directed Hamiltonian cycle.

    Parameters
    ----------
    cost : (n, n) float64
        ``cost[i, j]`` = cost of edge ``i -> j``; +inf = no edge; diagonal ignored.
    backend : {'auto', 'exact', 'heuristic', 'jv', 'lkh'}
    seed : int
        Seeds the heuristic's restarts and kicks (results are deterministic per seed).
    exact_max_n : int
        ``'auto'`` uses the exact DP up to this size.
    restarts : int
        Heuristic restarts (for ``'lkh'``: LKH runs).
    kicks : int or None
        ILS kicks per restart; default ``20 n``.

    Returns
    -------
    order : (n,) int64
        Visiting order, starting at node 0.
    cost : float
        Cost of the closed tour on ``cost`` (inf if it needs a missing edge).
    """
    c = _check_cost(cost)
    _check_common(backend, seed, exact_max_n, restarts)
    n = c.shape[0]
    if n == 1:
        return np.zeros(1, np.int64), 0.0
    t, _ = _penalised(c)
    order = _solve_tour_matrix(t, backend, int(seed), int(exact_max_n), int(restarts), kicks)
    order = _rotate_to(np.asarray(order, np.int64), 0)
    return order, tour_cost(np.where(np.eye(n, dtype=bool), 0.0, c), order)


def solve_atsp_path(cost: np.ndarray, start: int, end: int | None = None, *, backend: str = "auto",
                    seed: int = 0, exact_max_n: int = AUTO_EXACT_MAX_N, restarts: int = 2,
                    kicks: int | None = None) -> tuple[np.ndarray, float]:
    """Shortest open directed Hamiltonian path from ``start`` (to ``end`` if given).

    Parameters
    ----------
    cost : (n, n) float64
        Edge costs ``i -> j``; +inf = no edge; diagonal ignored.
    start : int
        First node.
    end : int or None
        Last node; ``None`` = free end.
    backend, seed, exact_max_n, restarts, kicks
        As in :func:`solve_atsp_tour`.

    Returns
    -------
    order : (n,) int64
        ``order[0] == start`` (and ``order[-1] == end`` when given).
    cost : float
        Sum of the ``n - 1`` edge costs (inf if no path avoids missing edges).
    """
    c = _check_cost(cost)
    _check_common(backend, seed, exact_max_n, restarts)
    n = c.shape[0]
    start = _check_node(start, n, "start")
    e = -1
    if end is not None:
        e = _check_node(end, n, "end")
        if e == start and n > 1:
            raise ConfigError("end must differ from start for an open path with n > 1")
    if n == 1:
        return np.array([start], np.int64), 0.0
    p, penalty = _penalised(c)
    if backend == "exact" or (backend == "auto" and n <= exact_max_n):
        if n > EXACT_LIMIT_N:
            raise ConfigError(f"exact backend is limited to n <= {EXACT_LIMIT_N}, got n = {n}")
        order = _held_karp(p, start, e, False)
    else:
        t = _path_as_tour(p, start, e, penalty)
        order = _solve_tour_matrix(t, backend, int(seed), int(exact_max_n), int(restarts), kicks)
        order = _rotate_to(np.asarray(order, np.int64), start)
    return order, path_cost(c, order)


def _max_atsp_cost(utility, allowed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked ``(f, allowed, cost)`` of a maxATSP: ``cost = C - f`` on allowed edges, +inf elsewhere."""
    f = np.asarray(utility, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] != f.shape[1] or f.shape[0] < 1:
        raise ConfigError(f"utility must be a square (n, n) matrix, got shape {f.shape}")
    n = f.shape[0]
    off = ~np.eye(n, dtype=bool)
    if not np.isfinite(f[off]).all():
        raise ConfigError("utility must be finite off the diagonal (mark missing edges with `allowed`)")
    if allowed is None:
        ok = np.ones((n, n), dtype=bool)
    else:
        ok = np.asarray(allowed, dtype=bool)
        if ok.shape != (n, n):
            raise ConfigError(f"allowed must have shape {(n, n)}, got {ok.shape}")
    fmax = float(f[off].max()) if n > 1 else 0.0
    big_c = abs(fmax) + 1.0
    cost = np.where(ok, big_c - f, np.inf)
    np.fill_diagonal(cost, 0.0)
    return f, ok, cost


def solve_max_atsp_path(utility: np.ndarray, start: int, end: int | None = None, *,
                        allowed: np.ndarray | None = None, backend: str = "auto", seed: int = 0,
                        exact_max_n: int = AUTO_EXACT_MAX_N, restarts: int = 2,
                        kicks: int | None = None) -> tuple[np.ndarray, float]:
    """Maximum-utility directed Hamiltonian path from ``start`` (maxATSP of paper Sect. VI-A).

    The LP of Sect. VI-A (one edge out of ``q0``, one edge into every other node, at most
    one out of each, subtour elimination) describes exactly the Hamiltonian paths starting
    at ``q0``.  It is solved as a min-cost path with ``cost = C - utility`` and
    ``C > max utility``: every Hamiltonian path has the same number of edges ``n - 1``,
    so ``cost(path) = (n - 1) C - utility(path)`` and argmin cost = argmax utility
    (``C > max f`` only keeps the costs positive).  Edges not ``allowed`` get cost +inf,
    i.e. they are used only when no Hamiltonian path avoids them.

    Parameters
    ----------
    utility : (n, n) float64
        ``utility[u, v]`` = utility ``f_uv`` of edge ``u -> v`` (finite; diagonal ignored).
    start : int
        The start node ``q0``.
    end : int or None
        Optional fixed last node.
    allowed : (n, n) bool or None
        Usable edges (default: all).
    backend, seed, exact_max_n, restarts, kicks
        As in :func:`solve_atsp_tour`.

    Returns
    -------
    order : (n,) int64
        Node order, ``order[0] == start``.
    total_utility : float
        Sum of the utilities of the ``n - 1`` edges; ``-inf`` if every Hamiltonian path
        from ``start`` needs an edge that is not allowed.
    """
    f, ok, cost = _max_atsp_cost(utility, allowed)
    n = f.shape[0]
    order, _ = solve_atsp_path(cost, start, end, backend=backend, seed=seed, exact_max_n=exact_max_n,
                               restarts=restarts, kicks=kicks)
    if n > 1 and not ok[order[:-1], order[1:]].all():
        return order, -math.inf
    return order, path_cost(f, order)


def polish_max_atsp_path(utility: np.ndarray, order: np.ndarray, *, allowed: np.ndarray | None = None,
                         kicks: int = 0, seed: int = 0) -> tuple[np.ndarray, float]:
    """Improve a given maxATSP path by the heuristic's local search (warm start, free end).

    The cheap counterpart of :func:`solve_max_atsp_path` for a path that is already good
    (e.g. a previous optimum with one node inserted): no construction and no restarts,
    one descent over asymmetric 2-opt / or-3opt / Or-opt from ``order``, then ``kicks``
    ILS kicks.  The local search only accepts improvements, so the result is never worse
    than ``order`` (ties keep ``order``).

    Parameters
    ----------
    utility : (n, n) float64
        Edge utilities ``f_uv`` (finite; diagonal ignored).
    order : (n,) int
        Initial Hamiltonian path, a permutation of ``0 .. n-1``; ``order[0]`` is the start
        and stays first.
    allowed : (n, n) bool or None
        Usable edges (default: all).
    kicks : int
        ILS kicks after the first descent (0 = descent only).
    seed : int
        Seeds the kicks (deterministic per seed).

    Returns
    -------
    order : (n,) int64
        Improved path, same start.
    total_utility : float
        Its utility; ``-inf`` if it still needs an edge that is not allowed.
    """
    f, ok, cost = _max_atsp_cost(utility, allowed)
    n = f.shape[0]
    init = np.asarray(order)
    if init.shape != (n,) or not np.issubdtype(init.dtype, np.integer) \
            or not np.array_equal(np.sort(init), np.arange(n)):
        raise ConfigError(f"order must be a permutation of 0 .. {n - 1}, got {init!r}")
    init = init.astype(np.int64)
    if isinstance(kicks, (bool, np.bool_)) or not isinstance(kicks, (int, np.integer)) or kicks < 0:
        raise ConfigError(f"kicks must be an int >= 0, got {kicks!r}")
    _check_common("heuristic", seed, 0, 1)

    def value(o):
        if n > 1 and not ok[o[:-1], o[1:]].all():
            return -math.inf
        return path_cost(f, o)

    base = value(init)
    if n <= 3:
        best, util = solve_max_atsp_path(f, int(init[0]), allowed=ok, backend="exact")
        return (best, util) if util > base else (init, base)
    start = int(init[0])
    p, penalty = _penalised(cost)
    t = _path_as_tour(p, start, -1, penalty)
    tour, _ = _ils(t, init, int(kicks), int(seed), MAX_KICK_SEGMENT, NEIGHBOURS_K)
    out = _rotate_to(np.asarray(tour, np.int64), start)
    util = value(out)
    # the descent works on C - f with a penalty: equal cost can still differ by rounding in f
    return (out, util) if util > base else (init, base)
