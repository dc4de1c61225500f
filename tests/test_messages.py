"""PathMsg version 2: the per-segment known-free flags travel with the path."""

import msgpack
import numpy as np
import pytest

from fleetscan.common.errors import DecodeError
from fleetscan.common.messages import MAGIC, VERSION, PathMsg, decode, encode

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
    assert VERSION == 2
    top = msgpack.unpackb(encode(path_msg(), KEY, 0), raw=False)
    top[1] = 1
    top[5] = top[5][:-1]  # the version-1 body had no flags
    with pytest.raises(DecodeError, match="version"):
        decode(msgpack.packb(top, use_bin_type=True), KEY)
    assert top[0] == MAGIC
