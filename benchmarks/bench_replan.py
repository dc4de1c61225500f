"""Replanning latency per stage of :meth:`MissionPlanner.replan` (fleetscan issue 3).

Two phases:

1. **Mission** (unless ``--load``): an in-process mission built like
   ``fleetscan run --transport inproc`` (``build_mission_config`` + ``InprocMission``),
   3 UAVs centralized by default, up to ``--max-sim-time`` simulated seconds.  Every
   base-station replan's stage times and its counts (ISEs, viewpoints, clusters) are
   printed as median / p90 / max.  At the first replan after each of the ``--snap-at``
   simulated times the planner (with its roadmaps), the map and the call's arguments are
   pickled *before* the call (``--save FILE`` writes them out).
2. **Snapshots**: ``replan`` is re-run ``--repeat`` times on a fresh unpickled copy of
   every snapshot, so each run starts from the same planner state: deterministic and
   repeatable.  The per-stage median over the repeats is printed per snapshot.
   ``--compare-dense`` additionally runs the pre-issue-3 distance route (dense all-pairs
   roadmap distances over every viewpoint) interleaved with the new one in the same
   process and prints the old/new ratio and whether both produced identical plans.
   The clearance transforms are timed in full and incremental (the snapshot's planner
   carries the cache of the mission's previous replan), and compared.

Run::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_replan.py \\
        --scene /work/shared/scenes/powerplant.ply --max-sim-time 400 --save /tmp/pp_snaps.pkl
    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_replan.py --load /tmp/pp_snaps.pkl \\
        --repeat 5 --compare-dense
"""

from __future__ import annotations

import argparse
import contextlib
import pickle
import sys
import time

import numpy as np

from fleetscan.agent.planning import pipeline
from fleetscan.agent.planning.clusters_bounded import DenseViewpointDistances
from fleetscan.agent.planning.pipeline import MissionPlanner

STAGES = ("ises", "clearance", "viewpoints", "gains", "roadmap", "distances", "clusters", "allocation", "paths")


def _q(values) -> str:
    v = np.asarray(values, float)
    if v.size == 0:
        return "      -        -        -"
    return f"{np.median(v):8.3f} {np.percentile(v, 90):8.3f} {v.max():8.3f}"


def print_table(rows: list[dict], title: str) -> None:
    """rows: one dict per replan with 'stage_s' and counts."""
    print(f"\n== {title}: {len(rows)} replans  (median / p90 / max)")
    print(f"{'stage':>16} {'median':>8} {'p90':>8} {'max':>8}   [s wall]")
    names = [s for s in STAGES if any(s in r["stage_s"] for r in rows)]
    names += sorted({k for r in rows for k in r["stage_s"]} - set(names))
    for s in names:
        print(f"{s:>16} {_q([r['stage_s'].get(s, 0.0) for r in rows])}")
    print(f"{'TOTAL':>16} {_q([sum(r['stage_s'].values()) for r in rows])}")
    for c in ("n_ises", "n_viewpoints_uav", "n_clusters_total", "n_clusters"):
        vals = [r[c] for r in rows if r.get(c) is not None]
        if vals:
            print(f"{c:>16} {_q(vals).replace('.000', '    ')}   [count]")


def _row(outcome, stage_s: dict) -> dict:
    st = outcome.stats
    return {"stage_s": dict(stage_s), "n_ises": st.get("n_ises"), "n_viewpoints_uav": st.get("n_viewpoints_uav"),
            "n_clusters_total": st.get("n_clusters_uav"), "n_clusters": st.get("n_clusters")}


def run_mission(args) -> tuple[list[dict], list[tuple[float, bytes]]]:
    from fleetscan.deploy.run import cli_overrides, build_parser
    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config
    from fleetscan.sims.scenes import get_scene

    scene = get_scene(args.scene)
    cli = cli_overrides(build_parser().parse_args(["--arch", args.arch, "--max-sim-time", str(args.max_sim_time),
                                                   "--seed", str(args.seed)]))
    cli["fleet"] = ("uav",) * args.robots
    cfg = build_mission_config(scene, None, cli)
    mission = InprocMission(cfg, scene)
    base_planner = mission.base.planner if mission.base is not None else None
    rows: list[dict] = []
    snaps: list[tuple[float, bytes]] = []
    pending = sorted(args.snap_at)
    original = MissionPlanner.replan

    def recording_replan(self, tmap, states, **kw):
        if self is not base_planner:
            return original(self, tmap, states, **kw)
        now = float(kw.get("now_s", 0.0))
        if pending and now >= pending[0]:
            while pending and now >= pending[0]:
                pending.pop(0)
            snaps.append((now, pickle.dumps((self, tmap, states, kw), protocol=pickle.HIGHEST_PROTOCOL)))
        out = original(self, tmap, states, **kw)
        rows.append(_row(out, out.stats.get("stage_s", {})) | {"t_s": now})
        return out

    MissionPlanner.replan = recording_replan
    t0 = time.perf_counter()
    try:
        result = mission.run()
    finally:
        MissionPlanner.replan = original
    print(f"mission: {scene.name}, {args.robots} UAV {args.arch}, sim {result.sim_time_s:.0f} s in "
          f"{time.perf_counter() - t0:.0f} s wall, {result.replans} replans, finished={result.finished}, "
          f"path {sum(result.path_length_m.values()):.0f} m; snapshots at t = "
          f"{[round(t) for t, _ in snaps]}")
    return rows, snaps


@contextlib.contextmanager
def dense_route():
    """The pre-issue-3 distance route (dense all-pairs over every viewpoint), for comparison."""
    saved = pipeline.ViewpointDistances
    pipeline.ViewpointDistances = DenseViewpointDistances
    try:
        yield
    finally:
        pipeline.ViewpointDistances = saved


def time_clearance(blob: bytes, repeat: int) -> None:
    """Both clearance transforms of a replan: full (``incremental_clearance = False``) vs the incremental
    cache, which the snapshot's planner carries from the mission's previous replan."""
    import dataclasses

    full_t, inc_t, same, frac = [], [], True, []
    for _ in range(repeat):
        planner, tmap, _, _ = pickle.loads(blob)
        t0 = time.perf_counter()
        a = planner._clearance_grid(tmap)
        b = planner._clearance_grid(tmap, unknown_free=False)
        inc_t.append(time.perf_counter() - t0)
        caches = getattr(planner, "_clearance_caches", {})
        frac.append(sum(c.last_recomputed for c in caches.values()) / max(sum(c.last_size for c in caches.values()), 1))
        planner.config = dataclasses.replace(planner.config, incremental_clearance=False)
        t0 = time.perf_counter()
        fa = planner._clearance_grid(tmap)
        fb = planner._clearance_grid(tmap, unknown_free=False)
        full_t.append(time.perf_counter() - t0)
        if caches:
            cap = next(iter(caches.values())).cap_m
            same &= np.array_equal(a, np.minimum(fa, np.float32(cap))) and \
                np.array_equal(b, np.minimum(fb, np.float32(cap)))
    print(f"   clearance (2 transforms): full {np.median(full_t):.3f} s, incremental {np.median(inc_t):.3f} s "
          f"(ratio {np.median(full_t) / np.median(inc_t):.1f}, {100 * np.median(frac):.0f} % of the cells "
          f"recomputed); equal to the capped full transform: {same}")


def _plan_signature(outcome) -> tuple:
    sig = [outcome.finished, outcome.reason, outcome.n_ises, outcome.n_ises_reachable]
    for r in sorted(outcome.paths):
        p = outcome.paths[r]
        sig.append((r, p.waypoints_W.tobytes(), p.viewpoint_keys.tobytes(), tuple(p.clusters), p.utility))
    return tuple(sig)


def time_snapshot(blob: bytes) -> tuple[dict, object]:
    planner, tmap, states, kw = pickle.loads(blob)
    out = planner.replan(tmap, states, **kw)
    return _row(out, out.stats["stage_s"]), out


def time_snapshots(snaps, repeat: int, compare: bool) -> None:
    # warm-up: numba's on-disk cache still costs a first load per kernel
    time_snapshot(snaps[0][1])
    if compare:
        with dense_route():
            time_snapshot(snaps[0][1])
    all_new, all_old = [], []
    for t, blob in snaps:
        new_rows, old_rows, same = [], [], True
        for _ in range(repeat):
            row, out_new = time_snapshot(blob)
            new_rows.append(row)
            if compare:
                with dense_route():
                    row_old, out_old = time_snapshot(blob)
                old_rows.append(row_old)
                same &= _plan_signature(out_new) == _plan_signature(out_old)
        print_table(new_rows, f"snapshot t={t:.0f} s, new route, {repeat} repeats")
        time_clearance(blob, repeat)
        if compare:
            print_table(old_rows, f"snapshot t={t:.0f} s, dense route, {repeat} repeats")
            tot_new = np.median([sum(r["stage_s"].values()) for r in new_rows])
            tot_old = np.median([sum(r["stage_s"].values()) for r in old_rows])
            print(f"   ratio old/new total {tot_old / tot_new:.2f}  (old {tot_old:.3f} s, new {tot_new:.3f} s); "
                  f"identical plans: {same}")
        all_new += [{"stage_s": {k: float(np.median([r['stage_s'].get(k, 0.0) for r in new_rows]))
                                 for k in new_rows[0]["stage_s"]}} | {k: v for k, v in new_rows[0].items()
                                                                        if k != "stage_s"}]
        if compare:
            all_old += [{"stage_s": {k: float(np.median([r['stage_s'].get(k, 0.0) for r in old_rows]))
                                     for k in old_rows[0]["stage_s"]}}]
    print_table(all_new, "all snapshots, new route (per-snapshot medians)")
    if compare:
        print_table(all_old, "all snapshots, dense route (per-snapshot medians)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene or mesh path (default powerplant)")
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--arch", default="centralized", choices=("single", "centralized"))
    ap.add_argument("--max-sim-time", type=float, default=400.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--snap-at", type=float, nargs="*", default=[60.0, 150.0, 250.0, 350.0],
                    help="simulated times after which the next replan is snapshotted")
    ap.add_argument("--save", help="write the snapshots to this pickle")
    ap.add_argument("--load", help="skip the mission, time the snapshots of this pickle")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--compare-dense", action="store_true", help="also time the pre-issue-3 route, interleaved")
    ap.add_argument("--dense-mission", action="store_true", help="run the mission itself on the pre-issue-3 route")
    args = ap.parse_args(argv)
    if args.load:
        with open(args.load, "rb") as f:
            snaps = pickle.load(f)
    else:
        with dense_route() if args.dense_mission else contextlib.nullcontext():
            rows, snaps = run_mission(args)
        print_table(rows, "mission replans")
        if args.save:
            with open(args.save, "wb") as f:
                pickle.dump(snaps, f, protocol=pickle.HIGHEST_PROTOCOL)
    if snaps and args.repeat > 0:
        time_snapshots(snaps, args.repeat, args.compare_dense)
    return 0


if __name__ == "__main__":
    sys.exit(main())
