"""Pool lab results of several training seeds: per-seed values and Wilson intervals over all episodes.

    python benchmarks/pool_lab_seeds.py LAB.json [LAB.json ...] [--methods vanilla contextual]

Each file is a ``jaxnav eval lab --out`` result of one training seed (the same cases and test seeds). Rates are
pooled as hits / trials over the files (episodes, or encounters for the comfortable-encounter rate); the interval
treats every episode as independent, so it ignores the seed-to-seed spread, which the per-seed values show.
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.stats import wilson_interval  # noqa: E402

METRICS = (("comfortable_delivery", "comf. delivery"), ("comfortable_encounter_rate", "comf. encounter"),
           ("success", "success"), ("collision", "collision"), ("frozen", "freeze"))
SCOPES = (("all", "all"), ("scenario1", "send / summon"), ("scenario2", "accompany"))


def pooled_rows(results: list[dict], methods) -> list[str]:
    rows = []
    for scope, label in SCOPES:
        for method in methods:
            cells = []
            for key, _ in METRICS:
                per_seed = [r["summary"][method][scope][key] for r in results]
                hits = sum(round(p["value"] * p["n"]) for p in per_seed)
                value, low, high = wilson_interval(hits, sum(p["n"] for p in per_seed), 0.95)
                seeds = " / ".join(f"{p['value']:.2f}" for p in per_seed)
                cells.append(f"{value:.2f} [{low:.2f}, {high:.2f}] ({seeds})")
            rows.append(f"| {method} | {label} | " + " | ".join(cells) + " |")
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/pool_lab_seeds.py", description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="lab result JSON files, one per training seed")
    parser.add_argument("--methods", nargs="+", default=["vanilla", "contextual"])
    args = parser.parse_args(argv)
    results = [json.loads(Path(f).read_text()) for f in args.results]
    missing = [(f, m) for f, r in zip(args.results, results) for m in args.methods if m not in r.get("summary", {})]
    if missing:
        parser.error(f"methods missing from results: {missing}")
    print("| method | scope | " + " | ".join(label for _, label in METRICS) + " |")
    print("|---|---|" + "---|" * len(METRICS))
    print("\n".join(pooled_rows(results, args.methods)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
