"""Numpy twin of ``jaxnav/kinematics.py``: the dynamic window, unicycle arcs (chord with ``sinc``), one step of
every motion model, and the time-major rollout the DWA checks and the lookahead share. Float32, the JAX
arithmetic elementwise; numpy only (the onboard runtime).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from export.types import Robot

F32 = np.float32
PI = F32(np.pi)
TWO_PI = F32(2 * np.pi)
MODELS = ("holonomic", "rotate_then_move", "unicycle")  # jaxnav.kinematics.MODELS


def clip(x, lo, hi):
    """``jnp.clip``: ``minimum(maximum(x, lo), hi)``."""
    return np.minimum(np.maximum(x, lo), hi)


def norm(xy):
    """Euclidean norm over the last axis (``kinematics._norm`` / ``geometry._norm``: 0 at 0).

    ``x0 * x0 + x1 * x1`` is exactly what a sum over an axis of length 2 computes, without the
    slow small-axis reduction.
    """
    x, y = xy[..., 0], xy[..., 1]
    return np.sqrt(x * x + y * y)


def pairs(x, y):
    """``np.stack([x, y], axis=-1)`` of two ``(K,)`` arrays, without ``stack``'s overhead."""
    out = np.empty(x.shape + (2,), F32)
    out[:, 0], out[:, 1] = x, y
    return out


def dot(u, v):
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]


def wrap_angle(angle):
    wrapped = PI - np.mod(PI - angle, TWO_PI)
    return np.where(wrapped <= -PI, wrapped + TWO_PI, wrapped)


def sinc(x):
    """``jnp.sinc`` (normalised): ``sin(pi x) / (pi x)``, 1 at 0."""
    y = PI * x
    zero = y == 0
    safe = np.where(zero, F32(1.0), y)
    return np.where(zero, F32(1.0), np.sin(safe) / safe)


def _reachable_speeds(speed, limits: dict, dt):
    magnitude = np.abs(speed)
    away = magnitude + limits["max_accel"] * dt
    brake_span = limits["max_brake"] * dt
    towards = np.where(
        magnitude >= brake_span,
        magnitude - brake_span,
        -limits["max_accel"] * (dt - magnitude / limits["max_brake"]),
    )
    forward = speed >= 0
    return np.where(forward, towards, -away), np.where(forward, away, -towards)


def dynamic_window(speed, omega, limits: dict, dt):
    reach_v_lo, reach_v_hi = _reachable_speeds(speed, limits, dt)
    turn = limits["max_alpha"] * dt
    reach_w_lo, reach_w_hi = omega - turn, omega + turn
    v_lo = clip(limits["min_speed"], reach_v_lo, reach_v_hi)
    v_hi = clip(limits["max_speed"], reach_v_lo, reach_v_hi)
    w_lo = clip(-limits["max_omega"], reach_w_lo, reach_w_hi)
    w_hi = clip(limits["max_omega"], reach_w_lo, reach_w_hi)
    return F32(v_lo), F32(v_hi), F32(w_lo), F32(w_hi)


def dynamic_window_scalar(speed: F32, omega: F32, limits: dict, dt: F32):
    """:func:`dynamic_window` of one (finite, float32 scalar) velocity: the same float32 operations
    on numpy scalars, without the array machinery (a decision computes one window)."""
    magnitude = abs(speed)
    away = magnitude + limits["max_accel"] * dt
    brake_span = limits["max_brake"] * dt
    if magnitude >= brake_span:
        towards = magnitude - brake_span
    else:
        towards = -limits["max_accel"] * (dt - magnitude / limits["max_brake"])
    reach_v_lo, reach_v_hi = (towards, away) if speed >= 0 else (-away, -towards)
    turn = limits["max_alpha"] * dt
    reach_w_lo, reach_w_hi = omega - turn, omega + turn
    clamp = lambda x, lo, hi: min(max(x, lo), hi)  # noqa: E731 - jnp.clip on finite scalars
    return (
        F32(clamp(limits["min_speed"], reach_v_lo, reach_v_hi)),
        F32(clamp(limits["max_speed"], reach_v_lo, reach_v_hi)),
        F32(clamp(-limits["max_omega"], reach_w_lo, reach_w_hi)),
        F32(clamp(limits["max_omega"], reach_w_lo, reach_w_hi)),
    )


def clip_to_window(speed, omega, command_v, command_omega, limits: dict, dt, window=None):
    """``kinematics.clip_to_window``; ``window``: :func:`dynamic_window` of ``(speed, omega)`` if already known."""
    v_lo, v_hi, w_lo, w_hi = dynamic_window(speed, omega, limits, dt) if window is None else window
    return clip(command_v, v_lo, v_hi), clip(command_omega, w_lo, w_hi)


def _chord(heading, v, omega, dt):
    half_turn = F32(0.5) * omega * dt
    mean_speed = v * sinc(half_turn / PI)
    mid_heading = heading + half_turn
    return mean_speed[..., None] * np.stack([np.cos(mid_heading), np.sin(mid_heading)], axis=-1), 2 * half_turn


def apply_action(model: str, robot: Robot, actions, limits: dict, dt, window=None) -> Robot:
    """``kinematics.apply_action`` for every candidate ``actions (K, 2)``: next states with a leading ``K`` axis
    (``window``: the robot's :func:`dynamic_window`, if already known)."""
    k = actions.shape[0]
    rep = lambda a: np.broadcast_to(a, (k,) + np.shape(a))  # noqa: E731
    if model == "holonomic":
        return Robot(
            position=robot.position + actions * dt,
            velocity=actions,
            heading=rep(robot.heading),
            speed=norm(actions),
            omega=np.zeros(k, F32),
            goal=rep(robot.goal),
            radius=rep(robot.radius),
            v_pref=rep(robot.v_pref),
        )
    if model == "rotate_then_move":
        v, rotation = actions[:, 0], actions[:, 1]
        heading = np.mod(robot.heading + rotation, TWO_PI)
        velocity = v[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        return Robot(
            position=robot.position + velocity * dt,
            velocity=velocity,
            heading=heading,
            speed=v,
            omega=(rotation / dt).astype(F32),
            goal=rep(robot.goal),
            radius=rep(robot.radius),
            v_pref=rep(robot.v_pref),
        )
    v, omega = clip_to_window(robot.speed, robot.omega, actions[:, 0], actions[:, 1], limits, dt, window)
    mean_velocity, dheading = _chord(robot.heading, v, omega, dt)
    return Robot(
        position=robot.position + mean_velocity * dt,
        velocity=mean_velocity,
        heading=wrap_angle(robot.heading + dheading),
        speed=v,
        omega=omega,
        goal=rep(robot.goal),
        radius=rep(robot.radius),
        v_pref=rep(robot.v_pref),
    )


class Arcs(NamedTuple):
    """The candidates' motion at sample times ``t (T,)``, time-major (``(T, K)``: the long candidate axis
    innermost, so numpy's loops run over it): positions ``x, y`` (``kinematics.action_positions``,
    transposed and in split coordinates) and, for the unicycle, the chord's mean velocity ``vx, vy`` and
    heading change ``turn`` (what ``apply_action`` returns at ``t = dt``; ``None`` for the other models)."""

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray | None = None
    vy: np.ndarray | None = None
    turn: np.ndarray | None = None
    v: np.ndarray | None = None  # (K,) the commands clipped to the window (unicycle)
    omega: np.ndarray | None = None


def rollout_arcs(model: str, robot: Robot, actions, limits: dict, dt, times, window=None) -> Arcs:
    """``kinematics.action_positions`` of every candidate at ``times (T,)``, elementwise the same arithmetic
    (and the unicycle's chord, from which :func:`apply_action`'s next state at ``t = dt`` is read instead of
    being recomputed)."""
    px, py = robot.position[0], robot.position[1]
    t = times[:, None]
    if model == "holonomic":
        return Arcs(px + t * actions[:, 0], py + t * actions[:, 1])
    if model == "rotate_then_move":
        heading = robot.heading + actions[:, 1]
        reach = t * actions[:, 0]  # (T, K)
        return Arcs(px + reach * np.cos(heading), py + reach * np.sin(heading))
    v, omega = clip_to_window(robot.speed, robot.omega, actions[:, 0], actions[:, 1], limits, dt, window)
    half_turn = (F32(0.5) * omega) * t  # _chord(heading, v, omega, times), (T, K)
    mean_speed = v * sinc(half_turn / PI)
    mid_heading = robot.heading + half_turn
    vx, vy = mean_speed * np.cos(mid_heading), mean_speed * np.sin(mid_heading)
    return Arcs(px + vx * t, py + vy * t, vx, vy, 2 * half_turn, v, omega)
