"""Crash-safe store of a robot's private patches, so that a killed agent restarts with its map.

Each closed patch is one file ``<dir>/robot_<owner>/<owner>_<seq>.fsp``::

    magic      4s   b"FSPS"
    version    u16  1
    owner      i64
    seq        i64
    blob_len   u64
    blob       blob_len bytes (agent.mapping.codec bytes, which carry their own CRC)
    crc32      u32  over everything above

written atomically: a temporary file in the same directory, ``fsync``, then
``os.replace`` and an ``fsync`` of the directory, so a crash leaves either
the old state or the complete new file, never a torn one.  On restore a file
that is short, has another magic/version, a bad checksum, a name that
disagrees with its header, or a blob the patch codec rejects is skipped and
counted (never fatal): its patch can still be fetched from a peer.

Restoring goes through ``PatchMap.add_remote``: a robot's own patch id is
stored as private and bumps the patch sequence, so new patches never reuse an
id the fleet already holds.
"""

from __future__ import annotations

import logging
import os
import re
import struct
import zlib
from dataclasses import dataclass

from fleetscan.agent.mapping.codec import decode_subvolume
from fleetscan.common.errors import DecodeError

log = logging.getLogger("fleetscan.persist")

MAGIC = b"FSPS"
VERSION = 1
_HEADER = struct.Struct("<4sHqqQ")
_CRC = struct.Struct("<I")
_NAME_RE = re.compile(r"^(\d+)_(\d+)\.fsp$")


@dataclass
class RestoreReport:
    """Outcome of :meth:`PatchStore.restore_into`."""

    restored: int = 0
    already_known: int = 0
    corrupt: int = 0
    corrupt_files: tuple = ()


def pack_record(owner: int, seq: int, blob: bytes) -> bytes:
    """The bytes of one patch file."""
    head = _HEADER.pack(MAGIC, VERSION, int(owner), int(seq), len(blob))
    body = head + bytes(blob)
    return body + _CRC.pack(zlib.crc32(body))


def unpack_record(data: bytes) -> tuple[int, int, bytes]:
    """Parse and verify one patch file; raises DecodeError naming what is wrong."""
    if len(data) < _HEADER.size + _CRC.size:
        raise DecodeError(f"patch file of {len(data)} bytes is too short")
    magic, version, owner, seq, n = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise DecodeError("patch file: bad magic")
    if version != VERSION:
        raise DecodeError(f"patch file: unsupported version {version}")
    if len(data) != _HEADER.size + n + _CRC.size:
        raise DecodeError(f"patch file: {len(data)} bytes, header announces {_HEADER.size + n + _CRC.size}")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(data[:-_CRC.size]) != crc:
        raise DecodeError("patch file: checksum mismatch")
    return owner, seq, bytes(data[_HEADER.size:_HEADER.size + n])


class PatchStore:
    """Directory of persisted patches of one robot.

    Parameters
    ----------
    root : str
        State directory (shared by the robots of an in-process run: each gets ``robot_<id>/``).
    robot_id : int
    fsync : bool
        Flush to the disk on every write (True for real agents; the in-process runner may
        turn it off for speed on a tmpfs, the rename stays atomic).
    """

    def __init__(self, root: str, robot_id: int, fsync: bool = True) -> None:
        self.robot_id = int(robot_id)
        self.dir = os.path.join(root, f"robot_{self.robot_id}")
        os.makedirs(self.dir, exist_ok=True)
        self.fsync = bool(fsync)
        self.saved: set = set()
        self.bytes_written = 0

    def path_of(self, pid) -> str:
        return os.path.join(self.dir, f"{int(pid[0])}_{int(pid[1])}.fsp")

    def save(self, pid, blob: bytes) -> None:
        """Write one patch atomically (temp file, fsync, rename, fsync of the directory)."""
        final = self.path_of(pid)
        tmp = final + ".tmp"
        data = pack_record(pid[0], pid[1], blob)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, data)
            if self.fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
        if self.fsync:
            dfd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        self.saved.add((int(pid[0]), int(pid[1])))
        self.bytes_written += len(data)

    def persist_new(self, patch_map) -> int:
        """Save every private patch of ``patch_map`` not saved yet; returns how many were written."""
        n = 0
        for pid, patch in patch_map.private.items():
            if pid not in self.saved:
                self.save(pid, patch.blob)
                n += 1
        return n

    def load(self) -> tuple[list[tuple[tuple[int, int], bytes]], list[str]]:
        """Every valid record, sorted by id, and the names of the files skipped as corrupt."""
        good, bad = [], []
        for name in sorted(os.listdir(self.dir)):
            if name.endswith(".tmp"):
                continue  # a write interrupted before its rename: the patch was never acknowledged
            m = _NAME_RE.match(name)
            if m is None:
                continue
            try:
                with open(os.path.join(self.dir, name), "rb") as fh:
                    owner, seq, blob = unpack_record(fh.read())
                if (owner, seq) != (int(m.group(1)), int(m.group(2))) or owner != self.robot_id:
                    raise DecodeError(f"patch file {name} holds patch ({owner}, {seq}) of another name or robot")
                decode_subvolume(blob)  # the codec's own CRC and structure checks
            except (DecodeError, OSError) as exc:
                log.warning("skipping persisted patch %s: %s", name, exc)
                bad.append(name)
                continue
            good.append(((owner, seq), blob))
        good.sort()
        return good, bad

    def restore_into(self, patch_map) -> RestoreReport:
        """Add every valid persisted patch to ``patch_map`` (as private: they are the robot's own)."""
        good, bad = self.load()
        rep = RestoreReport(corrupt=len(bad), corrupt_files=tuple(bad))
        for pid, blob in good:
            if patch_map.add_remote(pid, blob):
                rep.restored += 1
            else:
                rep.already_known += 1
            self.saved.add(pid)
        return rep
