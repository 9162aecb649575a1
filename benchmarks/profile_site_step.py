"""Where a construction-site step spends its time: each part of ``SiteEnv.step`` jitted and timed alone.

``python benchmarks/profile_site_step.py --batch 65536 --crowd-model social_force orca --json OUT.json``

Every part runs vmapped over ``--batch`` envs drawn from a layout pool, on the states of a fresh
reset (inputs of a later part, such as the workers' next states for ``outcome``, are computed
once beforehand and passed in, so each row times that part only). XLA fuses across parts inside
the real step, so the rows need not add up to ``step``; they say which parts matter. Timed alone,
``step`` also writes a fresh copy of the whole state (~196 KB per env, most of it the layout's
navigation fields), which the rollout's loop updates in place, so it can exceed a rollout step. ``rollout``
is the auto-resetting ``jaxnav bench env --scenario site`` loop (random window actions), and
``reset`` is the per-env cost of a fresh episode (what finished envs pay).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs import site  # noqa: E402
from envs import site_layout as sl  # noqa: E402
from eval.throughput import make_rollout, make_site_rollout, random_window_action  # noqa: E402


def _best(fn, args, repeats: int) -> tuple[float, float]:
    """``(compile + first call, best of repeats)`` in seconds."""
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return first, best


def profile(batch: int, crowd_model: str, repeats: int = 3, rollout_steps: int = 20, pool_size: int = 8) -> list[dict]:
    env = site.SiteEnv(max_workers=4, layout_config=sl.DEFAULT_CONFIG, num_clutter_entities=8)
    params = env.make_params(workers=dict(num_workers=4, crowd_model=crowd_model))
    params = env.with_layout_pool(params, jax.random.key(0), pool_size)
    keys = jax.random.split(jax.random.key(1), batch)
    vmap = lambda f: jax.jit(jax.vmap(f))  # noqa: E731
    obs, state = vmap(lambda k: env.reset(k, params))(keys)
    actions = vmap(lambda k, o: random_window_action(k, o.robot, params))(keys, obs)
    workers_next = vmap(lambda s: env.worker_step(s, params))(state)
    robot_next = vmap(lambda s, a: env.robot_next(s.robot, a, params))(state, actions)
    parts = {
        "step": (vmap(lambda k, s, a: env.step(k, s, a, params)), (keys, state, actions)),
        "worker_edges": (vmap(lambda s: env.worker_edges(s, params)), (state,)),
        "worker_step": (vmap(lambda s: env.worker_step(s, params)), (state,)),
        "outcome": (vmap(lambda s, w, r: env.outcome(s, w, r, params)), (state, workers_next, robot_next)),
        "sense": (vmap(lambda k, s, r, w: env._sense(k, s.sensor, r, w, env.site_map(s, params).layout,
                                                               params)),
                  (keys, state, robot_next, workers_next)),
        "entities": (vmap(lambda s, r: env._entities(env.site_map(s, params).layout, r.position, params)),
                     (state, robot_next)),
        "observe": (vmap(env.observe), (state,)),
        "reset": (vmap(lambda k: env.reset(k, params)), (keys,)),
    }
    rows = []
    for name, (fn, args) in parts.items():
        first, best = _best(fn, args, repeats)
        rows.append(dict(part=name, batch=batch, crowd_model=crowd_model, seconds=best, us_per_env=best / batch * 1e6,
                         compile_s=first - best))
        print(f"  {crowd_model:12s} {name:13s} {best * 1e3:9.3f} ms  {best / batch * 1e9:9.1f} ns/env", flush=True)
    rollout = make_site_rollout(env, params, batch, rollout_steps)
    first, best = _best(lambda k: rollout(k), (jax.random.key(2),), repeats)
    rows.append(dict(part="rollout", batch=batch, crowd_model=crowd_model, seconds=best / rollout_steps,
                     us_per_env=best / rollout_steps / batch * 1e6, compile_s=first - best,
                     steps_per_second=batch * rollout_steps / best))
    print(f"  {crowd_model:12s} rollout       {batch * rollout_steps / best:12.0f} steps/s", flush=True)
    return rows


ABLATIONS = {  # rollout variants: what the step costs without a part (SiteEnv options, layout config changes)
    "no_sensing": (dict(sensing_on=False), {}),
    "no_occlusion": (dict(occlusion=False), {}),
    "no_entities": (dict(num_clutter_entities=0), {}),
    "coarse_nav_fields": ({}, dict(nav_resolution=5.0)),  # 7 x 9 navigation cells instead of 70 x 90
    "reset_chunk_1_8": ({}, {}),  # VmapAutoReset resetting up to 1/8 of the batch per loop trip (default 1/32)
    "reset_chunk_1_128": ({}, {}),
}
RESET_CHUNKS = {"reset_chunk_1_8": 1 / 8, "reset_chunk_1_128": 1 / 128}


def ablate(batch: int, crowd_model: str, names, repeats: int = 3, rollout_steps: int = 20, pool_size: int = 8):
    import dataclasses

    rows = []
    for name in names:
        env_options, layout_changes = ABLATIONS[name]
        config = dataclasses.replace(sl.DEFAULT_CONFIG, **layout_changes)
        env = site.SiteEnv(max_workers=4, layout_config=config, **{"num_clutter_entities": 8, **env_options})
        params = env.make_params(workers=dict(num_workers=4, crowd_model=crowd_model))
        params = env.with_layout_pool(params, jax.random.key(0), pool_size)
        rollout = make_rollout(env, params, batch, rollout_steps,
                               lambda key, obs, p: random_window_action(key, obs.robot, p),
                               reset_chunk_fraction=RESET_CHUNKS.get(name, 1 / 32))
        first, best = _best(lambda k: rollout(k), (jax.random.key(2),), repeats)
        rows.append(dict(part=f"rollout {name}", batch=batch, crowd_model=crowd_model, seconds=best / rollout_steps,
                         us_per_env=best / rollout_steps / batch * 1e6, compile_s=first - best,
                         steps_per_second=batch * rollout_steps / best))
        print(f"  {crowd_model:12s} rollout {name:18s} {batch * rollout_steps / best:12.0f} steps/s", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--crowd-model", nargs="+", default=["social_force", "orca"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ablate", nargs="*", default=[], choices=sorted(ABLATIONS),
                        help="also time the rollout without these parts (first crowd model only)")
    parser.add_argument("--skip-parts", action="store_true", help="time only the --ablate rollouts")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    rows = []
    for model in [] if args.skip_parts else args.crowd_model:
        rows += profile(args.batch, model, args.repeats)
    if args.ablate:
        rows += ablate(args.batch, args.crowd_model[0], args.ablate, args.repeats)
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"site step parts, batch {args.batch} ({jax.devices()[0].device_kind})")
    for column in ("crowd model", "part", "ms per batch", "ns per env", "compile s"):
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(row["crowd_model"], row["part"], f"{row['seconds'] * 1e3:.3f}", f"{row['us_per_env'] * 1e3:.1f}",
                      f"{row['compile_s']:.1f}")
    Console().print(table)
    if args.json:
        from jaxnav.provenance import provenance

        Path(args.json).write_text(json.dumps({"rows": rows, "provenance": provenance()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
