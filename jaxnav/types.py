"""Core state pytrees: the robot's full state and padded sets of agents with validity masks.

Field names follow CrowdNav's ``FullState`` / ``ObservableState`` but are grouped as vectors
(``position`` instead of ``px, py``). Variable agent counts are represented by a fixed padded size
plus a boolean ``mask``; every consumer must respect the mask.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jnp.ndarray


@struct.dataclass
class RobotState:
    """The robot's full state (CrowdNav ``FullState`` plus unicycle internals).

    ``velocity`` is the world-frame velocity applied during the last step. ``speed`` and ``omega``
    are the signed linear and angular velocity of a unicycle / differential-drive robot (for a
    holonomic robot ``speed = |velocity|`` and ``omega = 0``).
    """

    position: Array  # (2,)
    velocity: Array  # (2,)
    heading: Array  # ()
    speed: Array  # ()
    omega: Array  # ()
    goal: Array  # (2,)
    radius: Array  # ()
    v_pref: Array  # ()


@struct.dataclass
class ObservableAgents:
    """What can be observed of a padded set of agents (CrowdNav ``ObservableState`` + mask)."""

    position: Array  # (N, 2)
    velocity: Array  # (N, 2)
    radius: Array  # (N,)
    mask: Array  # (N,) bool: slot holds a real agent


@struct.dataclass
class AgentSet:
    """Full state of a padded set of agents (humans, workers): observable part plus intent."""

    position: Array  # (N, 2)
    velocity: Array  # (N, 2)
    radius: Array  # (N,)
    goal: Array  # (N, 2)
    v_pref: Array  # (N,)
    mask: Array  # (N,) bool

    @property
    def size(self) -> int:
        """Padded size N (static)."""
        return self.position.shape[-2]

    def observable(self) -> ObservableAgents:
        return ObservableAgents(self.position, self.velocity, self.radius, self.mask)


def make_robot(
    position,
    goal,
    *,
    heading=0.0,
    velocity=(0.0, 0.0),
    radius=0.3,
    v_pref=1.0,
    speed=None,
    omega=0.0,
) -> RobotState:
    """Build a :class:`RobotState` from Python / numpy values, validating them outside jit."""
    position = np.asarray(position, np.float32)
    goal = np.asarray(goal, np.float32)
    velocity = np.asarray(velocity, np.float32)
    _check_finite("robot position", position, (2,))
    _check_finite("robot goal", goal, (2,))
    _check_finite("robot velocity", velocity, (2,))
    for name, value in (("heading", heading), ("omega", omega)):
        if not np.isfinite(value):
            raise ValueError(f"robot {name} must be finite, got {value}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"robot radius must be a positive finite number, got {radius}")
    if not (np.isfinite(v_pref) and v_pref > 0):
        raise ValueError(f"robot v_pref must be a positive finite number, got {v_pref}")
    if speed is None:
        speed = float(np.linalg.norm(velocity))
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return RobotState(
        position=f32(position),
        velocity=f32(velocity),
        heading=f32(heading),
        speed=f32(speed),
        omega=f32(omega),
        goal=f32(goal),
        radius=f32(radius),
        v_pref=f32(v_pref),
    )


def make_agent_set(position, velocity=None, radius=0.3, goal=None, v_pref=1.0, *, size=None) -> AgentSet:
    """Build a padded :class:`AgentSet` from ``n`` real agents, padded to ``size`` slots.

    Raises ``ValueError`` (outside jit) for non-finite values, non-positive radii or more agents
    than padded slots.
    """
    position = np.asarray(position, np.float32).reshape(-1, 2)
    n = position.shape[0]
    size = n if size is None else int(size)
    if n > size:
        raise ValueError(f"{n} agents given but the padded size is {size}")
    velocity = np.zeros((n, 2), np.float32) if velocity is None else np.asarray(velocity, np.float32).reshape(n, 2)
    goal = position.copy() if goal is None else np.asarray(goal, np.float32).reshape(n, 2)
    radius = np.broadcast_to(np.asarray(radius, np.float32), (n,)).copy()
    v_pref = np.broadcast_to(np.asarray(v_pref, np.float32), (n,)).copy()
    for name, value in (("position", position), ("velocity", velocity), ("goal", goal)):
        _check_finite(f"agent {name}", value, (n, 2))
    if not np.all(np.isfinite(radius)) or np.any(radius <= 0):
        raise ValueError(f"agent radii must be positive and finite, got {radius}")
    if not np.all(np.isfinite(v_pref)) or np.any(v_pref < 0):
        raise ValueError(f"agent v_pref must be non-negative and finite, got {v_pref}")

    def pad(a, fill=0.0):
        out = np.full((size,) + a.shape[1:], fill, a.dtype)
        out[:n] = a
        return jnp.asarray(out)

    mask = np.zeros(size, bool)
    mask[:n] = True
    return AgentSet(
        position=pad(position),
        velocity=pad(velocity),
        radius=pad(radius, 1.0),
        goal=pad(goal),
        v_pref=pad(v_pref),
        mask=jnp.asarray(mask),
    )


def _check_finite(name: str, value: np.ndarray, shape: tuple) -> None:
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains NaN or inf: {value}")
