"""Where a numpy runtime decision goes, per part, on one pinned core.

    python benchmarks/profile_runtime.py ARTIFACT [ARTIFACT ...] [--decisions 3000] [--pin-core 1] [--out F.json]

For each artifact: ``Runtime.plan`` timed over ``export.bench``'s 256 scenes (p50 / p90 / p99), then again
with each ``Runtime`` step wrapped in a timer (medians per decision, in µs: validation, state conversion,
window, candidates, arcs, DWA mask and its clutter distances, lookahead, features, network), and the
network's matrix products alone at the decision's shapes (preallocated outputs), which no exact
rearrangement removes. Imports numpy and ``export`` only; set ``OPENBLAS_NUM_THREADS=1`` (done here
before numpy loads). The per-part timers wrap the ``Runtime`` methods (:mod:`export.decide`) by name and
``export.geometry.Clutter.distance``; a step not found is reported on stderr and left out of the parts, the rest
still timed.
"""

from __future__ import annotations

import argparse
import collections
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
from export.geometry import Clutter  # noqa: E402
from export.runtime import load_artifact  # noqa: E402
from export.types import ObstaclesInput, RobotInput, WorkersInput  # noqa: E402

STEPS = ("validate", "to_state", "window", "candidates", "arcs", "admissible", "constant_velocity_lookahead", "values")


def _percentiles(seconds) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {f"p{q}_ms": float(np.percentile(ms, q)) for q in (50, 90, 99)}


def product_shapes(config: dict, candidates: int, workers: int) -> list[tuple[int, int, int]]:
    """``(rows, inner, outer)`` of every matrix product a SARL forward of ``candidates x workers`` rows needs
    in the runtime's arrangement (biases as a ones column; attention's first layer split into the per-worker
    part, fused with mlp2's first layer, and the mean's per-candidate part; mlp2's last layer after pooling)."""
    rows, k = candidates * workers, candidates
    mlp1, att, mlp2, mlp3 = (list(config[f"{name}_dims"]) for name in ("mlp1", "attention", "mlp2", "mlp3"))
    widths = [config.get("input_dim", 13)] + mlp1
    shapes = [(rows, a + 1, b + 1) for a, b in zip(widths, widths[1:])]
    shapes.append((rows, mlp1[-1] + 1, att[0] + 1 + mlp2[0]))  # [attention | 1 | mlp2]
    shapes.append((k, mlp1[-1] + 1, att[0]))  # the mean's part of attention's first layer
    shapes += [(rows, a + 1, b + (i < len(att) - 2)) for i, (a, b) in enumerate(zip(att, att[1:]))]
    shapes += [(rows, a + 1, b + 1) for a, b in zip(mlp2[:-1], mlp2[1:-1])]
    shapes.append((k, mlp2[-2] + 1, mlp2[-1]))  # mlp2's last layer on the pooled hidden layer
    heads = [6 + mlp2[-1]] + mlp3
    shapes += [(k, a + 1, b + (i < len(mlp3) - 1)) for i, (a, b) in enumerate(zip(heads, heads[1:]))]
    return shapes


def products_us(runtime, workers: int, repeats: int) -> float:
    """Median µs of the SARL forward's matrix products at this decision's row counts (81 x workers rows)."""
    shapes = product_shapes(runtime.config.network_config, runtime.num_candidates, workers)
    rng = np.random.default_rng(0)
    ops = [
        (
            rng.normal(size=(m, i)).astype(np.float32),
            rng.normal(size=(i, o)).astype(np.float32),
            np.empty((m, o), np.float32),
        )
        for m, i, o in shapes
    ]
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for a, b, out in ops:
            np.matmul(a, b, out=out)
        times.append(time.perf_counter() - start)
    return float(np.median(times[repeats // 10 :]) * 1e6)


def profile(artifact, decisions: int, workers: int) -> dict:
    runtime = load_artifact(artifact)
    pool = scenes(np.random.default_rng(0), 256, workers, runtime.config.kinematics)
    inputs = [(RobotInput(**r), WorkersInput(**p), ObstaclesInput(**o)) for r, p, o in pool]
    for i in range(300):
        runtime.plan(*inputs[i % len(inputs)])
    plain = []
    for i in range(decisions):
        start = time.perf_counter()
        runtime.plan(*inputs[i % len(inputs)])
        plain.append(time.perf_counter() - start)

    products = products_us(runtime, workers, 2000)
    parts = collections.defaultdict(list)

    def timed(label, function):
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            out = function(*args, **kwargs)
            parts[label].append(time.perf_counter() - start)
            return out

        return wrapper

    missing = []
    for step, label in [(s, s) for s in STEPS] + [("_forward", "network")]:
        if callable(getattr(runtime, step, None)):
            setattr(runtime, step, timed(label, getattr(runtime, step)))
        else:
            missing.append(step)
    distance = Clutter.distance
    Clutter.distance = timed("clutter distances", distance)
    try:
        for i in range(decisions):
            runtime.plan(*inputs[i % len(inputs)])
    finally:
        Clutter.distance = distance
    if missing:
        print(f"profile_runtime: not timed (not found in the runtime): {', '.join(missing)}", file=sys.stderr)
    medians = {label: float(np.median(v) * 1e6) for label, v in parts.items()}
    if "values" in medians and "network" in medians:
        medians["features"] = medians["values"] - medians["network"]
    return {
        "artifact": str(artifact),
        "candidate_set": runtime.config.candidate_set,
        "kinematics": runtime.config.kinematics,
        "decisions": decisions,
        "workers": workers,
        **_percentiles(plain),
        "parts_us": medians,
        "products_us": products,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("artifacts", nargs="+")
    parser.add_argument("--decisions", type=int, default=3000)
    parser.add_argument("--workers", type=int, default=5)
    parser.add_argument("--pin-core", type=int, default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.pin_core is not None:
        os.sched_setaffinity(0, {args.pin_core})
    rows = [profile(a, args.decisions, args.workers) for a in args.artifacts]
    for row in rows:
        print(
            f"{row['candidate_set']:>9} {row['kinematics']:>9}: plan p50 {row['p50_ms']:.3f} p90 {row['p90_ms']:.3f} "
            f"p99 {row['p99_ms']:.3f} ms; products alone {row['products_us']:.0f} us"
        )
        for label, us in row["parts_us"].items():
            print(f"    {label:30s} {us:7.1f} us")
    if args.out:
        provenance = {
            "numpy": np.__version__,
            "python": platform.python_version(),
            "machine": platform.processor(),
            "commit": os.environ.get("JAXNAV_COMMIT"),
            "cpu_affinity": sorted(os.sched_getaffinity(0)),
            "load_average": os.getloadavg(),
        }
        Path(args.out).write_text(json.dumps({"rows": rows, "provenance": provenance}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
