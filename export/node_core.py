"""The ROS-free core of the rover node: timestamped inputs in, one velocity command per tick out.

Pure Python + numpy (no ROS, no JAX). :class:`NodeCore` owns a :class:`export.runtime.Runtime` (the
planner), a :class:`export.tasks.TaskManager` (keypad keys -> goals) and, when people arrive as raw
camera detections, a :class:`export.tracking.WorkerTracker`. ``export/ros2_node.py`` is a thin rclpy
adapter around it: it converts messages to the dataclasses below, calls the ``on_*`` methods from its
subscriptions and publishes what :meth:`NodeCore.tick` returns from a timer. Everything here can be
driven by plain Python, tests and bag replays included.

**Inputs** (SI units, seconds on one clock, the *world frame* = the odometry's frame, in which the
site's bench and zones are given; the core does no TF lookups):

* :class:`OdometryInput` (``on_odometry``): pose ``(x, y, yaw)`` and the body-frame twist
  ``(v, v_lateral, omega)``. A short history is kept so that sensor data stamped a little earlier or
  later is placed with the pose at *its* stamp (linear interpolation; extrapolation with the twist
  for at most the odometry age limit).
* People, one of two sources (``NodeConfig.people_source``): ``"detections"`` (default)
  :class:`DetectionsInput` (``on_detections``): one camera's person positions in the robot (or world)
  frame, fused and tracked by the Kalman tracker into ids and velocities; or ``"tracks"``
  :class:`PeopleInput` (``on_people``): world-frame tracks from an upstream tracker (ids, positions,
  velocities), extrapolated to the decision time at constant velocity.
* Obstacles: ``on_obstacles`` takes the runtime's :class:`export.types.ObstaclesInput` in the world
  frame (unstamped = static, e.g. from a site map; stamped = local perception, must stay fresh), and
  ``on_scan`` a 2-D :class:`ScanInput`, converted as below. Both are merged into the planner input.
* Keys (``on_key``): a :class:`export.tasks.KeyPress`, a key name, or text such as ``"SUMMON 2"``,
  ``"SUMMON worker=3"``, ``"ACCOMPANY 4"`` (:func:`parse_key_text`).

**Laser scan -> obstacles** (:func:`scan_points`, :func:`points_to_obstacles`): beams whose range is
finite and within ``[range_min, min(range_max, ScanConfig.max_range)]`` become points at
``angle_min + i * angle_increment`` in the laser frame, moved to the robot frame by the laser's mounting
pose ``ScanConfig.sensor_pose`` and to the world frame by the odometry pose at the scan's stamp (the
points are static clutter, so they stay valid while the robot moves). At most ``max_points`` beams are
kept (a uniform stride over the valid beams). Consecutive kept points (beam order) closer than
``join_distance`` are joined into segments, which closes the gaps between beams on a surface so a
disc cannot slip through; every point in no segment becomes a circle of ``point_radius``. People
also appear in the scan and are then treated as static clutter as well (conservative; not filtered).

**Timing.** :meth:`NodeCore.tick` is called at the publish rate (the ROS node's timer, >= 10 Hz:
the Husky's diff-drive controller zeroes the wheels after ``cmd_vel_timeout`` 0.25-0.5 s without a
command, so publishing must never pause). A *decision* (tracker update, task step, ``Runtime.plan``)
runs when ``1 / decision_rate`` (default 10 Hz) has passed since the last one, when a key was
pressed, or right after a safe stop (so the robot recovers at the next tick); every other tick
republishes the last decision's command.

**Safety.** Every tick first checks the inputs: no odometry yet, odometry older than
``max_odom_age`` (default: the artifact's ``max_robot_age``), people input older than ``max_people_age``
(default: the artifact's ``max_workers_age``) *per source*: every camera on its own (the cameras of
``TrackerConfig.camera_ids``, which the ROS node sets to one per topic, or else each camera seen), so one
gone silent while another publishes is stale; a scan or stamped obstacles older than ``max_obstacle_age``:
a stamped input that has been seen must stay fresh; ``require_people`` / ``require_scan`` also demand one
before the first decision. Any of these, or any exception inside a decision (invalid or implausible input,
tracker or task error, a runtime bug), gives a safe stop: command ``(0, 0)`` with the reason, so the base
decelerates at its own limits. Every command is finally clamped to the artifact's kinematic bounds
(:func:`twist_bounds`; non-finite -> stop), so nothing outside them ever leaves.

**Clocks.** Each source's stamps must not go backwards (an older message is rejected). An input stamped
more than ``future_tolerance`` (0.05 s) after the tick's ``now`` is *dropped* at that tick (a safe stop
saying so; :meth:`NodeCore._resynchronise`), so one wrongly stamped message cannot block its source: its
next sane message is accepted again. The clock going back by at most ``clock_jitter`` (0.1 s) is held at
its last value; by more (a restarted bag or simulator) the core resets (task IDLE, tracks and inputs
dropped) and stops. Inputs are validated on arrival (:class:`export.errors.InvalidInput` naming the field):
non-numeric, non-finite or ragged values, detections beyond ``MAX_DETECTION_RANGE`` of the robot, upstream
tracks faster than ``MAX_PERSON_SPEED`` or sharing an id.

**Diagnostics** (:class:`NodeStatus`, :attr:`NodeCore.status`): the command, whether this tick
decided, safe stop / braking and the reason, the admissible candidate count, task state / status /
reason / target, input ages, counters and the last rejected input; ``as_dict()`` is JSON-ready for a
status topic.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Hashable
from dataclasses import dataclass, field, replace
from types import SimpleNamespace
from typing import Any

import numpy as np

from export.errors import InvalidInput, NodeConfigError, short_repr
from export.runtime import Runtime, load_artifact
from export.tasks import Key, KeyPress, SiteConfig, TaskConfig, TaskError, TaskManager, TaskState, parse_key
from export.tracking import CameraFrame, TrackedWorkers, TrackerConfig, TrackingError, WorkerTracker
from export.types import ObstaclesInput, RobotInput, WorkersInput, as_input, as_numeric, finite_number, seconds

__all__ = [
    "MIN_PUBLISH_RATE",
    "Twist",
    "STOP",
    "OdometryInput",
    "DetectionsInput",
    "PeopleInput",
    "ScanInput",
    "ScanConfig",
    "NodeConfig",
    "NodeStatus",
    "NodeCore",
    "scan_points",
    "points_to_obstacles",
    "merge_obstacles",
    "robot_to_world",
    "world_to_robot",
    "interpolate_pose",
    "command_to_twist",
    "twist_bounds",
    "clamp_twist",
    "parse_key_text",
]

MIN_PUBLISH_RATE = 10.0  # Hz: below this the Husky's cmd_vel_timeout (0.25-0.5 s) can fire between commands
FUTURE_TOLERANCE = 0.05  # s: inputs stamped later than now + this are dropped at the next tick (clock skew)
MAX_DETECTION_RANGE = 100.0  # m: a person detected farther from the robot is a sensor glitch (the frame is rejected)
MAX_PERSON_SPEED = 10.0  # m/s: an upstream track faster than this is a tracker glitch (the message is rejected)
CLOCK_JITTER = 0.1  # s: the clock going back by at most this is jitter (held), by more a restart (reset)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _finite(owner: str, name: str, value) -> float:
    return seconds(f"{owner}.{name}", value) if name == "stamp" else finite_number(f"{owner}.{name}", value)


def _points(owner: str, name: str, value, n: int | None = None) -> np.ndarray:
    a = as_numeric(f"{owner}.{name}", value)
    if a.size == 0:
        a = a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2 or (n is not None and a.shape[0] != n):
        want = f"({n if n is not None else 'n'}, 2)"
        raise InvalidInput(f"{owner}.{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInput(f"{owner}.{name} contains NaN or inf")
    return a


# ============================================================================================
# inputs and output
# ============================================================================================


@dataclass(frozen=True)
class Twist:
    """The command to publish: body-frame ``linear_x`` / ``linear_y`` [m/s] and ``angular_z`` [rad/s]."""

    linear_x: float = 0.0
    linear_y: float = 0.0
    angular_z: float = 0.0

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.linear_x, self.linear_y, self.angular_z)


STOP = Twist()


@dataclass(frozen=True)
class OdometryInput:
    """The robot's pose in the world frame and its body-frame twist (``v`` forward, ``omega`` yaw rate)."""

    stamp: float
    x: float
    y: float
    yaw: float
    v: float = 0.0
    v_lateral: float = 0.0
    omega: float = 0.0

    def __post_init__(self):
        for name in ("stamp", "x", "y", "yaw", "v", "v_lateral", "omega"):
            object.__setattr__(self, name, _finite("odometry", name, getattr(self, name)))
        object.__setattr__(self, "yaw", _wrap(self.yaw))

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])

    @property
    def world_velocity(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c * self.v - s * self.v_lateral, s * self.v + c * self.v_lateral])


@dataclass(frozen=True)
class DetectionsInput:
    """One camera's person detections at ``stamp``: ``positions (n, 2)`` in the ``frame`` ``"robot"``
    (x forward, y left; the tracker's convention) or ``"world"``; ``confidences (n,)`` (default 1:
    message types without a score), optional ``radii (n,)``."""

    stamp: float
    positions: Any
    camera_id: Hashable = 0
    frame: str = "robot"
    confidences: Any = None
    radii: Any = None

    def __post_init__(self):
        object.__setattr__(self, "stamp", _finite("detections", "stamp", self.stamp))
        pos = _points("detections", "positions", self.positions)
        object.__setattr__(self, "positions", pos)
        if not isinstance(self.frame, str) or self.frame not in ("robot", "world"):
            raise InvalidInput(f"detections.frame must be 'robot' or 'world', got {short_repr(self.frame)}")
        try:
            hash(self.camera_id)
        except TypeError:
            raise InvalidInput(f"detections.camera_id must be hashable, got {short_repr(self.camera_id)}") from None
        n = len(pos)
        conf = np.ones(n) if self.confidences is None else as_numeric("detections.confidences", self.confidences)
        if conf.size == 0:
            conf = conf.reshape(0)
        if conf.shape != (n,):
            raise InvalidInput(f"detections.confidences must have shape ({n},), got {conf.shape}")
        object.__setattr__(self, "confidences", conf)
        if self.radii is not None:
            radii = as_numeric("detections.radii", self.radii)
            if radii.size == 0:
                radii = radii.reshape(0)
            if radii.shape != (n,):
                raise InvalidInput(f"detections.radii must have shape ({n},), got {radii.shape}")
            object.__setattr__(self, "radii", radii)


@dataclass(frozen=True)
class PeopleInput:
    """Tracked people from an upstream tracker, world frame: ``ids (n,)``, ``positions (n, 2)``,
    ``velocities (n, 2)`` (default 0), ``radii (n,)`` (default ``NodeConfig.worker_radius``)."""

    stamp: float
    ids: Any
    positions: Any
    velocities: Any = None
    radii: Any = None

    def __post_init__(self):
        object.__setattr__(self, "stamp", _finite("people", "stamp", self.stamp))
        pos = _points("people", "positions", self.positions)
        n = len(pos)
        try:
            ids = np.asarray(self.ids).reshape(-1)
        except Exception:  # noqa: BLE001 - ragged or otherwise malformed
            ids = None
        if ids is not None and ids.size == 0:
            ids = np.zeros(0, np.int64)
        if ids is None or ids.shape != (n,) or not np.issubdtype(ids.dtype, np.integer):
            raise InvalidInput(f"people.ids must be {n} integers, got {short_repr(self.ids)}")
        unique, counts = np.unique(ids, return_counts=True)
        if np.any(counts > 1):
            raise InvalidInput(f"people.ids must be distinct: {unique[counts > 1].tolist()} repeated")
        vel = np.zeros((n, 2)) if self.velocities is None else _points("people", "velocities", self.velocities, n)
        fast = np.flatnonzero(np.linalg.norm(vel, axis=-1) > MAX_PERSON_SPEED)
        if len(fast):
            raise InvalidInput(f"people.velocities {fast.tolist()} exceed {MAX_PERSON_SPEED:g} m/s (implausible)")
        if not np.all(np.abs(pos) <= np.finfo(np.float32).max):
            raise InvalidInput("people.positions overflow float32")
        for name, value in (("positions", pos), ("ids", ids.astype(np.int64)), ("velocities", vel)):
            object.__setattr__(self, name, value)
        if self.radii is not None:
            radii = as_numeric("people.radii", self.radii).reshape(-1)
            if radii.shape != (n,) or not np.all(np.isfinite(radii)) or np.any(radii <= 0):
                raise InvalidInput(f"people.radii must be {n} finite values > 0, got {radii.tolist()}")
            object.__setattr__(self, "radii", radii)


@dataclass(frozen=True)
class ScanInput:
    """A 2-D laser scan (``sensor_msgs/LaserScan`` fields): beam ``i`` at ``angle_min + i * angle_increment``
    in the laser frame; ranges outside ``[range_min, range_max]`` or non-finite are no return."""

    stamp: float
    angle_min: float
    angle_increment: float
    ranges: Any
    range_min: float = 0.0
    range_max: float = math.inf

    def __post_init__(self):
        for name in ("stamp", "angle_min", "angle_increment", "range_min"):
            object.__setattr__(self, name, _finite("scan", name, getattr(self, name)))
        range_max = as_numeric("scan.range_max", self.range_max)
        if range_max.shape != () or math.isnan(range_max):
            raise InvalidInput(f"scan.range_max must be a number (inf: no limit), got {short_repr(self.range_max)}")
        object.__setattr__(self, "range_max", float(range_max))
        ranges = as_numeric("scan.ranges", self.ranges).reshape(-1)
        object.__setattr__(self, "ranges", ranges)  # NaN / inf allowed: they mean "no return"


@dataclass(frozen=True)
class ScanConfig:
    """Laser scan -> obstacle conversion (module docstring): the laser's pose ``(x, y, yaw)`` in the
    robot frame, the range crop, the beam budget, the segment join distance and the point radius."""

    sensor_pose: tuple = (0.0, 0.0, 0.0)
    max_range: float = 5.0
    max_points: int = 240
    join_distance: float = 0.3
    point_radius: float = 0.05

    def __post_init__(self):
        pose = tuple(float(v) for v in self.sensor_pose)
        if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
            raise NodeConfigError(
                f"ScanConfig.sensor_pose must be 3 finite numbers (x, y, yaw), got {self.sensor_pose!r}"
            )
        object.__setattr__(self, "sensor_pose", pose)
        for name in ("max_range", "join_distance", "point_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise NodeConfigError(f"ScanConfig.{name} must be > 0, got {v!r}")
        if not isinstance(self.max_points, int) or isinstance(self.max_points, bool) or self.max_points < 1:
            raise NodeConfigError(f"ScanConfig.max_points must be an integer >= 1, got {self.max_points!r}")


# ============================================================================================
# pure helpers
# ============================================================================================


def robot_to_world(points, pose) -> np.ndarray:
    """Points ``(n, 2)`` in the frame of ``pose = (x, y, yaw)`` -> the frame the pose is given in."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.asarray(points, np.float64).reshape(-1, 2)
    return np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]], axis=-1)


def world_to_robot(points, pose) -> np.ndarray:
    """The inverse of :func:`robot_to_world`."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, np.float64).reshape(-1, 2) - np.array([x, y])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)


def scan_points(scan: ScanInput, config: ScanConfig = ScanConfig()) -> np.ndarray:
    """The scan's returns as points ``(n, 2)`` in the **robot** frame, in beam order (module docstring)."""
    r = scan.ranges
    angles = scan.angle_min + scan.angle_increment * np.arange(len(r))
    hi = min(scan.range_max, config.max_range)
    with np.errstate(invalid="ignore"):
        valid = np.flatnonzero(np.isfinite(r) & (r >= scan.range_min) & (r <= hi))
    if len(valid) > config.max_points:
        valid = valid[:: math.ceil(len(valid) / config.max_points)]
    local = np.stack([r[valid] * np.cos(angles[valid]), r[valid] * np.sin(angles[valid])], axis=-1)
    return robot_to_world(local, config.sensor_pose)


def points_to_obstacles(points, join_distance: float = 0.3, point_radius: float = 0.05) -> ObstaclesInput:
    """Ordered points ``(n, 2)`` -> segments between consecutive points closer than ``join_distance``,
    circles of ``point_radius`` for the points in no segment."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    if len(p) == 0:
        return ObstaclesInput()
    gap = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    join = (gap > 1e-6) & (gap <= join_distance)
    segments = np.concatenate([p[:-1][join], p[1:][join]], axis=1)
    used = np.zeros(len(p), bool)
    used[:-1] |= join
    used[1:] |= join
    lone = p[~used]
    circles = np.concatenate([lone, np.full((len(lone), 1), point_radius)], axis=1)
    return ObstaclesInput(segments=segments, circles=circles)


def merge_obstacles(*parts: ObstaclesInput) -> ObstaclesInput:
    """One :class:`ObstaclesInput` holding every primitive of ``parts`` (``None`` entries skipped)."""
    parts = [p for p in parts if p is not None]
    if not parts:
        return ObstaclesInput()
    if len(parts) == 1:
        return parts[0]
    keys = ("segments", "boxes", "circles")
    return ObstaclesInput(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in keys})


def interpolate_pose(stamps, poses, stamp: float) -> np.ndarray:
    """The pose at ``stamp`` from sorted ``stamps (n,)`` and ``poses (n, 3)``: linear (yaw along the short
    arc) inside, the end pose outside."""
    i = bisect.bisect_left(stamps, stamp)
    if i == 0:
        return np.array(poses[0], np.float64)
    if i >= len(stamps):
        return np.array(poses[-1], np.float64)
    t0, t1 = stamps[i - 1], stamps[i]
    a = 0.0 if t1 <= t0 else (stamp - t0) / (t1 - t0)
    p0, p1 = np.asarray(poses[i - 1], np.float64), np.asarray(poses[i], np.float64)
    return np.array([p0[0] + a * (p1[0] - p0[0]), p0[1] + a * (p1[1] - p0[1]), _wrap(p0[2] + a * _wrap(p1[2] - p0[2]))])


def command_to_twist(command, kinematics: str, heading: float, time_step: float) -> Twist:
    """A runtime command -> a body-frame twist. ``unicycle``: ``(v, omega)`` as is; ``holonomic``:
    world ``(vx, vy)`` rotated into the body frame; ``rotate_then_move``: ``(v, rotation)`` with the
    rotation spread over the step (``omega = rotation / time_step``: a real base cannot turn instantly,
    and publishing the rotation itself as a rate is a unit error)."""
    a, b = float(command[0]), float(command[1])
    if kinematics == "unicycle":
        return Twist(a, 0.0, b)
    if kinematics == "holonomic":
        c, s = math.cos(heading), math.sin(heading)
        return Twist(c * a + s * b, -s * a + c * b, 0.0)
    if kinematics == "rotate_then_move":
        return Twist(a, 0.0, b / float(time_step))
    raise NodeConfigError(f"unknown kinematics {kinematics!r}")


def twist_bounds(runtime: Runtime) -> dict:
    """The command bounds of an artifact: ``v`` range, ``|linear|`` cap (holonomic), ``|omega|`` cap.

    Unicycle: ``v`` in ``[min(min_speed, 0), max(max_speed, 0)]`` (zero, the stop, is always allowed),
    ``|omega| <= max_omega``, no lateral speed. Holonomic: ``|(vx, vy)| <= v_pref``, no rotation.
    Rotate-then-move: ``v`` in ``[0, v_pref]``, ``|omega| <= (pi / 4) / time_step``.
    """
    c = runtime.config
    lim = c.limits
    if c.kinematics == "unicycle":
        return dict(
            v_min=min(float(lim["min_speed"]), 0.0),
            v_max=max(float(lim["max_speed"]), 0.0),
            lateral=0.0,
            speed=math.inf,
            omega=float(lim["max_omega"]),
        )
    if c.kinematics == "holonomic":
        v = float(c.robot_v_pref)
        return dict(v_min=-v, v_max=v, lateral=v, speed=v, omega=0.0)
    return dict(
        v_min=0.0, v_max=float(c.robot_v_pref), lateral=0.0, speed=math.inf, omega=(math.pi / 4) / float(c.time_step)
    )


def clamp_twist(twist: Twist, bounds: dict) -> tuple[Twist, bool]:
    """``twist`` inside ``bounds`` (:func:`twist_bounds`), and whether it had to change. Non-finite -> stop."""
    values = twist.as_tuple()
    if not all(math.isfinite(v) for v in values):
        return STOP, True
    x = min(max(values[0], bounds["v_min"]), bounds["v_max"])
    y = min(max(values[1], -bounds["lateral"]), bounds["lateral"])
    w = min(max(values[2], -bounds["omega"]), bounds["omega"])
    speed = math.hypot(x, y)
    if speed > bounds["speed"]:
        x, y = x * bounds["speed"] / speed, y * bounds["speed"] / speed
    out = Twist(x, y, w)
    return out, out.as_tuple() != values


def parse_key_text(text: str) -> KeyPress:
    """A keypad message -> :class:`KeyPress`: ``"SEND"``, ``"3"`` (zone 3), ``"SUMMON 2"`` / ``"SUMMON zone=2"``
    (to zone 2), ``"SUMMON worker=3"``, ``"ACCOMPANY 4"`` / ``"ACCOMPANY worker=4"``. Case-insensitive."""
    if not isinstance(text, str) or not text.strip():
        raise InvalidInput(f"key text must be a non-empty string, got {text!r}")
    name, *args = text.split()
    try:
        key = parse_key(name)
    except TaskError as error:
        raise InvalidInput(str(error)) from None
    zone = worker = None
    for arg in args:
        label, _, value = arg.rpartition("=")
        label = label.lower() or ("zone" if key is Key.SUMMON else "worker" if key is Key.ACCOMPANY else "")
        try:
            number = int(value)
        except ValueError:
            raise InvalidInput(f"key {text!r}: argument {arg!r} is not an integer") from None
        if label == "zone" and key is Key.SUMMON:
            zone = number
        elif label == "worker" and key in (Key.SUMMON, Key.ACCOMPANY):
            worker = number
        else:
            raise InvalidInput(
                f"key {text!r}: {key.value} takes no argument {arg!r} "
                "(SUMMON takes zone=N or worker=ID, ACCOMPANY worker=ID)"
            )
    return KeyPress(key, zone=zone, worker_id=worker)


# ============================================================================================
# the core
# ============================================================================================


@dataclass(frozen=True)
class NodeConfig:
    """Node settings (SI units; module docstring). Ages left ``None`` take the artifact's limits, which are
    also their ceilings (the runtime checks them again)."""

    decision_rate: float = 10.0
    publish_rate: float = 20.0  # the ROS node's timer; tick() itself never throttles
    max_odom_age: float | None = None
    max_people_age: float | None = None
    max_obstacle_age: float = 0.5
    require_people: bool = True
    require_scan: bool = False
    people_source: str = "detections"  # "detections" (tracker) | "tracks"
    worker_radius: float = 0.3  # tracked people without a radius
    odom_history: float = 2.0  # s of odometry kept to place stamped sensor data
    future_tolerance: float = FUTURE_TOLERANCE  # s: an input stamped later than now + this is dropped
    clock_jitter: float = CLOCK_JITTER  # s: a clock going back by at most this is held, by more resets the node
    tracker: TrackerConfig | None = None  # default: any camera id, the artifact's max_workers
    scan: ScanConfig = field(default_factory=ScanConfig)

    def __post_init__(self):
        for name in ("decision_rate", "publish_rate", "max_obstacle_age", "worker_radius", "odom_history"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise NodeConfigError(f"NodeConfig.{name} must be > 0, got {v!r}")
        for name in ("future_tolerance", "clock_jitter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v <= 1):
                raise NodeConfigError(f"NodeConfig.{name} must lie in [0, 1] s, got {v!r}")
        for name in ("max_odom_age", "max_people_age"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise NodeConfigError(f"NodeConfig.{name} must be > 0 or None, got {v!r}")
        if self.publish_rate < MIN_PUBLISH_RATE:
            raise NodeConfigError(
                f"NodeConfig.publish_rate must be >= {MIN_PUBLISH_RATE:g} Hz (the Husky's "
                f"cmd_vel_timeout is 0.25-0.5 s), got {self.publish_rate}"
            )
        if self.people_source not in ("detections", "tracks"):
            raise NodeConfigError(
                f"NodeConfig.people_source must be 'detections' or 'tracks', got {self.people_source!r}"
            )
        if self.tracker is not None and not isinstance(self.tracker, TrackerConfig):
            raise NodeConfigError(f"NodeConfig.tracker must be a TrackerConfig, got {type(self.tracker).__name__}")
        if not isinstance(self.scan, ScanConfig):
            raise NodeConfigError(f"NodeConfig.scan must be a ScanConfig, got {type(self.scan).__name__}")


@dataclass(frozen=True)
class NodeStatus:
    """What one tick did, for a status topic (``as_dict`` is JSON-ready)."""

    stamp: float | None
    command: Twist
    decided: bool
    safe_stop: bool
    braking: bool
    reason: str
    admissible_count: int
    num_candidates: int
    task_state: str
    task_status: str
    task_reason: str | None
    target_id: int | None
    goal: tuple | None
    num_workers: int
    num_obstacles: int
    odom_age: float | None
    people_age: float | None
    obstacle_age: float | None
    decisions: int
    safe_stops: int  # ticks that published a safe stop
    clamped: int  # published ticks whose command the final clamp changed (0 while odometry is within the limits)
    last_input_error: str | None
    ignored_keys: tuple = ()
    transitions: tuple = ()

    def as_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["command"] = dict(
            linear_x=self.command.linear_x, linear_y=self.command.linear_y, angular_z=self.command.angular_z
        )
        out["ignored_keys"] = [list(k) for k in self.ignored_keys]
        out["transitions"] = list(self.transitions)
        out["goal"] = None if self.goal is None else list(self.goal)
        return out


class NodeCore:
    """Runtime + task machine (+ tracker) behind a tick loop; see the module docstring. Not thread-safe:
    call every method from one thread (rclpy's default single-threaded executor does)."""

    def __init__(
        self,
        runtime: Runtime,
        site: SiteConfig,
        config: NodeConfig | None = None,
        task_config: TaskConfig | None = None,
    ):
        if not isinstance(runtime, Runtime):
            raise NodeConfigError(f"runtime must be an export.runtime.Runtime, got {type(runtime).__name__}")
        self.runtime = runtime
        self.config = config = config or NodeConfig()
        rc = runtime.config
        self.max_odom_age = self._age(config.max_odom_age, rc.max_robot_age, "max_odom_age", "max_robot_age")
        self.max_people_age = self._age(config.max_people_age, rc.max_workers_age, "max_people_age", "max_workers_age")
        self.period = 1.0 / config.decision_rate
        self.bounds = twist_bounds(runtime)
        self.tasks = TaskManager(site, task_config)
        self.tracker = None
        if config.people_source == "detections":
            tracker = config.tracker or TrackerConfig(camera_ids=None)
            future = max(tracker.future_tolerance, config.future_tolerance)  # the node drops what lies beyond
            self.tracker = WorkerTracker(replace(tracker, max_workers=rc.max_workers, future_tolerance=future))
        self.reset()

    @staticmethod
    def _age(value, ceiling, name, artifact_name) -> float:
        if value is None:
            return float(ceiling)
        if value > ceiling:
            raise NodeConfigError(
                f"NodeConfig.{name} {value} exceeds the artifact's {artifact_name} {ceiling} "
                "(the runtime would refuse the input)"
            )
        return float(value)

    @classmethod
    def from_artifact(
        cls, directory, site: SiteConfig, config: NodeConfig | None = None, task_config: TaskConfig | None = None
    ) -> NodeCore:
        return cls(load_artifact(directory), site, config, task_config)

    def reset(self) -> None:
        """Forget every input, the task and the tracks (the state of a freshly started node)."""
        self.tasks.reset()
        if self.tracker is not None:
            self.tracker.reset()
        self._odom: OdometryInput | None = None
        self._odom_stamps: list[float] = []
        self._odom_poses: list[np.ndarray] = []
        self._frames: dict = {}
        self._camera_stamps: dict = {}
        self._people: PeopleInput | None = None
        self._people_stamp: float | None = None
        self._scan: ObstaclesInput | None = None
        self._scan_stamp: float | None = None
        self._obstacles: ObstaclesInput | None = None
        self._obstacles_stamp: float | None = None
        self._last_tick: float | None = None
        self._last_decision: float | None = None
        self._force = False
        self._command = STOP
        self._decision: dict = dict(braking=True, safe_stop=True, reason="no decision yet", admissible_count=0)
        self._task_out = None
        self._workers_count = 0
        self._obstacle_count = 0
        self._decisions = 0
        self._safe_stops = 0
        self._clamped = 0
        self._input_error: str | None = None
        self.status = self._status(None, STOP, decided=False)

    # ------------------------------------------------------------------ inputs

    def _reject(self, what: str, error: Exception):
        self.record_rejected(what, error)
        raise InvalidInput(f"{what}: {error}") from None

    def record_rejected(self, what: str, error: Exception | str) -> None:
        """Show a rejected input on the status topic (``last_input_error``); the ROS adapter records here what
        fails before the core sees it (a malformed message)."""
        text = f"{what}: {error}"
        if self._input_error is None or not self._input_error.endswith(str(error)):
            self._input_error = text

    def on_odometry(self, odom: OdometryInput) -> None:
        """Store an odometry sample (stamps must not go backwards)."""
        if not isinstance(odom, OdometryInput):
            self._reject("odometry", TypeError(f"expected an OdometryInput, got {type(odom).__name__}"))
        if self._odom is not None and odom.stamp < self._odom.stamp:
            self._reject(
                "odometry", ValueError(f"stamp {odom.stamp:.3f} is older than the last {self._odom.stamp:.3f}")
            )
        self._odom = odom
        self._odom_stamps.append(odom.stamp)
        self._odom_poses.append(odom.pose)
        cut = bisect.bisect_left(self._odom_stamps, odom.stamp - self.config.odom_history)
        if cut > len(self._odom_stamps) // 2:  # amortised trimming
            del self._odom_stamps[:cut], self._odom_poses[:cut]

    def pose_at(self, stamp: float) -> np.ndarray:
        """The robot pose at ``stamp``: interpolated in the odometry history, extrapolated with the newest
        twist for at most ``max_odom_age`` past it."""
        if self._odom is None:
            raise InvalidInput("no odometry received yet: cannot place stamped sensor data")
        o = self._odom
        if stamp <= o.stamp:
            return interpolate_pose(self._odom_stamps, self._odom_poses, stamp)
        dt = min(stamp - o.stamp, self.max_odom_age)
        heading = o.yaw + 0.5 * o.omega * dt
        c, s = math.cos(heading), math.sin(heading)
        return np.array(
            [
                o.x + (c * o.v - s * o.v_lateral) * dt,
                o.y + (s * o.v + c * o.v_lateral) * dt,
                _wrap(o.yaw + o.omega * dt),
            ]
        )

    def on_detections(self, detections: DetectionsInput) -> None:
        """Buffer one camera's detections for the next decision (the newest frame per camera is kept)."""
        if self.tracker is None:
            self._reject("detections", ValueError("people_source is 'tracks': use on_people"))
        if not isinstance(detections, DetectionsInput):
            self._reject("detections", TypeError(f"expected a DetectionsInput, got {type(detections).__name__}"))
        d = detections
        cap = self.tracker.config.max_detections_per_camera
        if len(d.positions) > cap:
            self._reject(
                "detections", ValueError(f"{len(d.positions)} detections exceed max_detections_per_camera {cap}")
            )
        last = self._camera_stamps.get(d.camera_id)
        if last is not None and d.stamp < last:
            self._reject(
                "detections",
                ValueError(f"camera {d.camera_id!r} stamp {d.stamp:.3f} is older than its last {last:.3f}"),
            )
        try:
            pose = self.pose_at(d.stamp)
            positions = world_to_robot(d.positions, pose) if d.frame == "world" else d.positions
            far = np.flatnonzero(~(np.linalg.norm(positions, axis=-1) <= MAX_DETECTION_RANGE))
            if len(far):
                raise InvalidInput(
                    f"detections.positions {far.tolist()} lie beyond {MAX_DETECTION_RANGE:g} m of the robot"
                )
            frame = CameraFrame(d.camera_id, d.stamp, pose, positions, d.confidences, d.radii)
        except (InvalidInput, TrackingError) as error:
            self._reject("detections", error)
        self._frames[d.camera_id] = frame
        self._camera_stamps[d.camera_id] = d.stamp

    def on_people(self, people: PeopleInput) -> None:
        """Store the upstream tracker's people (``people_source="tracks"``)."""
        if self.tracker is not None:
            self._reject("people", ValueError("people_source is 'detections': use on_detections"))
        if not isinstance(people, PeopleInput):
            self._reject("people", TypeError(f"expected a PeopleInput, got {type(people).__name__}"))
        if self._people is not None and people.stamp < self._people.stamp:
            self._reject(
                "people", ValueError(f"stamp {people.stamp:.3f} is older than the last {self._people.stamp:.3f}")
            )
        self._people, self._people_stamp = people, people.stamp

    def on_scan(self, scan: ScanInput) -> None:
        """Convert a laser scan to world-frame obstacles (module docstring) and keep them until the next scan."""
        if not isinstance(scan, ScanInput):
            self._reject("scan", TypeError(f"expected a ScanInput, got {type(scan).__name__}"))
        try:
            world = robot_to_world(scan_points(scan, self.config.scan), self.pose_at(scan.stamp))
            obstacles = points_to_obstacles(world, self.config.scan.join_distance, self.config.scan.point_radius)
        except InvalidInput as error:
            self._reject("scan", error)
        self._scan, self._scan_stamp = obstacles, scan.stamp

    def on_obstacles(self, obstacles, stamp: float | None = None) -> None:
        """World-frame obstacles (an :class:`ObstaclesInput` or mapping): unstamped = static (a site map),
        stamped = local perception that must stay fresh."""
        try:
            obstacles = as_input(ObstaclesInput, obstacles, "obstacles")
            stamp = None if stamp is None else _finite("obstacles", "stamp", stamp)
        except InvalidInput as error:
            self._reject("obstacles", error)
        self._obstacles, self._obstacles_stamp = obstacles, stamp

    def on_key(self, key, zone: int | None = None, worker_id: int | None = None) -> None:
        """Queue a key press (a :class:`KeyPress`, :class:`Key`, name, digit or text for :func:`parse_key_text`)
        for the next decision, which then runs at the next tick."""
        for name, value in (("zone", zone), ("worker_id", worker_id)):
            if value is not None and (not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_))):
                self._reject("key", InvalidInput(f"{name} must be an integer, got {short_repr(value)}"))
        try:
            if isinstance(key, KeyPress):
                press = key
            elif isinstance(key, str) and zone is None and worker_id is None:
                press = parse_key_text(key)
            else:
                press = KeyPress(key, zone=zone, worker_id=worker_id)
        except (InvalidInput, TaskError) as error:
            self._reject("key", error)
        try:
            self.tasks.press(press.key, zone=press.zone, worker_id=press.worker_id)
        except (InvalidInput, TaskError) as error:
            self._reject("key", error)
        self._force = True

    # ------------------------------------------------------------------ the tick

    def people_stamps(self) -> dict:
        """The newest stamp of every people source: ``{"camera <id>": stamp}`` (detections, one per camera
        expected: ``TrackerConfig.camera_ids`` or, without them, each camera seen) or ``{"tracks": stamp}``;
        ``None`` for an expected camera not heard yet. Each source must stay fresh on its own: a camera gone
        silent while another publishes is stale."""
        if self.tracker is None:
            return {} if self._people_stamp is None else {"tracks": self._people_stamp}
        expected = self.tracker.config.camera_ids or ()
        cameras = list(expected) + [c for c in self._camera_stamps if c not in expected]
        return {f"camera {c!r}": self._camera_stamps.get(c) for c in cameras}

    def _resynchronise(self, now: float) -> str | None:
        """Drop every input stamped later than ``now + future_tolerance`` (a wrong clock at its source), so that
        the source's next sane message is accepted again (stamps must not go backwards per source); the reason,
        or ``None`` when nothing was dropped."""
        limit = now + self.config.future_tolerance
        dropped = []
        if self._odom is not None and self._odom.stamp > limit:
            dropped.append(("odometry", self._odom.stamp))
            self._odom, self._odom_stamps, self._odom_poses = None, [], []
        for camera, stamp in list(self._camera_stamps.items()):
            if stamp > limit:
                dropped.append((f"people input from camera {camera!r}", stamp))
                del self._camera_stamps[camera]
                self._frames.pop(camera, None)
        if self._people_stamp is not None and self._people_stamp > limit:
            dropped.append(("people input", self._people_stamp))
            self._people = self._people_stamp = None
        if self._scan_stamp is not None and self._scan_stamp > limit:
            dropped.append(("laser scan", self._scan_stamp))
            self._scan = self._scan_stamp = None
        if self._obstacles_stamp is not None and self._obstacles_stamp > limit:
            dropped.append(("obstacles input", self._obstacles_stamp))
            self._obstacles = self._obstacles_stamp = None
        if not dropped:
            return None
        reason = "; ".join(
            f"{what} stamped {stamp - now:.3f} s in the future (tolerance {self.config.future_tolerance:g} s): "
            "dropped, resynchronising"
            for what, stamp in dropped
        )
        self._input_error = reason
        return reason

    def _stale_reason(self, now: float) -> str | None:
        o = self._odom
        if o is None:
            return "no odometry received yet"
        age = now - o.stamp
        if age > self.max_odom_age:
            return f"stale odometry: {age:.3f} s old (limit {self.max_odom_age:g} s)"
        people = self.people_stamps()
        if self.config.require_people and all(stamp is None for stamp in people.values()):
            return "no people input received yet"
        checks = [
            (f"people input from {source}", stamp, self.max_people_age, self.config.require_people)
            for source, stamp in people.items()
        ]
        checks += [
            ("laser scan", self._scan_stamp, self.config.max_obstacle_age, self.config.require_scan),
            ("obstacles input", self._obstacles_stamp, self.config.max_obstacle_age, False),
        ]
        for what, stamp, limit, required in checks:
            if stamp is None:
                if required:
                    return f"no {what} received yet"
                continue
            age = now - stamp
            if age > limit:
                return f"stale {what}: {age:.3f} s old (limit {limit:g} s)"
        return None

    def tick(self, now: float) -> Twist:
        """The command to publish at ``now``: a new decision when one is due, else the last one again;
        a safe stop when an input is stale, stamped in the future (dropped: :meth:`_resynchronise`) or anything
        fails. The clock going back by at most ``clock_jitter`` is held at its last value; by more, the node
        resets. Never raises for input problems."""
        try:
            now = seconds("now", now)
        except InvalidInput:
            return self._publish(
                self._last_tick, STOP, False, safe_stop=True, reason=f"non-finite clock {short_repr(now)}"
            )
        if self._last_tick is not None and now < self._last_tick:
            back = self._last_tick - now
            if back > self.config.clock_jitter:
                self.reset()
                self._last_tick = now
                return self._publish(
                    now, STOP, False, safe_stop=True, reason=f"clock jumped back {back:.3f} s: node state reset"
                )
            now = self._last_tick  # jitter: time stands still
        self._last_tick = now
        stale = self._resynchronise(now) or self._stale_reason(now)
        if stale is not None:
            self._force = True  # decide at once when the inputs are back
            self._command = STOP
            return self._publish(now, STOP, False, safe_stop=True, reason=stale)
        due = self._force or self._last_decision is None or now - self._last_decision >= self.period - 1e-9
        if not due:
            return self._publish(now, self._command, False)
        self._decide(now)
        return self._publish(now, self._command, True)

    def _decide(self, now: float) -> None:
        self._last_decision, self._force = now, False
        self._decisions += 1
        try:
            view, workers = self._workers(now)
            o = self._odom
            out = self.tasks.step(now, o.pose, view)
            self._task_out = out
            goal = out.goal
            robot = RobotInput(
                position=(o.x, o.y),
                goal=(o.x, o.y) if goal is None else goal.position,
                velocity=o.world_velocity,
                heading=o.yaw,
                omega=o.omega,
                stamp=o.stamp,
                speed=o.v if self.runtime.config.kinematics == "unicycle" else None,
            )
            obstacles = merge_obstacles(self._obstacles, self._scan)
            self._obstacle_count = obstacles.count
            accompany = goal is not None and goal.kind == "accompany"
            plan = self.runtime.plan(
                robot,
                workers,
                obstacles,
                now=now,
                brake_at_goal=not accompany,
                goal_velocity=goal.velocity if accompany else None,
            )
            c = self.runtime.config
            self._command = command_to_twist(plan.command, c.kinematics, o.yaw, c.time_step)
            reason = plan.reason if goal is not None else f"holding in {out.state.value}: no goal (brake)"
            self._decision = dict(
                braking=plan.braking or goal is None,
                safe_stop=False,
                reason=reason,
                admissible_count=plan.admissible_count,
            )
        except Exception as error:  # noqa: BLE001 - any failure inside a decision must stop the robot, not the node
            self._command = STOP
            self._force = True
            self._decision = dict(
                braking=True, safe_stop=True, reason=f"safe stop: {type(error).__name__}: {error}", admissible_count=0
            )

    def _workers(self, now: float):
        """``(view for the task machine, WorkersInput for the runtime)`` at ``now``."""
        max_workers = self.runtime.config.max_workers
        if self.tracker is not None:
            frames = list(self._frames.values())
            self._frames = {}
            tracked: TrackedWorkers = self.tracker.update(frames, now)
            self._workers_count = tracked.count
            return tracked, WorkersInput(**tracked.planner_workers())
        p = self._people
        if p is None:
            self._workers_count = 0
            return None, WorkersInput.empty()
        dt = max(now - p.stamp, 0.0)
        positions = p.positions + p.velocities * dt
        radii = np.full(len(positions), self.config.worker_radius) if p.radii is None else p.radii
        order = np.argsort(np.linalg.norm(positions - np.array([self._odom.x, self._odom.y]), axis=1), kind="stable")[
            :max_workers
        ]
        view = SimpleNamespace(
            ids=p.ids[order],
            positions=positions[order],
            velocities=p.velocities[order],
            mask=np.ones(len(order), bool),
            time_since_update=np.full(len(order), dt),
        )
        self._workers_count = len(order)
        return view, WorkersInput(
            positions=positions[order], velocities=p.velocities[order], radii=radii[order], stamp=p.stamp
        )

    def _publish(self, now, command: Twist, decided: bool, safe_stop: bool = False, reason: str = "") -> Twist:
        out, changed = clamp_twist(command, self.bounds)
        self._clamped += int(changed)
        if safe_stop:
            self._safe_stops += 1
        self.status = self._status(now, out, decided, safe_stop=safe_stop, reason=reason)
        return out

    def _status(self, now, command: Twist, decided: bool, safe_stop: bool = False, reason: str = "") -> NodeStatus:
        d = self._decision
        if not safe_stop:
            safe_stop, reason = d["safe_stop"], d["reason"]
        out = self._task_out
        goal = None if out is None or out.goal is None else (float(out.goal.position[0]), float(out.goal.position[1]))
        age = lambda stamp: None if now is None or stamp is None else now - stamp  # noqa: E731
        scan_age, obstacles_age = age(self._scan_stamp), age(self._obstacles_stamp)
        people = [stamp for stamp in self.people_stamps().values() if stamp is not None]  # the oldest source counts
        ages = [a for a in (scan_age, obstacles_age) if a is not None]
        return NodeStatus(
            stamp=now,
            command=command,
            decided=decided,
            safe_stop=bool(safe_stop),
            braking=bool(safe_stop or d["braking"]),
            reason=reason,
            admissible_count=0 if safe_stop else int(d["admissible_count"]),
            num_candidates=int(self.runtime.num_candidates),
            task_state=self.tasks.state.value,
            task_status=out.status if out is not None else TaskState.IDLE.value,
            task_reason=out.reason if out is not None else None,
            target_id=out.target_id if out is not None else None,
            goal=goal,
            num_workers=self._workers_count,
            num_obstacles=self._obstacle_count,
            odom_age=age(None if self._odom is None else self._odom.stamp),
            people_age=age(min(people)) if people else None,
            obstacle_age=max(ages) if ages else None,
            decisions=self._decisions,
            safe_stops=self._safe_stops,
            clamped=self._clamped,
            last_input_error=self._input_error,
            ignored_keys=tuple(out.ignored) if out is not None and decided else (),
            transitions=tuple(out.transitions) if out is not None and decided else (),
        )
