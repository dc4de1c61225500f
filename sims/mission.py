"""In-process missions under a simulated clock: every robot core, the base station and the world in one process.

The world (scene, depth camera, robot bodies, odometry drift) is simulated
here; the decision logic is the same sans-I/O cores the process fleet runs
(agent.core.RobotCore, basestation.core.BaseStationCore), connected by the
deterministic in-memory bus.  A run is a pure function of its config and
seed: bodies step by ``dt_s``, each robot captures a frame every
``frame_period_s`` (while moving and at each viewpoint), messages sent in
one step are delivered at the next, and every core ticks every
``tick_period_s``.  Planning takes no simulated time (it is reported as wall
time per stage).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from fleetscan.agent.core import BASE_STATION_ID, AgentConfig, RobotCore
from fleetscan.agent.events import (DepthFrameCaptured, FollowPath, HoldPosition, MessageReceived, MissionFinished,
                                    OdometryMeasured, PathCompleted, Publish, StopMotion, Ticked, ViewpointReached)
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import TsdfMap
from fleetscan.agent.planning.pipeline import MissionPlanner
from fleetscan.basestation.core import BaseStationConfig, BaseStationCore
from fleetscan.common.geometry import camera_pose
from fleetscan.sims.bodies import MotionPlan, RobotBody
from fleetscan.sims.camera import DepthCamera, OdometryDrift
from fleetscan.sims.inproc import InprocBus
from fleetscan.sims.mission_config import MissionConfig

log = logging.getLogger("fleetscan.mission")

#: viewpoint key of the initial look-around waypoints
LOOK_AROUND_KEY = -2


def mapping_grid(scene, tsdf_config) -> GridSpec:
    """The map's lattice: the robots' volume and the structure, plus a margin.

    The margin (truncation band + 2 voxels) keeps surfaces at the edge of the
    workspace (the ground below the volume, the walls around a room's
    interior) inside the map with both sides of their zero crossing.
    """
    lo = np.minimum(np.asarray(scene.volume.lo_W, float), scene.structure.bounds[0])
    hi = np.maximum(np.asarray(scene.volume.hi_W, float), scene.structure.bounds[1])
    margin = tsdf_config.truncation_m + 2 * tsdf_config.voxel_m
    return GridSpec.covering(lo - margin, hi + margin, tsdf_config.voxel_m)


@dataclass
class RobotSim:
    robot_id: int
    kind: str
    body: RobotBody
    drift: OdometryDrift
    rng: np.random.Generator
    core: RobotCore
    next_frame_s: float = 0.0
    frame_seq: int = 0
    holding: bool = False
    trajectory: list = field(default_factory=list)
    held_plan: MotionPlan | None = None


@dataclass
class MissionResult:
    finished: bool
    reason: str
    completion_time_s: float
    sim_time_s: float
    wall_time_s: float
    path_length_m: dict
    trajectories: dict
    final_map: TsdfMap
    bus: dict
    replans: int
    plan_stage_s: dict
    coverage_timeline: list
    core_stats: dict


class InprocMission:
    """Build and run one mission.

    Parameters
    ----------
    config : MissionConfig
    scene : Scene
    progress : callable or None
        ``progress(sim_time_s, info: dict)`` called every tick (the CLI draws a bar with it).
    """

    def __init__(self, config: MissionConfig, scene, progress=None) -> None:
        self.cfg = config
        self.scene = scene
        self.progress = progress
        self.spec = mapping_grid(scene, config.tsdf)
        self.template = TsdfMap(self.spec, config.tsdf)
        self.camera = DepthCamera(scene.render_mesh, config.camera, config.noise)
        self.intrinsics = config.camera.intrinsics
        n = len(config.fleet)
        self.fleet = {i + 1: config.robot_config(kind) for i, kind in enumerate(config.fleet)}
        starts = scene.start_poses(n)
        self.mission_key = f"{scene.name}-{config.seed}"
        centralized = config.arch in ("single", "centralized")
        nodes = ([BASE_STATION_ID] if centralized else []) + list(self.fleet)
        self.bus = InprocBus(self.mission_key, nodes, seed=config.seed)
        self.plan_stage_s: dict[str, list[float]] = {}
        self.base: BaseStationCore | None = None
        if centralized:
            planner = self._planner(config.seed)
            bmap = TsdfMap(self.spec, config.tsdf)
            self.base = BaseStationCore(BaseStationConfig(replan_period_s=config.planner.replan_period_s),
                                        self.fleet, bmap, planner)
        self.robots: list[RobotSim] = []
        for i, kind in enumerate(config.fleet):
            rid = i + 1
            rc = self.fleet[rid]
            x, y, z, yaw = starts[i]
            body = RobotBody(rc, (x, y, z), yaw)
            acfg = AgentConfig(robot_id=rid, arch="centralized" if centralized else "distributed", robot=rc,
                               replan_period_s=config.planner.replan_period_s)
            if centralized:
                core = RobotCore(acfg, self.fleet)
            else:
                core = RobotCore(acfg, self.fleet, planner=self._planner(config.seed + 1000 * rid),
                                 patch_map=PatchMap(rid, self.template))
            rng = np.random.default_rng([config.seed, rid])
            drift = OdometryDrift(config.drift, np.random.default_rng([config.seed, rid, 7]))
            self.robots.append(RobotSim(rid, kind, body, drift, rng, core))

    def declared_free_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The start area grown into the 3-D box the robots occupy at start (assumed free).

        The camera's minimum range hides each robot's own surroundings, so
        without this the robots could never leave the unknown space they start in.
        """
        vol = self.scene.volume
        r = max(rc.collision_radius_m for rc in self.fleet.values())
        lo = np.asarray(vol.start_area[0], float).copy()
        hi = np.asarray(vol.start_area[1], float).copy()
        lo[:2] -= r
        hi[:2] += r
        lo[2] = vol.ground_z
        top = max(hi[2], vol.ground_z) + r + max(rc.camera_mount_height_m for rc in self.fleet.values())
        hi[2] = min(top + self.spec.voxel_m, float(np.asarray(vol.hi_W)[2]))
        return lo, hi

    def _planner(self, seed: int) -> MissionPlanner:
        vol = self.scene.volume
        return MissionPlanner(self.spec, self.cfg.tsdf, self.cfg.viewpoints, self.cfg.planner, self.cfg.camera,
                              self.fleet, vol.lo_W, vol.hi_W, vol.ground_z, declared_free_W=self.declared_free_box(),
                              seed=seed, stopwatch=time.perf_counter)

    # ------------------------------------------------------------------ command execution
    def _execute(self, node: int, commands: list, now_s: float) -> bool:
        finished = False
        sim = None if node == BASE_STATION_ID else self.robots[node - 1]
        for cmd in commands:
            if isinstance(cmd, Publish):
                self.bus.send(node, cmd.msg, cmd.to)
            elif isinstance(cmd, FollowPath):
                plan = MotionPlan(cmd.waypoints_W, cmd.viewpoint_keys, cmd.yaw_at, cmd.plan_id)
                if sim.holding:
                    sim.held_plan = plan
                else:
                    sim.body.follow(plan)
            elif isinstance(cmd, HoldPosition):
                if cmd.hold and not sim.holding:
                    sim.holding = True
                    sim.held_plan = sim.body.plan if sim.body.busy else None
                    sim.body.stop()
                elif not cmd.hold and sim.holding:
                    sim.holding = False
                    if sim.held_plan is not None:
                        self._resume(sim, sim.held_plan)
                    sim.held_plan = None
            elif isinstance(cmd, StopMotion):
                sim.body.stop()
                sim.held_plan = None
            elif isinstance(cmd, MissionFinished):
                finished = True
        return finished

    @staticmethod
    def _resume(sim: RobotSim, plan: MotionPlan) -> None:
        # continue from where the body stopped: the remaining waypoints, starting at the current position
        k = min(sim.body.next_waypoint_index, len(plan.waypoints_W))
        rest = MotionPlan(np.vstack([sim.body.position_W, plan.waypoints_W[k:]]),
                          np.r_[-1, plan.viewpoint_at[k:]], np.r_[sim.body.yaw_rad, plan.yaw_at[k:]], plan.plan_id)
        sim.body.follow(rest)

    def _look_around(self, sim: RobotSim) -> None:
        """Initial 360-degree turn on the spot, one frame per quarter turn (before any plan exists)."""
        p = sim.body.position_W
        yaws = sim.body.yaw_rad + np.array([0.0, 0.5, 1.0, 1.5, 2.0]) * math.pi
        wps = np.repeat(p[None], len(yaws), axis=0)
        sim.body.follow(MotionPlan(wps, np.full(len(yaws), LOOK_AROUND_KEY), yaws, plan_id=-1))

    # ------------------------------------------------------------------ main loop
    def run(self) -> MissionResult:
        cfg = self.cfg
        t_wall = time.perf_counter()
        dt = cfg.dt_s
        steps_per_tick = max(1, int(round(cfg.tick_period_s / dt)))
        step = 0
        now = 0.0
        finished = False
        reason = "time cap reached"
        completion = math.nan
        for sim in self.robots:
            self._look_around(sim)
            sim.trajectory.append(sim.body.position_W.copy())
        timeline = []
        while now < cfg.max_sim_time_s - 1e-9:
            # 1. world: bodies move; frames are captured on schedule
            for sim in self.robots:
                ev = sim.body.step(dt)
                cmds = []
                for key in ev.reached_viewpoints:
                    if key >= 0:
                        cmds += sim.core.handle(ViewpointReached(int(key)), now + dt)
                if ev.path_completed and sim.body.plan is not None:
                    cmds += sim.core.handle(PathCompleted(sim.body.plan.plan_id), now + dt)
                self._execute(sim.robot_id, cmds, now + dt)
                if ev.distance_m > 0 or not sim.trajectory:
                    sim.trajectory.append(sim.body.position_W.copy())
            now = (step + 1) * dt
            for sim in self.robots:
                est_p, est_yaw = sim.drift.update(sim.body.position_W, sim.body.yaw_rad)
                if now + 1e-9 >= sim.next_frame_s:
                    sim.next_frame_s += sim.body.config.frame_period_s
                    self._capture(sim, est_p, est_yaw, now)
                idle = not sim.body.busy and not sim.holding
                self._execute(sim.robot_id, sim.core.handle(
                    OdometryMeasured(est_p, est_yaw, sim.body.speed_mps, sim.body.odometer_m,
                                     sim.body.next_waypoint_index, idle), now), now)
            # 2. network: everything sent during the previous step arrives now
            for recipient, sender, msg in self.bus.drain():
                if recipient == BASE_STATION_ID:
                    finished |= self._execute(BASE_STATION_ID, self.base.handle(MessageReceived(sender, msg), now), now)
                else:
                    self._execute(recipient, self.robots[recipient - 1].core.handle(MessageReceived(sender, msg), now),
                                  now)
            # 3. clocks of the cores
            step += 1
            if step % steps_per_tick == 0:
                if self.base is not None:
                    before = self.base.stats.replans
                    finished |= self._execute(BASE_STATION_ID, self.base.handle(Ticked(), now), now)
                    if self.base.stats.replans != before and self.base.last_outcome is not None:
                        self._record_stages(self.base.last_outcome.stats)
                for sim in self.robots:
                    before = sim.core.stats.replans
                    self._execute(sim.robot_id, sim.core.handle(Ticked(), now), now)
                    if sim.core.stats.replans != before:
                        self._record_stages(sim.core.last_plan_stats)
                info = self._info(now)
                timeline.append(info)
                if self.progress is not None:
                    self.progress(now, info)
                if self.base is None and all(s.core.finished_reason is not None and not s.body.busy
                                             for s in self.robots):
                    finished = True
                    reason = self.robots[0].core.finished_reason
            if finished:
                if self.base is not None:
                    reason = self.base.finished_reason or reason
                completion = now
                break
        final_map = self._final_map()
        return MissionResult(
            finished=finished, reason=reason if finished else "time cap reached",
            completion_time_s=completion if finished else now, sim_time_s=now,
            wall_time_s=time.perf_counter() - t_wall,
            path_length_m={s.robot_id: float(s.body.odometer_m) for s in self.robots},
            trajectories={s.robot_id: np.asarray(s.trajectory) for s in self.robots},
            final_map=final_map, bus=self.bus.stats.to_dict(),
            replans=(self.base.stats.replans if self.base else sum(s.core.stats.replans for s in self.robots)),
            plan_stage_s=self.plan_stage_s, coverage_timeline=timeline,
            core_stats={s.robot_id: vars(s.core.stats) for s in self.robots}
            | ({"base": vars(self.base.stats)} if self.base else {}),
        )

    def _capture(self, sim: RobotSim, est_p, est_yaw, now: float) -> None:
        mount = np.array([0.0, 0.0, sim.body.config.camera_mount_height_m])
        T_true = camera_pose(sim.body.position_W + mount, sim.body.yaw_rad, self.cfg.camera.pitch_rad)
        T_est = camera_pose(np.asarray(est_p) + mount, est_yaw, self.cfg.camera.pitch_rad)
        depth = self.camera.render(T_true, sim.rng if self.cfg.noise.enabled else None)
        sim.frame_seq += 1
        ev = DepthFrameCaptured(sim.frame_seq, depth, T_est, self.intrinsics, self.cfg.camera.max_range_m)
        self._execute(sim.robot_id, sim.core.handle(ev, now), now)

    def _record_stages(self, stats: dict) -> None:
        for k, v in (stats or {}).get("stage_s", {}).items():
            self.plan_stage_s.setdefault(k, []).append(float(v))

    def _info(self, now: float) -> dict:
        if self.base is not None:
            out = self.base.last_outcome
        else:
            out = None
            for s in self.robots:
                if s.core.planner is not None and s.core.last_plan_stats:
                    out = s.core.last_plan_stats
                    break
        n_ises = None
        if out is not None:
            n_ises = out.n_ises if hasattr(out, "n_ises") else out.get("n_ises")
        return {"t_s": now, "n_ises": n_ises,
                "path_m": float(sum(s.body.odometer_m for s in self.robots)),
                "frames": int(sum(s.frame_seq for s in self.robots))}

    def _final_map(self) -> TsdfMap:
        if self.base is not None:
            return self.base.map
        # distributed: what a ground station collecting every robot's patches would hold
        final = TsdfMap(self.spec, self.cfg.tsdf)
        from fleetscan.agent.mapping.codec import decode_subvolume

        for sim in self.robots:
            sim.core.patches.close_current()
            for patch in sim.core.patches.private.values():
                final.fuse(decode_subvolume(patch.blob))
        return final
