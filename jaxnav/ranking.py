"""Ranking small rows without a sort.

XLA runs ``lax.top_k`` and ``argsort`` as a sort per row; for the rows of a few dozen entries this
codebase ranks per environment (the primitives nearest the workers, the clutter entities nearest the
robot) that is a slow kernel of its own on the GPU. Counting, for every entry, how many entries come
before it is ``n^2`` comparisons, which fuse with their neighbours into plain elementwise work.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxnav.types import Array


def smallest_k(values: Array, k: int) -> Array:
    """Indices ``(..., k)`` of the ``k`` smallest of ``values`` ``(..., n)`` along the last axis, smallest first,
    ties to the lower index: ``lax.top_k(-values, k)[1]`` exactly (``values`` without NaN; ``k <= n`` static)."""
    n = values.shape[-1]
    k = int(k)
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, {n}], got {k}")
    index = jnp.arange(n)
    other, this = values[..., None, :], values[..., :, None]
    before = (other < this) | ((other == this) & (index[None, :] < index[:, None]))  # (..., n this, n other)
    rank = jnp.sum(before, axis=-1, dtype=jnp.int32)  # a permutation of 0 .. n-1
    at_rank = rank[..., None, :] == jnp.arange(k, dtype=jnp.int32)[:, None]  # (..., k, n)
    return jnp.sum(jnp.where(at_rank, index, 0), axis=-1, dtype=jnp.int32)
