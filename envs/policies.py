"""Scripted robot policies on CrowdNav observations: ORCA (the paper's baseline), straight line, random."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.crowdnav import CrowdNavParams, Observation
from jaxnav import orca


def orca_robot_action(obs: Observation, params: CrowdNavParams, safety_space=0.0, max_neighbors: int = 10):
    """CrowdNav's ORCA robot policy (holonomic velocity).

    The robot solves ORCA as agent 0 against the humans it observes: every radius is
    ``r + 0.01 + safety_space``, the robot's max speed is its ``v_pref``, its preferred velocity
    is ``goal - p`` capped at unit length. Safety 0 is the test policy; 0.15 the IL demonstrator.
    """
    robot, humans = obs.robot, obs.humans
    padding = params.orca_radius_padding + safety_space
    order, valid = orca.nearest_neighbors(
        robot.position, humans.position, humans.mask, params.orca.neighbor_dist, max_neighbors
    )
    pref = orca.goal_pref_velocity(robot.position, robot.goal, 1.0)
    return orca.orca_velocity(
        robot.position,
        robot.velocity,
        robot.radius + padding,
        robot.v_pref,
        pref,
        humans.position[order],
        humans.velocity[order],
        humans.radius[order] + padding,
        valid,
        orca.no_obstacles(),
        params.orca,
    )


def linear_action(obs: Observation, params: CrowdNavParams):
    """Straight to the goal at ``v_pref`` (CrowdNav's ``linear`` policy), holonomic."""
    del params
    delta = obs.robot.goal - obs.robot.position
    norm = jnp.linalg.norm(delta)
    return jnp.where(norm > 0, delta / jnp.where(norm > 0, norm, 1.0), 0.0) * obs.robot.v_pref


def random_holonomic_action(key, obs: Observation, params: CrowdNavParams):
    """A uniformly random velocity inside the ``v_pref`` disc."""
    del params
    key_r, key_a = jax.random.split(key)
    speed = jnp.sqrt(jax.random.uniform(key_r)) * obs.robot.v_pref
    angle = jax.random.uniform(key_a, minval=0.0, maxval=2 * jnp.pi)
    return speed * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
