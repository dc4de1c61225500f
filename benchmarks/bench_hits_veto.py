"""Which voxels the flying-pixel veto drops, against the true mesh: surface or not, by return count.

For motion a voxel with at least ``planner.obstacle_min_hits`` surface returns is an obstacle unless
its phi is at least ``planner.obstacle_hits_max_phi_trunc`` truncations (the rays through its centre
saw free space nearly all the way: flying pixels), and from ``planner.obstacle_hits_always`` returns
whatever its phi (README, Decisions "Surface returns").  This benchmark runs an in-process mission
(built as ``fleetscan run --transport inproc`` builds it), takes the planner's map at the first replan
after ``--at`` simulated seconds, and for the voxels the veto applies to (enough returns, phi at or above
the veto) counts, per return threshold, how many have their centre within half a voxel diagonal of the
true structure mesh (they contain or touch the surface) and how many lie more than 1 m off it.

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_hits_veto.py \\
        --scene ../shared/scenes/powerplant.ply --robots 1 --arch single --seed 2 --at 4898 --out out/hits_veto

Writes ``OUT/hits_veto.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fleetscan.common.errors import ConfigError  # noqa: E402

#: return-count thresholds reported (255: the saturation)
THRESHOLDS = (2, 16, 32, 64, 128, 200, 255)


def veto_table(tsdf, weight, hits, origin_W, voxel_m: float, rule, vertices_W, faces) -> dict:
    """Counts of the vetoed voxels of a map by return threshold, against a mesh.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    hits : (nx, ny, nz) uint8
    origin_W : (3,) float
    voxel_m : float
    rule : MotionRule
        The planner's (``MissionPlanner.motion_rule``): ``min_weight``, ``min_hits``, ``hits_max_phi_m``.
    vertices_W, faces : the true structure mesh

    Returns
    -------
    dict
        ``n_vetoed`` and ``rows``: per threshold, ``n``, ``on_surface`` (centre within half a voxel
        diagonal of the mesh) and ``more_than_1m_off``.
    """
    from fleetscan.sims.evaluation import point_mesh_distance

    if rule.min_hits <= 0 or not math.isfinite(rule.hits_max_phi_m):
        raise ConfigError("the rule has no flying-pixel veto (min_hits 0 or no phi bound)")
    vetoed = (hits >= rule.min_hits) & (tsdf >= rule.hits_max_phi_m) & (weight >= rule.min_weight)
    idx = np.argwhere(vetoed)
    centres = np.asarray(origin_W, float) + (idx + 0.5) * voxel_m
    d = (point_mesh_distance(centres, vertices_W, faces, 3.0)[0] if len(idx) else np.zeros(0))
    h = hits[tuple(idx.T)] if len(idx) else np.zeros(0, np.uint8)
    half_diag = 0.5 * math.sqrt(3.0) * voxel_m
    rows = []
    for thr in THRESHOLDS:
        sel = h >= thr
        rows.append({"min_returns": thr, "n": int(sel.sum()), "on_surface": int((d[sel] <= half_diag).sum()),
                     "more_than_1m_off": int((d[sel] > 1.0).sum())})
    return {"n_vetoed": int(len(idx)), "rows": rows}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene name or a mesh path")
    ap.add_argument("--profile", default=None, help="a mesh path's parameters: a built-in profile name")
    ap.add_argument("--robots", type=int, default=1)
    ap.add_argument("--arch", choices=("single", "centralized", "distributed"), default="single")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--at", type=float, default=600.0, help="simulated seconds: the first replan after this")
    ap.add_argument("--out", default="out/hits_veto")
    return ap


class _Done(Exception):
    pass


def run(args: argparse.Namespace) -> dict:
    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config
    from fleetscan.sims.scenes import get_scene

    if not args.at > 0:
        raise ConfigError(f"--at must be > 0, got {args.at}")
    scene = get_scene(args.scene, profile_from=args.profile) if args.profile else get_scene(args.scene)
    cfg = build_mission_config(scene, None, {"fleet": (scene.profile.robot_kind,) * args.robots, "arch": args.arch,
                                             "seed": args.seed, "max_sim_time_s": args.at + 120.0})
    mission = InprocMission(cfg, scene)
    planners = ([mission.base.planner] if mission.base is not None else []) + [
        rt.core.planner for rt in mission.robots if getattr(rt.core, "planner", None) is not None]
    taken: dict = {}

    def tap(planner):
        replan = planner.replan

        def tapped(tmap, states, **kw):
            if kw.get("now_s", 0.0) >= args.at:
                taken.update(t_s=float(kw.get("now_s", 0.0)), tmap=tmap, rule=planner.motion_rule(tmap))
                raise _Done
            return replan(tmap, states, **kw)
        planner.replan = tapped

    for p in {id(p): p for p in planners}.values():
        tap(p)
    try:
        mission.run()
    except _Done:
        pass
    if not taken:
        raise ConfigError(f"no replan at or after {args.at} s (the mission ended before)")
    m = taken["tmap"]
    structure = scene.structure
    table = veto_table(m.tsdf, m.weight, m.hits, m.spec.origin_W, m.spec.voxel_m, taken["rule"],
                       np.asarray(structure.vertices, float), np.asarray(structure.faces, np.int64))
    table.update(t_s=taken["t_s"], rule={k: float(v) for k, v in vars(taken["rule"]).items()})
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "hits_veto.json"), "w") as fh:
        json.dump(table, fh, indent=1)
    return table


def main(argv=None) -> int:
    table = run(build_parser().parse_args(argv))
    print(f"map at {table['t_s']:.0f} s: {table['n_vetoed']} voxels vetoed as flying pixels")
    for r in table["rows"]:
        share = 100.0 * r["on_surface"] / r["n"] if r["n"] else float("nan")
        print(f"  >= {r['min_returns']:3d} returns: {r['n']:6d} voxels, {r['on_surface']:6d} ({share:.0f} %) on the "
              f"true surface, {r['more_than_1m_off']} more than 1 m off")
    return 0


if __name__ == "__main__":
    sys.exit(main())
