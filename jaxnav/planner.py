"""The hierarchical planner: candidate actions, a DWA admissibility mask, and value-network lookahead.

One implementation serves training, evaluation and (through ``export/``) the rover:

1. **Candidates** (static count ``K``). CrowdNav's 81 holonomic actions (stop, then 16 headings x 5
   exponentially spaced speeds); CrowdNav's 81 rotate-then-move actions; or, for a differential drive,
   a ``(v, omega)`` lattice spanning the dynamic window. Candidate 0 is always the maximum-brake action
   (stop for the CrowdNav sets, the window's point closest to standstill for the lattice), which is also
   the fallback when nothing is admissible.
2. **DWA admissibility** (Fox et al. 1997): inside the kinematic limits; no clutter contact while the
   action is executed; stoppable before clutter along the held arc (``|v| <= sqrt(2 d_free a_brake)``,
   ``d_free`` measured from where braking can start, one step ``dt`` along the arc, to the last clear sample
   before the arc is blocked: Fox et al.'s condition assumes braking starts at once, but a candidate is
   held for a whole step before the next decision can brake, and without that term a robot at full speed
   ran into walls it "could" have stopped for);
   ``worker_margin`` kept from workers propagated at constant velocity over ``worker_horizon`` seconds (no closer
   than now to a worker already nearer; :func:`worker_admissible`). A clutter check that is already violated at the current pose only
   rejects candidates that make it worse, so a robot that starts too close can still back out.
3. **Lookahead**: ``score(a) = R(s, a) + gamma^(dt * v_pref) * V(s'_a)``, where ``s'_a`` comes from the
   ``privileged`` lookahead (the environment's true next human states and exact reward; CrowdNav's
   ``query_env=true``) or the ``constant_velocity`` one (humans at ``p + v dt``, CrowdNav's
   ``query_env=false`` reward, plus the site's dangerous-approach cost on observed workers when the env
   params charge it: :func:`jaxnav.danger.approach_excess`), and the masked argmax takes the first maximum
   (CrowdNav's strict ``>``).

A DWA-only policy with the classic heading / clearance / velocity critics (the paper's non-RL
baseline) reuses the same candidates and mask.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from jaxnav import danger, geometry, kinematics, value_backends
from jaxnav.env_contract import DangerParams, MovingGoalEnv
from jaxnav.types import ObservableAgents, RobotState

MOTION_MODELS = kinematics.MODELS  # module alias: Planner.__init__'s ``kinematics`` argument shadows the module
CANDIDATE_SETS = ("crowdnav", "lattice")
CONTACT_SLACK = 1e-5
"""m of float32 slack on the "no worse than now" floors of :meth:`Planner.admissible`: the batched rollout
and the unbatched current-pose query of the same point may round differently (a few ulp), which without
slack could reject standing still while already inside a margin."""
LOOKAHEADS = ("privileged", "constant_velocity")
AT_GOAL_FRACTION = 0.5
"""The planners brake at the goal within this fraction of the robot radius of it, by their *estimated* position. The
task is done within the full radius by the *true* one (CrowdNav's reach test); braking at the full radius left a
robot whose pose estimate had drifted a few cm standing just outside it for the rest of the episode (the lab's
deadlocks at the goal). Without pose error the episode ends before the brake matters, as in CrowdNav."""


@struct.dataclass
class PlannerParams:
    """Traced planner parameters (sweepable, vmappable)."""

    gamma: jnp.ndarray = 0.9  # discount per second of travel at v_pref (CrowdNav: gamma^(dt * v_pref))
    clutter_margin: jnp.ndarray = 0.0  # m kept free around the robot disc from clutter
    worker_margin: jnp.ndarray = 0.0  # m kept free from workers propagated at constant velocity
    worker_horizon: jnp.ndarray = 0.0  # s of constant-velocity worker propagation; 0 disables the check
    brake_horizon: jnp.ndarray = 2.0  # s of the held arc searched for the free distance d_free
    # DWA-only critics (weights of the heading, clearance and velocity scores, each in [0, 1])
    heading_weight: jnp.ndarray = 1.0
    clearance_weight: jnp.ndarray = 0.2
    velocity_weight: jnp.ndarray = 0.2
    clearance_cap: jnp.ndarray = 2.0  # m; clearance beyond this scores the same


class Lookahead(NamedTuple):
    """The predicted outcome of every candidate (leading axis ``K``)."""

    reward: jnp.ndarray  # (K,)
    robot: RobotState  # (K,) next robot states
    humans: ObservableAgents  # (K, N) next observable human states


class Decision(NamedTuple):
    action: jnp.ndarray  # (2,) the chosen command
    index: jnp.ndarray  # () its candidate index
    scores: jnp.ndarray  # (K,) lookahead (or DWA critic) score of every candidate
    admissible: jnp.ndarray  # (K,) DWA mask
    fallback: jnp.ndarray  # () True when no candidate was admissible and the brake was taken
    explored: jnp.ndarray  # () True when epsilon-greedy picked at random
    reference_scores: Any = None  # (K,) the same lookahead scored by a reference model (curriculum KL), if asked


def crowdnav_speeds(v_pref, speed_samples: int = 5):
    """CrowdNav's exponentially spaced speeds ``(e^((i+1)/n) - 1) / (e - 1) * v_pref``."""
    i = jnp.arange(speed_samples, dtype=jnp.float32)
    return (jnp.exp((i + 1) / speed_samples) - 1.0) / (jnp.e - 1.0) * v_pref


def crowdnav_holonomic_actions(v_pref, speed_samples: int = 5, rotation_samples: int = 16):
    """CrowdNav's holonomic action set ``(1 + rotations * speeds, 2)``: stop, then index ``1 + 5k + i``."""
    speeds = crowdnav_speeds(v_pref, speed_samples)
    rotations = jnp.arange(rotation_samples, dtype=jnp.float32) * (2 * np.pi / rotation_samples)
    vx = (jnp.cos(rotations)[:, None] * speeds[None, :]).reshape(-1)
    vy = (jnp.sin(rotations)[:, None] * speeds[None, :]).reshape(-1)
    return jnp.concatenate([jnp.zeros((1, 2)), jnp.stack([vx, vy], axis=-1)])


def crowdnav_rotation_actions(v_pref, speed_samples: int = 5, rotation_samples: int = 16):
    """CrowdNav's unicycle set: ``ActionRot(0, 0)`` then ``(v, r)`` for r in [-pi/4, pi/4] (endpoints included)."""
    speeds = crowdnav_speeds(v_pref, speed_samples)
    rotations = jnp.linspace(-np.pi / 4, np.pi / 4, rotation_samples)
    v = jnp.broadcast_to(speeds[None, :], (rotation_samples, speed_samples)).reshape(-1)
    r = jnp.broadcast_to(rotations[:, None], (rotation_samples, speed_samples)).reshape(-1)
    return jnp.concatenate([jnp.zeros((1, 2)), jnp.stack([v, r], axis=-1)])


def window_lattice(
    robot: RobotState,
    limits: kinematics.UnicycleLimits,
    dt,
    num_speeds: int,
    num_omegas: int,
    num_reverse: int = 0,
):
    """A ``(v, omega)`` lattice over the dynamic window, preceded by the maximum-brake command.

    Returns ``(1 + (num_speeds + num_reverse) * num_omegas, 2)``; row 0 is the window's point closest to
    standstill (full deceleration and turn-rate reduction), rows ``1 + j * num_omegas + k`` the grid: first
    ``num_speeds`` speeds over the window's forward part (its speeds ``>= 0``, the whole window when the limits
    allow no reverse), then ``num_reverse`` reverse speeds over ``[v_lo, 0)``, the window's reverse part (the
    limits' ``min_speed`` bounds it; where the window reaches no reverse speed they repeat its slowest
    speed). The forward rows keep turning in place (``v = 0``) in the lattice.
    """
    v_lo, v_hi, w_lo, w_hi = kinematics.dynamic_window(robot.speed, robot.omega, limits, dt)
    brake = jnp.stack([jnp.clip(0.0, v_lo, v_hi), jnp.clip(0.0, w_lo, w_hi)])
    forward_lo = jnp.clip(0.0, v_lo, v_hi)
    speeds = jnp.linspace(forward_lo, v_hi, num_speeds)
    if num_reverse:
        reverse_hi, reverse_lo = forward_lo, v_lo  # [v_lo, 0) where the window reaches reverse, else v_lo alone
        steps = jnp.arange(num_reverse, dtype=jnp.float32) / num_reverse
        speeds = jnp.concatenate([speeds, reverse_lo + (reverse_hi - reverse_lo) * steps])
    omegas = jnp.linspace(w_lo, w_hi, num_omegas)
    grid = jnp.stack([jnp.repeat(speeds, num_omegas), jnp.tile(omegas, speeds.shape[0])], axis=-1)
    return jnp.concatenate([brake[None], grid])


def masked_argmax(scores, mask):
    """Index of the first maximum of ``scores`` among ``mask`` (0, the brake, if the mask is empty)."""
    masked = jnp.where(mask, scores, -jnp.inf)
    return jnp.where(jnp.any(mask), jnp.argmax(masked), 0).astype(jnp.int32)


def discount(params: PlannerParams, env_params) -> jnp.ndarray:
    """CrowdNav's per-step discount ``gamma^(dt * v_pref)``."""
    return jnp.power(params.gamma, env_params.time_step * env_params.robot_v_pref)


class Planner:
    """Static planner structure: motion model, candidate set, lookahead mode, value network, sampling.

    Args:
      kinematics: the robot's motion model (``holonomic``, ``rotate_then_move``, ``unicycle``).
      candidates: ``crowdnav`` (the 81-action sets; holonomic or rotate-then-move) or ``lattice``
        (``(v, omega)`` grid over the dynamic window; unicycle only).
      lookahead: ``privileged`` or ``constant_velocity``.
      network: a value network (a Flax module from :mod:`jaxnav.value_networks`) or ``None`` for DWA only.
      value_backend: how ``V`` is computed (:mod:`jaxnav.value_backends`): a registered name (``xla``, the
        Flax module, the default; ``wgmma``, SARL as Hopper kernels, inference only) or a
        :class:`~jaxnav.value_backends.ValueBackend`. ``backend_config``: the options of a backend
        given by name (e.g. a :class:`~jaxnav.value_backends.wgmma.WgmmaConfig`), as
        :func:`jaxnav.value_backends.get` takes it. A backend that does not compute ``network`` is refused
        here (``ValueError``).
    """

    def __init__(
        self,
        kinematics: str = "holonomic",
        candidates: str = "crowdnav",
        lookahead: str = "privileged",
        network: Any = None,
        speed_samples: int = 5,
        rotation_samples: int = 16,
        lattice_speeds: int = 8,
        lattice_omegas: int = 10,
        step_samples: int = 4,
        horizon_samples: int = 16,
        reverse_speeds: int = 0,
        value_backend: str | value_backends.ValueBackend = "xla",
        backend_config: Any = None,
    ):
        if kinematics not in MOTION_MODELS:
            raise ValueError(f"unknown kinematics {kinematics!r}; choose one of {MOTION_MODELS}")
        if candidates not in CANDIDATE_SETS:
            raise ValueError(f"unknown candidate set {candidates!r}; choose one of {CANDIDATE_SETS}")
        if lookahead not in LOOKAHEADS:
            raise ValueError(f"unknown lookahead {lookahead!r}; choose one of {LOOKAHEADS}")
        backend = value_backends.get(value_backend, backend_config)
        if network is not None and not backend.supports(network):
            raise ValueError(
                f"the {backend.name!r} value backend does not compute this network "
                f"({type(network).__name__}); choose another backend or network"
            )
        if candidates == "lattice" and kinematics != "unicycle":
            raise ValueError("the (v, omega) lattice needs kinematics='unicycle'")
        if candidates == "crowdnav" and kinematics == "unicycle":
            raise ValueError("CrowdNav's action sets are holonomic or rotate_then_move; use candidates='lattice'")
        for name, value in (
            ("speed_samples", speed_samples),
            ("rotation_samples", rotation_samples),
            ("lattice_speeds", lattice_speeds),
            ("lattice_omegas", lattice_omegas),
            ("step_samples", step_samples),
            ("horizon_samples", horizon_samples),
        ):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if int(reverse_speeds) < 0 or (int(reverse_speeds) and candidates != "lattice"):
            raise ValueError(f"reverse_speeds must be >= 0, and 0 unless candidates='lattice', got {reverse_speeds}")
        self.kinematics = kinematics
        self.candidate_set = candidates
        self.lookahead_mode = lookahead
        self.network = network
        self.speed_samples = int(speed_samples)
        self.rotation_samples = int(rotation_samples)
        self.lattice_speeds = int(lattice_speeds)
        self.lattice_omegas = int(lattice_omegas)
        self.reverse_speeds = int(reverse_speeds)
        self.step_samples = int(step_samples)
        self.horizon_samples = int(horizon_samples)
        self.value_backend = backend

    @property
    def num_candidates(self) -> int:
        if self.candidate_set == "crowdnav":
            return 1 + self.speed_samples * self.rotation_samples
        return 1 + (self.lattice_speeds + self.reverse_speeds) * self.lattice_omegas

    @property
    def feature_kinematics(self) -> str:
        return "holonomic" if self.kinematics == "holonomic" else "unicycle"

    # ------------------------------------------------------------------ candidates and DWA

    def candidates(self, robot: RobotState, env_params) -> jnp.ndarray:
        """The ``(K, 2)`` candidate commands for this state; row 0 is the maximum brake."""
        if self.candidate_set == "lattice":
            return window_lattice(
                robot,
                env_params.robot_limits,
                env_params.time_step,
                self.lattice_speeds,
                self.lattice_omegas,
                self.reverse_speeds,
            )
        if self.kinematics == "holonomic":
            return crowdnav_holonomic_actions(robot.v_pref, self.speed_samples, self.rotation_samples)
        return crowdnav_rotation_actions(robot.v_pref, self.speed_samples, self.rotation_samples)

    def _speeds(self, candidates, robot: RobotState, env_params):
        """Linear speed of each candidate as executed (after window clipping for the unicycle)."""
        if self.kinematics == "holonomic":
            return geometry.norm2(candidates)
        if self.kinematics == "rotate_then_move":
            return jnp.abs(candidates[:, 0])
        v, _ = kinematics.clip_to_window(
            robot.speed, robot.omega, candidates[:, 0], candidates[:, 1], env_params.robot_limits, env_params.time_step
        )
        return jnp.abs(v)

    def _positions(self, robot, candidates, env_params, times):
        """Robot positions ``(K, T, 2)`` when holding each candidate for each of ``times``."""
        return jax.vmap(
            lambda a: kinematics.action_positions(
                self.kinematics, robot, a, env_params.robot_limits, env_params.time_step, times
            )
        )(candidates)

    def kinematically_feasible(self, robot: RobotState, candidates, env_params) -> jnp.ndarray:
        """Velocity limits: ``|v| <= v_pref`` (CrowdNav sets) or inside the dynamic window (lattice)."""
        tol = 1e-5
        if self.kinematics == "unicycle":
            v_lo, v_hi, w_lo, w_hi = kinematics.dynamic_window(
                robot.speed, robot.omega, env_params.robot_limits, env_params.time_step
            )
            v, w = candidates[:, 0], candidates[:, 1]
            return (v >= v_lo - tol) & (v <= v_hi + tol) & (w >= w_lo - tol) & (w <= w_hi + tol)
        return self._speeds(candidates, robot, env_params) <= robot.v_pref + tol

    def admissible(
        self,
        params: PlannerParams,
        env_params,
        robot: RobotState,
        humans: ObservableAgents,
        clutter: geometry.Clutter,
        candidates,
    ) -> jnp.ndarray:
        """DWA mask ``(K,)``: kinematic limits, clutter contact, braking distance, constant-velocity workers."""
        dt = env_params.time_step
        fraction = lambda n: jnp.arange(1, n + 1, dtype=jnp.float32) / n  # noqa: E731
        clearance = jax.vmap(jax.vmap(lambda p: geometry.disc_clearance(clutter, p, robot.radius)))
        clearance_now = geometry.disc_clearance(clutter, robot.position, robot.radius)

        # 1. no clutter contact while executing the step
        step_clear = clearance(self._positions(robot, candidates, env_params, dt * fraction(self.step_samples)))
        step_floor = jnp.minimum(params.clutter_margin, clearance_now)
        contact_free = jnp.all(step_clear >= step_floor - CONTACT_SLACK, axis=-1)

        # 2. braking distance along the held arc: d_free runs from where braking can start (the candidate is
        # held for the step dt before the next decision) to the last sample before the arc is blocked
        horizon_times = params.brake_horizon * fraction(self.horizon_samples)
        arc_clear = clearance(self._positions(robot, candidates, env_params, horizon_times))
        blocked = arc_clear < params.clutter_margin
        first_block = jnp.min(jnp.where(blocked, horizon_times[None, :], jnp.inf), axis=-1)
        speed = self._speeds(candidates, robot, env_params)
        brake_time = jnp.maximum(first_block - horizon_times[0] - dt, 0.0)
        free_distance = jnp.where(jnp.isfinite(first_block), speed * brake_time, jnp.inf)  # 0 * inf is nan
        stoppable = speed <= jnp.sqrt(2.0 * jnp.maximum(free_distance, 0.0) * env_params.robot_limits.max_brake) + 1e-6
        # a candidate that already starts blocked is judged by the contact test alone
        stoppable = stoppable | (clearance_now < params.clutter_margin)

        # 3. workers at constant velocity over the worker horizon: every candidate's least predicted gap
        base = self.kinematically_feasible(robot, candidates, env_params) & contact_free & stoppable

        def workers_clear():
            worker_times = params.worker_horizon * fraction(self.horizon_samples)
            path = self._positions(robot, candidates, env_params, worker_times)
            shown = humans.mask[:, None]
            distance2 = _worker_distances2(
                jnp.where(shown, humans.position, 0.0), jnp.where(shown, humans.velocity, 0.0), path, worker_times
            )
            gap = jnp.sqrt(jnp.min(distance2, axis=1)) - robot.radius - humans.radius[None]  # (K, N)
            gap_now = geometry.norm2(robot.position - humans.position) - robot.radius - humans.radius  # (N,)
            return worker_admissible(gap, params.worker_margin, gap_now, humans.mask)

        # a zero horizon disables the check (where the horizon is one for the whole batch)
        worker_ok = lax.cond(
            jnp.asarray(params.worker_horizon) != 0, workers_clear, lambda: jnp.ones(candidates.shape[:1], bool)
        )

        return base & worker_ok

    # ------------------------------------------------------------------ lookahead

    def privileged_lookahead(self, env, state, candidates, env_params) -> Lookahead:
        """The environment's own one-step lookahead for every candidate (CrowdNav ``query_env=true``)."""
        reward, _, robot_next, humans_next = jax.vmap(lambda a: env.lookahead(state, a, env_params))(candidates)
        return Lookahead(reward=reward, robot=robot_next, humans=humans_next)

    def constant_velocity_lookahead(
        self,
        robot,
        humans: ObservableAgents,
        candidates,
        env_params,
        goal_velocity=None,
        worker_slots: int | None = None,
    ) -> Lookahead:
        """Humans at ``p + v dt``; CrowdNav's ``compute_reward`` at the next positions (centre distances).

        ``goal_velocity`` (2,) moves the next states' goal to ``goal + v dt`` (a moving goal: the accompany
        follow point walks with its target, as in the site's privileged lookahead); default: a fixed goal.

        With :class:`~jaxnav.env_contract.DangerParams` env params (the site's: ``danger_penalty > 0`` charges) and
        ``worker_slots`` (static: the first ``worker_slots`` entities are workers, the rest clutter entities,
        as in the site's observation), the non-terminal reward also loses ``danger_penalty * dt`` times the
        m/s by which each candidate approaches workers within ``danger_range`` too fast
        (:func:`jaxnav.danger.approach_excess`, the site reward's rule, on observed states: a standing
        worker's facing is unknown, so it is taken as facing away, :func:`jaxnav.danger.observed_facing`)."""
        dt = env_params.time_step
        robot_next = jax.vmap(
            lambda a: kinematics.apply_action(self.kinematics, robot, a, env_params.robot_limits, dt)
        )(candidates)
        if goal_velocity is not None:
            robot_next = robot_next.replace(goal=robot_next.goal + dt * jnp.asarray(goal_velocity)[None])
        humans_next = humans.replace(position=humans.position + humans.velocity * dt)
        gap = (
            geometry.norm2(robot_next.position[:, None, :] - humans_next.position[None])
            - robot.radius
            - humans_next.radius[None]
        )
        gap = jnp.where(humans.mask[None], gap, jnp.inf)
        dmin = jnp.min(gap, axis=-1, initial=jnp.inf)
        collision = dmin < 0
        reaching_goal = geometry.norm2(robot_next.position - robot.goal) < robot.radius
        discomfort = (dmin - env_params.discomfort_dist) * env_params.discomfort_penalty_factor * dt
        shaping = jnp.where(dmin < env_params.discomfort_dist, discomfort, 0.0)
        if worker_slots and isinstance(env_params, DangerParams):
            # relative positions from the current states, velocities from the next (as the site reward)
            position, velocity = humans.position[:worker_slots], humans.velocity[:worker_slots]
            facing = danger.observed_facing(position - robot.position, velocity)
            cost = danger.approach_cost(
                robot.position,
                robot_next.velocity[:, None, :],
                position,
                velocity,
                facing,
                gap[:, :worker_slots],
                humans.mask[:worker_slots],
                env_params,
            )  # (K,)
            shaping = shaping - env_params.danger_penalty * dt * cost
        reward = jnp.where(
            collision, env_params.collision_penalty, jnp.where(reaching_goal, env_params.success_reward, shaping)
        )
        k = candidates.shape[0]
        humans_k = jax.tree.map(lambda a: jnp.broadcast_to(a, (k,) + a.shape), humans_next)
        return Lookahead(reward=reward.astype(jnp.float32), robot=robot_next, humans=humans_k)

    def values(self, net_params, robot: RobotState, humans: ObservableAgents):
        """``V`` of a single state (unbatched robot, ``(N,)`` humans), computed by the value backend."""
        return self.value_backend.values(self.network, net_params, robot, humans, self.feature_kinematics)

    def scores(self, net_params, params: PlannerParams, env_params, look: Lookahead):
        """``R(s, a) + gamma^(dt v_pref) V(s'_a)`` for every candidate."""
        next_values = jax.vmap(lambda r, h: self.values(net_params, r, h))(look.robot, look.humans)
        return look.reward + discount(params, env_params) * next_values

    # ------------------------------------------------------------------ decisions

    def decide(
        self,
        net_params,
        params: PlannerParams,
        env_params,
        robot: RobotState,
        humans: ObservableAgents,
        clutter: geometry.Clutter,
        look_fn,
        key=None,
        epsilon=0.0,
        reference_params=None,
        brake_at_goal=True,
        workers: ObservableAgents | None = None,
    ) -> Decision:
        """Choose a command: masked argmax of the lookahead scores, epsilon-greedy if ``key`` is given.

        ``look_fn(candidates) -> Lookahead`` supplies the lookahead (privileged or constant velocity).
        Within its radius of the goal the robot brakes (CrowdNav returns a zero action there), unless
        ``brake_at_goal`` (traced bool) is ``False``: a moving goal (the accompany follow point).
        ``reference_params`` (optional) scores the same lookahead with a second model, returned as
        ``reference_scores`` (the curriculum's policy-shift penalty compares the two).
        """
        # named scopes: profiler traces (benchmarks/trace_policy_decision.py) group device time by part
        with jax.named_scope("candidates"):
            candidates = self.candidates(robot, env_params)
        with jax.named_scope("admissible"):
            mask = self.admissible(
                params, env_params, robot, humans if workers is None else workers, clutter, candidates
            )
        with jax.named_scope("lookahead"):
            look = look_fn(candidates)
        with jax.named_scope("value"):
            scores = self.scores(net_params, params, env_params, look)
            reference = None if reference_params is None else self.scores(reference_params, params, env_params, look)
        index = masked_argmax(scores, mask)
        explored = jnp.bool_(False)
        if key is not None:
            key_explore, key_pick = jax.random.split(key)
            explored = jax.random.uniform(key_explore) < epsilon
            # uniform over admissible candidates (CrowdNav: over all 81, identical without clutter/DWA)
            logits = jnp.where(mask, 0.0, -jnp.inf)
            random_index = jnp.where(jnp.any(mask), jax.random.categorical(key_pick, logits), 0)
            index = jnp.where(explored, random_index, index).astype(jnp.int32)
        return _decision(robot, candidates, index, scores, mask, explored, brake_at_goal)._replace(
            reference_scores=reference
        )

    def act(
        self,
        net_params,
        params: PlannerParams,
        env,
        state,
        env_params,
        clutter=None,
        key=None,
        epsilon=0.0,
        reference_params=None,
    ):
        """:meth:`decide` on an environment state with this planner's lookahead mode. A
        :class:`~jaxnav.env_contract.MovingGoalEnv` (the site: accompany) turns the at-goal brake off where its
        ``goal_is_moving(state)`` says so and moves the constant-velocity lookahead's goal at its
        ``goal_velocity(state)``."""
        obs = env.observe(state)
        moving_goal = isinstance(env, MovingGoalEnv)
        brake_at_goal = ~env.goal_is_moving(state) if moving_goal else True
        goal_velocity = env.goal_velocity(state) if moving_goal else None
        clutter = geometry.empty_clutter() if clutter is None else clutter
        workers = getattr(obs, "workers", None)  # the site lists its workers first, then clutter entities
        if self.lookahead_mode == "privileged":
            look_fn = lambda c: self.privileged_lookahead(env, state, c, env_params)  # noqa: E731
        else:
            worker_slots = None if workers is None else workers.mask.shape[-1]
            look_fn = lambda c: self.constant_velocity_lookahead(  # noqa: E731
                obs.robot, obs.humans, c, env_params, goal_velocity, worker_slots
            )
        return self.decide(
            net_params,
            params,
            env_params,
            obs.robot,
            obs.humans,
            clutter,
            look_fn,
            key,
            epsilon,
            reference_params,
            brake_at_goal,
            workers,
        )

    # ------------------------------------------------------------------ DWA-only baseline

    def dwa_decide(
        self,
        params: PlannerParams,
        env_params,
        robot: RobotState,
        humans: ObservableAgents,
        clutter,
        brake_at_goal=True,
        desired_speed=None,
    ) -> Decision:
        """Classic DWA: maximise heading + clearance + velocity critics (each scaled to [0, 1]) over admissible candidates.

        heading: alignment of the direction of travel along the held arc with the goal direction from its end
        (a unicycle turning in place or reversing: the heading it turns to, so a turn towards the goal beats the
        brake and the robot turns to face a goal behind it instead of backing there blind);
        clearance: free arc length before clutter or a constant-velocity worker, capped at ``clearance_cap``;
        velocity: ``1 - |v - desired_speed| / max_speed``, with ``desired_speed`` (traced, default the maximum speed)
        the speed over the maximum speed, so reversing scores below standing; a following controller passes the
        speed that closes its distance error (:func:`envs.dwa.moving_goal_dwa`). ``brake_at_goal``: as
        :meth:`decide`.
        """
        candidates = self.candidates(robot, env_params)
        mask = self.admissible(params, env_params, robot, humans, clutter, candidates)
        dt = env_params.time_step
        times = jnp.maximum(params.brake_horizon, dt) * jnp.arange(1, self.horizon_samples + 1) / self.horizon_samples
        positions = self._positions(robot, candidates, env_params, times)  # (K, T, 2)
        end = positions[:, -1]
        motion = end - robot.position
        moving = geometry.norm2(motion) > 1e-6
        end_heading = jnp.where(moving, jnp.arctan2(motion[:, 1], motion[:, 0]), robot.heading)
        if self.kinematics == "unicycle":
            # turning in place or reversing: the heading it turns to (else every turn ties the brake, and backing
            # towards a goal behind would beat turning to face it)
            drive, turn_rate = kinematics.clip_to_window(
                robot.speed, robot.omega, candidates[:, 0], candidates[:, 1], env_params.robot_limits, dt
            )
            end_heading = jnp.where(moving & (drive > 0), end_heading, robot.heading + turn_rate * times[-1])
        to_goal = robot.goal - end
        goal_angle = jnp.arctan2(to_goal[:, 1], to_goal[:, 0])
        heading = 1.0 - jnp.abs(kinematics.wrap_angle(goal_angle - end_heading)) / jnp.pi

        # clearance: distance along the held arc to the first clutter contact or worker conflict, capped
        clutter_gap = jax.vmap(jax.vmap(lambda p: geometry.disc_clearance(clutter, p, robot.radius)))(positions)
        worker_gap = jnp.min(jnp.where(humans.mask, _worker_gaps(robot, humans, positions, times), jnp.inf), axis=-1)
        blocked = (clutter_gap < params.clutter_margin) | (worker_gap < params.worker_margin)
        first_block = jnp.min(jnp.where(blocked, times[None, :], jnp.inf), axis=-1)
        speed = self._speeds(candidates, robot, env_params)
        free_distance = jnp.where(jnp.isfinite(first_block), speed * first_block, params.clearance_cap)
        clearance = jnp.clip(free_distance, 0.0, params.clearance_cap) / params.clearance_cap
        max_speed = env_params.robot_limits.max_speed if self.kinematics == "unicycle" else robot.v_pref
        if self.kinematics == "unicycle":  # signed: reversing is slower than standing, never progress
            speed = drive
        desired = max_speed if desired_speed is None else desired_speed
        velocity = 1.0 - jnp.abs(speed - desired) / max_speed

        # fixed scales (each critic in [0, 1]): per-set normalisation would amplify negligible differences
        scores = (
            params.heading_weight * heading + params.clearance_weight * clearance + params.velocity_weight * velocity
        )
        # a goal reachable within this step wins outright
        next_position = self._positions(robot, candidates, env_params, jnp.reshape(dt, (1,)))[:, 0]
        reaches = geometry.norm2(next_position - robot.goal) < robot.radius
        scores = scores + jnp.where(reaches, 10.0, 0.0)
        index = masked_argmax(scores, mask)
        return _decision(robot, candidates, index, scores, mask, jnp.bool_(False), brake_at_goal)


def worker_admissible(gap, margin, gap_now, mask) -> jnp.ndarray:
    """The worker part of the DWA mask from each candidate's least predicted gap to each worker ``(K, N)`` over the
    horizon (``gap_now`` ``(N,)``: the gaps now; ``mask``: the workers present): a candidate keeps ``margin`` to
    every worker, or, to a worker already nearer than that, no less than the gap now (it may back out, never close
    in). Where no candidate passes, the planner falls back to the brake (:meth:`Planner.decide`)."""
    floor = jnp.minimum(margin, gap_now)
    return jnp.all((gap >= floor[None] - CONTACT_SLACK) | ~mask[None], axis=-1)


def _worker_distances2(position, velocity, robot_positions, times):
    """Squared robot-worker centre distances ``(K, T, N)`` with the robot at ``robot_positions (K, T, 2)`` and
    every worker (``position``, ``velocity``: ``(N, 2)``) propagated at constant velocity to each of ``times (T,)``."""
    worker_positions = position[None, :, :] + times[:, None, None] * velocity[None, :, :]
    offset = robot_positions[:, :, None, :] - worker_positions[None]
    return geometry.dot2(offset, offset)


def _worker_gaps(robot: RobotState, humans: ObservableAgents, robot_positions, times):
    """Robot-worker gaps ``(K, T, N)`` with the robot at ``robot_positions (K, T, 2)`` and every worker
    propagated at constant velocity to each of ``times (T,)`` (masked workers included)."""
    distance = jnp.sqrt(_worker_distances2(humans.position, humans.velocity, robot_positions, times))
    return distance - robot.radius - humans.radius


def _decision(robot: RobotState, candidates, index, scores, mask, explored, brake_at_goal=True) -> Decision:
    """Package a pick; within :data:`AT_GOAL_FRACTION` of its radius of the goal the robot brakes (CrowdNav returns a
    zero action at the goal), unless ``brake_at_goal`` is ``False`` (a moving goal: braking on it would let the goal
    run away)."""
    at_goal = (jnp.linalg.norm(robot.position - robot.goal) < AT_GOAL_FRACTION * robot.radius) & brake_at_goal
    index = jnp.where(at_goal, 0, index)
    return Decision(
        action=candidates[index],
        index=index,
        scores=scores,
        admissible=mask,
        fallback=~jnp.any(mask),
        explored=explored & ~at_goal,
    )
