"""Benchmark of the roadmap planner (agent/planning/roadmap.py) on a synthetic city block.

60 x 40 x 15 m, fully known, 0.3 m voxels, box buildings, aerial robot of
collision radius 1 m (Table II).  Prints: build time, all_pairs for 300 and
800 points, a single path query + shortening, path length ratios vs the
straight line and vs OMPL single-query planners (BIT*, RRT*, both with an
iteration budget), an update after a new building appears, and OMPL's own
PRM* driven through the Python bindings (per-state Python validity callback
with OMPL's discrete motion validator, and with the numba segment check as
motion validator) for the same milestone count.

Run:  OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_roadmap.py
Timings are the best of ``--repeat`` runs (wall clock), after a warm-up that
loads the numba kernels.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import clearance_m
from fleetscan.agent.planning.roadmap import (
    Roadmap, RoadmapConfig, RobotGeometry, _IterationBudget, _ompl_space_info, _ompl_state, path_length,
    plan_ompl, seed_ompl,
)

SIZE_M = (60.0, 40.0, 15.0)


def city(voxel_m: float, seed: int, n_buildings: int = 14):
    """Clearance grid of a block of box buildings on a ground plane (all voxels known)."""
    spec = GridSpec.covering((0.0, 0.0, 0.0), SIZE_M, voxel_m)
    occ = np.zeros(spec.shape, dtype=bool)
    occ[:, :, 0] = True
    rng = np.random.default_rng(seed)
    axes = [spec.origin_W[a] + (np.arange(spec.shape[a]) + 0.5) * voxel_m for a in range(3)]
    buildings = []
    for _ in range(n_buildings):
        w, d, h = rng.uniform(4, 10), rng.uniform(4, 10), rng.uniform(5, 13)
        x0, y0 = rng.uniform(2, SIZE_M[0] - 2 - w), rng.uniform(2, SIZE_M[1] - 2 - d)
        buildings.append((x0, y0, w, d, h))
    for x0, y0, w, d, h in buildings:
        occ[np.ix_((axes[0] >= x0) & (axes[0] <= x0 + w), (axes[1] >= y0) & (axes[1] <= y0 + d), axes[2] <= h)] = True
    tsdf = np.where(occ, -1.0, 1.0).astype(np.float32)
    return spec, occ, tsdf, axes


def best_of(fn, repeat: int):
    best = np.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def valid_points(rm: Roadmap, n: int, rng) -> np.ndarray:
    pts = np.zeros((0, 3))
    while len(pts) < n:
        p = rng.uniform((0, 0, 0), SIZE_M, (4 * n, 3))
        pts = np.concatenate([pts, p[rm.is_valid(p)]])
    return pts[:n]


def ompl_prmstar_build(cs, n_iterations: int, numba_motion: bool):
    """OMPL PRM* through the bindings, grown for a fixed number of termination-condition evaluations."""
    import ompl.base as ob
    import ompl.geometric as og

    si, keep = _ompl_space_info(cs)
    if not numba_motion:
        space = si.getStateSpace()
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(keep[0])
        # OMPL's discrete motion validator: one Python callback per state, every half voxel
        si.setStateValidityCheckingResolution(0.5 * cs.voxel_m / si.getMaximumExtent())
        si.setup()
    planner = og.PRMstar(si)
    pdef = ob.ProblemDefinition(si)
    a = _ompl_state(si, cs.box_lo_W + 2.0, 3)
    pdef.addStartState(a)
    pdef.setGoalState(_ompl_state(si, cs.box_hi_W - 2.0, 3))
    planner.setProblemDefinition(pdef)
    planner.setup()
    budget = _IterationBudget(n_iterations)
    t = time.perf_counter()
    planner.growRoadmapPtc(ob.PlannerTerminationCondition(budget))
    dt = time.perf_counter() - t
    # what a multi-query use would need next: the graph as arrays
    t = time.perf_counter()
    pd = ob.PlannerData(si)
    planner.getPlannerData(pd)
    nodes = np.array([[pd.getVertex(i).getState()[a] for a in range(3)] for i in range(pd.numVertices())])
    edges = [(i, j) for i in range(pd.numVertices()) for j in pd.getEdges(i) if i < j]
    dt_extract = time.perf_counter() - t
    return dt, dt_extract, len(nodes), len(edges), (si, keep, planner, pdef, pd)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxel", type=float, default=0.3)
    ap.add_argument("--radius", type=float, default=1.0)
    ap.add_argument("--density", type=float, default=RoadmapConfig().density_per_m3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-ompl-prm", action="store_true")
    args = ap.parse_args()
    seed_ompl(args.seed + 1)

    t = time.perf_counter()
    spec, occ, tsdf, axes = city(args.voxel, args.seed)
    clear = clearance_m(tsdf, np.ones_like(tsdf), 0.5, args.voxel)
    print(f"world: grid {spec.shape} ({spec.n_voxels / 1e6:.2f} M voxels), clearance {time.perf_counter() - t:.2f} s")
    robot = RobotGeometry("aerial", args.radius)
    box = ((0.0, 0.0, 0.0), SIZE_M)
    cfg = RoadmapConfig(density_per_m3=args.density, seed=args.seed)

    # warm-up: load the cached numba kernels outside the timings
    small = GridSpec((0.0, 0.0, 0.0), args.voxel, (20, 20, 20))
    warm = Roadmap(np.ones(small.shape, np.float32) * 5, small, robot, ((0, 0, 0), (6, 6, 6)), cfg)
    warm.all_pairs(np.array([[3.0, 3.0, 3.0], [4.0, 4.0, 4.0]]))
    warm.path([3.0, 3.0, 3.0], [4.0, 4.0, 4.0])

    t_build, rm = best_of(lambda: Roadmap(clear, spec, robot, box, cfg), args.repeat)
    print(f"build: {rm.n_milestones} milestones, {rm.n_edges} edges, {t_build * 1e3:.0f} ms "
          f"(density {args.density}/m^3 of valid space, PRM* k rule)")

    rng = np.random.default_rng(args.seed + 1)
    pts800 = valid_points(rm, 800, rng)
    for m in (300, 800):
        pts = pts800[:m]
        t_ap, d = best_of(lambda: rm.all_pairs(pts), args.repeat)
        e = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        off = ~np.eye(m, dtype=bool)
        fin = np.isfinite(d) & off
        print(f"all_pairs({m}): {t_ap * 1e3:.0f} ms; unreachable pairs {1 - fin.sum() / off.sum():.3%}; "
              f"roadmap length / straight line: median {np.median(d[fin] / e[fin]):.3f}, "
              f"mean {np.mean(d[fin] / e[fin]):.3f}")

    for max_k in (15, 10):
        cfg_k = RoadmapConfig(density_per_m3=args.density, seed=args.seed, max_k=max_k)
        rmk = Roadmap(clear, spec, robot, box, cfg_k)
        t_ap, dk = best_of(lambda: rmk.all_pairs(pts800), args.repeat)
        d_ref = rm.all_pairs(pts800)
        fin = np.isfinite(dk) & np.isfinite(d_ref) & (d_ref > 0)
        print(f"  max_k={max_k}: {rmk.n_edges} edges, all_pairs(800) {t_ap * 1e3:.0f} ms, "
              f"lengths / PRM*-k lengths: mean {np.mean(dk[fin] / d_ref[fin]):.4f}")

    # single queries across the block, vs the straight line and vs OMPL single-query planners
    queries = [((2.0, 2.0, 3.0), (58.0, 38.0, 3.0)), ((2.0, 20.0, 2.0), (58.0, 20.0, 2.0)),
               ((30.0, 2.0, 4.0), (30.0, 38.0, 4.0)), ((5.0, 35.0, 8.0), (55.0, 5.0, 2.5)),
               ((10.0, 10.0, 2.0), (50.0, 30.0, 12.0))]
    queries = [(np.array(a), np.array(b)) for a, b in queries]
    rows = []
    for a, b in queries:
        if not rm.is_valid(np.stack([a, b])).all():
            continue
        t_raw, raw = best_of(lambda: rm.path(a, b, simplify=False), args.repeat)
        t_full, path = best_of(lambda: rm.path(a, b), args.repeat)
        line = float(np.linalg.norm(b - a))
        row = {"line": line, "raw": path_length(raw), "short": path_length(path), "t_raw": t_raw, "t_full": t_full}
        for name, iters in (("bitstar", 3000), ("rrtstar", 3000)):
            t0 = time.perf_counter()
            op = plan_ompl(rm.cs, a, b, name, iterations=iters)
            row[name] = path_length(op) if op is not None else np.inf
            row["t_" + name] = time.perf_counter() - t0
        rows.append(row)
    print("single queries (roadmap path: raw / shortened; OMPL with 3000 iterations each):")
    for r in rows:
        print(f"  straight {r['line']:6.2f} m | roadmap {r['raw']:6.2f} -> {r['short']:6.2f} m "
              f"({r['t_raw'] * 1e3:.1f} ms query, {r['t_full'] * 1e3:.1f} ms with shortening) | "
              f"BIT* {r['bitstar']:6.2f} m ({r['t_bitstar'] * 1e3:.0f} ms) | RRT* {r['rrtstar']:6.2f} m "
              f"({r['t_rrtstar'] * 1e3:.0f} ms)")
    if rows:
        short = np.array([r["short"] for r in rows])
        print(f"  mean ratio shortened/straight {np.mean(short / [r['line'] for r in rows]):.3f}, "
              f"shortened/BIT* {np.mean(short / [r['bitstar'] for r in rows]):.3f}, "
              f"shortened/RRT* {np.mean(short / [r['rrtstar'] for r in rows]):.3f}")

    # map update: a new building appears in the middle of the block
    occ2 = occ.copy()
    occ2[np.ix_((axes[0] > 27) & (axes[0] < 33), (axes[1] > 14) & (axes[1] < 26), axes[2] < 12)] = True
    clear2 = clearance_m(np.where(occ2, -1.0, 1.0).astype(np.float32), np.ones_like(tsdf), 0.5, args.voxel)
    rm_u = Roadmap(clear, spec, robot, box, cfg)
    t = time.perf_counter()
    st = rm_u.update(clear2, spec)
    print(f"update (new 6 x 12 x 12 m building): {(time.perf_counter() - t) * 1e3:.0f} ms; {st}")

    if not args.skip_ompl_prm:
        cs = rm.cs
        n_target = rm.n_milestones
        # growRoadmap evaluates the condition ~2 times per added milestone (measured); budget by evaluations
        for numba_motion, label in ((True, "numba motion validator"), (False, "Python per-state callback")):
            iters = 2 * n_target if numba_motion else max(200, n_target // 4)
            dt, dt_x, nm, ne, keep = ompl_prmstar_build(cs, iters, numba_motion)
            print(f"OMPL PRM* (bindings, {label}): {nm} milestones, {ne} edges, grow {dt * 1e3:.0f} ms "
                  f"({dt / max(nm, 1) * 1e3:.2f} ms per milestone), PlannerData -> arrays {dt_x * 1e3:.0f} ms")
        si, keep = _ompl_space_info(cs)
        is_valid = keep[0]
        s = si.allocState()
        samples = rng.uniform((0, 0, 0), SIZE_M, (20000, 3))
        t = time.perf_counter()
        for p in samples:
            s[0], s[1], s[2] = p
            is_valid(s)
        print(f"Python validity callback alone: {(time.perf_counter() - t) / len(samples) * 1e6:.2f} us per state")


if __name__ == "__main__":
    main()
