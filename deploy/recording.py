"""Mission recordings: every message of a mission in an MCAP file, and a reader that checks and summarises one.

Layout of a recording
---------------------
* One MCAP channel per key expression (``fleetscan/<m>/robot/<id>/<kind>``,
  ``.../to/<dst>/<kind>``, ``.../patch/<owner>/<seq>``, the clock and monitor keys),
  with channel metadata ``sender``, ``kind`` and ``class`` (coordination /
  monitoring / sync, as the transports count them).
* One schema per message kind, named ``fleetscan.<kind>``, encoding
  :data:`SCHEMA_ENCODING`; its data is JSON naming the codec
  (``fleetscan.common.messages``), its version and the message's fields.
  Channel message encoding is ``msgpack``: a message's bytes are exactly the
  payload that went on the wire, so :func:`fleetscan.common.messages.decode`
  reads them back.  Clock and monitor objects (plain msgpack) use the schema
  ``fleetscan.control``.
* Log time is simulated time (ns) when known: the message's own ``stamp_s``
  when it decodes and has one, else the last simulated time seen (the
  lockstep clock's ``now``), else wall time since the recorder started.
  Publish time is the recorder's wall clock (ns since the epoch).
* Metadata records ``fleetscan.mission`` (mission key, fleet ids, the
  effective mission config as JSON) and ``fleetscan.faults`` (the fault plan
  as JSON, ``{}`` when the network was perfect).

Foxglove channels
-----------------
With ``foxglove=True`` (what ``fleetscan run --record`` and ``fleetscan record`` write) the recorder
also derives channels in Foxglove's well-known schemas, JSON-encoded (schema encoding ``jsonschema``,
message encoding ``json``, the official schema texts of :mod:`fleetscan.deploy.foxglove_schemas`),
at the same log times as the wire messages they come from, so the file opens in Foxglove as is:

* ``/robot_<id>/pose`` (``foxglove.PoseInFrame``, frame ``world``, yaw as a quaternion about z) and a
  ``/tf`` ``foxglove.FrameTransform`` ``world -> robot_<id>`` per odometry message;
* ``/robot_<id>/path`` (``foxglove.PosesInFrame``: the waypoints with their yaws) and
  ``/robot_<id>/viewpoints`` (only the waypoints with ``viewpoint_keys >= 0``) per path message, on
  the channel of the robot the path is for (``target_id``);
* ISE counts over time in :data:`STATUS_SCHEMA` (a small schema of ours, plottable):
  ``/mission/status`` from the base station's ``MissionStatusMsg`` (centralized; it is the only
  sender), ``/robot_<id>/status`` from each robot's own count (distributed: over Zenoh the robots'
  step / monitor reports, in process :func:`inproc_status_tap`), with ``n_ises_reachable`` null where
  the sender does not report it;
* ``/mission/mesh``: the final mesh once, a ``foxglove.SceneUpdate`` holding one entity with a
  ``TriangleListPrimitive`` (indexed, optional per-vertex colours), decimated by vertex clustering
  to at most :data:`MAX_MESH_TRIANGLES` triangles (:meth:`MissionRecorder.add_mesh`; for a file that
  is already finished, as the Zenoh recorder's is when the launcher extracts the mesh,
  :func:`append_mesh` rewrites it with the mesh added).

Derived channels carry the metadata ``derived_from`` (``odom`` / ``path`` / ``status`` / ``mesh``);
:func:`read_summary` lists them under ``derived`` (parsed as JSON, not as wire messages), apart from
the wire totals.  ``fleetscan replay FILE --paths OUT.png`` draws the paths figure from a recording
alone (:func:`render_paths`).

Two writers feed :class:`MissionRecorder`: the in-process runner calls
:meth:`MissionRecorder.record` for each message its bus sends
(``fleetscan run --transport inproc --record FILE``), and the recorder process
``fleetscan record --fleet FILE --out mission.mcap`` subscribes to the mission's
key expressions over Zenoh.  ``fleetscan replay FILE --summary`` reads either.

The recorder is a tap, not a participant: it declares no liveliness token and
publishes no mission data, so the lockstep clock does not wait for it.  It
records what reaches it: puts (broadcasts, unicasts, clock commands, step and
status reports), not patch queries and their replies (Zenoh gets go to the
holder's queryable only).  ``fleetscan run --transport zenoh --record FILE``
spawns it next to the fleet with ``--handshake``: the launcher probes on
``fleetscan/<m>/recorder/probe`` and starts the clock only once the recorder
has announced on ``.../recorder/ready`` that it hears the launcher and every
node, so nothing of the mission is lost to its start-up.  A robot respawned by
``--restart`` is heard again once Zenoh has reconnected the recorder to it (it
retries the endpoint; about a second on loopback, which the launcher does not
wait for).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import queue
import signal
import sys
import time

import msgpack
import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from fleetscan.common import keyexpr as kx
from fleetscan.common.errors import ConfigError, DecodeError, InputDataError
from fleetscan.common.messages import MESSAGE_TYPES, VERSION, decode
from fleetscan.deploy.foxglove_schemas import schema_bytes as foxglove_schema_bytes

log = logging.getLogger("fleetscan.recording")

#: schema encoding of the recording's schemas (JSON descriptions of fleetscan's msgpack messages)
SCHEMA_ENCODING = "fleetscan-msgpack-json"
MESSAGE_ENCODING = "msgpack"
CONTROL_SCHEMA = "fleetscan.control"
MISSION_METADATA = "fleetscan.mission"
FAULTS_METADATA = "fleetscan.faults"
#: message kinds the paper counts as coordination traffic (Table VII), as the transports classify them
COORDINATION_KINDS = frozenset({"depth", "odom", "path", "patch", "patch_ids", "patch_req", "status"})


def _json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def key_sender_kind(key_expr: str) -> tuple[int | None, str | None]:
    """``(sender, kind)`` of a mission key expression; ``(None, None)`` for clock / monitor / foreign keys."""
    parsed = kx.parse_data_key(key_expr)
    if parsed is not None:
        return parsed[0], parsed[2]
    patch = kx.parse_patch_key(key_expr)
    if patch is not None:
        return patch[0], "patch"
    if "/monitor/" in key_expr:
        return kx.parse_node(key_expr, "monitor"), None
    return None, None


def _schema_data(kind: str) -> bytes:
    if kind == "control":
        return json.dumps({"codec": "msgpack", "note": "clock commands, step reports and monitor status objects"}
                          ).encode()
    cls = MESSAGE_TYPES[kind]
    fields = [{"name": f.name, "type": f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))}
              for f in dataclasses.fields(cls)]
    return json.dumps({"codec": "fleetscan.common.messages", "codec_version": VERSION, "kind": kind,
                       "class": cls.__name__, "fields": fields,
                       "envelope": ["magic", "version", "kind", "mission_key", "sender_id", "body"]}).encode()


# ---------------------------------------------------------------------------- Foxglove channels
FOXGLOVE_SCHEMA_ENCODING = "jsonschema"
JSON_MESSAGE_ENCODING = "json"
WORLD_FRAME = "world"
TF_TOPIC = "/tf"
MESH_TOPIC = "/mission/mesh"
MISSION_STATUS_TOPIC = "/mission/status"
#: the final mesh is decimated (vertex clustering) to at most this many triangles: ~36 bytes of JSON per
#: triangle, so a capped mesh is ~3.6 MB in its message and ~1.1 MB in the file (measured: 80k triangles,
#: 2.9 MB of JSON, 0.9 MB once its chunk is zstd-ed)
MAX_MESH_TRIANGLES = 100_000
#: our schema of the ISE counts over time (not a Foxglove well-known one: any panel can plot its fields)
STATUS_SCHEMA = "fleetscan.MissionStatus"
STATUS_JSON_SCHEMA = {
    "title": STATUS_SCHEMA,
    "description": "ISE counts of a planner over time (fleetscan mission recordings)",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
                      "required": ["sec", "nsec"], "description": "simulated time of the count"},
        "stamp_s": {"type": "number", "description": "simulated time of the count (s)"},
        "source": {"type": "integer", "minimum": 0, "description": "node that counted (0: base station)"},
        "n_ises": {"type": ["integer", "null"], "minimum": 0,
                   "description": "informative surface elements (ISEs) in the last plan"},
        "n_ises_reachable": {"type": ["integer", "null"], "minimum": 0,
                             "description": "of them, reachable ones (null: the sender does not report it)"},
        "finished": {"type": "boolean", "description": "the planner declared the mission over"},
        "reason": {"type": ["string", "null"], "description": "why it is (or is not yet) over"},
    },
    "required": ["timestamp", "stamp_s", "source", "n_ises", "n_ises_reachable", "finished", "reason"],
}
#: wire kinds the Foxglove channels are derived from (only these are decoded for it)
DERIVED_KINDS = frozenset({"odom", "path", "status"})


def robot_topic(robot_id: int, what: str) -> str:
    """A derived channel of one robot: ``/robot_<id>/<what>``."""
    return f"/robot_{int(robot_id)}/{what}"


def robot_frame(robot_id: int) -> str:
    """The frame id of a robot's body in the ``/tf`` tree (child of :data:`WORLD_FRAME`)."""
    return f"robot_{int(robot_id)}"


def foxglove_time(t_s: float) -> dict:
    """``{"sec", "nsec"}`` of a non-negative time in seconds (Foxglove's ``time``)."""
    ns = int(round(max(0.0, float(t_s)) * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def yaw_quaternion(yaw_rad: float) -> dict:
    """The rotation by ``yaw_rad`` about the world z axis as a ``foxglove.Quaternion``."""
    half = 0.5 * float(yaw_rad)
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


#: positions are written to the micrometre (odometry is float32: its full float64 repr is noise)
POSITION_DECIMALS = 6


def _vec3(p) -> dict:
    return {"x": round(float(p[0]), POSITION_DECIMALS), "y": round(float(p[1]), POSITION_DECIMALS),
            "z": round(float(p[2]), POSITION_DECIMALS)}


def pose_in_frame(t_s: float, position_W, yaw_rad: float, frame_id: str = WORLD_FRAME) -> dict:
    """A ``foxglove.PoseInFrame`` message (position ``(3,)`` in metres, heading ``yaw_rad``)."""
    return {"timestamp": foxglove_time(t_s), "frame_id": frame_id,
            "pose": {"position": _vec3(position_W), "orientation": yaw_quaternion(yaw_rad)}}


def poses_in_frame(t_s: float, positions_W: np.ndarray, yaws_rad: np.ndarray, frame_id: str = WORLD_FRAME) -> dict:
    """A ``foxglove.PosesInFrame`` message.

    Parameters
    ----------
    positions_W : (k, 3) float64
    yaws_rad : (k,) float64
    """
    return {"timestamp": foxglove_time(t_s), "frame_id": frame_id,
            "poses": [{"position": _vec3(p), "orientation": yaw_quaternion(y)}
                      for p, y in zip(np.asarray(positions_W, float), np.asarray(yaws_rad, float))]}


def frame_transform(t_s: float, child_frame_id: str, position_W, yaw_rad: float,
                    parent_frame_id: str = WORLD_FRAME) -> dict:
    """A ``foxglove.FrameTransform``: the pose of ``child_frame_id`` in ``parent_frame_id``."""
    return {"timestamp": foxglove_time(t_s), "parent_frame_id": parent_frame_id, "child_frame_id": child_frame_id,
            "translation": _vec3(position_W), "rotation": yaw_quaternion(yaw_rad)}


def status_message(t_s: float, source: int, n_ises, n_ises_reachable, finished: bool, reason) -> dict:
    """A :data:`STATUS_SCHEMA` message (counts None: not reported)."""
    def count(v):
        return None if v is None else int(v)
    return {"timestamp": foxglove_time(t_s), "stamp_s": float(t_s), "source": int(source), "n_ises": count(n_ises),
            "n_ises_reachable": count(n_ises_reachable), "finished": bool(finished),
            "reason": None if reason is None else str(reason)}


def _row_keys(rows: np.ndarray) -> np.ndarray:
    """One sortable key per row of a (n, 3) non-negative int64 array: a packed int64 when the values fit in
    21 bits (1-D ``np.unique`` is ~10x faster than ``axis=0``), else a void view of the row."""
    rows = np.ascontiguousarray(rows, np.int64)
    if len(rows) == 0 or int(rows.max()) < (1 << 21):
        return (rows[:, 0] << 42) | (rows[:, 1] << 21) | rows[:, 2]
    return rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).reshape(-1)


def decimate_mesh(vertices_W: np.ndarray, faces: np.ndarray, max_triangles: int,
                  vertex_colors: np.ndarray | None = None):
    """Vertex-clustering decimation: merge the vertices in each cube of a grid, coarsened until at most
    ``max_triangles`` distinct non-degenerate triangles remain.

    Parameters
    ----------
    vertices_W : (n, 3) float64
    faces : (m, 3) int64
    max_triangles : int
        Cap (>= 1).
    vertex_colors : (n, c) float64 or None
        Per-vertex attributes averaged over each cluster (colours).

    Returns
    -------
    vertices_W : (n', 3) float64
        Cluster means (the input itself when ``m <= max_triangles``).
    faces : (m', 3) int64
        ``m' <= max_triangles``; a triangle keeps the orientation of its first source triangle.
    vertex_colors : (n', c) float64 or None
    cell_m : float
        Edge of the clustering grid (0.0: not decimated).
    """
    v = np.asarray(vertices_W, np.float64)
    f = np.asarray(faces, np.int64)
    if max_triangles < 1:
        raise ConfigError(f"max_triangles must be >= 1, got {max_triangles}")
    if len(f) <= max_triangles:
        return v, f, vertex_colors, 0.0
    edges = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2)
    # a triangle count falls about with the square of the cell edge (the surface is 2-D)
    cell = float(np.mean(edges)) * math.sqrt(len(f) / max_triangles)
    lo = v.min(axis=0)
    for _ in range(60):
        cells = np.floor((v - lo) / cell).astype(np.int64)
        _, cluster = np.unique(_row_keys(cells), return_inverse=True)
        cluster = cluster.reshape(-1)
        g = cluster[f]
        g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])]
        if len(g):
            _, first = np.unique(_row_keys(np.sort(g, axis=1)), return_index=True)
            g = g[np.sort(first)]
        if len(g) <= max_triangles:
            break
        cell *= 1.2
    else:  # pragma: no cover - 60 coarsenings grow the cell ~5e4-fold: one cell holds everything
        g = g[:0]
    n_clusters = int(cluster.max()) + 1
    counts = np.bincount(cluster, minlength=n_clusters).astype(np.float64)
    means = np.stack([np.bincount(cluster, v[:, k], n_clusters) for k in range(3)], axis=1) / counts[:, None]
    colors = None
    if vertex_colors is not None:
        c = np.asarray(vertex_colors, np.float64)
        colors = np.stack([np.bincount(cluster, c[:, k], n_clusters) for k in range(c.shape[1])], axis=1) \
            / counts[:, None]
    used, g = np.unique(g, return_inverse=True)
    g = g.reshape(-1, 3)
    return means[used], g, (None if colors is None else colors[used]), cell


#: colour of a mesh without per-vertex colours (light grey, opaque)
MESH_COLOR = {"r": 0.75, "g": 0.75, "b": 0.72, "a": 1.0}


def mesh_scene_update(t_s: float, vertices_W: np.ndarray, faces: np.ndarray,
                      vertex_colors: np.ndarray | None = None, entity_id: str = "final_mesh") -> dict:
    """A ``foxglove.SceneUpdate`` with one entity holding the mesh as an indexed ``TriangleListPrimitive``.

    Parameters
    ----------
    vertices_W : (n, 3) float64
        World frame, metres (written to 0.1 mm).
    faces : (m, 3) int
        Indices into ``vertices_W``.
    vertex_colors : (n, 3) or (n, 4) uint8 (0..255) or float (0..1), or None
        Per-vertex colours; None: the whole mesh in :data:`MESH_COLOR`.
    """
    v = np.round(np.asarray(vertices_W, np.float64), 4)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    points = [{"x": x, "y": y, "z": z} for x, y, z in v.tolist()]
    colors = []
    if vertex_colors is not None:
        c = np.asarray(vertex_colors)
        c = c / 255.0 if c.dtype.kind in "ui" else c.astype(np.float64)
        if c.shape[1] == 3:
            c = np.hstack([c, np.ones((len(c), 1))])
        colors = [{"r": r, "g": g, "b": b, "a": a} for r, g, b, a in np.round(np.clip(c, 0.0, 1.0), 3).tolist()]
    identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    entity = {"timestamp": foxglove_time(t_s), "frame_id": WORLD_FRAME, "id": entity_id,
              "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
              "metadata": [{"key": "triangles", "value": str(len(f))}, {"key": "vertices", "value": str(len(v))}],
              "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
              "triangles": [{"pose": identity, "points": points, "color": MESH_COLOR, "colors": colors,
                             "indices": f.reshape(-1).tolist()}],
              "texts": [], "models": []}
    return {"deletions": [], "entities": [entity]}


def _check_mesh(vertices_W, faces, vertex_colors):
    v = np.asarray(vertices_W, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise InputDataError(f"mesh vertices must be a finite (n, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "ui" or (len(f) and (f.min() < 0 or f.max() >= len(v))):
        raise InputDataError(f"mesh faces must be (m, 3) integer indices into {len(v)} vertices")
    c = None
    if vertex_colors is not None:
        c = np.asarray(vertex_colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4) or c.dtype.kind not in "uif":
            raise InputDataError(f"vertex colours must be ({len(v)}, 3 or 4), got {c.shape} {c.dtype}")
        c = c.astype(np.float64) / 255.0 if c.dtype.kind in "ui" else c.astype(np.float64)
    return v, f.astype(np.int64), c


def load_mesh_file(path: str):
    """``(vertices_W (n, 3) float64, faces (m, 3) int64, vertex_colors (n, 4) float64 or None)`` of a mesh file.

    Raises
    ------
    InputDataError
        If the file is missing or not a triangle mesh.
    """
    import trimesh

    if not os.path.isfile(path):
        raise InputDataError(f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for bad files
        raise InputDataError(f"{path} is not a readable mesh: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh):  # an empty file loads as an empty Scene
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), None
    colors = None
    if getattr(mesh.visual, "kind", None) == "vertex":
        colors = np.asarray(mesh.visual.vertex_colors, np.float64) / 255.0
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), colors


class _JsonChannels:
    """Registers Foxglove JSON channels on an MCAP writer on first use and writes their messages."""

    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        self.bytes = 0
        self.skipped = 0

    def _schema(self, name: str) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            data = (json.dumps(STATUS_JSON_SCHEMA).encode() if name == STATUS_SCHEMA
                    else foxglove_schema_bytes(name))
            sid = self._schemas[name] = self._writer.register_schema(name, FOXGLOVE_SCHEMA_ENCODING, data)
        return sid

    def write(self, topic: str, schema_name: str, log_time_ns: int, publish_time_ns: int, obj: dict,
              derived_from: str) -> bool:
        """Append one message; False (and counted in :attr:`skipped`) if it holds a non-finite number."""
        try:
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        except ValueError:  # NaN / inf: not JSON; the wire record keeps the message as it was
            self.skipped += 1
            return False
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._writer.register_channel(
                topic, JSON_MESSAGE_ENCODING, self._schema(schema_name),
                {"derived_from": derived_from, "class": "derived"})
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        self._writer.add_message(ch, log_time=log_time_ns, data=data, publish_time=publish_time_ns, sequence=seq)
        self.messages += 1
        self.bytes += len(data)
        return True


def write_mesh(channels: _JsonChannels, t_sim_s: float, publish_time_ns: int, vertices_W, faces,
               vertex_colors=None, max_triangles: int = MAX_MESH_TRIANGLES) -> int:
    """Decimate (if over ``max_triangles``) and write the mesh on :data:`MESH_TOPIC`; returns its triangle count."""
    v, f, c = _check_mesh(vertices_W, faces, vertex_colors)
    n_in = len(f)
    v, f, c, cell_m = decimate_mesh(v, f, max_triangles, c)
    if cell_m > 0.0:
        log.info("final mesh decimated from %d to %d triangles (cluster cell %.3f m) for the recording",
                 n_in, len(f), cell_m)
    msg = mesh_scene_update(t_sim_s, v, f, c)
    channels.write(MESH_TOPIC, "foxglove.SceneUpdate", int(round(max(0.0, t_sim_s) * 1e9)), publish_time_ns, msg,
                   "mesh")
    return len(f)


class MissionRecorder:
    """Write a mission's messages to an MCAP file.

    Parameters
    ----------
    path : str
        Output file (its folder is created).
    mission_key : str
        The codec's mission key (decoding a message needs it; stored in the metadata).
    fleet_ids : iterable of int
        Valid senders (0 = base station).
    config : dict or None
        The effective mission config (``common.config.as_dict``), stored as metadata.
    fault_plan : dict or None
        ``FaultPlan.to_dict()``, stored as metadata (``{}`` for a perfect network).
    clock : callable
        Wall clock in seconds for publish times and the fallback log time (injectable for tests).
    foxglove : bool
        Also write the derived Foxglove channels (module docstring) next to the wire channels.
    """

    def __init__(self, path: str, mission_key: str, fleet_ids, config: dict | None = None,
                 fault_plan: dict | None = None, clock=time.time, foxglove: bool = False) -> None:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self.path = path
        self.mission_key = mission_key
        self.fleet_ids = frozenset(int(i) for i in fleet_ids)
        self._clock = clock
        self._t0_wall = clock()
        self._fh = open(path, "wb")
        self._writer = Writer(self._fh)
        self._writer.start(profile="", library="fleetscan")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        self.bytes = 0
        self.last_sim_s: float | None = None
        self._closed = False
        self.foxglove = bool(foxglove)
        self._json = _JsonChannels(self._writer)
        #: triangles of the mesh written by :meth:`add_mesh` (None: none yet)
        self.mesh_triangles: int | None = None
        self._writer.add_metadata(MISSION_METADATA, {"mission_key": mission_key,
                                                     "fleet_ids": _json(sorted(self.fleet_ids)),
                                                     "config": _json(config or {})})
        self._writer.add_metadata(FAULTS_METADATA, {"plan": _json(fault_plan or {})})

    def _channel(self, key_expr: str, kind: str | None, sender: int | None) -> int:
        ch = self._channels.get(key_expr)
        if ch is not None:
            return ch
        schema_name = CONTROL_SCHEMA if kind not in MESSAGE_TYPES else f"fleetscan.{kind}"
        sid = self._schemas.get(schema_name)
        if sid is None:
            sid = self._schemas[schema_name] = self._writer.register_schema(
                schema_name, SCHEMA_ENCODING, _schema_data(kind if kind in MESSAGE_TYPES else "control"))
        cls = ("coordination" if kind in COORDINATION_KINDS else "monitoring" if "/monitor/" in key_expr
               else "sync")
        meta = {"kind": kind or "control", "class": cls, "sender": "" if sender is None else str(sender)}
        ch = self._channels[key_expr] = self._writer.register_channel(key_expr, MESSAGE_ENCODING, sid, meta)
        return ch

    def record(self, t_sim_s: float | None, key_expr: str, payload_bytes: bytes, sender: int | None = None) -> None:
        """Append one message.

        Parameters
        ----------
        t_sim_s : float or None
            Simulated time of the send; None: the message's ``stamp_s`` if it decodes, else the
            last simulated time recorded, else wall time since the recorder started.
        key_expr : str
            Key expression the payload was put on (the channel).
        payload_bytes : bytes
            The payload exactly as sent.
        sender : int or None
            Sending node (None: parsed from the key expression).
        """
        if self._closed:
            raise RuntimeError("recorder is closed")
        key_sender, kind = key_sender_kind(key_expr)
        if sender is None:
            sender = key_sender
        payload = bytes(payload_bytes)
        msg = None
        if kind in MESSAGE_TYPES and (t_sim_s is None or (self.foxglove and kind in DERIVED_KINDS)):
            msg = self._decode(payload)
        if t_sim_s is None:
            t_sim_s = self._stamp_of(payload, kind, msg)
        if t_sim_s is None:
            t_sim_s = self.last_sim_s if self.last_sim_s is not None else self._clock() - self._t0_wall
        t_sim_s = max(0.0, float(t_sim_s))
        self.last_sim_s = t_sim_s if self.last_sim_s is None else max(self.last_sim_s, t_sim_s)
        ch = self._channel(key_expr, kind, sender)
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        log_ns, pub_ns = int(round(t_sim_s * 1e9)), int(self._clock() * 1e9)
        self._writer.add_message(ch, log_time=log_ns, data=payload, publish_time=pub_ns, sequence=seq)
        self.messages += 1
        self.bytes += len(payload)
        if self.foxglove:
            if msg is not None:
                self._derive(msg, sender, log_ns, pub_ns)
            elif kind is None:
                self._derive_report(key_expr, payload, t_sim_s, log_ns, pub_ns)

    def _decode(self, payload: bytes):
        try:
            return decode(payload, self.mission_key, self.fleet_ids)[1]
        except DecodeError:
            return None

    def _stamp_of(self, payload: bytes, kind: str | None, msg=None) -> float | None:
        if kind in MESSAGE_TYPES:
            if msg is None:
                msg = self._decode(payload)
            stamp = getattr(msg, "stamp_s", None)
            return float(stamp) if stamp is not None else None
        try:  # the lockstep clock's commands carry the simulated time
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:  # noqa: BLE001 - a control payload that is not msgpack has no time
            return None
        if isinstance(obj, dict) and isinstance(obj.get("now"), (int, float)) and not isinstance(obj["now"], bool):
            return float(obj["now"])
        return None

    # ------------------------------------------------------------------ derived Foxglove channels
    @property
    def derived_messages(self) -> int:
        """Messages written on the derived (JSON) channels."""
        return self._json.messages

    @property
    def derived_bytes(self) -> int:
        return self._json.bytes

    def _derive(self, msg, sender: int | None, log_ns: int, pub_ns: int) -> None:
        """The Foxglove messages of one decoded wire message (at its log time)."""
        t = log_ns / 1e9
        stamp = float(getattr(msg, "stamp_s", t))
        if msg.KIND == "odom":
            rid = msg.robot_id
            pos = np.asarray(msg.position_W, float).reshape(-1)
            if pos.shape != (3,):
                return
            self._json.write(robot_topic(rid, "pose"), "foxglove.PoseInFrame", log_ns, pub_ns,
                             pose_in_frame(stamp, pos, msg.yaw_rad), "odom")
            self._json.write(TF_TOPIC, "foxglove.FrameTransform", log_ns, pub_ns,
                             frame_transform(stamp, robot_frame(rid), pos, msg.yaw_rad), "odom")
        elif msg.KIND == "path":
            wps = np.asarray(msg.waypoints_W, float)
            keys = np.asarray(msg.viewpoint_keys).reshape(-1)
            yaws = np.asarray(msg.yaw_at, float).reshape(-1)
            k = len(keys)
            if wps.reshape(-1).size != 3 * k or len(yaws) != k:
                return  # inconsistent lengths: nothing sensible to draw (the wire record keeps it)
            wps = wps.reshape(k, 3)
            rid = msg.target_id
            self._json.write(robot_topic(rid, "path"), "foxglove.PosesInFrame", log_ns, pub_ns,
                             poses_in_frame(stamp, wps, yaws), "path")
            vp = keys >= 0
            self._json.write(robot_topic(rid, "viewpoints"), "foxglove.PosesInFrame", log_ns, pub_ns,
                             poses_in_frame(stamp, wps[vp], yaws[vp]), "path")
        elif msg.KIND == "status":
            self._write_status(log_ns, pub_ns, stamp, sender or 0, msg.n_ises, msg.n_ises_reachable, msg.finished,
                               msg.reason)

    def _derive_report(self, key_expr: str, payload: bytes, t_s: float, log_ns: int, pub_ns: int) -> None:
        """A robot's own ISE count from its step report (lockstep) or monitor report (realtime).

        The base station's reports are left out: its count is on the wire (``MissionStatusMsg``)."""
        step_report = "/clock/done/" in key_expr
        sender = kx.parse_node(key_expr, "done" if step_report else "monitor")
        if sender is None or sender == 0 or sender not in self.fleet_ids:
            return
        try:
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:  # noqa: BLE001 - not a report
            return
        if not isinstance(obj, dict):
            return
        st = obj.get("status") if step_report else obj
        if not isinstance(st, dict):
            return
        n = st.get("n_ises")
        if not isinstance(n, int) or isinstance(n, bool):
            return  # no plan yet, or a robot that does not plan (centralized)
        self._write_status(log_ns, pub_ns, t_s, sender, n, None, bool(st.get("finished")), st.get("reason"))

    def _write_status(self, log_ns: int, pub_ns: int, t_s: float, source: int, n_ises, n_ises_reachable,
                      finished: bool, reason) -> None:
        topic = MISSION_STATUS_TOPIC if int(source) == 0 else robot_topic(source, "status")
        self._json.write(topic, STATUS_SCHEMA, log_ns, pub_ns,
                         status_message(t_s, source, n_ises, n_ises_reachable, finished, reason), "status")

    def add_status(self, t_sim_s: float, source: int, n_ises, n_ises_reachable, finished: bool, reason) -> None:
        """Append an ISE count of node ``source`` (0: the base station, on :data:`MISSION_STATUS_TOPIC`;
        a robot on ``/robot_<id>/status``) at simulated time ``t_sim_s`` (counts None: not reported)."""
        if self._closed:
            raise RuntimeError("recorder is closed")
        t = max(0.0, float(t_sim_s))
        self._write_status(int(round(t * 1e9)), int(self._clock() * 1e9), t, source, n_ises, n_ises_reachable,
                           finished, reason)

    def add_mesh(self, t_sim_s: float, vertices_W, faces, vertex_colors=None,
                 max_triangles: int = MAX_MESH_TRIANGLES) -> int:
        """Write the final mesh once on :data:`MESH_TOPIC` (a ``foxglove.SceneUpdate``).

        Parameters
        ----------
        t_sim_s : float
            Simulated time of the mesh (the mission's end).
        vertices_W : (n, 3) float64
        faces : (m, 3) int
        vertex_colors : (n, 3|4) uint8 or float in [0, 1], or None
        max_triangles : int
            Cap; a larger mesh is decimated by vertex clustering (:func:`decimate_mesh`).

        Returns
        -------
        int
            Triangles written.

        Raises
        ------
        InputDataError
            For arrays that are not a mesh.
        RuntimeError
            If a mesh was already written or the recorder is closed.
        """
        if self._closed:
            raise RuntimeError("recorder is closed")
        if self.mesh_triangles is not None:
            raise RuntimeError("the recording already holds the final mesh")
        self.mesh_triangles = write_mesh(self._json, t_sim_s, int(self._clock() * 1e9), vertices_W, faces,
                                         vertex_colors, max_triangles)
        return self.mesh_triangles

    def add_mesh_file(self, path: str, t_sim_s: float | None = None, max_triangles: int = MAX_MESH_TRIANGLES) -> int:
        """:meth:`add_mesh` of a mesh file (``DIR/mesh.ply``); time None: the last simulated time recorded."""
        v, f, c = load_mesh_file(path)
        t = t_sim_s if t_sim_s is not None else (self.last_sim_s or 0.0)
        return self.add_mesh(t, v, f, c, max_triangles)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------- reading
def read_summary(path: str) -> dict:
    """Per-topic counts, bytes and decode results of a recording, and its metadata.

    Every message on a fleetscan-message channel is decoded with
    :func:`fleetscan.common.messages.decode` (mission key and fleet from the
    metadata); control channels are parsed as msgpack; derived Foxglove channels
    (message encoding ``json``) are parsed as JSON objects and reported apart:
    ``topics``, ``kinds``, ``messages``, ``bytes`` and ``log_time_s`` are the wire
    record's alone, ``decode_failures`` counts both.

    Returns
    -------
    dict
        ``{"metadata": {name: dict}, "topics": {key: {"kind", "class", "messages", "bytes",
        "decoded", "failed"}}, "kinds": {kind: {"messages", "bytes"}}, "messages", "bytes",
        "decode_failures", "log_time_s": [first, last], "derived": {topic: {"schema",
        "derived_from", "messages", "bytes", "failed"}}, "file_bytes"}``

    Raises
    ------
    InputDataError
        If the file is missing or is not an MCAP recording.
    """
    if not os.path.isfile(path):
        raise InputDataError(f"recording not found: {path}")
    topics: dict = {}
    kinds: dict = {}
    derived: dict = {}
    meta: dict = {}
    first = last = None
    failures = 0
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for rec in reader.iter_metadata():
                meta[rec.name] = dict(rec.metadata)
            mission = meta.get(MISSION_METADATA, {})
            mission_key = mission.get("mission_key")
            fleet = frozenset(json.loads(mission.get("fleet_ids", "[]")))
            fh.seek(0)
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.message_encoding == JSON_MESSAGE_ENCODING:
                    drow = derived.setdefault(channel.topic, {
                        "schema": schema.name if schema is not None else "",
                        "derived_from": channel.metadata.get("derived_from", ""),
                        "messages": 0, "bytes": 0, "failed": 0})
                    drow["messages"] += 1
                    drow["bytes"] += len(message.data)
                    try:
                        ok = isinstance(json.loads(message.data), dict)
                    except ValueError:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
                        ok = False
                    drow["failed"] += 0 if ok else 1
                    failures += 0 if ok else 1
                    continue
                kind = channel.metadata.get("kind", "control")
                row = topics.setdefault(channel.topic, {"kind": kind, "class": channel.metadata.get("class", ""),
                                                        "messages": 0, "bytes": 0, "decoded": 0, "failed": 0})
                row["messages"] += 1
                row["bytes"] += len(message.data)
                k = kinds.setdefault(kind, {"messages": 0, "bytes": 0})
                k["messages"] += 1
                k["bytes"] += len(message.data)
                t = message.log_time / 1e9
                first = t if first is None else min(first, t)
                last = t if last is None else max(last, t)
                ok = True
                if schema is not None and schema.name != CONTROL_SCHEMA:
                    try:
                        _, msg = decode(message.data, mission_key, fleet or None)
                        ok = msg.KIND == kind
                    except DecodeError:
                        ok = False
                else:
                    try:
                        msgpack.unpackb(message.data, raw=False)
                    except Exception:  # noqa: BLE001 - counted as a failure
                        ok = False
                row["decoded" if ok else "failed"] += 1
                failures += 0 if ok else 1
    except (ValueError, EOFError, OSError) as exc:
        raise InputDataError(f"{path} is not a readable MCAP recording: {exc}") from exc
    except Exception as exc:  # mcap raises its own error types for bad files
        if exc.__class__.__module__.startswith("mcap"):
            raise InputDataError(f"{path} is not a readable MCAP recording: {exc}") from exc
        raise
    return {"metadata": meta, "topics": dict(sorted(topics.items())), "kinds": dict(sorted(kinds.items())),
            "messages": sum(r["messages"] for r in topics.values()), "bytes": sum(r["bytes"] for r in topics.values()),
            "decode_failures": failures, "log_time_s": [first, last], "derived": dict(sorted(derived.items())),
            "file_bytes": os.path.getsize(path)}


def replay_main(argv: list[str] | None = None) -> int:
    """``fleetscan replay FILE [--summary] [--json] [--paths OUT.png]``."""
    ap = argparse.ArgumentParser(prog="fleetscan replay", description="summarise and check a mission recording")
    ap.add_argument("file", help="an MCAP file written by fleetscan run --record or fleetscan record")
    ap.add_argument("--summary", action="store_true", help="per-topic counts and bytes (the default)")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    ap.add_argument("--paths", metavar="OUT.png",
                    help="draw the robots' paths, viewpoints and the final mesh (top and side views) from the "
                         "recording alone")
    args = ap.parse_args(argv)
    s = read_summary(args.file)
    if args.paths:
        info = render_paths(args.file, args.paths)
        print(f"paths figure: {args.paths} ({len(info['robots'])} robots, {info['viewpoints']} viewpoints, "
              f"mesh: {info['mesh_triangles'] if info['mesh_triangles'] is not None else 'none'} triangles)")
        if not (args.summary or args.json):
            return 0 if s["decode_failures"] == 0 else 1
    if args.json:
        print(json.dumps(s, indent=2))
        return 0 if s["decode_failures"] == 0 else 1
    mission = s["metadata"].get(MISSION_METADATA, {})
    print(f"{args.file}: mission {mission.get('mission_key')!r}, {s['messages']} messages, {s['bytes']} bytes, "
          f"log time {s['log_time_s'][0]} .. {s['log_time_s'][1]} s, file {s['file_bytes']} bytes")
    print(f"fault plan: {s['metadata'].get(FAULTS_METADATA, {}).get('plan', '(none recorded)')}")
    print(f"{'kind':<12} {'messages':>9} {'bytes':>12}")
    for kind, row in s["kinds"].items():
        print(f"{kind:<12} {row['messages']:>9} {row['bytes']:>12}")
    print(f"\n{'topic':<60} {'class':<13} {'msgs':>7} {'bytes':>11} {'failed':>6}")
    for key, row in s["topics"].items():
        print(f"{key:<60} {row['class']:<13} {row['messages']:>7} {row['bytes']:>11} {row['failed']:>6}")
    if s["derived"]:
        print(f"\n{'Foxglove channel (JSON)':<28} {'schema':<26} {'from':<7} {'msgs':>7} {'bytes':>11} {'failed':>6}")
        for topic, row in s["derived"].items():
            print(f"{topic:<28} {row['schema']:<26} {row['derived_from']:<7} {row['messages']:>7} "
                  f"{row['bytes']:>11} {row['failed']:>6}")
    else:
        print("\nno Foxglove channels (recorded without them)")
    print(f"\nevery message decodes: {s['decode_failures'] == 0} ({s['decode_failures']} failures)")
    return 0 if s["decode_failures"] == 0 else 1


# ---------------------------------------------------------------------------- reading paths and the mesh back
@dataclasses.dataclass
class RecordedTracks:
    """What the paths figure needs, read back from a recording.

    Attributes
    ----------
    mission_key : str or None
    trajectories : dict int -> (n, 3) float64
        Each robot's odometry positions in log-time order.
    times_s : dict int -> (n,) float64
        Their stamps.
    viewpoints : dict int -> (k, 3) float64
        The distinct viewpoints (by spatial key, last position) of every path sent to the robot.
    mesh : tuple ((v, 3) float64, (m, 3) int64) or None
        The recorded final mesh.
    """

    mission_key: str | None
    trajectories: dict
    times_s: dict
    viewpoints: dict
    mesh: tuple | None


def _open_recording(path: str):
    if not os.path.isfile(path):
        raise InputDataError(f"recording not found: {path}")
    return open(path, "rb")


def _mesh_of_scene_update(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of every triangle list in a ``foxglove.SceneUpdate`` JSON message (world frame:
    primitive poses are identity here, as :func:`mesh_scene_update` writes them)."""
    obj = json.loads(data)
    verts, faces, base = [], [], 0
    for ent in obj.get("entities", []):
        for tri in ent.get("triangles", []):
            pts = np.array([[p["x"], p["y"], p["z"]] for p in tri.get("points", [])], np.float64).reshape(-1, 3)
            idx = np.asarray(tri.get("indices") or np.arange(len(pts)), np.int64).reshape(-1, 3)
            verts.append(pts)
            faces.append(idx + base)
            base += len(pts)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(faces)


def read_tracks(path: str) -> RecordedTracks:
    """Odometry tracks, viewpoints and the final mesh of a recording (from the lossless wire channels;
    the mesh from :data:`MESH_TOPIC`).

    Raises
    ------
    InputDataError
        If the file is missing or not an MCAP recording.
    """
    tracks: dict[int, list] = {}
    stamps: dict[int, list] = {}
    vps: dict[int, dict] = {}
    mesh = None
    with _open_recording(path) as fh:
        try:
            reader = make_reader(fh)
            meta = {rec.name: dict(rec.metadata) for rec in reader.iter_metadata()}
            mission = meta.get(MISSION_METADATA, {})
            mission_key = mission.get("mission_key")
            fleet = frozenset(json.loads(mission.get("fleet_ids", "[]"))) or None
            summary = reader.get_summary()
            topics = None
            if summary is not None:
                topics = [c.topic for c in summary.channels.values()
                          if c.metadata.get("kind") in ("odom", "path") or c.topic == MESH_TOPIC]
            for _, channel, message in reader.iter_messages(topics=topics):
                if channel.topic == MESH_TOPIC:
                    mesh = _mesh_of_scene_update(message.data)
                    continue
                if channel.message_encoding != MESSAGE_ENCODING or channel.metadata.get("kind") not in ("odom", "path"):
                    continue
                try:
                    _, msg = decode(message.data, mission_key, fleet)
                except DecodeError:
                    continue  # read_summary reports it; a figure draws what decodes
                if msg.KIND == "odom":
                    tracks.setdefault(msg.robot_id, []).append(np.asarray(msg.position_W, float).reshape(3))
                    stamps.setdefault(msg.robot_id, []).append(float(msg.stamp_s))
                elif msg.KIND == "path":
                    keys = np.asarray(msg.viewpoint_keys).reshape(-1)
                    wps = np.asarray(msg.waypoints_W, float)
                    if wps.size != 3 * len(keys):
                        continue
                    d = vps.setdefault(msg.target_id, {})
                    for key, p in zip(keys, wps.reshape(-1, 3)):
                        if key >= 0:
                            d[int(key)] = p
        except (ValueError, EOFError, OSError, KeyError, TypeError) as exc:
            raise InputDataError(f"{path} is not a readable MCAP recording: {exc}") from exc
        except Exception as exc:  # mcap raises its own error types for bad files
            if exc.__class__.__module__.startswith("mcap"):
                raise InputDataError(f"{path} is not a readable MCAP recording: {exc}") from exc
            raise
    return RecordedTracks(mission_key=mission_key,
                          trajectories={r: np.asarray(v, float).reshape(-1, 3) for r, v in sorted(tracks.items())},
                          times_s={r: np.asarray(v, float) for r, v in sorted(stamps.items())},
                          viewpoints={r: np.asarray(list(d.values()), float).reshape(-1, 3)
                                      for r, d in sorted(vps.items())},
                          mesh=mesh)


def render_paths(recording_path: str, out_png: str) -> dict:
    """The paths figure (:func:`fleetscan.deploy.run.paths_figure`) of a recording alone: each robot's
    odometry track in its colour, its viewpoints as markers, the recorded final mesh (if any) as the light
    background; top and side views.

    Returns
    -------
    dict
        ``{"robots": [ids], "viewpoints": total count, "mesh_triangles": int or None}``
    """
    import types

    import trimesh

    from fleetscan.deploy.run import paths_figure

    tr = read_tracks(recording_path)
    if tr.mesh is not None and len(tr.mesh[1]):
        structure = trimesh.Trimesh(vertices=tr.mesh[0], faces=tr.mesh[1], process=False)
    else:
        structure = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64), process=False)
    scene = types.SimpleNamespace(name=f"{tr.mission_key} (recording)", structure=structure)
    starts = {r: t[0] for r, t in tr.trajectories.items() if len(t)}
    out_dir = os.path.dirname(os.path.abspath(out_png))
    os.makedirs(out_dir, exist_ok=True)
    paths_figure(scene, tr.trajectories, starts, out_png, viewpoints=tr.viewpoints)
    return {"robots": sorted(tr.trajectories), "viewpoints": int(sum(len(v) for v in tr.viewpoints.values())),
            "mesh_triangles": None if tr.mesh is None else int(len(tr.mesh[1]))}


def append_mesh(recording_path: str, vertices_W, faces, t_sim_s: float | None = None, vertex_colors=None,
                max_triangles: int = MAX_MESH_TRIANGLES) -> int:
    """Add the final mesh to a finished recording.

    An MCAP file cannot be appended to after its footer, so the file is rewritten: every schema,
    channel, message (same log / publish times and sequence numbers), metadata and attachment is
    copied to ``<path>.tmp``, the mesh is written on :data:`MESH_TOPIC` (replacing one already
    there), and the copy replaces the original atomically (a failure leaves the original as it
    was).  Used for the Zenoh recorder's file, which that process has finished before the launcher
    extracts the mesh from the robots' reports.

    Parameters
    ----------
    t_sim_s : float or None
        Time of the mesh; None: the last log time of the recording.

    Returns
    -------
    int
        Triangles written (after the cap).

    Raises
    ------
    InputDataError
        If the recording is missing, unreadable or unfinished (no summary), or the arrays are not a mesh.
    """
    _check_mesh(vertices_W, faces, vertex_colors)
    tmp = recording_path + ".tmp"
    try:
        with _open_recording(recording_path) as fin:
            reader = make_reader(fin)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None:
                raise InputDataError(f"{recording_path} has no summary (unfinished recording): cannot add the mesh")
            with open(tmp, "wb") as fout:
                w = Writer(fout)
                w.start(profile=header.profile, library=header.library)
                for md in reader.iter_metadata():
                    w.add_metadata(md.name, dict(md.metadata))
                sid = {k: w.register_schema(sc.name, sc.encoding, sc.data) for k, sc in summary.schemas.items()}
                cid = {k: w.register_channel(ch.topic, ch.message_encoding, sid.get(ch.schema_id, 0),
                                             dict(ch.metadata))
                       for k, ch in summary.channels.items() if ch.topic != MESH_TOPIC}
                last_ns = 0
                for _, ch, m in reader.iter_messages(log_time_order=False):
                    last_ns = max(last_ns, m.log_time)
                    if ch.id in cid:
                        w.add_message(cid[ch.id], log_time=m.log_time, data=m.data, publish_time=m.publish_time,
                                      sequence=m.sequence)
                for at in reader.iter_attachments():
                    w.add_attachment(at.create_time, at.log_time, at.name, at.media_type, at.data)
                channels = _JsonChannels(w)
                channels._schemas.update({sc.name: sid[k] for k, sc in summary.schemas.items()
                                          if sc.encoding == FOXGLOVE_SCHEMA_ENCODING})
                t = t_sim_s if t_sim_s is not None else last_ns / 1e9
                n = write_mesh(channels, t, int(time.time() * 1e9), vertices_W, faces, vertex_colors, max_triangles)
                w.finish()
    except InputDataError:
        _remove_quietly(tmp)
        raise
    except Exception as exc:
        _remove_quietly(tmp)
        if isinstance(exc, (ValueError, EOFError, OSError)) or exc.__class__.__module__.startswith("mcap"):
            raise InputDataError(f"{recording_path} is not a readable MCAP recording: {exc}") from exc
        raise
    os.replace(tmp, recording_path)
    return n


def append_mesh_file(recording_path: str, mesh_path: str, t_sim_s: float | None = None,
                     max_triangles: int = MAX_MESH_TRIANGLES) -> int:
    """:func:`append_mesh` of a mesh file (``DIR/mesh.ply``)."""
    v, f, c = load_mesh_file(mesh_path)
    return append_mesh(recording_path, v, f, t_sim_s, c, max_triangles)


def _remove_quietly(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def inproc_status_tap(recorder: MissionRecorder, mission, inner=None):
    """A ``progress(now_s, info)`` callback that records each planning robot's ISE counts every tick.

    In process nothing carries a distributed robot's counts on the wire (only the base station
    publishes ``MissionStatusMsg``; over Zenoh the robots' step reports do), so the runner hands
    this to :class:`fleetscan.sims.mission.InprocMission` (``mission.progress``) to get the
    ``/robot_<id>/status`` channels; ``inner`` is the callback it wraps (None: none).
    """
    def on_progress(now_s: float, info: dict) -> None:
        if recorder.foxglove and not recorder.closed:
            for rt in mission.robots:
                core = rt.core
                if rt.robot_id in mission.dead or getattr(core, "planner", None) is None:
                    continue
                stats = core.last_plan_stats or {}
                if stats.get("n_ises") is not None:
                    recorder.add_status(now_s, rt.robot_id, stats["n_ises"], stats.get("n_ises_reachable"),
                                        core.finished_reason is not None, core.finished_reason)
        if inner is not None:
            inner(now_s, info)
    return on_progress


# ---------------------------------------------------------------------------- in-process hook
def inproc_key(mission_key: str, sender: int, to: int | None, kind: str) -> str:
    """The key expression a message would be put on over Zenoh (broadcast or unicast)."""
    return kx.broadcast(mission_key, sender, kind) if to is None else kx.unicast(mission_key, sender, to, kind)


# ---------------------------------------------------------------------------- Zenoh recorder process
def recorder_command(fleet_path: str, out_path: str, *, connect=None, handshake: bool = False,
                     linger_s: float | None = None) -> list[str]:
    """The argv that runs the recorder process for a fleet file (for the launcher to spawn).

    Parameters
    ----------
    connect : sequence of str or None
        Zenoh endpoints (None: every node's listen endpoints from the fleet file).
    handshake : bool
        Answer the clock authority's probes with a ready announcement (``--handshake``).
    linger_s : float or None
        ``--linger-s``: how long to go on recording after the stop command while nodes are still up.
    """
    cmd = [sys.executable, "-m", "fleetscan.deploy.cli", "record", "--fleet", str(fleet_path), "--out", str(out_path)]
    if connect is not None:
        cmd += ["--connect", *[str(ep) for ep in connect]]
    if handshake:
        cmd.append("--handshake")
    if linger_s is not None:
        cmd += [f"--linger-s={float(linger_s)!r}"]
    return cmd


def loopback_endpoint(endpoint: str) -> str:
    """A listen endpoint as this host reaches it (a node listening on every interface: on loopback)."""
    return endpoint.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


class ZenohRecorder:
    """Subscribe to every key of a mission over Zenoh and write what arrives to a :class:`MissionRecorder`.

    Zenoh calls back on its own threads; the callback only queues ``(key, payload)`` and the
    caller's thread writes (:meth:`pump`), so the MCAP writer is never used concurrently.
    The recorder handshake keys (``fleetscan/<m>/recorder/*``) are not recorded: a probe only
    updates :attr:`probes` and :attr:`probe_nodes`.

    Parameters
    ----------
    transport : ZenohTransport
        An observer transport (``node_id=None``) of the mission.
    recorder : MissionRecorder
    """

    def __init__(self, transport, recorder: MissionRecorder) -> None:
        self.transport = transport
        self.recorder = recorder
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self.stop_reason: str | None = None
        m = recorder.mission_key
        self._clock_key = kx.clock(m)
        self._probe_key = kx.recorder(m, "probe")
        self._own_prefix = kx.recorder(m, "probe").rsplit("/", 1)[0] + "/"
        #: nodes whose puts reached the recorder (so their routes include its subscription)
        self.heard: set[int] = set()
        #: probes of the clock authority received, and the nodes the last one asked to be heard
        self.probes = 0
        self.probe_nodes: set[int] = set()
        transport.subscribe_raw(kx.mission_sub(m), self._on_sample)

    def _on_sample(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        self._queue.put((key, payload))

    def pump(self, timeout_s: float = 0.1) -> int:
        """Write everything queued (waiting up to ``timeout_s`` for the first); returns how many were written."""
        n = 0
        try:
            item = self._queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return 0
        while True:
            key, payload = item
            if key.startswith(self._own_prefix):
                if key == self._probe_key:
                    self._on_probe(payload)
            else:
                self.recorder.record(None, key, payload)
                n += 1
                node = _key_node(key)
                if node is not None:
                    self.heard.add(node)
                if key == self._clock_key:
                    self._check_stop(payload)
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return n

    def _on_probe(self, payload: bytes) -> None:
        try:
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:  # noqa: BLE001 - a malformed probe still proves the authority reaches us
            obj = None
        self.probes += 1
        nodes = obj.get("nodes") if isinstance(obj, dict) else None
        if isinstance(nodes, list):
            self.probe_nodes = {int(v) for v in nodes if isinstance(v, int) and not isinstance(v, bool)}

    def ready(self) -> bool:
        """The clock authority reaches the recorder and every node it named has been heard."""
        return self.probes > 0 and self.probe_nodes <= self.heard

    def _check_stop(self, payload: bytes) -> None:
        try:
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:  # noqa: BLE001 - not a clock command
            return
        if isinstance(obj, dict) and obj.get("stop"):
            self.stop_reason = str(obj.get("reason") or "clock stopped")


def _key_node(key: str) -> int | None:
    """The node that put on ``key`` (data, step-report and monitor keys), or None."""
    sender, _ = key_sender_kind(key)
    if sender is not None:
        return sender
    return kx.parse_node(key, "done")


def record_main(argv: list[str] | None = None) -> int:
    """``fleetscan record --fleet FILE --out mission.mcap``: record a Zenoh mission until it stops.

    The recorder stops once the clock authority's stop command has arrived and every node's
    liveliness token is gone (they have all exited, so all they sent is in), or ``--linger-s``
    after the stop command at the latest; or on SIGINT / SIGTERM; or after ``--max-wall-s``.
    The file is finished (summary written) on every one of these exits.

    With ``--handshake`` it answers the probes of the clock authority (``fleetscan/<m>/recorder/probe``,
    naming the nodes to wait for) with ``{"ready": true}`` on ``fleetscan/<m>/recorder/ready`` once a
    probe has arrived and a put of every named node has reached it: from then on each of them routes
    its puts to the recorder, so a clock started after the announcement loses nothing to the recorder's
    start-up.
    """
    ap = argparse.ArgumentParser(prog="fleetscan record", description="record a mission's traffic over Zenoh to MCAP")
    ap.add_argument("--fleet", required=True, help="the mission's fleet file (.toml or .json)")
    ap.add_argument("--out", required=True, help="MCAP file to write")
    ap.add_argument("--connect", nargs="*", help="Zenoh endpoints to connect to (default: every node's listen "
                                                 "endpoints, 0.0.0.0 read as loopback)")
    ap.add_argument("--listen", nargs="*", default=(), help="Zenoh endpoints to listen on")
    ap.add_argument("--zenoh-config", help="a JSON5 Zenoh config file")
    ap.add_argument("--max-wall-s", type=float, help="stop after this many wall seconds (default: when the "
                                                      "clock authority stops the mission, or on SIGINT / SIGTERM)")
    ap.add_argument("--linger-s", type=float, default=10.0,
                    help="after the stop command, go on recording until every node has left, at most this "
                         "long (default 10)")
    ap.add_argument("--no-foxglove", action="store_true",
                    help="only the wire channels (no derived Foxglove pose / path / status channels)")
    ap.add_argument("--handshake", action="store_true",
                    help="announce readiness to the clock authority's probes (fleetscan run --record does)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s recorder[%(process)d] %(name)s: %(message)s")
    from fleetscan.common.config import as_dict
    from fleetscan.deploy.fleet import load_fleet, mission_config
    from fleetscan.deploy.processes import _die_with_parent
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config
    from fleetscan.sims.faults import parse_fault_spec, with_seed
    from fleetscan.sims.mission import MissionWorld

    _die_with_parent()  # SIGTERM (a clean finish) should the launcher die
    fleet = load_fleet(args.fleet)
    cfg, scene = mission_config(fleet)
    world = MissionWorld(cfg, scene)
    # the plan as every node applies it (processes.node_main seeds it the same way)
    plan = with_seed(parse_fault_spec(fleet.faults), cfg.seed) if fleet.faults else None
    connect = args.connect
    if connect is None:
        nodes = list(fleet.robots) + ([fleet.basestation] if fleet.basestation is not None else [])
        connect = sorted({loopback_endpoint(ep) for n in nodes for ep in n.listen})
    if not connect and not args.listen:
        raise ConfigError("the recorder needs --connect or --listen endpoints (the fleet file lists none)")
    zconf = make_config(args.zenoh_config, listen=args.listen, connect=connect)
    stopping = {"signal": None}

    def on_signal(signum, _frame):
        stopping["signal"] = signal.Signals(signum).name
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    rec = MissionRecorder(args.out, world.mission_key, world.node_ids, as_dict(cfg),
                          plan.to_dict() if plan is not None else {}, foxglove=not args.no_foxglove)
    tr = ZenohTransport(None, world.mission_key, world.node_ids, zconf)
    t0 = time.monotonic()
    stop_at = None
    answered = 0
    ended = "time limit"
    try:
        zr = ZenohRecorder(tr, rec)
        log.info("recording %s to %s (connect %s)", world.mission_key, args.out, connect)
        while stopping["signal"] is None:
            zr.pump(0.1)
            now = time.monotonic()
            if args.handshake and zr.probes > answered and zr.ready():
                # answered on every probe: the authority may have missed an earlier answer
                tr.put_control(kx.recorder(world.mission_key, "ready"),
                               {"ready": True, "pid": os.getpid(), "heard": sorted(zr.heard)})
                if answered == 0:
                    log.info("ready: hearing the clock authority and nodes %s", sorted(zr.heard))
                answered = zr.probes
            if zr.stop_reason is not None and stop_at is None:
                stop_at = now + args.linger_s
            if stop_at is not None and not (tr.alive_peers() & set(world.node_ids)):
                ended = f"{zr.stop_reason}; every node has left"
                break
            if stop_at is not None and now >= stop_at:
                ended = f"{zr.stop_reason}; linger time over"
                break
            if args.max_wall_s and now - t0 >= args.max_wall_s:
                break
        zr.pump(0.0)
    finally:
        tr.close()
        rec.close()
    log.info("recorded %d messages, %d bytes (%s)", rec.messages, rec.bytes, stopping["signal"] or ended)
    return 0


__all__ = ["MissionRecorder", "ZenohRecorder", "read_summary", "replay_main", "record_main", "recorder_command",
           "inproc_key", "key_sender_kind", "loopback_endpoint", "SCHEMA_ENCODING", "MESSAGE_ENCODING",
           "CONTROL_SCHEMA", "MISSION_METADATA", "FAULTS_METADATA", "FOXGLOVE_SCHEMA_ENCODING", "JSON_MESSAGE_ENCODING", "WORLD_FRAME",
           "TF_TOPIC", "MESH_TOPIC", "MISSION_STATUS_TOPIC", "MAX_MESH_TRIANGLES", "STATUS_SCHEMA",
           "STATUS_JSON_SCHEMA", "robot_topic", "robot_frame", "foxglove_time", "yaw_quaternion", "pose_in_frame",
           "poses_in_frame", "frame_transform", "status_message", "decimate_mesh", "mesh_scene_update",
           "load_mesh_file", "write_mesh", "RecordedTracks", "read_tracks", "render_paths", "append_mesh",
           "append_mesh_file", "inproc_status_tap"]
