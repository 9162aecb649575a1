"""The fused SARL kernel against the Flax network: error, then value-network throughput per kernel variant.

    python benchmarks/bench_fused_sarl.py --sets 5308416 --out fused.json   # 65,536 decisions x 81 candidates

For every variant: the relative error ``|V - V_ref| / |V_ref|`` against the float32 Flax network (highest
precision products) on fresh random inputs (an unwritten or misplaced output shows there as a large error);
then the median time of the value computation over ``--sets`` candidate sets of
5 workers, as sets/s, decisions/s (81 sets per decision) and the logical TFLOP/s (unpadded SARL MACs x 2).
The Flax network in bfloat16 and float32 is the baseline in the same process. Prints a table; writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxnav import fused_sarl, value_networks, wgmma_sarl  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402

VARIANTS = {
    "c64_w4": fused_sarl.KernelConfig(block_sets=64, num_warps=4),
    "c64_w8": fused_sarl.KernelConfig(block_sets=64, num_warps=8),
    "c128_w8": fused_sarl.KernelConfig(block_sets=128, num_warps=8),
    "c32_w4": fused_sarl.KernelConfig(block_sets=32, num_warps=4),
    "c64_w4_binary": fused_sarl.KernelConfig(block_sets=64, num_warps=4, split="binary"),
    "c128_w8_binary": fused_sarl.KernelConfig(block_sets=128, num_warps=8, split="binary"),
    "c64_w4_recompute": fused_sarl.KernelConfig(block_sets=64, num_warps=4, order="recompute"),
    "c128_w4": fused_sarl.KernelConfig(block_sets=128, num_warps=4),
    "c64_w4_cached": fused_sarl.KernelConfig(block_sets=64, num_warps=4, cache_weights=True),
    "c64_w4_layer": fused_sarl.KernelConfig(block_sets=64, num_warps=4, order="layer", cache_weights=True),
    "c32_w4_layer": fused_sarl.KernelConfig(block_sets=32, num_warps=4, order="layer", cache_weights=True),
    "c64_w8_layer": fused_sarl.KernelConfig(block_sets=64, num_warps=8, order="layer", cache_weights=True),
    "c128_w8_layer": fused_sarl.KernelConfig(block_sets=128, num_warps=8, order="layer", cache_weights=True),
    # after session 24's H100 call (c32_w4 and c64_w4_binary twice as fast as c64_w4: smaller tiles win)
    "c32_w4_binary": fused_sarl.KernelConfig(block_sets=32, num_warps=4, split="binary"),
    "c16_w4": fused_sarl.KernelConfig(block_sets=16, num_warps=4),
    "c16_w4_binary": fused_sarl.KernelConfig(block_sets=16, num_warps=4, split="binary"),
    "c32_w2_binary": fused_sarl.KernelConfig(block_sets=32, num_warps=2, split="binary"),
    "c16_w2_binary": fused_sarl.KernelConfig(block_sets=16, num_warps=2, split="binary"),
    "c32_w8": fused_sarl.KernelConfig(block_sets=32, num_warps=8),
    "c64_w8_binary": fused_sarl.KernelConfig(block_sets=64, num_warps=8, split="binary"),
    "c32_w4_recompute": fused_sarl.KernelConfig(block_sets=32, num_warps=4, order="recompute"),
    "c64_w4_recompute_binary": fused_sarl.KernelConfig(block_sets=64, num_warps=4, order="recompute", split="binary"),
    # session 29: mlp1 in a kernel of its own (row blocks), the rest in a second (set blocks)
    "two_r128_c32_w4": fused_sarl.KernelConfig(block_sets=32, num_warps=4, order="two_pass", row_block=128),
    "two_r64_c32_w4": fused_sarl.KernelConfig(block_sets=32, num_warps=4, order="two_pass", row_block=64),
    "two_r128_c64_w4": fused_sarl.KernelConfig(block_sets=64, num_warps=4, order="two_pass", row_block=128),
    "two_r128_c32_w4_binary": fused_sarl.KernelConfig(block_sets=32, num_warps=4, order="two_pass", row_block=128,
                                                      split="binary"),
    "two_r128_c64_w8": fused_sarl.KernelConfig(block_sets=64, num_warps=8, order="two_pass", row_block=128),
    # after session 29's trace (mlp1 is 37 % of the XLA network's time): mlp1 as a kernel, the rest as XLA ops
    "mlp1k_r128_w8": fused_sarl.KernelConfig(num_warps=8, order="mlp1_kernel", row_block=128),
    "mlp1k_r128_w4": fused_sarl.KernelConfig(num_warps=4, order="mlp1_kernel", row_block=128),
    "mlp1k_r64_w4": fused_sarl.KernelConfig(num_warps=4, order="mlp1_kernel", row_block=64),
    "mlp1k_r128_w8_binary": fused_sarl.KernelConfig(num_warps=8, order="mlp1_kernel", row_block=128, split="binary"),
    "mlp1k_r256_w8": fused_sarl.KernelConfig(num_warps=8, order="mlp1_kernel", row_block=256),
    # session 30: the per-worker layers as one Hopper (Mosaic GPU, wgmma) kernel, weights in shared memory
    # (session 30's names; session 31 made two warpgroups, width 112 the default)
    "wgmma": wgmma_sarl.WgmmaConfig(registers=False, width=128, warpgroups=1),
    "wgmma_regs": wgmma_sarl.WgmmaConfig(registers=True, width=128, warpgroups=1),
    "wgmma_w112_regs": wgmma_sarl.WgmmaConfig(registers=True, width=112, warpgroups=1),
    "wgmma_w112_keep": wgmma_sarl.WgmmaConfig(registers=True, width=112, keep_embeddings=True, warpgroups=1),
    # session 31: two warpgroups a program over the shared weights (one's products overlap the other's epilogues)
    "wgmma_w112_wg2": wgmma_sarl.WgmmaConfig(registers=True, width=112, warpgroups=2, tail="xla"),
    # session 32: mlp2's last layer and mlp3 as a second kernel (the trace put the XLA tail at 5.5 ms of 27.6)
    "wgmma_w112_wg2_tailk": wgmma_sarl.WgmmaConfig(registers=True, width=112, warpgroups=2),  # = WgmmaConfig()
    "wgmma_w112_wg2_tailk1": wgmma_sarl.WgmmaConfig(registers=True, width=112, warpgroups=1),
}


def kernel_values(name):
    """The value function of a variant: ``(params, state, mask) -> values`` in bf16 products."""
    config = VARIANTS[name]
    if isinstance(config, wgmma_sarl.WgmmaConfig):
        return lambda p, s, m: wgmma_sarl.sarl_values(p, s, m, config)
    return lambda p, s, m: fused_sarl.sarl_values(p, s, m, jnp.bfloat16, config)


def value_kernel_name(name) -> str:
    return "wgmma" if isinstance(VARIANTS[name], wgmma_sarl.WgmmaConfig) else "fused"


def logical_macs(params, workers: int) -> int:
    """Multiply-adds of one SARL set without padding (mlp2's last layer and the g-part once per set)."""
    tree = params["params"]
    size = lambda layer: math.prod(layer["kernel"].shape)  # noqa: E731
    per_worker = sum(size(layer) for layer in tree["mlp1"].values())
    attention = tree["attention"]
    first = attention["dense_0"]["kernel"]
    half = first.shape[0] // 2
    per_worker += half * first.shape[1] + sum(size(layer) for name, layer in attention.items() if name != "dense_0")
    mlp2 = [tree["mlp2"][k] for k in sorted(tree["mlp2"])]
    per_worker += sum(size(layer) for layer in mlp2[:-1])
    per_set = half * first.shape[1] + size(mlp2[-1]) + sum(size(layer) for layer in tree["mlp3"].values())
    return workers * per_worker + per_set


def random_inputs(key, sets: int, workers: int):
    k_state, k_mask = jax.random.split(key)
    state = jax.random.normal(k_state, (sets, workers, 13), jnp.float32)
    mask = jax.random.uniform(k_mask, (sets, workers)) < 0.8
    return state, mask


def median_time(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sets", type=int, default=81 * 4096, help="candidate sets per timed call")
    parser.add_argument("--check-sets", type=int, default=81 * 512, help="sets in the error check")
    parser.add_argument("--workers", type=int, default=5)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--policy-batch", type=int, default=0,
                        help="then time full planner decisions (jaxnav bench policy) at this batch, the Flax network "
                        "against the fastest correct variant, bfloat16")
    parser.add_argument("--policy-variants", nargs="+", default=["holonomic81_privileged", "husky_lattice_constvel"])
    parser.add_argument("--no-float32", action="store_true", help="skip the float32 rows")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    net32 = value_networks.make_value_network("sarl")
    net16 = value_networks.make_value_network("sarl", dtype=jnp.bfloat16)
    params = value_networks.init_params(net32, jax.random.key(0), args.workers)
    macs = logical_macs(params, args.workers)
    check_state, check_mask = random_inputs(jax.random.key(1), args.check_sets, args.workers)
    with jax.default_matmul_precision("highest"):
        reference = jax.jit(net32.apply)(params, check_state, check_mask)
    state, mask = random_inputs(jax.random.key(2), args.sets, args.workers)

    rows = []

    def record(name, fn, dtype):
        row = {"variant": name, "dtype": jnp.dtype(dtype).name}
        try:
            start = time.perf_counter()
            values = jax.block_until_ready(fn(params, check_state, check_mask))
            row["compile_s"] = time.perf_counter() - start
            row["finite"] = bool(jnp.all(jnp.isfinite(values)))
            row["rel_error"] = float(jnp.linalg.norm(values - reference) / jnp.linalg.norm(reference))
            seconds = median_time(fn, (params, state, mask), args.repeats)
            row.update(seconds=seconds, sets_per_s=args.sets / seconds, decisions_per_s=args.sets / 81 / seconds,
                       logical_tflops=2 * macs * args.sets / seconds / 1e12)
        except Exception as error:  # a variant that does not compile is reported, not fatal
            row["error"] = f"{type(error).__name__}: {str(error)[:400]}"
            traceback.print_exc()
        rows.append(row)
        print(json.dumps(row), flush=True)

    record("flax", jax.jit(net16.apply), jnp.bfloat16)
    if not args.no_float32:
        record("flax", jax.jit(net32.apply), jnp.float32)
    for name in args.variants:
        record(name, jax.jit(kernel_values(name)), jnp.bfloat16)
    if not args.no_float32:
        fn = jax.jit(lambda p, s, m: fused_sarl.sarl_values(p, s, m, jnp.float32, VARIANTS["c32_w4"]))
        record("c32_w4", fn, jnp.float32)

    print(f"\nSARL value of {args.sets:,} sets x {args.workers} workers on {jax.devices()[0].device_kind}; "
          f"{macs:,} logical MACs per set")
    print(f"{'variant':>18} {'dtype':>9} {'rel err':>9} {'ms':>8} {'decisions/s':>13} {'TFLOP/s':>8} {'compile':>8}")
    for row in rows:
        if "error" in row:
            print(f"{row['variant']:>18} {row['dtype']:>9}  failed: {row['error'][:90]}")
            continue
        print(f"{row['variant']:>18} {row['dtype']:>9} {row['rel_error']:9.2e} {1e3 * row['seconds']:8.2f} "
              f"{row['decisions_per_s']:13,.0f} {row['logical_tflops']:8.1f} {row['compile_s']:8.1f}")
    policy_rows = []
    good = [r for r in rows if r["variant"] in VARIANTS and r["dtype"] == "bfloat16" and "error" not in r
            and r["rel_error"] < 2e-2]
    if args.policy_batch and good:
        from eval.throughput import bench_policy

        best = max(good, key=lambda r: r["sets_per_s"])["variant"]
        for variant in args.policy_variants:
            policy_rows += bench_policy([args.policy_batch], variant, "bfloat16", inner=10, repeats=3)
            policy_rows += bench_policy([args.policy_batch], variant, "bfloat16", inner=10, repeats=3,
                                        value_kernel=value_kernel_name(best), kernel_config=VARIANTS[best])
        print(f"\nfull decisions at batch {args.policy_batch:,}, bfloat16 (fused: {best})")
        for row in policy_rows:
            print(f"{row['variant']:>24} {row['value_kernel']:>6} {row['decisions_per_second']:13,.0f} decisions/s "
                  f"(compile {row['compile_s']:.1f} s)")
    if args.out:
        Path(args.out).write_text(json.dumps({"policy_rows": policy_rows,
            "benchmark": "fused_sarl", "sets": args.sets, "workers": args.workers, "logical_macs_per_set": macs,
            "variants": {k: dataclasses.asdict(v) for k, v in VARIANTS.items()}, "rows": rows,
            "provenance": provenance()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
