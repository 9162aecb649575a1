"""Episode keys by phase, so training, validation and test scenarios never overlap.

CrowdNav seeds numpy with ``offset[phase] + case_counter`` (val 0.., test 1000.., train 2000..).
We cannot reproduce numpy's streams in JAX; instead every phase is its own PRNG stream
(``fold_in(key(seed), phase_id)``) and episode ``i`` of a phase is ``fold_in(stream, i)``. Distinct
streams never produce the same episode key, whatever the counts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PHASES = {"val": 0, "test": 1, "train": 2}


def phase_stream(seed: int, phase: str):
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; choose one of {sorted(PHASES)}")
    return jax.random.fold_in(jax.random.key(int(seed)), PHASES[phase])


def episode_keys(seed: int, phase: str, count: int, start: int = 0):
    """Keys of episodes ``start .. start + count - 1`` of ``phase``."""
    if count < 0 or start < 0:
        raise ValueError(f"count and start must be >= 0, got count={count}, start={start}")
    stream = phase_stream(seed, phase)
    return jax.vmap(lambda i: jax.random.fold_in(stream, i))(jnp.arange(start, start + count, dtype=jnp.uint32))


def layout_pool_key(seed: int, phase: str):
    """Key of ``phase``'s site layout pool: its own stream (``16 + phase id``), never an episode key."""
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; choose one of {sorted(PHASES)}")
    return jax.random.fold_in(jax.random.key(int(seed)), 16 + PHASES[phase])
