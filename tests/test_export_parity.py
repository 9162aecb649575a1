"""Parity: the numpy runtime picks the JAX planner's candidate and reproduces its scores (>= 10,000 states).

JAX side: ``Planner.decide`` with the constant-velocity lookahead, one ``jit(vmap)`` per planner. Runtime
side: ``Runtime.plan`` on the same states given as plain mappings (unpadded), with every candidate valued
(``score_all``) and as it decides by default (only the admissible candidates and the brake valued). States
cover no workers and the maximum number, near-collisions (gaps in [-0.05, 0.15] m), clutter (segments, boxes,
circles, some already touching the robot), at-goal states, unicycle states outside the limits, and moving
goals (``goal_velocity``, a quarter of the states). Most states use small networks (the planner math is what
is checked, and CPU time is short); CrowdNav's full SARL and the other networks are checked on fewer states.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from export.runtime import load_artifact
from tests.export_helpers import MAX_WORKERS, jax_decisions, make_artifact, max_ties, random_states

RTOL, ATOL = 1e-5, 1e-6
SMALL = dict(mlp1_dims=(32, 24), mlp2_dims=(24, 16), attention_dims=(24, 1), mlp3_dims=(32, 24, 1))
CASES = [  # (candidate set, network, options, states)
    ("holonomic81", "sarl", SMALL, 4500),
    ("husky_lattice", "sarl", SMALL, 4500),
    ("holonomic81", "sarl", {}, 400),
    ("husky_lattice", "sarl", {}, 400),
    ("holonomic81", "lm_sarl", SMALL, 300),
    ("husky_lattice", "cadrl", dict(mlp_dims=(32, 24, 1)), 300),
    ("husky_lattice", "lstm_rl", dict(global_state_dim=16, mlp_dims=(32, 24, 1)), 300),
    ("husky_reverse", "sarl", SMALL, 1500),  # reverse rows in the lattice
]


def compare(runtime, states, jax_out, goal_velocities):
    """Assert parity state by state; returns ``(argmax ties, mask differences, max relative score error)``."""
    index_j, scores_j, mask_j = jax_out
    ties = flips = 0
    worst = 0.0
    for i, state in enumerate(states):
        moving = goal_velocities[i] if np.any(goal_velocities[i]) else None
        result = runtime.plan(*state, goal_velocity=moving, score_all=True)  # every candidate valued
        err = np.abs(result.scores - scores_j[i])
        worst = max(worst, float(np.max(err / np.maximum(np.abs(scores_j[i]), ATOL / RTOL))))
        assert np.all(err <= RTOL * np.abs(scores_j[i]) + ATOL), (i, state, float(err.max()))
        # the default decision values only the admissible candidates and the brake: the same scores there
        lean = runtime.plan(*state, goal_velocity=moving)
        np.testing.assert_array_equal(lean.admissible, result.admissible)
        valued = lean.admissible.copy()
        valued[0] = True
        np.testing.assert_array_equal(np.isfinite(lean.values), valued & np.isfinite(result.values), err_msg=str(i))
        lean_err = np.abs(lean.scores[valued] - scores_j[i][valued])
        assert np.all(lean_err <= RTOL * np.abs(scores_j[i][valued]) + ATOL), (i, float(lean_err.max()))
        a, b = result.scores[lean.index], result.scores[result.index]
        assert lean.index == result.index or abs(a - b) <= RTOL * max(abs(a), abs(b)) + ATOL, (i, lean.index)
        same_mask = np.array_equal(result.admissible, mask_j[i])
        flips += not same_mask
        # the decision is the command: two indices of one command (the reverse rows repeat a forward row where no
        # reverse is reachable) are the same decision
        if result.index != index_j[i] and not np.array_equal(
            result.candidates[result.index], result.candidates[index_j[i]]
        ):
            a, b = result.scores[result.index], result.scores[index_j[i]]
            tied = same_mask and abs(a - b) <= RTOL * max(abs(a), abs(b)) + ATOL
            assert tied or not same_mask, (i, state, result.index, int(index_j[i]), a, b)
            ties += tied
    return ties, flips, worst


FAST_CASES = (3, 7)  # the fast tier keeps the rover's own set-ups (the Husky lattice, full SARL; reverse rows)


@pytest.mark.parametrize(
    "candidate_set,network,options,count",
    [pytest.param(*c, marks=() if i in FAST_CASES else pytest.mark.slow) for i, c in enumerate(CASES)],
    ids=[f"{c[0]}-{c[1]}-{'full' if not c[2] else 'small'}" for c in CASES],
)
def test_runtime_matches_jax_planner(tmp_path, candidate_set, network, options, count):
    planner, pp, ep, params, out = make_artifact(tmp_path / "artifact", candidate_set, network, seed=3, **options)
    runtime = load_artifact(out)
    rng = np.random.default_rng(zlib.crc32(f"{candidate_set}/{network}/{bool(options)}".encode()))
    states = random_states(rng, count, planner.kinematics)
    # a quarter of the states with a moving goal (accompany), the runtime leading it by the manifest's lead
    moving = rng.random(count) < 0.25
    goal_velocities = np.where(moving[:, None], rng.uniform(-1.2, 1.2, (count, 2)), 0.0).astype(np.float32)
    lead = runtime.config.moving_goal_lead
    jax_out = jax_decisions(planner, pp, ep, params, states, goal_velocities=goal_velocities, goal_lead=lead)
    ties, flips, worst = compare(runtime, states, jax_out, goal_velocities)
    print(
        f"\n{candidate_set} {network}: {count} states, {ties} argmax ties, {flips} DWA mask differences, "
        f"max relative score error {worst:.2e}"
    )
    # a DWA comparison sitting within float32 rounding of its threshold may flip: allow 0.1 %
    assert flips <= max(1, count // 1000)
    assert ties <= max_ties(count)


def test_runtime_matches_jax_planner_with_the_danger_term(tmp_path):
    """Site reward terms in the manifest (``danger_penalty`` > 0): the runtime's constant-velocity lookahead charges
    fast approaches to workers as the JAX planner's does, standing workers (facing unknown) included."""
    from envs.site import SiteEnv

    site = SiteEnv(max_workers=4)  # its params only: the reward terms, limits and time step
    count = 600
    outs = {}
    for penalty in (0.0, 3.0):
        ep = site.make_params(danger_penalty=penalty)
        outs[penalty] = make_artifact(
            tmp_path / f"danger{penalty}", "husky_lattice", "sarl", seed=3, env_params=ep, **SMALL
        )
    planner, pp, ep, params, out = outs[3.0]
    runtime, without = load_artifact(out), load_artifact(outs[0.0][-1])
    assert runtime.config.reward["danger_penalty"] == 3.0 and without.config.reward["danger_penalty"] == 0.0
    rng = np.random.default_rng(11)
    states = random_states(rng, count, planner.kinematics)
    for _, workers, _ in states:  # a third of the workers standing: their facing is unknown (taken as away)
        standing = rng.random(len(workers["radii"])) < 0.35
        workers["velocities"] = np.where(standing[:, None], 0.0, workers["velocities"])
    velocities = np.zeros((count, 2), np.float32)
    jax_out = jax_decisions(
        planner,
        pp,
        ep,
        params,
        states,
        goal_velocities=velocities,
        goal_lead=runtime.config.moving_goal_lead,
        worker_slots=MAX_WORKERS,
    )
    ties, flips, worst = compare(runtime, states, jax_out, velocities)
    assert flips <= 1 and ties <= max_ties(count)
    scores = lambda rt, s: rt.plan(*s, score_all=True).scores  # noqa: E731 - every candidate valued
    charged = sum(np.max(np.abs(scores(runtime, s) - scores(without, s))) > 1e-4 for s in states)
    assert charged >= count // 10, charged  # the term is exercised, not vacuously equal


def test_parity_covers_ten_thousand_states():
    assert sum(case[-1] for case in CASES) >= 10_000


def _shifted(states, offset):
    """The states moved by ``offset`` (map-frame coordinates far from the origin), as float64 mappings."""
    dx, dy = offset
    out = []
    for robot, workers, obstacles in states:
        robot = {**robot, "position": np.asarray(robot["position"], np.float64) + offset}
        robot["goal"] = np.asarray(robot["goal"], np.float64) + offset
        workers = {**workers, "positions": np.asarray(workers["positions"], np.float64).reshape(-1, 2) + offset}
        moved = {}
        for kind, rows in obstacles.items():
            rows = np.asarray(rows, np.float64).copy()
            columns = {"segments": (0, 2), "boxes": (0,), "circles": (0,)}[kind]
            for c in columns:
                rows[:, c] += dx
                rows[:, c + 1] += dy
            moved[kind] = rows
        out.append((robot, workers, moved))
    return out


def test_runtime_matches_jax_planner_in_map_frame_coordinates(tmp_path):
    """Map-frame coordinates millions of metres from the origin: the runtime plans in a frame at the robot, so the
    same scenes shifted by (5e6, -3e6) m give the JAX planner's decisions on the unshifted ones."""
    planner, pp, ep, params, out = make_artifact(tmp_path / "artifact", "husky_lattice", "sarl", seed=3, **SMALL)
    runtime = load_artifact(out)
    rng = np.random.default_rng(5)
    count = 200
    states = random_states(rng, count, planner.kinematics)
    velocities = np.zeros((count, 2), np.float32)
    jax_out = jax_decisions(planner, pp, ep, params, states, goal_velocities=velocities, goal_lead=0.0)
    ties, flips, _ = compare(runtime, _shifted(states, np.array([5e6, -3e6])), jax_out, velocities)
    assert flips <= 1 and ties <= max_ties(count)
