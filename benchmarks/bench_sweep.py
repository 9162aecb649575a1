"""Time one curriculum stage's RL iteration alone and vmapped over a batch of runs; prints a table, writes JSON.

    python benchmarks/bench_sweep.py curriculum_site --stage carpentry [sensing ...] --runs 1 8 64 [--iterations 3]
        [--json sweep_stages.json]

Each row: the jitted, ``vmap``-ed iteration of ``R`` runs (each with its own seed and KL weight), compile
time (with the first iteration), then the best of ``--iterations`` timed iterations; ``runs/s`` = R / iteration time, and the
projected wall time of that stage (its ``rl.episodes`` or, for the parallel learner, ``rl.env_steps``) for the batch. This is what a sweep spends per
stage (:mod:`training.sweep`); evaluation and stage 0 come on top.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import configs  # noqa: E402
from jaxnav.cli import enable_compilation_cache  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402
from training.curriculum import load_curriculum, stage_config  # noqa: E402
from training.sweep import _stack  # noqa: E402
from training.trainer import Trainer, rl_iterations  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="curriculum preset or YAML")
    parser.add_argument("--stage", nargs="+", default=None, help="stage name(s), timed in order (default: the last)")
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 8, 64])
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    enable_compilation_cache()  # as `jaxnav sweep`: a stage whose program equals an earlier one's reuses it
    curriculum = load_curriculum(configs.load(args.config))
    names = [s.name for s in curriculum.stages]
    chosen = [names[-1]] if args.stage is None else args.stage
    unknown = [n for n in chosen if n not in names]
    if unknown:
        parser.error(f"unknown stage(s) {unknown}; {args.config} has {names}")
    stages = []
    for name in chosen:
        stages.append(time_stage(curriculum, names.index(name), args.runs, args.iterations))
        _write(args, stages)
    device = provenance()["device"]
    print(f"\n{args.config}, device {device}")
    print(
        "| stage | runs | envs/run | horizon | iterations/stage | compile + 1st (s) | iteration (s) | "
        "env steps / s (horizon) | stage (s) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for stage in stages:
        for row in stage["rows"]:
            print(
                f"| {stage['index']} {stage['stage']} | {row['runs']} | {stage['parallel_envs']} | {stage['horizon']} | "
                f"{stage['iterations_per_stage']} | {row['compile_s']:.1f} | {row['iteration_s']:.3f} | "
                f"{row['env_steps_per_s']:.3g} | {row['stage_projection_s']:.0f} |"
            )


def time_stage(curriculum, index: int, runs, iterations: int) -> dict:
    """Compile and time stage ``index``'s vmapped RL iteration for every batch size in ``runs``."""
    config = stage_config(curriculum, index)
    config.devices = 1
    start = time.perf_counter()
    trainer = Trainer(config)
    setup = time.perf_counter() - start
    params = trainer.init_net_params(jax.random.key(0))
    memory = trainer.empty_memory()
    iterations_per_stage = rl_iterations(config.rl)
    # env steps of one iteration: the parallel learner's segment, or the episodic horizon (an upper bound)
    steps_per_iteration = config.rl.parallel_envs * (
        config.rl.rollout_steps if config.rl.algorithm == "parallel" else trainer.num_steps
    )

    def iteration(ts, reference, hyper):
        return trainer.rl_iteration(ts, reference, hyper)

    program = jax.jit(jax.vmap(iteration))
    name = curriculum.stages[index].name
    rows = []
    for count in runs:
        base = trainer.default_hyper()
        hyper = _stack([base.replace(seed=jnp.int32(r), kl_weight=jnp.float32(r % 4)) for r in range(count)])
        reference = _stack([params] * count)
        ts = jax.jit(jax.vmap(trainer.init_train_state, in_axes=(0, None, 0)))(reference, memory, hyper)
        t0 = time.perf_counter()
        ts, metrics = program(ts, reference, hyper)
        jax.block_until_ready(ts.net_params)
        compile_seconds = time.perf_counter() - t0
        times = []
        for _ in range(iterations):
            t0 = time.perf_counter()
            ts, metrics = program(ts, reference, hyper)
            jax.block_until_ready(ts.net_params)
            times.append(time.perf_counter() - t0)
        best = min(times)
        rows.append(
            {
                "runs": count,
                "compile_s": compile_seconds,
                "iteration_s": best,
                "runs_per_s": count / best,
                "env_steps_per_s": count * steps_per_iteration / best,
                "stage_projection_s": best * iterations_per_stage,
                "train_success": float(jnp.mean(metrics["train_success"])),
            }
        )
        row = rows[-1]
        print(
            f"stage {index} {name}, runs {count}: compile + first iteration {row['compile_s']:.1f} s, iteration "
            f"{row['iteration_s']:.3f} s, stage projection {row['stage_projection_s']:.0f} s",
            flush=True,
        )  # a row even if a later one times out
    return {
        "stage": name,
        "index": index,
        "parallel_envs": int(config.rl.parallel_envs),
        "horizon": int(trainer.num_steps),
        "updates_per_iteration": int(config.rl.updates_per_iteration),
        "iterations_per_stage": iterations_per_stage,
        "setup_s": setup,
        "rows": rows,
    }


def _write(args, stages: list) -> None:
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps(
                {"benchmark": "sweep_stage", "config": args.config, "stages": stages, "provenance": provenance()},
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
