"""Voxel states and free-space clearance derived from a TSDF (Sect. III, V-A).

A voxel is *known* when its weight reaches W_th; a known voxel is
*occupied* when phi <= 0 and *empty* when phi > 0.  Voxels outside the grid
are unknown.
"""

from __future__ import annotations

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
    Serial on purpose: the mission shares 2 cores with the camera's threads
    (re-measured for issue 3: a prange version over lines was 0.6-0.8x as
    fast as this one on the loaded 2-core machine, identical results).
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
                unknown_is_obstacle: bool = True, obstacle_min_weight: float | None = None) -> np.ndarray:
    """Distance from each voxel centre to the nearest non-free voxel centre.

    Non-free means occupied, or unknown when ``unknown_is_obstacle`` (the
    planners only fly through known free space).  The grid border counts as
    an obstacle: what lies outside is unknown.  Occupied means ``phi <= 0``
    with a weight of at least ``min(obstacle_min_weight, w_th)`` (default
    ``w_th``): for motion through unknown space, any evidence of a surface is
    an obstacle, also below the completeness threshold.

    An exact separable squared EDT in numba (Felzenszwalb & Huttenlocher), not
    scipy's ``distance_transform_edt``, which also builds the feature transform
    the planner does not need: measured 0.018 s vs 0.096 s on a 157 x 85 x 37
    observed box of a Powerplant mission, equal on every voxel (tests compare
    with scipy).

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th, voxel_m : float
    unknown_is_obstacle : bool
    obstacle_min_weight : float, optional

    Returns
    -------
    clearance : (nx, ny, nz) float32, metres (0 in non-free voxels).
    """
    known = weight >= w_th
    w_obs = w_th if obstacle_min_weight is None else min(float(obstacle_min_weight), w_th)
    free = known & (tsdf > 0) if unknown_is_obstacle else ~((weight >= w_obs) & (tsdf <= 0))
    return (np.sqrt(_squared_edt_walled(np.ascontiguousarray(free))) * voxel_m).astype(np.float32)
