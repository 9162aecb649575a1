"""The onboard runtime: load an exported artifact and plan one velocity command per call, numpy only.

This module must import and run without JAX (``tests/test_export_runtime.py`` proves it with an
import blocker). It repeats the JAX planner's math step for step, in float32, with the same
structure and names as the JAX modules so a reader can diff them:

=============================  =============================================================
section here                   mirrors
=============================  =============================================================
kinematics                     ``jaxnav/kinematics.py`` (dynamic window, arcs with sinc, steps)
geometry                       ``jaxnav/geometry.py`` (signed distance, disc clearance)
features                       ``jaxnav/features.py`` (``joint_state``, ``occupancy_map``)
dangerous approaches           ``jaxnav/danger.py`` (``approach_excess``, ``approach_cost``, ``observed_facing``)
networks                       ``export/networks.py`` <- ``jaxnav/value_networks.py``
planner (:class:`Runtime`)     ``jaxnav/planner.py``: ``candidates`` -> ``admissible`` ->
                               ``constant_velocity_lookahead`` -> ``values`` / ``scores`` ->
                               ``masked_argmax`` -> at-goal brake (``Planner.decide``)
=============================  =============================================================

Differences from the JAX planner are only about the input's representation and about safety:
workers and obstacles come unpadded (exactly the ``n`` real ones, instead of padded sets with
masks, which give the same numbers; every tracked worker is a worker, where the site's observation
also lists clutter entities); one time-major rollout of the motion model (:func:`rollout_arcs`, the same
elementwise arithmetic) serves the three DWA checks (step, braking horizon, worker horizon), the robot's
own clearance (its ``t = 0`` sample) and the lookahead's next state (its ``t = dt`` sample); the SARL
forward runs with its weights rearranged once (``networks.SarlValue``); with few primitives the DWA check
skips the exact far-clutter culling; a decision values only the admissible candidates and the brake, the only
scores the masked argmax reads (``score_all`` values every one, as the JAX planner; the others are NaN in
``PlanResult``); and the runtime adds guards
the JAX planner does not need: typed input validation, staleness checks, and a brake whenever a
score is not finite. The lookahead is always ``constant_velocity`` (the rover cannot query a
simulator).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import struct as _struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from export import networks
from export.errors import ArtifactError, InvalidInput
from export.types import ObstaclesInput, RobotInput, WorkersInput, as_input

SCHEMA = "jaxnav-policy-artifact"
SCHEMA_VERSION = 1
FEATURE_VERSION = 1  # CrowdNav's rotated 13-feature joint state (+ LM-SARL occupancy map), jaxnav/features.py
MANIFEST = "manifest.json"
KINEMATICS = ("holonomic", "rotate_then_move", "unicycle")
CANDIDATE_SETS = ("crowdnav", "lattice")
LIMIT_FIELDS = ("max_speed", "max_omega", "max_accel", "max_brake", "max_alpha", "min_speed")
PLANNER_FIELDS = ("gamma", "clutter_margin", "worker_margin", "worker_horizon", "brake_horizon")
REWARD_FIELDS = ("success_reward", "collision_penalty", "discomfort_dist", "discomfort_penalty_factor")
# the site reward's dangerous-approach term (jaxnav/danger.py), optional in a manifest's "reward": an artifact
# without it (CrowdNav-trained, or exported before it existed) scores with CrowdNav's reward (danger_penalty 0)
DANGER_DEFAULTS = {"danger_penalty": 0.0, "danger_range": 1.0, "danger_approach_speed": 0.5,
                   "surprise_approach_speed": 0.2, "worker_fov_half_angle": math.pi / 2}
MOVING_SPEED = 1e-3  # m/s, jaxnav.danger.MOVING_SPEED
BACKENDS = ("numpy", "onnxruntime")  # value-network backends of load_artifact
REQUIRED_KEYS = ("schema", "schema_version", "network", "features", "candidates", "dwa", "kinematic_limits",
                 "robot", "time_step", "planner_params", "lookahead", "reward", "limits", "weights")

F32 = np.float32
PI = F32(np.pi)
TWO_PI = F32(2 * np.pi)
FAR_DISTANCE = F32(1.0e6)  # jaxnav.geometry.FAR_DISTANCE
CONTACT_SLACK = F32(1e-5)  # jaxnav.planner.CONTACT_SLACK
NEAR_SLACK = 0.05  # m beyond the reach at which Clutter.near keeps primitives (far above float error)
NEAR_CULL_MIN = 12  # primitives above which the DWA check culls far clutter first (Clutter.near); exact either way

# ============================================================================================
# safetensors (a tiny reader: 8-byte little-endian header length, JSON header, raw buffers)
# ============================================================================================

_SAFETENSORS_DTYPES = {"F32": "<f4", "F64": "<f8", "F16": "<f2", "I64": "<i8", "I32": "<i4", "I16": "<i2",
                       "I8": "i1", "U8": "u1", "BOOL": "?"}
_MAX_HEADER = 100 * 1024 * 1024


def read_safetensors(path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``(tensors, metadata)`` of a safetensors file, validated (offsets, sizes, dtypes); read-only arrays."""
    data = Path(path).read_bytes()
    return parse_safetensors(data, str(path))


def parse_safetensors(data: bytes, name: str = "<bytes>") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    if len(data) < 8:
        raise ArtifactError(f"{name}: not a safetensors file (shorter than its 8-byte header length)")
    (header_len,) = _struct.unpack("<Q", data[:8])
    if header_len > min(_MAX_HEADER, len(data) - 8):
        raise ArtifactError(f"{name}: safetensors header length {header_len} exceeds the file")
    try:
        header = json.loads(data[8:8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ArtifactError(f"{name}: safetensors header is not JSON: {error}") from None
    if not isinstance(header, dict):
        raise ArtifactError(f"{name}: safetensors header must be a JSON object")
    metadata = header.pop("__metadata__", {}) or {}
    buffer = memoryview(data)[8 + header_len:]
    tensors, spans = {}, []
    for key, info in header.items():
        try:
            dtype, shape, (begin, end) = info["dtype"], [int(s) for s in info["shape"]], info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise ArtifactError(f"{name}: tensor {key!r} has a malformed header entry {info!r}") from None
        if dtype not in _SAFETENSORS_DTYPES:
            raise ArtifactError(f"{name}: tensor {key!r} has unsupported dtype {dtype!r}")
        np_dtype = np.dtype(_SAFETENSORS_DTYPES[dtype])
        count = math.prod(shape)
        if not (0 <= begin <= end <= len(buffer)) or end - begin != count * np_dtype.itemsize:
            raise ArtifactError(f"{name}: tensor {key!r} offsets {begin, end} do not fit shape {shape} / buffer")
        tensors[key] = np.frombuffer(buffer[begin:end], dtype=np_dtype).reshape(shape)
        spans.append((begin, end))
    spans.sort()
    position = 0
    for begin, end in spans:
        if begin != position:
            raise ArtifactError(f"{name}: tensor buffers overlap or leave holes (at byte {begin})")
        position = end
    if position != len(buffer):
        raise ArtifactError(f"{name}: {len(buffer) - position} trailing bytes after the last tensor")
    return tensors, {str(k): str(v) for k, v in metadata.items()}


def sha256_file(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ============================================================================================
# kinematics (jaxnav/kinematics.py)
# ============================================================================================


class Robot(NamedTuple):
    """``jaxnav.types.RobotState`` as numpy float32 (fields may carry a leading candidate axis)."""

    position: np.ndarray
    velocity: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    omega: np.ndarray
    goal: np.ndarray
    radius: np.ndarray
    v_pref: np.ndarray

    def take(self, rows) -> "Robot":
        """The candidates ``rows`` of robot states with a leading candidate axis (fields without one, such as
        a shared goal ``(2,)`` or the scalars, are kept as they are)."""
        pick = lambda a, ndim: a[rows] if np.ndim(a) == ndim else a  # noqa: E731 - candidate axis present
        return Robot(position=pick(self.position, 2), velocity=pick(self.velocity, 2), heading=pick(self.heading, 1),
                     speed=pick(self.speed, 1), omega=pick(self.omega, 1), goal=pick(self.goal, 2),
                     radius=self.radius, v_pref=self.v_pref)


class Workers(NamedTuple):
    """``jaxnav.types.ObservableAgents`` without padding: ``position (n, 2)``, ``velocity (n, 2)``, ``radius (n,)``."""

    position: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray


def _clip(x, lo, hi):
    """``jnp.clip``: ``minimum(maximum(x, lo), hi)``."""
    return np.minimum(np.maximum(x, lo), hi)


def _norm(xy):
    """Euclidean norm over the last axis (``kinematics._norm`` / ``geometry._norm``: 0 at 0).

    ``x0 * x0 + x1 * x1`` is exactly what a sum over an axis of length 2 computes, without the
    slow small-axis reduction.
    """
    x, y = xy[..., 0], xy[..., 1]
    return np.sqrt(x * x + y * y)


def _pairs(x, y):
    """``np.stack([x, y], axis=-1)`` of two ``(K,)`` arrays, without ``stack``'s overhead."""
    out = np.empty(x.shape + (2,), F32)
    out[:, 0], out[:, 1] = x, y
    return out


def _dot(u, v):
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]


def wrap_angle(angle):
    wrapped = PI - np.mod(PI - angle, TWO_PI)
    return np.where(wrapped <= -PI, wrapped + TWO_PI, wrapped)


def _sinc(x):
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
    v_lo = _clip(limits["min_speed"], reach_v_lo, reach_v_hi)
    v_hi = _clip(limits["max_speed"], reach_v_lo, reach_v_hi)
    w_lo = _clip(-limits["max_omega"], reach_w_lo, reach_w_hi)
    w_hi = _clip(limits["max_omega"], reach_w_lo, reach_w_hi)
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
    clip = lambda x, lo, hi: min(max(x, lo), hi)  # noqa: E731 - jnp.clip on finite scalars
    return (F32(clip(limits["min_speed"], reach_v_lo, reach_v_hi)), F32(clip(limits["max_speed"], reach_v_lo, reach_v_hi)),
            F32(clip(-limits["max_omega"], reach_w_lo, reach_w_hi)), F32(clip(limits["max_omega"], reach_w_lo, reach_w_hi)))


def clip_to_window(speed, omega, command_v, command_omega, limits: dict, dt, window=None):
    """``kinematics.clip_to_window``; ``window``: :func:`dynamic_window` of ``(speed, omega)`` if already known."""
    v_lo, v_hi, w_lo, w_hi = dynamic_window(speed, omega, limits, dt) if window is None else window
    return _clip(command_v, v_lo, v_hi), _clip(command_omega, w_lo, w_hi)


def _chord(heading, v, omega, dt):
    half_turn = F32(0.5) * omega * dt
    mean_speed = v * _sinc(half_turn / PI)
    mid_heading = heading + half_turn
    return mean_speed[..., None] * np.stack([np.cos(mid_heading), np.sin(mid_heading)], axis=-1), 2 * half_turn


def apply_action(model: str, robot: Robot, actions, limits: dict, dt, window=None) -> Robot:
    """``kinematics.apply_action`` for every candidate ``actions (K, 2)``: next states with a leading ``K`` axis
    (``window``: the robot's :func:`dynamic_window`, if already known)."""
    k = actions.shape[0]
    rep = lambda a: np.broadcast_to(a, (k,) + np.shape(a))  # noqa: E731
    if model == "holonomic":
        return Robot(position=robot.position + actions * dt, velocity=actions, heading=rep(robot.heading),
                     speed=_norm(actions), omega=np.zeros(k, F32), goal=rep(robot.goal), radius=rep(robot.radius),
                     v_pref=rep(robot.v_pref))
    if model == "rotate_then_move":
        v, rotation = actions[:, 0], actions[:, 1]
        heading = np.mod(robot.heading + rotation, TWO_PI)
        velocity = v[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        return Robot(position=robot.position + velocity * dt, velocity=velocity, heading=heading, speed=v,
                     omega=(rotation / dt).astype(F32), goal=rep(robot.goal), radius=rep(robot.radius),
                     v_pref=rep(robot.v_pref))
    v, omega = clip_to_window(robot.speed, robot.omega, actions[:, 0], actions[:, 1], limits, dt, window)
    mean_velocity, dheading = _chord(robot.heading, v, omega, dt)
    return Robot(position=robot.position + mean_velocity * dt, velocity=mean_velocity,
                 heading=wrap_angle(robot.heading + dheading), speed=v, omega=omega, goal=rep(robot.goal),
                 radius=rep(robot.radius), v_pref=rep(robot.v_pref))


class SampleRows(NamedTuple):
    """Where the DWA checks' sample times lie among the rollout's rows (:func:`rollout_arcs`).

    The step's, the braking horizon's and the worker horizon's samples share times (at CrowdNav's
    ``dt = 0.25`` s, 2 s and 1 s horizons and 4 / 16 samples, 24 distinct times of 36), and a sample's position
    depends on its time alone, so each distinct time is one row: first t = 0 (the robot's own position, for
    its clearance), the step's samples that the braking horizon lacks, then the shared ones, then the rest of
    the horizon (so each check's rows are a slice, in which order does not matter: they are reduced over),
    then the worker horizon's other times.
    """

    times: np.ndarray  # (T,) the rollout's sample times
    clutter: int  # rows [0, clutter) meet the clutter: t = 0, the step and the braking horizon
    step: slice
    horizon: slice
    worker: np.ndarray  # (Tw,) rows of the worker horizon's samples (in the order of ``times[worker]``)
    next_state: int  # the row at t = dt, the step's last sample: the lookahead's next state

    @classmethod
    def of(cls, step_times, horizon_times, worker_times) -> "SampleRows":
        in_horizon = np.isin(step_times, horizon_times)
        shared = step_times[in_horizon]
        times = np.concatenate([np.zeros(1, F32), step_times[~in_horizon], shared,
                                horizon_times[~np.isin(horizon_times, shared)]])
        clutter = len(times)
        times = np.concatenate([times, np.setdiff1d(worker_times, times)]).astype(F32)
        row = {float(t): i for i, t in enumerate(times)}
        start = 1 + len(step_times) - len(shared)
        horizon = slice(start, start + len(horizon_times))
        assert sorted(times[horizon]) == sorted(horizon_times) and len(row) == len(times)
        worker = np.array([row[float(t)] for t in worker_times], dtype=np.intp)
        return cls(times, clutter, slice(1, 1 + len(step_times)), horizon, worker, row[float(step_times[-1])])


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
    mean_speed = v * _sinc(half_turn / PI)
    mid_heading = robot.heading + half_turn
    vx, vy = mean_speed * np.cos(mid_heading), mean_speed * np.sin(mid_heading)
    return Arcs(px + vx * t, py + vy * t, vx, vy, 2 * half_turn, v, omega)


# ============================================================================================
# geometry (jaxnav/geometry.py): unpadded clutter, so no masks
# ============================================================================================


def _point_segment_distance(px, py, ax, ay, bx, by, out=None):
    """``geometry.point_segment_distance`` on split coordinates (points ``(M,)`` against segments ``(S, 1)``)."""
    abx, aby = bx - ax, by - ay
    length_sq = abx * abx + aby * aby
    dx, dy = px - ax, py - ay
    t = (dx * abx + dy * aby) / np.where(length_sq > 0, length_sq, F32(1.0))
    t = _clip(t, F32(0.0), F32(1.0))
    ex, ey = px - (ax + t * abx), py - (ay + t * aby)
    ex *= ex
    ey *= ey
    ex += ey
    return np.sqrt(ex, out=out)


def _point_box_signed_distance(px, py, cx, cy, hx, hy, cos, sin, out=None):
    """``geometry.point_box_signed_distance`` on split coordinates, ``cos, sin`` of ``-angle`` precomputed."""
    x, y = px - cx, py - cy
    qx = np.abs(cos * x - sin * y) - hx
    qy = np.abs(sin * x + cos * y) - hy
    zero = F32(0.0)
    ox, oy = np.maximum(qx, zero), np.maximum(qy, zero)
    ox *= ox
    oy *= oy
    ox += oy
    inside = np.minimum(np.maximum(qx, qy), zero)
    return np.add(np.sqrt(ox, out=ox), inside, out=out)


class Clutter(NamedTuple):
    """Float32 copies of :class:`ObstaclesInput`, with the box rotations precomputed; per-primitive
    arrays carry a trailing unit axis (``(S, 1)``) so they broadcast against points ``(M,)``."""

    seg_a: np.ndarray  # (S, 1, 2)
    seg_b: np.ndarray
    box_center: np.ndarray  # (B, 1, 2)
    box_half: np.ndarray
    box_cos: np.ndarray  # (B, 1) cos(-angle)
    box_sin: np.ndarray  # (B, 1) sin(-angle)
    circle_center: np.ndarray  # (C, 1, 2)
    circle_radius: np.ndarray  # (C, 1)

    @classmethod
    def from_input(cls, obstacles: ObstaclesInput) -> "Clutter":
        s, b, c = obstacles.segments[:, None], obstacles.boxes[:, None], obstacles.circles[:, None]
        return cls(s[..., 0:2], s[..., 2:4], b[..., 0:2], b[..., 2:4], np.cos(-b[..., 4]), np.sin(-b[..., 4]),
                   c[..., 0:2], c[..., 2])

    def primitive_distances(self, px, py):
        """Signed distances of the points ``px, py (M,)`` to every primitive, ``(S + B + C, M)``: segments,
        then boxes, then circles (each kind's last operation writes its rows)."""
        out = np.empty((len(self), px.shape[0]), F32)
        s, b = len(self.seg_a), len(self.box_center)
        if s:
            start, end = self.seg_a, self.seg_b
            _point_segment_distance(px, py, start[..., 0], start[..., 1], end[..., 0], end[..., 1], out=out[:s])
        if b:
            c, h = self.box_center, self.box_half
            _point_box_signed_distance(px, py, c[..., 0], c[..., 1], h[..., 0], h[..., 1], self.box_cos, self.box_sin,
                                       out=out[s : s + b])
        if len(self.circle_center):
            dx, dy = px - self.circle_center[..., 0], py - self.circle_center[..., 1]
            dx *= dx
            dy *= dy
            dx += dy
            np.subtract(np.sqrt(dx, out=dx), self.circle_radius, out=out[s + b :])
        return out

    def near(self, point, distance) -> tuple["Clutter", np.float32]:
        """``(the primitives whose signed distance from point (2,) is at most distance, signed_distance at
        point)``, from one pass over the primitives.

        Exact for the planner's checks when ``distance`` bounds how far the checked points lie from
        ``point`` plus the largest clearance a check compares against: by the triangle inequality a
        farther primitive is farther than that from every checked point, so it changes no comparison.
        """
        at_point = self.primitive_distances(point[0:1], point[1:2])[:, 0]
        nearest = float(at_point.min()) if len(at_point) else FAR_DISTANCE
        keep = at_point <= distance
        if keep.all():
            return self, F32(nearest)
        s, b = len(self.seg_a), len(self.box_center)
        keep_s, keep_b, keep_c = keep[:s], keep[s : s + b], keep[s + b :]
        return Clutter(self.seg_a[keep_s], self.seg_b[keep_s], self.box_center[keep_b], self.box_half[keep_b],
                       self.box_cos[keep_b], self.box_sin[keep_b], self.circle_center[keep_c],
                       self.circle_radius[keep_c]), F32(nearest)

    def distance(self, px, py):
        """``geometry.signed_distance`` of the points ``px, py (M,)`` (float32): the nearest primitive's signed
        distance, ``FAR_DISTANCE`` when there is none."""
        if not len(self):
            return np.full(px.shape, FAR_DISTANCE, F32)
        return np.minimum(np.minimum.reduce(self.primitive_distances(px, py), axis=0), FAR_DISTANCE)

    def __len__(self) -> int:  # noqa: D105 - number of primitives
        return len(self.seg_a) + len(self.box_center) + len(self.circle_center)


# ============================================================================================
# features (jaxnav/features.py)
# ============================================================================================


class Offsets(NamedTuple):
    """Workers relative to each next robot state, ``(K, n)``: ``p_worker - p_robot`` and its norm (the lookahead's
    centre distances and the joint state's ``da``, computed once for both)."""

    x: np.ndarray
    y: np.ndarray
    distance: np.ndarray

    @classmethod
    def of(cls, robot: Robot, humans: Workers) -> "Offsets":
        x = humans.position[:, 0] - robot.position[:, 0, None]
        y = humans.position[:, 1] - robot.position[:, 1, None]
        return cls(x, y, np.sqrt(x * x + y * y))

    def take(self, rows) -> "Offsets":
        return Offsets(self.x[rows], self.y[rows], self.distance[rows])


def joint_state(robot: Robot, humans: Workers, kinematics: str, offsets: Offsets | None = None):
    """``features.joint_state`` for ``K`` robot states and ``n`` humans: ``(K, n, 13)``; also the self state ``(K, 6)``.

    ``offsets``: :class:`Offsets` of these states, if already computed (the lookahead's)."""
    px, py = robot.position[..., 0], robot.position[..., 1]
    vx, vy = robot.velocity[..., 0], robot.velocity[..., 1]
    gx, gy = robot.goal[..., 0], robot.goal[..., 1]
    radius, v_pref, heading = robot.radius, robot.v_pref, robot.heading

    dx, dy = gx - px, gy - py
    rot = np.arctan2(dy, dx)
    cos, sin = np.cos(rot), np.sin(rot)
    dg = np.sqrt(dx * dx + dy * dy)
    rvx = vx * cos + vy * sin
    rvy = vy * cos - vx * sin
    theta = heading - rot if kinematics == "unicycle" else np.zeros_like(rot)
    self_state = np.empty(np.shape(dg) + (6,), F32)
    for i, col in enumerate((dg, v_pref, theta, radius, rvx, rvy)):
        self_state[..., i] = col

    k, n = self_state.shape[0], humans.position.shape[0]
    offsets = Offsets.of(robot, humans) if offsets is None else offsets
    rel_x, rel_y = offsets.x, offsets.y
    vx1_w, vy1_w = humans.velocity[:, 0], humans.velocity[:, 1]
    c, s = cos[..., None], sin[..., None]
    out = np.empty((k, n, 13), F32)
    out[..., :6] = self_state[:, None, :]
    # each feature written straight into its column: px1, py1 (the offset rotated), vx1, vy1, radius1, da, radius_sum
    for column, (a, b, rotated_y) in enumerate(((rel_x, rel_y, False), (rel_y, rel_x, True),
                                                 (vx1_w, vy1_w, False), (vy1_w, vx1_w, True)), start=6):
        target = out[..., column]
        np.multiply(a, c, out=target)
        if rotated_y:  # a cos - b sin
            target -= b * s
        else:  # a cos + b sin
            target += b * s
    out[..., 10] = humans.radius
    out[..., 11] = offsets.distance
    np.add(radius[..., None], humans.radius, out=out[..., 12])
    return out, self_state


def occupancy_map(humans: Workers, cell_num: int, cell_size: float, channels: int):
    """``features.occupancy_map`` of ``n`` (all valid) humans: ``(n, cell_num**2 * channels)``."""
    pos, vel = humans.position, humans.velocity
    n = pos.shape[0]
    angle_i = np.arctan2(vel[:, 1], vel[:, 0])[:, None]
    rel = pos[None, :, :] - pos[:, None, :]  # (i, j, 2): p_j - p_i
    orientation = np.arctan2(rel[..., 1], rel[..., 0])
    distance = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)
    rotation = orientation - angle_i
    x, y = np.cos(rotation) * distance, np.sin(rotation) * distance
    cell_size, half = F32(cell_size), F32(cell_num / 2)
    ix = np.floor(x / cell_size + half)
    iy = np.floor(y / cell_size + half)
    in_grid = (ix >= 0) & (ix < cell_num) & (iy >= 0) & (iy < cell_num)
    counted = in_grid & ~np.eye(n, dtype=bool)
    cell = np.where(counted, cell_num * iy + ix, -1).astype(np.int32)
    onehot = (cell[..., None] == np.arange(cell_num * cell_num)).astype(F32)  # (i, j, C)
    count = np.sum(onehot, axis=-2)
    occupied = (count > 0).astype(F32)
    if channels == 1:
        return occupied
    angle_j = np.arctan2(vel[:, 1], vel[:, 0])[None, :]
    speed_j = np.sqrt(vel[:, 0] ** 2 + vel[:, 1] ** 2)[None, :]
    vrot = angle_j - angle_i
    vx, vy = np.cos(vrot) * speed_j, np.sin(vrot) * speed_j
    safe = np.maximum(count, F32(1.0))
    mean_vx = np.einsum("ijk,ij->ik", onehot, vx) / safe
    mean_vy = np.einsum("ijk,ij->ik", onehot, vy) / safe
    chans = [mean_vx, mean_vy] if channels == 2 else [occupied, mean_vx, mean_vy]
    out = np.stack(chans, axis=-1)
    return out.reshape(n, cell_num * cell_num * channels).astype(F32)


# ============================================================================================
# dangerous approaches (jaxnav/danger.py)
# ============================================================================================


def approach_excess(rel, robot_velocity, worker_velocity, facing, fov_half_angle, approach_speed, surprise_speed):
    """``danger.approach_excess``: m/s by which the approach to each worker exceeds its limit (broadcasting)."""
    toward = rel / np.maximum(_norm(rel), F32(1e-9))[..., None]
    own = _dot(robot_velocity, toward)
    closing = _dot(robot_velocity - worker_velocity, toward)
    approach = np.minimum(own, closing)
    unseen = _dot(facing, -toward) < np.cos(fov_half_angle)
    limit = np.where(unseen, np.minimum(surprise_speed, approach_speed), approach_speed)
    return np.maximum(approach - limit, F32(0.0))


def observed_facing(rel, worker_velocity):
    """``danger.observed_facing``: the walking direction, or away from the robot for a standing worker."""
    speed = _norm(worker_velocity)
    away = rel / np.maximum(_norm(rel), F32(1e-9))[..., None]
    walking = worker_velocity / np.maximum(speed, F32(1e-9))[..., None]
    return np.where((speed > MOVING_SPEED)[..., None], walking, away)


def approach_cost(robot_position, robot_velocity, worker_position, worker_velocity, facing, gap, reward: dict):
    """``danger.approach_cost`` with every tracked worker present: summed excess within range, last axis."""
    excess = approach_excess(worker_position - robot_position, robot_velocity, worker_velocity, facing,
                             reward["worker_fov_half_angle"], reward["danger_approach_speed"],
                             reward["surprise_approach_speed"])
    return np.sum(np.where(gap < reward["danger_range"], excess, F32(0.0)), axis=-1)


# ============================================================================================
# planner (jaxnav/planner.py)
# ============================================================================================


def crowdnav_speeds(v_pref, speed_samples: int):
    i = np.arange(speed_samples, dtype=F32)
    return (np.exp((i + 1) / F32(speed_samples)) - F32(1.0)) / F32(np.e - 1.0) * v_pref


def crowdnav_holonomic_actions(v_pref, speed_samples: int, rotation_samples: int):
    speeds = crowdnav_speeds(v_pref, speed_samples)
    rotations = np.arange(rotation_samples, dtype=F32) * F32(2 * np.pi / rotation_samples)
    vx = (np.cos(rotations)[:, None] * speeds[None, :]).reshape(-1)
    vy = (np.sin(rotations)[:, None] * speeds[None, :]).reshape(-1)
    return np.concatenate([np.zeros((1, 2), F32), np.stack([vx, vy], axis=-1)])


_LINSPACE_WEIGHTS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _linspace_weights(num: int) -> tuple[np.ndarray, np.ndarray]:
    """``(1 - s, s)`` with ``s = i / (num - 1)`` (float32; 1 exactly at the end, 0 for ``num = 1``): ``start (1 - s) +
    stop s`` is ``jnp.linspace``, exactly ``stop`` at the end."""
    weights = _LINSPACE_WEIGHTS.get(num)
    if weights is None:
        s = np.append(np.arange(num - 1, dtype=F32) / F32(num - 1), F32(1.0)) if num > 1 else np.zeros(1, F32)
        weights = _LINSPACE_WEIGHTS[num] = (F32(1.0) - s, s)
    return weights


def _linspace(start, stop, num: int):
    """``jnp.linspace`` (float32), exact endpoints."""
    low, high = _linspace_weights(num)
    return F32(start) * low + F32(stop) * high


def crowdnav_rotation_actions(v_pref, speed_samples: int, rotation_samples: int):
    speeds = crowdnav_speeds(v_pref, speed_samples)
    rotations = _linspace(-np.pi / 4, np.pi / 4, rotation_samples)
    v = np.broadcast_to(speeds[None, :], (rotation_samples, speed_samples)).reshape(-1)
    r = np.broadcast_to(rotations[:, None], (rotation_samples, speed_samples)).reshape(-1)
    return np.concatenate([np.zeros((1, 2), F32), np.stack([v, r], axis=-1)])


_LATTICE_WEIGHTS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _lattice_weights(num_speeds: int, num_omegas: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_linspace_weights` of the speeds (column 0) and the omegas (column 1) of every lattice row, speed-major."""
    weights = _LATTICE_WEIGHTS.get((num_speeds, num_omegas))
    if weights is None:
        speeds, omegas = _linspace_weights(num_speeds), _linspace_weights(num_omegas)
        weights = _LATTICE_WEIGHTS[(num_speeds, num_omegas)] = tuple(
            np.stack([np.repeat(v, num_omegas), np.tile(w, num_speeds)], axis=1) for v, w in zip(speeds, omegas))
    return weights


def window_lattice(robot: Robot, limits: dict, dt, num_speeds: int, num_omegas: int, window=None):
    """``Planner.candidates`` for the lattice: row 0 the brake (zero clipped to the window), then the
    ``num_speeds x num_omegas`` grid of :func:`_linspace` over the window, speed-major."""
    v_lo, v_hi, w_lo, w_hi = dynamic_window(robot.speed, robot.omega, limits, dt) if window is None else window
    lattice = np.empty((1 + num_speeds * num_omegas, 2), F32)
    lattice[0, 0] = min(max(F32(0.0), v_lo), v_hi)
    lattice[0, 1] = min(max(F32(0.0), w_lo), w_hi)
    low, high = _lattice_weights(num_speeds, num_omegas)
    grid = lattice[1:]
    np.multiply(np.array([v_lo, w_lo], F32), low, out=grid)
    grid += np.array([v_hi, w_hi], F32) * high
    return lattice


def masked_argmax(scores, mask) -> int:
    """Index of the first maximum of ``scores`` among ``mask`` (0, the brake, if the mask is empty)."""
    index = int(np.argmax(np.where(mask, scores, -np.inf)))
    return index if mask[index] else 0


def _fraction(n: int):
    return np.arange(1, n + 1, dtype=F32) / F32(n)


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
    """What the runtime needs from a manifest, as float32 scalars / ints (validated by :func:`load_artifact`)."""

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
    moving_goal_lead: float = 0.0  # s: a moving goal is steered for this far ahead (the env's accompany_goal_lead)


class Runtime:
    """A loaded artifact: :meth:`plan` turns (robot, workers, obstacles) into one command."""

    def __init__(self, manifest: dict, params: dict[str, np.ndarray], config: RuntimeConfig, path: str = "",
                 forward=None):
        """``forward`` replaces the numpy value network (``(state, self_state) -> values``, as
        :func:`networks.value_function`), e.g. the onnxruntime backend of :mod:`export.onnx_backend`;
        everything else is unchanged."""
        self.manifest = manifest
        self.params = params
        self.config = config
        self.path = path
        self._forward = networks.value_function(config.network, params, config.network_config) \
            if forward is None else forward
        self.backend = getattr(self._forward, "backend", "numpy")
        c = config
        self._discount = np.power(c.planner["gamma"], c.time_step * c.robot_v_pref).astype(F32)  # planner.discount
        if c.candidate_set == "crowdnav":
            self.num_candidates = 1 + c.speed_samples * c.rotation_samples
        else:
            self.num_candidates = 1 + c.lattice_speeds * c.lattice_omegas
        dt = c.time_step
        step_times = dt * _fraction(c.step_samples)
        self._horizon_times = c.planner["brake_horizon"] * _fraction(c.horizon_samples)
        worker_times = c.planner["worker_horizon"] * _fraction(c.horizon_samples) if c.planner["worker_horizon"] != 0 \
            else np.zeros(0, F32)  # a zero horizon: the worker check is skipped
        self._rows = SampleRows.of(step_times, self._horizon_times, worker_times)
        self._clutter_time = float(max(step_times[-1], self._horizon_times[-1]))  # the clutter checks' last time
        self._crowdnav_actions: dict[float, np.ndarray] = {}

    # ------------------------------------------------------------------ candidates and DWA

    def window(self, robot: Robot):
        """The robot's :func:`dynamic_window` (unicycle; ``None`` otherwise), computed once per decision and
        passed to the steps that clip to it."""
        c = self.config
        return dynamic_window_scalar(robot.speed, robot.omega, c.limits, c.time_step) if c.kinematics == "unicycle" \
            else None

    def candidates(self, robot: Robot, window=None):
        """``Planner.candidates``: ``(K, 2)``, row 0 the maximum brake."""
        c = self.config
        if c.candidate_set == "lattice":
            return window_lattice(robot, c.limits, c.time_step, c.lattice_speeds, c.lattice_omegas, window)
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
        """Linear speed of each candidate as executed (``arcs``: :meth:`arcs`, whose unicycle commands are already
        clipped to the window)."""
        c = self.config
        if c.kinematics == "holonomic":
            return _norm(candidates)
        if c.kinematics == "rotate_then_move":
            return np.abs(candidates[:, 0])
        if arcs is not None:
            return np.abs(arcs.v)
        v, _ = clip_to_window(robot.speed, robot.omega, candidates[:, 0], candidates[:, 1], c.limits, c.time_step,
                              window)
        return np.abs(v)

    def arcs(self, robot: Robot, candidates, window=None) -> "Arcs":
        """Every candidate's motion at the rollout's sample times (``kinematics.action_positions``, split coordinates)."""
        c = self.config
        return rollout_arcs(c.kinematics, robot, candidates, c.limits, c.time_step, self._rows.times, window)

    def kinematically_feasible(self, robot: Robot, candidates, window=None):
        tol = F32(1e-5)
        c = self.config
        if c.kinematics == "unicycle":
            v_lo, v_hi, w_lo, w_hi = self.window(robot) if window is None else window
            v, w = candidates[:, 0], candidates[:, 1]
            return (v >= v_lo - tol) & (v <= v_hi + tol) & (w >= w_lo - tol) & (w <= w_hi + tol)
        return self._speeds(candidates, robot) <= robot.v_pref + tol

    def admissible(self, robot: Robot, humans: Workers, clutter: Clutter, candidates, window=None, arcs=None):
        """``Planner.admissible``: kinematic limits, clutter contact, braking distance, constant-velocity workers.

        ``arcs``: :meth:`arcs` of the candidates, if already computed (one rollout serves the three checks
        and the lookahead)."""
        p = self.config.planner
        window = self.window(robot) if window is None else window
        arcs = self.arcs(robot, candidates, window) if arcs is None else arcs
        rows = self._rows
        k = len(candidates)
        speed = self._speeds(candidates, robot, window, arcs)
        # clutter farther from the robot than any arc point can travel, plus the radius and the margin, changes
        # no check below (Clutter.near); dropping it first keeps the cost flat in the size of the local map.
        if len(clutter) > NEAR_CULL_MIN:
            reach = float(np.max(speed)) * self._clutter_time
            clutter, _ = clutter.near(
                robot.position, reach + float(robot.radius) + float(p["clutter_margin"]) + NEAR_SLACK)
        # (a few primitives: culling costs more than it saves)
        clear = clutter.distance(arcs.x[: rows.clutter].ravel(), arcs.y[: rows.clutter].ravel()).reshape(-1, k)
        clear -= robot.radius
        clearance_now = clear[0, 0]  # t = 0: the robot's own clearance (every candidate starts there)

        # 1. no clutter contact while executing the step
        step_clear = clear[rows.step]
        step_floor = np.minimum(p["clutter_margin"], clearance_now)
        contact_free = np.logical_and.reduce(step_clear >= step_floor - CONTACT_SLACK, axis=0)

        # 2. braking distance along the held arc: d_free runs from where braking can start (the candidate is
        # held for the step dt before the next decision) to the last sample before the arc is blocked
        blocked = clear[rows.horizon] < p["clutter_margin"]
        first_block = np.minimum.reduce(np.where(blocked, rows.times[rows.horizon, None], np.inf), axis=0)  # float32
        brake_time = np.maximum(first_block - self._horizon_times[0] - self.config.time_step, F32(0.0))
        free_distance = np.full(k, np.inf, F32)  # unblocked: inf (not speed * inf, nan at speed 0)
        np.multiply(speed, brake_time, out=free_distance, where=np.isfinite(first_block))
        stoppable = speed <= np.sqrt(F32(2.0) * np.maximum(free_distance, F32(0.0)) * self.config.limits["max_brake"]) \
            + F32(1e-6)
        stoppable = stoppable | (clearance_now < p["clutter_margin"])

        # 3. workers at constant velocity over the worker horizon: gaps (n, T, K); a zero horizon puts every sample
        # at the present gap, which the floor admits (the planner skips the check too)
        worker_ok = True
        if p["worker_horizon"] != 0:
            worker_times = rows.times[rows.worker, None]
            worker_x = (humans.position[:, 0] + worker_times * humans.velocity[:, 0]).T[:, :, None]  # (n, T, 1)
            worker_y = (humans.position[:, 1] + worker_times * humans.velocity[:, 1]).T[:, :, None]
            dx = arcs.x[rows.worker] - worker_x
            dy = arcs.y[rows.worker] - worker_y
            gap_now = _norm(robot.position - humans.position) - robot.radius - humans.radius
            worker_floor = np.minimum(p["worker_margin"], gap_now)
            # gap >= floor - slack as centre distances compared squared; a reach <= 0 admits any distance
            reach = worker_floor - CONTACT_SLACK + robot.radius + humans.radius
            reach2 = np.where(reach > 0, reach * reach, -np.inf).astype(F32, copy=False)
            dx *= dx
            dy *= dy
            dx += dy  # squared centre distances (n, T, K)
            worker_ok = np.logical_and.reduce((dx >= reach2[:, None, None]).reshape(-1, k), axis=0)

        return self.kinematically_feasible(robot, candidates, window) & contact_free & stoppable & worker_ok

    # ------------------------------------------------------------------ lookahead

    def next_states(self, robot: Robot, candidates, window=None, arcs=None) -> Robot:
        """:func:`apply_action` of every candidate; read off the rollout's ``t = dt`` sample when ``arcs`` is
        given (the same arithmetic: the step's last sample time is ``dt`` exactly)."""
        c = self.config
        if arcs is None or c.kinematics == "rotate_then_move":
            return apply_action(c.kinematics, robot, candidates, c.limits, c.time_step, window)
        # the fields every candidate shares stay unbroadcast (goal (2,), scalars): they broadcast where used
        k, j = len(candidates), self._rows.next_state
        position = _pairs(arcs.x[j], arcs.y[j])
        if c.kinematics == "holonomic":
            return Robot(position=position, velocity=candidates, heading=robot.heading, speed=_norm(candidates),
                         omega=np.zeros(k, F32), goal=robot.goal, radius=robot.radius, v_pref=robot.v_pref)
        return Robot(position=position, velocity=_pairs(arcs.vx[j], arcs.vy[j]),
                     heading=wrap_angle(robot.heading + arcs.turn[j]), speed=arcs.v, omega=arcs.omega,
                     goal=robot.goal, radius=robot.radius, v_pref=robot.v_pref)

    def constant_velocity_lookahead(self, robot: Robot, humans: Workers, candidates, goal_velocity=None,
                                    window=None, arcs=None) -> Lookahead:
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
        dmin = networks.reduce_last(np.minimum, gap, initial=np.inf)[:, 0]
        collision = dmin < 0
        reaching_goal = _norm(robot_next.position - robot.goal) < robot.radius
        discomfort = (dmin - r["discomfort_dist"]) * r["discomfort_penalty_factor"] * dt
        shaping = np.where(dmin < r["discomfort_dist"], discomfort, F32(0.0))
        if r["danger_penalty"] != 0 and len(humans.position):  # (0: the same numbers as subtracting 0 * cost)
            facing = observed_facing(humans.position - robot.position, humans.velocity)
            cost = approach_cost(robot.position, robot_next.velocity[:, None, :], humans.position, humans.velocity,
                                 facing, gap, r)  # (K,)
            shaping = shaping - r["danger_penalty"] * dt * cost
        reward = np.where(collision, r["collision_penalty"], np.where(reaching_goal, r["success_reward"], shaping))
        return Lookahead(reward=reward.astype(F32, copy=False), robot=robot_next, humans=humans_next, offsets=offsets)

    def values(self, robot: Robot, humans: Workers, offsets: Offsets | None = None):
        """``V`` of every next state (``network_input`` then the network's forward; ``offsets``: as
        :func:`joint_state`)."""
        c = self.config
        state, self_state = joint_state(robot, humans, c.feature_kinematics, offsets)
        if c.network_config.get("with_om", False):
            om = occupancy_map(humans, int(c.network_config["cell_num"]), float(c.network_config["cell_size"]),
                               int(c.network_config["om_channels"]))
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
            next_values[rows] = self.values(look.robot.take(rows), look.humans,
                                            None if look.offsets is None else look.offsets.take(rows))
        return look.reward + self._discount * next_values, next_values

    # ------------------------------------------------------------------ decisions

    def decide(self, robot: Robot, humans: Workers, clutter: Clutter, brake_at_goal: bool = True,
               goal_velocity=None, score_all: bool = False) -> PlanResult:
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
            self.constant_velocity_lookahead(robot, humans, candidates, goal_velocity, window, arcs), rows)
        index = masked_argmax(scores, mask)
        at_goal = bool(_norm(robot.position - robot.goal) < robot.radius) and bool(brake_at_goal)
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
            command=candidates[index].copy(), index=index, value=float(values[index]), score=float(scores[index]),
            scores=scores, values=values, admissible=mask, admissible_count=count, braking=index == 0,
            reason=reason, candidates=candidates,
        )

    def plan(self, robot, workers=None, obstacles=None, *, now: float | None = None,
             on_error: str = "raise", brake_at_goal: bool = True, goal_velocity=None,
             score_all: bool = False) -> PlanResult:
        """One decision from validated inputs (dataclasses from :mod:`export.types` or mappings).

        ``now`` (seconds, same clock as the inputs' ``stamp``) enables the staleness checks
        (``limits.max_robot_age`` / ``max_workers_age`` of the manifest). Malformed, stale or
        too-many inputs raise :class:`InvalidInput`; with ``on_error="stop"`` they return a safe
        stop instead (command ``(0, 0)``, ``index -1``, ``braking`` and the error as ``reason``):
        the base controller then decelerates at its own limits. ``brake_at_goal=False`` for a moving goal
        (accompany: the goal moves with the worker, so braking within the robot radius of it would let
        it run away; :meth:`decide`). ``goal_velocity`` (world frame, m/s, shape ``(2,)``): the velocity of a
        moving goal (the accompanied worker's track); the runtime then steers for the goal
        ``moving_goal_lead`` s ahead (``lookahead.moving_goal_lead`` of the manifest, the lead the policy
        was trained with) and predicts it ``dt`` further on in the lookahead, as the JAX planner does
        with the site's ``goal_velocity``. ``score_all``: value the inadmissible candidates too (:meth:`decide`).
        """
        if on_error not in ("raise", "stop"):
            raise ValueError(f"on_error must be 'raise' or 'stop', got {on_error!r}")
        try:
            robot_in, workers_in, obstacles_in = self.validate(robot, workers, obstacles, now)
            goal_velocity = _goal_velocity(goal_velocity)
        except InvalidInput as error:
            if on_error == "raise":
                raise
            return self.safe_stop(f"invalid input: {error}")
        robot_state, humans, clutter = self.to_state(robot_in, workers_in, obstacles_in)
        if goal_velocity is not None and self.config.moving_goal_lead:
            robot_state = robot_state._replace(
                goal=(robot_state.goal + F32(self.config.moving_goal_lead) * goal_velocity).astype(F32))
        return self.within_static_limits(
            self.decide(robot_state, humans, clutter, brake_at_goal=brake_at_goal, goal_velocity=goal_velocity,
                        score_all=score_all))

    def within_static_limits(self, result: PlanResult) -> PlanResult:
        """A unicycle command clipped to the static limits ``[min_speed, max_speed] x [-max_omega, max_omega]``.

        The dynamic window keeps a measured velocity outside the static limits reachable (from 1.5 m/s
        with a 1 m/s limit the window is the speeds reachable within one step, down to 1.25 m/s), which
        is right for the planner's model; the rover is never commanded beyond its limits, and the base
        controller decelerates at its own rate. The clip is reported in ``reason``.
        """
        if self.config.kinematics != "unicycle":
            return result
        limits = self.config.limits
        v, omega = (float(x) for x in result.command)
        clipped_v = min(max(v, float(limits["min_speed"])), float(limits["max_speed"]))
        clipped_omega = min(max(omega, -float(limits["max_omega"])), float(limits["max_omega"]))
        if (clipped_v, clipped_omega) == (v, omega):
            return result
        note = f"command ({v:.3f}, {omega:.3f}) clipped to the static limits (measured velocity outside them)"
        return dataclasses.replace(result, command=np.array([clipped_v, clipped_omega], F32),
                                   reason=f"{result.reason}; {note}" if result.reason else note)

    def validate(self, robot, workers=None, obstacles=None, now: float | None = None):
        robot = as_input(RobotInput, robot, "robot")
        workers = as_input(WorkersInput, workers, "workers")
        obstacles = as_input(ObstaclesInput, obstacles, "obstacles")
        c = self.config
        if workers.count > c.max_workers:
            raise InvalidInput(f"{workers.count} workers given but the artifact supports at most {c.max_workers}")
        if now is not None:
            now = float(now)
            if not math.isfinite(now):
                raise InvalidInput(f"now must be finite, got {now}")
            for what, stamp, limit in (("robot", robot.stamp, c.max_robot_age),
                                       ("workers", workers.stamp, c.max_workers_age)):
                if stamp is None:
                    continue
                age = now - stamp
                if age > limit:
                    raise InvalidInput(f"stale {what} input: {age:.3f} s old (limit {limit:g} s)")
                if age < -0.05:
                    raise InvalidInput(f"{what} stamp is {-age:.3f} s in the future")
        return robot, workers, obstacles

    def to_state(self, robot: RobotInput, workers: WorkersInput, obstacles: ObstaclesInput):
        c = self.config
        state = Robot(
            position=robot.position, velocity=robot.velocity, heading=robot.heading, speed=robot.speed,
            omega=robot.omega, goal=robot.goal,
            radius=c.robot_radius if robot.radius is None else robot.radius,
            v_pref=c.robot_v_pref if robot.v_pref is None else robot.v_pref,
        )
        return state, Workers(workers.positions, workers.velocities, workers.radii), Clutter.from_input(obstacles)

    def safe_stop(self, reason: str) -> PlanResult:
        k = self.num_candidates
        return PlanResult(
            command=np.zeros(2, F32), index=-1, value=float("nan"), score=float("nan"),
            scores=np.full(k, np.nan, F32), values=np.full(k, np.nan, F32), admissible=np.zeros(k, bool),
            admissible_count=0, braking=True, reason=reason, candidates=None,
        )


# ============================================================================================
# loading
# ============================================================================================


def _goal_velocity(value):
    """``plan``'s ``goal_velocity``: ``None`` or a finite ``(2,)`` float32 array (else :class:`InvalidInput`)."""
    if value is None:
        return None
    try:
        velocity = np.asarray(value, dtype=F32)
    except (TypeError, ValueError):
        raise InvalidInput(f"goal_velocity must be two numbers, got {value!r}") from None
    if velocity.shape != (2,):
        raise InvalidInput(f"goal_velocity must have shape (2,), got {velocity.shape}")
    if not np.all(np.isfinite(velocity)):
        raise InvalidInput(f"goal_velocity must be finite, got {velocity.tolist()}")
    return velocity


def _section(manifest: dict, key: str, fields) -> dict:
    section = manifest.get(key)
    if not isinstance(section, dict):
        raise ArtifactError(f"manifest key {key!r} must be an object")
    missing = [f for f in fields if f not in section]
    if missing:
        raise ArtifactError(f"manifest {key!r} lacks {missing}")
    out = {}
    for f in fields:
        try:
            value = float(section[f])
        except (TypeError, ValueError):
            raise ArtifactError(f"manifest {key}.{f} must be a number, got {section[f]!r}") from None
        if not math.isfinite(value):
            raise ArtifactError(f"manifest {key}.{f} must be finite, got {value}")
        out[f] = F32(value)
    return out


def _int(section: dict, key: str, where: str) -> int:
    try:
        value = int(section[key])
    except (KeyError, TypeError, ValueError):
        raise ArtifactError(f"manifest {where}.{key} must be an integer") from None
    if value < 1:
        raise ArtifactError(f"manifest {where}.{key} must be >= 1, got {value}")
    return value


def read_artifact_file(directory: Path, name: str, sha256: str, verify_checksum: bool, manifest_path,
                       what: str) -> bytes:
    """The bytes of the artifact's file ``name`` (``what``: "weights", "ONNX model"), refused with an
    :class:`ArtifactError` when it is missing, outside the artifact or (``verify_checksum``) its SHA-256
    differs from the manifest's."""
    file = directory / name
    kind = what.split()[0]
    if Path(name).is_absolute() or ".." in Path(name).parts or not file.is_file():
        raise ArtifactError(f"{manifest_path}: {kind} file {name!r} is missing or outside the artifact")
    data = file.read_bytes()
    if verify_checksum:
        digest = hashlib.sha256(data).hexdigest()
        if digest != sha256.lower():
            raise ArtifactError(f"{file}: SHA-256 {digest} does not match the manifest's {sha256} "
                                f"(tampered or corrupted {what})")
    return data


def load_artifact(directory, verify_checksum: bool = True, backend: str = "numpy") -> Runtime:
    """Load and verify an artifact directory (``manifest.json`` + weights) into a :class:`Runtime`.

    ``backend`` computes the value network: ``"numpy"`` (:mod:`export.networks`) or
    ``"onnxruntime"`` (the artifact's ``value_net.onnx``, :mod:`export.onnx_backend`; also checked
    against its SHA-256, and refused when the artifact has no ONNX model).

    Raises :class:`ArtifactError` for a missing or unreadable manifest, another schema, an
    incompatible schema or feature version, missing keys, unsupported settings, a weights file whose
    SHA-256 differs from the manifest's (tampered or corrupted), or tensors of the wrong names,
    shapes or dtypes.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.is_file():
        raise ArtifactError(f"{directory} is not an artifact: {path} is missing")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ArtifactError(f"{path} is not valid JSON: {error}") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        found = manifest.get("schema") if isinstance(manifest, dict) else type(manifest).__name__
        raise ArtifactError(f"{path}: schema {found!r} is not {SCHEMA!r}")
    version = manifest.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ArtifactError(f"{path}: schema_version must be an integer, got {version!r}")
    if version != SCHEMA_VERSION:
        newer = "newer than" if version > SCHEMA_VERSION else "older than"
        raise ArtifactError(f"{path}: schema_version {version} is {newer} this runtime's {SCHEMA_VERSION}; "
                            "re-export the policy with a matching jaxnav or use a matching runtime")
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise ArtifactError(f"{path}: missing required key(s) {missing}")

    feats = manifest["features"]
    if not isinstance(feats, dict) or feats.get("version") != FEATURE_VERSION:
        raise ArtifactError(f"{path}: feature-transform version {feats.get('version') if isinstance(feats, dict) else feats!r}"
                            f" is not supported (this runtime implements version {FEATURE_VERSION})")
    net = manifest["network"]
    name = net.get("name") if isinstance(net, dict) else None
    if name not in networks.FORWARD:
        raise ArtifactError(f"{path}: unknown network {name!r}; this runtime knows {sorted(networks.FORWARD)}")
    net_config = net.get("config")
    if not isinstance(net_config, dict):
        raise ArtifactError(f"{path}: network.config must be an object")
    cand = manifest["candidates"]
    kin, cset = cand.get("kinematics"), cand.get("set")
    if kin not in KINEMATICS or cset not in CANDIDATE_SETS:
        raise ArtifactError(f"{path}: unsupported candidate set {cset!r} / kinematics {kin!r}")
    if (cset == "lattice") != (kin == "unicycle"):
        raise ArtifactError(f"{path}: candidate set {cset!r} does not fit kinematics {kin!r}")
    look = manifest["lookahead"]
    if not isinstance(look, dict) or look.get("model") != "constant_velocity":
        raise ArtifactError(f"{path}: the runtime supports only the constant_velocity lookahead, got {look!r}")
    try:
        lead = float(look.get("moving_goal_lead", 0.0))  # artifacts before the lead: 0
    except (TypeError, ValueError):
        raise ArtifactError(f"{path}: lookahead.moving_goal_lead must be a number") from None
    if not (math.isfinite(lead) and lead >= 0):
        raise ArtifactError(f"{path}: lookahead.moving_goal_lead must be finite and >= 0, got {lead}")
    fkin = feats.get("kinematics")
    if fkin not in ("holonomic", "unicycle"):
        raise ArtifactError(f"{path}: features.kinematics must be holonomic or unicycle, got {fkin!r}")

    weights = manifest["weights"]
    if not isinstance(weights, dict) or not isinstance(weights.get("file"), str) or not isinstance(weights.get("sha256"), str):
        raise ArtifactError(f"{path}: weights must name a file and its sha256")
    weights_path = directory / weights["file"]
    data = read_artifact_file(directory, weights["file"], weights["sha256"], verify_checksum, path, "weights")
    tensors, _ = parse_safetensors(data, str(weights_path))
    expected = networks.expected_shapes(name, net_config)
    if set(tensors) != set(expected):
        raise ArtifactError(f"{weights_path}: tensors {sorted(set(tensors) ^ set(expected))} do not match the "
                            f"{name} config")
    params = {}
    for key, shape in expected.items():
        tensor = tensors[key]
        if tensor.shape != shape or tensor.dtype != np.float32:
            raise ArtifactError(f"{weights_path}: {key} is {tensor.dtype}{tensor.shape}, expected float32{shape}")
        if not np.all(np.isfinite(tensor)):
            raise ArtifactError(f"{weights_path}: {key} holds NaN or inf")
        params[key] = np.ascontiguousarray(tensor)

    limits = _section(manifest, "kinematic_limits", LIMIT_FIELDS)
    robot = _section(manifest, "robot", ("radius", "v_pref"))
    planner = _section(manifest, "planner_params", PLANNER_FIELDS)
    reward = _section(manifest, "reward", REWARD_FIELDS)
    reward_section = manifest["reward"]
    danger = {f: reward_section.get(f, default) for f, default in DANGER_DEFAULTS.items()}
    reward.update(_section({"reward": danger}, "reward", tuple(DANGER_DEFAULTS)))
    lim = manifest["limits"]
    dwa = manifest["dwa"]
    try:
        time_step = F32(float(manifest["time_step"]))
    except (TypeError, ValueError):
        raise ArtifactError(f"{path}: time_step must be a number") from None
    if not (time_step > 0 and np.isfinite(time_step)):
        raise ArtifactError(f"{path}: time_step must be > 0, got {time_step}")
    config = RuntimeConfig(
        network=name, network_config=net_config, feature_kinematics=fkin, kinematics=kin, candidate_set=cset,
        speed_samples=_int(cand, "speed_samples", "candidates"),
        rotation_samples=_int(cand, "rotation_samples", "candidates"),
        lattice_speeds=_int(cand, "lattice_speeds", "candidates"),
        lattice_omegas=_int(cand, "lattice_omegas", "candidates"),
        step_samples=_int(dwa, "step_samples", "dwa"), horizon_samples=_int(dwa, "horizon_samples", "dwa"),
        limits=limits, time_step=time_step, robot_radius=robot["radius"], robot_v_pref=robot["v_pref"],
        planner=planner, reward=reward, max_workers=_int(lim, "max_workers", "limits"),
        max_robot_age=float(lim.get("max_robot_age", 0.3)), max_workers_age=float(lim.get("max_workers_age", 0.5)),
        moving_goal_lead=lead,
    )
    forward = None
    if backend == "onnxruntime":
        from export.onnx_backend import load_value_function

        forward = load_value_function(directory, manifest, verify_checksum=verify_checksum)
    return Runtime(manifest, params, config, str(directory), forward=forward)
