"""Evaluate a trained run (its latest checkpoint) on test episodes, optionally under overrides.

Overrides apply to the run's own ``config.yaml`` (e.g. ``planner.lookahead=constant_velocity`` or
``env.params.num_humans=10``); the network architecture must stay the one that was trained.
"""

from __future__ import annotations

import time
from pathlib import Path

from omegaconf import OmegaConf

import configs
from jaxnav.provenance import provenance
from training import checkpoint
from training.trainer import Trainer


def load_run(run_dir, overrides: list[str] | None = None, step: int | None = None):
    """``(trainer, net_params, step)`` for a run directory written by ``jaxnav train``."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.yaml"
    if not config_path.is_file():
        raise ValueError(f"{run_dir} is not a training run: {config_path} is missing")
    config = configs.apply_overrides(OmegaConf.load(config_path), overrides)
    trainer = Trainer(config)
    template = trainer.checkpoint_template()
    step = checkpoint.latest_step(run_dir) if step is None else step
    state, _ = checkpoint.restore(run_dir, template, step)
    return trainer, state.net_params, step


def evaluate_run(run_dir, overrides=None, episodes: int | None = None, seed: int | None = None, phase: str = "test"):
    trainer, net_params, step = load_run(run_dir, overrides)
    if episodes is not None and episodes <= 0:
        raise ValueError(f"episodes must be > 0, got {episodes}")
    start = time.perf_counter()
    summary = trainer.evaluate(net_params, phase, episodes, seed)
    return {
        "run": str(run_dir),
        "checkpoint_step": step,
        "phase": phase,
        "seed": trainer.config.seed if seed is None else seed,
        "lookahead": trainer.config.planner.lookahead,
        "wall_seconds_incl_compile": time.perf_counter() - start,
        "summary": summary,
        "config": OmegaConf.to_container(trainer.config, resolve=True),
        "provenance": provenance(),
    }
