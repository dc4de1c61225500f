"""``fleetscan bench <name>``: benchmarks that print a table of figures and write them as JSON.

Sub-benchmarks are registered in :data:`BENCHMARKS` (name -> (entry point,
one-line help)); ``fleetscan bench`` without a name lists them.

``fleetscan bench perception`` measures the perception front end of one
robot on a scene with its Table II parameters (Powerplant by default), all
in one run:

1. depth rendering (embree ray casting + stereo noise) per frame, on
   ``--frames`` poses spread evenly over those poses of the scan command's
   survey orbit (:func:`fleetscan.deploy.scan.default_orbit`) that see a
   surface in at least :data:`MIN_SURFACE_FRACTION` of their pixels (the
   orbit's upper loops partly look over the structure at nothing, and Open3D
   aborts on a frame without a surface);
2. TSDF integration per frame, ours (:class:`~fleetscan.agent.mapping.tsdf.TsdfMap`
   on :func:`~fleetscan.sims.mission.mapping_grid`) against Open3D's tensor
   ``VoxelBlockGrid`` on CPU, same frames, voxel and truncation, for each
   ``--voxels`` size; both through ``benchmarks/open3d_peer.py`` (one
   warm-up frame into a throw-away volume, then the best of ``--repeats``
   passes into a fresh volume);
3. ISE extraction, ISE directions, clearance, viewpoint generation and
   merging, timed separately as :meth:`MissionPlanner.replan
   <fleetscan.agent.planning.pipeline.MissionPlanner.replan>` calls them, on
   the map of the scene's voxel size after the whole orbit was integrated
   (one untimed warm-up pass, then the best of ``--repeats``);
4. memory: bytes per voxel of the dense map, the size of a 0.1 m map of the
   scene's mapping grid (computed, not allocated), and the patch codec's
   ratio on the sub-volume touched by the first 5 consecutive orbit frames.

Wall times include every thread numba / Open3D use (``--numba-threads``
limits ours; on a loaded machine our parallel kernels can be faster on one
thread, because a ``prange`` waits for its slowest, descheduled thread); the machine's CPU count
and load average are recorded with the figures because both libraries are
multi-threaded and the figures scale with the free cores.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from fleetscan.common.config import as_dict, replace_checked
from fleetscan.common.errors import ConfigError, InputDataError
from fleetscan.common.geometry import camera_pose

#: consecutive orbit frames whose touched sub-volume the codec ratio is measured on
CODEC_FRAMES = 5

#: voxel size of the "0.1 m map" memory figure
FINE_VOXEL_M = 0.1

#: pixels with a surface a frame needs to be a timing frame (Open3D aborts on a frame without any)
MIN_SURFACE_FRACTION = 0.01

#: the peer benchmark script the TSDF comparison runs through (a script folder, not a package)
PEER_SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "open3d_peer.py"


# ---------------------------------------------------------------------------
# helpers


def _voxel_key(voxel_m: float) -> str:
    """JSON key of a voxel size: ``0.3 -> "0.3"`` (shortest round-trip repr)."""
    return repr(float(voxel_m))


def parse_voxels(text: str) -> list[float]:
    """``"0.3,0.1"`` -> ``[0.3, 0.1]``.

    Raises
    ------
    ConfigError
        Empty list, a non-number, a non-positive or non-finite size, or a repeated size.
    """
    try:
        voxels = [float(tok) for tok in text.split(",") if tok.strip()]
    except ValueError:
        raise ConfigError(f"--voxels must be comma-separated numbers in metres, got {text!r}") from None
    if not voxels:
        raise ConfigError(f"--voxels lists no voxel size: {text!r}")
    bad = [v for v in voxels if not (math.isfinite(v) and v > 0)]
    if bad:
        raise ConfigError(f"--voxels must be finite and > 0, got {bad}")
    if len(set(voxels)) != len(voxels):
        raise ConfigError(f"--voxels repeats a size: {voxels}")
    return voxels


def load_peer_module():
    """Import ``benchmarks/open3d_peer.py`` by path (the benchmarks folder is not a package).

    Raises
    ------
    ConfigError
        The script is not there (not a source checkout).
    """
    if not PEER_SCRIPT.is_file():
        raise ConfigError(f"the TSDF comparison needs {PEER_SCRIPT} (a source checkout of fleetscan)")
    name = "fleetscan_bench_open3d_peer"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, PEER_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module


def open3d_unavailable_reason() -> str | None:
    """None when ``open3d`` imports, else why not (it is the optional 'bench' extra)."""
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError) as exc:
        # OSError: the wheel is there but a shared library (libusb-1.0) is missing
        return (f"open3d not importable ({type(exc).__name__}: {exc}); install the 'bench' extra "
                f"(and `apt-get install -y libusb-1.0-0` on a fresh machine)")
    return None


def machine_info() -> dict:
    """CPU count, usable CPUs, load average and library versions, read now."""
    import numba

    info = {
        "cpu_count": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "numba_threads": int(numba.get_num_threads()),
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "platform": platform.platform(),
    }
    return info


def _best_of(fn, repeats: int) -> tuple[float, object]:
    """Best wall time (s) of ``repeats`` calls of ``fn()`` and the last result."""
    best, out = math.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


# ---------------------------------------------------------------------------
# the perception benchmark


def perception_configs(scene, focal_px: float | None, seed: int) -> dict:
    """Effective configs: the scene's profile (Table II), noise on, optional focal override."""
    prof = scene.profile
    camera = prof.camera_config()
    if focal_px is not None:
        # a smaller focal length keeps the FOV and shrinks the image (quick runs, tests)
        camera = replace_checked(camera, {"focal_px": float(focal_px)})
    noise = replace_checked(prof.stereo_noise_config(), {"enabled": True})
    return {"camera": camera, "noise": noise, "tsdf": prof.tsdf_config(), "viewpoints": prof.viewpoint_config(),
            "seed": int(seed)}


def _stage_times(tmap, scene, cfg: dict, repeats: int) -> dict:
    """Per-stage best wall times (s) of the replan's perception stages on ``tmap``, plus counts.

    The stages are called as :meth:`MissionPlanner.replan` calls them: ISEs in
    the observed box grown by 2 voxels, directions, clearance of the whole
    grid, viewpoints of the ISEs that have a direction, then merging.  The
    planner's declared-free start box is not applied to the clearance (the
    bench has no robots).
    """
    from fleetscan.agent.mapping.occupancy import clearance_m
    from fleetscan.agent.perception.ise import extract_ises, ise_directions
    from fleetscan.agent.perception.viewpoints import RobotGeometry, generate_viewpoints, merge_viewpoints

    spec, w_th = tmap.spec, tmap.config.w_th
    tsdf, weight = tmap.tsdf, tmap.weight
    vp_cfg = cfg["viewpoints"]
    robot = RobotGeometry.from_configs(scene.profile.robot_kind, cfg["camera"], vp_cfg,
                                       floor_z_m=scene.volume.ground_z)
    bounds = tmap.observed_bounds()
    if bounds is None:
        raise InputDataError("the survey orbit observed nothing: no map to extract ISEs from")
    lo = np.maximum(np.asarray(bounds[0]) - 2, 0)
    hi = np.minimum(np.asarray(bounds[1]) + 2, np.asarray(spec.shape))
    vol_lo, vol_hi = scene.volume.lo_W, scene.volume.hi_W

    def run_once() -> dict:
        t = {}
        t0 = time.perf_counter()
        ises = extract_ises(tsdf, weight, w_th, lo, hi)
        t1 = time.perf_counter()
        dirs, ok = ise_directions(tsdf, weight, w_th, ises)
        t2 = time.perf_counter()
        clearance = clearance_m(tsdf, weight, w_th, spec.voxel_m)
        t3 = time.perf_counter()
        vps = generate_viewpoints(ises[ok], dirs[ok], spec, tsdf, weight, w_th, vp_cfg, robot, vol_lo, vol_hi,
                                  clearance)
        t4 = time.perf_counter()
        merged = merge_viewpoints(vps, vp_cfg.merge_eps_m, vp_cfg.merge_min_abs_cos)
        t5 = time.perf_counter()
        t.update(ise=t1 - t0, directions=t2 - t1, clearance=t3 - t2, viewpoints=t4 - t3, merge=t5 - t4,
                 n_ises=int(len(ises)), n_ises_with_direction=int(np.count_nonzero(ok)),
                 n_viewpoints_generated=int(len(vps)), n_viewpoints=int(len(merged)))
        return t

    run_once()  # warm-up: numba cache loads / first-call dispatch
    best: dict = {}
    for _ in range(max(1, repeats)):
        t = run_once()
        for k, v in t.items():
            best[k] = min(best.get(k, math.inf), v) if k in ("ise", "directions", "clearance", "viewpoints",
                                                             "merge") else v
    return best


def run_perception(scene, *, voxels: list[float], n_frames: int, orbit_spacing_m: float, focal_px: float | None,
                   seed: int, repeats: int, with_open3d: bool = True, progress=None) -> dict:
    """Run the perception benchmark (see the module doc); returns the JSON-ready figures.

    Parameters
    ----------
    scene : fleetscan.sims.scenes.Scene
    voxels : list of float
        Voxel sizes (m) of the TSDF comparison.
    n_frames : int
        Frames of the render and TSDF timings, spread evenly over the orbit.
    orbit_spacing_m : float
        Distance between orbit poses (the full orbit is integrated for stage 3).
    focal_px : float or None
        Camera focal override (None: Table II, 376 px).
    seed : int
        Stereo noise seed.
    repeats : int
        Timed passes of the TSDF and ISE/viewpoint stages; the best one counts.
    with_open3d : bool
        Run the Open3D peer when it is importable.
    progress : callable or None
        ``str -> None`` for progress lines.
    """
    from fleetscan.agent.mapping.codec import encode_subvolume
    from fleetscan.agent.mapping.tsdf import BYTES_PER_VOXEL, TsdfMap
    from fleetscan.deploy.scan import default_orbit
    from fleetscan.sims.camera import DepthCamera
    from fleetscan.sims.mission import mapping_grid

    say = progress or (lambda _msg: None)
    if n_frames < 2:
        raise ConfigError(f"--frames must be >= 2 (one warm-up frame is excluded from the TSDF timing), got {n_frames}")
    if repeats < 1:
        raise ConfigError(f"--repeats must be >= 1, got {repeats}")
    if not (math.isfinite(orbit_spacing_m) and orbit_spacing_m > 0):
        raise ConfigError(f"--orbit-spacing must be finite and > 0, got {orbit_spacing_m}")
    machine = machine_info()
    cfg = perception_configs(scene, focal_px, seed)
    camera_cfg, noise_cfg, tsdf_cfg = cfg["camera"], cfg["noise"], cfg["tsdf"]
    intr = camera_cfg.intrinsics
    max_range = camera_cfg.max_range_m

    orbit = default_orbit(scene, camera_cfg, orbit_spacing_m)
    T_orbit = [camera_pose(p["p"], p["yaw"], p.get("pitch", 0.0)) for p in orbit]
    camera = DepthCamera(scene.render_mesh, camera_cfg, noise_cfg)

    # full orbit into the scene-voxel map (stage 3), first frames into a patch (stage 4) ---------
    spec = mapping_grid(scene, tsdf_cfg)
    full = TsdfMap(spec, tsdf_cfg)
    patch = TsdfMap(spec, tsdf_cfg)
    box_lo = np.full(3, np.iinfo(np.int64).max, np.int64)
    box_hi = np.zeros(3, np.int64)
    surface_frac = np.zeros(len(T_orbit))
    rng_scan = np.random.default_rng(seed + 1)
    t0 = time.perf_counter()
    for i, T_W_C in enumerate(T_orbit):
        depth = camera.render(T_W_C, rng_scan)
        surface_frac[i] = np.isfinite(depth).mean()
        full.integrate(depth, intr, T_W_C, max_range)
        if i < CODEC_FRAMES:
            res = patch.integrate(depth, intr, T_W_C, max_range)
            if not res.empty:
                box_lo = np.minimum(box_lo, res.lo_index)
                box_hi = np.maximum(box_hi, res.hi_index)
    scan_s = time.perf_counter() - t0
    say(f"integrated the full orbit ({len(T_orbit)} frames) at {tsdf_cfg.voxel_m:g} m in {scan_s:.1f} s")

    # 1. rendering, on frames that see a surface (Open3D aborts on a frame without one) ---------
    seeing = np.flatnonzero(surface_frac >= MIN_SURFACE_FRACTION)
    if len(seeing) < n_frames:
        raise ConfigError(f"only {len(seeing)} of the {len(orbit)} orbit poses see a surface, fewer than "
                          f"--frames {n_frames}: lower --orbit-spacing or --frames")
    pick = seeing[np.unique(np.linspace(0, len(seeing) - 1, n_frames).round().astype(int))]
    rng = np.random.default_rng(seed)
    frames, render_s = [], []
    for i in pick:
        t0 = time.perf_counter()
        depth = camera.render(T_orbit[int(i)], rng)
        render_s.append(time.perf_counter() - t0)
        frames.append((depth, T_orbit[int(i)]))
    render_ms = 1e3 * float(np.mean(render_s))
    valid_frac = float(np.mean([np.isfinite(d).mean() for d, _ in frames]))
    say(f"rendered {len(frames)} frames {intr.width_px}x{intr.height_px}: {render_ms:.1f} ms/frame, "
        f"{100 * valid_frac:.0f} % pixels with a surface")

    # 2. TSDF, ours vs Open3D ---------------------------------------------------
    peer = load_peer_module()
    o3d_reason = open3d_unavailable_reason() if with_open3d else "disabled with --no-open3d"
    tsdf_ms, o3d_ms, speed, grids, o3d_blocks = {}, {}, {}, {}, {}
    for voxel_m in voxels:
        key = _voxel_key(voxel_m)
        tcfg = replace_checked(tsdf_cfg, {"voxel_m": voxel_m})
        spec = mapping_grid(scene, tcfg)
        grids[key] = {"shape": list(spec.shape), "n_voxels": int(spec.n_voxels),
                      "map_bytes": int(spec.n_voxels * BYTES_PER_VOXEL), "truncation_m": tcfg.truncation_m}
        t_ours, tmap = peer.integrate_ours(frames, intr, spec, tcfg, max_range, repeats)
        del tmap
        tsdf_ms[key] = 1e3 * t_ours / len(frames)
        line = f"voxel {voxel_m:g} m, grid {spec.shape}: ours {tsdf_ms[key]:.1f} ms/frame"
        if o3d_reason is None:
            t_o3d, vbg = peer.integrate_open3d(frames, intr, voxel_m, tcfg.truncation_m, max_range,
                                               repeats=repeats)
            o3d_blocks[key] = int(vbg.hashmap().size())
            del vbg
            o3d_ms[key] = 1e3 * t_o3d / len(frames)
            speed[key] = t_o3d / t_ours  # = fps ours / fps theirs
            line += f", Open3D {o3d_ms[key]:.1f} ms/frame, ours/theirs (fps) {speed[key]:.2f}"
        else:
            o3d_ms[key] = None
            speed[key] = None
        say(line)

    # 3. ISEs + viewpoints on the fully scanned map, 4. memory and codec ---------
    stages = _stage_times(full, scene, cfg, repeats)
    stage_ms = {k: 1e3 * stages[k] for k in ("ise", "directions", "clearance", "viewpoints", "merge")}

    if np.any(box_hi <= box_lo):
        raise InputDataError(f"the first {CODEC_FRAMES} orbit frames observed nothing: no patch to encode")
    sub = patch.extract(box_lo, box_hi)
    raw_bytes = int(sub.tsdf.nbytes + sub.weight.nbytes)
    encoded_bytes = len(encode_subvolume(sub))
    bytes_per_voxel = full.memory_bytes / full.spec.n_voxels
    fine_spec = mapping_grid(scene, replace_checked(tsdf_cfg, {"voxel_m": FINE_VOXEL_M}))

    return {
        "benchmark": "perception",
        "render_ms_per_frame": render_ms,
        "tsdf_ms_per_frame": tsdf_ms,
        "open3d_ms_per_frame": o3d_ms,
        "tsdf_speed_vs_open3d": speed,
        "open3d": {"ran": o3d_reason is None, "skipped_reason": o3d_reason, "blocks_allocated": o3d_blocks},
        "ise_ms": stage_ms["ise"],
        "directions_ms": stage_ms["directions"],
        "clearance_ms": stage_ms["clearance"],
        "viewpoints_ms": stage_ms["viewpoints"],
        "merge_ms": stage_ms["merge"],
        "ise_plus_viewpoints_ms": float(sum(stage_ms.values())),
        "n_ises": stages["n_ises"],
        "n_ises_with_direction": stages["n_ises_with_direction"],
        "n_viewpoints_generated": stages["n_viewpoints_generated"],
        "n_viewpoints": stages["n_viewpoints"],
        "bytes_per_voxel": float(bytes_per_voxel),
        "map_bytes": int(full.memory_bytes),
        "map_bytes_at_0p1m": int(round(bytes_per_voxel * fine_spec.n_voxels)),
        "map_shape_at_0p1m": list(fine_spec.shape),
        "codec_ratio": raw_bytes / encoded_bytes,
        "codec": {"frames": CODEC_FRAMES, "box_shape": list(sub.shape), "raw_float32_bytes": raw_bytes,
                  "encoded_bytes": encoded_bytes},
        "full_scan": {"frames": len(T_orbit), "voxel_m": tsdf_cfg.voxel_m, "seconds": scan_s,
                      "observed_voxels": int(np.count_nonzero(full.weight > 0))},
        "machine": machine,
        "load_average_at_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "parameters": {
            "scene": scene.name, "scene_source": scene.source, "voxels_m": list(voxels), "frames": len(frames),
            "frame_orbit_indices": pick.tolist(),
            "orbit_poses_seeing_surface": int(len(seeing)), "orbit_spacing_m": orbit_spacing_m, "orbit_poses": len(orbit),
            "repeats": repeats, "seed": seed, "image_px": [intr.width_px, intr.height_px],
            "valid_pixel_fraction": valid_frac, "grids": grids,
            "camera": as_dict(camera_cfg), "noise": as_dict(noise_cfg), "tsdf": as_dict(tsdf_cfg),
            "viewpoints": as_dict(cfg["viewpoints"]), "robot_kind": scene.profile.robot_kind,
        },
    }


def format_perception(res: dict) -> str:
    """Readable table of :func:`run_perception`'s figures."""
    p = res["parameters"]
    m = res["machine"]
    rows = [f"perception benchmark: scene {p['scene']}, {p['frames']} of {p['orbit_poses']} orbit frames "
            f"{p['image_px'][0]}x{p['image_px'][1]} px, best of {p['repeats']}; "
            f"{m['cpu_count']} CPUs, load {m['load_average_1_5_15'][0]:.2f} at start",
            "",
            f"{'depth rendering (embree + noise)':<40} {res['render_ms_per_frame']:9.1f} ms/frame",
            "",
            f"{'TSDF integration':<16} {'voxel m':>8} {'ours ms':>9} {'Open3D ms':>10} {'ours/O3D fps':>13}"]
    for key, ours in res["tsdf_ms_per_frame"].items():
        theirs, ratio = res["open3d_ms_per_frame"][key], res["tsdf_speed_vs_open3d"][key]
        theirs_s = "skipped" if theirs is None else f"{theirs:.1f}"
        ratio_s = "-" if ratio is None else f"{ratio:.2f}"
        rows.append(f"{'':<16} {key:>8} {ours:9.1f} {theirs_s:>10} {ratio_s:>13}")
    if not res["open3d"]["ran"]:
        rows.append(f"  Open3D skipped: {res['open3d']['skipped_reason']}")
    fs = res["full_scan"]
    rows += ["",
             f"on the map after the full orbit ({fs['frames']} frames, {fs['voxel_m']:g} m, "
             f"{res['n_ises']} ISEs, {res['n_viewpoints']} viewpoints after merging):"]
    for name, key in (("ISE extraction", "ise_ms"), ("ISE directions", "directions_ms"),
                      ("clearance (EDT)", "clearance_ms"), ("viewpoint generation", "viewpoints_ms"),
                      ("viewpoint merging", "merge_ms"), ("sum", "ise_plus_viewpoints_ms")):
        rows.append(f"  {name:<38} {res[key]:9.1f} ms")
    c = res["codec"]
    rows += ["",
             f"{'bytes per voxel':<40} {res['bytes_per_voxel']:9.2f}",
             f"{'0.1 m map of the mapping grid':<40} {res['map_bytes_at_0p1m'] / 1e6:9.1f} MB "
             f"{tuple(res['map_shape_at_0p1m'])}",
             f"{'patch codec ratio (raw float32 / coded)':<40} {res['codec_ratio']:9.1f} "
             f"({c['raw_float32_bytes']} -> {c['encoded_bytes']} B, {c['frames']} frames, box {tuple(c['box_shape'])})"]
    return "\n".join(rows)


def build_perception_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleetscan bench perception",
                                 description="depth rendering, TSDF (vs Open3D), ISE + viewpoint timings, memory")
    ap.add_argument("--scene", default="powerplant", help="built-in scene name or a mesh path (default: powerplant)")
    ap.add_argument("--profile", help="parameters of another built-in profile (e.g. powerplant) for a mesh path")
    ap.add_argument("--voxels", default="0.3,0.1", help="TSDF comparison voxel sizes in m (default 0.3,0.1)")
    ap.add_argument("--frames", type=int, default=60, help="frames of the render / TSDF timings (default 60)")
    ap.add_argument("--orbit-spacing", type=float, default=1.0, help="metres between orbit poses (default 1.0)")
    ap.add_argument("--focal-px", type=float, help="camera focal override; the image shrinks with it (default: 376)")
    ap.add_argument("--repeats", type=int, default=1, help="timed passes per stage; the best counts (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--numba-threads", type=int,
                    help="numba threads of our kernels (default: all; Open3D's OpenMP pool is not affected)")
    ap.add_argument("--no-open3d", action="store_true", help="skip the Open3D peer")
    ap.add_argument("--json", required=True, help="output JSON file")
    return ap


def perception_main(argv: list[str]) -> int:
    from fleetscan.sims.scenes import get_scene

    args = build_perception_parser().parse_args(argv)
    voxels = parse_voxels(args.voxels)
    if args.numba_threads is not None:
        import numba

        if not 1 <= args.numba_threads <= numba.config.NUMBA_NUM_THREADS:
            raise ConfigError(f"--numba-threads must be in [1, {numba.config.NUMBA_NUM_THREADS}] "
                              f"(NUMBA_NUM_THREADS), got {args.numba_threads}")
        numba.set_num_threads(args.numba_threads)
    scene = get_scene(args.scene, profile_from=args.profile)
    res = run_perception(scene, voxels=voxels, n_frames=args.frames, orbit_spacing_m=args.orbit_spacing,
                         focal_px=args.focal_px, seed=args.seed, repeats=args.repeats,
                         with_open3d=not args.no_open3d, progress=lambda msg: print(msg, file=sys.stderr))
    out = Path(args.json)
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(format_perception(res))
    print(f"\nwrote {out}")
    return 0


# ---------------------------------------------------------------------------
# registry and entry point

def _paper_main(argv: list[str]) -> int:
    """``fleetscan bench paper``: lives in deploy/bench_paper.py, imported when asked for."""
    from fleetscan.deploy.bench_paper import paper_main

    return paper_main(argv)


#: name -> (entry point ``argv -> exit code``, one-line help)
BENCHMARKS = {
    "perception": (perception_main, "depth rendering, TSDF vs Open3D, ISE + viewpoints, map memory and codec"),
    "paper": (_paper_main, "the paper's Tables III, IV, V, VII: missions over trials, stats, plots, paper side by side"),
}


def _bench_usage() -> str:
    lines = ["usage: fleetscan bench <benchmark> [options]", "", "benchmarks:"]
    lines += [f"  {name:<12} {help_}" for name, (_, help_) in BENCHMARKS.items()]
    lines += ["", "fleetscan bench <benchmark> --help for its options"]
    return "\n".join(lines)


def bench_main(argv: list[str] | None = None) -> int:
    """``fleetscan bench <name> [options]``: dispatch to a registered benchmark."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_bench_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in BENCHMARKS:
        print(f"fleetscan bench: unknown benchmark '{name}'\n\n{_bench_usage()}", file=sys.stderr)
        return 2
    return int(BENCHMARKS[name][0](rest) or 0)
