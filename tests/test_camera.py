"""Simulated depth camera: analytic depth oracles, range rules, stereo noise statistics, odometry drift."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fleetscan.common.config import CameraConfig, PoseDriftConfig, StereoNoiseConfig
from fleetscan.common.errors import ConfigError, InputDataError, SceneError
from fleetscan.common.geometry import camera_pose
from fleetscan.sims import camera as camera_module
from fleetscan.sims.camera import (
    DepthCamera, EmbreeBackend, OdometryDrift, RasterBackend, TrimeshBackend, add_stereo_noise, apply_range_limits,
    camera_pose_for_body, make_backend, normalized_box_blur, stereo_sigma_m, validate_rigid_transform,
)

SMALL = CameraConfig(hfov_deg=90.0, vfov_deg=60.0, focal_px=40.0, min_range_m=1.6, max_range_m=8.0)
EXACT = StereoNoiseConfig(enabled=False)
NOISY = StereoNoiseConfig(enabled=True)


def square(center_W, normal_W, half_size_m: float) -> trimesh.Trimesh:
    """Two-triangle square centred at ``center_W`` with unit normal ``normal_W``."""
    n = np.asarray(normal_W, float)
    n = n / np.linalg.norm(n)
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = np.asarray(center_W, float)
    corners = [c + half_size_m * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return trimesh.Trimesh(np.array(corners), [[0, 1, 2], [0, 2, 3]], process=False)


def rays_C(camera: CameraConfig) -> np.ndarray:
    return camera.intrinsics.pixel_rays_C()


def posed(yaw=0.4, pitch=-0.2, p=(1.0, -2.0, 0.5)) -> np.ndarray:
    return camera_pose(np.array(p), yaw, pitch)


# ---------------------------------------------------------------------------
# geometry oracles


def test_fronto_parallel_plane_depth_is_distance_everywhere():
    T = posed()
    dist = 5.0
    mesh = square(T[:3, 3] + dist * T[:3, 2], T[:3, 2], 50.0)
    depth = DepthCamera(mesh, SMALL, EXACT).render(T)
    assert depth.shape == (46, 80) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, dist, rtol=0, atol=2e-5)


def test_tilted_plane_matches_analytic_depth_and_range_rules():
    # plane n_C . x_C = d_C in the camera frame; the ray (x, y, 1) hits it at z = d / (n . r)
    n_C = np.array([0.45, -0.3, 0.84])
    n_C /= np.linalg.norm(n_C)
    d_C = 3.0
    T = posed(yaw=-1.1, pitch=0.3, p=(-3.0, 4.0, 2.0))
    R, p = T[:3, :3], T[:3, 3]
    mesh = square(p + R @ (d_C * n_C), R @ n_C, 200.0)
    depth = DepthCamera(mesh, SMALL, EXACT).render(T)
    z = d_C / (rays_C(SMALL) @ n_C)
    hit = z > 0
    meas = hit & (z >= SMALL.min_range_m) & (z <= SMALL.max_range_m)
    assert meas.sum() > 200 and (hit & (z > SMALL.max_range_m)).sum() > 50  # both cases occur
    np.testing.assert_allclose(depth[meas], z[meas], rtol=2e-6, atol=2e-5)
    assert np.all(np.isinf(depth[hit & (z > SMALL.max_range_m + 1e-3)]))
    assert np.all(np.isnan(depth[hit & (z < SMALL.min_range_m - 1e-3)]))
    assert np.all(np.isposinf(depth[~hit]))


def test_sphere_depth_matches_ray_sphere_intersection():
    T = posed(yaw=0.9, pitch=0.1, p=(2.0, 1.0, 1.0))
    R, p = T[:3, :3], T[:3, 3]
    radius = 1.5
    c_C = np.array([0.4, -0.2, 4.0])
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    mesh.apply_translation(p + R @ c_C)
    depth = DepthCamera(mesh, SMALL, EXACT).render(T)
    r = rays_C(SMALL)
    # |t r - c|^2 = radius^2  ->  t^2 (r.r) - 2 t (r.c) + |c|^2 - radius^2 = 0, nearer root
    a, b, c = np.sum(r * r, -1), r @ c_C, c_C @ c_C - radius**2
    disc = b * b - a * c
    hit = disc > 0
    z = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    # the icosphere is inscribed in the sphere, so its depth is never smaller; away from
    # the silhouette (cos incidence > 0.3) the facet sag is < 1 mm
    normal = z[..., None] * r - c_C
    cos_inc = np.abs(np.sum(normal * r, -1)) / (radius * np.linalg.norm(r, axis=-1))
    inner = hit & (cos_inc > 0.3)
    assert inner.sum() > 300
    err = depth[inner] - z[inner]
    assert err.min() > -1e-5 and err.max() < 2e-3
    assert np.all(np.isposinf(depth[~hit]))  # rays that miss the sphere see nothing
    silhouette = hit & ~inner
    assert np.all(np.isfinite(depth[silhouette]) | np.isposinf(depth[silhouette]))


def test_nothing_in_view_is_inf_and_too_near_is_nan_never_zero():
    T = posed()
    behind = square(T[:3, 3] - 3.0 * T[:3, 2], -T[:3, 2], 10.0)
    depth = DepthCamera(behind, SMALL, EXACT).render(T)
    assert np.all(np.isposinf(depth))
    near = square(T[:3, 3] + 1.0 * T[:3, 2], T[:3, 2], 10.0)
    far_wall = square(T[:3, 3] + 5.0 * T[:3, 2], T[:3, 2], 50.0)
    scene = trimesh.util.concatenate([near, far_wall])
    depth = DepthCamera(scene, SMALL, EXACT).render(T)
    # the near square (1 m < min range) hides the wall: NaN, not the wall behind it
    r = rays_C(SMALL)
    inside = (np.abs(r[..., 0]) < 10.0 - 1e-3) & (np.abs(r[..., 1]) < 10.0 - 1e-3)
    assert np.all(np.isnan(depth[inside]))
    for noise, rng in ((EXACT, None), (NOISY, np.random.default_rng(3))):
        touching = square(T[:3, 3] + 1e-9 * T[:3, 2], T[:3, 2], 10.0)
        img = DepthCamera(trimesh.util.concatenate([touching, far_wall]), SMALL, noise).render(T, rng)
        assert not np.any(img == 0.0)


@settings(max_examples=25, deadline=None)
@given(dist=st.floats(0.3, 12.0), yaw=st.floats(-math.pi, math.pi), pitch=st.floats(-1.2, 1.2))
def test_plane_range_rules_property(dist, yaw, pitch):
    # float32 casting makes the exact range boundary ambiguous
    assume(min(abs(dist - SMALL.min_range_m), abs(dist - SMALL.max_range_m)) > 1e-3)
    T = camera_pose(np.array([3.0, -7.0, 1.0]), yaw, pitch)
    mesh = square(T[:3, 3] + dist * T[:3, 2], T[:3, 2], 100.0)
    depth = DepthCamera(mesh, SMALL, EXACT).render(T)
    if dist < SMALL.min_range_m:
        assert np.all(np.isnan(depth))
    elif dist > SMALL.max_range_m:
        assert np.all(np.isposinf(depth))
    else:
        np.testing.assert_allclose(depth, dist, rtol=2e-6, atol=2e-5)


def test_backends_agree_on_sphere():
    T = posed()
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.2)
    mesh.apply_translation(T[:3, 3] + 4.0 * T[:3, 2] + 0.5 * T[:3, 0])
    ref = DepthCamera(mesh, SMALL, EXACT, backend="embree").render(T)
    others = [TrimeshBackend(mesh)]
    try:
        from fleetscan.sims.camera import Open3DBackend

        others.append(Open3DBackend(mesh))
    except ConfigError:
        pass  # open3d is an optional bench dependency
    for backend in others:
        img = DepthCamera(mesh, SMALL, EXACT, backend=backend).render(T)
        np.testing.assert_array_equal(np.isfinite(img), np.isfinite(ref), err_msg=backend.name)
        np.testing.assert_array_equal(np.isnan(img), np.isnan(ref), err_msg=backend.name)
        fin = np.isfinite(ref)
        np.testing.assert_allclose(img[fin], ref[fin], atol=1e-4, err_msg=backend.name)


def test_inside_closed_room_every_pixel_sees_the_wall_threads_agree():
    # a closed bumpy room of radius 4-6 m around the camera: no ray may leak (+inf) or be NaN
    room = trimesh.creation.uv_sphere(radius=1.0, count=[40, 40])
    v = room.vertices
    room.vertices = v * (5.0 + 0.8 * np.sin(5 * v[:, 0]) * np.cos(3 * v[:, 1]))[:, None]
    cam = CameraConfig(focal_px=80.0)  # 160 x 92 px: above the single-call threshold of EmbreeBackend
    threaded = DepthCamera(room, cam, EXACT, backend=EmbreeBackend(room, n_threads=2))
    serial = DepthCamera(room, cam, EXACT, backend=EmbreeBackend(room, n_threads=1))
    for yaw, pitch in ((0.0, 0.0), (2.0, 0.7), (-2.5, -1.0)):
        T = camera_pose(np.array([0.3, -0.2, 0.1]), yaw, pitch)
        depth = threaded.render(T)
        assert np.all(np.isfinite(depth)) and depth.min() > cam.min_range_m and depth.max() < 6.5
        np.testing.assert_array_equal(depth, serial.render(T))


def test_full_size_smoke_with_noise():
    cam = CameraConfig()
    T = posed()
    dist = 5.0
    mesh = square(T[:3, 3] + dist * T[:3, 2], T[:3, 2], 50.0)
    depth = DepthCamera(mesh, cam, NOISY).render(T, np.random.default_rng(0))
    assert depth.shape == (434, 752) and depth.dtype == np.float32
    assert np.all(np.isfinite(depth))
    sigma = stereo_sigma_m(dist, NOISY.disparity_error_px, cam.focal_px, NOISY.baseline_m)
    interior = depth[1:-1, 1:-1] - dist
    assert abs(interior.mean()) < 0.01 * sigma
    assert interior.std() == pytest.approx(sigma / 3.0, rel=0.05)


# ---------------------------------------------------------------------------
# stereo noise


@pytest.mark.parametrize("z_m", [2.0, 4.0, 6.0, 8.0])
def test_unblurred_noise_std_matches_sigma_of_z(z_m):
    depth = np.full((200, 200), z_m, dtype=np.float32)
    noisy = add_stereo_noise(depth, NOISY, 376.0, np.random.default_rng(int(z_m)), blur=False)
    sigma = stereo_sigma_m(z_m, NOISY.disparity_error_px, 376.0, NOISY.baseline_m)
    assert sigma == pytest.approx(0.1 * z_m**2 / (376.0 * 0.11))
    err = noisy - z_m
    assert abs(err.mean()) < 4 * sigma / 200  # 4 standard errors
    assert err.std() == pytest.approx(sigma, rel=0.03)


@pytest.mark.parametrize("z_m", [3.0, 7.0])
def test_box_blur_of_iid_noise_divides_std_by_three(z_m):
    depth = np.full((240, 240), z_m, dtype=np.float32)
    noisy = add_stereo_noise(depth, NOISY, 376.0, np.random.default_rng(11), blur=True)
    sigma = stereo_sigma_m(z_m, NOISY.disparity_error_px, 376.0, NOISY.baseline_m)
    interior = noisy[1:-1, 1:-1] - z_m
    assert interior.std() == pytest.approx(sigma / 3.0, rel=0.04)


def test_noise_leaves_invalid_pixels_and_skips_them_in_blur():
    depth = np.full((20, 30), 4.0)
    depth[5, 5] = np.nan
    depth[10, 12] = np.inf
    depth[:, 25:] = np.inf
    noisy = add_stereo_noise(depth, NOISY, 376.0, np.random.default_rng(0))
    assert np.isnan(noisy[5, 5]) and np.isposinf(noisy[10, 12]) and np.all(np.isposinf(noisy[:, 25:]))
    assert np.all(np.isfinite(noisy[np.isfinite(depth)]))


def brute_force_blur(depth: np.ndarray, k: int) -> np.ndarray:
    h, w = depth.shape
    out = depth.copy()
    half = k // 2
    for r in range(h):
        for c in range(w):
            if np.isfinite(depth[r, c]):
                win = depth[max(0, r - half):r + half + 1, max(0, c - half):c + half + 1]
                out[r, c] = win[np.isfinite(win)].mean()
    return out


@pytest.mark.parametrize("k", [1, 3, 5])
def test_normalized_box_blur_matches_brute_force(k):
    rng = np.random.default_rng(k)
    depth = rng.uniform(2.0, 6.0, size=(17, 23))
    depth[rng.random(depth.shape) < 0.2] = np.nan
    depth[rng.random(depth.shape) < 0.1] = np.inf
    out = normalized_box_blur(depth, k)
    ref = brute_force_blur(depth, k)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(depth))
    np.testing.assert_array_equal(np.isposinf(out), np.isposinf(depth))
    fin = np.isfinite(depth)
    np.testing.assert_allclose(out[fin], ref[fin], rtol=1e-12)


def test_normalized_box_blur_hand_case():
    depth = np.array([[1.0, 2.0, np.nan], [4.0, np.inf, 6.0], [7.0, 8.0, 9.0]])
    out = normalized_box_blur(depth, 3)
    assert out[1, 1] == np.inf and np.isnan(out[0, 2])
    assert out[0, 0] == pytest.approx((1 + 2 + 4) / 3)
    assert out[2, 2] == pytest.approx((6 + 8 + 9) / 3)
    assert out[1, 0] == pytest.approx((1 + 2 + 4 + 7 + 8) / 5)
    with pytest.raises(ConfigError):
        normalized_box_blur(depth, 2)


def test_range_rules_after_noise():
    depth = np.array([[1.0, 1.6, 5.0, 8.0, 9.0, -1.0, 0.0, np.nan, np.inf]])
    out = apply_range_limits(depth, 1.6, 8.0)
    assert out.dtype == np.float32
    assert np.isnan(out[0, [0, 5, 6, 7]]).all()
    assert np.isposinf(out[0, [4, 8]]).all()
    np.testing.assert_array_equal(out[0, 1:4], np.float32([1.6, 5.0, 8.0]))
    # a surface just inside max range pushed beyond it by noise becomes +inf, never > max
    T = posed()
    wall = square(T[:3, 3] + 7.95 * T[:3, 2], T[:3, 2], 50.0)
    img = DepthCamera(wall, SMALL, NOISY).render(T, np.random.default_rng(1))
    assert np.isposinf(img).any() and np.isfinite(img).any()
    assert np.nanmax(img[np.isfinite(img)]) <= SMALL.max_range_m


def test_seeding_and_noise_switch():
    T = posed()
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    mesh.apply_translation(T[:3, 3] + 5.0 * T[:3, 2])
    noisy = DepthCamera(mesh, SMALL, NOISY)
    a = noisy.render(T, np.random.default_rng(42))
    b = noisy.render(T, np.random.default_rng(42))
    c = noisy.render(T, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    fin = np.isfinite(a) & np.isfinite(c)
    assert np.any(a[fin] != c[fin])
    with pytest.raises(ConfigError, match="rng"):
        noisy.render(T, None)
    exact = DepthCamera(mesh, SMALL, EXACT)
    np.testing.assert_array_equal(exact.render(T), exact.render(T, np.random.default_rng(5)))
    np.testing.assert_array_equal(exact.render(T), noisy.render_exact(T))


# ---------------------------------------------------------------------------
# validation and poses


def test_pose_validation():
    mesh = square([5.0, 0.0, 0.0], [1.0, 0.0, 0.0], 10.0)
    cam = DepthCamera(mesh, SMALL, EXACT)
    good = camera_pose(np.zeros(3), 0.0)
    bad_nan = good.copy()
    bad_nan[0, 3] = np.nan
    scaled = good.copy()
    scaled[:3, :3] *= 1.01
    mirrored = good.copy()
    mirrored[:3, 0] *= -1
    bottom = good.copy()
    bottom[3, 0] = 0.5
    for T, msg in ((bad_nan, "non-finite"), (scaled, "rigid"), (mirrored, "rigid"), (bottom, "last row"),
                   (good[:3], "shape")):
        with pytest.raises(InputDataError, match=msg):
            cam.render(T)
    np.testing.assert_array_equal(validate_rigid_transform(good), good)


def test_bad_scene_and_backend():
    with pytest.raises(SceneError):
        DepthCamera(trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), int)), SMALL, EXACT)
    with pytest.raises(SceneError):
        EmbreeBackend(trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]], process=False))
    with pytest.raises(ConfigError, match="unknown ray-casting backend"):
        DepthCamera(square([5, 0, 0], [1, 0, 0], 1.0), SMALL, EXACT, backend="povray")


def test_camera_pose_for_body():
    cam = CameraConfig(mount_height_m=0.4, pitch_rad=0.25)
    T = camera_pose_for_body([1.0, 2.0, 0.0], 0.7, cam)
    np.testing.assert_allclose(T, camera_pose(np.array([1.0, 2.0, 0.4]), 0.7, 0.25))
    # forward axis: along the yaw, tilted up by the pitch
    np.testing.assert_allclose(T[:3, 2], [math.cos(0.7) * math.cos(0.25), math.sin(0.7) * math.cos(0.25),
                                          math.sin(0.25)], atol=1e-12)
    with pytest.raises(InputDataError):
        camera_pose_for_body([1.0, np.inf, 0.0], 0.0, cam)


# ---------------------------------------------------------------------------
# odometry drift


def run_drift(cfg, seed, step_m, n_steps, direction=(1.0, 0.0, 0.0)):
    drift = OdometryDrift(cfg, np.random.default_rng(seed))
    d = np.asarray(direction, float)
    for k in range(n_steps + 1):
        est, est_yaw = drift.update(k * step_m * d, 0.0)
    return est - n_steps * step_m * d, est_yaw


def test_drift_disabled_and_standing_still_is_zero():
    off = OdometryDrift(PoseDriftConfig(enabled=False), None)
    for k in range(5):
        est, yaw = off.update([k, 0.0, 0.0], 0.3 * k)
        np.testing.assert_array_equal(est, [k, 0.0, 0.0])
        assert yaw == 0.3 * k
    on = OdometryDrift(PoseDriftConfig(enabled=True, position_sigma_per_m=0.05, yaw_sigma_rad_per_m=0.01),
                       np.random.default_rng(0))
    for _ in range(20):
        est, yaw = on.update([2.0, 3.0, 1.0], 1.0)  # rotating in place does not drift either
        np.testing.assert_array_equal(est, [2.0, 3.0, 1.0])
        assert yaw == 1.0
    on.update([4.0, 3.0, 1.0], 1.0)
    err = on.position_error_W.copy()
    assert np.linalg.norm(err) > 0
    for _ in range(10):
        on.update([4.0, 3.0, 1.0], 1.0)
    np.testing.assert_array_equal(on.position_error_W, err)  # stopped: the error stays put
    with pytest.raises(ConfigError):
        OdometryDrift(PoseDriftConfig(enabled=True), None)
    with pytest.raises(InputDataError):
        on.update([np.nan, 0.0, 0.0], 0.0)


def test_drift_grows_with_distance_independent_of_update_rate():
    cfg = PoseDriftConfig(enabled=True, position_sigma_per_m=0.02, yaw_sigma_rad_per_m=0.0)
    runs = 300
    err_short = np.array([run_drift(cfg, s, 0.5, 4)[0] for s in range(runs)])  # 2 m
    err_long = np.array([run_drift(cfg, s, 0.5, 36)[0] for s in range(runs)])  # 18 m
    err_long_coarse = np.array([run_drift(cfg, 10_000 + s, 3.0, 6)[0] for s in range(runs)])  # 18 m, 6 updates
    # Brownian in arc length: per-axis variance sigma^2 * L
    for err, length in ((err_short, 2.0), (err_long, 18.0), (err_long_coarse, 18.0)):
        var = np.mean(err**2)
        assert var == pytest.approx(cfg.position_sigma_per_m**2 * length, rel=0.15)
    assert np.mean(err_long**2) > 5 * np.mean(err_short**2)


def test_heading_drift_turns_into_lateral_error_growing_with_distance():
    cfg = PoseDriftConfig(enabled=True, position_sigma_per_m=0.0, yaw_sigma_rad_per_m=0.01)
    runs = 200
    e10 = [run_drift(cfg, s, 1.0, 10) for s in range(runs)]
    e40 = [run_drift(cfg, s, 1.0, 40) for s in range(runs)]
    lat10 = np.std([e[0][1] for e in e10])
    lat40 = np.std([e[0][1] for e in e40])
    yaw40 = np.std([e[1] for e in e40])
    assert yaw40 == pytest.approx(cfg.yaw_sigma_rad_per_m * math.sqrt(40.0), rel=0.15)
    assert lat40 > 4 * lat10  # integrated heading error: lateral std ~ L^1.5
    assert all(abs(e[0][2]) == 0.0 for e in e40)  # yaw error does not move the estimate vertically


@pytest.mark.parametrize("blur_px", [1, 3, 5])
def test_fused_noisy_render_equals_the_chained_steps(blur_px):
    """DepthCamera.render's fused kernel is bit-identical to range rules -> noise -> blur -> range rules."""
    import trimesh

    from fleetscan.common.config import CameraConfig, StereoNoiseConfig
    from fleetscan.common.geometry import camera_pose
    from fleetscan.sims.camera import DepthCamera, add_stereo_noise, apply_range_limits

    box = trimesh.creation.box(extents=(2.0, 6.0, 3.0))
    box.apply_translation((4.0, 0.0, 0.0))
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    sphere.apply_translation((2.0, 0.8, 0.3))
    cam_cfg = CameraConfig(focal_px=40.0, min_range_m=1.5, max_range_m=4.0)
    noise = StereoNoiseConfig(disparity_error_px=2.0, blur_kernel_px=blur_px)
    cam = DepthCamera(trimesh.util.concatenate([box, sphere]), cam_cfg, noise)
    T = camera_pose([0.0, 0.0, 0.0], 0.1, 0.05)
    fused = cam.render(T, np.random.default_rng(3))
    exact = cam.render_exact(T)
    chained = apply_range_limits(add_stereo_noise(exact, noise, cam_cfg.focal_px, np.random.default_rng(3)),
                                 cam_cfg.min_range_m, cam_cfg.max_range_m)
    assert np.isnan(exact).any() and np.isinf(exact).any() and np.isfinite(exact).any()
    np.testing.assert_array_equal(fused, chained)


# ---------------------------------------------------------------------------
# the raster backend (default) against Embree and watertightness oracles


def clutter_scene() -> trimesh.Trimesh:
    """Boxes, spheres and cylinders on a 200 m ground quad that passes under and behind every camera."""
    parts = [square([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 100.0)]
    rng = np.random.default_rng(7)
    for _ in range(12):
        kind = rng.integers(3)
        if kind == 0:
            m = trimesh.creation.box(extents=rng.uniform(0.3, 3.0, 3))
        elif kind == 1:
            m = trimesh.creation.icosphere(subdivisions=2, radius=float(rng.uniform(0.3, 1.5)))
        else:
            m = trimesh.creation.cylinder(radius=float(rng.uniform(0.1, 0.8)), height=float(rng.uniform(1, 5)))
        m.apply_transform(trimesh.transformations.random_rotation_matrix(rng.random(3)))
        m.apply_translation(np.r_[rng.uniform(-6, 6, 2), rng.uniform(0.5, 3.0)])
        parts.append(m)
    return trimesh.util.concatenate(parts)


def test_raster_matches_embree_on_clutter_including_triangles_behind_the_camera():
    mesh = clutter_scene()
    cam = CameraConfig(focal_px=60.0, min_range_m=0.5, max_range_m=12.0)  # 120 x 69 px
    raster = DepthCamera(mesh, cam, EXACT, backend="raster")
    embree = DepthCamera(mesh, cam, EXACT, backend="embree")
    assert raster.backend.name == "raster" and embree.backend.name == "embree"
    for k, (yaw, pitch) in enumerate([(0.0, -0.3), (1.3, -0.8), (2.9, 0.1), (-2.0, -1.2), (-0.7, -0.05)]):
        T = camera_pose(np.array([-7.0 + 3.5 * k, 8.0 - 4.0 * k, 1.5 + 0.4 * k]), yaw, pitch)
        a, b = raster.render(T), embree.render(T)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_array_equal(np.isposinf(a), np.isposinf(b))
        fin = np.isfinite(a)
        assert fin.mean() > 0.3 and np.isnan(a).mean() < 0.5
        # Embree intersects in float32 (mesh shifted to its centre); the raster in float64
        np.testing.assert_allclose(a[fin], b[fin], rtol=2e-6, atol=1e-5)


def test_raster_is_watertight_on_shared_edges_through_pixel_centres():
    # A fronto-parallel two-triangle wall whose shared diagonal x_C = y_C runs exactly through a
    # line of pixel centres (W - H even, so (u + 0.5 - cx) == (v + 0.5 - cy) for u - v = cx - cy).
    cam = CameraConfig(hfov_deg=90.0, vfov_deg=60.0, focal_px=40.0, min_range_m=0.5, max_range_m=8.0)
    intr = cam.intrinsics
    assert (intr.width_px - intr.height_px) % 2 == 0
    T = np.eye(4)
    half = 20.0
    v = np.array([[-half, -half, 4.0], [half, -half, 4.0], [half, half, 4.0], [-half, half, 4.0]])
    for faces in ([[0, 1, 2], [0, 2, 3]], [[0, 1, 2], [2, 3, 0]], [[2, 1, 0], [0, 2, 3]]):
        wall = trimesh.Trimesh(v, faces, process=False)
        depth = DepthCamera(wall, cam, EXACT, backend="raster").render(T)
        np.testing.assert_array_equal(depth, np.float32(4.0))
    # the closed bumpy room of the Embree test: no ray may leak
    room = trimesh.creation.uv_sphere(radius=1.0, count=[40, 40])
    room.vertices = room.vertices * (5.0 + 0.8 * np.sin(5 * room.vertices[:, 0])
                                     * np.cos(3 * room.vertices[:, 1]))[:, None]
    cam = CameraConfig(focal_px=80.0)
    raster = DepthCamera(room, cam, EXACT, backend=RasterBackend(room))
    embree = DepthCamera(room, cam, EXACT, backend="embree")
    for yaw, pitch in ((0.0, 0.0), (2.0, 0.7), (-2.5, -1.0), (0.3, 1.5)):
        T = camera_pose(np.array([0.3, -0.2, 0.1]), yaw, pitch)
        depth = raster.render(T)
        assert np.all(np.isfinite(depth)) and depth.min() > cam.min_range_m and depth.max() < 6.5
        np.testing.assert_allclose(depth, embree.render(T), rtol=2e-6)


def test_auto_backend_is_raster_for_small_meshes_and_embree_for_large(monkeypatch):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    assert make_backend("auto", mesh).name == "raster"
    assert DepthCamera(mesh, SMALL, EXACT).backend.name == "raster"
    monkeypatch.setattr(camera_module, "RASTER_MAX_FACES", len(mesh.faces) - 1)
    assert make_backend("auto", mesh).name == "embree"
    with pytest.raises(ConfigError, match="unknown ray-casting backend"):
        make_backend("rasterr", mesh)


def test_noise_draws_one_normal_per_finite_pixel():
    # The stream consumed from the rng is one float64 standard normal per finite exact pixel, in
    # row-major order: sky and too-near pixels consume nothing.
    T = posed()
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.5)
    mesh.apply_translation(T[:3, 3] + 5.0 * T[:3, 2])
    cam = DepthCamera(mesh, SMALL, NOISY)
    exact = cam.render_exact(T)
    n_finite = int(np.isfinite(exact).sum())
    assert 0 < n_finite < exact.size
    rng = np.random.default_rng(9)
    cam.render(T, rng)
    ref = np.random.default_rng(9)
    ref.standard_normal(n_finite)
    assert rng.bit_generator.state == ref.bit_generator.state
    # and the draws land on the finite pixels in row-major order (unblurred: z + sigma(z) g)
    unblurred = add_stereo_noise(exact, NOISY, SMALL.focal_px, np.random.default_rng(9), blur=False)
    g = np.random.default_rng(9).standard_normal(n_finite)
    z = exact[np.isfinite(exact)].astype(np.float64)
    sigma = stereo_sigma_m(z, NOISY.disparity_error_px, SMALL.focal_px, NOISY.baseline_m)
    np.testing.assert_allclose(unblurred[np.isfinite(exact)], z + sigma * g, rtol=1e-12)
