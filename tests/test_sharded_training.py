"""Training sharded over 8 simulated host devices matches one device.

Runs in a subprocess because the device count must be fixed before JAX starts. Episodes are
independent, so the rollout is partitioned along the environment axis. It is not bit-identical:
XLA's CPU backend vectorises an 8-episode shard differently from a 64-episode batch, so floats differ
in the last bits and ORCA crowds amplify that chaotically (millimetres over an episode). Measured here:
demonstration outcomes and stored transitions identical, parameters within 1e-3 after IL + 2 RL
iterations, at most one of 8 RL episodes per iteration with another outcome. A wrong key layout or a
lost shard would change every one of these.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

SCRIPT = textwrap.dedent(
    """
    import json, os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
    import jax, numpy as np
    from training.trainer import Trainer
    assert len(jax.local_devices()) == 8
    TINY = {"imitation": {"episodes": 64, "epochs": 2, "parallel_envs": 64, "batch_size": 100},
            "rl": {"episodes": 16, "parallel_envs": 8, "updates_per_iteration": 3, "capacity": 8000},
            "eval": {"val_episodes": 0, "test_episodes": 0}}
    runs = {}
    for devices in (1, 8):
        trainer = Trainer({**TINY, "devices": devices})
        params, memory, stats = trainer.imitation()
        state = trainer.init_train_state(params, memory)
        outcomes = []
        for _ in range(2):
            state, metrics = trainer._rl_iteration(state)
            outcomes.append([float(metrics["train_success"]), float(metrics["train_collision"])])
        val = trainer.evaluate(state.net_params, "val", 16, chunk=16)
        runs[devices] = (state, stats, outcomes, val)
    a, b = runs[1], runs[8]
    diff = max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree.leaves(a[0].net_params), jax.tree.leaves(b[0].net_params)))
    print("RESULT " + json.dumps({
        "param_diff": diff,
        "stored": [a[1]["stored_transitions"], b[1]["stored_transitions"]],
        "demo_success": [a[1]["demo_success"], b[1]["demo_success"]],
        "outcomes": [a[2], b[2]],
        "val": [a[3]["success_rate"], b[3]["success_rate"], a[3]["collision_rate"], b[3]["collision_rate"]],
        "sharded": str(b[0].memory.state.sharding),
    }))
    """
)


@pytest.mark.slow
def test_training_sharded_over_8_host_devices_matches_one_device():
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=root, env=env, capture_output=True, text=True, timeout=1200
    )
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(l for l in done.stdout.splitlines() if l.startswith("RESULT "))
    result = json.loads(line[len("RESULT ") :])
    assert result["stored"][0] == result["stored"][1]
    assert result["demo_success"][0] == result["demo_success"][1]
    for one, eight in zip(*result["outcomes"]):
        assert abs(one[0] - eight[0]) <= 0.125 + 1e-6 and abs(one[1] - eight[1]) <= 0.125 + 1e-6, result
    assert abs(result["val"][0] - result["val"][1]) <= 0.125, result
    assert result["param_diff"] < 1e-3, result
    assert "spec=P()" in result["sharded"], result  # the replay memory stays replicated


SWEEP_SCRIPT = textwrap.dedent(
    """
    import json, os, tempfile
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
    import jax, numpy as np
    from training.sweep import run_sweep
    assert len(jax.local_devices()) == 8
    base = {"imitation": {"episodes": 16, "epochs": 1, "parallel_envs": 16, "batch_size": 50},
            "rl": {"episodes": 4, "parallel_envs": 4, "updates_per_iteration": 2, "batch_size": 16, "capacity": 2000},
            "eval": {"val_episodes": 0, "test_episodes": 0}}
    curriculum = {"name": "crowd", "seed": 0, "shift_episodes": 4, "base": base, "stages": [
        {"name": "generic", "overrides": {"env": {"max_workers": 3, "params": {"num_humans": 3}}}},
        {"name": "denser", "overrides": {"env": {"max_workers": 3, "params": {"num_humans": 3}},
                                         "rl": {"episodes": 8}}}]}
    out = tempfile.mkdtemp()
    sweep = {"curriculum": curriculum, "seeds": [0, 1, 2, 3], "axes": {"kl.weight": [0.0, 1.0]},
             "test_episodes": 4}
    one = run_sweep({**sweep, "devices": 1}, out + "/one", progress=False)
    eight = run_sweep({**sweep, "devices": 0, "pretrained": out + "/one/00_generic"}, out + "/eight", progress=False)
    flat = lambda tree: np.concatenate([np.ravel(a) for a in jax.tree.leaves(tree)])
    print("RESULT " + json.dumps({
        "devices": [one["devices"], eight["devices"]],
        "runs": [one["runs"], eight["runs"]],
        "param_diff": float(np.max(np.abs(flat(one["net_params"]) - flat(eight["net_params"])))),
        "success": [[r["test"]["success_rate"] for r in s["results"]] for s in (one, eight)],
    }))
    """
)


@pytest.mark.slow
def test_sweep_sharded_over_8_host_devices_matches_one_device():
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run(
        [sys.executable, "-c", SWEEP_SCRIPT], cwd=root, env=env, capture_output=True, text=True, timeout=1200
    )
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(l for l in done.stdout.splitlines() if l.startswith("RESULT "))
    result = json.loads(line[len("RESULT ") :])
    assert result["devices"] == [1, 8] and result["runs"] == [8, 8], result
    assert result["param_diff"] < 1e-3, result  # runs are independent: one per device, last-bit differences only
    differing = sum(a != b for a, b in zip(*result["success"]))
    assert differing <= 2, result


DISTRIBUTED_SCRIPT = textwrap.dedent(
    """
    import json, sys
    from training.distributed import initialize
    process, processes = initialize(sys.argv[1], 2, int(sys.argv[2]))
    import jax, numpy as np
    from training.sweep import run_sweep
    out, reference = sys.argv[3], sys.argv[4]
    sweep = json.load(open(reference + "/sweep_input.json"))
    two = run_sweep({**sweep, "devices": 0, "pretrained": reference + "/00_generic"}, out, progress=False)
    if process == 0:
        saved = np.load(reference + "/net_params.npz")
        flat = lambda tree: np.concatenate([np.ravel(a) for a in jax.tree.leaves(tree)])
        print("RESULT " + json.dumps({
            "processes": two["processes"], "runs": two["runs"], "indices": [r["index"] for r in two["results"]],
            "param_diff": float(np.max(np.abs(flat(two["net_params"]) - saved["flat"]))),
            "success": [r["test"]["success_rate"] for r in two["results"]],
            "val_episodes": [r["validation"]["episodes"] for r in two["results"]], "best": two["best_run"],
            "files": sorted(p.name for p in __import__("pathlib").Path(out).iterdir())}))
    """
)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_sweep_split_over_two_processes_matches_one_process(tmp_path):
    """``jax.distributed`` with two CPU processes (gloo): each trains half of a 5-run sweep, process 0
    gathers; the runs, their order and their parameters match the same sweep in one process."""
    import jax

    from training.sweep import run_sweep

    base = {
        "imitation": {"episodes": 16, "epochs": 1, "parallel_envs": 16, "batch_size": 50},
        "rl": {"episodes": 4, "parallel_envs": 4, "updates_per_iteration": 2, "batch_size": 16, "capacity": 2000},
        "eval": {"val_episodes": 0, "test_episodes": 0},
    }
    curriculum = {
        "name": "crowd",
        "seed": 0,
        "shift_episodes": 4,
        "base": base,
        "stages": [
            {"name": "generic", "overrides": {"env": {"max_workers": 3, "params": {"num_humans": 3}}}},
            {
                "name": "denser",
                "overrides": {"env": {"max_workers": 3, "params": {"num_humans": 3}}, "rl": {"episodes": 8}},
            },
        ],
    }
    # 5 runs: an odd count, so the second process carries a padding copy that must be dropped
    sweep = {"curriculum": curriculum, "seeds": [0, 1, 2, 3, 4], "axes": {"kl.weight": [1.0]}, "test_episodes": 4}
    reference = tmp_path / "one"
    one = run_sweep({**sweep, "devices": 1}, reference, progress=False)
    (reference / "sweep_input.json").write_text(json.dumps(sweep))
    np.savez(
        reference / "net_params.npz", flat=np.concatenate([np.ravel(a) for a in jax.tree.leaves(one["net_params"])])
    )

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("XLA_FLAGS", None)
    address = f"localhost:{_free_port()}"
    out = tmp_path / "two"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", DISTRIBUTED_SCRIPT, address, str(i), str(out), str(reference)],
            cwd=root,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [proc.communicate(timeout=1200) for proc in procs]
    for proc, (_, err) in zip(procs, outputs):
        assert proc.returncode == 0, err[-3000:]
    line = next(l for l in outputs[0][0].splitlines() if l.startswith("RESULT "))
    result = json.loads(line[len("RESULT ") :])
    assert result["processes"] == 2 and result["runs"] == 5 and result["indices"] == [0, 1, 2, 3, 4], result
    assert result["param_diff"] < 1e-3, result  # the same runs, batched 3 + 3 instead of 5: last-bit differences
    differing = sum(a != b for a, b in zip(result["success"], [r["test"]["success_rate"] for r in one["results"]]))
    assert differing <= 2, result
    assert {"results.json", "results.csv", "best", "sweep.yaml"} <= set(result["files"]), result
    assert result["val_episodes"] == [4] * 5 and result["best"] is not None, result  # every process's runs validated
    assert not any("RESULT" in line for line in outputs[1][0].splitlines())  # only process 0 reports
