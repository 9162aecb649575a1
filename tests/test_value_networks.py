"""Tests for jaxnav.features (CrowdNav rotate / occupancy maps) and jaxnav.value_networks.

CPU-cheap: every network is initialised once (module fixture) and its apply jitted once; the
references below are direct numpy translations of CrowdNav's code (torch is not a dependency).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import features as ft
from jaxnav import value_networks as vn
from jaxnav.types import ObservableAgents, make_agent_set, make_robot

NAMES = ("sarl", "lm_sarl", "cadrl", "lstm_rl")


# --------------------------------------------------------------------------------------------
# numpy references (CrowdNav code, translated line by line)
# --------------------------------------------------------------------------------------------


def rotate_np(state, kinematics="holonomic"):
    """CrowdNav ``CADRL.rotate`` on (B, 14) rows [px py vx vy r gx gy v_pref theta px1 py1 vx1 vy1 r1]."""
    s = np.asarray(state, np.float64)
    dx, dy = s[:, 5] - s[:, 0], s[:, 6] - s[:, 1]
    rot = np.arctan2(dy, dx)
    dg = np.linalg.norm(np.stack([dx, dy], 1), axis=1)
    vx = s[:, 2] * np.cos(rot) + s[:, 3] * np.sin(rot)
    vy = s[:, 3] * np.cos(rot) - s[:, 2] * np.sin(rot)
    theta = s[:, 8] - rot if kinematics == "unicycle" else np.zeros_like(rot)
    vx1 = s[:, 11] * np.cos(rot) + s[:, 12] * np.sin(rot)
    vy1 = s[:, 12] * np.cos(rot) - s[:, 11] * np.sin(rot)
    px1 = (s[:, 9] - s[:, 0]) * np.cos(rot) + (s[:, 10] - s[:, 1]) * np.sin(rot)
    py1 = (s[:, 10] - s[:, 1]) * np.cos(rot) - (s[:, 9] - s[:, 0]) * np.sin(rot)
    da = np.linalg.norm(np.stack([s[:, 0] - s[:, 9], s[:, 1] - s[:, 10]], 1), axis=1)
    cols = [dg, s[:, 7], theta, s[:, 4], vx, vy, px1, py1, vx1, vy1, s[:, 13], da, s[:, 4] + s[:, 13]]
    return np.stack(cols, 1)


def occupancy_np(humans, cell_num=4, cell_size=1.0, channels=3):
    """CrowdNav ``MultiHumanRL.build_occupancy_maps`` on a list of (px, py, vx, vy)."""
    maps = []
    for a, human in enumerate(humans):
        other = np.array([h for b, h in enumerate(humans) if b != a], np.float64)
        ox, oy = other[:, 0] - human[0], other[:, 1] - human[1]
        angle = np.arctan2(human[3], human[2])
        rotation = np.arctan2(oy, ox) - angle
        distance = np.linalg.norm([ox, oy], axis=0)
        ox, oy = np.cos(rotation) * distance, np.sin(rotation) * distance
        xi = np.floor(ox / cell_size + cell_num / 2)
        yi = np.floor(oy / cell_size + cell_num / 2)
        xi[xi < 0] = -np.inf
        xi[xi >= cell_num] = -np.inf
        yi[yi < 0] = -np.inf
        yi[yi >= cell_num] = -np.inf
        grid = cell_num * yi + xi
        if channels == 1:
            maps.append(np.isin(range(cell_num**2), grid).astype(float))
            continue
        vrot = np.arctan2(other[:, 3], other[:, 2]) - angle
        speed = np.linalg.norm(other[:, 2:4], axis=1)
        ovx, ovy = np.cos(vrot) * speed, np.sin(vrot) * speed
        dm = [[] for _ in range(cell_num**2 * channels)]
        for i, index in np.ndenumerate(grid):
            if index in range(cell_num**2):
                k = int(index)
                if channels == 2:
                    dm[2 * k].append(ovx[i])
                    dm[2 * k + 1].append(ovy[i])
                else:
                    dm[3 * k].append(1)
                    dm[3 * k + 1].append(ovx[i])
                    dm[3 * k + 2].append(ovy[i])
        maps.append(np.array([sum(c) / len(c) if c else 0 for c in dm], float))
    return np.stack(maps)


def mlp_np(p, x, last_relu=False):
    n = len(p)
    for i in range(n):
        x = x @ np.asarray(p[f"dense_{i}"]["kernel"], np.float64) + np.asarray(p[f"dense_{i}"]["bias"], np.float64)
        if i != n - 1 or last_relu:
            x = np.maximum(x, 0)
    return x


def sarl_np(params, state):
    """CrowdNav sarl.py forward for one unpadded (N, F) state (plain softmax)."""
    p = params["params"]
    e = mlp_np(p["mlp1"], state, last_relu=True)
    h = mlp_np(p["mlp2"], e)
    g = np.broadcast_to(e.mean(0, keepdims=True), e.shape)
    scores = mlp_np(p["attention"], np.concatenate([e, g], 1))[:, 0]
    w = np.exp(scores) / np.exp(scores).sum()
    joint = np.concatenate([state[0, :6], (w[:, None] * h).sum(0)])
    return mlp_np(p["mlp3"], joint)[0], w


def lstm_rl_np(params, state, order=None):
    """CrowdNav lstm_rl.py ValueNetwork1 for one (N, 13) state fed in ``order`` (default: decreasing da)."""
    p = params["params"]
    lstm = {k: np.asarray(v, np.float64) for k, v in p["lstm"].items()}
    hidden = lstm["weight_hh"].shape[1]
    sig = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    h = c = np.zeros(hidden)
    order = np.argsort(-state[:, 11], kind="stable") if order is None else order
    for x in state[order]:
        gates = lstm["weight_ih"] @ x + lstm["bias_ih"] + lstm["weight_hh"] @ h + lstm["bias_hh"]
        i, f, g, o = np.split(gates, 4)
        c = sig(f) * c + sig(i) * np.tanh(g)
        h = sig(o) * np.tanh(c)
    return mlp_np(p["mlp"], np.concatenate([state[0, :6], h]))[0]


def cadrl_np(params, state):
    return mlp_np(params["params"]["value_network"], state)[:, 0].min()


REFERENCES = {
    "sarl": lambda p, s: sarl_np(p, s)[0],
    "lm_sarl": lambda p, s: sarl_np(p, s)[0],
    "cadrl": cadrl_np,
    "lstm_rl": lstm_rl_np,
}


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------

ROBOT = make_robot((0.3, -3.5), (0.5, 4.0), heading=1.2, velocity=(0.2, 0.7), radius=0.3, v_pref=1.0)
_rng = np.random.RandomState(0)
H_POS = _rng.uniform(-2.0, 2.0, (3, 2)).astype(np.float32)
H_VEL = _rng.uniform(-1.0, 1.0, (3, 2)).astype(np.float32)
H_RAD = np.array([0.3, 0.35, 0.4], np.float32)
VALID_SLOTS = np.array([4, 1, 3])  # where the 3 humans sit in the padded set (order permuted)


def _humans(pos=H_POS, vel=H_VEL, rad=H_RAD) -> ObservableAgents:
    return make_agent_set(pos, vel, rad).observable()


def _padded_humans() -> ObservableAgents:
    """6 slots: the 3 humans at VALID_SLOTS (permuted), garbage (NaN, huge) elsewhere."""
    pos = np.full((6, 2), np.nan, np.float32)
    vel = np.full((6, 2), 1e6, np.float32)
    rad = np.full((6,), -5.0, np.float32)
    pos[[0, 2, 5]] = [[0.31, -3.45], [1e7, -1e7], [0.0, 0.0]]  # one right on top of the robot
    mask = np.zeros(6, bool)
    pos[VALID_SLOTS], vel[VALID_SLOTS], rad[VALID_SLOTS], mask[VALID_SLOTS] = H_POS, H_VEL, H_RAD, True
    return ObservableAgents(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(rad), jnp.asarray(mask))


# one compile per (network, input shape) for the whole file
_inputs = jax.jit(vn.network_input, static_argnums=(0, 3))


@pytest.fixture(scope="module")
def nets():
    out = {}
    for i, name in enumerate(NAMES):
        net = vn.make_value_network(name)
        params = jax.jit(lambda k, net=net: vn.init_params(net, k))(jax.random.PRNGKey(i))
        out[name] = (net, params, jax.jit(net.apply))
    return out


# --------------------------------------------------------------------------------------------
# joint_state
# --------------------------------------------------------------------------------------------


def test_joint_state_hand_example_goal_at_90_degrees():
    robot = make_robot((1.0, 1.0), (1.0, 5.0), heading=0.2, velocity=(0.3, 0.4), radius=0.3, v_pref=1.0)
    humans = make_agent_set([[2.0, 3.0]], [[0.5, -0.2]], 0.4).observable()
    got = np.asarray(ft.joint_state(robot, humans))
    assert got.shape == (1, ft.JOINT_STATE_DIM) and got.dtype == np.float32
    # rot = pi/2: (x, y) -> (y, -x)
    want = [4.0, 1.0, 0.0, 0.3, 0.4, -0.3, 2.0, -1.0, -0.2, -0.5, 0.4, math.sqrt(5.0), 0.7]
    np.testing.assert_allclose(got[0], want, atol=1e-6)
    uni = np.asarray(ft.joint_state(robot, humans, "unicycle"))
    np.testing.assert_allclose(uni[0, 2], 0.2 - math.pi / 2, atol=1e-6)
    np.testing.assert_allclose(np.delete(uni[0], 2), np.delete(got[0], 2), atol=1e-6)
    rtm = np.asarray(ft.joint_state(robot, humans, "rotate_then_move"))
    np.testing.assert_array_equal(rtm, uni)


def test_joint_state_goal_at_45_degrees_hand_and_reference():
    robot = make_robot((0.0, 0.0), (3.0, 3.0), heading=-2.5, velocity=(1.0, 0.0), radius=0.3, v_pref=1.2)
    humans = make_agent_set([[1.0, 0.0], [-1.0, 2.0]], [[0.0, 1.0], [1.0, 1.0]], [0.3, 0.5]).observable()
    got = np.asarray(ft.joint_state(robot, humans, "unicycle"))
    r = 1 / math.sqrt(2)
    row0 = [3 * math.sqrt(2), 1.2, -2.5 - math.pi / 4, 0.3, r, -r, r, -r, r, r, 0.3, 1.0, 0.6]
    np.testing.assert_allclose(got[0], row0, atol=1e-6)
    full = np.array(
        [[0, 0, 1, 0, 0.3, 3, 3, 1.2, -2.5, *h] for h in ([1, 0, 0, 1, 0.3], [-1, 2, 1, 1, 0.5])], np.float64
    )
    np.testing.assert_allclose(got, rotate_np(full, "unicycle"), atol=1e-6)


def test_joint_state_holonomic_theta_is_zero():
    robot = ROBOT.replace(heading=jnp.float32(2.9))
    got = np.asarray(ft.joint_state(robot, _humans()))
    np.testing.assert_array_equal(got[:, 2], 0.0)
    # every row carries the same self state
    np.testing.assert_array_equal(got[:, :6], np.broadcast_to(got[:1, :6], got[:, :6].shape))


def test_joint_state_vmaps_and_broadcasts_over_candidate_robots():
    humans = _humans()
    actions = jnp.asarray(np.random.RandomState(1).uniform(-1, 1, (81, 2)), jnp.float32)
    robots = jax.vmap(lambda a: ROBOT.replace(position=ROBOT.position + 0.25 * a, velocity=a))(actions)
    vmapped = jax.jit(jax.vmap(ft.joint_state, (0, None)))(robots, humans)
    broadcast = ft.joint_state(robots, humans)
    assert vmapped.shape == (81, 3, 13)
    np.testing.assert_allclose(vmapped, broadcast, atol=1e-6)
    for k in (0, 80):
        single = ft.joint_state(jax.tree.map(lambda x: x[k], robots), humans)
        np.testing.assert_allclose(vmapped[k], single, atol=1e-6)


def test_joint_state_columns_robot_frame_and_the_worker_major_layout_agree_with_joint_state():
    """The pieces the wgmma backend's input is built from: the 13 columns (set- or worker-major, from the robot or
    from a precomputed frame) and the frame's self-state features are the joint state's, to the bit."""
    humans = _humans()
    actions = jnp.asarray(np.random.RandomState(2).uniform(-1, 1, (7, 2)), jnp.float32)
    robots = jax.vmap(lambda a: ROBOT.replace(position=ROBOT.position + 0.25 * a, velocity=a))(actions)
    humans_k = jax.tree.map(lambda a: jnp.broadcast_to(a, (7,) + a.shape), humans)  # (7, N, ...)
    for kinematics in ("holonomic", "unicycle"):
        full = np.asarray(ft.joint_state(robots, humans_k, kinematics))  # (7, N, 13)
        columns = ft.joint_state_columns(robots, humans_k, kinematics)
        np.testing.assert_array_equal(np.stack(columns, -1), full)
        workers = jax.tree.map(lambda a: jnp.moveaxis(a, 1, 0), humans_k)  # (N, 7, ...)
        frame = ft.robot_frame(robots, kinematics)
        transposed = ft.frame_columns(ft.expand_frame(frame, lambda a: a[None]), workers)
        np.testing.assert_array_equal(np.stack(transposed, -1), np.swapaxes(full, 0, 1))
        np.testing.assert_array_equal(np.stack(frame[1], -1), full[:, 0, :6])


def test_joint_state_rejects_unknown_kinematics():
    with pytest.raises(ValueError, match="kinematics"):
        ft.joint_state(ROBOT, _humans(), "diff_drive")


# --------------------------------------------------------------------------------------------
# occupancy map
# --------------------------------------------------------------------------------------------


def test_occupancy_map_hand_example():
    # human 0 at the origin walking +y; in its frame (x', y') = (y, -x)
    pos = [[0, 0], [0.5, 1.5], [-0.5, 1.2], [0.2, 1.9], [10, 10], [0.1, 0.1]]
    vel = [[0, 1], [1, 0], [0, 0.5], [0, -1], [0, 0], [1, 1]]
    agents = make_agent_set(pos, vel, size=6)
    mask = np.array([True] * 5 + [False])  # the last one (right next to human 0) is padding
    humans = agents.observable().replace(mask=jnp.asarray(mask))
    om = np.asarray(ft.occupancy_map(humans))
    assert om.shape == (6, 48)
    want = np.zeros(48)
    # humans 1 and 3 -> x' = 1.5 / 1.9, y' = -0.5 / -0.2 -> ix 3, iy 1 -> cell 7;
    # velocities in the frame: (1, 0) -> (0, -1); (0, -1) -> (-1, 0); mean (-0.5, -0.5)
    want[21:24] = [1.0, -0.5, -0.5]
    # human 2 -> x' = 1.2, y' = 0.5 -> ix 3, iy 2 -> cell 11; velocity (0, 0.5) -> (0.5, 0)
    want[33:36] = [1.0, 0.5, 0.0]
    np.testing.assert_allclose(om[0], want, atol=1e-6)
    np.testing.assert_array_equal(om[5], 0.0)  # padded row
    ref = occupancy_np([tuple(p) + tuple(v) for p, v in zip(pos[:5], vel[:5])])
    np.testing.assert_allclose(om[:5], ref, atol=1e-6)


@pytest.mark.parametrize("channels", [1, 2, 3])
def test_occupancy_map_matches_crowdnav_reference(channels):
    rng = np.random.RandomState(2)
    pos, vel = rng.uniform(-1.8, 1.8, (7, 2)), rng.uniform(-1, 1, (7, 2))
    vel[3] = 0.0  # a standing human: world frame
    humans = make_agent_set(pos, vel, size=9).observable()
    om = np.asarray(ft.occupancy_map(humans, cell_num=4, cell_size=0.8, channels=channels))
    ref = occupancy_np([tuple(p) + tuple(v) for p, v in zip(pos, vel)], 4, 0.8, channels)
    assert om.shape == (9, 16 * channels)
    assert np.count_nonzero(ref) > 5  # the example actually fills cells
    np.testing.assert_allclose(om[:7], ref, atol=1e-5)
    np.testing.assert_array_equal(om[7:], 0.0)


def test_occupancy_map_single_human_is_zero():
    om = ft.occupancy_map(make_agent_set([[0.0, 0.0]], [[1.0, 0.0]], size=3).observable())
    np.testing.assert_array_equal(om, 0.0)


# --------------------------------------------------------------------------------------------
# networks
# --------------------------------------------------------------------------------------------


def test_parameter_counts():
    counts = {}
    for name in NAMES:
        net = vn.make_value_network(name)
        shapes = jax.eval_shape(lambda k, net=net: vn.init_params(net, k), jax.random.PRNGKey(0))
        counts[name] = vn.count_params(shapes)
    assert counts == {"sarl": 96_502, "lm_sarl": 103_702, "cadrl": 27_401, "lstm_rl": 46_851}
    assert vn.make_value_network("lm_sarl").input_dim == 61


@pytest.mark.slow
def test_pytorch_default_init_bounds(nets):
    for name, (_, params, _) in nets.items():
        flat = jax.tree_util.tree_flatten_with_path(params)[0]
        for path, leaf in flat:
            keys = [p.key for p in path]
            leaf = np.asarray(leaf)
            if keys[-2] == "lstm":
                bound = 1 / math.sqrt(params["params"]["lstm"]["weight_hh"].shape[1])
            else:
                fan_in = params["params"][keys[1]][keys[2]]["kernel"].shape[0]
                bound = 1 / math.sqrt(fan_in)
            assert leaf.dtype == np.float32
            assert np.abs(leaf).max() <= bound, (name, keys)
            if leaf.size >= 100:  # uniform over the whole range, not e.g. lecun-normal or zeros
                assert np.abs(leaf).max() > 0.9 * bound, (name, keys)
                assert abs(leaf.mean()) < 0.2 * bound, (name, keys)


def test_values_match_numpy_references(nets):
    for name, (net, params, apply) in nets.items():
        state, mask = _inputs(name, ROBOT, _humans())
        got = float(apply(params, state, mask))
        want = REFERENCES[name](params, np.asarray(state, np.float64))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=name)


@pytest.mark.slow
def test_output_shapes_batch_and_vmap(nets):
    robots = jax.vmap(lambda d: ROBOT.replace(position=ROBOT.position + d))(jnp.linspace(0, 1, 8)[:, None] * 0.1)
    for name, (net, params, apply) in nets.items():
        state, mask = _inputs(name, robots, _humans())
        assert state.shape == (8, 3, net.input_dim) and mask.shape == (8, 3)
        batched = apply(params, state, mask)
        vmapped = jax.jit(jax.vmap(net.apply, (None, 0, 0)))(params, state, mask)
        assert batched.shape == (8,) and batched.dtype == jnp.float32
        np.testing.assert_allclose(batched, vmapped, rtol=1e-5, atol=1e-6, err_msg=name)


def test_padding_invariance(nets):
    for name, (net, params, apply) in nets.items():
        state, mask = _inputs(name, ROBOT, _humans())
        pstate, pmask = _inputs(name, ROBOT, _padded_humans())
        assert pstate.shape == (6, net.input_dim)
        np.testing.assert_allclose(pstate[VALID_SLOTS], state, atol=1e-6)  # occupancy map too
        v, pv = apply(params, state, mask), apply(params, pstate, pmask)
        # even padded rows that are NaN in every feature are ignored (row 0 is one of them)
        junk = jnp.where(pmask[:, None], pstate, jnp.nan)
        jv = apply(params, junk, pmask)
        assert np.isfinite(v)
        np.testing.assert_allclose([pv, jv], [v, v], rtol=1e-5, atol=1e-6, err_msg=name)


def test_attention_weights(nets):
    name = "sarl"
    net, params, _ = nets[name]
    state, mask = _inputs(name, ROBOT, _humans())
    pstate, pmask = _inputs(name, ROBOT, _padded_humans())
    value, w = jax.jit(lambda p, s, m: net.apply(p, s, m, return_attention=True))(params, state, mask)
    pw = jax.jit(lambda p, s, m: net.apply(p, s, m, method=vn.SARL.attention_weights))(params, pstate, pmask)
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-6)
    np.testing.assert_allclose(pw[VALID_SLOTS], w, atol=1e-6)
    np.testing.assert_array_equal(pw[~np.asarray(pmask)], 0.0)
    np.testing.assert_allclose(w, sarl_np(params, np.asarray(state, np.float64))[1], atol=1e-6)
    np.testing.assert_allclose(value, nets["sarl"][2](params, state, mask), atol=1e-6)


def test_no_humans_is_finite(nets):
    humans = _padded_humans().replace(mask=jnp.zeros(6, bool))
    for name, (net, params, apply) in nets.items():
        state, mask = _inputs(name, ROBOT, humans)
        value = float(apply(params, state, mask))
        assert np.isfinite(value), name
        self_state = np.asarray(state[0, :6], np.float64)
        p = params["params"]
        if name in ("sarl", "lm_sarl"):  # crowd feature c = 0
            want = mlp_np(p["mlp3"], np.concatenate([self_state, np.zeros(50)]))[0]
        elif name == "lstm_rl":  # h = 0
            want = mlp_np(p["mlp"], np.concatenate([self_state, np.zeros(50)]))[0]
        else:  # null human row
            want = mlp_np(p["value_network"], np.concatenate([self_state, np.zeros(7)]))[0]
        np.testing.assert_allclose(value, want, rtol=1e-5, atol=1e-6, err_msg=name)


def test_lstm_feeds_closest_last(nets):
    """The net's feed order (closest last) matches the reference; the reverse order differs."""
    name = "lstm_rl"
    net, params, apply = nets[name]
    state, mask = _inputs(name, ROBOT, _humans())
    s = np.asarray(state, np.float64)
    got = float(apply(params, state, mask))
    np.testing.assert_allclose(got, lstm_rl_np(params, s), rtol=1e-5)
    closest_first = lstm_rl_np(params, s, order=np.argsort(s[:, 11]))
    assert len(set(s[:, 11])) == 3 and abs(closest_first - got) > 1e-6


def test_bfloat16_close_to_float32(nets):
    for name, (_, params, apply) in nets.items():
        net16 = vn.make_value_network(name, dtype=jnp.bfloat16)
        state, mask = _inputs(name, ROBOT, _padded_humans())
        v32 = float(apply(params, state, mask))
        v16 = jax.jit(net16.apply)(params, state, mask)
        assert v16.dtype == jnp.float32
        np.testing.assert_allclose(float(v16), v32, rtol=0.05, atol=0.02, err_msg=name)


def test_factory_validation():
    with pytest.raises(ValueError, match="unknown value network"):
        vn.make_value_network("sarl2")
    with pytest.raises(ValueError, match="unknown option"):
        vn.make_value_network("sarl", mlp4_dims=(1,))
    with pytest.raises(ValueError, match="with_om"):
        vn.make_value_network("lm_sarl", with_om=False)
    net = vn.make_value_network("SARL", mlp3_dims=[64, 1], with_global_state=False)
    assert net.mlp3_dims == (64, 1) and not net.with_global_state and not net.with_om
    assert vn.make_value_network("om_sarl").with_om
    state, mask = vn.network_input("sarl", ROBOT, _humans())
    with pytest.raises(ValueError, match="expects state"):
        vn.make_value_network("lm_sarl").init(jax.random.PRNGKey(0), state, mask)
