"""Environment-stepping throughput: steps per second against batch size, under one jit.

Each measurement rolls ``num_steps`` steps of ``batch`` auto-resetting CrowdNav envs (5 ORCA
humans, random holonomic robot actions) inside ``lax.scan``; compile time is measured apart and
the timed call is repeated ``repeats`` times after a warm-up, the best time reported.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

from envs.crowdnav import CrowdNavEnv
from envs.policies import random_holonomic_action
from envs.wrappers import VmapAutoReset


def auto_reset_rollout(
    env,
    params,
    batch: int,
    num_steps: int,
    action_fn=random_holonomic_action,
    record=lambda terminated, truncated, reward: reward,
    reset_chunk_fraction: float = 1.0 / 32.0,
    reset_select_bytes: int = 0,
):
    """``run(key) -> ((obs, state), records)``, not jitted: ``num_steps`` steps of ``batch`` auto-resetting envs
    under ``action_fn(key, obs, params)``, the final carry and ``record(terminated, truncated, reward)`` of every
    step (``reset_chunk_fraction``, ``reset_select_bytes``: :class:`envs.wrappers.VmapAutoReset`'s options)."""
    batched = VmapAutoReset(env, chunk_fraction=reset_chunk_fraction, select_row_bytes=reset_select_bytes)

    def run(key):
        key_reset, key_run = jax.random.split(key)
        obs, state = batched.reset(jax.random.split(key_reset, batch), params)

        def step(carry, step_key):
            obs, state = carry
            action_key, env_key = jax.random.split(step_key)
            actions = jax.vmap(action_fn, in_axes=(0, 0, None))(jax.random.split(action_key, batch), obs, params)
            obs, state, reward, terminated, truncated, _ = batched.step(
                jax.random.split(env_key, batch), state, actions, params
            )
            return (obs, state), record(terminated, truncated, reward)

        return jax.lax.scan(step, (obs, state), jax.random.split(key_run, num_steps))

    return run


def make_rollout(
    env,
    params,
    batch: int,
    num_steps: int,
    action_fn=random_holonomic_action,
    reset_chunk_fraction: float = 1.0 / 32.0,
    reset_select_bytes: int = 0,
):
    """:func:`auto_reset_rollout` reduced to ``(episodes finished, total reward)``, jitted."""
    run = auto_reset_rollout(
        env,
        params,
        batch,
        num_steps,
        action_fn,
        lambda terminated, truncated, reward: (jnp.sum(terminated | truncated), jnp.sum(reward)),
        reset_chunk_fraction,
        reset_select_bytes,
    )

    def rollout(key):
        _, (episodes, rewards) = run(key)
        return jnp.sum(episodes), jnp.sum(rewards)

    return jax.jit(rollout)


def time_rollout(rollout, batch: int, num_steps: int, repeats: int, seed: int = 0) -> dict:
    """Compile ``rollout(key)`` (timed apart), then its best of ``repeats`` calls on fresh keys:
    ``{batch, steps, steps_per_second, compile_s, run_s, episodes_finished}``."""
    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.key(seed)))
    compile_s = time.perf_counter() - start
    best = float("inf")
    for r in range(repeats):
        start = time.perf_counter()
        episodes, _ = jax.block_until_ready(rollout(jax.random.key(seed + r + 1)))
        best = min(best, time.perf_counter() - start)
    return {
        "batch": int(batch),
        "steps": int(num_steps),
        "steps_per_second": batch * num_steps / best,
        "compile_s": compile_s,
        "run_s": best,
        "episodes_finished": int(episodes),
    }


def bench_env(batch_sizes, num_steps: int = 100, repeats: int = 3, num_humans: int = 5, progress=None):
    """Rows of ``{batch, steps_per_second, compile_s, run_s, episodes}`` for each batch size."""
    env = CrowdNavEnv(max_humans=num_humans)
    params = env.make_params(num_humans=num_humans)
    rows = []
    for batch in batch_sizes:
        rows.append(time_rollout(make_rollout(env, params, int(batch), num_steps), batch, num_steps, repeats))
        if progress is not None:
            progress(rows[-1])
    return rows


def decision_step(env, params, planner, plan_params, net_params, clutter=None):
    """``step(states, _) -> (states, sum of picks)``: one batched decision that nudges the robots by its action
    (so chained decisions are not hoisted), for ``lax.scan``."""
    from jaxnav import geometry

    clutter = geometry.empty_clutter() if clutter is None else clutter

    def step(states, _):
        decision = jax.vmap(lambda s: planner.act(net_params, plan_params, env, s, params, clutter))(states)
        robot = states.robot.replace(position=states.robot.position + 1e-3 * decision.action)
        return states.replace(robot=robot), jnp.sum(decision.index)

    return step


def make_decision_loop(env, params, planner, plan_params, net_params, batch: int, inner: int, clutter=None):
    """``inner`` chained batched decisions (:func:`decision_step`) from ``batch`` fresh resets, jitted."""
    step = decision_step(env, params, planner, plan_params, net_params, clutter)

    def run(key):
        _, states = jax.vmap(env.reset, (0, None))(jax.random.split(key, batch), params)
        _, picks = jax.lax.scan(step, states, None, length=inner)
        return jnp.sum(picks)

    return jax.jit(run)


POLICY_VARIANTS = {
    # name: (env kinematics, planner candidates, lookahead)
    "holonomic81_privileged": ("holonomic", "crowdnav", "privileged"),
    "holonomic81_constvel": ("holonomic", "crowdnav", "constant_velocity"),
    "husky_lattice_constvel": ("unicycle", "lattice", "constant_velocity"),
}


def policy_setup(variant: str, dtype: str, num_humans: int = 5, value_backend: str = "xla", backend_config=None):
    """``(env, env_params, planner, planner_params, net_params)`` of a :data:`POLICY_VARIANTS` entry: CrowdNav env
    with ``num_humans`` humans, a randomly initialised SARL computing in ``dtype`` (speed does not depend on it),
    its values from ``value_backend`` (with ``backend_config``; :mod:`jaxnav.value_backends`)."""
    from jaxnav import value_networks
    from jaxnav.planner import Planner, PlannerParams

    if variant not in POLICY_VARIANTS:
        raise ValueError(f"unknown policy variant {variant!r}; choose one of {sorted(POLICY_VARIANTS)}")
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be float32 or bfloat16, got {dtype!r}")
    kin, candidates, lookahead = POLICY_VARIANTS[variant]
    env = CrowdNavEnv(max_humans=num_humans, kinematics_model=kin)
    params = env.make_params(num_humans=num_humans)
    network = value_networks.make_value_network("sarl", dtype=jnp.dtype(dtype))
    planner = Planner(
        kinematics=kin,
        candidates=candidates,
        lookahead=lookahead,
        network=network,
        value_backend=value_backend,
        backend_config=backend_config,
    )
    net_params = value_networks.init_params(network, jax.random.key(0), num_humans)
    plan_params = PlannerParams(worker_horizon=1.0) if kin == "unicycle" else PlannerParams()
    return env, params, planner, plan_params, net_params


def bench_policy(
    batch_sizes,
    variant: str = "holonomic81_privileged",
    dtype: str = "float32",
    inner: int = 20,
    repeats: int = 3,
    num_humans: int = 5,
    progress=None,
    value_backend: str = "xla",
    backend_config=None,
):
    """Full decisions/s (candidates, DWA mask, SARL lookahead, masked argmax) against batch size.

    ``value_backend``: how the values are computed, by name (:func:`jaxnav.value_backends.names`: ``xla``, the
    Flax network; ``wgmma``, the Hopper kernels), with its options ``backend_config``."""
    env, params, planner, plan_params, net_params = policy_setup(
        variant, dtype, num_humans, value_backend, backend_config
    )
    rows = []
    for batch in batch_sizes:
        run = make_decision_loop(env, params, planner, plan_params, net_params, int(batch), inner)
        start = time.perf_counter()
        jax.block_until_ready(run(jax.random.key(0)))
        compile_s = time.perf_counter() - start
        best = float("inf")
        for r in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(run(jax.random.key(r + 1)))
            best = min(best, time.perf_counter() - start)
        rows.append(
            {
                "variant": variant,
                "dtype": dtype,
                "value_backend": value_backend,
                "backend_config": None if backend_config is None else dataclasses.asdict(backend_config),
                "candidates": planner.num_candidates,
                "batch": int(batch),
                "decisions_per_second": batch * inner / best,
                "ms_per_batch": 1e3 * best / inner,
                "compile_s": compile_s,
            }
        )
        if progress is not None:
            progress(rows[-1])
    return rows


# ------------------------------------------------------------------------------------------------
# construction site (envs/site.py)


def random_window_action(key, robot, params):
    """A uniformly random ``(v, omega)`` inside the robot's dynamic window."""
    from jaxnav import kinematics

    v_lo, v_hi, w_lo, w_hi = kinematics.dynamic_window(robot.speed, robot.omega, params.robot_limits, params.time_step)
    u = jax.random.uniform(key, (2,))
    return jnp.stack([v_lo + u[0] * (v_hi - v_lo), w_lo + u[1] * (w_hi - w_lo)])


def random_site_action(key, obs, params):
    """A uniform ``(v, omega)`` in the robot's dynamic window (``obs``: a site observation)."""
    return random_window_action(key, obs.robot, params)


def make_site_rollout(env, params, batch: int, num_steps: int, reset_select_bytes: int = 0):
    """``num_steps`` steps of ``batch`` auto-resetting site envs (resets draw from ``params.layout_pool``)."""
    return make_rollout(env, params, batch, num_steps, random_site_action, reset_select_bytes=reset_select_bytes)


def bench_site_env(
    batch_sizes,
    num_steps: int = 100,
    repeats: int = 3,
    num_workers: int = 4,
    pool_size: int = 8,
    sensing: bool = True,
    num_clutter_entities: int = 8,
    layout_config=None,
    progress=None,
    seed: int = 0,
    crowd_model: str = "orca",
    reset_select_bytes: int = 0,
    worker_obstacle_slots: tuple[int, int, int] | None = (4, 8, 4),
):
    """Site env steps/s against batch size: ``num_workers`` ORCA workers among the default layout's 64
    clutter slots, sensing on, random ``(v, omega)`` in the dynamic window, auto-reset from a pool of
    ``pool_size`` pre-generated feasible layouts (generation time is reported apart, not timed);
    ``crowd_model``: how workers avoid clutter and each other (``"orca"`` or ``"social_force"``);
    ``reset_select_bytes``: :func:`envs.wrappers.reset_finished`'s ``select_row_bytes``;
    ``worker_obstacle_slots``: :class:`envs.site.SiteEnv`'s (``None``: every edge)."""
    from envs import site
    from envs import site_layout as sl
    from jaxnav import ranking

    config = sl.DEFAULT_CONFIG if layout_config is None else layout_config
    env = site.SiteEnv(
        max_workers=num_workers,
        layout_config=config,
        num_clutter_entities=num_clutter_entities,
        sensing_on=sensing,
        worker_obstacle_slots=worker_obstacle_slots,
    )
    params = env.make_params(workers=dict(num_workers=num_workers, crowd_model=crowd_model))
    start = time.perf_counter()
    params = env.with_layout_pool(params, jax.random.key(seed), pool_size)
    jax.block_until_ready(params.layout_pool)
    pool_s = time.perf_counter() - start
    rows = []
    for batch in batch_sizes:
        rollout = make_site_rollout(env, params, int(batch), num_steps, reset_select_bytes)
        rows.append(
            {
                **time_rollout(rollout, batch, num_steps, repeats, seed),
                "workers": int(num_workers),
                "clutter_slots": int(config.num_objects),
                "sensing": bool(sensing),
                "crowd_model": crowd_model,
                "ranking": ranking.default_method(),  # the k-smallest form this backend traced (jaxnav/ranking.py)
                "reset_select_bytes": int(reset_select_bytes),
                "worker_obstacle_slots": None if worker_obstacle_slots is None else list(worker_obstacle_slots),
                "layout_pool": int(pool_size),
                "pool_generation_s": pool_s,
            }
        )
        if progress is not None:
            progress(rows[-1])
    return rows
