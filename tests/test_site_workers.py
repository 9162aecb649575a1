"""Tests for envs.site_workers: carpentry worker behaviours over ORCA / social force.

One jitted rollout (init + 240 steps of 0.25 s, 4 padded workers, fixed clutter) serves every
test: behaviours, durations, zones and the robot position are traced arguments.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import site_workers as sw
from jaxnav import geometry, orca

DT = np.float32(0.25)
STEPS = 240
MAXW = 4
ROBOT_RADIUS = np.float32(0.6)
FAR_ROBOT = np.array([-50.0, -50.0], np.float32)
PENETRATION_TOL = {"orca": 0.01, "social_force": 0.05}  # m: body (base radius) into clutter

# clutter: a wall along the zones plus boxes among them (boxes and segments only: circles have no
# exact ORCA polygon); the same primitives as Clutter (for distances) and ORCA edges (for workers)
WALL = np.array([[-2.0, 1.2, 11.0, 1.2]], np.float32)
BOXES = np.array(
    [
        [1.5, -0.9, 0.5, 0.4, 0.0],
        [4.5, -0.7, 0.4, 0.6, 0.5],
        [7.5, -1.1, 0.7, 0.3, -0.3],
        [3.0, -2.6, 0.5, 0.5, 0.0],
        [6.0, 0.0, 0.2, 0.2, 0.8],
    ],
    np.float32,
)
CLUTTER = geometry.make_clutter(segments=WALL, boxes=BOXES)
EDGES = orca.make_obstacle_edges(
    [WALL[0].reshape(2, 2)] + list(np.asarray(geometry.box_polygons(CLUTTER))), max_edges=24
)
SITE_ZONES = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, -0.8], [9.0, 0.0]], np.float32)
OPEN_ZONES = np.array([[40.0, 40.0], [44.0, 40.0], [48.0, 40.0], [52.0, 40.0]], np.float32)  # far from clutter
ALL_ZONES = np.ones(4, bool)


def params_for(behavior=None, **overrides):
    weights = np.ones(5, np.float32)
    if behavior is not None:
        weights = np.zeros(5, np.float32)
        weights[sw.BEHAVIORS.index(behavior)] = 1.0
    base = dict(num_workers=1, behavior_weights=weights, attention_prob=0.0)
    base.update(overrides)
    return sw.make_worker_params(MAXW, **base)


@jax.jit
def rollout(key, zones, zone_mask, params, robot_position):
    k_init, k_run = jax.random.split(key)
    w0 = sw.init_workers(
        k_init,
        zones,
        zone_mask,
        None,
        params,
        MAXW,
        EDGES,
        keep_out_position=robot_position,
        keep_out_radius=ROBOT_RADIUS,
    )

    def body(w, k):
        w = sw.step_workers(k, w, robot_position, ROBOT_RADIUS, EDGES, params, DT)
        return w, w

    _, traj = jax.lax.scan(body, w0, jax.random.split(k_run, STEPS))
    return w0, traj


def run(params, seed=0, zones=OPEN_ZONES, robot=FAR_ROBOT, zone_mask=ALL_ZONES):
    w0, traj = rollout(jax.random.PRNGKey(seed), zones, zone_mask, params, robot)
    return jax.tree.map(np.asarray, w0), jax.tree.map(np.asarray, traj)


def runs_of(flags):
    """Lengths of the maximal runs of True, as (start, length) pairs."""
    out, start = [], None
    for i, f in enumerate(list(flags) + [False]):
        if f and start is None:
            start = i
        if not f and start is not None:
            out.append((start, i - start))
            start = None
    return out


@pytest.fixture(scope="module")
def site_rollouts():
    """Four active workers, mixed behaviours, among clutter: three seeds per crowd model."""
    out = {}
    for model in ("orca", "social_force"):
        p = sw.make_worker_params(
            MAXW,
            num_workers=4,
            attention_prob=0.5,
            stop_duration_min=1.0,
            stop_duration_max=3.0,
            zone_dwell_min=1.0,
            zone_dwell_max=3.0,
            crowd_model=model,
        )
        out[model] = [run(p, seed, zones=SITE_ZONES) for seed in range(3)]
    return out


@pytest.mark.parametrize("model", ["orca", "social_force"])
def test_workers_never_penetrate_clutter(site_rollouts, model):
    clearance = jax.jit(jax.vmap(lambda p: geometry.signed_distance(CLUTTER, p)))
    moved = 0.0
    for w0, traj in site_rollouts[model]:
        pos = traj.position.reshape(-1, 2)
        assert np.all(np.isfinite(pos))
        gap = np.asarray(clearance(pos)) - 0.3
        assert gap.min() >= -PENETRATION_TOL[model], f"{model}: body {-gap.min():.3f} m into clutter"
        moved += np.abs(np.diff(traj.position, axis=0)).sum()
        # all three masks agree: four active workers
        assert traj.mask.all()
    assert moved > 50.0  # they did walk around among the clutter


def test_stop_and_go_stationary_phases_have_the_configured_duration():
    p = params_for("stop_and_go", stop_duration_min=2.0, stop_duration_max=2.0, stop_spread=2.0)
    _, traj = run(p, seed=1)
    speed = np.linalg.norm(traj.velocity[:, 0], axis=-1)
    stationary = runs_of(speed < 1e-6)
    # drop the desynchronised first dwell and a run cut by the end of the rollout
    complete = [n for s, n in stationary if s > 0 and s + n < STEPS]
    assert len(complete) >= 8
    assert all(n == 8 for n in complete), complete  # 2.0 s / 0.25 s
    dwelling = traj.phase[:, 0] == sw.DWELL
    assert np.all(speed[dwelling] == 0.0)
    # and a sampled range stays inside the range
    p = params_for("stop_and_go", stop_duration_min=1.0, stop_duration_max=3.0)
    _, traj = run(p, seed=2)
    lengths = [n for s, n in runs_of(traj.phase[:, 0] == sw.DWELL) if s > 0 and s + n < STEPS]
    assert lengths and min(lengths) >= 4 and max(lengths) <= 12
    assert len(set(lengths)) > 1  # durations are drawn, not fixed


def test_pacing_stays_within_its_band_and_reaches_both_ends():
    p = params_for("pacing", pacing_half_width=1.2, pacing_pause_min=0.0, pacing_pause_max=0.5)
    w0, traj = run(p, seed=3)
    rel = traj.position[:, 0] - w0.anchor[0]
    u = w0.band_dir[0]
    along = rel @ u
    across = rel @ np.array([-u[1], u[0]])
    assert np.abs(along).max() <= 1.2 + 1e-4
    assert np.abs(across).max() <= 1e-4
    ends = [np.sum(np.abs(along - e) < 0.05) for e in (1.2, -1.2)]
    assert min(ends) >= 3  # stood at each end more than once
    assert np.linalg.norm(traj.velocity[:, 0], axis=-1).max() <= 0.5 + 1e-5


def test_tool_retrieval_goes_back_and_forth_at_close_range():
    p = params_for("tool_retrieval", close_range_min=1.0, close_range_max=3.0)
    w0, traj = run(p, seed=4)
    anchor, tool = w0.anchor[0], w0.tool_point[0]
    span = np.linalg.norm(tool - anchor)
    assert 1.0 - 1e-5 <= span <= 3.0 + 1e-5
    at_tool = np.linalg.norm(traj.position[:, 0] - tool, axis=-1) < 0.05
    at_work = np.linalg.norm(traj.position[:, 0] - anchor, axis=-1) < 0.05
    visits_tool, visits_work = len(runs_of(at_tool)), len(runs_of(at_work))
    assert visits_tool >= 3 and visits_work >= 3
    assert abs(visits_tool - visits_work) <= 1  # alternating
    # close range: never further from the work point than the tool point is
    assert np.linalg.norm(traj.position[:, 0] - anchor, axis=-1).max() <= span + 1e-4


def test_lifting_radius_swells_then_recovers():
    p = params_for(
        "lifting", lift_radius=0.8, lift_duration=3.0, lift_ramp=0.5, stop_duration_min=1.0, stop_duration_max=2.0
    )
    _, traj = run(p, seed=5)
    radius, phase = traj.radius[:, 0], traj.phase[:, 0]
    lifting = phase == sw.LIFT
    lifts = runs_of(lifting)
    assert len(lifts) >= 3
    assert all(n == 12 for s, n in lifts if s + n < STEPS)  # 3.0 s / 0.25 s
    assert np.isclose(radius.max(), 0.8)
    assert np.all(radius[~lifting] == np.float32(0.3))  # recovered outside the lift
    start, n = lifts[0]
    profile = radius[start : start + n]
    assert profile[0] > 0.3 and profile[-1] > 0.3 and np.isclose(profile[n // 2], 0.8)
    assert np.all(np.diff(profile[: n // 2]) >= 0) and np.all(np.diff(profile[n // 2 :]) <= 0)
    assert radius[start + n] == np.float32(0.3)


def test_zone_walk_moves_along_the_zone_sequence():
    p = params_for("zone_walk", zone_dwell_min=1.0, zone_dwell_max=2.0, zone_spread=0.0)
    w0, traj = run(p, seed=6)
    zone = traj.zone_index[:, 0]
    steps = np.diff(zone)
    assert set(np.unique(steps)) <= {-1, 0, 1}  # only to the neighbouring zone
    assert len(np.unique(zone)) >= 3
    # it stands at zone points (zone_spread 0) between walks
    dwell = traj.phase[:, 0] == sw.DWELL
    dist = np.min(np.linalg.norm(traj.position[dwell, 0][:, None, :] - OPEN_ZONES[None], axis=-1), axis=-1)
    assert np.mean(dist < 0.05) > 0.9


def test_only_attending_workers_avoid_the_robot():
    # a migrating worker between two zones with the robot standing in the middle of its path
    zones, robot = OPEN_ZONES[:2], np.array([42.0, 40.0], np.float32)
    zones = np.concatenate([zones, np.zeros((2, 2), np.float32)])
    mask = np.array([True, True, False, False])
    gaps = {}
    for prob in (0.0, 1.0):
        p = params_for("zone_walk", zone_dwell_min=0.5, zone_dwell_max=1.0, zone_spread=0.0, attention_prob=prob)
        w0, traj = run(p, seed=7, zones=zones, robot=robot, zone_mask=mask)
        assert bool(w0.attends_robot[0]) == bool(prob)
        assert len(np.unique(traj.zone_index[:, 0])) == 2
        gaps[prob] = np.linalg.norm(traj.position[:, 0] - robot, axis=-1).min() - 0.3 - ROBOT_RADIUS
    assert gaps[0.0] < -0.5  # walked straight through the robot's disc: it ignores the robot
    assert gaps[1.0] > -0.05  # steered around it


def test_behaviour_mixing_and_attention_follow_the_weights():
    tools = OPEN_ZONES + np.array([1.5, 0.0], np.float32)  # given per-zone tool points (rollouts draw them)
    init = jax.jit(
        jax.vmap(lambda k, p: sw.init_workers(k, OPEN_ZONES, ALL_ZONES, tools, p, MAXW, EDGES), in_axes=(0, None))
    )
    p = sw.make_worker_params(MAXW, num_workers=3, behavior_weights=[3.0, 0.0, 0.0, 0.0, 1.0], attention_prob=0.2)
    w = jax.tree.map(np.asarray, init(jax.random.split(jax.random.PRNGKey(8), 500), p))
    active = w.mask
    assert active[:, :3].all() and not active[:, 3].any()
    behaviors = w.behavior[active]
    assert set(np.unique(behaviors)) == {sw.STOP_AND_GO, sw.ZONE_WALK}
    assert abs(np.mean(behaviors == sw.STOP_AND_GO) - 0.75) < 0.05  # 1500 draws: 3 sigma ~ 0.034
    assert abs(np.mean(w.attends_robot[active]) - 0.2) < 0.04
    assert not w.attends_robot[~active].any()
    np.testing.assert_array_equal(w.tool_point[active], tools[w.zone_index[active]])
    # padded rows hold zeros; start positions do not overlap
    assert np.all(w.position[:, 3] == 0) and np.all(w.anchor[:, 3] == 0) and np.all(w.behavior[:, 3] == 0)
    gaps = np.linalg.norm(w.position[:, :3, None] - w.position[:, None, :3], axis=-1) + 10 * np.eye(3)
    assert gaps.min() >= 0.6


def test_padded_workers_stay_zero_and_agent_set_view():
    p = params_for(None, num_workers=2)
    _, traj = run(p, seed=9)
    assert traj.mask[:, :2].all() and not traj.mask[:, 2:].any()
    for name in ("position", "velocity", "phase_time"):
        assert np.all(getattr(traj, name)[:, 2:] == 0), name
    last = jax.tree.map(lambda x: x[-1], traj)
    agents = sw.workers_as_agent_set(jax.tree.map(jnp.asarray, last))
    np.testing.assert_array_equal(np.asarray(agents.mask), [True, True, False, False])
    np.testing.assert_allclose(np.asarray(agents.position)[:2], last.position[:2])
    np.testing.assert_allclose(np.asarray(agents.radius)[:2], last.radius[:2])
    assert np.all(np.asarray(agents.position)[2:] == 0) and np.all(np.asarray(agents.radius) > 0)


def test_invalid_parameters_are_rejected():
    with pytest.raises(ValueError, match="behavior_weights"):
        sw.make_worker_params(behavior_weights=[0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="stop_duration_min"):
        sw.make_worker_params(stop_duration_min=5.0, stop_duration_max=1.0)
    with pytest.raises(ValueError, match="num_workers"):
        sw.make_worker_params(MAXW, num_workers=5)
    with pytest.raises(ValueError, match="crowd_model"):
        sw.make_worker_params(crowd_model="rvo3")
    with pytest.raises(ValueError, match="lift_radius"):
        sw.make_worker_params(lift_radius=0.1)
