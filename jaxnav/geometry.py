"""Static clutter (walls, pallets, barriers, columns) as fixed-size padded sets of 2-D primitives.

A :class:`Clutter` holds three padded groups: line segments (thin walls, fences), oriented boxes
(pallets, containers, site cabins) and circles (columns, drums). Each group has a boolean mask;
masked slots are ignored by every query, whatever data they hold (their data is replaced by a
benign primitive before any arithmetic, so NaN or garbage there cannot leak into values or
gradients). Any group may have padded size zero.

Conventions:

* Signed distances are negative inside a primitive. Segments have no interior, so their distance
  is unsigned.
* When no primitive is valid, distance queries return :data:`FAR_DISTANCE` (a large finite
  constant, so downstream arithmetic such as ``0 * d`` stays finite); distances are clamped to it.
* :func:`sweep_time_of_contact` returns ``+inf`` when the swept disc never touches clutter.
* Touching counts as contact: a clearance of exactly zero is a collision.

All queries take a single point / segment and a single :class:`Clutter`; batch them with
``jax.vmap``. They are float32, jittable and free of Python branching on traced values.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav.types import Array

FAR_DISTANCE = 1.0e6
"""Distance (m) reported when no clutter is present; every distance query is clamped to it."""


@struct.dataclass
class Clutter:
    """Padded sets of segments, oriented boxes and circles, each with a validity mask.

    A box is the rectangle of half-sizes ``box_half_extent`` centred at ``box_center`` and rotated
    counter-clockwise by ``box_angle`` (radians).
    """

    segment_start: Array  # (S, 2)
    segment_end: Array  # (S, 2)
    segment_mask: Array  # (S,) bool
    box_center: Array  # (B, 2)
    box_half_extent: Array  # (B, 2)
    box_angle: Array  # (B,)
    box_mask: Array  # (B,) bool
    circle_center: Array  # (C, 2)
    circle_radius: Array  # (C,)
    circle_mask: Array  # (C,) bool

    @property
    def max_segments(self) -> int:
        """Padded number of segment slots S (static)."""
        return self.segment_mask.shape[-1]

    @property
    def max_boxes(self) -> int:
        """Padded number of box slots B (static)."""
        return self.box_mask.shape[-1]

    @property
    def max_circles(self) -> int:
        """Padded number of circle slots C (static)."""
        return self.circle_mask.shape[-1]


def make_clutter(
    segments=None,
    boxes=None,
    circles=None,
    *,
    max_segments=None,
    max_boxes=None,
    max_circles=None,
) -> Clutter:
    """Build a padded :class:`Clutter` from Python / numpy values, validating them outside jit.

    Args:
      segments: ``(n, 2, 2)`` or ``(n, 4)`` rows ``(x0, y0, x1, y1)``.
      boxes: ``(n, 5)`` rows ``(cx, cy, half_x, half_y, angle)``.
      circles: ``(n, 3)`` rows ``(cx, cy, radius)``.
      max_segments, max_boxes, max_circles: padded sizes (default: exactly the number given).

    Raises ``ValueError`` for malformed shapes, NaN / inf, zero-length segments, non-positive box
    half-extents or circle radii, and more primitives than padded slots.
    """
    seg = _rows("segments", segments, 4, alt_shape=(2, 2))
    box = _rows("boxes", boxes, 5)
    circ = _rows("circles", circles, 3)
    degenerate = np.flatnonzero(np.all(seg[:, :2] == seg[:, 2:], axis=1))
    if degenerate.size:
        raise ValueError(f"segments {degenerate.tolist()} have zero length")
    if np.any(box[:, 2:4] <= 0):
        raise ValueError(f"box half-extents must be positive, got {box[:, 2:4].tolist()}")
    if np.any(circ[:, 2] <= 0):
        raise ValueError(f"circle radii must be positive, got {circ[:, 2].tolist()}")
    counts = len(seg), len(box), len(circ)
    s = _padded_size("segments", counts[0], max_segments)
    b = _padded_size("boxes", counts[1], max_boxes)
    c = _padded_size("circles", counts[2], max_circles)

    # Padding holds a benign unit primitive; queries also sanitise masked slots themselves.
    seg = _pad(seg, s, (0.0, 0.0, 1.0, 0.0))
    box = _pad(box, b, (0.0, 0.0, 1.0, 1.0, 0.0))
    circ = _pad(circ, c, (0.0, 0.0, 1.0))
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return Clutter(
        segment_start=f32(seg[:, 0:2]),
        segment_end=f32(seg[:, 2:4]),
        segment_mask=jnp.asarray(np.arange(s) < counts[0]),
        box_center=f32(box[:, 0:2]),
        box_half_extent=f32(box[:, 2:4]),
        box_angle=f32(box[:, 4]),
        box_mask=jnp.asarray(np.arange(b) < counts[1]),
        circle_center=f32(circ[:, 0:2]),
        circle_radius=f32(circ[:, 2]),
        circle_mask=jnp.asarray(np.arange(c) < counts[2]),
    )


def empty_clutter(max_segments: int = 0, max_boxes: int = 0, max_circles: int = 0) -> Clutter:
    """A :class:`Clutter` with the given padded sizes and every slot masked out."""
    return make_clutter(max_segments=max_segments, max_boxes=max_boxes, max_circles=max_circles)


# ---------------------------------------------------------------------------------------------
# Low-level primitives. They broadcast over leading axes ([..., 2] points).


def point_segment_distance(p: Array, a: Array, b: Array) -> Array:
    """Euclidean distance from point ``p`` to the closed segment ``a``-``b`` (``a == b`` allowed)."""
    return _safe_sqrt(_point_segment_distance_squared(p, a, b))


def _point_segment_distance_squared(p: Array, a: Array, b: Array) -> Array:
    ab = b - a
    length_sq = dot2(ab, ab)
    t = dot2(p - a, ab) / jnp.where(length_sq > 0, length_sq, 1.0)
    offset = p - (a + jnp.clip(t, 0.0, 1.0)[..., None] * ab)
    return dot2(offset, offset)


def segment_segment_distance(a0: Array, a1: Array, b0: Array, b1: Array) -> Array:
    """Euclidean distance between closed segments ``a0``-``a1`` and ``b0``-``b1``.

    Zero if they intersect. Two disjoint segments in the plane are closest at an endpoint of one
    of them, so the distance is the smallest of four point-segment distances unless the segments
    properly cross; parallel, collinear and zero-length segments need no special case.
    """
    da, db = a1 - a0, b1 - b0
    # Products of orientation signs, not of the orientations themselves, which could underflow.
    proper_crossing = (jnp.sign(_cross(da, b0 - a0)) * jnp.sign(_cross(da, b1 - a0)) < 0) & (
        jnp.sign(_cross(db, a0 - b0)) * jnp.sign(_cross(db, a1 - b0)) < 0
    )
    endpoint = jnp.minimum(
        jnp.minimum(point_segment_distance(a0, b0, b1), point_segment_distance(a1, b0, b1)),
        jnp.minimum(point_segment_distance(b0, a0, a1), point_segment_distance(b1, a0, a1)),
    )
    return jnp.where(proper_crossing, 0.0, endpoint)


def segments_intersect(a0: Array, a1: Array, b0: Array, b1: Array) -> Array:
    """bool: the closed segments ``a0``-``a1`` and ``b0``-``b1`` share a point (touching counts).

    ``segment_segment_distance(...) <= 0`` up to rounding at contact, from four orientations and no
    square roots or divisions (the orientation test of CLRS 33.1; point segments allowed).
    """
    da, db = a1 - a0, b1 - b0
    o1, o2 = _cross(da, b0 - a0), _cross(da, b1 - a0)
    o3, o4 = _cross(db, a0 - b0), _cross(db, a1 - b0)

    def within(p, q0, q1):  # p in the bounding box of q0-q1 (for a p on q's line: on the segment)
        lo, hi = jnp.minimum(q0, q1), jnp.maximum(q0, q1)
        return (
            (lo[..., 0] <= p[..., 0])
            & (p[..., 0] <= hi[..., 0])
            & (lo[..., 1] <= p[..., 1])
            & (p[..., 1] <= hi[..., 1])
        )

    proper = (((o1 > 0) & (o2 < 0)) | ((o1 < 0) & (o2 > 0))) & (((o3 > 0) & (o4 < 0)) | ((o3 < 0) & (o4 > 0)))
    return (
        proper
        | ((o1 == 0) & within(b0, a0, a1))
        | ((o2 == 0) & within(b1, a0, a1))
        | ((o3 == 0) & within(a0, b0, b1))
        | ((o4 == 0) & within(a1, b0, b1))
    )


def point_box_signed_distance(p: Array, center: Array, half_extent: Array, angle: Array) -> Array:
    """Exact signed distance from ``p`` to an oriented box (negative inside)."""
    # in split coordinates (the arithmetic of rotating by -angle, no stacked 2-vectors: see dot2)
    offset = p - center
    cos, sin = jnp.cos(-angle), jnp.sin(-angle)
    qx = jnp.abs(cos * offset[..., 0] - sin * offset[..., 1]) - half_extent[..., 0]
    qy = jnp.abs(sin * offset[..., 0] + cos * offset[..., 1]) - half_extent[..., 1]
    outside_x, outside_y = jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0)
    return _safe_sqrt(outside_x * outside_x + outside_y * outside_y) + jnp.minimum(jnp.maximum(qx, qy), 0.0)


def box_corners(center: Array, half_extent: Array, angle: Array) -> Array:
    """The four corners ``(..., 4, 2)`` of an oriented box in counter-clockwise order."""
    signs = jnp.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], jnp.float32)
    local = signs * half_extent[..., None, :]
    return center[..., None, :] + _rotate(local, angle[..., None])


def box_polygons(clutter: Clutter) -> Array:
    """Counter-clockwise corners ``(B, 4, 2)`` of every box slot (check ``clutter.box_mask``)."""
    return box_corners(clutter.box_center, clutter.box_half_extent, clutter.box_angle)


# ---------------------------------------------------------------------------------------------
# Clutter queries. Single point / segment, single Clutter; vmap for batches.


def signed_distance(clutter: Clutter, point: Array) -> Array:
    """Signed distance ``()`` from ``point`` to the nearest valid primitive (``FAR_DISTANCE`` if none)."""
    c = _sanitize(clutter)
    return _masked_min(
        FAR_DISTANCE,
        (point_segment_distance(point, c.segment_start, c.segment_end), c.segment_mask),
        (point_box_signed_distance(point, c.box_center, c.box_half_extent, c.box_angle), c.box_mask),
        (safe_norm2(point - c.circle_center) - c.circle_radius, c.circle_mask),
    )


def disc_clearance(clutter: Clutter, center: Array, radius: Array) -> Array:
    """Gap ``()`` between a disc (robot, worker) and clutter; ``<= 0`` means contact."""
    return signed_distance(clutter, center) - radius


def segment_distance(clutter: Clutter, start: Array, end: Array) -> Array:
    """Distance ``()`` from the segment ``start``-``end`` to clutter (line-of-sight, lidar rays).

    Positive values are the exact Euclidean distance. A value ``<= 0`` means the segment touches or
    penetrates clutter: for circles it is the signed distance of the segment's closest point to the
    centre, for segments 0, for boxes 0 when it crosses the boundary or else the (negative) signed
    distance of its deeper endpoint. ``FAR_DISTANCE`` when nothing is valid.
    """
    c = _sanitize(clutter)
    corners = box_polygons(c)
    # Segments and box edges in one batch of segment-segment tests.
    wall_start = jnp.concatenate([c.segment_start, corners.reshape(-1, 2)])
    wall_end = jnp.concatenate([c.segment_end, jnp.roll(corners, -1, axis=-2).reshape(-1, 2)])
    wall_mask = jnp.concatenate([c.segment_mask, jnp.repeat(c.box_mask, 4)])
    endpoints = jnp.stack([start, end])[:, None, :]
    inside = point_box_signed_distance(endpoints, c.box_center, c.box_half_extent, c.box_angle)
    return _masked_min(
        FAR_DISTANCE,
        (segment_segment_distance(start, end, wall_start, wall_end), wall_mask),
        (jnp.min(inside, axis=0), c.box_mask),
        (point_segment_distance(c.circle_center, start, end) - c.circle_radius, c.circle_mask),
    )


def segment_blocked(clutter: Clutter, start: Array, end: Array) -> Array:
    """``()`` bool: the closed segment ``start``-``end`` touches clutter (``segment_distance <= 0``).

    The same answer as :func:`segment_distance` up to rounding at a fraction of its cost (boxes are
    clipped in their own frame instead of measured edge by edge, segments tested by orientations,
    circles by squared distances): for line-of-sight tests.
    """
    c = _sanitize(clutter)
    motion = end - start
    axis = jnp.stack([jnp.cos(c.box_angle), jnp.sin(c.box_angle)], axis=-1)
    hits_box = jnp.isfinite(_rectangle_entry_time(start, motion, c.box_center, axis, c.box_half_extent))
    hits_segment = segments_intersect(start, end, c.segment_start, c.segment_end)
    hits_circle = _point_segment_distance_squared(c.circle_center, start, end) <= c.circle_radius * c.circle_radius
    return (
        jnp.any(hits_segment & c.segment_mask) | jnp.any(hits_box & c.box_mask) | jnp.any(hits_circle & c.circle_mask)
    )


@struct.dataclass
class SweepPieces:
    """The convex pieces of :func:`sweep_time_of_contact` before they grow by the disc's radius: a function of
    the clutter alone, so an episode with static clutter computes them once (``sweep_pieces``) instead of
    rebuilding (and writing out) the concatenated pieces on every step. Pieces of masked slots are unit
    primitives; the masks come from the clutter of each query."""

    disc_center: Array  # (D, 2): circles, segment starts, segment ends, box corners (4 per box)
    disc_radius: Array  # (D,): circle radii, 0 for the point discs
    rect_center: Array  # (R, 2): capsule bodies, then every box's x-slab, then every box's y-slab
    rect_axis: Array  # (R, 2): unit first axis
    rect_half: Array  # (R, 2): half sizes before growing


def sweep_pieces(clutter: Clutter) -> SweepPieces:
    """:class:`SweepPieces` of ``clutter`` (sanitised first)."""
    c = _sanitize(clutter)
    along = c.segment_end - c.segment_start
    length = safe_norm2(along)
    has_length = (length > 0)[:, None]
    segment_axis = jnp.where(has_length, along / jnp.where(has_length, length[:, None], 1.0), jnp.array([1.0, 0.0]))
    box_axis = jnp.stack([jnp.cos(c.box_angle), jnp.sin(c.box_angle)], axis=-1)
    n_disc_points = 2 * c.max_segments + 4 * c.max_boxes
    return SweepPieces(
        disc_center=jnp.concatenate([c.circle_center, c.segment_start, c.segment_end, box_polygons(c).reshape(-1, 2)]),
        disc_radius=jnp.concatenate([c.circle_radius, jnp.zeros(n_disc_points, jnp.float32)]),
        rect_center=jnp.concatenate([0.5 * (c.segment_start + c.segment_end), c.box_center, c.box_center]),
        rect_axis=jnp.concatenate([segment_axis, box_axis, box_axis]),
        rect_half=jnp.concatenate(
            [jnp.stack([0.5 * length, jnp.zeros_like(length)], axis=-1), c.box_half_extent, c.box_half_extent]
        ),
    )


def _rect_growth(clutter: Clutter) -> np.ndarray:
    """Which half size of each rectangle piece grows by the radius: a capsule body's width, a box's x-slab
    along its first axis, its y-slab along its second (static)."""
    n_seg, n_box = clutter.max_segments, clutter.max_boxes
    return (
        np.concatenate(
            [np.tile([0.0, 1.0], (n_seg, 1)), np.tile([1.0, 0.0], (n_box, 1)), np.tile([0.0, 1.0], (n_box, 1))]
        )
        .astype(np.float32)
        .reshape(-1, 2)
    )


def sweep_time_of_contact(
    clutter: Clutter, start: Array, end: Array, radius: Array, pieces: SweepPieces | None = None
) -> Array:
    """First fraction ``t`` in [0, 1] at which a disc moving linearly ``start -> end`` touches clutter.

    ``radius >= 0``. 0 if the disc already touches clutter at ``start`` (``disc_clearance <= 0``),
    ``+inf`` if it never does. Exact: the moving centre is tested against each primitive grown by
    ``radius`` (circle: larger circle; segment: capsule = two end discs + a rectangle; box: rounded
    box = two slab-expanded rectangles + four corner discs), taking the earliest entry into any of
    these convex pieces. Differentiable almost everywhere, with finite gradients. ``pieces``: this
    clutter's :func:`sweep_pieces` (of the same primitives; the masks are ``clutter``'s), if already known.
    """
    c = _sanitize(clutter)
    pieces = sweep_pieces(clutter) if pieces is None else pieces
    motion = end - start
    radius = jnp.asarray(radius, jnp.float32)
    disc_mask = jnp.concatenate([c.circle_mask, c.segment_mask, c.segment_mask, jnp.repeat(c.box_mask, 4)])
    rect_mask = jnp.concatenate([c.segment_mask, c.box_mask, c.box_mask])
    rect_half = pieces.rect_half + radius * _rect_growth(c)
    t = _masked_min(
        jnp.inf,
        (_disc_entry_time(start, motion, pieces.disc_center, pieces.disc_radius + radius), disc_mask),
        (_rectangle_entry_time(start, motion, pieces.rect_center, pieces.rect_axis, rect_half), rect_mask),
    )
    return jnp.where(disc_clearance(clutter, start, radius) <= 0, 0.0, t)


# ---------------------------------------------------------------------------------------------
# Helpers.


def dot2(u: Array, v: Array, keepdims: bool = False) -> Array:
    """``jnp.sum(u * v, axis=-1)``: for 2-vectors written ``u0 v0 + u1 v1``, the same arithmetic, which
    XLA's CPU backend runs several times faster than a reduction over a length-2 axis."""
    if jnp.shape(u)[-1:] == (2,) and jnp.shape(v)[-1:] == (2,):
        out = u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]
        return out[..., None] if keepdims else out
    return jnp.sum(u * v, axis=-1, keepdims=keepdims)


def norm2(v: Array, keepdims: bool = False) -> Array:
    """``jnp.linalg.norm(v, axis=-1)`` as ``sqrt(v0^2 + v1^2)`` for 2-vectors (see :func:`dot2`)."""
    if jnp.shape(v)[-1:] == (2,):
        return jnp.sqrt(dot2(v, v, keepdims))
    return jnp.linalg.norm(v, axis=-1, keepdims=keepdims)


def _cross(u: Array, v: Array) -> Array:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _safe_sqrt(x: Array) -> Array:
    """sqrt with zero (not inf / NaN) gradient at and below 0."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm2(v: Array) -> Array:
    """:func:`norm2` with a zero (not NaN) gradient at the zero vector."""
    return _safe_sqrt(dot2(v, v))


def _rotate(v: Array, angle: Array) -> Array:
    """Rotate vectors ``(..., 2)`` counter-clockwise by ``angle`` (broadcast over ``...``)."""
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    x, y = v[..., 0], v[..., 1]
    return jnp.stack([cos * x - sin * y, sin * x + cos * y], axis=-1)


def _disc_entry_time(p0: Array, motion: Array, center: Array, radius: Array) -> Array:
    """First t in [0, 1] with ``|p0 + t * motion - center| <= radius``; +inf if none."""
    m = p0 - center
    a = dot2(motion, motion)
    b = dot2(m, motion)
    c = dot2(m, m) - radius * radius
    disc = b * b - a * c
    approaching = (b < 0) & (disc >= 0)
    # Smaller root (-b - sqrt(disc)) / a in the cancellation-free form c / (-b + sqrt(disc)); the
    # denominator is > 0 whenever approaching, and it stays valid for a -> 0.
    t = c / jnp.where(approaching, -b + _safe_sqrt(disc), 1.0)
    return jnp.where(c <= 0, 0.0, jnp.where(approaching & (t <= 1), t, jnp.inf))


def _rectangle_entry_time(p0: Array, motion: Array, center: Array, axis: Array, half: Array) -> Array:
    """First t in [0, 1] with ``p0 + t * motion`` in an oriented rectangle; +inf if none.

    The rectangle has unit first axis ``axis`` and half-sizes ``half``; slab method in its frame, one
    slab at a time (a max / min over a length-2 axis is several times slower on XLA's CPU backend).
    """
    offset = p0 - center
    slabs = (
        (dot2(offset, axis), dot2(motion, axis), half[..., 0]),
        (_cross(axis, offset), _cross(axis, motion), half[..., 1]),
    )
    enter, leave = None, None
    for q0, dq, h in slabs:
        moving = dq != 0
        step = jnp.where(moving, dq, 1.0)
        t_lo, t_hi = (-h - q0) / step, (h - q0) / step
        inside = jnp.abs(q0) <= h
        near = jnp.where(moving, jnp.minimum(t_lo, t_hi), jnp.where(inside, -jnp.inf, jnp.inf))
        far = jnp.where(moving, jnp.maximum(t_lo, t_hi), jnp.where(inside, jnp.inf, -jnp.inf))
        enter = near if enter is None else jnp.maximum(enter, near)
        leave = far if leave is None else jnp.minimum(leave, far)
    hit = (enter <= leave) & (leave >= 0) & (enter <= 1)
    return jnp.where(hit, jnp.maximum(enter, 0.0), jnp.inf)


def _sanitize(clutter: Clutter) -> Clutter:
    """Replace masked slots by a unit primitive so their data cannot produce NaN values or grads."""

    def keep(mask, value, fill):
        mask = mask.reshape(mask.shape + (1,) * (value.ndim - mask.ndim))
        return jnp.where(mask, value, jnp.asarray(fill, value.dtype))

    sm, bm, cm = clutter.segment_mask, clutter.box_mask, clutter.circle_mask
    return clutter.replace(
        segment_start=keep(sm, clutter.segment_start, [0.0, 0.0]),
        segment_end=keep(sm, clutter.segment_end, [1.0, 0.0]),
        box_center=keep(bm, clutter.box_center, [0.0, 0.0]),
        box_half_extent=keep(bm, clutter.box_half_extent, [1.0, 1.0]),
        box_angle=keep(bm, clutter.box_angle, 0.0),
        circle_center=keep(cm, clutter.circle_center, [0.0, 0.0]),
        circle_radius=keep(cm, clutter.circle_radius, 1.0),
    )


def _masked_min(initial: float, *groups: tuple[Array, Array]) -> Array:
    """Min of ``initial`` and every value whose mask is set, over ``(values, mask)`` groups."""
    values = jnp.concatenate([v for v, _ in groups])
    mask = jnp.concatenate([m for _, m in groups])
    return jnp.min(values, initial=initial, where=mask)


def _rows(name: str, value, width: int, alt_shape: tuple | None = None) -> np.ndarray:
    if value is None:
        return np.zeros((0, width), np.float32)
    arr = np.asarray(value, np.float64)
    if arr.size == 0:
        return np.zeros((0, width), np.float32)
    if alt_shape is not None and arr.ndim == 1 + len(alt_shape) and arr.shape[1:] == alt_shape:
        arr = arr.reshape(len(arr), width)
    if arr.ndim != 2 or arr.shape[1] != width:
        expected = f"(n, {width})" + (f" or (n, {', '.join(map(str, alt_shape))})" if alt_shape else "")
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    with np.errstate(over="ignore"):
        arr = arr.astype(np.float32)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contain NaN or inf (after float32 conversion): {arr.tolist()}")
    return arr


def _padded_size(name: str, n: int, size) -> int:
    size = n if size is None else int(size)
    if size < 0:
        raise ValueError(f"padded number of {name} must be >= 0, got {size}")
    if n > size:
        raise ValueError(f"{n} {name} given but the padded size is {size}")
    return size


def _pad(rows: np.ndarray, size: int, fill) -> np.ndarray:
    out = np.tile(np.asarray(fill, np.float32), (size, 1))
    out[: len(rows)] = rows
    return out
