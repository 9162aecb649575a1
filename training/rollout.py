"""Batched episode collection for training and evaluation, one jitted ``lax.scan`` over time.

``E`` environments each play exactly one episode (CrowdNav's explorer semantics: an episode starts at
``reset(key)`` and ends on its first terminal or timeout step). The scan runs for the static horizon
``T`` (CrowdNav's 97 steps); once every episode has ended, the remaining steps are skipped by a
``lax.cond`` and record zeros. Every step records the network input of the state *before* the action
(CrowdNav's ``last_state``), so the trajectories feed imitation returns and TD targets directly.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.crowdnav import COLLISION, REACH_GOAL, TIMEOUT
from envs.episodes import EpisodeLog


class Trajectory(NamedTuple):
    """Per-step records, time-major ``(T, E, ...)``."""

    state: jnp.ndarray  # (T, E, N, F) network input before the step
    mask: jnp.ndarray  # (T, E, N) valid humans
    reward: jnp.ndarray  # (T, E) 0 after the episode ended
    active: jnp.ndarray  # (T, E) step belongs to the episode
    outcome: jnp.ndarray  # (T, E) outcome code of the step
    dmin: jnp.ndarray  # (T, E)
    time: jnp.ndarray  # (T, E) global time after the step
    robot_position: jnp.ndarray  # (T, E, 2) before the step
    explored: jnp.ndarray  # (T, E) epsilon-greedy took a random action
    shift_kl: jnp.ndarray  # (T, E) KL(P_reference || P_policy) at the state (0 without a reference)
    agreement: jnp.ndarray  # (T, E) the reference model's greedy pick equals the policy's


def collect(
    env, env_params, policy: Callable, featurize: Callable, keys, num_steps: int, policy_args=None
) -> Trajectory:
    """Play one episode per key.

    ``policy(key, state, args) -> (action, explored, (shift_kl, agreement))`` for one environment;
    ``args`` is that environment's row of ``policy_args`` (e.g. its epsilon); the last pair is the
    policy-shift record of :mod:`training.shift` (``(0, True)`` without a reference model).
    ``featurize(state) -> (input, mask)``.
    """
    count = keys.shape[0]
    policy_args = jnp.zeros((count,)) if policy_args is None else policy_args
    split = jax.vmap(jax.random.split)(keys)
    reset_keys, run_keys = split[:, 0], split[:, 1]
    _, state0 = jax.vmap(env.reset, (0, None))(reset_keys, env_params)

    def live(carry, t):
        state, done = carry
        step_keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(run_keys)
        action, explored, (shift_kl, agreement) = jax.vmap(policy)(step_keys, state, policy_args)
        inputs, mask = jax.vmap(featurize)(state)
        _, next_state, reward, terminated, truncated, info = jax.vmap(env.step, (0, 0, 0, None))(
            step_keys, state, action, env_params
        )
        active = ~done
        keep = lambda new, old: jnp.where(active.reshape(active.shape + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
        next_state = jax.tree.map(keep, next_state, state)
        record = Trajectory(
            state=inputs,
            mask=mask,
            reward=jnp.where(active, reward, 0.0),
            active=active,
            outcome=jnp.where(active, info["outcome"], 0),
            dmin=info["dmin"],
            time=info["time"],
            robot_position=state.robot.position,
            explored=explored & active,
            shift_kl=jnp.where(active, shift_kl, 0.0),
            agreement=agreement & active,
        )
        return (next_state, done | terminated | truncated), record

    carry0 = (state0, jnp.zeros((count,), bool))
    template = jax.eval_shape(live, carry0, jnp.int32(0))[1]

    def body(carry, t):
        def idle(carry, t):
            return carry, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)

        return jax.lax.cond(jnp.all(carry[1]), idle, live, carry, t)

    _, trajectory = jax.lax.scan(body, carry0, jnp.arange(num_steps, dtype=jnp.int32))
    return trajectory


def episode_end(trajectory: Trajectory):
    """Index ``(E,)`` of each episode's last step and its outcome code."""
    length = jnp.sum(trajectory.active, axis=0)
    last = jnp.maximum(length - 1, 0)
    outcome = jnp.take_along_axis(trajectory.outcome, last[None], axis=0)[0]
    return last, outcome


def stored_episodes(trajectory: Trajectory):
    """Episodes whose transitions are stored: CrowdNav keeps those ending in success or collision and
    discards timeouts; the site's other terminal outcomes (clutter collision, failed accompany) are
    kept too. An episode still running at the horizon is discarded like a timeout."""
    _, outcome = episode_end(trajectory)
    return (outcome == REACH_GOAL) | (outcome == COLLISION) | (outcome > TIMEOUT)  # site codes 5, 6 are terminal


def discounted_returns(reward, active, gamma_bar):
    """Imitation targets ``G_t = sum_{k >= t} gamma_bar^(k - t) r_k`` within each episode, ``(T, E)``."""

    def back(future, step):
        r, a = step
        value = jnp.where(a, r + gamma_bar * future, 0.0)
        return value, value

    _, returns = jax.lax.scan(back, jnp.zeros(reward.shape[1:]), (reward, active), reverse=True)
    return returns


def td_targets(reward, active, next_value, gamma_bar):
    """CrowdNav's frozen TD targets: ``r_t + gamma_bar V(s_{t+1})``, and ``r_t`` on an episode's last step.

    ``next_value[t]`` is the target network's value of the state recorded at step ``t + 1``.
    """
    has_next = jnp.concatenate([active[1:], jnp.zeros_like(active[:1])], axis=0)
    return jnp.where(has_next, reward + gamma_bar * next_value, reward)


def episode_log(trajectory: Trajectory, gamma_bar) -> EpisodeLog:
    """The trajectory as an :class:`~envs.episodes.EpisodeLog` (episode-major), for the summaries."""
    last, outcome = episode_end(trajectory)
    time = jnp.take_along_axis(trajectory.time, last[None], axis=0)[0]
    steps = jnp.arange(trajectory.reward.shape[0])[:, None]
    discounted = jnp.sum(trajectory.reward * jnp.power(gamma_bar, steps), axis=0)
    swap = lambda a: jnp.swapaxes(a, 0, 1)  # noqa: E731
    return EpisodeLog(
        outcome=outcome,
        time=time,
        discounted_return=discounted,
        step_outcome=swap(trajectory.outcome),
        step_dmin=swap(trajectory.dmin),
        active=swap(trajectory.active),
        robot_position=swap(trajectory.robot_position),
    )
