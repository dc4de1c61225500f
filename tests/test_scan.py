"""``fleetscan scan`` and ``fleetscan eval`` end to end on a generated scene, and their bad inputs."""

from __future__ import annotations

import json
import math

import pytest
import trimesh

from fleetscan.deploy.cli import main


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    box = trimesh.creation.box(extents=(3.0, 2.0, 2.0))
    box.apply_translation((0.0, 0.0, 1.0))
    path = tmp_path_factory.mktemp("scan") / "box.ply"
    box.export(path)
    return str(path)


def _ring(radius_m, z_m, n):
    poses = []
    for i in range(n):
        a = 2 * math.pi * i / n
        poses.append({"p": [radius_m * math.cos(a), radius_m * math.sin(a), z_m], "yaw": a + math.pi})
    return poses


def test_scan_writes_mesh_and_metrics_and_eval_agrees(scene_path, tmp_path, capsys):
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps(_ring(4.0, 1.0, 24) + _ring(4.0, 2.5, 24)))
    out = tmp_path / "out"
    assert main(["scan", "--scene", scene_path, "--poses", str(poses), "--voxel", "0.1", "--range", "0.5", "6",
                 "--noise", "off", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("coverage_pct", "err_mean_cm", "err_std_cm", "rmse_cm", "frames", "voxel_m", "wall_s", "timing_s"):
        assert key in m
    assert m["frames"] == 48 and m["voxel_m"] == 0.1
    # noise off, seen all around from 3-4 m: the box's visible sides are covered, errors a fraction of a voxel
    assert m["coverage_pct"] > 90.0
    assert m["rmse_cm"] < 5.0
    capsys.readouterr()
    assert main(["eval", "--scene", scene_path, "--mesh", str(out / "mesh.ply"), "--voxel", "0.1"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert abs(ev["coverage_pct"] - m["coverage_pct"]) < 1e-6


def test_scan_bad_inputs_are_clear_errors(scene_path, tmp_path, capsys):
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    assert main(["scan", "--scene", scene_path, "--poses", str(empty), "--out", str(tmp_path / "o")]) == 2
    assert "non-empty" in capsys.readouterr().err
    nan = tmp_path / "nan.json"
    nan.write_text('[{"p": [0, 0, NaN], "yaw": 0}]')
    assert main(["scan", "--scene", scene_path, "--poses", str(nan), "--out", str(tmp_path / "o")]) == 2
    assert "finite" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.ply"
    corrupt.write_bytes(b"ply\nformat garbage\n\x00\x01")
    assert main(["scan", "--scene", str(corrupt), "--out", str(tmp_path / "o")]) == 2
    assert "corrupt.ply" in capsys.readouterr().err
    assert main(["scan", "--scene", scene_path, "--range", "5", "1", "--out", str(tmp_path / "o")]) == 2
    assert "range" in capsys.readouterr().err
