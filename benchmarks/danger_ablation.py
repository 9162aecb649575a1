"""Where a contextual model's comfort comes from: its learned value, or the danger term in its lookahead reward.

    python benchmarks/danger_ablation.py --vanilla RUN --contextual RUN [--weight 3] [--seeds 5] [--out FILE.json]

Four DWA + SARL rows on the lab's 20 cases (test seeds, one shared compiled program): each model scoring with its
own training reward, and each with only the lookahead's ``danger_penalty`` swapped (the vanilla model given
``--weight``, the contextual one given 0). Prints the comfort and outcome columns; writes the lab results as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402

from eval import lab  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402


def with_danger(method, name: str, label: str, weight: float):
    plan, weights, reward = method.params
    reward = {**reward, "danger_penalty": jnp.float32(weight)}
    info = {**method.info, "reward": {k: float(v) for k, v in reward.items()}}
    return dataclasses.replace(method, name=name, label=label, params=(plan, weights, reward), info=info)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vanilla", required=True)
    parser.add_argument("--contextual", required=True)
    parser.add_argument("--weight", type=float, default=3.0, help="danger_penalty given to the vanilla lookahead")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    env = lab.make_lab_env()
    vanilla = lab.method_from_run(env, args.vanilla, "vanilla")
    contextual = lab.method_from_run(env, args.contextual, "contextual")
    methods = [vanilla, with_danger(vanilla, "vanilla_danger", f"vanilla, lookahead danger {args.weight:g}", args.weight),
               contextual, with_danger(contextual, "contextual_no_danger", "contextual, lookahead danger 0", 0.0)]
    results = lab.run_lab(methods, env=env, seeds=args.seeds, progress=True)
    columns = ("comfortable_encounter_rate", "comfortable_delivery", "dangerous", "success", "collision", "frozen")
    print("| method | " + " | ".join(columns) + " |")
    print("|---|" + "---:|" * len(columns))
    for method in methods:
        s = results.summary[method.name]["all"]
        print(f"| {method.label} | " + " | ".join(f"{s[c]['value']:.2f} [{s[c]['low']:.2f}, {s[c]['high']:.2f}]"
                                                   for c in columns) + " |")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        summary = {m.name: results.summary[m.name] for m in methods}
        Path(args.out).write_text(json.dumps({"methods": results.methods, "seeds": args.seeds, "summary": summary,
                                              "provenance": provenance()}, indent=1, default=float))


if __name__ == "__main__":
    main()
