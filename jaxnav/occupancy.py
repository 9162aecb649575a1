"""Occupancy grids with a signed Euclidean distance field, computed in pure JAX.

Layout: ``occupied[row, col]`` with rows indexing y and columns indexing x, both increasing with
the world coordinate. ``origin`` is the world position of the lower-left corner of cell ``(0, 0)``,
so cell ``(row, col)`` covers ``origin + [col, col + 1) x [row, row + 1)`` times ``resolution`` and
its centre is ``origin + (col + 0.5, row + 0.5) * resolution``.

Distance convention (``OccupancyGrid.distance``): cells are squares, and the field approximates the
signed distance from each cell centre to the boundary of the occupied region. It is the exact
centre-to-centre Euclidean distance transform shifted by half a cell:

* free cell: ``(distance to the nearest occupied cell centre) - resolution / 2`` (>= resolution / 2);
* occupied cell: ``-((distance to the nearest free cell centre) - resolution / 2)`` (<= -resolution / 2).

The shift puts the zero level set on cell boundaries: between a free and an occupied neighbour
the interpolated field goes from ``+resolution / 2`` to ``-resolution / 2`` with unit slope instead
of from ``+resolution`` to ``-resolution``. A grid without any occupied cell has ``+FAR_DISTANCE``
everywhere; a fully occupied one ``-FAR_DISTANCE``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from jaxnav.geometry import FAR_DISTANCE, Clutter, signed_distance
from jaxnav.types import Array

_NONE = 2**30  # squared cell distance meaning "no target cell"; keeps int32 sums below 2**31
_MAX_SIDE = 2**15  # so that (side - 1)**2 + _NONE fits int32
_CHUNK_ELEMENTS = 2**22  # peak elements of one min-plus chunk (16 MiB of int32)
_HALF_CELL_MARGIN = 0.5 * (1 + 1e-3)  # rasterisation threshold, in cells


@struct.dataclass
class OccupancyGrid:
    """A 2-D occupancy grid and its signed distance field (conventions in the module docstring)."""

    occupied: Array  # (H, W) bool
    distance: Array  # (H, W) float32, metres
    origin: Array  # (2,) world (x, y) of cell (0, 0)'s lower-left corner
    resolution: Array  # () metres per cell

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(H, W)`` = (rows along y, columns along x), static."""
        return self.occupied.shape[-2:]


def distance_transform(occupied: Array, resolution=1.0) -> Array:
    """Exact Euclidean distance ``(H, W)`` from each cell centre to the nearest occupied cell centre.

    Zero on occupied cells, ``FAR_DISTANCE`` everywhere if no cell is occupied. Equals
    ``scipy.ndimage.distance_transform_edt(~occupied) * resolution``. Separable two-pass method
    (columns, then rows), each pass a brute-force min-plus over the whole line, chunked so peak
    memory stays bounded: O(H * W * (H + W)) time.
    """
    squared = _squared_cell_distance(jnp.asarray(occupied, bool))
    found = squared < _NONE
    cells = jnp.sqrt(jnp.where(found, squared, 0).astype(jnp.float32))
    return jnp.where(found, cells * jnp.asarray(resolution, jnp.float32), FAR_DISTANCE)


def signed_distance_field(occupied: Array, resolution=1.0) -> Array:
    """Signed, half-cell-shifted distance field ``(H, W)`` (see module docstring)."""
    occupied = jnp.asarray(occupied, bool)
    half = 0.5 * jnp.asarray(resolution, jnp.float32)

    def shifted(edt):
        return jnp.where(edt >= FAR_DISTANCE, FAR_DISTANCE, edt - half)

    to_occupied = shifted(distance_transform(occupied, resolution))
    to_free = shifted(distance_transform(~occupied, resolution))
    return jnp.where(occupied, -to_free, to_occupied)


def grid_from_occupied(occupied: Array, resolution, origin) -> OccupancyGrid:
    """Jittable :class:`OccupancyGrid` constructor (no validation; e.g. per-episode layouts)."""
    occupied = jnp.asarray(occupied, bool)
    return OccupancyGrid(
        occupied=occupied,
        distance=signed_distance_field(occupied, resolution),
        origin=jnp.asarray(origin, jnp.float32),
        resolution=jnp.asarray(resolution, jnp.float32),
    )


def make_occupancy_grid(occupied, resolution, origin=(0.0, 0.0)) -> OccupancyGrid:
    """Build an :class:`OccupancyGrid` from host values, validating them outside jit.

    ``occupied`` is a 2-D array of bools (or of 0 / 1), indexed ``[row (y), col (x)]``.
    Raises ``ValueError`` for other shapes or values, a non-positive / non-finite resolution or a
    non-finite origin.
    """
    occ = np.asarray(occupied)
    if occ.ndim != 2 or min(occ.shape) == 0:
        raise ValueError(f"occupied must be a non-empty 2-D array, got shape {occ.shape}")
    if max(occ.shape) > _MAX_SIDE:
        raise ValueError(f"grid sides must be <= {_MAX_SIDE}, got {occ.shape}")
    if occ.dtype != bool:
        if not np.all((occ == 0) | (occ == 1)):
            raise ValueError("occupied must be boolean (or contain only 0 and 1)")
        occ = occ.astype(bool)
    resolution = np.asarray(resolution, np.float64)
    if resolution.ndim != 0 or not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a positive finite number, got {resolution}")
    origin = np.asarray(origin, np.float64)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin must be a finite (x, y) pair, got {origin}")
    return _grid_from_occupied_jit(occ, np.float32(resolution), origin.astype(np.float32))


def cell_centers(shape: tuple[int, int], resolution, origin) -> Array:
    """World coordinates ``(H, W, 2)`` of every cell centre; ``[..., 0]`` is x, ``[..., 1]`` is y."""
    rows, cols = shape
    resolution = jnp.asarray(resolution, jnp.float32)
    origin = jnp.asarray(origin, jnp.float32)
    x = origin[0] + (jnp.arange(cols, dtype=jnp.float32) + 0.5) * resolution
    y = origin[1] + (jnp.arange(rows, dtype=jnp.float32) + 0.5) * resolution
    return jnp.stack(jnp.meshgrid(x, y, indexing="xy"), axis=-1)


def rasterize_clutter(clutter: Clutter, shape: tuple[int, int], resolution, origin) -> Array:
    """Occupancy ``(H, W)`` of ``clutter``: a cell is occupied if its centre is within half a cell
    of a valid primitive (``signed_distance <= resolution / 2``), which also catches thin segments,
    or if it holds one of a primitive's anchor points (segment ends, box and circle centres).

    The threshold has a 0.1 % margin so that a primitive lying exactly on a cell boundary (e.g. a
    grid-aligned wall) marks the cells on both sides instead of, through rounding, neither. The
    anchors keep a primitive smaller than a cell from vanishing when it sits near a cell corner,
    farther than half a cell from every centre (a 1 cm post there would otherwise mark nothing).
    ``shape`` must be static (a Python tuple).

    The grid built from the result is conservative: its interpolated distance is the analytic
    :func:`jaxnav.geometry.signed_distance` minus about one cell (half from this dilation, half from
    the field's half-cell shift) and exceeds it by at most about half a cell; features less than
    about two cells apart merge.
    """
    centers = cell_centers(shape, resolution, origin)
    distance = jax.vmap(jax.vmap(signed_distance, (None, 0)), (None, 0))(clutter, centers)
    occupied = distance <= _HALF_CELL_MARGIN * jnp.asarray(resolution, jnp.float32)
    c = clutter
    anchors = jnp.concatenate([c.segment_start, c.segment_end, c.box_center, c.circle_center])
    valid = jnp.concatenate([c.segment_mask, c.segment_mask, c.box_mask, c.circle_mask])
    cell = jnp.floor((anchors - jnp.asarray(origin, jnp.float32)) / jnp.asarray(resolution, jnp.float32))
    rows, cols = shape
    inside = valid & (cell[:, 0] >= 0) & (cell[:, 0] < cols) & (cell[:, 1] >= 0) & (cell[:, 1] < rows)
    row = jnp.where(inside, cell[:, 1], rows).astype(jnp.int32)  # out of range: dropped
    col = jnp.where(inside, cell[:, 0], cols).astype(jnp.int32)
    return occupied.at[row, col].set(True, mode="drop")


def grid_distance(grid: OccupancyGrid, point: Array) -> Array:
    """Bilinear interpolation ``()`` of the signed distance field at world ``point``.

    Sampled at cell centres, so within half a cell of the map edge and beyond it the point is
    clamped onto the outermost centres: outside the map the field keeps its border values (it is
    *not* treated as occupied; put walls in the map if its edge is impassable).
    """
    rows, cols = grid.distance.shape
    fractional = (jnp.asarray(point, jnp.float32) - grid.origin) / grid.resolution - 0.5
    col = jnp.clip(fractional[0], 0.0, cols - 1)
    row = jnp.clip(fractional[1], 0.0, rows - 1)
    c0 = jnp.clip(jnp.floor(col), 0, max(cols - 2, 0)).astype(jnp.int32)
    r0 = jnp.clip(jnp.floor(row), 0, max(rows - 2, 0)).astype(jnp.int32)
    c1, r1 = jnp.minimum(c0 + 1, cols - 1), jnp.minimum(r0 + 1, rows - 1)
    fc, fr = col - c0, row - r0
    d = grid.distance
    bottom = (1 - fc) * d[r0, c0] + fc * d[r0, c1]
    top = (1 - fc) * d[r1, c0] + fc * d[r1, c1]
    return (1 - fr) * bottom + fr * top


def grid_disc_clearance(grid: OccupancyGrid, center: Array, radius: Array) -> Array:
    """Gap ``()`` between a disc and the occupied cells per the grid's field; ``<= 0`` means contact."""
    return grid_distance(grid, center) - radius


def _squared_cell_distance(occupied: Array) -> Array:
    """Exact squared distance (in cells, int32) to the nearest occupied cell; ``>= _NONE`` if none."""
    rows, cols = occupied.shape
    if max(rows, cols) > _MAX_SIDE:
        raise ValueError(f"grid sides must be <= {_MAX_SIDE}, got {occupied.shape}")
    f = jnp.where(occupied, 0, _NONE).astype(jnp.int32)
    f = _min_plus_along_rows(f)  # 1-D squared distance within each column
    return _min_plus_along_rows(f.T).T


def _min_plus_along_rows(f: Array) -> Array:
    """``out[i, x] = min_j (i - j)**2 + f[j, x]``, one chunk of output rows at a time."""
    n, width = f.shape
    j = jnp.arange(n, dtype=jnp.int32)

    def one_row(i):
        return jnp.min((i - j)[:, None] ** 2 + f, axis=0)

    batch = max(1, min(n, _CHUNK_ELEMENTS // max(n * width, 1)))
    return lax.map(one_row, j, batch_size=batch)


_grid_from_occupied_jit = jax.jit(grid_from_occupied)
