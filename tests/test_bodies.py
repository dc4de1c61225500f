"""Simulated bodies against kinematic oracles: trapezoidal profiles, dwell, yaw limits, time budget."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetscan.common.config import RobotConfig
from fleetscan.common.errors import InputDataError
from fleetscan.sims.bodies import STOP_CAUSES, TIME_BUDGET_KEYS, TURN_BEFORE_GO_RAD, MotionPlan, RobotBody

DT_S = 0.05


def run(body: RobotBody, plan: MotionPlan | None, t_s: float, dt_s: float = DT_S):
    if plan is not None:
        body.follow(plan)
    events = []
    for _ in range(int(round(t_s / dt_s))):
        events.append(body.step(dt_s))
    return events


def straight(length_m: float, viewpoint_at_end: bool = True) -> MotionPlan:
    wps = np.array([[0.0, 0.0, 2.0], [length_m, 0.0, 2.0]])
    return MotionPlan(wps, np.array([-1, 7 if viewpoint_at_end else -1]), np.array([0.0, 0.0]))


def test_straight_segment_follows_the_trapezoidal_profile():
    cfg = RobotConfig(nominal_speed_mps=0.5, max_accel_mps2=0.5)
    body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
    length = 10.0
    # accelerate 1 s (0.25 m), cruise, brake 1 s (0.25 m): 1 + 19 + 1 = 21 s, then one frame of dwell
    t_expected = 2 * cfg.nominal_speed_mps / cfg.max_accel_mps2 + (length - 0.5) / cfg.nominal_speed_mps
    events = run(body, straight(length), t_expected + cfg.frame_period_s + 1.0)
    reached_at = [i for i, e in enumerate(events) if e.reached_viewpoints]
    assert len(reached_at) == 1
    t_reached = (reached_at[0] + 1) * DT_S
    assert t_reached == pytest.approx(t_expected + cfg.frame_period_s, abs=0.15)
    assert body.odometer_m == pytest.approx(length, abs=1e-9)
    np.testing.assert_allclose(body.position_W, [length, 0.0, 2.0])
    b = body.time_budget_s
    assert b["cruising"] == pytest.approx((length - 0.5) / cfg.nominal_speed_mps, abs=0.3)
    # (the arrival is only known to the step)
    assert b["cruising"] + b["accelerating"] == pytest.approx(t_reached - cfg.frame_period_s, abs=DT_S)
    assert b["dwelling"] == pytest.approx(cfg.frame_period_s, abs=1e-9)
    assert b["idle"] > 0.5


@pytest.mark.parametrize("frames", [1, 3])
def test_a_viewpoint_is_dwelt_at_for_its_frames(frames):
    cfg = RobotConfig(nominal_speed_mps=0.5, max_accel_mps2=0.5, viewpoint_dwell_frames=frames)
    body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
    t_travel = 2 * cfg.nominal_speed_mps / cfg.max_accel_mps2 + (4.0 - 0.5) / cfg.nominal_speed_mps
    events = run(body, straight(4.0), t_travel + frames * cfg.frame_period_s + 1.0)
    reached_at = [i for i, e in enumerate(events) if e.reached_viewpoints]
    assert len(reached_at) == 1
    assert (reached_at[0] + 1) * DT_S == pytest.approx(t_travel + frames * cfg.frame_period_s, abs=0.15)
    assert body.time_budget_s["dwelling"] == pytest.approx(frames * cfg.frame_period_s, abs=1e-9)
    assert cfg.viewpoint_dwell_s == pytest.approx(frames * cfg.frame_period_s)


@pytest.mark.parametrize("frames", [0, 101, 2.5, True])
def test_impossible_dwell_frames_are_refused(frames):
    from fleetscan.common.errors import ConfigError

    with pytest.raises(ConfigError, match="viewpoint_dwell_frames"):
        RobotConfig(viewpoint_dwell_frames=frames)


def test_time_budget_covers_every_stepped_second():
    body = RobotBody(RobotConfig(), [0.0, 0.0, 2.0], 0.0)
    wps = np.array([[0, 0, 2], [3, 0, 2], [3, 3, 2], [0, 3, 4.0]], float)
    plan = MotionPlan(wps, np.array([-1, 1, -1, 2]), np.array([0.0, 2.0, 0.0, -1.0]))
    run(body, plan, 40.0)
    assert set(body.time_budget_s) == set(TIME_BUDGET_KEYS)
    assert sum(body.time_budget_s.values()) == pytest.approx(40.0, abs=1e-6)
    assert body.time_budget_s["turning"] > 0  # the 90 deg corner and the viewpoint yaws


def test_sharp_corner_brakes_and_turns_before_going_on():
    cfg = RobotConfig(max_yaw_rate_radps=0.8)
    body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
    # a U-turn: 5 m east, then 5 m back west to a viewpoint
    wps = np.array([[0, 0, 2], [5, 0, 2], [0, 0, 2]], float)
    plan = MotionPlan(wps, np.array([-1, -1, 3]), np.array([0.0, 0.0, math.pi]))
    body.follow(plan)
    worst, max_x = 0.0, 0.0
    for _ in range(int(60 / DT_S)):
        p0 = body.position_W.copy()
        body.step(DT_S)
        max_x = max(max_x, float(body.position_W[0]))
        step = body.position_W - p0
        if np.linalg.norm(step[:2]) > 1e-6:
            heading = math.atan2(step[1], step[0])
            worst = max(worst, abs(math.remainder(heading - body.yaw_rad, 2 * math.pi)))
    # while it moves, it looks within the allowed angle of where it goes (plus one step of turning)
    assert worst <= TURN_BEFORE_GO_RAD + cfg.max_yaw_rate_radps * DT_S + 1e-9
    # it stopped on the corner (never overshot it) and turned there until within the allowed angle
    assert max_x <= 5.0 + 1e-9
    assert body.time_budget_s["turning"] >= (math.pi - TURN_BEFORE_GO_RAD) / cfg.max_yaw_rate_radps - DT_S


@settings(max_examples=30, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_yaw_rate_never_exceeds_the_limit(yaw0, yaw_goal):
    cfg = RobotConfig(max_yaw_rate_radps=0.8)
    body = RobotBody(cfg, [0.0, 0.0, 2.0], yaw0)
    body.spin(yaw_goal)
    prev = body.yaw_rad
    for _ in range(100):
        body.step(0.1)
        assert abs(math.remainder(body.yaw_rad - prev, 2 * math.pi)) <= 0.8 * 0.1 + 1e-9
        prev = body.yaw_rad
    assert math.remainder(body.yaw_rad - yaw_goal, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    need_s = abs(math.remainder(yaw_goal - yaw0, 2 * math.pi)) / 0.8
    # whole steps of turning: at least the time the rate limit needs, at most one step more (rounding at
    # the boundary), and one step when already aligned
    turning = body.time_budget_s["turning"]
    assert max(0.1, need_s) - 1e-6 <= turning <= max(0.1, need_s) + 0.1 + 1e-6
    assert body.time_budget_s["turning"] + body.time_budget_s["idle"] == pytest.approx(10.0)


def test_ground_robot_stays_on_its_floor():
    body = RobotBody(RobotConfig(kind="ugv", collision_radius_m=0.55), [0.0, 0.0, 0.0], 0.0)
    plan = MotionPlan(np.array([[0, 0, 0], [2, 0, 1.5]], float), np.array([-1, 1]), np.array([0.0, 0.0]))
    run(body, plan, 10.0)
    assert body.position_W[2] == 0.0
    np.testing.assert_allclose(body.position_W[:2], [2.0, 0.0])


def test_bad_plans_and_poses_are_refused():
    with pytest.raises(InputDataError):
        MotionPlan(np.array([[0, 0, 0], [np.nan, 0, 0]]), np.array([-1, 1]), np.array([0.0, 0.0]))
    with pytest.raises(InputDataError):
        MotionPlan(np.zeros((2, 3)), np.array([-1]), np.array([0.0, 0.0]))
    with pytest.raises(InputDataError):
        RobotBody(RobotConfig(), [0.0, np.inf, 0.0], 0.0)


# ---------------------------------------------------------------------------- yaw policy and passing viewpoints


def l_path(known: bool, vp_yaw: float = math.pi / 2) -> MotionPlan:
    """6 m east, then 6 m north to a viewpoint looking north; one more metre north to a final viewpoint."""
    wps = np.array([[0, 0, 2], [6, 0, 2], [6, 6, 2], [6, 7, 2]], float)
    return MotionPlan(wps, np.array([-1, -1, 4, 5]), np.array([0.0, 0.0, vp_yaw, vp_yaw]),
                      known_free=np.array([True, known, known, known]))


def fly(body: RobotBody, plan: MotionPlan, t_s: float):
    """Step ``plan`` for ``t_s``; per step (yaw, heading of the motion or None, events)."""
    body.follow(plan)
    out = []
    for _ in range(int(round(t_s / DT_S))):
        p0 = body.position_W.copy()
        ev = body.step(DT_S)
        d = body.position_W - p0
        heading = math.atan2(d[1], d[0]) if np.linalg.norm(d[:2]) > 1e-9 else None
        out.append((body.yaw_rad, heading, ev))
    return out


def test_known_free_segments_are_flown_facing_the_next_viewpoint():
    cfg = RobotConfig(yaw_policy="known_viewpoint")
    body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
    trace = fly(body, l_path(known=True), 60.0)
    # it turns to the viewpoint's yaw (north) on the first leg at the yaw-rate limit and holds it
    t_turn = (math.pi / 2) / cfg.max_yaw_rate_radps
    k = int(math.ceil(t_turn / DT_S)) + 1
    assert all(abs(math.remainder(y - math.pi / 2, 2 * math.pi)) < 1e-9 for y, _, _ in trace[k:])
    # no stop on the corner: the 90 deg corner costs no turning on the spot (it moved sideways)
    assert body.time_budget_s["turning"] == 0.0
    assert any(h is not None and abs(h) < 1e-6 for _, h, _ in trace[k:])  # flew east looking north
    reached = [v for _, _, ev in trace for v in ev.reached_viewpoints]
    assert reached == [4, 5]


def test_unknown_segments_are_still_flown_looking_ahead():
    cfg = RobotConfig(yaw_policy="known_viewpoint", max_yaw_rate_radps=0.8)
    body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
    trace = fly(body, l_path(known=False), 60.0)
    approach_m = cfg.nominal_speed_mps * math.pi / cfg.max_yaw_rate_radps
    for y, h, _ in trace:
        if h is not None and abs(h) < 1e-6:
            # on the eastward leg, far from the viewpoint: within the camera's allowed angle of the way ahead
            assert abs(math.remainder(y - h, 2 * math.pi)) <= TURN_BEFORE_GO_RAD + cfg.max_yaw_rate_radps * DT_S
    # the corner (6 m from the viewpoint, beyond the approach distance) was braked for and turned at
    assert 6.0 > approach_m
    assert body.time_budget_s["turning"] >= (math.pi / 2 - TURN_BEFORE_GO_RAD) / cfg.max_yaw_rate_radps - DT_S


def test_travel_policy_keeps_the_way_ahead_in_view_on_unknown_approaches():
    """'travel' with approach_view 'keep_ahead': away from the next viewpoint both look ahead; within the approach distance the body
    turns to the viewpoint's yaw on a known free segment, and on one through unknown space only as far
    as keeps its track within TURN_BEFORE_GO_RAD (the camera must see where it goes)."""
    cfg = RobotConfig(approach_view="keep_ahead")
    approach_m = cfg.nominal_speed_mps * math.pi / cfg.max_yaw_rate_radps
    wps = np.array([[0, 0, 2], [8, 0, 2]], float)
    north = math.pi / 2
    runs = {}
    for known in (True, False):
        plan = MotionPlan(wps, np.array([-1, 7]), np.array([0.0, north]), known_free=np.full(2, known))
        body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
        body.follow(plan)
        runs[known] = []
        for _ in range(int(round(40.0 / DT_S))):
            x0 = float(body.position_W[0])
            body.step(DT_S)
            moving = float(body.position_W[0]) - x0 > 1e-9
            runs[known].append((float(body.position_W[0]), body.yaw_rad, 0.0 if moving else None))
    far = [(x, y) for x, y, h in runs[False] if h is not None and x < 8.0 - approach_m - 0.6]
    assert far and [y for _, y in far] == [y for x, y, h in runs[True] if h is not None and x < 8.0 - approach_m - 0.6]
    near_known = [y for x, y, h in runs[True] if h is not None and 7.0 < x < 7.9]
    near_unknown = [y for x, y, h in runs[False] if h is not None and 7.0 < x < 7.9]
    assert near_known and max(near_known) > TURN_BEFORE_GO_RAD + 0.1   # turned towards north on the way
    assert near_unknown and all(abs(y) <= TURN_BEFORE_GO_RAD + 1e-9 for y in near_unknown)
    assert max(near_unknown) == pytest.approx(TURN_BEFORE_GO_RAD)


def _moving_yaw_offsets(body: RobotBody, plan: MotionPlan, t_s: float) -> list[float]:
    """|yaw - heading of the step's motion| of every step in which the body moved horizontally."""
    body.follow(plan)
    offsets = []
    for _ in range(int(round(t_s / DT_S))):
        p0 = body.position_W.copy()
        body.step(DT_S)
        d = body.position_W - p0
        if math.hypot(d[0], d[1]) > 1e-9:
            offsets.append(abs(math.remainder(body.yaw_rad - math.atan2(d[1], d[0]), 2 * math.pi)))
    return offsets


@pytest.mark.parametrize("known", [False, True])
def test_a_short_unknown_approach_is_not_flown_looking_away(known):
    """The Powerplant seed-6 pass (three NNB UAVs): at rest 2 rad off a 1.3 m descent into unknown space to a
    viewpoint (inside the approach distance, so the yaw goal is the viewpoint's), the body turned in flight
    and its camera never saw the roof under the viewpoint.  It now turns on the spot until its yaw is within
    TURN_BEFORE_GO_RAD of the way ahead, and holds it there; on a known free segment it may turn in flight."""
    cfg = RobotConfig()
    heading = math.atan2(-0.55, 1.21)
    wps = np.array([[-29.09, 6.99, 3.64], [-27.88, 6.44, 3.32]])
    plan = MotionPlan(wps, np.array([-1, 11]), np.array([0.0, heading - 0.41]), known_free=np.full(2, known))
    body = RobotBody(cfg, wps[0], -2.5)
    offsets = _moving_yaw_offsets(body, plan, 20.0)
    assert offsets and body.n_passed == 0
    np.testing.assert_allclose(body.position_W, wps[1])
    if known:
        assert max(offsets) > 1.0  # flown while turning, as before
    else:
        assert max(offsets) <= TURN_BEFORE_GO_RAD + cfg.max_yaw_rate_radps * DT_S
        assert body.stops["new_path"] == 0 and body.time_budget_s["turning"] >= (2.5 + heading - TURN_BEFORE_GO_RAD) / \
            cfg.max_yaw_rate_radps - 2 * DT_S


def test_a_way_into_unknown_space_without_a_viewpoint_is_flown_looking_along_it():
    """No viewpoint ahead (a path's plain end): on an unknown segment the body looks along it; on a known free
    one (a side step) it keeps its yaw and moves sideways at once."""
    wps = np.array([[0.0, 0.0, 2.0], [0.0, 3.0, 2.0]])
    for known in (False, True):
        body = RobotBody(RobotConfig(), wps[0], 0.0)
        offsets = _moving_yaw_offsets(body, MotionPlan(wps, np.array([-1, -1]), np.zeros(2),
                                                       known_free=np.full(2, known)), 20.0)
        np.testing.assert_allclose(body.position_W, wps[1])
        if known:
            assert body.yaw_rad == 0.0 and min(offsets) == pytest.approx(math.pi / 2)
        else:
            assert max(offsets) <= TURN_BEFORE_GO_RAD + body.config.max_yaw_rate_radps * DT_S
            assert body.yaw_rad == pytest.approx(math.pi / 2)


def test_a_viewpoint_already_faced_is_flown_through():
    cfg = RobotConfig(yaw_policy="known_viewpoint", pass_viewpoints=True)
    wps = np.array([[0, 0, 2], [5, 0, 2], [10, 0, 2]], float)
    plan = MotionPlan(wps, np.array([-1, 3, 4]), np.array([0.0, 0.0, 0.0]), known_free=np.ones(3, bool))
    body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
    trace = fly(body, plan, 40.0)
    passed = [(i, v) for i, (_, _, ev) in enumerate(trace) for v in ev.passed_viewpoints]
    assert [v for _, v in passed] == [3]
    i = passed[0][0]
    # at nominal speed through the viewpoint, its yaw held for the rest of that step
    assert trace[i][0] == 0.0 and body.n_passed == 1 and body.n_pass_aborted == 0
    # 10 m with one acceleration and one braking (the end is a stop): the oracle of a single straight segment
    t_expected = 2 * cfg.nominal_speed_mps / cfg.max_accel_mps2 + (10.0 - 0.5) / cfg.nominal_speed_mps
    end = next(k for k, (_, _, ev) in enumerate(trace) if 4 in ev.reached_viewpoints)
    assert (end + 1) * DT_S == pytest.approx(t_expected + cfg.frame_period_s, abs=0.15)
    assert body.time_budget_s["dwelling"] == pytest.approx(cfg.frame_period_s)


def test_a_viewpoint_followed_by_a_sharp_unknown_turn_is_stopped_at():
    cfg = RobotConfig(yaw_policy="known_viewpoint", pass_viewpoints=True)
    # the viewpoint looks east; the path then turns north into unknown space: stop, scan, turn, go
    wps = np.array([[0, 0, 2], [5, 0, 2], [5, 5, 2]], float)
    plan = MotionPlan(wps, np.array([-1, 3, 4]), np.array([0.0, 0.0, math.pi / 2]),
                      known_free=np.array([True, True, False]))
    body = RobotBody(cfg, [0.0, 0.0, 2.0], 0.0)
    trace = fly(body, plan, 40.0)
    assert not any(ev.passed_viewpoints for _, _, ev in trace)
    assert [v for _, _, ev in trace for v in ev.reached_viewpoints] == [3, 4]
    assert body.time_budget_s["dwelling"] == pytest.approx(2 * cfg.frame_period_s)


def test_known_free_flags_are_validated():
    with pytest.raises(InputDataError):
        MotionPlan(np.zeros((2, 3)), np.array([-1, 1]), np.zeros(2), known_free=np.ones(3, bool))
    with pytest.raises(Exception):
        RobotConfig(yaw_policy="sideways")


@pytest.mark.parametrize("waypoints", [[[0.0, 0.0, 2.0]], []])
def test_a_plan_done_on_arrival_still_reports_its_completion_once(waypoints):
    """A plan whose only waypoint is where the body stands (or none) is complete at once; whoever sent it
    waits for the completion event (a resumed plan of that shape held a UGV idle to the cap)."""
    body = RobotBody(RobotConfig(), [0.0, 0.0, 2.0], 0.0)
    k = len(waypoints)
    events = run(body, MotionPlan(np.array(waypoints).reshape(-1, 3), np.full(k, -1), np.zeros(k), plan_id=5), 1.0)
    assert [i for i, e in enumerate(events) if e.path_completed] == [0]
    assert not body.busy and body.odometer_m == 0.0
    # a plan that ends normally reports it once too, not again while idle afterwards
    events = run(body, straight(1.0, viewpoint_at_end=False), 10.0)
    assert sum(e.path_completed for e in events) == 1


def test_the_viewpoint_approach_ignores_the_known_free_flags():
    """approach_view 'viewpoint' (an option, unsafe in unknown space): the known free flags change nothing."""
    a = RobotBody(RobotConfig(approach_view="viewpoint"), [0.0, 0.0, 2.0], 0.0)
    b = RobotBody(RobotConfig(approach_view="viewpoint"), [0.0, 0.0, 2.0], 0.0)
    ta = fly(a, l_path(known=True), 40.0)
    tb = fly(b, l_path(known=False), 40.0)
    assert [y for y, _, _ in ta] == [y for y, _, _ in tb]
    np.testing.assert_array_equal(a.position_W, b.position_W)


def test_every_robot_keeps_the_way_ahead_by_default():
    from fleetscan.sims.mission_config import MissionConfig

    cfg = MissionConfig(scene="arena")
    assert cfg.ugv.approach_view == "keep_ahead" and cfg.uav.approach_view == "keep_ahead"
    with pytest.raises(Exception, match="approach_view"):
        RobotConfig(approach_view="sideways")


def test_stops_are_counted_by_cause():
    """A viewpoint, a sharp corner, a gentle corner (no stop), the path's plain end, a commanded stop."""
    body = RobotBody(RobotConfig(), [0.0, 0.0, 2.0], 0.0)
    # 4 m east to a viewpoint, 4 m north (a 90 deg corner at a plain waypoint), 4 m at 20 deg off north
    # (flown without stopping), and the end of the path at a plain waypoint
    wps = np.array([[0, 0, 2], [4, 0, 2], [4, 4, 2], [4, 8, 2],
                    [4 + 4 * math.sin(math.radians(20)), 8 + 4 * math.cos(math.radians(20)), 2]], float)
    plan = MotionPlan(wps, np.array([-1, 5, -1, -1, -1]), np.zeros(5))
    run(body, plan, 60.0)
    assert set(body.stops) == set(STOP_CAUSES)
    # the viewpoint at (4, 0) faces east while the path turns north there: it stops once, as a viewpoint
    assert body.stops == {"viewpoint": 1, "corner": 0, "new_path": 0, "path_end": 1, "commanded": 0}
    plan = MotionPlan(np.array([[wps[-1][0], wps[-1][1], 2.0], [wps[-1][0], 30.0, 2.0], [0.0, 30.0, 2.0]]),
                      np.array([-1, -1, -1]), np.zeros(3))
    body.follow(plan)
    for _ in range(int(round(60.0 / DT_S))):
        body.step(DT_S)
    assert body.stops["corner"] == 1 and body.stops["path_end"] == 2
    body.follow(MotionPlan(np.array([[0.0, 30.0, 2.0], [-10.0, 30.0, 2.0]]), np.array([-1, -1]), np.zeros(2)))
    run(body, None, 5.0)
    body.stop()
    body.stop()  # already at rest: not a second stop
    assert body.stops["commanded"] == 1
    assert body.stops["new_path"] == 0


def test_a_path_received_in_flight_that_turns_sharply_is_a_new_path_stop():
    body = RobotBody(RobotConfig(), [0.0, 0.0, 2.0], 0.0)
    run(body, MotionPlan(np.array([[0, 0, 2], [20, 0, 2]], float), np.array([-1, -1]), np.zeros(2)), 5.0)
    assert body.speed_mps == pytest.approx(RobotConfig().nominal_speed_mps)
    p = body.position_W.copy()
    # re-planned in flight: the new path leaves northwards; the body brakes where it is to turn first
    north = math.pi / 2
    run(body, MotionPlan(np.array([p, p + [0.0, 5.0, 0.0]]), np.array([-1, 3]), np.full(2, north)), 20.0)
    assert body.stops == {"viewpoint": 1, "corner": 0, "new_path": 1, "path_end": 0, "commanded": 0}
    # a new path straight on is flown on at speed: no stop
    body = RobotBody(RobotConfig(), [0.0, 0.0, 2.0], 0.0)
    run(body, MotionPlan(np.array([[0, 0, 2], [20, 0, 2]], float), np.array([-1, -1]), np.zeros(2)), 5.0)
    p = body.position_W.copy()
    run(body, MotionPlan(np.array([p, p + [5.0, 0.5, 0.0]]), np.array([-1, 3]), np.zeros(2)), 20.0)
    assert body.stops["new_path"] == 0 and body.stops["viewpoint"] == 1
