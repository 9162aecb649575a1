"""The README and the docs pages stay true: the example runs, the links resolve, the commands are CI's.

- Every ```python block of ``README.md`` runs, in order, as one script in a subprocess from the repository root
  (so the example cannot rot). It compiles a site env and a planner, so it is marked slow; it uses the
  command line's persistent compile cache, so a second run is quick.
- Every relative link in ``README.md`` and ``docs/*.md`` points to a file or folder that exists.
- The README's two commands are exactly the install-and-run one and ``.ci/run``'s test command, and the fast
  tier it names is that test command with ``-m "not slow"``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
MAIN_COMMAND = "pip install -e . && jaxnav quickstart"
EXAMPLE_TIMEOUT_S = 600

FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def blocks(text: str, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(text) if lang == language]


def ci_test_command() -> str:
    """The last command line of ``.ci/run`` (the script runs exactly the README's test command)."""
    lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    commands = [line for line in lines if line and not line.startswith(("#", "set ", "cd "))]
    return commands[-1]


def test_readme_has_a_python_example():
    assert blocks(README.read_text(), "python"), "README.md has no ```python block"


@pytest.mark.slow
def test_readme_python_blocks_run(tmp_path):
    script = tmp_path / "readme_example.py"
    script.write_text("\n\n".join(blocks(README.read_text(), "python")))
    env = dict(os.environ)
    if env.get("JAXNAV_COMPILE_CACHE", "") != "off":
        env.setdefault(
            "JAX_COMPILATION_CACHE_DIR",
            env.get("JAXNAV_COMPILE_CACHE") or str(Path.home() / ".cache" / "jaxnav" / "xla"),
        )
    result = subprocess.run(
        [sys.executable, str(script)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=EXAMPLE_TIMEOUT_S
    )
    assert result.returncode == 0, f"the README's Python example failed:\n{result.stdout}\n{result.stderr[-4000:]}"


def test_readme_commands_are_the_main_job_and_ci_test_command():
    bash = [line.strip() for block in blocks(README.read_text(), "bash") for line in block.splitlines()]
    test_command = ci_test_command()
    assert test_command == 'pip install -e ".[test]" && python -m pytest -q -n auto --dist loadfile'
    assert bash[:2] == [MAIN_COMMAND, test_command], f"the README's two commands changed: {bash[:2]}"
    fast_tier = test_command.split(" && ", 1)[1] + ' -m "not slow"'
    assert f"`{fast_tier}`" in README.read_text(), f"the README does not name the fast tier as {fast_tier}"


@pytest.mark.parametrize("page", PAGES, ids=[p.relative_to(ROOT).as_posix() for p in PAGES])
def test_relative_links_resolve(page):
    text = FENCE.sub("", page.read_text())  # links inside code blocks are not links
    missing = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL (http:, mailto:, ...) or an anchor on the same page
        path = target.split("#", 1)[0]
        if not (page.parent / path).resolve().exists():
            missing.append(target)
    assert not missing, f"{page.relative_to(ROOT)} links to missing files: {missing}"


def test_docs_pages_exist():
    names = {p.name for p in PAGES}
    for name in ("architecture.md", "cli.md", "metrics.md", "runtime.md", "differences.md", "benchmarks.md"):
        assert name in names, f"docs/{name} is missing"
