"""Why episodes fail: every failed lab episode gets one cause, counted per method, case and scenario.

The headline rates (success, collision, timeout) say how often a method fails, not why; a collision
while driving, a worker walking into a standing robot, a lost accompany target and a robot standing
still in free space for the whole horizon call for different fixes. :func:`classify` maps each valid,
non-successful episode to exactly one of :data:`FAILURE_CAUSES` from its outcome and the metrics of
:mod:`eval.metrics` (``worker_collision_moving`` / ``_stationary``, ``deadlocked``; METRICS.md), plus the
final target gap read from the log. :func:`failure_table` counts them; :func:`write_failure_report`
writes ``failures.md``, ``failures.json`` and, for the first episodes of every (method, cause), a
trajectory PNG and a GIF. Everything needs the logs (``run_lab(..., keep_logs=True)``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from eval import lab
from eval.steplog import StepLog

CLUTTER_CONTACT = "clutter collision: the robot touched site clutter (walls, benches, formwork, stacks)"
WORKER_CONTACT_MOVING = "worker collision with the robot driving (abs(v) >= freeze_speed at contact)"
WORKER_CONTACT_STATIONARY = "worker collision with the robot standing (abs(v) < freeze_speed): a worker walked into it"
LOST_TARGET = "accompany failed with the target's gap above accompany_lost_gap at the end: the target was lost"
ACCOMPANY_OUT_OF_BAND = "accompany failed otherwise: the walk ended with too little time in the follow band"
DEADLOCK = "timeout in an episode with a deadlock (standing still >= deadlock_min_duration, nothing in reach)"
STALLED = (
    "timeout without a deadlock, but standing still >= deadlock_min_duration with clutter or a worker within reach: "
    "stuck against an obstacle"
)
TIMEOUT_MOVING = "timeout otherwise: the robot kept moving (or stopped only briefly) but never arrived"

FAILURE_CAUSES = (
    "clutter_contact",
    "worker_contact_moving",
    "worker_contact_stationary",
    "lost_target",
    "accompany_out_of_band",
    "deadlock",
    "stalled",
    "timeout_moving",
)
CAUSE_DESCRIPTIONS = dict(
    zip(
        FAILURE_CAUSES,
        (
            CLUTTER_CONTACT,
            WORKER_CONTACT_MOVING,
            WORKER_CONTACT_STATIONARY,
            LOST_TARGET,
            ACCOMPANY_OUT_OF_BAND,
            DEADLOCK,
            STALLED,
            TIMEOUT_MOVING,
        ),
    )
)
NO_FAILURE = -1  # success or invalid (empty) episode
DEFAULT_LOST_GAP = 4.0  # envs.site.SiteParams.accompany_lost_gap's default
_NEEDED = (
    "valid",
    "success",
    "clutter_collision",
    "worker_collision",
    "worker_collision_moving",
    "accompany_failed",
    "timeout",
    "deadlocked",
)


def _host_log(log: StepLog) -> StepLog:
    return StepLog(*(np.asarray(x) for x in log))


def final_target_gap(log: StepLog) -> np.ndarray:
    """Surface gap ``(E,)`` from the robot to worker 0 (the accompany target) after each episode's last step.

    As the env's accompany test: the robot after the step, the target moved by its velocity over ``dt``,
    minus both radii. ``+inf`` where the episode is empty or worker 0 is absent at its last step.
    """
    log = _host_log(log)
    episodes = log.active.shape[0]
    steps = log.active.astype(bool).sum(axis=1)
    if log.worker_position.shape[2] == 0:
        return np.full(episodes, np.inf)
    e, last = np.arange(episodes), np.maximum(steps - 1, 0)
    robot = log.next_robot_position[e, last].astype(np.float64)
    target = log.worker_position[e, last, 0] + log.worker_velocity[e, last, 0] * log.dt[:, None]
    gap = np.linalg.norm(target - robot, axis=-1) - log.robot_radius - log.worker_radius[e, last, 0]
    present = (steps > 0) & log.worker_mask[e, last, 0].astype(bool)
    return np.where(present, gap, np.inf)


def longest_stop(log: StepLog, freeze_speed: float = 0.05) -> np.ndarray:
    """Seconds ``(E,)`` of each episode's longest run of active steps with ``abs(robot_speed) < freeze_speed``."""
    still = np.asarray(log.active) & (np.abs(np.asarray(log.robot_speed)) < freeze_speed)
    run = np.zeros(still.shape[0])
    best = np.zeros(still.shape[0])
    for t in range(still.shape[1]):
        run = np.where(still[:, t], run + 1, 0)
        best = np.maximum(best, run)
    return best * np.asarray(log.dt, np.float64)


def classify(
    metrics: Mapping, log: StepLog, lost_gap=DEFAULT_LOST_GAP, stall_duration: float = 5.0, freeze_speed: float = 0.05
) -> np.ndarray:
    """Cause index into :data:`FAILURE_CAUSES` of every episode ``(E,)``; :data:`NO_FAILURE` (-1) for a
    success or an invalid episode (host numpy).

    ``metrics``: :func:`eval.metrics.episode_metrics` of ``log``; ``lost_gap``: the accompany target counts
    as lost when its final gap (:func:`final_target_gap`) is above it (a scalar or one value per episode).
    A timeout without a deadlock is ``stalled`` where the robot stood still (``abs(v) < freeze_speed``) for
    ``stall_duration`` s or more (the thresholds' ``deadlock_min_duration`` and ``freeze_speed``): standing
    against clutter or by a worker, which the deadlock's "nothing in reach" excludes. The outcomes are exclusive
    (METRICS.md), so every valid failure gets exactly one cause.
    """
    missing = [k for k in _NEEDED if k not in metrics]
    if missing:
        raise ValueError(f"classify needs the metrics {missing} (eval.metrics.episode_metrics)")
    m = {k: np.asarray(metrics[k]).astype(bool) for k in _NEEDED}
    lost = final_target_gap(log) > np.asarray(lost_gap, np.float64)
    valid = m["valid"]
    cause = np.select(
        [
            ~valid | m["success"],
            m["clutter_collision"],
            m["worker_collision_moving"],
            m["worker_collision"],  # not moving at contact
            m["accompany_failed"] & lost,
            m["accompany_failed"],
            m["timeout"] & m["deadlocked"],
            m["timeout"] & (longest_stop(log, freeze_speed) >= stall_duration - 1e-6),
            m["timeout"],
        ],
        [NO_FAILURE, 0, 1, 2, 3, 4, 5, 6, 7],
        NO_FAILURE,
    )
    return cause.astype(np.int64)


# ------------------------------------------------------------------------------------------------ tables


def _require_logs(results: lab.LabResults) -> None:
    if results.kind != "lab":
        raise ValueError(f"failure reports are for lab results, got kind {results.kind!r}")
    if results.logs is None:
        raise ValueError("the failure report needs the episode logs: run the lab with keep_logs=True")


def _case_lost_gap(results: lab.LabResults, case, lost_gap) -> float:
    """``lost_gap`` if given, else the case's ``accompany_lost_gap`` override, the run's, or the default."""
    if lost_gap is not None:
        return float(lost_gap)
    overrides = dict((results.config or {}).get("site_overrides") or {})
    overrides.update(case.site or {})
    return float(overrides.get("accompany_lost_gap", DEFAULT_LOST_GAP))


def _method_metrics(results: lab.LabResults, name: str) -> dict:
    """The method's per-episode metrics, case-major ``(C*S,)``; recomputed from the log if a key is missing."""
    per_case = results.metrics.get(name, {})
    if per_case and all(all(k in per_case[c.name] for k in _NEEDED) for c in results.cases):
        return {k: np.concatenate([np.asarray(per_case[c.name][k]) for c in results.cases]) for k in _NEEDED}
    from eval import metrics as metrics_module

    thresholds = results.thresholds if isinstance(results.thresholds, metrics_module.MetricThresholds) else None
    return {k: np.asarray(v) for k, v in metrics_module.episode_metrics(results.logs[name], thresholds).items()}


def causes(results: lab.LabResults, method: str, lost_gap=None) -> np.ndarray:
    """:func:`classify` of one method's episodes as ``(cases, seeds)``. ``lost_gap``: see :func:`failure_table`."""
    _require_logs(results)
    if method not in results.logs:
        raise ValueError(f"no log of method {method!r}; logged: {sorted(results.logs)}")
    gaps = np.repeat([_case_lost_gap(results, c, lost_gap) for c in results.cases], results.seeds)
    index = classify(_method_metrics(results, method), results.logs[method], gaps)
    return index.reshape(len(results.cases), results.seeds)


def _count(index: np.ndarray, valid: np.ndarray) -> dict:
    counts = {cause: int(np.sum(index == i)) for i, cause in enumerate(FAILURE_CAUSES)}
    return {
        "episodes": int(valid.sum()),
        "failures": int(np.sum(index >= 0)),
        "causes": counts,
    }


def failure_table(results: lab.LabResults, lost_gap=None) -> dict:
    """``{method: {scope: {"episodes", "failures", "causes": {cause: count}}}}``.

    Scopes: every case name, ``scenario1`` / ``scenario2`` (pooled over their cases, when present) and
    ``all``. ``episodes`` counts valid episodes; ``failures`` = the valid non-successes = the sum of the
    cause counts. ``lost_gap``: the accompany target-lost gap (default: each case's
    ``accompany_lost_gap`` site override, else the run's, else 4.0 m, the site default).
    """
    _require_logs(results)
    out = {}
    for name in results.method_names():
        index = causes(results, name, lost_gap)
        valid = _method_metrics(results, name)["valid"].astype(bool).reshape(index.shape)
        table = {c.name: _count(index[i], valid[i]) for i, c in enumerate(results.cases)}
        for scenario in sorted({c.scenario for c in results.cases}):
            rows = [i for i, c in enumerate(results.cases) if c.scenario == scenario]
            table[f"scenario{scenario}"] = _count(index[rows], valid[rows])
        table["all"] = _count(index, valid)
        out[name] = table
    return out


def summary_line(table: Mapping, method: str, label: str | None = None) -> str:
    """One line: ``label: F of N episodes failed: cause k, ...`` (causes with a count, in order)."""
    entry = table[method]["all"]
    parts = [f"{cause} {k}" for cause, k in entry["causes"].items() if k]
    return f"{label or method}: {entry['failures']} of {entry['episodes']} episodes failed" + (
        ": " + ", ".join(parts) if parts else ""
    )


# ------------------------------------------------------------------------------------------------ figures


def failure_examples(results: lab.LabResults, examples: int = 3, lost_gap=None) -> dict:
    """``{method: {cause: [(case_index, seed_index), ...]}}``: the first ``examples`` episodes (case-major)."""
    out = {}
    for name in results.method_names():
        index = causes(results, name, lost_gap)
        out[name] = {
            cause: [tuple(int(v) for v in p) for p in np.argwhere(index == i)[: max(int(examples), 0)]]
            for i, cause in enumerate(FAILURE_CAUSES)
        }
    return out


def failure_trajectory(results: lab.LabResults, method: str, case_index: int, seed_index: int, cause: str, path):
    """One episode on its layout: the robot path coloured by time, worker paths, final positions, goal."""
    from matplotlib.collections import LineCollection

    from envs import render
    from envs import site_layout as sl
    from eval import report

    log = results.logs[method]
    e = case_index * results.seeds + seed_index
    robot, heading, workers, mask, code = report._episode_path(log, e)
    layout = sl.unbatch(results.layouts, case_index)
    width, height = (float(v) for v in np.asarray(layout.area_size))
    fig = report._figure((6.4, 6.4 * height / width + 0.9))
    ax = fig.add_subplot(1, 1, 1)
    render.draw_layout(ax, layout, legend=False, labels=False)
    trails = [workers[mask[:, k], k] for k in range(workers.shape[1]) if mask[:, k].any()]
    render.draw_agents(
        ax,
        robot=robot[-1],
        robot_heading=heading[-1],
        robot_radius=float(np.asarray(log.robot_radius[e])),
        workers=workers[-1],
        worker_radius=np.asarray(log.worker_radius[e, len(robot) - 2]),
        worker_mask=mask[-1],
        trajectories=trails,
    )
    dt = float(np.asarray(log.dt[e]))
    times = np.arange(len(robot) - 1) * dt
    if len(robot) > 1:
        segments = np.stack([robot[:-1], robot[1:]], axis=1)
        line = LineCollection(segments, cmap="viridis", linewidths=2.2, zorder=8)
        line.set_array(times)
        ax.add_collection(line)
        fig.colorbar(line, ax=ax, fraction=0.04, pad=0.02, label="time (s)")
    ax.plot(*robot[0], marker="o", color="black", markersize=5, zorder=9)
    ax.plot(*np.asarray(log.goal[e, len(robot) - 2]), marker="*", color="gold", markersize=12, zorder=10)
    label = {m["name"]: m["label"] for m in results.methods}[method]
    case = results.cases[case_index]
    ax.set_title(
        f"{label}, {case.name} seed {seed_index}\ncause {cause}, outcome {report._outcome_name(code)} "
        f"({len(robot) - 1} steps, {(len(robot) - 1) * dt:.1f} s)",
        fontsize=8,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


# ------------------------------------------------------------------------------------------------ report


def _markdown(results: lab.LabResults, table: dict, examples: dict, files: dict, lost_gap) -> str:
    labels = {m["name"]: m["label"] for m in results.methods}
    gap = "each case's `accompany_lost_gap` (default 4.0 m)" if lost_gap is None else f"{float(lost_gap)} m"
    lines = [
        "# Failure causes",
        "",
        f"{len(results.cases)} cases x {results.seeds} test seeds. Every valid episode that did not succeed has "
        f"exactly one cause (so the cause counts add up to *failures*); the target-lost gap is {gap}. "
        "Definitions: `eval/failures.py`, metrics in `eval/METRICS.md`.",
        "",
        "| cause | meaning |",
        "| --- | --- |",
    ]
    lines += [f"| `{c}` | {CAUSE_DESCRIPTIONS[c]} |" for c in FAILURE_CAUSES]
    head = "| scope | episodes | failures | " + " | ".join(FAILURE_CAUSES) + " |"
    rule = "| --- | ---: | ---: | " + " | ".join("---:" for _ in FAILURE_CAUSES) + " |"
    for name in results.method_names():
        lines += ["", f"## {labels[name]} (`{name}`)", "", head, rule]
        for scope, entry in table[name].items():
            shown = f"**{scope}**" if scope == "all" or scope.startswith("scenario") else scope
            counts = " | ".join(str(entry["causes"][c]) for c in FAILURE_CAUSES)
            lines.append(f"| {shown} | {entry['episodes']} | {entry['failures']} | {counts} |")
        picked = [(c, p) for c in FAILURE_CAUSES for p in examples[name][c]]
        if picked:
            lines += ["", "Examples:", ""]
            for cause, (i, s) in picked:
                entry = files[(name, cause, i, s)]
                links = ", ".join(f"[{kind}]({entry[kind]})" for kind in ("png", "gif") if kind in entry)
                lines.append(f"- `{cause}`: {results.cases[i].name} seed {s}: {links}")
    lines.append("")
    return "\n".join(lines)


def write_failure_report(
    results: lab.LabResults, out_dir, examples: int = 3, gifs: bool = True, lost_gap=None, gif_stride: int = 2
) -> dict:
    """Write ``failures.md``, ``failures.json`` and ``examples/<method>__<cause>__<case>__seed<i>.png`` (+ ``.gif``
    with ``gifs``) for the first ``examples`` episodes of every (method, cause) into ``out_dir``.

    Returns ``{"failures_md", "failures_json", "pngs", "gifs", "table"}``. ``ValueError`` without logs.
    """
    from eval import report

    _require_logs(results)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = failure_table(results, lost_gap)
    picks = failure_examples(results, examples, lost_gap)
    files, pngs, gif_paths = {}, [], []
    for name, per_cause in picks.items():
        for cause, episodes in per_cause.items():
            for i, s in episodes:
                stem = f"{name}__{cause}__{results.cases[i].name}__seed{s}"
                png = failure_trajectory(results, name, i, s, cause, out / "examples" / f"{stem}.png")
                pngs.append(png)
                entry = {"png": str(png.relative_to(out))}
                if gifs:
                    gif = report.episode_gif(results, name, i, s, out / "examples" / f"{stem}.gif", gif_stride)
                    gif_paths.append(gif)
                    entry["gif"] = str(Path(gif).relative_to(out))
                files[(name, cause, i, s)] = entry
    payload = {
        "causes": [{"name": c, "description": CAUSE_DESCRIPTIONS[c]} for c in FAILURE_CAUSES],
        "seeds_per_case": results.seeds,
        "cases": [c.name for c in results.cases],
        "lost_gap": lost_gap,
        "methods": {
            name: {
                "label": {m["name"]: m["label"] for m in results.methods}[name],
                "counts": table[name],
                "examples": {
                    cause: [
                        {"method": name, "case": results.cases[i].name, "seed_index": s, **files[(name, cause, i, s)]}
                        for i, s in picks[name][cause]
                    ]
                    for cause in FAILURE_CAUSES
                },
            }
            for name in results.method_names()
        },
    }
    (out / "failures.json").write_text(json.dumps(report.json_safe(payload), indent=2, allow_nan=False))
    (out / "failures.md").write_text(_markdown(results, table, picks, files, lost_gap))
    return {
        "failures_md": out / "failures.md",
        "failures_json": out / "failures.json",
        "pngs": pngs,
        "gifs": gif_paths,
        "table": table,
    }


__all__ = [
    "CAUSE_DESCRIPTIONS",
    "FAILURE_CAUSES",
    "NO_FAILURE",
    "causes",
    "classify",
    "failure_examples",
    "failure_table",
    "failure_trajectory",
    "final_target_gap",
    "summary_line",
    "write_failure_report",
]
