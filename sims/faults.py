"""Seeded fault injection for fleet missions: lossy links, delay, duplication, reordering, partitions, crashes.

One spelling, parsed and validated once (:func:`parse_fault_args` for the
command line, :func:`parse_fault_spec` for a fleet file's ``faults = "..."``
string; both produce the same frozen :class:`FaultPlan`)::

    --loss 0.3                 every delivery lost with probability 0.3
    --loss patch=0.5           ... of that message kind (codec KIND: patch, patch_ids, patch_req, odom, path, ...)
    --loss 1/2=0.8             ... on the link between nodes 1 and 2 (both directions)
    --delay 2 --jitter 3       delivery postponed 2 steps, plus a uniform 0..3 steps per message
    --duplicate 0.1            a delivery is made twice (the copy has its own delay)
    --reorder 0.2              a delivery is moved to a random place among those of its step
    --partition 2:60-180       node 2 cut off from everyone for simulated t in [60, 180)
    --partition 1/3:60-180     the link 1 <-> 3 cut (node 0 is the base station)
    --kill 3@120 --restart 3@200   robot 3 SIGKILLed at simulated 120 s, respawned (recovering its patches) at 200 s
    --kill 0@120               the base station killed (centralized robots freeze, then fall back to distributed)
    --freeze 2@60-90           node 2 stopped (SIGSTOP) for simulated 60 <= t < 90 s, then continued (SIGCONT)
    --fault-seed 7             the fault rng seed (default: the mission seed)

The probabilistic faults of a delivery from ``sender`` to ``recipient`` of a
message of ``kind`` are drawn from an rng of its own stream,
``default_rng([seed, sender, recipient, kind_index])``, so one link's
schedule does not depend on how much traffic the others carried: a run is a
pure function of (mission seed, fault plan).

Loss combination: a delivery is lost with ``1 - (1 - p_kind) * (1 - p_link)``
where ``p_kind`` is the per-kind probability if given, else the global one,
and ``p_link`` the per-link probability (0 if not given).

:class:`LinkFaults` holds those streams and makes every per-delivery
decision (partition, loss, delay, duplicate, reorder, cut while in flight);
it is shared by :class:`FaultyBus` (the in-memory bus, decisions made when a
message is sent) and by the Zenoh node shell (deploy/processes.py, decisions
made by the *receiving* process once a lockstep slot is complete).  Both feed
each stream the same messages in the same order, so the decisions agree.
Reordering moves a delivery among the *same recipient's* deliveries of its
step, drawn from the recipient's own stream ``[seed, recipient, REORDER_STREAM]``.

Delays are counted in bus steps (one ``drain`` per simulation step); a delay
of 0 is exactly the behaviour of :class:`~fleetscan.sims.inproc.InprocBus`.
Kills, restarts and freezes are executed by the mission loop
(:class:`~fleetscan.sims.mission.InprocMission`) or by the Zenoh launcher's
clock authority (real SIGKILL / respawn / SIGSTOP / SIGCONT), which ask the
plan for :meth:`FaultPlan.process_events`.
"""

from __future__ import annotations

import argparse
import math
import re
import shlex
from collections import defaultdict
from dataclasses import asdict, dataclass, field

import numpy as np

from fleetscan.common.errors import ConfigError
from fleetscan.common.messages import MESSAGE_TYPES
from fleetscan.sims.inproc import InprocBus

#: stable index of each message kind in the per-stream rng key
_KIND_INDEX = {k: i for i, k in enumerate(sorted(MESSAGE_TYPES))}

_NUM = r"[0-9]+(?:\.[0-9]*)?(?:[eE][-+]?[0-9]+)?"
_PARTITION_RE = re.compile(rf"^(\d+)(?:/(\d+))?:({_NUM})-({_NUM}|inf)$")
_PROCESS_RE = re.compile(rf"^(\d+)@({_NUM})$")
_FREEZE_RE = re.compile(rf"^(\d+)@({_NUM})-({_NUM})$")
#: last element of the per-recipient reorder stream key (kind indices are small)
REORDER_STREAM = 1_000_003
_LINK_RE = re.compile(r"^(\d+)/(\d+)$")


@dataclass(frozen=True)
class Partition:
    """Node ``node`` cut off from ``peer`` (None: from everyone) for simulated ``t0_s <= t < t1_s``."""

    node: int
    peer: int | None
    t0_s: float
    t1_s: float

    def cuts(self, a: int, b: int, t_s: float) -> bool:
        if not (self.t0_s <= t_s < self.t1_s):
            return False
        if self.peer is None:
            return self.node in (a, b)
        return {a, b} == {self.node, self.peer}

    def spelling(self) -> str:
        who = str(self.node) if self.peer is None else f"{self.node}/{self.peer}"
        end = "inf" if math.isinf(self.t1_s) else f"{self.t1_s:g}"
        return f"{who}:{self.t0_s:g}-{end}"


@dataclass(frozen=True)
class ProcessFault:
    """A process event: robot ``node`` killed or restarted at simulated ``t_s``."""

    node: int
    t_s: float

    def spelling(self) -> str:
        return f"{self.node}@{self.t_s:g}"


@dataclass(frozen=True)
class Freeze:
    """Node ``node`` stopped (SIGSTOP) for simulated ``t0_s <= t < t1_s``: it neither moves, senses,
    ticks, sends nor receives (what is sent to it meanwhile is lost); then it goes on (SIGCONT)."""

    node: int
    t0_s: float
    t1_s: float

    def spelling(self) -> str:
        return f"{self.node}@{self.t0_s:g}-{self.t1_s:g}"


def _check_probability(name: str, p: float) -> float:
    p = float(p)
    if not (0.0 <= p <= 1.0) or math.isnan(p):
        raise ConfigError(f"{name} must be a probability in [0, 1], got {p!r}")
    return p


@dataclass(frozen=True)
class FaultPlan:
    """Every fault of a run; the empty plan (the default) changes nothing.

    Attributes
    ----------
    loss : float
        Drop probability of every delivery (per recipient).
    loss_by_kind : tuple of (kind, p)
        Per message kind, replaces ``loss`` for that kind.
    loss_by_link : tuple of ((a, b), p), a < b
        Per undirected link, combined independently with the per-kind loss.
    delay_steps, jitter_steps : int
        Fixed delay and uniform extra delay ``0..jitter_steps`` of a delivery, in bus steps.
    duplicate, reorder : float
        Probability that a delivery is duplicated / moved within its delivery step.
    partitions : tuple of Partition
    kills, restarts : tuple of ProcessFault
        Node 0 (the base station) may be killed, not restarted (its fused map is not persisted).
    freezes : tuple of Freeze
    seed : int or None
        Seed of the fault streams (None: the mission seed is used).
    """

    loss: float = 0.0
    loss_by_kind: tuple = ()
    loss_by_link: tuple = ()
    delay_steps: int = 0
    jitter_steps: int = 0
    duplicate: float = 0.0
    reorder: float = 0.0
    partitions: tuple = ()
    kills: tuple = ()
    restarts: tuple = ()
    freezes: tuple = ()
    seed: int | None = None

    def __post_init__(self) -> None:
        _check_probability("--loss", self.loss)
        _check_probability("--duplicate", self.duplicate)
        _check_probability("--reorder", self.reorder)
        for kind, p in self.loss_by_kind:
            if kind not in MESSAGE_TYPES:
                raise ConfigError(f"--loss {kind}=...: unknown message kind (one of {sorted(MESSAGE_TYPES)})")
            _check_probability(f"--loss {kind}", p)
        for (a, b), p in self.loss_by_link:
            if not (0 <= a < b):
                raise ConfigError(f"--loss {a}/{b}: a link joins two different node ids >= 0")
            _check_probability(f"--loss {a}/{b}", p)
        if len({k for k, _ in self.loss_by_kind}) != len(self.loss_by_kind):
            raise ConfigError("--loss: a message kind is given twice")
        if len({ab for ab, _ in self.loss_by_link}) != len(self.loss_by_link):
            raise ConfigError("--loss: a link is given twice")
        for name, v in (("--delay", self.delay_steps), ("--jitter", self.jitter_steps)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{name} must be a whole number of steps >= 0, got {v!r}")
        for p in self.partitions:
            if not (0.0 <= p.t0_s < p.t1_s):
                raise ConfigError(f"--partition {p.spelling()}: need 0 <= t1 < t2")
            if p.peer is not None and p.peer == p.node:
                raise ConfigError(f"--partition {p.spelling()}: a node cannot be cut off from itself")
        for ev in self.kills:
            if ev.node < 0 or not ev.t_s >= 0:
                raise ConfigError(f"--kill {ev.spelling()}: need a node id >= 0 (0 = base station) and T >= 0")
        for ev in self.restarts:
            if ev.node < 1:
                raise ConfigError(f"--restart {ev.spelling()}: only robots (ids >= 1) can be restarted; "
                                  "the base station's fused map is not persisted")
        for f in self.freezes:
            if not (0.0 <= f.t0_s < f.t1_s) or math.isinf(f.t1_s):
                raise ConfigError(f"--freeze {f.spelling()}: need 0 <= T1 < T2 < inf")
        for node in {f.node for f in self.freezes}:
            spans = sorted((f.t0_s, f.t1_s) for f in self.freezes if f.node == node)
            if any(b[0] < a[1] for a, b in zip(spans, spans[1:])):
                raise ConfigError(f"--freeze: the freezes of node {node} overlap")
            for e in self.kills + self.restarts:
                if e.node == node and any(t0 <= e.t_s <= t1 for t0, t1 in spans):
                    raise ConfigError(f"node {node}: a kill or restart at {e.t_s:g} s falls in one of its freezes")
        # kills and restarts of one robot must alternate: kill, restart, kill, ...
        for node in {ev.node for ev in self.kills + self.restarts}:
            seq = sorted([(e.t_s, 0) for e in self.kills if e.node == node]
                         + [(e.t_s, 1) for e in self.restarts if e.node == node])
            for i, (t, what) in enumerate(seq):
                if what != i % 2:
                    raise ConfigError(f"robot {node}: kills and restarts must alternate, starting with a kill "
                                      f"(got {'restart' if what else 'kill'} at {t:g} s)")
                if i and t <= seq[i - 1][0]:
                    raise ConfigError(f"robot {node}: a restart must come strictly after its kill")

    # ------------------------------------------------------------------ queries
    @property
    def active(self) -> bool:
        return self != FaultPlan(seed=self.seed)

    @property
    def lossy(self) -> bool:
        return self.loss > 0 or any(p > 0 for _, p in self.loss_by_kind) or any(p > 0 for _, p in self.loss_by_link)

    def drop_probability(self, sender: int, recipient: int, kind: str) -> float:
        p_kind = dict(self.loss_by_kind).get(kind, self.loss)
        p_link = dict(self.loss_by_link).get((min(sender, recipient), max(sender, recipient)), 0.0)
        return 1.0 - (1.0 - p_kind) * (1.0 - p_link)

    def partitioned(self, a: int, b: int, t_s: float) -> bool:
        """Whether the link a <-> b is cut by a scripted partition at simulated ``t_s``."""
        return any(p.cuts(a, b, t_s) for p in self.partitions)

    def process_events(self) -> list[tuple[float, str, int]]:
        """Process faults as ``(t_s, "kill" | "restart" | "freeze" | "thaw", node)`` in time order
        (on ties: kills, thaws, restarts, freezes)."""
        rank = {"kill": 0, "thaw": 1, "restart": 2, "freeze": 3}
        ev = ([(e.t_s, "kill", e.node) for e in self.kills] + [(e.t_s, "restart", e.node) for e in self.restarts]
              + [(f.t0_s, "freeze", f.node) for f in self.freezes] + [(f.t1_s, "thaw", f.node) for f in self.freezes])
        return sorted(ev, key=lambda e: (e[0], rank[e[1]], e[2]))

    @property
    def link_faults(self) -> bool:
        """Whether any delivery can be affected (loss, delay, duplicate, reorder or partition)."""
        return bool(self.lossy or self.delay_steps or self.jitter_steps or self.duplicate or self.reorder
                    or self.partitions)

    def validate_for(self, node_ids, robot_ids) -> None:
        """Check that every node the plan names exists in this mission (ConfigError otherwise)."""
        nodes, robots = set(node_ids), set(robot_ids)
        for (a, b), _ in self.loss_by_link:
            if a not in nodes or b not in nodes:
                raise ConfigError(f"--loss {a}/{b}: the mission's nodes are {sorted(nodes)}")
        for p in self.partitions:
            if p.node not in nodes or (p.peer is not None and p.peer not in nodes):
                raise ConfigError(f"--partition {p.spelling()}: the mission's nodes are {sorted(nodes)}")
        for e in self.restarts:
            if e.node not in robots:
                raise ConfigError(f"--restart {e.spelling()}: the mission's robots are {sorted(robots)}")
        for e in self.kills:
            if e.node not in nodes:
                raise ConfigError(f"--kill {e.spelling()}: the mission's nodes are {sorted(nodes)} "
                                  "(0 = base station, centralized only)")
        for f in self.freezes:
            if f.node not in nodes:
                raise ConfigError(f"--freeze {f.spelling()}: the mission's nodes are {sorted(nodes)}")

    # ------------------------------------------------------------------ records
    def spelling(self) -> str:
        """The command-line spelling of this plan (``parse_fault_spec(plan.spelling()) == plan``)."""
        parts = []
        if self.loss:
            parts.append(f"--loss {self.loss:g}")
        parts += [f"--loss {k}={p:g}" for k, p in self.loss_by_kind]
        parts += [f"--loss {a}/{b}={p:g}" for (a, b), p in self.loss_by_link]
        if self.delay_steps:
            parts.append(f"--delay {self.delay_steps}")
        if self.jitter_steps:
            parts.append(f"--jitter {self.jitter_steps}")
        if self.duplicate:
            parts.append(f"--duplicate {self.duplicate:g}")
        if self.reorder:
            parts.append(f"--reorder {self.reorder:g}")
        parts += [f"--partition {p.spelling()}" for p in self.partitions]
        parts += [f"--kill {e.spelling()}" for e in self.kills]
        parts += [f"--restart {e.spelling()}" for e in self.restarts]
        parts += [f"--freeze {f.spelling()}" for f in self.freezes]
        if self.seed is not None:
            parts.append(f"--fault-seed {self.seed}")
        return " ".join(parts)

    def to_dict(self) -> dict:
        """JSON-able record for metrics.json (with the spelling that reproduces it)."""
        d = asdict(self)
        d["loss_by_kind"] = {k: p for k, p in self.loss_by_kind}
        d["loss_by_link"] = {f"{a}/{b}": p for (a, b), p in self.loss_by_link}
        d["partitions"] = [p.spelling() for p in self.partitions]
        d["kills"] = [e.spelling() for e in self.kills]
        d["restarts"] = [e.spelling() for e in self.restarts]
        d["freezes"] = [f.spelling() for f in self.freezes]
        d["spelling"] = self.spelling()
        return d


# ---------------------------------------------------------------------------- parsing
def _parse_float(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not a number") from None


def _parse_int(text: str, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not a whole number") from None


def _parse_partition(text: str) -> Partition:
    m = _PARTITION_RE.match(text.strip())
    if m is None:
        raise ConfigError(f"--partition {text!r}: expected NODE:T1-T2 or NODE/PEER:T1-T2 (seconds), e.g. 2:60-180")
    node, peer, t0, t1 = m.groups()
    return Partition(int(node), None if peer is None else int(peer), float(t0), math.inf if t1 == "inf" else float(t1))


def _parse_process(text: str, flag: str) -> ProcessFault:
    m = _PROCESS_RE.match(text.strip())
    if m is None:
        raise ConfigError(f"{flag} {text!r}: expected ROBOT@T (seconds), e.g. 3@120")
    return ProcessFault(int(m.group(1)), float(m.group(2)))


def _parse_freeze(text: str) -> Freeze:
    m = _FREEZE_RE.match(text.strip())
    if m is None:
        raise ConfigError(f"--freeze {text!r}: expected NODE@T1-T2 (seconds), e.g. 2@60-90")
    return Freeze(int(m.group(1)), float(m.group(2)), float(m.group(3)))


def _parse_loss(items) -> tuple[float, tuple, tuple]:
    loss = 0.0
    n_global = 0
    by_kind: list = []
    by_link: list = []
    for item in items:
        key, eq, value = str(item).strip().partition("=")
        if not eq:
            loss = _check_probability("--loss", _parse_float(key, "--loss"))
            n_global += 1
            continue
        p = _check_probability(f"--loss {key}", _parse_float(value, f"--loss {key}"))
        link = _LINK_RE.match(key)
        if link is not None:
            a, b = sorted((int(link.group(1)), int(link.group(2))))
            if a == b:
                raise ConfigError(f"--loss {key}: a link joins two different nodes")
            by_link.append(((a, b), p))
        elif key in MESSAGE_TYPES:
            by_kind.append((key, p))
        else:
            raise ConfigError(f"--loss {item!r}: expected P, KIND=P (KIND one of {sorted(MESSAGE_TYPES)}) "
                              "or A/B=P for a link")
    if n_global > 1:
        raise ConfigError("--loss P given more than once")
    return loss, tuple(sorted(by_kind)), tuple(sorted(by_link))


def add_fault_arguments(ap: argparse.ArgumentParser) -> None:
    """The fault flags, shared by ``fleetscan run`` and :func:`parse_fault_spec`."""
    g = ap.add_argument_group("fault injection (see sims/faults.py)")
    g.add_argument("--loss", action="append", default=[], metavar="[KIND=|A/B=]P",
                   help="drop probability: global, per message kind (patch=0.5) or per link (1/2=0.5); repeatable")
    g.add_argument("--delay", default="0", metavar="STEPS", help="fixed delivery delay in simulation steps")
    g.add_argument("--jitter", default="0", metavar="STEPS", help="uniform extra delay 0..STEPS per delivery")
    g.add_argument("--duplicate", default="0", metavar="P", help="probability a delivery is duplicated")
    g.add_argument("--reorder", default="0", metavar="P", help="probability a delivery is moved within its step")
    g.add_argument("--partition", action="append", default=[], metavar="N[/M]:T1-T2",
                   help="cut node N off from everyone (or from M) for simulated T1 <= t < T2; repeatable")
    g.add_argument("--kill", action="append", default=[], metavar="R@T", help="kill node R (0: the base station) at simulated T")
    g.add_argument("--restart", action="append", default=[], metavar="R@T",
                   help="restart robot R at simulated T (it recovers its persisted patches)")
    g.add_argument("--freeze", action="append", default=[], metavar="N@T1-T2",
                   help="stop node N (SIGSTOP) for simulated T1 <= t < T2, then continue it; repeatable")
    g.add_argument("--fault-seed", default=None, metavar="SEED", help="seed of the fault streams (default: --seed)")


def fault_plan_from_args(args) -> FaultPlan:
    """The :class:`FaultPlan` of parsed arguments (see :func:`add_fault_arguments`)."""
    loss, by_kind, by_link = _parse_loss(args.loss)
    return FaultPlan(
        loss=loss, loss_by_kind=by_kind, loss_by_link=by_link,
        delay_steps=_parse_int(str(args.delay), "--delay"), jitter_steps=_parse_int(str(args.jitter), "--jitter"),
        duplicate=_parse_float(str(args.duplicate), "--duplicate"),
        reorder=_parse_float(str(args.reorder), "--reorder"),
        partitions=tuple(_parse_partition(p) for p in args.partition),
        kills=tuple(_parse_process(k, "--kill") for k in args.kill),
        restarts=tuple(_parse_process(k, "--restart") for k in args.restart),
        freezes=tuple(_parse_freeze(f) for f in getattr(args, "freeze", [])),
        seed=None if args.fault_seed is None else _parse_int(str(args.fault_seed), "--fault-seed"))


class _RaisingParser(argparse.ArgumentParser):
    def error(self, message):  # argparse would exit the process
        raise ConfigError(f"bad fault spec: {message}")


def parse_fault_spec(spec: str | list[str] | None) -> FaultPlan:
    """Parse the command-line spelling (a string as in a fleet file, or a list of arguments)."""
    if not spec:
        return FaultPlan()
    argv = shlex.split(spec) if isinstance(spec, str) else list(spec)
    ap = _RaisingParser(prog="faults", add_help=False)
    add_fault_arguments(ap)
    return fault_plan_from_args(ap.parse_args(argv))


def with_seed(plan: FaultPlan, mission_seed: int) -> FaultPlan:
    """The plan with its seed resolved (the mission seed unless ``--fault-seed`` was given)."""
    import dataclasses

    return plan if plan.seed is not None else dataclasses.replace(plan, seed=int(mission_seed))


# ---------------------------------------------------------------------------- the faulty in-memory bus
@dataclass
class FaultStats:
    """What the faults did, per kind (JSON-able through :meth:`to_dict`)."""

    dropped_by_kind: dict = field(default_factory=lambda: defaultdict(int))
    partitioned_by_kind: dict = field(default_factory=lambda: defaultdict(int))
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0
    down_dropped: int = 0

    def to_dict(self) -> dict:
        return {"dropped_by_kind": dict(sorted(self.dropped_by_kind.items())),
                "partitioned_by_kind": dict(sorted(self.partitioned_by_kind.items())),
                "dropped": int(sum(self.dropped_by_kind.values())),
                "partitioned": int(sum(self.partitioned_by_kind.values())),
                "duplicated": self.duplicated, "reordered": self.reordered, "delayed": self.delayed,
                "down_dropped": self.down_dropped}


class LinkFaults:
    """The per-delivery decisions of a :class:`FaultPlan`, from seeded per-stream rngs.

    Shared by :class:`FaultyBus` and the Zenoh node shell: whoever calls :meth:`on_send`
    for the messages of a stream ``(sender, recipient, kind)`` in their send order gets the
    same decisions, whichever process makes them.

    Parameters
    ----------
    plan : FaultPlan
        Its ``seed`` should be resolved (see :func:`with_seed`); None is taken as 0.
    stats : FaultStats or None
        Where the decisions are counted (a new one by default).
    """

    def __init__(self, plan: FaultPlan, stats: "FaultStats | None" = None) -> None:
        self.plan = plan
        self.stats = FaultStats() if stats is None else stats
        self._seed = 0 if plan.seed is None else int(plan.seed)
        self._streams: dict = {}

    def stream(self, sender: int, recipient: int, kind: str) -> np.random.Generator:
        key = (sender, recipient, kind)
        g = self._streams.get(key)
        if g is None:
            g = self._streams[key] = np.random.default_rng([self._seed, sender, recipient, _KIND_INDEX[kind]])
        return g

    def reorder_stream(self, recipient: int) -> np.random.Generator:
        key = ("reorder", recipient)
        g = self._streams.get(key)
        if g is None:
            g = self._streams[key] = np.random.default_rng([self._seed, recipient, REORDER_STREAM])
        return g

    def on_send(self, sender: int, recipient: int, kind: str, t_send_s: float) -> list[tuple[int, bool]]:
        """The copies of one delivery that survive, as ``[(delay_steps, reorder)]`` (``[]``: lost or cut).

        One draw per decision in a fixed order (loss, delay, reorder, duplicate, then the
        copy's delay and reorder) keeps each stream reproducible.
        """
        plan = self.plan
        if plan.partitioned(sender, recipient, t_send_s):
            self.stats.partitioned_by_kind[kind] += 1
            return []
        rng = self.stream(sender, recipient, kind)
        p = plan.drop_probability(sender, recipient, kind)
        if p > 0 and rng.random() < p:
            self.stats.dropped_by_kind[kind] += 1
            return []
        copies = [self._copy(rng)]
        if plan.duplicate and rng.random() < plan.duplicate:
            self.stats.duplicated += 1
            copies.append(self._copy(rng))
        return copies

    def _copy(self, rng) -> tuple[int, bool]:
        plan = self.plan
        delay = plan.delay_steps + (int(rng.integers(0, plan.jitter_steps + 1)) if plan.jitter_steps else 0)
        if delay:
            self.stats.delayed += 1
        return delay, bool(plan.reorder) and rng.random() < plan.reorder

    def reorder(self, recipient: int, entries: list, moved) -> list:
        """One recipient's deliveries of a step, in order, with those flagged in ``moved`` (a list of
        bools) re-inserted at random places among the others; returns the new order."""
        if not any(moved):
            return list(entries)
        rng = self.reorder_stream(recipient)
        out = [e for e, m in zip(entries, moved) if not m]
        for e, m in zip(entries, moved):
            if m:
                out.insert(int(rng.integers(0, len(out) + 1)), e)
                self.stats.reordered += 1
        return out

    def cut_in_flight(self, sender: int, recipient: int, kind: str, t_s: float) -> bool:
        """Whether a delivery due now is lost because a partition started while it was in flight."""
        if self.plan.partitioned(sender, recipient, t_s):
            self.stats.partitioned_by_kind[kind] += 1
            return True
        return False


class FaultyBus(InprocBus):
    """The in-memory bus with a :class:`FaultPlan` applied to every delivery (through :class:`LinkFaults`).

    Same interface as :class:`InprocBus`; the shell calls :meth:`set_time` with the
    simulated time before each step's sends and :meth:`drain` once per step.  ``plan``
    may be replaced between steps (a test heals the links that way; the streams go on).

    Parameters
    ----------
    mission_key : str
    node_ids : iterable of int
    plan : FaultPlan
        Its ``seed`` must be resolved (see :func:`with_seed`); None is taken as 0.
    """

    def __init__(self, mission_key: str, node_ids, plan: FaultPlan) -> None:
        super().__init__(mission_key, node_ids, drop_probability=0.0, seed=0)
        self.links = LinkFaults(plan)
        self.faults = self.links.stats
        self._pending: list = []  # [due_drain, order, recipient, payload, kind, sender, reorder]
        self._order = 0
        self._drains = 0

    @property
    def plan(self) -> FaultPlan:
        return self.links.plan

    @plan.setter
    def plan(self, plan: FaultPlan) -> None:
        self.links.plan = plan

    def _route(self, sender: int, recipient: int, kind: str, payload: bytes) -> None:
        copies = self.links.on_send(sender, recipient, kind, self.now_s)
        if not copies:
            self.stats.dropped_by_fault += 1
            return
        for delay, reorder in copies:
            self._pending.append([self._drains + 1 + delay, self._order, recipient, payload, kind, sender, reorder])
            self._order += 1

    def inject(self, recipient: int, payload: bytes) -> None:
        self._pending.append([self._drains + 1, self._order, recipient, bytes(payload), None, None, False])
        self._order += 1

    def purge(self, recipient: int) -> int:
        """Forget every delivery queued for ``recipient`` (it was stopped or dead while they were sent,
        as a restarted or continued process of the Zenoh fleet never receives them); returns how many."""
        n = sum(1 for e in self._pending if e[2] == recipient)
        self._pending = [e for e in self._pending if e[2] != recipient]
        self.faults.down_dropped += n
        return n

    def in_flight(self) -> int:
        """Deliveries queued and not yet due."""
        return len(self._pending)

    def drain(self) -> list[tuple[int, int, object]]:
        self._drains += 1
        due = [e for e in self._pending if e[0] <= self._drains]
        self._pending = [e for e in self._pending if e[0] > self._drains]
        due.sort(key=lambda e: (e[0], e[1]))
        if any(e[6] for e in due):
            # each recipient's reordered deliveries move among that recipient's others; the slots the
            # recipient occupies in the step's order stay its own (other recipients are not affected)
            for r in sorted({e[2] for e in due if e[6]}):
                slots = [i for i, e in enumerate(due) if e[2] == r]
                mine = [due[i] for i in slots]
                for i, e in zip(slots, self.links.reorder(r, mine, [e[6] for e in mine])):
                    due[i] = e
        out = []
        for _, _, r, payload, kind, sender, _ in due:
            if r in self.down:
                self.faults.down_dropped += 1
                continue
            if sender is not None and self.links.cut_in_flight(sender, r, kind, self.now_s):
                self.stats.dropped_by_fault += 1
                continue
            self._accept(r, payload, out)
        return out


class ReconvergenceMeter:
    """Time from the end of each scripted partition until the live robots agree again.

    Robots keep closing patches, so their id sets are rarely equal at an instant; what is
    measured is the time from a partition's end ``t1`` until every live robot holds every
    patch that a live robot had made by ``t1`` (the patches the partition kept apart).
    :meth:`observe` is called at every tick with each live robot's known patch ids.
    """

    def __init__(self, plan: FaultPlan) -> None:
        self._open = sorted({p.t1_s for p in plan.partitions if math.isfinite(p.t1_s)})
        self._targets: list = []  # [end_s, union at end, result or None]
        self.results: list[dict] = []

    def observe(self, t_s: float, known_ids: dict) -> None:
        """``known_ids``: robot id -> iterable of (owner, seq) held by that live robot."""
        sets = {int(r): {(int(a), int(b)) for a, b in ids} for r, ids in known_ids.items()}
        while self._open and t_s + 1e-9 >= self._open[0]:
            end = self._open.pop(0)
            union = {pid for r, ids in sets.items() for pid in ids if pid[0] == r}
            self._targets.append([end, union])
        for target in list(self._targets):
            end, union = target
            if sets and all(union <= ids for ids in sets.values()):
                self.results.append({"partition_end_s": end, "reconvergence_s": float(t_s - end),
                                     "patches": len(union)})
                self._targets.remove(target)

    def record(self) -> list[dict]:
        """Measured re-convergences, plus ``reconvergence_s: None`` for a partition the run ended in."""
        return self.results + [{"partition_end_s": end, "reconvergence_s": None, "patches": len(union)}
                               for end, union in self._targets]


def make_bus(mission_key: str, node_ids, plan: FaultPlan | None, mission_seed: int) -> InprocBus:
    """The plain bus for an empty plan (bit-identical to a run without faults), a :class:`FaultyBus` otherwise."""
    if plan is None or not plan.active:
        return InprocBus(mission_key, node_ids, seed=mission_seed)
    return FaultyBus(mission_key, node_ids, with_seed(plan, mission_seed))
