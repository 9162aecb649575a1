"""Train a preset end to end and report wall time and test quality; prints a table, writes JSON.

    python benchmarks/bench_train.py sarl_crowdnav --out runs/bench_sarl [OVERRIDES...]
        [--eval-overrides planner.lookahead=constant_velocity ...] [--json benchmarks/results/x.json]

The run directory keeps the curves (``curves.png``) and ``metrics.jsonl``; ``--eval-overrides`` adds one
extra test evaluation of the final checkpoint per override group (e.g. the constant-velocity lookahead).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import configs  # noqa: E402
from eval.policy_eval import evaluate_run  # noqa: E402
from training.run import train  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("overrides", nargs="*")
    parser.add_argument("--out", required=True, help="run directory (replaced)")
    parser.add_argument("--eval-overrides", nargs="*", default=[], action="append",
                        help="one extra test evaluation per occurrence, with these overrides")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    start = time.perf_counter()
    result = train(configs.load(args.config, args.overrides), args.out, progress=False)
    total = time.perf_counter() - start
    rows = [{"eval": "as trained", **result["test"]}]
    for group in args.eval_overrides:
        if group:
            extra = evaluate_run(args.out, group)
            rows.append({"eval": " ".join(group), **extra["summary"]})
    print(f"\n{args.config} {' '.join(args.overrides)}: train {result['train_seconds']:.1f} s (total {total:.1f} s), "
          f"device {result['provenance']['device']}")
    print("| eval | success | collision | timeout | nav time | reward |")
    print("|---|---:|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['eval']} | {row['success_rate']:.3f} | {row['collision_rate']:.3f} | {row['timeout_rate']:.3f}"
              f" | {row['nav_time']:.2f} | {row['total_reward']:.4f} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"benchmark": "train", "config": args.config,
                                               "overrides": args.overrides, "train_seconds": result["train_seconds"],
                                               "total_seconds": total, "rows": rows,
                                               "provenance": result["provenance"],
                                               "full_config": result["config"]}, indent=2))


if __name__ == "__main__":
    main()
