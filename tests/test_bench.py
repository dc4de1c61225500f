"""Smoke tests of ``fleetscan bench``: the registry, argument errors, and one tiny perception run.

The perception run uses its own scene (a 4 x 3 x 3 m box written to a temporary
PLY file, with the Powerplant parameters), a 40 px focal length (an ~75 x 43 px
image) and a 0.5 m orbit spacing, so that it finishes in seconds.  It checks
the JSON keys and that every figure is finite and positive; no timing is
asserted.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
import trimesh

from fleetscan.common.errors import ConfigError
from fleetscan.deploy import bench

TIMING_KEYS = ("render_ms_per_frame", "ise_ms", "directions_ms", "clearance_ms", "viewpoints_ms", "merge_ms",
               "ise_plus_viewpoints_ms")
PER_VOXEL_KEYS = ("tsdf_ms_per_frame", "open3d_ms_per_frame", "tsdf_speed_vs_open3d")
SIZE_KEYS = ("n_ises", "n_viewpoints", "bytes_per_voxel", "map_bytes_at_0p1m", "codec_ratio")


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def box_scene_path(tmp_path_factory):
    mesh_path = tmp_path_factory.mktemp("scene") / "box.ply"
    box = trimesh.creation.box(extents=(4.0, 3.0, 3.0),
                               transform=trimesh.transformations.translation_matrix((0.0, 0.0, 1.5)))
    box.export(mesh_path)
    return mesh_path


def _tiny_argv(scene_path, out, voxels: str) -> list[str]:
    return ["perception", "--scene", str(scene_path), "--profile", "powerplant", "--voxels", voxels,
            "--frames", "4", "--orbit-spacing", "0.5", "--focal-px", "40", "--json", str(out)]


@pytest.fixture(scope="module")
def perception_result(box_scene_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "perception.json"
    assert bench.bench_main(_tiny_argv(box_scene_path, out, "0.3,0.6")) == 0
    return json.loads(out.read_text())


def test_perception_json_keys_and_figures(perception_result):
    res = perception_result
    for key in TIMING_KEYS + SIZE_KEYS:
        assert _positive(res[key]), (key, res[key])
    for key in PER_VOXEL_KEYS:
        assert set(res[key]) == {"0.3", "0.6"}, (key, res[key])
    assert all(_positive(v) for v in res["tsdf_ms_per_frame"].values())
    if res["open3d"]["ran"]:
        assert all(_positive(v) for v in res["open3d_ms_per_frame"].values())
        assert all(_positive(v) for v in res["tsdf_speed_vs_open3d"].values())
    else:
        assert res["open3d"]["skipped_reason"]
        assert all(v is None for v in res["open3d_ms_per_frame"].values())
    stage_sum = sum(res[k] for k in ("ise_ms", "directions_ms", "clearance_ms", "viewpoints_ms", "merge_ms"))
    assert res["ise_plus_viewpoints_ms"] == pytest.approx(stage_sum)
    assert res["n_viewpoints"] <= res["n_viewpoints_generated"] <= res["n_ises_with_direction"] <= res["n_ises"]
    m = res["machine"]
    assert m["cpu_count"] >= 1 and len(m["load_average_1_5_15"]) == 3


def test_perception_parameters_are_the_effective_ones(perception_result):
    p = perception_result["parameters"]
    assert p["frames"] == 4 and p["voxels_m"] == [0.3, 0.6]
    assert p["tsdf"]["voxel_m"] == 0.3  # Powerplant, Table II
    assert p["camera"]["focal_px"] == 40.0
    assert (p["camera"]["min_range_m"], p["camera"]["max_range_m"]) == (1.6, 8.0)
    assert p["noise"]["enabled"] is True
    # the timing frames are distinct orbit poses that see a surface
    idx = p["frame_orbit_indices"]
    assert len(set(idx)) == 4 and all(0 <= i < p["orbit_poses"] for i in idx)
    # dense layout: float32 phi + float32 weight + uint8 surface returns; the 0.1 m figure is that times
    # the 0.1 m grid
    assert perception_result["bytes_per_voxel"] == 9.0
    assert perception_result["map_bytes_at_0p1m"] == 9 * int(np.prod(perception_result["map_shape_at_0p1m"]))


def test_open3d_skipped_is_reported_not_fatal(box_scene_path, tmp_path, capsys):
    out = tmp_path / "p.json"
    assert bench.bench_main(_tiny_argv(box_scene_path, out, "0.6") + ["--no-open3d"]) == 0
    res = json.loads(out.read_text())
    assert res["open3d"] == {"ran": False, "skipped_reason": "disabled with --no-open3d", "blocks_allocated": {}}
    assert res["open3d_ms_per_frame"] == {"0.6": None} and res["tsdf_speed_vs_open3d"] == {"0.6": None}
    assert _positive(res["tsdf_ms_per_frame"]["0.6"])
    assert "Open3D skipped" in capsys.readouterr().out


def test_open3d_import_failure_gives_a_reason(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    reason = bench.open3d_unavailable_reason()
    assert reason is not None and "open3d not importable" in reason and "libusb" in reason


def test_parse_voxels():
    assert bench.parse_voxels("0.3,0.1") == [0.3, 0.1]
    assert bench.parse_voxels(" 0.2 ") == [0.2]
    for bad in ("", "a,0.1", "0.3,-1", "0.3,nan", "0.3,0.3"):
        with pytest.raises(ConfigError):
            bench.parse_voxels(bad)


def test_registry_usage_and_unknown(capsys):
    assert "perception" in bench.BENCHMARKS
    assert bench.bench_main([]) == 0
    assert "perception" in capsys.readouterr().out
    assert bench.bench_main(["no-such-bench"]) == 2
    assert "unknown benchmark" in capsys.readouterr().err


def test_bad_frame_count_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="--frames"):
        bench.run_perception(None, voxels=[0.3], n_frames=1, orbit_spacing_m=1.0, focal_px=None, seed=0,
                             repeats=1)
