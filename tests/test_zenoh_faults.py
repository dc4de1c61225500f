"""Faults over the real Zenoh process fleet: link faults in the receiving shells, real SIGKILL / respawn /
SIGSTOP / SIGCONT by the launcher, and the centralized -> distributed fallback when the base station dies.

Every run uses real Zenoh on loopback (free ports, multicast scouting off) with the lockstep clock, on a
small generated scene with 0.3 m voxels; the multi-process runs are marked slow (they run in CI).
"""

from __future__ import annotations

import os
import signal

import pytest

from fleetscan.sims.faults import parse_fault_spec


def _cfg(scene, **over):
    from fleetscan.sims.mission_config import build_mission_config

    base = {"tsdf": {"voxel_m": 0.3}, "max_sim_time_s": 60.0, "noise": {"enabled": False},
            "viewpoints": {"merge_eps_m": 0.6}, "fleet": ("uav", "uav"), "arch": "distributed"}
    base.update(over)
    return build_mission_config(scene, None, base)


def _zenoh(fleet_scene, out, spec: str, **kw):
    from fleetscan.deploy.launcher import run_zenoh

    path, scene = fleet_scene
    return run_zenoh(_cfg(scene, **kw), scene, str(out), scene_arg=path, profile_from="cb", progress=False,
                     faults=parse_fault_spec(spec))


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().rsplit(")", 1)[1].split()[0] == "Z"


def _no_process_left(m) -> None:
    assert all(_gone(p["pid"]) for p in m["processes"] if p["role"] != "launcher")


def _events(m) -> list:
    return [(e["event"], e["node"], e["t_s"]) for e in m["faults"]["events"]]


def test_fault_plan_travels_in_the_fleet_file(tmp_path):
    from fleetscan.common.errors import ConfigError
    from fleetscan.deploy.fleet import load_fleet, parse_fleet_dict, write_fleet_json

    spec = "--loss 0.3 --partition 2:60-120 --kill 2@60 --restart 2@120 --freeze 1@10-20 --fault-seed 3"
    ff = parse_fleet_dict({"mission": {"scene": "powerplant", "faults": spec}, "robot": [{"id": 1}, {"id": 2}]})
    write_fleet_json(ff, str(tmp_path / "f.json"))
    assert parse_fault_spec(load_fleet(str(tmp_path / "f.json")).faults) == parse_fault_spec(spec)
    with pytest.raises(ConfigError, match="--loss"):
        parse_fleet_dict({"mission": {"scene": "x", "faults": "--loss 2"}, "robot": [{"id": 1}]})


@pytest.mark.slow
def test_lossy_lockstep_run_is_the_inproc_run(fleet_scene, tmp_path):
    """Centralized, 30 % loss with duplicates, reordering and jitter: the process fleet makes the in-process
    FaultyBus's decisions (same streams, same order), so the whole mission is the same, bit for bit."""
    from fleetscan.deploy.run import run_inproc

    path, scene = fleet_scene
    spec = "--loss 0.3 --duplicate 0.1 --reorder 0.3 --jitter 1"
    z = _zenoh(fleet_scene, tmp_path / "z", spec, arch="centralized", max_sim_time_s=40.0)
    i = run_inproc(_cfg(scene, arch="centralized", max_sim_time_s=40.0), scene, str(tmp_path / "i"), progress=False,
                   faults=parse_fault_spec(spec))
    assert z["path_length_m"] == i["path_length_m"]
    assert z["coverage_pct"] == i["coverage_pct"]
    assert z["data_exchanged_bytes"] == i["data_exchanged_bytes"]
    links = z["faults"]["links_by_receiver"]
    for key in ("dropped", "duplicated", "reordered", "delayed"):
        assert sum(v[key] for v in links.values()) == i["faults"]["bus"][key] > 0
    # the clock and the reports are never faulted: no process waited for a lost step report
    assert all(p["step_timeouts"] == 0 for p in z["processes"] if p.get("step_timeouts") is not None)
    _no_process_left(z)


@pytest.mark.slow
def test_partition_and_recovery_over_zenoh(fleet_scene, tmp_path):
    from fleetscan.deploy.run import run_inproc

    spec = "--partition 2:20-50 --loss 0.1"
    m = _zenoh(fleet_scene, tmp_path / "p", spec, max_sim_time_s=80.0)
    # distributed too, the process fleet is the in-process mission (patch replies are delivered where the
    # bus delivers them); only the bytes differ, a query being accounted as its key, not as a message
    path, scene = fleet_scene
    i = run_inproc(_cfg(scene, max_sim_time_s=80.0), scene, str(tmp_path / "i"), progress=False,
                   faults=parse_fault_spec(spec))
    assert m["path_length_m"] == i["path_length_m"] and m["coverage_pct"] == i["coverage_pct"]
    assert m["reconvergence_s"] == i["reconvergence_s"]
    links = m["faults"]["links_by_receiver"]
    # robot 2 was cut off both ways, patch traffic (broadcasts and request / reply) included
    assert links["1"]["partitioned_by_kind"]["patch"] > 0 and links["2"]["partitioned_by_kind"]["patch_ids"] > 0
    assert links["1"]["dropped"] > 0 and links["2"]["dropped"] > 0
    rec = m["faults"]["reconvergence"]
    assert len(rec) == 1 and rec[0]["patches"] > 0
    # bounded: an id-list period, a request timeout and the round trips (deploy the same bound as the inproc test)
    assert m["reconvergence_s"] is not None and 0.0 <= m["reconvergence_s"] <= 15.0
    # at the end every live agent holds the same patch-id set
    ids = m["patch_ids"]
    assert ids["1"] == ids["2"] and len(ids["1"]) > 0
    assert m["coverage_pct"] > 30.0
    _no_process_left(m)


@pytest.mark.slow
def test_kill_and_restart_loses_no_patch_over_zenoh(fleet_scene, tmp_path):
    m = _zenoh(fleet_scene, tmp_path / "k", "--kill 2@15 --restart 2@25", max_sim_time_s=50.0)
    assert [e[:2] for e in _events(m)] == [("kill", 2), ("restart", 2)]
    kill = m["faults"]["events"][0]
    persisted = {tuple(p) for p in kill["persisted"]}
    assert persisted  # it had closed (and persisted) patches before it was killed
    procs = m["processes"]
    old = [p for p in procs if p["node"] == 2 and p.get("replaced_by_restart")]
    assert len(old) == 1 and old[0]["exit_code"] == -signal.SIGKILL
    new = [p for p in procs if p["node"] == 2 and not p.get("replaced_by_restart")]
    assert new[0]["exit_code"] == 0 and new[0]["pid"] != old[0]["pid"]
    # the restarted agent recovered every patch it had persisted, and holds them all at the end
    assert m["faults"]["restored"]["2"]["patches"] == len(persisted)
    nodes = tmp_path / "k" / "nodes"
    import json

    rep2 = json.loads((nodes / "node_2.json").read_text())
    assert persisted <= {tuple(p) for p in rep2["private_ids"]}
    # its peer kept them too, and after the rejoin they agree again
    assert persisted <= {tuple(p) for p in m["patch_ids"]["1"]}
    assert m["patch_ids"]["1"] == m["patch_ids"]["2"]
    # new patches never reuse an id of the killed process
    new_seqs = {p[1] for p in rep2["private_ids"]} - {p[1] for p in persisted}
    assert new_seqs and min(new_seqs) > max(p[1] for p in persisted)
    assert m["core_stats"]["1"]["peers_lost"] == 1
    assert m["path_length_m"]["per_robot"]["2"] > 0
    # its time budget and stops include what the killed process had counted: it missed only the 10 s it was
    # dead (one step's slack each side), and its stops are those of both bodies
    dt_s = m["config"]["dt_s"]
    budget = {r: sum(m["time_budget_s"][r].values()) for r in ("1", "2")}
    assert budget["2"] == pytest.approx(budget["1"] - 10.0, abs=2 * dt_s)
    assert set(m["stops"]["2"]) == set(m["stops"]["1"]) and sum(m["stops"]["2"].values()) > 0
    _no_process_left(m)


@pytest.mark.slow
def test_base_station_kill_makes_the_robots_fall_back(fleet_scene, tmp_path):
    m = _zenoh(fleet_scene, tmp_path / "b", "--kill 0@10", arch="centralized", max_sim_time_s=45.0,
               base_fallback_timeout_s=10.0)
    assert _events(m)[0][:2] == ("kill", 0)
    assert [f["robot"] for f in m["fallbacks"]] == [1, 2]
    # last heard just before 10 s (its last tick's messages); fallen back at the first tick 10 s later
    assert all(19.0 <= f["t_s"] <= 21.0 for f in m["fallbacks"])
    assert all(m["core_stats"][str(r)]["freezes"] == 1 for r in (1, 2))
    topics = m["traffic"]["per_topic"]
    assert topics["patch_ids"]["messages"] > 0  # distributed protocol after the switch
    assert all(m["core_stats"][str(r)]["replans"] > 0 for r in (1, 2))
    assert m["patch_ids"]["1"] == m["patch_ids"]["2"] and m["patch_ids"]["1"]
    assert m["coverage_pct"] > 20.0  # from the robots' own patches: the base station's map died with it
    _no_process_left(m)
    from fleetscan.deploy.run import run_inproc

    path, scene = fleet_scene
    i = run_inproc(_cfg(scene, arch="centralized", max_sim_time_s=45.0, base_fallback_timeout_s=10.0), scene,
                   str(tmp_path / "i"), progress=False, faults=parse_fault_spec("--kill 0@10"))
    assert i["fallbacks"] == m["fallbacks"]
    assert m["path_length_m"] == i["path_length_m"] and m["coverage_pct"] == i["coverage_pct"]


@pytest.mark.slow
def test_freeze_stops_a_process_and_the_fleet_goes_on(fleet_scene, tmp_path):
    m = _zenoh(fleet_scene, tmp_path / "f", "--freeze 2@15-30", max_sim_time_s=50.0)
    ev = m["faults"]["events"]
    assert [(e["event"], e["node"]) for e in ev] == [("freeze", 2), ("thaw", 2)]
    assert ev[0]["state"] == "T"  # really stopped by the kernel before the step was issued
    assert m["completion_time_s"] == pytest.approx(50.0)
    procs = {p["node"]: p for p in m["processes"]}
    # nobody waited for the stopped process (it was not live for the barrier), and it exited cleanly
    assert all(procs[n]["step_timeouts"] == 0 for n in (1, 2)) and procs[2]["exit_code"] == 0
    import json

    rep2 = json.loads((tmp_path / "f" / "nodes" / "node_2.json").read_text())
    assert rep2["resumes"] == 1
    rep1 = json.loads((tmp_path / "f" / "nodes" / "node_1.json").read_text())
    # the stopped process ran none of the 30 steps of [15, 30) s; the other ran all 100
    assert rep1["steps_run"] == 100 and rep2["steps_run"] == 100 - 30
    assert m["path_length_m"]["per_robot"]["2"] > 0
    assert m["core_stats"]["1"]["peers_lost"] == 0  # a stopped process is not a dead one
    assert m["patch_ids"]["1"] == m["patch_ids"]["2"]
    _no_process_left(m)
    # what was sent to the stopped process is lost, as on the in-process bus: the same mission
    from fleetscan.deploy.run import run_inproc

    path, scene = fleet_scene
    i = run_inproc(_cfg(scene, max_sim_time_s=50.0), scene, str(tmp_path / "i"), progress=False,
                   faults=parse_fault_spec("--freeze 2@15-30"))
    assert m["path_length_m"] == i["path_length_m"] and m["coverage_pct"] == i["coverage_pct"]
    # the stopped process's body stayed in the audit where it stopped, as the in-process body did
    assert m["robot_separation"] == i["robot_separation"] and m["robot_separation"]["min_distance_m"] > 0
