"""Rarely needed, costly computations under ``vmap``: run them only on the lanes that need them.

``jax.vmap`` turns a ``lax.cond`` with a batched predicate into a ``select`` that evaluates both
branches on every lane. That is the wrong trade for a fallback that is expensive and rarely taken,
such as RVO2's ``linearProgram3`` (needed by ~1-2 % of agents per step, and ~L times the cost of the
``linearProgram2`` it backs up). :func:`where_needed` gives the semantics of
``fn(*operands) if needed else default`` and, under any number of nested ``vmap`` levels, gathers the
lanes that need ``fn`` (all vmapped axes flattened into one), evaluates ``fn`` on ``chunk`` of them at
a time in a ``while_loop`` and scatters the results back. Results are the same as the dense
``where``; the cost follows the number of lanes that need ``fn``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

DEFAULT_CHUNK_FRACTION = 1.0 / 32.0


def where_needed(
    fn: Callable[..., Any], needed, operands: tuple, default, chunk_fraction: float = DEFAULT_CHUNK_FRACTION
):
    """``fn(*operands)`` where ``needed`` (a scalar bool per lane), else ``default`` (same pytree as the output).

    ``fn`` is a static Python function of unbatched operands (it must not close over traced values).
    Under ``vmap`` it runs only on the needing lanes, ``ceil(chunk_fraction * lanes)`` per loop trip.
    """
    if not 0.0 < chunk_fraction <= 1.0:
        raise ValueError(f"chunk_fraction must be in (0, 1], got {chunk_fraction}")
    return _single(fn, chunk_fraction)(jnp.asarray(needed, bool), tuple(operands), default)


def _broadcast(axis_size, tree, batched):
    leaves, treedef = jax.tree.flatten(tree)
    flags = jax.tree.leaves(batched)  # custom_vmap may hand lists where the arguments were tuples
    leaves = [x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)) for x, b in zip(leaves, flags, strict=True)]
    return jax.tree.unflatten(treedef, leaves)


def _single(fn, chunk_fraction):
    """One lane: a real ``lax.cond``; when vmapped, hands the batch to :func:`_many`."""

    @custom_vmap
    def single(needed, operands, default):
        return jax.lax.cond(needed, lambda: fn(*operands), lambda: default)

    @single.def_vmap
    def _rule(axis_size, in_batched, needed, operands, default):
        needed, default = _broadcast(axis_size, (needed, default), (in_batched[0], in_batched[2]))
        leaves, treedef = jax.tree.flatten(operands)
        flags = jax.tree.leaves(in_batched[1])
        # an operand shared by every lane (unbatched) stays one row: broadcasting it would write a copy per lane
        repeats = tuple(1 if b else axis_size for b in flags)
        leaves = [x if b else x[None] for x, b in zip(leaves, flags, strict=True)]
        out = _many(fn, chunk_fraction, treedef, repeats)(needed, leaves, default)
        return out, jax.tree.map(lambda _: True, out)

    return single


def _many(fn, chunk_fraction, treedef, repeats):
    """A flat batch of lanes (leading axis). Operand leaf ``i`` has one row per ``repeats[i]`` lanes (lane ``l``
    reads row ``l // repeats[i]``); when vmapped again, the new axis is folded into the lanes."""

    @custom_vmap
    def many(needed, leaves, default):
        return _compacted(fn, chunk_fraction, needed, jax.tree.unflatten(treedef, leaves), default, repeats)

    @many.def_vmap
    def _rule(axis_size, in_batched, needed, leaves, default):
        needed, default = _broadcast(axis_size, (needed, default), (in_batched[0], in_batched[2]))
        lanes = needed.shape[1]
        fold = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731 (outer, rows, ...) -> (outer*rows, ...)
        new_leaves, new_repeats = [], []
        for x, batched, repeat in zip(leaves, in_batched[1], repeats, strict=True):
            if not batched and x.shape[0] == 1:  # one row (repeat == lanes) for every lane at both levels
                new_leaves.append(x)
                new_repeats.append(lanes * axis_size)
            else:  # rows of lane groups: fold the outer axis into them (a group keeps its size)
                new_leaves.append(fold(x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)))
                new_repeats.append(repeat)
        out = _many(fn, chunk_fraction, treedef, tuple(new_repeats))(
            fold(needed), new_leaves, jax.tree.map(fold, default)
        )
        unfold = lambda x: x.reshape((axis_size, -1) + x.shape[1:])  # noqa: E731
        out = jax.tree.map(unfold, out)
        return out, jax.tree.map(lambda _: True, out)

    return many


def _compacted(fn, chunk_fraction, needed, operands, default, repeats):
    lanes = needed.shape[0]
    if lanes == 0:
        return default
    chunk = max(1, min(lanes, math.ceil(chunk_fraction * lanes)))
    ids = jnp.nonzero(needed, size=lanes + chunk, fill_value=lanes)[0]
    trips = (jnp.sum(needed) + chunk - 1) // chunk
    leaves, treedef = jax.tree.flatten(operands)

    def body(carry):
        trip, out = carry
        picked = jax.lax.dynamic_slice(ids, (trip * chunk,), (chunk,))
        lane = jnp.minimum(picked, lanes - 1)
        lane_operands = jax.tree.unflatten(treedef, [x[lane // r] for x, r in zip(leaves, repeats, strict=True)])
        values = jax.vmap(fn)(*lane_operands)
        out = jax.tree.map(lambda o, v: o.at[picked].set(v.astype(o.dtype), mode="drop"), out, values)
        return trip + 1, out

    _, out = jax.lax.while_loop(lambda carry: carry[0] < trips, body, (jnp.int32(0), default))
    return out
