"""Orbax checkpoints of a whole training state (parameters, optimiser, target net, replay memory).

A checkpoint is ``<run>/checkpoints/<iteration>/`` with the state pytree and a small JSON of
metadata. Restoring needs a template of the same structure (built from the run's config), so a
checkpoint of another architecture, memory size or optimiser is refused with a clear error.

Every saved step also records the SHA-256 and size of each of its files in ``<step>/DIGEST_FILE``;
:func:`restore` checks them before orbax reads anything, so a flipped byte, a truncated, deleted or
added file is a :class:`CorruptCheckpointError` naming the step and the file (orbax itself restores
flipped data bytes without complaint); so is a step without its digest (deleted, or saved before digests were
recorded): nothing unverified is restored. :func:`require_finite` refuses parameters holding NaN or infinity.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from training import strict_json

MAX_TO_KEEP = 2
DIGEST_FILE = "jaxnav_digest.json"


class CorruptCheckpointError(ValueError):
    """A saved step's files differ from the digest recorded when it was saved."""


class NonFiniteError(ValueError):
    """A loss or a parameter holds NaN or infinity (a diverged run, or a corrupted state)."""


def require_finite(tree, what: str):
    """``tree`` unchanged if every floating-point leaf is finite; else :class:`NonFiniteError` naming ``what``
    and the first non-finite leaf (its key path, count and first index). Integer, boolean and key leaves pass."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if isinstance(leaf, float):
            leaf = np.float64(leaf)
        if not jnp.issubdtype(getattr(leaf, "dtype", np.int8), jnp.inexact):
            continue
        values = np.asarray(jax.device_get(leaf))
        bad = ~np.isfinite(values)
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0]) if values.ndim else ()
            raise NonFiniteError(
                f"{what}: {jax.tree_util.keystr(path) or 'the value'} holds {int(bad.sum())} non-finite value(s) "
                f"of {values.size} (first {values[first]} at index {first})"
            )
    return tree


def _manager(run_dir: Path, create: bool = True) -> ocp.CheckpointManager:
    """A checkpoint is always one process's own: under ``jax.distributed`` (a sweep over several hosts)
    the process that saves or restores does it alone, with no barrier on the others."""
    directory = Path(run_dir).absolute() / "checkpoints"
    process = {}
    if jax.process_count() > 1:
        process["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
            primary_host=jax.process_index(), active_processes={jax.process_index()}
        )
        if create:  # orbax creates the directory only when every process takes part
            directory.mkdir(parents=True, exist_ok=True)
            create = False
    options = ocp.CheckpointManagerOptions(
        max_to_keep=MAX_TO_KEEP, create=create, enable_async_checkpointing=False, **process
    )
    return ocp.CheckpointManager(directory, options=options)


def latest_step(run_dir) -> int | None:
    directory = Path(run_dir) / "checkpoints"
    if not directory.is_dir():
        return None
    with _manager(run_dir, create=False) as manager:
        return manager.latest_step()


def save(run_dir, step: int, state, metadata: dict) -> None:
    if jax.process_count() > 1:  # orbax saves host-local jax.Arrays only when every process takes part
        state = jax.tree.map(np.asarray, state)
    with _manager(run_dir) as manager:
        manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(strict_json.sanitize(metadata)[0])
            ),
            force=True,
        )
        manager.wait_until_finished()
    step_dir = _step_dir(run_dir, step)
    record = {"algorithm": "sha256", "step": int(step), "files": _file_digests(step_dir)}
    partial = step_dir / (DIGEST_FILE + ".partial")
    partial.write_text(json.dumps(record, indent=1, sort_keys=True))
    os.replace(partial, step_dir / DIGEST_FILE)  # a digest is either whole or absent


def _step_dir(run_dir, step: int) -> Path:
    return Path(run_dir).absolute() / "checkpoints" / str(int(step))


def _file_digests(step_dir: Path) -> dict:
    """``{relative path: {"size", "sha256"}}`` of every file under ``step_dir`` but the digest itself."""
    files = {}
    for path in sorted(step_dir.rglob("*")):
        name = path.relative_to(step_dir).as_posix()
        if path.is_dir() or name in (DIGEST_FILE, DIGEST_FILE + ".partial"):
            continue
        sha = hashlib.sha256()
        with path.open("rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                sha.update(block)
        files[name] = {"size": path.stat().st_size, "sha256": sha.hexdigest()}
    return files


def verify(run_dir, step: int) -> bool:
    """Check saved step ``step`` against its digest: ``True`` if it matches; :class:`CorruptCheckpointError` naming
    the first bad file, or the missing digest (an unverifiable step is never restored)."""
    step_dir = _step_dir(run_dir, step)
    if not step_dir.is_dir():
        raise ValueError(f"no checkpoint step {step} under {step_dir.parent}")

    def corrupted(name: str, why: str):
        others = sorted(set(_saved_steps(run_dir)) - {int(step)})
        hint = (
            f"; the other saved step(s) {others} are checked when restored: move {step_dir} away to use them"
            if others
            else ""
        )
        return CorruptCheckpointError(f"checkpoint step {step} is corrupted: {name} {why} (under {step_dir}){hint}")

    digest_path = step_dir / DIGEST_FILE
    if not digest_path.is_file():
        raise corrupted(
            DIGEST_FILE,
            "is missing, so the step cannot be verified (deleted, or saved before checkpoints were digested: "
            "re-train from scratch)",
        )
    try:
        expected = json.loads(digest_path.read_text())["files"]
        expected = {str(name): (int(entry["size"]), str(entry["sha256"])) for name, entry in expected.items()}
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as error:
        raise corrupted(DIGEST_FILE, f"is unreadable ({error})") from None
    for name, (size, _) in expected.items():
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise corrupted(DIGEST_FILE, f"names a file outside the step ({name!r})")
        path = step_dir / name
        if not path.is_file():
            raise corrupted(name, "is missing")
        if path.stat().st_size != size:
            raise corrupted(name, f"has {path.stat().st_size} bytes, {size} were saved (truncated or altered)")
    actual = _file_digests(step_dir)
    for name, (_, sha) in expected.items():
        if actual[name]["sha256"] != sha:
            raise corrupted(name, "does not match the SHA-256 recorded when it was saved (altered bytes)")
    extra = sorted(set(actual) - set(expected))
    if extra:
        raise corrupted(extra[0], "was not part of the saved step (added afterwards)")
    return True


def _saved_steps(run_dir) -> list[int]:
    directory = Path(run_dir).absolute() / "checkpoints"
    return [int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()] if directory.is_dir() else []


def restore(run_dir, template, step: int | None = None):
    """``(state, metadata)`` of ``step`` (default: the latest), its files verified first (:func:`verify`);
    ``ValueError`` if absent or incompatible, :class:`CorruptCheckpointError` if its files changed."""
    run_dir = Path(run_dir)
    step = latest_step(run_dir) if step is None else int(step)
    if step is None:
        raise ValueError(f"no checkpoint found under {run_dir / 'checkpoints'}")
    verify(run_dir, step)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
    try:
        with _manager(run_dir, create=False) as manager:
            restored = manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
    except FileNotFoundError as error:
        raise ValueError(f"checkpoint {step} under {run_dir} is missing files: {error}") from None
    except Exception as error:  # orbax raises assorted errors for structure / shape mismatches
        raise ValueError(
            f"checkpoint {step} under {run_dir} does not match this config's training state: {error}"
        ) from None
    return restored.state, dict(restored.meta or {})
