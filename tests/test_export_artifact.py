"""Exporter and CLI: `jaxnav export RUN_DIR` writes a loadable, checksummed artifact; `jaxnav bench runtime`."""

from __future__ import annotations

import hashlib
import json

import jax
import numpy as np
import pytest
from omegaconf import OmegaConf

from export.runtime import load_artifact, read_safetensors
from jaxnav.cli import main
from training import checkpoint
from training.trainer import Trainer

TINY = {
    "name": "tiny_export",
    "imitation": {"episodes": 10, "epochs": 1, "parallel_envs": 10, "batch_size": 10},
    "rl": {"episodes": 10, "parallel_envs": 10, "updates_per_iteration": 1, "capacity": 1000},
    "eval": {"val_episodes": 0, "test_episodes": 0},
    "planner": {"params": {"clutter_margin": 0.1}},
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run directory with config.yaml and one checkpoint (initialised, not trained: exporting is what is tested)."""
    out = tmp_path_factory.mktemp("run")
    trainer = Trainer(TINY)
    OmegaConf.save(trainer.config, out / "config.yaml")
    state = trainer.init_train_state(trainer.init_net_params(jax.random.key(7)), trainer.empty_memory())
    checkpoint.save(out, 3, state, {"wall_seconds": 0.0})
    (out / "results.json").write_text(
        json.dumps(
            {
                "config_name": "tiny_export",
                "seed": 0,
                "train_seconds": 1.0,
                "test": {"success_rate": 0.5},
                "provenance": {"commit": "abc"},
            }
        )
    )
    return out, trainer, state.net_params


def test_export_writes_a_verified_artifact(run_dir, tmp_path, capsys):
    run, trainer, net_params = run_dir
    out = tmp_path / "artifact"
    assert main(["export", str(run), "--out", str(out)]) == 0
    assert "sha256" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["schema_version"] == 1 and manifest["features"]["version"] == 1
    assert manifest["network"]["name"] == "sarl" and manifest["network"]["config"]["mlp1_dims"] == [150, 100]
    assert manifest["candidates"] == {
        **manifest["candidates"],
        "set": "crowdnav",
        "kinematics": "holonomic",
        "num_candidates": 81,
        "speed_samples": 5,
        "rotation_samples": 16,
    }
    assert manifest["lookahead"]["model"] == "constant_velocity"
    assert (
        manifest["lookahead"]["trained_with"] == "privileged" and "constant_velocity" in manifest["lookahead"]["note"]
    )
    assert manifest["planner_params"]["clutter_margin"] == pytest.approx(0.1)
    assert set(manifest["kinematic_limits"]) == {
        "max_speed",
        "max_omega",
        "max_accel",
        "max_brake",
        "max_alpha",
        "min_speed",
    }
    assert manifest["reward"]["collision_penalty"] == pytest.approx(-0.25)
    assert manifest["time_step"] == pytest.approx(0.25) and manifest["gamma"] == pytest.approx(0.9)
    assert manifest["limits"]["max_workers"] == 5
    training = manifest["training"]
    assert training["checkpoint_step"] == 3 and training["test"] == {"success_rate": 0.5}
    assert training["config"]["name"] == "tiny_export"
    weights = (out / "weights.safetensors").read_bytes()
    assert manifest["weights"]["sha256"] == hashlib.sha256(weights).hexdigest()
    tensors, _ = read_safetensors(out / "weights.safetensors")
    kernel = np.asarray(net_params["params"]["mlp1"]["dense_0"]["kernel"])
    assert np.array_equal(tensors["mlp1/dense_0/kernel"], kernel)
    assert manifest["network"]["param_count"] == 96_502
    rt = load_artifact(out)
    result = rt.plan(dict(position=(0, -4), goal=(0, 4)), dict(positions=[[0.5, 0]], velocities=[[0, -1]], radii=[0.3]))
    assert 0 <= result.index < 81 and np.linalg.norm(result.command) <= 1.0 + 1e-5

    # the safetensors file is also readable by the reference implementation
    from safetensors.numpy import load_file

    assert np.array_equal(
        load_file(str(out / "weights.safetensors"))["mlp3/dense_3/bias"], tensors["mlp3/dense_3/bias"]
    )


def test_export_errors_are_clear(run_dir, tmp_path, capsys):
    run, _, _ = run_dir
    assert main(["export", str(tmp_path / "missing"), "--out", str(tmp_path / "a")]) == 2
    assert "not a training run" in capsys.readouterr().err
    code = main(["export", str(run), "--out", str(tmp_path / "b"), "--onnx"])
    try:
        import jax2onnx  # noqa: F401
    except ImportError:
        assert code == 2 and "jax2onnx" in capsys.readouterr().err


def test_bench_runtime_runs(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "runtime", "--candidates", "husky_lattice", "--decisions", "30", "--out", str(out)]) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert row["candidates"] == 81 and row["workers"] == 5 and 0 < row["p50_ms"] <= row["p99_ms"]
    assert row["threads"]["OPENBLAS_NUM_THREADS"] == "1" and len(row["cpu_affinity"]) == 1
    assert not row["score_all"] and 0 <= row["admissible_mean"] <= 81 and 0 <= row["scenes_all_admissible"] <= 256
    assert (
        main(
            [
                "bench",
                "runtime",
                "--candidates",
                "holonomic81",
                "--decisions",
                "30",
                "--backends",
                "numpy",
                "--score-all",
                "--clutter",
                "30",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    row = json.loads(out.read_text())["rows"][0]
    assert row["score_all"] and row["clutter"] == 30 and row["obstacles"] == "10 segments, 10 boxes, 10 circles"
    assert main(["bench", "runtime", "--clutter", "-1"]) == 2
    assert "--clutter" in capsys.readouterr().err
