"""Built-in procedural scenes: deterministic meshes made of primitives.

The five benchmark environments of the reference paper (Sect. VII-2 and
VIII-2) are rebuilt here from boxes, prisms and surfaces of revolution, so
that every test and benchmark runs without downloads.  They are stand-ins
with the documented sizes and the features that make reconstruction hard
(occlusions, overhangs, concave corners, thin parts), not copies of the
original models.

Rules every builder follows
---------------------------
* Metres, z up, ground (or floor) at z = 0, centred in x and y.
* Parts are concatenated, not united.  Faces that would lie inside the union
  or on top of another part's face are left out: the underside of a part that
  rests on something (the ground, a lower tier, a wall), the wall tops under a
  ceiling, the ends of a pipe that enter a wall.  The evaluation mesh thus has
  few invisible faces and no large coplanar overlaps (which would make ray
  hits ambiguous).
* Surfaces of revolution (flues, tanks, the statue's robe) are revolved 2-D
  profiles ``(r, z)`` walked with the solid on the left, so normals face out.
* Cylinders use :data:`SECTIONS` segments: a few thousand triangles per scene
  keep ray casting fast.

Every builder returns a :class:`Layout`: the structure mesh and, for indoor
scenes, the interior box robots move in and the start area inside it.  The
scene façade (``sims.scenes``) adds the ground, the flight volume and the
per-scene parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from fleetscan.common.errors import ConfigError

#: segments around the axis of every surface of revolution
SECTIONS = 24

Box = tuple[tuple[float, float, float], tuple[float, float, float]]

_AXES = {"-x": (0, -1.0), "+x": (0, 1.0), "-y": (1, -1.0), "+y": (1, 1.0), "-z": (2, -1.0), "+z": (2, 1.0)}


@dataclass(frozen=True, eq=False)
class Layout:
    """What a builder makes.

    Attributes
    ----------
    structure : trimesh.Trimesh
        Ground-truth surface (walls and ceilings of indoor scenes included,
        the ground / floor excluded).
    interior_W : ((3,), (3,)) or None
        Indoor scenes: the box (lo, hi) robots move in; None outdoors.
    start_area_W : ((3,), (3,)) or None
        Indoor scenes: the box where robots start (z = floor); None outdoors,
        where the façade puts it in the margin around the structure.
    """

    structure: trimesh.Trimesh
    interior_W: Box | None = None
    start_area_W: Box | None = None


# ---------------------------------------------------------------------------
# primitives


def _box(lo, hi, drop: tuple[str, ...] = ()) -> trimesh.Trimesh:
    """Axis-aligned box [lo, hi] without the sides named in ``drop`` ("-x" ... "+z")."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if not np.all(hi > lo):
        raise ConfigError(f"box must satisfy lo < hi, got {lo.tolist()} .. {hi.tolist()}")
    T = np.eye(4)
    T[:3, 3] = (lo + hi) / 2.0
    mesh = trimesh.creation.box(extents=hi - lo, transform=T)
    return _drop_sides(mesh, drop)


def _drop_sides(mesh: trimesh.Trimesh, drop: tuple[str, ...]) -> trimesh.Trimesh:
    if not drop:
        return mesh
    normals = mesh.face_normals
    keep = np.ones(len(mesh.faces), dtype=bool)
    for name in drop:
        axis, sign = _AXES[name]
        keep &= ~(normals[:, axis] * sign > 0.999)
    return trimesh.Trimesh(mesh.vertices.copy(), mesh.faces[keep], process=False)


def _triangulate_ccw(poly_xy: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple counter-clockwise polygon.

    Parameters
    ----------
    poly_xy : (n, 2) float64
        Vertices in counter-clockwise order, no three consecutive collinear.

    Returns
    -------
    tris : (n - 2, 3) int64
        Counter-clockwise triangles (indices into ``poly_xy``).
    """
    idx = list(range(len(poly_xy)))
    tris: list[tuple[int, int, int]] = []

    def cross(o, a, b) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    while len(idx) > 3:
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = poly_xy[i0], poly_xy[i1], poly_xy[i2]
            if cross(a, b, c) <= 1e-12:  # reflex or flat corner: not an ear
                continue
            others = [poly_xy[j] for j in idx if j not in (i0, i1, i2)]
            if any(cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0 for p in others):
                continue
            tris.append((i0, i1, i2))
            del idx[k]
            break
        else:
            raise ConfigError("prism footprint is not a simple counter-clockwise polygon")
    tris.append((idx[0], idx[1], idx[2]))
    return np.asarray(tris, dtype=np.int64)


def _prism(poly_xy, z0: float, z1: float, drop_bottom: bool = True, drop_top: bool = False) -> trimesh.Trimesh:
    """Vertical extrusion of a simple counter-clockwise footprint between z0 and z1."""
    P = np.asarray(poly_xy, dtype=np.float64)
    n = len(P)
    area2 = float(np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1]))
    if area2 <= 0:
        raise ConfigError("prism footprint must be counter-clockwise")
    verts = np.vstack([np.column_stack([P, np.full(n, z0)]), np.column_stack([P, np.full(n, z1)])])
    i = np.arange(n)
    j = (i + 1) % n
    faces = [np.column_stack([i, j, j + n]), np.column_stack([i, j + n, i + n])]
    cap = _triangulate_ccw(P)
    if not drop_top:
        faces.append(cap + n)
    if not drop_bottom:
        faces.append(cap[:, ::-1])
    return trimesh.Trimesh(verts, np.vstack(faces), process=False)


def _revolved(profile_rz, center_xyz=(0.0, 0.0, 0.0), sections: int = SECTIONS) -> trimesh.Trimesh:
    """Surface of revolution of a (r, z) profile about the vertical axis through ``center_xyz``.

    The profile is walked with the solid on its left (e.g. up the outside, in
    across the top), which makes the normals face outwards.
    """
    T = np.eye(4)
    T[:3, 3] = center_xyz
    return trimesh.creation.revolve(np.asarray(profile_rz, dtype=np.float64), sections=sections, transform=T)


def _along(mesh: trimesh.Trimesh, p0, p1) -> trimesh.Trimesh:
    """Move a mesh built along +z from the origin so that +z points from p0 to p1."""
    p0 = np.asarray(p0, dtype=np.float64)
    d = np.asarray(p1, dtype=np.float64) - p0
    T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], d / np.linalg.norm(d))
    T[:3, 3] = p0
    mesh.apply_transform(T)
    return mesh


def _cylinder(p0, p1, radius: float, cap0: bool = True, cap1: bool = True) -> trimesh.Trimesh:
    """Cylinder from p0 to p1; an end without a cap is open (it enters another part)."""
    length = float(np.linalg.norm(np.subtract(p1, p0)))
    prof = ([(0.0, 0.0)] if cap0 else []) + [(radius, 0.0), (radius, length)] + ([(0.0, length)] if cap1 else [])
    return _along(_revolved(prof), p0, p1)


def _cone(base, tip, radius: float) -> trimesh.Trimesh:
    """Open-based cone (its base is buried in another part)."""
    length = float(np.linalg.norm(np.subtract(tip, base)))
    return _along(_revolved([(radius, 0.0), (0.0, length)]), base, tip)


def _sphere(center, radius: float, n_lat: int = 12) -> trimesh.Trimesh:
    t = np.linspace(0.0, math.pi, n_lat + 1)
    prof = np.column_stack([radius * np.sin(t), -radius * np.cos(t)])
    prof[0, 0] = prof[-1, 0] = 0.0
    return _revolved(prof, center)


def _assemble(parts: list[trimesh.Trimesh], ground_z: float = 0.0) -> trimesh.Trimesh:
    """Concatenate parts and drop downward faces lying on the ground (never visible)."""
    mesh = trimesh.util.concatenate(parts)
    mesh.merge_vertices()
    on_ground = np.all(np.abs(mesh.vertices[mesh.faces][:, :, 2] - ground_z) < 1e-9, axis=1)
    down = mesh.face_normals[:, 2] < -0.999
    mesh.update_faces(~(on_ground & down))
    mesh.remove_unreferenced_vertices()
    return mesh


def _hall(lo, hi, roof_overhang_m: float, roof_thickness_m: float) -> list[trimesh.Trimesh]:
    """Box building whose roof slab overhangs its walls (the walls stop under the slab)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    z_slab = hi[2] - roof_thickness_m
    walls = _box(lo, (hi[0], hi[1], z_slab), drop=("-z", "+z"))
    o = roof_overhang_m
    slab = _box((lo[0] - o, lo[1] - o, z_slab), (hi[0] + o, hi[1] + o, hi[2]))
    return [walls, slab]


# ---------------------------------------------------------------------------
# outdoor scenes (UAVs)


def powerplant() -> Layout:
    """Industrial plant, 65 x 42 x 15 m (x in [-32.5, 32.5], y in [-21, 21]).

    Halls of 3.5 to 13 m with overhanging roof slabs and a clerestory, an
    L-shaped office, a workshop with a cantilevered canopy on posts, a pipe
    rack on portal frames and a pipe bridge between two halls, three tanks
    (cone and flat roofs), a spherical gas holder on legs, and a row of five
    hollow flues whose rims are exactly at 15 m, fed by ducts from the boiler
    house.
    """
    parts: list[trimesh.Trimesh] = []
    # turbine hall with a raised clerestory; its slab reaches x = -32.5
    parts += _hall((-32.0, -4.0, 0.0), (-6.0, 10.0, 10.0), roof_overhang_m=0.5, roof_thickness_m=0.4)
    parts.append(_box((-28.0, 0.0, 10.0), (-10.0, 6.0, 11.5), drop=("-z",)))
    # boiler house
    parts += _hall((-2.0, 0.0, 0.0), (12.0, 14.0, 13.0), roof_overhang_m=0.4, roof_thickness_m=0.4)
    # pipe bridge between the two halls (open ends enter the walls)
    for y in (4.0, 7.0):
        parts.append(_cylinder((-6.0, y, 7.0), (-2.0, y, 7.0), 0.4, cap0=False, cap1=False))
    # five flues behind the boiler house: hollow tubes, rim at 15 m, ducts at 8-9.2 m
    for x in (-0.2, 2.7, 5.6, 8.5, 11.4):
        parts.append(_revolved([(1.1, 0.0), (1.1, 15.0), (0.85, 15.0), (0.85, 12.0), (0.0, 12.0)], (x, 18.0, 0.0)))
        parts.append(_box((x - 0.6, 14.0, 8.0), (x + 0.6, 17.3, 9.2), drop=("-y",)))
    # storage shed on the north edge (reaches y = 21)
    parts.append(_box((-14.0, 17.0, 0.0), (-4.0, 21.0, 3.5)))
    # workshop in the south-east corner with a rooftop unit and a canopy on posts
    parts.append(_box((14.0, -21.0, 0.0), (32.5, -8.0, 5.0)))
    parts.append(_box((20.0, -18.0, 5.0), (24.0, -14.0, 6.2), drop=("-z",)))
    parts.append(_box((16.0, -8.0, 4.2), (30.0, -4.5, 4.5), drop=("-y",)))
    for x in (16.3, 23.0, 29.7):
        parts.append(_box((x - 0.15, -4.95, 0.0), (x + 0.15, -4.65, 4.2), drop=("+z",)))
    # L-shaped office in the south-west corner
    parts.append(_box((-30.0, -21.0, 0.0), (-18.0, -12.0, 7.0)))
    parts.append(_box((-18.0, -21.0, 0.0), (-12.0, -16.0, 4.0), drop=("-x",)))
    # pipe rack south of the boiler house: portal frames carrying two pipes
    for x in (-1.0, 5.0, 11.0, 17.0):
        for y in (-3.2, -0.8):
            parts.append(_box((x - 0.15, y - 0.15, 0.0), (x + 0.15, y + 0.15, 5.25), drop=("+z",)))
        parts.append(_box((x - 0.15, -3.35, 5.25), (x + 0.15, -0.65, 5.55)))
    for y in (-2.5, -1.5):
        parts.append(_cylinder((-6.0, y, 5.9), (20.0, y, 5.9), 0.35, cap0=False, cap1=True))
    # tanks: two with cone roofs, one flat, a pipe from the boiler house into the first
    for cx, cy in ((24.0, 6.0), (24.0, 15.0)):
        parts.append(_revolved([(3.0, 0.0), (3.0, 8.0), (0.0, 9.5)], (cx, cy, 0.0)))
    parts.append(_revolved([(2.0, 0.0), (2.0, 6.0), (0.0, 6.0)], (30.0, 10.0, 0.0)))
    parts.append(_cylinder((12.0, 6.0, 3.0), (21.3, 6.0, 3.0), 0.3, cap0=False, cap1=False))
    # spherical gas holder on four legs (the legs end just inside the sphere)
    parts.append(_sphere((-24.0, 15.0, 5.5), 2.5))
    for a in np.deg2rad([45.0, 135.0, 225.0, 315.0]):
        x, y = -24.0 + 2.0 * math.cos(a), 15.0 + 2.0 * math.sin(a)
        parts.append(_cylinder((x, y, 0.0), (x, y, 4.4), 0.15, cap0=True, cap1=False))
    return Layout(_assemble(parts))


def sol() -> Layout:
    """Statue on a pedestal, 20 x 20 x 60 m.

    A three-tier pedestal (20 x 20, 14 x 14 with an overhanging cornice,
    9 x 9 m; top at 26 m) carries a figure of round surfaces: a tapered robe
    with shoulders, a neck, a spherical head with a crown band and seven
    radiating spikes, a left arm holding a tilted tablet and a raised right arm
    (tilted cylinder) with a torch whose flame tip is at 60 m.
    """
    parts: list[trimesh.Trimesh] = [
        _box((-10.0, -10.0, 0.0), (10.0, 10.0, 8.0)),
        _box((-7.0, -7.0, 8.0), (7.0, 7.0, 17.4), drop=("-z", "+z")),
        _box((-7.6, -7.6, 17.4), (7.6, 7.6, 18.0)),
        _box((-4.5, -4.5, 18.0), (4.5, 4.5, 26.0), drop=("-z",)),
    ]
    # robe to neck; the neck's open top is inside the head
    robe = [(3.6, 26.0), (3.5, 30.0), (3.2, 34.0), (2.9, 38.0), (2.6, 42.0), (2.7, 44.5),
            (2.2, 45.5), (1.0, 46.2), (0.9, 47.6)]
    parts.append(_revolved(robe))
    head_c = np.array([0.0, 0.0, 48.6])
    parts.append(_sphere(head_c, 1.5))
    # crown band (a thin closed ring clear of the head) and seven spikes fanned over the front
    parts.append(_revolved([(1.4, 49.2), (1.55, 49.2), (1.55, 49.7), (1.4, 49.7), (1.4, 49.2)]))
    for az in np.deg2rad(np.linspace(-170.0, -10.0, 7)):  # the statue faces -y
        d = np.array([math.cos(az) * math.cos(math.radians(20.0)), math.sin(az) * math.cos(math.radians(20.0)),
                      math.sin(math.radians(20.0))])
        root = head_c + [0.0, 0.0, 0.6]  # spikes start buried in the head
        parts.append(_cone(root + 0.8 * d, root + 2.7 * d, 0.22))
    # left arm down the side holding a tablet tilted against the robe
    parts.append(_cylinder((-1.9, 0.0, 44.5), (-3.0, -0.6, 39.0), 0.5, cap0=False, cap1=True))
    tablet = _box((-0.3, -1.1, -1.6), (0.3, 1.1, 1.6))
    T = trimesh.transformations.rotation_matrix(math.radians(15.0), [0.0, 1.0, 0.0])
    T[:3, 3] = (-3.2, -1.0, 39.5)
    tablet.apply_transform(T)
    parts.append(tablet)
    # raised right arm, torch handle, and cup + flame (one profile, flame tip at 60 m)
    shoulder = np.array([1.9, 0.0, 44.5])
    hand = shoulder + 9.0 * np.array([math.sin(math.radians(15.0)), 0.0, math.cos(math.radians(15.0))])
    parts.append(_cylinder(shoulder, hand, 0.55, cap0=False, cap1=True))
    parts.append(_cylinder((hand[0], 0.0, hand[2] - 0.2), (hand[0], 0.0, 55.5), 0.35, cap0=False, cap1=False))
    parts.append(_revolved([(0.35, 55.5), (1.0, 57.0), (0.7, 57.0), (0.0, 60.0)], (hand[0], 0.0, 0.0)))
    return Layout(_assemble(parts))


def city_block() -> Layout:
    """City block, 30 x 30 x 12 m: seven buildings separated by 3 m alleys.

    Heights 4 to 12 m; one L-shaped building (a prism on an L footprint, so
    its inner corner is a clean concave edge), a rooftop bulkhead, a
    cantilevered canopy, and a water tank on short legs on a roof.
    """
    parts: list[trimesh.Trimesh] = [
        _box((-15.0, 6.0, 0.0), (-8.0, 15.0, 12.0)),
        _prism([(-5.0, 9.0), (2.0, 9.0), (2.0, 2.0), (6.0, 2.0), (6.0, 15.0), (-5.0, 15.0)], 0.0, 8.0),
        _box((9.0, 5.0, 0.0), (15.0, 15.0, 10.0)),
        _box((11.0, 8.0, 10.0), (14.0, 12.0, 11.5), drop=("-z",)),
        _box((-15.0, -15.0, 0.0), (-9.0, 3.0, 6.0)),
        _box((-6.0, -15.0, 0.0), (1.0, -1.0, 9.0)),
        _box((1.0, -12.0, 3.5), (3.0, -4.0, 3.8), drop=("-x",)),
        _box((4.0, -15.0, 0.0), (15.0, -9.0, 4.0)),
        _box((9.0, -6.0, 0.0), (15.0, 2.0, 7.0)),
        _revolved([(0.0, 8.0), (1.0, 8.0), (1.0, 9.5), (0.0, 9.5)], (12.0, -2.0, 0.0)),
    ]
    for dx, dy in ((-0.6, -0.6), (0.6, -0.6), (0.6, 0.6), (-0.6, 0.6)):
        parts.append(_cylinder((12.0 + dx, -2.0 + dy, 7.0), (12.0 + dx, -2.0 + dy, 8.0), 0.1, cap0=False, cap1=False))
    return Layout(_assemble(parts))


# ---------------------------------------------------------------------------
# indoor scenes (ground robots)


def _room_walls(half_x: float, half_y: float, height: float, thickness: float,
                drop_tops: bool) -> list[trimesh.Trimesh]:
    """Four walls just outside the interior [-hx, hx] x [-hy, hy]; the x-walls butt into the y-walls."""
    t = thickness
    top = ("+z",) if drop_tops else ()
    return [
        _box((-half_x - t, -half_y - t, 0.0), (half_x + t, -half_y, height), drop=top),
        _box((-half_x - t, half_y, 0.0), (half_x + t, half_y + t, height), drop=top),
        _box((-half_x - t, -half_y, 0.0), (-half_x, half_y, height), drop=("-y", "+y") + top),
        _box((half_x, -half_y, 0.0), (half_x + t, half_y, height), drop=("-y", "+y") + top),
    ]


def arena() -> Layout:
    """Indoor test arena, 8 x 7 x 2 m interior, open top.

    Four 0.1 m walls close the room; the central obstacle is a block with an
    overhanging top slab (a table-like shape, so the space under the rim is
    occluded from most views) and a post beside it.
    """
    parts = _room_walls(4.0, 3.5, 2.0, 0.1, drop_tops=False)
    parts.append(_box((-0.6, -0.4, 0.0), (0.6, 0.4, 0.8), drop=("+z",)))
    parts.append(_box((-0.9, -0.6, 0.8), (0.9, 0.6, 1.0)))
    parts.append(_cylinder((1.5, 0.8, 0.0), (1.5, 0.8, 1.5), 0.2))
    interior = ((-4.0, -3.5, 0.0), (4.0, 3.5, 2.0))
    start = ((-3.3, -2.8, 0.0), (-1.2, -1.4, 0.0))
    return Layout(_assemble(parts), interior, start)


_CAR_BODY = (1.8, 4.2, 0.8)   # width, length, height of the lower body
_CAR_CABIN = (1.6, 2.2, 0.6)


def _car(cx: float, cy: float) -> list[trimesh.Trimesh]:
    """Car parked along y: body box and a narrower cabin box on top."""
    w, l, h = _CAR_BODY
    cw, cl, ch = _CAR_CABIN
    return [
        _box((cx - w / 2, cy - l / 2, 0.0), (cx + w / 2, cy + l / 2, h)),
        _box((cx - cw / 2, cy - cl / 2 + 0.2, h), (cx + cw / 2, cy + cl / 2 + 0.2, h + ch), drop=("-z",)),
    ]


def parking() -> Layout:
    """Underground parking lot, 21 x 14 x 2 m interior, with a ceiling.

    0.2 m walls and a 0.15 m ceiling slab close the room; ten 0.4 m pillars
    in two rows frame a 4.6 m central aisle, and six parked cars (body +
    cabin boxes) fill some of the bays along the long walls.
    """
    hx, hy, h = 10.5, 7.0, 2.0
    parts = _room_walls(hx, hy, h, 0.2, drop_tops=True)
    parts.append(_box((-hx - 0.2, -hy - 0.2, h), (hx + 0.2, hy + 0.2, h + 0.15)))
    for x in (-7.0, -3.5, 0.0, 3.5, 7.0):
        for y in (-2.5, 2.5):
            parts.append(_box((x - 0.2, y - 0.2, 0.0), (x + 0.2, y + 0.2, h), drop=("+z",)))
    for cx in (-5.25, 1.75, 8.75):
        parts += _car(cx, 4.8)
    for cx in (-8.75, -1.75, 5.25):
        parts += _car(cx, -4.8)
    interior = ((-hx, -hy, 0.0), (hx, hy, h))
    start = ((-9.8, -1.4, 0.0), (-8.0, 1.4, 0.0))
    return Layout(_assemble(parts), interior, start)


#: built-in scene name -> builder
BUILDERS = {
    "powerplant": powerplant,
    "sol": sol,
    "cb": city_block,
    "arena": arena,
    "parking": parking,
}

__all__ = ["Layout", "SECTIONS", "BUILDERS", "powerplant", "sol", "city_block", "arena", "parking"]
