"""Numpy twin of ``jaxnav/features.py``: CrowdNav's rotated 13-feature joint state of every candidate's next
state and LM-SARL's occupancy map, for ``n`` real workers (no padding). Numpy only (the onboard runtime).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from export.types import Robot, Workers

F32 = np.float32
FEATURE_VERSION = 1  # CrowdNav's rotated 13-feature joint state (+ LM-SARL occupancy map), the manifest's "features"


class Offsets(NamedTuple):
    """Workers relative to each next robot state, ``(K, n)``: ``p_worker - p_robot`` and its norm (the lookahead's
    centre distances and the joint state's ``da``, computed once for both)."""

    x: np.ndarray
    y: np.ndarray
    distance: np.ndarray

    @classmethod
    def of(cls, robot: Robot, humans: Workers) -> Offsets:
        x = humans.position[:, 0] - robot.position[:, 0, None]
        y = humans.position[:, 1] - robot.position[:, 1, None]
        return cls(x, y, np.sqrt(x * x + y * y))

    def take(self, rows) -> Offsets:
        return Offsets(self.x[rows], self.y[rows], self.distance[rows])


def joint_state(robot: Robot, humans: Workers, kinematics: str, offsets: Offsets | None = None):
    """``features.joint_state`` for ``K`` robot states and ``n`` humans: ``(K, n, 13)``; also the self state ``(K, 6)``.

    ``offsets``: :class:`Offsets` of these states, if already computed (the lookahead's)."""
    px, py = robot.position[..., 0], robot.position[..., 1]
    vx, vy = robot.velocity[..., 0], robot.velocity[..., 1]
    gx, gy = robot.goal[..., 0], robot.goal[..., 1]
    radius, v_pref, heading = robot.radius, robot.v_pref, robot.heading

    dx, dy = gx - px, gy - py
    rot = np.arctan2(dy, dx)
    cos, sin = np.cos(rot), np.sin(rot)
    dg = np.sqrt(dx * dx + dy * dy)
    rvx = vx * cos + vy * sin
    rvy = vy * cos - vx * sin
    theta = heading - rot if kinematics == "unicycle" else np.zeros_like(rot)
    self_state = np.empty(np.shape(dg) + (6,), F32)
    for i, col in enumerate((dg, v_pref, theta, radius, rvx, rvy)):
        self_state[..., i] = col

    k, n = self_state.shape[0], humans.position.shape[0]
    offsets = Offsets.of(robot, humans) if offsets is None else offsets
    rel_x, rel_y = offsets.x, offsets.y
    vx1_w, vy1_w = humans.velocity[:, 0], humans.velocity[:, 1]
    c, s = cos[..., None], sin[..., None]
    out = np.empty((k, n, 13), F32)
    out[..., :6] = self_state[:, None, :]
    # each feature written straight into its column: px1, py1 (the offset rotated), vx1, vy1, radius1, da, radius_sum
    for column, (a, b, rotated_y) in enumerate(
        ((rel_x, rel_y, False), (rel_y, rel_x, True), (vx1_w, vy1_w, False), (vy1_w, vx1_w, True)), start=6
    ):
        target = out[..., column]
        np.multiply(a, c, out=target)
        if rotated_y:  # a cos - b sin
            target -= b * s
        else:  # a cos + b sin
            target += b * s
    out[..., 10] = humans.radius
    out[..., 11] = offsets.distance
    np.add(radius[..., None], humans.radius, out=out[..., 12])
    return out, self_state


def occupancy_map(humans: Workers, cell_num: int, cell_size: float, channels: int):
    """``features.occupancy_map`` of ``n`` (all valid) humans: ``(n, cell_num**2 * channels)``."""
    pos, vel = humans.position, humans.velocity
    n = pos.shape[0]
    angle_i = np.arctan2(vel[:, 1], vel[:, 0])[:, None]
    rel = pos[None, :, :] - pos[:, None, :]  # (i, j, 2): p_j - p_i
    orientation = np.arctan2(rel[..., 1], rel[..., 0])
    distance = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)
    rotation = orientation - angle_i
    x, y = np.cos(rotation) * distance, np.sin(rotation) * distance
    cell_size, half = F32(cell_size), F32(cell_num / 2)
    ix = np.floor(x / cell_size + half)
    iy = np.floor(y / cell_size + half)
    in_grid = (ix >= 0) & (ix < cell_num) & (iy >= 0) & (iy < cell_num)
    counted = in_grid & ~np.eye(n, dtype=bool)
    cell = np.where(counted, cell_num * iy + ix, -1).astype(np.int32)
    onehot = (cell[..., None] == np.arange(cell_num * cell_num)).astype(F32)  # (i, j, C)
    count = np.sum(onehot, axis=-2)
    occupied = (count > 0).astype(F32)
    if channels == 1:
        return occupied
    angle_j = np.arctan2(vel[:, 1], vel[:, 0])[None, :]
    speed_j = np.sqrt(vel[:, 0] ** 2 + vel[:, 1] ** 2)[None, :]
    vrot = angle_j - angle_i
    vx, vy = np.cos(vrot) * speed_j, np.sin(vrot) * speed_j
    safe = np.maximum(count, F32(1.0))
    mean_vx = np.einsum("ijk,ij->ik", onehot, vx) / safe
    mean_vy = np.einsum("ijk,ij->ik", onehot, vy) / safe
    chans = [mean_vx, mean_vy] if channels == 2 else [occupied, mean_vx, mean_vy]
    out = np.stack(chans, axis=-1)
    return out.reshape(n, cell_num * cell_num * channels).astype(F32)
