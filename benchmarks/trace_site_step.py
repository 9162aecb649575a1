"""Device time of an auto-resetting construction-site rollout, by the source line each kernel came from.

``python benchmarks/trace_site_step.py --batch 65536 --crowd-model social_force --json OUT.json``

Runs ``--steps`` steps of ``--batch`` auto-resetting site envs (random window actions, the loop of
``jaxnav bench env --scenario site``, reset kept out of the timed call) under ``jax.profiler``, then
sums the device time of every kernel by the HLO instruction it ran (the trace's ``hlo_op``), grouped
by that instruction's JAX name stack: the step's named scopes (``worker_step``, ``outcome``, ``sense``,
``entities``, ``observe``, ``auto_reset``...) and the primitive. Kernels per step say whether the step
is launch-bound (a few microseconds each) or work-bound; the tables say which parts cost the time.
On a GPU, kernels that XLA launches as CUDA graphs are reported under their own (fusion) names; run with
``XLA_FLAGS=--xla_gpu_enable_command_buffer=`` if a trace still shows ``command_buffer`` rows.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from envs import site  # noqa: E402
from envs import site_layout as sl  # noqa: E402
from envs.wrappers import VmapAutoReset  # noqa: E402
from eval.throughput import random_window_action  # noqa: E402

_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = ")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_TRANSFORM = re.compile(r"^(jit|pjit|vmap|jvp|transpose|checkpoint|remat|custom_jvp_call|custom_vjp_call)\(.*\)$"
                        r"|^(while|body|cond|closed_call|eval_jaxpr|branch_\d+_fun)$")


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """``instruction name -> op_name`` (JAX's name stack: transformations, named scopes, primitive) of
    every instruction of an optimized HLO module, a fusion taking its fused root's when it has none."""
    names, roots, calls = {}, {}, {}
    computation = None
    for line in hlo_text.splitlines():
        header = re.match(r"^\s*(?:ENTRY )?%?([\w.\-]+) \(.*\) -> .*\{\s*$", line)
        if header:
            computation = header.group(1)
            continue
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        name = match.group(1)
        called = re.search(r"calls=%?([\w.\-]+)", line)
        if called:
            calls[name] = called.group(1)
        op_name = _OP_NAME.search(line)
        if op_name:
            names[name] = op_name.group(1)
        if line.lstrip().startswith("ROOT") and computation is not None:
            roots[computation] = name
    for name, computation in calls.items():
        root, seen = roots.get(computation), 0
        while root is not None and root not in names and root in calls and seen < 8:
            root, seen = roots.get(calls[root]), seen + 1
        if root in names and (name not in names or "/" not in names[name].rstrip("/")):
            names[name] = names[root]
    return names


def _instruction(kernel: str, op_names: dict[str, str]) -> str:
    """The HLO instruction a kernel name stands for (kernels are named after their fusion, ``.`` -> ``_``)."""
    for candidate in (kernel, re.sub(r"_(\d+)$", r".\1", kernel), kernel.split("(")[0].strip()):
        if candidate in op_names:
            return candidate
    return kernel


def scope_of(op_name: str, scopes: frozenset = frozenset()) -> tuple[str, str]:
    """``(part, detail)`` of an op_name: the outermost named scope (``(top)`` if none) and the scopes
    below it down to the primitive, transformations (jit, vmap, while bodies...) dropped. A name that
    ends at a scope in ``scopes`` (a fusion labelled by the call it came from) is that scope's."""
    kept = _components(op_name)
    if len(kept) == 1 and kept[0] in scopes:
        return kept[0], "(fused)"
    if len(kept) <= 1:
        return "(top)", "/".join(kept) or "(unnamed)"
    return kept[0], "/".join(kept[1:])


def _components(op_name: str) -> list[str]:
    kept = []
    for component in op_name.split("/"):
        scoped = re.match(r"^vmap\(([A-Za-z]\w*)\)$", component)  # a named scope inside vmap: vmap(scope)
        if scoped:
            kept.append(scoped.group(1))
        elif component and not _TRANSFORM.match(component):
            kept.append(component)
    return kept


def device_kernels(trace_dir: Path) -> list[tuple[str, float]]:
    """``(instruction, microseconds)`` of every device kernel in the perfetto trace under ``trace_dir``
    (host thunks on a CPU backend). A kernel launched from a CUDA graph (XLA's command buffers) carries
    the command buffer as its ``hlo_op``: its own name (its fusion's) is used instead."""
    trace = next(trace_dir.rglob("perfetto_trace.json.gz"))
    events = json.load(gzip.open(trace))
    events = events["traceEvents"] if isinstance(events, dict) else events
    processes = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    on_device = any("GPU" in n or "/device:" in n for n in processes.values())
    kernels = []
    for e in events:
        process = processes.get(e.get("pid"), "")
        if e.get("ph") != "X" or (on_device and not ("GPU" in process or "/device:" in process)):
            continue
        op = e.get("args", {}).get("hlo_op")
        if op is None and not on_device:
            continue  # host bookkeeping, not a thunk
        if op is None or op.startswith("command_buffer"):
            op = e.get("name", "?")
        kernels.append((op, float(e["dur"])))
    return kernels


def device_time_by_scope(kernels: list[tuple[str, float]], op_names: dict[str, str]):
    """``(by_part, by_detail, by_kernel, total_us, leaf_kernels)``: the kernels' device time and count summed
    by outermost named scope, by ``(scope, detail)`` (:func:`scope_of`) and by kernel, each ``key -> [us, n]``."""
    scopes = frozenset(c for name in op_names.values() for c in _components(name)[:-1])
    # a CPU trace also times control flow (a while thunk spans its body's thunks): leaves only
    kernels = [(op, us) for op, us in kernels if not re.match(r"^(while|conditional|call)[._]\d", op)]
    by_part: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    by_detail: dict[tuple[str, str], list[float]] = collections.defaultdict(lambda: [0.0, 0])
    raw: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    for op, us in kernels:
        part, detail = scope_of(op_names.get(_instruction(op, op_names), op), scopes)
        for table, key in ((raw, op), (by_part, part), (by_detail, (part, detail))):
            table[key][0] += us
            table[key][1] += 1
    return by_part, by_detail, raw, sum(us for _, us in kernels), kernels


def trace(batch: int, crowd_model: str, steps: int, pool_size: int, out_dir: Path) -> dict:
    env = site.SiteEnv(max_workers=4, layout_config=sl.DEFAULT_CONFIG, num_clutter_entities=8)
    params = env.make_params(workers=dict(num_workers=4, crowd_model=crowd_model))
    params = env.with_layout_pool(params, jax.random.key(0), pool_size)
    batched = VmapAutoReset(env)
    obs, state = jax.jit(lambda k: batched.reset(jax.random.split(k, batch), params))(jax.random.key(1))

    def run(carry, key):
        def step(carry, step_key):
            obs, state = carry
            action_key, env_key = jax.random.split(step_key)
            with jax.named_scope("random_action"):
                actions = jax.vmap(lambda k, o: random_window_action(k, o.robot, params))(
                    jax.random.split(action_key, batch), obs)
            obs, state, reward, terminated, truncated, _ = batched.step(jax.random.split(env_key, batch), state,
                                                                        actions, params)
            return (obs, state), jax.numpy.sum(terminated | truncated)

        return jax.lax.scan(step, carry, jax.random.split(key, steps))

    compiled = jax.jit(run, donate_argnums=0).lower((obs, state), jax.random.key(2)).compile()
    op_names = hlo_op_names(compiled.as_text())
    carry, _ = jax.block_until_ready(compiled((obs, state), jax.random.key(3)))  # warm
    start = time.perf_counter()
    carry, episodes = jax.block_until_ready(compiled(carry, jax.random.key(4)))
    untraced_s = time.perf_counter() - start
    with jax.profiler.trace(str(out_dir), create_perfetto_trace=True):
        carry, episodes = jax.block_until_ready(compiled(carry, jax.random.key(5)))
    by_part, by_detail, raw, total_us, kernels = device_time_by_scope(device_kernels(out_dir), op_names)
    row = lambda key, us, n: dict(scope=key, us_per_step=us / steps, kernels_per_step=n / steps,  # noqa: E731
                                  share=us / max(total_us, 1e-9))
    parts = [row(k, us, n) for k, (us, n) in sorted(by_part.items(), key=lambda kv: -kv[1][0])]
    details = [row("/".join(k), us, n) for k, (us, n) in sorted(by_detail.items(), key=lambda kv: -kv[1][0])]
    heaviest = [dict(row(k, us, n), op_name=op_names.get(_instruction(k, op_names), ""))
                for k, (us, n) in sorted(raw.items(), key=lambda kv: -kv[1][0])[:60]]
    return dict(batch=batch, crowd_model=crowd_model, steps=steps, device=jax.devices()[0].device_kind,
                steps_per_second=batch * steps / untraced_s, kernel_us_per_step=total_us / steps,
                kernels_per_step=len(kernels) / steps, episodes=int(episodes.sum()), parts=parts, details=details,
                heaviest_kernels=heaviest)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--crowd-model", default="social_force")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--pool-size", type=int, default=8)
    parser.add_argument("--top", type=int, default=30, help="scope / primitive rows shown")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as out_dir:
        result = trace(args.batch, args.crowd_model, args.steps, args.pool_size, Path(out_dir))
    from rich.console import Console
    from rich.table import Table

    title = (f"site rollout, batch {args.batch}, {args.crowd_model} ({result['device']}): "
             f"{result['steps_per_second']:,.0f} steps/s untraced, {result['kernel_us_per_step']:,.0f} us "
             f"of kernels in {result['kernels_per_step']:.0f} launches per step")
    console = Console(width=160)
    for name, rows, count in (("part", result["parts"], None), ("part / scope / primitive", result["details"], args.top)):
        table = Table(title=title if name == "part" else None)
        for column in (name, "us / step", "kernels / step", "share"):
            table.add_column(column, justify="left" if column == name else "right")
        for r in rows[:count]:
            table.add_row(r["scope"], f"{r['us_per_step']:.1f}", f"{r['kernels_per_step']:.1f}", f"{100 * r['share']:.1f} %")
        console.print(table)
    if args.json:
        from jaxnav.provenance import provenance

        Path(args.json).write_text(json.dumps({**result, "provenance": provenance()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
