"""Tests for jaxnav.sensing: field of view, occlusion, noise, dropout, latency, pose drift, clutter
entities. Every jitted function is compiled once for the module (shapes fixed: 4 workers)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import geometry, sensing
from jaxnav.types import ObservableAgents, make_robot

N = 4
MAX_LATENCY = 4

sense = jax.jit(sensing.sense)
visible = jax.jit(sensing.visible)
batched_sense = jax.jit(jax.vmap(sensing.sense, in_axes=(0, None, None, None, None)))  # over keys


def robot_at(x=0.0, y=0.0, heading=0.0):
    return make_robot((x, y), (10.0, 0.0), heading=heading, velocity=(0.5, 0.0), radius=0.6)


def workers(positions, radius=0.3, velocity=None, size=N):
    positions = np.asarray(positions, np.float32).reshape(-1, 2)
    n = len(positions)
    pos = np.zeros((size, 2), np.float32)
    pos[:n] = positions
    vel = np.zeros((size, 2), np.float32)
    vel[:n] = np.array([0.3, -0.2], np.float32) if velocity is None else velocity
    rad = np.full(size, radius, np.float32)
    mask = np.arange(size) < n
    return ObservableAgents(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(rad), jnp.asarray(mask))


def quiet(**overrides):
    """Perfect sensing with ``overrides`` (float32 / int32 leaves: one compile for every call)."""
    p = sensing.perfect_sensor_params()
    return jax.tree.map(
        lambda v: jnp.asarray(v, v.dtype),
        p.replace(
            **{k: jnp.asarray(v, jnp.int32 if k == "latency_steps" else jnp.float32) for k, v in overrides.items()}
        ),
    )


DEFAULT = sensing.make_sensor_params()


# ------------------------------------------------------------------------------------------------
# field of view and occlusion


def test_default_field_of_view_is_two_colour_wedges_covering_the_front():
    half = float(np.rad2deg(DEFAULT.camera_half_fov[0]))
    yaws = np.rad2deg(np.asarray(DEFAULT.camera_yaw))
    assert np.isclose(half, 34.7) and np.allclose(yaws, [30.0, -30.0])
    assert yaws[0] - half < 0 < yaws[1] + half  # the two wedges overlap straight ahead (9.4 deg)
    assert np.isclose(yaws[0] + half, 64.7, atol=1e-4)


def test_fov_hides_workers_behind_the_robot():
    d, r = 3.0, 0.3
    bearings = np.deg2rad([0.0, 180.0, 90.0, 60.0, -60.0, 150.0, -120.0, 5.0])
    pts = d * np.stack([np.cos(bearings), np.sin(bearings)], -1)
    seen = np.concatenate(
        [
            np.asarray(visible(jnp.zeros(2), 0.0, jnp.asarray(pts[i : i + 4], jnp.float32), jnp.full(4, r), DEFAULT))
            for i in (0, 4)
        ]
    )
    np.testing.assert_array_equal(seen, [True, False, False, True, True, False, False, True])
    # turning around: the worker behind is now ahead
    turned = visible(jnp.zeros(2), np.float32(np.pi), jnp.asarray(pts[:4], jnp.float32), jnp.full(4, r), DEFAULT)
    np.testing.assert_array_equal(np.asarray(turned), [False, True, False, False])


def test_partially_visible_workers_count_and_range_uses_the_near_edge():
    # wedge edge at 64.7 deg; a 0.3 m worker 3 m away spans +-5.74 deg
    edge = 30.0 + 69.4 / 2
    ext = np.rad2deg(np.arcsin(0.1))
    bearings = np.deg2rad([edge + ext - 0.3, edge + ext + 0.3, 0.0, 0.0])
    dist = np.array([3.0, 3.0, 6.25, 6.35])  # near edge at 5.95 m (in range) and 6.05 m (out)
    pts = dist[:, None] * np.stack([np.cos(bearings), np.sin(bearings)], -1)
    seen = visible(jnp.zeros(2), 0.0, jnp.asarray(pts, jnp.float32), jnp.full(4, 0.3), DEFAULT)
    np.testing.assert_array_equal(np.asarray(seen), [True, False, True, False])
    # a worker overlapping the robot centre is always seen
    assert bool(visible(jnp.zeros(2), 0.0, jnp.array([[-0.1, 0.0]] * 4), jnp.full(4, 0.3), DEFAULT)[0])


def test_brief_example_mounting_would_leave_a_blind_wedge_ahead():
    # two 87-deg cameras at +-60 deg: nothing straight ahead (why the default is +-30 deg)
    p = DEFAULT.replace(
        camera_yaw=jnp.deg2rad(jnp.array([60.0, -60.0])), camera_half_fov=jnp.full(2, np.deg2rad(43.5), jnp.float32)
    )
    ahead = jnp.array([[4.0, 0.0], [4.0, 0.4], [4.0, -0.4], [-4.0, 0.0]])
    np.testing.assert_array_equal(
        np.asarray(visible(jnp.zeros(2), 0.0, ahead, jnp.full(4, 0.05), p)), [False, False, False, False]
    )


def test_tall_clutter_occludes_but_a_partly_hidden_worker_is_seen():
    wall = geometry.make_clutter(segments=[[2.0, -1.0, 2.0, 1.0]], circles=[[2.0, -3.0, 0.2]])
    # the column (3.61 m away) hides +-3.2 deg; a 0.3 m worker 7.2 m away has its side rays at +-2.1 deg
    column = np.arctan2(-3.0, 2.0)
    behind = lambda offset: (
        7.2
        * np.array(
            [
                np.cos(column + np.deg2rad(offset)),  # noqa: E731
                np.sin(column + np.deg2rad(offset)),
            ]
        )
    )
    pts = jnp.asarray(np.stack([[4.0, 0.0], [1.0, 0.0], behind(2.5), behind(0.0)]), jnp.float32)
    full = sensing.perfect_sensor_params()
    seen = visible(jnp.zeros(2), 0.0, pts, jnp.full(4, 0.3), full, wall)
    # behind the wall: hidden; before it: seen; centre behind the column but one side clear: seen;
    # entirely behind the column: hidden
    np.testing.assert_array_equal(np.asarray(seen), [False, True, True, False])
    # same scene without occluders (low clutter is not passed): all visible
    assert bool(jnp.all(visible(jnp.zeros(2), 0.0, pts, jnp.full(4, 0.3), full)))
    # and through sense(): the occluded row is masked and zero
    _, _, obs = jax.jit(sensing.sense)(
        jax.random.PRNGKey(0), sensing.init_sensor(N, MAX_LATENCY), robot_at(), workers(pts), quiet(), wall
    )
    np.testing.assert_array_equal(np.asarray(obs.mask), [False, True, True, False])
    assert np.all(np.asarray(obs.position)[0] == 0)


# ------------------------------------------------------------------------------------------------
# detections and pose


def test_zero_noise_gives_exact_truth():
    robot = robot_at(1.0, 2.0, 0.7)
    truth = workers([[3.0, 1.0], [-2.0, 4.0], [0.0, -5.0]])
    state, est, obs = sense(jax.random.PRNGKey(1), sensing.init_sensor(N, MAX_LATENCY), robot, truth, quiet())
    for a, b in zip(jax.tree.leaves(est), jax.tree.leaves(robot)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(obs.mask), np.asarray(truth.mask))
    np.testing.assert_allclose(np.asarray(obs.position)[:3], np.asarray(truth.position)[:3], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(obs.velocity)[:3], np.asarray(truth.velocity)[:3])
    np.testing.assert_array_equal(np.asarray(obs.radius)[:3], np.asarray(truth.radius)[:3])
    assert np.all(np.asarray(obs.position)[3] == 0) and np.asarray(obs.radius)[3] == 0
    np.testing.assert_array_equal(np.asarray(state.pose_bias), 0.0)


def test_dropout_rate_matches_the_configured_probability():
    keys = jax.random.split(jax.random.PRNGKey(2), 4000)
    p = quiet(dropout_prob=0.3)
    truth = workers([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.0], [0.0, -3.0]])
    _, _, obs = batched_sense(keys, sensing.init_sensor(N, MAX_LATENCY), robot_at(), truth, p)
    mask = np.asarray(obs.mask)
    # 16000 Bernoulli(0.7) draws: std of the mean 0.0036
    assert abs(1.0 - mask.mean() - 0.3) < 0.015
    assert np.all(mask.mean(0) > 0.6) and np.all(mask.mean(0) < 0.8)  # per worker too
    assert np.all(np.asarray(obs.position)[~mask] == 0)


def _track(params, steps=10, seed=3):
    """Workers moving 0.1 m per step in +x; returns true and observed trajectories."""

    def body(state, t):
        pos = jnp.array([[3.0, 0.0], [4.0, 1.0], [5.0, -1.0], [2.0, 0.5]]) + jnp.array([0.1, 0.0]) * t
        truth = ObservableAgents(pos, jnp.tile(jnp.array([0.4, 0.0]), (N, 1)), jnp.full(N, 0.3), jnp.ones(N, bool))
        state, _, obs = sensing.sense(jax.random.fold_in(jax.random.PRNGKey(seed), t), state, robot_at(), truth, params)
        return state, (truth, obs)

    return jax.lax.scan(body, sensing.init_sensor(N, MAX_LATENCY), jnp.arange(steps, dtype=jnp.float32))[1]


track = jax.jit(_track, static_argnames=("steps", "seed"))


@pytest.mark.parametrize("latency", [0, 1, 3, MAX_LATENCY])
def test_latency_delays_observations_by_exactly_the_configured_steps(latency):
    truth, obs = jax.tree.map(np.asarray, track(quiet(latency_steps=latency)))
    assert not obs.mask[:latency].any() and np.all(obs.position[:latency] == 0)
    assert obs.mask[latency:].all()
    np.testing.assert_allclose(obs.position[latency:], truth.position[: 10 - latency], atol=1e-5)


def test_latency_buffer_keeps_dropouts_in_order():
    truth, obs = jax.tree.map(np.asarray, track(quiet(latency_steps=2, dropout_prob=0.5)))
    fresh_truth, fresh = jax.tree.map(np.asarray, track(quiet(latency_steps=0, dropout_prob=0.5)))
    np.testing.assert_array_equal(obs.mask[2:], fresh.mask[:-2])  # same keys: the same detections, later
    np.testing.assert_allclose(obs.position[2:], fresh.position[:-2], atol=1e-6)


def test_position_noise_grows_with_range():
    keys = jax.random.split(jax.random.PRNGKey(4), 4000)
    p = quiet(position_noise_std=0.05, position_noise_per_meter=0.02, velocity_noise_std=0.1)
    truth = workers([[2.0, 0.0], [0.0, 5.0], [-8.0, 0.0], [0.0, -1.0]])
    _, _, obs = batched_sense(keys, sensing.init_sensor(N, MAX_LATENCY), robot_at(), truth, p)
    err = np.asarray(obs.position) - np.asarray(truth.position)[None]
    std = err.std(axis=0).mean(-1)
    np.testing.assert_allclose(std, 0.05 + 0.02 * np.array([2.0, 5.0, 8.0, 1.0]), rtol=0.06)
    verr = np.asarray(obs.velocity) - np.asarray(truth.velocity)[None]
    np.testing.assert_allclose(verr.std(axis=(0, 2)), 0.1, rtol=0.06)


def test_pose_drift_grows_while_the_world_is_untouched():
    p = quiet(pose_drift_std=0.01, heading_drift_std=0.002)
    robot = robot_at(1.0, -1.0, 0.3)
    truth = workers([[3.0, 0.0], [2.0, 2.0]])
    before = [np.asarray(x).copy() for x in jax.tree.leaves((robot, truth))]

    def episode(key):
        def body(state, k):
            state, est, obs = sensing.sense(k, state, robot, truth, p)
            return state, (est.position - robot.position, est, obs)

        return jax.lax.scan(body, sensing.init_sensor(N, MAX_LATENCY), jax.random.split(key, 200))[1]

    err, est, obs = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(5), 128))
    rms = np.sqrt(np.mean(np.sum(np.asarray(err) ** 2, -1), axis=0))  # (200,)
    # random walk: rms error ~ 0.01 * sqrt(2 t)
    np.testing.assert_allclose(rms[[11, 49, 199]], 0.01 * np.sqrt(2 * np.array([12, 50, 200])), rtol=0.2)
    assert rms[199] > 3 * rms[11] and np.all(np.diff(rms[::20]) > 0)
    after = [np.asarray(x) for x in jax.tree.leaves((robot, truth))]
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)
    # workers are measured relative to the robot: their robot-relative geometry survives the pose error
    est_pos, est_heading = np.asarray(est.position), np.asarray(est.heading)
    rel = np.asarray(obs.position)[..., :2, :] - est_pos[..., None, :]
    c, s = np.cos(-est_heading), np.sin(-est_heading)
    measured = np.stack(
        [
            c[..., None] * rel[..., 0] - s[..., None] * rel[..., 1],
            s[..., None] * rel[..., 0] + c[..., None] * rel[..., 1],
        ],
        -1,
    )
    c0, s0 = np.cos(-0.3), np.sin(-0.3)
    true_rel = np.asarray(truth.position)[:2] - np.array([1.0, -1.0])
    true_body = np.stack([c0 * true_rel[:, 0] - s0 * true_rel[:, 1], s0 * true_rel[:, 0] + c0 * true_rel[:, 1]], -1)
    np.testing.assert_allclose(measured, np.broadcast_to(true_body, measured.shape), atol=1e-4)


def test_masked_rows_are_zeroed_even_with_garbage_in_padding():
    truth = workers([[3.0, 0.0], [-3.0, 0.0]])  # second one is behind the robot
    garbage = truth.replace(
        position=truth.position.at[2:].set(jnp.nan),
        velocity=truth.velocity.at[2:].set(jnp.inf),
        radius=truth.radius.at[2:].set(jnp.nan),
    )
    state, est, obs = sense(
        jax.random.PRNGKey(6),
        sensing.init_sensor(N, MAX_LATENCY),
        robot_at(),
        garbage,
        DEFAULT.replace(latency_steps=jnp.int32(0), dropout_prob=jnp.float32(0.0)),
    )
    mask = np.asarray(obs.mask)
    np.testing.assert_array_equal(mask, [True, False, False, False])
    for leaf in (obs.position, obs.velocity, obs.radius):
        leaf = np.asarray(leaf)
        assert np.all(np.isfinite(leaf)) and np.all(leaf[~mask] == 0)
    assert np.all(np.isfinite(np.asarray(state.position)))
    # with the default latency of one step nothing is seen on the first call
    _, _, first = sense(jax.random.PRNGKey(6), sensing.init_sensor(N, MAX_LATENCY), robot_at(), truth, DEFAULT)
    assert not np.asarray(first.mask).any() and np.all(np.asarray(first.position) == 0)


def test_invalid_sensor_parameters_are_rejected():
    with pytest.raises(ValueError, match="dropout_prob"):
        sensing.make_sensor_params(dropout_prob=1.5)
    with pytest.raises(ValueError, match="latency_steps"):
        sensing.make_sensor_params(latency_steps=1.5)
    with pytest.raises(ValueError, match="max_latency"):
        sensing.validate_sensor_params(sensing.SensorParams(latency_steps=9), max_latency=4)
    with pytest.raises(ValueError, match="camera_half_fov"):
        sensing.make_sensor_params(camera_half_fov=[4.0, 0.5])
    with pytest.raises(ValueError, match="one entry per camera"):
        sensing.make_sensor_params(camera_yaw=[0.0, 1.0, 2.0])


# ------------------------------------------------------------------------------------------------
# clutter entities

CLUTTER = geometry.make_clutter(
    segments=[[2.0, -1.0, 2.0, 1.0]],
    boxes=[[0.0, -3.0, 1.0, 0.5, 0.0], [20.0, 20.0, 1.0, 1.0, 0.3]],
    circles=[[-4.0, 0.0, 1.0]],
    max_segments=2,
)
entities = jax.jit(sensing.nearest_clutter_entities, static_argnames="k")


def test_nearest_clutter_entities_are_the_k_nearest_surface_points():
    e = jax.tree.map(np.asarray, entities(CLUTTER, jnp.zeros(2), k=4, max_range=5.0, entity_radius=0.05))
    np.testing.assert_array_equal(e.mask, [True, True, True, False])
    np.testing.assert_allclose(e.position[:3], [[2.05, 0.0], [0.0, -2.55], [-3.05, 0.0]], atol=1e-5)
    clearance = np.linalg.norm(e.position[:3], axis=-1) - e.radius[:3]
    np.testing.assert_allclose(clearance, [2.0, 2.5, 3.0], atol=1e-5)  # = the robot centre's clearance
    assert np.all(e.velocity == 0) and np.all(e.position[3] == 0) and e.radius[3] == 0
    # range cut and k larger than the number of primitives (padded)
    e = jax.tree.map(np.asarray, entities(CLUTTER, jnp.zeros(2), k=8, max_range=2.6))
    assert e.mask.sum() == 2 and e.mask[:2].all() and np.all(e.position[2:] == 0)


@pytest.mark.parametrize(
    "clutter", [CLUTTER, geometry.make_clutter(boxes=[[0.0, -3.0, 1.0, 0.5, 0.0]])], ids=["all_groups", "boxes_only"]
)
@pytest.mark.slow
def test_entities_are_the_nearest_points_of_the_k_nearest_primitives(clutter):
    """The entities computed for the k chosen primitives only equal picking from every primitive's nearest point."""
    points = jax.random.uniform(jax.random.PRNGKey(3), (64, 2), minval=-6.0, maxval=6.0)
    k, max_range, radius = 3, 4.0, 0.05
    got = jax.jit(jax.vmap(lambda p: sensing.nearest_clutter_entities(clutter, p, k, max_range, radius)))(points)
    q, d, n, valid = (np.asarray(x) for x in jax.vmap(lambda p: sensing.clutter_nearest_points(clutter, p))(points))
    candidate = valid & (d <= max_range)
    for row in range(len(points)):
        order = [i for i in np.argsort(np.where(candidate[row], d[row], np.inf), kind="stable") if candidate[row, i]][
            :k
        ]
        expected = q[row, order] - radius * n[row, order]
        m = len(order)
        assert np.asarray(got.mask[row]).sum() == m
        np.testing.assert_allclose(np.asarray(got.position[row, :m]), expected, atol=1e-6)
        assert np.all(np.asarray(got.position[row, m:]) == 0)


def test_clutter_nearest_points_lie_on_the_surface_at_the_signed_distance():
    points = jax.random.uniform(jax.random.PRNGKey(7), (64, 2), minval=-6.0, maxval=6.0)
    near = jax.jit(jax.vmap(lambda p: sensing.clutter_nearest_points(CLUTTER, p)))
    q, d, n, valid = (np.asarray(x) for x in near(points))
    valid = valid[0]
    pts = np.asarray(points)
    # |p - q| equals |signed distance|; q is on the primitive's surface (distance 0 to it)
    np.testing.assert_allclose(np.linalg.norm(pts[:, None] - q, axis=-1)[:, valid], np.abs(d)[:, valid], atol=1e-4)
    box = geometry.make_clutter(boxes=[[0.0, -3.0, 1.0, 0.5, 0.0]])
    on_box = jax.jit(jax.vmap(lambda p: geometry.signed_distance(box, p)))(jnp.asarray(q[:, 2]))
    np.testing.assert_allclose(np.asarray(on_box), 0.0, atol=1e-5)
    # the nearest valid primitive's distance is the clutter's signed distance
    sd = jax.jit(jax.vmap(lambda p: geometry.signed_distance(CLUTTER, p)))(points)
    np.testing.assert_allclose(np.where(valid, d, np.inf).min(-1), np.asarray(sd), atol=1e-5)
    # outward normals are unit
    np.testing.assert_allclose(np.linalg.norm(n[:, valid], axis=-1), 1.0, atol=1e-5)
