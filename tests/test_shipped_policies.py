"""The policies shipped in export/policies: each run directory loads as a trained run, its artifact loads in the
numpy runtime and plans, and the two carry the same weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

POLICIES = Path(__file__).resolve().parents[1] / "export" / "policies"
SHIPPED = sorted(p.name for p in POLICIES.iterdir() if (p / "run" / "config.yaml").is_file())


def test_a_policy_is_shipped():
    assert "vanilla_seed0" in SHIPPED


@pytest.mark.parametrize("name", SHIPPED)
def test_the_artifact_loads_verified_and_plans_a_command_within_the_limits(name):
    from export.runtime import load_artifact

    rt = load_artifact(POLICIES / name / "artifact")  # the manifest's and the weights' digests are checked
    robot = dict(position=(0.0, 0.0), goal=(5.0, 0.0), heading=0.0, speed=0.3, omega=0.0, velocity=(0.3, 0.0))
    workers = dict(positions=[[2.0, 1.0]], velocities=[[0.0, -0.5]], radii=[0.3])
    command = rt.plan(robot, workers).command
    assert np.all(np.isfinite(command)) and abs(command[0]) <= rt.config.limits["max_speed"] * (1 + 1e-6)


@pytest.mark.parametrize("name", SHIPPED)
def test_the_run_records_its_test_and_provenance(name):
    run = POLICIES / name / "run"
    results = json.loads((run / "results.json").read_text())
    provenance = json.loads((run / "provenance.json").read_text())
    assert results["test"]["episodes"] >= 500 and results["seed"] == provenance["seed"]
    assert {"commit", "device", "date", "command"} <= set(provenance)


@pytest.mark.parametrize("name", SHIPPED)
def test_the_artifact_holds_the_runs_weights(name, tmp_path):
    """Exporting the shipped run again gives the shipped artifact's weights bit for bit."""
    from safetensors.numpy import load_file

    from export.artifact import export_run

    export_run(POLICIES / name / "run", tmp_path / "artifact")
    fresh = load_file(tmp_path / "artifact" / "weights.safetensors")
    shipped = load_file(POLICIES / name / "artifact" / "weights.safetensors")
    assert fresh.keys() == shipped.keys()
    for key in fresh:
        np.testing.assert_array_equal(fresh[key], shipped[key])


def test_eval_lab_runs_the_shipped_vanilla_policy_unless_given_another(monkeypatch):
    from eval import lab
    from jaxnav.cli import main, shipped_policy

    seen = []

    def run_job(methods, runs, **kwargs):
        seen.append(runs["vanilla"])
        raise ValueError("stop here")  # the CLI turns it into exit status 2

    monkeypatch.setattr(lab, "run_job", run_job)
    assert main(["eval", "lab", "--methods", "dwa", "vanilla"]) == 2
    assert main(["eval", "lab", "--methods", "dwa", "vanilla", "--vanilla", "elsewhere"]) == 2
    assert main(["eval", "lab", "--methods", "dwa"]) == 2
    assert seen == [str(POLICIES / "vanilla_seed0" / "run"), ["elsewhere"], None]
    assert shipped_policy("contextual") is None
