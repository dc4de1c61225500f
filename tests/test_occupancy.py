"""Voxel states and the clearance transform against scipy's exact EDT."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy import ndimage

from fleetscan.agent.mapping.occupancy import EMPTY, OCCUPIED, UNKNOWN, MotionRule, clearance_m, voxel_states


def _scipy_clearance(tsdf, weight, w_th, voxel_m, unknown_is_obstacle=True, w_obs=None, phi_max=0.0):
    known = weight >= w_th
    surface = (weight >= (w_th if w_obs is None else w_obs)) & (tsdf <= phi_max)
    free = known & (tsdf > phi_max) if unknown_is_obstacle else ~surface
    padded = np.pad(free, 1, constant_values=False)
    return ndimage.distance_transform_edt(padded, sampling=voxel_m)[1:-1, 1:-1, 1:-1].astype(np.float32)


def test_states_by_weight_and_sign():
    tsdf = np.array([[[0.1, -0.1, 0.1, -0.1]]], np.float32)
    weight = np.array([[[0.5, 0.5, 0.1, 0.1]]], np.float32)
    assert voxel_states(tsdf, weight, 0.3).tolist() == [[[EMPTY, OCCUPIED, UNKNOWN, UNKNOWN]]]


def test_clearance_in_a_free_box_is_the_distance_to_its_walls():
    tsdf = np.full((9, 7, 5), 0.5, np.float32)
    weight = np.ones((9, 7, 5), np.float32)
    c = clearance_m(tsdf, weight, 0.3, 0.2)
    # centre voxel (4, 3, 2): nearest outside cell is 3 cells away along z
    assert np.isclose(c[4, 3, 2], 3 * 0.2)
    assert np.isclose(c[0, 0, 0], 0.2)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), shape=st.tuples(st.integers(1, 12), st.integers(1, 12), st.integers(1, 12)),
       unknown_is_obstacle=st.booleans())
def test_clearance_equals_scipy(seed, shape, unknown_is_obstacle):
    rng = np.random.default_rng(seed)
    tsdf = rng.uniform(-1, 1, shape).astype(np.float32)
    weight = rng.uniform(0, 1, shape).astype(np.float32)
    ours = clearance_m(tsdf, weight, 0.3, 0.25, unknown_is_obstacle)
    ref = _scipy_clearance(tsdf, weight, 0.3, 0.25, unknown_is_obstacle)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)
    # with faint evidence and a positive obstacle band (the motion-safety settings)
    ours = clearance_m(tsdf, weight, 0.3, 0.25, unknown_is_obstacle, MotionRule(0.05, 0.1))
    ref = _scipy_clearance(tsdf, weight, 0.3, 0.25, unknown_is_obstacle, w_obs=0.05, phi_max=0.1)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)


def _beam_between_voxel_layers(voxel_m=0.3, n=21):
    """A 0.2 m thick horizontal beam whose mid-plane lies half-way between two layers of voxel centres:
    phi (the distance to the beam's faces) is positive at every centre, the closest ones at +0.05 m."""
    z_c = (np.arange(n) + 0.5) * voxel_m
    z_beam = z_c[n // 2] + 0.5 * voxel_m
    phi = (np.abs(z_c - z_beam) - 0.1).astype(np.float32)
    tsdf = np.broadcast_to(np.minimum(phi, 3 * voxel_m), (n, n, n)).copy()
    weight = np.full((n, n, n), 5.0, np.float32)
    return tsdf, weight, z_beam


def test_a_beam_thinner_than_a_voxel_is_an_obstacle_with_the_phi_band():
    voxel = 0.3
    tsdf, weight, z_beam = _beam_between_voxel_layers(voxel)
    assert tsdf.min() > 0  # invisible to "obstacle = phi <= 0"
    k_above = tsdf.shape[2] // 2 + 1  # first centre layer above the beam mid-plane (0.15 m above it)
    plain = clearance_m(tsdf, weight, 0.3, voxel, unknown_is_obstacle=False, rule=MotionRule(0.01))
    banded = clearance_m(tsdf, weight, 0.3, voxel, unknown_is_obstacle=False,
                         rule=MotionRule(0.01, 0.5 * np.sqrt(3) * voxel))
    assert plain[10, 10, k_above] > 1.0  # the map's free space runs straight through the beam
    assert banded[10, 10, k_above] == 0.0
    # the centre 0.75 m above the mid-plane is 0.6 m from the band, not 1 m
    assert np.isclose(banded[10, 10, k_above + 2], 2 * voxel)
    # known-only planning sees the same band
    known = clearance_m(tsdf, weight, 0.3, voxel, rule=MotionRule(0.3, 0.5 * np.sqrt(3) * voxel))
    assert known[10, 10, k_above] == 0.0


def test_obstacle_check_sees_the_sub_voxel_beam_only_with_the_band():
    from fleetscan.agent.checks import obstacle_check
    from fleetscan.agent.mapping.grid import GridSpec

    voxel = 0.3
    tsdf, weight, z_beam = _beam_between_voxel_layers(voxel)
    spec = GridSpec((0.0, 0.0, 0.0), voxel, tsdf.shape)
    z_path = z_beam + 0.3  # the path runs 0.3 m above the beam's mid-plane, 0.2 m above its top
    path = np.array([[1.0, 3.0, z_path], [5.0, 3.0, z_path]])
    blocked, _ = obstacle_check(path, tsdf, weight, spec, 1.0, MotionRule(0.01))
    assert not blocked
    blocked, d = obstacle_check(path, tsdf, weight, spec, 1.0, MotionRule(0.01, 0.5 * np.sqrt(3) * voxel))
    assert blocked and d < 0.5


def test_faint_surface_is_an_obstacle_for_motion_through_unknown_space():
    """A surface seen once at grazing angles (phi < 0, weight far below W_th) must repel the planner
    that treats unknown space as free; by default (and for known-only planning) only known surface counts."""
    tsdf = np.full((11, 11, 11), 0.5, np.float32)
    weight = np.zeros((11, 11, 11), np.float32)  # all unknown
    tsdf[5, 5, 5], weight[5, 5, 5] = -0.1, 0.02  # faint surface evidence
    optimistic = clearance_m(tsdf, weight, 0.3, 0.2, unknown_is_obstacle=False)
    assert np.isclose(optimistic[5, 5, 6], 5 * 0.2)  # the faint voxel is ignored: only the grid border
    safe = clearance_m(tsdf, weight, 0.3, 0.2, unknown_is_obstacle=False, rule=MotionRule(0.01))
    assert safe[5, 5, 5] == 0.0
    assert np.isclose(safe[5, 5, 6], 0.2)
    # the obstacle weight never exceeds W_th: known surface is always an obstacle
    weight[5, 5, 5] = 0.5
    capped = clearance_m(tsdf, weight, 0.3, 0.2, unknown_is_obstacle=False, rule=MotionRule(0.9))
    assert capped[5, 5, 5] == 0.0
    # known-only planning is unchanged (the faint voxel is unknown, already an obstacle)
    weight[5, 5, 5] = 0.02
    np.testing.assert_array_equal(clearance_m(tsdf, weight, 0.3, 0.2, rule=MotionRule(0.01)),
                                  clearance_m(tsdf, weight, 0.3, 0.2))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), unknown_is_obstacle=st.booleans(), block=st.sampled_from([2, 4, 8]))
def test_incremental_clearance_equals_the_full_capped_transform(seed, unknown_is_obstacle, block):
    """After any sequence of local map changes the cache holds min(clearance_m, cap) exactly."""
    from fleetscan.agent.mapping.occupancy import IncrementalClearance, free_cells

    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(6, 30, 3))
    tsdf = rng.uniform(-0.2, 0.9, shape).astype(np.float32)
    tsdf[rng.random(shape) < 0.85] = 0.9
    weight = np.where(rng.random(shape) < 0.6, rng.uniform(0, 3, shape), 0).astype(np.float32)
    voxel, cap = 0.25, float(rng.uniform(0.3, 1.5))
    cache = IncrementalClearance(cap, block=block)
    kw = dict(unknown_is_obstacle=unknown_is_obstacle, rule=MotionRule(0.05, 0.05))
    for step in range(4):
        got = cache.compute(free_cells(tsdf, weight, 0.3, **kw), voxel, key="box")
        ref = np.minimum(clearance_m(tsdf, weight, 0.3, voxel, **kw), np.float32(cap))
        np.testing.assert_array_equal(got, ref)
        if step:
            assert cache.last_recomputed <= cache.last_size * 27  # windows, never unbounded
        # a local change: a small box of new surface or newly observed free space
        lo = rng.integers(0, np.asarray(shape) - 1)
        hi = np.minimum(lo + rng.integers(1, 5, 3), shape)
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        if rng.random() < 0.5:
            tsdf[sl], weight[sl] = -0.1, 1.0
        else:
            tsdf[sl], weight[sl] = 0.9, 1.0
    # a new key starts again (full transform)
    cache.compute(free_cells(tsdf, weight, 0.3, **kw), voxel, key="other")
    assert cache.last_recomputed == cache.last_size


def test_incremental_clearance_recomputes_only_near_the_change():
    from fleetscan.agent.mapping.occupancy import IncrementalClearance, free_cells

    n = 64
    tsdf = np.full((n, n, n), 0.9, np.float32)
    weight = np.ones((n, n, n), np.float32)
    cache = IncrementalClearance(1.0, block=8)
    cache.compute(free_cells(tsdf, weight, 0.3), 0.25, key=0)
    tsdf[30, 30, 30] = -0.1
    got = cache.compute(free_cells(tsdf, weight, 0.3), 0.25, key=0)
    assert got[30, 30, 30] == 0 and np.isclose(got[30, 30, 32], 0.5)
    assert cache.last_recomputed < 0.2 * n ** 3
    cache.compute(free_cells(tsdf, weight, 0.3), 0.25, key=0)
    assert cache.last_recomputed == 0  # nothing changed
