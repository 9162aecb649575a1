"""CrowdNav's crowd simulator (``crowd_sim.py``) as a pure-functional, vmappable JAX environment.

Semantics follow CrowdNav at ``20d6780`` exactly (see ``../shared/reference/crowdnav.md``):

* reset: robot at ``(0, -circle_radius)`` heading ``pi/2`` towards ``(0, circle_radius)``; humans
  placed one after another by rejection sampling (circle crossing or square crossing);
* the robot is invisible: humans run ORCA among themselves only, each with radius ``r + 0.01 +
  safety_space``, max speed ``v_pref`` and preferred velocity ``goal - p`` capped at unit length;
  they never get new goals and stop at theirs;
* step order: humans' ORCA from current states, robot-human collision by the relative motion
  segment using the humans' *current* velocities, goal test on the robot's next position, then
  reward with the timeout checked first at ``t >= time_limit - 1``, collision, goal, discomfort;
  finally every agent moves, even on the terminal step.

The API is gymnax-style: the env object holds static structure only; ``CrowdNavParams`` is a
pytree argument, so physical and reward parameters can be vmapped. ``terminated`` (collision,
goal) and ``truncated`` (timeout) are returned apart.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav import geometry, kinematics, orca
from jaxnav.types import AgentSet, ObservableAgents, RobotState

SCENARIOS = ("circle_crossing", "square_crossing")
KINEMATICS = ("holonomic", "rotate_then_move", "unicycle")

# episode outcome codes, shared with the wrappers and metrics
NOTHING, DANGER, COLLISION, REACH_GOAL, TIMEOUT = 0, 1, 2, 3, 4
OUTCOME_NAMES = ("nothing", "danger", "collision", "success", "timeout")


@struct.dataclass
class CrowdNavParams:
    """Traced environment parameters; defaults are CrowdNav's ``env.config``."""

    num_humans: jnp.ndarray = 5  # active humans (<= the env's static max_humans)
    time_step: jnp.ndarray = 0.25
    time_limit: jnp.ndarray = 25.0
    success_reward: jnp.ndarray = 1.0
    collision_penalty: jnp.ndarray = -0.25
    discomfort_dist: jnp.ndarray = 0.2
    discomfort_penalty_factor: jnp.ndarray = 0.5
    circle_radius: jnp.ndarray = 4.0
    square_width: jnp.ndarray = 10.0
    human_radius: jnp.ndarray = 0.3
    human_v_pref: jnp.ndarray = 1.0
    randomize_attributes: jnp.ndarray = False
    robot_radius: jnp.ndarray = 0.3
    robot_v_pref: jnp.ndarray = 1.0
    orca_radius_padding: jnp.ndarray = 0.01
    human_safety_space: jnp.ndarray = 0.0
    orca: orca.OrcaParams = orca.OrcaParams()
    robot_limits: kinematics.UnicycleLimits = struct.field(default_factory=kinematics.husky_limits)


@struct.dataclass
class CrowdNavState:
    robot: RobotState
    humans: AgentSet
    time: jnp.ndarray  # CrowdNav's global_time, seconds
    steps: jnp.ndarray  # int32 step counter


class Observation(NamedTuple):
    """What the robot observes: its own full state and every human's observable state."""

    robot: RobotState
    humans: ObservableAgents


class CrowdNavEnv:
    """CrowdNav crossing scenarios. Static: padded human count, scenario, robot kinematics."""

    def __init__(
        self,
        max_humans: int = 5,
        scenario: str = "circle_crossing",
        kinematics_model: str = "holonomic",
        max_neighbors: int = 10,
        max_placement_tries: int = 10_000,
    ):
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; choose one of {SCENARIOS}")
        if kinematics_model not in KINEMATICS:
            raise ValueError(f"unknown kinematics {kinematics_model!r}; choose one of {KINEMATICS}")
        if int(max_humans) < 1:
            raise ValueError(f"max_humans must be >= 1, got {max_humans}")
        if int(max_neighbors) < 0:
            raise ValueError(f"max_neighbors must be >= 0, got {max_neighbors}")
        self.max_humans = int(max_humans)
        self.scenario = scenario
        self.kinematics_model = kinematics_model
        self.max_neighbors = int(max_neighbors)
        self.max_placement_tries = int(max_placement_tries)

    # ------------------------------------------------------------------ parameters

    def default_params(self) -> CrowdNavParams:
        return self.make_params()

    def make_params(self, **overrides: Any) -> CrowdNavParams:
        """Default parameters with ``overrides`` applied, validated outside jit."""
        base = CrowdNavParams(num_humans=min(5, self.max_humans))
        names = {f.name for f in dataclasses.fields(CrowdNavParams)}
        unknown = set(overrides) - names
        if unknown:
            raise ValueError(f"unknown CrowdNav parameter(s) {sorted(unknown)}; known: {sorted(names)}")
        params = base.replace(**overrides)
        self.validate_params(params)
        params = jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), params)
        return params.replace(
            num_humans=params.num_humans.astype(jnp.int32),
            randomize_attributes=params.randomize_attributes.astype(bool),
        )

    def validate_params(self, params: CrowdNavParams) -> None:
        """Raise ``ValueError`` naming the first invalid parameter (works on batched params)."""

        def values(name):
            return np.asarray(getattr(params, name), np.float64)

        for name in dataclasses.fields(params):
            if name.name in ("orca", "robot_limits"):
                continue
            if not np.all(np.isfinite(values(name.name))):
                raise ValueError(f"parameter {name.name} must be finite, got {values(name.name)}")
        positive = (
            "time_step",
            "time_limit",
            "human_radius",
            "robot_radius",
            "robot_v_pref",
            "human_v_pref",
            "circle_radius",
            "square_width",
        )
        for name in positive:
            if np.any(values(name) <= 0):
                raise ValueError(f"parameter {name} must be > 0, got {values(name)}")
        for name in ("discomfort_dist", "discomfort_penalty_factor", "orca_radius_padding", "human_safety_space"):
            if np.any(values(name) < 0):
                raise ValueError(f"parameter {name} must be >= 0, got {values(name)}")
        humans = values("num_humans")
        if np.any(humans < 0) or np.any(humans > self.max_humans) or np.any(humans != np.round(humans)):
            raise ValueError(
                f"num_humans must be an integer in [0, {self.max_humans}] (the env's padded size), got {humans}"
            )
        for field in ("neighbor_dist", "time_horizon", "time_horizon_obst", "time_step"):
            value = np.asarray(getattr(params.orca, field), np.float64)
            if not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise ValueError(f"parameter orca.{field} must be finite and > 0, got {value}")
        kinematics.validate_limits(params.robot_limits)

    # ------------------------------------------------------------------ reset

    def reset(self, key, params: CrowdNavParams):
        """Draw a fresh scenario. Returns ``(observation, state)``."""
        key_attr, key_place = jax.random.split(key)
        robot = self._initial_robot(params)
        radius, v_pref = self._human_attributes(key_attr, params)
        positions, goals = self._place_humans(key_place, robot, radius, v_pref, params)
        mask = jnp.arange(self.max_humans) < params.num_humans
        humans = AgentSet(
            position=jnp.where(mask[:, None], positions, 0.0),
            velocity=jnp.zeros((self.max_humans, 2), jnp.float32),
            radius=radius,
            goal=jnp.where(mask[:, None], goals, 0.0),
            v_pref=v_pref,
            mask=mask,
        )
        state = CrowdNavState(robot=robot, humans=humans, time=jnp.float32(0.0), steps=jnp.int32(0))
        return self.observe(state), state

    def reset_to(self, robot: RobotState, humans: AgentSet, params: CrowdNavParams):
        """Start from a given scenario (validated on the host: NaN, shapes, radii, padded size)."""
        for name, value in (("robot", robot), ("humans", humans)):
            for leaf in jax.tree.leaves(value):
                if not np.all(np.isfinite(np.asarray(leaf, np.float64))):
                    raise ValueError(f"{name} state contains NaN or inf")
        if humans.size != self.max_humans:
            raise ValueError(f"humans must be padded to max_humans={self.max_humans}, got {humans.size}")
        if float(robot.radius) <= 0 or np.any(np.asarray(humans.radius)[np.asarray(humans.mask)] <= 0):
            raise ValueError("radii must be positive")
        state = CrowdNavState(robot=robot, humans=humans, time=jnp.float32(0.0), steps=jnp.int32(0))
        return self.observe(state), state

    def _initial_robot(self, params) -> RobotState:
        f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return RobotState(
            position=jnp.stack([f32(0.0), -f32(params.circle_radius)]),
            velocity=jnp.zeros(2, jnp.float32),
            heading=f32(np.pi / 2),
            speed=f32(0.0),
            omega=f32(0.0),
            goal=jnp.stack([f32(0.0), f32(params.circle_radius)]),
            radius=f32(params.robot_radius),
            v_pref=f32(params.robot_v_pref),
        )

    def _human_attributes(self, key, params):
        key_v, key_r = jax.random.split(key)
        n = self.max_humans
        random_v = jax.random.uniform(key_v, (n,), minval=0.5, maxval=1.5)
        random_r = jax.random.uniform(key_r, (n,), minval=0.3, maxval=0.5)
        v_pref = jnp.where(params.randomize_attributes, random_v, jnp.full((n,), params.human_v_pref, jnp.float32))
        radius = jnp.where(params.randomize_attributes, random_r, jnp.full((n,), params.human_radius, jnp.float32))
        return radius.astype(jnp.float32), v_pref.astype(jnp.float32)

    def _place_humans(self, key, robot, radius, v_pref, params):
        """CrowdNav's sequential rejection sampling, one human after another."""
        n = self.max_humans
        # slot 0 is the robot; humans occupy slots 1..n as they are placed
        positions = jnp.zeros((n + 1, 2), jnp.float32).at[0].set(robot.position)
        goals = jnp.zeros((n + 1, 2), jnp.float32).at[0].set(robot.goal)
        radii = jnp.concatenate([robot.radius[None], radius])
        keys = jax.random.split(key, n)

        def place(i, carry):
            positions, goals = carry
            placed = jnp.arange(n + 1) <= i  # robot and humans 0..i-1
            min_dist = radius[i] + radii + params.discomfort_dist
            if self.scenario == "circle_crossing":
                position, goal = self._sample_circle(keys[i], positions, goals, placed, min_dist, v_pref[i], params)
            else:
                position, goal = self._sample_square(keys[i], positions, goals, placed, min_dist, params)
            active = i < params.num_humans
            positions = positions.at[i + 1].set(jnp.where(active, position, 0.0))
            goals = goals.at[i + 1].set(jnp.where(active, goal, 0.0))
            return positions, goals

        carry = (positions, goals)
        for i in range(n):  # n is small and static; unrolled, XLA fuses the placements
            carry = place(i, carry)
        positions, goals = carry
        return positions[1:], goals[1:]

    def _rejection_loop(self, key, draw, rejected, width: int, batch: int = 8):
        """Rejection sampling: the first accepted of i.i.d. draws (same law as CrowdNav's loop).

        ``draw`` maps ``width`` uniforms to a candidate. Draws are made ``batch`` at a time from one
        PRNG call, so the common case costs a single call and no loop iteration.
        """

        def attempt(k):
            candidates = jax.vmap(draw)(jax.random.uniform(k, (batch, width)))
            bad = jax.vmap(rejected)(candidates)
            return candidates[jnp.argmin(bad)], jnp.all(bad)

        def cond(carry):
            _, _, failed, tries = carry
            return failed & (tries < self.max_placement_tries)

        def body(carry):
            key, _, _, tries = carry
            key, sub = jax.random.split(key)
            candidate, failed = attempt(sub)
            return key, candidate, failed, tries + batch

        key, sub = jax.random.split(key)
        candidate, failed = attempt(sub)
        _, candidate, _, _ = jax.lax.while_loop(cond, body, (key, candidate, failed, jnp.int32(batch)))
        return candidate

    def _sample_circle(self, key, positions, goals, placed, min_dist, v_pref, params):
        def draw(u):
            angle = u[0] * (2 * np.pi)
            noise = (u[1:3] - 0.5) * v_pref
            return params.circle_radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)]) + noise

        def rejected(p):
            near = (geometry.norm2(p - positions) < min_dist) | (geometry.norm2(p - goals) < min_dist)
            return jnp.any(placed & near)

        position = self._rejection_loop(key, draw, rejected, width=3)
        return position, -position

    def _sample_square(self, key, positions, goals, placed, min_dist, params):
        key_sign, key_start, key_goal = jax.random.split(key, 3)
        sign = jnp.where(jax.random.uniform(key_sign) > 0.5, -1.0, 1.0)
        width = params.square_width

        def draw_on(side):
            return lambda u: jnp.stack([u[0] * width * 0.5 * side, (u[1] - 0.5) * width])

        def rejected_by(others):
            return lambda p: jnp.any(placed & (geometry.norm2(p - others) < min_dist))

        position = self._rejection_loop(key_start, draw_on(sign), rejected_by(positions), width=2)
        goal = self._rejection_loop(key_goal, draw_on(-sign), rejected_by(goals), width=2)
        return position, goal

    # ------------------------------------------------------------------ dynamics

    def observe(self, state: CrowdNavState) -> Observation:
        return Observation(robot=state.robot, humans=state.humans.observable())

    def human_actions(self, humans: AgentSet, params: CrowdNavParams):
        """Every human's ORCA velocity against the other humans (the robot is invisible)."""
        padding = params.orca_radius_padding + params.human_safety_space
        return orca.agent_set_velocities(
            humans, orca.no_obstacles(), params.orca, radius_padding=padding, max_neighbors=self.max_neighbors
        )

    def robot_next(self, robot: RobotState, action, params: CrowdNavParams) -> RobotState:
        """Apply an action: ``(vx, vy)`` holonomic, ``(v, rotation)`` CrowdNav unicycle, ``(v, omega)`` arc."""
        return kinematics.apply_action(self.kinematics_model, robot, action, params.robot_limits, params.time_step)

    def outcome(self, state: CrowdNavState, robot_next: RobotState, params: CrowdNavParams):
        """CrowdNav's reward and termination for moving the robot to ``robot_next``.

        Returns ``(reward, outcome_code, dmin)``. Uses the humans' *current* velocities, as
        CrowdNav does (not the velocities they are about to take).
        """
        robot, humans = state.robot, state.humans
        robot_velocity = (robot_next.position - robot.position) / params.time_step
        relative_start = humans.position - robot.position
        relative_end = relative_start + (humans.velocity - robot_velocity) * params.time_step
        # CrowdNav's point_to_segment_dist(start, end, origin), u clamped to [0, 1]
        gap = geometry.point_segment_distance(jnp.zeros(2), relative_start, relative_end) - humans.radius - robot.radius
        gap = jnp.where(humans.mask, gap, jnp.inf)
        collision = jnp.any(gap < 0.0)
        dmin = jnp.min(gap, initial=jnp.inf)
        reaching_goal = jnp.linalg.norm(robot_next.position - robot.goal) < robot.radius
        timeout = state.time >= params.time_limit - 1.0
        danger = dmin < params.discomfort_dist
        code = jnp.select(
            [timeout, collision, reaching_goal, danger], [TIMEOUT, COLLISION, REACH_GOAL, DANGER], NOTHING
        )
        discomfort = (dmin - params.discomfort_dist) * params.discomfort_penalty_factor * params.time_step
        reward = jnp.select(
            [code == TIMEOUT, code == COLLISION, code == REACH_GOAL, code == DANGER],
            [0.0, params.collision_penalty, params.success_reward, discomfort],
            0.0,
        )
        return reward.astype(jnp.float32), code.astype(jnp.int32), dmin

    def lookahead(self, state: CrowdNavState, action, params: CrowdNavParams):
        """CrowdNav's ``onestep_lookahead``: the reward of ``action`` and the humans' true next states.

        Nothing moves. This is the privileged (``query_env=true``) lookahead.
        """
        robot_next = self.robot_next(state.robot, action, params)
        reward, code, _ = self.outcome(state, robot_next, params)
        velocities = self.human_actions(state.humans, params)
        next_humans = state.humans.replace(
            position=state.humans.position + velocities * params.time_step, velocity=velocities
        )
        return reward, code, robot_next, next_humans.observable()

    def step(self, key, state: CrowdNavState, action, params: CrowdNavParams):
        """One CrowdNav step. Returns ``(obs, state, reward, terminated, truncated, info)``.

        ``key`` is unused here (the dynamics are deterministic); wrappers use it to auto-reset.
        """
        del key
        velocities = self.human_actions(state.humans, params)
        robot_next = self.robot_next(state.robot, action, params)
        reward, code, dmin = self.outcome(state, robot_next, params)
        mask = state.humans.mask[:, None]
        humans = state.humans.replace(
            position=jnp.where(mask, state.humans.position + velocities * params.time_step, state.humans.position),
            velocity=jnp.where(mask, velocities, 0.0),
        )
        time = state.time + params.time_step
        next_state = CrowdNavState(robot=robot_next, humans=humans, time=time, steps=state.steps + 1)
        terminated = (code == COLLISION) | (code == REACH_GOAL)
        truncated = code == TIMEOUT
        info = {"outcome": code, "dmin": dmin, "time": time}
        return self.observe(next_state), next_state, reward, terminated, truncated, info


def max_steps(params: CrowdNavParams) -> int:
    """Steps until the timeout fires: the first k with ``k * dt >= time_limit - 1``, plus one."""
    dt = float(np.asarray(params.time_step))
    limit = float(np.asarray(params.time_limit))
    return int(np.ceil(np.float32(limit - 1.0) / np.float32(dt) - 1e-6)) + 1
