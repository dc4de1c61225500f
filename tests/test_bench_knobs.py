"""benchmarks/bench_knobs.py: settings, config building, TOML round trip, rows and tables (mocked runs)."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import pathlib
import sys
import threading
import tomllib

import pytest

from fleetscan.common.config import load_config_file
from fleetscan.common.errors import ConfigError
from fleetscan.sims.mission_config import MissionConfig

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_knobs.py"
_spec = importlib.util.spec_from_file_location("bench_knobs", _PATH)
bk = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = bk  # dataclasses look their module up
_spec.loader.exec_module(bk)


def test_parse_value_scalars():
    assert bk.parse_value("4") == 4 and isinstance(bk.parse_value("4"), int)
    assert bk.parse_value("0.5") == 0.5
    assert bk.parse_value("true") is True and bk.parse_value("false") is False
    assert bk.parse_value('"obstacle"') == "obstacle"
    assert bk.parse_value("obstacle") == "obstacle"  # bare word: a string
    with pytest.raises(ConfigError):
        bk.parse_value("  ")


def test_knob_path_bare_dotted_and_unknown():
    assert bk.knob_path("horizon_clusters") == ("planner", "horizon_clusters")
    assert bk.knob_path("merge_eps_m") == ("viewpoints", "merge_eps_m")
    assert bk.knob_path("max-visits-per-ise") == ("planner", "max_visits_per_ise")
    assert bk.knob_path("uav.nominal_speed_mps") == ("uav", "nominal_speed_mps")
    with pytest.raises(ConfigError, match="unknown knob"):
        bk.knob_path("no_such_knob")


def test_parse_settings_one_per_value():
    s = bk.parse_settings(["horizon_clusters=1,4,0", "prune_redundant_viewpoints=false"])
    assert [x.label for x in s] == ["horizon_clusters=1", "horizon_clusters=4", "horizon_clusters=0",
                                    "prune_redundant_viewpoints=false"]
    assert s[3].value is False
    with pytest.raises(ConfigError, match="KNOB="):
        bk.parse_settings(["horizon_clusters"])


def test_merged_does_not_touch_base_and_overrides():
    base = {"planner": {"horizon_clusters": 2, "lambda_tc": 0.3}, "seed": 3}
    out = bk.merged(base, bk.Setting(("planner", "horizon_clusters"), 4))
    assert out == {"planner": {"horizon_clusters": 4, "lambda_tc": 0.3}, "seed": 3}
    assert base["planner"]["horizon_clusters"] == 2
    out2 = bk.merged(base, bk.Setting(("viewpoints", "merge_eps_m"), 1.5))
    assert out2["viewpoints"] == {"merge_eps_m": 1.5} and out2["planner"] == base["planner"]
    assert bk.merged(base, bk.Setting(None)) == base
    with pytest.raises(ConfigError, match="not a section"):
        bk.merged(base, bk.Setting(("seed", "x"), 1))


def test_toml_round_trip_through_the_mission_loader(tmp_path):
    cfg = {"max_sim_time_s": 600.0, "planner": {"horizon_clusters": 0, "unknown_space": "obstacle",
                                                 "prune_redundant_viewpoints": False, "replan_period_s": 10.0},
           "viewpoints": {"merge_eps_m": 1.5}, "eval": {"e_max_m": float("inf")}}
    p = tmp_path / "c.toml"
    p.write_text(bk.to_toml(cfg))
    back = load_config_file(str(p))
    assert back == cfg
    assert tomllib.loads(bk.to_toml({"fleet": ["uav", "ugv"]}))["fleet"] == ["uav", "ugv"]
    with pytest.raises(ConfigError):
        bk.to_toml({"planner": {"deep": {"x": 1}}})


def test_sweep_specs_validates_and_orders_seed_major():
    settings = bk.parse_settings(["horizon_clusters=1,4"])
    specs = bk.sweep_specs({}, settings, [0, 1], "powerplant", 3, "centralized", 600)
    assert [s.name for s in specs] == ["baseline_s0", "horizon_clusters=1_s0", "horizon_clusters=4_s0",
                                       "baseline_s1", "horizon_clusters=1_s1", "horizon_clusters=4_s1"]
    assert specs[2].config == {"planner": {"horizon_clusters": 4}}
    cmd = specs[4].command("/c.toml", "/o", "fleetscan")
    assert cmd[cmd.index("--seed") + 1] == "1" and cmd[cmd.index("--robots") + 1] == "3"
    assert isinstance(bk.validate(specs[2].config), MissionConfig)
    # a value the config rejects is caught before any run
    with pytest.raises(ConfigError):
        bk.sweep_specs({}, bk.parse_settings(["horizon_clusters=-1"]), [0], "powerplant", 1, "single", 600)
    with pytest.raises(ConfigError):
        bk.sweep_specs({}, bk.parse_settings(["planner.not_a_field=1"]), [0], "powerplant", 1, "single", 600)


def _fake_metrics(coverage, path, d_min, radius=1.0):
    return {"coverage_pct": coverage, "path_length_m": {"total": path}, "completion_time_s": 600.0, "n_replans": 7,
            "finished": False, "fleet": ["uav"],
            "config": {"uav": {"collision_radius_m": radius}, "tsdf": {"voxel_m": 0.3}},
            "planning_wall_s": {"ises": {"median_s": 0.5, "max_s": 1.0, "n": 4},
                                "paths": {"median_s": 0.25, "max_s": 1.0, "n": 4}},
            "time_budget_s": {"1": {"idle": 10.0, "turning": 100.0, "dwelling": 50.0, "cruising": 400.0,
                                    "accelerating": 40.0},
                              "2": {"idle": 5.0, "turning": 0.0, "dwelling": 0.0, "cruising": 0.0,
                                    "accelerating": 0.0}},
            "gt_clearance": {"min_distance_m": d_min, "n_in_collision": 0},
            "core_stats": {"0": {"utility_replans": 3, "obstacle_replans": 1}, "1": {"frames": 600}}}


def test_metrics_row_figures():
    row = bk.metrics_row(_fake_metrics(20.0, 150.0, 0.9))
    assert row["m_per_cov_pct"] == pytest.approx(7.5)
    assert row["plan_wall_s"] == pytest.approx(0.5 * 4 + 0.25 * 4)
    assert row["t_idle_s"] == 15.0 and row["t_cruising_s"] == 400.0
    assert row["utility_replans"] == 3 and row["obstacle_replans"] == 1
    # safe: min distance >= radius - half a voxel diagonal (1 - 0.26)
    assert row["gt_safe"] is True
    assert bk.metrics_row(_fake_metrics(20.0, 150.0, 0.70))["gt_safe"] is False
    empty = bk.metrics_row({})
    assert empty["coverage_pct"] is None and empty["m_per_cov_pct"] is None and empty["gt_safe"] is None


def test_run_sweep_with_mocked_runner_writes_tables(tmp_path):
    settings = bk.parse_settings(["horizon_clusters=4", "max_visits_per_ise=3"])
    specs = bk.sweep_specs({}, settings, [0, 1], "/some/dir/powerplant.ply", 1, "single", 600)
    coverage = {"baseline": 10.0, "horizon_clusters=4": 12.5, "max_visits_per_ise=3": 9.0}
    running, peak, lock = [0], [0], threading.Lock()

    def runner(spec):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        d = tmp_path / spec.name
        d.mkdir()
        cov = coverage[spec.setting.label] + spec.seed
        (d / "metrics.json").write_text(json.dumps(_fake_metrics(cov, 100.0, 1.2)))
        with lock:
            running[0] -= 1
        return {"start": "04:00:00", "end": "04:02:00", "status": "ok"}

    seen = []
    rows = bk.run_sweep(specs, str(tmp_path), jobs=2, runner=runner, on_row=seen.append)
    assert [r["name"] for r in rows] == [s.name for s in specs] and len(seen) == len(specs)
    assert peak[0] <= 2
    assert rows[1]["scene"] == "powerplant.ply" and rows[1]["coverage_pct"] == 12.5 and rows[4]["coverage_pct"] == 13.5
    csv_path, md_path = bk.write_tables(rows, str(tmp_path))
    with open(csv_path) as fh:
        back = list(csv.DictReader(fh))
    assert [r["name"] for r in back] == [r["name"] for r in rows]
    assert float(back[2]["coverage_pct"]) == 9.0 and back[0]["gt_safe"] == "True"
    md = open(md_path).read().splitlines()
    header = [c.strip() for c in md[0].strip("|").split("|")]
    assert "d_cov" in header and len(md) == 2 + len(rows)
    d_col = header.index("d_cov")
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in md[2:]]
    assert [c[d_col] for c in cells] == ["+0.0", "+2.5", "-1.0", "+0.0", "+2.5", "-1.0"]


def test_failed_run_is_a_row_not_a_crash(tmp_path):
    spec = bk.sweep_specs({}, [], [0], "powerplant", 1, "single", 600)[0]
    rows = bk.run_sweep([spec], str(tmp_path), jobs=1, runner=lambda s: {"start": "", "end": "", "status": "exit 1"})
    assert rows[0]["status"] == "exit 1" and rows[0]["coverage_pct"] is None
    rows = bk.run_sweep([spec], str(tmp_path), jobs=1, runner=lambda s: {"start": "", "end": "", "status": "ok"})
    assert rows[0]["status"] == "no metrics.json"
    with pytest.raises(ConfigError):
        bk.run_sweep([spec], str(tmp_path), jobs=0, runner=lambda s: {})
    assert "| - |" in bk.markdown_table(rows)
    assert os.path.isdir(tmp_path)


def test_tour_stats_hand_built_path():
    import math

    import numpy as np

    # start, viewpoint A at (3,0,0), roadmap corner (3,4,0), viewpoint B at (0,4,2) facing back, viewpoint C
    # at (0,4.5,2) with B's ISEs plus one
    w = np.array([[0, 0, 0], [3, 0, 0], [3, 4, 0], [0, 4, 2], [0, 4.5, 2]], float)
    keys = np.array([-1, 10, -1, 11, 12])
    yaw = np.array([0.0, 0.0, 0.0, math.pi, -math.pi / 2])
    none = np.zeros((0, 3), np.int32)
    ise_b = np.array([[1, 1, 1], [1, 1, 2]])
    ises = [none, np.array([[0, 0, 0]]), none, ise_b, np.vstack([ise_b, [[5, 5, 5]]])]
    rows, s = bk.tour_stats(w, keys, yaw, ises, [-1, 0, -1, 1, 1])
    assert [r["row"] for r in rows] == [1, 3, 4]
    assert rows[0]["hop_m"] == pytest.approx(3.0) and rows[0]["dyaw_deg"] == pytest.approx(0.0)
    hop_b = 4.0 + math.sqrt(9 + 4)
    assert rows[1]["hop_m"] == pytest.approx(hop_b) and rows[1]["straight_m"] == pytest.approx(math.sqrt(9 + 16 + 4))
    assert rows[1]["dz_m"] == pytest.approx(2.0) and rows[1]["dyaw_deg"] == pytest.approx(180.0)
    assert rows[1]["shared"] == 0 and rows[2]["shared"] == 2 and rows[2]["jaccard"] == pytest.approx(2 / 3)
    assert rows[2]["dyaw_deg"] == pytest.approx(90.0)
    assert [r["novel"] for r in rows] == [1, 2, 1] and s["n_ises_planned"] == 4 and s["novel_under_5"] == 2
    assert s["n_viewpoints"] == 3 and s["hops_under_2m"] == 1 and s["overlap_over_half"] == 1
    assert s["same_cluster_hops"] == 1 and s["dyaw_over_90"] == 1 and s["dz_over_1m"] == 1
    # horizontal chords A->B (-3, 4) then B->C (0, 0.5): cos = 4*0.5 / (5*0.5) > 0, no reversal
    assert s["reversals"] == 0 and s["turn_pairs"] == 1
    empty_rows, empty = bk.tour_stats(w[:1], keys[:1], yaw[:1], ises[:1])
    assert empty_rows == [] and empty["n_viewpoints"] == 0
