"""What a mission's ISEs wait for: never-observed space, or observed space below W_th.

An ISE (Definition 1) is incomplete because some 6-neighbour is *unknown*, ``w < W_th``.  That
neighbour may never have been observed (``w`` below the mesh's weight, ``TsdfConfig.mesh_min_weight``:
the frontier of the observed space, where exploring finds new surface) or have been observed with
less than ``W_th`` (the ``W_th`` level set running through observed space: the surface there is
usually meshed and counted as covered already, and more frames from about the same place complete
it).  This benchmark runs an in-process mission (built as ``fleetscan run --transport inproc``
builds it) with a tap on every planner's ``replan`` and, after each call, classifies

* every ISE of the planning map (:func:`fleetscan.agent.perception.ise.extract_ises`), and
* the ISEs the returned paths' viewpoints were planned for (what the robots are sent to),

by the weights of their unknown neighbours
(:func:`fleetscan.agent.perception.ise.unknown_neighbour_weights`): *unobserved* when some
unknown neighbour has ``w < mesh_min_weight``, *below W_th* when all of them were observed.
The histogram of each ISE's largest unknown-neighbour weight is printed too.

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_ise_frontier.py \\
        --scene ../shared/scenes/powerplant.ply --robots 1 --arch single --max-sim-time 2000 --out out/ise_frontier

``--set KEY=JSON`` overrides any mission config key (dotted, e.g. ``--set tsdf.w_th=0.1``).
Writes ``OUT/ise_frontier.json`` (one record per replan and the totals).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fleetscan.common.errors import ConfigError  # noqa: E402

#: edges of the histogram of an ISE's largest unknown-neighbour weight, as fractions of W_th
HIST_EDGES_FRACTION_OF_WTH = (0.0, 1e-9, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0)


def classify(weight: np.ndarray, w_th: float, observed_min_weight: float, ises: np.ndarray) -> dict:
    """Counts of ``ises`` (n, 3) by what they wait for (see the module docstring).

    Returns
    -------
    dict
        ``n``, ``unobserved``, ``below_w_th`` and ``hist`` (counts of the largest unknown-neighbour
        weight in :data:`HIST_EDGES_FRACTION_OF_WTH` x ``w_th``).
    """
    from fleetscan.agent.perception.ise import unknown_neighbour_weights

    if not 0 < observed_min_weight < w_th:
        raise ConfigError(f"observed_min_weight must be in (0, W_th = {w_th}), got {observed_min_weight}")
    n = int(len(ises))
    if n == 0:
        return {"n": 0, "unobserved": 0, "below_w_th": 0, "hist": [0] * (len(HIST_EDGES_FRACTION_OF_WTH) - 1)}
    w = unknown_neighbour_weights(weight, w_th, ises)
    has_unknown = np.isfinite(w).any(axis=1)
    lowest = np.where(has_unknown, np.nanmin(np.where(np.isfinite(w), w, np.inf), axis=1), np.inf)
    highest = np.where(has_unknown, np.nanmax(np.where(np.isfinite(w), w, -np.inf), axis=1), -np.inf)
    unobserved = int((lowest < observed_min_weight).sum())
    hist = np.histogram(highest[has_unknown], bins=np.asarray(HIST_EDGES_FRACTION_OF_WTH) * w_th)[0]
    return {"n": n, "unobserved": unobserved, "below_w_th": int(has_unknown.sum()) - unobserved,
            "hist": hist.astype(int).tolist()}


class ReplanTap:
    """Wraps every planner of an :class:`~fleetscan.sims.mission.InprocMission` (base station and robots)."""

    def __init__(self, mission, observed_min_weight: float) -> None:
        self.records: list[dict] = []
        self.observed_min_weight = float(observed_min_weight)
        self.tap_s = 0.0
        planners = []
        if mission.base is not None:
            planners.append(mission.base.planner)
        planners += [rt.core.planner for rt in mission.robots if getattr(rt.core, "planner", None) is not None]
        for p in {id(p): p for p in planners}.values():
            p.replan = self._wrap(p.replan)

    def _wrap(self, replan):
        def tapped(tmap, states, **kw):
            outcome = replan(tmap, states, **kw)
            t0 = time.perf_counter()
            self.records.append(self._record(tmap, outcome, float(kw.get("now_s", 0.0))))
            self.tap_s += time.perf_counter() - t0
            return outcome
        return tapped

    def _record(self, tmap, outcome, now_s: float) -> dict:
        from fleetscan.agent.perception.ise import extract_ises

        w_th = tmap.config.w_th
        ises = extract_ises(tmap.tsdf, tmap.weight, w_th)
        targets = [np.asarray(v, np.int64).reshape(-1, 3) for p in outcome.paths.values()
                   for v in (p.viewpoint_ises or []) if len(v)]
        target_ises = np.unique(np.concatenate(targets), axis=0) if targets else np.zeros((0, 3), np.int64)
        return {"t_s": now_s, "all": classify(tmap.weight, w_th, self.observed_min_weight, ises),
                "targets": classify(tmap.weight, w_th, self.observed_min_weight, target_ises)}


def totals(records: list[dict]) -> dict:
    """Sums over the replans (an ISE present at k replans counts k times)."""
    out = {}
    for key in ("all", "targets"):
        n = sum(r[key]["n"] for r in records)
        unobs = sum(r[key]["unobserved"] for r in records)
        below = sum(r[key]["below_w_th"] for r in records)
        hist = np.sum([r[key]["hist"] for r in records], axis=0).astype(int).tolist() if records else []
        out[key] = {"n": n, "unobserved": unobs, "below_w_th": below,
                    "unobserved_pct": 100.0 * unobs / n if n else None,
                    "below_w_th_pct": 100.0 * below / n if n else None, "hist": hist}
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene name or a mesh path")
    ap.add_argument("--profile", default=None, help="a mesh path's parameters: a built-in profile name "
                    "(default: the Powerplant's, scaled to the mesh)")
    ap.add_argument("--robots", type=int, default=1)
    ap.add_argument("--arch", choices=("single", "centralized", "distributed"), default="single")
    ap.add_argument("--planner", choices=("tsga", "nnb"), default=None)
    ap.add_argument("--max-sim-time", type=float, default=600.0)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                    help="mission config override, dotted key (repeatable)")
    ap.add_argument("--out", default="out/ise_frontier")
    return ap


def _overrides(args) -> dict:
    ov: dict = {"arch": args.arch, "max_sim_time_s": args.max_sim_time}
    if args.seed is not None:
        ov["seed"] = args.seed
    if args.planner is not None:
        ov["planner"] = {"kind": args.planner}
    for item in args.set:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set wants KEY=JSON, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"--set {key}: {raw!r} is not JSON ({exc})") from exc
        node = ov
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key}: {p} is not a table")
        node[parts[-1]] = value
    return ov


def run(args: argparse.Namespace) -> dict:
    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config
    from fleetscan.sims.scenes import get_scene

    scene = get_scene(args.scene, profile_from=args.profile) if args.profile else get_scene(args.scene)
    ov = _overrides(args)
    ov["fleet"] = (scene.profile.robot_kind,) * args.robots
    cfg = build_mission_config(scene, None, ov)
    mission = InprocMission(cfg, scene)
    tap = ReplanTap(mission, cfg.tsdf.mesh_min_weight)
    t = time.perf_counter()
    result = mission.run()
    summary = {"totals": totals(tap.records), "n_replans": len(tap.records),
               "hist_edges": [e * cfg.tsdf.w_th for e in HIST_EDGES_FRACTION_OF_WTH],
               "w_th": cfg.tsdf.w_th, "observed_min_weight": cfg.tsdf.mesh_min_weight,
               "path_length_m": {str(k): v for k, v in result.path_length_m.items()},
               "sim_time_s": result.sim_time_s,
               "timing_s": {"mission_with_tap": time.perf_counter() - t, "tap": tap.tap_s},
               "records": tap.records}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "ise_frontier.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    return summary


def main(argv=None) -> int:
    summary = run(build_parser().parse_args(argv))
    for key, what in (("all", "ISEs of the map"), ("targets", "ISEs the paths were planned for")):
        t = summary["totals"][key]
        if not t["n"]:
            continue
        print(f"{what} (summed over {summary['n_replans']} replans): {t['n']}; waiting for never-observed space "
              f"{t['unobserved_pct']:.1f} %, for observed space below W_th {t['below_w_th_pct']:.1f} %")
        edges = summary["hist_edges"]
        print("  largest unknown-neighbour weight: " + ", ".join(
            f"[{a:.3g}, {b:.3g}) {100.0 * c / t['n']:.1f} %" for a, b, c in zip(edges[:-1], edges[1:], t["hist"])))
    print(f"timing: {summary['timing_s']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
