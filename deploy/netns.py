"""Linux network namespaces as stand-in hosts: N "boards" on one machine, joined by veth links to a bridge.

Layout made by :class:`NetnsLab` (every name carries a per-run prefix, so parallel runs never collide)::

    <prefix>hub            namespace holding the bridge ``br0`` (the "switch")
    <prefix>n0 .. n<N-1>   one namespace per node; interface ``eth0`` = 10.<a>.<b>.<i+1>/24,
                           the other end of its veth pair is ``v<i>`` on the bridge

``link_down(i)`` / ``link_up(i)`` switch node i's cable (the bridge-side end):
a real partition — the kernel drops the frames, TCP retransmits, nothing
is simulated.  ``argv(i, cmd)`` prefixes a command with ``ip netns exec``.
Everything is removed by :meth:`NetnsLab.teardown` (also from ``__exit__``
and at interpreter exit when an exception skipped it); deleting a namespace
deletes its veth ends.  Needs root and iproute2 (no ``tc netem``: delays and
loss stay with sims/faults.py).
"""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import uuid
from dataclasses import dataclass

from fleetscan.common.errors import ConfigError


class NetnsError(RuntimeError):
    """An ``ip`` command failed (message carries the command and its stderr)."""


def netns_available() -> tuple[bool, str]:
    """Whether this process can create namespaces: ``(ok, reason if not)``."""
    if os.name != "posix" or not hasattr(os, "geteuid"):
        return False, "network namespaces need Linux"
    if os.geteuid() != 0:
        return False, "network namespaces need root"
    if shutil.which("ip") is None:
        return False, "iproute2 `ip` is not installed"
    probe = f"fsprobe{uuid.uuid4().hex[:6]}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return False, f"`ip netns add` failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return True, ""


def _ip(*args: str) -> str:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip() or r.returncode}")
    return r.stdout


@dataclass(frozen=True)
class NetnsNode:
    """One stand-in host: its namespace, interface and IPv4 address."""

    index: int
    namespace: str
    ifname: str
    address: str


class NetnsLab:
    """N namespaces on a bridge (see the module doc); a context manager.

    Parameters
    ----------
    n_nodes : int
        At least 2, at most 250.
    subnet : str or None
        First three octets, e.g. ``"10.77.0"``; default a 10.x.y subnet derived from the run's prefix.
    prefix : str or None
        Namespace name prefix (at most 8 characters); default ``fs`` + 6 random hex digits.
    """

    def __init__(self, n_nodes: int, subnet: str | None = None, prefix: str | None = None) -> None:
        if not 2 <= int(n_nodes) <= 250:
            raise ConfigError(f"n_nodes must be in [2, 250], got {n_nodes}")
        self.prefix = prefix or f"fs{uuid.uuid4().hex[:6]}"
        if len(self.prefix) > 8 or not self.prefix.isalnum():
            raise ConfigError(f"namespace prefix must be 1..8 alphanumerics, got {self.prefix!r}")
        h = int(uuid.uuid5(uuid.NAMESPACE_DNS, self.prefix).hex[:4], 16)
        self.subnet = subnet or f"10.{100 + h % 100}.{(h // 100) % 250}"
        self.hub = f"{self.prefix}hub"
        self.nodes = [NetnsNode(i, f"{self.prefix}n{i}", "eth0", f"{self.subnet}.{i + 1}") for i in range(int(n_nodes))]
        self._made: list[str] = []
        self._up = False

    # ------------------------------------------------------------------ lifecycle
    def setup(self) -> "NetnsLab":
        """Create the namespaces, the bridge and the links, all up; on any failure undo what was made."""
        atexit.register(self.teardown)
        try:
            _ip("netns", "add", self.hub)
            self._made.append(self.hub)
            _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.hub, "link", "set", "br0", "up")
            for node in self.nodes:
                _ip("netns", "add", node.namespace)
                self._made.append(node.namespace)
                hub_end = f"v{node.index}"
                _ip("link", "add", hub_end, "netns", self.hub, "type", "veth",
                    "peer", "name", node.ifname, "netns", node.namespace)
                _ip("-n", self.hub, "link", "set", hub_end, "master", "br0")
                _ip("-n", self.hub, "link", "set", hub_end, "up")
                _ip("-n", node.namespace, "addr", "add", f"{node.address}/24", "dev", node.ifname)
                _ip("-n", node.namespace, "link", "set", node.ifname, "up")
                _ip("-n", node.namespace, "link", "set", "lo", "up")
        except BaseException:
            self.teardown()
            raise
        self._up = True
        return self

    def teardown(self) -> None:
        """Delete every namespace this lab made (idempotent; errors are ignored: best effort)."""
        while self._made:
            ns = self._made.pop()
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self._up = False
        atexit.unregister(self.teardown)

    def __enter__(self) -> "NetnsLab":
        return self.setup()

    def __exit__(self, *exc) -> None:
        self.teardown()

    # ------------------------------------------------------------------ links
    def _node(self, i: int) -> NetnsNode:
        if not 0 <= i < len(self.nodes):
            raise ConfigError(f"node index {i} out of range 0..{len(self.nodes) - 1}")
        return self.nodes[i]

    def link_down(self, i: int) -> None:
        """Unplug node i's cable (its bridge port goes down: a partition from every other node)."""
        _ip("-n", self.hub, "link", "set", f"v{self._node(i).index}", "down")

    def link_up(self, i: int) -> None:
        """Plug node i's cable back in."""
        _ip("-n", self.hub, "link", "set", f"v{self._node(i).index}", "up")

    def link_is_up(self, i: int) -> bool:
        out = _ip("-n", self.hub, "-o", "link", "show", f"v{self._node(i).index}")
        return "state UP" in out or ",UP" in out.split(">")[0]

    # ------------------------------------------------------------------ processes
    def argv(self, i: int, cmd: list[str]) -> list[str]:
        """``cmd`` run inside node i's namespace."""
        return ["ip", "netns", "exec", self._node(i).namespace, *cmd]

    def popen(self, i: int, cmd: list[str], **kwargs) -> subprocess.Popen:
        """Start ``cmd`` inside node i's namespace (``subprocess.Popen`` keyword arguments pass through)."""
        return subprocess.Popen(self.argv(i, cmd), **kwargs)


__all__ = ["NetnsLab", "NetnsNode", "NetnsError", "netns_available"]
