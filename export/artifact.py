"""Exporter: a trained run (or any planner + parameters) -> a versioned artifact directory.

An artifact is a directory with

* ``weights.safetensors``: the value network's parameters, float32, named by their ``"/"``-joined
  Flax paths (``mlp1/dense_0/kernel``, kernels ``(in, out)``; LSTM tensors in PyTorch layout);
* ``manifest.json``: everything the numpy runtime (:mod:`export.runtime`) needs to rebuild the
  planner's decision exactly: schema and schema version, network name and config, feature-transform
  version, candidate-set definition, DWA sampling, kinematic limits, robot radius and ``v_pref``,
  time step, planner parameters (margins, horizons, gamma), the lookahead model (always
  ``constant_velocity`` on the rover; the trained one is recorded; ``moving_goal_lead``, the seconds
  a moving goal such as the accompany follow point is led by, from the site's ``accompany_goal_lead``,
  0 for CrowdNav-trained runs and older artifacts), the reward terms the
  constant-velocity lookahead uses (with the site's dangerous-approach term, ``danger_penalty`` and its
  limits, for site-trained runs), input limits (max workers, staleness), whether the DWA
  worker check is on (``worker_check``: on unless the caller opts out, with :data:`envs.dwa.DWA_DEFAULTS` where
  the run had none), training provenance (strict JSON: non-finite values as ``null``), the SHA-256 of the
  weights file and, in ``integrity``, the manifest's own digest (:mod:`export.manifest`: one signed unit);
* optionally (``onnx=True``, ``jaxnav export --onnx``) ``value_net.onnx``: the value network converted
  by jax2onnx and checked against JAX (:mod:`export.onnx_export`), described in the manifest's
  ``"onnx"`` section (``null`` without it) for the onnxruntime backend (:mod:`export.onnx_backend`).

The manifest is checked against the schema of :mod:`export.manifest` before anything is written, and a run
whose parameters hold NaN or inf is refused. This module uses JAX / Flax (it reads checkpoints); the runtime
does not.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from export import manifest as schema
from export.errors import ArtifactError
from export.manifest import (
    DANGER_DEFAULTS,
    FEATURE_VERSION,
    LIMIT_FIELDS,
    MANIFEST,
    PLANNER_FIELDS,
    REWARD_FIELDS,
    SCHEMA,
    SCHEMA_VERSION,
)

WEIGHTS_FILE = "weights.safetensors"
_MODULE_FIELDS_SKIPPED = ("parent", "name", "dtype", "param_dtype")


def _json_value(value):
    if isinstance(value, (tuple, list)):
        return [_json_value(v) for v in value]
    if isinstance(value, (np.generic, np.ndarray)) or hasattr(value, "dtype"):
        return np.asarray(value).item()
    return value


def network_config(network) -> dict:
    """The module fields that rebuild ``network`` (dtypes excluded) plus its ``input_dim``."""
    config = {
        f.name: _json_value(getattr(network, f.name))
        for f in dataclasses.fields(network)
        if f.name not in _MODULE_FIELDS_SKIPPED
    }
    config["input_dim"] = int(network.input_dim)
    return config


def flatten_params(net_params) -> dict[str, np.ndarray]:
    """Flax params ``{'params': {...}}`` -> ``{"mlp1/dense_0/kernel": float32 array}``."""
    from flax import traverse_util

    tree = net_params["params"] if "params" in net_params else net_params
    flat = traverse_util.flatten_dict(dict(tree), sep="/")
    return {k: np.ascontiguousarray(np.asarray(v, dtype=np.float32)) for k, v in flat.items()}


def _scalar(x) -> float:
    return float(np.asarray(x).item())


def refuse_non_finite(tensors: dict[str, np.ndarray], what: str = "the parameters") -> None:
    """Raise :class:`ArtifactError` when a parameter tensor holds NaN or inf (a diverged run is not exported)."""
    bad = sorted(k for k, v in tensors.items() if not np.all(np.isfinite(v)))
    if bad:
        shown = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
        raise ArtifactError(
            f"refusing to export {what}: {len(bad)} parameter tensor(s) hold NaN or inf ({shown}); the run diverged, "
            "export an earlier checkpoint (--step) or retrain"
        )


def with_worker_check(plan_params, enabled: bool = True):
    """``(plan_params, manifest section)``: an exported policy's DWA worker check, on unless ``enabled`` is ``False``.

    A run whose ``worker_horizon`` is 0 (its check off, as the quickstart's) gets :data:`envs.dwa.DWA_DEFAULTS`'
    horizon and margin, so the rover keeps its margin to workers propagated at constant velocity; a run with a
    check keeps its own; ``enabled=False`` exports the check off (``worker_horizon`` 0)."""
    from envs.dwa import DWA_DEFAULTS

    if not enabled:
        return plan_params.replace(worker_horizon=np.float32(0.0)), {
            "enabled": False,
            "source": "turned off by the exporter's caller (worker_check=False)",
        }
    if _scalar(plan_params.worker_horizon) > 0:
        return plan_params, {"enabled": True, "source": "the run's planner parameters"}
    horizon, margin = DWA_DEFAULTS["worker_horizon"], DWA_DEFAULTS["worker_margin"]
    return plan_params.replace(worker_horizon=np.float32(horizon), worker_margin=np.float32(margin)), {
        "enabled": True,
        "source": (
            f"envs.dwa.DWA_DEFAULTS (worker_horizon {horizon:g} s, worker_margin {margin:g} m): "
            "the run's planner parameters had the check off"
        ),
    }


def build_manifest(
    *,
    network_name: str,
    network,
    planner,
    plan_params,
    env_params,
    max_workers: int,
    weights_sha256: str,
    tensors: dict,
    trained_lookahead: str | None = None,
    training: dict | None = None,
    worker_check: dict | None = None,
) -> dict:
    """The manifest of an export (unsealed: :func:`export.manifest.seal` records its digest)."""
    from training.strict_json import sanitize  # the exporter's training side (the rover install has no training/)

    dtype = str(np.dtype(getattr(network, "dtype", np.float32)))
    trained_lookahead = trained_lookahead or planner.lookahead_mode
    look_note = (
        "the rover predicts workers at constant velocity; this run trained with the privileged lookahead "
        "(true simulator next states), so on the rover its values are used under constant_velocity"
        if trained_lookahead == "privileged"
        else "same lookahead as in training"
    )
    limits = env_params.robot_limits
    manifest = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "network": {
            "name": network_name,
            "class": type(network).__name__,
            "config": network_config(network),
            "param_count": int(sum(v.size for v in tensors.values())),
            "trained_compute_dtype": dtype,
            "runtime_dtype": "float32",
        },
        "features": {
            "version": FEATURE_VERSION,
            "name": "crowdnav_joint_state" + ("+occupancy_map" if getattr(network, "with_om", False) else ""),
            "kinematics": planner.feature_kinematics,
            "joint_state": [
                "dg",
                "v_pref",
                "theta",
                "radius",
                "vx",
                "vy",
                "px1",
                "py1",
                "vx1",
                "vy1",
                "radius1",
                "da",
                "radius_sum",
            ],
            "frame": "robot-centred, x axis towards the goal (CrowdNav rotate)",
        },
        "candidates": {
            "set": planner.candidate_set,
            "kinematics": planner.kinematics,
            "num_candidates": planner.num_candidates,
            "brake_index": 0,
            "speed_samples": planner.speed_samples,
            "rotation_samples": planner.rotation_samples,
            "lattice_speeds": planner.lattice_speeds,
            "lattice_omegas": planner.lattice_omegas,
            "reverse_speeds": planner.reverse_speeds,
            "command": {
                "holonomic": "(vx, vy) world frame",
                "rotate_then_move": "(v, rotation)",
                "unicycle": "(v, omega)",
            }[planner.kinematics],
        },
        "dwa": {"step_samples": planner.step_samples, "horizon_samples": planner.horizon_samples},
        "kinematic_limits": {f: _scalar(getattr(limits, f)) for f in LIMIT_FIELDS},
        "robot": {"radius": _scalar(env_params.robot_radius), "v_pref": _scalar(env_params.robot_v_pref)},
        "time_step": _scalar(env_params.time_step),
        "gamma": _scalar(plan_params.gamma),
        "planner_params": {f: _scalar(getattr(plan_params, f)) for f in PLANNER_FIELDS},
        "lookahead": {
            "model": "constant_velocity",
            "trained_with": trained_lookahead,
            "note": look_note,
            "moving_goal_lead": _scalar(getattr(env_params, "accompany_goal_lead", 0.0)),
        },
        "reward": {
            **{f: _scalar(getattr(env_params, f)) for f in REWARD_FIELDS},
            **{f: _scalar(getattr(env_params, f)) for f in DANGER_DEFAULTS if hasattr(env_params, f)},
        },
        "limits": {"max_workers": int(max_workers), "max_robot_age": 0.3, "max_workers_age": 0.5},
        "weights": {
            "file": WEIGHTS_FILE,
            "format": "safetensors",
            "sha256": weights_sha256,
            "tensors": {k: {"shape": list(v.shape), "dtype": "float32"} for k, v in sorted(tensors.items())},
        },
        "worker_check": worker_check
        or {"enabled": _scalar(plan_params.worker_horizon) > 0, "source": "the planner parameters given"},
        "training": sanitize(training or {})[0],  # the manifest is strict JSON
        "onnx": None,
    }
    if dtype != "float32":
        manifest["network"]["note"] = f"trained with {dtype} compute; the runtime computes in float32"
    return manifest


def write_artifact(
    out_dir,
    *,
    network_name: str,
    planner,
    plan_params,
    env_params,
    net_params,
    max_workers: int,
    trained_lookahead: str | None = None,
    training: dict | None = None,
    onnx: bool = False,
    worker_check: bool = True,
    source: str = "the parameters",
) -> Path:
    """Write ``weights.safetensors`` + ``manifest.json`` (+ ``value_net.onnx`` with ``onnx``) into ``out_dir``.

    The export carries a working DWA worker check unless ``worker_check=False`` (:func:`with_worker_check`), and
    its manifest says which. Parameters holding NaN or inf (``source`` names them in the refusal) and a manifest
    outside the schema of :mod:`export.manifest` raise :class:`ArtifactError` before anything is written; the
    manifest is sealed with its own digest and written last. With ``onnx`` the missing-package check runs
    before anything is written, and a conversion or check failure raises :class:`ArtifactError` before the
    manifest is written. Returns the directory.
    """
    from safetensors.numpy import save

    from jaxnav import value_networks

    if onnx:
        from export.onnx_export import require_onnx_export

        require_onnx_export()
    network = planner.network
    if network is None:
        raise ArtifactError("the planner has no value network to export")
    name = value_networks._canonical(network_name)
    tensors = flatten_params(net_params)
    refuse_non_finite(tensors, source)
    plan_params, check_section = with_worker_check(plan_params, worker_check)
    weights = save(tensors, metadata={"schema": SCHEMA, "network": name})
    digest = hashlib.sha256(weights).hexdigest()
    manifest = build_manifest(
        network_name=name,
        network=network,
        planner=planner,
        plan_params=plan_params,
        env_params=env_params,
        max_workers=max_workers,
        weights_sha256=digest,
        tensors=tensors,
        trained_lookahead=trained_lookahead,
        training=training,
        worker_check=check_section,
    )
    schema.check(schema.seal(manifest), "the exported manifest")  # before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if onnx:
        from export.onnx_export import onnx_section

        manifest["onnx"] = onnx_section(
            out,
            name=name,
            network=network,
            net_params=net_params,
            max_workers=max_workers,
            num_candidates=planner.num_candidates,
            weights_sha256=digest,
        )
        schema.check(schema.seal(manifest), "the exported manifest")
    _write(out / WEIGHTS_FILE, weights)
    _write(out / MANIFEST, json.dumps(manifest, indent=2, allow_nan=False).encode())
    return out


def _write(path: Path, data: bytes) -> None:
    """Write ``data`` through a temporary file and a rename (a reader never sees half a file)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def training_provenance(run_dir: Path, trainer, step) -> dict:
    from omegaconf import OmegaConf

    info: dict[str, Any] = {
        "run_dir": str(Path(run_dir).resolve()),
        "checkpoint_step": int(step),
        "config": OmegaConf.to_container(trainer.config, resolve=True),
    }
    results = Path(run_dir) / "results.json"
    if results.is_file():
        data = json.loads(results.read_text())
        info.update(
            {
                k: data[k]
                for k in ("config_name", "seed", "train_seconds", "rl_episodes", "test", "provenance")
                if k in data
            }
        )
    else:
        info["note"] = "no results.json (unfinished run): provenance of the checkpoint only"
    return info


def export_run(run_dir, out_dir, step: int | None = None, onnx: bool = False, worker_check: bool = True) -> dict:
    """Export a run directory's checkpoint (default: the latest) to ``out_dir``; returns the manifest.

    ``worker_check``: as :func:`write_artifact` (on by default, with the DWA defaults where the run had none). A
    checkpoint whose parameters hold NaN or inf is refused (:class:`ArtifactError` naming the run and step)."""
    from training.run import load_run

    if onnx:
        from export.onnx_export import require_onnx_export

        require_onnx_export()  # before loading the run: fail fast

    run_dir = Path(run_dir)
    trainer, net_params, step = load_run(run_dir, step=step)
    planner = trainer.planner
    out = write_artifact(
        out_dir,
        network_name=trainer.config.planner.network,
        planner=planner,
        plan_params=trainer.plan_params,
        env_params=trainer.env_params,
        net_params=net_params,
        max_workers=trainer.env.max_humans,
        trained_lookahead=planner.lookahead_mode,
        training=training_provenance(run_dir, trainer, step),
        onnx=onnx,
        worker_check=worker_check,
        source=f"{run_dir} (checkpoint step {step})",
    )
    return json.loads((out / MANIFEST).read_text())


BENCH_SETS = {"holonomic81": ("holonomic", "crowdnav"), "husky_lattice": ("unicycle", "lattice")}


def random_artifact(
    out_dir,
    candidate_set: str = "husky_lattice",
    network: str = "sarl",
    seed: int = 0,
    max_workers: int = 5,
    onnx: bool = False,
) -> Path:
    """An artifact of a randomly initialised network at CrowdNav's dims (for latency benchmarks and tests)."""
    import jax

    from envs.crowdnav import CrowdNavEnv
    from jaxnav import value_networks
    from jaxnav.planner import Planner, PlannerParams

    if candidate_set not in BENCH_SETS:
        raise ValueError(f"unknown candidate set {candidate_set!r}; choose one of {sorted(BENCH_SETS)}")
    kin, cset = BENCH_SETS[candidate_set]
    env = CrowdNavEnv(max_humans=max_workers, kinematics_model=kin)
    net = value_networks.make_value_network(network)
    planner = Planner(kinematics=kin, candidates=cset, lookahead="constant_velocity", network=net)
    plan_params = PlannerParams(clutter_margin=0.1, worker_margin=0.05, worker_horizon=1.0)
    params = value_networks.init_params(net, jax.random.key(seed), max_workers)
    return write_artifact(
        out_dir,
        network_name=network,
        planner=planner,
        plan_params=plan_params,
        env_params=env.make_params(),
        net_params=params,
        max_workers=max_workers,
        training={"note": "randomly initialised network (benchmark artifact, not trained)"},
        onnx=onnx,
    )
