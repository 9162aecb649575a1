"""Typed errors of the export package and the onboard runtime (numpy only, no JAX)."""

from __future__ import annotations


class ExportError(Exception):
    """Base class of every error raised by ``export``."""


class InvalidInput(ExportError, ValueError):
    """A planner input (robot state, workers, obstacles) is malformed: shape, NaN / inf, range, unknown key, stale."""


class ArtifactError(ExportError, ValueError):
    """An artifact cannot be used: missing files or keys, wrong schema, incompatible version, checksum mismatch."""


class NodeConfigError(ExportError, ValueError):
    """A setting of the rover node (``export/node_core.py``, ``export/ros2_node.py``) is missing or out of range."""


def short_repr(value, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters, for error messages about arbitrary input."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
