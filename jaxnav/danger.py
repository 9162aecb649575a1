"""Dangerous approaches to workers: one rule for the site reward, the planners' lookahead and the metrics.

A robot's movement towards a worker is *dangerous* when, at close range, it approaches faster than a limit:
``danger_approach_speed`` for a worker who sees the robot, the smaller ``surprise_approach_speed`` for one
who does not (the robot lies outside ``fov_half_angle`` of where the worker faces). ``eval/METRICS.md``
defines the metric; the site reward charges the excess as a graded cost (``SiteParams.danger_penalty``), and
the constant-velocity lookahead (:meth:`jaxnav.planner.Planner.constant_velocity_lookahead`, mirrored by the
onboard runtime) predicts the same cost from observed workers.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxnav import geometry

MOVING_SPEED = 1e-3  # m/s: slower than this a worker is standing (its facing comes from elsewhere, or is unknown)


def approach_excess(rel, robot_velocity, worker_velocity, facing, fov_half_angle, approach_speed, surprise_speed):
    """The m/s (``>= 0``) by which the robot's approach to each worker exceeds its limit: the evaluation's
    *dangerous movement* rule (``eval/METRICS.md``) before its range test; shapes broadcast over leading axes.

    ``rel`` = worker - robot position. Approach = ``min(own, closing)``: the robot's velocity component toward
    the worker, counted as far as the gap closes (following a walking worker at a steady distance approaches
    nothing). Its limit is ``approach_speed``, or the smaller of it and ``surprise_speed`` when the robot lies
    outside ``fov_half_angle`` of the worker's ``facing`` (unit vectors).
    """
    toward = rel / jnp.maximum(geometry.norm2(rel), 1e-9)[..., None]  # robot -> worker
    own = geometry.dot2(robot_velocity, toward)
    closing = geometry.dot2((robot_velocity - worker_velocity), toward)
    approach = jnp.minimum(own, closing)
    unseen = geometry.dot2(facing, -toward) < jnp.cos(fov_half_angle)
    limit = jnp.where(unseen, jnp.minimum(surprise_speed, approach_speed), approach_speed)
    return jnp.maximum(approach - limit, 0.0)


def approach_cost(robot_position, robot_velocity, worker_position, worker_velocity, facing, gap, mask, params):
    """Sum over the last (worker) axis of :func:`approach_excess` for the present workers (``mask``) whose gap
    is ``< params.danger_range``: the evaluation's dangerous movement as a graded cost. ``params``: the site's
    reward fields (``SiteParams``: ``danger_range``, ``danger_approach_speed``, ``surprise_approach_speed``,
    ``worker_fov_half_angle``); ``facing``: unit vectors; leading axes broadcast (a candidate axis, say)."""
    excess = approach_excess(
        worker_position - robot_position,
        robot_velocity,
        worker_velocity,
        facing,
        params.worker_fov_half_angle,
        params.danger_approach_speed,
        params.surprise_approach_speed,
    )
    near = mask & (gap < params.danger_range)
    return jnp.sum(jnp.where(near, excess, 0.0), axis=-1)


def observed_facing(rel, worker_velocity):
    """Where observed workers face, as far as a robot can tell: the walking direction of a moving worker; for a
    standing one (speed ``<= MOVING_SPEED``) the facing is unknown, so the worst case: away from the robot
    (``rel`` = worker - robot position; unit vectors, shapes broadcast)."""
    speed = geometry.norm2(worker_velocity)
    away = rel / jnp.maximum(geometry.norm2(rel), 1e-9)[..., None]
    walking = worker_velocity / jnp.maximum(speed, 1e-9)[..., None]
    return jnp.where((speed > MOVING_SPEED)[..., None], walking, away)
