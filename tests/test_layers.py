"""The packages form one-way layers: a module imports only from its own layer or the ones below it.

From the bottom up:

0. ``jaxnav`` core: every module of ``jaxnav/`` except the command line (geometry, kinematics, ORCA,
   planner, value networks, ...).
1. ``configs``: the preset loader (config data for the layers above; the core takes plain parameters).
2. ``envs``: the environments, their episode log and summaries (:mod:`envs.episodes`) and the DWA driver
   every layer above shares (:mod:`envs.dwa`).
3. ``training``: the trainer, checkpoints and run directories (:func:`training.run.load_run`).
4. ``eval``: evaluations of scripted methods and of trained runs.
5. ``export``: the exporter (``artifact.py``, ``onnx_export.py``) turns a trained run into an artifact.
   Every other module of ``export/`` is the onboard runtime: it imports no JAX-side library (jax, flax,
   optax, orbax, ...), nothing from the layers below and none of the exporter modules.
6. the command line (``jaxnav/cli.py``, ``jaxnav/__main__.py``): the application; it may import
   everything (lazily, so ``jaxnav --help`` stays fast). ``configs/maps/make_site_example.py``, which
   regenerates the shipped example map from a generated layout, is an application too.

Every import is checked, those inside functions included. ``tests/`` and ``benchmarks/`` are
applications of the layers and are not checked.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("jaxnav", "configs", "envs", "training", "eval", "export", "cli")
# applications: the command line, and the script that regenerates the shipped example map from a generated layout
APPLICATION = {"jaxnav.cli", "jaxnav.__main__", "configs.maps.make_site_example"}
EXPORTER = {"export.artifact", "export.onnx_export"}  # the JAX side of export/
JAX_SIDE = {"jax", "jaxlib", "flax", "optax", "orbax", "chex", "brax", "mujoco.mjx"}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str | None:
    """The layer of a project module, ``None`` for a module outside the layered packages."""
    if module in APPLICATION or any(module.startswith(m + ".") for m in APPLICATION):
        return "cli"
    top = module.split(".")[0]
    return top if top in LAYERS else None


def imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``path`` (relative imports resolved), nested ones included."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            found.append((node.lineno, base))
            # ``from export import artifact`` imports the module export.artifact
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names if alias.name != "*"]
    return found


def modules() -> list[Path]:
    return sorted(p for layer in LAYERS[:-1] for p in (ROOT / layer).rglob("*.py"))


def violations(path: Path) -> list[str]:
    module = module_name(path)
    layer = layer_of(module)
    onboard = layer == "export" and module not in EXPORTER
    bad = []
    for line, name in imports(path):
        where = f"{path.relative_to(ROOT)}:{line}: {module} ({layer}) imports {name}"
        target = layer_of(name)
        if onboard and any(name == lib or name.startswith(lib + ".") for lib in JAX_SIDE):
            bad.append(f"{where}: the onboard runtime imports no JAX-side library")
        elif onboard and target is not None and target != "export":
            bad.append(f"{where}: the onboard runtime imports nothing from {target}")
        elif onboard and name in EXPORTER:
            bad.append(f"{where}: the onboard runtime imports none of the exporter modules")
        elif target is not None and LAYERS.index(target) > LAYERS.index(layer):
            bad.append(f"{where}: {target} sits above {layer}")
    return bad


def test_every_layered_module_is_found_and_parsed():
    found = {module_name(p) for p in modules()}
    assert {"jaxnav.planner", "envs.site", "training.trainer", "eval.lab", "export.artifact", "jaxnav.cli"} <= found
    assert layer_of("jaxnav.cli") == "cli" and layer_of("jaxnav.planner") == "jaxnav"
    assert layer_of("numpy") is None and layer_of("export.runtime") == "export"


@pytest.mark.parametrize("path", modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_down_the_layers(path):
    bad = violations(path)
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_the_check_catches_upward_and_onboard_imports(tmp_path, monkeypatch):
    """The rule itself: an upward import (also inside a function) and a JAX import onboard are reported."""
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "envs").mkdir()
    (tmp_path / "export").mkdir()
    (tmp_path / "envs" / "bad.py").write_text("def f():\n    from eval import lab\n")
    (tmp_path / "export" / "onboard.py").write_text("import jax.numpy as jnp\nfrom . import artifact\n")
    (tmp_path / "export" / "artifact.py").write_text("import jax\nfrom training.run import load_run\n")
    assert any("envs.bad (envs) imports eval" in v for v in violations(tmp_path / "envs" / "bad.py"))
    onboard = violations(tmp_path / "export" / "onboard.py")
    assert any("JAX-side" in v for v in onboard) and any("exporter" in v for v in onboard)
    assert violations(tmp_path / "export" / "artifact.py") == []
