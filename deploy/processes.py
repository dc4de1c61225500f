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


class RobotNode:
    """A robot's runtime as a fleet node."""

    def __init__(self, world, robot_id: int, start_pose=None) -> None:
        from fleetscan.sims.camera import DepthCamera
        from fleetscan.sims.mission import RobotRuntime

        if start_pose is not None:
            world.starts[robot_id] = tuple(start_pose)
        self.node_id = robot_id
        self.role = "agent"
        self.world = world
        camera = DepthCamera(world.scene.render_mesh, world.cfg.camera, world.cfg.noise)
        self.rt = RobotRuntime(world, robot_id, camera, world.robot_core(robot_id))
        self.start_W = self.rt.body.position_W.copy()
        self.plan_stage_s: dict[str, list[float]] = {}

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
        return {"finished": core.finished_reason is not None and not self.rt.body.busy,
                "reason": core.finished_reason, "path_m": float(self.rt.body.odometer_m),
                "frames": int(self.rt.frame_seq), "n_ises": n_ises, "replans": int(core.stats.replans),
                "done": bool(self.rt.finished)}

    def write_outputs(self, out_dir: str) -> dict:
        from fleetscan.agent.mapping.codec import encode_subvolume

        core = self.rt.core
        rep = {"trajectory": np.asarray(self.rt.trajectory).tolist(), "start_W": self.start_W.tolist(),
               "odometer_m": float(self.rt.body.odometer_m), "core_stats": vars(core.stats),
               "plan_stage_s": self.plan_stage_s}
        if core.patches is not None:
            pm = core.patches
            # what the robot shares with its teammates (before its last, never-sent patch is closed)
            rep["patch_ids"] = [list(p) for p in pm.known_ids()]
            with open(os.path.join(out_dir, f"node_{self.node_id}_map.fsv"), "wb") as fh:
                fh.write(encode_subvolume(pm.fused.as_subvolume()))
            pm.close_current()
            pdir = os.path.join(out_dir, f"node_{self.node_id}_patches")
            os.makedirs(pdir, exist_ok=True)
            for (owner, seq), patch in sorted(pm.private.items()):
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
                 step_timeout_s: float = 30.0, stall_timeout_s: float = 900.0) -> None:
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
        self.timeouts = 0
        self.sync_wait_s = 0.0
        self.now_s = 0.0
        self.step = 0
        self.stop_reason = None
        self._seq = 0
        self._counts: dict = defaultdict(int)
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
                if node in self.lost:
                    self.lost.discard(node)
                    self.peer_events.append(("joined", node))
                self.known_alive.add(node)
            else:
                self.lost.add(node)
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

        for msg, to in self.node.take_outbox():
            if isinstance(msg, PatchRequestMsg) and to is not None:
                self.tr.publish(msg, to, tag=(step, phase, seq, LOCAL_REPLY))
            else:
                self.tr.publish(msg, to, tag=(step, phase, seq))
                for r in ([to] if to is not None else self.peers):
                    counts[str(r)] += 1
            seq += 1
        return dict(counts)

    def _report(self, step: int, phase: int, counts: dict, status: dict | None = None) -> None:
        obj = {"node": self.me, "step": step, "phase": phase, "counts": counts}
        if status is not None:
            obj["status"] = status
        self.tr.put_control(kx.clock_done(self.m, self.me), obj)

    # ------------------------------------------------------------------ delivery
    def _live_peers(self) -> set[int]:
        return (self.tr.alive_peers() & self.peers) - self.lost

    def _slot_complete(self, step: int, phase: int) -> bool:
        for p in self._live_peers():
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
        for step, phase in slots:
            keys = sorted(k for k in self.buffer if k[0] == step and k[1] == phase)
            for key in keys:
                for _, msg in sorted(self.buffer.pop(key), key=lambda e: e[0]):
                    self.node.deliver(key[2], msg, now_s)
        # anything older (a late message after a timeout) is delivered now rather than lost
        for key in sorted(k for k in self.buffer if (k[0], k[1]) < slots[0]):
            self.late_messages += len(self.buffer[key])
            for _, msg in sorted(self.buffer.pop(key), key=lambda e: e[0]):
                self.node.deliver(key[2], msg, now_s)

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

    def wait_fleet(self, timeout_s: float) -> None:
        """Wait until every node of the fleet is alive, announcing readiness to the clock authority."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._absorb()
            if self.peers <= self.tr.alive_peers():
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"node {self.me}: peers {sorted(self.peers - self.tr.alive_peers())} "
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
        while not self.commands:
            self._report(0, PHASE_END, {}, {"ready": True})
            self._absorb()
            if not self.commands:
                self.tr.wait_activity(0.2)
        while True:
            cmd = self._next_command()
            if cmd.get("stop"):
                self.stop_reason = cmd.get("reason")
                if self.step >= 1:
                    # what the peers sent in the last step still arrives, so that the final maps agree
                    self._wait_slots([(self.step, PHASE_END)])
                    self._deliver_slots([(self.step, PHASE_END)], self.now_s)
                return self.stop_reason or "stopped"
            if "step" not in cmd:
                continue
            t = int(cmd["step"])
            now = float(cmd["now"])
            self.step, self.now_s = t, now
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
            self._report(t, PHASE_END, counts, self.node.status() if t % steps_per_tick == 0 else None)

    # ------------------------------------------------------------------ realtime
    def run_realtime(self, start_timeout_s: float = 60.0, authority: bool = True) -> str:
        cfg = self.world.cfg
        dt = cfg.dt_s
        steps_per_tick = max(1, int(round(cfg.tick_period_s / dt)))
        self.node.begin()
        if authority:
            while not any(c.get("start") for c in self.commands):
                self._report(0, PHASE_END, {}, {"ready": True})
                self._absorb()
                self.tr.wait_activity(0.2)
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

    from fleetscan.sims.mission import MISSION_NUMBA_THREADS
    numba.set_num_threads(min(MISSION_NUMBA_THREADS, numba.config.NUMBA_NUM_THREADS))
    fleet = load_fleet(args.fleet)
    node_id = args.id if role == "agent" else 0
    spec = fleet.node(node_id)
    cfg, scene = mission_config(fleet)
    world = MissionWorld(cfg, scene)
    if role == "agent" and world.centralized != (fleet.basestation is not None):
        raise ConfigError("fleet file and mission disagree on the base station")
    node = RobotNode(world, node_id, spec.start) if role == "agent" else BaseNode(world)
    for r in fleet.robots:  # every node must use the same start poses (peers' positions matter to planning)
        if r.start is not None:
            world.starts[r.node_id] = tuple(r.start)
    out_dir = args.out or fleet.out
    os.makedirs(out_dir, exist_ok=True)
    zconf = make_config(args.zenoh_config or spec.zenoh_config,
                        listen=args.listen if args.listen is not None else spec.listen,
                        connect=args.connect if args.connect is not None else spec.connect)
    clock = args.clock or fleet.clock
    rate = args.rate or fleet.rate
    t_wall = time.perf_counter()
    tr = ZenohTransport(node_id, world.mission_key, world.node_ids, zconf, patch_lookup=node.patch_lookup)
    try:
        shell = NodeShell(node, tr, world, clock=clock, rate=rate, step_timeout_s=args.step_timeout)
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
                       "late_messages": shell.late_messages,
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
