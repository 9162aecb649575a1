"""Helbing-Molnar social force model for padded crowds (second crowd model beside ORCA).

Each valid agent ``i`` accelerates (per unit mass) as

    a_i = (v_des_i - v_i) / tau + sum_j f_ij + sum_W f_iW

with the circular specification of Helbing, Farkas & Vicsek (2000) for the interactions:

    f_ij = (A w_ij exp((r_ij - d_ij) / B) + k g(r_ij - d_ij)) n_ij + kappa g(r_ij - d_ij) dv_ji t_ij

where ``r_ij`` is the radius sum, ``d_ij`` the centre distance, ``n_ij`` the unit vector from
``j`` to ``i``, ``t_ij`` its left normal, ``dv_ji = (v_j - v_i) . t_ij``, ``g(x) = max(x, 0)`` and
``w_ij = lam + (1 - lam) (1 + cos phi_ij) / 2`` the anisotropy weight (``phi_ij`` the angle between
``i``'s desired direction and the direction to ``j``; ``lam = 1`` is isotropic). Obstacles act the
same way with their own strength and range, using the closest obstacle point.

Velocities are integrated semi-implicitly (``v' = v + a dt``, then ``p' = p + v' dt``) and clipped
to ``max_speed_factor * v_pref``. Padded slots (``mask = False``) exert no force and get zero
velocity. Everything is vectorised over agents and vmappable over environments.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav import geometry
from jaxnav.types import AgentSet, Array

# Below this centre distance (m) the direction between two points is taken as undefined.
_COINCIDENT = 1e-6
_GOLDEN_ANGLE = float(np.pi * (3.0 - np.sqrt(5.0)))

Segments = tuple[Array, Array, Array]  # start (S, 2), end (S, 2), mask (S,) bool
ClearanceFn = Callable[[Array], tuple[Array, Array]]  # point (2,) -> (distance (), unit normal (2,))


@struct.dataclass
class SocialForceParams:
    """Social force parameters, as accelerations per unit mass (all traced, sweepable).

    Defaults: ``tau``, ``agent_strength`` / ``agent_range`` (V0 = 2.1 m^2/s^2, sigma = 0.3 m) and
    ``obstacle_strength`` / ``obstacle_range`` (U0 = 10 m^2/s^2, R = 0.2 m) and the ``1.3 v_pref``
    speed cap follow Helbing & Molnar (1995), used here as A and B of the circular exponential
    form. Body and friction forces are off by default; Helbing, Farkas & Vicsek (2000) use
    ``k = 1.2e5 kg/s^2`` and ``kappa = 2.4e5 kg/(m s)`` for an 80 kg pedestrian, i.e.
    ``body_stiffness = 1500 1/s^2`` and ``friction = 3000 1/(m s)`` (stiff: needs ``dt <~ 0.02``).
    """

    tau: Array = 0.5  # s, relaxation time towards the desired velocity
    agent_strength: Array = 2.1  # A, m/s^2
    agent_range: Array = 0.3  # B, m
    body_stiffness: Array = 0.0  # k / mass, 1/s^2
    friction: Array = 0.0  # kappa / mass, 1/(m s)
    anisotropy: Array = 1.0  # lambda in [0, 1]; 1 = isotropic
    obstacle_strength: Array = 10.0  # m/s^2
    obstacle_range: Array = 0.2  # m
    max_speed_factor: Array = 1.3  # speed cap as a multiple of v_pref


def validate_params(params: SocialForceParams) -> None:
    """Host-side check (not jittable): raise ``ValueError`` for non-physical parameters."""
    for name in (
        "tau",
        "agent_strength",
        "agent_range",
        "body_stiffness",
        "friction",
        "anisotropy",
        "obstacle_strength",
        "obstacle_range",
        "max_speed_factor",
    ):
        value = np.asarray(getattr(params, name), np.float64)
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name} must be finite, got {value}")
        positive = name in ("tau", "agent_range", "obstacle_range", "max_speed_factor")
        if np.any(value <= 0) if positive else np.any(value < 0):
            raise ValueError(f"{name} must be {'positive' if positive else 'non-negative'}, got {value}")
    if np.any(np.asarray(params.anisotropy) > 1):
        raise ValueError(f"anisotropy must be in [0, 1], got {params.anisotropy}")


def _length_and_direction(vector: Array, fallback: Array) -> tuple[Array, Array]:
    """Length and unit direction over the last axis; ``fallback`` direction (and length 0) when
    the vector is (near) zero. Gradients stay finite in both branches."""
    sq = geometry.dot2(vector, vector)
    defined = sq > _COINCIDENT**2
    length = jnp.sqrt(jnp.where(defined, sq, 1.0))
    direction = jnp.where(defined[..., None], vector / length[..., None], fallback)
    return jnp.where(defined, length, 0.0), direction


def _left_normal(direction: Array) -> Array:
    return jnp.stack([-direction[..., 1], direction[..., 0]], axis=-1)


def desired_velocities(agents: AgentSet) -> Array:
    """Preferred velocities ``(N, 2)``: towards the goal at ``v_pref``, slowing inside the goal.

    Like CrowdNav's ORCA preferred velocity (which caps at 1 m/s instead), ``goal - position``
    read as a velocity over one second is used directly once shorter than ``v_pref``: agents
    decelerate over the last ``v_pref`` metres and settle on the goal instead of circling it
    (underdamped for ``tau > 0.25 s``: a few centimetres of overshoot at ``tau = 0.5 s``).
    """
    to_goal = agents.goal - agents.position
    distance, direction = _length_and_direction(to_goal, jnp.zeros_like(to_goal))
    return direction * jnp.minimum(distance, agents.v_pref)[..., None]


def _contact_force(params, overlap, normal, relative_tangential_velocity, strength, range_):
    """Exponential repulsion plus body and sliding friction for one (agent, other) contact."""
    return jnp.stack(
        _contact_components(
            params, overlap, normal[..., 0], normal[..., 1], relative_tangential_velocity, strength, range_
        ),
        axis=-1,
    )


def _unit(x: Array, y: Array, fallback_x: Array, fallback_y: Array):
    """Length and unit direction of the vectors ``(x, y)`` (components apart), ``fallback`` direction and
    length 0 where a vector is (near) zero."""
    sq = x * x + y * y
    defined = sq > _COINCIDENT**2
    length = jnp.sqrt(jnp.where(defined, sq, 1.0))
    return (
        jnp.where(defined, length, 0.0),
        jnp.where(defined, x / length, fallback_x),
        jnp.where(defined, y / length, fallback_y),
    )


def _contact_components(params, overlap, normal_x, normal_y, relative_tangential_velocity, strength, range_):
    """The contact force per component: exponential repulsion along the normal plus body and sliding friction
    along its left normal ``(-n_y, n_x)``."""
    compression = jnp.maximum(overlap, 0.0)
    push = strength * jnp.exp(overlap / range_) + params.body_stiffness * compression
    slide = params.friction * compression * relative_tangential_velocity
    return push * normal_x - slide * normal_y, push * normal_y + slide * normal_x


def _agent_forces(agents: AgentSet, params: SocialForceParams, heading_dir: Array, feels=None) -> Array:
    """Sum of pairwise forces on every agent from all other valid agents it ``feels``, ``(N, 2)``.

    Written per component on ``(N, N)`` arrays (no trailing axis of 2), which XLA fuses into one reduction."""
    n = agents.size
    index = jnp.arange(n)
    px, py = agents.position[:, 0], agents.position[:, 1]
    vx, vy = agents.velocity[:, 0], agents.velocity[:, 1]
    offset_x, offset_y = px[:, None] - px[None, :], py[:, None] - py[None, :]  # from j to i
    # Coincident agents are pushed apart along a direction fixed by the slot pair (antisymmetric,
    # golden-angle spread so that three or more coincident agents do not cancel out).
    pair_angle = _GOLDEN_ANGLE * (index[:, None] + index[None, :]).astype(jnp.float32)
    fallback_sign = jnp.where(index[:, None] < index[None, :], -1.0, 1.0)
    distance, normal_x, normal_y = _unit(
        offset_x, offset_y, fallback_sign * jnp.cos(pair_angle), fallback_sign * jnp.sin(pair_angle)
    )
    overlap = agents.radius[:, None] + agents.radius[None, :] - distance
    # (v_j - v_i) . t_ij with the tangent t = (-n_y, n_x)
    dv_tangential = (vx[None, :] - vx[:, None]) * -normal_y + (vy[None, :] - vy[:, None]) * normal_x
    cos_phi = heading_dir[:, 0, None] * -normal_x + heading_dir[:, 1, None] * -normal_y
    weight = params.anisotropy + (1.0 - params.anisotropy) * 0.5 * (1.0 + cos_phi)
    force_x, force_y = _contact_components(
        params, overlap, normal_x, normal_y, dv_tangential, params.agent_strength * weight, params.agent_range
    )
    pair = agents.mask[:, None] & agents.mask[None, :] & (index[:, None] != index[None, :])
    if feels is not None:
        pair = pair & feels
    return jnp.stack(
        [jnp.sum(jnp.where(pair, force_x, 0.0), axis=1), jnp.sum(jnp.where(pair, force_y, 0.0), axis=1)], axis=-1
    )


def _segment_forces(agents: AgentSet, params: SocialForceParams, segments: Segments) -> Array:
    """Sum over valid segments of the force from each segment's closest point, ``(N, 2)``.

    Every segment acts as a separate wall (as in Helbing-Molnar), so a convex corner shared by two
    segments pushes twice as hard near its vertex. Written per component on ``(N, S)`` arrays: with a
    trailing axis of 2 XLA's GPU backend materialised a dozen ``(N, S, 2)`` intermediates per step.
    """
    start, end, seg_mask = (jnp.asarray(x) for x in segments)
    start = start.astype(jnp.float32)
    end = end.astype(jnp.float32)
    start_x, start_y = start[:, 0], start[:, 1]
    edge_x, edge_y = end[:, 0] - start_x, end[:, 1] - start_y  # (S,)
    edge_sq = edge_x * edge_x + edge_y * edge_y
    rel_x = agents.position[:, 0, None] - start_x[None, :]  # (N, S)
    rel_y = agents.position[:, 1, None] - start_y[None, :]
    t = jnp.clip((rel_x * edge_x + rel_y * edge_y) / jnp.maximum(edge_sq, 1e-12), 0.0, 1.0)
    offset_x, offset_y = rel_x - t * edge_x, rel_y - t * edge_y
    # An agent centred exactly on a segment is pushed to the segment's left.
    zero = jnp.zeros_like(edge_x)
    _, edge_dir_x, edge_dir_y = _unit(edge_x, edge_y, zero, zero)
    distance, normal_x, normal_y = _unit(
        offset_x, offset_y, jnp.broadcast_to(-edge_dir_y, offset_x.shape), jnp.broadcast_to(edge_dir_x, offset_x.shape)
    )
    overlap = agents.radius[:, None] - distance
    # -v . t with the tangent t = (-n_y, n_x)
    dv_tangential = -(agents.velocity[:, 0, None] * -normal_y + agents.velocity[:, 1, None] * normal_x)
    force_x, force_y = _contact_components(
        params, overlap, normal_x, normal_y, dv_tangential, params.obstacle_strength, params.obstacle_range
    )
    return jnp.stack(
        [
            jnp.sum(jnp.where(seg_mask[None, :], force_x, 0.0), axis=1),
            jnp.sum(jnp.where(seg_mask[None, :], force_y, 0.0), axis=1),
        ],
        axis=-1,
    )


def _clearance_forces(agents: AgentSet, params: SocialForceParams, clearance_fn: ClearanceFn) -> Array:
    """Force from the nearest obstacle point reported by ``clearance_fn`` for every agent."""
    distance, normal = jax.vmap(clearance_fn)(agents.position)
    overlap = agents.radius - distance
    dv_tangential = -geometry.dot2(agents.velocity, _left_normal(normal))
    return _contact_force(params, overlap, normal, dv_tangential, params.obstacle_strength, params.obstacle_range)


def social_force_accelerations(
    agents: AgentSet,
    params: SocialForceParams,
    segments: Segments | None = None,
    clearance_fn: ClearanceFn | None = None,
    feels: Array | None = None,
) -> Array:
    """Total social force per unit mass on every agent, ``(N, 2)``; zero for padded slots.

    Static obstacles can be given as padded line segments ``(start (S, 2), end (S, 2), mask (S,))``
    and/or as ``clearance_fn(point) -> (distance, unit normal)``: distance from the point to the
    nearest obstacle surface (negative inside) and the unit normal pointing away from it; this lets
    any signed distance field be plugged in. Both may be combined; their forces add. ``feels``
    ``(N, N)`` bool, if given, says which agents ``j`` each agent ``i`` feels (default: every valid one),
    for agents that ignore some others (a worker who does not attend to the robot).
    """
    desired = desired_velocities(agents)
    _, heading_dir = _length_and_direction(desired, jnp.zeros_like(desired))
    accel = (desired - agents.velocity) / params.tau + _agent_forces(agents, params, heading_dir, feels)
    if segments is not None:
        accel = accel + _segment_forces(agents, params, segments)
    if clearance_fn is not None:
        accel = accel + _clearance_forces(agents, params, clearance_fn)
    return jnp.where(agents.mask[:, None], accel, 0.0)


def social_force_velocities(
    agents: AgentSet,
    params: SocialForceParams,
    dt,
    segments: Segments | None = None,
    clearance_fn: ClearanceFn | None = None,
    feels: Array | None = None,
) -> Array:
    """Next velocities ``(N, 2)``: ``v + a dt`` clipped to ``max_speed_factor * v_pref``.

    Padded slots get zero velocity. See :func:`social_force_accelerations` for the obstacles and ``feels``.
    """
    accel = social_force_accelerations(agents, params, segments, clearance_fn, feels)
    velocity = agents.velocity + accel * dt
    speed, _ = _length_and_direction(velocity, jnp.zeros_like(velocity))
    max_speed = params.max_speed_factor * agents.v_pref
    scale = jnp.where(speed > max_speed, max_speed / jnp.maximum(speed, 1e-12), 1.0)
    return jnp.where(agents.mask[:, None], velocity * scale[:, None], 0.0)


def social_force_step(
    agents: AgentSet,
    params: SocialForceParams,
    dt,
    segments: Segments | None = None,
    clearance_fn: ClearanceFn | None = None,
) -> AgentSet:
    """Semi-implicit Euler step of all agents: new velocities, then ``p += v' dt`` (valid only)."""
    velocity = social_force_velocities(agents, params, dt, segments, clearance_fn)
    position = jnp.where(agents.mask[:, None], agents.position + velocity * dt, agents.position)
    return agents.replace(position=position, velocity=velocity)
