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

import contextlib
import functools
import logging
import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from fleetscan.agent.core import BASE_STATION_ID, AgentConfig, RobotCore
from fleetscan.agent.events import (DepthFrameCaptured, FollowPath, HoldPosition, MessageReceived, MissionFinished,
                                    OdometryMeasured, PathCompleted, Publish, StepAside, StopMotion, Ticked,
                                    ViewpointReached)
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.patches import MapLattice, PatchMap
from fleetscan.agent.mapping.tsdf import TsdfMap
from fleetscan.agent.planning.pipeline import MissionPlanner
from fleetscan.basestation.core import BaseStationConfig, BaseStationCore
from fleetscan.common.errors import ConfigError
from fleetscan.common.geometry import camera_pose
from fleetscan.sims.bodies import MotionPlan, RobotBody, summed_counts
from fleetscan.sims.camera import DepthCamera, OdometryDrift
from fleetscan.sims.mission_config import MissionConfig

log = logging.getLogger("fleetscan.mission")

#: viewpoint key of the initial look-around waypoints
LOOK_AROUND_KEY = -2
#: plan id of a side step (agent.events.StepAside): no core's plan, so its completion is nobody's
STEP_ASIDE_PLAN_ID = -2


#: numba threads of each process of a Zenoh fleet: the fleet's processes are the parallelism, and
#: numba's OpenMP workers of several processes would only spin against each other on shared cores
FLEET_PROCESS_NUMBA_THREADS = 1


def resolve_numba_threads(numba_threads: int | None) -> int:
    """Threads for the parallel kernels: ``None`` = every thread numba may use (``NUMBA_NUM_THREADS``).

    Raises :class:`ConfigError` for a count below 1; a count above numba's limit is capped to it.
    """
    limit = int(numba.config.NUMBA_NUM_THREADS)
    if numba_threads is None:
        return limit
    if isinstance(numba_threads, bool) or int(numba_threads) != numba_threads or numba_threads < 1:
        raise ConfigError(f"numba_threads must be an int >= 1 or None, got {numba_threads!r}")
    return min(int(numba_threads), limit)


def with_mission_threads(run):
    """Run the decorated method with ``self.numba_threads`` numba threads, restoring the count after.

    The kernels do not depend on the thread count (per-item loops, no
    reductions across threads), so results are identical for any count.  Why
    the count is a parameter: numba's OpenMP workers busy-wait at each parallel
    region's barrier, so a mission that shares its cores with other missions
    (``fleetscan bench paper --jobs 2``) runs faster with one thread (measured
    on the loaded 2-core machine: a 143-viewpoint ``visible_ises`` call took
    1.7 s with 2 threads and 1.4 ms with 1), while a mission alone on the
    machine runs faster with all of them (the 3-UAV Powerplant mission, idle
    2-core machine: 237 s with 1 thread, 183 s with 2, identical results).
    ``numba.set_num_threads`` is per calling thread, so nothing else in the
    process is affected.
    """
    @functools.wraps(run)
    def wrapper(self, *args, **kwargs):
        with using_numba_threads(self.numba_threads):
            return run(self, *args, **kwargs)
    return wrapper


@contextlib.contextmanager
def using_numba_threads(n_threads: int):
    """Run the block with ``n_threads`` numba threads (this calling thread only), restoring the count after."""
    before = numba.get_num_threads()
    numba.set_num_threads(resolve_numba_threads(n_threads))
    try:
        yield
    finally:
        numba.set_num_threads(before)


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


class MissionWorld:
    """What every process of a mission derives identically from (config, scene).

    The map lattice, the fleet, the start poses, the declared-free start box
    and the planner factory; the in-process runner and the per-robot processes
    of the Zenoh fleet build the same world from the same config.
    """

    def __init__(self, config: MissionConfig, scene) -> None:
        self.cfg = config
        self.scene = scene
        self.spec = mapping_grid(scene, config.tsdf)
        self.fleet = {i + 1: config.robot_config(kind) for i, kind in enumerate(config.fleet)}
        self.starts = {i + 1: p for i, p in enumerate(scene.start_poses(len(config.fleet)))}
        self.mission_key = f"{scene.name}-{config.seed}"
        self.centralized = config.arch in ("single", "centralized")
        self.node_ids = ([BASE_STATION_ID] if self.centralized else []) + list(self.fleet)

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

    def planner(self, seed: int) -> MissionPlanner:
        vol = self.scene.volume
        return MissionPlanner(self.spec, self.cfg.tsdf, self.cfg.viewpoints, self.cfg.planner, self.cfg.camera,
                              self.fleet, vol.lo_W, vol.hi_W, vol.ground_z, declared_free_W=self.declared_free_box(),
                              seed=seed, stopwatch=time.perf_counter,
                              teammate_safety_margin_m=self.cfg.traffic.safety_margin_m)

    def new_map(self) -> TsdfMap:
        return TsdfMap(self.spec, self.cfg.tsdf)

    def map_lattice(self) -> MapLattice:
        """The map's lattice and config, for what needs no voxels of its own."""
        return MapLattice(self.spec, self.cfg.tsdf)

    def base_core(self) -> BaseStationCore:
        return BaseStationCore(BaseStationConfig(replan_period_s=self.cfg.planner.replan_period_s,
                                                 idle_wait_replan_s=self.cfg.planner.idle_wait_replan_s,
                                                 stationary_speed_mps=self.cfg.traffic.stationary_speed_mps),
                               self.fleet, self.new_map(), self.planner(self.cfg.seed))

    def robot_core(self, robot_id: int, patch_map: PatchMap | None = None) -> RobotCore:
        rc = self.fleet[robot_id]
        acfg = AgentConfig(robot_id=robot_id, arch="centralized" if self.centralized else "distributed", robot=rc,
                           traffic=self.cfg.traffic, replan_period_s=self.cfg.planner.replan_period_s,
                           base_fallback_timeout_s=self.cfg.base_fallback_timeout_s)
        if self.centralized:
            if not math.isfinite(self.cfg.base_fallback_timeout_s):
                return RobotCore(acfg, self.fleet)
            # the fallback to distributed operation needs the robot's own map and planner
            pm = patch_map if patch_map is not None else PatchMap(robot_id, self.map_lattice())
            return RobotCore(acfg, self.fleet, planner=self.planner(self.cfg.seed + 1000 * robot_id), patch_map=pm)
        pm = patch_map if patch_map is not None else PatchMap(robot_id, self.map_lattice())
        return RobotCore(acfg, self.fleet, planner=self.planner(self.cfg.seed + 1000 * robot_id), patch_map=pm)


class RobotRuntime:
    """One robot: its simulated body, camera and odometry, and its core; executes the core's commands.

    Publish commands are collected in ``outbox`` as ``(msg, to)`` for the shell's transport; motion
    commands drive the body.  The same class runs inside the in-process runner and inside an agent
    process of the Zenoh fleet (sensor data never leaves it).

    Parameters
    ----------
    world : MissionWorld
    robot_id : int
    camera : DepthCamera
        May be shared between runtimes of one process (it is stateless).
    core : RobotCore
    """

    def __init__(self, world: MissionWorld, robot_id: int, camera: DepthCamera, core: RobotCore) -> None:
        cfg = world.cfg
        self.world = world
        self.robot_id = robot_id
        self.kind = world.fleet[robot_id].kind
        x, y, z, yaw = world.starts[robot_id]
        self.body = RobotBody(world.fleet[robot_id], (x, y, z), yaw)
        self.drift = OdometryDrift(cfg.drift, np.random.default_rng([cfg.seed, robot_id, 7]))
        self.rng = np.random.default_rng([cfg.seed, robot_id])
        self.camera = camera
        self.intrinsics = cfg.camera.intrinsics
        self.core = core
        self.next_frame_s = 0.0
        #: a viewpoint was flown through during this step: its frame is taken at the end of the step
        self.pass_frame_due = False
        self.frame_seq = 0
        self.holding = False
        #: the plan to resume when a hold ends, and the index of its first waypoint not yet reached
        self.held_plan: MotionPlan | None = None
        self.held_from = 0
        self.trajectory: list = [self.body.position_W.copy()]
        self.outbox: list = []
        self.finished = False
        self.frozen = False  # process faults (SIGSTOP) are simulated by the shell, not here

    # ------------------------------------------------------------------ events in
    def start(self) -> None:
        """Initial 360-degree turn on the spot, one frame per quarter turn (before any plan exists)."""
        p = self.body.position_W
        yaws = self.body.yaw_rad + np.array([0.0, 0.5, 1.0, 1.5, 2.0]) * math.pi
        wps = np.repeat(p[None], len(yaws), axis=0)
        self.body.follow(MotionPlan(wps, np.full(len(yaws), LOOK_AROUND_KEY), yaws, plan_id=-1))

    def move(self, dt_s: float, now_s: float) -> None:
        """Advance the body by ``dt_s``; ``now_s`` is the time at the end of the step."""
        ev = self.body.step(dt_s)
        if ev.passed_viewpoints:
            self.pass_frame_due = True  # the viewpoint's frame: the body holds its yaw to the end of the step
        for key in ev.reached_viewpoints:
            if key >= 0:
                self.execute(self.core.handle(ViewpointReached(int(key)), now_s), now_s)
        if ev.path_completed and self.body.plan is not None and self.body.plan.plan_id != STEP_ASIDE_PLAN_ID:
            self.execute(self.core.handle(PathCompleted(self.body.plan.plan_id), now_s), now_s)
        if ev.distance_m > 0:
            self.trajectory.append(self.body.position_W.copy())

    def sense(self, now_s: float) -> None:
        """Odometry every step, a depth frame when one is due."""
        est_p, est_yaw = self.drift.update(self.body.position_W, self.body.yaw_rad)
        if self.pass_frame_due:
            # a viewpoint flown through is captured now; the frame schedule restarts from it
            self.pass_frame_due = False
            self.next_frame_s = now_s + self.body.config.frame_period_s
            self._capture(est_p, est_yaw, now_s)
        elif now_s + 1e-9 >= self.next_frame_s:
            self.next_frame_s += self.body.config.frame_period_s
            self._capture(est_p, est_yaw, now_s)
        idle = not self.body.busy and not self.holding
        # during a hold the core's path is the held plan: report the index on that one
        index = self.held_from if self.holding and self.held_plan is not None else self.body.next_waypoint_index
        self.execute(self.core.handle(OdometryMeasured(est_p, est_yaw, self.body.speed_mps, self.body.odometer_m,
                                                       index, idle), now_s), now_s)

    def deliver(self, sender: int, msg, now_s: float) -> None:
        self.execute(self.core.handle(MessageReceived(sender, msg), now_s), now_s)

    def tick(self, now_s: float) -> None:
        self.execute(self.core.handle(Ticked(), now_s), now_s)

    def handle(self, event, now_s: float) -> None:
        self.execute(self.core.handle(event, now_s), now_s)

    def take_outbox(self) -> list:
        out, self.outbox = self.outbox, []
        return out

    # ------------------------------------------------------------------ commands out
    def execute(self, commands: list, now_s: float) -> None:
        for cmd in commands:
            if isinstance(cmd, Publish):
                self.outbox.append((cmd.msg, cmd.to))
            elif isinstance(cmd, FollowPath):
                plan = MotionPlan(cmd.waypoints_W, cmd.viewpoint_keys, cmd.yaw_at, cmd.plan_id,
                                  known_free=cmd.segment_known_free)
                if self.holding:
                    # a plan that arrives during a hold starts at its own first waypoint, whatever the index
                    # reached on the plan it replaces (resuming it from there skipped its first waypoints,
                    # or all of them: the body then idled with the core waiting for it, to the cap)
                    self.held_plan, self.held_from = plan, cmd.from_index
                else:
                    self.body.follow(plan, cmd.from_index)
            elif isinstance(cmd, HoldPosition):
                if cmd.hold and not self.holding:
                    self.holding = True
                    self.held_plan = self.body.plan if (self.body.busy or self.body.completion_due) else None
                    self.held_from = self.body.next_waypoint_index
                    self.body.stop()
                elif not cmd.hold and self.holding:
                    self.holding = False
                    if self.held_plan is not None:
                        self._resume(self.held_plan, self.held_from)
                    self.held_plan = None
            elif isinstance(cmd, StepAside):
                if self.holding or not self.body.busy:
                    # off the way; a held plan stays held (resumed from the new spot when the hold ends)
                    p0 = self.body.position_W.copy()
                    wps = np.vstack([p0, np.asarray(cmd.point_W, float).reshape(3)])
                    # the spot was chosen in known free space (agent.checks.known_free_segment): no turn first
                    self.body.follow(MotionPlan(wps, np.array([-1, -1]), np.full(2, self.body.yaw_rad),
                                                plan_id=STEP_ASIDE_PLAN_ID, known_free=np.ones(2, dtype=bool)))
            elif isinstance(cmd, StopMotion):
                # a stopped robot has no plan to hold: it is idle, not waiting (a hold that outlived its
                # plan kept it "busy" for ever, and a teammate waited for it)
                self.body.stop()
                self.held_plan = None
                self.holding = False
            elif isinstance(cmd, MissionFinished):
                self.finished = True

    def _resume(self, plan: MotionPlan, from_index: int) -> None:
        # continue from where the body stopped, on the same plan: the core's waypoint indices (its
        # Obstacle- and UtilityChecks read the path from the body's index on) stay valid
        self.body.follow(plan, from_index)

    def _capture(self, est_p, est_yaw, now_s: float) -> None:
        cfg = self.world.cfg
        mount = np.array([0.0, 0.0, self.body.config.camera_mount_height_m])
        pitch = cfg.camera.pitch_for(self.body.config.kind)
        T_true = camera_pose(self.body.position_W + mount, self.body.yaw_rad, pitch)
        T_est = camera_pose(np.asarray(est_p) + mount, est_yaw, pitch)
        depth = self.camera.render(T_true, self.rng if cfg.noise.enabled else None)
        self.frame_seq += 1
        ev = DepthFrameCaptured(self.frame_seq, depth, T_est, self.intrinsics, cfg.camera.max_range_m)
        self.execute(self.core.handle(ev, now_s), now_s)


class BaseRuntime:
    """The base station core with an outbox, like :class:`RobotRuntime`."""

    def __init__(self, core: BaseStationCore) -> None:
        self.core = core
        self.outbox: list = []
        self.finished = False

    def handle(self, event, now_s: float) -> None:
        for cmd in self.core.handle(event, now_s):
            if isinstance(cmd, Publish):
                self.outbox.append((cmd.msg, cmd.to))
            elif isinstance(cmd, MissionFinished):
                self.finished = True

    def take_outbox(self) -> list:
        out, self.outbox = self.outbox, []
        return out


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
    #: robot id -> simulated seconds per body activity (sims.bodies.TIME_BUDGET_KEYS)
    time_budget_s: dict = field(default_factory=dict)
    #: robot id -> times its body came to rest from motion, per cause (sims.bodies.STOP_CAUSES)
    stops: dict = field(default_factory=dict)
    #: fault plan, what the faulty bus did and the kill / restart log (empty without faults)
    faults: dict = field(default_factory=dict)
    #: robot-robot audit (:class:`fleetscan.sims.evaluation.SeparationMonitor`), empty when not measured
    separation: dict = field(default_factory=dict)


class InprocMission:
    """Build and run one mission in this process.

    Parameters
    ----------
    config : MissionConfig
    scene : Scene
    progress : callable or None
        ``progress(sim_time_s, info: dict)`` called every tick (the CLI draws a bar with it).
    faults : FaultPlan or None
    state_dir : str or None
    numba_threads : int or None
        Threads of the parallel kernels while the mission runs (see :func:`with_mission_threads`);
        ``None``: all that numba may use.  Results do not depend on it.
    """

    def __init__(self, config: MissionConfig, scene, progress=None, faults=None, state_dir: str | None = None,
                 numba_threads: int | None = None) -> None:
        from fleetscan.sims.faults import make_bus, with_seed

        self.numba_threads = resolve_numba_threads(numba_threads)
        self.cfg = config
        self.scene = scene
        self.progress = progress
        self.world = MissionWorld(config, scene)
        self.spec = self.world.spec
        self.fleet = self.world.fleet
        self.mission_key = self.world.mission_key
        self.faults = None if faults is None else with_seed(faults, config.seed)
        if self.faults is not None:
            self.faults.validate_for(self.world.node_ids, self.fleet)
        self.bus = make_bus(self.mission_key, self.world.node_ids, self.faults, config.seed)
        self.plan_stage_s: dict[str, list[float]] = {}
        self._camera = DepthCamera(scene.render_mesh, config.camera, config.noise)
        self.base_rt = BaseRuntime(self.world.base_core()) if self.world.centralized else None
        self.base = self.base_rt.core if self.base_rt else None
        self.robots = [RobotRuntime(self.world, rid, self._camera, self.world.robot_core(rid)) for rid in self.fleet]
        # process faults: robots killed (not stepped, silent) and the record of what happened
        self.dead: set[int] = set()
        #: nodes stopped by a --freeze (not stepped, deaf and mute, peers not told)
        self.frozen: set[int] = set()
        from fleetscan.sims.faults import ReconvergenceMeter

        self.reconvergence = ReconvergenceMeter(self.faults) if self.faults is not None else None
        self.fault_log: list[dict] = []
        self._retired_odometer_m: dict[int, float] = {rid: 0.0 for rid in self.fleet}
        self._retired_traj: dict[int, list] = {rid: [] for rid in self.fleet}
        self._retired_budget_s: dict[int, dict] = {rid: {} for rid in self.fleet}
        self._retired_stops: dict[int, dict] = {rid: {} for rid in self.fleet}
        from fleetscan.sims.evaluation import SeparationMonitor

        self.separation = SeparationMonitor({rid: rc.collision_radius_m for rid, rc in self.fleet.items()},
                                            config.dt_s)
        self.stores = {}
        #: optional ``record(t_sim_s, key_expr, payload, sender)`` tap (deploy.recording.MissionRecorder)
        self.recorder = None
        if state_dir is not None and not self.world.centralized:
            from fleetscan.deploy.persist import PatchStore

            self.stores = {rid: PatchStore(state_dir, rid, fsync=False) for rid in self.fleet}

    def declared_free_box(self):
        return self.world.declared_free_box()

    def _flush(self, node: int, runtime) -> None:
        out = runtime.take_outbox()
        if node in self.dead:
            return
        store = self.stores.get(node)
        if store is not None:
            # persist a patch before it is published: a crash after the send cannot lose it
            store.persist_new(runtime.core.patches)
        for msg, to in out:
            self.bus.send(node, msg, to)
            if self.recorder is not None and node not in self.bus.down:
                self._record(node, msg, to)

    def _record(self, node: int, msg, to) -> None:
        """Hand the recorder the bytes the bus just sent (the codec is deterministic) on their Zenoh key."""
        from fleetscan.common import keyexpr as kx
        from fleetscan.common.messages import encode

        key = (kx.broadcast(self.mission_key, node, msg.KIND) if to is None
               else kx.unicast(self.mission_key, node, to, msg.KIND))
        self.recorder.record(self.bus.now_s, key, encode(msg, self.mission_key, node), node)

    def _live(self) -> list:
        return [rt for rt in self.robots if rt.robot_id not in self.dead]

    def _active(self) -> list:
        """The robots that run this step (alive and not frozen)."""
        return [rt for rt in self.robots if rt.robot_id not in self.dead and rt.robot_id not in self.frozen]

    def _base_up(self) -> bool:
        return self.base_rt is not None and BASE_STATION_ID not in self.dead and BASE_STATION_ID not in self.frozen

    def _announce(self, event, others, now: float) -> None:
        """Tell the other robots' cores and the base station that a peer left or joined."""
        for rt in others:
            rt.handle(event, now)
        if self.base_rt is not None:
            self.base_rt.handle(event, now)

    def _process_fault(self, what: str, rid: int, now: float) -> None:
        """Kill (silence and stop stepping, peers told PeerLost), restart (fresh runtime, restored map),
        freeze (not stepped, deaf and mute; peers are not told) or thaw."""
        from fleetscan.agent.events import PeerJoined, PeerLost

        others = [rt for rt in self._live() if rt.robot_id != rid]
        if what in ("freeze", "thaw"):
            if what == "freeze":
                self.frozen.add(rid)
                self.bus.down.add(rid)
            else:
                self.frozen.discard(rid)
                self.bus.down.discard(rid)
                self.bus.purge(rid)
                if rid != BASE_STATION_ID:
                    rt = self.robots[rid - 1]
                    rt.next_frame_s = max(rt.next_frame_s, now)  # no burst of the frames missed while stopped
            self.fault_log.append({"t_s": now, "event": what, "node": rid})
            return
        if what == "kill" and rid == BASE_STATION_ID:
            if rid in self.dead:
                return
            self.dead.add(rid)
            self.bus.down.add(rid)
            self.base_rt.take_outbox()
            for rt in others:
                rt.handle(PeerLost(rid), now)
            self.fault_log.append({"t_s": now, "event": "kill", "robot": rid})
            return
        if what == "kill":
            if rid in self.dead:
                return
            old = self.robots[rid - 1]
            self.dead.add(rid)
            self.bus.down.add(rid)
            old.take_outbox()
            self._announce(PeerLost(rid), others, now)
            self.fault_log.append({"t_s": now, "event": "kill", "robot": rid,
                                   "patches_held": len(old.core.patches.known_ids()) if old.core.patches else None})
            return
        if rid not in self.dead:
            return
        old = self.robots[rid - 1]
        pm = None
        restored = None
        if not self.world.centralized:
            pm = PatchMap(rid, self.world.map_lattice())
            store = self.stores.get(rid)
            if store is not None:
                restored = store.restore_into(pm)
        new = RobotRuntime(self.world, rid, self._camera, self.world.robot_core(rid, patch_map=pm))
        # the body did not move while its software was down: it resumes where it stopped
        new.body = RobotBody(self.world.fleet[rid], tuple(old.body.position_W), old.body.yaw_rad)
        new.trajectory = [new.body.position_W.copy()]
        new.next_frame_s = now
        self._retired_odometer_m[rid] += float(old.body.odometer_m)
        self._retired_traj[rid] += list(old.trajectory)
        self._retired_budget_s[rid] = summed_counts(old.body.time_budget_s, self._retired_budget_s[rid])
        self._retired_stops[rid] = summed_counts(old.body.stops, self._retired_stops[rid])
        self.robots[rid - 1] = new
        self.dead.discard(rid)
        self.bus.down.discard(rid)
        self.bus.purge(rid)
        new.start()
        self._announce(PeerJoined(rid), others, now)
        self.fault_log.append({"t_s": now, "event": "restart", "robot": rid,
                               "patches_restored": None if restored is None else restored.restored,
                               "persisted_corrupt": None if restored is None else restored.corrupt})

    # ------------------------------------------------------------------ main loop
    @with_mission_threads
    def run(self) -> MissionResult:
        cfg = self.cfg
        t_wall = time.perf_counter()
        dt = cfg.dt_s
        steps_per_tick = max(1, int(round(cfg.tick_period_s / dt)))
        step = 0
        now = 0.0
        finished = False
        reason = "time cap reached"
        for rt in self.robots:
            rt.start()
        timeline = []
        process_events = self.faults.process_events() if self.faults is not None else []
        while now < cfg.max_sim_time_s - 1e-9:
            now = (step + 1) * dt
            self.bus.set_time(now)
            while process_events and process_events[0][0] <= now + 1e-9:
                _, what, rid = process_events.pop(0)
                self._process_fault(what, rid, now)
            live = self._active()
            # 1. world: bodies move; frames are captured on schedule
            for rt in live:
                rt.move(dt, now)
            self.separation.observe({rt.robot_id: rt.body.position_W for rt in self._live()}, now)
            for rt in live:
                rt.sense(now)
                self._flush(rt.robot_id, rt)
            # 2. network: everything sent during the previous step arrives now
            for recipient, sender, msg in self.bus.drain():
                if recipient == BASE_STATION_ID:
                    if self._base_up():
                        self.base_rt.handle(MessageReceived(sender, msg), now)
                elif recipient not in self.dead:
                    self.robots[recipient - 1].deliver(sender, msg, now)
            # 3. clocks of the cores
            step += 1
            if step % steps_per_tick == 0:
                if self._base_up():
                    before = self.base.stats.replans
                    self.base_rt.handle(Ticked(), now)
                    if self.base.stats.replans != before and self.base.last_outcome is not None:
                        self._record_stages(self.base.last_outcome.stats)
                for rt in live:
                    before = rt.core.stats.replans
                    rt.tick(now)
                    if rt.core.stats.replans != before:
                        self._record_stages(rt.core.last_plan_stats)
                if self.reconvergence is not None:
                    self.reconvergence.observe(now, {r.robot_id: r.core.patches.known_ids() for r in self._live()
                                                     if r.core.arch == "distributed"})
                info = self._info(now)
                timeline.append(info)
                if self.progress is not None:
                    self.progress(now, info)
                alive = self._live()
                if ((self.base_rt is None or BASE_STATION_ID in self.dead) and alive
                        and all(r.core.finished_reason is not None and not r.body.busy for r in alive)):
                    finished = True
                    reason = alive[0].core.finished_reason
            if self._base_up():
                self._flush(BASE_STATION_ID, self.base_rt)
                if self.base_rt.finished:
                    finished = True
                    reason = self.base.finished_reason or reason
            for rt in live:
                self._flush(rt.robot_id, rt)
            if finished:
                break
        final_map = self._final_map()
        return MissionResult(
            finished=finished, reason=reason if finished else "time cap reached",
            completion_time_s=now, sim_time_s=now,
            wall_time_s=time.perf_counter() - t_wall,
            path_length_m={r.robot_id: float(r.body.odometer_m) + self._retired_odometer_m[r.robot_id]
                           for r in self.robots},
            trajectories={r.robot_id: np.asarray(self._retired_traj[r.robot_id] + list(r.trajectory))
                          for r in self.robots},
            final_map=final_map, bus=self.bus.stats.to_dict(),
            replans=(self.base.stats.replans if self.base else sum(r.core.stats.replans for r in self.robots)),
            plan_stage_s=self.plan_stage_s, coverage_timeline=timeline,
            core_stats={r.robot_id: vars(r.core.stats) for r in self.robots}
            | ({"base": vars(self.base.stats)} if self.base else {}),
            faults=self._fault_record(),
            separation=self.separation.to_dict(),
            time_budget_s={r.robot_id: summed_counts(r.body.time_budget_s, self._retired_budget_s[r.robot_id])
                           for r in self.robots},
            stops={r.robot_id: summed_counts(r.body.stops, self._retired_stops[r.robot_id]) for r in self.robots},
        )

    def _fault_record(self) -> dict:
        if self.faults is None:
            return {}
        rec = {"plan": self.faults.to_dict(), "events": list(self.fault_log),
               "fallbacks": fallback_record({r.robot_id: vars(r.core.stats) for r in self.robots}),
               "reconvergence": self.reconvergence.record()}
        if hasattr(self.bus, "faults"):
            rec["bus"] = self.bus.faults.to_dict()
        if self.stores:
            rec["persisted_patches"] = {str(r): len(st.saved) for r, st in self.stores.items()}
        return rec

    def _record_stages(self, stats: dict) -> None:
        for k, v in (stats or {}).get("stage_s", {}).items():
            self.plan_stage_s.setdefault(k, []).append(float(v))

    def _info(self, now: float) -> dict:
        if self.base is not None:
            out = self.base.last_outcome
        else:
            out = None
            for r in self.robots:
                if r.core.planner is not None and r.core.last_plan_stats:
                    out = r.core.last_plan_stats
                    break
        n_ises = None
        if out is not None:
            n_ises = out.n_ises if hasattr(out, "n_ises") else out.get("n_ises")
        return {"t_s": now, "n_ises": n_ises,
                "path_m": float(sum(r.body.odometer_m for r in self.robots)),
                "frames": int(sum(r.frame_seq for r in self.robots))}

    def _final_map(self, close: bool = True) -> TsdfMap:
        """The mission's global map; ``close=False`` (samples during the mission) perturbs nothing."""
        if self.base is not None and BASE_STATION_ID not in self.dead:
            return self.base.map
        if self.base is not None:
            # the base station's map died with it: what the robots that fell back hold (else nothing)
            return collect_fleet_patches(self.world, [rt.core.patches for rt in self._live()
                                                      if rt.core.patches is not None], close)
        # distributed: what a ground station collecting every robot's patches would hold
        if not self.dead:
            return collect_patches(self.world, [rt.core.patches for rt in self.robots], close)
        # a robot dead at the end contributes only what survives on its peers (its current patch is lost)
        return collect_fleet_patches(self.world, [rt.core.patches for rt in self._live()], close)

    def current_map(self) -> TsdfMap:
        """The global map now, for observers: no robot's patch is closed early."""
        return self._final_map(close=False)


def fallback_record(core_stats: dict) -> list[dict]:
    """``[{"robot": id, "t_s": t}]`` of the robots that fell back to distributed operation."""
    return [{"robot": int(r), "t_s": float(st["fallback_t_s"])}
            for r, st in sorted(core_stats.items(), key=lambda kv: str(kv[0]))
            if isinstance(st, dict) and st.get("fallback_t_s") is not None]


def collect_fleet_patches(world: MissionWorld, patch_maps, close: bool = True) -> TsdfMap:
    """Fuse the union (by patch id) of every patch the given robots hold, private and public.

    ``close=False`` (observers during the mission) leaves the robots' open patches open and fuses
    a copy of them instead."""
    from fleetscan.agent.mapping.codec import decode_subvolume

    blobs: dict = {}
    open_parts = []
    for pm in patch_maps:
        if close:
            pm.close_current()
        else:
            part = pm.open_patch()
            if part is not None:
                open_parts.append(part)
        for pid, patch in list(pm.private.items()) + list(pm.public.items()):
            blobs.setdefault(pid, patch.blob)
    final = world.new_map()
    for pid in sorted(blobs):
        final.fuse(decode_subvolume(blobs[pid]))
    for part in open_parts:
        final.fuse(part)
    return final


def collect_patches(world: MissionWorld, patch_maps, close: bool = True) -> TsdfMap:
    """Fuse every robot's private patches (closing their current patch first) into one map.

    ``close=False``: see :func:`collect_fleet_patches`."""
    from fleetscan.agent.mapping.codec import decode_subvolume

    final = world.new_map()
    for pm in patch_maps:
        if close:
            pm.close_current()
        else:
            part = pm.open_patch()
            if part is not None:
                final.fuse(part)
        for patch in pm.private.values():
            final.fuse(decode_subvolume(patch.blob))
    return final
