"""A/B latency of two numpy runtimes in one process, alternating decision by decision.

    python benchmarks/ab_runtime.py BASE_TREE ARTIFACT [ARTIFACT ...] [--decisions 3000] [--pin-core 1] [--out F.json]

``BASE_TREE`` holds an ``export/`` package (e.g. ``git archive COMMIT export | tar -x -C DIR``); it is copied
and imported as ``export_base`` beside this checkout's ``export``. Both plan ``export.bench``'s 256 scenes,
the order of the two swapped every decision, so a slow spell of the host (a VM's shared core) falls on both
alike; separate runs of the two differ by more than the change being measured. Before timing, every scene's
decision is compared (same candidate or a tie within 1e-5; the largest score difference relative to
max(|score|, 0.1), the parity tests' floor, is reported).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]


def import_base(tree: Path):
    """The ``export`` package of ``tree``, renamed ``export_base`` (its own imports rewritten)."""
    package = Path(tempfile.mkdtemp(prefix="ab_runtime_"))
    shutil.copytree(tree / "export", package / "export_base")
    for source in (package / "export_base").rglob("*.py"):  # subpackages too
        text = source.read_text()
        text = re.sub(r"\bfrom export(\.| import)", r"from export_base\1", text)
        text = re.sub(r"\bimport export\.", "import export_base.", text)
        source.write_text(text)
    sys.path.insert(0, str(package))
    import export_base.runtime
    import export_base.types

    return export_base.runtime, export_base.types


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("base_tree", type=Path)
    parser.add_argument("artifacts", nargs="+")
    parser.add_argument("--decisions", type=int, default=3000)
    parser.add_argument("--pin-core", type=int, default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.pin_core is not None:
        os.sched_setaffinity(0, {args.pin_core})
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from export import runtime as new_runtime
    from export import types as new_types
    from export.bench import scenes

    base_runtime, base_types = import_base(args.base_tree.resolve())
    rows = []
    for artifact in args.artifacts:
        runtimes = {"base": base_runtime.load_artifact(artifact), "new": new_runtime.load_artifact(artifact)}
        pool = scenes(np.random.default_rng(0), 256, 5, runtimes["new"].config.kinematics)
        inputs = {
            name: [(t.RobotInput(**r), t.WorkersInput(**p), t.ObstaclesInput(**o)) for r, p, o in pool]
            for name, t in (("base", base_types), ("new", new_types))
        }
        worst = 0.0
        for i in range(len(pool)):
            a, b = (runtimes[name].plan(*inputs[name][i]) for name in ("base", "new"))
            # NaN: a candidate one of them did not value (a runtime values only the admissible ones)
            worst = max(worst, float(np.nanmax(np.abs(a.scores - b.scores) / np.maximum(np.abs(a.scores), 0.1))))
            if a.index != b.index and abs(a.scores[a.index] - a.scores[b.index]) > 1e-5 * abs(a.scores[a.index]):
                raise SystemExit(f"{artifact} scene {i}: base picks {a.index}, new picks {b.index}")
        times = {"base": [], "new": []}
        for i in range(args.decisions):
            order = ("base", "new") if i % 2 else ("new", "base")
            for name in order:
                scene = inputs[name][i % len(pool)]
                start = time.perf_counter()
                runtimes[name].plan(*scene)
                times[name].append(time.perf_counter() - start)
        row = {
            "artifact": str(artifact),
            "candidate_set": runtimes["new"].config.candidate_set,
            "max_relative_score_difference": worst,
        }
        for name, seconds in times.items():
            ms = np.asarray(seconds) * 1e3
            row[name] = {**{f"p{q}_ms": float(np.percentile(ms, q)) for q in (50, 90, 99)}, "mean_ms": float(ms.mean())}
        row["new_over_base_p50"] = row["new"]["p50_ms"] / row["base"]["p50_ms"]
        row["new_over_base_mean"] = row["new"]["mean_ms"] / row["base"]["mean_ms"]
        rows.append(row)
        print(
            f"{row['candidate_set']:>9}: base p50 {row['base']['p50_ms']:.3f} p99 {row['base']['p99_ms']:.3f} "
            f"mean {row['base']['mean_ms']:.3f} | new p50 {row['new']['p50_ms']:.3f} p99 {row['new']['p99_ms']:.3f} "
            f"mean {row['new']['mean_ms']:.3f} ms | new/base p50 {row['new_over_base_p50']:.3f} mean "
            f"{row['new_over_base_mean']:.3f} | max rel. score difference {worst:.1e}"
        )
    if args.out:
        Path(args.out).write_text(
            json.dumps(
                {
                    "rows": rows,
                    "decisions": args.decisions,
                    "numpy": np.__version__,
                    "commit": os.environ.get("JAXNAV_COMMIT"),
                    "base_tree": str(args.base_tree),
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
