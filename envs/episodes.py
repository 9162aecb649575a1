"""Batched episode rollouts and CrowdNav's explorer statistics, all inside one jitted program.

``run_episodes`` rolls ``len(keys)`` independent episodes for a fixed number of steps with
``lax.scan`` over time and ``vmap`` over episodes; an episode that has ended is frozen (its later
steps are masked out), so every episode is exactly CrowdNav's: it starts from ``reset(key)`` and
ends on the first terminal or timeout step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.crowdnav import COLLISION, DANGER, REACH_GOAL, TIMEOUT, max_steps


class EpisodeLog(NamedTuple):
    """Per-episode arrays (leading axis: episodes) and per-step arrays (episodes x steps)."""

    outcome: jnp.ndarray  # (E,) final outcome code
    time: jnp.ndarray  # (E,) global_time when the episode ended
    discounted_return: jnp.ndarray  # (E,) sum_t gamma^(t * dt * v_pref) r_t
    step_outcome: jnp.ndarray  # (E, T) per-step outcome code
    step_dmin: jnp.ndarray  # (E, T) closest robot-human gap during the step
    active: jnp.ndarray  # (E, T) step belongs to the episode
    robot_position: jnp.ndarray  # (E, T, 2) robot position before each step


def run_episodes(env, policy: Callable, params, keys, num_steps: int | None = None, gamma: float = 0.9):
    """Roll one episode per key. ``policy(key, obs, params) -> action``."""
    num_steps = max_steps(params) if num_steps is None else int(num_steps)

    def episode(key):
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset(key_reset, params)

        def step(carry, step_key):
            obs, state, done, discount, ret = carry
            action = policy(step_key, obs, params)
            next_obs, next_state, reward, terminated, truncated, info = env.step(step_key, state, action, params)
            active = ~done
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)  # noqa: E731
            ret = ret + jnp.where(active, discount * reward, 0.0)
            discount = discount * jnp.power(gamma, params.time_step * params.robot_v_pref)
            record = (info["outcome"], info["dmin"], active, state.robot.position, next_state.time)
            now_done = done | terminated | truncated
            return (keep(next_obs, obs), keep(next_state, state), now_done, discount, ret), record

        init = (obs, state, jnp.bool_(False), jnp.float32(1.0), jnp.float32(0.0))
        (_, final_state, _, _, ret), (codes, dmin, active, positions, times) = jax.lax.scan(
            step, init, jax.random.split(key_run, num_steps)
        )
        last = jnp.maximum(jnp.sum(active) - 1, 0)
        return EpisodeLog(
            outcome=codes[last],
            time=times[last],
            discounted_return=ret,
            step_outcome=codes,
            step_dmin=dmin,
            active=active,
            robot_position=positions,
        )

    return jax.vmap(episode)(keys)


def crowdnav_summary(log: EpisodeLog, params) -> dict:
    """CrowdNav explorer statistics (``run_k_episodes``), with the post-2021 danger normalisation.

    ``nav_time`` is over successful episodes (``time_limit`` if none). The danger frequency is the
    number of danger steps over ``sum(episode time) / dt`` where timeouts count as ``time_limit``.
    Episodes that never ended within the rolled steps count as timeouts.
    """
    outcome = np.asarray(log.outcome)
    time = np.asarray(log.time, np.float64)
    active = np.asarray(log.active)
    count = len(outcome)
    success = outcome == REACH_GOAL
    collision = outcome == COLLISION
    timeout = ~(success | collision)
    time_limit = float(np.asarray(params.time_limit))
    dt = float(np.asarray(params.time_step))
    danger = (np.asarray(log.step_outcome) == DANGER) & active
    num_step = np.sum(np.where(timeout, time_limit, time)) / dt
    danger_dmin = np.asarray(log.step_dmin)[danger]
    return {
        "episodes": int(count),
        "success_rate": float(success.mean()),
        "collision_rate": float(collision.mean()),
        "timeout_rate": float(timeout.mean()),
        "nav_time": float(time[success].mean()) if success.any() else time_limit,
        "total_reward": float(np.asarray(log.discounted_return).mean()),
        "danger_frequency": float(danger.sum() / num_step) if num_step > 0 else 0.0,
        "mean_min_distance_in_danger": float(danger_dmin.mean()) if danger_dmin.size else float("nan"),
        "timeouts_by_time_limit": int(np.sum(outcome == TIMEOUT)),
    }


def site_summary(log: EpisodeLog, params) -> dict:
    """:func:`crowdnav_summary` with the site's terminal outcomes apart: ``collision_rate`` is worker
    collisions, ``clutter_collision_rate`` and ``task_failure_rate`` (failed accompany) are separate,
    and ``timeout_rate`` is what remains (timeouts and episodes still running at the horizon)."""
    from envs.site import ACCOMPANY_FAILED, CLUTTER_COLLISION

    summary = crowdnav_summary(log, params)
    outcome = np.asarray(log.outcome)
    clutter = float(np.mean(outcome == CLUTTER_COLLISION)) if len(outcome) else 0.0
    failed = float(np.mean(outcome == ACCOMPANY_FAILED)) if len(outcome) else 0.0
    summary["clutter_collision_rate"] = clutter
    summary["task_failure_rate"] = failed
    summary["timeout_rate"] = max(summary["timeout_rate"] - clutter - failed, 0.0)
    return summary
