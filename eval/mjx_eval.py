"""Closed-loop sim-to-sim check: the same planner on the same site cases, kinematic sim vs MJX.

A *case* is a layout from the params' pool, a reset key and a task. For each case:

1. **Kinematic episode** (:func:`kinematic_episodes`): the planner drives :class:`envs.site.SiteEnv`
   exactly as in training and evaluation (exact unicycle arcs). The workers' motion is recorded for
   the whole horizon (``num_steps``): after the episode ends the robot is held still and the workers
   carry on, so the replay always covers the MJX episode, which may last longer.
2. **MJX episode** (:func:`mjx_episodes`): the same reset (same key: same start, goal, task, sensing
   keys), the rover of :mod:`envs.mjx_rover` on the same layout, workers as mocap capsules replaying
   step 1's worker motion; every control step the planner sees the *measured* pose and twist (its
   dynamic window starts from the measured twist), the wheel controller tracks the chosen
   ``(v, omega)``, and the site's bookkeeping (collisions, success, rewards, sensing) runs on the
   achieved motion (:func:`posed_step`, the body of ``SiteEnv.step`` with the robot's and the workers'
   next states given).

**Metrics** (per case, and averaged per batch in :func:`summarize`): outcome rates (success, worker
collision, clutter collision, timeout, accompany failure) judged by the *same* rules on both sides (the
kinematic sim's disc footprint and swept checks, applied to the achieved motion), so any difference
is the dynamics; ``min_gap``: closest robot-worker surface gap of the episode; tracking error: mean
``|command - achieved|`` of ``v`` and ``omega`` over the active control steps (kinematic side: the
command after window clipping is applied exactly, so this is the clipping only; MJX side: measured
twist at the end of each control step, and averaged over it); MJX only: ``contact`` (the chassis box
touched clutter or a worker in the physics, a stricter footprint than the disc) and ``divergence``
(mean / max distance between the two robots while both episodes run).

Everything is vmapped over cases; payload and floor friction are traced, so a sweep over them
reuses one compiled program.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import mjx_rover as mr
from envs import site
from envs import site_layout as sl
from envs.dwa import DWA_DEFAULTS
from jaxnav.planner import Planner, PlannerParams

OUTCOME_KEYS = ("success", "collision", "clutter_collision", "timeout", "accompany_failed")
_CODES = (site.REACH_GOAL, site.COLLISION, site.CLUTTER_COLLISION, site.TIMEOUT, site.ACCOMPANY_FAILED)


class Cases(NamedTuple):
    """A batch of site cases: layouts (leading axis C), reset keys (C, 2) and task indices (C,)."""

    layouts: sl.SiteLayout
    keys: jnp.ndarray
    tasks: jnp.ndarray


def make_cases(params: site.SiteParams, key, num_cases: int, task: int = -1) -> Cases:
    """``num_cases`` cases cycling over ``params.layout_pool``; ``task = -1`` draws each task."""
    if params.layout_pool is None:
        raise ValueError("make_cases needs params with a layout_pool (SiteEnv.with_layout_pool)")
    if int(num_cases) < 1:
        raise ValueError(f"num_cases must be >= 1, got {num_cases}")
    index = jnp.arange(num_cases) % params.layout_pool.size
    layouts = jax.tree.map(lambda x: x[index], params.layout_pool.layout)
    return Cases(
        layouts=layouts, keys=jax.random.split(key, num_cases), tasks=jnp.full((num_cases,), int(task), jnp.int32)
    )


def dwa_policy(planner: Planner, plan_params: PlannerParams) -> Callable:
    """The DWA-only planner as ``policy(env, obs, state, params) -> (v, omega)``; on a moving goal
    (accompany) it aims ahead and does not brake at the goal, as the lab's DWA (:mod:`envs.dwa`)."""
    from envs.dwa import moving_goal_dwa

    def policy(env, obs, state, params):
        return moving_goal_dwa(
            planner, plan_params, env, state, obs, params, env.clutter(state, params), humans=obs.workers
        ).action

    return policy


def sarl_policy(planner: Planner, plan_params: PlannerParams, net_params) -> Callable:
    """A value-network planner (``planner.network`` set) as ``policy(env, obs, state, params)``."""
    if planner.network is None:
        raise ValueError("sarl_policy needs a Planner with a value network")

    def policy(env, obs, state, params):
        return planner.act(net_params, plan_params, env, state, params, clutter=env.clutter(state, params)).action

    return policy


def posed_step(env: site.SiteEnv, state: site.SiteState, robot_next, workers_next, params: site.SiteParams):
    """``SiteEnv.step`` with the robot's and the workers' next states given (MJX pose, worker replay).

    With ``robot_next = env.robot_next(state.robot, action, params)`` and ``workers_next =
    env.worker_step(state, params)`` it equals ``env.step`` (tested).
    """
    reward, code, extras = env.outcome(state, workers_next, robot_next, params)
    nxt = env.advance(state, robot_next, workers_next, extras, params)
    terminated = (
        (code == site.COLLISION)
        | (code == site.CLUTTER_COLLISION)
        | (code == site.REACH_GOAL)
        | (code == site.ACCOMPANY_FAILED)
    )
    truncated = code == site.TIMEOUT
    return env.observe(nxt), nxt, reward, terminated, truncated, code, extras["dmin"]


class Replay(NamedTuple):
    """Worker motion of a kinematic episode, one row per state (T + 1): the MJX workers replay it."""

    workers: object  # WorkerState with a leading time axis


def kinematic_episodes(env: site.SiteEnv, policy: Callable, params: site.SiteParams, cases: Cases, num_steps: int):
    """Kinematic closed loop, vmapped over cases. Returns ``(per-case metrics dict, Replay, robot positions)``."""

    def one(layout, key, task):
        obs, state = env.reset_with_layout(key, layout, params, task)

        def body(carry, _):
            obs, state, done = carry
            action = policy(env, obs, state, params)
            moved = env.robot_next(state.robot, action, params)
            held = state.robot.replace(speed=jnp.float32(0), omega=jnp.float32(0), velocity=jnp.zeros(2))
            robot_next = jax.tree.map(lambda a, b: jnp.where(done, a, b), held, moved)
            workers_next = env.worker_step(state, params)
            obs2, state2, _, term, trunc, code, dmin = posed_step(env, state, robot_next, workers_next, params)
            applied = jnp.stack([moved.speed, moved.omega])
            out = dict(
                code=code,
                dmin=dmin,
                done_before=done,
                cmd=action,
                achieved=applied,
                position=robot_next.position,
                workers=workers_next,
            )
            return (obs2, state2, done | term | trunc), out

        _, out = jax.lax.scan(body, (obs, state, jnp.bool_(False)), None, length=num_steps)
        first = jax.tree.map(lambda x: x[None], state.workers)
        workers = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, out["workers"])
        return out, workers, state.robot.position

    out, workers, start = jax.vmap(one)(cases.layouts, cases.keys, cases.tasks)
    metrics = _summarize_trajectories(out["code"], out["dmin"], out["done_before"], out["cmd"], out["achieved"])
    return metrics, Replay(workers=workers), out["position"]


def _summarize_trajectories(code, dmin, done_before, cmd, achieved, mean_achieved=None):
    """Per-case metrics from per-step arrays ``(C, T, ...)``."""
    active = ~done_before
    first_code = jnp.where(active, code, 0)
    result = {k: jnp.any(first_code == c, axis=1).astype(jnp.float32) for k, c in zip(OUTCOME_KEYS, _CODES)}
    steps = jnp.maximum(jnp.sum(active, axis=1), 1)
    result["steps"] = jnp.sum(active, axis=1).astype(jnp.float32)
    result["min_gap"] = jnp.min(jnp.where(active, dmin, jnp.inf), axis=1)
    err = jnp.abs(cmd - achieved)
    result["v_error"] = jnp.sum(jnp.where(active, err[..., 0], 0.0), 1) / steps
    result["omega_error"] = jnp.sum(jnp.where(active, err[..., 1], 0.0), 1) / steps
    if mean_achieved is not None:
        err = jnp.abs(cmd - mean_achieved)
        result["v_error_step_mean"] = jnp.sum(jnp.where(active, err[..., 0], 0.0), 1) / steps
        result["omega_error_step_mean"] = jnp.sum(jnp.where(active, err[..., 1], 0.0), 1) / steps
    return result


def mjx_episodes(
    env: site.SiteEnv,
    rover: mr.MjxRover,
    policy: Callable,
    params: site.SiteParams,
    rover_params: mr.RoverParams,
    cases: Cases,
    replay: Replay,
    num_steps: int,
):
    """MJX closed loop on the same cases with the workers replaying ``replay``. Returns ``(metrics, positions)``."""
    dt = params.time_step

    def one(layout, key, task, workers):
        obs, state = env.reset_with_layout(key, layout, params, task)
        model = rover.site_model(rover_params, layout)
        rs = rover.reset(model, state.robot.position, state.robot.heading, workers.position[0], workers.mask[0])

        def body(carry, t):
            obs, state, rs, done, contact = carry
            action = jnp.where(done, 0.0, policy(env, obs, state, params))
            w0 = jax.tree.map(lambda x: x[t], workers)
            w1 = jax.tree.map(lambda x: x[t + 1], workers)
            rs2, tel = rover.control_step(model, rs, action, rover_params, w0.position, w1.position, w1.mask, w1.radius)
            pos, heading, v, w = rover.pose(rs2)
            moved = state.robot.replace(
                position=pos, heading=heading, speed=v, omega=w, velocity=(pos - state.robot.position) / dt
            )
            held = state.robot.replace(speed=jnp.float32(0), omega=jnp.float32(0), velocity=jnp.zeros(2))
            robot_next = jax.tree.map(lambda a, b: jnp.where(done, a, b), held, moved)
            obs2, state2, _, term, trunc, code, dmin = posed_step(env, state, robot_next, w1, params)
            touched = (jnp.minimum(tel.clutter_gap, tel.worker_gap) < 0) & ~done
            out = dict(
                code=code,
                dmin=dmin,
                done_before=done,
                cmd=action,
                achieved=tel.achieved,
                mean_achieved=tel.mean_achieved,
                position=robot_next.position,
            )
            return (obs2, state2, rs2, done | term | trunc, contact | touched), out

        init = (obs, state, rs, jnp.bool_(False), jnp.bool_(False))
        (_, _, _, _, contact), out = jax.lax.scan(body, init, jnp.arange(num_steps))
        return out, contact

    out, contact = jax.vmap(one)(cases.layouts, cases.keys, cases.tasks, replay.workers)
    metrics = _summarize_trajectories(
        out["code"], out["dmin"], out["done_before"], out["cmd"], out["achieved"], out["mean_achieved"]
    )
    metrics["contact"] = contact.astype(jnp.float32)
    return metrics, out["position"], out["done_before"]


def summarize(metrics: dict) -> dict:
    """Batch means (``min_gap``: mean of the per-case minima, and the batch minimum)."""
    result = {k: float(np.mean(np.asarray(v))) for k, v in metrics.items() if k != "min_gap"}
    gaps = np.asarray(metrics["min_gap"])
    finite = gaps[np.isfinite(gaps)]
    result["min_gap_mean"] = float(finite.mean()) if finite.size else float("inf")
    result["min_gap_min"] = float(finite.min()) if finite.size else float("inf")
    return result


def compare(
    env: site.SiteEnv,
    policy: Callable,
    params: site.SiteParams,
    cases: Cases,
    num_steps: int,
    payloads=(0.0, 35.0),
    frictions=(0.8,),
    rover_config: mr.RoverConfig | None = None,
    rover_overrides: dict | None = None,
) -> dict:
    """The sim-to-sim table: the kinematic row, then one MJX row per (payload, friction)."""
    if int(num_steps) < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    clutter = jax.tree.map(lambda x: x[0], cases.layouts).clutter
    rover_config = rover_config or mr.RoverConfig.for_clutter(
        clutter, env.max_workers, control_dt=float(params.time_step)
    )
    if abs(float(params.time_step) - rover_config.control_dt) > 1e-6:
        raise ValueError(
            f"the rover's control_dt {rover_config.control_dt} must equal the site time_step {float(params.time_step)}"
        )
    rover = mr.MjxRover(rover_config)
    t0 = time.perf_counter()
    kin = jax.jit(lambda c: kinematic_episodes(env, policy, params, c, num_steps))
    kin_metrics, replay, kin_pos = jax.block_until_ready(kin(cases))
    rows = [
        dict(
            backend="kinematic",
            payload_mass=None,
            floor_friction=None,
            **summarize(kin_metrics),
            wall_seconds_incl_compile=time.perf_counter() - t0,
        )
    ]
    run = jax.jit(lambda rp, c, r: mjx_episodes(env, rover, policy, params, rp, c, r, num_steps))
    kin_active = ~_done_mask(kin_metrics, num_steps)
    for payload, friction in itertools.product(payloads, frictions):
        rp = mr.make_rover_params(payload_mass=payload, floor_friction=friction, **(rover_overrides or {}))
        t0 = time.perf_counter()
        metrics, pos, done_before = jax.block_until_ready(run(rp, cases, replay))
        both = np.asarray(kin_active) & ~np.asarray(done_before)
        dist = np.linalg.norm(np.asarray(pos) - np.asarray(kin_pos), axis=-1)
        row = dict(backend="mjx", payload_mass=float(payload), floor_friction=float(friction), **summarize(metrics))
        row["divergence_mean"] = float(dist[both].mean()) if both.any() else 0.0
        row["divergence_max"] = float(dist[both].max()) if both.any() else 0.0
        row["wall_seconds_incl_compile"] = time.perf_counter() - t0
        rows.append(row)
    return dict(
        rows=rows,
        cases=int(cases.keys.shape[0]),
        num_steps=int(num_steps),
        rover_config=rover.config.__dict__,
        physics_steps_per_control_step=rover.config.substeps,
    )


def _done_mask(metrics, num_steps):
    steps = np.asarray(metrics["steps"]).astype(int)
    return np.arange(num_steps)[None, :] >= steps[:, None]


def run_job(
    *,
    workers: int,
    pool_size: int,
    episodes: int = 64,
    task: str = "any",
    seed: int = 0,
    policy_run: str | None = None,
    num_steps: int | None = None,
    payloads=None,
    frictions=None,
    log: Callable[[str], None] = print,
) -> tuple[dict, str, int]:
    """The job behind ``jaxnav eval mjx``: ``episodes`` cases on a pool of ``pool_size`` generated layouts (``task``
    one of the site's tasks or ``"any"``), driven by the lab's DWA, or by the DWA + SARL method of the trained run
    ``policy_run``, in the kinematic sim and in MJX (:func:`compare`). Returns ``(result, policy name, steps)``;
    ``num_steps`` defaults to the episode time limit."""
    from eval import lab  # the learned method, as the lab builds it (same mask margins as the DWA row)

    if task not in site.TASKS + ("any",):
        raise ValueError(f"--task must be one of {site.TASKS + ('any',)}, got {task!r}")
    env = site.SiteEnv(max_workers=workers)
    params = env.make_params(workers=dict(num_workers=workers))
    key_pool, key_cases = jax.random.split(jax.random.PRNGKey(seed))
    log(f"generating {pool_size} feasible layouts ...")
    params = env.with_layout_pool(params, key_pool, pool_size)
    cases = make_cases(params, key_cases, episodes, -1 if task == "any" else site.TASKS.index(task))
    if policy_run is None:
        policy = dwa_policy(Planner(kinematics="unicycle", candidates="lattice"), PlannerParams(**DWA_DEFAULTS))
        policy_name = "dwa"
    else:
        method = lab.method_from_run(env, policy_run, "sarl")
        inner = method.make_policy(method.params)
        policy, policy_name = (lambda env_, obs, state, p: inner(None, state, obs, p)[0]), f"sarl ({policy_run})"
    steps = num_steps or int(round((float(params.time_limit) - 1.0) / float(params.time_step))) + 1
    result = compare(env, policy, params, cases, steps, payloads=payloads, frictions=frictions)
    return result, policy_name, steps
