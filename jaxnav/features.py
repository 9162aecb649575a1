"""Value-network input features: CrowdNav's agent-centric joint state and LM-SARL's occupancy maps.

Both functions follow CrowdNav at ``20d6780`` (``crowd_nav/policy/cadrl.py: rotate`` and
``crowd_nav/policy/multi_human_rl.py: build_occupancy_maps``) formula for formula, so float32
results agree with CrowdNav's to rounding. They are pure, jit- and vmap-friendly, and accept
padded human sets: rows of padded humans (``mask == False``) are still computed (the self-state
features 0..5 are valid in every row) but carry no meaning otherwise; the value networks ignore
them, and padded humans never appear in another human's occupancy map.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxnav.types import Array, ObservableAgents, RobotState

SELF_STATE_DIM = 6
HUMAN_STATE_DIM = 7
JOINT_STATE_DIM = SELF_STATE_DIM + HUMAN_STATE_DIM  # 13

JOINT_STATE_FEATURES = (
    "dg", "v_pref", "theta", "radius", "vx", "vy",
    "px1", "py1", "vx1", "vy1", "radius1", "da", "radius_sum",
)  # fmt: skip
DA_INDEX = JOINT_STATE_FEATURES.index("da")  # 11, centre-to-centre robot-human distance

KINEMATICS_WITH_THETA = ("unicycle", "rotate_then_move")
KINEMATICS = ("holonomic",) + KINEMATICS_WITH_THETA


def joint_state(robot: RobotState, humans: ObservableAgents, kinematics: str = "holonomic") -> Array:
    """CrowdNav's ``rotate(self_state ⊕ human_state)`` for every human: ``(..., N, 13)`` float32.

    The frame is robot-centred with its x axis pointing at the goal (``rot = atan2(gy - py,
    gx - px)``). Features (CrowdNav order):

    ``0 dg`` distance to goal, ``1 v_pref``, ``2 theta`` (0 for holonomic, ``heading - rot`` not
    wrapped otherwise), ``3 radius``, ``4-5 vx, vy`` robot world velocity rotated, ``6-7 px1, py1``
    human position relative to the robot, rotated, ``8-9 vx1, vy1`` human velocity rotated,
    ``10 radius1``, ``11 da`` centre-to-centre distance, ``12 radius_sum``.

    Robot fields may carry leading batch dimensions (e.g. 81 candidate next states) that
    broadcast against the humans' leading dimensions, or the function can be vmapped.
    ``kinematics``: ``"holonomic"`` (theta feature 0, as in CrowdNav), ``"unicycle"`` or
    ``"rotate_then_move"`` (theta = heading - rot). Static.
    """
    return jnp.stack(joint_state_columns(robot, humans, kinematics), axis=-1)


def robot_frame(robot: RobotState, kinematics: str = "holonomic"):
    """The goal-aligned frame's ``(px, py, cos, sin)`` and the six self-state features ``[dg, v_pref, theta,
    radius, vx, vy]``, each with the robot fields' own shape (not broadcast against one another)."""
    if kinematics not in KINEMATICS:
        raise ValueError(f"unknown kinematics {kinematics!r}; choose one of {KINEMATICS}")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    px, py = f32(robot.position)[..., 0], f32(robot.position)[..., 1]
    vx, vy = f32(robot.velocity)[..., 0], f32(robot.velocity)[..., 1]
    gx, gy = f32(robot.goal)[..., 0], f32(robot.goal)[..., 1]
    radius, v_pref, heading = f32(robot.radius), f32(robot.v_pref), f32(robot.heading)

    dx, dy = gx - px, gy - py
    rot = jnp.arctan2(dy, dx)
    cos, sin = jnp.cos(rot), jnp.sin(rot)
    dg = jnp.sqrt(dx * dx + dy * dy)
    rvx = vx * cos + vy * sin
    rvy = vy * cos - vx * sin
    theta = heading - rot if kinematics in KINEMATICS_WITH_THETA else jnp.zeros_like(rot)
    return (px, py, cos, sin), [dg, v_pref, theta, radius, rvx, rvy]


def joint_state_columns(robot: RobotState, humans: ObservableAgents, kinematics: str = "holonomic") -> list[Array]:
    """:func:`joint_state`'s 13 features as separate ``(..., N)`` float32 arrays, for callers that lay them out
    themselves: :func:`frame_columns` in the frame of :func:`robot_frame`, the humans' axis last."""
    return frame_columns(expand_frame(robot_frame(robot, kinematics), lambda a: a[..., None]), humans)


def expand_frame(frame, expand):
    """:func:`robot_frame`'s output with ``expand`` applied to every array, to broadcast against the humans'
    fields in :func:`frame_columns` (``lambda a: a[..., None]`` for humans ``(..., N)``, ``lambda a: a[None]``
    for humans whose fields carry their axis first, ``(N, ...)``)."""
    (px, py, cos, sin), own = frame
    return tuple(expand(a) for a in (px, py, cos, sin)), [expand(a) for a in own]


def frame_columns(frame, humans: ObservableAgents) -> list[Array]:
    """:func:`joint_state`'s 13 features, each one array of the broadcast shape of the humans' fields and ``frame``:
    :func:`robot_frame`'s output, its arrays already shaped to broadcast against the humans' per-human fields
    (:func:`expand_frame`).

    (The operations and their order are the pre-split ``joint_state``'s: XLA's fusion on the CPU, and with it the
    rounding the numpy runtime's parity tests allow for, depends on them.)"""
    (px, py, cos, sin), (dg, v_pref, theta, radius, rvx, rvy) = frame
    hpos, hvel = jnp.asarray(humans.position, jnp.float32), jnp.asarray(humans.velocity, jnp.float32)
    px1_w, py1_w = hpos[..., 0], hpos[..., 1]
    vx1_w, vy1_w = hvel[..., 0], hvel[..., 1]
    radius1 = jnp.asarray(humans.radius, jnp.float32)

    rel_x, rel_y = px1_w - px, py1_w - py
    px1 = rel_x * cos + rel_y * sin
    py1 = rel_y * cos - rel_x * sin
    vx1 = vx1_w * cos + vy1_w * sin
    vy1 = vy1_w * cos - vx1_w * sin
    da = jnp.sqrt(rel_x * rel_x + rel_y * rel_y)
    radius_sum = radius + radius1

    shape = jnp.broadcast_shapes(px1.shape, dg.shape)
    b = lambda a: jnp.broadcast_to(a, shape)  # noqa: E731
    columns = [dg, v_pref, theta, radius, rvx, rvy, px1, py1, vx1, vy1, radius1, da, radius_sum]
    return [b(col) for col in columns]


def occupancy_map_dim(cell_num: int = 4, channels: int = 3) -> int:
    return cell_num * cell_num * channels


def occupancy_map(humans: ObservableAgents, cell_num: int = 4, cell_size: float = 1.0, channels: int = 3) -> Array:
    """LM-SARL (CrowdNav "OM-SARL") local maps: ``(..., N, cell_num**2 * channels)`` float32.

    Exactly CrowdNav's ``MultiHumanRL.build_occupancy_maps`` (HEAD), per human ``i`` over the
    other *valid* humans ``j != i`` (the invisible robot is not included, as in CrowdNav):

    * frame: centred on ``i``, x axis along ``i``'s velocity (``atan2(vy, vx)``; a standing human
      gets angle ``atan2(0, 0) = 0``, the world frame); positions are rotated as CrowdNav does,
      ``(cos, sin)(atan2(dy, dx) - angle_i) * |d|``;
    * cell: ``ix = floor(x / cell_size + cell_num / 2)``, likewise ``iy``, both in
      ``[0, cell_num)`` or dropped; flat cell ``k = cell_num * iy + ix`` (so the grid spans
      ``[-cell_num/2, cell_num/2) * cell_size`` on each axis);
    * velocity: ``j``'s own (world) velocity rotated into ``i``'s frame, i.e. ``(cos, sin)(atan2(vyj,
      vxj) - angle_i) * |vj|``. Despite the paper's wording this is *not* ``vj - vi``;
    * layout: channel-minor, entry ``channels * k + ch``. ``channels=3``: ``[occupied, mean vx,
      mean vy]``, where "occupied" is the mean of a list of ones, i.e. an indicator (1 if at least
      one human is in the cell), not a count; ``channels=2``: ``[mean vx, mean vy]``;
      ``channels=1``: the indicator only. Empty cells are all zeros.

    Differences from CrowdNav: with fewer than two valid humans CrowdNav raises (``np.concatenate``
    of an empty list); here the maps are all zeros. Rows of padded humans are all zeros.
    """
    if channels not in (1, 2, 3):
        raise ValueError(f"occupancy map channels must be 1, 2 or 3 (CrowdNav), got {channels}")
    if int(cell_num) < 1:
        raise ValueError(f"cell_num must be >= 1, got {cell_num}")
    mask = jnp.asarray(humans.mask, bool)
    pos = jnp.where(mask[..., None], jnp.asarray(humans.position, jnp.float32), 0.0)
    vel = jnp.where(mask[..., None], jnp.asarray(humans.velocity, jnp.float32), 0.0)
    n = pos.shape[-2]

    angle_i = jnp.arctan2(vel[..., 1], vel[..., 0])[..., :, None]  # (..., N, 1)
    rel = pos[..., None, :, :] - pos[..., :, None, :]  # (..., i, j, 2): p_j - p_i
    orientation = jnp.arctan2(rel[..., 1], rel[..., 0])
    distance = jnp.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)
    rotation = orientation - angle_i
    x, y = jnp.cos(rotation) * distance, jnp.sin(rotation) * distance

    ix = jnp.floor(x / cell_size + cell_num / 2)
    iy = jnp.floor(y / cell_size + cell_num / 2)
    in_grid = (ix >= 0) & (ix < cell_num) & (iy >= 0) & (iy < cell_num)
    others = ~jnp.eye(n, dtype=bool)
    counted = in_grid & others & mask[..., :, None] & mask[..., None, :]
    cell = jnp.where(counted, cell_num * iy + ix, -1).astype(jnp.int32)
    onehot = (cell[..., None] == jnp.arange(cell_num * cell_num)).astype(jnp.float32)  # (..., i, j, K)
    count = jnp.sum(onehot, axis=-2)  # (..., i, K)
    occupied = (count > 0).astype(jnp.float32)
    if channels == 1:
        return occupied

    angle_j = jnp.arctan2(vel[..., 1], vel[..., 0])[..., None, :]  # (..., 1, N)
    speed_j = jnp.sqrt(vel[..., 0] ** 2 + vel[..., 1] ** 2)[..., None, :]
    vrot = angle_j - angle_i
    vx, vy = jnp.cos(vrot) * speed_j, jnp.sin(vrot) * speed_j  # (..., i, j)
    safe = jnp.maximum(count, 1.0)
    mean_vx = jnp.einsum("...jk,...j->...k", onehot, vx) / safe
    mean_vy = jnp.einsum("...jk,...j->...k", onehot, vy) / safe
    chans = [mean_vx, mean_vy] if channels == 2 else [occupied, mean_vx, mean_vy]
    out = jnp.stack(chans, axis=-1)  # (..., i, K, channels)
    return out.reshape(out.shape[:-2] + (cell_num * cell_num * channels,))
