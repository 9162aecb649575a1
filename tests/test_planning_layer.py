"""The site's planning layer: the following controller, the reachable local goal, reverse rows,
turning in place and the tracked workers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import geometry, kinematics, navigation, sensing
from jaxnav.following import FollowParams, follow_goal, trail_goal
from jaxnav.planner import Planner, PlannerParams, window_lattice
from jaxnav.types import ObservableAgents, RobotState

F = FollowParams(follow_gap=jnp.float32(1.1), follow_angle=jnp.float32(0.0), moving_speed=jnp.float32(0.25))
D = 0.6 + 0.3 + 1.1  # robot radius + target radius + follow gap


@pytest.mark.parametrize(
    "robot,velocity,expected",
    [
        ((-1.0, 0.5), (0.6, 0.0), (-D, 0.0)),  # behind a walker: straight behind it
        ((3.0, 0.5), (0.6, 0.0), (0.0, D)),  # ahead (it turned back): beside it on the robot's side, out of its path
        ((3.0, -0.5), (0.6, 0.0), (0.0, -D)),
        ((0.0, 3.0), (0.0, 0.0), (0.0, D)),  # it stands: the stated distance on the line towards the robot
        ((0.0, 3.0), (0.1, 0.0), (0.0, D)),  # below the walking speed it stands (track noise)
    ],
)
def test_follow_goal(robot, velocity, expected):
    goal = follow_goal(jnp.array(robot), 0.6, jnp.zeros(2), jnp.array(velocity), 0.3, F)
    np.testing.assert_allclose(goal, expected, atol=1e-5)


def test_follow_angle_turns_towards_the_robots_side():
    params = F.replace(follow_angle=jnp.float32(np.pi / 2))
    left = follow_goal(jnp.array([-1.0, 1.0]), 0.6, jnp.zeros(2), jnp.array([1.0, 0.0]), 0.3, params)
    right = follow_goal(jnp.array([-1.0, -1.0]), 0.6, jnp.zeros(2), jnp.array([1.0, 0.0]), 0.3, params)
    np.testing.assert_allclose(left, [0.0, D], atol=1e-5)
    np.testing.assert_allclose(right, [0.0, -D], atol=1e-5)


def test_trail_goal_takes_the_newest_trail_point_in_straight_line_reach():
    wall = geometry.make_clutter(boxes=[(2.0, 0.0, 0.2, 1.5, 0.0)])  # between the robot and the follow goal
    trail = jnp.array([[0.0, 2.5], [2.0, 2.5], [4.0, 2.5], [4.0, 0.5]])
    mask = jnp.array([True, True, True, True])
    got = trail_goal(jnp.zeros(2), 0.6, jnp.array([4.0, 0.0]), trail, mask, wall, 0.1)
    np.testing.assert_allclose(got, [0.0, 2.5])  # the newest points lie behind the wall too
    free = trail_goal(jnp.zeros(2), 0.6, jnp.array([0.0, -3.0]), trail, mask, wall, 0.1)
    np.testing.assert_allclose(free, [0.0, -3.0])  # a follow goal in reach is kept
    none = trail_goal(jnp.zeros(2), 0.6, jnp.array([4.0, 0.0]), trail, jnp.zeros(4, bool), wall, 0.1)
    np.testing.assert_allclose(none, [4.0, 0.0])  # nothing recorded: the goal


def test_local_goal_stays_in_straight_line_reach():
    """A field that bends round a box: the point 3 m along it lies behind the box's corner; with the clutter the local
    goal is the farthest descent cell the robot disc reaches in a straight line."""
    res = 0.5
    box = geometry.make_clutter(boxes=[(5.0, 4.5, 0.5, 2.5, 0.0)])
    centres = np.stack(np.meshgrid((np.arange(20) + 0.5) * res, (np.arange(20) + 0.5) * res), -1)
    clearance = jax.vmap(jax.vmap(lambda p: geometry.signed_distance(box, p)))(jnp.asarray(centres, jnp.float32))
    costs = navigation.cell_costs(clearance, 0.4, 1.2, 3.0)
    goal = jnp.array([8.0, 4.0])
    field = navigation.cost_to_goal(costs, goal, (0.0, 0.0), res)
    reach = lambda start, point: float(geometry.segment_distance(box, start, point)) - 0.6  # noqa: E731
    bent = 0
    for start in ([3.5, 2.3], [3.6, 2.6], [3.5, 6.7], [3.4, 6.2], [2.0, 4.5]):
        start = jnp.array(start)
        plain = navigation.local_goal(field, (0.0, 0.0), res, start, goal, 3.0)
        seen = navigation.local_goal(field, (0.0, 0.0), res, start, goal, 3.0, clutter=box, radius=0.6, clearance=0.1)
        bent += reach(start, plain) < 0.1
        assert reach(start, seen) >= 0.1 - 1e-3
        assert float(jnp.linalg.norm(seen - start)) > 0.4  # still down the field, not the robot's own cell
    assert bent >= 2  # the plain local goal lay behind the corner from some of the starts


@pytest.fixture(scope="module")
def husky():
    from envs.crowdnav import CrowdNavEnv

    env = CrowdNavEnv(max_humans=2, kinematics_model="unicycle")
    params = env.make_params()
    return params, Planner(kinematics="unicycle", candidates="lattice", reverse_speeds=2)


def _robot(position, heading, speed=0.0, goal=(0.0, 5.0)):
    return RobotState(
        position=jnp.asarray(position, jnp.float32),
        velocity=jnp.zeros(2, jnp.float32),
        heading=jnp.float32(heading),
        speed=jnp.float32(speed),
        omega=jnp.float32(0.0),
        goal=jnp.asarray(goal, jnp.float32),
        radius=jnp.float32(0.6),
        v_pref=jnp.float32(1.0),
    )


def test_reverse_rows_follow_the_forward_lattice(husky):
    params, planner = husky
    limits = params.robot_limits
    assert limits.min_speed == np.float32(-kinematics.HUSKY_REVERSE_SPEED)
    still = _robot((0.0, 0.0), 0.0)
    forward = window_lattice(still, limits, params.time_step, 8, 10)
    both = planner.candidates(still, params)
    assert both.shape == (1 + 10 * 10, 2) and planner.num_candidates == 101
    np.testing.assert_array_equal(both[: forward.shape[0]], forward)  # the forward rows are the lattice's
    assert float(forward[1:, 0].min()) == 0.0  # turning in place stays in the lattice
    reverse = np.asarray(both[forward.shape[0] :, 0])
    np.testing.assert_allclose(sorted(set(reverse.round(4))), [-0.25, -0.125])  # one step of braking acceleration
    fast = planner.candidates(_robot((0.0, 0.0), 0.0, speed=0.8), params)
    assert float(fast[:, 0].min()) >= 0.55 - 1e-6  # no reverse reachable: the rows repeat the slowest speed


def test_dwa_turns_in_place_towards_a_goal_behind_a_wall(husky):
    """Facing a wall with the goal to its right, the DWA turns in place (it used to tie every turn with the brake)."""
    params, planner = husky
    wall = geometry.make_clutter(boxes=[(0.0, 0.75, 2.0, 0.1, 0.0)])  # 0.05 m ahead of the robot disc
    robot = _robot((0.0, 0.0), np.pi / 2, goal=(5.0, 0.0))
    plan = PlannerParams(worker_horizon=0.0, clutter_margin=0.05)
    nobody = ObservableAgents(
        position=jnp.zeros((1, 2)), velocity=jnp.zeros((1, 2)), radius=jnp.full(1, 0.3), mask=jnp.zeros(1, bool)
    )
    decision = planner.dwa_decide(plan, params, robot, nobody, wall)
    assert int(decision.index) != 0 and float(decision.action[1]) < 0.0  # clockwise, towards the goal


def test_tracked_workers_coast_out_of_view_and_are_reported_at_the_present():
    """A detection ``latency`` steps old is moved on at its velocity; a worker that leaves the cameras' view stays
    tracked for ``track_coast_time`` and is then dropped."""
    params = sensing.make_sensor_params(
        position_noise_std=0.0,
        position_noise_per_meter=0.0,
        velocity_noise_std=0.0,
        dropout_prob=0.0,
        latency_steps=1,
        pose_noise_std=0.0,
        heading_noise_std=0.0,
        pose_drift_std=0.0,
        heading_drift_std=0.0,
        track_coast_time=0.5,
    )
    robot = _robot((0.0, 0.0), 0.0)
    dt = 0.25
    state = sensing.init_sensor(1, 2)
    walker = lambda x, y: ObservableAgents(  # noqa: E731
        position=jnp.array([[x, y]]), velocity=jnp.array([[0.4, 0.0]]), radius=jnp.array([0.3]), mask=jnp.array([True])
    )
    sense = jax.jit(lambda key, s, w: sensing.sense(key, s, robot, w, params, None, dt=dt))
    key = jax.random.key(0)
    state, _, seen = sense(key, state, walker(3.0, 0.0))
    assert not bool(seen.mask[0])  # inside the latency window
    state, _, seen = sense(key, state, walker(3.1, 0.0))
    np.testing.assert_allclose(seen.position[0], [3.1, 0.0], atol=1e-6)  # the 0.25 s old detection, moved on
    behind = walker(-3.0, 0.0)  # out of view from now on
    ages = []
    for _ in range(4):
        state, _, seen = sense(key, state, behind)
        ages.append(bool(seen.mask[0]))
    # seen once more from the latency buffer (a detection made 0.25 s before), coasted until 0.5 s after it was made,
    # then dropped
    assert ages == [True, True, False, False]


def test_dwa_keeps_the_worker_margin_from_workers_not_from_clutter_entities(husky):
    """The site's ``obs.humans`` lists clutter entities after the workers (for the value network); the DWA's worker
    margin applies to the workers only (``obs.workers``), as on the rover, where clutter has its own margin. With the
    entity taken for a worker, driving on towards a box 0.4 m ahead would break the 0.2 m worker margin."""
    from types import SimpleNamespace

    from envs.dwa import moving_goal_dwa

    params, planner = husky
    box = geometry.make_clutter(boxes=[(0.0, 1.2, 2.0, 0.2, 0.0)])  # its face 0.4 m ahead of the robot disc
    robot = _robot((0.0, 0.0), np.pi / 2, speed=0.5, goal=(0.0, 5.0))
    entity = ObservableAgents(
        position=jnp.array([[0.0, 1.05]]), velocity=jnp.zeros((1, 2)), radius=jnp.full(1, 0.05), mask=jnp.ones(1, bool)
    )
    nobody = ObservableAgents(
        position=jnp.zeros((1, 2)), velocity=jnp.zeros((1, 2)), radius=jnp.full(1, 0.3), mask=jnp.zeros(1, bool)
    )
    humans = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), nobody, entity)
    obs = SimpleNamespace(robot=robot, humans=humans, workers=nobody)
    plan = PlannerParams(clutter_margin=0.05, worker_horizon=1.0, worker_margin=0.2)
    default = moving_goal_dwa(planner, plan, None, None, obs, params, box)
    as_workers = moving_goal_dwa(planner, plan, None, None, obs, params, box, humans=humans)
    forward = np.asarray(planner.candidates(robot, params)[:, 0]) > 0.3
    assert np.any(np.asarray(default.admissible) & forward)
    assert not np.any(np.asarray(as_workers.admissible) & forward)


class _Follow:
    """A stand-in env whose goal follows a worker walking at ``velocity`` (the site's accompany hooks)."""

    def __init__(self, velocity, follows=True):
        self.velocity, self.follows = jnp.asarray(velocity, jnp.float32), follows

    def goal_is_moving(self, state):
        return jnp.linalg.norm(self.velocity) > 0.25

    def goal_velocity(self, state):
        return self.velocity

    def follows_worker(self, state):
        return jnp.bool_(self.follows)

    def goal_ahead(self, state, seconds):
        return state.goal + seconds * self.velocity


@pytest.mark.parametrize(
    "velocity,ahead,follows,expected",
    [
        ((0.6, 0.0), 0.3, True, 0.75),  # near the goal: the target's speed plus at most FOLLOW_CLOSING_SPEED
        ((0.6, 0.0), 1.5, True, 1.0),  # far behind: catching up at speed (clipped to the maximum)
        ((0.6, 0.0), -0.4, True, 0.2),  # ahead of the goal: slower than the target
        ((0.0, 0.0), 0.3, True, 0.15),  # a standing target: approach its follow goal slowly
        ((0.0, 0.0), 0.3, False, 1.0),  # not following anyone: the maximum speed
    ],
)
def test_following_speed(velocity, ahead, follows, expected):
    from types import SimpleNamespace

    from envs.dwa import following_speed

    robot = _robot((0.0, 0.0), 0.0, goal=(ahead, 0.0))
    obs = SimpleNamespace(robot=robot)
    got = following_speed(_Follow(velocity, follows), SimpleNamespace(goal=robot.goal), obs, 1.0)
    np.testing.assert_allclose(float(got), expected, atol=1e-5)


def test_dwa_follower_closes_a_lag_behind_a_walking_target(husky):
    """A follower 0.8 m behind its goal, the target walking at 0.6 m/s: the DWA speeds up as fast as its window
    allows. Scored from the held arcs' ends, the goal predicted 2 s ahead lies within the faster arcs' reach, and
    without aiming beyond it the faster arcs score as overshooting it."""
    from types import SimpleNamespace

    from envs import dwa

    params, planner = husky
    robot = _robot((0.0, 0.0), 0.0, speed=0.6, goal=(0.8, 0.0))
    nobody = ObservableAgents(
        position=jnp.zeros((1, 2)), velocity=jnp.zeros((1, 2)), radius=jnp.full(1, 0.3), mask=jnp.zeros(1, bool)
    )
    obs = SimpleNamespace(robot=robot, humans=nobody, workers=nobody)
    env, state = _Follow((0.6, 0.0)), SimpleNamespace(goal=robot.goal)
    plan = PlannerParams(clutter_margin=0.05, worker_horizon=1.0, worker_margin=0.2)
    empty = geometry.empty_clutter()
    decision = dwa.moving_goal_dwa(planner, plan, env, state, obs, params, empty)
    assert float(decision.action[0]) >= 0.85 - 1e-4  # the fastest the dynamic window allows (0.6 + 0.25)
    # the predicted goal itself (no aim beyond it) holds the follower at about the target's speed
    near = robot.replace(goal=env.goal_ahead(state, plan.brake_horizon))
    speed = dwa.following_speed(env, state, obs, 1.0)
    held = planner.dwa_decide(plan, params, near, nobody, empty, brake_at_goal=False, desired_speed=speed)
    assert float(held.action[0]) < float(decision.action[0]) - 0.05
