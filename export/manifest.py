"""The artifact manifest's schema: one definition of its sections, types, ranges, cross-field rules, size bounds
and its own digest, checked by the exporter before it writes (:mod:`export.artifact`) and by the loader before
anything is built from it (:mod:`export.loading`).

An artifact is one signed unit: ``integrity.manifest_sha256`` is the SHA-256 of the manifest's canonical JSON
(sorted keys, compact separators, ASCII, every key but ``integrity``), and the manifest holds the SHA-256 of every
other file the artifact uses (``weights.sha256``, ``onnx.sha256``), so one verified digest covers them all.

The ranges are physical plausibility bounds for a construction-site rover, wide enough for every shipped config and
narrow enough that a value inside them cannot switch a safety check off (a staleness limit of 1e9 s, a negative
radius) or exhaust memory (``rotation_samples`` 1e9). Every refusal is an :class:`ArtifactError` naming the field.
Numpy only (the onboard runtime).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import PurePosixPath
from typing import NamedTuple

from export import value_networks
from export.dwa import CANDIDATE_SETS
from export.errors import ArtifactError, short_repr
from export.features import FEATURE_VERSION
from export.kinematics import MODELS as KINEMATICS

SCHEMA = "jaxnav-policy-artifact"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
LIMIT_FIELDS = ("max_speed", "max_omega", "max_accel", "max_brake", "max_alpha", "min_speed")
PLANNER_FIELDS = ("gamma", "clutter_margin", "worker_margin", "worker_horizon", "brake_horizon")
REWARD_FIELDS = ("success_reward", "collision_penalty", "discomfort_dist", "discomfort_penalty_factor")
# the site reward's dangerous-approach term (jaxnav/danger.py), optional in a manifest's "reward": an artifact
# without it (CrowdNav-trained) scores with CrowdNav's reward (danger_penalty 0)
DANGER_DEFAULTS = {
    "danger_penalty": 0.0,
    "danger_range": 1.0,
    "danger_approach_speed": 0.5,
    "surprise_approach_speed": 0.2,
    "worker_fov_half_angle": math.pi / 2,
}
REQUIRED_KEYS = (
    "schema",
    "schema_version",
    "network",
    "features",
    "candidates",
    "dwa",
    "kinematic_limits",
    "robot",
    "time_step",
    "gamma",
    "planner_params",
    "lookahead",
    "reward",
    "limits",
    "weights",
    "worker_check",
    "integrity",
)
OPTIONAL_KEYS = ("created", "training", "onnx")

# size bounds: of the files read, and of everything the runtime allocates from a manifest value
MAX_MANIFEST_BYTES = 4 << 20
MAX_FILE_BYTES = 256 << 20  # weights, ONNX model
MAX_JSON_DEPTH = 32
MAX_PARAMS = 32_000_000
MAX_LAYERS = 16
MAX_WIDTH = 4096
MAX_CANDIDATES = 2049
MAX_CELLS = 32  # occupancy-map cells per side
HEX64 = re.compile(r"[0-9a-f]{64}")


class Range(NamedTuple):
    """A closed interval ``[lo, hi]`` (``lo_open``: ``(lo, hi]``); closed ends admit float32 rounding (1e-6
    relative), so an exported float32 of a bound (``float32(0.01)`` < 0.01) stays inside."""

    lo: float
    hi: float
    lo_open: bool = False

    def holds(self, value: float) -> bool:
        low = value > self.lo if self.lo_open else value >= self.lo - 1e-6 * max(1.0, abs(self.lo))
        return low and value <= self.hi + 1e-6 * max(1.0, abs(self.hi))

    def text(self) -> str:
        return f"{'>' if self.lo_open else '>='} {self.lo:g} and <= {self.hi:g}"


POSITIVE = {"lo_open": True}
NUMBERS = {
    "kinematic_limits": {
        "max_speed": Range(0, 5, **POSITIVE),  # m/s
        "max_omega": Range(0, 10, **POSITIVE),  # rad/s
        "max_accel": Range(0, 20, **POSITIVE),  # m/s^2
        "max_brake": Range(0, 20, **POSITIVE),
        "max_alpha": Range(0, 50, **POSITIVE),  # rad/s^2
        "min_speed": Range(-5, 5),  # and within [-max_speed, max_speed]
    },
    "robot": {"radius": Range(0, 3, **POSITIVE), "v_pref": Range(0, 5, **POSITIVE)},  # v_pref <= max_speed
    "planner_params": {
        "gamma": Range(0, 1, **POSITIVE),
        "clutter_margin": Range(0, 2),
        "worker_margin": Range(0, 2),
        "worker_horizon": Range(0, 10),  # 0 (the check off) or >= MIN_HORIZON
        "brake_horizon": Range(0.01, 20),
    },
    "reward": {
        "success_reward": Range(0, 100),
        "collision_penalty": Range(-100, 0),
        "discomfort_dist": Range(0, 5),
        "discomfort_penalty_factor": Range(0, 100),
        "danger_penalty": Range(0, 100),
        "danger_range": Range(0, 20),
        "danger_approach_speed": Range(0, 10),
        "surprise_approach_speed": Range(0, 10),
        "worker_fov_half_angle": Range(0, math.pi),
    },
    "limits": {"max_robot_age": Range(0, 2, **POSITIVE), "max_workers_age": Range(0, 2, **POSITIVE)},
    "lookahead": {"moving_goal_lead": Range(0, 10)},
}
TIME_STEP = Range(0.01, 2)
MIN_HORIZON = 0.01  # s: a non-zero worker horizon shorter than this would sample coincident float32 times
INTEGERS = {
    "candidates": {
        "speed_samples": Range(1, 64),
        "rotation_samples": Range(1, 256),
        "lattice_speeds": Range(1, 64),
        "lattice_omegas": Range(1, 64),
        "reverse_speeds": Range(0, 16),
    },
    "dwa": {"step_samples": Range(1, 64), "horizon_samples": Range(1, 256)},
    "limits": {"max_workers": Range(1, 64)},
}
OPTIONAL = {"reward": DANGER_DEFAULTS, "lookahead": {"moving_goal_lead": 0.0}, "candidates": {"reverse_speeds": 0}}
SECTION_KEYS = {
    "kinematic_limits": set(LIMIT_FIELDS),
    "robot": {"radius", "v_pref"},
    "planner_params": set(PLANNER_FIELDS),
    "reward": set(NUMBERS["reward"]),
    "limits": {"max_workers", "max_robot_age", "max_workers_age"},
    "dwa": {"step_samples", "horizon_samples"},
    "candidates": set(INTEGERS["candidates"]) | {"set", "kinematics", "num_candidates", "brake_index", "command"},
    "lookahead": {"model", "trained_with", "note", "moving_goal_lead"},
    "worker_check": {"enabled", "source"},
    "integrity": {"algorithm", "manifest_sha256", "covers"},
}
COMMANDS = {"holonomic": "(vx, vy) world frame", "rotate_then_move": "(v, rotation)", "unicycle": "(v, omega)"}
NETWORK_DIMS = {
    "sarl": ("mlp1_dims", "mlp2_dims", "attention_dims", "mlp3_dims"),
    "lm_sarl": ("mlp1_dims", "mlp2_dims", "attention_dims", "mlp3_dims"),
    "cadrl": ("mlp_dims",),
    "lstm_rl": ("mlp_dims",),
}
HEADS = ("attention_dims", "mlp3_dims", "mlp_dims")  # end in one output (an attention score, the value)
CANONICAL = "json.dumps(sort_keys=True, separators=(',', ':'), ensure_ascii=True) of every key but 'integrity'"


class _Invalid(Exception):
    """A schema violation (message without the file), raised as an :class:`ArtifactError` by :func:`check`."""


# ============================================================================================
# strict JSON and the digest
# ============================================================================================


def _pairs(pairs):
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        duplicate = next(k for k in keys if keys.count(k) > 1)
        raise _Invalid(f"duplicate key {duplicate!r}")
    return dict(pairs)


def parse(data: bytes, where: str) -> dict:
    """The manifest object of ``data`` (strict JSON: no duplicate keys, no NaN / Infinity, bounded size and depth)."""
    if len(data) > MAX_MANIFEST_BYTES:
        raise ArtifactError(f"{where}: {len(data)} bytes exceed the manifest size bound {MAX_MANIFEST_BYTES}")
    try:
        manifest = json.loads(data.decode("utf-8"), object_pairs_hook=_pairs)
    except _Invalid as error:
        raise ArtifactError(f"{where} is not valid JSON: {error}") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as error:  # JSONDecodeError, int digits, nesting
        raise ArtifactError(f"{where} is not valid JSON: {str(error)[:200] or type(error).__name__}") from None
    if not isinstance(manifest, dict):
        raise ArtifactError(f"{where}: schema {type(manifest).__name__!r} is not {SCHEMA!r} (not a JSON object)")
    try:
        _strict(manifest, "", 0)
    except _Invalid as error:
        raise ArtifactError(f"{where}: {error}") from None
    return manifest


def _strict(value, path: str, depth: int) -> None:
    """Refuse non-finite numbers (json.loads reads NaN / Infinity / 1e999) and deep nesting, naming the path."""
    if depth > MAX_JSON_DEPTH:
        raise _Invalid(f"{path or 'the manifest'} is nested deeper than {MAX_JSON_DEPTH} levels")
    if isinstance(value, float) and not math.isfinite(value):
        raise _Invalid(f"{path} must be finite, got {value} (the manifest is strict JSON)")
    if isinstance(value, dict):
        for key, item in value.items():
            _strict(item, f"{path}.{key}" if path else str(key), depth + 1)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _strict(item, f"{path}[{i}]", depth + 1)


def digest(manifest: dict) -> str:
    """The manifest's own SHA-256: of its canonical JSON without the ``integrity`` section (:data:`CANONICAL`)."""
    body = {k: v for k, v in manifest.items() if k != "integrity"}
    try:
        text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ArtifactError(f"the manifest is not strict JSON: {error}") from None
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def covered_files(manifest: dict) -> list[str]:
    """Every file the artifact uses: the manifest, the weights and (when exported) the ONNX model."""
    files = [MANIFEST]
    for key in ("weights", "onnx"):  # (tolerant of a malformed manifest: seal() may be given one to refuse)
        section = manifest.get(key)
        if isinstance(section, dict):
            files.append(section.get("file"))
    return files


def seal(manifest: dict) -> dict:
    """Record the manifest's digest in its ``integrity`` section (in place; returned): the last step of writing one.

    Whoever edits a manifest by hand re-seals it with this; the loader refuses an unsealed or stale one."""
    manifest["integrity"] = {
        "algorithm": "sha256",
        "manifest_sha256": digest(manifest),
        "covers": covered_files(manifest),
    }
    return manifest


# ============================================================================================
# field checks
# ============================================================================================


def _short(value) -> str:
    return short_repr(value, 60)


def _object(manifest: dict, key: str) -> dict:
    section = manifest.get(key)
    if not isinstance(section, dict):
        raise _Invalid(f"manifest key {key!r} must be an object, got {_short(section)}")
    return section


def number(value, name: str, bound: Range) -> float:
    """``value`` as a finite float inside ``bound`` (bools and strings refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Invalid(f"{name} must be a number, got {_short(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise _Invalid(f"{name} must be finite, got {_short(value)}")
    if not bound.holds(x):
        raise _Invalid(f"{name} must be finite and {bound.text()}, got {x:g}")
    return x


def integer(value, name: str, bound: Range) -> int:
    """``value`` as an int inside ``bound`` (a float such as 2.7 or 3.0 refused: counts are exact)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Invalid(f"{name} must be an integer, got {_short(value)}")
    if not bound.holds(value):
        raise _Invalid(f"{name} must be an integer {bound.text()}, got {_short(value)}")
    return value


def _string(section: dict, key: str, where: str, choices=None) -> str:
    value = section.get(key)
    if not isinstance(value, str):
        raise _Invalid(f"{where}.{key} must be a string, got {_short(value)}")
    if choices is not None and value not in choices:
        raise _Invalid(f"{where}.{key} must be one of {sorted(choices)}, got {_short(value)}")
    return value


def _keys(section: dict, key: str, required) -> None:
    unknown = sorted(set(section) - SECTION_KEYS[key])
    if unknown:
        raise _Invalid(f"manifest {key!r} has unknown key(s) {unknown}")
    missing = [f for f in required if f not in section]
    if missing:
        raise _Invalid(f"manifest {key!r} lacks {missing}")


def numbers(manifest: dict, key: str) -> dict[str, float]:
    """The checked numbers of section ``key`` (optional ones at their defaults)."""
    section = _object(manifest, key)
    defaults = OPTIONAL.get(key, {})
    fields = NUMBERS[key]
    _keys(section, key, [f for f in fields if f not in defaults])
    return {f: number(section.get(f, defaults.get(f)), f"{key}.{f}", bound) for f, bound in fields.items()}


def integers(manifest: dict, key: str) -> dict[str, int]:
    section = _object(manifest, key)
    defaults = OPTIONAL.get(key, {})
    return {f: integer(section.get(f, defaults.get(f)), f"{key}.{f}", bound) for f, bound in INTEGERS[key].items()}


def relative_file(value, name: str) -> str:
    """A file name inside the artifact directory: relative, no ``..``, no backslash or NUL."""
    if not isinstance(value, str) or not value or len(value) > 255:
        raise _Invalid(f"{name} must name a file of the artifact, got {_short(value)}")
    path = PurePosixPath(value)
    if path.is_absolute() or ".." in path.parts or "\\" in value or "\0" in value or value in (".", MANIFEST):
        raise _Invalid(f"{name} {value!r} is missing or outside the artifact (a relative path inside it)")
    return value


def sha256(value, name: str) -> str:
    if not isinstance(value, str) or not HEX64.fullmatch(value):
        raise _Invalid(f"{name} must be 64 lowercase hex digits (a SHA-256), got {_short(value)}")
    return value


def _dims(config: dict, key: str, name: str) -> list[int]:
    dims = config.get(key)
    if not isinstance(dims, list) or not 1 <= len(dims) <= MAX_LAYERS:
        raise _Invalid(f"network.config.{key} of {name} must be a list of 1 to {MAX_LAYERS} layer widths")
    return [integer(d, f"network.config.{key}[{i}]", Range(1, MAX_WIDTH)) for i, d in enumerate(dims)]


def network_config(name: str, config: dict) -> None:
    """The fields network ``name``'s forward pass and shapes read: present, typed, bounded and consistent."""
    for key in NETWORK_DIMS[name]:
        dims = _dims(config, key, name)
        if key in HEADS and dims[-1] != 1:
            raise _Invalid(f"network.config.{key} must end in one output, got {dims}")
    input_dim = integer(config.get("input_dim"), "network.config.input_dim", Range(1, MAX_WIDTH))
    expected = value_networks.JOINT_STATE_DIM
    if name in ("sarl", "lm_sarl"):
        for key in ("with_global_state", "with_om"):
            if not isinstance(config.get(key, key == "with_global_state"), bool):
                raise _Invalid(f"network.config.{key} must be true or false, got {_short(config.get(key))}")
        if config.get("with_om", False):
            cells = integer(config.get("cell_num"), "network.config.cell_num", Range(1, MAX_CELLS))
            number(config.get("cell_size"), "network.config.cell_size", Range(0, 10, **POSITIVE))
            channels = integer(config.get("om_channels"), "network.config.om_channels", Range(1, 3))
            expected += cells * cells * channels
    if name == "lstm_rl":
        integer(config.get("global_state_dim"), "network.config.global_state_dim", Range(1, MAX_WIDTH))
    if input_dim != expected:
        raise _Invalid(f"network.config.input_dim {input_dim} does not fit the {name} config (expected {expected})")


# ============================================================================================
# the schema
# ============================================================================================


def check(manifest: dict, where: str, verify_digest: bool = True) -> None:
    """Check ``manifest`` against the schema (and, with ``verify_digest``, its own digest); raise
    :class:`ArtifactError` ``"{where}: ..."`` naming the first field that is missing, mistyped, out of range
    or inconsistent with another."""
    try:
        _check(manifest, verify_digest)
    except _Invalid as error:
        raise ArtifactError(f"{where}: {error}") from None


def _check(m: dict, verify_digest: bool) -> None:
    if not isinstance(m, dict) or m.get("schema") != SCHEMA:
        found = m.get("schema") if isinstance(m, dict) else type(m).__name__
        raise _Invalid(f"schema {_short(found)} is not {SCHEMA!r}")
    version = m.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise _Invalid(f"schema_version must be an integer, got {_short(version)}")
    if version != SCHEMA_VERSION:
        newer = "newer than" if version > SCHEMA_VERSION else "older than"
        raise _Invalid(
            f"schema_version {version} is {newer} this runtime's {SCHEMA_VERSION}; "
            "re-export the policy with a matching jaxnav or use a matching runtime"
        )
    missing = [k for k in REQUIRED_KEYS if k not in m]
    if missing:
        hint = (
            " (an artifact without a manifest digest: exported by an older jaxnav or edited by hand; re-export it)"
            if "integrity" in missing or "worker_check" in missing
            else ""
        )
        raise _Invalid(f"missing required key(s) {missing}{hint}")
    unknown = sorted(set(m) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise _Invalid(f"unknown manifest key(s) {unknown}")

    feats = _object(m, "features")
    if feats.get("version") != FEATURE_VERSION or isinstance(feats.get("version"), bool):
        raise _Invalid(
            f"feature-transform version {_short(feats.get('version'))} is not supported "
            f"(this runtime implements version {FEATURE_VERSION})"
        )
    net = _object(m, "network")
    name = net.get("name")
    if not isinstance(name, str) or name not in value_networks.FORWARD:
        raise _Invalid(f"unknown network {_short(name)}; this runtime knows {sorted(value_networks.FORWARD)}")
    config = net.get("config")
    if not isinstance(config, dict):
        raise _Invalid("network.config must be an object")
    network_config(name, config)
    _string(net, "runtime_dtype", "network", ("float32",))

    cand = _object(m, "candidates")
    kin, cset = cand.get("kinematics"), cand.get("set")
    if kin not in KINEMATICS or cset not in CANDIDATE_SETS:
        raise _Invalid(f"unsupported candidate set {_short(cset)} / kinematics {_short(kin)}")
    if (cset == "lattice") != (kin == "unicycle"):
        raise _Invalid(f"candidate set {cset!r} does not fit kinematics {kin!r}")
    _keys(cand, "candidates", sorted(SECTION_KEYS["candidates"] - {"reverse_speeds"}))
    counts = integers(m, "candidates")
    if counts["reverse_speeds"] and cset != "lattice":
        raise _Invalid("candidates.reverse_speeds applies to the lattice candidate set only")
    if cset == "crowdnav":
        total = 1 + counts["speed_samples"] * counts["rotation_samples"]
    else:
        total = 1 + (counts["lattice_speeds"] + counts["reverse_speeds"]) * counts["lattice_omegas"]
    if total > MAX_CANDIDATES:
        raise _Invalid(f"the candidate counts give {total} candidates, more than the bound {MAX_CANDIDATES}")
    integer(cand["num_candidates"], "candidates.num_candidates", Range(1, MAX_CANDIDATES))
    if cand["num_candidates"] != total:
        raise _Invalid(f"candidates.num_candidates {cand['num_candidates']} is not the {total} the counts give")
    if cand["brake_index"] != 0 or isinstance(cand["brake_index"], bool):
        raise _Invalid(f"candidates.brake_index must be 0 (the brake is row 0), got {_short(cand['brake_index'])}")
    _string(cand, "command", "candidates", (COMMANDS[kin],))
    fkin = feats.get("kinematics")
    if fkin not in ("holonomic", "unicycle"):
        raise _Invalid(f"features.kinematics must be holonomic or unicycle, got {_short(fkin)}")
    if fkin != ("holonomic" if kin == "holonomic" else "unicycle"):
        raise _Invalid(f"features.kinematics {fkin!r} does not fit kinematics {kin!r}")

    look = _object(m, "lookahead")
    if look.get("model") != "constant_velocity":
        raise _Invalid(f"the runtime supports only the constant_velocity lookahead, got {_short(look)}")
    for key in ("trained_with", "note"):
        if key in look:
            _string(look, key, "lookahead")
    numbers(m, "lookahead")

    _keys(_object(m, "dwa"), "dwa", SECTION_KEYS["dwa"])
    integers(m, "dwa")
    limits = numbers(m, "kinematic_limits")
    if not -limits["max_speed"] <= limits["min_speed"] <= limits["max_speed"]:
        raise _Invalid(
            f"kinematic_limits.min_speed {limits['min_speed']:g} must lie within "
            f"[-max_speed, max_speed] = [{-limits['max_speed']:g}, {limits['max_speed']:g}]"
        )
    robot = numbers(m, "robot")
    if robot["v_pref"] > limits["max_speed"] * (1 + 1e-6):
        raise _Invalid(f"robot.v_pref {robot['v_pref']:g} exceeds kinematic_limits.max_speed {limits['max_speed']:g}")
    number(m["time_step"], "time_step", TIME_STEP)
    gamma = number(m["gamma"], "gamma", NUMBERS["planner_params"]["gamma"])
    planner = numbers(m, "planner_params")
    if abs(planner["gamma"] - gamma) > 1e-6:
        raise _Invalid(f"gamma {gamma:g} differs from planner_params.gamma {planner['gamma']:g}")
    if 0 < planner["worker_horizon"] < MIN_HORIZON * (1 - 1e-6):
        raise _Invalid(
            f"planner_params.worker_horizon must be 0 (off) or >= {MIN_HORIZON}, got {planner['worker_horizon']:g}"
        )
    numbers(m, "reward")
    _keys(_object(m, "limits"), "limits", SECTION_KEYS["limits"])
    numbers(m, "limits")
    integers(m, "limits")

    check_section = _object(m, "worker_check")
    _keys(check_section, "worker_check", SECTION_KEYS["worker_check"])
    enabled = check_section["enabled"]
    if not isinstance(enabled, bool):
        raise _Invalid(f"worker_check.enabled must be true or false, got {_short(enabled)}")
    _string(check_section, "source", "worker_check")
    if enabled != (planner["worker_horizon"] > 0):
        raise _Invalid(
            f"worker_check.enabled is {str(enabled).lower()} but planner_params.worker_horizon is "
            f"{planner['worker_horizon']:g} (the worker check runs exactly when the horizon is > 0)"
        )

    _weights(m, name, config)
    onnx = m.get("onnx")
    if onnx is not None:
        if not isinstance(onnx, dict):
            raise _Invalid(f"manifest key 'onnx' must be an object or null, got {_short(onnx)}")
        relative_file(onnx.get("file"), "onnx.file")
        sha256(onnx.get("sha256"), "onnx.sha256")
    for key in ("training",):
        if key in m and not isinstance(m[key], dict):
            raise _Invalid(f"manifest key {key!r} must be an object")
    if "created" in m and not isinstance(m["created"], str):
        raise _Invalid(f"created must be a string, got {_short(m['created'])}")
    _integrity(m, verify_digest)


def _weights(m: dict, name: str, config: dict) -> None:
    weights = _object(m, "weights")
    if not isinstance(weights.get("file"), str) or not isinstance(weights.get("sha256"), str):
        raise _Invalid("weights must name a file and its sha256")
    relative_file(weights["file"], "weights.file")
    sha256(weights["sha256"], "weights.sha256")
    if weights.get("format") != "safetensors":
        raise _Invalid(f"weights.format must be 'safetensors', got {_short(weights.get('format'))}")
    tensors = weights.get("tensors")
    if not isinstance(tensors, dict):
        raise _Invalid("weights.tensors must be an object {name: {shape, dtype}}")
    expected = value_networks.expected_shapes(name, config)
    if set(tensors) != set(expected):
        raise _Invalid(f"weights.tensors {sorted(set(tensors) ^ set(expected))} do not match the {name} config")
    count = 0
    for key, shape in expected.items():
        info = tensors[key]
        if not isinstance(info, dict) or info.get("dtype") != "float32" or info.get("shape") != list(shape):
            declared = _short(info)
            if isinstance(info, dict) and isinstance(info.get("shape"), list):
                declared = f"{_short(info.get('dtype'))[1:-1]}{_short(tuple(info['shape']))}"
            raise _Invalid(f"weights.tensors declares {key} is {declared}, expected float32{shape}")
        count += math.prod(shape)
    if count > MAX_PARAMS:
        raise _Invalid(f"the {name} config has {count} parameters, more than the bound {MAX_PARAMS}")
    param_count = m["network"].get("param_count")
    if param_count != count or isinstance(param_count, bool):
        raise _Invalid(f"network.param_count {_short(param_count)} is not the {count} the tensors hold")


def _integrity(m: dict, verify_digest: bool) -> None:
    section = _object(m, "integrity")
    _keys(section, "integrity", SECTION_KEYS["integrity"])
    if section["algorithm"] != "sha256":
        raise _Invalid(f"integrity.algorithm must be 'sha256', got {_short(section['algorithm'])}")
    recorded = sha256(section["manifest_sha256"], "integrity.manifest_sha256")
    if section["covers"] != covered_files(m):
        raise _Invalid(f"integrity.covers {_short(section['covers'])} is not the artifact's files {covered_files(m)}")
    if verify_digest:
        actual = digest(m)
        if actual != recorded:
            raise _Invalid(
                f"manifest SHA-256 {actual} does not match its integrity.manifest_sha256 {recorded} "
                "(tampered or corrupted manifest; re-export it, or export.manifest.seal() a deliberate edit)"
            )
