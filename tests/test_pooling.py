"""Planning on a pooled lattice (PlannerConfig.voxel_m): pooling rule against a per-block numpy oracle,
the UtilityCheck's partial pooling against the whole pooled map, validation, and a mission."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.tsdf import (MAX_HITS, TsdfMap, pool_factor, pooled_config, pooled_map,
                                          pooled_spec)
from fleetscan.agent.perception.ise import extract_ises, still_ise
from fleetscan.agent.planning.pipeline import pooled_still_ise
from fleetscan.common.config import TsdfConfig
from fleetscan.common.errors import ConfigError, InputDataError

CONFIG = TsdfConfig(voxel_m=0.1)
SPEC = GridSpec((0.0, 0.0, 0.0), 0.1, (14, 11, 10))  # not a multiple of 2 or 3: partial border blocks


def _random_map(rng: np.random.Generator, spec=SPEC, config=CONFIG) -> TsdfMap:
    """Unknown, empty and occupied voxels with a surface-like layer, random weights and returns."""
    m = TsdfMap(spec, config)
    shape = spec.shape
    z = (np.arange(shape[2]) + 0.5) * spec.voxel_m
    surface_z = rng.uniform(0.3, 0.7)
    m.tsdf[:] = np.clip(z[None, None, :] - surface_z + rng.normal(0, 0.03, shape), -config.truncation_m,
                        config.truncation_m).astype(np.float32)
    observed = rng.random(shape) < 0.7
    m.weight[:] = np.where(observed, rng.uniform(0.0, 0.8, shape), 0.0).astype(np.float32)
    m.tsdf[~observed] = config.truncation_m
    m.hits[:] = np.where(observed & (rng.random(shape) < 0.2), rng.integers(0, 120, shape), 0).astype(np.uint8)
    return m


def _oracle(m: TsdfMap, f: int):
    """Per-block loops in numpy (the rule of pooled_map's docstring)."""
    out_shape = pooled_spec(m.spec, f).shape
    t = np.empty(out_shape, np.float32)
    w = np.empty(out_shape, np.float32)
    h = np.empty(out_shape, np.uint8)
    n = np.asarray(m.spec.shape)
    w_th = np.float32(m.config.w_th)
    for a in range(out_shape[0]):
        for b in range(out_shape[1]):
            for c in range(out_shape[2]):
                lo = np.array([a, b, c]) * f
                sl = tuple(slice(x, min(x + f, nx)) for x, nx in zip(lo, n))
                bt, bw = m.tsdf[sl], m.weight[sl]
                h[a, b, c] = min(int(m.hits[sl].astype(np.int64).sum()), MAX_HITS)
                occ = (bw >= w_th) & (bt <= 0)
                if occ.any():
                    k = np.argmin(np.where(occ, bt, np.inf))  # first of the deepest, C order
                    t[a, b, c], w[a, b, c] = bt.ravel()[k], bw.ravel()[k]
                    continue
                centre = [range(x + (f - 1) // 2, x + f // 2 + 1) for x in lo]
                cw, ct = [], []
                for i in centre[0]:
                    for j in centre[1]:
                        for k in centre[2]:
                            q = (min(i, n[0] - 1), min(j, n[1] - 1), min(k, n[2] - 1))
                            cw.append(float(m.weight[q]))
                            ct.append(float(m.tsdf[q]))
                sw = sum(cw)
                w[a, b, c] = np.float32(sw / len(cw))
                t[a, b, c] = np.float32(sum(x * y for x, y in zip(cw, ct)) / sw) if sw > 0 else m.truncation_m
    return t, w, h


@pytest.mark.parametrize("f", [1, 2, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_pooled_map_follows_the_rule(f, seed):
    m = _random_map(np.random.default_rng(seed))
    p = pooled_map(m, f)
    assert p.spec == pooled_spec(m.spec, f) and p.config == pooled_config(m.config, f)
    assert p.config.truncation_m == pytest.approx(m.config.truncation_m)
    t, w, h = _oracle(m, f)
    np.testing.assert_array_equal(p.hits, h)
    np.testing.assert_array_equal(p.weight, w)
    np.testing.assert_allclose(p.tsdf, t, rtol=0, atol=1e-6)
    if f == 1:  # pooling by one is the map itself
        np.testing.assert_array_equal(p.tsdf, m.tsdf)
        np.testing.assert_array_equal(p.weight, m.weight)


def test_odd_pooling_samples_the_block_centre():
    """An odd block's centre voxel has the block's centre: without occupied voxels it is a subsample."""
    m = _random_map(np.random.default_rng(3), GridSpec((0.0, 0.0, 0.0), 0.1, (12, 9, 6)))
    m.tsdf[:] = np.abs(m.tsdf) + 0.01  # nothing occupied
    p = pooled_map(m, 3)
    np.testing.assert_array_equal(p.weight, m.weight[1::3, 1::3, 1::3])
    np.testing.assert_allclose(p.tsdf[p.weight > 0], m.tsdf[1::3, 1::3, 1::3][p.weight > 0], atol=1e-6)
    centres = p.spec.origin_array + (np.argwhere(np.ones(p.spec.shape)) + 0.5) * p.spec.voxel_m
    fine = m.spec.origin_array + (np.argwhere(np.ones(p.spec.shape)) * 3 + 1 + 0.5) * m.spec.voxel_m
    np.testing.assert_allclose(centres, fine, atol=1e-12)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), f=st.sampled_from([2, 3]), n=st.integers(1, 12))
def test_partial_pooling_of_the_utility_check_equals_the_whole_pooled_map(seed, f, n):
    rng = np.random.default_rng(seed)
    m = _random_map(rng)
    p = pooled_map(m, f)
    ises = extract_ises(p.tsdf, p.weight, p.config.w_th)
    shape = np.asarray(p.spec.shape)
    pick = rng.integers(0, shape, size=(n, 3))
    if len(ises):
        pick = np.vstack([pick, ises[rng.integers(0, len(ises), size=min(n, len(ises)))]])
    np.testing.assert_array_equal(pooled_still_ise(m, f, pick), still_ise(p.tsdf, p.weight, p.config.w_th, pick))
    with pytest.raises(InputDataError):
        pooled_still_ise(m, f, shape[None, :])


def test_pool_factor_validation():
    assert pool_factor(CONFIG, None) == 1
    assert pool_factor(CONFIG, 0.1) == 1
    assert pool_factor(CONFIG, 0.3) == 3
    with pytest.raises(ConfigError, match="whole multiple"):
        pool_factor(CONFIG, 0.25)
    with pytest.raises(ConfigError, match="whole multiple"):
        pool_factor(CONFIG, 0.05)
    with pytest.raises(ConfigError, match="truncation"):
        pool_factor(CONFIG, 0.4)  # 0.3 m truncation: the distances could not tell free from surface
    assert pool_factor(TsdfConfig(voxel_m=0.1, truncation_vox=4.0), 0.4) == 4


def test_mission_config_rejects_a_planning_voxel_off_the_map_lattice(small_scene):
    from fleetscan.sims.mission_config import build_mission_config

    with pytest.raises(ConfigError, match="whole multiple"):
        build_mission_config(small_scene, None, {"tsdf": {"voxel_m": 0.2}, "planner": {"voxel_m": 0.5}})
    with pytest.raises(ConfigError, match="planner.voxel_m"):
        build_mission_config(small_scene, None, {"planner": {"voxel_m": -1.0}})


@pytest.mark.slow
def test_mission_planned_on_a_pooled_lattice_completes(small_scene, tmp_path):
    """A 0.2 m map planned at 0.4 m: the mission ends by itself with the surface covered."""
    from fleetscan.deploy.run import run_inproc
    from fleetscan.sims.mission_config import build_mission_config

    cfg = build_mission_config(small_scene, None, {
        "tsdf": {"voxel_m": 0.2}, "planner": {"voxel_m": 0.4}, "max_sim_time_s": 900.0,
        "noise": {"enabled": False}, "viewpoints": {"merge_eps_m": 0.8}, "arch": "single", "fleet": ("uav",)})
    m = run_inproc(cfg, small_scene, str(tmp_path / "pooled"), progress=False)
    assert m["finished"], m["termination_reason"]
    assert m["coverage_pct"] > 95.0
    assert m["config"]["planner"]["voxel_m"] == 0.4
    assert m["rmse_cm"] < 10.0  # the map's 0.2 m voxels, not the planner's


def test_plan_voxel_flag_reaches_the_planner_config(small_scene):
    from fleetscan.deploy.run import build_parser, cli_overrides
    from fleetscan.sims.mission_config import build_mission_config

    args = build_parser().parse_args(["--voxel", "0.2", "--plan-voxel", "0.4", "--lambda-tc", "0.2"])
    over = cli_overrides(args)
    assert over["planner"] == {"lambda_tc": 0.2, "voxel_m": 0.4}
    cfg = build_mission_config(small_scene, None, over)
    assert cfg.planner.voxel_m == 0.4 and cfg.tsdf.voxel_m == 0.2


def _scanned_room_map():
    """A 0.1 m map of a room corner (floor and two walls) integrated from a few analytic frames."""
    from fleetscan.common.geometry import CameraIntrinsics, camera_pose

    spec = GridSpec.covering((0.0, 0.0, 0.0), (6.0, 6.0, 3.0), 0.1)
    m = TsdfMap(spec, CONFIG)
    intr = CameraIntrinsics(64, 48, 32.0)
    for x, yaw in ((3.0, 0.3), (3.5, 0.9), (2.5, 1.4), (3.0, 2.0)):
        T = camera_pose((x, 2.5, 1.5), yaw, -0.3)
        rays = intr.pixel_rays_C().reshape(-1, 3) @ T[:3, :3].T
        o = T[:3, 3]
        best = np.full(len(rays), np.inf)
        for axis, c in ((2, 0.05), (0, 5.6), (1, 5.6)):
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (c - o[axis]) / rays[:, axis]
            s[~(s > 0)] = np.inf
            best = np.minimum(best, s)
        best[best > 8.0] = np.inf
        m.integrate(best.reshape(intr.height_px, intr.width_px).astype(np.float32), intr, T, 8.0)
    return m


def _planner(spec, pool_voxel_m, kind="uav"):
    from fleetscan.agent.planning.pipeline import MissionPlanner
    from fleetscan.common.config import CameraConfig, PlannerConfig, RobotConfig, ViewpointConfig

    fleet = {1: RobotConfig(kind="uav")} if kind == "uav" else {
        1: RobotConfig(kind="ugv", collision_radius_m=0.55, camera_mount_height_m=0.4)}
    return MissionPlanner(spec, CONFIG, ViewpointConfig(), PlannerConfig(voxel_m=pool_voxel_m), CameraConfig(), fleet,
                          spec.origin_array, spec.upper_W, 0.0, declared_free_W=((2.0, 1.5, 0.5), (4.0, 3.5, 2.5)))


@pytest.mark.parametrize("kind", ["uav", "ugv"])
def test_a_pooled_planner_plans_and_counts_visits_on_its_lattice(kind):
    m = _scanned_room_map()
    mp = _planner(m.spec, 0.3, kind)
    assert mp.spec == pooled_spec(m.spec, 3) and mp.map_spec == m.spec
    start = (np.array([3.0, 2.5, 1.5 if kind == "uav" else 0.4]), 0.0)
    out = mp.replan(m, {1: start}, own_id=1)
    assert out.stats["stage_s"] is not None
    p = pooled_map(m, 3)
    ises = extract_ises(p.tsdf, p.weight, p.config.w_th)
    assert len(ises) > 0
    np.testing.assert_array_equal(mp.still_ise(m, ises), np.ones(len(ises), bool))
    assert mp.record_visit(m, ises[:5]) == 5
    assert len(mp.visits) == 5 and max(mp.visits) < np.prod(mp.spec.shape)
    for path in out.paths.values():  # plans name ISEs on the pooled lattice
        for rows in path.viewpoint_ises or []:
            assert np.all(np.asarray(rows) < np.asarray(mp.spec.shape))
    with pytest.raises(InputDataError, match="lattice"):
        mp.still_ise(p, ises[:1])  # a map on another lattice than the planner's map lattice
    # a map pooled beforehand (RobotCore pools once for its two replans) plans the same
    twin_a, twin_b = _planner(m.spec, 0.3, kind), _planner(m.spec, 0.3, kind)
    a = twin_a.replan(m, {1: start}, own_id=1)
    b = twin_b.replan(twin_b.planning_map(m), {1: start}, own_id=1)
    assert sorted(a.paths) == sorted(b.paths) and a.finished == b.finished
    for r in a.paths:
        np.testing.assert_array_equal(a.paths[r].waypoints_W, b.paths[r].waypoints_W)


def test_incremental_clearance_copies_on_write():
    from fleetscan.agent.mapping.occupancy import IncrementalClearance

    rng = np.random.default_rng(5)
    free = rng.random((20, 18, 16)) > 0.1
    cache = IncrementalClearance(0.8)
    first = cache.compute(free, 0.1, "k")
    kept = first.copy()
    assert not first.flags.writeable
    with pytest.raises(ValueError):
        first[0, 0, 0] = 1.0
    free2 = free.copy()
    free2[5:9, 5:9, 5:9] = False
    second = cache.compute(free2, 0.1, "k")
    assert second is not first and not second.flags.writeable
    np.testing.assert_array_equal(first, kept)  # the grid handed out before is untouched
    assert cache.compute(free2, 0.1, "k") is second  # nothing changed: no copy


@pytest.mark.parametrize("f", [2, 3])
def test_pooling_only_the_observed_box_changes_nothing(f):
    """Blocks outside the observed box read unobserved, exactly as pooling every block gives."""
    rng = np.random.default_rng(11)
    m = _random_map(rng)
    keep = np.zeros(SPEC.shape, bool)
    keep[4:9, 2:7, 3:8] = True  # observed only in a box off the lattice's corners
    m.weight[~keep] = 0.0
    m.tsdf[~keep] = m.truncation_m
    m.hits[~keep] = 0
    p = pooled_map(m, f)
    t, w, h = _oracle(m, f)
    np.testing.assert_array_equal(p.weight, w)
    np.testing.assert_array_equal(p.hits, h)
    np.testing.assert_allclose(p.tsdf, t, rtol=0, atol=1e-6)
    empty = pooled_map(TsdfMap(SPEC, CONFIG), f)
    assert not empty.weight.any() and np.all(empty.tsdf == np.float32(CONFIG.truncation_m))


def test_given_up_ises_add_no_gain_and_no_plan_names_them():
    # the room scanned from four poses: give up every ISE but those of one plan's first viewpoint; the next
    # plan may only go for ISEs still in play (before the fix, the gain counted every ISE the viewpoint saw,
    # given up or not: a UAV was sent 670 times to the viewpoint where it stood, its ISEs long given up)
    m = _scanned_room_map()
    mp = _planner(m.spec, None)
    start = (np.array([3.0, 2.5, 1.5]), 0.0)
    first = mp.replan(m, {1: start}, own_id=1)
    assert first.paths, "the scanned room must leave ISEs to plan for"
    ises = extract_ises(m.tsdf, m.weight, m.config.w_th)
    named = np.concatenate([np.asarray(r, np.int64).reshape(-1, 3) for r in first.paths[1].viewpoint_ises if len(r)])
    keep = {tuple(v) for v in named[:1].tolist()}
    give_up = np.array([v for v in ises.tolist() if tuple(v) not in keep], np.int64)
    for _ in range(mp.config.max_visits_per_ise):
        mp.record_visit(m, give_up)
    again = mp.replan(m, {1: start}, own_id=1)
    for path in again.paths.values():
        for rows in path.viewpoint_ises or []:
            assert {tuple(v) for v in np.asarray(rows, np.int64).reshape(-1, 3).tolist()} <= keep
    assert again.n_ises_reachable <= len(keep)
    # everything given up: nothing reachable is left (C_ins empty), the mission would end
    for _ in range(mp.config.max_visits_per_ise):
        mp.record_visit(m, ises)
    last = mp.replan(m, {1: start}, own_id=1)
    assert last.n_ises_reachable == 0 and not last.paths
