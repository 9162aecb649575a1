"""The DWA admissibility layer, numpy twin of ``Planner.candidates`` / ``Planner.admissible`` in
``jaxnav/planner.py``: the candidate sets (CrowdNav's, the window lattice), one rollout's sample rows, and the
admissible mask (kinematic limits, clutter contact, braking distance, constant-velocity workers).

Workers and clutter come unpadded (exactly the ``n`` real ones), which gives the JAX planner's numbers without
masks; one time-major rollout (:func:`export.kinematics.rollout_arcs`) serves the three checks; with more
than ``NEAR_CULL_MIN`` primitives, clutter that no checked point can reach is dropped first (exact).
Numpy only (the onboard runtime).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from export.geometry import Clutter
from export.kinematics import Arcs, clip_to_window, dynamic_window, dynamic_window_scalar, norm, rollout_arcs
from export.types import Robot, Workers

F32 = np.float32
CANDIDATE_SETS = ("crowdnav", "lattice")
CONTACT_SLACK = F32(1e-5)  # jaxnav.planner.CONTACT_SLACK
AT_GOAL_FRACTION = 0.5  # jaxnav.planner.AT_GOAL_FRACTION: brake within this fraction of the radius of the goal
NEAR_SLACK = 0.05  # m beyond the reach at which Clutter.near keeps primitives (far above float error)
NEAR_CULL_MIN = 12  # primitives above which the DWA check culls far clutter first (Clutter.near); exact either way


# ------------------------------------------------------------------ candidate sets


def crowdnav_speeds(v_pref, speed_samples: int):
    i = np.arange(speed_samples, dtype=F32)
    return (np.exp((i + 1) / F32(speed_samples)) - F32(1.0)) / F32(np.e - 1.0) * v_pref


def crowdnav_holonomic_actions(v_pref, speed_samples: int, rotation_samples: int):
    speeds = crowdnav_speeds(v_pref, speed_samples)
    rotations = np.arange(rotation_samples, dtype=F32) * F32(2 * np.pi / rotation_samples)
    vx = (np.cos(rotations)[:, None] * speeds[None, :]).reshape(-1)
    vy = (np.sin(rotations)[:, None] * speeds[None, :]).reshape(-1)
    return np.concatenate([np.zeros((1, 2), F32), np.stack([vx, vy], axis=-1)])


_LINSPACE_WEIGHTS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _linspace_weights(num: int) -> tuple[np.ndarray, np.ndarray]:
    """``(1 - s, s)`` with ``s = i / (num - 1)`` (float32; 1 exactly at the end, 0 for ``num = 1``): ``start (1 - s) +
    stop s`` is ``jnp.linspace``, exactly ``stop`` at the end."""
    weights = _LINSPACE_WEIGHTS.get(num)
    if weights is None:
        s = np.append(np.arange(num - 1, dtype=F32) / F32(num - 1), F32(1.0)) if num > 1 else np.zeros(1, F32)
        weights = _LINSPACE_WEIGHTS[num] = (F32(1.0) - s, s)
    return weights


def _linspace(start, stop, num: int):
    """``jnp.linspace`` (float32), exact endpoints."""
    low, high = _linspace_weights(num)
    return F32(start) * low + F32(stop) * high


def crowdnav_rotation_actions(v_pref, speed_samples: int, rotation_samples: int):
    speeds = crowdnav_speeds(v_pref, speed_samples)
    rotations = _linspace(-np.pi / 4, np.pi / 4, rotation_samples)
    v = np.broadcast_to(speeds[None, :], (rotation_samples, speed_samples)).reshape(-1)
    r = np.broadcast_to(rotations[:, None], (rotation_samples, speed_samples)).reshape(-1)
    return np.concatenate([np.zeros((1, 2), F32), np.stack([v, r], axis=-1)])


_LATTICE_WEIGHTS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _lattice_weights(num_speeds: int, num_omegas: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_linspace_weights` of the speeds (column 0) and the omegas (column 1) of every lattice row, speed-major."""
    weights = _LATTICE_WEIGHTS.get((num_speeds, num_omegas))
    if weights is None:
        speeds, omegas = _linspace_weights(num_speeds), _linspace_weights(num_omegas)
        weights = _LATTICE_WEIGHTS[(num_speeds, num_omegas)] = tuple(
            np.stack([np.repeat(v, num_omegas), np.tile(w, num_speeds)], axis=1) for v, w in zip(speeds, omegas)
        )
    return weights


def window_lattice(robot: Robot, limits: dict, dt, num_speeds: int, num_omegas: int, window=None, num_reverse: int = 0):
    """``Planner.candidates`` for the lattice: row 0 the brake (zero clipped to the window), then the
    ``num_speeds x num_omegas`` grid of :func:`_linspace` over the window's forward part, speed-major, then
    ``num_reverse x num_omegas`` reverse rows over ``[v_lo, 0)`` (``jaxnav.planner.window_lattice``)."""
    v_lo, v_hi, w_lo, w_hi = dynamic_window(robot.speed, robot.omega, limits, dt) if window is None else window
    forward_lo = min(max(F32(0.0), v_lo), v_hi)
    lattice = np.empty((1 + (num_speeds + num_reverse) * num_omegas, 2), F32)
    lattice[0, 0] = forward_lo
    lattice[0, 1] = min(max(F32(0.0), w_lo), w_hi)
    low, high = _lattice_weights(num_speeds, num_omegas)
    grid = lattice[1 : 1 + num_speeds * num_omegas]
    np.multiply(np.array([forward_lo, w_lo], F32), low, out=grid)
    grid += np.array([v_hi, w_hi], F32) * high
    if num_reverse:
        reverse_hi, reverse_lo = forward_lo, v_lo  # [v_lo, 0) where the window reaches reverse, else v_lo alone
        steps = np.arange(num_reverse, dtype=F32) / F32(num_reverse)
        speeds = F32(reverse_lo) + (F32(reverse_hi) - F32(reverse_lo)) * steps
        omegas = _linspace(w_lo, w_hi, num_omegas)
        reverse = lattice[1 + num_speeds * num_omegas :]
        reverse[:, 0] = np.repeat(speeds, num_omegas)
        reverse[:, 1] = np.tile(omegas, num_reverse)
    return lattice


def fraction(n: int):
    """``(1, ..., n) / n`` in float32: the sample times of a horizon, as fractions of it."""
    return np.arange(1, n + 1, dtype=F32) / F32(n)


# ------------------------------------------------------------------ the admissible mask


class SampleRows(NamedTuple):
    """Where the DWA checks' sample times lie among the rollout's rows (:func:`rollout_arcs`).

    The step's, the braking horizon's and the worker horizon's samples share times (at CrowdNav's
    ``dt = 0.25`` s, 2 s and 1 s horizons and 4 / 16 samples, 24 distinct times of 36), and a sample's position
    depends on its time alone, so each distinct time is one row: first t = 0 (the robot's own position, for
    its clearance), the step's samples that the braking horizon lacks, then the shared ones, then the rest of
    the horizon (so each check's rows are a slice, in which order does not matter: they are reduced over),
    then the worker horizon's other times.
    """

    times: np.ndarray  # (T,) the rollout's sample times
    clutter: int  # rows [0, clutter) meet the clutter: t = 0, the step and the braking horizon
    step: slice
    horizon: slice
    worker: np.ndarray  # (Tw,) rows of the worker horizon's samples (in the order of ``times[worker]``)
    next_state: int  # the row at t = dt, the step's last sample: the lookahead's next state

    @classmethod
    def of(cls, step_times, horizon_times, worker_times) -> SampleRows:
        in_horizon = np.isin(step_times, horizon_times)
        shared = step_times[in_horizon]
        times = np.concatenate(
            [np.zeros(1, F32), step_times[~in_horizon], shared, horizon_times[~np.isin(horizon_times, shared)]]
        )
        clutter = len(times)
        times = np.concatenate([times, np.setdiff1d(worker_times, times)]).astype(F32)
        row = {float(t): i for i, t in enumerate(times)}
        start = 1 + len(step_times) - len(shared)
        horizon = slice(start, start + len(horizon_times))
        assert sorted(times[horizon]) == sorted(horizon_times) and len(row) == len(times)
        worker = np.array([row[float(t)] for t in worker_times], dtype=np.intp)
        return cls(times, clutter, slice(1, 1 + len(step_times)), horizon, worker, row[float(step_times[-1])])


class DwaChecks(NamedTuple):
    """What the admissible mask reads of a loaded artifact: the motion model, its limits and step, the planner's
    margins and horizons (``planner``: ``RuntimeConfig.planner``), and the rollout's :class:`SampleRows`."""

    kinematics: str
    limits: dict
    dt: np.float32
    planner: dict
    rows: SampleRows
    horizon_times: np.ndarray  # (Th,) the braking horizon's sample times
    clutter_time: float  # the clutter checks' last sample time

    @classmethod
    def of(cls, kinematics: str, limits: dict, dt, planner: dict, step_samples: int, horizon_samples: int) -> DwaChecks:
        step_times = dt * fraction(step_samples)
        horizon_times = planner["brake_horizon"] * fraction(horizon_samples)
        worker_times = (
            planner["worker_horizon"] * fraction(horizon_samples)
            if planner["worker_horizon"] != 0
            else np.zeros(0, F32)
        )  # a zero horizon: the worker check is skipped
        return cls(
            kinematics,
            limits,
            dt,
            planner,
            SampleRows.of(step_times, horizon_times, worker_times),
            horizon_times,
            float(max(step_times[-1], horizon_times[-1])),
        )


def robot_window(checks: DwaChecks, robot: Robot):
    """The robot's :func:`~export.kinematics.dynamic_window` (unicycle; ``None`` otherwise), computed once per
    decision and passed to the steps that clip to it."""
    return (
        dynamic_window_scalar(robot.speed, robot.omega, checks.limits, checks.dt)
        if checks.kinematics == "unicycle"
        else None
    )


def rollout(checks: DwaChecks, robot: Robot, candidates, window=None) -> Arcs:
    """Every candidate's motion at the rollout's sample times (``kinematics.action_positions``, split coordinates)."""
    return rollout_arcs(checks.kinematics, robot, candidates, checks.limits, checks.dt, checks.rows.times, window)


def candidate_speeds(checks: DwaChecks, candidates, robot: Robot, window=None, arcs=None):
    """Linear speed of each candidate as executed (``arcs``: :func:`rollout`, whose unicycle commands are already
    clipped to the window)."""
    if checks.kinematics == "holonomic":
        return norm(candidates)
    if checks.kinematics == "rotate_then_move":
        return np.abs(candidates[:, 0])
    if arcs is not None:
        return np.abs(arcs.v)
    v, _ = clip_to_window(
        robot.speed, robot.omega, candidates[:, 0], candidates[:, 1], checks.limits, checks.dt, window
    )
    return np.abs(v)


def kinematically_feasible(checks: DwaChecks, robot: Robot, candidates, window=None):
    """``Planner.kinematically_feasible``: inside the dynamic window (unicycle) or not faster than ``v_pref``."""
    tol = F32(1e-5)
    if checks.kinematics == "unicycle":
        v_lo, v_hi, w_lo, w_hi = robot_window(checks, robot) if window is None else window
        v, w = candidates[:, 0], candidates[:, 1]
        return (v >= v_lo - tol) & (v <= v_hi + tol) & (w >= w_lo - tol) & (w <= w_hi + tol)
    return candidate_speeds(checks, candidates, robot) <= robot.v_pref + tol


def admissible(checks: DwaChecks, robot: Robot, humans: Workers, clutter: Clutter, candidates, window=None, arcs=None):
    """``Planner.admissible``: kinematic limits, clutter contact, braking distance, constant-velocity workers.

    ``window`` / ``arcs``: :func:`robot_window` and :func:`rollout` of the candidates, if already computed (one rollout
    serves the three checks and the lookahead)."""
    p = checks.planner
    window = robot_window(checks, robot) if window is None else window
    arcs = rollout(checks, robot, candidates, window) if arcs is None else arcs
    rows = checks.rows
    k = len(candidates)
    speed = candidate_speeds(checks, candidates, robot, window, arcs)
    # clutter farther from the robot than any arc point can travel, plus the radius and the margin, changes
    # no check below (Clutter.near); dropping it first keeps the cost flat in the size of the local map.
    if len(clutter) > NEAR_CULL_MIN:
        reach = float(np.max(speed)) * checks.clutter_time
        clutter, _ = clutter.near(robot.position, reach + float(robot.radius) + float(p["clutter_margin"]) + NEAR_SLACK)
    # (a few primitives: culling costs more than it saves)
    clear = clutter.distance(arcs.x[: rows.clutter].ravel(), arcs.y[: rows.clutter].ravel()).reshape(-1, k)
    clear -= robot.radius
    clearance_now = clear[0, 0]  # t = 0: the robot's own clearance (every candidate starts there)

    # 1. no clutter contact while executing the step
    step_clear = clear[rows.step]
    step_floor = np.minimum(p["clutter_margin"], clearance_now)
    contact_free = np.logical_and.reduce(step_clear >= step_floor - CONTACT_SLACK, axis=0)

    # 2. braking distance along the held arc: d_free runs from where braking can start (the candidate is
    # held for the step dt before the next decision) to the last sample before the arc is blocked
    blocked = clear[rows.horizon] < p["clutter_margin"]
    first_block = np.minimum.reduce(np.where(blocked, rows.times[rows.horizon, None], np.inf), axis=0)  # float32
    brake_time = np.maximum(first_block - checks.horizon_times[0] - checks.dt, F32(0.0))
    free_distance = np.full(k, np.inf, F32)  # unblocked: inf (not speed * inf, nan at speed 0)
    np.multiply(speed, brake_time, out=free_distance, where=np.isfinite(first_block))
    stoppable = speed <= np.sqrt(F32(2.0) * np.maximum(free_distance, F32(0.0)) * checks.limits["max_brake"]) + F32(
        1e-6
    )
    stoppable = stoppable | (clearance_now < p["clutter_margin"])

    # 3. workers at constant velocity over the worker horizon: every candidate's least predicted gap; a zero horizon
    # disables the check (the planner skips it too)
    base = kinematically_feasible(checks, robot, candidates, window) & contact_free & stoppable
    if p["worker_horizon"] != 0 and len(humans.radius):
        worker_times = rows.times[rows.worker, None]
        worker_x = (humans.position[:, 0] + worker_times * humans.velocity[:, 0]).T[:, :, None]  # (n, T, 1)
        worker_y = (humans.position[:, 1] + worker_times * humans.velocity[:, 1]).T[:, :, None]
        dx = arcs.x[rows.worker] - worker_x
        dy = arcs.y[rows.worker] - worker_y
        dx *= dx
        dy *= dy
        dx += dy  # squared centre distances (n, T, K)
        gap = np.sqrt(np.min(dx, axis=1)) - robot.radius - humans.radius[:, None]  # (n, K)
        gap_now = norm(robot.position - humans.position) - robot.radius - humans.radius
        base = base & worker_admissible(gap, p["worker_margin"], gap_now)
    return base


def worker_admissible(gap, margin, gap_now):
    """``jaxnav.planner.worker_admissible`` (``gap``: ``(n, K)``): keep ``margin`` to every worker, or no less than
    the gap now to one already nearer."""
    floor = np.minimum(F32(margin), gap_now)
    return np.logical_and.reduce(gap >= (floor - CONTACT_SLACK)[:, None], axis=0)
