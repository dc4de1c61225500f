"""Distributed patch mapping (Sect. V-C, Fig. 4): current patch, private map, public map.

Each robot integrates its depth frames into its *current patch*; after
``frames_per_patch`` frames the patch is closed: its touched sub-volume is
cut out, given the id ``(owner, seq)``, stored in the robot's *private map*
and handed out for broadcast.  Patches received from teammates go into the
*public map*.  The robot's estimate of the global map is the fusion of all
three (weights summed, distances weight-averaged), kept incrementally in
``fused``: closing or receiving a patch fuses it once.

Patches live on the global lattice (they are exact sub-volumes), so fusion
never resamples, and fusing all patches of all robots gives the same map as
integrating every frame into one TSDF (the weighted mean with summed weights
is associative) — the centralized map, up to float rounding and the
quantisation of the patch codec.

Theory of operation: pure bookkeeping, no I/O.  ``add_remote`` is idempotent
(a duplicate or late patch changes nothing), so the list-and-request protocol
may deliver a patch any number of times in any order.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np

from fleetscan.agent.mapping.codec import decode_subvolume, encode_patch
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.tsdf import TsdfMap, TsdfWindow
from fleetscan.common.config import TsdfConfig
from fleetscan.common.errors import DecodeError, InputDataError

PatchId = tuple[int, int]  # (owner robot id, sequence number)


@dataclass(frozen=True)
class MapLattice:
    """The lattice and TSDF config of a map, without its voxels (what a :class:`PatchMap` is built on)."""

    spec: GridSpec
    config: TsdfConfig


@dataclass
class StoredPatch:
    """A closed patch: its encoded bytes (what travels and what is persisted)."""

    patch_id: PatchId
    blob: bytes
    n_frames: int = 0


@dataclass
class PatchStats:
    patches_closed: int = 0
    patches_received: int = 0
    duplicates_ignored: int = 0
    rejected: int = 0
    bytes_encoded: int = 0
    bytes_raw: int = 0


class PatchMap:
    """A robot's current patch, private and public maps, and their fusion.

    Parameters
    ----------
    robot_id : int
    template : TsdfMap or MapLattice
        Defines the lattice and the TSDF config; it is not modified (a :class:`MapLattice` spares
        allocating a whole map for it: 855 MB at 0.1 m on the paper's Powerplant).
    frames_per_patch : int
        Depth frames integrated before a patch is closed (the paper: 5).
    """

    def __init__(self, robot_id: int, template: TsdfMap, frames_per_patch: int = 5) -> None:
        if frames_per_patch < 1:
            raise ValueError("frames_per_patch must be >= 1")
        self.robot_id = int(robot_id)
        self.frames_per_patch = int(frames_per_patch)
        # the open patch lives in a window around its frames' frusta, not in a second whole-lattice map
        self.current = TsdfWindow(template.spec, template.config)
        self.fused = TsdfMap(template.spec, template.config)
        self.private: dict[PatchId, StoredPatch] = {}
        self.public: dict[PatchId, StoredPatch] = {}
        self.stats = PatchStats()
        self._next_seq = 0
        self._frames_in_current = 0
        self._cur_lo: np.ndarray | None = None
        self._cur_hi: np.ndarray | None = None

    # ------------------------------------------------------------------ own data
    def integrate(self, depth_m, intrinsics, T_W_C, max_range_m) -> StoredPatch | None:
        """Integrate a frame into the current patch; returns the patch it closed, if any."""
        res = self.current.integrate(depth_m, intrinsics, T_W_C, max_range_m)
        if res.n_voxels_updated > 0:
            lo, hi = np.asarray(res.lo_index), np.asarray(res.hi_index)
            self._cur_lo = lo if self._cur_lo is None else np.minimum(self._cur_lo, lo)
            self._cur_hi = hi if self._cur_hi is None else np.maximum(self._cur_hi, hi)
        self._frames_in_current += 1
        if self._frames_in_current >= self.frames_per_patch:
            return self.close_current()
        return None

    def open_patch(self):
        """The current (open) patch as a SubVolume copy, or None if it holds nothing; changes nothing.

        For observers that must not perturb the mission (closing a patch early changes every
        later patch boundary, hence the plans)."""
        if self._cur_lo is None:
            return None
        return self.current.extract(self._cur_lo, self._cur_hi)

    def close_current(self) -> StoredPatch | None:
        """Close the current patch now (also at mission end); None if it holds nothing."""
        frames = self._frames_in_current
        self._frames_in_current = 0
        if self._cur_lo is None:
            return None
        lo, hi = self._cur_lo, self._cur_hi
        sub = self.current.extract(lo, hi)
        self.current.reset_box(lo, hi)
        self._cur_lo = self._cur_hi = None
        blob = encode_patch(sub)
        pid = (self.robot_id, self._next_seq)
        self._next_seq += 1
        patch = StoredPatch(pid, blob, frames)
        self.private[pid] = patch
        # fuse what the others will see (the decoded blob), so every robot fuses identical data
        self.fused.fuse(decode_subvolume(blob))
        self.stats.patches_closed += 1
        self.stats.bytes_encoded += len(blob)
        self.stats.bytes_raw += int(sub.tsdf.nbytes + sub.weight.nbytes + sub.hits.nbytes)
        return patch

    # ------------------------------------------------------------------ peers' data
    def add_remote(self, patch_id: PatchId, blob: bytes) -> bool:
        """Store and fuse a received patch; False if already known or malformed (counted)."""
        pid = (int(patch_id[0]), int(patch_id[1]))
        if pid in self.public or pid in self.private:
            self.stats.duplicates_ignored += 1
            return False
        if pid[0] == self.robot_id:
            # our own patch coming back from a peer after a restart: keep it as private
            target = self.private
        else:
            target = self.public
        try:
            sub = decode_subvolume(blob)
            self.fused.fuse(sub)
        except (DecodeError, InputDataError):
            # InputDataError: a well-formed patch on another lattice (TsdfMap.lattice_offset)
            self.stats.rejected += 1
            return False
        target[pid] = StoredPatch(pid, blob)
        if pid[0] == self.robot_id:
            self._next_seq = max(self._next_seq, pid[1] + 1)
        self.stats.patches_received += 1
        return True

    # ------------------------------------------------------------------ queries
    def known_ids(self) -> list[PatchId]:
        """Every patch id held (private and public), sorted."""
        return sorted(set(self.private) | set(self.public))

    def get(self, pid: PatchId) -> StoredPatch | None:
        return self.private.get(pid) or self.public.get(pid)

    def global_estimate(self) -> TsdfMap:
        """Fusion of the closed patches and the current patch (a new map; ``fused`` is untouched)."""
        est = self.fused.copy()
        if self._cur_lo is not None:
            est.fuse(self.current.extract(self._cur_lo, self._cur_hi))
        return est

    @contextlib.contextmanager
    def estimate(self):
        """The map :meth:`global_estimate` returns, lent for the ``with`` block without a copy of the lattice.

        The open patch is fused into ``fused`` in place and the box it covers is restored, byte for
        byte, on exit: a copy of that box (a few frusta) instead of the whole lattice (855 MB for the
        paper's Powerplant at 0.1 m, at every replan).  The map must not be kept or changed beyond the
        block, and nothing may be fused into this ``PatchMap`` inside it.
        """
        if self._cur_lo is None:
            yield self.fused
            return
        lo, hi = self._cur_lo, self._cur_hi
        saved = self.fused.extract(lo, hi)
        try:
            self.fused.fuse(self.current.extract(lo, hi))
            yield self.fused
        finally:
            sl = tuple(slice(int(a), int(a) + n) for a, n in zip(saved.offset_index, saved.tsdf.shape))
            self.fused.tsdf[sl] = saved.tsdf
            self.fused.weight[sl] = saved.weight
            self.fused.hits[sl] = saved.hits

    @property
    def frames_in_current(self) -> int:
        return self._frames_in_current
