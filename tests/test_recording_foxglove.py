"""Foxglove channels of mission recordings: well-known JSON schemas, poses from odometry, paths and viewpoints,
ISE counts, the final mesh (capped), rewriting a finished file with the mesh, and the paths figure from a file."""

from __future__ import annotations

import json
import math
import types

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from fleetscan.common import keyexpr as kx
from fleetscan.common.errors import InputDataError
from fleetscan.common.messages import MissionStatusMsg, OdometryMsg, PathMsg, PatchIdsMsg, decode, encode
from fleetscan.deploy.foxglove_schemas import SCHEMAS
from fleetscan.deploy.recording import (MESH_TOPIC, MISSION_STATUS_TOPIC, STATUS_JSON_SCHEMA, STATUS_SCHEMA, TF_TOPIC,
                                        MissionRecorder, append_mesh, decimate_mesh, inproc_status_tap,
                                        read_summary, read_tracks, replay_main)

MISSION = "fox-test"

#: derived channel -> Foxglove schema name it must carry
EXPECTED_SCHEMA = {"pose": "foxglove.PoseInFrame", "path": "foxglove.PosesInFrame",
                   "viewpoints": "foxglove.PosesInFrame", "status": STATUS_SCHEMA}


# ---------------------------------------------------------------------------- a JSON Schema checker
def _check(schema: dict, value, where: str = "$") -> None:
    """Validate ``value`` against the JSON Schema subset the Foxglove schemas use (type, properties,
    required, items, enum, minimum / maximum); with the ``jsonschema`` package, also against it."""
    types_ = schema.get("type")
    if types_ is not None:
        allowed = types_ if isinstance(types_, list) else [types_]
        ok = {"object": lambda v: isinstance(v, dict), "array": lambda v: isinstance(v, list),
              "string": lambda v: isinstance(v, str), "boolean": lambda v: isinstance(v, bool),
              "null": lambda v: v is None,
              "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)}
        assert any(ok[t](value) for t in allowed), f"{where}: {value!r} is not {allowed}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        assert value >= schema.get("minimum", -math.inf), f"{where}: {value} < minimum"
        assert value <= schema.get("maximum", math.inf), f"{where}: {value} > maximum"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: missing required {key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                _check(sub, value[key], f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            _check(schema["items"], item, f"{where}[{i}]")


def validate(schema: dict, value) -> None:
    _check(schema, value)
    try:
        import jsonschema
    except ImportError:  # not a dependency of the project: the checker above is the oracle then
        return
    jsonschema.validate(value, schema)


def test_the_checker_rejects_what_the_schema_forbids():
    pose = SCHEMAS["foxglove.PoseInFrame"]
    good = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "world",
            "pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
    validate(pose, good)
    for bad in ({**good, "frame_id": 3}, {k: v for k, v in good.items() if k != "pose"},
                {**good, "timestamp": {"sec": 1, "nsec": 2_000_000_000}},
                {**good, "pose": {"position": {"x": 0, "y": 0}, "orientation": good["pose"]["orientation"]}}):
        with pytest.raises(AssertionError):
            _check(pose, bad)


# ---------------------------------------------------------------------------- reading helpers
def _read(path):
    """``{topic: [(schema, channel, log_time_ns, data)]}`` and the summary of an MCAP file."""
    out: dict = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((schema, channel, message.log_time, message.data))
    return out, summary


def _check_derived(by_topic: dict) -> dict:
    """Every JSON channel: a ``jsonschema`` schema of the right name whose text is the vendored one, and every
    message valid against it; returns ``{topic: [parsed messages]}``."""
    parsed = {}
    for topic, rows in by_topic.items():
        schema, channel = rows[0][0], rows[0][1]
        if channel.message_encoding != "json":
            assert channel.message_encoding == "msgpack" and schema.encoding == "fleetscan-msgpack-json"
            continue
        assert schema.encoding == "jsonschema"
        want = ("foxglove.FrameTransform" if topic == TF_TOPIC else "foxglove.SceneUpdate" if topic == MESH_TOPIC
                else STATUS_SCHEMA if topic == MISSION_STATUS_TOPIC else EXPECTED_SCHEMA[topic.rsplit("/", 1)[1]])
        assert schema.name == want, topic
        text = json.loads(schema.data)
        assert text == (STATUS_JSON_SCHEMA if want == STATUS_SCHEMA else SCHEMAS[want])
        assert text["title"] == want
        parsed[topic] = []
        for _, _, _, data in rows:
            obj = json.loads(data)
            validate(text, obj)
            parsed[topic].append(obj)
    return parsed


def _xyz(v: dict) -> list:
    return [v["x"], v["y"], v["z"]]


def _yaw(q: dict) -> float:
    assert q["x"] == 0.0 and q["y"] == 0.0
    assert q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0)
    return 2.0 * math.atan2(q["z"], q["w"])


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


# ---------------------------------------------------------------------------- hand-built recordings
def _odom(rid, t, pos, yaw):
    return OdometryMsg(rid, t, np.asarray(pos, float), yaw, 0.5, 1.0, 0, 0, False)


def test_derived_channels_of_hand_built_messages(tmp_path):
    path = tmp_path / "r.mcap"
    odos = [_odom(1, 0.5, [1.0, 2.0, 3.0], 0.0), _odom(1, 1.5, [1.5, 2.0, 3.0], math.pi / 2),
            _odom(2, 1.0, [-4.0, 0.25, 1.0], -2.5)]
    path_msg = PathMsg(1, 3, 2.0, np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]),
                       np.array([-1, 42, 7], np.int64), np.array([0.0, 1.0, -1.0]), np.array([0.0, 2.0, 4.0]))
    status = MissionStatusMsg(3.0, False, "running", 12, 9)
    with MissionRecorder(str(path), MISSION, {0, 1, 2}, foxglove=True) as rec:
        for o in odos:
            rec.record(None, kx.broadcast(MISSION, o.robot_id, "odom"), encode(o, MISSION, o.robot_id))
        rec.record(2.0, kx.unicast(MISSION, 0, 1, "path"), encode(path_msg, MISSION, 0), 0)
        rec.record(3.0, kx.broadcast(MISSION, 0, "status"), encode(status, MISSION, 0), 0)
        ids = PatchIdsMsg(2, 3.5, np.array([[1, 0]], np.int32))  # not a derived kind: wire only
        rec.record(None, kx.broadcast(MISSION, 2, "patch_ids"), encode(ids, MISSION, 2))
        # a robot's step report (lockstep) and monitor report (realtime) carry its own count; the base
        # station's and a report without a count add nothing
        rec.record(4.0, kx.clock_done(MISSION, 2), msgpack.packb(
            {"node": 2, "step": 8, "phase": 1, "counts": {}, "status": {"n_ises": 5, "finished": False,
                                                                         "reason": None}}))
        rec.record(None, kx.monitor(MISSION, 1), msgpack.packb(
            {"node": 1, "step": 9, "now": 4.5, "n_ises": 0, "finished": True, "reason": "no ISE left"}))
        rec.record(4.6, kx.clock_done(MISSION, 0), msgpack.packb({"node": 0, "status": {"n_ises": 3}}))
        rec.record(4.7, kx.clock_done(MISSION, 1), msgpack.packb({"node": 1, "status": {"ready": True}}))
        rec.record(4.8, kx.clock(MISSION), msgpack.packb({"step": 10, "now": 4.8}))
        assert rec.add_mesh(5.0, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
                            np.array([[0, 1, 2], [0, 1, 3]])) == 2
        with pytest.raises(RuntimeError):
            rec.add_mesh(5.0, np.zeros((3, 3)), np.array([[0, 1, 2]]))
    by_topic, summary = _read(path)
    parsed = _check_derived(by_topic)
    assert set(parsed) == {"/robot_1/pose", "/robot_2/pose", TF_TOPIC, "/robot_1/path", "/robot_1/viewpoints",
                           MISSION_STATUS_TOPIC, "/robot_2/status", "/robot_1/status", MESH_TOPIC}
    # poses: the odometry's position and yaw, at its stamp
    for rid, sent in ((1, odos[:2]), (2, odos[2:])):
        got = parsed[f"/robot_{rid}/pose"]
        assert [_xyz(p["pose"]["position"]) for p in got] == [list(o.position_W) for o in sent]
        assert all(_angle_diff(_yaw(p["pose"]["orientation"]), o.yaw_rad) < 1e-12 for p, o in zip(got, sent))
        assert [p["timestamp"]["sec"] + 1e-9 * p["timestamp"]["nsec"] for p in got] == [o.stamp_s for o in sent]
        assert all(p["frame_id"] == "world" for p in got)
    tf = parsed[TF_TOPIC]
    assert [t["child_frame_id"] for t in tf] == ["robot_1", "robot_1", "robot_2"]
    assert all(t["parent_frame_id"] == "world" for t in tf)
    assert _xyz(tf[2]["translation"]) == [-4.0, 0.25, 1.0]
    # the path for robot 1 (sent by the base station), and only its viewpoints on the viewpoint channel
    (p,) = parsed["/robot_1/path"]
    assert [_xyz(q["position"]) for q in p["poses"]] == path_msg.waypoints_W.tolist()
    assert [round(_yaw(q["orientation"]), 12) for q in p["poses"]] == [0.0, 1.0, -1.0]
    (vp,) = parsed["/robot_1/viewpoints"]
    assert [_xyz(q["position"]) for q in vp["poses"]] == [[4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
    # ISE counts: the base station's on /mission/status, each robot's on its own channel
    (ms,) = parsed[MISSION_STATUS_TOPIC]
    assert (ms["n_ises"], ms["n_ises_reachable"], ms["finished"], ms["reason"], ms["source"]) == (12, 9, False,
                                                                                               "running", 0)
    (r2,) = parsed["/robot_2/status"]
    assert (r2["n_ises"], r2["n_ises_reachable"], r2["stamp_s"]) == (5, None, 4.0)
    (r1,) = parsed["/robot_1/status"]
    assert (r1["n_ises"], r1["finished"], r1["reason"], r1["stamp_s"]) == (0, True, "no ISE left", 4.5)
    # the mesh: one entity, one indexed triangle list in the world frame
    (mesh,) = parsed[MESH_TOPIC]
    (ent,) = mesh["entities"]
    (tri,) = ent["triangles"]
    assert ent["frame_id"] == "world" and tri["indices"] == [0, 1, 2, 0, 1, 3] and len(tri["points"]) == 4
    assert tri["colors"] == [] and by_topic[MESH_TOPIC][0][2] == 5_000_000_000
    # the summary: wire totals as without the derived channels, every derived message parses
    s = read_summary(str(path))
    assert s["decode_failures"] == 0
    assert s["messages"] == 11 and set(s["kinds"]) == {"odom", "path", "status", "patch_ids", "control"}
    assert all(not t.startswith("/") for t in s["topics"])
    assert s["derived"]["/robot_1/pose"] == {"schema": "foxglove.PoseInFrame", "derived_from": "odom",
                                             "messages": 2, "bytes": len(by_topic["/robot_1/pose"][0][3])
                                             + len(by_topic["/robot_1/pose"][1][3]), "failed": 0}
    assert s["derived"][MESH_TOPIC]["messages"] == 1


def test_without_foxglove_only_the_wire_channels_are_written(tmp_path):
    path = tmp_path / "plain.mcap"
    with MissionRecorder(str(path), MISSION, {1}) as rec:
        rec.record(None, kx.broadcast(MISSION, 1, "odom"), encode(_odom(1, 1.0, [0, 0, 0], 0.0), MISSION, 1))
    s = read_summary(str(path))
    assert s["derived"] == {} and s["messages"] == 1 and s["decode_failures"] == 0


def test_a_non_finite_pose_is_kept_on_the_wire_and_skipped_in_json(tmp_path):
    path = tmp_path / "nan.mcap"
    with MissionRecorder(str(path), MISSION, {1}, foxglove=True) as rec:
        rec.record(1.0, kx.broadcast(MISSION, 1, "odom"), encode(_odom(1, 1.0, [np.nan, 0, 0], 0.0), MISSION, 1))
        rec.record(2.0, kx.broadcast(MISSION, 1, "odom"), encode(_odom(1, 2.0, [1.0, 0, 0], 0.0), MISSION, 1))
        assert rec.derived_messages == 2  # the second odometry's pose and transform
    s = read_summary(str(path))
    assert s["messages"] == 2 and s["derived"]["/robot_1/pose"]["messages"] == 1 and s["decode_failures"] == 0


def test_a_corrupted_json_message_is_a_failure(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "badjson.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        ch = w.register_channel("/robot_1/pose", "json", sid)
        w.add_message(ch, log_time=1, data=b"{not json", publish_time=1)
        w.finish()
    s = read_summary(str(path))
    assert s["decode_failures"] == 1 and s["derived"]["/robot_1/pose"]["failed"] == 1


def test_bad_mesh_arrays_are_refused(tmp_path):
    with MissionRecorder(str(tmp_path / "m.mcap"), MISSION, {1}) as rec:
        with pytest.raises(InputDataError, match="vertices"):
            rec.add_mesh(1.0, np.zeros((3, 2)), np.array([[0, 1, 2]]))
        with pytest.raises(InputDataError, match="faces"):
            rec.add_mesh(1.0, np.zeros((3, 3)), np.array([[0, 1, 3]]))
        with pytest.raises(InputDataError, match="colours"):
            rec.add_mesh(1.0, np.zeros((3, 3)), np.array([[0, 1, 2]]), vertex_colors=np.zeros((2, 3)))


# ---------------------------------------------------------------------------- the mesh cap
def _sphere(subdivisions: int):
    import trimesh

    return trimesh.creation.icosphere(subdivisions=subdivisions, radius=2.0)


@settings(max_examples=15, deadline=None)
@given(cap=st.integers(min_value=20, max_value=1500), subdivisions=st.integers(min_value=2, max_value=4))
def test_decimation_respects_the_cap_and_keeps_a_valid_mesh(cap, subdivisions):
    m = _sphere(subdivisions)
    colors = np.tile([0.2, 0.4, 0.6], (len(m.vertices), 1))
    v, f, c, cell = decimate_mesh(m.vertices, m.faces, cap, vertex_colors=colors)
    assert len(f) <= cap and len(f) > 0
    if len(m.faces) <= cap:
        assert cell == 0.0 and len(f) == len(m.faces)
        return
    assert cell > 0.0
    assert f.min() >= 0 and f.max() == len(v) - 1 and len(np.unique(f)) == len(v)  # every vertex used
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)  # no duplicate triangle
    # cluster means of points on a sphere lie inside it, within a cell of its surface
    r = np.linalg.norm(v, axis=1)
    assert np.all(r <= 2.0 + 1e-9) and np.all(r >= 2.0 - math.sqrt(3.0) * cell)
    np.testing.assert_allclose(c, np.tile([0.2, 0.4, 0.6], (len(v), 1)))


def test_a_large_mesh_is_written_capped(tmp_path):
    m = _sphere(5)  # 20480 triangles
    with MissionRecorder(str(tmp_path / "big.mcap"), MISSION, {1}) as rec:
        n = rec.add_mesh(1.0, m.vertices, m.faces, vertex_colors=np.full((len(m.vertices), 3), 200, np.uint8),
                         max_triangles=2000)
    assert 0 < n <= 2000
    by_topic, _ = _read(tmp_path / "big.mcap")
    parsed = _check_derived(by_topic)
    tri = parsed[MESH_TOPIC][0]["entities"][0]["triangles"][0]
    assert len(tri["indices"]) == 3 * n and len(tri["colors"]) == len(tri["points"])
    assert tri["colors"][0] == {"r": round(200 / 255, 3), "g": round(200 / 255, 3), "b": round(200 / 255, 3), "a": 1.0}


# ---------------------------------------------------------------------------- adding the mesh to a finished file
def test_append_mesh_rewrites_a_finished_file_losslessly(tmp_path):
    path = tmp_path / "fin.mcap"
    with MissionRecorder(str(path), MISSION, {1, 2}, config={"seed": 4}, fault_plan={"loss": 0.3},
                         foxglove=True) as rec:
        for k in range(5):
            rec.record(None, kx.broadcast(MISSION, 1, "odom"), encode(_odom(1, k, [k, 0, 1], 0.1 * k), MISSION, 1))
        rec.record(None, kx.clock(MISSION), msgpack.packb({"step": 9, "now": 7.5}))
    before, _ = _read(path)
    meta_before = read_summary(str(path))["metadata"]
    m = _sphere(2)
    assert append_mesh(str(path), m.vertices, m.faces) == len(m.faces)
    after, summary = _read(path)
    mesh_rows = after.pop(MESH_TOPIC)
    assert len(mesh_rows) == 1 and mesh_rows[0][2] == 7_500_000_000  # at the last log time
    assert {t: [(r[2], r[3]) for r in rows] for t, rows in after.items()} == \
        {t: [(r[2], r[3]) for r in rows] for t, rows in before.items()}
    assert read_summary(str(path))["metadata"] == meta_before
    _check_derived({**after, MESH_TOPIC: mesh_rows})
    # a second mesh replaces the first (the schema is registered once)
    assert append_mesh(str(path), m.vertices, m.faces[:10], t_sim_s=8.0) == 10
    again, summary = _read(path)
    assert len(again[MESH_TOPIC]) == 1 and again[MESH_TOPIC][0][2] == 8_000_000_000
    assert sum(sc.name == "foxglove.SceneUpdate" for sc in summary.schemas.values()) == 1
    assert not (tmp_path / "fin.mcap.tmp").exists()


def test_append_mesh_refuses_a_file_it_cannot_read_and_leaves_it_alone(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(InputDataError):
        append_mesh(str(junk), np.zeros((3, 3)), np.array([[0, 1, 2]]))
    assert junk.read_bytes() == b"not an mcap file" and not (tmp_path / "junk.mcap.tmp").exists()
    with pytest.raises(InputDataError):
        append_mesh(str(tmp_path / "missing.mcap"), np.zeros((3, 3)), np.array([[0, 1, 2]]))


# ---------------------------------------------------------------------------- in-process status tap
def test_inproc_status_tap_records_each_planning_robot(tmp_path):
    """Hand-built runtimes: a planning robot with a plan, one without yet, a non-planning one, a dead one."""
    def runtime(rid, planner, stats, reason=None):
        return types.SimpleNamespace(robot_id=rid, core=types.SimpleNamespace(
            planner=planner, last_plan_stats=stats, finished_reason=reason))
    mission = types.SimpleNamespace(
        robots=[runtime(1, object(), {"n_ises": 7, "n_ises_reachable": 4}), runtime(2, object(), {}),
                runtime(3, None, {"n_ises": 1}), runtime(4, object(), {"n_ises": 2}, "no ISE left")],
        dead={4})
    calls = []
    with MissionRecorder(str(tmp_path / "tap.mcap"), MISSION, {1, 2, 3, 4}, foxglove=True) as rec:
        tap = inproc_status_tap(rec, mission, lambda now, info: calls.append((now, info)))
        tap(2.0, {"n_ises": 7})
        mission.robots[0].core.finished_reason = "no ISE left"
        tap(3.0, {"n_ises": 7})
    assert calls == [(2.0, {"n_ises": 7}), (3.0, {"n_ises": 7})]
    parsed = _check_derived(_read(tmp_path / "tap.mcap")[0])
    assert set(parsed) == {"/robot_1/status"}
    assert [(m["stamp_s"], m["n_ises"], m["n_ises_reachable"], m["finished"]) for m in parsed["/robot_1/status"]] \
        == [(2.0, 7, 4, False), (3.0, 7, 4, True)]


# ---------------------------------------------------------------------------- a recorded mission
@pytest.fixture(scope="module")
def recorded_mission(small_scene, tmp_path_factory):
    """``fleetscan run --transport inproc --record``: a short centralized mission of two UAVs."""
    from fleetscan.deploy.run import run_inproc
    from fleetscan.sims.mission_config import build_mission_config

    cfg = build_mission_config(small_scene, None, {"tsdf": {"voxel_m": 0.4}, "max_sim_time_s": 12.0,
                                                   "noise": {"enabled": False}, "arch": "centralized",
                                                   "fleet": ("uav", "uav")})
    out = tmp_path_factory.mktemp("fox_run")
    rec = out / "recording.mcap"
    metrics = run_inproc(cfg, small_scene, str(out), progress=False, record=str(rec))
    return out, rec, metrics


@pytest.mark.slow
def test_recorded_mission_opens_as_foxglove_data(recorded_mission, capsys):
    import trimesh

    out, rec, metrics = recorded_mission
    assert metrics["recording"]["decode_failures"] == 0
    by_topic, summary = _read(rec)
    parsed = _check_derived(by_topic)
    assert {"/robot_1/pose", "/robot_2/pose", TF_TOPIC, MESH_TOPIC, MISSION_STATUS_TOPIC} <= set(parsed)
    assert any(t.endswith("/path") for t in parsed) and any(t.endswith("/viewpoints") for t in parsed)
    mission_key = read_summary(str(rec))["metadata"]["fleetscan.mission"]["mission_key"]
    # every pose is the odometry message it comes from, at the same log time
    for rid in (1, 2):
        odo = [(t, decode(d, mission_key)[1]) for _, ch, t, d in by_topic[kx.broadcast(mission_key, rid, "odom")]]
        poses = [(t, json.loads(d)) for _, _, t, d in by_topic[f"/robot_{rid}/pose"]]
        assert len(odo) == len(poses) > 0
        for (t_o, o), (t_p, p) in zip(sorted(odo, key=lambda r: r[0]), sorted(poses, key=lambda r: r[0])):
            assert t_o == t_p
            np.testing.assert_allclose(_xyz(p["pose"]["position"]), o.position_W, atol=1e-6)
            assert _angle_diff(_yaw(p["pose"]["orientation"]), o.yaw_rad) < 1e-9
    # ISE counts over time from the base station, as many as its status messages
    n_status = len(by_topic[kx.broadcast(mission_key, 0, "status")])
    assert len(parsed[MISSION_STATUS_TOPIC]) == n_status > 0
    assert all(m["n_ises"] is not None for m in parsed[MISSION_STATUS_TOPIC])
    # the final mesh, once, with the triangles of mesh.ply (under the cap), at the mission's end
    ply = trimesh.load(out / "mesh.ply", process=False, force="mesh")
    (mesh_row,) = by_topic[MESH_TOPIC]
    tri = parsed[MESH_TOPIC][0]["entities"][0]["triangles"][0]
    assert len(tri["indices"]) == 3 * len(ply.faces) > 0 and len(tri["points"]) == len(ply.vertices)
    np.testing.assert_allclose([_xyz(p) for p in tri["points"]], ply.vertices, atol=1e-4)
    assert mesh_row[2] == round(metrics["completion_time_s"] * 1e9)
    # the summary lists the derived channels and counts no failure
    assert replay_main([str(rec), "--summary"]) == 0
    text = capsys.readouterr().out
    assert "foxglove.SceneUpdate" in text and "/robot_1/pose" in text and "every message decodes: True" in text
    tracks = read_tracks(str(rec))
    assert set(tracks.trajectories) == {1, 2} and len(tracks.mesh[1]) == len(ply.faces)
    np.testing.assert_allclose(tracks.trajectories[1][-1], odo_last(by_topic, mission_key, 1))


def odo_last(by_topic, mission_key, rid):
    rows = sorted(by_topic[kx.broadcast(mission_key, rid, "odom")], key=lambda r: r[2])
    return decode(rows[-1][3], mission_key)[1].position_W


@pytest.mark.slow
def test_replay_paths_renders_a_png_from_the_recording_alone(recorded_mission, tmp_path, capsys):
    _, rec, _ = recorded_mission
    png = tmp_path / "figs" / "paths.png"
    assert replay_main([str(rec), "--paths", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    out = capsys.readouterr().out
    assert "2 robots" in out and "mesh: " in out and "every message decodes" not in out  # no summary asked
    import matplotlib.image

    img = matplotlib.image.imread(str(png))
    assert img.shape[0] > 300 and img.shape[1] > 600 and img[..., :3].std() > 0.05  # drawn, not blank
