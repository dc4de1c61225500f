"""Voxel states and free-space clearance derived from a TSDF (Sect. III, V-A).

A voxel is *known* when its weight reaches W_th; a known voxel is
*occupied* when phi <= 0 and *empty* when phi > 0.  Voxels outside the grid
are unknown.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

UNKNOWN = np.uint8(0)
EMPTY = np.uint8(1)
OCCUPIED = np.uint8(2)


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


@njit(cache=True)
def _squared_edt_walled(free):  # pragma: no cover - compiled
    """Squared distance, in voxels, from each cell of ``free`` (3-D bool) to the nearest non-free cell.

    The array is surrounded by a layer of non-free cells (what lies outside
    the box is unknown).  Separable exact transform, one axis at a time.
    Kept as the reference of :func:`_clearance_walled` (tests compare them).
    """
    nx, ny, nz = free.shape
    g = np.empty((nx, ny, nz))
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                g[i, j, k] = np.inf if free[i, j, k] else 0.0
    m = max(nx, max(ny, nz)) + 2
    f = np.empty(m)
    d = np.empty(m)
    v = np.empty(m, np.int64)
    z = np.empty(m + 1)
    for axis in range(3):
        n = g.shape[axis]
        na = ny if axis == 0 else nx
        nb = ny if axis == 2 else nz
        for a in range(na):
            for b in range(nb):
                # the wall cells just outside both ends of the line
                f[0] = 0.0
                f[n + 1] = 0.0
                for t in range(n):
                    if axis == 0:
                        f[t + 1] = g[t, a, b]
                    elif axis == 1:
                        f[t + 1] = g[a, t, b]
                    else:
                        f[t + 1] = g[a, b, t]
                _parabola_envelope_1d(f, n + 2, d, v, z)
                for t in range(n):
                    if axis == 0:
                        g[t, a, b] = d[t + 1]
                    elif axis == 1:
                        g[a, t, b] = d[t + 1]
                    else:
                        g[a, b, t] = d[t + 1]
    return g


@njit(cache=True)
def _clearance_walled(tsdf, weight, w_known, w_obs, phi_obs, unknown_is_obstacle, voxel_m):  # pragma: no cover
    """Clearance in metres (float32) of the free cells of a TSDF block, walled like :func:`_squared_edt_walled`.

    Free is decided per voxel here (no boolean temporaries): with
    ``unknown_is_obstacle`` a voxel is free when ``weight >= w_known`` and
    ``phi > phi_obs``; otherwise unless ``weight >= w_obs`` and ``phi <= phi_obs``.
    The first axis pass runs along the contiguous z axis as a two-way linear
    scan (a binary line needs no parabolas); its values are finite (the walls
    bound every line), so the two parabola passes skip no cell.  Squared
    distances are small integers, exact in float32.  Profiled on a 0.3 m
    Powerplant map (issue 3/4): the clearance was the largest planning stage.
    """
    nx, ny, nz = tsdf.shape
    g = np.empty((nx, ny, nz), np.float32)
    for i in range(nx):
        for j in range(ny):
            # pass 1 (z): distance to the previous non-free cell, then to the next one
            last = -1
            for k in range(nz):
                w = weight[i, j, k]
                phi = tsdf[i, j, k]
                if unknown_is_obstacle:
                    fr = w >= w_known and phi > phi_obs
                else:
                    fr = not (w >= w_obs and phi <= phi_obs)
                if fr:
                    g[i, j, k] = k - last
                else:
                    g[i, j, k] = 0.0
                    last = k
            nxt = nz
            for k in range(nz - 1, -1, -1):
                if g[i, j, k] == 0.0:
                    nxt = k
                else:
                    e = min(g[i, j, k], nxt - k)
                    g[i, j, k] = e * e
    m = max(nx, ny) + 2
    f = np.empty(m)
    d = np.empty(m)
    v = np.empty(m, np.int64)
    z = np.empty(m + 1)
    # pass 2 (y)
    for i in range(nx):
        for k in range(nz):
            f[0] = 0.0
            f[ny + 1] = 0.0
            for t in range(ny):
                f[t + 1] = g[i, t, k]
            _parabola_envelope_1d(f, ny + 2, d, v, z)
            for t in range(ny):
                g[i, t, k] = d[t + 1]
    # pass 3 (x), straight into metres
    out = np.empty((nx, ny, nz), np.float32)
    for j in range(ny):
        for k in range(nz):
            f[0] = 0.0
            f[nx + 1] = 0.0
            for t in range(nx):
                f[t + 1] = g[t, j, k]
            _parabola_envelope_1d(f, nx + 2, d, v, z)
            for t in range(nx):
                out[t, j, k] = math.sqrt(d[t + 1]) * voxel_m
    return out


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
                unknown_is_obstacle: bool = True, obstacle_min_weight: float | None = None,
                obstacle_max_phi_m: float = 0.0) -> np.ndarray:
    """Distance from each voxel centre to the nearest non-free voxel centre.

    Non-free means occupied, or unknown when ``unknown_is_obstacle`` (the
    planners only fly through known free space).  The grid border counts as
    an obstacle: what lies outside is unknown.  Occupied means
    ``phi <= obstacle_max_phi_m`` with a weight of at least
    ``min(obstacle_min_weight, w_th)`` (default ``w_th``): for motion through
    unknown space, any evidence of a surface is an obstacle, also below the
    completeness threshold.  ``obstacle_max_phi_m > 0`` also makes voxels whose
    centre lies that close in front of a surface obstacles: a structure
    thinner than a voxel that lies between two layers of voxel centres leaves
    only small positive distances around it (measured: a 0.24 x 0.19 m beam in
    a 0.3 m map, every voxel around it at phi >= +0.09 m).

    An exact separable squared EDT in numba (Felzenszwalb & Huttenlocher) fused
    with the classification, not scipy's ``distance_transform_edt``, which also
    builds the feature transform the planner does not need (tests compare with
    scipy on every voxel).

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th, voxel_m : float
    unknown_is_obstacle : bool
    obstacle_min_weight : float, optional
    obstacle_max_phi_m : float
        >= 0.

    Returns
    -------
    clearance : (nx, ny, nz) float32, metres (0 in non-free voxels).
    """
    if not (obstacle_max_phi_m >= 0.0):
        raise ValueError(f"obstacle_max_phi_m must be >= 0, got {obstacle_max_phi_m}")
    w_obs = w_th if obstacle_min_weight is None else min(float(obstacle_min_weight), w_th)
    tsdf = np.ascontiguousarray(tsdf, dtype=np.float32)
    weight = np.ascontiguousarray(weight, dtype=np.float32)
    if tsdf.shape != weight.shape or tsdf.ndim != 3:
        raise ValueError(f"tsdf and weight must be equal 3-D shapes, got {tsdf.shape} and {weight.shape}")
    if tsdf.size == 0:
        return np.zeros(tsdf.shape, np.float32)
    return _clearance_walled(tsdf, weight, np.float32(w_th), np.float32(w_obs), np.float32(obstacle_max_phi_m),
                             bool(unknown_is_obstacle), float(voxel_m))
