"""The onboard runtime: load an exported artifact and plan one velocity command per call, numpy only.

This module is the runtime's entry point and re-exports its public names; the code lives in modules that
mirror the JAX planner's, with the same structure and names, so a reader can diff them:

=============================  =============================================================
module                         mirrors
=============================  =============================================================
:mod:`export.kinematics`       ``jaxnav/kinematics.py`` (dynamic window, arcs with sinc, steps, the rollout)
:mod:`export.geometry`         ``jaxnav/geometry.py`` (signed distances to unpadded clutter)
:mod:`export.features`         ``jaxnav/features.py`` (``joint_state``, ``occupancy_map``)
:mod:`export.danger`           ``jaxnav/danger.py`` (``approach_excess``, ``approach_cost``, ``observed_facing``)
:mod:`export.dwa`              ``Planner.candidates`` / ``Planner.admissible`` of ``jaxnav/planner.py``
:mod:`export.value_networks`   ``jaxnav/value_networks.py`` (the forward passes; SARL rearranged once)
:mod:`export.decide`           ``Planner`` of ``jaxnav/planner.py``: :class:`Runtime`, ``constant_velocity_lookahead``
                               -> ``values`` / ``scores`` -> ``masked_argmax`` -> at-goal brake (``Planner.decide``)
:mod:`export.loading`          the artifact's contract: manifest schema, weights (safetensors), checksums
=============================  =============================================================

The runtime must import and run without JAX (``tests/test_export_runtime.py`` proves it with an import
blocker; ``tests/test_layers.py`` checks every import of ``export/``). It repeats the JAX planner's math step
for step, in float32; :mod:`export.decide` lists where it differs (input representation and safety guards).
"""

from __future__ import annotations

from export.decide import PLAUSIBLE_FACTOR, Lookahead, PlanResult, Runtime, RuntimeConfig, masked_argmax
from export.errors import ArtifactError, InvalidInput
from export.geometry import Clutter
from export.kinematics import apply_action, dynamic_window
from export.loading import (
    BACKENDS,
    DANGER_DEFAULTS,
    FEATURE_VERSION,
    LIMIT_FIELDS,
    MANIFEST,
    PLANNER_FIELDS,
    REQUIRED_KEYS,
    REWARD_FIELDS,
    SCHEMA,
    SCHEMA_VERSION,
    load_artifact,
    parse_safetensors,
    read_artifact_file,
    read_safetensors,
    sha256_file,
)
from export.types import ObstaclesInput, Robot, RobotInput, Workers, WorkersInput

__all__ = [
    "ArtifactError",
    "BACKENDS",
    "Clutter",
    "DANGER_DEFAULTS",
    "FEATURE_VERSION",
    "InvalidInput",
    "LIMIT_FIELDS",
    "Lookahead",
    "MANIFEST",
    "ObstaclesInput",
    "PLANNER_FIELDS",
    "PLAUSIBLE_FACTOR",
    "PlanResult",
    "REQUIRED_KEYS",
    "REWARD_FIELDS",
    "Robot",
    "RobotInput",
    "Runtime",
    "RuntimeConfig",
    "SCHEMA",
    "SCHEMA_VERSION",
    "Workers",
    "WorkersInput",
    "apply_action",
    "dynamic_window",
    "load_artifact",
    "masked_argmax",
    "parse_safetensors",
    "read_artifact_file",
    "read_safetensors",
    "sha256_file",
]
