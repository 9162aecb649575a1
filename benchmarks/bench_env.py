"""Environment throughput benchmark: CrowdNav steps/s against batch size; prints a table, writes JSON.

    python benchmarks/bench_env.py --batch-sizes 1 1024 65536 --out benchmarks/results/bench_env_gpu.json

Same measurement as ``jaxnav bench env`` (see ``eval/throughput.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.throughput import bench_env  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16, 256, 1024, 4096, 16384])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--humans", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    rows = bench_env(args.batch_sizes, args.steps, args.repeats, args.humans,
                     progress=lambda row: print(f"  batch {row['batch']:>7}: {row['steps_per_second']:,.0f} steps/s"
                                                f" (compile {row['compile_s']:.1f} s)", flush=True))
    info = provenance()
    print(f"\n| batch | steps/s | compile s | run s |   ({info['device']}, jax {info['jax']})")
    print("|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['batch']} | {row['steps_per_second']:,.0f} | {row['compile_s']:.1f} | {row['run_s']:.4f} |")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"benchmark": "env", "humans": args.humans, "rows": rows,
                                              "provenance": info}, indent=2))


if __name__ == "__main__":
    main()
