"""Several hosts (JAX processes) running one command: start-up and the few exchanges a sweep needs.

Every host runs the same command (``jaxnav sweep CONFIG --distributed ...``); :func:`initialize`
connects the processes through ``jax.distributed.initialize``. A sweep's runs never communicate, so
each process trains a contiguous slice of the runs on its own devices (:func:`process_slice`), and
only the finished results and parameters travel, through :func:`allgather_json` and
``multihost_utils.process_allgather``. On CPU hosts the collectives use gloo.
"""

from __future__ import annotations

import json

import jax
import numpy as np


def initialize(
    coordinator_address: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> tuple[int, int]:
    """Connect this process to the others; returns ``(process_index, process_count)``.

    With no arguments JAX detects the cluster (SLURM, Open MPI, Kubernetes, TPU pods); on plain hosts
    pass all three (the coordinator is ``host:port`` of process 0, reachable from every host).
    Call it before anything else touches JAX.
    """
    given = [coordinator_address is not None, num_processes is not None, process_id is not None]
    if any(given) and not all(given):
        raise ValueError("--coordinator, --num-processes and --process-id go together (or none: auto-detect)")
    if num_processes is not None and not 0 <= int(process_id) < int(num_processes):
        raise ValueError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    try:  # CPU collectives between processes (no-op for accelerators)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, ValueError):  # pragma: no cover - a jax without the option
        pass
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id
    )
    return jax.process_index(), jax.process_count()


def process_slice(count: int, process: int, processes: int) -> tuple[int, int, int]:
    """``(start, stop, per_process)``: ``process``'s contiguous share of ``count`` items, every share
    ``per_process = ceil(count / processes)`` long (indices past ``count`` are padding)."""
    per_process = -(-count // processes)
    return process * per_process, (process + 1) * per_process, per_process


def allgather_json(value) -> list:
    """Every process's JSON-serialisable ``value``, in process order (one entry per process)."""
    if jax.process_count() == 1:
        return [value]
    from jax.experimental import multihost_utils

    data = np.frombuffer(json.dumps(value, default=float).encode(), dtype=np.uint8)
    lengths = np.asarray(multihost_utils.process_allgather(np.array([data.size], np.int32))).reshape(-1)
    padded = np.zeros(int(lengths.max()), np.uint8)
    padded[: data.size] = data
    gathered = np.asarray(multihost_utils.process_allgather(padded))
    return [json.loads(bytes(row[:n]).decode()) for row, n in zip(gathered, lengths)]


def allgather_runs(tree):
    """Stack every process's ``(per_process, ...)`` leaves into ``(processes * per_process, ...)``."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    local = jax.tree.map(np.asarray, tree)
    gathered = multihost_utils.process_allgather(local)  # (processes, per_process, ...)
    return jax.tree.map(lambda a: np.asarray(a).reshape((-1,) + np.shape(a)[2:]), gathered)


def broadcast_from_first(tree):
    """Process 0's ``tree`` on every process (the others pass a tree of the same structure and shapes)."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(jax.tree.map(np.asarray, tree)))
