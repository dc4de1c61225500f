"""Visibility of ISEs from viewpoints and the cluster gain of eq. (1) (Sect. V-B).

Theory of operation
-------------------
``C_q`` is the set of ISEs seen from viewpoint ``q``; the gain of a cluster is
``g(U) = |union of C_q, q in U| / |C|``.  An ISE (a voxel, identified by its
row in ``ise_indices``) is *seen* from a camera at ``p_W`` looking along
``(yaw, pitch)`` (common/geometry.py conventions) when all of:

1. *Range*: the Euclidean distance from ``p_W`` to the ISE voxel centre lies
   in ``[min_range_m, max_range_m]``.  Euclidean distance is never shorter
   than the z-depth the camera measures, so the test is conservative.
2. *FOV*: the centre, expressed in the optical frame (``p_C = R_W_C^T
   (c_W - p_W)``), satisfies ``z > 0``, ``|x| <= z tan(hfov / 2)`` and
   ``|y| <= z tan(vfov / 2)`` (exactly the image rectangle of
   :class:`~fleetscan.common.geometry.CameraIntrinsics`).
3. *Occlusion*: a 3-D DDA (Amanatides & Woo 1987) walks the voxels pierced by
   the segment from ``p_W`` to the ISE centre.  The ray is blocked by any
   voxel strictly between the start voxel and the ISE voxel that is not
   EMPTY: occupied, unknown, or outside the grid (outside = unknown, as in
   agent/mapping/occupancy.py).  The *start voxel* (the one containing the
   camera) is not tested: the viewpoint's own clearance is the generator's
   and the planner's business, and testing it would make a camera that sits
   on a voxel boundary depend on rounding.  The ISE voxel itself is not
   tested (it is EMPTY by definition) and the walk stops on entering it, so
   the unknown neighbour behind an ISE never blocks it.  When the camera is
   inside the ISE voxel, only range and FOV apply.

With ``unknown_occludes=False`` only occupied voxels block (an optimistic
variant, not the paper's).

Every row of ``ise_indices`` is one element of ``C`` (duplicate rows count
twice); ``|C|`` passed to the gain functions is normally ``len(ise_indices)``.
A gain of 0 for every cluster is returned when ``|C| = 0``.

Speed: ISEs are bucketed in a uniform grid of cells of about half the
maximum range (counting sort), so a viewpoint only tests the ISEs in the
cells its range sphere touches; the DDA runs only for candidates that pass
the range and FOV tests.  Viewpoints are processed in parallel (numba
``prange``); each writes its own slice, so the result does not depend on the
thread count.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import EMPTY, OCCUPIED, voxel_states
from fleetscan.common.errors import ConfigError, InputDataError

__all__ = ["visible_ises", "visible_ises_reference", "cluster_gains", "viewpoint_gains", "camera_axes_W"]

#: Upper bound on the number of hash cells; the cell edge grows when the ISE box is huge compared to the range.
_MAX_HASH_CELLS = 1 << 21


# ---------------------------------------------------------------------------
# camera frame


def camera_axes_W(yaw_rad: np.ndarray, pitch_rad: np.ndarray) -> np.ndarray:
    """Optical axes in W of many cameras, vectorised :func:`~fleetscan.common.geometry.rotation_W_C`.

    Parameters
    ----------
    yaw_rad, pitch_rad : (m,) float64

    Returns
    -------
    R_W_C : (m, 3, 3) float64
        Columns are the camera x (right), y (down) and z (forward) axes.
    """
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    forward = np.stack([cy * cp, sy * cp, sp], axis=-1)
    right = np.stack([sy, -cy, np.zeros_like(cy)], axis=-1)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=-1)


# ---------------------------------------------------------------------------
# numba kernels


@nb.njit(cache=True)
def _axis_setup(p_a, origin_a, voxel_m, target_a):
    """Per-axis DDA state: (start index, step, steps left, t of first face crossing, t per voxel)."""
    g = (p_a - origin_a) / voxel_m  # grid coordinate, voxel units
    cur = np.int64(math.floor(g))
    d = (target_a + 0.5) - g
    diff = target_a - cur
    if diff > 0:
        return cur, 1, diff, (cur + 1 - g) / d, 1.0 / d
    if diff < 0:
        return cur, -1, -diff, (g - cur) / -d, -1.0 / d
    return cur, 0, 0, np.inf, np.inf


@nb.njit(cache=True)
def _ray_clear(states, origin, voxel_m, p, ise, unknown_occludes):
    """DDA from point p (3,) to the centre of voxel ise (3,) int; True when nothing blocks (rule above).

    Scalars only: small per-ray array allocations cost more than the walk itself.
    """
    nx, ny, nz = states.shape
    i, si, li, ti, di = _axis_setup(p[0], origin[0], voxel_m, ise[0])
    j, sj, lj, tj, dj = _axis_setup(p[1], origin[1], voxel_m, ise[1])
    k, sk, lk, tk, dk = _axis_setup(p[2], origin[2], voxel_m, ise[2])
    n_left = li + lj + lk
    # Exactly sum |delta index| face crossings lead to the ISE voxel; an axis that has reached its
    # target index is never stepped again (its t is inf), so rounding cannot overshoot the target.
    if li == 0:
        ti = np.inf
    if lj == 0:
        tj = np.inf
    if lk == 0:
        tk = np.inf
    while n_left > 1:
        if ti <= tj and ti <= tk:
            i += si
            li -= 1
            ti = ti + di if li > 0 else np.inf
        elif tj <= tk:
            j += sj
            lj -= 1
            tj = tj + dj if lj > 0 else np.inf
        else:
            k += sk
            lk -= 1
            tk = tk + dk if lk > 0 else np.inf
        n_left -= 1
        if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
            if unknown_occludes:
                return False
            continue
        s = states[i, j, k]
        if s == OCCUPIED or (unknown_occludes and s != EMPTY):
            return False
    # The last crossing enters the ISE voxel, which is never tested.
    return True


@nb.njit(cache=True)
def _in_view(p, R, c, min_r2, max_r2, tan_h, tan_v):
    """Range and FOV test of world point c (3,) for camera p (3,), R_W_C (3, 3)."""
    dx = c[0] - p[0]
    dy = c[1] - p[1]
    dz = c[2] - p[2]
    r2 = dx * dx + dy * dy + dz * dz
    if r2 < min_r2 or r2 > max_r2:
        return False
    z = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
    if z <= 0.0:
        return False
    x = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
    if abs(x) > z * tan_h:
        return False
    y = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
    return abs(y) <= z * tan_v


@nb.njit(cache=True)
def _cell_range(p, cell_lo_W, cell_m, n_cells, max_range_m):
    """Inclusive cell index box (lo (3,), hi (3,)) of the range sphere around p; empty when lo > hi."""
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = max(np.int64(0), np.int64(math.floor((p[a] - max_range_m - cell_lo_W[a]) / cell_m)))
        hi[a] = min(n_cells[a] - 1, np.int64(math.floor((p[a] + max_range_m - cell_lo_W[a]) / cell_m)))
    return lo, hi


@nb.njit(cache=True)
def _cell_far(p, cell_lo_W, cell_m, ci, cj, ck, max_r2):
    """True when the whole cell (ci, cj, ck) lies farther than the maximum range from p."""
    d2 = 0.0
    idx = (ci, cj, ck)
    for a in range(3):
        lo = cell_lo_W[a] + idx[a] * cell_m
        hi = lo + cell_m
        if p[a] < lo:
            d2 += (lo - p[a]) ** 2
        elif p[a] > hi:
            d2 += (p[a] - hi) ** 2
    return d2 > max_r2


@nb.njit(cache=True, parallel=True)
def _visible_kernel(cam_W, R_W_C, ise_idx, ise_c_W, order, cell_start, n_cells, cell_lo_W, cell_m,
                    states, origin, voxel_m, min_r, max_r, tan_h, tan_v, unknown_occludes):
    m = cam_W.shape[0]
    min_r2 = min_r * min_r
    max_r2 = max_r * max_r
    ny_c, nz_c = n_cells[1], n_cells[2]
    # Pass 1: count range/FOV candidates so pass 2 can write into disjoint slices.
    n_cand = np.zeros(m, np.int64)
    for q in nb.prange(m):
        p = cam_W[q]
        R = R_W_C[q]
        lo, hi = _cell_range(p, cell_lo_W, cell_m, n_cells, max_r)
        cnt = 0
        for ci in range(lo[0], hi[0] + 1):
            for cj in range(lo[1], hi[1] + 1):
                for ck in range(lo[2], hi[2] + 1):
                    if _cell_far(p, cell_lo_W, cell_m, ci, cj, ck, max_r2):
                        continue
                    cell = (ci * ny_c + cj) * nz_c + ck
                    for s in range(cell_start[cell], cell_start[cell + 1]):
                        if _in_view(p, R, ise_c_W[order[s]], min_r2, max_r2, tan_h, tan_v):
                            cnt += 1
        n_cand[q] = cnt
    offsets = np.zeros(m + 1, np.int64)
    for q in range(m):
        offsets[q + 1] = offsets[q] + n_cand[q]
    buf = np.empty(offsets[m], np.int64)
    n_vis = np.zeros(m, np.int64)
    # Pass 2: the DDA for the candidates.
    for q in nb.prange(m):
        p = cam_W[q]
        R = R_W_C[q]
        lo, hi = _cell_range(p, cell_lo_W, cell_m, n_cells, max_r)
        w = offsets[q]
        for ci in range(lo[0], hi[0] + 1):
            for cj in range(lo[1], hi[1] + 1):
                for ck in range(lo[2], hi[2] + 1):
                    if _cell_far(p, cell_lo_W, cell_m, ci, cj, ck, max_r2):
                        continue
                    cell = (ci * ny_c + cj) * nz_c + ck
                    for s in range(cell_start[cell], cell_start[cell + 1]):
                        e = order[s]
                        if _in_view(p, R, ise_c_W[e], min_r2, max_r2, tan_h, tan_v):
                            if _ray_clear(states, origin, voxel_m, p, ise_idx[e], unknown_occludes):
                                buf[w] = e
                                w += 1
        n_vis[q] = w - offsets[q]
    indptr = np.zeros(m + 1, np.int64)
    for q in range(m):
        indptr[q + 1] = indptr[q] + n_vis[q]
    ids = np.empty(indptr[m], np.int64)
    for q in range(m):  # a memory copy: not worth a parallel region (each one costs compile time)
        ids[indptr[q]:indptr[q + 1]] = buf[offsets[q]:offsets[q] + n_vis[q]]
    return indptr, ids


@nb.njit(cache=True)
def _union_sizes(indptr, ids, c_indptr, c_members, n_ise):
    k = c_indptr.shape[0] - 1
    stamp = np.zeros(n_ise, np.int64)  # stamp[e] == c + 1 <=> ISE e already counted for cluster c
    sizes = np.zeros(k, np.int64)
    for c in range(k):
        cnt = 0
        for t in range(c_indptr[c], c_indptr[c + 1]):
            q = c_members[t]
            for s in range(indptr[q], indptr[q + 1]):
                e = ids[s]
                if stamp[e] != c + 1:
                    stamp[e] = c + 1
                    cnt += 1
        sizes[c] = cnt
    return sizes


# ---------------------------------------------------------------------------
# validation


def _check_inputs(cam_positions_W, yaw_rad, pitch_rad, ise_indices, tsdf, weight, w_th, spec,
                  hfov_rad, vfov_rad, min_range_m, max_range_m):
    if not isinstance(spec, GridSpec):
        raise ConfigError(f"spec must be a GridSpec, got {type(spec).__name__}")
    p = np.ascontiguousarray(cam_positions_W, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputDataError(f"cam_positions_W must be (m, 3), got shape {p.shape}")
    m = p.shape[0]
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    pitch = np.asarray(pitch_rad, dtype=np.float64)
    if yaw.shape != (m,) or pitch.shape != (m,):
        raise InputDataError(f"yaw_rad and pitch_rad must be ({m},), got {yaw.shape} and {pitch.shape}")
    if not (np.isfinite(p).all() and np.isfinite(yaw).all() and np.isfinite(pitch).all()):
        raise InputDataError("camera positions / yaw / pitch contain non-finite values")
    ise = np.asarray(ise_indices)
    if ise.ndim != 2 or ise.shape[1] != 3:
        raise InputDataError(f"ise_indices must be (n, 3), got shape {ise.shape}")
    if ise.size and not np.issubdtype(ise.dtype, np.integer):
        raise InputDataError(f"ise_indices must be integer voxel indices, got dtype {ise.dtype}")
    ise = np.ascontiguousarray(ise, dtype=np.int64)
    if ise.shape[0] and not spec.contains_index(ise).all():
        bad = int(np.flatnonzero(~spec.contains_index(ise))[0])
        raise InputDataError(f"ISE {bad} index {ise[bad].tolist()} is outside the grid {spec.shape}")
    tsdf = np.asarray(tsdf)
    weight = np.asarray(weight)
    if tsdf.shape != spec.shape or weight.shape != spec.shape:
        raise InputDataError(f"tsdf {tsdf.shape} and weight {weight.shape} must have the grid shape {spec.shape}")
    if not (w_th > 0 and math.isfinite(w_th)):
        raise ConfigError(f"w_th must be a finite positive weight, got {w_th}")
    if not (0 < hfov_rad < math.pi and 0 < vfov_rad < math.pi):
        raise ConfigError(f"FOV must be in (0, pi) rad, got {hfov_rad} x {vfov_rad}")
    if not (0 <= min_range_m < max_range_m and math.isfinite(max_range_m)):
        raise ConfigError(f"range must satisfy 0 <= min < max < inf, got [{min_range_m}, {max_range_m}]")
    return p, yaw, pitch, ise, tsdf, weight


def _spatial_hash(ise_c_W: np.ndarray, max_range_m: float, voxel_m: float):
    """Counting-sort buckets of ISE centres: (order (n,), cell_start (ncell+1,), n_cells (3,), lo_W (3,), cell_m)."""
    lo = ise_c_W.min(axis=0) - 0.5 * voxel_m
    extent = ise_c_W.max(axis=0) + 0.5 * voxel_m - lo
    # Half the range: the touched cell box is ~5^3 cells of r^3 / 8, i.e. ~3.7x the sphere volume.
    cell_m = max(0.5 * max_range_m, voxel_m)
    while np.prod(np.floor(extent / cell_m) + 1) > _MAX_HASH_CELLS:
        cell_m *= 2.0
    n_cells = (np.floor(extent / cell_m) + 1).astype(np.int64)
    cidx = np.minimum(np.floor((ise_c_W - lo) / cell_m).astype(np.int64), n_cells - 1)
    flat = (cidx[:, 0] * n_cells[1] + cidx[:, 1]) * n_cells[2] + cidx[:, 2]
    order = np.argsort(flat, kind="stable")
    cell_start = np.searchsorted(flat[order], np.arange(int(np.prod(n_cells)) + 1))
    return order.astype(np.int64), cell_start.astype(np.int64), n_cells, lo, float(cell_m)


# ---------------------------------------------------------------------------
# public API


def visible_ises(cam_positions_W: np.ndarray, yaw_rad: np.ndarray, pitch_rad: np.ndarray,
                 ise_indices: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, w_th: float, spec: GridSpec,
                 hfov_rad: float, vfov_rad: float, min_range_m: float, max_range_m: float, *,
                 unknown_occludes: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """ISEs seen from each viewpoint, as CSR lists (rule in the module docstring).

    Parameters
    ----------
    cam_positions_W : (m, 3) float64
        Optical centres in the world frame, metres.
    yaw_rad, pitch_rad : (m,) float64
        Viewing direction (common/geometry.py: yaw about +z from +x, pitch positive up).
    ise_indices : (n, 3) int
        Voxel index of every ISE in ``spec``; row ``e`` is ISE id ``e``.
    tsdf, weight : (nx, ny, nz) float32
        Current map on ``spec``.
    w_th : float
        Known / unknown weight threshold.
    spec : GridSpec
    hfov_rad, vfov_rad : float
        Full horizontal / vertical field of view.
    min_range_m, max_range_m : float
        Sensing range (Euclidean distance to the ISE voxel centre).
    unknown_occludes : bool
        Paper rule (True): unknown voxels block rays like occupied ones.

    Returns
    -------
    indptr : (m + 1,) int64
    ise_ids : (nnz,) int64
        ``ise_ids[indptr[q]:indptr[q + 1]]`` = sorted ids of the ISEs seen from viewpoint ``q``.
    """
    p, yaw, pitch, ise, tsdf, weight = _check_inputs(cam_positions_W, yaw_rad, pitch_rad, ise_indices, tsdf,
                                                     weight, w_th, spec, hfov_rad, vfov_rad, min_range_m,
                                                     max_range_m)
    m = p.shape[0]
    if m == 0 or ise.shape[0] == 0:
        return np.zeros(m + 1, np.int64), np.empty(0, np.int64)
    states = voxel_states(tsdf, weight, w_th)
    R = np.ascontiguousarray(camera_axes_W(yaw, pitch))
    ise_c_W = spec.index_to_center(ise)
    order, cell_start, n_cells, cell_lo_W, cell_m = _spatial_hash(ise_c_W, max_range_m, spec.voxel_m)
    indptr, ids = _visible_kernel(p, R, ise, ise_c_W, order, cell_start, n_cells, cell_lo_W, cell_m, states,
                                  spec.origin_array, float(spec.voxel_m), float(min_range_m), float(max_range_m),
                                  math.tan(hfov_rad / 2.0), math.tan(vfov_rad / 2.0), bool(unknown_occludes))
    # Rows come out in hash-cell order; sorting here rather than in the kernel saves ~7 s of numba
    # compile time (np.sort) for ~1 ms of numpy at nnz ~ 2e4.
    rows = np.repeat(np.arange(m, dtype=np.int64), np.diff(indptr))
    ids = ids[np.argsort(rows * ise.shape[0] + ids, kind="stable")]
    return indptr, ids


def _check_csr(indptr: np.ndarray, ise_ids: np.ndarray, n_ise: int) -> tuple[np.ndarray, np.ndarray]:
    indptr = np.ascontiguousarray(indptr, dtype=np.int64)
    ise_ids = np.ascontiguousarray(ise_ids, dtype=np.int64)
    if indptr.ndim != 1 or indptr.size < 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0) \
            or indptr[-1] != ise_ids.size:
        raise InputDataError("indptr must be a non-decreasing (m + 1,) array from 0 to len(ise_ids)")
    if int(n_ise) < 0:
        raise InputDataError(f"n_ise must be >= 0, got {n_ise}")
    if ise_ids.size and (ise_ids.min() < 0 or ise_ids.max() >= n_ise):
        raise InputDataError(f"ise_ids must lie in [0, n_ise = {n_ise})")
    return indptr, ise_ids


def cluster_gains(indptr: np.ndarray, ise_ids: np.ndarray, clusters: list[np.ndarray], n_ise: int) -> np.ndarray:
    """Gain of eq. (1): ``g(U) = |union of C_q for q in U| / |C|``.

    Parameters
    ----------
    indptr : (m + 1,) int64
    ise_ids : (nnz,) int64
        Visibility lists from :func:`visible_ises`.
    clusters : list of (s_k,) int
        Viewpoint indices per cluster.
    n_ise : int
        ``|C|``, the total number of ISEs.

    Returns
    -------
    gain : (k,) float64
        In [0, 1]; all zero when ``n_ise == 0`` (nothing left to see).
    """
    indptr, ise_ids = _check_csr(indptr, ise_ids, n_ise)
    m = indptr.size - 1
    sizes = np.array([np.asarray(c).size for c in clusters], dtype=np.int64)
    c_indptr = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    c_members = (np.concatenate([np.asarray(c).ravel() for c in clusters]) if clusters
                 else np.empty(0)).astype(np.int64)
    if c_members.size and (c_members.min() < 0 or c_members.max() >= m):
        raise InputDataError(f"cluster members must be viewpoint indices in [0, {m})")
    if n_ise == 0:
        return np.zeros(len(clusters))
    return _union_sizes(indptr, ise_ids, c_indptr, c_members, int(n_ise)) / float(n_ise)


def viewpoint_gains(indptr: np.ndarray, ise_ids: np.ndarray, n_ise: int) -> np.ndarray:
    """Gain of each single viewpoint, ``|C_q| / |C|``.

    Parameters
    ----------
    indptr : (m + 1,) int64
    ise_ids : (nnz,) int64
    n_ise : int

    Returns
    -------
    gain : (m,) float64
    """
    indptr, _ = _check_csr(indptr, ise_ids, n_ise)
    if n_ise == 0:
        return np.zeros(indptr.size - 1)
    return np.diff(indptr) / float(n_ise)


# ---------------------------------------------------------------------------
# brute-force reference (tests)


def _segment_blocked_reference(blocking: np.ndarray, origin: np.ndarray, voxel_m: float,
                               p: np.ndarray, ise: np.ndarray, outside_blocks: bool) -> bool:
    """Exact slab test of every voxel in the segment's box (padded by one voxel) against the segment."""
    g0 = (p - origin) / voxel_m
    g1 = ise + 0.5
    start = np.floor(g0).astype(np.int64)
    lo = np.minimum(start, ise) - 1
    hi = np.maximum(start, ise) + 1
    ii, jj, kk = np.meshgrid(*[np.arange(lo[a], hi[a] + 1) for a in range(3)], indexing="ij")
    vox = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
    d = g1 - g0
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (vox - g0) / d
        t1 = (vox + 1 - g0) / d
    t_lo = np.minimum(t0, t1)
    t_hi = np.maximum(t0, t1)
    # Axes with no motion: the segment is inside the slab for all t or for none.
    still = d == 0
    inside = (vox <= g0) & (g0 < vox + 1)
    t_lo = np.where(still, np.where(inside, -np.inf, np.inf), t_lo)
    t_hi = np.where(still, np.where(inside, np.inf, -np.inf), t_hi)
    enter = np.maximum(t_lo.max(axis=1), 0.0)
    leave = np.minimum(t_hi.min(axis=1), 1.0)
    pierced = leave - enter > 1e-9
    pierced &= ~np.all(vox == start, axis=1) & ~np.all(vox == ise, axis=1)
    vox = vox[pierced]
    in_grid = np.all((vox >= 0) & (vox < np.asarray(blocking.shape)), axis=1)
    if outside_blocks and not in_grid.all():
        return True
    v = vox[in_grid]
    return bool(blocking[v[:, 0], v[:, 1], v[:, 2]].any())


def visible_ises_reference(cam_positions_W, yaw_rad, pitch_rad, ise_indices, tsdf, weight, w_th, spec,
                           hfov_rad, vfov_rad, min_range_m, max_range_m, *, unknown_occludes=True):
    """Brute-force twin of :func:`visible_ises` for tests: every (viewpoint, ISE) pair, no hash, no DDA.

    The occlusion test intersects the segment with every voxel of its
    bounding box (slab method) instead of walking it, so it checks the DDA
    independently of its stepping logic.  Same arguments and returns as
    :func:`visible_ises`; pure numpy, slow.
    """
    p, yaw, pitch, ise, tsdf, weight = _check_inputs(cam_positions_W, yaw_rad, pitch_rad, ise_indices, tsdf,
                                                     weight, w_th, spec, hfov_rad, vfov_rad, min_range_m,
                                                     max_range_m)
    states = voxel_states(tsdf, weight, w_th)
    blocking = (states != EMPTY) if unknown_occludes else (states == OCCUPIED)
    c_W = spec.index_to_center(ise)
    rows: list[np.ndarray] = []
    for q in range(p.shape[0]):
        R = np.asarray(camera_axes_W(yaw[q:q + 1], pitch[q:q + 1])[0])
        d_W = c_W - p[q]
        r = np.linalg.norm(d_W, axis=1)
        pc = d_W @ R  # rows are (x, y, z) in the optical frame
        ok = (r >= min_range_m) & (r <= max_range_m) & (pc[:, 2] > 0)
        ok &= (np.abs(pc[:, 0]) <= pc[:, 2] * math.tan(hfov_rad / 2))
        ok &= (np.abs(pc[:, 1]) <= pc[:, 2] * math.tan(vfov_rad / 2))
        seen = [e for e in np.flatnonzero(ok)
                if not _segment_blocked_reference(blocking, spec.origin_array, spec.voxel_m, p[q], ise[e],
                                                  unknown_occludes)]
        rows.append(np.asarray(seen, dtype=np.int64))
    indptr = np.concatenate([[0], np.cumsum([r.size for r in rows])]).astype(np.int64)
    ids = np.concatenate(rows).astype(np.int64) if rows else np.empty(0, np.int64)
    return indptr, ids
