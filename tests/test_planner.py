"""Planner: candidate sets, DWA admissibility, lookahead scoring, masked argmax, DWA-only baseline."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.crowdnav import CrowdNavEnv
from jaxnav import geometry, kinematics, value_networks
from jaxnav.env_contract import DangerParams, MovingGoalEnv
from jaxnav.planner import (
    Planner,
    PlannerParams,
    crowdnav_holonomic_actions,
    crowdnav_rotation_actions,
    masked_argmax,
    window_lattice,
)
from jaxnav.types import make_agent_set, make_robot

CROWDNAV_SPEEDS = [0.1289, 0.2862, 0.4785, 0.7132, 1.0]


@pytest.fixture(scope="module")
def holonomic():
    env = CrowdNavEnv(max_humans=5)
    params = env.make_params()
    network = value_networks.make_value_network("sarl")
    net_params = value_networks.init_params(network, jax.random.key(3), 5)
    return env, params, Planner(network=network), net_params


@pytest.fixture(scope="module")
def husky():
    env = CrowdNavEnv(max_humans=5, kinematics_model="unicycle")
    params = env.make_params()
    network = value_networks.make_value_network("sarl")
    net_params = value_networks.init_params(network, jax.random.key(4), 5)
    planner = Planner(kinematics="unicycle", candidates="lattice", lookahead="constant_velocity", network=network)
    return env, params, planner, net_params


def test_crowdnav_holonomic_action_set():
    actions = np.asarray(crowdnav_holonomic_actions(1.0))
    assert actions.shape == (81, 2)
    np.testing.assert_array_equal(actions[0], [0.0, 0.0])
    for k in range(16):
        for i in range(5):
            a = actions[1 + 5 * k + i]
            np.testing.assert_allclose(np.linalg.norm(a), CROWDNAV_SPEEDS[i], atol=1e-4)
            np.testing.assert_allclose(np.arctan2(a[1], a[0]) % (2 * np.pi), (k * np.pi / 8) % (2 * np.pi), atol=1e-5)
    rotations = np.asarray(crowdnav_rotation_actions(1.0))
    assert rotations.shape == (81, 2)
    np.testing.assert_allclose(rotations[1:6, 1], -np.pi / 4, atol=1e-6)
    np.testing.assert_allclose(rotations[-1, 1], np.pi / 4, atol=1e-6)


def test_lattice_spans_the_window_and_starts_with_the_brake():
    limits = kinematics.husky_limits()
    robot = make_robot((0, 0), (5, 0), speed=1.0, omega=0.5, velocity=(1.0, 0.0))
    lattice = np.asarray(window_lattice(robot, limits, 0.25, 4, 5))
    assert lattice.shape == (21, 2)
    np.testing.assert_allclose(lattice[0], [0.75, 0.25], atol=1e-6)  # full brake in 0.25 s at 1 m/s^2, 1 rad/s^2
    assert lattice[1:, 0].min() == pytest.approx(0.75) and lattice[1:, 0].max() == pytest.approx(1.0)
    assert lattice[1:, 1].min() == pytest.approx(0.25) and lattice[1:, 1].max() == pytest.approx(0.75)


def test_masked_argmax_takes_the_first_maximum_and_falls_back_to_the_brake():
    scores = jnp.array([1.0, 3.0, 3.0, 2.0])
    assert int(masked_argmax(scores, jnp.array([True, True, True, True]))) == 1
    assert int(masked_argmax(scores, jnp.array([True, False, True, True]))) == 2
    assert int(masked_argmax(scores, jnp.zeros(4, bool))) == 0


def test_wall_ahead_blocks_contact_and_enforces_braking_distance(husky):
    env, params, planner, _ = husky
    wall = geometry.make_clutter(boxes=[(1.5, 0.0, 0.1, 2.0, 0.0)])  # face at x = 1.4
    robot = make_robot((0, 0), (5, 0), speed=1.0, velocity=(1.0, 0.0), radius=0.3)
    humans = make_agent_set(np.zeros((0, 2)), size=5).observable()
    candidates = planner.candidates(robot, params)
    mask = np.asarray(planner.admissible(PlannerParams(), params, robot, humans, wall, candidates))
    speeds = np.asarray(candidates[:, 0])
    omegas = np.asarray(candidates[:, 1])
    # 1.4 - 0.3 = 1.1 m free straight ahead. Braking starts after the step (dt = 0.25 s) and the block is
    # known to the last clear sample (brake_horizon / 16 = 0.125 s): at v = 1 the arc is blocked from the
    # 1.125 s sample, so d_free = 1 * (1.125 - 0.125 - 0.25) = 0.75 m and sqrt(2 * 0.75 * 1) >= 1
    assert mask[np.isclose(omegas, 0.0) & (speeds <= 1.0)].all()

    def straight_mask(x, speed):
        robot = make_robot((x, 0), (5, 0), speed=speed, velocity=(speed, 0.0), radius=0.3)
        candidates = planner.candidates(robot, params)
        mask = np.asarray(planner.admissible(PlannerParams(), params, robot, humans, wall, candidates))
        straight = np.isclose(np.asarray(candidates[:, 1]), 0.0)
        return mask[straight], np.asarray(candidates[:, 0])[straight]

    # 0.3 m left at 1 m/s: the window holds v in [0.75, 1] and none of them can stop in time (without the
    # step's reaction time, v <= sqrt(2 * 0.3) ~ 0.77 would have passed, and the robot hit the wall)
    mask, v = straight_mask(0.8, 1.0)
    assert v.min() >= 0.75 - 1e-6 and not mask.any()
    # 0.3 m left at 0.5 m/s (window [0.25, 0.75]): v = 0.5 is blocked from the 0.625 s sample, d_free =
    # 0.5 * 0.25 = 0.125 m, sqrt(0.25) = 0.5: just admissible; v = 0.6 has d_free 0.15 < 0.18: out
    mask, v = straight_mask(0.8, 0.5)
    assert mask[v <= 0.5 + 1e-6].all() and not mask[v > 0.56].any()


def test_constant_velocity_workers_reject_candidates_that_run_into_them(holonomic):
    env, params, planner, _ = holonomic
    robot = make_robot((0, 0), (0, 4), radius=0.3)
    worker = make_agent_set([(0.0, 1.2)], velocity=[(0.0, -1.0)], size=5).observable()
    candidates = planner.candidates(robot, params)
    free = planner.admissible(PlannerParams(), params, robot, worker, geometry.empty_clutter(), candidates)
    assert bool(jnp.all(free))  # worker check off by default (CrowdNav)
    guarded = planner.admissible(
        PlannerParams(worker_horizon=1.0), params, robot, worker, geometry.empty_clutter(), candidates
    )
    guarded = np.asarray(guarded)
    up = np.asarray(candidates[:, 1]) > 0.9  # fast, nearly straight at the oncoming worker
    assert not guarded[up].any()
    assert not guarded[0]  # standing still, the worker walks into the robot within the horizon
    sideways = np.abs(np.asarray(candidates[:, 0])) > 0.9  # fast escapes to the left or right
    assert guarded[sideways].any()


@pytest.mark.parametrize("which", ["holonomic", "husky"])
def test_worker_check_admits_what_the_gap_form_admits(which, request):
    """On random near-worker states the worker check admits exactly what ``gap >= min(margin, gap now) - slack`` over
    every sample admits (masked workers, here at NaN positions, admit everything). A horizon batched over runs (a sweep: the zero-horizon skip becomes a select)
    gives each run what it gives alone, a zero horizon (the check off) included."""
    from jaxnav import planner as planner_module
    from jaxnav.types import ObservableAgents, RobotState

    env, params, planner, _ = request.getfixturevalue(which)
    sets, workers = 48, 5
    keys = jax.random.split(jax.random.key(11), 8)
    u = lambda k, shape, lo, hi: jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa: E731
    robot = RobotState(
        position=u(keys[0], (sets, 2), -0.5, 0.5),
        velocity=u(keys[1], (sets, 2), -0.5, 0.5),
        heading=u(keys[2], (sets,), -3, 3),
        speed=u(keys[3], (sets,), 0.0, 0.8),
        omega=u(keys[4], (sets,), -0.4, 0.4),
        goal=jnp.tile(jnp.array([0.0, 4.0]), (sets, 1)),
        radius=jnp.full(sets, 0.3),
        v_pref=jnp.ones(sets),
    )
    mask = jax.random.uniform(keys[5], (sets, workers)) < 0.7
    position = jnp.where(mask[..., None], u(keys[6], (sets, workers, 2), -2.0, 2.0), jnp.nan)
    humans = ObservableAgents(
        position=position,
        velocity=u(keys[7], (sets, workers, 2), -1.5, 1.5),
        radius=jnp.full((sets, workers), 0.3),
        mask=mask,
    )
    clutter = geometry.empty_clutter()

    def by_gaps(plan, robot, humans):
        candidates = planner.candidates(robot, params)
        times = plan.worker_horizon * jnp.arange(1, planner.horizon_samples + 1) / planner.horizon_samples
        gaps = planner_module._worker_gaps(robot, humans, planner._positions(robot, candidates, params, times), times)
        gap_now = geometry.norm2(robot.position - humans.position) - robot.radius - humans.radius
        floor = jnp.minimum(plan.worker_margin, gap_now)
        keeps = jnp.all((gaps >= floor - planner_module.CONTACT_SLACK) | ~humans.mask, axis=(1, 2))
        return planner.kinematically_feasible(robot, candidates, params) & keeps

    def check(plan, robot, humans):
        return planner.admissible(plan, params, robot, humans, clutter, planner.candidates(robot, params))

    plan = PlannerParams(worker_horizon=1.0, worker_margin=0.1)
    admitted = jax.jit(jax.vmap(functools.partial(check, plan)))(robot, humans)
    expected = jax.jit(jax.vmap(functools.partial(by_gaps, plan)))(robot, humans)
    np.testing.assert_array_equal(admitted, expected)
    assert 0.05 < float(jnp.mean(admitted)) < 0.95  # the states exercise both answers

    horizons = jnp.array([0.0, 1.0, 0.5])
    sweep = jax.vmap(
        lambda h: jax.vmap(lambda r, w: check(PlannerParams(worker_horizon=h, worker_margin=0.1), r, w))(robot, humans)
    )
    swept = jax.jit(sweep)(horizons)
    for i, h in enumerate(np.asarray(horizons)):
        alone = jax.jit(jax.vmap(functools.partial(check, PlannerParams(worker_horizon=float(h), worker_margin=0.1))))(
            robot, humans
        )
        np.testing.assert_array_equal(swept[i], alone)
    off = jax.vmap(lambda r: planner.kinematically_feasible(r, planner.candidates(r, params), params))(robot)
    np.testing.assert_array_equal(swept[0], off)


def test_privileged_lookahead_score_equals_hand_computation(holonomic):
    env, params, planner, net_params = holonomic
    _, state = env.reset(jax.random.key(0), params)
    candidates = planner.candidates(state.robot, params)
    look = planner.privileged_lookahead(env, state, candidates, params)
    scores = np.asarray(planner.scores(net_params, PlannerParams(), params, look))
    gamma_bar = 0.9 ** (0.25 * 1.0)
    for index in (0, 7, 44, 80):
        reward, _, robot_next, humans_next = env.lookahead(state, candidates[index], params)
        x, mask = value_networks.network_input(planner.network, robot_next, humans_next, "holonomic")
        value = planner.network.apply(net_params, x, mask)
        np.testing.assert_allclose(scores[index], float(reward) + gamma_bar * float(value), rtol=1e-5, atol=1e-6)


def test_constant_velocity_reward_is_crowdnavs_compute_reward(holonomic):
    env, params, planner, _ = holonomic
    robot = make_robot((0, 0), (0, 0.5), radius=0.3)
    humans = make_agent_set([(0.0, -0.65), (3.0, 3.0)], velocity=[(0.0, 0.0), (0.0, 0.0)], size=5).observable()
    actions = jnp.array([[0.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 0.0]])
    look = planner.constant_velocity_lookahead(robot, humans, actions, params)
    reward = np.asarray(look.reward)
    # stop: gap 0.05 < 0.2 -> (0.05 - 0.2) * 0.5 * 0.25; up: reaches goal (0, 0.25) within 0.3; down: collision
    np.testing.assert_allclose(reward[0], (0.05 - 0.2) * 0.5 * 0.25, atol=1e-6)
    assert reward[1] == pytest.approx(1.0)
    assert reward[2] == pytest.approx(-0.25)


def test_constant_velocity_lookahead_charges_dangerous_approaches_to_workers(holonomic):
    """Site reward terms (``danger_penalty``): a fast approach within ``danger_range`` of a worker costs
    ``danger_penalty * dt * excess``; a standing worker counts as not seeing the robot; entities past
    ``worker_slots`` (clutter) and a run without ``worker_slots`` are not charged."""
    from envs.site import SiteEnv

    _, _, planner, _ = holonomic
    site_params = SiteEnv(max_workers=2).make_params(danger_penalty=3.0)
    robot = make_robot((0, 0), (0, 5.0), radius=0.3)
    # slot 0: a worker 1.5 m ahead (standing, or walking towards the robot); slot 1: a clutter entity below
    actions = jnp.array([[1.0, 0.0], [0.0, -1.0], [0.0, 0.0]])
    for velocity, excess in (((0.0, 0.0), 1.0 - 0.2), ((-0.5, 0.0), 1.0 - 0.5)):
        humans = make_agent_set([(1.5, 0.0), (0.0, -1.5)], velocity=[velocity, (0.0, 0.0)], size=4).observable()
        charged = np.asarray(
            planner.constant_velocity_lookahead(robot, humans, actions, site_params, worker_slots=1).reward
        )
        plain = np.asarray(planner.constant_velocity_lookahead(robot, humans, actions, site_params).reward)
        np.testing.assert_allclose(charged[0], plain[0] - 3.0 * 0.25 * excess, atol=1e-6)
        np.testing.assert_allclose(charged[1:], plain[1:], atol=0)  # away from the worker; into the entity
        assert plain[0] == 0.0  # no discomfort: the gap stays above 0.2 m


def test_the_site_env_and_its_params_carry_the_optional_contracts_and_crowdnav_does_not():
    """What :meth:`Planner.act` and the constant-velocity lookahead detect: the site's moving goal and danger terms."""
    from envs.site import SiteEnv

    site = SiteEnv(max_workers=2)
    assert isinstance(site, MovingGoalEnv) and isinstance(site.make_params(), DangerParams)
    crowdnav = CrowdNavEnv(max_humans=2)
    assert not isinstance(crowdnav, MovingGoalEnv) and not isinstance(crowdnav.make_params(), DangerParams)


def test_planner_never_picks_an_inadmissible_candidate(husky):
    env, params, planner, net_params = husky
    clutter = geometry.make_clutter(
        boxes=[(0.0, 0.0, 0.4, 0.4, 0.3), (1.5, -2.0, 0.3, 1.0, 0.0)], circles=[(-1.0, 1.0, 0.3)]
    )
    plan_params = PlannerParams(worker_horizon=1.0, worker_margin=0.05)

    def decide(key):
        _, state = env.reset(key, params)
        robot = state.robot.replace(speed=jax.random.uniform(key, (), maxval=1.0))
        state = state.replace(robot=robot)
        return planner.act(net_params, plan_params, env, state, params, clutter, key=key, epsilon=0.3)

    decisions = jax.jit(jax.vmap(decide))(jax.random.split(jax.random.key(5), 64))
    picked = np.take_along_axis(np.asarray(decisions.admissible), np.asarray(decisions.index)[:, None], 1)[:, 0]
    assert np.all(picked | np.asarray(decisions.fallback))
    assert np.asarray(decisions.fallback).mean() < 0.5


def test_dwa_only_policy_swerves_a_husky_past_a_box(husky):
    env, params, planner, _ = husky
    box = geometry.make_clutter(boxes=[(0.9, 0.0, 0.5, 0.5, 0.0)])  # juts 0.1 m into the straight path
    humans = make_agent_set(np.zeros((0, 2)), size=5).observable()
    robot = make_robot((0.2, -4.0), (0.0, 4.0), heading=np.pi / 2, radius=0.3)

    def step(robot, _):
        decision = planner.dwa_decide(PlannerParams(), params, robot, humans, box)
        nxt = kinematics.apply_action("unicycle", robot, decision.action, params.robot_limits, params.time_step)
        return nxt, (nxt.position, geometry.disc_clearance(box, nxt.position, nxt.radius))

    final, (path, clearance) = jax.jit(lambda r: jax.lax.scan(step, r, None, length=80))(robot)
    distance = np.linalg.norm(np.asarray(path) - np.array([0.0, 4.0]), axis=1)
    assert distance.min() < 0.3, f"closest approach to the goal {distance.min():.2f} m"
    assert np.asarray(clearance).min() > 0.0


def test_at_goal_brake_holds_for_a_fixed_goal_and_not_for_a_moving_one(husky):
    """The planners brake within half the robot radius of the goal (the default; CrowdNav: the radius, which the
    reach test ends the episode at first); a moving goal (the accompany follow point: ``brake_at_goal=False``, traced)
    keeps the argmax, so the robot can keep pace."""
    env, params, planner, net_params = husky
    humans = make_agent_set(np.zeros((0, 2)), size=5).observable()
    clutter = geometry.empty_clutter()
    robot = make_robot((0.0, 0.0), (0.1, 0.0), heading=0.0, radius=0.3).replace(speed=jnp.float32(0.6))
    short = robot.replace(goal=jnp.array([0.2, 0.0], jnp.float32))  # within the radius, outside half of it
    assert int(jax.jit(lambda r: planner.dwa_decide(PlannerParams(), params, r, humans, clutter).index)(short)) != 0
    look = lambda c: planner.constant_velocity_lookahead(robot, humans, c, params)  # noqa: E731

    @jax.jit
    def decisions(brake):
        return (
            planner.dwa_decide(PlannerParams(), params, robot, humans, clutter),
            planner.dwa_decide(PlannerParams(), params, robot, humans, clutter, brake_at_goal=brake),
            planner.decide(net_params, PlannerParams(), params, robot, humans, clutter, look),
            planner.decide(net_params, PlannerParams(), params, robot, humans, clutter, look, brake_at_goal=brake),
        )

    dwa_default, dwa_held, sarl_default, sarl_held = decisions(jnp.bool_(True))
    _, dwa_free, _, sarl_free = decisions(jnp.bool_(False))
    for default, held, free in ((dwa_default, dwa_held, dwa_free), (sarl_default, sarl_held, sarl_free)):
        assert int(default.index) == 0 and int(held.index) == 0  # CrowdNav: brake at the goal
        np.testing.assert_array_equal(np.asarray(default.action), np.asarray(held.action))
        masked = np.where(np.asarray(free.admissible), np.asarray(free.scores), -np.inf)
        assert int(free.index) == int(np.argmax(masked)) != 0  # the plain argmax, not the brake
    assert float(dwa_free.action[0]) > 0.3  # keeps driving


def test_act_reads_the_envs_moving_goal_flag(husky):
    """``Planner.act`` turns the at-goal brake off where a moving-goal env's ``goal_is_moving(state)`` says so."""
    env, params, planner, net_params = husky
    _, state = env.reset(jax.random.key(2), params)
    state = state.replace(robot=state.robot.replace(goal=state.robot.position, speed=jnp.float32(0.5)))

    class Moving:  # the CrowdNav env as a MovingGoalEnv whose goal stands still
        def __init__(self, moving):
            self.moving = moving

        def __getattr__(self, name):
            return getattr(env, name)

        def goal_is_moving(self, state):
            return jnp.bool_(self.moving)

        def goal_velocity(self, state):
            return jnp.zeros(2)

    assert isinstance(Moving(True), MovingGoalEnv) and not isinstance(env, MovingGoalEnv)
    plan = PlannerParams()
    fixed = planner.act(net_params, plan, env, state, params)
    held = planner.act(net_params, plan, Moving(False), state, params)
    free = planner.act(net_params, plan, Moving(True), state, params)
    assert int(fixed.index) == int(held.index) == 0
    assert int(free.index) == int(masked_argmax(free.scores, free.admissible)) != 0


def test_decide_names_its_parts_for_profiler_traces(holonomic):
    """``benchmarks/trace_policy_decision.py`` groups device time by these scopes; a refactor must keep them."""
    env, params, planner, net_params = holonomic
    _, state = env.reset(jax.random.key(0), params)
    lowered = jax.jit(lambda s: planner.act(net_params, PlannerParams(), env, s, params)).lower(state)
    text = lowered.as_text(debug_info=True)
    for scope in ("candidates", "admissible", "lookahead", "value"):
        assert f"/{scope}/" in text, scope
