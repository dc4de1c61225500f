"""Voxel states and the clearance transform against scipy's exact EDT."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy import ndimage

from fleetscan.agent.mapping.occupancy import EMPTY, OCCUPIED, UNKNOWN, clearance_m, voxel_states


def _scipy_clearance(tsdf, weight, w_th, voxel_m, unknown_is_obstacle=True):
    known = weight >= w_th
    free = known & (tsdf > 0) if unknown_is_obstacle else ~(known & (tsdf <= 0))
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


def test_faint_surface_is_an_obstacle_for_motion_through_unknown_space():
    """A surface seen once at grazing angles (phi < 0, weight far below W_th) must repel the planner
    that treats unknown space as free; by default (and for known-only planning) only known surface counts."""
    tsdf = np.full((11, 11, 11), 0.5, np.float32)
    weight = np.zeros((11, 11, 11), np.float32)  # all unknown
    tsdf[5, 5, 5], weight[5, 5, 5] = -0.1, 0.02  # faint surface evidence
    optimistic = clearance_m(tsdf, weight, 0.3, 0.2, unknown_is_obstacle=False)
    assert np.isclose(optimistic[5, 5, 6], 5 * 0.2)  # the faint voxel is ignored: only the grid border
    safe = clearance_m(tsdf, weight, 0.3, 0.2, unknown_is_obstacle=False, obstacle_min_weight=0.01)
    assert safe[5, 5, 5] == 0.0
    assert np.isclose(safe[5, 5, 6], 0.2)
    # the obstacle weight never exceeds W_th: known surface is always an obstacle
    weight[5, 5, 5] = 0.5
    capped = clearance_m(tsdf, weight, 0.3, 0.2, unknown_is_obstacle=False, obstacle_min_weight=0.9)
    assert capped[5, 5, 5] == 0.0
    # known-only planning is unchanged (the faint voxel is unknown, already an obstacle)
    weight[5, 5, 5] = 0.02
    np.testing.assert_array_equal(clearance_m(tsdf, weight, 0.3, 0.2, obstacle_min_weight=0.01),
                                  clearance_m(tsdf, weight, 0.3, 0.2))
