"""Simulated stereo depth camera and odometry drift (Sect. VII-2).

The camera casts one ray through the centre of every pixel (conventions of
:mod:`fleetscan.common.geometry`) against the scene's render mesh and returns
the z-depth along the optical axis:

* a first hit with z-depth in ``[min_range_m, max_range_m]`` is a measurement;
* a first hit nearer than ``min_range_m`` is ``NaN`` (the stereo rig cannot
  match it, and it hides everything behind it);
* a first hit beyond ``max_range_m``, or no hit, is ``+inf`` (free up to the
  maximum range).

Zero is never returned.  Stereo noise follows the paper: per-pixel Gaussian
noise with ``sigma(z) = |e_d| z^2 / (f B)``, then a box blur of the depth map
(normalised over valid pixels), then the range rules again.

Ray casting goes through a small backend protocol.  Every
:class:`RaycastBackend` is handed camera-frame rays scaled to ``z_C = 1`` and
rotated into the world, so the ray parameter ``t`` of the first hit *is* the
z-depth and no per-pixel normalisation is needed.  A
:class:`PinholeRaycastBackend` gets the pose and the intrinsics instead and
makes the pixel rays itself.

Default: :class:`RasterBackend` (``"raster"``), an exact first-hit caster for
the one case a pinhole camera needs -- every ray leaves the optical centre --
written as a numba z-buffer: each triangle is projected, its rows are cut to
the image and each row to the x interval the triangle covers, and each pixel
centre there gets an exact float64 line-triangle test (three edge functions)
and the ray-plane depth.  All rays
of a frame share the origin, so the projection replaces the BVH walk, and no
per-ray call crosses a Python / C boundary.  Measured on the Powerplant-like
orbit (2 360 triangles, 752 x 434 px, 60 frames, loaded 2-core machine, CPU
time): Embree through ``embreex`` (robust) 27.6 ms per frame for the cast
alone, of which ~15 ms is the binding's per-ray overhead (``embreex`` calls
``rtcIntersect1`` once per ray: a ray that misses the scene's box costs 46 ns),
versus 2.9 ms for the raster on one core.  The
raster is watertight: two triangles that share an edge compute its edge
function from the same two camera-frame vertices, so the values are bitwise
equal or exact negatives and a pixel centre on the edge is inside both (the
inclusive test), so the leaks through shared edges that made
:class:`EmbreeBackend` use robust mode cannot happen (tested on a wall whose
shared diagonal runs through a line of pixel centres, and in a closed room).
Its depths agree with Embree's to Embree's float32 precision (relative
differences <= 1e-6 on 60 bench frames, no pixel differs in hit / miss), so
images are no longer bit-identical to the Embree ones of earlier versions.  The raster's cost grows with the
triangle count (per-triangle set-up, ~16 ns) while Embree's does not, so
``"auto"`` picks the raster up to :data:`RASTER_MAX_FACES` triangles and
Embree above.  Embree stays available (``backend="embree"``); Open3D's
``RaycastingScene`` is an optional bench dependency and trimesh's
pure-python intersector is orders of magnitude slower.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol, runtime_checkable

import numpy as np
from numba import njit

from fleetscan.common.config import CameraConfig, PoseDriftConfig, StereoNoiseConfig
from fleetscan.common.errors import ConfigError, InputDataError, SceneError
from fleetscan.common.geometry import CameraIntrinsics, camera_pose

__all__ = [
    "RaycastBackend", "PinholeRaycastBackend", "RasterBackend", "RASTER_MAX_FACES", "EmbreeBackend",
    "Open3DBackend", "TrimeshBackend", "BACKENDS", "make_backend",
    "DepthCamera", "validate_rigid_transform", "camera_pose_for_body", "stereo_sigma_m",
    "add_stereo_noise", "normalized_box_blur", "apply_range_limits", "OdometryDrift",
]

#: tolerance on ``R^T R - I`` and ``det R - 1`` of a pose accepted as rigid
RIGID_ATOL = 1e-6


# ---------------------------------------------------------------------------
# ray-casting backends


@runtime_checkable
class RaycastBackend(Protocol):
    """First-hit ray caster over a fixed triangle mesh.

    Implementations build their acceleration structure once, in the constructor.
    """

    name: str

    def first_hit_t(self, origin_W: np.ndarray, directions_W: np.ndarray, t_max: float) -> np.ndarray:
        """Ray parameter of the first hit of rays ``origin_W + t * directions_W``.

        Parameters
        ----------
        origin_W : (3,) float64
            Common origin of all rays.
        directions_W : (n, 3) float64
            Ray directions, *not* normalised: ``t`` is measured in units of
            each direction's length.
        t_max : float
            Hits with ``t > t_max`` may be ignored.

        Returns
        -------
        t : (n,) float64
            ``t`` of the first hit in ``[0, t_max]``; ``+inf`` where there is none.
        """
        ...


def _checked_mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (v, 3) float64 and faces (f, 3) int32 of a mesh, or SceneError."""
    try:
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
    except (AttributeError, TypeError, ValueError) as exc:
        raise SceneError(f"render mesh must be a triangle mesh with vertices and faces: {exc}") from exc
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise SceneError(f"render mesh has no usable vertices (shape {vertices.shape})")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise SceneError(f"render mesh has no triangles (faces shape {faces.shape})")
    if not np.all(np.isfinite(vertices)):
        raise SceneError("render mesh has non-finite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise SceneError(f"render mesh face indices out of range [0, {len(vertices)})")
    return vertices, faces.astype(np.int32)


class EmbreeBackend:
    """Intel Embree 4 through ``embreex`` (float32 BVH, robust mode by default).

    Embree works in float32, so the mesh and the ray origin are shifted by the
    centre of the mesh bounds (in float64) before the cast: coordinates stay
    small and the hit depth keeps ~1e-7 relative precision for scenes far from
    the world origin.  ``embreex`` loops over single rays and releases the GIL,
    so the rays are split over ``n_threads`` worker threads (measured ~1.8x on
    2 cores).  Robust mode is on by default although it costs ~20 % per
    frame: without it, rays through shared edges/vertices occasionally slip
    through a *closed* mesh (3 pixels in 20 frames of the bench rooms read
    +inf where robust Embree and Open3D both see the wall at 3.4-4.6 m), and
    a false +inf would clear occupied space in the map.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Scene mesh (anything with ``vertices`` (v, 3) and ``faces`` (f, 3)).
    n_threads : int, optional
        Worker threads per cast; default ``min(os.cpu_count(), 4)``.
    robust : bool
        Embree's ``RTC_SCENE_FLAG_ROBUST``: no accuracy-reducing traversal shortcuts.
    """

    name = "embree"

    def __init__(self, mesh, n_threads: int | None = None, robust: bool = True) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices, faces = _checked_mesh_arrays(mesh)
        if n_threads is None:
            n_threads = min(os.cpu_count() or 1, 4)
        if int(n_threads) < 1:
            raise ConfigError(f"n_threads must be >= 1, got {n_threads}")
        self.n_threads = int(n_threads)
        self._offset_W = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self._scene = rtcore_scene.EmbreeScene(robust=bool(robust))
        # The keep-alive reference matters: the geometry's buffers must outlive the scene.
        self._geometry = TriangleMesh(self._scene, (vertices - self._offset_W).astype(np.float32), faces)
        # The BVH is committed lazily on the first query; do it now so that the
        # constructor pays for the build and render() does not.
        probe = np.zeros((1, 3), dtype=np.float32)
        self._scene.run(probe, np.array([[0.0, 0.0, 1.0]], dtype=np.float32), dists=1e-6, query="DISTANCE")
        self._pool = ThreadPoolExecutor(self.n_threads) if self.n_threads > 1 else None

    def first_hit_t(self, origin_W: np.ndarray, directions_W: np.ndarray, t_max: float) -> np.ndarray:
        n = len(directions_W)
        origins = np.empty((n, 3), dtype=np.float32)
        origins[:] = (np.asarray(origin_W, dtype=np.float64) - self._offset_W).astype(np.float32)
        directions = np.ascontiguousarray(directions_W, dtype=np.float32)
        # Embree starts every ray with tfar = t_max and returns it unchanged when
        # nothing is hit; limiting tfar also prunes the BVH walk (~3x faster).
        t_far = np.float32(t_max)
        t32 = np.full(n, t_far, dtype=np.float32)
        if self._pool is None or n < 4096:
            self._scene.run(origins, directions, dists=t32, query="DISTANCE")
        else:
            # A few chunks per thread: rows that see sky are cheaper than rows
            # that see clutter, so equal halves would leave one thread idle.
            bounds = np.linspace(0, n, 4 * self.n_threads + 1).astype(np.int64)
            # run() writes the hit t into the dists array it is given, in place.
            jobs = [self._pool.submit(self._scene.run, origins[a:b], directions[a:b], t32[a:b], "DISTANCE")
                    for a, b in zip(bounds[:-1], bounds[1:])]
            for job in jobs:
                job.result()
        t = t32.astype(np.float64)
        t[t32 >= t_far] = np.inf
        return t


class Open3DBackend:
    """Open3D's ``RaycastingScene`` (Embree 3 inside, threaded).  Optional: needs ``open3d``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    n_threads : int
        Passed to ``cast_rays``; 0 = all cores.
    """

    name = "open3d"

    def __init__(self, mesh, n_threads: int = 0) -> None:
        try:
            import open3d as o3d
        except ImportError as exc:
            raise ConfigError(f"the open3d ray-casting backend needs open3d (pip install open3d): {exc}") from exc
        vertices, faces = _checked_mesh_arrays(mesh)
        self._o3d = o3d
        self.n_threads = int(n_threads)
        self._offset_W = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor((vertices - self._offset_W).astype(np.float32)),
                                  o3d.core.Tensor(faces.astype(np.uint32)))
        # Force the BVH build here (Open3D builds on the first query too).
        probe = np.array([[0, 0, 0, 0, 0, 1]], dtype=np.float32)
        self._scene.cast_rays(o3d.core.Tensor(probe))

    def first_hit_t(self, origin_W: np.ndarray, directions_W: np.ndarray, t_max: float) -> np.ndarray:
        n = len(directions_W)
        rays = np.empty((n, 6), dtype=np.float32)
        rays[:, :3] = (np.asarray(origin_W, dtype=np.float64) - self._offset_W).astype(np.float32)
        rays[:, 3:] = directions_W
        hits = self._scene.cast_rays(self._o3d.core.Tensor(rays), nthreads=self.n_threads)
        # Open3D's t_hit is in units of the direction length, inf where nothing is hit.
        t = hits["t_hit"].numpy().astype(np.float64)
        t[t > t_max] = np.inf
        return t


class TrimeshBackend:
    """trimesh's pure-python/numpy intersector (R-tree broad phase).  Reference only: very slow."""

    name = "trimesh"

    def __init__(self, mesh) -> None:
        import trimesh
        from trimesh.ray.ray_triangle import RayMeshIntersector

        vertices, faces = _checked_mesh_arrays(mesh)
        self._mesh = trimesh.Trimesh(vertices, faces, process=False)
        self._intersector = RayMeshIntersector(self._mesh)
        # Build the R-tree of triangle boxes now rather than on the first frame.
        _ = self._mesh.triangles_tree

    def first_hit_t(self, origin_W: np.ndarray, directions_W: np.ndarray, t_max: float) -> np.ndarray:
        n = len(directions_W)
        origin = np.asarray(origin_W, dtype=np.float64)
        origins = np.broadcast_to(origin, (n, 3)).copy()
        locations, index_ray, _ = self._intersector.intersects_location(origins, directions_W, multiple_hits=False)
        t = np.full(n, np.inf)
        if len(index_ray):
            d = directions_W[index_ray]
            t_hit = np.einsum("ij,ij->i", locations - origin, d) / np.einsum("ij,ij->i", d, d)
            t[index_ray] = np.where(t_hit <= t_max, t_hit, np.inf)
        return t


# ---------------------------------------------------------------------------
# pinhole raster backend


@runtime_checkable
class PinholeRaycastBackend(Protocol):
    """First-hit caster of the pixel-centre rays of a pinhole camera (all rays leave the optical centre).

    Implementations build whatever they need over the mesh in the constructor.
    """

    name: str

    def pinhole_first_hit_t(self, T_W_C: np.ndarray, intrinsics: CameraIntrinsics, t_max: float) -> np.ndarray:
        """z-depth of the first hit along the centre ray of every pixel.

        Parameters
        ----------
        T_W_C : (4, 4) float64
            Validated rigid camera-to-world transform (optical frame).
        intrinsics : CameraIntrinsics
        t_max : float
            Hits with z-depth ``> t_max`` are ignored.

        Returns
        -------
        t : (H * W,) float64
            Row-major z-depth of the first hit in ``(0, t_max]``; ``+inf`` where there is none.
        """
        ...


@njit(cache=True)
def _camera_frame_vertices(vertices_W, R_W_C, origin_W):  # pragma: no cover - compiled
    """``p_C = R_W_C^T (p_W - o_W)`` for every vertex: (v, 3) float64."""
    n = vertices_W.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        px = vertices_W[i, 0] - origin_W[0]
        py = vertices_W[i, 1] - origin_W[1]
        pz = vertices_W[i, 2] - origin_W[2]
        for k in range(3):
            out[i, k] = R_W_C[0, k] * px + R_W_C[1, k] * py + R_W_C[2, k] * pz
    return out


@njit(cache=True, inline="always")
def _edge_interval(e, b, lo, hi):  # pragma: no cover - compiled
    """Intersect ``[lo, hi]`` with ``{x : sign * (e x + b) >= 0}`` (the caller folds the sign into e, b)."""
    if e > 0.0:
        x = -b / e
        if x > lo:
            lo = x
    elif e < 0.0:
        x = -b / e
        if x < hi:
            hi = x
    elif b < 0.0:
        lo = np.inf
        hi = -np.inf
    return lo, hi


@njit(cache=True)
def _raster_first_hit_t(vc, faces, xs, ys, focal_px, cx, cy, t_max, t_out):  # pragma: no cover - compiled
    # Exact z-buffer of the pixel-centre rays d = (xs[c], ys[r], 1) in the camera frame.  For a
    # triangle ABC (camera-frame vertices, optical centre at 0) the line along d crosses the
    # triangle iff the triple products d . (A x B), d . (B x C), d . (C x A) share a sign; each is
    # linear in (x, y), so per row the crossing is an interval of x.  The depth is the ray-plane
    # parameter t = (n . A) / (n . d), n = (B - A) x (C - A), which is the z-depth since d_z = 1.
    # The projected box and the per-row interval only bound the work (with a one-pixel margin);
    # the sign test at the pixel centre decides, so rounding in the bounds cannot open gaps.
    w = xs.shape[0]
    h = ys.shape[0]
    z_clip = 1e-9  # projection plane of the bounding box for triangles that cross z = 0
    for fi in range(faces.shape[0]):
        ia = faces[fi, 0]
        ib = faces[fi, 1]
        ic = faces[fi, 2]
        ax = vc[ia, 0]
        ay = vc[ia, 1]
        az = vc[ia, 2]
        bx = vc[ib, 0]
        by = vc[ib, 1]
        bz = vc[ib, 2]
        qx = vc[ic, 0]
        qy = vc[ic, 1]
        qz = vc[ic, 2]
        # cull: behind the camera, beyond t_max, or outside one side plane of the frustum
        if (az <= 0.0 and bz <= 0.0 and qz <= 0.0) or (az > t_max and bz > t_max and qz > t_max):
            continue
        if focal_px * ax + cx * az < 0.0 and focal_px * bx + cx * bz < 0.0 and focal_px * qx + cx * qz < 0.0:
            continue
        wr = w - cx
        if wr * az - focal_px * ax < 0.0 and wr * bz - focal_px * bx < 0.0 and wr * qz - focal_px * qx < 0.0:
            continue
        if focal_px * ay + cy * az < 0.0 and focal_px * by + cy * bz < 0.0 and focal_px * qy + cy * qz < 0.0:
            continue
        hb = h - cy
        if hb * az - focal_px * ay < 0.0 and hb * bz - focal_px * by < 0.0 and hb * qz - focal_px * qy < 0.0:
            continue
        # image rows covered: project the part of the triangle in front of z_clip
        vmin = np.inf
        vmax = -np.inf
        for e in range(3):
            if e == 0:
                py, pz, sy, sz = ay, az, by, bz
            elif e == 1:
                py, pz, sy, sz = by, bz, qy, qz
            else:
                py, pz, sy, sz = qy, qz, ay, az
            if pz >= z_clip:
                v = focal_px * py / pz + cy
                vmin = min(vmin, v)
                vmax = max(vmax, v)
            if (pz - z_clip) * (sz - z_clip) < 0.0:
                ey = py + (z_clip - pz) / (sz - pz) * (sy - py)
                v = focal_px * ey / z_clip + cy
                vmin = min(vmin, v)
                vmax = max(vmax, v)
        if not (vmax >= 0.0 and vmin <= h):
            continue
        r0 = max(0, int(math.floor(max(vmin, -2.0))) - 1)
        r1 = min(h - 1, int(math.floor(min(vmax, h + 2.0))) + 1)
        e0x = ay * bz - az * by
        e0y = az * bx - ax * bz
        e0z = ax * by - ay * bx
        e1x = by * qz - bz * qy
        e1y = bz * qx - bx * qz
        e1z = bx * qy - by * qx
        e2x = qy * az - qz * ay
        e2y = qz * ax - qx * az
        e2z = qx * ay - qy * ax
        ux = bx - ax
        uy = by - ay
        uz = bz - az
        vx = qx - ax
        vy = qy - ay
        vz = qz - az
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        num = nx * ax + ny * ay + nz * az
        if num == 0.0:
            continue  # degenerate, or its plane contains the optical centre (seen edge-on)
        for r in range(r0, r1 + 1):
            y = ys[r]
            b0 = e0y * y + e0z
            b1 = e1y * y + e1z
            b2 = e2y * y + e2z
            # x interval where all three are >= 0, and where all are <= 0 (either orientation)
            plo, phi = _edge_interval(e0x, b0, -np.inf, np.inf)
            plo, phi = _edge_interval(e1x, b1, plo, phi)
            plo, phi = _edge_interval(e2x, b2, plo, phi)
            mlo, mhi = _edge_interval(-e0x, -b0, -np.inf, np.inf)
            mlo, mhi = _edge_interval(-e1x, -b1, mlo, mhi)
            mlo, mhi = _edge_interval(-e2x, -b2, mlo, mhi)
            if plo > phi:
                plo, phi = mlo, mhi
            elif mlo <= mhi:
                plo = min(plo, mlo)
                phi = max(phi, mhi)
            if plo > phi:
                continue
            # pixel c has x = (c + 0.5 - cx) / f
            c_lo = plo * focal_px + cx - 0.5
            c_hi = phi * focal_px + cx - 0.5
            if not (c_hi >= -1.0 and c_lo <= w):
                continue
            c0 = max(0, int(math.floor(max(c_lo, -2.0))) - 1)
            c1 = min(w - 1, int(math.floor(min(c_hi, w + 2.0))) + 1)
            bn = ny * y + nz
            row = r * w
            for c in range(c0, c1 + 1):
                x = xs[c]
                s0 = e0x * x + b0
                s1 = e1x * x + b1
                s2 = e2x * x + b2
                if (s0 >= 0.0 and s1 >= 0.0 and s2 >= 0.0) or (s0 <= 0.0 and s1 <= 0.0 and s2 <= 0.0):
                    t = num / (nx * x + bn)
                    if t > 0.0 and t <= t_max and t < t_out[row + c]:
                        t_out[row + c] = t


class RasterBackend:
    """Exact first hits of pinhole pixel rays by a numba z-buffer (see the module doc).

    Serial on purpose: a frame costs a few ms, and numba's spinning OpenMP
    workers would steal the core the simulator's other stages use.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Scene mesh (anything with ``vertices`` (v, 3) and ``faces`` (f, 3)).
    """

    name = "raster"

    def __init__(self, mesh) -> None:
        vertices, faces = _checked_mesh_arrays(mesh)
        self._vertices_W = np.ascontiguousarray(vertices)
        self._faces = np.ascontiguousarray(faces)
        self._pixel_xy: dict[CameraIntrinsics, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n_faces(self) -> int:
        return int(len(self._faces))

    def _pixel_coords(self, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame x of every pixel column and y of every row (z = 1), cached per intrinsics."""
        xy = self._pixel_xy.get(intrinsics)
        if xy is None:
            # the expressions of CameraIntrinsics.pixel_rays_C, so both casters see the same rays
            xs = (np.arange(intrinsics.width_px) + 0.5 - intrinsics.cx) / intrinsics.focal_px
            ys = (np.arange(intrinsics.height_px) + 0.5 - intrinsics.cy) / intrinsics.focal_px
            xy = self._pixel_xy[intrinsics] = (xs, ys)
        return xy

    def pinhole_first_hit_t(self, T_W_C: np.ndarray, intrinsics: CameraIntrinsics, t_max: float) -> np.ndarray:
        """(H * W,) float64 z-depth of the first hit per pixel, +inf for none (:class:`PinholeRaycastBackend`)."""
        xs, ys = self._pixel_coords(intrinsics)
        T = np.asarray(T_W_C, dtype=np.float64)
        vc = _camera_frame_vertices(self._vertices_W, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))
        t = np.full(len(xs) * len(ys), np.inf)
        _raster_first_hit_t(vc, self._faces, xs, ys, float(intrinsics.focal_px), float(intrinsics.cx),
                            float(intrinsics.cy), float(t_max), t)
        return t


BACKENDS: dict[str, type] = {"raster": RasterBackend, "embree": EmbreeBackend, "open3d": Open3DBackend,
                             "trimesh": TrimeshBackend}

#: largest mesh (triangles) that ``"auto"`` renders with :class:`RasterBackend`; Embree above.
#: Measured on subdivided copies of the Powerplant-like mesh, 752 x 434 px, CPU ms per exact frame
#: (raster / Embree, 2 threads): 2 360 faces 3.0 / 49; 37 760: 3.2 / 42; 151 040: 5.5 / 43;
#: 604 160: 12.5 / 48.  The raster grows by ~16 ns per triangle, so the crossover is near 2.5 M.
RASTER_MAX_FACES = 2_000_000


def make_backend(name: str, mesh) -> RaycastBackend | PinholeRaycastBackend:
    """Build the ray-casting backend ``name`` over ``mesh``.

    ``name`` is one of :data:`BACKENDS` or ``"auto"``: the raster for meshes of
    at most :data:`RASTER_MAX_FACES` triangles, Embree for larger ones.
    """
    if name == "auto":
        _, faces = _checked_mesh_arrays(mesh)
        name = "raster" if len(faces) <= RASTER_MAX_FACES else "embree"
    try:
        cls = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"unknown ray-casting backend '{name}' (known: auto, {', '.join(BACKENDS)})") from None
    return cls(mesh)


# ---------------------------------------------------------------------------
# poses


def validate_rigid_transform(T_W_C, what: str = "T_W_C") -> np.ndarray:
    """Check that ``T_W_C`` is a finite rigid transform and return it as (4, 4) float64.

    Raises
    ------
    InputDataError
        Wrong shape, non-finite entries, a rotation block that is not a proper
        rotation (``|R^T R - I| > 1e-6`` or ``det R != 1``), or a last row
        other than ``[0, 0, 0, 1]``.
    """
    try:
        T = np.asarray(T_W_C, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputDataError(f"{what} is not a numeric array: {exc}") from exc
    if T.shape != (4, 4):
        raise InputDataError(f"{what} must have shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputDataError(f"{what} has non-finite entries: {T.tolist()}")
    R = T[:3, :3]
    ortho_err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho_err > RIGID_ATOL or abs(det - 1.0) > RIGID_ATOL:
        raise InputDataError(f"{what} is not a rigid transform: |R^T R - I|max = {ortho_err:.3g}, det R = {det:.6g}")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > RIGID_ATOL:
        raise InputDataError(f"{what} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def camera_pose_for_body(position_W, yaw_rad: float, camera: CameraConfig) -> np.ndarray:
    """``T_W_C`` (4, 4) float64 of the camera on a body at ``position_W`` (3,) with yaw ``yaw_rad``.

    The optical centre sits ``camera.mount_height_m`` above the body origin and
    the camera is tilted by ``camera.pitch_rad`` (positive up).
    """
    p = np.asarray(position_W, dtype=np.float64)
    if p.shape != (3,):
        raise InputDataError(f"body position must have shape (3,), got {p.shape}")
    return camera_pose(p + np.array([0.0, 0.0, camera.mount_height_m]), float(yaw_rad), camera.pitch_rad)


# ---------------------------------------------------------------------------
# range rules and stereo noise


def apply_range_limits(depth_m: np.ndarray, min_range_m: float, max_range_m: float) -> np.ndarray:
    """Apply the camera's range rules to a depth map.

    Parameters
    ----------
    depth_m : (H, W) float
        z-depths; NaN and +inf pass through.
    min_range_m, max_range_m : float

    Returns
    -------
    depth_m : (H, W) float32
        Finite values below ``min_range_m`` (or <= 0, so zero never appears)
        become NaN, finite values above ``max_range_m`` become +inf.
    """
    z = np.asarray(depth_m, dtype=np.float64)
    out = z.astype(np.float32)
    finite = np.isfinite(z)
    out[finite & ((z < min_range_m) | (z <= 0.0))] = np.nan
    out[finite & (z > max_range_m)] = np.inf
    return out


def stereo_sigma_m(depth_m, disparity_error_px: float, focal_px: float, baseline_m: float):
    """Depth noise std of a stereo rig, ``sigma(z) = |e_d| z^2 / (f B)`` (Sect. VII-2).

    Parameters
    ----------
    depth_m : float or (...) float array
    disparity_error_px, focal_px, baseline_m : float

    Returns
    -------
    sigma_m : same shape as ``depth_m``, float64
    """
    return abs(disparity_error_px) * np.square(np.asarray(depth_m, dtype=np.float64)) / (focal_px * baseline_m)


@njit(cache=True)
def _add_depth_noise(depth, gauss, coef):  # pragma: no cover - compiled
    # gauss holds one draw per finite pixel, consumed in row-major order
    out = np.empty_like(depth)
    g = 0
    for r in range(depth.shape[0]):
        for c in range(depth.shape[1]):
            z = depth[r, c]
            # z - z == 0 only for finite z: NaN / +inf pass through untouched
            if z - z == 0.0:
                out[r, c] = z + coef * z * z * gauss[g]
                g += 1
            else:
                out[r, c] = z
    return out


@njit(cache=True)
def _count_finite(depth):  # pragma: no cover - compiled
    n = 0
    for r in range(depth.shape[0]):
        for c in range(depth.shape[1]):
            z = depth[r, c]
            if z - z == 0.0:
                n += 1
    return n


@njit(cache=True, inline="always")
def _row_sums(val, cnt, n_rows, w, k):  # pragma: no cover - compiled
    """Horizontal window sums of the padded valid values and counts: (n_rows, w) each."""
    row_val = np.empty((n_rows, w))
    row_cnt = np.empty((n_rows, w))
    _row_sums_into(val, cnt, n_rows, w, k, row_val, row_cnt)
    return row_val, row_cnt


@njit(cache=True, inline="always")
def _row_sum_one(val_r, cnt_r, w, k, out_val_r, out_cnt_r):  # pragma: no cover - compiled
    # Window offset j outside, pixel c inside: each sum still adds its k terms in the order
    # j = 0 .. k-1 starting from 0.0 (so the rounding is that of the plain per-pixel loop), and the
    # inner loop runs over contiguous memory without a carried dependency, which LLVM vectorises.
    for c in range(w):
        out_val_r[c] = 0.0
        out_cnt_r[c] = 0.0
    for j in range(k):
        for c in range(w):
            out_val_r[c] += val_r[c + j]
            out_cnt_r[c] += cnt_r[c + j]


@njit(cache=True, inline="always")
def _row_sums_into(val, cnt, n_rows, w, k, row_val, row_cnt):  # pragma: no cover - compiled
    for r in range(n_rows):
        _row_sum_one(val[r], cnt[r], w, k, row_val[r], row_cnt[r])


@njit(cache=True, inline="always")
def _column_mean(row_val, row_cnt, r, c, k):  # pragma: no cover - compiled
    """Mean of the valid pixels of the k x k window of pixel (r, c), from the row sums."""
    a = 0.0
    b = 0.0
    for j in range(k):
        a += row_val[r + j, c]
        b += row_cnt[r + j, c]
    return a / b


@njit(cache=True)
def _normalized_box_blur(depth, half):  # pragma: no cover - compiled
    # Separable sums of the valid values and of the valid counts over a
    # zero-padded copy: 2 (2 half + 1) reads per pixel instead of
    # (2 half + 1)^2, no border branches.  Deliberately serial (~6 ms per
    # 752 x 434 frame): numba's OpenMP workers spin after a parallel region,
    # which measurably slowed the embree threads of the next ray cast.
    h, w = depth.shape
    k = 2 * half + 1
    val = np.zeros((h + 2 * half, w + 2 * half))
    cnt = np.zeros((h + 2 * half, w + 2 * half))
    for r in range(h):
        for c in range(w):
            z = depth[r, c]
            if z - z == 0.0:
                val[r + half, c + half] = z
                cnt[r + half, c + half] = 1.0
    row_val, row_cnt = _row_sums(val, cnt, h + 2 * half, w, k)
    out = np.empty_like(depth)
    for r in range(h):
        for c in range(w):
            z = depth[r, c]
            if z - z == 0.0:
                out[r, c] = _column_mean(row_val, row_cnt, r, c, k)
            else:
                out[r, c] = z
    return out


@njit(cache=True)
def _range_ruled_depth(t, min_range_m, max_range_m, out):  # pragma: no cover - compiled
    """apply_range_limits of the flat ray depths ``t`` into ``out`` (H, W) float32; returns the finite count."""
    h, w = out.shape
    n = 0
    for r in range(h):
        for c in range(w):
            tz = t[r * w + c]
            z32 = np.float32(tz)
            if tz - tz == 0.0:
                if tz < min_range_m or tz <= 0.0:
                    z32 = np.float32(np.nan)
                elif tz > max_range_m:
                    z32 = np.float32(np.inf)
                else:
                    n += 1
            out[r, c] = z32
    return n


@njit(cache=True, inline="always")
def _noisy_row(exact, r, gauss, g, coef, half, val_row, cnt_row):  # pragma: no cover - compiled
    """Noisy values and valid counts of image row ``r`` into padded row buffers; returns the next draw index."""
    w = exact.shape[1]
    for c in range(w):
        z = np.float64(exact[r, c])
        if z - z == 0.0:
            val_row[c + half] = z + coef * z * z * gauss[g]
            cnt_row[c + half] = 1.0
            g += 1
        else:
            val_row[c + half] = 0.0
            cnt_row[c + half] = 0.0
    return g


@njit(cache=True)
def _noisy_blurred_depth(exact, min_range_m, max_range_m, gauss, coef, half):  # pragma: no cover - compiled
    # The noisy pipeline of DepthCamera.render after the range rules of the exact depth: the
    # per-pixel noise (_add_depth_noise), the normalised box blur (_normalized_box_blur) and the
    # range rules again.  Every floating-point operation is the one, in the order, of those
    # functions, so the image is bit-identical to chaining them: a window sum starts at 0.0 and
    # adds its terms left to right / top to bottom, and the zero padding outside the image adds
    # exact zeros, which do not change a sum.
    # It streams the image once through rings of the k = 2 half + 1 rows a window needs (a few
    # KiB, cache resident) instead of full-size float64 temporaries: those are ~10 MB of memory
    # traffic a 752 x 434 frame, which made the blur, not its arithmetic, the cost (5.2 -> ~1.5 ms).
    h, w = exact.shape
    k = 2 * half + 1
    val = np.zeros((k, w + 2 * half))  # ring of padded noisy rows (zero borders are never written)
    cnt = np.zeros((k, w + 2 * half))
    row_val = np.empty((k, w))  # ring of their horizontal window sums
    row_cnt = np.empty((k, w))
    col_val = np.empty(w)
    col_cnt = np.empty(w)
    out = np.empty((h, w), np.float32)
    g = 0
    for r_new in range(-half, h):
        # bring image row r_new + half into the rings, then emit row r_new
        r_in = r_new + half
        if r_in < h:
            slot = r_in % k
            g = _noisy_row(exact, r_in, gauss, g, coef, half, val[slot], cnt[slot])
            _row_sum_one(val[slot], cnt[slot], w, k, row_val[slot], row_cnt[slot])
        r = r_new
        if r < 0:
            continue
        for c in range(w):
            col_val[c] = 0.0
            col_cnt[c] = 0.0
        for rr in range(max(0, r - half), min(h, r + half + 1)):
            slot = rr % k
            for c in range(w):
                col_val[c] += row_val[slot, c]
                col_cnt[c] += row_cnt[slot, c]
        slot = r % k
        for c in range(w):
            if cnt[slot, c + half] == 1.0:
                z = col_val[c] / col_cnt[c]
                if z < min_range_m or z <= 0.0:
                    out[r, c] = np.nan
                elif z > max_range_m:
                    out[r, c] = np.inf
                else:
                    out[r, c] = np.float32(z)
            else:
                out[r, c] = exact[r, c]
    return out


def normalized_box_blur(depth_m: np.ndarray, kernel_px: int) -> np.ndarray:
    """Box blur over valid (finite) pixels only: normalised convolution.

    Each finite pixel becomes the mean of the finite pixels in the
    ``kernel_px x kernel_px`` window around it (clipped at the image border);
    NaN and +inf pixels neither contribute nor change.

    Parameters
    ----------
    depth_m : (H, W) float
    kernel_px : int
        Odd window size; 1 returns a copy.

    Returns
    -------
    blurred_m : (H, W) float64
    """
    z = np.ascontiguousarray(depth_m, dtype=np.float64)
    if z.ndim != 2:
        raise InputDataError(f"depth map must be 2-D, got shape {z.shape}")
    if kernel_px < 1 or kernel_px % 2 != 1:
        raise ConfigError(f"blur kernel must be odd and >= 1, got {kernel_px}")
    if kernel_px == 1:
        return z.copy()
    return _normalized_box_blur(z, kernel_px // 2)


def add_stereo_noise(depth_m: np.ndarray, noise: StereoNoiseConfig, focal_px: float,
                     rng: np.random.Generator, *, blur: bool = True) -> np.ndarray:
    """Stereo depth noise of Sect. VII-2, without the range rules.

    Every finite pixel gets ``z + sigma(z) * N(0, 1)``, then (``blur=True``) the
    map is box-blurred with ``noise.blur_kernel_px`` over finite pixels only
    (:func:`normalized_box_blur`).  NaN / +inf pixels are left as they are.
    One standard normal is drawn per *finite* pixel, in row-major order, so a
    frame that sees little consumes little (drawing for every pixel cost ~5 ms
    of a 752 x 434 frame that is 63 % sky on the Powerplant orbit).  The
    stream consumed from ``rng`` is still a function of the exact depth image
    alone, so a seeded run stays reproducible.

    Parameters
    ----------
    depth_m : (H, W) float
        Exact z-depths.
    noise : StereoNoiseConfig
    focal_px : float
        Focal length of the camera, pixels.
    rng : numpy.random.Generator
    blur : bool
        False returns the per-pixel noise only (used to check its statistics).

    Returns
    -------
    noisy_m : (H, W) float64
        Apply :func:`apply_range_limits` afterwards.
    """
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"stereo noise needs a numpy.random.Generator, got {type(rng).__name__}")
    z = np.asarray(depth_m, dtype=np.float64)
    if z.ndim != 2:
        raise InputDataError(f"depth map must be 2-D, got shape {z.shape}")
    z = np.ascontiguousarray(z)
    gauss = rng.standard_normal(_count_finite(z))
    # sigma(z) = coef * z^2, see stereo_sigma_m
    coef = abs(noise.disparity_error_px) / (focal_px * noise.baseline_m)
    noisy = _add_depth_noise(z, gauss, coef)
    if blur:
        noisy = normalized_box_blur(noisy, noise.blur_kernel_px)
    return noisy


# ---------------------------------------------------------------------------
# the camera


class DepthCamera:
    """Forward-looking stereo depth camera rendering the scene's render mesh.

    Parameters
    ----------
    render_mesh : trimesh.Trimesh
        Scene geometry; the ray-casting accelerator is built once, here.
    camera : CameraConfig
    noise : StereoNoiseConfig
    backend : str, RaycastBackend or PinholeRaycastBackend
        ``"auto"`` (default: :class:`RasterBackend` up to
        :data:`RASTER_MAX_FACES` triangles, Embree above), a name in
        :data:`BACKENDS`, or a ready backend object.

    Raises
    ------
    SceneError
        The mesh is empty or malformed.
    ConfigError
        Unknown backend name, an optional backend that is not installed, or
        a blur kernel that is not odd and >= 1.
    """

    def __init__(self, render_mesh, camera: CameraConfig, noise: StereoNoiseConfig,
                 backend: str | RaycastBackend | PinholeRaycastBackend = "auto") -> None:
        if not isinstance(camera, CameraConfig):
            raise ConfigError(f"camera must be a CameraConfig, got {type(camera).__name__}")
        if not isinstance(noise, StereoNoiseConfig):
            raise ConfigError(f"noise must be a StereoNoiseConfig, got {type(noise).__name__}")
        if noise.blur_kernel_px < 1 or noise.blur_kernel_px % 2 != 1:
            raise ConfigError(f"blur kernel must be odd and >= 1, got {noise.blur_kernel_px}")
        self.camera = camera
        self.noise = noise
        self.intrinsics: CameraIntrinsics = camera.intrinsics
        if isinstance(backend, str):
            self.backend = make_backend(backend, render_mesh)
        elif isinstance(backend, (PinholeRaycastBackend, RaycastBackend)):
            self.backend = backend
        else:
            raise ConfigError(f"backend must be a name or a ray-casting backend, got {type(backend).__name__}")
        self._pinhole = isinstance(self.backend, PinholeRaycastBackend)
        #: (H * W, 3) float64 centre rays in C with z = 1, so a hit's ray parameter is its z-depth
        self._rays_C = None if self._pinhole else self.intrinsics.pixel_rays_C().reshape(-1, 3)
        # A hair beyond max range so a surface exactly at max range is still hit
        # (the range rule then keeps it); anything farther is +inf anyway.
        self._t_max = camera.max_range_m * (1.0 + 1e-6)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (H, W)."""
        return self.intrinsics.height_px, self.intrinsics.width_px

    def _first_hit_t(self, T: np.ndarray) -> np.ndarray:
        """(H * W,) float64 row-major z-depth of the first hit of every pixel ray, +inf for none."""
        if self._pinhole:
            return self.backend.pinhole_first_hit_t(T, self.intrinsics, self._t_max)
        return self.backend.first_hit_t(T[:3, 3], self._rays_C @ T[:3, :3].T, self._t_max)

    def _exact(self, T: np.ndarray) -> tuple[np.ndarray, int]:
        """Range-ruled exact depth (H, W) float32 and its number of finite pixels."""
        exact = np.empty(self.shape, np.float32)
        n_finite = _range_ruled_depth(np.ascontiguousarray(self._first_hit_t(T), dtype=np.float64),
                                      float(self.camera.min_range_m), float(self.camera.max_range_m), exact)
        return exact, int(n_finite)

    def render_exact(self, T_W_C) -> np.ndarray:
        """Noise-free depth image seen from ``T_W_C``: (H, W) float32, range rules applied."""
        return self._exact(validate_rigid_transform(T_W_C))[0]

    def render(self, T_W_C, rng: np.random.Generator | None = None) -> np.ndarray:
        """Depth image seen from camera pose ``T_W_C``.

        Parameters
        ----------
        T_W_C : (4, 4) float64
            Camera-to-world rigid transform (optical frame, OpenCV axes).
        rng : numpy.random.Generator or None
            Source of the stereo noise; required when noise is enabled, ignored otherwise.

        Returns
        -------
        depth_m : (H, W) float32
            z-depth; NaN = invalid (nearer than min range), +inf = nothing up to max range.

        Raises
        ------
        InputDataError
            ``T_W_C`` is not a finite rigid transform.
        ConfigError
            Noise is enabled and ``rng`` is None.
        """
        if self.noise.enabled and rng is None:
            raise ConfigError("stereo noise is enabled: render() needs a numpy.random.Generator (rng=None given)")
        if not self.noise.enabled:
            return self.render_exact(T_W_C)
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"stereo noise needs a numpy.random.Generator, got {type(rng).__name__}")
        exact, n_finite = self._exact(validate_rigid_transform(T_W_C))
        # Same draws as add_stereo_noise (one standard normal per finite pixel, row-major), then the
        # fused kernel: bit-identical to apply_range_limits -> add_stereo_noise -> apply_range_limits.
        gauss = rng.standard_normal(n_finite)
        coef = abs(self.noise.disparity_error_px) / (self.intrinsics.focal_px * self.noise.baseline_m)
        return _noisy_blurred_depth(exact, float(self.camera.min_range_m), float(self.camera.max_range_m), gauss,
                                    float(coef), int(self.noise.blur_kernel_px) // 2)


# ---------------------------------------------------------------------------
# odometry drift


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class OdometryDrift:
    """Dead-reckoning odometry whose error grows with the distance travelled.

    The estimator integrates the true displacement of every update, rotated by
    its current heading error, and adds random-walk noise:

    ``e_yaw += N(0, (yaw_sigma_rad_per_m * sqrt(d))^2)``,
    ``p_est += Rz(e_yaw) (p_k - p_{k-1}) + N(0, (position_sigma_per_m * sqrt(d))^2 I)``,

    with ``d = |p_k - p_{k-1}|`` the distance travelled since the last update.

    Why ``sqrt(d)`` and not ``sigma * d`` per increment: the variance of a
    random walk adds over increments, so ``std = sigma * sqrt(d)`` makes the
    error after travelling ``L`` metres have std ``sigma * sqrt(L)`` however
    often ``update`` is called (Brownian motion in arc length; after 1 m the
    std is exactly the configured "sigma per metre").  With ``sigma * d`` per
    increment the accumulated std would be ``sigma * sqrt(L * d_step)``: it
    would shrink to zero as updates get more frequent, so the config value
    would have no fixed meaning.  The heading error additionally makes the
    position error grow *linearly* with the distance (a yaw error ``e`` turns
    every later metre into ``e`` metres of lateral error), which is the
    "drift proportional to the distance travelled" of visual odometry
    (Sect. VIII).

    Nothing drifts while the robot stands still (``d = 0``: zero-variance
    increments and zero displacement) or when the config is disabled (the
    true pose is returned).

    Parameters
    ----------
    config : PoseDriftConfig
    rng : numpy.random.Generator or None
        Required when ``config.enabled``.
    planar : bool
        True (ground robots) keeps the position noise in the x-y plane.
    """

    def __init__(self, config: PoseDriftConfig, rng: np.random.Generator | None, planar: bool = False) -> None:
        if not isinstance(config, PoseDriftConfig):
            raise ConfigError(f"config must be a PoseDriftConfig, got {type(config).__name__}")
        if config.enabled and not isinstance(rng, np.random.Generator):
            raise ConfigError("odometry drift is enabled: it needs a numpy.random.Generator (got "
                              f"{type(rng).__name__})")
        self.config = config
        self.planar = bool(planar)
        self._rng = rng
        self._last_true_W: np.ndarray | None = None
        self._est_W: np.ndarray | None = None
        self.yaw_error_rad = 0.0
        self.distance_travelled_m = 0.0

    @property
    def position_error_W(self) -> np.ndarray:
        """(3,) float64 estimate minus truth at the last update (zeros before the first)."""
        if self._est_W is None or self._last_true_W is None:
            return np.zeros(3)
        return self._est_W - self._last_true_W

    def update(self, true_position_W, true_yaw: float) -> tuple[np.ndarray, float]:
        """Feed the true pose; get the odometry estimate.

        Parameters
        ----------
        true_position_W : (3,) float64
        true_yaw : float
            Radians.

        Returns
        -------
        estimated_position_W : (3,) float64
        estimated_yaw : float
            Radians, not wrapped (``true_yaw + heading error``).
        """
        p = np.asarray(true_position_W, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not math.isfinite(true_yaw):
            raise InputDataError(f"true pose must be a finite (3,) position and yaw, got {p.tolist()}, {true_yaw}")
        if not self.config.enabled:
            self._last_true_W = p.copy()
            self._est_W = p.copy()
            return p.copy(), float(true_yaw)
        if self._last_true_W is None:
            self._last_true_W = p.copy()
            self._est_W = p.copy()
            return p.copy(), float(true_yaw)
        delta_W = p - self._last_true_W
        d_m = float(np.linalg.norm(delta_W))
        if d_m > 0.0:
            root_d = math.sqrt(d_m)
            self.yaw_error_rad += self.config.yaw_sigma_rad_per_m * root_d * float(self._rng.standard_normal())
            step_noise = self.config.position_sigma_per_m * root_d * self._rng.standard_normal(3)
            if self.planar:
                step_noise[2] = 0.0
            self._est_W = self._est_W + _rot_z(self.yaw_error_rad) @ delta_W + step_noise
            self.distance_travelled_m += d_m
        self._last_true_W = p.copy()
        return self._est_W.copy(), float(true_yaw) + self.yaw_error_rad
