"""Tests for jaxnav.occupancy: EDT vs scipy, field conventions, interpolation, rasterisation, vmap/jit."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from jaxnav import geometry as geo
from jaxnav import occupancy as occ

# Module-level jitted functions: each (function, shape) pair compiles once for the whole file.
edt = jax.jit(occ.distance_transform)
signed_field = jax.jit(occ.signed_distance_field)
grid_from_occupied = jax.jit(occ.grid_from_occupied)
rasterize = jax.jit(occ.rasterize_clutter, static_argnums=1)
grid_distances = jax.jit(jax.vmap(occ.grid_distance, (None, 0)))
grid_clearances = jax.jit(jax.vmap(occ.grid_disc_clearance, (None, 0, 0)))
clutter_distances = jax.jit(jax.vmap(geo.signed_distance, (None, 0)))

FAR = geo.FAR_DISTANCE
HYPOTHESIS_SHAPE = (12, 9)


def random_grid(seed, shape, density):
    return np.random.default_rng(seed).random(shape) < density


def scipy_edt(occupied, resolution):
    """Distance from every cell centre to the nearest occupied one (scipy measures to zeros)."""
    return ndimage.distance_transform_edt(~occupied) * resolution


def reference_signed_field(occupied, resolution):
    half = resolution / 2
    return np.where(occupied, -(scipy_edt(~occupied, resolution) - half), scipy_edt(occupied, resolution) - half)


# ---------------------------------------------------------------------------------------------
# Distance transform.


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (7, 1), (6, 11), (23, 17)])
@pytest.mark.parametrize("density", [0.02, 0.3, 0.8, 1.0])
def test_distance_transform_matches_scipy(shape, density):
    occupied = random_grid(100 * shape[0] + shape[1] + int(1000 * density), shape, density)
    occupied.flat[len(occupied.flat) // 2] = True  # at least one occupied cell
    got = np.asarray(edt(occupied, 0.25))
    np.testing.assert_allclose(got, scipy_edt(occupied, 0.25), rtol=1e-6, atol=1e-6)
    assert got.dtype == np.float32 and np.all(got[occupied] == 0)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 1.0), st.sampled_from([0.05, 0.1, 1.0, 3.0]))
def test_distance_transform_and_signed_field_match_scipy(seed, density, resolution):
    occupied = random_grid(seed, HYPOTHESIS_SHAPE, density)
    if occupied.any():
        np.testing.assert_allclose(edt(occupied, resolution), scipy_edt(occupied, resolution), rtol=1e-6, atol=1e-6)
    if occupied.any() and not occupied.all():
        field = signed_field(occupied, resolution)
        np.testing.assert_allclose(field, reference_signed_field(occupied, resolution), rtol=1e-6, atol=1e-6)


def test_empty_and_full_grids():
    free = np.zeros(HYPOTHESIS_SHAPE, bool)
    np.testing.assert_array_equal(edt(free, 0.1), np.full(HYPOTHESIS_SHAPE, FAR, np.float32))
    np.testing.assert_array_equal(signed_field(free, 0.1), np.full(HYPOTHESIS_SHAPE, FAR, np.float32))
    full = np.ones(HYPOTHESIS_SHAPE, bool)
    np.testing.assert_array_equal(edt(full, 0.1), np.zeros(HYPOTHESIS_SHAPE, np.float32))
    np.testing.assert_array_equal(signed_field(full, 0.1), np.full(HYPOTHESIS_SHAPE, -FAR, np.float32))


def test_signed_field_convention_single_cell():
    occupied = np.zeros((5, 5), bool)
    occupied[2, 2] = True
    field = np.asarray(signed_field(occupied, 0.1))
    assert field[2, 2] == pytest.approx(-0.05)  # occupied, next to free cells: -half a cell
    assert field[2, 3] == pytest.approx(0.05)  # zero level set on the shared cell boundary
    assert field[3, 3] == pytest.approx(0.1 * math.sqrt(2) - 0.05)
    assert field[0, 0] == pytest.approx(0.1 * math.sqrt(8) - 0.05)
    inside = np.ones((5, 5), bool)
    inside[0, 0] = False
    assert float(signed_field(inside, 0.1)[4, 4]) == pytest.approx(-(0.1 * math.sqrt(32) - 0.05))


def test_distance_transform_large_grid_matches_scipy():
    occupied = random_grid(7, (256, 256), 0.001)  # sparse: long distances, several default chunks
    occupied[5, 250] = True
    np.testing.assert_allclose(edt(occupied, 0.05), scipy_edt(occupied, 0.05), rtol=1e-6, atol=1e-6)


def test_chunked_min_plus_matches_unchunked(monkeypatch):
    occupied = random_grid(3, (13, 10), 0.1)
    occupied[0, 0] = True
    reference = scipy_edt(occupied, 1.0)
    # 13 rows of 10 in chunks of 2 rows (13 % 2 leaves a remainder), then 10 of 13 in chunks of 2.
    monkeypatch.setattr(occ, "_CHUNK_ELEMENTS", 2 * 13 * 10)
    np.testing.assert_allclose(jax.jit(occ.distance_transform)(occupied, 1.0), reference, rtol=1e-6)
    monkeypatch.setattr(occ, "_CHUNK_ELEMENTS", 1)
    np.testing.assert_allclose(jax.jit(occ.distance_transform)(occupied, 1.0), reference, rtol=1e-6)


def test_distance_transform_vmaps_over_grids():
    grids = np.stack([random_grid(s, HYPOTHESIS_SHAPE, 0.2) for s in range(3)])
    grids[:, 0, 0] = True
    batched = jax.jit(jax.vmap(occ.distance_transform, (0, None)))(grids, 0.5)
    for g, got in zip(grids, np.asarray(batched)):
        np.testing.assert_allclose(got, scipy_edt(g, 0.5), rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Grid construction and validation.


def test_make_occupancy_grid_fields():
    occupied = random_grid(0, HYPOTHESIS_SHAPE, 0.3)
    grid = occ.make_occupancy_grid(occupied.astype(np.int64), 0.1, (-1.0, 2.0))  # 0 / 1 accepted
    assert grid.shape == HYPOTHESIS_SHAPE
    assert grid.occupied.dtype == jnp.bool_ and grid.distance.dtype == jnp.float32
    np.testing.assert_array_equal(grid.occupied, occupied)
    np.testing.assert_allclose(grid.distance, reference_signed_field(occupied, 0.1), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(grid.origin, [-1.0, 2.0])
    assert float(grid.resolution) == pytest.approx(0.1)
    jitted = grid_from_occupied(occupied, 0.1, jnp.array([-1.0, 2.0]))
    for a, b in zip(jax.tree.leaves(grid), jax.tree.leaves(jitted)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "occupied, resolution, origin, message",
    [
        (np.zeros(5, bool), 0.1, (0, 0), "2-D"),
        (np.zeros((2, 3, 4), bool), 0.1, (0, 0), "2-D"),
        (np.zeros((0, 4), bool), 0.1, (0, 0), "non-empty"),
        (np.full((3, 3), 2), 0.1, (0, 0), "boolean"),
        (np.full((3, 3), 0.5), 0.1, (0, 0), "boolean"),
        (np.zeros((3, 3), bool), 0.0, (0, 0), "resolution"),
        (np.zeros((3, 3), bool), -0.1, (0, 0), "resolution"),
        (np.zeros((3, 3), bool), np.nan, (0, 0), "resolution"),
        (np.zeros((3, 3), bool), np.inf, (0, 0), "resolution"),
        (np.zeros((3, 3), bool), (0.1, 0.1), (0, 0), "resolution"),
        (np.zeros((3, 3), bool), 0.1, (0, np.nan), "origin"),
        (np.zeros((3, 3), bool), 0.1, (0, 0, 0), "origin"),
    ],
)
def test_make_occupancy_grid_validation(occupied, resolution, origin, message):
    with pytest.raises(ValueError, match=message):
        occ.make_occupancy_grid(occupied, resolution, origin)


# ---------------------------------------------------------------------------------------------
# Interpolation.


@pytest.fixture(scope="module")
def small_grid():
    occupied = np.zeros((4, 6), bool)  # 4 rows along y, 6 columns along x
    occupied[1, 4] = True
    return occ.make_occupancy_grid(occupied, 0.5, (-1.0, 2.0))


def test_grid_distance_axes_and_closed_form(small_grid):
    # Centre of cell (row 1, col 4) is origin + ((4.5, 1.5) * 0.5) = (1.25, 2.75).
    points = jnp.array(
        [
            (1.25, 2.75),  # the occupied cell centre
            (1.5, 2.75),  # halfway to its right neighbour: on the boundary
            (1.25, 3.0),  # halfway to its upper neighbour
            (-0.25, 3.25),  # centre of cell (row 2, col 1): 3 columns left, 1 row up
            (100.0, 2.75),  # far right: clamped onto column 5
            (1.25, -100.0),  # far below: clamped onto row 0
            (-100.0, 100.0),  # far top-left: clamped onto cell (3, 0)
        ],
        jnp.float32,
    )
    expected = [-0.25, 0.0, 0.0, 0.5 * math.sqrt(10) - 0.25, 0.25, 0.25, 0.5 * math.sqrt(20) - 0.25]
    np.testing.assert_allclose(grid_distances(small_grid, points), expected, atol=1e-6)
    radii = jnp.full(len(points), 0.2, jnp.float32)
    np.testing.assert_allclose(grid_clearances(small_grid, points, radii), np.asarray(expected) - 0.2, atol=1e-6)


def test_grid_distance_matches_scipy_bilinear_with_clamping(small_grid):
    rng = np.random.default_rng(0)
    points = rng.uniform([-2.0, 1.0], [3.0, 5.0], (256, 2)).astype(np.float32)  # also outside the map
    got = np.asarray(grid_distances(small_grid, jnp.asarray(points)))
    # Continuous (row, col) index of a world point: cell centres sit at integer indices.
    index = (points - np.asarray(small_grid.origin)) / 0.5 - 0.5
    rows, cols = small_grid.shape
    index = np.clip(index, 0, [cols - 1, rows - 1])
    want = ndimage.map_coordinates(np.asarray(small_grid.distance, np.float64), [index[:, 1], index[:, 0]], order=1)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_grid_distance_single_row_and_column_grids():
    row = occ.make_occupancy_grid(np.array([[0, 0, 1, 0]]), 1.0)
    np.testing.assert_allclose(grid_distances(row, jnp.array([[2.5, 0.5], [0.5, 7.0], [3.0, -3.0]])), [-0.5, 1.5, 0.0])
    col = occ.make_occupancy_grid(np.array([[1], [0], [0]]), 1.0)
    np.testing.assert_allclose(grid_distances(col, jnp.array([[0.5, 0.5], [9.0, 2.0], [0.5, 1.0]])), [-0.5, 1.0, 0.0])


def test_grid_queries_vmap_over_grid_batches():
    members = [occ.make_occupancy_grid(random_grid(s, HYPOTHESIS_SHAPE, 0.2), 0.1 * (s + 1), (s, -s)) for s in range(3)]
    batch = jax.tree.map(lambda *leaves: jnp.stack(leaves), *members)
    points = jnp.asarray(np.random.default_rng(1).uniform(-1, 3, (16, 2)), jnp.float32)
    batched = jax.jit(jax.vmap(jax.vmap(occ.grid_distance, (None, 0)), (0, None)))(batch, points)
    for i, member in enumerate(members):
        np.testing.assert_array_equal(np.asarray(batched)[i], grid_distances(member, points))
    rebuilt = jax.jit(jax.vmap(occ.grid_from_occupied))(batch.occupied, batch.resolution, batch.origin)
    np.testing.assert_allclose(rebuilt.distance, batch.distance, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Rasterising clutter and cross-checking against the analytic distance.

RASTER_SHAPE = (10, 12)


def test_rasterize_circle_and_axes():
    c = geo.make_clutter(circles=[(1.0, 0.6, 0.3)], segments=[[(0.2, 1.5), (1.8, 1.5)]])
    grid = np.asarray(rasterize(c, RASTER_SHAPE, 0.2, jnp.zeros(2)))
    assert grid.shape == RASTER_SHAPE
    centres = np.asarray(occ.cell_centers(RASTER_SHAPE, 0.2, (0.0, 0.0)))
    np.testing.assert_allclose(centres[3, 5], [1.1, 0.7], atol=1e-6)  # [row, col] -> (x, y)
    circle = np.linalg.norm(centres - [1.0, 0.6], axis=-1) - 0.3 <= 0.1 + 1e-6
    # The wall at y = 1.5 runs through the centres of row 7, from column 0 to 9.
    wall = np.zeros(RASTER_SHAPE, bool)
    wall[7, 0:10] = True
    np.testing.assert_array_equal(grid, circle | wall)


def test_rasterize_grid_aligned_wall_marks_both_sides():
    c = geo.make_clutter(segments=[[(1.0, 0.0), (1.0, 2.0)]])  # on the boundary of columns 4 and 5
    grid = np.asarray(rasterize(c, RASTER_SHAPE, 0.2, jnp.zeros(2)))
    np.testing.assert_array_equal(np.flatnonzero(grid.any(axis=0)), [4, 5])
    assert grid[:, 4].all() and grid[:, 5].all()


def test_rasterize_marks_the_cell_of_a_primitive_smaller_than_a_cell():
    """A post or a short cable piece near a cell corner is farther than half a cell from every centre; its
    anchor cell is marked all the same (and a primitive off the map marks nothing)."""
    c = geo.make_clutter(segments=[[(0.4, 0.4), (0.402, 0.4)]], circles=[(1.005, 0.995, 0.01), (9.0, 9.0, 0.01)])
    grid = np.asarray(rasterize(c, RASTER_SHAPE, 0.2, jnp.zeros(2)))
    assert grid[2, 2] and grid[4, 5]  # the cells holding (0.4, 0.4) and (1.005, 0.995)
    assert grid.sum() == 2


CROSS_SHAPE, CROSS_RESOLUTION, CROSS_ORIGIN = (80, 80), 0.05, jnp.array([-2.0, -2.0])


def rasterized_grid(clutter):
    occupied = rasterize(clutter, CROSS_SHAPE, CROSS_RESOLUTION, CROSS_ORIGIN)
    return grid_from_occupied(occupied, CROSS_RESOLUTION, CROSS_ORIGIN)


def test_rasterized_grid_distance_agrees_with_clutter_within_a_cell():
    # Well-separated features (gaps of many cells), all inside the map.
    c = geo.make_clutter(
        segments=[[(-1.5, -1.5), (0.3, -0.3)], [(1.2, -1.6), (1.2, 1.0)]],
        boxes=[(-0.5, 0.8, 0.5, 0.3, 0.6)],
        circles=[(0.5, -1.0, 0.4)],
    )
    grid = rasterized_grid(c)
    points = jnp.asarray(np.random.default_rng(2).uniform(-1.7, 1.7, (4096, 2)), jnp.float32)
    analytic = np.asarray(clutter_distances(c, points))
    err = (np.asarray(grid_distances(grid, points)) - analytic) / CROSS_RESOLUTION
    assert np.all(err >= -1.5) and np.all(err <= 0.75), (err.min(), err.max())
    assert np.any(analytic < -0.1) and np.any(analytic > 0.5)  # samples inside and outside clutter


@st.composite
def random_clutter(draw):
    xy = st.floats(-1.4, 1.4)
    size = st.floats(0.05, 0.5)
    return geo.make_clutter(
        segments=[[(draw(xy), draw(xy)), (draw(xy) + 0.01, draw(xy))]],
        boxes=[(draw(xy), draw(xy), draw(size), draw(size), draw(st.floats(-3, 3)))],
        circles=[(draw(xy), draw(xy), draw(size))],
    )


@settings(max_examples=15, deadline=None)
@given(random_clutter(), st.integers(0, 2**31 - 1))
# a 1 cm segment at a cell corner, farther than half a cell from every centre (found by hypothesis in CI-like runs)
@example(
    geo.make_clutter(
        segments=[[(0.0, 0.0), (0.01, 0.0)]], boxes=[(0.0, 1.0, 0.5, 0.5, 0.0)], circles=[(0.0, 1.0, 0.5)]
    ),
    0,
)
def test_rasterized_grid_never_overestimates_clearance_by_more_than_interpolation_error(clutter, seed):
    """Rasterisation only merges nearby features (grid distance can be far too small), never the reverse."""
    grid = rasterized_grid(clutter)
    points = jnp.asarray(np.random.default_rng(seed).uniform(-1.8, 1.8, (1024, 2)), jnp.float32)
    err = (np.asarray(grid_distances(grid, points)) - np.asarray(clutter_distances(clutter, points))) / CROSS_RESOLUTION
    assert err.max() <= 0.75
