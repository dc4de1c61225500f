"""benchmarks/bench_coverage_ceiling.py: oracle scan of a generated box scene, and its building blocks."""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib
import sys

import numpy as np
import pytest
import trimesh

from fleetscan.common.config import CameraConfig
from fleetscan.common.geometry import camera_pose

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_coverage_ceiling.py"
_spec = importlib.util.spec_from_file_location("bench_coverage_ceiling", _PATH)
bcc = importlib.util.module_from_spec(_spec)
# dataclasses resolve their module through sys.modules while the class body runs
sys.modules[_spec.name] = bcc
_spec.loader.exec_module(bcc)


@pytest.fixture(scope="module")
def box_path(tmp_path_factory):
    box = trimesh.creation.box(extents=(6.0, 4.0, 3.0))
    box.apply_translation((0.0, 0.0, 1.5))
    path = tmp_path_factory.mktemp("ceiling") / "box.ply"
    box.export(path)
    return str(path)


def test_box_scene_oracle_coverage_is_high(box_path, tmp_path):
    out = tmp_path / "out"
    rc = bcc.main(["--scene", box_path, "--profile", "powerplant", "--spacing-m", "1.5", "--out", str(out)])
    assert rc == 0
    rep = json.loads((out / "ceiling.json").read_text())
    # every face but the bottom is kept; a box seen frontally from 3-4.7 m is reconstructed nearly whole
    assert rep["gt"]["kept_pct"] > 75.0
    assert rep["oracle"]["n_frames"] > 20
    assert rep["coverage_pct"] > 90.0
    assert rep["coverage_noise_off_pct"] > 90.0
    # the breakdown accounts for exactly the uncovered area, in every table
    gap = rep["gap"]
    assert abs(gap["coverage_pct"] - rep["coverage_pct"]) < 1e-6
    for table in ("by_class", "by_height", "by_cause", "by_best_view", "by_n_frames_seen"):
        assert sum(v["uncovered_m2"] for v in gap[table].values()) == pytest.approx(gap["uncovered_m2"])
        assert sum(v["kept_m2"] for v in gap[table].values()) == pytest.approx(gap["kept_m2"])
    # the roof (24 m^2) and the four walls (60 m^2) are kept, nothing faces down
    assert gap["by_class"]["up_facing"]["kept_m2"] == pytest.approx(24.0, rel=0.05)
    assert gap["by_class"]["walls"]["kept_m2"] == pytest.approx(60.0, rel=0.05)
    assert gap["by_class"]["down_facing"]["kept_m2"] == 0.0
    # stricter pruning keeps a subset
    audit = rep["audit"]
    for name, v in audit.items():
        if isinstance(v, dict):
            assert v["kept_pct"] <= audit["current"]["kept_pct"] + 1e-9, name
    poses = json.loads((out / "poses.json").read_text())
    assert len(poses) == rep["oracle"]["n_frames"] and set(poses[0]) == {"p", "yaw", "pitch"}
    assert (out / "mesh.ply").stat().st_size > 0


def test_observe_points_hand_built():
    cam = CameraConfig(hfov_deg=90.0, vfov_deg=60.0, focal_px=20.0, min_range_m=0.5, max_range_m=8.0)
    intr = cam.intrinsics
    # camera at the origin looking along +x at a wall x = 4 (normal -x): every pixel reads z = 4
    T = camera_pose((0.0, 0.0, 0.0), 0.0)
    depth = np.full((intr.height_px, intr.width_px), 4.0, dtype=np.float32)
    pts = np.array([[4.0, 0.0, 0.0],    # on the wall, seen head-on
                    [4.0, 1.0, 1.0],    # on the wall, off-axis
                    [4.0, 0.0, 0.0],    # same place, normal away from the camera (back of a thin wall)
                    [6.0, 0.0, 0.0],    # behind the wall: occluded
                    [-4.0, 0.0, 0.0],   # behind the camera
                    [4.0, 9.0, 0.0]])   # outside the horizontal FOV
    nrm = np.array([[-1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]])
    n_seen = np.zeros(len(pts), np.int32)
    best = np.full(len(pts), -1.0, np.float32)
    dmin = np.full(len(pts), np.inf, np.float32)
    bcc.observe_points(pts, nrm, depth, T, intr, cam.min_range_m, cam.max_range_m, 0.1, n_seen, best, dmin)
    assert n_seen.tolist() == [1, 1, 0, 0, 0, 0]
    assert best[0] == pytest.approx(1.0)
    assert best[1] == pytest.approx(4.0 / math.sqrt(18.0), rel=1e-5)
    assert dmin[1] == pytest.approx(math.sqrt(18.0), rel=1e-5)


def test_directions_clamp_elevation_and_face_the_normal():
    nrm = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -0.6, 0.8]])
    d = bcc._directions(nrm, np.zeros(3), -math.radians(25.0), math.radians(25.0))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.allclose(d[0], [1.0, 0.0, 0.0])
    # a roof is viewed from the top of the band, a slope along its own azimuth
    assert d[1, 2] == pytest.approx(math.sin(math.radians(25.0)))
    assert d[2, 2] == pytest.approx(math.sin(math.radians(25.0)))
    assert d[2, 1] < 0 and abs(d[2, 0]) < 1e-12


def test_dedup_and_thinning():
    pos = np.array([[0.0, 0, 0], [0.1, 0.1, 0], [0.1, 0.1, 0], [2.0, 0, 0]])
    yaw = np.array([0.0, 0.05, math.pi, 0.0])
    assert bcc.dedup_poses(pos, yaw, 0.6, math.radians(15.0)).tolist() == [0, 2, 3]
    rng = np.random.default_rng(0)
    pts = rng.uniform(0.0, 2.0, size=(500, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (500, 1))
    nrm[:250] = [1.0, 0.0, 0.0]
    idx = bcc.thin_points(pts, nrm, 1.0, rng)
    # at most one point per cube and normal class: 8 cubes x 2 classes
    assert 2 <= len(idx) <= 16 and len(set(idx.tolist())) == len(idx)
    with pytest.raises(bcc.ConfigError):
        bcc.thin_points(pts, nrm, 0.0, rng)


def test_surface_classes():
    nrm = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [0.8, 0, 0.6], [0.8, 0, -0.6]])
    assert bcc.surface_class(nrm).tolist() == [0, 1, 2, 3, 3]
