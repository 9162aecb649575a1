"""Loading an exported artifact (``manifest.json`` + ``weights.safetensors``) into a :class:`export.decide.Runtime`.

The manifest is the contract between the exporter (:mod:`export.artifact`, the JAX side) and the onboard runtime;
its schema lives in :mod:`export.manifest`. :func:`load_artifact` reads the manifest as strict, size-bounded JSON,
checks it against that schema (types, ranges, cross-field rules, size bounds) and its own digest, then reads the
weights (a regular file inside the artifact directory, symlinks resolved, size-bounded), verifies their SHA-256
and every tensor's name, shape, dtype and finiteness, and refuses anything else with an :class:`ArtifactError`
naming the file and the problem. The weights are read with the ``safetensors`` library; its refusals are reported
in the same terms. Numpy only (the onboard runtime).
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import numpy as np
import safetensors
import safetensors.numpy

from export import manifest as schema
from export.decide import Runtime, RuntimeConfig
from export.errors import ArtifactError
from export.manifest import (  # noqa: F401  (the schema's names, re-exported for export.runtime and the exporter)
    DANGER_DEFAULTS,
    FEATURE_VERSION,
    LIMIT_FIELDS,
    MANIFEST,
    MAX_FILE_BYTES,
    MAX_MANIFEST_BYTES,
    PLANNER_FIELDS,
    REQUIRED_KEYS,
    REWARD_FIELDS,
    SCHEMA,
    SCHEMA_VERSION,
)

BACKENDS = ("numpy", "onnxruntime")  # value-network backends of load_artifact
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
# the artifact's files
# ============================================================================================


def artifact_path(directory: Path, name: str, manifest_path, kind: str) -> Path:
    """The real path of the artifact's file ``name``: a regular file that, symlinks resolved, lies inside
    ``directory`` (else :class:`ArtifactError`: a weights symlink to elsewhere is not followed)."""
    try:
        root = Path(directory).resolve(strict=True)
        real = (Path(directory) / name).resolve(strict=True)
    except (OSError, RuntimeError):  # missing, a symlink loop
        real = None
    if real is None or not real.is_relative_to(root) or not real.is_file():
        outside = f" (resolves to {real})" if real is not None and not real.is_relative_to(root) else ""
        raise ArtifactError(f"{manifest_path}: {kind} file {name!r} is missing or outside the artifact{outside}")
    return real


def read_bounded(path: Path, limit: int, what: str) -> bytes:
    """The bytes of ``path``, refused beyond ``limit`` bytes (checked before and while reading)."""
    try:
        size = path.stat().st_size
        if size <= limit:
            with open(path, "rb") as file:
                data = file.read(limit + 1)
    except OSError as error:
        raise ArtifactError(f"{path}: cannot read the {what}: {error}") from None
    if size > limit or len(data) > limit:
        raise ArtifactError(f"{path}: the {what} is larger than its bound of {limit} bytes")
    return data


def read_artifact_file(
    directory: Path, name: str, sha256: str, verify_checksum: bool, manifest_path, what: str
) -> bytes:
    """The bytes of the artifact's file ``name`` (``what``: "weights", "ONNX model"), refused with an
    :class:`ArtifactError` when it is missing, outside the artifact (symlinks resolved), larger than
    :data:`MAX_FILE_BYTES` or (``verify_checksum``) its SHA-256 differs from the manifest's."""
    kind = what.split()[0]
    if not isinstance(name, str) or Path(name).is_absolute() or ".." in Path(name).parts:
        raise ArtifactError(f"{manifest_path}: {kind} file {name!r} is missing or outside the artifact")
    file = artifact_path(Path(directory), name, manifest_path, kind)
    data = read_bounded(file, MAX_FILE_BYTES, what)
    if verify_checksum:
        digest = hashlib.sha256(data).hexdigest()
        if digest != str(sha256).lower():
            raise ArtifactError(
                f"{file}: SHA-256 {digest} does not match the manifest's {sha256} (tampered or corrupted {what})"
            )
    return data


def read_manifest(directory, verify_checksum: bool = True) -> dict:
    """The manifest of an artifact directory, parsed as strict JSON and checked against :mod:`export.manifest`
    (its digest too, with ``verify_checksum``)."""
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.is_file():
        raise ArtifactError(f"{directory} is not an artifact: {path} is missing")
    data = read_bounded(artifact_path(directory, MANIFEST, path, "manifest"), MAX_MANIFEST_BYTES, "manifest")
    manifest = schema.parse(data, str(path))
    schema.check(manifest, str(path), verify_digest=verify_checksum)
    return manifest


def _f32(section: dict, fields, defaults=None) -> dict:
    defaults = defaults or {}
    return {f: F32(float(section.get(f, defaults.get(f)))) for f in fields}


def runtime_config(manifest: dict) -> RuntimeConfig:
    """The :class:`RuntimeConfig` of a manifest that :func:`export.manifest.check` accepted."""
    cand, dwa, lim = manifest["candidates"], manifest["dwa"], manifest["limits"]
    reward = _f32(manifest["reward"], REWARD_FIELDS)
    reward.update(_f32(manifest["reward"], DANGER_DEFAULTS, DANGER_DEFAULTS))
    return RuntimeConfig(
        network=manifest["network"]["name"],
        network_config=manifest["network"]["config"],
        feature_kinematics=manifest["features"]["kinematics"],
        kinematics=cand["kinematics"],
        candidate_set=cand["set"],
        speed_samples=cand["speed_samples"],
        rotation_samples=cand["rotation_samples"],
        lattice_speeds=cand["lattice_speeds"],
        lattice_omegas=cand["lattice_omegas"],
        reverse_speeds=cand.get("reverse_speeds", 0),
        step_samples=dwa["step_samples"],
        horizon_samples=dwa["horizon_samples"],
        limits=_f32(manifest["kinematic_limits"], LIMIT_FIELDS),
        time_step=F32(manifest["time_step"]),
        robot_radius=F32(manifest["robot"]["radius"]),
        robot_v_pref=F32(manifest["robot"]["v_pref"]),
        planner=_f32(manifest["planner_params"], PLANNER_FIELDS),
        reward=reward,
        max_workers=lim["max_workers"],
        max_robot_age=float(lim["max_robot_age"]),
        max_workers_age=float(lim["max_workers_age"]),
        moving_goal_lead=float(manifest["lookahead"].get("moving_goal_lead", 0.0)),
    )


def load_artifact(directory, verify_checksum: bool = True, backend: str = "numpy") -> Runtime:
    """Load and verify an artifact directory (``manifest.json`` + weights) into a :class:`Runtime`.

    ``backend`` computes the value network: ``"numpy"`` (:mod:`export.value_networks`) or
    ``"onnxruntime"`` (the artifact's ``value_net.onnx``, :mod:`export.onnx_backend`; also checked
    against its SHA-256, and refused when the artifact has no ONNX model). ``verify_checksum=False``
    skips the digests (the manifest's own and the files'); the schema is checked either way.

    Raises :class:`ArtifactError` for a missing, oversized or unreadable manifest, one that breaks the
    schema of :mod:`export.manifest` (another schema, an incompatible version, missing or unknown keys,
    a value of the wrong type or out of range, inconsistent fields) or whose digest differs from its
    ``integrity.manifest_sha256`` (tampered or corrupted), a weights file outside the artifact, oversized
    or whose SHA-256 differs from the manifest's, or tensors of the wrong names, shapes or dtypes or
    holding NaN / inf.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    directory = Path(directory)
    path = directory / MANIFEST
    manifest = read_manifest(directory, verify_checksum)
    weights = manifest["weights"]
    data = read_artifact_file(directory, weights["file"], weights["sha256"], verify_checksum, path, "weights")
    weights_path = directory / weights["file"]
    tensors, _ = parse_safetensors(data, str(weights_path))
    expected = {k: tuple(v["shape"]) for k, v in weights["tensors"].items()}  # the schema matched them to the config
    if set(tensors) != set(expected):
        raise ArtifactError(
            f"{weights_path}: tensors {sorted(set(tensors) ^ set(expected))} do not match the "
            f"{manifest['network']['name']} config"
        )
    params = {}
    for key, shape in expected.items():
        tensor = tensors[key]
        if tensor.shape != shape or tensor.dtype != np.float32:
            raise ArtifactError(f"{weights_path}: {key} is {tensor.dtype}{tensor.shape}, expected float32{shape}")
        if not np.all(np.isfinite(tensor)):
            raise ArtifactError(f"{weights_path}: {key} holds NaN or inf")
        params[key] = np.ascontiguousarray(tensor)
    forward = None
    if backend == "onnxruntime":
        from export.onnx_backend import load_value_function

        forward = load_value_function(directory, manifest, verify_checksum=verify_checksum)
    return Runtime(manifest, params, runtime_config(manifest), str(directory), forward=forward)
