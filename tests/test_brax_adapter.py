"""Tests for envs.brax_adapter (Brax Env API over the site / CrowdNav) and a training.ppo smoke run.

A tiny site (20 x 15 m, coarse grid, 10 object slots, 2 workers, 4 clutter entities, no sensing, a
2-layout pool, 6 s time limit so episodes end within ~21 steps). The wrapped env's reset / step are
jitted once (module scope) for a batch of 3 envs.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")

from envs import brax_adapter as ba  # noqa: E402
from envs import crowdnav, site  # noqa: E402
from envs import site_layout as sl  # noqa: E402

CONFIG = sl.SiteLayoutConfig(
    grid_resolution=0.25,
    max_area=(20.0, 15.0),
    random_wall_side=False,
    max_zones=3,
    tall_slots=(1, 1, 1, 1, 1),
    low_slots=(1, 1, 1, 1, 1),
)
ENV = site.SiteEnv(max_workers=2, layout_config=CONFIG, num_clutter_entities=4, sensing_on=False)
LAYOUT = dict(
    area_size=[20.0, 15.0],
    num_zones=3,
    zone_spacing=4.0,
    bench_distance_min=8.0,
    bench_distance_max=10.0,
    num_tall=4,
    num_low=4,
)
BATCH = 3


@pytest.fixture(scope="module")
def adapter():
    params = ENV.make_params(layout=LAYOUT, workers=dict(num_workers=2), time_limit=6.0)
    params = ENV.with_layout_pool(params, jax.random.PRNGKey(0), 2)
    return ba.BraxNavEnv(ENV, params, progress_reward=0.1)


@pytest.fixture(scope="module")
def wrapped(adapter):
    env = ba.wrap_for_training(adapter, episode_length=ba.episode_steps(adapter.params))
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def run(wrapped):
    """30 steps of a constant action from a batch of resets: (first state, states after every step)."""
    _, reset, step = wrapped
    state = reset(jax.random.split(jax.random.PRNGKey(1), BATCH))
    first, states = state, []
    action = jnp.tile(jnp.array([[1.0, 0.3]]), (BATCH, 1))
    for _ in range(30):
        state = step(state, action)
        states.append(state)
    return first, states


@pytest.mark.slow
def test_api_shapes_and_properties(adapter, run):
    first, states = run
    assert adapter.action_size == 2 and adapter.backend == "jaxnav"
    expected = (
        ba.ROBOT_FEATURES
        + ba.SITE_EXTRA_FEATURES
        + ENV.max_workers * ba.WORKER_FEATURES
        + ENV.num_clutter_entities * ba.ENTITY_FEATURES
    )
    assert adapter.observation_size == expected
    for s in (first, states[0]):
        assert s.obs.shape == (BATCH, expected) and s.obs.dtype == jnp.float32
        assert s.reward.shape == (BATCH,) and s.done.shape == (BATCH,)
        assert np.all(np.isfinite(np.asarray(s.obs)))
    assert set(states[0].metrics) == set(ba.METRIC_KEYS)
    assert set(ba.METRIC_KEYS) | {"sum_reward", "length"} <= set(states[0].info["episode_metrics"])
    # full speed from rest: the env clips the scaled command to its dynamic window (1 m/s^2 x 0.25 s)
    np.testing.assert_allclose(np.asarray(states[0].pipeline_state.robot.speed), 0.25, atol=1e-6)


def test_action_scaling_within_husky_limits(adapter):
    limits = adapter.params.robot_limits
    cmd = np.asarray(ba.action_to_command(jnp.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [5.0, -7.0]]), limits))
    np.testing.assert_allclose(cmd, [[0.0, -1.0], [1.0, 1.0], [0.5, 0.0], [1.0, -1.0]], atol=1e-6)


@pytest.mark.slow
def test_episodes_end_and_metrics_record_the_outcome(run):
    _, states = run
    done = np.stack([np.asarray(s.done) for s in states])
    assert done.any(axis=0).all(), "every env finishes an episode within 30 steps (6 s limit)"
    for s in states:
        outcome = sum(
            np.asarray(s.metrics[k])
            for k in ("success", "collision", "clutter_collision", "accompany_failed", "timeout")
        )
        np.testing.assert_array_equal(outcome, np.asarray(s.done))  # exactly one outcome on a done step


@pytest.mark.slow
def test_auto_reset_draws_a_fresh_scenario(run):
    first, states = run
    done = np.stack([np.asarray(s.done) for s in states])
    env_index = int(np.argmax(done.any(axis=0)))
    t = int(np.argmax(done[:, env_index]))
    after = states[t]  # the state returned on the done step already holds the new episode
    new_rng = np.asarray(after.pipeline_state.rng[env_index])
    first_rng = np.asarray(first.pipeline_state.rng[env_index])
    assert not np.array_equal(new_rng, first_rng), "Brax's AutoResetWrapper would restore the first state"
    assert int(after.pipeline_state.steps[env_index]) == 0 and float(after.pipeline_state.time[env_index]) == 0.0
    keys_first = np.asarray(first.info["reset_key"][env_index])
    assert not np.array_equal(np.asarray(after.info["reset_key"][env_index]), keys_first)
    # scenarios differ from the first one (workers drawn anew)
    assert not np.allclose(
        np.asarray(after.pipeline_state.workers.position[env_index]),
        np.asarray(first.pipeline_state.workers.position[env_index]),
    )


def test_crowdnav_needs_the_unicycle_robot():
    with pytest.raises(ValueError, match="unicycle"):
        ba.BraxNavEnv(crowdnav.CrowdNavEnv(max_humans=2), crowdnav.CrowdNavEnv(max_humans=2).make_params())
    env = crowdnav.CrowdNavEnv(max_humans=2, kinematics_model="unicycle")
    adapter = ba.BraxNavEnv(env, env.make_params(num_humans=2))
    s = adapter.reset(jax.random.PRNGKey(0))
    assert s.obs.shape == (ba.ROBOT_FEATURES + 2 * ba.WORKER_FEATURES,) == (adapter.observation_size,)
    with pytest.raises(TypeError):
        ba.BraxNavEnv(object(), None)


@pytest.mark.slow
def test_ppo_smoke_run_saves_a_policy(adapter, tmp_path, monkeypatch):
    from brax.training import acting

    from training import ppo

    evaluators = []
    init = acting.Evaluator.__init__
    monkeypatch.setattr(
        acting.Evaluator, "__init__", lambda self, *a, **k: (evaluators.append(self), init(self, *a, **k))[1]
    )
    config = ppo.load_config(
        None,
        [
            "ppo.num_timesteps=320",
            "ppo.num_envs=4",
            "ppo.batch_size=4",
            "ppo.unroll_length=5",
            "ppo.num_minibatches=2",
            "ppo.num_updates_per_batch=1",
            "ppo.episode_length=20",
            "ppo.num_evals=4",
            "ppo.num_eval_envs=4",
            "ppo.policy_hidden=[16]",
            "ppo.value_hidden=[16]",
            "env.max_workers=2",
            "env.num_workers=2",
            "env.num_clutter_entities=4",
            "env.sensing=false",
            "env.time_limit=6.0",
        ],
    )
    result = ppo.train(config, str(tmp_path), brax_env=adapter, quiet=True)
    assert (tmp_path / "ppo_params.pkl").is_file() and (tmp_path / "results.json").is_file()
    assert len(result["log"]) == 4
    # the evaluator compiles for the initial state and once more, not at every evaluation (the replicated
    # initial state carries the sharding of Brax's pmapped outputs; training/ppo.py)
    assert len(evaluators) == 1 and evaluators[0]._generate_eval_unroll._cache_size() <= 2
    policy = ppo.make_policy_fn(adapter, config, result["params"])
    obs, state = ENV.reset(jax.random.PRNGKey(5), adapter.params)
    command, brake_only = jax.jit(lambda k, s, o: policy(k, s, o, adapter.params))(jax.random.PRNGKey(0), state, obs)
    assert brake_only is False or not bool(brake_only)
    assert command.shape == (2,) and 0.0 <= float(command[0]) <= 1.0 and abs(float(command[1])) <= 1.0
    # the lab's PPO method loads the same run into a given env (no pool drawn), weights traced
    from eval import lab

    assert (tmp_path / "ppo_params_step.txt").is_file()  # saved at every evaluation, not only at the end
    method = lab.ppo_method_from_run(ENV, str(tmp_path))
    lab_command, lab_brake = jax.jit(lambda p, k, s, o: method.policy(p)(k, s, o, adapter.params))(
        method.params, jax.random.PRNGKey(0), state, obs
    )
    np.testing.assert_allclose(lab_command, command, rtol=1e-6)
    assert not bool(lab_brake)
    other = site.SiteEnv(max_workers=3, layout_config=CONFIG, num_clutter_entities=4, sensing_on=False)
    with pytest.raises(ValueError, match="observation features"):
        lab.ppo_method_from_run(other, str(tmp_path))
    (tmp_path / "ppo_params.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="not a Brax PPO parameter file"):
        lab.ppo_method_from_run(ENV, str(tmp_path))
