"""Accompany as a following controller: where the robot should be next to the worker it accompanies.

Pure JAX, one robot and one target (vmap for batches); the env computes it from what the rover senses (the
target's tracked position and velocity), never from the worker's true state.

**Follow goal** (:func:`follow_goal`). ``D = robot radius + target radius + follow_gap`` is the stated centre
distance (the surface gap ``follow_gap`` in the middle of the accompany band). With the target walking (speed
above ``moving_speed``, direction ``u``):

* the robot *behind* the target (``(robot - target) . u <= 0``): the goal is ``D`` behind the target, turned by
  ``follow_angle`` from straight behind towards the side the robot is on. It keeps up because the goal walks
  with the target (the planners steer for it ``lead`` seconds ahead, :meth:`envs.site.SiteEnv.planner_goal`).
* the robot *ahead* of the target (the target turned back, or walks towards the robot): the goal is ``D`` to the
  side of the target, perpendicular to its walking direction, on the robot's side. The robot gives way: it
  steps out of the target's path instead of passing through the target's personal space to get behind it, and
  falls in behind once the target has passed.

With the target standing, the goal is ``D`` from the target on the line towards the robot: the robot waits at
the stated distance where it is and never circles the worker.

**Trail** (:func:`trail_goal`). A follow goal can lie behind clutter the target walked around; steering
straight at it drives the robot into that clutter. The env keeps the last positions the target was tracked at
(its *trail*, known to be walkable) and the planners steer for the follow goal when the robot can drive to it in
a straight line, else for the newest trail point it can drive to in a straight line (the disc kept
``clearance`` from clutter, as :func:`jaxnav.navigation.local_goal`'s visibility test).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxnav import geometry

Array = jnp.ndarray


@struct.dataclass
class FollowParams:
    """Traced parameters of the following controller (m, rad, m/s)."""

    follow_gap: Array = 1.1  # surface gap kept to the target: the middle of the accompany band [0.7, 1.5]
    follow_angle: Array = 0.0  # rad from straight behind a walking target, towards the robot's side
    moving_speed: Array = 0.1  # m/s: the target walks above it


def _unit(v, fallback):
    n = geometry.norm2(v)
    return jnp.where(n > 1e-6, v / jnp.maximum(n, 1e-9), fallback)


def follow_goal(robot_position, robot_radius, target_position, target_velocity, target_radius, params: FollowParams):
    """Where the robot should be (2,): the module docstring's rule."""
    robot_position = jnp.asarray(robot_position, jnp.float32)
    target_position = jnp.asarray(target_position, jnp.float32)
    distance = robot_radius + target_radius + params.follow_gap
    speed = geometry.norm2(target_velocity)
    rel = robot_position - target_position
    towards_robot = _unit(rel, jnp.array([1.0, 0.0], jnp.float32))
    u = target_velocity / jnp.maximum(speed, 1e-9)
    left = jnp.stack([-u[1], u[0]])
    side = jnp.where(jnp.dot(rel, left) >= 0, 1.0, -1.0)  # +1: the robot is on the target's left
    angle = -side * params.follow_angle  # clockwise turns "behind" (-u) towards u's left, anticlockwise its right
    c, s = jnp.cos(angle), jnp.sin(angle)
    beside_behind = jnp.stack([-(c * u[0] - s * u[1]), -(s * u[0] + c * u[1])])
    ahead = jnp.dot(rel, u) > 0
    walking_offset = jnp.where(ahead, side * left, beside_behind)
    offset = jnp.where(speed > params.moving_speed, walking_offset, towards_robot)
    return target_position + distance * offset


def trail_goal(robot_position, robot_radius, goal, trail, trail_mask, clutter: geometry.Clutter, clearance):
    """``goal`` if the robot can drive to it in a straight line, else the newest point of ``trail`` ``(L, 2)``
    (oldest first; ``trail_mask`` marks the recorded ones) it can drive to, else ``goal`` (2,)."""
    robot_position = jnp.asarray(robot_position, jnp.float32)
    floor = jnp.minimum(clearance, geometry.disc_clearance(clutter, robot_position, robot_radius)) - 1e-4

    def reachable(point):
        return geometry.segment_distance(clutter, robot_position, point) - robot_radius >= floor

    ok = jax.vmap(reachable)(trail) & trail_mask
    newest = trail.shape[0] - 1 - jnp.argmax(ok[::-1])
    fallback = jnp.where(jnp.any(ok), trail[newest], goal)
    return jnp.where(reachable(goal), goal, fallback)
