"""Rigid-transform helpers used across the package (4x4 homogeneous matrices, float64)."""
from __future__ import annotations

import numpy as np

#: Ground truth composed from float poses is only nearly orthonormal (3DMatch's gt.log: errors up to ~6e-4), so
#: checks of a ground-truth transform allow this much deviation from a rotation.
GT_RIGIDITY_TOLERANCE = 1e-2


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Move (N, 3) points by the 4x4 rigid transform T."""
    return points @ T[:3, :3].T + T[:3, 3]


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform without a general matrix inverse."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def random_rotation(rng: np.random.Generator, max_angle_rad: float = np.pi) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [0, max_angle_rad]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return axis_angle_to_matrix(axis * rng.uniform(0.0, max_angle_rad))


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector (axis * angle) to a 3x3 matrix."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble a 4x4 transform from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Relative rotation error arccos((tr(R^T R*) - 1) / 2) in degrees."""
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Euclidean translation error."""
    return float(np.linalg.norm(np.asarray(t_est) - np.asarray(t_gt)))


def is_rigid(T: np.ndarray, tol: float = 1e-5) -> bool:
    """True when T is a finite 4x4 homogeneous matrix with a proper rotation block."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol
            and np.allclose(T[3], [0, 0, 0, 1], atol=tol))
