"""The construction-site environment: send / summon / accompany among carpentry workers and clutter.

Tasks, robot and rewards, built on :mod:`envs.site_layout` (procedural
formwork sites), :mod:`envs.site_workers` (worker behaviours over ORCA with the clutter's obstacle
lines) and :mod:`jaxnav.sensing` (camera FoV, noise, dropouts, latency, pose drift, clutter as
static entities). The API mirrors :mod:`envs.crowdnav` (gymnax-style): the :class:`SiteEnv` object
holds static structure only; :class:`SiteParams` is a traced pytree argument (vmappable, sweepable);
``reset(key, params) -> (obs, state)``; ``step(key, state, action, params) -> (obs, state, reward,
terminated, truncated, info)``; ``terminated`` (collision, success, task failure) and ``truncated``
(timeout) apart.

**Robot.** A Husky-class differential drive: footprint 1.0 x 0.66 m, modelled as its circumscribed
disc (``robot_radius`` 0.6 m = sqrt(0.5^2 + 0.33^2)), commands ``(v, omega)`` clipped to the dynamic
window of ``robot_limits`` (:func:`jaxnav.kinematics.husky_limits`: 1 m/s, 1 rad/s, 1 m/s^2,
1 rad/s^2, 0.3 m/s reverse) and integrated on the exact arc (``kinematics.apply_action("unicycle")``).

**Tasks** (``TASKS``; the static ``tasks`` of the env restricts which are drawn, ``task_weights`` in
the params mixes them). Every episode also ends on a worker collision, a clutter collision or the
timeout (CrowdNav's convention: ``time >= time_limit - 1`` at the start of a step, checked first).

``send``
    start at the access point of a random active work zone, heading to the goal; goal = the
    workbench access point. *Success*: the robot centre comes within ``robot_radius`` of the goal
    (CrowdNav's test). *Failure*: collision or timeout.
``summon``
    start at the workbench access point; a random active worker calls; goal = the access point of
    the caller's current work zone (the zone it was placed in). *Success* / *failure* as ``send``.
``accompany``
    worker 0 is forced to the ``zone_walk`` behaviour (it starts walking to the next zone after
    ``accompany_start_delay`` s); the robot starts ``accompany_min_gap..max_gap`` (mid-band) from
    it, preferably behind it with respect to its next zone, on a clutter-free spot. The *gap* is
    the surface-to-surface distance between the robot disc and the worker disc. The robot is *in
    band* on a step when ``accompany_min_gap <= gap <= accompany_max_gap`` and it is not *in the
    target's path* (ahead of a walking target: projection on its velocity direction in
    ``(0, accompany_path_length]`` and lateral offset below the sum of the radii). While the target
    walks, the env accumulates walking time and in-band time. *Success*: the target finished its
    walk (walking time > 0 and it is no longer walking: it arrived at the next zone or gave up)
    with ``in-band time >= accompany_success_fraction * walking time``. *Failure*
    (``ACCOMPANY_FAILED``): the gap exceeds ``accompany_lost_gap`` (target lost) at any time, or
    the walk ended with too small an in-band fraction; plus collision or timeout. During
    accompany, ``robot.goal`` is the *follow goal* of the following controller
    (:func:`jaxnav.following.follow_goal`, ``accompany_follow_gap`` from the target), computed from the target's
    *tracked* position and velocity (what the rover senses; :meth:`SiteEnv.follow_update`), so goal-conditioned
    value networks and the DWA heading critic get a meaningful target.

**Rewards** (CrowdNav's, generalised): ``collision_penalty`` for a worker collision,
``clutter_collision_penalty`` for a clutter collision (apart, so a curriculum can raise either),
``success_reward``, ``accompany_failure_penalty``; otherwise discomfort
``(dmin - discomfort_dist) * discomfort_penalty_factor * dt`` when the closest worker gap ``dmin``
is below ``discomfort_dist``; minus ``danger_penalty * dt`` times :func:`approach_cost` (the m/s by which the
robot approaches workers at close range faster than the evaluation's dangerous-movement limits; 0 by
default); in accompany, plus ``accompany_reward * dt`` per in-band step and
``-accompany_reward * dt * min(violation, 1)`` otherwise (violation = metres outside the band; 1
when in the target's path). Terminal steps get only their terminal reward.

**Collisions.** Workers: the relative motion segment of the robot disc against every worker disc
over the step (both move linearly from their old to their new positions; the worker's radius is the
current, possibly swollen lifting radius): contact when the minimum gap ``< 0``. Clutter: the robot
disc swept along the step's chord (:func:`jaxnav.geometry.sweep_time_of_contact` ``<= 1``; the arc
deviates from the chord by at most ``v dt * omega dt / 8`` = 8 mm at Husky limits) against every
clutter primitive, walls and workbench included. **Low clutter counts** (``low_clutter_collides``,
default on): the Husky's 13 cm ground clearance would clear an 8 cm cable, but driving over hand
tools, sockets and cables is not acceptable on a site (damage, tipping), and the paper's DWA treats
them as obstacles; set it to ``False`` to let the robot cross low objects (then only tall clutter,
walls and the bench collide). Workers always avoid all clutter.

**Layouts: per episode or from a pool.** Generating a feasible layout costs ~0.5 s per layout on a
CPU at the default 0.1 m feasibility grid (the flood fill dominates), far more than a step. So
``SiteParams.layout_pool`` may hold a pre-generated batch of layouts with their step geometry
(a batched :class:`SiteMap`: leading axis = pool size; :meth:`SiteEnv.with_layout_pool` generates it with
:func:`envs.site_layout.generate_layouts`, :meth:`SiteEnv.make_layout_pool` wraps given layouts) and
:meth:`SiteEnv.reset` then draws one uniformly (:meth:`SiteEnv.reset_from_pool` picks one by index);
with ``layout_pool=None`` it generates a fresh feasible layout per episode
(:func:`envs.site_layout.generate_feasible_layout`, slow but exact). :meth:`SiteEnv.reset_with_layout`
starts an episode on a given layout (and optionally a given task). The pool lives in the params (not on
the env object) so it is a traced argument: swapping pools as a curriculum moves the layout params does
not recompile, and nothing large is baked into the compiled program as a constant. When vmapping over
params, map the pool with ``in_axes=None`` (or broadcast it). A state from the pool keeps only the
layout's index (``layout_index``; reset writes and the step reads no per-env copy, the pool stays in
the GPU's cache), one from ``reset_with_layout`` keeps its own :class:`SiteMap`;
:meth:`SiteEnv.site_map` reads either, so a pooled state must be stepped with the params whose pool it
came from.

**Observation** (:meth:`SiteEnv.observe`): the *estimated* robot state and the *observed* workers
(through :func:`jaxnav.sensing.sense` when ``sensing`` is on: FoV, occlusion by tall clutter,
noise, dropouts, latency, pose drift; the sensor state lives in the env state, sensing runs at the
end of reset and of every step, the world keeps the truth), plus the ``num_clutter_entities``
nearest clutter primitives within ``clutter_range`` as static disc entities
(:func:`jaxnav.sensing.nearest_clutter_entities`, computed from the *estimated* pose against the
map), concatenated after the workers in ``obs.humans`` (``N + K`` rows, masks) so the SARL value
network consumes workers and static entities in one set. ``obs.workers`` / ``obs.entities`` hold the
two parts. With ``sensing`` off the observation is the truth.

**Global plan.** ``obs.robot.goal`` is where the planners should steer, not always the task's goal:
like the global planner of a ROS navigation stack, the env keeps a navigation function of the
episode's fixed goal (:mod:`jaxnav.navigation`: the 8-connected least-cost field over a grid of the
layout's clearances; cells closer than ``layout.nav_min_clearance`` to clutter are blocked, cells
within ``nav_comfort_clearance`` cost more; one field per bench / zone access point, computed with
the layout, :func:`envs.site_layout.navigation_fields`, so reset only picks one) and shows the *local goal*
``local_goal_lookahead`` metres down that field from the estimated pose (:meth:`SiteEnv.planner_goal`; reset and
step compute it once the estimate is known, :meth:`SiteEnv.with_path_goal`, and keep it as ``path_goal``).
Without it DWA's heading critic and SARL's goal features point straight at a goal 15-20 m away behind clutter
and the robot stalls in front of it. Accompany keeps
the follow goal (a moving goal, always near), led by ``accompany_goal_lead`` seconds while the
target walks: the planners see where the follow goal will be (``follow + lead * v_target``), or, where that is
behind clutter, the newest point of the target's trail the robot can drive to in a straight line. Without
the lead the robot tracking the follow point sits within its own radius of the goal, where a
CrowdNav-trained value network has only seen terminal states and the goal frame (the direction to the
goal) swings with every centimetre: SARL's choices oscillated and the in-band fraction failed (lab
scenario 2). ``local_goal_lookahead = 0`` shows the task's goal.
Success is always judged at the task's goal (``state.robot.goal``).

**Randomness.** The episode key of reset seeds ``state.rng``; every step splits it for the
workers' behaviour transitions and the sensor. So the dynamics are a function of the state and the
action (the ``key`` of ``step`` is unused, as in CrowdNav; wrappers use it to auto-reset), and
:meth:`SiteEnv.lookahead` reproduces the next worker states exactly (the privileged lookahead).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import site_layout as sl
from envs import site_workers as sw
from envs.crowdnav import COLLISION, DANGER, NOTHING, REACH_GOAL, TIMEOUT
from jaxnav import following, geometry, kinematics, navigation, orca, ranking, sensing
from jaxnav.danger import MOVING_SPEED, approach_cost, approach_excess  # noqa: F401 (re-exported for eval)
from jaxnav.types import ObservableAgents, RobotState

TASKS = ("send", "summon", "accompany")
SEND, SUMMON, ACCOMPANY = range(len(TASKS))

# outcome codes: CrowdNav's (0-4: nothing, danger, worker collision, success, timeout) plus the site's
CLUTTER_COLLISION, ACCOMPANY_FAILED = 5, 6
OUTCOME_NAMES = ("nothing", "danger", "collision", "success", "timeout", "clutter_collision", "accompany_failed")

HUSKY_FOOTPRINT = (1.0, 0.66)
HUSKY_RADIUS = float(np.hypot(HUSKY_FOOTPRINT[0] / 2, HUSKY_FOOTPRINT[1] / 2))  # 0.599 m

_START_CANDIDATES = 16
TRAIL_LENGTH = 12
"""Tracked positions of the accompany target kept as its trail (3 s at the 0.25 s step)."""
FOLLOW_MOVING_SPEED = 0.25
"""m/s: a tracked accompany target faster than this walks (the tracks' velocity noise is 0.1 m/s per axis)."""


def _f32(*values):
    return dataclasses.field(default_factory=lambda: jnp.asarray(values, jnp.float32))


@struct.dataclass
class SiteMap:
    """A layout and the geometry the step derives from it, fixed for an episode: the workers' obstacle
    edges and the robot's swept-collision pieces. Batched (leading axis = pool size) it is
    ``SiteParams.layout_pool``; a state holds one (``SiteState.site_map``) only when its layout did not come
    from the pool."""

    layout: sl.SiteLayout
    edges: orca.ObstacleEdges  # the layout as ORCA obstacle edges (workers)
    sweep_pieces: geometry.SweepPieces  # the clutter's pieces for the robot's swept collision test

    @property
    def size(self) -> int:
        """The pool size (leading axis) of a batched map."""
        return int(self.edges.point.shape[0])


@struct.dataclass
class SiteParams:
    """Traced construction-site parameters (m, s, rad). Names shared with CrowdNav's params where the
    planner reads them (``time_step``, ``robot_limits``, ``robot_v_pref``, ``collision_penalty``,
    ``success_reward``, ``discomfort_dist``, ``discomfort_penalty_factor``)."""

    layout: sl.SiteLayoutParams = struct.field(default_factory=sl.SiteLayoutParams)
    workers: sw.WorkerBehaviorParams = struct.field(default_factory=sw.WorkerBehaviorParams)
    sensor: sensing.SensorParams = struct.field(default_factory=sensing.SensorParams)
    layout_pool: Any = None  # optional batched SiteMap (leading axis = pool size): SiteEnv.with_layout_pool
    # robot
    robot_radius: jnp.ndarray = HUSKY_RADIUS
    robot_v_pref: jnp.ndarray = 1.0
    robot_limits: kinematics.UnicycleLimits = struct.field(default_factory=kinematics.husky_limits)
    time_step: jnp.ndarray = 0.25
    time_limit: jnp.ndarray = 60.0
    task_weights: jnp.ndarray = _f32(1.0, 1.0, 1.0)  # send, summon, accompany
    # rewards
    success_reward: jnp.ndarray = 1.0
    collision_penalty: jnp.ndarray = -0.25  # worker collision
    clutter_collision_penalty: jnp.ndarray = -0.25
    low_clutter_collides: jnp.ndarray = True
    discomfort_dist: jnp.ndarray = 0.2
    discomfort_penalty_factor: jnp.ndarray = 0.5
    # dangerous movements (the evaluation's definition, eval/METRICS.md): per second and m/s of approach above
    # the limit at close range; 0 = CrowdNav's reward (the default: a curriculum stage turns it on)
    danger_penalty: jnp.ndarray = 0.0
    danger_range: jnp.ndarray = 1.0  # m gap
    danger_approach_speed: jnp.ndarray = 0.5  # m/s toward a worker who sees the robot
    surprise_approach_speed: jnp.ndarray = 0.2  # m/s toward a worker who does not
    worker_fov_half_angle: jnp.ndarray = float(np.pi / 2)  # rad either side of the worker's facing
    # accompany
    accompany_min_gap: jnp.ndarray = 0.7
    accompany_max_gap: jnp.ndarray = 1.5
    accompany_reward: jnp.ndarray = 0.1  # per second in band
    accompany_success_fraction: jnp.ndarray = 0.7
    accompany_lost_gap: jnp.ndarray = 4.0
    accompany_start_delay: jnp.ndarray = 2.0
    accompany_path_length: jnp.ndarray = 2.0
    accompany_failure_penalty: jnp.ndarray = -0.25
    # clutter entities in the observation
    clutter_range: jnp.ndarray = 6.0
    clutter_entity_radius: jnp.ndarray = 0.05
    start_clearance: jnp.ndarray = 0.1  # free gap required around the accompany start
    # global plan (jaxnav.navigation): the planners steer for a local goal this far along the best path
    local_goal_lookahead: jnp.ndarray = 3.0  # m; 0 = the planners see the task's goal itself
    # the local goal stays in straight-line reach: the robot disc keeps this gap (m) on the way to it
    local_goal_clearance: jnp.ndarray = 0.1
    # accompany: the planners steer for the follow point this many seconds ahead of a walking target
    accompany_goal_lead: jnp.ndarray = 1.0  # s; 0 = the follow point as it is now
    accompany_follow_angle: jnp.ndarray = 0.0  # rad from directly behind a walking target, to the robot's side
    # surface gap the following controller aims for (jaxnav.following): above the 1 m danger range, so that a target
    # who stops is not approached fast; chosen on the validation cases (eval/METRICS.md)
    accompany_follow_gap: jnp.ndarray = 1.2


@struct.dataclass
class SiteState:
    robot: RobotState  # truth
    workers: sw.WorkerState  # truth
    layout_index: jnp.ndarray  # () int32: the episode's map in params.layout_pool, -1 when site_map holds it
    site_map: Any  # the episode's SiteMap when its layout is not from the pool (reset_with_layout), else None;
    # its layout keeps only the goal's navigation field (nav_fields / nav_moves of shape (1, rows, cols)).
    # Read it through SiteEnv.site_map(state, params) either way.
    sensor: sensing.SensorState
    est_robot: RobotState  # what the planner believes (== robot without sensing)
    seen_workers: ObservableAgents  # what the planner sees of the workers
    entities: ObservableAgents  # the K nearest clutter entities, from the estimated pose
    nav_goal: jnp.ndarray  # () int32: which of the layout's nav_fields leads to the episode's goal
    path_goal: jnp.ndarray  # (2,): the global plan's local goal from the estimated pose (SiteEnv.with_path_goal)
    task: jnp.ndarray  # () int32
    target: jnp.ndarray  # () int32: summon caller / accompany target (worker index)
    walk_time: jnp.ndarray  # accompany: s the target has walked
    band_time: jnp.ndarray  # accompany: s of that spent in band
    time: jnp.ndarray
    steps: jnp.ndarray
    rng: jnp.ndarray
    local_goal_lookahead: jnp.ndarray  # () m: params.local_goal_lookahead, 0 in accompany (a moving goal)
    goal_lead: jnp.ndarray  # () s: params.accompany_goal_lead in accompany, else 0
    trail: jnp.ndarray = None  # (TRAIL_LENGTH, 2) accompany: the target's last tracked positions, oldest first
    trail_mask: jnp.ndarray = None  # (TRAIL_LENGTH,) bool: recorded


class Observation(NamedTuple):
    """``humans`` = observed workers then clutter entities (what the value network consumes)."""

    robot: RobotState
    humans: ObservableAgents
    workers: ObservableAgents
    entities: ObservableAgents


class SiteEnv:
    """Construction site. Static: padded workers, layout config, clutter entities K, sensing, tasks."""

    def __init__(
        self,
        max_workers: int = 4,
        layout_config: sl.SiteLayoutConfig = sl.DEFAULT_CONFIG,
        num_clutter_entities: int = 8,
        sensing_on: bool = True,
        tasks: tuple[str, ...] = TASKS,
        occlusion: bool = True,
        max_latency: int = 4,
        circle_sides: int = 8,
        worker_obstacle_slots: tuple[int, int, int] | None = (4, 8, 4),
    ):
        if not 1 <= int(max_workers) <= 4:
            raise ValueError(f"max_workers must be in [1, 4] (groups are small), got {max_workers}")
        unknown = [t for t in tasks if t not in TASKS]
        if unknown or not tasks:
            raise ValueError(f"tasks must be a non-empty subset of {TASKS}, got {tasks}")
        if int(num_clutter_entities) < 0:
            raise ValueError(f"num_clutter_entities must be >= 0, got {num_clutter_entities}")
        self.max_workers = int(max_workers)
        self.layout_config = layout_config
        self.num_clutter_entities = int(num_clutter_entities)
        self.sensing = bool(sensing_on)
        self.tasks = tuple(tasks)
        self.task_mask = np.array([t in self.tasks for t in TASKS])
        self.occlusion = bool(occlusion)
        self.max_latency = int(max_latency)
        self.circle_sides = int(circle_sides)
        self.kinematics_model = "unicycle"
        if worker_obstacle_slots is not None:
            worker_obstacle_slots = tuple(int(k) for k in worker_obstacle_slots)
            if len(worker_obstacle_slots) != 3 or min(worker_obstacle_slots) < 0:
                raise ValueError(f"worker_obstacle_slots must be 3 counts >= 0, got {worker_obstacle_slots}")
        self.worker_obstacle_slots = worker_obstacle_slots

    # ------------------------------------------------------------------ parameters

    def default_params(self) -> SiteParams:
        return self.make_params()

    def make_params(self, **overrides: Any) -> SiteParams:
        """Defaults with ``overrides`` (top-level fields; ``layout`` / ``workers`` / ``sensor`` as
        objects or dicts of their fields), validated on the host, cast to float32.

        Keeps the sub-params consistent: ``layout.robot_radius = robot_radius`` (feasibility is
        checked for this robot) and ``workers.orca.time_step = time_step``.
        """
        names = {f.name for f in dataclasses.fields(SiteParams)}
        unknown = set(overrides) - names
        if unknown:
            raise ValueError(f"unknown site parameter(s) {sorted(unknown)}; known: {sorted(names)}")
        sub = {
            "layout": (sl.make_params, sl.SiteLayoutParams),
            "workers": (lambda **kw: sw.make_worker_params(self.max_workers, **kw), sw.WorkerBehaviorParams),
            "sensor": (sensing.make_sensor_params, sensing.SensorParams),
        }
        values = dict(overrides)
        for name, (build, _cls) in sub.items():
            given = values.get(name)
            if isinstance(given, dict):
                values[name] = build(**given)
            elif given is None:
                values[name] = build(**({"num_workers": min(3, self.max_workers)} if name == "workers" else {}))
        pool = values.pop("layout_pool", None)
        if isinstance(pool, sl.SiteLayout):
            pool = self.make_layout_pool(pool)
        elif pool is not None and not isinstance(pool, SiteMap):
            raise ValueError(
                f"layout_pool must be a batched SiteMap (SiteEnv.make_layout_pool) or SiteLayout, "
                f"got {type(pool).__name__}"
            )
        params = SiteParams().replace(**values)
        cast = {}
        for f in dataclasses.fields(SiteParams):
            if f.name in ("layout", "workers", "sensor", "layout_pool", "robot_limits"):
                continue
            value = getattr(params, f.name)
            cast[f.name] = jnp.asarray(value, bool if f.name == "low_clutter_collides" else jnp.float32)
        params = params.replace(**cast, layout_pool=pool)
        params = params.replace(
            layout=sl.canonical_params(params.layout.replace(robot_radius=params.robot_radius)),
            workers=params.workers.replace(orca=params.workers.orca.replace(time_step=params.time_step)),
        )
        self.validate_params(params)
        return params

    def validate_params(self, params: SiteParams) -> None:
        """Raise ``ValueError`` naming the first invalid parameter (host side)."""

        def v(name):
            return np.asarray(getattr(params, name), np.float64)

        for f in dataclasses.fields(SiteParams):
            if f.name in ("layout", "workers", "sensor", "layout_pool", "robot_limits"):
                continue
            if not np.all(np.isfinite(v(f.name))):
                raise ValueError(f"site parameter {f.name} must be finite, got {v(f.name)}")
        for name in (
            "robot_radius",
            "robot_v_pref",
            "time_step",
            "time_limit",
            "accompany_lost_gap",
            "clutter_entity_radius",
        ):
            if np.any(v(name) <= 0):
                raise ValueError(f"site parameter {name} must be > 0, got {v(name)}")
        for name in (
            "discomfort_dist",
            "discomfort_penalty_factor",
            "accompany_min_gap",
            "accompany_follow_gap",
            "accompany_reward",
            "accompany_start_delay",
            "accompany_path_length",
            "clutter_range",
            "start_clearance",
            "local_goal_clearance",
            "accompany_goal_lead",
            "danger_penalty",
            "danger_range",
            "danger_approach_speed",
            "surprise_approach_speed",
        ):
            if np.any(v(name) < 0):
                raise ValueError(f"site parameter {name} must be >= 0, got {v(name)}")
        if np.any(v("accompany_min_gap") > v("accompany_max_gap")):
            raise ValueError("site parameters need accompany_min_gap <= accompany_max_gap")
        fov = v("worker_fov_half_angle")
        if np.any(fov < 0) or np.any(fov > np.pi):
            raise ValueError(f"worker_fov_half_angle must be in [0, pi] rad, got {fov}")
        angle = v("accompany_follow_angle")
        if np.any(angle < 0) or np.any(angle > np.pi / 2):
            raise ValueError(f"accompany_follow_angle must be in [0, pi/2] rad, got {angle}")
        frac = v("accompany_success_fraction")
        if np.any(frac < 0) or np.any(frac > 1):
            raise ValueError(f"accompany_success_fraction must be in [0, 1], got {frac}")
        weights = v("task_weights")
        if weights.shape[-1:] != (len(TASKS),) or np.any(weights < 0):
            raise ValueError(f"task_weights must be {len(TASKS)} non-negative weights {TASKS}, got {weights}")
        if np.any((weights * self.task_mask).sum(-1) <= 0):
            raise ValueError(f"task_weights {weights} give no weight to this env's tasks {self.tasks}")
        kinematics.validate_limits(params.robot_limits)
        sw.validate_worker_params(params.workers, self.max_workers)
        sensing.validate_sensor_params(params.sensor, self.max_latency)
        if np.any(weights[..., ACCOMPANY] * self.task_mask[ACCOMPANY] > 0) and np.any(
            np.asarray(params.workers.num_workers) < 1
        ):
            raise ValueError("the accompany task needs num_workers >= 1")

    def with_layout_pool(self, params: SiteParams, key, size: int) -> SiteParams:
        """``params`` with a pool of ``size`` feasible layouts generated from ``params.layout``."""
        layouts = sl.generate_layouts(key, int(size), params.layout, self.layout_config, feasible=True)
        return params.replace(layout_pool=self.make_layout_pool(layouts))

    def make_site_map(self, layout: sl.SiteLayout) -> SiteMap:
        """``layout`` with the step's geometry derived from it (obstacle edges, swept-collision pieces)."""
        with jax.named_scope("obstacle_edges"):
            edges = sl.layout_obstacle_edges(layout, self.circle_sides)
        return SiteMap(layout=layout, edges=edges, sweep_pieces=geometry.sweep_pieces(layout.clutter))

    def make_layout_pool(self, layouts: sl.SiteLayout) -> SiteMap:
        """A batch of layouts (leading axis = pool size) as ``SiteParams.layout_pool``: every layout with its
        geometry, derived once here instead of on every reset."""
        return self._site_maps(layouts)

    @functools.cached_property
    def _site_maps(self):
        """:meth:`make_site_map` over a batch, jitted once per env (every pool of a run reuses the program)."""
        return jax.jit(jax.vmap(self.make_site_map))

    def site_map(self, state: SiteState, params: SiteParams) -> SiteMap:
        """The episode's layout and geometry (:func:`state_site_map`)."""
        return state_site_map(state, params)

    # ------------------------------------------------------------------ reset

    def reset(self, key, params: SiteParams):
        """A fresh episode: a layout (from ``params.layout_pool`` if given, else generated), workers,
        task, robot. Returns ``(observation, state)``."""
        key_layout, key_rest = jax.random.split(key)
        if params.layout_pool is None:
            layout = sl.generate_feasible_layout(key_layout, params.layout, self.layout_config)
            return self.reset_with_layout(key_rest, layout, params)
        index = jax.random.randint(key_layout, (), 0, _layout_pool(params).size)
        return self.reset_from_pool(key_rest, index, params)

    def reset_from_pool(self, key, index, params: SiteParams, task=-1):
        """An episode on ``params.layout_pool[index]`` (traced int, so it cannot be checked: out of range, JAX's
        indexing clamps it); the state keeps only the index, so a reset writes and a step reads no per-env copy of
        the layout. ``task`` as :meth:`reset_with_layout`."""
        site_map = jax.tree.map(lambda x: x[index], _layout_pool(params))
        return self._reset(key, site_map, jnp.asarray(index, jnp.int32), params, task)

    def reset_with_layout(self, key, layout: sl.SiteLayout, params: SiteParams, task=-1):
        """An episode on ``layout``, kept in the state; ``task`` (traced int) forces a task index, ``-1``
        draws it."""
        return self._reset(key, self.make_site_map(layout), None, params, task)

    def _reset(self, key, site_map: SiteMap, layout_index, params: SiteParams, task):
        """The episode on ``site_map``: pooled (``layout_index``, the state holds the index) or the state's own
        (``layout_index is None``)."""
        k_task, k_zone, k_workers, k_caller, k_sense, k_rng = jax.random.split(key, 6)
        n = self.max_workers
        layout = site_map.layout
        weights = jnp.where(jnp.asarray(self.task_mask), params.task_weights, 0.0)
        drawn = jax.random.categorical(k_task, jnp.log(jnp.maximum(weights, 1e-30)))
        drawn = jnp.where(jnp.any(weights > 0), drawn, 0)
        task = jnp.where(jnp.asarray(task) >= 0, jnp.asarray(task), drawn).astype(jnp.int32)
        accompany = task == ACCOMPANY

        order = jnp.argsort(~layout.zone_mask, stable=True)  # the workers' zone sequence (valid first)
        access = layout.zone_access[order]
        num_zones = jnp.maximum(jnp.sum(layout.zone_mask), 1)
        start_zone = jax.random.randint(k_zone, (), 0, num_zones)
        start = jnp.where(task == SEND, access[start_zone], layout.bench_access)

        wparams = params.workers.replace(
            num_workers=jnp.where(accompany, jnp.maximum(params.workers.num_workers, 1), params.workers.num_workers)
        )
        with jax.named_scope("init_workers"):
            workers = sw.init_workers(
                k_workers,
                layout.zone_centers,
                layout.zone_mask,
                None,
                wparams,
                n,
                sl.placement_clutter(layout, self.circle_sides),
                keep_out_position=start,
                keep_out_radius=params.robot_radius,
            )
        # accompany: worker 0 migrates between zones, starting after the configured delay
        first = (jnp.arange(n) == 0) & accompany
        workers = workers.replace(
            behavior=jnp.where(first, sw.ZONE_WALK, workers.behavior).astype(jnp.int32),
            phase_duration=jnp.where(first, params.accompany_start_delay, workers.phase_duration),
        )
        logits = jnp.where(workers.mask, 0.0, -jnp.inf)
        caller = jnp.where(jnp.any(workers.mask), jax.random.categorical(k_caller, logits), 0)
        target = jnp.where(accompany, 0, caller).astype(jnp.int32)
        caller_zone = jnp.where(jnp.any(workers.mask), workers.zone_index[caller], start_zone)

        with jax.named_scope("accompany_start"):
            follow_start = self._accompany_start(layout, workers, params)
        position = jnp.where(accompany, follow_start, start)
        goal = jnp.select(
            [task == SEND, task == SUMMON], [layout.bench_access, access[caller_zone]], workers.position[0]
        )
        look_at = jnp.where(accompany, workers.position[0], goal) - position
        robot = RobotState(
            position=position.astype(jnp.float32),
            velocity=jnp.zeros(2, jnp.float32),
            heading=jnp.arctan2(look_at[1], look_at[0]).astype(jnp.float32),
            speed=jnp.float32(0.0),
            omega=jnp.float32(0.0),
            goal=goal.astype(jnp.float32),
            radius=jnp.asarray(params.robot_radius, jnp.float32),
            v_pref=jnp.asarray(params.robot_v_pref, jnp.float32),
        )
        # the worker asks for company standing by the robot: the first goal is its follow goal before any detection
        start_goal = following.follow_goal(
            robot.position,
            robot.radius,
            workers.position[target],
            workers.velocity[target],
            workers.radius[target],
            self.follow_params(params),
        )
        robot = robot.replace(goal=jnp.where(accompany, start_goal, goal))
        sensor = sensing.init_sensor(n, self.max_latency)
        with jax.named_scope("sense"):
            sensor, est, seen = self._sense(k_sense, sensor, robot, workers, layout, params)
        with jax.named_scope("entities"):
            entities = self._entities(layout, est.position, params)
        zero = jnp.float32(0.0)
        nav_goal = jnp.where(task == SUMMON, 1 + order[caller_zone], 0).astype(jnp.int32)  # field 0: bench
        own_map = None if layout_index is not None else site_map.replace(layout=_goal_field_only(layout, nav_goal))
        state = SiteState(
            robot=robot,
            workers=workers,
            sensor=sensor,
            est_robot=est,
            layout_index=jnp.int32(-1) if layout_index is None else layout_index,
            site_map=own_map,
            seen_workers=seen,
            entities=entities,
            nav_goal=nav_goal,
            path_goal=jnp.zeros(2, jnp.float32),
            task=task,
            target=target,
            walk_time=zero,
            band_time=zero,
            time=zero,
            steps=jnp.int32(0),
            rng=k_rng,
            local_goal_lookahead=jnp.where(accompany, 0.0, params.local_goal_lookahead).astype(jnp.float32),
            goal_lead=jnp.where(accompany, params.accompany_goal_lead, 0.0).astype(jnp.float32),
            # the target asks for company standing by the robot: its position then starts the trail
            trail=jnp.zeros((TRAIL_LENGTH, 2), jnp.float32).at[-1].set(workers.position[target]),
            trail_mask=jnp.zeros(TRAIL_LENGTH, bool).at[-1].set(accompany),
        )
        state = self.with_path_goal(state, params)
        with jax.named_scope("observe"):
            return self.observe(state), state

    def with_path_goal(self, state: SiteState, params: SiteParams) -> SiteState:
        """``state`` with ``path_goal``: the point ``local_goal_lookahead`` metres along the episode's navigation
        field from the *estimated* pose (:func:`jaxnav.navigation.local_goal`), or the task's goal itself
        (lookahead 0, the goal near along the field, or nothing reachable near). In accompany: the follow goal
        ``goal_lead`` seconds ahead of the walking target, or, where the robot cannot drive straight to it, the
        newest point of the target's trail it can (:func:`jaxnav.following.trail_goal`). Reset and step call it
        once the estimate is known; code that builds a state by hand calls it too."""
        if state.site_map is not None:  # the state's own layout keeps only its goal's field
            fields, moves, index = state.site_map.layout.nav_fields, state.site_map.layout.nav_moves, 0
        else:  # the pool's fields, looked up in place: (pool size x fields) stacked
            pool = _layout_pool(params).layout
            count = pool.nav_fields.shape[1]
            fields = pool.nav_fields.reshape((-1,) + pool.nav_fields.shape[2:])
            moves = pool.nav_moves.reshape((-1,) + pool.nav_moves.shape[2:])
            index = state.layout_index * count + state.nav_goal
        path_goal = navigation.local_goal(
            fields,
            (0.0, 0.0),
            self.layout_config.nav_resolution,
            state.est_robot.position,
            state.est_robot.goal,
            state.local_goal_lookahead,
            field_index=index,
            moves=moves,
            clutter=self.clutter(state, params),
            radius=state.est_robot.radius,
            clearance=params.local_goal_clearance,
        )
        led = state.est_robot.goal + state.goal_lead * self.goal_velocity(state)
        follow = following.trail_goal(
            state.est_robot.position,
            state.est_robot.radius,
            led,
            state.trail,
            state.trail_mask,
            self.clutter(state, params),
            params.local_goal_clearance,
        )
        path_goal = jnp.where(state.task == ACCOMPANY, follow, path_goal)
        return state.replace(path_goal=path_goal.astype(jnp.float32))

    def planner_goal(self, state: SiteState) -> jnp.ndarray:
        """Where the planners steer (2,): ``state.path_goal`` (:meth:`with_path_goal`: the global plan's local
        goal, the task's goal, or in accompany the led follow goal or a trail point); with a zero lookahead
        outside accompany, the task's goal."""
        led = state.est_robot.goal + state.goal_lead * self.goal_velocity(state)
        return jnp.where((state.local_goal_lookahead > 0) | (state.task == ACCOMPANY), state.path_goal, led)

    def goal_ahead(self, state: SiteState, seconds) -> jnp.ndarray:
        """The planner goal as it will be ``seconds`` from now at :meth:`goal_velocity` (2,), whatever the
        lead :meth:`planner_goal` shows: the follow point ``seconds`` ahead of a walking accompany target,
        :meth:`planner_goal` itself for a fixed goal."""
        return self.planner_goal(state) + (seconds - state.goal_lead) * self.goal_velocity(state)

    def _accompany_start(self, layout, workers: sw.WorkerState, params):
        """A clutter-free spot at mid-band gap from worker 0, behind it w.r.t. its next zone if possible."""
        target = workers.position[0]
        nxt, _ = sw._next_zone(workers.zone_index[0], workers.zone_dir[0], workers.num_zones)
        ahead = workers.zones[nxt] - target
        behind = jnp.arctan2(-ahead[1], -ahead[0])
        # candidates: behind first, then alternating sides further and further round
        offsets = np.array([0.0] + [s * k for k in range(1, _START_CANDIDATES // 2 + 1) for s in (1, -1)])[
            :_START_CANDIDATES
        ] * (2 * np.pi / _START_CANDIDATES)
        angles = behind + jnp.asarray(offsets, jnp.float32)
        distance = params.robot_radius + workers.radius[0] + 0.5 * (params.accompany_min_gap + params.accompany_max_gap)
        candidates = target + distance * jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
        clear = jax.vmap(lambda p: geometry.disc_clearance(layout.clutter, p, params.robot_radius))(candidates)
        gaps = geometry.norm2(candidates[:, None] - workers.position[None]) - params.robot_radius - workers.radius[None]
        apart = jnp.all((gaps > params.start_clearance) | ~workers.mask[None], axis=1)
        inside = jnp.all((candidates > 0) & (candidates < layout.area_size), axis=1)
        ok = (clear > params.start_clearance) & apart & inside
        order = jnp.argsort(~layout.zone_mask, stable=True)
        fallback = layout.zone_access[order][workers.zone_index[0]]
        return jnp.where(jnp.any(ok), candidates[jnp.argmax(ok)], fallback)

    # ------------------------------------------------------------------ helpers

    def goal_is_moving(self, state: SiteState) -> jnp.ndarray:
        """``True`` while ``robot.goal`` moves: in accompany, while the tracked target walks (faster than
        :data:`FOLLOW_MOVING_SPEED`). A planner must not brake "at the goal" there (CrowdNav's at-goal brake would
        let the goal run away; :meth:`jaxnav.planner.Planner.act` reads this); while the target stands the
        follow goal is a fixed goal and the brake holds."""
        t = state.target
        speed = geometry.norm2(state.seen_workers.velocity[t])
        return (state.task == ACCOMPANY) & state.seen_workers.mask[t] & (speed > FOLLOW_MOVING_SPEED)

    def follows_worker(self, state: SiteState) -> jnp.ndarray:
        """``True`` in accompany: the goal is the follow goal of the target, walking or standing
        (:func:`envs.dwa.following_speed` regulates the distance to it)."""
        return state.task == ACCOMPANY

    def goal_velocity(self, state: SiteState) -> jnp.ndarray:
        """The velocity ``robot.goal`` moves with (2,): the walking accompany target's tracked velocity (the
        follow goal moves with it while it walks straight), zero for a fixed goal. Planners can aim where the goal
        will be."""
        return jnp.where(self.goal_is_moving(state), state.seen_workers.velocity[state.target], 0.0)

    def clutter(self, state: SiteState, params: SiteParams) -> geometry.Clutter:
        """The layout's clutter (walls, workbench, tall and low objects), for the planner's DWA mask."""
        return self.site_map(state, params).layout.clutter

    def collision_clutter(self, state: SiteState, params: SiteParams) -> geometry.Clutter:
        """What the robot collides with: all clutter, or without the low objects (``low_clutter_collides``)."""
        layout = self.site_map(state, params).layout
        c = layout.clutter
        keep = lambda mask, kind: mask & (params.low_clutter_collides | ~sl._low_kind(kind))  # noqa: E731
        return c.replace(
            segment_mask=keep(c.segment_mask, layout.segment_kind),
            box_mask=keep(c.box_mask, layout.box_kind),
            circle_mask=keep(c.circle_mask, layout.circle_kind),
        )

    def _sense(self, key, sensor, robot, workers, layout, params):
        truth = sw.workers_as_agent_set(workers).observable()
        if not self.sensing:
            return sensor, robot, truth
        occluders = sl.static_clutter(layout, include_low=False) if self.occlusion else None
        return sensing.sense(key, sensor, robot, truth, params.sensor, occluders, dt=params.time_step)

    def _entities(self, layout, position, params) -> ObservableAgents:
        return sensing.nearest_clutter_entities(
            layout.clutter, position, self.num_clutter_entities, params.clutter_range, params.clutter_entity_radius
        )

    def observe(self, state: SiteState) -> Observation:
        """Estimated robot, observed workers and the K nearest clutter entities (from the estimated pose,
        computed when the state was made)."""
        robot = state.est_robot.replace(goal=self.planner_goal(state))
        return Observation(
            robot=robot,
            humans=_concat(state.seen_workers, state.entities),
            workers=state.seen_workers,
            entities=state.entities,
        )

    def worker_edges(self, state: SiteState, params: SiteParams) -> orca.ObstacleEdges:
        """The obstacle edges the workers' ORCA sees this step.

        ORCA's linear programs cost O(E^2) in the edge slots, and a full layout has ~330 edges, so by
        default (``worker_obstacle_slots = (segments, boxes, circles)``) only the primitives nearest to
        any active worker are kept, whole (every edge of a kept polygon, so the inside tests stay
        right): the ``k`` nearest segments, boxes and circles by the distance from their boundary (a
        circle's, not its polygon's) to the nearest worker.
        RVO2 ignores edges beyond ``time_horizon_obst * max_speed + radius`` (5.3 m at the defaults)
        anyway, so this is exact whenever no more than ``k`` primitives of a group lie within that
        range of some worker; otherwise the farthest are dropped. ``None`` keeps every edge.
        """
        site_map = self.site_map(state, params)
        edges = site_map.edges
        if self.worker_obstacle_slots is None:
            return edges
        c = geometry._sanitize(sl.static_clutter(site_map.layout, include_low=True))  # the edges' primitives
        groups = ((c.max_segments, 2), (c.max_boxes, 4), (c.max_circles, self.circle_sides))
        w = state.workers
        # distance from the nearest worker to each primitive's boundary (a box's = its nearest edge's;
        # a circle's is within r (1 - cos(pi / sides)) of its polygon's)
        distances = jax.vmap(
            lambda p: (
                geometry.point_segment_distance(p, c.segment_start, c.segment_end),
                jnp.abs(geometry.point_box_signed_distance(p, c.box_center, c.box_half_extent, c.box_angle)),
                jnp.abs(geometry.norm2(p - c.circle_center) - c.circle_radius),
            )
        )(w.position)
        masks = (c.segment_mask, c.box_mask, c.circle_mask)
        nearest = [
            jnp.where(m, jnp.min(jnp.where(w.mask[:, None], d, jnp.inf), axis=0), jnp.inf)
            for d, m in zip(distances, masks)
        ]
        picks, offset = [], 0
        for (count, sides), keep, per_primitive in zip(groups, self.worker_obstacle_slots, nearest):
            keep = min(keep, count)
            if keep > 0:
                chosen = ranking.smallest_k(per_primitive, keep)
                picks.append((offset + chosen[:, None] * sides + jnp.arange(sides)[None]).reshape(-1))
            offset += count * sides
        if not picks:
            return orca.no_obstacles()
        index = jnp.concatenate(picks)
        return jax.tree.map(lambda x: x[index], edges)

    def worker_step(self, state: SiteState, params: SiteParams) -> sw.WorkerState:
        """The workers' true next states (depends on the state only, not on the robot's action)."""
        key = jax.random.split(state.rng, 3)[0]
        with jax.named_scope("worker_edges"):
            edges = self.worker_edges(state, params)
        return sw.step_workers(
            key,
            state.workers,
            state.robot.position,
            state.robot.radius,
            edges,
            params.workers,
            params.time_step,
            robot_velocity=state.robot.velocity,
        )

    def robot_next(self, robot: RobotState, action, params: SiteParams) -> RobotState:
        return kinematics.apply_action("unicycle", robot, action, params.robot_limits, params.time_step)

    def outcome(self, state: SiteState, workers_next: sw.WorkerState, robot_next: RobotState, params: SiteParams):
        """Reward and outcome of moving the robot to ``robot_next`` while the workers move to ``workers_next``.

        Returns ``(reward, code, extras)`` with ``extras`` = dict(dmin, clearance, walk_time, band_time,
        gap, in_band).
        """
        robot, workers = state.robot, state.workers
        site_map = self.site_map(state, params)
        rel_start = workers.position - robot.position
        rel_end = workers_next.position - robot_next.position
        gap = (
            jax.vmap(lambda a, b: geometry.point_segment_distance(jnp.zeros(2), a, b))(rel_start, rel_end)
            - workers_next.radius
            - robot.radius
        )
        gap = jnp.where(workers_next.mask, gap, jnp.inf)
        dmin = jnp.min(gap, initial=jnp.inf)
        worker_collision = jnp.any(gap < 0.0)
        toc = geometry.sweep_time_of_contact(
            self.collision_clutter(state, params),
            robot.position,
            robot_next.position,
            robot.radius,
            pieces=site_map.sweep_pieces,
        )
        clutter_collision = toc <= 1.0
        clearance = geometry.disc_clearance(site_map.layout.clutter, robot_next.position, robot.radius)

        # task progress
        accompany = state.task == ACCOMPANY
        reached = geometry.norm2(robot_next.position - robot.goal) < robot.radius
        t = state.target
        target_gap = (
            geometry.norm2(robot_next.position - workers_next.position[t]) - robot.radius - workers_next.radius[t]
        )
        in_path = _in_path(
            robot_next.position,
            workers_next.position[t],
            workers_next.velocity[t],
            robot.radius + workers_next.radius[t],
            params.accompany_path_length,
        )
        walking = workers_next.phase[t] == sw.WALK
        status = accompany_update(target_gap, in_path, walking, state.walk_time, state.band_time, params)
        success = jnp.where(accompany, status["success"], reached)
        failed = accompany & status["failure"]

        timeout = state.time >= params.time_limit - 1.0
        danger = dmin < params.discomfort_dist
        code = jnp.select(
            [timeout, worker_collision, clutter_collision, success, failed, danger],
            [TIMEOUT, COLLISION, CLUTTER_COLLISION, REACH_GOAL, ACCOMPANY_FAILED, DANGER],
            NOTHING,
        )
        discomfort = jnp.where(
            danger, (dmin - params.discomfort_dist) * params.discomfort_penalty_factor * params.time_step, 0.0
        )
        danger_cost = approach_cost(
            robot.position,
            robot_next.velocity,
            workers.position,
            workers_next.velocity,
            worker_facing(workers_next, site_map.layout),
            gap,
            workers_next.mask,
            params,
        )
        shaping = (
            discomfort
            - params.danger_penalty * params.time_step * danger_cost
            + jnp.where(accompany, status["reward"], 0.0)
        )
        reward = jnp.select(
            [
                code == TIMEOUT,
                code == COLLISION,
                code == CLUTTER_COLLISION,
                code == REACH_GOAL,
                code == ACCOMPANY_FAILED,
            ],
            [
                0.0,
                params.collision_penalty,
                params.clutter_collision_penalty,
                params.success_reward,
                params.accompany_failure_penalty,
            ],
            shaping,
        )
        extras = dict(
            dmin=dmin,
            clearance=clearance,
            walk_time=status["walk_time"],
            band_time=status["band_time"],
            target_gap=target_gap,
            in_band=status["in_band"] & accompany,
        )
        return reward.astype(jnp.float32), code.astype(jnp.int32), extras

    # ------------------------------------------------------------------ dynamics

    def lookahead(self, state: SiteState, action, params: SiteParams):
        """The privileged one-step lookahead (CrowdNav ``query_env=true``): ``(reward, code, robot_next,
        next observable agents)``; agents = the workers' true next states, then the clutter entities
        re-centred on the robot's next (true) position; the next goal is the planner's goal moved for one step
        at :meth:`goal_velocity` (accompany's follow point walks with the target). Nothing moves."""
        workers_next = self.worker_step(state, params)
        robot_next = self.robot_next(state.robot, action, params)
        reward, code, _ = self.outcome(state, workers_next, robot_next, params)
        agents = sw.workers_as_agent_set(workers_next).observable()
        entities = self._entities(self.site_map(state, params).layout, robot_next.position, params)
        # the value net sees what obs shows; a walking accompany target carries the follow point one step on
        robot_next = robot_next.replace(goal=self.planner_goal(state) + params.time_step * self.goal_velocity(state))
        return reward, code, robot_next, _concat(agents, entities)

    def advance(self, state: SiteState, robot_next, workers_next, extras: dict, params: SiteParams) -> SiteState:
        """The state after a step that moved the robot to ``robot_next`` and the workers to ``workers_next``
        (``extras`` from :meth:`outcome`): the sensing, the accompany goal from the tracked target
        (:meth:`follow_update`), the clutter entities and the path goal. :meth:`step` and the MJX closed loop
        (``eval.mjx_eval.posed_step``) share it."""
        _, k_sense, rng = jax.random.split(state.rng, 3)
        layout = self.site_map(state, params).layout
        with jax.named_scope("sense"):
            sensor, est, seen = self._sense(k_sense, state.sensor, robot_next, workers_next, layout, params)
        with jax.named_scope("follow"):
            goal, trail, trail_mask = self.follow_update(state, est, seen, params)
        with jax.named_scope("entities"):
            entities = self._entities(layout, est.position, params)
        next_state = state.replace(
            robot=robot_next.replace(goal=goal),
            workers=workers_next,
            sensor=sensor,
            est_robot=est.replace(goal=goal),
            seen_workers=seen,
            entities=entities,
            walk_time=extras["walk_time"],
            band_time=extras["band_time"],
            time=state.time + params.time_step,
            steps=state.steps + 1,
            rng=rng,
            trail=trail,
            trail_mask=trail_mask,
        )
        return self.with_path_goal(next_state, params)

    def follow_params(self, params: SiteParams) -> following.FollowParams:
        """The following controller's parameters (:mod:`jaxnav.following`): the middle of the accompany band,
        ``accompany_follow_angle``, and :data:`FOLLOW_MOVING_SPEED`."""
        return following.FollowParams(
            follow_gap=params.accompany_follow_gap,
            follow_angle=params.accompany_follow_angle,
            moving_speed=jnp.float32(FOLLOW_MOVING_SPEED),
        )

    def follow_update(self, state: SiteState, est: RobotState, seen: ObservableAgents, params: SiteParams):
        """``(goal, trail, trail_mask)`` after a step: in accompany, the follow goal of the *tracked* target
        (:func:`jaxnav.following.follow_goal`, from the estimated pose) and the target's trail, its last
        :data:`TRAIL_LENGTH` tracked positions (the first: where it stood when it asked for company). While the
        target is not tracked (occluded, out of view) the goal is where it was last seen (the robot disc beside
        that spot), so the robot goes to re-acquire it instead of standing blind. The task's goal outside accompany."""
        t = state.target
        accompany = state.task == ACCOMPANY
        tracked = seen.mask[t] & accompany
        follow_params = self.follow_params(params)
        follow = following.follow_goal(
            est.position, est.radius, seen.position[t], seen.velocity[t], seen.radius[t], follow_params
        )
        trail = jnp.where(tracked, jnp.roll(state.trail, -1, axis=0).at[-1].set(seen.position[t]), state.trail)
        trail_mask = jnp.where(tracked, jnp.roll(state.trail_mask, -1).at[-1].set(True), state.trail_mask)
        # not tracked (occluded, out of view): the follow goal of where the target was last seen, to re-acquire it
        last_seen = following.follow_goal(
            est.position,
            est.radius,
            trail[-1],
            jnp.zeros(2),
            state.workers.radius[t],
            follow_params.replace(follow_gap=0.0),
        )
        goal = jnp.where(tracked, follow, jnp.where(accompany & trail_mask[-1], last_seen, state.robot.goal))
        return goal, trail, trail_mask

    def step(self, key, state: SiteState, action, params: SiteParams):
        """One step. Returns ``(obs, state, reward, terminated, truncated, info)``; ``key`` is unused."""
        del key
        with jax.named_scope("worker_step"):  # named scopes: profiler traces group device time by part
            workers_next = self.worker_step(state, params)
        robot_next = self.robot_next(state.robot, action, params)
        with jax.named_scope("outcome"):
            reward, code, extras = self.outcome(state, workers_next, robot_next, params)
        next_state = self.advance(state, robot_next, workers_next, extras, params)
        terminated = (
            (code == COLLISION) | (code == CLUTTER_COLLISION) | (code == REACH_GOAL) | (code == ACCOMPANY_FAILED)
        )
        truncated = code == TIMEOUT
        info = {
            "outcome": code,
            "dmin": extras["dmin"],
            "clutter_clearance": extras["clearance"],
            "task": state.task,
            "time": next_state.time,
            "target_gap": extras["target_gap"],
            "in_band": extras["in_band"],
        }
        with jax.named_scope("observe"):
            obs = self.observe(next_state)
        return obs, next_state, reward, terminated, truncated, info


def state_site_map(state: SiteState, params: SiteParams) -> SiteMap:
    """The episode's layout and geometry: the state's own, or its entry of ``params.layout_pool`` (the pool the
    state was reset from: an index into another pool reads another layout). Of the layout's navigation fields
    only the goal's is kept (``nav_fields`` / ``nav_moves`` of shape ``(1, rows, cols)``)."""
    if state.site_map is not None:
        return state.site_map
    if params.layout_pool is None:
        raise ValueError(
            "this site state's layout is params.layout_pool[state.layout_index], but the params "
            "have no layout_pool: pass the params the state was reset with"
        )
    site_map = jax.tree.map(lambda x: x[state.layout_index], _layout_pool(params))
    return site_map.replace(layout=_goal_field_only(site_map.layout, state.nav_goal))


def _goal_field_only(layout: sl.SiteLayout, nav_goal) -> sl.SiteLayout:
    """``layout`` with only navigation field ``nav_goal`` (and its moves) kept, as a stack of one."""
    return layout.replace(nav_fields=layout.nav_fields[nav_goal][None], nav_moves=layout.nav_moves[nav_goal][None])


def _layout_pool(params: SiteParams) -> SiteMap:
    pool = params.layout_pool
    if not isinstance(pool, SiteMap):
        raise ValueError(
            f"params.layout_pool must be a batched SiteMap (SiteEnv.with_layout_pool, "
            f"SiteEnv.make_layout_pool), got {type(pool).__name__}"
        )
    return pool


def _concat(a: ObservableAgents, b: ObservableAgents) -> ObservableAgents:
    return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)


def _in_path(robot_position, target_position, target_velocity, radii, path_length):
    """The robot disc overlaps the corridor ahead of a walking target (its next ``path_length`` m)."""
    speed = geometry.norm2(target_velocity)
    u = target_velocity / jnp.maximum(speed, 1e-9)
    rel = robot_position - target_position
    along = jnp.dot(rel, u)
    lateral = jnp.abs(rel[0] * u[1] - rel[1] * u[0])
    return (speed > 1e-3) & (along > 0) & (along <= path_length) & (lateral < radii)


def heading_of(direction, fallback):
    """Angle of ``direction`` rows ``(N, 2)``, ``fallback (N,)`` where a row is (near) zero."""
    moving = geometry.norm2(direction) > 1e-6
    return jnp.where(moving, jnp.arctan2(direction[..., 1], direction[..., 0]), fallback)


def standing_heading(workers: sw.WorkerState, layout: sl.SiteLayout):
    """Where a worker faces without walking: towards its goal, else the nearest point of the formwork wall
    (``(N,)`` rad; 0 for padding). The evaluation starts every worker's held heading from it."""
    a, b = layout.formwork_start, layout.formwork_end
    ab = b - a
    t = jnp.clip(geometry.dot2(workers.position - a, ab) / jnp.maximum(geometry.dot2(ab, ab), 1e-9), 0.0, 1.0)
    wall = heading_of(a + t[:, None] * ab - workers.position, jnp.zeros(workers.position.shape[0]))
    return jnp.where(workers.mask, heading_of(workers.goal - workers.position, wall), 0.0)


def worker_facing(workers: sw.WorkerState, layout: sl.SiteLayout):
    """Unit facing ``(N, 2)``: the walking direction of a moving worker, else :func:`standing_heading`."""
    moving = geometry.norm2(workers.velocity) > MOVING_SPEED
    angle = jnp.where(
        moving, jnp.arctan2(workers.velocity[:, 1], workers.velocity[:, 0]), standing_heading(workers, layout)
    )
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)


def accompany_update(gap, in_path, walking, walk_time, band_time, params: SiteParams) -> dict:
    """The accompany bookkeeping of one step (pure; documented in the module docstring).

    ``gap``: robot-to-target surface gap after the step; ``in_path``: the robot is in the walking
    target's path; ``walking``: the target walks during this step; ``walk_time`` / ``band_time``: the
    totals before the step. Returns the new totals, ``in_band``, ``success``, ``failure`` and the
    shaping ``reward`` of the step.
    """
    dt = params.time_step
    in_band = (gap >= params.accompany_min_gap) & (gap <= params.accompany_max_gap) & ~in_path
    walk_time_new = walk_time + jnp.where(walking, dt, 0.0)
    band_time_new = band_time + jnp.where(walking & in_band, dt, 0.0)
    finished = (walk_time > 0) & ~walking  # the walk ended (arrived at the next zone, or gave up)
    enough = band_time >= params.accompany_success_fraction * walk_time - 1e-4
    lost = gap > params.accompany_lost_gap
    violation = jnp.maximum(params.accompany_min_gap - gap, 0.0) + jnp.maximum(gap - params.accompany_max_gap, 0.0)
    violation = jnp.where(in_path, 1.0, jnp.minimum(violation, 1.0))
    reward = jnp.where(in_band, params.accompany_reward * dt, -params.accompany_reward * dt * violation)
    return dict(
        walk_time=walk_time_new,
        band_time=band_time_new,
        in_band=in_band,
        success=finished & enough & ~lost,
        failure=lost | (finished & ~enough),
        reward=reward,
    )
