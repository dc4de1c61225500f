"""Hostile input: the codec raises only DecodeError; the cores drop bad messages, count them, and stay consistent."""

from __future__ import annotations

import math
import struct
import warnings
import zlib
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from fleetscan.agent.core import AgentConfig, RobotCore
from fleetscan.agent.events import MessageReceived, Ticked
from fleetscan.agent.mapping import codec
from fleetscan.agent.mapping.codec import decode_subvolume, encode_patch
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import SubVolume, TsdfMap
from fleetscan.common.config import RobotConfig, TsdfConfig
from fleetscan.common.errors import DecodeError
from fleetscan.common.messages import (MAGIC, VERSION, MissionStatusMsg, OdometryMsg, PatchIdsMsg, PatchMsg,
                                       PatchRequestMsg, PathMsg, decode, encode)

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
KEY = "fuzz-mission"
FLEET_IDS = frozenset({0, 1, 2})

VALID = [
    OdometryMsg(1, 1.0, np.array([1.0, 2.0, 3.0]), 0.5, 1.0, 10.0, 3, 1, False),
    PathMsg(1, 7, 2.0, np.zeros((3, 3)), np.array([-1, 5, 6], np.int64), np.zeros(3), np.arange(3.0)),
    MissionStatusMsg(3.0, False, "running", 4, 2),
    PatchMsg(1, 0, 4.0, b"\x00" * 64),
    PatchIdsMsg(2, 5.0, np.array([[1, 0], [2, 3]], np.int64)),
    PatchRequestMsg(2, 1, 6.0, np.array([[1, 0]], np.int64)),
]


def _decode_only_decode_error(payload) -> None:
    try:
        decode(payload, KEY, FLEET_IDS)
    except DecodeError:
        pass


@FUZZ
@given(st.binary(max_size=2048))
def test_random_bytes(payload):
    _decode_only_decode_error(payload)


@FUZZ
@given(st.sampled_from(VALID), st.data())
def test_mutated_and_truncated_payloads(msg, data):
    raw = bytearray(encode(msg, KEY, 1))
    mode = data.draw(st.sampled_from(["flip", "truncate", "splice", "extend"]))
    if mode == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    elif mode == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif mode == "splice":
        i = data.draw(st.integers(0, len(raw)))
        raw[i:i] = data.draw(st.binary(min_size=1, max_size=32))
    else:
        raw += data.draw(st.binary(min_size=1, max_size=32))
    _decode_only_decode_error(bytes(raw))


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=4), children, max_size=4),
    max_leaves=20)


@FUZZ
@given(st.sampled_from(VALID), st.data())
def test_structured_envelopes(msg, data):
    """Valid msgpack with hostile fields: versions, kinds, mission keys, forged senders, bad bodies."""
    top = msgpack.unpackb(encode(msg, KEY, 1), raw=False)
    slot = data.draw(st.integers(0, 6))
    if slot < 5:
        top[slot] = data.draw(msgpack_values | st.sampled_from([MAGIC, VERSION + 1, "patch", KEY + "x", 99, -1]))
    elif slot == 5:
        body = top[5]
        if body:
            body[data.draw(st.integers(0, len(body) - 1))] = data.draw(msgpack_values)
    else:
        top = data.draw(msgpack_values)
    try:
        payload = msgpack.packb(top, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return
    _decode_only_decode_error(payload)


@pytest.mark.parametrize("shape", [[2 ** 32, 2 ** 32], [2 ** 62, 4], [2 ** 63], [2 ** 64 - 1]])
def test_overflowing_array_shapes(shape):
    """Shapes whose element count overflows int64 must be refused, not wrapped around."""
    top = msgpack.unpackb(encode(VALID[4], KEY, 2), raw=False)
    top[5][2] = ["nd", "i8", shape, False, b""]
    _decode_only_decode_error(msgpack.packb(top, use_bin_type=True))


def test_oversized_and_foreign_payloads_rejected():
    good = encode(VALID[0], KEY, 1)
    assert decode(good, KEY, FLEET_IDS)[0] == 1
    for payload, mission, fleet in [(good, "other-mission", FLEET_IDS), (good, KEY, frozenset({0, 2})),
                                    (encode(VALID[0], KEY, 7), KEY, FLEET_IDS), (b"\x00" * (64 * 1024 * 1024 + 1),
                                                                                   KEY, FLEET_IDS)]:
        with pytest.raises(DecodeError):
            decode(payload, mission, fleet)


# ---------------------------------------------------------------------------- the agent core
SPEC = GridSpec.covering((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), 0.25)
TCFG = TsdfConfig(voxel_m=0.25)


class IdlePlanner:
    def replan(self, est, states, **kwargs):
        return SimpleNamespace(finished=True, reason="nothing to scan", paths={}, stats={})

    def planning_map(self, est):
        return est  # plans on the map's own lattice


def _core(arch: str) -> RobotCore:
    fleet = {1: RobotConfig(), 2: RobotConfig()}
    if arch == "centralized":
        return RobotCore(AgentConfig(robot_id=1, arch=arch), fleet)
    return RobotCore(AgentConfig(robot_id=1, arch=arch), fleet, planner=IdlePlanner(),
                     patch_map=PatchMap(1, TsdfMap(SPEC, TCFG), frames_per_patch=1))


ids_arrays = st.lists(st.tuples(st.integers(-2 ** 63, 2 ** 63 - 1), st.integers(-2 ** 63, 2 ** 63 - 1)),
                      max_size=6).map(lambda v: np.asarray(v, np.int64).reshape(-1, 2))
senders = st.integers(-5, 2 ** 31) | st.sampled_from([0, 1, 2])
floats = st.floats(allow_nan=True, allow_infinity=True)

hostile_ok = st.one_of(
    st.builds(PatchMsg, st.integers(-10, 10), st.integers(-2 ** 63, 2 ** 63 - 1), floats, st.binary(max_size=200)),
    st.builds(PatchIdsMsg, senders, floats, ids_arrays),
    st.builds(PatchRequestMsg, senders, senders, floats, ids_arrays),
    st.builds(MissionStatusMsg, floats, st.booleans(), st.text(max_size=8), st.integers(), st.integers()),
    st.builds(OdometryMsg, senders, floats, st.lists(floats, min_size=3, max_size=3).map(np.asarray), floats, floats,
              floats, st.integers(), st.integers(), st.booleans()),
)


def _path(k, n_keys, n_yaw, n_eta, nan, target, plan_id):
    wps = np.full((k, 3), np.nan) if nan else np.linspace(0, 1, 3 * k).reshape(k, 3)
    return PathMsg(target, plan_id, 1.0, wps, np.arange(n_keys, dtype=np.int64), np.zeros(n_yaw), np.zeros(n_eta))


consistent_paths = st.integers(0, 4).flatmap(
    lambda k: st.builds(_path, st.just(k), st.just(k), st.just(k), st.just(k), st.booleans(), st.sampled_from([1, 2]),
                        st.integers(0, 10)))
mismatched_paths = st.builds(_path, st.integers(0, 4), st.integers(0, 4), st.integers(0, 4), st.integers(0, 4),
                             st.booleans(), st.sampled_from([1, 2]), st.integers(0, 10)).filter(
    lambda m: len({len(m.waypoints_W), len(m.viewpoint_keys), len(m.yaw_at), len(m.eta_s)}) > 1)


def _feed(core: RobotCore, sender: int, msg) -> None:
    before = core.stats.messages_in
    core.handle(MessageReceived(sender, msg), 10.0)
    assert core.stats.messages_in == before + 1
    core.validate_state()
    core.handle(Ticked(), 11.0)
    core.validate_state()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arch=st.sampled_from(["centralized", "distributed"]), sender=senders, msg=hostile_ok)
def test_core_survives_hostile_messages(arch, sender, msg):
    core = _core(arch)
    _feed(core, sender, msg)
    if core.patches is not None:
        # a patch whose blob does not decode is rejected and counted; nothing foreign becomes private
        assert all(p[0] == 1 for p in core.patches.private)


@settings(max_examples=100, deadline=None)
@given(arch=st.sampled_from(["centralized", "distributed"]), msg=consistent_paths)
def test_core_survives_paths_with_nan_waypoints(arch, msg):
    _feed(_core(arch), 0 if arch == "centralized" else msg.target_id, msg)


def test_undecodable_patch_blob_is_counted():
    core = _core("distributed")
    core.handle(MessageReceived(2, PatchMsg(2, 0, 1.0, b"not a patch")), 1.0)
    assert core.patches.stats.rejected == 1 and not core.patches.public
    core.validate_state()


@settings(max_examples=50, deadline=None)
@given(arch=st.sampled_from(["centralized", "distributed"]), msg=mismatched_paths)
def test_core_rejects_paths_with_mismatched_lengths(arch, msg):
    _feed(_core(arch), 0 if arch == "centralized" else msg.target_id, msg)


# ---------------------------------------------------------------------------- well-formed patches on bad lattices
def _patch_blob(origin_W, offset=(1, 1, 1), voxel_m: float = TCFG.voxel_m) -> bytes:
    """A valid version-2 blob (checksum included) of a 2^3 patch with any lattice fields, however absurd."""
    sub = SubVolume(np.zeros(3, np.int64), voxel_m, np.zeros(3), TCFG.truncation_m,
                    np.full((2, 2, 2), 0.1, np.float32), np.ones((2, 2, 2), np.float32))
    body = bytearray(encode_patch(sub)[:-4])
    f = list(codec._HEADER_V2.unpack_from(body, 0))
    f[7:10] = [int(o) for o in offset]
    f[10:13] = [float(x) for x in origin_W]
    f[13] = float(voxel_m)
    codec._HEADER_V2.pack_into(body, 0, *f)
    return bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(origin=st.tuples(*(st.floats(allow_nan=True, allow_infinity=True)
                          | st.sampled_from([1e300, -4.6e18, 2.0 ** 40 * 0.25, 0.5 * TCFG.voxel_m]),) * 3),
       offset=st.tuples(*(st.sampled_from([-2 ** 63, 2 ** 63 - 1, 2 ** 41]) | st.integers(-3, 3),) * 3))
def test_patch_on_an_absurd_or_foreign_lattice_is_counted_and_dropped(origin, offset):
    """Valid checksum, absurd or off-lattice origin / offset: add_remote returns False, counts it, warns nothing.

    Oracle: a patch is accepted iff its origin is on the map's lattice (a multiple of the voxel within
    2^40 voxels of the world origin) and its offset within +-2^40; a rejected one leaves the map untouched.
    """
    v = TCFG.voxel_m
    admissible = [math.isfinite(x) and abs(x) <= 2.0 ** 40 * v for x in origin]
    frac = [abs(x / v - round(x / v)) if a else 1.0 for x, a in zip(origin, admissible)]
    assume(all(not 5e-5 < d < 1e-3 for d in frac))  # leave the map's rounding allowance out of the oracle
    on_lattice = all(a and d <= 5e-5 for a, d in zip(admissible, frac))
    in_range = all(abs(o) <= 2 ** 40 for o in offset)
    pm = PatchMap(1, TsdfMap(SPEC, TCFG), frames_per_patch=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ok = pm.add_remote((2, 0), _patch_blob(origin, offset))
    assert ok == (on_lattice and in_range)
    assert pm.stats.rejected == (0 if ok else 1) and (((2, 0) in pm.public) == ok)
    if not ok:
        assert pm.fused.weight.sum() == 0


def test_core_drops_an_off_lattice_patch_from_a_peer():
    core = _core("distributed")
    blob = _patch_blob((0.5 * TCFG.voxel_m, 0.0, 0.0))  # decodes fine: only the receiver can tell it is off-lattice
    assert decode_subvolume(blob).shape == (2, 2, 2)
    core.handle(MessageReceived(2, PatchMsg(2, 0, 1.0, blob)), 1.0)
    assert core.patches.stats.rejected == 1 and not core.patches.public
    core.validate_state()
