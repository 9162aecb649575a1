"""Typed training configuration: OmegaConf structured schemas that YAML presets are merged into.

Unknown keys and wrongly typed values are rejected by OmegaConf with the offending key named; the
ranges are checked in :func:`validate`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, OmegaConf

from jaxnav import value_backends

OPTIMIZERS = ("sgd", "adam")
SCENARIOS = ("circle_crossing", "square_crossing", "site")
DEMONSTRATORS = ("orca", "dwa")
KL_MODES = ("shift", "softmax")
ALGORITHMS = ("episodic", "parallel")


@dataclass
class SiteSection:
    """Static structure of the construction site (``scenario: site``; see envs/site.py)."""

    num_clutter_entities: int = 8
    sensing: bool = True
    occlusion: bool = True
    tasks: list[str] = field(default_factory=lambda: ["send", "summon", "accompany"])
    layout_pool: int = 16  # feasible layouts generated per phase (train / val / test pools are disjoint)


@dataclass
class EnvSection:
    scenario: str = "circle_crossing"  # CrowdNav crossing, or "site"
    max_workers: int = 5  # workers the env pads to: CrowdNav's crowd (its max_humans) or the site's workers (1-4)
    kinematics: str = "holonomic"  # the site robot is always a unicycle
    params: dict[str, Any] = field(default_factory=dict)
    site: SiteSection = field(default_factory=SiteSection)


@dataclass
class PlannerSection:
    network: str = "sarl"
    network_options: dict[str, Any] = field(default_factory=dict)
    candidates: str = "crowdnav"
    lookahead: str = "privileged"
    lattice_speeds: int = 8
    lattice_omegas: int = 10
    reverse_speeds: int = 0  # reverse rows of the (v, omega) lattice (jaxnav.planner.window_lattice)
    value_backend: str = "xla"  # how the planner computes values when acting (jaxnav.value_backends: xla, wgmma)
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class ImitationSection:
    episodes: int = 3000  # demonstrations
    demonstrator: str = "orca"  # CrowdNav's ORCA robot (holonomic), or the DWA-only planner (any robot)
    safety_space: float = 0.15
    epochs: int = 50
    batch_size: int = 100
    learning_rate: float = 0.01
    optimizer: str = "sgd"
    momentum: float = 0.9
    parallel_envs: int = 1000


@dataclass
class ReinforcementSection:
    """Deep V-learning. ``episodic`` is CrowdNav's recipe: each iteration plays ``parallel_envs`` whole episodes
    (budget ``episodes``) and stores one-step TD targets of the successes and collisions. ``parallel`` keeps
    ``parallel_envs`` environments running across iterations (an env that finishes starts its next episode at
    once), plays ``rollout_steps`` steps of all of them per iteration and stores TD(``td_lambda``) targets of
    every step (budget ``env_steps``); see training/trainer.py."""

    algorithm: str = "episodic"
    episodes: int = 10000  # episodic: RL episodes
    env_steps: int = 0  # parallel: env steps (parallel_envs x rollout_steps per iteration)
    rollout_steps: int = 32  # parallel: steps of every env per iteration
    td_lambda: float = 0.9  # parallel: the TD(lambda) target's lambda (0: CrowdNav's one-step target)
    parallel_envs: int = 50  # episodic: episodes per iteration; parallel: environments
    updates_per_iteration: int = 100
    batch_size: int = 100
    learning_rate: float = 0.001
    optimizer: str = "sgd"
    momentum: float = 0.9
    epsilon_start: float = 0.5
    epsilon_end: float = 0.1
    epsilon_decay: int = 4000  # episodes
    target_update_interval: int = 50  # episodic: episodes (parallel: the targets use the acting model)
    capacity: int = 100000


@dataclass
class EvalSection:
    val_episodes: int = 100
    val_interval: int = 1000  # RL episodes (episodic) or env steps (parallel) between validations
    test_episodes: int = 500


@dataclass
class KLSection:
    """The policy-shift penalty ``r - weight * KL(P_reference || P)`` (training/shift.py); only active
    when a reference model is given (curriculum stages after the first)."""

    weight: float = 0.0  # the paper's lambda
    mode: str = "shift"  # positive scores by shifting (Plackett-Luce), or "softmax"
    floor: float = 0.05  # shift mode: weight of the worst admissible candidate (value units)
    temperature: float = 0.1  # softmax mode


@dataclass
class TrainConfig:
    name: str = "sarl"
    seed: int = 0
    env: EnvSection = field(default_factory=EnvSection)
    planner: PlannerSection = field(default_factory=PlannerSection)
    imitation: ImitationSection = field(default_factory=ImitationSection)
    rl: ReinforcementSection = field(default_factory=ReinforcementSection)
    eval: EvalSection = field(default_factory=EvalSection)
    kl: KLSection = field(default_factory=KLSection)
    checkpoint_interval: int = 20  # RL iterations between checkpoints
    devices: int = 1  # local devices the environments are sharded over (0 = all)


# keys renamed since configs were first written: an old config still loads, its value under the new name
RENAMED = {"env.max_humans": "env.max_workers", "planner.value_kernel": "planner.value_backend"}


def migrate(config: DictConfig | dict) -> DictConfig:
    """``config`` with every renamed key (:data:`RENAMED`) moved to its new name, with a warning; a config that
    sets both names is refused, since one of its values would be lost."""
    config = OmegaConf.create(OmegaConf.to_container(config) if isinstance(config, DictConfig) else config)
    for old, new in RENAMED.items():
        section, leaf = old.rsplit(".", 1)
        node = OmegaConf.select(config, section)
        if not isinstance(node, DictConfig) or leaf not in node:
            continue
        if OmegaConf.select(config, new) is not None:
            raise ValueError(f"invalid training config: {old} was renamed {new}; this config sets both")
        warnings.warn(f"config key {old} was renamed {new}; reading it as {new}", DeprecationWarning, stacklevel=3)
        OmegaConf.update(config, new, node.pop(leaf), merge=False)
    return config


def structured(config: DictConfig | dict) -> DictConfig:
    """Merge ``config`` into the schema (type- and key-checked, renamed keys migrated) and validate the ranges."""
    try:
        config = migrate(config)
    except ValueError:
        raise
    except Exception as error:
        raise ValueError(f"invalid training config: {error}") from None
    try:
        merged = OmegaConf.merge(OmegaConf.structured(TrainConfig), config)
    except Exception as error:  # omegaconf raises ValidationError / ConfigKeyError subclasses
        raise ValueError(f"invalid training config: {error}") from None
    validate(merged)
    return merged


FREE_FORM = ("env.params.", "planner.params.", "planner.network_options.")  # untyped: values keep their YAML type


def _non_finite(node, path: str = ""):
    """``(path, value)`` of the first non-finite float anywhere under ``node`` (free-form dicts and lists too);
    in a free-form dict (:data:`FREE_FORM`) an override ``nan`` / ``inf`` stays a string, so it counts there too."""
    if isinstance(node, str) and path.startswith(FREE_FORM):
        try:
            node = float(node)
        except ValueError:
            return None
    if isinstance(node, float):
        return None if math.isfinite(node) else (path, node)
    if isinstance(node, dict):
        items = node.items()
    elif isinstance(node, list):
        items = enumerate(node)
    else:
        return None
    for key, value in items:
        found = _non_finite(value, f"{path}.{key}" if path else str(key))
        if found:
            return found
    return None


def validate(config: DictConfig) -> None:
    """Refuse out-of-range settings with the key named. Every number of the config (``env.params``,
    ``planner.params`` and ``planner.network_options`` included) must be finite: NaN passes every comparison
    below, and neither NaN nor infinity is a setting."""
    found = _non_finite(OmegaConf.to_container(config, resolve=True))
    if found:
        raise ValueError(f"{found[0]} must be a finite number, got {found[1]}")

    def positive(path: str, allow_zero: bool = False):
        value = OmegaConf.select(config, path)
        if value < 0 or (value == 0 and not allow_zero):
            raise ValueError(f"{path} must be {'>= 0' if allow_zero else '> 0'}, got {value}")

    for path in (
        "imitation.batch_size",
        "imitation.parallel_envs",
        "imitation.learning_rate",
        "rl.parallel_envs",
        "rl.batch_size",
        "rl.learning_rate",
        "rl.capacity",
        "rl.target_update_interval",
        "rl.rollout_steps",
        "rl.epsilon_decay",
        "eval.val_interval",
        "checkpoint_interval",
    ):
        positive(path)
    for path in (
        "imitation.episodes",
        "imitation.epochs",
        "rl.episodes",
        "rl.env_steps",
        "rl.updates_per_iteration",
        "eval.val_episodes",
        "eval.test_episodes",
    ):
        positive(path, allow_zero=True)
    for path in ("imitation.optimizer", "rl.optimizer"):
        if OmegaConf.select(config, path) not in OPTIMIZERS:
            raise ValueError(f"{path} must be one of {OPTIMIZERS}, got {OmegaConf.select(config, path)!r}")
    for path in ("imitation.momentum", "rl.momentum"):
        value = OmegaConf.select(config, path)
        if not 0.0 <= value < 1.0:
            raise ValueError(f"{path} must be in [0, 1), got {value}")
    for path in ("kl.weight", "kl.floor", "imitation.safety_space", "planner.reverse_speeds"):
        positive(path, allow_zero=True)
    for path in ("env.max_workers", "planner.lattice_speeds", "planner.lattice_omegas"):
        positive(path)
    if config.env.site.num_clutter_entities < 0:
        raise ValueError(f"env.site.num_clutter_entities must be >= 0, got {config.env.site.num_clutter_entities}")
    positive("kl.temperature")
    for path in ("rl.epsilon_start", "rl.epsilon_end"):
        value = OmegaConf.select(config, path)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{path} must be in [0, 1], got {value}")
    choices = (
        ("env.scenario", SCENARIOS),
        ("imitation.demonstrator", DEMONSTRATORS),
        ("kl.mode", KL_MODES),
        ("rl.algorithm", ALGORITHMS),
        ("planner.value_backend", value_backends.names()),
    )
    for path, allowed in choices:
        if OmegaConf.select(config, path) not in allowed:
            raise ValueError(f"{path} must be one of {allowed}, got {OmegaConf.select(config, path)!r}")
    if config.env.scenario == "site" and config.env.kinematics != "unicycle":
        raise ValueError(
            f"the site robot is a unicycle (Husky); set env.kinematics=unicycle, got {config.env.kinematics!r}"
        )
    if config.env.scenario == "site" and config.env.site.layout_pool < 1:
        raise ValueError(f"env.site.layout_pool must be >= 1, got {config.env.site.layout_pool}")
    if config.kl.weight < 0 or config.kl.floor <= 0 or config.kl.temperature <= 0:
        raise ValueError(f"kl.weight must be >= 0 and kl.floor, kl.temperature > 0, got {dict(config.kl)}")
    if config.imitation.demonstrator == "orca" and config.env.kinematics != "holonomic" and config.imitation.episodes:
        raise ValueError(
            "the ORCA demonstrator drives a holonomic robot; use imitation.demonstrator=dwa for "
            f"env.kinematics={config.env.kinematics!r}"
        )
    if config.devices < 0:
        raise ValueError(f"devices must be >= 0 (0 = all local devices), got {config.devices}")
    if not 0.0 <= config.rl.td_lambda <= 1.0:
        raise ValueError(f"rl.td_lambda must be in [0, 1], got {config.rl.td_lambda}")
    budget = "rl.env_steps" if config.rl.algorithm == "parallel" else "rl.episodes"
    if config.imitation.episodes == 0 and OmegaConf.select(config, budget) == 0:
        raise ValueError(f"nothing to train: imitation.episodes and {budget} are both 0")
