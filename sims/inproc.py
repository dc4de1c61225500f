"""Deterministic in-memory bus for in-process missions and tests.

Messages go through the real wire codec (so the in-process runs exercise the
same encoding, validation and byte counts as the Zenoh fleet), are queued in
send order and delivered at the next simulation step.  Optional fault
injection drops messages with a seeded probability (the full fault harness
belongs to the transport layer).
"""

from __future__ import annotations

from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np

from fleetscan.common.errors import DecodeError
from fleetscan.common.messages import decode, encode

#: message kinds the paper counts as coordination traffic (Table VII)
COORDINATION_KINDS = frozenset({"depth", "odom", "path", "patch", "patch_ids", "patch_req", "status"})


@dataclass
class BusStats:
    bytes_by_kind: dict = field(default_factory=lambda: defaultdict(int))
    messages_by_kind: dict = field(default_factory=lambda: defaultdict(int))
    bytes_sent_by_node: dict = field(default_factory=lambda: defaultdict(int))
    bytes_received_by_node: dict = field(default_factory=lambda: defaultdict(int))
    #: bytes and messages delivered, per kind: a broadcast counts once per recipient, as a Zenoh put in
    #: peer mode crosses one link per subscribing peer (the Zenoh fleet's ``received`` counters)
    delivered_bytes_by_kind: dict = field(default_factory=lambda: defaultdict(int))
    delivered_messages_by_kind: dict = field(default_factory=lambda: defaultdict(int))
    dropped_by_fault: int = 0
    rejected: int = 0

    @property
    def total_bytes(self) -> int:
        return int(sum(self.bytes_by_kind.values()))

    def to_dict(self) -> dict:
        return {
            "data_exchanged_bytes": self.total_bytes,
            "per_topic": {k: {"bytes": int(self.bytes_by_kind[k]), "messages": int(self.messages_by_kind[k]),
                              "bytes_delivered": int(self.delivered_bytes_by_kind.get(k, 0)),
                              "messages_delivered": int(self.delivered_messages_by_kind.get(k, 0))}
                          for k in sorted(self.bytes_by_kind)},
            "data_delivered_bytes": int(sum(self.delivered_bytes_by_kind.values())),
            "sent_by_node": {str(k): int(v) for k, v in sorted(self.bytes_sent_by_node.items())},
            "received_by_node": {str(k): int(v) for k, v in sorted(self.bytes_received_by_node.items())},
            "dropped_by_fault": self.dropped_by_fault,
            "rejected": self.rejected,
        }


class InprocBus:
    """Broadcast / unicast between numbered nodes of one process.

    Parameters
    ----------
    mission_key : str
    node_ids : iterable of int
        Every node (0 = base station when present, robots 1..N).
    drop_probability : float
        Each delivery (per recipient) is lost with this probability.
    seed : int
    """

    def __init__(self, mission_key: str, node_ids, drop_probability: float = 0.0, seed: int = 0) -> None:
        self.mission_key = mission_key
        self.nodes = sorted(set(int(n) for n in node_ids))
        self.fleet_ids = frozenset(self.nodes)
        self.drop_probability = float(drop_probability)
        self._rng = np.random.default_rng(seed)
        self._queue: deque = deque()
        self.stats = BusStats()
        self.down: set[int] = set()
        #: simulated time of the current step (scripted faults of sims.faults.FaultyBus depend on it)
        self.now_s = 0.0

    def set_time(self, now_s: float) -> None:
        """The shell's simulated clock, set before each step's sends."""
        self.now_s = float(now_s)

    def send(self, sender: int, msg, to: int | None = None) -> None:
        """Queue ``msg`` from ``sender`` for ``to`` (None = every other node)."""
        payload = encode(msg, self.mission_key, sender)
        kind = msg.KIND
        recipients = [to] if to is not None else [n for n in self.nodes if n != sender]
        if sender in self.down:
            return
        # a broadcast is one transmission on a shared medium; count it once, like the paper's totals
        self.stats.bytes_by_kind[kind] += len(payload)
        self.stats.messages_by_kind[kind] += 1
        self.stats.bytes_sent_by_node[sender] += len(payload)
        for r in recipients:
            if r not in self.fleet_ids or r == sender:
                continue
            self._route(sender, r, kind, payload)

    def _route(self, sender: int, recipient: int, kind: str, payload: bytes) -> None:
        """Queue one counted delivery (or lose it); subclasses apply their own link model here."""
        if self.drop_probability > 0 and self._rng.random() < self.drop_probability:
            self.stats.dropped_by_fault += 1
            return
        self._queue.append((recipient, payload))

    def inject(self, recipient: int, payload: bytes) -> None:
        """Deliver raw bytes (hostile-input tests)."""
        self._queue.append((recipient, payload))

    def drain(self) -> list[tuple[int, int, object]]:
        """Decode and return everything queued: ``(recipient, sender, msg)`` in send order."""
        out = []
        while self._queue:
            r, payload = self._queue.popleft()
            if r in self.down:
                continue
            self._accept(r, payload, out)
        return out

    def _accept(self, recipient: int, payload: bytes, out: list) -> None:
        """Decode one delivery into ``out``; a payload that does not decode is counted and dropped."""
        try:
            sender, msg = decode(payload, self.mission_key, self.fleet_ids)
        except DecodeError:
            self.stats.rejected += 1
            return
        self.stats.bytes_received_by_node[recipient] += len(payload)
        self.stats.delivered_bytes_by_kind[msg.KIND] += len(payload)
        self.stats.delivered_messages_by_kind[msg.KIND] += 1
        out.append((recipient, sender, msg))
