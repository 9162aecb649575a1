"""The contextual curriculum: a generically pretrained model aligned to the site stage by stage.

A curriculum is an ordered list of stages. Every stage is a full training config (the curriculum's
``base`` merged with the stage's ``overrides``: scenario, worker behaviours and weights, clutter
density, field of view, sensing noise, collision penalty, kinematics, budget, ...), trained by
:func:`training.run.train` into its own run directory ``NN_name/`` (so every stage checkpoint
is an ordinary run that ``jaxnav eval`` and ``jaxnav export`` accept).

* Stage 0 is the generic pretraining (e.g. CrowdNav circle crossing with imitation learning), or is
  replaced by an existing run given as ``pretrained``.
* Every later stage starts from the previous stage's final model, with a fresh replay memory and no
  imitation learning unless its overrides ask for it, and trains with the policy-shift penalty
  ``r - kl.weight * KL(P_previous || P)`` (:mod:`training.shift`), the previous stage's final model
  frozen as the reference.
* After each later stage the shift it caused is measured on validation episodes of that stage: mean
  KL from the reference to the new model and the agreement of their greedy picks.

After every stage ``curves.png`` is redrawn: the finished stages' training curves end to end.

Resuming (``resume=True``) skips finished stages (``results.json`` present), resumes an interrupted
one from its checkpoint and goes on; the result is the same as an uninterrupted run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from jaxnav.provenance import provenance
from training import checkpoint, strict_json
from training.config import structured


@dataclass
class StageSpec:
    name: str = "stage"
    overrides: dict[str, Any] = field(default_factory=dict)  # nested TrainConfig keys for this stage


@dataclass
class CurriculumConfig:
    name: str = "curriculum"
    seed: int = 0
    base: dict[str, Any] = field(default_factory=dict)  # TrainConfig keys shared by every stage
    pretrained: str | None = None  # a run directory that replaces stage 0
    stages: list[StageSpec] = field(default_factory=list)
    shift_episodes: int = 100  # validation episodes of the per-stage policy-shift measurement


def load_curriculum(config: DictConfig | dict) -> DictConfig:
    """Merge ``config`` into the curriculum schema and check it; stage configs are validated too."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(CurriculumConfig), config)
    except Exception as error:
        raise ValueError(f"invalid curriculum config: {error}") from None
    if not merged.stages:
        raise ValueError("a curriculum needs at least one stage")
    names = [stage.name for stage in merged.stages]
    if len(set(names)) != len(names):
        raise ValueError(f"curriculum stage names must be unique, got {names}")
    bad = [name for name in names if not name.replace("_", "").replace("-", "").isalnum()]
    if bad:
        raise ValueError(f"stage names must be letters, digits, '_' or '-' (they name directories), got {bad}")
    if merged.shift_episodes < 0:
        raise ValueError(f"shift_episodes must be >= 0, got {merged.shift_episodes}")
    if merged.pretrained is not None and not (Path(merged.pretrained) / "config.yaml").is_file():
        raise ValueError(f"pretrained={merged.pretrained!r} is not a training run directory (no config.yaml)")
    for index in range(len(merged.stages)):
        stage_config(merged, index)  # raises with the stage named
    return merged


def stage_config(curriculum: DictConfig, index: int) -> DictConfig:
    """The full training config of stage ``index`` (base, then the stage's overrides)."""
    stage = curriculum.stages[index]
    config = OmegaConf.merge(
        OmegaConf.create(OmegaConf.to_container(curriculum.base, resolve=True)),
        OmegaConf.create(OmegaConf.to_container(stage.overrides, resolve=True)),
    )
    config.name = f"{curriculum.name}/{stage.name}"
    config.seed = curriculum.seed
    if index > 0 and OmegaConf.select(stage.overrides, "imitation.episodes") is None:
        config.imitation = OmegaConf.merge(config.get("imitation", {}), {"episodes": 0})
    try:
        return structured(config)
    except ValueError as error:
        raise ValueError(f"curriculum stage {index} ({stage.name!r}): {error}") from None


def stage_dir(out: Path, curriculum: DictConfig, index: int) -> Path:
    return Path(out) / f"{index:02d}_{curriculum.stages[index].name}"


def schedule(curriculum: DictConfig) -> list[dict]:
    """The stage plan: for each stage its name, learner, RL budget (episodes for the episodic learner, env steps for
    the parallel one) and the episode range of an episodic stage in the curriculum's episode count, and the env it
    trains on (what a user checks before launching a long run)."""
    plan, start = [], 0
    for index in range(len(curriculum.stages)):
        config = stage_config(curriculum, index)
        skipped = index == 0 and curriculum.pretrained is not None
        parallel = config.rl.algorithm == "parallel"
        episodes = 0 if skipped or parallel else int(config.rl.episodes)
        plan.append(
            {
                "stage": index,
                "name": curriculum.stages[index].name,
                "scenario": config.env.scenario,
                "algorithm": config.rl.algorithm,
                "rl_env_steps": (0 if skipped else int(config.rl.env_steps)) if parallel else None,
                "first_episode": start,
                "last_episode": start + episodes,
                "imitation_episodes": 0 if skipped else int(config.imitation.episodes),
                "kl_weight": float(config.kl.weight) if index else 0.0,
                "pretrained": curriculum.pretrained if skipped else None,
            }
        )
        start += episodes
    return plan


def final_params(run_dir: Path, trainer):
    """The network parameters of ``run_dir``'s latest checkpoint, restored with ``trainer``'s layout (verified,
    and refused if not finite: a later stage must not start from a diverged model)."""
    template = trainer.checkpoint_template()
    state, _ = checkpoint.restore(run_dir, template)
    return checkpoint.require_finite(state.net_params, f"the final model of {run_dir}")


def check_compatible(reference: DictConfig, config: DictConfig, what: str) -> None:
    """Parameters move between stages only if the value network is the same architecture."""
    for path in ("planner.network", "planner.network_options"):
        a, b = OmegaConf.select(reference, path), OmegaConf.select(config, path)
        a = OmegaConf.to_container(a) if isinstance(a, DictConfig) else a
        b = OmegaConf.to_container(b) if isinstance(b, DictConfig) else b
        if a != b:
            raise ValueError(f"{what}: {path} is {b!r} but the previous model has {a!r}; parameters cannot carry over")


def run_curriculum(config: DictConfig | dict, out_dir, resume: bool = False, progress: bool = True) -> dict:
    """Train every stage in order into ``out_dir``; returns (and writes ``curriculum.json``) the summary."""
    from training.run import train
    from training.trainer import Trainer

    out = Path(out_dir)
    saved = out / "curriculum.yaml"
    if resume:
        if not saved.is_file():
            raise ValueError(f"cannot resume: {saved} does not exist")
        curriculum = load_curriculum(OmegaConf.load(saved))
    else:
        curriculum = load_curriculum(config)
        if saved.exists():
            raise ValueError(f"{out} already holds a curriculum; pass resume=True (--resume) or choose a new directory")
        out.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(curriculum, saved)
    started = time.perf_counter()
    run_provenance = provenance()
    stages, previous, previous_config = [], None, None
    for index, stage in enumerate(curriculum.stages):
        config = stage_config(curriculum, index)
        directory = stage_dir(out, curriculum, index)
        entry = {"stage": index, "name": stage.name, "run_dir": str(directory), "scenario": config.env.scenario}
        if index == 0 and curriculum.pretrained is not None:
            from training.run import load_run

            trainer, previous, _ = load_run(curriculum.pretrained)
            previous_config = trainer.config
            entry.update(run_dir=str(curriculum.pretrained), pretrained=True)
            stages.append(entry)
            continue
        if previous_config is not None:
            check_compatible(previous_config, config, f"curriculum stage {index} ({stage.name!r})")
        trainer = Trainer(config)
        finished = (directory / "results.json").is_file()
        if finished and resume:
            result = json.loads((directory / "results.json").read_text())
        else:
            stage_resume = resume and checkpoint.latest_step(directory) is not None
            result = train(
                config,
                directory,
                resume=stage_resume,
                progress=progress,
                trainer=trainer,
                init_net_params=previous,
                reference_params=previous,
            )
        params = final_params(directory, trainer)
        entry.update(train_seconds=result["train_seconds"], rl_episodes=result["rl_episodes"], test=result["test"])
        if previous is not None and curriculum.shift_episodes:
            entry["shift"] = trainer.policy_shift(params, previous, "val", curriculum.shift_episodes)
        stages.append(entry)
        previous, previous_config = params, config
        _plot_so_far(out, curriculum, stages)
    summary = {
        "name": curriculum.name,
        "seed": curriculum.seed,
        "stages": stages,
        "wall_seconds": time.perf_counter() - started,
        "config": OmegaConf.to_container(curriculum, resolve=True),
        "provenance": run_provenance,
    }
    (out / "curriculum.json").write_text(strict_json.dumps(summary, indent=2))
    return summary


def _plot_so_far(out: Path, curriculum: DictConfig, stages: list[dict]) -> None:
    """``curves.png``: every finished stage's training curves on one axis (redrawn after each stage)."""
    from training.plots import plot_curriculum
    from training.run import MetricsLog

    logs = [
        {"name": entry["name"], "entries": MetricsLog(Path(entry["run_dir"]) / "metrics.jsonl").read()}
        for entry in stages
        if not entry.get("pretrained")
    ]
    try:
        plot_curriculum(logs, Path(out) / "curves.png", title=f"{curriculum.name} (seed {curriculum.seed})")
    except Exception as error:  # a plotting failure must not stop a curriculum
        import warnings

        warnings.warn(f"could not draw {Path(out) / 'curves.png'}: {error!r}", stacklevel=2)


def slim_run(run_dir, destination) -> Path:
    """A copy of ``run_dir`` whose checkpoint holds only the final model (replay memory of one slot):
    kilobytes instead of the memory's tens of megabytes, still loadable by ``jaxnav eval`` / ``export``.
    ``results.json``, ``metrics.jsonl`` and ``curves.png`` are copied along."""
    import shutil

    from training.run import load_run
    from training.trainer import Trainer

    source, destination = Path(run_dir), Path(destination)
    trainer, net_params, step = load_run(source)
    config = OmegaConf.create(OmegaConf.to_container(trainer.config, resolve=True))
    config.rl.capacity = 1
    destination.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(config, destination / "config.yaml")
    slim = Trainer(config)
    checkpoint.save(
        destination, int(step), slim.init_train_state(net_params, slim.empty_memory()), {"slim_copy_of": str(source)}
    )
    for name in ("results.json", "metrics.jsonl", "curves.png"):
        if (source / name).is_file():
            shutil.copy2(source / name, destination / name)
    return destination
