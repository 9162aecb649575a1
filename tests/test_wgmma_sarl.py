"""The wgmma value backend (jaxnav.value_backends.wgmma): its Mosaic GPU SARL kernels' values in Pallas' GPU
interpreter, and their lowering for a GPU.

The interpreter runs the same kernel body (TMA copies, wgmma on shared-memory operands, barriers) on the CPU, so
the arithmetic is checked here; the lowering for ``cuda`` (no GPU needed) checks what only a GPU compile would
otherwise find: operand swizzles that wgmma accepts and a shared-memory footprint within an H100's 227 KB.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.crowdnav import CrowdNavEnv
from jaxnav import value_networks
from jaxnav.features import joint_state
from jaxnav.planner import Planner, PlannerParams
from jaxnav.value_backends import wgmma
from tests.sarl_helpers import WORKERS, random_agents, random_sets, relative_error

PLAIN = dict(registers=False, width=128, warpgroups=1)  # one warpgroup, shared-memory operands, 128-wide
INTERPRET = wgmma.WgmmaConfig(programs=2, interpret=True, **PLAIN)
# the interpreter lives in a private module (jax 0.10); where a jax release moves it, the interpreted tests say so
needs_interpreter = pytest.mark.skipif(
    not wgmma.has_gpu_interpreter(), reason="this jax has no Pallas GPU interpreter at jax._src.pallas.mosaic_gpu"
)


@pytest.fixture(scope="module")
def sarl():
    network = value_networks.make_value_network("sarl")
    params = value_networks.init_params(network, jax.random.key(0), WORKERS)
    return network, params


@pytest.fixture(scope="module")
def values_200(sarl):
    _, params = sarl
    state, mask = random_sets(jax.random.key(1), 200)  # 4 tiles over 2 programs, the last one padded
    return state, mask, wgmma.sarl_values(params, state, mask, INTERPRET)


@needs_interpreter
@pytest.mark.slow
def test_kernel_is_within_bf16_rounding_of_the_float32_network(sarl, values_200):
    network, params = sarl
    state, mask, values = values_200
    assert values.shape == (200,) and values.dtype == jnp.float32
    reference = network.apply(params, state, mask)
    bf16 = value_networks.make_value_network("sarl", dtype=jnp.bfloat16).apply(params, state, mask)
    error = relative_error(values, reference)
    assert 1e-4 < error < 1e-2  # bf16 products, float32 accumulation: no worse than the Flax bf16 network
    assert error < 1.5 * relative_error(bf16, reference)
    # no valid worker: c = 0, the value of mlp3 on the self state alone, as in the Flax network
    np.testing.assert_allclose(values[0], reference[0], rtol=2e-2, atol=2e-3)


@needs_interpreter
@pytest.mark.slow
def test_prefetching_the_next_tile_changes_nothing(sarl, values_200):
    """``registers=True`` fetches each program's next tile into a second slot during the current one (in the
    interpreter the operands stay in shared memory, so the arithmetic is the same to the bit)."""
    _, params = sarl
    state, mask, values = values_200
    for programs in (1, 3):  # 4 tiles: 4 a program; 2, 1 and 1
        config = wgmma.WgmmaConfig(programs=programs, registers=True, width=128, warpgroups=1, interpret=True)
        np.testing.assert_array_equal(wgmma.sarl_values(params, state, mask, config), values)


@needs_interpreter
@pytest.mark.parametrize("width,keep", [(112, False), (128, True), (112, True)])
def test_narrower_padding_and_kept_embeddings_change_nothing(sarl, values_200, width, keep):
    """``width=112`` pads the 100-wide layers less; ``keep_embeddings`` stores pass 1's embeddings (rounded to bf16
    as pass 2 would round its recomputed ones) instead of recomputing them."""
    _, params = sarl
    state, mask, values = values_200
    config = wgmma.WgmmaConfig(
        programs=2, registers=False, width=width, keep_embeddings=keep, warpgroups=1, interpret=True
    )
    np.testing.assert_allclose(wgmma.sarl_values(params, state, mask, config), values, rtol=1e-5, atol=1e-6)


@needs_interpreter
@pytest.mark.slow
def test_two_warpgroups_a_program_change_nothing(sarl, values_200):
    """``warpgroups=2``: two warpgroups of a program walk alternate tiles over the one copy of the weights (4 tiles
    over 2 programs: one each; over 1: two each, so each warpgroup's second tile reuses its buffers)."""
    _, params = sarl
    state, mask, values = values_200
    for programs in (1, 2):
        config = wgmma.WgmmaConfig(programs=programs, registers=True, width=112, warpgroups=2, interpret=True)
        reference = wgmma.WgmmaConfig(programs=programs, registers=True, width=112, warpgroups=1, interpret=True)
        np.testing.assert_array_equal(
            wgmma.sarl_values(params, state, mask, config), wgmma.sarl_values(params, state, mask, reference)
        )


@needs_interpreter
def test_the_tail_kernel_agrees_with_the_xla_tail(sarl, values_200):
    """mlp2's last layer and mlp3 as a kernel (bf16 operands and biases) against the same layers as XLA products
    (float32 biases): the same bf16 rounding class, and the value's own bias added in float32 by both."""
    network, params = sarl
    state, mask, values = values_200
    xla_tail = wgmma.WgmmaConfig(programs=2, interpret=True, tail="xla", **PLAIN)
    other = wgmma.sarl_values(params, state, mask, xla_tail)
    assert relative_error(values, other) < 1e-2
    reference = network.apply(params, state, mask)
    assert relative_error(other, reference) < relative_error(values, reference) * 1.5


@needs_interpreter
@pytest.mark.slow
def test_the_planner_path_from_the_agents_equals_the_joint_state_path(sarl):
    """:func:`wgmma.agent_values` builds the kernel's input from robot and workers (worker-major, one pass);
    the values are those of :func:`wgmma.sarl_values` on ``features.joint_state`` to the bit."""
    _, params = sarl
    robot, humans = random_agents(jax.random.key(8), 70, valid=0.7)  # two tiles, the second padded
    for kinematics in ("holonomic", "unicycle"):
        by_agents = jax.vmap(lambda r, h: wgmma.agent_values(params, r, h, kinematics, INTERPRET))(robot, humans)
        by_state = wgmma.sarl_values(params, joint_state(robot, humans, kinematics), humans.mask, INTERPRET)
        np.testing.assert_array_equal(by_agents, by_state)
    with pytest.raises(ValueError, match="one state"):
        wgmma.agent_values(params, robot, humans)
    with pytest.raises(ValueError, match="kinematics"):
        wgmma.agent_values(
            params, jax.tree.map(lambda a: a[0], robot), jax.tree.map(lambda a: a[0], humans), "diff_drive"
        )


@needs_interpreter
@pytest.mark.slow
def test_padded_workers_never_change_the_value(sarl, values_200):
    _, params = sarl
    state, mask, clean = values_200
    human = jnp.arange(13) >= 6
    poisoned = jnp.where(mask[..., None] | ~human, state, jnp.nan)  # padded rows: NaN beyond the self state
    np.testing.assert_array_equal(wgmma.sarl_values(params, poisoned, mask, INTERPRET), clean)
    wide_state = jnp.concatenate([state, jnp.full((200, 2, 13), 7.0)], axis=1)  # two more invalid workers
    wide_mask = jnp.concatenate([mask, jnp.zeros((200, 2), bool)], axis=1)
    np.testing.assert_array_equal(wgmma.sarl_values(params, wide_state, wide_mask, INTERPRET), clean)


def test_it_lowers_for_an_h100_as_one_launch_under_vmap(sarl):
    """Nested vmaps fold into the kernel's set axis (one launch of the per-worker kernel and one of the tail); the
    kernels fit an H100's shared memory and their operands' swizzles match (either would raise here)."""
    _, params = sarl
    state, mask = random_sets(jax.random.key(2), 48)
    state, mask = state.reshape(2, 3, 8, WORKERS, 13), mask.reshape(2, 3, 8, WORKERS)
    config = wgmma.WgmmaConfig(programs=132, interpret=False)  # the default: two warpgroups, width 112
    keep = wgmma.WgmmaConfig(programs=132, keep_embeddings=True, warpgroups=1, interpret=False)
    xla_tail = wgmma.WgmmaConfig(programs=132, tail="xla", interpret=False)
    for tight, launches in ((keep, 2), (config, 2), (xla_tail, 1)):  # the tightest fits of shared memory
        single = jax.jit(lambda p, s, m: wgmma.sarl_values(p, s, m, tight))
        text = single.trace(params, state, mask).lower(lowering_platforms=("cuda",)).as_text()
        assert text.count("@mosaic_gpu") == launches
    fn = jax.vmap(jax.vmap(lambda p, s, m: wgmma.sarl_values(p, s, m, config), (None, 0, 0)), (None, 0, 0))
    text = jax.jit(fn).trace(params, state, mask).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("@mosaic_gpu") == 2


def test_a_small_batch_launches_no_idle_programs():
    assert wgmma._programs(wgmma.WgmmaConfig(programs=132), tiles=3) == 2  # two warpgroups a program
    assert wgmma._programs(wgmma.WgmmaConfig(programs=132, warpgroups=1), tiles=3) == 3
    assert wgmma._programs(wgmma.WgmmaConfig(programs=4), tiles=1000) == 4


@pytest.mark.slow
def test_vmapped_sweep_parameters_fall_back_to_the_flax_network(sarl):
    network, params = sarl
    other = value_networks.init_params(network, jax.random.key(5), WORKERS)
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, other)
    state, mask = random_sets(jax.random.key(3), 16)
    per_run = jax.vmap(lambda p: wgmma.sarl_values(p, state, mask, INTERPRET))(stacked)
    bf16 = value_networks.make_value_network("sarl", dtype=jnp.bfloat16)
    np.testing.assert_allclose(per_run[1], bf16.apply(other, state, mask), rtol=1e-6, atol=1e-6)


@needs_interpreter
@pytest.mark.slow
def test_planner_with_the_wgmma_kernel_scores_within_bf16_rounding(sarl):
    network, params = sarl
    env = CrowdNavEnv(max_humans=WORKERS)
    env_params = env.make_params()
    xla = Planner(network=network)
    kernel = Planner(network=network, value_backend="wgmma", backend_config=INTERPRET)

    def decide(planner, key):
        _, state = env.reset(key, env_params)
        return planner.act(params, PlannerParams(), env, state, env_params)

    keys = jax.random.split(jax.random.key(6), 2)
    a = jax.jit(jax.vmap(lambda k: decide(xla, k)))(keys)
    b = jax.jit(jax.vmap(lambda k: decide(kernel, k)))(keys)
    finite = np.isfinite(np.asarray(a.scores))
    np.testing.assert_array_equal(np.isfinite(np.asarray(b.scores)), finite)
    # values ~0.03 here; bf16 products move them by ~1e-2 relative
    np.testing.assert_allclose(np.asarray(b.scores)[finite], np.asarray(a.scores)[finite], atol=2e-3)
    np.testing.assert_array_equal(b.admissible, a.admissible)


def test_wgmma_kernel_refuses_what_it_does_not_compute(sarl):
    _, params = sarl
    with pytest.raises(ValueError, match="wgmma"):
        Planner(network=value_networks.make_value_network("lm_sarl"), value_backend="wgmma")
    with pytest.raises(ValueError, match="wgmma"):
        Planner(network=value_networks.make_value_network("sarl", mlp1_dims=(200, 100)), value_backend="wgmma")
    with pytest.raises(ValueError, match="programs"):
        wgmma.WgmmaConfig(programs=0)
    with pytest.raises(ValueError, match="width"):
        wgmma.WgmmaConfig(width=100)
    with pytest.raises(ValueError, match="warpgroups"):
        wgmma.WgmmaConfig(warpgroups=3)
    with pytest.raises(ValueError, match="warpgroups=2 needs registers"):
        wgmma.WgmmaConfig(registers=False)
    with pytest.raises(ValueError, match="shared memory"):  # two warpgroups' tiles at width 128: 257 KB
        state, mask = random_sets(jax.random.key(7), 64)
        config = wgmma.WgmmaConfig(programs=1, width=128, interpret=False)
        jax.jit(lambda p: wgmma.sarl_values(p, state, mask, config)).trace(params).lower(lowering_platforms=("cuda",))
    with pytest.raises(ValueError, match="shared memory"):  # what would not fit an H100, refused before lowering
        state, mask = random_sets(jax.random.key(7), 64)
        config = wgmma.WgmmaConfig(programs=1, keep_embeddings=True, interpret=False, **PLAIN)
        jax.jit(lambda p: wgmma.sarl_values(p, state, mask, config)).trace(params).lower(lowering_platforms=("cuda",))
    with pytest.raises(ValueError, match="state of shape"):
        wgmma.sarl_values(params, jnp.zeros((4, 5, 12)), jnp.ones((4, 5), bool))
    wide = value_networks.make_value_network("sarl", mlp1_dims=(200, 100))
    with pytest.raises(ValueError, match="widths"):
        wgmma.pack_params(value_networks.init_params(wide, jax.random.key(0), WORKERS))
    wide_tail = value_networks.make_value_network("sarl", mlp3_dims=(200, 100, 100, 1))
    assert not wgmma.supported(wide_tail)  # mlp3's first layer wider than the tail kernel's 160
    assert wgmma.supported(wide_tail, wgmma.WgmmaConfig(tail="xla"))
    with pytest.raises(ValueError, match="tail"):
        wgmma.pack_tail(value_networks.init_params(wide_tail, jax.random.key(0), WORKERS))
    with pytest.raises(ValueError, match="tail must be"):
        wgmma.WgmmaConfig(tail="triton")
