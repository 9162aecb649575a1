"""Shared helpers of the export tests: artifacts from random parameters, random planner states, the JAX side."""

from __future__ import annotations

import numpy as np

# Two implementations' argmax may differ where the best scores agree to float32 rounding (every such state is asserted
# a tie, score by score). How often that happens depends on the host's float code (XLA's and onnxruntime's kernels are
# chosen by CPU features): an AMD EPYC VM gave 1.2 % (husky lattice, 56 of 4,500) and, numpy against onnxruntime,
# 4 of 100 where another VM stayed within 1 %. The share is bounded to catch a systematic difference.
MAX_TIE_SHARE = 0.05


def max_ties(count: int) -> int:
    """The argmax ties allowed among ``count`` compared decisions."""
    return max(2, int(count * MAX_TIE_SHARE))


MAX_WORKERS = 5
MAX_SEGMENTS = MAX_BOXES = MAX_CIRCLES = 3
PLAN_PARAMS = dict(clutter_margin=0.1, worker_margin=0.05, worker_horizon=1.0, brake_horizon=2.0)
SETS = {
    "holonomic81": ("holonomic", "crowdnav"),
    "husky_lattice": ("unicycle", "lattice"),
    "husky_reverse": ("unicycle", "lattice"),  # with the lattice's reverse rows (the DWA's lattice)
}
REVERSE_SPEEDS = {"husky_reverse": 2}


def make_artifact(
    out_dir,
    candidate_set: str = "holonomic81",
    network: str = "sarl",
    seed: int = 0,
    plan_params: dict | None = None,
    env_params=None,
    **network_options,
):
    """``(planner, plan_params, env_params, net_params, artifact_dir)`` for a randomly initialised network
    (``env_params``: CrowdNav's by default; the site's to export its reward terms)."""
    import jax

    from envs.crowdnav import CrowdNavEnv
    from export.artifact import write_artifact
    from jaxnav import value_networks
    from jaxnav.planner import Planner
    from training.trainer import make_planner_params

    kin, cset = SETS[candidate_set]
    env = CrowdNavEnv(max_humans=MAX_WORKERS, kinematics_model=kin)
    env_params = env.make_params() if env_params is None else env_params
    net = value_networks.make_value_network(network, **network_options)
    planner = Planner(
        kinematics=kin,
        candidates=cset,
        lookahead="constant_velocity",
        network=net,
        reverse_speeds=REVERSE_SPEEDS.get(candidate_set, 0),
    )
    pp = make_planner_params(PLAN_PARAMS if plan_params is None else plan_params)
    net_params = value_networks.init_params(net, jax.random.key(seed), MAX_WORKERS)
    out = write_artifact(
        out_dir,
        network_name=network,
        planner=planner,
        plan_params=pp,
        env_params=env_params,
        net_params=net_params,
        max_workers=MAX_WORKERS,
    )
    return planner, pp, env_params, net_params, out


def _unit(angle):
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def random_states(rng: np.random.Generator, count: int, kinematics: str, max_workers: int = MAX_WORKERS):
    """``count`` random (robot, workers, obstacles) mappings: empty and full crowds, near-collisions, clutter."""
    states = []
    for _ in range(count):
        pos = rng.uniform(-3, 3, 2)
        heading = rng.uniform(-np.pi, np.pi)
        goal = pos + rng.uniform(0, 8) * _unit(rng.uniform(-np.pi, np.pi))
        if kinematics == "holonomic":
            v_pref = 1.0 if rng.random() < 0.8 else rng.uniform(0.5, 1.5)
            radius = 0.3 if rng.random() < 0.7 else rng.uniform(0.2, 0.6)
            velocity = rng.uniform(0, v_pref) * _unit(rng.uniform(-np.pi, np.pi))
            speed, omega = float(np.linalg.norm(velocity)), 0.0
        else:
            v_pref, radius = 1.0, rng.uniform(0.3, 0.6)
            speed, omega = rng.uniform(-0.1, 1.1), rng.uniform(-1.2, 1.2)
            velocity = speed * _unit(heading)
        robot = dict(
            position=pos,
            goal=goal,
            velocity=velocity,
            heading=heading,
            speed=speed,
            omega=omega,
            radius=radius,
            v_pref=v_pref,
        )
        n = int(rng.choice(max_workers + 1, p=[0.15, 0.1, 0.15, 0.15, 0.15, 0.3][: max_workers + 1]))
        radii = rng.uniform(0.2, 0.45, n)
        near = rng.random(n) < 0.3
        dist = np.where(near, radius + radii + rng.uniform(-0.05, 0.15, n), rng.uniform(0.5, 5.0, n))
        positions = pos + dist[:, None] * _unit(rng.uniform(-np.pi, np.pi, n))
        velocities = rng.uniform(0, 1.2, n)[:, None] * _unit(rng.uniform(-np.pi, np.pi, n))
        workers = dict(positions=positions.reshape(n, 2), velocities=velocities.reshape(n, 2), radii=radii)
        obstacles = {}
        if rng.random() < 0.6:
            ns, nb, nc = rng.integers(0, MAX_SEGMENTS + 1, 3)
            mid = pos + rng.uniform(0.4, 3, ns)[:, None] * _unit(rng.uniform(-np.pi, np.pi, ns))
            half = 0.5 * rng.uniform(0.3, 3, ns)[:, None] * _unit(rng.uniform(-np.pi, np.pi, ns))
            obstacles["segments"] = np.concatenate([mid - half, mid + half], axis=1).reshape(ns, 4)
            centers = pos + rng.uniform(0.5, 3, nb)[:, None] * _unit(rng.uniform(-np.pi, np.pi, nb))
            obstacles["boxes"] = np.concatenate(
                [centers, rng.uniform(0.1, 1.0, (nb, 2)), rng.uniform(-np.pi, np.pi, (nb, 1))], axis=1
            ).reshape(nb, 5)
            centers = pos + rng.uniform(0.3, 3, nc)[:, None] * _unit(rng.uniform(-np.pi, np.pi, nc))
            obstacles["circles"] = np.concatenate([centers, rng.uniform(0.1, 0.6, (nc, 1))], axis=1).reshape(nc, 3)
        states.append((robot, workers, obstacles))
    return states


def to_jax_batch(states, max_workers: int = MAX_WORKERS):
    """Stack mappings into padded, batched ``RobotState``, ``ObservableAgents`` and ``Clutter`` (numpy leaves)."""
    from jaxnav.geometry import Clutter
    from jaxnav.types import ObservableAgents, RobotState

    b = len(states)
    f = np.float32
    r = {k: np.stack([np.asarray(s[0][k], f) for s in states]) for k in states[0][0]}
    robot = RobotState(
        position=r["position"],
        velocity=r["velocity"],
        heading=r["heading"],
        speed=r["speed"],
        omega=r["omega"],
        goal=r["goal"],
        radius=r["radius"],
        v_pref=r["v_pref"],
    )
    hp, hv = np.zeros((b, max_workers, 2), f), np.zeros((b, max_workers, 2), f)
    hr, hm = np.ones((b, max_workers), f), np.zeros((b, max_workers), bool)
    seg = np.tile(np.array([0, 0, 1, 0], f), (b, MAX_SEGMENTS, 1))
    box = np.tile(np.array([0, 0, 1, 1, 0], f), (b, MAX_BOXES, 1))
    circ = np.tile(np.array([0, 0, 1], f), (b, MAX_CIRCLES, 1))
    sm, bm, cm = (np.zeros((b, m), bool) for m in (MAX_SEGMENTS, MAX_BOXES, MAX_CIRCLES))
    for i, (_, w, o) in enumerate(states):
        n = len(w["radii"])
        hp[i, :n], hv[i, :n], hr[i, :n], hm[i, :n] = w["positions"], w["velocities"], w["radii"], True
        for arr, mask, key in ((seg, sm, "segments"), (box, bm, "boxes"), (circ, cm, "circles")):
            rows = np.asarray(o.get(key, np.zeros((0, arr.shape[-1]))), f)
            arr[i, : len(rows)], mask[i, : len(rows)] = rows, True
    humans = ObservableAgents(position=hp, velocity=hv, radius=hr, mask=hm)
    clutter = Clutter(
        segment_start=seg[..., :2],
        segment_end=seg[..., 2:],
        segment_mask=sm,
        box_center=box[..., :2],
        box_half_extent=box[..., 2:4],
        box_angle=box[..., 4],
        box_mask=bm,
        circle_center=circ[..., :2],
        circle_radius=circ[..., 2],
        circle_mask=cm,
    )
    return robot, humans, clutter


def jax_decisions(
    planner,
    plan_params,
    env_params,
    net_params,
    states,
    chunk: int = 500,
    goal_velocities=None,
    goal_lead: float = 0.0,
    worker_slots: int | None = None,
):
    """``(index, scores, admissible)`` of the JAX planner (greedy, constant-velocity lookahead) for every state.

    ``goal_velocities (B, 2)``: a moving goal per state (as the site's ``goal_velocity``), the goal led by
    ``goal_lead`` s as the site's observation shows it; ``worker_slots``: as ``constant_velocity_lookahead``
    (every padded slot a worker: the site's danger term). One ``jit(vmap(decide))`` compiled once and run in
    equal chunks (the last one padded).
    """
    import jax

    def one(robot, humans, clutter, goal_velocity):
        robot = robot.replace(goal=robot.goal + goal_lead * goal_velocity)
        look = lambda c: planner.constant_velocity_lookahead(  # noqa: E731
            robot, humans, c, env_params, goal_velocity, worker_slots
        )
        d = planner.decide(net_params, plan_params, env_params, robot, humans, clutter, look)
        return d.index, d.scores, d.admissible

    run = jax.jit(jax.vmap(one))
    chunk = min(chunk, len(states))
    velocities = (
        np.zeros((len(states), 2), np.float32) if goal_velocities is None else np.asarray(goal_velocities, np.float32)
    )
    out = []
    for start in range(0, len(states), chunk):
        part = states[start : start + chunk]
        padded = part + [part[-1]] * (chunk - len(part))
        moving = velocities[start : start + chunk]
        moving = np.concatenate([moving, np.repeat(moving[-1:], chunk - len(part), 0)])
        index, scores, mask = jax.device_get(run(*to_jax_batch(padded), moving))
        out.append((index[: len(part)], scores[: len(part)], mask[: len(part)]))
    return tuple(np.concatenate([o[i] for o in out]) for i in range(3))


def run_with_imports_blocked(blocked, body: str, timeout: int = 120):
    """Run the Python source ``body`` in a fresh interpreter (cwd ``/``, the repo on ``sys.path``) where
    importing any top-level package named in ``blocked`` raises ``ImportError``; ``BLOCKED`` holds the
    names. Returns the ``subprocess.CompletedProcess``."""
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    preamble = textwrap.dedent(f"""
        import importlib.abc, json, sys
        BLOCKED = {tuple(blocked)!r}

        class Blocker(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(name + " is blocked in this test")
                return None

        sys.meta_path.insert(0, Blocker())
        sys.path.insert(0, {str(root)!r})
    """)
    return subprocess.run(
        [sys.executable, "-c", preamble + textwrap.dedent(body)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd="/",
    )
