"""Evaluation metrics over batched per-step logs, one code path for every method (spec: ``eval/METRICS.md``).

:func:`episode_metrics` turns a :class:`eval.steplog.StepLog` ``(E, T, ...)`` into per-episode
``(E,)`` arrays, jittable (one per-episode function ``vmap``-ed over episodes, masks instead of
Python branches); :func:`summarize` aggregates them with 95% intervals (Wilson for rates,
bootstrap for means, :mod:`eval.stats`); :func:`crowdnav_table` gives CrowdNav's columns with
:func:`envs.episodes.crowdnav_summary`'s conventions. Every threshold is a traced field of
:class:`MetricThresholds`, so sweeping one does not recompile.

Conventions (details in METRICS.md): every distance to a worker is the **surface gap** (centre
distance minus both radii), taken as the minimum over the step's linear relative motion, exactly
as the environments' collision and danger tests; a worker is *near* when its gap is strictly below
a range; masked workers and inactive (padding) steps never count.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from numbers import Real
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.crowdnav import COLLISION, DANGER, REACH_GOAL
from envs.site import ACCOMPANY, ACCOMPANY_FAILED, CLUTTER_COLLISION, TASKS, approach_excess
from eval import stats
from eval.steplog import StepLog
from jaxnav import geometry

_DURATION_RTOL = 1e-6  # a run of k steps lasts k * dt; float32 rounding must not drop an exact-threshold freeze
_EPS = 1e-9


@struct.dataclass
class MetricThresholds:
    """Thresholds of the metrics (m, s, rad), traced. Defaults and their sources in METRICS.md.

    Distances are surface gaps; comparisons are strict (``<``, ``>``) unless a field says otherwise.
    """

    # freezing (socnav-metrics ref. section 3.3)
    freeze_speed: Any = 0.05  # m/s: |v| below it is "not moving"
    freeze_omega: Any = 0.1  # rad/s: |omega| below it is "not turning"
    freeze_min_duration: Any = 1.0  # s: a freeze lasts at least this (>=)
    freeze_worker_range: Any = 3.0  # m gap: a worker this close makes the stop human-induced
    # deadlock: standing still for long with nothing in reach that could block the next step
    deadlock_reach: Any = 0.25  # m: one step at the Husky's 1 m/s top speed and the 0.25 s step
    deadlock_min_duration: Any = 5.0  # s: a deadlock lasts at least this (>=); 20 steps of 0.25 s
    # proximity (CrowdNav; Hall zones as HuNav, on the surface gap)
    discomfort_gap: Any = 0.2  # m: CrowdNav's discomfort distance
    intimate_gap: Any = 0.45  # m: Hall's intimate zone
    personal_gap: Any = 1.2  # m: Hall's personal zone
    # collisions
    major_collision_speed: Any = 0.5  # m/s relative speed at contact: major when >= it
    # dangerous movements
    danger_range: Any = 1.0  # m gap: close range
    danger_approach_speed: Any = 0.5  # m/s of robot velocity toward the worker: a fast approach
    surprise_approach_speed: Any = 0.2  # m/s toward a worker who cannot see the robot
    worker_fov_half_angle: Any = math.pi / 2  # rad: outside it (strictly) the worker does not see the robot
    # abrupt movement
    abrupt_accel: Any = 1.5  # m/s^2: |change of the world velocity| / dt above it is abrupt
    # obstruction
    obstruction_horizon: Any = 2.0  # s of the worker's intended path at v_pref (clipped at its goal)
    # encounters and deliveries
    encounter_range: Any = 3.0  # m gap: a worker nearer than this is "encountered"
    reference_speed: Any = 1.0  # m/s: the robot's v_pref; delay = duration - path_length / this
    max_delay: Any = 10.0  # s: a comfortable delivery is delayed by at most this (<=)


THRESHOLD_NAMES = tuple(f.name for f in dataclasses.fields(MetricThresholds))
_POSITIVE = (
    "freeze_speed",
    "freeze_omega",
    "freeze_min_duration",
    "freeze_worker_range",
    "deadlock_reach",
    "deadlock_min_duration",
    "danger_range",
    "abrupt_accel",
    "obstruction_horizon",
    "encounter_range",
    "reference_speed",
)


def make_thresholds(**overrides: Any) -> MetricThresholds:
    """Defaults with ``overrides``, validated on the host (``ValueError`` naming the key), as float32 arrays."""
    unknown = sorted(set(overrides) - set(THRESHOLD_NAMES))
    if unknown:
        raise ValueError(f"unknown metric threshold(s) {unknown}; known: {list(THRESHOLD_NAMES)}")
    values = {}
    for name in THRESHOLD_NAMES:
        value = overrides.get(name, getattr(MetricThresholds, name))
        if isinstance(value, bool) or not isinstance(value, (Real, np.ndarray, jnp.ndarray)):
            raise ValueError(f"metric threshold {name} must be a real number, got {value!r}")
        array = np.asarray(value, np.float64)
        if array.shape != () or not np.isfinite(array):
            raise ValueError(f"metric threshold {name} must be a finite scalar, got {value!r}")
        if array < 0 or (name in _POSITIVE and array == 0):
            raise ValueError(
                f"metric threshold {name} must be {'> 0' if name in _POSITIVE else '>= 0'}, got {float(array)}"
            )
        values[name] = float(array)
    if values["worker_fov_half_angle"] > math.pi:
        raise ValueError(
            f"metric threshold worker_fov_half_angle must be in [0, pi], got {values['worker_fov_half_angle']}"
        )
    if values["intimate_gap"] > values["personal_gap"]:
        raise ValueError(
            f"metric thresholds need intimate_gap <= personal_gap, got {values['intimate_gap']} > "
            f"{values['personal_gap']}"
        )
    return MetricThresholds(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})


def thresholds_from_config(config: Mapping[str, Any] | None) -> MetricThresholds:
    """:func:`make_thresholds` from a mapping (a dict or an OmegaConf node) of threshold names to numbers."""
    if config is None:
        return make_thresholds()
    if not isinstance(config, Mapping) and not hasattr(config, "items"):
        raise ValueError(f"metric thresholds config must be a mapping, got {type(config).__name__}")
    return make_thresholds(**{str(k): v for k, v in config.items()})


# ---------------------------------------------------------------------------------------------- runs


def _runs(flags):
    """Maximal runs of True in ``flags (T,)``: ``(lengths (T,) per run slot, run id per step, number of runs)``.

    Run ``k`` (0-based, in time order) has length ``lengths[k]``; steps outside every run get id ``T``.
    """
    size = flags.shape[0]
    previous = jnp.concatenate([jnp.zeros((1,), bool), flags[:-1]])
    starts = flags & ~previous
    ids = jnp.where(flags, jnp.cumsum(starts) - 1, size)
    lengths = jax.ops.segment_sum(flags.astype(jnp.int32), ids, num_segments=size + 1)[:size]
    return lengths, ids, jnp.sum(starts)


def _run_hits(flags, ids, marks):
    """Per run slot: some step of the run has ``marks``."""
    size = flags.shape[0]
    return jax.ops.segment_sum((flags & marks).astype(jnp.int32), ids, num_segments=size + 1)[:size] > 0


def _worker_runs(flags, marks):
    """Runs of ``flags (T, N)`` per worker: ``(runs, runs without any marked step)``."""

    def one(f, m):
        lengths, ids, count = _runs(f)
        clean = (lengths > 0) & ~_run_hits(f, ids, m)
        return count, jnp.sum(clean)

    count, clean = jax.vmap(one, in_axes=1)(flags, marks)
    return jnp.sum(count), jnp.sum(clean)


def _mean_over(values, where):
    """Mean of ``values`` over ``where`` (NaN when empty)."""
    count = jnp.sum(where)
    return jnp.where(count > 0, jnp.sum(jnp.where(where, values, 0.0)) / jnp.maximum(count, 1), jnp.nan)


# ---------------------------------------------------------------------------------------------- metrics


def _episode(log: StepLog, th: MetricThresholds) -> dict:
    """The metrics of one episode (``log`` without its episode axis)."""
    f32 = jnp.float32
    active = log.active.astype(bool)
    size = active.shape[0]
    step_index = jnp.arange(size)
    dt = log.dt.astype(f32)
    task = log.task.astype(jnp.int32)
    steps = jnp.sum(active)
    valid = steps > 0
    last = jnp.maximum(steps - 1, 0)
    code = jnp.where(valid, log.outcome[last], 0)

    rp = log.robot_position.astype(f32)
    rv = log.robot_velocity.astype(f32)
    wp = log.worker_position.astype(f32)
    wv = log.worker_velocity.astype(f32)
    radius = log.robot_radius.astype(f32)
    radii = radius + log.worker_radius.astype(f32)  # (T, N)
    present = log.worker_mask.astype(bool) & active[:, None]  # (T, N)
    speed = log.robot_speed.astype(f32)
    omega = log.robot_omega.astype(f32)

    # surface gap, minimum over the step's linear relative motion (the envs' collision / danger test)
    rel_start = wp - rp[:, None]
    rel_end = wp + wv * dt - log.next_robot_position.astype(f32)[:, None]
    gap = jnp.where(present, geometry.point_segment_distance(jnp.zeros(2, f32), rel_start, rel_end) - radii, jnp.inf)
    step_gap = jnp.min(gap, axis=1, initial=jnp.inf)  # (T,), inf without a worker

    def fraction(flags):
        return jnp.where(valid, jnp.sum(flags & active) / jnp.maximum(steps, 1), jnp.nan)

    # outcomes (mutually exclusive; an episode the horizon cut short counts as a timeout, as crowdnav_summary)
    success = code == REACH_GOAL
    worker_collision = code == COLLISION
    clutter_collision = code == CLUTTER_COLLISION
    collision = worker_collision | clutter_collision
    accompany_failed = code == ACCOMPANY_FAILED
    timeout = valid & ~(success | collision | accompany_failed)

    # collision severity: relative speed at the final step (to the nearest worker, or the robot's speed for clutter)
    relative_speed = jnp.linalg.norm(rv[last][None] - wv[last], axis=-1)  # (N,)
    hit = jnp.argmin(gap[last])
    collision_speed = jnp.select(
        [worker_collision, clutter_collision], [relative_speed[hit], jnp.linalg.norm(rv[last])], jnp.nan
    )
    major = collision & (collision_speed >= th.major_collision_speed)

    # freezing: not moving, not at the goal, a worker near, not a commanded wait (accompany target standing)
    if wp.shape[1] > 0:
        target_standing = (
            (task == ACCOMPANY)
            & log.worker_mask[:, 0].astype(bool)
            & (jnp.linalg.norm(wv[:, 0], axis=-1) < th.freeze_speed)
        )
    else:
        target_standing = jnp.zeros((size,), bool)
    away_from_goal = jnp.linalg.norm(rp - log.goal.astype(f32), axis=-1) >= radius
    still = (jnp.abs(speed) < th.freeze_speed) & (jnp.abs(omega) < th.freeze_omega)
    freeze_step = active & still & away_from_goal & (step_gap < th.freeze_worker_range) & ~target_standing
    lengths, _, _ = _runs(freeze_step)
    freeze_run = (lengths > 0) & (lengths * dt >= th.freeze_min_duration * (1.0 - _DURATION_RTOL))
    freeze_count = jnp.sum(freeze_run)
    freeze_time = jnp.sum(jnp.where(freeze_run, lengths, 0)) * dt

    # deadlock: not translating (turning in place counts), away from the goal, not a commanded wait, and no
    # worker nor clutter within one step's reach: nothing blocks the next step, yet the robot stands
    clear = (step_gap >= th.deadlock_reach) & (log.clutter_clearance.astype(f32) >= th.deadlock_reach)
    deadlock_step = active & (jnp.abs(speed) < th.freeze_speed) & away_from_goal & ~target_standing & clear
    lengths, _, _ = _runs(deadlock_step)
    deadlock_run = (lengths > 0) & (lengths * dt >= th.deadlock_min_duration * (1.0 - _DURATION_RTOL))
    deadlock_count = jnp.sum(deadlock_run)
    deadlock_time = jnp.sum(jnp.where(deadlock_run, lengths, 0)) * dt

    # worker collisions split by whether the robot was moving at contact (the final step)
    moving_at_contact = jnp.abs(speed[last]) >= th.freeze_speed

    # time and path
    end_time = jnp.where(valid, log.time[last] + dt, jnp.nan)
    duration = end_time - log.time[0]
    path_length = jnp.sum(
        jnp.where(active, jnp.linalg.norm(log.next_robot_position - log.robot_position, axis=-1), 0.0)
    )

    # constant-velocity time to contact of the two discs, from the state at the start of each step
    rel_velocity = wv - rv[:, None]
    a = jnp.sum(rel_velocity**2, axis=-1)
    b = jnp.sum(rel_start * rel_velocity, axis=-1)
    c = jnp.sum(rel_start**2, axis=-1) - radii**2
    disc = b * b - a * c
    closing = (b < 0) & (disc >= 0) & (a > _EPS)
    tau = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, _EPS)
    ttc = jnp.where(present, jnp.where(c <= 0, 0.0, jnp.where(closing, tau, jnp.inf)), jnp.inf)

    # dangerous movements: at close range, a fast approach, or an approach from outside the worker's FoV (the
    # rule the site reward's danger term grades: envs.site.approach_excess)
    facing = jnp.stack([jnp.cos(log.worker_heading), jnp.sin(log.worker_heading)], axis=-1).astype(f32)
    excess = approach_excess(
        rel_start,
        rv[:, None],
        wv,
        facing,
        th.worker_fov_half_angle,
        th.danger_approach_speed,
        th.surprise_approach_speed,
    )
    dangerous = present & (gap < th.danger_range) & (excess > 0)
    dangerous_movements, _ = _worker_runs(dangerous, dangerous)

    # abrupt movement and jerk (finite differences of executed velocities inside the episode)
    accel = jnp.linalg.norm(rv - jnp.roll(rv, 1, axis=0), axis=-1) / dt
    abrupt = active & (step_index >= 1) & (accel > th.abrupt_accel)
    has_jerk = active & (step_index >= 2)

    def mean_abs_jerk(x):
        third = (x - 2.0 * jnp.roll(x, 1) + jnp.roll(x, 2)) / (dt * dt)
        return _mean_over(jnp.abs(third), has_jerk)

    # obstruction: the robot disc overlaps the worker's intended path over the horizon (a capsule)
    to_goal = log.worker_goal.astype(f32) - wp
    goal_distance = jnp.linalg.norm(to_goal, axis=-1)
    reach = jnp.minimum(log.worker_v_pref.astype(f32) * th.obstruction_horizon, goal_distance)
    path_end = wp + to_goal / jnp.maximum(goal_distance, _EPS)[..., None] * reach[..., None]
    corridor = geometry.point_segment_distance(rp[:, None], wp, path_end)
    obstruct = present & (reach > 0) & (corridor < radii)
    obstructions, _ = _worker_runs(obstruct, obstruct)

    # encounters: per worker, maximal runs of steps with gap < encounter_range
    near = present & (gap < th.encounter_range)
    uncomfortable = (gap < th.intimate_gap) | dangerous | obstruct | abrupt[:, None]
    encounters, comfortable = _worker_runs(near, uncomfortable)

    delay = jnp.where(success, duration - path_length / th.reference_speed, jnp.nan)
    on_time = (delay <= th.max_delay) | (task == ACCOMPANY)
    comfortable_delivery = success & (comfortable == encounters) & (freeze_count == 0) & on_time

    danger_code = active & (log.outcome == DANGER)  # CrowdNav's danger steps (crowdnav_table)
    return {
        "valid": valid,
        "task": task,
        "steps": steps,
        "dt": dt,
        "end_time": end_time,
        "duration": duration,
        "success": success,
        "collision": collision,
        "worker_collision": worker_collision,
        "worker_collision_moving": worker_collision & moving_at_contact,
        "worker_collision_stationary": worker_collision & ~moving_at_contact,
        "clutter_collision": clutter_collision,
        "major_collision": major,
        "minor_collision": collision & ~major,
        "collision_speed": collision_speed,
        "timeout": timeout,
        "accompany_failed": accompany_failed,
        "freeze_count": freeze_count,
        "frozen": freeze_count > 0,
        "freeze_time": freeze_time,
        "deadlock_count": deadlock_count,
        "deadlocked": deadlock_count > 0,
        "deadlock_time": deadlock_time,
        "brake_only_rate": fraction(log.brake_only.astype(bool)),
        "nav_time": jnp.where(success, end_time, jnp.nan),
        "path_length": path_length,
        "min_gap": jnp.min(step_gap),
        "min_clutter_clearance": jnp.min(jnp.where(active, log.clutter_clearance, jnp.inf)),
        "discomfort_frequency": fraction(step_gap < th.discomfort_gap),
        "intrusion_intimate": fraction(step_gap < th.intimate_gap),
        "intrusion_personal": fraction(step_gap < th.personal_gap),
        "min_ttc": jnp.min(ttc),
        "jerk": mean_abs_jerk(speed),
        "angular_jerk": mean_abs_jerk(omega),
        "abrupt_steps": jnp.sum(abrupt),
        "dangerous_movements": dangerous_movements,
        "dangerous": dangerous_movements > 0,
        "obstruction_steps": jnp.sum(jnp.any(obstruct, axis=1)),
        "obstructions": obstructions,
        "obstructed": obstructions > 0,
        "encounters": encounters,
        "comfortable_encounters": comfortable,
        "comfortable_encounter_rate": jnp.where(encounters > 0, comfortable / jnp.maximum(encounters, 1), jnp.nan),
        "delay": delay,
        "comfortable_delivery": comfortable_delivery,
        "danger_steps": jnp.sum(danger_code),
        "danger_gap_sum": jnp.sum(jnp.where(danger_code, step_gap, 0.0)),
    }


def episode_metrics(log: StepLog, thresholds: MetricThresholds | None = None) -> dict[str, jnp.ndarray]:
    """Per-episode metrics ``(E,)`` of a batched :class:`StepLog` (jittable; keys and definitions in METRICS.md)."""
    thresholds = make_thresholds() if thresholds is None else thresholds
    log = StepLog(*(jnp.asarray(x) for x in log))
    return jax.vmap(_episode, in_axes=(0, None))(log, thresholds)


# ---------------------------------------------------------------------------------------------- summaries

RATE_METRICS = (
    "success",
    "collision",
    "worker_collision",
    "worker_collision_moving",
    "worker_collision_stationary",
    "clutter_collision",
    "major_collision",
    "minor_collision",
    "timeout",
    "accompany_failed",
    "frozen",
    "deadlocked",
    "dangerous",
    "obstructed",
    "comfortable_delivery",
)
POOLED_RATES = {"comfortable_encounter_rate": ("comfortable_encounters", "encounters")}
NOT_SUMMARIZED = ("valid", "task", "dt", "end_time", "danger_steps", "danger_gap_sum")


def _host(metrics: Mapping[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in metrics.items()}


def summarize(
    metrics: Mapping[str, Any], *, confidence: float = 0.95, num_resamples: int = 2000, seed: int = 0, episodes=None
) -> dict[str, dict]:
    """Aggregate per-episode metrics into ``{metric: {"value", "low", "high", "n", "kind"}}``.

    Over valid (non-empty) episodes, optionally restricted by the boolean ``episodes`` mask.
    ``kind`` ``"rate"``: Wilson interval of the episode rate; ``"pooled_rate"``:
    ``comfortable_encounter_rate`` as comfortable / all encounters pooled over episodes, Wilson
    over encounters; ``"mean"``: mean over episodes where the value is finite (``nav_time`` and
    ``delay`` over successes, ``min_gap`` over episodes with a worker, ``min_ttc`` over episodes
    with a closing approach, ``jerk`` over episodes of 3+ steps), percentile bootstrap with ``seed``.
    ``n`` counts the episodes (encounters for pooled rates) behind each value.
    """
    m = _host(metrics)
    keep = m["valid"].astype(bool)
    if episodes is not None:
        keep = keep & np.asarray(episodes, bool).reshape(keep.shape)
    out = {}
    for name, values in m.items():
        if name in NOT_SUMMARIZED:
            continue
        if name in RATE_METRICS:
            x = values[keep].astype(bool)
            value, low, high = stats.wilson_interval(int(x.sum()), x.size, confidence)
            out[name] = {"value": value, "low": low, "high": high, "n": int(x.size), "kind": "rate"}
        elif name in POOLED_RATES:
            numerator, denominator = POOLED_RATES[name]
            k, n = int(m[numerator][keep].sum()), int(m[denominator][keep].sum())
            value, low, high = stats.wilson_interval(k, n, confidence)
            out[name] = {"value": value, "low": low, "high": high, "n": n, "kind": "pooled_rate"}
        else:
            x = values[keep].astype(np.float64)
            x = x[np.isfinite(x)]
            value, low, high = stats.bootstrap_mean_interval(x, confidence, num_resamples, seed)
            out[name] = {"value": value, "low": low, "high": high, "n": int(x.size), "kind": "mean"}
    return out


def task_name(task: int) -> str:
    """``envs.site.TASKS`` name of a task index; ``"crowdnav"`` for -1."""
    return "crowdnav" if int(task) < 0 else TASKS[int(task)]


def summarize_by_task(metrics: Mapping[str, Any], **kwargs: Any) -> dict[str, dict[str, dict]]:
    """:func:`summarize` per task present among the valid episodes, keyed by :func:`task_name`."""
    m = _host(metrics)
    tasks = np.unique(m["task"][m["valid"].astype(bool)])
    return {task_name(t): summarize(m, episodes=m["task"] == t, **kwargs) for t in tasks}


def crowdnav_table(metrics: Mapping[str, Any], time_limit: float) -> dict[str, float]:
    """CrowdNav's test columns from per-episode metrics, with :func:`envs.episodes.crowdnav_summary`'s rules.

    success / collision (worker) / timeout (neither) rates; ``nav_time`` = mean end time of
    successes (``time_limit`` if none); ``danger_frequency`` (CrowdNav's discomfort frequency,
    post-2021 normalisation) = danger-coded steps / sum over episodes of (end time, or
    ``time_limit`` for timeouts) / dt; ``mean_min_distance_in_danger`` = mean step gap over the
    danger steps (NaN if none).
    """
    m = _host(metrics)
    keep = m["valid"].astype(bool)
    success = m["success"][keep].astype(bool)
    collision = m["worker_collision"][keep].astype(bool)
    timeout = ~(success | collision)
    time = m["end_time"][keep].astype(np.float64)
    dt = m["dt"][keep].astype(np.float64)
    num_step = float(np.sum(np.where(timeout, float(time_limit), time) / dt))
    danger = float(m["danger_steps"][keep].sum())
    count = int(keep.sum())
    return {
        "episodes": count,
        "success_rate": float(success.mean()) if count else math.nan,
        "collision_rate": float(collision.mean()) if count else math.nan,
        "timeout_rate": float(timeout.mean()) if count else math.nan,
        "nav_time": float(time[success].mean()) if success.any() else float(time_limit),
        "danger_frequency": danger / num_step if num_step > 0 else 0.0,
        "mean_min_distance_in_danger": float(m["danger_gap_sum"][keep].sum()) / danger if danger else math.nan,
    }
