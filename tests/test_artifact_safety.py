"""The artifact as one checked, signed unit (issue 41): the manifest schema (types, ranges, cross-field rules, size
bounds), the manifest's own digest, files inside the artifact only, the export-side refusals (non-finite
parameters, a manifest outside the schema) and the default worker check; a seeded fuzz of the loader."""

from __future__ import annotations

import copy
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from export.errors import ArtifactError, InvalidInput
from export.manifest import MANIFEST, seal
from export.runtime import load_artifact
from tests.export_helpers import MAX_WORKERS, make_artifact

SETS = ("holonomic81", "husky_lattice")


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    """``{set: (artifact dir, manifest)}`` of small exported artifacts (random SARL weights)."""
    root = tmp_path_factory.mktemp("safety")
    out = {}
    for name in SETS:
        path = make_artifact(root / name, name, "sarl", seed=2)[-1]
        out[name] = (path, json.loads((path / MANIFEST).read_text()))
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``make_artifact``'s outputs for a husky-lattice run whose planner parameters have the worker check off."""
    return make_artifact(
        tmp_path_factory.mktemp("nocheck") / "run", "husky_lattice", plan_params={"clutter_margin": 0.1}
    )


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _write(path: Path, manifest: dict, sealed: bool = True) -> Path:
    """Write ``manifest`` into the artifact ``path``, re-sealed unless ``sealed`` is ``False`` (a NaN cannot be)."""
    (path / MANIFEST).write_text(json.dumps(seal(manifest) if sealed else manifest))
    return path


def _set(manifest: dict, dotted: str, value) -> dict:
    *parents, leaf = dotted.split(".")
    section = manifest
    for key in parents:
        section = section[key]
    if value is _DELETE:
        del section[leaf]
    else:
        section[leaf] = value
    return manifest


_DELETE = object()

# every case the fuzzing pass of issue 41 loaded silently or crashed on; each re-sealed, so the schema refuses it
ISSUE_CASES = [
    ("limits.max_robot_age", 1e9, "limits.max_robot_age must be finite and > 0 and <= 2"),
    ("kinematic_limits.max_omega", -1, "kinematic_limits.max_omega must be finite and > 0"),
    ("robot.radius", -0.3, "robot.radius must be finite and > 0"),
    ("kinematic_limits.max_speed", 100, "kinematic_limits.max_speed must be finite and > 0 and <= 5"),
    ("kinematic_limits.max_accel", -1.0, "kinematic_limits.max_accel must be finite and > 0"),
    ("kinematic_limits.max_brake", -1.0, "kinematic_limits.max_brake must be finite and > 0"),
    ("kinematic_limits.min_speed", 1.5, r"min_speed 1.5 must lie within \[-max_speed, max_speed\]"),
    ("gamma", 5, "gamma must be finite and > 0 and <= 1"),
    ("planner_params.worker_margin", -0.1, "planner_params.worker_margin must be finite and >= 0"),
    ("planner_params.clutter_margin", -0.1, "planner_params.clutter_margin must be finite and >= 0"),
    ("candidates.speed_samples", 2.7, "candidates.speed_samples must be an integer, got 2.7"),
    ("candidates.num_candidates", 80, "candidates.num_candidates 80 is not the 81 the counts give"),
    ("candidates.brake_index", 3, "candidates.brake_index must be 0"),
    ("planner_params.brake_horizon", 0, "planner_params.brake_horizon must be finite and >= 0.01"),
    ("network.name", "cadrl", "network.config.mlp_dims of cadrl must be a list"),
    ("candidates", [], "manifest key 'candidates' must be an object"),
    ("candidates.rotation_samples", 10**9, "candidates.rotation_samples must be an integer >= 1 and <= 256"),
    ("dwa.horizon_samples", 10**7, "dwa.horizon_samples must be an integer >= 1 and <= 256"),
    ("robot.v_pref", 1.5, "robot.v_pref 1.5 exceeds kinematic_limits.max_speed 1"),
    ("limits.max_workers", 10**6, "limits.max_workers must be an integer >= 1 and <= 64"),
    ("features.kinematics", "unicycle", "features.kinematics 'unicycle' does not fit kinematics 'holonomic'"),
    ("worker_check.enabled", False, "worker_check.enabled is false but planner_params.worker_horizon is 1"),
    ("network.param_count", 5, "network.param_count 5 is not the 96502 the tensors hold"),
    ("kinematic_limits.max_speedd", 1.0, r"unknown key\(s\) \['max_speedd'\]"),
]


@pytest.mark.parametrize("field,value,match", ISSUE_CASES, ids=[c[0] + "=" + repr(c[1])[:12] for c in ISSUE_CASES])
def test_out_of_range_or_inconsistent_manifests_are_refused(bases, tmp_path, field, value, match):
    path, manifest = bases["holonomic81"]
    bad = _write(_copy(path, tmp_path / "a"), _set(copy.deepcopy(manifest), field, value))
    with pytest.raises(ArtifactError, match=match):
        load_artifact(bad)


def test_non_finite_and_malformed_json_is_refused(bases, tmp_path):
    path, manifest = bases["husky_lattice"]
    art = _copy(path, tmp_path / "a")
    for field in ("limits.max_robot_age", "kinematic_limits.max_speed", "training.note"):
        _write(art, _set(copy.deepcopy(manifest), field, math.nan), sealed=False)
        with pytest.raises(ArtifactError, match=rf"{field} must be finite, got nan"):
            load_artifact(art)
    text = json.dumps(manifest)
    for bad, match in (
        (text.replace('"max_speed": 1.0', '"max_speed": 1e999'), "kinematic_limits.max_speed must be finite"),
        (text.replace('"max_speed": 1.0', '"max_speed": 1.0, "max_speed": 9.0'), "duplicate key 'max_speed'"),
        (text.replace('"training": {}', '"training": ' + "[" * 40 + "]" * 40), "nested deeper than 32"),
        (text.replace('"training": {}', '"training": ' + "[" * 100_000 + "]" * 100_000), "not valid JSON"),
        (text.replace('"max_workers": 5', '"max_workers": 1' + "0" * 5000), "not valid JSON"),
        (text + " " * (4 << 20), "larger than its bound"),
        ("[1, 2]", "not a JSON object"),
    ):
        (art / MANIFEST).write_text(bad)
        with pytest.raises(ArtifactError, match=match):
            load_artifact(art)


def test_the_manifest_digest_is_required_and_verified(bases, tmp_path):
    path, manifest = bases["husky_lattice"]
    art = _copy(path, tmp_path / "a")
    edited = _set(copy.deepcopy(manifest), "kinematic_limits.max_omega", 0.9)
    _write(art, edited, sealed=False)  # in range, but not what was exported
    with pytest.raises(ArtifactError, match="does not match its integrity.manifest_sha256.*tampered"):
        load_artifact(art)
    assert load_artifact(art, verify_checksum=False).config.limits["max_omega"] == np.float32(0.9)
    _write(art, edited)  # a deliberate edit, re-sealed
    assert load_artifact(art).config.limits["max_omega"] == np.float32(0.9)
    # provenance the runtime never reads is covered too: the artifact is one unit
    _write(art, _set(copy.deepcopy(manifest), "training.note", "edited"), sealed=False)
    with pytest.raises(ArtifactError, match="does not match its integrity.manifest_sha256"):
        load_artifact(art)
    unsealed = copy.deepcopy(manifest)
    del unsealed["integrity"]
    _write(art, unsealed, sealed=False)
    with pytest.raises(ArtifactError, match=r"missing required key\(s\) \['integrity'\].*re-export"):
        load_artifact(art)
    _write(art, _set(copy.deepcopy(manifest), "integrity.covers", ["manifest.json"]), sealed=False)
    with pytest.raises(ArtifactError, match="integrity.covers"):
        load_artifact(art)
    assert manifest["integrity"]["covers"] == ["manifest.json", "weights.safetensors"]


def test_files_outside_the_artifact_are_not_followed(bases, tmp_path):
    path, manifest = bases["husky_lattice"]
    art = _copy(path, tmp_path / "a")
    elsewhere = tmp_path / "elsewhere.safetensors"
    (art / "weights.safetensors").rename(elsewhere)
    (art / "weights.safetensors").symlink_to(elsewhere)
    with pytest.raises(ArtifactError, match=r"weights file 'weights.safetensors' is missing or outside .*resolves to"):
        load_artifact(art)
    (art / "weights.safetensors").unlink()
    (art / "inside.safetensors").write_bytes(elsewhere.read_bytes())
    (art / "weights.safetensors").symlink_to(art / "inside.safetensors")  # a link inside the artifact is fine
    assert load_artifact(art).num_candidates == 81
    outside = tmp_path / "manifest_elsewhere.json"
    (art / MANIFEST).rename(outside)
    (art / MANIFEST).symlink_to(outside)
    with pytest.raises(ArtifactError, match="manifest file 'manifest.json' is missing or outside"):
        load_artifact(art)
    (art / MANIFEST).unlink()  # (writing through the link would edit the outside file)
    for name in ("/etc/passwd", "../elsewhere.safetensors", "manifest.json", ""):
        _write(art, _set(copy.deepcopy(manifest), "weights.file", name))
        with pytest.raises(ArtifactError, match="weights.file"):
            load_artifact(art)


def test_oversized_weights_are_refused(bases, tmp_path, monkeypatch):
    from export import loading

    path, _ = bases["husky_lattice"]
    monkeypatch.setattr(loading, "MAX_FILE_BYTES", 1000)
    with pytest.raises(ArtifactError, match="weights is larger than its bound of 1000 bytes"):
        load_artifact(path)


def test_export_refuses_non_finite_parameters_and_bad_manifests(exported, tmp_path):
    from export.artifact import write_artifact

    planner, pp, ep, params, _ = exported
    broken = copy.deepcopy(params)
    broken["params"]["mlp3"]["dense_0"]["bias"] = np.full_like(broken["params"]["mlp3"]["dense_0"]["bias"], np.nan)
    args = dict(network_name="sarl", planner=planner, env_params=ep, max_workers=MAX_WORKERS)
    with pytest.raises(
        ArtifactError, match=r"refusing to export run 7: 1 parameter tensor\(s\) hold NaN .*mlp3/dense_0"
    ):
        write_artifact(tmp_path / "nan", plan_params=pp, net_params=broken, source="run 7", **args)
    assert not (tmp_path / "nan").exists()
    # a diverged metric in the provenance is recorded as null: the manifest stays strict JSON
    ok = write_artifact(tmp_path / "ok", plan_params=pp, net_params=params, training={"loss": [math.nan, 1.0]}, **args)
    assert "NaN" not in (ok / MANIFEST).read_text()
    assert load_artifact(ok).manifest["training"] == {"loss": [None, 1.0]}
    with pytest.raises(ArtifactError, match="the exported manifest: planner_params.worker_margin must be finite"):
        write_artifact(
            tmp_path / "wide", plan_params=pp.replace(worker_horizon=1.0, worker_margin=5.0), net_params=params, **args
        )
    assert not (tmp_path / "wide").exists()


def test_exports_carry_a_working_worker_check_unless_opted_out(exported, tmp_path):
    """The quickstart's planner parameters (``worker_horizon`` 0) exported with the DWA defaults' check (on by
    default, recorded in the manifest), which refuses candidates that close on a walking worker."""
    from envs.dwa import DWA_DEFAULTS
    from export.artifact import write_artifact

    planner, pp, ep, params, default = exported
    assert float(pp.worker_horizon) == 0.0  # the run itself had the check off
    manifest = json.loads((default / MANIFEST).read_text())
    assert manifest["planner_params"]["worker_horizon"] == DWA_DEFAULTS["worker_horizon"]
    assert manifest["planner_params"]["worker_margin"] == pytest.approx(DWA_DEFAULTS["worker_margin"])
    assert manifest["worker_check"]["enabled"] and "DWA_DEFAULTS" in manifest["worker_check"]["source"]
    args = dict(network_name="sarl", planner=planner, env_params=ep, net_params=params, max_workers=MAX_WORKERS)
    off = write_artifact(tmp_path / "off", plan_params=pp, worker_check=False, **args)
    off_manifest = json.loads((off / MANIFEST).read_text())
    assert off_manifest["planner_params"]["worker_horizon"] == 0.0
    assert off_manifest["worker_check"] == {
        "enabled": False,
        "source": "turned off by the exporter's caller (worker_check=False)",
    }
    own = write_artifact(tmp_path / "own", plan_params=pp.replace(worker_horizon=2.0, worker_margin=0.1), **args)
    own_manifest = json.loads((own / MANIFEST).read_text())
    assert own_manifest["planner_params"]["worker_horizon"] == 2.0 and own_manifest["worker_check"]["enabled"]
    robot = dict(position=(0.0, 0.0), goal=(5.0, 0.0), heading=0.0, speed=0.6, omega=0.0, velocity=(0.6, 0.0))
    workers = dict(positions=[[1.6, 0.0]], velocities=[[-0.8, 0.0]], radii=[0.3])
    checked = load_artifact(default).plan(robot, workers)
    unchecked = load_artifact(off).plan(robot, workers)
    assert checked.admissible_count < unchecked.admissible_count


# ------------------------------------------------------------------ the loader fuzz

POOL = (math.nan, math.inf, -math.inf, 1e9, -1e9, 1e300, 0, -1, 0.5, 2.7, 3.0, True, None, "x", [], {}, 10**30)


def _leaves(value, path=()):
    """Every path of ``value`` (sections and leaves; ``training`` and ``integrity`` as whole objects)."""
    yield path
    if isinstance(value, dict) and path[:1] not in (("training",), ("integrity",)):
        for key, item in value.items():
            yield from _leaves(item, path + (key,))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _leaves(item, path + (i,))


def _mutant(rng: np.random.Generator, original):
    """A replacement for ``original``: a hostile value, a scaled or shifted one (often still valid), or a swap."""
    kind = rng.integers(5)
    if kind == 0:
        return POOL[rng.integers(len(POOL))]
    if isinstance(original, bool) or not isinstance(original, (int, float)):
        return [POOL[rng.integers(len(POOL))], 1, "unicycle", "lattice", "cadrl", "lm_sarl", [1]][rng.integers(7)]
    if kind == 1:
        return type(original)(original * rng.choice([-1, 0, 2, 10, 1e6]))
    if kind == 2:
        return int(original) + int(rng.integers(-3, 4)) if isinstance(original, int) else original + rng.normal()
    return float(original) * float(rng.uniform(0.5, 1.5)) if isinstance(original, float) else int(rng.integers(-2, 300))


def _mutate(rng: np.random.Generator, manifest: dict) -> tuple[dict, bool, str]:
    """``(mutated copy, seal it, description)``: one to three edits of random paths (replace, delete, add)."""
    out = copy.deepcopy(manifest)
    touched = []
    for _ in range(int(rng.integers(1, 4))):
        paths = [p for p in _leaves(out) if p]
        path = paths[rng.integers(len(paths))]
        parent = out
        for key in path[:-1]:
            parent = parent[key]
        action = rng.random()
        if action < 0.1 and isinstance(parent, dict):
            del parent[path[-1]]
        elif action < 0.15 and isinstance(parent, dict):
            parent["unexpected"] = 1
        else:
            parent[path[-1]] = _mutant(rng, parent[path[-1]])
        touched.append(".".join(map(str, path)))
    return out, rng.random() < 0.9 and not any(t.startswith("integrity") for t in touched), ", ".join(touched)


def _plausible(rt, manifest) -> None:
    """Independent bounds every loaded runtime must respect (the issue's unsafe values fail one of them)."""
    c, lim, p = rt.config, rt.config.limits, rt.config.planner
    values = [*lim.values(), *p.values(), *c.reward.values(), c.time_step, c.robot_radius, c.robot_v_pref]
    assert all(np.isfinite(v) for v in values)
    assert 0 < lim["max_speed"] <= 5 and 0 < lim["max_omega"] <= 10 and 0 < lim["max_alpha"] <= 50
    assert 0 < lim["max_accel"] <= 20 and 0 < lim["max_brake"] <= 20
    assert -lim["max_speed"] <= lim["min_speed"] <= lim["max_speed"]
    assert 0 < c.robot_radius <= 3 and 0 < c.robot_v_pref <= lim["max_speed"] * (1 + 1e-6)
    assert 0.01 <= c.time_step <= 2 and 0 < p["gamma"] <= 1 and 0.01 <= p["brake_horizon"] <= 20
    assert 0 <= p["clutter_margin"] <= 2 and 0 <= p["worker_margin"] <= 2
    assert p["worker_horizon"] == 0 or 0.01 <= p["worker_horizon"] <= 10
    assert manifest["worker_check"]["enabled"] == (p["worker_horizon"] > 0)
    assert 0 < c.max_robot_age <= 2 and 0 < c.max_workers_age <= 2 and 1 <= c.max_workers <= 64
    assert 0 <= c.moving_goal_lead <= 10 and c.reward["collision_penalty"] <= 0 and c.reward["danger_penalty"] >= 0
    counts = (c.speed_samples, c.rotation_samples, c.lattice_speeds, c.lattice_omegas, c.step_samples)
    assert all(type(n) is int and 1 <= n <= 256 for n in (*counts, c.horizon_samples))
    assert rt.num_candidates == manifest["candidates"]["num_candidates"] <= 2049


def _fuzz(bases, tmp_path, cases: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    arts = {name: _copy(path, tmp_path / name) for name, (path, _) in bases.items()}
    outcome = {"loaded": 0, "refused": 0}
    robot = dict(position=(0.0, 0.0), goal=(3.0, 0.5), heading=0.0, speed=0.3, omega=0.0, velocity=(0.3, 0.0))
    workers = dict(positions=[[1.5, 0.3]], velocities=[[-0.5, 0.0]], radii=[0.3])
    for i in range(cases):
        name = SETS[i % len(SETS)]
        manifest, sealed, what = _mutate(rng, bases[name][1])
        text = json.dumps(manifest)
        if sealed and "NaN" not in text and "Infinity" not in text:
            text = json.dumps(seal(manifest))
        (arts[name] / MANIFEST).write_text(text)
        try:
            rt = load_artifact(arts[name])
        except ArtifactError as error:
            assert str(error), what
            outcome["refused"] += 1
            continue
        except Exception as error:  # noqa: BLE001 - the point of the fuzz: nothing but ArtifactError
            raise AssertionError(f"case {i} ({name}: {what}) raised {type(error).__name__}: {error}") from error
        outcome["loaded"] += 1
        _plausible(rt, json.loads(text))
        try:
            result = rt.plan(robot, workers, dict(circles=[[2.0, -1.0, 0.3]]))
        except InvalidInput:
            continue
        assert np.all(np.isfinite(result.command)), (i, what)
        assert np.linalg.norm(result.command[:1] if rt.config.kinematics != "holonomic" else result.command) <= (
            rt.config.limits["max_speed"] * (1 + 1e-5)
        ), (i, what, result.command)
    return outcome


def test_loader_fuzz(bases, tmp_path):
    """300 seeded manifest mutations: each load is a valid runtime or a clear ArtifactError, never another error."""
    outcome = _fuzz(bases, tmp_path, 300, seed=41)
    assert outcome["loaded"] >= 15 and outcome["refused"] >= 200, outcome  # both paths exercised


@pytest.mark.slow
def test_loader_fuzz_thousands(bases, tmp_path):
    outcome = _fuzz(bases, tmp_path, 4000, seed=4141)
    assert outcome["loaded"] >= 200 and outcome["refused"] >= 2500, outcome


def _least_gap(command, heading, positions, velocities, radii, robot_radius, horizon=1.0, samples=10):
    """Least surface gap over ``horizon`` s of a unicycle holding ``command`` from rest at the origin to workers
    walking at constant velocity (an independent prediction, not the runtime's)."""
    v, w = (float(c) for c in command)
    t = np.arange(1, samples + 1) * horizon / samples
    if abs(w) < 1e-6:
        path = np.stack([v * t * np.cos(heading), v * t * np.sin(heading)], -1)
    else:
        path = np.stack(
            [v / w * (np.sin(heading + w * t) - np.sin(heading)), -v / w * (np.cos(heading + w * t) - np.cos(heading))],
            -1,
        )
    walkers = positions[None] + t[:, None, None] * velocities[None]
    return float((np.linalg.norm(path[:, None] - walkers, axis=-1) - robot_radius - radii[None]).min())


def test_no_command_drives_into_a_collision_that_standing_avoids(exported, tmp_path):
    """The issue's close-crowd scenes, the robot at rest: with the worker check off (the quickstart's export before)
    some commands drive into a worker that standing still would not meet within 1 s; the default export's never do."""
    from export.artifact import write_artifact

    planner, pp, ep, params, default = exported
    args = dict(network_name="sarl", planner=planner, env_params=ep, net_params=params, max_workers=MAX_WORKERS)
    off = write_artifact(tmp_path / "off", plan_params=pp, worker_check=False, **args)
    runtimes = {"default": load_artifact(default), "off": load_artifact(off)}
    radius = float(runtimes["default"].config.robot_radius)
    rng = np.random.default_rng(41)
    into = {name: 0 for name in runtimes}
    for _ in range(600):
        n = int(rng.integers(1, MAX_WORKERS + 1))
        heading = float(rng.uniform(-np.pi, np.pi))
        angle, distance = rng.uniform(-np.pi, np.pi, n), radius + 0.3 + rng.uniform(0.3, 2.5, n)
        positions = np.stack([distance * np.cos(angle), distance * np.sin(angle)], -1)
        velocities, radii = rng.uniform(-1.0, 1.0, (n, 2)), np.full(n, 0.3)
        robot = dict(position=(0.0, 0.0), goal=tuple(rng.uniform(-6, 6, 2)), heading=heading, speed=0.0, omega=0.0)
        workers = dict(positions=positions.tolist(), velocities=velocities.tolist(), radii=radii.tolist())
        standing = _least_gap((0.0, 0.0), heading, positions, velocities, radii, radius)
        for name, rt in runtimes.items():
            moved = _least_gap(rt.plan(robot, workers).command, heading, positions, velocities, radii, radius)
            into[name] += int(moved < 0.0 <= standing)
    assert into["default"] == 0 and into["off"] > 0, into
