"""Our ORCA against RVO2 (through ``pyrvo``) on >= 1,000 random configurations.

Per agent we compare (1) the ORCA lines RVO2 built with ours, and (2) the new velocity. Velocities
agree to 1e-4 m/s except in one precisely identified situation: RVO2's float32 ``linearProgram3``
is ill-conditioned when two ORCA lines are nearly parallel (the projected line's point lies ~1e2 m
away and ``dot^2 + r^2 - |p|^2`` cancels catastrophically). There RVO2's own answer moves by more
than 1e-4 when the *same lines* are solved in float64, and it may even leave its max-speed circle.
For those cases (detected by the float64 oracle in ``rvo2_reference.py``) we require instead that
our velocity respects the speed limit and the obstacle lines and is as good an LP3 optimum as the
float64 one (max penetration within 1e-3), and that they stay rare (< 1% of solves).

Obstacles: RVO2's obstacle KD-tree splits edges that straddle a splitting line, adding collinear
vertices that can change the constraints. We read the processed (split) vertices back from RVO2
and feed those to our ORCA, so the comparison isolates the ORCA math; ``make_obstacle_edges`` on
the original polygons is what the simulator uses.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pyrvo = pytest.importorskip("pyrvo")

from jaxnav import orca  # noqa: E402
from tests import rvo2_reference  # noqa: E402

N_AGENTS = 6
MAX_EDGES = 48
TOL = 1e-4
PARAMS = orca.OrcaParams(neighbor_dist=10.0, time_horizon=5.0, time_horizon_obst=5.0, time_step=0.25)

_crowd = jax.jit(orca.crowd_velocities, static_argnames=("max_neighbors",))


@jax.jit
def _lines_of(position, velocity, radius, max_speed, nb_pos, nb_vel, nb_rad, nb_valid, edges):
    """Our agent lines for given (RVO2-ordered) neighbours, for the line-by-line comparison."""
    del max_speed, nb_valid, edges
    return orca.agent_lines(position, velocity, radius, nb_pos, nb_vel, nb_rad, PARAMS)


@jax.jit
def _our_lines(positions, velocities, radii, max_speeds, edges, params, max_neighbors_mask):
    """Our ORCA lines of every agent, slot order [obstacles..., neighbours...]."""
    k = N_AGENTS - 1

    def one(i):
        order, valid = orca.select_neighbors(positions, jnp.ones(N_AGENTS, bool), i, params.neighbor_dist, k)
        valid = valid & max_neighbors_mask
        return orca.orca_lines(
            positions[i],
            velocities[i],
            radii[i],
            max_speeds[i],
            positions[order],
            velocities[order],
            radii[order],
            valid,
            edges,
            params,
        )

    return jax.vmap(one)(jnp.arange(N_AGENTS))


def _edges_in_rvo2_order(sim, agent, convex_of):
    """The agent's obstacle neighbours as edges, in RVO2's own (KD-tree traversal) order."""
    ids = [sim.get_agent_obstacle_neighbor(agent, k) for k in range(sim.get_agent_num_obstacle_neighbors(agent))]
    size = MAX_EDGES
    arrays = {
        name: np.zeros((size, 2), np.float32) for name in ("point", "next_point", "unit_dir", "prev_dir", "next_dir")
    }
    for name in ("unit_dir", "prev_dir", "next_dir", "next_point"):
        arrays[name][:] = 1.0
    flags = {name: np.zeros(size, bool) for name in ("convex", "next_convex", "mask")}
    unit = lambda a, b: (b - a) / np.linalg.norm(b - a)  # noqa: E731
    for slot, v in enumerate(ids):
        nxt, prv = sim.get_next_obstacle_vertex(v), sim.get_prev_obstacle_vertex(v)
        after = sim.get_next_obstacle_vertex(nxt)
        p, q = _vec(sim.get_obstacle_vertex(v)), _vec(sim.get_obstacle_vertex(nxt))
        arrays["point"][slot], arrays["next_point"][slot] = p, q
        arrays["unit_dir"][slot] = unit(p, q)
        arrays["prev_dir"][slot] = unit(_vec(sim.get_obstacle_vertex(prv)), p)
        arrays["next_dir"][slot] = unit(q, _vec(sim.get_obstacle_vertex(after)))
        flags["convex"][slot], flags["next_convex"][slot] = convex_of[v], convex_of[nxt]
        flags["mask"][slot] = True
    return orca.ObstacleEdges(**{k: jnp.asarray(v) for k, v in {**arrays, **flags}.items()})


def _random_polygons(rng):
    polygons = []
    for _ in range(rng.integers(1, 4)):
        kind = rng.integers(0, 4)
        centre = rng.uniform(-4, 4, 2)
        if kind == 0:  # rotated box, CCW
            half = rng.uniform(0.2, 1.2, 2)
            angle = rng.uniform(0, np.pi)
            corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
            rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
            polygons.append(centre + corners @ rot.T)
        elif kind == 1:  # two-sided segment (wall, cable)
            direction = rng.normal(size=2)
            direction /= np.linalg.norm(direction)
            length = rng.uniform(0.5, 4.0)
            polygons.append(np.stack([centre - direction * length / 2, centre + direction * length / 2]))
        elif kind == 2:  # triangle, CCW
            angles = np.sort(rng.uniform(0, 2 * np.pi, 3))
            polygons.append(centre + rng.uniform(0.3, 1.2) * np.stack([np.cos(angles), np.sin(angles)], 1))
        else:  # non-convex L shape, CCW
            s = rng.uniform(0.4, 1.2)
            polygons.append(centre + s * np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float))
    return [p.astype(np.float32) for p in polygons]


def _config(rng, category):
    if category == "sparse":
        pos = rng.uniform(-4, 4, (N_AGENTS, 2))
    elif category == "dense":  # crowded and often overlapping
        pos = rng.uniform(-1.0, 1.0, (N_AGENTS, 2))
    else:
        pos = rng.uniform(-5, 5, (N_AGENTS, 2))
    config = dict(
        position=pos.astype(np.float32),
        velocity=rng.uniform(-1, 1, (N_AGENTS, 2)).astype(np.float32),
        pref=rng.uniform(-1.5, 1.5, (N_AGENTS, 2)).astype(np.float32),
        radius=rng.uniform(0.2, 0.5, N_AGENTS).astype(np.float32),
        max_speed=rng.uniform(0.5, 1.5, N_AGENTS).astype(np.float32),
        max_neighbors=int(rng.choice([2, 3, 10])),
        neighbor_dist=float(rng.choice([2.0, 10.0])),
        polygons=_random_polygons(rng) if category == "obstacles" else [],
    )
    return config


def _rvo2(config):
    sim = pyrvo.RVOSimulator(0.25, 10.0, 10, 5.0, 5.0, 0.3, 1.0)
    for i in range(N_AGENTS):
        sim.add_agent(
            tuple(map(float, config["position"][i])),
            config["neighbor_dist"],
            config["max_neighbors"],
            5.0,
            5.0,
            float(config["radius"][i]),
            float(config["max_speed"][i]),
            tuple(map(float, config["velocity"][i])),
        )
        sim.set_agent_pref_velocity(i, tuple(map(float, config["pref"][i])))
    for polygon in config["polygons"]:
        sim.add_obstacle([tuple(map(float, v)) for v in polygon])
    sim.process_obstacles()
    sim.do_step()
    return sim


def _processed_edges(sim, polygons):
    """RVO2's obstacle vertices after KD-tree splitting, as our padded edges."""
    count = sim.get_num_obstacle_vertices()
    original = {tuple(np.float32(v)) for p in polygons for v in p}
    seen, chains, flags = set(), [], []
    for start in range(count):
        if start in seen:
            continue
        chain, vertex = [], start
        while vertex not in seen:
            seen.add(vertex)
            chain.append(vertex)
            vertex = sim.get_next_obstacle_vertex(vertex)
        coords = np.array([_vec(sim.get_obstacle_vertex(v)) for v in chain], np.float32)
        chains.append(coords)
        # a split vertex is convex in RVO2; original vertices follow the usual rule (None)
        split = [tuple(c) not in original for c in coords]
        flags.append(None if not any(split) else _convexity_with_splits(coords, split))
    edges = orca.make_obstacle_edges(chains, max_edges=MAX_EDGES, convex_override=flags)
    order = [v for chain in _chains(sim) for v in chain]
    convex_of = dict(zip(order, np.asarray(edges.convex)[: len(order)].tolist()))
    return edges, convex_of


def _chains(sim):
    seen, chains = set(), []
    for start in range(sim.get_num_obstacle_vertices()):
        if start in seen:
            continue
        chain, vertex = [], start
        while vertex not in seen:
            seen.add(vertex)
            chain.append(vertex)
            vertex = sim.get_next_obstacle_vertex(vertex)
        chains.append(chain)
    return chains


def _convexity_with_splits(coords, split):
    k = len(coords)
    if k == 2:
        return np.ones(2, bool)
    # convexity of original vertices is judged on the polygon without the split (collinear) points
    keep = [i for i in range(k) if not split[i]]
    flags = np.ones(k, bool)
    for idx, i in enumerate(keep):
        prev, nxt = coords[keep[idx - 1]], coords[keep[(idx + 1) % len(keep)]]
        here = coords[i]
        flags[i] = (prev[0] - nxt[0]) * (here[1] - prev[1]) - (prev[1] - nxt[1]) * (here[0] - prev[0]) >= 0
    return flags


def _vec(v):
    return np.array([v.x, v.y])


def _rvo2_lines(sim, agent):
    lines = []
    for k in range(sim.get_agent_num_orca_lines(agent)):
        direction, point = sim.get_agent_orca_line(agent, k)
        lines.append((np.array(point), np.array(direction)))
    return lines


@pytest.fixture(scope="module")
def comparison():
    rng = np.random.default_rng(20261212)
    categories = ["sparse"] * 400 + ["dense"] * 300 + ["obstacles"] * 400
    records = []
    for category in categories:
        config = _config(rng, category)
        sim = _rvo2(config)
        if config["polygons"]:
            edges, convex_of = _processed_edges(sim, config["polygons"])
        else:
            edges, convex_of = orca.make_obstacle_edges([], max_edges=MAX_EDGES), {}
        params = PARAMS.replace(neighbor_dist=config["neighbor_dist"])
        ours = np.asarray(
            _crowd(
                config["position"],
                config["velocity"],
                config["radius"],
                config["max_speed"],
                config["pref"],
                jnp.ones(N_AGENTS, bool),
                edges,
                params,
                max_neighbors=config["max_neighbors"],
            )
        )
        nb_mask = jnp.arange(N_AGENTS - 1) < config["max_neighbors"]
        our_points, our_dirs, our_valid = map(
            np.asarray,
            _our_lines(
                config["position"], config["velocity"], config["radius"], config["max_speed"], edges, params, nb_mask
            ),
        )
        for agent in range(N_AGENTS):
            ref = _vec(sim.get_agent_velocity(agent))
            lines = _rvo2_lines(sim, agent)
            num_obst = sim.get_agent_num_obstacle_neighbors(agent)
            # obstacle lines are a subset of obstacle neighbours; count them from the line list
            num_agent_lines = sim.get_agent_num_agent_neighbors(agent)
            num_obst_lines = len(lines) - num_agent_lines
            assert num_obst_lines <= num_obst
            records.append(
                dict(
                    category=category,
                    config=config,
                    agent=agent,
                    ours=ours[agent],
                    ref=ref,
                    lines=lines,
                    num_obst_lines=num_obst_lines,
                    neighbors=[sim.get_agent_agent_neighbor(agent, k) for k in range(num_agent_lines)],
                    our_lines=[(our_points[agent, k], our_dirs[agent, k]) for k in np.where(our_valid[agent])[0]],
                    our_num_obst_lines=int(our_valid[agent, :MAX_EDGES].sum()),
                    rvo2_order_velocity=(
                        None
                        if not config["polygons"]
                        else np.asarray(
                            _crowd(
                                config["position"],
                                config["velocity"],
                                config["radius"],
                                config["max_speed"],
                                config["pref"],
                                jnp.ones(N_AGENTS, bool),
                                _edges_in_rvo2_order(sim, agent, convex_of),
                                params,
                                max_neighbors=config["max_neighbors"],
                            )
                        )[agent]
                    ),
                )
            )
    return records


@pytest.mark.slow
def test_enough_configurations(comparison):
    configs = {id(r["config"]) for r in comparison}
    assert len(configs) >= 1000
    assert {r["category"] for r in comparison} == {"sparse", "dense", "obstacles"}
    # the suite must exercise the hard branches: overlapping agents and LP3 fallbacks
    overlapping = sum(
        np.linalg.norm(r["config"]["position"][r["agent"]] - r["config"]["position"][n])
        < r["config"]["radius"][r["agent"]] + r["config"]["radius"][n]
        for r in comparison
        for n in r["neighbors"]
    )
    assert overlapping > 100
    with_obstacle_lines = sum(r["num_obst_lines"] > 0 for r in comparison)
    assert with_obstacle_lines > 300


def test_agent_lines_match_rvo2(comparison):
    worst = 0.0
    for r in comparison[::7]:
        c, a = r["config"], r["agent"]
        nb = np.array(r["neighbors"], int)
        if len(nb) == 0:
            continue
        points, dirs = _lines_of(
            c["position"][a],
            c["velocity"][a],
            c["radius"][a],
            c["max_speed"][a],
            c["position"][nb],
            c["velocity"][nb],
            c["radius"][nb],
            None,
            None,
        )
        ref_lines = r["lines"][r["num_obst_lines"] :]
        ref_points = np.array([p for p, _ in ref_lines])
        ref_dirs = np.array([d for _, d in ref_lines])
        worst = max(worst, np.abs(np.asarray(points) - ref_points).max(), np.abs(np.asarray(dirs) - ref_dirs).max())
    assert worst < 1e-4


def _check_as_good_an_optimum(r, lines, num_obst_lines, oracle):
    max_speed = r["config"]["max_speed"][r["agent"]]
    assert np.linalg.norm(r["ours"]) <= max_speed * (1 + 1e-4) + 1e-6
    ours_agent, ours_obst = rvo2_reference.max_penetration(lines, num_obst_lines, r["ours"])
    best_agent, best_obst = rvo2_reference.max_penetration(lines, num_obst_lines, oracle)
    assert ours_agent <= max(best_agent, 0.0) + 1e-3
    assert ours_obst <= max(best_obst, 0.0) + 1e-3


def test_new_velocities_match_rvo2(comparison):
    """Every disagreement beyond 1e-4 m/s must be one of three identified, measured causes."""
    causes = {"agree": 0, "rvo2_float32_lp3": 0, "obstacle_tie_order": 0, "lp_knife_edge": 0}
    mismatches = []
    for r in comparison:
        if np.abs(r["ours"] - r["ref"]).max() <= TOL:
            causes["agree"] += 1
            continue
        max_speed, pref = r["config"]["max_speed"][r["agent"]], r["config"]["pref"][r["agent"]]
        oracle = rvo2_reference.solve(r["lines"], r["num_obst_lines"], max_speed, pref)
        if np.abs(oracle - r["ref"]).max() > TOL:
            # (1) RVO2's float32 LP on its own lines is off from exact arithmetic
            causes["rvo2_float32_lp3"] += 1
            _check_as_good_an_optimum(r, r["lines"], r["num_obst_lines"], oracle)
            continue
        if r["rvo2_order_velocity"] is not None and np.abs(r["rvo2_order_velocity"] - r["ref"]).max() <= TOL:
            # (2) two obstacle edges tie in distance (a shared vertex is nearest); RVO2 orders ties by
            # its KD-tree traversal, we by edge index; with RVO2's order we reproduce it
            causes["obstacle_tie_order"] += 1
            continue
        our_oracle = rvo2_reference.solve(r["our_lines"], r["our_num_obst_lines"], max_speed, pref)
        if np.abs(our_oracle - oracle).max() > TOL and np.abs(r["ours"] - our_oracle).max() <= TOL:
            # (3) exact arithmetic on our lines (equal to RVO2's to float32 rounding) gives our answer:
            # the LP decision (feasible or not) flips on a 1e-7 perturbation of the lines
            causes["lp_knife_edge"] += 1
            _check_as_good_an_optimum(r, r["our_lines"], r["our_num_obst_lines"], our_oracle)
            continue
        mismatches.append((r["category"], r["agent"], r["ours"], r["ref"]))
    print("ORCA vs RVO2 per-agent solves:", causes)
    assert not mismatches, f"{len(mismatches)} unexplained mismatches, e.g. {mismatches[:3]}"
    explained = sum(causes.values()) - causes["agree"]
    assert explained < 0.01 * len(comparison)
