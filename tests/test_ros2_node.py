"""The rover node without ROS: NodeCore (timing, safe stops, keys, limits), the pure message conversions,
the rclpy adapter against a fake rclpy, and a closed-loop scene recorded to a rosbag2 with ``rosbags`` and
replayed through the same conversions."""

from __future__ import annotations

import math
import sys
import types
from types import SimpleNamespace

import numpy as np
import pytest

from export import ros2_node as rn
from export.errors import InvalidInput, NodeConfigError
from export.node_core import (
    STOP,
    DetectionsInput,
    NodeConfig,
    NodeCore,
    OdometryInput,
    PeopleInput,
    ScanConfig,
    ScanInput,
    Twist,
    clamp_twist,
    command_to_twist,
    interpolate_pose,
    parse_key_text,
    points_to_obstacles,
    robot_to_world,
    scan_points,
    world_to_robot,
)
from export.runtime import load_artifact
from export.tasks import Key, SiteConfig, TaskState
from tests.export_helpers import MAX_WORKERS, make_artifact, run_with_imports_blocked

BENCH = (8.0, 0.0, 0.0)
ZONES = [(0.0, 0.0, math.pi)]
SITE = SiteConfig(bench=BENCH, zones=ZONES)
TICK = 0.05  # 20 Hz publishing
WALL_Y = 0.9  # corridor walls at y = +-WALL_Y, x in [-2, 12]


def goal_seeking(net_params):
    """SARL weights whose value is ``50 - d_goal`` (feature 0 of the self state) whatever the crowd: a policy
    that drives toward the goal, so the tests can check the node's behaviour without a trained network.
    Workers still matter through the DWA admissibility mask and the collision / discomfort reward."""
    import jax

    params = jax.tree_util.tree_map(np.zeros_like, jax.device_get(net_params))
    mlp3 = params["params"]["mlp3"]
    mlp3["dense_0"]["kernel"][0, 0] = -1.0
    mlp3["dense_0"]["bias"][0] = 50.0
    for name in ("dense_1", "dense_2", "dense_3"):
        mlp3[name]["kernel"][0, 0] = 1.0
    return params


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    from export.artifact import write_artifact

    base = tmp_path_factory.mktemp("node")
    planner, plan_params, env_params, net_params, _ = make_artifact(base / "random", "husky_lattice", "sarl", seed=0)
    return write_artifact(
        base / "goal",
        network_name="sarl",
        planner=planner,
        plan_params=plan_params,
        env_params=env_params,
        net_params=goal_seeking(net_params),
        max_workers=MAX_WORKERS,
    )


@pytest.fixture(scope="module")
def runtime(artifact):
    return load_artifact(artifact)


def core(runtime, **config) -> NodeCore:
    return NodeCore(runtime, SITE, NodeConfig(**config))


def feed(node, t, x=0.0, y=0.0, yaw=0.0, v=0.0, omega=0.0, people=()):
    node.on_odometry(OdometryInput(stamp=t, x=x, y=y, yaw=yaw, v=v, omega=omega))
    node.on_detections(DetectionsInput(stamp=t, positions=np.reshape(people, (-1, 2)), frame="world"))


# ------------------------------------------------------------------------------------------------
# NodeCore


def test_republishes_between_decisions_at_the_publish_rate(runtime):
    node = core(runtime)
    node.on_key("SEND")
    commands, decided = [], []
    for k in range(41):  # 2 s at 20 Hz
        t = k * TICK
        feed(node, t)
        commands.append(node.tick(t))
        decided.append(node.status.decided)
    assert node.tasks.state is TaskState.SENDING
    assert 20 <= sum(decided) <= 22  # 10 Hz decisions (+ the first)
    for k in range(1, len(commands)):
        if not decided[k]:
            assert commands[k] == commands[k - 1]  # republished, never paused
    assert max(c.linear_x for c in commands) > 0.2  # the robot is sent and drives


def test_safe_stop_on_stale_or_missing_inputs(runtime):
    node = core(runtime)
    assert node.tick(0.0) == STOP and node.status.reason == "no odometry received yet"
    node.on_odometry(OdometryInput(stamp=0.0, x=0.0, y=0.0, yaw=0.0))
    assert node.tick(0.0) == STOP and node.status.reason == "no people input received yet"
    node.on_key("SEND")
    for k in range(20):
        feed(node, k * TICK, v=min(0.05 * k, 0.5))
        node.tick(k * TICK)
    assert node.status.command.linear_x > 0 and not node.status.safe_stop
    t = 19 * TICK
    for k in range(1, 12):  # odometry stops; people keep coming
        node.on_detections(DetectionsInput(stamp=t + k * TICK, positions=np.zeros((0, 2))))
        twist = node.tick(t + k * TICK)
        if k * TICK > 0.3 + 1e-9:  # the artifact's max_robot_age
            assert twist == STOP and node.status.safe_stop and node.status.reason.startswith("stale odometry")
    assert node.status.braking and node.status.as_dict()["command"]["linear_x"] == 0.0
    t += 12 * TICK
    feed(node, t, v=0.0)
    assert node.tick(t).linear_x > 0 and node.status.decided  # back at once when odometry returns
    t += 0.6
    node.on_odometry(OdometryInput(stamp=t, x=0.0, y=0.0, yaw=0.0))
    assert node.tick(t) == STOP and node.status.reason.startswith("stale people input")
    # the scan, once seen, must stay fresh too
    node.on_detections(DetectionsInput(stamp=t, positions=np.zeros((0, 2))))
    node.on_scan(ScanInput(stamp=t - 0.6, angle_min=0.0, angle_increment=0.1, ranges=[1.0, 1.0]))
    assert node.tick(t) == STOP and node.status.reason.startswith("stale laser scan")


def test_any_runtime_error_stops_with_its_reason(runtime, monkeypatch):
    node = core(runtime, require_people=False)
    node.on_key("SEND")
    node.on_odometry(OdometryInput(stamp=0.0, x=0.0, y=0.0, yaw=0.0))

    def broken(*args, **kwargs):
        raise RuntimeError("network exploded")

    monkeypatch.setattr(node.runtime, "plan", broken)
    assert node.tick(0.0) == STOP
    assert node.status.safe_stop and "RuntimeError: network exploded" in node.status.reason
    monkeypatch.undo()
    node.on_odometry(OdometryInput(stamp=TICK, x=0.0, y=0.0, yaw=0.0))
    node.tick(TICK)
    assert node.status.decided and not node.status.safe_stop  # retried at the next tick


def test_key_presses_drive_the_task_machine(runtime):
    node = core(runtime)
    t = 0.0

    def step(*keys):
        nonlocal t
        for key in keys:
            node.on_key(key)
        feed(node, t)
        twist = node.tick(t)
        t += TICK
        return twist

    assert step() == Twist() and node.status.task_state == "IDLE"
    step("send")
    assert node.status.task_state == "SENDING" and node.status.goal == BENCH[:2] and node.status.decided
    step("STOP")
    assert node.status.task_state == "STOPPED" and node.status.braking
    assert "holding in STOPPED" in node.status.reason and node.status.goal is None
    step("SUMMON 1")  # ignored while stopped, with the reason
    assert node.status.task_state == "STOPPED" and node.status.ignored_keys[0][0] == "SUMMON"
    step("RESUME")
    assert node.status.task_state == "SENDING"
    step("CANCEL")
    assert node.status.task_state == "IDLE"
    with pytest.raises(InvalidInput, match="unknown key 'JUMP'"):
        node.on_key("JUMP")
    step()
    assert "JUMP" in node.status.last_input_error  # shown on the status topic


def test_commands_stay_within_the_kinematic_limits(runtime):
    rng = np.random.default_rng(0)
    node = core(runtime, require_people=False)
    node.on_key("SEND")
    bounds = node.bounds
    clipped = 0
    for k in range(120):  # random robot states and crowds; from tick 60 on, measured states beyond the limits
        t = k * TICK
        over = 1.0 if k < 60 else 1.6
        node.on_odometry(
            OdometryInput(
                stamp=t,
                x=rng.uniform(-2, 6),
                y=rng.uniform(-1, 1),
                yaw=rng.uniform(-3, 3),
                v=rng.uniform(0.0, over),
                omega=rng.uniform(-over, over),
            )
        )
        people = rng.uniform([-2, -2], [8, 2], (int(rng.integers(0, 6)), 2))
        node.on_detections(DetectionsInput(stamp=t, positions=people, frame="world"))
        twist = node.tick(t)
        clipped += "clipped to the static limits" in node.status.reason
        assert bounds["v_min"] <= twist.linear_x <= bounds["v_max"]
        assert abs(twist.angular_z) <= bounds["omega"] and twist.linear_y == 0.0
        if k == 59:  # within the limits the planner's lattice never needs the clamp
            assert node.status.clamped == 0
    # beyond them the dynamic window itself leaves the limits (e.g. v 1.5 -> fastest braking to 1.25); the
    # runtime's plan() clips to the static limits (and says so), so the node's own clamp stays a backstop
    assert node.status.clamped == 0 and clipped > 0
    assert clamp_twist(Twist(5.0, 1.0, -9.0), bounds) == (Twist(1.0, 0.0, -1.0), True)
    assert clamp_twist(Twist(math.nan, 0.0, 0.1), bounds) == (STOP, True)


def test_tracks_source_and_time_jumps(runtime):
    node = NodeCore(runtime, SITE, NodeConfig(people_source="tracks"))
    with pytest.raises(InvalidInput, match="use on_people"):
        node.on_detections(DetectionsInput(stamp=0.0, positions=np.zeros((0, 2))))
    node.on_odometry(OdometryInput(stamp=1.0, x=0.0, y=0.0, yaw=0.0))
    node.on_people(PeopleInput(stamp=1.0, ids=[7], positions=[[1.0, 0.5]], velocities=[[0.0, 0.0]]))
    node.on_key("ACCOMPANY")  # the worker next to the robot
    node.tick(1.0)
    assert node.status.task_state == "ACCOMPANYING" and node.status.target_id == 7 and node.status.num_workers == 1
    assert node.tick(0.5) == STOP and "clock jumped back" in node.status.reason
    assert node.tasks.state is TaskState.IDLE and node.status.reason  # reset: nothing carries over


def test_config_errors_are_typed(runtime):
    with pytest.raises(NodeConfigError, match="publish_rate must be >= 10"):
        NodeConfig(publish_rate=5.0)
    with pytest.raises(NodeConfigError, match="exceeds the artifact's max_robot_age"):
        NodeCore(runtime, SITE, NodeConfig(max_odom_age=1.0))
    with pytest.raises(NodeConfigError, match="people_source"):
        NodeConfig(people_source="radar")


# ------------------------------------------------------------------------------------------------
# pure helpers


def test_scan_to_obstacles():
    angles = np.linspace(-0.5, 0.5, 11)
    ranges = np.full(11, 2.0)
    ranges[5] = np.inf  # no return
    ranges[9] = 0.01  # below range_min
    scan = ScanInput(stamp=0.0, angle_min=-0.5, angle_increment=0.1, ranges=ranges, range_min=0.1, range_max=10.0)
    pts = scan_points(scan, ScanConfig(sensor_pose=(0.5, 0.0, 0.0)))
    assert len(pts) == 9
    np.testing.assert_allclose(pts[0], [0.5 + 2 * math.cos(angles[0]), 2 * math.sin(angles[0])], atol=1e-12)
    obstacles = points_to_obstacles(pts, join_distance=0.3, point_radius=0.05)
    # beams 0.2 m apart on the arc: runs 0-4, 6-8 become segments; 10 is isolated (9 dropped)
    assert len(obstacles.segments) == 6 and len(obstacles.circles) == 1
    assert len(scan_points(scan, ScanConfig(max_points=3))) == 3
    assert len(scan_points(scan, ScanConfig(max_range=1.0))) == 0


def test_frames_and_pose_interpolation():
    pose = (1.0, 2.0, math.pi / 2)
    pts = np.array([[1.0, 0.0], [0.0, -1.0]])
    np.testing.assert_allclose(robot_to_world(pts, pose), [[1.0, 3.0], [2.0, 2.0]], atol=1e-12)
    np.testing.assert_allclose(world_to_robot(robot_to_world(pts, pose), pose), pts, atol=1e-12)
    stamps, poses = [0.0, 1.0], [np.array([0.0, 0.0, 3.0]), np.array([1.0, 0.0, -3.0])]
    mid = interpolate_pose(stamps, poses, 0.5)
    assert mid[0] == pytest.approx(0.5) and abs(abs(mid[2]) - math.pi) < 1e-9  # the short way round
    assert interpolate_pose(stamps, poses, 5.0)[0] == 1.0


def test_command_to_twist():
    assert command_to_twist((0.5, 0.2), "unicycle", 1.0, 0.25) == Twist(0.5, 0.0, 0.2)
    t = command_to_twist((0.0, 1.0), "holonomic", math.pi / 2, 0.25)  # world +y while facing +y: forward
    assert t.linear_x == pytest.approx(1.0) and abs(t.linear_y) < 1e-12
    assert command_to_twist((0.5, 0.1), "rotate_then_move", 0.0, 0.25).angular_z == pytest.approx(0.4)


def test_key_text():
    assert parse_key_text("summon 2").zone == 2 and parse_key_text("SUMMON worker=3").worker_id == 3
    assert parse_key_text("ACCOMPANY 4").worker_id == 4 and parse_key_text("3").key is Key.ZONE_3
    for bad in ("", "SEND 2", "SUMMON x", "FLY"):
        with pytest.raises(InvalidInput):
            parse_key_text(bad)


def _header(t, frame):
    sec, nanosec = rn.seconds_to_stamp(t)
    return SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=frame)


def _vec(x=0.0, y=0.0, z=0.0):
    return SimpleNamespace(x=x, y=y, z=z)


def test_message_conversions_on_duck_typed_messages():
    qx, qy, qz, qw = rn.quaternion_from_yaw(2.5)
    odom = SimpleNamespace(
        header=_header(12.25, "odom"),
        pose=SimpleNamespace(
            pose=SimpleNamespace(position=_vec(1.0, 2.0), orientation=SimpleNamespace(x=qx, y=qy, z=qz, w=qw))
        ),
        twist=SimpleNamespace(twist=SimpleNamespace(linear=_vec(0.4), angular=_vec(z=-0.2))),
    )
    o = rn.odometry_from_msg(odom, "odom")
    assert (o.stamp, o.x, o.y, o.v, o.omega) == (pytest.approx(12.25), 1.0, 2.0, 0.4, -0.2)
    assert o.yaw == pytest.approx(2.5)
    with pytest.raises(InvalidInput, match="not the world frame 'map'"):
        rn.odometry_from_msg(odom, "map")
    poses = SimpleNamespace(header=_header(3.0, "base_link"), poses=[SimpleNamespace(position=_vec(2.0, -1.0))])
    d = rn.detections_from_pose_array(poses, camera_id=1)
    assert d.frame == "robot" and d.camera_id == 1 and d.positions.tolist() == [[2.0, -1.0]]
    poses.header.frame_id = "camera_link"
    with pytest.raises(InvalidInput, match="does no TF"):
        rn.detections_from_pose_array(poses)
    keys, state = rn.keys_from_joy(SimpleNamespace(buttons=[1, 0, 1]), (), ("SEND", "STOP", ""))
    assert keys == ["SEND"]
    keys, state = rn.keys_from_joy(SimpleNamespace(buttons=[1, 1, 0]), state, ("SEND", "STOP", ""))
    assert keys == ["STOP"]  # SEND is held, not pressed again
    msg = rn.fill_twist(SimpleNamespace(linear=_vec(), angular=_vec()), Twist(0.3, 0.0, -0.1))
    assert (msg.linear.x, msg.angular.z) == (0.3, -0.1)


def test_settings_from_parameters(artifact):
    with pytest.raises(NodeConfigError, match="no artifact"):
        rn.settings_from_parameters({})
    with pytest.raises(NodeConfigError, match="'bench' must be"):
        rn.settings_from_parameters({"artifact": str(artifact)})
    with pytest.raises(NodeConfigError, match="unknown parameter"):
        rn.settings_from_parameters({"artifact": str(artifact), "benchh": [1.0, 2.0]})
    s = rn.settings_from_parameters(
        {
            "artifact": str(artifact),
            "bench": [8.0, 0.0, 0.0],
            "zones": [0.0, 0.0, 3.14],
            "scan_topic": "",
            "max_odom_age": 0.2,
        }
    )
    assert s.site.num_zones == 1 and s.config.max_odom_age == 0.2 and not s.config.require_scan


def test_main_without_rclpy_says_to_source_ros(monkeypatch, capsys):
    from jaxnav.cli import main as jaxnav_main

    monkeypatch.setitem(sys.modules, "rclpy", None)  # import rclpy -> ImportError
    assert rn.main(["some/artifact"]) == 2
    assert "source" in capsys.readouterr().err
    assert jaxnav_main(["ros2-node", "some/artifact", "--ros-args", "-p", "bench:=[1.0,2.0]"]) == 2
    assert "ROS 2 install" in capsys.readouterr().err


def test_node_modules_import_without_jax_or_ros(artifact):
    """The core and the adapter's pure helpers run where neither JAX nor ROS is installed."""
    proc = run_with_imports_blocked(
        ("jax", "jaxlib", "flax", "optax", "orbax", "chex", "rclpy", "geometry_msgs", "nav_msgs"),
        f"""
        from export.node_core import NodeConfig, NodeCore, OdometryInput
        from export.ros2_node import main
        from export.tasks import SiteConfig
        node = NodeCore.from_artifact({str(artifact)!r}, SiteConfig(bench=(8.0, 0.0), zones=[]),
                                      NodeConfig(require_people=False))
        node.on_odometry(OdometryInput(stamp=0.0, x=0.0, y=0.0, yaw=0.0))
        node.on_key("SEND")
        assert node.tick(0.0).linear_x >= 0 and node.status.task_state == "SENDING", node.status
        assert main(["x"]) == 2
        print("ok")
    """,
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_node_wiring_with_a_fake_rclpy(artifact, monkeypatch):
    """The adapter against a minimal stand-in of the rclpy API it uses (no ROS here)."""
    created = {}

    class Msg(SimpleNamespace):
        OK, WARN, ERROR = b"\x00", b"\x01", b"\x02"

        def __init__(self, **kw):
            super().__init__(linear=_vec(), angular=_vec(), header=_header(0.0, ""), **kw)

    class FakeNode:
        def __init__(self, name):
            self.params, self.subs, self.pubs, self.timers, self.name = {}, {}, {}, [], name
            created["node"] = self

        def declare_parameter(self, name, value, descriptor=None):
            overrides = {"bench": [8.0, 0.0, 0.0], "zones": [0.0, 0.0, 3.14]}
            self.params[name] = overrides.get(name, value)

        def get_parameter(self, name):
            return SimpleNamespace(value=self.params[name])

        def create_subscription(self, kind, topic, callback, qos):
            self.subs[topic] = callback

        def create_publisher(self, kind, topic, qos):
            self.pubs[topic] = []
            return SimpleNamespace(publish=self.pubs[topic].append)

        def create_timer(self, period, callback):
            self.timers.append((period, callback))

        def get_logger(self):
            return SimpleNamespace(info=lambda *a, **k: None, warning=lambda *a, **k: created.setdefault("warn", a))

        def get_name(self):
            return self.name

        def get_clock(self):
            now = created.get("now", 0.0)
            return SimpleNamespace(now=lambda: SimpleNamespace(nanoseconds=int(now * 1e9), to_msg=lambda: None))

    def module(name, **attrs):
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, m)

    module("rclpy")
    module("rclpy.node", Node=FakeNode)
    module("rclpy.qos", qos_profile_sensor_data="sensor")
    module("rcl_interfaces")
    module("rcl_interfaces.msg", ParameterDescriptor=lambda **kw: kw)
    for pkg, names in (
        ("diagnostic_msgs", ("DiagnosticArray", "DiagnosticStatus", "KeyValue")),
        ("geometry_msgs", ("PoseArray", "Twist")),
        ("nav_msgs", ("Odometry",)),
        ("sensor_msgs", ("Joy", "LaserScan")),
        ("std_msgs", ("String",)),
    ):
        module(pkg)
        module(f"{pkg}.msg", **{n: Msg for n in names})
    node = rn.build_node(str(artifact))
    fake = created["node"]
    assert set(fake.subs) == {"odom", "people", "scan", "keypad"} and fake.timers[0][0] == pytest.approx(0.05)
    odom = SimpleNamespace(
        header=_header(0.0, "odom"),
        pose=SimpleNamespace(pose=SimpleNamespace(position=_vec(), orientation=SimpleNamespace(x=0, y=0, z=0, w=1))),
        twist=SimpleNamespace(twist=SimpleNamespace(linear=_vec(), angular=_vec())),
    )
    fake.subs["odom"](odom)
    fake.subs["people"](SimpleNamespace(header=_header(0.0, "camera"), poses=[]))  # wrong frame: warned, not raised
    assert "people rejected" in created["warn"][0]
    fake.subs["people"](SimpleNamespace(header=_header(0.0, "base_link"), poses=[]))
    fake.subs["scan"](
        SimpleNamespace(
            header=_header(0.0, "laser"),
            angle_min=0.0,
            angle_increment=0.1,
            ranges=[2.0, 2.0],
            range_min=0.1,
            range_max=10.0,
        )
    )
    fake.subs["keypad"](SimpleNamespace(data="SEND"))
    fake.timers[0][1]()
    assert len(fake.pubs["cmd_vel"]) == 1 and node.core.status.task_state == "SENDING"
    assert fake.pubs["~/status"] and fake.pubs["/diagnostics"][0].status[0].level in (b"\x00", b"\x01")


# ------------------------------------------------------------------------------------------------
# replay: a closed-loop scene recorded to a rosbag2, read back and fed through the same conversions

WORKER_PATH = [(0.0, (3.5, 2.5)), (0.5, (3.5, 2.5)), (3.0, (3.5, 0.0)), (7.0, (3.5, 0.0)), (9.5, (3.5, -2.5))]
SCENE_END = 14.0
SEND_AT = 0.5


def worker_at(t):
    times = [p[0] for p in WORKER_PATH]
    xs, ys = zip(*[p[1] for p in WORKER_PATH])
    return np.array([np.interp(t, times, xs), np.interp(t, times, ys)])


def corridor_scan(pose, angles, max_range=10.0):
    """Ranges of a laser at the robot centre against the walls y = +-WALL_Y, x in [-2, 12]."""
    x, y, yaw = pose
    phi = yaw + angles
    s, c = np.sin(phi), np.cos(phi)
    ranges = np.full(len(angles), np.inf)
    for wall in (WALL_Y, -WALL_Y):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wall - y) / s
        hit = (t > 0) & np.isfinite(t) & (np.abs(x + t * c - 5.0) <= 7.0) & (t <= max_range)
        ranges = np.where(hit & (t < ranges), t, ranges)
    return ranges


class Messages:
    """rosbags message builders (the typestore's classes need every field)."""

    def __init__(self, ts):
        self.ts, self.T = ts, ts.types

    def header(self, t, frame):
        sec, nanosec = rn.seconds_to_stamp(t)
        return self.T["std_msgs/msg/Header"](
            stamp=self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame
        )

    def pose(self, x, y, yaw=0.0):
        T = self.T
        q = rn.quaternion_from_yaw(yaw)
        orientation = T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=orientation
        )

    def twist(self, v, omega):
        V = self.T["geometry_msgs/msg/Vector3"]
        return self.T["geometry_msgs/msg/Twist"](linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=omega))

    def odometry(self, t, pose, v, omega):
        T = self.T
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(*pose), covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=self.twist(v, omega), covariance=np.zeros(36)),
        )

    def people(self, t, robot_frame_positions):
        poses = [self.pose(float(x), float(y)) for x, y in robot_frame_positions]
        return self.T["geometry_msgs/msg/PoseArray"](header=self.header(t, "base_link"), poses=poses)

    def scan(self, t, angles, ranges):
        return self.T["sensor_msgs/msg/LaserScan"](
            header=self.header(t, "laser"),
            angle_min=float(angles[0]),
            angle_max=float(angles[-1]),
            angle_increment=float(angles[1] - angles[0]),
            time_increment=0.0,
            scan_time=0.1,
            range_min=0.05,
            range_max=10.0,
            ranges=ranges.astype(np.float32),
            intensities=np.zeros(0, np.float32),
        )

    def key(self, text):
        return self.T["std_msgs/msg/String"](data=text)


TOPICS = {
    "/odom": "nav_msgs/msg/Odometry",
    "/people": "geometry_msgs/msg/PoseArray",
    "/scan": "sensor_msgs/msg/LaserScan",
    "/keypad": "std_msgs/msg/String",
    "/cmd_vel": "geometry_msgs/msg/Twist",
}


def deliver(node, topic, msg):
    """What the ROS node's subscriptions do, through the same pure conversions."""
    if topic == "/odom":
        node.on_odometry(rn.odometry_from_msg(msg, "odom"))
    elif topic == "/people":
        node.on_detections(rn.detections_from_pose_array(msg, 0, "base_link", "odom"))
    elif topic == "/scan":
        node.on_scan(rn.scan_from_msg(msg))
    elif topic == "/keypad":
        node.on_key(rn.keypress_from_string(msg))


def record_scene(runtime, path):
    """Drive a simulated Husky (unicycle, 1 m/s^2 / 1 rad/s^2 acceleration limits) with a NodeCore in the loop
    and write every input and every published command to a rosbag2. Returns the robot's trajectory."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    m = Messages(ts)
    node = NodeCore(runtime, SITE, NodeConfig(require_scan=True))
    rng = np.random.default_rng(3)
    angles = np.linspace(-3 * math.pi / 4, 3 * math.pi / 4, 181)  # 1.5 degrees
    pose, v, w = np.array([0.0, 0.0, 0.0]), 0.0, 0.0
    trajectory = []
    with Writer(path, version=8) as writer:
        conns = {topic: writer.add_connection(topic, kind, typestore=ts) for topic, kind in TOPICS.items()}

        def write(topic, t, msg):
            writer.write(conns[topic], int(round(t * 1e9)), ts.serialize_cdr(msg, TOPICS[topic]))
            if topic != "/cmd_vel":
                deliver(node, topic, msg)

        for k in range(int(SCENE_END / TICK) + 1):
            t = k * TICK
            write("/odom", t, m.odometry(t, pose, v, w))
            if k % 2 == 0:  # cameras and laser at 10 Hz
                seen = world_to_robot(worker_at(t)[None], pose) + rng.normal(0, 0.02, (1, 2))
                write("/people", t, m.people(t, seen))
                write("/scan", t, m.scan(t, angles, corridor_scan(pose, angles)))
            if abs(t - SEND_AT) < 1e-9:
                write("/keypad", t, m.key("SEND"))
            twist = node.tick(t)
            write("/cmd_vel", t, m.twist(twist.linear_x, twist.angular_z))
            trajectory.append((t, *pose, v, node.status.task_state))
            for _ in range(5):  # 100 Hz physics until the next tick
                v += float(np.clip(twist.linear_x - v, -0.01, 0.01))
                w += float(np.clip(twist.angular_z - w, -0.01, 0.01))
                pose = pose + 0.01 * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
    return trajectory


def replay(runtime, path):
    """Read the bag back in timestamp order: inputs through the conversions into a fresh NodeCore, one tick per
    recorded cmd_vel (the node's timer). Returns ``(stamps, replayed, recorded, statuses)``."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    node = NodeCore(runtime, SITE, NodeConfig(require_scan=True))
    stamps, replayed, recorded, statuses = [], [], [], []
    with Reader(path) as reader:
        assert {c.topic for c in reader.connections} == set(TOPICS)
        messages = sorted(
            ((t, c.topic == "/cmd_vel", c.topic, raw) for c, t, raw in reader.messages()), key=lambda m: m[:2]
        )  # inputs before the tick of the same instant
        for t, is_cmd, topic, raw in messages:
            msg = ts.deserialize_cdr(raw, TOPICS[topic])
            if is_cmd:
                stamps.append(t * 1e-9)
                replayed.append(node.tick(t * 1e-9))
                recorded.append((msg.linear.x, msg.angular.z))
                statuses.append(node.status)
            else:
                deliver(node, topic, msg)
    return np.array(stamps), replayed, np.array(recorded), statuses


@pytest.mark.slow
def test_rosbag_replay_of_a_send_with_a_crossing_worker(runtime, tmp_path):
    pytest.importorskip("rosbags")
    trajectory = record_scene(runtime, tmp_path / "scene")
    stamps, replayed, recorded, statuses = replay(runtime, tmp_path / "scene")
    commands = np.array([(c.linear_x, c.angular_z) for c in replayed])
    t = stamps

    # the replay reproduces the recorded command stream exactly (same inputs, same conversions, same core)
    np.testing.assert_array_equal(commands, recorded)
    # published at 20 Hz without a gap; decisions at 10 Hz (+ the key press)
    assert len(t) == int(SCENE_END / TICK) + 1 and np.max(np.diff(t)) <= TICK + 1e-6
    decisions = sum(s.decided for s in statuses)
    assert SCENE_END * 10 <= decisions <= SCENE_END * 10 + 3
    # never outside the Husky's limits, never a safe stop (all inputs fresh)
    assert np.all((commands[:, 0] >= 0.0) & (commands[:, 0] <= 1.0)) and np.all(np.abs(commands[:, 1]) <= 1.0)
    assert not any(s.safe_stop for s in statuses[1:]) and statuses[-1].clamped == 0
    # IDLE until SEND: holds still
    assert np.all(commands[t < SEND_AT, 0] == 0.0)
    # drives toward the bench before the worker arrives
    x = np.array([p[1] for p in trajectory])
    y = np.array([p[2] for p in trajectory])
    speed = np.array([p[4] for p in trajectory])
    assert x[np.searchsorted(t, 2.5)] > 0.8 and commands[(t > 1.0) & (t < 2.5), 0].max() > 0.5
    # the worker blocks the corridor (t in [3, 7]): the robot brakes to a stop in front of them, no contact
    blocked = (t > 4.5) & (t < 7.0)
    assert commands[blocked, 0].mean() < 0.05 and commands[blocked, 0].max() <= 0.15 and speed[blocked].max() <= 0.15
    assert x[blocked].max() - x[blocked].min() < 0.1  # creeps at most a few cm (the DWA worker margin)
    assert any(s.braking and s.task_state == "SENDING" for s, b in zip(statuses, blocked) if b)
    gap = np.hypot(x - np.array([worker_at(s)[0] for s in t]), y - np.array([worker_at(s)[1] for s in t])) - 0.6
    assert gap.min() > 0.0
    assert np.max(x[blocked]) < 3.5 - 0.6
    # resumes once the worker has left, arrives at the bench and holds there
    assert commands[(t > 7.5) & (t < 10.0), 0].max() > 0.5
    assert statuses[-1].task_state == "ARRIVED" and np.hypot(x[-1] - BENCH[0], y[-1] - BENCH[1]) < 0.35
    assert commands[-1, 0] <= 0.05
    assert np.all(np.abs(y) < WALL_Y - 0.3)  # stayed in the corridor
