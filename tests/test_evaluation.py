"""Ground-truth evaluation: distance kernel, visibility pruning, coverage and accuracy metrics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetscan.common.config import EvalConfig
from fleetscan.common.errors import ConfigError, InputDataError, SceneError
from fleetscan.sims import evaluation as ev

E_MAX = ev.default_e_max(0.3)  # 0.2598 m, Table II Powerplant
UAV = ev.ViewerModel("uav", collision_radius_m=0.5, max_range_m=6.0, vfov_deg=60.0)
CFG = EvalConfig(gt_density_per_m2=60.0, seed=3)
VOL_LO, VOL_HI = (-6.0, -6.0, 0.0), (6.0, 6.0, 10.0)
START = ((-5.5, -5.5, 1.0), (-5.0, -5.0, 1.0))


def box(lo, hi) -> trimesh.Trimesh:
    return trimesh.creation.box(bounds=np.array([lo, hi], dtype=float))


def arrays(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def grid_plane(half: float, n: int, z: float = 0.0) -> trimesh.Trimesh:
    """Upward square [-half, half]^2 at height z, n x n quads."""
    xs = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(xs, xs, indexing="ij")
    v = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)])
    idx = np.arange(v.shape[0]).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(v, f)


def gt_of(structure, *, viewer=UAV, add_ground=True, start=START, cfg=CFG) -> ev.GroundTruth:
    return ev.build_ground_truth(structure, VOL_LO, VOL_HI, 0.0, start, cfg, viewer=viewer, add_ground=add_ground)


def box_sdf(points: np.ndarray, lo, hi) -> np.ndarray:
    """Analytic signed distance to an axis-aligned box (negative inside)."""
    c = (np.asarray(lo) + np.asarray(hi)) / 2
    h = (np.asarray(hi) - np.asarray(lo)) / 2
    q = np.abs(points - c) - h
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


# ---------------------------------------------------------------------------
# distance kernel


def test_distance_matches_trimesh_proximity():
    rng = np.random.default_rng(7)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    mesh.vertices += rng.normal(scale=0.05, size=mesh.vertices.shape)
    pts = rng.uniform(-1.6, 1.6, size=(3000, 3))
    cap = 0.4
    v, f = arrays(mesh)
    dist, closest, face = ev.point_mesh_distance(pts, v, f, cap)
    _, d_ref, _ = trimesh.proximity.closest_point(mesh, pts)
    clear = np.abs(d_ref - cap) > 1e-9
    within = d_ref <= cap
    assert np.all(np.isfinite(dist[clear]) == within[clear])
    assert within.sum() > 500 and (~within).sum() > 500
    assert np.abs(dist[within] - d_ref[within]).max() < 1e-6
    # the closest point lies on the reported face, at the reported distance
    np.testing.assert_allclose(np.linalg.norm(closest[within] - pts[within], axis=1), dist[within], atol=1e-12)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face[within]], closest[within])
    assert bary.min() > -1e-9 and bary.max() < 1 + 1e-9
    assert np.all(face[~within & clear] == -1) and np.all(np.isnan(closest[~within & clear]))


def test_distance_is_independent_of_hash_cell():
    rng = np.random.default_rng(1)
    v, f = arrays(trimesh.creation.icosphere(subdivisions=3, radius=2.0))
    pts = rng.uniform(-2.5, 2.5, size=(4000, 3))
    ref = ev.query_triangle_hash(ev.build_triangle_hash(v, f, 0.5), pts)[0]
    for cell in (0.11, 0.3, 2.0):
        got = ev.query_triangle_hash(ev.build_triangle_hash(v, f, 0.5, cell_m=cell), pts)[0]
        np.testing.assert_array_equal(got, ref)


def _segment_distance(p, a, b):
    d = b - a
    L2 = d @ d
    t = 0.0 if L2 == 0 else min(1.0, max(0.0, (p - a) @ d / L2))
    return np.linalg.norm(a + t * d - p)


coord = st.floats(-2.0, 2.0, allow_nan=False, width=64)
vec3 = st.tuples(coord, coord, coord)


@settings(max_examples=60, deadline=None)
@given(a=vec3, b=vec3, c=vec3, p=vec3, degenerate=st.sampled_from(["none", "collinear", "point"]))
def test_point_triangle_distance_is_minimal(a, b, c, p, degenerate):
    a, b, c, p = (np.array(x) for x in (a, b, c, p))
    if degenerate == "collinear":
        c = a + 0.37 * (b - a)
    elif degenerate == "point":
        b = c = a.copy()
    v = np.array([a, b, c])
    dist, closest, face = ev.point_mesh_distance(p[None], v, np.array([[0, 1, 2]]), 100.0)
    assert face[0] == 0
    # no point of the triangle is closer than the reported one
    rng = np.random.default_rng(0)
    uv = rng.random((400, 2))
    uv[uv.sum(1) > 1] = 1 - uv[uv.sum(1) > 1]
    samples = a + uv[:, :1] * (b - a) + uv[:, 1:] * (c - a)
    edges = min(_segment_distance(p, a, b), _segment_distance(p, b, c), _segment_distance(p, c, a))
    assert dist[0] <= np.linalg.norm(samples - p, axis=1).min() + 1e-9
    assert dist[0] <= edges + 1e-9
    if degenerate != "none":
        assert dist[0] == pytest.approx(edges, abs=1e-9)
    assert np.linalg.norm(closest[0] - p) == pytest.approx(dist[0], abs=1e-9)


def test_signed_distance_matches_box_sdf_near_edges_and_corners():
    lo, hi = (-1.0, -2.0, 0.5), (1.5, 1.0, 2.0)
    v, f = arrays(box(lo, hi))
    rng = np.random.default_rng(5)
    # concentrate points around the corners and edges, where a face-normal sign fails
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pts = np.vstack([corners[rng.integers(0, 8, 3000)] + rng.uniform(-0.4, 0.4, (3000, 3)),
                     rng.uniform(np.subtract(lo, 0.4), np.add(hi, 0.4), (2000, 3))])
    signed, _, _ = ev.point_mesh_distance(pts, v, f, 0.5, normals=ev.pseudo_normals(v, f))
    ref = box_sdf(pts, lo, hi)
    near = np.abs(ref) < 0.5 - 1e-9
    np.testing.assert_allclose(signed[near], ref[near], atol=1e-9)
    assert np.all(np.isinf(signed[np.abs(ref) > 0.5 + 1e-9]))


def test_hash_rejects_bad_cap_and_points():
    v, f = arrays(box((0, 0, 0), (1, 1, 1)))
    with pytest.raises(ConfigError):
        ev.build_triangle_hash(v, f, 0.0)
    with pytest.raises(ConfigError):
        ev.build_triangle_hash(v, f, math.inf)
    th = ev.build_triangle_hash(v, f, 0.5)
    with pytest.raises(InputDataError):
        ev.query_triangle_hash(th, np.array([[0.0, np.nan, 0.0]]))
    # far points do not overflow the cell arithmetic
    d, _, face, _ = ev.query_triangle_hash(th, np.array([[1e300, -1e300, 5.0]]))
    assert np.isinf(d[0]) and face[0] == -1


# ---------------------------------------------------------------------------
# sampling


def test_sampling_is_seeded_area_uniform_and_on_the_mesh():
    v, f = arrays(box((0, 0, 0), (4, 1, 1)))  # faces of 4, 4, 4, 4, 1, 1 m^2
    p1, n1, fid, a = ev.sample_surface(v, f, 200.0, np.random.default_rng(11))
    p2, *_ = ev.sample_surface(v, f, 200.0, np.random.default_rng(11))
    np.testing.assert_array_equal(p1, p2)
    assert len(p1) == math.ceil(18 * 200) and a == pytest.approx(18 / len(p1))
    assert np.abs(box_sdf(p1, (0, 0, 0), (4, 1, 1))).max() < 1e-12
    end_caps = np.abs(n1[:, 0]) > 0.5  # the two 1 m^2 faces: 2 / 18 of the area
    assert end_caps.mean() == pytest.approx(2 / 18, abs=0.015)


# ---------------------------------------------------------------------------
# visibility pruning


def test_box_on_ground_prunes_its_bottom_only():
    gt = gt_of(box((-1.5, -1.5, 0.0), (1.5, 1.5, 3.0)))
    n = gt.normals_W
    bottom = n[:, 2] < -0.9
    assert bottom.sum() > 100
    assert not gt.kept[bottom].any()
    assert gt.kept[~bottom].all()
    assert gt.kept_share == pytest.approx(5 / 6, abs=0.03)


def test_ugv_does_not_see_the_roof_of_a_tall_box():
    ugv = ev.ViewerModel("ugv", collision_radius_m=0.4, max_range_m=6.0, vfov_deg=60.0, mount_height_m=0.5)
    gt = gt_of(box((-1.5, -1.5, 0.0), (1.5, 1.5, 3.0)), viewer=ugv, start=((-5.5, -5.5, 0.0), (-5.0, -5.0, 0.0)))
    n, p = gt.normals_W, gt.points_W
    side = np.abs(n[:, 2]) < 0.1
    assert not gt.kept[n[:, 2] > 0.9].any()  # roof 2.5 m above the camera, 1.5 m in: outside the FOV
    assert not gt.kept[n[:, 2] < -0.9].any()
    # a camera at 0.5 m sees the walls up to about 0.5 + d tan(30 deg) at distance d <= 6 m
    low = side & (p[:, 2] < 2.0)
    assert gt.kept[low].all()


def test_box_inside_closed_box_is_pruned():
    outer = box((-3.0, -3.0, 2.0), (3.0, 3.0, 8.0))
    inner = box((-0.5, -0.5, 4.5), (0.5, 0.5, 5.5))
    structure = trimesh.util.concatenate([outer, inner])
    gt = gt_of(structure)
    is_inner = np.all(np.abs(gt.points_W[:, :2]) < 0.5 + 1e-9, axis=1) & (np.abs(gt.points_W[:, 2] - 5.0) <= 0.5 + 1e-9)
    assert is_inner.sum() > 200
    assert not gt.kept[is_inner].any()
    assert gt.kept[~is_inner].all()


def test_touching_boxes_prune_their_contact_faces():
    a = box((-2.0, -1.0, 2.0), (0.0, 1.0, 4.0))
    b = box((0.0, -1.0, 2.0), (2.0, 1.0, 4.0))
    gt = gt_of(trimesh.util.concatenate([a, b]))
    contact = np.abs(gt.points_W[:, 0]) < 1e-9
    assert contact.sum() > 200
    assert not gt.kept[contact].any()
    assert gt.kept[~contact].all()


def test_start_area_errors():
    solid = box((-1.0, -1.0, 3.0), (1.0, 1.0, 5.0))
    with pytest.raises(SceneError, match="start area"):
        # the robots would start inside a solid: every voxel near the start is in collision
        gt_of(solid, start=((0.0, 0.0, 4.0), (0.0, 0.0, 4.0)), viewer=ev.ViewerModel("uav", 1.0, 6.0))
    hollow = box((-5.0, -5.0, 1.0), (5.0, 5.0, 9.0))
    with pytest.raises(SceneError, match="no GT point is visible"):
        # the start area is inside a closed box whose faces all look outwards
        gt_of(hollow, start=((0.0, 0.0, 5.0), (0.0, 0.0, 5.0)), cfg=EvalConfig(gt_density_per_m2=5.0))
    with pytest.raises(ConfigError):
        ev.ViewerModel("boat", 1.0, 5.0)
    with pytest.raises(ConfigError):
        ev.ViewerModel("ugv", 1.0, 5.0, mount_height_m=0.0)


# ---------------------------------------------------------------------------
# metrics


@pytest.fixture(scope="module")
def floating_box():
    lo, hi = np.array([-1.5, -1.0, 3.0]), np.array([1.5, 1.0, 5.0])
    return lo, hi, gt_of(box(lo, hi))


def test_mesh_against_itself(floating_box):
    lo, hi, gt = floating_box
    assert gt.kept.all()
    res = ev.evaluate(gt, box(lo, hi), E_MAX, CFG)
    assert res.coverage_pct == 100.0
    assert abs(res.err_mean_cm) < 1e-9 and res.rmse_cm < 1e-9 and res.err_std_cm < 1e-9
    assert res.outlier_pct == 0.0 and res.n_recon_ground == 0
    assert res.n_gt_kept == res.n_gt_points and res.n_recon_points == res.n_recon_inliers


@pytest.mark.parametrize("shift_over_emax", [0.5, 2.0])
def test_inflated_and_deflated_box(floating_box, shift_over_emax):
    lo, hi, gt = floating_box
    s = shift_over_emax * E_MAX
    grown = ev.evaluate(gt, box(lo - s, hi + s), E_MAX, CFG)
    # every GT point is exactly s from the inflated box
    assert grown.coverage_pct == (100.0 if s < E_MAX else 0.0)
    # inflated samples are s from the GT over the faces, up to s sqrt(3) over the edge strips
    assert 100 * s <= grown.err_mean_cm <= 1.1 * 100 * s
    assert 100 * s <= grown.rmse_cm <= 1.1 * 100 * s
    # only the corner regions, up to s sqrt(3) away, can pass 3 e_max
    if s * math.sqrt(3) <= 3 * E_MAX:
        assert grown.outlier_pct == 0.0
    else:
        assert 0.0 < grown.outlier_pct < 2.0
    shrunk = ev.evaluate(gt, box(lo + s, hi - s), E_MAX, CFG)
    # every point of the deflated box is exactly s inside
    assert shrunk.err_mean_cm == pytest.approx(-100 * s, abs=1e-9)
    assert shrunk.rmse_cm == pytest.approx(100 * s, abs=1e-9)
    assert shrunk.err_std_cm == pytest.approx(0.0, abs=1e-6)
    # the GT corners lie (s sqrt 3) from the deflated box: the coverage is at most the inflated one's
    assert shrunk.coverage_pct <= (100.0 if s < E_MAX else 0.0)


@pytest.fixture(scope="module")
def plane_gt():
    plane = grid_plane(4.0, 16)
    return plane, gt_of(plane, add_ground=False, cfg=EvalConfig(gt_density_per_m2=100.0, seed=1))


@pytest.mark.parametrize("shift", [0.1, -0.1, 0.5])
def test_plane_shifted_along_its_normal(plane_gt, shift):
    plane, gt = plane_gt
    moved = plane.copy()
    moved.apply_translation([0.0, 0.0, shift])
    res = ev.evaluate(gt, moved, E_MAX, CFG)
    assert res.coverage_pct == (100.0 if abs(shift) <= E_MAX else 0.0)
    assert res.err_mean_cm == pytest.approx(100 * shift, abs=1e-9)
    assert res.rmse_cm == pytest.approx(100 * abs(shift), abs=1e-9)
    assert res.err_std_cm == pytest.approx(0.0, abs=1e-6)


def test_half_mesh_covers_half_the_plane(plane_gt):
    plane, gt = plane_gt
    assert gt.kept.all()
    left = plane.triangles_center[:, 0] < 0
    half = trimesh.Trimesh(plane.vertices, plane.faces[left])
    res = ev.evaluate(gt, half, E_MAX, CFG)
    # the covered band is x < e_max: (4 + e_max) / 8 of the plane
    expected = 100.0 * (4.0 + E_MAX) / 8.0
    assert res.coverage_pct == pytest.approx(expected, abs=2.0)
    assert res.rmse_cm < 1e-9 and res.outlier_pct == 0.0


def test_outliers_and_ground_points_of_the_reconstruction(floating_box):
    lo, hi, gt = floating_box
    far = box((3.5, 3.5, 6.0), (4.5, 4.5, 7.0))  # 6 m^2, nowhere near the GT
    floor = grid_plane(2.0, 2, z=0.0)           # 16 m^2 reconstructed ground
    recon = trimesh.util.concatenate([box(lo, hi), far, floor])  # the box itself: 32 m^2
    res = ev.evaluate(gt, recon, E_MAX, CFG)
    assert res.coverage_pct == 100.0
    assert res.n_recon_ground == pytest.approx(res.n_recon_points * 16 / (32 + 16 + 6), rel=0.1)
    assert res.outlier_pct == pytest.approx(100 * 6 / (32 + 6), abs=3.0)
    assert abs(res.err_mean_cm) < 1e-9


def test_empty_reconstruction_gives_zero_coverage_and_no_nan(floating_box):
    _, _, gt = floating_box
    res = ev.evaluate(gt, trimesh.Trimesh(), E_MAX, CFG)
    assert res.coverage_pct == 0.0 and res.n_recon_points == 0
    assert res.err_mean_cm is None and res.rmse_cm is None and res.outlier_pct is None
    json.dumps(res.to_dict(), allow_nan=False)


def test_default_e_max():
    assert ev.default_e_max(0.3) == pytest.approx(0.2598, abs=1e-4)
    assert ev.default_e_max(0.2) == pytest.approx(0.1732, abs=1e-4)
    with pytest.raises(ConfigError):
        ev.default_e_max(0.0)


# ---------------------------------------------------------------------------
# files and command line


def test_load_reconstruction_errors_name_the_file(tmp_path):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"garbage\x00\x01 not a mesh")
    with pytest.raises(SceneError, match="broken.ply"):
        ev.load_reconstruction(str(bad))
    truncated = tmp_path / "truncated.ply"
    data = box((0, 0, 0), (1, 1, 1)).export(file_type="ply")
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(SceneError, match="truncated.ply"):
        ev.load_reconstruction(str(truncated))
    with pytest.raises(SceneError, match="missing.ply"):
        ev.load_reconstruction(str(tmp_path / "missing.ply"))
    empty = tmp_path / "empty.ply"
    trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)).export(str(empty))
    assert len(ev.load_reconstruction(str(empty)).faces) == 0


def test_eval_main_end_to_end(tmp_path, monkeypatch, capsys):
    from fleetscan.sims.scenes import FlightVolume, Scene, SceneProfile

    lo, hi = (-1.5, -1.0, 3.0), (1.5, 1.0, 5.0)
    structure = box(lo, hi)
    profile = SceneProfile("test", "uav", voxel_m=0.3, min_range_m=0.5, max_range_m=6.0,
                           collision_radius_m=0.5, delta_pose_m=2.0, d_v_m=1.0, d_v_max_m=3.0,
                           lambda_tc=0.3, lambda_ic=0.03)
    volume = FlightVolume(VOL_LO, VOL_HI, 0.0, START)
    scene = Scene("test", "procedural", structure, structure, volume, profile)
    monkeypatch.setattr(ev, "_load_scene", lambda name: scene)
    mesh_path = tmp_path / "recon.ply"
    box(np.subtract(lo, 0.1), np.add(hi, 0.1)).export(str(mesh_path))
    out = tmp_path / "metrics.json"
    rc = ev.eval_main(["--scene", "test", "--mesh", str(mesh_path), "--density", "40", "--json", str(out)])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    assert printed["e_max_m"] == pytest.approx(ev.default_e_max(0.3))
    assert printed["coverage_pct"] == 100.0
    assert 10.0 <= printed["err_mean_cm"] <= 11.0
    rc = ev.eval_main(["--scene", "test", "--mesh", str(tmp_path / "nope.ply")])
    assert rc == 1 and "nope.ply" in capsys.readouterr().err


def test_trajectory_clearance_counts_samples_inside_the_collision_radius():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))          # faces at +-1 m
    traj = {1: np.array([[3.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 2.2, 0.0]]),
            2: np.array([[0.0, 0.0, 4.0]])}
    out = ev.trajectory_clearance(box, traj, {1: 1.0, 2: 1.0}, {2: -2.5})
    r1 = out["per_robot"][1]
    assert r1["n_samples"] == 3 and r1["n_in_collision"] == 1          # 0.5 m from the +x face
    assert r1["min_distance_m"] == pytest.approx(0.5)
    assert out["per_robot"][2]["min_distance_m"] == pytest.approx(0.5)  # probed 2.5 m lower: z = 1.5
    assert out["n_in_collision"] == 2 and out["min_distance_m"] == pytest.approx(0.5)
    # a UAV also keeps clear of the ground plane, which the structure mesh does not hold
    low = {1: np.array([[5.0, 5.0, 0.75], [5.0, 5.0, 3.0]])}
    assert ev.trajectory_clearance(box, low, {1: 1.0})["n_in_collision"] == 0
    grounded = ev.trajectory_clearance(box, low, {1: 1.0}, ground_z_m={1: 0.0})
    assert grounded["per_robot"][1]["n_in_collision"] == 1
    assert grounded["min_distance_m"] == pytest.approx(0.75)


# ---------------------------------------------------------------------------
# the whole chain at coarse voxels (fleetscan issue 6): perfect depth -> TSDF -> mesh -> evaluate

SCAN_LO, SCAN_HI = np.array([-1.45, -1.05, 0.0]), np.array([1.55, 0.95, 2.3])  # not aligned to any lattice


@pytest.fixture(scope="module")
def box_scan():
    """A box on the ground seen with exact depth from 24 poses around it (radius 4 m, z 1 and 3 m).

    Oracle: every face of the box except its bottom is seen from several poses within range, so a
    correct integration / meshing / evaluation chain covers ~100 % of the kept GT at any voxel size
    whose e_max (the half voxel diagonal) exceeds the discretisation error of the mesh.
    """
    from fleetscan.agent.mapping.grid import GridSpec
    from fleetscan.common.config import CameraConfig, StereoNoiseConfig
    from fleetscan.sims.camera import DepthCamera, camera_pose_for_body

    structure = box(SCAN_LO, SCAN_HI)
    floor = trimesh.Trimesh([[-20.0, -20.0, 0.0], [20.0, -20.0, 0.0], [20.0, 20.0, 0.0], [-20.0, 20.0, 0.0]],
                            [[0, 1, 2], [0, 2, 3]])
    cam_cfg = CameraConfig(focal_px=120.0, min_range_m=0.5, max_range_m=6.0)  # 240 x 139 px
    cam = DepthCamera(trimesh.util.concatenate([structure, floor]), cam_cfg, StereoNoiseConfig(enabled=False),
                      backend="raster")
    centre = (SCAN_LO + SCAN_HI) / 2
    poses = []
    for z in (1.0, 3.0):
        for a in np.linspace(0.0, 2 * np.pi, 12, endpoint=False):
            p = np.array([centre[0] + 4.0 * np.cos(a), centre[1] + 4.0 * np.sin(a), z])
            poses.append(camera_pose_for_body(p, math.atan2(centre[1] - p[1], centre[0] - p[0]), cam_cfg))
    frames = [(T, cam.render_exact(T)) for T in poses]
    viewer = ev.ViewerModel("uav", collision_radius_m=0.5, max_range_m=6.0, vfov_deg=60.0, min_range_m=0.5)
    gt = gt_of(structure, viewer=viewer)
    return frames, cam, cam_cfg, gt, GridSpec


@pytest.mark.parametrize("voxel_m", [0.3, 0.6, 0.9])
def test_coarse_voxel_box_scan_is_covered_and_unbiased(box_scan, voxel_m):
    from fleetscan.agent.mapping.mesh import extract_mesh
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.common.config import TsdfConfig

    frames, cam, cam_cfg, gt, GridSpec = box_scan
    cfg = TsdfConfig(voxel_m=voxel_m)
    margin = cfg.truncation_m + 2 * voxel_m
    tsdf = TsdfMap(GridSpec.covering(np.subtract(VOL_LO, margin), np.add(VOL_HI, margin), voxel_m), cfg)
    for T, depth in frames:
        tsdf.integrate(depth, cam.intrinsics, T, cam_cfg.max_range_m)
    mesh = extract_mesh(tsdf)
    e_max = ev.default_e_max(voxel_m)
    res = ev.evaluate(gt, mesh, e_max, CFG)
    # measured 100.0 % at 0.3, 0.6 and 0.9 m
    assert res.coverage_pct > 90.0
    dist, _, _ = ev.point_mesh_distance(gt.points_W[gt.kept], *arrays(mesh), e_max)
    normal_z = gt.normals_W[gt.kept, 2]
    for face in (normal_z > 0.9, np.abs(normal_z) < 0.1):  # the roof and the walls, each on its own
        assert np.mean(dist[face] <= e_max) > 0.9
    # no lattice / origin offset: half a voxel would bias the signed error by +-voxel / 2 (measured
    # +2.2, +7.1, +9.5 cm, i.e. 0.07, 0.12, 0.11 voxel), and nothing is an outlier
    assert abs(res.err_mean_cm) < 100 * 0.25 * voxel_m
    assert res.outlier_pct == 0.0
    # ground classification: the samples left out are the share of the mesh area nearer to the ground
    # plane than to the box (analytic distances at the face centres)
    c = mesh.triangles_center
    nearer_ground = np.abs(c[:, 2]) < np.abs(box_sdf(c, SCAN_LO, SCAN_HI))
    floor_share = mesh.area_faces[nearer_ground].sum() / mesh.area
    assert res.n_recon_ground / res.n_recon_points == pytest.approx(floor_share, abs=0.03)


def test_separation_monitor_tracks_the_closest_pair_and_contact_time():
    from fleetscan.sims.evaluation import SeparationMonitor

    mon = SeparationMonitor({1: 1.0, 2: 1.0, 3: 0.55}, dt_s=0.5)
    assert mon.to_dict()["min_distance_m"] is None
    mon.observe({1: [0.0, 0, 2], 2: [5.0, 0, 2], 3: [0.0, 10, 0]}, 0.5)
    mon.observe({1: [0.0, 0, 2], 2: [1.5, 0, 2], 3: [0.0, 10, 0]}, 1.0)   # 1-2 in contact (1.5 < 2)
    mon.observe({1: [0.0, 0, 2], 2: [1.8, 0, 2], 3: [0.0, 1, 2]}, 1.5)    # 1-3 (1 < 1.55) and 2-3 (2.06 > 1.55)
    mon.observe({1: [0.0, 0, 2]}, 2.0)                                    # one robot: nothing to compare
    out = mon.to_dict()
    assert out["min_distance_m"] == pytest.approx(1.0) and out["min_pair"] == [1, 3] and out["min_t_s"] == 1.5
    assert out["contact_pairs"] == {"1-2": 1.0, "1-3": 0.5}
    assert out["contact_s"] == pytest.approx(1.5)
    with pytest.raises(ValueError, match="dt_s"):
        SeparationMonitor({1: 1.0}, dt_s=0.0)
