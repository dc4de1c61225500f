"""TrafficPolicy (agent.checks.traffic_policy) against hand-placed teammates, and the core's idle-block rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetscan.agent.checks import PeerState, TrafficConfig, traffic_policy

CFG = TrafficConfig()          # margin 1 m, horizon 4 s, cone 70 deg
R = 1.0                        # UAV radius: safe distance 1 + 1 + 1 = 3 m
SPEED = 0.5                    # reach over the horizon: 2 m
STEP = 3.0 + CFG.side_step_slack_m   # where a side step ends: the safe distance and the slack off the line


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
    assert v.hold and v.evade_to_W is not None and v.evade_to_W[1] == pytest.approx(-STEP)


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
    assert [type(c) for c in cmds] == [HoldPosition, StopMotion] and not cmds[0].hold
    assert core.path is None and core.stats.stationary_block_drops == 1 and core.stats.traffic_holds == 1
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
    assert [type(c) for c in core._traffic(20.0)] == [HoldPosition, StopMotion]
    assert core.stats.stationary_block_drops == 1


def test_a_teammate_with_right_of_way_that_waits_for_us_makes_us_step_aside():
    # robot 1 stands 4 m ahead facing us: it waits for us (we stand in its way); we move off, on a free side
    facing = [_peer(1, 4.0, 0.0, idle=False, speed=0.0, yaw=math.pi)]
    v = _verdict(2, facing, is_free=lambda p: p[1] > 0)
    assert v.hold and v.blocking_stationary and v.evade_to_W[1] == pytest.approx(STEP)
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
    # robot 1 is 4 m to our west, heading east at us (we are a little north of its line): we step to 3 m
    # (and the slack) north of its line
    towards = [_peer(1, -4.0, -0.2, idle=False, speed=0.5, yaw=0.0)]
    rid, point = make_way(2, here, SPEED, R, towards, CFG, lambda p: True)
    assert rid == 1
    np.testing.assert_allclose(point, [0.0, STEP - 0.2, 2.0])
    # that spot is taken: aside and on, away from it along its line; south would take us back across it
    rid, point = make_way(2, here, SPEED, R, towards, CFG, lambda p: p[0] > 1.0)
    np.testing.assert_allclose(point, [STEP, STEP - 0.2, 2.0])
    assert make_way(2, here, SPEED, R, towards, CFG, lambda p: p[1] < 0) is None
    # waiting for us (standing, facing us) counts too; heading elsewhere, idle, or too far does not
    assert make_way(2, here, SPEED, R, [_peer(1, -4.0, 0.0, idle=False, speed=0.0, yaw=0.0)], CFG,
                    lambda p: True) is not None
    assert make_way(2, here, SPEED, R, [_peer(1, -4.0, 0.0, idle=False, speed=0.5, yaw=math.pi / 2)], CFG,
                    lambda p: True) is None
    assert make_way(2, here, SPEED, R, [_peer(1, -4.0, 0.0, idle=True)], CFG, lambda p: True) is None
    assert make_way(2, here, SPEED, R, [_peer(1, -6.0, 0.0, idle=False, speed=0.5)], CFG, lambda p: True) is None
    assert make_way(2, here, SPEED, R, towards, CFG, None) is None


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
    # the declared-free start box: its unknown voxels count as free, a faint surface in it does not
    box = (np.array([2.5, 2.5, 1.5]), np.array([3.5, 3.5, 2.5]))
    assert known_free_segment(a, b, tsdf, w2, 0.3, spec, 1.0, declared_free_W=box)
    w3 = w2.copy()
    w3[tuple(spec.world_to_index(np.array([[3.0, 2.8, 2.0]]))[0])] = 0.1
    t3 = tsdf.copy()
    t3[tuple(spec.world_to_index(np.array([[3.0, 2.8, 2.0]]))[0])] = -0.1
    assert not known_free_segment(a, b, t3, w3, 0.3, spec, 1.0, declared_free_W=box)
    # outside the box, unknown is unknown
    assert not known_free_segment(a, b, tsdf, w2, 0.3, spec, 1.0, declared_free_W=(box[0] + 2.0, box[1] + 2.0))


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
    core.peers = {1: _peer(1, -20.0, 0.0, idle=False, speed=0.5, yaw=math.pi)}     # gone by: we are behind it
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
    assert v.hold and v.evade_to_W[1] == pytest.approx(-STEP)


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


def _travelling(rid, x, y, travel, speed=0.0, yaw=0.0, idle=False):
    return PeerState(rid, np.array([x, y, 2.0]), yaw, speed, R, idle, np.array([*travel, 0.0]))


def test_teammates_are_judged_by_where_they_go_not_where_they_face():
    """Odometry's travel direction (to the next waypoint) stands for the heading: at the start of a
    5-UAV Powerplant mission robots waiting head-on for each other faced elsewhere (not turned yet),
    so neither stepped aside and both waited until one dropped its path."""
    from fleetscan.agent.checks import make_way

    # robot 1 (right of way) stands 4 m ahead, facing north, but its path leads west at us: we step aside
    waits = [_travelling(1, 4.0, 0.0, (-1.0, 0.0), yaw=math.pi / 2)]
    v = _verdict(2, waits, is_free=lambda p: True)
    assert v.hold and v.blocking_stationary and v.evade_to_W is not None
    # its path leads north: it does not wait for us, we only wait
    assert _verdict(2, [_travelling(1, 4.0, 0.0, (0.0, 1.0), yaw=math.pi)], is_free=lambda p: True) \
        .evade_to_W is None
    # an idle robot makes way for a busy teammate whose path leads at it, facing elsewhere
    here = np.array([0.0, 0.0, 2.0])
    assert make_way(2, here, SPEED, R, [_travelling(1, -4.0, 0.0, (1.0, 0.0), yaw=-math.pi / 2)], CFG,
                    lambda p: True) is not None
    assert make_way(2, here, SPEED, R, [_travelling(1, -4.0, 0.0, (0.0, -1.0), yaw=0.0)], CFG,
                    lambda p: True) is None
    # zero (no path, or an older sender): the heading stands in
    assert _travelling(1, 0.0, 0.0, (0.0, 0.0), yaw=math.pi).direction() == pytest.approx([-1.0, 0.0, 0.0])


def test_a_side_step_clears_the_teammates_line_not_the_line_between_us():
    # robot 1 waits 4 m ahead, 1 m north of us; its path leads west along y = 1: we step to 3 m (and the
    # slack) south of that line, not 3 m from the line between us
    v = _verdict(2, [_travelling(1, 4.0, 1.0, (-1.0, 0.0))], is_free=lambda p: True)
    np.testing.assert_allclose(v.evade_to_W, [0.0, 1.0 - STEP, 2.0])
    # that spot is not free: aside and on, away from it along its line
    v = _verdict(2, [_travelling(1, 4.0, 1.0, (-1.0, 0.0))], is_free=lambda p: p[0] < -1.0)
    np.testing.assert_allclose(v.evade_to_W, [-STEP, 1.0 - STEP, 2.0])
    # on its line: either side, ours (here the north) taken by a third robot
    peers = [_travelling(1, 4.0, 0.0, (-1.0, 0.0)), _peer(3, 0.0, 3.5, idle=True)]
    np.testing.assert_allclose(_verdict(2, peers, is_free=lambda p: True).evade_to_W, [0.0, -STEP, 2.0])


def test_a_robot_that_stepped_aside_waits_until_the_teammate_has_passed():
    """Off the line our own way is clear at once; resuming then took the robot back across the teammate's
    line before it passed (measured on the test scene: aside and back every 2 s for the rest of the
    mission, the teammate waiting for it)."""
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import HoldPosition, StepAside
    from fleetscan.common.config import RobotConfig

    def core_aside():
        core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
        core._side_step_free_fn = lambda: (lambda p: True)
        core.position_W = np.array([0.0, 0.0, 2.0])
        core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 7]), np.zeros(2),
                                np.zeros(2))
        core.next_waypoint = 1
        core.peers = {1: _travelling(1, 4.0, 0.0, (-1.0, 0.0))}        # waits for us, right of way
        cmds = core._traffic(0.0)
        assert [type(c) for c in cmds] == [HoldPosition, StepAside]
        core.position_W = np.asarray(cmds[1].point_W, float)           # the body got there
        return core

    core = core_aside()
    assert abs(core.position_W[1]) == pytest.approx(STEP)
    assert core._traffic(2.0) == [] and core._holding                  # our way is clear; its is not yet
    core.peers = {1: _travelling(1, 2.0, 0.0, (-1.0, 0.0), speed=0.5)}
    assert core._traffic(4.0) == [] and core._holding                  # coming by
    core.peers = {1: _travelling(1, -0.5, 0.0, (-1.0, 0.0), speed=0.5)}
    assert [c.hold for c in core._traffic(9.0) if isinstance(c, HoldPosition)] == [False]    # gone by
    # it never comes (it waits for someone else): after stationary_block_replan_s we go on
    core = core_aside()
    assert core._traffic(9.0) == []
    assert [c.hold for c in core._traffic(10.0) if isinstance(c, HoldPosition)] == [False]
    # it has no path any more
    core = core_aside()
    core.peers = {1: _travelling(1, 4.0, 0.0, (0.0, 0.0), idle=True)}
    assert [c.hold for c in core._traffic(1.0) if isinstance(c, HoldPosition)] == [False]


def test_odometry_carries_the_travel_direction_and_bad_odometry_is_dropped():
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import MessageReceived, OdometryMeasured, Publish
    from fleetscan.common.config import RobotConfig
    from fleetscan.common.messages import OdometryMsg

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})

    def odom_out(t):
        out = core.handle(OdometryMeasured(np.array([0.0, 0.0, 2.0]), 0.0, 0.0, 0.0, 1, core.path is None), t)
        return [c.msg for c in out if isinstance(c, Publish) and isinstance(c.msg, OdometryMsg)][0]

    np.testing.assert_array_equal(odom_out(0.0).travel_dir_W, np.zeros(3))          # no path
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [0.0, 4.0, 5.0]]), np.array([-1, 7]), np.zeros(2),
                            np.zeros(2))
    np.testing.assert_allclose(odom_out(10.0).travel_dir_W, [0.0, 0.8, 0.6])
    good = OdometryMsg(1, 0.0, np.array([1.0, 0.0, 2.0]), 0.0, 0.5, 0.0, 4, 1, False, np.array([1.0, 0.0, 0.0]))
    core.handle(MessageReceived(1, good), 0.0)
    assert core.peers[1].direction() == pytest.approx([1.0, 0.0, 0.0])
    for bad in (np.array([np.nan, 0.0, 0.0]), np.zeros(2)):
        before = core.stats.messages_dropped
        core.handle(MessageReceived(1, OdometryMsg(1, 1.0, np.zeros(3), 0.0, 0.5, 0.0, 4, 1, False, bad)), 1.0)
        assert core.stats.messages_dropped == before + 1 and core.peers[1].position_W[0] == 1.0


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=300, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(2.2, 4.9), st.floats(-1.2, 1.2), st.floats(-0.6, 0.6))
def test_after_a_side_step_the_teammate_is_no_longer_held(theta, dist, lateral, skew):
    """Wherever the teammate with right of way waits for us on its line, the spot we step to lets it pass:
    its own test (closest approach < safe) no longer holds it.  Exactly at the safe distance it did, for
    rounding, in 63 % of random layouts (review of session 9)."""
    from fleetscan.agent.checks import make_way

    u = np.array([math.cos(theta), math.sin(theta), 0.0])             # the teammate's line
    n = np.array([-u[1], u[0], 0.0])
    here = np.array([0.0, 0.0, 2.0])
    peer_W = here - dist * u + lateral * n                             # behind us on its line, a little off it
    travel = u + skew * n
    travel /= np.linalg.norm(travel)
    peer = PeerState(1, peer_W, theta + 2.0, 0.0, R, False, travel)    # facing elsewhere, waiting for us
    v = traffic_policy(2, here, -travel, SPEED, R, [peer], CFG, lambda p: True)
    idle_spot = make_way(2, here, SPEED, R, [PeerState(1, peer_W, theta, 0.5, R, False, travel)], CFG,
                         lambda p: True)
    for spot in ([v.evade_to_W] if v.evade_to_W is not None else []) + ([idle_spot[1]] if idle_spot else []):
        assert float(np.linalg.norm(spot - here)) > 0.2                # a real move
        us = PeerState(2, spot, 0.0, 0.0, R, False)
        assert not traffic_policy(1, peer_W, travel, SPEED, R, [us], CFG).hold


def test_the_wait_after_a_side_step_ends_when_the_teammate_goes_or_our_path_does():
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.agent.events import HoldPosition, StepAside, StopMotion
    from fleetscan.common.config import RobotConfig

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    core._side_step_free_fn = lambda: (lambda p: True)
    core.position_W = np.array([0.0, 0.0, 2.0])
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 7]), np.zeros(2),
                            np.zeros(2))
    core.next_waypoint = 1
    core.peers = {1: _travelling(1, 4.0, 0.0, (-1.0, 0.0))}
    cmds = core._traffic(0.0)
    spot = np.asarray(cmds[1].point_W, float)
    # while stepping, odometry reports the way to the spot, not along the held path
    np.testing.assert_allclose(core._travel_dir(), (spot - core.position_W) / np.linalg.norm(spot - core.position_W))
    core.position_W = spot
    np.testing.assert_allclose(core._travel_dir(), (np.array([10.0, 0.0, 2.0]) - spot)
                               / np.linalg.norm(np.array([10.0, 0.0, 2.0]) - spot))
    assert core._traffic(1.0) == [] and core._holding
    del core.peers[1]                                                   # it left the team (timed out)
    assert [c.hold for c in core._traffic(2.0) if isinstance(c, HoldPosition)] == [False]
    assert core._made_way_for is None
    # our path is dropped meanwhile (a check, or the base station): nothing is held, nothing waited for
    core.peers = {1: _travelling(1, 4.0, 0.0, (-1.0, 0.0))}
    core.position_W = np.array([0.0, 0.0, 2.0])
    assert StepAside in [type(c) for c in core._traffic(3.0)]
    core.path = None
    assert [type(c) for c in core._traffic(4.0)] == [HoldPosition] and not core._holding
    assert core._made_way_for is None and StopMotion not in [type(c) for c in core._traffic(5.0)]


def test_a_robot_dwelling_at_a_viewpoint_reports_the_way_on():
    from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
    from fleetscan.common.config import RobotConfig

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    core.position_W = np.array([3.0, 0.0, 2.0])
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [3.0, 0.0, 2.0], [3.0, 5.0, 2.0]]), np.array([-1, 7, 8]),
                            np.zeros(3), np.zeros(3))
    core.next_waypoint = 1                                              # at waypoint 1, not yet passed
    np.testing.assert_allclose(core._travel_dir(), [0.0, 1.0, 0.0])
    core.next_waypoint, core.position_W = 2, np.array([3.0, 5.0, 2.0])  # at the end
    np.testing.assert_array_equal(core._travel_dir(), np.zeros(3))


def test_odometry_with_a_bad_speed_or_position_is_dropped_by_robots_and_the_base_station():
    from fleetscan.agent.core import AgentConfig, RobotCore
    from fleetscan.agent.events import MessageReceived
    from fleetscan.basestation.core import BaseStationConfig, BaseStationCore
    from fleetscan.common.config import RobotConfig
    from fleetscan.common.messages import OdometryMsg

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    base = BaseStationCore(BaseStationConfig(), {1: RobotConfig(), 2: RobotConfig()}, None, None)
    for speed, pos in ((math.nan, np.zeros(3)), (-0.1, np.zeros(3)), (0.5, np.array([0.0, math.inf, 0.0])),
                       (0.5, np.zeros(4))):
        msg = OdometryMsg(1, 1.0, pos, 0.0, speed, 0.0, 4, 1, False)
        core.handle(MessageReceived(1, msg), 1.0)
        if pos.shape == (3,) and np.isfinite(pos).all():
            continue                                                    # the base station does not use speeds
        base.handle(MessageReceived(1, msg), 1.0)
    assert core.stats.messages_dropped == 4 and 1 not in core.peers
    assert base.stats.messages_dropped == 2 and 1 not in base.robots
