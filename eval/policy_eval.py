"""Evaluate a trained run (its latest checkpoint) on test episodes, optionally under overrides.

Overrides apply to the run's own ``config.yaml`` (e.g. ``planner.lookahead=constant_velocity`` or
``env.params.num_humans=10``); the network architecture must stay the one that was trained.
"""

from __future__ import annotations

import time

from omegaconf import OmegaConf

from jaxnav.provenance import provenance
from training.run import load_run


def evaluate_run(run_dir, overrides=None, episodes: int | None = None, seed: int | None = None, phase: str = "test"):
    """The run's summary on ``episodes`` episodes of ``phase`` with its config, checkpoint step and provenance."""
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
