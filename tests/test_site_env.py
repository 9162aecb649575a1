"""Tests for envs.site: the construction-site env (send / summon / accompany, collisions, sensing, DWA).

One small layout pool (20 x 15 m, coarse 0.25 m feasibility grid, 20 object slots), 3 workers,
6 clutter entities. Every test reuses the module-scoped jitted ``reset_with_layout`` / ``step``
(tasks, poses and parameters are traced), so each is compiled once.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import site
from envs import site_layout as sl
from envs import site_workers as sw
from jaxnav import following, geometry
from jaxnav.planner import Planner, PlannerParams

CONFIG = sl.SiteLayoutConfig(
    grid_resolution=0.25,
    max_area=(20.0, 15.0),
    random_wall_side=False,
    max_zones=3,
    tall_slots=(2, 2, 2, 2, 2),
    low_slots=(2, 2, 2, 2, 2),
)
ENV = site.SiteEnv(max_workers=3, layout_config=CONFIG, num_clutter_entities=6)
LAYOUT_PARAMS = dict(
    area_size=[20.0, 15.0],
    num_zones=3,
    zone_spacing=4.0,
    bench_distance_min=8.0,
    bench_distance_max=10.0,
    num_tall=8,
    num_low=8,
)
# FoV, occlusion and range as the default sensor, but no noise, dropout, latency or drift
EXACT_SENSOR = dict(
    position_noise_std=0.0,
    position_noise_per_meter=0.0,
    velocity_noise_std=0.0,
    dropout_prob=0.0,
    latency_steps=0,
    pose_noise_std=0.0,
    heading_noise_std=0.0,
    pose_drift_std=0.0,
    heading_drift_std=0.0,
)


def make_params(**overrides):
    base = dict(
        layout=LAYOUT_PARAMS,
        workers=dict(num_workers=3, attention_prob=0.0),
        sensor=EXACT_SENSOR,
        collision_penalty=-0.25,
        clutter_collision_penalty=-0.4,
    )
    base.update(overrides)
    return ENV.make_params(**base)


@pytest.fixture(scope="module")
def pool():
    return ENV.with_layout_pool(make_params(), jax.random.key(0), 2).layout_pool.layout


@pytest.fixture(scope="module")
def layout(pool):
    return sl.unbatch(pool, 0)


@pytest.fixture(scope="module")
def fns():
    return dict(reset=jax.jit(ENV.reset_with_layout), step=jax.jit(ENV.step))


def start(fns, layout, task, params=None, seed=1):
    return fns["reset"](jax.random.key(seed), layout, make_params() if params is None else params, task)


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


@pytest.mark.slow
def test_reset_step_shapes_under_vmap_over_keys_and_params(pool):
    params = make_params().replace(layout_pool=ENV.make_layout_pool(pool))
    batch = 3
    batched = params.replace(clutter_collision_penalty=jnp.array([-0.1, -0.2, -0.3], jnp.float32))
    axes = jax.tree.map(lambda _: None, params).replace(clutter_collision_penalty=0)

    def reset_step(key, p):
        obs, state = ENV.reset(key, p)
        obs2, state2, reward, terminated, truncated, info = ENV.step(key, state, jnp.array([0.5, 0.2]), p)
        return obs, obs2, state2, reward, terminated, truncated, info

    obs, obs2, state, reward, terminated, truncated, info = jax.jit(jax.vmap(reset_step, (0, axes)))(
        jax.random.split(jax.random.key(3), batch), batched
    )
    rows = ENV.max_workers + ENV.num_clutter_entities
    for o in (obs, obs2):
        assert o.humans.position.shape == (batch, rows, 2) and o.humans.mask.shape == (batch, rows)
        assert o.workers.position.shape == (batch, ENV.max_workers, 2)
        assert o.entities.position.shape == (batch, ENV.num_clutter_entities, 2)
        assert o.robot.position.shape == (batch, 2)
    assert reward.shape == terminated.shape == truncated.shape == (batch,)
    assert info["outcome"].shape == info["dmin"].shape == info["clutter_clearance"].shape == (batch,)
    assert state.workers.position.shape == (batch, ENV.max_workers, 2)
    assert np.all(np.asarray(state.steps) == 1)
    assert np.all(np.isfinite(np.asarray(obs2.humans.position)))


@pytest.mark.slow
def test_a_pooled_episode_equals_the_same_layout_held_in_the_state(fns, pool):
    """A state reset from the pool keeps only the layout's index; stepping it gives the episode that holding
    the layout in the state gives (the pool's geometry is derived apart: equal to float32 rounding)."""
    params = make_params(layout_pool=pool)  # make_params wraps a batch of SiteLayouts into a SiteMap pool
    assert isinstance(params.layout_pool, site.SiteMap) and params.layout_pool.size == 2
    key = jax.random.key(4)
    obs_pooled, pooled = jax.jit(ENV.reset_from_pool)(key, 1, params, site.SUMMON)
    obs_held, held = fns["reset"](key, sl.unbatch(pool, 1), params, site.SUMMON)
    assert pooled.site_map is None and int(pooled.layout_index) == 1
    assert held.site_map is not None and int(held.layout_index) == -1
    close = lambda a, b: jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, atol=1e-5), a, b)  # noqa: E731
    close(obs_pooled, obs_held)
    close(ENV.site_map(pooled, params), ENV.site_map(held, params))
    for action in ([0.5, 0.2], [0.8, -0.3], [0.3, 0.0]):
        obs_pooled, pooled, reward_pooled, *_ = fns["step"](key, pooled, jnp.array(action), params)
        obs_held, held, reward_held, *_ = fns["step"](key, held, jnp.array(action), params)
        close(obs_pooled, obs_held)
        np.testing.assert_allclose(reward_pooled, reward_held, atol=1e-6)
    with pytest.raises(ValueError, match="no layout_pool"):
        ENV.site_map(pooled, make_params())
    with pytest.raises(ValueError, match="layout_pool must be"):
        make_params(layout_pool=np.zeros(3))


def test_each_task_sets_the_right_goal(fns, layout):
    lay = jax.tree.map(np.asarray, layout)
    _, s = start(fns, layout, site.SEND)
    assert int(s.task) == site.SEND
    np.testing.assert_allclose(s.robot.goal, lay.bench_access, atol=1e-5)
    assert np.min(np.linalg.norm(lay.zone_access[lay.zone_mask] - np.asarray(s.robot.position), axis=1)) < 1e-5

    _, s = start(fns, layout, site.SUMMON)
    assert int(s.task) == site.SUMMON
    np.testing.assert_allclose(s.robot.position, lay.bench_access, atol=1e-5)
    caller = int(s.target)
    assert bool(s.workers.mask[caller])
    np.testing.assert_allclose(s.robot.goal, lay.zone_access[int(s.workers.zone_index[caller])], atol=1e-5)

    _, s = start(fns, layout, site.ACCOMPANY)
    assert int(s.task) == site.ACCOMPANY and int(s.target) == 0
    assert int(s.workers.behavior[0]) == sw.ZONE_WALK and bool(s.workers.mask[0])
    gap = (
        np.linalg.norm(np.asarray(s.robot.position - s.workers.position[0]))
        - float(s.robot.radius)
        - float(s.workers.radius[0])
    )
    assert 0.7 - 1e-3 <= gap <= 1.5 + 1e-3
    assert float(geometry.disc_clearance(layout.clutter, s.robot.position, s.robot.radius)) > 0.0
    # the follow goal: accompany_follow_gap (1.2 m) from the (standing) target, towards the robot
    follow_gap = np.linalg.norm(np.asarray(s.robot.goal - s.workers.position[0])) - float(s.robot.radius) - 0.3
    assert abs(follow_gap - 1.2) < 1e-4


def _near_bench(state, layout, toward_bench: bool, offset=0.0):
    """The robot at the bench access point (clear of objects), facing the bench or away from it, at full speed."""
    lay = jax.tree.map(np.asarray, layout)
    away = _unit(lay.bench_access - lay.bench_center)
    direction = -away if toward_bench else away
    position = lay.bench_access + offset * direction
    robot = state.robot.replace(
        position=jnp.asarray(position),
        heading=jnp.float32(np.arctan2(direction[1], direction[0])),
        speed=jnp.float32(1.0),
        velocity=jnp.asarray(direction),
    )
    return state.replace(robot=robot), direction


def _park_workers(state, positions):
    """Workers at ``positions`` (N, 2), dwelling for a long time (they stand still)."""
    n = state.workers.size
    w = state.workers.replace(
        position=jnp.asarray(positions, jnp.float32),
        goal=jnp.asarray(positions, jnp.float32),
        velocity=jnp.zeros((n, 2)),
        phase=jnp.full((n,), sw.DWELL, jnp.int32),
        phase_time=jnp.zeros(n),
        phase_duration=jnp.full((n,), 100.0),
        mask=jnp.ones(n, bool),
        v_pref=jnp.zeros(n),
    )
    return state.replace(workers=w)


def _far_positions(layout, n):
    lay = jax.tree.map(np.asarray, layout)
    return np.array(lay.zone_centers[:n], np.float32)


@pytest.mark.slow
def test_worker_collision_detected_with_its_penalty(fns, layout):
    params = make_params()
    _, s = start(fns, layout, site.SUMMON, params)
    s, direction = _near_bench(s, layout, toward_bench=False)
    workers = _far_positions(layout, 3)
    workers[1] = np.asarray(s.robot.position) + direction * (0.6 + 0.3 + 0.1)  # 0.1 m ahead; the step moves 0.25 m
    s = _park_workers(s, workers)
    _, s2, reward, terminated, truncated, info = fns["step"](jax.random.key(0), s, jnp.array([1.0, 0.0]), params)
    assert int(info["outcome"]) == site.COLLISION
    assert float(reward) == pytest.approx(-0.25)
    assert bool(terminated) and not bool(truncated)
    assert float(info["dmin"]) < 0


def test_clutter_collision_detected_with_its_penalty(fns, layout):
    params = make_params()
    _, s = start(fns, layout, site.SUMMON, params)
    s, _ = _near_bench(s, layout, toward_bench=True, offset=0.3)  # 0.1 m from the bench, driving at it
    s = _park_workers(s, _far_positions(layout, 3))
    assert float(geometry.disc_clearance(layout.clutter, s.robot.position, s.robot.radius)) == pytest.approx(
        0.1, abs=1e-3
    )
    _, _, reward, terminated, truncated, info = fns["step"](jax.random.key(0), s, jnp.array([1.0, 0.0]), params)
    assert int(info["outcome"]) == site.CLUTTER_COLLISION
    assert float(reward) == pytest.approx(-0.4)
    assert bool(terminated) and not bool(truncated)
    # driving away from the bench from the same spot is no collision
    s_away, _ = _near_bench(s, layout, toward_bench=False)
    _, _, _, terminated, _, info = fns["step"](jax.random.key(0), s_away, jnp.array([1.0, 0.0]), params)
    assert int(info["outcome"]) != site.CLUTTER_COLLISION and not bool(terminated)


def test_low_clutter_policy_masks(layout):
    state_like = type("S", (), {"site_map": site.SiteMap(layout=layout, edges=None, sweep_pieces=None)})()
    _, _, low = sl.primitive_attributes(layout)
    low = np.asarray(low)
    assert low.any()
    on = ENV.collision_clutter(state_like, make_params(low_clutter_collides=True))
    off = ENV.collision_clutter(state_like, make_params(low_clutter_collides=False))
    mask = lambda c: np.concatenate([np.asarray(c.segment_mask), np.asarray(c.box_mask), np.asarray(c.circle_mask)])  # noqa: E731
    full = mask(layout.clutter)
    np.testing.assert_array_equal(mask(on), full)
    np.testing.assert_array_equal(mask(off), full & ~low)


def test_fov_hides_workers_behind_the_robot_but_not_the_world(fns, layout):
    params = make_params()
    _, s = start(fns, layout, site.SUMMON, params)
    lay = jax.tree.map(np.asarray, layout)
    away = _unit(lay.bench_access - lay.bench_center)
    side = np.array([-away[1], away[0]], np.float32)  # heading parallel to the bench's face
    p = lay.bench_access + 0.5 * away
    robot = s.robot.replace(
        position=jnp.asarray(p),
        heading=jnp.float32(np.arctan2(side[1], side[0])),
        speed=jnp.float32(0.0),
        velocity=jnp.zeros(2),
    )
    workers = _far_positions(layout, 3)
    workers[0] = p - 2.0 * side  # straight behind
    workers[1] = p + 2.0 * side  # straight ahead
    s = _park_workers(s.replace(robot=robot), workers)
    obs, s2, *_ = fns["step"](jax.random.key(0), s, jnp.array([0.0, 0.0]), params)
    assert not bool(obs.workers.mask[0]) and not bool(obs.humans.mask[0])
    np.testing.assert_array_equal(np.asarray(obs.workers.position[0]), 0.0)
    assert bool(obs.workers.mask[1])
    np.testing.assert_allclose(obs.workers.position[1], s2.workers.position[1], atol=1e-5)
    # the world keeps every worker
    assert bool(np.all(np.asarray(s2.workers.mask)))
    np.testing.assert_allclose(s2.workers.position[0], workers[0], atol=1e-3)


def test_clutter_entities_in_observation_and_masked_when_absent(fns, layout):
    obs, s = start(fns, layout, site.SUMMON)  # at the bench access point: the bench is 0.4 m away
    k = ENV.num_clutter_entities
    entities = jax.tree.map(np.asarray, obs.entities)
    assert entities.mask.any()
    np.testing.assert_array_equal(np.asarray(obs.humans.mask[ENV.max_workers :]), entities.mask)
    np.testing.assert_allclose(np.asarray(obs.humans.position[ENV.max_workers :]), entities.position)
    # nearest entity: its gap to the robot centre is the robot centre's clearance to clutter
    gap = np.linalg.norm(entities.position[0] - np.asarray(obs.robot.position)) - entities.radius[0]
    assert gap == pytest.approx(float(geometry.signed_distance(layout.clutter, obs.robot.position)), abs=1e-4)
    assert np.all(entities.velocity == 0)
    # no clutter within range: every entity row masked (and zero)
    obs, _ = start(fns, layout, site.SUMMON, make_params(clutter_range=0.0))
    none = jax.tree.map(np.asarray, obs.entities)
    assert none.mask.shape == (k,) and not none.mask.any()
    assert np.all(none.position == 0) and np.all(none.radius == 0)


def test_timeout_truncates(fns, layout):
    params = make_params(time_limit=30.0)
    _, s = start(fns, layout, site.SEND, params)
    s = s.replace(time=jnp.float32(29.0))
    _, _, reward, terminated, truncated, info = fns["step"](jax.random.key(0), s, jnp.array([0.0, 0.0]), params)
    assert int(info["outcome"]) == site.TIMEOUT
    assert bool(truncated) and not bool(terminated) and float(reward) == 0.0


def test_accompany_logic_hand_built():
    params = make_params(accompany_success_fraction=0.5)
    update = jax.jit(site.accompany_update)

    def run(gaps, walking, in_path=None):
        walk, band, out = 0.0, 0.0, []
        in_path = [False] * len(gaps) if in_path is None else in_path
        for g, w, p in zip(gaps, walking, in_path):
            r = update(jnp.float32(g), jnp.bool_(p), jnp.bool_(w), jnp.float32(walk), jnp.float32(band), params)
            walk, band = float(r["walk_time"]), float(r["band_time"])
            out.append(r)
        return out

    # standing, then 4 walking steps (3 in band), then the target stops: success on the first stopped step
    out = run([1.0, 1.0, 1.2, 1.6, 1.0, 1.1, 1.1], [False, True, True, True, True, False, False])
    assert [bool(r["success"]) for r in out] == [False] * 5 + [True, True]
    assert not any(bool(r["failure"]) for r in out)
    assert float(out[4]["walk_time"]) == pytest.approx(1.0) and float(out[4]["band_time"]) == pytest.approx(0.75)
    assert float(out[3]["reward"]) < 0 < float(out[2]["reward"])
    # mostly out of band while walking: failure when the walk ends
    out = run([1.0, 2.0, 2.5, 3.0, 3.0], [False, True, True, True, False])
    assert bool(out[-1]["failure"]) and not bool(out[-1]["success"])
    assert not any(bool(r["failure"]) for r in out[:-1])
    # lost: beyond accompany_lost_gap at once
    out = run([1.0, 4.5], [True, True])
    assert bool(out[1]["failure"]) and not bool(out[0]["failure"])
    # in the target's path does not count as in band
    out = run([1.0, 1.0], [True, True], in_path=[True, False])
    assert not bool(out[0]["in_band"]) and bool(out[1]["in_band"])
    assert site._in_path(jnp.array([1.5, 0.0]), jnp.zeros(2), jnp.array([1.0, 0.0]), 0.9, 2.0)
    assert not site._in_path(jnp.array([-1.5, 0.0]), jnp.zeros(2), jnp.array([1.0, 0.0]), 0.9, 2.0)


def test_accompany_standing_robot_fails(fns, layout):
    """The target walks off after its start delay; a robot that stands still loses it."""
    params = make_params()
    _, s = start(fns, layout, site.ACCOMPANY, params)
    codes = []
    for t in range(40):
        _, s, _, terminated, _, info = fns["step"](jax.random.key(t), s, jnp.array([0.0, 0.0]), params)
        codes.append(int(info["outcome"]))
        if bool(terminated):
            break
    assert codes[-1] == site.ACCOMPANY_FAILED, codes
    assert site.REACH_GOAL not in codes


@pytest.mark.slow
def test_accompany_goal_moves_with_the_walking_target(fns, layout):
    """``goal_is_moving`` / ``goal_velocity``: off (zero) while the target stands and for a fixed goal; on (the
    tracked target's velocity) once it walks, and the follow goal comes from the tracked target."""
    params = make_params()
    _, s = start(fns, layout, site.SEND, params)
    assert not bool(ENV.goal_is_moving(s)) and np.all(np.asarray(ENV.goal_velocity(s)) == 0)
    _, s = start(fns, layout, site.ACCOMPANY, params)
    assert not bool(ENV.goal_is_moving(s)) and np.all(np.asarray(ENV.goal_velocity(s)) == 0)
    moving = []
    for t in range(40):
        previous = s
        _, s, _, terminated, _, _ = fns["step"](jax.random.key(t), s, jnp.array([0.0, 0.0]), params)
        moving.append(bool(ENV.goal_is_moving(s)))
        if moving[-1] and bool(ENV.goal_is_moving(previous)):
            break
    assert moving[-1], moving
    # the goal moves with the *tracked* target (what the rover senses), not its true state
    tracked = s.seen_workers.velocity[s.target]
    assert bool(s.seen_workers.mask[s.target]) and float(jnp.linalg.norm(tracked)) > site.FOLLOW_MOVING_SPEED
    np.testing.assert_allclose(np.asarray(ENV.goal_velocity(s)), np.asarray(tracked))
    follow = following.follow_goal(
        s.est_robot.position,
        s.est_robot.radius,
        s.seen_workers.position[s.target],
        tracked,
        s.seen_workers.radius[s.target],
        ENV.follow_params(params),
    )
    np.testing.assert_allclose(np.asarray(s.robot.goal), np.asarray(follow), atol=1e-4)
    # the planners see the follow goal accompany_goal_lead s ahead (or the trail point in reach); goal_ahead
    # predicts from there
    lead = float(params.accompany_goal_lead)
    assert lead > 0
    led = s.est_robot.goal + lead * tracked
    expected = following.trail_goal(
        s.est_robot.position, s.est_robot.radius, led, s.trail, s.trail_mask, ENV.clutter(s, params), 0.1
    )
    np.testing.assert_allclose(np.asarray(ENV.planner_goal(s)), np.asarray(expected), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(ENV.goal_ahead(s, 2.0)), np.asarray(ENV.planner_goal(s) + (2.0 - lead) * tracked), atol=1e-5
    )
    np.testing.assert_allclose(np.asarray(ENV.observe(s).robot.goal), np.asarray(ENV.planner_goal(s)))
    # the privileged lookahead's next state carries the (led) follow goal one step on, where it will be
    _, _, robot_next, _ = jax.jit(ENV.lookahead)(s, jnp.array([0.0, 0.0]), params)
    np.testing.assert_allclose(
        np.asarray(robot_next.goal), np.asarray(ENV.planner_goal(s) + params.time_step * tracked), atol=1e-5
    )
    # without a lead the planners see the follow point itself; a fixed goal never has one
    _, s0 = start(fns, layout, site.ACCOMPANY, make_params(accompany_goal_lead=0.0))
    assert float(s0.goal_lead) == 0.0
    _, send = start(fns, layout, site.SEND, params)
    assert float(send.goal_lead) == 0.0
    np.testing.assert_allclose(np.asarray(ENV.goal_ahead(send, 2.0)), np.asarray(ENV.planner_goal(send)))


def test_dwa_rollout_never_penetrates_clutter(fns, layout):
    params = make_params()
    planner = Planner(kinematics="unicycle", candidates="lattice")
    decide = jax.jit(lambda robot, humans, clutter, p: planner.dwa_decide(PlannerParams(), p, robot, humans, clutter))
    obs, s = start(fns, layout, site.SEND, params)
    clearances = []
    start_distance = float(jnp.linalg.norm(s.robot.position - s.robot.goal))
    for t in range(40):
        decision = decide(obs.robot, obs.workers, ENV.clutter(s, params), params)
        obs, s, _, terminated, _, info = fns["step"](jax.random.key(t), s, decision.action, params)
        clearances.append(float(info["clutter_clearance"]))
        assert int(info["outcome"]) != site.CLUTTER_COLLISION
        if bool(terminated):
            break
    assert min(clearances) > 0.0
    assert float(jnp.linalg.norm(s.robot.position - s.robot.goal)) < start_distance - 2.0  # it made progress


# ------------------------------------------------------------------ global plan (local goal)


def test_navigation_field_is_zero_at_the_goal_and_reaches_the_start(fns, layout):
    obs, state = start(fns, layout, site.SEND)
    res = CONFIG.nav_resolution
    goal_cell = (int(state.robot.goal[1] / res), int(state.robot.goal[0] / res))
    field = state.site_map.layout.nav_fields[0]
    assert float(field[goal_cell]) == 0.0
    # the robot starts at a zone access point: the field there is finite and at least the straight-line distance
    row, col = int(state.robot.position[1] / res), int(state.robot.position[0] / res)
    around = np.asarray(field[row - 1 : row + 2, col - 1 : col + 2])
    assert np.isfinite(around).any()
    assert np.nanmin(np.where(np.isfinite(around), around, np.nan)) >= (
        np.linalg.norm(np.asarray(state.robot.position - state.robot.goal)) - 2 * res
    )


def test_observation_shows_the_local_goal_success_is_judged_at_the_task_goal(fns, layout):
    obs, state = start(fns, layout, site.SEND)
    distance = float(np.linalg.norm(np.asarray(state.robot.position - state.robot.goal)))
    assert distance > 5.0
    local = np.asarray(obs.robot.goal)
    assert not np.allclose(local, state.robot.goal)
    # about local_goal_lookahead (3 m) along the path from the robot, and nearer the goal along the field
    assert 1.5 < np.linalg.norm(local - np.asarray(obs.robot.position)) < 3.8
    np.testing.assert_allclose(ENV.planner_goal(state), local)
    # lookahead 0: the task's goal itself
    obs0, state0 = start(fns, layout, site.SEND, make_params(local_goal_lookahead=0.0))
    np.testing.assert_allclose(obs0.robot.goal, state0.robot.goal)
    # accompany keeps the follow point
    obs_a, state_a = start(fns, layout, site.ACCOMPANY)
    np.testing.assert_allclose(obs_a.robot.goal, state_a.robot.goal)


def test_privileged_lookahead_robot_sees_the_local_goal(fns, layout):
    obs, state = start(fns, layout, site.SEND)
    _, _, robot_next, _ = jax.jit(ENV.lookahead)(state, jnp.array([0.5, 0.0]), make_params())
    np.testing.assert_allclose(robot_next.goal, obs.robot.goal)


def test_summon_follows_the_field_of_the_callers_zone(fns, layout):
    obs, state = start(fns, layout, site.SUMMON)
    field = np.asarray(state.site_map.layout.nav_fields[0])
    res = CONFIG.nav_resolution
    assert int(state.nav_goal) >= 1
    assert field[int(state.robot.goal[1] / res), int(state.robot.goal[0] / res)] == 0.0


@pytest.mark.parametrize(
    "override,match",
    [
        (dict(accompany_goal_lead=-0.5), "accompany_goal_lead must be >= 0"),
        (dict(accompany_follow_angle=2.0), r"accompany_follow_angle must be in \[0, pi/2\]"),
        (dict(accompany_min_gap=2.0), "accompany_min_gap <= accompany_max_gap"),
        (dict(danger_penalty=-1.0), "danger_penalty must be >= 0"),
        (dict(worker_fov_half_angle=4.0), r"worker_fov_half_angle must be in \[0, pi\]"),
        (dict(accompany_gap=1.0), r"unknown site parameter\(s\) \['accompany_gap'\]"),
    ],
)
def test_bad_site_parameters_are_named(override, match):
    with pytest.raises(ValueError, match=match):
        ENV.make_params(**override)


def test_approach_cost_hand_built():
    """The graded dangerous-movement cost: approach speed above its limit, at close range only."""
    params = make_params()
    robot, velocity = jnp.zeros(2), jnp.array([1.0, 0.0])
    worker = jnp.array([[1.5, 0.0]])
    gap, mask = jnp.array([0.6]), jnp.array([True])

    def cost(worker_velocity=(0.0, 0.0), facing=(-1.0, 0.0), gap=gap, mask=mask, robot_velocity=velocity):
        return float(
            site.approach_cost(
                robot,
                jnp.asarray(robot_velocity),
                worker,
                jnp.asarray([worker_velocity]),
                jnp.asarray([facing]),
                gap,
                mask,
                params,
            )
        )

    assert cost() == pytest.approx(0.5)  # 1 m/s at a worker facing the robot: 0.5 over danger_approach_speed
    assert cost(facing=(1.0, 0.0)) == pytest.approx(0.8)  # from behind: 0.8 over surprise_approach_speed
    assert cost(facing=(0.0, 1.0)) == pytest.approx(0.5)  # exactly side-on (90 deg) still sees it
    assert cost(worker_velocity=(1.0, 0.0)) == 0.0  # following a worker walking away closes nothing
    assert cost(worker_velocity=(-0.5, 0.0)) == pytest.approx(0.5)  # own approach caps a worker walking in
    assert cost(gap=jnp.array([1.0])) == 0.0 and cost(mask=jnp.array([False])) == 0.0
    assert cost(robot_velocity=(-1.0, 0.0)) == 0.0 and cost(robot_velocity=(0.4, 0.0)) == 0.0
    slow = make_params(danger_approach_speed=0.3, surprise_approach_speed=0.1)
    assert float(
        site.approach_cost(robot, velocity, worker, jnp.zeros((1, 2)), jnp.array([[1.0, 0.0]]), gap, mask, slow)
    ) == pytest.approx(0.9)


def test_danger_penalty_charges_a_fast_approach_in_the_step_reward(fns, layout):
    _, s = start(fns, layout, site.SUMMON)
    s, direction = _near_bench(s, layout, toward_bench=False)
    workers = _far_positions(layout, 3)
    workers[1] = np.asarray(s.robot.position) + direction * (0.6 + 0.3 + 0.8)  # 0.8 m gap, 0.55 m after the step
    s = _park_workers(s, workers)
    rewards = {}
    for weight in (0.0, 2.0):
        _, s2, reward, terminated, _, info = fns["step"](
            jax.random.key(0), s, jnp.array([1.0, 0.0]), make_params(danger_penalty=weight)
        )
        assert not bool(terminated) and int(info["outcome"]) == site.NOTHING
        rewards[weight] = float(reward)
    assert rewards[0.0] == 0.0  # CrowdNav's reward: no discomfort beyond 0.2 m
    speed = float(s2.robot.speed)  # the executed speed, all of it toward the worker
    facing = np.asarray(site.worker_facing(s2.workers, layout))[1]
    limit = 0.5 if float(np.dot(facing, -direction)) >= 0 else 0.2
    assert rewards[2.0] == pytest.approx(-2.0 * 0.25 * (speed - limit), rel=1e-4)


def test_standing_workers_face_their_goal_else_the_wall(fns, layout):
    lay = jax.tree.map(np.asarray, layout)
    a, b = lay.formwork_start, lay.formwork_end
    mid = (a + b) / 2
    normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    _, s = start(fns, layout, site.SEND)
    here = np.stack([mid + 2.0 * normal, mid + 2.0 * normal, mid - 2.0 * normal]).astype(np.float32)
    goals = here.copy()
    goals[1] = here[1] + np.array([3.0, 0.0], np.float32)
    workers = s.workers.replace(
        position=jnp.asarray(here), goal=jnp.asarray(goals), velocity=jnp.zeros((3, 2)), mask=jnp.ones(3, bool)
    )
    facing = np.asarray(site.worker_facing(workers, layout))
    np.testing.assert_allclose(facing[0], -normal, atol=1e-5)  # standing at its goal: faces the wall
    np.testing.assert_allclose(facing[1], [1.0, 0.0], atol=1e-5)  # its goal 3 m east
    np.testing.assert_allclose(facing[2], normal, atol=1e-5)
    walking = workers.replace(velocity=jnp.asarray([[0.0, 0.7], [0.0, 0.0], [0.0, 0.0]], jnp.float32))
    np.testing.assert_allclose(np.asarray(site.worker_facing(walking, layout))[0], [0.0, 1.0], atol=1e-5)
