"""Seeded fuzzing of the onboard runtime's and the rover node's inputs (issue 41).

Valid random states (``random_states``) with fields replaced by malformed or implausible values: NaN / inf,
ints beyond float range, strings, booleans, ragged or mis-shaped arrays, unknown keys, implausible speeds and
``v_pref``, stale / future / non-numeric stamps and clocks. Targets: no raw exception (only ``InvalidInput``, and
none with ``on_error="stop"``), every command finite and within the artifact's limits, and the node never locked:
after any input sequence, a second of sane inputs makes it drive again. The fast tier runs a few hundred cases;
the slow one >= 10,000 runtime and >= 10,000 node inputs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from export.errors import InvalidInput
from export.node_core import (
    DetectionsInput,
    NodeConfig,
    NodeCore,
    OdometryInput,
    PeopleInput,
    ScanInput,
    Twist,
)
from export.runtime import PlanResult
from export.tasks import SiteConfig
from tests.export_helpers import random_states
from tests.test_runtime_inputs import built_runtime

SEED = 41
HUGE = 10**400
SITE = SiteConfig(bench=(8.0, 0.0, 0.0), zones=[(0.0, 0.0, math.pi), (4.0, 3.0, 0.0)])

BAD_SCALARS = [math.nan, math.inf, -math.inf, HUGE, -HUGE, 1e39, "x", True, None, object(), [1.0, 2.0], {}, b"1"]
BAD_VECTORS = [
    (math.nan, 0.0),
    (0.0, math.inf),
    (HUGE, 0.0),
    (1e39, 0.0),
    [[0.0, 0.0], [1.0]],
    ("a", "b"),
    (1.0, 2.0, 3.0),
    [],
    5.0,
    {"x": 1.0},
    None,
    [True, False],
]
BAD_ARRAYS = [
    [[1.0, 2.0], [3.0]],
    [[math.nan, 0.0]],
    [[HUGE, 0.0]],
    "abc",
    [[1.0, 2.0, 3.0]],
    np.zeros((2, 2, 2)),
    [[1e39, 0.0]],
    7,
    object(),
]


def _pick(rng, options):
    return options[int(rng.integers(len(options)))]


def _mutate_mapping(rng, mapping: dict, scalars: tuple, vectors: tuple, arrays: tuple, p: float) -> dict:
    out = dict(mapping)
    for key in list(out) + list(scalars + vectors + arrays):
        if rng.random() >= p:
            continue
        if key in scalars:
            out[key] = _pick(rng, BAD_SCALARS)
        elif key in vectors:
            out[key] = _pick(rng, BAD_VECTORS)
        elif key in arrays:
            out[key] = _pick(rng, BAD_ARRAYS)
    if rng.random() < p / 4:
        out[_pick(rng, ["wheels", 1, ("a",)])] = 1.0
    return out


def runtime_case(rng, kinematics: str):
    """``(robot, workers, obstacles, kwargs)``: a valid random state, often with malformed or implausible fields."""
    robot, workers, obstacles = random_states(rng, 1, kinematics)[0]
    p = _pick(rng, [0.0, 0.05, 0.15, 0.4])
    robot = _mutate_mapping(
        rng, robot, ("heading", "speed", "omega", "radius", "v_pref", "stamp"), ("position", "goal", "velocity"), (), p
    )
    if rng.random() < 0.2:  # implausible but well-formed measured states and v_pref
        robot["speed"] = float(rng.choice([-1, 1]) * 10 ** rng.uniform(-1, 6))
        robot["omega"] = float(rng.uniform(-3, 3))
        robot["v_pref"] = float(10 ** rng.uniform(-2, 2.5))
        robot["velocity"] = (robot["speed"], 0.0)
    workers = _mutate_mapping(rng, workers, ("stamp",), (), ("positions", "velocities", "radii"), p)
    if rng.random() < 0.05:
        workers = dict(positions=np.zeros((8, 2)), radii=np.full(8, 0.3))  # more than max_workers
    obstacles = _mutate_mapping(rng, obstacles, (), (), ("segments", "boxes", "circles"), p)
    if rng.random() < 0.05:
        workers, obstacles = _pick(rng, [("crowd", None), (None, 3.0), ([1, 2], None)])
    kwargs = {}
    r = rng.random()
    if r < 0.3:
        kwargs["now"] = float(rng.uniform(-1, 1))
        robot.setdefault("stamp", 0.0)
    elif r < 0.4:
        kwargs["now"] = _pick(rng, BAD_SCALARS)
    if rng.random() < 0.2:
        kwargs["goal_velocity"] = _pick(rng, BAD_VECTORS + [(0.5, 0.0), (0.0, -1.0)])
        kwargs["brake_at_goal"] = False
    kwargs["on_error"] = "stop" if rng.random() < 0.5 else "raise"
    return robot, workers, obstacles, kwargs


def assert_within_limits(rt, command):
    """The command is finite and inside the artifact's static limits (a stop is always allowed)."""
    c = rt.config
    v, w = (float(x) for x in command)
    assert math.isfinite(v) and math.isfinite(w), command
    tol = 1e-6
    if c.kinematics == "unicycle":
        lim = c.limits
        assert min(float(lim["min_speed"]), 0.0) - tol <= v <= max(float(lim["max_speed"]), 0.0) + tol, command
        assert abs(w) <= float(lim["max_omega"]) + tol, command
    else:
        assert math.hypot(v, w) <= float(c.robot_v_pref) * (1 + 1e-5), command


def fuzz_runtime(count: int, seed: int) -> dict:
    """Plan ``count`` fuzzed cases per artifact; returns the outcome counts (raises on any target missed)."""
    rng = np.random.default_rng(seed)
    counts = dict(planned=0, refused=0, stopped=0)
    failures = []
    for name in ("husky_lattice", "holonomic81"):
        rt = built_runtime(name)
        for i in range(count):
            robot, workers, obstacles, kwargs = runtime_case(rng, rt.config.kinematics)
            try:
                with np.errstate(all="ignore"):
                    result = rt.plan(robot, workers, obstacles, **kwargs)
            except InvalidInput:
                if kwargs["on_error"] == "stop":
                    failures.append((name, i, "InvalidInput raised with on_error='stop'", robot))
                counts["refused"] += 1
                continue
            except Exception as error:  # noqa: BLE001 - the target: no raw exception
                failures.append((name, i, f"{type(error).__name__}: {error}", robot, workers, obstacles, kwargs))
                continue
            assert isinstance(result, PlanResult)
            counts["stopped" if result.index == -1 else "planned"] += 1
            assert_within_limits(rt, result.command)
    assert not failures, failures[:5]
    return counts


def test_fuzzed_runtime_inputs_fast():
    counts = fuzz_runtime(150, SEED)
    assert min(counts.values()) >= 20, counts  # every outcome exercised


@pytest.mark.slow
def test_fuzzed_runtime_inputs_ten_thousand():
    counts = fuzz_runtime(5000, SEED + 1)
    assert sum(counts.values()) >= 10_000 and min(counts.values()) >= 1000, counts


# ------------------------------------------------------------------ node


def _stamp(rng, t: float):
    r = rng.random()
    if r < 0.75:
        return t - float(rng.uniform(0, 0.04))
    if r < 0.85:
        return t + float(_pick(rng, [0.01, 0.2, 100.0, 1e9, -0.6, -5.0]))
    return _pick(rng, BAD_SCALARS)


def _maybe_bad(rng, value, p=0.08):
    return _pick(rng, BAD_SCALARS) if rng.random() < p else value


def node_event(rng, node: NodeCore, t: float):
    """One fuzzed input delivered to ``node`` (it may raise ``InvalidInput`` only)."""
    kind = _pick(rng, ["odometry", "odometry", "people", "people", "scan", "obstacles", "key"])
    if kind == "odometry":
        v = float(rng.uniform(-0.2, 1.0)) if rng.random() < 0.9 else float(10 ** rng.uniform(0, 6))
        node.on_odometry(
            OdometryInput(
                stamp=_stamp(rng, t),
                x=_maybe_bad(rng, float(rng.uniform(-2, 6)) if rng.random() < 0.95 else 1e300),
                y=_maybe_bad(rng, float(rng.uniform(-1, 1))),
                yaw=_maybe_bad(rng, float(rng.uniform(-4, 4))),
                v=_maybe_bad(rng, v),
                omega=_maybe_bad(rng, float(rng.uniform(-1.5, 1.5))),
            )
        )
    elif kind == "people" and node.tracker is not None:
        n = int(rng.integers(0, 7))
        positions = rng.uniform(-3, 8, (n, 2)) if rng.random() < 0.9 else _pick(rng, BAD_ARRAYS + [[[1e300, 0.0]]])
        node.on_detections(
            DetectionsInput(
                stamp=_stamp(rng, t),
                positions=positions,
                camera_id=_pick(rng, [0, 0, 1, 1, "left", [0]]) if rng.random() < 0.95 else {},
                frame=_pick(rng, ["world", "world", "robot", "map", 3]),
                confidences=None if rng.random() < 0.8 else _pick(rng, [rng.uniform(0, 1.2, n), [[1.0], []], "x"]),
                radii=None if rng.random() < 0.8 else _pick(rng, [rng.uniform(-0.1, 0.5, n), [math.nan] * n]),
            )
        )
    elif kind == "people":
        n = int(rng.integers(0, 7))
        ids = rng.integers(0, 4 if rng.random() < 0.2 else 1000, n)
        node.on_people(
            PeopleInput(
                stamp=_stamp(rng, t),
                ids=ids if rng.random() < 0.9 else _pick(rng, [[1.5] * n, "a", [[1], [2, 3]], [HUGE] * n]),
                positions=rng.uniform(-3, 8, (n, 2)) if rng.random() < 0.9 else _pick(rng, BAD_ARRAYS),
                velocities=rng.uniform(-1.5, 1.5, (n, 2)) if rng.random() < 0.9 else np.full((n, 2), 1e30),
                radii=None if rng.random() < 0.7 else rng.uniform(-0.1, 0.6, n),
            )
        )
    elif kind == "scan":
        beams = int(rng.integers(0, 400))
        ranges = rng.uniform(0, 12, beams)
        ranges[rng.random(beams) < 0.1] = np.nan
        ranges[rng.random(beams) < 0.1] = np.inf
        node.on_scan(
            ScanInput(
                stamp=_stamp(rng, t),
                angle_min=_maybe_bad(rng, float(rng.uniform(-3.2, 0))),
                angle_increment=_maybe_bad(rng, float(rng.uniform(-0.05, 0.05)) if rng.random() < 0.95 else 1e300),
                ranges=ranges if rng.random() < 0.95 else _pick(rng, BAD_ARRAYS),
                range_min=_maybe_bad(rng, 0.1),
                range_max=_maybe_bad(rng, _pick(rng, [10.0, math.inf, 0.0])),
            )
        )
    elif kind == "obstacles":
        obstacles = dict(circles=rng.uniform([-2, -2, 0.05], [8, 2, 0.5], (int(rng.integers(0, 4)), 3)))
        obstacles = _mutate_mapping(rng, obstacles, (), (), ("segments", "boxes", "circles"), 0.2)
        node.on_obstacles(obstacles, stamp=_pick(rng, [None, _stamp(rng, t)]))
    else:
        key = _pick(
            rng,
            ["SEND", "STOP", "RESUME", "CANCEL", "SUMMON 1", "SUMMON 2", "SUMMON worker=3", "ACCOMPANY", "1", "9"]
            + ["JUMP", "", "SUMMON zone=" + "9" * 30, 5, None, "ACCOMPANY worker=x"],
        )
        if rng.random() < 0.1:
            node.on_key("SUMMON", zone=_pick(rng, [1, True, "2", 2.5, HUGE]))
        else:
            node.on_key(key)


def next_clock(rng, t: float):
    """The next tick's ``now``: mostly +50 ms, sometimes jitter, jumps either way, or a non-numeric clock."""
    r = rng.random()
    if r < 0.8:
        return t + 0.05
    if r < 0.88:
        return t - float(rng.uniform(0, 0.1))  # jitter
    if r < 0.92:
        return t - float(rng.uniform(0.2, 3))  # a restarted clock
    if r < 0.96:
        return t + float(rng.uniform(0.5, 10))
    return _pick(rng, [math.nan, math.inf, "x", HUGE, None])


def assert_twist_within(node: NodeCore, twist: Twist):
    b = node.bounds
    assert isinstance(twist, Twist)
    assert all(math.isfinite(x) for x in twist.as_tuple()), twist
    assert b["v_min"] - 1e-9 <= twist.linear_x <= b["v_max"] + 1e-9, twist
    assert abs(twist.linear_y) <= b["lateral"] + 1e-9 and abs(twist.angular_z) <= b["omega"] + 1e-9, twist


def recover(node: NodeCore, t: float) -> None:
    """A second of sane inputs after any sequence: the node must be out of its safe stop (no lock-up)."""
    for k in range(1, 21):
        now = t + 0.05 * k
        inputs = [lambda: node.on_odometry(OdometryInput(stamp=now, x=0.0, y=0.0, yaw=0.0))]
        if node.tracker is not None:
            for camera in (0, 1, "left"):
                detections = DetectionsInput(stamp=now, positions=np.zeros((0, 2)), camera_id=camera)
                inputs.append(lambda d=detections: node.on_detections(d))
        else:
            inputs.append(lambda: node.on_people(PeopleInput(stamp=now, ids=[], positions=np.zeros((0, 2)))))
        scan = ScanInput(stamp=now, angle_min=0.0, angle_increment=0.1, ranges=[4.0] * 5)
        inputs += [lambda: node.on_scan(scan), lambda: node.on_obstacles(None)]
        for deliver in inputs:
            try:
                deliver()
            except InvalidInput:  # e.g. older than a future-stamped input: the next tick drops that one
                pass
        assert_twist_within(node, node.tick(now))
    assert not node.status.safe_stop, node.status.reason


def fuzz_node(sequences: int, events: int, seed: int) -> int:
    """``sequences`` fuzzed input sequences of ``events`` inputs each (ticks between); returns the inputs fed."""
    rng = np.random.default_rng(seed)
    rt = built_runtime("husky_lattice")
    fed = 0
    failures = []
    for s in range(sequences):
        source = "detections" if s % 3 else "tracks"
        node = NodeCore(rt, SITE, NodeConfig(people_source=source, require_people=bool(s % 2)))
        t = 0.0
        for e in range(events):
            fed += 1
            try:
                with np.errstate(all="ignore"):
                    if rng.random() < 0.35:
                        now = next_clock(rng, t)
                        assert_twist_within(node, node.tick(now))
                        t = node.status.stamp if node.status.stamp is not None else t
                    else:
                        node_event(rng, node, t)
            except InvalidInput:
                pass
            except Exception as error:  # noqa: BLE001 - the target: no raw exception
                if isinstance(error, AssertionError):
                    raise
                failures.append((s, e, f"{type(error).__name__}: {error}"))
        recover(node, t)
    assert not failures, failures[:5]
    return fed


def test_fuzzed_node_inputs_fast():
    assert fuzz_node(8, 40, SEED) == 320


@pytest.mark.slow
def test_fuzzed_node_inputs_ten_thousand():
    assert fuzz_node(200, 50, SEED + 1) >= 10_000
