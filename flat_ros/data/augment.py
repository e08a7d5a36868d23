"""The paper's training augmentations, applied to a pair while keeping ``T_target_source`` exact.

Indoor (3DMatch): a full random rotation of one of the two clouds and +-2.5 mm noise. Outdoor (KITTI): +-5 mm noise,
one scale factor in [0.8, 1.2] and one shift of up to 2 m per axis applied to both clouds; on top of the paper, a
turn of one cloud about the up axis (``data.augment_yaw_deg``: a LiDAR revisits a place from any heading) and a
few degrees of roll and pitch (``data.augment_tilt_deg``: sensor mounting and uneven ground), both off by default.
Noise is uniform per coordinate (the GeoTransformer convention, (rand - 0.5) * 2 * amplitude); it does not touch the
ground truth.
The rotation's largest angle is a training-config key (``data.augment_max_rotation_deg``, default 180 = the
paper's full rotation): a short CPU run can limit it, at the price of features that are robust to that range only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from flat_ros.geometry.transforms import axis_angle_to_matrix, random_rotation


@dataclass(frozen=True)
class Augmentation:
    """Random pair augmentation; ``__call__`` returns new (source, target, T_target_source) with T kept consistent.

    If ``target = R source + t`` before, then after a rotation Q of one cloud, a common scale s and a common shift c
    the returned transform satisfies ``target' = R' source' + t'`` exactly: rotating the target gives (QR, Qt),
    rotating the source gives (RQ^T, t); scaling and shifting both gives (R, s t + c - R c).
    """

    rotate_one: bool = False
    noise_amplitude: float = 0.0
    scale_range: tuple[float, float] = (1.0, 1.0)
    max_shift: float = 0.0
    max_rotation_deg: float = 180.0
    max_yaw_deg: float = 0.0
    max_tilt_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("max_rotation_deg", "max_yaw_deg", "max_tilt_deg"):
            if not 0.0 <= getattr(self, name) <= 180.0:
                raise ValueError(f"Augmentation: {name} must be in [0, 180], got {getattr(self, name)}")
        lo, hi = self.scale_range
        if not 0.0 < lo <= hi:
            raise ValueError(f"Augmentation: scale_range must satisfy 0 < lo <= hi, got {self.scale_range}")
        if self.noise_amplitude < 0 or self.max_shift < 0:
            raise ValueError(f"Augmentation: noise_amplitude and max_shift must be >= 0, got "
                             f"{self.noise_amplitude}, {self.max_shift}")

    def __call__(self, source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        source = np.asarray(source, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        R = np.asarray(T_target_source, dtype=np.float64)[:3, :3].copy()
        t = np.asarray(T_target_source, dtype=np.float64)[:3, 3].copy()
        Q = self._rotation(rng)
        if Q is not None:
            if rng.random() < 0.5:
                source = source @ Q.T
                R = R @ Q.T
            else:
                target = target @ Q.T
                R, t = Q @ R, Q @ t
        scale = rng.uniform(*self.scale_range)
        shift = rng.uniform(-self.max_shift, self.max_shift, 3)
        source = source * scale + shift
        target = target * scale + shift
        t = scale * t + shift - R @ shift
        if self.noise_amplitude > 0:
            source = source + rng.uniform(-self.noise_amplitude, self.noise_amplitude, source.shape)
            target = target + rng.uniform(-self.noise_amplitude, self.noise_amplitude, target.shape)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return source.astype(np.float32), target.astype(np.float32), T

    def _rotation(self, rng: np.random.Generator) -> np.ndarray | None:
        """The rotation applied to one of the clouds: a random axis (``rotate_one``), or a yaw about z composed
        with a small tilt about a random horizontal axis; None when the augmentation rotates nothing."""
        if self.rotate_one:
            return random_rotation(rng, math.radians(self.max_rotation_deg))
        if self.max_yaw_deg == 0.0 and self.max_tilt_deg == 0.0:
            return None
        yaw = rng.uniform(-1.0, 1.0) * math.radians(self.max_yaw_deg)
        heading = rng.uniform(0.0, 2.0 * math.pi)
        tilt = rng.uniform(0.0, math.radians(self.max_tilt_deg))
        tilt_axis = np.array([math.cos(heading), math.sin(heading), 0.0])
        return axis_angle_to_matrix(tilt_axis * tilt) @ axis_angle_to_matrix(np.array([0.0, 0.0, yaw]))


INDOOR_AUGMENTATION = Augmentation(rotate_one=True, noise_amplitude=0.0025)
OUTDOOR_AUGMENTATION = Augmentation(noise_amplitude=0.005, scale_range=(0.8, 1.2), max_shift=2.0)


def augmentation_for(kind: str, max_rotation_deg: float = 180.0, max_yaw_deg: float = 0.0,
                     max_tilt_deg: float = 0.0) -> Augmentation:
    """The paper's augmentation for 'indoor' or 'outdoor' pairs, its rotation limited to ``max_rotation_deg``;
    outdoor pairs may also turn one cloud by up to ``max_yaw_deg`` about z and tilt it by up to ``max_tilt_deg``."""
    table = {"indoor": INDOOR_AUGMENTATION, "outdoor": OUTDOOR_AUGMENTATION}
    if kind not in table:
        raise ValueError(f"augmentation_for: kind must be 'indoor' or 'outdoor', got {kind!r}")
    if kind == "indoor" and (max_yaw_deg or max_tilt_deg):
        raise ValueError("augmentation_for: yaw and tilt augmentation are for outdoor pairs; indoor pairs are "
                         "rotated about any axis (data.augment_max_rotation_deg)")
    return replace(table[kind], max_rotation_deg=float(max_rotation_deg), max_yaw_deg=float(max_yaw_deg),
                   max_tilt_deg=float(max_tilt_deg))
