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
    assert [type(c) for c in cmds] == [HoldPosition, StopMotion] and not cmds[0].hold
    assert core.path is None and core.stats.stationary_block_drops == 1 and core.stats.traffic_holds == 1
    # the teammate moved on before the wait was over: the hold is released as usual, nothing dropped
    core.path = _ActivePath(4, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 8]), np.zeros(2),
                            np.zeros(2))
    core._traffic(200.0)
    core.peers = {2: _peer(2, 4.0, 0.0, idle=False, speed=0.5, yaw=math.pi / 2)}   # busy, lower priority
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
