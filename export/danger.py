"""Numpy twin of ``jaxnav/danger.py``: the site reward's cost of approaching a worker too fast (or unseen),
with every tracked worker present (no mask). Numpy only (the onboard runtime).
"""

from __future__ import annotations

import numpy as np

from export.kinematics import dot, norm

F32 = np.float32
MOVING_SPEED = 1e-3  # m/s, jaxnav.danger.MOVING_SPEED


def approach_excess(rel, robot_velocity, worker_velocity, facing, fov_half_angle, approach_speed, surprise_speed):
    """``danger.approach_excess``: m/s by which the approach to each worker exceeds its limit (broadcasting)."""
    toward = rel / np.maximum(norm(rel), F32(1e-9))[..., None]
    own = dot(robot_velocity, toward)
    closing = dot(robot_velocity - worker_velocity, toward)
    approach = np.minimum(own, closing)
    unseen = dot(facing, -toward) < np.cos(fov_half_angle)
    limit = np.where(unseen, np.minimum(surprise_speed, approach_speed), approach_speed)
    return np.maximum(approach - limit, F32(0.0))


def observed_facing(rel, worker_velocity):
    """``danger.observed_facing``: the walking direction, or away from the robot for a standing worker."""
    speed = norm(worker_velocity)
    away = rel / np.maximum(norm(rel), F32(1e-9))[..., None]
    walking = worker_velocity / np.maximum(speed, F32(1e-9))[..., None]
    return np.where((speed > MOVING_SPEED)[..., None], walking, away)


def approach_cost(robot_position, robot_velocity, worker_position, worker_velocity, facing, gap, reward: dict):
    """``danger.approach_cost`` with every tracked worker present: summed excess within range, last axis."""
    excess = approach_excess(
        worker_position - robot_position,
        robot_velocity,
        worker_velocity,
        facing,
        reward["worker_fov_half_angle"],
        reward["danger_approach_speed"],
        reward["surprise_approach_speed"],
    )
    return np.sum(np.where(gap < reward["danger_range"], excess, F32(0.0)), axis=-1)
