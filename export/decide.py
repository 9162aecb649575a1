"""The onboard planner, numpy twin of ``jaxnav/planner.py``'s ``Planner``: :class:`Runtime` turns validated
inputs into one command by the JAX planner's steps, ``candidates`` -> ``admissible`` ->
``constant_velocity_lookahead`` -> ``values`` / ``scores`` -> ``masked_argmax`` -> the at-goal brake
(``Planner.decide``), each step a method of the same name.

The math lives in the modules that mirror the JAX ones (:mod:`export.kinematics`, :mod:`export.geometry`,
:mod:`export.features`, :mod:`export.danger`, :mod:`export.dwa`, :mod:`export.value_networks`); this module
only sequences them. Differences from the JAX planner concern the inputs' representation and safety:

* workers and obstacles come unpadded (exactly the ``n`` real ones, instead of padded sets with masks, which
  give the same numbers); every tracked worker is a worker, where the site's observation also lists clutter
  entities;
* one time-major rollout of the motion model (:func:`export.kinematics.rollout_arcs`) serves the three DWA
  checks, the robot's own clearance (its ``t = 0`` sample) and the lookahead's next state (its ``t = dt``
  sample);
* a decision values only the admissible candidates and the brake, the only scores the masked argmax reads
  (``score_all`` values every one, as the JAX planner; the others are NaN in :class:`PlanResult`);
* guards the JAX planner does not need: typed input validation, staleness checks, measured states and a
  ``v_pref`` beyond ``PLAUSIBLE_FACTOR`` (1.5) x the artifact's limits refused, a brake whenever a score is not
  finite, and every command clipped to the artifact's static limits (a brake that would need the clip becomes
  the stop ``(0, 0)``: :meth:`Runtime.within_static_limits`);
* it plans in a frame centred on the robot: coordinates come in float64 and enter the float32 math as offsets
  from the robot (:meth:`Runtime.to_state`), so map-frame coordinates of millions of metres plan as near the
  origin (the JAX planner takes world coordinates in float32);
* the lookahead is always ``constant_velocity`` (the rover cannot query a simulator).

Numpy only (the onboard runtime); :func:`export.loading.load_artifact` builds a :class:`Runtime`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from export import value_networks
from export.danger import approach_cost, observed_facing
from export.dwa import (
    AT_GOAL_FRACTION,
    DwaChecks,
    admissible,
    candidate_speeds,
    crowdnav_holonomic_actions,
    crowdnav_rotation_actions,
    kinematically_feasible,
    robot_window,
    rollout,
    window_lattice,
)
from export.errors import InvalidInput
from export.features import Offsets, joint_state, occupancy_map
from export.geometry import Clutter
from export.kinematics import Arcs, apply_action, norm, pairs, wrap_angle
from export.types import ObstaclesInput, Robot, RobotInput, Workers, WorkersInput, as_input, as_numeric, seconds

F32 = np.float32
PLAUSIBLE_FACTOR = 1.5  # measured speeds / omegas and a caller's v_pref beyond this x the artifact's limits are refused
FUTURE_STAMP_TOLERANCE = 0.05  # s: an input stamped later than now + this is refused (clock skew)


def masked_argmax(scores, mask) -> int:
    """Index of the first maximum of ``scores`` among ``mask`` (0, the brake, if the mask is empty)."""
    index = int(np.argmax(np.where(mask, scores, -np.inf)))
    return index if mask[index] else 0


class _LocalObstacles(NamedTuple):
    """Robot-centred float32 obstacle arrays, as :class:`ObstaclesInput` holds them (for ``Clutter.from_input``)."""

    segments: np.ndarray
    boxes: np.ndarray
    circles: np.ndarray


class Lookahead(NamedTuple):
    reward: np.ndarray  # (K,)
    robot: Robot  # (K,) next robot states
    humans: Workers  # next worker states (the same for every candidate)
    offsets: Offsets | None = None  # the next workers relative to the next robot states


@dataclass
class PlanResult:
    """One decision.

    ``command``: ``(v, omega)`` (unicycle), ``(vx, vy)`` world frame (holonomic) or ``(v, rotation)``
    (rotate-then-move); ``index``: the chosen candidate (0 is the brake; -1 for an input safe stop);
    ``value``: ``V(s')`` of the chosen candidate and ``score`` its ``R + gamma^(dt v_pref) V``;
    ``scores`` / ``values`` / ``admissible`` / ``candidates`` per candidate (``scores`` / ``values`` NaN for the
    candidates the DWA mask rejects, unless planned with ``score_all``); ``braking``: the brake
    (or a safe stop) was commanded, ``reason`` says why (empty when driving).
    """

    command: np.ndarray
    index: int
    value: float
    score: float
    scores: np.ndarray
    values: np.ndarray
    admissible: np.ndarray
    admissible_count: int
    braking: bool
    reason: str
    candidates: np.ndarray = field(repr=False, default=None)


@dataclass(frozen=True)
class RuntimeConfig:
    """What the runtime needs from a manifest, as float32 scalars / ints (validated by
    :func:`export.loading.load_artifact`)."""

    network: str
    network_config: dict
    feature_kinematics: str
    kinematics: str
    candidate_set: str
    speed_samples: int
    rotation_samples: int
    lattice_speeds: int
    lattice_omegas: int
    step_samples: int
    horizon_samples: int
    limits: dict
    time_step: np.float32
    robot_radius: np.float32
    robot_v_pref: np.float32
    planner: dict
    reward: dict
    max_workers: int
    max_robot_age: float
    max_workers_age: float
    reverse_speeds: int = 0  # reverse lattice rows (jaxnav.planner.window_lattice)
    moving_goal_lead: float = 0.0  # s: a moving goal is steered for this far ahead (the env's accompany_goal_lead)


class Runtime:
    """A loaded artifact: :meth:`plan` turns (robot, workers, obstacles) into one command."""

    def __init__(
        self, manifest: dict, params: dict[str, np.ndarray], config: RuntimeConfig, path: str = "", forward=None
    ):
        """``forward`` replaces the numpy value network (``(state, self_state) -> values``, as
        :func:`export.value_networks.value_function`), e.g. the onnxruntime backend of :mod:`export.onnx_backend`;
        everything else is unchanged."""
        self.manifest = manifest
        self.params = params
        self.config = config
        self.path = path
        self._forward = (
            value_networks.value_function(config.network, params, config.network_config) if forward is None else forward
        )
        self.backend = getattr(self._forward, "backend", "numpy")
        c = config
        self._discount = np.power(c.planner["gamma"], c.time_step * c.robot_v_pref).astype(F32)  # planner.discount
        if c.candidate_set == "crowdnav":
            self.num_candidates = 1 + c.speed_samples * c.rotation_samples
        else:
            self.num_candidates = 1 + (c.lattice_speeds + c.reverse_speeds) * c.lattice_omegas
        self.checks = DwaChecks.of(c.kinematics, c.limits, c.time_step, c.planner, c.step_samples, c.horizon_samples)
        self._crowdnav_actions: dict[float, np.ndarray] = {}

    # ------------------------------------------------------------------ candidates and DWA (export.dwa)

    def window(self, robot: Robot):
        """The robot's dynamic window (unicycle; ``None`` otherwise), computed once per decision and passed to
        the steps that clip to it (:func:`export.dwa.robot_window`)."""
        return robot_window(self.checks, robot)

    def candidates(self, robot: Robot, window=None):
        """``Planner.candidates``: ``(K, 2)``, row 0 the maximum brake."""
        c = self.config
        if c.candidate_set == "lattice":
            return window_lattice(
                robot, c.limits, c.time_step, c.lattice_speeds, c.lattice_omegas, window, c.reverse_speeds
            )
        actions = self._crowdnav_actions.get(float(robot.v_pref))  # a function of v_pref alone: built once
        if actions is None:
            make = crowdnav_holonomic_actions if c.kinematics == "holonomic" else crowdnav_rotation_actions
            actions = make(robot.v_pref, c.speed_samples, c.rotation_samples)
            actions.flags.writeable = False
            if len(self._crowdnav_actions) > 16:
                self._crowdnav_actions.clear()
            self._crowdnav_actions[float(robot.v_pref)] = actions
        return actions

    def _speeds(self, candidates, robot: Robot, window=None, arcs=None):
        """Linear speed of each candidate as executed (:func:`export.dwa.candidate_speeds`)."""
        return candidate_speeds(self.checks, candidates, robot, window, arcs)

    def arcs(self, robot: Robot, candidates, window=None) -> Arcs:
        """Every candidate's motion at the rollout's sample times (:func:`export.dwa.rollout`)."""
        return rollout(self.checks, robot, candidates, window)

    def kinematically_feasible(self, robot: Robot, candidates, window=None):
        return kinematically_feasible(self.checks, robot, candidates, window)

    def admissible(self, robot: Robot, humans: Workers, clutter: Clutter, candidates, window=None, arcs=None):
        """``Planner.admissible``: kinematic limits, clutter contact, braking distance, constant-velocity workers
        (:func:`export.dwa.admissible`; ``arcs``: :meth:`arcs` of the candidates, if already computed)."""
        return admissible(self.checks, robot, humans, clutter, candidates, window, arcs)

    # ------------------------------------------------------------------ lookahead

    def next_states(self, robot: Robot, candidates, window=None, arcs=None) -> Robot:
        """:func:`export.kinematics.apply_action` of every candidate; read off the rollout's ``t = dt`` sample when
        ``arcs`` is given (the same arithmetic: the step's last sample time is ``dt`` exactly)."""
        c = self.config
        if arcs is None or c.kinematics == "rotate_then_move":
            return apply_action(c.kinematics, robot, candidates, c.limits, c.time_step, window)
        # the fields every candidate shares stay unbroadcast (goal (2,), scalars): they broadcast where used
        k, j = len(candidates), self.checks.rows.next_state
        position = pairs(arcs.x[j], arcs.y[j])
        if c.kinematics == "holonomic":
            return Robot(
                position=position,
                velocity=candidates,
                heading=robot.heading,
                speed=norm(candidates),
                omega=np.zeros(k, F32),
                goal=robot.goal,
                radius=robot.radius,
                v_pref=robot.v_pref,
            )
        return Robot(
            position=position,
            velocity=pairs(arcs.vx[j], arcs.vy[j]),
            heading=wrap_angle(robot.heading + arcs.turn[j]),
            speed=arcs.v,
            omega=arcs.omega,
            goal=robot.goal,
            radius=robot.radius,
            v_pref=robot.v_pref,
        )

    def constant_velocity_lookahead(
        self, robot: Robot, humans: Workers, candidates, goal_velocity=None, window=None, arcs=None
    ) -> Lookahead:
        """``Planner.constant_velocity_lookahead``: humans at ``p + v dt``; CrowdNav's ``compute_reward``; the
        next goal at ``goal + goal_velocity dt`` for a moving goal (``arcs``: as :meth:`next_states`)."""
        c, r = self.config, self.config.reward
        dt = c.time_step
        robot_next = self.next_states(robot, candidates, window, arcs)
        if goal_velocity is not None:
            robot_next = robot_next._replace(goal=robot_next.goal + dt * goal_velocity)
        humans_next = humans._replace(position=humans.position + humans.velocity * dt)
        offsets = Offsets.of(robot_next, humans_next)
        gap = offsets.distance - robot.radius - humans_next.radius[None]
        dmin = value_networks.reduce_last(np.minimum, gap, initial=np.inf)[:, 0]
        collision = dmin < 0
        reaching_goal = norm(robot_next.position - robot.goal) < robot.radius
        discomfort = (dmin - r["discomfort_dist"]) * r["discomfort_penalty_factor"] * dt
        shaping = np.where(dmin < r["discomfort_dist"], discomfort, F32(0.0))
        if r["danger_penalty"] != 0 and len(humans.position):  # (0: the same numbers as subtracting 0 * cost)
            facing = observed_facing(humans.position - robot.position, humans.velocity)
            cost = approach_cost(
                robot.position, robot_next.velocity[:, None, :], humans.position, humans.velocity, facing, gap, r
            )  # (K,)
            shaping = shaping - r["danger_penalty"] * dt * cost
        reward = np.where(collision, r["collision_penalty"], np.where(reaching_goal, r["success_reward"], shaping))
        return Lookahead(reward=reward.astype(F32, copy=False), robot=robot_next, humans=humans_next, offsets=offsets)

    def values(self, robot: Robot, humans: Workers, offsets: Offsets | None = None):
        """``V`` of every next state (``network_input`` then the network's forward; ``offsets``: as
        :func:`export.features.joint_state`)."""
        c = self.config
        state, self_state = joint_state(robot, humans, c.feature_kinematics, offsets)
        if c.network_config.get("with_om", False):
            om = occupancy_map(
                humans,
                int(c.network_config["cell_num"]),
                float(c.network_config["cell_size"]),
                int(c.network_config["om_channels"]),
            )
            om = np.broadcast_to(om, state.shape[:-1] + om.shape[-1:])
            state = np.concatenate([state, om], axis=-1)
        return self._forward(state, self_state)

    def scores(self, look: Lookahead, rows=None):
        """``R + gamma^(dt v_pref) V(s')`` and ``V(s')`` of every candidate, or only of the candidates ``rows``
        (the others NaN: not valued)."""
        if rows is None:
            next_values = self.values(look.robot, look.humans, look.offsets)
        else:
            next_values = np.full(len(look.reward), np.nan, F32)
            next_values[rows] = self.values(
                look.robot.take(rows), look.humans, None if look.offsets is None else look.offsets.take(rows)
            )
        return look.reward + self._discount * next_values, next_values

    # ------------------------------------------------------------------ decisions

    def decide(
        self,
        robot: Robot,
        humans: Workers,
        clutter: Clutter,
        brake_at_goal: bool = True,
        goal_velocity=None,
        score_all: bool = False,
    ) -> PlanResult:
        """``Planner.decide`` (greedy): masked argmax of the lookahead scores, brake at the goal unless
        ``brake_at_goal`` is ``False`` (a moving goal, such as the accompany goal of :mod:`export.tasks`).
        ``goal_velocity``: as :meth:`constant_velocity_lookahead` (``robot.goal`` already led).

        Only the admissible candidates and the brake are valued (the argmax, the at-goal brake and the
        fallback read no other score), so a decision costs less where the DWA mask rejects candidates;
        ``score_all`` values every candidate, as the JAX planner does (diagnostics, parity)."""
        window = self.window(robot)
        candidates = self.candidates(robot, window)
        arcs = self.arcs(robot, candidates, window)
        mask = self.admissible(robot, humans, clutter, candidates, window, arcs)
        count = int(np.count_nonzero(mask))
        rows = None  # every candidate
        if not score_all:
            valued = mask.copy()
            valued[0] = True
            if not valued.all():
                rows = np.flatnonzero(valued)
        scores, values = self.scores(
            self.constant_velocity_lookahead(robot, humans, candidates, goal_velocity, window, arcs), rows
        )
        index = masked_argmax(scores, mask)
        at_goal = bool(norm(robot.position - robot.goal) < AT_GOAL_FRACTION * robot.radius) and bool(brake_at_goal)
        reason = ""
        if at_goal:
            index, reason = 0, "at goal"
        elif count == 0:
            reason = "no admissible candidate: maximum brake (fallback)"
        elif index == 0:
            reason = "the brake is the best admissible candidate"
        elif not np.isfinite(scores[index]):  # runtime-only guard (finite inputs give finite scores)
            index, reason = 0, f"non-finite score {scores[index]} for candidate {index}: maximum brake"
        return PlanResult(
            command=candidates[index].copy(),
            index=index,
            value=float(values[index]),
            score=float(scores[index]),
            scores=scores,
            values=values,
            admissible=mask,
            admissible_count=count,
            braking=index == 0,
            reason=reason,
            candidates=candidates,
        )

    def plan(
        self,
        robot,
        workers=None,
        obstacles=None,
        *,
        now: float | None = None,
        on_error: str = "raise",
        brake_at_goal: bool = True,
        goal_velocity=None,
        score_all: bool = False,
    ) -> PlanResult:
        """One decision from validated inputs (dataclasses from :mod:`export.types` or mappings).

        ``now`` (seconds, same clock as the inputs' ``stamp``) enables the staleness checks
        (``limits.max_robot_age`` / ``max_workers_age`` of the manifest). Malformed, stale,
        implausible (:meth:`check_plausible`) or too-many inputs raise :class:`InvalidInput` naming the field;
        with ``on_error="stop"`` they return a safe stop instead (command ``(0, 0)``, ``index -1``, ``braking``
        and the error as ``reason``): the base controller then decelerates at its own limits. ``brake_at_goal=False`` for a moving goal
        (accompany: the goal moves with the worker, so braking within the robot radius of it would let
        it run away; :meth:`decide`). ``goal_velocity`` (world frame, m/s, shape ``(2,)``): the velocity of a
        moving goal (the accompanied worker's track); the runtime then steers for the goal
        ``moving_goal_lead`` s ahead (``lookahead.moving_goal_lead`` of the manifest, the lead the policy
        was trained with) and predicts it ``dt`` further on in the lookahead, as the JAX planner does
        with the site's ``goal_velocity``. ``score_all``: value the inadmissible candidates too (:meth:`decide`).
        """
        if on_error not in ("raise", "stop"):
            raise InvalidInput(f"on_error must be 'raise' or 'stop', got {on_error!r}")
        try:
            robot_in, workers_in, obstacles_in = self.validate(robot, workers, obstacles, now)
            goal_velocity = _goal_velocity(goal_velocity)
            robot_state, humans, clutter = self.to_state(robot_in, workers_in, obstacles_in)
        except InvalidInput as error:
            if on_error == "raise":
                raise
            return self.safe_stop(f"invalid input: {error}")
        if goal_velocity is not None and self.config.moving_goal_lead:
            robot_state = robot_state._replace(
                goal=(robot_state.goal + F32(self.config.moving_goal_lead) * goal_velocity).astype(F32)
            )
        return self.within_static_limits(
            self.decide(
                robot_state,
                humans,
                clutter,
                brake_at_goal=brake_at_goal,
                goal_velocity=goal_velocity,
                score_all=score_all,
            )
        )

    def speed_limit(self) -> float:
        """The artifact's bound on the command's linear speed: ``max_speed`` (unicycle) or the robot's ``v_pref``
        (holonomic, rotate-then-move: their candidates scale with it)."""
        c = self.config
        return float(c.limits["max_speed"]) if c.kinematics == "unicycle" else float(c.robot_v_pref)

    def within_static_limits(self, result: PlanResult) -> PlanResult:
        """The command inside the artifact's static limits: unicycle ``[min_speed, max_speed] x [-max_omega,
        max_omega]``; holonomic ``|(vx, vy)| <= v_pref``; rotate-then-move ``v`` in ``[0, v_pref]``, rotation
        within ``pi / 4``; non-finite -> stop.

        The dynamic window keeps a measured velocity outside the static limits reachable (from 1.25 m/s with a
        1 m/s limit the window is the speeds reachable within one step, down to 1.0 m/s), which is right for the
        planner's model; the rover is never commanded beyond its limits, and the base controller decelerates at
        its own rate. A brake (``index`` 0) that would need the clip becomes the stop ``(0, 0)``: clipped, the
        window's slowest point would be the limit itself, full speed ahead instead of the maximum brake. A
        caller's ``v_pref`` above the artifact's (holonomic) is clipped likewise. The clip is reported in
        ``reason``.
        """
        c = self.config
        command = result.command.astype(np.float64)
        if not np.all(np.isfinite(command)):
            clipped = np.zeros(2)
        elif c.kinematics == "unicycle":
            lim = c.limits
            clipped = np.array(
                [
                    min(max(command[0], float(lim["min_speed"])), float(lim["max_speed"])),
                    min(max(command[1], -float(lim["max_omega"])), float(lim["max_omega"])),
                ]
            )
        elif c.kinematics == "holonomic":
            speed, cap = math.hypot(*command), self.speed_limit()
            clipped = command * (cap / speed) if speed > cap * (1 + 1e-6) else command
        else:
            quarter = math.pi / 4
            clipped = np.array([min(max(command[0], 0.0), self.speed_limit()), min(max(command[1], -quarter), quarter)])
        if np.array_equal(clipped, command):
            return result
        v, w = command
        if result.index == 0 and np.all(np.isfinite(command)):
            clipped = np.zeros(2)
            note = f"the brake ({v:.3f}, {w:.3f}) clipped to the static limits would drive at them: stop (0, 0)"
        else:
            note = f"command ({v:.3f}, {w:.3f}) clipped to the static limits"
        return dataclasses.replace(
            result,
            command=clipped.astype(F32),
            reason=f"{result.reason}; {note}" if result.reason else note,
        )

    def check_plausible(self, robot: RobotInput) -> None:
        """Refuse a measured state or a ``v_pref`` beyond :data:`PLAUSIBLE_FACTOR` x the artifact's limits
        (:class:`InvalidInput` naming the field): the dynamic window starts at the measured velocity, so an
        implausible one (1e6 m/s) would put every candidate out of the limits or past the obstacles."""
        c, k = self.config, PLAUSIBLE_FACTOR
        slack = 1e-6  # float32 rounding of a value exactly at the bound
        cap = self.speed_limit()
        if robot.v_pref is not None and float(robot.v_pref) > k * cap * (1 + slack):
            raise InvalidInput(
                f"robot.v_pref {float(robot.v_pref):g} exceeds {k:g} x the artifact's speed limit {cap:g} m/s"
            )
        speed = float(np.hypot(*robot.velocity.astype(np.float64)))
        if c.kinematics == "unicycle":
            lim = c.limits
            extra = (k - 1) * float(lim["max_speed"])
            lo, hi = float(lim["min_speed"]) - extra, float(lim["max_speed"]) + extra
            if not lo - slack * abs(lo) <= float(robot.speed) <= hi * (1 + slack):
                raise InvalidInput(
                    f"robot.speed {float(robot.speed):g} m/s is implausible: outside [{lo:g}, {hi:g}] (the "
                    f"artifact's limits [{float(lim['min_speed']):g}, {float(lim['max_speed']):g}] widened by "
                    f"{k - 1:g} x max_speed)"
                )
            top = max(hi, -lo)
            omega_cap = k * float(lim["max_omega"])
            if abs(float(robot.omega)) > omega_cap * (1 + slack):
                raise InvalidInput(
                    f"robot.omega {float(robot.omega):g} rad/s is implausible: beyond +-{omega_cap:g} "
                    f"({k:g} x the artifact's max_omega {float(lim['max_omega']):g})"
                )
        else:
            top = k * cap
        if speed > top * (1 + slack):
            raise InvalidInput(f"robot.velocity |{speed:g}| m/s is implausible: above {top:g} m/s")
        if abs(float(robot.speed)) > top * (1 + slack):
            raise InvalidInput(f"robot.speed {float(robot.speed):g} m/s is implausible: above {top:g} m/s")

    def validate(self, robot, workers=None, obstacles=None, now: float | None = None):
        robot = as_input(RobotInput, robot, "robot")
        workers = as_input(WorkersInput, workers, "workers")
        obstacles = as_input(ObstaclesInput, obstacles, "obstacles")
        c = self.config
        self.check_plausible(robot)
        if workers.count > c.max_workers:
            raise InvalidInput(f"{workers.count} workers given but the artifact supports at most {c.max_workers}")
        if now is not None:
            now = seconds("now", now)
            for what, stamp, limit in (
                ("robot", robot.stamp, c.max_robot_age),
                ("workers", workers.stamp, c.max_workers_age),
            ):
                if stamp is None:
                    continue
                age = now - stamp
                if age > limit:
                    raise InvalidInput(f"stale {what} input: {age:.3f} s old (limit {limit:g} s)")
                if age < -FUTURE_STAMP_TOLERANCE:
                    raise InvalidInput(f"{what} stamp is {-age:.3f} s in the future")
        return robot, workers, obstacles

    def to_state(self, robot: RobotInput, workers: WorkersInput, obstacles: ObstaclesInput):
        """The planner's float32 states in a frame centred on the robot: every coordinate minus the robot's
        position, subtracted in float64 and only then rounded to float32. Planning is translation invariant
        (positions enter as offsets; velocities and commands are unchanged), and float32 world coordinates of
        5e6 m (a map frame) would be rounded to 0.5 m. Raises :class:`InvalidInput` for a segment whose ends
        coincide once rounded."""
        c = self.config
        origin = robot.position

        def local(points, label):  # (..., 2) float64 world -> float32 robot-centred
            with np.errstate(over="ignore"):
                out = (points - origin).astype(F32)
            if not np.all(np.isfinite(out)):
                raise InvalidInput(f"{label} lies beyond float32's range of the robot")
            return out

        state = Robot(
            position=np.zeros(2, F32),
            velocity=robot.velocity,
            heading=robot.heading,
            speed=robot.speed,
            omega=robot.omega,
            goal=local(robot.goal, "robot.goal"),
            radius=c.robot_radius if robot.radius is None else robot.radius,
            v_pref=c.robot_v_pref if robot.v_pref is None else robot.v_pref,
        )
        seg, box, circ = obstacles.segments, obstacles.boxes, obstacles.circles
        segments = np.concatenate(
            [local(seg[:, 0:2], "obstacles.segments"), local(seg[:, 2:4], "obstacles.segments")], 1
        )
        degenerate = np.flatnonzero(np.all(segments[:, 0:2] == segments[:, 2:4], axis=1))
        if len(degenerate):
            raise InvalidInput(f"obstacles.segments {degenerate.tolist()} have zero length (in float32)")
        clutter = Clutter.from_input(
            _LocalObstacles(
                segments=segments,
                boxes=np.concatenate([local(box[:, 0:2], "obstacles.boxes"), box[:, 2:].astype(F32)], axis=1),
                circles=np.concatenate([local(circ[:, 0:2], "obstacles.circles"), circ[:, 2:].astype(F32)], axis=1),
            )
        )
        humans = Workers(local(workers.positions, "workers.positions"), workers.velocities, workers.radii)
        return state, humans, clutter

    def safe_stop(self, reason: str) -> PlanResult:
        k = self.num_candidates
        return PlanResult(
            command=np.zeros(2, F32),
            index=-1,
            value=float("nan"),
            score=float("nan"),
            scores=np.full(k, np.nan, F32),
            values=np.full(k, np.nan, F32),
            admissible=np.zeros(k, bool),
            admissible_count=0,
            braking=True,
            reason=reason,
            candidates=None,
        )


def _goal_velocity(value):
    """``plan``'s ``goal_velocity``: ``None`` or a finite ``(2,)`` float32 array (else :class:`InvalidInput`)."""
    if value is None:
        return None
    velocity = as_numeric("goal_velocity", value)
    if velocity.shape != (2,):
        raise InvalidInput(f"goal_velocity must have shape (2,), got {velocity.shape}")
    if not np.all(np.abs(velocity) <= np.finfo(F32).max):
        raise InvalidInput(f"goal_velocity must be finite (within float32), got {velocity.tolist()}")
    return velocity.astype(F32)
