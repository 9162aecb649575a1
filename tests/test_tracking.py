"""Tests for export.tracking: cross-camera fusion, Kalman tracks, association, birth / death, input
validation, the assignment, no-JAX import."""

import itertools
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from export.tracking import (
    CameraFrame,
    InvalidDetectionError,
    TimestampError,
    TrackerConfig,
    TrackingConfigError,
    TrackingError,
    UnknownCameraError,
    WorkerTracker,
    fuse_detections,
    gated_assignment,
    linear_assignment,
)

REPO = Path(__file__).resolve().parents[1]
DT = 0.1


def to_robot(pose, world):
    world = np.asarray(world, np.float64).reshape(-1, 2)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = world - np.asarray(pose[:2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def frame(cam, t, pose, world, conf=0.9, noise=0.0, rng=None, radii=None):
    rel = to_robot(pose, world)
    if noise:
        rel = rel + rng.normal(0.0, noise, rel.shape)
    conf = np.broadcast_to(np.asarray(conf, np.float64), (len(rel),))
    return CameraFrame(cam, t, np.asarray(pose, np.float64), rel, conf, radii)


def both(t, pose, world, noise=0.0, rng=None, **kw):
    return [frame(0, t, pose, world, noise=noise, rng=rng, **kw), frame(1, t, pose, world, noise=noise, rng=rng, **kw)]


# ------------------------------------------------------------------------------------------------
# fusion


def test_overlap_duplicates_fuse_into_one_track():
    rng = np.random.default_rng(0)
    tr = WorkerTracker()
    pose = np.array([1.0, 2.0, 0.5])
    worker = np.array([[4.0, 3.5]])
    for k in range(6):
        out = tr.update(both(k * DT, pose, worker, noise=0.05, rng=rng))
    assert tr.num_tracks == 1 and out.count == 1 and out.num_confirmed == 1
    assert out.ids[0] == 1 and np.linalg.norm(out.positions[0] - worker[0]) < 0.1


def test_fusion_is_confidence_weighted_mean_one_detection_per_camera():
    pose = np.array([0.0, 0.0, 0.0])
    a = frame(0, 0.0, pose, [[3.0, 0.0]], conf=0.9)
    b = frame(1, 0.0, pose, [[3.2, 0.0]], conf=0.3)
    (cl,) = fuse_detections([a, b], TrackerConfig())
    assert np.allclose(cl.position, [(0.9 * 3.0 + 0.3 * 3.2) / 1.2, 0.0])
    assert np.isclose(cl.confidence, 1 - 0.1 * 0.7)
    assert sorted(cl.members) == [(0, 0), (1, 0)]
    std = 0.05 + 0.02 * 3.0, 0.05 + 0.02 * 3.2
    assert np.isclose(cl.variance, (0.75 * std[0]) ** 2 + (0.25 * std[1]) ** 2)
    # two detections of the same camera never share a cluster, however close
    same = frame(0, 0.0, pose, [[3.0, 0.0], [3.1, 0.0]])
    assert len(fuse_detections([same], TrackerConfig())) == 2
    # beyond the gate: two clusters
    far = frame(1, 0.0, pose, [[3.7, 0.0]])
    assert len(fuse_detections([a, far], TrackerConfig())) == 2


def test_two_close_workers_seen_by_both_cameras_are_not_chained():
    """The DBSCAN pitfall: two workers 0.32 m apart, both cameras see both; four detections must
    become two clusters of one detection per camera, not one chained cluster."""
    pose = np.zeros(3)
    w = np.array([[3.0, 0.0], [3.0, 0.32]])
    a = frame(0, 0.0, pose, w + [[0.03, -0.02], [0.0, 0.03]])
    b = frame(1, 0.0, pose, w + [[-0.02, 0.04], [0.02, -0.03]])
    clusters = fuse_detections([a, b], TrackerConfig())
    assert len(clusters) == 2
    for cl in clusters:
        assert sorted(c for c, _ in cl.members) == [0, 1]
    got = sorted(cl.position[1] for cl in clusters)
    assert abs(got[0] - 0.0) < 0.05 and abs(got[1] - 0.32) < 0.05


def test_ego_motion_uses_each_frames_robot_pose():
    """Each camera's detections are placed with its own stamp's pose: a rotating, moving robot sees
    a still worker as one still track."""
    tr = WorkerTracker()
    worker = np.array([[5.0, 1.0]])
    for k in range(10):
        t = k * DT
        pa = np.array([0.3 * t, 0.1 * t, 0.4 * t])
        pb = np.array([0.3 * (t + 0.02), 0.1 * (t + 0.02), 0.4 * (t + 0.02)])
        out = tr.update([frame(0, t, pa, worker), frame(1, t + 0.02, pb, worker)], now=t + 0.02)
    assert out.count == 1 and np.allclose(out.positions[0], worker[0], atol=1e-6)
    assert np.linalg.norm(out.velocities[0]) < 1e-6
    pos_r, _ = out.in_robot_frame()
    assert np.allclose(pos_r[0], to_robot(pb, worker)[0], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Kalman filter


def walk(seed, speed=1.0, steps=21, noise=0.05):
    rng = np.random.default_rng(seed)
    tr = WorkerTracker()
    v = speed * np.array([0.8, 0.6])
    p0 = np.array([3.0, -1.0])
    outs = []
    for k in range(steps):
        t = k * DT
        pose = np.array([0.3 * t, 0.0, 0.05 * t])  # the robot drives and turns too
        outs.append(tr.update(both(t, pose, p0 + v * t, noise=noise, rng=rng)))
    return outs, v


def test_walking_worker_velocity_converges_within_0p1_after_2s():
    """1 m/s walker, both cameras with 5 cm noise each, 10 Hz, robot driving and turning: at t = 2 s
    the velocity error is below 0.1 m/s in >= 90 % of 40 seeded runs (mean < 0.07). The default
    q = 0.25 m^2/s^3 trades this against stop-and-go agility (next test)."""
    errors = []
    for seed in range(40):
        outs, v = walk(seed)
        out = outs[20]
        assert out.count == 1 and out.velocity_valid[0]
        errors.append(np.linalg.norm(out.velocities[0] - v))
    errors = np.array(errors)
    assert errors.mean() < 0.07 and (errors < 0.1).mean() >= 0.9, errors


def test_velocity_follows_a_stop_within_a_second():
    rng = np.random.default_rng(1)
    tr = WorkerTracker()
    p = np.array([3.0, -1.0])
    for k in range(61):
        t = k * DT
        if 0 < k <= 30:
            p = p + np.array([DT, 0.0])  # walks at 1 m/s for 3 s, then stands still
        out = tr.update(both(t, np.zeros(3), p, noise=0.05, rng=rng))
        if k == 30:
            assert abs(out.velocities[0, 0] - 1.0) < 0.15
        if k == 40:  # 1 s after stopping
            assert np.linalg.norm(out.velocities[0]) < 0.2
    assert np.linalg.norm(out.velocities[0]) < 0.1


def test_velocity_reported_only_after_min_velocity_age():
    outs, v = walk(0, steps=8)
    assert outs[2].count == 1  # confirmed at the third hit
    assert not outs[2].velocity_valid[0] and np.all(outs[2].velocities[0] == 0)
    assert outs[5].velocity_valid[0] and np.linalg.norm(outs[5].velocities[0]) > 0.3


def test_output_is_extrapolated_to_now():
    tr = WorkerTracker(TrackerConfig(min_velocity_age=0.0))
    v = np.array([1.0, 0.0])
    for k in range(20):
        out = tr.update(both(k * DT, np.zeros(3), [[2.0 + k * DT, 0.0]]))
    ahead = tr.update([], now=1.9 + 0.3)
    assert ahead.stale and ahead.count == 1
    assert np.allclose(ahead.positions[0], out.positions[0] + 0.3 * out.velocities[0], atol=1e-9)
    assert np.allclose(out.velocities[0], v, atol=1e-3)


def run_two_walkers(p_a, v_a, p_b, v_b, steps, noise=0.03, seed=0):
    rng = np.random.default_rng(seed)
    tr = WorkerTracker()
    pose = np.array([-3.0, 0.3, 0.0])
    history = []
    for k in range(steps):
        t = k * DT
        w = np.array([p_a + v_a * t, p_b + v_b * t])
        out = tr.update(both(t, pose, w, noise=noise, rng=rng))
        if out.count == 2:
            ids = {}
            for j in range(2):
                d = np.linalg.norm(w - out.positions[j], axis=1)
                ids[int(np.argmin(d))] = int(out.ids[j])
            history.append(ids)
    return history


@pytest.mark.parametrize("geometry", ["passing_lanes", "x_crossing"])
def test_crossing_workers_keep_their_ids(geometry):
    if geometry == "passing_lanes":  # opposite directions on lanes 0.6 m apart
        args = (np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([6.0, 0.6]), np.array([-1.0, 0.0]))
    else:  # paths cross at (3, 0); A passes 0.5 s before B
        d_a, d_b = np.array([math.cos(0.5), math.sin(0.5)]), np.array([math.cos(-0.5), math.sin(-0.5)])
        args = (np.array([3.0, 0.0]) - 3.0 * d_a, d_a, np.array([3.0, 0.0]) - 3.5 * d_b, d_b)
    history = run_two_walkers(*args, steps=60)
    assert len(history) > 50
    first = history[0]
    assert len(set(first.values())) == 2
    assert all(h == first for h in history), "an id switched between the workers"


def test_gating_rejects_far_detection():
    tr = WorkerTracker()
    for k in range(4):
        tr.update(both(k * DT, np.zeros(3), [[3.0, 0.0]]))
    out = tr.update(both(0.4, np.zeros(3), [[5.0, 0.0]]))  # 2 m jump: gated, a new tentative track
    assert out.count == 1 and out.ids[0] == 1 and out.coasting[0]
    assert tr.num_tracks == 2


# ------------------------------------------------------------------------------------------------
# birth and death


def test_birth_needs_m_hits_within_n_cycles():
    cfg = TrackerConfig(confirm_hits=3, confirm_window=5)
    w = [[3.0, 0.0]]
    tr = WorkerTracker(cfg)
    assert tr.update(both(0.0, np.zeros(3), w)).count == 0
    assert tr.update(both(0.1, np.zeros(3), w)).count == 0
    assert tr.update(both(0.2, np.zeros(3), w)).count == 1  # third hit
    # hits on cycles 1, 3, 5 (two misses = N - M): confirmed on the fifth
    tr = WorkerTracker(cfg)
    seen = [True, False, True, False, True]
    counts = [tr.update(both(k * DT, np.zeros(3), w if s else np.zeros((0, 2)))).count for k, s in enumerate(seen)]
    assert counts == [0, 0, 0, 0, 1]
    # three misses before the third hit: the tentative track is gone, the next hit starts a new one
    tr = WorkerTracker(cfg)
    for k, s in enumerate([True, True, False, False, False]):
        tr.update(both(k * DT, np.zeros(3), w if s else np.zeros((0, 2))))
    assert tr.num_tracks == 0
    out = tr.update(both(0.5, np.zeros(3), w))
    assert tr.tracks()[0]["id"] == 2 and out.count == 0


def test_low_confidence_cannot_give_birth_but_keeps_a_track():
    tr = WorkerTracker()
    w = [[3.0, 0.0]]
    for k in range(3):
        tr.update([frame(0, k * DT, np.zeros(3), w, conf=0.4)])
    assert tr.num_tracks == 0  # 0.4 < birth_confidence 0.5
    for k in range(3, 6):
        tr.update([frame(0, k * DT, np.zeros(3), w, conf=0.9)])
    for k in range(6, 30):
        out = tr.update([frame(0, k * DT, np.zeros(3), w, conf=0.4)])  # >= min_confidence: still updates
    assert out.count == 1 and not out.coasting[0]
    for k in range(30, 32):
        out = tr.update([frame(0, k * DT, np.zeros(3), w, conf=0.1)])  # below min_confidence: a miss
    assert out.coasting[0]


def test_death_after_k_misses_then_a_new_id():
    cfg = TrackerConfig(max_misses=5, max_coast_time=100.0)
    tr = WorkerTracker(cfg)
    w = [[3.0, 0.0]]
    for k in range(5):
        tr.update(both(k * DT, np.zeros(3), w))
    empty = np.zeros((0, 2))
    for k in range(5, 9):  # four misses: still output, coasting
        out = tr.update(both(k * DT, np.zeros(3), empty))
        assert out.count == 1 and out.coasting[0]
    assert out.time_since_update[0] == pytest.approx(0.4)
    out = tr.update(both(0.9, np.zeros(3), empty))  # fifth miss
    assert out.count == 0 and tr.num_tracks == 0
    for k in range(10, 13):
        out = tr.update(both(k * DT, np.zeros(3), w))
    assert out.ids[0] == 2  # ids are never reused


def test_death_after_max_coast_time_and_stale_cycles():
    tr = WorkerTracker(TrackerConfig(max_coast_time=1.0))
    for k in range(4):
        tr.update(both(k * DT, np.zeros(3), [[3.0, 0.0]]))
    out = tr.update([], now=1.2)  # no frame: coasting, no miss counted
    assert out.stale and out.count == 1 and tr.tracks()[0]["misses"] == 0
    out = tr.update([], now=1.31)
    assert out.stale and out.count == 0
    with pytest.raises(TimestampError):
        tr.update([])  # no frames and no `now`


def test_false_positives_that_appear_once_never_confirm():
    """Two high-confidence false positives per cycle, each at a spot used only once (spots on a 2 m
    grid, shuffled, so no two lie within the 1.5 m association cap), next to a real worker."""
    rng = np.random.default_rng(3)
    gx, gy = np.meshgrid(np.arange(12) * 2.0 + 4.0, np.arange(10) * 2.0 - 9.0)
    spots = rng.permutation(np.stack([gx.ravel(), gy.ravel()], axis=1))
    tr = WorkerTracker()
    confirmed_ids = set()
    for k in range(60):
        t = k * DT
        fp = spots[2 * k : 2 * k + 2]
        real = np.array([[2.0, 0.0]])
        frames = [
            frame(0, t, np.zeros(3), np.vstack([real, fp[:1]]), conf=[0.9, 0.95], noise=0.03, rng=rng),
            frame(1, t, np.zeros(3), np.vstack([real, fp[1:]]), conf=[0.9, 0.95], noise=0.03, rng=rng),
        ]
        out = tr.update(frames)
        confirmed_ids |= set(out.ids[out.mask].tolist())
    assert confirmed_ids == {1}
    assert tr.num_tracks <= 1 + 2 * 3  # tentative false tracks die after N - M + 1 = 3 misses


def test_padding_order_and_truncation():
    cfg = TrackerConfig(max_workers=3)
    tr = WorkerTracker(cfg)
    w = np.array([[6.0, 0.0], [2.0, 1.0], [4.0, -3.0], [3.0, 0.0], [8.0, 2.0]])
    pose = np.array([0.0, 0.0, 0.0])
    for k in range(3):
        out = tr.update(both(k * DT, pose, w, radii=np.full(5, 0.4)))
    assert out.num_confirmed == 5 and out.num_dropped == 2 and out.mask.tolist() == [True] * 3
    d = np.linalg.norm(w, axis=1)
    assert np.allclose(out.positions, w[np.argsort(d)[:3]])
    assert np.allclose(out.radii, 0.4)
    tr2 = WorkerTracker(TrackerConfig(max_workers=8))
    for k in range(3):
        out2 = tr2.update(both(k * DT, pose, w[:2]))
    assert out2.mask.tolist() == [True, True] + [False] * 6
    assert np.all(out2.positions[2:] == 0) and np.all(out2.ids[2:] == -1)
    assert np.allclose(out2.radii[:2], 0.3)  # default radius, no estimates
    assert out2.positions.shape == (8, 2) and out2.velocities.shape == (8, 2)
    with pytest.raises(ValueError):
        out2.positions[0, 0] = 1.0  # outputs are read-only
    d = out2.planner_workers()
    assert d["positions"].shape == (2, 2) and d["velocities"].shape == (2, 2) and d["radii"].shape == (2,)
    assert d["stamp"] == pytest.approx(0.2)


def test_radius_estimates_are_fused_and_smoothed():
    tr = WorkerTracker()
    for k in range(3):
        out = tr.update(
            [
                frame(0, k * DT, np.zeros(3), [[3.0, 0.0]], radii=[0.4]),
                frame(1, k * DT, np.zeros(3), [[3.0, 0.0]], radii=[0.6]),
            ]
        )
    assert out.radii[0] == pytest.approx(0.5)
    out = tr.update([frame(0, 0.3, np.zeros(3), [[3.0, 0.0]], radii=[1.0])])
    assert out.radii[0] == pytest.approx(0.7 * 0.5 + 0.3 * 1.0)


# ------------------------------------------------------------------------------------------------
# validation


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(positions=[[np.nan, 1.0]]), "non-finite position"),
        (dict(positions=[[np.inf, 1.0]]), "non-finite position"),
        (dict(positions=[[1.0, 2.0, 3.0]]), "shape"),
        (dict(positions=[1.0, 2.0]), "shape"),
        (dict(confidences=[-0.1]), r"\[0, 1\]"),
        (dict(confidences=[1.5]), r"\[0, 1\]"),
        (dict(confidences=[np.nan]), "non-finite confidence"),
        (dict(confidences=[0.5, 0.5]), "shape"),
        (dict(radii=[-0.3]), "radii must be > 0"),
        (dict(radii=[np.nan]), "non-finite radius"),
        (dict(robot_pose=[0.0, 0.0]), "robot_pose"),
        (dict(robot_pose=[0.0, np.nan, 0.0]), "robot_pose"),
    ],
)
def test_malformed_detections_raise_typed_errors(kw, match):
    args = dict(camera_id=0, stamp=0.0, robot_pose=[0.0, 0.0, 0.0], positions=[[1.0, 2.0]], confidences=[0.9])
    args.update(kw)
    with pytest.raises(InvalidDetectionError, match=match):
        CameraFrame(**args)
    assert issubclass(InvalidDetectionError, TrackingError) and issubclass(TrackingError, ValueError)


def test_bad_stamps_and_cameras_raise_and_leave_state_unchanged():
    tr = WorkerTracker()
    w = [[3.0, 0.0]]
    for k in range(3):
        tr.update(both(k * DT, np.zeros(3), w))
    before = tr.tracks()
    with pytest.raises(TimestampError, match="backwards"):
        tr.update([frame(0, 0.1, np.zeros(3), w)], now=0.3)  # camera 0 went back in time
    with pytest.raises(TimestampError, match="now went backwards"):
        tr.update([], now=0.1)
    with pytest.raises(TimestampError, match="future"):
        tr.update([frame(0, 1.0, np.zeros(3), w)], now=0.3)
    with pytest.raises(TimestampError):
        CameraFrame(0, float("nan"), np.zeros(3), np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(UnknownCameraError, match="unknown camera"):
        tr.update([frame(7, 0.3, np.zeros(3), w)])
    with pytest.raises(UnknownCameraError, match="twice"):
        tr.update([frame(0, 0.3, np.zeros(3), w), frame(0, 0.3, np.zeros(3), w)])
    with pytest.raises(InvalidDetectionError, match="max_detections_per_camera"):
        tr.update([frame(0, 0.3, np.zeros(3), np.zeros((65, 2)) + [3, 0])])
    with pytest.raises(InvalidDetectionError, match="CameraFrame"):
        tr.update([{"camera_id": 0}])
    after = tr.tracks()
    assert [(a["id"], a["hits"]) for a in after] == [(b["id"], b["hits"]) for b in before]
    out = tr.update(both(0.3, np.zeros(3), w))
    assert out.count == 1 and out.ids[0] == 1 and not out.stale


def test_stale_and_repeated_frames_are_dropped_with_reasons():
    tr = WorkerTracker()
    w = [[3.0, 0.0]]
    for k in range(3):
        tr.update(both(k * DT, np.zeros(3), w))
    # camera 1 repeats its last frame, camera 0 delivers a frame 0.6 s old: both dropped
    out = tr.update([frame(0, 0.25, np.zeros(3), w), frame(1, 0.2, np.zeros(3), w)], now=0.85)
    assert out.stale and len(out.dropped_frames) == 2
    reasons = dict(out.dropped_frames)
    assert "stale" in reasons[0] and "repeated" in reasons[1]
    assert out.count == 1 and tr.tracks()[0]["misses"] == 0  # coasting, no miss counted
    out = tr.update([frame(0, 0.9, np.zeros(3), w), frame(1, 0.9, np.zeros(3), w)])
    assert not out.stale and not out.coasting[0]


def test_config_validation():
    with pytest.raises(TrackingConfigError):
        TrackerConfig(confirm_hits=6, confirm_window=5)
    with pytest.raises(TrackingConfigError):
        TrackerConfig(process_noise=-1.0)
    with pytest.raises(TrackingConfigError):
        TrackerConfig(birth_confidence=0.1, min_confidence=0.3)
    with pytest.raises(TrackingConfigError):
        TrackerConfig(camera_ids=(0, 0))
    with pytest.raises(TrackingConfigError):
        TrackerConfig(max_workers=0)


# ------------------------------------------------------------------------------------------------
# assignment


def brute_force(cost):
    n, m = cost.shape
    if n <= m:
        best = min(itertools.permutations(range(m), n), key=lambda p: cost[np.arange(n), list(p)].sum())
        return cost[np.arange(n), list(best)].sum()
    return brute_force(cost.T)


def test_linear_assignment_matches_brute_force():
    rng = np.random.default_rng(0)
    for trial in range(300):
        n, m = rng.integers(1, 7, size=2)
        cost = rng.normal(size=(n, m)) * rng.choice([0.1, 1.0, 100.0])
        if trial % 5 == 0:
            cost = np.round(cost)  # ties
        rows, cols = linear_assignment(cost)
        assert len(rows) == min(n, m) and len(set(rows)) == len(rows) and len(set(cols)) == len(cols)
        assert np.all(np.diff(rows) > 0)
        assert cost[rows, cols].sum() == pytest.approx(brute_force(cost), abs=1e-9)
    assert linear_assignment(np.zeros((0, 3)))[0].size == 0
    with pytest.raises(ValueError):
        linear_assignment(np.array([[np.inf]]))  # infeasible (gated entries get a large constant instead)
    with pytest.raises(ValueError):
        linear_assignment(np.zeros(3))


def test_gated_assignment_prefers_more_admissible_matches_and_drops_gated():
    cost = np.array([[1.0, 2.0], [1.5, 100.0]])
    ok = np.array([[True, True], [True, False]])
    matches, un_r, un_c = gated_assignment(cost, ok)
    assert sorted(map(tuple, matches.tolist())) == [(0, 1), (1, 0)]
    ok = np.array([[True, False], [False, False]])
    matches, un_r, un_c = gated_assignment(cost, ok)
    assert matches.tolist() == [[0, 0]] and un_r.tolist() == [1] and un_c.tolist() == [1]


# ------------------------------------------------------------------------------------------------
# no JAX


def test_imports_and_runs_without_jax():
    code = textwrap.dedent("""
        import sys, importlib.abc
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] in ('jax', 'jaxlib', 'flax'):
                    raise ImportError('blocked ' + name)
        sys.meta_path.insert(0, Block())
        import numpy as np
        from export import tracking, tasks
        tr = tracking.WorkerTracker()
        for k in range(5):
            f = [tracking.CameraFrame(c, k * 0.1, np.zeros(3), [[2.0, 0.0], [3.0, 1.0]], [0.9, 0.9]) for c in (0, 1)]
            out = tr.update(f)
        assert out.count == 2
        m = tasks.TaskManager(tasks.SiteConfig(bench=(10.0, 0.0, 0.0), zones=[(0.0, 0.0)]))
        assert m.step(0.0, np.zeros(3), out, keys=['ACCOMPANY']).state.value == 'ACCOMPANYING'
        assert not any(n.split('.')[0] in ('jax', 'jaxlib', 'flax') for n in sys.modules)
        print('ok')
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
