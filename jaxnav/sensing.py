"""The rover's perception model: what the planner sees of the workers, of itself and of clutter.

The world keeps the truth; the planner gets :func:`sense`'s estimate. Pure JAX, fixed shapes,
vmappable over environments; every parameter is traced (:class:`SensorParams`), the padded sizes
(cameras, workers, latency buffer) are static.

**Cameras.** The paper's rover detects workers with YOLOv7 on two Intel RealSense D435i RGB-D
cameras "installed on the sides", tilted up 15 degrees, fused by clustering and tracked (MOT). The
paper gives neither their mounting yaw nor a range. Defaults here (all configurable):

* half-FoV 34.7 deg per camera: the D435's *colour* stream is 69.4 x 42.5 deg (FRAMOS D435e
  manual, Sec. 3.4, colour sensor OV2740). Detection runs on the colour image, so the colour
  FoV and not the wider depth FoV (87 x 58 deg, Intel's datasheet) bounds where a worker can be
  detected. Set ``camera_half_fov`` to ``radians(43.5)`` to model the depth FoV instead.
* yaw +-30 deg: the two wedges then cover -64.7..+64.7 deg (129.4 deg in all) with a 9.4 deg
  overlap straight ahead, where the paper's cross-camera clustering needs both views. (Two
  87-deg cameras at +-60 deg would leave a 33-deg blind wedge straight ahead; with 87-deg
  wedges, yaws up to +-43.5 deg keep the front covered.) This is a proposal, not the paper's.
* range 6 m (proposal; stereo depth error grows with the square of range, and the Husky
  costmap's ``obstacle_range`` is 5.5 m, ``reference/socnav-metrics-dwa-deploy.md``).

A worker is in a camera's view when any part of its disc is: the bearing of its centre is within
``half_fov + asin(radius / distance)`` of the camera axis and its near edge within range
(``distance - radius <= max_range``, centre ``>= min_range``). Cameras sit at the robot centre
(their ~0.3 m offsets are ignored). **Occlusion** (optional): pass the *tall* clutter as
``occluders``; a worker is hidden when the rays from the robot centre to its centre and to both
sides of its disc (``+-0.9 radius``, perpendicular to the line of sight) all touch clutter
(``geometry.segment_distance <= 0``). Low clutter (tools, cables) must not be passed: it does not
hide a standing worker from a camera tilted up 15 deg.

**Detections.** Visible workers are dropped independently with ``dropout_prob``; the kept ones
are measured in the robot's *true* body frame with isotropic Gaussian position noise
(``position_noise_std + position_noise_per_meter * range``), velocity noise and radius noise, and
expressed in the map frame through the robot's *estimated* pose, as a real tracker would: a pose
error shifts the workers with the robot, so their robot-relative geometry stays right while the
map (clutter, goals) appears shifted. **Latency**: detections go through a ring buffer of
``max_latency + 1`` slots; the planner sees the detection made ``latency_steps`` steps ago (none
during the first ``latency_steps`` steps). Rows that are not detected have ``mask == False`` and
all values zero.

**Pose estimate.** ``estimate = truth + bias + white noise``; the bias (x, y, heading) is a random
walk with per-step increments ``pose_drift_std`` / ``heading_drift_std`` (it starts at zero: a
fresh localisation), so the error grows like ``sqrt(steps)``: the slow drift that ended the
paper's test in a sparsely mapped area. The estimated world-frame velocity is the true one rotated
by the heading error; speed and omega (wheel odometry) are exact.

**Clutter observation: nearest obstacle points as static entities.** :func:`nearest_clutter_entities`
takes, for every valid clutter primitive, its closest point to the robot, keeps those within
``max_range`` and returns the ``k`` nearest as an :class:`ObservableAgents` set: a small disc of
``entity_radius`` tangent to the obstacle surface at that point (centre pushed into the obstacle,
so the disc's gap to the robot is the robot's true clearance to that primitive), zero velocity.
Why this and not a local distance patch: (1) the SARL value network is an attention network over a
*set* of entities with a shared per-entity MLP; obstacle points in the humans' 13-feature layout
(position, zero velocity, radius) go through the same pipeline, and the attention learns to weigh
clutter against workers, with no new network branch (a patch needs a CNN and a second input
path); (2) it is exact and resolution-free (the 8 cm low obstacles do not need a 5 cm raster),
O(primitives) per step, and trivial to reproduce in the numpy onboard runtime; (3) fixed ``k``
keeps shapes static. Limitation: one point per primitive, so a long wall shows up as its single
closest point; the DWA layer checks clutter exactly, and layouts can split long walls into pieces.
Call it with the *estimated* robot position: the clutter comes from the map, so localisation error
moves it relative to the robot.
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav import geometry, ranking
from jaxnav.types import Array, ObservableAgents, RobotState

_COLOUR_HALF_FOV = float(np.deg2rad(69.4 / 2))


@struct.dataclass
class SensorParams:
    """Traced sensing parameters. Angles in radians, distances in m; drift increments are per step.

    The camera geometry defaults are explained in the module docstring. The noise, dropout,
    latency and drift defaults are proposals (the paper reports none): a 5 cm + 2 %-of-range
    detection error, 5 % missed detections, one step (0.25 s) of tracking latency, and a pose bias
    whose rms grows as 7 mm * sqrt(steps) (about 0.14 m after 100 s at dt = 0.25 s). The curriculum
    is expected to move them; :func:`perfect_sensor_params` is the noise-free end.
    """

    camera_yaw: Array = struct.field(default_factory=lambda: jnp.deg2rad(jnp.array([30.0, -30.0], jnp.float32)))
    camera_half_fov: Array = struct.field(default_factory=lambda: jnp.full(2, _COLOUR_HALF_FOV, jnp.float32))
    camera_max_range: Array = struct.field(default_factory=lambda: jnp.full(2, 6.0, jnp.float32))
    min_range: Array = 0.0
    position_noise_std: Array = 0.05
    position_noise_per_meter: Array = 0.02
    velocity_noise_std: Array = 0.1
    radius_noise_std: Array = 0.0
    dropout_prob: Array = 0.05
    latency_steps: Array = 1  # int; clipped to the buffer's max_latency
    pose_noise_std: Array = 0.02  # white noise on the position estimate
    heading_noise_std: Array = 0.01
    pose_drift_std: Array = 0.005  # random-walk increment of the position bias per step
    heading_drift_std: Array = 0.001
    track_coast_time: Array = 1.5  # s a worker stays tracked after its last detection (the runtime tracker's)


def perfect_sensor_params(num_cameras: int = 2) -> SensorParams:
    """Omniscient sensing: full 360 deg view, unlimited range, no noise, dropout, latency or drift."""
    return SensorParams(
        camera_yaw=jnp.zeros(num_cameras, jnp.float32),
        camera_half_fov=jnp.full(num_cameras, np.pi, jnp.float32),
        camera_max_range=jnp.full(num_cameras, 1e6, jnp.float32),
        min_range=jnp.float32(0.0),
        position_noise_std=jnp.float32(0.0),
        position_noise_per_meter=jnp.float32(0.0),
        velocity_noise_std=jnp.float32(0.0),
        radius_noise_std=jnp.float32(0.0),
        dropout_prob=jnp.float32(0.0),
        latency_steps=jnp.int32(0),
        pose_noise_std=jnp.float32(0.0),
        heading_noise_std=jnp.float32(0.0),
        pose_drift_std=jnp.float32(0.0),
        heading_drift_std=jnp.float32(0.0),
        track_coast_time=jnp.float32(0.0),
    )


def make_sensor_params(**overrides) -> SensorParams:
    """Defaults with ``overrides``, validated on the host, cast to float32 (latency to int32)."""
    overrides = {k: np.asarray(v, np.float32) if isinstance(v, (list, tuple)) else v for k, v in overrides.items()}
    params = SensorParams().replace(**overrides)
    validate_sensor_params(params)
    params = jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), params)
    return params.replace(latency_steps=jnp.round(params.latency_steps).astype(jnp.int32))


def validate_sensor_params(params: SensorParams, max_latency: int | None = None) -> None:
    """Raise ``ValueError`` naming the first invalid parameter (host side)."""
    arrays = {name: np.asarray(getattr(params, name), np.float64) for name in params.__dataclass_fields__}
    for name, value in arrays.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"sensor parameter {name} must be finite, got {value}")
    shapes = {arrays[n].shape[-1:] for n in ("camera_yaw", "camera_half_fov", "camera_max_range")}
    if len(shapes) != 1 or arrays["camera_yaw"].ndim == 0:
        raise ValueError("camera_yaw, camera_half_fov and camera_max_range need one entry per camera")
    if np.any(arrays["camera_half_fov"] < 0) or np.any(arrays["camera_half_fov"] > np.pi):
        raise ValueError(f"camera_half_fov must be in [0, pi], got {arrays['camera_half_fov']}")
    for name in (
        "camera_max_range",
        "min_range",
        "position_noise_std",
        "position_noise_per_meter",
        "velocity_noise_std",
        "radius_noise_std",
        "pose_noise_std",
        "heading_noise_std",
        "pose_drift_std",
        "heading_drift_std",
        "latency_steps",
        "track_coast_time",
    ):
        if np.any(arrays[name] < 0):
            raise ValueError(f"sensor parameter {name} must be >= 0, got {arrays[name]}")
    if np.any(arrays["dropout_prob"] < 0) or np.any(arrays["dropout_prob"] > 1):
        raise ValueError(f"dropout_prob must be in [0, 1], got {arrays['dropout_prob']}")
    latency = arrays["latency_steps"]
    if np.any(latency != np.round(latency)):
        raise ValueError(f"latency_steps must be an integer, got {latency}")
    if max_latency is not None and np.any(latency > max_latency):
        raise ValueError(f"latency_steps {latency} exceeds the sensor buffer's max_latency {max_latency}")


# ------------------------------------------------------------------------------------------------
# field of view


def _wrap(angle):
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def in_field_of_view(robot_position, robot_heading, positions, radii, params: SensorParams) -> Array:
    """``(N,)`` bool: some part of each disc lies inside some camera's wedge and range."""
    rel = positions - robot_position
    dist = geometry.norm2(rel)
    bearing = jnp.arctan2(rel[:, 1], rel[:, 0]) - robot_heading
    # angular half-extent of the disc; a disc covering the robot centre is seen in every direction
    half_extent = jnp.where(dist > radii, jnp.arcsin(jnp.clip(radii / jnp.maximum(dist, 1e-9), 0.0, 1.0)), jnp.pi)
    off_axis = jnp.abs(_wrap(bearing[:, None] - params.camera_yaw[None, :]))  # (N, C)
    in_wedge = off_axis <= params.camera_half_fov[None, :] + half_extent[:, None]
    in_range = ((dist - radii)[:, None] <= params.camera_max_range[None, :]) & (dist >= params.min_range)[:, None]
    seen = in_wedge & in_range
    return functools.reduce(operator.or_, [seen[:, c] for c in range(seen.shape[-1])], jnp.zeros(seen.shape[0], bool))


def line_of_sight(robot_position, positions, radii, occluders: geometry.Clutter) -> Array:
    """``(N,)`` bool: a ray from the robot centre reaches the disc's centre or one of its sides."""
    rel = positions - robot_position
    dist = geometry.norm2(rel, keepdims=True)
    perp = jnp.stack([-rel[:, 1], rel[:, 0]], -1) / jnp.maximum(dist, 1e-9)
    targets = jnp.stack(
        [positions, positions + 0.9 * radii[:, None] * perp, positions - 0.9 * radii[:, None] * perp], axis=1
    )  # (N, 3, 2)
    clear = jax.vmap(jax.vmap(lambda t: ~geometry.segment_blocked(occluders, robot_position, t)))(targets)
    return clear[:, 0] | clear[:, 1] | clear[:, 2]  # not jnp.any over a length-3 axis: slow on XLA's CPU backend


def visible(robot_position, robot_heading, positions, radii, params: SensorParams, occluders=None) -> Array:
    """``(N,)`` bool: workers inside the cameras' field of view (and, given ``occluders`` — the
    tall clutter — not hidden behind it). Padding masks are the caller's to apply."""
    robot_position = jnp.asarray(robot_position, jnp.float32)
    seen = in_field_of_view(robot_position, robot_heading, positions, radii, params)
    if occluders is not None:
        seen = seen & line_of_sight(robot_position, positions, radii, occluders)
    return seen


# ------------------------------------------------------------------------------------------------
# sensor state and the sensing step


@struct.dataclass
class SensorState:
    """Ring buffer of past detections ``(L, N, ...)`` (L = max_latency + 1) and the pose bias."""

    position: Array  # (L, N, 2) detections in the (estimated) map frame
    velocity: Array  # (L, N, 2)
    radius: Array  # (L, N)
    mask: Array  # (L, N) bool
    step: Array  # () int32 number of sense calls so far
    pose_bias: Array  # (3,) x, y, heading drift of the pose estimate
    # the tracks the planner sees (:func:`sense` with ``dt``): the last detection of each worker, coasted
    track_position: Array = None  # (N, 2)
    track_velocity: Array = None  # (N, 2)
    track_radius: Array = None  # (N,)
    track_age: Array = None  # (N,) s since the last detection; inf = no track

    @property
    def max_latency(self) -> int:
        return self.mask.shape[-2] - 1


def init_sensor(max_workers: int, max_latency: int = 4) -> SensorState:
    """Empty buffer (nothing detected yet) and zero pose bias. Both sizes are static."""
    slots, n = int(max_latency) + 1, int(max_workers)
    if slots < 1 or n < 0:
        raise ValueError(f"need max_latency >= 0 and max_workers >= 0, got {max_latency}, {max_workers}")
    return SensorState(
        position=jnp.zeros((slots, n, 2), jnp.float32),
        velocity=jnp.zeros((slots, n, 2), jnp.float32),
        radius=jnp.zeros((slots, n), jnp.float32),
        mask=jnp.zeros((slots, n), bool),
        step=jnp.int32(0),
        pose_bias=jnp.zeros(3, jnp.float32),
        track_position=jnp.zeros((n, 2), jnp.float32),
        track_velocity=jnp.zeros((n, 2), jnp.float32),
        track_radius=jnp.zeros(n, jnp.float32),
        track_age=jnp.full(n, jnp.inf, jnp.float32),
    )


def _rotate(v, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def estimate_robot(key, true_robot: RobotState, pose_bias, params: SensorParams, normals=None) -> RobotState:
    """The robot state the planner believes: ``truth + bias + white noise`` on (x, y, heading).

    ``normals``: optional 3 standard normals to use instead of drawing from ``key``.
    """
    z = jax.random.normal(key, (3,)) if normals is None else normals
    position = true_robot.position + pose_bias[:2] + params.pose_noise_std * z[:2]
    heading_error = pose_bias[2] + params.heading_noise_std * z[2]
    # not wrapped (like the simulator's heading), so zero error reproduces the truth bit for bit
    return true_robot.replace(
        position=position,
        heading=true_robot.heading + heading_error,
        velocity=_rotate(true_robot.velocity, heading_error),
    )


def sense(
    key,
    sensor_state: SensorState,
    true_robot: RobotState,
    true_workers: ObservableAgents,
    params: SensorParams,
    occluders: geometry.Clutter | None = None,
    dt=None,
):
    """One perception step. Returns ``(sensor_state, estimated_robot, observed_workers)``.

    ``observed_workers`` has the same padded size as ``true_workers``; undetected rows (padding,
    out of view, occluded, dropped, or still inside the latency window) have ``mask == False``
    and zero values. The inputs are not modified (the world keeps the truth).

    With ``dt`` (s between calls) the workers are *tracked* as the rover's tracker does
    (:mod:`export.tracking`): a detection is reported at the present (moved on at its velocity for its
    latency), and a worker not detected in this call keeps its last track, moved on at its velocity, until
    ``track_coast_time`` s after that detection was made. A worker who leaves the cameras' view at the robot's
    side is then still there for the planner when the robot turns towards it.
    """
    n = true_workers.position.shape[0]
    k_normal, k_drop = jax.random.split(key)
    z = jax.random.normal(k_normal, (6 + 5 * n,))  # one draw for every Gaussian (cheap to compile)
    z_pos, z_vel, z_rad = z[6 : 6 + 2 * n].reshape(n, 2), z[6 + 2 * n : 6 + 4 * n].reshape(n, 2), z[6 + 4 * n :]
    drift = jnp.stack([params.pose_drift_std, params.pose_drift_std, params.heading_drift_std])
    bias = sensor_state.pose_bias + drift * z[:3]
    estimated = estimate_robot(None, true_robot, bias, params, normals=z[3:6])

    detected = true_workers.mask & visible(
        true_robot.position, true_robot.heading, true_workers.position, true_workers.radius, params, occluders
    )
    detected = detected & (jax.random.uniform(k_drop, (n,)) >= params.dropout_prob)
    # measured in the true body frame, reported through the estimated pose:
    # p_obs = x_est + R(h_est) R(-h) (p - x) + noise, written so that zero error is exact
    rel = true_workers.position - true_robot.position
    distance = geometry.norm2(rel)
    heading_error = estimated.heading - true_robot.heading
    noise_std = params.position_noise_std + params.position_noise_per_meter * distance
    position = (
        true_workers.position
        + (estimated.position - true_robot.position)
        + (_rotate(rel, heading_error) - rel)
        + noise_std[:, None] * z_pos
    )  # isotropic: same in any frame
    velocity = _rotate(true_workers.velocity, heading_error) + params.velocity_noise_std * z_vel
    radius = jnp.maximum(true_workers.radius + params.radius_noise_std * z_rad, 0.05)
    radius = jnp.where(params.radius_noise_std > 0, radius, true_workers.radius)
    fresh = ObservableAgents(
        position=jnp.where(detected[:, None], position, 0.0),
        velocity=jnp.where(detected[:, None], velocity, 0.0),
        radius=jnp.where(detected, radius, 0.0),
        mask=detected,
    )

    slots = sensor_state.mask.shape[0]
    latency = jnp.clip(jnp.asarray(params.latency_steps, jnp.int32), 0, slots - 1)
    write = sensor_state.step % slots
    read = (sensor_state.step - latency) % slots
    buffer = sensor_state.replace(
        position=sensor_state.position.at[write].set(fresh.position),
        velocity=sensor_state.velocity.at[write].set(fresh.velocity),
        radius=sensor_state.radius.at[write].set(fresh.radius),
        mask=sensor_state.mask.at[write].set(fresh.mask),
        step=sensor_state.step + 1,
        pose_bias=bias,
    )
    observed = ObservableAgents(
        position=buffer.position[read],
        velocity=buffer.velocity[read],
        radius=buffer.radius[read],
        mask=buffer.mask[read],
    )
    if dt is None:
        return buffer, estimated, observed
    seen = observed.mask
    # a tracker reports its tracks at the present: a detection ``latency`` steps old is moved on at its velocity
    present = observed.position + (latency * dt) * observed.velocity
    age = jnp.where(seen, latency * dt, sensor_state.track_age + dt)
    position = jnp.where(seen[:, None], present, sensor_state.track_position + dt * sensor_state.track_velocity)
    velocity = jnp.where(seen[:, None], observed.velocity, sensor_state.track_velocity)
    radius = jnp.where(seen, observed.radius, sensor_state.track_radius)
    alive = true_workers.mask & (age <= params.track_coast_time + 1e-6)
    buffer = buffer.replace(track_position=position, track_velocity=velocity, track_radius=radius, track_age=age)
    tracked = ObservableAgents(
        position=jnp.where(alive[:, None], position, 0.0),
        velocity=jnp.where(alive[:, None], velocity, 0.0),
        radius=jnp.where(alive, radius, 0.0),
        mask=alive,
    )
    return buffer, estimated, tracked


# ------------------------------------------------------------------------------------------------
# clutter as static entities


def _unit(v, fallback):
    norm = geometry.norm2(v, keepdims=True)
    ok = norm > 1e-9
    return jnp.where(ok, v / jnp.where(ok, norm, 1.0), fallback)


def _segment_nearest(point, start, end):
    """Closest points ``(S, 2)`` and normals ``(S, 2)`` (away from the segment; its left side when the point
    lies on it) of segments ``start``-``end`` to ``point``."""
    closest, along = _segment_closest(point, start, end)
    left = _unit(jnp.stack([-along[:, 1], along[:, 0]], -1), jnp.array([0.0, 1.0]))
    return closest, _unit(point - closest, left)


def _segment_closest(point, start, end):
    along = end - start
    t = jnp.clip(geometry.dot2(point - start, along) / jnp.maximum(geometry.dot2(along, along), 1e-12), 0.0, 1.0)
    return start + t[:, None] * along, along


def _segment_distance(point, start, end):
    return geometry.norm2(point - _segment_closest(point, start, end)[0])


def _box_nearest(point, center, half_extent, angle):
    """:func:`_segment_nearest` for oriented boxes (from inside, the nearest face)."""
    half = jnp.maximum(half_extent, 1e-6)
    local = _rotate(point - center, -angle)
    outside = (jnp.abs(local[:, 0]) > half[:, 0]) | (jnp.abs(local[:, 1]) > half[:, 1])
    clamped = jnp.clip(local, -half, half)
    depth = half - jnp.abs(local)  # distance to each face pair from inside
    face_x = depth[:, 0] <= depth[:, 1]
    sign = jnp.where(local >= 0, 1.0, -1.0)
    inner = jnp.where(
        face_x[:, None],
        jnp.stack([sign[:, 0] * half[:, 0], local[:, 1]], -1),
        jnp.stack([local[:, 0], sign[:, 1] * half[:, 1]], -1),
    )
    face_normal = jnp.where(
        face_x[:, None],
        jnp.stack([sign[:, 0], jnp.zeros_like(sign[:, 0])], -1),
        jnp.stack([jnp.zeros_like(sign[:, 1]), sign[:, 1]], -1),
    )
    closest = center + _rotate(jnp.where(outside[:, None], clamped, inner), angle)
    normal = jnp.where(
        outside[:, None], _unit(point - closest, _rotate(face_normal, angle)), _rotate(face_normal, angle)
    )
    return closest, normal


def _box_distance(point, center, half_extent, angle):
    return geometry.point_box_signed_distance(point, center, jnp.maximum(half_extent, 1e-6), angle)


def _circle_nearest(point, center, radius):
    """:func:`_segment_nearest` for circles (signed distances)."""
    normal = _unit(point - center, jnp.array([1.0, 0.0]))
    return center + radius[:, None] * normal, normal


def _circle_distance(point, center, radius):
    return geometry.norm2(point - center) - radius


def _primitive_groups(clutter: geometry.Clutter):
    """``(nearest-point function, signed-distance function, its primitive arrays, mask)`` per group, in the
    order segments, boxes, circles (both functions take ``(point, *arrays)``)."""
    c = clutter
    return (
        (_segment_nearest, _segment_distance, (c.segment_start, c.segment_end), c.segment_mask),
        (_box_nearest, _box_distance, (c.box_center, c.box_half_extent, c.box_angle), c.box_mask),
        (_circle_nearest, _circle_distance, (c.circle_center, c.circle_radius), c.circle_mask),
    )


def clutter_nearest_points(clutter: geometry.Clutter, point):
    """Closest surface point of every primitive to ``point``.

    Returns ``(points (P, 2), signed distances (P,), outward normals (P, 2), valid (P,))`` over
    ``P = S + B + C`` slots in the order segments, boxes, circles; distances are negative inside a
    box or circle (segments have no inside). Masked slots are valid == False (their values are
    finite but meaningless).
    """
    point = jnp.asarray(point, jnp.float32)
    groups = _primitive_groups(clutter)
    points, normals = zip(*(nearest(point, *arrays) for nearest, _, arrays, _ in groups))
    return (
        jnp.concatenate(points),
        _clutter_distances(groups, point),
        jnp.concatenate(normals),
        jnp.concatenate([mask for *_, mask in groups]),
    )


def _clutter_distances(groups, point):
    """The signed distances ``(P,)`` of :func:`clutter_nearest_points` alone, over :func:`_primitive_groups`."""
    return jnp.concatenate([distance(point, *arrays) for _, distance, arrays, _ in groups])


def nearest_clutter_entities(
    clutter: geometry.Clutter, robot_position, k: int, max_range, entity_radius=0.05
) -> ObservableAgents:
    """The ``k`` nearest clutter primitives within ``max_range`` as static disc entities.

    Each entity is a disc of ``entity_radius`` tangent to its primitive's surface at the closest
    point (its centre ``entity_radius`` inside the obstacle), zero velocity, nearest first. Its
    centre distance minus ``entity_radius`` equals the robot centre's clearance to the primitive.
    Missing rows (fewer primitives in range than ``k``) have ``mask == False`` and zero values.
    ``k`` is static.
    """
    k = int(k)
    point = jnp.asarray(robot_position, jnp.float32)
    groups = _primitive_groups(clutter)
    dist = _clutter_distances(groups, point)
    candidate = jnp.concatenate([mask for *_, mask in groups]) & (dist <= max_range)
    total = dist.shape[0]
    if total < k:  # pad the candidate list to k slots
        dist = jnp.concatenate([dist, jnp.zeros(k - total, jnp.float32)])
        candidate = jnp.concatenate([candidate, jnp.zeros(k - total, bool)])
    order = ranking.smallest_k(jnp.where(candidate, dist, jnp.inf), k)
    mask = candidate[order]
    # surface points and normals of the k chosen primitives only
    points, normals, offset = jnp.zeros((k, 2), jnp.float32), jnp.zeros((k, 2), jnp.float32), 0
    for nearest, _, arrays, group_mask in groups:
        count = group_mask.shape[0]
        if count:
            index = jnp.clip(order - offset, 0, count - 1)
            chosen_points, chosen_normals = nearest(point, *(a[index] for a in arrays))
            in_group = ((order >= offset) & (order < offset + count))[:, None]
            points = jnp.where(in_group, chosen_points, points)
            normals = jnp.where(in_group, chosen_normals, normals)
        offset += count
    entity_radius = jnp.asarray(entity_radius, jnp.float32)
    centre = points - entity_radius * normals
    return ObservableAgents(
        position=jnp.where(mask[:, None], centre, 0.0),
        velocity=jnp.zeros((k, 2), jnp.float32),
        radius=jnp.where(mask, entity_radius, 0.0),
        mask=mask,
    )
