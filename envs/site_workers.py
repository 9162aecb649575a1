"""Carpentry worker behaviours for the construction site: 1-4 workers, padded, pure JAX, vmappable.

The paper (Sec. III, "custom agent behaviors that reflect real-world observations") names four
worker motions; we add a fifth. Each is a small finite-state machine that produces a *goal*
and a *phase*; a crowd model (ORCA with the clutter's obstacle lines, or social force) turns the
resulting preferred velocities into actual velocities, so workers avoid clutter and each other.

Behaviours (``BEHAVIORS``, index = behaviour id):

``stop_and_go`` (hardware installation)
    walk to a point within ``stop_spread`` of the work anchor, stand still for a duration drawn
    from ``[stop_duration_min, stop_duration_max]``, repeat.
``pacing`` (pacing in place)
    walk back and forth between the two ends ``anchor +- pacing_half_width * band_dir`` of a band
    (direction drawn per episode) at ``pacing_speed``, pausing ``[pacing_pause_min, max]`` at
    each end. The worker starts inside the band, so (unobstructed) it never leaves it.
``tool_retrieval`` (close-range back-and-forth)
    alternate between the work anchor and a tool point ``close_range_min..max`` metres away
    (given per zone, or drawn), dwelling ``[tool_dwell_min, max]`` at each end.
``lifting`` (panel lifting: volatile safety radius)
    walk to the panel stack (the tool point), *lift*: carry the panel back to the anchor at
    ``carry_speed`` for ``lift_duration`` seconds while the radius swells from ``base_radius``
    to ``lift_radius`` (trapezoid with ``lift_ramp`` seconds up and down), then install (stand
    still for a stop duration) with the radius back to ``base_radius``.
``zone_walk`` (migrating along the wall)
    work in a zone for ``[zone_dwell_min, max]`` seconds, then walk to the next zone of the
    sequence (zones are in wall order; the worker bounces at the ends), and so on. This is the
    worker the *accompany* task follows (``behavior == ZONE_WALK``).

Phases (``PHASES``): ``walk`` (heading to ``goal``), ``dwell`` (stationary: preferred velocity
zero) and ``lift`` (carrying, swollen radius). Timing is exact on the step grid: a phase of
duration ``T`` lasts ``max(1, ceil(T / dt))`` steps (a dwell of 2.0 s at dt = 0.25 s is exactly 8
stationary steps). A walk ends on arrival (``arrive_tolerance``) or after ``walk_timeout``
seconds (a blocked worker gives up and moves on, so no FSM can stall). Walk targets are drawn
clear of the obstacle edges (distance and inside tests) where they are random; the episode's start
(``init_workers``) tests its candidates against the same clutter as primitives where the caller has them
(the site env does: one signed distance per primitive instead of a test per edge).

Mixing: each worker draws its behaviour once per episode from ``behavior_weights``
(unnormalised, per behaviour); a one-hot vector selects one behaviour for everyone. Each worker
also draws ``attends_robot ~ Bernoulli(attention_prob)``: only attending workers take the robot
into account (as an ORCA / social-force neighbour); the others are engrossed in work and ignore
it, exactly as CrowdNav's invisible robot.

Crowd model: ``WorkerBehaviorParams.crowd_model`` is a *static* field (``"orca"`` or
``"social_force"``): changing it recompiles, everything else is traced. ORCA uses RVO2 semantics
with the clutter's obstacle edges; its obstacle lines are hard constraints, so a worker's *body*
(``base_radius``) does not penetrate clutter beyond float tolerance (tested: < 1 cm). Social
force treats every obstacle edge as a repulsive wall; it is softer (tested tolerance: 5 cm at the
defaults). In both models a dwelling worker has zero speed (engrossed: it does not step aside), and
so does not reciprocate; walking workers and attending workers do the avoiding. The swollen lifting radius is a safety envelope (worker plus panel): ORCA keeps it
off clutter too, but while it swells next to a wall it can overlap the wall for the few steps the
obstacle lines need to push the worker out.

Conventions: static sizes live outside the pytrees (``max_workers`` from the arrays' shapes);
``WorkerState`` rows with ``mask == False`` are padding, hold zeros and are ignored everywhere.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav import geometry, orca, social_force, sparse
from jaxnav.types import AgentSet, Array

BEHAVIORS = ("stop_and_go", "pacing", "tool_retrieval", "lifting", "zone_walk")
STOP_AND_GO, PACING, TOOL_RETRIEVAL, LIFTING, ZONE_WALK = range(len(BEHAVIORS))
PHASES = ("walk", "dwell", "lift")
WALK, DWELL, LIFT = range(len(PHASES))
CROWD_MODELS = ("orca", "social_force")

_EPS_TIME = 1e-4  # s: phase-timer comparisons on the dt grid
_PLACEMENT_GAP = 0.1  # m: extra gap between workers (and to clutter) when placing them
_NUM_CANDIDATES = 16  # random candidates per placement / target draw (first clear one wins)
_FIRST_CANDIDATES = 4  # placement: tested for every worker; the rest only where none of these is clear (~6 %)


@struct.dataclass
class WorkerBehaviorParams:
    """Traced worker-behaviour parameters (``crowd_model`` is static). Units: m, s, m/s."""

    num_workers: Array = 3  # active workers (<= max_workers)
    behavior_weights: Array = struct.field(default_factory=lambda: jnp.ones(len(BEHAVIORS), jnp.float32))
    base_radius: Array = 0.3
    walk_speed: Array = 1.0
    pacing_speed: Array = 0.5
    carry_speed: Array = 0.5
    # stop-and-go (hardware installation); the stop range is also the install time after a lift
    stop_duration_min: Array = 2.0
    stop_duration_max: Array = 8.0
    stop_spread: Array = 1.5
    walk_timeout: Array = 10.0  # a walk phase ends after this long even if the goal is not reached
    # pacing in place
    pacing_half_width: Array = 1.0
    pacing_pause_min: Array = 0.0
    pacing_pause_max: Array = 1.0
    # tool retrieval back-and-forth / panel stack distance (close range)
    close_range_min: Array = 1.0
    close_range_max: Array = 3.0
    tool_dwell_min: Array = 1.0
    tool_dwell_max: Array = 3.0
    # panel lifting
    lift_radius: Array = 0.8
    lift_duration: Array = 4.0
    lift_ramp: Array = 0.5
    # walking between zones
    zone_dwell_min: Array = 5.0
    zone_dwell_max: Array = 15.0
    zone_spread: Array = 1.0  # work anchors are drawn within this distance of their zone centre
    # reaction to the robot and crowd model
    attention_prob: Array = 0.1
    arrive_tolerance: Array = 0.05
    orca_radius_padding: Array = 0.01
    orca: orca.OrcaParams = orca.OrcaParams()
    social_force: social_force.SocialForceParams = social_force.SocialForceParams()
    crowd_model: str = struct.field(pytree_node=False, default="orca")
    # ORCA keeps only this many nearest obstacle edges per worker (static; None = all, RVO2-exact)
    max_obstacle_lines: int | None = struct.field(pytree_node=False, default=16)


@struct.dataclass
class WorkerState:
    """Padded worker states ``(N, ...)`` plus the episode's zone sequence ``(Z, 2)``."""

    position: Array  # (N, 2)
    velocity: Array  # (N, 2)
    base_radius: Array  # (N,) body radius
    radius: Array  # (N,) current radius (swells while lifting)
    v_pref: Array  # (N,) current phase speed (0 while dwelling)
    behavior: Array  # (N,) int32, index into BEHAVIORS
    phase: Array  # (N,) int32, index into PHASES
    phase_time: Array  # (N,) s spent in the current phase
    phase_duration: Array  # (N,) s the current dwell / lift lasts (walk: walk_timeout)
    anchor: Array  # (N, 2) work point (zone_walk: the current zone's point)
    tool_point: Array  # (N, 2) tool / panel-stack point
    band_dir: Array  # (N, 2) unit pacing direction
    goal: Array  # (N, 2) current target (dwell: where the worker stands)
    leg: Array  # (N,) int32 number of walks started (alternates the pacing / tool ends)
    zone_index: Array  # (N,) int32 current zone in the valid-zone sequence
    zone_dir: Array  # (N,) int32 +1 / -1 direction along the zone sequence
    attends_robot: Array  # (N,) bool
    mask: Array  # (N,) bool
    zones: Array  # (Z, 2) zone points, valid ones first in wall order
    num_zones: Array  # () int32 number of valid zones (>= 1)

    @property
    def size(self) -> int:
        return self.position.shape[-2]


# ------------------------------------------------------------------------------------------------
# parameters


def make_worker_params(max_workers: int | None = None, **overrides: Any) -> WorkerBehaviorParams:
    """Default parameters with ``overrides`` applied, validated on the host, cast to float32."""
    names = {f.name for f in dataclasses.fields(WorkerBehaviorParams)}
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"unknown worker parameter(s) {sorted(unknown)}; known: {sorted(names)}")
    overrides = {k: np.asarray(v, np.float32) if isinstance(v, (list, tuple)) else v for k, v in overrides.items()}
    params = WorkerBehaviorParams().replace(**overrides)
    validate_worker_params(params, max_workers)
    params = jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), params)
    return params.replace(num_workers=params.num_workers.astype(jnp.int32))


def validate_worker_params(params: WorkerBehaviorParams, max_workers: int | None = None) -> None:
    """Raise ``ValueError`` naming the first invalid parameter (host side; works on batches)."""
    if params.crowd_model not in CROWD_MODELS:
        raise ValueError(f"crowd_model must be one of {CROWD_MODELS}, got {params.crowd_model!r}")

    def v(name):
        return np.asarray(getattr(params, name), np.float64)

    for field in dataclasses.fields(params):
        if field.name in ("orca", "social_force", "crowd_model"):
            continue
        if not np.all(np.isfinite(v(field.name))):
            raise ValueError(f"worker parameter {field.name} must be finite, got {v(field.name)}")
    weights = v("behavior_weights")
    if weights.shape[-1] != len(BEHAVIORS) or np.any(weights < 0) or np.any(weights.sum(-1) <= 0):
        raise ValueError(
            f"behavior_weights must be {len(BEHAVIORS)} non-negative weights {BEHAVIORS} with a positive sum, "
            f"got {weights}"
        )
    for name in ("base_radius", "walk_speed", "pacing_speed", "carry_speed", "walk_timeout", "lift_duration"):
        if np.any(v(name) <= 0):
            raise ValueError(f"worker parameter {name} must be > 0, got {v(name)}")
    for name in (
        "stop_spread",
        "pacing_half_width",
        "lift_ramp",
        "zone_spread",
        "arrive_tolerance",
        "orca_radius_padding",
    ):
        if np.any(v(name) < 0):
            raise ValueError(f"worker parameter {name} must be >= 0, got {v(name)}")
    for lo, hi in (
        ("stop_duration_min", "stop_duration_max"),
        ("pacing_pause_min", "pacing_pause_max"),
        ("close_range_min", "close_range_max"),
        ("tool_dwell_min", "tool_dwell_max"),
        ("zone_dwell_min", "zone_dwell_max"),
    ):
        if np.any(v(lo) < 0) or np.any(v(lo) > v(hi)):
            raise ValueError(f"worker parameters need 0 <= {lo} <= {hi}, got {v(lo)} and {v(hi)}")
    if np.any(v("lift_radius") < v("base_radius")):
        raise ValueError(f"lift_radius must be >= base_radius, got {v('lift_radius')} < {v('base_radius')}")
    prob = v("attention_prob")
    if np.any(prob < 0) or np.any(prob > 1):
        raise ValueError(f"attention_prob must be in [0, 1], got {prob}")
    n = v("num_workers")
    upper = np.inf if max_workers is None else int(max_workers)
    if np.any(n < 0) or np.any(n > upper) or np.any(n != np.round(n)):
        raise ValueError(f"num_workers must be an integer in [0, {upper}] (the padded size), got {n}")


# ------------------------------------------------------------------------------------------------
# geometry helpers on ORCA obstacle edges


def clear_of(point: Array, clearance: Array, obstacles: orca.ObstacleEdges | geometry.Clutter) -> Array:
    """True if ``point`` is at least ``clearance`` from the obstacles and inside none: ORCA edges
    (:func:`clear_of_edges`) or primitives (their signed distance, exact, no parity caveat)."""
    if isinstance(obstacles, geometry.Clutter):
        return geometry.signed_distance(obstacles, point) >= clearance
    return clear_of_edges(point, clearance, obstacles)


def clear_of_edges(point: Array, clearance: Array, edges: orca.ObstacleEdges) -> Array:
    """True if ``point`` is at least ``clearance`` from every valid edge and inside no polygon.

    Inside uses ray-casting parity over all valid edges: two-sided segments (2-vertex polygons)
    contribute their edge twice and so never change the parity. Overlapping polygons can cancel
    (a point inside two boxes reads as outside); the distance test still catches most such cases.
    """
    if edges.size == 0:
        return jnp.asarray(True)
    near = jnp.any(edges.mask & (geometry.point_segment_distance(point, edges.point, edges.next_point) < clearance))
    ax, ay, by = edges.point[:, 0], edges.point[:, 1], edges.next_point[:, 1]
    px, py = point[0], point[1]
    straddles = (ay > py) != (by > py)
    dy = jnp.where(straddles, by - ay, 1.0)
    x_cross = ax + (py - ay) * (edges.next_point[:, 0] - ax) / dy
    crossings = jnp.sum(edges.mask & straddles & (px < x_cross))
    return ~near & (crossings % 2 == 0)


def _disc_points(u, centre, spread):
    """Points uniform in the disc (centre, spread) from uniforms ``u`` of shape ``(count, 2)``."""
    r = spread * jnp.sqrt(u[:, 0])
    angle = 2.0 * jnp.pi * u[:, 1]
    return centre + r[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)


def _first_true(ok):
    """Index of the first True (0 if none) and whether any is True."""
    return jnp.argmax(ok), jnp.any(ok)


def _first_clear_candidate(
    tools_given,
    offset,
    anchors,
    starts,
    tools,
    directions,
    behavior,
    half_width,
    clearance,
    spacing,
    placed_pos,
    placed,
    keep_out,
    keep_out_gap,
    obstacles,
):
    """``(offset + index of the first good candidate, or 0; whether any is good)`` over candidate rows
    ``(anchor, start, tool, pacing direction)`` of one worker placement: its points clear of the obstacles
    (:func:`clear_of`; the pacing ends only when pacing, the tool point only when the behaviour uses a drawn
    one), its start ``spacing`` from the placed workers and ``keep_out_gap`` from the keep-out centre."""
    pacing = behavior == PACING

    def ok(anchor, start, tool, direction):
        points = jnp.stack(
            [anchor, start, anchor + half_width * direction, anchor - half_width * direction, tool]
        )  # one batch of tests
        free = jax.vmap(lambda p: clear_of(p, clearance, obstacles))(points)
        ends_ok = (free[2] & free[3]) | ~pacing
        tool_ok = free[4] | tools_given | ~((behavior == TOOL_RETRIEVAL) | (behavior == LIFTING))
        apart = geometry.norm2(placed_pos - start) >= spacing
        outside = geometry.norm2(start - keep_out) >= keep_out_gap
        return free[0] & free[1] & ends_ok & tool_ok & jnp.all(apart | ~placed) & outside

    index, found = _first_true(jax.vmap(ok)(anchors, starts, tools, directions))
    return jnp.where(found, offset + index, 0).astype(jnp.int32), found


def _sample_free_point(u, centre, spread, clearance, obstacles, fallback):
    """A point uniform in the disc (centre, spread) clear of the obstacles (:func:`clear_of`), from
    uniforms ``u`` ``(count, 2)`` (the first clear candidate); ``fallback`` if none is clear."""
    candidates = _disc_points(u, centre, spread)
    ok = jax.vmap(lambda p: clear_of(p, clearance, obstacles))(candidates)
    index, found = _first_true(ok)
    return jnp.where(found, candidates[index], fallback)


def _uniform(u, lo, hi):
    return lo + (hi - lo) * u


def _dwell_range(behavior, params: WorkerBehaviorParams):
    """Dwell-duration range of each behaviour at its walk's end (lifting: the install stop)."""
    lo = jnp.stack(
        [
            params.stop_duration_min,
            params.pacing_pause_min,
            params.tool_dwell_min,
            params.stop_duration_min,
            params.zone_dwell_min,
        ]
    )
    hi = jnp.stack(
        [
            params.stop_duration_max,
            params.pacing_pause_max,
            params.tool_dwell_max,
            params.stop_duration_max,
            params.zone_dwell_max,
        ]
    )
    return lo[behavior], hi[behavior]


def _ordered_zones(zones, zone_mask):
    zones = jnp.asarray(zones, jnp.float32).reshape(-1, 2)
    zone_mask = jnp.asarray(zone_mask, bool).reshape(-1)
    order = jnp.argsort(~zone_mask, stable=True)  # valid zones first, wall order kept
    return zones[order], order, jnp.maximum(jnp.sum(zone_mask), 1).astype(jnp.int32)


def _next_zone(index, direction, num_zones):
    """Next index along the zone sequence, bouncing at both ends; (index, direction)."""
    forward = index + direction
    bounce = (forward < 0) | (forward >= num_zones)
    direction = jnp.where(bounce, -direction, direction)
    index = jnp.clip(jnp.where(bounce, index + direction, forward), 0, num_zones - 1)
    return index, direction


# ------------------------------------------------------------------------------------------------
# initialisation


def init_workers(
    key,
    zones,
    zone_mask,
    tool_points,
    params: WorkerBehaviorParams,
    max_workers: int,
    obstacles: orca.ObstacleEdges | geometry.Clutter | None = None,
    keep_out_position=None,
    keep_out_radius=0.0,
) -> WorkerState:
    """Draw an episode's workers.

    Args:
      key: PRNG key.
      zones: ``(Z, 2)`` work-zone points in wall order; ``zone_mask`` ``(Z,)`` marks the valid ones
        (at least one should be valid; with none, zone slot 0 is used).
      tool_points: ``(Z, 2)`` tool / panel-stack point of each zone (aligned with ``zones``), or
        ``None`` to draw one per worker ``close_range_min..max`` from its anchor. (The central
        workbench is the robot's destination, 15-20 m away; close-range tool retrieval uses a
        local tool point.)
      params: traced behaviour parameters; ``params.num_workers`` are active.
      max_workers: static padded size N.
      obstacles: the clutter, as ORCA edges or as primitives (:class:`jaxnav.geometry.Clutter`, one
        signed distance per primitive instead of one test per edge: ~5x cheaper; pass circles at
        their edge polygon's circumscribed radius to stay clear of the workers' polygons); anchors,
        positions, tool points and pacing ends are drawn clear of them (:func:`clear_of`; the first
        clear of ``16`` candidates, else the first candidate).
      keep_out_position, keep_out_radius: a disc (e.g. the robot's start) workers must not start in.
    """
    n = int(max_workers)
    obstacles = orca.no_obstacles() if obstacles is None else obstacles
    zpts, order, num_zones = _ordered_zones(zones, zone_mask)
    tools_given = tool_points is not None
    tpts = jnp.asarray(tool_points, jnp.float32).reshape(-1, 2)[order] if tools_given else zpts
    keep_out = (
        jnp.full(2, 1e6, jnp.float32) if keep_out_position is None else jnp.asarray(keep_out_position, jnp.float32)
    )
    keep_out_radius = jnp.asarray(keep_out_radius, jnp.float32)
    r = params.base_radius
    clearance = r + _PLACEMENT_GAP

    cdf = jnp.cumsum(params.behavior_weights) / jnp.sum(params.behavior_weights)
    c = _NUM_CANDIDATES

    def place(carry, inputs):
        placed_pos, placed = carry
        i, u = inputs  # one block of uniforms per worker (one PRNG call for all workers)
        take = lambda start, count: u[start : start + count]  # noqa: E731
        behavior = jnp.sum(take(0, 1) >= cdf[:-1]).astype(jnp.int32)  # inverse CDF of the weights
        zone = jnp.minimum(jnp.floor(take(1, 1)[0] * num_zones), num_zones - 1).astype(jnp.int32)
        anchors = _disc_points(take(2, 2 * c).reshape(c, 2), zpts[zone], params.zone_spread)
        band_angle = 2 * jnp.pi * take(2 + 2 * c, c)
        band_dir = jnp.stack([jnp.cos(band_angle), jnp.sin(band_angle)], -1)
        offset = params.pacing_half_width * (2.0 * take(2 + 3 * c, c) - 1.0)
        tool_dist = _uniform(take(2 + 4 * c, c), params.close_range_min, params.close_range_max)
        tool_angle = 2 * jnp.pi * take(2 + 5 * c, c)
        drawn_tools = anchors + tool_dist[:, None] * jnp.stack([jnp.cos(tool_angle), jnp.sin(tool_angle)], -1)
        tools = jnp.broadcast_to(tpts[zone], (c, 2)) if tools_given else drawn_tools
        pacing = behavior == PACING
        starts = jnp.where(pacing, anchors + offset[:, None] * band_dir, anchors)

        context = (
            behavior,
            params.pacing_half_width,
            clearance,
            2 * r + _PLACEMENT_GAP,
            placed_pos,
            placed,
            keep_out,
            r + keep_out_radius + _PLACEMENT_GAP,
            obstacles,
        )
        first = min(_FIRST_CANDIDATES, c)
        j, found = _first_clear_candidate(
            tools_given, 0, anchors[:first], starts[:first], tools[:first], band_dir[:first], *context
        )
        if c > first:  # the first clear of all c candidates, the rest tested only on the lanes that need them
            rest = sparse.where_needed(
                functools.partial(_first_clear_candidate, tools_given, first),
                ~found,
                (anchors[first:], starts[first:], tools[first:], band_dir[first:], *context),
                (jnp.int32(0), jnp.asarray(False)),
                chunk_fraction=1.0 / 8.0,
            )
            j = jnp.where(found, j, rest[0])
        anchor, start = anchors[j], starts[j]
        lo, hi = _dwell_range(behavior, params)
        first_dwell = take(2 + 6 * c, 1)[0] * _uniform(take(3 + 6 * c, 1)[0], lo, hi)  # desynchronised start
        active = i < params.num_workers
        zero = lambda x: jnp.where(active, x, jnp.zeros_like(x))  # noqa: E731
        row = dict(
            position=zero(start),
            anchor=zero(anchor),
            tool_point=zero(tools[j]),
            band_dir=jnp.where(active, band_dir[j], jnp.array([1.0, 0.0])),
            goal=zero(start),
            behavior=zero(behavior),
            phase_duration=zero(first_dwell),
            zone_index=zero(zone),
            mask=active,
        )
        placed_pos = placed_pos.at[i].set(start)
        placed = placed.at[i].set(active)
        return (placed_pos, placed), row

    key_place, key_attend = jax.random.split(key)
    carry = (jnp.zeros((n, 2), jnp.float32), jnp.zeros(n, bool))
    uniforms = jax.random.uniform(key_place, (n, 4 + 6 * c))
    _, rows = jax.lax.scan(place, carry, (jnp.arange(n), uniforms))
    mask = rows["mask"]
    attends = mask & (jax.random.uniform(key_attend, (n,)) < params.attention_prob)
    base = jnp.full((n,), r, jnp.float32)
    return WorkerState(
        position=rows["position"],
        velocity=jnp.zeros((n, 2), jnp.float32),
        base_radius=base,
        radius=base,
        v_pref=jnp.zeros(n, jnp.float32),
        behavior=rows["behavior"],
        phase=jnp.full((n,), DWELL, jnp.int32),
        phase_time=jnp.zeros(n, jnp.float32),
        phase_duration=rows["phase_duration"],
        anchor=rows["anchor"],
        tool_point=rows["tool_point"],
        band_dir=rows["band_dir"],
        goal=rows["goal"],
        leg=jnp.zeros(n, jnp.int32),
        zone_index=rows["zone_index"],
        zone_dir=jnp.ones(n, jnp.int32),
        attends_robot=attends,
        mask=mask,
        zones=zpts,
        num_zones=num_zones,
    )


# ------------------------------------------------------------------------------------------------
# behaviour state machines


_TRANSITION_UNIFORMS = 4 * _NUM_CANDIDATES + 1


def _transition(u, w: WorkerState, zones, num_zones, params: WorkerBehaviorParams, edges):
    """One worker's (scalar rows) phase transition at the start of a step; returns the new row.

    ``u``: ``_TRANSITION_UNIFORMS`` uniforms (stop-point candidates, zone-point candidates, dwell).
    """
    c = _NUM_CANDIDATES
    u_stop, u_zone, u_dwell = u[: 2 * c].reshape(c, 2), u[2 * c : 4 * c].reshape(c, 2), u[4 * c]
    arrived = geometry.norm2(w.goal - w.position) <= params.arrive_tolerance
    walking = w.phase == WALK
    walk_over = walking & (arrived | (w.phase_time >= params.walk_timeout - _EPS_TIME))
    timed_over = ~walking & (w.phase_time >= w.phase_duration - _EPS_TIME)
    lo, hi = _dwell_range(w.behavior, params)
    dwell = _uniform(u_dwell, lo, hi)

    # walk -> dwell (lifting: walk -> lift, carrying the panel to the anchor)
    lifting = w.behavior == LIFTING
    after_walk_phase = jnp.where(lifting, LIFT, DWELL)
    after_walk_duration = jnp.where(lifting, params.lift_duration, dwell)
    after_walk_goal = jnp.where(lifting, w.anchor, w.position)

    # dwell -> walk: the behaviour's next target
    even = (w.leg % 2) == 0
    clearance = w.base_radius + _PLACEMENT_GAP
    pace_end = w.anchor + jnp.where(even, 1.0, -1.0) * params.pacing_half_width * w.band_dir
    tool_end = jnp.where(even, w.tool_point, w.anchor)
    next_zone, next_dir = _next_zone(w.zone_index, w.zone_dir, num_zones)
    zone_walk = w.behavior == ZONE_WALK
    # lift -> dwell (install, stop-duration range) ; dwell -> walk
    from_dwell = timed_over & (w.phase == DWELL)
    from_lift = timed_over & (w.phase == LIFT)
    # a free point near the anchor (stop-and-go) or in the next zone (zone walk), drawn only on the
    # steps that start such a walk: the clearance test against every edge is the costly part
    draws_point = from_dwell & ((w.behavior == STOP_AND_GO) | zone_walk)
    centre = jnp.where(zone_walk, zones[next_zone], w.anchor)
    free_point = sparse.where_needed(
        _sample_free_point,
        draws_point,
        (
            jnp.where(zone_walk, u_zone, u_stop),
            centre,
            jnp.where(zone_walk, params.zone_spread, params.stop_spread),
            clearance,
            edges,
            centre,
        ),
        centre,
    )
    stop_point = zone_point = free_point
    walk_goal = jnp.stack([stop_point, pace_end, tool_end, w.tool_point, zone_point])[w.behavior]

    phase = jnp.where(walk_over, after_walk_phase, jnp.where(from_dwell, WALK, jnp.where(from_lift, DWELL, w.phase)))
    duration = jnp.where(
        walk_over,
        after_walk_duration,
        jnp.where(from_dwell, params.walk_timeout, jnp.where(from_lift, dwell, w.phase_duration)),
    )
    goal = jnp.where(
        walk_over, after_walk_goal, jnp.where(from_dwell, walk_goal, jnp.where(from_lift, w.position, w.goal))
    )
    changed = walk_over | timed_over
    moved_zone = from_dwell & zone_walk
    return w.replace(
        phase=phase.astype(jnp.int32),
        phase_duration=duration,
        phase_time=jnp.where(changed, 0.0, w.phase_time),
        goal=goal,
        leg=w.leg + from_dwell.astype(jnp.int32),
        zone_index=jnp.where(moved_zone, next_zone, w.zone_index),
        zone_dir=jnp.where(moved_zone, next_dir, w.zone_dir),
        anchor=jnp.where(moved_zone, zone_point, w.anchor),
    )


def _lift_radius(w: WorkerState, params: WorkerBehaviorParams, dt):
    """Trapezoid swell over the lift phase (first and last lift steps already part-swollen)."""
    ramp = jnp.maximum(params.lift_ramp, 1e-6)
    t = w.phase_time
    envelope = jnp.clip(jnp.minimum((t + dt) / ramp, (w.phase_duration - t) / ramp), 0.0, 1.0)
    swollen = w.base_radius + (params.lift_radius - w.base_radius) * envelope
    return jnp.where(w.phase == LIFT, swollen, w.base_radius)


def _phase_speed(w: WorkerState, params: WorkerBehaviorParams):
    walk = jnp.where(w.behavior == PACING, params.pacing_speed, params.walk_speed)
    return jnp.where(w.phase == WALK, walk, jnp.where(w.phase == LIFT, params.carry_speed, 0.0))


def preferred_velocities(workers: WorkerState, params: WorkerBehaviorParams, dt) -> Array:
    """Towards the goal at the phase speed, shortened to land exactly on it; zero while dwelling."""
    delta = workers.goal - workers.position
    dist = geometry.norm2(delta)
    speed = jnp.minimum(workers.v_pref, dist / dt)
    direction = delta / jnp.where(dist > 0, dist, 1.0)[:, None]
    return jnp.where(workers.mask[:, None], direction * speed[:, None], 0.0)


# ------------------------------------------------------------------------------------------------
# crowd models


def _orca_velocities(workers, pref, robot_position, robot_velocity, robot_radius, edges, params):
    n = workers.size
    pos = jnp.concatenate([workers.position, robot_position[None]])
    vel = jnp.concatenate([workers.velocity, robot_velocity[None]])
    rad = jnp.concatenate([workers.radius + params.orca_radius_padding, robot_radius[None]])
    index = jnp.arange(n + 1)
    is_robot = index == n

    def one(i):
        candidate = jnp.concatenate([workers.mask, jnp.array([True])]) & (index != i)
        candidate = candidate & (~is_robot | workers.attends_robot[i])
        order, valid = orca.nearest_neighbors(pos[i], pos, candidate, params.orca.neighbor_dist, n)
        v = orca.orca_velocity(
            pos[i],
            vel[i],
            rad[i],
            workers.v_pref[i],
            pref[i],
            pos[order],
            vel[order],
            rad[order],
            valid,
            edges,
            params.orca,
            params.max_obstacle_lines,
        )
        return jnp.where(workers.mask[i], v, 0.0)

    return jax.vmap(one)(jnp.arange(n))


def _social_force_velocities(workers, pref, robot_position, robot_velocity, robot_radius, edges, params, dt):
    n = workers.size
    agents = AgentSet(
        position=jnp.concatenate([workers.position, robot_position[None]]),
        velocity=jnp.concatenate([workers.velocity, robot_velocity[None]]),
        radius=jnp.concatenate([workers.radius, robot_radius[None]]),
        # desired velocity = pref exactly: goal one second ahead, v_pref = phase speed
        goal=jnp.concatenate([workers.position + pref, robot_position[None]]),
        v_pref=jnp.concatenate([jnp.maximum(workers.v_pref, geometry.norm2(pref)), jnp.zeros(1)]),
        mask=jnp.concatenate([workers.mask, jnp.array([True])]),
    )
    # every directed edge is a wall (a two-sided segment, stored as two edges, pushes twice)
    segments = (edges.point, edges.next_point, edges.mask) if edges.size > 0 else None
    # a worker feels the robot only while attending to it (the robot's own row is discarded)
    feels = jnp.ones((n + 1, n + 1), bool).at[:n, n].set(workers.attends_robot)
    v = social_force.social_force_velocities(agents, params.social_force, dt, segments, feels=feels)[:n]
    return jnp.where(workers.mask[:, None], v, 0.0)


def step_workers(
    key,
    workers: WorkerState,
    robot_position,
    robot_radius,
    obstacle_edges: orca.ObstacleEdges,
    params: WorkerBehaviorParams,
    dt,
    robot_velocity=None,
) -> WorkerState:
    """Advance every worker by ``dt``: phase transitions, radius, preferred velocity, crowd model.

    The robot (``robot_position``, ``robot_radius``, optional ``robot_velocity``, default zero) is
    a neighbour only for workers with ``attends_robot``. Masked rows stay zero.
    """
    n = workers.size
    dt = jnp.asarray(dt, jnp.float32)
    robot_position = jnp.asarray(robot_position, jnp.float32)
    robot_radius = jnp.asarray(robot_radius, jnp.float32)
    robot_velocity = jnp.zeros(2, jnp.float32) if robot_velocity is None else jnp.asarray(robot_velocity, jnp.float32)
    rows = workers.replace(zones=jnp.zeros((n,)), num_zones=jnp.zeros((n,)))  # per-worker vmap view
    uniforms = jax.random.uniform(key, (n, _TRANSITION_UNIFORMS))  # one PRNG call per step
    rows = jax.vmap(lambda u, w: _transition(u, w, workers.zones, workers.num_zones, params, obstacle_edges))(
        uniforms, rows
    )
    workers = rows.replace(zones=workers.zones, num_zones=workers.num_zones)
    workers = workers.replace(
        radius=jnp.where(workers.mask, _lift_radius(workers, params, dt), workers.base_radius),
        v_pref=jnp.where(workers.mask, _phase_speed(workers, params), 0.0),
    )
    pref = preferred_velocities(workers, params, dt)
    if params.crowd_model == "orca":
        velocity = _orca_velocities(workers, pref, robot_position, robot_velocity, robot_radius, obstacle_edges, params)
    elif params.crowd_model == "social_force":
        velocity = _social_force_velocities(
            workers, pref, robot_position, robot_velocity, robot_radius, obstacle_edges, params, dt
        )
    else:
        raise ValueError(f"crowd_model must be one of {CROWD_MODELS}, got {params.crowd_model!r}")
    position = jnp.where(workers.mask[:, None], workers.position + velocity * dt, 0.0)
    return workers.replace(
        position=position,
        velocity=velocity,
        phase_time=jnp.where(workers.mask, workers.phase_time + dt, 0.0),
    )


def workers_as_agent_set(workers: WorkerState) -> AgentSet:
    """The workers as an :class:`AgentSet` (current, possibly swollen, radius; masked rows zero
    except the radius, which keeps the body radius so no consumer divides by zero)."""
    m = workers.mask
    return AgentSet(
        position=jnp.where(m[:, None], workers.position, 0.0),
        velocity=jnp.where(m[:, None], workers.velocity, 0.0),
        radius=jnp.where(m, workers.radius, workers.base_radius),
        goal=jnp.where(m[:, None], workers.goal, 0.0),
        v_pref=jnp.where(m, workers.v_pref, 0.0),
        mask=m,
    )
