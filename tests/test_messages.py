"""Message codec: PathMsg's known-free flags (version 2), byte-shuffled arrays (version 3)."""

import dataclasses

import msgpack
import numpy as np
import pytest
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetscan.common.errors import DecodeError
from fleetscan.common.messages import MAGIC, READABLE_VERSIONS, VERSION, DepthFrameMsg, PathMsg, decode, encode

KEY = "scene-0"


def path_msg(known=None) -> PathMsg:
    wps = np.array([[0.0, 0.0, 2.0], [3.0, 0.0, 2.0], [3.0, 4.0, 2.0]])
    return PathMsg(1, 7, 2.5, wps, np.array([-1, -1, 12], np.int64), np.array([0.0, 0.0, 1.5]),
                   np.array([0.0, 6.0, 15.0]), known)


def test_known_free_flags_round_trip():
    msg = path_msg(np.array([True, False, True]))
    sender, out = decode(encode(msg, KEY, 0), KEY, {0, 1})
    assert sender == 0
    assert out.segment_known_free.dtype == np.bool_
    np.testing.assert_array_equal(out.segment_known_free, [True, False, True])
    np.testing.assert_array_equal(out.waypoints_W, msg.waypoints_W)


def test_flags_default_to_not_known():
    msg = path_msg()
    np.testing.assert_array_equal(msg.segment_known_free, np.zeros(3, bool))
    _, out = decode(encode(msg, KEY, 0), KEY)
    np.testing.assert_array_equal(out.segment_known_free, np.zeros(3, bool))


def test_a_version_1_path_is_refused():
    assert VERSION == 3 and 1 not in READABLE_VERSIONS
    top = msgpack.unpackb(encode(path_msg(), KEY, 0), raw=False)
    top[1] = 1
    top[5] = top[5][:-1]  # the version-1 body had no flags
    with pytest.raises(DecodeError, match="version"):
        decode(msgpack.packb(top, use_bin_type=True), KEY)
    assert top[0] == MAGIC


def depth_msg(depth: np.ndarray) -> DepthFrameMsg:
    return DepthFrameMsg(2, 5, 1.0, np.eye(4), depth, 376.0, 8.0)


def noisy_depth(seed: int = 0) -> np.ndarray:
    """(120, 160) float16 planes with stereo-like noise, a NaN hole and an out-of-range band."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0.0, 1.0, 160)[None, :]
    v = np.linspace(0.0, 1.0, 120)[:, None]
    z = 3.0 + 4.0 * u + 1.5 * v
    z = z + rng.normal(size=z.shape) * 0.1 / (376 * 0.11) * z ** 2
    z[:20] = np.inf
    z[50:60, 70:90] = np.nan
    return z.astype(np.float16)


@pytest.mark.parametrize("dtype", ["f2", "f4", "f8", "i2", "i4", "i8", "u2", "u4", "u8", "i1", "u1", "b1"])
def test_every_dtype_round_trips_bit_for_bit(dtype):
    rng = np.random.default_rng(1)
    a = (rng.normal(size=(37, 11)) * 50).astype(dtype)
    # a depth frame carries any dtype through the generic array codec
    _, out = decode(encode(depth_msg(a), KEY, 0), KEY)
    assert out.depth_m.dtype == a.dtype and out.depth_m.shape == a.shape
    assert out.depth_m.tobytes() == a.tobytes()


def test_depth_frames_are_shuffled_and_smaller_than_plain_zstd():
    depth = noisy_depth()
    top = msgpack.unpackb(encode(depth_msg(depth), KEY, 0), raw=False)
    field = top[5][4]
    assert field[0] == "nd" and field[3] == 2  # codec 2: zstd of the shuffled bytes
    plain = zstandard.ZstdCompressor(level=3).compress(depth.tobytes())
    assert len(field[4]) < 0.9 * len(plain)
    _, out = decode(encode(depth_msg(depth), KEY, 0), KEY)
    assert out.depth_m.tobytes() == depth.tobytes()  # NaN and inf included


def test_big_endian_arrays_travel_as_little_endian_values():
    a = np.arange(200, dtype=">f4").reshape(20, 10)
    _, out = decode(encode(depth_msg(a), KEY, 0), KEY)
    np.testing.assert_array_equal(out.depth_m, a)


def test_a_version_2_payload_still_decodes():
    # version 2 had the codecs False / True only: recordings made with it replay
    depth = noisy_depth(3)
    msg = depth_msg(depth)
    top = msgpack.unpackb(encode(msg, KEY, 0), raw=False)
    top[1] = 2
    # every array as version 2 wrote it: zstd 3 of the raw bytes above 128 bytes, else raw
    for i, f in enumerate(dataclasses.fields(msg)):
        value = getattr(msg, f.name)
        if isinstance(value, np.ndarray):
            raw = value.tobytes()
            packed = zstandard.ZstdCompressor(level=3).compress(raw)
            top[5][i] = ["nd", value.dtype.str[1:], list(value.shape), *((True, packed) if len(raw) >= 128
                                                                          and len(packed) < len(raw) else (False, raw))]
    _, out = decode(msgpack.packb(top, use_bin_type=True), KEY)
    assert out.depth_m.tobytes() == depth.tobytes()
    np.testing.assert_array_equal(out.T_W_C, msg.T_W_C)


@pytest.mark.parametrize("codec", [3, -1, "zstd", None, 2.0])
def test_an_unknown_array_codec_is_refused(codec):
    top = msgpack.unpackb(encode(depth_msg(noisy_depth()), KEY, 0), raw=False)
    top[5][4][3] = codec
    with pytest.raises(DecodeError, match="codec"):
        decode(msgpack.packb(top, use_bin_type=True), KEY)


def test_truncated_shuffled_data_is_refused():
    top = msgpack.unpackb(encode(depth_msg(noisy_depth()), KEY, 0), raw=False)
    data = top[5][4][4]
    top[5][4][4] = data[: len(data) // 2]
    with pytest.raises(DecodeError):
        decode(msgpack.packb(top, use_bin_type=True), KEY)


@pytest.mark.parametrize("dtype", ["f2", "f8", "i8", "b1"])
def test_zero_dimensional_arrays_keep_their_shape(dtype):
    a = np.array(3, dtype=dtype)
    _, out = decode(encode(depth_msg(a), KEY, 0), KEY)
    assert out.depth_m.shape == () and out.depth_m.dtype == a.dtype and out.depth_m.tobytes() == a.tobytes()


def _frame_announcing(n_bytes: int) -> bytes:
    """A 15-byte zstd frame whose header announces ``n_bytes`` of content and that holds none."""
    import struct

    # magic, descriptor 0xE0 (8-byte content size, single segment), the size, one empty last raw block
    return struct.pack("<IB", 0xFD2FB528, 0xE0) + struct.pack("<Q", n_bytes) + b"\x01\x00\x00"


@pytest.mark.parametrize("codec", [True, 2])
def test_a_frame_announcing_gigabytes_is_refused_without_allocating_them(codec):
    top = msgpack.unpackb(encode(depth_msg(noisy_depth()), KEY, 0), raw=False)
    top[5][4] = ["nd", "f2", [4, 4], codec, _frame_announcing(100 * 10 ** 9)]
    with pytest.raises(DecodeError):
        decode(msgpack.packb(top, use_bin_type=True), KEY)


def test_a_compressed_empty_array_is_refused():
    top = msgpack.unpackb(encode(depth_msg(noisy_depth()), KEY, 0), raw=False)
    top[5][4] = ["nd", "f2", [0, 5], True, zstandard.ZstdCompressor().compress(b"")]
    with pytest.raises(DecodeError, match="empty"):
        decode(msgpack.packb(top, use_bin_type=True), KEY)


def test_version_2_payloads_cannot_carry_shuffled_arrays():
    top = msgpack.unpackb(encode(depth_msg(noisy_depth()), KEY, 0), raw=False)
    assert top[5][4][3] == 2
    top[1] = 2
    with pytest.raises(DecodeError, match="codec"):
        decode(msgpack.packb(top, use_bin_type=True), KEY)


@settings(max_examples=150, deadline=None)
@given(dtype=st.sampled_from(["f2", "f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "b1"]),
       shape=st.lists(st.integers(0, 40), min_size=0, max_size=3), seed=st.integers(0, 2 ** 32 - 1),
       smooth=st.booleans(), big_endian=st.booleans())
def test_any_array_round_trips_bit_for_bit(dtype, shape, seed, smooth, big_endian):
    rng = np.random.default_rng(seed)
    n = int(np.prod(shape)) if shape else 1
    values = np.cumsum(rng.integers(-2, 3, n)) if smooth else rng.normal(size=n) * 1e3
    a = values.astype(dtype).reshape(shape)
    if big_endian and a.dtype.itemsize > 1:
        a = a.astype(a.dtype.newbyteorder(">"))
    _, out = decode(encode(depth_msg(a), KEY, 0), KEY)
    assert out.depth_m.shape == a.shape
    assert out.depth_m.tobytes() == a.astype(a.dtype.newbyteorder("<")).tobytes()
