"""``fleetscan bench paper``: the paper's tables as data, aggregation, writers, resumability, CLI, one tiny run.

Oracles: the paper's own arithmetic (its Table III time gains and Table V
gains follow from its Table III times and lengths), hand-built metrics dicts
with known means / standard deviations, and a one-trial arena suite with a
10 s time cap run through the real worker pool.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import importlib.util
import json
import math
import os
import sys

import numpy as np
import pytest

from fleetscan.common.errors import ConfigError
from fleetscan.deploy import bench, bench_paper as bp


def _rows() -> dict[str, bp.PaperRow]:
    return {r.row_id: r for r in bp.paper_rows()}


# ---------------------------------------------------------------------------
# the paper's values


def test_paper_time_notation():
    assert bp.paper_time_s("33'10\"") == 1990.0
    assert bp.paper_time_s("36'") == 2160.0
    assert bp.paper_time_s("32") == 1920.0
    assert bp.paper_time_s("2'53\"") == 173.0
    assert bp.format_min_s(1990.0) == "33'10\""
    assert bp.format_min_s(-65.0, signed=True) == "-1'05\""
    assert bp.format_min_s(float("nan")) == "—"


def test_table_cells_spot_checks():
    rows = _rows()
    pp3c = rows["III-powerplant-3uav-central"].paper
    assert pp3c == {"path_length_m": 790, "completion_time_s": 620, "time_gain_pct": 68.8, "coverage_pct": 91.0,
                    "err_mean_cm": -0.26, "err_std_cm": 7.54, "rmse_cm": 7.55}
    assert rows["III-powerplant-5uav-distrib"].paper["coverage_pct"] == 95.6
    assert rows["III-powerplant-1uav-perfect"].paper["completion_time_s"] == 1920
    assert rows["III-powerplant-1uav-noisy"].noise and not rows["III-powerplant-1uav-perfect"].noise
    assert rows["III-sol-5uav-central"].paper["path_length_m"] == 574.2
    assert rows["III-sol-3uav-nnb"].paper["err_mean_cm"] == -0.80
    assert rows["III-cb-1uav-perfect"].paper["completion_time_s"] == 1520
    assert not rows["III-cb-1uav-other"].runnable
    assert rows["IV-powerplant-tc0.3-ic0.03"].paper == {"path_length_m": 780}
    assert rows["IV-sol-tc0.17-ic0.15"].paper == {"path_length_m": 550}
    assert rows["IV-sol-tc0.35-ic0.01"].lambda_tc == 0.35 and rows["IV-sol-tc0.35-ic0.01"].lambda_ic == 0.01
    p4 = rows["VII-parking-4ugv-central"]
    assert (p4.paper["data_gb"], p4.paper["bandwidth_mbps"], p4.paper["coverage_pct"]) == (13.271, 188.74, 73.0)
    assert p4.drift and p4.n_robots == 4 and p4.arch == "centralized"
    assert rows["VII-arena-2ugv-distrib"].paper["time_gain_pct"] == 9.25
    assert rows["VII-arena-1ugv"].paper["completion_time_s"] == 173
    # no distributed SoL in the paper
    assert not any(r.scene == "sol" and r.arch == "distributed" for r in rows.values())
    assert sum(r.table == "IV" for r in rows.values()) == 10


def test_row_structure():
    rows = bp.paper_rows()
    ids = [r.row_id for r in rows]
    assert len(ids) == len(set(ids))
    by_id = _rows()
    for r in rows:
        if r.reference is not None:
            ref = by_id[r.reference]
            assert ref.scene == r.scene and ref.n_robots == 1 and ref.noise
        if r.table == "VII":
            assert r.drift
        # caps leave room: at least twice the paper's completion time
        if r.runnable and "completion_time_s" in r.paper:
            assert r.max_sim_time_s >= 2 * r.paper["completion_time_s"]
    for c in bp.table_v_cells():
        assert by_id[c.nnb_row].planner == "nnb" and by_id[c.tsga_row].planner == "tsga"
        assert by_id[c.nnb_row].n_robots == by_id[c.tsga_row].n_robots == c.n_robots


def test_paper_gains_follow_from_its_tables():
    """The embedded Table III gains and Table V gains are the paper's arithmetic on its Table III cells."""
    by_id = _rows()
    for r in by_id.values():
        g = r.paper.get("time_gain_pct")
        if g is None or r.row_id == "VII-arena-2ugv-central":  # the paper's one inconsistent cell (noted)
            continue
        t, t_ref = r.paper["completion_time_s"], by_id[r.reference].paper["completion_time_s"]
        assert 100 * (1 - t / t_ref) == pytest.approx(g, abs=0.1), r.row_id
    for c in bp.table_v_cells():
        nnb, tsga = by_id[c.nnb_row].paper, by_id[c.tsga_row].paper
        assert 100 * (1 - tsga["path_length_m"] / nnb["path_length_m"]) == \
            pytest.approx(c.paper["path_length_gain_pct"], abs=0.05)
        assert 100 * (1 - tsga["completion_time_s"] / nnb["completion_time_s"]) == \
            pytest.approx(c.paper["completion_time_gain_pct"], abs=0.05)


def test_quick_set_is_paper_rows_reduced():
    quick = bp.quick_rows()
    base = _rows()
    assert {r.row_id for r in quick} == {k + bp.QUICK_SUFFIX for k in bp.QUICK_OVERRIDES}
    for q in quick:
        b = base[q.row_id[: -len(bp.QUICK_SUFFIX)]]
        assert q.paper == b.paper and (q.scene, q.n_robots, q.arch, q.planner) == (b.scene, b.n_robots, b.arch,
                                                                                    b.planner)
        assert q.max_sim_time_s < b.max_sim_time_s
        assert q.reference is None or q.reference.endswith(bp.QUICK_SUFFIX)
    assert {(q.n_robots, q.arch) for q in quick if q.scene == "arena"} == {(1, "single"), (2, "centralized"),
                                                                          (2, "distributed")}


# ---------------------------------------------------------------------------
# aggregation


def _m(path, time_s, cov, finished=True, data=1e9, err=(0.1, 2.0, 2.1), bw=10.0, wall=5.0, tdir=None):
    return {"path_length_m": {"total": path, "per_robot": {"1": path}}, "completion_time_s": time_s,
            "coverage_pct": cov, "err_mean_cm": err[0], "err_std_cm": err[1], "rmse_cm": err[2],
            "data_exchanged_bytes": data, "bandwidth_mbps": bw, "wall_time_s": wall, "finished": finished,
            "_trial_dir": tdir}


def _row(**kw) -> bp.PaperRow:
    base = dict(row_id="X-test-3", table="III", scene="arena", column="Central.", n_robots=3, arch="centralized",
                reference="X-test-1", paper={"path_length_m": 100.0, "completion_time_s": 600.0})
    base.update(kw)
    return bp.PaperRow(**base)


def test_aggregate_mean_std_gain_and_counts():
    row = _row()
    row = _row(paper={"path_length_m": 100.0, "completion_time_s": 600.0, "coverage_pct": 90.0})
    # the capped trial (cap 700 s) first reached the paper's 90 % at 700 s
    capped_tl = [{"t_s": 350.0, "coverage_pct": 60.0, "path_m": 60.0}, {"t_s": 700.0, "coverage_pct": 94.0,
                                                                          "path_m": 120.0}]
    trials = [_m(100.0, 500.0, 90.0), _m(110.0, 600.0, 92.0),
              _m(120.0, 700.0, 94.0, finished=False) | {"timeline": capped_tl}]
    ref = [_m(200.0, 1800.0, 90.0), _m(200.0, 2200.0, 90.0)]  # mean 2000 s
    res = bp.aggregate_row(row, trials, ref, n_failed=1, n_expected=4)
    assert res.stats["path_length_m"].mean == pytest.approx(110.0)
    assert res.stats["path_length_m"].std == pytest.approx(10.0)  # ddof = 1
    assert res.stats["completion_time_s"].mean == pytest.approx(600.0)
    assert res.stats["completion_time_s"].std == pytest.approx(100.0)
    # gains 75, 70, 65 %
    assert res.stats["time_gain_pct"].mean == pytest.approx(70.0)
    assert res.stats["time_gain_pct"].std == pytest.approx(5.0)
    # a capped trial that never reached the paper's coverage has no time to compare: no gain
    never = _m(120.0, 700.0, 80.0, finished=False) | {"timeline": capped_tl[:1]}
    res2 = bp.aggregate_row(row, trials[:2] + [never], ref)
    assert res2.stats["time_gain_pct"].n == 2 and res2.stats["time_gain_pct"].mean == pytest.approx(72.5)
    assert res.stats["data_gb"].mean == pytest.approx(1.0)
    assert res.stats["coverage_pct"].n == 3
    assert (res.n_trials, res.n_finished, res.n_capped, res.n_failed, res.n_expected) == (3, 2, 1, 1, 4)


def test_time_and_path_to_the_papers_coverage_from_the_timeline():
    row = _row(paper={"path_length_m": 100.0, "completion_time_s": 600.0, "coverage_pct": 90.0})
    tl = [{"t_s": 300.0, "coverage_pct": 50.0, "path_m": 140.0}, {"t_s": 600.0, "coverage_pct": 89.9, "path_m": 290.0},
          {"t_s": 900.0, "coverage_pct": 90.0, "path_m": 430.0}, {"t_s": 1200.0, "coverage_pct": 95.0, "path_m": 570.0}]
    never = [{"t_s": 300.0, "coverage_pct": 80.0, "path_m": 140.0}]
    trials = [_m(570.0, 1200.0, 95.0, finished=False) | {"timeline": tl},
              _m(600.0, 1200.0, 85.0, finished=False) | {"timeline": never}]
    res = bp.aggregate_row(row, trials)
    st = res.stats["time_to_paper_coverage_s"]
    assert (st.mean, st.n) == (900.0, 1)  # the first sample at or above 90 %; the other trial never got there
    assert res.stats["path_to_paper_coverage_m"].mean == 430.0
    # compared with the paper's completion time and path length
    assert bp.paper_value(row.paper, "time_to_paper_coverage_s") == 600.0
    assert bp.paper_value(row.paper, "path_to_paper_coverage_m") == 100.0
    assert "Δ +5'00\"" in bp.format_cell("time_to_paper_coverage_s", st, 600.0, n_trials=2)
    none = bp.aggregate_row(row, [trials[1]])
    assert bp.format_cell("time_to_paper_coverage_s", none.stats["time_to_paper_coverage_s"], 600.0,
                          n_trials=1).startswith("not reached")
    assert all(math.isnan(x) for x in bp.to_paper_coverage(tl, None))  # a cell without the paper's coverage


def test_aggregate_edge_cases():
    one = bp.aggregate_row(_row(reference=None), [_m(100.0, 500.0, 90.0, data=None, err=(None, None, None))])
    assert one.stats["path_length_m"].mean == 100.0 and math.isnan(one.stats["path_length_m"].std)
    assert one.stats["time_gain_pct"].n == 0 and one.stats["data_gb"].n == 0 and one.stats["rmse_cm"].n == 0
    none = bp.aggregate_row(_row(), [], [])
    assert none.n_trials == 0 and none.stats["coverage_pct"].n == 0
    assert bp.gains_pct([1.0], [0.0]) == []


def test_table_v_gains():
    cell = bp.table_v_cells()[0]
    nnb = [_m(1000.0, 700.0, 90.0), _m(1100.0, 640.0, 90.0)]  # means 1050 m, 670 s
    tsga = [_m(840.0, 603.0, 90.0), _m(787.5, 636.5, 90.0)]
    st = bp.aggregate_table_v(cell, nnb, tsga)
    assert st["path_length_gain_pct"].mean == pytest.approx(100 * (1 - 813.75 / 1050))
    assert st["completion_time_gain_pct"].mean == pytest.approx(100 * (1 - 619.75 / 670))
    assert st["path_length_gain_pct"].std == pytest.approx(np.std([20.0, 25.0], ddof=1))
    # capped trials are compared where they reached the common coverage level, not at their caps
    tl = lambda t, p: {"timeline": [{"t_s": t / 2, "coverage_pct": 50.0, "path_m": p / 2},  # noqa: E731
                                    {"t_s": t, "coverage_pct": 90.5, "path_m": p}]}
    nnb_c = [_m(2000.0, 2040.0, 95.0, finished=False) | tl(1200.0, 1000.0)]
    tsga_c = [_m(2000.0, 1860.0, 92.0, finished=False) | tl(900.0, 800.0)]
    st = bp.aggregate_table_v(cell, nnb_c, tsga_c, coverage_pct=90.0)
    assert st["completion_time_gain_pct"].mean == pytest.approx(25.0)  # 900 vs 1200 s, not 1860 vs 2040
    assert st["path_length_gain_pct"].mean == pytest.approx(20.0)


def test_table_v_compares_coverage_at_the_shorter_cap():
    """NNB's cap is the longer (a multiple of its paper time): at the caps NNB is ahead, at one time behind."""
    cell = bp.table_v_cells()[0]

    def trial(cap, cov_at_cap, samples):
        return _m(2000.0, cap, cov_at_cap, finished=False) | {
            "timeline": [{"t_s": t, "coverage_pct": c, "path_m": t} for t, c in samples]}
    nnb = [trial(2040.0, 88.0, [(1000.0, 40.0), (2000.0, 80.0), (2040.0, 88.0)]),
           trial(2040.0, 86.0, [(1000.0, 40.0), (2000.0, 76.0), (2040.0, 86.0)])]
    tsga = [trial(1860.0, 85.0, [(930.0, 50.0), (1860.0, 85.0)])]
    # NNB at 1860 s: 40 + 0.86 (80 - 40) = 74.4 and 40 + 0.86 (76 - 40) = 70.96; mean 72.68
    assert bp.coverage_at_s(nnb[0], 1860.0) == pytest.approx(74.4)
    assert bp.coverage_at_s(nnb[0], 500.0) == pytest.approx(20.0)       # 0 % at t = 0
    assert bp.coverage_at_s(nnb[0], 5000.0) == 88.0                      # its final coverage after its end
    st = bp.aggregate_table_v(cell, nnb, tsga)
    assert st["coverage_diff_pts"].mean == pytest.approx(85.0 - 72.68) and st["coverage_diff_pts"].n == 1
    # finished trials keep their final coverage: with every trial finished, the final coverages compare
    done = [_m(800.0, 600.0, 92.0), _m(820.0, 640.0, 94.0)]
    assert bp.aggregate_table_v(cell, [_m(1000.0, 700.0, 90.0)], done)["coverage_diff_pts"].mean == \
        pytest.approx(3.0)
    # a capped trial without a timeline has no coverage before its end
    assert math.isnan(bp.coverage_at_s(_m(1.0, 100.0, 50.0, finished=False), 50.0))


# ---------------------------------------------------------------------------
# writers


def _synthetic_results():
    rows = [r for r in bp.paper_rows() if r.scene == "powerplant" and r.table == "III"]
    by_id = {r.row_id: r for r in rows}
    results = {}
    ref = [_m(785.0, 1990.0, 90.0), _m(795.0, 2010.0, 91.0)]
    for rid in ("III-powerplant-1uav-noisy", "III-powerplant-3uav-central", "III-powerplant-3uav-nnb"):
        results[rid] = bp.aggregate_row(by_id[rid], ref if rid.endswith("noisy") else
                                        [_m(800.0, 600.0, 92.0), _m(820.0, 640.0, 93.0)], ref, 0, 2)
    nnb = [_m(1040.0, 670.0, 90.0)]
    cell = bp.table_v_cells()[0]
    v = {cell.cell_id: (cell, bp.aggregate_table_v(cell, nnb, [_m(800.0, 600.0, 92.0), _m(820.0, 640.0, 93.0)]))}
    return rows, results, v


def test_markdown_layout_and_missing_cells():
    rows, results, v = _synthetic_results()
    md = bp.render_markdown(rows, results, v, ["- header line"])
    assert "## Table III" in md and "## Table V" in md and "- header line" in md
    # path length of 3 UAVs centralized: mean 810 ± 14.1 (paper 790) Δ +20
    assert "810.0 ± 14.1 (790.0) Δ +20.0" in md
    # completion time 620 s = 10'20" exactly the paper's
    assert "10'20\" ± 28 s (10'20\") Δ +0'00\"" in md
    assert "not run (781.0)" in md  # the distributed column was not run
    assert bp.format_cell("rmse_cm", bp.Stat(float("nan"), float("nan"), 0), 7.5, n_trials=2) == "n/a (7.50)"
    assert bp.format_cell("coverage_pct", bp.Stat(91.0, float("nan"), 1), None, n_trials=1) == "91.00 (—)"
    assert "2 / 0 / 0 of 2" in md
    header = next(line for line in md.splitlines() if line.startswith("| Metric"))
    assert header.count("|") == 1 + 1 + 8  # metric column + the 8 Powerplant columns of Table III


def test_csv_records(tmp_path):
    rows, results, v = _synthetic_results()
    path = tmp_path / "results.csv"
    bp.write_results_csv(str(path), results, v)
    recs = list(csv.DictReader(path.open()))
    assert len(recs) == 3 * len(bp.METRICS) + len(bp.GAIN_METRICS)
    rec = next(r for r in recs if r["row_id"] == "III-powerplant-3uav-central" and r["metric"] == "path_length_m")
    assert float(rec["mean"]) == 810.0 and float(rec["paper"]) == 790.0 and float(rec["delta"]) == 20.0
    gain = next(r for r in recs if r["table"] == "V" and r["metric"] == "path_length_gain_pct")
    assert float(gain["mean"]) == pytest.approx(100 * (1 - 810.0 / 1040.0))
    assert float(gain["paper"]) == 23.9


# ---------------------------------------------------------------------------
# planning, resumability, workers


def _tiny_row(**kw) -> bp.PaperRow:
    base = dict(row_id="T-arena-1", table="VII", scene="arena", column="—", n_robots=1, arch="single",
                max_sim_time_s=10.0, paper={"coverage_pct": 85.6})
    base.update(kw)
    return bp.PaperRow(**base)


def _fake_done(run_dir: str, config_hash: str) -> None:
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "metrics.json"), "w") as fh:
        json.dump(_m(10.0, 20.0, 50.0), fh)
    with open(os.path.join(run_dir, "bench_trial.json"), "w") as fh:
        json.dump({"config_hash": config_hash}, fh)


def test_resume_skips_matching_and_reruns_mismatching(tmp_path):
    out = str(tmp_path)
    rows = [_tiny_row()]
    plan = bp.plan_suite(rows, 2, out)
    assert [(t.row_id, t.trial) for t in plan.tasks] == [("T-arena-1", 0), ("T-arena-1", 1)]
    h0, h1 = plan.hashes["T-arena-1"]
    assert h0 != h1  # the seed is part of a trial's identity
    _fake_done(bp.trial_dir(out, "T-arena-1", 0), h0)
    _fake_done(bp.trial_dir(out, "T-arena-1", 1), "stale-hash")
    plan = bp.plan_suite(rows, 2, out)
    assert plan.skipped == 1 and [t.trial for t in plan.tasks] == [1]
    assert [t.trial for t in bp.plan_suite(rows, 2, out, force=True).tasks] == [0, 1]
    # a changed mission (another time cap) is another hash: everything reruns
    assert len(bp.plan_suite([_tiny_row(max_sim_time_s=30.0)], 2, out).tasks) == 2
    # aggregation reads only the hash-matching trial
    results, _ = bp.collect_results(out, plan)
    assert results["T-arena-1"].n_trials == 1


def test_identical_missions_share_runs(tmp_path):
    rows = [r for r in bp.paper_rows() if r.row_id in ("III-powerplant-1uav-perfect", "IV-powerplant-tc0.3-ic0.03",
                                                        "IV-powerplant-tc0.35-ic0.01")]
    plan = bp.plan_suite(rows, 1, str(tmp_path))
    assert plan.run_of["IV-powerplant-tc0.3-ic0.03"] == "III-powerplant-1uav-perfect"
    assert plan.run_of["IV-powerplant-tc0.35-ic0.01"] == "IV-powerplant-tc0.35-ic0.01"
    assert len(plan.tasks) == 2


def test_worker_hash_mismatch_is_a_failed_trial(tmp_path):
    plan = bp.plan_suite([_tiny_row()], 1, str(tmp_path))
    task = dataclasses.replace(plan.tasks[0], config_hash="0" * 20)
    out = bp.run_trial(task)
    assert out["status"] == "failed" and "config hash" in out["error"]
    assert os.path.isfile(os.path.join(task.run_dir, "error.txt"))
    assert not bp.trial_done(task.run_dir, task.config_hash)


def test_worker_env_shares_the_cores_out():
    import os

    cores = len(os.sched_getaffinity(0))
    assert bp.worker_env(1)["NUMBA_NUM_THREADS"] == str(cores)
    assert bp.worker_env(cores)["NUMBA_NUM_THREADS"] == "1"
    assert bp.worker_env(10 * cores)["NUMBA_NUM_THREADS"] == "1"
    assert bp.worker_env(1)["OPENBLAS_NUM_THREADS"] == "1"


def test_worker_count_bounds():
    assert bp.worker_count(8, 3, 100.0, None) == 3
    assert bp.worker_count(8, 20, 1000.0, 2500.0) == 2  # 0.8 * 2500 // 1000
    assert bp.worker_count(8, 20, 5000.0, 1000.0) == 1
    assert bp.worker_count(1, 20, 1.0, 1e6) == 1


def test_memory_estimate_grows_with_team_and_resolution():
    from fleetscan.sims.scenes import get_scene

    scene = get_scene("arena")
    one = bp.mission_config_for(_tiny_row(), scene, 0)
    two = bp.mission_config_for(_tiny_row(n_robots=2, arch="distributed"), scene, 0)
    fine = bp.mission_config_for(_tiny_row(voxel_m=0.05), scene, 0)
    m1, m2, mf = (bp.estimate_trial_memory_mb(c, scene) for c in (one, two, fine))
    assert bp.BASE_WORKER_MB < m1 < m2 and m1 < mf
    # a frame period off the default step builds (frames must fall on steps: MissionConfig refuses 0.2 s at 0.5)
    fast = bp.mission_config_for(_tiny_row(frame_period_s=0.2), scene, 0)
    assert (fast.uav.frame_period_s, fast.ugv.frame_period_s, fast.dt_s) == (1.0, 0.2, 0.2)


# ---------------------------------------------------------------------------
# command line


def test_scene_override_parsing(tmp_path):
    mesh = tmp_path / "pp.ply"
    mesh.write_text("ply")
    known = {"powerplant", "sol"}
    assert bp.parse_scene_overrides([f"powerplant={mesh}"], known) == {"powerplant": str(mesh)}
    for bad in ([f"powerplant:{mesh}"], [f"={mesh}"], ["powerplant="], [f"plant={mesh}"],
                ["powerplant=/no/such/file.ply"], [f"powerplant={mesh}", f"powerplant={mesh}"]):
        with pytest.raises(ConfigError):
            bp.parse_scene_overrides(bad, known)


def test_substituted_mesh_keeps_the_table_column_parameters(tmp_path):
    import trimesh

    mesh = tmp_path / "room_obstacle.ply"
    trimesh.creation.box(extents=(2.0, 1.0, 1.0),
                         transform=trimesh.transformations.translation_matrix((0.0, 0.0, 0.5))).export(mesh)
    paths = bp.parse_scene_overrides([f"arena={mesh}"], {"arena"})
    plan = bp.plan_suite([_tiny_row()], 1, str(tmp_path / "out"), scene_paths=paths)
    (task,) = plan.tasks
    assert task.scene_path == str(mesh) and task.scene_key == "arena"
    scene = bp.load_scene("arena", str(mesh))
    assert scene.profile.name == "arena" and scene.profile.voxel_m == 0.1
    builtin = bp.plan_suite([_tiny_row()], 1, str(tmp_path / "out"))
    assert builtin.hashes["T-arena-1"] != plan.hashes["T-arena-1"]  # another scene, another identity


def test_only_selection():
    rows = bp.paper_rows()
    vii = bp.select_rows(rows, ["VII"])
    assert {r.table for r in vii} == {"VII"} and len(vii) == 8
    one = bp.select_rows(rows, ["VII-parking-4ugv-central"])
    assert [r.row_id for r in one] == ["VII-parking-1ugv", "VII-parking-4ugv-central"]  # + its reference
    v = {r.row_id for r in bp.select_rows(rows, ["V"])}
    assert {"III-powerplant-3uav-nnb", "III-sol-5uav-central", "III-sol-1uav-noisy"} <= v
    assert all("distrib" not in rid for rid in v)
    assert len(bp.select_rows(rows, ["IV-sol-*"])) == 5
    with pytest.raises(ConfigError, match="XI"):
        bp.select_rows(rows, ["XI"])


def test_sensitivity_rows_run_only_when_asked_and_set_w_th():
    rows = bp.paper_rows()
    assert all(r.table != bp.SENSITIVITY_TABLE for r in bp.select_rows(rows, None))
    s_rows = bp.select_rows(rows, [bp.SENSITIVITY_TABLE])
    # each row changes one knob: W_th, or the depth-frame period at Table II's W_th
    assert {r.w_th for r in s_rows if r.frame_period_s is None} == set(bp.SENSITIVITY_W_TH)
    assert {r.frame_period_s for r in s_rows if r.w_th is None} == set(bp.SENSITIVITY_FRAME_PERIODS_S)
    assert all((r.w_th is None) != (r.frame_period_s is None) for r in s_rows)
    by_id = {r.row_id: r for r in rows}
    for r in s_rows:
        knob = "tsdf" if r.w_th is not None else "uav"
        stem = r.row_id.rsplit("-wth", 1)[0] if r.w_th is not None else r.row_id.rsplit("-", 1)[0]
        twin = by_id[stem.replace("S-", "III-", 1)]
        # the same mission as its Table III column but for the knob, and the paper's values of that column
        assert r.paper == twin.paper and r.max_sim_time_s == twin.max_sim_time_s and r.n_robots == twin.n_robots
        over = bp.row_overrides(r, "uav", 3)
        assert over[knob] == ({"w_th": r.w_th} if knob == "tsdf" else {"frame_period_s": r.frame_period_s})
        # the simulator step follows a frame period that is not a multiple of the default 0.5 s
        assert over.get("dt_s") == (0.2 if r.frame_period_s == 0.2 else None)
        assert bp.row_overrides(twin, "uav", 3) == {k: v for k, v in over.items() if k not in (knob, "dt_s")}
        if r.n_robots > 1:  # gains against the single UAV with the same change, which the selection brings along
            ref = by_id[r.reference]
            assert (ref.w_th, ref.frame_period_s) == (r.w_th, r.frame_period_s) and ref.n_robots == 1
            assert ref in s_rows
    assert "S-powerplant-1uav-noisy-2hz" in by_id and by_id["S-powerplant-1uav-noisy-2hz"].frame_period_s == 0.5
    # at 5 Hz every noisy Powerplant column of Table III, the teams' gains against the 5 Hz single UAV
    five = {r.row_id.removeprefix("S-").removesuffix("-5hz") for r in s_rows if r.frame_period_s == 0.2}
    assert five == {r.row_id.removeprefix("III-") for r in rows
                    if r.table == "III" and r.scene == "powerplant" and r.noise and r.runnable}
    assert {by_id[f"S-{c}-5hz"].reference for c in five if "1uav" not in c} == {"S-powerplant-1uav-noisy-5hz"}
    with pytest.raises(ConfigError, match="w_th"):
        dataclasses.replace(s_rows[0], w_th=0.0)
    with pytest.raises(ConfigError, match="frame_period_s"):
        dataclasses.replace(s_rows[0], frame_period_s=0.0)
    # a glob reaches them only when it names them
    assert all(r.table != bp.SENSITIVITY_TABLE for r in bp.select_rows(rows, ["*powerplant-3uav*"]))
    assert {r.row_id for r in bp.select_rows(rows, ["S-*3uav*wth0.1"])} == {
        "S-powerplant-3uav-central-wth0.1", "S-powerplant-1uav-noisy-wth0.1"}


def test_cli_errors_and_list(tmp_path, capsys):
    with pytest.raises(ConfigError):
        bp.paper_main(["--only", "XI", "--out", str(tmp_path)])
    with pytest.raises(ConfigError):
        bp.paper_main(["--scene", "powerplant", "--out", str(tmp_path)])
    with pytest.raises(ConfigError):
        bp.paper_main(["--scheduler", "tcp://x:8786", "--out", str(tmp_path)])
    with pytest.raises(ConfigError):
        bp.paper_main(["--jobs", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        bp.paper_main(["--engine", "ray", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):  # --out is required
        bp.paper_main([])
    assert bench.bench_main(["paper", "--quick", "--list", "--out", str(tmp_path)]) == 0
    listed = capsys.readouterr().out
    assert "VII-arena-2ugv-distrib-quick" in listed and "III-powerplant-1uav-noisy-quick" in listed


@pytest.mark.skipif(importlib.util.find_spec("dask") is not None, reason="dask is installed")
def test_dask_engine_without_dask_is_a_config_error():
    with pytest.raises(ConfigError, match="paper-cluster"):
        bp.run_tasks_dask([], None, 1, lambda o: None)


# ---------------------------------------------------------------------------
# one real mission through the pool


@pytest.mark.slow
def test_tiny_suite_end_to_end(tmp_path):
    out = str(tmp_path / "suite")
    rows = [_tiny_row()]
    summary = bp.run_suite(rows, out, n_trials=1, jobs=1)
    assert (summary["ran"], summary["failed"], summary["skipped"]) == (1, 0, 0), summary["errors"]
    tdir = bp.trial_dir(out, "T-arena-1", 0)
    for name in ("metrics.json", "paths.png", "mesh.ply", "timeline.json", "bench_trial.json"):
        assert os.path.isfile(os.path.join(tdir, name)), name
    metrics = json.load(open(os.path.join(tdir, "metrics.json")))
    assert metrics["config"]["max_sim_time_s"] == 10.0 and metrics["config"]["drift"]["enabled"] is False
    meta = json.load(open(os.path.join(tdir, "bench_trial.json")))
    assert meta["seed"] == 0 and len(meta["code_fingerprint"]) == 12 and meta["peak_rss_mb"] > 0
    timeline = json.load(open(os.path.join(tdir, "timeline.json")))
    assert [e["t_s"] for e in timeline] == [10.0] and 0.0 <= timeline[0]["coverage_pct"] <= 100.0
    recs = list(csv.DictReader(open(os.path.join(out, "results.csv"))))
    cov = next(r for r in recs if r["metric"] == "coverage_pct")
    assert float(cov["mean"]) == pytest.approx(metrics["coverage_pct"]) and cov["n"] == "1"
    md = open(os.path.join(out, "results.md")).read()
    assert "(85.60)" in md and ("1 / 0 / 0 of 1" in md or "0 / 1 / 0 of 1" in md)
    assert os.path.isfile(os.path.join(out, "figures", "paths_T-arena-1.png"))
    assert os.path.isfile(os.path.join(out, "plots", "timeline.png"))
    again = bp.run_suite(rows, out, n_trials=1, jobs=1)
    assert (again["ran"], again["skipped"]) == (0, 1)


def _pool_parent_script(pid_file: str) -> str:
    return f"""
import multiprocessing as mp, os, time
from concurrent.futures import ProcessPoolExecutor
from fleetscan.deploy.bench_paper import _die_with_parent

def work(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(600)

if __name__ == "__main__":
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_die_with_parent) as pool:
        pool.submit(work, {pid_file!r}).result()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
def test_local_pool_workers_do_not_outlive_a_killed_bench(tmp_path):
    import signal
    import subprocess
    import time

    pid_file = tmp_path / "worker.pid"
    script = tmp_path / "parent.py"
    script.write_text(_pool_parent_script(str(pid_file)))
    parent = subprocess.Popen([sys.executable, str(script)])
    try:
        deadline = time.monotonic() + 60.0
        while not (pid_file.exists() and pid_file.read_text()):
            assert time.monotonic() < deadline, "the worker never started"
            assert parent.poll() is None, "the parent died early"
            time.sleep(0.05)
        worker = int(pid_file.read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30.0
        while os.path.exists(f"/proc/{worker}") and open(f"/proc/{worker}/stat").read().split()[2] != "Z":
            assert time.monotonic() < deadline, "the worker outlived the killed bench"
            time.sleep(0.05)
    finally:
        if parent.poll() is None:
            parent.kill()


def test_table_v_says_not_reached_when_a_trial_never_reached_the_common_level():
    rows, results, _ = _synthetic_results()
    cell = bp.table_v_cells()[0]
    tl = lambda t, p, c: {"timeline": [{"t_s": t, "coverage_pct": c, "path_m": p}]}  # noqa: E731
    nnb = [_m(2000.0, 2040.0, 92.6, finished=False) | tl(2040.0, 2000.0, 92.6)]
    tsga = [_m(1900.0, 1860.0, 89.0, finished=False) | tl(1860.0, 1900.0, 89.0)]  # stopped below 90 %
    v = {cell.cell_id: (cell, bp.aggregate_table_v(cell, nnb, tsga, coverage_pct=90.0))}
    md = bp.render_markdown(rows, results, v, [])
    table_v = md[md.index("## Table V"):]
    assert "not reached (23.90)" in table_v and "not run" not in table_v.split("\n\n")[1]


def test_trial_values_carry_the_simulator_audits():
    from fleetscan.deploy.bench_paper import trial_values

    m = {"path_length_m": {"total": 10.0}, "gt_clearance": {"min_distance_m": 0.8},
         "robot_separation": {"min_distance_m": 2.4, "contact_s": 1.5}}
    v = trial_values(m)
    assert (v["mesh_clearance_m"], v["robot_separation_m"], v["robot_contact_s"]) == (0.8, 2.4, 1.5)
    v = trial_values({"path_length_m": 3.0, "robot_separation": None})      # a Zenoh run: not measured
    assert math.isnan(v["robot_separation_m"]) and math.isnan(v["robot_contact_s"])


def test_a_trial_stored_before_a_neutral_key_existed_is_kept(tmp_path):
    """A stored trial whose config lacks a key of NEUTRAL_ADDED_KEYS (added later, at the value that
    reproduces the old behaviour) is the same mission, if its stored hash is its config's on today's scene:
    kept (nothing written); another config value, or another scene, reruns."""
    from fleetscan.common.config import as_dict

    out = str(tmp_path)
    rows = [_tiny_row()]
    plan = bp.plan_suite(rows, 3, out)
    hs = plan.hashes["T-arena-1"]
    scene = bp.load_scene("arena", None)
    fp = bp.scene_fingerprint(scene)
    for k in range(3):
        d = bp.trial_dir(out, "T-arena-1", k)
        cfg = json.loads(json.dumps(as_dict(bp.mission_config_for(rows[0], scene, k)), default=str))
        for (section, key), neutral in bp.NEUTRAL_ADDED_KEYS.items():
            assert cfg[section][key] == neutral  # the listed value is today's default
            del cfg[section][key]
        if k == 1:
            cfg["planner"]["lambda_tc"] += 0.01  # a real difference
        # the hash the older code gave it: its config on its scene (trial 2: another scene)
        _fake_done(d, bp._config_dict_hash(cfg, fp if k != 2 else "another-scene"))
        m = _m(10.0, 20.0, 50.0)
        m["config"] = cfg
        with open(os.path.join(d, "metrics.json"), "w") as fh:
            json.dump(m, fh)
    before = {k: open(os.path.join(bp.trial_dir(out, "T-arena-1", k), "bench_trial.json")).read() for k in range(3)}
    plan = bp.plan_suite(rows, 3, out)
    assert plan.skipped == 1 and [t.trial for t in plan.tasks] == [1, 2]
    assert not bp.trial_done(bp.trial_dir(out, "T-arena-1", 0), hs[0])  # not by its hash: nothing re-stamped
    assert before == {k: open(os.path.join(bp.trial_dir(out, "T-arena-1", k), "bench_trial.json")).read()
                      for k in range(3)}
    results, _ = bp.collect_results(out, plan)
    assert results["T-arena-1"].n_trials == 1


def test_same_mission_config_fills_only_absent_neutral_keys():
    section, key = next(iter(bp.NEUTRAL_ADDED_KEYS))
    # today's config holds every neutral key; a stored one lacks the first of them
    expected = {"seed": 3}
    for (sec, k), value in bp.NEUTRAL_ADDED_KEYS.items():
        expected.setdefault(sec, {"x": 1})[k] = value

    def stored(**changes):
        cfg = copy.deepcopy(expected)
        del cfg[section][key]
        for path, value in changes.items():
            sec, _, k = path.partition("__")
            if value is None:
                del cfg[sec][k]
            else:
                cfg[sec][k] = value
        return cfg

    assert bp.same_mission_config(stored(), expected)
    # nothing to fill (the hashes then differ for another reason), the key present with another value,
    # another key missing, another seed: not the same mission
    assert not bp.same_mission_config(copy.deepcopy(expected), expected)
    assert not bp.same_mission_config(stored(**{f"{section}__{key}": "other"}), expected)
    assert not bp.same_mission_config(stored(**{f"{section}__x": None}), expected)
    assert not bp.same_mission_config({**stored(), "seed": 4}, expected)
    assert not bp.same_mission_config({"seed": 3}, expected)
