"""The one place that builds Zenoh key expressions for a mission.

Scheme (``<m>`` is the mission segment, ``<id>`` a node id: 0 = base station, robots 1..N)::

    fleetscan/<m>/robot/<id>/<kind>                broadcast of message kind <kind> by node <id>
    fleetscan/<m>/robot/<id>/to/<dst>/<kind>       unicast from <id> to <dst>
    fleetscan/<m>/robot/<id>/patch/<owner>/<seq>   patch queryable of node <id> (answered from its store)
    fleetscan/<m>/alive/<id>/<inc>                 liveliness token of incarnation <inc> of node <id>
    fleetscan/<m>/clock                            lockstep / start-stop commands of the clock authority
    fleetscan/<m>/clock/done/<id>                  per-phase step reports of node <id>
    fleetscan/<m>/monitor/<id>                     status reports of node <id>
    fleetscan/<m>/recorder/probe|ready             handshake of the clock authority and a recorder

A node subscribes to ``robot/*/<kind>`` style wildcards through :func:`broadcast_sub`
and :func:`unicast_sub`; it never parses a key except with :func:`parse_data_key`.
This module is pure string building (no zenoh import) so that it can be unit-tested anywhere.
"""

from __future__ import annotations

import re

ROOT = "fleetscan"
_SAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def mission_segment(mission_key: str) -> str:
    """A mission key made safe as one key-expression chunk (no ``/ * $ # ?``, never empty)."""
    seg = _SAFE.sub("_", str(mission_key))
    return seg or "_"


def _kind(kind: str) -> str:
    if not kind or _SAFE.search(kind):
        raise ValueError(f"bad message kind for a key expression: {kind!r}")
    return kind


def broadcast(mission: str, sender: int, kind: str) -> str:
    return f"{ROOT}/{mission_segment(mission)}/robot/{int(sender)}/{_kind(kind)}"


def unicast(mission: str, sender: int, to: int, kind: str) -> str:
    return f"{ROOT}/{mission_segment(mission)}/robot/{int(sender)}/to/{int(to)}/{_kind(kind)}"


def broadcast_sub(mission: str) -> str:
    """Every node's broadcasts (one chunk after the id: unicasts and patch keys do not match)."""
    return f"{ROOT}/{mission_segment(mission)}/robot/*/*"


def unicast_sub(mission: str, me: int) -> str:
    """Unicasts addressed to ``me``."""
    return f"{ROOT}/{mission_segment(mission)}/robot/*/to/{int(me)}/*"


def patch(mission: str, holder: int, owner: int, seq: int) -> str:
    return f"{ROOT}/{mission_segment(mission)}/robot/{int(holder)}/patch/{int(owner)}/{int(seq)}"


def patch_queryable(mission: str, holder: int) -> str:
    return f"{ROOT}/{mission_segment(mission)}/robot/{int(holder)}/patch/*/*"


def liveliness(mission: str, node: int, incarnation: str = "0") -> str:
    """Token of one incarnation of a node: a restarted node declares a new one, so that the late
    deletion of the killed process's token cannot be taken for the restarted node leaving."""
    return f"{ROOT}/{mission_segment(mission)}/alive/{int(node)}/{mission_segment(incarnation)}"


def liveliness_sub(mission: str) -> str:
    return f"{ROOT}/{mission_segment(mission)}/alive/*/*"


def parse_liveliness(key: str) -> tuple[int, str] | None:
    """``(node, incarnation)`` of a liveliness token key, or None."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "alive":
        return None
    try:
        return int(parts[3]), parts[4]
    except ValueError:
        return None


def clock(mission: str) -> str:
    return f"{ROOT}/{mission_segment(mission)}/clock"


def clock_done(mission: str, node: int) -> str:
    return f"{ROOT}/{mission_segment(mission)}/clock/done/{int(node)}"


def clock_done_sub(mission: str) -> str:
    return f"{ROOT}/{mission_segment(mission)}/clock/done/*"


def parse_node(key: str, after: str) -> int | None:
    """The integer chunk that follows the chunk ``after`` (``"robot"``, ``"alive"``, ``"done"``), or None."""
    parts = str(key).split("/")
    try:
        i = parts.index(after)
        return int(parts[i + 1])
    except (ValueError, IndexError):
        return None


def parse_data_key(key: str) -> tuple[int, int | None, str] | None:
    """``(sender, to or None, kind)`` of a broadcast or unicast key; None for anything else."""
    parts = str(key).split("/")
    if len(parts) < 5 or parts[0] != ROOT or parts[2] != "robot":
        return None
    try:
        sender = int(parts[3])
        if len(parts) == 5:
            return sender, None, parts[4]
        if len(parts) == 7 and parts[4] == "to":
            return sender, int(parts[5]), parts[6]
    except ValueError:
        return None
    return None


def parse_patch_key(key: str) -> tuple[int, int, int] | None:
    """``(holder, owner, seq)`` of a patch key; None for anything else."""
    parts = str(key).split("/")
    if len(parts) != 7 or parts[0] != ROOT or parts[2] != "robot" or parts[4] != "patch":
        return None
    try:
        return int(parts[3]), int(parts[5]), int(parts[6])
    except ValueError:
        return None


def monitor(mission: str, node: int) -> str:
    """Status reports of node ``node`` (progress, ISE count, finished) for a launcher or a ground station."""
    return f"{ROOT}/{mission_segment(mission)}/monitor/{int(node)}"


def monitor_sub(mission: str) -> str:
    return f"{ROOT}/{mission_segment(mission)}/monitor/*"


def mission_sub(mission: str) -> str:
    """Every key of a mission (what a recorder subscribes to)."""
    return f"{ROOT}/{mission_segment(mission)}/**"


def recorder(mission: str, what: str) -> str:
    """The recorder handshake: ``probe`` (the clock authority asks whether the recorder hears it) and
    ``ready`` (the recorder hears the authority and every node).  Never recorded, never data."""
    return f"{ROOT}/{mission_segment(mission)}/recorder/{_kind(what)}"
