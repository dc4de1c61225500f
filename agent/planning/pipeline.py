"""One replan: map -> ISEs -> viewpoints -> roadmap -> clusters -> gains -> allocation -> paths.

The :class:`MissionPlanner` is what the base station (centralized TSGA /
NNB) and every robot (dist-TSGA) call on their map.  It keeps the state that
is worth reusing across replans — the OMPL roadmap of each robot kind, grown
and repaired as free space grows — and nothing else: the ISEs, viewpoints and
clusters are recomputed from the map every time, as in the paper.

Pure: no I/O, no clock.  The per-stage wall times of the breakdown are
measured through an injected ``stopwatch`` callable (the shell passes
``time.perf_counter``; the default counts nothing).

Mixed fleets: viewpoints are generated for each robot kind (a ground robot
sees from its camera height on the floor, a UAV from anywhere), and the
allocation runs per kind over that kind's clusters, so a ground robot is
never given a viewpoint in the air.  An ISE may then be planned for both
kinds; the UtilityCheck drops the second visit once the first one scanned it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetscan.agent.checks import TrafficConfig, body_z_band
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import IncrementalClearance, MotionRule, clearance_from_free, free_cells
from fleetscan.agent.mapping.tsdf import pool_box, pool_factor, pooled_config, pooled_map, pooled_spec
from fleetscan.agent.perception.ise import extract_ises, ise_directions, still_ise
from fleetscan.agent.perception.viewpoints import RobotGeometry as ViewGeometry
from fleetscan.agent.perception.viewpoints import Viewpoints, ViewpointSearch, generate_viewpoints, merge_viewpoints
from fleetscan.agent.planning import allocation as alloc
from fleetscan.agent.planning.clusters_bounded import ViewpointDistances
from fleetscan.agent.planning.gain import cluster_gains, visible_ises
from fleetscan.agent.planning.roadmap import (Keepout, Roadmap, RoadmapConfig, collision_space, points_valid,
                                              segments_valid)
from fleetscan.agent.planning.roadmap import RobotGeometry as MotionGeometry
from fleetscan.common.config import CameraConfig, PlannerConfig, RobotConfig, TsdfConfig, ViewpointConfig
from fleetscan.common.errors import ConfigError, InputDataError

#: yaw bins of a viewpoint key
_YAW_BINS = 16


@dataclass
class PlannedPath:
    """A robot's path from its current position.

    Attributes
    ----------
    waypoints_W : (k, 3) float64
        Body positions, the first one being the robot's position at planning time.
    viewpoint_keys : (k,) int64
        Spatial key of the viewpoint realised at each waypoint, -1 for plain waypoints.
    yaw_at : (k,) float64
    eta_s : (k,) float64
        Estimated time from now to each waypoint at nominal speed, including dwells.
    viewpoint_ises : list of (n_i, 3) int32
        Per waypoint, the ISE voxels its viewpoint is planned to scan (empty for plain waypoints).
    clusters : list of int
        Cluster ids in visiting order (for plots and logs).
    """

    waypoints_W: np.ndarray
    viewpoint_keys: np.ndarray
    yaw_at: np.ndarray
    eta_s: np.ndarray
    viewpoint_ises: list
    clusters: list
    length_m: float
    utility: float = 0.0
    plan_id: int = 0
    #: (k,) bool: the segment ending at each waypoint keeps the collision radius from unknown space as well as
    #: from occupied space (entry 0, no segment, is True); a body need not look along such a segment.  None when
    #: unknown (all False).
    segment_known_free: np.ndarray | None = None
    #: a way out of a spot the roadmap cannot be joined from (:meth:`Roadmap.escape_to_roadmap`): the
    #: ObstacleCheck then ignores what lies within the collision radius of its start, the reason for it
    escape: bool = False


@dataclass
class PlanOutcome:
    paths: dict[int, PlannedPath]
    finished: bool
    reason: str
    n_ises: int
    n_ises_reachable: int
    stats: dict = field(default_factory=dict)


def viewpoint_keys(spec: GridSpec, positions_W: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Spatial key of viewpoints: the linear index of their voxel and a yaw bin.

    Two robots planning on slightly different maps produce the same key for
    the same viewpoint, which is what the RedundancyCheck compares.
    """
    idx = np.clip(spec.world_to_index(positions_W), 0, np.asarray(spec.shape) - 1)
    lin = np.ravel_multi_index(idx.T, spec.shape).astype(np.int64)
    ybin = np.floor((np.asarray(yaw_rad) + math.pi) / (2 * math.pi) * _YAW_BINS).astype(np.int64) % _YAW_BINS
    return lin * _YAW_BINS + ybin


def floor_only_ises(tmap, ises: np.ndarray, floor_z_m: float) -> np.ndarray:
    """(n,) bool: ISEs whose occupied 18-neighbours all lie in the floor layer.

    The floor layer is the voxels whose centre is at most 1.5 voxels above
    ``floor_z_m``: the frontier of the ground seen around a structure, which
    recedes with every frame and is not part of the structure's surface.

    Parameters
    ----------
    tmap : TsdfMap
    ises : (n, 3) int
    floor_z_m : float
    """
    from fleetscan.agent.perception.ise import OFFSETS_18

    n = len(ises)
    if n == 0:
        return np.zeros(0, dtype=bool)
    spec = tmap.spec
    k_floor = int(math.floor((floor_z_m - spec.origin_W[2]) / spec.voxel_m + 1.0))
    shape = np.asarray(spec.shape)
    only_floor = np.ones(n, dtype=bool)
    any_occ = np.zeros(n, dtype=bool)
    for off in np.asarray(OFFSETS_18):
        nb = ises + off
        inside = np.all((nb >= 0) & (nb < shape), axis=1)
        occ = np.zeros(n, dtype=bool)
        q = nb[inside]
        occ[inside] = (tmap.weight[q[:, 0], q[:, 1], q[:, 2]] >= tmap.config.w_th) & \
            (tmap.tsdf[q[:, 0], q[:, 1], q[:, 2]] <= 0)
        any_occ |= occ
        only_floor &= ~occ | (nb[:, 2] <= k_floor)
    return any_occ & only_floor


def clusters_worth_allocating(dist_start: np.ndarray, clusters: list, gains: np.ndarray, lambda_tc: float,
                              n_max: int) -> np.ndarray | None:
    """Indices (sorted) of the ``n_max`` clusters of highest utility bound, or None when all are kept.

    The bound of cluster V is ``g(V) exp(-lambda_tc d_min(V))``, ``d_min`` being the roadmap distance
    from the nearest robot to V's nearest viewpoint: no route reaches V with more utility, and the
    greedy's TSPs grow with every cluster it inserts (measured on the Powerplant, 1 UAV: median
    allocation 2.8 s per replan with all clusters).

    Parameters
    ----------
    dist_start : (n_robots, n_viewpoints) float64
    clusters : list of (n_i,) int
    gains : (n_clusters,) float
    lambda_tc : float
    n_max : int
        0 = keep all.
    """
    if n_max <= 0 or len(clusters) <= n_max:
        return None
    d_min = np.array([np.min(dist_start[:, np.asarray(c)]) for c in clusters], float)
    bound = np.asarray(gains, float) * np.exp(-lambda_tc * np.where(np.isfinite(d_min), d_min, 1e9))
    return np.sort(np.argsort(-bound, kind="stable")[:n_max])


def prune_route(route: list[int], vis: list[np.ndarray], min_new_ises: int) -> list[int]:
    """Drop the stops of a route that see fewer than ``min_new_ises`` ISEs no earlier kept stop sees.

    The cluster-level pruning leaves redundancy *across* clusters: neighbouring small clusters at
    different heights see the same facade (measured on a Powerplant tour: 34 stops, 8 adding no ISE
    to the stops before them, 20 adding fewer than 5).  The first stop is always kept.

    Parameters
    ----------
    route : list of int
        Viewpoint indices in visiting order.
    vis : list of (n_q,) int
        ISE ids seen from each viewpoint.
    min_new_ises : int
        >= 1.

    Returns
    -------
    list of int
        A subsequence of ``route``.
    """
    if min_new_ises < 1:
        raise ConfigError(f"min_new_ises must be >= 1, got {min_new_ises}")
    seen: set[int] = set()
    kept: list[int] = []
    for q in route:
        ids = set(np.asarray(vis[q]).tolist())
        if not kept or len(ids - seen) >= min_new_ises:
            kept.append(int(q))
            seen |= ids
    return kept


def prune_redundant_viewpoints(clusters: list[np.ndarray], vis: list[np.ndarray]) -> list[np.ndarray]:
    """Keep, per cluster, a greedy set cover of the ISEs its viewpoints see.

    The gain g(U) = |union of C_q| / |C| is unchanged, but the robot no longer
    stops at viewpoints that see nothing the cluster's other viewpoints do not
    already see (merging only joins near-identical poses, so without this a
    facade yields a stop every few decimetres).

    Parameters
    ----------
    clusters : list of (s_k,) int
        Viewpoint indices per cluster.
    vis : list of (n_q,) int
        ISE ids seen from each viewpoint.

    Returns
    -------
    list of (t_k,) int64, t_k <= s_k, sorted
    """
    out = []
    for members in clusters:
        members = [int(q) for q in members]
        sets = {q: set(vis[q].tolist()) for q in members}
        uncovered = set().union(*sets.values()) if sets else set()
        keep = []
        while uncovered:
            # most new ISEs first; ties to the lowest index (deterministic)
            best = max(members, key=lambda q: (len(sets[q] & uncovered), -q))
            gained = sets[best] & uncovered
            if not gained:
                break
            keep.append(best)
            uncovered -= gained
        out.append(np.asarray(sorted(keep) or members[:1], dtype=np.int64))
    return out


@dataclass(frozen=True)
class _Request:
    """What one replan is asked, handed to its stages as one value (fields: the arguments of
    :meth:`MissionPlanner.replan` of the same names, checked)."""

    states: dict
    assign_to: list | None
    own_id: int | None
    excluded_keys: frozenset | set
    committed: dict
    standing: dict


class _Stopwatch:
    def __init__(self, clock) -> None:
        self.clock = clock
        self.stages: dict[str, float] = {}
        self._t = clock() if clock else 0.0

    def lap(self, name: str) -> None:
        if self.clock is None:
            return
        t = self.clock()
        self.stages[name] = self.stages.get(name, 0.0) + (t - self._t)
        self._t = t


def pooled_still_ise(tmap, factor: int, indices: np.ndarray) -> np.ndarray:
    """:func:`still_ise` of ``indices`` (n, 3) on ``pooled_map(tmap, factor)``, pooling only what it reads.

    The UtilityCheck re-checks a few ISEs every tick: pooling the whole map each time would cost a pass
    over it (95 M voxels at 0.1 m on the paper's Powerplant); the box of the voxels grown by one holds
    every neighbour the re-check reads, and its outside counts as empty exactly as the grid's outside.
    """
    idx = np.asarray(indices, np.int64).reshape(-1, 3)
    if len(idx) == 0:
        return np.zeros(0, dtype=bool)
    shape = np.asarray(pooled_spec(tmap.spec, factor).shape, np.int64)
    if np.any((idx < 0) | (idx >= shape)):
        raise InputDataError(f"ISE indices outside the planning grid {tuple(shape.tolist())}")
    lo = np.maximum(idx.min(axis=0) - 1, 0)
    hi = np.minimum(idx.max(axis=0) + 2, shape)
    tsdf, weight, _ = pool_box(tmap, factor, lo, hi)
    return still_ise(tsdf, weight, tmap.config.w_th, idx - lo)


class MissionPlanner:
    """High-level planner over a TSDF map.

    Parameters
    ----------
    spec : GridSpec
        Lattice of the maps it will be given.  With ``planner.voxel_m`` set, the planner works on
        those maps pooled onto a coarser lattice (``self.spec``; :func:`pooled_map`): ISE indices in
        its plans, :meth:`still_ise` and :meth:`record_visit` are on that lattice, while every method
        still takes the map itself.
    tsdf : TsdfConfig
    viewpoints : ViewpointConfig
    planner : PlannerConfig
    camera : CameraConfig
    fleet : dict robot_id -> RobotConfig
    volume_lo_W, volume_hi_W : (3,) float
        Box the robots must stay in.
    floor_z_m : float
        Floor of ground robots.
    declared_free_W : ((3,), (3,)) or None
        Box assumed free although unobserved (the robots' start area: the
        camera's minimum range hides the robots' own surroundings).
    seed : int
    stopwatch : callable or None
        ``() -> float`` seconds, used only to report stage durations.
    teammate_safety_margin_m : float or None
        The TrafficPolicy's ``safety_margin_m`` (None: its default): paths keep standing teammates
        farther than both radii plus this (and ``planner.standing_teammate_slack_m``), see
        ``PlannerConfig.avoid_standing_teammates``.
    """

    def __init__(self, spec: GridSpec, tsdf: TsdfConfig, viewpoints: ViewpointConfig, planner: PlannerConfig,
                 camera: CameraConfig, fleet: dict[int, RobotConfig], volume_lo_W, volume_hi_W, floor_z_m: float,
                 declared_free_W=None, seed: int = 0, stopwatch=None,
                 teammate_safety_margin_m: float | None = None) -> None:
        if teammate_safety_margin_m is None:
            teammate_safety_margin_m = TrafficConfig().safety_margin_m
        if not (teammate_safety_margin_m >= 0 and math.isfinite(teammate_safety_margin_m)):
            raise ConfigError(f"teammate_safety_margin_m must be finite and >= 0, got {teammate_safety_margin_m}")
        #: the map's lattice; the planner's own (``spec``) pools it by ``pool`` voxels a side (PlannerConfig.voxel_m)
        self.map_spec = spec
        self.pool = pool_factor(tsdf, planner.voxel_m)
        self.spec = pooled_spec(spec, self.pool) if self.pool > 1 else spec
        self.map_tsdf_config = tsdf
        self.tsdf_config = pooled_config(tsdf, self.pool) if self.pool > 1 else tsdf
        self.vp_config = viewpoints
        self.config = planner
        self.camera = camera
        self.fleet = dict(fleet)
        self.volume_lo_W = np.asarray(volume_lo_W, float)
        self.volume_hi_W = np.asarray(volume_hi_W, float)
        self.floor_z_m = float(floor_z_m)
        self.declared_free_W = declared_free_W
        self.seed = int(seed)
        self.clock = stopwatch
        self.teammate_safety_margin_m = float(teammate_safety_margin_m)
        self._roadmaps: dict[str, Roadmap] = {}
        self._search = ViewpointSearch(unknown_is_free=planner.unknown_space == "free")
        self._clearance: np.ndarray | None = None
        self._clearance_known: np.ndarray | None = None
        #: robot kind -> (the clearance grid it was built from, the floor-plane collision space of side steps)
        self._ground_free_space: dict[str, tuple] = {}
        #: unknown-is-free flag -> the capped clearance kept between replans
        self._clearance_caches: dict[bool, IncrementalClearance] = {}
        self.n_replans = 0
        #: linear voxel index -> visits of viewpoints planned for that ISE that left it incomplete
        self.visits: dict[int, int] = {}

    # ------------------------------------------------------------------ geometry per kind
    @staticmethod
    def _check_committed(committed, states, assign_to, own_id) -> dict[int, tuple[np.ndarray, float]]:
        if not committed:
            return {}
        out = {}
        for r, (end_W, remaining_m) in committed.items():
            if r not in states:
                raise InputDataError(f"committed robot {r} is not among the robots to plan for ({sorted(states)})")
            if (assign_to is not None and r in assign_to) or r == own_id:
                raise InputDataError(f"robot {r} cannot be both planned for and committed to its path")
            end_W = np.asarray(end_W, np.float64).reshape(-1)
            if end_W.shape != (3,) or not np.isfinite(end_W).all():
                raise InputDataError(f"committed robot {r}: end position must be a finite (3,) vector")
            if not (math.isfinite(remaining_m) and remaining_m >= 0):
                raise InputDataError(f"committed robot {r}: remaining_m must be finite and >= 0, got {remaining_m}")
            out[int(r)] = (end_W, float(remaining_m))
        return out

    def _check_standing(self, standing) -> dict[int, np.ndarray]:
        """``standing`` of :meth:`replan` as robot id -> (3,) float64, or InputDataError."""
        if not standing:
            return {}
        out = {}
        for r, p in standing.items():
            if r not in self.fleet:
                raise InputDataError(f"standing teammate {r} is not in the fleet ({sorted(self.fleet)})")
            p = np.asarray(p, float)
            if p.shape != (3,) or not np.isfinite(p).all():
                raise InputDataError(f"standing teammate {r}: position must be a finite (3,), got {p!r}")
            out[int(r)] = p
        return out

    def _keepout(self, robot_id: int, standing: dict[int, np.ndarray]) -> Keepout | None:
        """The spheres ``robot_id``'s path keeps out of: its standing teammates', both radii plus the margin."""
        others = sorted(r for r in standing if r != robot_id)
        if not self.config.avoid_standing_teammates or not others:
            return None
        margin = self.teammate_safety_margin_m + self.config.standing_teammate_slack_m
        own = self.fleet[robot_id].collision_radius_m
        return Keepout(np.array([standing[r] for r in others]),
                       np.array([own + self.fleet[r].collision_radius_m + margin for r in others]))

    def _kind_radius(self, kind: str) -> float:
        radii = [rc.collision_radius_m for rc in self.fleet.values() if rc.kind == kind]
        return max(radii) if radii else self.vp_config.collision_radius_m

    def _mount(self, kind: str) -> float:
        mounts = [rc.camera_mount_height_m for rc in self.fleet.values() if rc.kind == kind]
        return mounts[0] if mounts else 0.0

    def _view_geometry(self, kind: str) -> ViewGeometry:
        return ViewGeometry(kind, math.radians(self.camera.hfov_deg), math.radians(self.camera.vfov_deg),
                            self.camera.min_range_m, self.camera.max_range_m, self._kind_radius(kind),
                            self.floor_z_m, self._mount(kind), self.camera.pitch_for(kind))

    def _volume_lo(self, kind: str) -> np.ndarray:
        """Lowest corner of the volume a robot's centre may occupy: a UAV keeps its collision radius
        above the ground plane, seen or not (measured: with the volume's floor as the bound, a UAV
        under an overhang, where the floor was never observed, flew down to 0.75 m, radius 1 m)."""
        lo = self.volume_lo_W.copy()
        if kind == "uav":
            lo[2] = max(lo[2], min(self.floor_z_m + self._kind_radius(kind), self.volume_hi_W[2]))
        return lo

    def _motion_geometry(self, kind: str) -> MotionGeometry:
        if kind == "uav":
            return MotionGeometry("aerial", self._kind_radius(kind))
        # the body's height band is the ObstacleCheck's (checks.body_z_band): a path the roadmap finds clear
        # must pass that check, or a ground robot re-plans the same blocked path every tick (measured: two
        # UGVs in the test arena covered 100 % by 200 s and went on to 405 s, 172 obstacle stops, planning
        # through low surface below the camera that only the single layer at the camera missed)
        robot = next(rc for rc in self.fleet.values() if rc.kind == kind)
        # the map's voxel, as the ObstacleChecks on the map use, also when planning on a pooled lattice
        z_lo, _ = body_z_band(robot, self.floor_z_m, self.map_tsdf_config.voxel_m)
        body_height = max(self._mount(kind), self.tsdf_config.voxel_m)
        return MotionGeometry("ground", self._kind_radius(kind), floor_z_m=self.floor_z_m,
                              body_height_m=body_height,
                              ground_clearance_m=min(z_lo - self.floor_z_m, body_height))

    # ------------------------------------------------------------------ map-derived grids
    def _clearance_grid(self, tmap, unknown_free: bool | None = None) -> np.ndarray:
        """Clearance over the observed box; everything outside it is unknown, i.e. 0.

        The distance transform runs on the observed box grown by the largest
        collision radius: outside it every voxel is unknown (an obstacle), so
        the result is exact and the cost follows the explored volume, not the grid.
        With ``unknown_space = 'free'`` the clearance is the distance to occupied
        voxels, and the box grows by ``unknown_reach_m`` (beyond it: 0).
        """
        spec = tmap.spec
        w_th = tmap.config.w_th
        bounds = tmap.observed_bounds()
        if bounds is None:
            return np.zeros(spec.shape, dtype=np.float32)
        if unknown_free is None:
            unknown_free = self.config.unknown_space == "free"
        reach_m = max(rc.collision_radius_m for rc in self.fleet.values())
        if unknown_free:
            # unknown counts as free only this far from what was observed: the EDT box stays bounded
            reach_m = max(reach_m, self.config.unknown_reach_m)
        pad = int(math.ceil(reach_m / spec.voxel_m)) + 2
        lo = np.maximum(np.asarray(bounds[0]) - pad, 0)
        hi = np.minimum(np.asarray(bounds[1]) + pad, np.asarray(spec.shape))
        if self.declared_free_W is not None:
            f_lo = np.clip(spec.world_to_index(np.asarray(self.declared_free_W[0])[None])[0], 0, spec.shape)
            f_hi = np.clip(spec.world_to_index(np.asarray(self.declared_free_W[1])[None])[0] + 1, 0, spec.shape)
            lo, hi = np.minimum(lo, np.maximum(f_lo - pad, 0)), np.maximum(hi, np.minimum(f_hi + pad, spec.shape))
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        tsdf, weight, hits = tmap.tsdf[box], tmap.weight[box], tmap.hits[box]
        if self.declared_free_W is not None:
            # declared free: unknown voxels of the start box count as observed free space
            tsdf, weight = tsdf.copy(), weight.copy()
            sl = tuple(slice(max(a - o, 0), max(b - o, 0)) for a, b, o in zip(f_lo, f_hi, lo))
            unknown = weight[sl] < w_th
            tsdf[sl][unknown] = tmap.config.truncation_m
            weight[sl][unknown] = w_th
        # known free (unknown voxels are obstacles): from the known-free weight, not W_th
        w_known = w_th if unknown_free else self.known_free_weight(tmap)
        free_box = free_cells(tsdf, weight, w_known, unknown_is_obstacle=not unknown_free,
                              rule=self.motion_rule(tmap), hits=hits)
        if not self.config.incremental_clearance:
            out = np.zeros(spec.shape, dtype=np.float32)
            out[box] = clearance_from_free(free_box, spec.voxel_m)
            return out
        # on the whole lattice, the outside of the box non-free (as the box's walls were): the box may
        # grow and the cache still recomputes only around what changed
        cache = self._clearance_caches.get(unknown_free)
        if cache is None:
            radius = max([rc.collision_radius_m for rc in self.fleet.values()] + [self.vp_config.collision_radius_m])
            cache = self._clearance_caches[unknown_free] = IncrementalClearance(radius + 3 * spec.voxel_m)
        free = np.zeros(spec.shape, dtype=bool)
        free[box] = free_box
        # read-only and copied on write by the cache: the roadmap and the TrafficPolicy keep this grid
        # while the cache moves on
        return cache.compute(free, spec.voxel_m, (spec.origin_W, spec.voxel_m, spec.shape))

    def known_free_weight(self, tmap) -> float:
        """Weight from which an observed voxel of ``tmap`` without surface evidence is known free for motion.

        W_th (Table II) with ``unknown_space = 'obstacle'`` (every path stays in known free space) or
        without ``known_free_min_weight``; else the lower of the two.
        """
        w_th = float(tmap.config.w_th)
        kfw = self.config.known_free_min_weight
        if self.config.unknown_space != "free" or kfw is None:
            return w_th
        return min(w_th, float(kfw))

    def motion_rule(self, tmap) -> MotionRule:
        """Which voxels of ``tmap`` (a TsdfMap: its W_th, voxel and truncation) are obstacles for motion:
        the one rule of the clearance, the ObstacleChecks (robots and base station) and the side steps.

        Surface evidence from ``obstacle_min_weight`` (never above W_th) within ``obstacle_max_phi_vox``
        voxels in front of the surface, and ``obstacle_min_hits`` returns where phi is below
        ``obstacle_hits_max_phi_trunc`` truncations (at exactly 1 truncation every voxel with returns
        counts: phi never exceeds the cap, so "below the cap" would drop those seen free all the way),
        or ``obstacle_hits_always`` returns wherever.
        """
        cfg = self.config
        frac = float(cfg.obstacle_hits_max_phi_trunc)
        return MotionRule(min(float(cfg.obstacle_min_weight), float(tmap.config.w_th)),
                          float(cfg.obstacle_max_phi_vox) * float(tmap.spec.voxel_m), int(cfg.obstacle_min_hits),
                          math.inf if frac >= 1.0 else frac * float(tmap.truncation_m), int(cfg.obstacle_hits_always))

    def is_free_fn(self, robot_id: int, start_W=None):
        """``point_W -> bool`` against the last clearance grid (for the TrafficPolicy's evasion).

        Known free space only, also when paths may cross unknown space: a side step is not a planned
        segment the camera looks along.  UAVs: the point keeps the radius (3-D clearance).  Ground
        robots: the point, and the straight move from ``start_W`` when given, keep the radius on the
        floor plane, obstacles in the body's height band (the roadmap's rule; the 3-D clearance of a
        point on the floor is the floor's distance, which refused every side step of every ground robot).
        """
        clearance = self._clearance_known if self._clearance_known is not None else self._clearance
        if clearance is None:
            return None
        radius = self.fleet[robot_id].collision_radius_m
        spec = self.spec
        kind = self.fleet[robot_id].kind
        if kind != "uav":
            return self._ground_is_free_fn(kind, clearance, start_W)

        def is_free(p) -> bool:
            idx = spec.world_to_index(np.asarray(p, float)[None])[0]
            if np.any(idx < 0) or np.any(idx >= np.asarray(spec.shape)):
                return False
            return bool(clearance[tuple(idx)] >= radius)
        return is_free

    def _ground_is_free_fn(self, kind: str, clearance: np.ndarray, start_W):
        cached = self._ground_free_space.get(kind)
        if cached is None or cached[0] is not clearance:
            # built once per clearance grid (a replan), on the first side step asked for
            cs = collision_space(clearance, self.spec, self._motion_geometry(kind),
                                 (self._volume_lo(kind), self.volume_hi_W), declared_free_W=self.declared_free_W)
            cached = self._ground_free_space[kind] = (clearance, cs)
        cs = cached[1]
        start = None if start_W is None else cs.project(np.asarray(start_W, float))

        def is_free(p) -> bool:
            q = cs.project(np.asarray(p, float))
            if not bool(points_valid(cs, q)[0]):
                return False
            return start is None or bool(segments_valid(cs, start, q)[0])
        return is_free

    def planning_map(self, tmap):
        """``tmap`` (on the map's lattice) on the planner's lattice: itself, or pooled (a new map)."""
        if self.pool == 1:
            return tmap
        self._check_map_lattice(tmap)
        return pooled_map(tmap, self.pool)

    def _check_map_lattice(self, tmap) -> None:
        if tmap.spec != self.map_spec:
            raise InputDataError(f"map lattice {tmap.spec} is not the planner's map lattice {self.map_spec}")

    def still_ise(self, tmap, indices: np.ndarray) -> np.ndarray:
        """Which of ``indices`` (n, 3, on the planner's lattice) are still ISEs in ``tmap`` (the map)."""
        if len(indices) == 0:
            return np.zeros(0, dtype=bool)
        idx = np.asarray(indices)
        if self.pool == 1:
            return still_ise(tmap.tsdf, tmap.weight, tmap.config.w_th, idx)
        self._check_map_lattice(tmap)
        return pooled_still_ise(tmap, self.pool, idx)

    def record_visit(self, tmap, ise_indices: np.ndarray) -> int:
        """A robot captured a frame at a viewpoint planned for ``ise_indices`` (n, 3).

        Those still ISEs in ``tmap`` count one failed visit; after
        ``max_visits_per_ise`` they are left out of planning (C_rem).

        Returns
        -------
        int
            How many of them are still incomplete.
        """
        idx = np.asarray(ise_indices, dtype=np.int64).reshape(-1, 3)
        if len(idx) == 0:
            return 0
        return self._count_visit(idx, self.still_ise(tmap, idx))

    def _count_visit(self, idx: np.ndarray, alive: np.ndarray) -> int:
        for lin in np.ravel_multi_index(idx[alive].T, self.spec.shape).tolist():
            self.visits[lin] = self.visits.get(lin, 0) + 1
        return int(alive.sum())

    def _given_up(self, ises: np.ndarray, shape) -> np.ndarray:
        if not self.visits or len(ises) == 0:
            return np.zeros(len(ises), dtype=bool)
        lin = np.ravel_multi_index(ises.T.astype(np.int64), shape)
        limit = self.config.max_visits_per_ise
        return np.fromiter((self.visits.get(int(v), 0) >= limit for v in lin), bool, len(lin))

    # ------------------------------------------------------------------ the replan
    def replan(self, tmap, states: dict[int, tuple[np.ndarray, float]], *, assign_to=None, own_id: int | None = None,
               excluded_keys=frozenset(), committed=None, standing=None, now_s: float = 0.0) -> PlanOutcome:
        """Plan paths for the robots in ``states`` on ``tmap``.

        Parameters
        ----------
        tmap : TsdfMap
            The map, or the map already on the planning lattice (:meth:`planning_map`: a caller that
            replans twice on one map pools it once).
        states : dict robot_id -> (position_W (3,), yaw_rad)
            Every robot the allocation must consider (dist-TSGA: teammates too).
        assign_to : list of robot ids or None
            Robots that receive a path (NNB: the idle ones); None = all.
        own_id : int or None
            dist-TSGA: plan as robot ``own_id`` and return only its path.
        excluded_keys : set of int
            Viewpoint keys already being visited (NNB: by busy robots).
        committed : dict robot_id -> (end_position_W (3,), remaining_m) or None
            Robots busy with a path, modelled where that path ends and that much further away: the
            TSGA greedy (and dist-TSGA) then allocates to them too, so that the robots being planned for
            leave what a busy teammate will reach first after its path; only ``assign_to``'s shares
            are returned.  Keys must be in ``states`` and not in ``assign_to``.  With
            ``busy_robots = 'ignored'`` and with NNB (the baseline plans the idle robots only) these
            robots are left out of the allocation.
        standing : dict robot_id -> position_W (3,) or None
            Teammates standing still now (idle, dwelling, waiting): the low-level path of every other
            robot keeps out of a sphere around each (``PlannerConfig.avoid_standing_teammates``).
            Unknown robot ids are an error; a robot is never kept out of its own sphere.
        """
        if own_id is not None and own_id not in states:
            raise InputDataError(f"own_id {own_id} is not among the robots to plan for ({sorted(states)})")
        committed = self._check_committed(committed, states, assign_to, own_id)
        standing = self._check_standing(standing)
        if committed and (self.config.busy_robots == "ignored" or self.config.kind == "nnb"):
            # the greedy runs over the robots planned for: centralized, assign_to (the busy robots stay in
            # ``states``, as before); dist-TSGA, whoever is in ``states``
            if own_id is not None:
                states = {r: s for r, s in states.items() if r not in committed}
            committed = {}
        sw = _Stopwatch(self.clock)
        self.n_replans += 1
        if self.pool > 1 and tmap.spec != self.spec:
            tmap = self.planning_map(tmap)
            sw.lap("pool")
        cfg, w_th = self.config, tmap.config.w_th
        stats: dict = {"stage_s": sw.stages}
        bounds = tmap.observed_bounds()
        if bounds is None:
            return PlanOutcome({}, False, "map empty", 0, 0, stats)
        lo = np.maximum(np.asarray(bounds[0]) - 2, 0)
        hi = np.minimum(np.asarray(bounds[1]) + 2, np.asarray(tmap.spec.shape))
        ises = extract_ises(tmap.tsdf, tmap.weight, w_th, lo, hi)
        dirs, ok = ise_directions(tmap.tsdf, tmap.weight, w_th, ises)
        given_up = self._given_up(ises, tmap.spec.shape)
        ok &= ~given_up
        #: the ISEs to plan for if the floor's are held back and nothing else is reachable
        ok_with_floor = None
        if cfg.ignore_floor_ises:
            floor = floor_only_ises(tmap, ises, self.floor_z_m)
            # floor ISEs wait until nothing else is left (at start-up, coarse maps may show nothing else)
            if (ok & ~floor).any() and (ok & floor).any():
                ok_with_floor = ok.copy()
                ok &= ~floor
                stats["n_ises_floor"] = int(floor.sum())
        stats["n_ises_given_up"] = int(given_up.sum())
        sw.lap("ises")
        stats["n_ises"] = n_ise = int(len(ises))
        if n_ise < cfg.min_ises:
            return PlanOutcome({}, True, "no ISE left", n_ise, 0, stats)
        clearance = self._clearance_grid(tmap)
        # planning through unknown space: steep climbs must still stay in known free space (see roadmap)
        self._clearance_known = self._clearance_grid(tmap, unknown_free=False) if self._search.unknown_is_free \
            else None
        self._clearance = clearance
        sw.lap("clearance")

        req = _Request(states, assign_to, own_id, excluded_keys, committed, standing)
        paths, reachable_ises, stuck_kinds, escaping = self._plan_kinds(tmap, req, ises, dirs, ok, clearance, stats,
                                                                        sw)
        if not reachable_ises.any() and not stuck_kinds and not escaping and ok_with_floor is not None:
            # the ISEs that are not the floor's have no viewpoint any robot reaches: now the floor's turn
            # (measured: a distributed mission on the test scene ended at 80 s with 5 such ISEs and 152 of
            # the floor waiting); the ISEs and the clearance stay, the later stages run again
            stats["floor_fallback"] = True
            for key in [k for k in stats if k.startswith(("n_viewpoints_", "n_clusters_"))]:
                del stats[key]   # the first pass's, per kind: the second pass sets its own
            paths, reachable_ises, stuck_kinds, escaping = self._plan_kinds(tmap, req, ises, dirs, ok_with_floor,
                                                                            clearance, stats, sw)
        n_reach = int(reachable_ises.sum())
        stats["n_ises_reachable"] = n_reach
        stats["n_clusters"] = sum(len(p.clusters) for p in paths.values())
        if n_reach == 0:
            if stuck_kinds:
                stats["stuck_kinds"] = stuck_kinds
                return PlanOutcome(paths, False, "no robot can join the roadmap from where it is"
                                   + (": moving back onto it" if paths else ""), n_ise, 0, stats)
            if escaping:
                # what the robots on the islands could reach is not what the team can: not complete yet
                return PlanOutcome(paths, False, "off the roadmap's main part: moving back onto it", n_ise, 0, stats)
            return PlanOutcome({}, True, "no reachable ISE left (remaining incomplete surface)", n_ise, 0, stats)
        return PlanOutcome(paths, False, "planned", n_ise, n_reach, stats)

    def _plan_kinds(self, tmap, req: _Request, ises, dirs, ok, clearance, stats: dict, sw: _Stopwatch):
        """The stages after the ISEs, per robot kind: viewpoints of the ISEs ``ok`` selects, gains, roadmap,
        distances, clusters, allocation, paths.

        Returns ``(paths, reachable_ises (n_ise,) bool, stuck_kinds, escaping robot ids)``.
        """
        states, assign_to, own_id, committed = req.states, req.assign_to, req.own_id, req.committed
        excluded_keys = req.excluded_keys
        cfg, w_th = self.config, tmap.config.w_th
        n_ise = len(ises)
        # dist-TSGA keeps only its own path: teammates of another kind would be planned for nothing
        kinds = [self.fleet[own_id].kind] if own_id is not None else sorted({self.fleet[r].kind for r in states})
        paths: dict[int, PlannedPath] = {}
        reachable_ises = np.zeros(n_ise, dtype=bool)
        stuck_kinds: list[str] = []
        #: robots sent off a roadmap island this replan (they plan nothing from it)
        escaping: set[int] = set()
        for kind in kinds:
            robots = sorted(r for r in states if self.fleet[r].kind == kind)
            vps = generate_viewpoints(ises[ok], dirs[ok], tmap.spec, tmap.tsdf, tmap.weight, w_th, self.vp_config,
                                      self._view_geometry(kind), self._volume_lo(kind), self.volume_hi_W, clearance,
                                      search=self._search)
            vps = merge_viewpoints(vps, self.vp_config.merge_eps_m, self.vp_config.merge_min_abs_cos)
            sw.lap("viewpoints")
            stats[f"n_viewpoints_{kind}"] = len(vps)
            if len(vps) == 0:
                continue
            keys = viewpoint_keys(tmap.spec, vps.position_W, vps.yaw_rad)
            if excluded_keys:
                keep = ~np.isin(keys, np.fromiter(excluded_keys, np.int64))
                vps, keys = vps.take(keep), keys[keep]
            hfov, vfov = math.radians(self.camera.hfov_deg), math.radians(self.camera.vfov_deg)
            # the gain counts only the ISEs in play (``ok``): given-up ones (C_rem) and floor ISEs held back
            # would make a viewpoint worth a visit that can change nothing. Measured: a single UAV (NNB, seed
            # 1) was sent 670 times in 1400 s to the viewpoint where it stood, whose 46 ISEs had been
            # given up after 2 visits and were counted 44-84 times
            in_play = np.flatnonzero(ok)
            indptr, ids = visible_ises(vps.camera_position_W, vps.yaw_rad, vps.pitch_rad, ises[in_play], tmap.tsdf,
                                       tmap.weight, w_th, tmap.spec, hfov, vfov, self.camera.min_range_m,
                                       self.camera.max_range_m, unknown_occludes=not self._search.unknown_is_free)
            ids = in_play[ids]
            sees = np.diff(indptr) > 0
            sw.lap("gains")
            if not sees.any():
                continue
            rows = np.flatnonzero(sees)
            vps, keys = vps.take(rows), keys[rows]
            vis = [ids[indptr[i]:indptr[i + 1]] for i in rows]
            roadmap = self._roadmap(kind, clearance, tmap.spec)
            sw.lap("roadmap")
            robot_pos = np.array([committed[r][0] if r in committed else states[r][0] for r in robots], float)
            # viewpoint-to-viewpoint lengths are searched for only where used: cut-off searches for the
            # clustering, the sub-matrix of the clusters the allocation considers (clusters_bounded)
            vp_dist = ViewpointDistances.of(roadmap, vps.position_W)
            dist_start = roadmap.shortest_paths_from(robot_pos, vps.position_W)
            for i, r in enumerate(robots):
                if r in committed:
                    dist_start[i] += committed[r][1]
            sw.lap("distances")
            # a robot that joins only an island of the roadmap plans nothing from it when a way onto the
            # main part keeps its radius: the island's odd viewpoint next to it would hold it there (a UAV
            # re-planned every 4 s for 75 minutes to where it already was)
            on_main = roadmap.joins_main(robot_pos)
            for i in np.flatnonzero(~on_main):
                r = robots[i]
                if (assign_to is not None and r not in assign_to) or (own_id is not None and r != own_id):
                    continue
                back = self._escape_path(r, states[r], roadmap.known_free_escape_to_main(states[r][0]))
                if back is not None:
                    paths[r] = back
                    escaping.add(r)
                    dist_start[i] = np.inf
            if own_id is not None and own_id in escaping:
                continue  # dist-TSGA keeps only its own path, which is the escape
            reachable = np.isfinite(dist_start).any(axis=0)
            if not reachable.any():
                if not on_main.any() and not all(r in escaping for r in robots):
                    # the robots, not the ISEs, are cut off: that does not make the surface complete
                    stuck_kinds.append(kind)
                    # the last resort (the known-free escape was tried above)
                    cut_off = [r for i, r in enumerate(robots) if not on_main[i] and r not in paths
                               and (assign_to is None or r in assign_to) and (own_id is None or r == own_id)]
                    paths.update(self._escape_paths(roadmap, cut_off, states))
                continue
            r_rows = np.flatnonzero(reachable)
            vps, keys = vps.take(r_rows), keys[r_rows]
            vis = [vis[i] for i in r_rows]
            vp_dist = vp_dist.take(r_rows)
            dist_start = dist_start[:, r_rows]
            max_diam = cfg.cluster_diameter_factor * cfg.d_v_max_m or None
            clusters = vp_dist.cluster(cfg.d_v_m, cfg.d_v_max_m, max_cluster_diameter_m=max_diam)
            stats[f"n_clusters_{kind}"] = len(clusters)
            vis_indptr = np.concatenate([[0], np.cumsum([len(v) for v in vis])]).astype(np.int64)
            vis_ids = np.concatenate(vis).astype(np.int64) if vis else np.zeros(0, np.int64)
            gains = cluster_gains(vis_indptr, vis_ids, clusters, n_ise)
            if cfg.min_cluster_gain > 0:
                worth = np.flatnonzero(np.asarray(gains) >= cfg.min_cluster_gain)
                stats[f"n_clusters_below_gain_{kind}"] = len(clusters) - len(worth)
                clusters = [clusters[c] for c in worth]
                gains = np.asarray(gains)[worth]
            # ISEs no kept cluster sees are not worth a visit: when none is left the mission ends
            for c in clusters:
                for v in c:
                    reachable_ises[vis[v]] = True
            if not clusters:
                continue
            if cfg.prune_redundant_viewpoints:
                clusters = prune_redundant_viewpoints(clusters, vis)
            sw.lap("clusters")
            allocation = self._allocate(kind, robots, robot_pos, dist_start, vp_dist, vps, clusters, gains,
                                        assign_to, own_id, committed)
            sw.lap("allocation")
            for r, vp_seq, cl_seq, utility in allocation:
                if r in paths:  # escaping from an island (its start row was cut)
                    continue
                if cfg.route_min_new_ises > 0:
                    vp_seq = prune_route(vp_seq, vis, cfg.route_min_new_ises)
                if cfg.horizon_clusters > 0 and len(cl_seq) > cfg.horizon_clusters:
                    head = set(np.concatenate([np.asarray(clusters[c]) for c in cl_seq[:cfg.horizon_clusters]])
                               .tolist())
                    vp_seq = [v for v in vp_seq if v in head]
                    cl_seq = cl_seq[:cfg.horizon_clusters]
                planned, unreachable, n_kept_out = self._expand(roadmap, states[r], r, vps, keys, vis, ises, vp_seq,
                                                                cl_seq, utility, self._keepout(r, req.standing))
                if n_kept_out > 0:
                    stats["n_viewpoints_kept_out"] = stats.get("n_viewpoints_kept_out", 0) + n_kept_out
                elif n_kept_out < 0:
                    stats["n_routes_through_standing"] = stats.get("n_routes_through_standing", 0) + 1
                for v in unreachable:
                    # no low-level path after all: a failed visit, so that the ISE cannot trap the mission
                    # (``tmap`` is already on the planning lattice here: no second pooling)
                    idx = np.asarray(ises[vis[v]], np.int64).reshape(-1, 3)
                    if len(idx):
                        self._count_visit(idx, still_ise(tmap.tsdf, tmap.weight, w_th, idx))
                if (planned.viewpoint_keys >= 0).any():
                    paths[r] = planned
            sw.lap("paths")
        return paths, reachable_ises, stuck_kinds, escaping

    # ------------------------------------------------------------------ pieces
    def _roadmap(self, kind: str, clearance: np.ndarray, spec: GridSpec) -> Roadmap:
        rm = self._roadmaps.get(kind)
        box = (self._volume_lo(kind), self.volume_hi_W)
        if rm is None:
            rc = RoadmapConfig(seed=self.seed + (0 if kind == "uav" else 1),
                               max_new_per_update=self.config.roadmap_samples)
            # segments through unknown space must lie in the camera's view (it faces the way it flies)
            half = math.radians(self.camera.vfov_deg) / 2.0 - self._search.fov_margin_rad
            pitch = self.camera.pitch_for(kind)
            rm = Roadmap(clearance, spec, self._motion_geometry(kind), box, rc, declared_free_W=self.declared_free_W,
                         clearance_known_m=self._clearance_known,
                         unknown_elevation_window_rad=(pitch - half, pitch + half))
            self._roadmaps[kind] = rm
        else:
            rm.update(clearance, spec, declared_free_W=self.declared_free_W, clearance_known_m=self._clearance_known)
        return rm

    def _allocate(self, kind, robots, robot_pos, dist_start, vp_dist, vps: Viewpoints, clusters, gains,
                  assign_to, own_id, committed, _pruned: bool = False):
        """Returns [(robot_id, viewpoint sequence, cluster sequence, utility)].

        ``vp_dist`` is a :class:`ViewpointDistances` of ``vps``; the allocation gets the exact
        sub-matrix among the viewpoints of ``clusters`` (renumbered, sequences mapped back).
        """
        cfg = self.config
        keep = None if _pruned else clusters_worth_allocating(dist_start, clusters, gains, cfg.lambda_tc,
                                                              cfg.allocation_max_clusters)
        if keep is not None:
            # allocate over the clusters that can matter; cluster ids come back in the caller's numbering
            sub = self._allocate(kind, robots, robot_pos, dist_start, vp_dist, vps, [clusters[c] for c in keep],
                                 np.asarray(gains)[keep], assign_to, own_id, committed, _pruned=True)
            return [(r, vs, [int(keep[c]) for c in cs], u) for r, vs, cs, u in sub]
        # only the clusters' viewpoints matter: their distances are computed now, in a local numbering
        members = np.unique(np.concatenate([np.asarray(c, np.int64) for c in clusters])) if clusters \
            else np.zeros(0, np.int64)
        dist_vp = vp_dist.among(members)
        dist_start = dist_start[:, members]
        vps = vps.take(members)
        clusters = [np.searchsorted(members, np.asarray(c, np.int64)).astype(np.int64) for c in clusters]
        inputs = [alloc.RobotPlanningInput(robot_id=r, start_dist=dist_start[i], lambda_tc=cfg.lambda_tc,
                                           lambda_ic=cfg.lambda_ic, start_position_W=robot_pos[i])
                  for i, r in enumerate(robots)]
        backend = cfg.tsp_backend
        chosen = [i for i, r in enumerate(robots) if assign_to is None or r in assign_to]
        if not chosen:
            return []
        if cfg.kind == "nnb":
            plans = alloc.nnb([inputs[i] for i in chosen], clusters, gains, dist_vp, backend=backend,
                              seed=self.seed).plans
        elif own_id is not None:
            if own_id not in robots:
                return []
            plans = [alloc.dist_tsga(robots.index(own_id), inputs, clusters, vps.position_W, gains, dist_vp,
                                     backend=backend, seed=self.seed, marginal_tsp=cfg.marginal_tsp,
                                     first_cluster=cfg.first_cluster)]
        else:
            # committed (busy) teammates take part in the greedy; their shares are not sent (they keep their paths)
            team = [i for i, r in enumerate(robots) if i in chosen or r in committed]
            plans = alloc.tsga([inputs[i] for i in team], clusters, vps.position_W, gains, dist_vp,
                               backend=backend, seed=self.seed, marginal_tsp=cfg.marginal_tsp,
                               finalise=[team.index(i) for i in chosen], first_cluster=cfg.first_cluster).plans
        out = []
        for plan in plans:
            if own_id is not None and plan.robot_id != own_id:
                continue
            if assign_to is not None and plan.robot_id not in assign_to:
                continue
            if len(plan.viewpoint_sequence) == 0:
                continue
            out.append((plan.robot_id, members[np.asarray(plan.viewpoint_sequence, np.int64)].tolist(),
                        list(plan.clusters), float(plan.utility)))
        return out

    def _expand(self, roadmap: Roadmap, state, robot_id: int, vps: Viewpoints, keys, vis, ises, vp_seq, cl_seq,
                utility, keepout: Keepout | None = None) -> tuple[PlannedPath, list[int], int]:
        """Low-level path through the viewpoint sequence with the roadmap.

        Returns the path, the viewpoints no path reaches, and how many viewpoints were left out
        because only a way through a standing teammate's sphere (``keepout``) reaches them (-1: all
        that were reachable, so the route was planned without the spheres).
        """
        if keepout is not None:
            planned, unreachable, kept_out = self._expand_route(roadmap, state, robot_id, vps, keys, vis, ises,
                                                                vp_seq, cl_seq, utility, keepout)
            if (planned.viewpoint_keys >= 0).any() or not kept_out:
                return planned, unreachable, len(kept_out)
            # nothing of the route is reachable around the teammates: the plain route, and the TrafficPolicy
            # (-1: the caller counts the fallback)
        planned, unreachable, _ = self._expand_route(roadmap, state, robot_id, vps, keys, vis, ises, vp_seq, cl_seq,
                                                     utility, None)
        return planned, unreachable, -1 if keepout is not None else 0

    def _expand_route(self, roadmap: Roadmap, state, robot_id: int, vps: Viewpoints, keys, vis, ises, vp_seq,
                      cl_seq, utility, keepout: Keepout | None) -> tuple[PlannedPath, list[int], list[int]]:
        rc = self.fleet[robot_id]
        start = np.asarray(state[0], float)
        pts = [start]
        vkeys = [-1]
        yaws = [float(state[1])]
        vises = [np.zeros((0, 3), np.int32)]
        cur = start
        unreachable = []
        kept_out = []
        for v in vp_seq:
            goal = vps.position_W[v]
            seg = roadmap.path(cur, goal, keepout=keepout)
            # not a failed visit: the teammate will move on (and once a stop was skipped, the next is searched
            # for from an earlier point than the plain route would use)
            if seg is None and keepout is not None and (kept_out or roadmap.path(cur, goal) is not None):
                kept_out.append(v)
                continue
            if seg is None:
                unreachable.append(v)
                continue
            for p in seg[1:-1]:
                pts.append(p)
                vkeys.append(-1)
                yaws.append(math.nan)
                vises.append(np.zeros((0, 3), np.int32))
            pts.append(goal)
            vkeys.append(int(keys[v]))
            yaws.append(float(vps.yaw_rad[v]))
            vises.append(np.asarray(ises[vis[v]], np.int32))
            cur = goal
        wps = np.asarray(pts, float)
        yaw_arr = np.asarray(yaws, float)
        # plain waypoints: no yaw to hold (nan would leak into messages)
        yaw_arr = np.where(np.isnan(yaw_arr), 0.0, yaw_arr)
        seg_len = np.r_[0.0, np.linalg.norm(np.diff(wps, axis=0), axis=1)] if len(wps) else np.zeros(0)
        dwell = np.where(np.asarray(vkeys) >= 0, rc.viewpoint_dwell_s, 0.0)
        eta = np.cumsum(seg_len / rc.nominal_speed_mps + dwell)
        return PlannedPath(wps, np.asarray(vkeys, np.int64), yaw_arr, eta, vises, list(cl_seq),
                           float(seg_len.sum()), float(utility),
                           segment_known_free=self._segments_known_free(roadmap, wps)), unreachable, kept_out

    def _escape_paths(self, roadmap: Roadmap, robot_ids, states) -> dict[int, PlannedPath]:
        """Last-resort escapes (:meth:`Roadmap.escape_to_roadmap`; the known-free one was tried already)
        of each of ``robot_ids`` that has one."""
        out = {}
        for r in robot_ids:
            back = self._escape_path(r, states[r], roadmap.escape_to_roadmap(states[r][0], known_free_first=False))
            if back is not None:
                out[r] = back
        return out

    def _escape_path(self, robot_id: int, state, wps) -> PlannedPath | None:
        """The viewpoint-less path along an escape's waypoints ``wps`` (k, 3) from ``state`` (None if none)."""
        if wps is None:
            return None
        k = len(wps)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wps, axis=0), axis=1))])
        speed = self.fleet[robot_id].nominal_speed_mps
        yaw = float(state[1])
        return PlannedPath(wps, np.full(k, -1, np.int64), np.full(k, yaw), cum / speed,
                           [np.zeros((0, 3), np.int32) for _ in range(k)], [], float(cum[-1]),
                           segment_known_free=np.arange(k) == 0, escape=True)

    @staticmethod
    def _segments_known_free(roadmap: Roadmap, waypoints_W: np.ndarray) -> np.ndarray:
        """(k,) bool: segment ``i-1 -> i`` is valid when unknown voxels count as obstacles (entry 0 True).

        Without planning through unknown space every valid segment is in known free space.  The first
        segment gets the roadmap's escape next to the robot's start, as :meth:`Roadmap.path` allowed it.
        """
        k = len(waypoints_W)
        out = np.ones(k, dtype=bool)
        cs = roadmap.cs
        if k < 2 or cs.clearance_known is None:
            return out
        known = cs.known_only()
        pts = known.project(waypoints_W)
        esc = np.where(known.voxel_clearance(pts) >= known.radius_m, 0.0, roadmap.escape_m)
        esc_a = np.zeros(k - 1)
        esc_a[0] = esc[0]
        out[1:] = segments_valid(known, pts[:-1], pts[1:], esc_a, np.zeros(k - 1))
        return out
