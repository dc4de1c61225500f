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

Ray casting goes through a small backend protocol (:class:`RaycastBackend`).
Every backend is handed camera-frame rays scaled to ``z_C = 1`` and rotated
into the world, so the ray parameter ``t`` of the first hit *is* the z-depth
and no per-pixel normalisation is needed.  Measured on this machine
(``benchmarks/bench_raycast.py``, 752 x 434 rays, 2 cores), Embree through
``embreex`` is the fastest permitted backend and is the default; Open3D's
``RaycastingScene`` is an optional bench dependency and trimesh's pure-python
intersector is orders of magnitude slower (see the report / bench output).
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
    "RaycastBackend", "EmbreeBackend", "Open3DBackend", "TrimeshBackend", "BACKENDS", "make_backend",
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


BACKENDS: dict[str, type] = {"embree": EmbreeBackend, "open3d": Open3DBackend, "trimesh": TrimeshBackend}


def make_backend(name: str, mesh) -> RaycastBackend:
    """Build the ray-casting backend ``name`` (one of :data:`BACKENDS`) over ``mesh``."""
    try:
        cls = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"unknown ray-casting backend '{name}' (known: {', '.join(BACKENDS)})") from None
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
    out = np.empty_like(depth)
    for r in range(depth.shape[0]):
        for c in range(depth.shape[1]):
            z = depth[r, c]
            # z - z == 0 only for finite z: NaN / +inf pass through untouched
            out[r, c] = z + coef * z * z * gauss[r, c] if z - z == 0.0 else z
    return out


@njit(cache=True, inline="always")
def _row_sums(val, cnt, n_rows, w, k):  # pragma: no cover - compiled
    """Horizontal window sums of the padded valid values and counts: (n_rows, w) each."""
    row_val = np.empty((n_rows, w))
    row_cnt = np.empty((n_rows, w))
    for r in range(n_rows):
        for c in range(w):
            a = 0.0
            b = 0.0
            for j in range(k):
                a += val[r, c + j]
                b += cnt[r, c + j]
            row_val[r, c] = a
            row_cnt[r, c] = b
    return row_val, row_cnt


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
def _noisy_blurred_depth(t, min_range_m, max_range_m, gauss, coef, half):  # pragma: no cover - compiled
    # The whole noisy pipeline of DepthCamera.render in one serial pass over
    # the ray hits: range rules on the exact depth (apply_range_limits), the
    # per-pixel noise (_add_depth_noise), the normalised box blur
    # (_normalized_box_blur) and the range rules again.  Every floating-point
    # operation is the one, in the order, of those functions, so the image is
    # bit-identical to chaining them; it just skips the ~10 full-size
    # temporaries (float64 copies, masks) that chaining allocates.
    h, w = gauss.shape
    k = 2 * half + 1
    val = np.zeros((h + 2 * half, w + 2 * half))
    cnt = np.zeros((h + 2 * half, w + 2 * half))
    noisy = np.empty((h, w))
    for r in range(h):
        for c in range(w):
            tz = t[r * w + c]
            # apply_range_limits of the exact depth: float32, NaN below min range, +inf beyond max
            z32 = np.float32(tz)
            if tz - tz == 0.0:
                if tz < min_range_m or tz <= 0.0:
                    z32 = np.float32(np.nan)
                elif tz > max_range_m:
                    z32 = np.float32(np.inf)
            z = np.float64(z32)
            if z - z == 0.0:
                z = z + coef * z * z * gauss[r, c]
                val[r + half, c + half] = z
                cnt[r + half, c + half] = 1.0
            noisy[r, c] = z
    row_val, row_cnt = _row_sums(val, cnt, h + 2 * half, w, k)
    out = np.empty((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            z = noisy[r, c]
            if z - z == 0.0:
                z = _column_mean(row_val, row_cnt, r, c, k)
                if z < min_range_m or z <= 0.0:
                    out[r, c] = np.nan
                elif z > max_range_m:
                    out[r, c] = np.inf
                else:
                    out[r, c] = np.float32(z)
            else:
                out[r, c] = np.float32(z)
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
    One standard normal is drawn per pixel, valid or not, so the stream
    consumed from ``rng`` depends on the image size only.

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
    gauss = rng.standard_normal(z.shape)
    # sigma(z) = coef * z^2, see stereo_sigma_m
    coef = abs(noise.disparity_error_px) / (focal_px * noise.baseline_m)
    noisy = _add_depth_noise(np.ascontiguousarray(z), gauss, coef)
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
    backend : str or RaycastBackend
        Name in :data:`BACKENDS` (default ``"embree"``, the fastest permitted
        one) or a ready backend object.

    Raises
    ------
    SceneError
        The mesh is empty or malformed.
    ConfigError
        Unknown backend name, or an optional backend that is not installed.
    """

    def __init__(self, render_mesh, camera: CameraConfig, noise: StereoNoiseConfig,
                 backend: str | RaycastBackend = "embree") -> None:
        if not isinstance(camera, CameraConfig):
            raise ConfigError(f"camera must be a CameraConfig, got {type(camera).__name__}")
        if not isinstance(noise, StereoNoiseConfig):
            raise ConfigError(f"noise must be a StereoNoiseConfig, got {type(noise).__name__}")
        self.camera = camera
        self.noise = noise
        self.intrinsics: CameraIntrinsics = camera.intrinsics
        if isinstance(backend, str):
            self.backend: RaycastBackend = make_backend(backend, render_mesh)
        elif isinstance(backend, RaycastBackend):
            self.backend = backend
        else:
            raise ConfigError(f"backend must be a name or a RaycastBackend, got {type(backend).__name__}")
        #: (H * W, 3) float64 centre rays in C with z = 1, so a hit's ray parameter is its z-depth
        self._rays_C = self.intrinsics.pixel_rays_C().reshape(-1, 3)
        # A hair beyond max range so a surface exactly at max range is still hit
        # (the range rule then keeps it); anything farther is +inf anyway.
        self._t_max = camera.max_range_m * (1.0 + 1e-6)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (H, W)."""
        return self.intrinsics.height_px, self.intrinsics.width_px

    def render_exact(self, T_W_C) -> np.ndarray:
        """Noise-free depth image seen from ``T_W_C``: (H, W) float32, range rules applied."""
        T = validate_rigid_transform(T_W_C)
        directions_W = self._rays_C @ T[:3, :3].T
        t = self.backend.first_hit_t(T[:3, 3], directions_W, self._t_max)
        return apply_range_limits(t.reshape(self.shape), self.camera.min_range_m, self.camera.max_range_m)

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
        T = validate_rigid_transform(T_W_C)
        t = self.backend.first_hit_t(T[:3, 3], self._rays_C @ T[:3, :3].T, self._t_max)
        # Same draws as add_stereo_noise (one standard normal per pixel, image-shaped), then the
        # fused kernel: bit-identical to apply_range_limits -> add_stereo_noise -> apply_range_limits,
        # ~2x cheaper (measured in the report).
        gauss = rng.standard_normal(self.shape)
        coef = abs(self.noise.disparity_error_px) / (self.intrinsics.focal_px * self.noise.baseline_m)
        if self.noise.blur_kernel_px < 1 or self.noise.blur_kernel_px % 2 != 1:
            raise ConfigError(f"blur kernel must be odd and >= 1, got {self.noise.blur_kernel_px}")
        return _noisy_blurred_depth(np.ascontiguousarray(t, dtype=np.float64), float(self.camera.min_range_m),
                                    float(self.camera.max_range_m), gauss, float(coef),
                                    int(self.noise.blur_kernel_px) // 2)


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
