"""Surface mesh of a TSDF map: masked marching cubes at phi = 0 (Sect. V-A).

Which voxels take part
----------------------
A cube of 8 neighbouring voxel centres yields triangles only when all 8
voxels have ``weight >= min_weight``.  Without that mask marching cubes
finds a false surface at the back of the truncation band (observed ``phi ~
-truncation`` next to never-observed ``+truncation``) and at the edge of
observed space.  scikit-image (0.26) tests ``mask`` at a cube's *far*
corner ``(i+1, j+1, k+1)``, so the 8-corner test of the cube with origin
``(i, j, k)`` is written at ``(i+1, j+1, k+1)``.

On top of that, faces that have a vertex on an edge whose two end voxels
are both clipped (``|phi| >= truncation``, e.g. ``+truncation`` in front of
a foreground object next to ``-truncation`` behind a background one at a
depth discontinuity) are removed: such a sign change is no zero crossing
inside the band, and its interpolated position is meaningless.

Why the default is ``TsdfConfig.mesh_min_weight`` (small) and not ``W_th``
--------------------------------------------------------------------------
``W_th`` only gates known/unknown for the ISE extractor and the planners.
With the ``1/z^2`` weight increment a surface seen from 4-5 m gains only
0.04-0.06 per frame, so after a handful of frames it is still below ``W_th
= 0.3`` although its distance estimate is already good.  Measured on a
fixed-pose scan of a Powerplant run, cutting the mesh at ``W_th`` lost about
20 points of surface coverage.  Synthetic reproduction
(``benchmarks/open3d_peer.py --coverage``: 5 frames from one pose, walls at
2, 3.5 and 5 m, voxel 0.1 m, coverage = fraction of the analytic surface
within half a voxel diagonal of the mesh): 100 % at min_weight 0.01, 66.7 %
at 0.3 -- the 5 m wall (weight 5 / 25 = 0.2) vanishes entirely.
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.tsdf import SubVolume, TsdfMap
from fleetscan.common.config import TsdfConfig
from fleetscan.common.errors import LocalError

#: a voxel counts as clipped when |phi| >= (1 - _CLIP_RTOL) * truncation
_CLIP_RTOL = 1e-4


def _unpack(source):
    """(tsdf, weight, origin_W of voxel (0,0,0)'s min corner, voxel_m, truncation_m, default min weight)."""
    if isinstance(source, TsdfMap):
        return (source.tsdf, source.weight, source.spec.origin_array, source.spec.voxel_m,
                source.truncation_m, source.config.mesh_min_weight)
    if isinstance(source, SubVolume):
        origin = source.origin_W + source.offset_index * source.voxel_m
        return source.tsdf, source.weight, origin, source.voxel_m, source.truncation_m, TsdfConfig.mesh_min_weight
    if isinstance(source, tuple) and len(source) == 4 and isinstance(source[2], GridSpec):
        tsdf, weight, spec, trunc = source
        tsdf = np.asarray(tsdf, np.float32)
        weight = np.asarray(weight, np.float32)
        if tsdf.shape != spec.shape or weight.shape != spec.shape:
            raise LocalError(f"tsdf {tsdf.shape} / weight {weight.shape} do not match grid {spec.shape}")
        return tsdf, weight, spec.origin_array, spec.voxel_m, float(trunc), TsdfConfig.mesh_min_weight
    raise LocalError("extract_mesh expects a TsdfMap, a SubVolume or (tsdf, weight, GridSpec, truncation_m)")


def cube_mask(weight: np.ndarray, min_weight: float) -> np.ndarray:
    """Marching-cubes mask in scikit-image's far-corner convention.

    Parameters
    ----------
    weight : (nx, ny, nz) float32
    min_weight : float

    Returns
    -------
    mask : (nx, ny, nz) bool
        ``mask[i+1, j+1, k+1]`` is True iff the 8 voxels ``(i..i+1, j..j+1,
        k..k+1)`` all have ``weight >= min_weight``; ``mask[0, :, :]`` etc.
        are False.
    """
    ok = weight >= min_weight
    cube = (ok[:-1, :-1, :-1] & ok[1:, :-1, :-1] & ok[:-1, 1:, :-1] & ok[:-1, :-1, 1:]
            & ok[1:, 1:, :-1] & ok[1:, :-1, 1:] & ok[:-1, 1:, 1:] & ok[1:, 1:, 1:])
    mask = np.zeros(weight.shape, dtype=bool)
    mask[1:, 1:, 1:] = cube
    return mask


def _faces_on_clipped_edges(verts_idx: np.ndarray, faces: np.ndarray, tsdf: np.ndarray,
                            truncation_m: float) -> np.ndarray:
    """(n_faces,) bool: the face has a vertex on an edge whose two end voxels are both clipped."""
    base = np.floor(verts_idx).astype(np.int64)
    frac = verts_idx - base
    # The vertex lies on a lattice edge: the axis with a fractional part is the edge direction.
    axis = np.argmax(frac, axis=1)
    dims = np.asarray(tsdf.shape, np.int64)
    base = np.minimum(base, dims - 1)
    far = base.copy()
    rows = np.arange(len(base))
    far[rows, axis] = np.minimum(far[rows, axis] + 1, dims[axis] - 1)
    limit = (1.0 - _CLIP_RTOL) * truncation_m
    a = np.abs(tsdf[base[:, 0], base[:, 1], base[:, 2]]) >= limit
    b = np.abs(tsdf[far[:, 0], far[:, 1], far[:, 2]]) >= limit
    bad_vertex = a & b
    return bad_vertex[faces].any(axis=1)


def extract_mesh(source, min_weight: float | None = None, lo_index=None, hi_index=None) -> trimesh.Trimesh:
    """Triangle mesh of the zero level set, in world coordinates.

    Parameters
    ----------
    source : TsdfMap, SubVolume or tuple (tsdf, weight, GridSpec, truncation_m)
    min_weight : float, optional
        Weight every corner of a cube needs; default
        ``TsdfConfig.mesh_min_weight`` (the map's config for a TsdfMap).
    lo_index, hi_index : (3,) int, optional
        Restrict to the voxel box ``[lo, hi)`` (indices of ``source``'s arrays).

    Returns
    -------
    trimesh.Trimesh
        Vertices (n, 3) float64 in metres (world frame), faces (m, 3) int64;
        empty when there is no masked zero crossing.
    """
    tsdf, weight, origin_W, voxel_m, trunc_m, default_w = _unpack(source)
    if min_weight is None:
        min_weight = default_w
    if not min_weight > 0:
        raise LocalError(f"min_weight must be > 0, got {min_weight}")
    shape = np.asarray(tsdf.shape, np.int64)
    lo = np.zeros(3, np.int64) if lo_index is None else np.clip(np.asarray(lo_index, np.int64).reshape(3), 0, shape)
    hi = shape.copy() if hi_index is None else np.clip(np.asarray(hi_index, np.int64).reshape(3), 0, shape)
    empty = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64), process=False)
    if np.any(hi - lo < 2):
        return empty
    sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    vol = np.asarray(tsdf[sl], np.float32)
    if not vol.flags.writeable:
        vol = vol.copy()  # scikit-image's Cython kernel refuses read-only buffers (SubVolume arrays)
    mask = cube_mask(np.asarray(weight[sl]), min_weight)
    if not mask.any():
        return empty
    if not (vol.min() <= 0.0 <= vol.max()):
        return empty  # scikit-image raises ValueError when the level is outside the data range
    try:
        verts, faces, _, _ = marching_cubes(vol, level=0.0, mask=mask, allow_degenerate=False)
    except RuntimeError as exc:
        # "No surface found at the given iso value": no zero crossing inside the mask.
        if "No surface found" not in str(exc):
            raise
        return empty
    if len(faces) == 0:
        return empty
    drop = _faces_on_clipped_edges(verts, faces, vol, trunc_m)
    faces = faces[~drop]
    if len(faces) == 0:
        return empty
    used = np.unique(faces)
    remap = np.full(len(verts), -1, np.int64)
    remap[used] = np.arange(len(used))
    verts_W = origin_W + (verts[used].astype(np.float64) + lo + 0.5) * voxel_m
    return trimesh.Trimesh(vertices=verts_W, faces=remap[faces], process=False)


def mesh_to_ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Binary PLY of a mesh (pure; no file system)."""
    return trimesh.exchange.ply.export_ply(mesh, encoding="binary")


def write_ply(mesh: trimesh.Trimesh, path: str) -> None:
    """Write a mesh as binary PLY to ``path`` (thin I/O adapter over :func:`mesh_to_ply_bytes`)."""
    data = mesh_to_ply_bytes(mesh)
    with open(path, "wb") as fh:
        fh.write(data)


__all__ = ["cube_mask", "extract_mesh", "mesh_to_ply_bytes", "write_ply"]
