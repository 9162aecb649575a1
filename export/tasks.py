"""The task layer: send / summon / accompany from single keypad keys, as a state machine with goals.

numpy only. The paper's rover is run by carpentry workers with a Bluetooth keypad "customized for
carpentry workers" so that it works with gloves: one key press per command. :class:`TaskManager`
turns those key presses, the robot pose and the tracked workers (:class:`export.tracking.TrackedWorkers`
or anything with ``ids``, ``positions``, ``velocities``, ``mask`` and optionally
``time_since_update`` / ``stale``) into, every planner cycle, a :class:`Goal` for the planner, or
``None`` meaning *brake and hold*, plus a human-readable status string (:class:`TaskOutput`).

**Key map** (:class:`Key`; names are case-insensitive, the digits ``"1"``..``"9"`` mean ``ZONE_1``..``ZONE_9``):

========= ===========================================================================================
SEND      go to the workbench access point. Remembers the *return zone*: the zone whose access point
          is nearest the robot, if within ``home_zone_radius`` (the zone the workers sent it from).
SUMMON    go to a work zone's access point: the zone passed with the press (``zone=``), else the zone
          last selected with a ZONE key, else the return zone. ``worker_id=`` instead summons the robot
          to that tracked worker (an approach point ``approach_distance`` from them, on the robot's
          side, followed while the track lives; frozen at the last known point if the track is lost).
ACCOMPANY follow a worker beside / behind them: the worker passed with ``worker_id=``, else the
          confirmed worker nearest the robot within ``accompany_pick_radius`` (the one pressing the
          key stands next to the robot). Pressed again while accompanying it hands over to the worker
          now nearest.
STOP      brake and hold, remembering the current task.
RESUME    continue the task remembered by STOP.
CANCEL    abandon the current task (or leave ARRIVED / STOPPED) -> IDLE.
ZONE_n    select zone n (1-based) as the summon target; while SUMMONED to a zone, retarget to zone n.
========= ===========================================================================================

**States and transitions** (:class:`TaskState`). "x" = ignored with a reason; "Z" = ZONE_n.

============ ======= ======== ========= ======= ======= ====== =================================
state        SEND    SUMMON   ACCOMPANY STOP    RESUME  CANCEL automatic
============ ======= ======== ========= ======= ======= ====== =================================
IDLE         SENDING SUMMONED ACCOMP.   STOPPED x       x
SENDING      x (1)   SUMMONED ACCOMP.   STOPPED x       IDLE   ARRIVED at the bench
SUMMONED     SENDING SUMMONED ACCOMP.   STOPPED x       IDLE   ARRIVED at the zone / worker;
                                                               Z retargets a zone summon
ACCOMPANYING SENDING SUMMONED (2)       STOPPED x       IDLE   HOLDING when the target is lost
HOLDING      SENDING SUMMONED ACCOMP.   STOPPED x       IDLE   ACCOMPANYING on re-acquisition,
                                                               IDLE after ``hold_timeout``
STOPPED      x (3)   x (3)    x (3)     x       (4)     IDLE
ARRIVED      SENDING SUMMONED ACCOMP.   STOPPED x       IDLE
============ ======= ======== ========= ======= ======= ====== =================================

(1) already sending. (2) ACCOMPANYING, handing over to the worker now nearest (ignored if that is
the current target). (3) after STOP the rover only moves again on an explicit RESUME (or a new
task after CANCEL): a stray key never restarts a stopped robot. A task key whose target cannot be resolved (no zone
selected, unknown zone, no worker in reach) is ignored with the reason, and the state is kept.
(4) back to the state STOP interrupted, with its goal;
RESUME into an accompany task whose target is gone enters HOLDING with a fresh timer. ZONE_n keys
only select a zone (ignored with a reason if the site has no zone n) except as noted. Unknown keys
raise :class:`UnknownKeyError`; malformed poses / times raise :class:`TaskInputError` /
:class:`TaskTimeError`. Keys are processed in order, before the automatic transitions of the cycle.

**Goals.** ``None`` (brake) in IDLE, HOLDING, STOPPED and ARRIVED. Arrival: the robot within
``arrival_tolerance`` of the goal position (and, when ``arrival_heading_tolerance`` is set and the
goal has a heading, within that of the heading).

**Accompany geometry.** With the worker at ``p`` walking with unit direction ``d`` (speed above
``moving_speed``; when slower, the last walking direction is kept, and a worker who has not walked
yet gets ``d`` pointing from the robot to them, fixed at acquisition), the raw goal offset is
``-accompany_behind * d + accompany_side * s * n`` (``n`` the left normal of ``d``, ``s = +-1`` the
side the robot is on, switched only when the robot is more than ``side_switch_margin`` on the other
side): 0.6 m behind and 0.8 m to the side, 1.0 m from the worker, out of their walking path and on
the robot's side so it never cuts across. The offset (not the absolute goal, which would lag a
walking worker) is smoothed in polar form (angle and length, time constant ``goal_time_constant``),
so it swings around the worker rather than through them. After smoothing, a forward component
along the current walking direction is removed and the length is clamped to
``[accompany_min_distance, accompany_max_distance]`` = [0.7, 1.5] m, so the goal is never in front of
a walking worker and never closer than 0.7 m or farther than 1.5 m from them. The goal heading is
``d``.

**Target loss.** The target is lost when its id is not among the confirmed workers, its track has
not been updated for ``target_max_coast`` seconds (coasting on prediction only), or the worker input
is marked ``stale``. ACCOMPANYING then brakes (HOLDING) for ``hold_timeout`` seconds; every cycle it
re-acquires the same id if it is back and fresh, else the fresh worker nearest the last known
position (or that position extrapolated by the last velocity for at most 1 s) within
``reacquire_gate`` (checked from the very cycle the loss is noticed, so a track that the tracker
re-creates under a new id is picked up as soon as it is confirmed); after the timeout it gives up
-> IDLE with the reason.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "TaskError",
    "UnknownKeyError",
    "TaskInputError",
    "TaskTimeError",
    "TaskConfigError",
    "Key",
    "KeyPress",
    "TaskState",
    "Goal",
    "SiteConfig",
    "TaskConfig",
    "TaskOutput",
    "TaskManager",
    "parse_key",
    "accompany_offset",
]


class TaskError(ValueError):
    """Base class of every error raised by the task layer."""


class UnknownKeyError(TaskError):
    """A key that is not in the key map."""


class TaskInputError(TaskError):
    """A malformed robot pose, site config or worker set."""


class TaskTimeError(TaskError):
    """A non-finite time, or time going backwards."""


class TaskConfigError(TaskError):
    """A :class:`TaskConfig` value is out of range."""


class Key(str, enum.Enum):
    SEND = "SEND"
    SUMMON = "SUMMON"
    ACCOMPANY = "ACCOMPANY"
    STOP = "STOP"
    RESUME = "RESUME"
    CANCEL = "CANCEL"
    ZONE_1 = "ZONE_1"
    ZONE_2 = "ZONE_2"
    ZONE_3 = "ZONE_3"
    ZONE_4 = "ZONE_4"
    ZONE_5 = "ZONE_5"
    ZONE_6 = "ZONE_6"
    ZONE_7 = "ZONE_7"
    ZONE_8 = "ZONE_8"
    ZONE_9 = "ZONE_9"

    @property
    def zone_number(self) -> int | None:
        return int(self.value[5:]) if self.value.startswith("ZONE_") else None


class TaskState(str, enum.Enum):
    IDLE = "IDLE"
    SENDING = "SENDING"
    SUMMONED = "SUMMONED"
    ACCOMPANYING = "ACCOMPANYING"
    HOLDING = "HOLDING"
    STOPPED = "STOPPED"
    ARRIVED = "ARRIVED"


def parse_key(key) -> Key:
    """A :class:`Key` from a Key, its name (any case, ``-`` or space for ``_``) or a digit 1-9."""
    if isinstance(key, Key):
        return key
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool) and 1 <= int(key) <= 9:
        return Key(f"ZONE_{int(key)}")
    if isinstance(key, str):
        name = key.strip().upper().replace("-", "_").replace(" ", "_")
        if len(name) == 1 and name in "123456789":
            return Key(f"ZONE_{name}")
        if name in Key.__members__:
            return Key[name]
    raise UnknownKeyError(f"unknown key {key!r}; valid keys: {', '.join(k.value for k in Key)} (or digits 1-9)")


@dataclass(frozen=True)
class KeyPress:
    """A key with its optional argument: ``zone`` (1-based) for SUMMON, ``worker_id`` for SUMMON /
    ACCOMPANY."""

    key: Any
    zone: int | None = None
    worker_id: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "key", parse_key(self.key))


@dataclass(frozen=True)
class Goal:
    """A planner goal in the world frame. ``heading`` is None where any heading will do."""

    position: np.ndarray  # (2,)
    heading: float | None
    tolerance: float
    kind: str  # "bench" | "zone" | "worker" | "accompany"
    label: str
    velocity: np.ndarray | None = None  # (2,) m/s of a moving goal (accompany: the walking worker's track)

    def distance(self, xy) -> float:
        return float(np.linalg.norm(np.asarray(xy, np.float64)[:2] - self.position))


def _pose(value, what: str, shape=(3,)) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != shape:
        raise TaskInputError(f"{what} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise TaskInputError(f"{what} must be finite, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class SiteConfig:
    """Where the tasks go: the workbench access pose and the work zones' access poses, world frame.

    ``bench``: (x, y, heading) or (x, y); ``zones``: (Z, 3) or (Z, 2) access points, zone 1 first
    (heading NaN-free; (x, y) rows get no heading). Names are for status strings.
    """

    bench: Any
    zones: Any
    bench_name: str = "workbench"
    zone_names: tuple | None = None

    def __post_init__(self):
        bench = np.asarray(self.bench, np.float64)
        if bench.shape not in ((2,), (3,)):
            raise TaskInputError(f"bench must be (x, y) or (x, y, heading), got shape {bench.shape}")
        bench = _pose(bench, "bench", bench.shape)
        zones = np.asarray(self.zones, np.float64)
        if zones.size == 0:
            zones = zones.reshape(0, 2)
        if zones.ndim != 2 or zones.shape[1] not in (2, 3):
            raise TaskInputError(f"zones must have shape (Z, 2) or (Z, 3), got {zones.shape}")
        zones = _pose(zones, "zones", zones.shape)
        names = self.zone_names
        if names is None:
            names = tuple(f"zone {i + 1}" for i in range(len(zones)))
        elif len(names) != len(zones):
            raise TaskInputError(f"{len(names)} zone names for {len(zones)} zones")
        object.__setattr__(self, "bench", bench)
        object.__setattr__(self, "zones", zones)
        object.__setattr__(self, "zone_names", tuple(names))

    @property
    def num_zones(self) -> int:
        return int(self.zones.shape[0])

    @classmethod
    def from_layout(cls, layout, index: int | None = None) -> SiteConfig:
        """From an ``envs.site_layout.SiteLayout`` (or anything with ``bench_access``, ``bench_center``,
        ``zone_access``, ``zone_centers``, ``zone_mask``); ``index`` picks one layout of a batch.
        Bench heading: facing the bench centre; zone headings: facing the zone centre."""

        def get(name):
            a = np.asarray(getattr(layout, name))
            return a[index] if index is not None else a

        bench_xy, bench_c = get("bench_access").astype(np.float64), get("bench_center").astype(np.float64)
        access, centres, mask = (
            get("zone_access").astype(np.float64),
            get("zone_centers").astype(np.float64),
            get("zone_mask").astype(bool),
        )
        access, centres = access[mask], centres[mask]
        bh = math.atan2(*(bench_c - bench_xy)[::-1])
        zh = np.arctan2(centres[:, 1] - access[:, 1], centres[:, 0] - access[:, 0])
        return cls(bench=np.r_[bench_xy, bh], zones=np.c_[access, zh])


@dataclass(frozen=True)
class TaskConfig:
    """Task-layer parameters (SI units); see the module docstring."""

    arrival_tolerance: float = 0.3
    arrival_heading_tolerance: float | None = None  # rad; None: position only
    approach_distance: float = 1.0  # summon-to-worker stand-off
    home_zone_radius: float = 5.0
    accompany_behind: float = 0.6
    accompany_side: float = 0.8
    accompany_min_distance: float = 0.7
    accompany_max_distance: float = 1.5
    accompany_pick_radius: float = 3.0
    moving_speed: float = 0.2
    goal_time_constant: float = 0.5
    side_switch_margin: float = 0.5
    hold_timeout: float = 5.0
    reacquire_gate: float = 1.5
    target_max_coast: float = 0.5

    def __post_init__(self):
        for name in (
            "arrival_tolerance",
            "approach_distance",
            "home_zone_radius",
            "accompany_min_distance",
            "accompany_max_distance",
            "accompany_pick_radius",
            "hold_timeout",
            "reacquire_gate",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise TaskConfigError(f"TaskConfig.{name} must be > 0, got {v!r}")
        for name in (
            "accompany_behind",
            "accompany_side",
            "moving_speed",
            "goal_time_constant",
            "side_switch_margin",
            "target_max_coast",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise TaskConfigError(f"TaskConfig.{name} must be >= 0, got {v!r}")
        if self.accompany_min_distance > self.accompany_max_distance:
            raise TaskConfigError("accompany_min_distance must be <= accompany_max_distance")
        if math.hypot(self.accompany_behind, self.accompany_side) == 0:
            raise TaskConfigError("accompany_behind and accompany_side cannot both be 0")
        h = self.arrival_heading_tolerance
        if h is not None and not (math.isfinite(h) and h > 0):
            raise TaskConfigError(f"arrival_heading_tolerance must be > 0 or None, got {h!r}")


@dataclass(frozen=True)
class TaskOutput:
    """One cycle's result. ``goal`` None means brake and hold. ``ignored``: (key, reason) pairs for
    keys that had no effect; ``transitions``: "OLD -> NEW: why" lines of this cycle."""

    goal: Goal | None
    state: TaskState
    status: str
    reason: str | None
    target_id: int | None
    ignored: tuple = ()
    transitions: tuple = ()

    @property
    def brake(self) -> bool:
        return self.goal is None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _unit(v, fallback) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return np.asarray(v, np.float64) / n if n > 1e-9 else np.asarray(fallback, np.float64)


def accompany_offset(direction, side: float, config: TaskConfig) -> np.ndarray:
    """The raw accompany offset from the worker: behind along -``direction``, ``side`` (+1 left,
    -1 right) along its left normal."""
    d = _unit(direction, (1.0, 0.0))
    n = np.array([-d[1], d[0]])
    return -config.accompany_behind * d + config.accompany_side * side * n


class _Workers:
    """Normalised view of a worker set: fresh confirmed rows only."""

    def __init__(self, workers, max_coast: float):
        self.stale = bool(getattr(workers, "stale", False)) if workers is not None else False
        if workers is None:
            self.ids = np.zeros(0, np.int64)
            self.pos = np.zeros((0, 2))
            self.vel = np.zeros((0, 2))
            self.fresh = np.zeros(0, bool)
            return
        get = (lambda k: workers[k]) if isinstance(workers, dict) else (lambda k: getattr(workers, k))
        try:
            ids = np.asarray(get("ids"))
            pos = np.asarray(get("positions"), np.float64)
            vel = np.asarray(get("velocities"), np.float64)
            mask = np.asarray(get("mask"), bool)
        except (AttributeError, KeyError) as e:
            raise TaskInputError(f"workers need ids, positions, velocities and mask: {e}") from e
        n = mask.shape[0] if mask.ndim == 1 else -1
        if n < 0 or ids.shape != (n,) or pos.shape != (n, 2) or vel.shape != (n, 2):
            raise TaskInputError(
                f"inconsistent worker shapes: ids {ids.shape}, positions {pos.shape}, "
                f"velocities {vel.shape}, mask {mask.shape}"
            )
        if not (np.all(np.isfinite(pos[mask])) and np.all(np.isfinite(vel[mask]))):
            raise TaskInputError("non-finite worker position or velocity")
        tsu = None
        try:
            tsu = get("time_since_update")
        except (AttributeError, KeyError):
            pass
        fresh = mask.copy()
        if tsu is not None:
            fresh &= np.asarray(tsu, np.float64) <= max_coast
        self.ids, self.pos, self.vel, self.fresh = ids[mask].astype(np.int64), pos[mask], vel[mask], fresh[mask]

    def find(self, worker_id) -> int | None:
        if self.stale:
            return None
        hit = np.nonzero((self.ids == worker_id) & self.fresh)[0]
        return int(hit[0]) if hit.size else None

    def nearest(self, point, radius: float) -> int | None:
        if self.stale or not self.fresh.any():
            return None
        d = np.linalg.norm(self.pos - np.asarray(point)[:2], axis=1)
        d = np.where(self.fresh, d, np.inf)
        k = int(np.argmin(d))
        return k if d[k] <= radius else None


@dataclass
class _Task:
    """What the robot is doing (or would resume)."""

    state: TaskState
    goal: Goal | None = None
    zone: int | None = None  # 0-based
    worker_id: int | None = None  # summon-to-worker / accompany target
    # accompany memory
    last_pos: np.ndarray | None = None
    last_vel: np.ndarray | None = None
    heading: np.ndarray | None = None
    side: float = 1.0
    offset_angle: float | None = None
    offset_len: float | None = None
    lost_since: float | None = None


class TaskManager:
    """Keypad task state machine; call :meth:`step` once per planner cycle (see module docstring)."""

    def __init__(self, site: SiteConfig, config: TaskConfig | None = None):
        if not isinstance(site, SiteConfig):
            raise TaskInputError(f"site must be a SiteConfig, got {type(site).__name__}")
        self.site = site
        self.config = config or TaskConfig()
        self.reset()

    def reset(self) -> None:
        self._task = _Task(TaskState.IDLE)
        self._resume: _Task | None = None
        self._queue: list[KeyPress] = []
        self._selected_zone: int | None = None
        self._return_zone: int | None = None
        self._last_now: float | None = None
        self._reason: str | None = None

    @property
    def state(self) -> TaskState:
        return self._task.state

    @property
    def selected_zone(self) -> int | None:
        """1-based zone a SUMMON without argument goes to (selected, else the return zone)."""
        z = self._selected_zone if self._selected_zone is not None else self._return_zone
        return None if z is None else z + 1

    def press(self, key, zone: int | None = None, worker_id: int | None = None) -> None:
        """Queue a key press for the next :meth:`step` (validated now: unknown keys raise)."""
        self._queue.append(KeyPress(key, zone=zone, worker_id=worker_id))

    # -- the cycle --------------------------------------------------------------------------

    def step(self, now: float, robot_pose, workers=None, keys: Iterable = ()) -> TaskOutput:
        """Process queued and given keys, then the automatic transitions; return goal and status."""
        try:
            t = float(now)
        except (TypeError, ValueError) as e:
            raise TaskTimeError(f"now must be a number, got {now!r}") from e
        if not math.isfinite(t):
            raise TaskTimeError(f"now must be finite, got {t}")
        if self._last_now is not None and t < self._last_now:
            raise TaskTimeError(f"now went backwards: {t} < previous {self._last_now}")
        pose = _pose(robot_pose, "robot_pose")
        presses = [k if isinstance(k, KeyPress) else KeyPress(k) for k in keys]  # raises before any change
        ws = _Workers(workers, self.config.target_max_coast)
        dt = 0.0 if self._last_now is None else t - self._last_now
        self._last_now = t
        presses, self._queue = self._queue + presses, []

        ignored: list[tuple[str, str]] = []
        transitions: list[str] = []
        for p in presses:
            why = self._handle(p, t, pose, ws, transitions)
            if why is not None:
                ignored.append((p.key.value, why))
        self._automatic(t, dt, pose, ws, transitions)
        task = self._task
        goal = task.goal if task.state in (TaskState.SENDING, TaskState.SUMMONED, TaskState.ACCOMPANYING) else None
        return TaskOutput(
            goal=goal,
            state=task.state,
            status=self._status(t, pose),
            reason=self._reason,
            target_id=task.worker_id,
            ignored=tuple(ignored),
            transitions=tuple(transitions),
        )

    # -- keys -------------------------------------------------------------------------------

    def _go(self, new: _Task, why: str, transitions: list) -> None:
        transitions.append(f"{self._task.state.value} -> {new.state.value}: {why}")
        self._task = new
        self._reason = why

    def _handle(self, p: KeyPress, t: float, pose, ws: _Workers, transitions) -> str | None:
        """Apply one key; return the reason when it is ignored."""
        s = self._task.state
        k = p.key
        if k is Key.STOP:
            if s is TaskState.STOPPED:
                return "already stopped"
            self._resume = self._task
            self._go(_Task(TaskState.STOPPED), "STOP pressed", transitions)
            return None
        if k is Key.RESUME:
            if s is not TaskState.STOPPED:
                return f"nothing to resume in {s.value} (RESUME only continues after STOP)"
            prev, self._resume = self._resume, None
            if prev is None or prev.state is TaskState.IDLE:
                self._go(_Task(TaskState.IDLE), "resumed: no task", transitions)
            elif prev.state in (TaskState.ACCOMPANYING, TaskState.HOLDING):
                if ws.find(prev.worker_id) is not None:
                    prev.state, prev.lost_since = TaskState.ACCOMPANYING, None
                    self._go(prev, f"resumed accompanying worker {prev.worker_id}", transitions)
                else:
                    prev.state, prev.lost_since = TaskState.HOLDING, t
                    self._go(prev, f"resumed; worker {prev.worker_id} not in view, holding", transitions)
            else:
                self._go(prev, f"resumed {prev.state.value}", transitions)
            return None
        if k is Key.CANCEL:
            if s is TaskState.IDLE:
                return "nothing to cancel"
            self._resume = None
            self._go(_Task(TaskState.IDLE), f"CANCEL pressed in {s.value}", transitions)
            return None
        if s is TaskState.STOPPED:
            return "stopped: press RESUME to continue or CANCEL first"
        if k.zone_number is not None:
            z = k.zone_number - 1
            if z >= self.site.num_zones:
                return f"zone {z + 1} is not configured (site has {self.site.num_zones})"
            self._selected_zone = z
            if s is TaskState.SUMMONED and self._task.zone is not None and self._task.zone != z:
                self._go(self._zone_task(z), f"retargeted to {self.site.zone_names[z]}", transitions)
            return None
        if k is Key.SEND:
            if s is TaskState.SENDING:
                return "already sending to the workbench"
            self._return_zone = self._nearest_zone(pose)
            b = self.site.bench
            goal = Goal(
                b[:2].copy(),
                float(b[2]) if b.size == 3 else None,
                self.config.arrival_tolerance,
                "bench",
                self.site.bench_name,
            )
            self._go(_Task(TaskState.SENDING, goal=goal), f"SEND: to the {self.site.bench_name}", transitions)
            return None
        if k is Key.SUMMON:
            if p.worker_id is not None:
                i = ws.find(p.worker_id)
                if i is None:
                    return f"worker {p.worker_id} is not tracked"
                task = _Task(TaskState.SUMMONED, worker_id=int(p.worker_id), last_pos=ws.pos[i].copy())
                task.goal = self._approach_goal(task.last_pos, pose, int(p.worker_id))
                self._go(task, f"SUMMON: to worker {p.worker_id}", transitions)
                return None
            if p.zone is not None:
                if not (isinstance(p.zone, (int, np.integer)) and 1 <= int(p.zone) <= self.site.num_zones):
                    return f"zone {p.zone!r} is not configured (site has {self.site.num_zones})"
                z = int(p.zone) - 1
            else:
                z = self._selected_zone if self._selected_zone is not None else self._return_zone
                if z is None:
                    return "no summon target: press a zone key first (or SEND from a zone)"
            self._go(self._zone_task(z), f"SUMMON: to {self.site.zone_names[z]}", transitions)
            return None
        if k is Key.ACCOMPANY:
            if p.worker_id is not None:
                i = ws.find(p.worker_id)
                if i is None:
                    return f"worker {p.worker_id} is not tracked"
            else:
                i = ws.nearest(pose, self.config.accompany_pick_radius)
                if i is None:
                    return f"no tracked worker within {self.config.accompany_pick_radius} m to accompany"
            wid = int(ws.ids[i])
            if s in (TaskState.ACCOMPANYING, TaskState.HOLDING) and wid == self._task.worker_id:
                if s is TaskState.ACCOMPANYING:
                    return f"already accompanying worker {wid}"
            task = _Task(TaskState.ACCOMPANYING, worker_id=wid)
            self._init_accompany(task, ws.pos[i], ws.vel[i], pose)
            self._go(task, f"ACCOMPANY: worker {wid}", transitions)
            return None
        raise AssertionError(k)  # pragma: no cover

    def _zone_task(self, z: int) -> _Task:
        row = self.site.zones[z]
        goal = Goal(
            row[:2].copy(),
            float(row[2]) if row.size == 3 else None,
            self.config.arrival_tolerance,
            "zone",
            self.site.zone_names[z],
        )
        return _Task(TaskState.SUMMONED, goal=goal, zone=z)

    def _nearest_zone(self, pose) -> int | None:
        if self.site.num_zones == 0:
            return None
        d = np.linalg.norm(self.site.zones[:, :2] - pose[:2], axis=1)
        z = int(np.argmin(d))
        return z if d[z] <= self.config.home_zone_radius else None

    def _approach_goal(self, worker_pos, pose, wid: int) -> Goal:
        u = _unit(pose[:2] - worker_pos, (1.0, 0.0))
        pos = worker_pos + self.config.approach_distance * u
        return Goal(pos, math.atan2(-u[1], -u[0]), self.config.arrival_tolerance, "worker", f"worker {wid}")

    # -- accompany geometry -------------------------------------------------------------------

    def _init_accompany(self, task: _Task, p, v, pose) -> None:
        cfg = self.config
        task.last_pos, task.last_vel = p.copy(), v.copy()
        speed = float(np.linalg.norm(v))
        task.heading = v / speed if speed > cfg.moving_speed else _unit(p - pose[:2], (1.0, 0.0))
        rel = pose[:2] - p
        lateral = task.heading[0] * rel[1] - task.heading[1] * rel[0]
        task.side = 1.0 if lateral >= 0 else -1.0
        raw = accompany_offset(task.heading, task.side, cfg)
        task.offset_angle, task.offset_len = math.atan2(raw[1], raw[0]), float(np.linalg.norm(raw))
        task.lost_since = None
        task.goal = self._accompany_goal(task, p, v, 0.0, pose)

    def _accompany_goal(self, task: _Task, p, v, dt: float, pose) -> Goal:
        cfg = self.config
        speed = float(np.linalg.norm(v))
        moving = speed > cfg.moving_speed
        if moving:
            task.heading = v / speed
        d = task.heading
        rel = pose[:2] - p
        lateral = d[0] * rel[1] - d[1] * rel[0]
        if lateral * task.side < -cfg.side_switch_margin:
            task.side = -task.side
        raw = accompany_offset(d, task.side, cfg)
        ra, rl = math.atan2(raw[1], raw[0]), float(np.linalg.norm(raw))
        alpha = 1.0 - math.exp(-dt / cfg.goal_time_constant) if cfg.goal_time_constant > 0 else 1.0
        task.offset_angle = _wrap(task.offset_angle + alpha * _wrap(ra - task.offset_angle))
        task.offset_len = task.offset_len + alpha * (rl - task.offset_len)
        off = task.offset_len * np.array([math.cos(task.offset_angle), math.sin(task.offset_angle)])
        if moving:
            fwd = float(off @ d)
            if fwd > 0:
                off = off - fwd * d  # never in front of a walking worker
        n = float(np.linalg.norm(off))
        if n < 1e-6:
            off, n = raw, rl
        off = off * (np.clip(n, cfg.accompany_min_distance, cfg.accompany_max_distance) / n)
        return Goal(
            p + off,
            math.atan2(d[1], d[0]),
            cfg.arrival_tolerance,
            "accompany",
            f"worker {task.worker_id}",
            velocity=np.asarray(v, np.float64).copy() if moving else np.zeros(2),
        )

    # -- automatic transitions ------------------------------------------------------------------

    def _automatic(self, t: float, dt: float, pose, ws: _Workers, transitions) -> None:
        cfg = self.config
        task = self._task
        s = task.state
        if s is TaskState.ACCOMPANYING:
            i = ws.find(task.worker_id)
            if i is None:
                task.state, task.lost_since = TaskState.HOLDING, t
                why = "input stale" if ws.stale else "track lost"
                transitions.append(f"ACCOMPANYING -> HOLDING: worker {task.worker_id} {why}")
                self._reason = f"worker {task.worker_id} {why}"
            else:
                task.last_pos, task.last_vel = ws.pos[i].copy(), ws.vel[i].copy()
                task.goal = self._accompany_goal(task, ws.pos[i], ws.vel[i], dt, pose)
                return
        if task.state is TaskState.HOLDING:
            i = ws.find(task.worker_id)
            how = "re-acquired"
            if i is None:
                lost = t - task.lost_since
                guess = task.last_pos + task.last_vel * min(lost, 1.0)
                cands = [
                    j
                    for j in (ws.nearest(task.last_pos, cfg.reacquire_gate), ws.nearest(guess, cfg.reacquire_gate))
                    if j is not None
                ]
                if cands:
                    i = min(
                        cands,
                        key=lambda j: min(np.linalg.norm(ws.pos[j] - task.last_pos), np.linalg.norm(ws.pos[j] - guess)),
                    )
                    how = f"re-acquired as worker {int(ws.ids[i])} (was {task.worker_id})"
            if i is not None:
                old = task.worker_id
                task.worker_id = int(ws.ids[i])
                task.state, task.lost_since = TaskState.ACCOMPANYING, None
                task.last_pos, task.last_vel = ws.pos[i].copy(), ws.vel[i].copy()
                task.goal = self._accompany_goal(task, ws.pos[i], ws.vel[i], dt, pose)
                why = f"worker {old} {how}"
                transitions.append(f"HOLDING -> ACCOMPANYING: {why}")
                self._reason = why
            elif t - task.lost_since >= cfg.hold_timeout:
                why = f"target lost: worker {task.worker_id} not re-acquired within {cfg.hold_timeout:g} s"
                self._go(_Task(TaskState.IDLE), why, transitions)
            return
        if s is TaskState.SUMMONED and task.worker_id is not None:
            i = ws.find(task.worker_id)
            if i is not None:  # follow the caller; frozen at the last known point once lost
                task.last_pos = ws.pos[i].copy()
                task.goal = self._approach_goal(task.last_pos, pose, task.worker_id)
        if s in (TaskState.SENDING, TaskState.SUMMONED) and self._arrived(task, pose):
            new = _Task(TaskState.ARRIVED, goal=task.goal, zone=task.zone, worker_id=task.worker_id)
            self._go(new, f"arrived at {task.goal.label}", transitions)

    def _arrived(self, task: _Task, pose) -> bool:
        g = task.goal
        if g is None or g.distance(pose) > g.tolerance:
            return False
        h = self.config.arrival_heading_tolerance
        if h is not None and g.heading is not None and abs(_wrap(pose[2] - g.heading)) > h:
            return False
        return True

    def _status(self, t: float, pose) -> str:
        task = self._task
        s = task.state
        if s in (TaskState.SENDING, TaskState.SUMMONED):
            return f"{s.value}: to {task.goal.label}, {task.goal.distance(pose):.1f} m"
        if s is TaskState.ACCOMPANYING:
            return f"ACCOMPANYING: worker {task.worker_id}"
        if s is TaskState.HOLDING:
            left = max(self.config.hold_timeout - (t - task.lost_since), 0.0)
            return f"HOLDING: worker {task.worker_id} lost {t - task.lost_since:.1f} s ago, giving up in {left:.1f} s"
        if s is TaskState.STOPPED:
            what = self._resume.state.value if self._resume is not None else "IDLE"
            return f"STOPPED: RESUME continues {what}, CANCEL abandons it"
        if s is TaskState.ARRIVED:
            return f"ARRIVED: at {task.goal.label}"
        return "IDLE" + (f": {self._reason}" if self._reason else "")
