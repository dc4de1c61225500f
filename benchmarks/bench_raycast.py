"""Ray-casting backends of the simulated depth camera: ms per 752 x 434 frame.

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_raycast.py [--frames 10]
        [--mesh PATH] [--trimesh-stride 16 | --trimesh-full]

Without ``--mesh`` the scene is procedural: a bumpy closed "room" (a
displaced UV sphere, radius 4.5-7.5 m, so most pixels land inside the
1.6-8 m range and some beyond it) with a few spheres inside it, built at
~5k and ~50k triangles.  The camera walks a small circle at the room centre
and turns, so every frame sees a different part of the mesh.

For every backend it prints the build time, the median and min ms/frame of
a full ``DepthCamera.render`` (noise off) over ``--repeats`` passes of
``--frames`` frames, the backends interleaved frame by frame (after one
warm-up frame each), and the agreement of its depth images with the default
(embree) backend.  trimesh's pure-python intersector
needs ~0.5 ms *per ray* here, so by default it casts every
``--trimesh-stride``-th row and column of one frame and its time is scaled to
a full frame (marked "extrapolated"); ``--trimesh-full`` casts a whole frame.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from fleetscan.common.config import CameraConfig, StereoNoiseConfig  # noqa: E402
from fleetscan.sims.camera import (  # noqa: E402
    DepthCamera, EmbreeBackend, Open3DBackend, TrimeshBackend, camera_pose_for_body,
)


def procedural_room(target_faces: int) -> trimesh.Trimesh:
    """Bumpy closed room plus interior spheres with about ``target_faces`` triangles."""
    blobs = []
    rng = np.random.default_rng(7)
    for _ in range(4):
        s = trimesh.creation.icosphere(subdivisions=2, radius=float(rng.uniform(0.4, 0.9)))
        direction = rng.normal(size=3)
        direction[2] *= 0.3
        s.apply_translation(direction / np.linalg.norm(direction) * rng.uniform(2.0, 3.5))
        blobs.append(s)
    n_blob = sum(len(b.faces) for b in blobs)
    # uv_sphere(count=[a, a]) has ~4 a^2 faces
    a = max(8, int(round(math.sqrt(max(target_faces - n_blob, 100) / 4.0))))
    room = trimesh.creation.uv_sphere(radius=1.0, count=[a, a])
    v = room.vertices
    theta = np.arccos(np.clip(v[:, 2], -1, 1))
    phi = np.arctan2(v[:, 1], v[:, 0])
    radius = 6.0 + 1.0 * np.sin(3 * theta) * np.cos(4 * phi) + 0.5 * np.cos(7 * phi + 2 * theta)
    room.vertices = v * radius[:, None]
    return trimesh.util.concatenate([room] + blobs)


def frame_poses(camera: CameraConfig, n: int) -> list[np.ndarray]:
    poses = []
    for k in range(n):
        a = 2 * math.pi * k / n
        p = np.array([0.5 * math.cos(a), 0.5 * math.sin(a), 0.3 * math.sin(2 * a)])
        poses.append(camera_pose_for_body(p, a + 0.3, camera))
    return poses


def time_round_robin(renders: dict, poses, repeats: int) -> dict:
    """ms per frame of every render function, frames interleaved across backends.

    Other processes share this machine's two cores; interleaving makes any
    background load hit every backend alike instead of whichever ran last.

    Returns
    -------
    dict name -> (median ms, min ms, images of the first pass)
    """
    for render in renders.values():
        render(poses[0])  # warm-up (thread pools, first-touch pages)
    times = {name: [] for name in renders}
    images = {name: [] for name in renders}
    for rep in range(repeats):
        for T in poses:
            for name, render in renders.items():
                t0 = time.perf_counter()
                img = render(T)
                times[name].append(time.perf_counter() - t0)
                if rep == 0:
                    images[name].append(img)
    return {name: (1e3 * float(np.median(t)), 1e3 * float(np.min(t)), images[name]) for name, t in times.items()}


def agreement(images, reference) -> str:
    diffs, class_mismatch, n = [], 0, 0
    for a, b in zip(images, reference):
        fa, fb = np.isfinite(a), np.isfinite(b)
        both = fa & fb
        diffs.append(np.abs(a[both] - b[both]).max() if both.any() else 0.0)
        cls_a = np.where(fa, 0, np.where(np.isnan(a), 1, 2))
        cls_b = np.where(fb, 0, np.where(np.isnan(b), 1, 2))
        class_mismatch += int((cls_a != cls_b).sum())
        n += a.size
    return f"max|dz| {max(diffs):.2e} m, class mismatch {class_mismatch}/{n} px"


def bench_mesh(mesh: trimesh.Trimesh, label: str, args) -> None:
    camera = CameraConfig()
    exact = StereoNoiseConfig(enabled=False)
    poses = frame_poses(camera, args.frames)
    h, w = camera.intrinsics.height_px, camera.intrinsics.width_px
    print(f"\n== {label}: {len(mesh.faces)} triangles, {w} x {h} = {w * h} rays/frame, {args.frames} frames")

    rays_C = camera.intrinsics.pixel_rays_C().reshape(-1, 3)
    builds_ms, renders = {}, {}

    def add(name, build):
        t0 = time.perf_counter()
        try:
            backend = build()
        except Exception as exc:  # optional dependency: report and go on
            print(f"{name:<34}  unavailable: {exc}")
            return
        builds_ms[name] = 1e3 * (time.perf_counter() - t0)
        renders[name] = DepthCamera(mesh, camera, exact, backend=backend).render

    add(f"embree (embreex), {os.cpu_count()} threads", lambda: EmbreeBackend(mesh))
    add("embree (embreex), 1 thread", lambda: EmbreeBackend(mesh, n_threads=1))
    add(f"embree, {os.cpu_count()} thr, not robust", lambda: EmbreeBackend(mesh, robust=False))

    # trimesh's own embree wrapper: first hit as a location (plane-line intersection in numpy)
    intersector = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)

    def render_trimesh_embree(T):
        d = rays_C @ T[:3, :3].T
        o = np.broadcast_to(T[:3, 3], d.shape)
        loc, idx, _ = intersector.intersects_location(o, d, multiple_hits=False)
        z = np.full(len(d), np.inf)
        z[idx] = (loc - T[:3, 3]) @ T[:3, 2]
        z[z > camera.max_range_m] = np.inf
        z[z < camera.min_range_m] = np.nan
        return z.reshape(h, w).astype(np.float32)

    t0 = time.perf_counter()
    intersector.intersects_first(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))  # builds the scene
    builds_ms["trimesh.ray_pyembree (locations)"] = 1e3 * (time.perf_counter() - t0)
    renders["trimesh.ray_pyembree (locations)"] = render_trimesh_embree
    add("open3d RaycastingScene", lambda: Open3DBackend(mesh))

    results = time_round_robin(renders, poses, args.repeats)
    reference = results[next(iter(results))][2]
    print(f"{'backend':<34}{'build ms':>10}{'median ms/frame':>17}{'min ms/frame':>14}  agreement with embree")
    for name, (median_ms, min_ms, images) in results.items():
        print(f"{name:<34}{builds_ms[name]:>10.1f}{median_ms:>17.1f}{min_ms:>14.1f}  {agreement(images, reference)}")

    t0 = time.perf_counter()
    tri_backend = TrimeshBackend(mesh)
    build_ms = 1e3 * (time.perf_counter() - t0)
    stride = 1 if args.trimesh_full else args.trimesh_stride
    T = poses[0]
    grid = rays_C.reshape(h, w, 3)[::stride, ::stride].reshape(-1, 3)
    t0 = time.perf_counter()
    z = tri_backend.first_hit_t(T[:3, 3], grid @ T[:3, :3].T, camera.max_range_m * (1 + 1e-6))
    elapsed_ms = 1e3 * (time.perf_counter() - t0) * (len(rays_C) / len(grid))
    z[z < camera.min_range_m] = np.nan
    ref = reference[0][::stride, ::stride].reshape(-1)
    note = "full frame" if stride == 1 else f"extrapolated from {len(grid)} rays (stride {stride})"
    print(f"{'trimesh pure-python':<34}{build_ms:>10.1f}{elapsed_ms:>17.0f}{'-':>14}  "
          f"{agreement([z.astype(np.float32)], [ref])}; {note}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mesh", help="scene mesh file (any format trimesh loads) instead of the procedural rooms")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3, help="passes over the frames per backend")
    parser.add_argument("--trimesh-stride", type=int, default=16)
    parser.add_argument("--trimesh-full", action="store_true", help="cast a full frame with pure-python trimesh")
    args = parser.parse_args(argv)
    if min(args.frames, args.repeats, args.trimesh_stride) < 1:
        parser.error("--frames, --repeats and --trimesh-stride must be >= 1")
    print(f"python {sys.version.split()[0]}, trimesh {trimesh.__version__}, cores {os.cpu_count()}")
    if args.mesh:
        mesh = trimesh.load(args.mesh, force="mesh")
        # centre the scene on the camera circle so the frames see it
        mesh.apply_translation(-mesh.bounds.mean(axis=0))
        bench_mesh(mesh, args.mesh, args)
    else:
        for target in (5_000, 50_000):
            bench_mesh(procedural_room(target), f"procedural room ~{target} triangles", args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
