"""Fault injection: the distributed patch protocol under loss, duplication, reordering, partitions and crashes.

The protocol exercise drives real :class:`RobotCore` instances (distributed
architecture) over the :class:`FaultyBus`; each robot maps synthetic patches
(analytic depth of a plane, one frame per patch on a tiny grid).  The planner
is a test double that always reports nothing left to scan, so the robots stay
put and only the mapping protocol (patch broadcast, id lists, requests with
retry) runs.  After the links heal every robot must hold every patch (equal
id sets, byte-identical blobs, equal fused maps) within a bound derived from
the protocol's periods.
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetscan.agent.core import AgentConfig, RobotCore
from fleetscan.agent.events import DepthFrameCaptured, MessageReceived, PeerJoined, PeerLost, Publish, Ticked
from fleetscan.agent.mapping.codec import decode_subvolume
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import TsdfMap
from fleetscan.common.config import RobotConfig, TsdfConfig
from fleetscan.common.errors import ConfigError, DecodeError
from fleetscan.common.geometry import CameraIntrinsics, camera_pose
from fleetscan.common.messages import OdometryMsg, PatchMsg
from fleetscan.deploy.persist import PatchStore, pack_record, unpack_record
from fleetscan.sims.faults import FaultPlan, FaultyBus, Partition, make_bus, parse_fault_spec
from fleetscan.sims.inproc import InprocBus

INTR = CameraIntrinsics(32, 24, 16.0)
MAX_RANGE_M = 8.0
DT_S = 0.5
STEPS_PER_TICK = 2
SPEC = GridSpec.covering((2.0, -1.5, -1.5), (5.0, 1.5, 1.5), 0.25)
TCFG = TsdfConfig(voxel_m=0.25)
PROTO = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def plane_depth(T_W_C: np.ndarray, x_plane_m: float) -> np.ndarray:
    """z-depth of the plane x = x_plane_m seen from camera pose T_W_C; +inf where missed."""
    rays_W = INTR.pixel_rays_C().reshape(-1, 3) @ T_W_C[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (x_plane_m - T_W_C[0, 3]) / rays_W[:, 0]
    s[~(s > 0) | (s > MAX_RANGE_M)] = np.inf
    return s.reshape(INTR.height_px, INTR.width_px).astype(np.float32)


def synthetic_frame(robot_id: int, k: int) -> DepthFrameCaptured:
    """A frame that differs per robot and per index (camera position and the plane's distance)."""
    y = -0.6 + 0.4 * robot_id + 0.05 * k
    T = camera_pose((2.2 + 0.1 * (k % 3), y, -0.2 + 0.1 * (k % 4)), math.radians(5.0 * ((robot_id + k) % 5 - 2)), 0.0)
    return DepthFrameCaptured(k, plane_depth(T, 4.0 + 0.1 * ((robot_id * 7 + k) % 5)), T, INTR, MAX_RANGE_M)


class IdlePlanner:
    """Test double for dist-TSGA: nothing is ever left to scan, so robots stay put and only mapping runs."""

    def replan(self, est, states, **kwargs):
        return SimpleNamespace(finished=True, reason="nothing to scan", paths={}, stats={})

    def is_free_fn(self, robot_id, start_W=None):
        return None   # no clearance grid: no side step (MissionPlanner before its first replan)

    def planning_map(self, est):
        return est  # plans on the map's own lattice


class ProtocolWorld:
    """N distributed robot cores on a faulty in-memory bus, stepped like the mission loop."""

    def __init__(self, n: int, plan: FaultPlan, store_root: str | None = None) -> None:
        self.fleet = {i: RobotConfig() for i in range(1, n + 1)}
        self.acfg = {i: AgentConfig(robot_id=i, arch="distributed", id_list_period_s=5.0, request_timeout_s=4.0)
                     for i in self.fleet}
        self.cores = {i: self._new_core(i, PatchMap(i, TsdfMap(SPEC, TCFG), frames_per_patch=1)) for i in self.fleet}
        self.bus = FaultyBus("fault-test", list(self.fleet), plan)
        self.stores = {i: PatchStore(store_root, i, fsync=False) for i in self.fleet} if store_root else {}
        self.step = 0
        self.frames = {i: 0 for i in self.fleet}
        self.delivered_patches: list = []
        self.dead: set[int] = set()

    def _new_core(self, i: int, pm: PatchMap) -> RobotCore:
        return RobotCore(self.acfg[i], self.fleet, planner=IdlePlanner(), patch_map=pm)

    @property
    def now_s(self) -> float:
        return self.step * DT_S

    def _run(self, i: int, event) -> None:
        cmds = self.cores[i].handle(event, self.now_s)
        self.cores[i].validate_state()
        if i in self.stores:
            self.stores[i].persist_new(self.cores[i].patches)  # before the sends, like the mission shell
        for c in cmds:
            if isinstance(c, Publish):
                self.bus.send(i, c.msg, c.to)

    def advance(self, frames_for=()) -> None:
        """One step: frames (one patch each) for the robots in ``frames_for``, delivery, ticks."""
        self.step += 1
        self.bus.set_time(self.now_s)
        for i in frames_for:
            if i not in self.dead:
                self.frames[i] += 1
                self._run(i, synthetic_frame(i, self.frames[i]))
        for r, s, msg in self.bus.drain():
            if r in self.dead:
                continue
            if isinstance(msg, PatchMsg):
                self.delivered_patches.append((s, msg))
            self._run(r, MessageReceived(s, msg))
        if self.step % STEPS_PER_TICK == 0:
            for i in self.cores:
                if i not in self.dead:
                    self._run(i, Ticked())

    def live(self) -> list[int]:
        return [i for i in self.cores if i not in self.dead]

    def all_ids(self) -> set:
        return set().union(*(set(self.cores[i].patches.private) for i in self.live()))

    def converged(self) -> bool:
        want = self.all_ids()
        return all(set(self.cores[i].patches.known_ids()) == want for i in self.live())

    def run_until_converged(self, max_steps: int) -> int | None:
        for n in range(max_steps + 1):
            if self.converged():
                return n
            self.advance()
        return None

    def kill(self, i: int) -> None:
        self.dead.add(i)
        self.bus.down.add(i)
        for j in self.live():
            self._run(j, PeerLost(i))

    def restart(self, i: int):
        pm = PatchMap(i, TsdfMap(SPEC, TCFG), frames_per_patch=1)
        report = self.stores[i].restore_into(pm) if i in self.stores else None
        self.cores[i] = self._new_core(i, pm)
        self.dead.discard(i)
        self.bus.down.discard(i)
        for j in self.live():
            if j != i:
                self._run(j, PeerJoined(i))
        return report


def convergence_bound_steps(plan: FaultPlan) -> int:
    """Worst case after healing: an id list period (to learn what is missing), a request timeout
    (a request lost just before healing is retried only then), two ticks of phase, the slowest
    in-flight delivery, and the request / reply round trip."""
    acfg = AgentConfig(robot_id=1, arch="distributed", id_list_period_s=5.0, request_timeout_s=4.0)
    t_s = acfg.id_list_period_s + acfg.request_timeout_s + 2 * STEPS_PER_TICK * DT_S
    return math.ceil(t_s / DT_S) + 2 * (plan.delay_steps + plan.jitter_steps + 1) + 2


def assert_same_maps(world: ProtocolWorld) -> None:
    live = world.live()
    ref = world.cores[live[0]].patches
    for i in live[1:]:
        pm = world.cores[i].patches
        assert pm.known_ids() == ref.known_ids()
        for pid in ref.known_ids():
            assert pm.get(pid).blob == ref.get(pid).blob  # byte-identical copies of each patch
        # fused in different orders: the same map up to float32 rounding of the weighted means
        np.testing.assert_array_equal(pm.fused.weight > 0, ref.fused.weight > 0)
        np.testing.assert_allclose(pm.fused.weight, ref.fused.weight, rtol=1e-6)
        np.testing.assert_allclose(pm.fused.tsdf, ref.fused.tsdf, atol=1e-5)


faulty_links = st.builds(
    FaultPlan, loss=st.floats(0.0, 0.6), duplicate=st.floats(0.0, 0.4), reorder=st.floats(0.0, 1.0),
    delay_steps=st.integers(0, 2), jitter_steps=st.integers(0, 3), seed=st.integers(0, 2 ** 31 - 1))


# ---------------------------------------------------------------------------- convergence properties
@PROTO
@given(plan=faulty_links, n=st.integers(2, 3), schedule_seed=st.integers(0, 1000))
def test_converges_after_links_recover(plan, n, schedule_seed):
    world = ProtocolWorld(n, plan)
    rng = np.random.default_rng(schedule_seed)
    for _ in range(24):  # 12 s of faulty links, patches closed at random steps
        world.advance([i for i in world.cores if rng.random() < 0.25])
    for i in world.cores:  # every robot has at least one patch to share
        if not world.cores[i].patches.private:
            world.advance([i])
    world.bus.plan = FaultPlan(seed=plan.seed)  # links heal; what is in flight still arrives late
    bound = convergence_bound_steps(plan)
    steps = world.run_until_converged(bound)
    assert steps is not None, f"not converged within {bound} steps after healing ({plan.spelling()})"
    assert_same_maps(world)
    for core in world.cores.values():
        assert core.stats.messages_dropped == 0  # faults never produce a message the core rejects


@PROTO
@given(plan=faulty_links, shuffle_seed=st.integers(0, 1000))
def test_duplicate_late_and_reordered_delivery_is_idempotent(plan, shuffle_seed):
    world = ProtocolWorld(3, plan)
    for k in range(12):
        world.advance([1 + k % 3])
    world.bus.plan = FaultPlan(seed=plan.seed)
    assert world.run_until_converged(convergence_bound_steps(plan)) is not None
    snapshot = {i: (c.patches.known_ids(), c.patches.fused.weight.copy(), c.patches.fused.tsdf.copy())
                for i, c in world.cores.items()}
    dups_before = {i: c.patches.stats.duplicates_ignored for i, c in world.cores.items()}
    # replay every patch ever delivered, to every robot (also their own), in a random order, late
    replay = list(world.delivered_patches)
    np.random.default_rng(shuffle_seed).shuffle(replay)
    for sender, msg in replay:
        for i in world.cores:
            if i != sender:
                world._run(i, MessageReceived(sender, msg))
    for i, c in world.cores.items():
        ids, w, t = snapshot[i]
        assert c.patches.known_ids() == ids
        np.testing.assert_array_equal(c.patches.fused.weight, w)
        np.testing.assert_array_equal(c.patches.fused.tsdf, t)
        assert c.patches.stats.duplicates_ignored >= dups_before[i] + sum(1 for s, _ in replay if s != i)


@settings(max_examples=15, deadline=None)
@given(order_seed=st.integers(0, 10_000), n=st.integers(2, 6))
def test_fusion_is_order_independent(order_seed, n):
    pm = PatchMap(1, TsdfMap(SPEC, TCFG), frames_per_patch=1)
    subs = [decode_subvolume(pm.integrate(*_frame_args(synthetic_frame(1 + k % 3, k))).blob) for k in range(n)]
    a, b = TsdfMap(SPEC, TCFG), TsdfMap(SPEC, TCFG)
    for s in subs:
        a.fuse(s)
    for j in np.random.default_rng(order_seed).permutation(n):
        b.fuse(subs[j])
    np.testing.assert_array_equal(a.weight > 0, b.weight > 0)
    np.testing.assert_allclose(a.weight, b.weight, rtol=1e-6)
    np.testing.assert_allclose(a.tsdf, b.tsdf, atol=1e-5)
    if n == 2:
        np.testing.assert_array_equal(a.weight, b.weight)  # two summands commute exactly


def _frame_args(ev: DepthFrameCaptured):
    return ev.depth_m, ev.intrinsics, ev.T_W_C, ev.max_range_m


def test_partition_then_rejoin_converges():
    plan = FaultPlan(partitions=(Partition(2, None, 2.0, 12.0),), seed=3)
    world = ProtocolWorld(3, plan)
    missing_at_rejoin = None
    for k in range(30):  # 15 s: robot 2 is cut off from 2 s to 12 s, everybody keeps mapping
        world.advance([1 + k % 3])
        if world.now_s == 11.5:
            cut_off = set(world.cores[2].patches.known_ids())
            missing_at_rejoin = (world.all_ids() - cut_off, set(world.cores[2].patches.private)
                                 - set(world.cores[1].patches.known_ids()))
    # while cut off, robot 2 missed the others' new patches and they missed its own
    assert missing_at_rejoin[0] and missing_at_rejoin[1]
    assert world.bus.faults.partitioned_by_kind["patch"] > 0
    steps = world.run_until_converged(convergence_bound_steps(plan))
    assert steps is not None
    assert_same_maps(world)


def test_kill_and_restart_loses_no_patch(tmp_path):
    world = ProtocolWorld(3, FaultPlan(loss=0.2, seed=11), store_root=str(tmp_path))
    for k in range(18):
        world.advance([1 + k % 3])
    before = set(world.cores[2].patches.private)
    assert len(before) >= 5
    world.kill(2)
    for k in range(10):  # the others go on without it
        world.advance([1, 3])
    # the peers that received robot 2's patches still hold them (the lossy links are healed at restart)
    world.bus.plan = FaultPlan(seed=11)
    # a torn / bit-rotted file is skipped and counted, never fatal: that patch comes back from a peer
    victim = world.stores[2].path_of(sorted(before)[1])
    data = bytearray(open(victim, "rb").read())
    data[len(data) // 2] ^= 0xFF
    open(victim, "wb").write(bytes(data))
    report = world.restart(2)
    assert report.corrupt == 1 and report.restored == len(before) - 1
    assert set(world.cores[2].patches.private) == before - {sorted(before)[1]}
    # new patches of the restarted robot never reuse an id
    world.advance([2])
    new = set(world.cores[2].patches.private) - before
    assert len(new) == 1 and min(p[1] for p in new) > max(p[1] for p in before)
    steps = world.run_until_converged(convergence_bound_steps(world.bus.plan))
    assert steps is not None
    for i in world.cores:
        assert before <= set(world.cores[i].patches.known_ids()), f"robot {i} lost a patch of robot 2"
    assert_same_maps(world)
    # the patch whose file was corrupt came back from a peer as a private patch of its owner
    assert sorted(before)[1] in world.cores[2].patches.private


# ---------------------------------------------------------------------------- the bus and the plan
def test_fault_spec_round_trip_and_errors():
    text = ("--loss 0.3 --loss patch=0.5 --loss 1/2=0.2 --delay 1 --jitter 2 --duplicate 0.1 --reorder 0.2 "
            "--partition 2:60-180 --partition 1/3:10-inf --kill 3@120 --restart 3@200 --fault-seed 4")
    plan = parse_fault_spec(text)
    assert parse_fault_spec(plan.spelling()) == plan
    assert plan.drop_probability(1, 3, "odom") == pytest.approx(0.3)
    assert plan.drop_probability(2, 1, "patch") == pytest.approx(1 - 0.5 * 0.8)
    assert plan.partitioned(2, 1, 60.0) and not plan.partitioned(2, 1, 180.0) and plan.partitioned(3, 1, 1e9)
    assert plan.process_events() == [(120.0, "kill", 3), (200.0, "restart", 3)]
    assert plan.to_dict()["spelling"] == plan.spelling()
    assert not parse_fault_spec("").active and parse_fault_spec("--loss 0.1").active
    for bad in ["--loss 1.5", "--loss nan", "--loss bogus=0.1", "--loss 2/2=0.1", "--loss 0.1 --loss 0.2",
                "--partition 2:60", "--partition 2:90-60", "--partition 2/2:1-5", "--kill 3@x", "--restart 0@5",
                "--freeze 2@5", "--freeze 2@9-5", "--freeze 2@1-5 --freeze 2@4-6", "--kill 2@3 --freeze 2@1-5",
                "--restart 3@10", "--kill 3@10 --restart 3@5", "--delay -1", "--jitter 1.5", "--bogus 1"]:
        with pytest.raises(ConfigError):
            parse_fault_spec(bad)
    with pytest.raises(ConfigError, match="robots"):
        parse_fault_spec("--kill 5@10 --restart 5@20").validate_for([1, 2, 5], [1, 2])
    with pytest.raises(ConfigError, match="base station"):
        parse_fault_spec("--kill 0@10").validate_for([1, 2], [1, 2])  # distributed: there is no node 0
    freeze = parse_fault_spec("--freeze 2@5-8 --kill 0@9 --fault-seed 1")
    assert parse_fault_spec(freeze.spelling()) == freeze and freeze.to_dict()["freezes"] == ["2@5-8"]
    assert freeze.process_events() == [(5.0, "freeze", 2), (8.0, "thaw", 2), (9.0, "kill", 0)]
    with pytest.raises(ConfigError, match="nodes"):
        parse_fault_spec("--partition 4:1-2").validate_for([0, 1, 2], [1, 2])


def _odom(i: int, t: float) -> OdometryMsg:
    return OdometryMsg(i, t, np.zeros(3), 0.0, 0.0, 0.0, -1, 0, True)


def _traffic(bus, steps: int = 40) -> list:
    log = []
    for k in range(steps):
        bus.set_time(k * DT_S)
        for i in (1, 2, 3):
            bus.send(i, _odom(i, k * DT_S))
        log.append([(r, s, m.stamp_s) for r, s, m in bus.drain()])
    return log


def test_faulty_bus_is_deterministic_and_empty_plan_is_the_plain_bus():
    plan = FaultPlan(loss=0.3, duplicate=0.2, reorder=0.5, jitter_steps=2, seed=5)
    a, b = _traffic(FaultyBus("m", [1, 2, 3], plan)), _traffic(FaultyBus("m", [1, 2, 3], plan))
    assert a == b
    c = _traffic(FaultyBus("m", [1, 2, 3], FaultPlan(loss=0.3, duplicate=0.2, reorder=0.5, jitter_steps=2, seed=6)))
    assert a != c
    assert type(make_bus("m", [1, 2], FaultPlan(), 0)) is InprocBus
    assert _traffic(FaultyBus("m", [1, 2, 3], FaultPlan(seed=0))) == _traffic(InprocBus("m", [1, 2, 3]))


def test_faulty_bus_statistics_match_the_plan():
    plan = FaultPlan(loss=0.25, duplicate=0.1, seed=9)
    bus = FaultyBus("m", [1, 2, 3], plan)
    n_sent = 0
    for k in range(400):
        bus.set_time(k * DT_S)
        for i in (1, 2, 3):
            bus.send(i, _odom(i, 0.0))
            n_sent += 2
        bus.drain()
    dropped = bus.faults.dropped_by_kind["odom"]
    # binomial(2400, 0.25): mean 600, sd 21; a 5-sigma band
    assert abs(dropped - 0.25 * n_sent) < 5 * math.sqrt(n_sent * 0.25 * 0.75)
    assert abs(bus.faults.duplicated - 0.1 * (n_sent - dropped)) < 5 * math.sqrt(n_sent * 0.1 * 0.9)


def test_per_stream_rng_isolates_links():
    """Traffic on one link does not change another link's fault schedule."""
    plan = FaultPlan(loss=0.5, seed=2)

    def received_by_3(extra_on_1_2: bool) -> list:
        bus = FaultyBus("m", [1, 2, 3], plan)
        got = []
        for k in range(60):
            bus.set_time(k * DT_S)
            bus.send(1, _odom(1, k * DT_S), to=3)
            if extra_on_1_2:
                bus.send(1, _odom(1, k * DT_S), to=2)
            got += [m.stamp_s for r, s, m in bus.drain() if r == 3]
        return got

    assert received_by_3(False) == received_by_3(True)


# ---------------------------------------------------------------------------- persistence
def test_patch_store_round_trip_and_corruption(tmp_path):
    pm = PatchMap(4, TsdfMap(SPEC, TCFG), frames_per_patch=1)
    for k in range(4):
        pm.integrate(*_frame_args(synthetic_frame(4, k)))
    store = PatchStore(str(tmp_path), 4)
    assert store.persist_new(pm) == 4 and store.persist_new(pm) == 0
    ids = sorted(pm.private)
    # a torn write left a temp file: ignored; a truncated and a misnamed file: skipped and counted
    open(os.path.join(store.dir, "4_99.fsp.tmp"), "wb").write(b"partial")
    raw = open(store.path_of(ids[0]), "rb").read()
    open(store.path_of(ids[0]), "wb").write(raw[:-7])
    os.replace(store.path_of(ids[1]), store.path_of((4, 50)))
    fresh = PatchMap(4, TsdfMap(SPEC, TCFG), frames_per_patch=1)
    rep = PatchStore(str(tmp_path), 4).restore_into(fresh)
    assert rep.corrupt == 2 and rep.restored == 2
    assert sorted(fresh.private) == ids[2:] and not fresh.public
    for pid in ids[2:]:
        assert fresh.private[pid].blob == pm.private[pid].blob
    with pytest.raises(DecodeError, match="checksum"):
        bad = bytearray(pack_record(4, 0, b"abc"))
        bad[-6] ^= 1
        unpack_record(bytes(bad))
    with pytest.raises(DecodeError, match="short"):
        unpack_record(b"FSPS")


# ---------------------------------------------------------------------------- in-process missions
def _mission_config(scene, **over):
    from fleetscan.sims.mission_config import build_mission_config

    base = {"tsdf": {"voxel_m": 0.4}, "max_sim_time_s": 900.0, "noise": {"enabled": False},
            "viewpoints": {"merge_eps_m": 0.8}, "arch": "distributed", "fleet": ("uav", "uav")}
    base.update(over)
    return build_mission_config(scene, None, base)


def test_mission_kill_and_restart_recovers_persisted_patches(small_scene, tmp_path):
    from fleetscan.sims.mission import InprocMission

    cfg = _mission_config(small_scene, max_sim_time_s=40.0)
    mission = InprocMission(cfg, small_scene, faults=parse_fault_spec("--kill 2@20 --restart 2@35"),
                            state_dir=str(tmp_path))
    held = {}
    orig = mission._process_fault

    budget_at_kill = {}

    def spy(what, rid, now):
        if what == "kill":
            held["own"] = set(mission.robots[rid - 1].core.patches.private)
            body = mission.robots[rid - 1].body
            budget_at_kill.update(s=sum(body.time_budget_s.values()), stops=dict(body.stops))
        orig(what, rid, now)

    mission._process_fault = spy
    res = mission.run()
    # the restarted robot's time budget and stops include its first body's (killed at 20 s)
    assert budget_at_kill["s"] > 0 and sum(res.time_budget_s[2].values()) > budget_at_kill["s"]
    assert all(res.stops[2][k] >= v for k, v in budget_at_kill["stops"].items())
    assert sum(res.time_budget_s[2].values()) == pytest.approx(
        budget_at_kill["s"] + sum(mission.robots[1].body.time_budget_s.values()))
    events = res.faults["events"]
    assert [e["event"] for e in events] == ["kill", "restart"]
    assert held["own"] and events[1]["patches_restored"] == len(held["own"])
    robot2 = mission.robots[1].core.patches
    assert held["own"] <= set(robot2.private)
    assert held["own"] <= set(mission.robots[0].core.patches.known_ids())  # the peer kept them too
    assert res.faults["plan"]["kills"] == ["2@20"] and res.faults["persisted_patches"]["2"] > 0


@pytest.mark.slow
def test_mission_with_30pct_loss_keeps_coverage(small_scene, tmp_path):
    from fleetscan.deploy.run import run_inproc

    cfg = _mission_config(small_scene)
    clean = run_inproc(cfg, small_scene, str(tmp_path / "clean"), progress=False)
    lossy = run_inproc(cfg, small_scene, str(tmp_path / "lossy"), progress=False, faults=parse_fault_spec("--loss 0.3"))
    assert clean["finished"] and lossy["finished"], lossy["termination_reason"]
    assert lossy["bus"]["dropped_by_fault"] > 0 and lossy["faults"]["plan"]["loss"] == 0.3
    # the issue's target: within 5 coverage points of the loss-free run
    assert lossy["coverage_pct"] >= clean["coverage_pct"] - 5.0


def test_link_faults_decide_alike_at_the_sender_and_at_the_receiver():
    """FaultyBus (decisions at the send) and a receiver-side LinkFaults fed the same stream agree."""
    from fleetscan.sims.faults import LinkFaults

    plan = FaultPlan(loss=0.3, duplicate=0.2, reorder=0.5, jitter_steps=2, partitions=(Partition(3, None, 5.0, 8.0),),
                     seed=13)
    bus = FaultyBus("m", [1, 2, 3], plan)
    receivers = {r: LinkFaults(plan) for r in (1, 2, 3)}
    pending = {r: [] for r in (1, 2, 3)}
    for k in range(40):
        now = k * DT_S
        bus.set_time(now)
        for i in (1, 2, 3):
            bus.send(i, _odom(i, now))
            for r in (1, 2, 3):
                if r != i:
                    for c, (delay, moved) in enumerate(receivers[r].on_send(i, r, "odom", now)):
                        pending[r].append((k + 1 + delay, (k, i), c, i, now, moved))
        got_bus = bus.drain()
        for r in (1, 2, 3):
            due = sorted((e for e in pending[r] if e[0] <= k + 1), key=lambda e: e[:3])
            pending[r] = [e for e in pending[r] if e[0] > k + 1]
            mine = [(e[3], e[4]) for e in receivers[r].reorder(r, due, [e[5] for e in due])
                    if not receivers[r].cut_in_flight(e[3], r, "odom", now)]
            assert mine == [(s, m.stamp_s) for rr, s, m in got_bus if rr == r]
    total = sum(lf.stats.to_dict()["dropped"] + lf.stats.to_dict()["partitioned"] for lf in receivers.values())
    assert total == bus.faults.to_dict()["dropped"] + bus.faults.to_dict()["partitioned"] > 0


def test_mission_freeze_stops_the_robot_and_it_goes_on_after(small_scene):
    from fleetscan.sims.mission import InprocMission

    cfg = _mission_config(small_scene, max_sim_time_s=40.0)
    mission = InprocMission(cfg, small_scene, faults=parse_fault_spec("--freeze 2@10-25"))
    seen = {}

    def progress(now, info):
        rt = mission.robots[1]
        seen[now] = (float(rt.body.odometer_m), rt.frame_seq, rt.core.stats.messages_in)
    mission.progress = progress
    res = mission.run()
    assert [e["event"] for e in res.faults["events"]] == ["freeze", "thaw"]
    frozen = [seen[t] for t in sorted(seen) if 10.0 <= t < 25.0]
    assert len(frozen) == 15 and len(set(frozen)) == 1  # no motion, no frame, no message while stopped
    assert seen[40.0][0] > seen[24.0][0] and seen[40.0][1] > seen[24.0][1]  # and it goes on after
    assert res.faults["bus"]["down_dropped"] > 0  # what was sent to it meanwhile was lost
    # robot 1 never saw it leave: a stopped process keeps its liveliness
    assert res.core_stats[1]["peers_lost"] == 0


def test_centralized_robots_fall_back_to_distributed_when_the_base_station_dies(small_scene, tmp_path):
    from fleetscan.deploy.run import run_inproc

    with pytest.raises(ConfigError, match="base_fallback"):
        AgentConfig(robot_id=1, base_fallback_timeout_s=2.0)
    cfg = _mission_config(small_scene, arch="centralized", max_sim_time_s=70.0, base_fallback_timeout_s=12.0)
    m = run_inproc(cfg, small_scene, str(tmp_path), progress=False, faults=parse_fault_spec("--kill 0@15"))
    fb = m["fallbacks"]
    assert [f["robot"] for f in fb] == [1, 2]
    # the last message of the base station came at most a step before its death; freeze after 5 s, fall back after 12
    for f in fb:
        assert 15.0 + 12.0 - 1.0 <= f["t_s"] <= 15.0 + 12.0 + 1.0
    stats = m["core_stats"]
    assert all(stats[str(r)]["freezes"] == 1 and stats[str(r)]["fallbacks"] == 1 for r in (1, 2))
    # after the switch they plan for themselves and exchange patches over the bus
    assert m["bus"]["per_topic"]["patch"]["messages"] > 0 and m["bus"]["per_topic"]["patch_ids"]["messages"] > 0
    assert all(stats[str(r)]["replans"] > 0 for r in (1, 2))
    # the final map is what the robots that fell back hold (the base station's died with it)
    assert m["coverage_pct"] > 20.0
    never = _mission_config(small_scene, arch="centralized", max_sim_time_s=40.0,
                            base_fallback_timeout_s=math.inf)
    m2 = run_inproc(never, small_scene, str(tmp_path / "never"), progress=False,
                    faults=parse_fault_spec("--kill 0@15"))
    assert m2["fallbacks"] == [] and m2["coverage_pct"] == 0.0  # the paper's behaviour: frozen, map lost


class RecordingPlanner(IdlePlanner):
    """Test double: records who dist-TSGA is asked to plan for and which viewpoints are taken."""

    def __init__(self) -> None:
        self.calls: list = []
        self.committed: list[dict] = []

    def replan(self, est, states, **kwargs):
        self.calls.append((sorted(states), set(kwargs.get("excluded_keys", ()))))
        self.committed.append(dict(kwargs.get("committed") or {}))
        return SimpleNamespace(finished=False, reason=None, paths={}, stats={})


@pytest.mark.parametrize("with_busy", [False, True])
def test_a_lost_peer_releases_its_viewpoints_and_leaves_the_team(with_busy):
    """Teammates 2 and 3 are busy on paths; robot 1 is idle and replans.  By default the busy
    teammates whose paths it holds go to dist-TSGA as committed to them (where the path ends, what
    is left of it; one whose path it does not hold is left out, like the rest of an idle-only team);
    with ``dist_plan_with_busy_teammates`` they are in the team at their positions.  Either way their
    viewpoints are taken, and a lost peer's are released."""
    from fleetscan.agent.events import OdometryMeasured
    from fleetscan.common.messages import PathMsg

    fleet = {1: RobotConfig(), 2: RobotConfig(), 3: RobotConfig(), 4: RobotConfig()}
    planner = RecordingPlanner()
    core = RobotCore(AgentConfig(robot_id=1, arch="distributed", dist_plan_with_busy_teammates=with_busy), fleet,
                     planner=planner, patch_map=PatchMap(1, TsdfMap(SPEC, TCFG)))
    core.handle(OdometryMeasured(np.array([2.5, 0.0, 0.0]), 0.0, 0.0, 0.0, 0, True), 0.0)
    for peer, keys in ((2, [5, 7]), (3, [9])):
        busy = OdometryMsg(peer, 0.0, np.array([2.5, 0.5 * peer, 0.0]), 0.0, 1.0, 0.0, 1, 0, False)
        core.handle(MessageReceived(peer, busy), 0.0)
        wps = np.array([[2.5, 0.5 * peer, 0.0]] + [[2.5 + i, 0.5 * peer, 0.0] for i in range(1, len(keys))])
        core.handle(MessageReceived(peer, PathMsg(peer, 1, 0.0, wps, np.array(keys, np.int64), np.zeros(len(keys)),
                                                  np.arange(len(keys), dtype=float) + 10.0)), 0.0)
    # robot 4 is busy on a path we never received
    core.handle(MessageReceived(4, OdometryMsg(4, 0.0, np.array([5.0, 0.0, 0.0]), 0.0, 1.0, 0.0, 1, 0, False)), 0.0)
    core.handle(Ticked(), 10.0)
    # the team replan gives robot 1 nothing (this planner never does), so it then plans alone
    assert planner.calls[-2:] == [([1, 2, 3, 4] if with_busy else [1, 2, 3], {5, 7, 9}), ([1], {5, 7, 9})]
    if with_busy:
        assert planner.committed[-2] == {}
    else:
        assert sorted(planner.committed[-2]) == [2, 3]
        end_W, left_m = planner.committed[-2][2]
        np.testing.assert_allclose(end_W, [3.5, 1.0, 0.0])
        assert left_m == pytest.approx(1.0)
    core.handle(PeerLost(2), 11.0)
    core.handle(PeerLost(4), 11.0)
    core.handle(Ticked(), 20.0)
    # robot 2's viewpoints are free again and it is not given any work: the others cover its share
    assert planner.calls[-2:] == [([1, 3], {9}), ([1], {9})]
    assert sorted(planner.committed[-2]) == ([] if with_busy else [3])
    assert core.stats.peers_lost == 2
    # robot 3 becomes idle: now it is in the team whatever the setting; the plan gives robot 1
    # nothing while its only teammate is idle too, so it plans alone
    idle = OdometryMsg(3, 21.0, np.array([2.5, 1.5, 0.0]), 0.0, 1.0, 0.0, 1, 0, True)
    core.handle(MessageReceived(3, idle), 21.0)
    n = len(planner.calls)
    core.handle(Ticked(), 30.0)
    assert [c[0] for c in planner.calls[n:]] == [[1, 3], [1]]
