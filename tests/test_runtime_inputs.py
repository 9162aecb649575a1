"""Input plausibility of the numpy runtime and the rover node (issue 41): limits bound every command, implausible
measured states are refused, every malformed input is an ``InvalidInput`` naming its field, and the node recovers
by itself from future stamps and clock jitter while failing safe meanwhile."""

from __future__ import annotations

import atexit
import functools
import math
import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from export import ros2_node as rn
from export.errors import InvalidInput
from export.node_core import STOP, DetectionsInput, NodeConfig, NodeCore, OdometryInput, PeopleInput
from export.runtime import load_artifact
from export.tasks import SiteConfig, TaskState
from export.tracking import CameraFrame, InvalidDetectionError, TrackerConfig
from tests.export_helpers import make_artifact, random_states

SITE = SiteConfig(bench=(8.0, 0.0, 0.0), zones=[(0.0, 0.0, math.pi)])
ROBOT = dict(position=(0.0, 0.0), goal=(4.0, 0.0), velocity=(0.4, 0.0), heading=0.0, speed=0.4, omega=0.0)
WORKERS = dict(positions=[[1.5, 0.2]], velocities=[[-0.3, 0.0]], radii=[0.3])
HUGE = 10**400  # an int beyond float range


@functools.cache
def built_runtime(name: str):
    """A loaded random-weights SARL artifact of candidate set ``name``, built once per session (the fuzz suite
    shares it: building compiles JAX)."""
    base = Path(tempfile.mkdtemp(prefix="jaxnav-inputs-"))
    atexit.register(shutil.rmtree, base, ignore_errors=True)
    return load_artifact(make_artifact(base / name, name, "sarl", seed=2)[-1])


@pytest.fixture(scope="module")
def runtimes():
    return {name: built_runtime(name) for name in ("husky_lattice", "holonomic81")}


def assert_refused(rt, match, robot=ROBOT, workers=WORKERS, obstacles=None, **kwargs):
    """``InvalidInput`` matching ``match`` when raising, a safe stop naming it with ``on_error="stop"``."""
    with pytest.raises(InvalidInput, match=match):
        rt.plan(robot, workers, obstacles, **kwargs)
    stop = rt.plan(robot, workers, obstacles, on_error="stop", **kwargs)
    assert stop.index == -1 and stop.braking and np.array_equal(stop.command, [0.0, 0.0])
    assert stop.reason.startswith("invalid input")


# ------------------------------------------------------------------ runtime


def test_v_pref_is_bounded_by_the_artifact(runtimes):
    """``v_pref: 100`` gave a 12.9 m/s command; beyond 1.5 x the artifact's speed limit it is refused, and a
    v_pref above the limit but within that factor plans with the commands clipped to the limit."""
    for rt in runtimes.values():
        assert_refused(rt, "robot.v_pref 100 exceeds", {**ROBOT, "v_pref": 100.0})
    holo = runtimes["holonomic81"]
    fast = holo.plan({**ROBOT, "v_pref": 1.5, "velocity": (0.0, 0.0), "speed": None})
    assert np.hypot(*fast.command) <= float(holo.config.robot_v_pref) * (1 + 1e-6)
    assert "clipped to the static limits" in fast.reason


@pytest.mark.parametrize(
    "changes,match",
    [
        (dict(speed=1e6, velocity=(1e6, 0.0)), "robot.speed 1e\\+06 m/s is implausible"),
        (dict(speed=1.6, velocity=(1.6, 0.0)), "robot.speed 1.6 m/s is implausible"),
        (dict(speed=-1.0, velocity=(-1.0, 0.0)), "robot.speed -1 m/s is implausible"),
        (dict(omega=1.6), "robot.omega 1.6 rad/s is implausible"),
        (dict(speed=0.5, velocity=(30.0, 0.0)), "robot.velocity"),
    ],
)
def test_implausible_measured_states_are_refused(runtimes, changes, match):
    assert_refused(runtimes["husky_lattice"], match, {**ROBOT, **changes})


def test_implausible_holonomic_velocity_is_refused(runtimes):
    assert_refused(runtimes["holonomic81"], "robot.velocity", {**ROBOT, "velocity": (1e6, 0.0), "speed": None})


def test_maximum_brake_never_becomes_full_speed_ahead(runtimes):
    """Measured 1.5 m/s (limit 1) with a box 0.5 m ahead: the window's brake is 1.25 m/s, clipped it was (1.0, 0),
    full speed into the box; now the stop. Up to the refusal bound every braking command slows the robot."""
    rt = runtimes["husky_lattice"]
    lim = rt.config.limits
    box = dict(boxes=[[1.0, 0.0, 0.2, 1.0, 0.0]])  # its face 0.5 m ahead of the robot's disc (radius 0.3)
    result = rt.plan({**ROBOT, "speed": 1.5, "velocity": (1.5, 0.0)}, None, box)
    assert result.braking and result.index == 0 and np.array_equal(result.command, [0.0, 0.0])
    for speed in np.linspace(0.0, 1.5, 16):
        r = rt.plan({**ROBOT, "speed": speed, "velocity": (speed, 0.0), "omega": 1.4}, None, box)
        v, w = (float(x) for x in r.command)
        assert float(lim["min_speed"]) <= v <= float(lim["max_speed"]) and abs(w) <= float(lim["max_omega"])
        if r.braking:
            assert v <= max(speed, 0.0) + 1e-6


@pytest.mark.parametrize(
    "robot,workers,obstacles,kwargs,match",
    [
        ({**ROBOT, "position": [[0.0, 0.0], [1.0]]}, WORKERS, None, {}, "robot.position must be numeric"),
        ({**ROBOT, "heading": HUGE}, WORKERS, None, {}, "robot.heading must be numeric"),
        ({**ROBOT, "speed": -HUGE}, WORKERS, None, {}, "robot.speed must be numeric"),
        ({**ROBOT, "goal": ("a", "b")}, WORKERS, None, {}, "robot.goal must be numeric"),
        ({**ROBOT, "omega": True}, WORKERS, None, {}, "robot.omega must be a number"),
        ({**ROBOT, "stamp": HUGE}, WORKERS, None, {"now": 1.0}, "robot.stamp must be a number"),
        ({**ROBOT, "stamp": "later"}, WORKERS, None, {}, "robot.stamp must be a number"),
        (ROBOT, {**WORKERS, "positions": [[1.0, 2.0], [3.0]], "radii": [0.3, 0.3]}, None, {}, "workers.positions"),
        (ROBOT, {**WORKERS, "radii": [[0.3], []]}, None, {}, "workers.radii"),
        (ROBOT, {1: 2}, None, {}, r"unknown WorkersInput key\(s\) \[1\]"),
        (ROBOT, WORKERS, {"segments": [[[0, 0], [1, 1]], [[0, 0]]]}, {}, "obstacles.segments must be numeric"),
        (ROBOT, WORKERS, {"circles": [[0.0, 1.0, HUGE]]}, {}, "obstacles.circles must be numeric"),
        (ROBOT, WORKERS, None, {"now": "soon"}, "now must be a number of seconds"),
        (ROBOT, WORKERS, None, {"now": HUGE}, "now must be a number of seconds"),
        (ROBOT, WORKERS, None, {"now": object()}, "now must be a number of seconds"),
        (ROBOT, WORKERS, None, {"now": math.inf}, "now must be finite"),
        (ROBOT, WORKERS, None, {"goal_velocity": (HUGE, 0.0)}, "goal_velocity must be numeric"),
        (ROBOT, WORKERS, None, {"goal_velocity": [[1.0], [2.0, 3.0]]}, "goal_velocity must be numeric"),
    ],
)
def test_malformed_inputs_are_invalid_input_naming_the_field(runtimes, robot, workers, obstacles, kwargs, match):
    """Ragged arrays, non-numeric or boolean values, ints beyond float range: raw numpy / Python errors escaped."""
    assert_refused(runtimes["husky_lattice"], match, robot, workers, obstacles, **kwargs)


def test_on_error_must_be_known(runtimes):
    with pytest.raises(InvalidInput, match="on_error must be 'raise' or 'stop'"):
        runtimes["husky_lattice"].plan(ROBOT, on_error="ignore")


def test_tracker_frames_reject_malformed_arrays():
    with pytest.raises(InvalidDetectionError, match="positions must be numeric"):
        CameraFrame(0, 0.0, (0.0, 0.0, 0.0), [[1.0, 2.0], [3.0]], [1.0, 1.0])
    with pytest.raises(InvalidDetectionError, match="robot_pose must be numeric"):
        CameraFrame(0, 0.0, ("x", 0.0, 0.0), [[1.0, 2.0]], [1.0])


# ------------------------------------------------------------------ node


def node(rt, **config) -> NodeCore:
    return NodeCore(rt, SITE, NodeConfig(**config))


def odom(t, v=0.0):
    return OdometryInput(stamp=t, x=0.0, y=0.0, yaw=0.0, v=v)


def detect(t, camera=0):
    return DetectionsInput(stamp=t, positions=np.zeros((0, 2)), camera_id=camera)


def test_future_stamped_odometry_is_dropped_and_the_node_resynchronises(runtimes):
    """One odometry stamped 1e9 rejected every later one as older, for good; now the next tick drops it (a safe
    stop saying so) and the next sane odometry drives again."""
    n = node(runtimes["husky_lattice"], require_people=False)
    n.on_key("SEND")
    n.on_odometry(odom(0.0))
    assert n.tick(0.0) == n.status.command and not n.status.safe_stop
    n.on_odometry(odom(1e9))
    assert n.tick(0.05) == STOP and n.status.safe_stop
    assert "odometry stamped" in n.status.reason and "resynchronising" in n.status.reason
    assert "resynchronising" in n.status.last_input_error
    n.on_odometry(odom(0.1))  # accepted again
    n.tick(0.1)
    assert not n.status.safe_stop and n.status.decided and n.tasks.state is TaskState.SENDING
    n.on_odometry(odom(0.1 + 0.04))  # within the tolerance: kept
    n.tick(0.11)
    assert not n.status.safe_stop


def test_future_camera_frame_does_not_block_the_camera(runtimes):
    n = node(runtimes["husky_lattice"])
    n.on_odometry(odom(0.0))
    n.on_detections(detect(0.0))
    n.tick(0.0)
    assert not n.status.safe_stop
    n.on_detections(detect(100.0))
    n.on_odometry(odom(0.05))
    assert n.tick(0.05) == STOP and "camera 0 stamped" in n.status.reason
    n.on_detections(detect(0.1))  # the camera is heard again
    n.on_odometry(odom(0.1))
    n.tick(0.1)
    assert not n.status.safe_stop and n.status.decided


def test_a_silent_camera_is_noticed_while_another_publishes(runtimes):
    """Per-source staleness: each camera must stay fresh on its own (the newest of all hid a dead camera)."""
    n = node(runtimes["husky_lattice"])
    limit = n.max_people_age
    for t in np.arange(0.0, 0.3, 0.05):
        n.on_odometry(odom(t))
        n.on_detections(detect(t, 0))
        n.on_detections(detect(t, 1))
        n.tick(t)
    assert not n.status.safe_stop
    t0 = t
    for t in np.arange(t0 + 0.05, t0 + limit + 0.2, 0.05):  # camera 1 goes silent
        n.on_odometry(odom(t))
        n.on_detections(detect(t, 0))
        n.tick(t)
    assert n.status.safe_stop and n.status.reason.startswith("stale people input from camera 1")
    assert n.status.people_age > limit
    n.on_detections(detect(t, 1))
    n.tick(t + 0.01)
    assert not n.status.safe_stop


def test_expected_cameras_are_required(runtimes):
    """With the cameras configured (the ROS node: one per topic), one that never published stops the robot."""
    n = node(runtimes["husky_lattice"], tracker=TrackerConfig(camera_ids=(0, 1)))
    n.on_odometry(odom(0.0))
    n.on_detections(detect(0.0, 0))
    assert n.tick(0.0) == STOP and n.status.reason == "no people input from camera 1 received yet"
    n.on_detections(detect(0.0, 1))
    n.tick(0.01)
    assert not n.status.safe_stop
    settings = rn.settings_from_parameters(
        {"artifact": "a", "bench": [8.0, 0.0], "people_topics": ["left", "right"], "scan_topic": ""}
    )
    assert settings.config.tracker.camera_ids == (0, 1)


def test_too_many_detections_are_rejected_on_arrival(runtimes):
    """(They failed every decision inside the tracker instead, each a safe stop.)"""
    n = node(runtimes["husky_lattice"])
    n.on_odometry(odom(0.0))
    with pytest.raises(InvalidInput, match="65 detections exceed max_detections_per_camera 64"):
        n.on_detections(DetectionsInput(stamp=0.0, positions=np.ones((65, 2))))


def test_backwards_clock_jitter_is_held_not_reset(runtimes):
    """A 1 ms backwards jitter reset the task to IDLE; within ``clock_jitter`` the clock is held, beyond it resets."""
    n = node(runtimes["husky_lattice"], require_people=False)
    n.on_key("SEND")
    n.on_odometry(odom(1.0))
    n.tick(1.0)
    assert n.tasks.state is TaskState.SENDING
    n.tick(0.999)
    assert n.tasks.state is TaskState.SENDING and not n.status.safe_stop and n.status.stamp == 1.0
    n.tick(1.0 - 0.5)
    assert n.tasks.state is TaskState.IDLE and "clock jumped back" in n.status.reason


def test_duplicate_track_ids_are_rejected():
    with pytest.raises(InvalidInput, match=r"people.ids must be distinct: \[4\] repeated"):
        PeopleInput(stamp=0.0, ids=[4] * 50, positions=np.zeros((50, 2)))
    with pytest.raises(InvalidInput, match="people.ids must be 2 integers"):
        PeopleInput(stamp=0.0, ids=[[1], [2, 3]], positions=np.zeros((2, 2)))


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: OdometryInput(stamp=HUGE, x=0.0, y=0.0, yaw=0.0), "odometry.stamp must be a number"),
        (lambda: OdometryInput(stamp=0.0, x="1", y=0.0, yaw=0.0), "odometry.x must be a number"),
        (lambda: DetectionsInput(stamp=0.0, positions=[[1.0, 2.0], [3.0]]), "detections.positions must be numeric"),
        (lambda: DetectionsInput(stamp=0.0, positions=[[1.0, 2.0]], confidences=[[1], []]), "detections.confid"),
        (lambda: DetectionsInput(stamp=0.0, positions=[[1.0, 2.0]], camera_id=[0]), "camera_id must be hashable"),
        (lambda: rn.odometry_from_msg(SimpleNamespace(header=None)), "malformed odometry message"),
        (lambda: rn.scan_from_msg(SimpleNamespace()), "malformed laser scan message"),
    ],
)
def test_malformed_node_inputs_are_invalid_input(make, match):
    with pytest.raises(InvalidInput, match=match):
        make()


def test_a_non_numeric_clock_stops_without_raising(runtimes):
    n = node(runtimes["husky_lattice"], require_people=False)
    for now in ("noon", HUGE, None, math.nan):
        assert n.tick(now) == STOP and n.status.safe_stop and "clock" in n.status.reason


# ------------------------------------------------------------------ local frame


def _shifted(state, shift):
    """A ``random_states`` scene with every world coordinate moved by ``shift`` (float64)."""
    robot, workers, obstacles = state
    s = np.asarray(shift, np.float64)
    robot = {**robot, "position": np.asarray(robot["position"], np.float64) + s, "goal": robot["goal"] + s}
    workers = {**workers, "positions": workers["positions"] + s}
    moved = {}
    for key, columns in (("segments", (0, 2)), ("boxes", (0,)), ("circles", (0,))):
        if key in obstacles:
            rows = np.array(obstacles[key], np.float64)
            for c in columns:
                rows[:, c : c + 2] += s
            moved[key] = rows
    return robot, workers, moved


def test_map_frame_coordinates_plan_as_near_the_origin(runtimes):
    """The same scenes shifted by 5e6 m (float32 rounds such coordinates to 0.5 m: 122 of 200 commands changed)
    give the same decisions: the runtime plans in a frame centred on the robot."""
    for name, rt in runtimes.items():
        for state in random_states(np.random.default_rng(17), 50, rt.config.kinematics):
            near = rt.plan(*state)
            far = rt.plan(*_shifted(state, (5e6, -3e6)))
            assert far.index == near.index and np.array_equal(far.admissible, near.admissible), name
            np.testing.assert_allclose(far.scores, near.scores, rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(far.command, near.command)
