"""What made a result: commit, device, versions and time, written into every results file."""

from __future__ import annotations

import datetime
import functools
import os
import platform
import subprocess
from pathlib import Path

import jax

SOURCE_ROOT = Path(__file__).resolve().parent.parent  # the checkout (or unpacked tree) this jaxnav is imported from


def _git(args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], capture_output=True, text=True, timeout=5, cwd=cwd)


@functools.cache
def git_commit(path: str | Path | None = None) -> str:
    """The checkout's short commit (``+dirty`` with uncommitted changes to tracked files), read once per
    process: the code a long run imported at its start, not what the checkout holds when it writes.

    ``$JAXNAV_COMMIT``, if set, is returned as is: a tree unpacked from ``git archive`` (as for an A/B
    timing of two commits) has no history of its own and can name its commit that way. A tree that is not the root of its
    git checkout (unpacked inside another repository) is ``"unknown"``, never the enclosing repository's
    commit, which is other code."""
    override = os.environ.get("JAXNAV_COMMIT")
    if override:
        return override
    root = Path(path).resolve() if path else SOURCE_ROOT
    try:
        top = _git(["rev-parse", "--show-toplevel"], root)
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != root:
            return "unknown"
        out = _git(["rev-parse", "--short", "HEAD"], root)
        commit = out.stdout.strip() if out.returncode == 0 else "unknown"
        dirty = _git(["status", "--porcelain", "--untracked-files=no"], root)
        return commit + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def device_description() -> str:
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    return f"{len(devices)} x {', '.join(kinds)} ({jax.default_backend()})"


def provenance() -> dict:
    return {
        "commit": git_commit(),
        "device": device_description(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host": platform.node(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
