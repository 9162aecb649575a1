"""Numpy twin of ``jaxnav/geometry.py``: signed distances of points to unpadded clutter (segments, oriented
boxes, circles), so no masks. Float32, on split coordinates; numpy only (the onboard runtime).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from export.kinematics import clip
from export.types import ObstaclesInput

F32 = np.float32
FAR_DISTANCE = F32(1.0e6)  # jaxnav.geometry.FAR_DISTANCE


def _point_segment_distance(px, py, ax, ay, bx, by, out=None):
    """``geometry.point_segment_distance`` on split coordinates (points ``(M,)`` against segments ``(S, 1)``)."""
    abx, aby = bx - ax, by - ay
    length_sq = abx * abx + aby * aby
    dx, dy = px - ax, py - ay
    t = (dx * abx + dy * aby) / np.where(length_sq > 0, length_sq, F32(1.0))
    t = clip(t, F32(0.0), F32(1.0))
    ex, ey = px - (ax + t * abx), py - (ay + t * aby)
    ex *= ex
    ey *= ey
    ex += ey
    return np.sqrt(ex, out=out)


def _point_box_signed_distance(px, py, cx, cy, hx, hy, cos, sin, out=None):
    """``geometry.point_box_signed_distance`` on split coordinates, ``cos, sin`` of ``-angle`` precomputed."""
    x, y = px - cx, py - cy
    qx = np.abs(cos * x - sin * y) - hx
    qy = np.abs(sin * x + cos * y) - hy
    zero = F32(0.0)
    ox, oy = np.maximum(qx, zero), np.maximum(qy, zero)
    ox *= ox
    oy *= oy
    ox += oy
    inside = np.minimum(np.maximum(qx, qy), zero)
    return np.add(np.sqrt(ox, out=ox), inside, out=out)


class Clutter(NamedTuple):
    """Float32 copies of :class:`ObstaclesInput`, with the box rotations precomputed; per-primitive
    arrays carry a trailing unit axis (``(S, 1)``) so they broadcast against points ``(M,)``."""

    seg_a: np.ndarray  # (S, 1, 2)
    seg_b: np.ndarray
    box_center: np.ndarray  # (B, 1, 2)
    box_half: np.ndarray
    box_cos: np.ndarray  # (B, 1) cos(-angle)
    box_sin: np.ndarray  # (B, 1) sin(-angle)
    circle_center: np.ndarray  # (C, 1, 2)
    circle_radius: np.ndarray  # (C, 1)

    @classmethod
    def from_input(cls, obstacles: ObstaclesInput) -> Clutter:
        s, b, c = obstacles.segments[:, None], obstacles.boxes[:, None], obstacles.circles[:, None]
        return cls(
            s[..., 0:2],
            s[..., 2:4],
            b[..., 0:2],
            b[..., 2:4],
            np.cos(-b[..., 4]),
            np.sin(-b[..., 4]),
            c[..., 0:2],
            c[..., 2],
        )

    def primitive_distances(self, px, py):
        """Signed distances of the points ``px, py (M,)`` to every primitive, ``(S + B + C, M)``: segments,
        then boxes, then circles (each kind's last operation writes its rows)."""
        out = np.empty((len(self), px.shape[0]), F32)
        s, b = len(self.seg_a), len(self.box_center)
        if s:
            start, end = self.seg_a, self.seg_b
            _point_segment_distance(px, py, start[..., 0], start[..., 1], end[..., 0], end[..., 1], out=out[:s])
        if b:
            c, h = self.box_center, self.box_half
            _point_box_signed_distance(
                px, py, c[..., 0], c[..., 1], h[..., 0], h[..., 1], self.box_cos, self.box_sin, out=out[s : s + b]
            )
        if len(self.circle_center):
            dx, dy = px - self.circle_center[..., 0], py - self.circle_center[..., 1]
            dx *= dx
            dy *= dy
            dx += dy
            np.subtract(np.sqrt(dx, out=dx), self.circle_radius, out=out[s + b :])
        return out

    def near(self, point, distance) -> tuple[Clutter, np.float32]:
        """``(the primitives whose signed distance from point (2,) is at most distance, signed_distance at
        point)``, from one pass over the primitives.

        Exact for the planner's checks when ``distance`` bounds how far the checked points lie from
        ``point`` plus the largest clearance a check compares against: by the triangle inequality a
        farther primitive is farther than that from every checked point, so it changes no comparison.
        """
        at_point = self.primitive_distances(point[0:1], point[1:2])[:, 0]
        nearest = float(at_point.min()) if len(at_point) else FAR_DISTANCE
        keep = at_point <= distance
        if keep.all():
            return self, F32(nearest)
        s, b = len(self.seg_a), len(self.box_center)
        keep_s, keep_b, keep_c = keep[:s], keep[s : s + b], keep[s + b :]
        return Clutter(
            self.seg_a[keep_s],
            self.seg_b[keep_s],
            self.box_center[keep_b],
            self.box_half[keep_b],
            self.box_cos[keep_b],
            self.box_sin[keep_b],
            self.circle_center[keep_c],
            self.circle_radius[keep_c],
        ), F32(nearest)

    def distance(self, px, py):
        """``geometry.signed_distance`` of the points ``px, py (M,)`` (float32): the nearest primitive's signed
        distance, ``FAR_DISTANCE`` when there is none."""
        if not len(self):
            return np.full(px.shape, FAR_DISTANCE, F32)
        return np.minimum(np.minimum.reduce(self.primitive_distances(px, py), axis=0), FAR_DISTANCE)

    def __len__(self) -> int:  # noqa: D105 - number of primitives
        return len(self.seg_a) + len(self.box_center) + len(self.circle_center)
