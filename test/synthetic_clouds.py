"""Small hand-made clouds shared by the registrar and checkpoint tests."""
from __future__ import annotations

import numpy as np


def room(rng: np.random.Generator, n: int) -> np.ndarray:
    """n points on the floor and two walls of a 4 x 3 x 2.5 m room: well spread, neither plane nor line."""
    u = rng.uniform(size=(n, 2))
    face = rng.integers(0, 3, size=n)
    return np.where((face == 0)[:, None], np.c_[u[:, 0] * 4.0, u[:, 1] * 3.0, np.zeros(n)],
                    np.where((face == 1)[:, None], np.c_[u[:, 0] * 4.0, np.zeros(n), u[:, 1] * 2.5],
                             np.c_[np.zeros(n), u[:, 0] * 3.0, u[:, 1] * 2.5]))


def turned_about_z(pair, yaw_deg: float):
    """A simulator pair with its source turned by ``yaw_deg`` about z, the ground truth turned with it."""
    from dataclasses import replace

    from flat_ros.registration.heading_search import yaw_rotation

    turn = np.eye(4)
    turn[:3, :3] = yaw_rotation(yaw_deg)
    return replace(pair, source=pair.source @ turn[:3, :3].T,
                   T_target_source=pair.T_target_source @ np.linalg.inv(turn))
