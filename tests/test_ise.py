"""ISE extraction, scanned elements and viewing directions (Sect. III Definitions 1-3, V-B, Fig. 1 and 3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetscan.agent.mapping.occupancy import EMPTY, OCCUPIED, UNKNOWN, voxel_states
from fleetscan.agent.perception.ise import (
    OFFSETS_6,
    OFFSETS_18,
    OFFSETS_26,
    extract_ises,
    ise_directions,
    scanned_mask,
    still_ise,
)
from fleetscan.common.errors import ConfigError, InputDataError

W_TH = 0.3


def known_empty_grid(shape):
    """Every voxel known and empty."""
    return np.ones(shape, np.float32), np.ones(shape, np.float32)


def as_set(indices) -> set[tuple[int, int, int]]:
    return {tuple(int(x) for x in row) for row in np.asarray(indices)}


def padded_states(tsdf, weight, w_th):
    """Voxel states with a one-voxel rim of EMPTY: outside the grid is known free space (the documented
    convention)."""
    return np.pad(voxel_states(tsdf, weight, w_th), 1, constant_values=EMPTY)


def brute_force_ises(tsdf, weight, w_th):
    """Definition 1 read literally on shifted copies of the EMPTY-padded state grid."""
    states = padded_states(tsdf, weight, w_th)
    nx, ny, nz = tsdf.shape

    def neighbour(o):
        return states[1 + o[0]:1 + o[0] + nx, 1 + o[1]:1 + o[1] + ny, 1 + o[2]:1 + o[2] + nz]

    empty = neighbour((0, 0, 0)) == EMPTY
    unknown6 = np.any([neighbour(o) == UNKNOWN for o in OFFSETS_6], axis=0)
    occupied18 = np.any([neighbour(o) == OCCUPIED for o in OFFSETS_18], axis=0)
    return np.argwhere(empty & unknown6 & occupied18).astype(np.int32)


def brute_force_scanned(tsdf, weight, w_th):
    """Definition 3 on the EMPTY-padded state grid: no 6-neighbour unknown, (nx, ny, nz) bool."""
    states = padded_states(tsdf, weight, w_th)
    nx, ny, nz = tsdf.shape
    return ~np.any([states[1 + o[0]:1 + o[0] + nx, 1 + o[1]:1 + o[1] + ny, 1 + o[2]:1 + o[2] + nz] == UNKNOWN
                    for o in OFFSETS_6], axis=0)


def half_scanned_wall(shape=(8, 12, 7), wall_i=2, edge_j=7):
    """Fig. 1 / 3 in 3-D: an occupied wall layer at i = wall_i facing +x, empty known space in front
    (i > wall_i), unknown behind it, and everything at j >= edge_j not scanned yet."""
    tsdf, weight = known_empty_grid(shape)
    weight[:wall_i] = 0.0
    tsdf[wall_i] = -0.1
    weight[:, edge_j:] = 0.0
    return tsdf, weight


# ---------------------------------------------------------------------------
# extraction


def test_neighbourhood_tables():
    assert OFFSETS_6.shape == (6, 3) and OFFSETS_18.shape == (18, 3) and OFFSETS_26.shape == (26, 3)
    assert np.all(np.abs(OFFSETS_18).sum(1) <= 2) and np.all(np.abs(OFFSETS_6).sum(1) == 1)


def test_half_scanned_wall_ises_by_hand():
    nx, ny, nz = 8, 12, 7
    tsdf, weight = half_scanned_wall((nx, ny, nz), wall_i=2, edge_j=7)
    got = extract_ises(tsdf, weight, W_TH)
    # Only the known empty layer touching the wall (i = 3, j < 7) has an occupied 18-neighbour.  Its
    # 6-neighbours are the wall (occupied), i = 4 (empty), j +- 1 and k +- 1 in the layer (empty, or
    # outside the grid = empty) and, for j = 6 only, the unscanned (3, 7, k): the scan edge is the only
    # frontier, the grid border (j = 0, k = 0, k = nz - 1) is none.
    expected = {(3, 6, k) for k in range(nz)}
    assert as_set(got) == expected
    assert got.dtype == np.int32 and got.shape == (len(expected), 3)


def test_output_sorted_by_linear_index():
    tsdf, weight = half_scanned_wall()
    got = extract_ises(tsdf, weight, W_TH).astype(np.int64)
    linear = np.ravel_multi_index(got.T, tsdf.shape)
    assert np.all(np.diff(linear) > 0)


def single_ise_case():
    """9^3 fully known empty grid: v = (4,4,4), occupied o = v - x, unknown u = v + x (far from the border)."""
    tsdf, weight = known_empty_grid((9, 9, 9))
    tsdf[3, 4, 4] = -0.1
    weight[5, 4, 4] = 0.0
    return tsdf, weight


def test_single_ise_all_conditions_hold():
    tsdf, weight = single_ise_case()
    assert as_set(extract_ises(tsdf, weight, W_TH)) == {(4, 4, 4)}


def test_condition_a_violated_voxel_occupied():
    tsdf, weight = single_ise_case()
    tsdf[4, 4, 4] = -0.1
    got = as_set(extract_ises(tsdf, weight, W_TH))
    # v itself is no ISE; the new ISEs are the 6-neighbours of u that are 18-neighbours of v
    assert got == {(5, 3, 4), (5, 5, 4), (5, 4, 3), (5, 4, 5)}


def test_condition_a_violated_voxel_unknown():
    tsdf, weight = single_ise_case()
    weight[4, 4, 4] = np.float32(W_TH * 0.99)
    got = as_set(extract_ises(tsdf, weight, W_TH))
    # the 6-neighbours of v (now unknown) that are 18-neighbours of o
    assert got == {(4, 3, 4), (4, 5, 4), (4, 4, 3), (4, 4, 5)}


def test_condition_b_violated_no_unknown_neighbour():
    tsdf, weight = single_ise_case()
    weight[5, 4, 4] = 1.0
    assert extract_ises(tsdf, weight, W_TH).shape == (0, 3)


def test_condition_b_unknown_only_at_edge_neighbour_does_not_qualify():
    tsdf, weight = single_ise_case()
    weight[5, 4, 4] = 1.0
    weight[5, 5, 4] = 0.0  # an 18- but not 6-neighbour of v
    assert (4, 4, 4) not in as_set(extract_ises(tsdf, weight, W_TH))


def test_condition_c_violated_no_occupied_neighbour():
    tsdf, weight = single_ise_case()
    tsdf[3, 4, 4] = 0.1
    assert extract_ises(tsdf, weight, W_TH).shape == (0, 3)


def test_weight_threshold_is_inclusive():
    tsdf, weight = single_ise_case()
    weight[...] = np.float32(W_TH)
    weight[5, 4, 4] = 0.0
    assert (4, 4, 4) in as_set(extract_ises(tsdf, weight, np.float32(W_TH)))


def test_occupied_at_corner_neighbour_only_does_not_qualify():
    tsdf, weight = known_empty_grid((9, 9, 9))
    weight[5, 4, 4] = 0.0          # unknown face neighbour of v = (4, 4, 4)
    tsdf[3, 3, 3] = -0.1           # occupied corner (26- but not 18-) neighbour
    assert extract_ises(tsdf, weight, W_TH).shape == (0, 3)
    tsdf[3, 3, 3] = 0.1
    tsdf[3, 3, 4] = -0.1           # occupied edge neighbour: now v qualifies
    assert as_set(extract_ises(tsdf, weight, W_TH)) == {(4, 4, 4)}


def test_grid_border_creates_no_ise():
    tsdf, weight = known_empty_grid((7, 7, 7))
    tsdf[3, 3, 0] = -0.1           # occupied voxel on the z = 0 face
    # its 8 empty neighbours on the k = 0 face touch the outside, which is known empty: no ISE
    assert extract_ises(tsdf, weight, W_TH).shape == (0, 3)
    idx = np.array([[3 + a, 3 + b, 0] for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)])
    assert not still_ise(tsdf, weight, W_TH, idx).any()


def test_border_voxel_is_an_ise_through_an_unknown_neighbour_inside():
    tsdf, weight = known_empty_grid((7, 7, 7))
    tsdf[3, 3, 0] = -0.1           # occupied o on the z = 0 face
    weight[4, 3, 0] = 0.0          # unknown u next to it, also on the face
    got = as_set(extract_ises(tsdf, weight, W_TH))
    # the empty 6-neighbours of u are (5, 3, 0), (4, 2, 0), (4, 4, 0), (4, 3, 1) ((4, 3, -1) is outside);
    # all but (5, 3, 0) (offset (2, 0, 0) from o) are 18-neighbours of o.  Two of them lie on the border.
    assert got == {(4, 2, 0), (4, 4, 0), (4, 3, 1)}
    np.testing.assert_array_equal(still_ise(tsdf, weight, W_TH, np.array([[4, 2, 0], [5, 3, 0], [2, 3, 0]])),
                                  [True, False, False])


def test_fully_known_map_has_no_ise():
    # condition (b) needs an unknown voxel and the outside is not one: whatever the surfaces, nothing is left
    rng = np.random.default_rng(7)
    tsdf = rng.uniform(-1, 1, (6, 5, 4)).astype(np.float32)
    weight = np.ones_like(tsdf)
    assert extract_ises(tsdf, weight, W_TH).shape == (0, 3)
    assert scanned_mask(weight, W_TH, np.argwhere(weight > 0)).all()


def test_index_box_restricts_scan_but_not_neighbourhood():
    tsdf, weight = half_scanned_wall((8, 12, 7))
    full = extract_ises(tsdf, weight, W_TH)
    lo, hi = np.array([3, 2, 1]), np.array([4, 7, 6])
    box = extract_ises(tsdf, weight, W_TH, lo_index=lo, hi_index=hi)
    inside = np.all((full >= lo) & (full < hi), axis=1)
    np.testing.assert_array_equal(box, full[inside])
    # the full set is (3, 6, 0..6); the box keeps k = 1..5
    np.testing.assert_array_equal(box, [[3, 6, k] for k in range(1, 6)])
    # a box reaching past the grid is clipped; an empty box gives nothing
    np.testing.assert_array_equal(extract_ises(tsdf, weight, W_TH, (-5, -5, -5), (100, 100, 100)), full)
    assert extract_ises(tsdf, weight, W_TH, (3, 3, 3), (3, 9, 9)).shape == (0, 3)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.floats(0.1, 0.9))
def test_matches_brute_force_definition(seed, p_known):
    rng = np.random.default_rng(seed)
    shape = tuple(rng.integers(1, 7, size=3))
    tsdf = rng.uniform(-1, 1, shape).astype(np.float32)
    weight = np.where(rng.random(shape) < p_known, 1.0, 0.0).astype(np.float32)
    np.testing.assert_array_equal(extract_ises(tsdf, weight, W_TH), brute_force_ises(tsdf, weight, W_TH))
    lo = rng.integers(0, np.array(shape))
    hi = lo + rng.integers(0, np.array(shape) - lo + 1)
    full = brute_force_ises(tsdf, weight, W_TH)
    inside = np.all((full >= lo) & (full < hi), axis=1)
    np.testing.assert_array_equal(extract_ises(tsdf, weight, W_TH, lo, hi), full[inside])
    # Definition 3 on every voxel, the border included, and the re-check agrees with the extraction
    every = np.argwhere(np.ones(shape, bool))
    np.testing.assert_array_equal(scanned_mask(weight, W_TH, every),
                                  brute_force_scanned(tsdf, weight, W_TH)[tuple(every.T)])
    is_ise = np.zeros(shape, bool)
    is_ise[tuple(full.T)] = True
    np.testing.assert_array_equal(still_ise(tsdf, weight, W_TH, every), is_ise[tuple(every.T)])


def test_bad_inputs_raise_clear_errors():
    tsdf, weight = single_ise_case()
    with pytest.raises(InputDataError, match="one shape"):
        extract_ises(tsdf, weight[:-1], W_TH)
    with pytest.raises(ConfigError, match="w_th"):
        extract_ises(tsdf, weight, 0.0)
    with pytest.raises(ConfigError, match="lo <= hi"):
        extract_ises(tsdf, weight, W_TH, (5, 5, 5), (4, 9, 9))
    bad = weight.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputDataError, match="non-finite"):
        extract_ises(tsdf, bad, W_TH)
    bad_phi = tsdf.copy()
    bad_phi[1, 1, 1] = np.nan
    with pytest.raises(InputDataError, match="non-finite"):
        extract_ises(bad_phi, weight, W_TH)
    bad_phi[1, 1, 1], weight2 = np.nan, weight.copy()
    weight2[1, 1, 1] = 0.0  # NaN phi in an unknown voxel is harmless (never read as a state)
    extract_ises(bad_phi, weight2, W_TH)
    with pytest.raises(InputDataError, match="outside the grid"):
        still_ise(tsdf, weight, W_TH, np.array([[9, 0, 0]]))
    # the re-check validates what it reads: a NaN next to the voxel is an error, one far away is not read
    with pytest.raises(InputDataError, match="non-finite"):
        still_ise(tsdf, bad, W_TH, np.array([[1, 1, 0]]))
    far = np.array(tsdf.shape) - 1
    assert still_ise(tsdf, bad, W_TH, far[None]).shape == (1,)
    with pytest.raises(InputDataError, match=r"\(n, 3\) integer"):
        ise_directions(tsdf, weight, W_TH, np.zeros((2, 3)))


# ---------------------------------------------------------------------------
# scanned elements and re-checks


def test_scanned_mask_definition_3():
    tsdf, weight = half_scanned_wall((8, 12, 7), wall_i=2, edge_j=7)
    idx = np.array([[5, 3, 3],    # deep in the known region: scanned
                    [3, 6, 3],    # at the scan edge: its +y neighbour is unknown
                    [5, 3, 0],    # on the grid border: outside is known, the rest too: scanned
                    [7, 0, 6],    # a grid corner, three neighbours outside: scanned
                    [3, 6, 0],    # on the border and at the scan edge: the inside neighbour decides
                    [3, 3, 3],    # touches the wall (occupied is known): scanned
                    [2, 0, 3],    # wall voxel on the j = 0 face: the voxel behind it is unknown
                    [5, 9, 3]])   # unknown voxel whose neighbours are unknown
    np.testing.assert_array_equal(scanned_mask(weight, W_TH, idx),
                                  [True, False, True, True, False, True, False, False])
    assert scanned_mask(weight, W_TH, np.zeros((0, 3), np.int32)).shape == (0,)


def test_still_ise_against_newer_map():
    tsdf, weight = half_scanned_wall((8, 12, 7), wall_i=2, edge_j=7)
    ises = extract_ises(tsdf, weight, W_TH)
    assert still_ise(tsdf, weight, W_TH, ises).all()
    np.testing.assert_array_equal(ises, [[3, 6, k] for k in range(7)])
    # the robot scans the lower part (k < 3) of the rest of the wall and of the space in front of it:
    # (3, 6, k < 3) lose their unknown neighbour (3, 7, k), (3, 6, k >= 3) keep it
    weight2 = weight.copy()
    weight2[2:, 7:, :3] = 1.0
    now = still_ise(tsdf, weight2, W_TH, ises)
    np.testing.assert_array_equal(now, ises[:, 2] >= 3)
    np.testing.assert_array_equal(now, as_mask(ises, extract_ises(tsdf, weight2, W_TH)))
    # then all of it: the wall is complete and the grid border leaves nothing to scan
    weight2[2:, 7:] = 1.0
    assert not still_ise(tsdf, weight2, W_TH, ises).any()
    assert extract_ises(tsdf, weight2, W_TH).shape == (0, 3)


def as_mask(rows, subset):
    s = as_set(subset)
    return np.array([tuple(int(x) for x in r) in s for r in rows])


# ---------------------------------------------------------------------------
# directions


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def test_direction_flat_wall_points_away_from_occupied_side():
    tsdf, weight = known_empty_grid((7, 7, 7))
    tsdf[:2] = -0.1                    # wall on the -x side, face at i = 1
    d, valid = ise_directions(tsdf, weight, W_TH, np.array([[2, 3, 3]]))
    assert valid[0]
    np.testing.assert_allclose(d[0], [1.0, 0.0, 0.0], atol=1e-12)


def test_direction_at_scan_edge_tilts_towards_unknown_analytic():
    tsdf, weight = half_scanned_wall((8, 12, 7), wall_i=2, edge_j=7)
    d, valid = ise_directions(tsdf, weight, W_TH, np.array([[3, 6, 3]]))
    # occupied 26-neighbours: (2, 5..6, 2..4); n = -2 W_th sum of their unit offsets
    r2, r3 = math.sqrt(2), math.sqrt(3)
    expected = unit([1 + 3 / r2 + 2 / r3, 1 / r2 + 2 / r3, 0.0])
    assert valid[0]
    np.testing.assert_allclose(d[0], expected, atol=1e-12)


def test_direction_tilted_wall_45_degrees():
    n = 9
    tsdf, weight = known_empty_grid((n, n, n))
    i, j, _ = np.indices((n, n, n))
    tsdf[i + j <= 6] = -0.1            # half-space below the plane x + y = const
    d, valid = ise_directions(tsdf, weight, W_TH, np.array([[4, 3, 4], [2, 5, 4]]))
    assert valid.all()
    np.testing.assert_allclose(d, [unit([1, 1, 0])] * 2, atol=1e-12)


def test_direction_unknown_and_empty_weigh_the_same():
    # the paper's w' gives +W_th to unknown AND empty neighbours: making the empty side unknown
    # must not change the direction
    tsdf, weight = half_scanned_wall((8, 12, 7), wall_i=2, edge_j=7)
    idx = np.array([[3, 6, 3], [3, 6, 0]])    # ISEs, the second on the k = 0 border
    assert still_ise(tsdf, weight, W_TH, idx).all()
    d1, _ = ise_directions(tsdf, weight, W_TH, idx)
    weight2 = weight.copy()
    weight2[4:] = 0.0
    d2, _ = ise_directions(tsdf, weight2, W_TH, idx)
    np.testing.assert_allclose(d1, d2, atol=1e-12)


def test_direction_invalid_when_symmetric():
    tsdf, weight = known_empty_grid((5, 5, 5))
    tsdf[1, 2, 2] = -0.1
    tsdf[3, 2, 2] = -0.1               # occupied on both sides of (2, 2, 2)
    d, valid = ise_directions(tsdf, weight, W_TH, np.array([[2, 2, 2], [2, 1, 2]]))
    assert not valid[0] and np.all(d[0] == 0)
    assert valid[1] and abs(np.linalg.norm(d[1]) - 1) < 1e-12


def test_direction_grid_border_is_not_occupied():
    tsdf, weight = known_empty_grid((5, 5, 5))
    tsdf[:, :, 0] = -0.1               # floor on the bottom face
    weight[1, 2, 1] = 0.0              # an unknown voxel next to v = (0, 2, 1) makes v an ISE on the x = 0 face
    assert (0, 2, 1) in as_set(extract_ises(tsdf, weight, W_TH))
    d, valid = ise_directions(tsdf, weight, W_TH, np.array([[0, 2, 1]]))
    # the 3 x 3 floor patch below is clipped at x < 0 (outside = not occupied): the direction leans to -x
    # occupied offsets: (dx, dy, -1) with dx in {0, 1}, dy in {-1, 0, 1}; n = -2 W_th sum of their units
    r2, r3 = math.sqrt(2), math.sqrt(3)
    assert valid[0]
    np.testing.assert_allclose(d[0], unit([-(1 / r2 + 2 / r3), 0.0, 1 + 3 / r2 + 2 / r3]), atol=1e-12)
