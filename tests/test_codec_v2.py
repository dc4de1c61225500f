"""Patch codec version 2 (``codec.encode_patch``): analytic bounds, hostile input, fusion equivalence.

Oracles
-------
* phi: every observed voxel decodes within ``step / 2`` of its value
  (``step = max(voxel / 256, truncation / 32767)``), plus one float32 ulp of
  the truncation for the float32 result; voxels at or above ``truncation -
  step / 2`` (free space at the cap) decode to exactly ``float32(truncation)``.
* weight: ``w -> 2^(round(64 log2 w) / 64)`` exactly, hence a relative error
  ``<= 2^(1/128) - 1`` (0.54 %); zero weights stay exactly zero.
* fusion: a map fused from decoded patches classifies (``W_th = 0.3``) like the
  map fused from the float patches except where the two bounds above allow a
  flip (``|phi| <= phi bound`` or ``|w - W_th| <= weight bound``), and its
  mesh vertices lie within 0.1 voxel of the float map's.
"""

from __future__ import annotations

import math
import struct
import tracemalloc
import warnings
import zlib

import numpy as np
import pytest
import trimesh
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from fleetscan.agent.mapping import codec
from fleetscan.agent.mapping.codec import decode_subvolume, encode_patch, encode_subvolume, phi_step_v2
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.mesh import extract_mesh
from fleetscan.agent.mapping.occupancy import voxel_states
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import SubVolume, TsdfMap
from fleetscan.common.config import CameraConfig, StereoNoiseConfig, TsdfConfig
from fleetscan.common.errors import DecodeError, InputDataError, LocalError
from fleetscan.common.geometry import camera_pose, yaw_pitch_from_direction
from fleetscan.sims.camera import DepthCamera

#: documented relative weight error of version 2, plus float32 rounding of the decoded weight
W_REL_BOUND = 2.0 ** (1.0 / 128.0) - 1.0
W_REL_TOL = W_REL_BOUND + 2.0 ** -22
PROPS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# field names of codec._HEADER_V2, in order
V2_FIELDS = ["magic", "version", "tsdf_code", "weight_code", "sx", "sy", "sz", "ox", "oy", "oz", "gx", "gy", "gz",
             "voxel", "trunc", "n_valid", "raw_len", "payload_len", "step", "w_steps", "n_near"]


# ---------------------------------------------------------------------------
# sub-volumes with a realistic mix of voxels


def _make_subvolume(shape, voxel_m, truncation_vox, offset, origin, fractions, seed) -> SubVolume:
    """Unobserved (w 0), free (phi = +trunc), surface band and edge-case voxels, weights 1e-3 .. 1e3.

    ``fractions`` = (unobserved, free, edge) shares; the rest is the surface band.
    """
    rng = np.random.default_rng(seed)
    trunc = voxel_m * truncation_vox
    step = phi_step_v2(voxel_m, trunc)
    n = int(np.prod(shape))
    p_unobs, p_free, p_edge = fractions
    kind = rng.choice(4, size=n, p=[p_unobs, p_free, p_edge, 1.0 - p_unobs - p_free - p_edge])
    # values where quantisation is most delicate: both ends of the band, zero, rounding ties, the cap threshold
    edges = np.array([-trunc, -trunc + 0.49 * step, -0.5 * step, 0.0, 0.5 * step, 1.5 * step, 3.5 * step,
                      trunc - 0.501 * step, trunc - 0.5 * step, trunc - 0.499 * step, trunc - 0.99 * step,
                      trunc - 1.49 * step, trunc])
    phi = np.where(kind == 3, rng.uniform(-trunc, trunc, n), trunc)
    phi = np.where(kind == 2, edges[rng.integers(0, edges.size, n)], phi)
    w = 10.0 ** rng.uniform(-3.0, 3.0, n)
    w[rng.random(n) < 0.05] = rng.choice([1e-3, 1e3, 0.3, 1.0], size=1)
    w[kind == 0] = 0.0
    return SubVolume(np.asarray(offset, np.int64), voxel_m, np.asarray(origin, np.float64), trunc,
                     phi.astype(np.float32).reshape(shape), w.astype(np.float32).reshape(shape))


@st.composite
def subvolumes(draw) -> SubVolume:
    shape = draw(st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)))
    voxel_m = draw(st.sampled_from([0.05, 0.1, 0.2, 0.3]) | st.floats(0.01, 1.0))
    # integer ratios (the config default 3) and arbitrary ones (trunc / step not an integer), plus huge
    # truncations where the step becomes trunc / 32767
    truncation_vox = draw(st.sampled_from([1.0, 2.0, 3.0, 4.0]) | st.floats(1.0, 8.0) | st.floats(128.0, 400.0))
    offset = draw(st.tuples(*(st.integers(-10 ** 6, 10 ** 6),) * 3))
    origin = draw(st.tuples(*(st.floats(-1e3, 1e3),) * 3))
    p_unobs = draw(st.sampled_from([0.0, 0.3, 0.6, 1.0]))
    p_free = draw(st.sampled_from([0.0, 0.4, 0.75])) * (1.0 - p_unobs)
    p_edge = draw(st.sampled_from([0.0, 0.3])) * (1.0 - p_unobs - p_free)
    return _make_subvolume(shape, voxel_m, truncation_vox, offset, origin, (p_unobs, p_free, p_edge),
                           draw(st.integers(0, 2 ** 32 - 1)))


def _tight_box(valid: np.ndarray):
    idx = np.argwhere(valid)
    return idx.min(axis=0), idx.max(axis=0) + 1


def _embed(out: SubVolume, sub: SubVolume):
    """The decoded (tight-box) arrays placed back into the original box, (+trunc, 0) elsewhere."""
    tsdf = np.full(sub.shape, np.float32(sub.truncation_m))
    weight = np.zeros(sub.shape, np.float32)
    lo = out.offset_index - sub.offset_index
    sl = tuple(slice(int(a), int(a + n)) for a, n in zip(lo, out.shape))
    tsdf[sl] = out.tsdf
    weight[sl] = out.weight
    return tsdf, weight


def _check_metadata(out: SubVolume, sub: SubVolume) -> None:
    valid = sub.weight > 0
    if valid.any():
        lo, hi = _tight_box(valid)
        assert out.shape == tuple((hi - lo).tolist())
        np.testing.assert_array_equal(out.offset_index, sub.offset_index + lo)
    else:
        assert out.shape == (0, 0, 0)
    assert out.voxel_m == sub.voxel_m and out.truncation_m == sub.truncation_m
    np.testing.assert_array_equal(out.origin_W, sub.origin_W)


def _check_v2_bounds(out: SubVolume, sub: SubVolume) -> None:
    _check_metadata(out, sub)
    tsdf, weight = _embed(out, sub)
    trunc = sub.truncation_m
    step = phi_step_v2(sub.voxel_m, trunc)
    valid = sub.weight > 0
    # zero weights stay exactly zero (with the initial +trunc); nothing else becomes zero
    np.testing.assert_array_equal(weight > 0, valid)
    assert np.all(weight[~valid] == 0.0) and np.all(tsdf[~valid] == np.float32(trunc))
    phi = sub.tsdf[valid].astype(np.float64)
    dec = tsdf[valid].astype(np.float64)
    assert np.abs(dec - phi).max(initial=0.0) <= step / 2 + float(np.spacing(np.float32(trunc)))
    capped = phi >= trunc - step / 2
    assert np.all(dec[capped] == np.float32(trunc))  # free space decodes to exactly +truncation
    assert np.all(np.abs(dec) <= np.float32(trunc))
    w = sub.weight[valid].astype(np.float64)
    w_dec = weight[valid].astype(np.float64)
    assert np.abs(w_dec / w - 1.0).max(initial=0.0) <= W_REL_TOL
    # and exactly the documented code: 2^(round(64 log2 w) / 64)
    expected = np.exp2(np.rint(np.log2(w) * codec.W_STEPS_PER_OCTAVE) / codec.W_STEPS_PER_OCTAVE)
    np.testing.assert_array_equal(w_dec, expected.astype(np.float32))


# ---------------------------------------------------------------------------
# 1. round trip against the analytic bounds


@PROPS
@given(subvolumes())
def test_v2_round_trip_bounds(sub):
    blob = encode_patch(sub)
    assert struct.unpack_from("<H", blob, 4)[0] == codec.VERSION_2
    _check_v2_bounds(decode_subvolume(blob), sub)


@pytest.mark.parametrize("truncation_vox", [3.0, 2.7, 1.001, 2.5019, 8.0 / 3.0])
def test_v2_phi_sweep_across_the_cap(truncation_vox):
    """A dense sweep of phi over the last two steps below truncation and around zero.

    With ``truncation / step`` not an integer (2.7 voxels: 691.2 steps) the first encoder
    capped everything at ``q == round(trunc / step)``, i.e. up to 0.99 step below truncation.
    """
    voxel_m = 0.1
    trunc = voxel_m * truncation_vox
    step = phi_step_v2(voxel_m, trunc)
    phi = np.concatenate([np.linspace(trunc - 2.0 * step, trunc, 1201), np.linspace(-2.0 * step, 2.0 * step, 801),
                          np.linspace(-trunc, -trunc + 2.0 * step, 401)])
    n = phi.size
    sub = SubVolume(np.zeros(3, np.int64), voxel_m, np.zeros(3), trunc, phi.astype(np.float32).reshape(1, 1, n),
                    np.full((1, 1, n), 0.5, np.float32))
    _check_v2_bounds(decode_subvolume(encode_patch(sub)), sub)


def test_v2_weight_codes_over_the_whole_range_with_gaps():
    """Every code of +-24 octaves, interleaved with unobserved voxels so that every predictor path runs
    (previous along z, else along y, else 0), extreme residuals (-24 -> +24 octaves) and clamping."""
    codes = np.arange(-codec._W_CODE_MAX, codec._W_CODE_MAX + 1)
    rng = np.random.default_rng(7)
    w = np.exp2(codes / codec.W_STEPS_PER_OCTAVE)
    w = np.concatenate([w, rng.permutation(w), [2.0 ** -24, 2.0 ** 24, 2.0 ** -24, 2.0 ** 24]])
    shape = (3, 41, 80)
    n = int(np.prod(shape))
    dense = np.zeros(n)
    slots = np.sort(rng.choice(n, size=w.size, replace=False))
    dense[slots] = w
    dense = dense.reshape(shape)
    dense[0, 0, :4] = [2.0 ** -24, 2.0 ** 24, 2.0 ** -24, 2.0 ** 24]  # residuals of +-48 octaves in a row
    sub = SubVolume(np.array([5, -3, 2]), 0.2, np.array([1.0, 2.0, 3.0]), 0.6,
                    np.full(shape, 0.1, np.float32), dense.astype(np.float32))
    out = decode_subvolume(encode_patch(sub))
    _check_v2_bounds(out, sub)
    _, weight = _embed(out, sub)
    np.testing.assert_array_equal(weight, sub.weight)  # representable weights are exact
    # outside +-24 octaves the weight is clamped, not wrapped
    far = SubVolume(np.zeros(3, np.int64), 0.2, np.zeros(3), 0.6, np.zeros((1, 1, 2), np.float32),
                    np.array([[[1e-12, 1e12]]], np.float32))
    np.testing.assert_array_equal(decode_subvolume(encode_patch(far)).weight.ravel(), [2.0 ** -24, 2.0 ** 24])


def test_encoders_refuse_absurd_lattices_and_accept_the_bound():
    arrays = (np.zeros((2, 1, 1), np.float32), np.ones((2, 1, 1), np.float32))
    v = 0.25  # power of two: MAX_LATTICE_INDEX * v is exact
    edge = codec.MAX_LATTICE_INDEX * v
    for origin, offset in [((1e300, 0.0, 0.0), (0, 0, 0)), ((0.0, np.nextafter(edge, np.inf), 0.0), (0, 0, 0)),
                           ((0.0, 0.0, -4.6e18), (0, 0, 0)), ((0.0, 0.0, 0.0), (0, 0, 2 ** 40 + 1)),
                           ((0.0, 0.0, 0.0), (-2 ** 63, 0, 0))]:
        sub = SubVolume(np.asarray(offset, np.int64), v, np.asarray(origin), 3 * v, *arrays)
        for version in (1, 2):
            with pytest.raises(InputDataError, match="cannot be encoded"):
                encode_subvolume(sub, version=version)
    # exactly at the bound: encodes, decodes, and lattice_offset's int64 arithmetic is exact
    sub = SubVolume(np.array([-codec.MAX_LATTICE_INDEX, 0, codec.MAX_LATTICE_INDEX]), v,
                    np.array([edge, -edge, 0.0]), 3 * v, *arrays)
    for version in (1, 2):
        out = decode_subvolume(encode_subvolume(sub, version=version))
        np.testing.assert_array_equal(out.origin_W, sub.origin_W)
        m = TsdfMap(GridSpec((0.0, 0.0, 0.0), v, (4, 4, 4)), TsdfConfig(voxel_m=v))
        np.testing.assert_array_equal(m.lattice_offset(out), [0, -codec.MAX_LATTICE_INDEX, codec.MAX_LATTICE_INDEX])
        assert m.fuse(out).empty


def test_v2_empty_and_rejected_inputs():
    empty = SubVolume(np.array([3, 4, 5]), 0.3, np.zeros(3), 0.9, np.full((2, 2, 2), 0.9, np.float32),
                      np.zeros((2, 2, 2), np.float32))
    out = decode_subvolume(encode_patch(empty))
    assert out.shape == (0, 0, 0) and out.n_observed == 0
    assert TsdfMap(GridSpec((0.0, 0.0, 0.0), 0.3, (4, 4, 4)), TsdfConfig()).fuse(out).empty
    bad = np.full((2, 2, 2), 0.1, np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputDataError):
        encode_patch(SubVolume(np.zeros(3, np.int64), 0.3, np.zeros(3), 0.9, bad, np.ones((2, 2, 2), np.float32)))
    with pytest.raises(LocalError):
        encode_patch("not a sub-volume")
    with pytest.raises(LocalError):
        encode_subvolume(empty, version=3)


# ---------------------------------------------------------------------------
# 2. version 1 still decodes; malformed input raises DecodeError and nothing else


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(subvolumes(), st.sampled_from([(codec.TSDF_INT16, 32767), (codec.TSDF_INT8, 127)]))
def test_v1_blobs_still_decode(sub, code):
    tsdf_code, qmax = code
    blob = encode_subvolume(sub, tsdf_code=tsdf_code, version=1)
    assert struct.unpack_from("<H", blob, 4)[0] == codec.VERSION
    out = decode_subvolume(blob)
    _check_metadata(out, sub)
    tsdf, weight = _embed(out, sub)
    valid = sub.weight > 0
    np.testing.assert_array_equal(weight > 0, valid)
    trunc = sub.truncation_m
    err = np.abs(tsdf[valid].astype(np.float64) - sub.tsdf[valid])
    assert err.max(initial=0.0) <= trunc / (2 * qmax) + float(np.spacing(np.float32(trunc)))
    rel = np.abs(weight[valid].astype(np.float64) / sub.weight[valid] - 1.0)
    assert rel.max(initial=0.0) <= 2.0 ** (codec.LOG_STEP / 2) - 1.0 + 2.0 ** -22
    # version 2 through the generic entry point decodes to the same sub-volume as encode_patch
    a = decode_subvolume(encode_subvolume(sub, version=2))
    b = decode_subvolume(encode_patch(sub))
    np.testing.assert_array_equal(a.tsdf, b.tsdf)
    np.testing.assert_array_equal(a.weight, b.weight)


@pytest.fixture(scope="module")
def sample() -> SubVolume:
    """A small realistic sub-volume (its blob is < 11 kB, where CRC-32 catches every <= 3-bit error)."""
    return _make_subvolume((7, 6, 9), 0.1, 3.0, (10, -4, 3), (0.5, -1.0, 0.0), (0.3, 0.45, 0.05), seed=11)


@pytest.fixture(scope="module")
def blob(sample) -> bytes:
    data = encode_patch(sample)
    assert len(data) < 11000
    return data


def _reseal(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def _fields(blob: bytes) -> dict:
    return dict(zip(V2_FIELDS, codec._HEADER_V2.unpack_from(blob, 0)))


def _rebuild(blob: bytes, payload: bytes | None = None, **changes) -> bytes:
    """The blob with header fields changed (and a new payload), with a valid checksum."""
    f = _fields(blob)
    if payload is None:
        payload = blob[codec.HEADER_BYTES_V2:-4]
    else:
        f["payload_len"] = len(payload)
    f.update(changes)
    return _reseal(codec._HEADER_V2.pack(*(f[k] for k in V2_FIELDS)) + payload)


def _raw(blob: bytes) -> bytes:
    return zstandard.ZstdDecompressor().decompress(blob[codec.HEADER_BYTES_V2:-4])


def _with_raw(blob: bytes, raw: bytes, **changes) -> bytes:
    return _rebuild(blob, zstandard.ZstdCompressor().compress(raw), raw_len=len(raw), **changes)


def _receiver(sub: SubVolume) -> TsdfMap:
    """A small map on ``sub``'s lattice (voxel, truncation, origin), as a peer of its sender would hold."""
    v = sub.voxel_m
    return TsdfMap(GridSpec(tuple(sub.origin_W.tolist()), v, (4, 4, 4)),
                   TsdfConfig(voxel_m=v, truncation_vox=sub.truncation_m / v))


def _decode_or_decode_error(data: bytes, receiver: TsdfMap | None = None) -> SubVolume | None:
    """Decode; DecodeError is fine, any other exception fails the test. A decoded result must be sane.

    A decoded result is also fused into ``receiver`` (a map on the sample's lattice): the only error
    fusion may raise is InputDataError (another lattice), and no warning may escape either step.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            out = decode_subvolume(data)
        except DecodeError:
            return None
        assert isinstance(out, SubVolume)
        t = out.truncation_m
        assert np.all(np.isfinite(out.tsdf)) and np.all(np.abs(out.tsdf) <= np.float32(t))
        w = out.weight
        assert np.all((w == 0) | ((w >= np.float32(2.0 ** -24)) & (w <= np.float32(2.0 ** 24))))
        assert np.all(out.tsdf[w == 0] == np.float32(t))
        assert np.all(np.abs(out.origin_W) <= codec.MAX_LATTICE_INDEX * out.voxel_m)
        assert np.all(np.abs(out.offset_index) <= codec.MAX_LATTICE_INDEX)
        if receiver is not None:
            try:
                receiver.copy().fuse(out)
            except InputDataError:
                pass
    return out


def test_crafting_helpers_are_faithful(sample, blob):
    out = decode_subvolume(_rebuild(blob))
    _check_v2_bounds(out, sample)
    _check_v2_bounds(decode_subvolume(_with_raw(blob, _raw(blob))), sample)


def test_every_prefix_and_extension_fails(blob):
    for n in range(len(blob)):
        with pytest.raises(DecodeError):
            decode_subvolume(blob[:n])
    for extra in (b"\0", b"\0" * 4, blob[-4:]):
        with pytest.raises(DecodeError):
            decode_subvolume(blob + extra)


@FUZZ
@given(st.data())
def test_bit_flips_fail_the_checksum(blob, data):
    bits = data.draw(st.lists(st.integers(0, 8 * len(blob) - 1), min_size=1, max_size=3, unique=True))
    flipped = bytearray(blob)
    for b in bits:
        flipped[b // 8] ^= 1 << (b % 8)
    with pytest.raises(DecodeError):
        decode_subvolume(bytes(flipped))


def _mutate(raw: bytes, data) -> bytes:
    out = bytearray(raw)
    mode = data.draw(st.sampled_from(["set", "truncate", "splice", "extend", "delete"]))
    if mode == "set" and out:
        for _ in range(data.draw(st.integers(1, 16))):
            out[data.draw(st.integers(0, len(out) - 1))] = data.draw(st.integers(0, 255))
    elif mode == "truncate":
        out = out[:data.draw(st.integers(0, len(out)))]
    elif mode == "splice":
        i = data.draw(st.integers(0, len(out)))
        out[i:i] = data.draw(st.binary(min_size=1, max_size=64))
    elif mode == "extend":
        out += data.draw(st.binary(min_size=1, max_size=64))
    elif out:
        i = data.draw(st.integers(0, len(out) - 1))
        del out[i:i + data.draw(st.integers(1, 64))]
    return bytes(out)


@FUZZ
@given(st.data())
def test_random_mutations_raise_only_decode_error(blob, data):
    """Mutated blobs, with the stale checksum (must fail) or a recomputed one (must fail cleanly or decode sanely)."""
    mutated = _mutate(blob, data)
    if data.draw(st.booleans()):
        if mutated != blob:
            with pytest.raises(DecodeError):
                decode_subvolume(mutated)
    elif len(mutated) >= 4:
        _decode_or_decode_error(_reseal(mutated[:-4]))


hostile_ints = st.sampled_from([0, 1, 2, 7, 255, 2 ** 15, 2 ** 16 - 1, 2 ** 31, 2 ** 32 - 1]) | st.integers(0, 300)
hostile_floats = st.sampled_from([0.0, -0.0, -1.0, 1e-300, 5e-324, 1e300, math.inf, -math.inf, math.nan]) \
    | st.floats(-10.0, 10.0)
_UNSIGNED_MAX = {"version": 2 ** 16 - 1, "tsdf_code": 255, "weight_code": 255, "w_steps": 2 ** 16 - 1,
                 "sx": 2 ** 32 - 1, "sy": 2 ** 32 - 1, "sz": 2 ** 32 - 1}


@FUZZ
@given(st.data())
def test_hostile_header_fields_with_valid_checksum(blob, data):
    f = _fields(blob)
    name = data.draw(st.sampled_from(V2_FIELDS[1:]))
    if isinstance(f[name], float):
        value = data.draw(hostile_floats)
    elif name in ("ox", "oy", "oz"):
        value = data.draw(st.sampled_from([-2 ** 63, 2 ** 63 - 1, 2 ** 40 + 1, -(2 ** 41)]) | st.integers(-50, 50))
    else:
        value = min(data.draw(hostile_ints | st.integers(f[name] - 3, f[name] + 3).filter(lambda v: v >= 0)),
                    _UNSIGNED_MAX.get(name, 2 ** 64 - 1))
    _decode_or_decode_error(_rebuild(blob, **{name: value}), _receiver(decode_subvolume(blob)))


#: origin coordinates in metres: every float64 (inf and NaN included), values at and around the codec's
#: bound for the sample's 0.1 m voxel, and small ones
absurd_origins = st.floats(allow_nan=True, allow_infinity=True) \
    | st.sampled_from([2.0 ** 40 * 0.1, np.nextafter(2.0 ** 40 * 0.1, np.inf), -2.0 ** 40 * 0.1,
                       9.3e17, 4.6e18, 1e300, -1e300, 5e-324]) | st.floats(-1e3, 1e3)


@FUZZ
@given(st.data())
def test_absurd_origins_decode_error_or_clean_fusion(blob, data):
    """Origins overflowing int32 / int64 voxel indices, or non-finite, never reach the fusion arithmetic."""
    f = _fields(blob)
    origin = [data.draw(absurd_origins) for _ in range(3)]
    crafted = _rebuild(blob, gx=origin[0], gy=origin[1], gz=origin[2])
    receiver = _receiver(decode_subvolume(blob))
    out = _decode_or_decode_error(crafted, receiver)
    bound = codec.MAX_LATTICE_INDEX * f["voxel"]
    admissible = all(math.isfinite(x) and abs(x) <= bound for x in origin)
    assert (out is not None) == admissible
    if out is not None:
        np.testing.assert_array_equal(out.origin_W, origin)


@FUZZ
@given(st.data())
def test_hostile_payload_contents_with_valid_checksum(blob, data):
    """Bitmaps, phi codes and weight residuals mutated inside a well-formed zstd frame with matching lengths."""
    raw = bytearray(_raw(blob))
    for _ in range(data.draw(st.integers(1, 8))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    _decode_or_decode_error(_with_raw(blob, bytes(raw)))


def _sections(blob: bytes) -> dict:
    f = _fields(blob)
    n_vox = f["sx"] * f["sy"] * f["sz"]
    a = (n_vox + 7) // 8
    b = a + (f["n_valid"] + 7) // 8
    c = b + 2 * f["n_near"]
    return {"bitmap": (0, a), "cap": (a, b), "near": (b, c), "resid": (c, c + 2 * f["n_valid"])}


def _shuffled_i2(values: np.ndarray) -> bytes:
    return codec._shuffle(np.asarray(values, "<i2"))


def test_crafted_blobs_raise_decode_error(blob):
    f = _fields(blob)
    raw = _raw(blob)
    sec = _sections(blob)
    n_valid, n_near = f["n_valid"], f["n_near"]
    qmax = int(round(f["trunc"] / f["step"]))
    near_lo, near_hi = sec["near"]
    res_lo, res_hi = sec["resid"]
    cases = {
        **{f"version {v}": _rebuild(blob, version=v) for v in (0, 3, 7, 2 ** 16 - 1)},
        "version 1 header on a v2 body": _rebuild(blob, version=1),
        "bad magic": _rebuild(blob, magic=b"FSTW"),
        "tsdf code": _rebuild(blob, tsdf_code=codec.TSDF_INT16),
        "weight code": _rebuild(blob, weight_code=codec.WEIGHT_LOGU16),
        "weight steps": _rebuild(blob, w_steps=32),
        "n_near > n_valid": _rebuild(blob, n_near=n_valid + 1),
        "n_valid > n_voxels": _rebuild(blob, n_valid=f["sx"] * f["sy"] * f["sz"] + 1),
        "n_valid 0 in a non-empty box": _rebuild(blob, n_valid=0, n_near=0),
        "step 0": _rebuild(blob, step=0.0),
        "step nan": _rebuild(blob, step=math.nan),
        "step too fine for int16": _rebuild(blob, step=f["trunc"] / 40000.0),
        "truncation inf": _rebuild(blob, trunc=math.inf),
        "origin nan": _rebuild(blob, gy=math.nan),
        "origin -inf": _rebuild(blob, gz=-math.inf),
        "origin 1e300 (overflowed the int64 shift of the fusion)": _rebuild(blob, gx=1e300),
        "origin -1e300": _rebuild(blob, gy=-1e300),
        "origin 2^63 voxels out": _rebuild(blob, gx=2.0 ** 63 * f["voxel"]),
        "origin just past 2^40 voxels": _rebuild(blob, gz=np.nextafter(2.0 ** 40 * f["voxel"], np.inf)),
        "voxel so fine the origin is 1e297 voxels out": _rebuild(blob, voxel=1e-300),
        "absurd offset": _rebuild(blob, ox=2 ** 62),
        "offset INT64_MIN (|INT64_MIN| < 0)": _rebuild(blob, oy=-2 ** 63),
        "offset -2^40 - 1": _rebuild(blob, oz=-2 ** 40 - 1),
        "absurd shape": _rebuild(blob, sx=2 ** 32 - 1, sy=2 ** 32 - 1, sz=2 ** 32 - 1),
        "raw_len + 1": _rebuild(blob, raw_len=f["raw_len"] + 1),
        "raw_len huge": _rebuild(blob, raw_len=2 ** 64 - 1),
        "payload_len - 1": _rebuild(blob, payload_len=f["payload_len"] - 1),
        "payload_len huge": _rebuild(blob, payload_len=2 ** 64 - 1),
        "not zstd": _rebuild(blob, b"definitely not a zstd frame" * 3),
        "validity bitmap emptied": _with_raw(blob, bytes(sec["bitmap"][1]) + raw[sec["bitmap"][1]:]),
        "cap bitmap disagrees with n_near": _with_raw(blob, raw[:sec["cap"][0]] + b"\xff" * (sec["cap"][1]
                                                                                          - sec["cap"][0])
                                                      + raw[sec["cap"][1]:]),
        "phi code above the cap": _with_raw(blob, raw[:near_lo] + _shuffled_i2(np.full(n_near, qmax + 1))
                                            + raw[near_hi:]),
        "phi code below -cap": _with_raw(blob, raw[:near_lo] + _shuffled_i2(np.full(n_near, -qmax - 1))
                                         + raw[near_hi:]),
        "weight residuals run away": _with_raw(blob, raw[:res_lo] + _shuffled_i2(np.full(n_valid, 300))
                                               + raw[res_hi:]),
        "weight residual out of range": _with_raw(blob, raw[:res_lo] + _shuffled_i2(np.full(n_valid, 2 ** 15 - 1))
                                                  + raw[res_hi:]),
    }
    assert n_near > 0 and n_valid > n_near  # the sample exercises both phi paths
    for what, data in cases.items():
        with pytest.raises(DecodeError):
            decode_subvolume(data)
        assert what  # (names the failing case in the traceback)
    with pytest.raises(DecodeError):
        decode_subvolume(blob, max_voxels=f["sx"] * f["sy"] * f["sz"] - 1)
    with pytest.raises(DecodeError):
        decode_subvolume(12345)


def _zero_frame(n_bytes: int) -> bytes:
    """A zstd frame of ``n_bytes`` zeros, built in 1 MB chunks (the test itself never holds the whole)."""
    comp = zstandard.ZstdCompressor(level=1).compressobj()
    chunk = bytes(1 << 20)
    parts = [comp.compress(chunk) for _ in range(n_bytes >> 20)]
    return b"".join(parts) + comp.flush()


def _peak_python_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_decompression_bomb_and_oversized_declarations_are_refused_without_allocating(blob):
    # 64 MB of zeros behind a header whose box holds < 1 kB: refused after raw_len + 1 bytes
    bomb = _rebuild(blob, _zero_frame(64 << 20))

    def decode_bomb():
        with pytest.raises(DecodeError, match="more than"):
            decode_subvolume(bomb)

    assert _peak_python_bytes(decode_bomb) < 4 << 20
    # a header announcing the largest admissible box (64 M voxels, raw_len 272 MB, consistent) over the
    # small real payload: refused when the payload runs short, nothing of the announced size is allocated
    n = codec.DEFAULT_MAX_VOXELS
    big = _rebuild(blob, sx=n, sy=1, sz=1, n_valid=n, n_near=n, raw_len=codec._expected_raw_len_v2(n, n, n))

    def decode_big():
        with pytest.raises(DecodeError, match="decompresses to"):
            decode_subvolume(big)

    assert _peak_python_bytes(decode_big) < 4 << 20  # (it was 285 MB before reads were chunked)
    # one voxel more than the limit: refused from the header alone
    with pytest.raises(DecodeError, match="exceeds the limit"):
        decode_subvolume(_rebuild(blob, sx=n + 1, sy=1, sz=1, n_valid=1, n_near=0))


# ---------------------------------------------------------------------------
# 3. fusion equivalence on a rendered scene (a box on a ground plane)


VOXEL_M = 0.1
W_TH = 0.3
CAM = CameraConfig(hfov_deg=90.0, vfov_deg=60.0, focal_px=40.0, min_range_m=0.5, max_range_m=8.0)
NOISE = StereoNoiseConfig(enabled=True, disparity_error_px=0.05)


def _scene() -> trimesh.Trimesh:
    ground = trimesh.creation.box(extents=(12.0, 12.0, 0.2))
    ground.apply_translation((0.0, 0.0, -0.1))
    box = trimesh.creation.box(extents=(1.4, 1.0, 1.2))
    box.apply_transform(trimesh.transformations.rotation_matrix(math.radians(20.0), (0, 0, 1)))
    box.apply_translation((0.2, -0.1, 0.6))
    return trimesh.util.concatenate([ground, box])


def _poses(angles_deg) -> list[np.ndarray]:
    poses = []
    for k, a in enumerate(angles_deg):
        p = np.array([3.0 * math.cos(math.radians(a)), 3.0 * math.sin(math.radians(a)), 1.4 + 0.15 * (k % 3)])
        yaw, pitch = yaw_pitch_from_direction(np.array([0.0, 0.0, 0.5]) - p)
        poses.append(camera_pose(p, yaw, pitch))
    return poses


@pytest.fixture(scope="module")
def fused_maps():
    """Two robots, 6 frames each, 2 frames per patch; returns (raw-float fusion, v2 fusion, PatchMaps)."""
    template = TsdfMap(GridSpec.covering((-3.6, -3.6, -0.4), (3.6, 3.6, 2.4), VOXEL_M), TsdfConfig(voxel_m=VOXEL_M,
                                                                                                  w_th=W_TH))
    camera = DepthCamera(_scene(), CAM, NOISE)
    rng = np.random.default_rng(2024)
    robots = {1: _poses(range(0, 180, 30)), 2: _poses(range(150, 330, 30))}
    raw_map, v2_map = template.copy(), template.copy()
    pms = {rid: PatchMap(rid, template, frames_per_patch=2) for rid in robots}
    blobs = {}
    for rid, poses in robots.items():
        cur = TsdfMap(template.spec, template.config)
        for k, T in enumerate(poses):
            depth = camera.render(T, rng)
            cur.integrate(depth, CAM.intrinsics, T, CAM.max_range_m)
            closed = pms[rid].integrate(depth, CAM.intrinsics, T, CAM.max_range_m)
            if k % 2 == 1:
                lo, hi = cur.observed_bounds()
                sub = cur.extract(lo, hi)
                cur.reset()
                raw_map.fuse(sub)
                v2_map.fuse(decode_subvolume(encode_patch(sub)))
                assert closed is not None
                blobs[closed.patch_id] = closed.blob
    for rid, pm in pms.items():
        for pid, data in blobs.items():
            if pid[0] != rid:
                assert pm.add_remote(pid, data)
    return raw_map, v2_map, pms


def test_patch_map_fuses_what_the_codec_decodes(fused_maps):
    raw_map, v2_map, pms = fused_maps
    for pm in pms.values():
        assert pm.stats.patches_closed == 3 and pm.stats.patches_received == 3
        np.testing.assert_array_equal(pm.fused.weight > 0, v2_map.weight > 0)
        np.testing.assert_allclose(pm.fused.weight, v2_map.weight, rtol=1e-5)
        np.testing.assert_allclose(pm.fused.tsdf, v2_map.tsdf, atol=1e-5)


def test_fused_classification_matches_float_patches(fused_maps):
    raw_map, v2_map, _ = fused_maps
    s_raw = voxel_states(raw_map.tsdf, raw_map.weight, W_TH)
    s_v2 = voxel_states(v2_map.tsdf, v2_map.weight, W_TH)
    differ = s_raw != s_v2
    assert (s_raw != 0).mean() > 0.3  # the scene observes a good part of the grid
    assert differ.mean() <= 1e-3
    # every disagreement is one the codec's bounds allow: a weight within the relative bound of W_th, or a
    # distance within the phi bound of 0 (step / 2 per patch, plus the weighted mean's sensitivity to
    # weights off by W_REL_BOUND: at most 2 trunc * 2 W_REL_BOUND / (1 - W_REL_BOUND))
    trunc = raw_map.truncation_m
    phi_bound = phi_step_v2(VOXEL_M, trunc) / 2 + 4.0 * trunc * W_REL_BOUND / (1.0 - W_REL_BOUND) + 1e-6
    w = raw_map.weight[differ].astype(np.float64)
    near_w_th = np.abs(w - W_TH) <= W_REL_TOL * np.maximum(w, W_TH)
    near_zero = np.abs(raw_map.tsdf[differ]) <= phi_bound
    assert np.all(near_w_th | near_zero)
    np.testing.assert_array_equal(raw_map.weight > 0, v2_map.weight > 0)
    observed = raw_map.weight > 0
    assert np.abs(v2_map.tsdf - raw_map.tsdf)[observed].max() <= phi_bound
    assert np.abs(v2_map.weight[observed] / raw_map.weight[observed] - 1.0).max() <= W_REL_TOL


def test_fused_mesh_matches_float_patches(fused_maps):
    raw_map, v2_map, _ = fused_maps
    m_raw, m_v2 = extract_mesh(raw_map), extract_mesh(v2_map)
    assert len(m_raw.faces) > 1000
    assert abs(len(m_v2.vertices) - len(m_raw.vertices)) <= 1e-3 * len(m_raw.vertices) + 2
    d_v2_to_raw, _ = cKDTree(m_raw.vertices).query(m_v2.vertices)
    d_raw_to_v2, _ = cKDTree(m_v2.vertices).query(m_raw.vertices)
    assert max(d_v2_to_raw.max(), d_raw_to_v2.max()) < 0.1 * VOXEL_M
