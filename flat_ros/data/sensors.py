"""Simulated range sensors by ray casting (``open3d.t.geometry.RaycastingScene``).

* :class:`RGBDCamera` — a depth camera whose frames along a short trajectory are fused into one 3DMatch-style
  fragment: depth noise growing with z^2, no return at grazing incidence or beyond the depth limit, random dropouts,
  fused in the first camera's optical frame (x right, y down, z forward) and voxelised (voxel means, the
  convention of ``flat_ros.geometry.preprocess``, so the preset's own voxelisation leaves a fragment unchanged).
* :class:`SpinningLidar` — a multi-beam spinning LiDAR (HDL-64-like by default): beam elevations, azimuth steps,
  range limits and noise, random dropouts, and the self-occlusion of the vehicle it sits on; scans come back in the
  sensor frame (x forward, y left, z up). :func:`lidar_model` builds the models of real sensors by name
  (:data:`LIDAR_MODELS`: Velodyne HDL-64E and VLP-16, Ouster OS1-64 (both generations), OS1-128 and OS0-64).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import open3d as o3d

from flat_ros.geometry.preprocess import grid_subsample
from flat_ros.geometry.transforms import invert_transform


def make_raycaster(mesh: o3d.t.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """A ray casting scene holding ``mesh`` (build it once per scene and cast many scans against it)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def cast(raycaster: o3d.t.geometry.RaycastingScene, origins: np.ndarray, directions: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray]:
    """Cast rays from ``origins`` ((3,) or (N, 3)) along (N, 3) ``directions``.

    Returns the hit parameter t (inf on a miss, in units of the direction's length) and the hit surface normals.
    """
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = directions
    answer = raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
    return answer["t_hit"].numpy(), answer["primitive_normals"].numpy()


def _incidence_cosine(directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """|cos| of the angle between each ray and the surface normal it hit (1 = head on, 0 = grazing)."""
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    return np.abs(np.einsum("ij,ij->i", unit, normals))


@dataclass
class RGBDCamera:
    """A pinhole depth camera (Kinect-like noise) whose ``stride``-subsampled pixels are cast as rays.

    Depth noise sigma(z) = ``noise_base`` + ``noise_quadratic`` * z^2 (structured-light sensors degrade with z^2).
    """

    width: int = 640
    height: int = 480
    fov_deg: float = 60.0
    stride: int = 4
    min_depth: float = 0.3
    max_depth: float = 4.0
    noise_base: float = 0.001
    noise_quadratic: float = 0.0025
    grazing_cosine: float = 0.15
    dropout: float = 0.02

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.stride <= 0:
            raise ValueError(f"RGBDCamera: width, height and stride must be positive, got "
                             f"{self.width}x{self.height}/{self.stride}")
        if not 1.0 < self.fov_deg < 170.0:
            raise ValueError(f"RGBDCamera: fov_deg must be in (1, 170), got {self.fov_deg}")
        if not 0.0 <= self.min_depth < self.max_depth:
            raise ValueError(f"RGBDCamera: need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        fx = (self.width / 2) / np.tan(np.radians(self.fov_deg) / 2)
        u, v = np.meshgrid(np.arange(0, self.width, self.stride) + 0.5, np.arange(0, self.height, self.stride) + 0.5)
        # Directions with z = 1, so the ray parameter t is the depth itself.
        self._directions = np.stack([(u.ravel() - self.width / 2) / fx, (v.ravel() - self.height / 2) / fx,
                                     np.ones(u.size)], axis=1)

    def frame(self, raycaster: o3d.t.geometry.RaycastingScene, world_T_camera: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """One noisy depth frame as (N, 3) points in the camera's optical frame."""
        R, origin = world_T_camera[:3, :3], world_T_camera[:3, 3]
        world_dirs = self._directions @ R.T
        depth, normals = cast(raycaster, origin, world_dirs)
        keep = np.isfinite(depth) & (depth > self.min_depth) & (depth < self.max_depth)
        keep &= _incidence_cosine(world_dirs, normals) > self.grazing_cosine
        keep &= rng.random(len(depth)) >= self.dropout
        z = depth[keep].astype(np.float64)
        z = z + rng.normal(0.0, 1.0, len(z)) * (self.noise_base + self.noise_quadratic * z ** 2)
        return self._directions[keep] * z[:, None]

    def fragment(self, raycaster: o3d.t.geometry.RaycastingScene, world_T_cameras: list[np.ndarray],
                 rng: np.random.Generator, voxel_size: float = 0.025) -> np.ndarray:
        """Fuse the frames seen from ``world_T_cameras`` into the first camera's frame and voxelise them."""
        first_T_world = invert_transform(world_T_cameras[0])
        parts = []
        for world_T_camera in world_T_cameras:
            points = self.frame(raycaster, world_T_camera, rng)
            T = first_T_world @ world_T_camera
            parts.append(points @ T[:3, :3].T + T[:3, 3])
        return grid_subsample(np.concatenate(parts), voxel_size).astype(np.float32)


@dataclass
class SpinningLidar:
    """A spinning multi-beam LiDAR on a vehicle.

    ``ego_box_min``/``ego_box_max`` bound the vehicle body in the sensor frame: rays that meet it first return
    nothing, which, together with the lowest beam's angle, leaves the empty ring around the sensor seen in real scans.
    ``elevations_deg``, when given, lists the beams' elevations (real sensors space them unevenly: the HDL-64E has
    two blocks of 32) and replaces ``beams`` evenly spaced from ``elevation_min_deg`` to ``elevation_max_deg``.
    ``dropout_at_max_range`` adds a dropout that grows linearly with the range, from 0 at the sensor to this
    probability at ``max_range`` (dark surfaces far away return too little light; Ouster sensors lose most returns
    well before their nominal range). ``mount_height_m`` is how high above the ground the simulator places it.
    """

    beams: int = 64
    elevation_min_deg: float = -24.8
    elevation_max_deg: float = 2.0
    azimuth_steps: int = 1024
    min_range: float = 1.0
    max_range: float = 100.0
    range_noise: float = 0.02
    dropout: float = 0.05
    grazing_cosine: float = 0.03
    ego_box_min: tuple[float, float, float] = (-2.6, -0.95, -1.55)
    ego_box_max: tuple[float, float, float] = (1.6, 0.95, -0.6)
    elevations_deg: tuple[float, ...] | None = None
    dropout_at_max_range: float = 0.0
    mount_height_m: float = 1.73

    def __post_init__(self) -> None:
        if self.elevations_deg is not None:
            self.beams = len(self.elevations_deg)
            self.elevation_min_deg, self.elevation_max_deg = min(self.elevations_deg), max(self.elevations_deg)
        if not 0.0 <= self.dropout_at_max_range <= 1.0 or not self.mount_height_m > 0.0:
            raise ValueError(f"SpinningLidar: need 0 <= dropout_at_max_range <= 1 and mount_height_m > 0, got "
                             f"{self.dropout_at_max_range}, {self.mount_height_m}")
        if self.beams < 1 or self.azimuth_steps < 1:
            raise ValueError(f"SpinningLidar: beams and azimuth_steps must be >= 1, got {self.beams}, "
                             f"{self.azimuth_steps}")
        if not -90.0 <= self.elevation_min_deg <= self.elevation_max_deg <= 90.0:
            raise ValueError(f"SpinningLidar: need -90 <= elevation_min_deg <= elevation_max_deg <= 90, got "
                             f"{self.elevation_min_deg}, {self.elevation_max_deg}")
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(f"SpinningLidar: need 0 <= min_range < max_range, got {self.min_range}, "
                             f"{self.max_range}")
        elevation = np.radians(np.sort(self.elevations_deg) if self.elevations_deg is not None else
                               np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.beams))
        azimuth = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        self._directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                                    axis=-1).reshape(-1, 3)
        self._ego_blocked = self._hits_ego_box(self._directions)

    def _hits_ego_box(self, directions: np.ndarray) -> np.ndarray:
        """Slab test: which unit rays from the sensor origin enter the vehicle box (at any distance)."""
        lo, hi = np.asarray(self.ego_box_min), np.asarray(self.ego_box_max)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = lo / directions, hi / directions
        near = np.nanmax(np.minimum(t0, t1), axis=1)
        far = np.nanmin(np.maximum(t0, t1), axis=1)
        return (near <= far) & (far > 0)

    def scan(self, raycaster: o3d.t.geometry.RaycastingScene, world_T_sensor: np.ndarray,
             rng: np.random.Generator, movers: o3d.t.geometry.RaycastingScene | None = None) -> np.ndarray:
        """One revolution as float32 (N, 3) points in the sensor frame.

        ``movers``, a second scene with the objects that move between scans, is cast too: each ray returns
        whichever of the two scenes it meets first.
        """
        R, origin = world_T_sensor[:3, :3], world_T_sensor[:3, 3]
        world_dirs = self._directions @ R.T
        distance, normals = cast(raycaster, origin, world_dirs)
        if movers is not None:
            moving_distance, moving_normals = cast(movers, origin, world_dirs)
            nearer = moving_distance < distance
            distance = np.where(nearer, moving_distance, distance)
            normals[nearer] = moving_normals[nearer]
        keep = np.isfinite(distance) & ~self._ego_blocked & (rng.random(len(distance)) >= self.dropout)
        if self.dropout_at_max_range > 0.0:
            far_dropout = self.dropout_at_max_range * np.minimum(distance / self.max_range, 1.0)
            keep &= rng.random(len(distance)) >= np.nan_to_num(far_dropout, nan=1.0, posinf=1.0)
        index = np.flatnonzero(keep)
        # Unit directions: the incidence cosine is a plain dot product.
        index = index[np.abs(np.einsum("ij,ij->i", world_dirs[index], normals[index])) > self.grazing_cosine]
        measured = distance[index] + rng.normal(0.0, self.range_noise, len(index))
        in_range = (measured > self.min_range) & (measured < self.max_range)
        return (self._directions[index[in_range]] * measured[in_range, None]).astype(np.float32)


def _car_roof_box(mount_height_m: float, roof_m: float = 1.13) -> dict[str, tuple[float, float, float]]:
    """The default vehicle box (0.18 m to ``roof_m`` above the ground) below a sensor mounted ``mount_height_m``
    high: the closer the sensor sits to the roof, the more of its lower beams the roof blocks."""
    return {"ego_box_min": (-2.6, -0.95, round(0.18 - mount_height_m, 3)),
            "ego_box_max": (1.6, 0.95, round(roof_m - mount_height_m, 3)),
            "mount_height_m": mount_height_m}


#: Real sensors by name: beam tables from the data sheets, the azimuth steps of their common 10 Hz modes (the
#: VLP-16: 0.2 degrees), their ranges, and the car they ride on (``mount_height_m``: KITTI's 1.73 m for the HDL-64E).
#: ``os1_64_gen1`` is the first-generation OS1-64 (33.2 degrees of vertical field, as in MulRan); ``os1_64`` and
#: ``os1_128`` are the current ones (45 degrees).
#: The Ouster models lose returns with range (``dropout_at_max_range``): real OS1 scans hold about a third of the
#: simulated share of points beyond 40 m (``flat-ros scan-stats``).
LIDAR_MODELS: dict[str, dict] = {
    "hdl64e": {"elevations_deg": tuple(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)])
                                       .round(4)), "azimuth_steps": 1024, "max_range": 120.0,
               **_car_roof_box(1.73)},
    "os1_64": {"beams": 64, "elevation_min_deg": -22.5, "elevation_max_deg": 22.5, "azimuth_steps": 1024,
               "max_range": 120.0, "range_noise": 0.03, "dropout_at_max_range": 0.8, **_car_roof_box(1.8)},
    "os1_64_gen1": {"beams": 64, "elevation_min_deg": -16.6, "elevation_max_deg": 16.6, "azimuth_steps": 1024,
                    "max_range": 120.0, "range_noise": 0.03, "dropout_at_max_range": 0.8, **_car_roof_box(1.8)},
    "os1_128": {"beams": 128, "elevation_min_deg": -22.5, "elevation_max_deg": 22.5, "azimuth_steps": 1024,
                "max_range": 120.0, "range_noise": 0.03, "dropout_at_max_range": 0.8, **_car_roof_box(1.8)},
    "os0_64": {"beams": 64, "elevation_min_deg": -45.0, "elevation_max_deg": 45.0, "azimuth_steps": 1024,
               "max_range": 50.0, "range_noise": 0.03, "dropout_at_max_range": 0.5, **_car_roof_box(1.7)},
    "vlp16": {"beams": 16, "elevation_min_deg": -15.0, "elevation_max_deg": 15.0, "azimuth_steps": 1800,
              "max_range": 100.0, "range_noise": 0.03, **_car_roof_box(1.73)},
}


@lru_cache(maxsize=len(LIDAR_MODELS))
def lidar_model(name: str) -> SpinningLidar:
    """The :class:`SpinningLidar` of a real sensor in :data:`LIDAR_MODELS`, built once per process."""
    if name not in LIDAR_MODELS:
        raise ValueError(f"unknown LiDAR model {name!r}; known: {', '.join(LIDAR_MODELS)}")
    return SpinningLidar(**LIDAR_MODELS[name])
