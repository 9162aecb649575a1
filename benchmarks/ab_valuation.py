"""What valuing only the admissible candidates saves: one runtime, ``plan()`` against ``plan(score_all=True)``.

    python benchmarks/ab_valuation.py ARTIFACT [ARTIFACT ...] [--decisions 3072] [--clutter 6] [--pin-core 1]
        [--out F.json]

One process, one loaded runtime, ``export.bench``'s 256 scenes; every decision is planned both ways, the order
swapped each time, so the host's slow spells fall on both alike. Reports p50 / mean / p99 of each, and each
one's mean over the scenes binned by their admissible count (fewer than 40 of 81, 40-79, all but at most the
brake), where the saving lives. Imports numpy and ``export`` only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from export.bench import scenes  # noqa: E402
from export.runtime import load_artifact  # noqa: E402
from export.types import ObstaclesInput, RobotInput, WorkersInput  # noqa: E402

MODES = {"admissible": False, "score_all": True}


def measure(artifact, decisions: int, workers: int = 5, clutter: int = 6) -> dict:
    runtime = load_artifact(artifact)
    pool = scenes(np.random.default_rng(0), 256, workers, runtime.config.kinematics, clutter)
    inputs = [(RobotInput(**r), WorkersInput(**p), ObstaclesInput(**o)) for r, p, o in pool]
    counts = np.array([runtime.plan(*scene).admissible_count for scene in inputs])
    for i in range(300):
        for score_all in MODES.values():
            runtime.plan(*inputs[i % len(inputs)], score_all=score_all)
    times = {mode: np.empty(decisions) for mode in MODES}
    for i in range(decisions):
        order = tuple(MODES.items()) if i % 2 else tuple(reversed(MODES.items()))
        for mode, score_all in order:
            start = time.perf_counter()
            runtime.plan(*inputs[i % len(inputs)], score_all=score_all)
            times[mode][i] = time.perf_counter() - start
    k = runtime.num_candidates
    binned = lambda c: {"< 40": c < 40, "40 to K-2": (c >= 40) & (c < k - 1), ">= K-1": c >= k - 1}  # noqa: E731
    bins = binned(counts[np.arange(decisions) % len(inputs)])  # per decision
    row = {
        "artifact": str(artifact),
        "candidate_set": runtime.config.candidate_set,
        "candidates": k,
        "decisions": decisions,
        "clutter": clutter,
        "admissible_mean": float(counts.mean()),
        "scenes_per_bin": {name: int(b.sum()) for name, b in binned(counts).items()},
    }
    for mode, seconds in times.items():
        ms = seconds * 1e3
        row[mode] = {
            "p50_ms": float(np.percentile(ms, 50)),
            "mean_ms": float(ms.mean()),
            "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms_by_admissible": {name: float(ms[b].mean()) if b.any() else None for name, b in bins.items()},
        }
    row["mean_ratio"] = row["admissible"]["mean_ms"] / row["score_all"]["mean_ms"]
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("artifacts", nargs="+")
    parser.add_argument("--decisions", type=int, default=3072)
    parser.add_argument("--clutter", type=int, default=6, help="clutter primitives per scene (export.bench.scenes)")
    parser.add_argument("--pin-core", type=int, default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.pin_core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.pin_core})
    rows = [measure(a, args.decisions, clutter=args.clutter) for a in args.artifacts]
    print(
        f"{'candidates':>10} {'mode':>11} {'p50':>7} {'mean':>7} {'p99':>7} | mean by admissible count: "
        f"{'< 40':>7} {'40..K-2':>7} {'>= K-1':>7}  (ms)"
    )
    for row in rows:
        for mode in MODES:
            r = row[mode]
            binned = " ".join("      -" if v is None else f"{v:7.3f}" for v in r["mean_ms_by_admissible"].values())
            print(
                f"{row['candidate_set']:>10} {mode:>11} {r['p50_ms']:7.3f} {r['mean_ms']:7.3f} {r['p99_ms']:7.3f} | "
                f"{'':25s}{binned}"
            )
        print(
            f"{'':>10} scenes per bin {row['scenes_per_bin']}, mean admissible {row['admissible_mean']:.1f}, "
            f"mean ratio {row['mean_ratio']:.3f}"
        )
    if args.out:
        provenance = {
            "numpy": np.__version__,
            "python": platform.python_version(),
            "machine": platform.processor(),
            "commit": os.environ.get("JAXNAV_COMMIT"),
            "load_average": os.getloadavg(),
        }
        Path(args.out).write_text(json.dumps({"rows": rows, "provenance": provenance}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
