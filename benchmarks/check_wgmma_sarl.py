"""On a GPU: the wgmma value backend's SARL kernels' values against the float32 Flax network, per variant, and
the planner's path (features built from the agents) against the joint-state path, bit for bit.

    python benchmarks/check_wgmma_sarl.py [--sets 65536] [--json OUT]

Prints one row per variant (relative error against float32; the Flax bf16 network's for scale) and exits non-zero
when a variant is not within bf16 rounding or the two input paths differ.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxnav import value_networks  # noqa: E402
from jaxnav.features import joint_state  # noqa: E402
from jaxnav.provenance import provenance  # noqa: E402
from jaxnav.value_backends import wgmma  # noqa: E402
from tests.sarl_helpers import WORKERS, random_agents, random_sets, relative_error  # noqa: E402

VARIANTS = {
    "default": wgmma.WgmmaConfig(),
    "tail_xla": wgmma.WgmmaConfig(tail="xla"),
    "one_warpgroup": wgmma.WgmmaConfig(warpgroups=1),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=65536)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    network = value_networks.make_value_network("sarl")
    params = value_networks.init_params(network, jax.random.key(0), WORKERS)
    state, mask = random_sets(jax.random.key(1), args.sets)
    reference = jax.jit(network.apply)(params, state, mask)
    bf16 = jax.jit(value_networks.make_value_network("sarl", dtype=jnp.bfloat16).apply)(params, state, mask)
    rows, ok = [], True
    bf16_error = float(relative_error(bf16, reference))
    rows.append(dict(variant="flax_bf16", relative_error=bf16_error))
    for name, config in VARIANTS.items():
        values = jax.jit(lambda p, s, m: wgmma.sarl_values(p, s, m, config))(params, state, mask)
        error = float(relative_error(values, reference))
        ok &= bool(np.isfinite(error) and error < 1.5 * bf16_error)
        rows.append(dict(variant=name, relative_error=error, config=dataclasses.asdict(config)))
    robot, humans = random_agents(jax.random.key(2), args.sets)
    agents = jax.jit(jax.vmap(lambda p, r, h: wgmma.agent_values(p, r, h, "unicycle"), (None, 0, 0)))(
        params, robot, humans
    )
    joint = joint_state(robot, humans, "unicycle")
    states = jax.jit(wgmma.sarl_values)(params, joint, humans.mask)
    same = bool(np.array_equal(np.asarray(agents), np.asarray(states)))
    ok &= same
    for r in rows:
        print(f"{r['variant']:>16}: relative error {r['relative_error']:.3e}")
    print(f"agent path == joint-state path: {same} (max |diff| {float(jnp.max(jnp.abs(agents - states))):.3e})")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                dict(
                    sets=args.sets,
                    device=jax.devices()[0].device_kind,
                    rows=rows,
                    agent_path_equal=same,
                    provenance=provenance(),
                ),
                indent=2,
            )
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
