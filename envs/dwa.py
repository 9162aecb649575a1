"""The DWA-only planner driven on an env state: the one non-learned driver that training (the site's
imitation demonstrator), the evaluation (the lab's and the MJX table's DWA rows) and the episode renderer
share, so all of them run the same DWA.

On a moving goal (accompany's follow point) the DWA does not brake at the goal, and its heading critic,
which compares the end of every held arc (``brake_horizon`` s ahead) with the goal, aims at the goal
predicted to that time: against the follow point as it is now, every arc that keeps pace overshoots it,
so the robot would settle ``brake_horizon * target speed`` m behind the follow point, outside the band.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxnav.env_contract import MovingGoalEnv
from jaxnav.planner import Planner, PlannerParams

DWA_DEFAULTS = dict(clutter_margin=0.05, worker_horizon=1.0, worker_margin=0.2)
"""DWA margins of the evaluated and rendered DWA: 5 cm from clutter, 20 cm from workers propagated at
constant velocity for 1 s (10 cm let the robot brush standing workers at speed within the trackers' noise; chosen
on the lab's validation cases)."""


DWA_REVERSE_SPEEDS = 2
"""Reverse rows of the lattice the DWA-only planner drives (:func:`jaxnav.planner.window_lattice`): the Husky can back
out of a corner or away from a worker where that keeps the DWA's margins."""


def goal_is_moving(env, state) -> jnp.ndarray:
    """The env's ``goal_is_moving(state)`` (the site: accompany); ``False`` for an env without one."""
    return jnp.asarray(env.goal_is_moving(state) if isinstance(env, MovingGoalEnv) else False)


def predicted_goal(env, state, obs, horizon) -> jnp.ndarray:
    """The robot's goal ``horizon`` s ahead at the env's ``goal_velocity(state)`` (constant velocity;
    accompany: the follow point moves with the target; :meth:`envs.site.SiteEnv.goal_ahead`, whatever
    lead the observation shows); the goal itself for an env without one."""
    if env is None or not hasattr(env, "goal_ahead"):
        return obs.robot.goal
    return env.goal_ahead(state, horizon)


FOLLOW_GAIN = 1.0
"""1/s: a DWA following a worker drives at the goal's speed plus this times its distance behind the goal."""

FOLLOW_CLOSING_SPEED = 0.15
"""m/s: the most a follower closes on its goal by within :data:`FOLLOW_SLOW_DISTANCE` of it. A follower is behind
the worker, outside their view, where approaching faster than 0.2 m/s startles them (METRICS.md
``surprise_approach_speed``); it also stops the follower short when the worker stops."""

FOLLOW_SLOW_DISTANCE = 0.5
"""m from the follow goal within which the closing speed is held to :data:`FOLLOW_CLOSING_SPEED`: the follow goal's
distance to the far edge of the accompany band (1.5 m gap), so a follower catches up at speed only outside the
band."""

AIM_BEYOND = 1.0
"""m: a DWA following a walking worker aims its heading critic at least this far beyond the held arcs' reach, along
the direction to the predicted follow goal. The heading critic scores the direction from each arc's end to the goal;
with the goal nearer than the arc's reach, every faster arc overshoots it and scores as if pointing away, so the
heading critic (weight 1) held a follower at the walking speed and the velocity critic could not close the lag."""


def follows_worker(env, state) -> jnp.ndarray:
    """The env's ``follows_worker(state)`` (the site: in accompany, walking or standing); ``False`` otherwise."""
    return jnp.asarray(env.follows_worker(state) if hasattr(env, "follows_worker") else goal_is_moving(env, state))


def following_speed(env, state, obs, max_speed) -> jnp.ndarray:
    """The speed that keeps the follow goal's distance (m/s) where the goal follows a worker (:func:`follows_worker`),
    ``max_speed`` elsewhere.

    The goal's speed plus :data:`FOLLOW_GAIN` times how far the robot is behind the goal (along the goal's motion,
    negative when ahead; towards a standing goal: the distance to it), the closing part held to
    :data:`FOLLOW_CLOSING_SPEED` within :data:`FOLLOW_SLOW_DISTANCE` of the goal; in ``[0, max_speed]``. Without it
    the DWA's velocity critic drives a follower at full speed or leaves it wherever the target's start left it:
    nothing in heading, clearance and speed measures the distance."""
    velocity = env.goal_velocity(state) if isinstance(env, MovingGoalEnv) else jnp.zeros(2)
    speed = jnp.linalg.norm(velocity)
    goal = state.est_robot.goal if hasattr(state, "est_robot") else obs.robot.goal  # the site's follow goal, unled
    to_goal = goal - obs.robot.position
    distance = jnp.linalg.norm(to_goal)
    behind = jnp.where(speed > 1e-6, jnp.dot(to_goal, velocity / jnp.maximum(speed, 1e-9)), distance)
    cap = FOLLOW_CLOSING_SPEED + FOLLOW_GAIN * jnp.maximum(behind - FOLLOW_SLOW_DISTANCE, 0.0)
    follow = jnp.clip(speed + jnp.minimum(FOLLOW_GAIN * behind, cap), 0.0, max_speed)
    return jnp.where(follows_worker(env, state), follow, max_speed)


def aim_point(position, goal, reach) -> jnp.ndarray:
    """``goal`` moved away from ``position`` along their line to at least ``reach`` m from it (:data:`AIM_BEYOND`)."""
    offset = goal - position
    distance = jnp.linalg.norm(offset)
    far = position + offset / jnp.maximum(distance, 1e-6) * jnp.maximum(distance, reach)
    return jnp.where(distance > 1e-3, far, goal)


def moving_goal_dwa(planner: Planner, plan: PlannerParams, env, state, obs, params, clutter, humans=None):
    """``planner.dwa_decide`` on an env state as every DWA-only planner runs it: on a moving goal the
    at-goal brake is off and the heading critic aims along the line to the goal predicted to the end of the held
    arcs (:func:`predicted_goal`), beyond their reach (:data:`AIM_BEYOND`); where the goal follows a worker the
    velocity critic asks for :func:`following_speed`. ``humans``: the agents of the worker check and the clearance
    critic; default the observed workers (``obs.workers``, without the site's clutter entities, which the clutter
    check covers with its own margin), else ``obs.humans``."""
    horizon = jnp.maximum(plan.brake_horizon, params.time_step)  # the critics' held-arc time
    moving = goal_is_moving(env, state)
    goal = predicted_goal(env, state, obs, horizon)
    reach = params.robot_limits.max_speed * horizon + AIM_BEYOND
    goal = jnp.where(moving, aim_point(obs.robot.position, goal, reach), goal)
    robot = obs.robot.replace(goal=goal)
    return planner.dwa_decide(
        plan,
        params,
        robot,
        getattr(obs, "workers", obs.humans) if humans is None else humans,
        clutter,
        brake_at_goal=~moving,
        desired_speed=following_speed(env, state, obs, params.robot_limits.max_speed),
    )


def roll_site_episode(task: str = "send", seed: int = 0, steps: int = 80, workers: int = 3) -> dict:
    """One short SiteEnv episode on a generated layout, driven by the DWA-only lattice planner (as the lab's DWA).

    Returns host arrays for the renderer: ``layout``, ``robot_positions`` ``(T + 1, 2)``, ``robot_headings``,
    ``worker_positions`` / ``worker_mask`` ``(T + 1, N, ...)``, the camera ``fov`` ``(angle, range)``, the
    ``robot_radius``, the final ``outcome`` name and the number of ``steps`` taken.
    """
    from envs import site
    from envs import site_layout as sl

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    env = site.SiteEnv(max_workers=workers)
    params = env.make_params(workers=dict(num_workers=workers))
    key_layout, key_reset = jax.random.split(jax.random.PRNGKey(seed))
    layout = sl.unbatch(sl.generate_layouts(key_layout, 1, params.layout, env.layout_config), 0)
    reset, step = jax.jit(env.reset_with_layout), jax.jit(env.step)
    planner = Planner(kinematics="unicycle", candidates="lattice", reverse_speeds=DWA_REVERSE_SPEEDS)
    plan = PlannerParams(**DWA_DEFAULTS)
    decide = jax.jit(
        lambda obs, state: moving_goal_dwa(planner, plan, env, state, obs, params, env.clutter(state, params))
    )
    obs, state = reset(key_reset, layout, params, site.TASKS.index(task))
    robots, headings, positions, masks, outcome = [], [], [], [], 0

    def record(state):
        robots.append(np.asarray(state.robot.position))
        headings.append(float(state.robot.heading))
        positions.append(np.asarray(state.workers.position))
        masks.append(np.asarray(state.workers.mask))

    for t in range(steps):
        record(state)
        action = decide(obs, state).action
        obs, state, _, terminated, truncated, info = step(jax.random.PRNGKey(t), state, action, params)
        outcome = int(info["outcome"])
        if bool(terminated | truncated):
            break
    record(state)
    sensor = params.sensor
    fov = float(
        np.asarray(
            jnp.max(sensor.camera_yaw + sensor.camera_half_fov) - jnp.min(sensor.camera_yaw - sensor.camera_half_fov)
        )
    )
    return dict(
        layout=layout,
        robot_positions=np.stack(robots),
        robot_headings=np.array(headings),
        worker_positions=np.stack(positions),
        worker_mask=np.stack(masks),
        fov=(fov, float(sensor.camera_max_range[0])),
        robot_radius=float(params.robot_radius),
        outcome=site.OUTCOME_NAMES[outcome],
        steps=len(robots) - 1,
    )
