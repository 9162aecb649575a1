"""Tests for eval.report: every report artifact is written and parses back (synthetic StepLogs, no rollout)."""

import csv
import json

import jax
import numpy as np
import pytest

from envs import site
from envs import site_layout as sl
from eval import lab, metrics, report
from eval.steplog import StepLog

CONFIG = sl.SiteLayoutConfig(
    grid_resolution=0.25,
    max_area=(20.0, 15.0),
    random_wall_side=False,
    max_zones=3,
    tall_slots=(1, 1, 1, 1, 1),
    low_slots=(1, 1, 1, 1, 1),
)
CASES = (
    lab.LabCase("r_send", 1, "send", "synthetic send", 1, 2, {"stop_and_go": 1}),
    lab.LabCase("r_accompany", 2, "accompany", "synthetic accompany", 2, 2, {"pacing": 1}),
)
SEEDS, T, N = 2, 10, 2


def synthetic_log(speed: float, final: int) -> StepLog:
    """Robots driving straight at ``speed`` past two standing workers; every episode ends with ``final``."""
    e = len(CASES) * SEEDS
    steps = np.array([T, T - 2, T, T - 3])
    active = np.arange(T)[None] < steps[:, None]
    t = np.arange(T + 1) * 0.25
    x = np.broadcast_to(2.0 + speed * t, (e, T + 1))
    pos = np.stack([x, np.full_like(x, 5.0)], -1).astype(np.float32)
    workers = np.broadcast_to(np.array([[4.0, 6.5], [6.0, 3.0]], np.float32), (e, T, N, 2))
    outcome = np.zeros((e, T), np.int32)
    outcome[np.arange(e), steps - 1] = final
    ones = np.ones((e, T), np.float32)
    return StepLog(
        active=active,
        time=np.broadcast_to(t[:T], (e, T)).astype(np.float32),
        dt=np.full(e, 0.25, np.float32),
        outcome=outcome,
        task=np.repeat([site.SEND, site.ACCOMPANY], SEEDS).astype(np.int32),
        robot_position=pos[:, :T],
        next_robot_position=pos[:, 1:],
        robot_heading=0 * ones,
        robot_velocity=np.stack([speed * ones, 0 * ones], -1),
        robot_speed=speed * ones,
        robot_omega=0 * ones,
        robot_radius=np.full(e, 0.6, np.float32),
        goal=np.broadcast_to([8.0, 5.0], (e, T, 2)).astype(np.float32),
        worker_position=workers,
        worker_velocity=np.zeros((e, T, N, 2), np.float32),
        worker_radius=np.full((e, T, N), 0.3, np.float32),
        worker_heading=np.zeros((e, T, N), np.float32),
        worker_goal=workers,
        worker_v_pref=np.zeros((e, T, N), np.float32),
        worker_mask=np.ones((e, T, N), bool),
        brake_only=np.zeros((e, T), bool),
        clutter_clearance=np.full((e, T), 2.0, np.float32),
    )


@pytest.fixture(scope="module")
def layouts():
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


def make_results(layouts, kind="lab", keep_logs=True):
    logs = {"dwa": synthetic_log(0.5, site.REACH_GOAL), "contextual": synthetic_log(0.8, site.COLLISION)}
    thresholds = metrics.make_thresholds()
    per_method, summary = {}, {}
    for name, log in logs.items():
        per_method[name], summary[name] = lab.score_log(
            log, CASES, SEEDS, thresholds, metrics.episode_metrics, metrics.summarize
        )
    if kind == "crowdnav":
        for name in summary:
            flat = lab._pool(list(per_method[name].values()))
            summary[name] = {"all": {**summary[name]["all"], **lab._crowdnav_columns(flat, 25.0)}}
    methods = [
        {"name": "dwa", "label": "DWA", "info": {"planner": "dwa"}},
        {"name": "contextual", "label": "DWA+SARL (Contextual)", "info": {"run": "synthetic"}},
    ]
    timing = {n: {"episodes": 4, "num_steps": T, "compile_s": 1.0, "run_s": 0.1, "episodes_per_s": 40.0} for n in logs}
    return lab.LabResults(
        cases=CASES if kind == "lab" else (),
        methods=methods,
        seeds=SEEDS,
        seed=0,
        num_steps=T,
        metrics=per_method,
        summary=summary,
        timing=timing,
        notes=["vanilla: left out (test)"],
        thresholds=thresholds,
        logs=logs if keep_logs else None,
        layouts=layouts,
        kind=kind,
    )


@pytest.mark.slow
def test_lab_report_is_written_and_parses_back(layouts, tmp_path):
    results = make_results(layouts)
    written = report.write_report(results, tmp_path, gif_methods=["dwa"])
    for name in ("report.md", "results.json", "table_I.csv", "table_II.csv", "cases.csv", "bars_I.png", "bars_II.png"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    assert [p.name for p in written["trajectories"]] == ["r_send__seed0.png", "r_accompany__seed0.png"]
    assert [p.name for p in written["gifs"]] == ["dwa__r_send__seed0.gif", "dwa__r_accompany__seed0.gif"]
    assert all(p.stat().st_size > 0 for p in written["gifs"] + written["trajectories"])

    payload = report.load_report(tmp_path)
    json.loads((tmp_path / "results.json").read_text())  # strict JSON (no NaN)
    assert payload["seeds_per_case"] == SEEDS and [c["name"] for c in payload["cases"]] == ["r_send", "r_accompany"]
    assert {"commit", "device", "jax"} <= set(payload["provenance"])
    assert payload["summary"]["dwa"]["all"]["success"]["value"] == pytest.approx(1.0)
    assert payload["summary"]["contextual"]["all"]["collision"]["value"] == pytest.approx(1.0)
    assert payload["thresholds"]["discomfort_gap"] == pytest.approx(0.2)
    assert "vanilla: left out (test)" in payload["notes"]

    rows = list(csv.reader((tmp_path / "table_II.csv").open()))
    assert rows[0][:3] == ["method", "label", "success_value"] and [r[0] for r in rows[1:]] == ["dwa", "contextual"]
    assert float(rows[1][2]) == pytest.approx(1.0) and float(rows[1][rows[0].index("paper_success")]) == 0.83
    cases = list(csv.reader((tmp_path / "cases.csv").open()))
    assert {r[0] for r in cases[1:]} >= {"all", "scenario1", "scenario2", "r_send", "r_accompany"}
    text = (tmp_path / "report.md").read_text()
    assert "Table I" in text and "Table II" in text and "0.83 / 0.05 / 0.95 / 29.40" in text
    assert "1.00 [" in text  # values carry their intervals


def test_report_without_logs_notes_the_skipped_figures(layouts, tmp_path):
    written = report.write_report(make_results(layouts, keep_logs=False), tmp_path)
    assert "trajectories" not in written and "gifs" not in written
    assert any("skipped" in n for n in report.load_report(tmp_path)["notes"])
    with pytest.raises(ValueError, match="case index"):
        report.write_report(make_results(layouts), tmp_path, trajectory_cases=[5])


def test_crowdnav_report(layouts, tmp_path):
    report.write_report(make_results(layouts, kind="crowdnav"), tmp_path)
    rows = list(csv.reader((tmp_path / "table_crowdnav.csv").open()))
    assert "danger_frequency_value" in rows[0] and "min_gap_in_danger_value" in rows[0]
    assert (tmp_path / "bars_crowdnav.png").is_file()
    assert report.load_report(tmp_path)["kind"] == "crowdnav"


def test_load_report_and_format_errors(tmp_path):
    with pytest.raises(ValueError, match="holds no report"):
        report.load_report(tmp_path)
    assert lab.format_value({"value": 0.5, "low": 0.25, "high": 0.75}) == "0.50 [0.25, 0.75]"
    assert lab.format_value({"value": float("nan"), "low": None, "high": None}) == "-"
    assert lab.format_value(None) == "-"
