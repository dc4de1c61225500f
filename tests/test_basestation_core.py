"""BaseStationCore: stale odometry after a path was sent (fleetscan issue 3, replanning triggers)."""

from __future__ import annotations

import numpy as np
import pytest

from fleetscan.agent.events import MessageReceived, Ticked
from fleetscan.agent.planning.pipeline import PlannedPath, PlanOutcome
from fleetscan.basestation.core import BaseStationConfig, BaseStationCore
from fleetscan.common.config import RobotConfig
from fleetscan.common.messages import OdometryMsg, PathMsg


class _Planner:
    """Hand-made plans: one path of two viewpoints from the robot's position; records the calls."""

    def __init__(self) -> None:
        self.replans: list[float] = []
        self.visits: list[np.ndarray] = []

    def replan(self, tmap, states, *, assign_to=None, excluded_keys=frozenset(), now_s=0.0, **kw):
        self.replans.append(now_s)
        paths = {}
        for r in (assign_to or sorted(states)):
            p0 = np.asarray(states[r][0], float)
            wps = np.vstack([p0, p0 + [2.0, 0, 0], p0 + [4.0, 0, 0]])
            ises = [np.zeros((0, 3), np.int32), np.array([[1, 2, 3]], np.int32), np.array([[4, 5, 6]], np.int32)]
            paths[r] = PlannedPath(wps, np.array([-1, 10, 11]), np.zeros(3), np.array([0.0, 5.0, 10.0]), ises,
                                   [0], 4.0)
        return PlanOutcome(paths, False, "planned", 2, 2)

    def record_visit(self, tmap, ise_indices):
        self.visits.append(np.asarray(ise_indices))
        return len(ise_indices)


def _odom(t, plan_id, next_wp, idle, x=0.0):
    return MessageReceived(1, OdometryMsg(1, t, np.array([x, 0.0, 2.0]), 0.0, 0.0, 0.0, plan_id, next_wp, idle))


def _core():
    planner = _Planner()
    return BaseStationCore(BaseStationConfig(), {1: RobotConfig()}, object(), planner), planner


def _sent_paths(cmds):
    return [c.msg for c in cmds if hasattr(c, "msg") and isinstance(c.msg, PathMsg)]


def test_odometry_sent_before_the_path_arrived_does_not_replan_or_count_visits():
    core, planner = _core()
    # the robot finished its look-around (a 5-waypoint plan) and is idle
    core.handle(_odom(0.5, -1, 5, True), 0.5)
    sent = _sent_paths(core.handle(Ticked(), 1.0))
    assert len(sent) == 1 and planner.replans == [1.0]
    # odometry the robot sent before it received the path: idle, no plan, the old plan's next waypoint
    core.handle(_odom(1.0, -1, 5, True), 1.5)
    assert _sent_paths(core.handle(Ticked(), 2.0)) == []
    assert planner.replans == [1.0] and planner.visits == []
    # the robot reports the path, then completes it: a replan, and both viewpoints count as visited
    core.handle(_odom(2.5, sent[0].plan_id, 1, False, x=0.5), 2.5)
    core.handle(Ticked(), 3.0)
    core.handle(_odom(12.0, -1, 3, True, x=4.0), 12.0)
    assert len(_sent_paths(core.handle(Ticked(), 12.5))) == 1
    assert planner.replans == [1.0, 12.5]
    assert [v.tolist() for v in planner.visits] == [[[1, 2, 3]], [[4, 5, 6]]]


def test_a_path_never_acknowledged_is_replanned_after_the_timeout():
    core, planner = _core()
    core.handle(_odom(0.5, -1, 5, True), 0.5)
    core.handle(Ticked(), 1.0)
    timeout = core.config.path_ack_timeout_s
    t = 1.5
    while t < 1.0 + timeout:  # the path message was lost: the robot keeps reporting idle
        core.handle(_odom(t, -1, 5, True), t)
        core.handle(Ticked(), t + 0.5)
        t += 1.0
    assert planner.replans == [1.0]
    core.handle(_odom(t, -1, 5, True), t)
    assert len(_sent_paths(core.handle(Ticked(), t + 0.5))) == 1
    assert planner.replans == [1.0, t + 0.5]
    assert planner.visits == []  # the lost path's viewpoints were never visited


def _recording_planner():
    """A _Planner whose replan calls' keyword arguments are kept in ``calls``."""
    planner = _Planner()
    calls = []
    replan = planner.replan

    def recording(tmap, states, **kw):
        calls.append(kw)
        return replan(tmap, states, **kw)

    planner.replan = recording
    return planner, calls


def test_a_busy_robot_is_passed_to_the_planner_as_committed_to_the_rest_of_its_path():
    planner, calls = _recording_planner()
    core = BaseStationCore(BaseStationConfig(), {1: RobotConfig(), 2: RobotConfig()}, object(), planner)
    for rid in (1, 2):
        core.handle(MessageReceived(rid, OdometryMsg(rid, 0.5, np.array([0.0, 10.0 * rid, 2.0]), 0.0, 0.0, 0.0,
                                                     -1, 0, True)), 0.5)
    sent = _sent_paths(core.handle(Ticked(), 1.0))
    assert len(sent) == 2 and calls[-1]["committed"] == {}
    path1, path2 = (next(p for p in sent if p.target_id == r) for r in (1, 2))
    # both report their paths; robot 2 flies on (heading for row 1, 0.5 m done), robot 1 is done with its own
    core.handle(MessageReceived(1, OdometryMsg(1, 1.5, np.array([0.0, 10.0, 2.0]), 0.0, 0.0, 0.0,
                                               path1.plan_id, 1, False)), 1.5)
    core.handle(MessageReceived(2, OdometryMsg(2, 2.0, np.array([0.5, 20.0, 2.0]), 0.0, 0.0, 0.0,
                                               path2.plan_id, 1, False)), 2.0)
    core.handle(MessageReceived(1, OdometryMsg(1, 2.0, np.array([4.0, 10.0, 2.0]), 0.0, 0.0, 0.0, -1, 3, True)),
                2.0)
    assert len(calls) == 1
    core.handle(Ticked(), 3.0)
    assert len(calls) == 2
    kw = calls[-1]
    assert kw["assign_to"] == [1] and set(kw["committed"]) == {2}
    end_W, remaining_m = kw["committed"][2]
    np.testing.assert_allclose(end_W, [4.0, 20.0, 2.0])
    assert remaining_m == pytest.approx(1.5 + 2.0)
    assert kw["excluded_keys"] == {10, 11}


def test_robots_standing_still_are_passed_to_the_planner_as_standing():
    planner, calls = _recording_planner()
    fleet = {1: RobotConfig(), 2: RobotConfig(), 3: RobotConfig()}
    core = BaseStationCore(BaseStationConfig(stationary_speed_mps=0.1), fleet, object(), planner)
    # idle counts whatever the speed (it may be turning on the spot)
    core.handle(MessageReceived(1, OdometryMsg(1, 0.5, np.array([0.0, 0.0, 2.0]), 0.0, 0.5, 0.0, -1, 0, True)), 0.5)
    for rid, speed in ((2, 0.5), (3, 0.05)):   # busy: one flying, one holding (slower than the threshold)
        core.handle(MessageReceived(rid, OdometryMsg(rid, 0.5, np.array([rid * 10.0, 0.0, 2.0]), 0.0, speed, 0.0, 7,
                                                     1, False)), 0.5)
    core.handle(Ticked(), 1.0)
    assert set(calls[-1]["standing"]) == {1, 3}
    np.testing.assert_allclose(calls[-1]["standing"][3], [30.0, 0.0, 2.0])


def test_a_path_flown_within_one_odometry_period_is_reported_and_its_visits_counted():
    """Found on the paper's Powerplant (1 UAV, one-cluster horizon): the base station sent a zero-length path to
    the viewpoint the UAV stood at; the robot flew it between two odometry messages, so no message ever named
    it, no visit was counted, and the same path went out every 4 s for an hour."""
    from fleetscan.agent.core import BASE_STATION_ID, AgentConfig, RobotCore
    from fleetscan.agent.events import OdometryMeasured, PathCompleted, Publish

    core, planner = _core()
    core.handle(_odom(0.5, -1, 5, True), 0.5)
    sent = _sent_paths(core.handle(Ticked(), 1.0))
    assert len(sent) == 1
    robot = RobotCore(AgentConfig(robot_id=1, arch="centralized"), {1: RobotConfig()})
    assert robot.handle(OdometryMeasured(np.array([0.0, 0.0, 2.0]), 0.0, 0.0, 0.0, 5, True), 0.6)  # periodic, -1
    robot.handle(MessageReceived(BASE_STATION_ID, sent[0]), 1.1)
    # the path is done before the next periodic odometry (due at 1.6 s)
    out = robot.handle(PathCompleted(sent[0].plan_id), 1.5)
    odom = [c.msg for c in out if isinstance(c, Publish) and isinstance(c.msg, OdometryMsg)]
    assert len(odom) == 1 and robot.stats.completions_reported_late == 1
    assert (odom[0].plan_id, odom[0].next_waypoint, odom[0].idle) == (sent[0].plan_id, 3, True)
    core.handle(MessageReceived(1, odom[0]), 1.5)
    assert len(_sent_paths(core.handle(Ticked(), 2.0))) == 1                  # replanned, not in flight
    assert [v.tolist() for v in planner.visits] == [[[1, 2, 3]], [[4, 5, 6]]]  # both viewpoints visited
    # a path the periodic odometry has named is not reported again at its end
    p = sent[0]
    later = PathMsg(1, p.plan_id + 1, 2.0, p.waypoints_W, p.viewpoint_keys, p.yaw_at, p.eta_s, p.segment_known_free)
    robot.handle(MessageReceived(BASE_STATION_ID, later), 2.1)
    assert any(isinstance(c, Publish) for c in
               robot.handle(OdometryMeasured(np.array([0.0, 0.0, 2.0]), 0.0, 0.5, 0.1, 1, False), 2.7))
    assert robot.handle(PathCompleted(later.plan_id), 9.0) == []
    assert robot.stats.completions_reported_late == 1
