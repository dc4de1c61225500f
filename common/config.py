"""Typed configuration, one frozen dataclass per concern.

Configs are built once at the entry point (defaults of the scene profile,
then a TOML/YAML file, then command-line overrides), validated in
``__post_init__`` and logged with their effective values.  Nothing below the
entry point reads a file or an environment variable: components receive the
config object they need.

Defaults are Table II of the reference paper (Powerplant column) unless a
scene profile says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Any

from fleetscan.common.errors import ConfigError
from fleetscan.common.geometry import CameraIntrinsics


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass(frozen=True)
class CameraConfig:
    """Forward-facing depth camera (Table II)."""

    hfov_deg: float = 90.0
    vfov_deg: float = 60.0
    focal_px: float = 376.0
    min_range_m: float = 1.6
    max_range_m: float = 8.0
    #: height of the optical centre above the body origin (ground robots: above the floor)
    mount_height_m: float = 0.0
    #: fixed tilt of a UAV's camera, positive up (ground robots' cameras are level: :meth:`pitch_for`)
    pitch_rad: float = 0.0

    def __post_init__(self) -> None:
        _require(0 < self.hfov_deg < 180 and 0 < self.vfov_deg < 180, f"camera FOV out of (0, 180): {self.hfov_deg} x {self.vfov_deg}")
        _require(self.focal_px > 0, f"focal_px must be > 0, got {self.focal_px}")
        _require(0 <= self.min_range_m < self.max_range_m and math.isfinite(self.max_range_m),
                 f"camera range must satisfy 0 <= min < max < inf, got [{self.min_range_m}, {self.max_range_m}]")
        _require(math.isfinite(self.pitch_rad) and abs(self.pitch_rad) < math.pi / 2,
                 f"camera pitch_rad must be in (-pi/2, pi/2), got {self.pitch_rad}")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_fov(self.hfov_deg, self.vfov_deg, self.focal_px)

    def pitch_for(self, kind: str) -> float:
        """The camera tilt (rad, positive up) of a robot of ``kind``: ``pitch_rad`` on a UAV, 0 on a ground
        robot (its viewpoints assume a level camera; one config serves a mixed fleet)."""
        if kind not in ("uav", "ugv"):
            raise ConfigError(f"robot kind must be 'uav' or 'ugv', got {kind!r}")
        return float(self.pitch_rad) if kind == "uav" else 0.0


@dataclass(frozen=True)
class StereoNoiseConfig:
    """Stereo depth noise of Sect. VII-2: sigma(z) = |e_d| z^2 / (f B), then a 3 x 3 blur."""

    enabled: bool = True
    disparity_error_px: float = 0.1
    baseline_m: float = 0.11
    blur_kernel_px: int = 3

    def __post_init__(self) -> None:
        _require(self.disparity_error_px >= 0, "disparity_error_px must be >= 0")
        _require(self.baseline_m > 0, "baseline_m must be > 0")
        _require(self.blur_kernel_px >= 1 and self.blur_kernel_px % 2 == 1, "blur_kernel_px must be odd and >= 1")


@dataclass(frozen=True)
class PoseDriftConfig:
    """Odometry drift proportional to the distance travelled (Sect. VIII)."""

    enabled: bool = False
    #: standard deviation of the position random walk per metre travelled
    position_sigma_per_m: float = 0.01
    #: standard deviation of the yaw random walk per metre travelled
    yaw_sigma_rad_per_m: float = 0.002

    def __post_init__(self) -> None:
        _require(self.position_sigma_per_m >= 0 and self.yaw_sigma_rad_per_m >= 0, "drift sigmas must be >= 0")


@dataclass(frozen=True)
class TsdfConfig:
    """TSDF map (Sect. V-A)."""

    voxel_m: float = 0.3
    #: truncation distance in voxels (phi is clipped to +-truncation_vox * voxel_m)
    truncation_vox: float = 3.0
    #: known / unknown threshold W_th on the accumulated weight
    w_th: float = 0.3
    #: smallest weight a voxel needs to take part in the mesh (see mapping.mesh for why it differs from w_th)
    mesh_min_weight: float = 0.01
    #: ``+inf`` depth pixels (nothing within range) clear the ray up to the maximum range
    clear_free_space_on_miss: bool = True

    def __post_init__(self) -> None:
        _require(self.voxel_m > 0 and math.isfinite(self.voxel_m), f"voxel_m must be > 0, got {self.voxel_m}")
        _require(self.truncation_vox >= 1.0, f"truncation_vox must be >= 1, got {self.truncation_vox}")
        _require(self.w_th > 0, f"w_th must be > 0, got {self.w_th}")
        _require(0 < self.mesh_min_weight, f"mesh_min_weight must be > 0, got {self.mesh_min_weight}")

    @property
    def truncation_m(self) -> float:
        return self.truncation_vox * self.voxel_m


@dataclass(frozen=True)
class ViewpointConfig:
    """ISE viewpoint generation and merging (Sect. V-B)."""

    delta_pose_m: float = 4.7
    #: viewpoints closer than this ...
    merge_eps_m: float = 0.6
    #: ... whose viewing directions satisfy |n_j . n_k| >= this are merged
    merge_min_abs_cos: float = 0.9
    collision_radius_m: float = 1.0

    def __post_init__(self) -> None:
        _require(self.delta_pose_m > 0, "delta_pose_m must be > 0")
        _require(self.merge_eps_m >= 0, "merge_eps_m must be >= 0")
        _require(0 <= self.merge_min_abs_cos <= 1, "merge_min_abs_cos must be in [0, 1]")
        _require(self.collision_radius_m > 0, "collision_radius_m must be > 0")


@dataclass(frozen=True)
class EvalConfig:
    """Ground-truth evaluation (Sect. VII-3)."""

    #: GT points per square metre of (visible) scene surface
    gt_density_per_m2: float = 100.0
    #: coverage tolerance; None = r_v * sqrt(3) / 2 of the map voxel
    e_max_m: float | None = None
    #: a reconstructed point farther than this from the GT surface counts as an outlier (multiple of e_max)
    outlier_factor: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        _require(self.gt_density_per_m2 > 0, "gt_density_per_m2 must be > 0")
        _require(self.e_max_m is None or self.e_max_m > 0, "e_max_m must be > 0")
        _require(self.outlier_factor >= 1, "outlier_factor must be >= 1")


@dataclass(frozen=True)
class RobotConfig:
    """A robot's body: kinematic limits and collision geometry (Table II / VI)."""

    kind: str = "uav"
    nominal_speed_mps: float = 0.5
    max_accel_mps2: float = 0.5
    max_yaw_rate_radps: float = 0.8
    collision_radius_m: float = 1.0
    #: camera height above the body origin (ground robots: above the floor)
    camera_mount_height_m: float = 0.0
    #: seconds of simulated time between two depth frames
    frame_period_s: float = 1.0
    #: depth frames a body dwells for at each viewpoint (one frame period each)
    viewpoint_dwell_frames: int = 1
    #: where the body looks while it moves (sims/bodies.py): 'travel' along every segment; 'known_viewpoint'
    #: at the next viewpoint's yaw on segments the planner found in known free space (along the others)
    yaw_policy: str = "travel"
    #: fly through a viewpoint already faced at its yaw (frame captured in passing) instead of stopping there
    pass_viewpoints: bool = False
    #: 'travel' policy, the last half-turn of the way to a viewpoint: 'keep_ahead' turns to its yaw there
    #: only on known free segments, keeping the way ahead within 30 deg on those that cross unknown space
    #: (and turning on the spot first where the yaw is further off: sims/bodies.py); 'viewpoint' turns to
    #: it on every segment, which is unsafe: a UGV at the viewpoint's yaw drove 1.7 m through unknown space
    #: 40-60 deg off its track and passed 0.10 m from a post it never saw (test arena), a UAV flew 0.56 m
    #: over a roof it never saw (the paper's Powerplant, three NNB UAVs, seed 6)
    approach_view: str = "keep_ahead"

    @property
    def viewpoint_dwell_s(self) -> float:
        """Seconds a body dwells at a viewpoint."""
        return self.frame_period_s * self.viewpoint_dwell_frames

    def __post_init__(self) -> None:
        _require(self.kind in ("uav", "ugv"), f"robot kind must be 'uav' or 'ugv', got {self.kind!r}")
        _require(self.yaw_policy in ("travel", "known_viewpoint"),
                 f"yaw_policy must be 'travel' or 'known_viewpoint', got {self.yaw_policy!r}")
        _require(self.approach_view in ("viewpoint", "keep_ahead"),
                 f"approach_view must be 'viewpoint' or 'keep_ahead', got {self.approach_view!r}")
        _require(self.nominal_speed_mps > 0, "nominal_speed_mps must be > 0")
        _require(self.max_accel_mps2 > 0, "max_accel_mps2 must be > 0")
        _require(self.max_yaw_rate_radps > 0, "max_yaw_rate_radps must be > 0")
        _require(self.collision_radius_m > 0, "collision_radius_m must be > 0")
        _require(self.frame_period_s > 0, "frame_period_s must be > 0")
        _require(isinstance(self.viewpoint_dwell_frames, int) and not isinstance(self.viewpoint_dwell_frames, bool)
                 and 1 <= self.viewpoint_dwell_frames <= 100, "viewpoint_dwell_frames must be an int in [1, 100]")


@dataclass(frozen=True)
class PlannerConfig:
    """High-level planner (Sect. VI-A, Table II)."""

    #: 'tsga' (centralized or dist-TSGA, by architecture) or 'nnb'
    kind: str = "tsga"
    d_v_m: float = 2.0
    d_v_max_m: float = 5.0
    lambda_tc: float = 0.3
    lambda_ic: float = 0.03
    #: 'auto' (exact for small n, else our numba heuristic), 'exact', 'heuristic', 'jv' or 'lkh' (elkai: LKH,
    #: non-commercial licence, optional extra)
    tsp_backend: str = "auto"
    #: simulated seconds between two whole-team replans; 0 = event-driven only (a robot gets a new path when
    #: it finishes its own, or when the UtilityCheck / ObstacleCheck invalidate it: asynchronous continuation)
    replan_period_s: float = 0.0
    #: centralized: a robot the last plan left without a path gets another plan after this many simulated
    #: seconds, if the map changed meanwhile (a robot that has just become idle is planned for at the next tick);
    #: 1 s was measured worse than 5 (more replans, less coverage: README, Results, "Session 21")
    idle_wait_replan_s: float = 5.0
    #: roadmap milestones added per replan
    roadmap_samples: int = 1500
    #: ISE lists shorter than this end the mission (C_ins considered empty)
    min_ises: int = 1
    #: a cluster whose gain g(V) = |C_V| / |C| is below this is not allocated (0 = every cluster)
    min_cluster_gain: float = 0.0
    #: clusters whose path diameter exceeds this multiple of d_v_max are split (0 = the paper's pure
    #: single linkage, which can chain a whole facade into one cluster and leave teammates idle)
    cluster_diameter_factor: float = 2.0
    #: keep per cluster only a greedy set cover of the ISEs it sees (same gain, fewer stops)
    prune_redundant_viewpoints: bool = True
    #: drop the stops of an allocated route that see fewer than this many ISEs no earlier stop of the
    #: route sees (0: off; the cluster-level pruning above leaves redundancy across clusters).  Measured on
    #: the Powerplant (1 UAV, 600 s): 1 -> 12.1 %, 3 -> 14.5 % against 18.1 % off: the frames taken while
    #: approaching a stop bring most of the new surface, so fewer stops see less
    route_min_new_ises: int = 0
    #: an ISE still incomplete after this many visits of viewpoints planned for it joins the remaining
    #: incomplete surface C_rem (Definition 2): ray tracing says it is visible, but observing it does not
    #: complete it (its unknown neighbour lies behind a surface or below the ground)
    max_visits_per_ise: int = 2
    #: how motion planning, viewpoint placement and gains treat unknown voxels.  'obstacle': robots fly only
    #: through known free space and unknown voxels block rays (conservative).  'free' (the TSDF convention
    #: of the paper's OMPL checker, where an unobserved voxel holds the free truncation value): only
    #: occupied voxels are obstacles and occluders, and the ObstacleCheck re-plans when new surface comes
    #: near the path.  With a level camera of +-30 deg, known free space is a tent under each frustum and a
    #: UAV can never climb above the band it first saw (measured: 13 % coverage in 900 s on Powerplant).
    unknown_space: str = "free"
    #: 'free' only: unknown space counts as free within this distance of the observed box (metres)
    unknown_reach_m: float = 8.0
    #: 'free' only: weight from which an observed voxel without surface evidence (see the obstacle options
    #: below) is *known* free for motion: the segments a body may fly at any yaw, steep climbs, side steps.
    #: W_th says when a surface is complete; one ray within range (1/z^2 >= 1/64 at 8 m) says the space
    #: it crossed is empty.  None: W_th (measured on the paper's Powerplant, one UAV, 2000 s, six seeds:
    #: 47.1 % at 0.01 vs 42.5 % at W_th, paired +4.6 +- 2.0)
    known_free_min_weight: float | None = 0.01
    #: motion safety: a voxel with phi <= 0 and at least this weight is an obstacle for the roadmap (with
    #: unknown_space 'free') and the ObstacleCheck, known (W_th) or not -- a surface seen only at grazing
    #: angles stays below W_th for many frames (measured: a UAV planned 0.11 m over such a roof)
    obstacle_min_weight: float = 0.01
    #: motion safety: such a voxel is an obstacle also when phi is positive up to this many voxel sizes,
    #: i.e. its centre lies that close in front of a surface.  A structure thinner than a voxel between
    #: two layers of voxel centres leaves no phi <= 0 voxel at all (measured: a UAV passed 0.055 m over a
    #: 0.24 x 0.19 m beam in a 0.3 m map; every voxel around it had phi >= +0.09 m).  Default: half a
    #: voxel diagonal (a centre that close may share its voxel with the surface).  0 = phi <= 0 only
    obstacle_max_phi_vox: float = 0.866
    #: motion safety: a voxel in which at least this many depth returns ended (``TsdfMap.hits``) is an
    #: obstacle even where its distance says free (but see the next option): the rays through the voxel
    #: centres next to a thin structure
    #: mostly miss it and average it out (measured: a UAV flew through a 0.13 x 0.24 m beam of the paper's
    #: Powerplant in a 0.3 m map; its nearest voxel centres, 6 cm from it, held phi = +0.36 m, weight 1.4).
    #: 0 = off (the paper's map alone)
    obstacle_min_hits: int = 2
    #: ... unless its phi is at least this fraction of the truncation distance: the rays through its centre
    #: saw free space (nearly) all the way, and its returns are flying pixels, depths the sensor mixed
    #: across an edge (the stereo model's 3 x 3 blur). Measured on a 3-UAV Powerplant map: 0.94 keeps 97 %
    #: of the voxels with returns on the true surface and drops 78 % of those more than a voxel off it
    #: (99 % of those more than 1 m off). 1 = every voxel with returns
    obstacle_hits_max_phi_trunc: float = 0.94
    #: ... but a voxel with at least this many returns is an obstacle whatever its phi (0 = never; 255, the
    #: default, is where the per-voxel count saturates).  A beam lying between two layers of voxel centres
    #: is missed by the rays through both, so its voxels read free all the way, yet every frame that sees
    #: it ends hundreds of returns in them: measured on the paper's Powerplant (one UAV, seed 2, 4900 s), a
    #: 0.29 x 0.19 m beam whose two voxels held phi = +0.90 m and 255 returns each, and a viewpoint planned
    #: 0.67 m from it; of that map's voxels the rule above vetoes, those with 255 returns contain the true
    #: surface for 94 % (1070 of 1136; 4 lie more than 1 m off it), those with >= 2 for 14 %
    obstacle_hits_always: int = 255
    #: the two clearance transforms of a replan are kept between replans and recomputed only around
    #: voxels whose free / obstacle class changed, capped at the largest collision radius + 3 voxels
    #: (no planner compares clearance with more); False = full transforms every replan (same plans)
    incremental_clearance: bool = True
    #: receding horizon: a robot is sent only the first this many clusters of its maxATSP route and is
    #: re-planned when it has visited them, on the map it has built meanwhile (0 = the whole route; the
    #: route is still optimised whole, so the first clusters are chosen for what follows them). Only with
    #: ``first_cluster = 'route'`` (TSGA / dist-TSGA; 'best' sends one cluster)
    horizon_clusters: int = 2
    #: ISEs whose occupied neighbours all lie in the floor layer (the ground around an outdoor structure,
    #: which the evaluation does not count) are planned for only when no other ISE is left; False = always
    ignore_floor_ises: bool = True
    #: the greedy allocation considers only this many clusters, those of highest utility bound
    #: g(V) exp(-lambda_tc d_min) (0 = all, the paper's)
    allocation_max_clusters: int = 40
    #: TSGA's candidate maxATSP(U^k | V) of a contested cluster: 'full' = the solver (Algorithm 1 as printed),
    #: 'insertion' = cheapest insertion + local-search polish where the solver would be heuristic, the solver
    #: on the final routes (measured: same plans on the Powerplant snapshots, 3x less allocation time)
    marginal_tsp: str = "insertion"
    #: what TSGA / dist-TSGA send a robot of the share the greedy gave it: 'best' = the share's cluster of
    #: largest f(q0, V) alone (the NNB rule within the share; the allocation, who gets what, is the
    #: paper's), 'route' = its maxATSP route cut to ``horizon_clusters`` (the paper's). The route values each
    #: hop alone, so its first cluster is where the best chain through the share starts, not where the
    #: robot should go next (measured: README, Decisions "First cluster")
    first_cluster: str = "best"
    #: TSGA / dist-TSGA replanning some robots while teammates are busy on their paths: 'committed' = the
    #: busy ones take part in the greedy too, modelled where their paths end and as far away as what is left
    #: of them (the robots planned for then leave what a busy teammate reaches first afterwards); 'ignored'
    #: = the greedy runs over the robots planned for only (their busy teammates' viewpoints are still
    #: excluded).  NNB ignores it
    busy_robots: str = "committed"
    #: low-level paths keep out of a sphere around each teammate that stands still (idle, dwelling, or
    #: waiting) whose radius is the TrafficPolicy's safe distance (both collision radii plus its
    #: ``safety_margin_m``) plus ``standing_teammate_slack_m`` (see roadmap.Keepout; a path may leave a
    #: sphere it starts in).  A viewpoint that cannot be reached so is skipped for this plan (not a failed
    #: visit); a route none of whose viewpoints can is planned without the spheres (the TrafficPolicy then
    #: decides).  False: the paper's planners, which do not know robots as obstacles; a robot held by a
    #: standing teammate was then given the same way through it at every replan (measured: deadlocks ended
    #: only by the 10 s path drop, nine drops in a row between two robots)
    avoid_standing_teammates: bool = True
    #: beyond the TrafficPolicy's safe distance: a path exactly at it would be held after rounding, and the
    #: roadmap's straight segments cut a little inside what the spheres' milestones outline
    standing_teammate_slack_m: float = 0.25
    #: experimental (README, Decisions "Planning lattice": a whole 0.1 m / 0.3 m mission came within 0.68 m
    #: of the structure with 1 m radii).  Voxel of the planning lattice, metres; None: the map's.  A whole
    #: multiple of the map's voxel, at most the map's truncation distance (tsdf.pool_factor says why): the
    #: planner (ISEs, viewpoints, gains, clearance, roadmap) then runs on the map pooled into blocks of
    #: that many voxels a side (tsdf.pooled_map: occupied first, else the block centre; returns summed),
    #: while the map, its mesh and the ObstacleChecks keep the fine voxels (at 0.1 m, planning at 0.3 m:
    #: the planner's grids 27x smaller)
    voxel_m: float | None = None

    def __post_init__(self) -> None:
        _require(self.voxel_m is None or (isinstance(self.voxel_m, (int, float)) and not isinstance(self.voxel_m, bool)
                                          and 0 < self.voxel_m < math.inf),
                 f"planner.voxel_m must be None or a finite voxel size > 0, got {self.voxel_m!r}")
        _require(self.busy_robots in ("committed", "ignored"),
                 f"busy_robots must be 'committed' or 'ignored', got {self.busy_robots!r}")
        _require(self.first_cluster in ("route", "best"),
                 f"first_cluster must be 'route' or 'best', got {self.first_cluster!r}")
        _require(self.marginal_tsp in ("full", "insertion"),
                 f"marginal_tsp must be 'full' or 'insertion', got {self.marginal_tsp!r}")
        _require(self.unknown_space in ("free", "obstacle"),
                 f"unknown_space must be 'free' or 'obstacle', got {self.unknown_space!r}")
        _require(self.unknown_reach_m >= 0, "unknown_reach_m must be >= 0")
        _require(self.known_free_min_weight is None
                 or self.obstacle_min_weight <= self.known_free_min_weight < math.inf,
                 "known_free_min_weight must be None or finite and >= obstacle_min_weight (a voxel whose surface "
                 "evidence does not count yet is not known free either)")
        _require(self.route_min_new_ises >= 0, "route_min_new_ises must be >= 0")
        _require(0 < self.obstacle_min_weight < math.inf, "obstacle_min_weight must be > 0 and finite")
        _require(0 <= self.obstacle_max_phi_vox <= 3.0, "obstacle_max_phi_vox must be in [0, 3] voxels")
        _require(isinstance(self.obstacle_min_hits, int) and not isinstance(self.obstacle_min_hits, bool)
                 and 0 <= self.obstacle_min_hits <= 255, "obstacle_min_hits must be an int in [0, 255] (0 = off)")
        _require(0 < self.obstacle_hits_max_phi_trunc <= 1.0, "obstacle_hits_max_phi_trunc must be in (0, 1]")
        _require(isinstance(self.obstacle_hits_always, int) and not isinstance(self.obstacle_hits_always, bool)
                 and 0 <= self.obstacle_hits_always <= 255, "obstacle_hits_always must be an int in [0, 255]")
        _require(int(self.horizon_clusters) == self.horizon_clusters and self.horizon_clusters >= 0,
                 "horizon_clusters must be an int >= 0")
        _require(int(self.allocation_max_clusters) == self.allocation_max_clusters
                 and self.allocation_max_clusters >= 0, "allocation_max_clusters must be an int >= 0")
        _require(self.kind in ("tsga", "nnb"), f"planner must be 'tsga' or 'nnb', got {self.kind!r}")
        _require(0 < self.d_v_m <= self.d_v_max_m, "need 0 < d_v_m <= d_v_max_m")
        _require(self.lambda_tc >= 0 and self.lambda_ic >= 0, "penalty terms must be >= 0")
        _require(self.tsp_backend in ("auto", "heuristic", "exact", "jv", "lkh"), f"unknown tsp_backend {self.tsp_backend!r}")
        _require(self.replan_period_s >= 0, "replan_period_s must be >= 0")
        _require(self.idle_wait_replan_s > 0, "idle_wait_replan_s must be > 0")
        _require(self.roadmap_samples > 0, "roadmap_samples must be > 0")
        _require(self.cluster_diameter_factor >= 0, "cluster_diameter_factor must be >= 0")
        _require(self.max_visits_per_ise >= 1, "max_visits_per_ise must be >= 1")
        _require(0 <= self.min_cluster_gain <= 1, "min_cluster_gain must be in [0, 1] (a share of the ISEs)")
        _require(0 <= self.standing_teammate_slack_m < math.inf, "standing_teammate_slack_m must be finite and >= 0")


# ---------------------------------------------------------------------------
# loading helpers


def replace_checked(cfg: Any, overrides: dict[str, Any], where: str = "") -> Any:
    """``dataclasses.replace`` that rejects unknown keys and recurses into nested configs.

    Parameters
    ----------
    cfg : dataclass instance
    overrides : dict
        Field name -> value; a dict value for a dataclass field is applied recursively.
    where : str
        Path used in error messages (``"tsdf."``).
    """
    names = {f.name: f for f in dataclasses.fields(cfg)}
    changes: dict[str, Any] = {}
    hints = typing.get_type_hints(type(cfg))
    for key, value in overrides.items():
        k = key.replace("-", "_")
        if k not in names:
            raise ConfigError(f"unknown config key '{where}{key}' (known: {', '.join(sorted(names))})")
        current = getattr(cfg, k)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[k] = replace_checked(current, value, f"{where}{k}.")
            continue
        hint = hints.get(k)
        if hint in (float,) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if hint is tuple or typing.get_origin(hint) is tuple:
            value = tuple(value)
        changes[k] = value
    try:
        return dataclasses.replace(cfg, **changes)
    except TypeError as exc:  # wrong nested type and the like
        raise ConfigError(f"bad value in config section '{where or type(cfg).__name__}': {exc}") from exc


def as_dict(cfg: Any) -> dict[str, Any]:
    """Effective values of a config as plain data (for logs and metrics.json)."""
    return dataclasses.asdict(cfg)


def load_config_file(path: str) -> dict[str, Any]:
    """Read a TOML (``.toml``) or YAML (``.yaml``/``.yml``) file into a dict."""
    import os

    if not os.path.isfile(path):
        raise ConfigError(f"config file not found: {path}")
    if path.endswith(".toml"):
        import tomllib

        with open(path, "rb") as fh:
            try:
                return tomllib.load(fh)
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"{path}: {exc}") from exc
    if path.endswith((".yaml", ".yml")):
        try:
            import yaml
        except ImportError as exc:  # pragma: no cover - optional
            raise ConfigError("YAML config needs PyYAML (pip install pyyaml); TOML works without it") from exc
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: top level must be a mapping")
        return data
    raise ConfigError(f"config file must end in .toml, .yaml or .yml: {path}")


__all__ = [
    "CameraConfig", "StereoNoiseConfig", "PoseDriftConfig", "TsdfConfig", "ViewpointConfig",
    "EvalConfig", "RobotConfig", "PlannerConfig", "replace_checked", "as_dict", "load_config_file", "field",
]
