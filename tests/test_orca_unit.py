"""ORCA properties that need no oracle: masking, symmetry, speed limit, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import orca
from jaxnav.types import make_agent_set

_velocities = jax.jit(orca.agent_set_velocities, static_argnames=("max_neighbors",))
EDGES = orca.no_obstacles()
PARAMS = orca.OrcaParams()


def test_padding_does_not_change_velocities():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-2, 2, (4, 2))
    vel = rng.uniform(-1, 1, (4, 2))
    goal = rng.uniform(-4, 4, (4, 2))
    small = make_agent_set(pos, vel, 0.3, goal, 1.0, size=4)
    padded = make_agent_set(pos, vel, 0.3, goal, 1.0, size=7)
    # poison the padded slots: they must be ignored
    padded = padded.replace(position=padded.position.at[4:].set(pos[0]), velocity=padded.velocity.at[4:].set(5.0))
    a = _velocities(small, EDGES, PARAMS, max_neighbors=10)
    b = _velocities(padded, EDGES, PARAMS, max_neighbors=10)
    np.testing.assert_allclose(b[:4], a, atol=1e-6)
    assert np.all(np.asarray(b[4:]) == 0)


def test_head_on_is_mirror_symmetric_and_respects_max_speed():
    agents = make_agent_set([[-2, 0.01], [2, -0.01]], [[1, 0], [-1, 0]], 0.3, [[4, 0], [-4, 0]], 1.0, size=2)
    v = np.asarray(_velocities(agents, EDGES, PARAMS, max_neighbors=10))
    np.testing.assert_allclose(v[0], -v[1], atol=1e-6)
    assert np.all(np.linalg.norm(v, axis=1) <= 1.0 + 1e-6)
    assert abs(v[0, 1]) > 1e-3  # they sidestep


def test_preferred_velocity_is_capped_at_unit_length_only_when_longer():
    np.testing.assert_allclose(orca.goal_pref_velocity(jnp.zeros(2), jnp.array([3.0, 4.0])), [0.6, 0.8])
    np.testing.assert_allclose(orca.goal_pref_velocity(jnp.zeros(2), jnp.array([0.3, 0.4])), [0.3, 0.4])


def test_obstacle_edges_follow_rvo2_conventions():
    box = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    ell = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float)
    edges = orca.make_obstacle_edges([box, ell, [[5, 5], [6, 5]]], max_edges=16)
    convex = np.asarray(edges.convex)
    assert convex[:4].all() and not convex[4 + 3] and convex[4:10].sum() == 5  # the L's inner corner
    assert convex[10:12].all()  # a 2-vertex obstacle is two convex, opposite edges
    np.testing.assert_allclose(edges.next_point[10], [6, 5])
    np.testing.assert_allclose(edges.next_point[11], [5, 5])
    assert int(np.asarray(edges.mask).sum()) == 12


@pytest.mark.parametrize(
    "polygons, message",
    [([[[0, 0]]], "shape"), ([[[0, 0], [0, 0], [1, 1]]], "zero-length"), ([[[0, 0], [np.nan, 1]]], "NaN")],
)
def test_bad_obstacles_are_rejected(polygons, message):
    with pytest.raises(ValueError, match=message):
        orca.make_obstacle_edges(polygons)


def test_too_many_edges_rejected():
    with pytest.raises(ValueError, match="max_edges"):
        orca.make_obstacle_edges([np.eye(2), np.eye(2) * 2], max_edges=3)


def test_agent_stays_out_of_a_wall():
    edges = orca.make_obstacle_edges([[[1.0, -2.0], [1.0, 2.0]]], max_edges=2)
    agents = make_agent_set([[0.0, 0.0]], [[1.0, 0.0]], 0.3, [[4.0, 0.0]], 1.0, size=1)
    position = np.array([0.0, 0.0])
    state = agents
    for _ in range(40):
        v = np.asarray(_velocities(state, edges, PARAMS, max_neighbors=10))[0]
        position = position + 0.25 * v
        state = state.replace(position=jnp.asarray(position[None], jnp.float32), velocity=jnp.asarray(v[None]))
    assert position[0] <= 1.0 - 0.3 + 1e-3


def test_nearest_obstacle_lines_cap_is_exact_when_enough_and_close_otherwise():
    """``max_obstacle_lines``: RVO2-exact when every in-range edge fits; a small cap keeps the near walls."""
    near = [[[0.8, -1.0], [1.6, -1.0], [1.6, 1.0], [0.8, 1.0]]]  # box just ahead (4 edges)
    far = [[[x, 4.0], [x + 0.5, 4.0], [x + 0.5, 4.5], [x, 4.5]] for x in (-3.0, -1.0, 1.0, 3.0)]
    edges = orca.make_obstacle_edges(near + far, max_edges=24)
    args = (
        jnp.zeros(2),
        jnp.array([1.0, 0.0]),
        0.3,
        1.0,
        jnp.array([1.0, 0.0]),
        jnp.zeros((1, 2)),
        jnp.zeros((1, 2)),
        jnp.ones(1),
        jnp.zeros(1, bool),
        edges,
        PARAMS,
    )
    full = orca.orca_velocity(*args)
    np.testing.assert_array_equal(np.asarray(orca.orca_velocity(*args, max_obstacle_lines=20)), np.asarray(full))
    capped = np.asarray(orca.orca_velocity(*args, max_obstacle_lines=4))
    np.testing.assert_allclose(capped, np.asarray(full), atol=1e-5)  # the far boxes do not bind here


def test_linear_program3_on_needing_lanes_only_matches_dense(monkeypatch):
    """The sparse ``linearProgram3`` fallback gives the dense result in crowded, overlapping scenes."""
    rng = np.random.default_rng(11)
    batch, n = 48, 8
    positions = rng.uniform(-1.5, 1.5, (batch, n, 2)).astype(np.float32)  # dense: LP2 fails often
    velocities = rng.uniform(-1, 1, (batch, n, 2)).astype(np.float32)
    prefs = rng.uniform(-1, 1, (batch, n, 2)).astype(np.float32)
    radii = np.full((batch, n), 0.3, np.float32)
    edges = orca.make_obstacle_edges([[(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]])
    params = orca.OrcaParams()

    def solve():
        f = lambda p, v, r, pv: orca.crowd_velocities(p, v, r, jnp.ones(n), pv, jnp.ones(n, bool), edges, params)  # noqa: E731
        return np.asarray(jax.jit(jax.vmap(f))(positions, velocities, radii, prefs))

    sparse_result = solve()
    monkeypatch.setenv("JAXNAV_ORCA_DENSE_LP3", "1")
    dense_result = solve()
    np.testing.assert_array_equal(sparse_result, dense_result)
