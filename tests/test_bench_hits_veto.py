"""benchmarks/bench_hits_veto.py: the flying-pixel veto's voxels against the true mesh."""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib
import sys

import numpy as np
import pytest
import trimesh

from fleetscan.agent.mapping.occupancy import MotionRule
from fleetscan.common.errors import ConfigError

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_hits_veto.py"
_spec = importlib.util.spec_from_file_location("bench_hits_veto", _PATH)
bhv = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = bhv
_spec.loader.exec_module(bhv)


def test_veto_table_of_a_hand_built_map():
    voxel = 0.3
    shape = (10, 10, 10)
    tsdf = np.full(shape, 0.9, np.float32)   # seen free all the way everywhere
    weight = np.ones(shape, np.float32)
    hits = np.zeros(shape, np.uint8)
    wall = trimesh.creation.box(extents=(0.1, 3.0, 3.0))
    wall.apply_translation((1.5, 1.5, 1.5))  # a thin wall at x = 1.5 m: voxel i = 5 contains it
    hits[5, 5, 5] = 255                      # a return-saturated voxel on the wall
    hits[5, 4, 5] = 40                       # on the wall, fewer returns
    hits[0, 0, 0] = 3                        # flying pixels, 1.3 m off the wall
    tsdf[5, 6, 5] = 0.1                      # returns where phi is small: not vetoed
    hits[5, 6, 5] = 255
    rule = MotionRule(0.01, 0.26, 2, 0.94 * 0.9, 255)
    t = bhv.veto_table(tsdf, weight, hits, (0.0, 0.0, 0.0), voxel, rule, np.asarray(wall.vertices),
                       np.asarray(wall.faces))
    assert t["n_vetoed"] == 3
    rows = {r["min_returns"]: r for r in t["rows"]}
    assert rows[2] == {"min_returns": 2, "n": 3, "on_surface": 2, "more_than_1m_off": 1}
    assert rows[32]["n"] == 2 and rows[32]["on_surface"] == 2
    assert rows[255] == {"min_returns": 255, "n": 1, "on_surface": 1, "more_than_1m_off": 0}
    with pytest.raises(ConfigError):
        bhv.veto_table(tsdf, weight, hits, (0.0, 0.0, 0.0), voxel, MotionRule(0.01, 0.26, 0), wall.vertices,
                       wall.faces)
    assert math.isfinite(rule.hits_max_phi_m)


def test_the_benchmark_runs_a_small_mission(box_mesh_path, tmp_path):
    mesh_path = box_mesh_path
    out = tmp_path / "veto"
    assert bhv.main(["--scene", str(mesh_path), "--profile", "cb", "--at", "20", "--out", str(out)]) == 0
    rep = json.loads((out / "hits_veto.json").read_text())
    assert rep["t_s"] >= 20 and rep["rule"]["min_hits"] == 2
    counts = [r["n"] for r in rep["rows"]]
    assert counts == sorted(counts, reverse=True) and counts[0] == rep["n_vetoed"]
    assert all(r["on_surface"] + r["more_than_1m_off"] <= r["n"] for r in rep["rows"])
    with pytest.raises(ConfigError):
        bhv.main(["--scene", str(mesh_path), "--profile", "cb", "--at", "0", "--out", str(out)])
