"""TsdfWindow (a robot's open patch in a window of the lattice) and PatchMap.estimate (the lent estimate).

Oracle: a whole-lattice TsdfMap fed the same frames.  The window must hold, bit for bit, what the
whole map holds, across window growth, patch closes (reset) and re-anchoring, with memory bounded
by the patch, not the lattice.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetscan.agent.mapping.codec import decode_subvolume, encode_patch
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import TsdfMap, TsdfWindow, _frustum_index_box
from fleetscan.common.config import TsdfConfig
from fleetscan.common.errors import ConfigError, LocalError
from fleetscan.common.geometry import CameraIntrinsics, camera_pose

INTR = CameraIntrinsics(48, 36, 24.0)
MAX_RANGE_M = 4.0
#: a long corridor of a lattice, so that a window is a small part of it
SPEC = GridSpec.covering((-2.0, -4.0, -2.0), (30.0, 4.0, 3.0), 0.1)
CONFIG = TsdfConfig(voxel_m=0.1)


def _scene_depth(T_W_C: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """z-depth of the walls y = +-3 m and the floor z = -1.5 m, with NaN and +inf pixels."""
    rays = INTR.pixel_rays_C().reshape(-1, 3) @ T_W_C[:3, :3].T
    o = T_W_C[:3, 3]
    best = np.full(len(rays), np.inf)
    for axis, c in ((1, 3.0), (1, -3.0), (2, -1.5)):
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (c - o[axis]) / rays[:, axis]
        s[~(s > 0)] = np.inf
        best = np.minimum(best, s)
    best[best > MAX_RANGE_M] = np.inf
    depth = best.reshape(INTR.height_px, INTR.width_px).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    return depth


def _poses(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """A camera flying along x, turning and bobbing."""
    out = []
    x = 0.0
    for _ in range(n):
        x += float(rng.uniform(0.1, 0.8))
        yaw = float(rng.uniform(-1.2, 1.2))
        pitch = float(rng.uniform(-0.3, 0.3))
        out.append(camera_pose((x, float(rng.uniform(-1, 1)), float(rng.uniform(-0.5, 1.0))), yaw, pitch))
    return out


def _assert_window_matches(win: TsdfWindow, ref: TsdfMap, box) -> None:
    lo, hi = box
    a = win.extract(lo, hi)
    b = ref.extract(lo, hi)
    np.testing.assert_array_equal(a.offset_index, b.offset_index)
    np.testing.assert_array_equal(a.origin_W, b.origin_W)
    np.testing.assert_array_equal(a.tsdf, b.tsdf)
    np.testing.assert_array_equal(a.weight, b.weight)
    np.testing.assert_array_equal(a.hits, b.hits)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), frames_per_patch=st.integers(1, 6), margin=st.integers(0, 12))
def test_window_integrates_what_the_whole_lattice_map_integrates(seed, frames_per_patch, margin):
    rng = np.random.default_rng(seed)
    win = TsdfWindow(SPEC, CONFIG, margin_vox=margin)
    ref = TsdfMap(SPEC, CONFIG)
    dirty = frusta = None
    for n, T in enumerate(_poses(18, rng), start=1):
        depth = _scene_depth(T, rng)
        r_win = win.integrate(depth, INTR, T, MAX_RANGE_M)
        r_ref = ref.integrate(depth, INTR, T, MAX_RANGE_M)
        np.testing.assert_array_equal(r_win.lo_index, r_ref.lo_index)
        np.testing.assert_array_equal(r_win.hi_index, r_ref.hi_index)
        assert r_win.n_voxels_updated == r_ref.n_voxels_updated
        if r_ref.n_voxels_updated:
            lo, hi = np.asarray(r_ref.lo_index), np.asarray(r_ref.hi_index)
            dirty = (lo, hi) if dirty is None else (np.minimum(dirty[0], lo), np.maximum(dirty[1], hi))
        if dirty is not None:
            _assert_window_matches(win, ref, dirty)
            got = win.dirty_box
            np.testing.assert_array_equal(got[0], dirty[0])
            np.testing.assert_array_equal(got[1], dirty[1])
        # memory follows the patch: at most shrink_factor times the box of its frames' frusta, grown by the margin
        f_lo, f_hi = _frustum_index_box(SPEC, INTR, T, MAX_RANGE_M + CONFIG.truncation_m)
        frusta = (f_lo, f_hi) if frusta is None else (np.minimum(frusta[0], f_lo), np.maximum(frusta[1], f_hi))
        g_lo = np.maximum(frusta[0] - margin, 0)
        g_hi = np.minimum(frusta[1] + margin, SPEC.shape)
        assert np.prod(win.spec.shape) <= TsdfWindow.shrink_factor * np.prod(g_hi - g_lo)
        if n % frames_per_patch == 0 and dirty is not None:
            # close the patch: both go back to the unobserved state over what was written
            win.reset_box(*dirty)
            ref.reset_box(*dirty)
            assert win.dirty_box is None
            np.testing.assert_array_equal(ref.weight, 0.0)
            dirty = frusta = None


def test_window_outside_its_data_and_bad_margin():
    win = TsdfWindow(SPEC, CONFIG)
    with pytest.raises(LocalError):
        win.extract((0, 0, 0), (5, 5, 5))
    with pytest.raises(ConfigError):
        TsdfWindow(SPEC, CONFIG, margin_vox=-1)
    with pytest.raises(ConfigError):
        TsdfWindow(SPEC, TsdfConfig(voxel_m=0.2))


def test_window_shrinks_when_clean_and_keeps_data_when_growing():
    win = TsdfWindow(SPEC, CONFIG, margin_vox=2)
    win.ensure((0, 0, 0), SPEC.shape)  # a window as large as the lattice, clean
    big = win.memory_bytes
    T = camera_pose((1.0, 0.0, 0.0), 0.0, 0.0)
    rng = np.random.default_rng(0)
    win.integrate(_scene_depth(T, rng), INTR, T, MAX_RANGE_M)
    assert win.memory_bytes < big / 4  # re-allocated around the frame
    before = win.extract(*win.dirty_box)
    T2 = camera_pose((20.0, 0.0, 0.0), 3.0, 0.0)  # far away: the window must grow and keep the first frame
    win.integrate(_scene_depth(T2, rng), INTR, T2, MAX_RANGE_M)
    after = win.extract(before.offset_index, before.offset_index + np.asarray(before.tsdf.shape))
    np.testing.assert_array_equal(after.weight, before.weight)
    np.testing.assert_array_equal(after.tsdf, before.tsdf)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), n_frames=st.integers(0, 13))
def test_lent_estimate_is_the_global_estimate_and_leaves_fused_untouched(seed, n_frames):
    rng = np.random.default_rng(seed)
    pm = PatchMap(1, TsdfMap(SPEC, CONFIG), frames_per_patch=5)
    for T in _poses(n_frames, rng):
        pm.integrate(_scene_depth(T, rng), INTR, T, MAX_RANGE_M)
    # a teammate's patch too
    other = TsdfMap(SPEC, CONFIG)
    T = camera_pose((5.0, 0.0, 0.5), 1.0, 0.0)
    other.integrate(_scene_depth(T, rng), INTR, T, MAX_RANGE_M)
    pm.add_remote((2, 0), encode_patch(other.extract((0, 0, 0), SPEC.shape)))
    fused_before = (pm.fused.tsdf.copy(), pm.fused.weight.copy(), pm.fused.hits.copy())
    ref = pm.global_estimate()
    with pm.estimate() as est:
        np.testing.assert_array_equal(est.tsdf, ref.tsdf)
        np.testing.assert_array_equal(est.weight, ref.weight)
        np.testing.assert_array_equal(est.hits, ref.hits)
    np.testing.assert_array_equal(pm.fused.tsdf, fused_before[0])
    np.testing.assert_array_equal(pm.fused.weight, fused_before[1])
    np.testing.assert_array_equal(pm.fused.hits, fused_before[2])
    # and the open patch closes as it would have: the private patch decodes to the window's data
    box = pm.current.dirty_box
    if box is not None:
        sub = pm.current.extract(*box)
        patch = pm.close_current()
        dec = decode_subvolume(patch.blob)
        np.testing.assert_array_equal(dec.offset_index, sub.offset_index)


def test_lent_estimate_is_restored_when_the_block_raises():
    rng = np.random.default_rng(4)
    pm = PatchMap(1, TsdfMap(SPEC, CONFIG), frames_per_patch=50)
    for T in _poses(3, rng):
        pm.integrate(_scene_depth(T, rng), INTR, T, MAX_RANGE_M)
    before = pm.fused.weight.copy()
    with pytest.raises(RuntimeError):
        with pm.estimate() as est:
            assert est.weight.sum() > before.sum()
            raise RuntimeError("planner failed")
    np.testing.assert_array_equal(pm.fused.weight, before)


def test_window_outside_the_written_box_stays_unobserved():
    """The ObstacleCheck reads the whole window: what lies outside the data must read unobserved."""
    rng = np.random.default_rng(6)
    win = TsdfWindow(SPEC, CONFIG, margin_vox=3)
    ref = TsdfMap(SPEC, CONFIG)
    for T in _poses(7, rng):
        d = _scene_depth(T, rng)
        win.integrate(d, INTR, T, MAX_RANGE_M)
        ref.integrate(d, INTR, T, MAX_RANGE_M)
    lo = win.lo_index
    sl = tuple(slice(a, a + n) for a, n in zip(lo, win.spec.shape))
    np.testing.assert_array_equal(win.weight, ref.weight[sl])
    np.testing.assert_array_equal(win.tsdf, ref.tsdf[sl])
    np.testing.assert_array_equal(win.hits, ref.hits[sl])
