"""ATSP solvers: exact DP vs brute force, heuristics vs exact, JV transform, maxATSP."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from fleetscan.agent.planning import tsp
from fleetscan.common.errors import ConfigError


def _euclidish(n: int, rng: np.random.Generator) -> np.ndarray:
    pts = rng.random((n, 2)) * 100.0
    return np.linalg.norm(pts[:, None] - pts[None], axis=-1) * (1.0 + 0.3 * rng.random((n, n)))


def _brute_path(c, start, end=None):
    n = len(c)
    best = np.inf
    for perm in itertools.permutations([v for v in range(n) if v != start]):
        if end is not None and perm[-1] != end:
            continue
        best = min(best, tsp.path_cost(c, np.array((start,) + perm)))
    return best


def _brute_tour(c):
    n = len(c)
    return min(tsp.tour_cost(c, np.array((0,) + p)) for p in itertools.permutations(range(1, n)))


def _is_perm(order, n):
    return order.dtype == np.int64 and np.array_equal(np.sort(order), np.arange(n))


matrices = st.integers(2, 8).flatmap(
    lambda n: st.tuples(st.just(n), st.integers(0, 2**32 - 1)))


@settings(max_examples=25, deadline=None)
@given(matrices)
def test_exact_matches_brute_force(nseed):
    n, seed = nseed
    rng = np.random.default_rng(seed)
    c = rng.random((n, n)) * 10.0
    start = int(rng.integers(n))
    order, w = tsp.solve_atsp_path(c, start, backend="exact")
    assert _is_perm(order, n) and order[0] == start
    assert w == pytest.approx(_brute_path(c, start), abs=1e-9)
    assert w == pytest.approx(tsp.path_cost(c, order), abs=1e-12)
    order, w = tsp.solve_atsp_tour(c, backend="exact")
    assert _is_perm(order, n) and order[0] == 0
    assert w == pytest.approx(_brute_tour(c), abs=1e-9)
    if n >= 3:
        end = (start + 1) % n
        order, w = tsp.solve_atsp_path(c, start, end, backend="exact")
        assert order[0] == start and order[-1] == end
        assert w == pytest.approx(_brute_path(c, start, end), abs=1e-9)


def test_heuristics_close_to_exact_n10_to_12():
    rng = np.random.default_rng(7)
    gaps = []
    for n in (10, 11, 12):
        for _ in range(8):
            c = _euclidish(n, rng)
            _, w_exact = tsp.solve_atsp_path(c, 0, backend="exact")
            order, w = tsp.solve_atsp_path(c, 0, backend="heuristic", seed=3)
            assert _is_perm(order, n) and order[0] == 0
            assert w == pytest.approx(tsp.path_cost(c, order))
            gaps.append(w / w_exact - 1.0)
    gaps = np.array(gaps)
    assert gaps.min() >= -1e-12
    assert gaps.max() < 0.03
    assert (gaps < 1e-9).mean() >= 0.8


def test_heuristic_fixed_end_and_tour():
    rng = np.random.default_rng(11)
    c = _euclidish(11, rng)
    order, w = tsp.solve_atsp_path(c, 2, 5, backend="heuristic")
    assert order[0] == 2 and order[-1] == 5 and _is_perm(order, 11)
    _, w_exact = tsp.solve_atsp_path(c, 2, 5, backend="exact")
    assert w_exact <= w < 1.05 * w_exact
    order, w = tsp.solve_atsp_tour(c, backend="heuristic")
    _, w_exact = tsp.solve_atsp_tour(c, backend="exact")
    assert w_exact <= w < 1.05 * w_exact


def test_heuristic_is_deterministic_per_seed():
    c = _euclidish(40, np.random.default_rng(2))
    a = tsp.solve_atsp_path(c, 0, backend="heuristic", seed=5)
    b = tsp.solve_atsp_path(c, 0, backend="heuristic", seed=5)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]


def test_heuristic_beats_nearest_neighbour_on_larger_instance():
    rng = np.random.default_rng(4)
    c = _euclidish(60, rng)
    order, w = tsp.solve_atsp_path(c, 0, backend="heuristic")
    assert _is_perm(order, 60)
    t = c.copy()
    t[:, 0] = 0.0
    nn = tsp._nearest_neighbour_tour(t, 0)
    assert w < tsp.path_cost(c, nn)


@pytest.mark.parametrize("n", [3, 4, 5])
def test_jv_transform_preserves_optimality(n):
    rng = np.random.default_rng(n)
    for _ in range(3):
        c = rng.random((n, n)) * 10.0
        np.fill_diagonal(c, 0.0)
        w = tsp.atsp_to_stsp(c)
        assert np.allclose(w, w.T)
        sym_order, sym_cost = tsp.solve_atsp_tour(w, backend="exact")
        order = tsp.stsp_tour_to_atsp(sym_order, n)
        _, best = tsp.solve_atsp_tour(c, backend="exact")
        assert tsp.tour_cost(c, order) == pytest.approx(best)
        # symmetric optimum = ATSP optimum + n M (ties cost 0, each cross edge c + M)
        big_m = w[n, 1] - c[0, 1]
        assert sym_cost == pytest.approx(best + n * big_m)


def test_jv_decode_rejects_non_alternating_tour():
    with pytest.raises(ConfigError):
        tsp.stsp_tour_to_atsp(np.array([0, 1, 3, 2]), 2)


def test_jv_backend_valid_path():
    c = _euclidish(30, np.random.default_rng(9))
    order, w = tsp.solve_atsp_path(c, 4, backend="jv")
    assert _is_perm(order, 30) and order[0] == 4 and np.isfinite(w)


@settings(max_examples=20, deadline=None)
@given(matrices)
def test_max_atsp_matches_brute_force(nseed):
    n, seed = nseed
    rng = np.random.default_rng(seed)
    f = rng.random((n, n)) * 3.0
    allowed = rng.random((n, n)) > 0.2
    order, util = tsp.solve_max_atsp_path(f, 0, allowed=allowed, backend="exact")
    assert order[0] == 0 and _is_perm(order, n)
    best = -np.inf
    for perm in itertools.permutations(range(1, n)):
        o = np.array((0,) + perm)
        if allowed[o[:-1], o[1:]].all():
            best = max(best, tsp.path_cost(f, o))
    if np.isfinite(best):
        assert util == pytest.approx(best, abs=1e-9)
    else:
        assert util == -np.inf


def test_max_atsp_heuristic_equals_exact_small():
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(10):
        f = np.exp(-_euclidish(11, rng) / 30.0)
        _, u_exact = tsp.solve_max_atsp_path(f, 0, backend="exact")
        _, u_heur = tsp.solve_max_atsp_path(f, 0, backend="heuristic")
        assert u_heur <= u_exact + 1e-9
        hits += u_heur >= u_exact - 1e-9
    assert hits >= 8


def test_inf_edges_avoided_when_possible_and_reported_otherwise():
    c = np.full((4, 4), np.inf)
    for a, b in [(0, 1), (1, 2), (2, 3)]:
        c[a, b] = 1.0
    for backend in ("exact", "heuristic"):
        order, w = tsp.solve_atsp_path(c, 0, backend=backend)
        assert order.tolist() == [0, 1, 2, 3] and w == 3.0
        _, w = tsp.solve_atsp_path(c, 3, backend=backend)
        assert w == np.inf


def test_lkh_backend_if_installed():
    if not tsp.lkh_available():
        pytest.skip("elkai not installed (optional extra 'lkh')")
    c = _euclidish(9, np.random.default_rng(1))
    order, w = tsp.solve_atsp_path(c, 0, backend="lkh")
    _, w_exact = tsp.solve_atsp_path(c, 0, backend="exact")
    assert order[0] == 0 and w == pytest.approx(w_exact, rel=1e-5)


def test_trivial_sizes():
    assert tsp.solve_atsp_path(np.zeros((1, 1)), 0)[0].tolist() == [0]
    order, w = tsp.solve_atsp_path(np.array([[0.0, 2.0], [1.0, 0.0]]), 1, backend="heuristic")
    assert order.tolist() == [1, 0] and w == 1.0


@pytest.mark.parametrize("bad", [
    dict(cost=np.zeros((2, 3)), start=0),
    dict(cost=np.array([[0.0, np.nan], [1.0, 0.0]]), start=0),
    dict(cost=np.zeros((3, 3)), start=3),
    dict(cost=np.zeros((3, 3)), start=0, end=0),
    dict(cost=np.zeros((3, 3)), start=0, backend="magic"),
    dict(cost=np.zeros((20, 20)), start=0, backend="exact"),
])
def test_bad_input_raises_config_error(bad):
    with pytest.raises(ConfigError):
        tsp.solve_atsp_path(**bad)


# --- polish_max_atsp_path (warm-started local search) -------------------------------------------

def test_polish_repairs_a_swapped_pair_on_a_line():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    f = np.exp(-np.abs(x[:, None] - x[None]))
    order, util = tsp.polish_max_atsp_path(f, np.array([0, 2, 1, 3, 4]))
    assert order.tolist() == [0, 1, 2, 3, 4]
    assert util == pytest.approx(4 * math.exp(-1.0))


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 14), st.integers(0, 2**32 - 1), st.integers(0, 30))
def test_polish_never_worse_keeps_start_and_is_deterministic(n, seed, kicks):
    rng = np.random.default_rng(seed)
    f = np.exp(-_euclidish(n, rng) / 40.0)
    init = np.r_[3 % n, rng.permutation([v for v in range(n) if v != 3 % n])].astype(np.int64)
    order, util = tsp.polish_max_atsp_path(f, init, kicks=kicks, seed=7)
    assert _is_perm(order, n) and order[0] == init[0]
    assert util == pytest.approx(tsp.path_cost(f, order), abs=1e-12)
    assert util >= tsp.path_cost(f, init) - 1e-12
    again, util2 = tsp.polish_max_atsp_path(f, init, kicks=kicks, seed=7)
    assert np.array_equal(order, again) and util2 == util
    if n <= 8:  # cannot beat the optimum
        _, best = tsp.solve_max_atsp_path(f, int(init[0]), backend="exact")
        assert util <= best + 1e-12


def test_polish_leaves_an_optimum_alone_and_repairs_a_missing_edge():
    rng = np.random.default_rng(3)
    f = np.exp(-_euclidish(8, rng) / 40.0)
    opt, best = tsp.solve_max_atsp_path(f, 0, backend="exact")
    order, util = tsp.polish_max_atsp_path(f, opt, kicks=20)
    assert util == pytest.approx(best, abs=1e-12)
    # only the chain 0 -> 1 -> 2 -> 3 -> 4 exists: the polish finds it from a path that needs missing edges
    allowed = np.zeros((5, 5), dtype=bool)
    for a, b in [(0, 1), (1, 2), (2, 3), (3, 4)]:
        allowed[a, b] = True
    f5 = np.ones((5, 5))
    order, util = tsp.polish_max_atsp_path(f5, np.array([0, 2, 1, 4, 3]), allowed=allowed)
    assert order.tolist() == [0, 1, 2, 3, 4] and util == 4.0
    _, util = tsp.polish_max_atsp_path(f5, np.array([0, 2, 1, 4, 3]), allowed=allowed.T)
    assert util == -math.inf  # no path from 0 at all


@pytest.mark.parametrize("bad", [
    dict(order=np.array([0, 1, 1, 2])),
    dict(order=np.array([0, 1, 2])),
    dict(order=np.array([0.0, 1.0, 2.0, 3.0])),
    dict(order=np.array([0, 1, 2, 3]), kicks=-1),
    dict(order=np.array([0, 1, 2, 3]), seed=-2),
    dict(order=np.array([0, 1, 2, 3]), allowed=np.ones((3, 3), bool)),
])
def test_polish_bad_input_raises_config_error(bad):
    with pytest.raises(ConfigError):
        tsp.polish_max_atsp_path(np.ones((4, 4)), **bad)
