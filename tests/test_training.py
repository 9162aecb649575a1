"""Training: config validation, a tiny IL run beats the untrained network, exact resume, checkpoint errors."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from training import checkpoint
from training.config import structured
from training.run import train
from training.trainer import Trainer

TINY = {
    "name": "tiny",
    "imitation": {"episodes": 100, "epochs": 4, "parallel_envs": 100, "batch_size": 100},
    "rl": {
        "episodes": 20,
        "parallel_envs": 10,
        "updates_per_iteration": 5,
        "capacity": 8000,
        "target_update_interval": 10,
    },
    "eval": {"val_episodes": 0, "test_episodes": 0},
    "checkpoint_interval": 1,
}


@pytest.fixture(scope="module")
def trainer():
    return Trainer(TINY)


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ValueError, match="learning_rat"):
        structured({"rl": {"learning_rat": 0.1}})
    with pytest.raises(ValueError, match="rl.batch_size"):
        structured({"rl": {"batch_size": 0}})
    with pytest.raises(ValueError, match="optimizer"):
        structured({"imitation": {"optimizer": "rmsprop"}})
    with pytest.raises(ValueError, match="epsilon_start"):
        structured({"rl": {"epsilon_start": 1.5}})


@pytest.mark.slow
def test_imitation_beats_the_untrained_network(trainer):
    untrained = trainer.init_net_params(jax.random.key(1))
    before = trainer.evaluate(untrained, "val", 40)
    trained, memory, stats = trainer.imitation()
    after = trainer.evaluate(trained, "val", 40)
    assert stats["stored_transitions"] == int(memory.size) > 1000
    assert after["success_rate"] >= before["success_rate"] + 0.15, (before, after)


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_same_parameters(trainer, tmp_path):
    full = train(None, tmp_path / "full", progress=False, trainer=trainer)
    assert full["rl_episodes"] == 20
    stopped = train(None, tmp_path / "cut", progress=False, trainer=trainer, stop_after_iterations=1)
    assert stopped == {"stopped_at_iteration": 1}
    train(None, tmp_path / "cut", resume=True, progress=False, trainer=trainer)
    template = trainer.init_train_state(trainer.init_net_params(jax.random.key(0)), trainer.empty_memory())
    a, _ = checkpoint.restore(tmp_path / "full", template)
    b, _ = checkpoint.restore(tmp_path / "cut", template)
    assert int(a.iteration) == int(b.iteration) == 2
    assert _leaves_equal(a.net_params, b.net_params)
    assert _leaves_equal(a.memory, b.memory) and _leaves_equal(a.opt_state, b.opt_state)
    # the abstract template (what evaluation restores into) names the device: orbax would otherwise restore onto
    # the devices the checkpoint was saved from (a CPU-trained run read on a GPU: "topology mismatch")
    abstract = trainer.checkpoint_template()
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    assert all(leaf.sharding == here for leaf in jax.tree.leaves(abstract))
    c, _ = checkpoint.restore(tmp_path / "full", abstract)
    assert _leaves_equal(a.net_params, c.net_params) and _leaves_equal(a.memory, c.memory)
    iterations = [
        json.loads(line).get("iteration") for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    ]
    assert [i for i in iterations if i is not None] == [1, 2]
    assert (tmp_path / "full" / "curves.png").stat().st_size > 0

    with pytest.raises(ValueError, match="already holds checkpoints"):
        train(None, tmp_path / "full", progress=False, trainer=trainer)
    other = Trainer({**TINY, "planner": {"network": "cadrl"}})
    wrong = other.init_train_state(other.init_net_params(jax.random.key(0)), other.empty_memory())
    with pytest.raises(ValueError, match="does not match"):
        checkpoint.restore(tmp_path / "full", wrong)
    with pytest.raises(ValueError, match="no checkpoint"):
        checkpoint.restore(tmp_path / "nothing", template)


def test_renamed_config_keys_migrate_or_are_refused_when_both_are_set():
    """An old config's ``env.max_humans`` / ``planner.value_kernel`` are read as ``env.max_workers`` /
    ``planner.value_backend`` (with a warning); both names at once, or a removed backend, are refused."""
    from training.config import structured

    with pytest.warns(DeprecationWarning, match="was renamed"):
        config = structured({"env": {"max_humans": 3}, "planner": {"value_kernel": "xla"}})
    assert config.env.max_workers == 3 and config.planner.value_backend == "xla" and "max_humans" not in config.env
    with pytest.raises(ValueError, match="sets both"):
        structured({"env": {"max_humans": 3, "max_workers": 2}})
    with pytest.raises(ValueError, match="planner.value_backend"):
        structured({"planner": {"value_backend": "fused"}})


@pytest.mark.parametrize(
    "override, message",
    [
        ({"rl": {"learning_rate": float("nan")}}, "rl.learning_rate must be a finite number"),
        ({"imitation": {"learning_rate": float("inf")}}, "imitation.learning_rate must be a finite number"),
        ({"rl": {"momentum": -5.0}}, r"rl.momentum must be in \[0, 1\)"),
        ({"imitation": {"momentum": 1.0}}, r"imitation.momentum must be in \[0, 1\)"),
        ({"kl": {"weight": -1.0}}, "kl.weight must be >= 0"),
        ({"kl": {"temperature": 0.0}}, "kl.temperature must be > 0"),
    ],
)
def test_non_finite_or_out_of_range_optimiser_settings_are_refused(override, message):
    """NaN compares false with every bound, so it needs its own check; a momentum outside [0, 1) diverges."""
    from training.config import structured

    with pytest.raises(ValueError, match=message):
        structured(override)
