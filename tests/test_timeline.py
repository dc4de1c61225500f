"""Coverage over time of an in-process mission."""

from __future__ import annotations

import json

import pytest

from fleetscan.common.errors import ConfigError
from fleetscan.deploy.timeline import CoverageTimeline


def test_timeline_samples_on_schedule(tmp_path, small_scene):
    from fleetscan.deploy.run import run_inproc
    from fleetscan.sims.mission_config import build_mission_config

    cfg = build_mission_config(small_scene, None, {"fleet": ("uav",), "arch": "single", "max_sim_time_s": 60.0})
    m = run_inproc(cfg, small_scene, str(tmp_path), progress=False, coverage_every_s=20.0)
    rows = m["coverage_timeline"]
    expected = [t for t in (20.0, 40.0, 60.0) if t <= m["completion_time_s"] + 1e-9]
    assert [r["t_s"] for r in rows] == pytest.approx(expected)
    assert all(0.0 <= r["coverage_pct"] <= 100.0 for r in rows)
    assert json.loads((tmp_path / "metrics.json").read_text())["coverage_timeline"] == rows
    # the samples' wall time is measurement: reported, and left out of the mission's real-time factor
    assert 0.0 < m["coverage_sampling_wall_s"] < m["wall_time_s"]
    assert m["real_time_factor"] == pytest.approx(
        m["completion_time_s"] / (m["wall_time_s"] - m["coverage_sampling_wall_s"]))


def test_a_sample_of_the_final_map_equals_the_final_evaluation(tmp_path, small_scene):
    from fleetscan.deploy.run import evaluate_outputs
    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config

    cfg = build_mission_config(small_scene, None, {"fleet": ("uav",), "arch": "single", "max_sim_time_s": 40.0})
    tl = CoverageTimeline(cfg, small_scene, 1000.0)
    mission = InprocMission(cfg, small_scene, progress=tl.wrap(None))
    tl.mission = mission
    starts = {s.robot_id: s.body.position_W.copy() for s in mission.robots}
    result = mission.run()
    assert tl.rows == []                                   # nothing due before 1000 s
    row = tl.sample(result.completion_time_s, {"path_m": 1.0})
    ev, _ = evaluate_outputs(cfg, small_scene, result.final_map, result.trajectories, starts, str(tmp_path))
    assert row["coverage_pct"] == pytest.approx(ev["coverage_pct"], abs=1e-9)
    assert row["coverage_pct"] > 0
    # the timeline's ground truth, handed to the final evaluation, gives the same evaluation
    ev_reused, _ = evaluate_outputs(cfg, small_scene, result.final_map, result.trajectories, starts,
                                    str(tmp_path), ground_truth=tl.ground_truth())
    assert ev_reused == ev


@pytest.mark.slow
def test_sampling_does_not_change_a_distributed_mission(small_scene):
    """A sample fuses the robots' open patches without closing them (closing early moved every later
    patch boundary: the main job's coverage changed from 85.9 to 88.2 % with --coverage-every 300)."""
    import numpy as np

    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config

    runs = []
    for every in (None, 7.0):
        cfg = build_mission_config(small_scene, None, {"fleet": ("uav", "uav"), "arch": "distributed",
                                                       "max_sim_time_s": 90.0, "tsdf": {"voxel_m": 0.4}})
        tl = CoverageTimeline(cfg, small_scene, every) if every else None
        mission = InprocMission(cfg, small_scene, progress=tl.wrap(None) if tl else None)
        if tl:
            tl.mission = mission
        runs.append((mission.run(), tl))
    (a, _), (b, tl) = runs
    assert len(tl.rows) >= 10
    for rid in a.trajectories:
        np.testing.assert_array_equal(a.trajectories[rid], b.trajectories[rid])
    np.testing.assert_array_equal(a.final_map.weight, b.final_map.weight)


def test_timeline_rejects_a_bad_period(small_scene):
    with pytest.raises(ConfigError):
        CoverageTimeline(None, small_scene, 0.0)
