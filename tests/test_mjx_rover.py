"""Tests for envs.mjx_rover: the MJCF, payload / friction params, one MJX step, the wheel controller, mocap workers.

One tiny rover config (1 segment, 1 box, 1 circle, 1 worker slot) and one module-scoped jitted rollout
``(model, params, commands, worker path) -> telemetry``: the model, params and paths are traced, so
every test below reuses the same compiled program (~15-40 s to compile on a 2-core CPU).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

from envs import mjx_rover as mr  # noqa: E402
from jaxnav import geometry  # noqa: E402

CONFIG = mr.RoverConfig(max_segments=1, max_boxes=1, max_circles=1, max_workers=1)
HOLD = 16  # control steps (4 s) per commanded twist
SETTLED = 8  # the last 2 s are judged
V_TOL, OMEGA_TOL = 0.05, 0.1  # m/s, rad/s: mean measured twist vs command after settling


@pytest.fixture(scope="module")
def rover():
    return mr.MjxRover(CONFIG)


@pytest.fixture(scope="module")
def rollout(rover):
    mask = jnp.array([True])

    @jax.jit
    def run(model, params, commands, worker_path):
        state = rover.reset(model, jnp.zeros(2), 0.0, worker_path[0], mask)

        def body(s, i):
            s, tel = rover.control_step(
                model, s, commands[i], params, worker_path[i], worker_path[i + 1], mask, jnp.array([0.3])
            )
            position, heading, _, _ = rover.pose(s)
            return s, (tel, s.data.mocap_pos[rover.worker_mocap[0], :2], position, heading)

        return jax.lax.scan(body, state, jnp.arange(commands.shape[0]))[1]

    return run


def _commands(v, omega):
    """Ramp to ``(v, omega)`` inside the Husky window (0.25 per step), then hold."""
    ramp = int(np.ceil(max(abs(v), abs(omega)) / 0.25))
    steps = [(v * min(1, (k + 1) / ramp), omega * min(1, (k + 1) / ramp)) for k in range(ramp)]
    return jnp.asarray(steps + [(v, omega)] * HOLD, jnp.float32)


def _far_workers(n):
    return jnp.full((n + 1, 1, 2), 30.0)


def test_mjcf_compiles_with_expected_bodies_and_actuators(rover):
    m = rover.mj_model
    names = lambda kind, count: {mujoco.mj_id2name(m, kind, i) for i in range(count)}  # noqa: E731
    bodies = names(mujoco.mjtObj.mjOBJ_BODY, m.nbody)
    assert {"chassis", "payload", "worker_0"} | {f"{w}_wheel" for w in mr.WHEEL_NAMES} <= bodies
    assert names(mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu) == {f"{w}_motor" for w in mr.WHEEL_NAMES}
    # velocity actuators: force = kv * (ctrl - qvel)
    assert np.allclose(m.actuator_gainprm[:, 0], mr.WHEEL_KV) and np.allclose(m.actuator_biasprm[:, 2], -mr.WHEEL_KV)
    assert m.nmocap == 1 and m.njnt == 5  # free joint + 4 wheel hinges
    types = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i): int(m.geom_type[i]) for i in range(m.ngeom)}
    assert mujoco.mjtGeom.mjGEOM_CYLINDER not in types.values()  # MJX: no cylinder-box collisions
    assert types["chassis"] == mujoco.mjtGeom.mjGEOM_BOX
    assert np.isclose(
        m.body_subtreemass[rover.chassis_body], mr.CHASSIS_MASS + 4 * mr.WHEEL_MASS + mr.REFERENCE_PAYLOAD
    )


def test_payload_and_friction_params(rover):
    light = rover.model(mr.make_rover_params(payload_mass=0.0, floor_friction=0.5))
    heavy = rover.model(mr.make_rover_params(payload_mass=35.0, floor_friction=1.1))
    assert float(jnp.sum(heavy.body_mass) - jnp.sum(light.body_mass)) == pytest.approx(35.0)
    assert float(heavy.body_subtreemass[rover.chassis_body]) == pytest.approx(
        mr.CHASSIS_MASS + 4 * mr.WHEEL_MASS + 35.0
    )
    assert float(heavy.geom_friction[rover.floor_geom, 0]) == pytest.approx(1.1)
    assert np.allclose(np.asarray(heavy.geom_friction[rover.wheel_geoms, 0]), 1.1)


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(payload_mass=36.0), "payload_mass"),
        (dict(payload_mass=-1.0), "payload_mass"),
        (dict(floor_friction=0.0), "floor_friction"),
        (dict(track_factor=0.0), "track_factor"),
        (dict(payload=3.0), "unknown rover parameter"),
    ],
)
def test_bad_params_raise_naming_the_problem(bad, match):
    with pytest.raises(ValueError, match=match):
        mr.make_rover_params(**bad)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="whole number"):
        mr.RoverConfig(timestep=0.004, control_dt=0.25 + 0.001)


@pytest.mark.slow
def test_one_mjx_step_on_cpu(rover):
    from mujoco import mjx

    model = rover.model(mr.make_rover_params())
    data = mjx.make_data(model, impl="jax")
    data = data.replace(qpos=data.qpos.at[2].set(mr.CHASSIS_Z))
    nxt = jax.jit(mjx.step)(model, data)
    assert np.all(np.isfinite(np.asarray(nxt.qpos)))
    assert float(nxt.time) == pytest.approx(CONFIG.timestep)
    assert abs(float(nxt.qpos[2]) - mr.CHASSIS_Z) < 5e-3  # resting on the wheels, not falling through


@pytest.mark.parametrize("payload, friction", [(0.0, 0.8), (35.0, 0.5)])
@pytest.mark.parametrize("v, omega", [(0.5, 0.0), (0.5, 0.4), (0.0, 0.5)])
@pytest.mark.slow
def test_wheel_controller_tracks_the_command_on_flat_floor(rover, rollout, payload, friction, v, omega):
    params = mr.make_rover_params(payload_mass=payload, floor_friction=friction)
    commands = _commands(v, omega)
    tel, _, _, _ = rollout(rover.model(params), params, commands, _far_workers(commands.shape[0]))
    achieved = np.asarray(tel.achieved)[-SETTLED:].mean(0)
    assert abs(achieved[0] - v) < V_TOL, achieved
    assert abs(achieved[1] - omega) < OMEGA_TOL, achieved
    assert np.all(np.isinf(np.asarray(tel.worker_gap)) | (np.asarray(tel.worker_gap) > 0))


@pytest.mark.slow
def test_feed_forward_alone_under_turns_skid_steer(rover, rollout):
    """Without the PI loop a skid-steer rover yaws less than commanded (lateral slip): what the loop fixes."""
    params = mr.make_rover_params(kp_v=0.0, ki_v=0.0, kp_omega=0.0, ki_omega=0.0, track_factor=1.0)
    commands = _commands(0.0, 0.5)
    tel, _, _, _ = rollout(rover.model(params), params, commands, _far_workers(commands.shape[0]))
    assert np.asarray(tel.achieved)[-SETTLED:, 1].mean() < 0.5 * 0.8


@pytest.mark.slow
def test_workers_follow_the_replay(rover, rollout):
    params = mr.make_rover_params()
    commands = jnp.zeros((6, 2))
    path = jnp.stack([jnp.array([[5.0 + 0.3 * t, -2.0 + 0.1 * t]]) for t in range(7)])
    _, mocap, _, _ = rollout(rover.model(params), params, commands, path)
    np.testing.assert_allclose(np.asarray(mocap), np.asarray(path[1:, 0]), atol=1e-6)


@pytest.mark.slow
def test_chassis_stops_at_a_box_ahead(rover, rollout):
    """A box placed as layout clutter is a solid static geom: the chassis touches it and does not pass."""
    clutter = geometry.make_clutter(
        segments=[(-5.0, -5.0, -5.0, -4.0)],
        boxes=[(2.0, 0.0, 0.3, 1.0, 0.0)],
        circles=[(-6.0, 6.0, 0.3)],
        max_segments=1,
        max_boxes=1,
        max_circles=1,
    )
    geoms = mr.clutter_geoms(clutter, jnp.array([3.0]), jnp.array([1.0]), jnp.array([3.0]))
    params = mr.make_rover_params()
    commands = _commands(0.5, 0.0)
    tel, _, position, _ = rollout(rover.model(params, geoms), params, commands, _far_workers(commands.shape[0]))
    assert float(np.min(np.asarray(tel.clutter_gap))) < 0.0
    front = np.asarray(position)[:, 0] + mr.CHASSIS_HALF[0]
    assert front.max() < 2.0 - 0.3 + 0.05  # the box face is at x = 1.7


def test_clutter_geoms_place_and_bury_slots():
    clutter = geometry.make_clutter(
        boxes=[(1.0, 2.0, 0.5, 0.25, 0.3)], circles=[(3.0, 4.0, 0.2)], max_segments=1, max_boxes=2, max_circles=1
    )
    g = mr.clutter_geoms(clutter, jnp.array([3.0]), jnp.array([1.2, 1.0]), jnp.array([0.1]))
    pos, size = np.asarray(g.pos), np.asarray(g.size)
    assert pos[0, 2] == mr.BURIED_Z and pos[2, 2] == mr.BURIED_Z  # empty segment slot, second box slot
    np.testing.assert_allclose(pos[1], [1.0, 2.0, 0.6], atol=1e-6)
    np.testing.assert_allclose(size[1], [0.5, 0.25, 0.6], atol=1e-6)
    assert pos[3, 2] + size[3, 1] + size[3, 0] == pytest.approx(0.1)  # the circle's cap top at its height


# ---------------------------------------------------------------------------------------------
# eval.mjx_eval on a tiny site: the posed step is SiteEnv.step, and the closed loop runs end to end.


@pytest.fixture(scope="module")
def tiny_site():
    from envs import site
    from envs import site_layout as sl

    config = sl.SiteLayoutConfig(
        grid_resolution=0.25,
        max_area=(20.0, 15.0),
        random_wall_side=False,
        max_zones=3,
        tall_slots=(1, 1, 1, 1, 1),
        low_slots=(1, 1, 1, 1, 1),
    )
    env = site.SiteEnv(max_workers=2, layout_config=config, num_clutter_entities=4, sensing_on=False)
    params = env.make_params(
        layout=dict(
            area_size=[20.0, 15.0],
            num_zones=3,
            zone_spacing=4.0,
            bench_distance_min=8.0,
            bench_distance_max=10.0,
            num_tall=4,
            num_low=4,
        ),
        workers=dict(num_workers=2),
        time_limit=20.0,
    )
    return env, env.with_layout_pool(params, jax.random.PRNGKey(0), 2)


@pytest.mark.slow
def test_posed_step_equals_site_step(tiny_site):
    from envs import site
    from eval import mjx_eval

    env, params = tiny_site
    layout = jax.tree.map(lambda x: x[0], params.layout_pool.layout)
    _, state = env.reset_with_layout(jax.random.PRNGKey(2), layout, params, site.SEND)
    action = jnp.array([0.25, 0.2])

    @jax.jit
    def both(state):
        ref = env.step(jax.random.PRNGKey(0), state, action, params)
        posed = mjx_eval.posed_step(
            env, state, env.robot_next(state.robot, action, params), env.worker_step(state, params), params
        )
        return ref, posed

    for _ in range(3):
        (obs, nxt, reward, term, trunc, info), (obs2, nxt2, reward2, term2, trunc2, code2, dmin2) = both(state)
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), nxt, nxt2)
        assert float(reward) == float(reward2) and int(info["outcome"]) == int(code2)
        assert bool(term) == bool(term2) and bool(trunc) == bool(trunc2)
        state = nxt


@pytest.mark.slow
def test_mjx_closed_loop_matches_the_kinematic_case(tiny_site):
    from envs import site
    from eval import mjx_eval
    from jaxnav.planner import Planner, PlannerParams

    env, params = tiny_site
    cases = mjx_eval.make_cases(params, jax.random.PRNGKey(3), 1, task=site.SEND)
    policy = mjx_eval.dwa_policy(
        Planner(kinematics="unicycle", candidates="lattice"),
        PlannerParams(clutter_margin=0.05, worker_horizon=1.0, worker_margin=0.1),
    )
    result = mjx_eval.compare(env, policy, params, cases, num_steps=12, payloads=(35.0,), frictions=(0.8,))
    kin, mjx_row = result["rows"]
    assert kin["backend"] == "kinematic" and mjx_row["backend"] == "mjx" and mjx_row["payload_mass"] == 35.0
    assert mjx_row["v_error"] < 0.05 and mjx_row["omega_error"] < 0.1  # the controller follows the planner
    assert mjx_row["divergence_max"] < 0.3  # 3 s in, the two robots are within 30 cm
    assert mjx_row["collision"] == kin["collision"] == 0.0
