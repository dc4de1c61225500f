"""Compact, versioned, checksummed serialisation of TSDF sub-volumes (patches, Sect. V-C).

Wire format (all integers little-endian), version 1::

    header (108 bytes)
      magic            4s   b"FSTV"
      version          u16  1
      tsdf_code        u8   1 = int16, 2 = int8 (phi quantised in units of truncation / qmax)
      weight_code      u8   1 = log-quantised uint16
      shape            3 x u32   tight box around the voxels with weight > 0
      offset_index     3 x i64   of that box in the lattice
      origin_W         3 x f64   lattice origin
      voxel_m          f64
      truncation_m     f64
      n_valid          u64  number of voxels with weight > 0
      raw_len          u64  length of the decompressed payload
      payload_len      u64  length of the compressed payload
    payload_len bytes  zstd( validity bitmap (np.packbits of the box, C order)
                             | byte-shuffled tsdf codes of the valid voxels (C order)
                             | byte-shuffled weight codes of the valid voxels )
    crc32              u32  over header and compressed payload

Only voxels with weight > 0 carry information (the others are
``(+truncation, 0)`` by definition), so the box is shrunk to them and only
their values are stored.  A decoded sub-volume is therefore the tight box
of the encoded one: fusing either into a map gives the same map.

Quantisation:

* ``phi`` -> ``round(phi / truncation * qmax)``, ``qmax`` = 32767 (int16)
  or 127 (int8); absolute error <= truncation / (2 qmax).
* ``w`` -> ``round(log2(w / W_MIN) / LOG_STEP)`` as uint16 over
  ``[W_MIN, W_MAX] = [2^-24, 2^24]``; relative error <= 2^(LOG_STEP / 2) - 1
  = 2.5e-4, no overflow (float16 would overflow at 65504 and lose relative
  precision below 6e-5).  Weights outside the range are clamped.

Byte shuffling (all low bytes, then all high bytes) lets zstd see the
slowly varying high bytes as long runs.

Every malformed input -- too short, wrong magic or version, unknown codes,
checksum mismatch, inconsistent lengths, absurd shape (more than
``max_voxels``), bad zstd frame, bitmap disagreeing with ``n_valid`` --
raises :class:`DecodeError` before any large allocation.  Decompression is
bounded by the ``raw_len`` the header announces, which is itself checked
against the shape before anything is decompressed.
"""

from __future__ import annotations

import io
import math
import struct
import zlib

import numpy as np
import zstandard

from fleetscan.agent.mapping.tsdf import SubVolume
from fleetscan.common.errors import DecodeError, InputDataError, LocalError

MAGIC = b"FSTV"
VERSION = 1

TSDF_INT16 = 1
TSDF_INT8 = 2
WEIGHT_LOGU16 = 1

_TSDF_CODES = {TSDF_INT16: (np.dtype("<i2"), 32767), TSDF_INT8: (np.dtype("i1"), 127)}

#: weight range of the log quantiser
W_MIN = 2.0 ** -24
W_MAX = 2.0 ** 24
LOG_STEP = math.log2(W_MAX / W_MIN) / 65535.0

#: default refusal threshold of the decoder (64 M voxels = 512 MB as a dense float32 pair)
DEFAULT_MAX_VOXELS = 1 << 26

_HEADER = struct.Struct("<4sHBB3I3q3dddQQQ")
_CRC = struct.Struct("<I")
HEADER_BYTES = _HEADER.size


def _shuffle(codes: np.ndarray) -> bytes:
    return codes.view(np.uint8).reshape(-1, codes.dtype.itemsize).T.tobytes()


def _unshuffle(buf: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    planes = np.frombuffer(buf, dtype=np.uint8).reshape(dtype.itemsize, n)
    return np.ascontiguousarray(planes.T).view(dtype).reshape(n)


def quantise_weight(weight: np.ndarray) -> np.ndarray:
    """(n,) float32 weights > 0 -> (n,) uint16 log codes (clamped to [W_MIN, W_MAX])."""
    w = np.clip(weight.astype(np.float64), W_MIN, W_MAX)
    return np.rint(np.log2(w / W_MIN) / LOG_STEP).astype(np.uint16)


def dequantise_weight(codes: np.ndarray) -> np.ndarray:
    """(n,) uint16 log codes -> (n,) float32 weights."""
    return (W_MIN * np.exp2(codes.astype(np.float64) * LOG_STEP)).astype(np.float32)


def encode_subvolume(sub: SubVolume, tsdf_code: int = TSDF_INT16, zstd_level: int = 3) -> bytes:
    """Serialise a sub-volume (see the module doc for the format).

    Parameters
    ----------
    sub : SubVolume
    tsdf_code : int
        ``TSDF_INT16`` (default) or ``TSDF_INT8``.
    zstd_level : int
        zstandard compression level (1..22).

    Returns
    -------
    bytes
    """
    if not isinstance(sub, SubVolume):
        raise LocalError(f"encode_subvolume expects a SubVolume, got {type(sub).__name__}")
    if tsdf_code not in _TSDF_CODES:
        raise LocalError(f"unknown tsdf_code {tsdf_code} (use TSDF_INT16 or TSDF_INT8)")
    if not np.all(np.isfinite(sub.tsdf)) or not np.all(np.isfinite(sub.weight)):
        raise InputDataError("sub-volume holds non-finite tsdf or weight values")
    valid = sub.weight > 0
    hit = [np.flatnonzero(np.any(valid, axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    if any(h.size == 0 for h in hit):
        lo = np.zeros(3, np.int64)
        shape = np.zeros(3, np.int64)
    else:
        lo = np.array([h[0] for h in hit], np.int64)
        shape = np.array([h[-1] + 1 for h in hit], np.int64) - lo
    sl = tuple(slice(int(a), int(a + n)) for a, n in zip(lo, shape))
    box_valid = valid[sl]
    phi = sub.tsdf[sl][box_valid].astype(np.float64)
    w = sub.weight[sl][box_valid]
    dtype, qmax = _TSDF_CODES[tsdf_code]
    trunc = sub.truncation_m
    phi_codes = np.rint(np.clip(phi / trunc, -1.0, 1.0) * qmax).astype(dtype)
    raw = (np.packbits(box_valid.ravel()).tobytes() + _shuffle(phi_codes) + _shuffle(quantise_weight(w)))
    payload = zstandard.ZstdCompressor(level=zstd_level).compress(raw)
    offset = sub.offset_index + (lo if shape.all() else 0)
    header = _HEADER.pack(MAGIC, VERSION, tsdf_code, WEIGHT_LOGU16, *(int(n) for n in shape),
                          *(int(o) for o in offset), *(float(x) for x in sub.origin_W),
                          sub.voxel_m, trunc, int(box_valid.sum()), len(raw), len(payload))
    body = header + payload
    return body + _CRC.pack(zlib.crc32(body))


def _expected_raw_len(n_voxels: int, n_valid: int, tsdf_itemsize: int) -> int:
    return (n_voxels + 7) // 8 + n_valid * (tsdf_itemsize + 2)


def _bounded_decompress(payload: bytes, raw_len: int) -> bytes:
    try:
        reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(payload), read_across_frames=False)
        chunks = []
        got = 0
        while got <= raw_len:  # one byte past raw_len is enough to detect an oversize frame
            chunk = reader.read(raw_len + 1 - got)
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
    except zstandard.ZstdError as exc:
        raise DecodeError(f"sub-volume payload is not a valid zstd frame: {exc}") from exc
    raw = b"".join(chunks)
    if len(raw) != raw_len:
        raise DecodeError(f"sub-volume payload decompresses to {'more than ' if len(raw) > raw_len else ''}"
                          f"{len(raw)} bytes, header says {raw_len}")
    return raw


def decode_subvolume(data: bytes, max_voxels: int = DEFAULT_MAX_VOXELS) -> SubVolume:
    """Parse bytes made by :func:`encode_subvolume`.

    Parameters
    ----------
    data : bytes
    max_voxels : int
        Refuse boxes with more voxels than this (no allocation is attempted).

    Returns
    -------
    SubVolume
        The tight box of the encoded voxels; unobserved voxels inside it are
        ``(+truncation, 0)``.

    Raises
    ------
    DecodeError
        For any malformed input.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"sub-volume blob must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < HEADER_BYTES + _CRC.size:
        raise DecodeError(f"sub-volume blob too short: {len(data)} bytes, need at least {HEADER_BYTES + _CRC.size}")
    if data[:4] != MAGIC:
        raise DecodeError(f"not a sub-volume blob: magic {data[:4]!r}, expected {MAGIC!r}")
    fields = _HEADER.unpack_from(data, 0)
    _, version, tsdf_code, weight_code = fields[:4]
    if version != VERSION:
        raise DecodeError(f"unsupported sub-volume version {version} (this decoder reads {VERSION})")
    shape = np.array(fields[4:7], np.int64)
    offset = np.array(fields[7:10], np.int64)
    origin = np.array(fields[10:13], np.float64)
    voxel_m, trunc_m, n_valid, raw_len, payload_len = fields[13:18]
    if len(data) != HEADER_BYTES + payload_len + _CRC.size:
        raise DecodeError(f"sub-volume blob is {len(data)} bytes, header announces "
                          f"{HEADER_BYTES + payload_len + _CRC.size}")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(data[:-_CRC.size]) != crc:
        raise DecodeError("sub-volume checksum mismatch")
    if tsdf_code not in _TSDF_CODES:
        raise DecodeError(f"unknown sub-volume tsdf dtype code {tsdf_code}")
    if weight_code != WEIGHT_LOGU16:
        raise DecodeError(f"unknown sub-volume weight dtype code {weight_code}")
    n_voxels = int(np.prod(shape, dtype=object))
    if n_voxels > max_voxels:
        raise DecodeError(f"sub-volume of shape {shape.tolist()} ({n_voxels} voxels) exceeds the limit {max_voxels}")
    if (n_voxels == 0) != (n_valid == 0) or n_valid > n_voxels:
        raise DecodeError(f"sub-volume n_valid {n_valid} inconsistent with shape {shape.tolist()}")
    if not (np.all(np.isfinite(origin)) and math.isfinite(voxel_m) and voxel_m > 0
            and math.isfinite(trunc_m) and trunc_m > 0):
        raise DecodeError(f"sub-volume lattice is invalid: origin {origin.tolist()}, voxel {voxel_m}, "
                          f"truncation {trunc_m}")
    if np.any(np.abs(offset) > 1 << 40):
        raise DecodeError(f"sub-volume offset {offset.tolist()} is absurd")
    dtype, qmax = _TSDF_CODES[tsdf_code]
    if raw_len != _expected_raw_len(n_voxels, n_valid, dtype.itemsize):
        raise DecodeError(f"sub-volume raw length {raw_len} does not match shape {shape.tolist()} "
                          f"and n_valid {n_valid}")
    raw = _bounded_decompress(data[HEADER_BYTES:HEADER_BYTES + payload_len], raw_len)
    n_bitmap = (n_voxels + 7) // 8
    valid = np.unpackbits(np.frombuffer(raw, np.uint8, n_bitmap), count=n_voxels).astype(bool)
    if int(valid.sum()) != n_valid:
        raise DecodeError(f"sub-volume bitmap has {int(valid.sum())} voxels, header says {n_valid}")
    pos = n_bitmap
    phi_codes = _unshuffle(raw[pos:pos + n_valid * dtype.itemsize], dtype, n_valid)
    pos += n_valid * dtype.itemsize
    w_codes = _unshuffle(raw[pos:], np.dtype("<u2"), n_valid)
    tsdf = np.full(n_voxels, trunc_m, np.float32)
    weight = np.zeros(n_voxels, np.float32)
    tsdf[valid] = np.clip(phi_codes.astype(np.float64) / qmax, -1.0, 1.0) * trunc_m
    weight[valid] = dequantise_weight(w_codes)
    dims = tuple(int(n) for n in shape)
    try:
        return SubVolume(offset, voxel_m, origin, trunc_m, tsdf.reshape(dims), weight.reshape(dims))
    except InputDataError as exc:  # pragma: no cover - every field was checked above
        raise DecodeError(f"sub-volume fields are inconsistent: {exc}") from exc


__all__ = ["MAGIC", "VERSION", "TSDF_INT16", "TSDF_INT8", "WEIGHT_LOGU16", "W_MIN", "W_MAX", "LOG_STEP",
           "DEFAULT_MAX_VOXELS", "HEADER_BYTES", "encode_subvolume", "decode_subvolume",
           "quantise_weight", "dequantise_weight"]
