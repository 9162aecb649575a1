"""The command line: help, a small eval with overrides and JSON provenance, bench env, bad input."""

import json

import pytest

from jaxnav.cli import build_parser, main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    out = capsys.readouterr().out
    for name in ("quickstart", "eval", "bench"):
        assert name in out


def test_eval_with_overrides_writes_provenance(tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["eval", "--episodes", "8", "env.params.num_humans=2", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["summary"]["episodes"] == 8
    assert result["config"]["env"]["params"]["num_humans"] == 2
    assert {"commit", "device", "jax", "date"} <= set(result["provenance"])
    assert result["phase"] == "test"


def test_bench_env_runs(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "env", "--batch-sizes", "2", "--steps", "3", "--repeats", "1", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["batch"] == 2 and rows[0]["steps_per_second"] > 0


def test_bad_input_gives_clear_errors(capsys):
    assert main(["eval", "env.params.human_radius=-1", "--episodes", "2"]) == 2
    assert "human_radius" in capsys.readouterr().err
    assert main(["eval", "--config", "no_such_preset"]) == 2
    assert "presets" in capsys.readouterr().err
    assert main(["eval", "env.params.num_humans"]) == 2


def test_train_and_eval_reject_bad_input(tmp_path, capsys):
    assert main(["train", "sarl_crowdnav", "rl.learning_rat=0.1", "--out", str(tmp_path / "run")]) == 2
    assert "learning_rat" in capsys.readouterr().err
    assert main(["train", "--resume", "--out", str(tmp_path / "missing")]) == 2
    assert "cannot resume" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["eval", str(tmp_path / "empty")]) == 2
    assert "not a training run" in capsys.readouterr().err


def test_bench_policy_runs(tmp_path):
    out = tmp_path / "policy.json"
    assert (
        main(
            [
                "bench",
                "policy",
                "--batch-sizes",
                "2",
                "--inner",
                "1",
                "--repeats",
                "1",
                "--variants",
                "holonomic81_privileged",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["candidates"] == 81 and rows[0]["decisions_per_second"] > 0
    assert rows[0]["value_backend"] == "xla" and rows[0]["backend_config"] is None
    with pytest.raises(SystemExit):  # the choices are the registry's names
        main(["bench", "policy", "--value-backends", "fused"])


@pytest.mark.slow
def test_site_bench_and_episode_render_run(tmp_path):
    from jaxnav import ranking

    out = tmp_path / "site.json"
    assert (
        main(
            [
                "bench",
                "env",
                "--scenario",
                "site",
                "--batch-sizes",
                "2",
                "--steps",
                "2",
                "--repeats",
                "1",
                "--workers",
                "2",
                "--pool-size",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["batch"] == 2 and rows[0]["steps_per_second"] > 0
    assert rows[0]["ranking"] == ranking.default_method()
    gif = tmp_path / "episode.gif"
    assert main(["render", "episode", "--out", str(gif), "--steps", "8", "--stride", "4", "--workers", "2"]) == 0
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")


def test_quickstart_runs_its_steps_through_the_real_parser(tmp_path, monkeypatch, capsys):
    """Every quickstart step is parsed like a typed command (so a new option of a subcommand gets its default
    instead of breaking the quickstart); the heavy steps are replaced by recorders, the export by a small artifact."""
    from export.artifact import random_artifact
    from jaxnav import cli

    seen = {}

    def recorder(name, action=None):
        def run(args):
            seen[name] = args
            if action:
                action(args)
            return 0

        return run

    monkeypatch.setattr(cli, "cmd_train", recorder("train"))
    monkeypatch.setattr(cli, "cmd_eval", recorder("eval"))
    monkeypatch.setattr(cli, "cmd_export", recorder("export", lambda a: random_artifact(a.out, "holonomic81")))
    monkeypatch.setattr(cli, "cmd_bench_policy", recorder("bench_policy"))
    assert main(["quickstart", "--out", str(tmp_path)]) == 0
    assert seen["train"].config == "sarl_quickstart" and seen["train"].out == str(tmp_path / "sarl")
    assert seen["eval"].policy == "orca" and seen["eval"].target is None
    assert seen["export"].run_dir == str(tmp_path / "sarl") and not seen["export"].onnx
    bench = seen["bench_policy"]
    assert bench.batch_sizes == [1, 256] and bench.value_backends == ["xla"] and bench.dtypes == ["float32"]
    assert "runtime command" in capsys.readouterr().out
