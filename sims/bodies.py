"""Simulated robot bodies: a quadrotor (x, y, z, yaw) and a ground robot (x, y, yaw on the floor).

A body tracks a path of waypoints at the nominal speed with an acceleration
limit (trapezoidal speed profile per segment: it slows down to stop at every
viewpoint) and a yaw-rate limit.  While travelling it looks where it flies
(the heading of the current segment: the fixed forward camera then maps the
way ahead, which is what makes the ObstacleCheck effective when paths cross
unknown space); within the *approach distance* of the next viewpoint (the
path length it covers at nominal speed while turning half a circle) it turns
towards that viewpoint's yaw, so it arrives already looking at what it is to
scan (``approach_view = 'keep_ahead'``, the default: on a segment that crosses
unknown space, not flagged known free, only as far as keeps the way ahead within
``TURN_BEFORE_GO_RAD``, the rest of the turn being made at the viewpoint).  At a
corner sharper than ``TURN_BEFORE_GO_RAD`` it brakes to a stop on the corner and
turns there before flying on, and so it does wherever its yaw is further than that
off a segment into unknown space (a path received in flight, a short approach); a
segment into unknown space without a viewpoint ahead is flown looking along it.
At a viewpoint it stops, finishes turning and dwells for one frame period so that
a depth frame is captured there.  A ground robot keeps z = floor.

Pure state machine: ``step(dt_s)`` advances simulated time; no clock is read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetscan.common.config import RobotConfig
from fleetscan.common.errors import InputDataError
from fleetscan.common.geometry import wrap_angle


@dataclass
class MotionPlan:
    """A path to follow.

    Attributes
    ----------
    waypoints_W : (k, 3) float64
        Body positions to pass through, the first being the start of the path.
    viewpoint_at : (k,) int64
        For each waypoint, the viewpoint id it realises, or -1 for a plain waypoint (any other value, also negative, is a place to stop, turn and capture).
    yaw_at : (k,) float64
        Yaw to hold at viewpoint waypoints (ignored where ``viewpoint_at == -1``).
    plan_id : int
        Identifier of the high-level plan this path belongs to.
    known_free : (k,) bool or None
        For each waypoint, whether the segment ending there lies in known free space (the planner's
        :attr:`~fleetscan.agent.planning.pipeline.PlannedPath.segment_known_free`); None: no segment is.
    """

    waypoints_W: np.ndarray
    viewpoint_at: np.ndarray
    yaw_at: np.ndarray
    plan_id: int = 0
    known_free: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.waypoints_W = np.asarray(self.waypoints_W, dtype=np.float64).reshape(-1, 3)
        self.viewpoint_at = np.asarray(self.viewpoint_at, dtype=np.int64).reshape(-1)
        self.yaw_at = np.asarray(self.yaw_at, dtype=np.float64).reshape(-1)
        k = len(self.waypoints_W)
        if len(self.viewpoint_at) != k or len(self.yaw_at) != k:
            raise InputDataError("waypoints, viewpoint_at and yaw_at must have the same length")
        if self.known_free is None:
            self.known_free = np.zeros(k, dtype=bool)
        self.known_free = np.asarray(self.known_free, dtype=bool).reshape(-1)
        if len(self.known_free) != k:
            raise InputDataError(f"known_free has {len(self.known_free)} entries for {k} waypoints")
        if not np.all(np.isfinite(self.waypoints_W)):
            raise InputDataError("motion plan has non-finite waypoints")

    @property
    def length_m(self) -> float:
        if len(self.waypoints_W) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.waypoints_W, axis=0), axis=1).sum())


#: the body flies a segment only once it heads within this angle of it (the 90 deg camera then sees the
#: way ahead with margin); at sharper corners it brakes and turns first
TURN_BEFORE_GO_RAD = math.radians(30.0)


#: slack on yaw comparisons against ``TURN_BEFORE_GO_RAD`` (a 'keep_ahead' yaw goal sits exactly on it)
_YAW_EPS_RAD = 1e-6


#: a viewpoint is flown through when the body's yaw is this close to the viewpoint's on arrival
PASS_YAW_TOLERANCE_RAD = math.radians(2.0)


#: where a body's time goes: no plan to follow; turning on the spot (look-around, at a viewpoint, or
#: braked before a sharp corner); holding still at a viewpoint for its frame; flying at the nominal speed;
#: flying slower (accelerating or braking for a stop)
TIME_BUDGET_KEYS = ("idle", "turning", "dwelling", "cruising", "accelerating")

#: why a moving body came to rest (:attr:`RobotBody.stops`): at a viewpoint (to turn to its yaw and dwell for
#: its frame; also a viewpoint that ends the path, and a planned fly-through given up because the yaw was not
#: reached); on a corner sharper than ``TURN_BEFORE_GO_RAD`` (to turn before flying on); braked in place to
#: turn onto the first segment of a path received in flight that leaves sharply from the way it was going;
#: at the plain end of its path (also a step-aside spot); or commanded (an emergency stop, a traffic hold or
#: a dropped path: :meth:`RobotBody.stop`)
STOP_CAUSES = ("viewpoint", "corner", "new_path", "path_end", "commanded")


def summed_counts(a: dict, b: dict) -> dict:
    """Key-wise sum of two body counters (time budgets or stops; a key missing from one counts 0), in their
    order: a robot's counts plus those of the bodies it had before a kill or a restart."""
    return {k: a.get(k, 0) + b.get(k, 0) for k in dict.fromkeys([*a, *b])}


#: what a body was doing at the end of its last ``step`` (:attr:`RobotBody.mode`): no plan; turning on the spot
#: without a plan (look-around); stopped at a viewpoint (turning to its yaw or dwelling); braked at a sharp
#: corner, turning; moving while looking along the segment; moving while turning to / holding the next
#: viewpoint's yaw
BODY_MODES = ("idle", "spinning", "at_viewpoint", "corner_turn", "travelling", "approaching")


@dataclass
class BodyEvents:
    """What happened during one ``step``."""

    reached_viewpoints: list[int] = field(default_factory=list)
    #: of those, the ones flown through without stopping (their frame is due at the end of the step)
    passed_viewpoints: list[int] = field(default_factory=list)
    path_completed: bool = False
    distance_m: float = 0.0


class RobotBody:
    """Kinematic body following a :class:`MotionPlan`.

    Parameters
    ----------
    config : RobotConfig
    position_W : (3,) float
        Initial body position (a ground robot's z is its floor height).
    yaw_rad : float
    """

    def __init__(self, config: RobotConfig, position_W, yaw_rad: float) -> None:
        self.config = config
        self.position_W = np.asarray(position_W, dtype=np.float64).reshape(3).copy()
        if not np.all(np.isfinite(self.position_W)) or not math.isfinite(yaw_rad):
            raise InputDataError(f"initial pose is not finite: {self.position_W.tolist()}, {yaw_rad}")
        self.floor_z = float(self.position_W[2])
        self.yaw_rad = float(yaw_rad)
        self.speed_mps = 0.0
        self.odometer_m = 0.0
        self._plan: MotionPlan | None = None
        self._target = 0
        self._dwell_s = 0.0
        self._completion_due = False
        self._corner_cache: dict[int, bool] = {}
        self._hold_yaw: float | None = None
        #: yaw held for the rest of the current step after flying through a viewpoint (its frame is taken then)
        self._passed_yaw: float | None = None
        #: viewpoints flown through, and passes given up because the yaw was not reached in time (stopped instead)
        self.n_passed = 0
        self.n_pass_aborted = 0
        #: simulated seconds spent per activity (see :data:`TIME_BUDGET_KEYS`); they sum to the stepped time
        self.time_budget_s: dict[str, float] = dict.fromkeys(TIME_BUDGET_KEYS, 0.0)
        #: times the body came to rest from motion, per cause (see :data:`STOP_CAUSES`)
        self.stops: dict[str, int] = dict.fromkeys(STOP_CAUSES, 0)
        #: activity at the end of the last step (one of :data:`BODY_MODES`)
        self.mode = "idle"

    # ------------------------------------------------------------------ control
    def follow(self, plan: MotionPlan, from_index: int = 0) -> None:
        """Start following ``plan`` (replaces the current one; the body keeps its speed).

        ``from_index``: the first waypoint still to reach (resuming a plan after a hold: the body
        heads straight back to it, and its waypoint indices stay those of the plan its sender knows).
        """
        if self.config.kind == "ugv":
            plan.waypoints_W[:, 2] = self.floor_z
        self._plan = plan
        self._corner_cache: dict[int, bool] = {}
        self._target = min(max(int(from_index), 0), len(plan.waypoints_W))
        # skip a first waypoint that is where we already are
        if self._target == 0 and len(plan.waypoints_W) \
                and np.linalg.norm(plan.waypoints_W[0] - self.position_W) < 1e-6 and plan.viewpoint_at[0] == -1:
            self._target = 1
        # a plan that is done on arrival still ends with a completion event: whoever sent it waits for one
        self._completion_due = self._target >= len(plan.waypoints_W)
        self._dwell_s = 0.0

    def stop(self) -> None:
        """Drop the current plan and brake (emergency stop / wait)."""
        if self.speed_mps > 0.0:
            self.stops["commanded"] += 1
        self._plan = None
        self.speed_mps = 0.0

    def spin(self, yaw_rad: float) -> None:
        """Stand still and turn to ``yaw_rad`` (used for the initial look-around)."""
        self._plan = None
        self._hold_yaw = float(yaw_rad)

    @property
    def busy(self) -> bool:
        return self._plan is not None and self._target < len(self._plan.waypoints_W)

    @property
    def plan(self) -> MotionPlan | None:
        return self._plan

    @property
    def completion_due(self) -> bool:
        """The current plan was done on arrival and its completion is still to be reported."""
        return self._plan is not None and self._completion_due

    @property
    def next_waypoint_index(self) -> int:
        return self._target

    # ------------------------------------------------------------------ dynamics
    def _turn_towards(self, yaw_goal: float, dt_s: float) -> bool:
        err = wrap_angle(yaw_goal - self.yaw_rad)
        max_step = self.config.max_yaw_rate_radps * dt_s
        if abs(err) <= max_step:
            self.yaw_rad = wrap_angle(yaw_goal)
            return True
        self.yaw_rad = wrap_angle(self.yaw_rad + math.copysign(max_step, err))
        return False

    def step(self, dt_s: float) -> BodyEvents:
        """Advance ``dt_s`` seconds of simulated time."""
        ev = BodyEvents()
        budget = self.time_budget_s
        if self._hold_yaw is not None and self._plan is None:
            budget["turning"] += dt_s
            self.mode = "spinning"
            if self._turn_towards(self._hold_yaw, dt_s):
                self._hold_yaw = None
            return ev
        plan = self._plan
        if plan is None or self._target >= len(plan.waypoints_W):
            budget["idle"] += dt_s
            self.mode = "idle"
            self.speed_mps = 0.0
            if plan is not None and self._completion_due:
                self._completion_due = False
                ev.path_completed = True
            return ev
        remaining_s = dt_s
        self._passed_yaw = None
        while remaining_s > 1e-9 and self._target < len(plan.waypoints_W):
            tgt = plan.waypoints_W[self._target]
            vp = int(plan.viewpoint_at[self._target])
            delta = tgt - self.position_W
            dist = float(np.linalg.norm(delta))
            yaw_goal = self._travel_yaw(plan, delta, dist) if self._passed_yaw is None else self._passed_yaw
            if dist < 1e-6:
                # at the waypoint: viewpoints need the yaw and one frame period of dwell
                if vp != -1 and self.speed_mps > 0.0 and self.config.pass_viewpoints:
                    # arrived at speed: the pass was planned (see _can_pass)
                    vp_yaw = float(plan.yaw_at[self._target])
                    if abs(wrap_angle(vp_yaw - self.yaw_rad)) <= PASS_YAW_TOLERANCE_RAD:
                        self.yaw_rad = wrap_angle(vp_yaw)
                        self._passed_yaw = self.yaw_rad
                        ev.reached_viewpoints.append(vp)
                        ev.passed_viewpoints.append(vp)
                        self.n_passed += 1
                        self._target += 1
                        continue
                    self.n_pass_aborted += 1
                    self.stops["viewpoint"] += 1
                    self.speed_mps = 0.0
                if vp != -1:
                    self.mode = "at_viewpoint"
                    aligned = self._turn_towards(float(plan.yaw_at[self._target]), remaining_s)
                    if not aligned:
                        budget["turning"] += remaining_s
                        remaining_s = 0.0
                        break
                    self._dwell_s += remaining_s
                    if self._dwell_s < self.config.viewpoint_dwell_s:
                        budget["dwelling"] += remaining_s
                        remaining_s = 0.0
                        break
                    left_s = self._dwell_s - self.config.viewpoint_dwell_s
                    budget["dwelling"] += remaining_s - left_s
                    remaining_s = left_s
                    self._dwell_s = 0.0
                    ev.reached_viewpoints.append(vp)
                self._target += 1
                continue
            if yaw_goal is not None:
                self._turn_towards(yaw_goal, remaining_s)
                heading = math.atan2(float(delta[1]), float(delta[0]))
                if self._must_turn_first(plan, yaw_goal, heading):
                    # a sharp corner, or a way into unknown space the camera is not looking along: brake and
                    # turn before flying into space it has not looked at
                    v_new = max(0.0, self.speed_mps - self.config.max_accel_mps2 * remaining_s)
                    move = min(0.5 * (self.speed_mps + v_new) * remaining_s, dist)
                    self.position_W = self.position_W + delta / dist * move
                    ev.distance_m += move
                    if self.speed_mps > 0.0 and v_new == 0.0:
                        # in motion here only on the first segment of a path received in flight (a corner
                        # of the path is arrived at at rest, counted there)
                        self.stops["new_path"] += 1
                    self.speed_mps = v_new
                    self.mode = "corner_turn"
                    budget["turning"] += remaining_s
                    remaining_s = 0.0
                    break
            self.mode = "travelling" if yaw_goal is None or yaw_goal == math.atan2(float(delta[1]), float(delta[0])) \
                else "approaching"
            # trapezoidal profile: brake to stop at viewpoints and at the end of the path
            stop_here = ((vp != -1 and not self._can_pass(plan, dist)) or self._target == len(plan.waypoints_W) - 1
                         or self._sharp_corner_at(plan))
            a = self.config.max_accel_mps2
            v_cap = self.config.nominal_speed_mps
            if stop_here:
                v_cap = min(v_cap, math.sqrt(2.0 * a * dist))
            v_new = min(v_cap, self.speed_mps + a * remaining_s) if self.speed_mps <= v_cap else v_cap
            v_avg = max(0.5 * (self.speed_mps + v_new), 1e-3)
            t_need = dist / v_avg
            cruise = abs(v_new - self.config.nominal_speed_mps) < 1e-9 and abs(self.speed_mps - v_new) < 1e-9
            if t_need <= remaining_s:
                budget["cruising" if cruise else "accelerating"] += t_need
                self.position_W = tgt.copy()
                ev.distance_m += dist
                remaining_s -= t_need
                if stop_here:
                    self.stops[self._stop_cause(plan, vp)] += 1
                self.speed_mps = 0.0 if stop_here else v_new
            else:
                budget["cruising" if cruise else "accelerating"] += remaining_s
                move = v_avg * remaining_s
                self.position_W = self.position_W + delta / dist * move
                ev.distance_m += move
                self.speed_mps = v_new
                remaining_s = 0.0
        if remaining_s > 1e-9:
            budget["idle"] += remaining_s  # the path ended within the step
            self.mode = "idle"
        if self._target >= len(plan.waypoints_W):
            ev.path_completed = True
            self.speed_mps = 0.0
        self.odometer_m += ev.distance_m
        return ev

    def _must_turn_first(self, plan: MotionPlan, yaw_goal: float, heading: float) -> bool:
        """Brake and turn on the spot instead of flying on: the yaw is more than ``TURN_BEFORE_GO_RAD`` off the
        segment's heading and the body is to look along it (``yaw_goal`` is the heading), or the segment
        crosses unknown space and the body is to look within ``TURN_BEFORE_GO_RAD`` of it (a 'keep_ahead'
        approach).

        The second case is why a UAV flew 0.56 m over an unseen roof (the paper's Powerplant, three NNB UAVs,
        seed 6): on a short approach into unknown space it turned towards the viewpoint's yaw while flying,
        from 2 rad off its track, and its level camera never saw the roof under the viewpoint.
        """
        if abs(wrap_angle(heading - self.yaw_rad)) <= TURN_BEFORE_GO_RAD + _YAW_EPS_RAD:
            return False
        if yaw_goal == heading:
            return True
        return (not bool(plan.known_free[self._target])
                and abs(wrap_angle(yaw_goal - heading)) <= TURN_BEFORE_GO_RAD + _YAW_EPS_RAD)

    def _stop_cause(self, plan: MotionPlan, vp: int) -> str:
        """Why the body stops at the current target (one it arrives at with ``stop_here``)."""
        if vp != -1:
            return "viewpoint"
        if self._target == len(plan.waypoints_W) - 1:
            return "path_end"
        return "corner"

    def _sharp_corner_at(self, plan: MotionPlan) -> bool:
        """The path turns by more than ``TURN_BEFORE_GO_RAD`` (in heading) at the current target.

        The body then arrives there at rest and turns on the spot: braking only after the corner
        would carry it along the new segment before its camera has looked that way.
        """
        k = self._target
        if k + 1 >= len(plan.waypoints_W):
            return False
        if k in self._corner_cache:
            return self._corner_cache[k]
        a = plan.waypoints_W[k] - (plan.waypoints_W[k - 1] if k > 0 else self.position_W)
        b = plan.waypoints_W[k + 1] - plan.waypoints_W[k]
        sharp = False
        if self._looks_at_viewpoint(plan, k + 1):
            sharp = False  # the next segment is flown looking at the viewpoint, not along it
        elif self._looks_at_viewpoint(plan, k) and math.hypot(b[0], b[1]) > 0.25 * float(np.linalg.norm(b)):
            # arriving with the yaw held for the viewpoint ahead, leaving along b
            held = self._next_viewpoint_yaw(plan)
            sharp = held is not None and abs(wrap_angle(math.atan2(b[1], b[0]) - held)) > TURN_BEFORE_GO_RAD
        elif math.hypot(a[0], a[1]) > 1e-6 and math.hypot(b[0], b[1]) > 0.25 * float(np.linalg.norm(b)):
            turn = wrap_angle(math.atan2(b[1], b[0]) - math.atan2(a[1], a[0]))
            sharp = abs(turn) > TURN_BEFORE_GO_RAD
        self._corner_cache[k] = sharp
        return sharp

    def _looks_at_viewpoint(self, plan: MotionPlan, k: int) -> bool:
        """The segment ending at waypoint ``k`` is flown at the next viewpoint's yaw (policy 'known_viewpoint')."""
        return (self.config.yaw_policy == "known_viewpoint" and 0 <= k < len(plan.waypoints_W)
                and bool(plan.known_free[k]))

    def _to_next_viewpoint_m(self, plan: MotionPlan, dist: float) -> float:
        """Path length from here to the next viewpoint (``dist`` being the distance to the current target)."""
        idx = np.flatnonzero(plan.viewpoint_at[self._target:] != -1)
        k = self._target + int(idx[0])
        return dist + (float(np.linalg.norm(np.diff(plan.waypoints_W[self._target:k + 1], axis=0), axis=1).sum())
                       if k > self._target else 0.0)

    def _travel_yaw(self, plan: MotionPlan, delta: np.ndarray, dist: float) -> float | None:
        """Heading of the current segment, or the next viewpoint's yaw once within the approach distance
        (policy 'known_viewpoint': also on the whole of a segment in known free space)."""
        vp_yaw = self._next_viewpoint_yaw(plan)
        horizontal = math.hypot(float(delta[0]), float(delta[1]))
        level = horizontal >= 0.25 * dist and horizontal >= 1e-6
        heading = math.atan2(float(delta[1]), float(delta[0]))
        if vp_yaw is None:
            # no viewpoint ahead (the end of a path, a step aside): keep the yaw, except on a way into unknown
            # space, which is flown looking along it like any other
            return heading if level and not bool(plan.known_free[self._target]) else None
        if self._looks_at_viewpoint(plan, self._target):
            return vp_yaw
        approach_m = self.config.nominal_speed_mps * math.pi / self.config.max_yaw_rate_radps
        to_go = self._to_next_viewpoint_m(plan, dist)
        if not level:
            return vp_yaw  # a (near-)vertical segment: no heading to look along
        if to_go > approach_m:
            return heading
        if self.config.approach_view == "viewpoint" or bool(plan.known_free[self._target]):
            return vp_yaw
        # the approach crosses unknown space: turn towards the viewpoint only as far as keeps the way ahead
        # in view (measured: a ground robot drove 1.7 m through unknown space looking 40-60 deg off its
        # track, at the viewpoint's yaw, and passed 0.10 m from a post it never saw)
        off = max(-TURN_BEFORE_GO_RAD, min(TURN_BEFORE_GO_RAD, wrap_angle(vp_yaw - heading)))
        return wrap_angle(heading + off)

    def _can_pass(self, plan: MotionPlan, dist: float) -> bool:
        """Fly through the viewpoint at the current target instead of stopping (``pass_viewpoints``).

        Only a mission viewpoint (key >= 0) that is not the end of the path, whose yaw the body can reach
        before arriving at nominal speed, and after which the body may fly on without turning first (the
        next segment is flown at the next viewpoint's yaw, or heads within ``TURN_BEFORE_GO_RAD`` of this
        viewpoint's yaw).  Outside the approach distance the yaw is always reachable, inside it the body
        turns to the viewpoint's yaw at full rate, so the answer does not flip from yes to no on the way.
        """
        k = self._target
        if not self.config.pass_viewpoints or int(plan.viewpoint_at[k]) < 0 or k + 1 >= len(plan.waypoints_W):
            return False
        vp_yaw = float(plan.yaw_at[k])
        reach_rad = self.config.max_yaw_rate_radps * dist / self.config.nominal_speed_mps
        if abs(wrap_angle(vp_yaw - self.yaw_rad)) > reach_rad + PASS_YAW_TOLERANCE_RAD:
            return False
        if self._looks_at_viewpoint(plan, k + 1):
            return True
        b = plan.waypoints_W[k + 1] - plan.waypoints_W[k]
        if math.hypot(b[0], b[1]) <= 0.25 * float(np.linalg.norm(b)):
            return True  # (near-)vertical: flown at the next viewpoint's yaw anyway
        return abs(wrap_angle(math.atan2(b[1], b[0]) - vp_yaw)) <= TURN_BEFORE_GO_RAD

    def _next_viewpoint_yaw(self, plan: MotionPlan) -> float | None:
        idx = np.flatnonzero(plan.viewpoint_at[self._target:] != -1)
        if len(idx) == 0:
            return None
        return float(plan.yaw_at[self._target + idx[0]])
