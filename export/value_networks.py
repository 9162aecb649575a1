"""Numpy twin of ``jaxnav/value_networks.py``: the value networks' forward passes (``FORWARD``, layer by layer)
and the form the runtime runs (:func:`value_function`: SARL / LM-SARL as :class:`SarlValue`, the same maps with
the weights rearranged once; a test keeps it equal to :func:`sarl`, which also serves the shapes it does not fuse).

Parameters are the flat ``"/"``-joined names of the Flax parameter tree (``"mlp1/dense_0/kernel"``, kernels
``(in, out)``, LSTM tensors in PyTorch layout), as the exporter writes them to ``weights.safetensors``.

Inputs differ from the JAX modules in one way only: the JAX networks take a padded set with a
mask, the runtime has exactly the ``n`` real workers, so ``state`` is ``(K, n, F)`` with every row
valid and the self state ``(K, 6)`` is passed explicitly (the JAX networks read features 0..5 of
the first valid row, which every row built by ``joint_state`` carries). Padded rows never change a
JAX value, so both give the same numbers; ``n = 0`` takes the same "no valid human" branch.
Computation is float32, as in the JAX networks. Numpy only (the onboard runtime).
"""

from __future__ import annotations

import numpy as np

from export.errors import ArtifactError

SELF_STATE_DIM = 6
JOINT_STATE_DIM = 13
F32 = np.float32
# SarlValue: a candidate's unnormalised softmax weights summing below this are recomputed with its own maximum
# (its scores lie far below the largest of all candidates); above it, each weight keeps float32's precision
SOFTMAX_FLOOR = F32(1e-20)


_ZEROS: dict[tuple, np.ndarray] = {}


def _zeros_like(x):
    """A cached read-only float32 zeros array of ``x``'s shape: numpy's ``maximum`` against a full array is
    several times faster than against a scalar (numpy 2.x takes a slow path for the scalar operand)."""
    zeros = _ZEROS.get(x.shape)
    if zeros is None:
        if len(_ZEROS) > 64:
            _ZEROS.clear()
        zeros = _ZEROS[x.shape] = np.zeros(x.shape, F32)
        zeros.flags.writeable = False
    return zeros


def _relu_(x):
    """ReLU in place."""
    return np.maximum(x, _zeros_like(x), out=x)


def _dense(params: dict, prefix: str, x, relu: bool = False, bias_scale=None):
    """``TorchDense``: ``x @ kernel + bias`` (``+ bias_scale * bias`` with ``bias_scale (..., 1)``), ReLU if
    ``relu``. Leading axes are flattened into one 2-D GEMM; bias and ReLU are applied in place."""
    kernel, bias = params[f"{prefix}/kernel"], params[f"{prefix}/bias"]
    y = x.reshape(-1, x.shape[-1]) @ kernel
    if bias_scale is None:
        y += bias
    else:
        y += bias_scale.reshape(-1, 1) * bias
    if relu:
        _relu_(y)
    return y.reshape(x.shape[:-1] + (kernel.shape[1],))


def _mlp(params: dict, prefix: str, n_layers: int, x, last_relu: bool = False, pool_weights=None):
    """``MLP``: ReLU after every layer but the last (unless ``last_relu``); with ``pool_weights (..., n)``
    the weighted sum over axis ``-2`` of the outputs, the affine last layer applied once to the pooled
    last hidden layer (``MLP.__call__`` with ``pool_weights``)."""
    last = n_layers - 1
    for i in range(n_layers):
        relu = i != last or last_relu
        if i == last and pool_weights is not None:
            # sum_i w_i x_i as one small product per set: (..., 1, n) @ (..., n, D)
            pooled = np.matmul(pool_weights[..., None, :], x)[..., 0, :]
            x = _dense(params, f"{prefix}/dense_{i}", pooled, relu, bias_scale=np.sum(pool_weights, axis=-1))
        else:
            x = _dense(params, f"{prefix}/dense_{i}", x, relu)
    return x


def _pair_mlp(params: dict, prefix: str, n_layers: int, a, b):
    """``PairMLP``: first layer ``SplitDense`` (``a @ W[:split] + b @ W[split:] + bias``), then ``MLP``.

    ``b`` has a broadcastable set axis (``(K, 1, D)``), so its product is taken once per set."""
    kernel = params[f"{prefix}/dense_0/kernel"]
    split = a.shape[-1]
    width = kernel.shape[1]
    b_part = b.reshape(-1, b.shape[-1]) @ kernel[split:]
    b_part += params[f"{prefix}/dense_0/bias"]
    x = (a.reshape(-1, split) @ kernel[:split]).reshape(a.shape[:-1] + (width,))
    x += b_part.reshape(b.shape[:-1] + (width,))
    for i in range(1, n_layers):
        _relu_(x)
        x = _dense(params, f"{prefix}/dense_{i}", x)
    return x


def _sigmoid(x):
    with np.errstate(over="ignore"):
        return F32(1.0) / (F32(1.0) + np.exp(-x))


def reduce_last(ufunc, x, initial=None):
    """``ufunc.reduce(x, axis=-1, keepdims=True, initial=initial)`` for ``(K, n)``, one column at a time: numpy
    reduces a short last axis several times slower than it combines a few whole columns (n is the worker count)."""
    if initial is None:
        out, first = x[:, 0:1].copy(), 1
    else:
        out, first = np.full((x.shape[0], 1), initial, x.dtype), 0
    for j in range(first, x.shape[1]):
        ufunc(out, x[:, j : j + 1], out=out)
    return out


def masked_softmax_all_valid(scores):
    """``masked_softmax`` with every entry valid (``(K, n)``, n >= 1): max-subtracted softmax."""
    top = reduce_last(np.maximum, scores)
    top = np.where(np.isfinite(top), top, F32(0.0))
    ex = np.exp(scores - top)
    total = reduce_last(np.add, ex)
    ex /= np.where(total > 0, total, F32(1.0))
    return ex


# --------------------------------------------------------------------------------------------
# networks (``state (K, n, F)`` all valid, ``self_state (K, 6)``) -> values ``(K,)`` float32
# --------------------------------------------------------------------------------------------


def sarl(params: dict, config: dict, state, self_state):
    """``SARL.__call__`` (and LM-SARL: the occupancy map is already part of ``state``), layer by layer.

    The reference form: :class:`SarlValue` computes the same maps with its weights rearranged once
    (what the runtime runs); a test keeps the two equal.
    """
    n1, n2 = len(config["mlp1_dims"]), len(config["mlp2_dims"])
    na, n3 = len(config["attention_dims"]), len(config["mlp3_dims"])
    k, n = state.shape[0], state.shape[1]
    e = _mlp(params, "mlp1", n1, state, last_relu=True)  # (K, n, D1)
    if n == 0:
        crowd = np.zeros((k, config["mlp2_dims"][-1]), F32)  # no valid human: weights 0, c = 0
    else:
        if config.get("with_global_state", True):
            count = np.maximum(F32(n), F32(1.0))
            g = np.matmul(np.full((1, n), F32(1.0) / count, F32), e)  # the mean over the set, (K, 1, D1)
            scores = _pair_mlp(params, "attention", na, e, g)[..., 0]
        else:
            scores = _mlp(params, "attention", na, e)[..., 0]
        weights = masked_softmax_all_valid(scores)  # (K, n)
        crowd = _mlp(params, "mlp2", n2, e, pool_weights=weights)  # sum_i w_i h_i, (K, D2)
    joint = np.concatenate([self_state, crowd], axis=-1)
    return _mlp(params, "mlp3", n3, joint)[..., 0].astype(F32)


def _augmented(kernel, bias, ones_out: bool, ones_first: bool = False):
    """``kernel (in, out)`` and ``bias`` as one matrix for an input carrying a ones column, last (``[x, 1]``)
    or first (``[1, x]``): the product is ``x @ kernel + bias``, followed (``ones_out``) by a ones column
    in the same place, so the next layer's input has one too (ReLU keeps it: ``max(1, 0) = 1``)."""
    fan_in, width = kernel.shape
    extra = int(ones_out)
    out = np.zeros((fan_in + 1, width + extra), F32)
    if ones_first:
        out[0, extra:], out[1:, extra:] = bias, kernel
        if ones_out:
            out[0, 0] = 1.0
    else:
        out[-1, :width], out[:-1, :width] = bias, kernel
        if ones_out:
            out[-1, -1] = 1.0
    return out


class SarlValue:
    """:func:`sarl` with the weights rearranged once at load time: the runtime's SARL / LM-SARL forward.

    The same affine maps, grouped so the ``K x n`` (candidate, worker) rows, whose products are most of a
    decision, cost one product and one in-place ReLU a layer:

    - every row activation carries a ones column and every row kernel its bias as one more row
      (:func:`_augmented`), so no bias is added on its own;
    - attention's first layer on ``[e_i, mean_j e_j]`` is split: the mean's part (with attention's bias) is
      taken once per candidate, the ``e_i`` part is one product with mlp2's first layer (both read ``e``):
      columns ``[attention | 1 | mlp2]``;
    - mlp2's last, affine layer is applied once to the attention-pooled hidden layer, whose pooled ones
      column is the weights' sum, the factor ``MLP`` with ``pool_weights`` puts on the bias. The weights are
      the softmax's numerators shifted by the largest score of all candidates, so the normalisation is one
      division of mlp2's output (a candidate whose scores lie far below that largest one is recomputed with
      its own maximum, ``SOFTMAX_FLOOR``); mlp2 writes into mlp3's input ``[self state, crowd, 1]``;
    - the row activations live in buffers allocated once, for the most rows seen, and used as leading slices:
      fresh temporaries of this size (0.2-0.3 MB each) come back from glibc as new pages, page-faulted on
      every call.

    Not thread-safe (the buffers are shared): one runtime per thread.
    """

    backend = "numpy"

    def __init__(self, params: dict, config: dict):
        take = lambda name: np.asarray(params[name], F32)  # noqa: E731
        layers = lambda prefix, count: [  # noqa: E731
            (take(f"{prefix}/dense_{i}/kernel"), take(f"{prefix}/dense_{i}/bias")) for i in range(count)
        ]
        self.params, self.config = params, config
        mlp1 = layers("mlp1", len(config["mlp1_dims"]))
        attention = layers("attention", len(config["attention_dims"]))
        mlp2 = layers("mlp2", len(config["mlp2_dims"]))
        mlp3 = layers("mlp3", len(config["mlp3_dims"]))
        # one-layer attention or mlp2 (no hidden layer to fuse, no ReLU after the first layer): reference form
        self.reference = len(attention) < 2 or len(mlp2) < 2
        if self.reference:
            return
        self.input_dim = mlp1[0][0].shape[0]
        self.mlp1 = [_augmented(w, b, ones_out=True) for w, b in mlp1]  # [x, 1] -> [e, 1]
        d1 = mlp1[-1][0].shape[1]
        first, first_bias = attention[0]
        self.width = first.shape[1]  # attention's first width: the fused product's columns [:width]
        m2_kernel, m2_bias = mlp2[0]
        fused = np.zeros((d1 + 1, self.width + 1 + m2_kernel.shape[1]), F32)  # [e, 1] -> [attention, 1, mlp2]
        fused[:d1, : self.width] = first[:d1]
        fused[d1, self.width] = 1.0
        fused[:d1, self.width + 1 :], fused[d1, self.width + 1 :] = m2_kernel, m2_bias
        self.fused = fused
        self.global_state = bool(config.get("with_global_state", True))
        self.mean_kernel = (
            np.concatenate([first[d1:], first_bias[None]])
            if self.global_state
            else np.concatenate([np.zeros((d1, self.width), F32), first_bias[None]])
        )  # [mean, 1] -> attention's rest
        self.attention = [_augmented(w, b, ones_out=i < len(attention) - 2) for i, (w, b) in enumerate(attention[1:])]
        self.mlp2_hidden = [_augmented(w, b, ones_out=True, ones_first=True) for w, b in mlp2[1:-1]]
        self.mlp2_last = _augmented(*mlp2[-1], ones_out=False, ones_first=True)  # [sum w, pooled] -> crowd
        # mlp3 reads [self state, crowd, 1]: its first layer's kernel is already split that way (SARL's concat)
        self.mlp3 = [_augmented(w, b, ones_out=i < len(mlp3) - 1) for i, (w, b) in enumerate(mlp3)]
        self.crowd_dim = mlp2[-1][0].shape[1]
        self._buffers: list[np.ndarray] | None = None
        self._joints: np.ndarray | None = None
        self._means: dict[int, np.ndarray] = {}

    def _workspace(self, rows: int) -> list[np.ndarray]:
        """The row activations' buffers, leading slices of ones sized for the most rows seen (the row count
        varies from decision to decision when only admissible candidates are valued)."""
        if self._buffers is None or len(self._buffers[0]) < rows:
            inputs = np.empty((rows, self.input_dim + 1), F32)
            inputs[:, -1] = 1.0
            kernels = self.mlp1 + [self.fused] + self.attention[:-1] + self.mlp2_hidden
            self._buffers = [inputs] + [np.empty((rows, k.shape[1]), F32) for k in kernels]
        return [buffer[:rows] for buffer in self._buffers]

    def _joint(self, k: int) -> np.ndarray:
        """mlp3's input buffer ``(K, 6 + D2 + 1)``: ``[self state, crowd, 1]`` (a leading slice, as
        :meth:`_workspace`)."""
        if self._joints is None or len(self._joints) < k:
            self._joints = np.empty((k, SELF_STATE_DIM + self.crowd_dim + 1), F32)
            self._joints[:, -1] = 1.0
        return self._joints[:k]

    def __call__(self, state, self_state):
        """Values ``(K,)`` of ``state (K, n, F)`` (every row valid) with ``self_state (K, 6)``."""
        if self.reference:
            return sarl(self.params, self.config, state, self_state)
        k, n = state.shape[0], state.shape[1]
        joint = self._joint(k)
        joint[:, :SELF_STATE_DIM] = self_state
        crowd = joint[:, SELF_STATE_DIM:-1]
        if n == 0:
            crowd[:] = 0.0  # no valid human: weights 0, c = 0
        else:
            buffers = iter(self._workspace(k * n))
            x = next(buffers)
            x[:, :-1] = state.reshape(k * n, state.shape[-1])
            for kernel in self.mlp1:
                x = _relu_(np.matmul(x, kernel, out=next(buffers)))  # [e, 1] (K n, D1 + 1)
            mean = self._means.get(n)
            if mean is None:
                mean = self._means[n] = np.full((1, n), F32(1.0) / F32(n), F32)
            per_candidate = np.matmul(mean, x.reshape(k, n, -1))[:, 0] @ self.mean_kernel  # (K, width)
            fused = np.matmul(x, self.fused, out=next(buffers))  # [attention, 1, mlp2] (K n, width + 1 + D)
            fused.reshape(k, n, -1)[:, :, : self.width] += per_candidate[:, None, :]
            _relu_(fused)
            x = fused[:, : self.width + 1]
            for kernel in self.attention[:-1]:
                x = _relu_(np.matmul(x, kernel, out=next(buffers)))
            scores = (x @ self.attention[-1]).reshape(k, n)
            hidden = fused[:, self.width :]  # [1, mlp2 hidden]
            for kernel in self.mlp2_hidden:
                hidden = _relu_(np.matmul(hidden, kernel, out=next(buffers)))
            hidden = hidden.reshape(k, n, -1)
            # the softmax's numerators up to a factor per candidate: shifted by the largest score of all
            # candidates, not each one's own (softmax does not depend on the shift); the pooled ones column is
            # each candidate's sum of them, divided out after mlp2's affine last layer
            weights = np.exp(scores - scores.max())
            pooled = np.matmul(weights[:, None, :], hidden)[:, 0]  # [sum_i w_i, sum_i w_i h_i]
            total = pooled[:, 0:1]
            if not total.min() >= SOFTMAX_FLOOR:  # a candidate's scores far below the largest (or not finite)
                pooled = np.matmul(masked_softmax_all_valid(scores)[:, None, :], hidden)[:, 0]
                total = pooled[:, 0:1]
            np.matmul(pooled, self.mlp2_last, out=crowd)
            crowd /= total
        x = joint
        for kernel in self.mlp3[:-1]:
            x = _relu_(x @ kernel)
        return (x @ self.mlp3[-1])[:, 0].astype(F32, copy=False)


def cadrl(params: dict, config: dict, state, self_state):
    """``CADRL.__call__``: min over humans of the pair value; the null-human row when there is none."""
    n_layers = len(config["mlp_dims"])
    if state.shape[1] == 0:
        null_row = np.concatenate(
            [self_state, np.zeros(self_state.shape[:-1] + (JOINT_STATE_DIM - SELF_STATE_DIM,), F32)], -1
        )
        return _mlp(params, "value_network", n_layers, null_row)[..., 0].astype(F32)
    values = _mlp(params, "value_network", n_layers, state)[..., 0].astype(F32)
    return np.min(values, axis=-1)


def lstm_rl(params: dict, config: dict, state, self_state):
    """``LSTMRL.__call__``: humans by decreasing ``da`` (feature 11, stable) through ``TorchLSTM``, then ``mlp``."""
    hidden = int(config["global_state_dim"])
    k, n = state.shape[0], state.shape[1]
    h = np.zeros((k, hidden), F32)
    if n:
        order = np.argsort(-state[..., 11], axis=-1, kind="stable")
        state = np.take_along_axis(state, order[..., None], axis=-2)
        w_ih, w_hh = params["lstm/weight_ih"], params["lstm/weight_hh"]
        projected = state @ w_ih.T + params["lstm/bias_ih"] + params["lstm/bias_hh"]  # (K, n, 4H)
        c = np.zeros((k, hidden), F32)
        w_hh_t = np.ascontiguousarray(w_hh.T)
        for t in range(n):
            gates = projected[:, t] + h @ w_hh_t
            i, f, g, o = np.split(gates, 4, axis=-1)
            c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
            h = _sigmoid(o) * np.tanh(c)
    joint = np.concatenate([self_state, h], axis=-1)
    return _mlp(params, "mlp", len(config["mlp_dims"]), joint)[..., 0].astype(F32)


FORWARD = {"sarl": sarl, "lm_sarl": sarl, "cadrl": cadrl, "lstm_rl": lstm_rl}  # the reference forms


def value_function(name: str, params: dict, config: dict):
    """The runtime's value function of a network: ``(state (K, n, F), self_state (K, 6)) -> (K,)``."""
    if name not in FORWARD:
        raise ArtifactError(f"unknown network {name!r}; this runtime knows {sorted(FORWARD)}")
    if name in ("sarl", "lm_sarl"):
        return SarlValue(params, config)
    forward = FORWARD[name]
    return lambda state, self_state: forward(params, config, state, self_state)


def expected_shapes(name: str, config: dict) -> dict[str, tuple[int, ...]]:
    """Every parameter's shape for a network config (the artifact loader checks the weights against it)."""
    shapes: dict[str, tuple[int, ...]] = {}

    def mlp(prefix, fan_in, dims):
        for i, width in enumerate(dims):
            shapes[f"{prefix}/dense_{i}/kernel"] = (fan_in, int(width))
            shapes[f"{prefix}/dense_{i}/bias"] = (int(width),)
            fan_in = int(width)
        return fan_in

    if name in ("sarl", "lm_sarl"):
        d1 = mlp("mlp1", int(config["input_dim"]), config["mlp1_dims"])
        d2 = mlp("mlp2", d1, config["mlp2_dims"])
        mlp("attention", 2 * d1 if config.get("with_global_state", True) else d1, config["attention_dims"])
        mlp("mlp3", SELF_STATE_DIM + d2, config["mlp3_dims"])
    elif name == "cadrl":
        mlp("value_network", JOINT_STATE_DIM, config["mlp_dims"])
    elif name == "lstm_rl":
        hidden = int(config["global_state_dim"])
        shapes.update(
            {
                "lstm/weight_ih": (4 * hidden, JOINT_STATE_DIM),
                "lstm/weight_hh": (4 * hidden, hidden),
                "lstm/bias_ih": (4 * hidden,),
                "lstm/bias_hh": (4 * hidden,),
            }
        )
        mlp("mlp", SELF_STATE_DIM + hidden, config["mlp_dims"])
    else:
        raise ArtifactError(f"unknown network {name!r}; this runtime knows {sorted(FORWARD)}")
    return shapes
