"""``fleetscan agent`` and ``fleetscan basestation``: one fleet node per OS process over Zenoh.

Theory of operation
-------------------
A node is a :class:`~fleetscan.sims.mission.RobotRuntime` (simulated body,
depth camera and odometry inside this process — sensor data never crosses the
network — around the unchanged :class:`~fleetscan.agent.core.RobotCore`) or a
:class:`~fleetscan.sims.mission.BaseRuntime`, plus a
:class:`~fleetscan.deploy.zenoh_transport.ZenohTransport`.  Every node
derives the same :class:`~fleetscan.sims.mission.MissionWorld` from the fleet
file, so lattices, start poses and planner seeds agree without being sent.

Lockstep clock (``--clock lockstep``): the clock authority (the launcher)
publishes ``{"step": t, "now": t*dt}``; each node then runs the in-process
runner's step order, split in two phases:

* phase 0 (A): move the body, sense (odometry, maybe a frame), publish what
  the core emitted, then publish a report ``(t, 0, counts)`` where ``counts``
  is the number of messages sent to each recipient in the phase;
* wait until every live peer's reports for (t-1, 1) and (t, 0) arrived and as
  many messages as they announced for us (a timeout logs and proceeds, for
  lossy links), deliver them sorted by (step, phase, sender, sequence) — the
  in-process bus order — then tick the core when a tick is due;
* phase 1 (B): publish what the core emitted, wait for our own patch queries
  to be answered, publish the report ``(t, 1, counts, status)``.

The authority issues step t+1 once every live node reported (t, 1).  Messages
carry ``(step, phase, seq)`` as Zenoh attachment, so a run does not depend on
machine load or on Zenoh's thread scheduling.

Faults (``faults`` of the fleet file, sims/faults.py): the *receiving* shell
applies the link faults once a slot is complete, through the same
:class:`~fleetscan.sims.faults.LinkFaults` streams as the in-memory
FaultyBus, fed the same messages in the same (step, phase, sender, seq)
order — so loss, delay, duplication, reordering and partitions are
deterministic for a seed.  A patch request is decided by the requester (as a
``patch_req`` to the responder; a delay postpones the delivery of its
replies) and each reply by the requester again (as a ``patch`` from the
responder).  Clock commands and reports (``.../clock...``) and monitoring are
never faulted.  Process faults are the launcher's: its clock commands carry
``lost`` / ``joined`` (kills and restarts, delivered to the core as PeerLost /
PeerJoined before the step, as in the in-process runner), ``frozen`` (nodes
stopped with SIGSTOP: not waited for) and ``resumed`` (a node continued with
SIGCONT drops what reached it while it was stopped and resumes at the latest
step).  A crash that is not scripted is seen through liveliness.

Realtime clock (``--clock realtime --rate R``): steps follow the wall clock
(R simulated seconds per second); whatever has arrived is delivered at the
next step; status reports go to the monitor key every tick.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import resource
import signal
import sys
import time
from collections import defaultdict

import numpy as np

from fleetscan.common import keyexpr as kx
from fleetscan.common.errors import ConfigError

log = logging.getLogger("fleetscan.node")

PHASE_SENSE, PHASE_END = 0, 1
#: a tag's 4th element marks a patch reply obtained by our own query
LOCAL_REPLY = 1


def _die_with_parent() -> None:
    """Linux: get SIGTERM when the launcher dies, so that no node outlives it (best effort elsewhere)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:  # pragma: no cover - not Linux
        pass


def _slot_order(key: tuple) -> tuple:
    """(step, phase, sender, local): a responder's replies to our patch queries come before its own END
    messages, where the in-process bus has them (it answers while delivering, before it ticks)."""
    return key[0], key[1], key[2], -key[3]


def _ordered(key: tuple, entries: list) -> list:
    """One buffer slot as ``[(order, sender, msg)]``; the replies to one query batch share the query's
    seq and arrive in any order, so they are put in patch-id order (the responder's reply order)."""
    def tie(e):
        m = e[1]
        return (e[0], int(getattr(m, "owner_id", 0)), int(getattr(m, "seq", 0))) if key[3] else (e[0], 0, 0)
    return [(_slot_order(key) + tie(e), key[2], e[1]) for e in sorted(entries, key=tie)]


class RobotNode:
    """A robot's runtime as a fleet node.

    Parameters
    ----------
    world : MissionWorld
    robot_id : int
    start_pose : (x, y, z, yaw) or None
        The mission's start pose of this robot (None: the scene's).
    state_dir : str or None
        Persist every private patch here before it is published (atomic, checksummed,
        deploy/persist.py) and restore what is there at start: a restarted agent gets its map back.
    resume_pose : (x, y, z, yaw) or None
        A restarted agent's body pose (where the killed process left it).
    """

    def __init__(self, world, robot_id: int, start_pose=None, state_dir: str | None = None,
                 resume_pose=None) -> None:
        from fleetscan.agent.mapping.patches import PatchMap
        from fleetscan.sims.bodies import RobotBody
        from fleetscan.sims.camera import DepthCamera
        from fleetscan.sims.mission import RobotRuntime

        if start_pose is not None:
            world.starts[robot_id] = tuple(start_pose)
        self.node_id = robot_id
        self.role = "agent"
        self.world = world
        camera = DepthCamera(world.scene.render_mesh, world.cfg.camera, world.cfg.noise)
        self.store = None
        self.restored = None
        core = world.robot_core(robot_id)
        if state_dir is not None and core.patches is not None:
            from fleetscan.deploy.persist import PatchStore

            self.store = PatchStore(state_dir, robot_id, fsync=True)
            pm = PatchMap(robot_id, world.map_lattice())
            self.restored = self.store.restore_into(pm)
            core = world.robot_core(robot_id, patch_map=pm)
            if self.restored.restored or self.restored.corrupt:
                log.info("robot %d: restored %d persisted patches (%d corrupt files skipped)", robot_id,
                         self.restored.restored, self.restored.corrupt)
        self.rt = RobotRuntime(world, robot_id, camera, core)
        self.start_W = self.rt.body.position_W.copy()
        if resume_pose is not None:
            x, y, z, yaw = resume_pose
            self.rt.body = RobotBody(world.fleet[robot_id], (x, y, z), yaw)
            self.rt.trajectory = [self.rt.body.position_W.copy()]
        self.plan_stage_s: dict[str, list[float]] = {}

    def persist(self) -> None:
        if self.store is not None:
            self.store.persist_new(self.rt.core.patches)

    def resume(self, now_s: float) -> None:
        """After a restart or a freeze: the frame schedule starts again now (no burst of missed frames)."""
        self.rt.next_frame_s = max(self.rt.next_frame_s, now_s) if self.rt.frame_seq else now_s

    def pose(self) -> list:
        """[x, y, z, yaw, odometer_m] of the body (the launcher's record of a robot it may kill)."""
        b = self.rt.body
        return [float(v) for v in b.position_W] + [float(b.yaw_rad), float(b.odometer_m)]

    def body_counts(self) -> dict:
        """The body's time budget and stops so far (the launcher keeps them for a robot it may kill)."""
        b = self.rt.body
        return {"time_budget_s": {k: float(v) for k, v in b.time_budget_s.items()},
                "stops": {k: int(v) for k, v in b.stops.items()}}

    def patch_lookup(self, pid):
        pm = self.rt.core.patches
        if pm is None:
            return None
        p = pm.get((int(pid[0]), int(pid[1])))
        return None if p is None else p.blob

    def begin(self) -> None:
        self.rt.start()

    def step_world(self, dt_s: float, now_s: float) -> None:
        self.rt.move(dt_s, now_s)
        self.rt.sense(now_s)

    def deliver(self, sender: int, msg, now_s: float) -> None:
        self.rt.deliver(sender, msg, now_s)

    def peer_event(self, event, now_s: float) -> None:
        self.rt.handle(event, now_s)

    def tick(self, now_s: float) -> None:
        before = self.rt.core.stats.replans
        self.rt.tick(now_s)
        if self.rt.core.stats.replans != before:
            for k, v in (self.rt.core.last_plan_stats or {}).get("stage_s", {}).items():
                self.plan_stage_s.setdefault(k, []).append(float(v))

    def take_outbox(self) -> list:
        return self.rt.take_outbox()

    def status(self) -> dict:
        core = self.rt.core
        n_ises = (core.last_plan_stats or {}).get("n_ises")
        st = {"finished": core.finished_reason is not None and not self.rt.body.busy,
              "reason": core.finished_reason, "path_m": float(self.rt.body.odometer_m),
              "frames": int(self.rt.frame_seq), "n_ises": n_ises, "replans": int(core.stats.replans),
              "done": bool(self.rt.finished), "arch": core.arch}
        if core.patches is not None and core.arch == "distributed":
            st["ids"] = [[int(a), int(b)] for a, b in core.patches.known_ids()]
        return st

    def write_outputs(self, out_dir: str) -> dict:
        from fleetscan.agent.mapping.codec import encode_subvolume

        core = self.rt.core
        rep = {"trajectory": np.asarray(self.rt.trajectory).tolist(), "start_W": self.start_W.tolist(),
               "odometer_m": float(self.rt.body.odometer_m), "core_stats": vars(core.stats),
               "time_budget_s": dict(self.rt.body.time_budget_s), "stops": dict(self.rt.body.stops),
               "plan_stage_s": self.plan_stage_s}
        if self.restored is not None:
            rep["restored"] = {"patches": self.restored.restored, "corrupt": self.restored.corrupt}
        if core.patches is not None:
            pm = core.patches
            # what the robot shares with its teammates (before its last, never-sent patch is closed)
            rep["patch_ids"] = [list(p) for p in pm.known_ids()]
            with open(os.path.join(out_dir, f"node_{self.node_id}_map.fsv"), "wb") as fh:
                fh.write(encode_subvolume(pm.fused.as_subvolume()))
            pm.close_current()
            rep["private_ids"] = [list(p) for p in sorted(pm.private)]
            pdir = os.path.join(out_dir, f"node_{self.node_id}_patches")
            os.makedirs(pdir, exist_ok=True)
            # public copies too: the patches of a robot that died survive here (the launcher fuses the union)
            for (owner, seq), patch in sorted(pm.private.items()) + sorted(pm.public.items()):
                with open(os.path.join(pdir, f"{owner}_{seq}.fsv"), "wb") as fh:
                    fh.write(patch.blob)
            rep["patch_stats"] = vars(pm.stats)
        return rep


class BaseNode:
    """The base station's runtime as a fleet node (node 0)."""

    def __init__(self, world) -> None:
        from fleetscan.sims.mission import BaseRuntime

        self.node_id = 0
        self.role = "basestation"
        self.world = world
        self.rt = BaseRuntime(world.base_core())
        self.plan_stage_s: dict[str, list[float]] = {}

    patch_lookup = None

    def begin(self) -> None:
        pass

    def persist(self) -> None:
        pass

    def resume(self, now_s: float) -> None:
        pass

    def pose(self) -> None:
        return None

    def body_counts(self) -> None:
        return None

    def step_world(self, dt_s: float, now_s: float) -> None:
        pass

    def deliver(self, sender: int, msg, now_s: float) -> None:
        from fleetscan.agent.events import MessageReceived

        self.rt.handle(MessageReceived(sender, msg), now_s)

    def peer_event(self, event, now_s: float) -> None:
        self.rt.handle(event, now_s)

    def tick(self, now_s: float) -> None:
        from fleetscan.agent.events import Ticked

        core = self.rt.core
        before = core.stats.replans
        self.rt.handle(Ticked(), now_s)
        if core.stats.replans != before and core.last_outcome is not None:
            for k, v in (core.last_outcome.stats or {}).get("stage_s", {}).items():
                self.plan_stage_s.setdefault(k, []).append(float(v))

    def take_outbox(self) -> list:
        return self.rt.take_outbox()

    def status(self) -> dict:
        core = self.rt.core
        out = core.last_outcome
        return {"finished": bool(self.rt.finished), "reason": core.finished_reason,
                "n_ises": None if out is None else out.n_ises, "replans": int(core.stats.replans),
                "done": bool(self.rt.finished)}

    def write_outputs(self, out_dir: str) -> dict:
        from fleetscan.agent.mapping.codec import encode_subvolume

        with open(os.path.join(out_dir, "node_0_map.fsv"), "wb") as fh:
            fh.write(encode_subvolume(self.rt.core.map.as_subvolume()))
        return {"core_stats": vars(self.rt.core.stats), "plan_stage_s": self.plan_stage_s}


class NodeShell:
    """Runs one node: the clock protocol between its runtime and its transport."""

    def __init__(self, node, transport, world, clock: str = "lockstep", rate: float = 1.0,
                 step_timeout_s: float = 30.0, stall_timeout_s: float = 900.0, faults=None) -> None:
        from fleetscan.sims.faults import LinkFaults

        self.node = node
        self.tr = transport
        self.world = world
        self.me = node.node_id
        self.m = world.mission_key
        self.clock = clock
        self.rate = float(rate)
        self.step_timeout_s = float(step_timeout_s)
        self.stall_timeout_s = float(stall_timeout_s)
        self.peers = set(world.node_ids) - {self.me}
        self.buffer: dict = defaultdict(list)  # (step, phase, sender, local) -> [(seq, msg)]
        self.expected: dict = {}  # (sender, step, phase) -> messages announced for us
        self.commands: list = []
        self.peer_events: list = []
        self.known_alive: set[int] = set()
        self.lost: set[int] = set()
        self.late_messages = 0
        self.dropped_while_stopped = 0
        #: (step, phase) before which a message is stale (set when this node resumes after a stop)
        self.drop_before = (0, PHASE_SENSE)
        self.resumes = 0
        self.steps_run = 0
        self.timeouts = 0
        self.sync_wait_s = 0.0
        self.now_s = 0.0
        self.step = 0
        self.stop_reason = None
        #: a restarted agent (rejoins a running mission at the first step it is sent)
        self.rejoin = False
        self._seq = 0
        self._counts: dict = defaultdict(int)
        #: the fault plan (seed resolved); link faults applied to what this node receives
        self.plan = faults
        self.links = LinkFaults(faults) if faults is not None and faults.link_faults else None
        self.delayed: list = []  # [due_step, order, copy, sender, msg, reorder]
        #: membership announced by the clock authority (scripted process faults)
        self.frozen: set[int] = set()
        self.announced: set[int] = set()
        #: node -> first step it takes part in again (restarted or resumed; we ourselves included)
        self.joined_at: dict[int, int] = {}
        self.tr.subscribe_control(kx.clock(self.m))
        self.tr.subscribe_control(kx.clock_done_sub(self.m))

    # ------------------------------------------------------------------ intake
    def _absorb(self) -> None:
        for r in self.tr.poll():
            tag = r.tag
            if tag is None or len(tag) < 3:
                self.buffer[(self.step, PHASE_END, r.sender, 0)].append((self._seq_untagged(), r.msg))
                continue
            local = int(tag[3]) if len(tag) > 3 else 0
            if (int(tag[0]), int(tag[1])) < self.drop_before:
                # sent to us while we were stopped: lost (the backlog is read after SIGCONT, bit by bit)
                self.dropped_while_stopped += 1
                continue
            self.buffer[(int(tag[0]), int(tag[1]), r.sender, local)].append((int(tag[2]), r.msg))
        for key, obj in self.tr.take_control():
            if not isinstance(obj, dict):
                continue
            if key == kx.clock(self.m):
                self.commands.append(obj)
            elif "step" in obj and "node" in obj and obj.get("node") != self.me:
                try:
                    n = int(obj["counts"].get(str(self.me), 0))
                    self.expected[(int(obj["node"]), int(obj["step"]), int(obj["phase"]))] = n
                except (AttributeError, KeyError, TypeError, ValueError):
                    continue
        for kind, node in self.tr.take_peer_events():
            if node not in self.world.node_ids:
                continue
            if kind == "joined":
                # lockstep: a node comes back only when the authority says so (the step it rejoins at
                # must be the same for everyone); realtime: as soon as it is seen
                if node in self.lost and self.clock != "lockstep":
                    self.lost.discard(node)
                    self.peer_events.append(("joined", node))
                self.known_alive.add(node)
            elif node not in self.lost and node not in self.frozen:
                # a node the authority stopped (SIGSTOP) may drop its liveliness under load: not a death
                self.lost.add(node)
                self.announced.discard(node)
                self.peer_events.append(("lost", node))

    _untagged = 0

    def _seq_untagged(self) -> int:
        self._untagged += 1
        return self._untagged

    # ------------------------------------------------------------------ sending
    def _flush(self, step: int, phase: int) -> dict:
        counts: dict = defaultdict(int)
        seq = 0
        from fleetscan.common.messages import PatchRequestMsg

        out = self.node.take_outbox()
        if out:
            self.node.persist()  # a patch is on disk before it is on the wire
        for msg, to in out:
            if isinstance(msg, PatchRequestMsg) and to is not None:
                if self.links is None:
                    # the replies are delivered where the in-process bus delivers them: the request reaches the
                    # responder at step + 1, which answers in that step's END phase
                    self.tr.publish(msg, to, tag=(step + 1, phase, seq, LOCAL_REPLY))
                else:
                    # the request crosses the link to the responder: lost, cut or delayed here; its
                    # replies are tagged as if answered ``delay`` steps later (and face the link back)
                    copies = self.links.on_send(self.me, int(to), msg.KIND, step * self.world.cfg.dt_s)
                    for copy, (delay, _) in enumerate(copies):
                        # a duplicate's replies follow the original's, as the responder answers it second
                        self.tr.publish(msg, to, tag=(step + 1 + delay, phase, 4 * seq + copy, LOCAL_REPLY))
            else:
                self.tr.publish(msg, to, tag=(step, phase, seq))
                for r in ([to] if to is not None else self.peers):
                    counts[str(r)] += 1
            seq += 1
        return dict(counts)

    def _status(self) -> dict:
        st = self.node.status()
        if "ids" in st and not (self.plan is not None and self.plan.partitions):
            del st["ids"]  # only the authority's re-convergence meter needs them
        return st

    def _report(self, step: int, phase: int, counts: dict, status: dict | None = None) -> None:
        obj = {"node": self.me, "step": step, "phase": phase, "counts": counts}
        if status is not None:
            obj["status"] = status
        if phase == PHASE_END and step >= 1:
            pose = self.node.pose()
            if pose is not None:
                obj["pose"] = pose  # where a restarted agent's body resumes
                obj["body_counts"] = self.node.body_counts()  # what a killed one had counted
        self.tr.put_control(kx.clock_done(self.m, self.me), obj)

    # ------------------------------------------------------------------ delivery
    def _live_peers(self) -> set[int]:
        """The peers whose slots are waited for: reachable (or announced back) and neither lost nor stopped."""
        return ((self.tr.alive_peers() | self.announced) & self.peers) - self.lost - self.frozen

    def _slot_complete(self, step: int, phase: int) -> bool:
        for p in self._live_peers():
            if (step, phase) < (self.joined_at.get(p, 0), PHASE_SENSE):
                continue  # a peer (re)joined or resumed at a later step never sent this slot (or not to us)
            n = self.expected.get((p, step, phase))
            if n is None or len(self.buffer.get((step, phase, p, 0), ())) < n:
                return False
        return True

    def _wait_slots(self, slots) -> None:
        t0 = time.perf_counter()
        deadline = time.monotonic() + self.step_timeout_s
        while True:
            self._absorb()
            if all(self._slot_complete(s, ph) for s, ph in slots if s >= 1):
                break
            left = deadline - time.monotonic()
            if left <= 0:
                self.timeouts += 1
                missing = [(p, s, ph) for s, ph in slots for p in self._live_peers()
                           if (p, s, ph) not in self.expected
                           or len(self.buffer.get((s, ph, p, 0), ())) < self.expected[(p, s, ph)]]
                log.warning("node %d step %d: gave up waiting for %s after %.0f s", self.me, self.step, missing,
                            self.step_timeout_s)
                break
            self.tr.wait_activity(min(left, 0.5))
        self.sync_wait_s += time.perf_counter() - t0

    def _deliver_slots(self, slots, now_s: float) -> None:
        from fleetscan.agent.events import PeerJoined, PeerLost

        for kind, node in sorted(self.peer_events, key=lambda e: (e[1], e[0])):
            self.node.peer_event(PeerJoined(node) if kind == "joined" else PeerLost(node), now_s)
        self.peer_events.clear()
        batch = []  # (order, sender, msg) in the in-process bus order
        # anything older (a late message after a timeout) is delivered now rather than lost
        for key in sorted((k for k in self.buffer if (k[0], k[1]) < slots[0]), key=_slot_order):
            self.late_messages += len(self.buffer[key])
            batch += _ordered(key, self.buffer.pop(key))
        for step, phase in slots:
            for key in sorted((k for k in self.buffer if k[0] == step and k[1] == phase), key=_slot_order):
                batch += _ordered(key, self.buffer.pop(key))
        if self.links is None:
            for _, sender, msg in batch:
                self.node.deliver(sender, msg, now_s)
            return
        self._deliver_faulty(batch, now_s)

    def _deliver_faulty(self, batch: list, now_s: float) -> None:
        """The link faults on this node's deliveries, decided like FaultyBus decides them at the send."""
        dt = self.world.cfg.dt_s
        for order, sender, msg in batch:
            step, phase = order[0], order[1]
            # a message of (s, END) is due at step s + 1, one of (s, SENSE) at step s (the bus' drains)
            base = step + (1 if phase == PHASE_END else 0)
            for copy, (delay, reorder) in enumerate(self.links.on_send(sender, self.me, msg.KIND, step * dt)):
                self.delayed.append((base + delay, order, copy, sender, msg, reorder))
        due = sorted((e for e in self.delayed if e[0] <= self.step), key=lambda e: e[:3])
        self.delayed = [e for e in self.delayed if e[0] > self.step]
        for _, _, _, sender, msg, _ in self.links.reorder(self.me, due, [e[5] for e in due]):
            if not self.links.cut_in_flight(sender, self.me, msg.KIND, now_s):
                self.node.deliver(sender, msg, now_s)

    def fault_stats(self) -> dict | None:
        return None if self.links is None else self.links.stats.to_dict()

    # ------------------------------------------------------------------ scripted process faults
    def _membership(self, cmd: dict, now_s: float) -> None:
        """Apply the authority's announcements before the step (the in-process runner's order)."""
        from fleetscan.agent.events import PeerJoined, PeerLost

        self.frozen = {int(n) for n in cmd.get("frozen", ())} - {self.me}
        stale_lost = {int(e[1]) for e in self.peer_events if e[0] == "lost"} & self.frozen
        if stale_lost:
            self.peer_events = [e for e in self.peer_events if not (e[0] == "lost" and int(e[1]) in stale_lost)]
            self.lost -= stale_lost
        for n in cmd.get("resumed", ()):
            self.joined_at[int(n)] = int(cmd["step"])
        # liveliness may have told us first: its event is superseded by the announcement (same step for all)
        named = {int(n) for n in (*cmd.get("lost", ()), *cmd.get("joined", ()))}
        seen_lost = {int(e[1]) for e in self.peer_events if e[0] == "lost" and int(e[1]) in named}
        self.peer_events = [e for e in self.peer_events if int(e[1]) not in named]
        for n in cmd.get("lost", ()):
            n = int(n)
            if n != self.me and n in self.peers:
                self.announced.discard(n)
                if n not in self.lost or n in seen_lost:
                    self.lost.add(n)
                    self.node.peer_event(PeerLost(n), now_s)
        for n in cmd.get("joined", ()):
            n = int(n)
            if n != self.me and n in self.peers:
                self.announced.add(n)
                self.joined_at[n] = int(cmd["step"])
                if n in self.lost:
                    self.lost.discard(n)
                    self.node.peer_event(PeerJoined(n), now_s)

    def _resume_at(self, step: int, now_s: float) -> None:
        """This node was stopped: what reached it meanwhile is dropped (as the bus drops it), go on at ``step``."""
        self.drop_before = (step, PHASE_SENSE)
        stale = [k for k in self.buffer if (k[0], k[1]) < (step, PHASE_SENSE)]
        self.dropped_while_stopped += sum(len(self.buffer.pop(k)) for k in stale)
        self.dropped_while_stopped += len(self.delayed)
        self.delayed = []
        self.expected = {k: v for k, v in self.expected.items() if (k[1], k[2]) >= (step, PHASE_SENSE)}
        self.node.resume(now_s)
        self.resumes += 1
        for p in self.peers:  # what the peers sent before this step did not reach us
            self.joined_at[p] = max(self.joined_at.get(p, 0), step)

    # ------------------------------------------------------------------ lockstep
    def _next_command(self) -> dict:
        deadline = time.monotonic() + self.stall_timeout_s
        while not self.commands:
            self._absorb()
            if self.commands:
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"node {self.me}: no clock command for {self.stall_timeout_s:.0f} s")
            self.tr.wait_activity(0.5)
        return self.commands.pop(0)

    def wait_fleet(self, timeout_s: float, peers=None) -> None:
        """Wait until every node of the fleet (or of ``peers``) is alive."""
        want = set(self.peers if peers is None else peers)
        deadline = time.monotonic() + timeout_s
        while True:
            self._absorb()
            if want <= self.tr.alive_peers():
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"node {self.me}: peers {sorted(want - self.tr.alive_peers())} "
                                   f"not reachable after {timeout_s:.0f} s")
            self.tr.wait_activity(0.2)
        self.known_alive = set(self.tr.alive_peers())
        self.peer_events.clear()

    def run_lockstep(self) -> str:
        cfg = self.world.cfg
        dt = cfg.dt_s
        steps_per_tick = max(1, int(round(cfg.tick_period_s / dt)))
        self.node.begin()
        # readiness is repeated until the authority starts: a report sent before its subscription reached us is lost
        next_ready = 0.0
        while not self.commands:
            # every 0.2 s, not on every wake-up: the peers' own ready reports wake us, and answering each
            # of them made the waiting fleet ping-pong hundreds of reports a second
            if time.monotonic() >= next_ready:
                self._report(0, PHASE_END, {}, {"ready": True})
                next_ready = time.monotonic() + 0.2
            self._absorb()
            if not self.commands:
                self.tr.wait_activity(max(0.0, next_ready - time.monotonic()))
        stopped = False
        while True:
            cmd = self._next_command()
            if cmd.get("stop"):
                self.stop_reason = cmd.get("reason")
                if self.step >= 1 and not stopped:
                    # what the peers sent in the last step still arrives, so that the final maps agree
                    self._wait_slots([(self.step, PHASE_END)])
                    self._deliver_slots([(self.step, PHASE_END)], self.now_s)
                return self.stop_reason or "stopped"
            if "step" not in cmd:
                continue
            t = int(cmd["step"])
            now = float(cmd["now"])
            self._membership(cmd, now)
            if self.me in cmd.get("frozen", ()):
                # a step issued while we were stopped (SIGSTOP), seen after SIGCONT: not ours to run
                stopped = True
                continue
            if stopped or self.me in cmd.get("resumed", ()) or (self.step == 0 and self.rejoin):
                stopped = False
                self._resume_at(t, now)
            self.step, self.now_s = t, now
            self.steps_run += 1
            self.node.step_world(dt, now)
            counts = self._flush(t, PHASE_SENSE)
            self._report(t, PHASE_SENSE, counts)
            slots = [(t - 1, PHASE_END), (t, PHASE_SENSE)]
            self._wait_slots(slots)
            self._deliver_slots(slots, now)
            if t % steps_per_tick == 0:
                self.node.tick(now)
            counts = self._flush(t, PHASE_END)
            if not self.tr.wait_queries(self.step_timeout_s):
                log.warning("node %d step %d: patch queries unanswered after %.0f s", self.me, t, self.step_timeout_s)
            self._report(t, PHASE_END, counts, self._status() if t % steps_per_tick == 0 else None)

    # ------------------------------------------------------------------ realtime
    def run_realtime(self, start_timeout_s: float = 60.0, authority: bool = True) -> str:
        cfg = self.world.cfg
        dt = cfg.dt_s
        steps_per_tick = max(1, int(round(cfg.tick_period_s / dt)))
        self.node.begin()
        if authority:
            next_ready = 0.0
            while not any(c.get("start") for c in self.commands):
                if time.monotonic() >= next_ready:  # rate-limited, as in run_lockstep
                    self._report(0, PHASE_END, {}, {"ready": True})
                    next_ready = time.monotonic() + 0.2
                self._absorb()
                self.tr.wait_activity(max(0.0, next_ready - time.monotonic()))
            self.commands = [c for c in self.commands if not c.get("start")]
        t0 = time.monotonic()
        t = 0
        while True:
            t += 1
            now = t * dt
            if now > cfg.max_sim_time_s + 1e-9:
                return "time cap reached"
            target = t0 + now / self.rate
            while time.monotonic() < target:
                self.tr.wait_activity(target - time.monotonic())
                self._absorb()
                if any(c.get("stop") for c in self.commands):
                    return "stopped"
            self.step, self.now_s = t, now
            self.node.step_world(dt, now)
            self._flush(t, PHASE_SENSE)
            self._absorb()
            self._deliver_slots(sorted({(k[0], k[1]) for k in self.buffer}) or [(t, PHASE_END)], now)
            if t % steps_per_tick == 0:
                self.node.tick(now)
            self._flush(t, PHASE_END)
            if t % steps_per_tick == 0:
                st = self.node.status()
                self.tr.put_control(kx.monitor(self.m, self.me), {"node": self.me, "step": t, "now": now, **st})
                if st.get("done") or (not authority and st.get("finished")):
                    return st.get("reason") or "finished"
            if any(c.get("stop") for c in self.commands):
                return "stopped"


# ---------------------------------------------------------------------------- entry points
def build_parser(role: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=f"fleetscan {role}",
                                 description=f"run one {'robot' if role == 'agent' else 'base station'} "
                                             "of a fleet over Zenoh")
    if role == "agent":
        ap.add_argument("--id", type=int, required=True, help="robot id (1..N, as in the fleet file)")
    ap.add_argument("--fleet", required=True, help="fleet file (.toml or .json, see deploy/fleets/)")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), help="default: the fleet file's")
    ap.add_argument("--rate", type=float, help="realtime: simulated seconds per wall second")
    ap.add_argument("--no-authority", action="store_true",
                    help="realtime without a launcher: start when the whole fleet is reachable")
    ap.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to (repeatable)")
    ap.add_argument("--zenoh-config", help="Zenoh JSON5 config file (deploy/zenoh/)")
    ap.add_argument("--out", help="output directory (default: the fleet file's)")
    ap.add_argument("--step-timeout", type=float, default=30.0, help="lockstep: seconds to wait for a peer's step")
    if role == "agent":
        ap.add_argument("--state-dir", help="persist this robot's private patches here (atomic, checksummed) and "
                                            "restore them at start: a restarted agent recovers its map")
        ap.add_argument("--rejoin", action="store_true",
                        help="join a running mission (after a restart): wait only for the peers given by --peers")
        ap.add_argument("--peers", default=None, help="--rejoin: comma-separated ids of the live nodes")
        ap.add_argument("--resume-pose", default=None, metavar="X,Y,Z,YAW",
                        help="--rejoin: where the body is (where the killed process left it)")
    ap.add_argument("--log-level", default="INFO")
    return ap


def node_main(role: str, argv: list[str] | None) -> int:
    from fleetscan.deploy.fleet import load_fleet, mission_config
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config
    from fleetscan.sims.mission import MissionWorld

    args = build_parser(role).parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format=f"%(levelname)s {role}[%(process)d] %(name)s: %(message)s")
    _die_with_parent()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    # several fleet processes share the cores: numba's parallel workers only spin against each other
    import numba

    from fleetscan.sims.mission import FLEET_PROCESS_NUMBA_THREADS, resolve_numba_threads
    numba.set_num_threads(resolve_numba_threads(FLEET_PROCESS_NUMBA_THREADS))
    fleet = load_fleet(args.fleet)
    node_id = args.id if role == "agent" else 0
    spec = fleet.node(node_id)
    cfg, scene = mission_config(fleet)
    world = MissionWorld(cfg, scene)
    if role == "agent" and world.centralized != (fleet.basestation is not None):
        raise ConfigError("fleet file and mission disagree on the base station")
    from fleetscan.sims.faults import parse_fault_spec, with_seed

    plan = with_seed(parse_fault_spec(fleet.faults), cfg.seed) if fleet.faults else None
    if role == "agent":
        resume = None
        if getattr(args, "resume_pose", None):
            try:
                resume = tuple(float(v) for v in args.resume_pose.split(","))
            except ValueError:
                resume = ()
            if len(resume) != 4:
                raise ConfigError(f"--resume-pose {args.resume_pose!r}: expected X,Y,Z,YAW")
        node = RobotNode(world, node_id, spec.start, state_dir=args.state_dir, resume_pose=resume)
    else:
        node = BaseNode(world)
    for r in fleet.robots:  # every node must use the same start poses (peers' positions matter to planning)
        if r.start is not None:
            world.starts[r.node_id] = tuple(r.start)
    out_dir = args.out or fleet.out
    os.makedirs(out_dir, exist_ok=True)
    from fleetscan.deploy.launcher import zenoh_fault_overrides

    zconf = make_config(args.zenoh_config or spec.zenoh_config,
                        listen=args.listen if args.listen is not None else spec.listen,
                        connect=args.connect if args.connect is not None else spec.connect,
                        overrides=zenoh_fault_overrides(plan))
    clock = args.clock or fleet.clock
    rate = args.rate or fleet.rate
    t_wall = time.perf_counter()
    tr = ZenohTransport(node_id, world.mission_key, world.node_ids, zconf, patch_lookup=node.patch_lookup)
    try:
        shell = NodeShell(node, tr, world, clock=clock, rate=rate, step_timeout_s=args.step_timeout, faults=plan)
        if getattr(args, "rejoin", False):
            shell.rejoin = True
            want = {int(v) for v in (args.peers or "").split(",") if v.strip()} - {node_id}
            shell.lost = set(shell.peers) - want  # the others are dead (or stopped): not waited for
            shell.wait_fleet(timeout_s=300.0, peers=want)
        else:
            shell.wait_fleet(timeout_s=300.0)
        log.info("node %d (%s) up: fleet %s reachable, clock %s", node_id, role, world.node_ids, clock)
        if clock == "lockstep":
            reason = shell.run_lockstep()
        else:
            reason = shell.run_realtime(authority=not args.no_authority)
        report = node.write_outputs(out_dir)
        report.update({"node": node_id, "role": role, "pid": os.getpid(), "reason": reason,
                       "sim_time_s": shell.now_s, "steps": shell.step, "wall_time_s": time.perf_counter() - t_wall,
                       "sync_wait_s": shell.sync_wait_s, "step_timeouts": shell.timeouts,
                       "late_messages": shell.late_messages, "faults": shell.fault_stats(),
                       "dropped_while_stopped": shell.dropped_while_stopped, "resumes": shell.resumes, "steps_run": shell.steps_run,
                       "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                       "transport": tr.stats.to_dict()})
        tmp = os.path.join(out_dir, f"node_{node_id}.json.tmp")
        with open(tmp, "w") as fh:
            json.dump(report, fh, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
        os.replace(tmp, os.path.join(out_dir, f"node_{node_id}.json"))
        # the authority waits for this before it stops listening
        tr.put_control(kx.clock_done(world.mission_key, node_id), {"node": node_id, "step": -1, "phase": 1,
                                                                   "counts": {}, "status": {"exited": True}})
        tr.wait_queries(2.0)
    finally:
        tr.close()
    return 0


def agent_main(argv: list[str] | None = None) -> int:
    return node_main("agent", argv)


def basestation_main(argv: list[str] | None = None) -> int:
    return node_main("basestation", argv)
