"""ORCA (optimal reciprocal collision avoidance) with RVO2's exact semantics, in JAX.

This is a line-by-line port of RVO2's ``Agent::computeNewVelocity`` (van den Berg et al.):

* obstacle ORCA lines from polygon edges (vertex / segment collision branches, oblique views,
  convexity, foreign legs, cut-off circles and the "already covered" test), obstacle neighbours
  being the edges the agent is on the right side of within ``(time_horizon_obst * max_speed +
  radius)``, nearest first;
* agent ORCA lines with the already-colliding branch (cut-off circle of one time step);
* ``linearProgram2`` over all lines with the ``linearProgram3`` fallback that keeps the obstacle
  lines hard and minimises the penetration of the agent lines;
* agent neighbours: other valid agents with centre distance below ``neighbor_dist``, the nearest
  ``max_neighbors`` of them, nearest first (the order matters: the LP is incremental).

Everything is float32 and fixed-shape: lines live in slots ``[obstacle edges..., neighbours...]``
with a validity mask; the sequential parts of RVO2 (``alreadyCovered``, the incremental LPs) are
``lax.fori_loop`` over those slots. One deliberate difference: RVO2's obstacle KD-tree splits
edges that straddle a splitting line, which adds collinear vertices and can add constraints; we
use the edges as given (see ``tests/test_orca_rvo2.py`` for how this is measured).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav import ranking, sparse
from jaxnav.geometry import dot2
from jaxnav.types import AgentSet

RVO_EPSILON = 1e-5


UNROLL_MAX_SLOTS = 12
"""Longest linear-program loop that is unrolled on an accelerator (see :func:`_unroll_loops`)."""


def _unroll_loops(length: int) -> bool:
    """Unroll an LP loop of ``length`` iterations on accelerators when it is short (fewer kernel launches, so
    faster CrowdNav steps on a GPU); keep it rolled on CPU, where unrolling runs slower, and for long loops
    everywhere: the site workers' loops over ~21 lines (16 obstacle lines + agents) take about ten times longer
    to compile unrolled. ``JAXNAV_ORCA_UNROLL=0|1`` forces the choice (read at trace time)."""
    forced = os.environ.get("JAXNAV_ORCA_UNROLL")
    if forced is not None:
        return forced == "1"
    return jax.default_backend() != "cpu" and int(length) <= UNROLL_MAX_SLOTS


@struct.dataclass
class OrcaParams:
    """Traced ORCA parameters (RVO2's agent defaults; CrowdNav's values by default)."""

    neighbor_dist: jnp.ndarray = 10.0
    time_horizon: jnp.ndarray = 5.0
    time_horizon_obst: jnp.ndarray = 5.0
    time_step: jnp.ndarray = 0.25  # the simulator step, used by the already-colliding branch


@struct.dataclass
class ObstacleEdges:
    """Static obstacles as RVO2 directed edges, padded to a fixed count.

    Edge ``k`` runs from ``point[k]`` (RVO2's ``obstacle1``) to ``next_point[k]`` (``obstacle2``).
    ``prev_dir`` is the unit direction of the edge ending at ``point``; ``next_dir`` the unit
    direction of the edge starting at ``next_point``; ``convex`` / ``next_convex`` are the
    convexity flags of the two vertices.
    """

    point: jnp.ndarray  # (E, 2)
    next_point: jnp.ndarray  # (E, 2)
    unit_dir: jnp.ndarray  # (E, 2)
    prev_dir: jnp.ndarray  # (E, 2)
    next_dir: jnp.ndarray  # (E, 2)
    convex: jnp.ndarray  # (E,) bool
    next_convex: jnp.ndarray  # (E,) bool
    mask: jnp.ndarray  # (E,) bool

    @property
    def size(self) -> int:
        return self.point.shape[-2]


def make_obstacle_edges(
    polygons: Sequence[np.ndarray],
    max_edges: int | None = None,
    convex_override: Sequence[np.ndarray | None] | None = None,
) -> ObstacleEdges:
    """Build padded RVO2 obstacle edges from polygons, as ``RVOSimulator::addObstacle`` does.

    Each polygon is a ``(k, 2)`` array of vertices in counter-clockwise order (agents outside);
    a 2-vertex polygon is a two-sided segment whose vertices are both convex. A vertex is convex
    when ``leftOf(prev, vertex, next) >= 0``. ``convex_override`` optionally gives per-vertex
    convexity flags (``None`` entries fall back to the rule), e.g. for vertices added by splitting.
    """
    points, nexts, dirs, prevs, next_dirs, convex, next_convex = [], [], [], [], [], [], []
    for index, polygon in enumerate(polygons):
        vertices = np.asarray(polygon, np.float64)
        if vertices.ndim != 2 or vertices.shape[1] != 2 or len(vertices) < 2:
            raise ValueError(f"obstacle polygon {index} must have shape (k >= 2, 2), got {vertices.shape}")
        if not np.all(np.isfinite(vertices)):
            raise ValueError(f"obstacle polygon {index} contains NaN or inf")
        k = len(vertices)
        following = np.roll(vertices, -1, axis=0)
        lengths = np.linalg.norm(following - vertices, axis=1)
        if np.any(lengths <= 0):
            raise ValueError(f"obstacle polygon {index} has a repeated vertex (zero-length edge)")
        unit = (following - vertices) / lengths[:, None]
        preceding = np.roll(vertices, 1, axis=0)
        if k == 2:
            is_convex = np.ones(2, bool)
        else:
            left_of = (preceding[:, 0] - following[:, 0]) * (vertices[:, 1] - preceding[:, 1]) - (
                preceding[:, 1] - following[:, 1]
            ) * (vertices[:, 0] - preceding[:, 0])
            is_convex = left_of >= 0.0
        if convex_override is not None and convex_override[index] is not None:
            is_convex = np.asarray(convex_override[index], bool).reshape(k)
        points.append(vertices)
        nexts.append(following)
        dirs.append(unit)
        prevs.append(np.roll(unit, 1, axis=0))
        next_dirs.append(np.roll(unit, -1, axis=0))
        convex.append(is_convex)
        next_convex.append(np.roll(is_convex, -1))
    count = sum(len(p) for p in points)
    size = count if max_edges is None else int(max_edges)
    if count > size:
        raise ValueError(f"{count} obstacle edges given but max_edges is {size}")

    def pad(parts, width, fill):
        out = np.full((size,) + width, fill, np.float32 if fill is not False else bool)
        if parts:
            out[:count] = np.concatenate(parts)
        return jnp.asarray(out)

    mask = np.zeros(size, bool)
    mask[:count] = True
    return ObstacleEdges(
        point=pad(points, (2,), 0.0),
        next_point=pad(nexts, (2,), 1.0),
        unit_dir=pad(dirs, (2,), 1.0),
        prev_dir=pad(prevs, (2,), 1.0),
        next_dir=pad(next_dirs, (2,), 1.0),
        convex=pad(convex, (), False),
        next_convex=pad(next_convex, (), False),
        mask=jnp.asarray(mask),
    )


def no_obstacles() -> ObstacleEdges:
    """An obstacle set with zero edges (the CrowdNav setting)."""
    return make_obstacle_edges([], max_edges=0)


# --------------------------------------------------------------------------------------------
# small vector helpers (RVO2's Vector2 operations)


def _det(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _abs_sq(a):
    return dot2(a, a)


def _safe_div(num, den):
    return num / jnp.where(den == 0.0, 1.0, den)


def _normalize(a):
    length = jnp.sqrt(_abs_sq(a))
    return a / jnp.where(length > 0.0, length, 1.0)[..., None]


def _perp_left(d):
    """(-d.y, d.x)."""
    return jnp.stack([-d[..., 1], d[..., 0]], axis=-1)


def _left_tangent(rel, dist_sq, radius):
    leg = jnp.sqrt(jnp.maximum(dist_sq - radius**2, 0.0))
    out = jnp.stack([rel[..., 0] * leg - rel[..., 1] * radius, rel[..., 0] * radius + rel[..., 1] * leg], -1)
    return out / jnp.where(dist_sq > 0, dist_sq, 1.0)[..., None]


def _right_tangent(rel, dist_sq, radius):
    leg = jnp.sqrt(jnp.maximum(dist_sq - radius**2, 0.0))
    out = jnp.stack([rel[..., 0] * leg + rel[..., 1] * radius, -rel[..., 0] * radius + rel[..., 1] * leg], -1)
    return out / jnp.where(dist_sq > 0, dist_sq, 1.0)[..., None]


def _select(cond, a, b):
    return jnp.where(cond[..., None], a, b)


# --------------------------------------------------------------------------------------------
# ORCA lines


def obstacle_lines(position, velocity, radius, edges: ObstacleEdges, inv_time_horizon_obst):
    """Candidate ORCA line of every edge, ignoring ``alreadyCovered`` (that test is sequential).

    Returns ``(point (E,2), direction (E,2), produces (E,))``; ``produces`` is False where RVO2
    adds no line for that edge (ignored non-convex vertex, projection on a foreign leg).
    """
    inv_t = inv_time_horizon_obst
    rel1 = edges.point - position
    rel2 = edges.next_point - position
    dist_sq1 = _abs_sq(rel1)
    dist_sq2 = _abs_sq(rel2)
    radius_sq = radius**2
    obstacle_vector = edges.next_point - edges.point
    s = _safe_div(dot2(-rel1, obstacle_vector), _abs_sq(obstacle_vector))
    dist_sq_line = _abs_sq(-rel1 - s[..., None] * obstacle_vector)
    zero = jnp.zeros_like(rel1)

    hit_left_vertex = (s < 0.0) & (dist_sq1 <= radius_sq)
    hit_right_vertex = (s > 1.0) & (dist_sq2 <= radius_sq)
    hit_segment = (s >= 0.0) & (s < 1.0) & (dist_sq_line <= radius_sq)
    colliding = hit_left_vertex | hit_right_vertex | hit_segment
    collision_dir = jnp.where(
        hit_left_vertex[..., None],
        _normalize(_perp_left(rel1)),
        jnp.where(hit_right_vertex[..., None], _normalize(_perp_left(rel2)), -edges.unit_dir),
    )
    collision_produces = jnp.where(
        hit_left_vertex,
        edges.convex,
        jnp.where(hit_right_vertex, edges.next_convex & (_det(rel2, edges.next_dir) >= 0.0), True),
    )

    # No collision: legs. Oblique views collapse the edge onto one vertex.
    oblique_left = (s < 0.0) & (dist_sq_line <= radius_sq)
    oblique_right = (s > 1.0) & (dist_sq_line <= radius_sq) & ~oblique_left
    same_vertex = oblique_left | oblique_right
    oblique_ignored = (oblique_left & ~edges.convex) | (oblique_right & ~edges.next_convex)

    # effective obstacle1 / obstacle2 after the oblique collapse
    p1 = _select(oblique_right, edges.next_point, edges.point)
    p2 = _select(oblique_left, edges.point, edges.next_point)
    convex1 = jnp.where(oblique_right, edges.next_convex, edges.convex)
    convex2 = jnp.where(oblique_left, edges.convex, edges.next_convex)
    dir1 = _select(oblique_right, edges.next_dir, edges.unit_dir)  # obstacle1->unitDir_
    dir2 = _select(oblique_left, edges.unit_dir, edges.next_dir)  # obstacle2->unitDir_
    left_neighbor_dir = _select(oblique_right, edges.unit_dir, edges.prev_dir)

    rel_vertex = _select(oblique_right, rel2, rel1)
    dist_sq_vertex = jnp.where(oblique_right, dist_sq2, dist_sq1)
    oblique_left_leg = _left_tangent(rel_vertex, dist_sq_vertex, radius)
    oblique_right_leg = _right_tangent(rel_vertex, dist_sq_vertex, radius)
    usual_left_leg = _select(edges.convex, _left_tangent(rel1, dist_sq1, radius), -edges.unit_dir)
    usual_right_leg = _select(edges.next_convex, _right_tangent(rel2, dist_sq2, radius), edges.unit_dir)
    left_leg = _select(same_vertex, oblique_left_leg, usual_left_leg)
    right_leg = _select(same_vertex, oblique_right_leg, usual_right_leg)

    left_foreign = convex1 & (_det(left_leg, -left_neighbor_dir) >= 0.0)
    left_leg = _select(left_foreign, -left_neighbor_dir, left_leg)
    right_foreign = convex2 & (_det(right_leg, dir2) <= 0.0)
    right_leg = _select(right_foreign, dir2, right_leg)

    left_cutoff = inv_t * (p1 - position)
    right_cutoff = inv_t * (p2 - position)
    cutoff_vec = right_cutoff - left_cutoff
    t = jnp.where(same_vertex, 0.5, _safe_div(dot2(velocity - left_cutoff, cutoff_vec), _abs_sq(cutoff_vec)))
    t_left = dot2(velocity - left_cutoff, left_leg)
    t_right = dot2(velocity - right_cutoff, right_leg)

    on_left_circle = ((t < 0.0) & (t_left < 0.0)) | (same_vertex & (t_left < 0.0) & (t_right < 0.0))
    on_right_circle = ~on_left_circle & (t > 1.0) & (t_right < 0.0)
    circle_centre = _select(on_left_circle, left_cutoff, right_cutoff)
    unit_w = _normalize(velocity - circle_centre)
    circle_dir = jnp.stack([unit_w[..., 1], -unit_w[..., 0]], -1)
    circle_point = circle_centre + radius * inv_t * unit_w

    inf = jnp.inf
    dist_sq_cutoff = jnp.where(
        (t < 0.0) | (t > 1.0) | same_vertex, inf, _abs_sq(velocity - (left_cutoff + t[..., None] * cutoff_vec))
    )
    dist_sq_left = jnp.where(t_left < 0.0, inf, _abs_sq(velocity - (left_cutoff + t_left[..., None] * left_leg)))
    dist_sq_right = jnp.where(t_right < 0.0, inf, _abs_sq(velocity - (right_cutoff + t_right[..., None] * right_leg)))
    on_cutoff = (dist_sq_cutoff <= dist_sq_left) & (dist_sq_cutoff <= dist_sq_right)
    on_left_leg = ~on_cutoff & (dist_sq_left <= dist_sq_right)
    leg_dir = jnp.where(on_cutoff[..., None], -dir1, jnp.where(on_left_leg[..., None], left_leg, -right_leg))
    leg_base = _select(on_cutoff | on_left_leg, left_cutoff, right_cutoff)
    leg_point = leg_base + radius * inv_t * _perp_left(leg_dir)
    leg_produces = jnp.where(on_cutoff, True, jnp.where(on_left_leg, ~left_foreign, ~right_foreign))

    on_circle = on_left_circle | on_right_circle
    free_point = _select(on_circle, circle_point, leg_point)
    free_dir = _select(on_circle, circle_dir, leg_dir)
    free_produces = ~oblique_ignored & (on_circle | leg_produces)

    point = _select(colliding, zero, free_point)
    direction = _select(colliding, collision_dir, free_dir)
    produces = jnp.where(colliding, collision_produces, free_produces)
    return point, direction, produces


def agent_lines(position, velocity, radius, other_position, other_velocity, other_radius, params: OrcaParams):
    """ORCA half-plane induced by each neighbour (RVO2's agent lines), ``(K,2)`` points and directions."""
    inv_time_horizon = 1.0 / params.time_horizon
    relative_position = other_position - position
    relative_velocity = velocity - other_velocity
    dist_sq = _abs_sq(relative_position)
    combined_radius = radius + other_radius
    combined_radius_sq = combined_radius**2

    # no collision
    w = relative_velocity - inv_time_horizon * relative_position
    w_length_sq = _abs_sq(w)
    dot1 = dot2(w, relative_position)
    on_cutoff = (dot1 < 0.0) & (dot1**2 > combined_radius_sq * w_length_sq)
    w_length = jnp.sqrt(w_length_sq)
    unit_w = w / jnp.where(w_length > 0, w_length, 1.0)[..., None]
    cutoff_dir = jnp.stack([unit_w[..., 1], -unit_w[..., 0]], -1)
    cutoff_u = ((combined_radius * inv_time_horizon - w_length)[..., None]) * unit_w

    leg = jnp.sqrt(jnp.maximum(dist_sq - combined_radius_sq, 0.0))
    safe_dist_sq = jnp.where(dist_sq > 0, dist_sq, 1.0)[..., None]
    rx, ry = relative_position[..., 0], relative_position[..., 1]
    left_leg = jnp.stack([rx * leg - ry * combined_radius, rx * combined_radius + ry * leg], -1) / safe_dist_sq
    right_leg = -jnp.stack([rx * leg + ry * combined_radius, -rx * combined_radius + ry * leg], -1) / safe_dist_sq
    leg_dir = _select(_det(relative_position, w) > 0.0, left_leg, right_leg)
    leg_u = dot2(relative_velocity, leg_dir)[..., None] * leg_dir - relative_velocity

    free_dir = _select(on_cutoff, cutoff_dir, leg_dir)
    free_u = _select(on_cutoff, cutoff_u, leg_u)

    # already colliding: cut-off circle of one time step
    inv_time_step = 1.0 / params.time_step
    w_hit = relative_velocity - inv_time_step * relative_position
    w_hit_length = jnp.sqrt(_abs_sq(w_hit))
    unit_w_hit = w_hit / jnp.where(w_hit_length > 0, w_hit_length, 1.0)[..., None]
    hit_dir = jnp.stack([unit_w_hit[..., 1], -unit_w_hit[..., 0]], -1)
    hit_u = ((combined_radius * inv_time_step - w_hit_length)[..., None]) * unit_w_hit

    colliding = dist_sq <= combined_radius_sq
    direction = _select(colliding, hit_dir, free_dir)
    u = _select(colliding, hit_u, free_u)
    point = velocity + 0.5 * u
    return point, direction


# --------------------------------------------------------------------------------------------
# linear programs (RVO2 linearProgram1/2/3 over fixed slots with a validity mask)


def _linear_program1(points, dirs, valid, line_no, radius, opt_velocity, direction_opt: bool):
    point = points[line_no]
    direction = dirs[line_no]
    dot = dot2(point, direction)
    discriminant = dot**2 + radius**2 - _abs_sq(point)
    sqrt_disc = jnp.sqrt(jnp.maximum(discriminant, 0.0))
    t_left = -dot - sqrt_disc
    t_right = -dot + sqrt_disc

    slots = jnp.arange(points.shape[0])
    earlier = valid & (slots < line_no)
    denominator = _det(direction, dirs)
    numerator = _det(dirs, point - points)
    parallel = jnp.abs(denominator) <= RVO_EPSILON
    parallel_infeasible = jnp.any(earlier & parallel & (numerator < 0.0))
    t = numerator / jnp.where(parallel, 1.0, denominator)
    bounds_right = earlier & ~parallel & (denominator >= 0.0)
    bounds_left = earlier & ~parallel & (denominator < 0.0)
    t_right = jnp.minimum(t_right, jnp.min(jnp.where(bounds_right, t, jnp.inf), initial=jnp.inf))
    t_left = jnp.maximum(t_left, jnp.max(jnp.where(bounds_left, t, -jnp.inf), initial=-jnp.inf))
    feasible = (discriminant >= 0.0) & ~parallel_infeasible & (t_left <= t_right)

    if direction_opt:
        t_opt = jnp.where(dot2(opt_velocity, direction) > 0.0, t_right, t_left)
    else:
        t_opt = jnp.clip(dot2(direction, opt_velocity - point), t_left, t_right)
    return point + t_opt * direction, feasible


def _linear_program2(points, dirs, valid, radius, opt_velocity, direction_opt: bool):
    """Returns ``(result, fail_slot)``; ``fail_slot == L`` when every line was satisfied."""
    num_slots = points.shape[0]
    if direction_opt:
        result = opt_velocity * radius
    else:
        outside = _abs_sq(opt_velocity) > radius**2
        result = jnp.where(outside, _normalize(opt_velocity) * radius, opt_velocity)

    def body(i, carry):
        result, fail_slot = carry
        violated = valid[i] & (fail_slot == num_slots) & (_det(dirs[i], points[i] - result) > 0.0)
        candidate, feasible = _linear_program1(points, dirs, valid, i, radius, opt_velocity, direction_opt)
        result = jnp.where(violated & feasible, candidate, result)
        fail_slot = jnp.where(violated & ~feasible, i, fail_slot)
        return result, fail_slot

    return jax.lax.fori_loop(0, num_slots, body, (result, jnp.int32(num_slots)), unroll=_unroll_loops(num_slots))


def _linear_program3(points, dirs, valid, num_obstacle_slots: int, begin_slot, radius, result):
    num_slots = points.shape[0]
    slots = jnp.arange(num_slots)
    is_obstacle = slots < num_obstacle_slots

    def body(i, carry):
        result, distance = carry
        check = valid[i] & (i >= begin_slot) & (_det(dirs[i], points[i] - result) > distance)
        determinant = _det(dirs[i], dirs)
        parallel = jnp.abs(determinant) <= RVO_EPSILON
        same_direction = parallel & (dot2(dirs[i], dirs) > 0.0)
        crossing = (
            points[i] + (_det(dirs, points[i] - points) / jnp.where(parallel, 1.0, determinant))[..., None] * dirs[i]
        )
        proj_points = _select(parallel, 0.5 * (points[i] + points), crossing)
        proj_dirs = _normalize(dirs - dirs[i])
        proj_points = _select(is_obstacle, points, proj_points)
        proj_dirs = _select(is_obstacle, dirs, proj_dirs)
        proj_valid = jnp.where(is_obstacle, valid, valid & (slots < i) & ~same_direction)
        opt = jnp.stack([-dirs[i, 1], dirs[i, 0]])
        candidate, fail_slot = _linear_program2(proj_points, proj_dirs, proj_valid, radius, opt, True)
        candidate = jnp.where(fail_slot < num_slots, result, candidate)
        result = jnp.where(check, candidate, result)
        distance = jnp.where(check, _det(dirs[i], points[i] - result), distance)
        return result, distance

    result, _ = jax.lax.fori_loop(0, num_slots, body, (result, jnp.float32(0.0)), unroll=_unroll_loops(num_slots))
    return result


# --------------------------------------------------------------------------------------------
# one agent, and a whole crowd


def _accept_uncovered(points, dirs, produces, rel1, rel2, radius, inv_t):
    """RVO2's sequential ``alreadyCovered`` test over nearest-first obstacle edges."""
    num_edges = points.shape[0]
    if num_edges == 0:
        return produces

    def body(k, accepted):
        cut1 = _det(inv_t * rel1[k] - points, dirs) - inv_t * radius >= -RVO_EPSILON
        cut2 = _det(inv_t * rel2[k] - points, dirs) - inv_t * radius >= -RVO_EPSILON
        covered = jnp.any(accepted & (jnp.arange(num_edges) < k) & cut1 & cut2)
        return accepted.at[k].set(produces[k] & ~covered)

    return jax.lax.fori_loop(0, num_edges, body, jnp.zeros_like(produces), unroll=_unroll_loops(num_edges))


def orca_lines(
    position,
    velocity,
    radius,
    max_speed,
    neighbor_position,
    neighbor_velocity,
    neighbor_radius,
    neighbor_valid,
    edges: ObstacleEdges,
    params: OrcaParams,
    max_obstacle_lines: int | None = None,
):
    """All ORCA lines of one agent in slot order ``[obstacle edges (nearest first), neighbours]``.

    Returns ``(points (L,2), directions (L,2), valid (L,))`` with ``L = E + K``, or ``L = M + K`` with
    ``max_obstacle_lines = M`` (static): only the ``M`` nearest edges in range are kept. That is exact
    (RVO2's result) whenever at most ``M`` edges are in range, and otherwise drops the farthest ones;
    the linear programs cost grows with ``L^2`` to ``L^3``, so cluttered scenes need it.
    """
    inv_t_obst = 1.0 / params.time_horizon_obst
    if edges.size > 0:
        rel1 = edges.point - position
        rel2 = edges.next_point - position
        edge_vec = edges.next_point - edges.point
        left_of = _det(edges.point - position, edge_vec)  # RVO2 leftOf(p1, p2, position)
        r = jnp.clip(_safe_div(dot2(position - edges.point, edge_vec), _abs_sq(edge_vec)), 0.0, 1.0)
        dist_sq = _abs_sq(position - (edges.point + r[..., None] * edge_vec))
        range_sq = (params.time_horizon_obst * max_speed + radius) ** 2
        selected = edges.mask & (left_of < 0.0) & (dist_sq < range_sq)
        kept = edges.size if max_obstacle_lines is None else min(int(max_obstacle_lines), edges.size)
        order = ranking.smallest_k(jnp.where(selected, dist_sq, jnp.inf), kept)  # a stable argsort's first kept
        sorted_edges = jax.tree.map(lambda a: a[order], edges)
        selected = selected[order]
        o_points, o_dirs, o_produces = obstacle_lines(position, velocity, radius, sorted_edges, inv_t_obst)
        o_valid = _accept_uncovered(
            o_points, o_dirs, selected & o_produces, rel1[order], rel2[order], radius, inv_t_obst
        )
    else:
        o_points = jnp.zeros((0, 2), jnp.float32)
        o_dirs = jnp.zeros((0, 2), jnp.float32)
        o_valid = jnp.zeros((0,), bool)

    a_points, a_dirs = agent_lines(
        position, velocity, radius, neighbor_position, neighbor_velocity, neighbor_radius, params
    )
    points = jnp.concatenate([o_points, a_points])
    dirs = jnp.concatenate([o_dirs, a_dirs])
    valid = jnp.concatenate([o_valid, neighbor_valid])
    # benign values in empty slots keep NaN out of masked lanes
    points = _select(valid, points, jnp.zeros_like(points))
    dirs = _select(valid, dirs, jnp.broadcast_to(jnp.array([1.0, 0.0]), dirs.shape))
    return points, dirs, valid


def _dense_fallback() -> bool:
    """``JAXNAV_ORCA_DENSE_LP3=1`` evaluates ``linearProgram3`` on every lane (the old, slower way; kept
    as the benchmarks' baseline). Read at trace time."""
    return os.environ.get("JAXNAV_ORCA_DENSE_LP3") == "1"


def solve_orca_lines(points, dirs, valid, num_obstacle_slots: int, max_speed, pref_velocity):
    """RVO2's ``linearProgram2`` with the ``linearProgram3`` fallback over slotted lines.

    ``linearProgram3`` costs ~L times ``linearProgram2`` and is needed only where that failed (about
    1-2 % of agents in CrowdNav and site crowds), so under ``vmap`` it runs only on those lanes
    (:func:`jaxnav.sparse.where_needed`); the result is the same as evaluating it everywhere.
    """
    result, fail_slot = _linear_program2(points, dirs, valid, max_speed, pref_velocity, False)
    failed = fail_slot < points.shape[0]
    max_speed = jnp.asarray(max_speed, jnp.float32)
    if _dense_fallback():
        fallback = _linear_program3(points, dirs, valid, num_obstacle_slots, fail_slot, max_speed, result)
        return jnp.where(failed, fallback, result)
    lp3 = functools.partial(_linear_program3, num_obstacle_slots=int(num_obstacle_slots))
    return sparse.where_needed(
        lambda p, d, v, begin, speed, res: lp3(p, d, v, begin_slot=begin, radius=speed, result=res),
        failed,
        (points, dirs, valid, fail_slot, max_speed, result),
        result,
    )


def orca_velocity(
    position,
    velocity,
    radius,
    max_speed,
    pref_velocity,
    neighbor_position,
    neighbor_velocity,
    neighbor_radius,
    neighbor_valid,
    edges: ObstacleEdges,
    params: OrcaParams,
    max_obstacle_lines: int | None = None,
):
    """RVO2 ``computeNewVelocity`` for one agent.

    Neighbours ``(K, ...)`` must already be the selected ones, nearest first, with
    ``neighbor_valid`` marking real entries. Obstacle edges are selected and ordered here; with
    ``max_obstacle_lines`` only the nearest that many (see :func:`orca_lines`).
    """
    points, dirs, valid = orca_lines(
        position,
        velocity,
        radius,
        max_speed,
        neighbor_position,
        neighbor_velocity,
        neighbor_radius,
        neighbor_valid,
        edges,
        params,
        max_obstacle_lines,
    )
    slots = edges.size if max_obstacle_lines is None else min(int(max_obstacle_lines), edges.size)
    return solve_orca_lines(points, dirs, valid, slots, max_speed, pref_velocity)


def nearest_neighbors(query, positions, candidate, neighbor_dist, max_neighbors: int):
    """RVO2's neighbour set: candidates with centre distance below ``neighbor_dist``, nearest first.

    Returns ``(indices (K,), valid (K,))`` with ``K = min(max_neighbors, N)`` (static).
    """
    dist_sq = _abs_sq(positions - query)
    candidate = candidate & (dist_sq < neighbor_dist**2)
    k = max(0, min(int(max_neighbors), positions.shape[0]))
    order = ranking.smallest_k(jnp.where(candidate, dist_sq, jnp.inf), k)
    return order, candidate[order]


def select_neighbors(positions, mask, self_index, neighbor_dist, max_neighbors: int):
    """Indices ``(K,)`` of agent ``self_index``'s nearest valid neighbours within range, and validity."""
    candidate = mask & (jnp.arange(positions.shape[0]) != self_index)
    return nearest_neighbors(positions[self_index], positions, candidate, neighbor_dist, max_neighbors)


def crowd_velocities(
    positions,
    velocities,
    radii,
    max_speeds,
    pref_velocities,
    mask,
    edges: ObstacleEdges,
    params: OrcaParams,
    max_neighbors: int = 10,
):
    """New velocity of every agent, each solving its own ORCA against the others (RVO2 ``doStep``).

    Shapes ``(N, ...)``; masked agents are ignored as neighbours and get zero velocity.
    ``max_neighbors`` is static (it sets the number of line slots).
    """
    positions, velocities, radii, max_speeds, pref_velocities, mask = map(
        jnp.asarray, (positions, velocities, radii, max_speeds, pref_velocities, mask)
    )
    num_agents = positions.shape[0]
    k = max(0, min(int(max_neighbors), num_agents - 1))

    def one(i):
        order, valid = select_neighbors(positions, mask, i, params.neighbor_dist, k)
        new_velocity = orca_velocity(
            positions[i],
            velocities[i],
            radii[i],
            max_speeds[i],
            pref_velocities[i],
            positions[order],
            velocities[order],
            radii[order],
            valid,
            edges,
            params,
        )
        return jnp.where(mask[i], new_velocity, 0.0)

    return jax.vmap(one)(jnp.arange(num_agents))


def goal_pref_velocity(position, goal, speed=1.0):
    """CrowdNav's preferred velocity: ``goal - position``, scaled to ``speed`` only when longer."""
    delta = goal - position
    norm = jnp.sqrt(_abs_sq(delta))
    return jnp.where((norm > speed)[..., None], delta / jnp.where(norm > 0, norm, 1.0)[..., None] * speed, delta)


def agent_set_velocities(
    agents: AgentSet,
    edges: ObstacleEdges,
    params: OrcaParams,
    radius_padding=0.01,
    max_neighbors: int = 10,
    pref_speed=1.0,
):
    """ORCA velocities of an :class:`AgentSet` heading to its goals, CrowdNav-style.

    Each agent's ORCA radius is ``radius + radius_padding`` (CrowdNav adds 0.01 m), its max speed
    is its ``v_pref`` and its preferred velocity is :func:`goal_pref_velocity`.
    """
    pref = goal_pref_velocity(agents.position, agents.goal, pref_speed)
    return crowd_velocities(
        agents.position,
        agents.velocity,
        agents.radius + radius_padding,
        agents.v_pref,
        pref,
        agents.mask,
        edges,
        params,
        max_neighbors,
    )
