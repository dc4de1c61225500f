"""Two fleet endpoints on two stand-in hosts (Linux network namespaces joined by veth links to a bridge).

Each namespace runs a small Python process that opens a ZenohTransport (peer mode, listening on its
namespace address, multicast scouting off; robot 2 dials robot 1, one dialer per pair as the launcher's
and the example fleet files' topologies have it) and exchanges real fleet messages: PatchIdsMsg broadcasts both ways and a patch query answered by the other's queryable.
The test then unplugs one cable (a real partition: the bridge port goes down), checks that nothing
sent during the cut arrives, plugs it back and checks that traffic resumes (Zenoh reconnects or
TCP retransmits).  Waits poll the children's reports with deadlines.  Skipped without root or
``ip netns``.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from fleetscan.deploy.netns import NetnsLab, netns_available

pytestmark = pytest.mark.slow

PORT = 7447
MISSION = "netns-test"

#: the endpoint process: publishes its id list every 50 ms, stamped with the send time on CLOCK_MONOTONIC
#: (namespaces share the host's clock, so the test can tell what was sent after it cut the link);
#: robot 2 also queries robot 1 for patch (1, 0) every 10th round; prints one JSON line per event
CHILD = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from fleetscan.common.messages import PatchIdsMsg, PatchMsg
    from fleetscan.deploy.zenoh_transport import ZenohTransport, make_config
    me, my_ip, peer_ip, port, mission = int(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
    blob = bytes(range(256)) * 8
    lookup = (lambda pid: blob if pid == (1, 0) else None) if me == 1 else None
    # one dialer per pair: with both peers dialing each other a cut near the lease time can leave a session
    # that never heals (zenoh issue 2806: the reconnect is merged into the other side's stale transport, which
    # never re-sends its declarations); seen here once as a partition that did not heal within 180 s
    conf = make_config(listen=[f"tcp/{my_ip}:{port}"], connect=[f"tcp/{peer_ip}:{port}"] if me == 2 else [])
    tr = ZenohTransport(me, mission, {1, 2}, conf, patch_lookup=lookup)
    def say(**kw):
        sys.stdout.write(json.dumps(kw) + "\\n"); sys.stdout.flush()
    say(ev="ready")
    seq = 0
    while True:
        seq += 1
        t = time.monotonic()
        tr.publish(PatchIdsMsg(me, t, np.array([[me, 0]], np.int32)))
        if me == 2 and seq % 10 == 0 and 1 in tr.alive_peers():
            tr.request_patches(1, [[1, 0]], t)
        say(ev="sent", seq=seq, t=t)
        tr.wait_activity(0.05)
        for r in tr.poll():
            say(ev="recv", kind=r.msg.KIND, sender=r.sender, stamp=float(r.msg.stamp_s),
                ok=(r.msg.blob == bytes(range(256)) * 8) if r.msg.KIND == "patch" else True)
""")


class Child:
    """A child endpoint and a reader thread that queues its JSON lines."""

    def __init__(self, lab: NetnsLab, i: int, me: int, peer_ip: str) -> None:
        node = lab.nodes[i]
        self.proc = lab.popen(i, [sys.executable, "-c", CHILD, str(me), node.address, peer_ip, str(PORT), MISSION],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.events: queue.Queue = queue.Queue()
        self.last_sent = 0
        self.received: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.events.put(json.loads(line))
            except json.JSONDecodeError:
                continue

    def pump(self, timeout_s: float = 0.1) -> None:
        try:
            ev = self.events.get(timeout=timeout_s)
        except queue.Empty:
            if self.proc.poll() is not None:
                raise AssertionError(f"endpoint died: {self.proc.stderr.read()[-2000:]}")
            return
        while True:
            if ev["ev"] == "sent":
                self.last_sent = ev["t"]
            elif ev["ev"] == "recv":
                self.received.append(ev)
            try:
                ev = self.events.get_nowait()
            except queue.Empty:
                return

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def _until(pred, children, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for c in children:
            c.pump(0.05)
        if pred():
            return True
    return pred()


@pytest.fixture
def lab():
    ok, reason = netns_available()
    if not ok:
        pytest.skip(reason)
    with NetnsLab(2) as lab:
        yield lab


#: how long the cable stays out: shorter than Zenoh's session lease (10 s by default: the session survives and
#: TCP retransmits) and longer (both sides close the session; robot 2 dials robot 1 again)
CUTS_S = (1.5, 12.0)


@pytest.mark.parametrize("cut_s", CUTS_S)
def test_fleet_messages_cross_namespaces_stop_on_a_partition_and_resume(lab, cut_s):
    a = Child(lab, 0, 1, lab.nodes[1].address)
    b = Child(lab, 1, 2, lab.nodes[0].address)
    kids = [a, b]
    try:
        def got(child, kind, after=0.0):
            return [e for e in child.received if e["kind"] == kind and e["stamp"] > after]

        # both directions deliver id lists, and robot 2's patch query is answered by robot 1's queryable
        assert _until(lambda: got(a, "patch_ids") and got(b, "patch_ids") and got(b, "patch"), kids, 60.0), \
            (len(a.received), len(b.received))
        assert all(e["ok"] for e in got(b, "patch")) and all(e["sender"] == 2 for e in got(a, "patch_ids"))

        # partition: unplug robot 2's cable; what robot 1 sends from now on must not reach robot 2
        lab.link_down(1)
        cut = time.monotonic()
        assert not lab.link_is_up(1)
        # robot 1 keeps sending: wait until it has sent for cut_s past the cut (progress, not a sleep)
        assert _until(lambda: a.last_sent >= cut + cut_s, kids, cut_s + 30.0)
        assert got(b, "patch_ids", after=cut) == []
        assert got(a, "patch_ids", after=cut) == []

        # heal: traffic resumes both ways (messages sent after the link came back arrive)
        lab.link_up(1)
        healed = time.monotonic()
        # generous: TCP keeps the session's connection through the cut and retransmits on an exponential
        # backoff, so on loaded cores (a longer cut) the first segment after the heal can wait a minute
        # (seen once in a full suite run beside two benchmark missions: nothing within 60 s; 2 s alone)
        assert _until(lambda: got(b, "patch_ids", after=healed) and got(a, "patch_ids", after=healed), kids, 180.0)
        n_patch = len(got(b, "patch"))
        assert _until(lambda: len(got(b, "patch", after=healed)) > 0, kids, 30.0), n_patch
    finally:
        for c in kids:
            c.stop()


def test_lab_names_are_unique_and_teardown_removes_everything():
    ok, reason = netns_available()
    if not ok:
        pytest.skip(reason)
    l1, l2 = NetnsLab(3), NetnsLab(2)
    assert l1.prefix != l2.prefix
    with l1:
        names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert all(n.namespace in names for n in l1.nodes) and l1.hub in names
        assert [n.address.split(".")[-1] for n in l1.nodes] == ["1", "2", "3"]
        l1.link_down(2)
        assert not l1.link_is_up(2)
        l1.link_up(2)
        assert l1.link_is_up(2)
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert l1.prefix not in names
