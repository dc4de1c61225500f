"""Time and optimality gap of the ATSP backends of ``fleetscan.agent.planning.tsp``.

Instances: ``n`` random points in a 100 m square; ``cost[i, j] = |p_i - p_j| (1 + 0.3 u_ij)``
with ``u_ij ~ U(0, 1)`` drawn independently per direction ("Euclidean-ish", asymmetric).
The problem solved is the one the planner solves: the open Hamiltonian path from node 0
with a free end.  The gap of a backend is measured against the best path any backend
found on that instance; times are the median wall time per solve (after a warm-up
solve that pays numba compilation).

A second table measures what TSGA's ``marginal_tsp='insertion'`` does per candidate: a
maxATSP path on ``n - 1`` nodes (the solver's), the last node added by cheapest insertion,
then :func:`~fleetscan.agent.planning.tsp.polish_max_atsp_path` (one descent, or with kicks),
against the full :func:`~fleetscan.agent.planning.tsp.solve_max_atsp_path` on all ``n``
nodes: time and utility gap to the better of the two.  Utilities ``f = exp(-cost / 30)``.

Run::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_tsp.py [--sizes 20 50 100 200] [--instances 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fleetscan.agent.planning import tsp


def instance(n: int, rng: np.random.Generator) -> np.ndarray:
    pts = rng.random((n, 2)) * 100.0
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    return d * (1.0 + 0.3 * rng.random((n, n)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 100, 200])
    ap.add_argument("--instances", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    backends: list[tuple[str, dict]] = [
        ("heuristic", {"backend": "heuristic"}),
        ("heuristic r1", {"backend": "heuristic", "restarts": 1}),
        ("heuristic r1 k0", {"backend": "heuristic", "restarts": 1, "kicks": 0}),
        ("jv", {"backend": "jv", "restarts": 1}),
        ("exact", {"backend": "exact"}),
    ]
    if tsp.lkh_available():
        backends.append(("lkh (elkai) runs=1", {"backend": "lkh", "restarts": 1}))
        backends.append(("lkh (elkai) runs=10", {"backend": "lkh", "restarts": 10}))

    warm = instance(12, np.random.default_rng(1))
    for _, kw in backends:
        tsp.solve_atsp_path(warm, 0, **kw)

    rng = np.random.default_rng(args.seed)
    print(f"{'n':>4} {'backend':<22} {'median ms':>10} {'mean gap %':>11} {'max gap %':>10}")
    for n in args.sizes:
        costs: dict[str, list[float]] = {name: [] for name, _ in backends}
        times: dict[str, list[float]] = {name: [] for name, _ in backends}
        for _ in range(args.instances):
            c = instance(n, rng)
            for name, kw in backends:
                if kw["backend"] == "exact" and n > tsp.EXACT_LIMIT_N:
                    continue
                t0 = time.perf_counter()
                _, w = tsp.solve_atsp_path(c, 0, seed=int(rng.integers(1000)), **kw)
                times[name].append(time.perf_counter() - t0)
                costs[name].append(w)
        best = np.min([np.asarray(v) for v in costs.values() if v], axis=0)
        for name, _ in backends:
            if not costs[name]:
                continue
            gap = (np.asarray(costs[name]) / best - 1.0) * 100.0
            print(f"{n:>4} {name:<22} {np.median(times[name]) * 1e3:>10.1f} {gap.mean():>11.2f} {gap.max():>10.2f}")
    warm_table([n for n in args.sizes if n <= 100] or args.sizes[:1], args.instances, args.seed)


def cheapest_insertion(f: np.ndarray, order: np.ndarray, v: int) -> np.ndarray:
    """``v`` inserted into the free-end path ``order`` where the utility gain is largest."""
    gains = [f[order[i], v] + (f[v, order[i + 1]] - f[order[i], order[i + 1]] if i + 1 < order.size else 0.0)
             for i in range(order.size)]
    return np.insert(order, int(np.argmax(gains)) + 1, v)


def warm_table(sizes: list[int], instances: int, seed: int) -> None:
    rng = np.random.default_rng(seed + 1)
    variants = ("solve (full)", "insert only", "insert + polish", "insert + polish 2n kicks")
    print(f"\n{'n':>4} {'marginal evaluation':<26} {'median ms':>10} {'mean gap %':>11} {'max gap %':>10}")
    for n in sizes:
        times: dict[str, list[float]] = {k: [] for k in variants}
        utils: dict[str, list[float]] = {k: [] for k in variants}
        for _ in range(instances):
            f = np.exp(-instance(n, rng) / 30.0)
            base, _ = tsp.solve_max_atsp_path(f[:-1, :-1], 0, seed=1)
            for name in variants:
                t0 = time.perf_counter()
                if name == "solve (full)":
                    _, u = tsp.solve_max_atsp_path(f, 0, seed=1)
                else:
                    order = cheapest_insertion(f, base, n - 1)
                    if name == "insert only":
                        u = tsp.path_cost(f, order)
                    else:
                        _, u = tsp.polish_max_atsp_path(f, order, kicks=0 if name == "insert + polish" else 2 * n,
                                                        seed=1)
                times[name].append(time.perf_counter() - t0)
                utils[name].append(u)
        best = np.max([np.asarray(v) for v in utils.values()], axis=0)
        for name in variants:
            gap = (1.0 - np.asarray(utils[name]) / best) * 100.0
            print(f"{n:>4} {name:<26} {np.median(times[name]) * 1e3:>10.2f} {gap.mean():>11.3f} {gap.max():>10.3f}")


if __name__ == "__main__":
    main()
