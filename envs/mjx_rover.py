"""A Husky-class skid-steer rover in MuJoCo MJX, on a construction site with kinematic workers.

The physics backend for a *sim-to-sim* check of policies trained on the kinematic simulator
(:mod:`envs.site`): the same layout and the same worker motion, but the robot is a rigid body on
four friction wheels driven by velocity-controlled motors, with payload inertia and wheel slip.

**Model** (:func:`husky_mjcf`, generated as a string so the clutter slot counts match the layout's).

* Chassis: a free body, box 1.0 x 0.66 x 0.24 m (Husky footprint) with 13 cm ground clearance,
  40 kg; a payload body welded on top (box 0.6 x 0.5 x 0.2 m, uniform density) whose mass is
  :attr:`RoverParams.payload_mass` (0-35 kg, traced; :meth:`MjxRover.model` rewrites
  ``body_mass`` / ``body_inertia`` / ``body_subtreemass``, which the dynamics read every step; the
  constraint-softness scaling ``body_invweight0`` keeps its compile-time value, computed at
  ``REFERENCE_PAYLOAD`` = 15 kg, so contact softness is that of a 15 kg payload whatever the mass).
* Wheels: four spheres of radius 0.1651 m, 2.5 kg each, wheelbase 0.512 m, track 0.5708 m
  (``husky_description``), hinge joints about the chassis y axis, ``velocity`` actuators
  (gain ``WHEEL_KV`` N m s/rad, torque limit ``WHEEL_TORQUE`` N m). Spheres (one contact point each)
  rather than cylinders: MJX has no cylinder-box/-mesh collisions, and the sphere's point contact
  is what makes skid-steer turning a matter of lateral wheel slip (below).
* Floor: a plane; its sliding friction (and the wheels', MuJoCo takes the max of the pair) is
  :attr:`RoverParams.floor_friction` (traced).
* Clutter (static world geoms, one slot per primitive of the layout's :class:`~jaxnav.geometry.Clutter`,
  placed per episode by :meth:`MjxRover.model`): segments (boundary walls, formwork wall, cables) as
  horizontal capsules of radius ``min(0.05, h / 2)`` along the segment, at chassis mid-height for
  tall segments and lying on the floor for cables; boxes as boxes of the layout's height; circles as
  vertical capsules of the circle's radius whose cylindrical part spans ``[-r, h - r]`` (the cap's
  top is at the object's height ``h``). Masked slots are buried 50 m below the floor. Clutter touches
  only the chassis: low objects below the 13 cm clearance (cables, sockets, small tools) are driven
  over, as the real Husky would; whether that *counts* as a collision is the kinematic sim's
  ``low_clutter_collides`` rule, applied by :mod:`eval.mjx_eval` to the achieved motion.
* Workers: mocap bodies with a vertical capsule (1.75 m tall, radius = the worker's current radius,
  so a lifting worker swells), moved every physics substep along the straight line from the
  worker's position at the start of the control step to the one at its end (the kinematic
  simulator's worker replay). Masked workers are buried. Workers touch only the chassis.

**Contacts in MJX.** MJX-JAX evaluates every candidate geom pair on every substep; to keep the cost
independent of the clutter count, ``max_geom_pairs`` (:attr:`RoverConfig.max_geom_pairs`) keeps
only the nearest pairs (bounding-sphere distance) of each collision group. Groups are split by
``condim`` so the culling never starves what matters: chassis-clutter pairs (condim 3) are culled;
the long walls (condim 4: their bounding spheres are huge and would always win the culling) and the
workers (condim 1 with geom priority 1, so the pair takes the worker's condim: frictionless bodies)
have their own groups, small enough (5 walls, at most 4 workers; ``RoverConfig`` checks
``max_geom_pairs >= max(5, max_workers)``) never to be culled.

**Wheel-speed controller** (:meth:`MjxRover.control_step`, at the physics rate). The commanded
``(v, omega)`` (held for one control step, 0.25 s) is approached by a reference ramp limited to
``ramp_accel`` / ``ramp_alpha`` (Husky ``diff_drive_controller``: 1 m/s^2, 1 rad/s^2). The body
twist is measured (chassis forward speed and yaw rate: wheel odometry plus gyro on the real robot)
and a PI loop corrects the reference, ``u = ref + kp (ref - meas) + ki * integral``. The corrected
twist is turned into wheel speeds by the skid-steer model

    ``w_left = (u_v - u_omega * B / 2) / r``,  ``w_right = (u_v + u_omega * B / 2) / r``,
    ``B = track_factor * track``

where ``B`` is the *effective* track: a skid-steer robot turns by sliding its wheels sideways, so it
yaws less than a differential drive of the geometric track would (the Husky's ROS 1 controller
uses ``wheel_separation_multiplier`` 1.875 for the same reason). ``track_factor`` is a traced
parameter (default calibrated on the default floor, see :data:`DEFAULT_TRACK_FACTOR`); the PI loop
removes the remaining steady-state error whatever the friction and payload, within the motor
torque limits. Tracking error = commanded twist minus measured twist (reported per control step).

**Shapes.** All sizes are static (:class:`RoverConfig`): clutter slots, workers, substeps, solver
settings; everything that varies by episode (layout, payload, friction, controller gains, worker
motion) is a traced argument, so a batch of episodes is a ``jax.vmap`` of the same functions over
``(model, state)``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from jaxnav.geometry import Clutter

# Husky A200 geometry (husky_description, husky_navigation costmap)
CHASSIS_HALF = (0.5, 0.33, 0.12)
GROUND_CLEARANCE = 0.13
CHASSIS_MASS = 40.0
WHEEL_RADIUS = 0.1651
WHEEL_MASS = 2.5
WHEELBASE = 0.512
TRACK = 0.5708
PAYLOAD_HALF = (0.3, 0.25, 0.1)
PAYLOAD_MASS_RANGE = (0.0, 35.0)
REFERENCE_PAYLOAD = 15.0  # kg the model is compiled with (body_invweight0 is computed at it)
FLOOR_FRICTION_RANGE = (0.05, 2.0)
WHEEL_KV = 60.0  # N m s / rad
WHEEL_ARMATURE = 0.5  # kg m^2 reflected motor + gearbox inertia per wheel (rotor ~1e-4 x 78.7^2 gear ratio)
WHEEL_TORQUE = 60.0  # N m per wheel
WORKER_HEIGHT = 1.75
SEGMENT_RADIUS = 0.05
BURIED_Z = -50.0
CHASSIS_Z = GROUND_CLEARANCE + CHASSIS_HALF[2]  # chassis centre above the floor
WHEEL_NAMES = ("front_left", "rear_left", "front_right", "rear_right")
_WHEEL_SIDE = np.array([1.0, 1.0, -1.0, -1.0])  # +1 left, -1 right
DEFAULT_TRACK_FACTOR = 1.8
"""Effective-track multiplier of the feed-forward skid-steer map. See the module docstring; the PI loop
corrects what the feed-forward misses, so this sets the transient, not the steady state."""


@dataclasses.dataclass(frozen=True)
class RoverConfig:
    """Static structure: clutter slot counts (must equal the layout's), workers, substeps, solver."""

    max_segments: int = 13
    max_boxes: int = 39
    max_circles: int = 18
    max_workers: int = 4
    timestep: float = 0.005  # s physics step
    control_dt: float = 0.25  # s per command (the planner's time step)
    solver_iterations: int = 4
    ls_iterations: int = 8
    max_geom_pairs: int = 6  # nearest chassis-clutter pairs kept per collision group (MJX culling)
    settle_steps: int = 0  # physics steps at rest after reset (the chassis starts at its rest height already)

    def __post_init__(self):
        for name in ("max_segments", "max_boxes", "max_circles", "max_workers"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"RoverConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.timestep > 0 or not self.control_dt >= self.timestep:
            raise ValueError(f"need 0 < timestep <= control_dt, got {self.timestep}, {self.control_dt}")
        ratio = self.control_dt / self.timestep
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"control_dt {self.control_dt} must be a whole number of timesteps {self.timestep}")
        if self.solver_iterations < 1 or self.ls_iterations < 1:
            raise ValueError("solver_iterations and ls_iterations must be >= 1")
        if self.max_geom_pairs < max(5, self.max_workers):
            raise ValueError(
                f"max_geom_pairs must be >= max(5, max_workers) so walls and workers are never culled, "
                f"got {self.max_geom_pairs}"
            )

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.timestep))

    @classmethod
    def for_clutter(cls, clutter: Clutter, max_workers: int, **overrides) -> RoverConfig:
        """A config whose clutter slots match ``clutter`` (the layout's padded sizes)."""
        return cls(
            max_segments=clutter.max_segments,
            max_boxes=clutter.max_boxes,
            max_circles=clutter.max_circles,
            max_workers=int(max_workers),
            **overrides,
        )


@struct.dataclass
class RoverParams:
    """Traced physical and controller parameters (vmappable: one per episode)."""

    payload_mass: jnp.ndarray = 0.0  # kg on the top plate, in PAYLOAD_MASS_RANGE
    floor_friction: jnp.ndarray = 0.8  # sliding friction coefficient (wheel-floor)
    track_factor: jnp.ndarray = DEFAULT_TRACK_FACTOR  # effective / geometric track (skid-steer slip)
    ramp_accel: jnp.ndarray = 1.0  # m/s^2 reference ramp (Husky diff_drive_controller)
    ramp_alpha: jnp.ndarray = 1.0  # rad/s^2
    kp_v: jnp.ndarray = 1.0  # PI on the measured forward speed
    ki_v: jnp.ndarray = 4.0
    kp_omega: jnp.ndarray = 1.0  # PI on the measured yaw rate
    ki_omega: jnp.ndarray = 4.0
    integral_limit: jnp.ndarray = 0.5  # anti-windup bound on each integral (m/s * s, rad)


def make_rover_params(**values) -> RoverParams:
    """Validated :class:`RoverParams` (host side): unknown names, out-of-range payload or friction raise."""
    names = {f.name for f in dataclasses.fields(RoverParams)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"unknown rover parameter(s) {sorted(unknown)}; known: {sorted(names)}")
    params = RoverParams(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    validate_rover_params(params)
    return params


def validate_rover_params(params: RoverParams) -> None:
    """Raise ``ValueError`` naming the first invalid rover parameter (works on batched params)."""
    for f in dataclasses.fields(RoverParams):
        value = np.asarray(getattr(params, f.name), np.float64)
        if not np.all(np.isfinite(value)):
            raise ValueError(f"rover parameter {f.name} must be finite, got {value}")
    payload = np.asarray(params.payload_mass)
    lo, hi = PAYLOAD_MASS_RANGE
    if np.any(payload < lo) or np.any(payload > hi):
        raise ValueError(f"payload_mass must be in [{lo}, {hi}] kg (Husky-class rover), got {payload}")
    friction = np.asarray(params.floor_friction)
    lo, hi = FLOOR_FRICTION_RANGE
    if np.any(friction < lo) or np.any(friction > hi):
        raise ValueError(f"floor_friction must be in [{lo}, {hi}], got {friction}")
    for name in ("track_factor", "ramp_accel", "ramp_alpha"):
        if np.any(np.asarray(getattr(params, name)) <= 0):
            raise ValueError(f"rover parameter {name} must be > 0, got {getattr(params, name)}")
    for name in ("kp_v", "ki_v", "kp_omega", "ki_omega", "integral_limit"):
        if np.any(np.asarray(getattr(params, name)) < 0):
            raise ValueError(f"rover parameter {name} must be >= 0, got {getattr(params, name)}")


def husky_mjcf(config: RoverConfig = RoverConfig()) -> str:
    """The rover + floor + clutter slots + worker mocap bodies as an MJCF string (slots start buried)."""
    cx, cy, cz = CHASSIS_HALF
    px, py, pz = PAYLOAD_HALF
    wz = WHEEL_RADIUS - CHASSIS_Z
    wheels = []
    for name, (sx, sy) in zip(WHEEL_NAMES, ((1, 1), (-1, 1), (1, -1), (-1, -1))):
        wheels.append(
            f'<body name="{name}_wheel" pos="{sx * WHEELBASE / 2} {sy * TRACK / 2} {wz}">'
            f'<joint name="{name}" type="hinge" axis="0 1 0" damping="0.05" armature="{WHEEL_ARMATURE}"/>'
            f'<geom name="{name}_tyre" type="sphere" size="{WHEEL_RADIUS}" mass="{WHEEL_MASS}" '
            f'contype="2" conaffinity="0" condim="3" friction="0.8 0.005 0.0001"/></body>'
        )
    actuators = "".join(
        f'<velocity name="{n}_motor" joint="{n}" kv="{WHEEL_KV}" forcelimited="true" '
        f'forcerange="{-WHEEL_TORQUE} {WHEEL_TORQUE}"/>'
        for n in WHEEL_NAMES
    )
    far = f'pos="0 0 {BURIED_Z}"'
    segs = "".join(
        f'<geom name="segment_{i}" type="capsule" size="{SEGMENT_RADIUS} 0.5" {far} '
        f'contype="0" conaffinity="4" condim="3" density="0"/>'
        for i in range(config.max_segments)
    )
    boxes = "".join(
        f'<geom name="box_{i}" type="box" size="0.5 0.5 0.5" {far} contype="0" conaffinity="4" condim="3" density="0"/>'
        for i in range(config.max_boxes)
    )
    circles = "".join(
        f'<geom name="circle_{i}" type="capsule" size="0.3 0.5" {far} contype="0" '
        f'conaffinity="4" condim="3" density="0"/>'
        for i in range(config.max_circles)
    )
    workers = "".join(
        f'<body name="worker_{i}" mocap="true" {far}><geom name="worker_{i}" type="capsule" '
        f'size="0.3 {WORKER_HEIGHT / 2 - 0.3}" pos="0 0 {WORKER_HEIGHT / 2}" contype="0" conaffinity="4" '
        f'condim="1" priority="1" density="0" rgba="0.9 0.5 0.1 1"/></body>'
        for i in range(config.max_workers)
    )
    return f"""<mujoco model="husky_site">
  <compiler angle="radian"/>
  <option timestep="{config.timestep}" iterations="{config.solver_iterations}"
          ls_iterations="{config.ls_iterations}" solver="Newton" cone="pyramidal" integrator="implicitfast">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <numeric name="max_geom_pairs" data="{config.max_geom_pairs}"/>
  </custom>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" contype="0" conaffinity="6" condim="3"
          friction="0.8 0.005 0.0001"/>
    {segs}{boxes}{circles}
    <body name="chassis" pos="0 0 {CHASSIS_Z}">
      <freejoint name="root"/>
      <geom name="chassis" type="box" size="{cx} {cy} {cz}" mass="{CHASSIS_MASS}" contype="4" conaffinity="0"
            condim="3" rgba="0.9 0.8 0.1 1"/>
      <body name="payload" pos="0 0 {cz + pz}">
        <geom name="payload" type="box" size="{px} {py} {pz}" mass="{REFERENCE_PAYLOAD}" contype="0"
              conaffinity="0" rgba="0.4 0.4 0.4 1"/>
      </body>
      {"".join(wheels)}
    </body>
    {workers}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>
"""


def load_model(config: RoverConfig = RoverConfig()) -> mujoco.MjModel:
    """Compile :func:`husky_mjcf` with MuJoCo (raises MuJoCo's own error if the MJCF is invalid)."""
    model = mujoco.MjModel.from_xml_string(husky_mjcf(config))
    # walls get their own (uncull) collision group: condim 4 (see the module docstring)
    for i in range(min(config.max_segments, 5)):
        model.geom_condim[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"segment_{i}")] = 4
    return model


@struct.dataclass
class ClutterGeoms:
    """Poses and sizes of the clutter geom slots, in slot order (segments, boxes, circles)."""

    pos: jnp.ndarray  # (G, 3)
    quat: jnp.ndarray  # (G, 4)
    size: jnp.ndarray  # (G, 3)
    rbound: jnp.ndarray  # (G,)
    aabb: jnp.ndarray  # (G, 6)


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


def clutter_geoms(clutter: Clutter, segment_height, box_height, circle_height) -> ClutterGeoms:
    """The layout's clutter as geom slots (rules in the module docstring). Pure, jittable."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    # segments: horizontal capsules along the segment
    start, end = f32(clutter.segment_start), f32(clutter.segment_end)
    mid, delta = 0.5 * (start + end), end - start
    half_len = jnp.maximum(0.5 * jnp.linalg.norm(delta, axis=-1), 1e-3)
    yaw = jnp.arctan2(delta[:, 1], delta[:, 0])
    h = f32(segment_height)
    r = jnp.clip(jnp.minimum(SEGMENT_RADIUS, 0.5 * h), 0.005, SEGMENT_RADIUS)
    z = jnp.minimum(h - r, CHASSIS_Z)
    # capsule axis = local z: rotate z onto x (about y by pi/2), then yaw about the world z
    qy = jnp.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0], jnp.float32)
    seg_quat = jax.vmap(lambda q: _quat_mul(q, qy))(_yaw_quat(yaw))
    seg = (
        jnp.concatenate([mid, z[:, None]], -1),
        seg_quat,
        jnp.stack([r, half_len, 0 * r], -1),
        half_len + r,
        jnp.stack([r, r, half_len + r], -1),
        clutter.segment_mask,
    )
    # boxes: boxes of the object's height
    hb = jnp.maximum(f32(box_height), 0.01)
    ext = f32(clutter.box_half_extent)
    box = (
        jnp.concatenate([f32(clutter.box_center), 0.5 * hb[:, None]], -1),
        _yaw_quat(f32(clutter.box_angle)),
        jnp.concatenate([ext, 0.5 * hb[:, None]], -1),
        jnp.sqrt(jnp.sum(ext**2, -1) + 0.25 * hb**2),
        jnp.concatenate([ext, 0.5 * hb[:, None]], -1),
        clutter.box_mask,
    )
    # circles: vertical capsules, cylindrical part on [-r, h - r]
    rc = jnp.maximum(f32(clutter.circle_radius), 0.005)
    hc = jnp.maximum(f32(circle_height), 0.01)
    circ = (
        jnp.concatenate([f32(clutter.circle_center), (0.5 * hc - rc)[:, None]], -1),
        _yaw_quat(jnp.zeros_like(rc)),
        jnp.stack([rc, 0.5 * hc, 0 * rc], -1),
        0.5 * hc + rc,
        jnp.stack([rc, rc, 0.5 * hc + rc], -1),
        clutter.circle_mask,
    )
    parts = [seg, box, circ]
    pos = jnp.concatenate([p[0] for p in parts])
    mask = jnp.concatenate([p[5] for p in parts])
    pos = jnp.where(mask[:, None], pos, jnp.array([0.0, 0.0, BURIED_Z]))
    aabb = jnp.concatenate([jnp.concatenate([jnp.zeros_like(p[4]), p[4]], -1) for p in parts])
    return ClutterGeoms(
        pos=pos,
        quat=jnp.concatenate([p[1] for p in parts]),
        size=jnp.concatenate([p[2] for p in parts]),
        rbound=jnp.concatenate([p[3] for p in parts]),
        aabb=aabb,
    )


def _quat_mul(a, b):
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


@struct.dataclass
class RoverState:
    """Physics data plus the wheel controller's state."""

    data: mjx.Data
    v_ref: jnp.ndarray  # ramped reference twist
    omega_ref: jnp.ndarray
    int_v: jnp.ndarray  # PI integrals
    int_omega: jnp.ndarray


@struct.dataclass
class Telemetry:
    """One control step: command, measured twist (end of step and mean over it), contact gaps."""

    command: jnp.ndarray  # (2,) commanded (v, omega)
    achieved: jnp.ndarray  # (2,) measured (v, omega) at the end of the step
    mean_achieved: jnp.ndarray  # (2,) measured twist averaged over the substeps
    clutter_gap: jnp.ndarray  # () min chassis-clutter contact distance seen (m; large when far)
    worker_gap: jnp.ndarray  # () min chassis-worker contact distance seen
    wheel_torque: jnp.ndarray  # (4,) |torque| peak over the step, N m


class MjxRover:
    """Static rover structure (config, compiled MuJoCo model, geom / body indices) and pure functions."""

    def __init__(self, config: RoverConfig = RoverConfig()):
        self.config = config
        self.mj_model = load_model(config)
        self.base_model = mjx.put_model(self.mj_model, impl="jax")
        name = lambda kind, n: mujoco.mj_name2id(self.mj_model, kind, n)  # noqa: E731
        g, b = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY
        self.floor_geom = name(g, "floor")
        self.chassis_geom = name(g, "chassis")
        self.wheel_geoms = np.array([name(g, f"{n}_tyre") for n in WHEEL_NAMES])
        slots = (
            [f"segment_{i}" for i in range(config.max_segments)]
            + [f"box_{i}" for i in range(config.max_boxes)]
            + [f"circle_{i}" for i in range(config.max_circles)]
        )
        self.clutter_geom_ids = np.array([name(g, s) for s in slots], np.int32)
        self.worker_geom_ids = np.array([name(g, f"worker_{i}") for i in range(config.max_workers)], np.int32)
        self.payload_body = name(b, "payload")
        self.chassis_body = name(b, "chassis")
        self.worker_mocap = np.array(
            [self.mj_model.body_mocapid[name(b, f"worker_{i}")] for i in range(config.max_workers)], np.int32
        )
        self.num_clutter = len(slots)

    # ------------------------------------------------------------------ the model of one episode

    def model(self, params: RoverParams, geoms: ClutterGeoms | None = None) -> mjx.Model:
        """The MJX model with this episode's payload, floor friction and (optionally) clutter. Pure."""
        m = self.base_model
        p = self.payload_body
        mass = jnp.asarray(params.payload_mass, jnp.float32)
        ax, ay, az = PAYLOAD_HALF
        inertia = mass / 3.0 * jnp.array([ay**2 + az**2, ax**2 + az**2, ax**2 + ay**2], jnp.float32)
        delta = mass - REFERENCE_PAYLOAD
        subtree = m.body_subtreemass.at[jnp.array([0, self.chassis_body])].add(delta).at[p].set(mass)
        friction_ids = jnp.asarray(np.concatenate([[self.floor_geom], self.wheel_geoms]))
        friction = m.geom_friction.at[friction_ids, 0].set(jnp.asarray(params.floor_friction, jnp.float32))
        replace = dict(
            body_mass=m.body_mass.at[p].set(mass),
            body_inertia=m.body_inertia.at[p].set(inertia),
            body_subtreemass=subtree,
            geom_friction=friction,
        )
        if geoms is not None:
            ids = jnp.asarray(self.clutter_geom_ids)
            replace.update(
                geom_pos=m.geom_pos.at[ids].set(geoms.pos),
                geom_quat=m.geom_quat.at[ids].set(geoms.quat),
                geom_size=m.geom_size.at[ids].set(geoms.size),
                geom_rbound=m.geom_rbound.at[ids].set(geoms.rbound),
                geom_aabb=m.geom_aabb.at[ids].set(geoms.aabb),
            )
        return m.replace(**replace)

    def site_model(self, params: RoverParams, layout) -> mjx.Model:
        """:meth:`model` with the clutter of a :class:`envs.site_layout.SiteLayout`."""
        c, cfg = layout.clutter, self.config
        slots, expected = (
            (c.max_segments, c.max_boxes, c.max_circles),
            (cfg.max_segments, cfg.max_boxes, cfg.max_circles),
        )
        if slots != expected:
            raise ValueError(
                f"layout clutter slots {slots} differ from the rover config's {expected}; build the "
                "rover with RoverConfig.for_clutter(layout.clutter, ...)"
            )
        return self.model(params, clutter_geoms(c, layout.segment_height, layout.box_height, layout.circle_height))

    def with_worker_radius(self, model: mjx.Model, radius) -> mjx.Model:
        """Worker capsules of radius ``radius (W,)`` (1.75 m tall whatever the radius)."""
        r = jnp.asarray(radius, jnp.float32)
        half = jnp.maximum(0.5 * WORKER_HEIGHT - r, 0.0)
        ids = jnp.asarray(self.worker_geom_ids)
        size = jnp.stack([r, half, jnp.zeros_like(r)], -1)
        return model.replace(
            geom_size=model.geom_size.at[ids].set(size),
            geom_rbound=model.geom_rbound.at[ids].set(half + r),
            geom_aabb=model.geom_aabb.at[ids].set(jnp.stack([0 * r, 0 * r, 0 * r, r, r, half + r], -1)),
        )

    # ------------------------------------------------------------------ state

    def reset(self, model: mjx.Model, position, heading, worker_position=None, worker_mask=None) -> RoverState:
        """The rover at rest at ``position (2,)``, ``heading``; workers at ``worker_position (W, 2)``.

        Runs ``config.settle_steps`` physics steps at zero command so the chassis rests on its wheels.
        """
        d = mjx.make_data(model, impl="jax")
        position = jnp.asarray(position, jnp.float32)
        quat = _yaw_quat(jnp.asarray(heading, jnp.float32))
        qpos = d.qpos.at[0:2].set(position).at[2].set(CHASSIS_Z).at[3:7].set(quat)
        d = d.replace(qpos=qpos, mocap_pos=self._mocap(d.mocap_pos, worker_position, worker_position, worker_mask, 1.0))
        state = RoverState(
            data=d, v_ref=jnp.float32(0), omega_ref=jnp.float32(0), int_v=jnp.float32(0), int_omega=jnp.float32(0)
        )
        if self.config.settle_steps:
            d = jax.lax.fori_loop(
                0, self.config.settle_steps, lambda _, x: mjx.step(model, x.replace(ctrl=jnp.zeros_like(x.ctrl))), d
            )
            state = state.replace(data=d)
        return state

    def _mocap(self, mocap_pos, start, end, mask, fraction):
        if self.config.max_workers == 0 or start is None:
            return mocap_pos
        start, end = jnp.asarray(start, jnp.float32), jnp.asarray(end, jnp.float32)
        xy = start + fraction * (end - start)
        mask = jnp.ones(xy.shape[0], bool) if mask is None else jnp.asarray(mask)
        pos = jnp.concatenate([xy, jnp.zeros_like(xy[:, :1])], -1)
        pos = jnp.where(mask[:, None], pos, jnp.array([0.0, 0.0, BURIED_Z]))
        return mocap_pos.at[jnp.asarray(self.worker_mocap)].set(pos)

    @staticmethod
    def pose(state: RoverState):
        """``(position (2,), heading, v, omega)``: planar pose and measured body twist of the chassis."""
        d = state.data
        w, x, y, z = d.qpos[3], d.qpos[4], d.qpos[5], d.qpos[6]
        heading = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        forward = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
        v = jnp.dot(d.qvel[0:2], forward)
        omega = _yaw_rate(d)
        return d.qpos[0:2], heading, v, omega

    def wheel_speeds(self, v, omega, params: RoverParams):
        """Skid-steer map (module docstring): wheel speeds (rad/s) in :data:`WHEEL_NAMES` order."""
        half_track = 0.5 * params.track_factor * TRACK
        side = jnp.asarray(_WHEEL_SIDE, jnp.float32)  # +1 left, -1 right
        return (v - side * omega * half_track) / WHEEL_RADIUS

    # ------------------------------------------------------------------ control

    def control_step(
        self,
        model: mjx.Model,
        state: RoverState,
        command,
        params: RoverParams,
        worker_start=None,
        worker_end=None,
        worker_mask=None,
        worker_radius=None,
    ):
        """Hold ``command = (v, omega)`` for one control step (``config.substeps`` physics steps) under the
        wheel-speed controller, moving the workers from ``worker_start`` to ``worker_end`` (W, 2).

        Returns ``(state, Telemetry)``.
        """
        cfg = self.config
        dt = cfg.timestep
        command = jnp.asarray(command, jnp.float32)
        if worker_radius is not None and cfg.max_workers:
            model = self.with_worker_radius(model, worker_radius)
        clutter_ids = jnp.asarray(self.clutter_geom_ids)
        worker_ids = jnp.asarray(self.worker_geom_ids)

        def substep(carry, k):
            st, gaps, torque_peak = carry
            _, _, v_meas, w_meas = self.pose(st)
            v_ref = st.v_ref + jnp.clip(command[0] - st.v_ref, -params.ramp_accel * dt, params.ramp_accel * dt)
            w_ref = st.omega_ref + jnp.clip(command[1] - st.omega_ref, -params.ramp_alpha * dt, params.ramp_alpha * dt)
            e_v, e_w = v_ref - v_meas, w_ref - w_meas
            lim = params.integral_limit
            int_v = jnp.clip(st.int_v + e_v * dt, -lim, lim)
            int_w = jnp.clip(st.int_omega + e_w * dt, -lim, lim)
            u_v = v_ref + params.kp_v * e_v + params.ki_v * int_v
            u_w = w_ref + params.kp_omega * e_w + params.ki_omega * int_w
            d = st.data
            fraction = (k + 1.0) / cfg.substeps
            d = d.replace(
                ctrl=self.wheel_speeds(u_v, u_w, params),
                mocap_pos=self._mocap(d.mocap_pos, worker_start, worker_end, worker_mask, fraction),
            )
            d = mjx.step(model, d)
            st = st.replace(data=d, v_ref=v_ref, omega_ref=w_ref, int_v=int_v, int_omega=int_w)
            gaps = jnp.minimum(gaps, _contact_gaps(d, clutter_ids, worker_ids, self.chassis_geom))
            torque_peak = jnp.maximum(torque_peak, jnp.abs(d.actuator_force))
            _, _, v_new, w_new = self.pose(st)
            return (st, gaps, torque_peak), jnp.stack([v_new, w_new])

        init = (state, jnp.full(2, jnp.inf, jnp.float32), jnp.zeros(4, jnp.float32))
        (state, gaps, torque), twists = jax.lax.scan(substep, init, jnp.arange(cfg.substeps, dtype=jnp.float32))
        return state, Telemetry(
            command=command,
            achieved=twists[-1],
            mean_achieved=jnp.mean(twists, 0),
            clutter_gap=gaps[0],
            worker_gap=gaps[1],
            wheel_torque=torque,
        )


def _yaw_rate(d) -> jnp.ndarray:
    """World-frame yaw rate of the chassis (free-joint angular velocity is in the body frame)."""
    w, x, y, z = d.qpos[3], d.qpos[4], d.qpos[5], d.qpos[6]
    # third row of the body-to-world rotation matrix times the body angular velocity
    row = jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    return jnp.dot(row, d.qvel[3:6])


def _contacts(d):
    """The contact pytree of an MJX ``Data`` (``d.contact`` before MuJoCo 3.3, ``d._impl.contact`` since)."""
    impl = getattr(d, "_impl", None)
    if impl is not None and hasattr(impl, "contact"):
        return impl.contact
    return d.contact


def _contact_gaps(d, clutter_ids, worker_ids, chassis_geom):
    """``(min chassis-clutter, min chassis-worker)`` signed contact distances of the current contacts."""
    c = _contacts(d)
    if c.dist.shape[0] == 0:
        return jnp.full(2, jnp.inf, jnp.float32)
    g1, g2 = c.geom1, c.geom2
    other = jnp.where(g1 == chassis_geom, g2, jnp.where(g2 == chassis_geom, g1, -1))
    is_clutter = jnp.any(other[:, None] == clutter_ids[None], axis=1)
    is_worker = jnp.any(other[:, None] == worker_ids[None], axis=1) if worker_ids.size else jnp.zeros_like(is_clutter)
    dist = c.dist
    return jnp.stack(
        [
            jnp.min(jnp.where(is_clutter, dist, jnp.inf), initial=jnp.inf),
            jnp.min(jnp.where(is_worker, dist, jnp.inf), initial=jnp.inf),
        ]
    ).astype(jnp.float32)
