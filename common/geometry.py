"""Frames, poses and the pinhole camera model.

Conventions (used by every module; tests rely on them):

* World frame ``W``: metres, z up.
* Body pose: position ``p_W`` (3,) and yaw ``psi`` about +z measured from +x.
* Camera optical frame ``C`` (OpenCV): x right, y down, z forward.  The camera
  looks along the body yaw, tilted up by ``pitch`` (radians, positive = up).
* ``T_W_C`` (4, 4) maps camera-frame points to world points:
  ``p_W = T_W_C[:3, :3] @ p_C + T_W_C[:3, 3]``.
* Depth images hold the z-depth along the optical axis in metres, float32,
  shape (H, W).  ``NaN`` = no information (invalid pixel: out of range,
  failed stereo match); ``+inf`` = the ray met nothing up to the maximum
  range, so the space along it is free up to that range.  Zero is never a
  valid depth.
* Pixel (u, v) (column, row) covers [u, u+1) x [v, v+1); its centre ray is
  ``((u + 0.5 - cx) / f, (v + 0.5 - cy) / f, 1)`` with ``cx = W / 2`` and
  ``cy = H / 2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetscan.common.errors import ConfigError, InputDataError


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics with square pixels and a centred principal point.

    Attributes
    ----------
    width_px, height_px : int
        Image size.
    focal_px : float
        Focal length in pixels (fx = fy).
    """

    width_px: int
    height_px: int
    focal_px: float

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ConfigError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if not (self.focal_px > 0 and math.isfinite(self.focal_px)):
            raise ConfigError(f"focal length must be positive, got {self.focal_px}")

    @classmethod
    def from_fov(cls, hfov_deg: float, vfov_deg: float, focal_px: float) -> "CameraIntrinsics":
        """Image size from the field of view: ``W = round(2 f tan(hfov / 2))``.

        The defaults of the paper (90 x 60 deg, f = 376 px) give 752 x 434 px.
        """
        if not (0 < hfov_deg < 180 and 0 < vfov_deg < 180):
            raise ConfigError(f"FOV must be in (0, 180) deg, got {hfov_deg} x {vfov_deg}")
        w = int(round(2.0 * focal_px * math.tan(math.radians(hfov_deg) / 2)))
        h = int(round(2.0 * focal_px * math.tan(math.radians(vfov_deg) / 2)))
        return cls(w, h, float(focal_px))

    @property
    def cx(self) -> float:
        return self.width_px / 2.0

    @property
    def cy(self) -> float:
        return self.height_px / 2.0

    @property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan(self.width_px / (2.0 * self.focal_px))

    @property
    def vfov_rad(self) -> float:
        return 2.0 * math.atan(self.height_px / (2.0 * self.focal_px))

    def downscaled(self, factor: int) -> "CameraIntrinsics":
        """The same FOV with the image size divided by ``factor``."""
        return CameraIntrinsics(max(1, self.width_px // factor), max(1, self.height_px // factor),
                                self.focal_px / factor)

    def pixel_rays_C(self) -> np.ndarray:
        """Centre ray of every pixel in the camera frame, z = 1.

        Returns
        -------
        rays_C : (H, W, 3) float64
        """
        u = (np.arange(self.width_px) + 0.5 - self.cx) / self.focal_px
        v = (np.arange(self.height_px) + 0.5 - self.cy) / self.focal_px
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


def rotation_W_C(yaw_rad: float, pitch_rad: float = 0.0) -> np.ndarray:
    """Rotation of the optical frame for a camera looking along yaw, tilted by pitch.

    Returns
    -------
    R_W_C : (3, 3) float64
        Columns are the camera x (right), y (down) and z (forward) axes in W.
    """
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    forward = np.array([cy * cp, sy * cp, sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(forward, right)
    return np.column_stack([right, down, forward])


def camera_pose(position_W, yaw_rad: float, pitch_rad: float = 0.0) -> np.ndarray:
    """``T_W_C`` (4, 4) float64 of a camera at ``position_W`` looking along yaw/pitch."""
    p = np.asarray(position_W, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(p)) and math.isfinite(yaw_rad) and math.isfinite(pitch_rad)):
        raise InputDataError(f"pose is not finite: p={p.tolist()} yaw={yaw_rad} pitch={pitch_rad}")
    T = np.eye(4)
    T[:3, :3] = rotation_W_C(yaw_rad, pitch_rad)
    T[:3, 3] = p
    return T


def yaw_pitch_from_direction(direction_W) -> tuple[float, float]:
    """Yaw and pitch (rad) of a camera looking along ``direction_W`` (3,)."""
    d = np.asarray(direction_W, dtype=np.float64)
    n = float(np.linalg.norm(d))
    if not n > 0:
        raise InputDataError("viewing direction has zero length")
    d = d / n
    return math.atan2(d[1], d[0]), math.asin(max(-1.0, min(1.0, d[2])))


def wrap_angle(angle_rad: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def remaining_path(position_W: np.ndarray, waypoints_W: np.ndarray, next_row: int) -> tuple[np.ndarray, float]:
    """Where a robot's path ends and how much of it is left.

    Parameters
    ----------
    position_W : (3,) float
        The robot's position, world frame, metres.
    waypoints_W : (k, 3) float
        Its path.
    next_row : int
        The waypoint it heads for (``k`` or more: the path is done).

    Returns
    -------
    end_W : (3,) float64
        The last waypoint (the robot's position when the path is empty or done).
    remaining_m : float
        From the position to the next waypoint, then along the path to its end.
    """
    p = np.asarray(position_W, np.float64).reshape(3)
    wps = np.asarray(waypoints_W, np.float64).reshape(-1, 3)
    k = max(int(next_row), 0)
    if k >= len(wps):
        return p.copy(), 0.0
    rest = np.vstack([p, wps[k:]])
    return wps[-1].copy(), float(np.linalg.norm(np.diff(rest, axis=0), axis=1).sum())
