"""YAML experiment presets (data only); typed schemas live in code. Load them with :func:`load`."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from omegaconf import DictConfig, OmegaConf


def available() -> list[str]:
    return sorted(p.name[: -len(".yaml")] for p in resources.files(__name__).iterdir() if p.name.endswith(".yaml"))


def load(name_or_path: str, overrides: list[str] | None = None) -> DictConfig:
    """Load a preset by name (``crowdnav_circle_crossing``) or a YAML path, then apply
    OmegaConf dot-list ``overrides`` such as ``env.params.num_humans=3``."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") and path.exists():
        config = OmegaConf.load(path)
    else:
        candidate = resources.files(__name__) / f"{name_or_path}.yaml"
        if not candidate.is_file():
            raise ValueError(f"unknown config {name_or_path!r}: not a YAML file, and presets are {available()}")
        config = OmegaConf.load(str(candidate))
    if overrides:
        bad = [o for o in overrides if "=" not in o]
        if bad:
            raise ValueError(f"overrides must look like key.path=value, got {bad}")
        config = OmegaConf.merge(config, OmegaConf.from_dotlist(list(overrides)))
    return config
