"""Events a core consumes (past tense) and commands it emits (imperative).

The agent core is sans-I/O (after h11 / dask.distributed): the shell turns
the world into events — a depth frame captured by the driver, a message that
arrived, a tick of the (simulated or real) clock — and executes the commands
the core returns — publish a message, follow a path, stop.  The same core
runs over Zenoh, over an in-memory bus in tests, and over a faulty bus in the
fault tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetscan.common.geometry import CameraIntrinsics


# ---------------------------------------------------------------------------- events
@dataclass(frozen=True)
class Ticked:
    """The clock advanced; ``now_s`` is passed to ``handle``."""


@dataclass(frozen=True)
class DepthFrameCaptured:
    """The driver captured a depth frame.

    ``T_W_C`` is the *estimated* camera pose (odometry, possibly drifting).
    """

    seq: int
    depth_m: np.ndarray  # (H, W) float32
    T_W_C: np.ndarray  # (4, 4) float64
    intrinsics: CameraIntrinsics
    max_range_m: float


@dataclass(frozen=True)
class OdometryMeasured:
    """The driver's estimated body state."""

    position_W: np.ndarray  # (3,) float64
    yaw_rad: float
    speed_mps: float
    odometer_m: float
    next_waypoint: int
    idle: bool


@dataclass(frozen=True)
class MessageReceived:
    """A decoded message arrived from ``sender_id``."""

    sender_id: int
    msg: Any


@dataclass(frozen=True)
class ViewpointReached:
    """The body reached viewpoint ``key`` of the current path (a frame is captured there)."""

    key: int


@dataclass(frozen=True)
class PathCompleted:
    """The body reached the end of plan ``plan_id``."""

    plan_id: int


@dataclass(frozen=True)
class PeerJoined:
    robot_id: int


@dataclass(frozen=True)
class PeerLost:
    robot_id: int


# ---------------------------------------------------------------------------- commands
@dataclass(frozen=True)
class Publish:
    """Send ``msg``; ``to`` = None broadcasts, else the message is for robot ``to`` only."""

    msg: Any
    to: int | None = None


@dataclass(frozen=True)
class FollowPath:
    """Drive along a path (replaces the current one)."""

    plan_id: int
    waypoints_W: np.ndarray  # (k, 3) float64
    viewpoint_keys: np.ndarray  # (k,) int64, -1 for plain waypoints
    yaw_at: np.ndarray  # (k,) float64
    #: (k,) bool: the segment ending at each waypoint lies in known free space (None: none is)
    segment_known_free: np.ndarray | None = None
    #: first waypoint still to reach: a path cut short on the way (RedundancyCheck) goes on from where the
    #: robot is, the waypoint indices staying those of the path the core holds
    from_index: int = 0


@dataclass(frozen=True)
class HoldPosition:
    """Pause (``hold=True``) or resume the current path, e.g. to let a teammate pass."""

    hold: bool
    reason: str = ""


@dataclass(frozen=True)
class StepAside:
    """Move straight to ``point_W`` (a spot off a teammate's way) without a plan of its own.

    During a hold the held plan is kept and resumed, from where the body then is, when the hold
    ends (the waypoint index the robot reports stays that plan's); an idle robot just moves
    there and stays idle.
    """

    point_W: np.ndarray  # (3,) float64, world frame
    reason: str = ""


@dataclass(frozen=True)
class StopMotion:
    """Abandon the current path (emergency stop, useless path, mission end)."""

    reason: str


@dataclass(frozen=True)
class MissionFinished:
    """The core concluded the mission is over (shell stops the robot and reports)."""

    reason: str
