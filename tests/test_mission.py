"""End-to-end in-process missions on a small generated scene (simulated clock, deterministic).

The scene is the ``small_scene`` fixture of conftest.py, coarsened (0.4 m voxels,
noise off) so that a mission takes tens of seconds.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from fleetscan.common.errors import ConfigError
from fleetscan.sims.mission_config import build_mission_config, parse_fleet


def _config(scene, **over):
    base = {"tsdf": {"voxel_m": 0.4}, "max_sim_time_s": 900.0, "noise": {"enabled": False},
            "viewpoints": {"merge_eps_m": 0.8}}
    for k, v in over.items():
        base[k] = v
    return build_mission_config(scene, None, base)


def _run(scene, tmp_path, name, **over):
    from fleetscan.deploy.run import run_inproc

    cfg = _config(scene, **over)
    return run_inproc(cfg, scene, str(tmp_path / name), progress=False)


def test_parse_fleet_and_bad_configs(small_scene):
    assert parse_fleet("uav:2,ugv:1") == ("uav", "uav", "ugv")
    with pytest.raises(ConfigError):
        parse_fleet("tank:2")
    with pytest.raises(ConfigError, match="unknown config key"):
        _config(small_scene, planner={"lambda": 1.0})
    with pytest.raises(ConfigError, match="single"):
        _config(small_scene, arch="single", fleet=("uav", "uav"))
    with pytest.raises(ConfigError):
        _config(small_scene, planner={"d_v_m": 6.0, "d_v_max_m": 5.0})


def test_thread_counts_are_validated():
    from fleetscan.sims.mission import resolve_numba_threads

    limit = numba.config.NUMBA_NUM_THREADS
    assert resolve_numba_threads(None) == limit
    assert resolve_numba_threads(1) == 1
    assert resolve_numba_threads(limit + 5) == limit
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match="numba_threads"):
            resolve_numba_threads(bad)


def test_threads_flag_is_for_inproc(tmp_path):
    from fleetscan.deploy.run import run_main

    with pytest.raises(ConfigError, match="--threads"):
        run_main(["--transport", "zenoh", "--threads", "2", "--scene", "arena", "--out", str(tmp_path)])


@pytest.mark.slow
def test_single_uav_mission_completes(small_scene, tmp_path):
    a = _run(small_scene, tmp_path, "a", arch="single", fleet=("uav",))
    assert a["finished"], a["termination_reason"]
    assert a["coverage_pct"] > 80.0
    assert a["path_length_m"]["total"] > 5.0
    assert 0 < a["completion_time_s"] < 900
    assert a["rmse_cm"] < 0.5 * 40.0  # well below a voxel
    # the body came to rest at the viewpoints it visited (its paths end at viewpoints: no plain ends)
    stops = a["stops"]["1"]
    assert stops["viewpoint"] > 0
    from fleetscan.sims.bodies import STOP_CAUSES

    assert set(stops) == set(STOP_CAUSES)
    assert (tmp_path / "a" / "mesh.ply").stat().st_size > 0
    assert (tmp_path / "a" / "paths.png").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["centralized", "distributed"])
def test_same_seed_same_mission(small_scene, arch, monkeypatch):
    """Two runs with one seed are identical, step for step (noise on: the seeded camera noise too),
    with one numba thread and with two (the kernels do not depend on the thread count).  The
    work thresholds of the serial / parallel kernel twins are set to 0, so that this small
    mission runs the parallel twins (the ones threads could change) in both runs."""
    from fleetscan.agent.mapping import tsdf
    from fleetscan.agent.perception import ise
    from fleetscan.sims.mission import InprocMission

    monkeypatch.setattr(tsdf, "INTEGRATE_PARALLEL_MIN_WORK", 0)
    monkeypatch.setattr(ise, "PARALLEL_MIN_WORK", 0)

    runs = []
    for threads in (1, 2):
        cfg = _config(small_scene, arch=arch, fleet=("uav", "uav"), max_sim_time_s=60.0, noise={"enabled": True})
        mission = InprocMission(cfg, small_scene, numba_threads=threads)
        assert mission.numba_threads == min(threads, numba.config.NUMBA_NUM_THREADS)
        runs.append(mission.run())
    a, b = runs
    assert a.path_length_m == b.path_length_m
    assert a.bus == b.bus
    for rid in a.trajectories:
        np.testing.assert_array_equal(a.trajectories[rid], b.trajectories[rid])
    np.testing.assert_array_equal(a.final_map.weight, b.final_map.weight)


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["tsga", "nnb"])
def test_centralized_two_uavs(small_scene, tmp_path, planner):
    m = _run(small_scene, tmp_path, planner, arch="centralized", fleet=("uav", "uav"), planner={"kind": planner})
    assert m["finished"], m["termination_reason"]
    assert m["coverage_pct"] > 80.0
    # both robots report, and the depth frames were the traffic
    assert set(m["path_length_m"]["per_robot"]) == {"1", "2"}
    assert m["bus"]["per_topic"]["depth"]["bytes"] > 0.5 * m["data_exchanged_bytes"]
    # the robot-robot audit ran on the true bodies: the TrafficPolicy kept them apart
    # (before the stationary-teammate rule, NNB flew one UAV through its idle teammate here: 0.11 m)
    sep = m["robot_separation"]
    assert sep["contact_s"] == 0.0 and sep["min_distance_m"] >= 2.0, sep


@pytest.mark.slow
def test_distributed_two_uavs_exchange_patches(small_scene, tmp_path):
    m = _run(small_scene, tmp_path, "dist", arch="distributed", fleet=("uav", "uav"))
    assert m["finished"], m["termination_reason"]
    assert m["coverage_pct"] > 80.0
    topics = m["bus"]["per_topic"]
    assert "depth" not in topics and topics["patch"]["messages"] > 0
    assert topics["patch_ids"]["messages"] > 0


def test_allocation_keeps_the_clusters_of_highest_utility_bound():
    import numpy as np

    from fleetscan.agent.planning.pipeline import clusters_worth_allocating

    clusters = [np.array([0]), np.array([1, 2]), np.array([3]), np.array([4])]
    gains = np.array([0.5, 0.2, 0.9, 0.1])
    dist = np.array([[1.0, 9.0, 2.0, 30.0, 0.5],
                     [8.0, 8.0, 8.0, 1.0, 9.0]])            # robot 2 is next to cluster 2
    # bounds: 0.5 e^-0.3, 0.2 e^-0.6, 0.9 e^-0.3, 0.1 e^-0.15
    assert clusters_worth_allocating(dist, clusters, gains, 0.3, 2).tolist() == [0, 2]
    assert clusters_worth_allocating(dist, clusters, gains, 0.3, 3).tolist() == [0, 1, 2]
    assert clusters_worth_allocating(dist, clusters, gains, 0.3, 0) is None
    assert clusters_worth_allocating(dist, clusters, gains, 0.3, 4) is None


@pytest.mark.slow
def test_incremental_clearance_changes_no_plan(small_scene):
    """The capped, incremental clearance is exact where planners look: the same mission, step for step."""
    from fleetscan.sims.mission import InprocMission

    runs = []
    for incremental in (True, False):
        cfg = _config(small_scene, arch="distributed", fleet=("uav", "uav"), max_sim_time_s=150.0,
                      planner={"incremental_clearance": incremental, "obstacle_max_phi_vox": 0.866})
        runs.append(InprocMission(cfg, small_scene).run())
    a, b = runs
    assert a.path_length_m == b.path_length_m
    for rid in a.trajectories:
        np.testing.assert_array_equal(a.trajectories[rid], b.trajectories[rid])


@pytest.mark.slow
def test_min_cluster_gain_leaves_poor_clusters_unvisited(small_scene):
    """With min_cluster_gain = 1 only a cluster that sees every ISE is worth a visit: the mission soon
    ends with no reachable ISE left, long before the default mission would."""
    from fleetscan.sims.mission import InprocMission

    cfg = _config(small_scene, arch="single", fleet=("uav",), max_sim_time_s=200.0,
                  planner={"min_cluster_gain": 1.0})
    strict = InprocMission(cfg, small_scene).run()
    assert strict.finished and "no reachable ISE" in strict.reason
    default = InprocMission(_config(small_scene, arch="single", fleet=("uav",), max_sim_time_s=200.0),
                            small_scene).run()
    assert sum(strict.path_length_m.values()) < sum(default.path_length_m.values())
    with pytest.raises(ConfigError, match="min_cluster_gain"):
        _config(small_scene, planner={"min_cluster_gain": 1.5})


@pytest.mark.slow
def test_a_robot_cut_off_from_the_roadmap_does_not_end_the_mission(small_scene):
    """'No reachable ISE' means the surface is done; a robot that cannot join the roadmap from where it
    is (measured: a UAV under an overhang ended a mission at 22.7 % coverage) is a different outcome."""
    from fleetscan.sims.mission import InprocMission

    cfg = _config(small_scene, arch="centralized", fleet=("uav",), max_sim_time_s=40.0)
    mission = InprocMission(cfg, small_scene)
    mission.run()
    planner, tmap = mission.base.planner, mission.base.map
    inside = {1: (mission.robots[0].body.position_W.copy(), 0.0)}
    ok = planner.replan(tmap, inside)
    assert not ok.finished and ok.n_ises_reachable > 0
    far = {1: (np.array([0.0, 0.0, 1e3]), 0.0)}  # nowhere near the flight volume: no way back either
    cut = planner.replan(tmap, far)
    assert not cut.finished and cut.n_ises_reachable == 0 and "join the roadmap" in cut.reason
    assert cut.paths == {}
    # below the UAV volume (floor + radius) but in free space: a way back onto the roadmap (straight, or
    # along free voxels where the floor's noisy returns block the straight climb)
    low = inside[1][0].copy()
    low[2] = planner.floor_z_m + 0.5
    back = planner.replan(tmap, {1: (low, 0.0)})
    assert not back.finished and "moving back" in back.reason
    wps = back.paths[1].waypoints_W
    assert len(wps) >= 2 and np.array_equal(wps[0], low) and wps[-1][2] >= planner.floor_z_m + 1.0
    assert (back.paths[1].viewpoint_keys == -1).all()


@pytest.mark.slow
def test_a_robot_on_a_roadmap_island_escapes_before_it_plans(small_scene, monkeypatch):
    """A robot whose leaf edges reach only an island plans nothing from it while a way onto the main part
    keeps its radius in known free space (a UAV on an island re-planned for 75 minutes to the viewpoint
    where it already was); without such a way it plans from where it is, as before."""
    from fleetscan.agent.planning.roadmap import Roadmap
    from fleetscan.sims.mission import InprocMission

    cfg = _config(small_scene, arch="centralized", fleet=("uav",), max_sim_time_s=40.0)
    mission = InprocMission(cfg, small_scene)
    mission.run()
    planner, tmap = mission.base.planner, mission.base.map
    here = mission.robots[0].body.position_W.copy()
    states = {1: (here, 0.0)}
    normal = planner.replan(tmap, states)
    assert (normal.paths[1].viewpoint_keys >= 0).any() and not normal.paths[1].escape

    real_joins_main = Roadmap.joins_main

    def island_here(self, points_W):  # the robot's spot joins only an island
        out = real_joins_main(self, points_W)
        return out & (np.linalg.norm(np.asarray(points_W, float).reshape(-1, 3) - here, axis=1) > 1e-9)

    monkeypatch.setattr(Roadmap, "joins_main", island_here)
    cut = planner.replan(tmap, states)
    assert not cut.finished and "moving back" in cut.reason
    esc = cut.paths[1]
    assert esc.escape and (esc.viewpoint_keys == -1).all()
    np.testing.assert_array_equal(esc.waypoints_W[0], here)
    # the radius kept in known free space beyond the roadmap's escape length of the start
    rm = planner._roadmaps["uav"]
    cs = rm.cs
    w = esc.waypoints_W
    t = np.linspace(0.0, 1.0, 200)[:, None]
    pts = np.concatenate([a + t * (b - a) for a, b in zip(w[:-1], w[1:])])
    known_clear = cs.known_only().voxel_clearance(pts)
    # through known free voxels all the way but for the start's own voxel and its neighbours, which no ray
    # need have crossed (the body is there: with the observed-free rule of planner.known_free_min_weight
    # this test's robot stands in a voxel no ray crossed)
    off_start = np.linalg.norm(pts - here, axis=1) > math.sqrt(3) * cs.voxel_m
    assert np.all(known_clear[off_start] > 0)
    far = np.linalg.norm(pts - here, axis=1) > cs.radius_m  # beyond the ball its ObstacleCheck ignores
    assert np.all(known_clear[far] >= cs.radius_m - 0.5 * math.sqrt(3) * cs.voxel_m)
    assert real_joins_main(rm, w[-1:])[0]  # it ends on the main part
    # no way that keeps the radius: it plans from the island as before (rather than risk the surface)
    monkeypatch.setattr(Roadmap, "known_free_escape_to_main", lambda self, p: None)
    again = planner.replan(tmap, states)
    assert (again.paths[1].viewpoint_keys >= 0).any() and not again.paths[1].escape


def test_a_plan_that_arrives_during_a_traffic_hold_is_flown_from_its_start(small_scene):
    """Found on a mixed fleet (two UAVs and a UGV, distributed, a mesh not in the repository): a UGV
    held for a teammate received its next plan during the hold; on release the runtime resumed that
    plan at the index reached on the *previous* one, so it skipped all of its waypoints and the UGV
    idled 130 s with the core waiting for a path it would never fly.  Skipping only some would fly a
    straight segment nobody had checked."""
    from fleetscan.agent.events import FollowPath, HoldPosition
    from fleetscan.sims.mission import InprocMission

    mission = InprocMission(_config(small_scene, arch="centralized", fleet=("uav",)), small_scene)
    rt = mission.robots[0]
    p0 = rt.body.position_W.copy()
    ex = np.array([1.0, 0.0, 0.0])
    old = np.stack([p0, p0 + ex, p0 + 2 * ex, p0 + 3 * ex])
    rt.execute([FollowPath(1, old, np.full(4, -1), np.zeros(4))], 0.0)
    while rt.body.next_waypoint_index < 3:
        rt.body.step(0.5)
    rt.execute([HoldPosition(True, "giving way")], 10.0)
    assert not rt.body.busy
    here = rt.body.position_W.copy()
    ey = np.array([0.0, 1.0, 0.0])
    new = np.stack([here, here + ey, here + 2 * ey])
    rt.execute([FollowPath(2, new, np.full(3, -1), np.zeros(3))], 11.0)
    assert not rt.body.busy  # still holding
    rt.sense(11.5)  # the index reported during the hold is on the held (new) plan, not the old one's 3
    assert rt.core.next_waypoint == 0
    rt.execute([HoldPosition(False, "way clear")], 12.0)
    assert rt.body.busy and rt.body.plan.plan_id == 2
    np.testing.assert_allclose(rt.body.plan.waypoints_W[-2:], new[1:])
    for _ in range(40):
        rt.body.step(0.5)
    np.testing.assert_allclose(rt.body.position_W, here + 2 * ey, atol=1e-9)
    # a hold that ends without a new plan resumes the old one where it stopped
    rt.body.position_W = old[-1].copy()
    rt.execute([FollowPath(3, old[::-1].copy(), np.full(4, -1), np.zeros(4))], 40.0)
    while rt.body.next_waypoint_index < 2:
        rt.body.step(0.5)
    rt.execute([HoldPosition(True, "giving way")], 50.0)
    rt.execute([HoldPosition(False, "way clear")], 51.0)
    # the same plan, at the same waypoint index: the core's checks read the path from the index it reports
    assert rt.body.plan.plan_id == 3 and rt.body.next_waypoint_index == 2
    for _ in range(40):
        rt.body.step(0.5)
    np.testing.assert_allclose(rt.body.position_W, old[0], atol=1e-9)


@pytest.mark.slow
def test_dist_tsga_plans_only_the_kind_of_the_robot_that_keeps_the_path(small_scene):
    """A UGV's dist-TSGA replan with an idle UAV teammate returns only its own path: the UAVs' viewpoints,
    gains and routes (hundreds of viewpoints on a mixed fleet) are not computed for nothing."""
    from fleetscan.common.errors import InputDataError
    from fleetscan.sims.mission import InprocMission

    cfg = _config(small_scene, arch="centralized", fleet=("uav", "ugv"), max_sim_time_s=40.0)
    mission = InprocMission(cfg, small_scene)
    mission.run()
    planner, tmap = mission.base.planner, mission.base.map
    states = {rt.robot_id: (rt.body.position_W.copy(), rt.body.yaw_rad) for rt in mission.robots}
    uav, ugv = (rt.robot_id for rt in mission.robots)
    both = planner.replan(tmap, states)
    assert "n_viewpoints_uav" in both.stats and "n_viewpoints_ugv" in both.stats
    mine = planner.replan(tmap, states, own_id=ugv)
    assert "n_viewpoints_ugv" in mine.stats and "n_viewpoints_uav" not in mine.stats
    assert set(mine.paths) == {ugv}
    with pytest.raises(InputDataError, match="own_id"):
        planner.replan(tmap, {uav: states[uav]}, own_id=ugv)


def test_remaining_path_is_the_rest_of_the_polyline():
    from fleetscan.common.geometry import remaining_path

    wps = np.array([[0.0, 0, 0], [3, 0, 0], [3, 4, 0], [3, 4, 2]])
    end, left = remaining_path(np.array([1.0, 0, 0]), wps, 1)
    np.testing.assert_array_equal(end, [3, 4, 2])
    assert left == pytest.approx(2 + 4 + 2)
    end, left = remaining_path(np.array([3.0, 1, 0]), wps, 2)
    np.testing.assert_array_equal(end, [3, 4, 2])
    assert left == pytest.approx(3 + 2)
    end, left = remaining_path(np.array([3.0, 4, 1.5]), wps, 4)   # done: it is where it is
    np.testing.assert_array_equal(end, [3, 4, 1.5])
    assert left == 0.0


@pytest.mark.slow
def _two_uavs_after_40_s(scene):
    """A centralized 2-UAV mission run for 40 s: its config, the base station's planner and map, the robots'
    states (robot id -> (position_W, yaw_rad))."""
    from fleetscan.sims.mission import InprocMission

    cfg = _config(scene, arch="centralized", fleet=("uav", "uav"), max_sim_time_s=40.0)
    mission = InprocMission(cfg, scene)
    mission.run()
    states = {rt.robot_id: (rt.body.position_W.copy(), rt.body.yaw_rad) for rt in mission.robots}
    # the first replan updates the roadmap for the frames integrated since the mission's last one; the
    # tests compare replans on one roadmap
    mission.base.planner.replan(mission.base.map, states)
    return cfg, mission.base.planner, mission.base.map, states


def test_tsga_leaves_to_a_busy_teammate_what_it_reaches_first(small_scene):
    """A TSGA replan of one robot allocates over its busy teammate too, modelled where the teammate's path
    ends: the cluster at that end is the teammate's, so the robot planned for does not fly there; with the
    teammate far behind (a long path left) or with ``busy_robots = 'ignored'`` it does.  NNB ignores it."""
    from dataclasses import replace

    from fleetscan.common.errors import InputDataError

    cfg, planner, tmap, states = _two_uavs_after_40_s(small_scene)
    a, b = sorted(states)
    alone = planner.replan(tmap, states, assign_to=[a], committed={}).paths[a]
    first = int(np.flatnonzero(alone.viewpoint_keys >= 0)[0])
    key, at_W = int(alone.viewpoint_keys[first]), alone.waypoints_W[first]
    taken = planner.replan(tmap, states, assign_to=[a], committed={b: (at_W, 0.0)}).paths.get(a)
    assert taken is None or key not in taken.viewpoint_keys.tolist()
    far = planner.replan(tmap, states, assign_to=[a], committed={b: (at_W, 1.0e4)}).paths[a]
    assert key in far.viewpoint_keys.tolist()
    planner.config = replace(planner.config, busy_robots="ignored")
    ignored = planner.replan(tmap, states, assign_to=[a], committed={b: (at_W, 0.0)}).paths[a]
    np.testing.assert_array_equal(ignored.viewpoint_keys, alone.viewpoint_keys)
    planner.config = replace(planner.config, busy_robots="committed", kind="nnb")
    nnb_alone = planner.replan(tmap, states, assign_to=[a]).paths[a]
    nnb_busy = planner.replan(tmap, states, assign_to=[a], committed={b: (at_W, 0.0)}).paths[a]
    np.testing.assert_array_equal(nnb_alone.viewpoint_keys, nnb_busy.viewpoint_keys)
    for bad, match in (({a: (at_W, 0.0)}, "both planned for and committed"), ({99: (at_W, 0.0)}, "not among"),
                       ({b: (at_W * np.nan, 0.0)}, "finite"), ({b: (at_W, -1.0)}, "remaining_m")):
        with pytest.raises(InputDataError, match=match):
            planner.replan(tmap, states, assign_to=[a], committed=bad)


@pytest.mark.slow
def test_floor_ises_get_their_turn_without_a_second_ise_pass(small_scene, monkeypatch):
    """When the ISEs that are not the floor's have no reachable viewpoint the floor's are planned for, in
    the same replan: the ISEs and the clearance are not computed again and the replan counts once."""
    from fleetscan.agent.planning import pipeline
    from fleetscan.sims.mission import InprocMission

    cfg = _config(small_scene, arch="centralized", fleet=("uav",), max_sim_time_s=40.0)
    mission = InprocMission(cfg, small_scene)
    mission.run()
    planner, tmap = mission.base.planner, mission.base.map
    states = {1: (mission.robots[0].body.position_W.copy(), 0.0)}
    assert planner.config.ignore_floor_ises
    # every other ISE (voxel parity) plays one of the floor's: both kinds whatever the scene shows
    def parity(i):
        return i.sum(axis=1) % 2 == 0
    monkeypatch.setattr(pipeline, "floor_only_ises", lambda tm, i, z: parity(i))
    real = pipeline.MissionPlanner._plan_kinds
    masks = []

    def first_finds_nothing(self, tm, st, ises_, dirs, ok, *args):
        masks.append((ises_.copy(), ok.copy()))
        if len(masks) == 1:  # the non-floor ISEs have no reachable viewpoint
            return {}, np.zeros(len(ises_), bool), [], set()
        return real(self, tm, st, ises_, dirs, ok, *args)

    monkeypatch.setattr(pipeline.MissionPlanner, "_plan_kinds", first_finds_nothing)
    n_ise_passes = []
    real_extract = pipeline.extract_ises
    monkeypatch.setattr(pipeline, "extract_ises", lambda *a: n_ise_passes.append(1) or real_extract(*a))
    before = planner.n_replans
    out = planner.replan(tmap, states)
    assert planner.n_replans == before + 1 and len(n_ise_passes) == 1 and len(masks) == 2
    assert out.stats["floor_fallback"] and not out.finished and out.paths[1] is not None
    (i1, ok1), (i2, ok2) = masks
    np.testing.assert_array_equal(i1, i2)
    low = parity(i1)
    assert not (ok1 & low).any() and (ok2 & low).any() and np.array_equal(ok2 & ~low, ok1)


def test_the_traffic_policy_is_configured_with_the_mission(small_scene):
    from fleetscan.sims.mission import MissionWorld

    cfg = _config(small_scene, arch="distributed", fleet=("uav", "uav"),
                  traffic={"safety_margin_m": 1.5, "stationary_block_replan_s": 20})
    core = MissionWorld(cfg, small_scene).robot_core(2)
    assert core.config.traffic.safety_margin_m == 1.5 and core.config.traffic.stationary_block_replan_s == 20.0
    with pytest.raises(ConfigError, match="safety_margin_m"):
        _config(small_scene, traffic={"safety_margin_m": -1.0})
    with pytest.raises(ConfigError, match="unknown config key 'traffic.margin'"):
        _config(small_scene, traffic={"margin": 1.0})


def test_paths_keep_clear_of_standing_teammates(small_scene, monkeypatch):
    """A teammate standing at a robot's next stop: the stop is skipped (not counted as a failed visit) and the
    rest of the route keeps the TrafficPolicy's safe distance (plus the slack) from it (the geometry of the
    rule: test_keepout.py); a route none of whose viewpoints can be reached so is planned as if nobody stood
    there; the option turns it off."""
    from dataclasses import replace

    from fleetscan.agent.planning import pipeline
    from fleetscan.agent.planning.roadmap import Keepout
    from fleetscan.common.errors import InputDataError

    cfg, planner, tmap, states = _two_uavs_after_40_s(small_scene)
    # the rule acts on a route of several stops: the whole maxATSP route ('best' sends one cluster)
    planner.config = replace(planner.config, first_cluster="route", horizon_clusters=0)
    a, b = sorted(states)
    alone = planner.replan(tmap, states, assign_to=[a]).paths[a]
    safe = (2 * cfg.uav.collision_radius_m + cfg.traffic.safety_margin_m + cfg.planner.standing_teammate_slack_m)

    def dense(path):
        return np.concatenate([p + np.linspace(0, 1, 100)[:, None] * (q - p) for p, q in zip(path[:-1], path[1:])])

    # the first viewpoint of the route beyond the safe distance of the robot (a teammate standing nearer would
    # stand where the robot is)
    far = (alone.viewpoint_keys >= 0) & (np.linalg.norm(alone.waypoints_W - alone.waypoints_W[0], axis=1) > safe)
    assert far.any()
    first = int(np.flatnonzero(far)[0])
    # standing at a viewpoint: it is skipped (kept out), and not recorded as a visit
    at = alone.waypoints_W[first]
    visits = dict(planner.visits)
    out = planner.replan(tmap, states, assign_to=[a], standing={b: at})
    key = int(alone.viewpoint_keys[first])
    assert out.stats["n_viewpoints_kept_out"] >= 1 and planner.visits == visits
    got = out.paths[a]
    assert key not in got.viewpoint_keys.tolist() and (got.viewpoint_keys >= 0).any()
    assert np.linalg.norm(dense(got.waypoints_W) - at, axis=1).min() >= safe - 1e-3
    # every viewpoint of the route in a sphere: the route as if nobody stood there
    real = pipeline.MissionPlanner._keepout
    monkeypatch.setattr(pipeline.MissionPlanner, "_keepout", lambda self, r, standing: Keepout(
        alone.waypoints_W[alone.viewpoint_keys >= 0], np.full(int((alone.viewpoint_keys >= 0).sum()), 1.0)))
    visits = dict(planner.visits)
    out = planner.replan(tmap, states, assign_to=[a], standing={b: at})
    fallback = out.paths[a]
    assert out.stats["n_routes_through_standing"] == 1 and "n_viewpoints_kept_out" not in out.stats
    assert planner.visits == visits
    np.testing.assert_array_equal(fallback.viewpoint_keys, alone.viewpoint_keys)
    np.testing.assert_allclose(fallback.waypoints_W, alone.waypoints_W)
    monkeypatch.setattr(pipeline.MissionPlanner, "_keepout", real)
    planner.config = replace(planner.config, avoid_standing_teammates=False)
    off = planner.replan(tmap, states, assign_to=[a], standing={b: at}).paths[a]
    np.testing.assert_allclose(off.waypoints_W, alone.waypoints_W)
    for bad, match in (({99: at}, "not in the fleet"), ({b: at * np.nan}, "finite")):
        with pytest.raises(InputDataError, match=match):
            planner.replan(tmap, states, assign_to=[a], standing=bad)


def test_distributed_robots_plan_around_the_teammates_standing_still(small_scene, monkeypatch):
    """Every dist-TSGA replan of a robot is given the teammates that stand still at that moment."""
    from fleetscan.agent.core import RobotCore
    from fleetscan.agent.planning import pipeline
    from fleetscan.sims.mission import InprocMission

    calls = []
    real_replan = pipeline.MissionPlanner.replan
    real_standing = RobotCore._standing_peers
    expected = []

    def standing_peers(self):
        out = real_standing(self)
        expected.append((self.robot_id, sorted(out)))
        return out

    def replan(self, tmap, states, **kw):
        calls.append((kw.get("own_id"), sorted(kw.get("standing") or {})))
        return real_replan(self, tmap, states, **kw)

    monkeypatch.setattr(RobotCore, "_standing_peers", standing_peers)
    monkeypatch.setattr(pipeline.MissionPlanner, "replan", replan)
    cfg = _config(small_scene, arch="distributed", fleet=("uav", "uav"), max_sim_time_s=30.0)
    InprocMission(cfg, small_scene).run()
    assert calls and len(expected) >= 1
    # each replan got what _standing_peers said just before it (the fallback replan alone gets the same)
    by_robot = {}
    for rid, ids in expected:
        by_robot.setdefault(rid, []).append(ids)
    for own, ids in calls:
        assert ids in by_robot[own]
    # at the start both stand in the start area: the teammate is standing for the first plans
    assert any(ids for _, ids in calls)


@pytest.mark.parametrize("arch", ["centralized", "distributed"])
def test_two_ground_robots_in_the_test_arena_finish_without_a_traffic_deadlock(tmp_path, arch):
    """The built-in test arena (Table VI parameters), two ground robots, either architecture: the mission ends with
    no reachable ISE left.  Regression: a TrafficPolicy that judged a ground teammate by its track instead
    of its yaw held both robots, each waiting for the other, to the time cap (190 s to completion before)."""
    from fleetscan.deploy.run import run_inproc
    from fleetscan.sims.scenes import get_scene

    scene = get_scene("arena")
    cfg = build_mission_config(scene, None, {"fleet": ("ugv", "ugv"), "arch": arch, "max_sim_time_s": 600.0,
                                             "seed": 0})
    m = run_inproc(cfg, scene, str(tmp_path / "arena"), progress=False)
    assert m["finished"] and m["termination_reason"].startswith("no reachable ISE left")
    assert m["completion_time_s"] < 600.0 and m["coverage_pct"] > 95.0
    stalls = [s.get("stationary_block_drops", 0) for s in m["core_stats"].values()]
    assert max(stalls) < 20, stalls


def test_the_idle_wait_reaches_the_base_station_and_is_validated(small_scene):
    from fleetscan.sims.mission import MissionWorld

    cfg = _config(small_scene, arch="centralized", fleet=("uav", "uav"), planner={"idle_wait_replan_s": 1.0})
    assert MissionWorld(cfg, small_scene).base_core().config.idle_wait_replan_s == 1.0
    with pytest.raises(ConfigError, match="idle_wait_replan_s"):
        _config(small_scene, planner={"idle_wait_replan_s": 0.0})
