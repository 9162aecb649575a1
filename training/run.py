"""The training driver: IL then RL with validation, metrics log, checkpoints, curves and a final test.

A run directory holds ``config.yaml`` (the merged config), ``metrics.jsonl`` (one JSON object per IL
summary, RL iteration and validation), ``checkpoints/`` (orbax; the whole :class:`TrainState`,
replay memory included, so a resumed run continues bit-for-bit), ``curves.png`` and ``results.json``
(test metrics with config, seed, commit and device). :func:`load_run` restores a run from its directory.

Every JSON file is strict (:mod:`training.strict_json`: non-finite numbers written as ``null``). A run that
diverges stops: a non-finite imitation or RL loss, or non-finite parameters at a checkpoint, at the end or in
a restored checkpoint, is a :class:`training.checkpoint.NonFiniteError` naming the stage and iteration (the
diverged RL iteration's entry is still logged, its nulled keys listed under ``non_finite``). The checks run
where the host already reads the values (logging, checkpoints), never inside the jitted programs.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax
from omegaconf import DictConfig, OmegaConf

import configs
from jaxnav.provenance import provenance
from training import checkpoint, strict_json
from training import trainer as trainer_module
from training.trainer import Trainer


class MetricsLog:
    """Append-only JSONL metrics; on resume, entries past the restored point are dropped."""

    def __init__(self, path: Path):
        self.path = path

    def truncate_after(self, iteration: int) -> None:
        """Keep the imitation entry and the RL entries up to ``iteration`` (a restored checkpoint's)."""
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            if not line.strip():
                continue
            entry = json.loads(line)  # a log written before strict JSON may hold NaN tokens: rewritten below
            phase = entry.get("phase")
            if phase == "il" or (phase == "rl" and entry.get("iteration", 0) <= iteration):
                kept.append(json.dumps(strict_json.entry(entry), allow_nan=False))
        self.path.write_text("".join(line + "\n" for line in kept))

    def write(self, entry: dict) -> None:
        """Append ``entry`` as strict JSON (non-finite numbers as ``null``, listed under ``non_finite``)."""
        with self.path.open("a") as handle:
            handle.write(json.dumps(strict_json.entry(entry), allow_nan=False) + "\n")

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]


def _progress(enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
    )


def train(
    config: DictConfig | dict | None,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    stop_after_iterations: int | None = None,
    trainer: Trainer | None = None,
    init_net_params=None,
    reference_params=None,
) -> dict:
    """Train (or resume) into ``out_dir``; returns the results dict (also written to ``results.json``).

    ``stop_after_iterations`` stops early after that many RL iterations of this call, having
    checkpointed, to simulate an interrupted run (used by the tests). ``trainer`` reuses an existing
    :class:`Trainer` (and its compiled programs); its config must be the run's. ``init_net_params``
    starts from a given model instead of a fresh one (a curriculum stage); ``reference_params`` is
    the frozen model of the policy-shift penalty (``kl`` section), also logged as ``shift_kl``.
    """
    out = Path(out_dir)
    config_path = out / "config.yaml"
    if resume:
        if not config_path.exists():
            raise ValueError(f"cannot resume: {config_path} does not exist")
        saved = OmegaConf.load(config_path)
        if trainer is None:
            trainer = Trainer(saved)
        elif OmegaConf.to_container(trainer.config) != OmegaConf.to_container(saved):
            raise ValueError(f"the given trainer's config differs from {config_path}")
    else:
        trainer = trainer if trainer is not None else Trainer(config)  # validates the config before out_dir exists
        if checkpoint.latest_step(out) is not None:
            raise ValueError(f"{out} already holds checkpoints; pass resume=True (--resume) or choose a new directory")
        out.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(trainer.config, config_path)
    cfg = trainer.config
    log = MetricsLog(out / "metrics.jsonl")
    started = time.perf_counter()
    run_provenance = provenance()  # taken at the start: the code that trained, not whatever is checked out later
    rl_iterations = trainer_module.rl_iterations(cfg.rl)
    val_every = max(1, cfg.eval.val_interval // trainer_module.iteration_size(cfg.rl))

    with _progress(progress) as bar:
        ts = None
        if resume and checkpoint.latest_step(out) is not None:
            template = trainer.checkpoint_template()
            ts, meta = checkpoint.restore(out, template)
            require_finite_state(ts, f"cannot resume: checkpoint step {int(ts.iteration)} under {out}")
            log.truncate_after(int(ts.iteration))
            elapsed_before = float(meta.get("wall_seconds", 0.0))
        else:
            log.path.unlink(missing_ok=True)
            elapsed_before = 0.0
            net_params, memory, il_stats = trainer.imitation(progress=bar, init_net_params=init_net_params)
            il_entry = {"phase": "il", **il_stats, "wall_seconds": time.perf_counter() - started}
            if cfg.imitation.episodes and cfg.eval.val_episodes:
                il_entry.update(
                    {f"val_{k}": v for k, v in trainer.evaluate(net_params, "val", cfg.eval.val_episodes).items()}
                )
            log.write(il_entry)
            ts = trainer._init_state(net_params, memory)
            checkpoint.save(out, 0, ts, {"wall_seconds": time.perf_counter() - started})

        done_iterations = int(ts.iteration)
        task = bar.add_task("deep V-learning", total=rl_iterations, completed=done_iterations)
        this_call = 0
        meter = Throughput(int(ts.env_steps))
        while int(ts.iteration) < rl_iterations:
            ts, metrics = trainer._rl_iteration(ts, reference_params)
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            iteration = int(ts.iteration)
            wall = elapsed_before + time.perf_counter() - started
            entry = {
                "phase": "rl",
                "iteration": iteration,
                "episodes": int(ts.episodes),
                "env_steps": int(ts.env_steps),
                **metrics,
                **meter.update(int(ts.env_steps)),
                "wall_seconds": wall,
            }
            if cfg.rl.updates_per_iteration and not math.isfinite(metrics["loss"]):
                log.write(entry)
                raise checkpoint.NonFiniteError(
                    f"RL diverged at iteration {iteration} of {rl_iterations} (episodes {int(ts.episodes)}): the "
                    f"loss is {metrics['loss']}; the last checkpoint before it is kept, but resuming repeats the "
                    f"divergence: lower rl.learning_rate (now {cfg.rl.learning_rate})"
                )
            if iteration % val_every == 0 or iteration == rl_iterations:
                val = trainer.evaluate(ts.net_params, "val", cfg.eval.val_episodes) if cfg.eval.val_episodes else {}
                entry.update({f"val_{k}": v for k, v in val.items()})
                meter.skip()
            log.write(entry)
            bar.update(task, completed=iteration, description=rl_description(entry))
            this_call += 1
            stopping = stop_after_iterations is not None and this_call >= stop_after_iterations
            if iteration % cfg.checkpoint_interval == 0 or iteration == rl_iterations or stopping:
                require_finite_state(ts, f"RL diverged by iteration {iteration} of {rl_iterations}")
                checkpoint.save(out, iteration, ts, {"wall_seconds": wall})
                meter.skip()
            if stopping:
                return {"stopped_at_iteration": iteration}

        train_seconds = elapsed_before + time.perf_counter() - started
        require_finite_state(ts, "the trained state at the end of the run")
        test = trainer.evaluate(ts.net_params, "test", cfg.eval.test_episodes) if cfg.eval.test_episodes else {}

    results = {
        "config_name": cfg.name,
        "seed": cfg.seed,
        "train_seconds": train_seconds,
        "rl_episodes": int(ts.episodes),
        "rl_env_steps": int(ts.env_steps),
        "rl_env_steps_per_second": meter.summary(),
        "test": test,
        "config": OmegaConf.to_container(cfg, resolve=True),
        "provenance": run_provenance,
    }
    (out / "results.json").write_text(strict_json.dumps(results, indent=2))
    log.write({"phase": "test", "episodes": int(ts.episodes), **test})
    try:
        from training.plots import plot_curves

        plot_curves(log.read(), out / "curves.png", title=f"{cfg.name} (seed {cfg.seed})")
    except Exception as error:  # a plotting failure must not lose a finished run
        results["plot_error"] = repr(error)
    return results


class Throughput:
    """Env steps per second inside training, measured on the host between RL iterations (each iteration's
    metrics are read back, so the time between two reads is the iteration's device time plus the loop's).
    The first iteration of a call includes its compilation: it is reported apart (``first_iteration_seconds``)
    and left out of the steady rate, as are validations and checkpoint saves (:meth:`skip`)."""

    def __init__(self, env_steps: int):
        self.last_steps, self.last_time = env_steps, time.perf_counter()
        self.first_seconds = None
        self.steady_steps, self.steady_seconds = 0, 0.0

    def update(self, env_steps: int) -> dict:
        now = time.perf_counter()
        steps, seconds = env_steps - self.last_steps, now - self.last_time
        self.last_steps, self.last_time = env_steps, now
        if self.first_seconds is None:
            self.first_seconds = seconds
            return {"first_iteration_seconds": seconds}
        self.steady_steps += steps
        self.steady_seconds += seconds
        return {"env_steps_per_second": steps / seconds if seconds > 0 else None}

    def skip(self) -> None:
        """Leave the time since the last update out (a checkpoint save, a validation): the rate is the iterations'."""
        self.last_time = time.perf_counter()

    def summary(self) -> float | None:
        """Steady env steps/s of this call (``None`` with fewer than two iterations)."""
        return self.steady_steps / self.steady_seconds if self.steady_seconds > 0 else None


def rl_description(entry: dict, label: str = "deep V-learning") -> str:
    """The progress bar's line for an RL iteration: ``label``, then training outcomes, KL (curriculum), steps/s,
    validation."""
    parts = [f"success {entry['train_success']:.2f}", f"collision {entry['train_collision']:.2f}"]
    if "shift_kl" in entry:
        parts.append(f"KL {entry['shift_kl']:.3g}")
    if entry.get("env_steps_per_second"):
        parts.append(f"{entry['env_steps_per_second'] / 1e3:,.0f}k steps/s")
    if "val_success_rate" in entry:
        parts.append(f"val success {entry['val_success_rate']:.2f}")
    return f"{label} (" + ", ".join(parts) + ")"


def load_run(run_dir, overrides: list[str] | None = None, step: int | None = None):
    """``(trainer, net_params, step)`` for a run directory written by :func:`train` (``step``: default the latest).

    ``overrides`` apply to the run's own ``config.yaml`` (e.g. ``planner.lookahead=constant_velocity``); the
    network architecture must stay the one that was trained.
    """
    run_dir = Path(run_dir)
    config_path = run_dir / "config.yaml"
    if not config_path.is_file():
        raise ValueError(f"{run_dir} is not a training run: {config_path} is missing")
    config = configs.apply_overrides(OmegaConf.load(config_path), overrides)
    trainer = Trainer(config)
    template = trainer.checkpoint_template()
    step = checkpoint.latest_step(run_dir) if step is None else step
    state, _ = checkpoint.restore(run_dir, template, step)
    checkpoint.require_finite(state.net_params, f"checkpoint step {step} under {run_dir}: network parameters")
    return trainer, state.net_params, step


def require_finite_state(ts, what: str) -> None:
    """:func:`training.checkpoint.require_finite` over what a run learns from: the network, the target network,
    the optimiser state and the replay memory's value targets (the memory's inputs are not checked)."""
    for name, tree in (
        ("network parameters", ts.net_params),
        ("target network parameters", ts.target_params),
        ("optimiser state", ts.opt_state),
        ("replay memory value targets", ts.memory.value),
    ):
        checkpoint.require_finite(tree, f"{what}: {name}")
