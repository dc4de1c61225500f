"""``fleetscan run``: a reconstruction mission, evaluated, with metrics, mesh and a paths figure.

``--transport inproc`` runs every core in this process under a simulated
clock (deterministic for a seed); ``--transport zenoh`` (the default) runs
every robot (and the base station) as its own process over Zenoh on
loopback, see deploy/launcher.py.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import resource
import time

import numpy as np

from fleetscan.common.config import as_dict
from fleetscan.common.errors import ConfigError

log = logging.getLogger("fleetscan.run")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleetscan run", description=__doc__.splitlines()[0])
    ap.add_argument("--transport", choices=("zenoh", "inproc"), default="zenoh",
                    help="zenoh (default): one process per robot over Zenoh; inproc: all cores in this process")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                    help="zenoh: lockstep simulated clock (default) or wall time")
    ap.add_argument("--rate", type=float, default=1.0, help="zenoh --clock realtime: simulated s per wall s")
    ap.add_argument("--scene", default="powerplant", help="built-in scene or a mesh path (default powerplant)")
    ap.add_argument("--robots", type=int, help="number of robots of the scene's default kind")
    ap.add_argument("--fleet", help="robot kinds and counts, e.g. uav:3 or uav:2,ugv:1")
    ap.add_argument("--arch", choices=("single", "centralized", "distributed"), help="default: distributed")
    ap.add_argument("--planner", choices=("tsga", "nnb"), help="default tsga")
    ap.add_argument("--voxel", type=float, help="voxel size in metres (default: the scene's)")
    ap.add_argument("--plan-voxel", type=float, metavar="M",
                    help="experimental: plan on the map pooled to this voxel (a whole multiple of --voxel, at "
                         "most its truncation distance; e.g. --voxel 0.1 --plan-voxel 0.3; default: the map's; "
                         "README, Decisions 'Planning lattice', for its safety audit)")
    ap.add_argument("--range", nargs=2, type=float, metavar=("MIN", "MAX"), help="camera range in metres")
    ap.add_argument("--lambda-tc", type=float, help="inter-cluster penalty")
    ap.add_argument("--lambda-ic", type=float, help="intra-cluster penalty")
    ap.add_argument("--noise", choices=("on", "off"), help="stereo depth noise (default on)")
    ap.add_argument("--drift", choices=("on", "off"), help="odometry drift (default off)")
    ap.add_argument("--max-sim-time", type=float, help="time cap in simulated seconds (default 1800)")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--config", help="TOML/YAML file (sections camera, noise, drift, tsdf, viewpoints, planner, uav, "
                                     "ugv, eval; top-level keys of the mission)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--out", default="out/run", help="output directory (default out/run)")
    ap.add_argument("--state-dir", help="distributed: persist each robot's private patches here "
                                        "(a restarted robot recovers them; default OUT/state when --kill is given)")
    ap.add_argument("--base-fallback", type=float, metavar="S",
                    help="centralized: a robot that has not heard from the base station for S seconds falls back "
                         "to distributed operation (default 30; inf: never, it only freezes)")
    from fleetscan.sims.faults import add_fault_arguments

    add_fault_arguments(ap)
    ap.add_argument("--threads", type=int, metavar="N",
                    help="inproc: threads of the parallel kernels (default: all cores numba sees; results do not "
                         "depend on it; give 1 when other missions share the cores)")
    ap.add_argument("--coverage-every", type=float, metavar="S",
                    help="inproc: evaluate the map every S simulated seconds (metrics.json coverage_timeline)")
    ap.add_argument("--record", metavar="FILE", help="write every message of the mission to this MCAP file (zenoh: "
                                                     "a recorder process next to the fleet; read it with "
                                                     "fleetscan replay FILE --summary)")
    return ap


def cli_overrides(args) -> dict:
    from fleetscan.sims.mission_config import parse_fleet

    o: dict = {}
    if args.fleet and args.robots:
        raise ConfigError("give --robots or --fleet, not both")
    if args.fleet:
        o["fleet"] = parse_fleet(args.fleet)
    if args.arch:
        o["arch"] = args.arch
    if getattr(args, "base_fallback", None) is not None:
        o["base_fallback_timeout_s"] = args.base_fallback
    if args.max_sim_time is not None:
        o["max_sim_time_s"] = args.max_sim_time
    if args.seed is not None:
        o["seed"] = args.seed
    if args.voxel is not None:
        o["tsdf"] = {"voxel_m": args.voxel}
    if args.range is not None:
        o["camera"] = {"min_range_m": args.range[0], "max_range_m": args.range[1]}
    if args.noise is not None:
        o["noise"] = {"enabled": args.noise == "on"}
    if args.drift is not None:
        o["drift"] = {"enabled": args.drift == "on"}
    pl = {}
    if args.planner:
        pl["kind"] = args.planner
    if args.lambda_tc is not None:
        pl["lambda_tc"] = args.lambda_tc
    if args.lambda_ic is not None:
        pl["lambda_ic"] = args.lambda_ic
    if args.plan_voxel is not None:
        pl["voxel_m"] = args.plan_voxel
    if pl:
        o["planner"] = pl
    return o


def paths_figure(scene, trajectories: dict, starts: dict, path: str, viewpoints: dict | None = None) -> None:
    """Top and side views of the structure with each robot's path in its colour (like Fig. 5);
    ``viewpoints`` ({robot: (k, 3) float64}) are drawn as crosses in the robot's colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mesh = scene.structure
    rng = np.random.default_rng(0)
    pts, _ = __import__("trimesh").sample.sample_surface(mesh, min(40000, max(2000, len(mesh.faces) * 4)), seed=0) \
        if len(mesh.faces) else (np.zeros((0, 3)), None)
    del rng
    fig, axes = plt.subplots(1, 2, figsize=(14, 6))
    colors = ["tab:green", "tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
    for ax, (i, j, name) in zip(axes, [(0, 1, "top view (x, y)"), (0, 2, "side view (x, z)")]):
        ax.scatter(pts[:, i], pts[:, j], s=0.2, c="0.6", rasterized=True)
        for k, (rid, traj) in enumerate(sorted(trajectories.items())):
            traj = np.asarray(traj)
            if len(traj):
                ax.plot(traj[:, i], traj[:, j], "-", lw=1.2, color=colors[k % len(colors)], label=f"robot {rid}")
            vp = np.asarray((viewpoints or {}).get(rid, np.zeros((0, 3)))).reshape(-1, 3)
            if len(vp):
                ax.plot(vp[:, i], vp[:, j], "x", ms=4, mew=1.0, color=colors[k % len(colors)])
        for rid, s in starts.items():
            ax.plot(s[i], s[j], "o", color="magenta", ms=6)
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i] + " [m]")
        ax.set_ylabel("xyz"[j] + " [m]")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{scene.name}: robot paths (magenta: start)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _stage_summary(stage_s: dict) -> dict:
    return {k: {"median_s": float(np.median(v)), "max_s": float(np.max(v)), "n": len(v)}
            for k, v in sorted(stage_s.items()) if v}


def mission_viewer(cfg):
    """Where the fleet's cameras can be (for pruning invisible ground truth).

    A mixed fleet is judged by its UAVs: they reach everything a ground robot sees and more.
    """
    from fleetscan.sims.evaluation import ViewerModel

    kind = "uav" if "uav" in cfg.fleet else "ugv"
    rc = cfg.robot_config(kind)
    return ViewerModel(kind=kind, collision_radius_m=rc.collision_radius_m, max_range_m=cfg.camera.max_range_m,
                       vfov_deg=cfg.camera.vfov_deg, mount_height_m=rc.camera_mount_height_m,
                       min_range_m=cfg.camera.min_range_m)


def mission_ground_truth(cfg, scene):
    """The scene's GroundTruth as every evaluation of a mission uses it (final and coverage timeline)."""
    from fleetscan.sims.evaluation import build_ground_truth

    vol = scene.volume
    return build_ground_truth(scene.structure, vol.lo_W, vol.hi_W, vol.ground_z, vol.start_area, cfg.eval,
                              viewer=mission_viewer(cfg))


def progress_bar(total_s: float):
    """A tqdm bar over simulated seconds and the ``progress(now_s, info)`` callback that drives it."""
    import sys

    from tqdm import tqdm

    # Into a log file (CI, nohup) every redraw is a line of its own: one every 30 s is enough there.
    interactive = sys.stderr.isatty()
    bar = tqdm(total=int(total_s), unit="sim-s", dynamic_ncols=True, leave=True,
               mininterval=0.1 if interactive else 30.0)

    def on_progress(now_s, info):
        bar.n = int(now_s)
        bar.set_postfix(ISEs=info.get("n_ises"), path_m=f"{info['path_m']:.0f}", refresh=False)
        bar.update(0)  # redraws only when mininterval has passed
    return bar, on_progress


def evaluate_outputs(cfg, scene, final_map, trajectories: dict, starts: dict, out_dir: str,
                     ground_truth=None) -> tuple[dict, float]:
    """Mesh, ground-truth evaluation, paths figure and trajectories of a finished mission.

    ``ground_truth`` is a :class:`fleetscan.sims.evaluation.GroundTruth` already built for this
    scene and config (the coverage timeline's); None builds it (10-20 s on the Powerplant).

    Returns
    -------
    evaluation : dict
    eval_wall_s : float
    """
    from fleetscan.agent.mapping.mesh import extract_mesh, write_ply
    from fleetscan.sims.evaluation import default_e_max, evaluate

    t = time.perf_counter()
    mesh = extract_mesh(final_map, cfg.tsdf.mesh_min_weight)
    write_ply(mesh, os.path.join(out_dir, "mesh.ply"))
    gt = ground_truth if ground_truth is not None else mission_ground_truth(cfg, scene)
    e_max = cfg.eval.e_max_m or default_e_max(cfg.tsdf.voxel_m)
    ev = evaluate(gt, mesh, e_max).to_dict()
    from fleetscan.sims.evaluation import trajectory_clearance

    rcs = {i + 1: cfg.robot_config(kind) for i, kind in enumerate(cfg.fleet)}
    ev["gt_clearance"] = trajectory_clearance(
        scene.structure, {r: t for r, t in trajectories.items() if r in rcs},
        {r: rc.collision_radius_m for r, rc in rcs.items()},
        {r: 0.5 * rc.camera_mount_height_m for r, rc in rcs.items() if rc.kind == "ugv"},
        tolerance_m=0.5 * math.sqrt(3.0) * cfg.tsdf.voxel_m,
        ground_z_m={r: scene.volume.ground_z for r, rc in rcs.items() if rc.kind == "uav"})
    eval_s = time.perf_counter() - t
    paths_figure(scene, trajectories, starts, os.path.join(out_dir, "paths.png"))
    np.savez_compressed(os.path.join(out_dir, "trajectories.npz"),
                        **{f"robot_{k}": v for k, v in trajectories.items()})
    return ev, eval_s


def write_metrics(out_dir: str, metrics: dict) -> None:
    with open(os.path.join(out_dir, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def reconvergence_summary(record) -> float | None:
    """The slowest re-convergence after a scripted partition (None: no partition, or one never healed)."""
    if not record or any(r["reconvergence_s"] is None for r in record):
        return None
    return float(max(r["reconvergence_s"] for r in record))


def recording_summary(path: str) -> dict:
    """metrics.json's ``recording``: ``{"path", "messages", "bytes", "decode_failures"}`` of an MCAP file
    (:func:`fleetscan.deploy.recording.read_summary`); counts None and ``error`` set if it is unreadable."""
    from fleetscan.common.errors import InputDataError
    from fleetscan.deploy.recording import read_summary

    path = os.path.abspath(path)
    try:
        s = read_summary(path)
    except InputDataError as exc:
        log.error("the recording is unreadable: %s", exc)
        return {"path": path, "messages": None, "bytes": None, "decode_failures": None, "error": str(exc)}
    return {"path": path, "messages": s["messages"], "bytes": s["bytes"], "decode_failures": s["decode_failures"]}


def run_inproc(cfg, scene, out_dir: str, progress: bool = True, faults=None, state_dir: str | None = None,
               record: str | None = None, coverage_every_s: float | None = None,
               numba_threads: int | None = None) -> dict:
    """Run, evaluate and write the outputs; returns the metrics dict.

    ``faults`` is a :class:`fleetscan.sims.faults.FaultPlan` (None: a perfect network);
    ``state_dir`` where the robots persist their patches (distributed);
    ``coverage_every_s`` samples coverage over time (:mod:`fleetscan.deploy.timeline`);
    ``numba_threads`` threads of the parallel kernels (None: all; see
    :func:`fleetscan.sims.mission.with_mission_threads`).
    """
    from fleetscan.sims.mission import InprocMission, fallback_record, using_numba_threads

    os.makedirs(out_dir, exist_ok=True)
    bar, on_progress = progress_bar(cfg.max_sim_time_s) if progress else (None, None)
    timeline = None
    if coverage_every_s:
        from fleetscan.deploy.timeline import CoverageTimeline

        timeline = CoverageTimeline(cfg, scene, coverage_every_s)
        on_progress = timeline.wrap(on_progress)
    mission = InprocMission(cfg, scene, progress=on_progress, faults=faults, state_dir=state_dir,
                            numba_threads=numba_threads)
    log.info("in-process mission: %d numba thread(s)", mission.numba_threads)
    if timeline is not None:
        timeline.mission = mission
    starts = {s.robot_id: s.body.position_W.copy() for s in mission.robots}
    if record:
        from fleetscan.deploy.recording import MissionRecorder

        from fleetscan.deploy.recording import inproc_status_tap

        mission.recorder = MissionRecorder(record, mission.mission_key, mission.world.node_ids, as_dict(cfg),
                                           mission.faults.to_dict() if mission.faults is not None else {},
                                           foxglove=True)
        mission.progress = inproc_status_tap(mission.recorder, mission, mission.progress)
    try:
        result = mission.run()
        if bar is not None:
            bar.close()
        with using_numba_threads(mission.numba_threads):  # --threads 1 on shared cores holds for the evaluation too
            ev, eval_s = evaluate_outputs(cfg, scene, result.final_map, result.trajectories, starts, out_dir,
                                          ground_truth=timeline.ground_truth() if timeline is not None else None)
        if mission.recorder is not None:  # the final mesh is the recording's last message
            mission.recorder.add_mesh_file(os.path.join(out_dir, "mesh.ply"), result.completion_time_s)
    finally:
        if mission.recorder is not None:
            mission.recorder.close()
    sim_t = result.completion_time_s
    bus = result.bus
    sampling_s = timeline.wall_s if timeline is not None else 0.0
    mission_wall_s = result.wall_time_s - sampling_s
    metrics = {
        "scene": scene.name,
        "arch": cfg.arch,
        "planner": cfg.planner.kind,
        "n_robots": len(cfg.fleet),
        "fleet": list(cfg.fleet),
        "finished": result.finished,
        "termination_reason": result.reason,
        "completion_time_s": sim_t,
        "path_length_m": {"total": float(sum(result.path_length_m.values())),
                          "per_robot": {str(k): v for k, v in result.path_length_m.items()}},
        "coverage_pct": ev.get("coverage_pct"),
        "err_mean_cm": ev.get("err_mean_cm"),
        "err_std_cm": ev.get("err_std_cm"),
        "rmse_cm": ev.get("rmse_cm"),
        "outlier_pct": ev.get("outlier_pct"),
        "n_replans": result.replans,
        "planning_wall_s": _stage_summary(result.plan_stage_s),
        "wall_time_s": result.wall_time_s,
        "eval_wall_s": eval_s,
        "coverage_timeline": timeline.rows if timeline is not None else None,
        # the timeline's meshing and evaluation run inside the mission loop but are measurement, not mission
        "coverage_sampling_wall_s": sampling_s,
        "gt_clearance": ev.get("gt_clearance"),
        "robot_separation": result.separation or None,
        "real_time_factor": (result.sim_time_s / mission_wall_s) if mission_wall_s > 0 else None,
        "numba_threads": mission.numba_threads,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "data_exchanged_bytes": bus["data_exchanged_bytes"],
        "data_delivered_bytes": bus["data_delivered_bytes"],
        "bandwidth_mbps": (8e-6 * bus["data_exchanged_bytes"] / sim_t) if sim_t and sim_t > 0 else None,
        "bus": bus,
        "core_stats": {str(k): v for k, v in result.core_stats.items()},
        "time_budget_s": {str(k): v for k, v in result.time_budget_s.items()},
        "stops": {str(k): v for k, v in result.stops.items()},
        "evaluation": ev,
        "config": as_dict(cfg),
        "faults": result.faults,
        "fallbacks": fallback_record(result.core_stats),
        "reconvergence_s": reconvergence_summary(result.faults.get("reconvergence")),
    }
    if record:
        metrics["recording"] = recording_summary(record)
    write_metrics(out_dir, metrics)
    return metrics


def run_main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from fleetscan.sims.mission_config import build_mission_config
    from fleetscan.sims.scenes import get_scene

    scene = get_scene(args.scene)
    overrides = cli_overrides(args)
    if args.robots:
        overrides["fleet"] = (scene.profile.robot_kind,) * args.robots
    cfg = build_mission_config(scene, args.config, overrides)
    log.info("effective config: %s", json.dumps(as_dict(cfg)))
    from fleetscan.sims.faults import fault_plan_from_args

    faults = fault_plan_from_args(args)
    state_dir = args.state_dir
    if state_dir is None and faults.kills:
        state_dir = os.path.join(args.out, "state")
    if faults.active:
        log.info("fault plan: %s", faults.spelling())
    if args.threads is not None and args.transport == "zenoh":
        raise ConfigError("--threads is for --transport inproc (each fleet process runs one thread)")
    if args.transport == "zenoh" and args.coverage_every:
        raise ConfigError("--coverage-every runs in-process (--transport inproc): the fleet's maps live in "
                          "the agent processes")
    if args.transport == "zenoh":
        from fleetscan.deploy.launcher import run_zenoh

        if not args.rate > 0:
            raise ConfigError("--rate must be > 0")
        if args.clock != "lockstep" and faults.process_events():
            raise ConfigError("--kill / --restart / --freeze over zenoh need --clock lockstep")
        metrics = run_zenoh(cfg, scene, args.out, scene_arg=args.scene, clock=args.clock, rate=args.rate,
                            progress=not args.no_progress, faults=faults if faults.active else None,
                            state_dir=state_dir, record=args.record)
    else:
        metrics = run_inproc(cfg, scene, args.out, progress=not args.no_progress,
                             faults=faults if faults.active else None, state_dir=state_dir, record=args.record,
                             coverage_every_s=args.coverage_every, numba_threads=args.threads)
    keys = ("finished", "termination_reason", "completion_time_s", "coverage_pct", "rmse_cm", "wall_time_s",
            "real_time_factor", "data_exchanged_bytes")
    summary = {k: metrics[k] for k in keys}
    summary["path_length_m"] = metrics["path_length_m"]["total"]
    # the two safety audits: bodies against the true mesh, and robots against each other
    clear = metrics.get("gt_clearance") or {}
    summary["closest_to_mesh_m"] = clear.get("min_distance_m")
    summary["mesh_samples_in_collision"] = clear.get("n_in_collision")
    sep = metrics.get("robot_separation") or {}
    summary["closest_robot_pair_m"] = sep.get("min_distance_m")
    summary["robot_contact_s"] = sep.get("contact_s")
    print(json.dumps(summary, indent=2))
    print(f"outputs in {args.out}/ (metrics.json, mesh.ply, paths.png)")
    return 0
