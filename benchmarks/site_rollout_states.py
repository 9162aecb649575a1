"""Every state leaf of a short auto-resetting site rollout, saved by name: the check that a speed change
keeps the env's results (run it in two trees, then compare the two files with ``--compare``).

``python benchmarks/site_rollout_states.py OUT.npz [--crowd-model orca] [--batch 32] [--steps 40]``
``python benchmarks/site_rollout_states.py --compare A.npz B.npz``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rollout_states(crowd_model: str, batch: int, steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    from envs import site
    from eval.throughput import auto_reset_rollout, random_site_action

    env = site.SiteEnv(max_workers=4, num_clutter_entities=8, sensing_on=True)
    params = env.make_params(workers=dict(num_workers=4, crowd_model=crowd_model))
    params = env.with_layout_pool(params, jax.random.key(seed), 4)
    (obs, state), rewards = jax.jit(auto_reset_rollout(env, params, batch, steps, random_site_action))(
        jax.random.key(seed + 1)
    )
    leaves = {"rewards": rewards}
    # the layout, edges, pieces and goal's navigation field under the names of a state that held them (bf2d32b)
    site_map = jax.vmap(env.site_map, in_axes=(0, None))(state, params)
    layout = site_map.layout
    leaves["state.nav_field"], leaves["state.nav_moves"] = layout.nav_fields[:, 0], layout.nav_moves[:, 0]
    layout = layout.replace(nav_fields=None, nav_moves=None)
    state = state.replace(site_map=site_map.replace(layout=layout), layout_index=None)
    for prefix, tree in (("state", state), ("obs", obs)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            leaves[prefix + jax.tree_util.keystr(path).replace(".site_map", "")] = leaf
    return {
        name: np.asarray(jax.random.key_data(v) if jnp.issubdtype(v.dtype, jax.dtypes.prng_key) else v)
        for name, v in leaves.items()
    }


def compare(a: dict, b: dict) -> int:
    """Prints the leaves that differ (max abs difference); returns how many differ."""
    differ = 0
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            print(f"{name}: only in {'first' if name in a else 'second'}")
            differ += 1
        elif a[name].shape != b[name].shape:
            print(f"{name}: shape {a[name].shape} against {b[name].shape}")
            differ += 1
        elif not np.array_equal(a[name], b[name], equal_nan=True):
            diff = np.abs(a[name].astype(np.float64) - b[name].astype(np.float64))
            print(f"{name}: max abs difference {np.nanmax(diff):.3g}, {np.mean(diff > 0):.1%} of entries")
            differ += 1
    print(f"{len(set(a) | set(b))} leaves, {differ} differ")
    return differ


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?")
    parser.add_argument("--compare", nargs=2, metavar=("A", "B"))
    parser.add_argument("--crowd-model", default="social_force", choices=("orca", "social_force"))
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--steps", type=int, default=40)
    args = parser.parse_args(argv)
    if args.compare:
        sys.exit(1 if compare(*(dict(np.load(p)) for p in args.compare)) else 0)
    np.savez(args.out, **rollout_states(args.crowd_model, args.batch, args.steps))


if __name__ == "__main__":
    main()
