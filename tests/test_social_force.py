"""Tests for jaxnav.social_force: Helbing-Molnar social force over padded agent sets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxnav import social_force as sf
from jaxnav.types import make_agent_set

f32 = np.float32
PARAMS = jax.tree.map(f32, sf.SocialForceParams())  # float32 leaves: one compile per shape
DT = f32(0.1)

# Shared compiled functions; every test reuses them (clearance_fn is a static Python callable).
accelerations = jax.jit(sf.social_force_accelerations, static_argnames="clearance_fn")
velocities = jax.jit(sf.social_force_velocities, static_argnames="clearance_fn")
batched_velocities = jax.jit(jax.vmap(sf.social_force_velocities, in_axes=(0, 0, None, 0)))


@jax.jit
def rollout(agents, params, dt):
    """200 social-force steps; returns the trajectory of agent sets."""

    def body(state, _):
        state = sf.social_force_step(state, params, dt)
        return state, state

    return jax.lax.scan(body, agents, None, length=200)[1]


def no_walls(n_segments=2):
    return (np.zeros((n_segments, 2), f32), np.zeros((n_segments, 2), f32), np.zeros(n_segments, bool))


def floor_wall():
    """Wall along y = 0 from x = -5 to 5, padded with one unused segment."""
    return (np.array([[-5.0, 0.0], [3.0, 3.0]], f32), np.array([[5.0, 0.0], [4.0, 3.0]], f32), np.array([True, False]))


def test_head_on_agents_repel_symmetrically():
    agents = make_agent_set([(-1.0, 0.0), (1.0, 0.0)], goal=[(1.0, 0.0), (-1.0, 0.0)], radius=0.3, v_pref=1.0)
    accel = accelerations(agents, PARAMS)
    # Drive (1 - 0) / 0.5 minus A exp((r_ij - d_ij) / B) from the other agent, along x only.
    expected = 2.0 - 2.1 * np.exp((0.6 - 2.0) / 0.3)
    np.testing.assert_allclose(accel, [[expected, 0.0], [-expected, 0.0]], rtol=1e-6)
    v = velocities(agents, PARAMS, DT)
    np.testing.assert_allclose(v[0], -v[1])

    # Slightly offset, point-symmetric encounter: the motion stays point-symmetric and they sidestep.
    agents = make_agent_set([(-2.0, 0.05), (2.0, -0.05)], goal=[(2.0, 0.05), (-2.0, -0.05)], radius=0.3, size=4)
    traj = rollout(agents, PARAMS, DT)
    np.testing.assert_allclose(traj.position[:, 0], -traj.position[:, 1], atol=1e-5)
    assert traj.position[:, 0, 1].max() > 0.2  # deflected sideways, away from the other agent
    np.testing.assert_allclose(traj.position[-1, :2], agents.goal[:2], atol=1e-2)  # passed each other
    ghosts = rollout(agents, PARAMS.replace(agent_strength=f32(0.0)), DT)
    gap = lambda t: np.linalg.norm(t.position[:, 0] - t.position[:, 1], axis=-1).min()  # noqa: E731
    # The soft 1995 parameters still let bodies overlap head-on, but far less than without repulsion.
    assert gap(ghosts) < 0.11 and gap(traj) > 0.35


def test_lone_agent_walks_to_goal_at_v_pref_and_stops():
    agents = make_agent_set([(0.0, 0.0)], goal=[(6.0, 8.0)], v_pref=1.2, size=4)
    traj = jax.device_get(rollout(agents, PARAMS, f32(0.15)))
    speed = np.linalg.norm(traj.velocity[:, 0], axis=-1)
    assert abs(speed.max() - 1.2) < 1e-3 and speed.max() <= 1.2 + 1e-5
    cross = traj.velocity[:, 0, 0] * 0.8 - traj.velocity[:, 0, 1] * 0.6
    np.testing.assert_allclose(cross, 0.0, atol=1e-5)  # always moves along the goal line
    progress = traj.position[:, 0] @ np.array([0.6, 0.8], f32)
    assert progress.max() < 10.0 + 0.1  # tau = 0.5 s with 1 s goal approach: a few cm overshoot
    np.testing.assert_allclose(traj.position[-1, 0], [6.0, 8.0], atol=1e-3)
    assert speed[-1] < 1e-3
    np.testing.assert_array_equal(traj.velocity[:, 1:], 0.0)  # padded slots never move
    np.testing.assert_array_equal(traj.position[:, 1:], 0.0)


def test_speed_is_clipped_to_max_speed_factor():
    agents = make_agent_set(
        [(0.0, 0.0), (5.0, 5.0)], velocity=[(5.0, 0.0), (0.0, 0.0)], goal=[(9.0, 0.0), (5.0, 6.0)], v_pref=[1.0, 0.5]
    )
    v = velocities(agents, PARAMS, DT)
    np.testing.assert_allclose(np.linalg.norm(v[0]), 1.3, rtol=1e-6)
    params = PARAMS.replace(max_speed_factor=f32(1.0))
    v = velocities(agents, params, f32(5.0))  # huge dt: agent 1 would overshoot v_pref without the cap
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), [1.0, 0.5], rtol=1e-6)


def test_padded_agents_have_no_effect():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-1, 1, (4, 2))
    kwargs = dict(velocity=rng.uniform(-1, 1, (4, 2)), goal=rng.uniform(-3, 3, (4, 2)), radius=[0.3, 0.4, 0.25, 0.3])
    small = make_agent_set(pos, **kwargs)
    padded = make_agent_set(pos, **kwargs, size=6)
    # Put the padded slots right next to real agents with velocities and goals: still no effect.
    padded = padded.replace(
        position=padded.position.at[4:].set(pos[:2] + 0.05),
        velocity=padded.velocity.at[4:].set(1.0),
        goal=padded.goal.at[4:].set(7.0),
        v_pref=padded.v_pref.at[4:].set(2.0),
    )
    walls = floor_wall()
    v_small = velocities(small, PARAMS, DT, walls)
    v_padded = velocities(padded, PARAMS, DT, walls)
    np.testing.assert_allclose(v_padded[:4], v_small, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(v_padded[4:], 0.0)
    unmasked = velocities(padded.replace(mask=jnp.ones(6, bool)), PARAMS, DT, walls)
    assert np.abs(unmasked[:4] - v_padded[:4]).max() > 0.1  # the padded slots would matter if valid
    stepped = jax.jit(sf.social_force_step)(padded, PARAMS, DT, walls)
    np.testing.assert_array_equal(stepped.position[4:], padded.position[4:])
    np.testing.assert_allclose(stepped.position[:4], padded.position[:4] + v_small * DT, rtol=1e-6)


def test_an_agent_that_does_not_feel_another_moves_as_if_it_were_absent():
    rng = np.random.default_rng(1)
    agents = make_agent_set(
        rng.uniform(-0.6, 0.6, (4, 2)),
        velocity=rng.uniform(-1, 1, (4, 2)),
        goal=rng.uniform(-3, 3, (4, 2)),
        radius=[0.3, 0.4, 0.25, 0.3],
    )
    walls = floor_wall()
    feels = np.ones((4, 4), bool)
    feels[[0, 2], 3] = False  # agents 0 and 2 ignore agent 3; agent 1 feels it
    v = np.asarray(velocities(agents, PARAMS, DT, walls, feels=jnp.asarray(feels)))
    everyone = np.asarray(velocities(agents, PARAMS, DT, walls))
    without_3 = np.asarray(velocities(agents.replace(mask=agents.mask.at[3].set(False)), PARAMS, DT, walls))
    np.testing.assert_allclose(v[[0, 2]], without_3[[0, 2]], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(v[[1, 3]], everyone[[1, 3]], rtol=1e-6, atol=1e-7)
    assert np.abs(everyone[[0, 2]] - without_3[[0, 2]]).max() > 1e-3  # agent 3 is close enough to matter


def test_coincident_agents_are_finite_and_separate():
    agents = make_agent_set([(1.0, 1.0)] * 3 + [(0.0, 0.0)], goal=[(1.0, 1.0)] * 3 + [(0.0, 0.0)])
    v = velocities(agents, PARAMS, DT)
    assert np.all(np.isfinite(v))
    assert np.all(np.linalg.norm(v[:3], axis=-1) > 0.1)  # pushed apart
    grad = jax.jit(jax.grad(lambda p: jnp.sum(velocities(agents.replace(position=p), PARAMS, DT) ** 2)))(
        agents.position
    )
    assert np.all(np.isfinite(grad))
    traj = rollout(agents, PARAMS, DT)
    final = np.asarray(traj.position[-1, :3])
    gaps = [np.linalg.norm(final[i] - final[j]) for i in range(3) for j in range(i + 1, 3)]
    assert min(gaps) > 0.3 and np.all(np.isfinite(traj.position))


def test_wall_pushes_agents_away():
    # Agents standing at their goals, 0.4 m above and below the wall y = 0.
    agents = make_agent_set([(-4.0, 0.4), (4.0, -0.4)], goal=[(-4.0, 0.4), (4.0, -0.4)], radius=0.3)
    accel = accelerations(agents, PARAMS, floor_wall())
    push = 10.0 * np.exp((0.3 - 0.4) / 0.2)
    np.testing.assert_allclose(accel, [[0.0, push], [0.0, -push]], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(accelerations(agents, PARAMS, no_walls()), 0.0, atol=1e-7)

    def half_plane_clearance(point):
        return jnp.abs(point[1]), jnp.array([0.0, 1.0]) * jnp.sign(point[1])

    via_fn = accelerations(agents, PARAMS, clearance_fn=half_plane_clearance)
    np.testing.assert_allclose(via_fn, accel, rtol=1e-6, atol=1e-5)
    # Past the end of the wall the closest point is the endpoint (5, 0): push along (1, 1) / sqrt 2.
    corner = make_agent_set([(5.3, 0.3)], goal=[(5.3, 0.3)], radius=0.3, size=2)
    push = 10.0 * np.exp((0.3 - 0.3 * np.sqrt(2)) / 0.2) / np.sqrt(2)
    np.testing.assert_allclose(accelerations(corner, PARAMS, floor_wall()), [[push, push], [0, 0]], rtol=1e-5)


def test_vmap_over_environments_equals_loop():
    rng = np.random.default_rng(1)
    envs = [
        make_agent_set(
            rng.uniform(-2, 2, (n, 2)),
            velocity=rng.uniform(-1, 1, (n, 2)),
            goal=rng.uniform(-3, 3, (n, 2)),
            v_pref=rng.uniform(0.5, 1.5, n),
            size=4,
        )
        for n in (4, 2, 3)
    ]
    walls = [
        floor_wall(),
        no_walls(),
        (rng.uniform(-2, 2, (2, 2)).astype(f32), rng.uniform(-2, 2, (2, 2)).astype(f32), np.array([True, True])),
    ]
    params = [PARAMS.replace(tau=f32(t), agent_strength=f32(a)) for t, a in ((0.5, 2.1), (0.3, 1.0), (1.0, 4.0))]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batched = batched_velocities(stack(envs), stack(params), DT, stack(walls))
    looped = np.stack([velocities(e, p, DT, w) for e, p, w in zip(envs, params, walls)])
    np.testing.assert_allclose(batched, looped, rtol=1e-5, atol=1e-6)


coordinates = st.floats(-2.0, 2.0, width=32)


@settings(max_examples=50, deadline=None)
@given(
    data=st.lists(st.tuples(*[coordinates] * 6), min_size=4, max_size=4),
    permutation=st.permutations(range(4)),
)
def test_permutation_equivariant_and_finite(data, permutation):
    data = np.array(data, f32)
    agents = make_agent_set(data[:, :2], velocity=data[:, 2:4], goal=data[:, 4:], radius=0.3)
    v = np.asarray(velocities(agents, PARAMS, DT))
    assert np.all(np.isfinite(v))
    distances = np.linalg.norm(data[:, None, :2] - data[None, :, :2], axis=-1) + np.eye(4)
    if distances.min() > 1e-3:  # coincident agents are separated by slot order, by design
        perm = np.array(permutation)
        permuted = jax.tree.map(lambda x: x[perm], agents)
        np.testing.assert_allclose(velocities(permuted, PARAMS, DT), v[perm], rtol=1e-4, atol=1e-4)


def test_validate_params():
    sf.validate_params(PARAMS)
    for bad in (
        dict(tau=0.0),
        dict(agent_range=-1.0),
        dict(agent_strength=np.nan),
        dict(friction=-1.0),
        dict(anisotropy=1.5),
        dict(max_speed_factor=0.0),
    ):
        with pytest.raises(ValueError):
            sf.validate_params(PARAMS.replace(**bad))


def _vector_form_forces(agents, params, heading_dir, segments, feels):
    """The pair and wall forces written on (..., 2) vectors, the textbook form the per-component code
    in ``jaxnav.social_force`` replaces (eager numpy, float64)."""
    p, v, r = (np.asarray(a, np.float64) for a in (agents.position, agents.velocity, agents.radius))
    m, n = np.asarray(agents.mask), len(agents.radius)
    A, B, k, kappa, lam = (
        float(getattr(params, x)) for x in ("agent_strength", "agent_range", "body_stiffness", "friction", "anisotropy")
    )
    left = lambda u: np.stack([-u[..., 1], u[..., 0]], -1)  # noqa: E731
    pair_force = np.zeros((n, 2))
    for i in range(n):
        for j in range(n):
            if i == j or not (m[i] and m[j] and feels[i, j]):
                continue
            d = np.linalg.norm(p[i] - p[j])
            normal = (p[i] - p[j]) / d
            overlap = r[i] + r[j] - d
            cos_phi = np.dot(heading_dir[i], -normal)
            weight = lam + (1 - lam) * 0.5 * (1 + cos_phi)
            push = A * weight * np.exp(overlap / B) + k * max(overlap, 0.0)
            slide = kappa * max(overlap, 0.0) * np.dot(v[j] - v[i], left(normal))
            pair_force[i] += push * normal + slide * left(normal)
    start, end, seg_mask = (np.asarray(x, np.float64) for x in segments)
    wall_force = np.zeros((n, 2))
    U, R = float(params.obstacle_strength), float(params.obstacle_range)
    for i in range(n):
        for s in np.flatnonzero(seg_mask):
            edge = end[s] - start[s]
            t = np.clip(np.dot(p[i] - start[s], edge) / max(np.dot(edge, edge), 1e-12), 0, 1)
            offset = p[i] - (start[s] + t * edge)
            d = np.linalg.norm(offset)
            normal = offset / d
            overlap = r[i] - d
            push = U * np.exp(overlap / R) + k * max(overlap, 0.0)
            slide = kappa * max(overlap, 0.0) * -np.dot(v[i], left(normal))
            wall_force[i] += push * normal + slide * left(normal)
    return pair_force, wall_force


@pytest.mark.parametrize("seed", range(4))
def test_per_component_forces_equal_the_vector_form(seed):
    rng = np.random.default_rng(seed)
    n, s = 5, 12
    agents = make_agent_set(
        position=rng.uniform(-3, 3, (n, 2)),
        velocity=rng.normal(size=(n, 2)),
        radius=rng.uniform(0.2, 0.5, n),
        goal=rng.uniform(-3, 3, (n, 2)),
        v_pref=np.ones(n),
    )
    agents = agents.replace(mask=jnp.asarray(rng.random(n) > 0.2))
    start = rng.uniform(-3, 3, (s, 2)).astype(f32)
    segments = (start, start + rng.normal(size=(s, 2)).astype(f32), rng.random(s) > 0.3)
    feels = rng.random((n, n)) > 0.2
    heading = rng.normal(size=(n, 2)).astype(f32)
    heading /= np.linalg.norm(heading, axis=1, keepdims=True)
    params = sf.SocialForceParams(anisotropy=f32(0.4), body_stiffness=f32(20.0), friction=f32(30.0))
    want_pairs, want_walls = _vector_form_forces(agents, params, heading, segments, feels)
    got_pairs = sf._agent_forces(agents, params, jnp.asarray(heading), jnp.asarray(feels))
    got_walls = sf._segment_forces(agents, params, segments)
    np.testing.assert_allclose(np.asarray(got_pairs), want_pairs, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(np.asarray(got_walls), want_walls, rtol=2e-5, atol=2e-5)
