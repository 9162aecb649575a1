"""CrowdNav semantics of the JAX env: reset, step order, reward, termination, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.crowdnav import COLLISION, DANGER, NOTHING, REACH_GOAL, TIMEOUT, CrowdNavEnv, max_steps
from jaxnav.types import make_agent_set, make_robot

ENV = CrowdNavEnv()
PARAMS = ENV.default_params()
SQUARE = CrowdNavEnv(scenario="square_crossing")
_reset = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))
_reset_square = jax.jit(jax.vmap(SQUARE.reset, in_axes=(0, None)))
_step = jax.jit(ENV.step)


def test_circle_reset_semantics():
    obs, state = _reset(jax.random.split(jax.random.key(0), 256), PARAMS)
    np.testing.assert_allclose(state.robot.position[0], [0.0, -4.0])
    np.testing.assert_allclose(state.robot.goal[0], [0.0, 4.0])
    np.testing.assert_allclose(state.robot.heading, np.pi / 2, rtol=1e-6)
    pos, goal = np.asarray(state.humans.position), np.asarray(state.humans.goal)
    np.testing.assert_array_equal(goal, -pos)  # exact negation, noise included
    radial = np.linalg.norm(pos, axis=-1)
    assert radial.min() > 4 - 0.75 and radial.max() < 4 + 0.75  # circle + noise of +-0.5 per axis
    assert np.all(np.asarray(state.humans.velocity) == 0)
    # rejection: each human >= r + r + 0.2 from every earlier agent's position and goal (robot first)
    robot = np.asarray(state.robot.position)
    robot_goal = np.asarray(state.robot.goal)
    for e in range(pos.shape[0]):
        placed_pos, placed_goal = [robot[e]], [robot_goal[e]]
        for h in range(5):
            for p, g in zip(placed_pos, placed_goal):
                assert np.linalg.norm(pos[e, h] - p) >= 0.8 - 1e-5
                assert np.linalg.norm(pos[e, h] - g) >= 0.8 - 1e-5
            placed_pos.append(pos[e, h])
            placed_goal.append(goal[e, h])


def test_square_reset_semantics():
    _, state = _reset_square(jax.random.split(jax.random.key(1), 256), SQUARE.default_params())
    pos, goal = np.asarray(state.humans.position), np.asarray(state.humans.goal)
    assert np.all(np.abs(pos) <= 5.0 + 1e-6) and np.all(np.abs(goal) <= 5.0 + 1e-6)
    assert np.all(np.sign(pos[..., 0]) == -np.sign(goal[..., 0]))  # start and goal on opposite sides
    for e in range(pos.shape[0]):
        for h in range(5):
            others = [np.asarray(state.robot.position[e])] + list(pos[e, :h])
            assert min(np.linalg.norm(pos[e, h] - o) for o in others) >= 0.8 - 1e-5
            goals = [np.asarray(state.robot.goal[e])] + list(goal[e, :h])
            assert min(np.linalg.norm(goal[e, h] - g) for g in goals) >= 0.8 - 1e-5


def test_fewer_humans_are_masked():
    params = ENV.make_params(num_humans=2)
    _, state = _reset(jax.random.split(jax.random.key(2), 4), params)
    np.testing.assert_array_equal(np.asarray(state.humans.mask), [[True, True, False, False, False]] * 4)
    _, next_state, *_ = jax.vmap(_step, in_axes=(0, 0, None, None))(
        jax.random.split(jax.random.key(3), 4), state, jnp.zeros(2), params
    )
    assert np.all(np.asarray(next_state.humans.position)[:, 2:] == 0)


def _scenario(robot_pos, robot_goal, human_pos, human_vel, human_goal=None):
    robot = make_robot(robot_pos, robot_goal, heading=np.pi / 2)
    humans = make_agent_set(human_pos, human_vel, 0.3, human_goal if human_goal is not None else human_pos, 1.0, size=5)
    return ENV.reset_to(robot, humans, PARAMS)[1]


def test_collision_uses_current_human_velocity_and_relative_segment():
    # the human sits 0.7 m ahead moving away at 1 m/s; the robot drives at it at 1 m/s: no relative
    # motion, gap 0.1 m -> danger, not collision
    state = _scenario([0, 0], [0, 4], [[0, 0.7]], [[0, 1.0]], [[0, 10]])
    _, _, reward, terminated, truncated, info = _step(jax.random.key(0), state, jnp.array([0.0, 1.0]), PARAMS)
    assert int(info["outcome"]) == DANGER and not terminated and not truncated
    np.testing.assert_allclose(float(reward), (0.1 - 0.2) * 0.5 * 0.25, atol=1e-6)
    # same geometry with the human standing: the relative segment reaches the robot -> collision
    state = _scenario([0, 0], [0, 4], [[0, 0.7]], [[0, 0.0]], [[0, 0.7]])
    _, _, reward, terminated, _, info = _step(jax.random.key(0), state, jnp.array([0.0, 1.0]), PARAMS)
    assert int(info["outcome"]) == COLLISION and bool(terminated)
    np.testing.assert_allclose(float(reward), -0.25)


def test_goal_and_nothing_rewards():
    state = _scenario([0, 3.5], [0, 4], [[3, -3]], [[0, 0]])
    _, next_state, reward, terminated, _, info = _step(jax.random.key(0), state, jnp.array([0.0, 1.0]), PARAMS)
    assert int(info["outcome"]) == REACH_GOAL and bool(terminated) and float(reward) == 1.0
    np.testing.assert_allclose(next_state.robot.position, [0, 3.75])  # agents move on the terminal step
    state = _scenario([0, 0], [0, 4], [[3, -3]], [[0, 0]])
    *_, reward, terminated, truncated, info = _step(jax.random.key(0), state, jnp.array([0.0, 0.5]), PARAMS)
    assert int(info["outcome"]) == NOTHING and float(reward) == 0.0


def test_timeout_is_checked_first_and_truncates():
    state = _scenario([0, 3.5], [0, 4], [[3, -3]], [[0, 0]]).replace(time=jnp.float32(24.0))
    _, _, reward, terminated, truncated, info = _step(jax.random.key(0), state, jnp.array([0.0, 1.0]), PARAMS)
    assert int(info["outcome"]) == TIMEOUT and bool(truncated) and not bool(terminated) and float(reward) == 0.0
    assert max_steps(PARAMS) == 97


def test_episode_runs_at_most_97_steps_and_humans_stop_at_goal():
    _, state = ENV.reset(jax.random.key(5), PARAMS)

    def body(carry, _):
        state, done = carry
        _, next_state, _, terminated, truncated, _ = ENV.step(jax.random.key(0), state, jnp.zeros(2), PARAMS)
        return (next_state, done | terminated | truncated), done | terminated | truncated

    (final, _), dones = jax.jit(lambda s: jax.lax.scan(body, (s, False), None, 120))(state)
    assert int(np.argmax(np.asarray(dones))) + 1 <= 97
    # 30 s of simulation: every human is at (within ORCA's tolerance) its unchanged goal
    np.testing.assert_array_equal(final.humans.goal, state.humans.goal)
    assert np.max(np.linalg.norm(np.asarray(final.humans.position - final.humans.goal), axis=-1)) < 0.05


@pytest.mark.slow
def test_humans_follow_rvo2_each_in_its_own_simulator():
    """The env's human step equals CrowdNav's per-human Python-RVO2 policy."""
    pyrvo = pytest.importorskip("pyrvo")
    _, state = _reset(jax.random.split(jax.random.key(7), 8), PARAMS)
    for e in range(8):
        s = jax.tree.map(lambda a: a[e], state)
        for _ in range(6):  # advance a few steps so humans have velocities
            _, s, *_ = _step(jax.random.key(0), s, jnp.zeros(2), PARAMS)
        ours = np.asarray(ENV.human_actions(s.humans, PARAMS))
        pos, vel, goal = (np.asarray(a, np.float64) for a in (s.humans.position, s.humans.velocity, s.humans.goal))
        for i in range(5):
            sim = pyrvo.RVOSimulator(0.25, 10.0, 10, 5.0, 5.0, 0.3, 1.0)
            sim.add_agent(tuple(pos[i]), 10.0, 10, 5.0, 5.0, 0.31, 1.0, tuple(vel[i]))
            for j in range(5):
                if j != i:
                    sim.add_agent(tuple(pos[j]), 10.0, 10, 5.0, 5.0, 0.31, 1.0, tuple(vel[j]))
            delta = goal[i] - pos[i]
            speed = np.linalg.norm(delta)
            sim.set_agent_pref_velocity(0, tuple(delta / speed if speed > 1 else delta))
            for k in range(1, 5):
                sim.set_agent_pref_velocity(k, (0.0, 0.0))
            sim.do_step()
            v = sim.get_agent_velocity(0)
            np.testing.assert_allclose(ours[i], [v.x, v.y], atol=1e-4)


def test_params_are_vmappable():
    params = jax.vmap(lambda d: PARAMS.replace(discomfort_dist=d))(jnp.array([0.2, 0.5]))
    state = _scenario([0, 0], [0, 4], [[0, 0.9]], [[0, 1.0]], [[0, 10]])
    _, _, reward, *_ = jax.vmap(ENV.step, in_axes=(None, None, None, 0))(
        jax.random.key(0), state, jnp.array([0.0, 1.0]), params
    )
    np.testing.assert_allclose(np.asarray(reward), [0.0, (0.3 - 0.5) * 0.5 * 0.25], atol=1e-6)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(human_radius=-0.3), "human_radius"),
        (dict(time_step=0.0), "time_step"),
        (dict(num_humans=6), "num_humans"),
        (dict(time_limit=float("nan")), "time_limit"),
        (dict(bogus=1), "unknown"),
    ],
)
def test_invalid_params_are_rejected(overrides, message):
    with pytest.raises(ValueError, match=message):
        ENV.make_params(**overrides)


def test_invalid_env_and_states_are_rejected():
    with pytest.raises(ValueError, match="scenario"):
        CrowdNavEnv(scenario="figure_eight")
    with pytest.raises(ValueError, match="NaN"):
        make_robot([np.nan, 0], [0, 4])
    with pytest.raises(ValueError, match="padded size"):
        make_agent_set(np.zeros((6, 2)), size=5)
    with pytest.raises(ValueError, match="radii"):
        make_agent_set(np.zeros((2, 2)), radius=-1.0, size=5)
    robot = make_robot([0, 0], [0, 4])
    humans = make_agent_set(np.zeros((2, 2)), size=5)
    with pytest.raises(ValueError, match="NaN"):
        ENV.reset_to(robot, humans.replace(position=humans.position.at[0, 0].set(jnp.nan)), PARAMS)
