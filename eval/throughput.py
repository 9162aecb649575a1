"""Environment-stepping throughput: steps per second against batch size, under one jit.

Each measurement rolls ``num_steps`` steps of ``batch`` auto-resetting CrowdNav envs (5 ORCA
humans, random holonomic robot actions) inside ``lax.scan``; compile time is measured apart and
the timed call is repeated ``repeats`` times after a warm-up, the best time reported.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from envs.crowdnav import CrowdNavEnv
from envs.policies import random_holonomic_action
from envs.wrappers import VmapAutoReset


def make_rollout(env, params, batch: int, num_steps: int):
    batched = VmapAutoReset(env)

    def rollout(key):
        key_reset, key_run = jax.random.split(key)
        obs, state = batched.reset(jax.random.split(key_reset, batch), params)

        def step(carry, step_key):
            obs, state = carry
            action_key, env_key = jax.random.split(step_key)
            actions = jax.vmap(random_holonomic_action, in_axes=(0, 0, None))(
                jax.random.split(action_key, batch), obs, params
            )
            obs, state, reward, terminated, truncated, _ = batched.step(
                jax.random.split(env_key, batch), state, actions, params
            )
            return (obs, state), (jnp.sum(terminated | truncated), jnp.sum(reward))

        _, (episodes, rewards) = jax.lax.scan(step, (obs, state), jax.random.split(key_run, num_steps))
        return jnp.sum(episodes), jnp.sum(rewards)

    return jax.jit(rollout)


def bench_env(batch_sizes, num_steps: int = 100, repeats: int = 3, num_humans: int = 5, progress=None):
    """Rows of ``{batch, steps_per_second, compile_s, run_s, episodes}`` for each batch size."""
    env = CrowdNavEnv(max_humans=num_humans)
    params = env.make_params(num_humans=num_humans)
    rows = []
    for batch in batch_sizes:
        rollout = make_rollout(env, params, int(batch), num_steps)
        key = jax.random.key(0)
        start = time.perf_counter()
        jax.block_until_ready(rollout(key))
        compile_s = time.perf_counter() - start
        best = float("inf")
        for r in range(repeats):
            start = time.perf_counter()
            episodes, _ = jax.block_until_ready(rollout(jax.random.key(r + 1)))
            best = min(best, time.perf_counter() - start)
        rows.append(
            {
                "batch": int(batch),
                "steps": int(num_steps),
                "steps_per_second": batch * num_steps / best,
                "compile_s": compile_s,
                "run_s": best,
                "episodes_finished": int(episodes),
            }
        )
        if progress is not None:
            progress(rows[-1])
    return rows
