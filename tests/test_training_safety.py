"""Training safety: verified checkpoints, finite checks that stop a diverged run, strict JSON logs, config ranges."""

from __future__ import annotations

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

import configs
from training import checkpoint, strict_json
from training.config import structured
from training.run import MetricsLog, load_run, train

SMALL = {
    "name": "small",
    "env": {"max_workers": 2, "params": {"num_humans": 2}},
    "imitation": {"episodes": 20, "epochs": 3, "parallel_envs": 20, "batch_size": 20},
    "rl": {
        "episodes": 10,
        "parallel_envs": 5,
        "updates_per_iteration": 3,
        "batch_size": 20,
        "capacity": 2000,
        "target_update_interval": 5,
    },
    "eval": {"val_episodes": 0, "test_episodes": 0},
    "checkpoint_interval": 1,
}


def _strict_loads(text: str):
    """``json.loads`` that refuses the NaN / Infinity tokens strict parsers reject."""

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A run directory holding a small pytree saved as step 4 (copied by each test that tampers with it)."""
    run = tmp_path_factory.mktemp("saved")
    tree = {"w": jnp.arange(64.0).reshape(8, 8), "b": {"c": jnp.ones(16)}, "n": jnp.int32(3)}
    checkpoint.save(run, 4, tree, {"wall_seconds": float("nan")})
    return run, tree


def _data_file(step_dir):
    """The largest array-data file orbax wrote (the parameters' bytes)."""
    files = [p for p in step_dir.rglob("*") if p.is_file() and "/d/" in p.as_posix()]
    return max(files, key=lambda p: p.stat().st_size)


def _flip(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


def _truncate(path):
    path.write_bytes(path.read_bytes()[:-7])


TAMPER = {
    "flipped byte": (lambda step: _flip(_data_file(step)), "altered bytes"),
    "truncated file": (lambda step: _truncate(_data_file(step)), "truncated"),
    "deleted file": (lambda step: (step / "state" / "_METADATA").unlink(), "state/_METADATA is missing"),
    "added file": (lambda step: (step / "state" / "extra").write_bytes(b"x"), "state/extra was not part"),
    "broken digest": (lambda step: (step / checkpoint.DIGEST_FILE).write_text("{"), "is unreadable"),
}


def test_a_verified_checkpoint_restores_and_its_metadata_is_strict_json(saved):
    run, tree = saved
    restored, meta = checkpoint.restore(run, tree)
    assert checkpoint.verify(run, 4) is True
    assert np.array_equal(restored["w"], tree["w"]) and meta == {"wall_seconds": None}
    _strict_loads((run / "checkpoints" / "4" / checkpoint.DIGEST_FILE).read_text())


@pytest.mark.parametrize("tamper", sorted(TAMPER))
def test_a_tampered_checkpoint_is_refused_naming_the_step_and_file(saved, tmp_path, tamper):
    """Orbax restores flipped data bytes silently and blames a truncated or deleted file on the config."""
    run, tree = saved
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    change, message = TAMPER[tamper]
    change(copy / "checkpoints" / "4")
    with pytest.raises(checkpoint.CorruptCheckpointError, match=f"checkpoint step 4 is corrupted: .*{message}"):
        checkpoint.restore(copy, tree)


def test_a_checkpoint_without_its_digest_is_refused(saved, tmp_path):
    """Deleting the digest must not turn the check off: an unverifiable step is not restored."""
    run, tree = saved
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    (copy / "checkpoints" / "4" / checkpoint.DIGEST_FILE).unlink()
    with pytest.raises(
        checkpoint.CorruptCheckpointError, match=r"checkpoint step 4 is corrupted: jaxnav_digest.json is missing"
    ):
        checkpoint.restore(copy, tree)


def test_require_finite_names_the_first_non_finite_leaf():
    params = {"dense": {"bias": jnp.zeros(3), "kernel": jnp.array([[1.0, 2.0], [jnp.inf, jnp.nan]])}}
    finite = {"dense": {"bias": jnp.zeros(3)}, "scale": 2.0}
    assert checkpoint.require_finite(finite, "x") is finite
    assert checkpoint.require_finite({"key": jax.random.key(0), "count": jnp.int32(1)}, "x")
    with pytest.raises(checkpoint.NonFiniteError, match=r"final: \['dense'\]\['kernel'\] holds 2 .* index \(1, 0\)"):
        checkpoint.require_finite(params, "final")
    with pytest.raises(checkpoint.NonFiniteError, match="bf16"):
        checkpoint.require_finite({"h": jnp.full(2, jnp.nan, jnp.bfloat16)}, "bf16")


def test_metrics_and_results_are_strict_json_with_non_finite_values_as_null(tmp_path):
    """A NaN loss was written as a bare ``NaN`` token; now ``null``, with the nulled keys listed."""
    log = MetricsLog(tmp_path / "metrics.jsonl")
    entry = {"phase": "rl", "iteration": 1, "episodes": 5, "loss": float("nan"), "kl": np.float32(np.inf)}
    log.write({**entry, "ok": np.float32(1.5)})
    old = '{"phase": "rl", "iteration": 2, "episodes": 9, "loss": NaN}\n'  # a log written before strict JSON
    (tmp_path / "metrics.jsonl").open("a").write(old)
    log.truncate_after(1)
    (entry,) = [_strict_loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert entry == {
        "phase": "rl",
        "iteration": 1,
        "episodes": 5,
        "loss": None,
        "kl": None,
        "ok": 1.5,
        "non_finite": ["loss", "kl"],
    }
    text = strict_json.dumps({"test": {"nav_time": float("-inf"), "rates": (0.5, float("nan"))}})
    assert _strict_loads(text) == {"test": {"nav_time": None, "rates": [0.5, None]}}


@pytest.mark.parametrize(
    "override, message",
    [
        ("env.params.collision_penalty=nan", "env.params.collision_penalty must be a finite number"),
        ("planner.params.speed_weight=-.inf", "planner.params.speed_weight must be a finite number"),
        ("imitation.safety_space=-0.1", "imitation.safety_space must be >= 0"),
        ("planner.lattice_omegas=0", "planner.lattice_omegas must be > 0"),
        ("env.max_workers=0", "env.max_workers must be > 0"),
    ],
)
def test_config_refuses_non_finite_or_out_of_range_values_anywhere(override, message):
    """The free-form sections (env.params, planner.params) were not checked: a CLI ``nan`` stays a string there."""
    with pytest.raises(ValueError, match=message):
        structured(configs.load("sarl_quickstart", [override]))


@pytest.fixture(scope="module")
def zero_run(tmp_path_factory):
    """A run directory of the SMALL config whose checkpoint step 0 is an all-zero training state (no compile)."""
    from training.trainer import Trainer

    run = tmp_path_factory.mktemp("zero_run")
    trainer = Trainer(SMALL)
    OmegaConf.save(trainer.config, run / "config.yaml")
    state = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), trainer.checkpoint_template())
    checkpoint.save(run, 0, state, {"wall_seconds": 0.0})
    return run, state


def test_resume_refuses_a_corrupted_checkpoint_with_a_clean_exit(zero_run, tmp_path, capsys):
    from jaxnav.cli import main

    run, _ = zero_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    _flip(_data_file(copy / "checkpoints" / "0"))
    assert main(["train", "--resume", "--out", str(copy), "--quiet"]) == 2
    assert "checkpoint step 0 is corrupted: state/" in capsys.readouterr().err


def test_a_checkpoint_with_non_finite_parameters_is_refused_on_load_and_resume(zero_run, tmp_path):
    """A diverged run saved before the finite checks (digest intact) must not evaluate, export or resume."""
    run, state = zero_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    shutil.rmtree(copy / "checkpoints")
    poisoned = state.replace(net_params=jax.tree.map(lambda a: np.full_like(a, np.nan), state.net_params))
    checkpoint.save(copy, 0, poisoned, {"wall_seconds": 0.0})
    with pytest.raises(checkpoint.NonFiniteError, match="checkpoint step 0 .*network parameters: .* non-finite"):
        load_run(copy)
    with pytest.raises(checkpoint.NonFiniteError, match="cannot resume: checkpoint step 0 .*network parameters"):
        train(None, copy, resume=True, progress=False)


@pytest.mark.slow
def test_a_diverging_imitation_stops_the_run_with_the_epoch_named(tmp_path, capsys):
    """``jaxnav train ... imitation.learning_rate=1e6`` exited 0 with NaN losses."""
    from jaxnav.cli import main

    path = tmp_path / "small.yaml"
    OmegaConf.save(OmegaConf.create(SMALL), path)
    code = main(["train", str(path), "imitation.learning_rate=1e6", "--out", str(tmp_path / "run"), "--quiet"])
    assert code == 2
    assert "imitation learning diverged at epoch 1 of 3" in capsys.readouterr().err
    assert not (tmp_path / "run" / "results.json").exists()


@pytest.mark.slow
def test_a_diverging_rl_stage_stops_at_the_iteration_and_logs_it_as_strict_json(tmp_path):
    config = {**SMALL, "imitation": {**SMALL["imitation"], "episodes": 0}, "rl": {**SMALL["rl"], "learning_rate": 1e6}}
    with pytest.raises(checkpoint.NonFiniteError, match=r"RL diverged at iteration 1 of 2 \(episodes 5\)"):
        train(config, tmp_path, progress=False)
    il, rl = [_strict_loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert il["il_loss"] is None and il["non_finite"] == ["il_loss"]  # no demonstrations: no loss, not a divergence
    assert rl["iteration"] == 1 and rl["loss"] is None and "loss" in rl["non_finite"]
    assert checkpoint.latest_step(tmp_path) == 0 and not (tmp_path / "results.json").exists()


def test_a_sweep_marks_diverged_runs_and_never_picks_one_as_best():
    """A swept learning rate that diverges gave NaN parameters that could still be saved as the best run."""
    from training.sweep import _best, finite_runs

    params = {"w": np.ones((3, 2, 2), np.float32), "b": np.zeros((3, 4), np.float32)}
    params["w"][1, 0, 1] = np.nan
    params["b"][2, 3] = np.inf
    assert finite_runs(params).tolist() == [True, False, False]
    runs = [  # the best is picked on validation: on test, the NaN-validation run 2 would win
        {"index": 0, "stages": [{}], "validation": {"success_rate": 0.2}, "test": {"success_rate": 0.2}},
        {"index": 1, "stages": [{"non_finite_params": True}], "validation": {"success_rate": 0.9}, "test": {}},
        {"index": 2, "stages": [{}], "validation": {"success_rate": float("nan")}, "test": {"success_rate": 0.9}},
    ]
    assert _best(runs, "success_rate")["index"] == 0
    assert _best(runs[1:2], "success_rate") is None


def test_ppo_stops_on_a_non_finite_training_loss():
    from omegaconf import OmegaConf

    from training.ppo import require_finite_losses

    config = OmegaConf.create({"ppo": {"learning_rate": 1e6}})
    require_finite_losses({"step": 2048, "training/total_loss": 0.3, "eval/episode_reward": float("nan")}, config)
    with pytest.raises(checkpoint.NonFiniteError, match=r"PPO diverged at env step 4,096: training/total_loss"):
        require_finite_losses({"step": 4096, "training/total_loss": float("nan")}, config)


def test_a_rejected_config_creates_no_run_directory(tmp_path):
    import configs
    from training.run import train

    config = configs.load("sarl_quickstart", ["rl.momentum=-5"])
    with pytest.raises(ValueError, match="momentum"):
        train(config, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
