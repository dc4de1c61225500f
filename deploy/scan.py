"""``fleetscan scan``: integrate one depth frame per pose, mesh the map and evaluate it.

The perception pipeline without a planner: scene -> depth camera -> TSDF ->
marching cubes -> ground-truth evaluation.  Writes ``DIR/mesh.ply`` and
``DIR/metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time

import numpy as np

from fleetscan.common.config import CameraConfig, EvalConfig, as_dict, load_config_file, replace_checked
from fleetscan.common.errors import ConfigError, InputDataError
from fleetscan.common.geometry import camera_pose

log = logging.getLogger("fleetscan.scan")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleetscan scan", description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene name or a mesh path (default: powerplant)")
    ap.add_argument("--poses", help="POSES.json: list of {'p': [x,y,z], 'yaw': rad, 'pitch': rad}; default: built-in orbit")
    ap.add_argument("--voxel", type=float, help="voxel size in metres (default: the scene's Table II value)")
    ap.add_argument("--range", nargs=2, type=float, metavar=("MIN", "MAX"), help="camera range in metres")
    ap.add_argument("--noise", choices=("on", "off"), default="on", help="stereo depth noise (default: on)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", help="TOML/YAML file with [camera], [noise], [tsdf], [eval] sections")
    ap.add_argument("--orbit-spacing", type=float, default=1.0, help="metres between orbit poses (default 1.0)")
    ap.add_argument("--out", required=True, help="output directory")
    return ap


def scan_configs(args, scene) -> dict:
    """Effective configs: scene profile, then the config file, then the command line."""
    prof = scene.profile
    camera = prof.camera_config()
    tsdf = prof.tsdf_config()
    noise = replace_checked(prof.stereo_noise_config(), {"enabled": args.noise == "on"})
    evalc = EvalConfig(seed=args.seed)
    if args.config:
        data = load_config_file(args.config)
        unknown = set(data) - {"camera", "noise", "tsdf", "eval"}
        if unknown:
            raise ConfigError(f"{args.config}: unknown sections {sorted(unknown)} (scan knows camera, noise, tsdf, eval)")
        camera = replace_checked(camera, data.get("camera", {}), "camera.")
        noise = replace_checked(noise, data.get("noise", {}), "noise.")
        tsdf = replace_checked(tsdf, data.get("tsdf", {}), "tsdf.")
        evalc = replace_checked(evalc, data.get("eval", {}), "eval.")
    if args.voxel is not None:
        tsdf = replace_checked(tsdf, {"voxel_m": args.voxel})
    if args.range is not None:
        camera = replace_checked(camera, {"min_range_m": args.range[0], "max_range_m": args.range[1]})
    return {"camera": camera, "noise": noise, "tsdf": tsdf, "eval": evalc}


def default_orbit(scene, camera: CameraConfig, spacing_m: float) -> list[dict]:
    """Built-in survey loop: outdoors around the structure at one loop per ~4 m of height, at a
    stand-off of 60% of the max range; indoors one loop inside the room, looking out and then in."""
    from fleetscan.sims.trajectories import orbit_poses

    lo, hi = scene.structure.bounds
    indoor = scene.profile.robot_kind == "ugv"
    standoff = 0.6 * camera.max_range_m
    if indoor:
        vlo, vhi = np.asarray(scene.volume.lo_W), np.asarray(scene.volume.hi_W)
        room = min(vhi[0] - vlo[0], vhi[1] - vlo[1])
        standoff = min(standoff, 0.3 * room)
        z = scene.volume.ground_z + scene.profile.camera_mount_height_m
        # the same loop twice: looking out at the walls, then in at what stands in the room
        out = orbit_poses(vlo, vhi, standoff_m=standoff, spacing_m=spacing_m, heights_m=[z], indoor=True)
        inward = [dict(p, yaw=float(np.arctan2(np.sin(p["yaw"] + np.pi), np.cos(p["yaw"] + np.pi)))) for p in out]
        return out + inward
    height = hi[2] - lo[2]
    # A vertical FOV of 60 deg at ~5 m stand-off sees ~5.5 m of wall: loops every ~4 m of height.
    n_levels = max(1, int(np.ceil(height / 4.0)))
    heights = [lo[2] + (i + 0.5) * height / n_levels for i in range(n_levels)]
    return orbit_poses(lo, hi, standoff_m=standoff, spacing_m=spacing_m, heights_m=heights)


def scan_viewer(scene, camera: CameraConfig):
    """Where the scanning camera can be, for pruning invisible ground truth: the scene's robot kind."""
    from fleetscan.sims.evaluation import ViewerModel

    prof = scene.profile
    return ViewerModel(kind=prof.robot_kind, collision_radius_m=prof.collision_radius_m,
                       max_range_m=camera.max_range_m, vfov_deg=camera.vfov_deg,
                       mount_height_m=prof.camera_mount_height_m if prof.robot_kind == "ugv" else 0.0,
                       min_range_m=camera.min_range_m)


def run_scan(scene, poses: list[dict], cfg: dict, seed: int) -> tuple[object, dict]:
    """Integrate every pose; returns (mesh, metrics)."""
    from fleetscan.sims.mission import mapping_grid
    from fleetscan.agent.mapping.mesh import extract_mesh
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.sims.camera import DepthCamera
    from fleetscan.sims.evaluation import build_ground_truth, default_e_max, evaluate

    if not poses:
        raise InputDataError("the pose list is empty: nothing to scan")
    camera_cfg, tsdf_cfg = cfg["camera"], cfg["tsdf"]
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    camera = DepthCamera(scene.render_mesh, camera_cfg, cfg["noise"])
    spec = mapping_grid(scene, tsdf_cfg)
    tmap = TsdfMap(spec, tsdf_cfg)
    timings["setup_s"] = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    intr = camera_cfg.intrinsics
    t_render = t_integrate = 0.0
    for pose in poses:
        T_W_C = camera_pose(pose["p"], pose["yaw"], pose.get("pitch", 0.0))
        t = time.perf_counter()
        depth = camera.render(T_W_C, rng)
        t_render += time.perf_counter() - t
        t = time.perf_counter()
        tmap.integrate(depth, intr, T_W_C, camera_cfg.max_range_m)
        t_integrate += time.perf_counter() - t
    timings["render_s"] = t_render
    timings["integrate_s"] = t_integrate
    t = time.perf_counter()
    mesh = extract_mesh(tmap, tsdf_cfg.mesh_min_weight)
    timings["mesh_s"] = time.perf_counter() - t
    t = time.perf_counter()
    gt = build_ground_truth(scene.structure, scene.volume.lo_W, scene.volume.hi_W, scene.volume.ground_z,
                            scene.volume.start_area, cfg["eval"], viewer=scan_viewer(scene, camera_cfg))
    timings["gt_s"] = time.perf_counter() - t
    t = time.perf_counter()
    e_max = cfg["eval"].e_max_m or default_e_max(tsdf_cfg.voxel_m)
    result = evaluate(gt, mesh, e_max).to_dict()
    timings["eval_s"] = time.perf_counter() - t
    n = len(poses)
    metrics = {
        **{k: result.get(k) for k in ("coverage_pct", "err_mean_cm", "err_std_cm", "rmse_cm", "outlier_pct")},
        "frames": n,
        "voxel_m": tsdf_cfg.voxel_m,
        "e_max_m": e_max,
        "render_ms_per_frame": 1e3 * t_render / n,
        "integrate_ms_per_frame": 1e3 * t_integrate / n,
        "timing_s": timings,
        "map_bytes": int(tmap.memory_bytes),
        "mesh_triangles": int(len(mesh.faces)),
        "evaluation": result,
    }
    return mesh, metrics


def scan_main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from fleetscan.agent.mapping.mesh import write_ply
    from fleetscan.sims.scenes import get_scene
    from fleetscan.sims.trajectories import load_poses

    t_start = time.perf_counter()
    scene = get_scene(args.scene)
    cfg = scan_configs(args, scene)
    log.info("effective config: %s", json.dumps({k: as_dict(v) for k, v in cfg.items()}))
    poses = load_poses(args.poses) if args.poses else default_orbit(scene, cfg["camera"], args.orbit_spacing)
    log.info("scene %s: %d poses, voxel %.3f m", scene.name, len(poses), cfg["tsdf"].voxel_m)
    mesh, metrics = run_scan(scene, poses, cfg, args.seed)
    os.makedirs(args.out, exist_ok=True)
    write_ply(mesh, os.path.join(args.out, "mesh.ply"))
    metrics["wall_s"] = time.perf_counter() - t_start
    metrics["scene"] = scene.name
    metrics["config"] = {k: as_dict(v) for k, v in cfg.items()}
    with open(os.path.join(args.out, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2)
    summary = {k: metrics[k] for k in ("coverage_pct", "err_mean_cm", "err_std_cm", "rmse_cm", "frames", "wall_s")}
    print(json.dumps(summary, indent=2))
    return 0
