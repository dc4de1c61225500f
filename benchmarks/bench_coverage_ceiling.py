"""Coverage ceiling of a scene under our evaluation: an oracle viewpoint set scanned like a mission.

What any planner with the mission's robot and sensor could reach, measured by
scanning viewpoints chosen *from the ground truth itself* into the mission's
TSDF and evaluating the mesh exactly as ``fleetscan run`` does.

Pipeline (every step reuses the mission's own functions, no copies):

1. Scene, mission config and GT as a single-UAV mission builds them:
   :func:`fleetscan.sims.scenes.get_scene`,
   :func:`fleetscan.sims.mission_config.build_mission_config`,
   :func:`fleetscan.deploy.run.mission_viewer` and
   :func:`fleetscan.sims.evaluation.build_ground_truth` (the call of
   ``deploy/run.py evaluate_outputs``), plus the evaluation's free-space grid
   (:func:`fleetscan.sims.evaluation.reachable_free_space`, rebuilt with the
   arguments ``build_ground_truth`` uses and checked to be the same grid).
2. Oracle viewpoints (:func:`oracle_viewpoints`): the kept GT points thinned to
   one per ``spacing_m`` cube and normal class; for each, a camera at each
   distance ``d`` along the point's normal with its elevation clamped into the
   camera's vertical band (a margin keeps the point off the image edge), the
   camera yawed to face the point.  Roof / down-facing points (horizontal
   normal part < 0.3) get ``n_yaws`` azimuths.  A candidate is kept only if
   its voxel of the evaluation's free-space grid is reachable, its exact
   distance to the GT mesh (ground included) exceeds the collision radius and
   nothing occludes the point; a point with no feasible camera along its
   normal's azimuth tries azimuths turned by +-30 and +-60 deg, then the top and
   the bottom of the elevation band.  Optionally a
   lattice of free positions x ``n_yaws`` yaws is added.  Near-duplicates are
   removed on a (position cell, yaw bin) grid.
3. Depth frames from :class:`fleetscan.sims.camera.DepthCamera` (the mission's
   camera and noise, one generator for the run), poses by
   :func:`fleetscan.common.geometry.camera_pose` as ``RobotRuntime._capture``
   makes them, integrated into :class:`fleetscan.agent.mapping.tsdf.TsdfMap`
   on :func:`fleetscan.sims.mission.mapping_grid`; the mesh is
   :func:`fleetscan.agent.mapping.mesh.extract_mesh` at
   ``tsdf.mesh_min_weight`` (what ``DIR/mesh.ply`` of a mission holds), the
   metrics :func:`fleetscan.sims.evaluation.evaluate`.  The noise-free depth
   of every frame goes into a second map (the coverage with noise off).
4. Diagnosis of the kept GT area the oracle does not cover: by surface class
   (normal z), by height band, by TSDF state of the cube of 8 voxels around
   the point (never observed / observed below the mesh weight / below W_th /
   known but the mesh farther than e_max), and by the best incidence angle at
   which any frame saw the point (exact depth test, :func:`observe_points`).
5. Audit of the visibility pruning (``--audit``): how the kept share and the
   ceiling change when the pruning is made as strict as the robot
   (collision radius grown by the free-space cell's half diagonal, so every
   point of a voxel a viewing ray enters keeps the clearance) or as the map
   (grazing limits of 15 and 25 deg instead of 5).  The grazing limit is a
   module constant of ``sims/evaluation.py`` with no parameter; the what-if
   swaps it for the duration of the call and restores it.

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_coverage_ceiling.py \\
        --scene /work/shared/scenes/powerplant.ply --voxel 0.3 --out out/ceiling_pp

Writes ``OUT/ceiling.json`` (every figure), ``OUT/mesh.ply`` (the oracle
mesh) and ``OUT/poses.json`` (the oracle poses, readable by ``fleetscan scan
--poses``).  UAV scenes only: a UGV's camera layer would need its own
candidate geometry.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from typing import Any, Iterator, Sequence

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numba  # noqa: E402
import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

from fleetscan.common.errors import ConfigError, FleetscanError, InputDataError  # noqa: E402

#: a roof / floor-like point: horizontal part of the normal below this gets several azimuths
_FLAT_NORMAL_XY = 0.3
#: (azimuth turn in deg, elevation: 0 the normal's clamped, +1 top, -1 bottom of the band) tried in
#: order while a point has no feasible camera; a wall point near the ground needs the top of the band
#: (a level view would put the camera within the collision radius of the ground)
_FALLBACKS = ((30.0, 0), (-30.0, 0), (60.0, 0), (-60.0, 0), (0.0, 1), (30.0, 1), (-30.0, 1),
              (0.0, -1), (30.0, -1), (-30.0, -1))
#: oracle viewing directions at least this far from grazing (cosine to the normal)
_MIN_ORACLE_COS = math.cos(math.radians(80.0))
#: surface classes by the z component of the normal
SURFACE_CLASSES = ("up_facing", "walls", "down_facing", "sloped")
#: incidence-angle bins (deg) of the best view of a point
_INCIDENCE_EDGES_DEG = (0.0, 45.0, 60.0, 75.0, 85.0, 90.0)


# ---------------------------------------------------------------------------
# set-up: scene, config, ground truth and free space as a mission builds them


@dataclass(frozen=True, eq=False)
class CeilingSetup:
    """Everything the oracle scan needs, built as a single-UAV mission builds it.

    Attributes
    ----------
    scene : fleetscan.sims.scenes.Scene
    cfg : fleetscan.sims.mission_config.MissionConfig
    viewer : fleetscan.sims.evaluation.ViewerModel
        ``deploy.run.mission_viewer(cfg)``.
    gt : fleetscan.sims.evaluation.GroundTruth
    free_grid : GridSpec
        Lattice of the evaluation's free-space grid.
    reachable : (nx, ny, nz) bool
        Reachable free voxels of that grid.
    e_max_m : float
    gt_s : float
        Wall time of the GT build.
    """

    scene: Any
    cfg: Any
    viewer: Any
    gt: Any
    free_grid: Any
    reachable: np.ndarray
    e_max_m: float
    gt_s: float


def build_setup(scene_arg: str, *, voxel_m: float | None = None, noise: bool = True,
                profile: str | None = None, seed: int = 0) -> CeilingSetup:
    """Scene, mission config, GT and free space of a single-UAV mission on ``scene_arg``.

    Parameters
    ----------
    scene_arg : str
        Built-in scene name or mesh path (``get_scene``).
    voxel_m : float, optional
        Map voxel (default: the scene profile's).
    noise : bool
        Stereo noise of the primary map.
    profile : str, optional
        ``get_scene(profile_from=...)``: a built-in profile name for a mesh file.
    seed : int
        Mission seed (the GT uses ``cfg.eval``'s own seed, as missions do).

    Raises
    ------
    ConfigError
        A UGV scene, or a free-space grid that differs from the GT's.
    """
    from fleetscan.deploy.run import mission_viewer
    from fleetscan.sims.evaluation import build_ground_truth, default_e_max, reachable_free_space
    from fleetscan.sims.mission_config import build_mission_config
    from fleetscan.sims.scenes import get_scene

    scene = get_scene(scene_arg, profile_from=profile) if profile else get_scene(scene_arg)
    kind = scene.profile.robot_kind
    if kind != "uav":
        raise ConfigError(f"scene {scene.name!r} is a {kind} scene: the oracle viewpoints are implemented "
                          f"for UAV viewers only")
    overrides: dict[str, Any] = {"fleet": ("uav",), "arch": "single", "seed": int(seed),
                                 "noise": {"enabled": bool(noise)}}
    if voxel_m is not None:
        overrides["tsdf"] = {"voxel_m": float(voxel_m)}
    cfg = build_mission_config(scene, None, overrides)
    viewer = mission_viewer(cfg)
    vol = scene.volume
    t = time.perf_counter()
    # the call of deploy/run.py evaluate_outputs
    gt = build_ground_truth(scene.structure, vol.lo_W, vol.hi_W, vol.ground_z, vol.start_area, cfg.eval,
                            viewer=viewer)
    gt_s = time.perf_counter() - t
    # build_ground_truth's default free cell; the grid is rebuilt on the GT's own reference mesh
    cell = min(0.5, viewer.collision_radius_m / 2.0)
    grid, reachable = reachable_free_space(gt.vertices_W, gt.faces, vol.lo_W, vol.hi_W, vol.ground_z,
                                           vol.start_area, viewer, cell)
    if not (math.isclose(grid.voxel_m, gt.free_cell_m) and int(reachable.sum()) == gt.n_reachable_voxels):
        raise ConfigError(f"rebuilt free space ({grid.voxel_m} m, {int(reachable.sum())} voxels) differs from "
                          f"the GT's ({gt.free_cell_m} m, {gt.n_reachable_voxels} voxels)")
    e_max = cfg.eval.e_max_m or default_e_max(cfg.tsdf.voxel_m)
    return CeilingSetup(scene, cfg, viewer, gt, grid, reachable, float(e_max), gt_s)


# ---------------------------------------------------------------------------
# oracle viewpoints


def thin_points(points_W: np.ndarray, normals_W: np.ndarray, spacing_m: float,
                rng: np.random.Generator) -> np.ndarray:
    """One point per ``spacing_m`` cube and dominant normal axis (6 classes), chosen at random.

    Parameters
    ----------
    points_W, normals_W : (n, 3) float64
    spacing_m : float
    rng : numpy Generator

    Returns
    -------
    index : (m,) int64
        Into ``points_W``, sorted.
    """
    if not (spacing_m > 0 and math.isfinite(spacing_m)):
        raise ConfigError(f"spacing_m must be > 0, got {spacing_m}")
    n = points_W.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    axis = np.argmax(np.abs(normals_W), axis=1)
    sign = np.take_along_axis(normals_W, axis[:, None], axis=1)[:, 0] > 0
    cls = 2 * axis + sign
    cell = np.floor((points_W - points_W.min(axis=0)) / spacing_m).astype(np.int64)
    key = np.column_stack([cell, cls])
    order = rng.permutation(n)
    # np.unique keeps the first occurrence in the permuted order: a random representative per key
    _, first = np.unique(key[order], axis=0, return_index=True)
    return np.sort(order[first])


def _directions(normals_W: np.ndarray, az_offset_rad: np.ndarray, el_lo_rad: float, el_hi_rad: float,
                el_mode: int = 0) -> np.ndarray:
    """Unit directions (n, 3): each normal's azimuth turned by ``az_offset``, elevation clamped to the band.

    ``el_mode`` 0 clamps the normal's elevation into ``[el_lo, el_hi]``; +1 / -1 use ``el_hi`` / ``el_lo``.
    """
    if el_mode == 0:
        el = np.clip(np.arcsin(np.clip(normals_W[:, 2], -1.0, 1.0)), el_lo_rad, el_hi_rad)
    else:
        el = np.full(normals_W.shape[0], el_hi_rad if el_mode > 0 else el_lo_rad)
    az = np.arctan2(normals_W[:, 1], normals_W[:, 0]) + az_offset_rad
    return np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _first_hit_m(mesh, origins_W: np.ndarray, dirs_W: np.ndarray) -> np.ndarray:
    """Distance (n,) to the first hit of each ray on ``mesh``, inf on a miss (trimesh's Embree intersector)."""
    out = np.full(origins_W.shape[0], np.inf)
    if origins_W.shape[0] == 0:
        return out
    loc, ray, _ = mesh.ray.intersects_location(origins_W, dirs_W, multiple_hits=False)
    if len(ray):
        out[ray] = np.linalg.norm(loc - origins_W[ray], axis=1)
    return out


def feasible_cameras(setup: CeilingSetup, points_W: np.ndarray, normals_W: np.ndarray, dirs_W: np.ndarray,
                     distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Cameras at ``points + distance * dirs`` the robot can occupy and that see their point.

    A camera is feasible when its voxel of the evaluation's free-space grid is
    reachable, its exact distance to the GT mesh (structure and ground)
    exceeds the collision radius, it is at least the minimum range away, and
    the segment to the point is not occluded.

    Parameters
    ----------
    setup : CeilingSetup
    points_W, normals_W, dirs_W : (n, 3) float64
        Surface points, their normals and unit directions towards the camera.
    distance_m : float

    Returns
    -------
    ok : (n,) bool
    cameras_W : (n, 3) float64
    """
    from fleetscan.sims.evaluation import point_mesh_distance

    gt, viewer = setup.gt, setup.viewer
    cams = points_W + distance_m * dirs_W
    ok = np.full(points_W.shape[0], distance_m >= viewer.min_range_m)
    idx = setup.free_grid.world_to_index(cams)
    inside = setup.free_grid.contains_index(idx) & ok
    ok[:] = False
    ok[inside] = setup.reachable[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
    r = viewer.collision_radius_m
    cand = np.flatnonzero(ok)
    if cand.size:
        dist, _, _ = point_mesh_distance(cams[cand], gt.vertices_W, gt.faces, r)
        ok[cand[dist <= r]] = False
    cand = np.flatnonzero(ok)
    if cand.size:
        offset = 1e-3 * normals_W[cand]
        hit = _first_hit_m(setup.scene.render_mesh, points_W[cand] + offset, dirs_W[cand])
        ok[cand[hit < distance_m - 1e-3]] = False
    return ok, cams


def oracle_viewpoints(setup: CeilingSetup, distances_m: Sequence[float], spacing_m: float, n_yaws: int, *,
                      elevation_margin: float = 0.85, grid_m: float = 0.0, dedup_m: float = 0.6,
                      dedup_yaw_deg: float = 15.0, seed: int = 0) -> dict[str, Any]:
    """Camera positions and yaws from the kept GT (see the module doc).

    Parameters
    ----------
    setup : CeilingSetup
    distances_m : sequence of float
        Camera distances to try along each point's normal.
    spacing_m : float
        Thinning cube of the kept GT points.
    n_yaws : int
        Azimuths of a roof / down-facing point, and yaws per lattice position.
    elevation_margin : float
        Share of the half vertical FOV the viewing elevation may use (keeps the point off the image edge).
    grid_m : float
        Spacing of an added lattice of free positions (0: none).
    dedup_m, dedup_yaw_deg : float
        Near-duplicate grid: one pose per position cell and yaw bin.
    seed : int

    Returns
    -------
    dict
        ``positions_W`` (m, 3) float64 body positions, ``yaws_rad`` (m,) float64,
        ``source`` (m,) int8 (0 normal view, 1 fallback direction, 2 lattice) and counts.
    """
    if not 0 < elevation_margin <= 1:
        raise ConfigError(f"elevation_margin must be in (0, 1], got {elevation_margin}")
    if n_yaws < 1:
        raise ConfigError(f"n_yaws must be >= 1, got {n_yaws}")
    if not distances_m or not all(d > 0 and math.isfinite(d) for d in distances_m):
        raise ConfigError(f"distances must be finite and > 0, got {list(distances_m)}")
    if not (dedup_m > 0 and dedup_yaw_deg > 0):
        raise ConfigError(f"dedup cell and yaw bin must be > 0, got {dedup_m} m, {dedup_yaw_deg} deg")
    gt, viewer, cam_cfg = setup.gt, setup.viewer, setup.cfg.camera
    rng = np.random.default_rng([seed, 11])
    kept = np.flatnonzero(gt.kept)
    sel = kept[thin_points(gt.points_W[kept], gt.normals_W[kept], spacing_m, rng)]
    pts, nrm = gt.points_W[sel], gt.normals_W[sel]
    centre = -cam_cfg.pitch_rad
    half = elevation_margin * math.radians(cam_cfg.vfov_deg) / 2.0
    el_lo, el_hi = centre - half, centre + half

    flat = np.hypot(nrm[:, 0], nrm[:, 1]) < _FLAT_NORMAL_XY
    # a flat normal's azimuth is arbitrary: n_yaws turns (with a per-point phase) stand for it
    phase = rng.uniform(0.0, 2.0 * math.pi, pts.shape[0])
    rep_pt, rep_off = [], []
    for k in range(n_yaws):
        rows = np.flatnonzero(flat)
        rep_pt.append(rows)
        rep_off.append(phase[rows] + 2.0 * math.pi * k / n_yaws)
    rows = np.flatnonzero(~flat)
    rep_pt.append(rows)
    rep_off.append(np.zeros(rows.size))
    cand_pt = np.concatenate(rep_pt)
    cand_off = np.concatenate(rep_off)

    positions, yaws, sources = [], [], []
    seen_any = np.zeros(pts.shape[0], dtype=bool)

    def try_dirs(pidx: np.ndarray, off: np.ndarray, source: int, el_mode: int = 0) -> None:
        d = _directions(nrm[pidx], off, el_lo, el_hi, el_mode)
        good = np.einsum("ij,ij->i", d, nrm[pidx]) >= _MIN_ORACLE_COS
        pidx, d = pidx[good], d[good]
        for dist in distances_m:
            ok, cams = feasible_cameras(setup, pts[pidx], nrm[pidx], d, float(dist))
            positions.append(cams[ok])
            yaws.append(np.arctan2(-d[ok, 1], -d[ok, 0]))
            sources.append(np.full(int(ok.sum()), source, dtype=np.int8))
            seen_any[pidx[ok]] = True

    try_dirs(cand_pt, cand_off, 0)
    n_normal_ok = int(seen_any.sum())
    for turn, el_mode in _FALLBACKS:
        rest = np.flatnonzero(~seen_any & ~flat)
        if rest.size == 0:
            break
        try_dirs(rest, np.full(rest.size, math.radians(turn)), 1, el_mode)
    n_lattice = 0
    if grid_m > 0:
        lat, lat_yaw = lattice_poses(setup, grid_m, n_yaws)
        n_lattice = lat.shape[0]
        positions.append(lat)
        yaws.append(lat_yaw)
        sources.append(np.full(n_lattice, 2, dtype=np.int8))
    pos = np.concatenate(positions) if positions else np.zeros((0, 3))
    yaw = np.concatenate(yaws) if yaws else np.zeros(0)
    src = np.concatenate(sources) if sources else np.zeros(0, dtype=np.int8)
    n_raw = pos.shape[0]
    keep = dedup_poses(pos, yaw, dedup_m, math.radians(dedup_yaw_deg))
    mount = np.array([0.0, 0.0, setup.cfg.uav.camera_mount_height_m])
    return {"positions_W": pos[keep] - mount, "yaws_rad": yaw[keep], "source": src[keep],
            "n_sample_points": int(pts.shape[0]), "n_sample_points_flat": int(flat.sum()),
            "n_sample_points_with_normal_view": n_normal_ok,
            "n_sample_points_with_any_view": int(seen_any.sum()),
            "n_lattice_poses": n_lattice, "n_raw_poses": int(n_raw), "n_poses": int(keep.size)}


def lattice_poses(setup: CeilingSetup, grid_m: float, n_yaws: int) -> tuple[np.ndarray, np.ndarray]:
    """Free lattice positions (spacing ``grid_m``) x ``n_yaws`` yaws: (m, 3) float64 and (m,) float64."""
    from fleetscan.sims.evaluation import point_mesh_distance

    vol = setup.scene.volume
    lo, hi = np.asarray(vol.lo_W, float), np.asarray(vol.hi_W, float)
    axes = [np.arange(lo[a] + grid_m / 2.0, hi[a], grid_m) for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = setup.free_grid.world_to_index(pts)
    ok = setup.free_grid.contains_index(idx)
    ok[ok] = setup.reachable[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    pts = pts[ok]
    r = setup.viewer.collision_radius_m
    if pts.shape[0]:
        dist, _, _ = point_mesh_distance(pts, setup.gt.vertices_W, setup.gt.faces, r)
        pts = pts[dist > r]
    yaw = 2.0 * math.pi * np.arange(n_yaws) / n_yaws
    return np.repeat(pts, n_yaws, axis=0), np.tile(yaw, pts.shape[0])


def dedup_poses(positions_W: np.ndarray, yaws_rad: np.ndarray, cell_m: float, yaw_bin_rad: float) -> np.ndarray:
    """Indices (sorted) of the first pose per (position cell, yaw bin).

    Parameters
    ----------
    positions_W : (n, 3) float64
    yaws_rad : (n,) float64
    cell_m, yaw_bin_rad : float

    Returns
    -------
    (m,) int64
    """
    if positions_W.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    cell = np.floor(positions_W / cell_m).astype(np.int64)
    n_bins = max(1, int(round(2.0 * math.pi / yaw_bin_rad)))
    ybin = np.floor(np.mod(yaws_rad, 2.0 * math.pi) / (2.0 * math.pi) * n_bins).astype(np.int64) % n_bins
    _, first = np.unique(np.column_stack([cell, ybin]), axis=0, return_index=True)
    return np.sort(first)


# ---------------------------------------------------------------------------
# scanning


@njit(cache=True, parallel=True)
def _observe_kernel(points, normals, R_C_W, t_C, cam_W, depth, focal, cx, cy, min_range, max_range, tol,
                    n_seen, best_cos, min_dist):  # pragma: no cover - compiled
    h, w = depth.shape
    for i in prange(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        z = R_C_W[2, 0] * px + R_C_W[2, 1] * py + R_C_W[2, 2] * pz + t_C[2]
        if z < min_range or z > max_range:
            continue
        x = R_C_W[0, 0] * px + R_C_W[0, 1] * py + R_C_W[0, 2] * pz + t_C[0]
        y = R_C_W[1, 0] * px + R_C_W[1, 1] * py + R_C_W[1, 2] * pz + t_C[1]
        u = focal * x / z + cx
        v = focal * y / z + cy
        if u < 0.0 or v < 0.0 or u >= w or v >= h:
            continue
        d = depth[int(v), int(u)]
        # NaN (too near) and +inf (nothing) fail the comparison: the point is not what the pixel saw
        if not abs(d - z) <= tol:
            continue
        vx, vy, vz = cam_W[0] - px, cam_W[1] - py, cam_W[2] - pz
        dist = math.sqrt(vx * vx + vy * vy + vz * vz)
        c = (normals[i, 0] * vx + normals[i, 1] * vy + normals[i, 2] * vz) / dist
        # the back of a wall thinner than the tolerance passes the depth test; it was not seen
        if c <= 0.0:
            continue
        n_seen[i] += 1
        if c > best_cos[i]:
            best_cos[i] = c
        if dist < min_dist[i]:
            min_dist[i] = dist


def observe_points(points_W: np.ndarray, normals_W: np.ndarray, depth_m: np.ndarray, T_W_C: np.ndarray,
                   intrinsics, min_range_m: float, max_range_m: float, tolerance_m: float,
                   n_seen: np.ndarray, best_cos: np.ndarray, min_dist_m: np.ndarray) -> None:
    """Record which surface points one exact depth frame saw (in place).

    A point is seen when it projects into the image with a z-depth in the
    camera range, the pixel's depth matches its z-depth within
    ``tolerance_m`` and the camera is on the front side of its normal.

    Parameters
    ----------
    points_W, normals_W : (n, 3) float64
    depth_m : (H, W) float32
        Exact (noise-free) depth of the frame.
    T_W_C : (4, 4) float64
    intrinsics : CameraIntrinsics
    min_range_m, max_range_m, tolerance_m : float
    n_seen : (n,) int32
        Incremented for every point seen.
    best_cos : (n,) float32
        Largest cosine between normal and direction to the camera so far.
    min_dist_m : (n,) float32
        Smallest camera distance so far.
    """
    if depth_m.shape != (intrinsics.height_px, intrinsics.width_px):
        raise InputDataError(f"depth shape {depth_m.shape} does not match the intrinsics")
    R_C_W = np.ascontiguousarray(T_W_C[:3, :3].T)
    t_C = -R_C_W @ T_W_C[:3, 3]
    _observe_kernel(points_W, normals_W, R_C_W, t_C, np.ascontiguousarray(T_W_C[:3, 3]),
                    np.ascontiguousarray(depth_m, dtype=np.float32), float(intrinsics.focal_px),
                    float(intrinsics.cx), float(intrinsics.cy), float(min_range_m), float(max_range_m),
                    float(tolerance_m), n_seen, best_cos, min_dist_m)


@dataclass(eq=False)
class ScanResult:
    """Maps and per-GT-point observation record of an oracle scan.

    Attributes
    ----------
    map_noisy : TsdfMap or None
        Frames with the mission's stereo noise (None when noise is off).
    map_exact : TsdfMap
        The same frames noise-free.
    n_seen : (n_gt,) int32
    best_cos : (n_gt,) float32
    min_dist_m : (n_gt,) float32
    n_frames : int
    timing_s : dict
    """

    map_noisy: Any
    map_exact: Any
    n_seen: np.ndarray
    best_cos: np.ndarray
    min_dist_m: np.ndarray
    n_frames: int
    timing_s: dict


def scan(setup: CeilingSetup, positions_W: np.ndarray, yaws_rad: np.ndarray, *, seed: int = 0,
         progress_every: int = 0) -> ScanResult:
    """Render every pose with the mission's camera and integrate it like a mission frame.

    Parameters
    ----------
    setup : CeilingSetup
    positions_W : (m, 3) float64
        Body positions (the camera sits ``uav.camera_mount_height_m`` above).
    yaws_rad : (m,) float64
    seed : int
        Seed of the stereo-noise generator.
    progress_every : int
        Print the frame rate every this many frames (0: never).
    """
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.common.geometry import camera_pose
    from fleetscan.sims.camera import DepthCamera
    from fleetscan.sims.mission import mapping_grid

    cfg, gt = setup.cfg, setup.gt
    spec = mapping_grid(setup.scene, cfg.tsdf)
    camera = DepthCamera(setup.scene.render_mesh, cfg.camera, cfg.noise)
    noisy = TsdfMap(spec, cfg.tsdf) if cfg.noise.enabled else None
    exact_map = TsdfMap(spec, cfg.tsdf)
    rng = np.random.default_rng([seed, 1])
    intr = cfg.camera.intrinsics
    n_gt = gt.n_points
    n_seen = np.zeros(n_gt, dtype=np.int32)
    best_cos = np.full(n_gt, -1.0, dtype=np.float32)
    min_dist = np.full(n_gt, np.inf, dtype=np.float32)
    mount = np.array([0.0, 0.0, cfg.uav.camera_mount_height_m])
    tol = 0.5 * cfg.tsdf.voxel_m
    t_render = t_integrate = t_observe = 0.0
    t0 = time.perf_counter()
    for f in range(positions_W.shape[0]):
        T = camera_pose(positions_W[f] + mount, float(yaws_rad[f]), cfg.camera.pitch_rad)
        t = time.perf_counter()
        exact = camera.render_exact(T)
        depth = camera.render(T, rng) if noisy is not None else None
        t_render += time.perf_counter() - t
        t = time.perf_counter()
        exact_map.integrate(exact, intr, T, cfg.camera.max_range_m)
        if noisy is not None:
            noisy.integrate(depth, intr, T, cfg.camera.max_range_m)
        t_integrate += time.perf_counter() - t
        t = time.perf_counter()
        observe_points(gt.points_W, gt.normals_W, exact, T, intr, cfg.camera.min_range_m, cfg.camera.max_range_m,
                       tol, n_seen, best_cos, min_dist)
        t_observe += time.perf_counter() - t
        if progress_every and (f + 1) % progress_every == 0:
            el = time.perf_counter() - t0
            print(f"  frame {f + 1}/{positions_W.shape[0]}: {(f + 1) / el:.1f} frames/s", flush=True)
    total = time.perf_counter() - t0
    m = max(1, positions_W.shape[0])
    timing = {"scan_s": total, "render_ms_per_frame": 1e3 * t_render / m,
              "integrate_ms_per_frame": 1e3 * t_integrate / m, "observe_ms_per_frame": 1e3 * t_observe / m,
              "frames_per_s": positions_W.shape[0] / total if total > 0 else None}
    return ScanResult(noisy, exact_map, n_seen, best_cos, min_dist, int(positions_W.shape[0]), timing)


# ---------------------------------------------------------------------------
# diagnosis of the gap


def surface_class(normals_W: np.ndarray) -> np.ndarray:
    """Index (n,) int64 into :data:`SURFACE_CLASSES` by the normal's z (> 0.7, |.| < 0.3, < -0.7, other)."""
    nz = normals_W[:, 2]
    cls = np.full(nz.shape[0], 3, dtype=np.int64)
    cls[nz > 0.7] = 0
    cls[np.abs(nz) < 0.3] = 1
    cls[nz < -0.7] = 2
    return cls


def cube_state(tmap, points_W: np.ndarray) -> dict[str, np.ndarray]:
    """Weights and TSDF of the 8 voxel centres around each point (the marching cube that holds it).

    Returns
    -------
    dict
        ``w_min``, ``w_max`` (n,) float32 (0 outside the grid) and
        ``sign_change`` (n,) bool (the 8 TSDF values straddle 0).
    """
    spec = tmap.spec
    f = (points_W - spec.origin_array) / spec.voxel_m - 0.5
    base = np.floor(f).astype(np.int64)
    shape = np.asarray(spec.shape)
    w_min = np.full(points_W.shape[0], np.inf, dtype=np.float32)
    w_max = np.zeros(points_W.shape[0], dtype=np.float32)
    phi_min = np.full(points_W.shape[0], np.inf, dtype=np.float32)
    phi_max = np.full(points_W.shape[0], -np.inf, dtype=np.float32)
    for corner in np.ndindex(2, 2, 2):
        idx = base + np.asarray(corner)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        w = np.zeros(points_W.shape[0], dtype=np.float32)
        phi = np.full(points_W.shape[0], tmap.truncation_m, dtype=np.float32)
        ii = idx[inside]
        w[inside] = tmap.weight[ii[:, 0], ii[:, 1], ii[:, 2]]
        phi[inside] = tmap.tsdf[ii[:, 0], ii[:, 1], ii[:, 2]]
        np.minimum(w_min, w, out=w_min)
        np.maximum(w_max, w, out=w_max)
        np.minimum(phi_min, phi, out=phi_min)
        np.maximum(phi_max, phi, out=phi_max)
    return {"w_min": w_min, "w_max": w_max, "sign_change": (phi_min <= 0) & (phi_max >= 0)}


def _area_table(labels: np.ndarray, names: Sequence[str], area_m2: np.ndarray, gap: np.ndarray) -> dict:
    """Per label: kept area, uncovered area, uncovered share of the label and share of the whole gap."""
    total_gap = float(area_m2[gap].sum())
    out = {}
    for k, name in enumerate(names):
        sel = labels == k
        kept = float(area_m2[sel].sum())
        unc = float(area_m2[sel & gap].sum())
        out[name] = {"kept_m2": kept, "uncovered_m2": unc,
                     "uncovered_pct_of_label": 100.0 * unc / kept if kept > 0 else None,
                     "pct_of_gap": 100.0 * unc / total_gap if total_gap > 0 else None}
    return out


def gap_breakdown(setup: CeilingSetup, tmap, mesh, result: ScanResult, height_edges_m: Sequence[float]) -> dict:
    """Where the kept GT area the oracle mesh does not cover is, and why.

    Parameters
    ----------
    setup : CeilingSetup
    tmap : TsdfMap
        The map the mesh was extracted from.
    mesh : trimesh.Trimesh
    result : ScanResult
    height_edges_m : sequence of float
        Band edges above the ground (the last band is open).

    Returns
    -------
    dict
        ``coverage_pct`` (recomputed, equals ``evaluate``'s), ``by_class``,
        ``by_height``, ``by_cause``, ``by_class_and_cause``, ``by_best_view``,
        ``known_far_detail``.
    """
    from fleetscan.sims.evaluation import point_mesh_distance

    gt, cfg, e_max = setup.gt, setup.cfg, setup.e_max_m
    kept = np.flatnonzero(gt.kept)
    pts, nrm, area = gt.points_W[kept], gt.normals_W[kept], gt.area_m2[kept]
    if len(mesh.faces):
        dist, _, _ = point_mesh_distance(pts, np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64),
                                         4.0 * e_max)
    else:
        dist = np.full(pts.shape[0], np.inf)
    gap = ~(dist <= e_max)
    total = float(area.sum())
    gap_m2 = float(area[gap].sum())
    out: dict[str, Any] = {"coverage_pct": 100.0 * (1.0 - gap_m2 / total), "kept_m2": total,
                           "uncovered_m2": gap_m2}

    cls = surface_class(nrm)
    out["by_class"] = _area_table(cls, SURFACE_CLASSES, area, gap)
    edges = [float(e) for e in height_edges_m]
    h = pts[:, 2] - float(setup.scene.volume.ground_z)
    band = np.clip(np.searchsorted(np.asarray(edges), h, side="right") - 1, 0, len(edges) - 1)
    names = [f"{a:g}-{b:g} m" for a, b in zip(edges[:-1], edges[1:])] + [f">= {edges[-1]:g} m"]
    out["by_height"] = _area_table(band, names, area, gap)

    st = cube_state(tmap, pts)
    cause = np.full(pts.shape[0], 3, dtype=np.int64)  # known (every corner >= W_th) but the mesh is far
    cause[st["w_min"] < cfg.tsdf.w_th] = 2
    cause[st["w_min"] < cfg.tsdf.mesh_min_weight] = 1
    cause[st["w_max"] <= 0.0] = 0
    cause_names = ("a_never_observed", "b1_observed_below_mesh_weight", "b2_observed_below_w_th",
                   "c_known_mesh_beyond_e_max")
    out["by_cause"] = _area_table(cause, cause_names, area, gap)
    out["by_class_and_cause"] = {
        cname: {k: v["uncovered_m2"] for k, v in _area_table(cause[cls == c], cause_names, area[cls == c],
                                                              gap[cls == c]).items()}
        for c, cname in enumerate(SURFACE_CLASSES)}
    far = gap & (cause >= 2)
    out["known_far_detail"] = {
        "uncovered_m2": float(area[far].sum()),
        "no_zero_crossing_in_cube_m2": float(area[far & ~st["sign_change"]].sum()),
        "mesh_within_2_e_max_m2": float(area[far & (dist <= 2.0 * e_max)].sum()),
        "mesh_within_4_e_max_m2": float(area[far & (dist <= 4.0 * e_max)].sum()),
        "no_mesh_within_4_e_max_m2": float(area[far & ~(dist <= 4.0 * e_max)].sum()),
    }

    seen = result.n_seen[kept] > 0
    inc = np.degrees(np.arccos(np.clip(result.best_cos[kept].astype(np.float64), -1.0, 1.0)))
    view = np.zeros(pts.shape[0], dtype=np.int64)
    inc_edges = np.asarray(_INCIDENCE_EDGES_DEG)
    view[seen] = 1 + np.clip(np.searchsorted(inc_edges, inc[seen], side="right") - 1, 0, len(inc_edges) - 2)
    view_names = ["never_seen_by_any_frame"] + [f"best_incidence_{a:g}-{b:g}_deg"
                                                 for a, b in zip(inc_edges[:-1], inc_edges[1:])]
    out["by_best_view"] = _area_table(view, view_names, area, gap)
    n_seen_bins = np.digitize(result.n_seen[kept], [1, 2, 4, 8])
    out["by_n_frames_seen"] = _area_table(n_seen_bins, ["0", "1", "2-3", "4-7", ">=8"], area, gap)
    return out


def pruned_seen_share(setup: CeilingSetup, result: ScanResult) -> dict:
    """How much of the area the pruning dropped the oracle frames nevertheless saw."""
    gt = setup.gt
    dropped = ~gt.kept
    a = gt.area_m2
    return {"pruned_m2": float(a[dropped].sum()),
            "pruned_but_seen_by_oracle_m2": float(a[dropped & (result.n_seen > 0)].sum()),
            "kept_m2": float(a[gt.kept].sum()),
            "kept_seen_by_oracle_m2": float(a[gt.kept & (result.n_seen > 0)].sum())}


# ---------------------------------------------------------------------------
# audit of the visibility pruning


@contextlib.contextmanager
def grazing_limit(deg: float) -> Iterator[None]:
    """Swap ``sims.evaluation``'s 5-degree grazing limit for ``deg`` (restored on exit).

    The limit is a module constant read at call time by ``visible_mask``; no
    parameter exposes it.
    """
    from fleetscan.sims import evaluation

    old = evaluation._MIN_VIEW_COS
    evaluation._MIN_VIEW_COS = math.sin(math.radians(deg))
    try:
        yield
    finally:
        evaluation._MIN_VIEW_COS = old


def audit_pruning(setup: CeilingSetup, mesh, grazing_deg: Sequence[float] = (15.0, 25.0)) -> dict:
    """Kept share and oracle coverage under stricter, robot-consistent visibility pruning.

    Variants (each applied to the currently kept points only, so each kept
    set is a subset of the current one):

    * ``clearance_half_diagonal``: the free space rebuilt with the collision
      radius grown by the free cell's half diagonal, so that a viewing ray
      entering a reachable voxel passes a point that really keeps the radius
      (the current test only checks the voxel centre).
    * ``grazing_<deg>``: the viewing rays at least ``deg`` from grazing.
    * ``clearance_and_grazing_<max deg>``: both.

    Returns
    -------
    dict
        Per variant ``kept_pct`` (of the GT area), ``coverage_pct`` of the oracle
        mesh against it, ``wall_s``; and the current ``kept_pct`` / ``coverage_pct``.
    """
    from fleetscan.sims.evaluation import ViewerModel, evaluate, reachable_free_space, visible_mask

    gt, viewer, vol = setup.gt, setup.viewer, setup.scene.volume
    kept = np.flatnonzero(gt.kept)
    pts, nrm = gt.points_W[kept], gt.normals_W[kept]
    total = float(gt.area_m2.sum())

    def record(mask_kept: np.ndarray, t0: float) -> dict:
        new = np.zeros(gt.n_points, dtype=bool)
        new[kept[mask_kept]] = True
        g2 = replace(gt, kept=new)
        ev = evaluate(g2, mesh, setup.e_max_m)
        return {"kept_pct": 100.0 * float(gt.area_m2[new].sum()) / total, "coverage_pct": ev.coverage_pct,
                "wall_s": time.perf_counter() - t0}

    out: dict[str, Any] = {"current": {"kept_pct": 100.0 * gt.kept_share,
                                       "coverage_pct": evaluate(gt, mesh, setup.e_max_m).coverage_pct}}
    seed = setup.cfg.eval.seed
    t0 = time.perf_counter()
    cell = setup.free_grid.voxel_m
    grown = ViewerModel(kind=viewer.kind, collision_radius_m=viewer.collision_radius_m + 0.5 * math.sqrt(3.0) * cell,
                        max_range_m=viewer.max_range_m, vfov_deg=viewer.vfov_deg,
                        mount_height_m=viewer.mount_height_m, min_range_m=viewer.min_range_m,
                        pitch_deg=viewer.pitch_deg)
    grid2, reach2 = reachable_free_space(gt.vertices_W, gt.faces, vol.lo_W, vol.hi_W, vol.ground_z,
                                         vol.start_area, grown, cell)
    vis_clear = visible_mask(pts, nrm, gt.vertices_W, gt.faces, grid2, reach2, viewer, seed=seed)
    out["clearance_half_diagonal"] = record(vis_clear, t0) | {
        "collision_radius_m": grown.collision_radius_m, "n_reachable_voxels": int(reach2.sum()),
        "n_reachable_voxels_current": int(setup.reachable.sum())}
    for deg in grazing_deg:
        t0 = time.perf_counter()
        with grazing_limit(deg):
            vis = visible_mask(pts, nrm, gt.vertices_W, gt.faces, setup.free_grid, setup.reachable, viewer,
                               seed=seed)
        out[f"grazing_{deg:g}_deg"] = record(vis, t0)
    if grazing_deg:
        t0 = time.perf_counter()
        with grazing_limit(max(grazing_deg)):
            vis = visible_mask(pts, nrm, gt.vertices_W, gt.faces, grid2, reach2, viewer, seed=seed)
        out[f"clearance_and_grazing_{max(grazing_deg):g}_deg"] = record(vis, t0)
    return out


# ---------------------------------------------------------------------------
# command line


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bench_coverage_ceiling", description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene or mesh path (default: powerplant)")
    ap.add_argument("--profile", default=None, help="built-in profile for a mesh file (default: the mesh's own)")
    ap.add_argument("--voxel", type=float, default=None, help="map voxel in metres (default: the scene's)")
    ap.add_argument("--spacing-m", type=float, default=1.0, help="GT thinning cube for the oracle (default 1.0)")
    ap.add_argument("--distances-m", type=float, nargs="+", default=None,
                    help="camera distances along the normal (default: delta_pose and 0.64 delta_pose, "
                         "4.7 and 3.0 m on Powerplant)")
    ap.add_argument("--yaws", type=int, default=4, help="azimuths per flat point and yaws per lattice position")
    ap.add_argument("--grid-m", type=float, default=0.0, help="add a lattice of free positions at this spacing")
    ap.add_argument("--dedup-m", type=float, default=None, help="near-duplicate cell (default 2 voxels)")
    ap.add_argument("--dedup-yaw-deg", type=float, default=15.0, help="near-duplicate yaw bin (default 15)")
    ap.add_argument("--elevation-margin", type=float, default=0.85,
                    help="share of the half vertical FOV a viewing elevation may use (default 0.85)")
    ap.add_argument("--noise", choices=("on", "off"), default="on",
                    help="stereo noise of the primary map (default on; the noise-free map is always made)")
    ap.add_argument("--max-frames", type=int, default=20000, help="subsample the oracle set above this")
    ap.add_argument("--height-bands", type=float, nargs="+", default=[0.0, 1.0, 3.0, 6.0, 9.0, 12.0, 15.0],
                    help="height band edges above the ground (m)")
    ap.add_argument("--no-audit", action="store_true", help="skip the visibility-pruning audit")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: numba's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="output directory")
    return ap


def run(args: argparse.Namespace) -> dict:
    """The whole benchmark; returns the JSON-ready report (also written to ``args.out``)."""
    from fleetscan.agent.mapping.mesh import extract_mesh, write_ply
    from fleetscan.sims.evaluation import evaluate

    t_start = time.perf_counter()
    if args.threads is not None:
        if not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
            raise ConfigError(f"--threads must be in [1, {numba.config.NUMBA_NUM_THREADS}], got {args.threads}")
        numba.set_num_threads(args.threads)
    if args.max_frames < 1:
        raise ConfigError(f"--max-frames must be >= 1, got {args.max_frames}")
    setup = build_setup(args.scene, voxel_m=args.voxel, noise=args.noise == "on", profile=args.profile,
                        seed=args.seed)
    cfg, gt = setup.cfg, setup.gt
    print(f"scene {setup.scene.name}: voxel {cfg.tsdf.voxel_m} m, e_max {setup.e_max_m:.4f} m, GT {gt.n_points} "
          f"points, kept {gt.n_kept} ({100 * gt.kept_share:.1f} % of {gt.area_m2.sum():.0f} m^2), "
          f"GT built in {setup.gt_s:.1f} s", flush=True)
    delta = cfg.viewpoints.delta_pose_m
    distances = args.distances_m if args.distances_m else [delta, 0.64 * delta]
    dedup = args.dedup_m if args.dedup_m is not None else 2.0 * cfg.tsdf.voxel_m
    t = time.perf_counter()
    vp = oracle_viewpoints(setup, distances, args.spacing_m, args.yaws, elevation_margin=args.elevation_margin,
                           grid_m=args.grid_m, dedup_m=dedup, dedup_yaw_deg=args.dedup_yaw_deg, seed=args.seed)
    vp_s = time.perf_counter() - t
    pos, yaw = vp.pop("positions_W"), vp.pop("yaws_rad")
    src = vp.pop("source")
    subsampled = pos.shape[0] > args.max_frames
    if subsampled:
        pick = np.sort(np.random.default_rng([args.seed, 5]).choice(pos.shape[0], args.max_frames, replace=False))
        pos, yaw, src = pos[pick], yaw[pick], src[pick]
    print(f"oracle: {vp['n_sample_points']} sample points ({vp['n_sample_points_with_any_view']} with a feasible "
          f"camera), {vp['n_raw_poses']} poses -> {vp['n_poses']} after dedup"
          + (f" -> {pos.shape[0]} subsampled" if subsampled else "") + f" ({vp_s:.1f} s)", flush=True)
    if pos.shape[0] == 0:
        raise InputDataError("no feasible oracle viewpoint: check the scene volume and the collision radius")
    res = scan(setup, pos, yaw, seed=args.seed, progress_every=1000)
    print(f"scanned {res.n_frames} frames at {res.timing_s['frames_per_s']:.1f} frames/s", flush=True)

    maps = {"noise_off": res.map_exact}
    if res.map_noisy is not None:
        maps["noise_on"] = res.map_noisy
    primary = "noise_on" if res.map_noisy is not None else "noise_off"
    metrics, meshes = {}, {}
    for name, tmap in maps.items():
        mesh = extract_mesh(tmap, cfg.tsdf.mesh_min_weight)
        meshes[name] = mesh
        metrics[name] = evaluate(gt, mesh, setup.e_max_m).to_dict() | {"mesh_triangles": int(len(mesh.faces))}
    t = time.perf_counter()
    gap = gap_breakdown(setup, maps[primary], meshes[primary], res, args.height_bands)
    gap_s = time.perf_counter() - t
    audit = None
    if not args.no_audit:
        t = time.perf_counter()
        audit = audit_pruning(setup, meshes[primary])
        audit["wall_s"] = time.perf_counter() - t
    report = {
        "scene": setup.scene.name, "scene_arg": args.scene, "voxel_m": cfg.tsdf.voxel_m, "e_max_m": setup.e_max_m,
        "w_th": cfg.tsdf.w_th, "mesh_min_weight": cfg.tsdf.mesh_min_weight,
        "viewer": vars(setup.viewer) | {}, "primary": primary,
        "gt": {"n_points": gt.n_points, "n_kept": gt.n_kept, "kept_pct": 100.0 * gt.kept_share,
               "area_m2": float(gt.area_m2.sum()), "free_cell_m": gt.free_cell_m,
               "n_reachable_voxels": gt.n_reachable_voxels, "build_s": setup.gt_s},
        "oracle": vp | {"distances_m": list(map(float, distances)), "spacing_m": args.spacing_m,
                        "yaws": args.yaws, "grid_m": args.grid_m, "dedup_m": dedup,
                        "dedup_yaw_deg": args.dedup_yaw_deg, "elevation_margin": args.elevation_margin,
                        "subsampled": bool(subsampled), "n_frames": res.n_frames,
                        "n_frames_by_source": {s: int((src == k).sum())
                                               for k, s in enumerate(("normal", "fallback_direction", "lattice"))},
                        "build_s": vp_s},
        "metrics": metrics,
        "coverage_pct": metrics[primary]["coverage_pct"],
        "rmse_cm": metrics[primary]["rmse_cm"],
        "coverage_noise_off_pct": metrics["noise_off"]["coverage_pct"],
        "gap": gap | {"wall_s": gap_s},
        "pruned_vs_seen": pruned_seen_share(setup, res),
        "audit": audit,
        "timing_s": res.timing_s | {"total_s": time.perf_counter() - t_start},
    }
    os.makedirs(args.out, exist_ok=True)
    write_ply(meshes[primary], os.path.join(args.out, "mesh.ply"))
    with open(os.path.join(args.out, "poses.json"), "w") as fh:
        json.dump([{"p": [float(v) for v in p + np.array([0.0, 0.0, cfg.uav.camera_mount_height_m])],
                    "yaw": float(y), "pitch": float(cfg.camera.pitch_rad)} for p, y in zip(pos, yaw)], fh)
    with open(os.path.join(args.out, "ceiling.json"), "w") as fh:
        json.dump(report, fh, indent=2, allow_nan=False)
    print_summary(report)
    return report


def print_summary(rep: dict) -> None:
    """Human-readable digest of the report."""
    g = rep["gap"]
    print(f"\n== coverage ceiling, {rep['scene']} (voxel {rep['voxel_m']} m, e_max {rep['e_max_m']:.3f} m) ==")
    print(f"viewpoints: {rep['oracle']['n_frames']}  (subsampled: {rep['oracle']['subsampled']})")
    for name, m in rep["metrics"].items():
        rmse = m["rmse_cm"]
        print(f"  {name:9s}: coverage {m['coverage_pct']:.2f} %, RMSE "
              f"{'-' if rmse is None else f'{rmse:.2f}'} cm, outliers {m['outlier_pct']}")
    print(f"kept GT area {g['kept_m2']:.0f} m^2, not covered ({rep['primary']}) {g['uncovered_m2']:.0f} m^2")
    for table in ("by_class", "by_height", "by_cause", "by_best_view", "by_n_frames_seen"):
        print(f"  {table}:")
        for k, v in g[table].items():
            pct = v["uncovered_pct_of_label"]
            gp = v["pct_of_gap"]
            print(f"    {k:34s} kept {v['kept_m2']:8.0f} m^2  uncovered {v['uncovered_m2']:8.0f} m^2 "
                  f"({'-' if pct is None else f'{pct:5.1f}'} % of it, "
                  f"{'-' if gp is None else f'{gp:5.1f}'} % of the gap)")
    print(f"  known_far_detail: {json.dumps({k: round(v, 1) for k, v in g['known_far_detail'].items()})}")
    print(f"  pruned_vs_seen: {json.dumps({k: round(v, 1) for k, v in rep['pruned_vs_seen'].items()})}")
    if rep["audit"]:
        print("  pruning audit (kept % of GT area, oracle coverage %):")
        for k, v in rep["audit"].items():
            if isinstance(v, dict):
                print(f"    {k:34s} kept {v['kept_pct']:6.2f} %  coverage {v['coverage_pct']:6.2f} %")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(argv) if argv is not None else None)
    try:
        run(args)
    except FleetscanError as exc:
        print(f"bench_coverage_ceiling: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
