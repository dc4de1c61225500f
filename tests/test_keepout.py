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
    assert out is not None
    d = _dense_distance(out, c)
    # never closer than at the start, and out of the sphere once it has left it
    assert d.min() >= 1.5 - 1e-3
    left = np.flatnonzero(d >= 3.25)[0]
    assert d[left:].min() >= 3.25 - 1e-6
    assert rm.path(np.array([4.0, 7.0, 5.0]), c + [1.0, 0, 0], keepout=ko) is None
    assert rm.path(np.array([4.0, 7.0, 5.0]), c + [1.0, 0, 0]) is not None
    # an empty keep-out is no keep-out
    np.testing.assert_array_equal(rm.path(a, b, keepout=Keepout(np.zeros((0, 3)), np.zeros(0))), rm.path(a, b))
