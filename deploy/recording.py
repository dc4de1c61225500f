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
import os
import queue
import signal
import sys
import time

import msgpack
from mcap.reader import make_reader
from mcap.writer import Writer

from fleetscan.common import keyexpr as kx
from fleetscan.common.errors import ConfigError, DecodeError, InputDataError
from fleetscan.common.messages import MESSAGE_TYPES, VERSION, decode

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
    """

    def __init__(self, path: str, mission_key: str, fleet_ids, config: dict | None = None,
                 fault_plan: dict | None = None, clock=time.time) -> None:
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
        if t_sim_s is None:
            t_sim_s = self._stamp_of(payload, kind)
        if t_sim_s is None:
            t_sim_s = self.last_sim_s if self.last_sim_s is not None else self._clock() - self._t0_wall
        t_sim_s = max(0.0, float(t_sim_s))
        self.last_sim_s = t_sim_s if self.last_sim_s is None else max(self.last_sim_s, t_sim_s)
        ch = self._channel(key_expr, kind, sender)
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        self._writer.add_message(ch, log_time=int(round(t_sim_s * 1e9)), data=payload,
                                 publish_time=int(self._clock() * 1e9), sequence=seq)
        self.messages += 1
        self.bytes += len(payload)

    def _stamp_of(self, payload: bytes, kind: str | None) -> float | None:
        if kind in MESSAGE_TYPES:
            try:
                _, msg = decode(payload, self.mission_key, self.fleet_ids)
            except DecodeError:
                return None
            stamp = getattr(msg, "stamp_s", None)
            return float(stamp) if stamp is not None else None
        try:  # the lockstep clock's commands carry the simulated time
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:  # noqa: BLE001 - a control payload that is not msgpack has no time
            return None
        if isinstance(obj, dict) and isinstance(obj.get("now"), (int, float)) and not isinstance(obj["now"], bool):
            return float(obj["now"])
        return None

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
    metadata); control channels are parsed as msgpack.

    Returns
    -------
    dict
        ``{"metadata": {name: dict}, "topics": {key: {"kind", "class", "messages", "bytes",
        "decoded", "failed"}}, "kinds": {kind: {"messages", "bytes"}}, "messages", "bytes",
        "decode_failures", "log_time_s": [first, last]}``

    Raises
    ------
    InputDataError
        If the file is missing or is not an MCAP recording.
    """
    if not os.path.isfile(path):
        raise InputDataError(f"recording not found: {path}")
    topics: dict = {}
    kinds: dict = {}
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
            "decode_failures": failures, "log_time_s": [first, last]}


def replay_main(argv: list[str] | None = None) -> int:
    """``fleetscan replay FILE --summary``."""
    ap = argparse.ArgumentParser(prog="fleetscan replay", description="summarise and check a mission recording")
    ap.add_argument("file", help="an MCAP file written by fleetscan run --record or fleetscan record")
    ap.add_argument("--summary", action="store_true", help="per-topic counts and bytes (the default)")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = ap.parse_args(argv)
    s = read_summary(args.file)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0 if s["decode_failures"] == 0 else 1
    mission = s["metadata"].get(MISSION_METADATA, {})
    print(f"{args.file}: mission {mission.get('mission_key')!r}, {s['messages']} messages, {s['bytes']} bytes, "
          f"log time {s['log_time_s'][0]} .. {s['log_time_s'][1]} s")
    print(f"fault plan: {s['metadata'].get(FAULTS_METADATA, {}).get('plan', '(none recorded)')}")
    print(f"{'kind':<12} {'messages':>9} {'bytes':>12}")
    for kind, row in s["kinds"].items():
        print(f"{kind:<12} {row['messages']:>9} {row['bytes']:>12}")
    print(f"\n{'topic':<60} {'class':<13} {'msgs':>7} {'bytes':>11} {'failed':>6}")
    for key, row in s["topics"].items():
        print(f"{key:<60} {row['class']:<13} {row['messages']:>7} {row['bytes']:>11} {row['failed']:>6}")
    print(f"\nevery message decodes: {s['decode_failures'] == 0} ({s['decode_failures']} failures)")
    return 0 if s["decode_failures"] == 0 else 1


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
                          plan.to_dict() if plan is not None else {})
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
           "inproc_key", "key_sender_kind", "loopback_endpoint", "SCHEMA_ENCODING", "MESSAGE_ENCODING", "CONTROL_SCHEMA",
           "MISSION_METADATA", "FAULTS_METADATA"]
