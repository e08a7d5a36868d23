"""Procedurally generated triangle-mesh scenes for the sensor simulator, deterministic from a numpy Generator.

Two families: indoor rooms (walls with door and window openings, floor, ceiling, furniture and clutter) and outdoor
streets (rough sloped ground, facades with recesses, parked cars, poles, trees, walls and kerbs along a closed loop
road). Streets can be cluttered further (``street_loop(..., clutter_rng=...)``: bushes, hedges and leafy trees made
of loose leaf triangles, which scatter returns through their volume as real vegetation does, vans, signs, lamp posts,
mounds, and a background row of buildings, walls and trees) and carry :class:`Traffic`, cars and pedestrians that
move between two scans. Primitives come from open3d's legacy mesh factories; they are gathered as numpy arrays and
merged once into an ``open3d.t.geometry.TriangleMesh``, which is what ``RaycastingScene`` consumes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from flat_ros.geometry.transforms import axis_angle_to_matrix

#: Height of a car-mounted LiDAR above the ground (KITTI's HDL-64).
LIDAR_MOUNT_HEIGHT = 1.73


def _yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about the world z axis."""
    return axis_angle_to_matrix(np.array([0.0, 0.0, yaw]))


class MeshBuilder:
    """Accumulates primitive meshes (as vertex/triangle arrays) and merges them into one tensor mesh.

    Gathering arrays and concatenating once is much faster than adding open3d meshes one by one. Every solid also
    records its axis-aligned bounding box so that sensor placement can avoid the inside of objects, and every tree
    crown its centre and radius (``crowns``), so that clutter can grow leaves around it.
    """

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._count = 0
        self.boxes: list[np.ndarray] = []
        self.crowns: list[tuple[np.ndarray, float]] = []

    def add_arrays(self, vertices: np.ndarray, triangles: np.ndarray, solid: bool = True) -> None:
        """Add a mesh given in world coordinates; ``solid`` ones are recorded as obstacles."""
        self._vertices.append(np.asarray(vertices, dtype=np.float32))
        self._triangles.append(np.asarray(triangles, dtype=np.int32) + self._count)
        self._count += len(vertices)
        if solid:
            self.boxes.append(np.stack([vertices.min(axis=0), vertices.max(axis=0)]))

    def add_legacy(self, mesh: o3d.geometry.TriangleMesh, R: np.ndarray, t: np.ndarray, solid: bool = True) -> None:
        """Add a legacy open3d mesh after moving it by rotation ``R`` and translation ``t``."""
        vertices = np.asarray(mesh.vertices) @ R.T + t
        self.add_arrays(vertices, np.asarray(mesh.triangles), solid)

    def box(self, size: tuple[float, float, float], center: np.ndarray, yaw: float = 0.0, solid: bool = True) -> None:
        """An axis-aligned (before ``yaw`` about z) box of extents ``size`` centred at ``center``."""
        sx, sy, sz = (max(float(s), 1e-3) for s in size)
        mesh = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
        mesh.translate((-sx / 2, -sy / 2, -sz / 2))
        self.add_legacy(mesh, _yaw_matrix(yaw), np.asarray(center, dtype=float), solid)

    def cylinder(self, radius: float, height: float, base: np.ndarray, resolution: int = 12) -> None:
        """A vertical cylinder standing on ``base`` (the centre of its bottom disc)."""
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=resolution, split=1)
        self.add_legacy(mesh, np.eye(3), np.asarray(base, dtype=float) + [0.0, 0.0, height / 2])

    def sphere(self, radius: float, center: np.ndarray, resolution: int = 8) -> None:
        """A sphere (tree crowns, clutter)."""
        mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=resolution)
        self.add_legacy(mesh, np.eye(3), np.asarray(center, dtype=float))

    def build(self) -> o3d.t.geometry.TriangleMesh:
        """The merged tensor mesh (float32 vertices, int32 triangles)."""
        if not self._vertices:
            raise ValueError("MeshBuilder.build: the scene is empty")
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.concatenate(self._vertices))
        mesh.triangle.indices = o3d.core.Tensor(np.concatenate(self._triangles))
        return mesh

    def obstacle_boxes(self) -> np.ndarray:
        """(K, 2, 3) min/max corners of every solid added so far."""
        return np.array(self.boxes).reshape(-1, 2, 3)


@dataclass
class IndoorScene:
    """A room: its mesh, the interior bounds (min, max corners) and the furniture boxes cameras must stay out of."""

    mesh: o3d.t.geometry.TriangleMesh
    room_min: np.ndarray
    room_max: np.ndarray
    obstacles: np.ndarray
    meta: dict = field(default_factory=dict)

    def is_free(self, position: np.ndarray, clearance: float = 0.25) -> bool:
        """True when ``position`` is inside the room, ``clearance`` away from walls and every piece of furniture."""
        if np.any(position < self.room_min + clearance) or np.any(position > self.room_max - clearance):
            return False
        if len(self.obstacles) == 0:
            return True
        inside = np.all((position > self.obstacles[:, 0] - clearance) & (position < self.obstacles[:, 1] + clearance),
                        axis=1)
        return not bool(inside.any())


# ---------------------------------------------------------------------------------------------------------- indoor

#: A rectangular wall opening: (u0, u1) along the wall and (z0, z1) in height, metres.
Opening = tuple[float, float, float, float]


def _wall_with_openings(builder: MeshBuilder, start: np.ndarray, direction: np.ndarray, length: float, height: float,
                        thickness: float, openings: list[Opening], solid: bool = False) -> None:
    """A vertical wall from ``start`` along the unit ``direction``, cut by (u0, u1, z0, z1) rectangular openings.

    The wall is assembled from boxes: full-height pieces between openings, and the parts below and above each one.
    ``solid`` walls (partitions inside the room) are recorded as obstacles for camera placement.
    """
    yaw = float(np.arctan2(direction[1], direction[0]))
    cursor = 0.0

    def piece(u0: float, u1: float, z0: float, z1: float) -> None:
        if u1 - u0 > 1e-3 and z1 - z0 > 1e-3:
            centre = start + direction * (u0 + u1) / 2 + np.array([0.0, 0.0, (z0 + z1) / 2])
            builder.box((u1 - u0, thickness, z1 - z0), centre, yaw, solid=solid)

    for u0, u1, z0, z1 in sorted(openings):
        piece(cursor, u0, 0.0, height)
        piece(u0, u1, 0.0, z0)
        piece(u0, u1, z1, height)
        cursor = u1
    piece(cursor, length, 0.0, height)


def _openings_for_wall(rng: np.random.Generator, length: float, height: float) -> list[Opening]:
    """Zero to two non-overlapping doors or windows for a wall of ``length`` metres."""
    openings: list[tuple[float, float, float, float]] = []
    for _ in range(int(rng.integers(0, 3))):
        door = rng.random() < 0.5
        width = rng.uniform(0.8, 1.0) if door else rng.uniform(0.8, 2.0)
        if width > length - 0.6:
            continue
        u0 = rng.uniform(0.3, length - width - 0.3)
        if any(u0 < b + 0.2 and u0 + width > a - 0.2 for a, b, _, _ in openings):
            continue
        z0, z1 = (0.0, min(2.1, height - 0.2)) if door else (rng.uniform(0.7, 1.1), min(height - 0.3, 2.2))
        openings.append((u0, u0 + width, z0, z1))
    return openings


def _table(builder: MeshBuilder, centre: np.ndarray, yaw: float, rng: np.random.Generator) -> float:
    """A table (top on four legs) standing at ``centre`` (floor level); returns its top height."""
    sx, sy, h = rng.uniform(0.6, 1.8), rng.uniform(0.5, 1.0), rng.uniform(0.7, 0.8)
    R = _yaw_matrix(yaw)
    builder.box((sx, sy, 0.04), centre + [0, 0, h - 0.02], yaw)
    for dx, dy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        leg = centre + R @ np.array([dx * (sx / 2 - 0.05), dy * (sy / 2 - 0.05), h / 2])
        builder.box((0.05, 0.05, h - 0.04), leg, yaw)
    return h


def _chair(builder: MeshBuilder, centre: np.ndarray, yaw: float, rng: np.random.Generator) -> None:
    """A chair: seat, back rest and four legs."""
    s, h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    R = _yaw_matrix(yaw)
    builder.box((s, s, 0.04), centre + [0, 0, h], yaw)
    builder.box((0.04, s, 0.45), centre + R @ np.array([-s / 2 + 0.02, 0, h + 0.25]), yaw)
    for dx, dy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        builder.box((0.03, 0.03, h), centre + R @ np.array([dx * (s / 2 - 0.03), dy * (s / 2 - 0.03), h / 2]), yaw)


def _shelf(builder: MeshBuilder, centre: np.ndarray, yaw: float, rng: np.random.Generator) -> None:
    """An open shelf: two side panels, a back panel and three to five boards, some with items on them."""
    w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.3, 0.45), rng.uniform(1.2, 2.2)
    R = _yaw_matrix(yaw)
    for side in (-1, 1):
        builder.box((d, 0.03, h), centre + R @ np.array([0, side * (w / 2 - 0.015), h / 2]), yaw)
    builder.box((0.02, w, h), centre + R @ np.array([-d / 2 + 0.01, 0, h / 2]), yaw)
    boards = int(rng.integers(3, 6))
    for k in range(boards):
        z = 0.05 + k * (h - 0.1) / (boards - 1)
        builder.box((d, w - 0.06, 0.025), centre + R @ np.array([0, 0, z]), yaw)
        if k < boards - 1 and rng.random() < 0.6:
            size = rng.uniform(0.08, 0.25, size=3)
            offset = np.array([0, rng.uniform(-w / 2 + 0.2, w / 2 - 0.2), z + size[2] / 2 + 0.0125])
            builder.box(tuple(size), centre + R @ offset, yaw + rng.uniform(-0.3, 0.3))


def _clutter(builder: MeshBuilder, centre: np.ndarray, rng: np.random.Generator) -> None:
    """One small object (box, cylinder or ball) resting at ``centre``."""
    kind = rng.integers(0, 3)
    if kind == 0:
        size = rng.uniform(0.1, 0.4, size=3)
        builder.box(tuple(size), centre + [0, 0, size[2] / 2], rng.uniform(0, np.pi))
    elif kind == 1:
        builder.cylinder(rng.uniform(0.04, 0.15), rng.uniform(0.1, 0.4), centre)
    else:
        radius = rng.uniform(0.05, 0.15)
        builder.sphere(radius, centre + [0, 0, radius])


def _against_wall(rng: np.random.Generator, size: np.ndarray, inset: float = 0.3) -> tuple[np.ndarray, float]:
    """A floor position ``inset`` m from a random wall and the yaw that turns local -x (the back) to that wall."""
    wall = int(rng.integers(0, 4))
    along = rng.uniform(0.6, (size[0] if wall < 2 else size[1]) - 0.6)
    placements = [(np.array([along, inset, 0.0]), np.pi / 2), (np.array([along, size[1] - inset, 0.0]), -np.pi / 2),
                  (np.array([inset, along, 0.0]), 0.0), (np.array([size[0] - inset, along, 0.0]), np.pi)]
    return placements[wall]


def room_structure(builder: MeshBuilder, rng: np.random.Generator, size: np.ndarray) -> dict:
    """What makes a room more than a symmetric box: sometimes a floor-to-ceiling block filling one corner (an
    L-shaped plan: a stairwell, a duct, a built-in cupboard), and zero to three pillars or chimney breasts standing
    out of the walls; returns what was built, for the scene's metadata.

    A bare rectangular shell looks the same after a half turn, and one corner like any other: in box rooms most
    misses of every method were turns by 90 or 180 degrees (see the indoor model card).
    """
    built: dict = {"corner_block": None, "pillars": 0}
    if rng.random() < 0.6:
        w, d = rng.uniform(0.2, 0.4) * size[0], rng.uniform(0.2, 0.4) * size[1]
        corner = int(rng.integers(0, 4))
        x = w / 2 if corner in (0, 3) else size[0] - w / 2
        y = d / 2 if corner in (0, 1) else size[1] - d / 2
        builder.box((w, d, size[2]), [x, y, size[2] / 2])
        built["corner_block"] = [round(float(w), 3), round(float(d), 3), corner]
    for _ in range(int(rng.integers(0, 4))):
        depth, width = rng.uniform(0.2, 0.6), rng.uniform(0.3, 0.9)
        centre, yaw = _against_wall(rng, size, inset=depth / 2)
        builder.box((depth, width, size[2]), centre + [0, 0, size[2] / 2], yaw)
        built["pillars"] += 1
    return built


def _furnish(builder: MeshBuilder, rng: np.random.Generator, size: np.ndarray) -> None:
    """Place 8-18 pieces of furniture and clutter; cabinets and shelves stand against walls, the rest anywhere."""
    for _ in range(int(rng.integers(8, 19))):
        kind = rng.choice(["box", "table", "chair", "shelf", "cylinder", "clutter"], p=[.2, .2, .2, .15, .1, .15])
        if kind in ("box", "shelf"):
            centre, yaw = _against_wall(rng, size)
        else:
            centre = np.array([rng.uniform(0.5, size[0] - 0.5), rng.uniform(0.5, size[1] - 0.5), 0.0])
            yaw = rng.uniform(0, 2 * np.pi)
        if kind == "box":
            dims = (rng.uniform(0.3, 0.6), rng.uniform(0.5, 1.8), rng.uniform(0.4, 2.0))
            builder.box(dims, centre + [0, 0, dims[2] / 2], yaw)
        elif kind == "table":
            top = _table(builder, centre, yaw, rng)
            for _ in range(int(rng.integers(0, 4))):
                _clutter(builder, centre + [rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2), top], rng)
        elif kind == "chair":
            _chair(builder, centre, yaw, rng)
        elif kind == "shelf":
            _shelf(builder, centre, yaw, rng)
        elif kind == "cylinder":
            builder.cylinder(rng.uniform(0.1, 0.4), rng.uniform(0.3, size[2]), centre, resolution=16)
        else:
            _clutter(builder, centre, rng)


def indoor_room(rng: np.random.Generator) -> IndoorScene:
    """A furnished room of 3-8 m by 3-8 m by 2.4-3.2 m with openings and, sometimes, a partition wall, a corner
    block and pillars."""
    size = np.array([rng.uniform(3.0, 8.0), rng.uniform(3.0, 8.0), rng.uniform(2.4, 3.2)])
    builder = MeshBuilder()
    t = 0.1
    builder.box((size[0] + 2 * t, size[1] + 2 * t, t), [size[0] / 2, size[1] / 2, -t / 2], solid=False)
    builder.box((size[0] + 2 * t, size[1] + 2 * t, t), [size[0] / 2, size[1] / 2, size[2] + t / 2], solid=False)
    corners = [np.array([0.0, -t / 2, 0.0]), np.array([size[0] + t / 2, 0.0, 0.0]),
               np.array([size[0], size[1] + t / 2, 0.0]), np.array([-t / 2, size[1], 0.0])]
    directions = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0]), np.array([0, -1.0, 0])]
    for k in range(4):
        length = size[0] if k % 2 == 0 else size[1]
        _wall_with_openings(builder, corners[k], directions[k], length, size[2], t,
                            _openings_for_wall(rng, length, size[2]))
    partition = rng.random() < 0.35 and size[0] > 5.0
    if partition:
        x = rng.uniform(0.4, 0.6) * size[0]
        length = rng.uniform(0.4, 0.7) * size[1]
        door_at = rng.uniform(0.2, max(0.25, length - 1.1))
        _wall_with_openings(builder, np.array([x, 0.0, 0.0]), np.array([0, 1.0, 0]), length, size[2], t,
                            [(door_at, door_at + 0.9, 0.0, 2.05)], solid=True)
    # Walls, floor and ceiling are not obstacles for camera placement; the room bounds take care of them.
    structure = room_structure(builder, rng, size)
    _furnish(builder, rng, size)
    return IndoorScene(builder.build(), np.zeros(3), size, builder.obstacle_boxes(),
                       {"room_size": size.round(3).tolist(), "partition": bool(partition), **structure})


# ---------------------------------------------------------------------------------------------------------- outdoor

@dataclass
class Terrain:
    """Smooth ground height z(x, y): a plane with a slope plus a few long-wavelength undulations."""

    slope: np.ndarray
    amplitudes: np.ndarray
    wavevectors: np.ndarray
    phases: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Terrain":
        """Slopes up to 4 %, two to four undulations of 0.1-0.6 m over 30-120 m wavelengths."""
        count = int(rng.integers(2, 5))
        angles = rng.uniform(0, 2 * np.pi, count)
        wavelengths = rng.uniform(30.0, 120.0, count)
        wavevectors = (2 * np.pi / wavelengths)[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        return cls(rng.uniform(-0.04, 0.04, 2), rng.uniform(0.1, 0.6, count), wavevectors,
                   rng.uniform(0, 2 * np.pi, count))

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height at (..., 2) positions."""
        xy = np.asarray(xy, dtype=float)
        phase = xy @ self.wavevectors.T + self.phases
        return xy @ self.slope + np.sin(phase) @ self.amplitudes

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """d height / d(x, y) at (..., 2) positions."""
        xy = np.asarray(xy, dtype=float)
        phase = xy @ self.wavevectors.T + self.phases
        return self.slope + (np.cos(phase) * self.amplitudes) @ self.wavevectors


@dataclass
class LoopRoute:
    """A closed counter-clockwise road: a rounded rectangle with straights ``l1``, ``l2`` and corner radius ``rc``.

    Positions are parameterised by arc length ``s`` (wrapped modulo the loop length); the block lies on the left.
    """

    l1: float
    l2: float
    rc: float

    @property
    def length(self) -> float:
        """Perimeter of the loop in metres."""
        return 2 * self.l1 + 2 * self.l2 + 2 * np.pi * self.rc

    def _segments(self) -> list[tuple[str, float]]:
        arc = np.pi / 2 * self.rc
        return [("S", self.l1), ("A", arc), ("S", self.l2), ("A", arc)] * 2

    def frame_at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Road centre (..., 2) and heading (...) in radians at arc length(s) ``s``."""
        s_in = np.asarray(s, dtype=float)
        s = np.atleast_1d(np.mod(s_in, self.length)).ravel()
        xy = np.zeros(s.shape + (2,))
        heading = np.zeros(s.shape)
        start = np.array([-self.l1 / 2, -(self.l2 / 2 + self.rc)])
        h0, u0 = 0.0, 0.0
        for kind, seg in self._segments():
            mask = (s >= u0) & (s <= u0 + seg)
            u = s[mask] - u0
            if kind == "S":
                xy[mask] = start + u[:, None] * np.array([np.cos(h0), np.sin(h0)])
                heading[mask] = h0
                end = start + seg * np.array([np.cos(h0), np.sin(h0)])
                h_end = h0
            else:
                centre = start + self.rc * np.array([-np.sin(h0), np.cos(h0)])
                angle = h0 + u / self.rc
                xy[mask] = centre + self.rc * np.stack([np.sin(angle), -np.cos(angle)], axis=-1)
                heading[mask] = angle
                h_end = h0 + np.pi / 2
                end = centre + self.rc * np.array([np.sin(h_end), -np.cos(h_end)])
            start, h0, u0 = end, h_end, u0 + seg
        return xy.reshape(s_in.shape + (2,)), heading.reshape(s_in.shape)

    def offset_point(self, s: np.ndarray | float, lateral: float) -> tuple[np.ndarray, np.ndarray]:
        """The point(s) ``lateral`` metres to the left of the road centre at ``s``, and the heading there."""
        xy, heading = self.frame_at(s)
        left = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        return xy + lateral * left, heading

    def straights(self) -> list[tuple[float, float]]:
        """(start, end) arc lengths of the four straight segments."""
        out, u0 = [], 0.0
        for kind, seg in self._segments():
            if kind == "S":
                out.append((u0, u0 + seg))
            u0 += seg
        return out


@dataclass
class StreetScene:
    """A street loop: its mesh, the route the vehicle drives, the ground model and the road half width."""

    mesh: o3d.t.geometry.TriangleMesh
    route: LoopRoute
    terrain: Terrain
    road_half_width: float
    meta: dict = field(default_factory=dict)

    def sensor_pose(self, s: float, lateral: float = 0.0, height: float = LIDAR_MOUNT_HEIGHT) -> np.ndarray:
        """world_T_sensor of a LiDAR ``height`` m above the ground: x forward along the road, z the ground normal."""
        xy, heading = self.route.offset_point(s, lateral)
        grad = self.terrain.gradient(xy)
        up = np.array([-grad[0], -grad[1], 1.0])
        up /= np.linalg.norm(up)
        forward = np.array([np.cos(heading), np.sin(heading), 0.0])
        forward -= up * (forward @ up)
        forward /= np.linalg.norm(forward)
        left = np.cross(up, forward)
        T = np.eye(4)
        T[:3, :3] = np.stack([forward, left, up], axis=1)
        T[:3, 3] = [xy[0], xy[1], float(self.terrain.height(xy)) + height]
        return T


def _ground(builder: MeshBuilder, terrain: Terrain, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator,
            spacing: float = 2.5, roughness: float = 0.03) -> None:
    """A grid mesh over [lo, hi] following the terrain, with per-vertex roughness of ``roughness`` m."""
    xs = np.arange(lo[0], hi[0] + spacing, spacing)
    ys = np.arange(lo[1], hi[1] + spacing, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    z = terrain.height(xy) + rng.normal(0.0, roughness, len(xy))
    vertices = np.column_stack([xy, z])
    nx, ny = len(xs), len(ys)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    builder.add_arrays(vertices, triangles, solid=False)


def _building(builder: MeshBuilder, terrain: Terrain, base_xy: np.ndarray, heading: float, width: float,
              depth: float, rng: np.random.Generator) -> None:
    """A building whose street face starts at ``base_xy`` and runs ``width`` m along ``heading`` (the road).

    It extends ``|depth|`` m away from the road: to the left of ``heading`` for ``depth`` > 0, to the right for < 0.
    The facade is split into sections, some set back (recesses), some with a balcony slab.
    """
    along = np.array([np.cos(heading), np.sin(heading)])
    away = np.sign(depth) * np.array([-np.sin(heading), np.cos(heading)])
    depth = abs(depth)
    height = rng.uniform(5.0, 25.0)
    sections = int(rng.integers(1, 5))
    edges = np.sort(np.concatenate([[0.0, width], rng.uniform(0.15, 0.85, sections - 1) * width]))
    ground = float(terrain.height(base_xy + away * depth / 2 + along * width / 2))
    for u0, u1 in zip(edges[:-1], edges[1:]):
        recess = 0.0 if rng.random() < 0.5 else rng.uniform(0.4, 1.8)
        section_height = height if rng.random() < 0.7 else height * rng.uniform(0.6, 1.0)
        d = depth - recess
        centre_xy = base_xy + along * (u0 + u1) / 2 + away * (recess + d / 2)
        bottom = ground - 1.5
        builder.box((u1 - u0, d, section_height + 1.5), np.array([*centre_xy, bottom + (section_height + 1.5) / 2]),
                    heading)
        if recess == 0.0 and rng.random() < 0.4 and u1 - u0 > 2.0:
            # A balcony slab sticking out of the facade.
            z = ground + rng.uniform(3.0, max(3.5, section_height - 1.0))
            slab_xy = base_xy + along * (u0 + u1) / 2 - away * 0.6
            builder.box((min(u1 - u0 - 0.5, 4.0), 1.2, 0.2), np.array([*slab_xy, z]), heading)


def _car(builder: MeshBuilder, terrain: Terrain, xy: np.ndarray, heading: float, rng: np.random.Generator) -> None:
    """A parked car: body and cabin boxes on the ground at ``xy``."""
    length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95)
    z = float(terrain.height(xy))
    builder.box((length, width, 0.8), np.array([*xy, z + 0.3 + 0.4]), heading)
    cabin = np.array([*(xy - 0.2 * np.array([np.cos(heading), np.sin(heading)])), z + 1.1 + 0.25])
    builder.box((length * rng.uniform(0.45, 0.6), width * 0.9, 0.5), cabin, heading)


def _tree(builder: MeshBuilder, terrain: Terrain, xy: np.ndarray, rng: np.random.Generator) -> None:
    """A trunk with a spherical crown."""
    z = float(terrain.height(xy))
    trunk = rng.uniform(2.0, 4.0)
    builder.cylinder(rng.uniform(0.12, 0.3), trunk + 0.5, np.array([*xy, z - 0.3]), resolution=8)
    radius = rng.uniform(1.2, 3.0)
    centre = np.array([*xy, z + trunk + radius * 0.8])
    builder.sphere(radius, centre, resolution=6)
    builder.crowns.append((centre, radius))


def _kerbs(builder: MeshBuilder, route: LoopRoute, terrain: Terrain, road_half: float, step: float = 3.0) -> None:
    """Kerbs along both road edges, as short chord boxes that follow the curves."""
    stations = np.arange(0.0, route.length, step)
    for side in (-1.0, 1.0):
        p0, headings = route.offset_point(stations, side * road_half)
        p1, _ = route.offset_point(np.append(stations[1:], route.length), side * road_half)
        mids = (p0 + p1) / 2
        for a, b, mid, h, z in zip(p0, p1, mids, headings, terrain.height(mids)):
            builder.box((float(np.linalg.norm(b - a)) + 0.05, 0.3, 0.3), np.array([*mid, z]), float(h), solid=False)


def _frontages(builder: MeshBuilder, route: LoopRoute, terrain: Terrain, road_half: float, sidewalk: float,
               rng: np.random.Generator) -> None:
    """Buildings (and, in some gaps, garden walls) along both sides of every straight, behind the sidewalk."""
    inner_room = min(route.l2 / 2 + route.rc, route.l1 / 2 + route.rc) - road_half - sidewalk
    for s0, s1 in route.straights():
        for side in (-1.0, 1.0):   # -1: outer side (right of the road), +1: inside the block
            s = s0 + rng.uniform(0.0, 4.0)
            while s < s1 - 4.0:
                width = min(rng.uniform(6.0, 22.0), s1 - s)
                if rng.random() < 0.85:
                    depth = rng.uniform(8.0, 16.0) if side < 0 else min(rng.uniform(8.0, 16.0), inner_room)
                    if depth > 2.0:
                        base, h = route.offset_point(s, side * (road_half + sidewalk))
                        _building(builder, terrain, base, h, width, side * depth, rng)
                else:
                    base, h = route.offset_point(s + width / 2, side * (road_half + sidewalk + 0.5))
                    wall_h = rng.uniform(1.0, 2.5)
                    builder.box((width, 0.3, wall_h + 0.5),
                                np.array([*base, float(terrain.height(base)) + (wall_h - 0.5) / 2]), h)
                s += width + rng.uniform(0.0, 5.0)


def _street_furniture(builder: MeshBuilder, route: LoopRoute, terrain: Terrain, road_half: float, sidewalk: float,
                      rng: np.random.Generator) -> None:
    """Poles and trees on the sidewalks and cars parked at the kerbs, all along the loop."""
    s = rng.uniform(0.0, 10.0)
    while s < route.length:
        side = rng.choice([-1.0, 1.0])
        xy, _ = route.offset_point(s, side * (road_half + rng.uniform(0.6, sidewalk - 0.4)))
        if rng.random() < 0.4:
            builder.cylinder(rng.uniform(0.06, 0.15), rng.uniform(3.0, 8.0), np.array([*xy, terrain.height(xy) - 0.2]),
                             resolution=8)
        else:
            _tree(builder, terrain, xy, rng)
        s += rng.uniform(6.0, 20.0)
    for side in (-1.0, 1.0):
        s = rng.uniform(0.0, 8.0)
        while s < route.length:
            if rng.random() < 0.55:
                xy, h = route.offset_point(s, side * (road_half - 1.1))
                _car(builder, terrain, xy, h + rng.normal(0.0, 0.03), rng)
            s += rng.uniform(5.5, 12.0)


def _foliage(builder: MeshBuilder, centre: np.ndarray, radii: np.ndarray, leaves: int, rng: np.random.Generator,
             yaw: float = 0.0) -> None:
    """``leaves`` small randomly turned triangles (0.15-0.4 m) filling an ellipsoid of semi-axes ``radii`` (turned
    by ``yaw`` about z).

    Rays pass between the leaves and stop at any depth inside the crown, so the returns scatter through its volume
    (unstructured points, as real foliage gives) instead of lying on a smooth surface.
    """
    direction = rng.normal(size=(leaves, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    corner = centre + (direction * rng.random(leaves)[:, None] ** (1 / 3) * radii) @ _yaw_matrix(yaw).T
    edges = rng.normal(size=(2, leaves, 3))
    edges *= (rng.uniform(0.15, 0.4, leaves) / np.linalg.norm(edges, axis=2))[..., None]
    vertices = np.stack([corner, corner + edges[0], corner + edges[1]], axis=1).reshape(-1, 3)
    builder.add_arrays(vertices, np.arange(3 * leaves).reshape(-1, 3), solid=False)


def _mound(builder: MeshBuilder, terrain: Terrain, xy: np.ndarray, rng: np.random.Generator) -> None:
    """A low, flattened, partly buried ellipsoid: a bump of uneven ground off the road."""
    radii = np.array([rng.uniform(1.0, 4.0), rng.uniform(1.0, 4.0), rng.uniform(0.3, 1.0)])
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=8)
    R = _yaw_matrix(rng.uniform(0, np.pi)) @ np.diag(radii)
    builder.add_legacy(mesh, R, np.array([*xy, float(terrain.height(xy)) - 0.4 * radii[2]]), solid=False)


def _street_clutter(builder: MeshBuilder, route: LoopRoute, terrain: Terrain, road_half: float, sidewalk: float,
                    rng: np.random.Generator) -> None:
    """Vegetation, vans, signs, lamp posts and mounds along both sides of the loop, and a background row of
    buildings, walls and trees outside it (``street_loop``'s clutter).

    The street's own tree crowns (smooth spheres) get a shell of loose leaves. How green a street is varies: a
    greenery level drawn per street sets the shares of bushes, hedges and leafy trees among the clutter.
    """
    _background(builder, route, terrain, road_half, sidewalk, rng)
    for centre, radius in list(builder.crowns):
        _foliage(builder, centre, np.full(3, 1.4 * radius), int(300 * radius), rng)
    greenery = rng.uniform(0.0, 1.0)
    kinds = ["bush", "hedge", "tree", "sign", "lamp", "van", "mound"]
    weights = np.array([0.25 + 0.35 * greenery, 0.1 + 0.2 * greenery, 0.15 + 0.25 * greenery, .15, .1, .1, .15])
    for side in (-1.0, 1.0):
        s = rng.uniform(0.0, 6.0)
        while s < route.length:
            kind = rng.choice(kinds, p=weights / weights.sum())
            kerb = road_half + rng.uniform(0.4, sidewalk - 0.3)
            xy, heading = route.offset_point(s, side * kerb)
            z = float(terrain.height(xy))
            if kind in ("bush", "hedge"):
                radii = (np.array([rng.uniform(0.5, 2.0), rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0)])
                         if kind == "bush" else
                         np.array([rng.uniform(2.0, 6.0), rng.uniform(0.4, 0.8), rng.uniform(0.5, 1.0)]))
                _foliage(builder, np.array([*xy, z + 0.8 * radii[2]]), radii, int(60 * radii.sum()), rng,
                         float(heading))
            elif kind == "tree":
                trunk, radius = rng.uniform(1.5, 4.0), rng.uniform(1.5, 3.5)
                builder.cylinder(rng.uniform(0.1, 0.3), trunk + 0.5, np.array([*xy, z - 0.3]), resolution=8)
                _foliage(builder, np.array([*xy, z + trunk + radius * 0.8]), np.full(3, radius),
                         int(rng.integers(400, 800)), rng)
            elif kind in ("sign", "lamp"):
                height = rng.uniform(2.0, 3.5) if kind == "sign" else rng.uniform(5.0, 9.0)
                builder.cylinder(rng.uniform(0.04, 0.1), height, np.array([*xy, z - 0.2]), resolution=6)
                towards_road = -side * np.array([-np.sin(heading), np.cos(heading)])
                size, offset = ((0.05, rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.0)), 0.0) if kind == "sign" \
                    else ((0.15, 1.8, 0.12), 0.9)
                builder.box(size, np.array([*(xy + offset * towards_road), z + height - size[2] / 2]),
                            float(heading) + (np.pi / 2 if kind == "lamp" else 0.0))
            elif kind == "van":
                xy, heading = route.offset_point(s, side * (road_half - 1.2))
                length, height = rng.uniform(5.0, 7.5), rng.uniform(2.0, 2.9)
                builder.box((length, rng.uniform(1.9, 2.3), height - 0.3),
                            np.array([*xy, float(terrain.height(xy)) + 0.3 + (height - 0.3) / 2]), float(heading))
            else:
                away = road_half + sidewalk + rng.uniform(1.0, 25.0)
                _mound(builder, terrain, route.offset_point(s, side * away)[0], rng)
            s += rng.uniform(3.0, 12.0)


def _background(builder: MeshBuilder, route: LoopRoute, terrain: Terrain, road_half: float, sidewalk: float,
                rng: np.random.Generator) -> None:
    """A second row of structure outside the loop, 20-60 m from the road behind its frontage: buildings of 3-15 m,
    walls and fences of 1-2.5 m, and trees, so that a scan sees structure out to its range in every direction
    rather than open ground beyond the street (real streets are rarely the only thing in sight)."""
    s = rng.uniform(0.0, 10.0)
    while s < route.length:
        xy, heading = route.offset_point(s, -(road_half + sidewalk + rng.uniform(20.0, 60.0)))
        z = float(terrain.height(xy))
        kind = rng.choice(["building", "wall", "tree"], p=[0.5, 0.25, 0.25])
        if kind == "building":
            size = (rng.uniform(8.0, 25.0), rng.uniform(8.0, 20.0), rng.uniform(3.0, 15.0))
            builder.box((size[0], size[1], size[2] + 1.0), np.array([*xy, z + (size[2] - 1.0) / 2]),
                        float(heading) + rng.normal(0.0, 0.3))
        elif kind == "wall":
            height = rng.uniform(1.0, 2.5)
            builder.box((rng.uniform(5.0, 20.0), 0.25, height + 0.5), np.array([*xy, z + (height - 0.5) / 2]),
                        float(heading) + rng.normal(0.0, 0.3))
        else:
            _tree(builder, terrain, xy, rng)
        s += rng.uniform(6.0, 20.0)


@dataclass
class Traffic:
    """Cars on the road and pedestrians on the sidewalks, moving along the loop at constant speeds.

    Each mover has an arc length at time 0 (``s0``), a lateral offset, a signed speed (m/s, along the loop) and is a
    car or not (a pedestrian); :meth:`mesh_at` places them at a time, so two scans taken at different times see
    them in different places (or only one scan sees them), as real drives do.
    """

    s0: np.ndarray
    lateral: np.ndarray
    speed: np.ndarray
    is_car: np.ndarray
    sizes: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, scene: "StreetScene", around_s: float, count: int = 12,
               spread_m: float = 60.0) -> "Traffic":
        """``count`` movers within ``spread_m`` of arc length ``around_s``: half cars (3-15 m/s, in both lanes, on
        the lane's side of the road), half pedestrians (0.5-1.8 m/s, on the sidewalks)."""
        is_car = np.arange(count) < count // 2
        lane = rng.choice([-1.0, 1.0], count)
        lateral = np.where(is_car, lane * scene.road_half_width * rng.uniform(0.2, 0.45, count),
                           lane * (scene.road_half_width + rng.uniform(0.5, 2.0, count)))
        speed = np.where(is_car, rng.uniform(3.0, 15.0, count), rng.uniform(0.5, 1.8, count)) * lane
        sizes = np.where(is_car[:, None], rng.uniform([3.8, 1.7, 1.4], [4.9, 1.95, 1.6], (count, 3)),
                         rng.uniform([0.3, 0.4, 1.5], [0.5, 0.6, 1.9], (count, 3)))
        return cls(around_s + rng.uniform(-spread_m, spread_m, count), lateral, speed, is_car, sizes)

    def mesh_at(self, scene: "StreetScene", time_s: float) -> o3d.t.geometry.TriangleMesh:
        """The movers' boxes at ``time_s`` seconds (a car: body and cabin; a pedestrian: one upright box)."""
        builder = MeshBuilder()
        xy, heading = scene.route.frame_at(self.s0 + self.speed * time_s)
        points = xy + self.lateral[:, None] * np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        yaws = heading + np.where(self.speed < 0, np.pi, 0.0)
        for point, ground, (length, width, height), yaw, car in zip(points, scene.terrain.height(points), self.sizes,
                                                                    yaws, self.is_car):
            if car:
                builder.box((length, width, 0.8), np.array([*point, ground + 0.7]), yaw)
                builder.box((length * 0.5, width * 0.9, height - 1.1), np.array([*point, ground + 1.1 +
                                                                                 (height - 1.1) / 2]), yaw)
            else:
                builder.box((length, width, height), np.array([*point, ground + height / 2]), yaw)
        return builder.build()


def street_loop(rng: np.random.Generator, loop_length: float | None = None,
                clutter_rng: np.random.Generator | None = None) -> StreetScene:
    """A street along a closed rounded-rectangle loop of ``loop_length`` m (random in 120-300 m when None).

    With ``clutter_rng``, clutter drawn from it is added to the same street (the street itself is drawn from
    ``rng`` alone, so it is the one built without clutter).
    """
    length = float(loop_length) if loop_length is not None else rng.uniform(120.0, 300.0)
    if length < 60.0:
        raise ValueError(f"street_loop: loop_length must be >= 60 m, got {length}")
    rc = min(rng.uniform(6.0, 10.0), length / 12)
    ratio = rng.uniform(1.0, 2.0)
    l2 = (length - 2 * np.pi * rc) / (2 * (1 + ratio))
    route = LoopRoute(l1=ratio * l2, l2=l2, rc=rc)
    road_half = rng.uniform(3.5, 5.5)
    sidewalk = rng.uniform(2.0, 4.0)
    terrain = Terrain.random(rng)
    builder = MeshBuilder()
    extent = np.array([route.l1 / 2 + rc, route.l2 / 2 + rc])
    margin = 90.0   # ground out to about the LiDAR's range from anywhere on the loop
    _ground(builder, terrain, -extent - margin, extent + margin, rng)
    _kerbs(builder, route, terrain, road_half)
    _frontages(builder, route, terrain, road_half, sidewalk, rng)
    _street_furniture(builder, route, terrain, road_half, sidewalk, rng)
    meta = {"loop_length_m": round(route.length, 3), "road_half_width_m": round(road_half, 3)}
    if clutter_rng is not None:
        _street_clutter(builder, route, terrain, road_half, sidewalk, clutter_rng)
        meta["clutter"] = True
    return StreetScene(builder.build(), route, terrain, road_half, meta)
