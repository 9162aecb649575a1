"""How this host's timing jitter falls on the kinds of work in a runtime decision.

    python benchmarks/bench_host_jitter.py [--artifact DIR] [--pin-core 1] [--out jitter.json]

On one pinned core, with one BLAS thread, each workload is timed ``--repeats`` times in a row:

- ``products``: the twelve matrix products of a CrowdNav-size SARL forward for 81 candidates x 5 workers
  (preallocated outputs, the shapes ``export.value_networks.SarlValue`` multiplies), ~0.5 ms of float32 GEMM;
- ``small numpy ops``: elementwise numpy calls on ``(81, 5)`` arrays, the kind of call the DWA mask, the
  lookahead and the features are made of, as many as take about as long as the products;
- ``pure Python``: an interpreter loop of about the same length, no numpy;
- ``runtime plan`` (with ``--artifact``): ``Runtime.plan`` of ``export.bench``'s scenes, with each scene's
  fastest repeat, so its excess over that is jitter rather than a costlier scene.

For each: p50 / p90 / p99, the fraction of repeats slower than 1.2 x p50, and ``P(slow | previous slow)``
(well above the fraction: slow spells last several repeats, a property of the host, not of the code).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

F32 = np.float32
# (rows, inner, outer) of a CrowdNav-size SARL decision: 81 x 5 rows, the runtime's rearranged layers
PRODUCTS = [
    (405, 14, 151),
    (405, 151, 101),
    (81, 101, 100),
    (405, 101, 201),
    (405, 101, 101),
    (405, 101, 1),
    (81, 101, 50),
    (81, 6, 150),
    (81, 50, 150),
    (81, 150, 100),
    (81, 100, 100),
    (81, 100, 1),
]


def products_workload(rng):
    operands = [
        (rng.normal(size=(m, k)).astype(F32), rng.normal(size=(k, n)).astype(F32), np.empty((m, n), F32))
        for m, k, n in PRODUCTS
    ]

    def run():
        for a, b, out in operands:
            np.matmul(a, b, out=out)

    return run


def small_ops_workload(count: int):
    x0 = np.ones((81, 5), F32)
    scale, shift = np.full((81, 5), 1.0001, F32), np.full((81, 5), 0.5, F32)

    def run():
        x = x0
        for _ in range(count // 2):
            x = x * scale
            x = x + shift

    return run


def python_workload(count: int):
    def run():
        total = 0.0
        for i in range(count):
            total += i * 0.5
        return total

    return run


def plan_workload(artifact: str):
    from export import bench
    from export.runtime import load_artifact
    from export.types import ObstaclesInput, RobotInput, WorkersInput

    runtime = load_artifact(artifact)
    scenes = bench.scenes(np.random.default_rng(0), 256, 5, runtime.config.kinematics)
    inputs = [(RobotInput(**r), WorkersInput(**w), ObstaclesInput(**o)) for r, w, o in scenes]
    state = {"i": 0}

    def run():
        robot, workers, obstacles = inputs[state["i"] % len(inputs)]
        state["i"] += 1
        runtime.plan(robot, workers, obstacles)

    return run, len(inputs)


def time_loop(run, repeats: int, warmup: int = 200) -> np.ndarray:
    for _ in range(warmup):
        run()
    ms = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        run()
        ms[i] = (time.perf_counter() - start) * 1e3
    return ms


def calibrate(make, target_ms: float, start: int = 100) -> int:
    """The workload size whose median time is about ``target_ms``."""
    count = start
    for _ in range(4):
        median = float(np.median(time_loop(make(count), 200, warmup=20)))
        count = max(2, int(count * target_ms / max(median, 1e-6)))
    return count


def summary(name: str, ms: np.ndarray, scene_period: int | None = None) -> dict:
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    slow = ms > 1.2 * p50
    row = {
        "workload": name,
        "repeats": int(ms.size),
        "p50_ms": float(p50),
        "p90_ms": float(p90),
        "p99_ms": float(p99),
        "slow_fraction": float(slow.mean()),
        "p_slow_after_slow": float((slow[1:] & slow[:-1]).sum() / max(int(slow[:-1].sum()), 1)),
    }
    if scene_period:
        usable = ms[: ms.size // scene_period * scene_period].reshape(-1, scene_period)
        fastest = usable.min(axis=0)
        row["scene_fastest_p50_ms"], row["scene_fastest_max_ms"] = float(np.median(fastest)), float(fastest.max())
        row["excess_over_scene_fastest_p99_ms"] = float(np.percentile(usable - fastest, 99))
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python benchmarks/bench_host_jitter.py", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--artifact", help="also time Runtime.plan of this artifact (export.artifact.random_artifact)")
    parser.add_argument("--repeats", type=int, default=5000)
    parser.add_argument("--pin-core", type=int, default=None, help="run on this CPU core only")
    parser.add_argument("--out", help="write the rows as JSON here")
    args = parser.parse_args(argv)
    if args.pin_core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.pin_core})
    rng = np.random.default_rng(0)
    products = products_workload(rng)
    target = float(np.median(time_loop(products, 300)))
    rows = [summary("products", time_loop(products, args.repeats))]
    ops = calibrate(small_ops_workload, target)
    rows.append({**summary("small numpy ops", time_loop(small_ops_workload(ops), args.repeats)), "calls": ops})
    loops = calibrate(python_workload, target, start=10_000)
    rows.append({**summary("pure Python", time_loop(python_workload(loops), args.repeats)), "iterations": loops})
    if args.artifact:
        plan, period = plan_workload(args.artifact)
        repeats = max(args.repeats // period, 3) * period
        rows.append(summary("runtime plan", time_loop(plan, repeats), scene_period=period))
    print(f"{'workload':16s} {'p50':>7s} {'p90':>7s} {'p99':>7s}  slow  P(slow|slow)   (ms; slow = > 1.2 x p50)")
    for r in rows:
        print(
            f"{r['workload']:16s} {r['p50_ms']:7.3f} {r['p90_ms']:7.3f} {r['p99_ms']:7.3f}  {r['slow_fraction']:.3f}  "
            f"{r['p_slow_after_slow']:.3f}"
        )
        if "scene_fastest_p50_ms" in r:
            print(
                f"{'':16s} each scene's fastest repeat: p50 {r['scene_fastest_p50_ms']:.3f}, max "
                f"{r['scene_fastest_max_ms']:.3f}; excess over it p99 {r['excess_over_scene_fastest_p99_ms']:.3f}"
            )
    if args.out:
        meta = {
            "numpy": np.__version__,
            "threads": os.environ.get("OPENBLAS_NUM_THREADS"),
            "pin_core": args.pin_core,
            "load_average": os.getloadavg(),
            "date": time.strftime("%Y-%m-%d"),
        }
        Path(args.out).write_text(json.dumps({"rows": rows, "meta": meta}, indent=1))
    return 0


if __name__ == "__main__":
    if "OPENBLAS_NUM_THREADS" not in os.environ:  # one BLAS thread, as the runtime bench (set before numpy loads)
        os.environ["OPENBLAS_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = "1"
        os.execv(sys.executable, [sys.executable] + sys.argv)
    raise SystemExit(main())
