"""Times the full lab benchmark (both scenarios, 20 cases, every available method); prints a table, writes JSON.

    python benchmarks/bench_eval.py --seeds 100 --vanilla RUN_DIR --contextual RUN_DIR \
        --out benchmarks/results/bench_eval_gpu.json [--report runs/lab_report]

Methods without a run directory (vanilla / contextual) are left out with a note. Each method is one
program compiled ahead of time (compile and run timed apart), vmapped over cases x seeds, optionally
run in ``--chunk`` equal batches. Layout generation (one feasible layout per case) is timed apart.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval import lab  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100, help="test seeds per case (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="test-stream seed")
    parser.add_argument("--methods", nargs="+", default=list(lab.LAB_METHODS), help=f"from {lab.LAB_METHODS}")
    parser.add_argument("--vanilla", default=None, help="run directory of the vanilla SARL")
    parser.add_argument("--contextual", default=None, help="run directory of the contextual SARL")
    parser.add_argument("--cases", nargs="+", default=None, help="case names (default: all 20)")
    parser.add_argument("--chunk", type=int, default=None, help="episodes per batch (default: all at once)")
    parser.add_argument("--steps", type=int, default=None, help="horizon override (default: time limit)")
    parser.add_argument("--out", default=None, help="JSON file (default benchmarks/results/bench_eval.json)")
    parser.add_argument("--report", default=None, help="also write the full report into this folder")
    args = parser.parse_args(argv)

    cases = lab.LAB_CASES
    if args.cases:
        known = {c.name: c for c in lab.LAB_CASES}
        unknown = [n for n in args.cases if n not in known]
        if unknown:
            parser.error(f"unknown case(s) {unknown}; known: {sorted(known)}")
        cases = tuple(known[n] for n in args.cases)
    env = lab.make_lab_env()
    try:
        methods, notes = lab.load_methods(env, args.methods, {"vanilla": args.vanilla, "contextual": args.contextual})
    except ValueError as error:
        parser.error(str(error))
    for note in notes:
        print(f"note: {note}")
    start = time.perf_counter()
    setup = lab.build_cases(env, cases, num_steps=args.steps)
    build_s = time.perf_counter() - start
    print(f"{len(cases)} cases built (layouts generated) in {build_s:.1f} s; horizon {setup.num_steps} steps", flush=True)
    start = time.perf_counter()
    results = lab.run_lab(methods, setup=setup, seeds=args.seeds, seed=args.seed, chunk=args.chunk, progress=True,
                          notes=notes, keep_logs=args.report is not None)
    total_s = time.perf_counter() - start
    info = provenance()

    episodes = len(cases) * args.seeds
    print(f"\n| method | episodes | steps | compile s | run s | episodes/s | env steps/s |   ({info['device']}, "
          f"jax {info['jax']}, {args.seeds} seeds/case)")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, t in results.timing.items():
        print(f"| {name} | {t['episodes']} | {t['num_steps']} | {t['compile_s']:.1f} | {t['run_s']:.2f} | "
              f"{t['episodes_per_s']:,.1f} | {t['steps_per_s']:,.0f} |")
    print(f"total (all methods, compile + run + metrics): {total_s:.1f} s; layouts {build_s:.1f} s; "
          f"compilation {results.phases['compile_wall_s']:.1f} s wall, {results.phases['compile_workers']} at a time")
    for table in ("I", "II"):
        print(f"\nTable {table} (all cases)\n" + lab.markdown_table(results, table))

    out = Path(args.out or "benchmarks/results/bench_eval.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = {scope: {t: lab.table_rows(results, t, scope) for t in ("I", "II")}
            for scope in ("all", "scenario1", "scenario2") if scope in results.summary[methods[0].name]}
    payload = {"benchmark": "eval_lab", "cases": [c.name for c in cases], "seeds_per_case": args.seeds,
               "episodes_per_method": episodes, "seed": args.seed, "num_steps": setup.num_steps, "chunk": args.chunk,
               "layout_build_s": build_s, "total_s": total_s, "timing": results.timing,
               "phases": results.phases, "tables": rows,
               "notes": notes, "methods": results.methods, "provenance": info}
    from eval.report import json_safe

    out.write_text(json.dumps(json_safe(payload), indent=2, allow_nan=False))
    print(f"wrote {out}")
    if args.report:
        from eval.report import write_report

        write_report(results, args.report)
        print(f"wrote the report into {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
