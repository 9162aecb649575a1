"""Tests for eval.lab and eval.site_rollout: the 20 cases, test-stream seeds, StepLog consistency, methods.

One tiny set-up (20 x 15 m, 0.25 m feasibility grid, 2 workers, 2 cases, 24-step horizon, 2 seeds)
is built once per module; DWA and DWA+SARL (random weights) are each compiled once by the
module-scoped ``results`` fixture and every StepLog test reads its logs.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

import configs
from envs import site
from envs import site_layout as sl
from envs.crowdnav import CrowdNavEnv
from eval import lab
from eval import site_rollout as sr
from eval.steplog import episode_length, final_outcome
from jaxnav import kinematics, value_networks
from jaxnav.seeding import episode_keys
from jaxnav.types import make_robot

CONFIG = sl.SiteLayoutConfig(
    grid_resolution=0.25,
    max_area=(20.0, 15.0),
    random_wall_side=False,
    max_zones=3,
    tall_slots=(2, 2, 2, 2, 2),
    low_slots=(2, 2, 2, 2, 2),
)
ENV = lab.make_lab_env(max_workers=2, layout_config=CONFIG, num_clutter_entities=4, sensing_on=False)  # faster compile
TINY_LAYOUT = dict(
    area_size=[20.0, 15.0],
    num_zones=3,
    zone_spacing=4.0,
    bench_distance_min=8.0,
    bench_distance_max=10.0,
    num_tall=6,
    num_low=6,
)
TINY_CASES = (
    lab.LabCase("tiny_send", 1, "send", "tiny send", 1, 2, {"stop_and_go": 1}, layout=TINY_LAYOUT),
    lab.LabCase("tiny_accompany", 2, "accompany", "tiny accompany", 2, 2, {"pacing": 1}, layout=TINY_LAYOUT),
)
SEEDS, STEPS = 2, 24
TERMINAL = {
    site.OUTCOME_NAMES.index(n) for n in ("collision", "success", "timeout", "clutter_collision", "accompany_failed")
}


@pytest.fixture(scope="module")
def setup():
    return lab.build_cases(ENV, TINY_CASES, num_steps=STEPS)


@pytest.fixture(scope="module")
def results(setup):
    net = value_networks.make_value_network("sarl")
    params = value_networks.init_params(net, jax.random.key(0), 6)
    other = value_networks.init_params(net, jax.random.key(1), 6)
    methods = [
        sr.dwa_method(ENV),
        sr.sarl_method(ENV, net, params, "constant_velocity", name="vanilla", label="DWA+SARL (Vanilla)"),
        sr.sarl_method(ENV, net, other, "constant_velocity", name="contextual", label="DWA+SARL (Contextual)"),
    ]
    return lab.run_lab(methods, setup=setup, seeds=SEEDS, keep_logs=True)


# ------------------------------------------------------------------------------------------------ cases


def test_twenty_distinct_valid_cases():
    lab.validate_cases(lab.LAB_CASES)
    assert len(lab.SCENARIO_1) == 10 and len(lab.SCENARIO_2) == 10
    assert {c.task for c in lab.SCENARIO_1} == {"send", "summon"}
    assert {c.task for c in lab.SCENARIO_2} == {"accompany"}
    assert len({c.name for c in lab.LAB_CASES}) == 20 and len({c.layout_seed for c in lab.LAB_CASES}) == 20
    env = lab.make_lab_env()
    for case in lab.LAB_CASES:  # every spec makes valid params for the lab env (host-side validation)
        params = lab.case_params(env, case)
        assert int(params.workers.num_workers) == case.num_workers
        np.testing.assert_allclose(np.asarray(params.workers.behavior_weights), case.behavior_weights())


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda cs: cs + (dataclasses.replace(cs[0], description="again"),), "duplicate lab case name"),
        (lambda cs: cs + (dataclasses.replace(cs[0], name="copy"),), "same spec"),
        (lambda cs: (dataclasses.replace(cs[0], task="accompany"),), "scenario 1 runs"),
        (lambda cs: (dataclasses.replace(cs[0], behaviors={"juggling": 1}),), "unknown behaviour"),
        (lambda cs: (dataclasses.replace(cs[0], num_workers=5),), "num_workers"),
        (lambda cs: (), "no lab cases"),
    ],
)
def test_bad_cases_are_named(change, message):
    with pytest.raises(ValueError, match=message):
        lab.validate_cases(change(lab.SCENARIO_1))


def test_lab_seeds_come_from_the_test_stream():
    keys, index = lab.lab_keys(0, 3, 50)
    data = np.asarray(jax.random.key_data(keys)).reshape(len(keys), -1)
    assert len({row.tobytes() for row in data}) == 150  # distinct across cases and seeds
    np.testing.assert_array_equal(np.asarray(index), np.repeat(np.arange(3), 50))
    np.testing.assert_array_equal(
        data[50:52], np.asarray(jax.random.key_data(episode_keys(0, "test", 2, start=lab.CASE_STRIDE))).reshape(2, -1)
    )
    train = np.asarray(jax.random.key_data(episode_keys(0, "train", 5000))).reshape(5000, -1)
    layouts = np.asarray(jax.random.key_data(jnp.stack([lab.layout_key(c) for c in lab.LAB_CASES]))).reshape(20, -1)
    train_set = {row.tobytes() for row in train}
    assert not train_set & {row.tobytes() for row in data}
    assert not train_set & {row.tobytes() for row in layouts}
    with pytest.raises(ValueError, match="seeds per case"):
        lab.lab_keys(0, 1, 0)


# ------------------------------------------------------------------------------------------------ rollouts


def _check_log(log, v_max, dt, horizon):
    active = np.asarray(log.active)
    steps = active.sum(1)
    # active is a prefix
    np.testing.assert_array_equal(active, np.arange(active.shape[1])[None] < steps[:, None])
    assert np.all(steps >= 1)
    pos, nxt = np.asarray(log.robot_position), np.asarray(log.next_robot_position)
    moved = np.linalg.norm(nxt - pos, axis=-1)
    assert np.all(moved[active] <= v_max * dt * (1 + 1e-3))  # ORCA's LP may exceed its speed by float error
    for e in range(len(steps)):
        n = steps[e]
        np.testing.assert_allclose(pos[e, 1:n], nxt[e, : n - 1], atol=1e-6)  # steps chain
        np.testing.assert_allclose(np.asarray(log.time)[e, :n], dt * np.arange(n), atol=1e-5)
        codes = np.asarray(log.outcome)[e, :n]
        assert not set(codes[:-1].tolist()) & TERMINAL  # no terminal outcome before the end
        assert codes[-1] in TERMINAL or n == horizon  # ends on its outcome, or the horizon cut it
    np.testing.assert_array_equal(np.asarray(episode_length(log)), steps)
    assert np.asarray(final_outcome(log)).shape == steps.shape
    # worker heading = walking direction where moving
    vel = np.asarray(log.worker_velocity)
    moving = (np.linalg.norm(vel, axis=-1) > 1e-2) & np.asarray(log.worker_mask) & active[..., None]
    heading = np.asarray(log.worker_heading)
    np.testing.assert_allclose(
        np.cos(heading[moving]), vel[moving][:, 0] / np.linalg.norm(vel[moving], axis=-1), atol=1e-4
    )


@pytest.mark.slow
def test_site_steplogs_are_consistent(results):
    for name, log in results.logs.items():
        assert log.active.shape == (len(TINY_CASES) * SEEDS, STEPS), name
        assert log.worker_position.shape == (len(TINY_CASES) * SEEDS, STEPS, ENV.max_workers, 2)
        _check_log(log, 1.0, 0.25, STEPS)
        np.testing.assert_array_equal(np.asarray(log.task), np.repeat([site.SEND, site.ACCOMPANY], SEEDS))
        assert log.brake_only.dtype == bool
        assert np.all(np.isfinite(np.asarray(log.clutter_clearance)[np.asarray(log.active)]))
        np.testing.assert_allclose(np.asarray(log.robot_radius), site.HUSKY_RADIUS, rtol=1e-6)


@pytest.mark.slow
def test_methods_play_the_same_episodes(results):
    dwa, sarl = results.logs["dwa"], results.logs["vanilla"]
    # same keys and layouts: identical starts, goals and workers at step 0
    np.testing.assert_allclose(np.asarray(dwa.robot_position[:, 0]), np.asarray(sarl.robot_position[:, 0]))
    np.testing.assert_allclose(np.asarray(dwa.worker_position[:, 0]), np.asarray(sarl.worker_position[:, 0]))


@pytest.mark.slow
def test_sarl_runs_of_one_architecture_share_one_program(results):
    assert results.phases["programs"] == 2  # DWA, and one SARL program for both runs
    assert results.timing["contextual"]["program_of"] == "vanilla"
    assert "program_of" not in results.timing["vanilla"]
    # the shared program takes each run's weights as arguments: other weights drive other episodes
    vanilla, contextual = results.logs["vanilla"], results.logs["contextual"]
    assert not np.allclose(np.asarray(vanilla.robot_position), np.asarray(contextual.robot_position))


def test_shared_programs_need_equal_keys_and_shapes():
    small = value_networks.make_value_network(
        "sarl", mlp1_dims=(16, 8), mlp2_dims=(8, 4), attention_dims=(8, 1), mlp3_dims=(8, 1)
    )
    big = value_networks.make_value_network("sarl")
    make = lambda net, key, look="constant_velocity": sr.sarl_method(  # noqa: E731
        ENV, net, value_networks.init_params(net, jax.random.key(key), 2), look
    )
    methods = [
        sr.dwa_method(ENV),
        make(big, 0),
        make(small, 0),
        make(big, 1),
        make(big, 2, "privileged"),
        sr.dwa_method(ENV),
    ]
    assert lab.shared_programs(methods) == [0, 1, 2, 1, 4, 5]


@pytest.mark.slow
def test_lab_summaries_and_tables(results):
    assert results.method_names() == ["dwa", "vanilla", "contextual"]
    for name in ("dwa", "vanilla"):
        assert set(results.metrics[name]) == {c.name for c in TINY_CASES}
        assert results.metrics[name]["tiny_send"]["success"].shape == (SEEDS,)
        for scope in ("all", "scenario1", "scenario2", "task:send", "task:accompany", "tiny_send"):
            summary = results.summary[name][scope]
            for key, _ in lab.TABLE_I + lab.TABLE_II:
                assert set(summary[key]) == {"value", "low", "high", "n", "kind"}, (scope, key)
        assert results.summary[name]["all"]["success"]["n"] == len(TINY_CASES) * SEEDS
    rows = lab.table_rows(results, "II")
    assert rows[0]["paper"] == {k: lab.PAPER["dwa"][k] for k, _ in lab.TABLE_II}
    text = lab.markdown_table(results, "I")
    assert "0.82 / 0.56" in text and "DWA+SARL (Vanilla)" in text
    assert lab.csv_rows(results, "I")[0][:3] == ["method", "label", "comfortable_delivery_value"]
    assert results.timing["dwa"]["episodes"] == len(TINY_CASES) * SEEDS and results.timing["dwa"]["compile_s"] > 0
    with pytest.raises(ValueError, match="unknown table"):
        lab.table_rows(results, "III")


@pytest.mark.slow
def test_orca_and_social_force_robots_roll(setup):
    keys, index = lab.lab_keys(3, len(TINY_CASES), 1)
    for kind in ("orca", "social_force"):
        method = sr.crowd_robot_method(kind)
        run = jax.jit(
            lambda p, m=method: sr.site_rollout(
                ENV, m.policy(p), setup.params, setup.layouts, setup.tasks, keys, 16, index
            )
        )
        log = jax.device_get(run(method.params))
        _check_log(log, 1.0, 0.25, 16)
        assert not np.asarray(log.brake_only).any()


FOLLOW_CASE = lab.LabCase(
    "tiny_follow",
    2,
    "accompany",
    "tiny: the target alone walks to the next zone",
    3,
    1,
    {"zone_walk": 1},
    layout=TINY_LAYOUT,
    workers=dict(walk_speed=0.6),
)


def _follow_results(methods, seeds=4):
    setup = lab.build_cases(ENV, (FOLLOW_CASE,), num_steps=60)  # the walk ends within ~45 steps
    return lab.run_lab(methods, setup=setup, seeds=seeds)


@pytest.mark.slow
def test_dwa_keeps_pace_with_a_walking_target():
    """Regression (accompany, 0.6 m/s target): the DWA used to brake "at the goal" on the follow point it
    starts on and to aim its heading critic at the follow point as it is now (every arc that keeps pace
    overshoots it), so it trailed 2-3.5 m behind the target, above the 1.5 m band: 0 % success."""
    entry = _follow_results([sr.dwa_method(ENV)]).summary["dwa"]["tiny_follow"]
    assert entry["success"]["value"] >= 0.75, entry["success"]


@pytest.mark.slow
def test_crowd_robots_keep_pace_with_a_walking_target():
    """Regression: the ORCA / social-force robots stopped at the moving follow point and read it as a fixed
    goal (preferred speed = distance / 1 s), settling >= 0.6 m behind it, out of band."""
    methods = [sr.crowd_robot_method(kind, env=ENV) for kind in ("orca", "social_force")]
    summary = _follow_results(methods).summary
    # before the fix both scored 0 here; the social-force robot still loses the band in some seeds (0.5 on 8)
    for kind, least in (("orca", 0.75), ("social_force", 0.25)):
        assert summary[kind]["tiny_follow"]["success"]["value"] >= least, (
            kind,
            summary[kind]["tiny_follow"]["success"],
        )


def test_heading_controller():
    limits, dt, control = kinematics.husky_limits(), 0.25, sr.HeadingControl()
    robot = make_robot(position=[0.0, 0.0], goal=[5.0, 0.0], heading=0.0)
    moving = robot.replace(speed=jnp.float32(1.0))
    v, w = np.asarray(sr.heading_controller(moving, jnp.array([1.0, 0.0]), limits, dt, control))
    assert v == pytest.approx(1.0) and w == pytest.approx(0.0)
    v, w = np.asarray(sr.heading_controller(robot, jnp.array([-1.0, 0.1]), limits, dt, control))  # behind: turn
    assert v == pytest.approx(0.0) and 0 < w <= limits.max_alpha * dt + 1e-6
    v, w = np.asarray(sr.heading_controller(moving, jnp.array([0.0, 0.0]), limits, dt, control))  # stop: brake
    assert v == pytest.approx(1.0 - limits.max_brake * dt) and w == pytest.approx(0.0)


@pytest.mark.slow
def test_crowdnav_rollout_and_table():
    env = CrowdNavEnv(max_humans=2)
    params = env.make_params(num_humans=2, time_limit=6.0)
    result = lab.run_crowdnav(env, params, [sr.crowdnav_orca_method()], episodes=3, keep_logs=True)
    log = result.logs["orca"]
    _check_log(log, 1.0, 0.25, log.active.shape[1])
    assert np.all(np.asarray(log.task) == -1) and np.all(np.isinf(np.asarray(log.clutter_clearance)))
    entry = result.summary["orca"]["all"]
    assert {"success", "collision", "nav_time", "danger_frequency", "min_gap_in_danger"} <= set(entry)
    assert lab.table_rows(result, "crowdnav")[0]["paper"] == {}


# ------------------------------------------------------------------------------------------------ methods


def test_bad_method_names_are_clear():
    with pytest.raises(ValueError, match=r"unknown lab method\(s\) \['teleport'\]"):
        lab.load_methods(ENV, ["dwa", "teleport"])
    methods, notes = lab.load_methods(ENV, ["dwa", "ppo"])  # a run method without its run: left out, noted
    assert [m.name for m in methods] == ["dwa"] and any("pass --ppo RUN_DIR" in n for n in notes)
    with pytest.raises(ValueError, match="no methods to run"):
        lab.run_lab([], setup=None, seeds=1)
    with pytest.raises(ValueError, match="crowd robot kind"):
        sr.crowd_robot_method("rvo")
    with pytest.raises(ValueError, match="unknown planner parameter"):
        sr.make_plan_params(clutter_gap=0.1)


def test_cli_names_bad_input(capsys):
    from jaxnav.cli import main

    assert main(["eval", "lab", "--methods", "dwa", "teleport"]) == 2
    assert "unknown lab method(s) ['teleport']" in capsys.readouterr().err
    assert main(["eval", "lab", "--cases", "s1_nowhere"]) == 2
    assert "unknown lab case(s) ['s1_nowhere']" in capsys.readouterr().err
    assert main(["eval", "lab", "--methods", "dwa", "--site", "accompany_goal_leed=0"]) == 2
    assert "unknown site parameter(s) ['accompany_goal_leed']" in capsys.readouterr().err
    assert main(["eval", "lab", "--methods", "dwa", "--site", "accompany_goal_lead"]) == 2
    assert "--site takes KEY=VALUE items" in capsys.readouterr().err
    assert main(["eval", "crowdnav-table"]) == 2
    assert "needs at least one run directory" in capsys.readouterr().err


def test_missing_checkpoints_are_left_out_with_a_note(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    untrained = tmp_path / "untrained"
    untrained.mkdir()
    OmegaConf.save(configs.load("sarl_quickstart", ["rl.capacity=10"]), untrained / "config.yaml")
    methods, notes = lab.load_methods(ENV, ["dwa", "vanilla", "contextual", "orca"], {"contextual": str(empty)})
    assert [m.name for m in methods] == ["dwa", "orca"]
    assert any("vanilla: left out (no run directory given" in n for n in notes)
    assert any("contextual: left out" in n and "config.yaml is missing" in n for n in notes)
    _, notes = lab.load_methods(ENV, ["vanilla"], {"vanilla": str(untrained)})
    assert len(notes) == 1 and "no checkpoint" in notes[0]


def test_reward_model_of_a_run_and_its_checks():
    crowd = CrowdNavEnv(max_humans=5).make_params(collision_penalty=-0.5)
    reward = sr.reward_model(crowd)
    assert set(reward) == set(sr.REWARD_FIELDS)
    assert float(reward["collision_penalty"]) == -0.5  # the run's own value
    assert float(reward["danger_penalty"]) == 0.0 and float(reward["clutter_collision_penalty"]) == -0.25  # site's
    assert float(sr.reward_model(ENV.make_params(danger_penalty=2.0))["danger_penalty"]) == 2.0
    net = value_networks.make_value_network("sarl")
    params = value_networks.init_params(net, jax.random.key(0), 2)
    with pytest.raises(ValueError, match=r"unknown reward field\(s\) \['colision_penalty'\]"):
        sr.sarl_method(ENV, net, params, reward={"colision_penalty": -1.0})
    with pytest.raises(ValueError, match="applies to the site only"):
        sr.sarl_method(CrowdNavEnv(max_humans=5), net, params, reward=reward)
    method = sr.sarl_method(ENV, net, params, "privileged", reward=reward)
    assert method.info["reward"]["collision_penalty"] == -0.5


def test_privileged_lookahead_scores_with_the_methods_reward(setup, monkeypatch):
    """The lab's episode params carry the lab's reward; a SARL method's lookahead sees its own."""
    net = value_networks.make_value_network("sarl")
    params = value_networks.init_params(net, jax.random.key(0), 6)
    method = sr.sarl_method(ENV, net, params, "privileged", reward={"danger_penalty": 3.0, "collision_penalty": -2.0})
    seen = []
    original = site.SiteEnv.lookahead

    def spy(self, state, action, env_params):
        seen.append((float(env_params.danger_penalty), float(env_params.collision_penalty)))
        return original(self, state, action, env_params)

    monkeypatch.setattr(site.SiteEnv, "lookahead", spy)
    case_params = jax.tree.map(lambda a: a[0], setup.params)
    layout = jax.tree.map(lambda a: a[0], setup.layouts)
    task = int(setup.tasks[0])

    def decide(key):  # traced only: the spy reads the (concrete, closed-over) reward fields at trace time
        obs, state = ENV.reset_with_layout(key, layout, case_params, task)
        return method.policy()(key, state, obs, case_params)

    jax.eval_shape(decide, jax.random.key(0))
    assert seen and set(seen) == {(3.0, -2.0)}
    assert float(case_params.danger_penalty) == 0.0


@pytest.mark.slow
def test_cli_lab_job_on_chosen_cases_writes_its_results(tmp_path):
    """``jaxnav eval lab`` end to end through :func:`eval.lab.run_job`: the chosen cases only, the seeds asked for,
    every phase timed, a learned method without a run directory left out with a note."""
    import json

    from jaxnav.cli import main

    out = tmp_path / "lab.json"
    args = ["eval", "lab", "--methods", "dwa", "contextual", "--cases", "s1_wall_installers_send", "--seeds", "2"]
    assert main(args + ["--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert [c["name"] if isinstance(c, dict) else c for c in result["cases"]] == ["s1_wall_installers_send"]
    assert result["seeds_per_case"] == 2 and [m["name"] for m in result["methods"]] == ["dwa"]
    assert any("contextual" in note for note in result["notes"])
    assert {"load_methods_s", "run_lab_s", "imports_s", "total_s"} <= set(result["phases"])


def test_case_sets_draw_other_layouts_and_never_share_episode_keys():
    """The validation and holdout sets draw every case on its own layout key and play episode keys that the lab
    (the test set) never plays; an unknown set is refused by name."""
    layouts = {
        name: np.asarray(jax.random.key_data(jnp.stack([lab.layout_key(c, name) for c in lab.LAB_CASES]))).reshape(
            20, -1
        )
        for name in lab.CASE_SETS
    }
    rows = np.concatenate(list(layouts.values()))
    assert len({tuple(r) for r in rows}) == 20 * len(lab.CASE_SETS)
    episodes = {
        name: np.asarray(jax.random.key_data(lab.lab_keys(0, 3, 4, name)[0])).reshape(12, -1) for name in lab.CASE_SETS
    }
    rows = np.concatenate(list(episodes.values()))
    assert len({tuple(r) for r in rows}) == 12 * len(lab.CASE_SETS)
    with pytest.raises(ValueError, match="unknown case set"):
        lab.get_case_set("dev")
    with pytest.raises(ValueError, match="holdout"):
        lab.lab_keys(0, 1, lab.CASE_STRIDE, "holdout")
