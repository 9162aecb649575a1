"""Robot motion models: CrowdNav's holonomic and rotate-then-move steps, and a limited unicycle.

The unicycle model is what the rover (a Clearpath Husky, skid-steer treated as differential drive)
actually does: it tracks a commanded ``(v, omega)`` subject to speed, turn-rate and acceleration
limits (the dynamic window of Fox et al., 1997) and moves along the exact constant-twist arc.

Conventions: ``speed`` is the signed linear velocity along the heading, ``omega`` the yaw rate
(counter-clockwise positive), headings are radians from +x. All functions are pure, jittable and
broadcast / vmap over leading batch dimensions of their array arguments.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav import geometry
from jaxnav.types import Array, RobotState


def wrap_angle(angle: Array) -> Array:
    """Wrap angles to ``(-pi, pi]``."""
    wrapped = jnp.pi - jnp.mod(jnp.pi - angle, 2 * jnp.pi)
    # mod rounds tiny negative arguments up to exactly 2*pi (possible with float64 input): -pi.
    return jnp.where(wrapped <= -jnp.pi, wrapped + 2 * jnp.pi, wrapped)


# --------------------------------------------------------------------------------------------
# CrowdNav motion models
# --------------------------------------------------------------------------------------------


def holonomic_step(robot: RobotState, velocity_xy: Array, dt) -> RobotState:
    """CrowdNav ``ActionXY``: the robot takes ``velocity_xy`` instantly and moves ``v * dt``.

    The heading is left unchanged (as in CrowdNav), ``speed = |v|`` and ``omega = 0``.
    """
    velocity_xy = jnp.asarray(velocity_xy, jnp.float32)
    return robot.replace(
        position=robot.position + velocity_xy * dt,
        velocity=velocity_xy,
        speed=geometry.safe_norm2(velocity_xy),
        omega=jnp.zeros_like(robot.omega),
    )


def rotate_then_move_step(robot: RobotState, v, rotation, dt) -> RobotState:
    """CrowdNav unicycle ``ActionRot(v, r)``: turn by ``rotation`` instantly, then drive straight.

    Heading becomes ``(heading + rotation) mod 2*pi`` (CrowdNav's range ``[0, 2*pi)``) and the
    robot moves ``v * dt`` along the new heading. Kept only for compatibility with CrowdNav
    policies and baselines: instantaneous rotation is not a physical model of a Husky, use
    :func:`unicycle_step` for that. ``omega`` is set to the mean turn rate ``rotation / dt`` so that,
    as in the other models, the heading change over a step is ``omega * dt``.
    """
    v = jnp.asarray(v, jnp.float32)
    heading = jnp.mod(robot.heading + rotation, 2 * jnp.pi)
    velocity = v * jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
    return robot.replace(
        position=robot.position + velocity * dt,
        velocity=velocity,
        heading=heading,
        speed=v,
        omega=jnp.asarray(rotation / dt, jnp.float32),
    )


# --------------------------------------------------------------------------------------------
# Limited unicycle (differential drive) with a dynamic window
# --------------------------------------------------------------------------------------------


@struct.dataclass
class UnicycleLimits:
    """Velocity and acceleration limits of a differential-drive robot (all traced, sweepable).

    ``min_speed <= 0`` allows reversing down to ``min_speed``. ``max_brake`` is the deceleration
    available when reducing ``|v|`` towards zero, ``max_accel`` when increasing it.
    """

    max_speed: Array  # m/s
    max_omega: Array  # rad/s, symmetric
    max_accel: Array  # m/s^2
    max_brake: Array  # m/s^2
    max_alpha: Array  # rad/s^2, symmetric
    min_speed: Array = 0.0  # m/s


HUSKY_REVERSE_SPEED = 0.3
"""m/s: the Husky's reverse limit here (:func:`husky_limits`)."""


def husky_limits(**overrides) -> UnicycleLimits:
    """Conservative Clearpath Husky limits: 1 m/s forward, 0.3 m/s reverse, 1 rad/s, 1 m/s^2, 1 rad/s^2.

    The Husky's controller drives either way at up to 1 m/s (``husky_control`` ``linear.x`` +-1.0); reverse is
    capped at 0.3 m/s because the cameras look forward: backing up is blind to workers, and at 0.3 m/s the robot
    stops within 4.5 cm. Planners only reverse where their candidate set has reverse rows
    (:func:`jaxnav.planner.window_lattice`); without them, these limits drive as forward-only ones."""
    values = dict(
        max_speed=1.0, min_speed=-HUSKY_REVERSE_SPEED, max_omega=1.0, max_accel=1.0, max_brake=1.0, max_alpha=1.0
    )
    unknown = set(overrides) - set(values)
    if unknown:
        raise TypeError(f"unknown limit(s): {sorted(unknown)}")
    values.update(overrides)
    limits = UnicycleLimits(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})
    validate_limits(limits)
    return limits


def validate_limits(limits: UnicycleLimits) -> None:
    """Host-side check (not jittable): raise ``ValueError`` for inconsistent limits.

    All limits must be finite, all maxima strictly positive and ``min_speed <= max_speed``.
    Works for batched limits (checks every element).
    """
    fields = {
        name: np.asarray(getattr(limits, name), np.float64)
        for name in ("max_speed", "min_speed", "max_omega", "max_accel", "max_brake", "max_alpha")
    }
    for name, value in fields.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name} must be finite, got {value}")
        if name != "min_speed" and np.any(value <= 0):
            raise ValueError(f"{name} must be positive, got {value}")
    if np.any(fields["min_speed"] > fields["max_speed"]):
        raise ValueError(f"min_speed {fields['min_speed']} exceeds max_speed {fields['max_speed']}")


def _reachable_speeds(speed: Array, limits: UnicycleLimits, dt) -> tuple[Array, Array]:
    """Exact interval of linear velocities reachable within ``dt`` (``V_d`` of DWA, linear part).

    Moving away from zero costs ``max_accel``, moving towards zero ``max_brake``; a command that
    crosses zero brakes to a stop first and then accelerates the other way.
    """
    magnitude = jnp.abs(speed)
    away = magnitude + limits.max_accel * dt
    brake_span = limits.max_brake * dt
    towards = jnp.where(
        magnitude >= brake_span,
        magnitude - brake_span,
        -limits.max_accel * (dt - magnitude / limits.max_brake),
    )
    forward = speed >= 0
    return jnp.where(forward, towards, -away), jnp.where(forward, away, -towards)


def dynamic_window(speed, omega, limits: UnicycleLimits, dt) -> tuple[Array, Array, Array, Array]:
    """Velocities ``[v_lo, v_hi] x [w_lo, w_hi]`` admissible for the next ``dt`` (DWA ``V_s ∩ V_d``).

    The static limits are clipped into the reachable box, so the window is never empty: if the
    current velocity lies outside the static limits (e.g. after a limit change) and they cannot be
    reached within ``dt``, the window collapses to the reachable point closest to them.
    """
    reach_v_lo, reach_v_hi = _reachable_speeds(speed, limits, dt)
    turn = limits.max_alpha * dt
    reach_w_lo, reach_w_hi = omega - turn, omega + turn
    v_lo = jnp.clip(limits.min_speed, reach_v_lo, reach_v_hi)
    v_hi = jnp.clip(limits.max_speed, reach_v_lo, reach_v_hi)
    w_lo = jnp.clip(-limits.max_omega, reach_w_lo, reach_w_hi)
    w_hi = jnp.clip(limits.max_omega, reach_w_lo, reach_w_hi)
    return v_lo, v_hi, w_lo, w_hi


def clip_to_window(speed, omega, command_v, command_omega, limits: UnicycleLimits, dt) -> tuple[Array, Array]:
    """Closest admissible ``(v, omega)`` to the command (per component; the window is a box)."""
    v_lo, v_hi, w_lo, w_hi = dynamic_window(speed, omega, limits, dt)
    return jnp.clip(command_v, v_lo, v_hi), jnp.clip(command_omega, w_lo, w_hi)


def _chord(heading, v, omega, dt) -> tuple[Array, Array]:
    """Mean velocity (chord / dt, shape (..., 2)) and heading change of a constant-twist arc."""
    half_turn = 0.5 * omega * dt
    # sin(x)/x with x = half_turn; jnp.sinc is normalised (sin(pi x)/(pi x)) and exact at 0.
    mean_speed = v * jnp.sinc(half_turn / jnp.pi)
    mid_heading = heading + half_turn
    return mean_speed[..., None] * jnp.stack([jnp.cos(mid_heading), jnp.sin(mid_heading)], axis=-1), 2 * half_turn


def arc_displacement(heading, v, omega, dt) -> tuple[Array, Array]:
    """Exact displacement ``(..., 2)`` and heading change of driving ``(v, omega)`` for ``dt``.

    Uses ``chord = v dt sinc(omega dt / 2)`` along ``heading + omega dt / 2``, which is exact for
    the circular arc and smooth (value and gradients) through ``omega = 0``.
    """
    heading, v, omega, dt = jnp.broadcast_arrays(*(jnp.asarray(x, jnp.float32) for x in (heading, v, omega, dt)))
    mean_velocity, dheading = _chord(heading, v, omega, dt)
    return mean_velocity * dt[..., None], dheading


def unicycle_step(robot: RobotState, command: Array, limits: UnicycleLimits, dt) -> RobotState:
    """Advance a limited unicycle by ``dt`` under ``command = (v, omega)``.

    The command is clipped to the dynamic window, then held constant over the step (exact arc).
    ``speed``/``omega`` store the applied twist; ``velocity`` stores the chord velocity
    ``displacement / dt`` (not the tangent ``v (cos, sin)(heading)``) so that constant-velocity
    extrapolation of the observable state, as CrowdNav-style policies and collision checks do,
    reproduces the step exactly. Heading is wrapped to ``(-pi, pi]``.
    """
    command = jnp.asarray(command, jnp.float32)
    v, omega = clip_to_window(robot.speed, robot.omega, command[..., 0], command[..., 1], limits, dt)
    mean_velocity, dheading = _chord(robot.heading, v, omega, dt)
    return robot.replace(
        position=robot.position + mean_velocity * dt,
        velocity=mean_velocity,
        heading=wrap_angle(robot.heading + dheading),
        speed=v,
        omega=omega,
    )


def arc_poses(position, heading, v, omega, times) -> tuple[Array, Array]:
    """Poses after driving a constant ``(v, omega)`` from ``(position, heading)`` for each time.

    ``times`` has shape ``(T,)``; returns positions ``(T, 2)`` and headings ``(T,)`` wrapped to
    ``(-pi, pi]``. Vmap over candidate commands to roll out a DWA velocity grid.
    """
    position = jnp.asarray(position, jnp.float32)
    dxy, dheading = arc_displacement(heading, v, omega, times)
    return position + dxy, wrap_angle(heading + dheading)


# --------------------------------------------------------------------------------------------
# One entry point per robot model, shared by the environments and the planner
# --------------------------------------------------------------------------------------------

MODELS = ("holonomic", "rotate_then_move", "unicycle")


def apply_action(model: str, robot: RobotState, action: Array, limits: UnicycleLimits, dt) -> RobotState:
    """Advance ``robot`` by one step of ``action`` under the named (static) motion model.

    ``holonomic``: ``action = (vx, vy)``; ``rotate_then_move``: CrowdNav ``(v, rotation)``;
    ``unicycle``: ``(v, omega)`` clipped to the dynamic window, exact arc.
    """
    action = jnp.asarray(action, jnp.float32)
    if model == "holonomic":
        return holonomic_step(robot, action, dt)
    if model == "rotate_then_move":
        return rotate_then_move_step(robot, action[..., 0], action[..., 1], dt)
    if model == "unicycle":
        return unicycle_step(robot, action, limits, dt)
    raise ValueError(f"unknown motion model {model!r}; choose one of {MODELS}")


def action_positions(model: str, robot: RobotState, action: Array, limits: UnicycleLimits, dt, times: Array) -> Array:
    """Positions ``(T, 2)`` reached after holding ``action`` for each of ``times`` (DWA's rollout).

    ``dt`` is the control step: a unicycle command is clipped to the dynamic window of ``dt`` (as
    :func:`unicycle_step` does) and that twist is held for every time.
    """
    action = jnp.asarray(action, jnp.float32)
    times = jnp.asarray(times, jnp.float32)
    if model == "holonomic":
        return robot.position + times[:, None] * action
    if model == "rotate_then_move":
        heading = robot.heading + action[1]
        direction = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
        return robot.position + (times * action[0])[:, None] * direction
    if model == "unicycle":
        v, omega = clip_to_window(robot.speed, robot.omega, action[0], action[1], limits, dt)
        positions, _ = arc_poses(robot.position, robot.heading, v, omega, times)
        return positions
    raise ValueError(f"unknown motion model {model!r}; choose one of {MODELS}")
