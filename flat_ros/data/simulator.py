"""The synthetic sensor simulator: registration pairs with measured overlap, and LiDAR drives around a street loop.

Everything is deterministic from an integer seed. A pair's overlap is measured (``flat_ros.geometry.overlap``), not
assumed: the second viewpoint is moved away from the first by a bisection on the displacement until the measured
overlap lands near a target drawn uniformly from the requested range, so pairs spread over that range (including the
3DLoMatch band, 10-30 %). Indoor fragments must also be registrable (:func:`registrable_fragment`): a lone wall
patch or a floor-and-wall crease is redrawn, since no method could register it.

Outdoor pairs can be made to look more like real scans (:class:`OutdoorRealism`, all off by default so that a seed
gives the same pair as before): a real sensor's model (``flat_ros.data.sensors.LIDAR_MODELS``, or one drawn per
pair), clutter (vegetation, vans, signs, lamp posts, mounds, and traffic that moves between the two scans) and a
jittered sensor height and tilt. ``flat-ros scan-stats`` compares the result with real scans.
"""
from __future__ import annotations

import json
from functools import lru_cache
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import open3d as o3d

from flat_ros.data.scenes import IndoorScene, StreetScene, Traffic, indoor_room, street_loop
from flat_ros.data.sensors import LIDAR_MODELS, RGBDCamera, SpinningLidar, lidar_model, make_raycaster
from flat_ros.geometry.preprocess import grid_subsample
from flat_ros.geometry.overlap import overlap_ratio
from flat_ros.geometry.registrability import translation_constraint
from flat_ros.geometry.transforms import axis_angle_to_matrix, invert_transform

KINDS = ("indoor", "outdoor")
#: Voxel sizes the pairs are made for (the presets' input voxels) and the overlap radius, in voxels.
INDOOR_VOXEL = 0.025
OUTDOOR_VOXEL = 0.3
OVERLAP_RADIUS_VOXELS = 2.0
#: Fewest points a source cloud must have before it is used.
MIN_CLOUD_POINTS = 1000
#: What an indoor fragment needs to count as a 3DMatch-style fragment that geometry can register (see
#: ``flat_ros.geometry.registrability``): at least this many 2.5 cm voxels (about 3 m^2 of surface) and this
#: smallest eigenvalue of its mean normal outer product. The 9 real 3DMatch fragments of ../shared/data/real have
#: 8 500-16 000 voxels and 0.059-0.276; without the check about half of the simulated fragments were a single wall
#: or floor patch or a floor-and-wall crease (0.000-0.03), which no method can register.
MIN_FRAGMENT_POINTS = 5000
MIN_TRANSLATION_CONSTRAINT = 0.03
FRAGMENT_NORMAL_RADIUS = 4 * INDOOR_VOXEL
CATEGORIES = {"indoor": "indoor-sim-rgbd", "outdoor": "outdoor-sim-lidar"}
#: Sensor names an outdoor pair accepts: the real sensors' models, and "random" (one of them drawn per pair).
SENSORS = (*LIDAR_MODELS, "random")
#: Vehicle speed (m/s) that turns the road distance between two scans into the time between them (for traffic).
DRIVE_SPEED_MPS = 10.0


@dataclass
class SimPair:
    """A simulated registration pair; each cloud is in its own sensor frame and ``T_target_source`` aligns them."""

    id: str
    category: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    overlap: float
    meta: dict = field(default_factory=dict)


@dataclass
class SimDrive:
    """A LiDAR drive: scans in the sensor frame, their world_T_sensor poses and time stamps (seconds)."""

    scans: list[np.ndarray]
    poses: list[np.ndarray]
    stamps: list[float]
    meta: dict = field(default_factory=dict)


def _streams(seed: int, salt: int, count: int) -> list[np.random.Generator]:
    """Independent generators for scene, poses and sensor noise, so that changing one never shifts the others."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), salt]).spawn(count)]


def _check_overlap_range(overlap_range: tuple[float, float]) -> tuple[float, float]:
    lo, hi = (float(v) for v in overlap_range)
    if not 0.0 <= lo < hi <= 1.0:
        raise ValueError(f"overlap_range must satisfy 0 <= lo < hi <= 1, got {overlap_range}")
    return lo, hi


@dataclass
class _Candidate:
    """A rendered second view: the cloud returned, the cloud overlap is measured on, and the ground truth."""

    cloud: np.ndarray
    overlap_cloud: np.ndarray
    T_target_source: np.ndarray
    parameter: float
    overlap: float = 0.0


class _OverlapMeter:
    """Overlap of candidate views with a fixed source cloud.

    A quick estimate on a fixed random subset of the source steers the search; the exact value, over every source
    point, is computed only for candidates whose estimate is near the requested range, and it alone decides.
    """

    def __init__(self, source: np.ndarray, radius: float, rng: np.random.Generator, sample: int = 4000) -> None:
        self.source = source
        self.radius = radius
        self.subset = source if len(source) <= sample else source[rng.choice(len(source), sample, replace=False)]

    def estimate(self, candidate: _Candidate) -> float:
        return overlap_ratio(self.subset, candidate.overlap_cloud, candidate.T_target_source, self.radius)

    def exact(self, candidate: _Candidate) -> float:
        return overlap_ratio(self.source, candidate.overlap_cloud, candidate.T_target_source, self.radius)


def _search_overlap(render: Callable[[float], _Candidate | None], meter: _OverlapMeter, bounds: tuple[float, float],
                    goal: float, overlap_range: tuple[float, float], iterations: int = 7,
                    usable: Callable[[_Candidate], bool] = lambda candidate: True) -> _Candidate | None:
    """Search a displacement parameter (overlap falls as it grows) for an overlap near ``goal``.

    Regula falsi (Illinois variant) on a shrinking bracket: the next parameter interpolates the overlaps measured at
    the bracket ends (1 and 0 assumed before any is measured), kept within the bracket's middle 80 % so that it
    always shrinks; an end that stays put twice has its overlap pulled halfway to the goal, against slow creeping.
    ``render`` returns None for an unusable viewpoint (inside furniture, too few points: treated as too little
    overlap). The first candidate within ``tolerance`` of the goal and inside the range wins; otherwise the
    in-range candidate closest to the goal. Only candidates that ``usable`` accepts can win (it is asked only about
    in-range ones, since it may be costly); the others still steer the search.
    """
    lo_range, hi_range = overlap_range
    tolerance = max(0.03, (hi_range - lo_range) / 10)
    margin = 0.05
    (lo, hi), (overlap_lo, overlap_hi) = bounds, (1.0, 0.0)
    best: _Candidate | None = None
    last_moved = ""
    for _ in range(iterations):
        fraction = (overlap_lo - goal) / max(overlap_lo - overlap_hi, 1e-6)
        mid = lo + float(np.clip(fraction, 0.1, 0.9)) * (hi - lo)
        candidate = render(mid)
        overlap = meter.estimate(candidate) if candidate is not None else 0.0
        if candidate is not None and lo_range - margin <= overlap <= hi_range + margin:
            overlap = candidate.overlap = meter.exact(candidate)
            if lo_range <= overlap <= hi_range and usable(candidate):
                if best is None or abs(overlap - goal) < abs(best.overlap - goal):
                    best = candidate
                if abs(overlap - goal) <= tolerance:
                    break
        moved = "lo" if overlap > goal else "hi"
        if moved == "lo":
            lo, overlap_lo = mid, overlap
            if last_moved == "lo":   # Illinois step: pull the stale end towards the goal
                overlap_hi = goal + (overlap_hi - goal) / 2
        else:
            hi, overlap_hi = mid, overlap
            if last_moved == "hi":
                overlap_lo = goal + (overlap_lo - goal) / 2
        last_moved = moved
    return best


# ---------------------------------------------------------------------------------------------------------- indoor

def _camera_pose(position: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """world_T_camera of an optical frame (x right, y down, z forward) looking along yaw/pitch, no roll."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)
    T[:3, 3] = position
    return T


def _free_position(scene: IndoorScene, rng: np.random.Generator, tries: int = 100) -> np.ndarray:
    """A camera position inside the room, away from walls and furniture."""
    for _ in range(tries):
        xy = rng.uniform(scene.room_min[:2] + 0.4, scene.room_max[:2] - 0.4)
        position = np.array([xy[0], xy[1], rng.uniform(1.0, min(1.8, scene.room_max[2] - 0.4))])
        if scene.is_free(position):
            return position
    raise RuntimeError("simulator: no free camera position found in the room")


@dataclass
class _Sweep:
    """A short hand-held sweep: the camera drifts by ``drift`` metres and turns by ``turn`` radians over the frames."""

    drift: np.ndarray
    turn: float
    pitch: float

    @classmethod
    def random(cls, rng: np.random.Generator) -> "_Sweep":
        angle = rng.uniform(0, 2 * np.pi)
        drift = rng.uniform(0.1, 0.5) * np.array([np.cos(angle), np.sin(angle), rng.uniform(-0.2, 0.2)])
        return cls(drift, rng.uniform(-0.6, 0.6), rng.uniform(-0.45, 0.05))

    def poses(self, position: np.ndarray, yaw: float, frames: int) -> list[np.ndarray]:
        return [_camera_pose(position + f * self.drift, yaw + f * self.turn, self.pitch)
                for f in np.linspace(0.0, 1.0, frames)]


def registrable_fragment(points: np.ndarray) -> bool:
    """Whether an indoor fragment has the size and the surface variety of a 3DMatch fragment (constants above)."""
    return (len(points) >= MIN_FRAGMENT_POINTS
            and translation_constraint(points, FRAGMENT_NORMAL_RADIUS) >= MIN_TRANSLATION_CONSTRAINT)


def _indoor_pair(seed: int, overlap_range: tuple[float, float], frames: int, max_attempts: int) -> SimPair:
    scene_rng, pose_rng, noise_rng = _streams(seed, 1, 3)
    scene = indoor_room(scene_rng)
    raycaster = make_raycaster(scene.mesh)
    camera = RGBDCamera()
    goal = pose_rng.uniform(*overlap_range)
    radius = OVERLAP_RADIUS_VOXELS * INDOOR_VOXEL
    for attempt in range(max_attempts):
        position, yaw = _free_position(scene, pose_rng), pose_rng.uniform(0, 2 * np.pi)
        sweep_a, sweep_b = _Sweep.random(pose_rng), _Sweep.random(pose_rng)
        source_poses = sweep_a.poses(position, yaw, frames)
        source = camera.fragment(raycaster, source_poses, noise_rng, INDOOR_VOXEL)
        if not registrable_fragment(source):
            continue
        heading = pose_rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(heading), np.sin(heading), 0.0])
        max_shift, max_turn = pose_rng.uniform(1.5, 4.0), pose_rng.choice([-1.0, 1.0]) * pose_rng.uniform(1.0, 2.6)

        def render(s: float) -> _Candidate | None:
            start = position + s * max_shift * direction
            if not scene.is_free(start):
                return None
            target_poses = sweep_b.poses(start, yaw + s * max_turn, frames)
            target = camera.fragment(raycaster, target_poses, noise_rng, INDOOR_VOXEL)
            if len(target) < MIN_CLOUD_POINTS:
                return None
            return _Candidate(target, target, invert_transform(target_poses[0]) @ source_poses[0], s)

        meter = _OverlapMeter(source, radius, pose_rng)
        best = _search_overlap(render, meter, (0.0, 1.0), goal, overlap_range,
                               usable=lambda candidate: registrable_fragment(candidate.cloud))
        if best is not None:
            meta = {"seed": int(seed), "attempt": attempt, "goal_overlap": round(float(goal), 4),
                    "translation_m": round(float(np.linalg.norm(best.T_target_source[:3, 3])), 4),
                    "frames": frames, "voxel_size": INDOOR_VOXEL, **scene.meta}
            return SimPair(f"sim-indoor-{seed:08d}", CATEGORIES["indoor"], source, best.cloud,
                           best.T_target_source, best.overlap, meta)
    raise RuntimeError(f"simulate_pair: indoor seed {seed}: no pair with overlap in {overlap_range} after "
                       f"{max_attempts} attempts")


# ---------------------------------------------------------------------------------------------------------- outdoor

@dataclass(frozen=True)
class OutdoorRealism:
    """Opt-in realism of outdoor pairs; the defaults leave a seed's pair exactly as it was.

    ``sensor``: a name of ``LIDAR_MODELS`` (its beams, ranges and mount height), "random" for one drawn per pair,
    or None for the given (or default) ``SpinningLidar``. ``clutter``: vegetation (bushes, hedges, leafy trees,
    leaves on the street's trees), vans, signs, lamp posts, mounds and a background row of buildings, walls and trees
    (``flat_ros.data.scenes.street_loop``), and traffic that moves between the two scans. ``height_jitter_m``: the
    mount height of a pair's sensor is drawn within +- this of its model's. ``pitch_jitter_deg``: each scan's sensor
    is pitched and rolled by up to this (a braking car, a tilted mount, uneven road).
    """

    sensor: str | None = None
    clutter: bool = False
    height_jitter_m: float = 0.0
    pitch_jitter_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.sensor is not None and self.sensor not in SENSORS:
            raise ValueError(f"simulate_pair: sensor must be one of {SENSORS}, got {self.sensor!r}")
        if not (np.isfinite(self.height_jitter_m) and 0.0 <= self.height_jitter_m <= 1.0):
            raise ValueError(f"simulate_pair: height_jitter_m must be in [0, 1] m, got {self.height_jitter_m}")
        if not (np.isfinite(self.pitch_jitter_deg) and 0.0 <= self.pitch_jitter_deg <= 15.0):
            raise ValueError(f"simulate_pair: pitch_jitter_deg must be in [0, 15], got {self.pitch_jitter_deg}")

    @property
    def is_default(self) -> bool:
        """Whether every option is off (the pair is the one the simulator made before these options existed)."""
        return self == OutdoorRealism()

    def meta(self, sensor: str | None, height: float) -> dict:
        """What a pair's metadata records of the realism (nothing for the default)."""
        if self.is_default:
            return {}
        return {"sensor": sensor, "clutter": self.clutter, "mount_height_m": round(float(height), 4),
                "pitch_jitter_deg": self.pitch_jitter_deg}


class _OutdoorRig:
    """The sensor, its mount height and its tilts, and the traffic, for one outdoor pair under ``realism``.

    It draws from its own generators (seeded from the pair's seed, apart from the scene, pose and noise streams),
    so the default realism draws nothing and leaves the pair as it was.
    """

    def __init__(self, seed: int, realism: OutdoorRealism, lidar: SpinningLidar | None,
                 scene_for: Callable[[np.random.Generator | None], StreetScene]) -> None:
        sensor_rng, clutter_rng, jitter_rng = _streams(seed, 20, 3)
        self.realism, self.jitter_rng = realism, jitter_rng
        self.sensor = str(sensor_rng.choice(list(LIDAR_MODELS))) if realism.sensor == "random" else realism.sensor
        self.lidar = lidar_model(self.sensor) if self.sensor is not None else lidar or _default_lidar()
        self.scene = scene_for(clutter_rng if realism.clutter else None)
        self.height = self.lidar.mount_height_m
        if realism.height_jitter_m > 0.0:
            self.height += jitter_rng.uniform(-realism.height_jitter_m, realism.height_jitter_m)
        self._clutter_rng = clutter_rng

    def pose(self, s: float, lateral: float) -> np.ndarray:
        """world_T_sensor at road position ``s``, ``lateral``, tilted by a fresh draw when pitch jitter is on."""
        T = self.scene.sensor_pose(s, lateral, self.height)
        limit = np.radians(self.realism.pitch_jitter_deg)
        if limit > 0.0:
            tilt = np.eye(4)
            tilt[:3, :3] = axis_angle_to_matrix(np.array([*self.jitter_rng.uniform(-limit, limit, 2), 0.0]))
            T = T @ tilt
        return T

    def traffic_around(self, s: float) -> Traffic | None:
        """Fresh traffic around road position ``s`` when clutter is on (one draw per viewpoint tried), else None."""
        return Traffic.random(self._clutter_rng, self.scene, s) if self.realism.clutter else None

    def scan(self, raycaster: o3d.t.geometry.RaycastingScene, world_T_sensor: np.ndarray, rng: np.random.Generator,
             traffic: Traffic | None, time_s: float) -> np.ndarray:
        """One scan, with the traffic (if any) where it is at ``time_s``."""
        movers = make_raycaster(traffic.mesh_at(self.scene, time_s)) if traffic is not None else None
        return self.lidar.scan(raycaster, world_T_sensor, rng, movers)


def _road_interval(scene: StreetScene, s0: float, sign: float, lateral_a: float, lateral_b: float,
                   separation_range_m: tuple[float, float], step: float = 0.5) -> tuple[float, float] | None:
    """Road distances d (from ``s0`` in direction ``sign``) whose straight-line sensor separation lies in range.

    Around a corner the chord is shorter than the road distance, so the lower end is where the chord first reaches
    the minimum and stays there; None when no distance up to half the loop qualifies.
    """
    lo, hi = separation_range_m
    d = np.arange(0.0, min(hi, scene.route.length / 2) + step / 2, step)
    a, _ = scene.route.offset_point(s0, lateral_a)
    b, _ = scene.route.offset_point(s0 + sign * d, lateral_b)
    chord = np.linalg.norm(b - a, axis=1)
    short = np.flatnonzero(chord < lo)
    start = int(short[-1]) + 1 if len(short) else 0
    if start >= len(d) - 1:
        return None
    return float(d[start]), float(d[-1])


def _outdoor_pair(seed: int, overlap_range: tuple[float, float], separation_range_m: tuple[float, float],
                  lidar: SpinningLidar | None, max_attempts: int, realism: OutdoorRealism) -> SimPair:
    scene_rng, pose_rng, noise_rng = _streams(seed, 2, 3)
    rig = _OutdoorRig(seed, realism, lidar, lambda clutter_rng: street_loop(scene_rng, clutter_rng=clutter_rng))
    scene = rig.scene
    raycaster = make_raycaster(scene.mesh)
    goal = pose_rng.uniform(*overlap_range)
    radius = OVERLAP_RADIUS_VOXELS * OUTDOOR_VOXEL
    for attempt in range(max_attempts):
        s0 = pose_rng.uniform(0.0, scene.route.length)
        sign = pose_rng.choice([-1.0, 1.0])
        lateral_a, lateral_b = pose_rng.uniform(-1.5, 1.5, 2)
        world_T_source = rig.pose(s0, lateral_a)
        traffic = rig.traffic_around(s0)
        source = rig.scan(raycaster, world_T_source, noise_rng, traffic, 0.0)
        source_voxels = grid_subsample(source, OUTDOOR_VOXEL)
        if len(source_voxels) < MIN_CLOUD_POINTS:
            continue

        def render(d: float) -> _Candidate:
            world_T_target = rig.pose(s0 + sign * d, lateral_b)
            target = rig.scan(raycaster, world_T_target, noise_rng, traffic, d / DRIVE_SPEED_MPS)
            return _Candidate(target, grid_subsample(target, OUTDOOR_VOXEL),
                              invert_transform(world_T_target) @ world_T_source, d)

        road = _road_interval(scene, s0, sign, lateral_a, lateral_b, separation_range_m)
        if road is None:
            continue
        meter = _OverlapMeter(source_voxels, radius, pose_rng)
        best = _search_overlap(render, meter, road, goal, overlap_range)
        if best is not None:
            meta = {"seed": int(seed), "attempt": attempt, "goal_overlap": round(float(goal), 4),
                    "separation_m": round(float(np.linalg.norm(best.T_target_source[:3, 3])), 4),
                    "route_distance_m": round(float(best.parameter), 4), "voxel_size": OUTDOOR_VOXEL,
                    **scene.meta, **realism.meta(rig.sensor, rig.height)}
            return SimPair(f"sim-outdoor-{seed:08d}", CATEGORIES["outdoor"], source, best.cloud,
                           best.T_target_source, best.overlap, meta)
    raise RuntimeError(f"simulate_pair: outdoor seed {seed}: no pair with overlap in {overlap_range} within "
                       f"separations {separation_range_m} m after {max_attempts} attempts")


@lru_cache(maxsize=1)
def _default_lidar() -> SpinningLidar:
    """The default LiDAR, built once per process (its ray table takes a while to set up)."""
    return SpinningLidar()


def simulate_pair(kind: str, seed: int, overlap_range: tuple[float, float] = (0.1, 0.9), *,
                  separation_range_m: tuple[float, float] = (0.0, 60.0), frames: int = 5,
                  lidar: SpinningLidar | None = None, max_attempts: int = 48, sensor: str | None = None,
                  clutter: bool = False, height_jitter_m: float = 0.0, pitch_jitter_deg: float = 0.0) -> SimPair:
    """One pair of ``kind`` 'indoor' (fused RGB-D fragments) or 'outdoor' (LiDAR scans), deterministic from ``seed``.

    The overlap goal is drawn uniformly from ``overlap_range``; the returned pair's measured overlap (fraction of
    source points with a target point within 2 voxels after the ground truth; voxels of 2.5 cm indoor, 0.3 m
    outdoor) lies in that range. Outdoor pairs are ``separation_range_m`` apart along the road (use (10, 60) for the
    KITTI protocol); indoor fragments fuse ``frames`` depth frames. Viewpoints are drawn again up to ``max_attempts``
    times (cluttered rooms at 10-30 % overlap need up to about 20); attempts are sequential, so a pair found early
    is the same whatever the limit. Raises RuntimeError when no viewpoint gives an overlap in range (narrow ranges
    far from what the scene allows). Outdoor only, all off by default: ``sensor``, ``clutter``,
    ``height_jitter_m`` and ``pitch_jitter_deg`` make the scans more like real ones (:class:`OutdoorRealism`;
    ``sensor`` replaces ``lidar``).
    """
    if kind not in KINDS:
        raise ValueError(f"simulate_pair: kind must be one of {KINDS}, got {kind!r}")
    overlap_range = _check_overlap_range(overlap_range)
    if frames < 1 or max_attempts < 1:
        raise ValueError(f"simulate_pair: frames and max_attempts must be >= 1, got {frames}, {max_attempts}")
    realism = OutdoorRealism(sensor, bool(clutter), float(height_jitter_m), float(pitch_jitter_deg))
    if kind == "indoor":
        if not realism.is_default:
            raise ValueError("simulate_pair: sensor, clutter, height_jitter_m and pitch_jitter_deg apply to outdoor "
                             "pairs only")
        return _indoor_pair(seed, overlap_range, frames, max_attempts)
    if sensor is not None and lidar is not None:
        raise ValueError("simulate_pair: give either lidar (a SpinningLidar) or sensor (a model name), not both")
    lo, hi = (float(v) for v in separation_range_m)
    if not 0.0 <= lo < hi:
        raise ValueError(f"simulate_pair: separation_range_m must satisfy 0 <= lo < hi, got {separation_range_m}")
    return _outdoor_pair(seed, overlap_range, (lo, hi), lidar, max_attempts, realism)


def simulate_drive(seed: int, num_scans: int, spacing_m: float = 1.0, *, speed_mps: float = 10.0,
                   loop_length_m: float | None = None, lidar: SpinningLidar | None = None) -> SimDrive:
    """A LiDAR drive of ``num_scans`` scans ``spacing_m`` apart around a street loop, deterministic from ``seed``.

    The loop is sized so that the drive goes about 10 % past its start (clamped to 80-400 m; longer drives lap it
    again), so the last scans revisit the first place and loop closures exist; ``meta['closes_loop']`` says whether
    that happened. Stamps assume a constant ``speed_mps``. Poses are world_T_sensor with z along the ground normal.
    """
    if not isinstance(num_scans, (int, np.integer)) or num_scans < 1:
        raise ValueError(f"simulate_drive: num_scans must be a positive integer, got {num_scans!r}")
    if not (np.isfinite(spacing_m) and spacing_m > 0) or not (np.isfinite(speed_mps) and speed_mps > 0):
        raise ValueError(f"simulate_drive: spacing_m and speed_mps must be positive, got {spacing_m}, {speed_mps}")
    scene_rng, pose_rng, noise_rng = _streams(seed, 3, 3)
    distance = (num_scans - 1) * spacing_m
    length = loop_length_m if loop_length_m is not None else float(np.clip(distance / 1.1, 80.0, 400.0))
    scene: StreetScene = street_loop(scene_rng, length)
    raycaster = make_raycaster(scene.mesh)
    lidar = lidar or _default_lidar()
    start = pose_rng.uniform(0.0, scene.route.length)
    wobble_amplitude, wobble_period = pose_rng.uniform(0.0, 0.8), pose_rng.uniform(40.0, 120.0)
    scans, poses, stamps = [], [], []
    for i in range(num_scans):
        s = start + i * spacing_m
        pose = scene.sensor_pose(s, wobble_amplitude * np.sin(2 * np.pi * s / wobble_period))
        scans.append(lidar.scan(raycaster, pose, noise_rng))
        poses.append(pose)
        stamps.append(i * spacing_m / speed_mps)
    meta = {"seed": int(seed), "laps": round(distance / scene.route.length, 4),
            "closes_loop": bool(distance >= scene.route.length), **scene.meta}
    return SimDrive(scans, poses, stamps, meta)


def write_pairs_dir(out_dir: str | Path, pairs: list[SimPair]) -> Path:
    """Write ``pairs`` in the pairs format (pairs.json + clouds/<id>_{source,target}.npy); returns pairs.json's path.

    An existing pairs.json in ``out_dir`` is replaced. Extra keys (``overlap``, ``meta``) ride along in the JSON.
    """
    out = Path(out_dir)
    (out / "clouds").mkdir(parents=True, exist_ok=True)
    ids = [p.id for p in pairs]
    if len(set(ids)) != len(ids):
        raise ValueError("write_pairs_dir: pair ids must be unique")
    entries = []
    for pair in pairs:
        names = {}
        for role in ("source", "target"):
            names[role] = f"clouds/{pair.id}_{role}.npy"
            np.save(out / names[role], np.asarray(getattr(pair, role), dtype=np.float32))
        entries.append({"id": pair.id, "category": pair.category, "source": names["source"],
                        "target": names["target"], "T_target_source": np.asarray(pair.T_target_source).tolist(),
                        "overlap": float(pair.overlap), "meta": pair.meta})
    path = out / "pairs.json"
    path.write_text(json.dumps(entries, indent=1), encoding="utf-8")
    return path
