"""Fleet files: who is in a mission, where each robot starts and how the processes reach each other.

A fleet file is TOML (hand-written, for boards) or JSON (written by the launcher); both hold::

    [mission]
    scene = "powerplant"        # built-in scene or mesh path (every board needs the same file)
    profile_from = "cb"         # optional: parameters of another scene profile
    arch = "distributed"        # or "centralized" (adds the base station, node 0)
    seed = 0
    config = "mission.toml"     # optional mission config file (relative to the fleet file)
    clock = "realtime"          # "lockstep" needs a clock authority (the launcher)
    rate = 1.0                  # realtime: simulated seconds per wall second
    out = "out/board"           # where each process writes its final map and report
    faults = "--loss 0.1"       # optional: link faults every node applies to what it receives (sims/faults.py);
                                # kills, restarts and freezes in it are executed by the launcher

    [mission.overrides]         # optional: MissionConfig keys, as in a config file
    max_sim_time_s = 1800

    [[robot]]
    id = 1                      # robots are numbered 1..N
    kind = "uav"
    start = [0.0, -12.0, 0.5, 0.0]    # optional x, y, z [m], yaw [rad]; default: the scene's start poses
    listen = ["tcp/0.0.0.0:7447"]
    connect = ["tcp/192.168.1.12:7447"]
    zenoh_config = "deploy/zenoh/agent-peer.json5"   # optional

    [basestation]               # centralized only
    listen = ["tcp/0.0.0.0:7447"]
    connect = []
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass, field

from fleetscan.common.errors import ConfigError


@dataclass(frozen=True)
class NodeSpec:
    """One process of the fleet (node 0 = base station)."""

    node_id: int
    kind: str = "uav"
    start: tuple[float, float, float, float] | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: str | None = None


@dataclass(frozen=True)
class FleetFile:
    scene: str
    arch: str = "distributed"
    seed: int = 0
    profile_from: str | None = None
    config: str | None = None
    clock: str = "lockstep"
    rate: float = 1.0
    out: str = "out/fleet"
    #: fault plan in the command-line spelling (sims/faults.py), "" for none
    faults: str = ""
    overrides: dict = field(default_factory=dict)
    robots: tuple[NodeSpec, ...] = ()
    basestation: NodeSpec | None = None

    def node(self, node_id: int) -> NodeSpec:
        if node_id == 0:
            if self.basestation is None:
                raise ConfigError("this fleet has no base station (arch is not centralized)")
            return self.basestation
        for r in self.robots:
            if r.node_id == node_id:
                return r
        raise ConfigError(f"robot {node_id} is not in the fleet (ids: {[r.node_id for r in self.robots]})")

    @property
    def node_ids(self) -> list[int]:
        return ([0] if self.basestation is not None else []) + [r.node_id for r in self.robots]

    def to_dict(self) -> dict:
        def node(n: NodeSpec) -> dict:
            d = {"id": n.node_id, "kind": n.kind, "listen": list(n.listen), "connect": list(n.connect)}
            if n.start is not None:
                d["start"] = list(n.start)
            if n.zenoh_config:
                d["zenoh_config"] = n.zenoh_config
            return d
        mission = {"scene": self.scene, "arch": self.arch, "seed": self.seed, "clock": self.clock,
                   "rate": self.rate, "out": self.out, "overrides": self.overrides}
        if self.faults:
            mission["faults"] = self.faults
        if self.profile_from:
            mission["profile_from"] = self.profile_from
        if self.config:
            mission["config"] = self.config
        out = {"mission": mission, "robot": [node(r) for r in self.robots]}
        if self.basestation is not None:
            b = node(self.basestation)
            b.pop("kind")
            b.pop("id")
            out["basestation"] = b
        return out


def _node(d: dict, where: str, is_base: bool = False) -> NodeSpec:
    if not isinstance(d, dict):
        raise ConfigError(f"{where} must be a table")
    known = {"id", "kind", "start", "listen", "connect", "zenoh_config"}
    bad = set(d) - known
    if bad:
        raise ConfigError(f"{where}: unknown keys {sorted(bad)} (known: {sorted(known)})")
    node_id = 0 if is_base else d.get("id")
    if not isinstance(node_id, int) or isinstance(node_id, bool) or (node_id < 1 and not is_base):
        raise ConfigError(f"{where}: id must be an integer >= 1")
    kind = d.get("kind", "uav")
    if kind not in ("uav", "ugv"):
        raise ConfigError(f"{where}: kind must be uav or ugv, got {kind!r}")
    start = d.get("start")
    if start is not None:
        if not (isinstance(start, list) and len(start) == 4 and all(isinstance(v, (int, float)) for v in start)):
            raise ConfigError(f"{where}: start must be [x, y, z, yaw]")
        start = tuple(float(v) for v in start)
    lists = {}
    for k in ("listen", "connect"):
        v = d.get(k, [])
        if not (isinstance(v, list) and all(isinstance(e, str) and "/" in e for e in v)):
            raise ConfigError(f"{where}: {k} must be a list of endpoints like 'tcp/10.0.0.2:7447'")
        lists[k] = tuple(v)
    return NodeSpec(node_id, kind, start, lists["listen"], lists["connect"], d.get("zenoh_config"))


def parse_fleet_dict(data: dict, base_dir: str = ".") -> FleetFile:
    """Validate a fleet file's content (see the module docstring)."""
    if not isinstance(data, dict) or "mission" not in data:
        raise ConfigError("a fleet file needs a [mission] table")
    m = dict(data["mission"])
    known = {"scene", "arch", "seed", "profile_from", "config", "clock", "rate", "out", "overrides", "faults"}
    bad = set(m) - known
    if bad:
        raise ConfigError(f"[mission]: unknown keys {sorted(bad)} (known: {sorted(known)})")
    if not isinstance(m.get("scene"), str):
        raise ConfigError("[mission]: scene is required (a built-in name or a mesh path)")
    arch = m.get("arch", "distributed")
    if arch not in ("single", "centralized", "distributed"):
        raise ConfigError(f"[mission]: arch must be single, centralized or distributed, got {arch!r}")
    clock = m.get("clock", "lockstep")
    if clock not in ("lockstep", "realtime"):
        raise ConfigError(f"[mission]: clock must be lockstep or realtime, got {clock!r}")
    rate = float(m.get("rate", 1.0))
    if not rate > 0:
        raise ConfigError("[mission]: rate must be > 0")
    robots = tuple(_node(r, f"[[robot]] #{i + 1}") for i, r in enumerate(data.get("robot", [])))
    ids = [r.node_id for r in robots]
    if sorted(ids) != list(range(1, len(ids) + 1)):
        raise ConfigError(f"robot ids must be 1..N without gaps, got {ids}")
    robots = tuple(sorted(robots, key=lambda r: r.node_id))
    if not robots:
        raise ConfigError("the fleet file lists no [[robot]]")
    base = None
    if arch in ("single", "centralized"):
        base = _node(data.get("basestation", {}), "[basestation]", is_base=True)
    elif "basestation" in data:
        raise ConfigError("[basestation] given but arch is distributed")

    def rel(p):
        if p is None or os.path.isabs(p) or os.path.exists(p):
            return p
        return os.path.normpath(os.path.join(base_dir, p))
    faults = m.get("faults", "")
    if not isinstance(faults, str):
        raise ConfigError("[mission]: faults must be a string in the command-line spelling, e.g. \"--loss 0.1\"")
    from fleetscan.sims.faults import parse_fault_spec

    parse_fault_spec(faults)  # a bad spec is reported here, with the flag that is wrong
    scene = m["scene"]
    if os.sep in scene or scene.endswith((".ply", ".obj", ".stl", ".dae", ".off", ".glb")):
        scene = rel(scene)
    return FleetFile(scene=scene, arch=arch, seed=int(m.get("seed", 0)), profile_from=m.get("profile_from"),
                     config=rel(m.get("config")), clock=clock, rate=rate, out=m.get("out", "out/fleet"), faults=faults,
                     overrides=dict(m.get("overrides", {})), robots=robots, basestation=base)


def load_fleet(path: str) -> FleetFile:
    """Read a ``.toml`` or ``.json`` fleet file."""
    if not os.path.isfile(path):
        raise ConfigError(f"fleet file not found: {path}")
    try:
        if path.endswith(".toml"):
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        elif path.endswith(".json"):
            with open(path) as fh:
                data = json.load(fh)
        else:
            raise ConfigError(f"fleet file must end in .toml or .json: {path}")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    return parse_fleet_dict(data, os.path.dirname(os.path.abspath(path)))


def write_fleet_json(fleet: FleetFile, path: str) -> None:
    with open(path, "w") as fh:
        json.dump(fleet.to_dict(), fh, indent=2)


def mission_config(fleet: FleetFile):
    """(MissionConfig, Scene) of a fleet file: scene defaults, config file, overrides, then the fleet's kinds."""
    from fleetscan.sims.mission_config import build_mission_config
    from fleetscan.sims.scenes import get_scene

    scene = get_scene(fleet.scene, profile_from=fleet.profile_from) if fleet.profile_from else get_scene(fleet.scene)
    over = dict(fleet.overrides)
    over["fleet"] = tuple(r.kind for r in fleet.robots)
    over["arch"] = fleet.arch
    over["seed"] = fleet.seed
    over.pop("scene", None)
    return build_mission_config(scene, fleet.config, over), scene
