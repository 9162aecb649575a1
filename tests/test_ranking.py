"""jaxnav.ranking: the sort-free k smallest against lax.top_k, ties and infinities included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import ranking

smallest = jax.jit(ranking.smallest_k, static_argnames="k")


@pytest.mark.parametrize("n,k", [(1, 1), (13, 4), (39, 8), (70, 8), (5, 0), (6, 6)])
def test_smallest_k_is_top_k_of_the_negated_values(n, k):
    rng = np.random.default_rng(n * 100 + k)
    values = rng.integers(0, 6, (64, n)).astype(np.float32)  # many ties
    values[rng.random((64, n)) < 0.2] = np.inf  # masked entries
    values[:4] = np.inf  # rows of nothing but ties at inf
    expected = np.asarray(jax.lax.top_k(-jnp.asarray(values), k)[1])
    got = np.asarray(smallest(jnp.asarray(values), k=k))
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.int32 and got.shape == (64, k)


def test_smallest_k_rejects_a_k_beyond_the_row():
    with pytest.raises(ValueError, match="k must be in"):
        ranking.smallest_k(jnp.zeros(3), 4)
