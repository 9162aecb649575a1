"""Planner decision throughput: decisions/s against batch size; prints a table, writes JSON.

    python benchmarks/bench_policy.py --batch-sizes 1 1024 65536 --dtypes float32 bfloat16 --out x.json

Same measurement as ``jaxnav bench policy`` (see ``eval/throughput.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxnav.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", "policy", *sys.argv[1:]]))
