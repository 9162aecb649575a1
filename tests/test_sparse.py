"""``sparse.where_needed``: the dense ``where`` semantics at every vmap depth, computing only where needed."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import sparse


def costly(x, scale):
    """A stand-in fallback: its result depends on both operands and on the output dtype cast."""
    return {"value": jnp.sin(x) * scale, "count": jnp.int32(1)}


def dense(needed, x, scale, default):
    out = costly(x, scale)
    return jax.tree.map(lambda a, b: jnp.where(needed, a, b), out, default)


def sparse_call(needed, x, scale, default):
    return sparse.where_needed(costly, needed, (x, scale), default)


def _inputs(shape, seed=0):
    rng = np.random.default_rng(seed)
    needed = jnp.asarray(rng.random(shape) < 0.2)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    default = {"value": jnp.asarray(rng.normal(size=shape), jnp.float32), "count": jnp.zeros(shape, jnp.int32)}
    return needed, x, default


def test_unbatched_is_a_cond():
    default = {"value": jnp.float32(7.0), "count": jnp.int32(0)}
    taken = jax.jit(sparse_call)(True, jnp.float32(0.5), jnp.float32(2.0), default)
    skipped = jax.jit(sparse_call)(False, jnp.float32(0.5), jnp.float32(2.0), default)
    assert float(taken["value"]) == pytest.approx(2.0 * np.sin(0.5), rel=1e-6) and int(taken["count"]) == 1
    assert float(skipped["value"]) == 7.0 and int(skipped["count"]) == 0


@pytest.mark.parametrize("shape", [(37,), (5, 13), (3, 4, 6)])
def test_nested_vmap_matches_dense_where(shape):
    needed, x, default = _inputs(shape)
    scale = jnp.float32(1.5)  # unbatched at every level
    f_dense, f_sparse = dense, sparse_call
    for _ in shape:
        f_dense = jax.vmap(f_dense, in_axes=(0, 0, None, 0))
        f_sparse = jax.vmap(f_sparse, in_axes=(0, 0, None, 0))
    want = jax.jit(f_dense)(needed, x, scale, default)
    got = jax.jit(f_sparse)(needed, x, scale, default)
    np.testing.assert_array_equal(np.asarray(got["count"]), np.asarray(want["count"]))
    np.testing.assert_allclose(np.asarray(got["value"]), np.asarray(want["value"]), rtol=1e-6)


@pytest.mark.parametrize("scale_axes", [(0, None), (None, 0), (0, None, None), (None, 0, None), (None, None, 0)])
def test_an_operand_shared_by_the_inner_lanes_is_read_by_lane_group(scale_axes):
    """A per-env operand shared by that env's workers (batched at one level only) reaches the right lanes."""
    shape = (4, 3, 5)[: len(scale_axes)]
    needed, x, default = _inputs(shape, seed=len(scale_axes))
    batched_dim = scale_axes.index(0)
    scale = jnp.arange(1.0, shape[batched_dim] + 1.0, dtype=jnp.float32)
    f_dense, f_sparse = dense, sparse_call
    for axis in reversed(scale_axes):
        f_dense = jax.vmap(f_dense, in_axes=(0, 0, axis, 0))
        f_sparse = jax.vmap(f_sparse, in_axes=(0, 0, axis, 0))
    want = jax.jit(f_dense)(needed, x, scale, default)
    got = jax.jit(f_sparse)(needed, x, scale, default)
    np.testing.assert_allclose(np.asarray(got["value"]), np.asarray(want["value"]), rtol=1e-6)
    assert not np.allclose(np.asarray(got["value"]), np.asarray(dense(needed, x, 1.0, default)["value"]))


def test_all_and_none_needed_and_non_leading_axes():
    _, x, default = _inputs((8, 5))
    for needed in (jnp.ones((8, 5), bool), jnp.zeros((8, 5), bool)):
        f = jax.vmap(jax.vmap(sparse_call, in_axes=(0, 0, None, 0)), in_axes=(1, 1, None, 1), out_axes=1)
        got = jax.jit(f)(needed, x, jnp.float32(1.0), default)
        want = dense(needed, x, 1.0, default)
        np.testing.assert_allclose(np.asarray(got["value"]), np.asarray(want["value"]), rtol=1e-6)


def test_inside_scan_under_vmap():
    needed, x, default = _inputs((6, 4), seed=3)

    def per_lane(needed_row, x_row, default_row):
        def body(carry, inputs):
            n, v, d = inputs
            return carry, sparse_call(n, v, jnp.float32(0.5), d)

        return jax.lax.scan(body, 0, (needed_row, x_row, default_row))[1]

    got = jax.jit(jax.vmap(per_lane))(needed, x, default)
    want = dense(needed, x, 0.5, default)
    np.testing.assert_allclose(np.asarray(got["value"]), np.asarray(want["value"]), rtol=1e-6)


def test_rejects_bad_chunk_fraction():
    with pytest.raises(ValueError, match="chunk_fraction"):
        sparse.where_needed(costly, True, (1.0, 1.0), {"value": 0.0, "count": 0}, chunk_fraction=0.0)
