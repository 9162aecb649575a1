"""Batched, jitted rollouts that write the shared per-step log (:class:`eval.steplog.StepLog`).

Every evaluated method is a pure ``policy(key, state, obs, params) -> (action (2,), brake_only ())``
(``params`` = the environment params; the method's own parameters, such as network weights, are
closed over by :meth:`Method.policy`, which is called *inside* the jitted program so they stay
traced arguments: new weights never recompile). One :func:`site_rollout` call rolls a batch of
SiteEnv episodes (``lax.scan`` over steps, ``vmap`` over episodes, each with its own layout,
params and task); :func:`crowdnav_rollout` does the same on CrowdNav (workers = humans, no clutter).

Methods (:data:`SITE_METHODS`):

``dwa``
    :meth:`jaxnav.planner.Planner.dwa_decide` on the Husky ``(v, omega)`` lattice: the paper's
    non-RL baseline (heading / clearance / velocity critics over the DWA-admissible candidates).
``sarl``
    :meth:`Planner.act` with a value network: the same lattice and DWA mask, then the masked argmax
    of ``R + gamma V(s')`` with the ``privileged`` or ``constant_velocity`` lookahead.
``orca`` / ``social_force``
    a holonomic preferred velocity towards the goal (RVO2-exact ORCA against the seen workers and
    the layout's obstacle edges; or the Helbing-Molnar social force of the seen workers and every
    obstacle edge on the robot), turned into a unicycle command by :func:`heading_controller`.

Both planner methods see the same observation (estimated robot, seen workers + clutter entities in
``obs.humans``) and the layout's clutter (the map). ``brake_only`` is the DWA signal "every forward
path is unsafe": only candidate 0 (the brake) is admissible, or nothing is. Without a DWA layer it is
``False``.

What the log records (all *true* states): positions before the step, the robot's executed chord
velocity / twist, the workers' velocity, radius, goal and preferred speed *during* the step (the
environment's next worker state, whose radius is the one the collision check uses), the worker's
facing direction (its walking direction, else the last one; at the start standing workers face the
formwork wall they work at, CrowdNav humans their goal), the robot's clearance to the clutter after
the step (``inf`` on CrowdNav), the step outcome and the DWA ``brake_only`` flag.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.dwa import DWA_DEFAULTS, DWA_REVERSE_SPEEDS, goal_is_moving, moving_goal_dwa, predicted_goal
from envs.site import MOVING_SPEED, SiteEnv, SiteParams, heading_of, standing_heading, state_site_map
from eval.steplog import StepLog
from jaxnav import kinematics, orca, social_force
from jaxnav.planner import Planner, PlannerParams
from jaxnav.types import AgentSet, RobotState

SITE_METHODS = ("dwa", "sarl", "orca", "social_force")
CROWDNAV_METHODS = ("sarl", "orca")
Policy = Callable[[Any, Any, Any, Any], tuple[jnp.ndarray, jnp.ndarray]]

# ------------------------------------------------------------------------------------------------
# method parameters


def make_plan_params(**overrides) -> PlannerParams:
    """:class:`PlannerParams` with the lab's DWA margins (:data:`envs.dwa.DWA_DEFAULTS`) and ``overrides``."""
    names = set(PlannerParams.__dataclass_fields__)
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown planner parameter(s) {unknown}; known: {sorted(names)}")
    values = {**DWA_DEFAULTS, **overrides}
    return PlannerParams(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})


@struct.dataclass
class HeadingControl:
    """Holonomic velocity -> unicycle ``(v, omega)`` (:func:`heading_controller`)."""

    turn_time: jnp.ndarray = 0.5  # s: omega = heading error / turn_time (clipped to max_omega)


@struct.dataclass
class CrowdRobotParams:
    """Parameters of the ORCA and social-force robots."""

    safety_space: jnp.ndarray = 0.05  # m added to the robot's radius (as the DWA's clutter margin)
    orca: orca.OrcaParams = orca.OrcaParams()
    social_force: social_force.SocialForceParams = social_force.SocialForceParams()
    control: HeadingControl = HeadingControl()


def heading_controller(
    robot: RobotState, velocity, limits: kinematics.UnicycleLimits, dt, control: HeadingControl
) -> jnp.ndarray:
    """A unicycle command ``(v, omega)`` tracking a holonomic ``velocity`` (2,), within the limits.

    Turn towards the velocity's direction at ``omega = error / turn_time`` (a first-order heading
    loop, capped at ``max_omega``); drive at the velocity's component along the current heading
    (``|u| cos(error)``, zero beyond 90 degrees of error, so the robot turns in place first and
    never reverses); then clip both to the dynamic window (acceleration limits). A zero velocity
    brakes and holds the heading.
    """
    velocity = jnp.asarray(velocity, jnp.float32)
    speed = jnp.linalg.norm(velocity)
    desired = jnp.where(speed > 1e-6, jnp.arctan2(velocity[1], velocity[0]), robot.heading)
    error = kinematics.wrap_angle(desired - robot.heading)
    omega = jnp.clip(error / control.turn_time, -limits.max_omega, limits.max_omega)
    v = jnp.clip(speed * jnp.maximum(jnp.cos(error), 0.0), jnp.maximum(limits.min_speed, 0.0), limits.max_speed)
    v, omega = kinematics.clip_to_window(robot.speed, robot.omega, v, omega, limits, dt)
    return jnp.stack([v, omega]).astype(jnp.float32)


def brake_only(admissible) -> jnp.ndarray:
    """The DWA admitted only the brake (candidate 0), or nothing."""
    return ~jnp.any(admissible[1:])


# ------------------------------------------------------------------------------------------------
# methods


class FeaturePlanner(Planner):
    """A :class:`Planner` whose value network reads the features it was trained with.

    A network trained on CrowdNav's holonomic robot saw ``theta = 0``; on the Husky lattice the
    planner would feed ``theta = heading - goal bearing``. ``features`` picks which (``holonomic``
    or ``unicycle``), so a generically trained (vanilla) network is evaluated in distribution.
    """

    def __init__(self, *args, features: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self._features = features

    @property
    def feature_kinematics(self) -> str:
        return self._features or super().feature_kinematics


@dataclasses.dataclass(frozen=True)
class Method:
    """An evaluated method: a name, a label for tables, its traced ``params`` and the policy maker.

    ``make_policy(params) -> policy`` is called inside the jitted rollout; ``info`` records where
    the method came from (run directory, checkpoint step, lookahead, features) for the reports.
    """

    name: str
    label: str
    make_policy: Callable[[Any], Policy]
    params: Any
    info: dict = dataclasses.field(default_factory=dict)
    # methods with equal keys (and params of the same shapes) build the same program from their traced
    # params, so the lab compiles it once for all of them (two SARL runs of one architecture); None: unique
    program_key: Any = None

    def policy(self, params=None) -> Policy:
        return self.make_policy(self.params if params is None else params)


def lattice_planner(
    network=None,
    lookahead: str = "constant_velocity",
    features: str | None = None,
    lattice_speeds: int = 8,
    lattice_omegas: int = 10,
    reverse_speeds: int = 0,
) -> Planner:
    """The Husky ``(v, omega)`` lattice planner (DWA only without ``network``); ``reverse_speeds`` reverse rows
    (:func:`jaxnav.planner.window_lattice`)."""
    return FeaturePlanner(
        kinematics="unicycle",
        candidates="lattice",
        lookahead=lookahead,
        network=network,
        lattice_speeds=lattice_speeds,
        lattice_omegas=lattice_omegas,
        reverse_speeds=reverse_speeds,
        features=features,
    )


def dwa_method(
    env, plan_params: PlannerParams | None = None, planner: Planner | None = None, name: str = "dwa", label: str = "DWA"
) -> Method:
    """The DWA-only baseline on the site (the paper's non-RL row): :func:`envs.dwa.moving_goal_dwa`, which
    on a moving goal (accompany's follow point) aims at the goal predicted to the end of the held arcs and
    does not brake at the goal."""
    planner = lattice_planner(reverse_speeds=DWA_REVERSE_SPEEDS) if planner is None else planner

    def make_policy(plan):
        def policy(key, state, obs, params):
            del key
            decision = moving_goal_dwa(planner, plan, env, state, obs, params, env.clutter(state, params))
            return decision.action, brake_only(decision.admissible)

        return policy

    return Method(
        name,
        label,
        make_policy,
        make_plan_params() if plan_params is None else plan_params,
        {"planner": "dwa", "candidates": planner.num_candidates},
    )


REWARD_FIELDS = (
    "success_reward",
    "collision_penalty",
    "clutter_collision_penalty",
    "discomfort_dist",
    "discomfort_penalty_factor",
    "accompany_reward",
    "accompany_failure_penalty",
    "danger_penalty",
    "danger_range",
    "danger_approach_speed",
    "surprise_approach_speed",
    "worker_fov_half_angle",
)


def reward_model(env_params) -> dict:
    """The site reward fields (:data:`REWARD_FIELDS`) of a run's env params, as float32 scalars: what its
    planner's lookahead scored candidates with in training. Fields a CrowdNav run lacks take the site's
    defaults (CrowdNav's shared ones, ``success_reward`` ... ``discomfort_penalty_factor``, have the same
    defaults on the site)."""
    defaults = SiteParams()
    return {name: jnp.float32(np.asarray(getattr(env_params, name, getattr(defaults, name)))) for name in REWARD_FIELDS}


def sarl_method(
    env,
    network,
    net_params,
    lookahead: str = "constant_velocity",
    features: str | None = None,
    plan_params: PlannerParams | None = None,
    name: str = "sarl",
    label: str = "DWA+SARL",
    info: dict | None = None,
    lattice_speeds: int = 8,
    lattice_omegas: int = 10,
    reward: dict | None = None,
    reverse_speeds: int = 0,
) -> Method:
    """DWA mask + value-network lookahead on the site (``env`` = SiteEnv) or on CrowdNav (``env`` =
    CrowdNavEnv: CrowdNav's own candidates, no clutter). ``params`` = ``(plan_params, net_params, reward)``.

    ``reward`` (site only; :func:`reward_model`): the reward fields the lookahead scores candidates with,
    replacing the episode's (the env's reward is not otherwise used in an evaluation: metrics come from the
    logs). ``None``: the episode's own."""
    if network is None:
        raise ValueError(f"method {name!r} needs a value network")
    on_site = isinstance(env, SiteEnv)
    if on_site:
        planner = lattice_planner(network, lookahead, features, lattice_speeds, lattice_omegas, reverse_speeds)
    else:
        planner = FeaturePlanner(
            kinematics=env.kinematics_model,
            candidates="lattice" if env.kinematics_model == "unicycle" else "crowdnav",
            lookahead=lookahead,
            network=network,
            features=features,
        )
    plan_params = (make_plan_params() if on_site else PlannerParams()) if plan_params is None else plan_params
    if reward is not None and not on_site:
        raise ValueError(f"method {name!r}: a reward model applies to the site only")
    unknown = sorted(set(reward or {}) - set(REWARD_FIELDS))
    if unknown:
        raise ValueError(f"method {name!r}: unknown reward field(s) {unknown}; known: {list(REWARD_FIELDS)}")
    reward = {k: jnp.float32(v) for k, v in (reward or {}).items()}

    def make_policy(method_params):
        plan, weights, reward_fields = method_params

        def policy(key, state, obs, params):
            del key
            params = params.replace(**reward_fields) if reward_fields else params
            clutter = env.clutter(state, params) if on_site else None
            decision = planner.act(weights, plan, env, state, params, clutter)
            return decision.action, brake_only(decision.admissible)

        return policy

    meta = {
        "planner": "sarl",
        "lookahead": lookahead,
        "features": planner.feature_kinematics,
        "candidates": planner.num_candidates,
        **(info or {}),
    }
    key = (
        "sarl",
        id(env),
        repr(network),
        lookahead,
        planner.feature_kinematics,
        lattice_speeds,
        lattice_omegas,
        reverse_speeds,
    )
    if reward:
        meta["reward"] = {k: float(v) for k, v in reward.items()}
    return Method(name, label, make_policy, (plan_params, net_params, reward), meta, program_key=key)


def _orca_velocity(obs, state, params, robot_params: CrowdRobotParams, max_obstacle_lines: int):
    robot, workers = obs.robot, obs.workers
    radius = robot.radius + robot_params.safety_space
    order, valid = orca.nearest_neighbors(
        robot.position, workers.position, workers.mask, robot_params.orca.neighbor_dist, workers.position.shape[0]
    )
    pref = orca.goal_pref_velocity(robot.position, robot.goal, robot.v_pref)
    return orca.orca_velocity(
        robot.position,
        robot.velocity,
        radius,
        params.robot_limits.max_speed,
        pref,
        workers.position[order],
        workers.velocity[order],
        workers.radius[order],
        valid,
        state_site_map(state, params).edges,
        robot_params.orca.replace(time_step=params.time_step),
        max_obstacle_lines,
    )


def _social_force_velocity(obs, state, params, robot_params: CrowdRobotParams):
    robot, workers = obs.robot, obs.workers
    agents = AgentSet(
        position=jnp.concatenate([robot.position[None], workers.position]),
        velocity=jnp.concatenate([robot.velocity[None], workers.velocity]),
        radius=jnp.concatenate([(robot.radius + robot_params.safety_space)[None], workers.radius]),
        goal=jnp.concatenate([robot.goal[None], workers.position + workers.velocity]),
        v_pref=jnp.concatenate([robot.v_pref[None], jnp.linalg.norm(workers.velocity, axis=-1)]),
        mask=jnp.concatenate([jnp.array([True]), workers.mask]),
    )
    edges = state_site_map(state, params).edges
    velocity = social_force.social_force_velocities(
        agents, robot_params.social_force, params.time_step, (edges.point, edges.next_point, edges.mask)
    )[0]
    speed = jnp.linalg.norm(velocity)
    cap = jnp.minimum(robot.v_pref, params.robot_limits.max_speed)
    return velocity * jnp.minimum(1.0, cap / jnp.maximum(speed, 1e-9))


def crowd_robot_method(
    kind: str,
    robot_params: CrowdRobotParams | None = None,
    max_obstacle_lines: int = 16,
    name: str | None = None,
    label: str | None = None,
    env=None,
) -> Method:
    """The ORCA (``kind="orca"``) or social-force robot on the site, driven by :func:`heading_controller`.

    ORCA keeps the ``max_obstacle_lines`` nearest obstacle edges (RVO2 ignores far ones anyway). With
    ``env`` (the SiteEnv), a moving goal (accompany's follow point) is tracked: both preferred
    velocities read ``goal - position`` as a velocity over one second, so they aim at the goal
    predicted 1 s ahead (:func:`predicted_goal`: feed-forward of its velocity; against the goal as it
    is now the robot settles ``target speed x 1 s`` behind it, outside the band), and the robot does
    not stop "at" a moving goal. Without ``env`` the goal is taken as fixed.
    """
    if kind not in ("orca", "social_force"):
        raise ValueError(f"crowd robot kind must be 'orca' or 'social_force', got {kind!r}")

    def make_policy(rp: CrowdRobotParams):
        def policy(key, state, obs, params):
            del key
            moving = goal_is_moving(env, state)
            obs = obs._replace(robot=obs.robot.replace(goal=predicted_goal(env, state, obs, 1.0)))
            if kind == "orca":
                velocity = _orca_velocity(obs, state, params, rp, max_obstacle_lines)
            else:
                velocity = _social_force_velocity(obs, state, params, rp)
            at_goal = (jnp.linalg.norm(obs.robot.position - obs.robot.goal) < obs.robot.radius) & ~moving
            velocity = jnp.where(at_goal, 0.0, velocity)
            action = heading_controller(obs.robot, velocity, params.robot_limits, params.time_step, rp.control)
            return action, jnp.bool_(False)

        return policy

    labels = {"orca": "ORCA robot", "social_force": "Social-force robot"}
    return Method(
        name or kind,
        label or labels[kind],
        make_policy,
        CrowdRobotParams() if robot_params is None else robot_params,
        {"planner": kind},
    )


def crowdnav_orca_method(safety_space: float = 0.0) -> Method:
    """CrowdNav's ORCA robot (holonomic; :func:`envs.policies.orca_robot_action`)."""
    from envs import policies

    def make_policy(space):
        def policy(key, state, obs, params):
            del key, state
            return policies.orca_robot_action(obs, params, safety_space=space), jnp.bool_(False)

        return policy

    return Method("orca", "ORCA robot", make_policy, jnp.float32(safety_space), {"planner": "orca"})


# ------------------------------------------------------------------------------------------------
# rollouts


class _Agents(NamedTuple):
    position: jnp.ndarray  # (N, 2) before the step
    velocity: jnp.ndarray  # (N, 2) during the step
    radius: jnp.ndarray  # (N,)
    goal: jnp.ndarray  # (N, 2)
    v_pref: jnp.ndarray  # (N,)
    mask: jnp.ndarray  # (N,)


def _site_agents(state, next_state) -> _Agents:
    w, n = state.workers, next_state.workers
    return _Agents(w.position, n.velocity, n.radius, n.goal, n.v_pref, w.mask)


def _crowdnav_agents(state, next_state) -> _Agents:
    h, n = state.humans, next_state.humans
    return _Agents(h.position, n.velocity, n.radius, n.goal, n.v_pref, h.mask)


def _site_initial_heading(state, params):
    """Standing workers face their goal, else the formwork wall (its nearest point); walking ones their goal."""
    return standing_heading(state.workers, state_site_map(state, params).layout)


def _crowdnav_initial_heading(state):
    h = state.humans
    return jnp.where(h.mask, heading_of(h.goal - h.position, jnp.zeros(h.position.shape[0])), 0.0)


def _episodes(env, policy, params, obs, state, keys, num_steps, agents_fn, heading, task, clearance_fn, params_axis=0):
    """Roll a batch of episodes from ``(obs, state)`` (leading episode axis ``B``; ``params`` batched along
    ``params_axis``, ``None`` for one shared set); returns the StepLog rows ``(B, T, ...)``.

    The time loop is one ``lax.scan`` over a vmapped step (not a vmap of per-episode scans: batching a
    scan re-traces its body until the batched carry settles, which tripled the lab programs' trace time).
    """

    def step(carry, step_key, params):
        obs, state, done, heading = carry
        action, only_brake = policy(step_key, state, obs, params)
        next_obs, next_state, _, terminated, truncated, info = env.step(step_key, state, action, params)
        active = ~done
        agents = agents_fn(state, next_state)
        step_heading = jnp.where(
            agents.mask & (jnp.linalg.norm(agents.velocity, axis=-1) > MOVING_SPEED),
            jnp.arctan2(agents.velocity[:, 1], agents.velocity[:, 0]),
            heading,
        )
        robot, robot_next = state.robot, next_state.robot
        row = dict(
            active=active,
            time=state.time,
            outcome=info["outcome"].astype(jnp.int32),
            robot_position=robot.position,
            next_robot_position=robot_next.position,
            robot_heading=robot.heading,
            robot_velocity=robot_next.velocity,
            robot_speed=robot_next.speed,
            robot_omega=robot_next.omega,
            goal=robot.goal,
            worker_position=agents.position,
            worker_velocity=agents.velocity,
            worker_radius=agents.radius,
            worker_heading=step_heading,
            worker_goal=agents.goal,
            worker_v_pref=agents.v_pref,
            worker_mask=agents.mask,
            brake_only=jnp.asarray(only_brake, bool),
            clutter_clearance=clearance_fn(info).astype(jnp.float32),
        )
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)  # noqa: E731
        carry = (
            keep(next_obs, obs),
            keep(next_state, state),
            done | terminated | truncated,
            jnp.where(active, step_heading, heading),
        )
        return carry, row

    batched_step = jax.vmap(step, in_axes=(0, 0, params_axis))
    step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, num_steps))(keys), 0, 1)  # (T, B)
    done = jnp.zeros(keys.shape[:1], bool)
    _, rows = jax.lax.scan(lambda carry, k: batched_step(carry, k, params), (obs, state, done, heading), step_keys)
    rows = {name: jnp.swapaxes(value, 0, 1) for name, value in rows.items()}  # (B, T, ...)
    size = keys.shape[0]
    time_step = params.time_step if params_axis is not None else jnp.broadcast_to(params.time_step, (size,))
    rows["dt"] = jnp.asarray(time_step, jnp.float32)
    rows["task"] = jnp.broadcast_to(jnp.asarray(task, jnp.int32), (size,))
    rows["robot_radius"] = jnp.asarray(state.robot.radius, jnp.float32)
    return rows


def max_steps(time_limit, time_step) -> int:
    """Steps until the timeout fires (``time >= time_limit - 1`` at a step's start), plus one."""
    limit = float(np.max(np.asarray(time_limit)))
    dt = float(np.min(np.asarray(time_step)))
    return int(np.ceil(np.float32(limit - 1.0) / np.float32(dt) - 1e-6)) + 1


def _as_steplog(rows: dict) -> StepLog:
    return StepLog(**{name: rows[name] for name in StepLog._fields})


def site_rollout(env, policy: Policy, params, layouts, tasks, keys, num_steps: int, index=None) -> StepLog:
    """Roll ``len(keys)`` SiteEnv episodes (jit it; ``num_steps`` static).

    ``layouts`` / ``params``: a batched pytree of ``C`` layouts / site params (leading axis) and
    ``tasks`` ``(C,)`` task indices; episode ``e`` runs on case ``index[e]`` (default: ``e``). An
    episode starts from ``reset_with_layout(key, layout, params, task)`` and ends on its first
    terminal or timeout step; later steps are inactive (the state is frozen).
    """
    index = jnp.arange(keys.shape[0]) if index is None else jnp.asarray(index, jnp.int32)

    def start(key, i):
        pick = lambda tree: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
        p, layout, task = pick(params), pick(layouts), tasks[i]
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset_with_layout(key_reset, layout, p, task)
        return p, obs, state, key_run, _site_initial_heading(state, p)

    episode_params, obs, state, run_keys, heading = jax.vmap(start)(keys, index)
    return _as_steplog(
        _episodes(
            env,
            policy,
            episode_params,
            obs,
            state,
            run_keys,
            num_steps,
            _site_agents,
            heading,
            state.task,
            lambda info: info["clutter_clearance"],
        )
    )


def crowdnav_rollout(env, policy: Policy, params, keys, num_steps: int | None = None) -> StepLog:
    """Roll ``len(keys)`` CrowdNav episodes into a StepLog (humans as workers, no clutter, task -1)."""
    from envs.crowdnav import max_steps as crowdnav_steps

    num_steps = crowdnav_steps(params) if num_steps is None else int(num_steps)

    def start(key):
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset(key_reset, params)
        return obs, state, key_run, _crowdnav_initial_heading(state)

    obs, state, run_keys, heading = jax.vmap(start)(keys)
    return _as_steplog(
        _episodes(
            env,
            policy,
            params,
            obs,
            state,
            run_keys,
            num_steps,
            _crowdnav_agents,
            heading,
            -1,
            lambda info: jnp.float32(jnp.inf),
            params_axis=None,
        )
    )


def concat_logs(logs) -> StepLog:
    """Concatenate host StepLogs along the episode axis."""
    return StepLog(*[np.concatenate([np.asarray(getattr(log, f)) for log in logs]) for f in StepLog._fields])


def take_episodes(log: StepLog, index) -> StepLog:
    """The episodes ``index`` of a StepLog (host arrays)."""
    index = np.asarray(index)
    return StepLog(*[np.asarray(getattr(log, f))[index] for f in StepLog._fields])
