"""Voxel states and free-space clearance derived from a TSDF (Sect. III, V-A).

A voxel is *known* when its weight reaches W_th; a known voxel is
*occupied* when phi <= 0 and *empty* when phi > 0.  Voxels outside the grid
are unknown.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

UNKNOWN = np.uint8(0)
EMPTY = np.uint8(1)
OCCUPIED = np.uint8(2)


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
                unknown_is_obstacle: bool = True) -> np.ndarray:
    """Distance from each voxel centre to the nearest non-free voxel centre.

    Non-free means occupied, or unknown when ``unknown_is_obstacle`` (the
    planners only fly through known free space).  The grid border counts as
    an obstacle: what lies outside is unknown.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32
    w_th, voxel_m : float

    Returns
    -------
    clearance : (nx, ny, nz) float32, metres (0 in non-free voxels).
    """
    known = weight >= w_th
    free = known & (tsdf > 0) if unknown_is_obstacle else ~(known & (tsdf <= 0))
    padded = np.pad(free, 1, constant_values=False)
    dist = ndimage.distance_transform_edt(padded, sampling=voxel_m)
    return dist[1:-1, 1:-1, 1:-1].astype(np.float32)
