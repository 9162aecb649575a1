"""Tests for export.tasks: the keypad state machine (send / summon / accompany), goals, arrival,
the accompany geometry and target loss."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from export.tasks import (
    Key,
    KeyPress,
    SiteConfig,
    TaskConfig,
    TaskConfigError,
    TaskInputError,
    TaskManager,
    TaskState,
    TaskTimeError,
    UnknownKeyError,
    parse_key,
)
from export.tracking import CameraFrame, WorkerTracker

S = TaskState
DT = 0.1
BENCH = (5.0, 18.0, math.pi / 2)
ZONES = [(0.0, 1.0, -math.pi / 2), (5.0, 1.0, -math.pi / 2), (10.0, 1.0, -math.pi / 2)]


def manager(**cfg):
    return TaskManager(SiteConfig(bench=BENCH, zones=ZONES), TaskConfig(**cfg))


def workers(*rows, stale=False, coast=None):
    """rows: (id, (x, y), (vx, vy)); padded to 5 like the tracker's output."""
    W = 5
    ids, pos, vel, mask, tsu = np.full(W, -1), np.zeros((W, 2)), np.zeros((W, 2)), np.zeros(W, bool), np.zeros(W)
    for k, (i, p, v) in enumerate(rows):
        ids[k], pos[k], vel[k], mask[k] = i, p, v, True
        tsu[k] = 0.0 if coast is None else coast.get(i, 0.0)
    return SimpleNamespace(ids=ids, positions=pos, velocities=vel, mask=mask, time_since_update=tsu, stale=stale)


def drive(pose, goal, speed=1.0, dt=DT):
    """An ideal holonomic robot moving toward the goal at ``speed`` (brakes on None)."""
    if goal is None:
        return pose
    d = goal.position - pose[:2]
    n = np.linalg.norm(d)
    step = d if n <= speed * dt else d / n * speed * dt
    heading = math.atan2(d[1], d[0]) if n > 1e-9 else pose[2]
    return np.array([pose[0] + step[0], pose[1] + step[1], heading])


def run_until(m, pose, t, state, workers_fn=lambda t: None, limit=400):
    for _ in range(limit):
        out = m.step(t, pose, workers_fn(t))
        if out.state is state:
            return out, pose, t
        pose = drive(pose, out.goal)
        t += DT
    raise AssertionError(f"never reached {state}; last {out.state}: {out.status}")


# ------------------------------------------------------------------------------------------------
# keys


def test_key_parsing_and_unknown_keys():
    assert parse_key("send") is Key.SEND and parse_key(" Summon ") is Key.SUMMON
    assert parse_key("3") is Key.ZONE_3 and parse_key(2) is Key.ZONE_2 and parse_key("zone-4") is Key.ZONE_4
    assert Key.ZONE_7.zone_number == 7 and Key.SEND.zone_number is None
    for bad in ("JUMP", "0", 10, None, "", True):
        with pytest.raises(UnknownKeyError, match="unknown key"):
            parse_key(bad)
    m = manager()
    with pytest.raises(UnknownKeyError):
        m.press("HONK")
    with pytest.raises(UnknownKeyError):
        m.step(0.0, np.zeros(3), keys=["SEND", "HONK"])
    assert m.state is S.IDLE  # nothing was applied
    assert KeyPress("accompany", worker_id=3).key is Key.ACCOMPANY


# ------------------------------------------------------------------------------------------------
# send and summon


def test_send_arrives_at_bench_then_summon_returns_to_the_zone_it_was_sent_from():
    m = manager()
    pose = np.array([5.2, 1.5, 0.0])  # at zone 2
    out = m.step(0.0, pose, keys=["SEND"])
    assert out.state is S.SENDING and out.goal.kind == "bench"
    assert np.allclose(out.goal.position, BENCH[:2]) and out.goal.heading == pytest.approx(BENCH[2])
    assert out.transitions == ("IDLE -> SENDING: SEND: to the workbench",)
    assert m.selected_zone == 2  # the return zone
    out, pose, t = run_until(m, pose, 0.1, S.ARRIVED)
    assert out.goal is None and out.brake and np.linalg.norm(pose[:2] - BENCH[:2]) <= 0.3
    assert "ARRIVED: at workbench" == out.status
    out = m.step(t + DT, pose, keys=["SUMMON"])
    assert out.state is S.SUMMONED and out.goal.kind == "zone" and out.goal.label == "zone 2"
    out, pose, t = run_until(m, pose, t + 2 * DT, S.ARRIVED)
    assert np.linalg.norm(pose[:2] - np.array(ZONES[1][:2])) <= 0.3


def test_summon_targets_zone_keys_and_arguments():
    m = manager()
    pose = np.array([5.0, 18.0, 0.0])  # at the bench, no return zone
    out = m.step(0.0, pose, keys=["SUMMON"])
    assert out.state is S.IDLE and out.ignored == (
        ("SUMMON", "no summon target: press a zone key first (or SEND from a zone)"),
    )
    out = m.step(0.1, pose, keys=["ZONE_3", "SUMMON"])
    assert out.state is S.SUMMONED and out.goal.label == "zone 3" and np.allclose(out.goal.position, ZONES[2][:2])
    out = m.step(0.2, pose, keys=["1"])  # retarget while summoned
    assert out.state is S.SUMMONED and out.goal.label == "zone 1"
    assert out.transitions == ("SUMMONED -> SUMMONED: retargeted to zone 1",)
    out = m.step(0.3, pose, keys=["ZONE_7"])
    assert out.ignored[0][1].startswith("zone 7 is not configured") and out.goal.label == "zone 1"
    m.press("SUMMON", zone=2)
    out = m.step(0.4, pose)
    assert out.goal.label == "zone 2"
    m.press("SUMMON", zone=9)
    assert "not configured" in m.step(0.5, pose).ignored[0][1]


def test_summon_to_the_calling_worker_follows_and_arrives():
    m = manager()
    pose = np.array([0.0, 10.0, 0.0])
    caller = lambda t: workers((4, (6.0, 6.0 + 0.2 * min(t, 2.0)), (0.0, 0.2 if t < 2.0 else 0.0)))
    m.press("SUMMON", worker_id=4)
    out = m.step(0.0, pose, caller(0.0))
    assert out.state is S.SUMMONED and out.goal.kind == "worker" and out.target_id == 4
    assert np.linalg.norm(out.goal.position - np.array([6.0, 6.0])) == pytest.approx(1.0)
    out, pose, t = run_until(m, pose, 0.1, S.ARRIVED, caller)
    assert abs(np.linalg.norm(pose[:2] - np.array([6.0, 6.4])) - 1.0) < 0.31
    out = m.step(t, pose, caller(t), keys=[KeyPress("SUMMON", worker_id=99)])
    assert out.ignored == (("SUMMON", "worker 99 is not tracked"),)


# ------------------------------------------------------------------------------------------------
# the transition table


@pytest.mark.parametrize(
    "keys, states, ignored",
    [
        (["SEND", "STOP", "RESUME"], [S.SENDING, S.STOPPED, S.SENDING], []),
        (
            ["SEND", "STOP", "SEND", "SUMMON", "ACCOMPANY", "CANCEL"],
            [S.SENDING, S.STOPPED, S.STOPPED, S.STOPPED, S.STOPPED, S.IDLE],
            [2, 3, 4],
        ),
        (["SEND", "SEND"], [S.SENDING, S.SENDING], [1]),
        (["SEND", "CANCEL", "CANCEL"], [S.SENDING, S.IDLE, S.IDLE], [2]),
        (["RESUME", "STOP", "STOP", "RESUME"], [S.IDLE, S.STOPPED, S.STOPPED, S.IDLE], [0, 2]),
        (["ZONE_1", "SUMMON", "SEND", "ZONE_2", "SUMMON"], [S.IDLE, S.SUMMONED, S.SENDING, S.SENDING, S.SUMMONED], []),
        (["ACCOMPANY", "STOP", "RESUME", "SEND"], [S.ACCOMPANYING, S.STOPPED, S.ACCOMPANYING, S.SENDING], []),
        (["ACCOMPANY", "ACCOMPANY", "CANCEL"], [S.ACCOMPANYING, S.ACCOMPANYING, S.IDLE], [1]),
        (["ACCOMPANY", "ZONE_3", "SUMMON"], [S.ACCOMPANYING, S.ACCOMPANYING, S.SUMMONED], []),
    ],
)
def test_key_sequences_follow_the_documented_table(keys, states, ignored):
    m = manager()
    pose = np.array([5.0, 3.0, 0.0])
    w = workers((1, (5.0, 4.5), (0.0, 0.0)))
    got, got_ignored = [], []
    for k, key in enumerate(keys):
        out = m.step(k * DT, pose, w, keys=[key])
        got.append(out.state)
        if out.ignored:
            got_ignored.append(k)
            assert out.ignored[0][0] == parse_key(key).value and out.ignored[0][1]
    assert got == states and got_ignored == ignored


def test_ignored_reasons_are_explicit():
    m = manager()
    pose = np.array([5.0, 10.0, 0.0])
    assert m.step(0.0, pose, keys=["CANCEL"]).ignored == (("CANCEL", "nothing to cancel"),)
    assert "RESUME only continues after STOP" in m.step(0.1, pose, keys=["RESUME"]).ignored[0][1]
    assert "no tracked worker within 3.0 m" in m.step(0.2, pose, keys=["ACCOMPANY"]).ignored[0][1]
    m.step(0.3, pose, keys=["SEND", "STOP"])
    out = m.step(0.4, pose, keys=["SUMMON"])
    assert out.ignored == (("SUMMON", "stopped: press RESUME to continue or CANCEL first"),)
    assert out.goal is None and out.status == "STOPPED: RESUME continues SENDING, CANCEL abandons it"


def test_stop_brakes_and_resume_restores_the_goal():
    m = manager()
    pose = np.array([5.0, 3.0, 0.0])
    g = m.step(0.0, pose, keys=["SEND"]).goal
    out = m.step(0.1, pose, keys=["STOP"])
    assert out.goal is None and out.state is S.STOPPED
    out = m.step(0.2, pose, keys=["RESUME"])
    assert out.state is S.SENDING and np.allclose(out.goal.position, g.position)


def test_arrival_tolerance_and_heading():
    m = manager(arrival_tolerance=0.2, arrival_heading_tolerance=0.3)
    out = m.step(0.0, np.array([5.0, 17.7, math.pi / 2]), keys=["SEND"])
    assert out.state is S.SENDING  # 0.3 m away
    assert m.step(0.1, np.array([5.0, 17.85, 0.0])).state is S.SENDING  # close, wrong heading
    assert m.step(0.2, np.array([5.0, 17.85, math.pi / 2 + 0.2])).state is S.ARRIVED


# ------------------------------------------------------------------------------------------------
# accompany


def walker_path(t):
    """A worker walking 1.5 s east at 1 m/s, a 90-degree left turn, 2 s north, a 1 s pause, then 2 s
    back south (a reversal)."""
    legs = [(1.5, (1.0, 0.0)), (2.0, (0.0, 1.0)), (1.0, (0.0, 0.0)), (2.0, (0.0, -0.8)), (99.0, (0.0, 0.0))]
    p, tt = np.array([2.0, 5.0]), t
    for dur, v in legs:
        v = np.array(v)
        if tt <= dur:
            return p + v * tt, v
        p, tt = p + v * dur, tt - dur
    return p, np.zeros(2)


def test_accompany_goal_stays_beside_behind_the_worker():
    m = manager()
    pose = np.array([1.0, 3.8, 0.0])  # behind-right of the worker
    t = 0.0
    out = m.step(t, pose, workers((7, *walker_path(0.0))), keys=["ACCOMPANY"])
    assert out.state is S.ACCOMPANYING and out.target_id == 7
    dists = []
    for k in range(90):
        t = k * DT
        p, v = walker_path(t)
        out = m.step(t, pose, workers((3, (20.0, 20.0), (0.0, 0.0)), (7, p, v)))
        assert out.state is S.ACCOMPANYING and out.goal.kind == "accompany"
        off = out.goal.position - p
        dists.append(np.linalg.norm(off))
        assert 0.7 - 1e-9 <= np.linalg.norm(off) <= 1.5 + 1e-9
        if np.linalg.norm(v) > 0.2:
            assert off @ v <= 1e-9, f"goal in front of the walking worker at t={t:.1f}"
            assert np.allclose(out.goal.velocity, v)  # the moving goal's velocity: the worker's track
        pose = drive(pose, out.goal, speed=1.4)
        assert np.linalg.norm(pose[:2] - p) > 0.3  # the ideal robot never runs into the worker
    assert np.median(dists) == pytest.approx(1.0, abs=0.1)


def test_accompany_stationary_worker_goal_on_the_robot_side_and_side_hysteresis():
    m = manager()
    pose = np.array([5.0, 2.0, 0.0])
    w = workers((2, (5.0, 4.0), (0.0, 0.0)))
    out = m.step(0.0, pose, w, keys=["ACCOMPANY"])
    off = out.goal.position - np.array([5.0, 4.0])
    assert np.linalg.norm(off) == pytest.approx(1.0) and off[1] < 0  # between-ish, on the robot's side
    # the worker walks north (+y); the robot is slightly left of the path: goal on the left, behind
    for k in range(1, 30):
        p = np.array([5.0, 4.0 + 0.1 * k])
        out = m.step(k * DT, np.array([4.8, 2.0 + 0.1 * k, 0.0]), workers((2, p, (0.0, 1.0))))
    off = out.goal.position - p
    assert off[0] < -0.5 and off[1] < -0.4  # left (west) and behind (south)
    # robot drifts 0.3 m right of the path: within the hysteresis margin, the side is kept
    out = m.step(3.0, np.array([5.3, p[1] - 0.6, 0.0]), workers((2, p + (0, 0.1), (0.0, 1.0))))
    assert out.goal.position[0] < p[0]
    # 0.6 m right: the side switches (the smoothed goal swings around behind the worker)
    for k in range(31, 60):
        p = np.array([5.0, 4.0 + 0.1 * k])
        out = m.step(k * DT, np.array([5.6, p[1] - 0.6, 0.0]), workers((2, p, (0.0, 1.0))))
        assert (out.goal.position - p) @ np.array([0.0, 1.0]) <= 1e-9
    assert out.goal.position[0] > p[0] + 0.5


def test_accompany_picks_the_nearest_worker_or_the_named_one_and_hands_over():
    m = manager()
    pose = np.array([0.0, 0.0, 0.0])
    w = workers((5, (2.5, 0.0), (0.0, 0.0)), (6, (1.0, 1.0), (0.0, 0.0)), (8, (0.0, -2.9), (0.0, 0.0)))
    assert m.step(0.0, pose, w, keys=["ACCOMPANY"]).target_id == 6
    out = m.step(0.1, pose, w, keys=[KeyPress("ACCOMPANY", worker_id=8)])
    assert out.target_id == 8 and out.transitions == ("ACCOMPANYING -> ACCOMPANYING: ACCOMPANY: worker 8",)
    out = m.step(0.2, pose, w, keys=["ACCOMPANY"])  # hand-over to the nearest (6)
    assert out.target_id == 6
    out = m.step(0.3, pose, w, keys=["ACCOMPANY"])
    assert out.ignored == (("ACCOMPANY", "already accompanying worker 6"),)
    # a coasting track does not count as present
    m2 = manager()
    out = m2.step(0.0, pose, workers((6, (1.0, 1.0), (0.0, 0.0)), coast={6: 0.8}), keys=["ACCOMPANY"])
    assert out.state is S.IDLE and out.ignored


def start_accompany(m):
    pose = np.array([0.0, 0.0, 0.0])
    m.step(0.0, pose, workers((4, (1.0, 0.5), (0.5, 0.0))), keys=["ACCOMPANY"])
    out = m.step(0.1, pose, workers((4, (1.05, 0.5), (0.5, 0.0))))
    assert out.state is S.ACCOMPANYING
    return pose


def test_target_loss_holds_then_reacquires_the_same_id():
    m = manager()
    pose = start_accompany(m)
    out = m.step(0.2, pose, workers((9, (8.0, 8.0), (0.0, 0.0))))
    assert out.state is S.HOLDING and out.goal is None and out.brake
    assert out.transitions == ("ACCOMPANYING -> HOLDING: worker 4 track lost",)
    out = m.step(2.0, pose, workers((9, (8.0, 8.0), (0.0, 0.0))))
    assert out.state is S.HOLDING and "giving up in 3.2 s" in out.status
    out = m.step(2.1, pose, workers((4, (1.6, 0.5), (0.0, 0.0))))
    assert out.state is S.ACCOMPANYING and out.target_id == 4 and out.goal is not None
    assert out.transitions == ("HOLDING -> ACCOMPANYING: worker 4 re-acquired",)


def test_target_loss_reacquires_the_nearest_track_within_the_gate():
    m = manager()
    pose = start_accompany(m)
    m.step(0.2, pose, workers())
    out = m.step(0.5, pose, workers((11, (3.5, 0.5), (0.0, 0.0))))  # 2.45 m from the last position: outside
    assert out.state is S.HOLDING
    out = m.step(0.8, pose, workers((11, (3.5, 0.5), (0.0, 0.0)), (12, (1.7, 0.6), (0.0, 0.0))))
    assert out.state is S.ACCOMPANYING and out.target_id == 12
    assert "re-acquired as worker 12 (was 4)" in out.transitions[0]


def test_target_loss_gives_up_after_the_timeout():
    m = manager(hold_timeout=2.0)
    pose = start_accompany(m)
    far = workers((11, (6.0, 6.0), (0.0, 0.0)))
    assert m.step(0.2, pose, far).state is S.HOLDING
    assert m.step(2.1, pose, far).state is S.HOLDING
    out = m.step(2.2, pose, far)
    assert out.state is S.IDLE and out.goal is None
    assert out.reason == "target lost: worker 4 not re-acquired within 2 s" and out.status == "IDLE: " + out.reason


def test_stale_tracker_or_long_coasting_counts_as_lost():
    m = manager()
    pose = start_accompany(m)
    assert m.step(0.2, pose, workers((4, (1.1, 0.5), (0.5, 0.0)), stale=True)).state is S.HOLDING
    m = manager()
    pose = start_accompany(m)
    assert m.step(0.2, pose, workers((4, (1.1, 0.5), (0.5, 0.0)), coast={4: 0.3})).state is S.ACCOMPANYING
    assert m.step(0.3, pose, workers((4, (1.1, 0.5), (0.5, 0.0)), coast={4: 0.6})).state is S.HOLDING


def test_resume_into_accompany_with_the_target_gone_holds():
    m = manager()
    pose = start_accompany(m)
    m.step(0.2, pose, workers((4, (1.1, 0.5), (0.5, 0.0))), keys=["STOP"])
    out = m.step(5.0, pose, workers(), keys=["RESUME"])
    assert out.state is S.HOLDING and "lost 0.0 s ago" in out.status


# ------------------------------------------------------------------------------------------------
# inputs, config, integration with the tracker


def test_bad_inputs_raise_typed_errors():
    m = manager()
    m.step(1.0, np.zeros(3))
    with pytest.raises(TaskTimeError):
        m.step(0.5, np.zeros(3))
    with pytest.raises(TaskTimeError):
        m.step(float("nan"), np.zeros(3))
    with pytest.raises(TaskInputError):
        m.step(2.0, np.array([0.0, np.inf, 0.0]))
    with pytest.raises(TaskInputError):
        m.step(2.0, np.zeros(2))
    with pytest.raises(TaskInputError):
        m.step(
            2.0,
            np.zeros(3),
            SimpleNamespace(
                ids=np.zeros(2), positions=np.zeros((3, 2)), velocities=np.zeros((2, 2)), mask=np.ones(2, bool)
            ),
        )
    with pytest.raises(TaskInputError):
        SiteConfig(bench=(0.0, np.nan), zones=[])
    with pytest.raises(TaskInputError):
        SiteConfig(bench=(0.0, 0.0), zones=[[1.0, 2.0, 3.0, 4.0]])
    with pytest.raises(TaskConfigError):
        TaskConfig(accompany_min_distance=2.0, accompany_max_distance=1.0)
    with pytest.raises(TaskConfigError):
        TaskConfig(hold_timeout=0.0)


def test_site_config_from_a_layout():
    layout = SimpleNamespace(
        bench_access=np.array([5.0, 15.0]),
        bench_center=np.array([5.0, 16.0]),
        zone_access=np.array([[0.0, 2.5], [5.0, 2.5], [0.0, 0.0]]),
        zone_centers=np.array([[0.0, 1.0], [5.0, 1.0], [0.0, 0.0]]),
        zone_mask=np.array([True, True, False]),
    )
    site = SiteConfig.from_layout(layout)
    assert site.num_zones == 2 and np.allclose(site.bench, [5.0, 15.0, math.pi / 2])
    assert np.allclose(site.zones, [[0.0, 2.5, -math.pi / 2], [5.0, 2.5, -math.pi / 2]])


def test_with_the_real_tracker_output():
    tr = WorkerTracker()
    m = manager()
    pose = np.array([0.0, 0.0, 0.0])
    for k in range(8):
        t = k * DT
        p = np.array([[2.0 + 0.5 * t, 0.5]])
        rel = p - pose[:2]
        out = tr.update([CameraFrame(c, t, pose, rel, [0.9]) for c in (0, 1)])
        res = m.step(t, pose, out, keys=["ACCOMPANY"] if k == 3 else [])
    assert res.state is S.ACCOMPANYING and res.target_id == 1
    assert 0.7 <= np.linalg.norm(res.goal.position - out.positions[0]) <= 1.5
    out = tr.update([], now=0.8)  # cameras silent: stale
    assert m.step(0.8, pose, out).state is S.HOLDING
