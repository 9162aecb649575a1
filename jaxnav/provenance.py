"""What made a result: commit, device, versions and time, written into every results file."""

from __future__ import annotations

import datetime
import functools
import platform
import subprocess
from pathlib import Path

import jax


@functools.lru_cache(maxsize=None)
def git_commit(path: str | Path | None = None) -> str:
    """The checkout's short commit (``+dirty`` with uncommitted changes to tracked files), read once per
    process: the code a long run imported at its start, not what the checkout holds when it writes."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=path or Path(__file__).resolve().parent,
        )
        commit = out.stdout.strip() if out.returncode == 0 else "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=5, cwd=path or Path(__file__).resolve().parent)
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
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
