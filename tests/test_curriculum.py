"""Curriculum, policy-shift penalty and sweeps: the KL term, the stage schedule, a tiny two-stage
curriculum, and a 2 x 2 sweep that matches the same runs trained one by one."""

from __future__ import annotations

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

from training import shift
from training.curriculum import load_curriculum, run_curriculum, schedule, stage_config

TINY = {
    "name": "tiny",
    "seed": 3,
    "shift_episodes": 2,
    "base": {
        "env": {"kinematics": "unicycle"},
        "planner": {
            "candidates": "lattice",
            "lattice_speeds": 2,
            "lattice_omegas": 3,
            "params": {"clutter_margin": 0.05, "worker_horizon": 1.0, "worker_margin": 0.1},
        },
        "imitation": {"demonstrator": "dwa", "episodes": 4, "parallel_envs": 4, "epochs": 1, "batch_size": 8},
        "rl": {
            "episodes": 2,
            "parallel_envs": 2,
            "updates_per_iteration": 2,
            "batch_size": 4,
            "capacity": 600,
            "learning_rate": 0.001,
        },
        "kl": {"weight": 1.0},
        "eval": {"val_episodes": 2, "val_interval": 2, "test_episodes": 2},
    },
    "stages": [
        {
            "name": "generic",
            "overrides": {
                "env": {
                    "scenario": "circle_crossing",
                    "max_workers": 2,
                    "params": {"num_humans": 2, "robot_radius": 0.6},
                }
            },
        },
        {
            "name": "site",
            "overrides": {
                "env": {
                    "scenario": "site",
                    "max_workers": 1,
                    "site": {"num_clutter_entities": 2, "layout_pool": 1, "tasks": ["send", "summon"]},
                    "params": {
                        "time_limit": 5.0,
                        "collision_penalty": -0.5,
                        "workers": {"num_workers": 1},
                        "layout": {
                            "area_size": [16.0, 12.0],
                            "bench_distance_min": 5.0,
                            "bench_distance_max": 6.0,
                            "num_tall": 4,
                            "num_low": 4,
                        },
                    },
                },
                "rl": {"episodes": 4},
            },
        },
    ],
}


# ---------------------------------------------------------------------- the KL term


@pytest.mark.parametrize("mode", shift.MODES)
def test_kl_is_zero_for_identical_models_and_positive_otherwise(mode):
    scores = jnp.array([0.1, 0.5, -0.2, 0.3])
    admissible = jnp.array([True, True, True, False])
    kl, agree = shift.policy_shift(scores, scores, admissible, mode)
    assert float(kl) == 0.0 and bool(agree)
    other = scores.at[2].set(0.9)  # a different model: the third candidate becomes the best
    kl, agree = shift.policy_shift(scores, other, admissible, mode)
    assert float(kl) > 1e-3 and not bool(agree)
    # the inadmissible candidate never matters
    kl_masked, _ = shift.policy_shift(scores, scores.at[3].set(100.0), admissible, mode)
    assert float(kl_masked) == 0.0


def test_plackett_luce_shift_mode_matches_the_formula_and_ignores_a_value_offset():
    scores = jnp.array([0.2, 0.6, 0.4])
    mask = jnp.ones(3, bool)
    p = shift.choice_distribution(scores, mask, "shift", floor=0.1)
    weights = np.array([0.2, 0.6, 0.4]) - 0.2 + 0.1
    np.testing.assert_allclose(np.asarray(p), weights / weights.sum(), rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(shift.choice_distribution(scores - 3.0, mask, "shift", floor=0.1)), np.asarray(p), rtol=1e-5
    )
    p_old, p_new = np.array([0.5, 0.25, 0.25]), np.array([0.25, 0.5, 0.25])
    expected = 0.5 * np.log(2.0) + 0.25 * np.log(0.5)
    assert float(shift.kl_divergence(jnp.asarray(p_old), jnp.asarray(p_new))) == pytest.approx(expected, rel=1e-5)


def test_fewer_than_two_admissible_candidates_have_no_shift():
    one = jnp.array([True, False, False])
    kl, agree = shift.policy_shift(jnp.array([0.0, 1.0, 2.0]), jnp.array([5.0, -1.0, 0.0]), one)
    assert float(kl) == 0.0 and bool(agree)
    none = jnp.zeros(3, bool)
    kl, agree = shift.policy_shift(jnp.array([0.0, 1.0, 2.0]), jnp.array([5.0, -1.0, 0.0]), none)
    assert float(kl) == 0.0 and bool(agree)


def test_bad_kl_mode_is_rejected():
    with pytest.raises(ValueError, match="KL mode"):
        shift.choice_distribution(jnp.zeros(3), jnp.ones(3, bool), "ratio")


# ---------------------------------------------------------------------- the stage schedule


def test_stage_schedule_applies_the_overrides_of_each_stage():
    curriculum = load_curriculum(TINY)
    generic, site = stage_config(curriculum, 0), stage_config(curriculum, 1)
    assert generic.env.scenario == "circle_crossing" and generic.imitation.episodes == 4
    assert site.env.scenario == "site" and site.imitation.episodes == 0  # later stages start from the model
    assert site.env.params.collision_penalty == -0.5 and site.rl.episodes == 4
    assert site.planner.lattice_omegas == 3 and site.seed == 3  # the base reaches every stage
    plan = schedule(curriculum)
    assert [(p["first_episode"], p["last_episode"]) for p in plan] == [(0, 2), (2, 6)]
    assert [p["kl_weight"] for p in plan] == [0.0, 1.0]


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"stages": []}, "at least one stage"),
        ({"stages": [{"name": "a"}, {"name": "a"}]}, "unique"),
        ({"stages": [{"name": "a", "overrides": {"rl": {"episodes": -1}}}]}, "stage 0"),
        ({"stages": [{"name": "a", "overrides": {"kl": {"mode": "ratio"}}}]}, "kl.mode"),
        ({"pretrained": "/nonexistent/run"}, "not a training run"),
    ],
)
def test_bad_curriculum_configs_are_rejected(bad, message):
    config = OmegaConf.merge(OmegaConf.create(TINY), OmegaConf.create(bad)) if "stages" not in bad else {**TINY, **bad}
    with pytest.raises(ValueError, match=message):
        load_curriculum(config)


# ---------------------------------------------------------------------- a tiny curriculum and a sweep


@pytest.fixture(scope="module")
def curriculum_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("curriculum")
    summary = run_curriculum(TINY, out, progress=False)
    return out, summary


@pytest.mark.slow
def test_tiny_two_stage_curriculum_runs(curriculum_run):
    out, summary = curriculum_run
    assert [s["name"] for s in summary["stages"]] == ["generic", "site"]
    site = summary["stages"][1]
    assert 0.0 <= site["shift"]["agreement"] <= 1.0 and site["shift"]["shift_kl"] >= 0.0
    assert site["test"]["episodes"] == 2 and "clutter_collision_rate" in site["test"]
    assert json.loads((out / "curriculum.json").read_text())["stages"][1]["rl_episodes"] == 4
    assert (out / "curves.png").stat().st_size > 10_000  # the whole curriculum's curves
    log = [json.loads(line) for line in (out / "01_site" / "metrics.jsonl").read_text().splitlines()]
    assert any("shift_kl" in entry for entry in log if entry.get("phase") == "rl")
    with pytest.raises(ValueError, match="already holds a curriculum"):
        run_curriculum(TINY, out, progress=False)


@pytest.mark.slow
def test_sweep_matches_the_runs_one_by_one(curriculum_run, tmp_path, monkeypatch):
    from training import sweep as sweep_module
    from training.curriculum import final_params
    from training.sweep import _best, run_sweep
    from training.trainer import Trainer

    out, _ = curriculum_run
    programs = []  # every batched greedy program the sweeps build: validation and test share one compile
    build = sweep_module._batched_greedy

    def recorded(*args, **kwargs):
        programs.append(build(*args, **kwargs))
        return programs[-1]

    monkeypatch.setattr(sweep_module, "_batched_greedy", recorded)
    # no shift measurement here (the curriculum test covers it): two compiled programs fewer per sweep
    sweep = {
        "name": "tiny_sweep",
        "curriculum": {**TINY, "pretrained": None, "shift_episodes": 0},
        "pretrained": str(out / "00_generic"),
        "seeds": [3],
        "axes": {"kl.weight": [0.0, 1.0], "rl.learning_rate": [0.001, 0.004]},
        "test_episodes": 2,
    }
    batched = run_sweep(sweep, tmp_path / "batched", progress=False)
    assert len(programs) == 1 and programs[0]._cache_size() == 1  # val_episodes == test_episodes: one program
    single = run_sweep(sweep, tmp_path / "single", progress=False, one_by_one=True)
    assert batched["runs"] == 4 and len(batched["results"]) == 4
    # every run is scored on the final stage's validation episodes too, and the best is picked on those
    assert all(r["validation"]["episodes"] == r["test"]["episodes"] == 2 for r in batched["results"])
    assert batched["selected_on"] == "validation" and batched["sweep"]["val_episodes"] == 2
    assert batched["best_run"] == _best(batched["results"], "success_rate")["index"]
    saved = json.loads((tmp_path / "batched" / "results.json").read_text())
    assert saved["selected_on"] == "validation" and saved["best_run"] == batched["best_run"]
    best = json.loads((tmp_path / "batched" / "best" / "results.json").read_text())
    assert best["sweep_run"] == batched["best_run"] and best["selected_on"] == "validation"
    assert best["validation"] == saved["results"][best["sweep_run"]]["validation"] and "success_rate" in best["test"]
    header = (tmp_path / "batched" / "results.csv").read_text().splitlines()[0].split(",")
    assert header.index("val_success_rate") < header.index("success_rate")
    combos = [(r["values"]["kl.weight"], r["values"]["rl.learning_rate"]) for r in batched["results"]]
    assert sorted(combos) == sorted([(k, lr) for k in (0.0, 1.0) for lr in (0.001, 0.004)])
    flat = lambda tree: np.concatenate([np.ravel(a) for a in jax.tree.leaves(tree)])  # noqa: E731
    np.testing.assert_allclose(flat(batched["net_params"]), flat(single["net_params"]), rtol=1e-4, atol=1e-6)
    for a, b in zip(batched["results"], single["results"]):
        assert a["test"]["success_rate"] == b["test"]["success_rate"]
        assert a["validation"]["success_rate"] == b["validation"]["success_rate"]
        assert a["stages"][0]["iterations"] == b["stages"][0]["iterations"] == 2
    # the run with the curriculum's own values is the curriculum's stage 1
    same = [i for i, c in enumerate(combos) if c == (1.0, 0.001)][0]
    trainer = Trainer(stage_config(load_curriculum(TINY), 1))
    stage1 = final_params(out / "01_site", trainer)
    one = jax.tree.map(lambda a: a[same], batched["net_params"])
    np.testing.assert_allclose(flat(one), flat(stage1), rtol=1e-4, atol=1e-6)
    # the best run is an ordinary run directory
    for name in ("results.json", "results.csv", "results.md", "sweep.png", "best/config.yaml"):
        assert (tmp_path / "batched" / name).exists(), name
    # named variants, one path each (the others keep the curriculum's values), batched in one program: the
    # variant without changes is the curriculum's stage 1 although another variant overrides an env path (it
    # gets the stage's own value), the kl=0 variant the grid's (kl 0, lr 0.001) run
    del sweep["axes"]
    variants = {"as_is": {}, "no_kl": {"kl.weight": 0.0}, "calm": {"env.params.collision_penalty": -0.1}}
    ablation = run_sweep({**sweep, "method": "variants", "variants": variants}, tmp_path / "variants", progress=False)
    assert [r["variant"] for r in ablation["results"]] == ["as_is", "no_kl", "calm"]
    by_name = {r["variant"]: r["index"] for r in ablation["results"]}
    np.testing.assert_allclose(
        flat(jax.tree.map(lambda a: a[by_name["as_is"]], ablation["net_params"])), flat(stage1), rtol=1e-4, atol=1e-6
    )
    grid_kl0 = [i for i, c in enumerate(combos) if c == (0.0, 0.001)][0]
    np.testing.assert_allclose(
        flat(jax.tree.map(lambda a: a[by_name["no_kl"]], ablation["net_params"])),
        flat(jax.tree.map(lambda a: a[grid_kl0], batched["net_params"])),
        rtol=1e-4,
        atol=1e-6,
    )
    saved = json.loads((tmp_path / "variants" / "results.json").read_text())
    assert [r["variant"] for r in saved["results"]] == ["as_is", "no_kl", "calm"]
    assert (tmp_path / "variants" / "results.csv").read_text().splitlines()[0].split(",")[:3] == [
        "run",
        "seed",
        "variant",
    ]
    assert all((tmp_path / "variants" / r["model"] / "config.yaml").is_file() for r in saved["results"])


def _result(index, validation, test, diverged=False):
    """A hand-made sweep result: only what selection and the tables read."""
    stages = [{"stage": 1, "name": "site", **({"non_finite_params": True} if diverged else {})}]
    values = {"kl.weight": float(index)}
    return {"index": index, "seed": 0, "values": values, "stages": stages, "validation": validation, "test": test}


def test_a_sweep_selects_its_best_run_on_validation_never_on_test():
    """Validation and test disagree: the best run is the validation's best (picking on test would tune on it)."""
    from training.sweep import _best

    results = [
        _result(0, {"success_rate": 0.9, "collision_rate": 0.3}, {"success_rate": 0.1, "collision_rate": 0.0}),
        _result(1, {"success_rate": 0.2, "collision_rate": 0.0}, {"success_rate": 1.0, "collision_rate": 0.5}),
        _result(2, {"success_rate": 0.5, "collision_rate": 0.1}, {"success_rate": 0.6, "collision_rate": 0.2}),
    ]
    assert _best(results, "success_rate")["index"] == 0  # on test it would be run 1
    assert _best(results, "-collision_rate")["index"] == 1  # on test it would be run 0
    diverged = [_result(0, {"success_rate": 1.0}, {"success_rate": 0.0}, diverged=True), *results[1:]]
    assert _best(diverged, "success_rate")["index"] == 2
    nan = [_result(0, {"success_rate": float("nan")}, {"success_rate": 1.0}), results[1]]
    assert _best(nan, "success_rate")["index"] == 1  # no validation value ranks last, whatever the test says
    with pytest.raises(ValueError, match=r"select='nav_tme': validation metrics are \['collision_rate', 'succ"):
        _best(results, "nav_tme")
    with pytest.raises(ValueError, match="no validation metrics"):
        _best([{k: v for k, v in results[0].items() if k != "validation"}], "success_rate")


def test_sweep_tables_show_the_selected_metric_on_validation_beside_the_test_metrics(tmp_path):
    from rich.console import Console

    from training.sweep import _write_tables, sweep_table

    results = [
        _result(0, {"collision_rate": 0.25}, {"success_rate": 0.5, "collision_rate": 0.125}),
        _result(1, {"collision_rate": 0.5}, {"success_rate": 0.75, "collision_rate": 0.0}),
    ]
    _write_tables(tmp_path, results, ["kl.weight"], "-collision_rate")
    lines = (tmp_path / "results.csv").read_text().splitlines()
    assert lines[0] == "run,seed,kl.weight,val_collision_rate,success_rate,collision_rate"
    assert lines[1] == "0,0,0.0,0.25,0.5,0.125"
    assert "val_collision_rate" in (tmp_path / "results.md").read_text()
    console = Console(width=200, record=True)
    console.print(sweep_table(results, ["kl.weight"], "-collision_rate", best=0))
    text = console.export_text()
    assert "best run 0* by validation -collision_rate" in text and "val_collision_rate" in text and "0*" in text


@pytest.mark.parametrize(
    "extra, expected",
    [
        ({}, (2, 2)),  # val_episodes defaults to test_episodes
        ({"val_episodes": 5}, (5, 2)),
        ({"val_episodes": None}, (2, 2)),
        ({"val_episodes": 0}, "sweep field val_episodes must be a positive integer, got 0"),
        ({"val_episodes": -3}, "sweep field val_episodes must be a positive integer, got -3"),
        ({"val_episodes": "many"}, "invalid sweep config field val_episodes: Value 'many'"),
        ({"val_episodes": 2.5}, "invalid sweep config field val_episodes: Value '2.5'"),
        ({"test_episodes": 0}, "sweep field test_episodes must be a positive integer, got 0"),
    ],
)
def test_sweep_val_episodes_default_to_test_episodes_and_are_checked(extra, expected):
    from training.sweep import load_sweep

    config = {"curriculum": {**TINY, "shift_episodes": 0}, "test_episodes": 2, **extra}
    if isinstance(expected, str):
        with pytest.raises(ValueError, match=re.escape(expected)):
            load_sweep(config)
        return
    sweep, _ = load_sweep(config)
    assert (sweep.val_episodes, sweep.test_episodes) == expected


@pytest.mark.parametrize("name", ["curriculum_quick", "curriculum_cpu", "curriculum_site"])
def test_curriculum_presets_validate(name):
    """Every shipped curriculum preset merges into the schema and each stage is a valid training config."""
    import configs
    from training.config import structured

    curriculum = load_curriculum(configs.load(name))
    assert curriculum.name == name
    for index in range(len(curriculum.stages)):
        config = structured(stage_config(curriculum, index))
        assert config.rl.episodes >= 1
    assert curriculum.stages[0].overrides.env.scenario == "circle_crossing"


def test_overrides_reach_list_items_and_bad_ones_are_named():
    """``configs.load`` overrides address a stage by index; one that does not fit names itself."""
    import configs

    curriculum = configs.load("curriculum_cpu", ["stages.1.overrides.env.params.accompany_goal_lead=0.5", "seed=3"])
    assert curriculum.stages[1].overrides.env.params.accompany_goal_lead == 0.5 and curriculum.seed == 3
    assert curriculum.stages[1].overrides.env.params.time_limit == 40.0  # the stage's other overrides stay
    with pytest.raises(ValueError, match=r"override 'stages\.7\.rl\.episodes=5' does not fit the config"):
        configs.load("curriculum_cpu", ["stages.7.rl.episodes=5"])
    with pytest.raises(ValueError, match="overrides must look like key.path=value"):
        configs.load("curriculum_cpu", ["seed"])


@pytest.mark.parametrize("index", [0, 1])
def test_observation_shape_matches_a_featurized_reset(index):
    """The replay memory's shapes come from the network input on placeholder agents (no env reset traced);
    they must equal what the env's featurized observations have."""
    from training.trainer import Trainer

    trainer = Trainer(stage_config(load_curriculum(OmegaConf.create(TINY)), index))
    probe = jax.eval_shape(
        lambda key: trainer.featurize(trainer.env.reset(key, trainer.base_env_params)[1]), jax.random.key(0)
    )
    assert trainer.observation_shape() == tuple(probe[0].shape)
    assert trainer.empty_memory().state.shape[1:] == probe[0].shape


# ---------------------------------------------------------------------- named variants (ablations)


def test_variants_are_named_runs_that_change_only_their_paths():
    from training.sweep import load_sweep, runs, swept_paths

    config = {
        "name": "ablate",
        "curriculum": TINY,
        "seeds": [0, 1],
        "method": "variants",
        "variants": {"full": {}, "no_kl": {"kl.weight": 0.0}, "calm": {"env.params.collision_penalty": -0.1}},
    }
    sweep, _ = load_sweep(config)
    plan = runs(sweep)
    assert [(r["variant"], r["seed"]) for r in plan] == [
        ("full", 0),
        ("full", 1),
        ("no_kl", 0),
        ("no_kl", 1),
        ("calm", 0),
        ("calm", 1),
    ]
    assert plan[0]["values"] == {} and plan[4]["values"] == {"env.params.collision_penalty": -0.1}
    assert swept_paths(sweep) == ["kl.weight", "env.params.collision_penalty"]


@pytest.mark.parametrize(
    "change, message",
    [
        ({"variants": {}}, "needs variants"),
        ({"variants": {"a": {"kl.weight": [0.0, 1.0]}}}, "must be one number"),
        ({"variants": {"a": {"kl.weight": "high"}}}, "must be one number"),
        ({"variants": {"a b": {}}}, "letters, digits"),
        ({"variants": {"a": {"env.params.nope": 1.0}}}, "variant 'a': unknown env parameter 'nope'"),
        ({"variants": {"a": {}}, "axes": {"kl.weight": [0.0]}}, "leave axes empty"),
        ({"method": "grid", "variants": {"a": {}}}, "set method: variants"),
    ],
)
def test_bad_variants_are_refused_naming_the_problem(change, message):
    from training.sweep import load_sweep

    config = {"name": "ablate", "curriculum": TINY, "method": "variants", **change}
    with pytest.raises(ValueError, match=re.escape(message)):
        load_sweep(config)


def test_a_variant_that_leaves_an_env_path_gets_the_stage_value():
    from training.sweep import _stage_hypers, load_sweep, runs, swept_paths
    from training.trainer import Trainer

    config = {
        "name": "ablate",
        "curriculum": TINY,
        "method": "variants",
        "variants": {"full": {}, "calm": {"env.params.collision_penalty": -0.1}},
    }
    sweep, curriculum = load_sweep(config)
    from training.sweep import axis_targets

    targets = {path: axis_targets(curriculum, path) for path in swept_paths(sweep)}
    stage = stage_config(curriculum, 1)
    hypers, lengths = _stage_hypers(stage, runs(sweep), targets, 1, Trainer(stage))
    assert [float(h.env_overrides["collision_penalty"]) for h in hypers] == pytest.approx([-0.5, -0.1])
    assert lengths[0] == lengths[1]


@pytest.mark.parametrize(
    "name, stages",
    [
        ("sweep_seeds", 5),
        ("sweep_site", 5),
        ("sweep_evidence", 5),
        ("sweep_vanilla_budget", 1),
        ("sweep_local_goal", 2),
    ],
)
def test_shipped_sweep_presets_load(name, stages):
    import configs
    from training.sweep import load_sweep, runs

    sweep, curriculum = load_sweep(configs.load(name))
    assert len(runs(sweep)) >= len(sweep.seeds) and len(curriculum.stages) == stages
    if name == "sweep_vanilla_budget":  # the generic stage for the contextual curriculum's whole RL budget
        full = load_sweep(configs.load("sweep_seeds"))[1]
        budget = sum(stage_config(full, i).rl.env_steps for i in range(len(full.stages)))
        assert stage_config(curriculum, 0).rl.env_steps == budget


@pytest.mark.parametrize(
    "change, message",
    [
        ({"num_stages": 1}, "needs at least two stages"),
        ({"num_stages": 3}, "at most the curriculum's 2 stages"),
        ({"num_stages": 1, "stage0": "per_seed", "axes": {"kl.weight": [0.0]}}, "a one-stage sweep takes neither"),
        ({"curriculum_overrides": ["nope"]}, "curriculum_overrides: overrides must look like"),
        ({"curriculum_overrides": ["stages.9.overrides.rl.env_steps=1"]}, "curriculum_overrides: override"),
    ],
)
def test_bad_stage_selections_are_refused(change, message):
    from training.sweep import load_sweep

    with pytest.raises(ValueError, match=re.escape(message)):
        load_sweep({"name": "x", "curriculum": TINY, **change})
