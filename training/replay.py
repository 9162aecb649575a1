"""A fixed-capacity FIFO replay memory of ``(state, value target)`` pairs, as a pytree.

CrowdNav's ``ReplayMemory`` holds rotated joint states ``(N, F)`` with their regression targets and
overwrites the oldest entries once full. Here the memory also stores the human mask (padded worker
sets) and inserts a whole batch of transitions at once, skipping the ones flagged invalid, so it
can live inside a jitted training step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayMemory:
    state: jnp.ndarray  # (C, N, F) network inputs
    mask: jnp.ndarray  # (C, N) valid humans
    value: jnp.ndarray  # (C,) regression target
    size: jnp.ndarray  # () int32, number of filled slots (<= C)
    cursor: jnp.ndarray  # () int32, next slot to write

    @property
    def capacity(self) -> int:
        return self.value.shape[0]


def init_memory(capacity: int, num_humans: int, num_features: int) -> ReplayMemory:
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    return ReplayMemory(
        state=jnp.zeros((capacity, num_humans, num_features), jnp.float32),
        mask=jnp.zeros((capacity, num_humans), bool),
        value=jnp.zeros((capacity,), jnp.float32),
        size=jnp.int32(0),
        cursor=jnp.int32(0),
    )


def insert(memory: ReplayMemory, state, mask, value, valid) -> ReplayMemory:
    """Append the rows with ``valid`` (in order) to the FIFO; the oldest are overwritten when full.

    ``state (M, N, F)``, ``mask (M, N)``, ``value (M,)``, ``valid (M,)``. If more than ``capacity``
    valid rows arrive at once, only the last ``capacity`` of them are kept (as sequential inserts would).
    """
    capacity = memory.capacity
    valid = valid.astype(bool)
    count = jnp.sum(valid, dtype=jnp.int32)
    order = jnp.cumsum(valid, dtype=jnp.int32) - 1  # position among the valid rows
    keep = valid & (order >= count - capacity)
    slot = jnp.where(keep, (memory.cursor + order) % capacity, capacity)  # out of range -> dropped
    return memory.replace(
        state=memory.state.at[slot].set(state, mode="drop"),
        mask=memory.mask.at[slot].set(mask, mode="drop"),
        value=memory.value.at[slot].set(value, mode="drop"),
        size=jnp.minimum(memory.size + count, capacity).astype(jnp.int32),
        cursor=((memory.cursor + count) % capacity).astype(jnp.int32),
    )


def sample(memory: ReplayMemory, key, batch_size: int):
    """A uniform minibatch ``(state, mask, value)`` of the filled slots (with replacement)."""
    index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(memory.size, 1))
    return memory.state[index], memory.mask[index], memory.value[index]


def epoch_batches(memory: ReplayMemory, key, batch_size: int, num_batches: int):
    """Indices ``(num_batches, batch_size)`` of one shuffled pass over the filled slots (no replacement).

    ``num_batches`` is static (the host knows the size after collection); the tail that does not
    fill a batch is dropped, as a ``DataLoader`` over the shuffled memory would yield it separately.
    """
    scores = jax.random.uniform(key, (memory.capacity,))
    scores = jnp.where(jnp.arange(memory.capacity) < memory.size, scores, 2.0)  # empty slots last
    order = jnp.argsort(scores)
    return order[: num_batches * batch_size].reshape(num_batches, batch_size)
