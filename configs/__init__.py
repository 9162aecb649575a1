"""YAML experiment presets (data only); typed schemas live in code. Load them with :func:`load`."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import yaml
from omegaconf import DictConfig, OmegaConf


def yaml_problem(error) -> str:
    """What a PyYAML error says, in one line (its problem and context, no marks)."""
    problem = getattr(error, "problem", None) or str(error).strip().splitlines()[0]
    context, mark = getattr(error, "context", None), getattr(error, "context_mark", None)
    if context and mark is not None:
        context += f" from line {mark.line + 1}, column {mark.column + 1}"
    return f"not valid YAML: {problem}" + (f" ({context})" if context else "")


def available() -> list[str]:
    return sorted(p.name[: -len(".yaml")] for p in resources.files(__name__).iterdir() if p.name.endswith(".yaml"))


def load(name_or_path: str, overrides: list[str] | None = None) -> DictConfig:
    """Load a preset by name (``crowdnav_circle_crossing``) or a YAML path, then apply
    OmegaConf dot-list ``overrides`` such as ``env.params.num_humans=3`` (list items by index:
    ``stages.1.rl.episodes=100``), one by one; an override that does not fit the config is a
    ``ValueError`` naming it."""
    path = Path(name_or_path)
    if not (path.suffix in (".yaml", ".yml") and path.exists()):
        path = resources.files(__name__) / f"{name_or_path}.yaml"
        if not path.is_file():
            raise ValueError(f"unknown config {name_or_path!r}: not a YAML file, and presets are {available()}")
    try:
        config = OmegaConf.load(str(path))
    except yaml.YAMLError as error:  # a syntax error: one line naming the file and where
        mark = getattr(error, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        raise ValueError(f"{path}: {where}{yaml_problem(error)}") from None
    return apply_overrides(config, overrides)


def apply_overrides(config: DictConfig, overrides: list[str] | None) -> DictConfig:
    """Apply OmegaConf dot-list ``overrides`` to ``config`` in place, one by one (values YAML-typed, list
    items by index); ``ValueError`` naming a malformed override or one that does not fit."""
    if not overrides:
        return config
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"overrides must look like key.path=value, got {bad}")
    for override in overrides:
        key, _, text = override.partition("=")
        try:
            value = OmegaConf.to_container(OmegaConf.from_dotlist([f"value={text}"]))["value"]
        except Exception as error:  # noqa: BLE001 - a value that is not YAML
            raise ValueError(f"override {override!r}: the value is {yaml_problem(error)}") from None
        try:
            OmegaConf.update(config, key, value, merge=True)
        except Exception as error:  # noqa: BLE001 - OmegaConf raises several types; name the override
            raise ValueError(f"override {override!r} does not fit the config: {error}") from None
    return config
