"""Tests for eval.failures: one cause per failed episode, the tables, the report files, the CLI flag.

Hand-built episodes come from :mod:`tests.test_metrics` (same ``(3, 20, 2)`` batches, so its jitted
metrics program is reused); the report is written from a synthetic :class:`eval.lab.LabResults` on the
layouts of :mod:`tests.test_report` (no rollout), and, marked slow, from a tiny real DWA lab run.
"""

import json

import jax
import numpy as np
import pytest

from envs.crowdnav import COLLISION, REACH_GOAL, TIMEOUT
from envs.site import ACCOMPANY, ACCOMPANY_FAILED, CLUTTER_COLLISION
from eval import failures, lab, metrics
from eval.steplog import StepLog
from tests.test_metrics import EMPTY, METRICS, R_ROBOT, R_WORKER, THRESHOLDS, batch, episode, line, still

CAUSE = {name: i for i, name in enumerate(failures.FAILURE_CAUSES)}


def _target_at(gap, last, k=4):
    """Accompany: the robot stands, the target (worker 0) stands at surface gap ``gap``."""
    return episode(still(k), workers=[[0.0, gap + R_ROBOT + R_WORKER]], task=ACCOMPANY, last=last)


EPISODES = {
    "success": episode(line((0, 0), (1, 0), 8), last=REACH_GOAL, goal=(2, 0)),
    "clutter_contact": episode(line((0, 0), (0, 0.6), 1), last=CLUTTER_COLLISION),
    "worker_contact_moving": episode(line((0, 0), (1.0, 0), 1), workers=[[1.0, 0.0]], last=COLLISION),
    "worker_contact_stationary": episode(still(1), workers=[[0.9, 0.0]], worker_velocity=[-0.5, 0.0], last=COLLISION),
    "lost_target": _target_at(4.5, ACCOMPANY_FAILED),
    "accompany_out_of_band": _target_at(2.0, ACCOMPANY_FAILED),
    "deadlock": episode(still(20), last=TIMEOUT),  # 5 s standing, nothing in reach
    # 5 s standing 0.2 m from a worker: not a deadlock (something is in reach), but stuck
    "stalled": episode(still(20), workers=[[0.0, 0.2 + R_ROBOT + R_WORKER]], worker_heading=-np.pi / 2, last=TIMEOUT),
    "timeout_moving": episode(line((0, 0), (0.5, 0), 10), last=TIMEOUT),
    "invalid": EMPTY,
}


def _scored(names):
    """Metrics and the log of the episodes (names of ``EPISODES`` or episode dicts), scored 3 at a time (one
    compiled program)."""
    eps = [EPISODES[n] if isinstance(n, str) else n for n in names]
    parts = [batch(*eps[i : i + 3]) for i in range(0, len(eps), 3)]
    scored = [METRICS(p, THRESHOLDS) for p in parts]
    counts = [min(3, len(eps) - i) for i in range(0, len(eps), 3)]
    m = {k: np.concatenate([np.asarray(s[k])[:n] for s, n in zip(scored, counts)]) for k in scored[0]}
    log = StepLog(*(np.concatenate([np.asarray(x)[:n] for x, n in zip(f, counts)]) for f in zip(*parts)))
    return m, log


def test_every_cause_is_classified_and_counts_sum_to_the_failures():
    names = list(EPISODES)
    m, log = _scored(names)
    index = failures.classify(m, log)
    expected = [CAUSE.get(n, failures.NO_FAILURE) for n in names]
    np.testing.assert_array_equal(index, expected)
    valid = m["valid"].astype(bool)
    failed = valid & ~m["success"].astype(bool)
    assert sum(int(np.sum(index == i)) for i in range(len(failures.FAILURE_CAUSES))) == int(failed.sum())
    assert set(failures.CAUSE_DESCRIPTIONS) == set(failures.FAILURE_CAUSES)
    assert all(failures.CAUSE_DESCRIPTIONS[c] for c in failures.FAILURE_CAUSES)


def test_target_gap_and_lost_gap_argument():
    m, log = _scored(["lost_target", "accompany_out_of_band", "success"])
    np.testing.assert_allclose(failures.final_target_gap(log)[:2], [4.5, 2.0], atol=1e-5)
    assert failures.final_target_gap(log)[2] == np.inf  # no worker
    lost, band = CAUSE["lost_target"], CAUSE["accompany_out_of_band"]
    np.testing.assert_array_equal(failures.classify(m, log, lost_gap=5.0), [band, band, -1])
    np.testing.assert_array_equal(failures.classify(m, log, lost_gap=1.0), [lost, lost, -1])
    with pytest.raises(ValueError, match="deadlocked"):
        failures.classify({k: v for k, v in m.items() if k != "deadlocked"}, log)


def test_a_stop_near_a_worker_is_not_a_deadlock_timeout():
    """5 s standing by a worker is a stall, not a deadlock; 4.75 s standing in free space is neither."""
    near = episode(still(20), workers=[[0.0, 0.2 + R_ROBOT + R_WORKER]], worker_heading=-np.pi / 2, last=TIMEOUT)
    short = episode(still(19), last=TIMEOUT)
    m, log = _scored([near, short, "deadlock"])
    np.testing.assert_array_equal(
        failures.classify(m, log), [CAUSE["stalled"], CAUSE["timeout_moving"], CAUSE["deadlock"]]
    )


# ------------------------------------------------------------------------------------------------ lab results


def _synthetic_results(layouts, keep_logs=True):
    """2 cases x 2 seeds (tests.test_report.CASES): send [deadlock, success], accompany [stationary contact, lost]."""
    from tests.test_report import CASES

    names = ["deadlock", "success", "worker_contact_stationary", "lost_target"]
    eps = [EPISODES[n] for n in names]
    log = StepLog(**{f: np.stack([ep[f] for ep in eps]) for f in StepLog._fields})
    per_case, summary = lab.score_log(log, CASES, 2, THRESHOLDS, metrics.episode_metrics, metrics.summarize)
    return lab.LabResults(
        cases=CASES,
        methods=[{"name": "dwa", "label": "DWA", "info": {}}],
        seeds=2,
        seed=0,
        num_steps=20,
        metrics={"dwa": per_case},
        summary={"dwa": summary},
        timing={},
        notes=[],
        thresholds=THRESHOLDS,
        logs={"dwa": log} if keep_logs else None,
        layouts=layouts,
    )


@pytest.fixture(scope="module")
def layouts():
    from envs import site_layout as sl
    from tests.test_report import CASES, CONFIG

    params = sl.make_params(
        area_size=[20.0, 15.0],
        num_zones=3,
        zone_spacing=4.0,
        bench_distance_min=8.0,
        bench_distance_max=10.0,
        num_tall=3,
        num_low=3,
    )
    return jax.device_get(sl.generate_layouts(jax.random.key(0), len(CASES), params, CONFIG))


def _strict_json(path):
    def refuse(constant):
        raise ValueError(f"non-strict JSON constant {constant}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_failure_table_and_report_of_synthetic_results(layouts, tmp_path):
    results = _synthetic_results(layouts)
    table = failures.failure_table(results)["dwa"]
    assert list(table) == ["r_send", "r_accompany", "scenario1", "scenario2", "all"]
    assert table["r_send"]["causes"]["deadlock"] == 1 and table["r_send"]["failures"] == 1
    assert table["r_accompany"]["causes"] == {
        **{c: 0 for c in failures.FAILURE_CAUSES},
        "worker_contact_stationary": 1,
        "lost_target": 1,
    }
    assert table["all"]["episodes"] == 4 and table["all"]["failures"] == 3
    for entry in table.values():
        assert sum(entry["causes"].values()) == entry["failures"]
    line_ = failures.summary_line(failures.failure_table(results), "dwa", "DWA")
    assert line_.startswith("DWA: 3 of 4 episodes failed:") and "deadlock 1" in line_

    written = failures.write_failure_report(results, tmp_path, examples=1, gifs=False)
    payload = _strict_json(tmp_path / "failures.json")
    assert [c["name"] for c in payload["causes"]] == list(failures.FAILURE_CAUSES)
    assert payload["methods"]["dwa"]["counts"]["all"]["failures"] == 3
    example = payload["methods"]["dwa"]["examples"]["lost_target"]
    assert example == [
        {
            "method": "dwa",
            "case": "r_accompany",
            "seed_index": 1,
            "png": "examples/dwa__lost_target__r_accompany__seed1.png",
        }
    ]
    assert len(written["pngs"]) == 3 and not written["gifs"]
    assert all(p.is_file() and p.stat().st_size > 0 for p in written["pngs"])
    md = (tmp_path / "failures.md").read_text()
    assert "| **all** | 4 | 3 |" in md and "examples/dwa__deadlock__r_send__seed0.png" in md


def test_failure_report_needs_the_logs(layouts, tmp_path):
    results = _synthetic_results(layouts, keep_logs=False)
    with pytest.raises(ValueError, match="keep_logs=True"):
        failures.write_failure_report(results, tmp_path)
    with pytest.raises(ValueError, match="keep_logs=True"):
        failures.failure_table(results)


@pytest.mark.slow
def test_failure_report_of_a_tiny_dwa_lab_run(tmp_path):
    from eval import site_rollout as sr
    from tests.test_lab import ENV, TINY_CASES

    setup = lab.build_cases(ENV, TINY_CASES, num_steps=12)
    results = lab.run_lab([sr.dwa_method(ENV)], setup=setup, seeds=2, keep_logs=True)
    written = failures.write_failure_report(results, tmp_path, examples=1, gifs=True)
    payload = _strict_json(tmp_path / "failures.json")
    counts = payload["methods"]["dwa"]["counts"]
    m = {k: np.concatenate([results.metrics["dwa"][c.name][k] for c in TINY_CASES]) for k in ("valid", "success")}
    assert counts["all"]["failures"] == int(np.sum(m["valid"] & ~m["success"]))
    assert sum(counts["all"]["causes"].values()) == counts["all"]["failures"]
    assert counts["all"]["failures"] > 0  # 12 steps (3 s) is too short to arrive: timeouts at least
    assert (tmp_path / "failures.md").is_file()
    assert written["pngs"] and len(written["gifs"]) == len(written["pngs"])
    assert all(p.is_file() for p in written["pngs"] + list(written["gifs"]))


def test_cli_failures_flag_keeps_the_logs_and_writes_the_report(layouts, tmp_path, monkeypatch, capsys):
    from jaxnav.cli import main

    seen = {}
    results = _synthetic_results(layouts)
    results.phases = dict(programs=1, compile_workers=1, build_cases_s=0.0, compile_wall_s=0.0, load_methods_s=0.0)
    results.timing = {"dwa": {"episodes": 4, "num_steps": 20, "compile_s": 0.0, "run_s": 0.0, "episodes_per_s": 1.0}}

    def run_job(methods, runs, **kwargs):
        seen.update(kwargs)
        return results

    monkeypatch.setattr(lab, "run_job", run_job)
    out = tmp_path / "failures"
    assert main(["eval", "lab", "--methods", "dwa", "--seeds", "2", "--failures", str(out)]) == 0
    assert seen["keep_logs"] is True
    printed = capsys.readouterr().out
    assert "failures DWA: 3 of 4 episodes failed:" in printed and "deadlock 1" in printed
    assert (out / "failures.md").is_file() and _strict_json(out / "failures.json")["methods"]["dwa"]
