"""The rover's ROS 2 node: a thin rclpy adapter around :class:`export.node_core.NodeCore`.

All logic lives in ``export/node_core.py`` (ROS-free, tested without ROS). This module holds pure,
duck-typed message <-> dataclass conversions (they read attributes only, so rclpy messages, rosbags
messages and ``SimpleNamespace`` fakes all work) and, behind :func:`build_node` / :func:`main`, the
rclpy node. rclpy and the message packages are imported only there, so this module imports without
ROS (for documentation and tests); ``main`` without rclpy exits with a message saying to source a
ROS 2 install. rclpy is not on PyPI in an official form: it comes from the user's ROS 2 install.

**Topics** (names are parameters; message types are all in standard ROS 2 ``common_interfaces``):

================== ============================= ===================================================
subscribed         ``nav_msgs/Odometry``          ``odom_topic``: pose in ``world_frame``, twist in the
                                                  base frame (``twist.linear.x``, ``angular.z``)
subscribed         ``geometry_msgs/PoseArray``    ``people_topics``, one per camera (the camera id is
                                                  the list index): person positions in ``base_frame``
                                                  (robot-frame detections) or ``world_frame``; fused
                                                  and tracked by :mod:`export.tracking` (ids,
                                                  velocities); confidence 1 (no score field); every
                                                  camera must stay fresh (one gone silent stops)
subscribed         ``sensor_msgs/LaserScan``      ``scan_topic`` ('' disables): local obstacles; the
                                                  laser's mounting pose is ``laser_pose``
subscribed         ``std_msgs/String`` or         ``keypad_topic``: key names / text (``"SEND"``,
                   ``sensor_msgs/Joy``            ``"SUMMON 2"``, ``"ACCOMPANY worker=4"``) or Joy
                                                  buttons mapped by ``joy_buttons`` (rising edges)
published          ``geometry_msgs/Twist``        ``cmd_vel_topic`` at ``publish_rate`` (>= 10 Hz,
                                                  never pausing: the Husky's controller times out)
published          ``std_msgs/String``            ``status_topic``: :class:`NodeStatus` as JSON
published          ``diagnostic_msgs/             ``diagnostics_topic``: OK driving, WARN braking,
                   DiagnosticArray``              ERROR safe stop, with the status as key-values
================== ============================= ===================================================

Why these types: ``people_msgs/People`` or ``spencer_tracking_msgs`` carry velocities but are not
part of every ROS 2 install; ``PoseArray`` is, and the node's own tracker supplies ids and
velocities. The node does no TF lookups: odometry must be in ``world_frame`` (the frame of the
bench and zones; feed a localised odometry if they are in ``map``), people in ``base_frame`` or
``world_frame``, and the laser is placed by ``laser_pose``. Stamps are ``header.stamp``; the clock
is the node's (``use_sim_time`` for bag replays).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys

# One BLAS thread (before numpy loads): the decision's small matrix products are several times slower
# multithreaded on a busy onboard computer; export OPENBLAS_NUM_THREADS etc. to override.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.errors import ArtifactError, InvalidInput, NodeConfigError
from export.node_core import (
    DetectionsInput,
    NodeConfig,
    NodeCore,
    NodeStatus,
    OdometryInput,
    ScanConfig,
    ScanInput,
    Twist,
    parse_key_text,
)
from export.tasks import KeyPress, SiteConfig, TaskError, parse_key
from export.tracking import TrackerConfig

ROS_MISSING = (
    "jaxnav-ros2 needs rclpy, which comes with a ROS 2 install (not from PyPI): source it first, "
    "e.g. `source /opt/ros/humble/setup.bash`, then run `pip install .[ros2]` in that shell and retry"
)

# name: (default, ROS parameter type, description); lists that may be empty default to None (dynamically typed)
PARAMETERS: dict[str, tuple] = {
    "artifact": ("", "string", "artifact directory (manifest.json + weights); the command-line argument wins"),
    "world_frame": ("odom", "string", "frame of odometry, bench, zones and obstacles ('' accepts any)"),
    "base_frame": ("base_link", "string", "robot frame; people poses in it are robot-frame detections"),
    "odom_topic": ("odom", "string", "nav_msgs/Odometry"),
    "people_topics": (["people"], "string_array", "geometry_msgs/PoseArray topics, one per camera"),
    "scan_topic": ("scan", "string", "sensor_msgs/LaserScan ('' disables)"),
    "keypad_topic": ("keypad", "string", "keypad topic"),
    "keypad_type": ("string", "string", "'string' (std_msgs/String) or 'joy' (sensor_msgs/Joy)"),
    "joy_buttons": (None, "string_array", "key name per sensor_msgs/Joy button index ('' = unused)"),
    "cmd_vel_topic": ("cmd_vel", "string", "geometry_msgs/Twist output"),
    "status_topic": ("~/status", "string", "std_msgs/String JSON status"),
    "diagnostics_topic": ("/diagnostics", "string", "diagnostic_msgs/DiagnosticArray"),
    "decision_rate": (10.0, "double", "planner decisions per second"),
    "publish_rate": (20.0, "double", "cmd_vel publications per second (>= 10)"),
    "status_rate": (2.0, "double", "status and diagnostics publications per second"),
    "max_odom_age": (0.0, "double", "odometry age limit in s (0: the artifact's max_robot_age)"),
    "max_people_age": (0.0, "double", "people age limit in s (0: the artifact's max_workers_age)"),
    "max_obstacle_age": (0.5, "double", "scan age limit in s"),
    "future_tolerance": (0.05, "double", "s: inputs stamped later than now + this are dropped (resynchronising)"),
    "clock_jitter": (0.1, "double", "s: the clock going back by at most this is held; by more, the node resets"),
    "require_people": (True, "bool", "stop until people input has arrived"),
    "require_scan": (True, "bool", "stop until a scan has arrived (ignored without scan_topic)"),
    "bench": (None, "double_array", "workbench access pose x, y[, heading] in world_frame (required)"),
    "zones": (None, "double_array", "work-zone access poses, x, y, heading per zone, flat"),
    "laser_pose": ([0.0, 0.0, 0.0], "double_array", "laser x, y, yaw in base_frame"),
    "scan_max_range": (5.0, "double", "scan returns beyond this are ignored (m)"),
    "scan_max_points": (240, "integer", "beams kept per scan"),
    "scan_join_distance": (0.3, "double", "consecutive returns closer than this become a segment (m)"),
    "scan_point_radius": (0.05, "double", "radius of an isolated return (m)"),
    "worker_radius": (0.3, "double", "radius of a tracked person (m)"),
}


@dataclass(frozen=True)
class NodeSettings:
    """Everything the node needs from its parameters (:func:`settings_from_parameters`)."""

    artifact: str
    world_frame: str
    base_frame: str
    odom_topic: str
    people_topics: tuple
    scan_topic: str
    keypad_topic: str
    keypad_type: str
    joy_buttons: tuple
    cmd_vel_topic: str
    status_topic: str
    diagnostics_topic: str
    status_rate: float
    config: NodeConfig
    site: SiteConfig


def settings_from_parameters(values: dict) -> NodeSettings:
    """Validated :class:`NodeSettings` from parameter values (missing names take :data:`PARAMETERS`' defaults)."""
    unknown = sorted(set(values) - set(PARAMETERS))
    if unknown:
        raise NodeConfigError(f"unknown parameter(s) {unknown}; known: {sorted(PARAMETERS)}")
    v = {name: values.get(name, spec[0]) for name, spec in PARAMETERS.items()}
    v = {name: (spec[0] if v[name] is None and spec[0] is not None else v[name]) for name, spec in PARAMETERS.items()}
    if not v["artifact"]:
        raise NodeConfigError("no artifact: pass its directory as the argument or set the 'artifact' parameter")
    bench = np.asarray(v["bench"] or (), np.float64)
    if bench.shape not in ((2,), (3,)):
        raise NodeConfigError(
            f"parameter 'bench' must be x, y[, heading] in {v['world_frame'] or 'the world frame'}, got {list(bench)}"
        )
    zones = np.asarray(v["zones"] or (), np.float64)
    if zones.size % 3:
        raise NodeConfigError(f"parameter 'zones' must hold x, y, heading per zone, got {zones.size} numbers")
    if v["keypad_type"] not in ("string", "joy"):
        raise NodeConfigError(f"parameter 'keypad_type' must be 'string' or 'joy', got {v['keypad_type']!r}")
    joy = tuple(str(k) for k in (v["joy_buttons"] or ()))
    for key in joy:
        if key:
            try:
                parse_key(key)
            except TaskError as error:
                raise NodeConfigError(f"parameter 'joy_buttons': {error}") from None
    if v["keypad_type"] == "joy" and not any(joy):
        raise NodeConfigError("keypad_type 'joy' needs 'joy_buttons' (a key name per button index)")
    people_topics = tuple(str(t) for t in (v["people_topics"] or ()) if t)
    try:
        site = SiteConfig(bench=bench, zones=zones.reshape(-1, 3))
        scan = ScanConfig(
            sensor_pose=tuple(v["laser_pose"]),
            max_range=float(v["scan_max_range"]),
            max_points=int(v["scan_max_points"]),
            join_distance=float(v["scan_join_distance"]),
            point_radius=float(v["scan_point_radius"]),
        )
        config = NodeConfig(
            decision_rate=float(v["decision_rate"]),
            publish_rate=float(v["publish_rate"]),
            max_odom_age=float(v["max_odom_age"]) or None,
            max_people_age=float(v["max_people_age"]) or None,
            max_obstacle_age=float(v["max_obstacle_age"]),
            future_tolerance=float(v["future_tolerance"]),
            clock_jitter=float(v["clock_jitter"]),
            require_people=bool(v["require_people"]) and bool(people_topics),
            require_scan=bool(v["require_scan"]) and bool(v["scan_topic"]),
            worker_radius=float(v["worker_radius"]),
            scan=scan,
            # one camera per topic, each expected to stay fresh (a camera gone silent stops the robot)
            tracker=TrackerConfig(camera_ids=tuple(range(len(people_topics)))) if people_topics else None,
        )
    except (TaskError, TypeError, ValueError) as error:
        if isinstance(error, NodeConfigError):
            raise
        raise NodeConfigError(f"bad node parameters: {error}") from None
    rate = float(v["status_rate"])
    if not (math.isfinite(rate) and rate > 0):
        raise NodeConfigError(f"parameter 'status_rate' must be > 0, got {rate}")
    return NodeSettings(
        artifact=str(v["artifact"]),
        world_frame=str(v["world_frame"]),
        base_frame=str(v["base_frame"]),
        odom_topic=str(v["odom_topic"]),
        people_topics=people_topics,
        scan_topic=str(v["scan_topic"]),
        keypad_topic=str(v["keypad_topic"]),
        keypad_type=str(v["keypad_type"]),
        joy_buttons=joy,
        cmd_vel_topic=str(v["cmd_vel_topic"]),
        status_topic=str(v["status_topic"]),
        diagnostics_topic=str(v["diagnostics_topic"]),
        status_rate=rate,
        config=config,
        site=site,
    )


# ============================================================================================
# pure message conversions (duck-typed)
# ============================================================================================


def _message(what: str):
    """Decorate a conversion so a malformed message (missing or mistyped fields) raises :class:`InvalidInput`
    naming ``what`` instead of a raw ``AttributeError`` / ``TypeError`` / ``ValueError``."""

    def wrap(convert):
        @functools.wraps(convert)
        def converted(*args, **kwargs):
            try:
                return convert(*args, **kwargs)
            except InvalidInput:
                raise
            except (AttributeError, TypeError, ValueError, OverflowError, IndexError) as error:
                raise InvalidInput(f"malformed {what} message: {type(error).__name__}: {error}") from None

        return converted

    return wrap


@_message("time stamp")
def stamp_seconds(stamp) -> float:
    """``builtin_interfaces/Time`` -> seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def seconds_to_stamp(t: float) -> tuple[int, int]:
    """Seconds -> ``(sec, nanosec)`` of a ``builtin_interfaces/Time``."""
    ns = int(round(float(t) * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def yaw_from_quaternion(q) -> float:
    """The yaw (rotation about z) of a ``geometry_msgs/Quaternion``."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def _same_frame(a: str, b: str) -> bool:
    return str(a).lstrip("/") == str(b).lstrip("/")


@_message("odometry")
def odometry_from_msg(msg, world_frame: str = "") -> OdometryInput:
    """``nav_msgs/Odometry`` -> :class:`OdometryInput` (pose in ``header.frame_id``, twist in the child
    frame); a pose in another frame than ``world_frame`` (unless '') is rejected."""
    frame = msg.header.frame_id
    if world_frame and frame and not _same_frame(frame, world_frame):
        raise InvalidInput(f"odometry is in frame {frame!r}, not the world frame {world_frame!r} (the node does no TF)")
    p, q, t = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    return OdometryInput(
        stamp=stamp_seconds(msg.header.stamp),
        x=p.x,
        y=p.y,
        yaw=yaw_from_quaternion(q),
        v=t.linear.x,
        v_lateral=t.linear.y,
        omega=t.angular.z,
    )


@_message("people PoseArray")
def detections_from_pose_array(
    msg, camera_id=0, base_frame: str = "base_link", world_frame: str = "odom"
) -> DetectionsInput:
    """``geometry_msgs/PoseArray`` of people -> :class:`DetectionsInput` (robot frame if ``header.frame_id`` is
    ``base_frame``, world frame if it is ``world_frame``; other frames are rejected: the node does no TF)."""
    frame = msg.header.frame_id
    if _same_frame(frame, base_frame):
        kind = "robot"
    elif world_frame and _same_frame(frame, world_frame):
        kind = "world"
    else:
        raise InvalidInput(
            f"people PoseArray in frame {frame!r}: publish it in {base_frame!r} or {world_frame!r} "
            "(the node does no TF lookups)"
        )
    positions = [(float(p.position.x), float(p.position.y)) for p in msg.poses]
    return DetectionsInput(
        stamp=stamp_seconds(msg.header.stamp), positions=np.reshape(positions, (-1, 2)), camera_id=camera_id, frame=kind
    )


@_message("laser scan")
def scan_from_msg(msg) -> ScanInput:
    """``sensor_msgs/LaserScan`` -> :class:`ScanInput` (the laser's mounting pose is a node parameter)."""
    return ScanInput(
        stamp=stamp_seconds(msg.header.stamp),
        angle_min=msg.angle_min,
        angle_increment=msg.angle_increment,
        ranges=msg.ranges,
        range_min=msg.range_min,
        range_max=msg.range_max,
    )


@_message("keypad String")
def keypress_from_string(msg) -> KeyPress:
    """``std_msgs/String`` -> :class:`KeyPress` (:func:`export.node_core.parse_key_text`)."""
    return parse_key_text(msg.data)


@_message("keypad Joy")
def keys_from_joy(msg, previous: tuple, button_keys: tuple) -> tuple[list[str], tuple]:
    """``sensor_msgs/Joy`` -> the key names of buttons that went from released to pressed since ``previous``
    (``Joy`` repeats its state, a press is an edge), and the new button state to pass next time."""
    buttons = tuple(int(b) for b in msg.buttons)
    keys = [
        button_keys[i]
        for i, b in enumerate(buttons)
        if b and not (i < len(previous) and previous[i]) and i < len(button_keys) and button_keys[i]
    ]
    return keys, buttons


def fill_twist(msg, twist: Twist):
    """Write a :class:`Twist` into a ``geometry_msgs/Twist`` message; returns ``msg``."""
    msg.linear.x, msg.linear.y, msg.linear.z = float(twist.linear_x), float(twist.linear_y), 0.0
    msg.angular.x, msg.angular.y, msg.angular.z = 0.0, 0.0, float(twist.angular_z)
    return msg


def status_json(status: NodeStatus) -> str:
    """The status as one JSON line (``std_msgs/String`` payload)."""
    return json.dumps(status.as_dict(), default=str, separators=(",", ":"))


def diagnostic_summary(status: NodeStatus) -> tuple[int, str, list[tuple[str, str]]]:
    """``(level, message, key-values)`` of a ``diagnostic_msgs/DiagnosticStatus``: level 0 OK (driving or
    holding without a task), 1 WARN (braking with a goal: blocked), 2 ERROR (safe stop)."""
    if status.safe_stop:
        level = 2
    elif status.braking and status.goal is not None:
        level = 1
    else:
        level = 0
    c = status.command
    message = status.reason or f"{status.task_state}: v {c.linear_x:.2f} m/s, omega {c.angular_z:.2f} rad/s"
    keys = (
        "task_state",
        "task_status",
        "task_reason",
        "target_id",
        "admissible_count",
        "num_candidates",
        "num_workers",
        "num_obstacles",
        "odom_age",
        "people_age",
        "obstacle_age",
        "decisions",
        "safe_stops",
        "clamped",
        "last_input_error",
    )
    values = [("linear_x", f"{c.linear_x:.3f}"), ("angular_z", f"{c.angular_z:.3f}")]
    for key in keys:
        value = getattr(status, key)
        values.append((key, f"{value:.3f}" if isinstance(value, float) else str(value)))
    return level, message, values


# ============================================================================================
# the rclpy node (imported lazily)
# ============================================================================================


def _node_class():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseArray
    from geometry_msgs.msg import Twist as TwistMsg
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Joy, LaserScan
    from std_msgs.msg import String

    levels = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)

    class RoverNavNode(Node):
        """Subscriptions feed :class:`NodeCore`; a timer publishes :meth:`NodeCore.tick` on cmd_vel."""

        def __init__(self, artifact: str | None = None):
            super().__init__("jaxnav_rover")
            values = {}
            for name, (default, _, description) in PARAMETERS.items():
                if default is None:  # an empty list has no ROS type: declare it dynamically typed
                    descriptor = ParameterDescriptor(description=description, dynamic_typing=True)
                    self.declare_parameter(name, None, descriptor)
                else:
                    self.declare_parameter(name, default, ParameterDescriptor(description=description))
                try:
                    values[name] = self.get_parameter(name).value
                except Exception:  # noqa: BLE001 - an uninitialised parameter (rclpy version dependent)
                    values[name] = None
            if artifact:
                values["artifact"] = str(artifact)
            s = self.settings = settings_from_parameters(values)
            self.core = NodeCore.from_artifact(s.artifact, s.site, s.config)
            self._joy_state: tuple = ()
            self._last_status = -math.inf
            self.create_subscription(Odometry, s.odom_topic, self._guard("odometry", self._on_odom), 10)
            for camera, topic in enumerate(s.people_topics):
                self.create_subscription(
                    PoseArray, topic, self._guard("people", self._on_people, camera), qos_profile_sensor_data
                )
            if s.scan_topic:
                self.create_subscription(
                    LaserScan, s.scan_topic, self._guard("scan", self._on_scan), qos_profile_sensor_data
                )
            if s.keypad_type == "joy":
                self.create_subscription(Joy, s.keypad_topic, self._guard("keypad", self._on_joy), 10)
            else:
                self.create_subscription(String, s.keypad_topic, self._guard("keypad", self._on_key), 10)
            self.cmd_pub = self.create_publisher(TwistMsg, s.cmd_vel_topic, 10)
            self.status_pub = self.create_publisher(String, s.status_topic, 10)
            self.diag_pub = self.create_publisher(DiagnosticArray, s.diagnostics_topic, 10)
            self.timer = self.create_timer(1.0 / s.config.publish_rate, self._on_timer)
            self.get_logger().info(
                f"artifact {s.artifact}: {self.core.runtime.config.kinematics} / {self.core.runtime.num_candidates} "
                f"candidates; deciding at {s.config.decision_rate:g} Hz, {s.cmd_vel_topic} at "
                f"{s.config.publish_rate:g} Hz; odometry {s.odom_topic} in {s.world_frame or 'any frame'}, people "
                f"{list(s.people_topics)}, scan {s.scan_topic or 'off'}, keypad {s.keypad_topic} ({s.keypad_type})"
            )

        def _guard(self, what, handler, *args):
            def callback(msg):
                try:
                    handler(msg, *args)
                except Exception as error:  # noqa: BLE001 - no message may stop the node (the timer keeps publishing)
                    self.core.record_rejected(what, error)
                    self.get_logger().warning(f"{what} rejected: {error}", throttle_duration_sec=1.0)

            return callback

        def _on_odom(self, msg):
            self.core.on_odometry(odometry_from_msg(msg, self.settings.world_frame))

        def _on_people(self, msg, camera):
            s = self.settings
            self.core.on_detections(detections_from_pose_array(msg, camera, s.base_frame, s.world_frame))

        def _on_scan(self, msg):
            self.core.on_scan(scan_from_msg(msg))

        def _on_key(self, msg):
            self.core.on_key(keypress_from_string(msg))

        def _on_joy(self, msg):
            keys, self._joy_state = keys_from_joy(msg, self._joy_state, self.settings.joy_buttons)
            for key in keys:
                self.core.on_key(key)

        def now(self) -> float:
            return self.get_clock().now().nanoseconds * 1e-9

        def publish_twist(self, twist: Twist) -> None:
            self.cmd_pub.publish(fill_twist(TwistMsg(), twist))

        def _on_timer(self):
            now = self.now()
            self.publish_twist(self.core.tick(now))
            if now - self._last_status >= 1.0 / self.settings.status_rate or now < self._last_status:
                self._last_status = now
                self._publish_status(self.core.status)

        def _publish_status(self, status: NodeStatus) -> None:
            self.status_pub.publish(String(data=status_json(status)))
            level, message, values = diagnostic_summary(status)
            diag = DiagnosticArray()
            diag.header.stamp = self.get_clock().now().to_msg()
            entry = DiagnosticStatus(
                level=levels[level],
                name=f"{self.get_name()}: planner",
                message=message,
                hardware_id=Path(self.settings.artifact).name,
            )
            entry.values = [KeyValue(key=k, value=v) for k, v in values]
            diag.status = [entry]
            self.diag_pub.publish(diag)

    return RoverNavNode


def build_node(artifact: str | None = None):
    """The rclpy node (``rclpy.init`` must have run)."""
    return _node_class()(artifact)


def main(argv: list[str] | None = None) -> int:
    """``jaxnav-ros2 [ARTIFACT] [--ros-args ...]``: run the node until Ctrl-C."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        import rclpy
        from rclpy.utilities import remove_ros_args
    except ImportError:
        print(ROS_MISSING, file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog="jaxnav-ros2", description="the rover's navigation node (ROS 2)")
    parser.add_argument("artifact", nargs="?", default=None, help="artifact directory (or the 'artifact' parameter)")
    args = parser.parse_args(remove_ros_args(["jaxnav-ros2", *argv])[1:])
    rclpy.init(args=["jaxnav-ros2", *argv])
    node = None
    try:
        node = build_node(args.artifact)
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    except (ArtifactError, NodeConfigError) as error:
        print(f"jaxnav-ros2: error: {error}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            try:
                node.publish_twist(Twist())  # leave the base with a stop, not the last command
            except Exception:  # noqa: BLE001 - the context may already be shut down by Ctrl-C
                pass
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
