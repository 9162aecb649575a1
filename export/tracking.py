"""Worker tracking for the onboard runtime: two side cameras' detections -> fused -> Kalman tracks.

numpy, and ``scipy.optimize.linear_sum_assignment`` for the assignments. No JAX.

**Pipeline, one call of** :meth:`WorkerTracker.update` **per planner cycle.**

1. *Validation.* Every :class:`CameraFrame` is checked when it is built (shapes, finite values,
   confidences in [0, 1], radii > 0; :class:`InvalidDetectionError`). The tracker then checks the
   camera id (:class:`UnknownCameraError`: not in ``camera_ids``, or the same camera twice in one
   call) and the clock (:class:`TimestampError`: ``now`` going backwards, a camera's stamp going
   backwards, a frame stamped more than ``future_tolerance`` after ``now``). *Stale* input is not an
   error but is handled explicitly: a frame older than ``max_frame_age`` (relative to ``now``) or
   repeating its camera's previous stamp is dropped and reported in
   :attr:`TrackedWorkers.dropped_frames`; a cycle with no fresh frame only coasts the tracks
   (:attr:`TrackedWorkers.stale` is True, no hit or miss is counted, time-based death still applies).
2. *Frames.* Detections are ``(x, y)`` in the robot frame at the frame's stamp; each frame carries the
   robot pose ``(x, y, heading)`` in the world / odometry frame at that stamp, so ego-motion between
   the two cameras' stamps is accounted for. Detections below ``min_confidence`` are discarded.
   Measurement noise is isotropic, ``std = measurement_std + measurement_std_per_m * range`` (stereo
   depth error grows with range).
3. *Fusion across cameras.* Cameras are taken in ``camera_ids`` order; the first camera's detections
   seed clusters, each further camera is matched to the clusters by Hungarian assignment on the
   Euclidean distance, gated at ``fusion_gate`` (0.5 m); unmatched detections start new clusters.
   So a cluster holds at most one detection per camera (no DBSCAN chaining: two workers 0.32 m apart
   seen by both cameras stay two). A cluster is fused by the **confidence-weighted mean** (variance
   ``sum(w_i^2 sigma_i^2)`` for normalised weights; fused confidence ``1 - prod(1 - c_i)``; radius the
   weighted mean of the radius estimates present). The fused measurement is stamped with the newest
   fresh frame stamp of the cycle (the cameras' stamps differ by a few ms; the error is speed x skew).
4. *Kalman filter.* State ``(x, y, vx, vy)`` in the world frame, constant velocity, continuous white
   acceleration noise of spectral density ``process_noise`` = q [m^2/s^3] per axis:
   ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``. A new track starts at the measurement with velocity 0
   and velocity std ``init_velocity_std``. Updates use the Joseph form. The default q = 0.25 is a
   trade-off measured in ``tests/test_tracking.py``: a 1 m/s walker seen by both cameras with 5 cm
   noise has its velocity within 0.1 m/s after 2 s at 10 Hz in >= 90 % of seeded runs (mean error
   about 0.06 m/s), and a worker who stops is seen below 0.2 m/s within 1 s (q = 0.1 halves the
   velocity noise but lags a stop by about 0.9 s; q = 1.0 the reverse).
5. *Association.* Cost = squared Mahalanobis distance of the innovation, ``nu^T S^-1 nu`` with
   ``S = H P H^T + R``; a pair is admissible when ``d^2 <= gate_chi2`` (9.21 = chi^2_0.99(2)) **and**
   the Euclidean distance is ``<= max_association_distance`` (1.5 m; caps young tracks whose large
   covariance would otherwise accept anything). Confirmed tracks are matched first (Hungarian, gated
   pairs at a large constant and dropped after solving), then tentative tracks take the remaining
   clusters, so a false-positive tentative track cannot steal a worker's detection.
6. *Birth and death, with hysteresis.* An unmatched cluster with confidence ``>= birth_confidence``
   (0.5; higher than the ``min_confidence`` 0.25 needed to *update* a track) starts a *tentative*
   track. It is *confirmed* once it has ``confirm_hits`` hits (M = 3, the birth counts) within its
   first ``confirm_window`` processed cycles (N = 5), and deleted as soon as that is no longer
   possible (more than N - M misses). A confirmed track coasts (prediction only, covariance growing)
   while unseen and is deleted after ``max_misses`` consecutive missed cycles (K = 15, 1.5 s at 10 Hz)
   or ``max_coast_time`` (1.5 s) without an update, whichever comes first. Ids count up from 1 and
   are never reused. At most ``max_tracks`` tracks live at once (further births are refused).
7. *Output* (:class:`TrackedWorkers`): confirmed tracks only (coasting ones included, flagged, since
   occluded workers still matter), extrapolated to ``now``, as padded numpy arrays of
   ``max_workers`` rows with a mask, ordered nearest-first to the newest robot pose (ties: higher
   confidence first); beyond ``max_workers`` the farthest are left out (``num_dropped``). A track's
   velocity is reported once it is ``min_velocity_age`` (0.5 s) old; before that it is 0 and
   ``velocity_valid`` is False.

A miss is counted for every processed cycle (at least one fresh frame) in which a track gets no
detection; the tracker does not know the cameras' fields of view, so a track outside both wedges
dies after K cycles like an occluded one. All positions and velocities are in the world frame;
:meth:`TrackedWorkers.in_robot_frame` converts them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = [
    "TrackingError",
    "TrackingConfigError",
    "InvalidDetectionError",
    "TimestampError",
    "UnknownCameraError",
    "CameraFrame",
    "TrackerConfig",
    "TrackedWorkers",
    "WorkerTracker",
    "Cluster",
    "fuse_detections",
    "linear_assignment",
    "gated_assignment",
]


# ---------------------------------------------------------------------------------------------
# Errors


class TrackingError(ValueError):
    """Base class of every error raised by the tracker."""


class TrackingConfigError(TrackingError):
    """A :class:`TrackerConfig` value is out of range."""


class InvalidDetectionError(TrackingError):
    """A frame's detections are malformed: wrong shape, NaN / inf, confidence outside [0, 1],
    radius <= 0, non-finite robot pose, or more detections than ``max_detections_per_camera``."""


class TimestampError(TrackingError):
    """A time stamp is non-finite, goes backwards, or lies in the future."""


class UnknownCameraError(TrackingError):
    """A frame names a camera not in ``camera_ids``, or the same camera appears twice in a call."""


# ---------------------------------------------------------------------------------------------
# Assignment


def linear_assignment(cost) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost assignment of a rectangular cost matrix (``scipy.optimize.linear_sum_assignment``): every
    row (or column, whichever is fewer) assigned exactly once. ``(rows, cols)`` sorted by row, int64."""
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"cost matrix must be 2-D, got shape {c.shape}")
    if c.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    r, k = linear_sum_assignment(c)
    return np.asarray(r, np.int64), np.asarray(k, np.int64)


def gated_assignment(cost, admissible):
    """Assignment restricted to ``admissible`` pairs.

    Inadmissible entries get a constant larger than any sum of admissible costs, so the solver
    maximises the number of admissible matches first and then minimises their cost; pairs that land
    on the constant are dropped. Returns ``(matches (k, 2), unmatched_rows, unmatched_cols)``.
    """
    c = np.asarray(cost, dtype=np.float64)
    ok = np.asarray(admissible, dtype=bool) & np.isfinite(c)
    n, m = c.shape
    if n == 0 or m == 0 or not ok.any():
        return np.zeros((0, 2), np.int64), np.arange(n), np.arange(m)
    big = (float(np.max(np.abs(c[ok]))) + 1.0) * (min(n, m) + 1) * 10.0
    filled = np.where(ok, c, big)
    rows, cols = linear_assignment(filled)
    keep = ok[rows, cols]
    matches = np.stack([rows[keep], cols[keep]], axis=1)
    taken_r, taken_c = set(matches[:, 0].tolist()), set(matches[:, 1].tolist())
    un_r = np.array([i for i in range(n) if i not in taken_r], np.int64)
    un_c = np.array([j for j in range(m) if j not in taken_c], np.int64)
    return matches, un_r, un_c


# ---------------------------------------------------------------------------------------------
# Inputs


def _finite_float(value, what: str, error=TimestampError) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError, OverflowError) as e:
        raise error(f"{what} must be a number, got {value!r}") from e
    if not math.isfinite(f):
        raise error(f"{what} must be finite, got {f}")
    return f


def _float_array(value, what: str) -> np.ndarray:
    """``value`` as a float64 array; numbers only (no strings, ragged nesting), else :class:`InvalidDetectionError`."""
    try:
        arr = np.asarray(value)
        if arr.dtype.kind == "O":
            arr = arr.astype(np.float64)
    except Exception as e:  # noqa: BLE001 - any conversion failure is malformed input
        raise InvalidDetectionError(f"{what} must be numeric ({type(e).__name__}: {e})") from None
    if arr.dtype.kind not in "iuf":
        raise InvalidDetectionError(f"{what} must be numeric, got dtype {arr.dtype}")
    with np.errstate(over="ignore"):
        return arr.astype(np.float64)


@dataclass(frozen=True)
class CameraFrame:
    """One camera's detections at one time stamp, validated on construction.

    ``positions``: (n, 2) worker positions in the **robot** frame [m] (x forward, y left) at
    ``stamp``; ``confidences``: (n,) in [0, 1]; ``radii``: optional (n,) radius estimates > 0 [m];
    ``robot_pose``: (x, y, heading) of the robot in the world / odometry frame at ``stamp``.
    An empty frame (n = 0) is valid and means "this camera saw nobody".
    """

    camera_id: Hashable
    stamp: float
    robot_pose: Any
    positions: Any
    confidences: Any
    radii: Any = None

    def __post_init__(self):
        cam = f"camera {self.camera_id!r}"
        stamp = _finite_float(self.stamp, f"{cam} stamp")
        try:
            hash(self.camera_id)
        except TypeError:
            raise UnknownCameraError(f"camera id must be hashable, got {self.camera_id!r}") from None
        pose = _float_array(self.robot_pose, f"{cam}: robot_pose")
        if pose.shape != (3,):
            raise InvalidDetectionError(f"{cam}: robot_pose must have shape (3,) (x, y, heading), got {pose.shape}")
        if not np.all(np.isfinite(pose)):
            raise InvalidDetectionError(f"{cam}: robot_pose must be finite, got {pose.tolist()}")
        pos = _float_array(self.positions, f"{cam}: positions")
        if pos.size == 0:
            pos = pos.reshape(0, 2)
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise InvalidDetectionError(f"{cam}: positions must have shape (n, 2), got {pos.shape}")
        n = pos.shape[0]
        conf = _float_array(self.confidences, f"{cam}: confidences")
        if conf.size == 0:
            conf = conf.reshape(0)
        if conf.shape != (n,):
            raise InvalidDetectionError(
                f"{cam}: confidences must have shape ({n},) to match positions, got {conf.shape}"
            )
        bad = ~np.all(np.isfinite(pos), axis=1)
        if bad.any():
            raise InvalidDetectionError(f"{cam}: non-finite position in detection(s) {np.nonzero(bad)[0].tolist()}")
        if not np.all(np.isfinite(conf)):
            bad = np.nonzero(~np.isfinite(conf))[0].tolist()
            raise InvalidDetectionError(f"{cam}: non-finite confidence in detection(s) {bad}")
        if np.any(conf < 0) or np.any(conf > 1):
            raise InvalidDetectionError(
                f"{cam}: confidences must lie in [0, 1], got min {conf.min():.3g} max {conf.max():.3g}"
            )
        rad = None
        if self.radii is not None:
            rad = _float_array(self.radii, f"{cam}: radii")
            if rad.size == 0:
                rad = rad.reshape(0)
            if rad.shape != (n,):
                raise InvalidDetectionError(f"{cam}: radii must have shape ({n},) to match positions, got {rad.shape}")
            if not np.all(np.isfinite(rad)):
                bad = np.nonzero(~np.isfinite(rad))[0].tolist()
                raise InvalidDetectionError(f"{cam}: non-finite radius in detection(s) {bad}")
            if np.any(rad <= 0):
                raise InvalidDetectionError(f"{cam}: radii must be > 0, got min {rad.min():.3g}")
            rad = rad.copy()
            rad.setflags(write=False)
        for a in (pose, pos, conf):
            a.setflags(write=False)
        object.__setattr__(self, "stamp", stamp)
        object.__setattr__(self, "robot_pose", pose)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "confidences", conf)
        object.__setattr__(self, "radii", rad)

    @property
    def num_detections(self) -> int:
        return int(self.positions.shape[0])

    def world_positions(self) -> np.ndarray:
        x, y, th = self.robot_pose
        c, s = math.cos(th), math.sin(th)
        rot = np.array([[c, -s], [s, c]])
        return self.positions @ rot.T + np.array([x, y])


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker parameters (SI units). See the module docstring for what each one does."""

    camera_ids: tuple | None = (0, 1)  # None: any id accepted (still at most once per call)
    max_workers: int = 5  # output rows (the planner's padded worker count)
    max_tracks: int = 32
    max_detections_per_camera: int = 64
    min_confidence: float = 0.25  # detections below are discarded
    birth_confidence: float = 0.5  # fused confidence needed to start a track
    fusion_gate: float = 0.5  # m, cross-camera clustering (Euclidean)
    process_noise: float = 0.25  # q, acceleration spectral density [m^2/s^3]
    measurement_std: float = 0.05  # m, at range 0
    measurement_std_per_m: float = 0.02  # m of std per m of range
    init_velocity_std: float = 1.0  # m/s
    gate_chi2: float = 9.21  # squared Mahalanobis gate, chi^2_0.99 with 2 dof
    max_association_distance: float = 1.5  # m, Euclidean cap on any association
    confirm_hits: int = 3  # M
    confirm_window: int = 5  # N
    max_misses: int = 15  # K, consecutive missed cycles before a confirmed track dies
    max_coast_time: float = 1.5  # s without an update before any track dies
    max_frame_age: float = 0.5  # s, older frames are stale and dropped
    future_tolerance: float = 0.05  # s, frames stamped later than now + this are an error
    default_radius: float = 0.3  # m, until a radius estimate arrives
    min_radius: float = 0.1
    max_radius: float = 1.5
    radius_smoothing: float = 0.3  # EMA weight of a new radius estimate
    confidence_smoothing: float = 0.3  # EMA weight of a new confidence
    min_velocity_age: float = 0.5  # s of track age before its velocity is reported

    def __post_init__(self):
        def positive(name, strict=True):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 if strict else v >= 0)):
                raise TrackingConfigError(f"TrackerConfig.{name} must be {'> 0' if strict else '>= 0'}, got {v!r}")

        for name in (
            "fusion_gate",
            "process_noise",
            "measurement_std",
            "init_velocity_std",
            "gate_chi2",
            "max_association_distance",
            "max_coast_time",
            "max_frame_age",
            "default_radius",
            "min_radius",
            "max_radius",
        ):
            positive(name)
        for name in ("measurement_std_per_m", "future_tolerance", "min_velocity_age"):
            positive(name, strict=False)
        for name in (
            "max_workers",
            "max_tracks",
            "max_detections_per_camera",
            "confirm_hits",
            "confirm_window",
            "max_misses",
        ):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise TrackingConfigError(f"TrackerConfig.{name} must be an integer >= 1, got {v!r}")
        if self.confirm_hits > self.confirm_window:
            raise TrackingConfigError(
                f"confirm_hits (M={self.confirm_hits}) must be <= confirm_window (N={self.confirm_window})"
            )
        for name in ("min_confidence", "birth_confidence", "radius_smoothing", "confidence_smoothing"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise TrackingConfigError(f"TrackerConfig.{name} must lie in [0, 1], got {v!r}")
        if self.birth_confidence < self.min_confidence:
            raise TrackingConfigError("birth_confidence must be >= min_confidence (birth hysteresis)")
        if not self.min_radius <= self.default_radius <= self.max_radius:
            raise TrackingConfigError("need min_radius <= default_radius <= max_radius")
        if self.camera_ids is not None:
            ids = tuple(self.camera_ids)
            if len(ids) == 0 or len(set(ids)) != len(ids):
                raise TrackingConfigError(f"camera_ids must be non-empty and distinct, got {self.camera_ids!r}")
            object.__setattr__(self, "camera_ids", ids)


# ---------------------------------------------------------------------------------------------
# Fusion


@dataclass(frozen=True)
class Cluster:
    """A fused measurement: world position, isotropic variance, confidence, radius (NaN: none),
    and the contributing ``(camera_id, detection index)`` pairs (one per camera at most)."""

    position: np.ndarray
    variance: float
    confidence: float
    radius: float
    members: tuple


def _measurement_std(ranges, config: TrackerConfig):
    return config.measurement_std + config.measurement_std_per_m * ranges


def fuse_detections(frames: Sequence[CameraFrame], config: TrackerConfig) -> list[Cluster]:
    """Cluster the frames' detections across cameras (at most one per camera per cluster, Euclidean
    gate ``fusion_gate``, Hungarian per added camera) and fuse each cluster by confidence-weighted mean.
    Frames are taken in the given order; detections below ``min_confidence`` are skipped. (A zero
    confidence, possible only with ``min_confidence = 0``, weighs 1e-9.)"""
    members: list[list] = []  # per cluster: (camera_id, detection index)
    sw: list[float] = []  # sum of weights
    swp: list[np.ndarray] = []  # sum of w * position
    sw2v: list[float] = []  # sum of w^2 * variance
    miss: list[float] = []  # prod(1 - c)
    swr: list[float] = []  # sum of w * radius over detections with a radius
    swr_w: list[float] = []
    for frame in frames:
        keep = np.nonzero(frame.confidences >= config.min_confidence)[0]
        if keep.size == 0:
            continue
        world = frame.world_positions()[keep]
        var = _measurement_std(np.linalg.norm(frame.positions[keep], axis=1), config) ** 2
        conf = frame.confidences[keep]
        w = np.maximum(conf, 1e-9)
        rad = frame.radii[keep] if frame.radii is not None else None
        target = [-1] * keep.size
        if members:
            centres = np.stack(swp) / np.asarray(sw)[:, None]
            dist = np.linalg.norm(centres[:, None, :] - world[None, :, :], axis=-1)
            matches, _, _ = gated_assignment(dist, dist <= config.fusion_gate)
            for g, k in matches:
                target[k] = int(g)
        for k in range(keep.size):
            g = target[k]
            if g < 0:
                members.append([])
                sw.append(0.0), swp.append(np.zeros(2)), sw2v.append(0.0), miss.append(1.0)
                swr.append(0.0), swr_w.append(0.0)
                g = len(members) - 1
            members[g].append((frame.camera_id, int(keep[k])))
            sw[g] += float(w[k])
            swp[g] = swp[g] + w[k] * world[k]
            sw2v[g] += float(w[k] ** 2 * var[k])
            miss[g] *= 1.0 - float(conf[k])
            if rad is not None:
                swr[g] += float(w[k] * rad[k])
                swr_w[g] += float(w[k])
    return [
        Cluster(
            position=swp[g] / sw[g],
            variance=sw2v[g] / sw[g] ** 2,
            confidence=1.0 - miss[g],
            radius=swr[g] / swr_w[g] if swr_w[g] > 0 else float("nan"),
            members=tuple(members[g]),
        )
        for g in range(len(members))
    ]


# ---------------------------------------------------------------------------------------------
# Tracks


_H = np.hstack([np.eye(2), np.zeros((2, 2))])


@dataclass
class _Track:
    id: int
    x: np.ndarray  # (4,)
    P: np.ndarray  # (4, 4)
    t: float  # time of the state
    born: float
    last_update: float
    radius: float
    radius_observed: bool
    confidence: float
    confirmed: bool = False
    hits: int = 1
    cycles: int = 1  # processed cycles since birth (birth included)
    misses: int = 0  # consecutive

    def predict(self, t: float, q: float) -> None:
        dt = t - self.t
        if dt <= 0:
            return
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q11, q12, q22 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
        Q = np.array([[q11, 0, q12, 0], [0, q11, 0, q12], [q12, 0, q22, 0], [0, q12, 0, q22]])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q
        self.t = t

    def update(self, z: np.ndarray, var: float) -> None:
        R = np.eye(2) * var
        S = self.P[:2, :2] + R
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        S_inv = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
        K = self.P[:, :2] @ S_inv
        self.x = self.x + K @ (z - self.x[:2])
        IKH = np.eye(4) - K @ _H
        P = IKH @ self.P @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)


@dataclass(frozen=True)
class TrackedWorkers:
    """Confirmed worker tracks for the planner, padded to ``max_workers`` rows (world frame).

    Rows with ``mask == False`` are zeros (``ids`` -1). ``stamp`` is the time the states are
    extrapolated to; ``stale`` says no fresh camera frame arrived in this call;
    ``dropped_frames`` lists ``(camera_id, reason)`` for frames that were ignored as stale.
    """

    positions: np.ndarray  # (W, 2)
    velocities: np.ndarray  # (W, 2)
    radii: np.ndarray  # (W,)
    ids: np.ndarray  # (W,) int64
    mask: np.ndarray  # (W,) bool
    confidences: np.ndarray  # (W,)
    position_std: np.ndarray  # (W,) sqrt of the mean positional variance
    time_since_update: np.ndarray  # (W,) s
    coasting: np.ndarray  # (W,) bool: not updated in the latest processed cycle
    velocity_valid: np.ndarray  # (W,) bool
    stamp: float
    robot_pose: np.ndarray | None  # (3,) newest robot pose seen, or None
    num_confirmed: int
    num_dropped: int  # confirmed tracks left out because of max_workers
    stale: bool
    dropped_frames: tuple = ()

    @property
    def count(self) -> int:
        return int(self.mask.sum())

    def in_robot_frame(self, pose=None) -> tuple[np.ndarray, np.ndarray]:
        """(positions, velocities) in the robot frame of ``pose`` (default: the newest robot pose)."""
        pose = self.robot_pose if pose is None else np.asarray(pose, np.float64)
        if pose is None:
            raise TrackingError("no robot pose known yet")
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rot_t = np.array([[c, s], [-s, c]])  # world -> robot
        pos = (self.positions - pose[:2]) @ rot_t.T
        vel = self.velocities @ rot_t.T
        m = self.mask[:, None]
        return np.where(m, pos, 0.0), np.where(m, vel, 0.0)

    def planner_workers(self) -> dict:
        """The real (masked) rows, unpadded: ``positions (n, 2)``, ``velocities (n, 2)``, ``radii (n,)``,
        ``stamp``; the keyword form the runtime's worker input takes (``WorkersInput(**d)``)."""
        m = self.mask
        return {
            "positions": self.positions[m].copy(),
            "velocities": self.velocities[m].copy(),
            "radii": self.radii[m].copy(),
            "stamp": self.stamp,
        }

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


class WorkerTracker:
    """Multi-camera worker tracker (see the module docstring). Not thread-safe; one per robot."""

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        self.reset()

    def reset(self) -> None:
        self._tracks: list[_Track] = []
        self._next_id = 1
        self._last_now: float | None = None
        self._last_stamp: dict = {}
        self._t_state: float | None = None
        self._robot_pose: np.ndarray | None = None
        self._robot_pose_stamp = -math.inf

    @property
    def num_tracks(self) -> int:
        return len(self._tracks)

    def tracks(self) -> list[dict]:
        """Every live track (tentative too), for diagnostics."""
        return [
            dict(
                id=t.id,
                confirmed=t.confirmed,
                position=t.x[:2].copy(),
                velocity=t.x[2:].copy(),
                hits=t.hits,
                misses=t.misses,
                last_update=t.last_update,
                radius=t.radius,
            )
            for t in self._tracks
        ]

    # -- validation -----------------------------------------------------------------------

    def _check(self, frames, now):
        cfg = self.config
        if isinstance(frames, CameraFrame):
            frames = [frames]
        frames = list(frames)
        for f in frames:
            if not isinstance(f, CameraFrame):
                raise InvalidDetectionError(f"expected CameraFrame objects, got {type(f).__name__}")
        seen = set()
        for f in frames:
            if cfg.camera_ids is not None and f.camera_id not in cfg.camera_ids:
                raise UnknownCameraError(f"unknown camera id {f.camera_id!r}; configured: {cfg.camera_ids!r}")
            if f.camera_id in seen:
                raise UnknownCameraError(f"camera {f.camera_id!r} appears twice in one update")
            seen.add(f.camera_id)
            if f.num_detections > cfg.max_detections_per_camera:
                raise InvalidDetectionError(
                    f"camera {f.camera_id!r}: {f.num_detections} detections exceed "
                    f"max_detections_per_camera={cfg.max_detections_per_camera}"
                )
        if now is None:
            if not frames:
                raise TimestampError("update() with no frames needs an explicit `now`")
            now = max(f.stamp for f in frames)
        now = _finite_float(now, "now")
        if self._last_now is not None and now < self._last_now:
            raise TimestampError(f"now went backwards: {now} < previous {self._last_now}")
        fresh, dropped = [], []
        for f in frames:
            prev = self._last_stamp.get(f.camera_id)
            if prev is not None and f.stamp < prev:
                raise TimestampError(f"camera {f.camera_id!r} stamp went backwards: {f.stamp} < previous {prev}")
            if f.stamp > now + cfg.future_tolerance:
                raise TimestampError(f"camera {f.camera_id!r} stamp {f.stamp} is in the future (now={now})")
            if prev is not None and f.stamp == prev:
                dropped.append((f.camera_id, f"repeated stamp {f.stamp}"))
            elif now - f.stamp > cfg.max_frame_age:
                dropped.append((f.camera_id, f"stale: {now - f.stamp:.3f} s old > max_frame_age {cfg.max_frame_age}"))
            else:
                fresh.append(f)
        order = {c: i for i, c in enumerate(cfg.camera_ids)} if cfg.camera_ids is not None else None
        fresh.sort(key=(lambda f: order[f.camera_id]) if order is not None else (lambda f: str(f.camera_id)))
        return fresh, dropped, now

    # -- the cycle ------------------------------------------------------------------------

    def update(self, frames: Iterable[CameraFrame] | CameraFrame = (), now: float | None = None) -> TrackedWorkers:
        """Process one cycle's camera frames and return the confirmed workers at ``now``.

        ``now`` defaults to the newest frame stamp. Raises :class:`TrackingError` subclasses on bad
        input; the tracker state is unchanged when it raises.
        """
        fresh, dropped, now = self._check(frames, now)
        cfg = self.config
        # commit the clock only after validation passed
        self._last_now = now
        for f in fresh:
            self._last_stamp[f.camera_id] = f.stamp
            if f.stamp >= self._robot_pose_stamp:
                self._robot_pose, self._robot_pose_stamp = f.robot_pose, f.stamp
        if fresh:
            t_meas = max(f.stamp for f in fresh)
            if self._t_state is not None:
                t_meas = max(t_meas, self._t_state)
            self._t_state = t_meas
            self._process(fuse_detections(fresh, cfg), t_meas)
        # time-based death applies in every call, fresh or not
        self._tracks = [t for t in self._tracks if now - t.last_update <= cfg.max_coast_time]
        return self._output(now, stale=not fresh, dropped=tuple(dropped))

    def _process(self, clusters: list[Cluster], t: float) -> None:
        cfg = self.config
        for tr in self._tracks:
            tr.predict(t, cfg.process_noise)
        unused = list(range(len(clusters)))
        matched_tracks: set[int] = set()
        for confirmed in (True, False):
            idx = [i for i, tr in enumerate(self._tracks) if tr.confirmed == confirmed]
            if not idx or not unused:
                continue
            cost, ok = self._cost(idx, [clusters[k] for k in unused])
            matches, _, _ = gated_assignment(cost, ok)
            taken = []
            for r, c in matches:
                tr, cl = self._tracks[idx[r]], clusters[unused[c]]
                self._hit(tr, cl, t)
                matched_tracks.add(idx[r])
                taken.append(unused[c])
            unused = [k for k in unused if k not in taken]
        survivors = []
        for i, tr in enumerate(self._tracks):
            if i not in matched_tracks:
                tr.misses += 1
                tr.cycles += 1
            if not tr.confirmed:
                if tr.hits >= cfg.confirm_hits:
                    tr.confirmed = True
                elif tr.cycles - tr.hits > cfg.confirm_window - cfg.confirm_hits:
                    continue  # can no longer reach M hits within N cycles
            elif tr.misses >= cfg.max_misses:
                continue
            survivors.append(tr)
        self._tracks = survivors
        # births, most confident first
        for k in sorted(unused, key=lambda k: -clusters[k].confidence):
            cl = clusters[k]
            if cl.confidence < cfg.birth_confidence or len(self._tracks) >= cfg.max_tracks:
                continue
            self._tracks.append(self._birth(cl, t))
        if cfg.confirm_hits == 1:
            for tr in self._tracks:
                tr.confirmed = True

    def _cost(self, track_idx, clusters):
        cfg = self.config
        x = np.stack([self._tracks[i].x[:2] for i in track_idx])  # (T, 2)
        P = np.stack([self._tracks[i].P[:2, :2] for i in track_idx])  # (T, 2, 2)
        z = np.stack([c.position for c in clusters])  # (D, 2)
        var = np.array([c.variance for c in clusters])  # (D,)
        nu = z[None, :, :] - x[:, None, :]  # (T, D, 2)
        S = P[:, None, :, :] + var[None, :, None, None] * np.eye(2)  # (T, D, 2, 2)
        det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
        d2 = (
            S[..., 1, 1] * nu[..., 0] ** 2
            - (S[..., 0, 1] + S[..., 1, 0]) * nu[..., 0] * nu[..., 1]
            + S[..., 0, 0] * nu[..., 1] ** 2
        ) / det
        ok = (d2 <= cfg.gate_chi2) & (np.linalg.norm(nu, axis=-1) <= cfg.max_association_distance)
        return d2, ok

    def _hit(self, tr: _Track, cl: Cluster, t: float) -> None:
        cfg = self.config
        tr.update(cl.position, cl.variance)
        tr.hits += 1
        tr.cycles += 1
        tr.misses = 0
        tr.last_update = t
        a = cfg.confidence_smoothing
        tr.confidence = (1 - a) * tr.confidence + a * cl.confidence
        if math.isfinite(cl.radius):
            r = float(np.clip(cl.radius, cfg.min_radius, cfg.max_radius))
            if tr.radius_observed:
                tr.radius = (1 - cfg.radius_smoothing) * tr.radius + cfg.radius_smoothing * r
            else:
                tr.radius, tr.radius_observed = r, True

    def _birth(self, cl: Cluster, t: float) -> _Track:
        cfg = self.config
        P = np.diag([cl.variance, cl.variance, cfg.init_velocity_std**2, cfg.init_velocity_std**2])
        observed = math.isfinite(cl.radius)
        radius = float(np.clip(cl.radius, cfg.min_radius, cfg.max_radius)) if observed else cfg.default_radius
        tr = _Track(
            id=self._next_id,
            x=np.array([cl.position[0], cl.position[1], 0.0, 0.0]),
            P=P,
            t=t,
            born=t,
            last_update=t,
            radius=radius,
            radius_observed=observed,
            confidence=cl.confidence,
        )
        self._next_id += 1
        return tr

    def _output(self, now: float, stale: bool, dropped: tuple) -> TrackedWorkers:
        cfg = self.config
        W = cfg.max_workers
        confirmed = [t for t in self._tracks if t.confirmed]
        ref = self._robot_pose[:2] if self._robot_pose is not None else np.zeros(2)
        rows = []
        for tr in confirmed:
            dt = max(now - tr.t, 0.0)
            pos = tr.x[:2] + tr.x[2:] * dt
            rows.append((float(np.linalg.norm(pos - ref)), -tr.confidence, tr.id, tr, pos))
        rows.sort(key=lambda r: r[:3])
        out = {
            "positions": np.zeros((W, 2)),
            "velocities": np.zeros((W, 2)),
            "radii": np.zeros(W),
            "ids": np.full(W, -1, np.int64),
            "mask": np.zeros(W, bool),
            "confidences": np.zeros(W),
            "position_std": np.zeros(W),
            "time_since_update": np.zeros(W),
            "coasting": np.zeros(W, bool),
            "velocity_valid": np.zeros(W, bool),
        }
        for k, (_, _, _, tr, pos) in enumerate(rows[:W]):
            vel_ok = (tr.last_update - tr.born) >= cfg.min_velocity_age
            out["positions"][k] = pos
            out["velocities"][k] = tr.x[2:] if vel_ok else 0.0
            out["velocity_valid"][k] = vel_ok
            out["radii"][k] = tr.radius
            out["ids"][k] = tr.id
            out["mask"][k] = True
            out["confidences"][k] = tr.confidence
            out["position_std"][k] = math.sqrt(max(0.5 * (tr.P[0, 0] + tr.P[1, 1]), 0.0))
            out["time_since_update"][k] = max(now - tr.last_update, 0.0)
            out["coasting"][k] = tr.misses > 0
        for a in out.values():
            a.setflags(write=False)
        pose = None if self._robot_pose is None else self._robot_pose.copy()
        return TrackedWorkers(
            **out,
            stamp=now,
            robot_pose=pose,
            num_confirmed=len(confirmed),
            num_dropped=max(len(confirmed) - W, 0),
            stale=stale,
            dropped_frames=dropped,
        )
