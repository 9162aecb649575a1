"""Navigation function on a grid: the geodesic cost to a goal, and the local goal it hands a local planner.

The local planners (DWA, SARL) look one step ahead; towards a goal 15-20 m away behind clutter
their "head for the goal" terms point straight at a wall. Like the global planner of a ROS
navigation stack, this module turns a clearance grid into a cost-to-goal field and the field into a
*local goal* a few metres along the best path; the planners steer for that instead.

**Cell costs** (:func:`cell_costs`). A cell whose centre is closer than ``min_clearance`` to clutter
is blocked (``inf``); beyond ``comfort_clearance`` a step costs its length; in between the cost
rises linearly to ``1 + clearance_weight`` at ``min_clearance``, so paths keep away from clutter
where there is room and still thread passages near the robot's threshold width.

**Cost to goal** (:func:`cost_to_goal`): the least cost of an 8-connected path from each cell to
the goal's cell, a step out of a cell costing its length (``resolution`` or ``sqrt(2) resolution``)
times that cell's cost (so blocked cells are unreachable and the goal cell's own cost never counts). Exact for that graph: Bellman-Ford relaxations in which one iteration
sweeps all eight directions with a min-plus associative scan each (a straight run of any length
costs one sweep), repeated until nothing changes; the iterations needed are the number of direction
changes of the optimal paths, not their length. ``inf`` where the goal cannot be reached.

**Local goal** (:func:`local_goal`): from the robot's cell (or, when that cell is blocked because the
robot stands closer to clutter than ``min_clearance``, the best reachable cell within two cells), follow the steepest
descent of the field for ``lookahead`` metres; its end cell's centre is the local goal. Where the
field says the goal is within ``lookahead``, or no reachable cell is near, the goal itself. A field is
fixed for a layout's life, so its :func:`descent_moves` (each cell's start choice and steepest-descent
neighbour) can be computed once with it; :func:`local_goal` then follows them, with the same answer.

Grids are ``(H, W)`` = rows along y, columns along x; cell ``(r, c)`` has its centre at
``origin + resolution * (c + 0.5, r + 0.5)`` (the convention of :mod:`jaxnav.occupancy`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxnav import geometry
from jaxnav.maps import point_cell

Array = jax.Array

_SQRT2 = float(np.sqrt(2.0))
_NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], np.int32)
_NEIGHBOUR_STEP = np.linalg.norm(_NEIGHBOURS, axis=1).astype(np.float32)


def cell_costs(clearance: Array, min_clearance, comfort_clearance, clearance_weight) -> Array:
    """Cost per metre of entering each cell (``inf`` = blocked) from its centre's ``clearance`` (m)."""
    clearance = jnp.asarray(clearance, jnp.float32)
    span = jnp.maximum(comfort_clearance - min_clearance, 1e-6)
    closeness = jnp.clip((comfort_clearance - clearance) / span, 0.0, 1.0)
    return jnp.where(clearance >= min_clearance, 1.0 + clearance_weight * closeness, jnp.inf).astype(jnp.float32)


def _min_plus_scan(values: Array, steps: Array) -> Array:
    """Along the last axis: ``out[i] = min(values[i], out[i - 1] + steps[i])`` (``out[-1] = inf``)."""

    def combine(earlier, later):
        a1, b1 = earlier
        a2, b2 = later
        return a1 + a2, jnp.minimum(b2, b1 + a2)

    _, out = lax.associative_scan(combine, (steps, values), axis=-1)
    return out


@functools.cache
def _diagonal_lines(rows: int, cols: int) -> np.ndarray:
    """Flat cell indices ``(rows + cols - 1, rows)`` of the grid's diagonals ``(r, c) -> (r + 1, c + 1)``,
    ``rows * cols`` (a padding slot) where a line runs off the grid."""
    line = np.arange(rows + cols - 1)[:, None]  # c - r + rows - 1
    r = np.arange(rows)[None, :]
    c = line - (rows - 1) + r
    inside = (c >= 0) & (c < cols)
    return np.where(inside, r * cols + np.clip(c, 0, cols - 1), rows * cols).astype(np.int32)


def _sweep_diagonal(values: Array, steps: Array, flip_cols: bool, reverse: bool) -> Array:
    rows, cols = values.shape
    if flip_cols:
        values, steps = values[:, ::-1], steps[:, ::-1]
    index = _diagonal_lines(rows, cols)
    pad = jnp.array([jnp.inf], jnp.float32)
    line_values = jnp.concatenate([values.ravel(), pad])[index]
    line_steps = jnp.concatenate([steps.ravel(), pad])[index]
    if reverse:
        line_values, line_steps = line_values[:, ::-1], line_steps[:, ::-1]
    swept = _min_plus_scan(line_values, line_steps)
    if reverse:
        swept = swept[:, ::-1]
    out = jnp.full(rows * cols + 1, jnp.inf, jnp.float32).at[index.ravel()].min(swept.ravel())[:-1]
    out = jnp.minimum(values.ravel(), out).reshape(rows, cols)
    return out[:, ::-1] if flip_cols else out


def _sweep(values: Array, costs: Array, resolution) -> Array:
    """One relaxation in all eight directions (rows, columns, both diagonals, both ways)."""
    straight = resolution * costs
    diagonal = _SQRT2 * resolution * costs
    for transpose in (False, True):
        v, s = (values.T, straight.T) if transpose else (values, straight)
        v = _min_plus_scan(v, s)
        v = _min_plus_scan(v[:, ::-1], s[:, ::-1])[:, ::-1]
        values = v.T if transpose else v
    for flip_cols in (False, True):
        for reverse in (False, True):
            values = _sweep_diagonal(values, diagonal, flip_cols, reverse)
    return values


def cost_to_goal(costs: Array, goal: Array, origin, resolution: float, max_iters: int = 64) -> Array:
    """The least path cost ``(H, W)`` from each cell to the cell of ``goal`` (world ``(x, y)``); ``inf``
    where unreachable. ``max_iters`` bounds the relaxations (each one resolves another turn of the
    paths; layouts need far fewer). Jittable, vmappable."""
    costs = jnp.asarray(costs, jnp.float32)
    row, col, _ = point_cell(goal, origin, resolution, costs.shape)
    start = jnp.full(costs.shape, jnp.inf, jnp.float32).at[row, col].set(0.0)

    def body(carry):
        values, _, it = carry
        new = _sweep(values, costs, resolution)
        return new, jnp.any(new < values), it + 1

    values, _, _ = lax.while_loop(lambda c: c[1] & (c[2] < max_iters), body, (start, jnp.bool_(True), 0))
    return values


_WINDOW_ROWS, _WINDOW_COLS = (a.ravel() for a in np.meshgrid(np.arange(-2, 3), np.arange(-2, 3), indexing="ij"))
_WINDOW_CENTRE = 12
_STAY = len(_NEIGHBOURS)  # a move code: no lower neighbour


def _window_costs(resolution: float) -> np.ndarray:
    """What reaching each cell of the 5 x 5 start window costs from its centre (float32, as local_goal adds it)."""
    return resolution * np.hypot(_WINDOW_ROWS, _WINDOW_COLS).astype(np.float32)


def _shifted(field: Array, dr: int, dc: int) -> Array:
    """``field[..., r + dr, c + dc]`` at every cell, ``inf`` off the grid."""
    rows, cols = field.shape[-2:]
    pad = [(0, 0)] * (field.ndim - 2) + [(2, 2), (2, 2)]
    padded = jnp.pad(field, pad, constant_values=jnp.inf)
    return padded[..., 2 + dr : 2 + dr + rows, 2 + dc : 2 + dc + cols]


def descent_moves(field: Array, resolution: float) -> Array:
    """What :func:`local_goal` decides at each cell of ``field`` (``(..., H, W)``), precomputed: ``uint16`` codes
    ``start * 16 + step``, ``start`` the index into the 5 x 5 window of the cell a descent from here begins at
    and ``step`` the index into the 8 neighbours of the steepest-descent move out of this cell (``8``: none is
    lower; bit fields, as an integer division is slow on XLA's CPU backend). A field is fixed for a layout's life, so the per-step local goal follows these instead of
    comparing neighbours (about 15 lookups instead of 121); the answer is the same."""
    field = jnp.asarray(field, jnp.float32)
    window = jnp.stack(
        [
            _shifted(field, int(dr), int(dc)) + cost
            for dr, dc, cost in zip(_WINDOW_ROWS, _WINDOW_COLS, _window_costs(resolution))
        ]
    )
    start = jnp.where(jnp.isfinite(window[_WINDOW_CENTRE]), _WINDOW_CENTRE, jnp.argmin(window, axis=0))
    around = jnp.stack([_shifted(field, int(dr), int(dc)) for dr, dc in _NEIGHBOURS])
    step = jnp.argmin(around, axis=0)
    lower = jnp.take_along_axis(around, step[None], axis=0)[0] < field
    return (start * 16 + jnp.where(lower, step, _STAY)).astype(jnp.uint16)


def local_goal(
    field: Array,
    origin,
    resolution: float,
    position: Array,
    goal: Array,
    lookahead,
    max_steps: int = 12,
    field_index=None,
    moves=None,
    clutter=None,
    radius=0.0,
    clearance=0.0,
) -> Array:
    """The point ``lookahead`` metres (at most ``max_steps`` cells) down the field from ``position``
    (world ``(x, y)``), or ``goal`` where the goal is nearer along the field or nothing near is
    reachable. ``field``: :func:`cost_to_goal` of the goal, or a stack ``(G, H, W)`` of fields with
    ``field_index`` choosing one (looked up in place: nothing is copied). ``moves``: the field's
    :func:`descent_moves` (same shape), if precomputed: the same answer from far fewer lookups.

    With ``clutter`` (a :class:`jaxnav.geometry.Clutter`) the local goal is the farthest cell of that descent
    the robot can drive to in a straight line: the segment from ``position`` to it keeps a disc of ``radius``
    at least ``clearance`` from the clutter (or no closer than the robot is now, when it already stands
    nearer); the first cell of the descent if none is. The field bends around clutter, so a point
    ``lookahead`` metres along it can lie behind an object; a planner heading straight for it drives into the
    object and stalls there. Jittable, vmappable."""
    rows, cols = field.shape[-2:]

    def at(table, r, c):
        return table[r, c] if field_index is None else table[field_index, r, c]

    def value(r, c):  # the field at cells (r, c), inf off the grid
        inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        return jnp.where(inside, at(field, jnp.clip(r, 0, rows - 1), jnp.clip(c, 0, cols - 1)), jnp.inf)

    row, col, _ = point_cell(position, origin, resolution, (rows, cols))
    window_rows, window_cols = jnp.asarray(_WINDOW_ROWS), jnp.asarray(_WINDOW_COLS)
    offsets, steps = jnp.asarray(_NEIGHBOURS), jnp.asarray(_NEIGHBOUR_STEP)
    # the start: the robot's cell, or the best reachable cell within two cells (robot close to clutter)
    if moves is None:
        window = value(row + window_rows, col + window_cols) + _window_costs(resolution)
        best = jnp.where(jnp.isfinite(window[_WINDOW_CENTRE]), _WINDOW_CENTRE, jnp.argmin(window))
        start_value = window[best]
    else:
        best = at(moves, row, col).astype(jnp.int32) >> 4
        start_value = (
            value(row + window_rows[best], col + window_cols[best]) + jnp.asarray(_window_costs(resolution))[best]
        )
    start_row, start_col = row + window_rows[best], col + window_cols[best]

    def descend(carry, _):  # one cell down the field, while short of the lookahead
        r, c, here, travelled = carry
        if moves is None:
            around = value(r + offsets[:, 0], c + offsets[:, 1])
            k = jnp.argmin(around)
            lower, lower_value = around[k] < here, around[k]
        else:  # a descent stays on the grid (off it is inf), so (r, c) index the moves directly
            code = at(moves, r, c).astype(jnp.int32) & 15
            lower, k = code < _STAY, jnp.minimum(code, _STAY - 1)
            lower_value = here  # read once at the end instead
        move = lower & (travelled < lookahead)
        r = jnp.where(move, r + offsets[k, 0], r)
        c = jnp.where(move, c + offsets[k, 1], c)
        carry = (r, c, jnp.where(move, lower_value, here), travelled + jnp.where(move, resolution * steps[k], 0.0))
        return carry, (r, c)

    start = (start_row, start_col, value(start_row, start_col), jnp.float32(0.0))
    (end_row, end_col, end_value, _), (path_rows, path_cols) = lax.scan(
        descend, start, None, length=max_steps, unroll=True
    )  # one fused kernel, not max_steps launches
    if moves is not None:
        end_value = value(end_row, end_col)
    centre = lambda r, c: jnp.stack(  # noqa: E731
        [origin[0] + resolution * (c + 0.5), origin[1] + resolution * (r + 0.5)], axis=-1
    )
    end = centre(end_row, end_col)
    if clutter is not None:  # the farthest descent cell in straight-line reach
        position = jnp.asarray(position, jnp.float32)
        points = centre(path_rows, path_cols).astype(jnp.float32)  # (max_steps, 2), repeats once the descent stops
        floor = jnp.minimum(clearance, geometry.disc_clearance(clutter, position, radius)) - 1e-4
        gaps = jax.vmap(lambda p: geometry.segment_distance(clutter, position, p))(points) - radius
        visible = gaps >= floor
        farthest = jnp.where(jnp.any(visible), max_steps - 1 - jnp.argmax(visible[::-1]), 0)
        end = points[farthest]
    near_goal = start_value <= lookahead  # costs are >= 1 per metre: the goal is within lookahead metres
    use_goal = near_goal | ~jnp.isfinite(start_value) | (end_value <= 0.0)
    return jnp.where(use_goal, jnp.asarray(goal, jnp.float32), end.astype(jnp.float32))
