"""The process fleet over real Zenoh on loopback: key expressions, the transport, fleet files, whole missions.

Every session uses a free loopback port and multicast scouting off; waits poll
with a deadline instead of sleeping.  Multi-process missions are marked slow and
run a tiny generated scene with 0.3 m voxels.
"""

from __future__ import annotations

import os
import time

import msgpack
import numpy as np
import pytest

from fleetscan.common import keyexpr as kx
from fleetscan.common.errors import ConfigError
from fleetscan.common.messages import OdometryMsg, PatchIdsMsg, PatchMsg, PatchRequestMsg, encode

MISSION = "test-mission"


# ---------------------------------------------------------------------------- key expressions
def test_keyexpr_roundtrip_and_sanitising():
    assert kx.broadcast(MISSION, 3, "odom") == "fleetscan/test-mission/robot/3/odom"
    assert kx.parse_data_key(kx.broadcast(MISSION, 3, "odom")) == (3, None, "odom")
    assert kx.parse_data_key(kx.unicast(MISSION, 0, 2, "path")) == (0, 2, "path")
    assert kx.parse_patch_key(kx.patch(MISSION, 2, 1, 7)) == (2, 1, 7)
    assert kx.parse_data_key(kx.patch(MISSION, 2, 1, 7)) is None
    assert kx.parse_data_key("fleetscan/m/robot/x/odom") is None
    assert kx.mission_segment("a/b*c$d#e?f") == "a_b_c_d_e_f"
    assert kx.mission_segment("") == "_"
    assert kx.parse_liveliness(kx.liveliness(MISSION, 4, "123-abc")) == (4, "123-abc")
    assert kx.parse_liveliness(kx.liveliness(MISSION, 4)) == (4, "0")
    assert kx.parse_liveliness("fleetscan/m/alive/x/1") is None
    with pytest.raises(ValueError):
        kx.broadcast(MISSION, 1, "bad/kind")


# ---------------------------------------------------------------------------- transport
def _wait_until(pred, timeout_s=10.0, step=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if step is not None:
            step(0.05)
    return pred()


@pytest.fixture
def pair():
    from fleetscan.deploy.launcher import free_port
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    fleet = {1, 2}
    store = {}
    a = ZenohTransport(1, MISSION, fleet, make_config(listen=[ep]), patch_lookup=store.get)
    b = ZenohTransport(2, MISSION, fleet, make_config(connect=[ep]))
    assert _wait_until(lambda: a.alive_peers() == {2} and b.alive_peers() == {1}, step=b.wait_activity)
    # a subscription may reach the other side after the token: probe until a broadcast gets through
    probe = OdometryMsg(1, 0.0, np.zeros(3), 0.0, 0.0, 0.0, -1, 0, True)
    got = []

    def probed():
        a.publish(probe)
        b.wait_activity(0.1)
        got.extend(b.poll())
        return bool(got)
    assert _wait_until(probed)
    # let the probes still in flight land, so that tests start from a quiet link
    probe_key = kx.broadcast(MISSION, 1, "odom")

    def drained():
        # quiet only when every probe sent was received AND a poll after that found nothing queued
        # (under load the last probes are counted on arrival while still waiting in the queue)
        all_in = a.stats.by_key[probe_key].msgs_sent == b.stats.by_key[probe_key].msgs_received
        b.wait_activity(0.05)
        return not b.poll() and all_in
    assert _wait_until(drained)
    yield a, b, store
    b.close()
    a.close()


def test_broadcast_unicast_and_byte_accounting(pair):
    a, b, _ = pair
    odo = OdometryMsg(1, 2.5, np.array([1.0, 2.0, 3.0]), 0.5, 1.0, 3.0, 7, 2, False)
    ids = PatchIdsMsg(1, 2.5, np.array([[1, 0], [1, 1]], np.int64))
    a.publish(odo, tag=(5, 0, 0))
    a.publish(ids, to=2, tag=(5, 1, 0))
    got = []
    assert _wait_until(lambda: (got.extend(b.poll()), len(got) >= 2)[1], step=b.wait_activity)
    assert [g.sender for g in got] == [1, 1]
    by_kind = {type(g.msg).__name__: g for g in got}
    np.testing.assert_array_equal(by_kind["OdometryMsg"].msg.position_W, odo.position_W)
    assert by_kind["OdometryMsg"].tag == (5, 0, 0)
    np.testing.assert_array_equal(by_kind["PatchIdsMsg"].msg.ids, ids.ids)
    # every byte put on a key is accounted on the receiving side of that key
    for key in (kx.broadcast(MISSION, 1, "odom"), kx.unicast(MISSION, 1, 2, "patch_ids")):
        sent = a.stats.by_key[key]
        recv = b.stats.by_key[key]
        assert sent.bytes_sent == recv.bytes_received and sent.msgs_sent == recv.msgs_received
        assert sent.cls == "coordination"
    assert b.stats.rejected == 0


def test_garbage_foreign_and_spoofed_payloads_are_counted_and_dropped(pair):
    a, b, _ = pair
    odo = OdometryMsg(1, 0.0, np.zeros(3), 0.0, 0.0, 0.0, -1, 0, True)
    key = kx.broadcast(MISSION, 1, "odom")
    bad = [b"\x00garbage", msgpack.packb(["fsc", 99, "odom", MISSION, 1, []]),  # unknown version
           encode(odo, "another-mission", 1),  # foreign mission
           encode(OdometryMsg(9, 0.0, np.zeros(3), 0.0, 0.0, 0.0, -1, 0, True), MISSION, 9),  # not in the fleet
           encode(odo, MISSION, 2)]  # sender 2 speaking on robot 1's key
    # routes between two fresh peers take a moment: wait until a good message gets through first
    warm = []
    assert _wait_until(lambda: (a.publish(odo), warm.extend(b.poll()), bool(warm))[2], step=b.wait_activity)
    rejected_before = b.stats.rejected
    for payload in bad:
        a.put_raw(key, payload)
    good = OdometryMsg(1, 42.0, np.zeros(3), 0.0, 0.0, 0.0, -1, 0, True)
    a.publish(good)  # a good one after the garbage still arrives
    got = []
    # (late copies of the fixture's probes may still arrive: only the message stamped 42 s is ours)
    def ours():
        return [r for r in got if r.msg.stamp_s == 42.0]
    assert _wait_until(lambda: (got.extend(b.poll()), b.stats.rejected - rejected_before >= len(bad) and ours())[1],
                       step=b.wait_activity)
    assert b.stats.rejected - rejected_before == len(bad)
    assert len(ours()) == 1 and ours()[0].sender == 1


def test_patch_request_is_answered_by_the_queryable(pair):
    a, b, store = pair
    store[(1, 4)] = b"patch-bytes"
    n = b.publish(PatchRequestMsg(2, 1, 3.0, np.array([[1, 4], [1, 5]], np.int64)), to=1, tag=(3, 1, 0, 1))
    assert n > 0
    assert b.wait_queries(10.0)
    got = [r for r in b.poll() if isinstance(r.msg, PatchMsg)]  # late probes of the fixture are not ours
    assert len(got) == 1
    assert (got[0].sender, got[0].msg.owner_id, got[0].msg.seq, got[0].msg.blob) == (1, 1, 4, b"patch-bytes")
    assert got[0].tag == (3, 1, 0, 1)
    assert b.stats.queries_sent == 2 and b.stats.queries_unanswered == 1 and a.stats.queries_answered == 1


def test_a_restarted_peer_survives_the_late_end_of_its_old_process():
    """Node 2 restarts: its new process's token appears while the old one still lives (SIGKILL'd
    processes are seen gone late under load).  The old token's end must not make node 2 lost."""
    from fleetscan.deploy.launcher import free_port
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = ZenohTransport(1, MISSION, {1, 2}, make_config(listen=[ep]))
    old = ZenohTransport(2, MISSION, {1, 2}, make_config(connect=[ep]))
    new = None
    try:
        assert _wait_until(lambda: 2 in a.alive_peers(), step=a.wait_activity)
        new = ZenohTransport(2, MISSION, {1, 2}, make_config(connect=[ep]))
        assert _wait_until(lambda: len(a._incarnations.get(2, ())) == 2, step=a.wait_activity)
        a.take_peer_events()
        old.close()
        assert _wait_until(lambda: len(a._incarnations.get(2, ())) == 1, step=a.wait_activity)
        assert ("lost", 2) not in a.take_peer_events() and 2 in a.alive_peers()
        new.close()
        assert _wait_until(lambda: 2 not in a.alive_peers(), step=a.wait_activity)
        assert ("lost", 2) in a.take_peer_events()
    finally:
        for t in (a, old, new):
            if t is not None:
                t.close()


def test_liveliness_reports_a_peer_leaving(pair):
    a, b, _ = pair
    b.take_peer_events()
    a.close()
    assert _wait_until(lambda: 1 not in b.alive_peers(), step=b.wait_activity)
    assert ("lost", 1) in b.take_peer_events()


# ---------------------------------------------------------------------------- fleet files
def test_fleet_files_parse_and_bad_ones_are_rejected(tmp_path):
    from fleetscan.deploy.fleet import load_fleet, parse_fleet_dict

    here = os.path.join(os.path.dirname(__file__), "..", "deploy", "fleets")
    for name in sorted(os.listdir(here)):
        ff = load_fleet(os.path.join(here, name))
        assert [r.node_id for r in ff.robots] == list(range(1, len(ff.robots) + 1))
        assert (ff.basestation is not None) == (ff.arch == "centralized")
    good = {"mission": {"scene": "powerplant"}, "robot": [{"id": 1, "start": [0, 0, 1, 0]}]}
    assert parse_fleet_dict(good).robots[0].start == (0.0, 0.0, 1.0, 0.0)
    for bad, match in [({"robot": []}, "mission"),
                       ({"mission": {"scene": "x"}, "robot": [{"id": 2}]}, "1..N"),
                       ({"mission": {"scene": "x"}, "robot": [{"id": 1, "kind": "boat"}]}, "kind"),
                       ({"mission": {"scene": "x"}, "robot": [{"id": 1, "connect": ["nowhere"]}]}, "endpoints"),
                       ({"mission": {"scene": "x", "clock": "sundial"}, "robot": [{"id": 1}]}, "clock")]:
        with pytest.raises(ConfigError, match=match):
            parse_fleet_dict(bad)


# ---------------------------------------------------------------------------- whole missions (processes)
def _cfg(scene, **over):
    from fleetscan.sims.mission_config import build_mission_config

    base = {"tsdf": {"voxel_m": 0.3}, "max_sim_time_s": 900.0, "noise": {"enabled": False},
            "viewpoints": {"merge_eps_m": 0.6}, "fleet": ("uav", "uav")}
    base.update(over)
    return build_mission_config(scene, None, base)


def _zenoh(fleet_scene, out, **kw):
    from fleetscan.deploy.launcher import run_zenoh

    path, scene = fleet_scene
    on_started = kw.pop("on_started", None)
    return run_zenoh(_cfg(scene, **kw), scene, str(out), scene_arg=path, profile_from="cb", progress=False,
                     on_started=on_started)


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie is gone too (reaped by the launcher's Popen.wait already, so this is rare)
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().split()[2] == "Z"


@pytest.mark.slow
def test_centralized_fleet_matches_the_inproc_run(fleet_scene, tmp_path):
    from fleetscan.deploy.run import run_inproc

    path, scene = fleet_scene
    z = _zenoh(fleet_scene, tmp_path / "z", arch="centralized", max_sim_time_s=60.0)
    i = run_inproc(_cfg(scene, arch="centralized", max_sim_time_s=60.0), scene, str(tmp_path / "i"), progress=False)
    # lockstep delivery restores the in-process bus order: the same mission, bit for bit
    assert z["path_length_m"] == i["path_length_m"]
    assert z["data_exchanged_bytes"] == i["data_exchanged_bytes"] > 0
    assert z["coverage_pct"] == i["coverage_pct"]
    # every body stopped as often, and for the same reasons
    assert z["stops"] == i["stops"] and sum(z["stops"]["1"].values()) > 0
    # the launcher audits the bodies' reported poses step by step, as the in-process runner its bodies
    assert z["robot_separation"] == i["robot_separation"]
    assert z["robot_separation"]["min_distance_m"] > 0 and z["robot_separation"]["min_pair"] == [1, 2]
    assert {p["role"] for p in z["processes"]} == {"basestation", "agent", "launcher"}
    assert all(p["exit_code"] == 0 for p in z["processes"] if p["role"] != "launcher")
    assert all(_gone(p["pid"]) for p in z["processes"] if p["role"] != "launcher")
    topics = z["traffic"]["per_topic"]
    assert topics["depth"]["class"] == "coordination" and topics["clock"]["class"] == "sync"
    # every coordination byte sent by robots to the base station was received by it (loopback is lossless)
    assert topics["depth"]["bytes_received"] == topics["depth"]["bytes"]
    for name in ("metrics.json", "mesh.ply", "paths.png"):
        assert (tmp_path / "z" / name).stat().st_size > 0


@pytest.mark.slow
def test_distributed_fleet_shares_every_patch_and_ends_with_equal_maps(fleet_scene, tmp_path):
    from fleetscan.agent.mapping.codec import decode_subvolume

    # a 150 s cap keeps the test short (the in-process distributed mission does not conclude before 900 s
    # on this scene either: it reaches 95 % coverage and goes on replanning)
    m = _zenoh(fleet_scene, tmp_path / "d", arch="distributed", max_sim_time_s=150.0)
    assert m["coverage_pct"] > 50.0
    topics = m["traffic"]["per_topic"]
    assert "depth" not in topics and topics["patch"]["messages"] > 0 and topics["patch_ids"]["messages"] > 0
    ids = m["patch_ids"]
    assert ids["1"] == ids["2"] and len(ids["1"]) > 0
    maps = [decode_subvolume((tmp_path / "d" / "nodes" / f"node_{r}_map.fsv").read_bytes()) for r in (1, 2)]
    # the same patches fused in another order: equal up to float rounding and the codec's quantisation --
    # the node maps are written with the v2 codec, whose weights are 1/64-octave log codes, so two sums
    # that differ by rounding can land one code apart (a relative step of 2**(1/64) - 1 = 1.09 %)
    np.testing.assert_allclose(maps[0].weight, maps[1].weight, rtol=2.0 ** (1.0 / 64.0) - 1.0 + 1e-6, atol=1e-6)
    known = maps[0].weight > 0
    np.testing.assert_allclose(maps[0].tsdf[known], maps[1].tsdf[known], atol=0.02)


@pytest.mark.slow
def test_launcher_goes_on_and_cleans_up_after_a_killed_agent(fleet_scene, tmp_path):
    import signal

    killed = {}

    def kill_robot_2(group):
        p = group.procs[2]
        killed["pid"] = p.pid
        os.kill(p.pid, signal.SIGKILL)

    m = _zenoh(fleet_scene, tmp_path / "k", arch="distributed", max_sim_time_s=40.0, on_started=kill_robot_2)
    procs = {p["node"]: p for p in m["processes"]}
    assert procs[2]["exit_code"] == -signal.SIGKILL
    assert procs[1]["exit_code"] == 0
    assert m["completion_time_s"] == pytest.approx(40.0)
    assert all(_gone(p["pid"]) for p in m["processes"] if p["role"] != "launcher")
