"""The numpy runtime: typed input errors and safe stops, refused artifacts, safety properties, no JAX needed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from export.errors import ArtifactError, InvalidInput
from export.manifest import seal
from export.runtime import Runtime, dynamic_window, load_artifact
from export.types import ObstaclesInput, RobotInput, WorkersInput
from tests.export_helpers import MAX_WORKERS, make_artifact, random_states, run_with_imports_blocked


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    base = tmp_path_factory.mktemp("artifacts")
    return {name: make_artifact(base / name, name, "sarl", seed=1)[-1] for name in ("holonomic81", "husky_lattice")}


@pytest.fixture(scope="module")
def runtimes(artifacts):
    return {name: load_artifact(path) for name, path in artifacts.items()}


ROBOT = dict(position=(0.0, 0.0), goal=(4.0, 1.0), velocity=(0.4, 0.0), heading=0.0, speed=0.4, omega=0.0)
WORKERS = dict(positions=[[1.5, 0.2], [2.0, -1.0]], velocities=[[-0.3, 0.0], [0.0, 0.4]], radii=[0.3, 0.3])
OBSTACLES = dict(segments=[[1.0, 1.0, 3.0, 1.2]], boxes=[[0.0, -1.5, 0.5, 0.3, 0.2]], circles=[[-1.0, 1.0, 0.3]])


# ------------------------------------------------------------------ DWA clutter culling


@pytest.mark.parametrize("name", ["holonomic81", "husky_lattice"])
@pytest.mark.slow
def test_culling_far_clutter_changes_no_mask(runtimes, name, monkeypatch):
    """The DWA check culls far clutter only above ``NEAR_CULL_MIN`` primitives: culling or not, every mask and
    score is the same (the culling is exact by the triangle inequality)."""
    from export import dwa

    runtime = runtimes[name]
    rng = np.random.default_rng(7)
    states = random_states(rng, 300, runtime.config.kinematics)
    for robot, workers, obstacles in states:
        extra = rng.uniform(-8, 8, (20, 2))  # far and near circles, so the culled set differs from the full one
        obstacles = dict(
            obstacles,
            circles=np.concatenate(
                [
                    np.asarray(obstacles.get("circles", np.zeros((0, 3)))).reshape(-1, 3),
                    np.concatenate([extra, rng.uniform(0.1, 0.4, (20, 1))], axis=1),
                ]
            ),
        )
        monkeypatch.setattr(dwa, "NEAR_CULL_MIN", 10**9)
        whole = runtime.plan(robot, workers, obstacles)
        monkeypatch.setattr(dwa, "NEAR_CULL_MIN", -1)
        culled = runtime.plan(robot, workers, obstacles)
        np.testing.assert_array_equal(whole.admissible, culled.admissible)
        np.testing.assert_array_equal(whole.scores, culled.scores)
        assert whole.index == culled.index


# ------------------------------------------------------------------ inputs


# ------------------------------------------------------------------ the runtime's SARL forward


SARL_CONFIGS = {  # (config, workers per state)
    "crowdnav": (
        dict(
            mlp1_dims=[150, 100],
            mlp2_dims=[100, 50],
            attention_dims=[100, 100, 1],
            mlp3_dims=[150, 100, 100, 1],
            with_global_state=True,
            input_dim=13,
        ),
        5,
    ),
    "deeper": (
        dict(
            mlp1_dims=[12, 10, 9],
            mlp2_dims=[8, 7, 5],
            attention_dims=[6, 5, 4, 1],
            mlp3_dims=[9, 1],
            with_global_state=True,
            input_dim=13,
        ),
        3,
    ),
    "no_global_state": (
        dict(
            mlp1_dims=[12, 10],
            mlp2_dims=[8, 5],
            attention_dims=[6, 1],
            mlp3_dims=[9, 1],
            with_global_state=False,
            input_dim=13,
        ),
        4,
    ),
    "occupancy_map": (
        dict(
            mlp1_dims=[16, 12],
            mlp2_dims=[8, 5],
            attention_dims=[6, 1],
            mlp3_dims=[9, 1],
            with_global_state=True,
            input_dim=13 + 48,
        ),
        2,
    ),
    "one_layer_attention": (
        dict(
            mlp1_dims=[12, 10],
            mlp2_dims=[8, 5],
            attention_dims=[1],
            mlp3_dims=[9, 1],
            with_global_state=True,
            input_dim=13,
        ),
        3,
    ),
}


@pytest.mark.parametrize("name", sorted(SARL_CONFIGS))
def test_rearranged_sarl_equals_the_layer_by_layer_forward(name):
    """``SarlValue`` (fused, bias-folded products, buffers reused across calls) gives ``sarl``'s values for any
    SARL shape, any worker count (none included) and repeated calls of changing size."""
    from export import value_networks as networks

    config, workers = SARL_CONFIGS[name]
    rng = np.random.default_rng(7)
    params = {
        key: (rng.standard_normal(shape) / np.sqrt(shape[0] if len(shape) > 1 else 4)).astype(np.float32)
        for key, shape in networks.expected_shapes("sarl", config).items()
    }
    forward = networks.value_function("sarl", params, config)
    for n in (workers, 0, 1, workers, 2 * workers):
        for k in (7, 3):
            state = rng.standard_normal((k, n, config["input_dim"])).astype(np.float32)
            self_state = rng.standard_normal((k, networks.SELF_STATE_DIM)).astype(np.float32)
            want = networks.sarl(params, config, state, self_state)
            got = forward(state, self_state)
            assert got.shape == (k,) and got.dtype == np.float32
            np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6 * max(1.0, float(np.max(np.abs(want)))))


def test_rearranged_sarl_softmax_holds_when_candidates_scores_lie_far_apart(monkeypatch):
    """``SarlValue`` shifts every candidate's attention scores by the largest of all; a candidate whose scores
    lie ~100s below it would underflow, and is recomputed with its own maximum (``SOFTMAX_FLOOR``)."""
    from export import value_networks as networks

    config, n = SARL_CONFIGS["crowdnav"]
    rng = np.random.default_rng(8)
    params = {
        key: (rng.standard_normal(shape) / np.sqrt(shape[0] if len(shape) > 1 else 4)).astype(np.float32)
        for key, shape in networks.expected_shapes("sarl", config).items()
    }
    forward = networks.value_function("sarl", params, config)
    state = rng.standard_normal((6, n, config["input_dim"])).astype(np.float32)
    self_state = rng.standard_normal((6, networks.SELF_STATE_DIM)).astype(np.float32)
    state[3:] *= 1000.0  # larger inputs: the largest scores 0.08 and 269 apart between the two halves
    recomputed = []
    softmax = networks.masked_softmax_all_valid
    monkeypatch.setattr(networks, "masked_softmax_all_valid", lambda s: recomputed.append(1) or softmax(s))
    want = networks.sarl(params, config, state, self_state)
    assert len(recomputed) == 1  # the reference forward's own softmax
    got = forward(state, self_state)
    assert len(recomputed) == 2, "the far-apart candidates did not take the per-candidate softmax"
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6 * float(np.max(np.abs(want))))
    got = forward(state[:3], self_state[:3])  # close scores: the shared shift alone
    assert len(recomputed) == 2
    np.testing.assert_allclose(got, want[:3], rtol=2e-5, atol=2e-6 * float(np.max(np.abs(want[:3]))))


def test_plans_from_dataclasses_and_mappings(runtimes):
    rt = runtimes["husky_lattice"]
    a = rt.plan(RobotInput(**ROBOT), WorkersInput(**WORKERS), ObstaclesInput(**OBSTACLES))
    b = rt.plan(ROBOT, WORKERS, OBSTACLES)
    assert a.index == b.index and np.array_equal(a.scores, b.scores, equal_nan=True)
    assert a.command.shape == (2,) and a.admissible_count == int(a.admissible.sum()) > 0
    assert rt.plan(ROBOT).scores.shape == (81,)  # no workers, no obstacles


@pytest.mark.parametrize("name", ["holonomic81", "husky_lattice"])
def test_only_admissible_candidates_and_the_brake_are_valued(runtimes, name, monkeypatch):
    """By default the network sees the admissible candidates and the brake only (their rows, no others); their
    scores, the choice and its value are those of ``score_all``, which values every candidate."""
    rt = runtimes[name]
    seen = []
    forward = rt._forward
    monkeypatch.setattr(rt, "_forward", lambda state, self_state: seen.append(len(state)) or forward(state, self_state))
    states = random_states(np.random.default_rng(5), 60, rt.config.kinematics)
    lean_calls = 0
    for robot, workers, obstacles in states:
        seen.clear()
        full = rt.plan(robot, workers, obstacles, score_all=True)
        assert seen == [rt.num_candidates] and np.all(np.isfinite(full.values))
        seen.clear()
        lean = rt.plan(robot, workers, obstacles)
        valued = full.admissible.copy()
        valued[0] = True
        np.testing.assert_array_equal(lean.admissible, full.admissible)
        assert seen == [int(valued.sum())]
        np.testing.assert_array_equal(np.isnan(lean.values), ~valued)
        np.testing.assert_allclose(lean.scores[valued], full.scores[valued], rtol=1e-5, atol=1e-6)
        a, b = full.scores[lean.index], full.scores[full.index]  # float rounding may flip an exact tie only
        assert lean.index == full.index or abs(a - b) <= 1e-5 * max(abs(a), abs(b)) + 1e-6, (lean.index, full.index)
        assert lean.reason == full.reason or lean.index != full.index
        assert lean.value == pytest.approx(full.values[lean.index], rel=1e-5, abs=1e-6)
        lean_calls += seen[0] < rt.num_candidates
    assert lean_calls >= 10  # the states reject candidates often enough to exercise the subset


@pytest.mark.parametrize(
    "robot,workers,obstacles,match",
    [
        ({**ROBOT, "position": (np.nan, 0.0)}, WORKERS, None, "robot.position contains NaN"),
        ({**ROBOT, "speed": np.inf}, WORKERS, None, "robot.speed contains NaN or inf"),
        ({**ROBOT, "goal": (1.0, 2.0, 3.0)}, WORKERS, None, r"robot.goal must have shape \(2,\)"),
        ({**ROBOT, "radius": -0.3}, WORKERS, None, "robot.radius must be > 0"),
        ({**ROBOT, "heading": 1e39}, WORKERS, None, "overflows float32"),
        ({**ROBOT, "wheels": 4}, WORKERS, None, r"unknown RobotInput key\(s\) \['wheels'\]"),
        ({"goal": (1.0, 1.0)}, WORKERS, None, r"missing key\(s\) \['position'\]"),
        (ROBOT, {**WORKERS, "radii": [0.3, -0.1]}, None, "workers.radii must be > 0"),
        (ROBOT, {**WORKERS, "velocities": [[0.0, np.inf], [0.0, 0.0]]}, None, "workers.velocities contains NaN"),
        (ROBOT, {**WORKERS, "positions": [[1.0, 2.0, 3.0]]}, None, r"workers.positions must have shape \(n, 2\)"),
        (ROBOT, {**WORKERS, "radii": [0.3]}, None, r"workers.radii must have shape \(2,\)"),
        (
            ROBOT,
            {"positions": np.zeros((MAX_WORKERS + 1, 2)), "radii": np.full(MAX_WORKERS + 1, 0.3)},
            None,
            f"{MAX_WORKERS + 1} workers given but the artifact supports at most {MAX_WORKERS}",
        ),
        (ROBOT, {**WORKERS, "ids": [1, 2]}, None, r"unknown WorkersInput key\(s\) \['ids'\]"),
        (ROBOT, WORKERS, {"boxes": [[0, 0, -1.0, 1.0, 0.0]]}, "half-extents must be > 0"),
        (ROBOT, WORKERS, {"segments": [[1, 1, 1, 1]]}, "zero length"),
        (ROBOT, WORKERS, {"circles": [[0, 0]]}, r"obstacles.circles must have shape \(n, 3\)"),
        (ROBOT, WORKERS, {"walls": []}, r"unknown ObstaclesInput key\(s\) \['walls'\]"),
        ("not a robot", WORKERS, None, "robot must be a RobotInput or a mapping"),
    ],
)
def test_malformed_inputs_raise_typed_errors_or_stop_safely(runtimes, robot, workers, obstacles, match):
    rt = runtimes["husky_lattice"]
    with pytest.raises(InvalidInput, match=match):
        rt.plan(robot, workers, obstacles)
    stop = rt.plan(robot, workers, obstacles, on_error="stop")
    assert stop.braking and stop.index == -1 and np.array_equal(stop.command, [0.0, 0.0])
    assert stop.reason.startswith("invalid input") and match.split(" ")[0].replace("\\", "") in stop.reason


def test_stale_and_future_stamps(runtimes):
    rt = runtimes["holonomic81"]
    robot, workers = {**ROBOT, "stamp": 10.0}, {**WORKERS, "stamp": 10.0}
    assert rt.plan(robot, workers, now=10.2).reason != "invalid input"
    with pytest.raises(InvalidInput, match="stale robot input"):
        rt.plan(robot, workers, now=10.5)
    with pytest.raises(InvalidInput, match="stale workers input"):
        rt.plan({**ROBOT, "stamp": 10.6}, workers, now=10.6)
    with pytest.raises(InvalidInput, match="in the future"):
        rt.plan(robot, workers, now=9.0)
    assert "stale robot" in rt.plan(robot, workers, now=11.0, on_error="stop").reason


def test_brakes_at_the_goal_and_when_boxed_in(runtimes):
    rt = runtimes["husky_lattice"]
    at_goal = rt.plan({**ROBOT, "goal": (0.1, 0.0)})
    assert at_goal.index == 0 and at_goal.braking and at_goal.reason == "at goal"
    walls = dict(segments=[[0.5, -3.0, 0.5, 3.0]])  # 0.2 m ahead at 1 m/s: no candidate can stop in time
    boxed = rt.plan({**ROBOT, "speed": 1.0, "velocity": (1.0, 0.0)}, None, walls)
    assert boxed.braking and boxed.index == 0 and boxed.admissible_count == 0 and "fallback" in boxed.reason
    assert np.allclose(boxed.command, [0.75, 0.0])  # the window's point closest to standstill


def test_moving_goal_is_led_and_predicted(artifacts, runtimes, tmp_path):
    """``goal_velocity``: the lookahead's next goal moves ``v dt`` (other scores than a fixed goal), and an
    artifact's ``moving_goal_lead`` L makes ``plan(goal=g, goal_velocity=v)`` the decision for ``g + L v``."""
    rt = runtimes["husky_lattice"]
    assert rt.config.moving_goal_lead == 0.0  # a CrowdNav-trained artifact has no lead
    robot = {**ROBOT, "goal": (1.5, 1.2)}
    fixed = rt.plan(robot, WORKERS, OBSTACLES, score_all=True)
    moving = rt.plan(robot, WORKERS, OBSTACLES, goal_velocity=(0.6, 0.0), brake_at_goal=False, score_all=True)
    assert not np.allclose(fixed.scores, moving.scores)
    led_path = _copy(artifacts["husky_lattice"], tmp_path / "led")
    _edit_manifest(led_path, lookahead__moving_goal_lead=1.0)
    led = load_artifact(led_path)
    assert led.config.moving_goal_lead == 1.0
    a = led.plan(robot, WORKERS, OBSTACLES, goal_velocity=(0.6, 0.0), brake_at_goal=False, score_all=True)
    b = rt.plan(
        {**robot, "goal": (2.1, 1.2)}, WORKERS, OBSTACLES, goal_velocity=(0.6, 0.0), brake_at_goal=False, score_all=True
    )
    assert a.index == b.index and np.allclose(a.scores, b.scores, rtol=1e-6)
    with pytest.raises(InvalidInput, match="goal_velocity must be finite"):
        rt.plan(robot, WORKERS, OBSTACLES, goal_velocity=(np.nan, 0.0))
    with pytest.raises(InvalidInput, match=r"goal_velocity must have shape \(2,\)"):
        rt.plan(robot, WORKERS, OBSTACLES, goal_velocity=(1.0, 0.0, 0.0))
    assert rt.plan(robot, WORKERS, OBSTACLES, goal_velocity="fast", on_error="stop").index == -1


# ------------------------------------------------------------------ artifacts


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _edit_manifest(path: Path, **changes):
    manifest = json.loads((path / "manifest.json").read_text())
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            manifest[section][field] = value
        elif value is None:
            del manifest[section]
        else:
            manifest[section] = value
    (path / "manifest.json").write_text(json.dumps(seal(manifest)))  # re-signed: the schema itself must refuse it


@pytest.mark.parametrize(
    "changes,match",
    [
        (dict(schema="something-else"), "schema 'something-else' is not"),
        (dict(schema_version=2), "schema_version 2 is newer than this runtime's 1"),
        (dict(schema_version="1"), "schema_version must be an integer"),
        (dict(features__version=7), "feature-transform version 7 is not supported"),
        (dict(reward=None), r"missing required key\(s\) \['reward'\]"),
        (dict(network__name="transformer"), "unknown network 'transformer'"),
        (dict(lookahead__model="privileged"), "only the constant_velocity lookahead"),
        (dict(candidates__set="lattice"), "does not fit kinematics 'holonomic'"),
        (dict(weights__sha256="0" * 64), "does not match the manifest's"),
        (dict(weights__file="../elsewhere.safetensors"), "missing or outside the artifact"),
        (dict(kinematic_limits__max_brake="fast"), "kinematic_limits.max_brake must be a number"),
        (dict(lookahead__moving_goal_lead=-1.0), "moving_goal_lead must be finite and >= 0"),
    ],
)
def test_bad_artifacts_are_refused(artifacts, tmp_path, changes, match):
    path = _copy(artifacts["holonomic81"], tmp_path / "copy")
    _edit_manifest(path, **changes)
    with pytest.raises(ArtifactError, match=match):
        load_artifact(path)


def test_tampered_or_mismatched_weights_are_refused(artifacts, tmp_path):
    path = _copy(artifacts["holonomic81"], tmp_path / "tampered")
    data = bytearray((path / "weights.safetensors").read_bytes())
    data[-5] ^= 0x01
    (path / "weights.safetensors").write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="SHA-256 .* does not match .*tampered"):
        load_artifact(path)
    path = _copy(artifacts["holonomic81"], tmp_path / "dims")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["network"]["config"]["mlp1_dims"] = [150, 99]
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match=r"mlp1/dense_1/kernel is float32\(150, 100\), expected float32\(150, 99\)"):
        load_artifact(path)
    with pytest.raises(ArtifactError, match="is not an artifact"):
        load_artifact(tmp_path / "nowhere")
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="not valid JSON"):
        load_artifact(path)


def test_truncated_safetensors_is_refused(artifacts, tmp_path):
    from export.loading import parse_safetensors

    data = (artifacts["holonomic81"] / "weights.safetensors").read_bytes()
    tensors, meta = parse_safetensors(data)
    assert tensors["mlp1/dense_0/kernel"].shape == (13, 150) and meta["network"] == "sarl"
    for bad, match in (
        (data[:4], "shorter"),
        (data[:-8], "offsets"),
        (data + b"\0" * 4, "trailing"),
        (b"\xff" * 8 + data[8:], "header length"),
    ):
        with pytest.raises(ArtifactError, match=match):
            parse_safetensors(bad)


# ------------------------------------------------------------------ safety properties (hypothesis)

coord = st.floats(-4.0, 4.0, allow_nan=False, width=32)


@st.composite
def scenes(draw, kinematics):
    robot = dict(
        position=(draw(coord), draw(coord)), goal=(draw(coord), draw(coord)), heading=draw(st.floats(-np.pi, np.pi))
    )
    if kinematics == "unicycle":
        speed = draw(st.floats(0.0, 1.0))  # inside the Husky limits (min_speed 0, max_speed 1)
        robot.update(
            speed=speed,
            omega=draw(st.floats(-1.0, 1.0)),
            velocity=(speed * np.cos(robot["heading"]), speed * np.sin(robot["heading"])),
        )
    else:
        robot.update(velocity=(draw(st.floats(-0.7, 0.7)), draw(st.floats(-0.7, 0.7))))
    n = draw(st.integers(0, MAX_WORKERS))
    workers = dict(
        positions=[(draw(coord), draw(coord)) for _ in range(n)],
        velocities=[(draw(st.floats(-1, 1)), draw(st.floats(-1, 1))) for _ in range(n)],
        radii=[draw(st.floats(0.1, 0.5)) for _ in range(n)],
    )
    circles = [(draw(coord), draw(coord), draw(st.floats(0.1, 1.0))) for _ in range(draw(st.integers(0, 4)))]
    boxes = [
        (draw(coord), draw(coord), draw(st.floats(0.1, 1.0)), draw(st.floats(0.1, 1.0)), draw(st.floats(-3, 3)))
        for _ in range(draw(st.integers(0, 3)))
    ]
    return robot, workers, dict(circles=circles, boxes=boxes)


def _step_points(rt: Runtime, robot, command):
    """Independent float64 rollout of the executed step (``step_samples`` points) and the worker horizon."""
    c = rt.config
    p = np.asarray(robot["position"], float)
    fractions = np.arange(1, c.step_samples + 1) / c.step_samples
    if c.kinematics == "holonomic":
        return p + np.outer(fractions * float(c.time_step), command)
    v, w = float(command[0]), float(command[1])
    out = []
    for t in fractions * float(c.time_step):
        h = robot["heading"] + w * t
        if abs(w) < 1e-9:
            out.append(p + v * t * np.array([np.cos(robot["heading"]), np.sin(robot["heading"])]))
        else:
            out.append(
                p + v / w * np.array([np.sin(h) - np.sin(robot["heading"]), np.cos(robot["heading"]) - np.cos(h)])
            )
    return np.array(out)


def _clearance64(obstacles, points, radius):
    d = np.full(len(points), 1e6)
    for cx, cy, r in obstacles["circles"]:
        d = np.minimum(d, np.hypot(points[:, 0] - cx, points[:, 1] - cy) - r)
    for cx, cy, hx, hy, a in obstacles["boxes"]:
        rel = points - (cx, cy)
        local = np.stack(
            [np.cos(a) * rel[:, 0] + np.sin(a) * rel[:, 1], -np.sin(a) * rel[:, 0] + np.cos(a) * rel[:, 1]], 1
        )
        q = np.abs(local) - (hx, hy)
        d = np.minimum(d, np.hypot(*np.maximum(q, 0).T) + np.minimum(q.max(1), 0))
    return d - radius


@pytest.mark.parametrize("name", ["holonomic81", "husky_lattice"])
def test_commands_respect_limits_and_never_collide_while_the_brake_is_admissible(runtimes, name):
    rt = runtimes[name]
    c = rt.config
    kin = "unicycle" if name == "husky_lattice" else "holonomic"

    @settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(scenes(kin))
    def check(scene):
        robot, workers, obstacles = scene
        result = rt.plan(robot, workers, obstacles)
        cmd = result.command.astype(float)
        assert np.all(np.isfinite(cmd))
        tol = 1e-5
        if kin == "unicycle":
            lim = c.limits
            v_lo, v_hi, w_lo, w_hi = (
                float(x)
                for x in dynamic_window(np.float32(robot["speed"]), np.float32(robot["omega"]), lim, c.time_step)
            )
            assert v_lo - tol <= cmd[0] <= v_hi + tol and w_lo - tol <= cmd[1] <= w_hi + tol
            assert lim["min_speed"] - tol <= cmd[0] <= lim["max_speed"] + tol and abs(cmd[1]) <= lim["max_omega"] + tol
        else:
            assert np.hypot(*cmd) <= float(c.robot_v_pref) + tol
        if result.admissible[0]:  # the brake is admissible: so is the choice, and its step is collision-free
            assert result.admissible[result.index]
            points = _step_points(rt, robot, cmd)
            radius = float(c.robot_radius)
            now = _clearance64(obstacles, np.asarray([robot["position"]], float), radius)[0]
            floor = min(float(c.planner["clutter_margin"]), now)
            assert np.all(_clearance64(obstacles, points, radius) >= floor - 1e-4)
            if len(workers["radii"]):
                wp, wv, wr = (np.asarray(workers[k], float) for k in ("positions", "velocities", "radii"))
                gap_now = np.hypot(*(wp - robot["position"]).T) - radius - wr
                t = float(c.time_step)
                gap_next = np.hypot(*(wp + wv * t - points[-1]).T) - radius - wr
                horizon = float(c.planner["worker_horizon"])
                if horizon >= t:  # the constant-velocity worker check covers the step's end
                    assert np.all(gap_next >= np.minimum(float(c.planner["worker_margin"]), gap_now) - 0.05)

    check()


def test_measured_velocity_beyond_the_limits_still_gives_a_command_within_them(runtimes):
    """From 1.5 m/s (limit 1 m/s) the dynamic window holds only speeds above the limit; plan() clips."""
    rt = runtimes["husky_lattice"]
    lim = rt.config.limits
    fast = dict(ROBOT, speed=1.5 * float(lim["max_speed"]), omega=1.5 * float(lim["max_omega"]), velocity=(1.5, 0.0))
    result = rt.plan(fast)
    v, omega = (float(x) for x in result.command)
    assert float(lim["min_speed"]) <= v <= float(lim["max_speed"]) and abs(omega) <= float(lim["max_omega"])
    assert "clipped to the static limits" in result.reason
    assert "clipped" not in rt.plan(ROBOT).reason


# ------------------------------------------------------------------ no JAX


def test_runtime_imports_and_plans_without_jax(artifacts):
    proc = run_with_imports_blocked(
        ("jax", "jaxlib", "flax", "optax", "orbax", "chex"),
        f"""
        try:
            import jax  # noqa: F401
            raise SystemExit("the blocker failed")
        except ImportError:
            pass
        from export.runtime import load_artifact
        rt = load_artifact({str(artifacts["husky_lattice"])!r})
        r = rt.plan(dict(position=(0, 0), goal=(3, 1), speed=0.5, omega=0.1, velocity=(0.5, 0)),
                    dict(positions=[[1.5, 0.3]], velocities=[[-0.2, 0]], radii=[0.3]),
                    dict(circles=[[1.0, -1.0, 0.4]]))
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        print(json.dumps(dict(index=r.index, command=r.command.tolist(), admissible=r.admissible_count, loaded=loaded)))
    """,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["loaded"] == [] and out["admissible"] > 0 and len(out["command"]) == 2
