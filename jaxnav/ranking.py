"""The ``k`` smallest entries of small rows, in the form that is fast on the backend.

This codebase ranks short rows per environment (the primitives nearest the workers, the clutter
entities nearest the robot, ORCA's neighbours and obstacle edges, 13-90 entries). Three exact forms:

* ``"top_k"``: ``lax.top_k(-values, k)``. On a GPU it is the fast one: the site env runs markedly faster with
  it than with rank counts, for both crowd models (``jaxnav bench env --scenario site``).
* ``"counts"``: count, for every entry, how many entries come before it (``n^2`` comparisons that fuse into
  elementwise work). On the CPU, where XLA runs ``top_k`` as a sort per row, this is the faster one for the
  site's rollout.
* ``"extract"``: ``k`` passes of an argmin, each taking the smallest entry not yet taken (``k`` reductions over
  ``n``, no sort and no ``n^2`` work); the candidate for a GPU, where ``top_k`` runs as a sort of each row.

:func:`smallest_k` picks ``"counts"`` on the CPU and ``"top_k"`` elsewhere (decided at trace time);
``JAXNAV_RANKING=top_k|counts|extract`` forces one. All give the same indices.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp

from jaxnav.types import Array

METHODS = ("top_k", "counts", "extract")


def default_method() -> str:
    """``JAXNAV_RANKING`` if set and not empty (read at trace time), else ``"counts"`` on the CPU and
    ``"top_k"`` elsewhere."""
    forced = os.environ.get("JAXNAV_RANKING")
    if forced:
        if forced not in METHODS:
            raise ValueError(f"JAXNAV_RANKING must be one of {METHODS}, got {forced!r}")
        return forced
    return "counts" if jax.default_backend() == "cpu" else "top_k"


def smallest_k(values: Array, k: int, method: str | None = None) -> Array:
    """Indices ``(..., k)`` of the ``k`` smallest of ``values`` ``(..., n)`` along the last axis, smallest first,
    ties to the lower index: ``lax.top_k(-values, k)[1]`` exactly (``values`` without NaN; ``k <= n`` static).
    ``method``: one of :data:`METHODS` (module docstring); ``None``: :func:`default_method`."""
    n = values.shape[-1]
    k = int(k)
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, {n}], got {k}")
    method = default_method() if method is None else method
    if method == "top_k":
        return jax.lax.top_k(-values, k)[1].astype(jnp.int32)
    if method == "extract":
        return _by_extraction(values, k)
    if method != "counts":
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    index = jnp.arange(n)
    other, this = values[..., None, :], values[..., :, None]
    before = (other < this) | ((other == this) & (index[None, :] < index[:, None]))  # (..., n this, n other)
    rank = jnp.sum(before, axis=-1, dtype=jnp.int32)  # a permutation of 0 .. n-1
    at_rank = rank[..., None, :] == jnp.arange(k, dtype=jnp.int32)[:, None]  # (..., k, n)
    return jnp.sum(jnp.where(at_rank, index, 0), axis=-1, dtype=jnp.int32)


_TAKEN = jnp.iinfo(jnp.int32).max  # above every finite or infinite value's key


def _by_extraction(values: Array, k: int) -> Array:
    """``k`` argmin passes over int32 keys that order like the floats (``-0.0`` as ``0.0``): argmin's first
    occurrence gives the ties to the lower index, and a taken entry's key becomes :data:`_TAKEN`."""
    values = jnp.where(values == 0, 0.0, values).astype(jnp.float32)
    bits = jax.lax.bitcast_convert_type(values, jnp.int32)
    key = jnp.where(bits < 0, bits ^ 0x7FFFFFFF, bits)  # negative floats: larger magnitude, smaller key
    index = jnp.arange(values.shape[-1], dtype=jnp.int32)
    picks = []
    for _ in range(k):
        pick = jnp.argmin(key, axis=-1).astype(jnp.int32)
        key = jnp.where(index == pick[..., None], _TAKEN, key)
        picks.append(pick)
    return jnp.stack(picks, axis=-1) if picks else jnp.zeros(values.shape[:-1] + (0,), jnp.int32)
