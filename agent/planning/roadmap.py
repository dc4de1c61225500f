"""Low-level collision-free planning on a reusable probabilistic roadmap (Sect. VI-B).

Theory of operation
-------------------
The paper plans with OMPL's Lazy PRM*.  The pip bindings of OMPL 2.x have
no LazyPRMstar, and their PRMstar cannot be seeded per roadmap (the sampler
draws from a process-wide seed sequence, so the roadmap of map version k
would depend on how many OMPL objects the process created before), cannot
drop edges when the map changes, and runs every collision check through a
Python callback.  This module therefore builds the PRM* graph itself with
the same connection rule as ``ompl::geometric::PRMstar`` (each new milestone
is joined to its ``k(n) = ceil(e (1 + 1/d) log n)`` nearest milestones) on
vectorised pieces: uniform samples drawn directly from the valid voxels with
a seeded numpy generator, a scipy KD-tree for the neighbours and one numba
``prange`` kernel for the segment checks.  OMPL is still used for the
single-query baselines (RRT*, BIT*, RRT-Connect, see :func:`plan_ompl`)
and, optionally, for path simplification (:func:`ompl_simplify`);
``benchmarks/bench_roadmap.py`` measures both routes.  Measured there (60 x
40 x 15 m, 0.3 m voxels, ~1650 milestones, loaded 2-core machine): this build
0.2-0.3 s; OMPL PRM* grown by a counted termination condition 0.1-0.4 s with
the numba segment check as its motion validator, plus 0.14-0.26 s to copy
its PlannerData into arrays, and ~2 ms (not 0.06 ms) per milestone with
OMPL's discrete motion validator calling a Python state checker (2-9 us per
state).  OMPL's graph is thus no faster to get, and it cannot be re-seeded
per roadmap nor pruned on a map update.

Collision model (both robot kinds)
    A configuration ``p`` is valid iff it lies inside the volume box and the
    clearance of the voxel *containing* ``p`` (nearest-voxel lookup, no
    interpolation) is ``>= collision_radius_m``.  Clearance is the map's
    distance between voxel centres (:func:`fleetscan.agent.mapping.occupancy.clearance_m`),
    so the robot keeps at least ``r - sqrt(3)/2 voxel`` from the centre of
    every occupied or unknown voxel.  A straight segment is valid iff every
    voxel it passes through is valid: the check is an exact voxel traversal
    (Amanatides-Woo), not point sampling, so no corner of a bad voxel is
    skipped and ``every point of the segment`` is covered (the cost is the
    same as sampling at half a voxel).  Points outside the grid are unknown,
    hence invalid.  The nearest-voxel rule was chosen over trilinear
    interpolation because it makes the guarantee exact and checkable: a
    trilinear value can exceed ``r`` inside an occupied voxel next to free
    ones.

Aerial robots
    Configuration space R^3 (x, y, z); yaw is free (a sphere's collision does
    not depend on it) and is left to the robot model.

Ground robots
    Configuration space R^2 (x, y) on the plane ``z = floor_z_m +
    body_height_m``.  A cell of the plane is blocked when any voxel whose
    centre lies in the body's height band ``[floor_z + ground_clearance_m,
    floor_z + body_height_m]`` (at least the voxel at the plane) is not free
    (clearance 0); the in-plane clearance is then the 2-D Euclidean distance
    transform of that blocked mask (grid border = obstacle), compared with the
    collision radius.  The 3-D clearance is not used directly because it
    would count the floor itself as an obstacle.  Query points are projected
    onto the plane (their z is ignored) and returned paths lie on it.
    Traversability of the floor (holes, slopes) is not modelled.

Declared-free box
    At mission start the robots sit in space hidden by the camera's minimum
    range.  Voxels whose centres lie in ``declared_free_W`` (clipped to the
    volume box) are treated as free and the clearance around the box is
    recomputed (an exact local distance transform, see
    :func:`_declare_free_3d`).  The box is not remembered: pass it to every
    :meth:`Roadmap.update` for as long as it should apply.

Slightly invalid endpoints
    A query point that is itself invalid (inside the volume box, but in a
    known-free voxel closer than ``r`` to an obstacle) may still be connected:
    a segment from it is accepted when every voxel farther than
    ``escape_m`` from that endpoint is valid and the voxels within
    ``escape_m`` are at least known free (clearance > 0, so the escape never
    goes through an occupied or unknown voxel).  Dijkstra then picks the
    shortest such escape.  Points outside the box or in non-free voxels are
    unreachable (``inf`` / ``None``).

Reuse
    One roadmap answers many queries: query points become temporary graph
    nodes joined to their ``query_k`` nearest milestones *and* to their
    ``query_k`` nearest fellow query points by valid segments, then a
    multi-source Dijkstra (scipy) runs on the union.  On a map update,
    milestones still valid are kept, every edge is re-checked against the
    new map (all of them: the numba kernel re-checks ~10^5 edges in tens of
    ms, which is as cheap as finding the ones whose voxels changed), and new
    milestones are sampled per block of space where the density of
    milestones per m^3 (m^2 for ground robots) of valid space fell below the
    target, so they appear where free space grew (a fixed per-block
    dither keeps an unchanged block from ever receiving more, see
    :meth:`Roadmap._densify`).  Milestone counts are budgeted by number,
    never by time, and every random draw comes from
    ``numpy.random.default_rng((seed, growth_step))``: the same sequence of
    calls on the same maps gives the same roadmap.

Path lengths returned by :meth:`Roadmap.shortest_paths_from` are lengths on
the roadmap graph (an upper bound of the shortened path of
:meth:`Roadmap.path`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit, prange
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.common.errors import ConfigError, InputDataError

__all__ = [
    "RobotGeometry", "RoadmapConfig", "CollisionSpace", "UpdateStats", "Roadmap",
    "collision_space", "points_valid", "segments_valid", "shorten_path", "path_length",
    "seed_ompl", "plan_ompl", "ompl_simplify", "PointSetDistances", "Keepout",
]

AERIAL = "aerial"
GROUND = "ground"


# ---------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class RobotGeometry:
    """What the planner needs to know about a robot's body.

    Attributes
    ----------
    kind : str
        ``"aerial"`` (plans in R^3) or ``"ground"`` (plans in R^2 on a plane).
    collision_radius_m : float
        Radius of the sphere (aerial) or disc (ground) that must stay clear.
    floor_z_m : float
        Ground robots: z of the floor in the world frame.
    body_height_m : float
        Ground robots: height above the floor of the planning plane (the
        camera / body centre); path waypoints have ``z = floor_z_m + body_height_m``.
    ground_clearance_m : float or None
        Ground robots: lowest height above the floor the body occupies; an
        obstacle anywhere in ``[ground_clearance_m, body_height_m]`` blocks.
        ``None`` checks the single voxel layer at ``body_height_m``.
    """

    kind: str
    collision_radius_m: float
    floor_z_m: float = 0.0
    body_height_m: float = 0.5
    ground_clearance_m: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in (AERIAL, GROUND):
            raise ConfigError(f"robot kind must be '{AERIAL}' or '{GROUND}', got {self.kind!r}")
        if not (self.collision_radius_m > 0 and math.isfinite(self.collision_radius_m)):
            raise ConfigError(f"collision_radius_m must be > 0, got {self.collision_radius_m}")
        if not (math.isfinite(self.floor_z_m) and math.isfinite(self.body_height_m)):
            raise ConfigError("floor_z_m and body_height_m must be finite")
        if self.kind == GROUND and self.body_height_m < 0:
            raise ConfigError(f"body_height_m must be >= 0, got {self.body_height_m}")
        if self.ground_clearance_m is not None and not (0 <= self.ground_clearance_m <= self.body_height_m):
            raise ConfigError(f"ground_clearance_m must be in [0, body_height_m={self.body_height_m}], "
                              f"got {self.ground_clearance_m}")

    @property
    def dim(self) -> int:
        """Dimension of the configuration space (3 aerial, 2 ground)."""
        return 3 if self.kind == AERIAL else 2

    @property
    def plane_z_m(self) -> float:
        """z of the planning plane of a ground robot."""
        return self.floor_z_m + self.body_height_m


#: a connected component of the roadmap with fewer milestones than this share of the largest one is
#: an island (see Roadmap.main_component)
MAIN_COMPONENT_MIN_SHARE = 0.1


@dataclass(frozen=True)
class RoadmapConfig:
    """Sampling and connection budget of a :class:`Roadmap`.

    Attributes
    ----------
    density_per_m3 : float
        Target milestones per m^3 of valid space (aerial robots).
    density_per_m2 : float
        Target milestones per m^2 of valid plane (ground robots).
    density_block_m : float
        Edge of the world-aligned cubes (squares) over which the density target
        is enforced: new milestones go to blocks below target, i.e. where free
        space grew or milestones were dropped.
    max_milestones : int
        Hard cap on the number of milestones.
    max_new_per_update : int
        Cap on milestones added by one :meth:`Roadmap.update` (or the build).
    min_k : int
        Lower bound of the PRM* neighbour count ``k(n)``.
    max_k : int or None
        Upper bound of ``k(n)``; all-pairs queries cost (sources x edges), so
        this trades path quality for query time (see the benchmark).
    query_k : int
        Milestones (and fellow query points) a query point tries to connect to;
        if none of them is reachable, ``4 * query_k`` milestones are tried.
    escape_m : float or None
        Length of the invalid-but-free prefix allowed next to an invalid query
        point; ``None`` = ``collision_radius_m + 2 voxel``.
    shorten_rounds : int
        Corner-cutting rounds of :func:`shorten_path`.
    seed : int
        Seed of every random draw of the roadmap.
    """

    density_per_m3: float = 0.08
    density_per_m2: float = 0.5
    density_block_m: float = 3.0
    max_milestones: int = 20000
    max_new_per_update: int = 8000
    min_k: int = 8
    max_k: int | None = None
    query_k: int = 12
    escape_m: float | None = None
    shorten_rounds: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("density_per_m3", "density_per_m2", "density_block_m"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError(f"{name} must be > 0, got {v}")
        for name in ("max_milestones", "max_new_per_update", "min_k", "query_k"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_k is not None and self.max_k < self.min_k:
            raise ConfigError(f"max_k must be >= min_k={self.min_k}, got {self.max_k}")
        if self.escape_m is not None and not (self.escape_m >= 0 and math.isfinite(self.escape_m)):
            raise ConfigError(f"escape_m must be >= 0, got {self.escape_m}")
        if self.shorten_rounds < 0:
            raise ConfigError(f"shorten_rounds must be >= 0, got {self.shorten_rounds}")


# ---------------------------------------------------------------------------
# numba kernels: exact voxel traversal of a segment


@njit(cache=True, nogil=True)
def _segment_ok(clear, ox, oy, oz, voxel_m, radius_m, px, py, pz, qx, qy, qz, esc_p, esc_q):
    """True iff the segment p -> q only crosses voxels with clearance >= radius.

    A voxel with ``0 < clearance < radius`` is tolerated when it is left
    within ``esc_p`` metres of p or entered within ``esc_q`` metres of q (the
    escape of a slightly invalid endpoint).  Voxels outside the grid fail.
    """
    nx, ny, nz = clear.shape
    dx = qx - px
    dy = qy - py
    dz = qz - pz
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    ix = int(math.floor((px - ox) / voxel_m))
    iy = int(math.floor((py - oy) / voxel_m))
    iz = int(math.floor((pz - oz) / voxel_m))
    # per axis: step direction, parameter t (in [0, 1]) of the next voxel boundary, t per voxel
    big = 1e300
    if dx > 0:
        sx = 1
        tmx = ((ox + (ix + 1) * voxel_m) - px) / dx
        tdx = voxel_m / dx
    elif dx < 0:
        sx = -1
        tmx = ((ox + ix * voxel_m) - px) / dx
        tdx = -voxel_m / dx
    else:
        sx = 0
        tmx = big
        tdx = big
    if dy > 0:
        sy = 1
        tmy = ((oy + (iy + 1) * voxel_m) - py) / dy
        tdy = voxel_m / dy
    elif dy < 0:
        sy = -1
        tmy = ((oy + iy * voxel_m) - py) / dy
        tdy = -voxel_m / dy
    else:
        sy = 0
        tmy = big
        tdy = big
    if dz > 0:
        sz = 1
        tmz = ((oz + (iz + 1) * voxel_m) - pz) / dz
        tdz = voxel_m / dz
    elif dz < 0:
        sz = -1
        tmz = ((oz + iz * voxel_m) - pz) / dz
        tdz = -voxel_m / dz
    else:
        sz = 0
        tmz = big
        tdz = big
    t_in = 0.0
    tol = 1e-9
    # a segment crosses at most nx + ny + nz voxels; the bound also stops runaway loops
    for _ in range(nx + ny + nz + 3):
        if ix < 0 or iy < 0 or iz < 0 or ix >= nx or iy >= ny or iz >= nz:
            return False
        t_out = min(tmx, tmy, tmz)
        if t_out > 1.0:
            t_out = 1.0
        c = clear[ix, iy, iz]
        if c < radius_m:
            if c <= 0.0:
                return False
            if not (t_out * length <= esc_p + tol or (1.0 - t_in) * length <= esc_q + tol):
                return False
        if t_out >= 1.0:
            return True
        if tmx <= tmy and tmx <= tmz:
            ix += sx
            tmx += tdx
        elif tmy <= tmz:
            iy += sy
            tmy += tdy
        else:
            iz += sz
            tmz += tdz
        t_in = t_out
    return True


@njit(cache=True, parallel=True)
def _segments_ok(clear, origin, voxel_m, radius_m, p, q, esc_p, esc_q):
    """Batch of :func:`_segment_ok`: p, q (E, 3) float64, esc (E,) -> (E,) bool."""
    n = p.shape[0]
    out = np.empty(n, dtype=np.bool_)
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    for e in prange(n):
        out[e] = _segment_ok(clear, ox, oy, oz, voxel_m, radius_m,
                             p[e, 0], p[e, 1], p[e, 2], q[e, 0], q[e, 1], q[e, 2], esc_p[e], esc_q[e])
    return out


@njit(cache=True)
def _segments_ok_serial(clear, origin, voxel_m, radius_m, p, q, esc_p, esc_q):
    """Serial twin of :func:`_segments_ok` for small batches (waking the thread pool costs more)."""
    n = p.shape[0]
    out = np.empty(n, dtype=np.bool_)
    for e in range(n):
        out[e] = _segment_ok(clear, origin[0], origin[1], origin[2], voxel_m, radius_m,
                             p[e, 0], p[e, 1], p[e, 2], q[e, 0], q[e, 1], q[e, 2], esc_p[e], esc_q[e])
    return out


#: batches smaller than this are checked serially
_PARALLEL_MIN_SEGMENTS = 2048


@njit(cache=True, nogil=True)
def _escape_search(clear, start, start_vox, pass_m, footprint_vox, box_lo, box_hi):
    """Dijkstra over voxels from the voxel ``start`` (8- or 26-connected, step lengths in voxels).

    Passable: the start voxel; voxels with clearance > 0 whose centre lies within
    ``footprint_vox`` of the real start ``start_vox`` (float, in voxel units of ``clear``):
    the robot is there already, whatever the map says of its radius; beyond that, voxels
    inside the box index range [box_lo, box_hi) whose clearance exceeds ``pass_m``.

    Returns
    -------
    dist : (nx*ny*nz,) float64, inf where not reached
    parent : (nx*ny*nz,) int64, -1 at the start and where not reached
    """
    nx, ny, nz = clear.shape
    n = nx * ny * nz
    dist = np.full(n, np.inf)
    parent = np.full(n, -1, np.int64)
    # each voxel is settled once and pushes at most 26 times
    keys = np.empty(27 * n + 1)
    vals = np.empty(27 * n + 1, np.int64)
    s = (start[0] * ny + start[1]) * nz + start[2]
    dist[s] = 0.0
    size = _heap_push(keys, vals, 0, 0.0, s)
    dz_lo, dz_hi = (-1, 1) if nz > 1 else (0, 0)
    fp_sq = footprint_vox * footprint_vox
    while size > 0:
        d, v = keys[0], vals[0]
        size = _heap_drop_root(keys, vals, size)
        if d > dist[v]:
            continue
        i, rem = v // (ny * nz), v % (ny * nz)
        j, k = rem // nz, rem % nz
        for di in range(-1, 2):
            for dj in range(-1, 2):
                for dk in range(dz_lo, dz_hi + 1):
                    if di == 0 and dj == 0 and dk == 0:
                        continue
                    a, b, c = i + di, j + dj, k + dk
                    if a < 0 or b < 0 or c < 0 or a >= nx or b >= ny or c >= nz:
                        continue
                    cl = clear[a, b, c]
                    if cl <= 0.0:
                        continue
                    fa = a + 0.5 - start_vox[0]
                    fb = b + 0.5 - start_vox[1]
                    fc = (c + 0.5 - start_vox[2]) if nz > 1 else 0.0
                    if fa * fa + fb * fb + fc * fc > fp_sq:
                        if cl <= pass_m:
                            continue
                        if (a < box_lo[0] or b < box_lo[1] or c < box_lo[2]
                                or a >= box_hi[0] or b >= box_hi[1] or c >= box_hi[2]):
                            continue
                    u = (a * ny + b) * nz + c
                    nd = d + math.sqrt(di * di + dj * dj + dk * dk)
                    if nd < dist[u]:
                        dist[u] = nd
                        parent[u] = v
                        size = _heap_push(keys, vals, size, nd, u)
    return dist, parent


@njit(cache=True, nogil=True, inline="always")
def _heap_push(keys, vals, size, key, val):
    """Push onto a binary min-heap ``keys[:size]`` / ``vals[:size]``; returns the new size."""
    i = size
    while i > 0:
        parent = (i - 1) >> 1
        if keys[parent] <= key:
            break
        keys[i] = keys[parent]
        vals[i] = vals[parent]
        i = parent
    keys[i] = key
    vals[i] = val
    return size + 1


@njit(cache=True, nogil=True, inline="always")
def _heap_drop_root(keys, vals, size):
    """Remove the root (read it before calling); returns the new size."""
    size -= 1
    if size > 0:
        key = keys[size]
        val = vals[size]
        i = 0
        while True:
            c = 2 * i + 1
            if c >= size:
                break
            if c + 1 < size and keys[c + 1] < keys[c]:
                c += 1
            if keys[c] >= key:
                break
            keys[i] = keys[c]
            vals[i] = vals[c]
            i = c
        keys[i] = key
        vals[i] = val
    return size


@njit(cache=True, parallel=True)
def _leaf_dijkstra(indptr, indices, weights, s_ptr, s_node, s_len, t_ptr, t_node, t_len, stop_mask):
    """Path lengths between query points attached as leaves to a graph.

    Query point ``s`` is joined to graph nodes ``s_node[s_ptr[s]:s_ptr[s+1]]``
    by edges of lengths ``s_len[...]`` (likewise targets with ``t_*``).  One
    Dijkstra per source runs on the graph only, seeded with the source's leaf
    edges, and stops once every node in ``stop_mask`` (the nodes targets
    attach to) is settled; a target's length is then the best of its leaf
    edges.  The heap is a lazy-deletion binary heap (measured faster than a
    decrease-key heap here); its buffers are allocated once per worker, as
    re-allocating ~1 MB per source costs page faults.

    Parameters
    ----------
    indptr : (n + 1,) int64 ; indices : (nnz,) int64 ; weights : (nnz,) float64
        Symmetric CSR graph (both arcs of every edge).
    s_ptr : (ns + 1,) int64 ; s_node : (a,) int64 ; s_len : (a,) float64
    t_ptr : (nt + 1,) int64 ; t_node : (b,) int64 ; t_len : (b,) float64
    stop_mask : (n,) bool

    Returns
    -------
    (ns, nt) float64, ``inf`` when unreachable.
    """
    n = indptr.shape[0] - 1
    nnz = indices.shape[0]
    ns = s_ptr.shape[0] - 1
    nt = t_ptr.shape[0] - 1
    n_stop = 0
    for u in range(n):
        if stop_mask[u]:
            n_stop += 1
    max_seed = 0
    for s in range(ns):
        max_seed = max(max_seed, s_ptr[s + 1] - s_ptr[s])
    out = np.empty((ns, nt))
    n_chunks = min(ns, 64)
    for c in prange(n_chunks):
        dist = np.empty(n)
        done = np.empty(n, dtype=np.bool_)
        keys = np.empty(nnz + max_seed + 1)
        vals = np.empty(nnz + max_seed + 1, dtype=np.int64)
        for s in range(c * ns // n_chunks, (c + 1) * ns // n_chunks):
            dist[:] = np.inf
            done[:] = False
            size = 0
            for a in range(s_ptr[s], s_ptr[s + 1]):
                v = s_node[a]
                if s_len[a] < dist[v]:
                    dist[v] = s_len[a]
                    size = _heap_push(keys, vals, size, s_len[a], v)
            left = n_stop
            while size > 0 and left > 0:
                d = keys[0]
                u = vals[0]
                size = _heap_drop_root(keys, vals, size)
                if done[u]:
                    continue
                done[u] = True
                if stop_mask[u]:
                    left -= 1
                for a in range(indptr[u], indptr[u + 1]):
                    w = indices[a]
                    nd = d + weights[a]
                    if nd < dist[w]:
                        dist[w] = nd
                        size = _heap_push(keys, vals, size, nd, w)
            for t in range(nt):
                best = np.inf
                for a in range(t_ptr[t], t_ptr[t + 1]):
                    dd = dist[t_node[a]] + t_len[a]
                    if dd < best:
                        best = dd
                out[s, t] = best
    return out


@njit(cache=True, parallel=True)
def _leaf_dijkstra_bounded(indptr, indices, weights, s_ptr, s_node, s_len, sources, n2t_ptr, n2t_tgt, n2t_len,
                           n_targets, limit_m, cap, out_t, out_d, out_n):
    """Like :func:`_leaf_dijkstra`, but every search stops at ``limit_m`` and the result is sparse.

    Query point ``sources[i]`` is seeded with its leaf edges ``s_*`` (as in
    :func:`_leaf_dijkstra`); target ``t`` hangs off node ``u`` by the edges
    ``n2t_tgt[n2t_ptr[u]:n2t_ptr[u+1]]`` of lengths ``n2t_len[...]``.  Nodes are
    settled in increasing distance until the heap's smallest key reaches
    ``limit_m``; a target's length is the best ``dist[u] + len`` over its settled
    leaf nodes.  Every target whose exact (unbounded) length is below ``limit_m``
    is found with that exact value, bit for bit: a Dijkstra with positive arc
    lengths settles a node at the same floating-point distance whatever the
    stopping rule, and the optimal leaf node of such a target lies below the
    limit, hence is settled.  Searches cover a ball of radius ``limit_m``, not the
    whole graph.

    Parameters
    ----------
    indptr, indices, weights : symmetric CSR graph, as in :func:`_leaf_dijkstra`
    s_ptr : (ns + 1,) int64 ; s_node : (a,) int64 ; s_len : (a,) float64
    sources : (k,) int64
        Query points (rows of ``s_ptr``) to search from.
    n2t_ptr : (n + 1,) int64 ; n2t_tgt : (b,) int64 ; n2t_len : (b,) float64
        Node -> attached targets (targets numbered ``0 .. n_targets - 1``).
    n_targets : int
    limit_m : float
    cap : int
        Room per source in ``out_t`` / ``out_d``.
    out_t : (k * cap,) int64 ; out_d : (k * cap,) float64
        Source ``i`` writes its targets below the limit to ``[i * cap, i * cap + min(out_n[i], cap))``.
    out_n : (k,) int64
        Number of targets below the limit per source (may exceed ``cap``: then call again with a larger cap).
    """
    n = indptr.shape[0] - 1
    nnz = indices.shape[0]
    ns = sources.shape[0]
    max_seed = 0
    for i in range(ns):
        s = sources[i]
        max_seed = max(max_seed, s_ptr[s + 1] - s_ptr[s])
    n_chunks = min(ns, 64)
    for c in prange(n_chunks):
        dist = np.full(n, np.inf)
        done = np.zeros(n, dtype=np.bool_)
        seen = np.empty(n, dtype=np.int64)
        best = np.full(n_targets, np.inf)
        touched = np.empty(n_targets, dtype=np.int64)
        keys = np.empty(nnz + max_seed + 1)
        vals = np.empty(nnz + max_seed + 1, dtype=np.int64)
        for i in range(c * ns // n_chunks, (c + 1) * ns // n_chunks):
            s = sources[i]
            n_seen = 0
            n_touched = 0
            size = 0
            for a in range(s_ptr[s], s_ptr[s + 1]):
                v = s_node[a]
                if s_len[a] < dist[v] and s_len[a] < limit_m:
                    if dist[v] == np.inf:
                        seen[n_seen] = v
                        n_seen += 1
                    dist[v] = s_len[a]
                    size = _heap_push(keys, vals, size, s_len[a], v)
            while size > 0:
                d = keys[0]
                if d >= limit_m:
                    break
                u = vals[0]
                size = _heap_drop_root(keys, vals, size)
                if done[u]:
                    continue
                done[u] = True
                for a in range(n2t_ptr[u], n2t_ptr[u + 1]):
                    t = n2t_tgt[a]
                    dd = d + n2t_len[a]
                    if dd < best[t]:
                        if best[t] == np.inf:
                            touched[n_touched] = t
                            n_touched += 1
                        best[t] = dd
                for a in range(indptr[u], indptr[u + 1]):
                    w = indices[a]
                    nd = d + weights[a]
                    # arcs reaching the limit cannot lower a distance below it
                    if nd < dist[w] and nd < limit_m:
                        if dist[w] == np.inf:
                            seen[n_seen] = w
                            n_seen += 1
                        dist[w] = nd
                        size = _heap_push(keys, vals, size, nd, w)
            k = 0
            for j in range(n_touched):
                t = touched[j]
                if best[t] < limit_m:
                    if k < cap:
                        out_t[i * cap + k] = t
                        out_d[i * cap + k] = best[t]
                    k += 1
                best[t] = np.inf
            out_n[i] = k
            for j in range(n_seen):
                dist[seen[j]] = np.inf
                done[seen[j]] = False


@njit(cache=True)
def _count_valid_per_block(clear, lo_i, hi_i, radius_m, bx, by, bz, b_lo, dims):
    """Valid voxels (clearance >= radius) of the index box ``[lo_i, hi_i)`` per density block.

    ``bx[i], by[j], bz[k]`` are the block coordinates of voxel (i, j, k); blocks
    are numbered C-order over ``dims`` from ``b_lo``.  Returns (prod(dims),) int64.
    """
    counts = np.zeros(dims[0] * dims[1] * dims[2], dtype=np.int64)
    for i in range(lo_i[0], hi_i[0]):
        for j in range(lo_i[1], hi_i[1]):
            base = ((bx[i] - b_lo[0]) * dims[1] + (by[j] - b_lo[1])) * dims[2] - b_lo[2]
            for k in range(lo_i[2], hi_i[2]):
                if clear[i, j, k] >= radius_m:
                    counts[base + bz[k]] += 1
    return counts


@njit(cache=True)
def _voxels_of_ranks(clear, lo_i, hi_i, radius_m, bx, by, bz, b_lo, dims, req_ptr, req_rank, req_slot, n_req):
    """Flat index of the ``rank``-th valid voxel (in flat order) of a block, for every request.

    Requests of block ``b`` are ``req_ptr[b]:req_ptr[b+1]``, sorted by rank;
    the answer of request ``p`` goes to slot ``req_slot[p]``.  One pass over
    the box instead of sorting every valid voxel by block.
    """
    out = np.full(n_req, -1, dtype=np.int64)
    seen = np.zeros(dims[0] * dims[1] * dims[2], dtype=np.int64)
    nxt = req_ptr[:-1].copy()
    ny = clear.shape[1]
    nz = clear.shape[2]
    for i in range(lo_i[0], hi_i[0]):
        for j in range(lo_i[1], hi_i[1]):
            base = ((bx[i] - b_lo[0]) * dims[1] + (by[j] - b_lo[1])) * dims[2] - b_lo[2]
            for k in range(lo_i[2], hi_i[2]):
                if clear[i, j, k] >= radius_m:
                    b = base + bz[k]
                    r = seen[b]
                    seen[b] = r + 1
                    p = nxt[b]
                    while p < req_ptr[b + 1] and req_rank[p] == r:
                        out[req_slot[p]] = (i * ny + j) * nz + k
                        p += 1
                    nxt[b] = p
    return out


# ---------------------------------------------------------------------------
# collision space


@dataclass(frozen=True)
class CollisionSpace:
    """Clearance lattice, robot radius and volume box a roadmap plans in.

    Attributes
    ----------
    clearance : (nx, ny, nz) float32, C-contiguous
        Clearance per voxel in metres (ground robots: in-plane clearance, nz = 1).
    origin_W : (3,) float64
        Min corner of voxel (0, 0, 0).
    voxel_m : float
    radius_m : float
        Collision radius.
    box_lo_W, box_hi_W : (3,) float64
        Volume box (ground robots: z collapsed onto the plane).
    plane_z_m : float or None
        Planning plane of a ground robot, ``None`` for aerial robots.
    clearance_known : (nx, ny, nz) float32 or None
        Aerial robots planning through unknown space: ``clearance`` is then the
        distance to occupied voxels, and this one the distance to occupied *or
        unknown* voxels.  A segment steeper than ``max_unknown_slope`` must be
        valid in this grid too (see :func:`segments_valid`).
    max_unknown_slope, max_unknown_descent_slope : float
        ``tan`` of the steepest climb / descent of the camera's view window; a segment may cross unknown
        space where it keeps within the window flown either way, i.e. up to the lower of the two
        (:func:`segments_valid`: the roadmap's segments are searched in both directions).
    """

    clearance: np.ndarray
    origin_W: np.ndarray
    voxel_m: float
    radius_m: float
    box_lo_W: np.ndarray
    box_hi_W: np.ndarray
    plane_z_m: float | None
    clearance_known: np.ndarray | None = None
    max_unknown_slope: float = math.inf
    max_unknown_descent_slope: float = math.inf

    @property
    def dim(self) -> int:
        return 3 if self.plane_z_m is None else 2

    def project(self, points_W: np.ndarray) -> np.ndarray:
        """Validated (n, 3) float64 copy, z set to the plane for ground robots."""
        pts = np.array(points_W, dtype=np.float64, copy=True)
        if pts.ndim == 1 and pts.shape == (3,):
            pts = pts[None, :]
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputDataError(f"points_W must have shape (n, 3), got {np.shape(points_W)}")
        if not np.isfinite(pts).all():
            raise InputDataError("points_W contains NaN or inf")
        if self.plane_z_m is not None:
            pts[:, 2] = self.plane_z_m
        return pts

    def known_only(self) -> "CollisionSpace":
        """This space with unknown voxels as obstacles (itself when it has no separate known grid)."""
        if self.clearance_known is None:
            return self
        return replace(self, clearance=self.clearance_known, clearance_known=None)

    def voxel_clearance(self, points_W: np.ndarray) -> np.ndarray:
        """Clearance of the voxel containing each point, (n,) float32 (0 outside the grid)."""
        idx = np.floor((points_W - self.origin_W) / self.voxel_m).astype(np.int64)
        shape = np.asarray(self.clearance.shape)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(points_W), dtype=np.float32)
        i = idx[inside]
        out[inside] = self.clearance[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def in_box(self, points_W: np.ndarray) -> np.ndarray:
        """(n,) bool: inside the volume box (closed)."""
        return np.all((points_W >= self.box_lo_W) & (points_W <= self.box_hi_W), axis=1)


def _voxel_centre_range(spec_origin, voxel_m, shape, lo_W, hi_W):
    """Inclusive-exclusive index range of voxels whose centres lie in [lo, hi], per axis (clipped)."""
    lo_i = np.ceil((np.asarray(lo_W) - spec_origin) / voxel_m - 0.5 - 1e-9).astype(np.int64)
    hi_i = np.floor((np.asarray(hi_W) - spec_origin) / voxel_m - 0.5 + 1e-9).astype(np.int64) + 1
    lo_i = np.clip(lo_i, 0, np.asarray(shape))
    hi_i = np.clip(hi_i, 0, np.asarray(shape))
    return lo_i, hi_i


def _edt_with_border(free: np.ndarray, voxel_m: float, border_is_obstacle) -> np.ndarray:
    """Euclidean distance from free cells to the nearest non-free cell.

    ``border_is_obstacle`` : sequence of (before, after) bools per axis; an
    obstacle side adds a layer of non-free cells outside the array.
    """
    padded = np.ones(tuple(n + 2 for n in free.shape), dtype=bool)
    inner = tuple(slice(1, -1) for _ in free.shape)
    padded[inner] = free
    for axis, (before, after) in enumerate(border_is_obstacle):
        sl = [slice(None)] * free.ndim
        if before:
            sl[axis] = 0
            padded[tuple(sl)] = False
        if after:
            sl[axis] = -1
            padded[tuple(sl)] = False
    if padded.all():
        # no obstacle at all: every cell is infinitely clear
        return np.full(free.shape, np.inf, dtype=np.float32)
    dist = ndimage.distance_transform_edt(padded, sampling=voxel_m)
    return dist[inner].astype(np.float32)


def _declare_free_3d(clearance, origin, voxel_m, lo_i, hi_i, radius_m):
    """Clearance with the voxels ``[lo_i, hi_i)`` made free, exact wherever it is below ``radius + voxel``.

    Only a neighbourhood of the box can change validity: a voxel farther than
    ``margin = ceil(r / voxel) + 1`` voxels from the box has the same
    obstacles within ``r`` before and after.  The distance transform is
    therefore recomputed on the box grown by ``2 margin`` with the outside of
    that block taken as free (except where it is the grid border, which is
    unknown), and copied back on the box grown by ``margin``; there every
    obstacle that matters lies inside the block.
    """
    shape = np.asarray(clearance.shape)
    margin = int(math.ceil(radius_m / voxel_m)) + 1
    s_lo = np.maximum(lo_i - 2 * margin, 0)
    s_hi = np.minimum(hi_i + 2 * margin, shape)
    c_lo = np.maximum(lo_i - margin, 0)
    c_hi = np.minimum(hi_i + margin, shape)
    block = clearance[s_lo[0]:s_hi[0], s_lo[1]:s_hi[1], s_lo[2]:s_hi[2]]
    free = block > 0
    b_lo = lo_i - s_lo
    b_hi = hi_i - s_lo
    free[b_lo[0]:b_hi[0], b_lo[1]:b_hi[1], b_lo[2]:b_hi[2]] = True
    border = [(bool(s_lo[a] == 0), bool(s_hi[a] == shape[a])) for a in range(3)]
    dist = _edt_with_border(free, voxel_m, border)
    out = clearance.copy()
    k_lo = c_lo - s_lo
    k_hi = c_hi - s_lo
    out[c_lo[0]:c_hi[0], c_lo[1]:c_hi[1], c_lo[2]:c_hi[2]] = dist[k_lo[0]:k_hi[0], k_lo[1]:k_hi[1], k_lo[2]:k_hi[2]]
    return out


def _check_box(box_W, name: str) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(box_W, dtype=np.float64)
    if b.shape != (2, 3) or not np.isfinite(b).all() or not np.all(b[1] > b[0]):
        raise ConfigError(f"{name} must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) with min < max, got {box_W!r}")
    return b[0].copy(), b[1].copy()


def collision_space(clearance_m: np.ndarray, spec: GridSpec, robot: RobotGeometry, volume_box_W,
                    declared_free_W=None, clearance_known_m: np.ndarray | None = None,
                    max_unknown_elevation_rad: float = math.radians(25.0),
                    min_unknown_elevation_rad: float | None = None) -> CollisionSpace:
    """Collision lattice of a robot on one map version.

    Parameters
    ----------
    clearance_m : (nx, ny, nz) float
        From :func:`fleetscan.agent.mapping.occupancy.clearance_m` on ``spec``.
    clearance_known_m : (nx, ny, nz) float or None
        Aerial robots that may fly through unknown space: ``clearance_m`` is the
        distance to occupied voxels and this the distance to occupied or unknown
        ones; segments climbing steeper than ``max_unknown_elevation_rad`` or
        descending steeper than ``min_unknown_elevation_rad`` (default: minus the
        maximum) must keep clear of unknown space (the camera, facing the
        direction of travel, cannot see what lies on such a segment).
        Ground robots (level segments, no slope limit): the known plane, built as
        the plane of ``clearance_m``, tells the segments that cross unknown space.
    spec : GridSpec
    robot : RobotGeometry
    volume_box_W : ((3,), (3,)) float
        Min and max corners of the mission volume.
    declared_free_W : ((3,), (3,)) float or None
        Box treated as free (clipped to the volume box).

    Returns
    -------
    CollisionSpace
    """
    clear = np.asarray(clearance_m)
    if clear.shape != spec.shape:
        raise InputDataError(f"clearance grid has shape {clear.shape}, GridSpec says {spec.shape}")
    clear = np.ascontiguousarray(clear, dtype=np.float32)
    if not np.all(clear >= 0):  # also catches NaN
        raise InputDataError("clearance grid must be >= 0 everywhere (NaN found or negative value)")
    lo, hi = _check_box(volume_box_W, "volume_box_W")
    origin = spec.origin_array
    v = spec.voxel_m
    r = robot.collision_radius_m
    free_lo = free_hi = None
    if declared_free_W is not None:
        free_lo, free_hi = _check_box(declared_free_W, "declared_free_W")
        free_lo = np.maximum(free_lo, lo)
        free_hi = np.minimum(free_hi, hi)
    if robot.kind == AERIAL:
        known = None
        if clearance_known_m is not None:
            known = np.ascontiguousarray(np.asarray(clearance_known_m), dtype=np.float32)
            if known.shape != spec.shape or not np.all(known >= 0):
                raise InputDataError(f"clearance_known_m must be >= 0 with shape {spec.shape}, got {known.shape}")
            lo_el = -max_unknown_elevation_rad if min_unknown_elevation_rad is None else min_unknown_elevation_rad
            if not (-math.pi / 2 <= lo_el < max_unknown_elevation_rad <= math.pi / 2):
                raise ConfigError(f"unknown-space elevation window must satisfy -pi/2 <= min < max <= pi/2, got "
                                  f"[{lo_el}, {max_unknown_elevation_rad}]")
        if free_lo is not None and np.all(free_hi > free_lo):
            lo_i, hi_i = _voxel_centre_range(origin, v, spec.shape, free_lo, free_hi)
            if np.all(hi_i > lo_i):
                clear = _declare_free_3d(clear, origin, v, lo_i, hi_i, r)
                if known is not None:
                    known = _declare_free_3d(known, origin, v, lo_i, hi_i, r)
        up = down = math.inf
        if known is not None:
            # a window not containing the horizontal forbids level flight through unknown space too
            up = math.tan(max_unknown_elevation_rad) if max_unknown_elevation_rad > 0 else -1.0
            down = math.tan(-lo_el) if lo_el < 0 else -1.0
        return CollisionSpace(clear, origin, v, r, lo, hi, None, known, up, down)

    z_plane = robot.plane_z_m
    k_plane = int(math.floor((z_plane - origin[2]) / v))
    if not (0 <= k_plane < spec.shape[2]):
        raise ConfigError(f"ground plane z = {z_plane:.3f} m lies outside the grid "
                          f"[{origin[2]:.3f}, {spec.upper_W[2]:.3f}]")
    z_bottom = robot.floor_z_m + (robot.body_height_m if robot.ground_clearance_m is None
                                  else robot.ground_clearance_m)
    k_lo, k_hi = _voxel_centre_range(origin, v, spec.shape, (0, 0, z_bottom), (0, 0, z_plane))
    k0 = int(min(k_lo[2], k_plane))
    k1 = int(max(k_hi[2], k_plane + 1))

    def plane_of(grid: np.ndarray) -> np.ndarray:
        free2d = np.all(grid[:, :, k0:k1] > 0, axis=2)
        if free_lo is not None and np.all(free_hi[:2] > free_lo[:2]):
            lo_i, hi_i = _voxel_centre_range(origin, v, spec.shape, free_lo, free_hi)
            free2d[lo_i[0]:hi_i[0], lo_i[1]:hi_i[1]] = True
        return np.ascontiguousarray(_edt_with_border(free2d, v, [(True, True), (True, True)])[:, :, None])

    known_plane = None
    if clearance_known_m is not None:
        # the known-free plane: which level segments cross unknown space (the body must then look along
        # them, CollisionSpace.known_only); without it every ground segment counted as known free, and a
        # ground robot drove 1.2 m through unknown space looking 40 deg aside, to 0.10 m of a post
        known = np.asarray(clearance_known_m)
        if known.shape != spec.shape or not np.all(known >= 0):
            raise InputDataError(f"clearance_known_m must be >= 0 with shape {spec.shape}, got {known.shape}")
        known_plane = plane_of(known)
    plane_origin = np.array([origin[0], origin[1], z_plane - 0.5 * v])
    lo = lo.copy()
    hi = hi.copy()
    lo[2] = hi[2] = z_plane
    # level segments: the slope limits never apply, the known plane only tells known free segments apart
    return CollisionSpace(plane_of(clear), plane_origin, v, r, lo, hi, z_plane, known_plane)


def points_valid(cs: CollisionSpace, points_W: np.ndarray) -> np.ndarray:
    """Validity of configurations.

    Parameters
    ----------
    cs : CollisionSpace
    points_W : (n, 3) float64
        Already projected (:meth:`CollisionSpace.project`).

    Returns
    -------
    (n,) bool
    """
    return cs.in_box(points_W) & (cs.voxel_clearance(points_W) >= cs.radius_m)


def segments_valid(cs: CollisionSpace, a_W: np.ndarray, b_W: np.ndarray, esc_a=None, esc_b=None) -> np.ndarray:
    """Validity of straight segments (exact voxel traversal, see module docstring).

    Parameters
    ----------
    cs : CollisionSpace
    a_W, b_W : (n, 3) float64
        Endpoints, already projected; both must be in the volume box for the
        segment to be valid (the box is convex, so the segment then is too).
    esc_a, esc_b : (n,) float64 or None
        Allowed escape length next to each endpoint (0 = none).

    Returns
    -------
    (n,) bool
    """
    a = np.ascontiguousarray(a_W, dtype=np.float64)
    b = np.ascontiguousarray(b_W, dtype=np.float64)
    n = len(a)
    if n == 0:
        return np.zeros(0, dtype=bool)
    ea = np.zeros(n) if esc_a is None else np.ascontiguousarray(np.broadcast_to(esc_a, (n,)), dtype=np.float64)
    eb = np.zeros(n) if esc_b is None else np.ascontiguousarray(np.broadcast_to(esc_b, (n,)), dtype=np.float64)
    kernel = _segments_ok if n >= _PARALLEL_MIN_SEGMENTS else _segments_ok_serial
    ok = kernel(cs.clearance, cs.origin_W, cs.voxel_m, cs.radius_m, a, b, ea, eb)
    if cs.clearance_known is not None and (math.isfinite(cs.max_unknown_slope)
                                           or math.isfinite(cs.max_unknown_descent_slope)):
        # a climb steeper than the camera's view must stay in known free space (ground planes: level
        # segments, no slope limit; inf x a zero-length segment's 0 would be NaN).  Either way: the roadmap's
        # edges, leaf edges and direct segments are searched in both directions, so a segment checked a--b as
        # a descent within the window is flown b--a as a climb (measured: with the tilted camera's -40..+10
        # deg window, a leaf edge checked from a viewpoint down to a milestone was flown up at 11.6 deg, the
        # top of its tube never in view, to 0.69 m of a wall edge above it; 5 NNB UAVs, seed 1)
        d = b - a
        h = np.hypot(d[:, 0], d[:, 1])
        slope = min(cs.max_unknown_slope, cs.max_unknown_descent_slope)
        steep = ok & (np.abs(d[:, 2]) > slope * h)
        if steep.any():
            rows = np.flatnonzero(steep)
            k2 = _segments_ok if len(rows) >= _PARALLEL_MIN_SEGMENTS else _segments_ok_serial
            ok[rows] = k2(cs.clearance_known, cs.origin_W, cs.voxel_m, cs.radius_m, a[rows], b[rows], ea[rows],
                          eb[rows])
    return ok & cs.in_box(a) & cs.in_box(b)


# ---------------------------------------------------------------------------
# keep-out spheres (teammates standing still)


@dataclass(frozen=True)
class Keepout:
    """Spheres a path must not enter: the places of teammates that stand still.

    A directed segment ``a -> b`` is allowed unless it comes closer to a centre
    than that sphere's radius *and* closer than ``a`` is: a path may start
    inside a sphere (robots start side by side) and leave it, or pass along
    its inside without approaching the centre, but never enter it nor go
    deeper.  The rule is the one of the TrafficPolicy, which holds a robot
    whose motion would bring it closer than the safe distance to a standing
    teammate while approaching it: a path the rule allows is one the policy
    lets the robot fly (given the radii it was built with).  "Closer than ``a``"
    has 1 mm of slack (the policy's 1e-6 m): a segment that starts tangent to
    the sphere's surface, or runs at a constant distance from the centre, does
    not count as approaching it after float rounding.

    Parameters
    ----------
    centres_W : (k, 3) float64
        World frame.
    radii_m : (k,) float64
        Centre-to-centre distance to keep (> 0).
    """

    centres_W: np.ndarray
    radii_m: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.centres_W, float).reshape(-1, 3)
        r = np.asarray(self.radii_m, float).reshape(-1)
        if len(c) != len(r):
            raise InputDataError(f"keep-out: {len(c)} centres but {len(r)} radii")
        if not (np.isfinite(c).all() and np.isfinite(r).all() and (r > 0).all()):
            raise InputDataError("keep-out centres must be finite and radii finite and > 0")
        object.__setattr__(self, "centres_W", c.copy())
        object.__setattr__(self, "radii_m", r.copy())

    def __len__(self) -> int:
        return len(self.radii_m)

    def contains(self, points_W: np.ndarray) -> np.ndarray:
        """(n,) bool: is each point ((n, 3)) inside a sphere (closer to its centre than its radius)?"""
        p = np.asarray(points_W, float).reshape(-1, 3)
        if len(self) == 0 or len(p) == 0:
            return np.zeros(len(p), dtype=bool)
        d = np.linalg.norm(p[:, None, :] - self.centres_W[None], axis=2)
        return (d < self.radii_m[None]).any(axis=1)

    def allows(self, a_W: np.ndarray, b_W: np.ndarray) -> np.ndarray:
        """(n,) bool: is each directed segment ``a_W[i] -> b_W[i]`` ((n, 3) each) allowed?"""
        a = np.asarray(a_W, float).reshape(-1, 3)
        b = np.asarray(b_W, float).reshape(-1, 3)
        ok = np.ones(len(a), dtype=bool)
        if len(a) == 0 or len(self) == 0:
            return ok
        d = b - a
        dd = np.einsum("ij,ij->i", d, d)
        for c, r in zip(self.centres_W, self.radii_m):
            ac = c[None, :] - a
            t = np.clip(np.einsum("ij,ij->i", ac, d) / np.maximum(dd, 1e-18), 0.0, 1.0)
            closest = np.linalg.norm(a + t[:, None] * d - c[None, :], axis=1)
            # 1 mm of slack: a segment at a constant distance (tangent at a) is not an approach
            ok &= ~((closest < r) & (closest < np.linalg.norm(ac, axis=1) - 1e-3))
        return ok


# ---------------------------------------------------------------------------
# path shortening


def path_length(path_W: np.ndarray) -> float:
    """Sum of segment lengths of a (k, 3) polyline."""
    p = np.asarray(path_W, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _segments_allowed(cs, a, b, ea, eb, keepout):
    """:func:`segments_valid` and, with a keep-out, allowed by it from ``a`` to ``b`` ((n,) bool)."""
    ok = segments_valid(cs, a, b, ea, eb)
    if keepout is not None and ok.any():
        ok &= keepout.allows(a, b)
    return ok


def _greedy_shortcut(cs, path, esc_first, esc_last, keepout=None):
    """From each kept vertex jump to the farthest later vertex it sees (one batched check per vertex)."""
    k = len(path)
    keep = [0]
    i = 0
    while i < k - 1:
        js = np.arange(k - 1, i, -1)
        a = np.repeat(path[i:i + 1], len(js), axis=0)
        ea = np.full(len(js), esc_first if i == 0 else 0.0)
        eb = np.where(js == k - 1, esc_last, 0.0)
        ok = _segments_allowed(cs, a, path[js], ea, eb, keepout)
        # the original next vertex is always reachable (it is a path edge)
        j = int(js[np.argmax(ok)]) if ok.any() else i + 1
        keep.append(j)
        i = j
    return path[keep]


def _cut_corners(cs, path, esc_first, esc_last, keepout=None):
    """Replace each corner p by the chord between p + t (a - p) and p + t (b - p), largest valid t.

    Deterministic stand-in for OMPL's partial shortcutting: t is found by
    bisection on [0, 1] (validity is not monotone in t, but any accepted
    chord was checked, so the path stays valid).
    """
    out = [path[0]]
    k = len(path)
    for i in range(1, k - 1):
        a = out[-1]
        p = path[i]
        b = path[i + 1]
        ts = np.array([1.0, 0.75, 0.5, 0.35, 0.25, 0.15, 0.08, 0.04])
        xa = p[None, :] + ts[:, None] * (a - p)[None, :]
        xb = p[None, :] + ts[:, None] * (b - p)[None, :]
        # the chord's endpoints sit on the old edges; only an end at an escaping endpoint may escape
        ea = np.full(len(ts), esc_first if i == 1 else 0.0)
        eb = np.full(len(ts), esc_last if i == k - 2 else 0.0)
        # (a sub-segment of an allowed directed segment is allowed: see Keepout)
        ok = _segments_allowed(cs, xa, xb, ea * (ts >= 1.0), eb * (ts >= 1.0), keepout)
        if ok.any():
            t = int(np.argmax(ok))
            if ts[t] >= 1.0:
                continue  # a sees b: drop p altogether
            out.append(xa[t])
            out.append(xb[t])
        else:
            out.append(p)
    out.append(path[-1])
    res = np.asarray(out)
    seg = np.linalg.norm(np.diff(res, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    return res[keep]


def shorten_path(cs: CollisionSpace, path_W: np.ndarray, rounds: int = 4, esc_first: float = 0.0,
                 esc_last: float = 0.0, keepout: Keepout | None = None) -> np.ndarray:
    """Shorten a valid polyline against the clearance grid, deterministically.

    Alternates greedy vertex shortcutting with corner cutting; every new
    segment is checked with :func:`segments_valid`, so a valid input stays
    valid and the length never increases.

    Parameters
    ----------
    cs : CollisionSpace
    path_W : (k, 3) float64
        Valid polyline (projected).
    rounds : int
        Corner-cutting rounds.
    esc_first, esc_last : float
        Escape lengths allowed at the first / last point (invalid endpoints).
    keepout : Keepout or None
        Every new segment must also be allowed by it (the input path must be, in its direction).

    Returns
    -------
    (k', 3) float64, same endpoints.
    """
    path = np.asarray(path_W, dtype=np.float64)
    if len(path) <= 2:
        return path.copy()
    path = _greedy_shortcut(cs, path, esc_first, esc_last, keepout)
    best = path
    for _ in range(rounds):
        if len(path) <= 2:
            break
        cut = _cut_corners(cs, path, esc_first, esc_last, keepout)
        cut = _greedy_shortcut(cs, cut, esc_first, esc_last, keepout)
        if path_length(cut) < path_length(best) - 1e-9:
            best = cut
        path = cut
    return best


# ---------------------------------------------------------------------------
# OMPL interop: process-wide seed, single-query planners, simplifier


_OMPL_SEED: int | None = None


def seed_ompl(seed: int) -> None:
    """Seed OMPL's process-wide RNG; call once at process start, before any OMPL planner exists.

    OMPL draws the seed of every sampler from one process-wide sequence and
    ignores ``RNG.setSeed`` once a generator exists, so a second call with a
    different seed cannot take effect and raises :class:`ConfigError`.
    """
    global _OMPL_SEED
    import ompl.util as ou

    seed = int(seed)
    if seed < 1:
        raise ConfigError(f"OMPL seeds must be >= 1 (OMPL replaces 0 by 1), got {seed}")
    if _OMPL_SEED is not None:
        if seed != _OMPL_SEED:
            raise ConfigError(f"OMPL is already seeded with {_OMPL_SEED}; the process-wide seed cannot change")
        return
    ou.setLogLevel(ou.LOG_WARN)
    ou.RNG.setSeed(seed)
    _OMPL_SEED = seed


def _ompl_space_info(cs: CollisionSpace):
    """OMPL SpaceInformation on the collision space with the numba segment check as motion validator."""
    import ompl.base as ob

    dim = cs.dim
    space = ob.RealVectorStateSpace(dim)
    bounds = ob.RealVectorBounds(dim)
    for a in range(dim):
        bounds.setLow(a, float(cs.box_lo_W[a]))
        bounds.setHigh(a, float(cs.box_hi_W[a]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    clear = cs.clearance
    ox, oy, oz = (float(x) for x in cs.origin_W)
    v = float(cs.voxel_m)
    r = float(cs.radius_m)
    nx, ny, nz = clear.shape
    zp = float(cs.plane_z_m) if cs.plane_z_m is not None else 0.0

    def is_valid(s) -> bool:
        i = math.floor((s[0] - ox) / v)
        j = math.floor((s[1] - oy) / v)
        k = math.floor(((s[2] if dim == 3 else zp) - oz) / v)
        # OMPL's C++ side needs a Python bool, not numpy.bool_
        return bool(0 <= i < nx and 0 <= j < ny and 0 <= k < nz and clear[i, j, k] >= r)

    class _NumbaMotionValidator(ob.MotionValidator):
        def checkMotion(self, s1, s2, *args):
            if dim == 3:
                return bool(_segment_ok(clear, ox, oy, oz, v, r, s1[0], s1[1], s1[2], s2[0], s2[1], s2[2], 0.0, 0.0))
            return bool(_segment_ok(clear, ox, oy, oz, v, r, s1[0], s1[1], zp, s2[0], s2[1], zp, 0.0, 0.0))

    si.setStateValidityChecker(is_valid)
    mv = _NumbaMotionValidator(si)
    si.setMotionValidator(mv)
    si.setup()
    # keep Python objects referenced by C++ alive as long as si
    return si, (is_valid, mv, space, bounds)


def _ompl_state(si, p, dim):
    s = si.allocState()
    for a in range(dim):
        s[a] = float(p[a])
    return s


def _ompl_path_to_array(path, dim, plane_z):
    n = path.getStateCount()
    out = np.empty((n, 3))
    for i in range(n):
        s = path.getState(i)
        out[i, 0] = s[0]
        out[i, 1] = s[1]
        out[i, 2] = s[2] if dim == 3 else plane_z
    return out


class _IterationBudget:
    """Termination condition that fires after a fixed number of evaluations (deterministic, no clock)."""

    def __init__(self, n: int):
        self.n = int(n)
        self.calls = 0

    def __call__(self) -> bool:
        self.calls += 1
        return self.calls > self.n


def plan_ompl(cs: CollisionSpace, a_W, b_W, planner: str = "bitstar", iterations: int = 2000):
    """Single-query OMPL plan between two points (baseline for :class:`Roadmap`).

    The planner stops after ``iterations`` evaluations of its termination
    condition (about one per planner iteration), not after a wall time.
    Results depend on OMPL's process-wide seed (:func:`seed_ompl`) and on how
    many OMPL samplers the process created before.

    Parameters
    ----------
    cs : CollisionSpace
    a_W, b_W : (3,) float
    planner : {"bitstar", "rrtstar", "informed_rrtstar", "rrtconnect"}
    iterations : int

    Returns
    -------
    path_W : (k, 3) float64 or None
        Exact solutions only.
    """
    import ompl.base as ob
    import ompl.geometric as og

    # not PRMstar: its solve() grows the roadmap in a second C++ thread that calls the Python validity
    # checker while the calling thread holds the GIL -> deadlock (measured); use growRoadmapPtc instead
    makers = {"bitstar": og.BITstar, "rrtstar": og.RRTstar, "informed_rrtstar": og.InformedRRTstar,
              "rrtconnect": og.RRTConnect}
    if planner not in makers:
        raise ConfigError(f"unknown OMPL planner {planner!r} (known: {', '.join(sorted(makers))})")
    a = cs.project(a_W)[0]
    b = cs.project(b_W)[0]
    # `_alive` holds the Python callbacks OMPL points to; it must outlive the planner
    si, _alive = _ompl_space_info(cs)
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(_ompl_state(si, a, cs.dim), _ompl_state(si, b, cs.dim))
    pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    pl = makers[planner](si)
    pl.setProblemDefinition(pdef)
    pl.setup()
    budget = _IterationBudget(iterations)
    pl.solve(ob.PlannerTerminationCondition(budget))
    if not pdef.hasExactSolution():
        return None
    return _ompl_path_to_array(pdef.getSolutionPath(), cs.dim, cs.plane_z_m)


def ompl_simplify(cs: CollisionSpace, path_W: np.ndarray, iterations: int = 200) -> np.ndarray:
    """Run OMPL's PathSimplifier (shortcutting, smoothing) with an iteration budget.

    Randomised with OMPL's process-wide RNG (see :func:`seed_ompl`); both
    endpoints must be valid configurations.

    Parameters
    ----------
    cs : CollisionSpace
    path_W : (k, 3) float64
    iterations : int

    Returns
    -------
    (k', 3) float64
    """
    import ompl.base as ob
    import ompl.geometric as og

    path = cs.project(path_W)
    si, _alive = _ompl_space_info(cs)
    pg = og.PathGeometric(si)
    for p in path:
        pg.append(_ompl_state(si, p, cs.dim))
    simp = og.PathSimplifier(si)
    simp.simplify(pg, ob.PlannerTerminationCondition(_IterationBudget(iterations)))
    return _ompl_path_to_array(pg, cs.dim, cs.plane_z_m)


# ---------------------------------------------------------------------------
# the roadmap façade


@dataclass(frozen=True)
class UpdateStats:
    """What a build / :meth:`Roadmap.update` / :meth:`Roadmap.grow` did (counts)."""

    kept_milestones: int
    dropped_milestones: int
    added_milestones: int
    kept_edges: int
    dropped_edges: int
    added_edges: int


def _prm_k(n: int, dim: int, min_k: int, max_k: int | None = None) -> int:
    """PRM* neighbour count of OMPL's PRMstar, ceil((e + e / d) log n), clipped to [min_k, max_k]."""
    k = min_k if n <= 1 else max(min_k, int(math.ceil((math.e + math.e / dim) * math.log(n))))
    return k if max_k is None else min(k, max_k)


class Roadmap:
    """Multi-query PRM* roadmap of one robot, updated with the map.

    Parameters
    ----------
    clearance_m : (nx, ny, nz) float
        Clearance grid of the current map version (metres, 0 = occupied / unknown).
    spec : GridSpec
        Lattice of ``clearance_m``.
    robot : RobotGeometry
    volume_box_W : ((3,), (3,)) float
        Mission volume; milestones and valid configurations stay inside.
    config : RoadmapConfig
    declared_free_W : ((3,), (3,)) float or None
        Box treated as free on this map version (the robots' start area).

    Notes
    -----
    The constructor samples milestones to the density target of ``config``
    (capped by ``max_new_per_update``), as one :meth:`update` from an empty
    roadmap would.
    """

    def __init__(self, clearance_m: np.ndarray, spec: GridSpec, robot: RobotGeometry, volume_box_W,
                 config: RoadmapConfig = RoadmapConfig(), declared_free_W=None, clearance_known_m=None,
                 unknown_elevation_window_rad: tuple[float, float] = (-math.radians(25.0), math.radians(25.0))):
        if not isinstance(robot, RobotGeometry):
            raise ConfigError(f"robot must be a RobotGeometry, got {type(robot).__name__}")
        self.robot = robot
        self.config = config
        self._box = volume_box_W
        self._growth_step = 0
        self.version = 0
        self._nodes = np.zeros((0, 3))
        self._edges = np.zeros((0, 2), dtype=np.int64)
        self._edge_len = np.zeros(0)
        self._csr_cache: tuple | None = None
        #: (keep-out key, (n_edges,) bool milestone edges it leaves) of the last keep-out queried
        self._keepout_cache: tuple | None = None
        self._main_cache: np.ndarray | None = None
        self._main_tree: cKDTree | None = None
        self._tree: cKDTree | None = None
        self._window = (float(unknown_elevation_window_rad[0]), float(unknown_elevation_window_rad[1]))
        self.cs = collision_space(clearance_m, spec, robot, volume_box_W, declared_free_W, clearance_known_m,
                                  self._window[1], self._window[0])
        self.last_stats = self._densify()

    # -- state ---------------------------------------------------------------

    @property
    def milestones_W(self) -> np.ndarray:
        """(n, 3) float64 copy of the milestone positions."""
        return self._nodes.copy()

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) int64 copy of the undirected edges (i < j)."""
        return self._edges.copy()

    @property
    def n_milestones(self) -> int:
        return len(self._nodes)

    @property
    def n_edges(self) -> int:
        return len(self._edges)

    @property
    def escape_m(self) -> float:
        """Escape length allowed next to a slightly invalid query point."""
        c = self.config.escape_m
        return self.robot.collision_radius_m + 2.0 * self.cs.voxel_m if c is None else float(c)

    def _rng(self) -> np.random.Generator:
        self._growth_step += 1
        return np.random.default_rng((int(self.config.seed), self._growth_step))

    def _invalidate(self) -> None:
        self._csr_cache = None
        self._keepout_cache = None
        self._main_cache = None
        self._main_tree = None
        self._tree = cKDTree(self._nodes) if len(self._nodes) else None

    # -- sampling --------------------------------------------------------------

    def _valid_voxels(self) -> np.ndarray:
        """(n,) int64 flat indices of voxels that are valid and whose centres lie in the box."""
        cs = self.cs
        shape = cs.clearance.shape
        lo_i, hi_i = _voxel_centre_range(cs.origin_W, cs.voxel_m, shape, cs.box_lo_W, cs.box_hi_W)
        if cs.plane_z_m is not None:
            lo_i[2], hi_i[2] = 0, 1
        mask = np.zeros(shape, dtype=bool)
        sub = cs.clearance[lo_i[0]:hi_i[0], lo_i[1]:hi_i[1], lo_i[2]:hi_i[2]] >= cs.radius_m
        mask[lo_i[0]:hi_i[0], lo_i[1]:hi_i[1], lo_i[2]:hi_i[2]] = sub
        return np.flatnonzero(mask)

    def _sample_in_voxels(self, rng, flat: np.ndarray, n: int) -> np.ndarray:
        """n uniform points in the union of voxels ``flat``, rejecting those outside the box."""
        return self._points_in_voxels(rng, flat[rng.integers(0, len(flat), size=n)])

    def _points_in_voxels(self, rng, pick: np.ndarray) -> np.ndarray:
        """One uniform point in each voxel of ``pick`` (flat indices), dropping those outside the box."""
        cs = self.cs
        n = len(pick)
        idx = np.stack(np.unravel_index(pick, cs.clearance.shape), axis=1).astype(np.float64)
        pts = cs.origin_W + (idx + rng.random((n, 3))) * cs.voxel_m
        if cs.plane_z_m is not None:
            pts[:, 2] = cs.plane_z_m
        return pts[cs.in_box(pts)]

    def _block_coords(self, points_W: np.ndarray) -> np.ndarray:
        """(n, 3) int64 world-aligned density block of each point (blocks survive a change of GridSpec)."""
        b = np.floor(points_W / self.config.density_block_m).astype(np.int64)
        if self.cs.plane_z_m is not None:
            b[:, 2] = 0
        return b

    def _block_dither(self, coords: np.ndarray) -> np.ndarray:
        """Fixed pseudo-random offset in [0, 1) per block (hash of its coordinates and the seed)."""
        with np.errstate(over="ignore"):
            c = coords.astype(np.uint64)
            x = (c[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ c[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
                 ^ c[:, 2] * np.uint64(0x165667B19E3779F9) ^ np.uint64(int(self.config.seed) & 0xFFFFFFFF))
            # splitmix64 finaliser
            x ^= x >> np.uint64(30)
            x *= np.uint64(0xBF58476D1CE4E5B9)
            x ^= x >> np.uint64(27)
            x *= np.uint64(0x94D049BB133111EB)
            x ^= x >> np.uint64(31)
        return (x >> np.uint64(11)).astype(np.float64) / float(1 << 53)

    def _densify(self, dropped_nodes: int = 0, kept_edges: int = 0, dropped_edges: int = 0) -> UpdateStats:
        """Add milestones in blocks whose milestone count is below the density target, then connect them.

        A block of valid volume ``V_b`` (m^3, m^2 for ground robots) should
        hold ``t_b = density V_b`` milestones; it receives
        ``floor(t_b + u_b) - have_b`` new ones (if positive), with ``u_b`` a
        fixed per-block dither.  The dither keeps the expected count right
        for fractional targets, and because it does not change between
        updates, an unchanged block never receives more milestones: new
        ones appear only where valid space grew or milestones were dropped.
        """
        cfg = self.config
        cs = self.cs
        rng = self._rng()
        n_old = len(self._nodes)
        room = min(cfg.max_new_per_update, cfg.max_milestones - n_old)
        new = np.zeros((0, 3))
        shape = cs.clearance.shape
        lo_i, hi_i = _voxel_centre_range(cs.origin_W, cs.voxel_m, shape, cs.box_lo_W, cs.box_hi_W)
        if cs.plane_z_m is not None:
            lo_i[2], hi_i[2] = 0, 1
        lo_i, hi_i = lo_i.astype(np.int64), np.maximum(hi_i, lo_i).astype(np.int64)
        if room > 0 and np.all(hi_i > lo_i):
            cell = cs.voxel_m ** cs.dim
            density = cfg.density_per_m3 if cs.dim == 3 else cfg.density_per_m2
            # block coordinate of each voxel index per axis: floor(centre / block), centre computed as
            # origin + (index + 0.5) voxel like the (n, 3) centres of the valid voxels would be
            bcoord = [np.floor((cs.origin_W[a] + (np.arange(shape[a]) + 0.5) * cs.voxel_m) / cfg.density_block_m)
                      .astype(np.int64) for a in range(3)]
            if cs.plane_z_m is not None:
                bcoord[2][:] = 0
            # counts on the blocks of the whole box first, then cut to the blocks holding valid voxels
            box_lo = np.array([bcoord[a][lo_i[a]:hi_i[a]].min() for a in range(3)], np.int64)
            box_dims = np.array([bcoord[a][lo_i[a]:hi_i[a]].max() + 1 for a in range(3)], np.int64) - box_lo
            counts = _count_valid_per_block(cs.clearance, lo_i, hi_i, cs.radius_m, bcoord[0], bcoord[1], bcoord[2],
                                            box_lo, box_dims).reshape(tuple(box_dims.tolist()))
            nz_idx = np.nonzero(counts)
            if len(nz_idx[0]):
                t_lo = np.array([a.min() for a in nz_idx], np.int64)
                t_hi = np.array([a.max() + 1 for a in nz_idx], np.int64)
                counts = counts[t_lo[0]:t_hi[0], t_lo[1]:t_hi[1], t_lo[2]:t_hi[2]]
                lo_b = box_lo + t_lo
                dims = tuple((t_hi - t_lo).tolist())
                n_blocks = int(np.prod(dims))
                valid_per_block = np.ascontiguousarray(counts).reshape(-1)
                have = np.zeros(n_blocks, dtype=np.int64)
                if n_old:
                    nc = self._block_coords(self._nodes) - lo_b
                    inside = np.all((nc >= 0) & (nc < np.asarray(dims)), axis=1)
                    have = np.bincount(np.ravel_multi_index(nc[inside].T, dims), minlength=n_blocks)
                blocks = np.stack(np.unravel_index(np.arange(n_blocks), dims), axis=1) + lo_b
                target = np.floor(valid_per_block * cell * density + self._block_dither(blocks)).astype(np.int64)
                count = np.maximum(0, target - have)
                if count.sum() > room:
                    # over budget: keep a random subset of the wanted samples
                    ids = np.repeat(np.arange(n_blocks), count)
                    ids = np.sort(rng.permutation(ids)[:room])
                    count = np.bincount(ids, minlength=n_blocks)
                if count.sum() > 0:
                    blk = np.repeat(np.arange(n_blocks), count)
                    rank = np.floor(rng.random(len(blk)) * valid_per_block[blk]).astype(np.int64)
                    o = np.lexsort((rank, blk))
                    req_ptr = np.concatenate([[0], np.cumsum(count)]).astype(np.int64)
                    pick = _voxels_of_ranks(cs.clearance, lo_i, hi_i, cs.radius_m, bcoord[0], bcoord[1], bcoord[2],
                                            lo_b, np.asarray(dims, np.int64), req_ptr, rank[o], o.astype(np.int64),
                                            len(blk))
                    new = self._points_in_voxels(rng, pick)
        return self._add_nodes(new, n_old, dropped_nodes, kept_edges, dropped_edges)

    def _add_nodes(self, new: np.ndarray, n_old: int, dropped_nodes=0, kept_edges=None, dropped_edges=0):
        cs = self.cs
        if len(new):
            self._nodes = np.concatenate([self._nodes, new], axis=0)
        n = len(self._nodes)
        added_edges = 0
        if len(new) and n > 1:
            k = min(_prm_k(n, cs.dim, self.config.min_k, self.config.max_k), n - 1)
            tree = cKDTree(self._nodes)
            new_ids = np.arange(n_old, n)
            _, nbr = tree.query(self._nodes[new_ids], k=k + 1)
            src = np.repeat(new_ids, k + 1)
            dst = nbr.reshape(-1)
            m = (dst != src) & (dst < n)
            i = np.minimum(src[m], dst[m])
            j = np.maximum(src[m], dst[m])
            pairs = np.unique(i * n + j)
            i = pairs // n
            j = pairs % n
            ok = segments_valid(cs, self._nodes[i], self._nodes[j])
            e_new = np.stack([i[ok], j[ok]], axis=1)
            self._edges = np.concatenate([self._edges, e_new], axis=0)
            self._edge_len = np.concatenate(
                [self._edge_len, np.linalg.norm(self._nodes[e_new[:, 1]] - self._nodes[e_new[:, 0]], axis=1)])
            added_edges = len(e_new)
        self._invalidate()
        return UpdateStats(n_old, dropped_nodes, len(new),
                           len(self._edges) - added_edges if kept_edges is None else kept_edges,
                           dropped_edges, added_edges)

    def grow(self, n_samples: int) -> UpdateStats:
        """Add ``n_samples`` milestones uniformly in the valid space (fewer at ``max_milestones``)."""
        n_samples = int(n_samples)
        if n_samples < 0:
            raise ConfigError(f"n_samples must be >= 0, got {n_samples}")
        rng = self._rng()
        n_old = len(self._nodes)
        n_samples = min(n_samples, self.config.max_milestones - n_old)
        flat = self._valid_voxels()
        new = self._sample_in_voxels(rng, flat, n_samples) if (n_samples > 0 and len(flat)) else np.zeros((0, 3))
        self.last_stats = self._add_nodes(new, n_old)
        return self.last_stats

    def ensure_milestones(self, n_min: int) -> UpdateStats:
        """Grow until at least ``n_min`` milestones exist (bounded by ``max_milestones``)."""
        missing = int(n_min) - len(self._nodes)
        return self.grow(max(0, missing))

    def update(self, clearance_m: np.ndarray, spec: GridSpec, declared_free_W=None,
               clearance_known_m=None) -> UpdateStats:
        """Move the roadmap to a new map version.

        Keeps milestones that are still valid, re-checks every edge between
        them against the new map, then samples new milestones where the
        density target is not met (new free space, or dropped milestones).

        Parameters
        ----------
        clearance_m : (nx, ny, nz) float
        spec : GridSpec
            May differ from the previous one (the map grew).
        declared_free_W : box or None
            Applies to this map version only.
        clearance_known_m : (nx, ny, nz) float or None
            See :func:`collision_space` (planning through unknown space).

        Returns
        -------
        UpdateStats
        """
        self.cs = collision_space(clearance_m, spec, self.robot, self._box, declared_free_W, clearance_known_m,
                                  self._window[1], self._window[0])
        self.version += 1
        alive = points_valid(self.cs, self._nodes) if len(self._nodes) else np.zeros(0, dtype=bool)
        remap = np.full(len(self._nodes), -1, dtype=np.int64)
        remap[alive] = np.arange(int(alive.sum()))
        e = remap[self._edges] if len(self._edges) else self._edges
        e_alive = np.all(e >= 0, axis=1) if len(e) else np.zeros(0, dtype=bool)
        n_edges_before = len(self._edges)
        self._nodes = self._nodes[alive]
        e = e[e_alive]
        ok = segments_valid(self.cs, self._nodes[e[:, 0]], self._nodes[e[:, 1]]) if len(e) else np.zeros(0, bool)
        self._edges = e[ok]
        self._edge_len = self._edge_len[e_alive][ok]
        self.last_stats = self._densify(int((~alive).sum()), len(self._edges), n_edges_before - len(self._edges))
        return self.last_stats

    # -- queries -----------------------------------------------------------------

    def is_valid(self, points_W: np.ndarray) -> np.ndarray:
        """(n,) bool validity of configurations (ground robots: z ignored)."""
        return points_valid(self.cs, self.cs.project(points_W))

    def segment_valid(self, a_W: np.ndarray, b_W: np.ndarray) -> np.ndarray:
        """(n,) bool validity of the straight segments a[i] -> b[i] (no escape allowance)."""
        a = self.cs.project(a_W)
        b = self.cs.project(b_W)
        if a.shape != b.shape:
            raise InputDataError(f"a_W and b_W must have the same shape, got {a.shape} and {b.shape}")
        return segments_valid(self.cs, a, b)

    def _escape(self, pts: np.ndarray):
        """Per query point: allowed escape length (m,) and usability (in the box, in a free voxel) (m,) bool."""
        cs = self.cs
        clear = cs.voxel_clearance(pts)
        esc = np.where(clear >= cs.radius_m, 0.0, self.escape_m)
        return esc, cs.in_box(pts) & (clear > 0)

    def _leaf_edges(self, pts: np.ndarray, esc: np.ndarray, usable: np.ndarray):
        """Valid segments from query points to their nearest milestones.

        Each usable point tries its ``query_k`` nearest milestones, and
        ``4 query_k`` if none of those is reachable.

        Returns
        -------
        q : (a,) int64 query index ; v : (a,) int64 milestone ; length : (a,) float64 — sorted by q.
        """
        cs = self.cs
        n = len(self._nodes)
        k = int(self.config.query_k)
        qs, vs, ls = [], [], []

        def attempt(ids, kk):
            kk = min(kk, n)
            if kk == 0 or len(ids) == 0:
                return np.zeros(len(ids), dtype=bool)
            d, nbr = self._tree.query(pts[ids], k=kk)
            src = np.repeat(ids, kk)
            dst = np.asarray(nbr).reshape(-1)
            ok = segments_valid(cs, pts[src], self._nodes[dst], esc[src], 0.0)
            qs.append(src[ok])
            vs.append(dst[ok])
            ls.append(np.asarray(d).reshape(-1)[ok])
            return ok.reshape(len(ids), kk).any(axis=1)

        ids = np.flatnonzero(usable)
        got = attempt(ids, k)
        attempt(ids[~got], 4 * k)
        if not qs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        q = np.concatenate(qs)
        v = np.concatenate(vs)
        ln = np.concatenate(ls)
        o = np.argsort(q, kind="stable")
        return q[o], v[o], ln[o]

    def _direct_pairs(self, a_pts, a_esc, a_use, b_pts, b_esc, b_use):
        """Valid straight segments between each point of A and its ``query_k`` nearest points of B, and vice versa.

        Returns
        -------
        ia : (p,) int64 ; ib : (p,) int64 ; length : (p,) float64 — unique pairs.
        """
        k = int(self.config.query_k)
        ua = np.flatnonzero(a_use)
        ub = np.flatnonzero(b_use)
        if len(ua) == 0 or len(ub) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        pairs = []
        kb = min(k + 1, len(ub))
        _, nb = cKDTree(b_pts[ub]).query(a_pts[ua], k=kb)
        pairs.append(np.stack([np.repeat(ua, kb), ub[np.asarray(nb).reshape(-1)]], axis=1))
        ka = min(k + 1, len(ua))
        _, na = cKDTree(a_pts[ua]).query(b_pts[ub], k=ka)
        pairs.append(np.stack([ua[np.asarray(na).reshape(-1)], np.repeat(ub, ka)], axis=1))
        pr = np.unique(np.concatenate(pairs), axis=0)
        ok = segments_valid(self.cs, a_pts[pr[:, 0]], b_pts[pr[:, 1]], a_esc[pr[:, 0]], b_esc[pr[:, 1]])
        pr = pr[ok]
        return pr[:, 0], pr[:, 1], np.linalg.norm(a_pts[pr[:, 0]] - b_pts[pr[:, 1]], axis=1)

    def _symmetric_csr(self):
        if self._csr_cache is None:
            n = len(self._nodes)
            i, j = self._edges[:, 0], self._edges[:, 1]
            g = csr_matrix((np.concatenate([self._edge_len, self._edge_len]),
                            (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
            g.sort_indices()
            self._csr_cache = (g.indptr.astype(np.int64), g.indices.astype(np.int64), g.data.astype(np.float64))
        return self._csr_cache

    def _joined(self, points_W: np.ndarray, main_only: bool) -> np.ndarray:
        """(n,) bool: which configurations have a valid leaf edge to a milestone (of the main part)."""
        pts = self.cs.project(points_W)
        if len(pts) == 0 or len(self._nodes) == 0:
            return np.zeros(len(pts), dtype=bool)
        esc, usable = self._escape(pts)
        q, v, _ = self._leaf_edges(pts, esc, usable)
        return np.isin(np.arange(len(pts)), q[self.main_component()[v]] if main_only else q)

    def connects(self, points_W: np.ndarray) -> np.ndarray:
        """(n,) bool: which configurations join the roadmap (at least one valid leaf edge to a milestone)."""
        return self._joined(points_W, main_only=False)

    def main_component(self) -> np.ndarray:
        """(n_milestones,) bool: the milestones of the roadmap's main part.

        The main part is every connected component with at least :data:`MAIN_COMPONENT_MIN_SHARE`
        of the largest one's milestones; the rest are islands.  Why it matters: a configuration
        whose only leaf edges reach an island (measured twice on the paper's Powerplant: one
        milestone whose edges the map had invalidated, next to a UAV in a tight spot) *connects*,
        yet reaches at most the odd viewpoint next to it; when it reaches none, the planner must
        bring it back onto the main part rather than conclude that no ISE can be reached (that
        ended a single-UAV mission at 55 % coverage).  Two large parts (free space not yet joined
        up) are both main.
        """
        if self._main_cache is None:
            n = len(self._nodes)
            if n == 0:
                self._main_cache = np.zeros(0, dtype=bool)
            else:
                indptr, indices, weights = self._symmetric_csr()
                _, labels = connected_components(csr_matrix((weights, indices, indptr), shape=(n, n)),
                                                 directed=False)
                sizes = np.bincount(labels)
                self._main_cache = sizes[labels] >= MAIN_COMPONENT_MIN_SHARE * sizes.max()
        return self._main_cache

    def joins_main(self, points_W: np.ndarray) -> np.ndarray:
        """(n,) bool: which configurations have a valid leaf edge to the :meth:`main_component` (its main part)."""
        return self._joined(points_W, main_only=True)

    def escape_to_roadmap(self, point_W, known_free_first: bool = True) -> np.ndarray | None:
        """A way back onto the roadmap for a configuration that cannot join it.

        The :meth:`known_free_escape_to_main` where there is one (``known_free_first``; False when the
        caller tried it already).  Otherwise (the last resort of a
        robot that reaches no viewpoint at all) the nearest of the ``4 query_k`` nearest milestones reachable by a straight segment through
        free voxels (clearance > 0: the collision radius is waived along the whole segment, as the
        leaf edges' escape allowance waives it near the start).  The start may lie outside the volume
        box, and the rule that steep segments stay in known free space is waived too: the robot is
        already there, having come the way back (measured: a UAV had sunk below the volume's floor).

        Where no such segment exists, a voxel path out of the tight spot
        (:meth:`_escape_through_voxels`).

        Returns
        -------
        (k, 3) float64 waypoints from the start (``[start, milestone]`` when straight), or None.
        """
        p = self.cs.project(np.asarray(point_W, dtype=np.float64).reshape(1, 3))
        n = len(self._nodes)
        if n == 0:
            return None
        safe = self.known_free_escape_to_main(p[0]) if known_free_first else None
        if safe is not None:
            return safe
        kk = min(4 * int(self.config.query_k), n)
        d, nbr = self._tree.query(p[0], k=kk)
        d, nbr = np.atleast_1d(d), np.atleast_1d(nbr)
        src = np.repeat(p, len(nbr), axis=0)
        dst = np.ascontiguousarray(self._nodes[nbr])
        cs = self.cs
        ok = _segments_ok_serial(cs.clearance, cs.origin_W, cs.voxel_m, cs.radius_m, src, dst,
                                 np.asarray(d, np.float64), np.zeros(len(nbr))) & cs.in_box(dst)
        ok &= self.main_component()[nbr]  # an island would leave the robot as cut off as before
        if ok.any():
            return np.stack([p[0], self._nodes[nbr[int(np.flatnonzero(ok)[0])]]])
        return self._escape_through_voxels(p[0])

    def known_free_escape_to_main(self, point_W) -> np.ndarray | None:
        """A way onto the main part that keeps the collision radius, in known free space only.

        For a robot on an island of the roadmap (it joins only milestones outside
        :meth:`main_component`): the radius is waived only within one collision radius of the
        start (the ball the escape's ObstacleCheck ignores, so that the check does not stop the
        escape it would then be given again), and unknown voxels count as obstacles even where the
        roadmap plans through unknown space.  Measured why: the straight escape of :meth:`escape_to_roadmap`, which
        waives the radius along its whole length, brought a UAV 1 mm from the true surface when
        island robots were sent back with it (46 audit samples, W_th 0.05, 3 UAVs).

        First a straight segment to one of the ``4 query_k`` nearest main-part milestones, then
        the voxel search of :meth:`_escape_through_voxels` in known free space.

        Returns
        -------
        (k, 3) float64 waypoints from the start, or None (no such way: the caller keeps the robot
        where it is rather than risk the surface).
        """
        p = self.cs.project(np.asarray(point_W, dtype=np.float64).reshape(1, 3))
        main = np.flatnonzero(self.main_component())
        if len(main) == 0:
            return None
        if self._main_tree is None:
            self._main_tree = cKDTree(self._nodes[main])
        known = self.cs.known_only()
        kk = min(4 * int(self.config.query_k), len(main))
        d, nbr = self._main_tree.query(p[0], k=kk)
        nbr = main[np.atleast_1d(nbr)]
        src = np.repeat(p, len(nbr), axis=0)
        dst = np.ascontiguousarray(self._nodes[nbr])
        tight = known.voxel_clearance(p)[0] < known.radius_m
        esc = np.full(len(nbr), known.radius_m if tight else 0.0)
        ok = _segments_ok_serial(known.clearance, known.origin_W, known.voxel_m, known.radius_m, src, dst,
                                 esc, np.zeros(len(nbr))) & known.in_box(dst)
        if ok.any():
            return np.stack([p[0], dst[int(np.flatnonzero(ok)[0])]])
        return self._escape_through_voxels(p[0], space=known)

    def _escape_through_voxels(self, start_W: np.ndarray, reach_m: float | None = None,
                               max_reach_vox: int = 24, space: CollisionSpace | None = None) -> np.ndarray | None:
        """A voxel path out of a tight spot to the nearest configuration that joins the roadmap.

        Where no straight segment leads to a milestone (measured: two ground robots in the
        parking lot, whose drifted maps put a wall or a car within their radius, idled for 25
        minutes), search the voxels around the start: never through an occupied voxel; within the
        footprint (centres within the radius minus half a voxel diagonal of the start, the ball the
        escape's ObstacleCheck ignores) any free voxel is passable, beyond it only voxels inside the
        volume box whose clearance keeps the robot clear of what the ObstacleCheck stops for
        (clearance above the radius minus half a voxel diagonal: waiving the radius, as the straight
        escape does, drove drifted ground robots into cars, 288 samples in collision).  The goal is the nearest voxel centre, by path length, that
        :meth:`joins_main`.

        ``space`` is the collision space searched (default the roadmap's own; the known-free
        escape passes one whose unknown voxels are obstacles); the goal joins the roadmap's.

        Returns
        -------
        (k, 3) float64 waypoints from ``start_W`` (corners of the voxel path only), or None.
        """
        cs = self.cs if space is None else space
        vox = cs.voxel_m
        reach = reach_m if reach_m is not None else 4.0 * cs.radius_m + 2.0 * vox
        r_vox = int(min(math.ceil(reach / vox), max_reach_vox))
        shape = np.asarray(cs.clearance.shape)
        c = np.floor((start_W - cs.origin_W) / vox).astype(np.int64)
        if cs.dim == 2:
            c[2] = 0
        if np.any(c < 0) or np.any(c >= shape):
            return None  # nothing is known of the way from outside the grid
        lo = np.maximum(c - r_vox, 0)
        hi = np.minimum(c + r_vox + 1, shape)
        if cs.dim == 2:
            lo[2], hi[2] = 0, shape[2]
        sub = np.ascontiguousarray(cs.clearance[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
        half_diag_m = 0.5 * math.sqrt(cs.dim) * vox
        pass_m = max(cs.radius_m - half_diag_m, 0.0)
        # exempt only voxels wholly inside the ball the ObstacleCheck of the escape ignores
        footprint_vox = pass_m / vox
        start_vox = (start_W - cs.origin_W) / vox - lo
        b_lo, b_hi = _voxel_centre_range(cs.origin_W, vox, shape, cs.box_lo_W, cs.box_hi_W)
        if cs.dim == 2:
            b_lo[2], b_hi[2] = 0, shape[2]
        dist, parent = _escape_search(sub, (c - lo).astype(np.int64), start_vox, pass_m, footprint_vox,
                                      (b_lo - lo).astype(np.int64), (b_hi - lo).astype(np.int64))
        s0 = int(np.ravel_multi_index(tuple(c - lo), sub.shape))
        reached = np.flatnonzero(np.isfinite(dist) & (sub.ravel() >= cs.radius_m))
        reached = reached[reached != s0]
        if len(reached) == 0:
            return None
        order = reached[np.argsort(dist[reached], kind="stable")]
        ijk = np.stack(np.unravel_index(order, sub.shape), axis=1) + lo
        centres = cs.origin_W + (ijk + 0.5) * vox
        if cs.plane_z_m is not None:
            centres[:, 2] = cs.plane_z_m
        inside = cs.in_box(centres)
        order, centres = order[inside], centres[inside]
        goal = -1
        for a in range(0, len(order), 64):  # nearest first; `joins_main` is batched
            hit = np.flatnonzero(self.joins_main(centres[a:a + 64]))
            if len(hit):
                goal = a + int(hit[0])
                break
        if goal < 0:
            return None
        chain = [int(order[goal])]
        while parent[chain[-1]] >= 0:
            chain.append(int(parent[chain[-1]]))
        chain.reverse()
        cells = np.stack(np.unravel_index(np.asarray(chain, np.int64), sub.shape), axis=1)
        pts = cs.origin_W + (cells + lo + 0.5) * vox
        if cs.plane_z_m is not None:
            pts[:, 2] = cs.plane_z_m
        if len(pts) > 2:  # keep the corners of the chain of centres: where the voxel step changes
            step = np.diff(cells, axis=0)
            turn = np.any(step[1:] != step[:-1], axis=1)
            pts = np.vstack([pts[:1], pts[1:-1][turn], pts[-1:]])
        # from the robot to its voxel's centre first: a segment from the robot straight to the first
        # corner would leave the chain by up to half a voxel
        start = start_W.copy()
        if cs.plane_z_m is not None:
            start[2] = cs.plane_z_m
        return np.vstack([start[None], pts])

    def shortest_paths_from(self, sources_W: np.ndarray, targets_W: np.ndarray | None = None) -> np.ndarray:
        """Roadmap path lengths from every source to every target.

        Each query point is joined to its nearest milestones by valid
        segments (see :meth:`_leaf_edges`) and to its nearest points of the
        other set by valid straight segments; a path may therefore use one
        direct segment between the two query points, or the roadmap, but
        never passes through a third query point.

        Parameters
        ----------
        sources_W : (m, 3) float64
        targets_W : (n, 3) float64 or None
            ``None`` = the sources themselves (then the result is symmetric with a 0 diagonal).

        Returns
        -------
        (m, n) float64 metres; ``inf`` when unreachable.
        """
        src = self.cs.project(sources_W)
        same = targets_W is None
        tgt = src if same else self.cs.project(targets_W)
        m, mt = len(src), len(tgt)
        out = np.full((m, mt), np.inf)
        if m == 0 or mt == 0:
            return out
        n = len(self._nodes)
        s_esc, s_use = self._escape(src)
        t_esc, t_use = (s_esc, s_use) if same else self._escape(tgt)
        if n:
            sq, sv, sl = self._leaf_edges(src, s_esc, s_use)
            tq, tv, tl = (sq, sv, sl) if same else self._leaf_edges(tgt, t_esc, t_use)
            s_ptr = np.concatenate([[0], np.cumsum(np.bincount(sq, minlength=m))]).astype(np.int64)
            t_ptr = np.concatenate([[0], np.cumsum(np.bincount(tq, minlength=mt))]).astype(np.int64)
            stop = np.zeros(n, dtype=bool)
            stop[tv] = True
            indptr, indices, weights = self._symmetric_csr()
            out = _leaf_dijkstra(indptr, indices, weights, s_ptr, sv, sl, t_ptr, tv, tl, stop)
        ia, ib, ln = self._direct_pairs(src, s_esc, s_use, tgt, t_esc, t_use)
        np.minimum.at(out, (ia, ib), ln)
        if same:
            out = np.minimum(out, out.T)
            np.fill_diagonal(out, 0.0)
        return out

    def all_pairs(self, points_W: np.ndarray) -> np.ndarray:
        """(m, m) float64 roadmap path lengths between points (symmetric, 0 diagonal, inf unreachable)."""
        return self.shortest_paths_from(points_W, None)

    def point_set(self, points_W: np.ndarray) -> "PointSetDistances":
        """The query graph of a point set, for entries of :meth:`all_pairs` on demand.

        Connects the points exactly as ``all_pairs(points_W)`` does (leaf edges
        to milestones, direct segments to fellow points of *this* set) but runs
        no search yet: :meth:`PointSetDistances.among` and
        :meth:`PointSetDistances.within` then return entries of that matrix,
        bit for bit, at the cost of the searches they need.

        Parameters
        ----------
        points_W : (m, 3) float64

        Returns
        -------
        PointSetDistances
        """
        pts = self.cs.project(points_W)
        m = len(pts)
        n = len(self._nodes)
        esc, use = self._escape(pts)
        if n and m:
            q, v, ln = self._leaf_edges(pts, esc, use)
        else:
            q, v, ln = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        ia, ib, dl = self._direct_pairs(pts, esc, use, pts, esc, use) if m else (q, q, ln)
        csr = self._symmetric_csr() if n else None
        return PointSetDistances(m, n, csr, q, v, ln, ia, ib, dl)

    def _edges_clear_of(self, keepout: Keepout) -> np.ndarray:
        """(n_edges,) bool: milestone edges with both ends outside every sphere of ``keepout`` and not passing
        through one (cached for the last keep-out until the roadmap changes)."""
        key = (keepout.centres_W.tobytes(), keepout.radii_m.tobytes())
        if self._keepout_cache is not None and self._keepout_cache[0] == key:
            return self._keepout_cache[1]
        a, b = self._nodes[self._edges[:, 0]], self._nodes[self._edges[:, 1]]
        keep = np.ones(len(self._edges), dtype=bool)
        for c, r in zip(keepout.centres_W, keepout.radii_m):
            da = np.linalg.norm(a - c, axis=1)
            db = np.linalg.norm(b - c, axis=1)
            keep &= (da >= r) & (db >= r)
            # an edge with both ends outside can enter the sphere only if an end is within its length of it
            near = np.flatnonzero(keep & (np.minimum(da, db) < r + self._edge_len))
            one = Keepout(c[None], np.array([r]))
            # the search may use the edge either way: both ways must be allowed (the rule's slack is directed)
            keep[near] = one.allows(a[near], b[near]) & one.allows(b[near], a[near])
        self._keepout_cache = (key, keep)
        return keep

    def _leaves_out_of(self, point_W: np.ndarray, esc_m: float, keepout: Keepout):
        """Valid segments that the keep-out allows from ``point_W`` (inside a sphere) to the nearest milestones
        outside every sphere.

        Parameters
        ----------
        point_W : (3,) float64
            Projected query point.
        esc_m : float
            Escape length allowed next to it (see :meth:`_escape`).
        keepout : Keepout

        Returns
        -------
        ids : (a,) int64 milestones, at most ``4 query_k``, nearest first ; lengths : (a,) float64 metres.
        """
        reach = 2.0 * float(keepout.radii_m.max()) + 2.0 * self.cs.radius_m
        ids = np.asarray(self._tree.query_ball_point(point_W, reach), np.int64)
        ids = ids[~keepout.contains(self._nodes[ids])] if len(ids) else ids
        if len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        d = np.linalg.norm(self._nodes[ids] - point_W, axis=1)
        o = np.argsort(d, kind="stable")[:4 * int(self.config.query_k)]
        ids, d = ids[o], d[o]
        start = np.repeat(point_W[None], len(ids), axis=0)
        ok = segments_valid(self.cs, start, self._nodes[ids], esc_m, 0.0)
        ok[ok] = keepout.allows(start[ok], self._nodes[ids[ok]])
        return ids[ok], d[ok]

    def _query_graph(self, pts: np.ndarray, keepout: Keepout | None = None):
        """scipy CSR graph of the milestones plus the query points as nodes n .. n+m-1 (for path extraction).

        With ``keepout``, milestones inside a sphere and edges through one are left out, and so are the
        query edges it does not allow from the query point (see :meth:`path`).
        """
        n = len(self._nodes)
        m = len(pts)
        esc, use = self._escape(pts)
        if keepout is None:
            rows, cols, lens = [self._edges[:, 0]], [self._edges[:, 1]], [self._edge_len]
        else:
            ok = self._edges_clear_of(keepout)
            rows, cols, lens = [self._edges[ok, 0]], [self._edges[ok, 1]], [self._edge_len[ok]]
        if n:
            q, v, ln = self._leaf_edges(pts, esc, use)
            if keepout is not None:
                # each leaf the way path() travels it: out of the start (query 0), into the goal (query 1)
                start = q == 0
                ok = np.where(start, keepout.allows(pts[q], self._nodes[v]), keepout.allows(self._nodes[v], pts[q]))
                q, v, ln = q[ok], v[ok], ln[ok]
                if use[0] and keepout.contains(pts[:1])[0]:
                    # the start's nearest milestones lie in its sphere with it: join it to the nearest outside
                    v2, ln2 = self._leaves_out_of(pts[0], float(esc[0]), keepout)
                    new = ~np.isin(v2, v[q == 0])   # a duplicate entry would add up in the sparse matrix
                    q = np.r_[q, np.zeros(int(new.sum()), np.int64)]
                    v, ln = np.r_[v, v2[new]], np.r_[ln, ln2[new]]
                    o = np.argsort(q, kind="stable")
                    q, v, ln = q[o], v[o], ln[o]
            rows.append(q + n)
            cols.append(v)
            lens.append(ln)
        ia, ib, ln = self._direct_pairs(pts, esc, use, pts, esc, use)
        sel = ia < ib
        if keepout is not None:
            # from the lower query index (the start of path()) to the higher
            sel &= keepout.allows(pts[ia], pts[ib])
        rows.append(ia[sel] + n)
        cols.append(ib[sel] + n)
        lens.append(ln[sel])
        # zero-length edges would vanish from a sparse matrix; keep them with a tiny length
        w = np.maximum(np.concatenate(lens), 1e-12)
        g = csr_matrix((w, (np.concatenate(rows), np.concatenate(cols))), shape=(n + m, n + m))
        return g, esc

    def path(self, a_W: np.ndarray, b_W: np.ndarray, simplify: bool = True,
             keepout: Keepout | None = None) -> np.ndarray | None:
        """Collision-free path from ``a_W`` to ``b_W``.

        Parameters
        ----------
        a_W, b_W : (3,) float
        simplify : bool
            Shorten the roadmap path with :func:`shorten_path` (deterministic).
        keepout : Keepout or None
            Spheres the path must not enter (teammates standing still; it may
            leave one it starts in): no path to a goal inside one (unless the
            goal is the start: no motion), and the search and the shortening
            use only segments the keep-out allows, each the way it is flown.

        Returns
        -------
        (k, 3) float64 waypoints from a to b (ground robots: on the plane), or
        ``None`` when b is unreachable.
        """
        pts = self.cs.project(np.stack([np.asarray(a_W, float).reshape(3), np.asarray(b_W, float).reshape(3)]))
        n = len(self._nodes)
        if np.all(pts[0] == pts[1]) and self.cs.voxel_clearance(pts[:1])[0] > 0 and self.cs.in_box(pts[:1])[0]:
            return pts.copy()
        if keepout is not None and len(keepout) == 0:
            keepout = None
        if keepout is not None and keepout.contains(pts[1:])[0]:
            return None
        # An undirected search keeps the rule: the goal is outside every sphere and so are the milestones it
        # uses; milestone edges are allowed both ways, the start's edges leaving it, the goal's entering it
        graph, esc = self._query_graph(pts, keepout)
        dist, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
        if not np.isfinite(dist[n + 1]):
            return None
        chain = [n + 1]
        while chain[-1] != n:
            chain.append(int(pred[chain[-1]]))
        chain.reverse()
        allpts = np.concatenate([self._nodes, pts], axis=0)
        raw = allpts[chain]
        if not simplify:
            return raw
        return shorten_path(self.cs, raw, self.config.shorten_rounds, float(esc[0]), float(esc[1]), keepout)


class PointSetDistances:
    """Roadmap path lengths among one set of query points, searched for on demand.

    Made by :meth:`Roadmap.point_set`.  Every value returned equals the
    corresponding entry of ``Roadmap.all_pairs(points_W)`` bit for bit: the
    same leaf edges and direct segments are used, the entry is the element-wise
    minimum of both search directions and the direct segments, and a Dijkstra
    with positive arc lengths settles each node at the same floating-point
    distance whatever set of targets (or distance limit) stops it.

    Parameters
    ----------
    n_points : int
    n_nodes : int
        Milestones of the roadmap.
    csr : (indptr, indices, weights) or None
        Symmetric CSR graph of the roadmap (None without milestones).
    leaf_q, leaf_v : (a,) int64 ; leaf_len : (a,) float64
        Leaf edges point ``leaf_q`` -- milestone ``leaf_v``, sorted by point.
    direct_a, direct_b : (p,) int64 ; direct_len : (p,) float64
        Valid straight segments between points of the set.
    """

    def __init__(self, n_points: int, n_nodes: int, csr, leaf_q, leaf_v, leaf_len, direct_a, direct_b, direct_len):
        self.n_points = int(n_points)
        self.n_nodes = int(n_nodes)
        self._csr = csr
        self._leaf_ptr = np.concatenate([[0], np.cumsum(np.bincount(leaf_q, minlength=self.n_points))]).astype(
            np.int64)
        self._leaf_v = np.asarray(leaf_v, np.int64)
        self._leaf_len = np.asarray(leaf_len, np.float64)
        self._da = np.asarray(direct_a, np.int64)
        self._db = np.asarray(direct_b, np.int64)
        self._dl = np.asarray(direct_len, np.float64)

    def _check_idx(self, idx) -> np.ndarray:
        idx = np.arange(self.n_points, dtype=np.int64) if idx is None else np.asarray(idx, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_points):
            raise InputDataError(f"point indices must lie in [0, {self.n_points})")
        if np.unique(idx).size != idx.size:
            raise InputDataError("point indices must be distinct")
        return idx

    def _leaves_of(self, idx: np.ndarray):
        """Leaf edges of the points ``idx`` renumbered 0 .. k-1: (ptr (k+1,), node, length), original order."""
        counts = self._leaf_ptr[idx + 1] - self._leaf_ptr[idx]
        ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        take = np.repeat(self._leaf_ptr[idx] - ptr[:-1], counts) + np.arange(ptr[-1])
        return ptr, self._leaf_v[take], self._leaf_len[take]

    def _direct_within(self, idx: np.ndarray):
        """Direct segments with both ends in ``idx``: (local a, local b, length)."""
        loc = np.full(self.n_points, -1, dtype=np.int64)
        loc[idx] = np.arange(idx.size)
        a, b = loc[self._da], loc[self._db]
        keep = (a >= 0) & (b >= 0)
        return a[keep], b[keep], self._dl[keep]

    def among(self, idx=None) -> np.ndarray:
        """Dense ``all_pairs(points_W)[np.ix_(idx, idx)]``.

        Parameters
        ----------
        idx : (k,) int, distinct, or None (all points)

        Returns
        -------
        (k, k) float64 metres, symmetric, 0 diagonal, ``inf`` unreachable.
        """
        idx = self._check_idx(idx)
        k = idx.size
        out = np.full((k, k), np.inf)
        if k and self._csr is not None:
            ptr, node, length = self._leaves_of(idx)
            stop = np.zeros(self.n_nodes, dtype=bool)
            stop[node] = True
            indptr, indices, weights = self._csr
            out = _leaf_dijkstra(indptr, indices, weights, ptr, node, length, ptr, node, length, stop)
        a, b, ln = self._direct_within(idx)
        np.minimum.at(out, (a, b), ln)
        out = np.minimum(out, out.T)
        np.fill_diagonal(out, 0.0)
        return out

    def within(self, limit_m: float, idx=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every off-diagonal pair of ``idx`` whose ``all_pairs`` length is below ``limit_m``.

        One Dijkstra per point, cut off at ``limit_m``: the cost follows the
        number of milestones within ``limit_m`` of a point, not the roadmap's size.

        Parameters
        ----------
        limit_m : float
            > 0.
        idx : (k,) int, distinct, or None (all points)

        Returns
        -------
        rows, cols : (p,) int64
            Local indices into ``idx``; both orientations of every pair, sorted by (row, col).
        dist_m : (p,) float64
            Exactly ``all_pairs(points_W)[idx[rows], idx[cols]]``.
        """
        if not (limit_m > 0):
            raise ConfigError(f"limit_m must be > 0, got {limit_m}")
        idx = self._check_idx(idx)
        k = idx.size
        parts_i, parts_j, parts_d = [], [], []
        if k and self._csr is not None:
            ptr, node, length = self._leaves_of(idx)
            q = np.repeat(np.arange(k, dtype=np.int64), np.diff(ptr))
            o = np.argsort(node, kind="stable")
            n2t_ptr = np.concatenate([[0], np.cumsum(np.bincount(node, minlength=self.n_nodes))]).astype(np.int64)
            indptr, indices, weights = self._csr
            sources = np.arange(k, dtype=np.int64)
            cap = 64
            while sources.size:
                out_t = np.empty(sources.size * cap, np.int64)
                out_d = np.empty(sources.size * cap)
                out_n = np.zeros(sources.size, np.int64)
                _leaf_dijkstra_bounded(indptr, indices, weights, ptr, node, length, sources, n2t_ptr, q[o], length[o],
                                       k, float(limit_m), cap, out_t, out_d, out_n)
                fits = out_n <= cap
                rows = np.repeat(sources[fits], out_n[fits])
                slot = np.repeat(np.flatnonzero(fits) * cap, out_n[fits]) + \
                    (np.arange(rows.size) - np.repeat(np.cumsum(out_n[fits]) - out_n[fits], out_n[fits]))
                parts_i.append(rows)
                parts_j.append(out_t[slot])
                parts_d.append(out_d[slot])
                # the few points with more neighbours than room search again with room for all
                cap = int(out_n.max()) if (~fits).any() else cap
                sources = sources[~fits]
        a, b, ln = self._direct_within(idx)
        parts_i.append(a)
        parts_j.append(b)
        parts_d.append(ln)
        i = np.concatenate(parts_i)
        j = np.concatenate(parts_j)
        d = np.concatenate(parts_d)
        off = (i != j) & (d < limit_m)
        i, j, d = i[off], j[off], d[off]
        # symmetrise with the minimum over both directions (as all_pairs does)
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        key = lo * k + hi
        order = np.lexsort((d, key))
        key, d = key[order], d[order]
        first = np.r_[True, key[1:] != key[:-1]] if key.size else np.zeros(0, bool)
        key, d = key[first], d[first]
        lo, hi = key // max(k, 1), key % max(k, 1)
        rows = np.concatenate([lo, hi])
        cols = np.concatenate([hi, lo])
        dist = np.concatenate([d, d])
        o = np.lexsort((cols, rows))
        return rows[o], cols[o], dist[o]
