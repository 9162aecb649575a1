"""Inputs and states of the onboard runtime: validated dataclasses of numpy arrays, and the planner's states
(numpy only, no JAX).

Every constructor checks shapes, finiteness and ranges and raises :class:`export.errors.InvalidInput`
naming the offending field; ``from_mapping`` builds one from a dict and rejects unknown keys. Units
are SI, positions and velocities in the planner's world frame (the frame of the goal and obstacles).
Coordinates (robot position and goal, worker positions, obstacles) are kept in float64: the runtime
plans in a frame centred on the robot (:meth:`export.decide.Runtime.to_state`), so map-frame coordinates
of millions of metres keep their centimetres; everything else is float32, as the planner computes.

* :class:`RobotInput`: pose, velocity, the unicycle twist, goal, optionally radius / ``v_pref``
  (default: the artifact's) and a timestamp.
* :class:`WorkersInput`: ``n`` tracked workers (positions, velocities, radii), optionally a timestamp.
* :class:`ObstaclesInput`: local clutter as segments ``(S, 4)`` ``(x0, y0, x1, y1)``, oriented boxes
  ``(B, 5)`` ``(cx, cy, half_x, half_y, angle)`` and circles ``(C, 3)`` ``(cx, cy, radius)``, the
  primitives of ``jaxnav.geometry.Clutter``.
* :class:`Robot` / :class:`Workers`: the planner's float32 states, twins of ``jaxnav.types.RobotState`` and
  ``ObservableAgents`` (unpadded).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from export.errors import InvalidInput, short_repr

F32 = np.float32
F64 = np.float64
_F32_MAX = float(np.finfo(np.float32).max)


def as_numeric(label: str, value) -> np.ndarray:
    """``value`` as a float64 array: numbers only (no strings, booleans, ragged nesting, objects), else
    :class:`InvalidInput` naming ``label``."""
    try:
        arr = np.asarray(value)
        if arr.dtype.kind == "O":  # e.g. Python ints beyond int64, mixed containers
            arr = arr.astype(np.float64)
    except Exception as error:  # noqa: BLE001 - any conversion failure is the caller's malformed input
        raise InvalidInput(
            f"{label} must be numeric, got {short_repr(value)} ({type(error).__name__}: {error})"
        ) from None
    if arr.dtype.kind not in "iuf":
        raise InvalidInput(f"{label} must be numeric, got {short_repr(value)} (dtype {arr.dtype})")
    with np.errstate(over="ignore"):
        return arr.astype(np.float64, copy=False)


def as_array(label: str, value, shape: tuple, dtype=F32) -> np.ndarray:
    """``value`` as a new array of ``shape`` (``-1`` = any length) and ``dtype``, finite and within float32's
    range; else :class:`InvalidInput` naming ``label``."""
    arr = as_numeric(label, value)
    if arr.shape != shape and (arr.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape))):
        want = "(" + ", ".join("n" if s == -1 else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise InvalidInput(f"{label} must have shape {want}, got {arr.shape}")
    if not (np.abs(arr) <= _F32_MAX).all():  # NaN / inf (never <=), or beyond float32's range
        what = "contains NaN or inf" if not np.isfinite(arr).all() else "overflows float32"
        raise InvalidInput(f"{label} {what}: {short_repr(arr.tolist())}")
    return arr.astype(dtype)


def _array(owner: str, name: str, value, shape: tuple, dtype=F32) -> np.ndarray:
    return as_array(f"{owner}.{name}", value, shape, dtype)


def _empty(value) -> bool:
    """``value`` is ``None`` or holds no element (malformed values are not empty: :func:`as_array` reports them)."""
    if value is None:
        return True
    try:
        return np.size(value) == 0
    except Exception:  # noqa: BLE001 - ragged or otherwise malformed: validated (and reported) later
        return False


def _scalar(owner: str, name: str, value, positive: bool = False) -> F32:
    if isinstance(value, (bool, np.bool_)):
        raise InvalidInput(f"{owner}.{name} must be a number, got {value!r}")
    if isinstance(value, (int, float)) and abs(value) <= _F32_MAX:  # (an int beyond float range compares exactly)
        arr = F32(value)
    else:
        arr = _array(owner, name, value, ())
    if positive and not arr > 0:
        raise InvalidInput(f"{owner}.{name} must be > 0, got {float(arr)}")
    return F32(arr)


def finite_number(label: str, value, kind: str = "a number") -> float:
    """``value`` as a finite float (no booleans, strings or ints beyond float range), else :class:`InvalidInput`
    saying ``label`` must be ``kind``."""
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise InvalidInput(f"{label} must be {kind}, got {short_repr(value)}")
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInput(f"{label} must be {kind}, got {short_repr(value)}") from None
    if not math.isfinite(out):
        raise InvalidInput(f"{label} must be finite, got {short_repr(value)}")
    return out


def seconds(label: str, value) -> float:
    """A time stamp or clock reading as a finite float (no booleans or strings), else :class:`InvalidInput`."""
    return finite_number(label, value, "a number of seconds")


def _optional_stamp(owner: str, value) -> float | None:
    return None if value is None else seconds(f"{owner}.stamp", value)


def _from_mapping(cls, data: Mapping[str, Any]):
    if not isinstance(data, Mapping):
        raise InvalidInput(f"{cls.__name__} must be built from a mapping, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted((k for k in data if k not in names), key=repr)
    if unknown:
        raise InvalidInput(f"unknown {cls.__name__} key(s) {unknown}; known: {sorted(names)}")
    required = sorted(
        f.name
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    )
    missing = [name for name in required if name not in data]
    if missing:
        raise InvalidInput(f"{cls.__name__} is missing key(s) {missing}")
    return cls(**data)


@dataclass(frozen=True)
class RobotInput:
    """The robot's state. ``speed`` defaults to ``|velocity|``; ``radius`` / ``v_pref`` to the artifact's."""

    position: Any
    goal: Any
    velocity: Any = (0.0, 0.0)
    heading: Any = 0.0
    speed: Any = None
    omega: Any = 0.0
    radius: Any = None
    v_pref: Any = None
    stamp: Any = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("position", _array("robot", "position", self.position, (2,), F64))
        set_("goal", _array("robot", "goal", self.goal, (2,), F64))
        set_("velocity", _array("robot", "velocity", self.velocity, (2,)))
        set_("heading", _scalar("robot", "heading", self.heading))
        speed = float(np.linalg.norm(self.velocity.astype(np.float64))) if self.speed is None else self.speed
        set_("speed", _scalar("robot", "speed", speed))
        set_("omega", _scalar("robot", "omega", self.omega))
        if self.radius is not None:
            set_("radius", _scalar("robot", "radius", self.radius, positive=True))
        if self.v_pref is not None:
            set_("v_pref", _scalar("robot", "v_pref", self.v_pref, positive=True))
        set_("stamp", _optional_stamp("robot", self.stamp))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> RobotInput:
        return _from_mapping(cls, data)


@dataclass(frozen=True)
class WorkersInput:
    """``n`` tracked workers: ``positions (n, 2)``, ``velocities (n, 2)`` (default 0), ``radii (n,)`` (> 0)."""

    positions: Any = ()
    velocities: Any = None
    radii: Any = None
    stamp: Any = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        positions = np.zeros((0, 2)) if _empty(self.positions) else self.positions
        set_("positions", _array("workers", "positions", positions, (-1, 2), F64))
        n = len(self.positions)
        velocities = (
            np.zeros((n, 2)) if self.velocities is None or (n == 0 and _empty(self.velocities)) else self.velocities
        )
        set_("velocities", _array("workers", "velocities", velocities, (n, 2)))
        if self.radii is None:
            raise InvalidInput("workers.radii is required (one radius per worker, metres)")
        radii = np.zeros((0,)) if n == 0 and _empty(self.radii) else self.radii
        radii = _array("workers", "radii", radii, (n,))
        if (radii <= 0).any():
            raise InvalidInput(f"workers.radii must be > 0, got {radii.tolist()}")
        set_("radii", radii)
        set_("stamp", _optional_stamp("workers", self.stamp))

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])

    @classmethod
    def empty(cls) -> WorkersInput:
        return cls(positions=np.zeros((0, 2)), velocities=np.zeros((0, 2)), radii=np.zeros((0,)))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> WorkersInput:
        return _from_mapping(cls, data)


@dataclass(frozen=True)
class ObstaclesInput:
    """Local clutter: ``segments (S, 4)``, ``boxes (B, 5)``, ``circles (C, 3)`` (any may be empty)."""

    segments: Any = None
    boxes: Any = None
    circles: Any = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        for name, width in (("segments", 4), ("boxes", 5), ("circles", 3)):
            value = getattr(self, name)
            if _empty(value):
                value = np.zeros((0, width))
            else:
                value = as_numeric(f"obstacles.{name}", value)
                if name == "segments" and value.ndim == 3 and value.shape[1:] == (2, 2):
                    value = value.reshape(-1, 4)
            set_(name, _array("obstacles", name, value, (-1, width), F64))
        seg = self.segments
        if len(seg):
            degenerate = (seg[:, 0] == seg[:, 2]) & (seg[:, 1] == seg[:, 3])
            if degenerate.any():
                raise InvalidInput(f"obstacles.segments {np.flatnonzero(degenerate).tolist()} have zero length")
        if len(self.boxes) and (self.boxes[:, 2:4].astype(F32) <= 0).any():
            raise InvalidInput(f"obstacles.boxes half-extents must be > 0, got {self.boxes[:, 2:4].tolist()}")
        if len(self.circles) and (self.circles[:, 2].astype(F32) <= 0).any():
            raise InvalidInput(f"obstacles.circles radii must be > 0, got {self.circles[:, 2].tolist()}")

    @property
    def count(self) -> int:
        return len(self.segments) + len(self.boxes) + len(self.circles)

    @classmethod
    def empty(cls) -> ObstaclesInput:
        return cls()

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> ObstaclesInput:
        return _from_mapping(cls, data)


def as_input(cls, value, what: str):
    """Accept an instance of ``cls``, a mapping (``from_mapping``) or ``None`` (empty, not for the robot)."""
    if isinstance(value, cls):
        return value
    if value is None and cls is not RobotInput:
        return cls.empty()
    if isinstance(value, Mapping):
        return cls.from_mapping(value)
    raise InvalidInput(f"{what} must be a {cls.__name__} or a mapping, got {type(value).__name__}")


class Robot(NamedTuple):
    """``jaxnav.types.RobotState`` as numpy float32 (fields may carry a leading candidate axis)."""

    position: np.ndarray
    velocity: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    omega: np.ndarray
    goal: np.ndarray
    radius: np.ndarray
    v_pref: np.ndarray

    def take(self, rows) -> Robot:
        """The candidates ``rows`` of robot states with a leading candidate axis (fields without one, such as
        a shared goal ``(2,)`` or the scalars, are kept as they are)."""
        pick = lambda a, ndim: a[rows] if np.ndim(a) == ndim else a  # noqa: E731 - candidate axis present
        return Robot(
            position=pick(self.position, 2),
            velocity=pick(self.velocity, 2),
            heading=pick(self.heading, 1),
            speed=pick(self.speed, 1),
            omega=pick(self.omega, 1),
            goal=pick(self.goal, 2),
            radius=self.radius,
            v_pref=self.v_pref,
        )


class Workers(NamedTuple):
    """``jaxnav.types.ObservableAgents`` without padding: ``position (n, 2)``, ``velocity (n, 2)``, ``radius (n,)``."""

    position: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray
