"""Paths around teammates that stand still: roadmap.Keepout, Roadmap.path(keepout=...) and the planner's use.

Oracles: the rule on hand-made segments, a dense-sampling check of it, the analytic shortest way around a
sphere (tangent-arc-tangent), and distances of densified paths to the spheres' centres.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import EMPTY, clearance_m
from fleetscan.agent.planning.roadmap import Keepout, Roadmap, RoadmapConfig, RobotGeometry, path_length
from fleetscan.common.errors import InputDataError

C = np.zeros(3)
R = 3.0


def _allows(a, b, centre=C, radius=R) -> bool:
    return bool(Keepout(np.asarray([centre], float), np.array([radius])).allows(np.asarray([a], float),
                                                                               np.asarray([b], float))[0])


@pytest.mark.parametrize("a, b, allowed, why", [
    ((-5, 0, 0), (5, 0, 0), False, "through the sphere"),
    ((-5, 3.5, 0), (5, 3.5, 0), True, "past it, outside"),
    ((-5, 0, 0), (-3.5, 0, 0), True, "stops short of it"),
    ((-5, 0, 0), (-2.5, 0, 0), False, "ends inside"),
    ((-1, 0, 0), (-4, 0, 0), True, "starts inside, leaves"),
    ((-2, 0, 0), (-1, 0, 0), False, "starts inside, goes deeper"),
    ((0, 2, 0), (1, 2, 0), True, "starts inside, moves across (never closer than at its start)"),
    ((-2, 2, 0), (2, 2, 0), False, "starts inside, passes closer to the centre"),
    ((1, 0, 0), (1, 0, 0), True, "a point inside"),
    ((0, 0, 4), (0, 0, -4), False, "vertical, through"),
])
def test_the_rule_on_hand_made_segments(a, b, allowed, why):
    assert _allows(a, b) is allowed, why


def test_several_spheres_and_bad_inputs():
    ko = Keepout(np.array([[0.0, 0, 0], [10.0, 0, 0]]), np.array([1.0, 2.0]))
    a = np.array([[-5.0, 0, 0], [-5.0, 1.5, 0], [5.0, 0.0, 0.0]])
    b = np.array([[15.0, 0, 0], [15.0, 1.5, 0], [5.0, 5.0, 0.0]])
    # the second passes the first sphere outside but the second one inside
    np.testing.assert_array_equal(ko.allows(a, b), [False, False, True])
    assert len(ko) == 2 and Keepout(np.zeros((0, 3)), np.zeros(0)).allows(a, b).all()
    for centres, radii in (([[0, 0, 0]], [0.0]), ([[0, 0, np.nan]], [1.0]), ([[0, 0, 0]], [1.0, 2.0]),
                           ([[0, 0, 0]], [np.inf])):
        with pytest.raises(InputDataError):
            Keepout(np.array(centres, float), np.array(radii, float))


coords = st.floats(-6.0, 6.0, allow_nan=False)
point = st.tuples(coords, coords, coords).map(np.array)


@settings(max_examples=300, deadline=None)
@given(point, point)
def test_the_rule_matches_dense_sampling(a, b):
    """Allowed iff the segment never comes closer to the centre than both the radius and its start."""
    t = np.linspace(0.0, 1.0, 4001)[:, None]
    d = np.linalg.norm(a + t * (b - a), axis=1)
    closest, start = d.min(), d[0]
    # away from the boundaries of the rule, where sampling cannot decide
    assume(abs(closest - R) > 1e-2 and abs(closest - (start - 1e-3)) > 1e-2)
    assert _allows(a, b) == (not (closest < R and closest < start - 1e-3))


@settings(max_examples=300, deadline=None)
@given(point, point, st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_a_piece_of_an_allowed_segment_is_allowed(a, b, s, u):
    """What the corner cutting of shorten_path relies on: it keeps pieces of allowed segments."""
    assume(_allows(a, b))
    t0, t1 = sorted((s, u))
    assert _allows(a + t0 * (b - a), a + t1 * (b - a))


# ---------------------------------------------------------------------------
# paths on an open world


@pytest.fixture(scope="module")
def open_world():
    spec = GridSpec.covering((0.0, 0.0, 0.0), (24.0, 14.0, 10.0), 0.25)
    states = np.full(spec.shape, EMPTY, dtype=np.uint8)
    clear = clearance_m(np.ones(spec.shape, np.float32), np.ones(spec.shape, np.float32), 0.5, 0.25)
    box = (spec.origin_W, tuple(spec.upper_W.tolist()))
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 0.5), box, RoadmapConfig(density_per_m3=1.0, seed=5))
    return spec, states, rm


def _flown_as_allowed(path, ko) -> bool:
    """Every segment allowed the way it is flown (the rule is directed)."""
    return bool(ko.allows(path[:-1], path[1:]).all())


def _dense_distance(path, centre):
    pts = np.concatenate([a + np.linspace(0, 1, 200)[:, None] * (b - a) for a, b in zip(path[:-1], path[1:])])
    return np.linalg.norm(pts - centre, axis=1)


def test_a_path_goes_round_a_standing_teammate_close_to_the_shortest_way(open_world):
    _, _, rm = open_world
    a, b, c = np.array([4.0, 7.0, 5.0]), np.array([20.0, 7.0, 5.0]), np.array([12.0, 7.0, 5.0])
    r = 3.25
    straight = rm.path(a, b)
    assert path_length(straight) == pytest.approx(16.0, abs=1e-6)
    around = rm.path(a, b, keepout=Keepout(c[None], np.array([r])))
    assert around is not None
    np.testing.assert_allclose(around[[0, -1]], [a, b])
    assert _dense_distance(around, c).min() >= r - 1e-6
    assert _flown_as_allowed(around, Keepout(c[None], np.array([r])))
    # tangent, arc, tangent round a sphere of radius r between two points 8 m from its centre
    best = 2 * math.sqrt(8.0 ** 2 - r ** 2) + r * (math.pi - 2 * math.acos(r / 8.0))
    assert best - 1e-6 <= path_length(around) <= 1.1 * best


def test_a_path_that_starts_inside_a_sphere_leaves_it_and_one_into_a_sphere_has_none(open_world):
    _, _, rm = open_world
    c = np.array([12.0, 7.0, 5.0])
    ko = Keepout(c[None], np.array([3.25]))
    a = np.array([12.0, 5.5, 5.0])       # 1.5 m from the teammate: robots start side by side
    b = np.array([12.0, 12.5, 5.0])      # on the far side
    out = rm.path(a, b, keepout=ko)
    assert out is not None and _flown_as_allowed(out, ko)
    d = _dense_distance(out, c)
    # never closer than at the start, and out of the sphere once it has left it
    assert d.min() >= 1.5 - 1e-3
    left = np.flatnonzero(d >= 3.25)[0]
    assert d[left:].min() >= 3.25 - 1e-6
    assert rm.path(np.array([4.0, 7.0, 5.0]), c + [1.0, 0, 0], keepout=ko) is None
    assert rm.path(np.array([4.0, 7.0, 5.0]), c + [1.0, 0, 0]) is not None
    # an empty keep-out is no keep-out
    np.testing.assert_array_equal(rm.path(a, b, keepout=Keepout(np.zeros((0, 3)), np.zeros(0))), rm.path(a, b))


def test_random_queries_fly_only_allowed_segments_and_the_goal_is_entered_as_flown():
    """Goals just outside a sphere, starts inside one or two overlapping spheres: every returned path obeys the
    directed rule (a goal leaf checked the wrong way round let a path in 0.4 mm), raw and shortened."""
    spec = GridSpec.covering((0.0, 0.0, 0.0), (24.0, 14.0, 10.0), 0.25)
    clear = clearance_m(np.ones(spec.shape, np.float32), np.ones(spec.shape, np.float32), 0.5, 0.25)
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 1.0), (spec.origin_W, tuple(spec.upper_W.tolist())),
                 RoadmapConfig(density_per_m3=0.08, seed=5))
    rng = np.random.default_rng(4)
    n_paths = 0
    for _ in range(60):
        c = rng.uniform([7, 4, 3.5], [17, 10, 6.5], (2, 3))
        r = rng.uniform(1.5, 3.25, 2)
        ko = Keepout(c, r)
        u = rng.normal(size=3)
        goal = c[0] + u / np.linalg.norm(u) * (r[0] + rng.choice([3e-4, 1e-2, 0.5]))
        start = c[1] + rng.uniform(-1, 1, 3)
        for simplify in (False, True):
            p = rm.path(start, goal, simplify=simplify, keepout=ko)
            if p is None:
                continue
            n_paths += 1
            assert _flown_as_allowed(p, ko)
            np.testing.assert_allclose(p[[0, -1]], rm.cs.project(np.stack([start, goal])))
    assert n_paths > 60


def test_the_edge_mask_follows_the_roadmap():
    """The milestone-edge mask of a keep-out is cached; growing the roadmap must not reuse it."""
    spec = GridSpec.covering((0.0, 0.0, 0.0), (24.0, 14.0, 10.0), 0.25)
    clear = clearance_m(np.ones(spec.shape, np.float32), np.ones(spec.shape, np.float32), 0.5, 0.25)
    rm = Roadmap(clear, spec, RobotGeometry("aerial", 0.5), (spec.origin_W, tuple(spec.upper_W.tolist())),
                 RoadmapConfig(density_per_m3=0.2, seed=2))
    ko = Keepout(np.array([[12.0, 7.0, 5.0]]), np.array([3.0]))
    a, b = np.array([4.0, 7.0, 5.0]), np.array([20.0, 7.0, 5.0])
    first = rm._edges_clear_of(ko)
    assert rm._edges_clear_of(ko) is first and len(first) == rm.n_edges
    rm.grow(500)
    again = rm._edges_clear_of(ko)
    assert again is not first and len(again) == rm.n_edges
    nodes, edges = rm.milestones_W, rm.edges
    seg_a, seg_b = nodes[edges[:, 0]], nodes[edges[:, 1]]
    expect = ko.allows(seg_a, seg_b) & ko.allows(seg_b, seg_a) & ~ko.contains(seg_a) & ~ko.contains(seg_b)
    np.testing.assert_array_equal(again, expect)
    p = rm.path(a, b, keepout=ko)
    assert p is not None and _flown_as_allowed(p, ko)


def test_a_ground_robot_goes_round_a_standing_teammate_on_its_plane():
    spec = GridSpec.covering((0.0, 0.0, 0.0), (24.0, 14.0, 3.0), 0.25)
    clear = clearance_m(np.ones(spec.shape, np.float32), np.ones(spec.shape, np.float32), 0.5, 0.25)
    robot = RobotGeometry("ground", 0.55, floor_z_m=0.0)
    rm = Roadmap(clear, spec, robot, (spec.origin_W, tuple(spec.upper_W.tolist())),
                 RoadmapConfig(density_per_m2=1.0, seed=1))
    c = np.array([12.0, 7.0, 0.0])
    ko = Keepout(c[None], np.array([2.35]))
    a, b = np.array([3.0, 7.0, 0.0]), np.array([21.0, 7.0, 0.0])
    p = rm.path(a, b, keepout=ko)
    assert p is not None and _flown_as_allowed(p, ko)
    z = rm.cs.project(a[None])[0, 2]
    np.testing.assert_allclose(p[:, 2], z)
    # on the plane the sphere is a disc of radius sqrt(r^2 - dz^2)
    disc = math.sqrt(2.35 ** 2 - z ** 2)
    assert np.linalg.norm(_dense_path(p)[:, :2] - c[:2], axis=1).min() >= disc - 1e-3   # the rule's slack


def _dense_path(path):
    return np.concatenate([a + np.linspace(0, 1, 200)[:, None] * (b - a) for a, b in zip(path[:-1], path[1:])])
