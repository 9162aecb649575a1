"""Tests for eval.metrics and eval.stats: every metric on hand-built trajectories with known answers.

Episodes are built by :func:`episode` (robot path, workers, codes) and batched by :func:`run`, which
pads every batch to the same (E, T, N) = (3, 20, 2) with empty episodes, so the module-level jitted
``episode_metrics`` compiles once. Padding steps (and unused worker slots) hold garbage (NaN, codes
of a collision, masks set) that the metrics must ignore.
"""

import math
import types

import jax
import numpy as np
import pytest
import scipy.stats
from omegaconf import OmegaConf

from envs.crowdnav import COLLISION, DANGER, NOTHING, REACH_GOAL, TIMEOUT
from envs.episodes import EpisodeLog, crowdnav_summary
from envs.site import ACCOMPANY, ACCOMPANY_FAILED, CLUTTER_COLLISION, SEND, SUMMON
from eval import stats
from eval.metrics import (
    crowdnav_table,
    episode_metrics,
    make_thresholds,
    summarize,
    summarize_by_task,
    thresholds_from_config,
)
from eval.steplog import StepLog

E, T, N = 3, 20, 2
DT = 0.25
R_ROBOT, R_WORKER = 0.5, 0.3  # radii sum 0.8
FAR_GOAL = (50.0, 0.0)
THRESHOLDS = make_thresholds()
METRICS = jax.jit(episode_metrics)


def episode(
    robot,
    *,
    dt=DT,
    last=NOTHING,
    codes=None,
    task=SEND,
    goal=FAR_GOAL,
    robot_velocity=None,
    speed=None,
    omega=None,
    workers=None,
    worker_velocity=None,
    worker_heading=None,
    worker_goal=None,
    worker_v_pref=None,
    worker_mask=None,
    brake_only=None,
    pad=np.nan,
):
    """One episode of ``k = len(robot) - 1`` steps, padded to ``T`` with garbage.

    ``robot``: ``(k + 1, 2)`` positions; velocity defaults to the chord / dt, speed to its norm,
    omega to 0. ``workers``: ``(n, 2)`` fixed or ``(k, n, 2)`` per step; velocity defaults to 0
    (positions given per step may jump: the gap uses position + velocity * dt as the end point).
    """
    robot = np.asarray(robot, np.float32)
    k = len(robot) - 1
    position, next_position = robot[:-1], robot[1:]
    velocity = (next_position - position) / dt if robot_velocity is None else np.broadcast_to(robot_velocity, (k, 2))
    speed = np.linalg.norm(velocity, axis=-1) if speed is None else np.broadcast_to(speed, (k,))
    omega = np.zeros(k) if omega is None else np.broadcast_to(omega, (k,))
    if workers is None:
        workers = np.zeros((k, 0, 2))
    workers = np.asarray(workers, np.float32)
    workers = np.broadcast_to(workers, (k,) + workers.shape[-2:]) if workers.ndim == 2 else workers
    n = workers.shape[1]

    def per_worker(value, default, shape=()):
        value = default if value is None else value
        return np.broadcast_to(np.asarray(value, np.float32), (k, n) + shape)

    codes = np.concatenate([np.zeros(k - 1), [last]]) if codes is None else np.asarray(codes)

    def steps(x, fill, dtype=np.float32):
        """Pad the step axis to T with ``fill``."""
        x = np.asarray(x)
        out = np.full((T,) + x.shape[1:], fill, dtype)
        out[:k] = x
        return out

    def worker_steps(x, fill, dtype=np.float32):
        x = np.asarray(x)
        out = np.full((T, N) + x.shape[2:], fill, dtype)
        out[:k, :n] = x
        return out

    mask = np.ones((k, n), bool) if worker_mask is None else np.broadcast_to(worker_mask, (k, n))
    full_mask = np.ones((T, N), bool)  # garbage True in padding; unused slots in active steps masked
    full_mask[:k] = False
    full_mask[:k, :n] = mask
    return dict(
        active=np.arange(T) < k,
        time=steps(dt * np.arange(k), pad),
        dt=np.float32(dt),
        outcome=steps(codes, COLLISION, np.int32),
        task=np.int32(task),
        robot_position=steps(position, pad),
        next_robot_position=steps(next_position, pad),
        robot_heading=steps(np.zeros(k), pad),
        robot_velocity=steps(velocity, pad),
        robot_speed=steps(speed, pad),
        robot_omega=steps(omega, pad),
        robot_radius=np.float32(R_ROBOT),
        goal=steps(np.broadcast_to(np.asarray(goal, np.float32), (k, 2)), pad),
        worker_position=worker_steps(workers, pad),
        worker_velocity=worker_steps(per_worker(worker_velocity, 0.0, (2,)), pad),
        worker_radius=worker_steps(per_worker(None, R_WORKER), pad),
        worker_heading=worker_steps(per_worker(worker_heading, 0.0), pad),
        worker_goal=worker_steps(per_worker(worker_goal, 0.0, (2,)), pad),
        worker_v_pref=worker_steps(per_worker(worker_v_pref, 0.0), pad),
        worker_mask=full_mask,
        brake_only=steps(np.zeros(k, bool) if brake_only is None else brake_only, True, bool),
        clutter_clearance=steps(np.full(k, 1.0), pad),
    )


EMPTY = dict(episode([[0.0, 0.0], [0.0, 0.0]]), active=np.zeros(T, bool))


def batch(*episodes):
    episodes = list(episodes) + [EMPTY] * (E - len(episodes))
    return StepLog(**{f: np.stack([ep[f] for ep in episodes]) for f in StepLog._fields})


def run(*episodes, thresholds=THRESHOLDS):
    """Metrics of up to E episodes, as numpy, without the padding episodes."""
    out = METRICS(batch(*episodes), thresholds)
    return {key: np.asarray(value)[: len(episodes)] for key, value in out.items()}


def line(start, velocity, k, dt=DT):
    """``k + 1`` positions from ``start`` at constant ``velocity``."""
    return np.asarray(start, np.float32) + np.arange(k + 1)[:, None] * np.asarray(velocity, np.float32) * dt


def still(k, at=(0.0, 0.0)):
    return np.broadcast_to(np.asarray(at, np.float32), (k + 1, 2))


def close(actual, expected, atol=1e-5):
    np.testing.assert_allclose(np.asarray(actual, np.float64), np.asarray(expected, np.float64), atol=atol, rtol=0)


# ----------------------------------------------------------------------------------------- outcomes and efficiency


def test_straight_success_without_workers():
    m = run(episode(line((0, 0), (1, 0), 8), last=REACH_GOAL, goal=(2, 0), brake_only=[1, 1, 0, 0, 0, 0, 0, 0]))
    assert m["valid"][0] and m["steps"][0] == 8 and m["task"][0] == SEND
    assert m["success"][0] and not m["collision"][0] and not m["timeout"][0] and not m["accompany_failed"][0]
    close(m["nav_time"], [2.0])
    close(m["duration"], [2.0])
    close(m["path_length"], [2.0])
    close(m["brake_only_rate"], [0.25])
    assert m["min_gap"][0] == np.inf and m["min_ttc"][0] == np.inf  # no worker: +inf
    for key in (
        "discomfort_frequency",
        "intrusion_intimate",
        "intrusion_personal",
        "freeze_count",
        "freeze_time",
        "encounters",
        "comfortable_encounters",
        "dangerous_movements",
        "obstructions",
        "obstruction_steps",
        "abrupt_steps",
        "jerk",
        "angular_jerk",
        "delay",
    ):
        close(m[key], [0.0])
    assert np.isnan(m["comfortable_encounter_rate"][0])  # no encounter: undefined, not 0 or 1
    assert m["comfortable_delivery"][0]


def test_outcome_codes_are_exclusive():
    path = line((0, 0), (1, 0), 4)
    m = run(
        episode(path, last=TIMEOUT), episode(path, last=NOTHING), episode(path, last=ACCOMPANY_FAILED, task=ACCOMPANY)
    )
    np.testing.assert_array_equal(m["timeout"], [True, True, False])  # the horizon cutting an episode = timeout
    np.testing.assert_array_equal(m["accompany_failed"], [False, False, True])
    assert not m["success"].any() and not m["collision"].any()
    assert np.isnan(m["nav_time"]).all() and np.isnan(m["delay"]).all()
    assert not m["comfortable_delivery"].any()


def test_collisions_split_by_relative_speed_on_a_one_step_episode():
    fast = episode(line((0, 0), (1.0, 0), 1), workers=[[1.0, 0.0]], last=COLLISION)  # end gap -0.05
    slow = episode(line((0, 0), (0.3, 0), 1), workers=[[0.85, 0.0]], last=COLLISION)  # end gap -0.025
    clutter = episode(line((0, 0), (0, 0.6), 1), last=CLUTTER_COLLISION)
    m = run(fast, slow, clutter)
    np.testing.assert_array_equal(m["steps"], [1, 1, 1])
    np.testing.assert_array_equal(m["collision"], [True, True, True])
    np.testing.assert_array_equal(m["worker_collision"], [True, True, False])
    np.testing.assert_array_equal(m["clutter_collision"], [False, False, True])
    close(m["collision_speed"], [1.0, 0.3, 0.6])
    np.testing.assert_array_equal(m["major_collision"], [True, False, True])
    np.testing.assert_array_equal(m["minor_collision"], [False, True, False])
    close(m["min_gap"][:2], [-0.05, -0.025])
    close(m["min_ttc"][:2], [0.2, (0.85 - 0.8) / 0.3])
    close(m["discomfort_frequency"], [1.0, 1.0, 0.0])
    assert np.isnan(m["jerk"]).all() and np.isnan(m["angular_jerk"]).all()  # needs 3 steps
    np.testing.assert_array_equal(m["encounters"], [1, 1, 0])
    np.testing.assert_array_equal(m["comfortable_encounters"], [0, 0, 0])  # intimate intrusion
    assert not m["success"].any() and np.isnan(m["nav_time"]).all()


def test_major_collision_speed_is_inclusive():
    at = episode(line((0, 0), (0.5, 0), 1), workers=[[0.9, 0.0]], last=COLLISION)
    m = run(at)
    close(m["collision_speed"], [0.5])
    assert m["major_collision"][0] and not m["minor_collision"][0]


# ----------------------------------------------------------------------------------------- freezing


def _stop_then_go(stop_steps, dt=DT, worker=(0.0, 2.8), **kw):
    """Stands ``stop_steps`` steps, then drives 2 steps at 0.25 m/s (1 m/s^2 from rest: not abrupt)."""
    k = stop_steps + 2
    path = np.concatenate([still(stop_steps), line((0, 0), (0.25, 0), 2, dt)[1:]])
    speed = kw.pop("speed", np.concatenate([np.zeros(stop_steps), [0.25, 0.25]]))
    return episode(path, dt=dt, speed=speed, workers=[worker], worker_heading=-np.pi / 2, **kw), k


def test_freeze_at_exactly_the_minimum_duration_counts_and_just_below_does_not():
    at, _ = _stop_then_go(4, last=REACH_GOAL)  # 4 x 0.25 s = 1.0 s, worker gap 2.0 m
    below, _ = _stop_then_go(3, last=REACH_GOAL)  # 0.75 s
    alone, _ = _stop_then_go(4, worker=(0.0, 4.3), last=REACH_GOAL)  # worker gap 3.5 m: not human-induced
    m = run(at, below, alone)
    np.testing.assert_array_equal(m["freeze_count"], [1, 0, 0])
    np.testing.assert_array_equal(m["frozen"], [True, False, False])
    close(m["freeze_time"], [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(m["comfortable_encounters"], [1, 1, 0])  # the stop itself is comfortable
    np.testing.assert_array_equal(m["comfortable_delivery"], [False, True, True])  # a freeze spoils the delivery


def test_freeze_duration_with_a_float_time_step():
    at, _ = _stop_then_go(10, dt=0.1)  # 10 x 0.1 s: float32 rounding must not drop it
    below, _ = _stop_then_go(9, dt=0.1)
    m = run(at, below)
    np.testing.assert_array_equal(m["freeze_count"], [1, 0])
    close(m["freeze_time"], [1.0, 0.0])


def test_no_freeze_at_the_goal_while_turning_at_the_speed_threshold_or_waiting_for_the_accompany_target():
    at_goal, _ = _stop_then_go(6, goal=(0.3, 0.0))  # within robot_radius of the goal
    turning, _ = _stop_then_go(6, omega=np.r_[np.full(6, 0.2), 0.0, 0.0])
    at_speed, _ = _stop_then_go(6, speed=np.r_[np.full(6, 0.05), 0.25, 0.25])  # |v| < 0.05 is strict
    waiting, _ = _stop_then_go(6, task=ACCOMPANY)  # worker 0 (the target) stands
    walking_target, _ = _stop_then_go(6, task=ACCOMPANY, worker_velocity=[0.5, 0.0])
    m = run(at_goal, turning, at_speed)
    np.testing.assert_array_equal(m["freeze_count"], [0, 0, 0])
    m = run(waiting, walking_target)
    np.testing.assert_array_equal(m["freeze_count"], [0, 1])
    close(m["freeze_time"], [0.0, 1.5])


# ----------------------------------------------------------------------------------------- deadlock


def _standing(k, worker_gap=None, clearance=None, **kw):
    """The robot stands ``k`` steps at the origin (a timeout), a still worker at surface gap ``worker_gap`` (none
    if ``None``) and clutter ``clearance`` from the robot disc (1 m if ``None``)."""
    workers = None if worker_gap is None else [[0.0, worker_gap + R_ROBOT + R_WORKER]]
    ep = episode(still(k), workers=workers, worker_heading=-np.pi / 2, last=TIMEOUT, **kw)
    if clearance is not None:
        ep["clutter_clearance"][:k] = clearance
    return ep


def test_deadlock_is_a_long_stop_with_nothing_in_reach():
    alone = _standing(20)  # 20 x 0.25 s = 5.0 s with nothing near: a deadlock, not a freeze
    blocked = _standing(20, worker_gap=0.2)  # a worker within one step's reach: a freeze, not a deadlock
    short = _standing(19)  # 4.75 s
    m = run(alone, blocked, short)
    np.testing.assert_array_equal(m["deadlock_count"], [1, 0, 0])
    np.testing.assert_array_equal(m["deadlocked"], [True, False, False])
    close(m["deadlock_time"], [5.0, 0.0, 0.0])
    np.testing.assert_array_equal(m["frozen"], [False, True, False])
    close(m["freeze_time"], [0.0, 5.0, 0.0])


def test_deadlock_reach_clutter_turning_goal_and_commanded_wait():
    at_reach = _standing(20, worker_gap=1.0)  # beyond reach, within freeze range: a deadlock and a freeze
    cluttered = _standing(20, clearance=0.2)  # clutter within reach: not a deadlock
    turning = _standing(20, omega=0.5)  # turning in place does not translate: still a deadlock (not a freeze)
    m = run(at_reach, cluttered, turning)
    np.testing.assert_array_equal(m["deadlock_count"], [1, 0, 1])
    np.testing.assert_array_equal(m["frozen"], [True, False, False])
    at_goal = _standing(20, goal=(0.3, 0.0))
    waiting = _standing(20, worker_gap=1.0, task=ACCOMPANY)  # the accompany target stands: a commanded wait
    gap_at_threshold = _standing(20, worker_gap=0.25 + 1e-3)  # >= deadlock_reach counts as clear
    m = run(at_goal, waiting, gap_at_threshold)
    np.testing.assert_array_equal(m["deadlock_count"], [0, 0, 1])


def test_deadlock_thresholds_are_traced():
    ep = _standing(12, worker_gap=0.5)
    np.testing.assert_array_equal(run(ep)["deadlock_count"], [0])  # 3 s < 5 s
    m = run(ep, thresholds=make_thresholds(deadlock_min_duration=3.0))
    np.testing.assert_array_equal(m["deadlock_count"], [1])
    close(m["deadlock_time"], [3.0])
    m = run(ep, thresholds=make_thresholds(deadlock_min_duration=3.0, deadlock_reach=0.6))
    np.testing.assert_array_equal(m["deadlock_count"], [0])
    with pytest.raises(ValueError, match="deadlock_reach.*> 0"):
        make_thresholds(deadlock_reach=0.0)
    with pytest.raises(ValueError, match="deadlock_min_duration.*> 0"):
        make_thresholds(deadlock_min_duration=-1.0)
    close(make_thresholds().deadlock_reach, 0.25)
    close(make_thresholds().deadlock_min_duration, 5.0)


def test_worker_collisions_split_by_the_robots_speed_at_contact():
    moving = episode(line((0, 0), (1.0, 0), 1), workers=[[1.0, 0.0]], last=COLLISION)
    # the robot stands; the worker walks into it (end gap 0.9 - 0.125 - 0.8 = -0.025)
    stationary = episode(still(1), workers=[[0.9, 0.0]], worker_velocity=[-0.5, 0.0], last=COLLISION)
    clutter = episode(line((0, 0), (0, 0.6), 1), last=CLUTTER_COLLISION)
    m = run(moving, stationary, clutter)
    np.testing.assert_array_equal(m["worker_collision"], [True, True, False])
    np.testing.assert_array_equal(m["worker_collision_moving"], [True, False, False])
    np.testing.assert_array_equal(m["worker_collision_stationary"], [False, True, False])
    np.testing.assert_array_equal(m["collision"], [True, True, True])  # the headline counts both
    s = summarize(m)
    for key in ("worker_collision_moving", "worker_collision_stationary", "deadlocked"):
        assert s[key]["kind"] == "rate"
    close(s["worker_collision_moving"]["value"], 1 / 3)


# ----------------------------------------------------------------------------------------- proximity and encounters


def _teleporting_worker(distances, **kw):
    """Robot standing at the origin; a still worker at ``distances`` (centre, along +y) at each step."""
    distances = np.asarray(distances, np.float32)
    workers = np.stack([np.zeros_like(distances), distances], -1)[:, None]
    return episode(still(len(distances)), workers=workers, worker_heading=-np.pi / 2, **kw)


def test_gap_discomfort_intrusions_and_one_uncomfortable_encounter():
    m = run(_teleporting_worker([4.0, 1.9, 1.2, 0.9, 1.2, 1.9]))  # gaps 3.2, 1.1, 0.4, 0.1, 0.4, 1.1
    close(m["min_gap"], [0.1])
    close(m["discomfort_frequency"], [1 / 6])
    close(m["intrusion_intimate"], [3 / 6])
    close(m["intrusion_personal"], [5 / 6])
    assert m["min_ttc"][0] == np.inf  # nobody moves
    np.testing.assert_array_equal(m["encounters"], [1])
    np.testing.assert_array_equal(m["comfortable_encounters"], [0])
    close(m["comfortable_encounter_rate"], [0.0])
    np.testing.assert_array_equal(m["freeze_count"], [1])  # 5 still steps with a worker within 3 m
    close(m["freeze_time"], [1.25])


def test_encounters_are_contiguous_runs_per_worker():
    k = 3
    workers = np.zeros((k, 2, 2), np.float32)
    workers[:, 0, 1] = [2.0, 4.0, 2.0]  # in, out, in: two encounters
    workers[:, 1, 0] = 2.8  # second worker at gap 2.0 throughout: a third
    m = run(episode(still(k), workers=workers, worker_heading=np.pi))
    np.testing.assert_array_equal(m["encounters"], [3])
    np.testing.assert_array_equal(m["comfortable_encounters"], [3])
    close(m["comfortable_encounter_rate"], [1.0])
    close(m["min_gap"], [1.2])


def test_masked_workers_and_padding_steps_are_ignored():
    distances = [4.0, 1.9, 1.2, 0.9, 1.2, 1.9]
    base = _teleporting_worker(distances, last=TIMEOUT)
    garbage = _teleporting_worker(distances, last=TIMEOUT, pad=1e3)  # padding 1e3 instead of NaN
    k = len(distances)
    workers = np.zeros((k, 2, 2), np.float32)
    workers[:, 0, 1] = distances  # worker 1 sits on the robot, moving fast, but is masked
    masked = episode(
        still(k),
        workers=workers,
        worker_velocity=[[0.0, 0.0], [1.0, 1.0]],
        worker_heading=-np.pi / 2,
        worker_mask=[True, False],
        worker_v_pref=[0.0, 1.0],
        worker_goal=[[0.0, 5.0], [3.0, 0.0]],
        last=TIMEOUT,
    )
    m = run(base, garbage, masked)
    for key, values in m.items():
        np.testing.assert_array_equal(values[1], values[0], err_msg=key)
        np.testing.assert_array_equal(values[2], values[0], err_msg=key)


# ----------------------------------------------------------------------------------------- dangerous movements


def test_dangerous_movements_fast_approach_and_approach_from_behind():
    fast = episode(line((0, 0), (0.8, 0), 8), workers=[[3.05, 0.0]], worker_heading=np.pi)  # end gaps .. 0.85, 0.65
    seen = episode(line((0, 0), (0.3, 0), 8), workers=[[2.05, 0.0]], worker_heading=np.pi)  # slow, in view
    behind = episode(line((0, 0), (0.3, 0), 8), workers=[[2.05, 0.0]], worker_heading=0.0)  # slow, from behind
    m = run(fast, seen, behind)
    np.testing.assert_array_equal(m["dangerous_movements"], [1, 0, 1])  # one contiguous run = one movement
    np.testing.assert_array_equal(m["dangerous"], [True, False, True])
    np.testing.assert_array_equal(m["encounters"], [1, 1, 1])
    np.testing.assert_array_equal(m["comfortable_encounters"], [0, 1, 0])
    close(m["min_gap"], [0.65, 0.65, 0.65])
    close(m["min_ttc"][0], (1.65 - 0.8) / 0.8)  # last step: centre distance 1.65 closing at 0.8 m/s
    close(m["jerk"], [0.0, 0.0, 0.0])


def test_following_a_walking_worker_at_a_steady_gap_is_not_an_approach():
    """Approach = min(the robot's own speed toward the worker, the closing speed): a robot 0.9 m behind a
    worker walking away at its own speed closes nothing (not dangerous, though unseen and moving toward
    it); the same robot gaining on it at 0.3 m/s is a surprise; a worker walking backwards into a standing
    robot is not the robot's movement."""
    k = 8
    walk = np.stack([np.linspace(0, 0.6 * 0.25 * (k - 1), k), np.zeros(k)], -1)
    follow = episode(
        line((0, 0), (0.6, 0), k), workers=walk[:, None] + [1.65, 0.0], worker_velocity=[[0.6, 0.0]], worker_heading=0.0
    )
    gaining = episode(
        line((0, 0), (0.9, 0), k), workers=walk[:, None] + [2.35, 0.0], worker_velocity=[[0.6, 0.0]], worker_heading=0.0
    )
    back = np.stack([2.35 - np.linspace(0, 0.5 * 0.25 * (k - 1), k), np.zeros(k)], -1)
    backing = episode(still(k), workers=back[:, None], worker_velocity=[[-0.5, 0.0]], worker_heading=0.0)
    m = run(follow, gaining, backing)
    np.testing.assert_array_equal(m["dangerous"], [False, True, False])
    np.testing.assert_array_equal(m["comfortable_encounters"], m["encounters"] * np.array([1, 0, 1]))


def test_dangerous_movement_thresholds_are_traced():
    seen = episode(line((0, 0), (0.3, 0), 8), workers=[[2.05, 0.0]], worker_heading=np.pi + 0.05)  # 0.05 rad off
    np.testing.assert_array_equal(run(seen)["dangerous_movements"], [0])
    m = run(seen, thresholds=make_thresholds(danger_approach_speed=0.25))
    np.testing.assert_array_equal(m["dangerous_movements"], [1])
    m = run(seen, thresholds=make_thresholds(worker_fov_half_angle=0.04))
    np.testing.assert_array_equal(m["dangerous_movements"], [1])


def test_time_to_collision_of_constant_velocity_discs():
    def one(worker):
        return episode(still(1), workers=[worker], worker_velocity=[-1.0, 0.0])

    m = run(one([3.0, 0.0]), one([3.0, 0.5]), one([3.0, 1.0]))
    close(m["min_ttc"][:2], [3.0 - 0.8, 3.0 - math.sqrt(0.8**2 - 0.5**2)])
    assert m["min_ttc"][2] == np.inf  # passes 1.0 m from the centre, radii sum 0.8


# ----------------------------------------------------------------------------------------- smoothness


def test_jerk_from_executed_speed_and_omega():
    speed = np.array([0.0, 0.25, 0.5, 0.5, 0.5])
    path = np.concatenate([[[0.0, 0.0]], np.cumsum(speed)[:, None] * DT * np.array([[1.0, 0.0]])])
    velocity = speed[:, None] * np.array([[1.0, 0.0]])
    m = run(episode(path, robot_velocity=velocity, speed=speed, omega=[0.0, 0.0, 0.25, 0.25, 0.0]))
    close(m["jerk"], [4.0 / 3.0])  # third differences 0, -4, 0 m/s^3
    close(m["angular_jerk"], [4.0])  # 4, -4, -4 rad/s^3
    np.testing.assert_array_equal(m["abrupt_steps"], [0])  # 1 m/s^2 (the Husky limit) is not abrupt


def test_abrupt_velocity_change_spoils_the_encounter():
    velocity = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    path = np.concatenate([[[0.0, 0.0]], np.cumsum(velocity, 0) * DT])
    gentle = np.array([[0.0, 0.0], [0.25, 0.0], [0.5, 0.0]])
    gentle_path = np.concatenate([[[0.0, 0.0]], np.cumsum(gentle, 0) * DT])
    m = run(
        episode(path, robot_velocity=velocity, workers=[[0.0, 2.8]], worker_heading=-np.pi / 2),
        episode(gentle_path, robot_velocity=gentle, workers=[[0.0, 2.8]], worker_heading=-np.pi / 2),
    )
    np.testing.assert_array_equal(m["abrupt_steps"], [1, 0])  # 4 m/s^2 once
    np.testing.assert_array_equal(m["comfortable_encounters"], [0, 1])


# ----------------------------------------------------------------------------------------- obstruction


def test_obstruction_of_the_workers_intended_path():
    robot = np.array([[2.0, 0.3]] * 3 + [[2.0, 1.5]] + [[2.0, 0.3]] * 2 + [[2.0, 0.3]], np.float32)
    common = dict(robot_velocity=[0.0, 0.0], speed=0.0, workers=[[0.0, 0.0]], worker_heading=0.0)
    walking = episode(robot, worker_goal=[5.0, 0.0], worker_v_pref=1.0, **common)  # corridor to (2, 0)
    short = episode(robot, worker_goal=[1.0, 0.0], worker_v_pref=1.0, **common)  # clipped at its goal (1, 0)
    dwelling = episode(robot, worker_goal=[5.0, 0.0], worker_v_pref=0.0, **common)  # not about to walk
    m = run(walking, short, dwelling)
    np.testing.assert_array_equal(m["obstruction_steps"], [5, 0, 0])
    np.testing.assert_array_equal(m["obstructions"], [2, 0, 0])
    np.testing.assert_array_equal(m["obstructed"], [True, False, False])
    np.testing.assert_array_equal(m["encounters"], [1, 1, 1])
    np.testing.assert_array_equal(m["comfortable_encounters"], [0, 1, 1])


# ----------------------------------------------------------------------------------------- deliveries


def test_delay_bound_applies_to_deliveries_not_to_accompany():
    def trip(stand, task):
        path = np.concatenate([still(stand), line((0, 0), (1, 0), 2, 1.0)[1:]])
        return episode(path, dt=1.0, speed=np.r_[np.zeros(stand), 1.0, 1.0], last=REACH_GOAL, task=task)

    m = run(trip(11, SEND), trip(11, ACCOMPANY), trip(9, SUMMON))
    close(m["delay"], [11.0, 11.0, 9.0])  # duration - path_length / 1 m/s
    np.testing.assert_array_equal(m["comfortable_delivery"], [False, True, True])
    np.testing.assert_array_equal(m["freeze_count"], [0, 0, 0])  # standing with nobody around is no freeze


# ----------------------------------------------------------------------------------------- jit, vmap, thresholds


def _mixed():
    return (
        episode(line((0, 0), (0.8, 0), 8), workers=[[3.05, 0.0]], worker_heading=np.pi, last=COLLISION),
        _stop_then_go(4, last=REACH_GOAL)[0],
        _teleporting_worker([4.0, 1.9, 1.2, 0.9, 1.2, 1.9], task=-1, last=TIMEOUT),
    )


@pytest.mark.slow
def test_jit_matches_eager_and_single_episodes():
    episodes = _mixed()
    jitted = run(*episodes)
    eager = {k: np.asarray(v) for k, v in episode_metrics(batch(*episodes)).items()}
    for i, ep in enumerate(episodes):
        single = episode_metrics(StepLog(**{f: np.asarray(ep[f])[None] for f in StepLog._fields}), THRESHOLDS)
        for key, value in single.items():
            np.testing.assert_allclose(np.asarray(value)[0], jitted[key][i], rtol=1e-6, atol=1e-6, err_msg=key)
    for key, value in jitted.items():
        np.testing.assert_allclose(value, eager[key][:3], rtol=1e-6, atol=1e-6, err_msg=key)


def test_thresholds_are_arguments_not_constants():
    ep = _teleporting_worker([4.0, 1.9, 1.2, 0.9, 1.2, 1.9])
    close(run(ep, thresholds=make_thresholds(discomfort_gap=0.5))["discomfort_frequency"], [3 / 6])
    close(run(ep, thresholds=make_thresholds(encounter_range=1.0))["encounters"], [1])
    close(run(ep, thresholds=make_thresholds(encounter_range=0.3))["encounters"], [1])
    close(run(ep, thresholds=make_thresholds(freeze_min_duration=1.5))["freeze_count"], [0])


def test_make_thresholds_validates_and_reads_configs():
    defaults = make_thresholds()
    expected = dict(
        freeze_speed=0.05,
        freeze_omega=0.1,
        freeze_min_duration=1.0,
        freeze_worker_range=3.0,
        discomfort_gap=0.2,
        intimate_gap=0.45,
        personal_gap=1.2,
        encounter_range=3.0,
    )
    for key, value in expected.items():
        close(getattr(defaults, key), value, atol=1e-7)
    with pytest.raises(ValueError, match="freez_speed"):
        make_thresholds(freez_speed=0.1)
    with pytest.raises(ValueError, match="discomfort_gap.*>= 0.*-0.1"):
        make_thresholds(discomfort_gap=-0.1)
    with pytest.raises(ValueError, match="freeze_min_duration.*> 0"):
        make_thresholds(freeze_min_duration=0.0)
    with pytest.raises(ValueError, match="encounter_range.*finite"):
        make_thresholds(encounter_range=float("nan"))
    with pytest.raises(ValueError, match="max_delay.*real number"):
        make_thresholds(max_delay="10")
    with pytest.raises(ValueError, match="worker_fov_half_angle"):
        make_thresholds(worker_fov_half_angle=4.0)
    with pytest.raises(ValueError, match="intimate_gap <= personal_gap"):
        make_thresholds(intimate_gap=1.5)
    close(thresholds_from_config({"freeze_speed": 0.1}).freeze_speed, 0.1, atol=1e-7)
    close(thresholds_from_config(OmegaConf.create({"max_delay": 5})).max_delay, 5.0)
    close(thresholds_from_config(None).personal_gap, 1.2, atol=1e-7)
    with pytest.raises(ValueError, match="mapping"):
        thresholds_from_config([("max_delay", 5)])


# ----------------------------------------------------------------------------------------- statistics


@pytest.mark.parametrize(
    "k, n, low, high", [(0, 10, 0.0, 0.277533), (10, 10, 0.722467, 1.0), (5, 10, 0.236593, 0.763407)]
)
def test_wilson_interval_known_values(k, n, low, high):
    value, lo, hi = stats.wilson_interval(k, n)
    ref = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    close(value, k / n, atol=1e-12)
    close([lo, hi], [ref.low, ref.high], atol=1e-9)
    close([lo, hi], [low, high], atol=1e-6)


def test_wilson_interval_edge_cases():
    assert all(math.isnan(x) for x in stats.wilson_interval(0, 0))
    with pytest.raises(ValueError):
        stats.wilson_interval(3, 2)
    close(stats.normal_quantile(0.95), 1.959964, atol=1e-6)


def test_bootstrap_interval_is_reproducible_and_calibrated():
    assert stats.bootstrap_mean_interval([2.5] * 7) == (2.5, 2.5, 2.5)
    x = np.random.default_rng(1).normal(3.0, 2.0, size=400)
    a = stats.bootstrap_mean_interval(x, seed=7)
    assert a == stats.bootstrap_mean_interval(x, seed=7)
    assert a != stats.bootstrap_mean_interval(x, seed=8)
    close(a[0], x.mean(), atol=1e-12)
    half = 1.959964 * x.std(ddof=1) / math.sqrt(x.size)
    assert a[1] < a[0] < a[2]
    close((a[2] - a[1]) / 2, half, atol=0.1 * half)
    assert all(math.isnan(v) for v in stats.bootstrap_mean_interval([]))
    with pytest.raises(ValueError):
        stats.bootstrap_mean_interval([1.0, np.nan])


def test_bootstrap_count_matrix_path_equals_the_gather_path(monkeypatch):
    """Summaries take resample means as (cached) counts @ x; too large a sample gathers in chunks instead:
    the same draws, so the same interval up to float summation order."""
    rng = np.random.default_rng(2)
    for n in (1, 9, 300, 2100):  # 2100 > one gather chunk of 2000 resamples' rows
        x = rng.exponential(2.0, size=n)
        fast = stats.bootstrap_mean_interval(x, seed=5)
        with monkeypatch.context() as patch:
            patch.setattr(stats, "_COUNTS_MAX", 0)
            slow = stats.bootstrap_mean_interval(x, seed=5)
        np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=0)
    counts = stats._resample_counts(9, 50, 5)
    assert counts.shape == (50, 9) and np.all(counts.sum(axis=1) == 9) and not counts.flags.writeable


def test_summarize_rates_means_and_pooled_encounters():
    metrics = {
        "valid": np.array([True, True, True, False]),
        "task": np.array([0, 0, 2, 0]),
        "success": np.array([True, False, True, True]),
        "nav_time": np.array([2.0, np.nan, 4.0, 100.0]),
        "encounters": np.array([3, 1, 0, 5]),
        "comfortable_encounters": np.array([3, 0, 0, 5]),
        "comfortable_encounter_rate": np.array([1.0, 0.0, np.nan, 1.0]),
    }
    s = summarize(metrics)
    assert s["success"]["kind"] == "rate" and s["success"]["n"] == 3  # the invalid episode is dropped
    close([s["success"][k] for k in ("value", "low", "high")], stats.wilson_interval(2, 3), atol=1e-12)
    assert s["nav_time"]["kind"] == "mean" and s["nav_time"]["n"] == 2  # over successes only
    close(s["nav_time"]["value"], 3.0)
    assert 2.0 <= s["nav_time"]["low"] <= 3.0 <= s["nav_time"]["high"] <= 4.0
    rate = s["comfortable_encounter_rate"]
    assert rate["kind"] == "pooled_rate" and rate["n"] == 4  # pooled over encounters, not episodes
    close([rate[k] for k in ("value", "low", "high")], stats.wilson_interval(3, 4), atol=1e-12)
    assert "valid" not in s and "task" not in s
    by_task = summarize_by_task(metrics)
    assert set(by_task) == {"send", "accompany"}
    assert by_task["send"]["success"]["n"] == 2 and by_task["accompany"]["nav_time"]["value"] == 4.0


def test_summarize_covers_every_metric_reproducibly():
    metrics = run(*_mixed())
    a, b = summarize(metrics, seed=3), summarize(metrics, seed=3)
    np.testing.assert_equal(a, b)
    assert set(a) == set(metrics) - {"valid", "task", "dt", "end_time", "danger_steps", "danger_gap_sum"}
    assert a["min_gap"]["n"] == 3 and a["nav_time"]["n"] == 1 and a["jerk"]["n"] == 3
    assert all(v["kind"] in ("rate", "pooled_rate", "mean") for v in a.values())


def test_crowdnav_table_matches_crowdnav_summary():
    gaps = [[1.2, 0.1, 0.15, 0.5], [0.5, 0.1, -0.1], [0.1, 0.3, 0.05, 0.1, 0.1]]
    finals = [REACH_GOAL, COLLISION, NOTHING]
    episodes, codes_all = [], []
    for gap, final in zip(gaps, finals):
        codes = [DANGER if 0 <= g < 0.2 else NOTHING for g in gap[:-1]] + [final]
        codes_all.append(codes)
        episodes.append(_teleporting_worker(np.asarray(gap) + 0.8, codes=codes, task=-1))
    m = run(*episodes)
    pad = lambda rows, fill: np.array([list(r) + [fill] * (T - len(r)) for r in rows])  # noqa: E731
    elog = EpisodeLog(
        outcome=np.array(finals),
        time=m["end_time"],
        discounted_return=np.zeros(3),
        step_outcome=pad(codes_all, NOTHING),
        step_dmin=pad(gaps, np.inf),
        active=pad([[True] * len(g) for g in gaps], False),
        robot_position=np.zeros((3, T, 2)),
    )
    params = types.SimpleNamespace(time_limit=25.0, time_step=DT)
    expected = crowdnav_summary(elog, params)
    table = crowdnav_table(m, time_limit=25.0)
    for key, value in table.items():
        close(value, expected[key], atol=1e-6)
    close(table["danger_frequency"], 6 / ((1.0 + 0.75 + 25.0) / DT))  # 2 + 1 + 3 danger steps; the timeout as 25 s
    close(table["mean_min_distance_in_danger"], 0.6 / 6)
