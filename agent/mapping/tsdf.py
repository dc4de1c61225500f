"""Dense TSDF map: projective integration and patch fusion (Sect. V-A, V-C).

Theory of operation
-------------------
The map is two dense float32 arrays and one uint8 array on a
:class:`GridSpec` lattice, in C order, shape ``spec.shape``:

* ``tsdf`` -- truncated signed distance ``phi`` in metres, clipped to
  ``[-truncation_m, +truncation_m]``; positive in front of a surface (free
  side), initial value ``+truncation_m``;
* ``weight`` -- accumulated confidence ``w >= 0``, initial 0;
* ``hits`` -- depth returns whose end point lies in the voxel, saturating at 255
  (beyond the paper, for motion safety; see below), initial 0.

Dense is deliberate: the planners and the ISE extractor sweep whole
neighbourhoods every step, and the volumes of the paper are small enough
(Powerplant, about 75 x 50 x 20 m: 2.9 M voxels at 0.3 m = 26 MB, 78 M voxels
at 0.1 m = 702 MB) at :data:`BYTES_PER_VOXEL` = 9 bytes per voxel.  What holds only
a few frames (a robot's open patch) is a :class:`TsdfWindow`: the same lattice and kernels on a
dense box around those frames, grown as they come.

Integration (Sect. V-A) is projective: every voxel whose centre lies in the
axis-aligned box of the camera frustum (z-depth up to ``max_range_m +
truncation_m``) is projected into the depth image; the pixel is the floor of
the continuous coordinate (``common.geometry``: pixel ``u`` covers
``[u, u+1)``).  With ``d`` the depth at that pixel and ``z_C`` the voxel's
z-depth:

* ``d`` NaN (invalid pixel): no information, the voxel is skipped;
* ``d`` = +inf (nothing within range): when
  ``TsdfConfig.clear_free_space_on_miss``, voxels with ``z_C < max_range_m``
  are observed free (``phi_obs = +truncation_m``), farther ones are skipped;
* finite ``d``: ``sdf = d - z_C`` (projective distance along the optical
  axis); voxels with ``sdf < -truncation_m`` (hidden behind the surface) are
  skipped, the others observe ``phi_obs = min(sdf, truncation_m)``.

The update is the running weighted mean ``phi <- (w phi + dw phi_obs) / (w +
dw)``, ``w <- w + dw`` with the inverse-squared-distance increment of the
paper, ``dw = 1 / z^2``, ``z`` the Euclidean distance from the optical centre
to the voxel centre.  ``z`` is clamped below at one voxel edge: a voxel that
contains (or nearly contains) the camera would otherwise get an unbounded
weight from a single frame and could never be corrected by later frames.

Surface returns (``hits``): a projective TSDF samples each voxel along the one
ray through its centre, so a structure thinner than a voxel that no voxel
centre lies in or close behind leaves no ``phi <= 0`` voxel, and the rays
through the centres near it, which miss it, average it out to a clearly
positive distance (measured on the paper's Powerplant at 0.3 m: a 0.13 x 0.24 m
beam whose nearest voxel centres, 6 cm from it, held ``phi = +0.36 m`` with
weight 1.4; a UAV planned and flew through it).  After the projective update,
every valid pixel's end point (the measured point, at most ``max_range_m``
away) adds one to the ``hits`` of the voxel it lies in, provided that voxel is
observed (``weight > 0``, so ``hits > 0`` implies ``weight > 0`` and a patch
codec that stores observed voxels only loses no return).  The TSDF, the ISEs
and the mesh ignore ``hits``; motion treats voxels with enough of them as
obstacles (``occupancy.free_cells``).

Fusion (Sect. V-C) sums weights and weight-averages distances voxel by voxel,
which is exactly the same update with a sub-volume's ``(phi, w)`` in place of
one frame's ``(phi_obs, dw)``; hence integrating frames into separate patches
and fusing them gives the map that integrating all frames into one map gives
(up to float rounding).  Fusion is commutative exactly (IEEE ``+`` and ``*``
commute) and associative up to rounding.

Rules of this module: no I/O, no clock; numba kernels get validated,
contiguous arrays only (bad input raises :class:`InputDataError` before any
kernel runs).
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass, replace
from typing import Iterable

import numpy as np
from numba import njit, prange

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import voxel_states
from fleetscan.common.config import TsdfConfig
from fleetscan.common.errors import ConfigError, InputDataError, LocalError
from fleetscan.common.geometry import CameraIntrinsics

#: storage cost of the dense layout: float32 tsdf + float32 weight + uint8 hits
BYTES_PER_VOXEL = 9
#: saturation of the per-voxel count of surface returns
MAX_HITS = 255

#: relative tolerance when deciding whether two lattices coincide
_LATTICE_RTOL = 1e-6

#: largest |voxel index| of a lattice origin counted from the world origin, and of a sub-volume's
#: offset in its lattice (2^40 ~ 1.1e12 voxels, 1.1e8 km at 0.1 m: beyond any mission).  Within it a
#: patch's index in a map, ``offset + shift``, stays below 3 * 2^40 (no int64 wrap-around anywhere in
#: the fusion), and float64 rounding of the shift stays below 1e-3 voxel, so the on-lattice test is
#: still decidable.  The patch codec refuses blobs outside it.
MAX_LATTICE_INDEX = 1 << 40
#: cap of ``MAX_LATTICE_INDEX * voxel_m`` so that the difference of two admitted origins is finite
#: whatever the voxel size
_MAX_REACH_M = 2.0 ** 1000
#: absolute tolerance (voxels) of the on-lattice test, before the float64 rounding allowance
_LATTICE_ATOL_VOX = 1e-4


def lattice_reach_m(voxel_m: float) -> float:
    """Largest |coordinate| (metres) a lattice origin may have: ``MAX_LATTICE_INDEX`` voxels, capped."""
    return min(MAX_LATTICE_INDEX * float(voxel_m), _MAX_REACH_M)


@dataclass(frozen=True)
class IntegrationResult:
    """What an integration or a fusion touched.

    Attributes
    ----------
    lo_index, hi_index : (3,) int64
        Half-open index box ``[lo, hi)`` tight around the updated voxels;
        ``lo == hi`` (both zero) when nothing was updated.
    n_voxels_updated : int
    """

    lo_index: np.ndarray
    hi_index: np.ndarray
    n_voxels_updated: int

    @property
    def empty(self) -> bool:
        return self.n_voxels_updated == 0


def _empty_result() -> IntegrationResult:
    return IntegrationResult(np.zeros(3, np.int64), np.zeros(3, np.int64), 0)


def _readonly_view(a: np.ndarray) -> np.ndarray:
    # A view, so that locking it never locks the caller's own array object.
    v = a.view()
    v.flags.writeable = False
    return v


@dataclass(frozen=True, eq=False)
class SubVolume:
    """A box of TSDF voxels on a global lattice (a patch, or a piece of one).

    Attributes
    ----------
    offset_index : (3,) int64
        Index of the box's first voxel in the lattice anchored at ``origin_W``.
    voxel_m : float
        Edge of a voxel.
    origin_W : (3,) float64
        Min corner of voxel (0, 0, 0) of the lattice (the map's grid origin).
    truncation_m : float
        Truncation distance the distances are clipped to.
    tsdf, weight : (nx, ny, nz) float32
        Read-only views; zero-weight voxels carry ``+truncation_m``.  A
        dimension may be 0 (an empty patch).
    hits : (nx, ny, nz) uint8, optional
        Read-only view of the surface-return counts (see the module doc); zeros
        when not given; never > 0 where the weight is 0.
    """

    offset_index: np.ndarray
    voxel_m: float
    origin_W: np.ndarray
    truncation_m: float
    tsdf: np.ndarray
    weight: np.ndarray
    hits: np.ndarray | None = None

    def __post_init__(self) -> None:
        off = np.asarray(self.offset_index)
        if off.shape != (3,) or not np.issubdtype(off.dtype, np.integer):
            raise InputDataError(f"sub-volume offset_index must be (3,) integers, got {off.shape} {off.dtype}")
        org = np.asarray(self.origin_W, dtype=np.float64)
        if org.shape != (3,) or not np.all(np.isfinite(org)):
            raise InputDataError(f"sub-volume origin_W must be 3 finite floats, got {org.tolist()}")
        if not (self.voxel_m > 0 and math.isfinite(self.voxel_m)):
            raise InputDataError(f"sub-volume voxel_m must be > 0, got {self.voxel_m}")
        if not (self.truncation_m > 0 and math.isfinite(self.truncation_m)):
            raise InputDataError(f"sub-volume truncation_m must be > 0, got {self.truncation_m}")
        for name in ("tsdf", "weight"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != np.float32 or a.ndim != 3:
                raise InputDataError(f"sub-volume {name} must be a 3-D float32 array, got "
                                     f"{type(a).__name__} {getattr(a, 'dtype', None)} ndim={getattr(a, 'ndim', None)}")
        if self.tsdf.shape != self.weight.shape:
            raise InputDataError(f"sub-volume tsdf {self.tsdf.shape} and weight {self.weight.shape} differ in shape")
        hits = self.hits
        if hits is None:
            hits = np.zeros(self.tsdf.shape, np.uint8)
        elif not isinstance(hits, np.ndarray) or hits.dtype != np.uint8 or hits.shape != self.tsdf.shape:
            raise InputDataError(f"sub-volume hits must be a uint8 array of shape {self.tsdf.shape}, got "
                                 f"{type(hits).__name__} {getattr(hits, 'dtype', None)} {getattr(hits, 'shape', None)}")
        elif np.any((hits > 0) & ~(self.weight > 0)):
            raise InputDataError("sub-volume has surface returns (hits > 0) in voxels of zero weight")
        object.__setattr__(self, "offset_index", _readonly_view(off.astype(np.int64)))
        object.__setattr__(self, "origin_W", _readonly_view(org.copy()))
        object.__setattr__(self, "voxel_m", float(self.voxel_m))
        object.__setattr__(self, "truncation_m", float(self.truncation_m))
        object.__setattr__(self, "tsdf", _readonly_view(np.ascontiguousarray(self.tsdf)))
        object.__setattr__(self, "weight", _readonly_view(np.ascontiguousarray(self.weight)))
        object.__setattr__(self, "hits", _readonly_view(np.ascontiguousarray(hits)))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.tsdf.shape)  # type: ignore[return-value]

    @property
    def lo_index(self) -> np.ndarray:
        """(3,) int64, first voxel of the box in the lattice."""
        return self.offset_index.copy()

    @property
    def hi_index(self) -> np.ndarray:
        """(3,) int64, one past the last voxel of the box in the lattice."""
        return self.offset_index + np.asarray(self.shape, dtype=np.int64)

    @property
    def n_observed(self) -> int:
        return int(np.count_nonzero(self.weight > 0))


# ---------------------------------------------------------------------------
# numba kernels


@njit(cache=True)
def _scan_depth(depth):
    """Count NaN pixels and illegal pixels (finite <= 0, -inf) of a depth image."""
    n_nan = 0
    n_bad = 0
    h, w = depth.shape
    for v in range(h):
        for u in range(w):
            d = depth[v, u]
            if d != d:
                n_nan += 1
            elif d <= 0.0:
                n_bad += 1
    return n_nan, n_bad


@njit(cache=True)
def _frustum_box_kernel(T_W_C, origin_W, voxel_m, shape, f, cx, cy, width, height, z_far_m):  # pragma: no cover
    """Numba body of :func:`_frustum_index_box` (a numpy version cost ~0.2 ms of small-array overhead)."""
    xs = (-cx / f * z_far_m, (width - cx) / f * z_far_m)
    ys = (-cy / f * z_far_m, (height - cy) / f * z_far_m)
    lo_W = np.empty(3)
    hi_W = np.empty(3)
    for a in range(3):
        # the optical centre is the frustum's apex
        lo_W[a] = T_W_C[a, 3]
        hi_W[a] = T_W_C[a, 3]
    for x in xs:
        for y in ys:
            for a in range(3):
                c = T_W_C[a, 0] * x + T_W_C[a, 1] * y + T_W_C[a, 2] * z_far_m + T_W_C[a, 3]
                lo_W[a] = min(lo_W[a], c)
                hi_W[a] = max(hi_W[a], c)
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for a in range(3):
        rel_lo = (lo_W[a] - origin_W[a]) / voxel_m - 0.5
        rel_hi = (hi_W[a] - origin_W[a]) / voxel_m - 0.5
        lo[a] = int(min(max(math.ceil(rel_lo), 0.0), float(shape[a])))
        hi[a] = int(min(max(math.floor(rel_hi) + 1.0, 0.0), float(shape[a])))
    return lo, hi


@njit(cache=True)
def _touched_box(col_count, col_kmin, col_kmax, nj):  # pragma: no cover - compiled
    """Voxels updated and the tight (i, j, k) box, relative to the kernel's box, from its per-column records."""
    n = 0
    lo = np.array([2 ** 62, 2 ** 62, 2 ** 62], np.int64)
    hi = np.full(3, -1, np.int64)
    for col in range(col_count.shape[0]):
        c = col_count[col]
        if c > 0:
            n += c
            i = col // nj
            j = col - i * nj
            lo[0] = min(lo[0], i)
            hi[0] = max(hi[0], i)
            lo[1] = min(lo[1], j)
            hi[1] = max(hi[1], j)
            lo[2] = min(lo[2], col_kmin[col])
            hi[2] = max(hi[2], col_kmax[col])
    return n, lo, hi + 1


@njit(cache=True)
def _pose_defects(T):  # pragma: no cover - compiled
    """Is the bottom row off ``[0 0 0 1]``, is ``R^T R`` off ``I`` (np.allclose tolerances), and det R."""
    bad_bottom = False
    for a in range(4):
        target = 1.0 if a == 3 else 0.0
        bad_bottom |= abs(T[3, a] - target) > 1e-8 + 1e-5 * target
    bad_ortho = False
    for a in range(3):
        for b in range(3):
            rtr = T[0, a] * T[0, b] + T[1, a] * T[1, b] + T[2, a] * T[2, b]
            target = 1.0 if a == b else 0.0
            bad_ortho |= abs(rtr - target) > 1e-6 + 1e-5 * target
    det = (T[0, 0] * (T[1, 1] * T[2, 2] - T[1, 2] * T[2, 1]) - T[0, 1] * (T[1, 0] * T[2, 2] - T[1, 2] * T[2, 0])
           + T[0, 2] * (T[1, 0] * T[2, 1] - T[1, 1] * T[2, 0]))
    return bad_bottom, bad_ortho, det


@njit(cache=True, inline="always")
def _clip_halfline(a, b, inv_b, k_lo, k_hi):
    """Intersect the real interval [k_lo, k_hi] with {k : a + b k >= 0}; ``inv_b = 1 / b`` (unused if b = 0).

    The slopes ``b`` are the same for every column of a frame, so the caller inverts them once and
    the per-column cost is multiplications (the bounds are widened by a voxel anyway).
    """
    if b > 0.0:
        k = -a * inv_b
        if k > k_lo:
            k_lo = k
    elif b < 0.0:
        k = -a * inv_b
        if k < k_hi:
            k_hi = k
    elif a < 0.0:
        k_hi = -1.0
        k_lo = 1.0
    return k_lo, k_hi


@njit(cache=True, inline="always")
def _safe_inverse(b):
    return 1.0 / b if b != 0.0 else 0.0


def _integrate_kernel_py(tsdf_flat, weight_flat, depth_flat, h, w, nyz, nz, R_C_W, t_C, origin_W, voxel_m,
                        base, lo, hi, focal_px, cx, cy, trunc_m, max_range_m, clear_on_miss,
                        col_count, col_kmin, col_kmax):
    """Projective update of the columns of the box ``[lo, hi)``; compiled as a serial and a parallel twin.

    The map and the image come flattened (C order; ``nyz = ny * nz``) so that the hot loop indexes
    with one precomputed column base instead of three wrap-around-checked indices.  The arrays may
    hold a window of the lattice: array voxel ``(i, j, k)`` is lattice voxel ``base + (i, j, k)``,
    whose centre is computed from the lattice ``origin_W`` (the same float operations as for the
    whole grid, ``base = 0``, so a window holds bit for bit what the whole grid would).

    Each column's run of voxels inside the frustum is processed in three passes over small scratch
    arrays, so that the two arithmetic passes have no branch and no gather and LLVM vectorises them
    (4 doubles / 8 floats a step, including the divisions):

    1. projection (vectorised): z-depth (NaN outside the frustum or the image), pixel index, and the
       ``1/z^2`` weight increment of every voxel;
    2. depth lookup (scalar gather);
    3. update (vectorised): the observation rule as selects, the running weighted mean, and a store
       that writes the old values back where the voxel is not updated.

    The arithmetic is the one of the former single-pass loop (same operations, same order, same
    float64 / float32 types), so the map is bit-identical to it (``tests/test_tsdf.py`` checks it
    against a per-voxel float32 replica).  Measured on 36 Powerplant orbit frames, old and new
    interleaved in one process: 0.1 m 10.2 -> 5.2 ms CPU per frame, 0.3 m 1.5 -> 0.8 ms.
    """
    ni = hi[0] - lo[0]
    nj = hi[1] - lo[1]
    nk = hi[2] - lo[2]
    z_far = max_range_m + trunc_m
    min_dist2 = voxel_m * voxel_m
    # +inf pixels clear voxels with z < z_clear; -1 (no voxel has z <= 0 here) disables clearing
    z_clear = max_range_m if clear_on_miss else -1.0
    w_f = float(w)
    h_f = float(h)
    # Camera-frame step of one voxel along k: a column of voxels is a line in C.
    sx = R_C_W[0, 2] * voxel_m
    sy = R_C_W[1, 2] * voxel_m
    sz = R_C_W[2, 2] * voxel_m
    # slopes of the six frustum half-lines along a column (same for every column)
    inv_b0 = _safe_inverse(sz)
    b2 = focal_px * sx + cx * sz
    b3 = (w - cx) * sz - focal_px * sx
    b4 = focal_px * sy + cy * sz
    b5 = (h - cy) * sz - focal_px * sy
    inv_b2 = _safe_inverse(b2)
    inv_b3 = _safe_inverse(b3)
    inv_b4 = _safe_inverse(b4)
    inv_b5 = _safe_inverse(b5)
    n_cols = ni * nj
    # Columns go in chunks with their own scratch arrays: one allocation per chunk, and the
    # parallel twin's threads never share a buffer.
    n_chunks = min(n_cols, _INTEGRATE_CHUNKS)
    for chunk in prange(n_chunks):
        s_z = np.empty(nk + 3)
        s_dw = np.empty(nk + 3, np.float32)
        s_pix = np.empty(nk + 3, np.int64)
        s_d = np.empty(nk + 3, np.float32)
        s_use = np.empty(nk + 3, np.bool_)
        for col in range(chunk * n_cols // n_chunks, (chunk + 1) * n_cols // n_chunks):
            ci = col // nj
            i = lo[0] + ci
            j = lo[1] + (col - ci * nj)
            cxw = origin_W[0] + (i + base[0] + 0.5) * voxel_m
            cyw = origin_W[1] + (j + base[1] + 0.5) * voxel_m
            czw = origin_W[2] + (lo[2] + base[2] + 0.5) * voxel_m
            x0 = R_C_W[0, 0] * cxw + R_C_W[0, 1] * cyw + R_C_W[0, 2] * czw + t_C[0]
            y0 = R_C_W[1, 0] * cxw + R_C_W[1, 1] * cyw + R_C_W[1, 2] * czw + t_C[1]
            z0 = R_C_W[2, 0] * cxw + R_C_W[2, 1] * cyw + R_C_W[2, 2] * czw + t_C[2]
            # The part of the column inside the frustum is an interval of k: intersect the
            # half-lines of z > 0, z <= z_far and the four image borders (multiplied by z > 0).
            # It is widened by one voxel on each side; the exact tests below decide.
            k_lo = 0.0
            k_hi = nk - 1.0
            k_lo, k_hi = _clip_halfline(z0, sz, inv_b0, k_lo, k_hi)
            k_lo, k_hi = _clip_halfline(z_far - z0, -sz, -inv_b0, k_lo, k_hi)
            k_lo, k_hi = _clip_halfline(focal_px * x0 + cx * z0, b2, inv_b2, k_lo, k_hi)
            k_lo, k_hi = _clip_halfline((w - cx) * z0 - focal_px * x0, b3, inv_b3, k_lo, k_hi)
            k_lo, k_hi = _clip_halfline(focal_px * y0 + cy * z0, b4, inv_b4, k_lo, k_hi)
            k_lo, k_hi = _clip_halfline((h - cy) * z0 - focal_px * y0, b5, inv_b5, k_lo, k_hi)
            count = 0
            kmin = nk
            kmax = -1
            if k_hi >= k_lo - 2.0:
                k_start = max(0, int(math.floor(k_lo)) - 1)
                k_stop = min(nk, int(math.ceil(k_hi)) + 2)
                n_run = k_stop - k_start
                # pass 1: projection
                for q in range(n_run):
                    kk = k_start + q
                    z = z0 + kk * sz
                    x = x0 + kk * sx
                    y = y0 + kk * sy
                    inv_z = 1.0 / z
                    uf = focal_px * x * inv_z + cx
                    vf = focal_px * y * inv_z + cy
                    inside = (z > 0.0) & (z <= z_far) & (uf >= 0.0) & (uf < w_f) & (vf >= 0.0) & (vf < h_f)
                    # NaN z makes pass 3 skip the voxel; the selects keep garbage out of the int casts
                    # (uf, vf >= 0 where inside, so the cast is the floor)
                    s_z[q] = z if inside else np.nan
                    s_pix[q] = int(vf if inside else 0.0) * w + int(uf if inside else 0.0)
                    dist2 = x * x + y * y + z * z
                    dist2 = dist2 if dist2 >= min_dist2 else min_dist2
                    # float32 update: the stored values are float32 anyway, and a float32 divide is cheaper
                    s_dw[q] = np.float32(1.0 / dist2)
                # pass 2: depth lookup
                for q in range(n_run):
                    s_d[q] = depth_flat[s_pix[q]]
                # pass 3: observation rule and running weighted mean (see the module doc):
                # +inf clears below z_clear (min(inf - z, trunc) = trunc), finite d observes
                # min(d - z, trunc) unless the voxel is hidden (d - z < -trunc); NaN d or z: nothing
                tv = tsdf_flat[i * nyz + j * nz + lo[2] + k_start:i * nyz + j * nz + lo[2] + k_stop]
                wv = weight_flat[i * nyz + j * nz + lo[2] + k_start:i * nyz + j * nz + lo[2] + k_stop]
                for q in range(n_run):
                    z = s_z[q]
                    d = s_d[q]
                    sdf = d - z
                    use = (sdf >= -trunc_m) & ((d != np.inf) | (z < z_clear))
                    phi_obs = np.float32(sdf if sdf < trunc_m else trunc_m)
                    dw = s_dw[q]
                    w_old = wv[q]
                    t_old = tv[q]
                    w_new = w_old + dw
                    t_new = (w_old * t_old + dw * phi_obs) / w_new
                    tv[q] = t_new if use else t_old
                    wv[q] = w_new if use else w_old
                    s_use[q] = use
                    count += 1 if use else 0
                if count:
                    q = 0
                    while not s_use[q]:
                        q += 1
                    kmin = k_start + q
                    q = n_run - 1
                    while not s_use[q]:
                        q -= 1
                    kmax = k_start + q
            col_count[col] = count
            col_kmin[col] = kmin
            col_kmax[col] = kmax


@njit(cache=True)
def _hits_kernel(hits_flat, weight_flat, depth, shape, R_W_C, t_W, origin_W, voxel_m, base, focal_px, cx, cy,
                 max_range_m, box):  # pragma: no cover - compiled
    """Add every valid pixel's end point to the ``hits`` of its voxel (observed voxels only, saturating).

    ``box`` (6,) int64 receives the min / max index of the voxels counted (min > max when none);
    returns the number of returns counted.  Serial: two pixels may fall in one voxel.
    """
    h, w = depth.shape
    nx, ny, nz = shape[0], shape[1], shape[2]
    nyz = ny * nz
    inv_f = 1.0 / focal_px
    inv_v = 1.0 / voxel_m
    n = 0
    for a in range(3):
        box[a] = shape[a]
        box[3 + a] = -1
    for r in range(h):
        yn = (r + 0.5 - cy) * inv_f
        for c in range(w):
            d = np.float64(depth[r, c])
            # NaN (invalid) and +inf (nothing within range) are no return
            if not (d > 0.0 and d <= max_range_m):
                continue
            xn = (c + 0.5 - cx) * inv_f
            px = xn * d
            py = yn * d
            # lattice coordinates, then the window's: a difference >= 0 of a float and a smaller integer
            # is exact, so a window counts the voxels the whole grid would
            fi = (R_W_C[0, 0] * px + R_W_C[0, 1] * py + R_W_C[0, 2] * d + t_W[0] - origin_W[0]) * inv_v - base[0]
            fj = (R_W_C[1, 0] * px + R_W_C[1, 1] * py + R_W_C[1, 2] * d + t_W[1] - origin_W[1]) * inv_v - base[1]
            fk = (R_W_C[2, 0] * px + R_W_C[2, 1] * py + R_W_C[2, 2] * d + t_W[2] - origin_W[2]) * inv_v - base[2]
            if not (fi >= 0.0 and fj >= 0.0 and fk >= 0.0 and fi < nx and fj < ny and fk < nz):
                continue
            i = int(fi)
            j = int(fj)
            k = int(fk)
            idx = i * nyz + j * nz + k
            if weight_flat[idx] > 0.0 and hits_flat[idx] < MAX_HITS:
                hits_flat[idx] += 1
                n += 1
                box[0] = min(box[0], i)
                box[1] = min(box[1], j)
                box[2] = min(box[2], k)
                box[3] = max(box[3], i)
                box[4] = max(box[4], j)
                box[5] = max(box[5], k)
    return n


#: column chunks of the integration kernel (each allocates its scratch once; enough for 2-8 threads)
_INTEGRATE_CHUNKS = 64


def _compile_twins_numpy_errors(fn):
    """Serial and parallel compilations of ``fn`` (as ``ise.compile_twins``) with numpy's error model.

    Python's error model checks every float division for zero and raises, a branch that keeps
    LLVM from vectorising the projection and update passes; here a zero z-depth is rejected by
    the frustum test anyway, so the inf it yields is harmless.
    """
    serial = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_serial", fn.__defaults__,
                                fn.__closure__)
    serial.__qualname__ = fn.__qualname__ + "_serial"
    return (njit(cache=True, error_model="numpy")(serial),
            njit(cache=True, parallel=True, error_model="numpy")(fn))


_INTEGRATE = _compile_twins_numpy_errors(_integrate_kernel_py)

#: frustum voxels from which the parallel integration twin runs.  Far above ise.PARALLEL_MIN_WORK:
#: measured on the shared 2-core machine (load 2-4), a prange launch here costs 4-8 ms whenever the
#: second thread must wait for a scheduler tick (0.3 m frame, ~2e4 voxels: 1.0 ms serial, 8.0 ms
#: parallel), and a 0.1 m frame (~4e5 voxels, 7-9 ms serial) ran in 4.5-45 ms in parallel.
INTEGRATE_PARALLEL_MIN_WORK = 2_000_000


@njit(parallel=True, cache=True)
def _fuse_kernel(tsdf, weight, hits, sub_tsdf, sub_weight, sub_hits, with_hits, offset, lo_sub, hi_sub):
    """Fuse the part ``[lo_sub, hi_sub)`` (sub-volume indices) into the map; returns the count fused.

    Surface returns add up, saturating at ``MAX_HITS`` (``with_hits``; else ``hits`` and
    ``sub_hits`` are never read).
    """
    ni = hi_sub[0] - lo_sub[0]
    counts = np.zeros(max(ni, 0), np.int64)
    for a in prange(ni):
        si = lo_sub[0] + a
        mi = si + offset[0]
        c = 0
        for sj in range(lo_sub[1], hi_sub[1]):
            mj = sj + offset[1]
            for sk in range(lo_sub[2], hi_sub[2]):
                w2 = sub_weight[si, sj, sk]
                if not w2 > 0.0:
                    continue
                mk = sk + offset[2]
                w1 = np.float64(weight[mi, mj, mk])
                w = w1 + w2
                tsdf[mi, mj, mk] = (w1 * tsdf[mi, mj, mk] + np.float64(w2) * sub_tsdf[si, sj, sk]) / w
                weight[mi, mj, mk] = w
                h2 = sub_hits[si, sj, sk] if with_hits else 0
                if h2 > 0:
                    hits[mi, mj, mk] = min(np.int64(hits[mi, mj, mk]) + np.int64(h2), MAX_HITS)
                c += 1
        counts[a] = c
    return counts.sum()


# ---------------------------------------------------------------------------
# pure functions


def fuse_into(tsdf: np.ndarray, weight: np.ndarray, sub_tsdf: np.ndarray, sub_weight: np.ndarray,
              offset, hits: np.ndarray | None = None, sub_hits: np.ndarray | None = None) -> IntegrationResult:
    """Fuse a sub-volume into dense arrays in place (Sect. V-C).

    Weights are summed and distances weight-averaged; voxels where the
    sub-volume has zero weight are left untouched (so voxels nobody observed
    keep their initial ``+truncation``).  Surface-return counts add up
    (saturating at ``MAX_HITS``).  The parts of the sub-volume outside the
    arrays are ignored.

    Parameters
    ----------
    tsdf, weight : (nx, ny, nz) float32, C-contiguous, writable
        The destination, modified in place.
    sub_tsdf, sub_weight : (mx, my, mz) float32
    offset : (3,) int
        Index in the destination of the sub-volume's voxel (0, 0, 0); may be
        negative or stick out.
    hits : (nx, ny, nz) uint8, C-contiguous, writable, optional
        The destination's surface-return counts (not fused when omitted).
    sub_hits : (mx, my, mz) uint8, optional
        The sub-volume's (zeros when omitted).

    Returns
    -------
    IntegrationResult
        Destination index box of the clipped overlap (empty if none) and the
        number of voxels that received weight.
    """
    for name, a in (("tsdf", tsdf), ("weight", weight)):
        if not (isinstance(a, np.ndarray) and a.dtype == np.float32 and a.ndim == 3
                and a.flags.c_contiguous and a.flags.writeable):
            raise LocalError(f"destination {name} must be a writable C-contiguous 3-D float32 array")
    if tsdf.shape != weight.shape:
        raise LocalError(f"destination tsdf {tsdf.shape} and weight {weight.shape} differ in shape")
    sub_tsdf = np.asarray(sub_tsdf)
    sub_weight = np.asarray(sub_weight)
    if sub_tsdf.dtype != np.float32 or sub_weight.dtype != np.float32 or sub_tsdf.ndim != 3 \
            or sub_tsdf.shape != sub_weight.shape:
        raise InputDataError(f"sub-volume arrays must be 3-D float32 of equal shape, got "
                             f"{sub_tsdf.dtype}{sub_tsdf.shape} and {sub_weight.dtype}{sub_weight.shape}")
    with_hits = hits is not None and sub_hits is not None
    if hits is not None and not (isinstance(hits, np.ndarray) and hits.dtype == np.uint8
                                 and hits.shape == tsdf.shape and hits.flags.c_contiguous and hits.flags.writeable):
        raise LocalError(f"destination hits must be a writable C-contiguous uint8 array of shape {tsdf.shape}")
    if sub_hits is not None:
        sub_hits = np.asarray(sub_hits)
        if sub_hits.dtype != np.uint8 or sub_hits.shape != sub_tsdf.shape:
            raise InputDataError(f"sub-volume hits must be uint8 of shape {sub_tsdf.shape}, got "
                                 f"{sub_hits.dtype}{sub_hits.shape}")
    if not with_hits:
        # never indexed when with_hits is False; one compiled signature either way
        hits = sub_hits = np.zeros((1, 1, 1), np.uint8)
    off = np.asarray(offset, dtype=np.int64).reshape(3)
    dst_shape = np.asarray(tsdf.shape, np.int64)
    sub_shape = np.asarray(sub_tsdf.shape, np.int64)
    lo_sub = np.clip(-off, 0, sub_shape)
    hi_sub = np.clip(dst_shape - off, 0, sub_shape)
    if np.any(hi_sub <= lo_sub):
        return _empty_result()
    n = int(_fuse_kernel(tsdf, weight, hits, np.ascontiguousarray(sub_tsdf), np.ascontiguousarray(sub_weight),
                         np.ascontiguousarray(sub_hits), with_hits, off, lo_sub, hi_sub))
    if n == 0:
        return _empty_result()
    return IntegrationResult(lo_sub + off, hi_sub + off, n)


def _nonzero_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Tight half-open index box of the True voxels of a 3-D mask, or None."""
    bounds = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(np.any(mask, axis=other))
        if hit.size == 0:
            return None
        bounds.append((hit[0], hit[-1] + 1))
    lo = np.array([b[0] for b in bounds], np.int64)
    hi = np.array([b[1] for b in bounds], np.int64)
    return lo, hi


def _frustum_index_box(spec: GridSpec, intrinsics: CameraIntrinsics, T_W_C: np.ndarray,
                       z_far_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Index box of the voxels whose centre lies in the AABB of the frustum (z-depth <= z_far_m).

    Returns
    -------
    lo, hi : (3,) int64
        Half-open box clipped to the grid.
    """
    return _frustum_box_kernel(T_W_C, spec.origin_array, float(spec.voxel_m), np.asarray(spec.shape, np.int64),
                               float(intrinsics.focal_px), float(intrinsics.cx), float(intrinsics.cy),
                               float(intrinsics.width_px), float(intrinsics.height_px), float(z_far_m))


def _frustum_work(intrinsics: CameraIntrinsics, z_far_m: float, voxel_m: float, n_box_voxels: int) -> int:
    """Voxels the integration kernel visits, estimated: the frustum's volume in voxels, at most the box's.

    The kernel cuts every column to the frustum analytically, so its work is the
    frustum (a pyramid of apex 0 and base the image at ``z_far_m``), not the box.
    """
    base_m2 = intrinsics.width_px * intrinsics.height_px / intrinsics.focal_px ** 2 * z_far_m ** 2
    return min(int(base_m2 * z_far_m / 3.0 / voxel_m ** 3), n_box_voxels)


def _check_pose(T_W_C) -> np.ndarray:
    T = np.asarray(T_W_C, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputDataError(f"T_W_C must be (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise InputDataError("T_W_C is not finite")
    T = np.ascontiguousarray(T)
    # the tolerances of np.allclose(a, b, atol) (atol + 1e-5 |b|), element by element, in one numba
    # call: the numpy version cost ~80 us a frame, a tenth of a 0.3 m integration
    bad_bottom, bad_ortho, det = _pose_defects(T)
    if bad_bottom:
        raise InputDataError(f"T_W_C bottom row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if bad_ortho or det <= 0:
        raise InputDataError("T_W_C rotation is not a proper rotation matrix")
    return T


_ZERO_BASE = np.zeros(3, np.int64)


def _integrate_frame(lattice: GridSpec, config: TsdfConfig, depth_m, intrinsics: CameraIntrinsics, T_W_C,
                     max_range_m: float, storage_for) -> IntegrationResult:
    """Validate a frame and integrate it (module doc) into the storage ``storage_for(lo, hi)`` returns.

    ``storage_for`` receives the frame's lattice box ``[lo, hi)`` (clipped to ``lattice``, not empty)
    and returns ``(tsdf, weight, hits, base)``: C-contiguous arrays holding at least that box, array
    voxel ``v`` being lattice voxel ``base + v``.  Returns the touched box in lattice indices.
    """
    depth = TsdfMap._check_depth(depth_m, intrinsics)
    T = _check_pose(T_W_C)
    if not (max_range_m > 0 and math.isfinite(max_range_m)):
        raise InputDataError(f"max_range_m must be finite and > 0, got {max_range_m}")
    n_nan, n_bad = _scan_depth(depth)
    if n_bad:
        raise InputDataError(f"depth image has {n_bad} pixels <= 0 or -inf (invalid pixels must be NaN)")
    if n_nan == depth.size:
        return _empty_result()
    trunc = config.truncation_m
    lo, hi = _frustum_index_box(lattice, intrinsics, T, max_range_m + trunc)
    if np.any(hi <= lo):
        return _empty_result()
    tsdf, weight, hits, base = storage_for(lo, hi)
    lo_local = lo - base
    hi_local = hi - base
    R_C_W = np.ascontiguousarray(T[:3, :3].T)
    t_C = -R_C_W @ T[:3, 3]
    n_cols = int((hi[0] - lo[0]) * (hi[1] - lo[1]))
    col_count = np.empty(n_cols, np.int64)
    col_kmin = np.empty(n_cols, np.int64)
    col_kmax = np.empty(n_cols, np.int64)
    work = _frustum_work(intrinsics, max_range_m + trunc, lattice.voxel_m, int(np.prod(hi - lo)))
    kernel = _INTEGRATE[1] if work >= INTEGRATE_PARALLEL_MIN_WORK else _INTEGRATE[0]
    h, w = depth.shape
    kernel(tsdf.reshape(-1), weight.reshape(-1), depth.reshape(-1), h, w, tsdf.shape[1] * tsdf.shape[2],
           tsdf.shape[2], R_C_W, t_C, lattice.origin_array, float(lattice.voxel_m), base, lo_local, hi_local,
           float(intrinsics.focal_px), float(intrinsics.cx), float(intrinsics.cy), float(trunc),
           float(max_range_m), bool(config.clear_free_space_on_miss), col_count, col_kmin, col_kmax)
    n, box_lo, box_hi = _touched_box(col_count, col_kmin, col_kmax, int(hi[1] - lo[1]))
    if n == 0:
        return _empty_result()
    box_lo = box_lo + lo
    box_hi = box_hi + lo
    hit_box = np.empty(6, np.int64)
    if _hits_kernel(hits.reshape(-1), weight.reshape(-1), depth, np.asarray(tsdf.shape, np.int64),
                    np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), lattice.origin_array,
                    float(lattice.voxel_m), base, float(intrinsics.focal_px), float(intrinsics.cx),
                    float(intrinsics.cy), float(max_range_m), hit_box):
        # a return may land in a voxel this frame did not update (observed by an earlier one)
        box_lo = np.minimum(box_lo, hit_box[:3] + base)
        box_hi = np.maximum(box_hi, hit_box[3:] + 1 + base)
    return IntegrationResult(box_lo, box_hi, int(n))


# ---------------------------------------------------------------------------
# the map


class _VoxelArrays:
    """The three voxel arrays of a TSDF (``tsdf``, ``weight``, ``hits``) and their config: shared by
    :class:`TsdfMap` (a whole lattice) and :class:`TsdfWindow` (a box of one)."""

    config: TsdfConfig

    def _allocate_arrays(self, shape) -> None:
        self.tsdf = np.full(shape, self.config.truncation_m, dtype=np.float32)
        # np.full, not np.zeros: commit the pages now (as for tsdf) rather than page-faulting them in
        # inside the integration kernel (~20 % of a 0.1 m frame on a fresh map)
        self.weight = np.full(shape, 0.0, dtype=np.float32)
        self.hits = np.full(shape, 0, dtype=np.uint8)

    def _reset_slice(self, sl) -> None:
        """Back to the unobserved state (``+truncation``, weight 0, no return) on the array slice ``sl``."""
        self.tsdf[sl] = self.truncation_m
        self.weight[sl] = 0.0
        self.hits[sl] = 0

    @property
    def truncation_m(self) -> float:
        return self.config.truncation_m

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the three voxel arrays (``BYTES_PER_VOXEL`` per voxel)."""
        return int(self.tsdf.nbytes + self.weight.nbytes + self.hits.nbytes)


class TsdfMap(_VoxelArrays):
    """Dense TSDF map: integration of depth frames and fusion of patches.

    Parameters
    ----------
    spec : GridSpec
        Lattice and extent; ``spec.voxel_m`` must equal ``config.voxel_m``.
    config : TsdfConfig

    Attributes
    ----------
    tsdf : (nx, ny, nz) float32
        Signed distance, metres, in ``[-truncation_m, +truncation_m]``.
    weight : (nx, ny, nz) float32
        Accumulated weight (sum of ``1/z^2`` increments).
    hits : (nx, ny, nz) uint8
        Surface returns counted in each voxel (saturating at ``MAX_HITS``; module doc).
    """

    def __init__(self, spec: GridSpec, config: TsdfConfig):
        self._check_lattice(spec, config)
        self.spec = spec
        self.config = config
        self._allocate_arrays(spec.shape)

    @staticmethod
    def _check_lattice(spec: GridSpec, config: TsdfConfig) -> None:
        if not math.isclose(spec.voxel_m, config.voxel_m, rel_tol=_LATTICE_RTOL):
            raise ConfigError(f"grid voxel {spec.voxel_m} m differs from TsdfConfig.voxel_m {config.voxel_m} m")
        if not np.all(np.abs(spec.origin_array) <= lattice_reach_m(spec.voxel_m)):
            raise ConfigError(f"grid origin {list(spec.origin_W)} must be finite and within {MAX_LATTICE_INDEX} "
                              f"voxels of the world origin")

    # -- integration ------------------------------------------------------

    def integrate(self, depth_m: np.ndarray, intrinsics: CameraIntrinsics, T_W_C: np.ndarray,
                  max_range_m: float) -> IntegrationResult:
        """Integrate one depth frame (projective TSDF, ``1/z^2`` weights; see module doc).

        Parameters
        ----------
        depth_m : (H, W) float32 (float64 accepted)
            z-depth in metres; NaN = invalid pixel, +inf = nothing within range.
        intrinsics : CameraIntrinsics
            Must match the image size.
        T_W_C : (4, 4) float64
            Camera-to-world pose.
        max_range_m : float
            Sensor range; +inf pixels clear up to it, nothing beyond
            ``max_range_m + truncation_m`` is updated.

        Returns
        -------
        IntegrationResult
            Tight box of the updated voxels (and of those whose surface returns changed).

        Raises
        ------
        InputDataError
            Wrong shape or dtype, depth <= 0 or -inf, non-finite or
            non-rigid pose, bad range.
        """
        return _integrate_frame(self.spec, self.config, depth_m, intrinsics, T_W_C, max_range_m, self._storage_for)

    def _storage_for(self, lo: np.ndarray, hi: np.ndarray):
        """The arrays holding the lattice box ``[lo, hi)`` and the lattice index of their voxel (0, 0, 0)."""
        return self.tsdf, self.weight, self.hits, _ZERO_BASE

    @staticmethod
    def _check_depth(depth_m, intrinsics: CameraIntrinsics) -> np.ndarray:
        if not isinstance(intrinsics, CameraIntrinsics):
            raise InputDataError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
        if not isinstance(depth_m, np.ndarray):
            raise InputDataError(f"depth must be a numpy array, got {type(depth_m).__name__}")
        if depth_m.dtype not in (np.float32, np.float64):
            raise InputDataError(f"depth must be float32 metres, got dtype {depth_m.dtype}")
        expected = (intrinsics.height_px, intrinsics.width_px)
        if depth_m.shape != expected:
            raise InputDataError(f"depth shape {depth_m.shape} does not match intrinsics (H, W) = {expected}")
        return np.ascontiguousarray(depth_m, dtype=np.float32)

    # -- queries ----------------------------------------------------------

    def states(self) -> np.ndarray:
        """(nx, ny, nz) uint8 voxel states (``occupancy.UNKNOWN/EMPTY/OCCUPIED``) at ``W_th``."""
        return voxel_states(self.tsdf, self.weight, self.config.w_th)

    def known_mask(self) -> np.ndarray:
        """(nx, ny, nz) bool, ``weight >= W_th``."""
        return self.weight >= self.config.w_th

    def observed_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Tight half-open index box ``(lo, hi)`` (each (3,) int64) of the voxels with weight > 0, or None."""
        return _nonzero_box(self.weight > 0)

    # -- patches ----------------------------------------------------------

    def extract(self, lo_index, hi_index) -> SubVolume:
        """Copy of the box ``[lo_index, hi_index)`` clipped to the grid.

        Raises
        ------
        LocalError
            If the clipped box is empty.
        """
        shape = np.asarray(self.spec.shape, np.int64)
        lo = np.clip(np.asarray(lo_index, np.int64).reshape(3), 0, shape)
        hi = np.clip(np.asarray(hi_index, np.int64).reshape(3), 0, shape)
        if np.any(hi <= lo):
            raise LocalError(f"extract box {np.asarray(lo_index).tolist()}..{np.asarray(hi_index).tolist()} "
                             f"does not intersect the grid {self.spec.shape}")
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        return SubVolume(lo, self.spec.voxel_m, self.spec.origin_array, self.truncation_m,
                         self.tsdf[sl].copy(), self.weight[sl].copy(), self.hits[sl].copy())

    def as_subvolume(self) -> SubVolume:
        """The whole map as a read-only SubVolume sharing this map's memory (no copy)."""
        return SubVolume(np.zeros(3, np.int64), self.spec.voxel_m, self.spec.origin_array,
                         self.truncation_m, self.tsdf, self.weight, self.hits)

    def lattice_offset(self, sub: SubVolume) -> np.ndarray:
        """Index in this map of ``sub``'s voxel (0, 0, 0).

        Raises
        ------
        InputDataError
            If ``sub`` lies on another lattice (voxel size, origin off the
            lattice) or uses another truncation distance, or if its origin or
            offset is more than :data:`MAX_LATTICE_INDEX` voxels out.
        """
        v = self.spec.voxel_m
        if not math.isclose(sub.voxel_m, v, rel_tol=_LATTICE_RTOL):
            raise InputDataError(f"sub-volume voxel {sub.voxel_m} m differs from the map's {v} m")
        if not math.isclose(sub.truncation_m, self.truncation_m, rel_tol=_LATTICE_RTOL):
            raise InputDataError(f"sub-volume truncation {sub.truncation_m} m differs from the map's "
                                 f"{self.truncation_m} m")
        # Both operands are bounded before any arithmetic, so that neither the float shift nor its
        # int64 cast nor the index sum can overflow (an absurd origin used to wrap to INT64_MIN with a
        # RuntimeWarning and fuse nothing).
        reach_m = lattice_reach_m(v)
        if not np.all(np.abs(sub.origin_W) <= reach_m):
            raise InputDataError(f"sub-volume lattice origin {sub.origin_W.tolist()} is more than "
                                 f"{MAX_LATTICE_INDEX} voxels ({reach_m:.3g} m) from the world origin")
        off = sub.offset_index
        if np.any((off < -MAX_LATTICE_INDEX) | (off > MAX_LATTICE_INDEX)):
            raise InputDataError(f"sub-volume offset {off.tolist()} exceeds +-{MAX_LATTICE_INDEX} voxels")
        map_origin = self.spec.origin_array  # bounded by the constructor
        shift = (sub.origin_W - map_origin) / v
        shift_int = np.rint(shift)
        # float64 rounding of the two origins and of their difference, in voxels
        tol = _LATTICE_ATOL_VOX + 4.0 * np.finfo(np.float64).eps * (np.abs(sub.origin_W) + np.abs(map_origin)) / v
        if np.any(np.abs(shift - shift_int) > tol):
            raise InputDataError(f"sub-volume lattice origin {sub.origin_W.tolist()} is not on the map lattice "
                                 f"(origin {list(self.spec.origin_W)}, voxel {v} m)")
        return off + shift_int.astype(np.int64)

    def fuse(self, sub: SubVolume) -> IntegrationResult:
        """Fuse a patch into the map in place (Sect. V-C); parts outside the grid are dropped.

        Returns
        -------
        IntegrationResult
            Map index box of the clipped overlap and the number of voxels fused.
        """
        if not isinstance(sub, SubVolume):
            raise InputDataError(f"fuse expects a SubVolume, got {type(sub).__name__}")
        return fuse_into(self.tsdf, self.weight, sub.tsdf, sub.weight, self.lattice_offset(sub), self.hits, sub.hits)

    # -- whole-map helpers ------------------------------------------------

    def copy(self) -> "TsdfMap":
        out = TsdfMap.__new__(TsdfMap)
        out.spec = self.spec
        out.config = self.config
        out.tsdf = self.tsdf.copy()
        out.weight = self.weight.copy()
        out.hits = self.hits.copy()
        return out

    def reset(self) -> None:
        """Back to the unobserved state (``+truncation``, weight 0), keeping the memory."""
        self._reset_slice(Ellipsis)

    def reset_box(self, lo_index, hi_index) -> None:
        """Reset the voxels of the box ``[lo_index, hi_index)`` (clipped) to the initial state.

        Cheaper than :meth:`reset` for a patch that covers a small part of the grid.
        """
        shape = np.asarray(self.spec.shape, np.int64)
        lo = np.clip(np.asarray(lo_index, np.int64).reshape(3), 0, shape)
        hi = np.clip(np.asarray(hi_index, np.int64).reshape(3), 0, shape)
        self._reset_slice(tuple(slice(a, b) for a, b in zip(lo, hi)))


class TsdfWindow(_VoxelArrays):
    """A TSDF over a box of a lattice, grown to whatever is integrated into it: a robot's open patch.

    A patch holds a few frames (Sect. V-C: 5), so a window of the lattice around their frusta holds
    all of it: memory of the order of a few frustum boxes (about 40 MB at 0.1 m) instead of the
    whole lattice (the paper's Powerplant at 0.1 m: 855 MB), which a :class:`TsdfMap` per open
    patch cost every robot.  The window integrates frames bit for bit as a whole-lattice map would
    (the kernels compute every voxel centre from the lattice origin and the voxel's lattice index)
    and extracts the same sub-volumes.

    Theory of operation: ``dirty`` is the lattice box written since the window was last clean.
    A frame whose box does not fit re-allocates the window around the union of ``dirty`` and the
    frame's box, grown by ``margin_vox`` (so that a moving robot's next frames usually fit) and
    copies the dirty part over; a clean window larger than ``shrink_factor`` times what the next
    frame needs is re-allocated around that frame, so a window never stays larger than its patch
    needs.

    Parameters
    ----------
    lattice : GridSpec
        The map's lattice; the window never extends beyond it.
    config : TsdfConfig
    margin_vox : int
        Voxels added on every side when the window is (re-)allocated.

    Attributes
    ----------
    spec : GridSpec
        The window's own grid (same lattice, origin at voxel ``lo_index``).
    lo_index : (3,) int64
        Lattice index of the window's voxel (0, 0, 0).
    tsdf, weight, hits : arrays of shape ``spec.shape``
        As :class:`TsdfMap`'s.
    """

    shrink_factor = 4

    def __init__(self, lattice: GridSpec, config: TsdfConfig, margin_vox: int = 8):
        if int(margin_vox) != margin_vox or margin_vox < 0:
            raise ConfigError(f"margin_vox must be an int >= 0, got {margin_vox!r}")
        # validates the lattice against the config like a map
        TsdfMap._check_lattice(lattice, config)
        self.lattice = lattice
        self.config = config
        self.margin_vox = int(margin_vox)
        self._dirty_lo: np.ndarray | None = None
        self._dirty_hi: np.ndarray | None = None
        self._allocate(np.zeros(3, np.int64), np.ones(3, np.int64))

    @property
    def dirty_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Lattice box written since the window was last clean (copies), or None."""
        if self._dirty_lo is None:
            return None
        return self._dirty_lo.copy(), self._dirty_hi.copy()

    def _allocate(self, lo: np.ndarray, hi: np.ndarray) -> None:
        v = self.lattice.voxel_m
        origin = self.lattice.origin_array + lo * v
        self.lo_index = np.asarray(lo, np.int64).copy()
        self.spec = GridSpec(tuple(origin.tolist()), v, tuple((hi - lo).tolist()))
        self._allocate_arrays(self.spec.shape)

    def _grown(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = np.asarray(self.lattice.shape, np.int64)
        return np.maximum(lo - self.margin_vox, 0), np.minimum(hi + self.margin_vox, shape)

    def ensure(self, lo_index, hi_index) -> None:
        """Make the window hold the lattice box ``[lo, hi)`` (clipped to the lattice), keeping its data."""
        shape = np.asarray(self.lattice.shape, np.int64)
        lo = np.clip(np.asarray(lo_index, np.int64).reshape(3), 0, shape)
        hi = np.clip(np.asarray(hi_index, np.int64).reshape(3), 0, shape)
        if np.any(hi <= lo):
            return
        w_lo = self.lo_index
        w_hi = self.lo_index + np.asarray(self.spec.shape, np.int64)
        fits = bool(np.all(lo >= w_lo) and np.all(hi <= w_hi))
        if self._dirty_lo is None:
            need_lo, need_hi = self._grown(lo, hi)
            if fits and np.prod(w_hi - w_lo) <= self.shrink_factor * np.prod(need_hi - need_lo):
                return
            self._allocate(need_lo, need_hi)
            return
        if fits:
            return
        old = (self.lo_index, self.tsdf, self.weight, self.hits)
        d_lo, d_hi = self._dirty_lo, self._dirty_hi
        need_lo, need_hi = self._grown(np.minimum(lo, d_lo), np.maximum(hi, d_hi))
        self._allocate(need_lo, need_hi)
        src = tuple(slice(a, b) for a, b in zip(d_lo - old[0], d_hi - old[0]))
        dst = tuple(slice(a, b) for a, b in zip(d_lo - need_lo, d_hi - need_lo))
        self.tsdf[dst] = old[1][src]
        self.weight[dst] = old[2][src]
        self.hits[dst] = old[3][src]

    def _storage_for(self, lo: np.ndarray, hi: np.ndarray):
        self.ensure(lo, hi)
        return self.tsdf, self.weight, self.hits, self.lo_index

    def integrate(self, depth_m: np.ndarray, intrinsics: CameraIntrinsics, T_W_C: np.ndarray,
                  max_range_m: float) -> IntegrationResult:
        """As :meth:`TsdfMap.integrate`; the result's box is in lattice indices."""
        res = _integrate_frame(self.lattice, self.config, depth_m, intrinsics, T_W_C, max_range_m,
                               self._storage_for)
        if res.n_voxels_updated > 0:
            lo, hi = np.asarray(res.lo_index), np.asarray(res.hi_index)
            self._dirty_lo = lo.copy() if self._dirty_lo is None else np.minimum(self._dirty_lo, lo)
            self._dirty_hi = hi.copy() if self._dirty_hi is None else np.maximum(self._dirty_hi, hi)
        return res

    def _local_box(self, lo_index, hi_index) -> tuple[np.ndarray, tuple[slice, ...]]:
        w_lo = self.lo_index
        w_hi = self.lo_index + np.asarray(self.spec.shape, np.int64)
        lo = np.clip(np.asarray(lo_index, np.int64).reshape(3), w_lo, w_hi)
        hi = np.clip(np.asarray(hi_index, np.int64).reshape(3), w_lo, w_hi)
        return lo, tuple(slice(a, b) for a, b in zip(lo - w_lo, np.maximum(hi, lo) - w_lo))

    def extract(self, lo_index, hi_index) -> SubVolume:
        """Copy of the lattice box ``[lo, hi)``, which must lie in the window, as a sub-volume of the lattice.

        Raises
        ------
        LocalError
            If the box is not inside the window (nothing integrated there) or is empty.
        """
        lo = np.asarray(lo_index, np.int64).reshape(3)
        hi = np.asarray(hi_index, np.int64).reshape(3)
        w_lo = self.lo_index
        w_hi = self.lo_index + np.asarray(self.spec.shape, np.int64)
        if np.any(hi <= lo) or np.any(lo < w_lo) or np.any(hi > w_hi):
            raise LocalError(f"extract box {lo.tolist()}..{hi.tolist()} is not inside the window "
                             f"{w_lo.tolist()}..{w_hi.tolist()}")
        _, sl = self._local_box(lo, hi)
        return SubVolume(lo, self.lattice.voxel_m, self.lattice.origin_array, self.truncation_m,
                         self.tsdf[sl].copy(), self.weight[sl].copy(), self.hits[sl].copy())

    def reset_box(self, lo_index, hi_index) -> None:
        """Reset the lattice box ``[lo, hi)`` (clipped to the window); the window is clean once the box
        covers what was written."""
        lo, sl = self._local_box(lo_index, hi_index)
        self._reset_slice(sl)
        if self._dirty_lo is not None:
            hi = np.asarray(hi_index, np.int64).reshape(3)
            if np.all(lo <= self._dirty_lo) and np.all(hi >= self._dirty_hi):
                self._dirty_lo = self._dirty_hi = None


# ---------------------------------------------------------------------------
# pooling onto a coarser lattice (the planner's)


def pool_factor(config: TsdfConfig, planning_voxel_m: float | None) -> int:
    """Voxels of the map per planning voxel along an axis (1: plan on the map itself).

    Raises
    ------
    ConfigError
        If the planning voxel is not a whole multiple (>= 1) of the map's, or exceeds the map's
        truncation distance: the distances are clipped there, so a pooled voxel larger than it could
        not tell free space from the surface (the obstacle rule reads ``phi`` up to 0.87 voxel; measured
        at 0.1 m with 0.4 m planning voxels: every known voxel an obstacle, the robot never left).
    """
    if planning_voxel_m is None:
        return 1
    ratio = float(planning_voxel_m) / float(config.voxel_m)
    f = int(round(ratio))
    if f < 1 or abs(ratio - f) > 1e-6 * max(1.0, ratio):
        raise ConfigError(f"planner.voxel_m = {planning_voxel_m} m must be a whole multiple of the map voxel "
                          f"{config.voxel_m} m (1, 2, 3, ... times)")
    if f > config.truncation_vox + 1e-9:
        raise ConfigError(f"planner.voxel_m = {planning_voxel_m} m exceeds the map's truncation distance "
                          f"{config.truncation_m:g} m (tsdf.truncation_vox = {config.truncation_vox:g} map voxels): "
                          f"at most {int(config.truncation_vox + 1e-9)} map voxels a side")
    return f


def pooled_spec(spec: GridSpec, factor: int) -> GridSpec:
    """The lattice of blocks of ``factor``^3 voxels of ``spec`` (same origin; the last block of an axis may be
    partly outside ``spec``)."""
    shape = tuple(-(-n // factor) for n in spec.shape)
    return GridSpec(spec.origin_W, spec.voxel_m * factor, shape)


def pooled_config(config: TsdfConfig, factor: int) -> TsdfConfig:
    """The TSDF config of a pooled map: the same W_th and truncation distance in metres (the data are
    clipped there; :func:`pool_factor` keeps it at least one pooled voxel)."""
    v = config.voxel_m * factor
    return replace(config, voxel_m=v, truncation_vox=config.truncation_vox / factor)


@njit(parallel=True, cache=True)
def _pool_kernel(tsdf, weight, hits, f, w_th, lo, out_t, out_w, out_h, trunc_out):  # pragma: no cover - compiled
    """Pool the blocks ``lo + (a, b, c)`` of ``f``^3 voxels (see :func:`pooled_map`)."""
    nx, ny, nz = tsdf.shape
    mx, my, mz = out_t.shape
    c0 = (f - 1) // 2
    c1 = f // 2
    for a in prange(mx):
        i0 = (lo[0] + a) * f
        for b in range(my):
            j0 = (lo[1] + b) * f
            for c in range(mz):
                k0 = (lo[2] + c) * f
                # the block's most occupied known voxel, and its returns
                occ_phi = np.inf
                occ_w = 0.0
                nh = 0
                for i in range(i0, min(i0 + f, nx)):
                    for j in range(j0, min(j0 + f, ny)):
                        for k in range(k0, min(k0 + f, nz)):
                            nh += hits[i, j, k]
                            w = weight[i, j, k]
                            phi = tsdf[i, j, k]
                            if w >= w_th and phi <= 0.0 and phi < occ_phi:
                                occ_phi = phi
                                occ_w = w
                out_h[a, b, c] = min(nh, MAX_HITS)
                if occ_phi <= 0.0:
                    out_t[a, b, c] = np.float32(occ_phi)
                    out_w[a, b, c] = np.float32(occ_w)
                    continue
                # otherwise the block's centre: the central voxel (odd f) or the 2^3 central ones (even f)
                sw = 0.0
                swt = 0.0
                n = 0
                for i in range(i0 + c0, i0 + c1 + 1):
                    for j in range(j0 + c0, j0 + c1 + 1):
                        for k in range(k0 + c0, k0 + c1 + 1):
                            ii = min(i, nx - 1)
                            jj = min(j, ny - 1)
                            kk = min(k, nz - 1)
                            w = np.float64(weight[ii, jj, kk])
                            sw += w
                            swt += w * np.float64(tsdf[ii, jj, kk])
                            n += 1
                out_w[a, b, c] = np.float32(sw / n)
                out_t[a, b, c] = np.float32(swt / sw) if sw > 0.0 else np.float32(trunc_out)


def pool_box(tmap: "TsdfMap", factor: int, lo_index, hi_index) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pooled ``(tsdf, weight, hits)`` of the pooled-lattice box ``[lo, hi)`` (clipped), each of its shape."""
    shape = np.asarray(pooled_spec(tmap.spec, factor).shape, np.int64)
    lo = np.clip(np.asarray(lo_index, np.int64).reshape(3), 0, shape)
    hi = np.clip(np.asarray(hi_index, np.int64).reshape(3), 0, shape)
    dims = tuple(int(x) for x in np.maximum(hi - lo, 0))
    out_t = np.empty(dims, np.float32)
    out_w = np.empty(dims, np.float32)
    out_h = np.empty(dims, np.uint8)
    if min(dims) > 0:
        _pool_kernel(tmap.tsdf, tmap.weight, tmap.hits, int(factor), float(tmap.config.w_th), lo, out_t, out_w,
                     out_h, float(tmap.truncation_m))
    return out_t, out_w, out_h


def pooled_map(tmap: "TsdfMap", factor: int) -> "TsdfMap":
    """``tmap`` pooled into blocks of ``factor``^3 voxels (:func:`pooled_spec`, :func:`pooled_config`): a new map.

    A block holding a known occupied voxel (``w >= W_th``, ``phi <= 0``) is occupied: it takes the
    distance and weight of its deepest such voxel.  Any other block takes those of its centre (odd
    ``factor``: the central voxel, whose centre is the block's; even: the 2^3 central voxels, weights
    averaged, distances weight-averaged): what a map integrated at the block's size samples, the
    projective TSDF at its voxel centres with the same ``1/z^2`` weights, so W_th keeps its meaning.
    Occupancy comes first because the fine map's truncation band, a few fine voxels, is thinner than
    a block: a surface block whose centre lies in front of the surface would read empty over a block
    left unknown behind it (measured, before this rule: the ISEs of the layer above the floor were never
    resolved and a small test mission ran to its cap).  With the mean weight of the block instead, blocks
    reaching into a solid's unseen interior stayed unknown likewise.  The surface returns of the whole
    block are summed, as a coarse map counts the end points inside its voxel, so a structure thinner
    than the block still makes it an obstacle.  The truncation distance stays the map's (the data are
    clipped there).
    """
    spec = pooled_spec(tmap.spec, factor)
    out = TsdfMap.__new__(TsdfMap)
    out.spec = spec
    out.config = pooled_config(tmap.config, factor)
    out._allocate_arrays(spec.shape)
    bounds = tmap.observed_bounds()
    if bounds is not None:
        # a block without an observed voxel pools to the unobserved state (the kernel's rule with every
        # weight 0): only the observed box is pooled, which early in a mission is a small part of the map
        lo = np.asarray(bounds[0]) // factor
        hi = -(-np.asarray(bounds[1]) // factor)
        sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
        out.tsdf[sl], out.weight[sl], out.hits[sl] = pool_box(tmap, factor, lo, hi)
    return out


def fuse_maps(maps: Iterable[TsdfMap]) -> TsdfMap:
    """A new map: the fusion of ``maps`` on the grid and config of the first one.

    The others must lie on the same lattice; their parts outside the first
    map's grid are dropped.
    """
    maps = list(maps)
    if not maps:
        raise LocalError("fuse_maps needs at least one map")
    out = maps[0].copy()
    for m in maps[1:]:
        out.fuse(m.as_subvolume())
    return out


__all__ = ["BYTES_PER_VOXEL", "MAX_HITS", "MAX_LATTICE_INDEX", "IntegrationResult", "SubVolume", "TsdfMap", "TsdfWindow",
           "fuse_into", "pool_box", "pool_factor", "pooled_config", "pooled_map", "pooled_spec",
           "fuse_maps", "lattice_reach_m"]
