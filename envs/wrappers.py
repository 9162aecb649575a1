"""Composable environment wrappers: auto-reset with a fresh scenario, and episode statistics.

Wrappers keep the gymnax signature ``step(key, state, action, params) -> (obs, state, reward,
terminated, truncated, info)`` so they stack in any order and vmap like the bare env.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


class Wrapper:
    """Forwards everything it does not override to the wrapped env."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        return self.env.step(key, state, action, params)


class AutoReset(Wrapper):
    """On ``terminated | truncated`` draw a *fresh* scenario from the step key (not a replay).

    ``info["final_observation"]`` keeps the observation the episode ended in (for bootstrapping
    truncated episodes) and ``info["done"]`` flags the reset.
    """

    def step(self, key, state, action, params):
        key_step, key_reset = jax.random.split(key)
        obs, next_state, reward, terminated, truncated, info = self.env.step(key_step, state, action, params)
        done = terminated | truncated
        reset_obs, reset_state = self.env.reset(key_reset, params)
        pick = lambda fresh, old: jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, old)  # noqa: E731
        info = dict(info, final_observation=obs, done=done)
        return pick(reset_obs, obs), pick(reset_state, next_state), reward, terminated, truncated, info


@struct.dataclass
class EpisodeStatsState:
    env_state: object
    episode_return: jnp.ndarray
    discounted_return: jnp.ndarray
    episode_length: jnp.ndarray
    discount: jnp.ndarray


class EpisodeStats(Wrapper):
    """Accumulates the return, CrowdNav's discounted return and the length of the running episode.

    On the step that ends an episode, ``info`` carries ``episode_return``, ``episode_discounted_return``
    and ``episode_length`` of that episode (valid where ``terminated | truncated``). The discount per
    step is ``gamma ** (time_step * v_pref)`` as in CrowdNav's explorer. Put it *inside* AutoReset.
    """

    def __init__(self, env, gamma: float = 0.9):
        super().__init__(env)
        self.gamma = gamma

    def reset(self, key, params):
        obs, state = self.env.reset(key, params)
        zero = jnp.float32(0.0)
        return obs, EpisodeStatsState(state, zero, zero, jnp.int32(0), jnp.float32(1.0))

    def step(self, key, state, action, params):
        obs, env_state, reward, terminated, truncated, info = self.env.step(key, state.env_state, action, params)
        episode_return = state.episode_return + reward
        discounted = state.discounted_return + state.discount * reward
        length = state.episode_length + 1
        done = terminated | truncated
        step_discount = jnp.power(self.gamma, params.time_step * params.robot_v_pref)
        info = dict(
            info,
            episode_return=episode_return,
            episode_discounted_return=discounted,
            episode_length=length,
        )
        next_state = EpisodeStatsState(
            env_state=env_state,
            episode_return=jnp.where(done, 0.0, episode_return),
            discounted_return=jnp.where(done, 0.0, discounted),
            episode_length=jnp.where(done, 0, length),
            discount=jnp.where(done, 1.0, state.discount * step_discount),
        )
        return obs, next_state, reward, terminated, truncated, info


def reset_finished(reset_batch, reset_keys, done, current, chunk: int, select_row_bytes: int = 0):
    """``current`` (a batched pytree) with the entries where ``done`` replaced by ``reset_batch(keys)``.

    ``reset_batch(keys (n, ...))`` resets ``n`` envs at once and returns a pytree shaped like
    ``current``'s rows; it is called on ``chunk`` gathered keys per ``while_loop`` trip, only as often
    as the finished envs need (zero trips on a step where none finished), instead of on the whole
    batch every step. Rows that pad the last chunk are dropped by the scatter.

    ``select_row_bytes > 0`` (opt-in): the first chunk is reset outside the loop, and leaves of at most that
    many bytes per env take it as ``where(first_chunk, fresh[slot], leaf)`` (a gather and a select, which
    XLA can fuse with the step that made the leaf and with each other, instead of one scatter kernel per
    leaf), larger ones by a scatter; later chunks go through the loop. Same values. Meant for GPUs, where
    a trace showed ~130 small scatter kernels per step. Measured on the site env it made no gain beyond
    run-to-run spread on a GPU or the CPU, so it stays opt-in.
    """
    batch = done.shape[0]
    chunk = max(1, min(int(chunk), batch))
    finished = jnp.nonzero(done, size=batch + chunk, fill_value=batch)[0]
    num_chunks = (jnp.sum(done) + chunk - 1) // chunk

    def fresh_for(ids):
        return reset_batch(reset_keys[jnp.minimum(ids, batch - 1)])

    def body(carry):
        c, tree = carry
        ids = jax.lax.dynamic_slice(finished, (c * chunk,), (chunk,))
        put = lambda a, f: a.at[ids].set(f, mode="drop")  # noqa: E731 ids == batch are dropped
        return c + 1, jax.tree.map(put, tree, fresh_for(ids))

    first_trip = 0
    if select_row_bytes > 0:
        first_ids = finished[:chunk]
        first = fresh_for(first_ids)
        slot = jnp.cumsum(done) - 1  # where each finished env sits among the finished ones
        in_first = done & (slot < chunk)
        slot = jnp.clip(slot, 0, chunk - 1)

        def take_first(leaf, fresh):
            if leaf.size // max(batch, 1) * leaf.dtype.itemsize <= select_row_bytes:
                return jnp.where(in_first.reshape((batch,) + (1,) * (leaf.ndim - 1)), fresh[slot], leaf)
            return leaf.at[first_ids].set(fresh, mode="drop")

        current = jax.tree.map(take_first, current, first)
        first_trip = 1
    _, updated = jax.lax.while_loop(lambda carry: carry[0] < num_chunks, body, (jnp.int32(first_trip), current))
    return updated


class VmapAutoReset:
    """A batch of auto-resetting envs that only resets the envs that finished.

    Same results as ``vmap(AutoReset(env).step)`` (each finished env gets ``env.reset`` of its own
    reset key), but instead of evaluating ``reset`` for every env on every step it gathers the
    finished envs and resets them ``chunk`` at a time in a ``while_loop``: on a typical step only
    a few percent of the batch finishes, so resets cost a few percent of a full-batch reset.
    """

    def __init__(self, env, chunk: int | None = None, chunk_fraction: float = 1.0 / 32.0, select_row_bytes: int = 0):
        """``chunk`` resets per loop trip; by default ``ceil(chunk_fraction * batch)``, so that a
        typical step (a few percent of the batch finishing) takes one trip at any batch size.
        ``select_row_bytes``: see :func:`reset_finished` (0: scatter every leaf)."""
        if chunk is not None and int(chunk) < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        if not 0.0 < chunk_fraction <= 1.0:
            raise ValueError(f"chunk_fraction must be in (0, 1], got {chunk_fraction}")
        self.env = env
        self.chunk = None if chunk is None else int(chunk)
        self.chunk_fraction = float(chunk_fraction)
        self.select_row_bytes = int(select_row_bytes)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, keys, params):
        return jax.vmap(self.env.reset, in_axes=(0, None))(keys, params)

    def step(self, keys, state, action, params):
        batch = keys.shape[0]
        split = jax.vmap(jax.random.split)(keys)
        step_keys, reset_keys = split[:, 0], split[:, 1]
        obs, next_state, reward, terminated, truncated, info = jax.vmap(self.env.step, in_axes=(0, 0, 0, None))(
            step_keys, state, action, params
        )
        done = terminated | truncated
        chunk = math.ceil(self.chunk_fraction * batch) if self.chunk is None else self.chunk
        with jax.named_scope("auto_reset"):
            new_obs, new_state = reset_finished(
                lambda k: jax.vmap(self.env.reset, in_axes=(0, None))(k, params),
                reset_keys,
                done,
                (obs, next_state),
                chunk,
                self.select_row_bytes,
            )
        info = dict(info, final_observation=obs, done=done)
        return new_obs, new_state, reward, terminated, truncated, info
