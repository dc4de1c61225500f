"""Axis-aligned voxel grid geometry shared by the map, the ISE extractor and the planners.

Voxel ``(i, j, k)`` (C order, i along x, j along y, k along z) covers
``origin_W + [i, i+1) x [j, j+1) x [k, k+1) * voxel_m``; its centre is
``origin_W + (index + 0.5) * voxel_m``.  Sub-volumes (patches) live on the
same lattice: they are identified by an integer offset into the global grid,
so fusing never resamples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetscan.common.errors import ConfigError


@dataclass(frozen=True)
class GridSpec:
    """Lattice of a dense voxel grid.

    Attributes
    ----------
    origin_W : tuple of 3 float
        World position of the min corner of voxel (0, 0, 0), metres.
    voxel_m : float
        Edge length of a voxel.
    shape : tuple of 3 int
        Number of voxels along x, y, z.
    """

    origin_W: tuple[float, float, float]
    voxel_m: float
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        if not (self.voxel_m > 0 and math.isfinite(self.voxel_m)):
            raise ConfigError(f"voxel size must be > 0, got {self.voxel_m}")
        if len(self.shape) != 3 or any(int(n) <= 0 for n in self.shape):
            raise ConfigError(f"grid shape must be 3 positive ints, got {self.shape}")
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "origin_W", tuple(float(x) for x in self.origin_W))

    @classmethod
    def covering(cls, lo_W, hi_W, voxel_m: float) -> "GridSpec":
        """Smallest grid on the lattice anchored at ``lo_W`` that covers the box [lo, hi]."""
        lo = np.asarray(lo_W, dtype=np.float64)
        hi = np.asarray(hi_W, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ConfigError(f"grid box must satisfy lo < hi, got {lo.tolist()} .. {hi.tolist()}")
        shape = np.maximum(1, np.ceil((hi - lo) / voxel_m - 1e-9)).astype(int)
        return cls(tuple(lo.tolist()), float(voxel_m), tuple(shape.tolist()))

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def origin_array(self) -> np.ndarray:
        return np.asarray(self.origin_W, dtype=np.float64)

    @property
    def upper_W(self) -> np.ndarray:
        """Max corner of the grid, (3,) float64."""
        return self.origin_array + np.asarray(self.shape) * self.voxel_m

    def world_to_index(self, points_W: np.ndarray) -> np.ndarray:
        """Integer voxel index of each point (may be out of bounds).

        Parameters
        ----------
        points_W : (n, 3) float

        Returns
        -------
        (n, 3) int64
        """
        p = np.asarray(points_W, dtype=np.float64)
        return np.floor((p - self.origin_array) / self.voxel_m).astype(np.int64)

    def index_to_center(self, index: np.ndarray) -> np.ndarray:
        """Centre of voxels ``index`` (n, 3) int -> (n, 3) float64."""
        return self.origin_array + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel_m

    def contains_index(self, index: np.ndarray) -> np.ndarray:
        """(n,) bool: index inside the grid."""
        idx = np.asarray(index)
        return np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)

    def sub(self, lo_index, hi_index) -> "GridSpec":
        """Grid of the sub-volume ``[lo_index, hi_index)`` on the same lattice."""
        lo = np.asarray(lo_index, dtype=np.int64)
        hi = np.asarray(hi_index, dtype=np.int64)
        origin = self.origin_array + lo * self.voxel_m
        return GridSpec(tuple(origin.tolist()), self.voxel_m, tuple((hi - lo).tolist()))
