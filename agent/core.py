"""The robot's sans-I/O core: events in, commands out.

Theory of operation
-------------------
``RobotCore.handle(event, now_s)`` is the only entry point.  The shell (the
in-process simulator, the Zenoh agent process, a fault-injecting bus) turns
what happens into events and executes the returned commands; the core never
reads a clock, a socket or a file.

Two architectures share this class:

* ``centralized`` (and ``single``): the robot forwards its depth frames and
  odometry to the base station and follows the paths it is sent.  A robot
  that has not heard from the base station for ``base_timeout_s`` freezes
  (Sect. V-C) until it is back.  Beyond the paper: a robot built with a
  planner and a patch map keeps its own frames in private patches as well,
  and once the base station has been silent for ``base_fallback_timeout_s``
  it switches to the distributed architecture for good (it stays
  distributed if the base station comes back): it publishes its patch-id
  list, exchanges patches and plans with dist-TSGA together with the
  teammates that fell back too (those it hears distributed messages from).
* ``distributed``: the robot maps its own patches (agent.mapping.patches),
  exchanges them with the list-and-request protocol, plans with dist-TSGA
  on its own estimate of the global map, broadcasts its current path and
  applies the RedundancyCheck to teammates' paths.

In both, the robot applies the TrafficPolicy to its teammates' odometry.

Rules of this module: no I/O, no clock, no randomness (seeds live in the
planner), and every message from outside has already been decoded and
validated by the codec; a semantically bad message (for example a patch
whose blob does not decode) is counted in ``stats`` and dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetscan.agent.checks import (PeerState, TrafficConfig, back_off_point, body_z_band, is_standing,
                                   known_free_segment, make_way, path_ahead, path_obstacle_check, polyline_distance,
                                   redundancy_check, side_steps_off, traffic_policy, utility_check)
from fleetscan.agent.events import (DepthFrameCaptured, FollowPath, HoldPosition, MessageReceived, MissionFinished,
                                    OdometryMeasured, PathCompleted, PeerJoined, PeerLost, Publish, StepAside, StopMotion,
                                    Ticked, ViewpointReached)
from fleetscan.common.config import RobotConfig
from fleetscan.common.errors import ConfigError
from fleetscan.common.geometry import remaining_path
from fleetscan.common.messages import (DepthFrameMsg, MissionStatusMsg, OdometryMsg, PatchIdsMsg, PatchMsg,
                                       PatchRequestMsg, PathMsg)

BASE_STATION_ID = 0
#: spacing of the track a robot keeps to back off along (a quarter of the slowest robot's metre per 2 s)
_TRACK_SPACING_M = 0.25


@dataclass(frozen=True)
class AgentConfig:
    """Behaviour of one robot's core."""

    robot_id: int
    arch: str = "centralized"
    robot: RobotConfig = field(default_factory=RobotConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    odom_period_s: float = 1.0
    #: a teammate's velocity is estimated from two odometry fixes at most this far apart (else its heading)
    peer_velocity_max_gap_s: float = 3.0
    #: distributed: frames per patch (Sect. VII-2: 5)
    frames_per_patch: int = 5
    #: distributed: period of the patch-id list broadcast
    id_list_period_s: float = 5.0
    #: distributed: a request not answered within this is re-sent to another holder
    request_timeout_s: float = 4.0
    #: distributed: period between two dist-TSGA replans while busy (0: replan when idle / path invalidated)
    replan_period_s: float = 0.0
    #: distributed: minimum time between two replans when idle
    idle_replan_s: float = 2.0
    #: distributed: dist-TSGA allocates to every busy teammate too, modelled where it is now (as Algorithm 2
    #: does with a synchronous team); False = idle teammates, and busy ones whose current path we hold,
    #: modelled where that path ends (PlannerConfig.busy_robots; README "Busy teammates")
    dist_plan_with_busy_teammates: bool = False
    #: centralized: freeze when the base station has been silent this long
    base_timeout_s: float = 5.0
    #: centralized: switch to distributed operation when the base station has been silent this long
    #: (math.inf: never; needs a planner and a patch map, see RobotCore)
    base_fallback_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if self.arch not in ("centralized", "distributed"):
            raise ValueError(f"arch must be 'centralized' or 'distributed', got {self.arch!r}")
        if not (self.peer_velocity_max_gap_s > 0 and math.isfinite(self.peer_velocity_max_gap_s)):
            raise ConfigError(f"peer_velocity_max_gap_s must be finite and > 0, got {self.peer_velocity_max_gap_s}")
        fb = self.base_fallback_timeout_s
        if not isinstance(fb, (int, float)) or isinstance(fb, bool) or math.isnan(fb) or not fb > self.base_timeout_s:
            raise ConfigError(f"base_fallback_timeout_s must be a number of seconds > base_timeout_s "
                              f"({self.base_timeout_s:g}) or inf, got {fb!r}")


@dataclass
class CoreStats:
    frames: int = 0
    replans: int = 0
    messages_in: int = 0
    messages_dropped: int = 0
    patch_requests_sent: int = 0
    patch_replies_sent: int = 0
    redundancy_truncations: int = 0
    traffic_holds: int = 0
    #: paths dropped because a stationary teammate stayed in the way (TrafficConfig.stationary_block_replan_s)
    stationary_block_drops: int = 0
    #: side steps off a teammate's way (while giving way, or idle)
    side_steps: int = 0
    #: moves back along our own track, out of the way of a teammate with right of way that waited for us
    back_offs: int = 0
    obstacle_stops: int = 0
    utility_skips: int = 0
    freezes: int = 0
    #: centralized -> distributed fallbacks (0 or 1) and the simulated time of the switch
    fallbacks: int = 0
    fallback_t_s: float | None = None
    peers_lost: int = 0
    #: paths completed before any odometry had reported them (reported at completion instead)
    completions_reported_late: int = 0


@dataclass
class _ActivePath:
    plan_id: int
    waypoints_W: np.ndarray
    viewpoint_keys: np.ndarray
    yaw_at: np.ndarray
    eta_s: np.ndarray
    viewpoint_ises: list | None = None
    #: (k,) bool, see PlannedPath.segment_known_free
    segment_known_free: np.ndarray | None = None
    #: an escape path (PlannedPath.escape): where it started, the centre of the footprint its
    #: ObstacleCheck ignores (kept when the path is rebuilt to give way); None otherwise
    escape_from_W: np.ndarray | None = None

    def known_free(self) -> np.ndarray:
        """(k,) bool: the segment flags, all False when the planner gave none."""
        if self.segment_known_free is None:
            return np.zeros(len(self.waypoints_W), dtype=bool)
        return np.asarray(self.segment_known_free, dtype=bool)


class RobotCore:
    """One robot's decision logic.

    Parameters
    ----------
    config : AgentConfig
    fleet : dict robot_id -> RobotConfig
        Every robot of the mission (ids >= 1; 0 is the base station).
    planner : MissionPlanner or None
        Needed in the distributed architecture; in the centralized one it enables the
        fallback to distributed operation (with ``patch_map``).
    patch_map : PatchMap or None
        Distributed architecture: the robot's patch store (created by the shell so that it
        can be restored from disk after a restart).  Centralized with a planner: the robot
        keeps its own frames here too (never published until it falls back).
    """

    def __init__(self, config: AgentConfig, fleet: dict[int, RobotConfig], planner=None, patch_map=None) -> None:
        if config.robot_id not in fleet:
            raise ValueError(f"robot {config.robot_id} is not in the fleet {sorted(fleet)}")
        if config.arch == "distributed" and (planner is None or patch_map is None):
            raise ValueError("the distributed architecture needs a planner and a patch map")
        self.config = config
        #: the architecture in force: the configured one, or "distributed" after a fallback
        self.arch = config.arch
        self.fleet = dict(fleet)
        self.planner = planner
        self.patches = patch_map
        self.stats = CoreStats()
        self.position_W = np.zeros(3)
        self.yaw_rad = 0.0
        self.speed_mps = 0.0
        self.odometer_m = 0.0
        self.idle = True
        self.next_waypoint = 0
        self.path: _ActivePath | None = None
        self.peers: dict[int, PeerState] = {}
        self.peer_paths: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        #: distributed: each teammate's current path (plan id, waypoints) and its progress on the plan it
        #: reports (plan id, next waypoint), for dist-TSGA's committed teammates
        self.peer_routes: dict[int, tuple[int, np.ndarray]] = {}
        self.peer_progress: dict[int, tuple[int, int]] = {}
        self.peer_ids: dict[int, set] = {}
        self.finished_reason: str | None = None
        self._last_odom_pub = -math.inf
        #: the plan id the last odometry message reported
        self._reported_plan_id = -1
        #: per teammate: (stamp, position, velocity or None) of its last odometry fix
        self._peer_fixes: dict[int, tuple[float, np.ndarray, np.ndarray | None]] = {}
        self._last_id_pub = -math.inf
        self._last_plan = -math.inf
        self._last_base_msg = None
        self._frozen = False
        self._holding = False
        #: (teammate id, since when) of the standing teammate that holds us, None when none does
        self._stationary_block: tuple[int, float] | None = None
        self._stepped_aside = False
        self._make_way_until_s = -math.inf
        #: our recent positions while following a path (oldest first, ~``_TRACK_SPACING_M`` apart) and when
        #: the last back-off along them may be followed by the next
        self._track: list[np.ndarray] = []
        self._back_off_until_s = -math.inf
        self._pending: dict[tuple[int, int], tuple[float, int]] = {}
        self._plan_seq = 0
        self._need_replan = True
        self.last_plan_stats: dict = {}

    @property
    def robot_id(self) -> int:
        return self.config.robot_id

    # ------------------------------------------------------------------ dispatch
    def handle(self, event, now_s: float) -> list:
        """Consume one event; return the commands to execute, in order."""
        if isinstance(event, Ticked):
            return self._on_tick(now_s)
        if isinstance(event, DepthFrameCaptured):
            return self._on_frame(event, now_s)
        if isinstance(event, OdometryMeasured):
            return self._on_odometry(event, now_s)
        if isinstance(event, MessageReceived):
            self.stats.messages_in += 1
            return self._on_message(event.sender_id, event.msg, now_s)
        if isinstance(event, ViewpointReached):
            if self.arch == "distributed" and self.path is not None and self.path.viewpoint_ises is not None:
                rows = np.flatnonzero(self.path.viewpoint_keys == event.key)
                for row in rows[:1]:
                    with self.patches.estimate() as est:
                        self.planner.record_visit(est, self.path.viewpoint_ises[row])
            return []
        if isinstance(event, PathCompleted):
            if self.path is not None and event.plan_id == self.path.plan_id:
                done = self.path
                self.path = None
                self.idle = True
                self._need_replan = True
                if self.arch == "centralized" and self._reported_plan_id != done.plan_id:
                    # flown within one odometry period (a viewpoint where the robot stands): report it done,
                    # every row passed, or the base station never learns it was flown (a distributed robot
                    # records its visits itself, ViewpointReached). Measured: a single UAV
                    # sent a zero-length path to the viewpoint it stood at every 4 s for an hour (the
                    # base station counts visits from odometry that names the path, and never had one)
                    self.stats.completions_reported_late += 1
                    return [self._odometry(now_s, done.plan_id, len(done.waypoints_W), True)]
            return []
        if isinstance(event, PeerLost):
            # its viewpoints are no longer taken and it leaves the team: the next replan covers its share
            self.stats.peers_lost += 1
            self.peers.pop(event.robot_id, None)
            self.peer_paths.pop(event.robot_id, None)
            self.peer_routes.pop(event.robot_id, None)
            self.peer_progress.pop(event.robot_id, None)
            return []
        if isinstance(event, PeerJoined):
            # a restarted peer numbers its plans afresh: what we knew of its path is not its path
            self.peer_routes.pop(event.robot_id, None)
            self.peer_progress.pop(event.robot_id, None)
            # a (re)joined peer gets our id list at once so that it can recover what it missed
            return self._publish_ids(now_s) if self.arch == "distributed" else []
        raise TypeError(f"unknown event {type(event).__name__}")

    # ------------------------------------------------------------------ events
    def _on_frame(self, ev: DepthFrameCaptured, now_s: float) -> list:
        self.stats.frames += 1
        if self.arch == "centralized":
            msg = DepthFrameMsg(self.robot_id, ev.seq, now_s, np.asarray(ev.T_W_C, np.float64),
                                np.asarray(ev.depth_m, np.float16), ev.intrinsics.focal_px, ev.max_range_m)
            if self._can_fall_back:
                # the map a fallback starts from; private until then (the base station has the frames)
                self.patches.integrate(ev.depth_m, ev.intrinsics, ev.T_W_C, ev.max_range_m)
            return [Publish(msg, to=BASE_STATION_ID)]
        closed = self.patches.integrate(ev.depth_m, ev.intrinsics, ev.T_W_C, ev.max_range_m)
        if closed is None:
            return []
        # the patch broadcast itself tells every peer that we hold it; the id list (periodic, and at
        # once to a peer that (re)joins) is only what recovers a lost broadcast, so it is not re-sent here
        return [Publish(PatchMsg(self.robot_id, closed.patch_id[1], now_s, closed.blob))]

    def _on_odometry(self, ev: OdometryMeasured, now_s: float) -> list:
        self.position_W = np.asarray(ev.position_W, np.float64)
        self._record_track()
        self.yaw_rad = float(ev.yaw_rad)
        self.speed_mps = float(ev.speed_mps)
        self.odometer_m = float(ev.odometer_m)
        self.next_waypoint = int(ev.next_waypoint)
        self.idle = bool(ev.idle)
        if now_s - self._last_odom_pub >= self.config.odom_period_s:
            self._last_odom_pub = now_s
            plan_id = self.path.plan_id if self.path is not None else -1
            return [self._odometry(now_s, plan_id, self.next_waypoint, self.idle)]
        return []

    def _odometry(self, now_s: float, plan_id: int, next_waypoint: int, idle: bool) -> Publish:
        self._reported_plan_id = int(plan_id)
        return Publish(OdometryMsg(self.robot_id, now_s, self.position_W.copy(), self.yaw_rad, self.speed_mps,
                                   self.odometer_m, int(plan_id), int(next_waypoint), bool(idle)))

    def _on_message(self, sender: int, msg, now_s: float) -> list:
        if sender == BASE_STATION_ID:
            self._last_base_msg = now_s
        if isinstance(msg, OdometryMsg):
            if msg.robot_id != sender or sender not in self.fleet or sender == self.robot_id:
                self.stats.messages_dropped += 1
                return []
            if not msg.values_ok():
                self.stats.messages_dropped += 1
                return []
            rc = self.fleet[sender]
            position_W = np.asarray(msg.position_W, float)
            velocity_W = self._peer_velocity(sender, msg.stamp_s, position_W)
            self.peers[sender] = PeerState(sender, position_W, msg.yaw_rad, msg.speed_mps,
                                           rc.collision_radius_m, msg.idle, velocity_W, rc.kind)
            self.peer_progress[sender] = (int(msg.plan_id), int(msg.next_waypoint))
            if msg.plan_id < 0:
                # no path any more (done, or dropped by a check): its viewpoints are no longer taken
                self.peer_paths.pop(sender, None)
                self.peer_routes.pop(sender, None)
            return []
        if isinstance(msg, PathMsg):
            return self._on_path(sender, msg, now_s)
        if isinstance(msg, MissionStatusMsg):
            if sender == BASE_STATION_ID and msg.finished:
                self.finished_reason = msg.reason
                return self._drop_path("mission finished", replan_now=False) + [MissionFinished(msg.reason)]
            return []
        if self.arch != "distributed":
            self.stats.messages_dropped += 1
            return []
        if isinstance(msg, PatchMsg):
            if msg.owner_id not in self.fleet:
                self.stats.messages_dropped += 1
                return []
            pid = (msg.owner_id, msg.seq)
            self._pending.pop(pid, None)
            self.patches.add_remote(pid, msg.blob)
            return []
        if isinstance(msg, PatchIdsMsg):
            if msg.robot_id != sender:
                self.stats.messages_dropped += 1
                return []
            ids = {(int(a), int(b)) for a, b in np.asarray(msg.ids).reshape(-1, 2)}
            self.peer_ids[sender] = ids
            return self._request_missing(now_s)
        if isinstance(msg, PatchRequestMsg):
            if msg.responder_id != self.robot_id or msg.requester_id != sender:
                return []
            out = []
            for owner, seq in np.asarray(msg.ids).reshape(-1, 2):
                patch = self.patches.get((int(owner), int(seq)))
                if patch is not None:
                    out.append(Publish(PatchMsg(int(owner), int(seq), now_s, patch.blob), to=sender))
                    self.stats.patch_replies_sent += 1
            return out
        self.stats.messages_dropped += 1
        return []

    def _peer_velocity(self, sender: int, stamp_s: float, position_W: np.ndarray) -> np.ndarray | None:
        """A teammate's velocity (3,) m/s from its last two odometry fixes, None without a recent pair.

        The TrafficPolicy predicts a teammate by it: its heading is not its travel direction while it
        turns to a viewpoint's yaw on the way (or flies a side step, or climbs)."""
        prev = self._peer_fixes.get(sender)
        if prev is not None and stamp_s <= prev[0]:
            return prev[2]  # a late (reordered) fix: the estimate stands
        dt = math.inf if prev is None else stamp_s - prev[0]
        velocity = (position_W - prev[1]) / dt if dt <= self.config.peer_velocity_max_gap_s else None
        self._peer_fixes[sender] = (float(stamp_s), position_W.copy(), velocity)
        return velocity

    def _on_path(self, sender: int, msg: PathMsg, now_s: float) -> list:
        n = len(msg.waypoints_W)
        if (msg.waypoints_W.ndim != 2 or msg.waypoints_W.shape[1] != 3
                or not (len(msg.viewpoint_keys) == len(msg.yaw_at) == len(msg.eta_s) == len(msg.segment_known_free)
                        == n)
                or not np.all(np.isfinite(msg.waypoints_W)) or not np.all(np.isfinite(msg.yaw_at))):
            self.stats.messages_dropped += 1
            return []
        if self.arch == "centralized":
            if sender != BASE_STATION_ID or msg.target_id != self.robot_id:
                return []
            if self.path is not None and msg.plan_id <= self.path.plan_id:
                return []  # late or duplicate
            if len(msg.waypoints_W) == 0:
                return self._drop_path("empty path from base station", replan_now=False)
            known = np.asarray(msg.segment_known_free, dtype=bool)
            self.path = _ActivePath(msg.plan_id, msg.waypoints_W, msg.viewpoint_keys, msg.yaw_at, msg.eta_s,
                                    segment_known_free=known)
            self.idle = False
            return [FollowPath(msg.plan_id, msg.waypoints_W, msg.viewpoint_keys, msg.yaw_at, known)]
        # distributed: a teammate's current path
        if msg.target_id != sender or sender == self.robot_id:
            return []
        self.peer_paths[sender] = (np.asarray(msg.viewpoint_keys)[msg.viewpoint_keys >= 0],
                                   np.asarray(msg.eta_s)[msg.viewpoint_keys >= 0])
        self.peer_routes[sender] = (int(msg.plan_id), np.asarray(msg.waypoints_W, np.float64).reshape(-1, 3))
        return self._apply_redundancy(now_s)

    # ------------------------------------------------------------------ tick
    def _on_tick(self, now_s: float) -> list:
        out: list = []
        if self.arch == "centralized":
            out += self._check_base_link(now_s)
        else:
            if now_s - self._last_id_pub >= self.config.id_list_period_s:
                out += self._publish_ids(now_s)
            out += self._retry_requests(now_s)
            out += self._maybe_replan(now_s)
        out += self._traffic(now_s)
        return out

    @property
    def _can_fall_back(self) -> bool:
        return (self.config.arch == "centralized" and self.planner is not None and self.patches is not None
                and math.isfinite(self.config.base_fallback_timeout_s))

    def _planning_peers(self) -> dict:
        """Teammates dist-TSGA plans with: all of them, or after a fallback those that fell back too
        (a still-centralized teammate sends no patch-id list)."""
        if self.config.arch == "distributed":
            return self.peers
        return {r: p for r, p in self.peers.items() if r in self.peer_ids}

    def _committed_peers(self, team: dict) -> dict[int, tuple[np.ndarray, float]]:
        """Busy teammates whose current path we hold, with its end and what is left of it (their odometry
        says which of their plans they follow and the waypoint they head for)."""
        out = {}
        for rid, peer in team.items():
            route, progress = self.peer_routes.get(rid), self.peer_progress.get(rid)
            if peer.idle or route is None or progress is None or progress[0] != route[0]:
                continue
            out[rid] = remaining_path(peer.position_W, route[1], progress[1])
        return out

    def _fall_back(self, now_s: float) -> list:
        """Centralized -> distributed: the base station is gone; plan and share patches from now on."""
        self.arch = "distributed"
        self._frozen = False
        self._holding = False
        self.path = None
        self.idle = True
        self._need_replan = True
        self._last_plan = -math.inf
        self.stats.fallbacks += 1
        self.stats.fallback_t_s = float(now_s)
        return ([HoldPosition(False, "base station gone: falling back to distributed operation"),
                 StopMotion("base station gone: the path it sent is dropped")] + self._publish_ids(now_s))

    def _check_base_link(self, now_s: float) -> list:
        if self._last_base_msg is None:
            return []
        if self._can_fall_back and now_s - self._last_base_msg > self.config.base_fallback_timeout_s:
            return self._fall_back(now_s)
        silent = now_s - self._last_base_msg > self.config.base_timeout_s
        # the runtime has one hold: the freeze takes over a traffic hold, and its release ends both, so the
        # TrafficPolicy decides afresh (it re-issues a hold that is still needed)
        if silent and not self._frozen:
            self._frozen = True
            self._holding = False
            self.stats.freezes += 1
            return [HoldPosition(True, "base station link lost")]
        if not silent and self._frozen:
            self._frozen = False
            self._holding = False
            return [HoldPosition(False, "base station link back")]
        return []

    def _side_step_free_fn(self):
        """``point_W -> bool`` for side steps: the straight move there keeps the radius in known free space
        (distributed: the planner's last clearance; centralized: the robot's own frames, kept for the
        fallback; None without either)."""
        if self.arch == "distributed" and self.planner is not None:
            return self.planner.is_free_fn(self.robot_id, self.position_W.copy())
        if self.patches is None:
            return None
        est = self.patches.fused
        radius_m = self.config.robot.collision_radius_m
        start = self.position_W.copy()
        rule = self.planner.motion_rule(est)
        w_known = self.planner.known_free_weight(est)

        def is_free(p) -> bool:
            return known_free_segment(start, p, est.tsdf, est.weight, w_known, est.spec, radius_m,
                                      rule, est.hits)
        return is_free

    def _drop_path(self, reason: str, replan_now: bool = True) -> list:
        """Abandon the current path: the runtime's StopMotion also ends a hold, so ours ends with it.

        Kept apart, a path dropped during a hold (a check, a teammate's path) left us believing we
        still held; the next plan then went out without a hold and the runtime flew it: measured on
        5 dist-TSGA UAVs, a robot kept giving way on paper while it flew to 1.19 m of the teammate
        it waited for (two 1 m radii)."""
        self.path = None
        self._holding = False
        self._stepped_aside = False
        self._stationary_block = None
        if replan_now:
            self._last_plan = -math.inf
        return [StopMotion(reason)]

    def _traffic(self, now_s: float) -> list:
        if self._frozen:
            return []
        if self.path is None:
            if self._holding:
                # the path went while we waited (a check dropped it, the mission ended): nothing to hold
                self._holding = False
                self._stationary_block = None
                return [HoldPosition(False, "no path to hold")]
            return self._make_way(now_s)
        k = min(self.next_waypoint, len(self.path.waypoints_W) - 1)
        direction = self.path.waypoints_W[k] - self.position_W
        is_free = self._side_step_free_fn()
        speed = self.config.robot.nominal_speed_mps
        route_rules = self._route_rules()
        ahead = (path_ahead(self.position_W, self.path.waypoints_W[k:], speed * self.config.traffic.horizon_s)
                 if route_rules else None)
        verdict = traffic_policy(self.robot_id, self.position_W, direction, speed,
                                 self.config.robot.collision_radius_m, list(self.peers.values()),
                                 self.config.traffic, is_free, ahead)
        # how long the same standing teammate has kept us (a hold for a moving one does not count)
        if verdict.hold and verdict.blocking_stationary:
            if self._stationary_block is None or self._stationary_block[0] != verdict.blocking_id:
                self._stationary_block = (verdict.blocking_id, now_s)
        else:
            self._stationary_block = None
        if verdict.hold and verdict.blocking_stationary and self._holding and \
                now_s - self._stationary_block[1] >= self.config.traffic.stationary_block_replan_s:
            # the teammate stays in our way (idle, or waiting for us): this path cannot be flown safely now;
            # a new plan (and the teammate's own next one) may not need the spot
            self.stats.stationary_block_drops += 1
            return self._drop_path(f"robot {verdict.blocking_id} stands in our way: path dropped")
        out: list = []
        if verdict.hold and not self._holding:
            self._holding = True
            self._stepped_aside = False
            self.stats.traffic_holds += 1
            out.append(HoldPosition(True, f"giving way to robot {verdict.blocking_id}"))
        if verdict.hold and verdict.evade_to_W is not None and not self._stepped_aside:
            # off its way (once per hold); the held path resumes from there when the way is clear, and the
            # ObstacleChecks read it from where the robot then is
            self._stepped_aside = True
            self.stats.side_steps += 1
            out.append(StepAside(np.asarray(verdict.evade_to_W, float), f"making way for robot {verdict.blocking_id}"))
        elif verdict.hold and verdict.blocking_stationary and route_rules:
            out += self._back_off(verdict.blocking_id, verdict.back_off, is_free, now_s)
        if not verdict.hold and self._holding:
            self._holding = False
            out.append(HoldPosition(False, "way clear"))
        return out

    def _route_rules(self) -> bool:
        """Does this robot use the TrafficPolicy's route rules (``TrafficConfig.route_rule_kinds``)?"""
        return self.config.robot.kind in self.config.traffic.route_rule_kinds

    def _record_track(self) -> None:
        """Keep the way we came (while following a path, not while holding or stepping off it)."""
        keep_m = self.config.traffic.back_off_track_m
        if keep_m <= 0 or self._holding or self.path is None or not self._route_rules():
            return
        if self._track and float(np.linalg.norm(self.position_W - self._track[-1])) < _TRACK_SPACING_M:
            return
        self._track.append(self.position_W.copy())
        max_points = int(math.ceil(keep_m / _TRACK_SPACING_M)) + 1
        if len(self._track) > max_points:
            del self._track[:len(self._track) - max_points]

    def _peer_route_ahead(self, rid: int) -> np.ndarray | None:
        """(k, 3) what is left of a teammate's route, from where it is; its heading line when its route is
        not known to us (centralized: paths come from the base station); None without its odometry."""
        peer = self.peers.get(rid)
        if peer is None:
            return None
        route, progress = self.peer_routes.get(rid), self.peer_progress.get(rid)
        if route is not None and progress is not None and progress[0] == route[0]:
            k = min(max(progress[1], 0), len(route[1]))
            return np.vstack([peer.position_W, route[1][k:]])
        reach_m = float(np.linalg.norm(self.position_W - peer.position_W)) + 2.0 * self.config.robot.collision_radius_m
        heading = np.array([math.cos(peer.yaw_rad), math.sin(peer.yaw_rad), 0.0])
        return np.vstack([peer.position_W, peer.position_W + reach_m * heading])

    def _back_off(self, blocking_id: int, facing: bool, is_free, now_s: float) -> list:
        """We stand in the way of ``blocking_id``, which has right of way and waits for us: move off its route.

        Off it for good where a side step or a point of our own track is free and at the safe distance
        from its route; otherwise as far back along our track as is free (the way we came was free),
        so that it can advance.  ``facing``: the TrafficPolicy found it facing us (the test when its
        route is unknown)."""
        peer = self.peers.get(blocking_id)
        if (now_s < self._back_off_until_s or is_free is None or peer is None or peer.idle
                or blocking_id > self.robot_id):
            return []
        cfg = self.config.traffic
        radius_m = self.config.robot.collision_radius_m
        safe_m = radius_m + peer.collision_radius_m + cfg.safety_margin_m
        route = self._peer_route_ahead(blocking_id)
        if route is None:
            return []
        known_route = blocking_id in self.peer_routes
        here = self.position_W
        if (known_route and polyline_distance(here, route) >= safe_m) or (not known_route and not facing):
            return []   # not in its way: it waits for someone else, or its route bends off before us
        point, index = None, len(self._track)
        # never towards another teammate: every candidate keeps the safe distance from all of them
        def clear(cand) -> bool:
            return all(float(np.linalg.norm(cand - np.asarray(q.position_W, float)))
                       >= radius_m + q.collision_radius_m + cfg.safety_margin_m for q in self.peers.values()) \
                and is_free(cand)
        # 1. a side step off its route (perpendicular to the route's nearest segment), 2. the first point
        # of our track that is off it, 3. as far back as is free
        for cand in side_steps_off(here, route, safe_m):
            if polyline_distance(cand, route) >= safe_m - 1e-6 and clear(cand):
                point = cand
                break
        if point is None:
            walked, prev = 0.0, here
            for i in range(len(self._track) - 1, -1, -1):
                walked += float(np.linalg.norm(self._track[i] - prev))
                prev = self._track[i]
                if walked > cfg.back_off_track_m:
                    break
                if polyline_distance(self._track[i], route) >= safe_m and clear(self._track[i]):
                    point, index = self._track[i].copy(), i
                    break
        if point is None and self._track:
            found = back_off_point(np.asarray(self._track), here, safe_m, clear, min_step_m=radius_m)
            if found is not None:
                point, index = found
        if point is None:
            return []
        # the rows we go back over are ahead of us again: a next back-off starts from the older ones
        del self._track[index + 1:]
        self.stats.back_offs += 1
        # the move takes a few seconds; the teammate moves meanwhile and the verdict is asked again
        self._back_off_until_s = now_s + cfg.horizon_s
        return [StepAside(point, f"backing off for robot {blocking_id}")]

    def _off_known_routes(self, is_free) -> tuple[int, np.ndarray] | None:
        """Idle, distributed: a busy teammate whose route (its PathMsg) passes within the safe distance of us
        -> (its id, a free spot at the safe distance off that route and off every teammate's), else None.

        Its route, not its heading: a teammate that waits for us stands turned anywhere (measured: an idle
        UGV stood on its teammate's 4 m route in the test arena for 26 minutes; the teammate, facing
        elsewhere, dropped its path 148 times and got the same one back)."""
        cfg = self.config.traffic
        radius_m = self.config.robot.collision_radius_m
        here = self.position_W
        for rid in sorted(self.peer_routes):
            peer = self.peers.get(rid)
            if peer is None or peer.idle:
                continue
            route = self._peer_route_ahead(rid)
            safe_m = radius_m + peer.collision_radius_m + cfg.safety_margin_m
            if route is None or len(route) < 2 or polyline_distance(here, route) >= safe_m:
                continue
            routes = [r for r in (self._peer_route_ahead(q) for q in sorted(self.peer_routes)
                                  if q in self.peers and not self.peers[q].idle) if r is not None]
            others = [np.asarray(q.position_W, float) for q in self.peers.values()]
            angles = np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)
            ring = [here + d * np.array([math.cos(a), math.sin(a), 0.0]) for d in (safe_m, 1.5 * safe_m)
                    for a in angles]
            ring.sort(key=lambda c: float(np.linalg.norm(c - here)))
            for cand in side_steps_off(here, route, safe_m) + ring:
                if all(polyline_distance(cand, r) >= safe_m - 1e-6 for r in routes) and \
                        all(float(np.linalg.norm(cand - q)) >= safe_m for q in others) and is_free(cand):
                    return rid, cand
        return None

    def _make_way(self, now_s: float) -> list:
        """Idle: step off the way of a busy teammate heading at us (it would wait for us, or drop its path)."""
        if not self.idle or now_s < self._make_way_until_s:
            return []
        built: list = []

        def is_free(point_W) -> bool:
            # built on first use: most ticks nobody heads at us and make_way tries no spot
            if not built:
                built.append(self._side_step_free_fn())
            return built[0] is not None and bool(built[0](point_W))
        found = self._off_known_routes(is_free) if self._route_rules() else None
        if found is None:
            found = make_way(self.robot_id, self.position_W, self.config.robot.nominal_speed_mps,
                             self.config.robot.collision_radius_m, list(self.peers.values()), self.config.traffic,
                             is_free)
        if found is None:
            return []
        rid, point = found
        self.stats.side_steps += 1
        # the move takes a few seconds; meanwhile the odometry says busy, and we do not step again
        self._make_way_until_s = now_s + self.config.traffic.horizon_s
        return [StepAside(point, f"idle, making way for robot {rid}")]

    # ------------------------------------------------------------------ distributed mapping protocol
    def _publish_ids(self, now_s: float) -> list:
        self._last_id_pub = now_s
        # int32 halves the list on the wire (owner ids and sequence numbers are far below 2^31)
        ids = np.asarray(self.patches.known_ids(), dtype=np.int32).reshape(-1, 2)
        return [Publish(PatchIdsMsg(self.robot_id, now_s, ids))]

    def _holder_for(self, pid, exclude: set) -> int | None:
        holders = [r for r, ids in self.peer_ids.items() if pid in ids and r not in exclude]
        if pid[0] in self.fleet and pid[0] != self.robot_id and pid[0] not in exclude and pid[0] not in holders:
            # the owner always has its own patches, as long as it is alive
            if pid[0] in self.peers:
                holders.append(pid[0])
        if not holders:
            return None

        def dist(r):
            peer = self.peers.get(r)
            return math.inf if peer is None else float(np.linalg.norm(peer.position_W - self.position_W))
        return min(holders, key=lambda r: (dist(r), r))

    def _request_missing(self, now_s: float) -> list:
        have = set(self.patches.known_ids())
        wanted: dict[int, list] = {}
        for holder, ids in self.peer_ids.items():
            for pid in ids - have:
                if pid in self._pending or pid[0] not in self.fleet:
                    continue
                responder = self._holder_for(pid, set())
                if responder is None:
                    continue
                wanted.setdefault(responder, []).append(pid)
                self._pending[pid] = (now_s, responder)
        out = []
        for responder, pids in sorted(wanted.items()):
            out.append(Publish(PatchRequestMsg(self.robot_id, responder, now_s,
                                               np.asarray(sorted(pids), np.int64).reshape(-1, 2)), to=responder))
            self.stats.patch_requests_sent += 1
        return out

    def _retry_requests(self, now_s: float) -> list:
        expired = [pid for pid, (t, _) in self._pending.items() if now_s - t >= self.config.request_timeout_s]
        have = set(self.patches.known_ids())
        out_by: dict[int, list] = {}
        for pid in expired:
            _, last = self._pending.pop(pid)
            if pid in have:
                continue
            responder = self._holder_for(pid, {last}) or self._holder_for(pid, set())
            if responder is None:
                continue
            out_by.setdefault(responder, []).append(pid)
            self._pending[pid] = (now_s, responder)
        out = []
        for responder, pids in sorted(out_by.items()):
            out.append(Publish(PatchRequestMsg(self.robot_id, responder, now_s,
                                               np.asarray(sorted(pids), np.int64).reshape(-1, 2)), to=responder))
            self.stats.patch_requests_sent += 1
        return out

    # ------------------------------------------------------------------ distributed planning
    def _next_plan_id(self) -> int:
        # plan ids are unique per robot and increase: robot id in the low bits
        self._plan_seq += 1
        return self._plan_seq * 256 + self.robot_id

    def _standing_peers(self) -> dict[int, np.ndarray]:
        """Teammates standing still (idle, or slower than the TrafficPolicy's stationary speed): our path keeps
        clear of them (PlannerConfig.avoid_standing_teammates)."""
        slow = self.config.traffic.stationary_speed_mps
        return {rid: peer.position_W for rid, peer in self.peers.items()
                if rid != self.robot_id and is_standing(peer.idle, peer.speed_mps, slow)}

    def _maybe_replan(self, now_s: float) -> list:
        if self.finished_reason is not None and not self.idle:
            return []
        due_idle = self.path is None and now_s - self._last_plan >= self.config.idle_replan_s
        due_period = (self.path is not None and self.config.replan_period_s > 0
                      and now_s - self._last_plan >= self.config.replan_period_s)
        if not (due_idle or due_period):
            return self._path_checks(now_s)
        self._last_plan = now_s
        self.stats.replans += 1
        # the estimate is lent (no copy of the lattice): the planner reads it and keeps nothing of it
        with self.patches.estimate() as est:
            states = {self.robot_id: (self.position_W.copy(), self.yaw_rad)}
            team = self._planning_peers()
            committed = self._committed_peers(team)
            if not self.config.dist_plan_with_busy_teammates:
                # a busy teammate modelled at its current position wins every cluster near it, which it will
                # not fly before its path is done; we then stayed idle (measured: 25 % of the robots' time).
                # One whose path we know goes to the planner as committed to it (PlannerConfig.busy_robots)
                team = {rid: peer for rid, peer in team.items() if peer.idle or rid in committed}
            else:
                committed = {}
            for rid, peer in team.items():
                states[rid] = (np.asarray(peer.position_W, float), peer.yaw_rad)
            # viewpoints on teammates' current paths are theirs (RedundancyCheck settles the rest)
            taken = {int(k) for keys, _ in self.peer_paths.values() for k in keys if k >= 0}
            standing = self._standing_peers()
            # pooled once (PlannerConfig.voxel_m) for both replans below
            plan_map = self.planner.planning_map(est)
            outcome = self.planner.replan(plan_map, states, own_id=self.robot_id, excluded_keys=taken,
                                          committed=committed, standing=standing, now_s=now_s)
            self.last_plan_stats = outcome.stats
            if outcome.finished:
                self.finished_reason = outcome.reason
                if self.path is None:
                    return []
            else:
                self.finished_reason = None
            mine = outcome.paths.get(self.robot_id)
            if mine is None and not outcome.finished and len(states) > 1:
                # dist-TSGA gave all the work to idle teammates (their maps disagree with ours: they may have given
                # up on these ISEs or not received our patches yet) or to busy ones, which would do it only once
                # their paths are done (or we cannot reach any of it from an island): do it alone
                outcome = self.planner.replan(plan_map, {self.robot_id: states[self.robot_id]}, own_id=self.robot_id,
                                              excluded_keys=taken, standing=standing, now_s=now_s)
                mine = outcome.paths.get(self.robot_id)
        if mine is None or len(mine.waypoints_W) == 0:
            if self.path is not None and due_period:
                return self._path_checks(now_s)
            return []
        plan_id = self._next_plan_id()
        self.path = _ActivePath(plan_id, mine.waypoints_W, mine.viewpoint_keys, mine.yaw_at, mine.eta_s + now_s,
                                mine.viewpoint_ises, mine.segment_known_free,
                                mine.waypoints_W[0].copy() if mine.escape else None)
        known = self.path.known_free()
        self.idle = False
        return [FollowPath(plan_id, mine.waypoints_W, mine.viewpoint_keys, mine.yaw_at, known),
                Publish(PathMsg(self.robot_id, plan_id, now_s, mine.waypoints_W, mine.viewpoint_keys, mine.yaw_at,
                                mine.eta_s + now_s, known))]

    def _path_checks(self, now_s: float) -> list:
        """ObstacleCheck and UtilityCheck on our own map (distributed)."""
        if self.path is None:
            return []
        est = self.patches.fused
        k = min(self.next_waypoint, len(self.path.waypoints_W) - 1)
        rest = np.vstack([self.position_W, self.path.waypoints_W[k:]])
        radius_m = self.config.robot.collision_radius_m
        escape = self.path.escape_from_W is not None
        start_W = self.path.escape_from_W if escape else self.path.waypoints_W[0]
        band = body_z_band(self.config.robot, float(self.position_W[2]), est.spec.voxel_m)
        # the newest surface is in the current patch, not yet in the closed ones: evidence in either blocks
        rule = self.planner.motion_rule(est)
        blocked = path_obstacle_check(rest, start_W, (est, self.patches.current), radius_m, rule, band,
                                      skip_start=escape)
        if blocked:
            self.stats.obstacle_stops += 1
            return self._drop_path("obstacle on path")
        if self.path.viewpoint_ises is None:
            return []
        vp_rows = np.flatnonzero(self.path.viewpoint_keys[k:] >= 0) + k
        if len(vp_rows) == 0:
            return []
        ises = [self.path.viewpoint_ises[i] for i in vp_rows]
        useful = utility_check(ises, lambda idx: self.planner.still_ise(est, idx))
        if useful[0]:
            return []
        self.stats.utility_skips += 1
        return self._drop_path("next viewpoint already scanned")

    def _apply_redundancy(self, now_s: float) -> list:
        if self.path is None:
            return []
        keys, etas = self.path.viewpoint_keys, self.path.eta_s
        k = min(self.next_waypoint, len(keys) - 1)
        lost = redundancy_check(self.robot_id, keys[k:], etas[k:], self.peer_paths)
        lost &= keys[k:] >= 0
        if not lost.any():
            return []
        first = k + int(np.flatnonzero(lost)[0])
        self.stats.redundancy_truncations += 1
        if first <= k:
            return self._drop_path("teammate reaches our next viewpoint first")
        # keep moving until the last manoeuvre before the redundant viewpoint, then wait for a new path
        p = self.path
        self.path = _ActivePath(self._next_plan_id(), p.waypoints_W[:first], p.viewpoint_keys[:first], p.yaw_at[:first],
                                p.eta_s[:first], None if p.viewpoint_ises is None else list(p.viewpoint_ises[:first]),
                                p.known_free()[:first])
        return [FollowPath(self.path.plan_id, self.path.waypoints_W, self.path.viewpoint_keys, self.path.yaw_at,
                           self.path.segment_known_free, from_index=k)]

    # ------------------------------------------------------------------ introspection
    def validate_state(self) -> None:
        """Invariants checked by the tests after every step."""
        if self.path is not None:
            n = len(self.path.waypoints_W)
            assert len(self.path.viewpoint_keys) == n and len(self.path.yaw_at) == n and len(self.path.eta_s) == n
            assert self.path.viewpoint_ises is None or len(self.path.viewpoint_ises) == n
        if self.patches is not None:
            assert not (set(self.patches.private) & set(self.patches.public))
            assert all(pid[0] == self.robot_id for pid in self.patches.private)

