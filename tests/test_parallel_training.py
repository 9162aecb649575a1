"""The parallel learner (``rl.algorithm: parallel``): TD(lambda) targets, continuing envs, budget, exact resume."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from training import checkpoint, rollout, strict_json
from training.config import structured
from training.run import MetricsLog, Throughput, train
from training.trainer import Trainer, iteration_size, rl_iterations

TINY = {
    "name": "tiny_parallel",
    "imitation": {"episodes": 0},
    "rl": {
        "algorithm": "parallel",
        "env_steps": 3 * 8 * 6,
        "parallel_envs": 8,
        "rollout_steps": 6,
        "updates_per_iteration": 3,
        "batch_size": 16,
        "capacity": 256,
        "optimizer": "adam",
        "epsilon_decay": 20,
    },
    "eval": {"val_episodes": 0, "test_episodes": 0},
    "checkpoint_interval": 1,
}


@pytest.fixture(scope="module")
def trainer():
    return Trainer(TINY)


def _leaves_equal(a, b) -> bool:
    def raw(x):
        return jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x

    return all(
        np.array_equal(np.asarray(raw(x)), np.asarray(raw(y)), equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


def _reference_lambda(reward, terminated, done, next_value, gamma, lam):
    """The forward view: per step, the lambda-weighted n-step returns of its own episode, cut at the segment end."""
    steps, envs = reward.shape
    out = np.zeros_like(reward)
    for e in range(envs):
        for t in range(steps):
            total, weight, discount, ret = 0.0, 1.0, 1.0, 0.0
            for k in range(t, steps):
                ret += discount * reward[k, e]
                discount *= gamma
                if terminated[k, e]:
                    total += weight * ret
                    break
                bootstrapped = ret + discount * next_value[k, e]
                if done[k, e] or k == steps - 1:
                    total += weight * bootstrapped
                    break
                total += weight * (1 - lam) * bootstrapped
                weight *= lam
            out[t, e] = total
    return out


@pytest.mark.parametrize("lam", [0.0, 0.7, 1.0])
def test_lambda_returns_match_the_forward_view(lam):
    rng = np.random.default_rng(3)
    shape = (9, 5)
    reward = rng.normal(size=shape).astype(np.float32)
    next_value = rng.normal(size=shape).astype(np.float32)
    done = rng.uniform(size=shape) < 0.25
    terminated = done & (rng.uniform(size=shape) < 0.6)
    got = rollout.lambda_returns(reward, terminated, done, next_value, 0.9, lam)
    want = _reference_lambda(reward, terminated, done, next_value, 0.9, lam)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
    if lam == 0.0:  # CrowdNav's one-step target
        one_step = np.where(terminated, reward, reward + 0.9 * next_value)
        np.testing.assert_allclose(np.asarray(got), one_step, rtol=1e-6, atol=1e-6)


def test_config_checks_the_parallel_learner():
    with pytest.raises(ValueError, match="rl.algorithm"):
        structured({"rl": {"algorithm": "ppo"}})
    with pytest.raises(ValueError, match="td_lambda"):
        structured({"rl": {"algorithm": "parallel", "env_steps": 10, "td_lambda": 1.5}})
    with pytest.raises(ValueError, match="rl.env_steps are both 0"):
        structured({"imitation": {"episodes": 0}, "rl": {"algorithm": "parallel"}})
    config = structured(TINY)
    assert rl_iterations(config.rl) == 3 and iteration_size(config.rl) == 48
    assert rl_iterations(config.rl, 49) == 2


def test_continuing_envs_reset_only_where_an_episode_ends(trainer):
    """Every env plays its own train episode; one that ends starts the next unused index, drawn from that
    episode's own reset key, and the counters add up."""
    ts = trainer._init_state(trainer.init_net_params(jax.random.key(0)), trainer.empty_memory())
    np.testing.assert_array_equal(np.asarray(ts.envs.episode), np.arange(8))
    after, metrics = trainer._rl_iteration(ts)
    episodes = np.asarray(after.envs.episode)
    assert len(set(episodes.tolist())) == 8  # no two envs play the same episode
    ended = int(metrics["episodes_ended"])
    assert int(after.envs.next_episode) == 8 + ended == int(episodes.max()) + 1 or ended == 0
    assert int(after.episodes) == ended and int(after.env_steps) == 48 and int(after.iteration) == 1
    assert int(after.memory.size) == 48  # every step is stored (timeouts bootstrapped, not dropped)
    # an env that started a new episode holds exactly that episode's reset
    fresh = np.flatnonzero(episodes >= 8)
    if fresh.size:
        keys = trainer._reset_keys(trainer.default_hyper())(jnp.asarray(episodes[fresh]))
        _, expected = jax.vmap(trainer.env.reset, (0, None))(keys, trainer.env_params)
        got = jax.tree.map(lambda a: a[fresh], after.envs.state)
        # the reset happened at the episode's start; its robot has moved since, its humans' goals have not
        np.testing.assert_allclose(np.asarray(got.robot.goal), np.asarray(expected.robot.goal))
        np.testing.assert_allclose(np.asarray(got.humans.goal), np.asarray(expected.humans.goal))


def test_metrics_log_truncates_by_iteration(tmp_path):
    log = MetricsLog(tmp_path / "m.jsonl")
    log.write({"phase": "il", "il_loss": 1.0})
    for iteration, episodes in ((1, 5), (2, 5), (3, 9)):  # the parallel learner can end no episode in an iteration
        log.write({"phase": "rl", "iteration": iteration, "episodes": episodes})
    log.write({"phase": "test", "episodes": 9})
    log.truncate_after(1)
    assert [e.get("iteration") for e in log.read()] == [None, 1]


def test_throughput_leaves_the_compiling_iteration_out():
    meter = Throughput(0)
    first = meter.update(100)
    assert set(first) == {"first_iteration_seconds"} and meter.summary() is None
    assert meter.update(300)["env_steps_per_second"] > 0 and meter.summary() > 0
    meter.steady_steps, meter.steady_seconds = 400, 2.0
    assert meter.summary() == 200.0


@pytest.mark.slow
def test_an_interrupted_parallel_run_resumes_exactly(trainer, tmp_path):
    """The running envs are part of the checkpoint: a run cut between iterations, mid-episode, resumes to the
    parameters, memory and env states of a run that never stopped."""
    full = train(None, tmp_path / "full", progress=False, trainer=trainer)
    assert full["rl_env_steps"] == 144 and full["rl_env_steps_per_second"] > 0
    assert train(None, tmp_path / "cut", progress=False, trainer=trainer, stop_after_iterations=1) == {
        "stopped_at_iteration": 1
    }
    train(None, tmp_path / "cut", resume=True, progress=False, trainer=trainer)
    template = trainer.checkpoint_template()
    a, _ = checkpoint.restore(tmp_path / "full", template)
    b, _ = checkpoint.restore(tmp_path / "cut", template)
    assert int(a.iteration) == int(b.iteration) == 3
    assert _leaves_equal(a.net_params, b.net_params) and _leaves_equal(a.memory, b.memory)
    assert _leaves_equal(a.envs, b.envs)
    entries = [json.loads(line) for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert [e["iteration"] for e in entries if e["phase"] == "rl"] == [1, 2, 3]


@pytest.mark.slow
def test_a_per_seed_sweep_trains_each_seeds_generic_model_as_its_own_run_would(tmp_path):
    """``stage0: per_seed``: every seed's stage 0 (imitation, then the parallel learner vmapped over the seeds) is
    the model ``jaxnav train`` makes for that seed alone, saved as a run directory; the later stages start from it."""
    from omegaconf import OmegaConf

    from tests.test_curriculum import TINY as CURRICULUM
    from training.curriculum import load_curriculum, stage_config
    from training.run import load_run
    from training.sweep import run_sweep

    parallel = {"algorithm": "parallel", "env_steps": 2 * 4 * 4, "parallel_envs": 4, "rollout_steps": 4}
    curriculum = OmegaConf.to_container(OmegaConf.merge(CURRICULUM, {"shift_episodes": 0, "base": {"rl": parallel}}))
    curriculum["stages"][1]["overrides"]["rl"] = {"env_steps": 4 * 4}
    sweep = {"name": "seeds", "curriculum": curriculum, "seeds": [3, 5], "stage0": "per_seed", "test_episodes": 2}
    sweep["val_episodes"] = 3  # not the test's count: the shared greedy program compiles once more
    result = run_sweep(sweep, tmp_path / "sweep", progress=False)
    assert [r["seed"] for r in result["results"]] == [3, 5]
    config = stage_config(load_curriculum(OmegaConf.merge(curriculum, {"seed": 5})), 0)
    alone = train(config, tmp_path / "alone", progress=False)
    _, params_alone, _ = load_run(tmp_path / "alone")
    _, params_swept, _ = load_run(tmp_path / "sweep" / "00_generic" / "seed_5")
    flat = lambda tree: np.concatenate([np.ravel(a) for a in jax.tree.leaves(tree)])  # noqa: E731
    np.testing.assert_allclose(flat(params_swept), flat(params_alone), rtol=1e-4, atol=1e-6)
    assert result["results"][1]["stages"][0]["test"]["episodes"] == 2
    assert "validation" not in result["results"][1]["stages"][0]  # stage 0 per seed selects nothing
    assert [r["validation"]["episodes"] for r in result["results"]] == [3, 3]  # the final stage, for selection
    assert alone["test"]["episodes"] == 2
    # a sweep killed after stage 0 resumes from its saved progress to the same models and results
    import shutil

    cut = tmp_path / "cut"
    shutil.copytree(tmp_path / "sweep", cut)
    shutil.rmtree(cut / "progress" / "checkpoints" / "1")
    with pytest.raises(ValueError, match="already holds a sweep"):
        run_sweep(sweep, cut, progress=False)
    resumed = run_sweep(None, cut, progress=False, resume=True)
    np.testing.assert_allclose(flat(resumed["net_params"]), flat(result["net_params"]), rtol=1e-6, atol=1e-7)

    def records(summary):  # as the results file holds them (NaN as null), without the timing
        stages = [[{k: v for k, v in s.items() if "per_second" not in k} for s in r["stages"]] for r in summary]
        validation = [r["validation"] for r in summary]
        return strict_json.dumps({"stages": stages, "validation": validation, "test": [r["test"] for r in summary]})

    assert records(resumed["results"]) == records(result["results"])

    # a one-stage sweep (num_stages: 1) is the seeds' generic models alone; curriculum_overrides reach the stages
    # (here the stage-0 budget, set to the value it has, so the model is still the one trained alone)
    generic_only = {
        **sweep,
        "seeds": [5],
        "num_stages": 1,
        "curriculum_overrides": [f"stages.0.overrides.rl.env_steps={parallel['env_steps']}"],
    }
    only = run_sweep(generic_only, tmp_path / "generic_only", progress=False)
    assert len(only["results"][0]["stages"]) == 1 and only["results"][0]["validation"]["episodes"] == 3
    _, params_only, _ = load_run(tmp_path / "generic_only" / only["results"][0]["model"])
    np.testing.assert_allclose(flat(params_only), flat(params_alone), rtol=1e-4, atol=1e-6)
