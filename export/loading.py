"""Loading an exported artifact (``manifest.json`` + ``weights.safetensors``) into a :class:`export.decide.Runtime`.

The manifest is the contract between the exporter (:mod:`export.artifact`, the JAX side, which imports the schema
constants from here) and the onboard runtime: :func:`load_artifact` checks the schema and feature versions, every
section the planner reads (kinematic limits, planner parameters, reward, candidate set, DWA samples, worker and
staleness limits), the weights' SHA-256 and every tensor's name, shape, dtype and finiteness, and refuses anything
else with an :class:`ArtifactError` naming the file and the problem. The weights are read with the
``safetensors`` library; its refusals are reported in the same terms. Numpy only (the onboard runtime).
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from pathlib import Path

import numpy as np
import safetensors
import safetensors.numpy

from export import value_networks
from export.decide import Runtime, RuntimeConfig
from export.dwa import CANDIDATE_SETS
from export.errors import ArtifactError
from export.features import FEATURE_VERSION
from export.kinematics import MODELS as KINEMATICS

SCHEMA = "jaxnav-policy-artifact"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
LIMIT_FIELDS = ("max_speed", "max_omega", "max_accel", "max_brake", "max_alpha", "min_speed")
PLANNER_FIELDS = ("gamma", "clutter_margin", "worker_margin", "worker_horizon", "brake_horizon")
REWARD_FIELDS = ("success_reward", "collision_penalty", "discomfort_dist", "discomfort_penalty_factor")
# the site reward's dangerous-approach term (jaxnav/danger.py), optional in a manifest's "reward": an artifact
# without it (CrowdNav-trained, or exported before it existed) scores with CrowdNav's reward (danger_penalty 0)
DANGER_DEFAULTS = {
    "danger_penalty": 0.0,
    "danger_range": 1.0,
    "danger_approach_speed": 0.5,
    "surprise_approach_speed": 0.2,
    "worker_fov_half_angle": math.pi / 2,
}
BACKENDS = ("numpy", "onnxruntime")  # value-network backends of load_artifact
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
    "planner_params",
    "lookahead",
    "reward",
    "limits",
    "weights",
)

F32 = np.float32

# ============================================================================================
# safetensors
# ============================================================================================


def read_safetensors(path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``(tensors, metadata)`` of a safetensors file, validated by the ``safetensors`` library; read-only arrays."""
    return parse_safetensors(Path(path).read_bytes(), str(path))


def parse_safetensors(data: bytes, name: str = "<bytes>") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``(tensors, metadata)`` of the bytes of a safetensors file (``name``: the file, for messages).

    ``safetensors.numpy.load`` validates the header, the offsets (contiguous, covering the buffer) and the dtypes;
    a refusal is raised as an :class:`ArtifactError` saying what is wrong with the file."""
    try:
        tensors = safetensors.numpy.load(data)
    except (safetensors.SafetensorError, ValueError, TypeError) as error:
        raise ArtifactError(f"{name}: {_refusal(data, error)}") from None
    for tensor in tensors.values():
        tensor.flags.writeable = False
    metadata = _header(data).get("__metadata__") or {}  # the library validated the header; numpy's load drops it
    return tensors, {str(k): str(v) for k, v in metadata.items()}


def _header(data: bytes) -> dict:
    """The JSON header of a safetensors file: 8 bytes of little-endian length, then the header."""
    (length,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + length].decode("utf-8"))


def _refusal(data: bytes, error: Exception) -> str:
    """Why the library refused ``data``, in terms of the file: its own messages name no sizes, and one message
    covers both a truncated buffer and trailing bytes."""
    if len(data) < 8:
        return "not a safetensors file (shorter than its 8-byte header length)"
    (length,) = struct.unpack("<Q", data[:8])
    if length > len(data) - 8:
        return f"safetensors header length {length} exceeds the file"
    try:
        header = _header(data)
        end = max((int(info["data_offsets"][1]) for key, info in header.items() if key != "__metadata__"), default=0)
    except (UnicodeDecodeError, json.JSONDecodeError, AttributeError, KeyError, TypeError, ValueError, IndexError):
        return f"not a valid safetensors file ({error})"
    buffer = len(data) - 8 - length
    if end > buffer:
        return f"tensor offsets end at byte {end} of a {buffer}-byte buffer (truncated file)"
    if end < buffer:
        return f"{buffer - end} trailing bytes after the last tensor"
    return f"not a valid safetensors file ({error})"


def sha256_file(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ============================================================================================
# the manifest
# ============================================================================================


def _section(manifest: dict, key: str, fields) -> dict:
    section = manifest.get(key)
    if not isinstance(section, dict):
        raise ArtifactError(f"manifest key {key!r} must be an object")
    missing = [f for f in fields if f not in section]
    if missing:
        raise ArtifactError(f"manifest {key!r} lacks {missing}")
    out = {}
    for f in fields:
        try:
            value = float(section[f])
        except (TypeError, ValueError):
            raise ArtifactError(f"manifest {key}.{f} must be a number, got {section[f]!r}") from None
        if not math.isfinite(value):
            raise ArtifactError(f"manifest {key}.{f} must be finite, got {value}")
        out[f] = F32(value)
    return out


def _reverse_speeds(cand: dict, candidate_set: str) -> int:
    """``candidates.reverse_speeds``: reverse lattice rows (0, and absent in older manifests, = none)."""
    if "reverse_speeds" not in cand:
        return 0
    value = cand["reverse_speeds"]
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ArtifactError(f"manifest candidates.reverse_speeds must be an integer >= 0, got {value!r}")
    if value and candidate_set != "lattice":
        raise ArtifactError("manifest candidates.reverse_speeds applies to the lattice candidate set only")
    return value


def _int(section: dict, key: str, where: str) -> int:
    try:
        value = int(section[key])
    except (KeyError, TypeError, ValueError):
        raise ArtifactError(f"manifest {where}.{key} must be an integer") from None
    if value < 1:
        raise ArtifactError(f"manifest {where}.{key} must be >= 1, got {value}")
    return value


def read_artifact_file(
    directory: Path, name: str, sha256: str, verify_checksum: bool, manifest_path, what: str
) -> bytes:
    """The bytes of the artifact's file ``name`` (``what``: "weights", "ONNX model"), refused with an
    :class:`ArtifactError` when it is missing, outside the artifact or (``verify_checksum``) its SHA-256
    differs from the manifest's."""
    file = directory / name
    kind = what.split()[0]
    if Path(name).is_absolute() or ".." in Path(name).parts or not file.is_file():
        raise ArtifactError(f"{manifest_path}: {kind} file {name!r} is missing or outside the artifact")
    data = file.read_bytes()
    if verify_checksum:
        digest = hashlib.sha256(data).hexdigest()
        if digest != sha256.lower():
            raise ArtifactError(
                f"{file}: SHA-256 {digest} does not match the manifest's {sha256} (tampered or corrupted {what})"
            )
    return data


def load_artifact(directory, verify_checksum: bool = True, backend: str = "numpy") -> Runtime:
    """Load and verify an artifact directory (``manifest.json`` + weights) into a :class:`Runtime`.

    ``backend`` computes the value network: ``"numpy"`` (:mod:`export.value_networks`) or
    ``"onnxruntime"`` (the artifact's ``value_net.onnx``, :mod:`export.onnx_backend`; also checked
    against its SHA-256, and refused when the artifact has no ONNX model).

    Raises :class:`ArtifactError` for a missing or unreadable manifest, another schema, an
    incompatible schema or feature version, missing keys, unsupported settings, a weights file whose
    SHA-256 differs from the manifest's (tampered or corrupted), or tensors of the wrong names,
    shapes or dtypes.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.is_file():
        raise ArtifactError(f"{directory} is not an artifact: {path} is missing")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ArtifactError(f"{path} is not valid JSON: {error}") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        found = manifest.get("schema") if isinstance(manifest, dict) else type(manifest).__name__
        raise ArtifactError(f"{path}: schema {found!r} is not {SCHEMA!r}")
    version = manifest.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ArtifactError(f"{path}: schema_version must be an integer, got {version!r}")
    if version != SCHEMA_VERSION:
        newer = "newer than" if version > SCHEMA_VERSION else "older than"
        raise ArtifactError(
            f"{path}: schema_version {version} is {newer} this runtime's {SCHEMA_VERSION}; "
            "re-export the policy with a matching jaxnav or use a matching runtime"
        )
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise ArtifactError(f"{path}: missing required key(s) {missing}")

    feats = manifest["features"]
    if not isinstance(feats, dict) or feats.get("version") != FEATURE_VERSION:
        raise ArtifactError(
            f"{path}: feature-transform version {feats.get('version') if isinstance(feats, dict) else feats!r}"
            f" is not supported (this runtime implements version {FEATURE_VERSION})"
        )
    net = manifest["network"]
    name = net.get("name") if isinstance(net, dict) else None
    if name not in value_networks.FORWARD:
        raise ArtifactError(f"{path}: unknown network {name!r}; this runtime knows {sorted(value_networks.FORWARD)}")
    net_config = net.get("config")
    if not isinstance(net_config, dict):
        raise ArtifactError(f"{path}: network.config must be an object")
    cand = manifest["candidates"]
    kin, cset = cand.get("kinematics"), cand.get("set")
    if kin not in KINEMATICS or cset not in CANDIDATE_SETS:
        raise ArtifactError(f"{path}: unsupported candidate set {cset!r} / kinematics {kin!r}")
    if (cset == "lattice") != (kin == "unicycle"):
        raise ArtifactError(f"{path}: candidate set {cset!r} does not fit kinematics {kin!r}")
    look = manifest["lookahead"]
    if not isinstance(look, dict) or look.get("model") != "constant_velocity":
        raise ArtifactError(f"{path}: the runtime supports only the constant_velocity lookahead, got {look!r}")
    try:
        lead = float(look.get("moving_goal_lead", 0.0))  # artifacts before the lead: 0
    except (TypeError, ValueError):
        raise ArtifactError(f"{path}: lookahead.moving_goal_lead must be a number") from None
    if not (math.isfinite(lead) and lead >= 0):
        raise ArtifactError(f"{path}: lookahead.moving_goal_lead must be finite and >= 0, got {lead}")
    fkin = feats.get("kinematics")
    if fkin not in ("holonomic", "unicycle"):
        raise ArtifactError(f"{path}: features.kinematics must be holonomic or unicycle, got {fkin!r}")

    weights = manifest["weights"]
    if (
        not isinstance(weights, dict)
        or not isinstance(weights.get("file"), str)
        or not isinstance(weights.get("sha256"), str)
    ):
        raise ArtifactError(f"{path}: weights must name a file and its sha256")
    weights_path = directory / weights["file"]
    data = read_artifact_file(directory, weights["file"], weights["sha256"], verify_checksum, path, "weights")
    tensors, _ = parse_safetensors(data, str(weights_path))
    expected = value_networks.expected_shapes(name, net_config)
    if set(tensors) != set(expected):
        raise ArtifactError(
            f"{weights_path}: tensors {sorted(set(tensors) ^ set(expected))} do not match the {name} config"
        )
    params = {}
    for key, shape in expected.items():
        tensor = tensors[key]
        if tensor.shape != shape or tensor.dtype != np.float32:
            raise ArtifactError(f"{weights_path}: {key} is {tensor.dtype}{tensor.shape}, expected float32{shape}")
        if not np.all(np.isfinite(tensor)):
            raise ArtifactError(f"{weights_path}: {key} holds NaN or inf")
        params[key] = np.ascontiguousarray(tensor)

    limits = _section(manifest, "kinematic_limits", LIMIT_FIELDS)
    robot = _section(manifest, "robot", ("radius", "v_pref"))
    planner = _section(manifest, "planner_params", PLANNER_FIELDS)
    reward = _section(manifest, "reward", REWARD_FIELDS)
    reward_section = manifest["reward"]
    danger = {f: reward_section.get(f, default) for f, default in DANGER_DEFAULTS.items()}
    reward.update(_section({"reward": danger}, "reward", tuple(DANGER_DEFAULTS)))
    lim = manifest["limits"]
    dwa = manifest["dwa"]
    try:
        time_step = F32(float(manifest["time_step"]))
    except (TypeError, ValueError):
        raise ArtifactError(f"{path}: time_step must be a number") from None
    if not (time_step > 0 and np.isfinite(time_step)):
        raise ArtifactError(f"{path}: time_step must be > 0, got {time_step}")
    config = RuntimeConfig(
        network=name,
        network_config=net_config,
        feature_kinematics=fkin,
        kinematics=kin,
        candidate_set=cset,
        speed_samples=_int(cand, "speed_samples", "candidates"),
        rotation_samples=_int(cand, "rotation_samples", "candidates"),
        lattice_speeds=_int(cand, "lattice_speeds", "candidates"),
        lattice_omegas=_int(cand, "lattice_omegas", "candidates"),
        reverse_speeds=_reverse_speeds(cand, cset),
        step_samples=_int(dwa, "step_samples", "dwa"),
        horizon_samples=_int(dwa, "horizon_samples", "dwa"),
        limits=limits,
        time_step=time_step,
        robot_radius=robot["radius"],
        robot_v_pref=robot["v_pref"],
        planner=planner,
        reward=reward,
        max_workers=_int(lim, "max_workers", "limits"),
        max_robot_age=float(lim.get("max_robot_age", 0.3)),
        max_workers_age=float(lim.get("max_workers_age", 0.5)),
        moving_goal_lead=lead,
    )
    forward = None
    if backend == "onnxruntime":
        from export.onnx_backend import load_value_function

        forward = load_value_function(directory, manifest, verify_checksum=verify_checksum)
    return Runtime(manifest, params, config, str(directory), forward=forward)
