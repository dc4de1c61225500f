"""Incomplete Surface Elements (ISEs) and their viewing directions (Sect. III, V-B).

Theory of operation
-------------------
The map is a dense TSDF: ``phi`` (signed distance, metres) and ``w`` (weight)
on the voxel lattice of a :class:`~fleetscan.agent.mapping.grid.GridSpec`.
With the threshold ``W_th`` a voxel is

* *unknown*  when ``w < W_th``,
* *empty*    when ``w >= W_th`` and ``phi > 0``,
* *occupied* when ``w >= W_th`` and ``phi <= 0``

(the same classification as :func:`fleetscan.agent.mapping.occupancy.voxel_states`).
**Voxels outside the grid count as empty space that needs no scanning**: the
grid is the whole mapped workspace (the robots' volume plus a margin), so its
border cannot make an ISE — were outside voxels unknown, every empty voxel on
the border next to a surface (the ground at the edge of the map, the walls of a
room mapped up to its interior) would be an ISE that no robot can ever scan,
and the mission would chase it forever.  An outside voxel is never occupied
(it cannot satisfy (c)) and gets ``w' = +W_th`` in the direction sum.

A voxel ``v`` is an ISE (Definition 1, conditions of Sect. V-B) iff

a) ``v`` is empty,
b) some 6-neighbour of ``v`` is unknown,
c) some 18-neighbour of ``v`` (face or edge neighbour, not a corner) is occupied.

A voxel is *scanned* (Definition 3) when all its 6-neighbours are known; a
neighbour outside the grid is known (empty), so the border does not keep a
voxel unscanned either.

Every function here applies the same rule: :func:`extract_ises` pads its state
box with empty voxels, :func:`still_ise` and :func:`neighbour_unit_sums` read
outside voxels as empty, :func:`scanned_mask` reads them as known.  Hence a
fully known map has no ISE at all, and an ISE on the grid border exists only
through an unknown neighbour inside the grid.

The viewing direction of an ISE is

    n_v = sum_{c in N26(v)} w'(c) (c - v) / |c - v|,   w'(c) = -W_th if c occupied else +W_th,

normalised.  Since the 26 unit offsets sum to zero this equals
``-2 W_th sum_{c occupied} (c - v)/|c - v|``: it points away from the occupied
neighbours (the paper's variant of [39, Eq. (6)], which it found more robust to
noise).  It is undefined (``valid = False``) when the occupied neighbours are
symmetric around ``v``.

Errors: wrong shapes, non-finite weights, non-finite ``phi`` in a known voxel
and indices outside the grid raise :class:`InputDataError`; a bad ``w_th`` or
index box raises :class:`ConfigError`.

All outputs are deterministic: ISE lists are sorted by linear (C-order) index.
"""

from __future__ import annotations

import types

import numpy as np
from numba import njit, prange

from fleetscan.common.errors import ConfigError, InputDataError

# ---------------------------------------------------------------------------
# neighbourhood tables


def _offsets(max_l1: int) -> np.ndarray:
    """Non-zero offsets in {-1, 0, 1}^3 with L1 norm <= max_l1, C order, (m, 3) int64."""
    rng = (-1, 0, 1)
    out = [(a, b, c) for a in rng for b in rng for c in rng
           if (a, b, c) != (0, 0, 0) and abs(a) + abs(b) + abs(c) <= max_l1]
    return np.asarray(out, dtype=np.int64)


OFFSETS_6 = _offsets(1)     # (6, 3) int64: face neighbours
OFFSETS_18 = _offsets(2)    # (18, 3) int64: face + edge neighbours
OFFSETS_26 = _offsets(3)    # (26, 3) int64: face + edge + corner neighbours
UNIT_OFFSETS_26 = OFFSETS_26 / np.linalg.norm(OFFSETS_26, axis=1, keepdims=True)  # (26, 3) float64

#: |n_v| / W_th below this is a cancelled sum (the smallest non-zero value on the lattice is ~1e-2)
DIRECTION_NORM_EPS = 1e-6

STATE_UNKNOWN = 0
STATE_EMPTY = 1
STATE_OCCUPIED = 2

# ---------------------------------------------------------------------------
# numba kernels


@njit(cache=True, inline="always")
def _state(tsdf, weight, w_th, i, j, k):
    # outside the grid: empty (the grid covers the whole workspace, see the module docstring)
    nx, ny, nz = weight.shape
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return STATE_EMPTY
    if weight[i, j, k] < w_th:
        return STATE_UNKNOWN
    if tsdf[i, j, k] > 0.0:
        return STATE_EMPTY
    return STATE_OCCUPIED


@njit(cache=True, inline="always")
def _is_ise(tsdf, weight, w_th, i, j, k, off6, off18):
    if _state(tsdf, weight, w_th, i, j, k) != STATE_EMPTY:
        return False
    has_unknown = False
    for m in range(off6.shape[0]):
        if _state(tsdf, weight, w_th, i + off6[m, 0], j + off6[m, 1], k + off6[m, 2]) == STATE_UNKNOWN:
            has_unknown = True
            break
    if not has_unknown:
        return False
    for m in range(off18.shape[0]):
        if _state(tsdf, weight, w_th, i + off18[m, 0], j + off18[m, 1], k + off18[m, 2]) == STATE_OCCUPIED:
            return True
    return False


def _states_box_kernel_py(tsdf, weight, w_th, lo, out):
    """out[a, b, c] = state of voxel lo - 1 + (a, b, c) (outside the grid: empty, see the module docstring)."""
    # written out rather than through _state: the serial compilation does not hoist the inlined checks (16x slower)
    nx, ny, nz = weight.shape
    for a in prange(out.shape[0]):
        i = lo[0] - 1 + a
        for b in range(out.shape[1]):
            j = lo[1] - 1 + b
            row_inside = 0 <= i < nx and 0 <= j < ny
            for c in range(out.shape[2]):
                k = lo[2] - 1 + c
                if not (row_inside and 0 <= k < nz):
                    s = STATE_EMPTY
                elif weight[i, j, k] >= w_th:
                    s = STATE_EMPTY if tsdf[i, j, k] > 0.0 else STATE_OCCUPIED
                else:
                    s = STATE_UNKNOWN
                out[a, b, c] = s


@njit(cache=True)
def _candidate(states, out):
    """Conditions (a) and (b) on a state grid padded by one voxel: out (nx, ny, nz) = states shape - 2.

    The rim comes from :func:`_states_box_kernel_py` (empty outside the grid), so the border adds no unknown."""
    # row slices and no branches let LLVM vectorise the k loop (13x faster than flat offsets with a branch)
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            c = states[i + 1, j + 1]
            xm = states[i, j + 1]
            xp = states[i + 2, j + 1]
            ym = states[i + 1, j]
            yp = states[i + 1, j + 2]
            o = out[i, j]
            for k in range(out.shape[2]):
                unknown6 = ((c[k] == STATE_UNKNOWN) | (c[k + 2] == STATE_UNKNOWN)
                            | (xm[k + 1] == STATE_UNKNOWN) | (xp[k + 1] == STATE_UNKNOWN)
                            | (ym[k + 1] == STATE_UNKNOWN) | (yp[k + 1] == STATE_UNKNOWN))
                o[k] = (c[k + 1] == STATE_EMPTY) & unknown6


@njit(cache=True)
def _occupied18(states, idx, off18, out):
    """Condition (c) for box indices ``idx`` (n, 3) of a state grid padded by one voxel."""
    for n in range(idx.shape[0]):
        hit = False
        for m in range(off18.shape[0]):
            if states[idx[n, 0] + 1 + off18[m, 0], idx[n, 1] + 1 + off18[m, 1],
                      idx[n, 2] + 1 + off18[m, 2]] == STATE_OCCUPIED:
                hit = True
                break
        out[n] = hit


@njit(cache=True)
def _still_ise(tsdf, weight, w_th, idx, off6, off18, out):
    for n in range(idx.shape[0]):
        out[n] = _is_ise(tsdf, weight, w_th, idx[n, 0], idx[n, 1], idx[n, 2], off6, off18)


@njit(cache=True)
def _scanned(weight, w_th, idx, off6, out):
    nx, ny, nz = weight.shape
    for n in range(idx.shape[0]):
        ok = True
        for m in range(off6.shape[0]):
            i = idx[n, 0] + off6[m, 0]
            j = idx[n, 1] + off6[m, 1]
            k = idx[n, 2] + off6[m, 2]
            # a neighbour outside the grid is known empty space: it never makes v unscanned
            if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz and weight[i, j, k] < w_th:
                ok = False
                break
        out[n] = ok


@njit(cache=True)
def _neighbour_sums(tsdf, weight, w_th, idx, off26, unit26, out):
    """out[n, s, :] = sum of unit offsets of the 26-neighbours of idx[n] in state s."""
    for n in range(idx.shape[0]):
        for s in range(3):
            for d in range(3):
                out[n, s, d] = 0.0
        for m in range(off26.shape[0]):
            s = _state(tsdf, weight, w_th, idx[n, 0] + off26[m, 0], idx[n, 1] + off26[m, 1],
                       idx[n, 2] + off26[m, 2])
            for d in range(3):
                out[n, s, d] += unit26[m, d]


@njit(cache=True)
def _known_finite(tsdf, weight, w_th):
    """Number of voxels with a non-finite weight or a non-finite phi in a known voxel."""
    nx, ny, nz = weight.shape
    bad = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                w = weight[i, j, k]
                if not np.isfinite(w) or (w >= w_th and not np.isfinite(tsdf[i, j, k])):
                    bad += 1
    return bad


def compile_twins(fn):
    """A serial and a parallel compilation of one kernel: a parallel launch costs ~0.1-20 ms (more on a
    loaded machine), which dominates small calls (a replan's few hundred ISEs, a small index box)."""
    # numba's cache key ignores the compile flags: the serial copy needs its own qualname (cache file)
    serial = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_serial", fn.__defaults__,
                                fn.__closure__)
    serial.__qualname__ = fn.__qualname__ + "_serial"
    return njit(cache=True)(serial), njit(cache=True, parallel=True)(fn)


#: below this many voxels / indices the serial twin runs
PARALLEL_MIN_WORK = 32768

# Only kernels that sweep the grid have a parallel twin; the per-index ones handle at most ~1e5 rows
# in a few ms serially, and every parallel compilation adds seconds to a cold start.
_STATES_BOX = compile_twins(_states_box_kernel_py)


def pick_kernel(twins, work: int):
    """The parallel twin for ``work >= PARALLEL_MIN_WORK``, else the serial one."""
    return twins[1] if work >= PARALLEL_MIN_WORK else twins[0]


# ---------------------------------------------------------------------------
# argument checking (shared with viewpoints.py)


def _map_arrays(tsdf, weight, w_th: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The shape, dtype and threshold checks of :func:`check_map`; float32 views or copies."""
    w_th = float(w_th)
    if not (w_th > 0 and np.isfinite(w_th)):
        raise ConfigError(f"w_th must be a positive finite number, got {w_th}")
    tsdf = np.asarray(tsdf)
    weight = np.asarray(weight)
    if tsdf.ndim != 3 or weight.shape != tsdf.shape:
        raise InputDataError(f"tsdf and weight must be 3-D arrays of one shape, got {tsdf.shape} and {weight.shape}")
    if not (np.issubdtype(tsdf.dtype, np.floating) and np.issubdtype(weight.dtype, np.floating)):
        raise InputDataError(f"tsdf and weight must be float arrays, got {tsdf.dtype} and {weight.dtype}")
    tsdf = np.asarray(tsdf, dtype=np.float32)
    weight = np.asarray(weight, dtype=np.float32)
    return tsdf, weight, w_th


def check_map(tsdf, weight, w_th: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Validate a dense TSDF map and return it as float32 arrays.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
        Other float dtypes are converted (a copy).
    w_th : float
        Known / unknown weight threshold, > 0.

    Returns
    -------
    tsdf, weight : (nx, ny, nz) float32
    w_th : float

    Raises
    ------
    ConfigError
        ``w_th`` is not a positive finite number.
    InputDataError
        The arrays are not 3-D, differ in shape, hold a non-finite weight or a
        non-finite ``phi`` in a known voxel.
    """
    tsdf, weight, w_th = _map_arrays(tsdf, weight, w_th)
    bad = _known_finite(tsdf, weight, w_th)
    if bad:
        raise InputDataError(f"map holds {bad} voxels with a non-finite weight or a non-finite phi in a known voxel")
    return tsdf, weight, w_th


def check_indices(indices, shape, what: str = "indices") -> np.ndarray:
    """Validate voxel indices inside a grid of ``shape``.

    Returns
    -------
    indices : (n, 3) int64
    """
    idx = np.asarray(indices)
    if idx.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if idx.ndim != 2 or idx.shape[1] != 3 or not np.issubdtype(idx.dtype, np.integer):
        raise InputDataError(f"{what} must be an (n, 3) integer array, got shape {idx.shape} dtype {idx.dtype}")
    idx = idx.astype(np.int64, copy=False)
    inside = np.all((idx >= 0) & (idx < np.asarray(shape, dtype=np.int64)), axis=1)
    if not inside.all():
        first = idx[np.argmin(inside)].tolist()
        raise InputDataError(f"{int((~inside).sum())} {what} lie outside the grid {tuple(shape)} (first: {first})")
    return np.ascontiguousarray(idx)


def _index_box(lo_index, hi_index, shape) -> tuple[np.ndarray, np.ndarray]:
    shp = np.asarray(shape, dtype=np.int64)
    lo = np.zeros(3, np.int64) if lo_index is None else np.asarray(lo_index)
    hi = shp.copy() if hi_index is None else np.asarray(hi_index)
    if lo.shape != (3,) or hi.shape != (3,) or not (np.issubdtype(lo.dtype, np.integer)
                                                     and np.issubdtype(hi.dtype, np.integer)):
        raise ConfigError(f"index box must be two length-3 integer vectors, got {lo_index!r} .. {hi_index!r}")
    if np.any(hi < lo):
        raise ConfigError(f"index box must satisfy lo <= hi, got {lo.tolist()} .. {hi.tolist()}")
    # a box reaching past the grid is clipped: replans pass the observed region, which may overhang
    lo = np.clip(lo.astype(np.int64), 0, shp)
    hi = np.clip(hi.astype(np.int64), 0, shp)
    return lo, np.maximum(hi, lo)


# ---------------------------------------------------------------------------
# public API


def extract_ises(tsdf, weight, w_th: float, lo_index=None, hi_index=None) -> np.ndarray:
    """All ISEs of the map, optionally only those inside an index box.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
        Signed distance (metres) and weight of every voxel.
    w_th : float
        Known / unknown threshold ``W_th``.
    lo_index, hi_index : (3,) int, optional
        Restrict the scan to voxels in ``[lo_index, hi_index)`` (clipped to the
        grid).  The neighbourhood tests still read the whole grid, so an ISE
        inside the box is found exactly as in a full scan.

    Returns
    -------
    ise_index : (n, 3) int32
        Voxel indices of the ISEs, sorted by linear (C-order) index.
    """
    tsdf, weight, w_th = check_map(tsdf, weight, w_th)
    lo, hi = _index_box(lo_index, hi_index, tsdf.shape)
    size = hi - lo
    if np.any(size == 0):
        return np.zeros((0, 3), dtype=np.int32)
    # states of the box and a one-voxel rim first: the tests then read 1 byte per neighbour, unchecked
    states = np.empty(tuple((size + 2).tolist()), dtype=np.uint8)
    pick_kernel(_STATES_BOX, states.size)(tsdf, weight, w_th, lo, states)
    cand = np.empty(tuple(size.tolist()), dtype=np.bool_)
    _candidate(states, cand)
    # flatnonzero walks the box in C order, which is the global linear order once lo is added
    box_index = np.column_stack(np.unravel_index(np.flatnonzero(cand), cand.shape)).astype(np.int64)
    box_index = box_index.reshape(-1, 3)
    occupied = np.empty(box_index.shape[0], dtype=np.bool_)
    _occupied18(states, box_index, OFFSETS_18, occupied)
    return (box_index[occupied] + lo).astype(np.int32)


def still_ise(tsdf, weight, w_th: float, indices) -> np.ndarray:
    """Re-check conditions (a)-(c) for given voxels against a (newer) map.

    Same rule as :func:`extract_ises` (outside the grid is empty): it is all
    True on the output of :func:`extract_ises` for the same map, and an ISE
    stops being one once its unknown neighbours inside the grid are known.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th : float
    indices : (n, 3) int
        Voxels inside the grid (e.g. the ISEs a plan was made for).

    Returns
    -------
    is_ise : (n,) bool
    """
    tsdf, weight, w_th = _check_map_local(tsdf, weight, w_th, indices)
    idx = check_indices(indices, tsdf.shape)
    out = np.empty(idx.shape[0], dtype=np.bool_)
    if idx.shape[0]:
        _still_ise(tsdf, weight, w_th, idx, OFFSETS_6, OFFSETS_18, out)
    return out


def _check_map_local(tsdf, weight, w_th: float, indices):
    """:func:`check_map` restricted to the voxels and 18-neighbours of ``indices`` that a re-check reads.

    The UtilityCheck re-checks a few ISEs on every tick; scanning the whole map each time was
    3 % of the main job's time (profile, issue 4).
    """
    tsdf, weight, w_th = _map_arrays(tsdf, weight, w_th)
    idx = check_indices(indices, tsdf.shape)
    if idx.shape[0]:
        nb = (idx[:, None, :] + np.vstack([np.zeros((1, 3), np.int64), OFFSETS_18])[None]).reshape(-1, 3)
        nb = nb[np.all((nb >= 0) & (nb < np.asarray(tsdf.shape)), axis=1)]
        w = weight[nb[:, 0], nb[:, 1], nb[:, 2]]
        phi = tsdf[nb[:, 0], nb[:, 1], nb[:, 2]]
        bad = int((~np.isfinite(w) | ((w >= w_th) & ~np.isfinite(phi))).sum())
        if bad:
            raise InputDataError(f"map holds {bad} voxel reads with a non-finite weight or a non-finite phi in a "
                                 f"known voxel")
    return tsdf, weight, w_th


def _weight_and_threshold(weight, w_th: float) -> tuple[np.ndarray, float]:
    """A 3-D float weight grid (as float32) and a positive finite ``W_th``, or the error that says why not."""
    w_th = float(w_th)
    if not (w_th > 0 and np.isfinite(w_th)):
        raise ConfigError(f"w_th must be a positive finite number, got {w_th}")
    weight = np.asarray(weight)
    if weight.ndim != 3 or not np.issubdtype(weight.dtype, np.floating):
        raise InputDataError(f"weight must be a 3-D float array, got shape {weight.shape} dtype {weight.dtype}")
    return np.asarray(weight, dtype=np.float32), w_th


def scanned_mask(weight, w_th: float, indices) -> np.ndarray:
    """Definition 3: all 6-neighbours of each voxel are known (``w >= W_th``).

    A neighbour outside the grid counts as known (empty space, see the module
    docstring), so a voxel on the grid border is scanned as soon as its
    neighbours inside the grid are known -- consistent with
    :func:`extract_ises`, where the border creates no ISE.

    Parameters
    ----------
    weight : (nx, ny, nz) float32
    w_th : float
    indices : (n, 3) int
        Voxels inside the grid.

    Returns
    -------
    scanned : (n,) bool
    """
    weight, w_th = _weight_and_threshold(weight, w_th)
    idx = check_indices(indices, weight.shape)
    out = np.empty(idx.shape[0], dtype=np.bool_)
    if idx.shape[0]:
        # NaN weights compare False with >= and would read as known; refuse them instead
        if not np.all(np.isfinite(weight)):
            raise InputDataError("weight holds non-finite values")
        _scanned(weight, w_th, idx, OFFSETS_6, out)
    return out


def unknown_neighbour_weights(weight, w_th: float, indices) -> np.ndarray:
    """Weights of the unknown 6-neighbours of each voxel: how far each ISE is from being complete.

    An ISE is incomplete because of its unknown neighbours (condition (b)).  Such a neighbour may
    never have been observed (weight 0: the frontier of the observed space, what exploration
    discovers) or have been observed with less than ``W_th`` (the ``W_th`` level set running
    through observed space, which more frames at the same place complete).  The analysis of where
    a mission's planning effort goes (``benchmarks/bench_ise_frontier.py``) reads this.

    Parameters
    ----------
    weight : (nx, ny, nz) float32
    w_th : float
    indices : (n, 3) int
        Voxels inside the grid (normally ISEs).

    Returns
    -------
    w_unknown : (n, 6) float32
        Weight of each face neighbour (order :data:`OFFSETS_6`) that is unknown (``w < W_th``);
        ``nan`` where the neighbour is known or outside the grid (outside is known empty space,
        see the module docstring).
    """
    weight, w_th = _weight_and_threshold(weight, w_th)
    idx = check_indices(indices, weight.shape).astype(np.int64)
    shape = np.asarray(weight.shape)
    out = np.full((idx.shape[0], 6), np.nan, dtype=np.float32)
    for j, off in enumerate(OFFSETS_6):
        nb = idx + off
        inside = np.all((nb >= 0) & (nb < shape), axis=1)
        w = weight[nb[inside, 0], nb[inside, 1], nb[inside, 2]]
        if not np.all(np.isfinite(w)):
            raise InputDataError("weight holds non-finite values")
        col = np.full(idx.shape[0], np.nan, dtype=np.float32)
        col[inside] = np.where(w < w_th, w, np.nan)
        out[:, j] = col
    return out


def neighbour_unit_sums(tsdf, weight, w_th: float, indices) -> np.ndarray:
    """Sum of the unit offsets ``(c - v)/|c - v|`` over the 26-neighbours of each voxel, per state.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th : float
    indices : (n, 3) int
        Voxels inside the grid.

    Returns
    -------
    sums : (n, 3, 3) float64
        ``sums[:, s]`` is the sum over neighbours in state ``s``
        (``STATE_UNKNOWN`` = 0, never outside the grid; ``STATE_EMPTY`` = 1,
        incl. the neighbours outside the grid; ``STATE_OCCUPIED`` = 2, never
        outside the grid).  The three sums add up to zero.
    """
    tsdf, weight, w_th = check_map(tsdf, weight, w_th)
    return neighbour_unit_sums_unchecked(tsdf, weight, w_th, check_indices(indices, tsdf.shape))


def neighbour_unit_sums_unchecked(tsdf: np.ndarray, weight: np.ndarray, w_th: float, idx: np.ndarray) -> np.ndarray:
    """:func:`neighbour_unit_sums` for arguments already validated by :func:`check_map` / :func:`check_indices`."""
    out = np.empty((idx.shape[0], 3, 3), dtype=np.float64)
    if idx.shape[0]:
        _neighbour_sums(tsdf, weight, w_th, idx, OFFSETS_26, UNIT_OFFSETS_26, out)
    return out


def ise_directions(tsdf, weight, w_th: float, indices) -> tuple[np.ndarray, np.ndarray]:
    """Viewing direction ``n_v / |n_v|`` of each ISE (Sect. V-B).

    ``n_v = sum_{c in N26(v)} w'(c) (c - v)/|c - v|`` with ``w'(c) = -W_th``
    for an occupied ``c`` and ``+W_th`` otherwise (unknown, empty, or outside
    the grid).  It points from the surface into the free side.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th : float
    indices : (n, 3) int
        Voxels inside the grid (normally the output of :func:`extract_ises`).

    Returns
    -------
    directions : (n, 3) float64
        Unit vectors in the world frame (the grid axes are the world axes);
        zero where ``valid`` is False.
    valid : (n,) bool
        False where the sum cancels (``|n_v| < 1e-6 W_th``).
    """
    sums = neighbour_unit_sums(tsdf, weight, w_th, indices)
    w_th = float(w_th)
    n_v = w_th * (sums[:, STATE_UNKNOWN] + sums[:, STATE_EMPTY]) - w_th * sums[:, STATE_OCCUPIED]
    norm = np.linalg.norm(n_v, axis=1)
    valid = norm >= DIRECTION_NORM_EPS * w_th
    directions = np.zeros_like(n_v)
    directions[valid] = n_v[valid] / norm[valid, None]
    return directions, valid


__all__ = [
    "extract_ises", "still_ise", "scanned_mask", "unknown_neighbour_weights", "ise_directions", "neighbour_unit_sums",
    "neighbour_unit_sums_unchecked",
    "check_map", "check_indices", "compile_twins", "pick_kernel", "PARALLEL_MIN_WORK",
    "OFFSETS_6", "OFFSETS_18", "OFFSETS_26", "UNIT_OFFSETS_26",
    "STATE_UNKNOWN", "STATE_EMPTY", "STATE_OCCUPIED",
]
