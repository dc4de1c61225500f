"""Depth-frame message codec: version 3 (byte shuffle + zstd 1) against version 2 (zstd 3 of the raw bytes).

Usage::

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/bench_codec.py [--scene powerplant | PATH]
        [--frames 40] [--repeats 3] [--seed 0]

Renders ``--frames`` noisy depth frames of the scene (the mission's camera
and stereo noise, Table II) from random poses inside the flight volume that
see at least 20 % valid pixels, casts them to float16 as
:class:`~fleetscan.common.messages.DepthFrameMsg` carries them, and times,
interleaved frame by frame in one process, the whole version-3
:func:`~fleetscan.common.messages.encode` of the message against version 2's
compression of the depth alone (``zstd`` level 3 of the raw bytes, the only
costly step of the old encode).  Every version-3 payload is decoded and
compared bit for bit.  Prints ms per frame and kB per frame of both and the
ratios.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import zstandard

from fleetscan.common import messages
from fleetscan.common.geometry import camera_pose
from fleetscan.sims.camera import DepthCamera
from fleetscan.sims.mission_config import build_mission_config
from fleetscan.sims.scenes import get_scene


def render_frames(scene, n_frames: int, seed: int) -> list[np.ndarray]:
    """``n_frames`` (H, W) float16 noisy depth frames from random poses in the scene's flight volume,
    with the camera and noise a mission on the scene uses (its profile's Table II values)."""
    return [d.astype(np.float16) for d, _ in render_posed_frames(scene, n_frames, seed)]


def render_posed_frames(scene, n_frames: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """As :func:`render_frames`, as ``(float32 depth (H, W), T_W_C (4, 4))`` pairs."""
    cfg = build_mission_config(scene, None, {"noise": {"enabled": True}})
    camera = DepthCamera(scene.render_mesh, cfg.camera, cfg.noise)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(scene.volume.lo_W, float), np.asarray(scene.volume.hi_W, float)
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(200 * n_frames):
        if len(frames) == n_frames:
            break
        pose = camera_pose(lo + rng.random(3) * (hi - lo), float(rng.uniform(-np.pi, np.pi)))
        depth = camera.render(pose, rng)
        if np.isfinite(depth).mean() >= 0.2:
            frames.append((depth, pose))
    if len(frames) < n_frames:
        raise SystemExit(f"only {len(frames)} of {n_frames} poses saw 20 % valid pixels")
    return frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="powerplant", help="built-in scene or mesh path")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    frames = render_frames(get_scene(args.scene), args.frames, args.seed)
    v2 = zstandard.ZstdCompressor(level=3)
    t_v2 = t_v3 = 0.0
    b_v2 = b_v3 = 0
    for _ in range(args.repeats):
        for depth in frames:
            t0 = time.perf_counter()
            packed = v2.compress(depth.tobytes())
            t_v2 += time.perf_counter() - t0
            b_v2 += len(packed)
            msg = messages.DepthFrameMsg(1, 0, 0.0, np.eye(4), depth, 376.0, 8.0)  # as agent.core sends it
            t0 = time.perf_counter()
            payload = messages.encode(msg, "bench", 1)
            t_v3 += time.perf_counter() - t0
            b_v3 += len(payload)
            if messages.decode(payload, "bench")[1].depth_m.tobytes() != depth.tobytes():
                raise SystemExit("version 3 does not round-trip a frame")
    n = args.repeats * len(frames)
    h, w = frames[0].shape
    valid = float(np.mean([np.isfinite(f).mean() for f in frames]))
    print(f"{len(frames)} frames {w} x {h} float16 ({frames[0].nbytes / 1e3:.1f} kB raw, {100 * valid:.0f} % valid "
          f"pixels), {args.repeats} passes")
    print(f"v2 zstd 3 of the raw bytes:        {1e3 * t_v2 / n:6.2f} ms  {b_v2 / n / 1e3:7.1f} kB per frame")
    print(f"v3 encode (shuffle + zstd 1):      {1e3 * t_v3 / n:6.2f} ms  {b_v3 / n / 1e3:7.1f} kB per frame")
    print(f"ratio v2 / v3: time {t_v2 / t_v3:.2f}x, size {b_v2 / b_v3:.3f}x")


if __name__ == "__main__":
    main()
