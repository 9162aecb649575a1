"""Env steps/s inside training against the bare simulator at the same batch, on one device, in one call.

    python benchmarks/bench_train_throughput.py curriculum_site --stage sensing --batch-sizes 1024 4096
        [--iterations 3] [--json OUT] [override ...]

For each batch ``E`` the stage (a curriculum preset with ``--stage``, or a training preset) is set to the parallel
learner with ``rl.parallel_envs = E`` and three rows are timed:

* ``bench env``: ``jaxnav bench env`` at ``E`` (``--scenario site``'s defaults on a site stage, CrowdNav crossing
  otherwise): the simulator's own number;
* ``same env, random``: the stage's own env and layout pool, random actions in the dynamic window, auto-reset;
* ``training``: the stage's RL iteration (``rollout_steps`` steps of the ``E`` envs with the lookahead policy, the
  TD(lambda) targets, the updates), compile apart, then the best of ``--iterations``; steps/s = E x K / time.

The ratio column is training over ``bench env``, the number issue "parallel training" sets a target on.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

import configs  # noqa: E402
from eval import throughput  # noqa: E402
from jaxnav.cli import enable_compilation_cache  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402
from training.curriculum import load_curriculum, stage_config  # noqa: E402
from training.trainer import Trainer  # noqa: E402


def stage(config_name: str, stage_name: str | None, overrides: list[str]):
    config = configs.load(config_name)
    if "stages" in config:
        curriculum = load_curriculum(config)
        names = [s.name for s in curriculum.stages]
        index = len(names) - 1 if stage_name is None else names.index(stage_name)
        config = stage_config(curriculum, index)
    return configs.apply_overrides(config, overrides)


def time_training(trainer: Trainer, iterations: int) -> dict:
    """Compile (with the first iteration) then the best of ``iterations`` timed iterations of the RL step."""
    key = jax.random.key(0)
    ts = trainer._init_state(trainer.init_net_params(key), trainer.empty_memory())
    start = time.perf_counter()
    ts, metrics = jax.block_until_ready(trainer._rl_iteration(ts))
    compile_s = time.perf_counter() - start
    best = float("inf")
    for _ in range(iterations):
        start = time.perf_counter()
        ts, metrics = jax.block_until_ready(trainer._rl_iteration(ts))
        best = min(best, time.perf_counter() - start)
    rl = trainer.config.rl
    steps = rl.parallel_envs * rl.rollout_steps
    return {"steps_per_second": steps / best, "compile_s": compile_s, "run_s": best, "steps": steps}


def parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="training or curriculum preset / YAML")
    parser.add_argument("overrides", nargs="*", help="OmegaConf overrides of the stage's training config")
    parser.add_argument("--stage", default=None, help="curriculum stage name (default: the last)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1024, 4096])
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--json", default=None)
    return parser


def main(argv=None) -> None:
    args = parser().parse_intermixed_args(argv)
    enable_compilation_cache()
    base = stage(args.config, args.stage, args.overrides)
    rows = []
    for batch in args.batch_sizes:
        steps = int(base.rl.rollout_steps)
        rl = {"algorithm": "parallel", "parallel_envs": batch, "env_steps": max(int(base.rl.env_steps), batch * steps)}
        config = OmegaConf.merge(base, {"rl": rl})
        trainer = Trainer(config)
        site = trainer.site
        if site:
            bench = throughput.bench_site_env([batch], num_steps=steps, repeats=args.iterations)[0]
            action = throughput.random_site_action
        else:
            bench = throughput.bench_env([batch], num_steps=steps, repeats=args.iterations)[0]
            action = (
                throughput.random_holonomic_action
                if config.env.kinematics == "holonomic"
                else lambda key, obs, params: throughput.random_window_action(key, obs.robot, params)
            )
        same = throughput.time_rollout(
            throughput.make_rollout(trainer.env, trainer.env_params, batch, steps, action),
            batch,
            steps,
            args.iterations,
        )
        train = time_training(trainer, args.iterations)
        rows.append(
            {
                "batch": batch,
                "rollout_steps": steps,
                "bench_env_steps_per_second": bench["steps_per_second"],
                "same_env_random_steps_per_second": same["steps_per_second"],
                "train_steps_per_second": train["steps_per_second"],
                "train_compile_s": train["compile_s"],
                "train_iteration_s": train["run_s"],
                "ratio_to_bench_env": train["steps_per_second"] / bench["steps_per_second"],
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    device = jax.devices()[0].device_kind
    print(f"\n{args.config} {args.stage or ''} on {device}: env steps/s")
    print("| batch | bench env | same env, random | training | training / bench env | compile s |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['batch']:,} | {r['bench_env_steps_per_second']:,.0f} | {r['same_env_random_steps_per_second']:,.0f}"
            f" | {r['train_steps_per_second']:,.0f} | {r['ratio_to_bench_env']:.3f} | {r['train_compile_s']:.1f} |"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"rows": rows, "argv": sys.argv[1:], "provenance": provenance()}, indent=1)
        )


if __name__ == "__main__":
    main()
