"""Tests of the reusable PRM* roadmap (agent/planning/roadmap.py) on hand-built clearance grids.

Oracles are independent of the planner: every point of a densified path must
keep ``r - sqrt(d)/2 voxel`` from the centre of every occupied or unknown
voxel (and from the outside of the grid), which is what the nearest-voxel
collision model of the module guarantees; lengths are compared with the
straight line and with the analytic tangent-arc-tangent path around a
cylinder.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import EMPTY, OCCUPIED, UNKNOWN, clearance_m
from fleetscan.agent.planning.roadmap import (
    MAIN_COMPONENT_MIN_SHARE, Roadmap, RoadmapConfig, RobotGeometry, collision_space, path_length, plan_ompl, seed_ompl,
    segments_valid,
)
from fleetscan.common.errors import ConfigError, InputDataError

V = 0.25  # voxel edge of every test grid


# ---------------------------------------------------------------------------
# hand-built worlds


def make_world(size_m, voxel_m=V):
    """All-free known grid of the given size and the centres of its voxels."""
    spec = GridSpec.covering((0.0, 0.0, 0.0), size_m, voxel_m)
    states = np.full(spec.shape, EMPTY, dtype=np.uint8)
    axes = [spec.origin_W[a] + (np.arange(spec.shape[a]) + 0.5) * voxel_m for a in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    return spec, states, X, Y, Z


def clearance_of(states, voxel_m=V):
    tsdf = np.where(states == OCCUPIED, -1.0, 1.0).astype(np.float32)
    weight = np.where(states == UNKNOWN, 0.0, 1.0).astype(np.float32)
    return clearance_m(tsdf, weight, 0.5, voxel_m)


def box_of(spec):
    return (spec.origin_W, tuple(spec.upper_W.tolist()))


def room_with_door():
    """12 x 8 x 3 m room, wall at x in [5.75, 6.25] with a door y in [3.5, 5.5], z < 2.5."""
    spec, st_, X, Y, Z = make_world((12.0, 8.0, 3.0))
    wall = (np.abs(X - 6.0) < 0.25) & ~((Y > 3.5) & (Y < 5.5) & (Z < 2.5))
    st_[wall] = OCCUPIED
    return spec, st_


def pillar_world(radius_m=2.0):
    """14 x 10 x 3 m free space with a full-height cylinder at (7, 5)."""
    spec, st_, X, Y, Z = make_world((14.0, 10.0, 3.0))
    st_[(X - 7.0) ** 2 + (Y - 5.0) ** 2 <= radius_m ** 2] = OCCUPIED
    return spec, st_


def around_cylinder(d_m: float, rho_m: float) -> float:
    """Shortest planar path between two points at distance d from a disc of radius rho, on opposite sides."""
    return 2.0 * math.sqrt(d_m ** 2 - rho_m ** 2) + rho_m * (math.pi - 2.0 * math.acos(rho_m / d_m))


def densify(path, step):
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.append(a + t * (b - a))
    return np.concatenate(out)


def bad_centres_3d(spec, states):
    """Centres of non-free voxels plus a ring of voxels just outside the grid (unknown)."""
    pad = np.pad(states, 1, constant_values=UNKNOWN)
    idx = np.argwhere(pad != EMPTY) - 1
    return spec.index_to_center(idx)


def assert_clear_3d(path, spec, states, r):
    pts = densify(path, spec.voxel_m / 8)
    bound = r - math.sqrt(3) / 2 * spec.voxel_m - 1e-9
    d, _ = cKDTree(bad_centres_3d(spec, states)).query(pts, distance_upper_bound=bound)
    assert d.min() >= bound, d.min()


def assert_clear_2d(path, spec, states, r, k_band):
    """Ground robots: in-plane distance to blocked columns of the height band."""
    blocked = np.any(states[:, :, k_band] != EMPTY, axis=2)
    pad = np.pad(blocked, 1, constant_values=True)
    idx = np.argwhere(pad) - 1
    centres = spec.origin_array[:2] + (idx + 0.5) * spec.voxel_m
    pts = densify(path, spec.voxel_m / 8)[:, :2]
    bound = r - math.sqrt(2) / 2 * spec.voxel_m - 1e-9
    d, _ = cKDTree(centres).query(pts, distance_upper_bound=bound)
    assert d.min() >= bound, d.min()


AERIAL = RobotGeometry("aerial", 0.4)
CFG = RoadmapConfig(density_per_m3=1.0, seed=3)


@pytest.fixture(scope="module")
def room():
    spec, states = room_with_door()
    clear = clearance_of(states)
    return spec, states, clear, Roadmap(clear, spec, AERIAL, box_of(spec), CFG)


@pytest.fixture(scope="module")
def pillar():
    spec, states = pillar_world()
    clear = clearance_of(states)
    robot = RobotGeometry("aerial", 0.5)
    return spec, states, clear, robot, Roadmap(clear, spec, robot, box_of(spec), CFG)


# ---------------------------------------------------------------------------
# collision model


def test_segment_check_is_an_exact_voxel_traversal():
    """A sample of the segment inside a bad voxel implies the segment is rejected; random grid."""
    rng = np.random.default_rng(1)
    spec = GridSpec((0.0, 0.0, 0.0), 0.5, (12, 10, 8))
    clear = rng.choice([0.0, 0.2, 1.0], size=spec.shape, p=[0.03, 0.05, 0.92]).astype(np.float32)
    cs = collision_space(clear, spec, RobotGeometry("aerial", 0.6), box_of(spec))
    a = rng.uniform(0.01, spec.upper_W - 0.01, (400, 3))
    b = rng.uniform(0.01, spec.upper_W - 0.01, (400, 3))
    ok = segments_valid(cs, a, b)
    t = np.linspace(0.0, 1.0, 4001)[:, None, None]
    pts = (a + t * (b - a)).reshape(-1, 3)
    sampled_ok = np.all((cs.voxel_clearance(pts) >= 0.6).reshape(len(t), len(a)), axis=0)
    assert not np.any(ok & ~sampled_ok)  # strict: no bad voxel is skipped
    # the other way only fails when a segment clips a voxel corner between two samples
    assert np.mean(ok == sampled_ok) > 0.97
    assert 0.1 < ok.mean() < 0.9  # the case is not trivial


def test_escape_allows_leaving_a_slightly_invalid_point_only():
    spec, states, X, Y, Z = make_world((6.0, 4.0, 3.0))
    states[X < 1.0] = OCCUPIED
    clear = clearance_of(states)
    cs = collision_space(clear, spec, RobotGeometry("aerial", 0.5), box_of(spec))
    near = np.array([[1.1, 2.0, 1.5]])  # voxel centre 0.25 m from the wall: free but too close
    far = np.array([[4.0, 2.0, 1.5]])
    assert not segments_valid(cs, near, far)[0]
    assert segments_valid(cs, near, far, esc_a=np.array([1.0]))[0]
    assert segments_valid(cs, far, near, esc_b=np.array([1.0]))[0]
    # the escape does not let a segment run along the wall
    along = np.array([[1.1, 3.5, 1.5]])
    assert not segments_valid(cs, near, along, esc_a=np.array([1.0]))[0]


# ---------------------------------------------------------------------------
# paths


def test_room_path_goes_through_the_door_and_is_clear(room):
    spec, states, clear, rm = room
    a = np.array([2.0, 1.5, 1.2])
    b = np.array([10.0, 6.5, 1.2])
    path = rm.path(a, b)
    assert path is not None
    np.testing.assert_allclose(path[0], a)
    np.testing.assert_allclose(path[-1], b)
    assert_clear_3d(path, spec, states, AERIAL.collision_radius_m)
    assert path_length(path) >= np.linalg.norm(b - a) - 1e-9
    dense = densify(path, 0.05)
    at_wall = dense[np.abs(dense[:, 0] - 6.0) < 0.3]
    assert len(at_wall) and np.all((at_wall[:, 1] > 3.5) & (at_wall[:, 1] < 5.5) & (at_wall[:, 2] < 2.5))
    raw = rm.path(a, b, simplify=False)
    assert_clear_3d(raw, spec, states, AERIAL.collision_radius_m)
    assert path_length(path) <= path_length(raw) + 1e-9


def test_all_roadmap_edges_are_clear(room):
    spec, states, clear, rm = room
    nodes = rm.milestones_W
    tree = cKDTree(bad_centres_3d(spec, states))
    t = np.linspace(0.0, 1.0, 65)[:, None, None]
    a, b = nodes[rm.edges[:, 0]], nodes[rm.edges[:, 1]]
    assert np.linalg.norm(b - a, axis=1).max() / 64 < V / 4
    bound = AERIAL.collision_radius_m - math.sqrt(3) / 2 * V - 1e-9
    d, _ = tree.query((a + t * (b - a)).reshape(-1, 3), distance_upper_bound=bound)
    assert d.min() >= bound


def test_pillar_path_close_to_analytic(pillar):
    spec, states, clear, robot, rm = pillar
    a = np.array([1.0, 5.0, 1.5])
    b = np.array([13.0, 5.0, 1.5])
    path = rm.path(a, b)
    assert_clear_3d(path, spec, states, robot.collision_radius_m)
    rho = 2.0 + robot.collision_radius_m
    best = around_cylinder(6.0, rho)
    # voxelisation moves the effective obstacle by up to half a voxel diagonal
    lower = around_cylinder(6.0, rho - math.sqrt(3) / 2 * V)
    length = path_length(path)
    assert lower - 1e-6 <= length <= 1.10 * best
    d_roadmap = rm.shortest_paths_from(a[None], b[None])[0, 0]
    assert length <= d_roadmap + 1e-9 <= 1.3 * best


def test_ground_robot_stays_on_plane_and_respects_body_band():
    spec, states, X, Y, Z = make_world((12.0, 8.0, 3.0))
    states[Z < 0.25] = OCCUPIED  # floor
    low = (np.abs(X - 6.0) < 0.5) & (Y < 6.0) & (Z < 0.6)  # a kerb across most of the room
    high = (np.abs(X - 3.0) < 0.5) & (Z > 1.5)  # an overhang above the body
    states[low | high] = OCCUPIED
    clear = clearance_of(states)
    robot = RobotGeometry("ground", 0.4, floor_z_m=0.25, body_height_m=0.75, ground_clearance_m=0.1)
    rm = Roadmap(clear, spec, robot, box_of(spec), RoadmapConfig(density_per_m2=3.0, seed=1))
    a = np.array([1.0, 2.0, 5.0])  # z is ignored for ground robots
    b = np.array([11.0, 2.0, 0.0])
    path = rm.path(a, b)
    assert path is not None
    np.testing.assert_allclose(path[:, 2], robot.plane_z_m)
    k_band = np.flatnonzero((spec.origin_W[2] + (np.arange(spec.shape[2]) + 0.5) * V >= 0.25 + 0.1)
                            & (spec.origin_W[2] + (np.arange(spec.shape[2]) + 0.5) * V <= 1.0))
    assert_clear_2d(path, spec, states, robot.collision_radius_m, k_band)
    dense = densify(path, 0.05)
    crossing = dense[np.abs(dense[:, 0] - 6.0) < 0.5]
    assert np.all(crossing[:, 1] > 6.0)  # around the kerb, under the overhang
    # an aerial robot of the same radius flies over the kerb
    air = Roadmap(clear, spec, RobotGeometry("aerial", 0.4), box_of(spec), CFG)
    assert path_length(air.path(a * [1, 1, 0] + [0, 0, 1.2], b + [0, 0, 1.2])) < path_length(path)


def test_ground_pillar_close_to_analytic():
    spec, states = pillar_world()
    clear = clearance_of(states)
    robot = RobotGeometry("ground", 0.5, floor_z_m=0.0, body_height_m=1.0)
    rm = Roadmap(clear, spec, robot, box_of(spec), RoadmapConfig(density_per_m2=2.0, seed=5))
    path = rm.path([1.0, 5.0, 0.0], [13.0, 5.0, 0.0])
    best = around_cylinder(6.0, 2.5)
    assert around_cylinder(6.0, 2.5 - math.sqrt(2) / 2 * V) - 1e-6 <= path_length(path) <= 1.10 * best


def test_unreachable_goals_give_inf_and_none():
    spec, states, X, Y, Z = make_world((10.0, 6.0, 3.0))
    # a closed occupied shell around (8, 3, 1.5) and a block of unknown space
    shell = (np.abs(X - 8.0) < 1.4) & (np.abs(Y - 3.0) < 1.4) & ~((np.abs(X - 8.0) < 0.9) & (np.abs(Y - 3.0) < 0.9)
                                                                   & (Z > 0.6) & (Z < 2.4))
    states[shell] = OCCUPIED
    states[(X < 2.5) & (Y < 2.5)] = UNKNOWN
    clear = clearance_of(states)
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 0.3), box_of(spec), CFG)
    start = np.array([4.0, 4.5, 1.5])
    inside = np.array([8.0, 3.0, 1.5])
    unknown = np.array([1.0, 1.0, 1.5])
    outside_box = np.array([4.0, 4.5, 10.0])
    assert rm.is_valid(inside[None])[0]  # valid, just enclosed
    assert rm.path(start, inside) is None
    assert rm.path(start, unknown) is None
    assert rm.path(start, outside_box) is None
    d = rm.all_pairs(np.stack([start, inside, unknown, outside_box, start + [1.0, 0, 0]]))
    assert np.isinf(d[0, 1:4]).all() and np.isfinite(d[0, 4])
    np.testing.assert_array_equal(np.diag(d), 0.0)
    np.testing.assert_array_equal(d, d.T)


def test_deterministic_for_a_seed(room):
    spec, states, clear, rm = room
    rm2 = Roadmap(clear, spec, AERIAL, box_of(spec), CFG)
    rng = np.random.default_rng(0)
    pts = rng.uniform((0.5, 0.5, 0.5), (11.5, 7.5, 2.5), (40, 3))
    np.testing.assert_array_equal(rm.milestones_W, rm2.milestones_W)
    np.testing.assert_array_equal(rm.all_pairs(pts), rm2.all_pairs(pts))
    np.testing.assert_array_equal(rm.path(pts[0], pts[1]), rm2.path(pts[0], pts[1]))
    other = Roadmap(clear, spec, AERIAL, box_of(spec), RoadmapConfig(density_per_m3=1.0, seed=4))
    assert other.n_milestones != rm.n_milestones or not np.array_equal(other.milestones_W, rm.milestones_W)


def test_update_after_a_wall_appears_removes_edges_through_it():
    spec, states, X, Y, Z = make_world((12.0, 8.0, 3.0))
    clear0 = clearance_of(states)
    rm = Roadmap(clear0, spec, AERIAL, box_of(spec), CFG)
    a, b = np.array([2.0, 4.0, 1.5]), np.array([10.0, 4.0, 1.5])
    assert path_length(rm.path(a, b)) == pytest.approx(8.0)
    crossing_before = np.sum((rm.milestones_W[rm.edges[:, 0], 0] - 6.0)
                             * (rm.milestones_W[rm.edges[:, 1], 0] - 6.0) < 0)
    states[np.abs(X - 6.0) < 0.25] = OCCUPIED  # full wall: the two halves are cut apart
    clear1 = clearance_of(states)
    n_before = rm.n_milestones
    stats = rm.update(clear1, spec)
    assert stats.dropped_edges >= crossing_before > 0
    assert stats.dropped_milestones > 0 and stats.kept_milestones == n_before - stats.dropped_milestones
    nodes = rm.milestones_W
    e = rm.edges
    assert not np.any((nodes[e[:, 0], 0] - 6.0) * (nodes[e[:, 1], 0] - 6.0) < 0)
    assert rm.path(a, b) is None
    # a door opens: new free space, new samples, a path again
    states[(np.abs(X - 6.0) < 0.25) & (Y > 3.0) & (Y < 5.0)] = EMPTY
    stats = rm.update(clearance_of(states), spec)
    assert stats.added_milestones > 0
    path = rm.path(a, b)
    assert path is not None
    assert_clear_3d(path, spec, states, AERIAL.collision_radius_m)


def test_update_reuses_milestones_and_samples_where_space_grew():
    spec, states, X, Y, Z = make_world((12.0, 8.0, 3.0))
    states[X > 6.0] = UNKNOWN
    rm = Roadmap(clearance_of(states), spec, AERIAL, box_of(spec), CFG)
    old = rm.milestones_W
    assert np.all(old[:, 0] < 6.0)
    states[:] = EMPTY
    stats = rm.update(clearance_of(states), spec)
    np.testing.assert_array_equal(rm.milestones_W[: len(old)], old)
    added = rm.milestones_W[len(old):]
    assert stats.dropped_milestones == 0 and len(added) == stats.added_milestones
    assert np.mean(added[:, 0] > 5.5) > 0.8  # new samples go where the map grew
    grown = rm.grow(50)
    assert grown.added_milestones == 50 and rm.n_milestones == len(old) + len(added) + 50
    assert rm.ensure_milestones(rm.n_milestones - 10).added_milestones == 0


def test_declared_free_start_and_slightly_invalid_start():
    spec, states, X, Y, Z = make_world((10.0, 6.0, 3.0))
    start = np.array([2.0, 3.0, 1.5])
    states[(X - 2.0) ** 2 + (Y - 3.0) ** 2 + (Z - 1.5) ** 2 < 1.2 ** 2] = UNKNOWN  # hidden by min range
    clear = clearance_of(states)
    goal = np.array([8.0, 3.0, 1.5])
    rm = Roadmap(clear, spec, AERIAL, box_of(spec), CFG)
    assert rm.path(start, goal) is None
    area = ((1.0, 2.0, 0.5), (3.0, 4.0, 2.5))
    rm2 = Roadmap(clear, spec, AERIAL, box_of(spec), CFG, declared_free_W=area)
    path = rm2.path(start, goal)
    assert path is not None and path_length(path) < 6.5
    # slightly invalid: voxel centre 0.25 m from a wall, radius 0.4
    spec, states, X, Y, Z = make_world((10.0, 6.0, 3.0))
    states[X < 1.0] = OCCUPIED
    rm3 = Roadmap(clearance_of(states), spec, AERIAL, box_of(spec), CFG)
    near = np.array([1.1, 3.0, 1.5])
    assert not rm3.is_valid(near[None])[0]
    path = rm3.path(near, goal)
    assert path is not None
    assert np.all(rm3.is_valid(path[1:]))  # only the start itself is inside the radius


# ---------------------------------------------------------------------------
# properties


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n_boxes=st.integers(1, 5))
def test_random_worlds_paths_are_clear_and_lengths_consistent(seed, n_boxes):
    rng = np.random.default_rng(seed)
    spec, states, X, Y, Z = make_world((10.0, 8.0, 3.0), 0.5)
    for _ in range(n_boxes):
        lo = rng.uniform((0, 0, 0), (8, 6, 1))
        hi = lo + rng.uniform((0.5, 0.5, 1.0), (3, 3, 3))
        states[(X > lo[0]) & (X < hi[0]) & (Y > lo[1]) & (Y < hi[1]) & (Z > lo[2]) & (Z < hi[2])] = (
            OCCUPIED if rng.random() < 0.7 else UNKNOWN)
    clear = clearance_of(states, 0.5)
    robot = RobotGeometry("aerial", 0.6)
    rm = Roadmap(clear, spec, robot, box_of(spec), RoadmapConfig(density_per_m3=0.8, seed=seed))
    pts = rng.uniform(spec.origin_W, spec.upper_W, (60, 3))
    pts = pts[rm.is_valid(pts)][:12]
    if len(pts) < 2:
        return
    d = rm.all_pairs(pts)
    euclid = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    fin = np.isfinite(d)
    assert np.all(d[fin] >= euclid[fin] - 1e-9)
    np.testing.assert_array_equal(d, d.T)
    i, j = np.unravel_index(np.argmax(np.where(fin, d, -1)), d.shape)
    path = rm.path(pts[i], pts[j])
    if i != j:
        assert path is not None
        assert euclid[i, j] - 1e-9 <= path_length(path) <= d[i, j] + 1e-9
        assert_clear_3d(path, spec, states, robot.collision_radius_m)


# ---------------------------------------------------------------------------
# OMPL baseline and errors


def test_ompl_baseline_plans_a_clear_path(pillar):
    spec, states, clear, robot, rm = pillar
    seed_ompl(7)
    with pytest.raises(ConfigError):
        seed_ompl(0)
    path = plan_ompl(rm.cs, [1.0, 5.0, 1.5], [13.0, 5.0, 1.5], "rrtconnect", iterations=2000)
    assert path is not None
    assert_clear_3d(path, spec, states, robot.collision_radius_m)
    with pytest.raises(ConfigError):
        seed_ompl(8)
    with pytest.raises(ConfigError):
        plan_ompl(rm.cs, [1.0, 5.0, 1.5], [13.0, 5.0, 1.5], "prmstar")


def test_bad_inputs_raise_clear_errors(room):
    spec, states, clear, rm = room
    with pytest.raises(InputDataError, match="shape"):
        Roadmap(clear[:-1], spec, AERIAL, box_of(spec))
    with pytest.raises(InputDataError, match="NaN"):
        Roadmap(np.full(spec.shape, np.nan, np.float32), spec, AERIAL, box_of(spec))
    with pytest.raises(ConfigError, match="kind"):
        RobotGeometry("boat", 0.5)
    with pytest.raises(ConfigError, match="volume_box_W"):
        Roadmap(clear, spec, AERIAL, ((0, 0, 0), (0, 1, 1)))
    with pytest.raises(ConfigError, match="ground plane"):
        Roadmap(clear, spec, RobotGeometry("ground", 0.3, floor_z_m=5.0), box_of(spec))
    with pytest.raises(InputDataError, match="NaN"):
        rm.all_pairs(np.array([[1.0, np.nan, 1.0]]))
    with pytest.raises(InputDataError, match=r"\(n, 3\)"):
        rm.all_pairs(np.zeros((3, 2)))
    with pytest.raises(ConfigError):
        RoadmapConfig(density_per_m3=0.0)


def test_unknown_space_is_crossed_only_by_segments_the_camera_can_see():
    """With a known-clearance grid, level segments may cross unknown space, steep climbs may not."""
    from fleetscan.agent.planning.roadmap import collision_space, segments_valid

    spec = GridSpec((0.0, 0.0, 0.0), 0.5, (40, 40, 40))
    w = np.ones(spec.shape, np.float32)
    t = np.ones(spec.shape, np.float32)
    w[:, :, 16:] = 0.0                          # everything above z = 8 m is unknown
    robot = RobotGeometry("aerial", 0.5)
    box = ((0.5, 0.5, 0.5), (19.5, 19.5, 19.5))
    optimistic = clearance_m(t, w, 0.3, spec.voxel_m, unknown_is_obstacle=False)
    known = clearance_m(t, w, 0.3, spec.voxel_m)
    cs = collision_space(optimistic, spec, robot, box, clearance_known_m=known,
                         max_unknown_elevation_rad=math.radians(25.0))
    a = np.array([[5.0, 10.0, 12.0], [10.0, 10.0, 5.0], [10.0, 10.0, 5.0], [5.0, 10.0, 3.0]])
    b = np.array([[15.0, 10.0, 14.0],            # level-ish (11 deg) through unknown: ok
                  [10.0, 10.0, 12.0],            # vertical climb into unknown: refused
                  [16.0, 10.0, 7.0],             # steep-ish (18 deg) but all in known space: ok
                  [6.0, 10.0, 7.0]])             # 76 deg, all known: ok
    np.testing.assert_array_equal(segments_valid(cs, a, b), [True, False, True, True])
    # without the known grid every one of them is free
    cs_free = collision_space(optimistic, spec, robot, box)
    assert segments_valid(cs_free, a, b).all()
    # the climb is fine once the space above is known free
    cs_known = collision_space(optimistic, spec, robot, box, clearance_known_m=optimistic)
    assert segments_valid(cs_known, a[1:2], b[1:2]).all()


def test_an_asymmetric_view_window_holds_for_segments_either_way():
    """The tilted camera's window (-40..+10 deg) in unknown space: the roadmap searches its segments both
    ways, so a 20 deg slope through unknown space is refused in both directions (checked downhill it was
    valid and then flown uphill: 5 NNB UAVs, seed 1, 0.69 m from a wall edge above the climb), and a 5 deg one
    is allowed in both."""
    from fleetscan.agent.planning.roadmap import collision_space, segments_valid

    spec = GridSpec((0.0, 0.0, 0.0), 0.5, (40, 40, 40))
    w = np.zeros(spec.shape, np.float32)          # all unknown
    t = np.ones(spec.shape, np.float32)
    robot = RobotGeometry("aerial", 0.5)
    box = ((0.5, 0.5, 0.5), (19.5, 19.5, 19.5))
    optimistic = clearance_m(t, w, 0.3, spec.voxel_m, unknown_is_obstacle=False)
    known = clearance_m(t, w, 0.3, spec.voxel_m)
    cs = collision_space(optimistic, spec, robot, box, clearance_known_m=known,
                         max_unknown_elevation_rad=math.radians(10.0), min_unknown_elevation_rad=math.radians(-40.0))
    low, high = np.array([[5.0, 10.0, 5.0]]), np.array([[15.0, 10.0, 5.0 + 10.0 * math.tan(math.radians(20.0))]])
    assert not segments_valid(cs, low, high)[0] and not segments_valid(cs, high, low)[0]
    gentle = np.array([[15.0, 10.0, 5.0 + 10.0 * math.tan(math.radians(5.0))]])
    assert segments_valid(cs, low, gentle)[0] and segments_valid(cs, gentle, low)[0]


# ---------------------------------------------------------------------------
# issue 3: on-demand distances and the one-pass densification equal the dense / sorted originals


def _pillars_world(seed: int):
    """10 x 8 x 3 m grid with random pillars and a few unknown slabs (disconnected bits included)."""
    spec, st_, X, Y, Z = make_world((10.0, 8.0, 3.0))
    rng = np.random.default_rng(seed)
    for _ in range(5):
        cx, cy, rr = rng.uniform(1, 9), rng.uniform(1, 7), rng.uniform(0.3, 0.9)
        st_[(X - cx) ** 2 + (Y - cy) ** 2 < rr ** 2] = OCCUPIED
    x0 = rng.uniform(0, 8)
    st_[(X > x0) & (X < x0 + 0.75) & (Z > 1.5)] = UNKNOWN
    return spec, st_


@pytest.mark.parametrize("seed", [0, 1])
def test_point_set_within_and_among_equal_all_pairs_bit_for_bit(seed):
    spec, st_ = _pillars_world(seed)
    rm = Roadmap(clearance_of(st_), spec, RobotGeometry("aerial", 0.4), box_of(spec), RoadmapConfig(seed=seed))
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(0, 10, 120), rng.uniform(0, 8, 120), rng.uniform(0.2, 2.8, 120)])
    pts[5] = pts[4]  # a duplicate: distance 0 through the direct segment
    dense = rm.all_pairs(pts)
    ps = rm.point_set(pts)
    for limit in (1.0, 3.0, 5.0, np.nextafter(7.5, np.inf)):
        r, c, d = ps.within(limit)
        want = (dense < limit) & ~np.eye(len(pts), dtype=bool)
        assert len(d) == want.sum()
        assert np.array_equal(d, dense[r, c])
        assert want[r, c].all()
    sub = rng.choice(len(pts), 40, replace=False)
    assert np.array_equal(ps.among(sub), dense[np.ix_(sub, sub)])
    r, c, d = ps.within(4.0, sub)
    assert np.array_equal(d, dense[np.ix_(sub, sub)][r, c])
    assert len(d) == ((dense[np.ix_(sub, sub)] < 4.0) & ~np.eye(40, dtype=bool)).sum()
    assert np.isfinite(dense).sum() > 2 * len(pts) and (~np.isfinite(dense)).any()
    with pytest.raises(InputDataError):
        ps.among([0, 0])
    with pytest.raises(ConfigError):
        ps.within(0.0)


def _densify_sorted(rm: Roadmap, dropped_nodes=0, kept_edges=0, dropped_edges=0):
    """The pre-issue-3 ``Roadmap._densify`` (every valid voxel sorted by block), as the oracle."""
    cfg = rm.config
    cs = rm.cs
    rng = rm._rng()
    flat = rm._valid_voxels()
    n_old = len(rm._nodes)
    room = min(cfg.max_new_per_update, cfg.max_milestones - n_old)
    new = np.zeros((0, 3))
    if len(flat) and room > 0:
        cell = cs.voxel_m ** cs.dim
        density = cfg.density_per_m3 if cs.dim == 3 else cfg.density_per_m2
        shape = cs.clearance.shape
        centres = cs.origin_W + (np.stack(np.unravel_index(flat, shape), axis=1) + 0.5) * cs.voxel_m
        vc = rm._block_coords(centres)
        lo_b = vc.min(axis=0)
        dims = tuple((vc.max(axis=0) - lo_b + 1).tolist())
        n_blocks = int(np.prod(dims))
        vblock = np.ravel_multi_index((vc - lo_b).T, dims)
        valid_per_block = np.bincount(vblock, minlength=n_blocks)
        have = np.zeros(n_blocks, dtype=np.int64)
        if n_old:
            nc = rm._block_coords(rm._nodes) - lo_b
            inside = np.all((nc >= 0) & (nc < np.asarray(dims)), axis=1)
            have = np.bincount(np.ravel_multi_index(nc[inside].T, dims), minlength=n_blocks)
        blocks = np.stack(np.unravel_index(np.arange(n_blocks), dims), axis=1) + lo_b
        target = np.floor(valid_per_block * cell * density + rm._block_dither(blocks)).astype(np.int64)
        count = np.maximum(0, target - have)
        if count.sum() > room:
            ids = np.repeat(np.arange(n_blocks), count)
            ids = np.sort(rng.permutation(ids)[:room])
            count = np.bincount(ids, minlength=n_blocks)
        if count.sum() > 0:
            order = np.argsort(vblock, kind="stable")
            start = np.concatenate([[0], np.cumsum(valid_per_block)])
            blk = np.repeat(np.arange(n_blocks), count)
            pick = start[blk] + np.floor(rng.random(len(blk)) * valid_per_block[blk]).astype(np.int64)
            new = rm._points_in_voxels(rng, flat[order[pick]])
    return rm._add_nodes(new, n_old, dropped_nodes, kept_edges, dropped_edges)


class _SortedRoadmap(Roadmap):
    def _densify(self, dropped_nodes=0, kept_edges=0, dropped_edges=0):
        return _densify_sorted(self, dropped_nodes, kept_edges, dropped_edges)


@pytest.mark.parametrize("kind,cap", [("aerial", 8000), ("aerial", 40), ("ground", 8000)])
def test_one_pass_densify_equals_the_sorted_original(kind, cap):
    spec, st_ = _pillars_world(3)
    robot = RobotGeometry(kind, 0.4, floor_z_m=0.0, body_height_m=0.6)
    cfg = RoadmapConfig(seed=5, max_new_per_update=cap, density_per_m3=0.3)
    before = clearance_of(np.where(np.arange(spec.shape[0])[:, None, None] < spec.shape[0] // 2, st_, UNKNOWN))
    a = Roadmap(before, spec, robot, box_of(spec), cfg)
    b = _SortedRoadmap(before, spec, robot, box_of(spec), cfg)
    for clear in (clearance_of(st_), clearance_of(st_)):  # free space grows, then an unchanged map
        a.update(clear, spec)
        b.update(clear, spec)
        assert np.array_equal(a.milestones_W, b.milestones_W)
        assert np.array_equal(a.edges, b.edges)
        assert a.last_stats == b.last_stats
    assert a.n_milestones > 10


def test_connects_tells_which_configurations_join_the_roadmap(room):
    spec, _, _, rm = room
    pts = np.array([[2.0, 2.0, 1.5],     # free, in the room: joins
                    [6.0, 1.0, 1.5],     # inside the wall
                    [2.0, 2.0, 50.0]])   # far outside the volume
    assert rm.connects(pts).tolist() == [True, False, False]
    assert rm.connects(np.zeros((0, 3))).shape == (0,)


def test_a_uav_keeps_its_radius_above_the_ground_plane():
    """The planner's UAV volume starts one collision radius above the floor, seen or not."""
    from fleetscan.agent.planning.pipeline import MissionPlanner
    from fleetscan.common.config import (CameraConfig, PlannerConfig, RobotConfig, TsdfConfig,
                                         ViewpointConfig)

    spec = GridSpec.covering((0.0, 0.0, 0.0), (10.0, 10.0, 6.0), 0.5)
    fleet = {1: RobotConfig(kind="uav", collision_radius_m=1.0),
             2: RobotConfig(kind="ugv", collision_radius_m=0.55, camera_mount_height_m=0.4)}
    mp = MissionPlanner(spec, TsdfConfig(voxel_m=0.5), ViewpointConfig(), PlannerConfig(), CameraConfig(), fleet,
                        (0.0, 0.0, 0.0), (10.0, 10.0, 6.0), 0.0)
    assert mp._volume_lo("uav").tolist() == [0.0, 0.0, 1.0]
    assert mp._volume_lo("ugv").tolist() == [0.0, 0.0, 0.0]  # ground robots live on the floor plane


def _l_corridor_world():
    """Room y > 3 m, reached from a dead end only round a corner: corridor A (y 1-1.5 m, x 0.75-2.75 m)
    then corridor B (x 2.25-2.75 m, y 1-3 m), both two voxels wide: free, but too narrow for the radius."""
    spec, st_, X, Y, Z = make_world((8.0, 6.0, 3.0))
    free = (Y > 3.0) | ((Y > 1.0) & (Y < 1.5) & (X > 0.75) & (X < 2.75)) | ((X > 2.25) & (X < 2.75) & (Y > 1.0))
    st_[~free] = OCCUPIED
    return spec, st_


def test_a_robot_in_a_dead_end_escapes_round_the_corner():
    """No straight way onto the roadmap: the voxel escape leaves the footprint, keeps the clearance
    the ObstacleCheck wants along corridors too narrow for the roadmap, and ends where the roadmap joins."""
    spec, states = _l_corridor_world()
    clear = clearance_of(states)
    robot = RobotGeometry("aerial", 0.4)
    rm = Roadmap(clear, spec, robot, box_of(spec), CFG)
    start = np.array([0.875, 1.25, 1.375])
    cs = rm.cs
    assert not rm.connects(start[None])[0]
    assert cs.voxel_clearance(start[None])[0] < robot.collision_radius_m  # a spot too tight for the radius
    wps = rm.escape_to_roadmap(start)
    assert wps is not None
    np.testing.assert_allclose(wps[0], start)
    assert len(wps) >= 3  # it turns the corner
    assert rm.connects(wps[-1:])[0]
    pts = densify(wps, 0.02)
    assert np.all(cs.voxel_clearance(pts) > 0)  # never through an occupied voxel
    outside = np.linalg.norm(pts - start, axis=1) > robot.collision_radius_m
    assert np.all(cs.voxel_clearance(pts[outside]) > robot.collision_radius_m - 0.5 * math.sqrt(3) * V)
    assert wps[-1][1] > 3.0  # in the room


def test_a_walled_in_robot_gets_no_escape():
    spec, states, X, Y, Z = make_world((6.0, 6.0, 3.0))
    states[(X > 4.0)] = OCCUPIED
    outer = (np.abs(X - 1.5) < 1.0) & (np.abs(Y - 3.0) < 1.0) & (np.abs(Z - 1.5) < 1.0)
    inner = (np.abs(X - 1.5) < 0.5) & (np.abs(Y - 3.0) < 0.5) & (np.abs(Z - 1.5) < 0.5)
    states[outer & ~inner] = OCCUPIED  # a closed cell
    clear = clearance_of(states)
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 0.4), box_of(spec), CFG)
    assert rm.escape_to_roadmap(np.array([1.5, 3.0, 1.5])) is None


def test_outside_start_footprint_cuts_the_path_at_the_radius():
    from fleetscan.agent.checks import outside_start_footprint

    rest = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 0.0]])
    out = outside_start_footprint(rest, np.zeros(3), 1.0)
    np.testing.assert_allclose(out, [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 0.0]], atol=1e-12)
    # a robot already out of the footprint checks its whole remaining path
    np.testing.assert_allclose(outside_start_footprint(rest[2:], np.zeros(3), 1.0), rest[2:])
    assert outside_start_footprint(rest[:2], np.zeros(3), 1.0).shape == (0, 3)


@pytest.mark.parametrize("start", [(1.9, 3.0, 1.5), (1.95, 3.3, 1.4), (1.5, 3.0, 1.5)])
def test_no_escape_through_a_wall_one_voxel_thick(start):
    """The footprint lets the robot leave a spot too tight for its radius, not pass through surface."""
    spec, states, X, Y, Z = make_world((6.0, 6.0, 3.0))
    outer = (np.abs(X - 1.5) < 1.0) & (np.abs(Y - 3.0) < 1.0) & (np.abs(Z - 1.5) < 1.0)
    inner = (np.abs(X - 1.5) < 0.75) & (np.abs(Y - 3.0) < 0.75) & (np.abs(Z - 1.5) < 0.75)
    states[outer & ~inner] = OCCUPIED
    clear = clearance_of(states)
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 0.4), box_of(spec), CFG)
    wps = rm.escape_to_roadmap(np.array(start))
    if wps is not None:  # milestones inside the cell may be joined; the wall is never crossed
        pts = densify(wps, 0.02)
        assert np.all(rm.cs.voxel_clearance(pts) > 0)
        assert np.all(np.abs(pts - [1.5, 3.0, 1.5]).max(axis=1) < 0.75)
    # walled in with nothing to join: no escape at all
    states[inner] = OCCUPIED
    states[(np.abs(X - 1.5) < 0.25) & (np.abs(Y - 3.0) < 0.25) & (np.abs(Z - 1.5) < 0.25)] = EMPTY
    rm2 = Roadmap(clearance_of(states), spec, RobotGeometry("aerial", 0.4), box_of(spec), CFG)
    assert rm2.escape_to_roadmap(np.array([1.5, 3.0, 1.5])) is None


def test_a_point_that_joins_only_an_island_does_not_join_the_main_roadmap():
    """A closed pocket whose only opening is too narrow for the radius holds its own milestones: a
    point in it *connects*, yet reaches none of the room's milestones, so it does not join the main
    component (the planner then brings it back instead of ending the mission)."""
    spec, states, X, Y, Z = make_world((12.0, 8.0, 3.0))
    pocket = (X > 9.0) & (Y > 6.0)
    walls = ((np.abs(X - 8.875) < 0.2) & (Y > 5.875)) | ((np.abs(Y - 5.875) < 0.2) & (X > 8.875))
    states[walls & ~pocket] = OCCUPIED
    states[(np.abs(Y - 5.875) < 0.2) & (np.abs(X - 10.5) < 0.2)] = EMPTY  # a one-voxel slot in the wall
    clear = clearance_of(states)
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 0.4), box_of(spec), CFG)
    main = rm.main_component()
    assert main.shape == (len(rm._nodes),) and main.dtype == bool
    in_pocket = (rm._nodes[:, 0] > 9.0) & (rm._nodes[:, 1] > 6.0)
    # the pocket's milestones are an island: well under MAIN_COMPONENT_MIN_SHARE of the room's
    assert 0 < in_pocket.sum() < MAIN_COMPONENT_MIN_SHARE * main.sum() and not main[in_pocket].any()
    pts = np.array([[10.5, 7.0, 1.5],   # in the pocket
                    [3.0, 3.0, 1.5]])   # in the room
    assert rm.connects(pts).tolist() == [True, True]
    assert rm.joins_main(pts).tolist() == [False, True]
    assert rm.joins_main(np.zeros((0, 3))).shape == (0,)
    # the way back leads onto the main part (through the slot: the radius is waived, not the surface)
    wps = rm.escape_to_roadmap(pts[0])
    assert wps is not None and rm.joins_main(wps[-1:])[0]
    assert np.all(rm.cs.voxel_clearance(densify(wps, 0.02)) > 0)


def test_the_known_free_escape_keeps_the_radius_and_stays_out_of_unknown_space():
    """The escape an island robot gets before it may plan: round the corner of the dead end (where the
    clearance allows the radius less half a voxel diagonal), never into unknown voxels, never through
    a slot that would waive the radius (there it gets none, and the last-resort escape still exists)."""
    spec, states = _l_corridor_world()
    robot = RobotGeometry("aerial", 0.4)
    start = np.array([0.875, 1.25, 1.375])
    rm = Roadmap(clearance_of(states), spec, robot, box_of(spec), CFG)
    wps = rm.known_free_escape_to_main(start)
    assert wps is not None and rm.joins_main(wps[-1:])[0]
    np.testing.assert_allclose(wps[0], start)
    pts = densify(wps, 0.02)
    outside = np.linalg.norm(pts - start, axis=1) > robot.collision_radius_m
    assert np.all(rm.cs.voxel_clearance(pts) > 0)
    assert np.all(rm.cs.voxel_clearance(pts[outside]) > robot.collision_radius_m - 0.5 * math.sqrt(3) * V)
    # corridor B not yet seen: the roadmap may plan through it (unknown = free), the known-free escape may not
    unseen = states.copy()
    _, _, X, Y, Z = make_world((8.0, 6.0, 3.0))
    unseen[(X > 2.25) & (X < 2.75) & (Y > 1.75) & (Y < 3.0)] = UNKNOWN
    tsdf = np.where(unseen == OCCUPIED, -1.0, 1.0).astype(np.float32)
    weight = np.where(unseen == UNKNOWN, 0.0, 1.0).astype(np.float32)
    optimistic = clearance_m(tsdf, weight, 0.5, V, unknown_is_obstacle=False)
    rm_u = Roadmap(optimistic, spec, robot, box_of(spec), CFG, clearance_known_m=clearance_m(tsdf, weight, 0.5, V))
    assert rm_u.known_free_escape_to_main(start) is None
    assert rm_u.escape_to_roadmap(start) is not None  # the last resort, through the unseen corridor

    # the pocket behind a one-voxel slot, for a robot whose radius less half a voxel diagonal exceeds the
    # slot's clearance: no escape keeps the radius
    robot = RobotGeometry("aerial", 0.6)
    spec, states, X, Y, Z = make_world((12.0, 8.0, 3.0))
    pocket = (X > 9.0) & (Y > 6.0)
    walls = ((np.abs(X - 8.875) < 0.2) & (Y > 5.875)) | ((np.abs(Y - 5.875) < 0.2) & (X > 8.875))
    states[walls & ~pocket] = OCCUPIED
    states[(np.abs(Y - 5.875) < 0.2) & (np.abs(X - 10.5) < 0.2)] = EMPTY
    rm_p = Roadmap(clearance_of(states), spec, robot, box_of(spec), CFG)
    inside = np.array([10.5, 7.0, 1.5])
    assert not rm_p.joins_main(inside[None])[0]
    assert rm_p.known_free_escape_to_main(inside) is None
    assert rm_p.escape_to_roadmap(inside) is not None


def test_a_ground_robot_plans_round_a_low_obstacle_its_obstacle_check_sees():
    """A box 0.35 m high, below the camera (0.4 m) but within the body's band: the roadmap's plane must
    block it as the ObstacleCheck does (measured before: two UGVs in the test arena re-planned the same
    path through low surface every tick, 172 obstacle stops, mission 405 s instead of ~200 s)."""
    from fleetscan.agent.checks import body_z_band, obstacle_check
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.agent.planning.pipeline import MissionPlanner
    from fleetscan.common.config import (CameraConfig, PlannerConfig, RobotConfig, TsdfConfig,
                                         ViewpointConfig)

    spec = GridSpec.covering((0.0, 0.0, 0.0), (6.0, 4.0, 1.0), 0.1)
    tcfg = TsdfConfig(voxel_m=0.1)
    ugv = RobotConfig(kind="ugv", collision_radius_m=0.55, camera_mount_height_m=0.4)
    mp = MissionPlanner(spec, tcfg, ViewpointConfig(), PlannerConfig(), CameraConfig(), {1: ugv},
                        (0.0, 0.0, 0.0), (6.0, 4.0, 1.0), 0.0)
    geometry = mp._motion_geometry("ugv")
    assert geometry.ground_clearance_m == pytest.approx(body_z_band(ugv, 0.0, 0.1)[0])
    tmap = TsdfMap(spec, tcfg)
    tmap.tsdf[:] = tcfg.truncation_m
    tmap.weight[:] = 1.0
    tmap.tsdf[:, :, 0] = -0.01                       # the floor (below the band)
    centres = spec.index_to_center(np.argwhere(np.ones(spec.shape, bool))).reshape(*spec.shape, 3)
    box = (np.abs(centres[..., 0] - 3.0) < 0.2) & (centres[..., 1] < 2.2) & (centres[..., 2] < 0.35)
    tmap.tsdf[box] = -0.01
    tmap.hits[box] = 5
    rm = mp._roadmap("ugv", mp._clearance_grid(tmap), spec)
    path = rm.path(np.array([1.0, 1.0, 0.4]), np.array([5.0, 1.0, 0.4]))
    assert path is not None and np.max(path[:, 1]) > 2.2 + 0.55 - 0.1   # round the box's end
    band = body_z_band(ugv, 0.0, 0.1)
    blocked, dist = obstacle_check(path, tmap.tsdf, tmap.weight, spec, 0.55, mp.motion_rule(tmap), band, tmap.hits)
    assert not blocked, dist


def test_ground_side_steps_use_the_floor_plane_and_unknown_floor_segments_are_not_known_free():
    """A ground robot's side-step test (MissionPlanner.is_free_fn) reads the plane, not the 3-D clearance
    of a point on the floor (the floor's distance: every side step of every ground robot was refused);
    and the roadmap's known plane flags a segment through unknown space as such (all were known free)."""
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.agent.planning.pipeline import MissionPlanner
    from fleetscan.common.config import (CameraConfig, PlannerConfig, RobotConfig, TsdfConfig,
                                         ViewpointConfig)

    spec = GridSpec.covering((0.0, 0.0, 0.0), (6.0, 4.0, 1.0), 0.1)
    tcfg = TsdfConfig(voxel_m=0.1)
    ugv = RobotConfig(kind="ugv", collision_radius_m=0.55, camera_mount_height_m=0.4)
    mp = MissionPlanner(spec, tcfg, ViewpointConfig(), PlannerConfig(unknown_space="free"), CameraConfig(),
                        {1: ugv}, (0.0, 0.0, 0.0), (6.0, 4.0, 1.0), 0.0)
    tmap = TsdfMap(spec, tcfg)
    centres = spec.index_to_center(np.argwhere(np.ones(spec.shape, bool))).reshape(*spec.shape, 3)
    seen = centres[..., 0] < 3.0                      # the west half observed, the east half unknown
    tmap.tsdf[seen] = tcfg.truncation_m
    tmap.weight[seen] = 1.0
    floor = seen & (centres[..., 2] < 0.1)
    tmap.tsdf[floor] = -0.01
    mp._clearance = mp._clearance_grid(tmap)
    mp._clearance_known = mp._clearance_grid(tmap, unknown_free=False)
    is_free = mp.is_free_fn(1, np.array([1.5, 2.0, 0.0]))
    assert is_free(np.array([1.5, 1.0, 0.0]))          # open observed floor, z on the floor
    assert not is_free(np.array([0.3, 2.0, 0.0]))      # within the radius of the grid's west border
    assert not is_free(np.array([4.5, 2.0, 0.0]))      # unknown: side steps stay in known free space
    rm = mp._roadmap("ugv", mp._clearance, spec)
    wps = np.array([[1.5, 2.0, 0.4], [2.5, 2.0, 0.4], [4.5, 2.0, 0.4]])
    assert mp._segments_known_free(rm, wps).tolist() == [True, True, False]


def _uav_planner(known_free_min_weight, unknown_space="free"):
    from fleetscan.agent.planning.pipeline import MissionPlanner
    from fleetscan.common.config import CameraConfig, PlannerConfig, RobotConfig, TsdfConfig, ViewpointConfig

    spec = GridSpec.covering((0.0, 0.0, 0.0), (8.0, 4.0, 4.0), 0.2)
    tcfg = TsdfConfig(voxel_m=0.2, w_th=0.3)
    mp = MissionPlanner(spec, tcfg, ViewpointConfig(),
                        PlannerConfig(unknown_space=unknown_space, known_free_min_weight=known_free_min_weight),
                        CameraConfig(), {1: RobotConfig(kind="uav", collision_radius_m=1.0)},
                        (0.0, 0.0, 0.0), (8.0, 4.0, 4.0), 0.0)
    return mp, spec, tcfg


@pytest.mark.parametrize("observed_weight, known_free_min_weight, expected", [
    (0.02, 0.01, True),    # one ray at 7 m: observed empty, known free for motion (the default)
    (0.02, None, False),   # below W_th = 0.3: not known with W_th as the motion threshold
    (0.5, None, True),     # at W_th
    (0.005, 0.01, False),  # below the weight from which anything counts as observed
])
def test_a_segment_through_space_seen_once_is_known_free_from_the_known_free_weight(observed_weight,
                                                                                   known_free_min_weight, expected):
    """The known-free flag of a planned segment (the body may fly it at any yaw) reads
    ``planner.known_free_min_weight``, not W_th: W_th says when a surface is complete, one ray says the
    space it crossed is empty."""
    from fleetscan.agent.mapping.tsdf import TsdfMap

    mp, spec, tcfg = _uav_planner(known_free_min_weight)
    tmap = TsdfMap(spec, tcfg)
    tmap.tsdf[:] = tcfg.truncation_m
    tmap.weight[:] = observed_weight
    mp._clearance = mp._clearance_grid(tmap)
    mp._clearance_known = mp._clearance_grid(tmap, unknown_free=False)
    rm = mp._roadmap("uav", mp._clearance, spec)
    wps = np.array([[2.0, 2.0, 2.0], [6.0, 2.0, 2.0]])
    assert mp._segments_known_free(rm, wps).tolist() == [True, expected]


def test_surface_evidence_below_the_known_free_weight_is_never_known_free():
    """A voxel with surface evidence (phi within the obstacle band) next to the segment keeps it out of
    known free space at any known-free weight, and so does a voxel with surface returns; the weight may
    not go below the obstacle evidence weight (such a voxel would be neither obstacle nor unknown)."""
    from fleetscan.agent.checks import known_free_segment
    from fleetscan.agent.mapping.tsdf import TsdfMap
    from fleetscan.common.config import PlannerConfig

    mp, spec, tcfg = _uav_planner(0.01)
    tmap = TsdfMap(spec, tcfg)
    tmap.tsdf[:] = tcfg.truncation_m
    tmap.weight[:] = 0.02
    near = tuple(spec.world_to_index(np.array([[4.0, 2.0, 2.7]]))[0])     # 0.7 m above the segment
    a, b = np.array([2.0, 2.0, 2.0]), np.array([6.0, 2.0, 2.0])
    rule = mp.motion_rule(tmap)
    w_known = mp.known_free_weight(tmap)
    assert w_known == pytest.approx(0.01)
    assert known_free_segment(a, b, tmap.tsdf, tmap.weight, w_known, spec, 1.0, rule, tmap.hits)
    band = tmap.tsdf.copy()
    band[near] = 0.5 * rule.max_phi_m                                        # in front of a surface, phi > 0
    assert not known_free_segment(a, b, band, tmap.weight, w_known, spec, 1.0, rule, tmap.hits)
    hits, seen_near = tmap.hits.copy(), tmap.tsdf.copy()
    hits[near] = 10
    seen_near[near] = 0.5 * (rule.max_phi_m + rule.hits_max_phi_m)        # returns, and not seen free all the way
    assert not known_free_segment(a, b, seen_near, tmap.weight, w_known, spec, 1.0, rule, hits)
    tmap.tsdf[near] = 0.5 * rule.max_phi_m
    mp._clearance = mp._clearance_grid(tmap)
    mp._clearance_known = mp._clearance_grid(tmap, unknown_free=False)
    assert mp._segments_known_free(mp._roadmap("uav", mp._clearance, spec), np.stack([a, b])).tolist() == [True, False]
    # the conservative planner keeps W_th for everything
    assert _uav_planner(0.01, unknown_space="obstacle")[0].known_free_weight(tmap) == pytest.approx(0.3)
    with pytest.raises(ConfigError, match="known_free_min_weight"):
        PlannerConfig(known_free_min_weight=0.005)
    assert PlannerConfig(known_free_min_weight=None).known_free_min_weight is None
