"""Curriculum sweeps: a grid or random sample of hyperparameters x seeds, trained as one batch.

Every run of a sweep is the curriculum's fine-tuning stages (1, 2, ...) with its own values of the
swept hyperparameters and its own seed. All runs start from the same stage-0 model: the
``pretrained`` run, or stage 0 trained once with the curriculum's seed (it is generic pretraining;
sweeping it is a plain ``jaxnav train`` job). Per stage, the runs are one batch: the stage's RL
iteration (:meth:`training.trainer.Trainer.rl_iteration`) is ``vmap``-ed over a batch of
:class:`~training.trainer.TrainState` and :class:`~training.trainer.RunHyper` and compiled once, and
the batch is sharded along its run axis over the local devices with :mod:`jax.sharding`, so the same
command uses 1 CPU, 1 GPU or 8 GPUs (runs are padded with copies to a multiple of the devices). Under
``jax.distributed`` (several hosts, :mod:`training.distributed`) each process trains a contiguous
slice of the runs on its own devices and process 0 gathers the results and writes every file.

**Axes** (``axes: {path: values}``), all traced, so they never recompile:

* ``kl.weight``, ``rl.learning_rate``, ``rl.episodes`` / ``rl.env_steps`` (stage length, episodic / parallel
  learner) and ``env.params.<path>``
  (e.g. ``env.params.collision_penalty``, ``env.params.sensor.position_noise_std``) apply to every
  fine-tuning stage; prefix ``stages.<name>.`` to target one stage.
* Stage lengths are traced through masking: a run whose stage is over keeps its state while the
  longest run of the batch finishes the stage.
* Structural values (network, candidate set, scenario, worker counts, sensing on/off, layout
  generation, time step and limit) are static: sweep them as separate sweeps.

``method: grid`` takes the product of the value lists; ``method: random`` draws ``samples``
combinations, each axis from its list or from ``{low, high, log}``; ``method: variants`` runs named
combinations one at a time (``variants: {name: {path: value, ...}}``, ablations: every variant changes only
the paths it names, the others keep the curriculum's values; ``axes`` stays empty). Every combination runs for
each of ``seeds``. ``num_stages`` trains only the curriculum's first stages and ``curriculum_overrides``
(dot-list) edits it; with ``stage0: per_seed`` a one-stage sweep is the seeds' generic models alone. After the last stage every run is evaluated on the final stage's validation episodes
(``val_episodes``, phase ``val``) and on its test episodes (``test_episodes``, phase ``test``); the best
run is the one with the best ``select`` on *validation* (the test set never picks a run: its metrics are
reported, not tuned on). Results: ``results.json`` / ``.csv`` / ``.md`` (one row per run: the selected
metric on validation, then the test metrics), a plot per axis and the best run saved as an ordinary run
directory ``best/`` (its ``results.json`` holds both). A run whose parameters
are not finite after a stage (a diverging learning rate) is marked ``non_finite_params`` in that
stage's record and is never the best; if every run diverged, the results are written and the sweep
raises :class:`training.checkpoint.NonFiniteError`.
"""

from __future__ import annotations

import csv
import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig, ListConfig, OmegaConf

from jaxnav.provenance import provenance
from jaxnav.seeding import episode_keys
from training import checkpoint, strict_json
from training.curriculum import check_compatible, final_params, load_curriculum, stage_config, stage_dir

METHODS = ("grid", "random", "variants")
STAGE0_MODES = ("shared", "per_seed")
STAGE_KEYS = ("kl.weight", "rl.learning_rate", "rl.episodes", "rl.env_steps")
BUDGET_KEYS = ("rl.episodes", "rl.env_steps")  # a stage's length: integers
STATIC_ENV = (
    "layout",
    "layout_pool",
    "time_step",
    "time_limit",
    "num_humans",
    "workers.num_workers",
    "workers.crowd_model",
)


@dataclass
class SweepConfig:
    name: str = "sweep"
    curriculum: Any = None  # a preset name / YAML path, or the curriculum mapping itself
    pretrained: str | None = None  # stage-0 run; else stage 0 is trained once into out/00_<name>
    seeds: list[int] = field(default_factory=lambda: [0])
    method: str = "grid"
    samples: int = 8  # random: combinations drawn
    sample_seed: int = 0  # random: the draw's seed
    axes: dict[str, Any] = field(default_factory=dict)
    variants: dict[str, Any] = field(default_factory=dict)  # variants: {name: {path: value}}, one run each per seed
    stage0: str = "shared"  # shared: one stage-0 model for every run; per_seed: each seed trains its own
    curriculum_overrides: list[str] = field(default_factory=list)  # dot-list overrides of the curriculum
    num_stages: int = 0  # train the curriculum's first num_stages stages (0: all)
    select: str = "success_rate"  # validation metric that picks the best run (prefix "-" to minimise)
    val_episodes: int | None = None  # per run, on the final stage's validation seeds (None: test_episodes)
    test_episodes: int = 100  # per run, on the final stage's test seeds (reported, never selected on)
    devices: int = 0  # local devices the runs are sharded over (0 = all)


# ---------------------------------------------------------------------- config and combinations


def load_sweep(config: DictConfig | dict) -> tuple[DictConfig, DictConfig]:
    """``(sweep, curriculum)``: both merged into their schemas and checked."""
    try:
        sweep = OmegaConf.merge(OmegaConf.structured(SweepConfig), config)
    except Exception as error:
        key = getattr(error, "full_key", None)  # OmegaConf's message, first line, and the field it is about
        raise ValueError(
            f"invalid sweep config{f' field {key}' if key else ''}: {str(error).splitlines()[0]}"
        ) from None
    if sweep.stage0 not in STAGE0_MODES:
        raise ValueError(f"stage0 must be one of {STAGE0_MODES}, got {sweep.stage0!r}")
    if sweep.stage0 == "per_seed" and sweep.pretrained:
        raise ValueError("stage0=per_seed trains stage 0 for every seed; it cannot also start from pretrained")
    if sweep.method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {sweep.method!r}")
    if not sweep.seeds:
        raise ValueError("seeds must list at least one seed")
    if len(set(sweep.seeds)) != len(sweep.seeds):
        raise ValueError(f"seeds must be distinct, got {list(sweep.seeds)}")
    for name in ("samples", "test_episodes", "val_episodes"):
        if name == "val_episodes" and sweep.val_episodes is None:
            sweep.val_episodes = sweep.test_episodes  # the default: as many validation as test episodes
        if sweep[name] < 1:
            raise ValueError(f"sweep field {name} must be a positive integer, got {sweep[name]}")
    if sweep.devices < 0:
        raise ValueError(f"sweep field devices must be >= 0 (0: all local devices), got {sweep.devices}")
    if sweep.curriculum is None:
        raise ValueError("a sweep needs a curriculum (a preset name, a YAML path or an inline mapping)")
    if isinstance(sweep.curriculum, str):
        import configs

        curriculum = configs.load(sweep.curriculum)
    else:
        curriculum = sweep.curriculum
    curriculum = OmegaConf.merge(curriculum, {"pretrained": sweep.pretrained} if sweep.pretrained else {})
    if sweep.curriculum_overrides:
        import configs

        try:
            configs.apply_overrides(curriculum, list(sweep.curriculum_overrides))
        except ValueError as error:
            raise ValueError(f"curriculum_overrides: {error}") from None
    if not 0 <= sweep.num_stages <= len(curriculum.get("stages") or []):
        raise ValueError(
            f"num_stages must be 0 (all) or at most the curriculum's {len(curriculum.get('stages') or [])} stages, "
            f"got {sweep.num_stages}"
        )
    if sweep.num_stages:
        curriculum.stages = curriculum.stages[: sweep.num_stages]
    curriculum = load_curriculum(curriculum)
    if len(curriculum.stages) < 2 and sweep.stage0 != "per_seed":
        raise ValueError(
            "a sweep fine-tunes stages 1..: the curriculum needs at least two stages (or stage0: per_seed, which "
            "trains stage 0 for every seed)"
        )
    if len(curriculum.stages) < 2 and (sweep.axes or sweep.variants):
        raise ValueError("axes and variants apply to fine-tuning stages: a one-stage sweep takes neither")
    for path, values in sweep.axes.items():
        axis_targets(curriculum, path)
        _axis_values(path, values, sweep.method)
    _check_variants(sweep, curriculum)
    return sweep, curriculum


def _check_variants(sweep: DictConfig, curriculum: DictConfig) -> None:
    if sweep.method != "variants":
        if sweep.variants:
            raise ValueError(f"variants are given but method is {sweep.method!r}; set method: variants")
        return
    if sweep.axes:
        raise ValueError("method: variants takes its values from variants; leave axes empty")
    if not sweep.variants:
        raise ValueError("method: variants needs variants: {name: {path: value, ...}} (at least one)")
    for name, values in sweep.variants.items():
        if not str(name).replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"variant names must be letters, digits, '_' or '-', got {name!r}")
        if not isinstance(values, (dict, DictConfig)):
            raise ValueError(f"variant {name!r}: give a mapping {{path: value}}, got {values!r}")
        for path, value in values.items():
            try:
                axis_targets(curriculum, path)
            except ValueError as error:
                raise ValueError(f"variant {name!r}: {error}") from None
            if not _is_number(value):
                raise ValueError(f"variant {name!r}: {path} must be one number, got {value!r}")


def _is_number(value) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return not isinstance(value, bool)


def swept_paths(sweep: DictConfig) -> list[str]:
    """Every path a sweep sets: its axes, or the union of its variants' paths (in first-seen order)."""
    if sweep.method == "variants":
        return list(dict.fromkeys(path for values in sweep.variants.values() for path in values))
    return list(sweep.axes)


def axis_targets(curriculum: DictConfig, path: str) -> list[tuple[int, str]]:
    """The ``(stage index, key)`` pairs a swept path sets; raises for paths that cannot be traced."""
    names = [stage.name for stage in curriculum.stages]
    stages = list(range(1, len(names)))
    key = path
    if path.startswith("stages."):
        _, stage, key = (path.split(".", 2) + ["", ""])[:3]
        index = names.index(stage) if stage in names else (int(stage) if stage.isdigit() else -1)
        if not 1 <= index < len(names):
            raise ValueError(f"sweep axis {path!r}: stage {stage!r} is not a fine-tuning stage of {names[1:]}")
        stages = [index]
    if key in STAGE_KEYS:
        return [(index, key) for index in stages]
    if key.startswith("env.params."):
        env_path = key[len("env.params.") :]
        if any(env_path == s or env_path.startswith(s + ".") for s in STATIC_ENV):
            raise ValueError(
                f"sweep axis {path!r} is structural (it changes shapes, the layout pool or the "
                "episode horizon); sweep it as separate sweeps"
            )
        for index in stages:
            from training.trainer import apply_env_overrides, build_env

            _, params = build_env(stage_config(curriculum, index), pool_phase=None)
            apply_env_overrides(params, {env_path: 0.0})  # raises for an unknown path
        return [(index, key) for index in stages]
    raise ValueError(
        f"cannot sweep {path!r}: sweepable are {STAGE_KEYS} and env.params.<path>, optionally "
        "prefixed by stages.<name>."
    )


def _axis_values(path: str, values, method: str):
    if isinstance(values, (list, ListConfig)):
        if not values:
            raise ValueError(f"sweep axis {path!r} has no values")
        return [float(v) for v in values]
    if method == "random" and isinstance(values, (dict, DictConfig)) and {"low", "high"} <= set(values):
        low, high = float(values["low"]), float(values["high"])
        if not low < high or (values.get("log") and low <= 0):
            raise ValueError(f"sweep axis {path!r}: need low < high (and low > 0 for log), got {dict(values)}")
        return values
    raise ValueError(
        f"sweep axis {path!r}: give a list of values{' or {low, high, log}' if method == 'random' else ''}"
    )


def combinations(sweep: DictConfig) -> list[dict[str, float]]:
    """The hyperparameter combinations (without seeds), in a fixed order."""
    if sweep.method == "variants":
        return [{path: float(v) for path, v in values.items()} for values in sweep.variants.values()]
    axes = {path: _axis_values(path, values, sweep.method) for path, values in sweep.axes.items()}
    if not axes:
        return [{}]
    if sweep.method == "grid":
        return [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]
    rng = np.random.default_rng(sweep.sample_seed)
    drawn = []
    for _ in range(sweep.samples):
        combo = {}
        for path, values in axes.items():
            if isinstance(values, list):
                combo[path] = float(values[rng.integers(len(values))])
            elif values.get("log"):
                combo[path] = float(np.exp(rng.uniform(np.log(values["low"]), np.log(values["high"]))))
            else:
                combo[path] = float(rng.uniform(values["low"], values["high"]))
        drawn.append(combo)
    return drawn


def runs(sweep: DictConfig) -> list[dict]:
    """Every run: ``{"index", "seed", "values"}`` (combinations x seeds), and ``"variant"`` for the variants
    method."""
    names = list(sweep.variants) if sweep.method == "variants" else None
    plan = []
    for i, ((c, combo), seed) in enumerate(itertools.product(enumerate(combinations(sweep)), sweep.seeds)):
        plan.append({"index": i, "seed": int(seed), "values": combo, **({"variant": names[c]} if names else {})})
    return plan


def run_curriculum_config(curriculum: DictConfig, run: dict) -> DictConfig:
    """The curriculum config that trains ``run`` alone (``jaxnav curriculum`` reproduces a sweep run)."""
    config = OmegaConf.create(OmegaConf.to_container(curriculum, resolve=True))
    config.seed = run["seed"]
    for path, value in run["values"].items():
        for index, key in axis_targets(curriculum, path):
            overrides = config.stages[index].overrides
            value_cast = int(round(value)) if key in BUDGET_KEYS else value
            OmegaConf.update(overrides, key, value_cast, force_add=True)
    return config


# ---------------------------------------------------------------------- batched stage training


def _stage_hyper(config: DictConfig, run: dict, targets: dict[str, list[tuple[int, str]]], index: int):
    from training.trainer import RunHyper

    hyper = RunHyper(
        seed=jnp.int32(run["seed"]),
        learning_rate=jnp.float32(config.rl.learning_rate),
        kl_weight=jnp.float32(config.kl.weight),
        env_overrides={},
    )
    from training.trainer import rl_iterations

    budget_key = "rl.env_steps" if config.rl.algorithm == "parallel" else "rl.episodes"
    budget = int(OmegaConf.select(config, budget_key))
    overrides = {}
    for path, value in run["values"].items():
        for stage, key in targets[path]:
            if stage != index:
                continue
            if key == "kl.weight":
                hyper = hyper.replace(kl_weight=jnp.float32(value))
            elif key == "rl.learning_rate":
                hyper = hyper.replace(learning_rate=jnp.float32(value))
            elif key in BUDGET_KEYS:
                if key != budget_key:
                    raise ValueError(
                        f"sweep axis {path!r}: stage {index} is trained by the {config.rl.algorithm} learner, "
                        f"whose length is {budget_key}"
                    )
                budget = int(round(value))
            else:
                overrides[key[len("env.params.") :]] = jnp.float32(value)
    if budget < 1:
        raise ValueError(f"run {run['index']}: stage {index} needs {budget_key} >= 1, got {budget}")
    return hyper.replace(env_overrides=overrides), rl_iterations(config.rl, budget)


def _stage_hypers(config: DictConfig, padded: list, targets: dict, index: int, trainer) -> tuple[list, list]:
    """``(hypers, lengths)`` of every run for stage ``index``: :func:`_stage_hyper`, with the env overrides
    aligned so that the runs stack. A run that leaves a path others override (a variant) gets the stage's
    own value of it."""
    hypers, lengths = zip(*[_stage_hyper(config, run, targets, index) for run in padded])
    paths = list(dict.fromkeys(path for hyper in hypers for path in hyper.env_overrides))
    if all(list(hyper.env_overrides) == paths for hyper in hypers):
        return list(hypers), list(lengths)
    defaults = {path: _env_value(trainer, path) for path in paths}
    aligned = [h.replace(env_overrides={p: h.env_overrides.get(p, defaults[p]) for p in paths}) for h in hypers]
    return aligned, list(lengths)


def _env_value(trainer, path: str):
    """The stage's value of env parameter ``path``, the same in every phase (else a variant cannot leave it)."""
    values = []
    for phase in ("train", "val", "test"):
        node = trainer.phase_params(phase)
        for part in path.split("."):
            node = getattr(node, part)
        values.append(np.asarray(node))
    if values[0].shape != () or any(not np.array_equal(values[0], v) for v in values[1:]):
        raise ValueError(
            f"env.params.{path} is not one number shared by the stage's train, val and test episodes; "
            "give it in every variant"
        )
    return jnp.float32(values[0])


def _stack(trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _run_mesh(devices: int):
    available = jax.local_devices()
    n = len(available) if devices == 0 else devices
    if n > len(available):
        raise ValueError(f"devices={devices} but only {len(available)} local device(s) are visible")
    return jax.sharding.Mesh(np.array(available[:n]), ("runs",)), n


def _batched_iteration(trainer):
    """One RL iteration of every run; runs past their stage length (``active`` False) keep their state."""

    def iteration(ts, reference, hyper, active):
        new, metrics = trainer.rl_iteration(ts, reference, hyper)
        return jax.tree.map(lambda a, b: jnp.where(active, a, b), new, ts), metrics

    return jax.jit(jax.vmap(iteration))


def _batched_greedy(trainer, with_reference: bool):
    """Greedy episodes of every run on shared keys; ``with_reference`` also scores the policy shift."""
    if with_reference:

        def greedy(net_params, hyper, keys, base_params, reference):
            return trainer._greedy_trajectories(net_params, keys, _overridden(base_params, hyper), reference)

        return jax.jit(jax.vmap(greedy, in_axes=(0, 0, None, None, 0)))

    def greedy(net_params, hyper, keys, base_params):
        return trainer._greedy_trajectories(net_params, keys, _overridden(base_params, hyper))

    return jax.jit(jax.vmap(greedy, in_axes=(0, 0, None, None)))


def _overridden(base_params, hyper):
    from training.trainer import apply_env_overrides

    return apply_env_overrides(base_params, hyper.env_overrides)


def run_sweep(
    config: DictConfig | dict | None, out_dir, progress: bool = True, one_by_one: bool = False, resume: bool = False
) -> dict:
    """Train every run of the sweep into ``out_dir``; returns (and writes) the results.

    ``one_by_one=True`` trains the runs sequentially with the unbatched program instead (same
    math; the reference the batched sweep is tested against). After every stage the runs' models and records
    are saved under ``out_dir/progress/`` (orbax, with digests); ``resume=True`` continues a sweep killed
    mid-way with its saved ``sweep.yaml`` (``config`` is ignored) from the last finished stage, to the same
    results as a sweep that never stopped.
    """
    from rich.console import Console

    from training import distributed
    from training.run import MetricsLog, Throughput, _progress, rl_description, train
    from training.trainer import Trainer

    out = Path(out_dir)
    process, processes = jax.process_index(), jax.process_count()
    lead = process == 0  # several processes (jax.distributed): process 0 writes every file
    if resume:
        if processes > 1:
            raise ValueError("a sweep resumes in one process")
        if not (out / "sweep.yaml").is_file():
            raise ValueError(f"cannot resume: {out / 'sweep.yaml'} does not exist")
        config = OmegaConf.load(out / "sweep.yaml")
    sweep, curriculum = load_sweep(config)
    if lead and not resume:
        if (out / PROGRESS).is_dir():
            raise ValueError(f"{out} already holds a sweep; pass resume=True (--resume) or choose a new directory")
        out.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(sweep, out / "sweep.yaml")
    started = time.perf_counter()
    log = MetricsLog(out / "metrics.jsonl")
    if lead and not resume:
        log.path.unlink(missing_ok=True)
    plan = runs(sweep)
    count = len(plan)
    targets = {path: axis_targets(curriculum, path) for path in swept_paths(sweep)}
    # several processes: each trains a contiguous slice of the runs (padded with copies of the last run)
    start, stop, per_process = distributed.process_slice(count, process, processes)
    mine = (plan + [plan[-1]] * (per_process * processes - count))[start:stop]

    mesh, num_devices = _run_mesh(sweep.devices)
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))
    shard = (lambda tree: jax.device_put(tree, sharding)) if not one_by_one else (lambda tree: tree)
    padded = mine + [mine[-1]] * (-len(mine) % num_devices)  # copies fill the last devices; dropped below
    stage_records = [[] for _ in padded]

    saved = _restore_progress(out, curriculum, padded) if resume else None
    done_stage = -1 if saved is None else saved["stage"]
    if saved is not None:
        stage_records = saved["records"]
        _keep_log_until(log, done_stage)
    # stage 0: shared by every run (trained by process 0 alone and broadcast), or one per seed in one batch
    if sweep.stage0 == "per_seed" and done_stage >= 0:
        previous_config = stage_config(curriculum, 0)
    elif sweep.stage0 == "per_seed":
        if processes > 1:
            raise ValueError("stage0=per_seed runs in one process (its stage-0 models are written by that process)")
        config0 = stage_config(curriculum, 0)
        with _progress(progress) as bar:
            by_seed, tests0 = _stage0_per_seed(
                config0, [run["seed"] for run in padded], num_devices, shard, bar, log, curriculum.stages[0].name
            )
        for r, run in enumerate(padded):
            stage_records[r].append({"stage": 0, "name": curriculum.stages[0].name, "test": tests0[run["seed"]]})
        if lead:
            for seed, params in by_seed.items():
                directory = stage_dir(out, curriculum, 0) / f"seed_{seed}"
                _save_model(directory, OmegaConf.merge(config0, {"seed": seed}), params, {"seed": seed}, tests0[seed])
        net_params = _stack([by_seed[run["seed"]] for run in padded])
        previous_config = config0
        if lead:
            _save_progress(out, 0, net_params, stage_records, [])
    elif curriculum.pretrained is not None:
        from training.run import load_run

        stage0, pretrained, _ = load_run(curriculum.pretrained)
        previous_config = stage0.config
    else:
        config0 = stage_config(curriculum, 0)
        directory = stage_dir(out, curriculum, 0)
        stage0 = Trainer(config0)
        if lead:
            if not (directory / "results.json").is_file():
                train(
                    config0,
                    directory,
                    resume=checkpoint.latest_step(directory) is not None,
                    progress=progress,
                    trainer=stage0,
                )
            pretrained = final_params(directory, stage0)
        else:
            pretrained = stage0.init_net_params(jax.random.key(0))  # shapes only: replaced by the broadcast
        pretrained, previous_config = distributed.broadcast_from_first(pretrained), config0
    if (sweep.stage0 == "shared" or curriculum.pretrained is not None) and saved is None:
        net_params = _stack([pretrained] * len(padded))
    stage_seconds = []
    if saved is not None:
        net_params, stage_seconds = saved["net_params"], saved["stage_seconds"]

    with _progress(progress) as bar:
        for index in range(1, len(curriculum.stages)):
            config = stage_config(curriculum, index)
            config.devices = 1  # the runs axis is what gets sharded
            check_compatible(previous_config, config, f"curriculum stage {index}")
            if index <= done_stage:
                previous_config = config
                continue
            trainer = Trainer(config)
            hypers, lengths = _stage_hypers(config, padded, targets, index, trainer)
            reference = net_params
            memory = trainer.empty_memory()
            t0 = time.perf_counter()
            name = curriculum.stages[index].name
            task = bar.add_task(f"stage {index} ({name}), {count} runs", total=max(lengths))
            if one_by_one:
                final = []
                for r in range(len(padded)):
                    params_r = jax.tree.map(lambda a, r=r: a[r], reference)
                    ts = trainer._init_state(params_r, memory, hypers[r])
                    for _ in range(lengths[r]):
                        ts, _ = trainer._rl_iteration(ts, params_r, hypers[r])
                    final.append(ts.net_params)
                    bar.update(task, completed=max(lengths) * (r + 1) / len(padded))
                net_params = _stack(final)
                last_metrics, rate = None, None
            else:
                iteration = _batched_iteration(trainer)
                hyper = shard(_stack(list(hypers)))
                ts = shard(jax.jit(jax.vmap(trainer.init_train_state, in_axes=(0, None, 0)))(reference, memory, hyper))
                lengths_arr = np.array(lengths)
                reference = shard(reference)
                last_metrics = None
                meter = Throughput(0)
                for step in range(max(lengths)):
                    active_runs = step < lengths_arr
                    active = shard(jnp.asarray(active_runs))
                    ts, metrics = iteration(ts, reference, hyper, active)
                    last_metrics = metrics
                    entry = _iteration_entry(index, name, step, metrics, active_runs, ts, meter)
                    if lead:
                        log.write(entry)
                    description = rl_description(entry, f"stage {index} ({name}), {count} runs")
                    bar.update(task, completed=step + 1, description=description)
                net_params = ts.net_params
                rate = meter.summary()
            jax.block_until_ready(net_params)
            stage_seconds.append(time.perf_counter() - t0)
            if lead:
                _plot_sweep_curves(out, curriculum, log)
            finite = finite_runs(net_params)  # a host check once per stage, after the stage's programs
            if curriculum.shift_episodes:
                shifts = _batched_shift(trainer, net_params, reference, hypers, curriculum.shift_episodes, shard)
            else:
                shifts = [None] * len(padded)
            for r in range(len(padded)):
                record = {"stage": index, "name": name, "iterations": int(lengths[r])}
                if rate is not None:
                    record["batch_env_steps_per_second"] = rate  # every run's env steps together
                if shifts[r] is not None:
                    record.update(shifts[r])
                if last_metrics is not None:
                    record["last_train_success"] = float(np.asarray(last_metrics["train_success"])[r])
                if not finite[r]:
                    record["non_finite_params"] = True
                stage_records[r].append(record)
            previous_config = config
            if lead:
                _save_progress(out, index, net_params, stage_records, stage_seconds)
        last = len(curriculum.stages) - 1
        if last == 0 or done_stage >= last:  # no stage trained in this loop: the last stage's trainer
            config = OmegaConf.merge(stage_config(curriculum, last), {"devices": 1})
            trainer = Trainer(config)
            hypers = _stage_hypers(config, padded, targets, last, trainer)[0]
        # the best run is picked on validation episodes; the test episodes are only reported. One compiled
        # greedy program serves both (a second compile only if the episode counts differ)
        greedy = _batched_greedy(trainer, with_reference=False)
        validation = _batched_test(trainer, net_params, hypers, sweep.val_episodes, shard, "val", greedy)
        tests = _batched_test(trainer, net_params, hypers, sweep.test_episodes, shard, "test", greedy)

    local = [
        {**run, "stages": stage_records[r], "validation": validation[r], "test": tests[r]} for r, run in enumerate(mine)
    ]
    # every process's runs and parameters, in run order; the padding copies dropped
    results = [row for part in distributed.allgather_json(local) for row in part][:count]
    net_params = distributed.allgather_runs(jax.tree.map(lambda a: np.asarray(a[: len(mine)]), net_params))
    net_params = jax.tree.map(lambda a: a[:count], net_params)
    seconds = distributed.allgather_json(stage_seconds)
    for result in results:
        result["reproduce"] = OmegaConf.to_container(run_curriculum_config(curriculum, result))["stages"]
    best = _best(results, sweep.select)  # None if every run diverged
    summary = {
        "name": sweep.name,
        "runs": count,
        "devices": num_devices * processes,
        "processes": processes,
        "process": process,
        "batched": not one_by_one,
        "stage_seconds": [max(s[i] for s in seconds) for i in range(len(stage_seconds))],
        "wall_seconds": time.perf_counter() - started,
        "select": sweep.select,
        "selected_on": SELECTED_ON,
        "best_run": None if best is None else best["index"],
        "results": results,
        "sweep": OmegaConf.to_container(sweep, resolve=True),
        "provenance": provenance(),
    }
    if not lead:
        summary["net_params"] = net_params
        return summary
    _save_runs(out, net_params, results, curriculum)
    (out / "results.json").write_text(strict_json.dumps(summary, indent=2, default=float))
    if best is None:
        raise checkpoint.NonFiniteError(
            f"every run of the sweep ended with non-finite parameters (see {out / 'results.json'}): lower the "
            "learning rates swept"
        )
    _save_best(out / "best", net_params, best, curriculum, sweep.select)
    _write_tables(out, results, list(sweep.axes), sweep.select)
    try:
        from training.plots import plot_sweep

        plot_sweep(results, list(sweep.axes), out / "sweep.png", select=sweep.select)
    except Exception as error:  # a plotting failure must not lose a finished sweep
        summary["plot_error"] = repr(error)
    if progress:
        Console().print(sweep_table(results, list(sweep.axes), sweep.select, best["index"]))
    summary["net_params"] = net_params  # in memory only
    return summary


PROGRESS = "progress"
RUNS = "runs"
SELECTED_ON = "validation"  # the result key ``select`` is read from: never "test"


def _save_progress(out: Path, stage: int, net_params, records: list, seconds: list) -> None:
    """The runs' models after ``stage`` and every record so far, as checkpoint step ``stage`` of ``out/progress``."""
    meta = {"stage": stage, "records": records, "stage_seconds": seconds}
    checkpoint.save(out / PROGRESS, stage, {"net_params": jax.tree.map(np.asarray, net_params)}, meta)


def _restore_progress(out: Path, curriculum: DictConfig, padded: list) -> dict | None:
    """The last saved stage of a sweep (``None`` if no stage finished): its stage index, the runs' stacked models,
    the records and the stage times."""
    from training.trainer import Trainer

    step = checkpoint.latest_step(out / PROGRESS)
    if step is None:
        return None
    trainer = Trainer(OmegaConf.merge(stage_config(curriculum, 0), {"devices": 1}))
    one = jax.eval_shape(trainer.init_net_params, jax.random.key(0))
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    template = {
        "net_params": jax.tree.map(
            lambda s: jax.ShapeDtypeStruct((len(padded),) + s.shape, s.dtype, sharding=device), one
        )
    }
    state, meta = checkpoint.restore(out / PROGRESS, template, step)
    return {
        "stage": int(meta["stage"]),
        "net_params": checkpoint.require_finite(state["net_params"], f"the sweep's models after stage {step}"),
        "records": meta["records"],
        "stage_seconds": list(meta["stage_seconds"]),
    }


def _keep_log_until(log, stage: int) -> None:
    """Drop the metrics entries of stages after ``stage`` (a resumed sweep writes them again)."""
    kept = [entry for entry in log.read() if entry.get("stage", 0) <= stage]
    log.path.unlink(missing_ok=True)
    for entry in kept:
        log.write(entry)


def _iteration_entry(index: int, name: str, step: int, metrics, active_runs, ts, meter) -> dict:
    """One batched iteration as a ``metrics.jsonl`` entry: the mean over the runs still training of every
    metric, the env steps of the longest run, and the batch's env steps/s (every run's steps)."""
    metrics = jax.device_get(metrics)
    steps = np.asarray(jax.device_get(ts.env_steps))
    active = np.asarray(active_runs)
    entry = {"phase": "rl", "stage": index, "name": name, "iteration": step + 1, "runs_training": int(active.sum())}
    for key, value in metrics.items():
        value = np.asarray(value, float)[active] if active.any() else np.asarray(value, float)
        entry[key] = float(np.mean(value))
    entry["env_steps"] = int(steps.max())
    entry["episodes"] = int(np.asarray(jax.device_get(ts.episodes)).max())
    entry.update(meter.update(int(steps.sum())))
    return entry


def _plot_sweep_curves(out: Path, curriculum: DictConfig, log) -> None:
    """``curves.png``: the runs' mean training curves, every fine-tuning stage so far end to end."""
    from training.plots import plot_curriculum

    entries = log.read()
    names = [stage.name for stage in curriculum.stages]
    stages = [{"name": n, "entries": [e for e in entries if e.get("name") == n]} for n in names]
    try:
        plot_curriculum(
            [s for s in stages if s["entries"]], out / "curves.png", title=f"{curriculum.name}: mean over the runs"
        )
    except Exception as error:  # a plotting failure must not stop a sweep
        import warnings

        warnings.warn(f"could not draw {out / 'curves.png'}: {error!r}", stacklevel=2)


def _stage0_per_seed(config0: DictConfig, seeds: list[int], num_devices: int, shard, bar, log, name: str):
    """Stage 0 for every distinct seed of ``seeds`` as one batch: imitation learning seed by seed (one trainer, the
    same compiled programs), then the RL iterations vmapped over the seeds. Returns ``({seed: params}, {seed:
    test summary})``."""
    from training.run import Throughput, rl_description
    from training.trainer import Trainer, rl_iterations

    config0 = OmegaConf.merge(config0, {"devices": 1})
    trainer = Trainer(config0)
    distinct = sorted(set(seeds))
    batch = distinct + [distinct[-1]] * (-len(distinct) % num_devices)
    task = bar.add_task(f"stage 0 imitation, {len(distinct)} seeds", total=len(distinct))
    params, memories = [], []
    for index, seed in enumerate(batch):
        if index < len(distinct):
            p, m, _ = trainer.imitation(seed=seed)
            bar.update(task, advance=1)
        params.append(p)
        memories.append(m)
    hypers = [trainer.default_hyper().replace(seed=jnp.int32(seed), kl_weight=jnp.float32(0.0)) for seed in batch]
    hyper = shard(_stack(hypers))
    init = jax.jit(jax.vmap(trainer.init_train_state))
    ts = shard(init(_stack(params), _stack(memories), hyper))
    iteration = _batched_iteration(trainer)
    length = rl_iterations(config0.rl)
    task = bar.add_task(f"stage 0 deep V-learning, {len(distinct)} seeds", total=length)
    active_runs = np.arange(len(batch)) < len(distinct)
    active = shard(jnp.ones(len(batch), bool))
    meter = Throughput(0)
    for step in range(length):
        ts, metrics = iteration(ts, None, hyper, active)
        entry = _iteration_entry(0, name, step, metrics, active_runs, ts, meter)
        log.write(entry)
        description = rl_description(entry, f"stage 0 ({name}), {len(distinct)} seeds")
        bar.update(task, completed=step + 1, description=description)
    finite = finite_runs(ts.net_params)
    if not finite[: len(distinct)].all():
        bad = [seed for seed, ok in zip(distinct, finite) if not ok]
        raise checkpoint.NonFiniteError(f"stage 0 diverged for seed(s) {bad}: lower the stage's rl.learning_rate")
    tests = _batched_test(trainer, ts.net_params, hypers, config0.eval.test_episodes or 100, shard)
    by_seed = {seed: jax.tree.map(lambda a, i=i: np.asarray(a[i]), ts.net_params) for i, seed in enumerate(distinct)}
    return by_seed, {seed: tests[i] for i, seed in enumerate(distinct)}


def _save_model(
    directory: Path, config: DictConfig, params, meta: dict, test: dict, validation: dict | None = None
) -> None:
    """A trained model as a run directory ``jaxnav eval`` / ``export`` load: its config, a checkpoint holding the
    parameters (a replay memory of one slot and, for the parallel learner, one env), and ``results.json`` (with
    the ``validation`` summary beside ``test`` when given)."""
    from training.trainer import Trainer

    config = OmegaConf.merge(config, {"rl": {"capacity": 1, "parallel_envs": 1}})
    _clear(directory)
    OmegaConf.save(config, directory / "config.yaml")
    trainer = Trainer(config)
    params = checkpoint.require_finite(params, f"the model saved to {directory}")
    checkpoint.save(directory, 0, trainer._init_state(params, trainer.empty_memory()), meta)
    summaries = {"validation": validation} if validation is not None else {}
    record = {"config_name": config.name, "seed": int(config.seed), **meta, **summaries, "test": test}
    record["provenance"] = provenance()  # which commit and device made the model
    (directory / "results.json").write_text(strict_json.dumps(record, indent=2))


def _clear(directory: Path) -> None:
    """An empty ``directory`` for a derived model (a sweep writes it whole or again on resume)."""
    import shutil

    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)


def _chunked_greedy(program, trainer, params, hypers, phase, episodes, shard, reference=None):
    keys = episode_keys(trainer.config.seed, phase, episodes)
    base = trainer.phase_params(phase)
    hyper = shard(_stack(list(hypers)))
    if reference is None:
        return program(params, hyper, keys, base)
    return program(params, hyper, keys, base, reference)


def _batched_shift(trainer, params, reference, hypers, episodes, shard):
    trajectory = _chunked_greedy(
        _batched_greedy(trainer, with_reference=True), trainer, params, hypers, "val", episodes, shard, reference
    )
    active = np.asarray(trajectory.active)  # (R, T, E)
    kl, agree = np.asarray(trajectory.shift_kl), np.asarray(trajectory.agreement)
    steps = np.maximum(active.sum(axis=(1, 2)), 1)
    return [
        {
            "shift_kl": float(kl[r].sum() / steps[r]),
            "agreement": float(agree[r].sum() / steps[r]),
            "shift_states": int(active[r].sum()),
        }
        for r in range(active.shape[0])
    ]


def _batched_test(trainer, params, hypers, episodes, shard, phase: str = "test", program=None):
    """Every run's episode summary on ``episodes`` greedy episodes of ``phase`` ("test", or "val" for selection).
    ``program``: a :func:`_batched_greedy` program (without reference) to reuse across phases."""
    from envs.episodes import crowdnav_summary, site_summary
    from training import rollout

    program = _batched_greedy(trainer, with_reference=False) if program is None else program
    trajectory = _chunked_greedy(program, trainer, params, hypers, phase, episodes, shard)
    summaries = []
    for r in range(len(hypers)):
        one = jax.tree.map(lambda a, r=r: a[r], trajectory)
        log = jax.tree.map(np.asarray, rollout.episode_log(one, trainer.gamma_bar))
        env_params = _overridden(trainer.phase_params(phase), hypers[r])
        summaries.append(site_summary(log, env_params) if trainer.site else crowdnav_summary(log, env_params))
    return summaries


def finite_runs(net_params) -> np.ndarray:
    """``(runs,)`` bool: whether every parameter of each run (leading axis of every leaf) is finite."""
    leaves = [np.asarray(leaf) for leaf in jax.tree.leaves(net_params)]
    per_leaf = [np.isfinite(leaf.reshape(leaf.shape[0], -1)).all(axis=1) for leaf in leaves]
    return np.logical_and.reduce(per_leaf)


def _best(results: list[dict], select: str) -> dict | None:
    """The run with the best *validation* ``select`` among those that never diverged (``None`` if none). The test
    metrics play no part: picking on them would tune the sweep on its test set."""
    sign, metric = (-1.0, select[1:]) if select.startswith("-") else (1.0, select)
    metrics = results[0].get(SELECTED_ON)
    if metrics is None:
        raise ValueError(f"select={select!r}: the results carry no {SELECTED_ON} metrics to select on")
    if metric not in metrics:
        raise ValueError(f"select={select!r}: {SELECTED_ON} metrics are {sorted(metrics)}")
    finite = [run for run in results if not any(stage.get("non_finite_params") for stage in run["stages"])]
    if not finite:
        return None

    def score(run):  # a metric that is null or NaN (no episode to average) ranks last
        value = run[SELECTED_ON].get(metric)
        return sign * float(value) if value is not None and math.isfinite(value) else -math.inf

    return max(finite, key=score)


def _final_config(curriculum, run: dict) -> DictConfig:
    """The last stage's config of one run (its swept values and seed applied)."""
    run_config = run_curriculum_config(curriculum, run)
    return stage_config(run_config, len(run_config.stages) - 1)


def _save_runs(out: Path, net_params, results: list[dict], curriculum) -> None:
    """Every run's final model as a run directory ``runs/run_<index>`` (``jaxnav eval`` / ``eval lab`` load it),
    recorded in each result as ``model``; a run with non-finite parameters is recorded, not saved."""
    finite = finite_runs(net_params)
    for run in results:
        if not finite[run["index"]]:
            run["model"] = None
            continue
        params = jax.tree.map(lambda a, i=run["index"]: np.asarray(a[i]), net_params)
        directory = out / RUNS / f"run_{run['index']}"
        meta = {"sweep_run": run["index"], "values": run["values"], "seed": run["seed"]}
        _save_model(directory, _final_config(curriculum, run), params, meta, run["test"], run.get(SELECTED_ON))
        run["model"] = str(directory.relative_to(out))


def _save_best(directory: Path, net_params, best: dict, curriculum, select: str):
    """The best run's final model as a run directory (config.yaml + checkpoint) that ``jaxnav eval`` loads
    (replacing what a killed or finished earlier pass of a resumed sweep left there); its ``results.json`` holds
    the validation summary it was selected on and the test summary."""
    params = jax.tree.map(lambda a: np.asarray(a[best["index"]]), net_params)
    meta = {
        "sweep_run": best["index"],
        "values": best["values"],
        "seed": best["seed"],
        "select": select,
        "selected_on": SELECTED_ON,
    }
    _save_model(directory, _final_config(curriculum, best), params, meta, best["test"], best[SELECTED_ON])


COLUMNS = ("success_rate", "collision_rate", "clutter_collision_rate", "timeout_rate", "nav_time", "danger_frequency")


def _row(run: dict, axes: list[str], select: str = "success_rate") -> dict:
    """One run as a table row: its values, the selected metric on validation (``val_<metric>``), the test metrics
    (unprefixed), then per-stage records."""
    metric = select.lstrip("-")
    row = {"run": run["index"], "seed": run["seed"]}
    if "variant" in run:
        row["variant"] = run["variant"]
    row.update({axis: run["values"].get(axis) for axis in axes})
    row[f"val_{metric}"] = run.get(SELECTED_ON, {}).get(metric)
    row.update({k: run["test"].get(k) for k in COLUMNS if k in run["test"]})
    for record in run["stages"]:
        if record["stage"] == 0 and "test" in record:  # stage0=per_seed: the run's own generic model
            row[f"success_rate[{record['name']}]"] = record["test"].get("success_rate")
            row[f"collision_rate[{record['name']}]"] = record["test"].get("collision_rate")
        if "shift_kl" in record:
            row[f"shift_kl[{record['name']}]"] = record["shift_kl"]
            row[f"agreement[{record['name']}]"] = record["agreement"]
    return row


def _write_tables(out: Path, results: list[dict], axes: list[str], select: str = "success_rate") -> None:
    rows = [_row(run, axes, select) for run in results]
    fields = list(rows[0])
    with (out / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(fields) + " |", "|" + "---|" * len(fields)]
    lines += ["| " + " | ".join(fmt(row[f]) for f in fields) + " |" for row in rows]
    (out / "results.md").write_text("\n".join(lines) + "\n")


def sweep_table(results: list[dict], axes: list[str], select: str, best: int | None = None):
    """The runs as a rich table: ``val_<metric>`` is what picked the best run (marked ``*``), the unprefixed
    metrics are the test episodes'."""
    from rich.table import Table

    rows = [_row(run, axes, select) for run in results]
    chosen = "" if best is None else f"best run {best}* "
    table = Table(
        title=f"sweep: {len(rows)} runs ({chosen}by validation {select}; unprefixed metrics are on test episodes)"
    )
    for name in rows[0]:
        table.add_column(name, justify="right")
    for row in rows:
        cells = [f"{v:.3g}" if isinstance(v, float) else str(v) for v in row.values()]
        if row["run"] == best:
            cells[0] += "*"
        table.add_row(*cells)
    return table
