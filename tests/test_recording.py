"""MCAP mission recordings: in-process record -> replay round trip, a Zenoh recorder on loopback, bad files."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from fleetscan.common import keyexpr as kx
from fleetscan.common.errors import InputDataError
from fleetscan.common.messages import VERSION, OdometryMsg, PatchIdsMsg, PatchMsg, encode
from fleetscan.deploy.recording import (CONTROL_SCHEMA, FAULTS_METADATA, MISSION_METADATA, MissionRecorder,
                                        read_summary, recorder_command, replay_main)

MISSION = "rec-test"


def _wait_until(pred, timeout_s=10.0, step=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if step is not None:
            step()
    return pred()


def test_recorder_writes_channels_schemas_times_and_metadata(tmp_path):
    path = tmp_path / "r.mcap"
    odo = OdometryMsg(1, 2.5, np.array([1.0, 2.0, 3.0]), 0.1, 0.5, 4.0, -1, 0, True)
    ids = PatchIdsMsg(2, 7.0, np.array([[1, 0], [2, 0]], np.int32))
    with MissionRecorder(str(path), MISSION, {1, 2}, config={"seed": 3}, fault_plan={"loss": 0.1}) as rec:
        rec.record(None, kx.broadcast(MISSION, 1, "odom"), encode(odo, MISSION, 1))  # time from stamp_s
        rec.record(9.0, kx.broadcast(MISSION, 2, "patch_ids"), encode(ids, MISSION, 2), 2)
        rec.record(None, kx.clock(MISSION), __import__("msgpack").packb({"step": 20, "now": 10.0}))
    s = read_summary(str(path))
    assert s["messages"] == 3 and s["decode_failures"] == 0
    assert s["kinds"] == {"odom": {"messages": 1, "bytes": len(encode(odo, MISSION, 1))},
                          "patch_ids": {"messages": 1, "bytes": len(encode(ids, MISSION, 2))},
                          "control": {"messages": 1, "bytes": s["kinds"]["control"]["bytes"]}}
    assert s["log_time_s"] == [2.5, 10.0]
    assert s["metadata"][MISSION_METADATA]["mission_key"] == MISSION
    assert json.loads(s["metadata"][MISSION_METADATA]["config"]) == {"seed": 3}
    assert json.loads(s["metadata"][FAULTS_METADATA]["plan"]) == {"loss": 0.1}
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    names = {sc.name for sc in summary.schemas.values()}
    assert names == {"fleetscan.odom", "fleetscan.patch_ids", CONTROL_SCHEMA}
    schema = next(sc for sc in summary.schemas.values() if sc.name == "fleetscan.odom")
    desc = json.loads(schema.data)
    assert desc["kind"] == "odom" and desc["codec_version"] == VERSION and desc["fields"][0]["name"] == "robot_id"
    assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}


def test_a_corrupted_message_is_reported_not_raised(tmp_path, capsys):
    path = tmp_path / "bad.mcap"
    with MissionRecorder(str(path), MISSION, {1}) as rec:
        rec.record(1.0, kx.broadcast(MISSION, 1, "odom"), b"\x93garbage")
    s = read_summary(str(path))
    assert s["decode_failures"] == 1
    assert replay_main([str(path), "--summary"]) == 1
    assert "every message decodes: False" in capsys.readouterr().out
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(InputDataError):
        read_summary(str(tmp_path / "junk.mcap"))
    with pytest.raises(InputDataError):
        read_summary(str(tmp_path / "missing.mcap"))


def test_recorder_command_runs_the_record_subcommand():
    cmd = recorder_command("fleet.json", "out/m.mcap")
    assert cmd[1:] == ["-m", "fleetscan.deploy.cli", "record", "--fleet", "fleet.json", "--out", "out/m.mcap"]


@pytest.mark.slow
def test_inproc_record_replay_round_trip(small_scene, tmp_path, capsys):
    """Every message the bus sent is in the file, on its key, and decodes; the fault plan is recorded."""
    from fleetscan.deploy.recording import MissionRecorder
    from fleetscan.sims.faults import parse_fault_spec
    from fleetscan.sims.mission import InprocMission
    from fleetscan.sims.mission_config import build_mission_config

    cfg = build_mission_config(small_scene, None, {"tsdf": {"voxel_m": 0.4}, "max_sim_time_s": 25.0,
                                                   "noise": {"enabled": False}, "arch": "distributed",
                                                   "fleet": ("uav", "uav")})
    plan = parse_fault_spec("--loss 0.2")
    mission = InprocMission(cfg, small_scene, faults=plan)
    path = tmp_path / "m.mcap"
    mission.recorder = MissionRecorder(str(path), mission.mission_key, mission.world.node_ids, {"arch": cfg.arch},
                                       mission.faults.to_dict())
    result = mission.run()
    mission.recorder.close()
    s = read_summary(str(path))
    bus = result.bus["per_topic"]
    assert {k: v["messages"] for k, v in s["kinds"].items()} == {k: v["messages"] for k, v in bus.items()}
    assert {k: v["bytes"] for k, v in s["kinds"].items()} == {k: v["bytes"] for k, v in bus.items()}
    assert s["decode_failures"] == 0 and s["messages"] > 0
    assert all(t.startswith(f"fleetscan/{kx.mission_segment(mission.mission_key)}/robot/") for t in s["topics"])
    assert 0.0 < s["log_time_s"][1] <= 25.0
    assert json.loads(s["metadata"][FAULTS_METADATA]["plan"]) == json.loads(json.dumps(mission.faults.to_dict()))
    assert replay_main([str(path), "--summary"]) == 0
    assert "every message decodes: True" in capsys.readouterr().out


@pytest.mark.slow
def test_zenoh_recorder_on_loopback_records_what_a_transport_publishes(tmp_path):
    from fleetscan.deploy.launcher import free_port
    from fleetscan.deploy.recording import ZenohRecorder
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    fleet = {1, 2}
    a = ZenohTransport(1, MISSION, fleet, make_config(listen=[ep]))
    obs = ZenohTransport(None, MISSION, fleet, make_config(connect=[ep]))
    rec = MissionRecorder(str(tmp_path / "z.mcap"), MISSION, fleet)
    try:
        zr = ZenohRecorder(obs, rec)
        probe = OdometryMsg(1, 0.0, np.zeros(3), 0.0, 0.0, 0.0, -1, 0, True)

        def probed():  # the subscription may reach the publisher after the session: probe until it records
            a.publish(probe)
            zr.pump(0.1)
            return rec.messages > 0
        assert _wait_until(probed)
        before = rec.messages
        msgs = [PatchMsg(1, k, 1.0 + k, bytes(range(50)) * (k + 1)) for k in range(5)]
        msgs.append(PatchIdsMsg(1, 9.0, np.array([[1, k] for k in range(5)], np.int32)))
        for m in msgs:
            a.publish(m)
        a.publish(msgs[0], to=2)
        # probes still in flight may land too: wait for the last message, then count by kind
        assert _wait_until(lambda: rec.messages >= before + len(msgs) + 1, step=lambda: zr.pump(0.1))
        zr.pump(0.2)
    finally:
        a.close()
        obs.close()
        rec.close()
    s = read_summary(str(tmp_path / "z.mcap"))
    assert s["decode_failures"] == 0
    assert s["kinds"]["patch"]["messages"] == 6 and s["kinds"]["patch_ids"]["messages"] == 1
    assert s["topics"][kx.unicast(MISSION, 1, 2, "patch")]["messages"] == 1
    assert s["log_time_s"][1] == 9.0  # log time is the messages' simulated stamp


@pytest.fixture(scope="module")
def zenoh_scene(tmp_path_factory):
    """A small building and a tank written to a mesh file, which every process of the fleet loads."""
    import trimesh

    from fleetscan.sims.scenes import get_scene

    main = trimesh.creation.box(extents=(4.0, 3.0, 2.5))
    main.apply_translation((0.0, 0.0, 1.25))
    tank = trimesh.creation.cylinder(radius=0.6, height=2.0, sections=16)
    tank.apply_translation((3.2, 0.5, 1.0))
    path = tmp_path_factory.mktemp("zscene") / "small.ply"
    trimesh.util.concatenate([main, tank]).export(path)
    return str(path), get_scene(str(path), profile_from="cb")


@pytest.mark.slow
def test_zenoh_run_with_record_writes_every_put_and_the_fault_plan(zenoh_scene, tmp_path):
    """``fleetscan run --transport zenoh --record``: the recorder process hears the whole mission (it is
    ready before the clock starts and finishes after the nodes left), every message decodes, and the fault
    plan and the effective config are the launcher's."""
    from fleetscan.deploy.launcher import run_zenoh
    from fleetscan.sims.faults import parse_fault_spec
    from fleetscan.sims.mission_config import build_mission_config

    path, scene = zenoh_scene
    cfg = build_mission_config(scene, None, {"tsdf": {"voxel_m": 0.4}, "max_sim_time_s": 25.0,
                                             "noise": {"enabled": False}, "arch": "distributed",
                                             "fleet": ("uav", "uav")})
    out = tmp_path / "run"
    rec_path = tmp_path / "rec" / "mission.mcap"
    m = run_zenoh(cfg, scene, str(out), scene_arg=path, profile_from="cb", progress=False,
                  faults=parse_fault_spec("--loss 0.2"), record=str(rec_path))
    s = read_summary(str(rec_path))
    assert m["recording"].pop("ready_wait_s") >= 0.0
    assert m["recording"] == {"path": str(rec_path), "messages": s["messages"], "bytes": s["bytes"],
                              "decode_failures": 0, "exit_code": 0}
    assert s["messages"] > 0 and s["decode_failures"] == 0
    assert json.loads(s["metadata"][FAULTS_METADATA]["plan"]) == json.loads(json.dumps(m["faults"]["plan"]))
    assert json.loads(s["metadata"][FAULTS_METADATA]["plan"])["loss"] == 0.2
    assert json.loads(s["metadata"][MISSION_METADATA]["config"]) == json.loads(json.dumps(m["config"]))
    # faults act in the receiving shells, so every put a node made reached the recorder: the recorded
    # broadcasts and unicasts are exactly what the nodes accounted as sent (patch replies are query
    # replies, which a subscriber does not see)
    procs = json.loads((out / "metrics.json").read_text())["processes"]
    sent: dict = {}
    for n in (1, 2):
        rep = json.loads((out / "nodes" / f"node_{n}.json").read_text())
        for key, st in rep["transport"]["by_key"].items():
            parsed = kx.parse_data_key(key)
            if parsed is not None and parsed[0] == n and st["msgs_sent"] > 0:
                sent[key] = (st["msgs_sent"], st["bytes_sent"])
    recorded = {k: (t["messages"], t["bytes"]) for k, t in s["topics"].items() if kx.parse_data_key(k) is not None}
    assert recorded == sent and len(sent) > 0
    # every clock command is in the file, from step 1 (the clock started once the recorder was ready) to the stop
    n_steps = int(round(m["completion_time_s"] / cfg.dt_s))
    assert n_steps > 0 and s["topics"][kx.clock(f"{scene.name}-{cfg.seed}")]["messages"] == n_steps + 1
    assert s["log_time_s"][1] == pytest.approx(m["completion_time_s"])
    # delivered to 1 peer per put here, sent once: the on-wire total is at least the sent-once total
    assert m["data_delivered_bytes"] >= m["data_exchanged_bytes"] > 0
    assert m["traffic"]["data_delivered_bytes"] == m["data_delivered_bytes"] == m["bus"]["data_delivered_bytes"]
    rec_proc = [p for p in procs if p["role"] == "recorder"]
    assert len(rec_proc) == 1 and rec_proc[0]["exit_code"] == 0
    # the recorder process derived the Foxglove channels (poses, the robots' own ISE counts from their step
    # reports); the launcher added the final mesh to the finished file
    import trimesh

    from fleetscan.deploy.recording import MESH_TOPIC, read_tracks

    d = s["derived"]
    mkey = f"{scene.name}-{cfg.seed}"
    assert {"/robot_1/pose", "/robot_2/pose", "/tf", "/robot_1/status", "/robot_2/status", MESH_TOPIC} <= set(d)
    assert all(row["failed"] == 0 for row in d.values()) and d[MESH_TOPIC]["messages"] == 1
    for r in (1, 2):
        assert d[f"/robot_{r}/pose"]["messages"] == s["topics"][kx.broadcast(mkey, r, "odom")]["messages"]
    ply = trimesh.load(out / "mesh.ply", process=False, force="mesh")
    assert len(read_tracks(str(rec_path)).mesh[1]) == len(ply.faces) > 0
