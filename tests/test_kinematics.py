"""Tests for jaxnav.kinematics: CrowdNav steps, dynamic window, exact arcs, limited unicycle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxnav import kinematics as kin
from jaxnav.types import make_robot

f32 = np.float32
PROPERTY = settings(max_examples=50, deadline=None)

# One compiled function per entry point, shared by every test (all inputs are float32 arrays).
holonomic = jax.jit(kin.holonomic_step)
rotate = jax.jit(kin.rotate_then_move_step)
window = jax.jit(kin.dynamic_window)
clip = jax.jit(kin.clip_to_window)
arc = jax.jit(kin.arc_displacement)
step = jax.jit(kin.unicycle_step)
poses = jax.jit(kin.arc_poses)
wrap = jax.jit(kin.wrap_angle)

ROLLOUT_STEPS = 200


@jax.jit
def rollout(robot, commands, limits, dt):
    def body(state, command):
        state = kin.unicycle_step(state, command, limits, dt)
        return state, state

    return jax.lax.scan(body, robot, commands)[1]


def limits_of(max_speed=1.0, min_speed=0.0, max_omega=1.0, max_accel=1.0, max_brake=1.0, max_alpha=1.0):
    return kin.UnicycleLimits(
        max_speed=f32(max_speed),
        min_speed=f32(min_speed),
        max_omega=f32(max_omega),
        max_accel=f32(max_accel),
        max_brake=f32(max_brake),
        max_alpha=f32(max_alpha),
    )


def time_needed(v0, v1, accel, brake):
    """Independent reference: minimum time to change linear velocity from v0 to v1."""
    if v0 * v1 >= 0:
        return (abs(v1) - abs(v0)) / accel if abs(v1) >= abs(v0) else (abs(v0) - abs(v1)) / brake
    return abs(v0) / brake + abs(v1) / accel


@st.composite
def limit_sets(draw):
    max_speed = draw(st.floats(0.1, 2.0))
    return limits_of(
        max_speed=max_speed,
        min_speed=draw(st.floats(-2.0, max_speed)),
        max_omega=draw(st.floats(0.1, 3.0)),
        max_accel=draw(st.floats(0.1, 3.0)),
        max_brake=draw(st.floats(0.1, 3.0)),
        max_alpha=draw(st.floats(0.1, 3.0)),
    )


# ---------------------------------------------------------------------------- CrowdNav models


def test_holonomic_step_matches_crowdnav():
    robot = make_robot((1.0, 2.0), (5.0, 5.0), heading=0.3, omega=0.7)
    out = holonomic(robot, np.array([0.5, -1.0], f32), f32(0.25))
    np.testing.assert_allclose(out.position, [1.125, 1.75], atol=1e-6)
    np.testing.assert_allclose(out.velocity, [0.5, -1.0])
    np.testing.assert_allclose(out.heading, 0.3)
    np.testing.assert_allclose(out.speed, np.sqrt(1.25), rtol=1e-6)
    assert out.omega == 0.0
    np.testing.assert_allclose(out.goal, robot.goal)


def test_rotate_then_move_matches_crowdnav():
    robot = make_robot((1.0, 2.0), (5.0, 5.0), heading=1.5 * np.pi)
    out = rotate(robot, f32(0.5), f32(np.pi), f32(0.25))
    np.testing.assert_allclose(out.heading, 0.5 * np.pi, atol=1e-6)  # (3pi/2 + pi) mod 2pi
    np.testing.assert_allclose(out.velocity, [0.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(out.position, [1.0, 2.125], atol=1e-6)
    np.testing.assert_allclose(out.speed, 0.5)
    np.testing.assert_allclose(out.omega, np.pi / 0.25, rtol=1e-6)

    out = rotate(make_robot((0.0, 0.0), (1.0, 1.0), heading=0.1), f32(1.0), f32(-0.3), f32(0.1))
    np.testing.assert_allclose(out.heading, 2 * np.pi - 0.2, atol=1e-5)  # CrowdNav range [0, 2pi)
    np.testing.assert_allclose(out.position, 0.1 * np.array([np.cos(-0.2), np.sin(-0.2)]), atol=1e-6)


# ---------------------------------------------------------------------------- arcs


def test_arc_quarter_circle_closed_form():
    dxy, dheading = arc(f32(0.0), f32(1.0), f32(np.pi / 2), f32(1.0))
    np.testing.assert_allclose(dxy, [2 / np.pi, 2 / np.pi], atol=1e-6)  # radius v / omega
    np.testing.assert_allclose(dheading, np.pi / 2, atol=1e-6)
    # Same arc starting at heading pi/2, driven clockwise: ends at (R, R) relative to start.
    dxy, dheading = arc(f32(np.pi / 2), f32(1.0), f32(-np.pi / 2), f32(1.0))
    np.testing.assert_allclose(dxy, [2 / np.pi, 2 / np.pi], atol=1e-6)
    np.testing.assert_allclose(dheading, -np.pi / 2, atol=1e-6)


def euler_reference(heading, v, omega, dt, substeps=20000):
    """Fine-grained midpoint integration of x' = v cos(theta), y' = v sin(theta), theta' = omega."""
    h = dt / substeps
    mid = heading + omega * h * (np.arange(substeps) + 0.5)
    return np.array([np.sum(v * np.cos(mid) * h), np.sum(v * np.sin(mid) * h)])


@PROPERTY
@given(
    heading=st.floats(-np.pi, np.pi),
    v=st.floats(-2.0, 2.0),
    omega=st.floats(-3.0, 3.0),
    dt=st.floats(0.01, 2.0),
)
def test_arc_matches_fine_euler_integration(heading, v, omega, dt):
    dxy, dheading = arc(f32(heading), f32(v), f32(omega), f32(dt))
    reference = euler_reference(float(f32(heading)), float(f32(v)), float(f32(omega)), float(f32(dt)))
    np.testing.assert_allclose(dxy, reference, atol=2e-5 * (1 + abs(v) * dt))
    np.testing.assert_allclose(dheading, f32(omega) * f32(dt), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("omega", [0.0, 1e-8, -1e-6, 1e-4])
def test_arc_small_omega_is_straight_line(omega):
    heading, v, dt = 0.7, 1.3, 0.5
    dxy, _ = arc(f32(heading), f32(v), f32(omega), f32(dt))
    straight = v * dt * np.array([np.cos(heading), np.sin(heading)])
    np.testing.assert_allclose(dxy, straight, atol=1e-6 + abs(omega) * v * dt * dt)


def test_arc_gradient_at_zero_omega_is_finite_and_exact():
    heading, v, dt = 0.7, 1.3, 0.5
    jac = jax.jacfwd(lambda w: kin.arc_displacement(heading, v, w, dt)[0])(f32(0.0))
    # d/d omega of v dt (cos, sin)(heading + omega dt / 2) sinc(...) at omega = 0.
    expected = v * dt * dt / 2 * np.array([-np.sin(heading), np.cos(heading)])
    np.testing.assert_allclose(jac, expected, rtol=1e-5)


def test_arc_poses_matches_repeated_unicycle_steps():
    v, omega, dt = 0.8, 0.6, 0.1
    robot = make_robot((1.0, -2.0), (0.0, 0.0), heading=3.0, speed=v, omega=omega)
    positions, headings = poses(robot.position, robot.heading, f32(v), f32(omega), (np.arange(1, 11) * dt).astype(f32))
    commands = np.tile(np.array([v, omega], f32), (ROLLOUT_STEPS, 1))
    traj = rollout(robot, commands, kin.husky_limits(), f32(dt))  # already at the command: no clipping
    np.testing.assert_allclose(traj.position[:10], positions, atol=1e-5)
    np.testing.assert_allclose(np.cos(traj.heading[:10] - headings), 1.0, atol=1e-6)
    assert np.all(headings > -np.pi) and np.all(headings <= np.pi)  # 3.0 + 0.6 t passes pi
    start, start_heading = poses(robot.position, robot.heading, f32(v), f32(omega), np.zeros(10, f32))
    np.testing.assert_allclose(start, np.broadcast_to(robot.position, (10, 2)))
    np.testing.assert_allclose(start_heading, 3.0, rtol=1e-6)


def test_wrap_angle_range():
    angles = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, -1e-8, 0.5, 7.0, -7.0], f32)
    out = np.asarray(wrap(angles))
    assert np.all(out > -np.pi) and np.all(out <= np.pi)
    np.testing.assert_allclose(np.cos(out), np.cos(angles), atol=1e-5)
    np.testing.assert_allclose(np.sin(out), np.sin(angles), atol=1e-5)
    np.testing.assert_allclose(out[:2], np.pi, atol=1e-6)


# ---------------------------------------------------------------------------- limits / window


def test_husky_limits_and_validation():
    limits = kin.husky_limits()
    for name in ("max_speed", "max_omega", "max_accel", "max_brake", "max_alpha"):
        assert getattr(limits, name) == 1.0 and getattr(limits, name).dtype == jnp.float32
    assert limits.min_speed == np.float32(-kin.HUSKY_REVERSE_SPEED)  # 0.3 m/s reverse
    assert kin.husky_limits(min_speed=0.0).min_speed == 0.0
    with pytest.raises(TypeError):
        kin.husky_limits(top_speed=2.0)
    for bad in (
        dict(max_speed=0.0),
        dict(max_brake=-1.0),
        dict(max_alpha=np.nan),
        dict(max_omega=np.inf),
        dict(min_speed=1.5),
        dict(min_speed=-np.inf),
    ):
        with pytest.raises(ValueError):
            kin.husky_limits(**bad)


def test_window_hand_computed():
    dt = f32(0.1)
    v_lo, v_hi, w_lo, w_hi = window(f32(0.5), f32(0.0), kin.husky_limits(), dt)
    np.testing.assert_allclose([v_lo, v_hi, w_lo, w_hi], [0.4, 0.6, -0.1, 0.1], atol=1e-6)
    # Braking through zero: 0.05 s to stop at 1 m/s^2, then 0.05 s reversing at 0.5 m/s^2.
    limits = limits_of(min_speed=-1.0, max_accel=0.5, max_brake=1.0)
    v_lo, v_hi, _, _ = window(f32(0.05), f32(0.0), limits, dt)
    np.testing.assert_allclose([v_lo, v_hi], [-0.025, 0.1], atol=1e-6)
    v_lo, v_hi, _, _ = window(f32(-0.05), f32(0.0), limits, dt)
    np.testing.assert_allclose([v_lo, v_hi], [-0.1, 0.025], atol=1e-6)
    # No reverse allowed: the window stops at zero.
    v_lo, _, _, _ = window(f32(0.05), f32(0.0), kin.husky_limits(min_speed=0.0), dt)
    np.testing.assert_allclose(v_lo, 0.0, atol=1e-7)
    # The Husky's 0.3 m/s reverse: from standstill one step of braking acceleration, then the limit.
    v_lo, _, _, _ = window(f32(0.0), f32(0.0), kin.husky_limits(), dt)
    np.testing.assert_allclose(v_lo, -0.1, atol=1e-6)
    v_lo, _, _, _ = window(f32(-0.25), f32(0.0), kin.husky_limits(), dt)
    np.testing.assert_allclose(v_lo, -0.3, atol=1e-6)


def test_window_outside_static_limits_is_closest_reachable_point():
    dt = f32(0.1)
    limits = kin.husky_limits(min_speed=0.0)  # e.g. max speed was just lowered from 2 m/s
    v_lo, v_hi, w_lo, w_hi = window(f32(2.0), f32(3.0), limits, dt)
    np.testing.assert_allclose([v_lo, v_hi, w_lo, w_hi], [1.9, 1.9, 2.9, 2.9], atol=1e-6)
    v_lo, v_hi, w_lo, w_hi = window(f32(1.05), f32(-1.05), limits, dt)
    np.testing.assert_allclose([v_lo, v_hi, w_lo, w_hi], [0.95, 1.0, -1.0, -0.95], atol=1e-6)
    v_lo, v_hi, _, _ = window(f32(-0.5), f32(0.0), limits, dt)  # reversing while reverse is banned
    np.testing.assert_allclose([v_lo, v_hi], [-0.4, -0.4], atol=1e-6)


def check_interval(lo, hi, current, static_lo, static_hi, time_to, dt):
    """Window [lo, hi] must be the exact intersection of reachable and static sets (or, if that is
    empty, the single reachable point closest to the static set)."""
    tol_t = 1e-4 * dt + 1e-5
    delta = 1e-3
    assert lo <= hi
    assert time_to(current, lo) <= dt + tol_t and time_to(current, hi) <= dt + tol_t
    closest_static = min(max(current, static_lo), static_hi)
    if time_to(current, closest_static) <= dt - tol_t:  # static limits reachable
        assert static_lo - 1e-6 <= lo and hi <= static_hi + 1e-6
        assert hi + delta > static_hi or time_to(current, hi + delta) > dt
        assert lo - delta < static_lo or time_to(current, lo - delta) > dt
    elif time_to(current, closest_static) > dt + tol_t:
        assert abs(hi - lo) < 1e-6
        toward = np.sign(closest_static - current)
        assert time_to(current, lo + toward * delta) > dt


@PROPERTY
@given(limits=limit_sets(), speed=st.floats(-3.0, 3.0), omega=st.floats(-4.0, 4.0), dt=st.floats(0.01, 1.0))
def test_window_respects_accel_and_brake_limits(limits, speed, omega, dt):
    speed, omega, dt = f32(speed), f32(omega), f32(dt)
    v_lo, v_hi, w_lo, w_hi = (float(x) for x in window(speed, omega, limits, dt))
    accel, brake, alpha = float(limits.max_accel), float(limits.max_brake), float(limits.max_alpha)
    check_interval(
        v_lo,
        v_hi,
        float(speed),
        float(limits.min_speed),
        float(limits.max_speed),
        lambda a, b: time_needed(a, b, accel, brake),
        float(dt),
    )
    max_omega = float(limits.max_omega)
    check_interval(w_lo, w_hi, float(omega), -max_omega, max_omega, lambda a, b: abs(b - a) / alpha, float(dt))


@PROPERTY
@given(
    limits=limit_sets(),
    speed=st.floats(-3.0, 3.0),
    omega=st.floats(-4.0, 4.0),
    command=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
    dt=st.floats(0.01, 1.0),
)
def test_clip_is_idempotent_and_inside_window(limits, speed, omega, command, dt):
    args = (f32(speed), f32(omega))
    command = f32(command)
    v, w = clip(*args, command[0], command[1], limits, f32(dt))
    v2, w2 = clip(*args, v, w, limits, f32(dt))
    assert v2 == v and w2 == w
    v_lo, v_hi, w_lo, w_hi = window(*args, limits, f32(dt))
    assert v_lo <= v <= v_hi and w_lo <= w <= w_hi
    if v_lo <= command[0] <= v_hi:
        assert v == command[0]
    if w_lo <= command[1] <= w_hi:
        assert w == command[1]


@PROPERTY
@given(limits=limit_sets(), seed=st.integers(0, 2**31 - 1), dt=st.sampled_from([0.05, 0.1, 0.25]))
def test_unicycle_rollout_never_violates_limits(limits, seed, dt):
    rng = np.random.default_rng(seed)
    commands = rng.uniform(-3.0, 3.0, (ROLLOUT_STEPS, 2)).astype(f32)
    hold = rng.random(ROLLOUT_STEPS) < 0.5  # also hold commands so the robot reaches its limits
    commands[hold] = commands[0]
    robot = make_robot((0.0, 0.0), (1.0, 0.0), heading=float(rng.uniform(-np.pi, np.pi)))
    traj = jax.device_get(rollout(robot, commands, limits, f32(dt)))
    speed = np.concatenate([[0.0], traj.speed])
    omega = np.concatenate([[0.0], traj.omega])
    lim = {
        k: float(getattr(limits, k))
        for k in ("max_speed", "min_speed", "max_omega", "max_accel", "max_brake", "max_alpha")
    }
    eps = 1e-5
    assert np.all(speed <= lim["max_speed"] + eps)
    assert np.all(speed >= min(lim["min_speed"], 0.0) - eps)  # starts at 0 even if min_speed > 0
    assert np.all(np.abs(omega) <= lim["max_omega"] + eps)
    assert np.all(np.abs(np.diff(omega)) <= lim["max_alpha"] * dt * (1 + 1e-4) + eps)
    dv = np.abs(np.diff(speed))
    assert np.all(dv <= max(lim["max_accel"], lim["max_brake"]) * dt * (1 + 1e-4) + eps)
    for v0, v1 in zip(speed[:-1], speed[1:]):
        assert time_needed(v0, v1, lim["max_accel"], lim["max_brake"]) <= dt * (1 + 1e-4) + eps
    # Observable state is consistent: position advances by velocity * dt, |chord velocity| <= |v|.
    positions = np.concatenate([np.asarray(robot.position)[None], traj.position])
    np.testing.assert_allclose(np.diff(positions, axis=0), traj.velocity * dt, atol=1e-5)
    assert np.all(np.linalg.norm(traj.velocity, axis=-1) <= np.abs(traj.speed) + 1e-6)
    assert np.all(traj.heading > -np.pi) and np.all(traj.heading <= np.pi)
    assert np.all(np.isfinite(traj.position))


def test_unicycle_step_vmaps_over_robots_and_limits():
    robots = [make_robot((i, -i), (0.0, 0.0), heading=0.5 * i, speed=0.2 * i, omega=0.1 * i) for i in range(3)]
    limits = [kin.husky_limits(max_speed=0.5 + i, max_accel=1.0 + i) for i in range(3)]
    commands = np.array([[2.0, -2.0], [0.3, 0.1], [-1.0, 1.0]], f32)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batched = jax.vmap(kin.unicycle_step, in_axes=(0, 0, 0, None))(stack(robots), commands, stack(limits), f32(0.1))
    looped = stack([step(r, c, lim, f32(0.1)) for r, c, lim in zip(robots, commands, limits)])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), batched, looped)
