"""Peer benchmark: our dense TSDF integration vs Open3D's VoxelBlockGrid (CPU).

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/open3d_peer.py [--frames 30] [--coverage]

The scene is procedural (a ground slab, boxes, cylinders and a back wall),
depth is ray-cast with embree through trimesh, 752 x 434 px (Table II
camera), 30 frames on a circle around the scene.  Both integrators get the
same frames, voxel size and truncation distance; each is warmed up with one
frame into a throw-away volume first (numba JIT, Open3D allocations), then
timed over all frames into a fresh volume.

Note on the work done: Open3D allocates and updates only the voxel blocks
within the truncation band of the measured points, whereas our integrator
updates every voxel of the frustum (it has to: the planners need free space
to be known).  The comparison is nevertheless what a user of either library
pays per frame.

``--coverage`` reproduces the measurement behind ``TsdfConfig.mesh_min_weight``
(see ``agent/mapping/mesh.py``): a fixed-pose scan of walls at 2-5 m, meshed
with min_weight 0.01 and 0.3, and the fraction of the analytic surface within
half a voxel diagonal of each mesh.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.mesh import extract_mesh
from fleetscan.agent.mapping.tsdf import TsdfMap
from fleetscan.common.config import CameraConfig, TsdfConfig
from fleetscan.common.geometry import CameraIntrinsics, camera_pose, yaw_pitch_from_direction

# ---------------------------------------------------------------------------
# synthetic scene and depth rendering


def make_scene() -> trimesh.Trimesh:
    """Procedural test scene (metres, z up): ground slab, boxes, cylinders, a back wall."""
    parts = [trimesh.creation.box(extents=(30.0, 30.0, 0.2),
                                  transform=trimesh.transformations.translation_matrix((0, 0, -0.1)))]
    for (x, y, sx, sy, sz) in [(-3.0, -2.0, 2.0, 3.0, 2.5), (2.5, 3.0, 3.0, 1.5, 4.0), (4.0, -3.5, 1.5, 1.5, 1.5)]:
        parts.append(trimesh.creation.box(extents=(sx, sy, sz),
                                          transform=trimesh.transformations.translation_matrix((x, y, sz / 2))))
    for (x, y, r, h) in [(0.0, 0.0, 1.0, 5.0), (-4.0, 4.0, 0.6, 3.0), (3.0, 0.0, 0.4, 2.0)]:
        parts.append(trimesh.creation.cylinder(radius=r, height=h, sections=48,
                                               transform=trimesh.transformations.translation_matrix((x, y, h / 2))))
    parts.append(trimesh.creation.box(extents=(0.4, 20.0, 6.0),
                                      transform=trimesh.transformations.translation_matrix((-12.0, 0, 3.0))))
    return trimesh.util.concatenate(parts)


class DepthRenderer:
    """Ray-cast z-depth images of a mesh with embree (``common.geometry`` conventions)."""

    def __init__(self, mesh: trimesh.Trimesh, intrinsics: CameraIntrinsics):
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        self.intrinsics = intrinsics
        self.caster = RayMeshIntersector(mesh)
        self.rays_C = intrinsics.pixel_rays_C().reshape(-1, 3)

    def render(self, T_W_C: np.ndarray, max_range_m: float) -> np.ndarray:
        """(H, W) float32 z-depth; +inf where nothing is hit within ``max_range_m``."""
        R, t = T_W_C[:3, :3], T_W_C[:3, 3]
        dirs_W = self.rays_C @ R.T
        dirs_W /= np.linalg.norm(dirs_W, axis=1, keepdims=True)
        origins = np.broadcast_to(t, dirs_W.shape)
        loc, idx_ray, _ = self.caster.intersects_location(origins, dirs_W, multiple_hits=False)
        depth = np.full(len(dirs_W), np.inf)
        z = (loc - t) @ R[:, 2]
        depth[idx_ray] = z
        depth[depth > max_range_m] = np.inf
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        return depth.reshape(h, w).astype(np.float32)


def circle_poses(n: int, radius_m: float = 9.0, height_m: float = 2.0) -> list[np.ndarray]:
    """Camera poses on a circle around the origin, looking at (0, 0, 1)."""
    poses = []
    for a in np.linspace(0.0, 2 * math.pi, n, endpoint=False):
        p = np.array([radius_m * math.cos(a), radius_m * math.sin(a), height_m])
        yaw, pitch = yaw_pitch_from_direction(np.array([0.0, 0.0, 1.0]) - p)
        poses.append(camera_pose(p, yaw, pitch))
    return poses


# ---------------------------------------------------------------------------
# integrators


def integrate_ours(frames, intrinsics: CameraIntrinsics, spec: GridSpec, config: TsdfConfig,
                   max_range_m: float, repeats: int = 1) -> tuple[float, TsdfMap]:
    """Time our integrator over ``frames`` (list of (depth, T_W_C)) after a one-frame warm-up.

    Returns the best wall time of ``repeats`` passes, each into a fresh map, and the last map.
    """
    warm = TsdfMap(spec, config)
    warm.integrate(frames[0][0], intrinsics, frames[0][1], max_range_m)
    del warm
    best = math.inf
    for _ in range(repeats):
        tsdf_map = TsdfMap(spec, config)
        t0, c0 = time.perf_counter(), time.process_time()
        for depth, T_W_C in frames:
            tsdf_map.integrate(depth, intrinsics, T_W_C, max_range_m)
        best = min(best, time.perf_counter() - t0)
        integrate_ours.last_cpu_s = time.process_time() - c0
    return best, tsdf_map


def integrate_open3d(frames, intrinsics: CameraIntrinsics, voxel_m: float, truncation_m: float,
                     max_range_m: float, block_resolution: int = 8, block_count: int = 40000,
                     repeats: int = 1):
    """Integrate ``frames`` with ``open3d.t.geometry.VoxelBlockGrid`` on CPU.

    Parameters
    ----------
    frames : list of (depth (H, W) float32, T_W_C (4, 4) float64)
    intrinsics : CameraIntrinsics
    voxel_m, truncation_m, max_range_m : float

    Returns
    -------
    seconds_total : float
        Best wall time of ``repeats`` passes, each into a fresh grid, after a one-frame
        warm-up in a throw-away grid.
    vbg : open3d.t.geometry.VoxelBlockGrid
    """
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    f = intrinsics.focal_px
    # Open3D rounds the projected coordinate to the nearest pixel centre at integer u;
    # our pixel u covers [u, u+1), hence the half-pixel shift of the principal point.
    K = o3c.Tensor(np.array([[f, 0.0, intrinsics.cx - 0.5], [0.0, f, intrinsics.cy - 0.5], [0.0, 0.0, 1.0]]),
                   o3c.float64)
    mult = truncation_m / voxel_m
    # Open3D has no notion of invalid-vs-free pixels: both NaN and +inf become 0 (= no measurement).
    prepared = []
    for depth, T_W_C in frames:
        d = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        prepared.append((o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d))),
                         o3c.Tensor(np.linalg.inv(T_W_C), o3c.float64)))

    def new_grid():
        return o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"),
                                             attr_dtypes=(o3c.float32, o3c.float32),
                                             attr_channels=((1), (1)), voxel_size=voxel_m,
                                             block_resolution=block_resolution, block_count=block_count,
                                             device=device)

    def run(vbg, items):
        for img, extrinsic in items:
            blocks = vbg.compute_unique_block_coordinates(img, K, extrinsic, depth_scale=1.0,
                                                          depth_max=max_range_m, trunc_voxel_multiplier=mult)
            vbg.integrate(blocks, img, K, extrinsic, depth_scale=1.0, depth_max=max_range_m,
                          trunc_voxel_multiplier=mult)

    run(new_grid(), prepared[:1])
    best = math.inf
    for _ in range(repeats):
        vbg = new_grid()
        t0, c0 = time.perf_counter(), time.process_time()
        run(vbg, prepared)
        best = min(best, time.perf_counter() - t0)
        integrate_open3d.last_cpu_s = time.process_time() - c0
    return best, vbg


# ---------------------------------------------------------------------------
# coverage of the mesh vs the weight cut


def mesh_coverage(mesh: trimesh.Trimesh, surface_points_W: np.ndarray, tol_m: float) -> float:
    """Fraction of ``surface_points_W`` (n, 3) within ``tol_m`` of the mesh (dense vertex sampling)."""
    if len(mesh.faces) == 0:
        return 0.0
    samples, _ = trimesh.sample.sample_surface_even(mesh, max(20000, int(mesh.area / (tol_m * 0.25) ** 2)),
                                                    seed=0)
    samples = np.vstack([samples, mesh.vertices])
    dist, _ = cKDTree(samples).query(surface_points_W)
    return float(np.mean(dist <= tol_m))


def coverage_vs_min_weight(n_frames: int = 5, voxel_m: float = 0.1) -> dict:
    """Fixed-pose scan of three walls at 2, 3.5 and 5 m; coverage of meshes cut at several weights."""
    cam = CameraConfig()
    intr = cam.intrinsics.downscaled(2)
    config = TsdfConfig(voxel_m=voxel_m)
    spec = GridSpec.covering((-1.0, -6.0, -3.0), (7.0, 6.0, 3.0), voxel_m)
    tsdf_map = TsdfMap(spec, config)
    T_W_C = camera_pose((0.0, 0.0, 0.0), 0.0)  # looks along +x
    # Three strips of planes x = const, each covering a disjoint range of image columns (no occlusion):
    # (distance, camera-ray x slope from, to); camera x (right) is world -y.
    walls = [(2.0, 0.4, 0.9), (3.5, -0.25, 0.25), (5.0, -0.9, -0.4)]
    ray_x = intr.pixel_rays_C()[..., 0]
    depth = np.full(ray_x.shape, np.inf, np.float32)
    for x, a, b in walls:
        depth[(ray_x >= a) & (ray_x < b)] = x
    for _ in range(n_frames):
        tsdf_map.integrate(depth, intr, T_W_C, cam.max_range_m)
    rng = np.random.default_rng(0)
    n = 4000
    pts = []
    for x, a, b in walls:
        # well inside the strip and the vertical FOV, so every point is seen
        z_half = x * intr.height_px / 2 / intr.focal_px
        slope = rng.uniform(a + 0.05, b - 0.05, n)
        pts.append(np.column_stack([np.full(n, x), -slope * x, rng.uniform(-0.8 * z_half, 0.8 * z_half, n)]))
    pts = np.vstack(pts)
    tol = 0.5 * voxel_m * math.sqrt(3)
    out = {}
    for w in (config.mesh_min_weight, 0.1, config.w_th):
        mesh = extract_mesh(tsdf_map, min_weight=w)
        per_wall = [mesh_coverage(mesh, pts[i * n:(i + 1) * n], tol) for i in range(len(walls))]
        out[w] = (mesh_coverage(mesh, pts, tol), per_wall)
    return out


# ---------------------------------------------------------------------------


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3, help="timed passes per integrator; the best one counts")
    ap.add_argument("--coverage", action="store_true", help="also run the mesh-coverage vs min_weight measurement")
    args = ap.parse_args(argv)

    cam = CameraConfig()
    intr = cam.intrinsics
    renderer = DepthRenderer(make_scene(), intr)
    t0 = time.perf_counter()
    frames = [(renderer.render(T, cam.max_range_m), T) for T in circle_poses(args.frames)]
    print(f"rendered {len(frames)} frames {intr.width_px}x{intr.height_px} in {time.perf_counter() - t0:.2f} s; "
          f"valid pixels/frame {np.mean([np.isfinite(d).mean() for d, _ in frames]):.2f}")
    for voxel_m in (0.3, 0.1):
        config = TsdfConfig(voxel_m=voxel_m)
        spec = GridSpec.covering((-15.0, -15.0, -1.0), (15.0, 15.0, 9.0), voxel_m)
        t_ours, tsdf_map = integrate_ours(frames, intr, spec, config, cam.max_range_m, args.repeats)
        t_o3d, vbg = integrate_open3d(frames, intr, voxel_m, config.truncation_m, cam.max_range_m,
                                      repeats=args.repeats)
        n = len(frames)
        print(f"voxel {voxel_m} m (grid {spec.shape}, {tsdf_map.memory_bytes / 1e6:.0f} MB): "
              f"ours {1e3 * t_ours / n:.1f} ms/frame = {n / t_ours:.1f} fps | "
              f"Open3D VBG {1e3 * t_o3d / n:.1f} ms/frame = {n / t_o3d:.1f} fps, "
              f"{vbg.hashmap().size()} blocks | ratio ours/theirs (fps) {t_o3d / t_ours:.2f}x | "
              f"CPU ms/frame (all threads, last pass) ours {1e3 * integrate_ours.last_cpu_s / n:.1f} "
              f"Open3D {1e3 * integrate_open3d.last_cpu_s / n:.1f}")
    if args.coverage:
        for w, (cov, per_wall) in coverage_vs_min_weight().items():
            print(f"fixed-pose scan, 5 frames, voxel 0.1 m: mesh min_weight {w:g}: coverage {100 * cov:.1f} % "
                  f"(walls at 2 / 3.5 / 5 m: {' / '.join(f'{100 * c:.1f}' for c in per_wall)} %)")


if __name__ == "__main__":
    main()
