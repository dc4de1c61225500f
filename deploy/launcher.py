"""``fleetscan run --transport zenoh``: the fleet as OS processes on this machine, over loopback.

The launcher is the clock authority.  It writes a fleet file (one free
loopback port per process, every process connected to the launcher and to
the processes started before it), spawns the base station (centralized) and
N agent processes, drives the lockstep clock (or starts and watches a
realtime run), stops the mission when no ISE is left or the time cap is
reached, gathers each process's final map and report, evaluates the mission
exactly like the in-process runner and writes ``metrics.json``, ``mesh.ply``
and ``paths.png``.

No process is left behind: children run in their own process groups and are
terminated (then killed) by PID on any exit path — normal end, exception,
Ctrl-C, SIGTERM (signal handlers and ``atexit``) — and each child also asks
the kernel for SIGTERM should the launcher die (``PR_SET_PDEATHSIG``).  A
child that crashes mid-mission is reported; the mission goes on without it
(its liveliness token vanishes and the others stop waiting for it), except
for the base station, without which a centralized fleet cannot go on.

Process faults of the fault plan (``--kill R@T``, ``--restart R@T``,
``--freeze N@T1-T2``, sims/faults.py) are executed here on the real
processes, at the start of the first lockstep step with ``now >= T``:
SIGKILL (then wait until the process is gone and its liveliness token
vanished), a respawn of the agent with ``--rejoin`` (it restores its
persisted patches from ``--state-dir``, waits for the live nodes and takes
part from the announced step on, where the killed body stopped), SIGSTOP
(confirmed stopped before the step is issued) and SIGCONT.  Each clock
command announces ``lost`` / ``joined`` / ``frozen`` / ``resumed`` nodes
(deploy/processes.py); the step barrier waits for live, non-frozen nodes only.
A scripted kill of the base station does not end a centralized mission: its
robots freeze and then fall back to distributed operation.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from fleetscan.common import keyexpr as kx
from fleetscan.common.config import as_dict
from fleetscan.common.errors import FleetscanError
from fleetscan.deploy.processes import PHASE_END
from fleetscan.sims.bodies import summed_counts

log = logging.getLogger("fleetscan.launcher")


#: the body counters a robot process reports with each end-of-step pose and in its final report
BODY_COUNT_KEYS = ("time_budget_s", "stops")


class FleetError(FleetscanError):
    """The fleet could not run (a process failed to start, the base station died, ...)."""


def free_port() -> int:
    """A TCP port free on loopback right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _vm_hwm_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class ProcessGroup:
    """The children of one launch; terminated by PID on every exit path.

    Fleet nodes (:meth:`spawn`, by node id) are what the clock authority watches:
    :meth:`crashed`, :meth:`running` and :meth:`wait_all` see only them.  Helper
    processes that are not fleet nodes (the MCAP recorder) are spawned with
    :meth:`spawn_aux` under a name: they are terminated like the nodes on every
    exit path, but never counted in the step barrier or the crash detection.
    """

    def __init__(self) -> None:
        self.procs: dict[int, subprocess.Popen] = {}
        #: processes replaced by a restart: (node, role, Popen)
        self.retired: list[tuple[int, str, subprocess.Popen]] = []
        self.roles: dict[int, str] = {}
        self.peak_mb: dict[int, float] = {}
        #: helper processes by name, and their peak memory
        self.aux: dict[str, subprocess.Popen] = {}
        self.aux_peak_mb: dict[str, float] = {}
        self._closed = False
        atexit.register(self.terminate)

    @staticmethod
    def _popen(cmd: list[str], log_path: str) -> subprocess.Popen:
        fh = open(log_path, "wb")
        env = dict(os.environ)
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        try:
            return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True, env=env)
        finally:
            fh.close()

    def spawn(self, node_id: int, role: str, cmd: list[str], log_path: str) -> subprocess.Popen:
        if self._closed:
            raise FleetError("the process group has been terminated")
        p = self._popen(cmd, log_path)
        if node_id in self.procs:
            self.retired.append((node_id, self.roles[node_id], self.procs[node_id]))
        self.procs[node_id] = p
        self.roles[node_id] = role
        return p

    def spawn_aux(self, name: str, cmd: list[str], log_path: str) -> subprocess.Popen:
        """Start a helper process (not a fleet node) that is terminated with the group."""
        if self._closed:
            raise FleetError("the process group has been terminated")
        if name in self.aux and self.aux[name].poll() is None:
            raise FleetError(f"helper process {name!r} is already running")
        p = self.aux[name] = self._popen(cmd, log_path)
        return p

    def wait_aux(self, name: str, timeout_s: float) -> int | None:
        """Wait for helper ``name`` to exit; its exit code, or None if it is still running after ``timeout_s``."""
        try:
            return self.aux[name].wait(timeout=max(0.01, timeout_s))
        except subprocess.TimeoutExpired:
            return None

    def sample_memory(self) -> None:
        for nid, p in self.procs.items():
            if p.poll() is None:
                mb = _vm_hwm_mb(p.pid)
                if mb is not None:
                    self.peak_mb[nid] = max(self.peak_mb.get(nid, 0.0), mb)
        for name, p in self.aux.items():
            if p.poll() is None:
                mb = _vm_hwm_mb(p.pid)
                if mb is not None:
                    self.aux_peak_mb[name] = max(self.aux_peak_mb.get(name, 0.0), mb)

    def crashed(self) -> list[int]:
        return [nid for nid, p in self.procs.items() if p.poll() not in (None, 0)]

    def running(self) -> list[int]:
        return [nid for nid, p in self.procs.items() if p.poll() is None]

    def wait_all(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        for p in self.procs.values():
            left = deadline - time.monotonic()
            try:
                p.wait(timeout=max(0.01, left))
            except subprocess.TimeoutExpired:
                return False
        return True

    def terminate(self, grace_s: float = 5.0) -> None:
        """SIGTERM every live child's process group, then SIGKILL what is left after ``grace_s``."""
        if self._closed:
            return
        self._closed = True
        live = [p for p in list(self.procs.values()) + [r[2] for r in self.retired] + list(self.aux.values())
                if p.poll() is None]
        for p in live:
            try:
                os.killpg(p.pid, signal.SIGTERM)
                os.killpg(p.pid, signal.SIGCONT)  # a stopped (frozen) process acts on SIGTERM only once continued
            except (ProcessLookupError, PermissionError):
                pass
        deadline = time.monotonic() + grace_s
        for p in live:
            try:
                p.wait(timeout=max(0.01, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
                p.wait()


def make_fleet_file(cfg, scene_arg: str, profile_from: str | None, out_dir: str, clock: str, rate: float,
                    starts: dict | None = None, faults: str = ""):
    """A loopback fleet file for ``cfg`` with a free port per process; returns (FleetFile, launcher endpoint)."""
    from fleetscan.deploy.fleet import FleetFile, NodeSpec

    centralized = cfg.arch in ("single", "centralized")
    launcher_ep = f"tcp/127.0.0.1:{free_port()}"
    ids = ([0] if centralized else []) + list(range(1, len(cfg.fleet) + 1))
    eps = {i: f"tcp/127.0.0.1:{free_port()}" for i in ids}
    nodes = {}
    for k, i in enumerate(ids):
        connect = (launcher_ep,) + tuple(eps[j] for j in ids[:k])
        kind = cfg.fleet[i - 1] if i > 0 else "uav"
        start = tuple(starts[i]) if starts and i in starts else None
        nodes[i] = NodeSpec(i, kind, start, (eps[i],), connect)
    overrides = as_dict(cfg)
    for k in ("scene", "fleet", "arch", "seed"):
        overrides.pop(k, None)
    ff = FleetFile(scene=scene_arg, arch=cfg.arch, seed=cfg.seed, profile_from=profile_from, clock=clock, rate=rate,
                   out=os.path.join(out_dir, "nodes"), overrides=overrides, faults=faults,
                   robots=tuple(nodes[i] for i in ids if i > 0), basestation=nodes.get(0))
    return ff, launcher_ep


class ClockAuthority:
    """Drives the lockstep clock (or starts a realtime run) and decides when the mission ends."""

    def __init__(self, transport, world, group: ProcessGroup, progress=None, step_stall_s: float = 900.0,
                 plan=None, respawn=None, rejoin_timeout_s: float = 300.0, state_dir: str | None = None) -> None:
        from fleetscan.sims.faults import ReconvergenceMeter

        self.tr = transport
        self.world = world
        self.group = group
        self.progress = progress
        self.step_stall_s = step_stall_s
        self.m = world.mission_key
        self.reports: dict = {}  # (node, step, phase) -> report
        self.status: dict[int, dict] = {}
        self.dead: set[int] = set()
        self.step_wall_s: list[float] = []
        self.exited: set[int] = set()
        self.now_s = 0.0
        #: the fault plan's process events still to execute, and what has been done
        self.plan = plan
        self.events = plan.process_events() if plan is not None else []
        self.respawn = respawn
        self.state_dir = state_dir
        self.rejoin_timeout_s = float(rejoin_timeout_s)
        self.frozen: set[int] = set()
        self.scripted_dead: set[int] = set()
        self.fault_log: list[dict] = []
        #: last [x, y, z, yaw, odometer_m] each robot reported, its track, its body's last time budget and
        #: stops (``{"time_budget_s": {...}, "stops": {...}}``), and what killed processes had done
        self.poses: dict[int, list] = {}
        self.body_counts: dict[int, dict] = {}
        self.tracks: dict[int, list] = {}
        self.retired: dict[int, dict] = {}
        self.ids: dict[int, list] = {}
        self.meter = ReconvergenceMeter(plan) if plan is not None else None
        from fleetscan.sims.evaluation import SeparationMonitor

        #: robot-robot audit from the bodies' reported poses (lockstep only: one pose per robot per step)
        self.separation = SeparationMonitor({rid: rc.collision_radius_m for rid, rc in world.fleet.items()},
                                            world.cfg.dt_s)
        transport.subscribe_control(kx.clock_done_sub(self.m))
        transport.subscribe_control(kx.monitor_sub(self.m))

    def _absorb(self) -> None:
        for key, obj in self.tr.take_control():
            if not isinstance(obj, dict) or "node" not in obj:
                continue
            node = obj["node"]
            if "/monitor/" in key:
                self.status[node] = obj
                continue
            self.reports[(node, obj.get("step"), obj.get("phase"))] = obj
            pose = obj.get("pose")
            if isinstance(pose, list) and len(pose) == 5:
                self.poses[node] = pose
                track = self.tracks.setdefault(node, [])
                if not track or track[-1] != pose[:3]:
                    track.append(pose[:3])
            counts = obj.get("body_counts")
            if isinstance(counts, dict) and all(isinstance(counts.get(k), dict) for k in BODY_COUNT_KEYS):
                self.body_counts[node] = counts
            st = obj.get("status")
            if isinstance(st, dict) and isinstance(st.get("ids"), list):
                self.ids[node] = st["ids"]
            if st:
                if st.get("exited"):
                    self.exited.add(node)
                elif not st.get("ready"):
                    self.status[node] = st
        for kind, node in self.tr.take_peer_events():
            if kind == "lost" and node not in self.frozen:  # a stopped process may miss its lease
                self.dead.add(node)
        for nid in self.group.crashed():
            if nid not in self.dead:
                log.error("%s %d exited with code %s; going on without it", self.group.roles[nid], nid,
                          self.group.procs[nid].returncode)
                self.dead.add(nid)
        if 0 in self.dead and self.world.centralized and 0 not in self.scripted_dead:
            raise FleetError("the base station died: a centralized fleet cannot go on")

    def _live(self) -> list[int]:
        return [n for n in self.world.node_ids if n not in self.dead]

    def _stepping(self) -> list[int]:
        """The nodes the step barrier waits for: alive and not stopped."""
        return [n for n in self._live() if n not in self.frozen]

    # ------------------------------------------------------------------ process faults
    def _process_events(self, step: int, now: float) -> dict:
        """Execute the plan's process faults due at ``now``; returns the clock command's announcements."""
        ann: dict = {"lost": [], "joined": [], "resumed": []}
        while self.events and self.events[0][0] <= now + 1e-9:
            _, what, node = self.events.pop(0)
            getattr(self, f"_{what}")(node, step, now, ann)
        ann["frozen"] = sorted(self.frozen)
        return {k: v for k, v in ann.items() if v}

    def _log(self, what: str, node: int, now: float, **extra) -> None:
        self.fault_log.append({"t_s": now, "event": what, "node": node, **extra})
        log.info("t=%.1f s: %s node %d %s", now, what, node, extra or "")

    def _kill(self, node: int, step: int, now: float, ann: dict) -> None:
        p = self.group.procs.get(node)
        if node in self.dead or p is None:
            self._log("kill", node, now, skipped="already dead")
            return
        self.scripted_dead.add(node)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        self.dead.add(node)
        # its liveliness token must be gone before it may come back (a late "lost" would undo the restart)
        deadline = time.monotonic() + 30.0
        while node in self.tr.alive_peers() and time.monotonic() < deadline:
            self.tr.wait_activity(0.1)
            self._absorb()
        pose = self.poses.get(node)
        ret = self.retired.setdefault(node, {"odometer_m": 0.0, "trajectory": []})
        ret["odometer_m"] += float(pose[4]) if pose else 0.0
        ret["trajectory"] += self.tracks.pop(node, [])
        counts = self.body_counts.pop(node, None) or {}
        for k in BODY_COUNT_KEYS:
            ret[k] = summed_counts(ret.get(k, {}), counts.get(k, {}))
        ann["lost"].append(node)
        extra = {}
        if self.state_dir is not None and node > 0:
            from fleetscan.deploy.persist import PatchStore

            good, bad = PatchStore(self.state_dir, node, fsync=False).load()
            extra["persisted"] = [list(pid) for pid, _ in good]  # what a restart must get back
        self._log("kill", node, now, pid=p.pid, **extra)

    def _restart(self, node: int, step: int, now: float, ann: dict) -> None:
        if node not in self.scripted_dead or self.respawn is None:
            self._log("restart", node, now, skipped="not killed by the plan")
            return
        for key in [k for k in self.reports if k[0] == node]:
            del self.reports[key]
        self.exited.discard(node)
        self.status.pop(node, None)
        peers = [n for n in self._live() if n != node]
        pose = self.poses.get(node)
        t0 = time.perf_counter()
        p = self.respawn(node, peers, None if pose is None else pose[:4])

        def ready() -> bool:
            if p.poll() is not None:
                raise FleetError(f"restarted node {node} exited with code {p.returncode} before it was ready")
            return (node, 0, 1) in self.reports
        self._wait(ready, f"restarted node {node} to be ready", self.rejoin_timeout_s)
        self.dead.discard(node)
        self.scripted_dead.discard(node)
        ann["joined"].append(node)
        self._log("restart", node, now, pid=p.pid, respawn_wall_s=round(time.perf_counter() - t0, 2))

    def _freeze(self, node: int, step: int, now: float, ann: dict) -> None:
        p = self.group.procs.get(node)
        if node in self.dead or p is None or p.poll() is not None:
            self._log("freeze", node, now, skipped="not running")
            return
        os.kill(p.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 10.0
        while _proc_state(p.pid) not in ("T", "t", None) and time.monotonic() < deadline:
            time.sleep(0.005)  # the kernel stops it at its next return to user space: a few ms at most
        self.frozen.add(node)
        self._log("freeze", node, now, pid=p.pid, state=_proc_state(p.pid))

    def _thaw(self, node: int, step: int, now: float, ann: dict) -> None:
        p = self.group.procs.get(node)
        if node not in self.frozen or p is None:
            return
        os.kill(p.pid, signal.SIGCONT)
        self.frozen.discard(node)
        ann["resumed"].append(node)
        self._log("thaw", node, now, pid=p.pid)

    def _wait(self, cond, what: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        last_mem = 0.0
        while True:
            self._absorb()
            if cond():
                return
            if time.monotonic() > deadline:
                raise FleetError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            if not self._live():
                raise FleetError("every process of the fleet died")
            if time.monotonic() - last_mem > 2.0:
                self.group.sample_memory()
                last_mem = time.monotonic()
            self.tr.wait_activity(0.2)

    def wait_ready(self, timeout_s: float) -> None:
        self._wait(lambda: all((n, 0, 1) in self.reports for n in self._live()), "every process to be ready",
                   timeout_s)

    def wait_recorder(self, proc: subprocess.Popen, ready, timeout_s: float, probe_period_s: float = 0.2) -> None:
        """Probe the recorder process until it announces that it hears this authority and every live node.

        Parameters
        ----------
        proc : Popen
            The recorder (``fleetscan record --handshake``).
        ready : threading.Event
            Set by the subscription to ``fleetscan/<m>/recorder/ready``.
        """
        last = [-math.inf]

        def heard() -> bool:
            if ready.is_set():
                return True
            if proc.poll() is not None:
                raise FleetError(f"the recorder exited with code {proc.returncode} before it was ready")
            if time.monotonic() - last[0] >= probe_period_s:
                # a probe also tells which nodes to wait for (a node that died meanwhile is not waited for)
                self.tr.put_control(kx.recorder(self.m, "probe"), {"nodes": self._live()})
                last[0] = time.monotonic()
            return False
        self._wait(heard, "the recorder to hear the fleet", timeout_s)

    def _verdict(self, now_s: float) -> str | None:
        if self.world.centralized and 0 not in self.dead:
            st = self.status.get(0, {})
            return (st.get("reason") or "finished") if st.get("finished") else None
        robots = [n for n in self._live() if n > 0]
        if robots and all(self.status.get(n, {}).get("finished") for n in robots):
            return self.status[min(robots)].get("reason") or "finished"
        return None

    def run_lockstep(self) -> tuple[bool, str, float]:
        cfg = self.world.cfg
        dt = cfg.dt_s
        steps_per_tick = max(1, int(round(cfg.tick_period_s / dt)))
        step, now = 0, 0.0
        while now < cfg.max_sim_time_s - 1e-9:
            step += 1
            now = step * dt
            self.now_s = now
            t0 = time.perf_counter()
            ann = self._process_events(step, now) if self.events or self.frozen else {}
            self.tr.put_control(kx.clock(self.m), {"step": step, "now": now, **ann})
            self._wait(lambda: all((n, step, PHASE_END) in self.reports for n in self._stepping()), f"step {step}",
                       self.step_stall_s)
            self.step_wall_s.append(time.perf_counter() - t0)
            self.separation.observe(self._body_positions(step), now)
            for key in [k for k in self.reports if k[1] is not None and 0 < k[1] < step - 1]:
                del self.reports[key]
            if step % steps_per_tick == 0:
                if self.meter is not None:
                    self.meter.observe(now, {n: self.ids.get(n, []) for n in self._live()
                                             if n > 0 and self.status.get(n, {}).get("arch") == "distributed"})
                if self.progress is not None:
                    self.progress(now, self._info(now))
                reason = self._verdict(now)
                if reason is not None:
                    return True, reason, now
        return False, "time cap reached", now

    def _body_positions(self, step: int) -> dict:
        """Where every robot's body is after ``step``'s motion: the pose of its end-of-step report (the
        body moves only in the step's world phase), or a stopped (frozen) process's last reported pose
        (its body stays where it stopped, as in-process)."""
        positions = {}
        for n in self._live():
            if n <= 0:
                continue
            rep = self.reports.get((n, step, PHASE_END))
            pose = rep.get("pose") if rep is not None else None
            if pose is None and n in self.frozen:
                pose = self.poses.get(n)
            if isinstance(pose, list) and len(pose) == 5:
                positions[n] = pose[:3]
        return positions

    def run_realtime(self, rate: float) -> tuple[bool, str, float]:
        cfg = self.world.cfg
        self.tr.put_control(kx.clock(self.m), {"start": True})
        t0 = time.monotonic()
        while True:
            now = (time.monotonic() - t0) * rate
            self._absorb()
            if self.progress is not None:
                self.progress(min(now, cfg.max_sim_time_s), self._info(now))
            reason = self._verdict(now)
            if reason is not None:
                return True, reason, max(float(s.get("now", 0.0)) for s in self.status.values())
            if now >= cfg.max_sim_time_s or not self.group.running():
                return False, "time cap reached", min(now, cfg.max_sim_time_s)
            self.group.sample_memory()
            self.tr.wait_activity(0.5)

    def stop(self, reason: str, timeout_s: float = 120.0) -> None:
        for node in sorted(self.frozen):  # a process still stopped at the end is continued, so that it can exit
            p = self.group.procs.get(node)
            if p is not None and p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                self._log("thaw", node, self.now_s, pid=p.pid, at_stop=True)
        self.frozen.clear()
        self.tr.put_control(kx.clock(self.m), {"stop": True, "reason": reason})
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.group.running():
            self._absorb_quiet()
            self.tr.wait_activity(0.2)

    def _absorb_quiet(self) -> None:
        try:
            self._absorb()
        except FleetError:
            pass

    def _info(self, now: float) -> dict:
        n_ises = None
        for n in sorted(self.status):
            if self.status[n].get("n_ises") is not None:
                n_ises = self.status[n]["n_ises"]
                break
        return {"t_s": now, "n_ises": n_ises,
                "path_m": float(sum(s.get("path_m", 0.0) for s in self.status.values())),
                "frames": int(sum(s.get("frames", 0) for s in self.status.values()))}


def _proc_state(pid: int) -> str | None:
    """The state letter of /proc/PID/stat (R, S, T, Z, ...) or None if the process is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def _key_sender(key: str) -> int | None:
    """The node that puts on a key (broadcast / unicast data, step reports, status), None for the others."""
    parsed = kx.parse_data_key(key)
    if parsed is not None:
        return parsed[0]
    for after in ("done", "monitor"):
        node = kx.parse_node(key, after)
        if node is not None:
            return node
    return None


def _traffic_summary(node_reports: dict) -> dict:
    """Fleet-wide accounting from every process's transport stats.

    ``bytes`` / ``sent_bytes_by_class`` / ``data_exchanged_bytes`` count a broadcast once, as sent
    (the paper's totals); ``bytes_delivered`` / ``delivered_bytes_by_class`` / ``data_delivered_bytes``
    count what crossed the links, once per receiving node, like the in-process bus's
    ``data_delivered_bytes``: the bytes every node received, less the copies of its own broadcasts
    that Zenoh hands back to its own subscriber (those never left the process).  A patch request is
    delivered to its responder, a reply to its requester.  Link faults are applied by the receiving
    shell after the transport counted a payload, so under ``--loss`` this is what the wire carried,
    where the in-process figure is what the faulty bus let through.
    """
    per_topic: dict = {}
    by_class_sent: dict = {}
    by_class_recv: dict = {}
    by_class_delivered: dict = {}
    rejected = 0
    for nid, rep in node_reports.items():
        tr = rep.get("transport", {})
        rejected += tr.get("rejected", 0)
        for key, st in tr.get("by_key", {}).items():
            base_key = key.split("#")[0]
            parsed = kx.parse_data_key(base_key)
            patch_key = kx.parse_patch_key(base_key)
            if key.endswith("#query"):
                kind = "patch_req"
            elif patch_key is not None:
                kind = "patch"
            elif parsed is not None:
                kind = parsed[2]
            else:
                kind = "clock" if "/clock" in key else "monitor"
            own = not key.endswith("#query") and _key_sender(base_key) == int(nid)
            delivered = 0 if own else st["bytes_received"]
            row = per_topic.setdefault(kind, {"class": st["cls"], "bytes": 0, "messages": 0, "bytes_received": 0,
                                              "bytes_delivered": 0, "messages_delivered": 0})
            row["bytes"] += st["bytes_sent"]
            row["messages"] += st["msgs_sent"]
            row["bytes_received"] += st["bytes_received"]
            row["bytes_delivered"] += delivered
            row["messages_delivered"] += 0 if own else st["msgs_received"]
            by_class_sent[st["cls"]] = by_class_sent.get(st["cls"], 0) + st["bytes_sent"]
            by_class_recv[st["cls"]] = by_class_recv.get(st["cls"], 0) + st["bytes_received"]
            by_class_delivered[st["cls"]] = by_class_delivered.get(st["cls"], 0) + delivered
    return {"per_topic": dict(sorted(per_topic.items())), "sent_bytes_by_class": by_class_sent,
            "received_bytes_by_class": by_class_recv, "delivered_bytes_by_class": by_class_delivered,
            "data_exchanged_bytes": int(by_class_sent.get("coordination", 0)),
            "data_delivered_bytes": int(by_class_delivered.get("coordination", 0)), "rejected": rejected}


def _final_map(world, nodes_dir: str, node_ids):
    """The base station's map; or (distributed, or the base station died) the union by patch id of every
    patch the robots wrote (each writes its private and public patches: a dead robot's survive on its peers)."""
    from fleetscan.agent.mapping.codec import decode_subvolume

    final = world.new_map()
    base_map = os.path.join(nodes_dir, "node_0_map.fsv")
    if world.centralized and os.path.isfile(base_map):
        with open(base_map, "rb") as fh:
            final.fuse(decode_subvolume(fh.read()))
        return final
    files: dict = {}
    for rid in node_ids:
        pdir = os.path.join(nodes_dir, f"node_{rid}_patches")
        if os.path.isdir(pdir):
            for name in os.listdir(pdir):
                files.setdefault(name, os.path.join(pdir, name))
    for name in sorted(files, key=lambda s: tuple(int(v) for v in s[:-4].split("_"))):
        with open(files[name], "rb") as fh:
            final.fuse(decode_subvolume(fh.read()))
    return final


def run_zenoh(cfg, scene, out_dir: str, *, scene_arg: str | None = None, profile_from: str | None = None,
              clock: str = "lockstep", rate: float = 1.0, progress: bool = True, step_timeout_s: float = 30.0,
              ready_timeout_s: float = 300.0, on_started=None, faults=None, state_dir: str | None = None,
              record: str | None = None) -> dict:
    """Run the mission as a process fleet over Zenoh; evaluate and write the outputs; returns the metrics.

    Parameters
    ----------
    cfg : MissionConfig
    scene : Scene
        The launcher's copy (for evaluation); the processes rebuild it from ``scene_arg``.
    scene_arg, profile_from : str
        How every process gets the scene (``get_scene(scene_arg, profile_from=...)``).
    on_started : callable or None
        ``on_started(group)`` once every process is ready (tests use it to kill one).
    faults : FaultPlan or None
        Link faults are applied by every receiving process; kills, restarts and freezes are executed
        here (lockstep clock only).
    state_dir : str or None
        Every agent persists its private patches there (``--state-dir``); default ``OUT/state``
        when the plan restarts a robot.
    record : str or None
        Record the mission to this MCAP file: a recorder process (``fleetscan record --handshake``,
        deploy/recording.py) is spawned with the fleet, the clock starts once it hears the launcher
        and every node, and after the stop the launcher waits until it has finished the file.  It is
        not a fleet node: the step barrier and the crash detection ignore it.  The metrics gain
        ``recording`` (path, messages, bytes from :func:`~fleetscan.deploy.recording.read_summary`).
    """
    from fleetscan.deploy.fleet import write_fleet_json
    from fleetscan.deploy.run import _stage_summary, evaluate_outputs, progress_bar, write_metrics
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config
    from fleetscan.sims.mission import MissionWorld

    os.makedirs(out_dir, exist_ok=True)
    record_path = os.path.abspath(record) if record is not None else None
    if record_path is not None and os.path.exists(record_path):  # a previous run's file must not pass for ours
        os.remove(record_path)
    nodes_dir = os.path.join(out_dir, "nodes")
    os.makedirs(nodes_dir, exist_ok=True)
    for name in os.listdir(nodes_dir):  # a previous run's reports must not be mistaken for this one's
        if name.startswith("node_") and name.endswith((".json", ".fsv")):
            os.remove(os.path.join(nodes_dir, name))
    from fleetscan.sims.faults import with_seed

    world = MissionWorld(cfg, scene)
    plan = with_seed(faults, cfg.seed) if faults is not None and faults.active else None
    if plan is not None:
        plan.validate_for(world.node_ids, world.fleet)
        if clock != "lockstep" and plan.process_events():
            raise FleetError("--kill / --restart / --freeze need the lockstep clock (they happen at simulated times)")
    if state_dir is None and plan is not None and plan.restarts:
        state_dir = os.path.join(out_dir, "state")
    if state_dir is not None:
        state_dir = os.path.abspath(state_dir)
        for rid in world.fleet:  # a fresh mission: a previous run's patches must not be restored
            d = os.path.join(state_dir, f"robot_{rid}")
            if os.path.isdir(d):
                for name in os.listdir(d):
                    if name.endswith((".fsp", ".tmp")):
                        os.remove(os.path.join(d, name))
    fleet, launcher_ep = make_fleet_file(cfg, scene_arg or scene.name, profile_from, out_dir, clock, rate,
                                         faults=plan.spelling() if plan is not None else "")
    fleet_path = os.path.join(out_dir, "fleet.json")
    write_fleet_json(fleet, fleet_path)

    bar, on_progress = progress_bar(cfg.max_sim_time_s) if progress else (None, None)

    group = ProcessGroup()
    old_handlers = {}

    def _on_signal(signum, _frame):
        raise KeyboardInterrupt(f"signal {signum}")

    for sig in (signal.SIGTERM, signal.SIGHUP):
        try:
            old_handlers[sig] = signal.signal(sig, _on_signal)
        except ValueError:  # not the main thread
            pass
    tr = None
    recorder = None
    t_wall = time.perf_counter()
    try:
        tr = ZenohTransport(None, world.mission_key, world.node_ids,
                            make_config(listen=[launcher_ep], overrides=zenoh_fault_overrides(plan)))
        py = sys.executable

        def node_cmd(nid: int) -> list[str]:
            role = "basestation" if nid == 0 else "agent"
            cmd = [py, "-m", "fleetscan.deploy.cli", role, "--fleet", fleet_path, "--out", nodes_dir,
                   "--clock", clock, "--rate", str(rate), "--step-timeout", str(step_timeout_s)]
            if nid > 0:
                cmd += ["--id", str(nid)]
                if state_dir is not None:
                    cmd += ["--state-dir", state_dir]
            return cmd

        restarts = {}

        def respawn(nid: int, peers: list, pose) -> subprocess.Popen:
            restarts[nid] = restarts.get(nid, 0) + 1
            cmd = node_cmd(nid) + ["--rejoin", "--peers", ",".join(str(n) for n in peers)]
            if pose is not None:
                cmd += ["--resume-pose=" + ",".join(repr(float(v)) for v in pose)]  # "=": it may start with "-"
            return group.spawn(nid, "agent", cmd, os.path.join(nodes_dir, f"node_{nid}.restart{restarts[nid]}.log"))

        authority = ClockAuthority(tr, world, group, progress=on_progress, plan=plan, respawn=respawn,
                                   state_dir=state_dir)
        for nid in fleet.node_ids:
            group.spawn(nid, "basestation" if nid == 0 else "agent", node_cmd(nid),
                        os.path.join(nodes_dir, f"node_{nid}.log"))
        log.info("spawned %s (PIDs %s); waiting for them to be ready", [group.roles[n] for n in fleet.node_ids],
                 [group.procs[n].pid for n in fleet.node_ids])
        if record_path is not None:
            from fleetscan.deploy.recording import loopback_endpoint, recorder_command

            recorder_ready = threading.Event()
            # subscribed before the recorder exists, so that its first announcement already reaches us
            tr.subscribe_raw(kx.recorder(world.mission_key, "ready"), lambda *_: recorder_ready.set())
            nodes = list(fleet.robots) + ([fleet.basestation] if fleet.basestation is not None else [])
            connect = sorted({loopback_endpoint(ep) for n in nodes for ep in n.listen}) + [launcher_ep]
            recorder = group.spawn_aux("recorder", recorder_command(fleet_path, record_path, connect=connect,
                                                                    handshake=True, linger_s=RECORDER_LINGER_S),
                                       os.path.join(nodes_dir, "recorder.log"))
            log.info("spawned the recorder (PID %d) writing %s", recorder.pid, record_path)
        authority.wait_ready(ready_timeout_s)
        recorder_wait_s = None
        if recorder is not None:
            t_rec = time.perf_counter()
            authority.wait_recorder(recorder, recorder_ready, ready_timeout_s)
            recorder_wait_s = time.perf_counter() - t_rec
            log.info("the recorder hears the fleet (%.2f s after the nodes were ready)", recorder_wait_s)
        t_run = time.perf_counter()
        if on_started is not None:
            on_started(group)
        if clock == "lockstep":
            finished, reason, sim_t = authority.run_lockstep()
        else:
            finished, reason, sim_t = authority.run_realtime(rate)
        run_wall_s = time.perf_counter() - t_run
        authority.stop(reason)
        group.sample_memory()
        if not group.wait_all(60.0):
            log.error("some processes did not exit after the stop; terminating them")
        if recorder is not None:
            # it ends once every node has left (or RECORDER_LINGER_S after the stop); a SIGTERM from
            # group.terminate below would also make it finish the file
            if group.wait_aux("recorder", RECORDER_LINGER_S + 30.0) is None:
                log.error("the recorder did not exit after the stop; terminating it")
    finally:
        if bar is not None:
            bar.close()
        group.terminate()
        if tr is not None:
            tr.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    wall_s = time.perf_counter() - t_wall

    reports = {}
    for nid in fleet.node_ids:
        path = os.path.join(nodes_dir, f"node_{nid}.json")
        if os.path.isfile(path):
            with open(path) as fh:
                reports[nid] = json.load(fh)
    robots = [n for n in fleet.node_ids if n > 0]
    # a killed process wrote no report: what it had driven is the launcher's record of its poses
    retired = authority.retired
    trajectories = {}
    for n in robots:
        track = list(retired.get(n, {}).get("trajectory", [])) + list(reports.get(n, {}).get("trajectory", []))
        if track:
            trajectories[n] = np.asarray(track, float).reshape(-1, 3)
    starts = {n: np.asarray(reports[n]["start_W"]) for n in robots if n in reports}
    for n in robots:
        if n not in starts and world.starts.get(n) is not None:
            starts[n] = np.asarray(world.starts[n][:3], float)
    final_map = _final_map(world, nodes_dir, [n for n in robots if n in reports])

    ev, eval_s = evaluate_outputs(cfg, scene, final_map, trajectories, starts, out_dir)

    traffic = _traffic_summary(reports)
    coord = traffic["sent_bytes_by_class"].get("coordination", 0)
    stage_s: dict = {}
    for rep in reports.values():
        for k, v in rep.get("plan_stage_s", {}).items():
            stage_s.setdefault(k, []).extend(v)
    path_len = {n: float(reports.get(n, {}).get("odometer_m", 0.0)) + retired.get(n, {}).get("odometer_m", 0.0)
                for n in robots if n in reports or n in retired}
    n_replans = (reports.get(0, {}).get("core_stats", {}).get("replans", 0) if world.centralized
                 else sum(reports[n]["core_stats"]["replans"] for n in robots if n in reports))
    procs = [{"node": n, "role": group.roles[n], "pid": group.procs[n].pid, "exit_code": group.procs[n].returncode,
              "peak_rss_mb": reports.get(n, {}).get("peak_rss_mb", group.peak_mb.get(n)),
              "wall_time_s": reports.get(n, {}).get("wall_time_s"),
              "sync_wait_s": reports.get(n, {}).get("sync_wait_s"),
              "step_timeouts": reports.get(n, {}).get("step_timeouts"),
              "rejected_payloads": reports.get(n, {}).get("transport", {}).get("rejected")} for n in fleet.node_ids]
    procs += [{"node": n, "role": role, "pid": p.pid, "exit_code": p.returncode, "replaced_by_restart": True}
              for n, role, p in group.retired]
    procs += [{"node": None, "role": name, "pid": p.pid, "exit_code": p.returncode,
               "peak_rss_mb": group.aux_peak_mb.get(name)} for name, p in sorted(group.aux.items())]
    procs.append({"node": None, "role": "launcher", "pid": os.getpid(), "exit_code": None,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0})
    steps = authority.step_wall_s
    metrics = {
        "scene": scene.name, "arch": cfg.arch, "planner": cfg.planner.kind, "n_robots": len(cfg.fleet),
        "fleet": list(cfg.fleet), "transport": "zenoh", "clock": clock,
        "finished": finished, "termination_reason": reason, "completion_time_s": sim_t,
        "path_length_m": {"total": float(sum(path_len.values())), "per_robot": {str(k): v for k, v in path_len.items()}},
        "coverage_pct": ev.get("coverage_pct"), "err_mean_cm": ev.get("err_mean_cm"),
        "err_std_cm": ev.get("err_std_cm"), "rmse_cm": ev.get("rmse_cm"), "outlier_pct": ev.get("outlier_pct"),
        "n_replans": n_replans, "planning_wall_s": _stage_summary(stage_s),
        "wall_time_s": run_wall_s, "launch_wall_s": wall_s, "eval_wall_s": eval_s,
        "real_time_factor": (sim_t / run_wall_s) if run_wall_s > 0 else None,
        "step_wall_s": ({"median": float(np.median(steps)), "max": float(np.max(steps)), "n": len(steps)}
                        if steps else None),
        "peak_rss_mb": max((p.get("peak_rss_mb") or 0.0) for p in procs),
        "data_exchanged_bytes": int(coord),
        "data_delivered_bytes": traffic["data_delivered_bytes"],
        "bandwidth_mbps": (8e-6 * coord / sim_t) if sim_t and sim_t > 0 else None,
        "traffic": traffic, "processes": procs,
        "bus": {"data_exchanged_bytes": int(coord), "data_delivered_bytes": traffic["data_delivered_bytes"],
                "per_topic": {k: {"bytes": v["bytes"], "messages": v["messages"]}
                              for k, v in traffic["per_topic"].items() if v["class"] == "coordination"}},
        "core_stats": {str(k): r.get("core_stats") for k, r in reports.items()},
        # the processes' final reports plus what killed processes had counted before their kill (from their
        # last end-of-step report, as their odometers; the in-process runner sums its retired bodies the same way)
        **{k: {str(n): summed_counts(reports.get(n, {}).get(k, {}), retired.get(n, {}).get(k, {}))
               for n in robots if k in reports.get(n, {}) or retired.get(n, {}).get(k)}
           for k in BODY_COUNT_KEYS},
        "patch_ids": {str(n): reports[n].get("patch_ids") for n in robots if n in reports and "patch_ids" in reports[n]},
        "gt_clearance": ev.get("gt_clearance"), "evaluation": ev, "config": as_dict(cfg),
        # lockstep: every robot's pose of every step, as the in-process runner audits its bodies; realtime
        # runs report poses only with their status, too sparse to bound a contact
        "robot_separation": (authority.separation.to_dict() or None) if clock == "lockstep" else None,
    }
    from fleetscan.deploy.run import reconvergence_summary
    from fleetscan.sims.mission import fallback_record

    metrics["fallbacks"] = fallback_record({n: r.get("core_stats") for n, r in reports.items() if n > 0})
    if plan is not None:
        links: dict = {}
        for n, r in sorted(reports.items()):
            if r.get("faults"):
                links[str(n)] = r["faults"]
        record = authority.meter.record()
        metrics["faults"] = {"plan": plan.to_dict(), "events": authority.fault_log, "links_by_receiver": links,
                             "reconvergence": record, "fallbacks": metrics["fallbacks"],
                             "restored": {str(n): r["restored"] for n, r in reports.items() if "restored" in r}}
        metrics["reconvergence_s"] = reconvergence_summary(record)
    if recorder is not None:
        from fleetscan.common.errors import InputDataError
        from fleetscan.deploy.recording import append_mesh_file
        from fleetscan.deploy.run import recording_summary

        try:  # the recorder process has finished its file: the mesh is added by rewriting it
            append_mesh_file(record_path, os.path.join(out_dir, "mesh.ply"), sim_t)
        except InputDataError as exc:
            log.error("the final mesh could not be added to the recording: %s", exc)
        metrics["recording"] = recording_summary(record_path)
        metrics["recording"]["exit_code"] = recorder.returncode
        metrics["recording"]["ready_wait_s"] = recorder_wait_s
    write_metrics(out_dir, metrics)
    return metrics


#: after the stop command, the recorder goes on until every node has left, at most this many seconds
RECORDER_LINGER_S = 30.0


def zenoh_fault_overrides(plan) -> dict:
    """Zenoh settings a fault plan needs: a process stopped by ``--freeze`` sends no keep-alives, so the
    lease must outlast the freeze (else its peers would close its links); SIGKILL still closes the
    sockets at once, so crashes are seen as fast as before."""
    if plan is None or not plan.freezes:
        return {}
    return {"transport/link/tx/lease": "3600000"}
