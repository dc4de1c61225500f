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
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import resource
import signal
import socket
import subprocess
import sys
import time

import numpy as np

from fleetscan.common import keyexpr as kx
from fleetscan.common.config import as_dict
from fleetscan.common.errors import FleetscanError

log = logging.getLogger("fleetscan.launcher")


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
    """The children of one launch; terminated by PID on every exit path."""

    def __init__(self) -> None:
        self.procs: dict[int, subprocess.Popen] = {}
        self.roles: dict[int, str] = {}
        self.peak_mb: dict[int, float] = {}
        self._closed = False
        atexit.register(self.terminate)

    def spawn(self, node_id: int, role: str, cmd: list[str], log_path: str) -> subprocess.Popen:
        fh = open(log_path, "wb")
        env = dict(os.environ)
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True, env=env)
        fh.close()
        self.procs[node_id] = p
        self.roles[node_id] = role
        return p

    def sample_memory(self) -> None:
        for nid, p in self.procs.items():
            if p.poll() is None:
                mb = _vm_hwm_mb(p.pid)
                if mb is not None:
                    self.peak_mb[nid] = max(self.peak_mb.get(nid, 0.0), mb)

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
        live = [p for p in self.procs.values() if p.poll() is None]
        for p in live:
            try:
                os.killpg(p.pid, signal.SIGTERM)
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
                    starts: dict | None = None):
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
                   out=os.path.join(out_dir, "nodes"), overrides=overrides,
                   robots=tuple(nodes[i] for i in ids if i > 0), basestation=nodes.get(0))
    return ff, launcher_ep


class ClockAuthority:
    """Drives the lockstep clock (or starts a realtime run) and decides when the mission ends."""

    def __init__(self, transport, world, group: ProcessGroup, progress=None, step_stall_s: float = 900.0) -> None:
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
            st = obj.get("status")
            if st:
                if st.get("exited"):
                    self.exited.add(node)
                elif not st.get("ready"):
                    self.status[node] = st
        for kind, node in self.tr.take_peer_events():
            if kind == "lost":
                self.dead.add(node)
        for nid in self.group.crashed():
            if nid not in self.dead:
                log.error("%s %d exited with code %s; going on without it", self.group.roles[nid], nid,
                          self.group.procs[nid].returncode)
                self.dead.add(nid)
        if 0 in self.dead and self.world.centralized:
            raise FleetError("the base station died: a centralized fleet cannot go on")

    def _live(self) -> list[int]:
        return [n for n in self.world.node_ids if n not in self.dead]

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

    def _verdict(self, now_s: float) -> str | None:
        if self.world.centralized:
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
            t0 = time.perf_counter()
            self.tr.put_control(kx.clock(self.m), {"step": step, "now": now})
            self._wait(lambda: all((n, step, 1) in self.reports for n in self._live()), f"step {step}",
                       self.step_stall_s)
            self.step_wall_s.append(time.perf_counter() - t0)
            for key in [k for k in self.reports if k[1] is not None and 0 < k[1] < step - 1]:
                del self.reports[key]
            if step % steps_per_tick == 0:
                if self.progress is not None:
                    self.progress(now, self._info(now))
                reason = self._verdict(now)
                if reason is not None:
                    return True, reason, now
        return False, "time cap reached", now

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


def _traffic_summary(node_reports: dict) -> dict:
    """Fleet-wide accounting from every process's transport stats (a broadcast counted once, as sent)."""
    per_topic: dict = {}
    by_class_sent: dict = {}
    by_class_recv: dict = {}
    rejected = 0
    for rep in node_reports.values():
        tr = rep.get("transport", {})
        rejected += tr.get("rejected", 0)
        for key, st in tr.get("by_key", {}).items():
            parsed = kx.parse_data_key(key.split("#")[0])
            patch_key = kx.parse_patch_key(key.split("#")[0])
            if key.endswith("#query"):
                kind = "patch_req"
            elif patch_key is not None:
                kind = "patch"
            elif parsed is not None:
                kind = parsed[2]
            else:
                kind = "clock" if "/clock" in key else "monitor"
            row = per_topic.setdefault(kind, {"class": st["cls"], "bytes": 0, "messages": 0, "bytes_received": 0})
            row["bytes"] += st["bytes_sent"]
            row["messages"] += st["msgs_sent"]
            row["bytes_received"] += st["bytes_received"]
            by_class_sent[st["cls"]] = by_class_sent.get(st["cls"], 0) + st["bytes_sent"]
            by_class_recv[st["cls"]] = by_class_recv.get(st["cls"], 0) + st["bytes_received"]
    return {"per_topic": dict(sorted(per_topic.items())), "sent_bytes_by_class": by_class_sent,
            "received_bytes_by_class": by_class_recv, "rejected": rejected}


def _final_map(world, nodes_dir: str, node_ids):
    from fleetscan.agent.mapping.codec import decode_subvolume

    final = world.new_map()
    if world.centralized:
        with open(os.path.join(nodes_dir, "node_0_map.fsv"), "rb") as fh:
            final.fuse(decode_subvolume(fh.read()))
        return final
    for rid in node_ids:
        pdir = os.path.join(nodes_dir, f"node_{rid}_patches")
        if not os.path.isdir(pdir):
            continue
        for name in sorted(os.listdir(pdir), key=lambda s: tuple(int(v) for v in s[:-4].split("_"))):
            with open(os.path.join(pdir, name), "rb") as fh:
                final.fuse(decode_subvolume(fh.read()))
    return final


def run_zenoh(cfg, scene, out_dir: str, *, scene_arg: str | None = None, profile_from: str | None = None,
              clock: str = "lockstep", rate: float = 1.0, progress: bool = True, step_timeout_s: float = 30.0,
              ready_timeout_s: float = 300.0, on_started=None) -> dict:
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
    """
    from fleetscan.deploy.fleet import write_fleet_json
    from fleetscan.deploy.run import _stage_summary, evaluate_outputs, progress_bar, write_metrics
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config
    from fleetscan.sims.mission import MissionWorld

    os.makedirs(out_dir, exist_ok=True)
    nodes_dir = os.path.join(out_dir, "nodes")
    os.makedirs(nodes_dir, exist_ok=True)
    for name in os.listdir(nodes_dir):  # a previous run's reports must not be mistaken for this one's
        if name.startswith("node_") and name.endswith((".json", ".fsv")):
            os.remove(os.path.join(nodes_dir, name))
    world = MissionWorld(cfg, scene)
    fleet, launcher_ep = make_fleet_file(cfg, scene_arg or scene.name, profile_from, out_dir, clock, rate)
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
    t_wall = time.perf_counter()
    try:
        tr = ZenohTransport(None, world.mission_key, world.node_ids, make_config(listen=[launcher_ep]))
        authority = ClockAuthority(tr, world, group, progress=on_progress)
        py = sys.executable
        for nid in fleet.node_ids:
            role = "basestation" if nid == 0 else "agent"
            cmd = [py, "-m", "fleetscan.deploy.cli", role, "--fleet", fleet_path, "--out", nodes_dir,
                   "--clock", clock, "--rate", str(rate), "--step-timeout", str(step_timeout_s)]
            if nid > 0:
                cmd += ["--id", str(nid)]
            group.spawn(nid, role, cmd, os.path.join(nodes_dir, f"node_{nid}.log"))
        log.info("spawned %s (PIDs %s); waiting for them to be ready", [group.roles[n] for n in fleet.node_ids],
                 [group.procs[n].pid for n in fleet.node_ids])
        authority.wait_ready(ready_timeout_s)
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
    trajectories = {n: np.asarray(reports[n]["trajectory"]) for n in robots if n in reports}
    starts = {n: np.asarray(reports[n]["start_W"]) for n in robots if n in reports}
    final_map = _final_map(world, nodes_dir, [n for n in robots if n in reports])

    ev, eval_s = evaluate_outputs(cfg, scene, final_map, trajectories, starts, out_dir)

    traffic = _traffic_summary(reports)
    coord = traffic["sent_bytes_by_class"].get("coordination", 0)
    stage_s: dict = {}
    for rep in reports.values():
        for k, v in rep.get("plan_stage_s", {}).items():
            stage_s.setdefault(k, []).extend(v)
    path_len = {n: float(reports[n]["odometer_m"]) for n in robots if n in reports}
    n_replans = (reports.get(0, {}).get("core_stats", {}).get("replans", 0) if world.centralized
                 else sum(reports[n]["core_stats"]["replans"] for n in robots if n in reports))
    procs = [{"node": n, "role": group.roles[n], "pid": group.procs[n].pid, "exit_code": group.procs[n].returncode,
              "peak_rss_mb": reports.get(n, {}).get("peak_rss_mb", group.peak_mb.get(n)),
              "wall_time_s": reports.get(n, {}).get("wall_time_s"),
              "sync_wait_s": reports.get(n, {}).get("sync_wait_s"),
              "step_timeouts": reports.get(n, {}).get("step_timeouts"),
              "rejected_payloads": reports.get(n, {}).get("transport", {}).get("rejected")} for n in fleet.node_ids]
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
        "peak_rss_mb": max((p["peak_rss_mb"] or 0.0) for p in procs),
        "data_exchanged_bytes": int(coord),
        "bandwidth_mbps": (8e-6 * coord / sim_t) if sim_t and sim_t > 0 else None,
        "traffic": traffic, "processes": procs,
        "bus": {"data_exchanged_bytes": int(coord),
                "per_topic": {k: {"bytes": v["bytes"], "messages": v["messages"]}
                              for k, v in traffic["per_topic"].items() if v["class"] == "coordination"}},
        "core_stats": {str(k): r.get("core_stats") for k, r in reports.items()},
        "patch_ids": {str(n): reports[n].get("patch_ids") for n in robots if n in reports and "patch_ids" in reports[n]},
        "evaluation": ev, "config": as_dict(cfg),
    }
    write_metrics(out_dir, metrics)
    return metrics
