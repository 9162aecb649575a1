"""Training throughput against device count: RL iterations of the SARL preset sharded over 1, 2, 4, ... devices.

    python benchmarks/bench_scaling.py --devices 1 2 4 8 --envs-per-device 256 --out x.json
    XLA_FLAGS=--xla_force_host_platform_device_count=8 python benchmarks/bench_scaling.py   # CPU smoke run

Each row times ``--iterations`` jitted RL iterations (collection of ``envs_per_device x devices`` episodes,
TD targets, memory insertion, updates) after one compile iteration, and reports episodes/s and the scaling
efficiency against the first row. The replay memory and the updates are replicated, so only collection
scales; the target is a scaling efficiency of at least 0.9.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, nargs="+", default=None, help="device counts (default 1, 2, 4, .. all)")
    parser.add_argument("--envs-per-device", type=int, default=64)
    parser.add_argument("--updates", type=int, default=50, help="updates per iteration")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    import jax

    import configs
    from jaxnav.provenance import provenance
    from training.trainer import Trainer

    available = len(jax.local_devices())
    counts = args.devices or [n for n in (1, 2, 4, 8, 16) if n <= available]
    rows = []
    for count in counts:
        envs = args.envs_per_device * count
        config = configs.load(
            "sarl_crowdnav",
            [
                f"devices={count}",
                f"rl.parallel_envs={envs}",
                f"imitation.parallel_envs={envs}",
                f"rl.updates_per_iteration={args.updates}",
            ],
        )
        trainer = Trainer(config)
        state = trainer.init_train_state(trainer.init_net_params(jax.random.key(0)), trainer.empty_memory())
        start = time.perf_counter()
        state, metrics = jax.block_until_ready(trainer._rl_iteration(state))
        compile_s = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(args.iterations):
            state, metrics = jax.block_until_ready(trainer._rl_iteration(state))
        wall = time.perf_counter() - start
        rows.append(
            {
                "devices": count,
                "episodes_per_iteration": envs,
                "compile_s": compile_s,
                "episodes_per_second": envs * args.iterations / wall,
                "seconds_per_iteration": wall / args.iterations,
            }
        )
        print(
            f"  {count} device(s): {rows[-1]['episodes_per_second']:,.1f} episodes/s "
            f"({rows[-1]['seconds_per_iteration']:.3f} s per iteration)",
            flush=True,
        )
    base = rows[0]["episodes_per_second"] / rows[0]["devices"]
    info = provenance()
    print(f"\n| devices | episodes / iteration | episodes/s | efficiency |   ({info['device']}, jax {info['jax']})")
    print("|---:|---:|---:|---:|")
    for row in rows:
        row["efficiency"] = row["episodes_per_second"] / (base * row["devices"])
        print(
            f"| {row['devices']} | {row['episodes_per_iteration']} | {row['episodes_per_second']:,.1f} |"
            f" {row['efficiency']:.2f} |"
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"benchmark": "scaling", "rows": rows, "provenance": info}, indent=2))


if __name__ == "__main__":
    main()
