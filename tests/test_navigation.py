"""jaxnav.navigation: the cost-to-goal field against Dijkstra on the same 8-connected graph, and the local goal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from jaxnav import navigation as nav

RES = 0.5
ORIGIN = (0.0, 0.0)


def dijkstra_field(costs: np.ndarray, goal_cell) -> np.ndarray:
    """Least cost to ``goal_cell`` over the 8-connected grid, a step out of a cell costing length x its cost:
    Dijkstra from the goal over the reversed edges (neighbour -> cell, weighted by the cell's cost)."""
    rows, cols = costs.shape
    src, dst, weight = [], [], []
    for r in range(rows):
        for c in range(cols):
            for dr, dc in nav._NEIGHBOURS:
                rr, cc = r + dr, c + dc
                if 0 <= rr < rows and 0 <= cc < cols and np.isfinite(costs[r, c]):
                    src.append(rr * cols + cc)
                    dst.append(r * cols + c)
                    weight.append(RES * np.hypot(dr, dc) * costs[r, c])
    graph = coo_matrix((weight, (src, dst)), shape=(rows * cols, rows * cols)).tocsr()
    dist = dijkstra(graph, indices=goal_cell[0] * cols + goal_cell[1])
    return dist.reshape(rows, cols)


@pytest.fixture(scope="module")
def field_fn():
    return jax.jit(lambda costs, goal: nav.cost_to_goal(costs, goal, ORIGIN, RES))


def random_costs(rng, shape, blocked_fraction):
    costs = 1.0 + 2.0 * rng.random(shape)
    costs[rng.random(shape) < blocked_fraction] = np.inf
    return costs.astype(np.float32)


@pytest.mark.parametrize("seed", range(6))
def test_cost_to_goal_matches_dijkstra(field_fn, seed):
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(5, 14)), int(rng.integers(5, 14)))
    costs = random_costs(rng, shape, blocked_fraction=[0.0, 0.2, 0.35][seed % 3])
    goal_cell = (int(rng.integers(shape[0])), int(rng.integers(shape[1])))
    goal = np.array([(goal_cell[1] + 0.5) * RES, (goal_cell[0] + 0.5) * RES], np.float32)
    ours = np.asarray(field_fn(jnp.asarray(costs), jnp.asarray(goal)))
    expected = dijkstra_field(costs, goal_cell)
    expected[goal_cell] = 0.0
    finite = np.isfinite(expected)
    np.testing.assert_array_equal(np.isfinite(ours), finite)
    np.testing.assert_allclose(ours[finite], expected[finite], rtol=1e-5, atol=1e-5)


def test_open_grid_is_octile_distance(field_fn):
    costs = np.ones((9, 12), np.float32)
    ours = np.asarray(field_fn(jnp.asarray(costs), jnp.array([0.25, 0.25])))
    r, c = np.meshgrid(np.arange(9), np.arange(12), indexing="ij")
    octile = RES * (np.maximum(r, c) + (np.sqrt(2) - 1) * np.minimum(r, c))
    np.testing.assert_allclose(ours, octile, rtol=1e-6)


def test_cell_costs_block_and_ramp():
    costs = np.asarray(nav.cell_costs(jnp.array([0.1, 0.4, 0.7, 1.0, 3.0]), 0.4, 1.0, 3.0))
    assert np.isinf(costs[0])
    np.testing.assert_allclose(costs[1:], [4.0, 2.5, 1.0, 1.0], rtol=1e-6)


def wall_with_gap():
    """A 20 x 20 grid (0.5 m cells) with a wall across row 10, open only at columns 17-18."""
    costs = np.ones((20, 20), np.float32)
    costs[10, :] = np.inf
    costs[10, 17:19] = 1.0
    return costs


def test_local_goal_leads_through_the_gap(field_fn):
    costs = wall_with_gap()
    goal = jnp.array([2.25, 9.25])  # above the wall, at column 4
    field = field_fn(jnp.asarray(costs), goal)
    robot = jnp.array([2.25, 2.25])  # straight below the goal: the direct line hits the wall
    carrot = np.asarray(nav.local_goal(field, ORIGIN, RES, robot, goal, lookahead=3.0))
    # the carrot is ~3 m along the path, i.e. towards the gap at x ~ 8.75 m, not straight up to the goal
    assert carrot[0] > robot[0] + 1.5
    assert abs(np.hypot(*(carrot - np.asarray(robot))) - 3.0) < 0.6
    # the cost along the field drops by about the distance travelled
    assert float(field[int(carrot[1] / RES), int(carrot[0] / RES)]) < float(field[4, 4]) - 2.5


def test_local_goal_is_the_goal_when_near_or_unreachable(field_fn):
    costs = wall_with_gap()
    goal = jnp.array([2.25, 9.25])
    field = field_fn(jnp.asarray(costs), goal)
    near = jnp.array([2.25, 7.75])  # 1.5 m below the goal, same side of the wall
    np.testing.assert_allclose(nav.local_goal(field, ORIGIN, RES, near, goal, lookahead=3.0), goal)
    closed = costs.copy()
    closed[10, :] = np.inf  # no way through
    field = field_fn(jnp.asarray(closed), goal)
    np.testing.assert_allclose(nav.local_goal(field, ORIGIN, RES, jnp.array([2.25, 2.25]), goal, 3.0), goal)


def test_local_goal_starts_from_a_reachable_neighbour(field_fn):
    costs = wall_with_gap()
    costs[4, 4] = np.inf  # the robot's own cell is blocked (robot close to clutter)
    goal = jnp.array([2.25, 9.25])
    field = field_fn(jnp.asarray(costs), goal)
    carrot = np.asarray(nav.local_goal(field, ORIGIN, RES, jnp.array([2.25, 2.25]), goal, lookahead=3.0))
    assert not np.allclose(carrot, goal) and carrot[0] > 3.0


def test_vmaps_over_goals(field_fn):
    costs = jnp.asarray(wall_with_gap())
    goals = jnp.array([[2.25, 9.25], [8.75, 1.25]])
    fields = jax.vmap(lambda g: nav.cost_to_goal(costs, g, ORIGIN, RES))(goals)
    for i in range(2):
        np.testing.assert_allclose(fields[i], field_fn(costs, goals[i]))


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.slow
def test_local_goal_from_descent_moves_equals_comparing_neighbours(field_fn, seed):
    """The precomputed moves (what a layout stores) give exactly the on-the-fly descent's local goal, from
    blocked cells, cells next to the grid's edge and points off the grid too."""
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(6, 15)), int(rng.integers(6, 15)))
    goals = rng.uniform(0.0, RES * np.array(shape[::-1]), (3, 2)).astype(np.float32)
    costs = jnp.asarray(random_costs(rng, shape, blocked_fraction=0.3))
    fields = jax.vmap(lambda g: field_fn(costs, g))(jnp.asarray(goals))
    moves = nav.descent_moves(fields, RES)
    assert moves.dtype == jnp.uint16 and moves.shape == fields.shape
    positions = rng.uniform(-1.0, RES * np.array(shape[::-1]) + 1.0, (200, 2)).astype(np.float32)
    lookahead = rng.choice(np.array([0.0, 0.7, 2.0, 3.0, 10.0], np.float32), 200)
    index = rng.integers(0, 3, 200)

    def both(position, lookahead, i):
        args = (fields, ORIGIN, RES, position, jnp.asarray(goals)[i], lookahead)
        return nav.local_goal(*args, field_index=i), nav.local_goal(*args, field_index=i, moves=moves)

    compared, from_moves = jax.jit(jax.vmap(both))(jnp.asarray(positions), jnp.asarray(lookahead), jnp.asarray(index))
    np.testing.assert_array_equal(np.asarray(from_moves), np.asarray(compared))
    goal_rows = np.all(np.asarray(compared) == goals[index], axis=-1)
    assert 0 < goal_rows.sum() < len(positions)  # both kinds of answer occur
