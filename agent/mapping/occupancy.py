"""Voxel states and free-space clearance derived from a TSDF (Sect. III, V-A).

A voxel is *known* when its weight reaches W_th; a known voxel is
*occupied* when phi <= 0 and *empty* when phi > 0.  Voxels outside the grid
are unknown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage

UNKNOWN = np.uint8(0)
EMPTY = np.uint8(1)
OCCUPIED = np.uint8(2)


@dataclass(frozen=True)
class MotionRule:
    """Which observed voxels a robot's body keeps out of: the obstacle half of every motion check.

    A voxel is an obstacle for motion when it holds surface evidence (weight >= ``min_weight``
    and ``phi <= max_phi_m``) or, with ``min_hits > 0``, at least ``min_hits`` surface returns
    (``TsdfMap.hits``) where ``phi < hits_max_phi_m``, or at least ``hits_always`` returns wherever
    (:func:`motion_obstacle`).  The clearance
    the planners fly by (:func:`free_cells`), the ObstacleCheck and the side-step test read this
    one value (``MissionPlanner.motion_rule`` builds it from ``PlannerConfig``): they stated the
    same five numbers at three callers before.

    ``MotionRule(w_th)`` is the plain TSDF rule: known (weight >= W_th) and phi <= 0.
    """

    #: weight from which a voxel's surface evidence counts (callers never let it exceed W_th)
    min_weight: float
    #: signed distance (m, >= 0) up to which an observed voxel is an obstacle
    max_phi_m: float = 0.0
    #: surface returns from which a voxel is an obstacle (0: returns ignored)
    min_hits: int = 0
    #: ... where its phi is below this (m; inf: wherever)
    hits_max_phi_m: float = math.inf
    #: ... and wherever its phi, from this many returns on (0: never; at most 255, where ``hits`` saturates)
    hits_always: int = 0

    def __post_init__(self) -> None:
        if not (self.min_weight >= 0.0 and math.isfinite(self.min_weight)):
            raise ValueError(f"min_weight must be finite and >= 0, got {self.min_weight}")
        if not (self.max_phi_m >= 0.0 and math.isfinite(self.max_phi_m)):
            raise ValueError(f"max_phi_m must be finite and >= 0, got {self.max_phi_m}")
        if int(self.min_hits) != self.min_hits or self.min_hits < 0:
            raise ValueError(f"min_hits must be an int >= 0, got {self.min_hits}")
        if math.isnan(self.hits_max_phi_m):
            raise ValueError("hits_max_phi_m must not be NaN")
        if int(self.hits_always) != self.hits_always or not 0 <= self.hits_always <= 255:
            raise ValueError(f"hits_always must be an int in [0, 255], got {self.hits_always}")


@njit(cache=True)
def _parabola_envelope_1d(f, n, d, v, z):  # pragma: no cover - compiled
    """Exact 1-D squared distance transform of ``f[:n]`` into ``d[:n]`` (Felzenszwalb & Huttenlocher 2012).

    ``f`` holds 0 at obstacles and +inf elsewhere (or the squared distances
    of the previous axis); ``v`` (n,) int64 and ``z`` (n + 1,) float64 are
    scratch.  All values are small integers, exact in float64.
    """
    k = -1
    for q in range(n):
        if f[q] == np.inf:
            continue
        s = -np.inf
        while k >= 0:
            p = v[k]
            s = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
            if s > z[k]:
                break
            k -= 1
        if k < 0:
            s = -np.inf
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            d[q] = np.inf
        return
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        p = v[k]
        d[q] = (q - p) * (q - p) + f[p]


def voxel_states(tsdf: np.ndarray, weight: np.ndarray, w_th: float) -> np.ndarray:
    """Classify every voxel.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th : float

    Returns
    -------
    states : (nx, ny, nz) uint8
        ``UNKNOWN`` (0), ``EMPTY`` (1) or ``OCCUPIED`` (2).
    """
    known = weight >= w_th
    states = np.zeros(tsdf.shape, dtype=np.uint8)
    states[known & (tsdf > 0)] = EMPTY
    states[known & (tsdf <= 0)] = OCCUPIED
    return states


def clearance_m(tsdf: np.ndarray, weight: np.ndarray, w_th: float, voxel_m: float,
                unknown_is_obstacle: bool = True, rule: MotionRule | None = None,
                hits: np.ndarray | None = None) -> np.ndarray:
    """Distance from each voxel centre to the nearest non-free voxel centre.

    Non-free means occupied, or unknown when ``unknown_is_obstacle`` (the
    planners only fly through known free space).  The grid border counts as
    an obstacle: what lies outside is unknown.  Occupied means an obstacle
    by ``rule`` (:class:`MotionRule`; default ``MotionRule(w_th)``, phi <= 0
    and known), its weight capped at ``w_th``: for motion through unknown
    space, any evidence of a surface is an obstacle, also below the
    completeness threshold.  ``rule.max_phi_m > 0`` also makes voxels whose
    centre lies that close in front of a surface obstacles: a structure
    thinner than a voxel that lies between two layers of voxel centres leaves
    only small positive distances around it (measured: a 0.24 x 0.19 m beam in
    a 0.3 m map, every voxel around it at phi >= +0.09 m).  Even that misses a
    thin structure whose nearest centres are passed mostly by rays that miss it
    (a 0.13 x 0.24 m beam, centres 6 cm from it at phi = +0.36 m): with ``hits``
    and ``rule.min_hits > 0``, a voxel holding at least that many surface
    returns (``TsdfMap.hits``, the depth end points) is an obstacle unless its
    distance is at least ``rule.hits_max_phi_m``: returns in a voxel that the rays
    through its centre saw as free for (nearly) the whole truncation distance are
    flying pixels (depth mixed across an edge by the sensor), not a surface -- unless
    it holds at least ``rule.hits_always`` of them: a beam lying between two layers of
    voxel centres is missed by the rays through both, so its voxels read free all the
    way, yet every frame that sees it ends hundreds of returns in them (measured: a
    0.29 x 0.19 m beam of the paper's Powerplant, its two voxels at phi = +0.90 m with
    255 returns each; a UAV planned a viewpoint 0.67 m from it).

    An exact separable squared EDT in numba (Felzenszwalb & Huttenlocher) fused
    with the classification, not scipy's ``distance_transform_edt``, which also
    builds the feature transform the planner does not need (tests compare with
    scipy on every voxel).

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th, voxel_m : float
    unknown_is_obstacle : bool
    rule : MotionRule, optional
    hits : (nx, ny, nz) uint8, optional
        Surface returns per voxel (read only when ``rule.min_hits > 0``).

    Returns
    -------
    clearance : (nx, ny, nz) float32, metres (0 in non-free voxels).
    """
    return clearance_from_free(free_cells(tsdf, weight, w_th, unknown_is_obstacle, rule, hits), voxel_m)


def clearance_from_free(free: np.ndarray, voxel_m: float) -> np.ndarray:
    """Distance (float32, metres) from each cell of ``free`` (3-D bool) to the nearest non-free cell
    centre, the layer outside the array being non-free (0 in non-free cells)."""
    free = np.ascontiguousarray(free, dtype=np.bool_)
    if free.ndim != 3:
        raise ValueError(f"free must be 3-D, got shape {free.shape}")
    walls = np.ones(3, np.bool_)
    if free.size == 0:
        return np.zeros(free.shape, np.float32)
    return _capped_edt(free, walls, walls, float(voxel_m), math.inf)


# ---------------------------------------------------------------------------- incremental clearance
@njit(cache=True, inline="always")
def motion_obstacle(phi, w, hit, w_obs, phi_obs, min_hits, hits_phi, hits_always):  # pragma: no cover - compiled
    """The one rule of an obstacle for motion: surface evidence (``w >= w_obs`` and ``phi <= phi_obs``) or,
    with ``min_hits > 0``, at least ``min_hits`` surface returns where ``phi < hits_phi``, or at least
    ``hits_always`` (> 0) returns wherever."""
    return (w >= w_obs and phi <= phi_obs) or (min_hits > 0 and hit >= min_hits and (
        phi < hits_phi or (hits_always > 0 and hit >= hits_always)))


@njit(cache=True)
def _free_mask(tsdf, weight, w_known, w_obs, phi_obs, unknown_is_obstacle, hits, min_hits, hits_phi,
               hits_always):  # pragma: no cover
    """Free cells: with ``unknown_is_obstacle``, ``weight >= w_known`` and ``phi > phi_obs``; otherwise
    every cell but ``weight >= w_obs`` and ``phi <= phi_obs`` (a NaN phi is never free when known);
    and, when ``min_hits > 0``, never a cell with ``hits >= min_hits`` and ``phi < hits_phi``, nor one with
    ``hits >= hits_always > 0`` (``hits`` is not read otherwise)."""
    nx, ny, nz = tsdf.shape
    out = np.empty((nx, ny, nz), np.bool_)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                w = weight[i, j, k]
                phi = tsdf[i, j, k]
                hit = hits[i, j, k] if min_hits > 0 else 0
                if unknown_is_obstacle:
                    # known (w >= w_known >= w_obs) and not an obstacle
                    out[i, j, k] = w >= w_known and phi > phi_obs and not motion_obstacle(
                        phi, w, hit, w_obs, phi_obs, min_hits, hits_phi, hits_always)
                else:
                    out[i, j, k] = not motion_obstacle(phi, w, hit, w_obs, phi_obs, min_hits, hits_phi, hits_always)
    return out


@njit(cache=True)
def _capped_edt(free, wall_lo, wall_hi, voxel_m, cap_m):  # pragma: no cover - compiled
    """``min(distance to the nearest non-free cell, cap_m)`` in metres (float32) of a bool block.

    ``wall_lo[a]`` / ``wall_hi[a]``: the layer just outside the block before / after it along axis ``a``
    is non-free (the box border: unknown); otherwise the outside holds no obstacle.  Exact separable
    squared EDT (Felzenszwalb & Huttenlocher): the first pass runs along the contiguous z axis as a
    two-way linear scan (a binary line needs no parabolas), then parabola envelopes along y and x,
    the last one writing metres.  Squared distances are small integers, exact in float64.  Without
    walls a line may hold no obstacle at all (``inf``, then the cap).
    """
    nx, ny, nz = free.shape
    big = 1 << 40
    g = np.empty((nx, ny, nz))
    for i in range(nx):
        for j in range(ny):
            last = -1 if wall_lo[2] else -big
            for k in range(nz):
                if free[i, j, k]:
                    g[i, j, k] = k - last
                else:
                    g[i, j, k] = 0.0
                    last = k
            nxt = nz if wall_hi[2] else big
            for k in range(nz - 1, -1, -1):
                if g[i, j, k] == 0.0:
                    nxt = k
                else:
                    e = min(g[i, j, k], nxt - k)
                    g[i, j, k] = np.inf if e >= big // 2 else e * e
    m = max(nx, ny) + 2
    f = np.empty(m)
    d = np.empty(m)
    v = np.empty(m, np.int64)
    z = np.empty(m + 1)
    for i in range(nx):
        for k in range(nz):
            f[0] = 0.0 if wall_lo[1] else np.inf
            f[ny + 1] = 0.0 if wall_hi[1] else np.inf
            for t in range(ny):
                f[t + 1] = g[i, t, k]
            _parabola_envelope_1d(f, ny + 2, d, v, z)
            for t in range(ny):
                g[i, t, k] = d[t + 1]
    out = np.empty((nx, ny, nz), np.float32)
    for j in range(ny):
        for k in range(nz):
            f[0] = 0.0 if wall_lo[0] else np.inf
            f[nx + 1] = 0.0 if wall_hi[0] else np.inf
            for t in range(nx):
                f[t + 1] = g[t, j, k]
            _parabola_envelope_1d(f, nx + 2, d, v, z)
            for t in range(nx):
                out[t, j, k] = min(math.sqrt(d[t + 1]) * voxel_m, cap_m)
    return out


@njit(cache=True)
def _changed_blocks(a, b, bs):  # pragma: no cover - compiled
    """(ceil(nx/bs), ceil(ny/bs), ceil(nz/bs)) bool: blocks of ``bs``^3 cells where ``a != b``."""
    nx, ny, nz = a.shape
    out = np.zeros(((nx + bs - 1) // bs, (ny + bs - 1) // bs, (nz + bs - 1) // bs), np.bool_)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if a[i, j, k] != b[i, j, k]:
                    out[i // bs, j // bs, k // bs] = True
    return out


def free_cells(tsdf: np.ndarray, weight: np.ndarray, w_th: float, unknown_is_obstacle: bool = True,
               rule: MotionRule | None = None, hits: np.ndarray | None = None) -> np.ndarray:
    """The cells :func:`clearance_m` counts as free, (nx, ny, nz) bool (same arguments)."""
    rule = MotionRule(w_th) if rule is None else rule
    tsdf = np.ascontiguousarray(tsdf, dtype=np.float32)
    weight = np.ascontiguousarray(weight, dtype=np.float32)
    if tsdf.shape != weight.shape or tsdf.ndim != 3:
        raise ValueError(f"tsdf and weight must be equal 3-D shapes, got {tsdf.shape} and {weight.shape}")
    hits_arr, min_hits = checked_hits(hits, rule.min_hits, tsdf.shape)
    w_obs = min(float(rule.min_weight), w_th)
    return _free_mask(tsdf, weight, np.float32(w_th), np.float32(w_obs), np.float32(rule.max_phi_m),
                      bool(unknown_is_obstacle), hits_arr, min_hits, np.float32(rule.hits_max_phi_m),
                      int(rule.hits_always))


_NO_HITS = np.zeros((1, 1, 1), np.uint8)


def checked_hits(hits: np.ndarray | None, min_hits: int, shape: tuple) -> tuple[np.ndarray, int]:
    """``(hits array for the kernels, min_hits)``; ``min_hits`` 0 and a dummy array when not used.

    Raises
    ------
    ValueError
        ``min_hits`` negative or not an integer, or ``hits`` not uint8 of ``shape``.
    """
    if int(min_hits) != min_hits or min_hits < 0:
        raise ValueError(f"obstacle_min_hits must be an int >= 0, got {min_hits}")
    if hits is None or min_hits == 0:
        return _NO_HITS, 0
    hits = np.ascontiguousarray(hits)
    if hits.dtype != np.uint8 or hits.shape != tuple(shape):
        raise ValueError(f"hits must be uint8 of shape {tuple(shape)}, got {hits.dtype}{hits.shape}")
    return hits, int(min_hits)


class IncrementalClearance:
    """``min(clearance_m(...), cap_m)`` of a box of a TSDF, recomputed only around what changed.

    The capped distance at a cell depends only on the non-free cells within
    ``cap_m`` of it.  So when the same box is asked for again, the cells whose
    free / non-free class changed are found (in blocks of ``block`` cells), the
    changed blocks grown by the cap are split into connected groups, and each
    group's bounding box is recomputed on a window grown by the cap again
    (its outside holds no obstacle, except the box border, which stays a wall).
    Every value equals the full capped transform bit for bit (tested).  A new
    box, lattice or rule recomputes everything.

    Planners compare the clearance only with collision radii (and a radius plus
    half a voxel diagonal), so a cap above the largest radius plus a voxel
    changes no decision; the profile of the main job (issue 4) had the two
    full transforms per replan as its largest cost.

    Parameters
    ----------
    cap_m : float
        > 0.
    block : int
        Cells per block edge of the change detection.
    """

    def __init__(self, cap_m: float, block: int = 8) -> None:
        if not (cap_m > 0 and math.isfinite(cap_m)):
            raise ValueError(f"cap_m must be > 0 and finite, got {cap_m}")
        if int(block) != block or block < 1:
            raise ValueError(f"block must be an int >= 1, got {block}")
        self.cap_m = float(cap_m)
        self.block = int(block)
        self._key = None
        self._free: np.ndarray | None = None
        self._clear: np.ndarray | None = None
        #: cells recomputed by the last call / cells of the box (for the benchmarks)
        self.last_recomputed = 0
        self.last_size = 0

    def compute(self, free: np.ndarray, voxel_m: float, key) -> np.ndarray:
        """Capped clearance (nx, ny, nz) float32, metres, of the free cells ``free``.

        Parameters
        ----------
        free : (nx, ny, nz) bool
            From :func:`free_cells`; the layer outside the array is a wall.
        voxel_m : float
        key : hashable
            The lattice and the rule that made ``free``; a call with another key starts again.

        Returns
        -------
        (nx, ny, nz) float32, read-only
            Shared with the cache, which never changes it: a later call that finds changes writes
            into a copy (copy on write), so the caller may keep the grid while the cache moves on
            without a copy of its own per call (at 0.1 m on the paper's Powerplant, 380 MB each).
        """
        free = np.ascontiguousarray(free, dtype=np.bool_)
        if free.ndim != 3:
            raise ValueError(f"free must be 3-D, got shape {free.shape}")
        full_key = (key, free.shape, float(voxel_m))
        walls = np.ones(3, np.bool_)
        self.last_size = free.size
        if self._key != full_key or self._free is None:
            self._key = full_key
            self._free = free
            self._clear = _capped_edt(free, walls, walls, float(voxel_m), self.cap_m) if free.size \
                else np.zeros(free.shape, np.float32)
            self._clear.flags.writeable = False
            self.last_recomputed = free.size
            return self._clear
        if free.size == 0:
            self.last_recomputed = 0
            return self._clear
        changed = _changed_blocks(free, self._free, self.block)
        self.last_recomputed = 0
        if changed.any():
            cap_cells = int(math.ceil(self.cap_m / voxel_m)) + 1
            grow = int(math.ceil(cap_cells / self.block))
            grown = ndimage.binary_dilation(changed, np.ones((3, 3, 3), bool), iterations=grow)
            labels, _ = ndimage.label(grown)
            shape = np.asarray(free.shape)
            # copy on write: the grid handed out last time may still be in use
            clear = self._clear.copy()
            for sl in ndimage.find_objects(labels):
                c_lo = np.array([s.start for s in sl]) * self.block
                c_hi = np.minimum(np.array([s.stop for s in sl]) * self.block, shape)
                w_lo = np.maximum(c_lo - cap_cells, 0)
                w_hi = np.minimum(c_hi + cap_cells, shape)
                win = free[w_lo[0]:w_hi[0], w_lo[1]:w_hi[1], w_lo[2]:w_hi[2]]
                part = _capped_edt(np.ascontiguousarray(win), w_lo == 0, w_hi == shape, float(voxel_m), self.cap_m)
                a, b = c_lo - w_lo, c_hi - w_lo
                clear[c_lo[0]:c_hi[0], c_lo[1]:c_hi[1], c_lo[2]:c_hi[2]] = part[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
                self.last_recomputed += int(win.size)
            clear.flags.writeable = False
            self._clear = clear
        self._free = free
        return self._clear
