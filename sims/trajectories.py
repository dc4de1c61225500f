"""Built-in camera trajectories for ``fleetscan scan`` (no planner involved).

The default orbit follows the structure's bounding rectangle at a stand-off
distance, at several heights, with the camera looking inward perpendicular to
the side it flies along and turning at the corners; for indoor scenes
(robots inside a closed room) it follows the room's walls from the inside,
looking outward.  It is a fixed survey pattern, useful to test the perception
stack on any mesh; the missions of ``fleetscan run`` plan their own paths.
"""

from __future__ import annotations

import json
import math

import numpy as np

from fleetscan.common.errors import InputDataError


def rectangle_loop(lo_xy, hi_xy, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along a rectangle (counter-clockwise) and the outward normal of their side.

    Parameters
    ----------
    lo_xy, hi_xy : (2,) float
        Rectangle corners.
    spacing_m : float
        Distance between consecutive points.

    Returns
    -------
    points_xy : (n, 2) float64
    outward_xy : (n, 2) float64
        Unit outward normal; at the corners the average of the two sides.
    """
    (x0, y0), (x1, y1) = np.asarray(lo_xy, float), np.asarray(hi_xy, float)
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    normals = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], float)
    pts, nrm = [], []
    for side in range(4):
        a, b = corners[side], corners[side + 1]
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing_m)))
        for t in np.arange(n) / n:
            pts.append(a + t * (b - a))
            nv = normals[side] if t > 0 else normals[side] + normals[side - 1]
            nrm.append(nv / np.linalg.norm(nv))
    return np.asarray(pts), np.asarray(nrm)


def orbit_poses(structure_lo_W, structure_hi_W, *, standoff_m: float, spacing_m: float,
                heights_m, indoor: bool = False) -> list[dict]:
    """A survey loop around (or inside) a box, one pose per ``spacing_m``.

    Parameters
    ----------
    structure_lo_W, structure_hi_W : (3,) float
        Box to survey (outdoor: the structure's bounds; indoor: the room's interior).
    standoff_m : float
        Horizontal distance from the box sides (outdoor: outside, indoor: inside).
    spacing_m : float
        Distance between consecutive poses along the loop.
    heights_m : sequence of float
        Camera heights of the successive loops.
    indoor : bool
        Fly inside the box looking at its walls instead of outside looking in.

    Returns
    -------
    list of dict
        ``{"p": [x, y, z], "yaw": rad, "pitch": 0.0}``: the POSES.json format.
    """
    lo = np.asarray(structure_lo_W, float)
    hi = np.asarray(structure_hi_W, float)
    grow = -standoff_m if indoor else standoff_m
    lo_xy, hi_xy = lo[:2] - grow, hi[:2] + grow
    if np.any(hi_xy <= lo_xy):
        raise InputDataError(f"stand-off {standoff_m} m does not fit inside the box {lo.tolist()}..{hi.tolist()}")
    pts, outward = rectangle_loop(lo_xy, hi_xy, spacing_m)
    look = outward if indoor else -outward
    yaws = np.arctan2(look[:, 1], look[:, 0])
    poses = []
    for z in heights_m:
        for p, yaw in zip(pts, yaws):
            poses.append({"p": [float(p[0]), float(p[1]), float(z)], "yaw": float(yaw), "pitch": 0.0})
    return poses


def load_poses(path: str) -> list[dict]:
    """Read and validate a POSES.json file.

    The file is a list of ``{"p": [x, y, z], "yaw": rad, "pitch": rad}`` with
    ``pitch`` optional (default 0); ``p`` is the camera's optical centre in the
    world frame and yaw is about +z from +x.
    """
    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise InputDataError(f"poses file not found: {path}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise InputDataError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(data, list) or not data:
        raise InputDataError(f"{path}: expected a non-empty JSON list of poses")
    poses = []
    for i, item in enumerate(data):
        try:
            p = [float(v) for v in item["p"]]
            yaw = float(item["yaw"])
            pitch = float(item.get("pitch", 0.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputDataError(f"{path}: pose {i} must be {{'p': [x, y, z], 'yaw': rad, 'pitch': rad}}: {exc!r}") from exc
        if len(p) != 3 or not all(math.isfinite(v) for v in p + [yaw, pitch]):
            raise InputDataError(f"{path}: pose {i} is not 3 finite coordinates with finite angles: {item}")
        poses.append({"p": p, "yaw": yaw, "pitch": pitch})
    return poses
