"""What ISEs wait for: agent/perception/ise.py ``unknown_neighbour_weights`` and benchmarks/bench_ise_frontier.py."""

from __future__ import annotations

import importlib.util
import json
import pathlib
import sys

import numpy as np
import pytest

from fleetscan.agent.perception.ise import OFFSETS_6, extract_ises, unknown_neighbour_weights
from fleetscan.common.errors import ConfigError, InputDataError

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ise_frontier.py"
_spec = importlib.util.spec_from_file_location("bench_ise_frontier", _PATH)
bif = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = bif
_spec.loader.exec_module(bif)

W_TH = 0.3


def _wall_map():
    """A 6^3 map: a known wall at x = 1 (occupied), known free space x = 2 in front of it, and
    beyond it at x = 3 a layer observed below W_th (0.2) except one never-observed voxel (0.0)."""
    shape = (6, 6, 6)
    tsdf = np.full(shape, 0.9, np.float32)
    weight = np.full(shape, 1.0, np.float32)
    tsdf[1] = -0.1
    weight[3] = 0.2
    weight[3, 2, 2] = 0.0
    return tsdf, weight


def test_unknown_neighbour_weights_of_a_hand_built_map():
    tsdf, weight = _wall_map()
    idx = np.array([[2, 2, 2], [2, 4, 4], [0, 0, 0]])
    w = unknown_neighbour_weights(weight, W_TH, idx)
    assert w.shape == (3, 6)
    plus_x = int(np.flatnonzero((OFFSETS_6 == [1, 0, 0]).all(axis=1))[0])
    # (2, 2, 2): only its +x neighbour is unknown, never observed
    assert np.isnan(np.delete(w[0], plus_x)).all() and w[0, plus_x] == 0.0
    # (2, 4, 4): its +x neighbour was observed below W_th
    assert np.isclose(w[1, plus_x], 0.2) and np.isnan(np.delete(w[1], plus_x)).all()
    # a corner voxel: neighbours outside the grid are known (empty), the inside ones are known here
    assert np.isnan(w[2]).all()


def test_unknown_neighbour_weights_bad_input():
    tsdf, weight = _wall_map()
    with pytest.raises(ConfigError):
        unknown_neighbour_weights(weight, 0.0, np.zeros((1, 3), int))
    with pytest.raises(InputDataError):
        unknown_neighbour_weights(weight, W_TH, np.array([[6, 0, 0]]))
    bad = weight.copy()
    bad[3, 3, 3] = np.nan
    with pytest.raises(InputDataError):
        unknown_neighbour_weights(bad, W_TH, np.array([[2, 3, 3]]))


def test_classify_counts_the_two_kinds_of_ise():
    tsdf, weight = _wall_map()
    ises = extract_ises(tsdf, weight, W_TH)
    # the free layer x = 2 in front of the wall, every voxel with the layer x = 3 unknown beside it
    assert len(ises) == 36 and (ises[:, 0] == 2).all()
    c = bif.classify(weight, W_TH, 0.01, ises)
    assert c == {"n": 36, "unobserved": 1, "below_w_th": 35, "hist": [1, 0, 0, 0, 35, 0, 0]}
    assert bif.classify(weight, W_TH, 0.01, np.zeros((0, 3), int))["n"] == 0
    with pytest.raises(ConfigError):
        bif.classify(weight, W_TH, 0.3, ises)


def test_the_benchmark_runs_a_small_mission(box_mesh_path, tmp_path):
    mesh_path = box_mesh_path
    out = tmp_path / "isef"
    rc = bif.main(["--scene", str(mesh_path), "--profile", "cb", "--max-sim-time", "40", "--set", "tsdf.voxel_m=0.4",
                   "--set", "noise.enabled=false", "--out", str(out)])
    assert rc == 0
    rep = json.loads((out / "ise_frontier.json").read_text())
    assert rep["n_replans"] == len(rep["records"]) >= 1
    assert rep["totals"]["all"]["n"] > 0
    for rec in rep["records"]:
        for key in ("all", "targets"):
            c = rec[key]
            # condition (b): every ISE has an unknown neighbour inside the grid, so it is of one kind or the other
            assert c["unobserved"] + c["below_w_th"] == c["n"] == sum(c["hist"])
        assert rec["targets"]["n"] <= rec["all"]["n"]
    with pytest.raises(ConfigError):
        bif.main(["--set", "tsdf.voxel_m", "--out", str(out)])
