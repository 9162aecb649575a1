"""Batched episode collection for training and evaluation, one jitted ``lax.scan`` over time.

``E`` environments each play exactly one episode (CrowdNav's explorer semantics: an episode starts at
``reset(key)`` and ends on its first terminal or timeout step). The scan runs for the static horizon
``T`` (CrowdNav's 97 steps); once every episode has ended, the remaining steps are skipped by a
``lax.cond`` and record zeros. Every step records the network input of the state *before* the action
(CrowdNav's ``last_state``), so the trajectories feed imitation returns and TD targets directly.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.crowdnav import COLLISION, REACH_GOAL, TIMEOUT
from envs.episodes import EpisodeLog
from envs.wrappers import reset_finished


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


# ---------------------------------------------------------------------- continuing environments (parallel learner)


@struct.dataclass
class EnvCarry:
    """The parallel learner's environments between iterations: each plays its own episode, across iterations."""

    state: Any  # (E, ...) env states, mid-episode
    episode: jnp.ndarray  # (E,) int32: the train-episode index each env plays (its reset key and epsilon)
    next_episode: jnp.ndarray  # () int32: the next unused train-episode index


class Segment(NamedTuple):
    """``K`` steps of ``E`` continuing envs, time-major ``(K, E, ...)``; an env that finishes resets at once."""

    state: jnp.ndarray  # (K, E, N, F) network input before the step
    mask: jnp.ndarray  # (K, E, N)
    reward: jnp.ndarray  # (K, E)
    terminated: jnp.ndarray  # (K, E) the step ended its episode in a terminal state (no bootstrap)
    done: jnp.ndarray  # (K, E) the step ended its episode (terminal or timeout); the next step is a new episode
    next_value: jnp.ndarray  # (K, E) the bootstrap model's value of the state the step reached (before any reset)
    outcome: jnp.ndarray  # (K, E) outcome code of the step
    time: jnp.ndarray  # (K, E) episode time after the step
    explored: jnp.ndarray  # (K, E)
    shift_kl: jnp.ndarray  # (K, E)
    agreement: jnp.ndarray  # (K, E)


def start_envs(env, env_params, reset_keys, episodes) -> EnvCarry:
    """``E`` envs, env ``i`` at the start of train episode ``episodes[i]`` (``reset_keys(episodes)`` draws it)."""
    state = jax.vmap(env.reset, (0, None))(reset_keys(episodes), env_params)[1]
    return EnvCarry(state=state, episode=episodes, next_episode=jnp.max(episodes) + 1)


def collect_segment(
    env,
    env_params,
    policy: Callable,
    featurize: Callable,
    bootstrap: Callable,
    carry: EnvCarry,
    key,
    num_steps: int,
    reset_keys: Callable,
    reset_chunk_fraction: float = 1.0 / 16.0,
) -> tuple[EnvCarry, Segment]:
    """Play ``num_steps`` steps of every env of ``carry``; an env whose episode ends starts the next unused train
    episode at once (:func:`envs.wrappers.reset_finished`: only the finished envs are reset).

    ``policy(key, state, episode) -> (action, explored, (shift_kl, agreement))`` for one env (``episode``: the
    index of the episode it plays, e.g. for its epsilon); ``featurize(state) -> (input, mask)``;
    ``bootstrap(inputs (E, N, F), masks (E, N)) -> (E,)`` values the states the step reached, before a reset
    replaces them (a timeout's last state is bootstrapped, not valued as the fresh episode);
    ``reset_keys(episodes (E,)) -> (E,)`` keys of train episodes. Step ``t`` draws its keys from
    ``fold_in(key, t)``.
    """
    count = carry.episode.shape[0]
    chunk = max(1, int(reset_chunk_fraction * count + 0.999))

    def step(carry: EnvCarry, t):
        keys = jax.random.split(jax.random.fold_in(key, t), count)
        action, explored, (shift_kl, agreement) = jax.vmap(policy)(keys, carry.state, carry.episode)
        inputs, mask = jax.vmap(featurize)(carry.state)
        _, reached, reward, terminated, truncated, info = jax.vmap(env.step, (0, 0, 0, None))(
            keys, carry.state, action, env_params
        )
        done = terminated | truncated
        next_value = bootstrap(*jax.vmap(featurize)(reached))
        episode = jnp.where(done, carry.next_episode + jnp.cumsum(done, dtype=jnp.int32) - 1, carry.episode)
        reset = lambda k: jax.vmap(env.reset, (0, None))(k, env_params)[1]  # noqa: E731
        state = reset_finished(reset, reset_keys(episode), done, reached, chunk)
        record = Segment(
            state=inputs,
            mask=mask,
            reward=reward,
            terminated=terminated,
            done=done,
            next_value=next_value,
            outcome=info["outcome"],
            time=info["time"],
            explored=explored,
            shift_kl=shift_kl,
            agreement=agreement,
        )
        next_carry = EnvCarry(
            state=state, episode=episode, next_episode=carry.next_episode + jnp.sum(done, dtype=jnp.int32)
        )
        return next_carry, record

    return jax.lax.scan(step, carry, jnp.arange(num_steps, dtype=jnp.int32))


def lambda_returns(reward, terminated, done, next_value, gamma_bar, td_lambda):
    """TD(lambda) targets of a segment, ``(K, E)``, computed backwards:
    ``G_t = r_t + gamma_bar * B_t`` with ``B_t = 0`` after a terminal step, ``V(s'_t)`` after a timeout or on the
    segment's last step, else ``(1 - lambda) V(s'_t) + lambda G_{t+1}``. ``lambda = 0`` is CrowdNav's one-step
    target ``r + gamma_bar V(s')``; ``lambda = 1`` the Monte-Carlo return, bootstrapped where the episode is cut."""

    def back(future, step):
        r, term, finished, value = step
        blend = jnp.where(finished, value, (1.0 - td_lambda) * value + td_lambda * future)
        target = r + gamma_bar * jnp.where(term, 0.0, blend)
        return target, target

    _, targets = jax.lax.scan(back, next_value[-1], (reward, terminated, done, next_value), reverse=True)
    return targets
