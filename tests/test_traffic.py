"""TrafficPolicy (agent.checks.traffic_policy) against hand-placed teammates, and the core's idle-block rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetscan.agent.checks import PeerState, TrafficConfig, traffic_policy

CFG = TrafficConfig()          # margin 1 m, horizon 4 s, cone 70 deg
R = 1.0                        # UAV radius: safe distance 1 + 1 + 1 = 3 m
SPEED = 0.5                    # reach over the horizon: 2 m


def _peer(rid, x, y, idle, speed=0.0, yaw=0.0):
    return PeerState(rid, np.array([x, y, 2.0]), yaw, speed, R, idle)


def _verdict(robot_id, peers, direction=(1.0, 0.0, 0.0), is_free=None):
    return traffic_policy(robot_id, np.array([0.0, 0.0, 2.0]), np.array(direction), SPEED, R, peers, CFG, is_free)


@pytest.mark.parametrize("robot_id", [1, 3])
def test_an_idle_teammate_on_our_line_holds_us_whatever_our_priority(robot_id):
    # 4.5 m ahead: after the 2 m of the horizon we would be 2.5 m from it (< 3 m)
    v = _verdict(robot_id, [_peer(2, 4.5, 0.0, idle=True)])
    assert v.hold and v.blocking_id == 2 and v.blocking_stationary and v.evade_to_W is None


def test_an_idle_teammate_beside_our_line_or_beyond_the_horizon_does_not_hold_us():
    # closest approach 3.2 m to the side (> 3 m); 5.5 m straight ahead (3.5 m after the horizon)
    assert not _verdict(3, [_peer(2, 2.0, 3.2, idle=True)]).hold
    assert not _verdict(3, [_peer(2, 5.5, 0.0, idle=True)]).hold
    # 2.9 m to the side at the end of the horizon: held
    assert _verdict(3, [_peer(2, 2.0, 2.9, idle=True)]).hold


def test_a_robot_moving_away_from_an_idle_teammate_is_never_held():
    # 2.5 m behind us (inside the safe distance, as in the start box): we move away from it
    assert not _verdict(1, [_peer(2, -2.5, 0.0, idle=True)]).hold
    # beside us at 2.5 m, and we move along it (the distance does not shrink): outside the cone
    assert not _verdict(1, [_peer(2, 0.0, 2.5, idle=True)]).hold


def test_busy_teammates_keep_the_priority_rule():
    ahead = [_peer(1, 3.0, 0.0, idle=False, speed=0.5, yaw=math.pi / 2)]
    v = _verdict(2, ahead)
    assert v.hold and v.blocking_id == 1 and not v.blocking_stationary
    assert not _verdict(1, [_peer(2, 3.0, 0.0, idle=False, speed=0.5)]).hold   # we have right of way
    # head-on with a teammate that has right of way: step aside where the spot is free
    facing = [_peer(1, 3.0, 0.0, idle=False, speed=0.5, yaw=math.pi)]
    v = _verdict(2, facing, is_free=lambda p: p[1] < 0)
    assert v.hold and v.evade_to_W is not None and v.evade_to_W[1] == pytest.approx(-3.0)


def test_traffic_config_is_validated():
    with pytest.raises(ValueError, match="stationary_block_replan_s"):
        TrafficConfig(stationary_block_replan_s=0.0)
    with pytest.raises(ValueError, match="front_half_angle_rad"):
        TrafficConfig(front_half_angle_rad=4.0)


def test_a_robot_held_by_an_idle_teammate_drops_its_path_after_the_wait():
    """The idle teammate does not move off our way by itself: after ``stationary_block_replan_s`` the core
    releases the hold and stops (the base station, or its own planner, then plans afresh)."""
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import HoldPosition, StopMotion
    from fleetscan.common.config import RobotConfig

    core = RobotCore(AgentConfig(robot_id=1, arch="centralized", traffic=TrafficConfig(stationary_block_replan_s=10.0)),
                     {1: RobotConfig(), 2: RobotConfig()})
    core.position_W = np.array([0.0, 0.0, 2.0])
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 7]), np.zeros(2),
                            np.zeros(2))
    core.next_waypoint = 1
    core.peers = {2: _peer(2, 4.0, 0.0, idle=True)}
    cmds = core._traffic(100.0)
    assert [c.hold for c in cmds if isinstance(c, HoldPosition)] == [True]
    assert core._traffic(105.0) == [] and core.path is not None          # still waiting
    cmds = core._traffic(110.0)
    assert [type(c) for c in cmds] == [StopMotion]          # which ends the runtime's hold too
    assert core.path is None and not core._holding
    assert core.stats.stationary_block_drops == 1 and core.stats.traffic_holds == 1
    # the teammate moved on before the wait was over: the hold is released as usual, nothing dropped
    core.path = _ActivePath(4, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 8]), np.zeros(2),
                            np.zeros(2))
    core._traffic(200.0)
    core.peers = {2: _peer(2, 4.0, 0.0, idle=False, speed=0.5, yaw=0.0)}   # busy, lower priority, moving on
    cmds = core._traffic(209.0)
    assert [c.hold for c in cmds if isinstance(c, HoldPosition)] == [False] and core.path is not None


def test_a_teammate_that_stands_is_passed_at_a_safe_distance_or_waited_for():
    # the robot with right of way no longer flies at a teammate that waits (or dwells) on its line
    v = _verdict(1, [_peer(2, 4.0, 0.0, idle=False, speed=0.0)])
    assert v.hold and v.blocking_id == 2 and v.blocking_stationary
    # a working teammate with right of way, 4 m ahead but 3.2 m off our line: the cone rule held us, now we pass
    assert not _verdict(3, [_peer(1, 2.0, 3.2, idle=False, speed=0.0)]).hold
    # the same teammate moving: the priority rule holds us again
    assert _verdict(3, [_peer(1, 2.0, 3.2, idle=False, speed=0.5, yaw=math.pi / 2)]).hold


def test_the_wait_counts_from_when_the_teammate_stood_still():
    """A hold for a moving teammate that then stops for a moment is not a long stationary block."""
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import HoldPosition, StopMotion
    from fleetscan.common.config import RobotConfig

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    core.position_W = np.array([0.0, 0.0, 2.0])
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 7]), np.zeros(2),
                            np.zeros(2))
    core.next_waypoint = 1
    core.peers = {1: _peer(1, 3.0, 0.0, idle=False, speed=0.5, yaw=math.pi / 2)}   # right of way, crossing
    assert [c.hold for c in core._traffic(0.0) if isinstance(c, HoldPosition)] == [True]
    assert core._traffic(9.5) == []
    core.peers = {1: _peer(1, 3.0, 0.5, idle=False, speed=0.0, yaw=math.pi / 2)}   # it stops at 10 s
    assert core._traffic(10.0) == [] and core._traffic(19.0) == [] and core.path is not None
    assert [type(c) for c in core._traffic(20.0)] == [StopMotion] and not core._holding
    assert core.stats.stationary_block_drops == 1


def test_a_teammate_with_right_of_way_that_waits_for_us_makes_us_step_aside():
    # robot 1 stands 4 m ahead facing us: it waits for us (we stand in its way); we move off, on a free side
    facing = [_peer(1, 4.0, 0.0, idle=False, speed=0.0, yaw=math.pi)]
    v = _verdict(2, facing, is_free=lambda p: p[1] > 0)
    assert v.hold and v.blocking_stationary and v.evade_to_W[1] == pytest.approx(3.0)
    # not facing us (it works on something else): we only wait; without a free test we only wait
    assert _verdict(2, [_peer(1, 4.0, 0.0, idle=False, speed=0.0, yaw=math.pi / 2)],
                    is_free=lambda p: True).evade_to_W is None
    assert _verdict(2, facing).evade_to_W is None
    # a standing teammate of lower priority: it is the one to move (we wait)
    assert _verdict(1, [_peer(2, 4.0, 0.0, idle=False, speed=0.0, yaw=math.pi)], is_free=lambda p: True) \
        .evade_to_W is None


def test_an_idle_robot_makes_way_for_a_teammate_heading_at_it():
    from fleetscan.agent.checks import make_way

    here = np.array([0.0, 0.0, 2.0])
    # robot 1 is 4 m to our west, heading east at us (a little north of its line): we step 3 m north
    towards = [_peer(1, -4.0, -0.2, idle=False, speed=0.5, yaw=0.0)]
    rid, point = make_way(2, here, SPEED, R, towards, CFG, lambda p: True)
    assert rid == 1
    np.testing.assert_allclose(point, [0.0, 3.0, 2.0])
    # the north spot is taken: we stay (south would take us back across its line)
    assert make_way(2, here, SPEED, R, towards, CFG, lambda p: p[1] < 0) is None
    # waiting for us (standing, facing us) counts too; heading elsewhere, idle, or too far does not
    assert make_way(2, here, SPEED, R, [_peer(1, -4.0, 0.0, idle=False, speed=0.0, yaw=0.0)], CFG,
                    lambda p: True) is not None
    assert make_way(2, here, SPEED, R, [_peer(1, -4.0, 0.0, idle=False, speed=0.5, yaw=math.pi / 2)], CFG,
                    lambda p: True) is None
    assert make_way(2, here, SPEED, R, [_peer(1, -4.0, 0.0, idle=True)], CFG, lambda p: True) is None
    assert make_way(2, here, SPEED, R, [_peer(1, -6.0, 0.0, idle=False, speed=0.5)], CFG, lambda p: True) is None
    assert make_way(2, here, SPEED, R, towards, CFG, None) is None


def test_a_teammate_is_judged_by_its_track_where_it_moves_and_by_its_yaw_where_it_stands():
    """A UAV turns to a viewpoint's yaw on the way: its yaw is not where it goes (PeerState.heading_W)."""
    from fleetscan.agent.checks import make_way

    here = np.array([0.0, 0.0, 2.0])
    east = np.array([0.5, 0.0, 0.0])
    # 4 m to our west, flying east at us while it looks north: it heads at us, we step off its line
    sideways = PeerState(1, np.array([-4.0, -0.2, 2.0]), math.pi / 2, 0.5, R, False, east)
    rid, point = make_way(2, here, SPEED, R, [sideways], CFG, lambda p: True)
    assert rid == 1
    np.testing.assert_allclose(point, [0.0, 3.0, 2.0])
    # looking at us while it flies north, away from our spot: nobody needs us to move
    looking = PeerState(1, np.array([-4.0, 0.0, 2.0]), 0.0, 0.5, R, False, np.array([0.0, 0.5, 0.0]))
    assert make_way(2, here, SPEED, R, [looking], CFG, lambda p: True) is None
    # standing (turning on the spot, no track): its yaw says where it goes next
    standing = PeerState(1, np.array([-4.0, 0.0, 2.0]), 0.0, 0.0, R, False, np.zeros(3))
    assert make_way(2, here, SPEED, R, [standing], CFG, lambda p: True) is not None
    # a ground robot drives along its yaw (or straight back along it): its yaw stays its heading
    reversing = PeerState(1, np.array([-4.0, 0.0, 2.0]), 0.0, 0.5, R, False, -east, "ugv")
    np.testing.assert_allclose(reversing.heading_W(CFG.stationary_speed_mps), [1.0, 0.0, 0.0], atol=1e-12)
    # climbing straight up has no track over the ground either
    climbing = PeerState(1, np.array([-4.0, 0.0, 2.0]), math.pi / 2, 0.5, R, False, np.array([0.0, 0.0, 0.5]))
    np.testing.assert_allclose(climbing.heading_W(CFG.stationary_speed_mps), [0.0, 1.0, 0.0], atol=1e-12)
    # head-on by its track (it looks north): the robot without right of way steps aside
    head_on = PeerState(1, np.array([3.0, 0.0, 2.0]), math.pi / 2, 0.5, R, False, -east)
    v = _verdict(2, [head_on], is_free=lambda p: p[1] < 0)
    assert v.hold and v.evade_to_W is not None and v.evade_to_W[1] == pytest.approx(-3.0)
    # it looks at us while it flies off north: we wait behind it, no side step
    v = _verdict(2, [PeerState(1, np.array([3.0, 0.0, 2.0]), math.pi, 0.5, R, False, np.array([0.0, 0.5, 0.0]))],
                 is_free=lambda p: True)
    assert v.hold and v.evade_to_W is None


def test_known_free_segment_needs_observed_free_voxels_all_round():
    from fleetscan.agent.checks import known_free_segment
    from fleetscan.agent.mapping.grid import GridSpec

    spec = GridSpec.covering((0.0, 0.0, 0.0), (6.0, 6.0, 4.0), 0.25)
    tsdf = np.ones(spec.shape, np.float32)
    weight = np.ones(spec.shape, np.float32)
    a, b = np.array([2.0, 2.0, 2.0]), np.array([4.0, 2.0, 2.0])
    assert known_free_segment(a, b, tsdf, weight, 0.3, spec, 1.0)
    w2 = weight.copy()
    w2[tuple(spec.world_to_index(np.array([[3.0, 2.8, 2.0]]))[0])] = 0.0   # one unknown voxel 0.8 m off the segment
    assert not known_free_segment(a, b, tsdf, w2, 0.3, spec, 1.0)
    t2 = tsdf.copy()
    t2[tuple(spec.world_to_index(np.array([[3.0, 2.0, 2.9]]))[0])] = -0.1   # a surface 0.9 m above it
    assert not known_free_segment(a, b, t2, weight, 0.3, spec, 1.0)
    assert known_free_segment(a, b, t2, weight, 0.3, spec, 0.5)                 # a smaller body passes
    assert not known_free_segment(a, np.array([5.8, 2.0, 2.0]), tsdf, weight, 0.3, spec, 1.0)  # leaves the grid


def test_the_core_steps_aside_once_per_hold_and_an_idle_core_makes_way():
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import HoldPosition, StepAside
    from fleetscan.common.config import RobotConfig

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    core._side_step_free_fn = lambda: (lambda p: True)
    core.position_W = np.array([0.0, 0.0, 2.0])
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 7]), np.zeros(2),
                            np.zeros(2))
    core.next_waypoint = 1
    core.peers = {1: _peer(1, 4.0, 0.0, idle=False, speed=0.5, yaw=math.pi)}       # head-on, right of way
    cmds = core._traffic(0.0)
    assert [type(c) for c in cmds] == [HoldPosition, StepAside] and cmds[0].hold
    assert core._traffic(1.0) == []                                                  # once per hold
    core.peers = {1: _peer(1, 20.0, 0.0, idle=False, speed=0.5, yaw=math.pi)}      # gone by
    assert [c.hold for c in core._traffic(8.0)] == [False]
    assert core.stats.side_steps == 1
    # idle (no path): a busy teammate heads at us, we step off its way, not again before the horizon
    core.path, core.idle = None, True
    core.peers = {1: _peer(1, -4.0, 0.0, idle=False, speed=0.5, yaw=0.0)}
    assert [type(c) for c in core._traffic(20.0)] == [StepAside]
    assert core._traffic(21.0) == []
    assert [type(c) for c in core._traffic(20.0 + CFG.horizon_s)] == [StepAside]


def test_the_runtime_steps_aside_during_a_hold_and_resumes_the_held_plan(small_scene):
    from fleetscan.agent.events import FollowPath, HoldPosition, StepAside
    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config

    cfg = build_mission_config(small_scene, None, {"tsdf": {"voxel_m": 0.4}, "noise": {"enabled": False},
                                                   "arch": "centralized", "fleet": ("uav",)})
    rt = InprocMission(cfg, small_scene).robots[0]
    p0 = rt.body.position_W.copy()
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    plan = np.stack([p0, p0 + ex, p0 + 2 * ex, p0 + 3 * ex])
    rt.execute([FollowPath(1, plan, np.full(4, -1), np.zeros(4))], 0.0)
    while rt.body.next_waypoint_index < 2:
        rt.body.step(0.5)
    rt.execute([HoldPosition(True, "giving way"), StepAside(rt.body.position_W + 3 * ey, "head-on")], 10.0)
    aside = rt.body.position_W + 3 * ey
    for _ in range(60):
        rt.move(0.5, 10.0)
    np.testing.assert_allclose(rt.body.position_W, aside, atol=1e-9)
    rt.sense(40.0)
    assert rt.core.next_waypoint == 2 and not rt.core.idle          # still on the held plan, not idle
    rt.execute([HoldPosition(False, "way clear")], 41.0)
    assert rt.body.plan.plan_id == 1 and rt.body.next_waypoint_index == 2
    for _ in range(60):
        rt.body.step(0.5)
    np.testing.assert_allclose(rt.body.position_W, plan[-1], atol=1e-9)


def test_the_robot_with_right_of_way_waits_for_a_teammate_it_catches_up_with_or_that_crosses():
    # robot 2 moves away ahead of us, slower than we would (0.2 vs 0.5 m/s): we close in; it does not see us
    ahead = [_peer(2, 3.5, 0.0, idle=False, speed=0.2, yaw=0.0)]
    v = _verdict(1, ahead)
    assert v.hold and v.blocking_id == 2 and not v.blocking_stationary
    # as fast as we are: the gap stays 3.5 m
    assert not _verdict(1, [_peer(2, 3.5, 0.0, idle=False, speed=0.5, yaw=0.0)]).hold
    # crossing from our left towards our line, heading south-east (we are not in the cone ahead of it)
    assert _verdict(1, [_peer(2, 2.0, 2.5, idle=False, speed=0.5, yaw=-math.pi / 4)]).hold
    # crossing our line heading south, or coming at us: we wait too (that it gives way cannot be told
    # from its odometry; it steps aside once we stand, see the test above); heading away north: we go on
    assert _verdict(1, [_peer(2, 3.0, 2.0, idle=False, speed=0.5, yaw=-math.pi / 2)]).hold
    assert _verdict(1, [_peer(2, 4.5, 0.0, idle=False, speed=0.5, yaw=math.pi)]).hold
    assert not _verdict(1, [_peer(2, 3.0, 2.0, idle=False, speed=0.5, yaw=math.pi / 2)]).hold


def test_vertical_motion_is_checked_and_side_steps_keep_clear_of_teammates():
    # climbing straight up at a teammate standing 2.5 m above: held (a vertical move used to be ignored)
    v = traffic_policy(3, np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0]), SPEED, R,
                       [PeerState(2, np.array([0.0, 0.0, 4.5]), 0.0, 0.0, R, True)], CFG, None)
    assert v.hold and v.blocking_stationary
    # the free side of a head-on meeting is taken by a third robot: the other side
    peers = [_peer(1, 3.0, 0.0, idle=False, speed=0.5, yaw=math.pi), _peer(3, 0.0, 3.5, idle=True)]
    v = _verdict(2, peers, is_free=lambda p: True)
    assert v.hold and v.evade_to_W[1] == pytest.approx(-3.0)


def test_a_hold_does_not_outlive_its_path():
    """Found on the generated scene (2 UAVs, distributed): a check dropped the path of a robot that was giving
    way; the hold stayed, its odometry said "busy" for ever, and its teammate waited for it (67 path drops)."""
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import HoldPosition
    from fleetscan.common.config import RobotConfig

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    core.position_W = np.array([0.0, 0.0, 2.0])
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 7]), np.zeros(2),
                            np.zeros(2))
    core.next_waypoint = 1
    core.peers = {1: _peer(1, 3.0, 0.0, idle=False, speed=0.5, yaw=math.pi / 2)}
    assert [c.hold for c in core._traffic(0.0) if isinstance(c, HoldPosition)] == [True]
    core.path = None                                        # e.g. the UtilityCheck stopped it
    assert [c.hold for c in core._traffic(1.0) if isinstance(c, HoldPosition)] == [False]
    assert not core._holding


def test_a_path_dropped_during_a_hold_ends_it_and_the_next_path_is_held_again():
    """Found on 5 dist-TSGA UAVs (Powerplant, seed 2): the RedundancyCheck dropped the path of a robot giving
    way (StopMotion, which ends the runtime's hold), the core still believed it held, its next plan went out
    with no hold, and the runtime flew it to 1.19 m of the teammate it was waiting for (two 1 m radii)."""
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import HoldPosition, StopMotion
    from fleetscan.common.config import RobotConfig

    from fleetscan.agent.mapping.grid import GridSpec
    from fleetscan.agent.mapping.patches import PatchMap
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.common.config import TsdfConfig

    class NoSideSteps:
        def is_free_fn(self, robot_id, start_W=None):
            return lambda point_W: False

    spec = GridSpec.covering((-12.0, -2.0, 0.0), (2.0, 2.0, 4.0), 0.5)
    core = RobotCore(AgentConfig(robot_id=3, arch="distributed"), {1: RobotConfig(), 3: RobotConfig()},
                     planner=NoSideSteps(), patch_map=PatchMap(3, TsdfMap(spec, TsdfConfig(voxel_m=0.5))))
    core.position_W = np.array([0.0, 0.0, 2.0])

    def path(plan_id):
        return _ActivePath(plan_id, np.array([[0.0, 0.0, 2.0], [-10.0, 0.0, 2.0]]), np.array([-1, 7]),
                           np.zeros(2), np.array([0.0, 20.0]))
    core.path = path(3)
    core.next_waypoint = 1
    core.peers = {1: _peer(1, -2.5, 0.0, idle=False, speed=0.5, yaw=0.0)}   # right of way, coming at us
    assert [c.hold for c in core._traffic(0.0) if isinstance(c, HoldPosition)] == [True]
    core.peer_paths = {1: (np.array([7]), np.array([5.0]))}                 # it reaches our viewpoint first
    cmds = core._apply_redundancy(0.5)
    assert [type(c) for c in cmds] == [StopMotion] and core.path is None and not core._holding
    core.path = path(4)                                                      # the next plan (_maybe_replan)
    assert [c.hold for c in core._traffic(1.0) if isinstance(c, HoldPosition)] == [True]


def test_the_runtime_stops_holding_when_stopped(small_scene):
    from fleetscan.agent.events import FollowPath, HoldPosition, StopMotion
    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config

    cfg = build_mission_config(small_scene, None, {"tsdf": {"voxel_m": 0.4}, "noise": {"enabled": False},
                                                   "arch": "centralized", "fleet": ("uav",)})
    rt = InprocMission(cfg, small_scene).robots[0]
    p0 = rt.body.position_W.copy()
    rt.execute([FollowPath(1, np.stack([p0, p0 + [3.0, 0, 0]]), np.full(2, -1), np.zeros(2))], 0.0)
    rt.body.step(0.5)
    rt.execute([HoldPosition(True, "giving way"), StopMotion("next viewpoint already scanned")], 1.0)
    assert not rt.holding and rt.held_plan is None and not rt.body.busy
    rt.sense(1.5)
    assert rt.core.idle                                     # its odometry says idle: it gets a new plan


def test_odometry_with_a_bad_speed_or_position_is_dropped_by_robots_and_the_base_station():
    from fleetscan.agent.core import AgentConfig, RobotCore
    from fleetscan.agent.events import MessageReceived
    from fleetscan.basestation.core import BaseStationConfig, BaseStationCore
    from fleetscan.common.config import RobotConfig
    from fleetscan.common.messages import OdometryMsg

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    base = BaseStationCore(BaseStationConfig(), {1: RobotConfig(), 2: RobotConfig()}, None, None)
    good = OdometryMsg(1, 0.0, np.array([1.0, 0.0, 2.0]), 0.0, 0.5, 0.0, 4, 1, False)
    core.handle(MessageReceived(1, good), 0.0)
    for speed, pos in ((math.nan, np.zeros(3)), (-0.1, np.zeros(3)), (0.5, np.array([0.0, math.inf, 0.0])),
                       (0.5, np.zeros(4))):
        msg = OdometryMsg(1, 1.0, pos, 0.0, speed, 0.0, 4, 1, False)
        core.handle(MessageReceived(1, msg), 1.0)
        base.handle(MessageReceived(1, msg), 1.0)   # it uses speeds too: who stands still (planner keep-out)
    assert core.stats.messages_dropped == 4 and core.peers[1].position_W[0] == 1.0
    assert base.stats.messages_dropped == 4 and 1 not in base.robots


def test_traffic_config_errors_are_config_errors():
    from fleetscan.common.errors import ConfigError

    with pytest.raises(ConfigError, match="horizon_s"):
        TrafficConfig(horizon_s=-1.0)


def test_the_teammates_standing_still_are_those_idle_or_slower_than_the_stationary_speed():
    from fleetscan.agent.core import AgentConfig, RobotCore
    from fleetscan.agent.events import MessageReceived
    from fleetscan.common.config import RobotConfig
    from fleetscan.common.messages import OdometryMsg

    fleet = {r: RobotConfig() for r in (1, 2, 3, 4)}
    core = RobotCore(AgentConfig(robot_id=2, arch="centralized", traffic=TrafficConfig(stationary_speed_mps=0.1)),
                     fleet)
    for rid, speed, idle in ((1, 0.3, True), (3, 0.5, False), (4, 0.08, False)):
        core.handle(MessageReceived(rid, OdometryMsg(rid, 0.0, np.array([rid * 5.0, 0.0, 2.0]), 0.0, speed, 0.0,
                                                     -1 if idle else 3, 1, idle)), 0.0)
    standing = core._standing_peers()
    assert sorted(standing) == [1, 4]
    np.testing.assert_allclose(standing[4], [20.0, 0.0, 2.0])


def test_the_robot_with_right_of_way_waits_for_a_teammate_converging_from_the_side():
    """Found on 5 TSGA UAVs (Powerplant, one-cluster horizon, seed 0): robots 2 and 3 converged side by side, each
    74-78 deg off the other's track (outside both 70 deg cones); neither waited, and they came to 0.31 m."""
    track2 = np.array([-0.22, 0.975, 0.0])                       # we (id 2, right of way) fly north
    track3 = np.array([-0.81, 0.58, 0.0])                        # it flies north-west, towards our track
    peer = PeerState(3, np.array([1.88, 1.08, 2.0]), math.atan2(track3[1], track3[0]), 0.5, R, False)
    rel = peer.position_W - np.array([0.0, 0.0, 2.0])
    assert math.degrees(math.acos(rel @ track2 / np.linalg.norm(rel))) > 70.0     # outside our cone
    v = _verdict(2, [peer], direction=track2)
    assert v.hold and v.blocking_id == 3 and not v.blocking_stationary
    # one behind us (it has us in its cone and waits itself) does not hold us
    behind = PeerState(3, np.array([0.5, -2.5, 2.0]), math.pi / 2, 0.5, R, False)
    assert not _verdict(2, [behind], direction=track2).hold


def test_a_robot_gives_way_to_a_teammate_with_right_of_way_closing_in_from_outside_its_cone():
    """Found on 5 NNB UAVs (the paper's Powerplant, seed 1): robots 3 and 5 flew east 15 deg
    apart (the positions of t = 306 s); robot 3 (right of way) had robot 5 just behind its beam and ignored it, robot 5 had robot 3
    72-75 deg off its track, outside its 70 deg cone: neither waited, and they came to 1.66 m (4.5 s of
    contact with 1 m radii).  The robot without right of way now waits where going on as both do would
    bring them closer than the safe distance."""
    p5 = np.array([21.13, -20.18, 9.47])
    to_wp5 = np.array([23.0, -20.29, 9.47]) - p5                     # its way east to its viewpoint
    track3 = np.array([5.02, -1.69, -0.18])
    peer3 = PeerState(3, np.array([21.84, -18.17, 9.63]), math.atan2(track3[1], track3[0]), 0.5, R, False,
                      velocity_W=0.5 * track3 / np.linalg.norm(track3))
    rel = peer3.position_W - p5
    off_track = math.degrees(math.acos(rel @ to_wp5 / np.linalg.norm(rel) / np.linalg.norm(to_wp5)))
    assert 70.0 < off_track < 80.0
    v = traffic_policy(5, p5, to_wp5, 0.5, R, [peer3], TrafficConfig())
    assert v.hold and v.blocking_id == 3 and v.evade_to_W is None and not v.blocking_stationary
    # robot 3 goes on: robot 5 is behind its beam
    peer5 = PeerState(5, p5, 0.0, 0.5, R, False, velocity_W=0.5 * to_wp5 / np.linalg.norm(to_wp5))
    assert not traffic_policy(3, peer3.position_W, track3, 0.5, R, [peer5], TrafficConfig()).hold
    # the same teammate flying away north-east (closer than the safe distance, but not closing in): no wait
    away = PeerState(3, peer3.position_W, math.pi / 4, 0.5, R, False, velocity_W=np.array([0.35, 0.35, 0.0]))
    assert not traffic_policy(5, p5, to_wp5, 0.5, R, [away], TrafficConfig()).hold


def test_a_teammate_is_predicted_by_its_velocity_where_known():
    """Its heading is not its track while it turns to a viewpoint's yaw on the way."""
    # ahead of us, heading our way (east) at our speed: no conflict along its heading ...
    heading_only = PeerState(3, np.array([3.5, 1.5, 2.0]), 0.0, 0.5, R, False)
    assert not _verdict(2, [heading_only]).hold
    # ... but it flies south-west, at us
    towards = PeerState(3, heading_only.position_W, 0.0, 0.5, R, False, velocity_W=np.array([-0.35, -0.35, 0.0]))
    v = _verdict(2, [towards])
    assert v.hold and v.blocking_id == 3
    np.testing.assert_allclose(towards.motion_W(4.0), [-1.4, -1.4, 0.0])
    np.testing.assert_allclose(heading_only.motion_W(4.0), [2.0, 0.0, 0.0], atol=1e-12)


def test_the_core_estimates_a_teammates_velocity_from_its_odometry():
    from fleetscan.agent.core import AgentConfig, RobotCore
    from fleetscan.agent.events import MessageReceived
    from fleetscan.common.config import RobotConfig
    from fleetscan.common.errors import ConfigError
    from fleetscan.common.messages import OdometryMsg

    core = RobotCore(AgentConfig(robot_id=1, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})

    def odom(t, x, y):
        core.handle(MessageReceived(2, OdometryMsg(2, t, np.array([x, y, 2.0]), 0.0, 0.5, 0.0, 3, 1, False)), t)
        return core.peers[2].velocity_W
    assert odom(10.0, 0.0, 0.0) is None                          # one fix: unknown
    np.testing.assert_allclose(odom(11.0, 0.3, 0.4), [0.3, 0.4, 0.0])
    np.testing.assert_allclose(odom(10.5, 9.0, 9.0), [0.3, 0.4, 0.0])   # a late (reordered) fix changes nothing
    assert odom(15.0, 1.0, 1.0) is None                          # 4 s without a fix: too old to difference
    np.testing.assert_allclose(odom(15.5, 1.0, 1.25), [0.0, 0.5, 0.0])
    with pytest.raises(ConfigError, match="peer_velocity_max_gap_s"):
        AgentConfig(robot_id=1, peer_velocity_max_gap_s=0.0)


def test_a_standing_teammate_off_our_route_does_not_hold_us_where_the_straight_line_would():
    """Our next waypoint is 0.4 m ahead, then the route turns away: the straight line over the horizon
    ends 1.6 m from a teammate standing 3.6 m ahead (held), the route ahead keeps 3.2 m (> 3 m) off it."""
    from fleetscan.agent.checks import path_ahead

    peer = _peer(2, 3.6, 0.0, idle=True)
    assert _verdict(3, [peer]).hold
    ahead = path_ahead(np.array([0.0, 0.0, 2.0]), np.array([[0.4, 0.0, 2.0], [0.4, -5.0, 2.0]]), SPEED * CFG.horizon_s)
    assert len(ahead) == 3 and np.linalg.norm(ahead[-1] - [0.4, -1.6, 2.0]) < 1e-9   # 2 m of the route
    v = traffic_policy(3, np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, 0.0]), SPEED, R, [peer], CFG, None, ahead)
    assert not v.hold
    # a route that keeps heading at it still holds
    straight = path_ahead(np.array([0.0, 0.0, 2.0]), np.array([[0.4, 0.0, 2.0], [5.0, 0.0, 2.0]]), 2.0)
    assert traffic_policy(3, np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, 0.0]), SPEED, R, [peer], CFG, None,
                          straight).hold


def test_back_off_point_goes_back_along_the_track_as_far_as_is_free():
    from fleetscan.agent.checks import back_off_point

    track = np.array([[x, 0.0, 0.0] for x in np.arange(-5.0, 0.01, 0.25)])   # came from x = -5, oldest first
    point, index = back_off_point(track, np.array([0.1, 0.0, 0.0]), 2.1, lambda p: True)
    assert np.allclose(point, [-2.0, 0.0, 0.0]) and track[index][0] <= -2.0 + 1e-9
    # what is free ends at x = -1.2: the farthest free point of the track
    point, _ = back_off_point(track, np.array([0.1, 0.0, 0.0]), 2.1, lambda p: p[0] >= -1.2)
    assert np.allclose(point, [-1.0, 0.0, 0.0])
    assert back_off_point(track, np.array([0.1, 0.0, 0.0]), 2.1, lambda p: False) is None
    assert back_off_point(track, np.array([0.1, 0.0, 0.0]), 2.1, lambda p: True, min_step_m=5.0) is None


class _OpenFloor:
    """Side steps: free within the 12 x 8 m test floor."""

    def is_free_fn(self, rid, start_W=None):
        return lambda p: abs(p[1]) < 4.0 and abs(p[0]) < 6.0


def _distributed_core(robot_id, robot, planner):
    """A distributed core of two robots of kind ``robot`` (RobotConfig) over a 12 x 8 x 4 m grid."""
    from fleetscan.agent.core import AgentConfig, RobotCore
    from fleetscan.agent.mapping.grid import GridSpec
    from fleetscan.agent.mapping.patches import PatchMap
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.common.config import TsdfConfig

    spec = GridSpec.covering((-6.0, -4.0, 0.0), (6.0, 4.0, 4.0), 0.25)
    return RobotCore(AgentConfig(robot_id=robot_id, arch="distributed", robot=robot), {1: robot, 2: robot},
                     planner=planner, patch_map=PatchMap(robot_id, TsdfMap(spec, TsdfConfig(voxel_m=0.25))))


def _ground_core(robot_id, planner=None):
    from fleetscan.common.config import RobotConfig

    ugv = RobotConfig(kind="ugv", collision_radius_m=0.55, camera_mount_height_m=0.4)
    return _distributed_core(robot_id, ugv, planner or _OpenFloor())


def test_an_idle_robot_on_a_busy_teammates_route_steps_off_it_whatever_way_the_teammate_faces():
    from fleetscan.agent.events import StepAside

    core = _ground_core(2)
    core.position_W = np.array([0.0, 0.0, 0.0])
    core.idle = True
    # the teammate stands 3 m west, turned north (waiting), its route runs east through us
    core.peers = {1: PeerState(1, np.array([-3.0, 0.0, 0.0]), math.pi / 2, 0.0, 0.55, False)}
    core.peer_routes = {1: (5, np.array([[-3.0, 0.0, 0.0], [4.0, 0.0, 0.0]]))}
    core.peer_progress = {1: (5, 1)}
    cmds = core._make_way(0.0)
    steps = [c for c in cmds if isinstance(c, StepAside)]
    safe = 0.55 + 0.55 + CFG.safety_margin_m
    assert len(steps) == 1 and abs(steps[0].point_W[1]) >= safe - 1e-6 and core.stats.side_steps == 1
    # the heading rule alone would not have moved it: the teammate does not face us
    from fleetscan.agent.checks import make_way
    assert make_way(2, core.position_W, 0.5, 0.55, list(core.peers.values()), CFG, lambda p: True) is None


def test_a_robot_in_the_way_of_a_teammate_with_right_of_way_that_waits_for_it_backs_off():
    """Both stand facing each other in a passage too narrow to step aside: the robot without right of way
    goes back the way it came (its track), the other's route being known."""
    from fleetscan.agent.core import _ActivePath
    from fleetscan.agent.events import StepAside

    class Corridor:   # free only along y = 0 (0.2 m either side): no side step fits
        def is_free_fn(self, rid, start_W=None):
            return lambda p: abs(p[1]) < 0.2 and abs(p[0]) < 6.0

    core = _ground_core(2, Corridor())
    core.position_W = np.array([-4.0, 0.0, 0.0])
    core.path = _ActivePath(3, np.array([[-4.0, 0.0, 0.0], [4.0, 0.0, 0.0]]), np.array([-1, 9]), np.zeros(2),
                            np.array([0.0, 16.0]))
    for x in np.arange(-4.0, 0.01, 0.25):   # it drove east from x = -4 to 0
        core.position_W = np.array([x, 0.0, 0.0])
        core._record_track()
    core.next_waypoint = 1
    core.peers = {1: PeerState(1, np.array([2.5, 0.0, 0.0]), math.pi, 0.0, 0.55, False)}
    core.peer_routes = {1: (5, np.array([[2.5, 0.0, 0.0], [-4.0, 0.0, 0.0]]))}
    core.peer_progress = {1: (5, 1)}
    cmds = core._traffic(10.0)
    steps = [c for c in cmds if isinstance(c, StepAside)]
    assert len(steps) == 1 and core.stats.back_offs == 1
    assert steps[0].point_W[0] == pytest.approx(-2.1) and abs(steps[0].point_W[1]) < 1e-9
    assert core._traffic(11.0) == []          # not again before the horizon has passed


def test_uavs_keep_the_session_12_rules_by_default():
    """TrafficConfig.route_rule_kinds = ('ugv',): an idle UAV on a busy teammate's route does not step off it
    by route (the heading rule still applies), and its kind's list is validated."""
    from fleetscan.common.config import RobotConfig
    from fleetscan.common.errors import ConfigError

    core = _distributed_core(2, RobotConfig(), _OpenFloor())
    core.position_W = np.array([0.0, 0.0, 2.0])
    core.idle = True
    core.peers = {1: PeerState(1, np.array([-3.5, 0.0, 2.0]), math.pi / 2, 0.0, 1.0, False)}
    core.peer_routes = {1: (5, np.array([[-3.5, 0.0, 2.0], [4.0, 0.0, 2.0]]))}
    core.peer_progress = {1: (5, 1)}
    assert core._make_way(0.0) == [] and core.stats.side_steps == 0
    with pytest.raises(ConfigError, match="route_rule_kinds"):
        TrafficConfig(route_rule_kinds=("boat",))
    assert TrafficConfig(route_rule_kinds=["uav", "ugv"]).route_rule_kinds == ("uav", "ugv")
