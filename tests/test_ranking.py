"""jaxnav.ranking: both forms of the k smallest against lax.top_k, ties and infinities included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import ranking

smallest = jax.jit(ranking.smallest_k, static_argnames=("k", "method"))


@pytest.mark.parametrize("method", ranking.METHODS)
@pytest.mark.parametrize("n,k", [(1, 1), (13, 4), (39, 8), (70, 8), (5, 0), (6, 6)])
def test_smallest_k_is_top_k_of_the_negated_values(n, k, method):
    rng = np.random.default_rng(n * 100 + k)
    values = rng.integers(0, 6, (64, n)).astype(np.float32)  # many ties
    values[rng.random((64, n)) < 0.2] = np.inf  # masked entries
    values[:4] = np.inf  # rows of nothing but ties at inf
    expected = np.asarray(jax.lax.top_k(-jnp.asarray(values), k)[1])
    got = np.asarray(smallest(jnp.asarray(values), k=k, method=method))
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.int32 and got.shape == (64, k)


@pytest.mark.parametrize("method", ranking.METHODS)
def test_smallest_k_orders_signed_values_and_both_zeros_like_top_k(method):
    rng = np.random.default_rng(7)
    values = np.concatenate([rng.normal(0, 3, (64, 20)), rng.integers(-2, 3, (64, 20))], axis=1).astype(np.float32)
    values[rng.random(values.shape) < 0.1] = -0.0  # ties between -0.0 and 0.0
    values[rng.random(values.shape) < 0.05] = -np.inf
    values[rng.random(values.shape) < 0.05] = np.inf
    expected = np.asarray(jax.lax.top_k(-jnp.asarray(values), 12)[1])
    np.testing.assert_array_equal(np.asarray(smallest(jnp.asarray(values), k=12, method=method)), expected)


def test_smallest_k_rejects_a_k_beyond_the_row_and_an_unknown_method():
    with pytest.raises(ValueError, match="k must be in"):
        ranking.smallest_k(jnp.zeros(3), 4)
    with pytest.raises(ValueError, match="method must be one of"):
        ranking.smallest_k(jnp.zeros(3), 2, method="sort")


def test_the_default_form_is_counts_on_the_cpu_and_the_environment_overrides_it(monkeypatch):
    monkeypatch.delenv("JAXNAV_RANKING", raising=False)
    assert ranking.default_method() == ("counts" if jax.default_backend() == "cpu" else "top_k")
    monkeypatch.setenv("JAXNAV_RANKING", "")
    assert ranking.default_method() == ("counts" if jax.default_backend() == "cpu" else "top_k")
    monkeypatch.setenv("JAXNAV_RANKING", "top_k")
    assert ranking.default_method() == "top_k"
    monkeypatch.setenv("JAXNAV_RANKING", "argsort")
    with pytest.raises(ValueError, match="JAXNAV_RANKING must be one of"):
        ranking.default_method()
