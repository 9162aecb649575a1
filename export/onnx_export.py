"""Optional ONNX export of the value network through jax2onnx, checked against JAX at export time.

JAX side (the exporter uses it; the rover does not): :func:`onnx_section` converts the network's
``apply`` to ``value_net.onnx`` and returns the manifest's ``"onnx"`` section. The graph is the
JAX network itself, on the inputs :meth:`export.runtime.Runtime.values` builds, batched over the
candidate next states:

* ``state``: float32 ``(batch, workers, input_dim)``, the rotated joint states (+ occupancy map
  for LM-SARL); the self state is features 0..5 of every row, as the JAX network reads it;
* ``mask``: bool ``(batch, workers)``, ``False`` on padding rows (which never change a value);
* ``value``: float32 ``(batch,)``.

``batch`` is symbolic (any candidate count). ``workers`` is symbolic too, except for LSTM-RL: its
in-network sort by distance (``lax.sort``, ONNX ``TopK``) converts only for a static axis length
("lax.sort currently requires static axis length"), so that graph has ``workers =
limits.max_workers`` and the backend pads with masked rows.
A graph always needs at least one row; with no worker the backend feeds one masked row
(:mod:`export.onnx_backend`).

Before the file is written, onnxruntime runs it on random inputs (several batch and worker counts,
random masks, some sets entirely masked) and the result must match JAX to :data:`TOLERANCE`
relative (``|ort - jax| <= 1e-5 * max(|jax|, 0.1)``, close to the parity tests' ``rtol 1e-5, atol 1e-6``);
otherwise :class:`~export.errors.ArtifactError` and no ONNX file.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import logging
from pathlib import Path

import numpy as np

from export.errors import ArtifactError

ONNX_FILE = "value_net.onnx"
DEFAULT_OPSET = 18  # onnxruntime >= 1.14 runs it (older rover images); jax2onnx 0.13 needs >= 18 (ReduceMax axes)
TOLERANCE = 1e-5
REL_FLOOR = 0.1  # relative errors are taken against max(|JAX value|, REL_FLOOR)
INPUT_NAMES = ("state", "mask")
OUTPUT_NAMES = ("value",)
REQUIRED = ("jax2onnx", "onnx", "onnxruntime")
INSTALL_HINT = "pip install 'jaxnav[onnx]'"
# network -> the worker axis of its graph: "dynamic", or "static" (fixed to limits.max_workers) with the reason
WORKER_AXIS = {
    "sarl": ("dynamic", ""),
    "lm_sarl": ("dynamic", ""),
    "cadrl": ("dynamic", ""),
    "lstm_rl": (
        "static",
        "its sort of the workers by distance lowers to ONNX TopK, which jax2onnx converts only "
        "for a static axis length",
    ),
}


def missing_packages() -> list[str]:
    """The packages ONNX export needs that are not installed (checked without importing them)."""
    return [name for name in REQUIRED if importlib.util.find_spec(name) is None]


def require_onnx_export() -> None:
    """Raise :class:`ArtifactError` naming the missing packages and the extra that installs them."""
    missing = missing_packages()
    if missing:
        raise ArtifactError(
            f"--onnx needs {', '.join(missing)} (not installed): {INSTALL_HINT} installs jax2onnx, onnx and "
            "onnxruntime; the numpy runtime needs none of them"
        )


@contextlib.contextmanager
def _quiet_jax2onnx():
    """Silence jax2onnx's plugin-discovery and onnx_ir's serialisation warnings (about code jaxnav does not use)."""
    loggers = [logging.getLogger(name) for name in ("jax2onnx", "onnx_ir")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def value_function(network, net_params):
    """``(state, mask) -> values`` of ``network`` in float32 (the runtime's dtype, whatever it trained in)."""
    import jax
    import jax.numpy as jnp

    net = network.clone(dtype=jnp.float32) if getattr(network, "dtype", jnp.float32) != jnp.float32 else network
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), net_params)
    return lambda state, mask: net.apply(params, state, mask)


def convert(name: str, network, net_params, max_workers: int, opset: int = DEFAULT_OPSET):
    """The ``onnx.ModelProto`` of ``network``'s value function (symbolic batch; worker axis per :data:`WORKER_AXIS`)."""
    import jax
    import jax.numpy as jnp

    if name not in WORKER_AXIS:
        raise ArtifactError(f"ONNX export does not support network {name!r}; supported: {sorted(WORKER_AXIS)}")
    batch, workers = jax.export.symbolic_shape("batch, workers")
    if WORKER_AXIS[name][0] == "static":
        workers = int(max_workers)
    specs = [
        jax.ShapeDtypeStruct((batch, workers, int(network.input_dim)), jnp.float32),
        jax.ShapeDtypeStruct((batch, workers), jnp.bool_),
    ]
    with _quiet_jax2onnx():
        from jax2onnx import to_onnx

        try:
            return to_onnx(
                value_function(network, net_params),
                specs,
                model_name=f"jaxnav_{name}",
                opset=opset,
                input_names=list(INPUT_NAMES),
                output_names=list(OUTPUT_NAMES),
            )
        except Exception as error:  # jax2onnx raises many types (TypeError, NotImplementedError, ...)
            raise ArtifactError(
                f"jax2onnx could not convert the {name} value network: {type(error).__name__}: {error}"
            ) from error


def _io(values) -> list[dict]:
    """Names, shapes (``int`` or the symbolic name) and dtypes of onnxruntime inputs or outputs."""
    dtypes = {"tensor(float)": "float32", "tensor(bool)": "bool"}
    return [
        {
            "name": v.name,
            "shape": [d if isinstance(d, int) else str(d) for d in v.shape],
            "dtype": dtypes.get(v.type, v.type),
        }
        for v in values
    ]


def check(model_bytes: bytes, fn, input_dim: int, max_workers: int, num_candidates: int, seed: int = 0) -> dict:
    """Run the model with onnxruntime on random inputs against ``fn`` (JAX); raise unless within :data:`TOLERANCE`.

    Returns the io description and the errors: ``max_abs_error`` and ``max_rel_error``
    (``|ort - jax| / max(|jax|, REL_FLOOR)``).
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime's own exception types (InvalidGraph, Fail, ...)
        raise ArtifactError(f"ONNX check failed: onnxruntime cannot load the converted model: {error}") from None
    inputs, outputs = _io(session.get_inputs()), _io(session.get_outputs())
    static = inputs[0]["shape"][1] if isinstance(inputs[0]["shape"][1], int) else None
    rng = np.random.default_rng(seed)
    worst_abs = worst_rel = 0.0
    cases = [(num_candidates, max_workers), (num_candidates, 1), (7, 3), (1, max(2, max_workers))]
    for batch, workers in cases:
        workers = static or workers
        state = rng.normal(0.0, 1.5, (batch, workers, input_dim)).astype(np.float32)
        mask = rng.random((batch, workers)) < 0.7
        mask[0] = False  # a set with no valid worker (the "nobody around" branch)
        mask[-1] = True
        try:
            got = session.run([outputs[0]["name"]], {inputs[0]["name"]: state, inputs[1]["name"]: mask})[0]
        except Exception as error:
            raise ArtifactError(
                f"ONNX check failed: onnxruntime cannot run batch {batch} x {workers}: {error}"
            ) from None
        want = np.asarray(fn(state, mask), np.float32)
        if got.shape != want.shape or not np.all(np.isfinite(got)):
            raise ArtifactError(
                f"ONNX check failed: onnxruntime gave shape {got.shape} (finite: "
                f"{bool(np.all(np.isfinite(got)))}), JAX {want.shape}, at batch {batch} x {workers}"
            )
        err = np.abs(got - want)
        worst_abs = max(worst_abs, float(err.max()))
        worst_rel = max(worst_rel, float(np.max(err / np.maximum(np.abs(want), REL_FLOOR))))
    if not worst_rel <= TOLERANCE:
        raise ArtifactError(
            f"ONNX check failed: onnxruntime differs from JAX by {worst_rel:.3g} relative "
            f"(max abs {worst_abs:.3g}; tolerance {TOLERANCE:g}); no ONNX file written"
        )
    return {
        "inputs": inputs,
        "outputs": outputs,
        "max_abs_error": worst_abs,
        "max_rel_error": worst_rel,
        "cases": [[b, static or w] for b, w in cases],
    }


def onnx_section(
    out_dir,
    *,
    name: str,
    network,
    net_params,
    max_workers: int,
    num_candidates: int,
    weights_sha256: str,
    opset: int = DEFAULT_OPSET,
    seed: int = 0,
) -> dict:
    """Convert, check, write ``value_net.onnx`` into ``out_dir``; return the manifest's ``"onnx"`` section."""
    from importlib.metadata import version

    require_onnx_export()
    import jax
    import onnx

    model = convert(name, network, net_params, max_workers, opset)
    onnx.helper.set_model_props(model, {"jaxnav.network": name, "jaxnav.weights_sha256": weights_sha256})
    data = model.SerializeToString()
    checked = check(
        data, jax.jit(value_function(network, net_params)), int(network.input_dim), max_workers, num_candidates, seed
    )
    path = Path(out_dir) / ONNX_FILE
    path.write_bytes(data)
    axis, why = WORKER_AXIS[name]
    return {
        "file": ONNX_FILE,
        "sha256": hashlib.sha256(data).hexdigest(),
        "opset": int(opset),
        "weights_sha256": weights_sha256,
        "inputs": checked["inputs"],
        "outputs": checked["outputs"],
        "workers_axis": axis,
        "workers_axis_note": why or "symbolic: the runtime feeds exactly the n workers (one masked row when n = 0)",
        "check": {
            "against": "jax",
            "max_abs_error": checked["max_abs_error"],
            "max_rel_error": checked["max_rel_error"],
            "tolerance": TOLERANCE,
            "rel_floor": REL_FLOOR,
            "cases": checked["cases"],
            "seed": int(seed),
        },
        "exported_with": {package: version(package) for package in REQUIRED},
    }
