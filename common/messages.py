"""Messages exchanged by robots and the base station, and their versioned msgpack codec.

Every message is a frozen dataclass with a ``KIND`` tag.  On the wire a
message is ``msgpack([MAGIC, VERSION, kind, mission_key, sender_id, body])``
where ``body`` is a list of the fields in declaration order; numpy arrays
travel as ``["nd", dtype, shape, codec, bytes]``: above a size threshold
they are zstd-compressed when that makes them smaller, multi-byte elements
after a byte shuffle (codec 2, version 3: the array's bytes regrouped by
significance, as Blosc and HDF5 do).  On noisy 752 x 434 float16 depth
frames of the paper's Powerplant, version 3 encodes a frame 3.5x faster
than version 2 compressed it (zstd 3 of the raw bytes) and about as small
(165 vs 169 kB; ``benchmarks/bench_codec.py``).  Decompression is bounded by
the length the header implies (:mod:`fleetscan.common.compression`).  A
version-2 node refuses version-3 messages: a fleet is upgraded as a whole;
this build still reads version 2 (recordings).  Decoding validates everything: a payload that does not decode,
has another version, an unknown kind, a different mission, a sender outside
the fleet or fields of the wrong type raises :class:`DecodeError`; the
transport layer counts and drops it.

Theory of operation: the codec is the only place that knows the wire format.
Cores exchange message objects; shells call :func:`encode` / :func:`decode`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack
import numpy as np
import zstandard

from fleetscan.common.compression import bounded_zstd_decompress
from fleetscan.common.errors import DecodeError

MAGIC = "fsc"
#: 2: PathMsg.segment_known_free; 3: byte-shuffled arrays (codec 2)
VERSION = 3
#: versions this build decodes (a version-2 payload is a version-3 payload that never shuffles)
READABLE_VERSIONS = (2, 3)
#: payloads larger than this are refused before decoding (bytes)
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
#: arrays of at least this many bytes are zstd-compressed when that makes them smaller (a sorted
#: patch-id list of 60 ids, 960 bytes raw, shrinks 3x; below ~128 bytes the frame overhead wins)
COMPRESS_MIN_BYTES = 128
_ALLOWED_DTYPES = {"f2", "f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "b1"}
_MAX_ARRAY_ELEMS = 50_000_000


@dataclass(frozen=True)
class DepthFrameMsg:
    """A robot's depth frame and camera pose, sent to the base station (centralized mode).

    ``depth_m`` is (H, W) float16: z-depth, NaN invalid, +inf nothing within range.
    """

    KIND: ClassVar[str] = "depth"
    robot_id: int
    seq: int
    stamp_s: float
    T_W_C: np.ndarray  # (4, 4) float64
    depth_m: np.ndarray  # (H, W) float16
    focal_px: float
    max_range_m: float


@dataclass(frozen=True)
class OdometryMsg:
    """A robot's estimated pose (broadcast to everyone)."""

    KIND: ClassVar[str] = "odom"
    robot_id: int
    stamp_s: float
    position_W: np.ndarray  # (3,) float64
    yaw_rad: float
    speed_mps: float
    odometer_m: float
    #: plan being followed (-1: none), index of the next waypoint on it, and whether the robot is idle
    plan_id: int
    next_waypoint: int
    idle: bool

    def pose_ok(self) -> bool:
        """Is the pose usable: a finite (3,) position and a finite yaw (the codec checks types, not values)?"""
        pos = np.asarray(self.position_W, float)
        return pos.shape == (3,) and bool(np.isfinite(pos).all()) and math.isfinite(self.yaw_rad)

    def values_ok(self) -> bool:
        """The pose usable (:meth:`pose_ok`) and the speed finite and >= 0 (a NaN speed made every closest-approach
        test of the TrafficPolicy NaN, and no standing teammate was ever seen standing)."""
        return self.pose_ok() and math.isfinite(self.speed_mps) and self.speed_mps >= 0


@dataclass(frozen=True)
class PathMsg:
    """A path: assigned by the base station (``target_id`` = the robot) or broadcast by a robot
    as its current path (``target_id`` = its own id) for the RedundancyCheck.

    ``viewpoint_keys`` are (k,) int64 spatial keys of the viewpoints (see planning), -1 for
    plain waypoints; ``eta_s`` the estimated time of arrival at each waypoint;
    ``segment_known_free`` (k,) bool whether the segment ending at each waypoint lies in known free
    space (the robot then need not look along it; entry 0 has no segment).
    """

    KIND: ClassVar[str] = "path"
    target_id: int
    plan_id: int
    stamp_s: float
    waypoints_W: np.ndarray  # (k, 3) float64
    viewpoint_keys: np.ndarray  # (k,) int64
    yaw_at: np.ndarray  # (k,) float64
    eta_s: np.ndarray  # (k,) float64
    segment_known_free: np.ndarray | None = None  # (k,) bool; None when built: all False

    def __post_init__(self) -> None:
        if self.segment_known_free is None:
            object.__setattr__(self, "segment_known_free", np.zeros(np.shape(self.waypoints_W)[:1], dtype=bool))


@dataclass(frozen=True)
class MissionStatusMsg:
    """Planner verdict: the mission goes on, or ended (no ISE left / time cap)."""

    KIND: ClassVar[str] = "status"
    stamp_s: float
    finished: bool
    reason: str
    n_ises: int
    n_ises_reachable: int


@dataclass(frozen=True)
class PatchMsg:
    """A completed TSDF patch (distributed mode); ``blob`` is agent.mapping.codec bytes."""

    KIND: ClassVar[str] = "patch"
    owner_id: int
    seq: int
    stamp_s: float
    blob: bytes


@dataclass(frozen=True)
class PatchIdsMsg:
    """The sender's full list of patch ids, as (owner, seq) pairs in a (n, 2) integer array (RobotCore sends int32)."""

    KIND: ClassVar[str] = "patch_ids"
    robot_id: int
    stamp_s: float
    ids: np.ndarray  # (n, 2) int32 or int64


@dataclass(frozen=True)
class PatchRequestMsg:
    """Ask ``responder_id`` for missing patches (n, 2) int64 (owner, seq)."""

    KIND: ClassVar[str] = "patch_req"
    requester_id: int
    responder_id: int
    stamp_s: float
    ids: np.ndarray  # (n, 2) int64


MESSAGE_TYPES: dict[str, type] = {cls.KIND: cls for cls in (
    DepthFrameMsg, OdometryMsg, PathMsg, MissionStatusMsg, PatchMsg, PatchIdsMsg, PatchRequestMsg)}

_cctx = zstandard.ZstdCompressor(level=3)
#: shuffled bytes are so regular that level 1 compresses them as well as level 3 (measured: 0.1 %)
_cctx_shuffled = zstandard.ZstdCompressor(level=1)
#: array codecs on the wire (``False``/``True`` kept from version 2)
_RAW, _ZSTD, _ZSTD_SHUFFLED = False, True, 2


def _shuffle(a: np.ndarray) -> bytes:
    """Bytes of ``a`` (C order, little-endian) regrouped: all first bytes, then all second bytes, ..."""
    flat = np.ascontiguousarray(a).reshape(-1)
    return np.ascontiguousarray(flat.view(np.uint8).reshape(flat.size, a.itemsize).T).tobytes()


def _unshuffle(data: bytes, itemsize: int) -> bytes:
    planes = np.frombuffer(data, dtype=np.uint8).reshape(itemsize, len(data) // itemsize)
    return np.ascontiguousarray(planes.T).tobytes()


def _pack_value(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        # np.require keeps 0-d arrays 0-d (np.ascontiguousarray would make them (1,))
        v = np.require(v, requirements="C")
        if v.dtype.byteorder == ">":
            v = v.astype(v.dtype.newbyteorder("<"))
        raw = v.tobytes()
        if len(raw) >= COMPRESS_MIN_BYTES:
            if v.itemsize > 1:
                packed, codec = _cctx_shuffled.compress(_shuffle(v)), _ZSTD_SHUFFLED
            else:
                packed, codec = _cctx.compress(raw), _ZSTD
            if len(packed) < len(raw):
                return ["nd", v.dtype.str[1:], list(v.shape), codec, packed]
        return ["nd", v.dtype.str[1:], list(v.shape), _RAW, raw]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


def _unpack_array(v: Any, version: int = VERSION) -> np.ndarray:
    if not (isinstance(v, list) and len(v) == 5 and v[0] == "nd"):
        raise DecodeError("expected an array field")
    _, dt, shape, compressed, data = v
    if dt not in _ALLOWED_DTYPES or not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise DecodeError(f"bad array header: dtype {dt!r}, shape {shape!r}")
    n = math.prod(shape) if shape else 1  # exact: np.prod would wrap around in int64
    if n > _MAX_ARRAY_ELEMS:
        raise DecodeError(f"array of {n} elements exceeds the limit")
    itemsize = np.dtype(dt).itemsize
    if not isinstance(data, bytes):
        raise DecodeError("array data is not bytes")
    shuffled = type(compressed) is int and compressed == _ZSTD_SHUFFLED and version >= 3
    if compressed is _RAW:
        pass
    elif compressed is _ZSTD or shuffled:
        if n == 0:
            raise DecodeError("an empty array cannot be compressed")
        data = bounded_zstd_decompress(data, n * itemsize, "array data")
    else:
        raise DecodeError(f"unknown array codec {compressed!r} (message version {version})")
    if len(data) != n * itemsize:
        raise DecodeError(f"array data has {len(data)} bytes, expected {n * itemsize}")
    if shuffled and itemsize > 1:
        data = _unshuffle(data, itemsize)
    return np.frombuffer(data, dtype=np.dtype("<" + dt) if itemsize > 1 else np.dtype(dt)).reshape(shape).copy()


def encode(msg: Any, mission_key: str, sender_id: int) -> bytes:
    """Serialise a message object (one of :data:`MESSAGE_TYPES`)."""
    kind = getattr(msg, "KIND", None)
    if kind not in MESSAGE_TYPES or type(msg) is not MESSAGE_TYPES[kind]:
        raise TypeError(f"not a fleetscan message: {type(msg).__name__}")
    body = [_pack_value(getattr(msg, f.name)) for f in dataclasses.fields(msg)]
    return msgpack.packb([MAGIC, VERSION, kind, mission_key, int(sender_id), body], use_bin_type=True)


def _coerce(field_type: Any, value: Any, name: str, version: int = VERSION) -> Any:
    t = field_type if isinstance(field_type, str) else getattr(field_type, "__name__", str(field_type))
    if "ndarray" in t:
        return _unpack_array(value, version)
    if t == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise DecodeError(f"field {name} must be an int")
        return value
    if t == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DecodeError(f"field {name} must be a number")
        return float(value)
    if t == "bool":
        if not isinstance(value, bool):
            raise DecodeError(f"field {name} must be a bool")
        return value
    if t == "str":
        if not isinstance(value, str):
            raise DecodeError(f"field {name} must be a string")
        return value
    if t == "bytes":
        if not isinstance(value, bytes):
            raise DecodeError(f"field {name} must be bytes")
        return value
    raise DecodeError(f"field {name}: unsupported type {t}")  # pragma: no cover


def decode(payload: bytes, mission_key: str, fleet_ids: frozenset[int] | set[int] | None = None) -> tuple[int, Any]:
    """Parse and validate a payload; returns ``(sender_id, message)``.

    Raises
    ------
    DecodeError
        For anything malformed, from another mission or version, or from a sender not in
        ``fleet_ids`` (when given; the base station has id 0 and must be in the set).
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise DecodeError("payload is not bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        top = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True,
                              max_bin_len=MAX_PAYLOAD_BYTES, max_str_len=1 << 20, max_array_len=1 << 20,
                              max_map_len=1 << 16)
    except Exception as exc:  # msgpack raises many types (ExtraData, ValueError, ...)
        raise DecodeError(f"payload does not decode as msgpack: {exc.__class__.__name__}") from exc
    if not (isinstance(top, list) and len(top) == 6):
        raise DecodeError("payload is not a fleetscan envelope")
    magic, version, kind, mission, sender, body = top
    if magic != MAGIC:
        raise DecodeError("bad magic")
    if type(version) is not int or version not in READABLE_VERSIONS:
        raise DecodeError(f"unsupported message version {version!r} (this build reads {READABLE_VERSIONS})")
    if mission != mission_key:
        raise DecodeError("message from another mission")
    if not isinstance(sender, int) or isinstance(sender, bool):
        raise DecodeError("bad sender id")
    if fleet_ids is not None and sender not in fleet_ids:
        raise DecodeError(f"sender {sender} is not in the fleet")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError(f"unknown message kind {kind!r}")
    fields = dataclasses.fields(cls)
    if not isinstance(body, list) or len(body) != len(fields):
        raise DecodeError(f"{kind}: expected {len(fields)} fields")
    values = {f.name: _coerce(f.type, v, f.name, version) for f, v in zip(fields, body)}
    return sender, cls(**values)
