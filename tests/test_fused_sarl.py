"""The fused SARL kernel (jaxnav.fused_sarl) computes the Flax SARL's values, here in Pallas' interpreter.

Float32 operands make the kernel's arithmetic comparable to the Flax network's to float32 rounding;
bfloat16 ones to bf16 rounding. The kernel is run through the interpreter (CPU), so the same kernel body
that Triton compiles on a GPU is checked, not a re-implementation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.crowdnav import CrowdNavEnv
from jaxnav import fused_sarl, value_networks
from jaxnav.planner import Planner, PlannerParams
from tests.sarl_helpers import WORKERS, random_sets, relative_error



@pytest.fixture(scope="module")
def sarl():
    network = value_networks.make_value_network("sarl")
    params = value_networks.init_params(network, jax.random.key(0), WORKERS)
    return network, params


def test_chunks_are_powers_of_two_that_cover_the_width():
    assert fused_sarl.chunk_sizes(150, "pow2") == (256,)
    assert fused_sarl.chunk_sizes(150, "binary") == (128, 32)
    assert fused_sarl.chunk_sizes(100, "binary") == (64, 32, 16)
    assert fused_sarl.chunk_sizes(5, "pow2") == (16,)
    for width in range(1, 300):
        for split in fused_sarl.SPLITS:
            chunks = fused_sarl.chunk_sizes(width, split)
            assert sum(chunks) >= width and all(c >= 16 and c & (c - 1) == 0 for c in chunks)


@pytest.mark.parametrize("split,order,cache,block", [("pow2", "worker", False, 32), ("binary", "recompute", True, 16),
                                                     ("pow2", "layer", True, 64), ("binary", "two_pass", False, 16),
                                                     ("pow2", "mlp1_kernel", False, 32)])
def test_kernel_equals_the_flax_network_in_float32(sarl, split, order, cache, block):
    network, params = sarl
    state, mask = random_sets(jax.random.key(1), 70)  # not a multiple of the block: padded sets are dropped
    config = fused_sarl.KernelConfig(block_sets=block, split=split, order=order, cache_weights=cache)
    fused = fused_sarl.sarl_values(params, state, mask, jnp.float32, config)
    expected = network.apply(params, state, mask)
    assert fused.shape == expected.shape == (70,)
    np.testing.assert_allclose(fused, expected, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(fused_sarl.reference_values(params, state, mask, jnp.float32, split, order),
                               expected, rtol=2e-5, atol=2e-5)


def test_bfloat16_kernel_is_within_bf16_rounding_of_float32(sarl):
    network, params = sarl
    state, mask = random_sets(jax.random.key(2), 64)
    fused = fused_sarl.sarl_values(params, state, mask, jnp.bfloat16, fused_sarl.KernelConfig(block_sets=64))
    error = relative_error(fused, network.apply(params, state, mask))
    assert 1e-4 < error < 1e-2  # bf16 products (not float32 ones), but no worse than bf16 rounding


def test_padded_workers_never_change_the_value(sarl):
    _, params = sarl
    state, mask = random_sets(jax.random.key(3), 32)
    # padded rows carry the self state (features 0..5, the convention both networks read) and NaN elsewhere
    human = jnp.arange(13) >= 6
    poisoned = jnp.where(mask[..., None] | ~human, state, jnp.nan)
    config = fused_sarl.KernelConfig(block_sets=32)
    clean = fused_sarl.sarl_values(params, state, mask, jnp.float32, config)
    np.testing.assert_array_equal(fused_sarl.sarl_values(params, poisoned, mask, jnp.float32, config), clean)
    # the same sets padded with three more invalid workers
    wide_state = jnp.concatenate([state, jnp.full((32, 3, 13), 7.0)], axis=1)
    wide_mask = jnp.concatenate([mask, jnp.zeros((32, 3), bool)], axis=1)
    np.testing.assert_allclose(fused_sarl.sarl_values(params, wide_state, wide_mask, jnp.float32, config), clean,
                               rtol=1e-6, atol=1e-6)


def test_vmap_folds_into_one_launch_and_batched_params_fall_back(sarl):
    network, params = sarl
    state, mask = random_sets(jax.random.key(4), 48)
    state, mask = state.reshape(2, 3, 8, WORKERS, 13), mask.reshape(2, 3, 8, WORKERS)
    config = fused_sarl.KernelConfig(block_sets=64)
    fn = lambda p, s, m: fused_sarl.sarl_values(p, s, m, jnp.float32, config)  # noqa: E731
    nested = jax.jit(jax.vmap(jax.vmap(fn, (None, 0, 0)), (None, 0, 0)))(params, state, mask)
    expected = network.apply(params, state, mask)
    np.testing.assert_allclose(nested, expected, rtol=2e-5, atol=2e-5)
    jaxpr = str(jax.make_jaxpr(jax.vmap(jax.vmap(fn, (None, 0, 0)), (None, 0, 0)))(params, state, mask))
    assert jaxpr.count("pallas_call") == 1 and "grid=(1,)" in jaxpr.replace(" ", "")
    # two parameter sets (a vmapped sweep): per-run XLA networks
    other = value_networks.init_params(network, jax.random.key(5), WORKERS)
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, other)
    per_run = jax.vmap(fn, (0, 0, 0))(stacked, state[:, 0], mask[:, 0])
    np.testing.assert_allclose(per_run[0], network.apply(params, state[0, 0], mask[0, 0]), rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(per_run[1], network.apply(other, state[1, 0], mask[1, 0]), rtol=2e-5, atol=2e-5)


def test_planner_with_the_fused_kernel_makes_the_same_decisions(sarl):
    network, params = sarl
    env = CrowdNavEnv(max_humans=WORKERS)
    env_params = env.make_params()
    xla = Planner(network=network)
    fused = Planner(network=network, value_kernel="fused", kernel_config=fused_sarl.KernelConfig(block_sets=128))

    def decide(planner, key):
        _, state = env.reset(key, env_params)
        return planner.act(params, PlannerParams(), env, state, env_params)

    keys = jax.random.split(jax.random.key(6), 4)
    a = jax.jit(jax.vmap(lambda k: decide(xla, k)))(keys)
    b = jax.jit(jax.vmap(lambda k: decide(fused, k)))(keys)
    np.testing.assert_allclose(b.scores, a.scores, rtol=2e-5, atol=2e-5)
    np.testing.assert_array_equal(b.index, a.index)


def test_fused_kernel_refuses_what_it_does_not_compute(sarl):
    _, params = sarl
    with pytest.raises(ValueError, match="fused"):
        Planner(network=value_networks.make_value_network("cadrl"), value_kernel="fused")
    with pytest.raises(ValueError, match="fused"):
        Planner(network=value_networks.make_value_network("lm_sarl"), value_kernel="fused")
    with pytest.raises(ValueError, match="value_kernel"):
        Planner(network=value_networks.make_value_network("sarl"), value_kernel="cuda")
    with pytest.raises(ValueError, match="block_sets"):
        fused_sarl.KernelConfig(block_sets=48)
    with pytest.raises(ValueError, match="row_block"):
        fused_sarl.KernelConfig(order="two_pass", row_block=100)
    with pytest.raises(ValueError, match="order"):
        fused_sarl.KernelConfig(order="diagonal")
    with pytest.raises(ValueError, match="split"):
        fused_sarl.KernelConfig(split="halves")
    with pytest.raises(ValueError, match="missing"):
        fused_sarl.pack_params({"params": {"mlp1": {}}})
    with pytest.raises(ValueError, match="state of shape"):
        fused_sarl.sarl_values(params, jnp.zeros((4, 5, 12)), jnp.ones((4, 5), bool))
