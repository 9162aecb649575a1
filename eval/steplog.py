"""The per-step episode log every evaluated method produces, and every metric consumes.

One format for all methods (DWA only, DWA + SARL, ORCA and social-force robots, PPO) so the metrics
in :mod:`eval.metrics` are computed the same way for each. Arrays are episode-major ``(E, T, ...)``
with ``T`` the rolled horizon; ``active[e, t]`` says step ``t`` belongs to episode ``e`` (an episode
is a prefix of active steps). Positions are the *true* world state (not the planner's estimate).
Step ``t`` goes from the state recorded at ``t`` to ``next_robot_position[e, t]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class StepLog(NamedTuple):
    active: jnp.ndarray  # (E, T) bool: step belongs to the episode
    time: jnp.ndarray  # (E, T) s at the start of the step
    dt: jnp.ndarray  # (E,) s per step
    outcome: jnp.ndarray  # (E, T) int32 step outcome code (envs.site: OUTCOME_NAMES)
    task: jnp.ndarray  # (E,) int32 task index (envs.site.TASKS), -1 for CrowdNav episodes
    robot_position: jnp.ndarray  # (E, T, 2) before the step
    next_robot_position: jnp.ndarray  # (E, T, 2) after the step
    robot_heading: jnp.ndarray  # (E, T) rad, before the step
    robot_velocity: jnp.ndarray  # (E, T, 2) world velocity executed during the step
    robot_speed: jnp.ndarray  # (E, T) executed linear speed v (m/s, signed)
    robot_omega: jnp.ndarray  # (E, T) executed angular speed (rad/s)
    robot_radius: jnp.ndarray  # (E,)
    goal: jnp.ndarray  # (E, T, 2) the robot's goal at the step (moves during accompany)
    worker_position: jnp.ndarray  # (E, T, N, 2) before the step
    worker_velocity: jnp.ndarray  # (E, T, N, 2) velocity during the step
    worker_radius: jnp.ndarray  # (E, T, N) current radius (swells while lifting)
    worker_heading: jnp.ndarray  # (E, T, N) rad, facing direction (walking direction, else last one)
    worker_goal: jnp.ndarray  # (E, T, N, 2) where the worker is heading (its intended path)
    worker_v_pref: jnp.ndarray  # (E, T, N) the worker's preferred speed in its current phase
    worker_mask: jnp.ndarray  # (E, T, N) bool: worker exists
    brake_only: jnp.ndarray  # (E, T) bool: the DWA mask admitted only the brake (or nothing); False without DWA
    clutter_clearance: jnp.ndarray  # (E, T) m from the robot disc to the nearest clutter after the step


def num_episodes(log: StepLog) -> int:
    return int(log.active.shape[0])


def episode_length(log: StepLog) -> jnp.ndarray:
    """Active steps of each episode ``(E,)``."""
    return jnp.sum(log.active, axis=1)


def final_outcome(log: StepLog) -> jnp.ndarray:
    """Outcome code of each episode's last active step ``(E,)`` (0 for an empty episode)."""
    last = jnp.maximum(episode_length(log) - 1, 0)
    code = jnp.take_along_axis(log.outcome, last[:, None], axis=1)[:, 0]
    return jnp.where(episode_length(log) > 0, code, 0)
