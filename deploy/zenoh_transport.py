"""The Zenoh transport: the only module of fleetscan that imports zenoh.

Theory of operation
-------------------
One :class:`ZenohTransport` per process (robot, base station or launcher).
Zenoh callbacks run on Zenoh's threads and keep no order across keys, so
they only *append* raw samples to bounded queues (and count bytes); the
process's main thread calls :meth:`ZenohTransport.poll`, which decodes every
payload through :func:`fleetscan.common.messages.decode` — a payload that
does not decode, has another version or mission, comes from a node outside
the fleet or whose sender disagrees with its key is counted in
``stats.rejected`` and dropped, never raised.

* Broadcast / unicast: ``put`` on the key expressions of :mod:`common.keyexpr`;
  each put may carry a small msgpack *tag* as attachment (the lockstep clock
  uses ``(step, phase, seq)`` to restore a deterministic delivery order).
* Patch requests (``PatchRequestMsg`` to a responder) become one ``get`` per
  patch on ``.../robot/<responder>/patch/<owner>/<seq>``; the responder's
  queryable answers from its patch store (``patch_lookup``) with an encoded
  ``PatchMsg``, which the requester receives like any message.
* Peers: every data node declares a liveliness token; a liveliness
  subscriber with history reports peers arriving and leaving.
* Accounting: bytes and messages per key expression, sent and received,
  classified as ``coordination`` (what the paper's Table VII counts),
  ``monitoring`` (status reports) or ``sync`` (the simulated lockstep clock).
"""

from __future__ import annotations

import logging
import os
import threading
from collections import defaultdict, deque
from dataclasses import dataclass, field

import msgpack
import numpy as np
import zenoh

from fleetscan.common import keyexpr as kx
from fleetscan.common.errors import ConfigError, DecodeError
from fleetscan.common.messages import PatchMsg, PatchRequestMsg, decode, encode

log = logging.getLogger("fleetscan.zenoh")

#: message kinds the paper counts as coordination traffic (Table VII)
COORDINATION_KINDS = frozenset({"depth", "odom", "path", "patch", "patch_ids", "patch_req", "status"})


def make_config(config_file: str | None = None, *, listen=(), connect=(), mode: str = "peer",
                multicast_scouting: bool = False, overrides: dict | None = None) -> "zenoh.Config":
    """The one place that builds a ``zenoh.Config``: file, then mode/listen/connect, then free-form overrides.

    Parameters
    ----------
    config_file : str or None
        A JSON5 Zenoh config (see deploy/zenoh/*.json5).
    listen, connect : sequence of str
        Endpoints such as ``tcp/127.0.0.1:7447``.
    overrides : dict
        Zenoh config path -> JSON5 value string (``{"transport/unicast/max_links": "2"}``).
    """
    import json

    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        if mode:
            conf.insert_json5("mode", json.dumps(mode))
        if not config_file or not multicast_scouting:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        for path, value in (overrides or {}).items():
            conf.insert_json5(path, value)
    except zenoh.ZError as exc:
        raise ConfigError(f"bad Zenoh configuration: {exc}") from exc
    return conf


@dataclass
class TopicStats:
    cls: str
    msgs_sent: int = 0
    bytes_sent: int = 0
    msgs_received: int = 0
    bytes_received: int = 0


@dataclass
class TransportStats:
    """Per-key-expression accounting of one process."""

    by_key: dict = field(default_factory=dict)
    rejected: int = 0
    rejected_reasons: dict = field(default_factory=lambda: defaultdict(int))
    overflow: int = 0
    queries_sent: int = 0
    queries_answered: int = 0
    queries_unanswered: int = 0

    def topic(self, key: str, kind: str | None) -> TopicStats:
        st = self.by_key.get(key)
        if st is None:
            if kind in COORDINATION_KINDS:
                cls = "coordination"
            elif "/monitor/" in key:
                cls = "monitoring"
            else:
                cls = "sync"
            st = self.by_key[key] = TopicStats(cls)
        return st

    def to_dict(self) -> dict:
        tot: dict = defaultdict(lambda: [0, 0])
        for st in self.by_key.values():
            tot[st.cls][0] += st.bytes_sent
            tot[st.cls][1] += st.bytes_received
        return {
            "by_key": {k: vars(v) for k, v in sorted(self.by_key.items())},
            "sent_bytes_by_class": {c: v[0] for c, v in sorted(tot.items())},
            "received_bytes_by_class": {c: v[1] for c, v in sorted(tot.items())},
            "rejected": self.rejected, "rejected_reasons": dict(self.rejected_reasons), "overflow": self.overflow,
            "queries_sent": self.queries_sent, "queries_answered": self.queries_answered,
            "queries_unanswered": self.queries_unanswered,
        }


@dataclass(frozen=True)
class Received:
    """A decoded message: its sender, the message object and the sender's tag (or None)."""

    sender: int
    msg: object
    tag: tuple | None


def _unpack_tag(att) -> tuple | None:
    if att is None:
        return None
    try:
        t = msgpack.unpackb(att.to_bytes(), raw=False)
    except Exception:  # noqa: BLE001 - a bad attachment only loses ordering, the payload is still checked
        return None
    if isinstance(t, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in t):
        return tuple(t)
    return None


class ZenohTransport:
    """Publish / receive fleetscan messages of one node over a Zenoh session.

    Parameters
    ----------
    node_id : int or None
        0 = base station, robots >= 1; None for a pure observer (the launcher): no data
        subscriptions, no liveliness token, no queryable.
    mission_key : str
        The codec's mission key (also the key expressions' mission segment).
    fleet_ids : iterable of int
        Valid senders.
    zconfig : zenoh.Config
        From :func:`make_config`.
    patch_lookup : callable or None
        ``(owner, seq) -> bytes | None``, the patch store the queryable answers from.
    queue_limit : int
        Samples kept before new ones are dropped (counted in ``stats.overflow``).
    """

    def __init__(self, node_id: int | None, mission_key: str, fleet_ids, zconfig, *, patch_lookup=None,
                 queue_limit: int = 200_000) -> None:
        self.node_id = None if node_id is None else int(node_id)
        self.mission_key = mission_key
        self.fleet_ids = frozenset(int(i) for i in fleet_ids)
        self.patch_lookup = patch_lookup
        self.queue_limit = int(queue_limit)
        self.stats = TransportStats()
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._inbox: deque = deque()
        self._peer_events: deque = deque()
        self._control: deque = deque()
        self.alive: set[int] = set()
        #: node -> liveliness incarnations seen alive (kx.liveliness)
        self._incarnations: dict[int, set[str]] = {}
        self._pending_queries = 0
        self._publishers: dict[str, object] = {}
        self._closed = False
        self.session = zenoh.open(zconfig)
        self._entities = []
        m = mission_key
        if self.node_id is not None:
            self._entities.append(self.session.declare_subscriber(kx.broadcast_sub(m), self._on_data))
            self._entities.append(self.session.declare_subscriber(kx.unicast_sub(m, self.node_id), self._on_data))
            self._entities.append(self.session.declare_queryable(kx.patch_queryable(m, self.node_id), self._on_query))
        self._entities.append(self.session.liveliness().declare_subscriber(kx.liveliness_sub(m), self._on_alive,
                                                                           history=True))
        # one token per process (pid + session id): see kx.liveliness
        incarnation = f"{os.getpid()}-{self.session.zid()}"
        self._token = (self.session.liveliness().declare_token(kx.liveliness(m, self.node_id, incarnation))
                       if self.node_id is not None else None)

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    def _on_data(self, sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        parsed = kx.parse_data_key(key)
        with self._cond:
            st = self.stats.topic(key, parsed[2] if parsed else None)
            st.msgs_received += 1
            st.bytes_received += len(payload)
            if parsed is not None and parsed[0] == self.node_id:
                return  # our own broadcast
            if len(self._inbox) >= self.queue_limit:
                self.stats.overflow += 1
                return
            self._inbox.append((key, parsed, payload, _unpack_tag(sample.attachment)))
            self._cond.notify_all()

    def _on_alive(self, sample) -> None:
        parsed = kx.parse_liveliness(str(sample.key_expr))
        if parsed is None or parsed[0] == self.node_id:
            return
        node, incarnation = parsed
        with self._cond:
            # a node is alive while any of its incarnations is: a restarted node's token may appear
            # before the killed process's token is seen gone (measured under load: a second PeerLost)
            tokens = self._incarnations.setdefault(node, set())
            if sample.kind == zenoh.SampleKind.PUT:
                tokens.add(incarnation)
                if node not in self.alive:
                    self.alive.add(node)
                    self._peer_events.append(("joined", node))
            else:
                tokens.discard(incarnation)
                if node in self.alive and not tokens:
                    self.alive.discard(node)
                    self._peer_events.append(("lost", node))
            self._cond.notify_all()

    def _on_query(self, query) -> None:
        key = str(query.key_expr)
        att = query.attachment
        with self._cond:  # the request crossed the wire to us: received, as the requester counted it sent
            st = self.stats.topic(key + "#query", "patch_req")
            st.msgs_received += 1
            st.bytes_received += len(key) + (0 if att is None else len(att.to_bytes()))
        parsed = kx.parse_patch_key(key)
        blob = None
        if parsed is not None and self.patch_lookup is not None:
            blob = self.patch_lookup((parsed[1], parsed[2]))
        if blob is None:
            query.reply_err(b"not held")
            return
        stamp = 0.0
        tag = _unpack_tag(att)
        if tag:
            stamp = float(tag[0])
        payload = encode(PatchMsg(parsed[1], parsed[2], stamp, blob), self.mission_key, self.node_id)
        query.reply(key, payload)
        with self._cond:
            st = self.stats.topic(key, "patch")
            st.msgs_sent += 1
            st.bytes_sent += len(payload)
            self.stats.queries_answered += 1

    def _on_control(self, sample) -> None:
        try:
            obj = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:  # noqa: BLE001 - control garbage is counted, never fatal
            with self._cond:
                self.stats.rejected += 1
                self.stats.rejected_reasons["control"] += 1
            return
        key = str(sample.key_expr)
        with self._cond:
            st = self.stats.topic(key, None)
            st.msgs_received += 1
            st.bytes_received += len(sample.payload.to_bytes())
            if len(self._control) >= self.queue_limit:
                self.stats.overflow += 1
                return
            self._control.append((key, obj))
            self._cond.notify_all()

    # ------------------------------------------------------------------ sending
    def _put(self, key: str, payload: bytes, kind: str | None, tag=None) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        att = msgpack.packb(list(tag)) if tag is not None else None
        pub.put(payload, attachment=att)
        with self._cond:
            st = self.stats.topic(key, kind)
            st.msgs_sent += 1
            st.bytes_sent += len(payload)

    def publish(self, msg, to: int | None = None, tag=None) -> int:
        """Send a fleetscan message (``to`` None broadcasts); returns the bytes put on the wire.

        A ``PatchRequestMsg`` to a responder is sent as queries on the responder's patch
        queryable (see :meth:`request_patches`).
        """
        if self.node_id is None:
            raise RuntimeError("an observer transport cannot publish fleet messages")
        if isinstance(msg, PatchRequestMsg) and to is not None:
            return self.request_patches(int(to), msg.ids, msg.stamp_s, tag)
        payload = encode(msg, self.mission_key, self.node_id)
        key = (kx.broadcast(self.mission_key, self.node_id, msg.KIND) if to is None
               else kx.unicast(self.mission_key, self.node_id, int(to), msg.KIND))
        self._put(key, payload, msg.KIND, tag)
        return len(payload)

    def request_patches(self, responder: int, ids, stamp_s: float, tag=None, timeout_s: float = 10.0) -> int:
        """One ``get`` per (owner, seq) on ``responder``'s queryable; replies arrive through :meth:`poll`."""
        n_bytes = 0
        att = msgpack.packb([float(stamp_s)])
        for owner, seq in np.asarray(ids, np.int64).reshape(-1, 2):
            key = kx.patch(self.mission_key, responder, int(owner), int(seq))
            with self._cond:
                self._pending_queries += 1
                self.stats.queries_sent += 1
                st = self.stats.topic(key + "#query", "patch_req")
                st.msgs_sent += 1
                st.bytes_sent += len(key) + len(att)
            n_bytes += len(key) + len(att)
            state = {"answered": False}

            def on_reply(reply, key=key, state=state, tag=tag) -> None:
                if reply.ok is None:
                    return
                payload = reply.ok.payload.to_bytes()
                with self._cond:
                    st = self.stats.topic(key, "patch")
                    st.msgs_received += 1
                    st.bytes_received += len(payload)
                    state["answered"] = True
                    self._inbox.append((key, (responder, self.node_id, "patch"), payload, tag))
                    self._cond.notify_all()

            def on_done(state=state) -> None:
                with self._cond:
                    self._pending_queries -= 1
                    if not state["answered"]:
                        self.stats.queries_unanswered += 1
                    self._cond.notify_all()

            self.session.get(key, zenoh.handlers.Callback(on_reply, on_done), attachment=att, timeout=timeout_s)
        return n_bytes

    def wait_queries(self, timeout_s: float) -> bool:
        """Block until every issued patch query has finished; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._pending_queries <= 0, timeout=timeout_s)

    def put_control(self, key: str, obj) -> None:
        """Publish a control object (clock commands, step reports, status) as msgpack."""
        self._put(key, msgpack.packb(obj, use_bin_type=True), None)

    def subscribe_control(self, key_expr: str) -> None:
        self._entities.append(self.session.declare_subscriber(key_expr, self._on_control))

    def subscribe_raw(self, key_expr: str, callback) -> None:
        """Call ``callback(key: str, payload: bytes, attachment: bytes | None)`` for every sample on ``key_expr``.

        The callback runs on a Zenoh thread and must only hand the sample over (a recorder queues it);
        nothing is decoded or counted here.  Used by deploy/recording.py.
        """
        def on_sample(sample) -> None:
            att = sample.attachment
            callback(str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes())
        self._entities.append(self.session.declare_subscriber(key_expr, on_sample))

    def put_raw(self, key: str, payload: bytes) -> None:
        """Put arbitrary bytes on a key (hostile-input tests, tools); counted like any put."""
        self._put(key, bytes(payload), (kx.parse_data_key(key) or (None, None, None))[2])

    # ------------------------------------------------------------------ receiving (main thread)
    def poll(self) -> list[Received]:
        """Everything received since the last call, decoded and validated, in arrival order."""
        with self._cond:
            raw = list(self._inbox)
            self._inbox.clear()
        out = []
        for key, parsed, payload, tag in raw:
            try:
                sender, msg = decode(payload, self.mission_key, self.fleet_ids)
                if parsed is None or parsed[0] != sender or (parsed[1] is not None and parsed[1] != self.node_id):
                    raise DecodeError(f"sender {sender} does not match key {key}")
            except DecodeError as exc:
                with self._cond:
                    self.stats.rejected += 1
                    self.stats.rejected_reasons[str(exc).split(":")[0][:60]] += 1
                log.debug("dropped a payload on %s: %s", key, exc)
                continue
            out.append(Received(sender, msg, tag))
        return out

    def take_control(self) -> list[tuple[str, object]]:
        with self._cond:
            out = list(self._control)
            self._control.clear()
        return out

    def take_peer_events(self) -> list[tuple[str, int]]:
        with self._cond:
            out = list(self._peer_events)
            self._peer_events.clear()
        return out

    def wait_activity(self, timeout_s: float) -> bool:
        """Block until a message, control object or peer event is queued (True) or ``timeout_s`` passes."""
        with self._cond:
            return self._cond.wait_for(lambda: bool(self._inbox or self._control or self._peer_events),
                                       timeout=max(0.0, timeout_s))

    def has_pending(self) -> bool:
        with self._cond:
            return bool(self._inbox or self._control or self._peer_events)

    def alive_peers(self) -> set[int]:
        with self._cond:
            return set(self.alive)

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._token is not None:
                self._token.undeclare()
            for e in self._entities:
                try:
                    e.undeclare()
                except Exception:  # noqa: BLE001 - best effort on teardown
                    pass
            self.session.close()
        except zenoh.ZError as exc:  # pragma: no cover - teardown
            log.debug("zenoh close: %s", exc)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
