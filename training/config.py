"""Typed training configuration: OmegaConf structured schemas that YAML presets are merged into.

Unknown keys and wrongly typed values are rejected by OmegaConf with the offending key named; the
ranges are checked in :func:`validate`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, OmegaConf

OPTIMIZERS = ("sgd", "adam")


@dataclass
class EnvSection:
    scenario: str = "circle_crossing"
    max_humans: int = 5
    kinematics: str = "holonomic"
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class PlannerSection:
    network: str = "sarl"
    network_options: dict[str, Any] = field(default_factory=dict)
    candidates: str = "crowdnav"
    lookahead: str = "privileged"
    lattice_speeds: int = 8
    lattice_omegas: int = 10
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class ImitationSection:
    episodes: int = 3000  # ORCA demonstrations
    safety_space: float = 0.15
    epochs: int = 50
    batch_size: int = 100
    learning_rate: float = 0.01
    optimizer: str = "sgd"
    momentum: float = 0.9
    parallel_envs: int = 1000


@dataclass
class ReinforcementSection:
    episodes: int = 10000
    parallel_envs: int = 50  # episodes collected per iteration
    updates_per_iteration: int = 100
    batch_size: int = 100
    learning_rate: float = 0.001
    optimizer: str = "sgd"
    momentum: float = 0.9
    epsilon_start: float = 0.5
    epsilon_end: float = 0.1
    epsilon_decay: int = 4000  # episodes
    target_update_interval: int = 50  # episodes
    capacity: int = 100000


@dataclass
class EvalSection:
    val_episodes: int = 100
    val_interval: int = 1000  # episodes
    test_episodes: int = 500


@dataclass
class TrainConfig:
    name: str = "sarl"
    seed: int = 0
    env: EnvSection = field(default_factory=EnvSection)
    planner: PlannerSection = field(default_factory=PlannerSection)
    imitation: ImitationSection = field(default_factory=ImitationSection)
    rl: ReinforcementSection = field(default_factory=ReinforcementSection)
    eval: EvalSection = field(default_factory=EvalSection)
    checkpoint_interval: int = 20  # RL iterations between checkpoints
    devices: int = 1  # local devices the environments are sharded over (0 = all)


def structured(config: DictConfig | dict) -> DictConfig:
    """Merge ``config`` into the schema (type- and key-checked) and validate the ranges."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(TrainConfig), config)
    except Exception as error:  # omegaconf raises ValidationError / ConfigKeyError subclasses
        raise ValueError(f"invalid training config: {error}") from None
    validate(merged)
    return merged


def validate(config: DictConfig) -> None:
    def positive(path: str, allow_zero: bool = False):
        value = OmegaConf.select(config, path)
        if value < 0 or (value == 0 and not allow_zero):
            raise ValueError(f"{path} must be {'>= 0' if allow_zero else '> 0'}, got {value}")

    for path in ("imitation.batch_size", "imitation.parallel_envs", "imitation.learning_rate",
                 "rl.parallel_envs", "rl.batch_size", "rl.learning_rate", "rl.capacity",
                 "rl.target_update_interval", "rl.epsilon_decay", "eval.val_interval", "checkpoint_interval"):
        positive(path)
    for path in ("imitation.episodes", "imitation.epochs", "rl.episodes", "rl.updates_per_iteration",
                 "eval.val_episodes", "eval.test_episodes"):
        positive(path, allow_zero=True)
    for path in ("imitation.optimizer", "rl.optimizer"):
        if OmegaConf.select(config, path) not in OPTIMIZERS:
            raise ValueError(f"{path} must be one of {OPTIMIZERS}, got {OmegaConf.select(config, path)!r}")
    for path in ("rl.epsilon_start", "rl.epsilon_end"):
        value = OmegaConf.select(config, path)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{path} must be in [0, 1], got {value}")
    if config.devices < 0:
        raise ValueError(f"devices must be >= 0 (0 = all local devices), got {config.devices}")
    if config.imitation.episodes == 0 and config.rl.episodes == 0:
        raise ValueError("nothing to train: imitation.episodes and rl.episodes are both 0")
