"""The base station's sans-I/O core (centralized architecture, Sect. V-C / VI-C).

Robots send depth frames and odometry; the base station integrates every
frame into one TSDF, extracts ISEs, runs TSGA (or NNB) for the whole team
and sends each robot its path.  Between replans it runs the UtilityCheck and
ObstacleCheck of every robot's remaining path against the latest map and
sends a fresh plan when a path became useless or unsafe.

Replans happen when a robot becomes idle (its path is done or was stopped),
when a check invalidates a path, and every ``replan_period_s`` of simulated
time while all are busy (whole-team replans).  NNB hands out one cluster per
idle robot; TSGA allocates over the whole team, the busy robots modelled where
their paths end (``committed``), and sends the idle robots their shares.

Like the robot core: no I/O, no clock; ``handle(event, now_s) -> commands``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetscan.agent.checks import body_z_band, is_standing, path_obstacle_check, utility_check
from fleetscan.agent.events import MessageReceived, MissionFinished, PeerJoined, PeerLost, Publish, Ticked
from fleetscan.common.config import RobotConfig
from fleetscan.common.geometry import CameraIntrinsics, remaining_path
from fleetscan.common.messages import DepthFrameMsg, MissionStatusMsg, OdometryMsg, PathMsg


@dataclass(frozen=True)
class BaseStationConfig:
    #: period of whole-team replans (0: only event-driven replans of idle / flagged robots)
    replan_period_s: float = 0.0
    #: minimum time between two replans triggered by a robot that became idle
    idle_replan_s: float = 1.0
    #: robots left idle by the last plan get another chance after this long if the map changed
    idle_wait_replan_s: float = 5.0
    #: consecutive replans reporting no scannable ISE before the mission is declared finished
    finish_confirmations: int = 2
    #: a robot whose odometry is older than this is considered absent and gets no path
    robot_timeout_s: float = 10.0
    #: after a path is sent, odometry that does not report it yet (sent before the path arrived) does not
    #: make the robot idle again, for at most this long (a lost path message is then re-planned)
    path_ack_timeout_s: float = 3.0
    #: a robot slower than this (or idle) counts as standing still: the paths planned for the others keep
    #: clear of it (PlannerConfig.avoid_standing_teammates; the mission sets it from its TrafficConfig)
    stationary_speed_mps: float = 0.05


@dataclass
class _RobotTrack:
    position_W: np.ndarray
    yaw_rad: float
    idle: bool
    next_waypoint: int
    plan_id: int
    last_seen_s: float
    path: object | None = None  # PlannedPath assigned
    visited_rows: int = 0  # rows of ``path`` already counted as visited
    path_sent_s: float = -math.inf  # when ``path`` was sent
    path_acked: bool = True  # an odometry message has reported ``path`` since it was sent
    speed_mps: float = 0.0  # last reported


@dataclass
class BaseStationStats:
    frames_integrated: int = 0
    frames_rejected: int = 0
    replans: int = 0
    utility_replans: int = 0
    obstacle_replans: int = 0
    messages_dropped: int = 0


class BaseStationCore:
    """Central map and planner.

    Parameters
    ----------
    config : BaseStationConfig
    fleet : dict robot_id -> RobotConfig
    tsdf_map : TsdfMap
        The central map (empty at start).
    planner : MissionPlanner
    """

    def __init__(self, config: BaseStationConfig, fleet: dict[int, RobotConfig], tsdf_map, planner) -> None:
        self.config = config
        self.fleet = dict(fleet)
        self.map = tsdf_map
        self.planner = planner
        self.stats = BaseStationStats()
        self.robots: dict[int, _RobotTrack] = {}
        self.finished_reason: str | None = None
        self.last_outcome = None
        self._last_plan = -math.inf
        self._last_full_plan = -math.inf
        self._no_ise_count = 0
        self._plan_seq = 0
        self._map_changed = False
        self._dead: set[int] = set()
        self._idle_at_last_plan: set[int] = set()
        self._map_changed_since_plan = False
        self._last_n_ises = 0
        self._last_n_reach = 0

    def handle(self, event, now_s: float) -> list:
        if isinstance(event, MessageReceived):
            return self._on_message(event.sender_id, event.msg, now_s)
        if isinstance(event, Ticked):
            return self._on_tick(now_s)
        if isinstance(event, PeerLost):
            self._dead.add(event.robot_id)
            self.robots.pop(event.robot_id, None)
            self._last_plan = -math.inf  # its clusters go to the others at the next tick
            return []
        if isinstance(event, PeerJoined):
            self._dead.discard(event.robot_id)
            return []
        return []

    # ------------------------------------------------------------------ messages
    def _on_message(self, sender: int, msg, now_s: float) -> list:
        if sender not in self.fleet:
            self.stats.messages_dropped += 1
            return []
        if isinstance(msg, DepthFrameMsg):
            if msg.robot_id != sender or msg.depth_m.ndim != 2:
                self.stats.frames_rejected += 1
                return []
            h, w = msg.depth_m.shape
            try:
                intr = CameraIntrinsics(w, h, msg.focal_px)
                self.map.integrate(np.asarray(msg.depth_m, np.float32), intr, msg.T_W_C, msg.max_range_m)
            except Exception:  # noqa: BLE001 - any bad frame is dropped and counted, never fatal
                self.stats.frames_rejected += 1
                return []
            self.stats.frames_integrated += 1
            self._map_changed = True
            self._map_changed_since_plan = True
            return []
        if isinstance(msg, OdometryMsg):
            if msg.robot_id != sender or not msg.values_ok():
                self.stats.messages_dropped += 1
                return []
            tr = self.robots.get(sender)
            if tr is None:
                self.robots[sender] = _RobotTrack(msg.position_W, msg.yaw_rad, msg.idle, msg.next_waypoint,
                                                  msg.plan_id, now_s, speed_mps=msg.speed_mps)
            else:
                if tr.path is not None and msg.plan_id == tr.path.plan_id:
                    tr.path_acked = True
                # odometry sent before our last path reached the robot still says "idle": taking it would
                # re-plan the robot one tick after it got its path, throwing that path away
                in_flight = (tr.path is not None and not tr.path_acked
                             and now_s - tr.path_sent_s < self.config.path_ack_timeout_s)
                tr.position_W, tr.yaw_rad = msg.position_W, msg.yaw_rad
                tr.idle = msg.idle and not in_flight
                tr.next_waypoint, tr.plan_id, tr.last_seen_s = msg.next_waypoint, msg.plan_id, now_s
                tr.speed_mps = msg.speed_mps
            return []
        self.stats.messages_dropped += 1
        return []

    # ------------------------------------------------------------------ planning
    def _record_visits(self, live: list[int]) -> None:
        """Viewpoints a robot has passed count as visits of their ISEs (see MissionPlanner.record_visit)."""
        for r in live:
            tr = self.robots[r]
            p = tr.path
            # an idle robot reports plan -1 once its core dropped the finished path; until the robot has
            # reported ``p`` once, its plan id and next waypoint (-1, len of the previous path) are the
            # previous path's and would count ``p``'s first rows as visited
            if p is None or p.viewpoint_ises is None or tr.plan_id not in (p.plan_id, -1) or not tr.path_acked:
                continue
            # the robot reports the next waypoint it heads for; rows before it are done
            done = min(max(tr.next_waypoint, 0), len(p.waypoints_W))
            for row in range(tr.visited_rows, done):
                if p.viewpoint_keys[row] >= 0:
                    self.planner.record_visit(self.map, p.viewpoint_ises[row])
            tr.visited_rows = max(tr.visited_rows, done)

    def _live_robots(self, now_s: float) -> list[int]:
        return sorted(r for r, tr in self.robots.items()
                      if r not in self._dead and now_s - tr.last_seen_s <= self.config.robot_timeout_s)

    def _on_tick(self, now_s: float) -> list:
        if self.finished_reason is not None:
            return []
        live = self._live_robots(now_s)
        if not live:
            return []
        idle = [r for r in live if self.robots[r].idle]
        # a robot that became idle since the last plan triggers a replan; robots that stayed idle
        # because the last plan had nothing for them wait for the period (or for a map change)
        newly_idle = set(idle) - self._idle_at_last_plan
        period = self.config.replan_period_s
        full = period > 0 and now_s - self._last_full_plan >= period
        due = full or (newly_idle and now_s - self._last_plan >= self.config.idle_replan_s) or \
            (idle and self._map_changed_since_plan and now_s - self._last_plan >= self.config.idle_wait_replan_s)
        # heartbeat: robots freeze when the base station falls silent (Sect. V-C)
        out = [Publish(MissionStatusMsg(now_s, False, "running", self._last_n_ises, self._last_n_reach))]
        if not due:
            return out + self._path_checks(live, now_s)
        return out + self._replan(live, idle, now_s, full=full)

    def _replan(self, live: list[int], targets: list[int], now_s: float, full: bool = False) -> list:
        """Plan for ``targets`` (idle robots and robots whose path went bad), or the whole team if ``full``.

        Robots that keep their path keep their viewpoints: those are excluded from the
        allocation, so nothing is assigned twice (asynchronous continuation, Sect. VI-B).
        """
        self._record_visits(live)
        self._last_plan = now_s
        if full:
            self._last_full_plan = now_s
        self._map_changed_since_plan = False
        self.stats.replans += 1
        states = {r: (np.asarray(self.robots[r].position_W, float), self.robots[r].yaw_rad) for r in live}
        assign_to = None if full else sorted(set(targets))
        busy_keys = set()
        committed = {}
        if assign_to is not None:
            for r in live:
                tr = self.robots[r]
                if r not in assign_to and tr.path is not None:
                    k = self._next_row(tr)
                    busy_keys |= set(int(x) for x in tr.path.viewpoint_keys[k:] if x >= 0)
                    committed[r] = remaining_path(tr.position_W, tr.path.waypoints_W, k)
        # idle robots may get a path now, but they stand where they are until it arrives
        standing = {r: states[r][0] for r in live
                    if is_standing(self.robots[r].idle, self.robots[r].speed_mps, self.config.stationary_speed_mps)}
        outcome = self.planner.replan(self.map, states, assign_to=assign_to, excluded_keys=busy_keys,
                                      committed=committed, standing=standing, now_s=now_s)
        self.last_outcome = outcome
        self._last_n_ises, self._last_n_reach = outcome.n_ises, outcome.n_ises_reachable
        got = set(outcome.paths)
        idle = [r for r in live if self.robots[r].idle]
        self._idle_at_last_plan = {r for r in idle if r not in got}
        out: list = []
        if outcome.finished:
            self._no_ise_count += 1
            if self._no_ise_count >= self.config.finish_confirmations and all(self.robots[r].idle for r in live):
                self.finished_reason = outcome.reason
                out.append(Publish(MissionStatusMsg(now_s, True, outcome.reason, outcome.n_ises,
                                                    outcome.n_ises_reachable)))
                out.append(MissionFinished(outcome.reason))
            return out
        self._no_ise_count = 0
        for r in live:
            planned = outcome.paths.get(r)
            if planned is None:
                continue
            self._plan_seq += 1
            planned.plan_id = self._plan_seq
            self.robots[r].path = planned
            self.robots[r].visited_rows = 0
            self.robots[r].path_sent_s, self.robots[r].path_acked = now_s, False
            self.robots[r].idle = False  # until its odometry says otherwise
            known = (np.zeros(len(planned.waypoints_W), bool) if planned.segment_known_free is None
                     else planned.segment_known_free)
            out.append(Publish(PathMsg(r, planned.plan_id, now_s, planned.waypoints_W, planned.viewpoint_keys,
                                       planned.yaw_at, planned.eta_s + now_s, known), to=r))
        return out

    @staticmethod
    def _next_row(tr: _RobotTrack) -> int:
        """The row of ``tr.path`` the robot heads for (0 until its odometry reports that path)."""
        if tr.plan_id != tr.path.plan_id or not tr.path_acked:
            return 0
        return min(max(tr.next_waypoint, 0), len(tr.path.waypoints_W))

    def _path_checks(self, live: list[int], now_s: float) -> list:
        if not self._map_changed:
            return []
        self._map_changed = False
        flagged: list[int] = []
        rule = self.planner.motion_rule(self.map)
        for r in live:
            tr = self.robots[r]
            p = tr.path
            if p is None or tr.idle or tr.plan_id != p.plan_id:
                continue
            k = min(max(tr.next_waypoint, 0), len(p.waypoints_W) - 1)
            rest = np.vstack([tr.position_W, p.waypoints_W[k:]])
            radius_m = self.fleet[r].collision_radius_m
            band = body_z_band(self.fleet[r], float(tr.position_W[2]), self.map.spec.voxel_m)
            blocked = path_obstacle_check(rest, p.waypoints_W[0], (self.map,), radius_m, rule, band,
                                          skip_start=p.escape)
            if blocked:
                self.stats.obstacle_replans += 1
                flagged.append(r)
                continue
            rows = [i for i in range(k, len(p.waypoints_W)) if p.viewpoint_keys[i] >= 0]
            if rows and p.viewpoint_ises is not None:
                useful = utility_check([p.viewpoint_ises[i] for i in rows],
                                       lambda idx: self.planner.still_ise(self.map, idx))
                # the next stop already scanned by the team: re-plan now rather than fly there for nothing
                if not useful[0]:
                    self.stats.utility_replans += 1
                    flagged.append(r)
        if flagged:
            return self._replan(live, sorted(set(flagged) | {r for r in live if self.robots[r].idle}), now_s)
        return []
