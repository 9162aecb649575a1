"""The onnxruntime backend of the runtime: the value network from ``value_net.onnx`` instead of numpy.

``load_artifact(directory, backend="onnxruntime")`` swaps only the value computation
(:meth:`export.decide.Runtime.values`); candidates, DWA, lookahead, validation and decisions stay
the numpy runtime's. No JAX here; onnxruntime is imported only when the backend is loaded.

The backend verifies the ONNX file's SHA-256 against the manifest, that it was exported from the
artifact's weights, and that its inputs are the ones :mod:`export.onnx_export` writes (``state``
``(batch, workers, input_dim)``, ``mask`` ``(batch, workers)``, ``value`` ``(batch,)``). It runs
onnxruntime's CPU provider with one intra-op and one inter-op thread by default: a decision is
small, so one core gives the lowest, steadiest latency and leaves the others to perception.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from export.errors import ArtifactError, InvalidInput
from export.loading import read_artifact_file
from export.value_networks import SELF_STATE_DIM

F32 = np.float32


class OnnxValueFunction:
    """The value function ``(state (K, n, F), self_state (K, 6)) -> (K,)`` (as ``value_networks.value_function``) via
    onnxruntime, the weights in the graph. Rows are padded with
    masked rows (self state in features 0..5, zeros elsewhere) up to a static worker axis, or to one
    row when there is no worker (an ONNX graph cannot take an empty axis here).
    """

    backend = "onnxruntime"

    def __init__(self, session, names: tuple[str, str, str], workers: int | None, input_dim: int):
        self.session = session
        self.state_name, self.mask_name, self.value_name = names
        self.workers = workers  # static worker axis, or None (symbolic)
        self.input_dim = input_dim

    def __call__(self, state, self_state):
        k, n, f = state.shape
        rows = self.workers if self.workers is not None else max(n, 1)
        if n > rows:
            raise InvalidInput(f"{n} workers given but the ONNX model takes at most {rows}")
        if rows == n:
            feed_state, mask = np.ascontiguousarray(state, F32), np.ones((k, n), bool)
        else:
            feed_state = np.zeros((k, rows, f), F32)
            feed_state[:, :n] = state
            feed_state[:, n:, :SELF_STATE_DIM] = self_state[:, None, :]
            mask = np.zeros((k, rows), bool)
            mask[:, :n] = True
        out = self.session.run([self.value_name], {self.state_name: feed_state, self.mask_name: mask})[0]
        return np.asarray(out, F32).reshape(k)


def _onnxruntime():
    try:
        import onnxruntime
    except ImportError:
        raise ArtifactError(
            "backend 'onnxruntime' needs the onnxruntime package (not installed): "
            "pip install onnxruntime (or pip install 'jaxnav[onnx]'); backend='numpy' needs "
            "nothing but numpy"
        ) from None
    return onnxruntime


def _describe(io: list, what: str, where: str) -> list[tuple[str, list]]:
    if not isinstance(io, list) or not all(
        isinstance(v, dict) and isinstance(v.get("name"), str) and isinstance(v.get("shape"), list) for v in io
    ):
        raise ArtifactError(f"{where}: onnx.{what} must be a list of {{name, shape, dtype}}")
    return [(v["name"], v["shape"]) for v in io]


def load_value_function(directory, manifest: dict, verify_checksum: bool = True, threads: int = 1) -> OnnxValueFunction:
    """The onnxruntime value function of an artifact whose manifest was already validated by ``load_artifact``.

    Raises :class:`ArtifactError` for an artifact exported without ONNX, a missing or tampered
    ONNX file, a model exported from other weights, inputs / outputs that do not fit the network,
    or a missing onnxruntime.
    """
    directory = Path(directory)
    where = str(directory / "manifest.json")
    section = manifest.get("onnx")
    if not isinstance(section, dict):
        raise ArtifactError(
            f"{directory} has no ONNX model (exported without --onnx): re-export it with "
            "`jaxnav export RUN_DIR --out DIR --onnx`, or use backend='numpy'"
        )
    name = section.get("file")
    if not isinstance(name, str) or not isinstance(section.get("sha256"), str):
        raise ArtifactError(f"{where}: onnx must name a file and its sha256")
    path = directory / name
    if section.get("weights_sha256") != manifest["weights"]["sha256"]:
        raise ArtifactError(
            f"{path} was exported from other weights (weights_sha256 "
            f"{section.get('weights_sha256')!r} is not the artifact's {manifest['weights']['sha256']})"
        )
    data = read_artifact_file(directory, name, section["sha256"], verify_checksum, where, "ONNX model")
    inputs = _describe(section.get("inputs"), "inputs", where)
    outputs = _describe(section.get("outputs"), "outputs", where)
    input_dim = int(manifest["network"]["config"]["input_dim"])
    max_workers = int(manifest["limits"]["max_workers"])
    if (
        len(inputs) != 2
        or len(outputs) != 1
        or len(inputs[0][1]) != 3
        or len(inputs[1][1]) != 2
        or inputs[0][1][2] != input_dim
    ):
        raise ArtifactError(
            f"{where}: onnx inputs {inputs} / outputs {outputs} are not (state (batch, workers, "
            f"{input_dim}), mask (batch, workers)) -> value (batch,)"
        )
    workers = inputs[0][1][1] if isinstance(inputs[0][1][1], int) else None
    if workers is not None and workers < max_workers:
        raise ArtifactError(
            f"{where}: the ONNX model takes {workers} workers, fewer than limits.max_workers {max_workers}"
        )

    ort = _onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    try:
        session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own (Fail, InvalidGraph, ...) for a bad model
        raise ArtifactError(f"{path}: onnxruntime cannot load the model: {error}") from None
    got = ([(v.name, list(v.shape)) for v in session.get_inputs()], [v.name for v in session.get_outputs()])
    if [n for n, _ in got[0]] != [n for n, _ in inputs] or got[1] != [n for n, _ in outputs]:
        raise ArtifactError(
            f"{path}: the model's inputs {got[0]} / outputs {got[1]} are not the manifest's {inputs} / {outputs}"
        )
    return OnnxValueFunction(session, (inputs[0][0], inputs[1][0], outputs[0][0]), workers, input_dim)
