"""Device time of batched planner decisions, by part: candidates, DWA mask, lookahead, value network.

``python benchmarks/trace_policy_decision.py --batch 65536 --variant holonomic81_privileged --dtype bfloat16``

Runs ``--inner`` chained decisions of ``--batch`` environments (the loop of ``jaxnav bench policy``) under
``jax.profiler`` and sums every kernel's device time by the planner's named scope it came from
(``Planner.decide``: ``candidates``, ``admissible``, ``lookahead``, ``value``; ``(top)`` is the argmax,
the loop and the robots' nudge). The ``value`` share says how far a faster value network alone could take
the decision rate (issue 3's target): ``decisions/s if value were free`` is the rate the other parts allow.
Uses the trace helpers of ``trace_site_step.py``; run with ``XLA_FLAGS=--xla_gpu_enable_command_buffer=`` on
a GPU so that kernels are reported under their own names.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from trace_site_step import device_kernels, device_time_by_scope, hlo_op_names  # noqa: E402

from eval.throughput import POLICY_VARIANTS, decision_step, policy_setup  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402


def trace(batch: int, variant: str, dtype: str, inner: int, value_kernel: str, out_dir: Path,
          kernel_config=None, hlo_path: str | None = None) -> dict:
    env, params, planner, plan_params, net_params = policy_setup(variant, dtype, value_kernel=value_kernel,
                                                                 kernel_config=kernel_config)
    step = decision_step(env, params, planner, plan_params, net_params)
    _, states = jax.jit(lambda k: jax.vmap(env.reset, (0, None))(jax.random.split(k, batch), params))(
        jax.random.key(1))

    def run(states):  # the resets stay out of the traced call
        return jax.lax.scan(step, states, None, length=inner)

    compiled = jax.jit(run).lower(states).compile()
    op_names = hlo_op_names(compiled.as_text())
    if hlo_path:  # the optimized module, to read what each traced kernel computes
        with gzip.open(hlo_path, "wt") as f:
            f.write(compiled.as_text())
    jax.block_until_ready(compiled(states))  # warm
    start = time.perf_counter()
    jax.block_until_ready(compiled(states))
    untraced_s = time.perf_counter() - start
    with jax.profiler.trace(str(out_dir), create_perfetto_trace=True):
        jax.block_until_ready(compiled(states))
    by_part, by_detail, _, total_us, _ = device_time_by_scope(device_kernels(out_dir), op_names)
    row = lambda key, us, n: dict(scope=key, us_per_decision_batch=us / inner, kernels=n / inner,  # noqa: E731
                                  share=us / max(total_us, 1e-9))
    parts = [row(k, us, n) for k, (us, n) in sorted(by_part.items(), key=lambda kv: -kv[1][0])]
    details = [row("/".join(k), us, n) for k, (us, n) in sorted(by_detail.items(), key=lambda kv: -kv[1][0])[:40]]
    value_us = by_part.get("value", [0.0, 0])[0]
    decisions_per_s = batch * inner / untraced_s
    without_value = batch * inner / max(1e-12, untraced_s * (1.0 - value_us / max(total_us, 1e-9)))
    config = None if kernel_config is None else dataclasses.asdict(kernel_config)
    return dict(batch=batch, variant=variant, dtype=dtype, value_kernel=value_kernel, kernel_config=config, inner=inner,
                device=jax.devices()[0].device_kind, decisions_per_second=decisions_per_s,
                decisions_per_second_if_value_free=without_value, kernel_us_per_decision_batch=total_us / inner,
                parts=parts, details=details, provenance=provenance())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--variant", default="holonomic81_privileged", choices=sorted(POLICY_VARIANTS))
    parser.add_argument("--dtype", default="bfloat16", choices=("float32", "bfloat16"))
    parser.add_argument("--value-kernel", default="xla", choices=("xla", "fused", "wgmma"))
    parser.add_argument("--wgmma-tail", default=None, choices=("kernel", "xla"),
                        help="with --value-kernel wgmma: where mlp2's last layer and mlp3 run (default: the kernel's)")
    parser.add_argument("--inner", type=int, default=5, help="chained decisions per traced call")
    parser.add_argument("--top", type=int, default=20, help="scope / primitive rows shown")
    parser.add_argument("--json", default=None)
    parser.add_argument("--hlo", default=None, help="write the compiled HLO module here (gzipped text)")
    args = parser.parse_args(argv)
    kernel_config = None
    if args.wgmma_tail is not None:
        if args.value_kernel != "wgmma":
            parser.error("--wgmma-tail needs --value-kernel wgmma")
        from jaxnav.wgmma_sarl import WgmmaConfig

        kernel_config = WgmmaConfig(tail=args.wgmma_tail)
    with tempfile.TemporaryDirectory() as out_dir:
        result = trace(args.batch, args.variant, args.dtype, args.inner, args.value_kernel, Path(out_dir),
                       kernel_config, args.hlo)
    from rich.console import Console
    from rich.table import Table

    kernel = args.value_kernel + (f" (tail {args.wgmma_tail})" if args.wgmma_tail else "")
    title = (f"{args.variant} {args.dtype} {kernel}, batch {args.batch} ({result['device']}): "
             f"{result['decisions_per_second']:,.0f} decisions/s untraced; "
             f"{result['decisions_per_second_if_value_free']:,.0f} if the value network were free")
    for name, rows in (("part", result["parts"]), ("part / primitive", result["details"][: args.top])):
        table = Table(title=title if name == "part" else None)
        for column in (name, "us per decision batch", "kernels", "share"):
            table.add_column(column, justify="left" if column == name else "right")
        for r in rows:
            table.add_row(r["scope"], f"{r['us_per_decision_batch']:,.1f}", f"{r['kernels']:.1f}", f"{r['share']:.1%}")
        Console(width=160).print(table)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
