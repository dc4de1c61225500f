"""One-factor-at-a-time sweep of our own planner design knobs (fleetscan issue 3).

Each setting ``SECTION.KEY=VALUE`` (or a bare ``KEY=VALUE`` of ``[planner]`` /
``[viewpoints]``) is applied on top of a base config file, written as a TOML
config and run as its own ``fleetscan run --transport inproc`` mission in a
subprocess (so that a crash or a leak of one run cannot taint the others);
the baseline (no setting) is run too, once per seed.  Up to ``--jobs``
missions run at a time.  Every run's ``metrics.json`` is reduced to one row:
coverage, path length, path per coverage point, replans, the time budget
(idle / turning / dwelling / cruising / accelerating), the planning wall time
and the ground-truth clearance (safe when the closest approach to the true
structure stays above the collision radius minus half a voxel diagonal, the
simulator's own collision tolerance).  The rows go to ``OUT/knobs.csv`` and
``OUT/knobs.md``, with the wall-clock start and end of every run, so that a
row can be matched to the state of a tree other people edit meanwhile.

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_knobs.py \\
        --scene /work/shared/scenes/powerplant.ply --robots 1 --arch single --max-sim-time 600 \\
        --set horizon_clusters=1,4,0 --set max_visits_per_ise=1,3 --seeds 0 1 --jobs 2 --out /tmp/knobs/pp1

    # re-tabulate finished runs without running anything
    ... bench_knobs.py --out /tmp/knobs/pp1 --collect

A run whose ``OUT/NAME/metrics.json`` exists is not run again (``--force`` re-runs it).

Tour diagnosis (``--tour``): re-runs the replan of every snapshot that
``benchmarks/bench_replan.py --save`` pickled (planner, map, states) with
``horizon_clusters`` set to ``--tour-horizon`` (0: the whole maxATSP route)
and prints the first robot's viewpoints in visiting order: position, yaw, ISEs
planned, the hop along the path and its chord, the height and yaw change, the
ISEs shared with the previous viewpoint (and their Jaccard index), the ISEs no
earlier viewpoint was planned for, and the cluster; then a summary::

    ... bench_replan.py --scene /work/shared/scenes/powerplant.ply --robots 1 --arch single \
        --max-sim-time 260 --snap-at 120 --save /tmp/pp_snaps.pkl --repeat 0
    ... bench_knobs.py --tour /tmp/pp_snaps.pkl --tour-horizon 0   # -1: keep the snapshot planner's horizon
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import math
import os
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from fleetscan.common.config import PlannerConfig, ViewpointConfig, load_config_file, replace_checked
from fleetscan.common.errors import ConfigError
from fleetscan.sims.mission_config import MissionConfig

#: sections a bare knob name is looked up in, in this order
_BARE_SECTIONS = (("planner", PlannerConfig), ("viewpoints", ViewpointConfig))

#: time-budget activities, as sims.bodies.TIME_BUDGET_KEYS
_BUDGET_KEYS = ("idle", "turning", "dwelling", "cruising", "accelerating")

#: the columns of the table, in order
COLUMNS = ("name", "knob", "value", "scene", "robots", "arch", "seed", "max_sim_time_s", "coverage_pct",
           "path_length_m", "m_per_cov_pct", "completion_time_s", "n_replans", "plan_wall_s",
           *(f"t_{k}_s" for k in _BUDGET_KEYS), "gt_min_dist_m", "gt_safe", "n_in_collision",
           "utility_replans", "obstacle_replans", "finished", "start", "end", "status")


# ---------------------------------------------------------------------------- settings and configs
def parse_value(text: str) -> Any:
    """A TOML scalar (``4``, ``0.5``, ``true``, ``"free"``) or, failing that, the bare string.

    Raises
    ------
    ConfigError
        For an empty value.
    """
    text = text.strip()
    if not text:
        raise ConfigError("empty knob value")
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def knob_path(name: str) -> tuple[str, ...]:
    """``"horizon_clusters"`` -> ``("planner", "horizon_clusters")``; dotted names are kept as given.

    Raises
    ------
    ConfigError
        For a bare name that is no field of PlannerConfig or ViewpointConfig.
    """
    name = name.strip().replace("-", "_")
    if "." in name:
        return tuple(name.split("."))
    for section, cls in _BARE_SECTIONS:
        if name in {f.name for f in dataclasses.fields(cls)}:
            return (section, name)
    raise ConfigError(f"unknown knob {name!r}: not a field of [planner] or [viewpoints]; "
                      f"give SECTION.KEY for other sections")


@dataclass(frozen=True)
class Setting:
    """One knob at one value; ``knob = None`` is the baseline."""

    knob: tuple[str, ...] | None
    value: Any = None

    @property
    def label(self) -> str:
        if self.knob is None:
            return "baseline"
        v = str(self.value).lower() if isinstance(self.value, bool) else str(self.value)
        return f"{self.knob[-1]}={v}"

    @property
    def knob_name(self) -> str:
        return "baseline" if self.knob is None else ".".join(self.knob)


def parse_settings(specs: Iterable[str]) -> list[Setting]:
    """``["horizon_clusters=1,4", "viewpoints.merge_eps_m=1.5"]`` -> one Setting per value.

    A comma separates values; a value that is itself a list is not supported (no knob needs one).
    """
    out: list[Setting] = []
    for spec in specs:
        name, sep, values = spec.partition("=")
        if not sep:
            raise ConfigError(f"bad setting {spec!r}: expected KNOB=V1[,V2...]")
        path = knob_path(name)
        for v in values.split(","):
            out.append(Setting(path, parse_value(v)))
    return out


def merged(base: dict, setting: Setting) -> dict:
    """A deep copy of the nested config dict ``base`` with ``setting`` applied."""
    out = json.loads(json.dumps(base))
    if setting.knob is None:
        return out
    node = out
    for key in setting.knob[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{'.'.join(setting.knob)}: {key!r} is a value in the base config, not a section")
    node[setting.knob[-1]] = setting.value
    return out


def validate(overrides: dict) -> MissionConfig:
    """Apply ``overrides`` to a default MissionConfig: unknown keys and bad values raise ConfigError now,
    not two minutes into a subprocess."""
    return replace_checked(MissionConfig(), overrides)


def _toml_scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string literal is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_scalar(x) for x in v) + "]"
    raise ConfigError(f"cannot write {type(v).__name__} value {v!r} to TOML")


def to_toml(config: dict) -> str:
    """Nested dict (top-level keys and one level of sections) -> TOML text readable by ``load_config_file``."""
    top = [f"{k} = {_toml_scalar(v)}" for k, v in config.items() if not isinstance(v, dict)]
    lines = top + ([""] if top else [])
    for section, body in config.items():
        if not isinstance(body, dict):
            continue
        if any(isinstance(v, dict) for v in body.values()):
            raise ConfigError(f"section [{section}] nests deeper than the mission config does")
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_scalar(v)}" for k, v in body.items()]
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class RunSpec:
    """One mission of the sweep."""

    setting: Setting
    seed: int
    scene: str
    robots: int
    arch: str
    max_sim_time_s: float
    config: dict = field(default_factory=dict, compare=False)

    @property
    def name(self) -> str:
        return f"{self.setting.label}_s{self.seed}".replace("/", "_")

    def command(self, config_path: str, out_dir: str, executable: str) -> list[str]:
        return [executable, "run", "--transport", "inproc", "--scene", self.scene, "--robots", str(self.robots),
                "--arch", self.arch, "--max-sim-time", f"{self.max_sim_time_s:g}", "--seed", str(self.seed),
                "--no-progress", "--config", config_path, "--out", out_dir]


def sweep_specs(base: dict, settings: Sequence[Setting], seeds: Sequence[int], scene: str, robots: int, arch: str,
                max_sim_time_s: float, baseline: bool = True) -> list[RunSpec]:
    """Baseline and every setting, per seed (seed-major, so a partial sweep has whole seeds).

    Every merged config is validated before anything runs.
    """
    todo = ([Setting(None)] if baseline else []) + list(settings)
    specs = []
    for seed in seeds:
        for s in todo:
            cfg = merged(base, s)
            validate(cfg)
            specs.append(RunSpec(s, int(seed), scene, int(robots), arch, float(max_sim_time_s), cfg))
    return specs


def _now() -> str:
    return datetime.datetime.now().strftime("%H:%M:%S")


def run_subprocess(spec: RunSpec, out_root: str, executable: str, force: bool = False) -> dict:
    """Run one mission as ``fleetscan run``; returns ``{"start", "end", "status"}``.

    ``OUT/NAME.toml`` is the config, ``OUT/NAME/`` the run's outputs, ``OUT/NAME.log`` its output;
    ``OUT/NAME/wall.json`` records the wall-clock start and end.
    """
    run_dir = os.path.join(out_root, spec.name)
    wall_path = os.path.join(run_dir, "wall.json")
    if not force and os.path.isfile(os.path.join(run_dir, "metrics.json")):
        if os.path.isfile(wall_path):
            with open(wall_path) as fh:
                return json.load(fh) | {"status": "cached"}
        return {"start": "", "end": "", "status": "cached"}
    cfg_path = os.path.join(out_root, spec.name + ".toml")
    with open(cfg_path, "w") as fh:
        fh.write(to_toml(spec.config))
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    start = _now()
    with open(os.path.join(out_root, spec.name + ".log"), "w") as log:
        rc = subprocess.call(spec.command(cfg_path, run_dir, executable), stdout=log, stderr=subprocess.STDOUT,
                             env=env)
    wall = {"start": start, "end": _now(), "status": "ok" if rc == 0 else f"exit {rc}"}
    os.makedirs(run_dir, exist_ok=True)
    with open(wall_path, "w") as fh:
        json.dump(wall, fh)
    return wall


def metrics_row(metrics: dict) -> dict:
    """The table's figures of one ``metrics.json`` (missing entries: None)."""
    cov = metrics.get("coverage_pct")
    path = (metrics.get("path_length_m") or {}).get("total")
    budget: dict[str, float] = dict.fromkeys(_BUDGET_KEYS, 0.0)
    for per_robot in (metrics.get("time_budget_s") or {}).values():
        for k in _BUDGET_KEYS:
            budget[k] += float(per_robot.get(k, 0.0))
    plan_wall = sum(float(v.get("median_s", 0.0)) * int(v.get("n", 0))
                    for v in (metrics.get("planning_wall_s") or {}).values() if isinstance(v, dict))
    gt = metrics.get("gt_clearance") or {}
    radii = [float(r) for r in _collision_radii(metrics)]
    tol = 0.5 * math.sqrt(3.0) * float(((metrics.get("config") or {}).get("tsdf") or {}).get("voxel_m", 0.3))
    d_min = gt.get("min_distance_m")
    safe = None if d_min is None or not radii else bool(d_min >= max(radii) - tol)
    base = (metrics.get("core_stats") or {})
    return {
        "coverage_pct": cov, "path_length_m": path,
        "m_per_cov_pct": (path / cov) if cov and path is not None else None,
        "completion_time_s": metrics.get("completion_time_s"), "n_replans": metrics.get("n_replans"),
        "plan_wall_s": plan_wall, **{f"t_{k}_s": budget[k] for k in _BUDGET_KEYS},
        "gt_min_dist_m": d_min, "gt_safe": safe, "n_in_collision": gt.get("n_in_collision"),
        "utility_replans": _base_stat(base, "utility_replans"), "obstacle_replans": _base_stat(base, "obstacle_replans"),
        "finished": metrics.get("finished"),
    }


def _collision_radii(metrics: dict) -> list[float]:
    cfg = metrics.get("config") or {}
    return [float((cfg.get(kind) or {}).get("collision_radius_m", 1.0)) for kind in set(metrics.get("fleet") or [])]


def _base_stat(core_stats: dict, key: str):
    vals = [v.get(key) for v in core_stats.values() if isinstance(v, dict) and key in v]
    return sum(vals) if vals else None


def spec_row(spec: RunSpec, out_root: str, wall: dict) -> dict:
    """One row of the table for a finished (or failed) run."""
    row = {"name": spec.name, "knob": spec.setting.knob_name,
           "value": "" if spec.setting.knob is None else spec.setting.value, "scene": os.path.basename(spec.scene),
           "robots": spec.robots, "arch": spec.arch, "seed": spec.seed, "max_sim_time_s": spec.max_sim_time_s,
           "start": wall.get("start", ""), "end": wall.get("end", ""), "status": wall.get("status", "")}
    path = os.path.join(out_root, spec.name, "metrics.json")
    if os.path.isfile(path):
        with open(path) as fh:
            row |= metrics_row(json.load(fh))
    elif row["status"] in ("ok", "cached"):
        row["status"] = "no metrics.json"
    return {c: row.get(c) for c in COLUMNS}


def run_sweep(specs: Sequence[RunSpec], out_root: str, jobs: int = 2, runner: Callable[[RunSpec], dict] | None = None,
              on_row: Callable[[dict], None] | None = None) -> list[dict]:
    """Run ``specs`` with ``jobs`` at a time; rows in the order of ``specs``.

    ``runner(spec) -> {"start", "end", "status"}`` runs one mission (default: :func:`run_subprocess` with
    the ``fleetscan`` next to this Python); ``on_row`` sees each row as soon as its run ends.
    """
    if jobs < 1:
        raise ConfigError(f"jobs must be >= 1, got {jobs}")
    os.makedirs(out_root, exist_ok=True)
    if runner is None:
        exe = os.path.join(os.path.dirname(sys.executable), "fleetscan")
        runner = lambda s: run_subprocess(s, out_root, exe)  # noqa: E731

    def one(spec: RunSpec) -> dict:
        row = spec_row(spec, out_root, runner(spec))
        if on_row is not None:
            on_row(row)
        return row

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(one, specs))


# ---------------------------------------------------------------------------- tables
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 10 or v == 0 else f"{v:.2f}"
    return str(v)


def write_csv(rows: Sequence[dict], path: str) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c) for c in COLUMNS})


def markdown_table(rows: Sequence[dict], columns: Sequence[str] = COLUMNS) -> str:
    """Rows as a GitHub Markdown table; with a per-(scene, seed) delta of coverage to that seed's baseline."""
    base_cov = {(r["scene"], r["arch"], r["seed"]): r.get("coverage_pct") for r in rows if r["knob"] == "baseline"}
    cols = list(columns)
    with_delta = bool(base_cov) and "coverage_pct" in cols
    if with_delta:
        cols.insert(cols.index("coverage_pct") + 1, "d_cov")
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        vals = []
        for c in cols:
            if c == "d_cov":
                b, v = base_cov.get((r["scene"], r["arch"], r["seed"])), r.get("coverage_pct")
                vals.append("-" if b is None or v is None else f"{v - b:+.1f}")
            else:
                vals.append(_fmt(r.get(c)))
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def write_tables(rows: Sequence[dict], out_root: str) -> tuple[str, str]:
    """``OUT/knobs.csv`` and ``OUT/knobs.md``; returns both paths."""
    csv_path, md_path = os.path.join(out_root, "knobs.csv"), os.path.join(out_root, "knobs.md")
    write_csv(rows, csv_path)
    with open(md_path, "w") as fh:
        fh.write(markdown_table(rows))
    return csv_path, md_path


# ---------------------------------------------------------------------------- tour diagnosis
def tour_stats(waypoints_W: np.ndarray, viewpoint_keys: np.ndarray, yaw_at: np.ndarray, viewpoint_ises: Sequence,
               cluster_of_row: Sequence[int] | None = None) -> tuple[list[dict], dict]:
    """Per-viewpoint figures of one planned path, and their summary (why does the path zigzag?).

    Parameters
    ----------
    waypoints_W : (k, 3) float64
        The path, row 0 being the robot's position.
    viewpoint_keys : (k,) int64
        -1 for plain (roadmap) waypoints.
    yaw_at : (k,) float64
    viewpoint_ises : sequence of k (n_i, 3) int arrays
        ISE voxels each waypoint's viewpoint is planned to scan.
    cluster_of_row : sequence of k ints or None
        Cluster id of each viewpoint row (-1 elsewhere).

    Returns
    -------
    rows : list of dict
        Per viewpoint in visiting order: ``x, y, z, yaw_deg, n_ises``, ``hop_m`` (along the path from the
        previous viewpoint, or from the start), ``straight_m`` (the chord), ``dz_m``, ``dyaw_deg``
        (absolute yaw change), ``shared`` (ISEs also planned for the previous viewpoint), ``jaccard``,
        ``novel`` (ISEs planned for no earlier viewpoint of the path), ``cluster``.
    summary : dict
        Counts and medians over the hops (from the second viewpoint on).
    """
    w = np.asarray(waypoints_W, float).reshape(-1, 3)
    keys = np.asarray(viewpoint_keys)
    seg = np.r_[0.0, np.linalg.norm(np.diff(w, axis=0), axis=1)]
    along = np.cumsum(seg)
    vp_rows = np.flatnonzero(keys >= 0)
    rows: list[dict] = []
    prev_row, prev_set = 0, None
    seen: set = set()
    for i in vp_rows:
        ises = np.asarray(viewpoint_ises[i]).reshape(-1, 3)
        cur = {tuple(v) for v in ises.tolist()}
        shared = len(cur & prev_set) if prev_set is not None else 0
        union = len(cur | prev_set) if prev_set is not None else len(cur)
        prev_yaw = float(yaw_at[prev_row])
        rows.append({"row": int(i), "x": float(w[i, 0]), "y": float(w[i, 1]), "z": float(w[i, 2]),
                     "yaw_deg": math.degrees(float(yaw_at[i])), "n_ises": len(cur),
                     "hop_m": float(along[i] - along[prev_row]),
                     "straight_m": float(np.linalg.norm(w[i] - w[prev_row])), "dz_m": float(w[i, 2] - w[prev_row, 2]),
                     "dyaw_deg": abs(math.degrees(_wrap(float(yaw_at[i]) - prev_yaw))),
                     "shared": shared, "jaccard": (shared / union) if union and prev_set is not None else 0.0,
                     "novel": len(cur - seen),
                     "cluster": int(cluster_of_row[i]) if cluster_of_row is not None else -1})
        prev_row, prev_set = int(i), cur
        seen |= cur
    hops = rows[1:]
    summary: dict[str, Any] = {"n_viewpoints": len(rows), "length_m": float(along[-1]) if len(along) else 0.0}
    if hops:
        hop = np.array([r["hop_m"] for r in hops])
        chord = np.array([r["straight_m"] for r in hops])
        dyaw = np.array([r["dyaw_deg"] for r in hops])
        dz = np.abs(np.array([r["dz_m"] for r in hops]))
        jac = np.array([r["jaccard"] for r in hops])
        same_cluster = [r["cluster"] == p["cluster"] for p, r in zip(rows[:-1], rows[1:])]
        # direction reversals: the horizontal chord turns back by more than 90 deg from one hop to the next
        d = np.array([[r["x"], r["y"]] for r in rows])
        v = np.diff(d, axis=0)
        norm = np.linalg.norm(v, axis=1)
        ok = (norm[:-1] > 1e-6) & (norm[1:] > 1e-6)
        cos = np.einsum("ij,ij->i", v[:-1], v[1:])[ok] / (norm[:-1][ok] * norm[1:][ok]) if len(v) > 1 else np.zeros(0)
        summary |= {"hop_median_m": float(np.median(hop)), "hop_p90_m": float(np.percentile(hop, 90)),
                    "hops_under_2m": int((hop < 2.0).sum()), "chord_median_m": float(np.median(chord)),
                    "detour_ratio_median": float(np.median(hop[chord > 1e-6] / chord[chord > 1e-6]))
                    if (chord > 1e-6).any() else None,
                    "dyaw_median_deg": float(np.median(dyaw)), "dyaw_over_90": int((dyaw > 90).sum()),
                    "dz_median_m": float(np.median(dz)), "dz_over_1m": int((dz > 1.0).sum()),
                    "jaccard_median": float(np.median(jac)), "overlap_over_half": int((jac > 0.5).sum()),
                    "reversals": int((cos < 0).sum()), "turn_pairs": int(ok.sum()),
                    "same_cluster_hops": int(sum(same_cluster)), "n_ises_median": float(np.median(
                        [r["n_ises"] for r in rows])),
                    "novel_median": float(np.median([r["novel"] for r in hops])),
                    "novel_under_5": int(sum(r["novel"] < 5 for r in hops)), "n_ises_planned": len(seen)}
    return rows, summary


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def tour_from_snapshot(blob: bytes, horizon_clusters: int | None = 0) -> tuple[list[dict], dict, dict]:
    """Re-run one ``bench_replan.py --save`` snapshot's replan and diagnose the first robot's path.

    ``horizon_clusters`` replaces the planner's (0 = the whole maxATSP route; None keeps it and the
    planner's ``first_cluster``; otherwise the route is shown, ``first_cluster = 'route'``).
    Returns ``(rows, summary, info)``, ``info`` holding the replan's counts and the cluster sizes.
    """
    import pickle

    from fleetscan.agent.planning.pipeline import MissionPlanner

    planner, tmap, states, kw = pickle.loads(blob)
    if horizon_clusters is not None:
        # the tour is the maxATSP route: first_cluster='best' would cut it to one cluster
        planner.config = dataclasses.replace(planner.config, horizon_clusters=int(horizon_clusters),
                                             first_cluster="route")
    captured: list = []
    original = MissionPlanner._allocate

    def recording(self, kind, robots, robot_pos, dist_start, vp_dist, vps, clusters, gains, *a, **k):
        out = original(self, kind, robots, robot_pos, dist_start, vp_dist, vps, clusters, gains, *a, **k)
        if not k.get("_pruned", False) and not captured:
            captured.append((vps, clusters, out))
        return out

    MissionPlanner._allocate = recording
    try:
        outcome = planner.replan(tmap, states, **kw)
    finally:
        MissionPlanner._allocate = original
    if not outcome.paths:
        return [], {"n_viewpoints": 0}, {"reason": outcome.reason}
    rid = sorted(outcome.paths)[0]
    p = outcome.paths[rid]
    cluster_of_row = np.full(len(p.waypoints_W), -1, np.int64)
    info: dict[str, Any] = {"robot": rid, "n_ises": outcome.n_ises, "stats": {k: v for k, v in outcome.stats.items()
                                                                             if k != "stage_s"},
                            "clusters_in_route": list(p.clusters)}
    if captured:
        vps, clusters, alloc_out = captured[0]
        member_of = {int(v): c for c, mem in enumerate(clusters) for v in np.asarray(mem).tolist()}
        for r, vp_seq, cl_seq, _ in alloc_out:
            if r != rid:
                continue
            pos = {tuple(np.round(vps.position_W[v], 9)): member_of.get(int(v), -1) for v in vp_seq}
            for i in np.flatnonzero(p.viewpoint_keys >= 0):
                cluster_of_row[i] = pos.get(tuple(np.round(p.waypoints_W[i], 9)), -1)
            info["cluster_sizes"] = [len(clusters[c]) for c in cl_seq]
    rows, summary = tour_stats(p.waypoints_W, p.viewpoint_keys, p.yaw_at, p.viewpoint_ises, cluster_of_row)
    return rows, summary, info


def print_tour(rows: list[dict], summary: dict, info: dict, title: str) -> None:
    print(f"\n== {title}: robot {info.get('robot')}, {summary.get('n_viewpoints')} viewpoints, "
          f"{summary.get('length_m', 0.0):.1f} m; clusters in route {len(info.get('clusters_in_route', []))} "
          f"(sizes {info.get('cluster_sizes')}); counts {info.get('stats')}")
    print(f"{'#':>3} {'cl':>3} {'x':>7} {'y':>7} {'z':>6} {'yaw':>6} {'nISE':>5} {'hop':>6} {'chord':>6} "
          f"{'dz':>6} {'dyaw':>5} {'shared':>6} {'jacc':>5} {'novel':>5}")
    for n, r in enumerate(rows):
        print(f"{n:3d} {r['cluster']:3d} {r['x']:7.2f} {r['y']:7.2f} {r['z']:6.2f} {r['yaw_deg']:6.0f} "
              f"{r['n_ises']:5d} {r['hop_m']:6.2f} {r['straight_m']:6.2f} {r['dz_m']:+6.2f} {r['dyaw_deg']:5.0f} "
              f"{r['shared']:6d} {r['jaccard']:5.2f} {r['novel']:5d}")
    print("summary:", json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in summary.items()}))


# ---------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene or mesh path")
    ap.add_argument("--robots", type=int, default=1)
    ap.add_argument("--arch", default="single", choices=("single", "centralized", "distributed"))
    ap.add_argument("--max-sim-time", type=float, default=600.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--base-config", help="TOML/YAML config every run starts from (default: none)")
    ap.add_argument("--set", action="append", default=[], metavar="KNOB=V1[,V2...]",
                    help="a knob and its levels; repeatable (bare names: [planner] or [viewpoints] fields)")
    ap.add_argument("--no-baseline", action="store_true", help="do not run the baseline")
    ap.add_argument("--jobs", type=int, default=2, help="missions at a time (default 2)")
    ap.add_argument("--out", help="output folder (runs, configs, logs, knobs.csv, knobs.md)")
    ap.add_argument("--force", action="store_true", help="re-run runs that already have a metrics.json")
    ap.add_argument("--collect", action="store_true", help="only tabulate the runs already in --out")
    ap.add_argument("--tour", metavar="SNAPSHOTS.pkl",
                    help="instead of a sweep: diagnose the viewpoint tour of each bench_replan.py --save snapshot")
    ap.add_argument("--tour-horizon", type=int, default=0,
                    help="--tour: horizon_clusters for the re-run replan (0: the whole route; -1: keep)")
    args = ap.parse_args(argv)
    if args.tour:
        import pickle

        with open(args.tour, "rb") as fh:
            snaps = pickle.load(fh)
        for t, blob in snaps:
            rows, summary, info = tour_from_snapshot(blob, None if args.tour_horizon < 0 else args.tour_horizon)
            print_tour(rows, summary, info, f"snapshot t={t:.0f} s, horizon_clusters={args.tour_horizon}")
        return 0
    if not args.out:
        ap.error("--out is required for a sweep")

    base = load_config_file(args.base_config) if args.base_config else {}
    specs = sweep_specs(base, parse_settings(args.set), args.seeds, args.scene, args.robots, args.arch,
                        args.max_sim_time, baseline=not args.no_baseline)
    os.makedirs(args.out, exist_ok=True)
    if args.collect:
        rows = []
        for s in specs:
            wall_path = os.path.join(args.out, s.name, "wall.json")
            wall = json.load(open(wall_path)) if os.path.isfile(wall_path) else {"status": "not run"}
            rows.append(spec_row(s, args.out, wall))
    else:
        exe = os.path.join(os.path.dirname(sys.executable), "fleetscan")

        def show(row: dict) -> None:
            print(f"[{row['end']}] {row['name']}: coverage {_fmt(row['coverage_pct'])} %, path "
                  f"{_fmt(row['path_length_m'])} m, replans {_fmt(row['n_replans'])}, gt min "
                  f"{_fmt(row['gt_min_dist_m'])} m ({row['status']})", flush=True)

        rows = run_sweep(specs, args.out, args.jobs, lambda s: run_subprocess(s, args.out, exe, args.force), show)
    csv_path, md_path = write_tables(rows, args.out)
    print(markdown_table(rows, ("name", "seed", "coverage_pct", "path_length_m", "m_per_cov_pct", "n_replans",
                                "t_idle_s", "t_turning_s", "gt_min_dist_m", "gt_safe", "start")))
    print(f"tables: {csv_path}, {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
