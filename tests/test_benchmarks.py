"""Smoke tests of the maintained scripts in ``benchmarks/``: each runs on tiny sizes on the CPU, so a script
that no longer matches the code it measures fails here rather than on a device call.

The numpy-runtime scripts share one pair of random-weight artifacts and take a few seconds each; the JAX
scripts compile a program each and are marked slow. ``gpu_suite.sh`` is checked with ``bash -n`` and by
recording every command it would run and parsing each with the real CLI parser.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
MAINTAINED = (
    "ab_runtime.py",
    "ab_valuation.py",
    "bench_host_jitter.py",
    "bench_scaling.py",
    "bench_sweep.py",
    "bench_train_throughput.py",
    "profile_runtime.py",
    "site_rollout_states.py",
    "gpu_suite.sh",
)


def run_script(*args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    environment = {**os.environ, "JAX_PLATFORMS": "cpu", "JAXNAV_COMPILE_CACHE": "off", **(env or {})}
    command = [sys.executable, *args] if args[0].endswith(".py") else list(args)
    result = subprocess.run(command, cwd=ROOT, env=environment, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{' '.join(args)} exited {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory) -> list[str]:
    from export.artifact import random_artifact

    root = tmp_path_factory.mktemp("artifacts")
    return [str(random_artifact(root / name, candidate_set=name)) for name in ("husky_lattice", "holonomic81")]


def test_every_maintained_script_is_tested_here():
    """A script added to ``benchmarks/`` needs a smoke test in this file (the two kernel scripts have theirs)."""
    others = {"RESULTS.md", "bench_fused_sarl.py", "check_wgmma_sarl.py"}
    present = {p.name for p in BENCH.iterdir() if p.is_file() and p.name not in others}
    assert present <= set(MAINTAINED), f"untested scripts in benchmarks/: {sorted(present - set(MAINTAINED))}"
    for name in MAINTAINED:
        assert (BENCH / name).is_file(), f"benchmarks/{name} is listed here but missing"


def test_ab_runtime_against_this_tree(artifacts, tmp_path):
    out = tmp_path / "ab.json"
    run_script("benchmarks/ab_runtime.py", str(ROOT), *artifacts, "--decisions", "20", "--out", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [r["candidate_set"] for r in rows] == ["lattice", "crowdnav"]
    for row in rows:  # the same code on both sides: same decisions, same scores
        assert row["max_relative_score_difference"] < 1e-6
        assert row["base"]["p50_ms"] > 0 and row["new"]["p50_ms"] > 0


def test_ab_valuation(artifacts, tmp_path):
    out = tmp_path / "valuation.json"
    run_script("benchmarks/ab_valuation.py", *artifacts, "--decisions", "16", "--clutter", "12", "--out", str(out))
    result = json.loads(out.read_text())
    assert len(result["rows"]) == 2


def test_profile_runtime_times_every_part(artifacts, tmp_path):
    out = tmp_path / "profile.json"
    result = run_script("benchmarks/profile_runtime.py", artifacts[0], "--decisions", "20", "--out", str(out))
    row = json.loads(out.read_text())["rows"][0]
    assert row["p50_ms"] > 0 and row["products_us"] > 0
    if "not timed" not in result.stderr:  # the runtime's internal step names as the script knows them
        assert {"network", "admissible", "clutter distances", "features"} <= set(row["parts_us"])


def test_bench_host_jitter(artifacts, tmp_path):
    out = tmp_path / "jitter.json"
    run_script("benchmarks/bench_host_jitter.py", "--artifact", artifacts[0], "--repeats", "300", "--out", str(out))
    assert out.is_file() and json.loads(out.read_text())


def test_gpu_suite_parses_and_every_command_is_accepted(tmp_path):
    """``bash -n``, then every part of the suite with its commands replaced by a recorder: each ``part`` the script
    names runs once and records its command, each recorded ``jaxnav`` command must parse with the real CLI parser
    (an option removed from the CLI fails here), the PPO config must exist."""
    subprocess.run(["bash", "-n", str(BENCH / "gpu_suite.sh")], check=True)
    script = (BENCH / "gpu_suite.sh").read_text()
    parts = re.findall(r"^    (\w+)\)", script, re.M)  # run_part's cases
    steps = re.findall(r"^\s*(?:\w+=\S+\s+)*part (\w+) ", script, re.M)  # `[VAR=value ...] part NAME SECONDS ...`
    assert {"crowdnav", "site", "policy", "ppo", "lab", "train"} <= set(parts) and len(steps) > len(parts), (
        parts,
        steps,
    )
    log = tmp_path / "commands.jsonl"
    recorder = tmp_path / "record.py"
    recorder.write_text(
        "import json, sys\nwith open(sys.argv[1], 'a') as f:\n    f.write(json.dumps(sys.argv[2:]) + '\\n')\n"
    )
    record = f"{shlex.quote(sys.executable)} {shlex.quote(str(recorder))} {shlex.quote(str(log))}"
    result = run_script(
        "bash",
        str(BENCH / "gpu_suite.sh"),
        str(tmp_path / "out"),
        *parts,
        env={"JAXNAV": f"{record} jaxnav", "PPO": f"{record} ppo", "TRAIN_THROUGHPUT": f"{record} train_throughput"},
    )
    assert "unknown part" not in result.stderr
    commands = [json.loads(line) for line in log.read_text().splitlines()]
    assert [line[4:] for line in result.stdout.splitlines() if line.startswith("=== ")] == steps
    assert len(commands) == len(steps), commands

    from jaxnav.cli import build_parser

    parser = build_parser()
    for command in commands:
        if command[0] == "ppo":
            config = command[command.index("--config") + 1]
            assert (ROOT / config).is_file() and "--out" in command
        elif command[0] == "train_throughput":
            sys.path.insert(0, str(BENCH))
            import bench_train_throughput

            bench_train_throughput.parser().parse_intermixed_args(command[1:])
        else:
            assert command[0] == "jaxnav"
            parser.parse_args(command[1:])
    backends = [c for c in commands if "--value-backends" in c]
    assert backends and backends[0][backends[0].index("--value-backends") + 1 :][:2] == ["xla", "wgmma"]
    bad = subprocess.run(
        ["bash", str(BENCH / "gpu_suite.sh"), str(tmp_path / "out"), "no_such_part"],
        capture_output=True,
        text=True,
        env={**os.environ, "JAXNAV": record},
    )
    assert "unknown part no_such_part" in bad.stderr


@pytest.mark.slow
def test_bench_scaling_one_device(tmp_path):
    out = tmp_path / "scaling.json"
    run_script(
        "benchmarks/bench_scaling.py",
        "--devices",
        "1",
        "--envs-per-device",
        "2",
        "--updates",
        "1",
        "--iterations",
        "1",
        "--out",
        str(out),
    )
    (row,) = json.loads(out.read_text())["rows"]
    assert row["devices"] == 1 and row["efficiency"] == pytest.approx(1.0)


@pytest.mark.slow
def test_bench_sweep_one_stage(tmp_path):
    out = tmp_path / "sweep.json"
    run_script(
        "benchmarks/bench_sweep.py",
        "curriculum_quick",
        "--stage",
        "generic",
        "--runs",
        "1",
        "--iterations",
        "1",
        "--json",
        str(out),
    )
    (stage,) = json.loads(out.read_text())["stages"]
    assert stage["stage"] == "generic" and [r["runs"] for r in stage["rows"]] == [1]


@pytest.mark.slow
def test_bench_train_throughput_against_bench_env(tmp_path):
    out = tmp_path / "throughput.json"
    result = run_script(
        "benchmarks/bench_train_throughput.py",
        "curriculum_quick",
        "--stage",
        "generic",
        "--batch-sizes",
        "8",
        "--iterations",
        "1",
        "--json",
        str(out),
        "rl.rollout_steps=4",
        "rl.updates_per_iteration=2",
        "rl.batch_size=8",
    )
    (row,) = json.loads(out.read_text())["rows"]
    assert row["batch"] == 8 and row["rollout_steps"] == 4
    assert row["train_steps_per_second"] > 0 and row["bench_env_steps_per_second"] > 0
    assert row["ratio_to_bench_env"] == pytest.approx(row["train_steps_per_second"] / row["bench_env_steps_per_second"])
    assert "| 8 |" in result.stdout


@pytest.mark.slow
def test_site_rollout_states_dump_and_compare(tmp_path):
    dump = tmp_path / "a.npz"
    run_script("benchmarks/site_rollout_states.py", str(dump), "--batch", "2", "--steps", "2")
    leaves = dict(np.load(dump))
    assert leaves["rewards"].size == 2 * 2  # batch x steps
    same = run_script("benchmarks/site_rollout_states.py", "--compare", str(dump), str(dump)).stdout
    assert f"{len(leaves)} leaves, 0 differ" in same
    changed = {**leaves, "rewards": leaves["rewards"] + 1}
    np.savez(tmp_path / "b.npz", **changed)
    differ = subprocess.run(
        [sys.executable, "benchmarks/site_rollout_states.py", "--compare", str(dump), str(tmp_path / "b.npz")],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert differ.returncode == 1 and "rewards: max abs difference 1" in differ.stdout
