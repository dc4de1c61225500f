"""Low-level safety and efficiency checks of Sect. VI-B: traffic, obstacles, utility, redundancy.

Pure functions on plain arrays: the agent core (or the base station in the
centralized architecture) calls them with its latest knowledge and turns the
verdicts into commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.occupancy import MotionRule, checked_hits, motion_obstacle
from fleetscan.common.errors import ConfigError


# ---------------------------------------------------------------------------- TrafficPolicy
@dataclass(frozen=True)
class TrafficConfig:
    """When a teammate counts as a conflict."""

    #: extra distance kept beyond the sum of both collision radii
    safety_margin_m: float = 1.0
    #: look-ahead time: the conflict zone grows with speed * horizon
    horizon_s: float = 4.0
    #: half-angle of the cone ahead of the robot in which a teammate blocks it
    front_half_angle_rad: float = math.radians(70.0)
    #: a teammate slower than this counts as stationary (see traffic_policy)
    stationary_speed_mps: float = 0.05
    #: a robot held this long by a stationary teammate in its way (idle, or itself waiting) drops its path
    #: and asks for a new one (two robots that wait for each other would wait for ever)
    stationary_block_replan_s: float = 10.0
    #: how much of its own recent track a robot keeps to back off along, when it stands in the way of a
    #: teammate with right of way that waits for it and no side step is free (0: never back off)
    back_off_track_m: float = 16.0
    #: robot kinds that use the route rules (a standing teammate blocks by our path over the horizon, an idle
    #: robot steps off a busy teammate's known route, a robot in a waiting teammate's way backs off; see
    #: RobotCore._traffic): measured better for ground robots in rooms (the test arena's deadlocks) and worse
    #: for UAVs on the Powerplant (5 UAVs, seeds 0-1, every column lower; one trial with 7.5 s of contact)
    route_rule_kinds: tuple = ("ugv",)

    def __post_init__(self) -> None:
        if not (self.safety_margin_m >= 0 and math.isfinite(self.safety_margin_m)):
            raise ConfigError(f"safety_margin_m must be finite and >= 0, got {self.safety_margin_m}")
        if not (self.horizon_s >= 0 and math.isfinite(self.horizon_s)):
            raise ConfigError(f"horizon_s must be finite and >= 0, got {self.horizon_s}")
        if not 0 < self.front_half_angle_rad < math.pi:
            raise ConfigError(f"front_half_angle_rad must be in (0, pi), got {self.front_half_angle_rad}")
        if not self.stationary_speed_mps >= 0:
            raise ConfigError(f"stationary_speed_mps must be >= 0, got {self.stationary_speed_mps}")
        if not self.stationary_block_replan_s > 0:
            raise ConfigError(f"stationary_block_replan_s must be > 0, got {self.stationary_block_replan_s}")
        if not (self.back_off_track_m >= 0 and math.isfinite(self.back_off_track_m)):
            raise ConfigError(f"back_off_track_m must be finite and >= 0, got {self.back_off_track_m}")
        kinds = tuple(self.route_rule_kinds)
        if any(k not in ("uav", "ugv") for k in kinds):
            raise ConfigError(f"route_rule_kinds must list robot kinds 'uav' / 'ugv', got {list(kinds)}")
        object.__setattr__(self, "route_rule_kinds", kinds)


@dataclass(frozen=True)
class PeerState:
    robot_id: int
    position_W: np.ndarray  # (3,)
    yaw_rad: float
    speed_mps: float
    collision_radius_m: float
    idle: bool
    #: (3,) m/s from its last two odometry fixes; None: unknown (its heading x speed stands in)
    velocity_W: np.ndarray | None = None
    #: 'uav' or 'ugv': a ground robot drives along its yaw (or straight back, backing off), a UAV need not
    kind: str = "uav"

    def motion_W(self, horizon_s: float) -> np.ndarray:
        """Where it goes over ``horizon_s`` (3,): its velocity if known, else along its heading at its speed."""
        if self.velocity_W is not None:
            return np.asarray(self.velocity_W, float) * horizon_s
        return np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0]) * self.speed_mps * horizon_s

    def heading_W(self, moving_speed_mps: float) -> np.ndarray:
        """The horizontal unit direction (3,) it goes: its measured velocity where it moves faster than
        ``moving_speed_mps`` over the ground, else its yaw.

        A UAV's yaw is not its track while it turns to a viewpoint's yaw on the way (or looks at a wall it
        flies along): a teammate flying sideways at us would not *face* us by its yaw.  A standing one
        (turning, dwelling, waiting) has no track, and its yaw is the best guess of where it goes next.
        A ground robot's yaw is its heading (it turns first, then drives; backing off, it reverses along
        it): measured, its track in place of its yaw deadlocked the two ground robots of the test arena
        (both held by the other to the 1800 s cap, against 190 s to completion).
        """
        if self.velocity_W is not None and self.kind == "uav":
            v = np.asarray(self.velocity_W, float)
            ground_speed = math.hypot(float(v[0]), float(v[1]))
            if ground_speed > max(moving_speed_mps, 1e-9):
                return np.array([v[0] / ground_speed, v[1] / ground_speed, 0.0])
        return np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])


@dataclass(frozen=True)
class TrafficVerdict:
    """``hold``: wait where you are; ``evade_to_W``: step aside to this point first (or None)."""

    hold: bool
    blocking_id: int | None
    evade_to_W: np.ndarray | None = None
    #: the teammate we wait for is stationary (idle, or waiting itself: it may not move off our way)
    blocking_stationary: bool = False
    #: it has right of way, stands facing us (it waits for us) and no side step is free: we must back
    #: off the way we came (:func:`back_off_point`), or both wait for ever
    back_off: bool = False


def is_standing(idle: bool, speed_mps: float, stationary_speed_mps: float) -> bool:
    """Does a robot count as standing still: idle (no path), or slower than ``stationary_speed_mps``
    (dwelling, turning, waiting)?  The TrafficPolicy's rule, and the planners' (paths keep clear of it)."""
    return idle or speed_mps <= stationary_speed_mps


def traffic_policy(robot_id: int, position_W, travel_dir_W, speed_mps: float, radius_m: float,
                   peers: list[PeerState], config: TrafficConfig, is_free=None,
                   ahead_W: np.ndarray | None = None) -> TrafficVerdict:
    """Decide whether a robot may go on, must wait, or must step aside.

    Priority: the lower robot id has right of way.  A robot that must give way
    waits while the teammate is in the cone ahead of it and within the conflict
    distance; if the teammate with right of way is itself blocked by us
    (head-on), we step aside perpendicularly to the line between us, when
    ``is_free(point) -> bool`` confirms the spot is free (and no teammate stands
    there).  The robot with right of way still waits for a moving teammate ahead
    when both going on as now (its track, or its yaw where it stands; our travel direction) would bring them
    closer than both radii plus the margin within the horizon: we catch up with it,
    or it crosses our way (measured on the main job before: 7.5 s of contact, closest
    pair 1.01 m centre to centre, with 1 m radii).

    Stationary teammates (idle ones, which have no path, and busy ones that stand:
    dwelling, turning, or waiting themselves; the planners do not know robots as
    obstacles) block every robot, whatever its priority, whose motion over the
    horizon -- a straight line along ``travel_dir_W`` at ``speed_mps`` -- would
    come closer to them than both radii plus the safety margin while approaching
    them; one that moves away, or passes farther off, goes on.  Measured on the
    generated test scene before this rule: a UAV flew through its idle teammate
    (0.11 m centre to centre), and the robot with right of way flew to 1.77 m of
    a teammate that was waiting for it.  The verdict says so
    (``blocking_stationary``); the caller decides how long to wait
    (``TrafficConfig.stationary_block_replan_s``).

    Parameters
    ----------
    position_W, travel_dir_W : (3,) float
        Our position and direction of travel (need not be unit; zero = standing).
    peers : list of PeerState
    is_free : callable or None
        Free-space test for evasion points; None = never evade, only wait.
    ahead_W : (k, 3) float or None
        Our path over the horizon (``speed_mps * horizon_s`` of it, from ``position_W``): a standing
        teammate blocks us when that comes closer to it than the safe distance, not when the straight
        line along ``travel_dir_W`` does (measured: in the test arena a robot with right of way waited
        for ever for a teammate 2.5 m off its route, because the line to its next waypoint, 0.4 m
        ahead, went on past the turn towards the teammate, which waited for it in turn).  None: that
        straight line.
    """
    p = np.asarray(position_W, float)
    d = np.asarray(travel_dir_W, float)
    dn = float(np.linalg.norm(d))
    if dn < 1e-9:   # standing (a vertical climb or descent is motion too)
        return TrafficVerdict(False, None)
    d = d / dn
    others = [np.asarray(q.position_W, float) for q in peers if q.robot_id != robot_id]
    cos_front = math.cos(config.front_half_angle_rad)
    # teammates slower than this are standing: their yaw is their heading (PeerState.heading_W)
    moving = config.stationary_speed_mps
    reach = d * speed_mps * config.horizon_s                      # our straight-line motion over the horizon
    def stationary(peer: PeerState) -> bool:
        return is_standing(peer.idle, peer.speed_mps, config.stationary_speed_mps)

    for peer in sorted(peers, key=lambda s: s.robot_id):
        if peer.robot_id == robot_id or not stationary(peer):
            continue
        rel = np.asarray(peer.position_W, float) - p
        dist = float(np.linalg.norm(rel))
        if dist < 1e-9 or float(rel @ d) / dist < cos_front:
            continue
        safe = radius_m + peer.collision_radius_m + config.safety_margin_m
        if ahead_W is not None and len(ahead_W) >= 2:
            closest = polyline_distance(np.asarray(peer.position_W, float), ahead_W)   # of our path
        else:
            closest = _closest_approach(rel, reach)   # of our straight-line motion to the standing teammate
        if closest < safe and closest < dist - 1e-6:
            evade = None
            back_off = False
            if peer.robot_id < robot_id and not peer.idle and _faces(peer, -rel / dist, cos_front, moving):
                # it has right of way and stands facing us: it waits for us, so we are the one to move off
                evade = _side_step(p, rel, safe, is_free, others)
                back_off = evade is None
            return TrafficVerdict(True, peer.robot_id, evade, blocking_stationary=True, back_off=back_off)
    for peer in sorted(peers, key=lambda s: s.robot_id):
        if peer.robot_id == robot_id or stationary(peer):
            continue
        rel = np.asarray(peer.position_W, float) - p
        dist = float(np.linalg.norm(rel))
        safe = radius_m + peer.collision_radius_m + config.safety_margin_m
        conflict = safe + speed_mps * config.horizon_s
        if peer.robot_id > robot_id:
            # a moving teammate without right of way: we wait too if, both going on as now, we would come
            # closer than the safe distance within the horizon (we catch up with it, or it crosses our way).
            # Whether it gives way to us cannot be told from its odometry (its heading is not its travel
            # direction while it turns): measured, a robot turning at a viewpoint was taken for one giving
            # way, and the robot with right of way flew to 1.14 m of it
            # anywhere ahead of us, not only in the cone: measured (5 TSGA UAVs, Powerplant), two robots
            # converged side by side, each 74-78 deg off the other's track, outside both cones: neither
            # waited, and they came to 0.31 m (13 s of contact)
            if dist < 1e-9 or dist > conflict + peer.speed_mps * config.horizon_s or float(rel @ d) <= 0.0:
                continue
            # our motion relative to it over the horizon (its measured velocity where known: its heading is
            # not its track while it turns to a viewpoint's yaw on the way)
            if _closest_approach(rel, reach - peer.motion_W(config.horizon_s)) < safe:
                return TrafficVerdict(True, peer.robot_id, None)
            continue
        if dist > conflict + peer.speed_mps * config.horizon_s or dist < 1e-9:
            continue
        cos_ahead = float(rel @ d) / dist
        if cos_ahead < math.cos(config.front_half_angle_rad) or dist > conflict:
            # outside the cone (or beyond the conflict distance) it still has right of way where we would
            # close in on it: measured (5 NNB UAVs, Powerplant, seed 1), two robots flew east 15 deg apart,
            # the one with right of way 0-3 deg ahead of the other's beam (so it ignored it, behind), 72-75 deg
            # off the other's track (outside that one's cone): neither waited, 4.5 s of contact, 1.66 m
            closest = _closest_approach(rel, reach - peer.motion_W(config.horizon_s))
            if float(rel @ d) > 0.0 and closest < safe and closest < dist - 1e-6:
                return TrafficVerdict(True, peer.robot_id, None)
            continue
        # the teammate with right of way: does it face us (head-on)?
        evade = None
        if _faces(peer, -rel / dist, cos_front, moving):
            evade = _side_step(p, rel, radius_m + peer.collision_radius_m + config.safety_margin_m, is_free,
                               others)
        return TrafficVerdict(True, peer.robot_id, evade)
    return TrafficVerdict(False, None)


def closest_on_polyline(point_W: np.ndarray, polyline_W: np.ndarray) -> tuple[np.ndarray, int]:
    """The polyline's (k >= 1, 3) point nearest to ``point_W`` (3,), and the index of its segment
    (0 for a single point)."""
    p = np.asarray(point_W, float)
    poly = np.asarray(polyline_W, float).reshape(-1, 3)
    if len(poly) == 1:
        return poly[0].copy(), 0
    a, ab = poly[:-1], np.diff(poly, axis=0)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    foot = a + t[:, None] * ab
    k = int(np.argmin(np.linalg.norm(foot - p, axis=1)))
    return foot[k], k


def polyline_distance(point_W: np.ndarray, polyline_W: np.ndarray) -> float:
    """Distance from a point (3,) to a polyline (k >= 1, 3)."""
    return float(np.linalg.norm(closest_on_polyline(point_W, polyline_W)[0] - np.asarray(point_W, float)))


def side_steps_off(point_W: np.ndarray, polyline_W: np.ndarray, safe_m: float) -> list[np.ndarray]:
    """The two horizontal spots ``safe_m`` off the polyline's segment nearest to ``point_W``, on either side
    of it, the nearer first (at the point's height; empty for a single point or a vertical segment)."""
    p = np.asarray(point_W, float)
    poly = np.asarray(polyline_W, float).reshape(-1, 3)
    if len(poly) < 2:
        return []
    foot, k = closest_on_polyline(p, poly)
    direction = (poly[k + 1] - poly[k])[:2]
    n = float(np.linalg.norm(direction))
    if n < 1e-9:
        return []
    side = np.array([-direction[1], direction[0], 0.0]) / n
    out = []
    for sign in (1.0, -1.0):
        cand = foot + sign * safe_m * side
        cand[2] = p[2]
        out.append(cand)
    return sorted(out, key=lambda c: float(np.linalg.norm(c - p)))


def path_ahead(position_W, waypoints_W: np.ndarray, length_m: float) -> np.ndarray:
    """The first ``length_m`` of the path from ``position_W`` through ``waypoints_W`` (k, 3) -> (m, 3)."""
    pts = [np.asarray(position_W, float).reshape(3)]
    left = float(length_m)
    for w in np.asarray(waypoints_W, float).reshape(-1, 3):
        seg = float(np.linalg.norm(w - pts[-1]))
        if seg < 1e-9:
            continue
        if seg >= left:
            pts.append(pts[-1] + (left / seg) * (w - pts[-1]))
            break
        pts.append(w.copy())
        left -= seg
    return np.asarray(pts)


def _closest_approach(rel: np.ndarray, motion: np.ndarray) -> float:
    """Smallest distance to a point at ``rel`` while moving straight by ``motion`` (both (3,), metres)."""
    t = min(max(float(rel @ motion) / max(float(motion @ motion), 1e-12), 0.0), 1.0)
    return float(np.linalg.norm(rel - t * motion))


def _faces(peer: PeerState, unit_to_us: np.ndarray, cos_front: float, moving_speed_mps: float) -> bool:
    """Is ``unit_to_us`` (unit vector from the peer to us) in the cone ahead of where the peer goes
    (:meth:`PeerState.heading_W`)?"""
    return float(unit_to_us @ peer.heading_W(moving_speed_mps)) > cos_front


def _side_step(p: np.ndarray, rel: np.ndarray, step_m: float, is_free, others=()) -> np.ndarray | None:
    """A spot ``step_m`` beside ``p``, perpendicular (horizontally) to ``rel``, that ``is_free`` accepts and
    that is at least ``step_m`` from every position in ``others`` (the teammates)."""
    if is_free is None:
        return None
    side = np.array([-rel[1], rel[0], 0.0])
    side_n = float(np.linalg.norm(side))
    if side_n < 1e-9:
        return None
    step = step_m * side / side_n
    for cand in (p + step, p - step):
        if _clear_of(cand, others, step_m) and is_free(cand):
            return cand
    return None


def _clear_of(point: np.ndarray, others, dist_m: float) -> bool:
    """Is ``point`` at least ``dist_m`` from every position in ``others`` (the teammates)?"""
    return all(float(np.linalg.norm(point - q)) >= dist_m for q in others)


def back_off_point(track_W: np.ndarray, position_W, step_m: float, is_free,
                   min_step_m: float = 0.0) -> tuple[np.ndarray, int] | None:
    """Where to back off to along our own track: the farthest point up to ``step_m`` back along it
    that ``is_free(point) -> bool`` accepts (a straight move there keeps the radius in known free space).

    For a robot that stands in the way of a teammate with right of way which waits for it (two
    robots facing each other in a passage too narrow to step aside: measured, two UGVs in the test
    arena held for each other, dropped their paths every 10 s and re-planned the same ones, for 120 s
    of a 370 s mission).  The way we came was free when we drove it.

    Parameters
    ----------
    track_W : (k, 3) float
        Our recent positions, oldest first (the newest is near ``position_W``).
    position_W : (3,) float
    step_m : float
        How far to go back along the track (the teammates' safe distance).
    min_step_m : float
        A point closer than this to ``position_W`` is not worth the move.

    Returns
    -------
    (point_W (3,), index) or None
        ``index``: the track row the point lies at or after (the rows before it are still behind us).
    """
    track = np.asarray(track_W, dtype=np.float64).reshape(-1, 3)
    prev = np.asarray(position_W, dtype=np.float64).reshape(3)
    start = prev.copy()
    walked = 0.0
    candidates: list[tuple[np.ndarray, int]] = []
    for i in range(len(track) - 1, -1, -1):
        seg = float(np.linalg.norm(track[i] - prev))
        if seg < 1e-9:
            continue
        if walked + seg >= step_m:
            candidates.append((prev + (step_m - walked) / seg * (track[i] - prev), i))
            break
        walked += seg
        candidates.append((track[i].copy(), i))
        prev = track[i]
    for point, i in reversed(candidates):   # the farthest first
        if float(np.linalg.norm(point - start)) >= max(min_step_m, 1e-6) and is_free(point):
            return point, i
    return None


def make_way(robot_id: int, position_W, speed_mps: float, radius_m: float, peers: list[PeerState],
             config: TrafficConfig, is_free) -> tuple[int, np.ndarray] | None:
    """Where an idle robot should step to, out of a busy teammate's way (None: nobody needs it to).

    An idle robot stays where it is, and the planners do not know robots as obstacles, so a
    teammate's path may lead through it; that teammate then waits for it (:func:`traffic_policy`).
    The idle robot moves off when a busy teammate within the conflict distance heads at it (its track
    where it moves, else its yaw: :meth:`PeerState.heading_W`) and would, going on that way at
    ``speed_mps`` over the horizon, come closer than both radii plus the margin: it steps that far
    aside, perpendicularly to the teammate's heading, to a spot
    ``is_free(point) -> bool`` accepts.

    Returns
    -------
    (teammate id, point_W (3,)) or None
    """
    if is_free is None:
        return None
    p = np.asarray(position_W, float)
    cos_front = math.cos(config.front_half_angle_rad)
    moving = config.stationary_speed_mps
    for peer in sorted(peers, key=lambda s: s.robot_id):
        if peer.robot_id == robot_id or peer.idle:
            continue
        to_us = p - np.asarray(peer.position_W, float)
        dist = float(np.linalg.norm(to_us))
        safe = radius_m + peer.collision_radius_m + config.safety_margin_m
        if dist < 1e-9 or dist > safe + speed_mps * config.horizon_s or not _faces(peer, to_us / dist, cos_front,
                                                                                      moving):
            continue
        heading = peer.heading_W(moving)
        if _closest_approach(to_us, heading * speed_mps * config.horizon_s) >= safe:
            continue
        # away from its line, on the side we are on (the other side would bring us back across it)
        side = np.array([-heading[1], heading[0], 0.0])
        if float(side @ to_us) < 0:
            side = -side
        point = p + safe * side
        if _clear_of(point, [np.asarray(q.position_W, float) for q in peers if q.robot_id != robot_id], safe) \
                and is_free(point):
            return peer.robot_id, point
    return None


# ---------------------------------------------------------------------------- ObstacleCheck
def known_free_segment(a_W, b_W, tsdf: np.ndarray, weight: np.ndarray, w_th: float, spec: GridSpec,
                       radius_m: float, rule: MotionRule | None = None, hits: np.ndarray | None = None) -> bool:
    """Is every voxel within ``radius_m`` of the segment a--b observed free (weight >= w_th, phi beyond
    ``rule.max_phi_m``)?

    For moves that no planner made (a side step): unknown voxels (weight below ``w_th``, the weight
    from which a voxel is known free for motion) count as obstacles, and so do voxels outside the grid,
    those within the rule's phi band, and (``rule.min_hits > 0``) voxels with that many surface
    returns (``hits``, (nx, ny, nz) uint8) and ``phi < rule.hits_max_phi_m`` or ``rule.hits_always`` returns.
    """
    rule = MotionRule(w_th) if rule is None else rule
    hits_max_phi_m = rule.hits_max_phi_m
    phi_min = max(0.0, float(rule.max_phi_m))
    hits, min_hits = checked_hits(hits, rule.min_hits, tsdf.shape)
    pts = densify(np.stack([np.asarray(a_W, float).reshape(3), np.asarray(b_W, float).reshape(3)]),
                  0.5 * spec.voxel_m)
    r_vox = int(math.ceil(radius_m / spec.voxel_m))
    offs = np.stack(np.meshgrid(*[np.arange(-r_vox, r_vox + 1)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    shape = np.asarray(spec.shape)
    for q in pts:
        c = spec.world_to_index(q[None])[0]
        idx = c + offs
        centres = np.asarray(spec.origin_W, float) + (idx + 0.5) * spec.voxel_m
        idx = idx[np.linalg.norm(centres - q, axis=1) <= radius_m]
        if np.any(idx < 0) or np.any(idx >= shape):
            return False
        if not _all_known_free(idx.astype(np.int64), tsdf, weight, hits, np.float32(w_th), np.float32(phi_min),
                               np.float32(rule.min_weight), np.float32(rule.max_phi_m), min_hits,
                               np.float32(hits_max_phi_m), int(rule.hits_always)):
            return False
    return True


@njit(cache=True)
def _all_known_free(idx, tsdf, weight, hits, w_known, phi_min, w_obs, phi_obs, min_hits, hits_phi,
                    hits_always):  # pragma: no cover - compiled
    """Every voxel of ``idx`` ((n, 3) int, inside the grid) known (``weight >= w_known``), beyond
    ``phi_min``, and no obstacle by the motion rule (:func:`motion_obstacle`, its hits clauses)."""
    for n in range(idx.shape[0]):
        i, j, k = idx[n, 0], idx[n, 1], idx[n, 2]
        phi, w = tsdf[i, j, k], weight[i, j, k]
        if not (w >= w_known and phi > phi_min):
            return False
        hit = hits[i, j, k] if min_hits > 0 else 0
        if motion_obstacle(phi, w, hit, w_obs, phi_obs, min_hits, hits_phi, hits_always):
            return False
    return True


@njit(cache=True)
def _min_obstacle_distance(points, tsdf, weight, w_th, phi_max, origin, voxel, radius, k_lo, k_hi, hits, min_hits,
                           hits_phi, hits_always):
    """Nearest occupied voxel centre to the points; with ``k_lo <= k_hi`` (ground robots) only the
    layers ``k_lo..k_hi`` count, at their horizontal distance.  With ``min_hits > 0`` a voxel with
    ``hits >= min_hits`` and ``phi < hits_phi`` (or ``hits >= hits_always > 0``) is occupied too."""
    nx, ny, nz = tsdf.shape
    r_vox = int(math.ceil(radius / voxel))
    planar = k_lo <= k_hi
    best = np.inf
    for p in range(points.shape[0]):
        ci = int(math.floor((points[p, 0] - origin[0]) / voxel))
        cj = int(math.floor((points[p, 1] - origin[1]) / voxel))
        ck = int(math.floor((points[p, 2] - origin[2]) / voxel))
        k0, k1 = (k_lo, k_hi) if planar else (ck - r_vox, ck + r_vox)
        for i in range(ci - r_vox, ci + r_vox + 1):
            if i < 0 or i >= nx:
                continue
            for j in range(cj - r_vox, cj + r_vox + 1):
                if j < 0 or j >= ny:
                    continue
                for k in range(k0, k1 + 1):
                    if k < 0 or k >= nz:
                        continue
                    hit = hits[i, j, k] if min_hits > 0 else 0
                    if motion_obstacle(tsdf[i, j, k], weight[i, j, k], hit, w_th, phi_max, min_hits, hits_phi,
                                       hits_always):
                        dx = origin[0] + (i + 0.5) * voxel - points[p, 0]
                        dy = origin[1] + (j + 0.5) * voxel - points[p, 1]
                        dz = 0.0 if planar else origin[2] + (k + 0.5) * voxel - points[p, 2]
                        dd = math.sqrt(dx * dx + dy * dy + dz * dz)
                        if dd < best:
                            best = dd
    return best


def densify(waypoints_W: np.ndarray, step_m: float) -> np.ndarray:
    """Points every ``step_m`` along a polyline (k, 3) -> (n, 3), endpoints included."""
    w = np.asarray(waypoints_W, float).reshape(-1, 3)
    if len(w) < 2:
        return w.copy()
    out = [w[:1]]
    for a, b in zip(w[:-1], w[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step_m)))
        t = (np.arange(1, n + 1) / n)[:, None]
        out.append(a + t * (b - a))
    return np.vstack(out)


def obstacle_check(waypoints_W: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, spec: GridSpec,
                   collision_radius_m: float, rule: MotionRule, z_band_W: tuple[float, float] | None = None,
                   hits: np.ndarray | None = None) -> tuple[bool, float]:
    """ObstacleCheck: is newly seen surface within the collision radius of the remaining path?

    Parameters
    ----------
    waypoints_W : (k, 3) float
        The remaining path, starting at the robot's position.
    rule : MotionRule
        Which voxels are obstacles (``MissionPlanner.motion_rule``: any surface evidence, from
        ``PlannerConfig.obstacle_min_weight``, within the phi band, and the surface returns).
    z_band_W : (z_min, z_max) or None
        Ground robots: only surfaces between these heights (above the floor, up to the top of
        the body) are obstacles, at their horizontal distance; None = 3-D distance (UAVs).
    hits : (nx, ny, nz) uint8, optional
        Surface returns per voxel (read only when ``rule.min_hits > 0``).

    Returns
    -------
    blocked : bool
    min_distance_m : float
        Distance from the path to the nearest occupied voxel centre (inf if none nearby).
    """
    hits, min_hits = checked_hits(hits, rule.min_hits, tsdf.shape)
    pts = densify(waypoints_W, 0.5 * spec.voxel_m)
    if len(pts) == 0:
        return False, math.inf
    # a voxel centre can sit half a diagonal closer than the surface it stands for
    k_lo, k_hi = 0, -1
    if z_band_W is not None:
        k_lo = int(math.floor((z_band_W[0] - spec.origin_W[2]) / spec.voxel_m))
        k_hi = int(math.floor((z_band_W[1] - spec.origin_W[2]) / spec.voxel_m))
        k_lo, k_hi = max(k_lo, 0), min(k_hi, spec.shape[2] - 1)
        if k_hi < k_lo:
            return False, math.inf
    d = _min_obstacle_distance(pts, tsdf, weight, np.float32(rule.min_weight), np.float32(rule.max_phi_m),
                               spec.origin_array, spec.voxel_m, collision_radius_m, k_lo, k_hi, hits, min_hits,
                               np.float32(rule.hits_max_phi_m), int(rule.hits_always))
    return bool(d < collision_radius_m - 0.5 * math.sqrt(3) * spec.voxel_m), float(d)


def outside_start_footprint(rest_W: np.ndarray, start_W: np.ndarray, radius_m: float) -> np.ndarray:
    """The part of a remaining path that lies beyond ``radius_m`` of ``start_W``.

    An escape path (:meth:`fleetscan.agent.planning.roadmap.Roadmap.escape_to_roadmap`) leaves a
    spot where the map puts surface within the collision radius of the robot; the ObstacleCheck
    of such a path measures only the samples past that footprint, or it would stop the robot for
    the very surface it is moving away from.  (So while the robot is inside the footprint, a
    surface near its first metre of path is not checked either: the escape planned those voxels
    clear by the ObstacleCheck's own margin, beyond the footprint.)

    Parameters
    ----------
    rest_W : (k, 3) float
        The remaining path, starting at the robot's position.
    start_W : (3,) float
        Where the escape started.
    radius_m : float

    Returns
    -------
    (m, 3) float64, m <= k + 1: from the first point at ``radius_m`` of ``start_W`` on (empty when the
    path never leaves the footprint).
    """
    pts = np.asarray(rest_W, dtype=np.float64)
    c = np.asarray(start_W, dtype=np.float64)
    for i in range(len(pts)):
        if np.linalg.norm(pts[i] - c) > radius_m:
            if i == 0:
                return pts.copy()
            # the segment's exit point from the sphere: |a + t (b - a) - c| = r, t in (0, 1]
            a, b = pts[i - 1], pts[i]
            d, f = b - a, a - c
            qa, qb, qc = float(d @ d), 2.0 * float(f @ d), float(f @ f) - radius_m * radius_m
            t = (-qb + math.sqrt(max(qb * qb - 4.0 * qa * qc, 0.0))) / (2.0 * qa)
            return np.vstack([a + min(max(t, 0.0), 1.0) * d, pts[i:]])
    return np.zeros((0, 3))


def path_obstacle_check(rest_W: np.ndarray, start_W: np.ndarray, maps, collision_radius_m: float,
                        rule: MotionRule, z_band_W: tuple[float, float] | None = None,
                        skip_start: bool = False) -> bool:
    """ObstacleCheck of a path's remaining part on one or more maps (any map's evidence blocks).

    What lies within the collision radius of the path's start is not checked when the path is
    an escape (``skip_start``) or when the start itself is within the check's margin of surface
    on any map: that surface is where the robot stood, not surface newly seen on its way, and
    checking it stops every path from there, the way out included (measured: a ground robot
    standing 0.46 m from a wall, 0.005 m inside the margin, had 30 paths in 60 s dropped as
    blocked, every one clear beyond its first 0.55 m).  The rest of the path is checked in full,
    so a path from such a spot towards the surface is still blocked.

    Parameters
    ----------
    rest_W : (k, 3) float
        The remaining path, starting at the robot's position.
    start_W : (3,) float
        Where the path started (an escape's start is kept when the path is rebuilt).
    maps : sequence of TsdfMap-like
        Objects with ``tsdf``, ``weight``, ``spec`` and ``hits``.
    skip_start : bool
        An escape path: the start's footprint is left out without testing it.

    Returns
    -------
    bool
        The path is blocked.
    """
    start = np.asarray(start_W, dtype=np.float64).reshape(1, 3)
    if not skip_start:
        skip_start = any(obstacle_check(start, m.tsdf, m.weight, m.spec, collision_radius_m, rule, z_band_W,
                                        m.hits)[0] for m in maps)
    if skip_start:
        rest_W = outside_start_footprint(rest_W, start[0], collision_radius_m)
        if len(rest_W) == 0:
            return False
    return any(obstacle_check(rest_W, m.tsdf, m.weight, m.spec, collision_radius_m, rule, z_band_W, m.hits)[0]
               for m in maps)


def body_z_band(robot, floor_z_m: float, voxel_m: float) -> tuple[float, float] | None:
    """Height band a ground robot's body occupies (above the floor voxels, up to its camera); None for a UAV.

    It starts 2.5 voxels above the floor: the layer 1.5 voxels up collects the floor's own surface
    returns at grazing angles (two of them make an obstacle), and with it in the band the roadmap
    walled a drifting UGV in on the open floor of the test arena (idle from 264 s to the 600 s cap).

    Parameters
    ----------
    robot : RobotConfig
    """
    if robot.kind != "ugv":
        return None
    return (floor_z_m + 2.5 * voxel_m, floor_z_m + max(robot.camera_mount_height_m, voxel_m) + voxel_m)


# ---------------------------------------------------------------------------- UtilityCheck
def utility_check(remaining_viewpoint_ises: list[np.ndarray], still_ise) -> np.ndarray:
    """UtilityCheck: which remaining viewpoints still have an unscanned ISE to see.

    Parameters
    ----------
    remaining_viewpoint_ises : list of (n_i, 3) int arrays
        For each remaining viewpoint of the path, the ISE voxels it was planned to scan.
    still_ise : callable
        ``still_ise(indices (n, 3)) -> (n,) bool`` against the latest map.

    Returns
    -------
    useful : (len(remaining),) bool
    """
    if not remaining_viewpoint_ises:
        return np.zeros(0, dtype=bool)
    sizes = [len(a) for a in remaining_viewpoint_ises]
    if sum(sizes) == 0:
        return np.zeros(len(sizes), dtype=bool)
    flat = np.concatenate([np.asarray(a, np.int64).reshape(-1, 3) for a in remaining_viewpoint_ises])
    alive = np.asarray(still_ise(flat), dtype=bool)
    out = np.zeros(len(sizes), dtype=bool)
    start = 0
    for i, n in enumerate(sizes):
        out[i] = bool(alive[start:start + n].any()) if n else False
        start += n
    return out


# ---------------------------------------------------------------------------- RedundancyCheck
def redundancy_check(my_id: int, my_keys: np.ndarray, my_eta_s: np.ndarray,
                     peer_paths: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """RedundancyCheck (distributed mode): viewpoints a teammate reaches first.

    A viewpoint (identified by its spatial key) assigned to several robots goes
    to the one with the earliest estimated arrival; ties go to the lower id.

    Parameters
    ----------
    my_keys, my_eta_s : (k,) arrays
        Our remaining viewpoint keys and arrival-time estimates.
    peer_paths : dict robot_id -> (keys (k_j,), eta_s (k_j,))

    Returns
    -------
    lost : (k,) bool
        True where a teammate has priority.
    """
    lost = np.zeros(len(my_keys), dtype=bool)
    for pid, (keys, etas) in peer_paths.items():
        if pid == my_id or len(keys) == 0:
            continue
        common, i_me, i_peer = np.intersect1d(my_keys, keys, return_indices=True)
        for key, a, b in zip(common, i_me, i_peer):
            if key < 0:
                continue
            if etas[b] < my_eta_s[a] or (etas[b] == my_eta_s[a] and pid < my_id):
                lost[a] = True
    return lost
