"""TSDF map, patch fusion, patch codec and mesh extraction against analytic oracles.

Depth images are computed analytically here with the pinhole model of
``common.geometry`` (pixel centre rays, z-depth, +inf for no hit).
"""

from __future__ import annotations

import math
import struct
import warnings
import zlib

import numpy as np
import pytest
import trimesh
import zstandard
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from skimage.measure import marching_cubes

from fleetscan.agent.mapping import codec
from fleetscan.agent.mapping.codec import decode_subvolume, encode_subvolume
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.mesh import cube_mask, extract_mesh, write_ply
from fleetscan.agent.mapping.occupancy import EMPTY, OCCUPIED, UNKNOWN
from fleetscan.agent.mapping.tsdf import BYTES_PER_VOXEL, SubVolume, TsdfMap, fuse_into, fuse_maps
from fleetscan.common.config import TsdfConfig
from fleetscan.common.errors import ConfigError, DecodeError, InputDataError, LocalError
from fleetscan.common.geometry import CameraIntrinsics, camera_pose, yaw_pitch_from_direction

INTR = CameraIntrinsics(80, 60, 40.0)  # 90 x 74 deg FOV, small for speed
MAX_RANGE_M = 8.0
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------
# analytic depth images


def rays_W(T_W_C: np.ndarray, intr: CameraIntrinsics = INTR) -> np.ndarray:
    """(H*W, 3) pixel centre rays in W with unit z in C, so the ray parameter is the z-depth."""
    return intr.pixel_rays_C().reshape(-1, 3) @ T_W_C[:3, :3].T


def plane_depth(T_W_C, normal_W, offset, intr=INTR, max_range_m=MAX_RANGE_M) -> np.ndarray:
    """z-depth of the plane {p : n.p = offset}; +inf where it is behind, parallel or beyond range."""
    n = np.asarray(normal_W, float)
    r = rays_W(T_W_C, intr)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (offset - n @ T_W_C[:3, 3]) / (r @ n)
    s[~(s > 0) | (s > max_range_m)] = np.inf
    return s.reshape(intr.height_px, intr.width_px).astype(np.float32)


def sphere_depth(T_W_C, centre_W, radius_m, intr=INTR) -> np.ndarray:
    r = rays_W(T_W_C, intr)
    oc = T_W_C[:3, 3] - centre_W
    a = np.sum(r * r, axis=1)
    b = 2.0 * r @ oc
    c = oc @ oc - radius_m ** 2
    disc = b * b - 4 * a * c
    s = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a), np.inf)
    s[~(s > 0)] = np.inf
    return s.reshape(intr.height_px, intr.width_px).astype(np.float32)


def look_at(position_W, target_W) -> np.ndarray:
    p = np.asarray(position_W, float)
    yaw, pitch = yaw_pitch_from_direction(np.asarray(target_W, float) - p)
    return camera_pose(p, yaw, pitch)


# The plane x = 4 seen from x in [0, 1.5]: free side x < 4, signed distance 4 - x.
PLANE_N, PLANE_C = np.array([-1.0, 0.0, 0.0]), -4.0


def plane_sdf(points_W):
    return points_W @ PLANE_N - PLANE_C


def plane_poses():
    poses = []
    for (x, y, z, dyaw, dpitch) in [(0.0, 0.0, 0.0, 0, 0), (1.0, 0.4, -0.3, 8, -5), (0.5, -0.5, 0.2, -10, 6),
                                    (1.5, 0.2, 0.5, 4, -9), (0.8, -0.2, -0.4, -6, 3)]:
        poses.append(camera_pose((x, y, z), math.radians(dyaw), math.radians(dpitch)))
    return poses


def plane_map(voxel_m=0.1, poses=None, **cfg) -> tuple[TsdfMap, list]:
    config = TsdfConfig(voxel_m=voxel_m, **cfg)
    m = TsdfMap(GridSpec.covering((2.0, -1.5, -1.5), (5.5, 1.5, 1.5), voxel_m), config)
    poses = plane_poses() if poses is None else poses
    for T in poses:
        m.integrate(plane_depth(T, PLANE_N, PLANE_C), INTR, T, MAX_RANGE_M)
    return m, poses


def voxel_centres(spec: GridSpec) -> np.ndarray:
    idx = np.indices(spec.shape).reshape(3, -1).T
    return spec.index_to_center(idx).reshape(*spec.shape, 3)


# ---------------------------------------------------------------------------
# a NumPy reference of the projective update, for the kernel (AABB + k-interval clipping)


def reference_integrate(tsdf, weight, spec, depth, intr, T_W_C, max_range_m, trunc_m, clear):
    c = voxel_centres(spec).reshape(-1, 3)
    p = (c - T_W_C[:3, 3]) @ T_W_C[:3, :3]
    x, y, z = p.T
    ok = (z > 0) & (z <= max_range_m + trunc_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.focal_px * x / z + intr.cx
        v = intr.focal_px * y / z + intr.cy
    ok &= (u >= 0) & (u < intr.width_px) & (v >= 0) & (v < intr.height_px)
    d = np.full(len(c), np.nan)
    d[ok] = depth[v[ok].astype(int), u[ok].astype(int)]
    phi = np.full(len(c), np.nan)
    finite = ok & np.isfinite(d)
    sdf = d - z
    use = finite & (sdf >= -trunc_m)
    phi[use] = np.minimum(sdf[use], trunc_m)
    if clear:
        miss = ok & (d == np.inf) & (z < max_range_m)
        phi[miss] = trunc_m
        use |= miss
    dw = 1.0 / np.maximum(np.sum(p * p, axis=1), spec.voxel_m ** 2)
    t, w = tsdf.reshape(-1).astype(np.float64), weight.reshape(-1).astype(np.float64)
    t[use] = (w[use] * t[use] + dw[use] * phi[use]) / (w[use] + dw[use])
    w[use] += dw[use]
    return t.reshape(spec.shape), w.reshape(spec.shape), int(use.sum())


@FAST
@given(seed=st.integers(0, 2 ** 31 - 1), clear=st.booleans())
@example(seed=160, clear=False)   # a return in a voxel only the first frame observed
def test_kernel_matches_numpy_reference(seed, clear):
    rng = np.random.default_rng(seed)
    config = TsdfConfig(voxel_m=0.25, clear_free_space_on_miss=clear)
    spec = GridSpec((-2.0, -2.0, -1.0), 0.25, (16, 14, 10))
    m = TsdfMap(spec, config)
    intr = CameraIntrinsics(24, 18, 14.0)
    for _ in range(2):
        T = camera_pose(rng.uniform(-3, 3, 3), rng.uniform(-math.pi, math.pi), rng.uniform(-1.2, 1.2))
        depth = rng.uniform(0.5, 5.0, (18, 24)).astype(np.float32)
        depth[rng.random(depth.shape) < 0.2] = np.nan
        depth[rng.random(depth.shape) < 0.2] = np.inf
        max_range = float(rng.uniform(1.0, 6.0))
        t_ref, w_ref, n_ref = reference_integrate(m.tsdf, m.weight, spec, depth, intr, T, max_range,
                                                  config.truncation_m, clear)
        before_w, before_hits = m.weight.copy(), m.hits.copy()
        res = m.integrate(depth, intr, T, max_range)
        np.testing.assert_allclose(m.tsdf, t_ref, atol=1e-5)
        np.testing.assert_allclose(m.weight, w_ref, rtol=1e-5, atol=1e-7)
        assert res.n_voxels_updated == n_ref
        # the box is tight around what changed: the updated voxels and those a return landed in (observed by
        # the earlier frame, not updated by this one: seed 160, the box reached one layer beyond the weights)
        changed = np.argwhere((m.weight != before_w) | (m.hits != before_hits))
        if n_ref:
            assert np.array_equal(res.lo_index, changed.min(axis=0))
            assert np.array_equal(res.hi_index, changed.max(axis=0) + 1)
        else:
            assert np.array_equal(res.lo_index, res.hi_index)


def scalar_integrate_float32(tsdf, weight, spec, depth, intr, T_W_C, max_range_m, trunc_m, clear):
    """Voxel-by-voxel Python replica of the kernel's arithmetic, types and order (float64 geometry,
    float32 weighted mean), on the voxels the kernel visits: every voxel of the grid is tested, so
    the frustum clipping of the kernel must not drop any voxel it should update."""
    R_C_W = np.ascontiguousarray(T_W_C[:3, :3].T)
    t_C = -R_C_W @ T_W_C[:3, 3]
    t, w = tsdf.copy(), weight.copy()
    h, wd = depth.shape
    z_clear = max_range_m if clear else -1.0
    n = 0
    org, v = spec.origin_array, spec.voxel_m
    for i, j in np.ndindex(*spec.shape[:2]):
        cxw = org[0] + (i + 0.5) * v
        cyw = org[1] + (j + 0.5) * v
        czw = org[2] + 0.5 * v
        x0 = R_C_W[0, 0] * cxw + R_C_W[0, 1] * cyw + R_C_W[0, 2] * czw + t_C[0]
        y0 = R_C_W[1, 0] * cxw + R_C_W[1, 1] * cyw + R_C_W[1, 2] * czw + t_C[1]
        z0 = R_C_W[2, 0] * cxw + R_C_W[2, 1] * cyw + R_C_W[2, 2] * czw + t_C[2]
        for k in range(spec.shape[2]):
            z = z0 + k * (R_C_W[2, 2] * v)
            x = x0 + k * (R_C_W[0, 2] * v)
            y = y0 + k * (R_C_W[1, 2] * v)
            if not (0.0 < z <= max_range_m + trunc_m):
                continue
            uf = intr.focal_px * x * (1.0 / z) + intr.cx
            vf = intr.focal_px * y * (1.0 / z) + intr.cy
            if not (0.0 <= uf < wd and 0.0 <= vf < h):
                continue
            d = float(depth[int(vf), int(uf)])
            if d == math.inf:
                if z >= z_clear:
                    continue
                phi = trunc_m
            else:
                sdf = d - z
                if not sdf >= -trunc_m:
                    continue
                phi = min(sdf, trunc_m)
            dw = np.float32(1.0 / max(x * x + y * y + z * z, v * v))
            w_old = w[i, j, k]
            w_new = np.float32(w_old + dw)
            t[i, j, k] = np.float32(np.float32(w_old * t[i, j, k]) + np.float32(dw * np.float32(phi))) / w_new
            w[i, j, k] = w_new
            n += 1
    return t, w, n


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), clear=st.booleans())
def test_kernel_is_bit_identical_to_the_scalar_float32_update(seed, clear):
    # The kernel runs in three passes over scratch arrays so that LLVM vectorises them; the map
    # must be exactly the one the plain per-voxel loop computes.
    rng = np.random.default_rng(seed)
    config = TsdfConfig(voxel_m=0.3, clear_free_space_on_miss=clear)
    spec = GridSpec((-2.0, -2.0, -1.0), 0.3, (12, 11, 9))
    m = TsdfMap(spec, config)
    intr = CameraIntrinsics(20, 14, 11.0)
    t_ref, w_ref = m.tsdf.copy(), m.weight.copy()
    for _ in range(3):
        T = camera_pose(rng.uniform(-2.5, 2.5, 3), rng.uniform(-math.pi, math.pi), rng.uniform(-1.2, 1.2))
        depth = rng.uniform(0.3, 5.0, (14, 20)).astype(np.float32)
        depth[rng.random(depth.shape) < 0.2] = np.nan
        depth[rng.random(depth.shape) < 0.2] = np.inf
        max_range = float(rng.uniform(1.0, 6.0))
        t_ref, w_ref, n_ref = scalar_integrate_float32(t_ref, w_ref, spec, depth, intr, T, max_range,
                                                       config.truncation_m, clear)
        res = m.integrate(depth, intr, T, max_range)
        np.testing.assert_array_equal(m.tsdf, t_ref)
        np.testing.assert_array_equal(m.weight, w_ref)
        assert res.n_voxels_updated == n_ref


def test_serial_and_parallel_integration_twins_agree_exactly():
    from fleetscan.agent.mapping import tsdf as tsdf_module

    spec = GridSpec.covering((2.0, -1.5, -1.5), (5.5, 1.5, 1.5), 0.1)
    config = TsdfConfig(voxel_m=0.1)
    maps = []
    for twin in tsdf_module._INTEGRATE:
        m = TsdfMap(spec, config)
        for T in plane_poses():
            depth = plane_depth(T, PLANE_N, PLANE_C)
            depth[::7, ::5] = np.nan
            lo, hi = tsdf_module._frustum_index_box(spec, INTR, T, MAX_RANGE_M + config.truncation_m)
            R_C_W = np.ascontiguousarray(T[:3, :3].T)
            n_cols = int((hi[0] - lo[0]) * (hi[1] - lo[1]))
            cols = [np.empty(n_cols, np.int64) for _ in range(3)]
            twin(m.tsdf.reshape(-1), m.weight.reshape(-1), depth.reshape(-1), INTR.height_px, INTR.width_px,
                 spec.shape[1] * spec.shape[2], spec.shape[2], R_C_W, -R_C_W @ T[:3, 3], spec.origin_array,
                 0.1, np.zeros(3, np.int64), lo, hi, INTR.focal_px, INTR.cx, INTR.cy, config.truncation_m,
                 MAX_RANGE_M, True, *cols)
        maps.append(m)
    assert maps[0].weight.max() > 0
    np.testing.assert_array_equal(maps[0].tsdf, maps[1].tsdf)
    np.testing.assert_array_equal(maps[0].weight, maps[1].weight)


# ---------------------------------------------------------------------------
# integration: analytic oracles


def test_head_on_plane_single_frame_is_exact():
    T = camera_pose((0.0, 0.0, 0.0), 0.0)
    m, _ = plane_map(poses=[T])
    sel = m.weight > 0
    true = plane_sdf(voxel_centres(m.spec))
    trunc = m.truncation_m
    assert sel.sum() > 1000
    # head-on: the projective distance d - z is the Euclidean distance to the plane
    np.testing.assert_allclose(m.tsdf[sel], np.clip(true[sel], -trunc, trunc), atol=1e-5)
    assert true[sel].min() >= -trunc - 1e-9  # nothing hidden behind the band was touched


def test_plane_rmse_from_several_poses():
    m, _ = plane_map()
    v = m.spec.voxel_m
    true = plane_sdf(voxel_centres(m.spec))
    band = (m.weight > 0) & (np.abs(true) <= m.truncation_m - v)
    err = m.tsdf[band] - true[band]
    assert band.sum() > 3000
    assert math.sqrt(np.mean(err ** 2)) < 0.3 * v
    assert np.abs(err).max() < v


def test_sphere_cap_rmse_and_mesh():
    # Views within 15 deg of +x; evaluated: the cap whose normals are within 25 deg of +x,
    # so no evaluated voxel is seen at a grazing angle (projective distance ~ Euclidean).
    voxel_m, radius, centre = 0.1, 1.0, np.zeros(3)
    config = TsdfConfig(voxel_m=voxel_m)
    spec = GridSpec.covering((-1.6, -1.6, -1.6), (1.6, 1.6, 1.6), voxel_m)
    m = TsdfMap(spec, config)
    spread = math.radians(15)
    for az, el in [(0, 0), (spread, 0), (-spread, 0), (0, spread), (0, -spread)]:
        p = 3.0 * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        T = look_at(p, centre)
        m.integrate(sphere_depth(T, centre, radius), INTR, T, MAX_RANGE_M)
    c = voxel_centres(spec)
    r = np.linalg.norm(c - centre, axis=-1)
    true = r - radius
    cap = c[..., 0] / np.maximum(r, 1e-9) > math.cos(math.radians(25))
    near = (m.weight > 0) & cap & (np.abs(true) <= voxel_m)
    err = m.tsdf[near] - true[near]
    assert near.sum() > 100
    assert math.sqrt(np.mean(err ** 2)) < 0.3 * voxel_m
    mesh = extract_mesh(m)
    vr = np.linalg.norm(mesh.vertices - centre, axis=1)
    in_cap = mesh.vertices[:, 0] / vr > math.cos(math.radians(25))
    assert in_cap.sum() > 50
    assert np.abs(vr[in_cap] - radius).max() < 0.25 * voxel_m


def test_weights_are_sum_of_inverse_squared_distances():
    m, poses = plane_map()
    c = voxel_centres(m.spec)
    true = plane_sdf(c)
    # near the optical axes, inside the band: observed by every frame
    sel = (np.abs(c[..., 1]) < 0.3) & (np.abs(c[..., 2]) < 0.3) & (np.abs(true) < m.truncation_m - m.spec.voxel_m)
    expected = sum(1.0 / np.sum((c[sel] - T[:3, 3]) ** 2, axis=-1) for T in poses)
    assert sel.sum() > 100
    np.testing.assert_allclose(m.weight[sel], expected, rtol=1e-5)


def test_weight_increment_clamped_at_one_voxel():
    voxel_m = 0.1
    m = TsdfMap(GridSpec((0.0, 0.0, 0.0), voxel_m, (10, 5, 5)), TsdfConfig(voxel_m=voxel_m))
    # camera on the face between voxels (1, 2, 2) and (2, 2, 2): voxel 2's centre is 0.5 voxel ahead
    T = camera_pose((0.2, 0.25, 0.25), 0.0)
    m.integrate(np.full((INTR.height_px, INTR.width_px), 4.0, np.float32), INTR, T, MAX_RANGE_M)
    assert m.weight[2, 2, 2] == pytest.approx(1.0 / voxel_m ** 2, rel=1e-6)
    assert m.weight[3, 2, 2] == pytest.approx(1.0 / (1.5 * voxel_m) ** 2, rel=1e-6)
    assert m.weight[1, 2, 2] == 0.0  # behind the camera


def test_free_space_becomes_known_empty_after_enough_frames():
    voxel_m = 0.1
    config = TsdfConfig(voxel_m=voxel_m)
    m = TsdfMap(GridSpec((-0.45, -0.45, -0.45), voxel_m, (60, 9, 9)), config)  # centre voxel on the axis
    T = camera_pose((0.0, 0.0, 0.0), 0.0)
    depth = plane_depth(T, PLANE_N, PLANE_C)
    axis = m.spec.index_to_center(np.column_stack([np.arange(60), np.full(60, 4), np.full(60, 4)]))[:, 0]
    free = (axis > 0.5) & (axis < 4.0 - config.truncation_m - voxel_m)
    behind = (axis > 4.0 + 0.5 * voxel_m) & (axis < 4.0 + config.truncation_m - voxel_m)
    hidden = axis > 4.0 + config.truncation_m + voxel_m
    m.integrate(depth, INTR, T, MAX_RANGE_M)
    assert np.any(m.states()[:, 4, 4][free & (axis > 2.0)] == UNKNOWN)  # one frame at 1/z^2 is not enough
    for _ in range(5):
        m.integrate(depth, INTR, T, MAX_RANGE_M)  # 6 frames: 6 / 4.4^2 > W_th = 0.3
    s = m.states()[:, 4, 4]
    assert np.all(s[free] == EMPTY)
    assert np.all(s[behind] == OCCUPIED)
    assert np.all(s[hidden] == UNKNOWN)
    assert np.array_equal(m.known_mask(), m.weight >= config.w_th)


@pytest.mark.parametrize("clear", [True, False])
def test_inf_pixels_clear_up_to_max_range(clear):
    voxel_m, max_range = 0.1, 3.0
    config = TsdfConfig(voxel_m=voxel_m, clear_free_space_on_miss=clear)
    m = TsdfMap(GridSpec((-0.45, -0.45, -0.45), voxel_m, (45, 9, 9)), config)
    T = camera_pose((0.0, 0.0, 0.0), 0.0)
    res = m.integrate(np.full((INTR.height_px, INTR.width_px), np.inf, np.float32), INTR, T, max_range)
    x = m.spec.index_to_center(np.column_stack([np.arange(45), np.full(45, 4), np.full(45, 4)]))[:, 0]
    w, t = m.weight[:, 4, 4], m.tsdf[:, 4, 4]
    if clear:
        seen = (x > 0) & (x < max_range)
        np.testing.assert_allclose(w[seen], 1.0 / x[seen] ** 2, rtol=1e-5)
        np.testing.assert_allclose(t[seen], config.truncation_m, rtol=1e-6)
        assert np.all(w[x >= max_range] == 0)
        assert res.n_voxels_updated > 0
    else:
        assert res.n_voxels_updated == 0 and not m.weight.any()


def test_nan_pixels_do_nothing():
    m, _ = plane_map(poses=[])
    T = camera_pose((0.0, 0.0, 0.0), 0.0)
    depth = plane_depth(T, PLANE_N, PLANE_C)
    depth[:, : INTR.width_px // 2] = np.nan  # left half of the image = world y > 0
    m.integrate(depth, INTR, T, MAX_RANGE_M)
    y = voxel_centres(m.spec)[..., 1]
    assert not m.weight[y > 0.0].any()
    assert m.weight[y < -0.1].any()
    assert np.all(m.tsdf[m.weight == 0] == np.float32(m.truncation_m))


def test_all_nan_frame_is_a_no_op():
    m, _ = plane_map(poses=[])
    depth = np.full((INTR.height_px, INTR.width_px), np.nan, np.float32)
    res = m.integrate(depth, INTR, np.eye(4), MAX_RANGE_M)
    assert res.empty and np.array_equal(res.lo_index, res.hi_index)
    assert not m.weight.any() and np.all(m.tsdf == np.float32(m.truncation_m))


def test_integration_result_box_is_tight_and_frustum_outside_grid_is_empty():
    m, _ = plane_map(poses=[])
    T = plane_poses()[1]
    res = m.integrate(plane_depth(T, PLANE_N, PLANE_C), INTR, T, MAX_RANGE_M)
    lo, hi = m.observed_bounds()
    assert np.array_equal(res.lo_index, lo) and np.array_equal(res.hi_index, hi)
    assert res.n_voxels_updated == np.count_nonzero(m.weight)
    away = camera_pose((0.0, 0.0, 0.0), math.pi)  # looks along -x, away from the grid
    assert m.integrate(plane_depth(away, PLANE_N, PLANE_C), INTR, away, MAX_RANGE_M).empty


def test_queries_copy_reset_memory():
    m, _ = plane_map()
    assert m.memory_bytes == BYTES_PER_VOXEL * m.spec.n_voxels
    assert m.tsdf.flags.c_contiguous and m.tsdf.dtype == np.float32 and m.weight.dtype == np.float32
    assert set(np.unique(m.states())) <= {UNKNOWN, EMPTY, OCCUPIED}
    c = m.copy()
    c.weight[:] = 0
    assert m.weight.any()
    m.reset()
    assert not m.weight.any() and np.all(m.tsdf == np.float32(m.truncation_m))
    assert m.observed_bounds() is None


# ---------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize("make", [
    lambda: (np.ones((60, 81), np.float32), np.eye(4), 8.0),  # shape vs intrinsics
    lambda: (np.ones((60, 80), np.int32), np.eye(4), 8.0),  # dtype
    lambda: ([[1.0]], np.eye(4), 8.0),  # not an array
    lambda: (np.zeros((60, 80), np.float32), np.eye(4), 8.0),  # zero depth is not a measurement
    lambda: (np.full((60, 80), -np.inf, np.float32), np.eye(4), 8.0),
    lambda: (np.ones((60, 80), np.float32), np.full((4, 4), np.nan), 8.0),
    lambda: (np.ones((60, 80), np.float32), np.eye(4)[:3], 8.0),
    lambda: (np.ones((60, 80), np.float32), np.diag([2.0, 1.0, 1.0, 1.0]), 8.0),  # not a rotation
    lambda: (np.ones((60, 80), np.float32), np.diag([-1.0, 1.0, 1.0, 1.0]), 8.0),  # reflection
    lambda: (np.ones((60, 80), np.float32), np.eye(4), float("nan")),
    lambda: (np.ones((60, 80), np.float32), np.eye(4), -1.0),
])
def test_bad_integration_input_raises_input_data_error(make):
    m = TsdfMap(GridSpec((0.0, 0.0, 0.0), 0.3, (4, 4, 4)), TsdfConfig())
    depth, T, rng = make()
    with pytest.raises(InputDataError):
        m.integrate(depth, INTR, T, rng)
    assert not m.weight.any()


def test_grid_and_config_voxel_must_agree():
    with pytest.raises(ConfigError):
        TsdfMap(GridSpec((0.0, 0.0, 0.0), 0.2, (4, 4, 4)), TsdfConfig(voxel_m=0.3))


def test_bad_subvolumes_raise_input_data_error():
    a = np.zeros((2, 2, 2), np.float32)
    with pytest.raises(InputDataError):
        SubVolume(np.zeros(3, np.int64), 0.3, np.zeros(3), 0.9, a, np.zeros((2, 2, 3), np.float32))
    with pytest.raises(InputDataError):
        SubVolume(np.zeros(3, np.int64), 0.3, np.zeros(3), 0.9, a.astype(np.float64), a)
    with pytest.raises(InputDataError):
        SubVolume(np.zeros(2, np.int64), 0.3, np.zeros(3), 0.9, a, a)
    with pytest.raises(InputDataError):
        SubVolume(np.zeros(3, np.int64), 0.3, np.array([0.0, np.nan, 0.0]), 0.9, a, a)


# ---------------------------------------------------------------------------
# fusion

FUSE_SPEC = GridSpec((-1.0, 0.5, 2.0), 0.2, (10, 9, 8))
FUSE_CFG = TsdfConfig(voxel_m=0.2)


def random_subvolume(seed: int, offset, shape) -> SubVolume:
    rng = np.random.default_rng(seed)
    t = FUSE_CFG.truncation_m
    w = rng.uniform(0.01, 2.0, shape).astype(np.float32)
    w[rng.random(shape) < 0.3] = 0.0
    phi = rng.uniform(-t, t, shape).astype(np.float32)
    phi[w == 0] = t
    return SubVolume(np.asarray(offset, np.int64), FUSE_SPEC.voxel_m, FUSE_SPEC.origin_array, t, phi, w)


subvolumes = st.builds(
    random_subvolume, st.integers(0, 2 ** 31 - 1),
    st.tuples(st.integers(-4, 10), st.integers(-4, 10), st.integers(-4, 10)),
    st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 6)))


def fused(subs) -> TsdfMap:
    m = TsdfMap(FUSE_SPEC, FUSE_CFG)
    for s in subs:
        m.fuse(s)
    return m


def dense_reference(subs):
    """Sum of weights and weighted mean of distances, computed on a padded dense canvas."""
    pad = 10
    shape = tuple(n + 2 * pad for n in FUSE_SPEC.shape)
    wsum = np.zeros(shape)
    psum = np.zeros(shape)
    for s in subs:
        sl = tuple(slice(o + pad, o + pad + n) for o, n in zip(s.offset_index, s.shape))
        wsum[sl] += s.weight
        psum[sl] += s.weight.astype(np.float64) * s.tsdf
    inner = tuple(slice(pad, pad + n) for n in FUSE_SPEC.shape)
    w = wsum[inner]
    phi = np.where(w > 0, psum[inner] / np.where(w > 0, w, 1.0), FUSE_CFG.truncation_m)
    return phi, w


@FAST
@given(st.lists(subvolumes, min_size=1, max_size=4), st.randoms(use_true_random=False))
def test_fusion_matches_reference_and_is_order_independent(subs, rnd):
    phi_ref, w_ref = dense_reference(subs)
    a = fused(subs)
    shuffled = list(subs)
    rnd.shuffle(shuffled)
    b = fused(shuffled)
    for m in (a, b):
        np.testing.assert_allclose(m.weight, w_ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(m.tsdf, phi_ref, atol=1e-5)
    assert np.all(a.tsdf[a.weight == 0] == np.float32(FUSE_CFG.truncation_m))


@FAST
@given(subvolumes, subvolumes, subvolumes)
def test_fusion_commutative_and_associative(sa, sb, sc):
    ab, ba = fused([sa, sb]), fused([sb, sa])
    np.testing.assert_allclose(ab.tsdf, ba.tsdf, atol=1e-6)
    np.testing.assert_array_equal(ab.weight, ba.weight)
    left = fuse_maps([fused([sa, sb]), fused([sc])])  # (a + b) + c
    right = fuse_maps([fused([sa]), fused([sb, sc])])  # a + (b + c)
    np.testing.assert_allclose(left.tsdf, right.tsdf, atol=1e-5)
    np.testing.assert_allclose(left.weight, right.weight, rtol=1e-6)


def test_patches_fused_equal_one_map():
    poses = plane_poses()
    whole, _ = plane_map(poses=poses)
    p1, _ = plane_map(poses=poses[:2])
    p2, _ = plane_map(poses=poses[2:])
    # exchange only the observed boxes, as agents do
    lo, hi = p2.observed_bounds()
    m = p1.copy()
    res = m.fuse(p2.extract(lo, hi))
    assert res.n_voxels_updated == np.count_nonzero(p2.weight)
    np.testing.assert_allclose(m.weight, whole.weight, rtol=1e-5)
    np.testing.assert_allclose(m.tsdf, whole.tsdf, atol=1e-5)
    np.testing.assert_allclose(fuse_maps([p2, p1]).tsdf, whole.tsdf, atol=1e-5)


def test_extract_copies_and_clips():
    m, _ = plane_map()
    sub = m.extract((-5, 3, 4), (10, 8, 100))
    assert np.array_equal(sub.offset_index, [0, 3, 4]) and sub.shape == (10, 5, m.spec.shape[2] - 4)
    assert not sub.tsdf.flags.writeable
    m.weight[0:10, 3:8, 4:] = 0
    assert sub.weight.any()  # a copy, not a view
    with pytest.raises(LocalError):
        m.extract((0, 0, 0), (0, 5, 5))


def test_fuse_clips_subvolume_sticking_out():
    sub = random_subvolume(1, (-2, 7, 5), (4, 4, 4))
    m = fused([sub])
    np.testing.assert_array_equal(m.weight[0:2, 7:9, 5:8], sub.weight[2:4, 0:2, 0:3])
    assert np.count_nonzero(m.weight) == np.count_nonzero(sub.weight[2:4, 0:2, 0:3])
    outside = random_subvolume(2, (20, 0, 0), (3, 3, 3))
    assert fused([outside]).weight.sum() == 0


def test_fuse_accepts_shifted_origin_on_same_lattice_and_rejects_others():
    sub = random_subvolume(3, (2, 3, 1), (3, 3, 3))
    v = FUSE_SPEC.voxel_m
    shifted = SubVolume(sub.offset_index - [1, 2, 0], v, FUSE_SPEC.origin_array + [v, 2 * v, 0.0],
                        sub.truncation_m, sub.tsdf.copy(), sub.weight.copy())
    np.testing.assert_array_equal(fused([shifted]).weight, fused([sub]).weight)
    for bad in [
        SubVolume(sub.offset_index, 0.25, FUSE_SPEC.origin_array, sub.truncation_m, sub.tsdf, sub.weight),
        SubVolume(sub.offset_index, v, FUSE_SPEC.origin_array + [0.5 * v, 0, 0], sub.truncation_m, sub.tsdf,
                  sub.weight),
        SubVolume(sub.offset_index, v, FUSE_SPEC.origin_array, 2 * sub.truncation_m, sub.tsdf, sub.weight),
    ]:
        with pytest.raises(InputDataError):
            TsdfMap(FUSE_SPEC, FUSE_CFG).fuse(bad)


@pytest.mark.parametrize("origin_shift_vox, offset", [
    ((1e300, 0.0, 0.0), (0, 0, 0)),            # overflowed the int64 cast (RuntimeWarning, INT64_MIN)
    ((0.0, -1e300, 0.0), (0, 0, 0)),
    ((2.0 ** 62, 0.0, 0.0), (0, 0, 0)),       # inside int64, but offset + shift could wrap
    ((0.0, 0.0, 2.0 ** 40 * 1.5), (0, 0, 0)),  # just past the bound
    ((0.0, 0.0, 0.0), (-2 ** 63, 0, 0)),       # |INT64_MIN| is negative: a one-sided test lets it through
    ((0.0, 0.0, 0.0), (0, 2 ** 62, 0)),
])
def test_lattice_offset_rejects_absurd_origins_and_offsets_without_warnings(origin_shift_vox, offset):
    v = FUSE_SPEC.voxel_m
    t = FUSE_CFG.truncation_m
    m = TsdfMap(FUSE_SPEC, FUSE_CFG)
    origin = FUSE_SPEC.origin_array + np.asarray(origin_shift_vox) * v
    sub = SubVolume(np.asarray(offset, np.int64), v, origin, t, np.zeros((2, 2, 2), np.float32),
                    np.ones((2, 2, 2), np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning may escape: the operands are bounded first
        with pytest.raises(InputDataError, match="voxels"):
            m.lattice_offset(sub)
        with pytest.raises(InputDataError):
            m.fuse(sub)
    assert m.weight.sum() == 0


def test_lattice_offset_is_exact_far_out_on_the_lattice_and_refuses_off_lattice_there():
    """Hand-built: origins 2^39 voxels out (inside the bound) on the lattice map to exact int64 indices."""
    v = 0.25  # a power of two: the shifted origins are exact floats, so the oracle is exact
    spec = GridSpec((0.0, 0.0, 0.0), v, (4, 4, 4))
    m = TsdfMap(spec, TsdfConfig(voxel_m=v))
    k = 2 ** 39
    arrays = (np.zeros((1, 1, 1), np.float32), np.ones((1, 1, 1), np.float32))
    far = SubVolume(np.array([-k + 1, 2, 3]), v, np.array([k * v, 0.0, 0.0]), m.truncation_m, *arrays)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(m.lattice_offset(far), [1, 2, 3])
        assert m.fuse(far).n_voxels_updated == 1 and m.weight[1, 2, 3] == 1.0 and m.weight.sum() == 1.0
        # half a voxel off, 2^39 voxels out: float64 still resolves it (ulp there is 2^-13 voxel)
        off = SubVolume(far.offset_index, v, np.array([(k + 0.5) * v, 0.0, 0.0]), m.truncation_m, *arrays)
        with pytest.raises(InputDataError, match="not on the map lattice"):
            m.lattice_offset(off)
    with pytest.raises(ConfigError):
        TsdfMap(GridSpec((1e300, 0.0, 0.0), v, (4, 4, 4)), TsdfConfig(voxel_m=v))
    with pytest.raises(ConfigError):
        TsdfMap(GridSpec((math.nan, 0.0, 0.0), v, (4, 4, 4)), TsdfConfig(voxel_m=v))


def test_fuse_into_pure_function():
    tsdf = np.full((3, 3, 3), 0.9, np.float32)
    weight = np.zeros((3, 3, 3), np.float32)
    tsdf[1, 1, 1], weight[1, 1, 1] = 0.2, 1.0
    sub_t = np.full((2, 2, 2), -0.4, np.float32)
    sub_w = np.full((2, 2, 2), 3.0, np.float32)
    res = fuse_into(tsdf, weight, sub_t, sub_w, (1, 1, 1))
    assert res.n_voxels_updated == 8 and np.array_equal(res.lo_index, [1, 1, 1])
    assert tsdf[1, 1, 1] == pytest.approx((0.2 * 1 + -0.4 * 3) / 4) and weight[1, 1, 1] == 4.0
    assert tsdf[2, 2, 2] == pytest.approx(-0.4) and tsdf[0, 0, 0] == np.float32(0.9)
    with pytest.raises(LocalError):
        fuse_into(tsdf[:, :, ::2], weight[:, :, ::2], sub_t, sub_w, (0, 0, 0))


# ---------------------------------------------------------------------------
# codec


@pytest.fixture(scope="module")
def patch() -> SubVolume:
    m, _ = plane_map(voxel_m=0.2)
    lo, hi = m.observed_bounds()
    return m.extract(lo - 2, hi + 2)  # a margin of unobserved voxels the codec must drop


@pytest.mark.parametrize("code, qmax", [(codec.TSDF_INT16, 32767), (codec.TSDF_INT8, 127)])
def test_codec_round_trip(patch, code, qmax):
    blob = encode_subvolume(patch, tsdf_code=code)
    out = decode_subvolume(blob)
    lo = np.argwhere(patch.weight > 0).min(axis=0)
    assert np.array_equal(out.offset_index, patch.offset_index + lo)
    assert out.voxel_m == patch.voxel_m and out.truncation_m == patch.truncation_m
    np.testing.assert_array_equal(out.origin_W, patch.origin_W)
    a = TsdfMap(GridSpec((-1.0, -3.1, -3.1), 0.2, (40, 31, 31)), TsdfConfig(voxel_m=0.2))
    m_orig, m_dec = a.copy(), a.copy()
    m_orig.fuse(patch)
    m_dec.fuse(out)
    valid = m_orig.weight > 0
    assert np.array_equal(valid, m_dec.weight > 0)
    trunc = patch.truncation_m
    assert np.abs(m_dec.tsdf - m_orig.tsdf).max() <= trunc / (2 * qmax) * (1 + 1e-3) + 1e-6
    rel = np.abs(m_dec.weight[valid] / m_orig.weight[valid] - 1)
    assert rel.max() <= 2 ** (codec.LOG_STEP / 2) - 1 + 1e-6
    assert len(blob) < patch.tsdf.nbytes + patch.weight.nbytes


def test_codec_empty_subvolume_round_trip():
    empty = SubVolume(np.array([3, 4, 5]), 0.3, np.zeros(3), 0.9, np.full((2, 2, 2), 0.9, np.float32),
                      np.zeros((2, 2, 2), np.float32))
    out = decode_subvolume(encode_subvolume(empty))
    assert out.shape == (0, 0, 0) and out.n_observed == 0
    m = TsdfMap(GridSpec((0.0, 0.0, 0.0), 0.3, (4, 4, 4)), TsdfConfig())
    assert m.fuse(out).empty


def test_weight_quantiser_bounds():
    w = np.geomspace(codec.W_MIN, codec.W_MAX, 10001).astype(np.float32)
    back = codec.dequantise_weight(codec.quantise_weight(w))
    assert np.abs(back / w - 1).max() <= 2 ** (codec.LOG_STEP / 2) - 1 + 1e-6
    assert codec.dequantise_weight(codec.quantise_weight(np.array([1e12], np.float32)))[0] <= codec.W_MAX * 1.001


def test_codec_every_truncation_and_extension_fails(patch):
    blob = encode_subvolume(patch)
    for n in range(len(blob)):
        with pytest.raises(DecodeError):
            decode_subvolume(blob[:n])
    with pytest.raises(DecodeError):
        decode_subvolume(blob + b"\0")


def reseal(header_fields, payload: bytes) -> bytes:
    body = codec._HEADER.pack(*header_fields) + payload
    return body + struct.pack("<I", zlib.crc32(body))


def test_codec_crafted_headers_with_valid_checksum(patch):
    blob = encode_subvolume(patch)
    fields = list(codec._HEADER.unpack_from(blob, 0))
    payload = blob[codec.HEADER_BYTES:-4]
    raw = zstandard.ZstdDecompressor().decompress(payload)

    def with_(**changes):
        f = list(fields)
        names = ["magic", "version", "tsdf_code", "weight_code", "sx", "sy", "sz", "ox", "oy", "oz",
                 "gx", "gy", "gz", "voxel", "trunc", "n_valid", "raw_len", "payload_len"]
        for k, v in changes.items():
            f[names.index(k)] = v
        return f

    assert decode_subvolume(reseal(fields, payload)).n_observed == patch.n_observed  # the helper is faithful
    cases = [
        reseal(with_(magic=b"XXXX"), payload),
        reseal(with_(version=2), payload),
        reseal(with_(tsdf_code=9), payload),
        reseal(with_(weight_code=0), payload),
        reseal(with_(sx=2 ** 31, sy=2 ** 31, sz=2 ** 31), payload),  # absurd: refused before allocating
        reseal(with_(raw_len=fields[16] + 1), payload),
        reseal(with_(n_valid=fields[15] + 1), payload),
        reseal(with_(voxel=float("nan")), payload),
        reseal(with_(trunc=-1.0), payload),
        reseal(with_(ox=2 ** 62), payload),
        reseal(with_(payload_len=fields[17] - 1), payload),
    ]
    junk = b"not zstd at all" * 4
    cases.append(reseal(with_(payload_len=len(junk)), junk))
    bomb = zstandard.ZstdCompressor().compress(b"\0" * 50_000_000)  # decompresses far past raw_len
    cases.append(reseal(with_(payload_len=len(bomb)), bomb))
    # a bitmap that disagrees with n_valid (same lengths)
    n_bitmap = (fields[4] * fields[5] * fields[6] + 7) // 8
    bad_raw = bytes(n_bitmap) + raw[n_bitmap:]
    bad_payload = zstandard.ZstdCompressor().compress(bad_raw)
    cases.append(reseal(with_(payload_len=len(bad_payload)), bad_payload))
    for i, data in enumerate(cases):
        with pytest.raises(DecodeError):
            decode_subvolume(data)
    with pytest.raises(DecodeError):
        decode_subvolume(blob, max_voxels=10)
    with pytest.raises(DecodeError):
        decode_subvolume("a string")


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=300), st.binary(max_size=300).map(lambda b: codec.MAGIC + b)))
def test_codec_random_bytes_raise_decode_error(data):
    with pytest.raises(DecodeError):
        decode_subvolume(data)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_codec_bit_flips_raise_decode_error(patch, data):
    blob = encode_subvolume(patch)
    # CRC-32 detects every error of up to 3 bits in messages shorter than ~11 kB
    assert len(blob) < 11000
    bits = data.draw(st.lists(st.integers(0, 8 * len(blob) - 1), min_size=1, max_size=3, unique=True))
    flipped = bytearray(blob)
    for b in bits:
        flipped[b // 8] ^= 1 << (b % 8)
    with pytest.raises(DecodeError):
        decode_subvolume(bytes(flipped))


# ---------------------------------------------------------------------------
# mesh


def test_plane_mesh_on_surface_and_no_false_surface_at_band_back():
    m, _ = plane_map()
    v = m.spec.voxel_m
    mesh = extract_mesh(m)
    assert len(mesh.faces) > 500
    dev = np.abs(plane_sdf(mesh.vertices))
    assert dev.max() < 0.25 * v
    # The same volume without the weight mask has the false surface at the back of the band and at the
    # edge of observed space: this is what the mask must remove.
    verts, _, _, _ = marching_cubes(m.tsdf, level=0.0)
    raw_dev = np.abs(plane_sdf(m.spec.origin_array + (verts + 0.5) * v))
    assert raw_dev.max() > m.truncation_m - 1.5 * v


def test_cube_mask_far_corner_convention():
    w = np.ones((5, 5, 5), np.float32)
    w[2, 2, 2] = 0.0
    mask = cube_mask(w, 0.5)
    assert not mask[0].any() and not mask[:, 0].any() and not mask[:, :, 0].any()
    # cubes with origin corner in {1, 2}^3 contain voxel (2, 2, 2): their far corners are {2, 3}^3
    for i in range(4):
        for j in range(4):
            for k in range(4):
                assert mask[i + 1, j + 1, k + 1] == (not ({i, j, k} <= {1, 2}))
    # and scikit-image reads it that way: a surface through the low-weight voxel's cubes is cut there
    x = np.arange(5, dtype=np.float32)[:, None, None] * np.ones((1, 5, 5), np.float32)
    spec = GridSpec((0.0, 0.0, 0.0), 1.0, (5, 5, 5))
    full = extract_mesh((x - 2.2, np.ones_like(w), spec, 3.0), min_weight=0.5)
    cut = extract_mesh((x - 2.2, w, spec, 3.0), min_weight=0.5)
    near = lambda mm: np.all(np.abs(mm.vertices[:, 1:] - 2.5) < 1.0, axis=1)  # noqa: E731
    assert near(full).any() and not (near(cut) & (np.abs(cut.vertices[:, 1:] - 2.5).max(axis=1) < 0.99)).any()


def test_clipped_sign_change_makes_no_surface():
    spec = GridSpec((0.0, 0.0, 0.0), 0.1, (6, 4, 4))
    trunc = 0.3
    step = np.where(np.arange(6)[:, None, None] < 3, trunc, -trunc) * np.ones((1, 4, 4))
    w = np.ones(spec.shape, np.float32)
    assert len(extract_mesh((step.astype(np.float32), w, spec, trunc)).faces) == 0
    soft = (step * 0.1).astype(np.float32)
    mesh = extract_mesh((soft, w, spec, trunc))
    assert len(mesh.faces) > 0
    np.testing.assert_allclose(mesh.vertices[:, 0], 0.3, atol=1e-6)  # midway between centres 0.25 and 0.35


def test_mesh_sources_and_box_agree(tmp_path):
    m, _ = plane_map()
    lo, hi = m.observed_bounds()
    full = extract_mesh(m)
    from_sub = extract_mesh(m.extract(lo, hi))
    from_tuple = extract_mesh((m.tsdf, m.weight, m.spec, m.truncation_m))
    assert len(from_sub.faces) == len(full.faces) == len(from_tuple.faces)
    np.testing.assert_allclose(np.sort(from_sub.vertices, axis=0), np.sort(full.vertices, axis=0), atol=1e-9)
    part = extract_mesh(m, lo_index=lo, hi_index=(hi[0], (lo[1] + hi[1]) // 2, hi[2]))
    assert 0 < len(part.faces) < len(full.faces)
    assert len(extract_mesh(TsdfMap(m.spec, m.config)).faces) == 0
    path = tmp_path / "plane.ply"
    write_ply(full, str(path))
    back = trimesh.load(str(path), process=False)
    assert len(back.faces) == len(full.faces)
    np.testing.assert_allclose(back.vertices, full.vertices, atol=1e-5)


def test_mesh_min_weight_trades_coverage():
    # camera at the origin, 1 frame: the wall at 4 m has weight 1/16 < W_th but >= mesh_min_weight
    T = camera_pose((0.0, 0.0, 0.0), 0.0)
    m, _ = plane_map(poses=[T])
    assert len(extract_mesh(m).faces) > 0
    assert len(extract_mesh(m, min_weight=m.config.w_th).faces) == 0
