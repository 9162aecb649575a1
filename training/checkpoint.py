"""Orbax checkpoints of a whole training state (parameters, optimiser, target net, replay memory).

A checkpoint is ``<run>/checkpoints/<iteration>/`` with the state pytree and a small JSON of
metadata. Restoring needs a template of the same structure (built from the run's config), so a
checkpoint of another architecture, memory size or optimiser is refused with a clear error.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

MAX_TO_KEEP = 2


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
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(metadata)),
            force=True,
        )
        manager.wait_until_finished()


def restore(run_dir, template, step: int | None = None):
    """``(state, metadata)`` of ``step`` (default: the latest); ``ValueError`` if absent or incompatible."""
    run_dir = Path(run_dir)
    step = latest_step(run_dir) if step is None else int(step)
    if step is None:
        raise ValueError(f"no checkpoint found under {run_dir / 'checkpoints'}")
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
