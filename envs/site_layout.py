"""Procedural carpentry-formwork site layouts in JAX: one per episode, vmappable over keys and params.

The paper's setting: a 45 m x 35 m formwork area on an active floor, a target formwork
wall with sequential work zones along it, a central workbench 15-20 m from the zones, floors
cluttered with tall objects (ladders, steel columns, frames, material stacks, boxes) and low ones
(hand tools, material piles, waste, extension sockets and cables, down to 8 cm), passageways near
the robot's threshold width.

Static structure lives in :class:`SiteLayoutConfig` (a hashable dataclass: padded sizes, the
feasibility grid); everything a curriculum may move lives in :class:`SiteLayoutParams` (a traced
pytree). :func:`generate_layout` is ``(key, params, config) -> SiteLayout`` with fixed shapes.

**Frame.** The area is ``[0, W] x [0, H]`` (``params.area_size``) enclosed by four boundary wall
segments. The layout is drawn in a canonical frame (``u`` along the formwork wall, ``v`` away from
it into the area) and mapped to the world by one of four isometries, so the formwork wall lies
along a random side (``config.random_wall_side``).

**Generation.**

1. Formwork wall at a random offset ``[wall_offset_min, wall_offset_max]`` from the boundary; the
   ``num_zones`` zone centres are ``zone_spacing`` apart along it at ``zone_depth`` from it (where
   the workers stand), each with an access point a further ``zone_access_offset`` out (where the
   robot is summoned to). Inactive zone slots are masked.
2. Workbench (an oriented box, long side parallel to the wall) whose centre lies at a distance
   drawn from ``[bench_distance_min, bench_distance_max]`` from the centroid of the active zone
   centres, at a random bearing within ``bench_max_angle`` of the wall normal; its access point is
   ``robot_radius + bench_access_gap`` in front of its zone-facing side. (The distance is exact
   unless the area is too small to hold it, in which case the bench is clipped into the area.)
3. Clutter. Each object kind has a fixed number of slots (``config.tall_slots`` /
   ``low_slots``; 64 in all by default). ``num_tall`` and ``num_low`` slots are requested by
   weighted sampling without replacement with per-kind weights ``tall_mix`` / ``low_mix``
   (divided by the kind's slot count, so uncapped kinds share the requested objects in proportion
   to the mix). Requested objects are placed one by one in random order, each trying
   ``config.placement_candidates`` uniform positions and orientations, taking the first that
   keeps an exact gap of at least ``passage_width`` to every wall, the bench and every object
   already placed, and stays out of the keep-outs (discs of ``access_clearance`` around every zone
   centre, zone access point and the bench access point, and a capsule of ``work_strip_clearance``
   along the line of zone centres, the workers' strip). An object with no valid candidate is not
   placed (``objects.mask`` False, ``objects.requested`` True): the active count never exceeds the
   params and equals them unless the area is saturated.

Kinds, footprints and heights (heights let sensing tell low from tall; see :data:`OBJECT_KINDS`):

==========  ======  =======================================  ============
kind        shape   footprint                                height (m)
==========  ======  =======================================  ============
ladder      box     0.5-0.7 x 0.9-1.6 m (open A-frame)       1.8-3.0
column      circle  radius 0.15-0.30 m                       3.0
frame       box     0.1-0.2 x 1.2-2.4 m                      1.5-2.2
stack       box     0.9-1.3 x 1.2-2.5 m (panels, timber)     0.8-2.0
box         box     0.4-1.0 x 0.4-1.0 m                      0.6-1.2
tool        box     0.1-0.3 x 0.2-0.6 m                      0.08-0.25
pile        circle  radius 0.3-0.7 m                         0.15-0.5
waste       circle  radius 0.15-0.45 m                       0.1-0.4
socket      box     0.12-0.24 x 0.2-0.4 m                    0.08-0.12
cable       segment 1.5-4 m long (reels, bundled cables)     0.08
==========  ======  =======================================  ============

**Feasibility: checked, not assumed.** :func:`check_feasibility` rasterises the layout
(:func:`jaxnav.occupancy.rasterize_clutter` on the static ``config`` grid; cells outside the
area are occupied), inflates it by ``robot_radius`` with the exact distance transform
(:func:`jaxnav.maps.traversable`: a cell is traversable when the occupancy grid's distance field
exceeds the radius there) and flood-fills (:func:`jaxnav.maps.flood_fill`, a ``lax.while_loop``) from
the bench access point. A layout is ``feasible`` when the bench access cell is traversable and
every active zone access point is in its component; ``zone_reachable`` says which zones are.
The check is the grid's own view (``grid_disc_clearance > 0`` at cell centres), exact to within a
cell of ``config.grid_resolution``: a traversable cell centre's true clearance exceeds
``robot_radius - grid_resolution / 2``, and every centre whose true clearance exceeds
``robot_radius + grid_resolution`` is traversable (both tested against the analytic distance).

**Repair strategy** (:func:`generate_feasible_layout`): redraw the whole layout with a fresh key up
to ``config.max_tries`` times; if every draw is infeasible, repair the last draw by removing
clutter, re-checking after each round: first drop the objects on the way (those touching a straight
corridor, ``robot_radius`` plus two grid cells wide, from the bench access point to each unreached
zone access point), then drop a random half of the remaining objects per round, and in the last of
``config.thinning_rounds`` rounds drop all of them. Returned layouts are therefore feasible or, if
even the clutter-free layout is blocked (an area too small for the robot, a robot too large for
its access points), flagged ``feasible = False``. ``attempts`` and ``thinning_rounds`` record what
it took; ``objects.requested & ~objects.mask`` shows what was not placed or was dropped.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import threading
from functools import cached_property, partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from jaxnav import geometry as geo
from jaxnav import maps, navigation
from jaxnav.geometry import Clutter
from jaxnav.occupancy import OccupancyGrid, cell_centers, grid_from_occupied, rasterize_clutter
from jaxnav.orca import ObstacleEdges
from jaxnav.types import Array


class Kind(enum.IntEnum):
    """Kind code of every static primitive (``SiteLayout.*_kind``)."""

    WALL = 0  # boundary wall
    FORMWORK = 1  # the target formwork wall
    WORKBENCH = 2
    LADDER = 3
    COLUMN = 4
    FRAME = 5
    STACK = 6
    BOX = 7
    TOOL = 8
    PILE = 9
    WASTE = 10
    SOCKET = 11
    CABLE = 12


@dataclasses.dataclass(frozen=True)
class KindSpec:
    """An object kind: geometry group, tall or low, size and height ranges.

    ``size`` is ``(half_x, half_y)`` for boxes, ``(radius, -)`` for circles and ``(half_length,
    thickness)`` for segments (the thickness is used only for spacing).
    """

    name: str
    kind: Kind
    group: str  # "box" | "circle" | "segment"
    tall: bool
    size_lo: tuple[float, float]
    size_hi: tuple[float, float]
    height: tuple[float, float]


OBJECT_KINDS: tuple[KindSpec, ...] = (
    KindSpec("ladder", Kind.LADDER, "box", True, (0.25, 0.45), (0.35, 0.8), (1.8, 3.0)),
    KindSpec("column", Kind.COLUMN, "circle", True, (0.15, 0.0), (0.3, 0.0), (3.0, 3.0)),
    KindSpec("frame", Kind.FRAME, "box", True, (0.05, 0.6), (0.1, 1.2), (1.5, 2.2)),
    KindSpec("stack", Kind.STACK, "box", True, (0.45, 0.6), (0.65, 1.25), (0.8, 2.0)),
    KindSpec("box", Kind.BOX, "box", True, (0.2, 0.2), (0.5, 0.5), (0.6, 1.2)),
    KindSpec("tool", Kind.TOOL, "box", False, (0.05, 0.1), (0.15, 0.3), (0.08, 0.25)),
    KindSpec("pile", Kind.PILE, "circle", False, (0.3, 0.0), (0.7, 0.0), (0.15, 0.5)),
    KindSpec("waste", Kind.WASTE, "circle", False, (0.15, 0.0), (0.45, 0.0), (0.1, 0.4)),
    KindSpec("socket", Kind.SOCKET, "box", False, (0.06, 0.1), (0.12, 0.2), (0.08, 0.12)),
    KindSpec("cable", Kind.CABLE, "segment", False, (0.75, 0.02), (2.0, 0.02), (0.08, 0.08)),
)
TALL_KINDS = tuple(spec.name for spec in OBJECT_KINDS if spec.tall)
LOW_KINDS = tuple(spec.name for spec in OBJECT_KINDS if not spec.tall)
WALL_HEIGHT, FORMWORK_HEIGHT, WORKBENCH_HEIGHT = 3.0, 2.7, 0.9
LOW_MAX_HEIGHT = 0.5
"""Every low object is at most this tall, every tall one at least 0.6 m (kind decides, not height)."""
_LOW_KIND_CODES = np.array([int(spec.kind) for spec in OBJECT_KINDS if not spec.tall])
_NUM_WALLS = 4


@dataclasses.dataclass(frozen=True)
class SiteLayoutConfig:
    """Static structure of a site layout (hashable: pass it as a static argument / closure).

    ``tall_slots`` / ``low_slots`` are the padded object counts per kind, in the order of
    :data:`TALL_KINDS` / :data:`LOW_KINDS`. The feasibility grid covers ``[0, max_area]`` plus a
    two-cell border at ``grid_resolution``; ``params.area_size`` is clipped to ``max_area``.
    """

    max_zones: int = 6
    tall_slots: tuple[int, ...] = (6, 6, 4, 6, 8)
    low_slots: tuple[int, ...] = (8, 6, 6, 6, 8)
    placement_candidates: int = 16
    grid_resolution: float = 0.1
    max_area: tuple[float, float] = (45.0, 35.0)
    max_tries: int = 4
    thinning_rounds: int = 6
    random_wall_side: bool = True
    nav_resolution: float = 0.5  # m per cell of the navigation grid (SiteLayout.nav_fields)

    def __post_init__(self):
        if len(self.tall_slots) != len(TALL_KINDS) or len(self.low_slots) != len(LOW_KINDS):
            raise ValueError(f"tall_slots / low_slots need {len(TALL_KINDS)} / {len(LOW_KINDS)} counts")
        if min(self.tall_slots + self.low_slots) < 0 or self.max_zones < 1 or self.placement_candidates < 1:
            raise ValueError("slot counts must be >= 0, max_zones and placement_candidates >= 1")
        if not self.grid_resolution > 0 or not self.nav_resolution > 0 or min(self.max_area) <= 0:
            raise ValueError("grid_resolution, nav_resolution and max_area must be positive")
        if self.max_tries < 1 or self.thinning_rounds < 1:
            raise ValueError("max_tries and thinning_rounds must be >= 1")
        object.__setattr__(self, "tall_slots", tuple(int(n) for n in self.tall_slots))
        object.__setattr__(self, "low_slots", tuple(int(n) for n in self.low_slots))
        object.__setattr__(self, "max_area", tuple(float(a) for a in self.max_area))

    # Static, derived tables (numpy).
    @cached_property
    def object_spec_index(self) -> np.ndarray:
        """Index into :data:`OBJECT_KINDS` of every object slot (slots grouped by kind)."""
        return np.repeat(np.arange(len(OBJECT_KINDS)), self.tall_slots + self.low_slots)

    @property
    def num_objects(self) -> int:
        return len(self.object_spec_index)

    @cached_property
    def object_kinds(self) -> np.ndarray:
        return np.array([int(OBJECT_KINDS[i].kind) for i in self.object_spec_index], np.int32)

    @cached_property
    def object_tall(self) -> np.ndarray:
        return np.array([OBJECT_KINDS[i].tall for i in self.object_spec_index], bool)

    def group_objects(self, group: str) -> np.ndarray:
        return np.array([j for j, i in enumerate(self.object_spec_index) if OBJECT_KINDS[i].group == group], np.int32)

    @property
    def grid_border(self) -> float:
        return 2 * self.grid_resolution

    @property
    def grid_origin(self) -> tuple[float, float]:
        return (-self.grid_border, -self.grid_border)

    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the feasibility / occupancy grid (static)."""
        cols = int(math.ceil((self.max_area[0] + 2 * self.grid_border) / self.grid_resolution - 1e-6))
        rows = int(math.ceil((self.max_area[1] + 2 * self.grid_border) / self.grid_resolution - 1e-6))
        return rows, cols

    @property
    def nav_shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the navigation grid (static): ``[0, max_area]`` at ``nav_resolution``, its
        cell ``(0, 0)`` with its lower-left corner at the origin."""
        cols = int(math.ceil(self.max_area[0] / self.nav_resolution - 1e-6))
        rows = int(math.ceil(self.max_area[1] / self.nav_resolution - 1e-6))
        return rows, cols


DEFAULT_CONFIG = SiteLayoutConfig()


def _array(*values):
    return dataclasses.field(default_factory=lambda: jnp.asarray(values, jnp.float32))


@struct.dataclass
class SiteLayoutParams:
    """Traced layout parameters (a curriculum may move, sweep or vmap any of them). Metres, radians."""

    area_size: Array = _array(45.0, 35.0)  # (W, H), clipped to config.max_area
    num_zones: Array = 4  # active work zones, clipped to [1, config.max_zones]
    zone_spacing: Array = 5.0
    wall_offset_min: Array = 0.5  # formwork wall distance from the boundary
    wall_offset_max: Array = 3.0
    zone_depth: Array = 1.0  # zone centre (workers) from the formwork wall
    zone_access_offset: Array = 1.5  # robot's zone access point, beyond the zone centre
    bench_distance_min: Array = 15.0  # bench centre to the centroid of the active zone centres
    bench_distance_max: Array = 20.0
    bench_max_angle: Array = 0.6  # bearing of the bench from the wall normal
    bench_half_extent: Array = _array(1.0, 0.4)
    bench_access_gap: Array = 0.4  # free gap between the robot's disc at the bench access point and the bench
    num_tall: Array = 24  # requested tall objects (ladders, columns, frames, stacks, boxes)
    num_low: Array = 24  # requested low objects (tools, piles, waste, sockets, cables)
    tall_mix: Array = _array(1.0, 1.0, 1.0, 1.0, 1.0)  # weights in TALL_KINDS order
    low_mix: Array = _array(1.0, 1.0, 1.0, 1.0, 1.0)  # weights in LOW_KINDS order
    passage_width: Array = 1.4  # minimum gap between objects, and objects to walls / bench
    access_clearance: Array = 1.5  # keep-out radius around zone centres and access points
    work_strip_clearance: Array = 1.5  # keep-out half-width along the line of zone centres
    robot_radius: Array = 0.6  # for the feasibility check (Husky circumscribed radius)
    # the navigation function (SiteLayout.nav_fields, jaxnav.navigation)
    nav_min_clearance: Array = 0.4  # m: navigation cells closer to clutter are blocked
    nav_comfort_clearance: Array = 1.2  # m: beyond this a cell costs its length
    nav_clearance_weight: Array = 3.0  # extra cost per metre at nav_min_clearance


@struct.dataclass
class SiteObjects:
    """The clutter objects, one slot per object (kind-grouped, ``config.object_spec_index``).

    ``size`` as in :class:`KindSpec`; ``mask`` = placed; ``requested`` = asked for by the params.
    """

    center: Array  # (N, 2)
    angle: Array  # (N,)
    size: Array  # (N, 2)
    height: Array  # (N,)
    kind: Array  # (N,) int32, Kind codes
    tall: Array  # (N,) bool
    mask: Array  # (N,) bool
    requested: Array  # (N,) bool


@struct.dataclass
class SiteLayout:
    """One generated (or batched) site layout. See the module docstring for the frame and rules.

    ``clutter`` holds *every* static obstacle: segments ``[4 boundary walls, formwork wall,
    cables...]``, boxes ``[workbench, ladders, frames, stacks, boxes, tools, sockets...]``, circles
    ``[columns, piles, waste...]``; ``segment_kind`` / ``box_kind`` / ``circle_kind`` (Kind codes)
    and the matching ``*_height`` arrays describe each slot so sensing can tell low from tall.
    """

    area_size: Array  # (2,)
    wall_side: Array  # () int: 0 top, 1 bottom, 2 left, 3 right
    walls_start: Array  # (4, 2)
    walls_end: Array  # (4, 2)
    formwork_start: Array  # (2,)
    formwork_end: Array  # (2,)
    zone_centers: Array  # (Z, 2), sequential along the formwork wall
    zone_access: Array  # (Z, 2)
    zone_mask: Array  # (Z,) bool
    bench_center: Array  # (2,)
    bench_half_extent: Array  # (2,)
    bench_angle: Array  # ()
    bench_access: Array  # (2,)
    objects: SiteObjects
    clutter: Clutter
    segment_kind: Array  # (S,) int32
    segment_height: Array  # (S,)
    box_kind: Array  # (B,) int32
    box_height: Array  # (B,)
    circle_kind: Array  # (C,) int32
    circle_height: Array  # (C,)
    feasible: Array  # () bool
    zone_reachable: Array  # (Z,) bool (inactive zones: False)
    nav_fields: Array  # (1 + Z, rows, cols) of config.nav_shape: cost to the bench access point, then to each
    # zone access point (jaxnav.navigation.cost_to_goal; see navigation_fields)
    nav_moves: Array  # (1 + Z, rows, cols) uint16: the fields' jaxnav.navigation.descent_moves (the local goal's)
    attempts: Array  # () int: layouts drawn
    thinning_rounds: Array  # () int: clutter thinning rounds applied

    @property
    def num_zones(self) -> Array:
        return jnp.sum(self.zone_mask, axis=-1)

    @property
    def bench_distance(self) -> Array:
        """Distance from the bench centre to the centroid of the active zone centres."""
        m = self.zone_mask[..., None]
        centroid = jnp.sum(jnp.where(m, self.zone_centers, 0.0), axis=-2) / jnp.maximum(jnp.sum(m, axis=-2), 1)
        return jnp.linalg.norm(self.bench_center - centroid, axis=-1)


# ---------------------------------------------------------------------------------------------
# Parameter construction from host values / CLI overrides.

_INT_PARAMS = ("num_zones", "num_tall", "num_low")


def make_params(**values) -> SiteLayoutParams:
    """Validated :class:`SiteLayoutParams` from host values (unknown names raise ``ValueError``)."""
    fields = {f.name for f in dataclasses.fields(SiteLayoutParams)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"unknown site layout parameters {unknown}; valid: {sorted(fields)}")
    defaults = SiteLayoutParams()
    out = {}
    for name in fields:
        default = np.asarray(getattr(defaults, name))
        value = np.asarray(values.get(name, default), np.float64)
        if value.shape != default.shape:
            raise ValueError(f"site layout parameter {name} must have shape {default.shape}, got {value.shape}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"site layout parameter {name} must be finite, got {value.tolist()}")
        if np.any(value < 0):
            raise ValueError(f"site layout parameter {name} must be >= 0, got {value.tolist()}")
        if name in _INT_PARAMS:
            if np.any(value != np.round(value)):
                raise ValueError(f"site layout parameter {name} must be an integer, got {value.tolist()}")
            out[name] = jnp.asarray(value, jnp.int32)
        else:
            out[name] = jnp.asarray(value, jnp.float32)
    p = {k: np.asarray(v) for k, v in out.items()}
    checks = [
        (p["num_zones"] >= 1, "num_zones must be >= 1"),
        (np.all(p["area_size"] > 0), "area_size must be positive"),
        (p["wall_offset_min"] <= p["wall_offset_max"], "wall_offset_min must be <= wall_offset_max"),
        (p["bench_distance_min"] <= p["bench_distance_max"], "bench_distance_min must be <= bench_distance_max"),
        (np.all(p["bench_half_extent"] > 0), "bench_half_extent must be positive"),
        (p["robot_radius"] > 0, "robot_radius must be positive"),
        (np.sum(p["tall_mix"]) > 0 or p["num_tall"] == 0, "tall_mix must have a positive weight"),
        (np.sum(p["low_mix"]) > 0 or p["num_low"] == 0, "low_mix must have a positive weight"),
    ]
    for ok, message in checks:
        if not ok:
            raise ValueError(f"site layout parameters: {message}")
    return SiteLayoutParams(**out)


def params_from_overrides(overrides: list[str] | None = None) -> SiteLayoutParams:
    """:func:`make_params` from OmegaConf dot-list overrides such as ``num_tall=30 area_size=[30,20]``."""
    from omegaconf import OmegaConf

    overrides = list(overrides or [])
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"overrides must look like name=value, got {bad}")
    values = OmegaConf.to_container(OmegaConf.from_dotlist(overrides)) if overrides else {}
    return make_params(**values)


def config_from_overrides(overrides: list[str] | None = None) -> SiteLayoutConfig:
    """A :class:`SiteLayoutConfig` from dot-list overrides such as ``grid_resolution=0.25``."""
    from omegaconf import OmegaConf

    overrides = list(overrides or [])
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"overrides must look like name=value, got {bad}")
    values = OmegaConf.to_container(OmegaConf.from_dotlist(overrides)) if overrides else {}
    fields = {f.name for f in dataclasses.fields(SiteLayoutConfig)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"unknown site layout config fields {unknown}; valid: {sorted(fields)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return SiteLayoutConfig(**values)
    except TypeError as error:
        raise ValueError(f"bad site layout config: {error}") from None


# ---------------------------------------------------------------------------------------------
# Generation.

# Canonical (u along the wall, v into the area) -> world: world = offset + M @ (u, v).
_SIDE_MATRICES = np.array([[[1, 0], [0, -1]], [[-1, 0], [0, 1]], [[0, 1], [1, 0]], [[0, -1], [-1, 0]]], np.float32)


def _side_transform(side: Array, width: Array, height: Array):
    matrix = jnp.asarray(_SIDE_MATRICES)[side]
    offsets = jnp.stack([jnp.stack([0.0, height]), jnp.stack([width, 0.0]), jnp.zeros(2), jnp.stack([width, height])])
    offset = offsets[side]
    return lambda uv: offset + uv @ matrix.T, matrix


def _uniform(key, lo, hi, shape=()):
    return lo + (hi - lo) * jax.random.uniform(key, shape)


def generate_layout(
    key: Array, params: SiteLayoutParams | None = None, config: SiteLayoutConfig = DEFAULT_CONFIG
) -> SiteLayout:
    """Draw one site layout and check its feasibility (``layout.feasible``). Jittable, vmappable.

    ``config`` is static (close over it or mark it static under ``jax.jit``).
    """
    params = SiteLayoutParams() if params is None else params
    parts, objects = _draw(key, params, config)
    return _with_navigation(_finish(parts, objects, params, config, attempts=1, thinning_rounds=0), params, config)


def _draw(key: Array, params: SiteLayoutParams, config: SiteLayoutConfig) -> tuple[dict, SiteObjects]:
    """The layout's structure (walls, zones, bench) and its placed objects; no feasibility check."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    keys = jax.random.split(key, 8)
    area = jnp.clip(f32(params.area_size), 1.0, jnp.asarray(config.max_area, jnp.float32))
    width, height = area[0], area[1]
    side = jax.random.randint(keys[0], (), 0, 4) if config.random_wall_side else jnp.asarray(0, jnp.int32)
    along = jnp.where(side < 2, width, height)
    depth = jnp.where(side < 2, height, width)
    to_world, matrix = _side_transform(side, width, height)

    # Formwork wall and zones (canonical frame).
    z = config.max_zones
    num_zones = jnp.clip(jnp.asarray(params.num_zones, jnp.int32), 1, z)
    spacing = f32(params.zone_spacing)
    span = (num_zones - 1) * spacing
    margin_u = 3.0
    u0 = margin_u + jax.random.uniform(keys[1]) * jnp.maximum(along - 2 * margin_u - span, 0.0)
    wall_v = _uniform(keys[2], f32(params.wall_offset_min), f32(params.wall_offset_max))
    zone_u = u0 + jnp.arange(z, dtype=jnp.float32) * spacing
    zone_mask = jnp.arange(z) < num_zones
    zone_v = wall_v + f32(params.zone_depth)
    zone_centers = jnp.stack([zone_u, jnp.full(z, zone_v)], -1)
    zone_access = jnp.stack([zone_u, jnp.full(z, zone_v + f32(params.zone_access_offset))], -1)
    extension = 2.0
    formwork_start = jnp.stack([jnp.clip(u0 - extension, 0.0, along), wall_v])
    formwork_end = jnp.stack([jnp.clip(u0 + span + extension, 0.0, along), wall_v])

    # Workbench at the drawn distance from the zone centroid.
    half = f32(params.bench_half_extent)
    distance = _uniform(keys[3], f32(params.bench_distance_min), f32(params.bench_distance_max))
    bearing = _uniform(keys[4], -f32(params.bench_max_angle), f32(params.bench_max_angle))
    centroid_u = u0 + 0.5 * span
    lo_u = half[0] + 1.5
    bench_u = jnp.clip(centroid_u + distance * jnp.sin(bearing), lo_u, jnp.maximum(along - lo_u, lo_u))
    dv = jnp.sqrt(jnp.maximum(distance**2 - (bench_u - centroid_u) ** 2, 0.0))
    bench_v = jnp.clip(zone_v + dv, zone_v, jnp.maximum(depth - half[1] - 1.0, zone_v))
    bench_center = jnp.stack([bench_u, bench_v])
    bench_access = bench_center - jnp.stack([0.0, half[1] + f32(params.robot_radius) + f32(params.bench_access_gap)])
    axis = matrix @ jnp.array([1.0, 0.0])

    corners = jnp.stack([jnp.zeros(2), jnp.stack([width, 0.0]), area, jnp.stack([0.0, height])])
    layout = dict(
        area_size=area,
        wall_side=side,
        walls_start=corners,
        walls_end=jnp.roll(corners, -1, axis=0),
        formwork_start=to_world(formwork_start),
        formwork_end=to_world(formwork_end),
        zone_centers=to_world(zone_centers),
        zone_access=to_world(zone_access),
        zone_mask=zone_mask,
        bench_center=to_world(bench_center),
        bench_half_extent=half,
        bench_angle=jnp.arctan2(axis[1], axis[0]),
        bench_access=to_world(bench_access),
    )
    return layout, _place_objects(keys[5], params, config, layout)


def _finish(parts: dict, objects: SiteObjects, params, config, attempts, thinning_rounds) -> SiteLayout:
    clutter, kinds_heights = _assemble_clutter(parts, objects, config)
    layout = SiteLayout(
        **parts,
        objects=objects,
        clutter=clutter,
        **kinds_heights,
        feasible=jnp.asarray(False),
        zone_reachable=jnp.zeros(config.max_zones, bool),
        nav_fields=jnp.zeros((1 + config.max_zones, *config.nav_shape), jnp.float32),
        nav_moves=jnp.zeros((1 + config.max_zones, *config.nav_shape), jnp.uint16),
        attempts=jnp.asarray(attempts, jnp.int32),
        thinning_rounds=jnp.asarray(thinning_rounds, jnp.int32),
    )
    feasible, zone_reachable = check_feasibility(layout, params, config)
    return layout.replace(feasible=feasible, zone_reachable=zone_reachable)


def _with_navigation(layout: SiteLayout, params, config: SiteLayoutConfig) -> SiteLayout:
    """``layout`` with its navigation fields and their descent moves; computed for a finished layout only, not
    for every redraw."""
    fields = navigation_fields(layout, params, config)
    return layout.replace(nav_fields=fields, nav_moves=navigation.descent_moves(fields, config.nav_resolution))


def navigation_clearance(layout: SiteLayout, config: SiteLayoutConfig = DEFAULT_CONFIG) -> Array:
    """Clearance (m) from every navigation cell centre (``config.nav_shape``) to the static clutter, low
    objects included (exact distances, :func:`jaxnav.geometry.signed_distance`); ``-1`` outside the area."""
    centres = cell_centers(config.nav_shape, config.nav_resolution, (0.0, 0.0))
    clutter = static_clutter(layout, include_low=True)
    flat = centres.reshape(-1, 2)
    clearance = jax.vmap(lambda p: geo.signed_distance(clutter, p))(flat).reshape(config.nav_shape)
    inside = jnp.all((centres > 0) & (centres < layout.area_size), axis=-1)
    return jnp.where(inside, clearance, -1.0).astype(jnp.float32)


def navigation_fields(
    layout: SiteLayout, params: SiteLayoutParams | None = None, config: SiteLayoutConfig = DEFAULT_CONFIG
) -> Array:
    """The site's navigation functions ``(1 + Z, rows, cols)``: the least path cost to the bench access point,
    then to each zone access point (inactive zones too), over :func:`navigation_clearance` with the
    ``nav_*`` cell costs of ``params`` (:mod:`jaxnav.navigation`). Computed once per layout, so an
    episode's reset and steps only look them up."""
    params = SiteLayoutParams() if params is None else params
    costs = navigation.cell_costs(
        navigation_clearance(layout, config),
        params.nav_min_clearance,
        params.nav_comfort_clearance,
        params.nav_clearance_weight,
    )
    goals = jnp.concatenate([layout.bench_access[None], layout.zone_access])
    return jax.vmap(lambda g: navigation.cost_to_goal(costs, g, (0.0, 0.0), config.nav_resolution))(goals)


def _spec_table(config: SiteLayoutConfig, attribute):
    return jnp.asarray(np.array([getattr(OBJECT_KINDS[i], attribute) for i in config.object_spec_index], np.float32))


def _requested_objects(key, params, config) -> Array:
    """Weighted sampling without replacement of ``num_tall`` tall and ``num_low`` low slots."""
    spec = config.object_spec_index
    tall = config.object_tall
    slots = np.array(config.tall_slots + config.low_slots, np.float32)
    mix = jnp.concatenate([jnp.asarray(params.tall_mix, jnp.float32), jnp.asarray(params.low_mix, jnp.float32)])
    weight = jnp.maximum(mix, 0.0)[spec] / jnp.asarray(np.maximum(slots, 1.0))[spec]
    race = jnp.log(jax.random.uniform(key, (config.num_objects,), minval=1e-12, maxval=1.0))
    race = jnp.where(weight > 0, race / jnp.where(weight > 0, weight, 1.0), -jnp.inf)
    requested = jnp.zeros(config.num_objects, bool)
    for members, count in ((tall, params.num_tall), (~tall, params.num_low)):
        score = jnp.where(jnp.asarray(members), race, -jnp.inf)
        order = jnp.argsort(-score)
        rank = jnp.zeros(config.num_objects, jnp.int32).at[order].set(jnp.arange(config.num_objects, dtype=jnp.int32))
        requested |= jnp.asarray(members) & (weight > 0) & (rank < jnp.asarray(count, jnp.int32))
    return requested


def _core(size: Array, groups: np.ndarray):
    """Rounded-box core half extents and rounding radius of every object from its size."""
    is_circle = jnp.asarray(groups == "circle")
    is_segment = jnp.asarray(groups == "segment")
    half = jnp.where(is_circle[:, None], 0.0, jnp.where(is_segment[:, None], size * jnp.array([1.0, 0.0]), size))
    rho = jnp.where(is_circle, size[:, 0], jnp.where(is_segment, size[:, 1], 0.0))
    return half, rho


def _rounded_gap(ca, ha, aa, ra, cb, hb, ab, rb) -> Array:
    """Exact gap between rounded oriented boxes (core box + rounding radius), broadcasting.

    Cores may be degenerate (a point for circles, a segment for walls and cables). Disjoint convex
    cores are closest at a vertex of one of them, so the core distance is the least of the eight
    vertex-to-box distances; overlap (where that would be wrong, e.g. two crossing frames) is
    caught by the separating-axis test. Zero or negative when the shapes touch or overlap.
    """
    corners_a = geo.box_corners(ca, ha, aa)  # (..., 4, 2)
    corners_b = geo.box_corners(cb, hb, ab)
    expand = lambda x: jnp.expand_dims(x, -2)  # noqa: E731
    a_to_b = geo.point_box_signed_distance(corners_a, expand(cb), expand(hb), jnp.asarray(ab)[..., None])
    b_to_a = geo.point_box_signed_distance(corners_b, expand(ca), expand(ha), jnp.asarray(aa)[..., None])
    distance = jnp.maximum(jnp.minimum(jnp.min(a_to_b, -1), jnp.min(b_to_a, -1)), 0.0)
    # Separating axes: the two axes of each box.
    axes_a = jnp.stack([jnp.cos(aa), jnp.sin(aa)], -1), jnp.stack([-jnp.sin(aa), jnp.cos(aa)], -1)
    axes_b = jnp.stack([jnp.cos(ab), jnp.sin(ab)], -1), jnp.stack([-jnp.sin(ab), jnp.cos(ab)], -1)
    offset = cb - ca
    separated = False
    for n in axes_a + axes_b:
        reach_a = ha[..., 0] * jnp.abs(jnp.sum(n * axes_a[0], -1)) + ha[..., 1] * jnp.abs(jnp.sum(n * axes_a[1], -1))
        reach_b = hb[..., 0] * jnp.abs(jnp.sum(n * axes_b[0], -1)) + hb[..., 1] * jnp.abs(jnp.sum(n * axes_b[1], -1))
        separated = separated | (jnp.abs(jnp.sum(n * offset, -1)) > reach_a + reach_b)
    return jnp.where(separated, distance, 0.0) - ra - rb


def _place_objects(key, params, config: SiteLayoutConfig, parts: dict) -> SiteObjects:
    n, k = config.num_objects, config.placement_candidates
    groups = np.array([OBJECT_KINDS[i].group for i in config.object_spec_index])
    keys = jax.random.split(key, 6)
    lo, hi = _spec_table(config, "size_lo"), _spec_table(config, "size_hi")
    size = lo + (hi - lo) * jax.random.uniform(keys[0], (n, 2))
    h_lo, h_hi = (_spec_table(config, "height")[:, i] for i in (0, 1))
    obj_height = h_lo + (h_hi - h_lo) * jax.random.uniform(keys[1], (n,))
    requested = _requested_objects(keys[2], params, config)
    core_half, rho = _core(size, groups)
    area = parts["area_size"]
    cand_pos = jax.random.uniform(keys[3], (n, k, 2)) * area
    cand_angle = jax.random.uniform(keys[4], (n, k), maxval=jnp.pi)
    order = jax.random.permutation(keys[5], n)
    passage = jnp.asarray(params.passage_width, jnp.float32)

    # Fixed obstacles for spacing: walls, formwork, bench (gap >= passage width); keep-outs (gap >= 0).
    def segment_rb(start, end):
        d = end - start
        half = jnp.stack([0.5 * jnp.linalg.norm(d, axis=-1), jnp.zeros(d.shape[:-1])], -1)
        return 0.5 * (start + end), half, jnp.arctan2(d[..., 1], d[..., 0])

    wc, wh, wa = segment_rb(
        jnp.concatenate([parts["walls_start"], parts["formwork_start"][None]]),
        jnp.concatenate([parts["walls_end"], parts["formwork_end"][None]]),
    )
    zm = parts["zone_mask"]
    first = parts["zone_centers"][0]
    last = parts["zone_centers"][jnp.maximum(jnp.sum(zm) - 1, 0)]
    sc, sh, sa = segment_rb(first[None], last[None])
    access_pts = jnp.concatenate([parts["zone_centers"], parts["zone_access"], parts["bench_access"][None]])
    na = len(access_pts)
    fixed_c = jnp.concatenate([wc, parts["bench_center"][None], sc, access_pts])
    fixed_h = jnp.concatenate([wh, parts["bench_half_extent"][None], sh, jnp.zeros((na, 2))])
    fixed_a = jnp.concatenate([wa, parts["bench_angle"][None], sa, jnp.zeros(na)])
    clear = jnp.asarray(params.access_clearance, jnp.float32)
    strip = jnp.asarray(params.work_strip_clearance, jnp.float32)[None]
    fixed_r = jnp.concatenate([jnp.zeros(6), strip, jnp.full(na, clear)])
    fixed_gap = jnp.concatenate([jnp.full(6, passage), jnp.zeros(1 + na)])
    fixed_mask = jnp.concatenate([jnp.ones(7, bool), zm, zm, jnp.ones(1, bool)])
    fixed_strict = jnp.arange(len(fixed_mask)) < 6

    def place(carry, i):
        center, angle, placed = carry
        pos, ang = cand_pos[i], cand_angle[i]  # (K, 2), (K,)
        h, r = core_half[i], rho[i]
        gap_fixed = _rounded_gap(pos[:, None], h, ang[:, None], r, fixed_c, fixed_h, fixed_a, fixed_r)  # (K, F)
        # Strictly positive against walls and the bench (never straddle a wall, even at passage 0).
        ok_fixed = jnp.all(((gap_fixed >= fixed_gap) & ((gap_fixed > 0) | ~fixed_strict)) | ~fixed_mask, axis=1)
        gap_obj = _rounded_gap(pos[:, None], h, ang[:, None], r, center, core_half, angle, rho)  # (K, N)
        ok_obj = jnp.all((gap_obj >= passage) | ~placed, axis=1)
        ok = ok_fixed & ok_obj
        choice = jnp.argmax(ok)
        success = requested[i] & ok[choice]
        center = center.at[i].set(jnp.where(success, pos[choice], center[i]))
        angle = angle.at[i].set(jnp.where(success, ang[choice], angle[i]))
        return (center, angle, placed.at[i].set(success)), None

    init = (cand_pos[:, 0], cand_angle[:, 0], jnp.zeros(n, bool))
    (center, angle, placed), _ = lax.scan(place, init, order)
    return SiteObjects(
        center=center,
        angle=angle,
        size=size,
        height=obj_height,
        kind=jnp.asarray(config.object_kinds),
        tall=jnp.asarray(config.object_tall),
        mask=placed,
        requested=requested,
    )


def _assemble_clutter(parts: dict, objects: SiteObjects, config: SiteLayoutConfig):
    seg, box, circ = (config.group_objects(g) for g in ("segment", "box", "circle"))
    kinds = config.object_kinds
    direction = jnp.stack([jnp.cos(objects.angle[seg]), jnp.sin(objects.angle[seg])], -1)
    half_length = objects.size[seg, 0][:, None]
    clutter = Clutter(
        segment_start=jnp.concatenate(
            [parts["walls_start"], parts["formwork_start"][None], objects.center[seg] - half_length * direction]
        ),
        segment_end=jnp.concatenate(
            [parts["walls_end"], parts["formwork_end"][None], objects.center[seg] + half_length * direction]
        ),
        segment_mask=jnp.concatenate([jnp.ones(_NUM_WALLS + 1, bool), objects.mask[seg]]),
        box_center=jnp.concatenate([parts["bench_center"][None], objects.center[box]]),
        box_half_extent=jnp.concatenate([parts["bench_half_extent"][None], objects.size[box]]),
        box_angle=jnp.concatenate([parts["bench_angle"][None], objects.angle[box]]),
        box_mask=jnp.concatenate([jnp.ones(1, bool), objects.mask[box]]),
        circle_center=objects.center[circ],
        circle_radius=objects.size[circ, 0],
        circle_mask=objects.mask[circ],
    )
    info = dict(
        segment_kind=jnp.asarray(
            np.concatenate([[Kind.WALL] * _NUM_WALLS, [Kind.FORMWORK], kinds[seg]]).astype(np.int32)
        ),
        segment_height=jnp.concatenate(
            [jnp.full(_NUM_WALLS, WALL_HEIGHT), jnp.full(1, FORMWORK_HEIGHT), objects.height[seg]]
        ),
        box_kind=jnp.asarray(np.concatenate([[Kind.WORKBENCH], kinds[box]]).astype(np.int32)),
        box_height=jnp.concatenate([jnp.full(1, WORKBENCH_HEIGHT), objects.height[box]]),
        circle_kind=jnp.asarray(kinds[circ].astype(np.int32)),
        circle_height=objects.height[circ],
    )
    return clutter, info


def with_objects(
    layout: SiteLayout,
    objects: SiteObjects,
    params: SiteLayoutParams | None = None,
    config: SiteLayoutConfig = DEFAULT_CONFIG,
) -> SiteLayout:
    """``layout`` with its clutter objects replaced (e.g. edited), clutter rebuilt, feasibility re-checked."""
    params = SiteLayoutParams() if params is None else params
    parts = {name: getattr(layout, name) for name in _PART_FIELDS}
    return _with_navigation(
        _finish(parts, objects, params, config, layout.attempts, layout.thinning_rounds), params, config
    )


_PART_FIELDS = (
    "area_size",
    "wall_side",
    "walls_start",
    "walls_end",
    "formwork_start",
    "formwork_end",
    "zone_centers",
    "zone_access",
    "zone_mask",
    "bench_center",
    "bench_half_extent",
    "bench_angle",
    "bench_access",
)


def _on_corridors(layout: SiteLayout, params: SiteLayoutParams, config: SiteLayoutConfig) -> Array:
    """Objects ``(N,)`` touching a straight corridor from the bench access point to an unreached
    active zone access point (a capsule of ``robot_radius`` plus two grid cells)."""
    obj = layout.objects
    groups = np.array([OBJECT_KINDS[i].group for i in config.object_spec_index])
    core_half, rho = _core(obj.size, groups)
    start, ends = layout.bench_access, layout.zone_access  # (2,), (Z, 2)
    delta = ends - start
    centre = 0.5 * (start + ends)
    half = jnp.stack([0.5 * jnp.linalg.norm(delta, axis=-1), jnp.zeros(len(ends))], -1)
    angle = jnp.arctan2(delta[:, 1], delta[:, 0])
    width = jnp.asarray(params.robot_radius, jnp.float32) + 2 * config.grid_resolution
    gap = _rounded_gap(
        obj.center[:, None], core_half[:, None], obj.angle[:, None], rho[:, None], centre, half, angle, width
    )  # (N, Z)
    blocked_zone = layout.zone_mask & ~layout.zone_reachable
    return obj.mask & jnp.any((gap <= 0) & blocked_zone, axis=1)


def generate_feasible_layout(
    key: Array, params: SiteLayoutParams | None = None, config: SiteLayoutConfig = DEFAULT_CONFIG
) -> SiteLayout:
    """A layout that is feasible, or flagged: redraw up to ``config.max_tries`` times, then thin the clutter.

    See "Repair strategy" in the module docstring. One bounded ``lax.while_loop`` whose body draws a
    fresh layout (while ``attempts < max_tries``) or thins the current one, then re-checks; the
    check is traced once. Jittable, vmappable (batched, every element pays the slowest's rounds).
    """
    params = SiteLayoutParams() if params is None else params
    template = jax.eval_shape(lambda k: generate_layout(k, params, config), key)
    blank = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)
    limit = config.max_tries + config.thinning_rounds

    def body(state):
        key, layout = state
        key, draw_key, thin_key = jax.random.split(key, 3)
        redraw = layout.attempts < config.max_tries
        fresh_parts, fresh_objects = _draw(draw_key, params, config)
        rounds = layout.thinning_rounds
        last = rounds + 1 >= config.thinning_rounds
        halve = jax.random.uniform(thin_key, layout.objects.mask.shape) < 0.5
        keep = jnp.where(rounds == 0, ~_on_corridors(layout, params, config), halve) & ~last
        thinned = layout.objects.replace(mask=layout.objects.mask & keep)
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(redraw, x, y), a, b)  # noqa: E731
        parts = pick(fresh_parts, {name: getattr(layout, name) for name in _PART_FIELDS})
        objects = pick(fresh_objects, thinned)
        new = _finish(
            parts,
            objects,
            params,
            config,
            layout.attempts + redraw,
            layout.thinning_rounds + (~redraw).astype(jnp.int32),
        )
        return key, new

    def cond(state):
        layout = state[1]
        return ~layout.feasible & (layout.attempts + layout.thinning_rounds < limit)

    _, layout = lax.while_loop(cond, body, (key, blank))
    return _with_navigation(layout, params, config)


# ---------------------------------------------------------------------------------------------
# Consumers: occupancy, feasibility, ORCA obstacle edges, per-primitive attributes.


def _low_kind(kind: Array) -> Array:
    return jnp.isin(kind, jnp.asarray(_LOW_KIND_CODES))


def static_clutter(layout: SiteLayout, include_low: bool = True) -> Clutter:
    """``layout.clutter``, optionally without the low objects (e.g. for a sensor that misses them)."""
    if include_low:
        return layout.clutter
    c = layout.clutter
    return c.replace(
        segment_mask=c.segment_mask & ~_low_kind(layout.segment_kind),
        box_mask=c.box_mask & ~_low_kind(layout.box_kind),
        circle_mask=c.circle_mask & ~_low_kind(layout.circle_kind),
    )


def primitive_attributes(layout: SiteLayout) -> tuple[Array, Array, Array]:
    """``(kind, height, low)`` of every clutter slot, concatenated in segments, boxes, circles order."""
    kind = jnp.concatenate([layout.segment_kind, layout.box_kind, layout.circle_kind], axis=-1)
    height = jnp.concatenate([layout.segment_height, layout.box_height, layout.circle_height], axis=-1)
    return kind, height, _low_kind(kind)


def layout_occupied(layout: SiteLayout, config: SiteLayoutConfig = DEFAULT_CONFIG, include_low: bool = True) -> Array:
    """Boolean occupancy ``(rows, cols)`` of ``config.grid_shape``: clutter (walls, bench, objects)
    rasterised, plus every cell whose centre lies outside the area."""
    shape, res, origin = config.grid_shape, config.grid_resolution, config.grid_origin
    occupied = rasterize_clutter(static_clutter(layout, include_low), shape, res, origin)
    centres = cell_centers(shape, res, origin)
    outside = jnp.any((centres < 0) | (centres > layout.area_size), axis=-1)
    return occupied | outside


def layout_occupancy(
    layout: SiteLayout, config: SiteLayoutConfig = DEFAULT_CONFIG, include_low: bool = True
) -> OccupancyGrid:
    """The layout as an :class:`~jaxnav.occupancy.OccupancyGrid` (with its distance field). Jittable."""
    occupied = layout_occupied(layout, config, include_low)
    return grid_from_occupied(occupied, config.grid_resolution, config.grid_origin)


def check_feasibility(
    layout: SiteLayout, params: SiteLayoutParams | None = None, config: SiteLayoutConfig = DEFAULT_CONFIG
) -> tuple[Array, Array]:
    """``(feasible (), zone_reachable (Z,))``: rasterise, inflate by ``params.robot_radius``, flood-fill
    from the bench access point; feasible when every active zone access point is reached."""
    params = SiteLayoutParams() if params is None else params
    occupied = layout_occupied(layout, config)
    start_ok, reached = maps.reachable_points(
        occupied,
        config.grid_resolution,
        config.grid_origin,
        layout.bench_access,
        layout.zone_access,
        jnp.asarray(params.robot_radius, jnp.float32),
    )
    reached = reached & layout.zone_mask & start_ok
    return start_ok & jnp.all(reached | ~layout.zone_mask), reached


def _unit(v: Array) -> Array:
    length = jnp.linalg.norm(v, axis=-1, keepdims=True)
    return jnp.where(length > 0, v / jnp.where(length > 0, length, 1.0), jnp.array([1.0, 0.0]))


def _polygon_edges(vertices: Array, mask: Array):
    """RVO2 edges of convex CCW polygons ``(P, k, 2)``, flattened polygon by polygon."""
    nxt = jnp.roll(vertices, -1, axis=-2)
    unit = _unit(nxt - vertices)
    k = vertices.shape[-2]
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    return dict(
        point=flat(vertices),
        next_point=flat(nxt),
        unit_dir=flat(unit),
        prev_dir=flat(jnp.roll(unit, 1, axis=-2)),
        next_dir=flat(jnp.roll(unit, -1, axis=-2)),
        mask=jnp.repeat(mask, k),
    )


def layout_obstacle_edges(layout: SiteLayout, circle_sides: int = 8, include_low: bool = True) -> ObstacleEdges:
    """The layout's clutter as ORCA obstacle edges (RVO2 semantics, :class:`jaxnav.orca.ObstacleEdges`).

    The jittable counterpart of :func:`jaxnav.orca.make_obstacle_edges`: segments become two-sided
    2-vertex polygons, boxes their CCW corner polygons, circles circumscribed ``circle_sides``-gons
    (so agents stay outside the true circle). Padded slots stay masked. ``2 S + 4 B +
    circle_sides * C`` edges, in segment, box, circle order.
    """
    c = geo._sanitize(static_clutter(layout, include_low))
    segments = jnp.stack([c.segment_start, c.segment_end], axis=1)  # (S, 2, 2)
    boxes = geo.box_polygons(c)  # (B, 4, 2)
    theta = 2 * jnp.pi * jnp.arange(circle_sides) / circle_sides
    ring = jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1) / jnp.cos(jnp.pi / circle_sides)
    circles = c.circle_center[:, None, :] + c.circle_radius[:, None, None] * ring  # (C, n, 2)
    groups = ((segments, c.segment_mask), (boxes, c.box_mask), (circles, c.circle_mask))
    parts = [_polygon_edges(p, m) for p, m in groups]
    merged = {name: jnp.concatenate([p[name] for p in parts]) for name in parts[0]}
    ones = jnp.ones_like(merged["mask"])
    return ObstacleEdges(convex=ones, next_convex=ones, **merged)


def placement_clutter(layout: SiteLayout, circle_sides: int = 8) -> Clutter:
    """The clutter of :func:`layout_obstacle_edges` as primitives, circles grown to their
    ``circle_sides``-gon's circumscribed radius: a point this clutter's signed distance puts ``d`` clear
    is at least ``d`` clear of every obstacle edge and inside no polygon (the workers' placement test)."""
    c = static_clutter(layout, include_low=True)
    return c.replace(circle_radius=c.circle_radius / np.cos(np.pi / circle_sides))


def unbatch(layout: SiteLayout, index: int) -> SiteLayout:
    """Layout ``index`` of a batched (vmapped) layout."""
    return jax.tree.map(lambda x: x[index], layout)


def canonical_params(params: SiteLayoutParams) -> SiteLayoutParams:
    """``params`` with int32 counts and float32 everything else (one jit cache entry for all values)."""
    return SiteLayoutParams(
        **{
            f.name: jnp.asarray(getattr(params, f.name), jnp.int32 if f.name in _INT_PARAMS else jnp.float32)
            for f in dataclasses.fields(SiteLayoutParams)
        }
    )


def stack_params(params_list) -> SiteLayoutParams:
    """Stack several :class:`SiteLayoutParams` into one batched pytree (leading axis)."""
    return jax.tree.map(lambda *x: jnp.stack(x), *[canonical_params(p) for p in params_list])


_SHAPES_LOCK = threading.Lock()


@functools.cache
def _layout_shapes(config: SiteLayoutConfig) -> SiteLayout:
    return jax.eval_shape(lambda key: generate_feasible_layout(key, SiteLayoutParams(), config), jax.random.key(0))


def layout_shapes(config: SiteLayoutConfig = DEFAULT_CONFIG) -> SiteLayout:
    """The abstract layout (``jax.ShapeDtypeStruct`` leaves) every generator call makes for ``config``:
    shapes are static (padded with masks), so one trace per config serves every params value. Tracing
    the generator costs seconds; callers that only need shapes (compiling the lab while its layouts are
    generated) share this one, and a caller arriving while another thread traces waits for it."""
    with _SHAPES_LOCK:
        return _layout_shapes(config)


def batched_layout_shapes(count: int, config: SiteLayoutConfig = DEFAULT_CONFIG) -> SiteLayout:
    """:func:`layout_shapes` with a leading axis of ``count`` (a batch of layouts)."""
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct((int(count),) + s.shape, s.dtype), layout_shapes(config))


@partial(jax.jit, static_argnums=(2, 3))
def _generate_batch(keys, params, config, feasible_only):
    fn = generate_feasible_layout if feasible_only else generate_layout
    return jax.vmap(fn, (0, 0, None))(keys, params, config)


def generate_layouts(
    key: Array,
    count: int,
    params: SiteLayoutParams | None = None,
    config: SiteLayoutConfig = DEFAULT_CONFIG,
    feasible: bool = True,
    batched_params: bool = False,
) -> SiteLayout:
    """Host convenience: ``count`` layouts (a batched pytree) from one key, jitted once per config.

    ``feasible`` picks :func:`generate_feasible_layout` over :func:`generate_layout`;
    ``batched_params`` says ``params`` has a leading axis of size ``count`` (see :func:`stack_params`).
    """
    params = canonical_params(SiteLayoutParams() if params is None else params)
    if not batched_params:  # one compiled variant per (config, feasible, count)
        params = jax.tree.map(lambda x: jnp.broadcast_to(x, (count,) + x.shape), params)
    keys = jax.random.split(key, count)
    return _generate_batch(keys, params, config, bool(feasible))


def generate_layouts_from_keys(
    keys: Array, params: SiteLayoutParams, config: SiteLayoutConfig = DEFAULT_CONFIG, feasible: bool = True
) -> SiteLayout:
    """One layout per key (``keys (N,)``) and per row of the batched ``params`` (leading axis ``N``), in one
    vmapped call: on a GPU one launch of the generator's loops instead of ``N``."""
    return _generate_batch(keys, canonical_params(params), config, bool(feasible))
