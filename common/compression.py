"""Bounded zstd decompression shared by the wire codecs (messages, map patches).

``zstandard`` allocates an output buffer of the size a frame *announces*
(or of ``max_output_size``) before decompressing, so a tiny hostile or
corrupt frame announcing gigabytes costs gigabytes, or a ``MemoryError``
that escapes the decoders' ``DecodeError`` contract.  Reading the stream in
bounded chunks up to one byte past the expected length makes memory follow
the bytes actually produced, and anything but the exact expected length is
a :class:`DecodeError`.
"""

from __future__ import annotations

import io

import zstandard

from fleetscan.common.errors import DecodeError

#: largest single read of the decompressor (memory then follows the bytes actually produced)
READ_CHUNK_BYTES = 1 << 20


def bounded_zstd_decompress(payload: bytes, expected_len: int, what: str = "payload") -> bytes:
    """Decompress one zstd frame that must hold exactly ``expected_len`` bytes.

    Parameters
    ----------
    payload : bytes
        The compressed frame.
    expected_len : int
        >= 0, the length the caller's header promises.
    what : str
        Name of the payload in error messages.

    Raises
    ------
    DecodeError
        Not a zstd frame, or it decompresses to another length.
    """
    try:
        reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(payload), read_across_frames=False)
        chunks = []
        got = 0
        while got <= expected_len:  # one byte past expected_len is enough to detect an oversize frame
            chunk = reader.read(min(expected_len + 1 - got, READ_CHUNK_BYTES))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
    except zstandard.ZstdError as exc:
        raise DecodeError(f"{what} is not a valid zstd frame: {exc}") from exc
    raw = b"".join(chunks)
    if len(raw) != expected_len:
        raise DecodeError(f"{what} decompresses to {'more than ' if len(raw) > expected_len else ''}"
                          f"{len(raw)} bytes, expected {expected_len}")
    return raw
