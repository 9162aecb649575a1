"""Tests for the lab over several training seeds (eval/seeds.py, the seed members of eval/lab.py, the report and
CLI parts): a hand-built LabResults, no rollout, no compile."""

import json
import math

import numpy as np
import pytest
import scipy.stats
from omegaconf import OmegaConf

from eval import lab, report, seeds
from eval import site_rollout as sr

SCOPES = ("all", "scenario1", "scenario2")
METRICS = [key for table in ("I", "II") for key, _ in lab.TABLES[table]]
VANILLA = {0: 0.80, 1: 0.85, 2: 0.78, 3: 0.90, 4: 0.83}
CONTEXTUAL = {1: 0.88, 2: 0.86, 3: 0.95, 4: 0.87, 7: 0.99}  # seed 0 missing, seed 7 has no vanilla partner
DWA = 0.70
PROVENANCE = {"commit": "test", "device": "cpu", "jax": "-", "date": "-"}


def _entry(value, kind="rate", n=200):
    return {"value": value, "low": value - 0.05, "high": value + 0.05, "n": n, "kind": kind}


def _summary(base: float) -> dict:
    """Every Table I / II metric of every scope: ``base`` shifted per metric and scope, so all values differ."""
    return {
        scope: {
            key: _entry(base + 0.01 * i - 0.02 * j, "mean" if key == "nav_time" else "rate")
            for i, key in enumerate(METRICS)
        }
        for j, scope in enumerate(SCOPES)
    }


def make_results(vanilla=VANILLA, contextual=CONTEXTUAL) -> lab.LabResults:
    methods = [{"name": "dwa", "label": "DWA", "info": {"planner": "dwa", "group": "dwa"}}]
    summary = {"dwa": _summary(DWA)}
    for group, values in (("vanilla", vanilla), ("contextual", contextual)):
        for seed, value in values.items():
            name = f"{group}_seed{seed}" if len(values) > 1 else group
            label = f"{lab.METHOD_LABELS[group]} (seed {seed})" if len(values) > 1 else lab.METHOD_LABELS[group]
            methods.append({"name": name, "label": label, "info": {"group": group, "seed": seed}})
            summary[name] = _summary(value)
    return lab.LabResults(
        cases=(),
        methods=methods,
        seeds=10,
        seed=0,
        num_steps=100,
        metrics={},
        summary=summary,
        timing={
            m["name"]: {"episodes": 10, "num_steps": 100, "compile_s": 0.0, "run_s": 0.0, "episodes_per_s": 1.0}
            for m in methods
        },
        notes=[],
    )


def _scipy_interval(values):
    values = np.asarray(values, np.float64)
    low, high = scipy.stats.t.interval(0.95, len(values) - 1, loc=values.mean(), scale=scipy.stats.sem(values))
    return values.mean(), low, high


# ------------------------------------------------------------------------------------------------ statistics


def test_groups_follow_the_method_order():
    assert seeds.groups(make_results()) == {
        "dwa": ["dwa"],
        "vanilla": [f"vanilla_seed{k}" for k in VANILLA],
        "contextual": [f"contextual_seed{k}" for k in CONTEXTUAL],
    }
    assert seeds.has_several_seeds(make_results())
    assert not seeds.has_several_seeds(make_results({0: 0.8}, {0: 0.9}))


def test_over_seeds_is_the_student_t_interval_of_the_seed_values():
    results = make_results()
    stats = seeds.over_seeds(results, "all")
    for group, members in (("vanilla", VANILLA), ("contextual", CONTEXTUAL)):
        values = [results.summary[f"{group}_seed{k}"]["all"]["success"]["value"] for k in members]
        mean, low, high = _scipy_interval(values)
        entry = stats[group]["success"]
        assert entry["kind"] == "seeds" and entry["n"] == len(members)
        assert entry["value"] == pytest.approx(mean) and entry["low"] == pytest.approx(low)
        assert entry["high"] == pytest.approx(high)
        assert entry["per_seed"] == pytest.approx(dict(zip(members, values)))
    scenario2 = seeds.over_seeds(results, "scenario2")["vanilla"]["collision"]
    values = [results.summary[f"vanilla_seed{k}"]["scenario2"]["collision"]["value"] for k in VANILLA]
    assert scenario2["value"] == pytest.approx(np.mean(values)) and scenario2["value"] != stats["vanilla"]["collision"]


def test_a_group_of_one_keeps_its_interval_over_episodes():
    results = make_results(vanilla={3: 0.8})
    stats = seeds.over_seeds(results, "all")
    assert stats["dwa"]["success"] == {**results.summary["dwa"]["all"]["success"], "per_seed": {}}
    own = results.summary["vanilla"]["all"]["success"]
    assert stats["vanilla"]["success"] == {**own, "per_seed": {3: own["value"]}}
    assert stats["vanilla"]["success"]["kind"] == "rate" and stats["vanilla"]["success"]["n"] == 200


def test_undefined_seed_values_are_left_out_and_not_counted():
    results = make_results()
    results.summary["vanilla_seed1"]["all"]["nav_time"]["value"] = None
    results.summary["vanilla_seed2"]["all"]["nav_time"]["value"] = math.nan
    entry = seeds.over_seeds(results, "all")["vanilla"]["nav_time"]
    values = [results.summary[f"vanilla_seed{k}"]["all"]["nav_time"]["value"] for k in (0, 3, 4)]
    mean, low, high = _scipy_interval(values)
    assert entry["n"] == 3 and sorted(entry["per_seed"]) == [0, 3, 4]
    assert (entry["value"], entry["low"], entry["high"]) == pytest.approx((mean, low, high))
    for k in (0, 3, 4):  # one finite seed left: its value, no interval
        results.summary[f"vanilla_seed{k}"]["all"]["nav_time"]["value"] = None if k else 25.0
    entry = seeds.over_seeds(results, "all")["vanilla"]["nav_time"]
    assert entry["n"] == 1 and entry["value"] == 25.0 and math.isnan(entry["low"]) and math.isnan(entry["high"])
    line = lab.format_seed_value(entry, 5)
    assert line == "25.00 (n=1)"


def test_paired_differences_pair_by_seed_where_both_have_it():
    results = make_results()
    diff = seeds.paired_differences(results, "contextual", "vanilla", "all", ["success"])["success"]
    common = [1, 2, 3, 4]  # contextual seed 7 has no vanilla partner, vanilla seed 0 no contextual one
    expected = [
        results.summary[f"contextual_seed{k}"]["all"]["success"]["value"]
        - results.summary[f"vanilla_seed{k}"]["all"]["success"]["value"]
        for k in common
    ]
    mean, low, high = _scipy_interval(expected)
    assert diff["paired_on"] == "seed" and diff["n"] == 4 and sorted(diff["per_seed"]) == common
    assert diff["per_seed"] == pytest.approx(dict(zip(common, expected)))
    assert (diff["value"], diff["low"], diff["high"]) == pytest.approx((mean, low, high))
    # unpaired, the means differ: the seed-7 outlier is left out
    assert diff["value"] != pytest.approx(np.mean(list(CONTEXTUAL.values())) - np.mean(list(VANILLA.values())))


def test_paired_differences_against_a_single_member_baseline():
    results = make_results()
    diff = seeds.paired_differences(results, "contextual", "dwa", "scenario1", ["frozen", "nav_time"])
    base = results.summary["dwa"]["scenario1"]["frozen"]["value"]
    values = [results.summary[f"contextual_seed{k}"]["scenario1"]["frozen"]["value"] - base for k in CONTEXTUAL]
    mean, low, high = _scipy_interval(values)
    entry = diff["frozen"]
    assert entry["paired_on"] == "single" and entry["n"] == len(CONTEXTUAL)
    assert (entry["value"], entry["low"], entry["high"]) == pytest.approx((mean, low, high))
    assert set(diff) == {"frozen", "nav_time"}
    results.summary["dwa"]["scenario1"]["frozen"]["value"] = math.nan  # no baseline value: nothing to pair
    assert seeds.paired_differences(results, "contextual", "dwa", "scenario1", ["frozen"])["frozen"]["n"] == 0
    with pytest.raises(ValueError, match="no method group 'ppo'"):
        seeds.paired_differences(results, "ppo", "dwa", "all", ["success"])


# ------------------------------------------------------------------------------------------------ loading


def _run_dir(path, seed):
    path.mkdir()
    OmegaConf.save(OmegaConf.create({"name": "sarl", "seed": seed}), path / "config.yaml")
    return str(path)


def test_run_members_name_each_seed_and_refuse_a_repeated_one(tmp_path):
    a, b, c = (_run_dir(tmp_path / n, s) for n, s in (("a", 3), ("b", 5), ("c", 3)))
    assert lab.run_members("vanilla", None) == []
    assert lab.run_members("vanilla", a) == [(a, "vanilla", None)]
    assert lab.run_members("vanilla", [a]) == [(a, "vanilla", None)]
    assert lab.run_members("vanilla", [a, b]) == [(a, "vanilla_seed3", 3), (b, "vanilla_seed5", 5)]
    with pytest.raises(ValueError, match=rf"vanilla: {a} and {c} were both trained with seed 3"):
        lab.run_members("vanilla", [a, b, c])
    with pytest.raises(ValueError, match=r"contextual: .* both trained with seed 3"):
        lab.load_methods(None, ["contextual"], {"contextual": [a, c]})
    with pytest.raises(ValueError, match="both trained with seed 3"):  # before any case is built or compiled
        lab.run_job(["dwa", "vanilla"], {"vanilla": [a, c]})
    with pytest.raises(ValueError, match="config.yaml is missing"):
        lab.run_members("vanilla", [a, str(tmp_path)])


def test_load_methods_groups_every_method_and_labels_the_seeds(tmp_path, monkeypatch):
    """Several directories: one method per seed (``vanilla_seed<k>``, ``... (seed k)``); one: the usual name; every
    method's ``info["group"]``; a seed without a checkpoint left out with a note."""
    dirs = [_run_dir(tmp_path / f"v{k}", k) for k in (4, 1, 9)]
    single = _run_dir(tmp_path / "c", 2)

    def fake_method_from_run(env, run_dir, name, overrides=None, lookahead=None, plan_params=None):
        seed = lab.run_seed(run_dir)
        if seed == 9:
            raise ValueError(f"{run_dir} has no checkpoint")
        return sr.Method(name, lab.METHOD_LABELS.get(name, name), lambda p: None, (), {"run": run_dir, "seed": seed})

    monkeypatch.setattr(lab, "method_from_run", fake_method_from_run)
    monkeypatch.setattr(sr, "dwa_method", lambda env, plan, label: sr.Method("dwa", label, lambda p: None, ()))
    methods, notes = lab.load_methods(None, ["dwa", "vanilla", "contextual"], {"vanilla": dirs, "contextual": single})
    assert [(m.name, m.label) for m in methods] == [
        ("dwa", "DWA"),
        ("vanilla_seed4", "DWA+SARL (Vanilla) (seed 4)"),
        ("vanilla_seed1", "DWA+SARL (Vanilla) (seed 1)"),
        ("contextual", "DWA+SARL (Contextual)"),
    ]
    assert [m.info.get("group") for m in methods] == ["dwa", "vanilla", "vanilla", "contextual"]
    assert [m.info.get("seed") for m in methods] == [None, 4, 1, 2]
    assert notes == [f"vanilla_seed9: left out ({dirs[2]} has no checkpoint)"]


@pytest.mark.slow
def test_seeds_of_one_architecture_load_into_one_program(tmp_path):
    """Two real run directories (initialised, untrained checkpoints): two methods, one compiled program."""
    import jax

    from tests.test_export_artifact import TINY
    from training import checkpoint
    from training.trainer import Trainer

    dirs = []
    for seed in (0, 1):
        trainer = Trainer({**TINY, "seed": seed})
        out = tmp_path / f"seed{seed}"
        out.mkdir()
        OmegaConf.save(trainer.config, out / "config.yaml")
        state = trainer.init_train_state(trainer.init_net_params(jax.random.key(seed)), trainer.empty_memory())
        checkpoint.save(out, 3, state, {"wall_seconds": 0.0})
        dirs.append(str(out))
    methods, notes = lab.load_methods(lab.make_lab_env(), ["dwa", "vanilla"], {"vanilla": dirs})
    assert notes == [] and [m.name for m in methods] == ["dwa", "vanilla_seed0", "vanilla_seed1"]
    assert [(m.info["group"], m.info.get("seed")) for m in methods] == [("dwa", None), ("vanilla", 0), ("vanilla", 1)]
    assert lab.shared_programs(methods) == [0, 1, 1]


# ------------------------------------------------------------------------------------------------ output


def test_results_payload_adds_statistics_over_seeds():
    payload = report.results_payload(make_results(), PROVENANCE)
    assert set(payload["over_seeds"]) == set(SCOPES) and set(payload["paired"]) == set(SCOPES)
    assert set(payload["over_seeds"]["all"]) == {"dwa", "vanilla", "contextual"}
    assert set(payload["paired"]["all"]) == {"contextual-vanilla", "contextual-dwa", "vanilla-dwa"}
    assert set(payload["paired"]["scenario2"]["vanilla-dwa"]) == set(METRICS)
    entry = payload["over_seeds"]["all"]["vanilla"]["success"]
    assert entry["n"] == 5 and entry["per_seed"] == {str(k): pytest.approx(v + 0.01 * 2) for k, v in VANILLA.items()}
    json.dumps(payload, allow_nan=False)
    single = report.results_payload(make_results({0: 0.8}, {0: 0.9}), PROVENANCE)
    assert "over_seeds" not in single and "paired" not in single  # one run per method: the payload as before


def test_seed_tables_in_markdown():
    results = make_results()
    text = lab.markdown_seed_table(results, "II", "all")
    lines = text.splitlines()
    assert lines[0] == "| Method | Seeds | Success | Collision | Freeze | Time (s) |" and len(lines) == 5
    stats = seeds.over_seeds(results, "all")["vanilla"]["success"]
    assert lines[3].startswith(f"| DWA+SARL (Vanilla) | 5 | {stats['value']:.2f} [{stats['low']:.2f}, ")
    assert lines[2].startswith("| DWA | - | 0.72 [0.67, 0.77] |")
    paired = lab.markdown_paired_table(report.results_payload(results, PROVENANCE)["paired"]["all"])
    assert "| contextual - vanilla |" in paired and "(n=4)" in paired and "(n=5)" in paired


def test_cli_takes_several_run_directories_and_prints_the_tables_over_seeds(tmp_path, monkeypatch, capsys):
    from jaxnav.cli import build_parser, main

    args = build_parser().parse_args(["eval", "lab", "--vanilla", "a", "b", "--contextual", "c", "--ppo", "p"])
    assert (args.vanilla, args.contextual, args.ppo) == (["a", "b"], ["c"], ["p"])
    assert build_parser().parse_args(["eval", "lab"]).vanilla is None

    seen = {}
    results = make_results()
    results.phases = dict(programs=1, compile_workers=1, build_cases_s=0.0, compile_wall_s=0.0, load_methods_s=0.0)

    def run_job(methods, runs, **kwargs):
        seen["runs"] = runs
        return results

    monkeypatch.setattr(lab, "run_job", run_job)
    out = tmp_path / "lab.json"
    assert main(["eval", "lab", "--vanilla", "a", "b", "--contextual", "c", "d", "--out", str(out)]) == 0
    assert seen["runs"] == {"vanilla": ["a", "b"], "contextual": ["c", "d"], "ppo": None}
    printed = capsys.readouterr().out
    assert "Table I over training seeds" in printed and "Table II over training seeds" in printed
    assert "over_seeds" in json.loads(out.read_text())
    results.methods, results.summary = results.methods[:2], {n: results.summary[n] for n in ("dwa", "vanilla_seed0")}
    results.methods[1]["info"]["group"] = "vanilla"
    assert main(["eval", "lab", "--vanilla", "a"]) == 0
    assert "over training seeds" not in capsys.readouterr().out  # one run per method: the tables as before


@pytest.mark.slow
def test_report_writes_the_tables_over_seeds(tmp_path):
    report.write_report(make_results(), tmp_path, provenance=PROVENANCE)
    text = (tmp_path / "report.md").read_text()
    assert "## Over training seeds" in text and "### Table I over seeds (all cases)" in text
    assert "### Table II over seeds (scenario 2: accompany between zones)" in text
    assert "### Paired differences over seeds (all cases)" in text
    assert "over_seeds" in json.loads((tmp_path / "results.json").read_text())


def _sweep_dir(root, variants=None, axes=None, seeds=(0, 1)):
    """A finished sweep's files as `eval lab --sweep` reads them: results.json, runs/run_<i>, 00_generic/seed_N."""
    root.mkdir()
    results, index = [], 0
    for variant in variants or [None]:
        for seed in seeds:
            model = f"runs/run_{index}"
            (root / "runs").mkdir(exist_ok=True)
            _run_dir(root / model, seed)
            results.append({"index": index, "seed": seed, "model": model, **({"variant": variant} if variant else {})})
            index += 1
    (root / "00_generic").mkdir()
    for seed in seeds:
        _run_dir(root / "00_generic" / f"seed_{seed}", seed)
    (root / "results.json").write_text(json.dumps({"results": results, "sweep": {"axes": axes or {}}}))
    return root


def test_a_sweep_gives_the_vanilla_the_contextual_and_the_variant_groups(tmp_path, monkeypatch):
    seeds_only = _sweep_dir(tmp_path / "seeds")
    runs, variants = lab.sweep_runs(seeds_only)
    assert runs["vanilla"] == [str(seeds_only / "00_generic" / f"seed_{k}") for k in (0, 1)]
    assert runs["contextual"] == [str(seeds_only / "runs" / f"run_{i}") for i in (0, 1)] and variants == {}
    ablation = _sweep_dir(tmp_path / "ablation", variants=["contextual", "no_kl"])
    runs, variants = lab.sweep_runs(ablation)
    assert runs["contextual"] == [str(ablation / "runs" / f"run_{i}") for i in (0, 1)]
    assert variants == {"no_kl": [str(ablation / "runs" / f"run_{i}") for i in (2, 3)]}

    def fake_method_from_run(env, run_dir, name, overrides=None, lookahead=None, plan_params=None):
        return sr.Method(name, name, lambda p: None, (), {"run": run_dir, "seed": lab.run_seed(run_dir)})

    monkeypatch.setattr(lab, "method_from_run", fake_method_from_run)
    methods, _ = lab.load_methods(None, ["contextual"], runs, variants=variants)
    assert [(m.name, m.info["group"], m.info["seed"]) for m in methods] == [
        ("contextual_seed0", "contextual", 0),
        ("contextual_seed1", "contextual", 1),
        ("no_kl_seed0", "no_kl", 0),
        ("no_kl_seed1", "no_kl", 1),
    ]
    assert methods[2].label == "DWA+SARL (no_kl) (seed 0)"
    with pytest.raises(ValueError, match="has the name of a lab method"):
        lab.load_methods(None, [], {}, variants={"dwa": runs["contextual"]})


def test_a_sweep_that_cannot_be_read_as_seeds_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no results.json"):
        lab.sweep_runs(tmp_path)
    with pytest.raises(ValueError, match="several runs per seed"):
        lab.sweep_runs(_sweep_dir(tmp_path / "grid", axes={"kl.weight": [0.0, 1.0]}))
    broken = _sweep_dir(tmp_path / "broken")
    import shutil

    shutil.rmtree(broken / "runs" / "run_1")
    with pytest.raises(ValueError, match=r"runs \[1\] have no saved model"):
        lab.sweep_runs(broken)


def test_eval_lab_sweep_passes_its_groups_and_refuses_explicit_runs_beside_it(tmp_path, monkeypatch):
    from jaxnav.cli import main

    ablation = _sweep_dir(tmp_path / "ablation", variants=["contextual", "no_kl"])
    seen = {}
    results = make_results()
    results.phases = dict(programs=1, compile_workers=1, build_cases_s=0.0, compile_wall_s=0.0, load_methods_s=0.0)

    def run_job(methods, runs, **kwargs):
        seen.update(runs=runs, variants=kwargs.get("variants"))
        return results

    monkeypatch.setattr(lab, "run_job", run_job)
    assert main(["eval", "lab", "--methods", "dwa", "vanilla", "contextual", "--sweep", str(ablation)]) == 0
    assert len(seen["runs"]["vanilla"]) == 2 and len(seen["runs"]["contextual"]) == 2
    assert list(seen["variants"]) == ["no_kl"]
    assert main(["eval", "lab", "--sweep", str(ablation), "--vanilla", "x"]) == 2


def _sweep_result(index, seed, variant, success, kl):
    stages = [
        {"stage": 0, "name": "generic", "test": {"success_rate": 0.9 + 0.01 * seed}},
        {"stage": 1, "name": "site", "shift_kl": kl, "agreement": 1.0 - kl},
    ]
    return {
        "index": index,
        "seed": seed,
        "variant": variant,
        "values": {},
        "stages": stages,
        "test": {"success_rate": success, "collision_rate": 0.0},
    }


def test_a_variants_sweep_over_seeds_pairs_each_variant_with_the_reference():
    full = [_sweep_result(i, s, "contextual", 0.8 + 0.02 * s, 0.1) for i, s in enumerate(range(5))]
    no_kl = [_sweep_result(5 + i, s, "no_kl", 0.7 + 0.03 * s, 0.3 + 0.01 * s) for i, s in enumerate([0, 1, 2, 3, 7])]
    summary = seeds.sweep_over_seeds(full + no_kl)
    success = summary["groups"]["contextual"]["success_rate"]
    values = [0.8 + 0.02 * s for s in range(5)]
    low, high = scipy.stats.t.interval(0.95, 4, loc=np.mean(values), scale=scipy.stats.sem(values))
    assert success["n"] == 5 and success["value"] == pytest.approx(np.mean(values))
    assert (success["low"], success["high"]) == pytest.approx((low, high))
    shift = summary["paired"]["no_kl-contextual"]["shift_kl[site]"]
    assert shift["n"] == 4 and shift["per_seed"] == pytest.approx({s: 0.2 + 0.01 * s for s in range(4)})
    assert "success_rate[generic]" in summary["groups"]["no_kl"]
    text = seeds.sweep_markdown(summary)
    assert "| contextual | 5 |" in text and "| no_kl-contextual | 4 |" in text
    # a grid sweep's runs are grouped by their values, not merged per seed
    grid = [{**_sweep_result(i, 0, None, 0.5, 0.1), "values": {"kl.weight": w}} for i, w in enumerate([0.0, 1.0])]
    assert list(seeds.sweep_groups(grid)) == ["kl.weight=0", "kl.weight=1"]
