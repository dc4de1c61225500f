"""ISE visibility and cluster gains of eq. (1): hand-built maps and the brute-force twin."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.planning.gain import (camera_axes_W, cluster_gains, viewpoint_gains, visible_ises,
                                           visible_ises_reference)
from fleetscan.common.errors import ConfigError, InputDataError
from fleetscan.common.geometry import rotation_W_C, yaw_pitch_from_direction

SPEC = GridSpec((0.0, 0.0, 0.0), 0.5, (24, 16, 16))
HFOV = math.radians(90.0)
VFOV = math.radians(60.0)
W_TH = 0.5
CAM_VOX = np.array([2, 8, 8])


def _free_map(spec: GridSpec = SPEC):
    """Everything known and empty."""
    return np.ones(spec.shape, np.float32), np.ones(spec.shape, np.float32)


def _cam():
    return SPEC.index_to_center(CAM_VOX[None])


def _seen(ise_vox, tsdf, weight, yaw=0.0, pitch=0.0, cam_W=None, min_r=0.5, max_r=8.0, **kw) -> bool:
    cam = _cam() if cam_W is None else np.asarray(cam_W, dtype=np.float64).reshape(1, 3)
    indptr, ids = visible_ises(cam, np.array([yaw]), np.array([pitch]), np.asarray([ise_vox]), tsdf, weight,
                               W_TH, SPEC, HFOV, VFOV, min_r, max_r, **kw)
    ref = visible_ises_reference(cam, np.array([yaw]), np.array([pitch]), np.asarray([ise_vox]), tsdf, weight,
                                 W_TH, SPEC, HFOV, VFOV, min_r, max_r, **kw)
    assert np.array_equal(indptr, ref[0]) and np.array_equal(ids, ref[1])
    return bool(ids.size)


def test_camera_axes_match_geometry_module():
    rng = np.random.default_rng(0)
    yaw, pitch = rng.uniform(-4, 4, 7), rng.uniform(-1.5, 1.5, 7)
    R = camera_axes_W(yaw, pitch)
    for q in range(7):
        np.testing.assert_allclose(R[q], rotation_W_C(yaw[q], pitch[q]), atol=1e-15)


def test_ise_in_the_open_within_range_is_seen():
    tsdf, weight = _free_map()
    assert _seen((12, 8, 8), tsdf, weight)  # 5 m straight ahead


def test_occupied_wall_blocks():
    tsdf, weight = _free_map()
    tsdf[7, :, :] = -0.1
    assert not _seen((12, 8, 8), tsdf, weight)
    assert not _seen((12, 8, 8), tsdf, weight, unknown_occludes=False)


def test_unknown_wall_blocks_unless_told_otherwise():
    tsdf, weight = _free_map()
    weight[7, :, :] = 0.0
    assert not _seen((12, 8, 8), tsdf, weight)
    assert _seen((12, 8, 8), tsdf, weight, unknown_occludes=False)


def test_obstacle_just_in_front_of_the_ise_blocks():
    tsdf, weight = _free_map()
    tsdf[11, 8, 8] = -0.1
    assert not _seen((12, 8, 8), tsdf, weight)


def test_unknown_behind_and_beside_the_ise_does_not_block():
    tsdf, weight = _free_map()
    weight[13, 8, 8] = 0.0  # the unknown 6-neighbour that makes it an ISE
    weight[12, 9, 8] = 0.0
    tsdf[13, 9, 8] = -0.1  # the occupied 18-neighbour
    assert _seen((12, 8, 8), tsdf, weight)


def test_start_voxel_is_not_tested():
    tsdf, weight = _free_map()
    weight[tuple(CAM_VOX)] = 0.0
    assert _seen((12, 8, 8), tsdf, weight)
    weight[tuple(CAM_VOX + [1, 0, 0])] = 0.0  # the first voxel after it is
    assert not _seen((12, 8, 8), tsdf, weight)


def test_camera_outside_grid_sees_through_unknown_only_if_allowed():
    tsdf, weight = _free_map()
    cam = SPEC.index_to_center(np.array([[-3, 8, 8]]))
    assert not _seen((6, 8, 8), tsdf, weight, cam_W=cam)
    assert _seen((6, 8, 8), tsdf, weight, cam_W=cam, unknown_occludes=False)


def test_behind_the_camera_is_not_seen():
    tsdf, weight = _free_map()
    assert not _seen((12, 8, 8), tsdf, weight, yaw=math.pi)


@pytest.mark.parametrize("elev_deg, seen", [(25.0, True), (35.0, False), (-25.0, True), (-35.0, False)])
def test_vertical_fov(elev_deg, seen):
    tsdf, weight = _free_map()
    # ISE 10 voxels ahead, raised so that its centre sits at the given elevation (to within a voxel).
    dz = round(10 * math.tan(math.radians(elev_deg)))
    vox = (12, 8, 8 + dz)
    elev = math.degrees(math.atan2(dz, 10))
    assert (abs(elev) <= 30.0) == seen
    assert _seen(vox, tsdf, weight) == seen


@pytest.mark.parametrize("az_deg, seen", [(40.0, True), (50.0, False)])
def test_horizontal_fov(az_deg, seen):
    tsdf, weight = _free_map()
    vox = (8, 8 + round(6 * math.tan(math.radians(az_deg))), 8)  # 6 voxels ahead, offset sideways
    assert (math.degrees(math.atan2(vox[1] - 8, 6)) <= 45.0) == seen
    assert _seen(vox, tsdf, weight) == seen


def test_pitch_tilts_the_frustum_up():
    tsdf, weight = _free_map()
    vox = (9, 8, 15)  # 45 deg up: outside a level camera's 30 deg half-FOV
    target = SPEC.index_to_center(np.array([vox]))[0] - _cam()[0]
    _, pitch = yaw_pitch_from_direction(target)
    assert not _seen(vox, tsdf, weight)
    assert _seen(vox, tsdf, weight, pitch=pitch)
    assert not _seen(vox, tsdf, weight, pitch=-pitch)


def test_range_limits():
    tsdf, weight = _free_map()
    assert not _seen((12, 8, 8), tsdf, weight, max_r=4.9)
    assert _seen((12, 8, 8), tsdf, weight, max_r=5.1)
    assert not _seen((4, 8, 8), tsdf, weight, min_r=1.6)  # 1 m away
    assert _seen((4, 8, 8), tsdf, weight, min_r=0.9)


def test_union_semantics_of_cluster_gain():
    tsdf, weight = _free_map()
    ise = np.array([[12, 8, 8], [12, 12, 8], [20, 8, 8]])
    cam = SPEC.index_to_center(np.array([[2, 8, 8], [3, 8, 8]]))
    # Viewpoint 0 looks along +x and sees ISEs 0 and 1; viewpoint 1 turned right by 0.5 rad has ISE 1
    # (24 deg left of +x) 52 deg off its axis and sees only ISE 0; ISE 2 is beyond 6 m for both.
    yaw = np.array([0.0, -0.5])
    indptr, ids = visible_ises(cam, yaw, np.zeros(2), ise, tsdf, weight, W_TH, SPEC, HFOV, VFOV, 0.5, 6.0)
    assert ids[indptr[0]:indptr[1]].tolist() == [0, 1]
    assert ids[indptr[1]:indptr[2]].tolist() == [0]
    gains = cluster_gains(indptr, ids, [np.array([0, 1]), np.array([1])], n_ise=3)
    np.testing.assert_allclose(gains, [2 / 3, 1 / 3])
    np.testing.assert_allclose(viewpoint_gains(indptr, ids, 3), [2 / 3, 1 / 3])
    # Hand-made lists: overlap counted once, disjoint parts add up.
    indptr = np.array([0, 2, 4, 5])
    ids = np.array([0, 1, 1, 2, 3])
    np.testing.assert_allclose(cluster_gains(indptr, ids, [np.array([0, 1]), np.array([0, 2]), np.array([2])], 5),
                               [3 / 5, 3 / 5, 1 / 5])
    np.testing.assert_allclose(viewpoint_gains(indptr, ids, 5), [0.4, 0.4, 0.2])


def test_gains_with_no_ises_are_zero():
    indptr = np.zeros(3, np.int64)
    ids = np.empty(0, np.int64)
    assert cluster_gains(indptr, ids, [np.array([0, 1])], 0).tolist() == [0.0]
    assert viewpoint_gains(indptr, ids, 0).tolist() == [0.0, 0.0]
    tsdf, weight = _free_map()
    out = visible_ises(_cam(), np.zeros(1), np.zeros(1), np.empty((0, 3), int), tsdf, weight, W_TH, SPEC,
                       HFOV, VFOV, 0.5, 8.0)
    assert out[0].tolist() == [0, 0] and out[1].size == 0


def _random_case(seed: int, p_unknown: float, p_occupied: float, m: int, n: int):
    rng = np.random.default_rng(seed)
    spec = GridSpec(tuple(rng.uniform(-2, 2, 3)), float(rng.uniform(0.2, 0.6)), tuple(rng.integers(6, 14, 3)))
    weight = np.where(rng.random(spec.shape) < p_unknown, 0.0, 1.0).astype(np.float32)
    tsdf = np.where(rng.random(spec.shape) < p_occupied, -0.1, 0.2).astype(np.float32)
    ise = np.stack([rng.integers(0, s, n) for s in spec.shape], axis=1)
    # Cameras anywhere in (and slightly around) the grid, at continuous positions.
    cam = spec.origin_array + rng.uniform(-0.1, 1.1, (m, 3)) * (spec.upper_W - spec.origin_array)
    # Half of them aim at an ISE so that the FOV is not mostly empty.
    yaw = rng.uniform(-math.pi, math.pi, m)
    pitch = rng.uniform(-0.8, 0.8, m)
    for q in range(0, m, 2):
        d = spec.index_to_center(ise[rng.integers(n)][None])[0] - cam[q]
        if np.linalg.norm(d) > 0:
            yaw[q], pitch[q] = yaw_pitch_from_direction(d)
    hfov = float(rng.uniform(0.5, 2.5))
    vfov = float(rng.uniform(0.5, 2.0))
    diag = float(np.linalg.norm(spec.upper_W - spec.origin_array))
    max_r = float(rng.uniform(0.3, 1.0) * diag)
    min_r = float(rng.uniform(0.0, 0.3) * max_r)
    return cam, yaw, pitch, ise, tsdf, weight, W_TH, spec, hfov, vfov, min_r, max_r


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), p_unknown=st.sampled_from([0.0, 0.03, 0.1]),
       p_occupied=st.sampled_from([0.0, 0.03, 0.1]), m=st.integers(1, 5), n=st.integers(1, 25),
       unknown_occludes=st.booleans())
def test_matches_brute_force_reference(seed, p_unknown, p_occupied, m, n, unknown_occludes):
    args = _random_case(seed, p_unknown, p_occupied, m, n)
    fast = visible_ises(*args, unknown_occludes=unknown_occludes)
    ref = visible_ises_reference(*args, unknown_occludes=unknown_occludes)
    np.testing.assert_array_equal(fast[0], ref[0])
    np.testing.assert_array_equal(fast[1], ref[1])


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_unknown_occluding_only_removes_ises(seed):
    args = _random_case(seed, 0.05, 0.05, 8, 40)
    strict = visible_ises(*args)
    loose = visible_ises(*args, unknown_occludes=False)
    for q in range(8):
        a = set(strict[1][strict[0][q]:strict[0][q + 1]].tolist())
        b = set(loose[1][loose[0][q]:loose[0][q + 1]].tolist())
        assert a <= b


def test_bad_inputs_raise():
    tsdf, weight = _free_map()
    cam, z1 = _cam(), np.zeros(1)
    ok = np.array([[12, 8, 8]])
    with pytest.raises(InputDataError, match="outside the grid"):
        visible_ises(cam, z1, z1, np.array([[24, 0, 0]]), tsdf, weight, W_TH, SPEC, HFOV, VFOV, 0.5, 8.0)
    with pytest.raises(InputDataError, match="integer"):
        visible_ises(cam, z1, z1, ok.astype(float), tsdf, weight, W_TH, SPEC, HFOV, VFOV, 0.5, 8.0)
    with pytest.raises(InputDataError, match="grid shape"):
        visible_ises(cam, z1, z1, ok, tsdf[:-1], weight, W_TH, SPEC, HFOV, VFOV, 0.5, 8.0)
    with pytest.raises(InputDataError, match="non-finite"):
        visible_ises(cam * np.nan, z1, z1, ok, tsdf, weight, W_TH, SPEC, HFOV, VFOV, 0.5, 8.0)
    with pytest.raises(InputDataError, match="yaw_rad"):
        visible_ises(cam, np.zeros(2), z1, ok, tsdf, weight, W_TH, SPEC, HFOV, VFOV, 0.5, 8.0)
    with pytest.raises(ConfigError, match="FOV"):
        visible_ises(cam, z1, z1, ok, tsdf, weight, W_TH, SPEC, math.pi, VFOV, 0.5, 8.0)
    with pytest.raises(ConfigError, match="range"):
        visible_ises(cam, z1, z1, ok, tsdf, weight, W_TH, SPEC, HFOV, VFOV, 8.0, 8.0)
    with pytest.raises(InputDataError, match="n_ise"):
        cluster_gains(np.array([0, 1]), np.array([3]), [np.array([0])], 3)
    with pytest.raises(InputDataError, match="cluster members"):
        cluster_gains(np.array([0, 1]), np.array([0]), [np.array([1])], 3)
    with pytest.raises(InputDataError, match="indptr"):
        viewpoint_gains(np.array([0, 2]), np.array([0]), 3)
