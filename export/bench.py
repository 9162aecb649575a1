"""Per-decision latency of the numpy runtime on one CPU core (``jaxnav bench runtime``).

``python -m export.bench ARTIFACT --decisions N --workers 5 --clutter 6`` times ``Runtime.plan``
(input validation included) on a pool of 256 random scenes with ``--workers`` workers and ``--clutter`` obstacles,
cycled (with ``N >= 768`` also the 99th percentile over scenes of each scene's median time, which
separates what a scene costs from the host's jitter);
``--backend onnxruntime`` computes the value network with the artifact's ``value_net.onnx`` (one thread);
``--score-all`` values every candidate, not only the admissible ones and the brake (``Runtime.plan``'s
default), so a decision costs the same in every scene. The JSON also splits p50 by whether the DWA mask
rejected any candidate.
The CLI runs it in a subprocess with ``OMP/MKL/OPENBLAS_NUM_THREADS=1`` and pins it to one core, so
the numbers are single-core; this module imports numpy only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)


def clutter_split(clutter: int) -> tuple[int, int, int]:
    """``(segments, boxes, circles)`` of ``clutter`` primitives: a third each, the remainder circles."""
    if clutter < 0:
        raise ValueError(f"clutter must be >= 0, got {clutter}")
    return clutter // 3, clutter // 3, clutter - 2 * (clutter // 3)


def scenes(rng: np.random.Generator, count: int, workers: int, kinematics: str, clutter: int = 6):
    """``count`` random ``(robot, workers, obstacles)`` mappings: ``workers`` within 0.8-4 m of the robot, and
    ``clutter`` primitives (:func:`clutter_split`) within 5 m."""
    segments, boxes, circles = clutter_split(clutter)
    out = []
    for _ in range(count):
        heading = rng.uniform(-np.pi, np.pi)
        speed = rng.uniform(0, 1)
        robot = dict(
            position=rng.uniform(-2, 2, 2),
            goal=rng.uniform(-6, 6, 2),
            heading=heading,
            speed=speed,
            omega=rng.uniform(-0.5, 0.5) if kinematics == "unicycle" else 0.0,
            velocity=speed * np.array([np.cos(heading), np.sin(heading)]),
        )
        angles = rng.uniform(-np.pi, np.pi, workers)
        people = dict(
            positions=robot["position"]
            + rng.uniform(0.8, 4, (workers, 1)) * np.stack([np.cos(angles), np.sin(angles)], 1),
            velocities=rng.uniform(-1, 1, (workers, 2)),
            radii=np.full(workers, 0.3),
        )
        obstacles = dict(
            segments=rng.uniform(-5, 5, (segments, 4)),
            boxes=np.concatenate(
                [rng.uniform(-5, 5, (boxes, 2)), rng.uniform(0.2, 1, (boxes, 2)), rng.uniform(-3, 3, (boxes, 1))], 1
            ),
            circles=np.concatenate([rng.uniform(-5, 5, (circles, 2)), rng.uniform(0.1, 0.5, (circles, 1))], 1),
        )
        out.append((robot, people, obstacles))
    return out


def bench(
    artifact,
    decisions: int = 2000,
    workers: int = 5,
    warmup: int = 100,
    seed: int = 0,
    backend: str = "numpy",
    score_all: bool = False,
    clutter: int = 6,
) -> dict:
    from export.runtime import load_artifact
    from export.types import ObstaclesInput, RobotInput, WorkersInput

    rt = load_artifact(artifact, backend=backend)
    pool = scenes(np.random.default_rng(seed), 256, workers, rt.config.kinematics, clutter)
    times = np.empty(decisions)
    for i in range(warmup):
        rt.plan(*pool[i % len(pool)], score_all=score_all)
    admissible = np.array([rt.plan(*scene).admissible_count for scene in pool])
    admits_all = admissible >= rt.num_candidates - 1  # per scene: at most the brake rejected
    for i in range(decisions):
        robot, people, obstacles = pool[i % len(pool)]
        start = time.perf_counter()
        rt.plan(RobotInput(**robot), WorkersInput(**people), ObstaclesInput(**obstacles), score_all=score_all)
        times[i] = time.perf_counter() - start
    ms = times * 1e3
    every = admits_all[np.arange(decisions) % len(pool)]  # per decision
    # each scene's median over its repeats: the cost of a scene without the host's jitter (a decision's
    # cost hardly depends on the scene; the raw tail is the machine's)
    scene_ms = (
        [np.median(ms[i :: len(pool)]) for i in range(min(len(pool), decisions))]
        if decisions >= 3 * len(pool)
        else None
    )
    return {
        "artifact": str(artifact),
        "candidate_set": rt.config.candidate_set,
        "kinematics": rt.config.kinematics,
        "candidates": rt.num_candidates,
        "network": rt.config.network,
        "backend": rt.backend,
        "score_all": score_all,
        "workers": workers,
        "clutter": clutter,
        "obstacles": "{} segments, {} boxes, {} circles".format(*clutter_split(clutter)),
        "decisions": decisions,
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
        "admissible_mean": float(admissible.mean()),
        "scenes_all_admissible": int(admits_all.sum()),
        "p50_ms_all_admissible": float(np.percentile(ms[every], 50)) if every.any() else None,
        "p50_ms_some_rejected": float(np.percentile(ms[~every], 50)) if not every.all() else None,
        "scenes": len(pool),
        "scene_median_p99_ms": float(np.percentile(scene_ms, 99)) if scene_ms else None,
        "scene_median_max_ms": float(np.max(scene_ms)) if scene_ms else None,
        "threads": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        "cpu_affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "numpy": np.__version__,
        **({"onnxruntime": _version("onnxruntime")} if rt.backend == "onnxruntime" else {}),
        "python": platform.python_version(),
        "machine": platform.processor() or platform.machine(),
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m export.bench")
    parser.add_argument("artifact")
    parser.add_argument("--decisions", type=int, default=2000)
    parser.add_argument("--workers", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default="numpy", choices=("numpy", "onnxruntime"))
    parser.add_argument("--score-all", action="store_true", help="value every candidate, admissible or not")
    parser.add_argument(
        "--clutter", type=int, default=6, help="clutter primitives per scene (segments, boxes, circles)"
    )
    parser.add_argument("--pin-core", type=int, default=None, help="run on this CPU core only")
    args = parser.parse_args(argv)
    if args.pin_core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.pin_core})
    print(
        json.dumps(
            bench(
                args.artifact,
                args.decisions,
                args.workers,
                seed=args.seed,
                backend=args.backend,
                score_all=args.score_all,
                clutter=args.clutter,
            )
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
