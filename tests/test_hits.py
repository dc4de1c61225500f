"""Surface returns (``TsdfMap.hits``): counting, fusion, the patch codec, and motion safety near thin structures."""
from __future__ import annotations

import math
import struct
import zlib
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetscan.agent.checks import known_free_segment, obstacle_check
from fleetscan.agent.mapping import codec
from fleetscan.agent.mapping.codec import decode_subvolume, encode_patch
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import MotionRule, free_cells
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import MAX_HITS, SubVolume, TsdfMap, fuse_into
from fleetscan.agent.planning.pipeline import MissionPlanner
from fleetscan.common.config import CameraConfig, PlannerConfig, StereoNoiseConfig, TsdfConfig
from fleetscan.common.errors import ConfigError, DecodeError, InputDataError
from fleetscan.common.geometry import camera_pose, yaw_pitch_from_direction
from fleetscan.sims.camera import DepthCamera

VOXEL = 0.3
PHI_BAND = 0.5 * math.sqrt(3) * VOXEL  # PlannerConfig.obstacle_max_phi_vox's default, in metres
CAM = CameraConfig(hfov_deg=90.0, vfov_deg=60.0, focal_px=120.0, min_range_m=0.5, max_range_m=8.0)
#: voxel centres at -5.85 + 0.3 i: x = 0 and z = 0 lie half-way between two layers of centres
ORIGIN = (-6.0, -6.0, -3.0)


def _map(shape=(40, 40, 20)) -> TsdfMap:
    return TsdfMap(GridSpec(ORIGIN, VOXEL, shape), TsdfConfig(voxel_m=VOXEL, truncation_vox=3.0))


def _orbit_poses(n: int = 24):
    """Cameras 4-5 m around the y axis, looking at it from every side."""
    for a in np.linspace(0.0, 2.0 * np.pi, n, endpoint=False):
        for lift in (-0.5, 0.0, 0.5):
            p = np.array([4.0 * np.cos(a), 0.7 * np.sin(3 * a), 3.6 * np.sin(a) + lift])
            yaw, pitch = yaw_pitch_from_direction(-p)
            yield camera_pose(p, yaw, pitch)


def _scanned_beam(noise: StereoNoiseConfig) -> tuple[TsdfMap, trimesh.Trimesh]:
    """A 0.12 x 0.12 m beam along y on the axis, between voxel-centre layers, seen from all around."""
    beam = trimesh.creation.box(extents=(0.12, 8.0, 0.12))
    cam = DepthCamera(beam, CAM, noise)
    m = _map()
    rng = np.random.default_rng(3)
    for T in _orbit_poses():
        m.integrate(cam.render(T, rng), CAM.intrinsics, T, CAM.max_range_m)
    return m, beam


@pytest.fixture(scope="module")
def exact_beam():
    return _scanned_beam(StereoNoiseConfig(enabled=False))


# ---------------------------------------------------------------------------
# counting


def test_a_fronto_parallel_plane_puts_every_return_in_one_voxel_layer():
    """Camera on the grid's z axis looking down -z... here: along +x at a wall 3.05 m away (analytic)."""
    m = _map()
    T = camera_pose(np.array([-3.0, 0.1, 0.05]), 0.0, 0.0)  # looks along +x
    intr = CAM.intrinsics
    depth = np.full((intr.height_px, intr.width_px), 3.05, np.float32)  # wall at x = 0.05
    depth[:5, :] = np.nan  # invalid pixels are no return
    depth[:, :3] = np.inf  # nothing within range: no return
    m.integrate(depth, intr, T, CAM.max_range_m)
    i_wall = int(math.floor((0.05 - ORIGIN[0]) / VOXEL))
    hit = np.argwhere(m.hits > 0)
    assert hit.size and np.all(hit[:, 0] == i_wall)
    # every finite pixel whose end point lies in the grid is counted once (the wall fills the grid's y, z range
    # only partly: count the end points that land inside)
    v, u = np.mgrid[0:intr.height_px, 0:intr.width_px]
    y = 0.1 - (u + 0.5 - intr.cx) / intr.focal_px * 3.05  # camera x = world -y for yaw 0
    z = 0.05 - (v + 0.5 - intr.cy) / intr.focal_px * 3.05  # camera y = world -z
    valid = np.isfinite(depth) & (y >= ORIGIN[1]) & (y < ORIGIN[1] + 40 * VOXEL) \
        & (z >= ORIGIN[2]) & (z < ORIGIN[2] + 20 * VOXEL)
    assert int(m.hits.sum()) == int(valid.sum())
    assert np.all(m.weight[m.hits > 0] > 0)  # a return is only counted in an observed voxel


def test_counts_saturate_and_the_result_box_holds_them():
    m = _map()
    T = camera_pose(np.array([-3.0, 0.0, 0.0]), 0.0, 0.0)
    intr = CAM.intrinsics
    depth = np.full((intr.height_px, intr.width_px), 3.1, np.float32)
    for _ in range(3):
        res = m.integrate(depth, intr, T, CAM.max_range_m)
        hit = np.argwhere(m.hits > 0)
        assert np.all(hit >= res.lo_index) and np.all(hit < res.hi_index)
    assert m.hits.max() == MAX_HITS  # ~13 returns per voxel face and frame at 3 m, far more in the middle
    assert m.memory_bytes == m.tsdf.nbytes + m.weight.nbytes + m.hits.nbytes


# ---------------------------------------------------------------------------
# the reason: a beam thinner than a voxel vanishes from the TSDF


def test_a_thin_beam_is_invisible_to_the_tsdf_and_an_obstacle_with_its_returns(exact_beam):
    m, _ = exact_beam
    near = (slice(19, 21), 20, slice(9, 11))  # the four centres 0.15 m from the beam axis (0.09 m from its faces)
    assert np.all(m.weight[near] > 1.0)  # well observed ...
    assert np.all(m.tsdf[near] > PHI_BAND)  # ... as free space: the rays through these centres miss the beam
    tsdf_rule = MotionRule(0.01, PHI_BAND)
    tsdf_only = free_cells(m.tsdf, m.weight, 0.3, unknown_is_obstacle=False, rule=tsdf_rule)
    assert np.all(tsdf_only[near])
    unfiltered = MotionRule(0.01, PHI_BAND, min_hits=2)
    with_hits = free_cells(m.tsdf, m.weight, 0.3, False, unfiltered, m.hits)
    assert not np.any(with_hits[near])
    through = np.array([[-3.0, 0.0, 0.05], [3.0, 0.0, 0.05]])  # a path straight through the beam
    blocked, d = obstacle_check(through, m.tsdf, m.weight, m.spec, 1.0, tsdf_rule, None, m.hits)
    assert not blocked and d == math.inf
    blocked, d = obstacle_check(through, m.tsdf, m.weight, m.spec, 1.0, unfiltered, None, m.hits)
    assert blocked and d <= 0.5 * math.sqrt(3) * VOXEL
    assert known_free_segment(through[0], through[1], m.tsdf, m.weight, 0.3, m.spec, 0.5)
    assert not known_free_segment(through[0], through[1], m.tsdf, m.weight, 0.3, m.spec, 0.5, unfiltered, m.hits)
    # the option off restores the TSDF-only rule
    assert np.array_equal(free_cells(m.tsdf, m.weight, 0.3, False, MotionRule(0.01, PHI_BAND, 0), m.hits),
                          tsdf_only)
    # and the flying-pixel filter (returns count where phi < 0.94 truncation, the default) keeps the beam
    rule = MissionPlanner.motion_rule(SimpleNamespace(config=PlannerConfig(obstacle_max_phi_vox=PHI_BAND / VOXEL,
                                                                          obstacle_min_weight=0.01)), m)
    assert rule.hits_max_phi_m == pytest.approx(0.94 * m.truncation_m) and rule.min_hits == 2
    assert not np.any(free_cells(m.tsdf, m.weight, 0.3, False, rule, m.hits)[near])
    assert obstacle_check(through, m.tsdf, m.weight, m.spec, 1.0, rule, None, m.hits)[0]
    assert not known_free_segment(through[0], through[1], m.tsdf, m.weight, 0.3, m.spec, 0.5, rule, m.hits)


def test_returns_in_voxels_seen_free_all_the_way_are_flying_pixels():
    """A voxel whose rays all saw free space to the truncation distance (phi = +truncation) but that holds
    returns (depths mixed across an edge) is no obstacle with the filter; one seen closer to a surface is."""
    m = _map((9, 9, 9))
    trunc = m.truncation_m
    m.weight[:] = 2.0
    m.tsdf[:] = trunc
    m.hits[4, 4, 4] = 30  # flying pixels in firmly free space
    m.tsdf[4, 4, 6] = 0.7 * trunc  # a thin structure's voxel: some rays through it ended nearby
    m.hits[4, 4, 6] = 30
    rule = MotionRule(0.01, PHI_BAND, 2, PlannerConfig().obstacle_hits_max_phi_trunc * trunc)
    free = free_cells(m.tsdf, m.weight, 0.3, False, rule, m.hits)
    assert free[4, 4, 4] and not free[4, 4, 6]
    assert not free_cells(m.tsdf, m.weight, 0.3, False, MotionRule(0.01, PHI_BAND, 2), m.hits)[4, 4, 4]  # unfiltered
    centre = np.asarray(ORIGIN) + (np.array([4, 4, 4]) + 0.5) * VOXEL
    seg = np.stack([centre - [1.0, 0, 0], centre + [1.0, 0, 0]])
    assert not obstacle_check(seg, m.tsdf, m.weight, m.spec, 0.5, rule, None, m.hits)[0]
    assert obstacle_check(seg + [0, 0, 2 * VOXEL], m.tsdf, m.weight, m.spec, 0.5, rule, None, m.hits)[0]


def test_exact_returns_only_mark_voxels_the_beam_passes_through(exact_beam):
    m, beam = exact_beam
    hit = np.argwhere(m.hits > 0)
    lo = np.asarray(ORIGIN) + hit * VOXEL
    hi = lo + VOXEL
    b_lo, b_hi = beam.bounds
    eps = 1e-4
    overlaps = np.all((lo <= b_hi + eps) & (hi >= b_lo - eps), axis=1)
    assert overlaps.all()
    # and the beam's visible length is marked all along (every voxel column of it within the views)
    ys = np.unique(hit[:, 1])
    assert len(ys) >= 20


def test_noisy_returns_stay_near_the_beam():
    """With the stereo noise and its blur, returns scatter, but not beyond a voxel of the beam here."""
    m, beam = _scanned_beam(StereoNoiseConfig(enabled=True))
    hit = np.argwhere(m.hits >= 2)
    centres = np.asarray(ORIGIN) + (hit + 0.5) * VOXEL
    b_lo, b_hi = beam.bounds
    gap = np.maximum(np.maximum(b_lo - centres, centres - b_hi), 0.0)
    assert np.linalg.norm(gap, axis=1).max() <= 1.5 * math.sqrt(3) * VOXEL
    near = (slice(19, 21), 20, slice(9, 11))
    assert np.all(m.hits[near] >= 2)


def test_a_beam_between_centre_layers_seen_level_is_an_obstacle_by_its_saturated_returns():
    """The case of the paper's Powerplant (one UAV, seed 2, 4900 s): a 0.29 x 0.19 m beam lying between two
    layers of voxel centres, seen from one side, nearly level with it and from 1.6-2.6 m.  The rays through
    both centres of its voxels pass under and over it, so those voxels read free all the way (the
    flying-pixel veto drops their returns), yet every frame ends ~100 returns in each: from 255 they count."""
    beam = trimesh.creation.box(extents=(0.29, 8.0, 0.19))
    beam.apply_translation((0.155, 0.0, -0.025))  # x in [0.01, 0.30], z in [-0.12, 0.07]: centres at -0.15, 0.15
    cam = DepthCamera(beam, CAM, StereoNoiseConfig(enabled=False))
    m = _map()
    pitch = math.radians(-15.0)  # the UAVs' camera tilt; the beam lies 2-5 deg above the level, in view
    for x in (-2.6, -2.3, -2.0, -1.8, -1.6):
        T = camera_pose(np.array([x, 0.0, -0.2]), 0.0, pitch)
        m.integrate(cam.render(T, np.random.default_rng(0)), CAM.intrinsics, T, CAM.max_range_m)
    i = int(math.floor((0.15 - ORIGIN[0]) / VOXEL))
    j = int(math.floor((0.0 - ORIGIN[1]) / VOXEL))
    k_lo, k_hi = (int(math.floor((z - ORIGIN[2]) / VOXEL)) for z in (-0.15, 0.15))
    beam_voxels = (i, j, slice(k_lo, k_hi + 1))
    assert np.all(m.tsdf[beam_voxels] >= 0.94 * m.truncation_m)  # free all the way: the veto applies
    assert np.all(m.hits[beam_voxels] == MAX_HITS)
    cfg = dict(obstacle_max_phi_vox=PHI_BAND / VOXEL, obstacle_min_weight=0.01)
    rule = MissionPlanner.motion_rule(SimpleNamespace(config=PlannerConfig(**cfg)), m)
    old = MissionPlanner.motion_rule(SimpleNamespace(config=PlannerConfig(obstacle_hits_always=0, **cfg)), m)
    assert rule.hits_always == MAX_HITS and old.hits_always == 0
    assert not np.any(free_cells(m.tsdf, m.weight, 0.3, False, rule, m.hits)[beam_voxels])
    assert np.all(free_cells(m.tsdf, m.weight, 0.3, False, old, m.hits)[beam_voxels])
    # the incident: a path ending level with the beam, 0.67 m from its voxels' centres (as the viewpoint was);
    # the ObstacleCheck now stops it
    path = np.array([[-2.6, 0.0, -0.2], [0.15 - 0.67, 0.0, -0.2]])
    blocked, d = obstacle_check(path, m.tsdf, m.weight, m.spec, 1.0, rule, None, m.hits)
    assert blocked and d == pytest.approx(math.sqrt(0.67 ** 2 + 0.15 ** 2 + 0.05 ** 2), abs=1e-6)  # centre y = 0.15
    assert not obstacle_check(path, m.tsdf, m.weight, m.spec, 1.0, old, None, m.hits)[0]
    assert not known_free_segment(path[0], path[1], m.tsdf, m.weight, 0.01, m.spec, 1.0, rule, m.hits)


# ---------------------------------------------------------------------------
# fusion and patches


def test_fusion_adds_counts_and_saturates():
    a = _map((4, 4, 4))
    a.weight[1, 1, 1] = 1.0
    a.hits[1, 1, 1] = 200
    sub = SubVolume(np.array([1, 1, 1]), VOXEL, np.asarray(ORIGIN), a.truncation_m,
                    np.full((2, 2, 2), 0.1, np.float32), np.full((2, 2, 2), 0.5, np.float32),
                    np.array([[[100, 0], [3, 0]], [[0, 0], [0, 7]]], np.uint8))
    a.fuse(sub)
    assert a.hits[1, 1, 1] == MAX_HITS
    assert a.hits[1, 2, 1] == 3 and a.hits[2, 2, 2] == 7 and a.hits[1, 1, 2] == 0
    # without hit arrays the fusion is the TSDF one, counts untouched
    t, w, h = a.tsdf.copy(), a.weight.copy(), a.hits.copy()
    fuse_into(t, w, sub.tsdf, sub.weight, np.array([1, 1, 1]))
    assert np.array_equal(h, a.hits)


def test_a_subvolume_refuses_returns_in_unobserved_voxels_and_bad_arrays():
    t = np.full((2, 2, 2), 0.9, np.float32)
    w = np.zeros((2, 2, 2), np.float32)
    h = np.zeros((2, 2, 2), np.uint8)
    h[0, 0, 0] = 1
    with pytest.raises(InputDataError, match="zero weight"):
        SubVolume(np.zeros(3, np.int64), VOXEL, np.zeros(3), 0.9, t, w, h)
    with pytest.raises(InputDataError, match="uint8"):
        SubVolume(np.zeros(3, np.int64), VOXEL, np.zeros(3), 0.9, t, w, h.astype(np.int16))
    assert SubVolume(np.zeros(3, np.int64), VOXEL, np.zeros(3), 0.9, t, w).hits.sum() == 0


def test_patches_carry_the_returns_to_peers(exact_beam):
    """A robot's closed patches, decoded by a peer, give the peer the same counts as the sender's own map."""
    _, beam = exact_beam
    cam = DepthCamera(beam, CAM, StereoNoiseConfig(enabled=False))
    pm = PatchMap(1, _map(), frames_per_patch=4)
    blobs = []
    for T in _orbit_poses(8):
        pm.integrate(cam.render(T), CAM.intrinsics, T, CAM.max_range_m)
    pm.close_current()
    blobs = [p.blob for p in pm.private.values()]
    assert len(blobs) == 6  # 24 frames, 4 per patch
    peer = _map()
    for b in blobs:
        assert struct.unpack_from("<H", b, 4)[0] == codec.VERSION_3
        peer.fuse(decode_subvolume(b))
    assert peer.hits.sum() > 0
    np.testing.assert_array_equal(peer.hits, pm.fused.hits)


# ---------------------------------------------------------------------------
# codec version 3


def _sub_with_hits(seed: int, shape=(5, 4, 6), p_obs=0.6, p_hit=0.3) -> SubVolume:
    rng = np.random.default_rng(seed)
    w = np.where(rng.random(shape) < p_obs, rng.uniform(0.01, 5.0, shape), 0.0).astype(np.float32)
    t = np.where(w > 0, rng.uniform(-0.9, 0.9, shape), 0.9).astype(np.float32)
    h = np.where((w > 0) & (rng.random(shape) < p_hit), rng.integers(1, 256, shape), 0).astype(np.uint8)
    return SubVolume(np.array([3, -2, 7]), VOXEL, np.asarray(ORIGIN), 0.9, t, w, h)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10 ** 6), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_v3_round_trip_keeps_every_count_exactly(seed, p_obs, p_hit):
    sub = _sub_with_hits(seed, p_obs=p_obs, p_hit=p_hit)
    blob = encode_patch(sub)
    version = struct.unpack_from("<H", blob, 4)[0]
    assert version == (codec.VERSION_3 if sub.hits.any() else codec.VERSION_2)
    out = decode_subvolume(blob)
    dst = _map((20, 20, 20))
    ref = _map((20, 20, 20))
    dst.fuse(out)
    ref.fuse(sub)
    np.testing.assert_array_equal(dst.hits, ref.hits)
    np.testing.assert_array_equal(dst.weight > 0, ref.weight > 0)


def test_a_patch_without_returns_is_the_version_2_blob_of_before():
    sub = _sub_with_hits(1, p_hit=0.0)
    blob = encode_patch(sub)
    assert struct.unpack_from("<H", blob, 4)[0] == codec.VERSION_2
    assert decode_subvolume(blob).hits.sum() == 0


def _reseal(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def test_malformed_version_3_blobs_are_refused():
    blob = encode_patch(_sub_with_hits(5))
    n = codec._HEADER_V3.size
    fields = list(codec._HEADER_V3.unpack_from(blob, 0))
    payload = blob[n:-4]
    raw = zstandard.ZstdDecompressor().decompress(payload)

    def rebuilt(fields_, raw_=None):
        pl = payload if raw_ is None else zstandard.ZstdCompressor().compress(raw_)
        f = list(fields_)
        if raw_ is not None:
            f[16], f[17] = len(raw_), len(pl)  # raw_len, payload_len
        return _reseal(codec._HEADER_V3.pack(*f) + pl)

    bad_n = list(fields)
    bad_n[21] += 1  # n_hit disagrees with the payload length
    with pytest.raises(DecodeError, match="raw length|n_hit"):
        decode_subvolume(rebuilt(bad_n))
    zero = list(fields)
    zero[21] = 0  # a version-3 blob must hold returns
    with pytest.raises(DecodeError, match="n_hit"):
        decode_subvolume(rebuilt(zero))
    counts_zeroed = raw[:-1] + b"\x00"  # a count of 0 where the bitmap says > 0
    with pytest.raises(DecodeError, match="hit counts"):
        decode_subvolume(rebuilt(fields, counts_zeroed))
    too_many = list(fields)
    too_many[21] = fields[15] + 1  # more voxels with returns than observed voxels
    with pytest.raises(DecodeError, match="n_hit"):
        decode_subvolume(rebuilt(too_many))


# ---------------------------------------------------------------------------
# configuration


@pytest.mark.parametrize("bad", [-1, 256, 1.5, True])
def test_obstacle_min_hits_is_validated(bad):
    with pytest.raises(ConfigError, match="obstacle_min_hits"):
        PlannerConfig(obstacle_min_hits=bad)


@pytest.mark.parametrize("bad", [-1, 256, 2.0, True])
def test_obstacle_hits_always_is_validated(bad):
    with pytest.raises(ConfigError, match="obstacle_hits_always"):
        PlannerConfig(obstacle_hits_always=bad)
    rule_bad = {2.0: 2.5, True: 1.5}.get(bad, bad)  # MotionRule takes integral floats, the config ints only
    with pytest.raises(ValueError, match="hits_always"):
        MotionRule(0.01, hits_always=rule_bad)


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.01, float("nan")])
def test_obstacle_hits_max_phi_trunc_is_validated(bad):
    with pytest.raises(ConfigError, match="obstacle_hits_max_phi_trunc"):
        PlannerConfig(obstacle_hits_max_phi_trunc=bad)


def test_free_cells_refuses_a_wrong_hit_array():
    t = np.zeros((3, 3, 3), np.float32)
    w = np.ones((3, 3, 3), np.float32)
    with pytest.raises(ValueError, match="hits"):
        free_cells(t, w, 0.3, rule=MotionRule(0.3, min_hits=1), hits=np.zeros((3, 3, 2), np.uint8))


@pytest.mark.parametrize("bad", [dict(min_weight=-0.1), dict(min_weight=float("nan")), dict(max_phi_m=-0.1),
                                 dict(max_phi_m=float("inf")), dict(min_hits=-2), dict(min_hits=1.5),
                                 dict(hits_max_phi_m=float("nan"))])
def test_a_motion_rule_is_validated(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        MotionRule(**{"min_weight": 0.3, **bad})
