"""Auto-reset (per env and batched), episode statistics, seeding, and the ORCA-robot reproduction."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import AutoReset, CrowdNavEnv, EpisodeStats
from envs.episodes import crowdnav_summary, run_episodes
from envs.policies import orca_robot_action
from envs.wrappers import VmapAutoReset, reset_finished
from jaxnav.seeding import episode_keys

ENV = CrowdNavEnv()
PARAMS = ENV.default_params()
B = 32


def _drive_up(obs):
    return jnp.broadcast_to(jnp.array([0.0, 1.0]), obs.robot.position.shape)


@pytest.fixture(scope="module")
def two_rollouts():
    """The same 40 steps with vmap(AutoReset) and with VmapAutoReset."""
    single = AutoReset(ENV)
    batched = VmapAutoReset(ENV, chunk=4)
    keys = jax.random.split(jax.random.key(0), B)

    def run(step_fn, reset_fn):
        obs, state = reset_fn(keys, PARAMS)

        def body(carry, key):
            obs, state = carry
            obs, state, reward, terminated, truncated, info = step_fn(
                jax.random.split(key, B), state, _drive_up(obs), PARAMS
            )
            return (obs, state), (terminated | truncated, state.robot.position, state.humans.position)

        return jax.lax.scan(body, (obs, state), jax.random.split(jax.random.key(1), 40))[1]

    vmapped = jax.jit(
        lambda: run(jax.vmap(single.step, in_axes=(0, 0, 0, None)), jax.vmap(single.reset, in_axes=(0, None)))
    )()
    chunked = jax.jit(lambda: run(batched.step, batched.reset))()
    return vmapped, chunked


@pytest.mark.slow
def test_auto_reset_draws_a_fresh_scenario(two_rollouts):
    done, robot, humans = (np.asarray(a) for a in two_rollouts[0])
    assert done.sum() > 10  # driving straight through a crossing crowd ends episodes
    t, e = np.argwhere(done)[0]
    np.testing.assert_allclose(robot[t, e], [0.0, -4.0])  # the robot is back at its start
    first_humans = humans[0, e]
    assert not np.allclose(humans[t, e], first_humans)  # and the crowd is new, not a replay


def test_batched_auto_reset_equals_per_env_auto_reset(two_rollouts):
    for a, b in zip(*two_rollouts):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_reset_finished_selects_and_scatters_the_same_rows():
    """Every leaf by scatter (the default), every leaf by select, and a mix give the same rows, also when more envs
    finish than one chunk holds (the loop's later trips)."""
    batch, chunk = 12, 3
    current = {
        "small": jnp.arange(batch * 2, dtype=jnp.float32).reshape(batch, 2),
        "big": jnp.arange(batch * 200, dtype=jnp.int32).reshape(batch, 200),
        "flag": jnp.zeros(batch, bool),
    }

    def reset_batch(keys):
        n = keys.shape[0]
        return {
            "small": -jnp.stack([keys, keys], 1).astype(jnp.float32),
            "big": jnp.broadcast_to(-keys[:, None], (n, 200)),
            "flag": jnp.ones(n, bool),
        }

    keys = jnp.arange(100, 100 + batch, dtype=jnp.int32)
    for pattern in ([0] * batch, [1, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 1], [1] * 7 + [0] * 5, [1] * batch):
        done = jnp.array(pattern, bool)
        expected = {
            k: np.where(
                np.asarray(done).reshape((batch,) + (1,) * (v.ndim - 1)),
                np.asarray(reset_batch(keys)[k]),
                np.asarray(v),
            )
            for k, v in current.items()
        }
        for row_bytes in (0, 1, 16, 10**6):
            out = jax.jit(lambda d, _b=row_bytes: reset_finished(reset_batch, keys, d, current, chunk, _b))(done)
            for k in current:
                np.testing.assert_array_equal(np.asarray(out[k]), expected[k], err_msg=f"{k} {pattern} {row_bytes}")


def test_episode_stats_report_finished_episodes():
    env = EpisodeStats(ENV)
    obs, state = env.reset(jax.random.key(0), PARAMS)
    total, steps = 0.0, 0
    for _ in range(97):
        obs, state, reward, terminated, truncated, info = env.step(
            jax.random.key(0), state, jnp.array([0.0, 1.0]), PARAMS
        )
        total += float(reward)
        steps += 1
        if terminated or truncated:
            break
    assert int(info["episode_length"]) == steps
    np.testing.assert_allclose(float(info["episode_return"]), total, rtol=1e-5)
    assert int(state.episode_length) == 0  # reset for the next episode


def test_phases_never_share_episode_keys():
    test = np.asarray(jax.random.key_data(episode_keys(0, "test", 500)))
    train = np.asarray(jax.random.key_data(episode_keys(0, "train", 5000)))
    val = np.asarray(jax.random.key_data(episode_keys(0, "val", 100)))
    rows = lambda a: {tuple(r) for r in a.reshape(len(a), -1)}  # noqa: E731
    assert not rows(test) & rows(train) and not rows(test) & rows(val) and not rows(train) & rows(val)
    np.testing.assert_array_equal(test, np.asarray(jax.random.key_data(episode_keys(0, "test", 500))))
    with pytest.raises(ValueError, match="phase"):
        episode_keys(0, "holdout", 3)


@pytest.mark.slow
def test_orca_robot_reproduces_crowdnav():
    """The published ORCA row (0.43 / 0.57 / 10.86 s) is the proof that the simulator is CrowdNav's."""
    run = jax.jit(lambda keys: run_episodes(ENV, lambda k, obs, p: orca_robot_action(obs, p), PARAMS, keys))
    summary = crowdnav_summary(run(episode_keys(0, "test", 500)), PARAMS)
    assert abs(summary["success_rate"] - 0.43) <= 0.05
    assert abs(summary["collision_rate"] - 0.57) <= 0.05
    assert abs(summary["nav_time"] - 10.9) <= 0.5
