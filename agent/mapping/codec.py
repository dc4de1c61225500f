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

Version 2 (what :class:`~fleetscan.agent.mapping.patches.PatchMap` sends)
------------------------------------------------------------------------
Measured on the patches of a 2-robot arena mission (76 patches, 3.3 M
observed voxels, 75 % of them free space at the truncation cap), version 1
spent 65 % of its bytes on weights and 32 % on distances.  Version 2 keeps
the header layout of version 1 plus three fields and changes what the
payload holds::

    header (132 bytes) = the version-1 fields (version 2, tsdf_code 3, weight_code 2), then
      phi_step_m       f64  quantisation step of phi
      w_steps_octave   u16  weight codes per octave
      n_near           u64  valid voxels below the truncation cap
      reserved         6 bytes, zero
    payload_len bytes  zstd( validity bitmap of the box
                             | cap bitmap over the valid voxels (phi at +truncation: free space)
                             | byte-shuffled int16 phi codes of the n_near other voxels
                             | byte-shuffled int16 weight residuals of the valid voxels )
    crc32

* ``phi`` of a non-capped voxel -> ``round(phi / phi_step_m)`` with
  ``phi_step_m = max(voxel_m / 256, truncation_m / 32767)``: error <=
  ``phi_step_m / 2`` (0.2 mm at 0.1 m voxels, 0.6 mm at 0.3 m), finer than the
  float16 depth of the centralized mode (<= 2 mm at 4-8 m).  Free-space
  voxels (``phi >= truncation - phi_step/2``) are one bit and decode to
  exactly ``+truncation``.
* ``w`` -> ``c = round(log2(w) * 64)`` over ``[2^-24, 2^24]`` (relative error
  <= 2^(1/128) - 1 = 0.54 %), sent as the residual against the code of the
  previous voxel along z (else along y, else 0) when that voxel is valid:
  the weight ``sum 1/z^2`` varies slowly along rays, so the residuals are
  small and compress.

On those arena patches version 2 is 2.53x smaller than version 1 (5.90 -> 2.33 MB at zstd
level 6; 2.32x at level 3, 2.60x at level 9), encoding in 9 ms and decoding in 3 ms per patch.
Version-1 blobs still decode; :func:`encode_subvolume` writes either.

Version 3 (a patch that holds surface returns)
----------------------------------------------
The version-2 layout, with the counts of depth returns per voxel
(``SubVolume.hits``, for motion safety; :mod:`~fleetscan.agent.mapping.tsdf`)
after the weights.  The header is the version-2 one with ``n_hit`` (u32, the
valid voxels with hits > 0) in the first four reserved bytes; the payload
appends ``hit bitmap over the valid voxels | n_hit uint8 counts (1..255)``.
:func:`encode_patch` writes version 2 when a patch holds no return (the bytes
of before) and version 3 otherwise; both decode.  Hits are stored for valid
voxels only, which loses nothing: a voxel with hits has weight > 0.

Every malformed input -- too short, wrong magic or version, unknown codes,
checksum mismatch, inconsistent lengths, absurd shape (more than
``max_voxels``), absurd lattice (non-finite or non-positive voxel or
truncation, an origin more than ``tsdf.MAX_LATTICE_INDEX`` = 2^40 voxels from
the world origin, an offset beyond +-2^40), bad zstd frame, bitmap
disagreeing with ``n_valid`` -- raises :class:`DecodeError` before any large
allocation.  Decompression is bounded by the ``raw_len`` the header
announces, which is itself checked against the shape before anything is
decompressed.  The encoders refuse (``InputDataError``) to write what the
decoder would refuse.  Whether a decoded origin lies on the receiving map's
lattice is not the codec's to know: :meth:`TsdfMap.lattice_offset` checks it
when the patch is fused (``InputDataError``).
"""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import zstandard
from numba import njit

from fleetscan.agent.mapping.tsdf import MAX_LATTICE_INDEX, SubVolume, lattice_reach_m
from fleetscan.common.compression import bounded_zstd_decompress
from fleetscan.common.errors import DecodeError, InputDataError, LocalError

MAGIC = b"FSTV"
VERSION = 1
#: version written by :func:`encode_patch` (and by ``encode_subvolume(..., version=2)``)
VERSION_2 = 2
#: version 2 plus the surface returns (written by :func:`encode_patch` when a patch holds any)
VERSION_3 = 3
SUPPORTED_VERSIONS = (VERSION, VERSION_2, VERSION_3)

TSDF_INT16 = 1
TSDF_INT8 = 2
WEIGHT_LOGU16 = 1
#: version 2: phi in fixed steps with a cap bitmap; weights as predicted 1/64-octave log codes
TSDF_STEP_CAP = 3
WEIGHT_LOG_PRED = 2

#: version 2: phi steps per voxel edge, weight codes per octave
PHI_STEPS_PER_VOXEL = 256
W_STEPS_PER_OCTAVE = 64
_W_CODE_MAX = 24 * W_STEPS_PER_OCTAVE  # |log2 w| <= 24, as in version 1

_TSDF_CODES = {TSDF_INT16: (np.dtype("<i2"), 32767), TSDF_INT8: (np.dtype("i1"), 127)}

#: weight range of the log quantiser
W_MIN = 2.0 ** -24
W_MAX = 2.0 ** 24
LOG_STEP = math.log2(W_MAX / W_MIN) / 65535.0

#: default refusal threshold of the decoder (64 M voxels = 512 MB as a dense float32 pair)
DEFAULT_MAX_VOXELS = 1 << 26

_HEADER = struct.Struct("<4sHBB3I3q3dddQQQ")
_HEADER_V2 = struct.Struct("<4sHBB3I3q3dddQQQdHQ6x")
_HEADER_V3 = struct.Struct("<4sHBB3I3q3dddQQQdHQI2x")
_CRC = struct.Struct("<I")
HEADER_BYTES = _HEADER.size
HEADER_BYTES_V2 = _HEADER_V2.size
#: zstd level of version 2 (measured on arena patches: level 3 -> 6 saves 8 % for 7.9 -> 9.0 ms per encode)
DEFAULT_ZSTD_LEVEL_V2 = 6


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


def encode_subvolume(sub: SubVolume, tsdf_code: int = TSDF_INT16, zstd_level: int = 3, version: int = VERSION) -> bytes:
    """Serialise a sub-volume (see the module doc for the format).

    Parameters
    ----------
    sub : SubVolume
    tsdf_code : int
        Version 1: ``TSDF_INT16`` (default) or ``TSDF_INT8``; ignored by version 2.
    zstd_level : int
        zstandard compression level (1..22).
    version : int
        1 (default, for compatibility; carries no surface returns) or 2 (see :func:`encode_patch`).

    Returns
    -------
    bytes
    """
    if version == VERSION_2:
        return encode_patch(sub, zstd_level)
    if version != VERSION:
        raise LocalError(f"unknown codec version {version} (this encoder writes {SUPPORTED_VERSIONS})")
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
    _check_encodable(sub, offset)
    header = _HEADER.pack(MAGIC, VERSION, tsdf_code, WEIGHT_LOGU16, *(int(n) for n in shape),
                          *(int(o) for o in offset), *(float(x) for x in sub.origin_W),
                          sub.voxel_m, trunc, int(box_valid.sum()), len(raw), len(payload))
    body = header + payload
    return body + _CRC.pack(zlib.crc32(body))


def _expected_raw_len(n_voxels: int, n_valid: int, tsdf_itemsize: int) -> int:
    return (n_voxels + 7) // 8 + n_valid * (tsdf_itemsize + 2)


def _bounded_decompress(payload: bytes, raw_len: int) -> bytes:
    return bounded_zstd_decompress(payload, raw_len, "sub-volume payload")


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
    (version,) = struct.unpack_from("<H", data, 4)
    if version in (VERSION_2, VERSION_3):
        return _decode_v2(data, max_voxels)
    fields = _HEADER.unpack_from(data, 0)
    _, version, tsdf_code, weight_code = fields[:4]
    if version != VERSION:
        raise DecodeError(f"unsupported sub-volume version {version} (this decoder reads {SUPPORTED_VERSIONS})")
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
    _check_lattice(origin, voxel_m, trunc_m, offset)
    dtype, qmax = _TSDF_CODES[tsdf_code]
    if raw_len != _expected_raw_len(n_voxels, n_valid, dtype.itemsize):
        raise DecodeError(f"sub-volume raw length {raw_len} does not match shape {shape.tolist()} "
                          f"and n_valid {n_valid}")
    raw = _bounded_decompress(data[HEADER_BYTES:HEADER_BYTES + payload_len], raw_len)
    valid, pos = _read_bitmap(raw, n_voxels, n_valid)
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


# ---------------------------------------------------------------------------
# version 2


def _tight_box(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, shape), each (3,) int64, of the tight box around ``valid``; zeros when nothing is valid."""
    hit = [np.flatnonzero(np.any(valid, axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    if any(h.size == 0 for h in hit):
        return np.zeros(3, np.int64), np.zeros(3, np.int64)
    lo = np.array([h[0] for h in hit], np.int64)
    return lo, np.array([h[-1] + 1 for h in hit], np.int64) - lo


def phi_step_v2(voxel_m: float, truncation_m: float) -> float:
    """Quantisation step of phi in version 2: ``voxel/256``, coarser only if int16 codes would overflow."""
    return max(voxel_m / PHI_STEPS_PER_VOXEL, truncation_m / 32767.0)


def _weight_codes_v2(weight: np.ndarray) -> np.ndarray:
    """(n,) float32 weights > 0 -> (n,) int32 codes ``round(64 log2 w)`` clamped to +-24 octaves."""
    w = np.clip(weight.astype(np.float64), W_MIN, W_MAX)
    return np.clip(np.rint(np.log2(w) * W_STEPS_PER_OCTAVE), -_W_CODE_MAX, _W_CODE_MAX).astype(np.int32)


def _predict_dense(codes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Prediction of every voxel's code: previous voxel along z if valid, else along y if valid, else 0.

    ``codes`` : (nx, ny, nz) int32 (anything where not ``valid``), ``valid`` : (nx, ny, nz) bool.
    Must agree exactly with :func:`_unpredict_kernel`.
    """
    c = np.where(valid, codes, 0)
    pz = np.zeros_like(c)
    pz[:, :, 1:] = c[:, :, :-1]
    hz = np.zeros_like(valid)
    hz[:, :, 1:] = valid[:, :, :-1]
    py = np.zeros_like(c)
    py[:, 1:, :] = c[:, :-1, :]
    hy = np.zeros_like(valid)
    hy[:, 1:, :] = valid[:, :-1, :]
    return np.where(hz, pz, np.where(hy, py, 0))


@njit(cache=True)
def _unpredict_kernel(valid, resid, code_max):
    """Invert :func:`_predict_dense` in C order; returns ((n,) int32 codes, ok).

    ``ok`` is False when a code leaves ``[-code_max, code_max]`` or the residual count disagrees
    with the bitmap (hostile input), so the caller raises instead of trusting the result.
    """
    nx, ny, nz = valid.shape
    dense = np.zeros((nx, ny, nz), np.int32)
    out = np.zeros(resid.size, np.int32)
    n = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if not valid[i, j, k]:
                    continue
                if n >= resid.size:
                    return out, False
                if k > 0 and valid[i, j, k - 1]:
                    p = dense[i, j, k - 1]
                elif j > 0 and valid[i, j - 1, k]:
                    p = dense[i, j - 1, k]
                else:
                    p = 0
                c = p + np.int32(resid[n])
                if c < -code_max or c > code_max:
                    return out, False
                dense[i, j, k] = c
                out[n] = c
                n += 1
    return out, n == resid.size


def encode_patch(sub: SubVolume, zstd_level: int = DEFAULT_ZSTD_LEVEL_V2) -> bytes:
    """Serialise a sub-volume in format version 2, or 3 when it holds surface returns (module doc).

    What patches travel as.

    Parameters
    ----------
    sub : SubVolume
    zstd_level : int
        zstandard compression level (1..22).

    Returns
    -------
    bytes
    """
    if not isinstance(sub, SubVolume):
        raise LocalError(f"encode_patch expects a SubVolume, got {type(sub).__name__}")
    if not np.all(np.isfinite(sub.tsdf)) or not np.all(np.isfinite(sub.weight)):
        raise InputDataError("sub-volume holds non-finite tsdf or weight values")
    valid = sub.weight > 0
    lo, shape = _tight_box(valid)
    sl = tuple(slice(int(a), int(a + n)) for a, n in zip(lo, shape))
    box_valid = valid[sl]
    trunc = sub.truncation_m
    step = phi_step_v2(sub.voxel_m, trunc)
    qmax = int(round(trunc / step))
    phi = sub.tsdf[sl][box_valid].astype(np.float64)
    q = np.clip(np.rint(phi / step), -qmax, qmax).astype(np.int32)
    # The documented rule, not ``q == qmax``: when trunc / step is not an integer, qmax * step falls
    # short of trunc by up to step / 2 and ``q == qmax`` would cap voxels almost a step below it.
    cap = phi >= trunc - step / 2
    near_codes = q[~cap].astype("<i2")
    wc = np.zeros(box_valid.shape, np.int32)
    wc[box_valid] = _weight_codes_v2(sub.weight[sl][box_valid])
    resid = (wc - _predict_dense(wc, box_valid))[box_valid].astype("<i2")
    raw = (np.packbits(box_valid.ravel()).tobytes() + np.packbits(cap).tobytes()
           + _shuffle(near_codes) + _shuffle(resid))
    hits = sub.hits[sl][box_valid]
    has_hit = hits > 0
    n_hit = int(np.count_nonzero(has_hit))
    if n_hit:
        raw += np.packbits(has_hit).tobytes() + hits[has_hit].astype(np.uint8).tobytes()
    payload = zstandard.ZstdCompressor(level=zstd_level).compress(raw)
    offset = sub.offset_index + (lo if shape.all() else 0)
    _check_encodable(sub, offset)
    fields = (MAGIC, VERSION_3 if n_hit else VERSION_2, TSDF_STEP_CAP, WEIGHT_LOG_PRED, *(int(n) for n in shape),
              *(int(o) for o in offset), *(float(x) for x in sub.origin_W),
              sub.voxel_m, trunc, int(box_valid.sum()), len(raw), len(payload),
              step, W_STEPS_PER_OCTAVE, int(near_codes.size))
    header = _HEADER_V3.pack(*fields, n_hit) if n_hit else _HEADER_V2.pack(*fields)
    body = header + payload
    return body + _CRC.pack(zlib.crc32(body))


def _expected_raw_len_v2(n_voxels: int, n_valid: int, n_near: int) -> int:
    return (n_voxels + 7) // 8 + (n_valid + 7) // 8 + 2 * n_near + 2 * n_valid


def _read_bitmap(raw: bytes, n_voxels: int, n_valid: int) -> tuple[np.ndarray, int]:
    """The observed-voxel bitmap at the start of a payload: ``(valid (n_voxels,) bool, bytes read)``."""
    n_bitmap = (n_voxels + 7) // 8
    valid = np.unpackbits(np.frombuffer(raw, np.uint8, n_bitmap), count=n_voxels).astype(bool)
    if int(valid.sum()) != n_valid:
        raise DecodeError(f"sub-volume bitmap has {int(valid.sum())} voxels, header says {n_valid}")
    return valid, n_bitmap


def lattice_problem(origin_W: np.ndarray, voxel_m: float, truncation_m: float, offset_index: np.ndarray) -> str | None:
    """Why a patch's lattice fields cannot be fused into any map, or None when they can.

    The codec checks what it can without the receiving map: finite positive
    voxel and truncation, a finite origin within ``MAX_LATTICE_INDEX`` voxels
    of the world origin and an offset within ``+-MAX_LATTICE_INDEX`` (the
    limits :meth:`TsdfMap.lattice_offset` enforces, so a blob that decodes
    never overflows the index arithmetic of the fusion).  Whether the origin
    lies on the receiver's lattice is the map's check, at fusion time.

    Parameters
    ----------
    origin_W : (3,) float64
    voxel_m, truncation_m : float
    offset_index : (3,) int64
    """
    if not (math.isfinite(voxel_m) and voxel_m > 0 and math.isfinite(truncation_m) and truncation_m > 0):
        return f"voxel {voxel_m} and truncation {truncation_m} must be finite and > 0"
    if not np.all(np.abs(origin_W) <= lattice_reach_m(voxel_m)):
        return (f"origin {origin_W.tolist()} is not finite or more than {MAX_LATTICE_INDEX} voxels of "
                f"{voxel_m} m from the world origin")
    # two-sided: np.abs(INT64_MIN) is INT64_MIN, which a one-sided |offset| test lets through
    if np.any((offset_index < -MAX_LATTICE_INDEX) | (offset_index > MAX_LATTICE_INDEX)):
        return f"offset {offset_index.tolist()} exceeds +-{MAX_LATTICE_INDEX} voxels"
    return None


def _check_lattice(origin, voxel_m, trunc_m, offset) -> None:
    problem = lattice_problem(origin, voxel_m, trunc_m, offset)
    if problem is not None:
        raise DecodeError(f"sub-volume lattice is invalid: {problem}")


def _check_encodable(sub: SubVolume, offset: np.ndarray) -> None:
    """Refuse to write a blob the decoder would refuse (``offset``: that of the tight box)."""
    problem = lattice_problem(sub.origin_W, sub.voxel_m, sub.truncation_m, offset)
    if problem is not None:
        raise InputDataError(f"sub-volume cannot be encoded: {problem}")


def _decode_v2(data: bytes, max_voxels: int) -> SubVolume:
    if len(data) < HEADER_BYTES_V2 + _CRC.size:
        raise DecodeError(f"version-2 sub-volume blob too short: {len(data)} bytes, "
                          f"need at least {HEADER_BYTES_V2 + _CRC.size}")
    (version,) = struct.unpack_from("<H", data, 4)
    fields = (_HEADER_V3 if version == VERSION_3 else _HEADER_V2).unpack_from(data, 0)
    n_hit = int(fields[21]) if version == VERSION_3 else 0
    tsdf_code, weight_code = fields[2:4]
    shape = np.array(fields[4:7], np.int64)
    offset = np.array(fields[7:10], np.int64)
    origin = np.array(fields[10:13], np.float64)
    voxel_m, trunc_m, n_valid, raw_len, payload_len, step, w_steps, n_near = fields[13:21]
    if len(data) != HEADER_BYTES_V2 + payload_len + _CRC.size:
        raise DecodeError(f"sub-volume blob is {len(data)} bytes, header announces "
                          f"{HEADER_BYTES_V2 + payload_len + _CRC.size}")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(data[:-_CRC.size]) != crc:
        raise DecodeError("sub-volume checksum mismatch")
    if tsdf_code != TSDF_STEP_CAP:
        raise DecodeError(f"unknown version-2 sub-volume tsdf code {tsdf_code}")
    if weight_code != WEIGHT_LOG_PRED or w_steps != W_STEPS_PER_OCTAVE:
        raise DecodeError(f"unknown version-2 sub-volume weight code {weight_code} ({w_steps} steps per octave)")
    n_voxels = int(np.prod(shape, dtype=object))
    if n_voxels > max_voxels:
        raise DecodeError(f"sub-volume of shape {shape.tolist()} ({n_voxels} voxels) exceeds the limit {max_voxels}")
    if (n_voxels == 0) != (n_valid == 0) or n_valid > n_voxels or n_near > n_valid:
        raise DecodeError(f"sub-volume n_valid {n_valid} / n_near {n_near} inconsistent with shape {shape.tolist()}")
    _check_lattice(origin, voxel_m, trunc_m, offset)
    if not (math.isfinite(step) and step > 0 and trunc_m / step <= 32767.5):
        raise DecodeError(f"sub-volume phi step {step} is invalid for truncation {trunc_m}")
    if n_hit > n_valid or (version == VERSION_3 and n_hit == 0):
        raise DecodeError(f"version-{version} sub-volume n_hit {n_hit} inconsistent with n_valid {n_valid}")
    hit_len = (n_valid + 7) // 8 + n_hit if n_hit else 0
    if raw_len != _expected_raw_len_v2(n_voxels, n_valid, n_near) + hit_len:
        raise DecodeError(f"sub-volume raw length {raw_len} does not match shape {shape.tolist()}, "
                          f"n_valid {n_valid}, n_near {n_near} and n_hit {n_hit}")
    raw = _bounded_decompress(data[HEADER_BYTES_V2:HEADER_BYTES_V2 + payload_len], raw_len)
    valid, pos = _read_bitmap(raw, n_voxels, n_valid)
    n_cap_bytes = (n_valid + 7) // 8
    cap = np.unpackbits(np.frombuffer(raw, np.uint8, n_cap_bytes, pos), count=n_valid).astype(bool)
    if n_valid - int(cap.sum()) != n_near:
        raise DecodeError(f"sub-volume cap bitmap leaves {n_valid - int(cap.sum())} voxels, header says {n_near}")
    pos += n_cap_bytes
    near = _unshuffle(raw[pos:pos + 2 * n_near], np.dtype("<i2"), n_near).astype(np.int32)
    pos += 2 * n_near
    resid = _unshuffle(raw[pos:pos + 2 * n_valid], np.dtype("<i2"), n_valid)
    pos += 2 * n_valid
    hits_valid = np.zeros(n_valid, np.uint8)
    if n_hit:
        has_hit = np.unpackbits(np.frombuffer(raw, np.uint8, (n_valid + 7) // 8, pos), count=n_valid).astype(bool)
        if int(has_hit.sum()) != n_hit:
            raise DecodeError(f"sub-volume hit bitmap has {int(has_hit.sum())} voxels, header says {n_hit}")
        pos += (n_valid + 7) // 8
        counts = np.frombuffer(raw, np.uint8, n_hit, pos)
        if counts.min() == 0:
            raise DecodeError("sub-volume hit counts hold a 0 where the bitmap says > 0")
        hits_valid[has_hit] = counts
    qmax = int(round(trunc_m / step))
    if n_near and (near.min() < -qmax or near.max() > qmax):
        raise DecodeError(f"sub-volume phi codes outside [-{qmax}, {qmax}]")
    dims = tuple(int(n) for n in shape)
    codes, ok = _unpredict_kernel(valid.reshape(dims), resid, _W_CODE_MAX)
    if not ok:
        raise DecodeError("sub-volume weight residuals decode outside the weight range")
    phi = np.full(n_valid, trunc_m, np.float64)
    phi[~cap] = np.clip(near * step, -trunc_m, trunc_m)
    tsdf = np.full(n_voxels, trunc_m, np.float32)
    weight = np.zeros(n_voxels, np.float32)
    tsdf[valid] = phi
    weight[valid] = np.exp2(codes / W_STEPS_PER_OCTAVE)
    hits = np.zeros(n_voxels, np.uint8)
    hits[valid] = hits_valid
    try:
        return SubVolume(offset, voxel_m, origin, trunc_m, tsdf.reshape(dims), weight.reshape(dims),
                         hits.reshape(dims))
    except InputDataError as exc:  # pragma: no cover - every field was checked above
        raise DecodeError(f"sub-volume fields are inconsistent: {exc}") from exc


__all__ = ["MAGIC", "VERSION", "VERSION_2", "VERSION_3", "SUPPORTED_VERSIONS", "TSDF_STEP_CAP", "WEIGHT_LOG_PRED",
           "PHI_STEPS_PER_VOXEL", "W_STEPS_PER_OCTAVE", "HEADER_BYTES_V2", "encode_patch", "phi_step_v2", "TSDF_INT16", "TSDF_INT8", "WEIGHT_LOGU16", "W_MIN", "W_MAX", "LOG_STEP",
           "DEFAULT_MAX_VOXELS", "HEADER_BYTES", "encode_subvolume", "decode_subvolume", "lattice_problem",
           "quantise_weight", "dequantise_weight"]
