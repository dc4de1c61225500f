"""Cost of counting surface returns (``TsdfMap.hits``) against the projective TSDF update of the same frames.

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_hits.py [--scene powerplant | PATH]
        [--frames 40] [--voxel 0.3] [--repeats 3] [--seed 0]

Renders ``--frames`` noisy depth frames of the scene (the mission's camera and
stereo noise, as ``bench_codec.py``), integrates them into a map of the
scene's mission grid, and times, frame by frame in one process, the whole
:meth:`TsdfMap.integrate` (projective update + return counting) and the
return-counting pass alone (``tsdf._hits_kernel`` on the same frame, into a
scratch copy of the counts).  Prints ms per frame of both, the share of the
counting pass, and how many returns and voxels with returns the frames gave.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench_codec import render_posed_frames
from fleetscan.agent.mapping import tsdf as tsdf_module
from fleetscan.sims.mission import mapping_grid
from fleetscan.agent.mapping.tsdf import TsdfMap
from fleetscan.sims.mission_config import build_mission_config
from fleetscan.sims.scenes import get_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene or mesh path")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--voxel", type=float, default=0.3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scene = get_scene(args.scene)
    cfg = build_mission_config(scene, None, {"noise": {"enabled": True}, "tsdf": {"voxel_m": args.voxel}})
    intr, max_range = cfg.camera.intrinsics, cfg.camera.max_range_m
    posed = render_posed_frames(scene, args.frames, args.seed)
    spec = mapping_grid(scene, cfg.tsdf)
    t_all = t_hits = 0.0
    for rep in range(args.repeats + 1):  # the first round compiles and is not counted
        tmap = TsdfMap(spec, cfg.tsdf)
        for depth, T in posed:
            t0 = time.perf_counter()
            tmap.integrate(depth, intr, T, max_range)
            t1 = time.perf_counter()
            scratch = tmap.hits.copy()
            box = np.empty(6, np.int64)
            t2 = time.perf_counter()
            tsdf_module._hits_kernel(scratch.reshape(-1), tmap.weight.reshape(-1), depth,
                                     np.asarray(spec.shape, np.int64), np.ascontiguousarray(T[:3, :3]),
                                     np.ascontiguousarray(T[:3, 3]), spec.origin_array, float(spec.voxel_m),
                                     np.zeros(3, np.int64),
                                     float(intr.focal_px), float(intr.cx), float(intr.cy), float(max_range), box)
            t3 = time.perf_counter()
            if rep:
                t_all += t1 - t0
                t_hits += t3 - t2
    n = args.repeats * len(posed)
    print(f"{len(posed)} frames {intr.width_px} x {intr.height_px}, voxel {args.voxel} m, grid {spec.shape}")
    print(f"integrate (projective + returns): {1e3 * t_all / n:.2f} ms per frame")
    print(f"returns pass alone:               {1e3 * t_hits / n:.2f} ms per frame "
          f"({100.0 * t_hits / t_all:.0f} % of integrate)")
    print(f"voxels with returns: {int(np.count_nonzero(tmap.hits))}, returns counted: {int(tmap.hits.sum())}, "
          f"observed voxels: {int(np.count_nonzero(tmap.weight > 0))}")


if __name__ == "__main__":
    main()
