"""Tests for jaxnav.geometry: closed-form cases, brute-force cross-checks, masking, vmap/jit, validation.

XLA compile time dominates on CI, so every clutter query goes through one module-level jitted,
vmapped function (:data:`queries`) with a fixed ray count and, where possible, one padded clutter
shape (:data:`PAD`); each (function, shape) pair compiles once for the whole file.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxnav import geometry as geo

N_RAYS = 64  # fixed batch of (point, end, radius) queries
N_SAMPLES = 1024  # dense samples along each ray for brute-force checks
PAD = dict(max_segments=2, max_boxes=2, max_circles=2)


def _queries(clutter, points, ends, radii):
    """All clutter queries for a batch of rays: (signed distance, clearance, segment distance, sweep t)."""
    return (
        jax.vmap(geo.signed_distance, (None, 0))(clutter, points),
        jax.vmap(geo.disc_clearance, (None, 0, 0))(clutter, points, radii),
        jax.vmap(geo.segment_distance, (None, 0, 0))(clutter, points, ends),
        jax.vmap(geo.sweep_time_of_contact, (None, 0, 0, 0))(clutter, points, ends, radii),
    )


def _gradients(clutter, point, end, radius):
    """Per-ray gradients of signed distance, segment distance and sweep time w.r.t. the ray."""
    return (
        jax.grad(geo.signed_distance, argnums=1)(clutter, point),
        jax.grad(geo.segment_distance, argnums=(1, 2))(clutter, point, end),
        jax.grad(geo.sweep_time_of_contact, argnums=(1, 2, 3))(clutter, point, end, radius),
    )


queries = jax.jit(_queries)
gradients = jax.jit(jax.vmap(_gradients, (None, 0, 0, 0)))
dense_signed_distance = jax.jit(jax.vmap(jax.vmap(geo.signed_distance, (None, 0)), (None, 0)))
point_segment = jax.jit(geo.point_segment_distance)
segment_segment = jax.jit(geo.segment_segment_distance)
segment_segment_batch = jax.jit(jax.vmap(geo.segment_segment_distance))
point_box = jax.jit(geo.point_box_signed_distance)
box_corners = jax.jit(geo.box_corners)


def padded(**primitives) -> geo.Clutter:
    """Clutter padded to the shared test shape."""
    return geo.make_clutter(**primitives, **PAD)


def rays(points, ends=None, radii=0.0):
    """Pad up to ``N_RAYS`` rays (repeating the last one) so that ``queries`` never recompiles."""
    points = np.asarray(points, np.float32).reshape(-1, 2)
    n = len(points)
    ends = points if ends is None else np.asarray(ends, np.float32).reshape(n, 2)
    radii = np.broadcast_to(np.asarray(radii, np.float32), (n,))
    take = np.minimum(np.arange(N_RAYS), n - 1)
    return jnp.asarray(points[take]), jnp.asarray(ends[take]), jnp.asarray(radii[take])


def run(clutter, points, ends=None, radii=0.0):
    """``queries`` on up to ``N_RAYS`` rays, as numpy arrays trimmed to the rays given."""
    n = np.asarray(points).reshape(-1, 2).shape[0]
    return tuple(np.asarray(v)[:n] for v in queries(clutter, *rays(points, ends, radii)))


def p(*xy):
    return jnp.asarray(xy, jnp.float32)


# ---------------------------------------------------------------------------------------------
# Low-level primitives.


@pytest.mark.parametrize(
    "point, expected",
    [
        ((4.0, 4.0), math.sqrt(2.0)),  # corner region of [-1, 3] x [1, 3]
        ((2.0, 5.0), 2.0),  # top edge region
        ((-2.5, 2.5), 1.5),  # left edge region
        ((1.5, 2.2), -0.8),  # inside: nearest edge is the top one
        ((1.0, 2.0), -1.0),  # centre
        ((3.0, 2.0), 0.0),  # on the boundary
    ],
)
def test_point_box_axis_aligned(point, expected):
    d = point_box(p(*point), p(1.0, 2.0), p(2.0, 1.0), jnp.float32(0.0))
    assert float(d) == pytest.approx(expected, abs=1e-6)


def test_point_box_rotated():
    # A quarter turn swaps the half-extents.
    d = point_box(p(2.5, 0.0), p(0.0, 0.0), p(2.0, 1.0), jnp.float32(math.pi / 2))
    assert float(d) == pytest.approx(1.5, abs=1e-6)
    # A unit square turned by 45 degrees has a corner at (sqrt 2, 0).
    d = point_box(p(2.0, 0.0), p(0.0, 0.0), p(1.0, 1.0), jnp.float32(math.pi / 4))
    assert float(d) == pytest.approx(2.0 - math.sqrt(2.0), abs=1e-6)


def test_box_corners_counter_clockwise():
    corners = np.asarray(box_corners(p(1.0, 2.0), p(2.0, 1.0), jnp.float32(0.0)))
    np.testing.assert_allclose(corners, [[-1, 1], [3, 1], [3, 3], [-1, 3]], atol=1e-6)
    for angle in (0.3, 2.0, -2.5):
        corners = np.asarray(box_corners(p(1.0, 2.0), p(2.0, 1.0), jnp.float32(angle)))
        x, y = corners[:, 0], corners[:, 1]
        area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
        assert area == pytest.approx(8.0, rel=1e-5)  # positive shoelace area: CCW
        for corner in corners:  # every corner lies on the box boundary
            assert abs(float(point_box(jnp.asarray(corner), p(1.0, 2.0), p(2.0, 1.0), jnp.float32(angle)))) < 1e-5
    c = padded(boxes=[(1, 2, 2, 1, 0.3)])
    np.testing.assert_allclose(geo.box_polygons(c)[0], box_corners(p(1.0, 2.0), p(2.0, 1.0), jnp.float32(0.3)))


@pytest.mark.parametrize(
    "point, a, b, expected",
    [
        ((0.5, 2.0), (0.0, 0.0), (1.0, 0.0), 2.0),  # projects inside
        ((-3.0, 4.0), (0.0, 0.0), (1.0, 0.0), 5.0),  # beyond start
        ((4.0, -4.0), (0.0, 0.0), (1.0, 0.0), 5.0),  # beyond end
        ((3.0, 4.0), (0.0, 0.0), (0.0, 0.0), 5.0),  # zero-length segment
        ((0.25, 0.0), (0.0, 0.0), (1.0, 0.0), 0.0),  # on the segment
    ],
)
def test_point_segment_distance(point, a, b, expected):
    assert float(point_segment(p(*point), p(*a), p(*b))) == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize(
    "a0, a1, b0, b1, expected",
    [
        ((-1, 0), (1, 0), (0, -1), (0, 1), 0.0),  # crossing
        ((0, 0), (2, 0), (0.5, 1), (1.5, 1), 1.0),  # parallel, overlapping in x
        ((0, 0), (1, 0), (3, 1), (4, 1), math.sqrt(5.0)),  # parallel, offset along the axis
        ((0, 0), (1, 0), (2.5, 0), (4, 0), 1.5),  # collinear, disjoint
        ((0, 0), (2, 0), (1, 0), (3, 0), 0.0),  # collinear, overlapping
        ((0, 0), (2, 0), (1, 0), (1, 3), 0.0),  # T-junction touching
        ((0, 0), (1, 0), (2, -1), (2, 1), 1.0),  # skew, not crossing
        ((0, 0), (0, 0), (3, 4), (3, 4), 5.0),  # both degenerate
        ((0, 0), (0, 0), (-1, 1), (1, 1), 1.0),  # one degenerate
    ],
)
def test_segment_segment_closed_form(a0, a1, b0, b1, expected):
    d = segment_segment(p(*a0), p(*a1), p(*b0), p(*b1))
    d_swapped = segment_segment(p(*b1), p(*b0), p(*a1), p(*a0))
    assert float(d) == pytest.approx(expected, abs=1e-6)
    assert float(d_swapped) == pytest.approx(expected, abs=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_segment_segment_vs_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    ends = rng.uniform(-2, 2, (24, 4, 2)).astype(np.float32)
    ends[:4, 1] = ends[:4, 0] + 1e-3 * (ends[:4, 1] - ends[:4, 0])  # nearly degenerate
    ends[4:8, 3] = ends[4:8, 2] + (ends[4:8, 1] - ends[4:8, 0])  # parallel
    d = np.asarray(segment_segment_batch(*(jnp.asarray(ends[:, i]) for i in range(4))))
    s = np.linspace(0, 1, 101, dtype=np.float32)[:, None]
    for k in range(len(ends)):
        a = ends[k, 0] + s * (ends[k, 1] - ends[k, 0])
        b = ends[k, 2] + s * (ends[k, 3] - ends[k, 2])
        sampled = np.min(np.linalg.norm(a[:, None] - b[None], axis=-1))
        spacing = (np.linalg.norm(ends[k, 1] - ends[k, 0]) + np.linalg.norm(ends[k, 3] - ends[k, 2])) / 100
        assert d[k] <= sampled + 1e-5
        assert d[k] >= sampled - spacing - 1e-5


segments_intersect_batch = jax.jit(jax.vmap(geo.segments_intersect))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_segments_intersect_is_segment_distance_zero(seed):
    """On a small integer grid (exact orientations; touching, collinear and point segments are common) the
    orientation test says contact exactly where the distance is zero (below 1e-4: rounding of the exact 0)."""
    ends = np.random.default_rng(seed).integers(-3, 4, (256, 4, 2)).astype(np.float32)
    args = [jnp.asarray(ends[:, i]) for i in range(4)]
    d = np.asarray(segment_segment_batch(*args))
    hit = np.asarray(segments_intersect_batch(*args))
    np.testing.assert_array_equal(hit, d < 1e-4)
    assert hit.any() and (~hit).any()


# ---------------------------------------------------------------------------------------------
# Clutter queries: closed form.

SCENE = dict(segments=[[(0, 2), (2, 2)]], boxes=[(5, 0, 1, 1, 0.0)], circles=[(0, -3, 1)])


def test_signed_distance_takes_min_over_primitive_kinds():
    points = [(1.0, 1.5), (5.0, 0.1), (0.0, -1.5), (0.0, -3.0), (7.0, 3.0)]
    sd, clearance, _, _ = run(padded(**SCENE), points, radii=0.25)
    np.testing.assert_allclose(sd, [0.5, -0.9, 0.5, -1.0, math.sqrt(5.0)], atol=1e-6)
    np.testing.assert_allclose(clearance, sd - 0.25, atol=1e-6)


def test_signed_distance_gradient_is_unit_normal_and_finite_at_singular_points():
    c = padded(segments=[[(0, 2), (2, 2)]], boxes=[(5, 0, 1, 0.5, 0.4)], circles=[(0, -3, 1)])
    singular = [(0.0, -3.0), (5.0, 0.0), (1.0, 2.0), (0.0, 2.0)]  # circle/box centre, on the segment
    grad_sd = np.asarray(gradients(c, *rays([(0.6, -3.8), (1.0, 2.7)] + singular))[0])
    np.testing.assert_allclose(grad_sd[0], [0.6, -0.8], atol=1e-6)
    np.testing.assert_allclose(grad_sd[1], [0.0, 1.0], atol=1e-6)
    assert np.all(np.isfinite(grad_sd))


@pytest.mark.parametrize(
    "start, end, expected",
    [
        ((-1.0, 0.5), (2.0, 0.5), 1.5),  # nearest: the wall segment
        ((-1.0, 0.5), (3.0, 0.5), 1.0),  # nearest: the box face
        ((1.0, 0.0), (1.0, 3.0), 0.0),  # crosses the wall segment
        ((-1.0, -1.5), (2.0, -1.5), 0.5),  # nearest: the circle
        ((-3.0, -3.0), (3.0, -3.0), -1.0),  # through the circle centre
        ((3.0, 0.0), (7.0, 0.0), 0.0),  # through the box
        ((4.5, 0.2), (5.0, 0.1), -0.9),  # inside the box: the deeper endpoint
        ((3.0, 1.0), (4.0, 2.0), math.sqrt(0.5)),  # passes the box corner (4, 1)
    ],
)
def test_segment_distance_closed_form(start, end, expected):
    _, _, d, _ = run(padded(**SCENE), [start], [end])
    assert float(d[0]) == pytest.approx(expected, abs=1e-6)


CIRCLE = dict(circles=[(5.0, 0.0, 1.0)])
SWEEP_CASES = [
    (CIRCLE, (0, 0), (10, 0), 0.5, 0.35),  # head-on: contact at x = 3.5
    (CIRCLE, (0, 0), (3.5, 0), 0.5, 1.0),  # contact exactly at the end
    (CIRCLE, (0, 0), (3.0, 0), 0.5, math.inf),  # stops short
    (CIRCLE, (0, 0), (-10, 0), 0.5, math.inf),  # moving away
    (CIRCLE, (0, 0), (0, 0), 0.5, math.inf),  # not moving, free
    (CIRCLE, (3.6, 0), (0, 0), 0.5, 0.0),  # starts in contact, moving away
    (CIRCLE, (3.5, 0), (3.5, 9), 0.5, 0.0),  # starts exactly touching
    (CIRCLE, (0, 1.5), (10, 1.5), 0.5, 0.5),  # grazes the circle tangentially at x = 5
    (CIRCLE, (0, 1.51), (10, 1.51), 0.5, math.inf),  # just misses
    (dict(circles=[(0.0, 1.0, 0.5)]), (-2, 0), (2, 0), 0.5, 0.5),  # graze, exact arithmetic
    # Segment (capsule): side, end cap, along the axis, near miss of the end cap.
    (dict(segments=[[(2, -1), (2, 1)]]), (0, 0), (4, 0), 0.5, 0.375),
    (dict(segments=[[(2, 1), (2, 3)]]), (0, 0), (4, 0), 1.25, 0.3125),
    (dict(segments=[[(2, 0), (4, 0)]]), (0, 0), (4, 0), 0.5, 0.375),
    (dict(segments=[[(2, 1), (2, 3)]]), (0, 0), (4, 0), 0.99, math.inf),
    # Box (rounded box): face, corner disc, tangent to the top face, rotated corner first.
    (dict(boxes=[(3, 0, 1, 1, 0.0)]), (0, 0), (4, 0), 0.5, 0.375),
    (dict(boxes=[(3, 0, 1, 1, 0.0)]), (0, 1.3), (4, 1.3), 0.5, 0.4),
    (dict(boxes=[(3, 0, 1, 1, 0.0)]), (0, 1.5), (4, 1.5), 0.5, 0.5),
    (dict(boxes=[(3, 0, 1, 1, math.pi / 4)]), (0, 0), (4, 0), 0.5, (3 - math.sqrt(2) - 0.5) / 4),
    (dict(boxes=[(3, 0, 1, 1, 0.0)]), (0, 1.6), (4, 1.6), 0.5, math.inf),
    (dict(boxes=[(3, 0, 1, 1, 0.0)]), (0, 0), (4, 0), 0.0, 0.5),  # point sweep
]


@pytest.mark.parametrize("primitives, start, end, radius, expected", SWEEP_CASES)
def test_sweep_closed_form(primitives, start, end, radius, expected):
    t = float(run(padded(**primitives), [start], [end], radius)[3][0])
    if math.isinf(expected):
        assert t == math.inf
    else:
        assert t == pytest.approx(expected, abs=2e-6)


def test_sweep_gradients():
    c = padded(segments=[[(2, -1), (2, 1)]], boxes=[(3, 3, 1, 1, 0.3)], circles=[(0, 4, 1)])
    starts = [(0, 0), (0, 0), (2, 0), (0, 0), (0, 0)]
    ends = [(4, 0), (-4, 0), (2, -3), (0, 0), (0, 3)]
    grads = jax.tree.leaves(gradients(c, *rays(starts, ends, 0.5)))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    d_start, d_end, d_radius = (np.asarray(g)[0] for g in gradients(c, *rays(starts, ends, 0.5))[2])
    # Hitting the capsule side head-on: t = (1.5 - x0) / (x1 - x0) with x0 = 0, x1 = 4.
    np.testing.assert_allclose(d_start, [-(1 - 0.375) / 4, 0.0], atol=1e-6)
    np.testing.assert_allclose(d_end, [-0.375 / 4, 0.0], atol=1e-6)
    assert float(d_radius) == pytest.approx(-1 / 4, abs=1e-6)


# ---------------------------------------------------------------------------------------------
# Brute-force cross-checks on random clutter.

coordinate = st.floats(-2.5, 2.5, width=32)
half_size = st.floats(0.0625, 1.0, width=32)


@st.composite
def random_clutter(draw) -> geo.Clutter:
    counts = [draw(st.integers(0, 2)) for _ in range(3)]
    segments = [[(draw(coordinate), draw(coordinate)), (draw(coordinate), draw(coordinate))] for _ in range(counts[0])]
    boxes = [
        (draw(coordinate), draw(coordinate), draw(half_size), draw(half_size), draw(st.floats(-4, 4)))
        for _ in range(counts[1])
    ]
    circles = [(draw(coordinate), draw(coordinate), draw(half_size)) for _ in range(counts[2])]
    return padded(segments=[s for s in segments if s[0] != s[1]], boxes=boxes, circles=circles)


def random_rays(seed):
    rng = np.random.default_rng(seed)
    starts = rng.uniform(-3.5, 3.5, (N_RAYS, 2)).astype(np.float32)
    ends = rng.uniform(-3.5, 3.5, (N_RAYS, 2)).astype(np.float32)
    radii = rng.uniform(0.0, 0.6, N_RAYS).astype(np.float32)
    return starts, ends, radii


def dense_path(starts, ends):
    ts = np.linspace(0, 1, N_SAMPLES, dtype=np.float32)
    return ts, starts[:, None] + ts[None, :, None] * (ends - starts)[:, None]


@settings(max_examples=50, deadline=None)
@given(random_clutter(), st.integers(0, 2**31 - 1))
def test_sweep_matches_dense_sampling(clutter, seed):
    """The sweep time is a contact time (clearance ~0), with no sampled contact before it."""
    starts, ends, radii = random_rays(seed)
    toc = run(clutter, starts, ends, radii)[3]
    ts, path = dense_path(starts, ends)
    clear = np.asarray(dense_signed_distance(clutter, jnp.asarray(path))) - radii[:, None]
    contact = starts + np.where(np.isfinite(toc), toc, 0.0)[:, None] * (ends - starts)
    at_contact = run(clutter, contact, radii=radii)[1]
    tol = 2e-4
    assert np.all((toc == 0) | ((toc > 0) & (toc <= 1)) | (toc == np.inf))
    np.testing.assert_array_equal(toc == 0, clear[:, 0] <= 0)
    hit = np.isfinite(toc)
    assert np.all(at_contact[hit] <= tol)
    moving_hit = hit & (toc > 0)
    assert np.all(at_contact[moving_hit] >= -tol)  # first contact is on the boundary, not inside
    before = ts[None, :] < np.where(hit, toc, 2.0)[:, None] - 1e-4
    assert np.all(clear[before] > -tol)  # no earlier (or, for misses, any) sampled contact


@settings(max_examples=50, deadline=None)
@given(random_clutter(), st.integers(0, 2**31 - 1))
def test_segment_distance_matches_dense_sampling(clutter, seed):
    starts, ends, _ = random_rays(seed)
    d = run(clutter, starts, ends)[2]
    _, path = dense_path(starts, ends)
    lowest = np.asarray(dense_signed_distance(clutter, jnp.asarray(path))).min(axis=1)
    spacing = np.linalg.norm(ends - starts, axis=1) / (N_SAMPLES - 1)
    tol = 1e-4
    positive = d > tol  # positive values are exact: the min of the 1-Lipschitz SDF over the segment
    assert np.all(lowest[positive] >= d[positive] - tol)
    assert np.all(lowest[positive] <= d[positive] + spacing[positive] / 2 + tol)
    assert np.all(d[lowest < -tol] <= tol)  # a penetrating segment is reported as touching


segment_blocked_batch = jax.jit(jax.vmap(geo.segment_blocked, (None, 0, 0)))


@settings(max_examples=50, deadline=None)
@given(random_clutter(), st.integers(0, 2**31 - 1))
def test_segment_blocked_agrees_with_segment_distance(clutter, seed):
    """The cheap line-of-sight test is ``segment_distance <= 0`` except within rounding of contact."""
    starts, ends, _ = random_rays(seed)
    d = run(clutter, starts, ends)[2]
    blocked = np.asarray(segment_blocked_batch(clutter, jnp.asarray(starts), jnp.asarray(ends)))
    decided = np.abs(d) > 1e-4
    np.testing.assert_array_equal(blocked[decided], (d <= 0)[decided])


# ---------------------------------------------------------------------------------------------
# Masking, padding, empty groups, vmap over clutter batches.

SCENE_RAYS = random_rays(0)
TIGHT_SCENE = dict(segments=[[(-1, 2), (2, 2.5)]], boxes=[(1, -1, 0.5, 0.8, 0.7)], circles=[(2, 0, 0.6)])


def test_padding_does_not_change_results():
    tight = geo.make_clutter(**TIGHT_SCENE)
    loose = padded(**TIGHT_SCENE)
    assert (tight.max_segments, tight.max_boxes, tight.max_circles) == (1, 1, 1)
    assert (loose.max_segments, loose.max_boxes, loose.max_circles) == (2, 2, 2)
    results = run(tight, *SCENE_RAYS)
    for a, b in zip(results, run(loose, *SCENE_RAYS)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    t = results[3]
    assert np.any(t == 0) and np.any(t == np.inf) and np.any((t > 0) & (t <= 1))  # the rays are informative


def test_garbage_in_masked_slots_is_ignored_in_values_and_gradients():
    clean = padded(**TIGHT_SCENE)

    def poison(value, mask, garbage):
        mask = mask.reshape(mask.shape + (1,) * (value.ndim - mask.ndim))
        return jnp.where(mask, value, garbage)

    dirty = clean.replace(
        segment_start=poison(clean.segment_start, clean.segment_mask, jnp.nan),
        segment_end=poison(clean.segment_end, clean.segment_mask, jnp.nan),
        box_center=poison(clean.box_center, clean.box_mask, 0.5),  # right where the rays are
        box_half_extent=poison(clean.box_half_extent, clean.box_mask, jnp.inf),
        box_angle=poison(clean.box_angle, clean.box_mask, jnp.nan),
        circle_center=poison(clean.circle_center, clean.circle_mask, SCENE_RAYS[0][0]),
        circle_radius=poison(clean.circle_radius, clean.circle_mask, -jnp.inf),
    )
    for a, b in zip(run(clean, *SCENE_RAYS), run(dirty, *SCENE_RAYS)):
        np.testing.assert_array_equal(a, b)
    grads_clean = jax.tree.leaves(gradients(clean, *rays(*SCENE_RAYS)))
    grads_dirty = jax.tree.leaves(gradients(dirty, *rays(*SCENE_RAYS)))
    for gc, gd in zip(grads_clean, grads_dirty):
        assert np.all(np.isfinite(np.asarray(gd)))
        np.testing.assert_array_equal(gd, gc)


def test_masked_primitive_is_ignored():
    c = padded(circles=[(0, 0, 1), (5, 0, 1)])
    masked = c.replace(circle_mask=jnp.array([False, True]))
    sd, _, _, t = run(c, [(0.0, 0.0)], [(1.0, 0.0)], 0.5)
    assert (float(sd[0]), float(t[0])) == (-1.0, 0.0)
    sd, _, _, t = run(masked, [(0.0, 0.0)], [(1.0, 0.0)], 0.5)
    assert (float(sd[0]), float(t[0])) == (4.0, math.inf)


def test_empty_clutter_and_zero_size_groups():
    far = geo.FAR_DISTANCE
    for empty in (geo.empty_clutter(), padded(), geo.make_clutter(segments=[], circles=None)):
        assert not (empty.segment_mask.any() or empty.box_mask.any() or empty.circle_mask.any())
        values = [float(v[0]) for v in run(empty, [(1.0, 2.0)], [(-1.0, 0.5)], 0.5)]
        assert values == [far, far - 0.5, far, math.inf]
    no_segments = geo.make_clutter(boxes=[(3, 0, 1, 1, 0.0)], circles=[(-5, 0, 1)])
    assert (no_segments.max_segments, no_segments.segment_start.shape) == (0, (0, 2))
    sd, _, seg, t = run(no_segments, [(0, 0), (0, 0)], [(0, 3), (-10, 0)], 0.5)
    np.testing.assert_allclose(sd, [2.0, 2.0])
    np.testing.assert_allclose(seg, [2.0, -1.0])
    np.testing.assert_allclose(t, [math.inf, 0.35])


def test_vmap_over_clutter_batch_matches_loop():
    members = [
        padded(**TIGHT_SCENE),
        padded(circles=[(0, 0, 1)]),
        padded(segments=[[(-3, 0), (3, 0.5)]], boxes=[(0, 2, 1, 0.2, -0.3), (1, 1, 0.1, 0.1, 0.0)]),
    ]
    batch = jax.tree.map(lambda *leaves: jnp.stack(leaves), *members)
    assert batch.circle_mask.shape == (3, 2)
    batched = jax.jit(jax.vmap(_queries, (0, None, None, None)))(batch, *rays(*SCENE_RAYS))
    for i, member in enumerate(members):
        for got, want in zip(batched, run(member, *SCENE_RAYS)):
            np.testing.assert_allclose(np.asarray(got)[i], want, rtol=1e-6, atol=1e-6)


def test_outputs_are_float32_scalars():
    c, a, r = padded(**SCENE), p(0.0, 0.0), jnp.float32(0.3)
    for fn, args in (
        (geo.signed_distance, (c, a)),
        (geo.disc_clearance, (c, a, r)),
        (geo.segment_distance, (c, a, a)),
        (geo.sweep_time_of_contact, (c, a, a, r)),
    ):
        out = jax.eval_shape(fn, *args)
        assert out.shape == () and out.dtype == jnp.float32


# ---------------------------------------------------------------------------------------------
# Host-side construction and validation.


def test_make_clutter_formats_and_padding():
    a = geo.make_clutter(segments=[[(0, 0), (1, 2)]], max_segments=3)
    b = geo.make_clutter(segments=[(0, 0, 1, 2)], max_segments=3)
    for field in ("segment_start", "segment_end", "segment_mask"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(a.segment_mask, [True, False, False])
    np.testing.assert_array_equal(a.segment_end[0], [1, 2])
    assert a.segment_start.dtype == jnp.float32 and a.segment_mask.dtype == jnp.bool_
    assert (a.max_boxes, a.max_circles) == (0, 0)
    c = geo.make_clutter(boxes=[(1, 2, 0.5, 0.25, 0.1)], circles=[(3, 4, 0.5)], max_boxes=2)
    np.testing.assert_allclose(c.box_center[0], [1, 2])
    np.testing.assert_allclose(c.box_half_extent[0], [0.5, 0.25])
    np.testing.assert_allclose(c.box_angle[0], 0.1)
    np.testing.assert_array_equal(c.box_mask, [True, False])
    np.testing.assert_allclose(c.circle_center, [[3, 4]])
    np.testing.assert_allclose(c.circle_radius, [0.5])
    e = geo.empty_clutter(1, 2, 3)
    assert (e.max_segments, e.max_boxes, e.max_circles) == (1, 2, 3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(segments=[[(0, 0), (np.nan, 1)]]), "NaN or inf"),
        (dict(boxes=[(0, 0, 1, np.inf, 0)]), "NaN or inf"),
        (dict(circles=[(1e39, 0, 1)]), "NaN or inf"),  # overflows float32
        (dict(boxes=[(0, 0, 1, 1, np.nan)]), "NaN or inf"),
        (dict(segments=[[(1, 1), (1, 1)]]), "zero length"),
        (dict(boxes=[(0, 0, 0.0, 1, 0)]), "half-extents must be positive"),
        (dict(boxes=[(0, 0, 1, -1, 0)]), "half-extents must be positive"),
        (dict(circles=[(0, 0, 0.0)]), "radii must be positive"),
        (dict(circles=[(0, 0, -1.0)]), "radii must be positive"),
        (dict(circles=[(0, 0, 1), (2, 0, 1), (4, 0, 1)], max_circles=2), "3 circles given but the padded size is 2"),
        (dict(boxes=[(0, 0, 1, 1, 0)], max_boxes=0), "padded size is 0"),
        (dict(max_segments=-1), ">= 0"),
        (dict(segments=[(0, 0, 1)]), "shape"),
        (dict(circles=[(0, 0, 1, 2)]), "shape"),
        (dict(boxes=[[1, 2, 3, 4, 5, 6]]), "shape"),
    ],
)
def test_make_clutter_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        geo.make_clutter(**kwargs)


def test_sweep_with_precomputed_pieces_equals_building_them_per_query():
    """Pieces of the whole clutter, queried through a clutter that masks some of it out (the site's low
    objects), give the sweep of that masked clutter exactly."""
    rng = np.random.default_rng(11)
    clutter = geo.make_clutter(
        segments=[[0.0, 2.0, 3.0, 2.0], [1.0, -1.0, 1.5, -1.0]],
        boxes=[[2.0, 0.0, 0.5, 0.3, 0.7], [-2.0, 1.0, 0.2, 0.6, -0.3]],
        circles=[[-1.0, -2.0, 0.4]],
        max_segments=3,
        max_boxes=3,
        max_circles=2,
    )
    pieces = geo.sweep_pieces(clutter)
    masked = clutter.replace(
        box_mask=clutter.box_mask.at[1].set(False), segment_mask=clutter.segment_mask.at[0].set(False)
    )
    starts = jnp.asarray(rng.uniform(-4, 4, (256, 2)), jnp.float32)
    ends = starts + jnp.asarray(rng.normal(0, 1.5, (256, 2)), jnp.float32)
    sweep = jax.jit(jax.vmap(geo.sweep_time_of_contact, (None, 0, 0, None, None)))
    for c in (clutter, masked):
        want = sweep(c, starts, ends, jnp.float32(0.3), None)
        got = sweep(c, starts, ends, jnp.float32(0.3), pieces)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        assert 0 < np.mean(np.isfinite(np.asarray(want))) < 1
