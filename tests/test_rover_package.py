"""The rover side installs on its own (``pip install ./export``): its declared dependencies cover every library
the onboard modules import, and none of them is on the JAX side."""

from __future__ import annotations

import ast
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXPORT = ROOT / "export"
EXPORTER = {
    "artifact.py",
    "onnx_export.py",
}  # the JAX-side exporter: it imports JAX (inside functions) only when called
JAX_SIDE = {"jax", "jaxlib", "flax", "optax", "orbax", "chex", "brax", "mujoco"}
ROS = {
    "rclpy",
    "rcl_interfaces",
    "std_msgs",
    "sensor_msgs",
    "geometry_msgs",
    "nav_msgs",
    "diagnostic_msgs",
}  # from the ROS 2 install, not PyPI
IMPORT_NAMES = {
    "onnxruntime": "onnxruntime",
    "safetensors": "safetensors",
    "scipy": "scipy",
    "numpy": "numpy",
    "rosbags": "rosbags",
}


def rover_project() -> dict:
    return tomllib.loads((EXPORT / "pyproject.toml").read_text())["project"]


def requirement_names(requirements) -> set[str]:
    names = set()
    for requirement in requirements:
        name = requirement.split(";")[0]
        for mark in "<>=!~[ ":
            name = name.split(mark)[0]
        names.add(name.strip().lower())
    return names


def third_party_imports(path: Path) -> set[str]:
    """Top-level names of the non-stdlib, non-project modules ``path`` imports (nested imports included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module.split(".")[0])
    return {name for name in found if name not in sys.stdlib_module_names and name != "export"}


def test_the_rover_package_declares_only_numpy_side_dependencies():
    project = rover_project()
    required = requirement_names(project["dependencies"])
    optional = set().union(*(requirement_names(group) for group in project["optional-dependencies"].values()))
    assert {"numpy", "scipy", "safetensors"} <= required
    assert not (required | optional) & JAX_SIDE, "the rover package must not pull the JAX stack"
    settings = tomllib.loads((EXPORT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert settings["packages"] == ["export"] and settings["package-dir"] == {"export": "."}
    assert project["scripts"]["jaxnav-ros2"] == "export.ros2_node:main"


def test_every_onboard_import_is_declared():
    """A module of the rover package that imports a library its pyproject does not declare would break on the
    rover; the JAX-side exporter modules are excused (they are installed but only run on a training machine)."""
    project = rover_project()
    declared = requirement_names(project["dependencies"]) | set().union(
        *(requirement_names(group) for group in project["optional-dependencies"].values())
    )
    allowed = {IMPORT_NAMES[name] for name in declared if name in IMPORT_NAMES} | ROS
    modules = sorted(p for p in EXPORT.glob("*.py") if p.name not in EXPORTER)
    assert len(modules) >= 10
    undeclared = {p.name: sorted(third_party_imports(p) - allowed) for p in modules}
    assert not {name: libs for name, libs in undeclared.items() if libs}, undeclared
