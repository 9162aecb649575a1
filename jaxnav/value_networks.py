"""CrowdNav value networks in Flax linen: SARL, LM-SARL (CrowdNav "OM-SARL"), CADRL and LSTM-RL.

Architectures follow CrowdNav at ``20d6780`` (``crowd_nav/policy/{sarl,cadrl,lstm_rl}.py``) and
``../shared/reference/crowdnav.md`` §3. Differences are only about padding: every network takes
a padded set ``state: (..., N, F)`` with ``mask: (..., N)`` and returns ``(...,)`` values; padded
rows (``mask == False``, any content, NaN included) never change the value.

Conventions shared by all networks:

* parameters use PyTorch's ``nn.Linear`` / ``nn.LSTM`` default init (uniform ``±1/sqrt(fan_in)``
  for Linear weights *and* biases, ``±1/sqrt(hidden)`` for every LSTM tensor); Dense kernels are
  stored ``(in, out)`` (the transpose of PyTorch's ``weight``), LSTM tensors in PyTorch layout;
* the self state is features ``0..5`` of the first valid row (every row built by
  :func:`jaxnav.features.joint_state` carries the same self state); with no valid human at all
  it is read from row 0, so callers must fill features 0..5 of padded rows (``joint_state`` does);
* ``dtype`` is the computation dtype (e.g. ``jnp.bfloat16`` for fast inference) and
  ``param_dtype`` the storage dtype (float32 by default); softmax weights are computed in float32
  and the returned value is always float32.

Use :func:`make_value_network` to build one by name and :func:`network_input` to build its input
from a robot and a padded set of humans.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxnav import features
from jaxnav.features import JOINT_STATE_DIM, SELF_STATE_DIM
from jaxnav.types import Array, ObservableAgents, RobotState

Dtype = Any


# --------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------


def torch_uniform(bound: float):
    """Initializer drawing ``U(-bound, bound)`` (PyTorch's default Linear / LSTM init)."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class TorchDense(nn.Module):
    """``nn.Linear`` with PyTorch's default init: ``W, b ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in))``.

    Params: ``kernel (fan_in, features)`` and ``bias (features,)``.
    """

    features: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array, bias_scale: Array | None = None) -> Array:
        """``x @ kernel + bias``, or ``x @ kernel + bias_scale * bias`` (``bias_scale (..., 1)``)."""
        fan_in = x.shape[-1]
        bound = 1.0 / math.sqrt(fan_in)
        kernel = self.param("kernel", torch_uniform(bound), (fan_in, self.features), self.param_dtype)
        bias = self.param("bias", torch_uniform(bound), (self.features,), self.param_dtype).astype(self.dtype)
        if bias_scale is not None:
            bias = jnp.asarray(bias_scale, self.dtype) * bias
        return jnp.asarray(x, self.dtype) @ kernel.astype(self.dtype) + bias


class MLP(nn.Module):
    """CrowdNav's ``mlp(in, dims, last_relu)``: ReLU after every layer but the last (unless set)."""

    dims: Sequence[int]
    last_relu: bool = False
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array, pool_weights: Array | None = None) -> Array:
        """``x (..., F) -> (..., dims[-1])``; with ``pool_weights (..., N)``, the weighted sum over the set
        axis ``-2`` of the outputs, ``sum_i w_i MLP(x)_i``. The last layer is affine, so that is
        ``(sum_i w_i z_i) @ W + (sum_i w_i) b`` on the last hidden layer ``z``: the last layer runs once
        per set instead of once per member (SARL's ``c = sum_i w_i h_i``)."""
        last = len(self.dims) - 1
        for i, width in enumerate(self.dims):
            dense = TorchDense(width, self.dtype, self.param_dtype, name=f"dense_{i}")
            if i == last and pool_weights is not None:
                if self.last_relu:
                    raise ValueError("pool_weights needs an affine last layer (last_relu=False)")
                w = pool_weights[..., None].astype(x.dtype)
                x = dense(jnp.sum(w * x, axis=-2), bias_scale=jnp.sum(w, axis=-2))
            else:
                x = dense(x)
            if i != last or self.last_relu:
                x = nn.relu(x)
        return x


class SplitDense(nn.Module):
    """:class:`TorchDense` of ``concat([a, b])`` computed as ``a @ W_a + b @ W_b`` (same parameters).

    ``b`` may have broadcastable leading axes (SARL's global state: one row per set), so its product is
    computed once per set instead of once per human and the concatenation is never materialised.
    """

    features: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, a: Array, b: Array) -> Array:
        split = a.shape[-1]
        fan_in = split + b.shape[-1]
        bound = 1.0 / math.sqrt(fan_in)
        kernel = self.param("kernel", torch_uniform(bound), (fan_in, self.features), self.param_dtype)
        bias = self.param("bias", torch_uniform(bound), (self.features,), self.param_dtype)
        kernel = kernel.astype(self.dtype)
        return (
            jnp.asarray(a, self.dtype) @ kernel[:split]
            + jnp.asarray(b, self.dtype) @ kernel[split:]
            + bias.astype(self.dtype)
        )


class PairMLP(nn.Module):
    """:class:`MLP` whose input is ``concat([a, b])``, with the first layer a :class:`SplitDense`."""

    dims: Sequence[int]
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, a: Array, b: Array) -> Array:
        x = SplitDense(self.dims[0], self.dtype, self.param_dtype, name="dense_0")(a, b)
        for i, width in enumerate(self.dims[1:], start=1):
            x = nn.relu(x)
            x = TorchDense(width, self.dtype, self.param_dtype, name=f"dense_{i}")(x)
        return x


class TorchLSTM(nn.Module):
    """Single-layer ``torch.nn.LSTM(batch_first=True)`` over a masked sequence; returns the final ``h``.

    Gate order ``i, f, g, o``; params ``weight_ih (4H, F)``, ``weight_hh (4H, H)``, ``bias_ih (4H,)``,
    ``bias_hh (4H,)`` (PyTorch layout and init ``U(-1/sqrt(H), 1/sqrt(H))``), zero initial state.
    Steps with ``mask == False`` leave ``(h, c)`` unchanged, so padded elements are skipped
    wherever they sit in the sequence.
    """

    hidden: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, xs: Array, mask: Array) -> Array:
        h_dim, f_dim = self.hidden, xs.shape[-1]
        init = torch_uniform(1.0 / math.sqrt(h_dim))
        w_ih = self.param("weight_ih", init, (4 * h_dim, f_dim), self.param_dtype).astype(self.dtype)
        w_hh = self.param("weight_hh", init, (4 * h_dim, h_dim), self.param_dtype).astype(self.dtype)
        b_ih = self.param("bias_ih", init, (4 * h_dim,), self.param_dtype).astype(self.dtype)
        b_hh = self.param("bias_hh", init, (4 * h_dim,), self.param_dtype).astype(self.dtype)

        projected = jnp.asarray(xs, self.dtype) @ w_ih.T + b_ih + b_hh  # (..., T, 4H)

        def step(carry, inputs):
            h, c = carry
            x_t, m_t = inputs
            gates = x_t + h @ w_hh.T
            i, f, g, o = jnp.split(gates, 4, axis=-1)
            c_new = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h_new = jax.nn.sigmoid(o) * jnp.tanh(c_new)
            m_t = m_t[..., None]
            return (jnp.where(m_t, h_new, h), jnp.where(m_t, c_new, c)), None

        zeros = jnp.zeros(xs.shape[:-2] + (h_dim,), self.dtype)
        (h, _), _ = jax.lax.scan(step, (zeros, zeros), (jnp.moveaxis(projected, -2, 0), jnp.moveaxis(mask, -1, 0)))
        return h


def masked_softmax(scores: Array, mask: Array, axis: int = -1) -> Array:
    """Softmax over the valid entries (max-subtracted, float32); all zeros where none is valid."""
    scores = jnp.asarray(scores, jnp.float32)
    masked = jnp.where(mask, scores, -jnp.inf)
    top = jnp.max(masked, axis=axis, keepdims=True)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    ex = jnp.where(mask, jnp.exp(masked - top), 0.0)
    total = jnp.sum(ex, axis=axis, keepdims=True)
    return ex / jnp.where(total > 0, total, 1.0)


def prepare_set(state: Array, mask: Array, input_dim: int, name: str):
    """Validate shapes; return (state with padded rows zeroed, bool mask, self state (..., 6))."""
    state = jnp.asarray(state)
    mask = jnp.asarray(mask, bool)
    if state.ndim < 2 or state.shape[-1] != input_dim:
        raise ValueError(f"{name} expects state of shape (..., N, {input_dim}), got {state.shape}")
    if mask.shape != state.shape[:-1]:
        raise ValueError(f"{name}: mask shape {mask.shape} must equal state.shape[:-1] = {state.shape[:-1]}")
    first = jnp.argmax(mask, axis=-1)  # first valid row, 0 when there is none
    self_state = jnp.take_along_axis(state[..., :SELF_STATE_DIM], first[..., None, None], axis=-2)[..., 0, :]
    state = jnp.where(mask[..., None], state, jnp.zeros((), state.dtype))
    return state, mask, self_state


def _check_scalar_head(dims: Sequence[int], what: str, name: str) -> None:
    if len(dims) == 0 or dims[-1] != 1:
        raise ValueError(f"{name}: the last of {what} must be 1 (a scalar), got {tuple(dims)}")


# --------------------------------------------------------------------------------------------
# networks
# --------------------------------------------------------------------------------------------


class SARL(nn.Module):
    """SARL value network (``sarl.py: ValueNetwork``); LM-SARL with ``with_om=True``.

    Per valid human ``i``: ``e_i = mlp1(x_i)`` (ReLU after both layers), ``h_i = mlp2(e_i)``
    (no final ReLU), ``g = mean over valid humans of e_i``, ``alpha_i = attention([e_i, g])``,
    ``w = softmax over valid humans of alpha``, ``c = sum_i w_i h_i``,
    ``V = mlp3([self_state, c])``. With no valid human ``g = 0`` and ``c = 0``. ``h_i`` is never
    materialised: mlp2's last layer is affine, so it is applied once to ``sum_i w_i z_i`` (``z`` the
    last hidden layer; :meth:`MLP.__call__` with ``pool_weights``), the same value with one
    ``D_hidden x D2`` product per set instead of per human.

    CrowdNav's "masked softmax" is ``exp(a) * [a != 0] / sum(...)`` without max-subtraction; here
    the softmax is masked by ``mask`` and max-subtracted, which gives the same weights (up to
    float rounding) for every input CrowdNav can evaluate, without overflow. (The only
    divergence: CrowdNav would also drop a real human whose score is exactly 0.0.)

    Input features: 13 (``features.joint_state``), or ``13 + cell_num**2 * om_channels`` (61)
    with ``with_om`` (joint state ⊕ ``features.occupancy_map``). ``cell_size`` is only used by
    :func:`network_input`. Call with ``return_attention=True`` to get ``(value, weights)``,
    weights ``(..., N)`` (zero on padded rows).
    """

    mlp1_dims: Sequence[int] = (150, 100)
    mlp2_dims: Sequence[int] = (100, 50)
    attention_dims: Sequence[int] = (100, 100, 1)
    mlp3_dims: Sequence[int] = (150, 100, 100, 1)
    with_global_state: bool = True
    with_om: bool = False
    cell_num: int = 4
    cell_size: float = 1.0
    om_channels: int = 3
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @property
    def input_dim(self) -> int:
        return JOINT_STATE_DIM + (features.occupancy_map_dim(self.cell_num, self.om_channels) if self.with_om else 0)

    @nn.compact
    def __call__(self, state: Array, mask: Array, return_attention: bool = False):
        _check_scalar_head(self.attention_dims, "attention_dims", "SARL")
        _check_scalar_head(self.mlp3_dims, "mlp3_dims", "SARL")
        state, mask, self_state = prepare_set(state, mask, self.input_dim, "SARL")
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        e = MLP(self.mlp1_dims, last_relu=True, name="mlp1", **kw)(state)  # (..., N, D1)
        valid = mask[..., None].astype(e.dtype)
        if self.with_global_state:
            count = jnp.maximum(jnp.sum(valid, axis=-2, keepdims=True), 1.0)
            g = jnp.sum(e * valid, axis=-2, keepdims=True) / count
            scores = PairMLP(self.attention_dims, name="attention", **kw)(e, g)[..., 0]
        else:
            scores = MLP(self.attention_dims, name="attention", **kw)(e)[..., 0]
        weights = masked_softmax(scores, mask)  # float32 (..., N)
        crowd = MLP(self.mlp2_dims, name="mlp2", **kw)(e, pool_weights=weights)  # sum_i w_i h_i, (..., D2)
        joint = jnp.concatenate([self_state.astype(self.dtype), crowd], axis=-1)
        value = MLP(self.mlp3_dims, name="mlp3", **kw)(joint)[..., 0].astype(jnp.float32)
        return (value, weights) if return_attention else value

    def attention_weights(self, state: Array, mask: Array) -> Array:
        """Attention weights ``(..., N)`` for visualisation: ``apply(..., method=SARL.attention_weights)``."""
        return self(state, mask, return_attention=True)[1]


class CADRL(nn.Module):
    """CADRL value network (``cadrl.py: ValueNetwork``): ``13 -> 150 -> 100 -> 100 -> 1`` per pair.

    CrowdNav's CADRL is a single-human model (trained with one human); its ``predict`` evaluates
    the net on every (robot, human) pair and takes the *minimum* (``torch.min(outputs, 0)``), which
    is what this returns over the valid humans.

    No valid human (CrowdNav would crash on an empty ``torch.cat``): the net is evaluated on a
    "null human" row, the self state with human features 6..12 all zero. That is a fixed,
    finite convention; CrowdNav scenarios always have at least one human.
    """

    mlp_dims: Sequence[int] = (150, 100, 100, 1)
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    input_dim = JOINT_STATE_DIM

    @nn.compact
    def __call__(self, state: Array, mask: Array) -> Array:
        _check_scalar_head(self.mlp_dims, "mlp_dims", "CADRL")
        state, mask, self_state = prepare_set(state, mask, self.input_dim, "CADRL")
        null_row = jnp.concatenate(
            [self_state, jnp.zeros(self_state.shape[:-1] + (JOINT_STATE_DIM - SELF_STATE_DIM,), state.dtype)], -1
        )
        rows = jnp.concatenate([state, null_row[..., None, :].astype(state.dtype)], axis=-2)
        use = jnp.concatenate([mask, ~jnp.any(mask, axis=-1, keepdims=True)], axis=-1)
        net = MLP(self.mlp_dims, name="value_network", dtype=self.dtype, param_dtype=self.param_dtype)
        values = net(rows)[..., 0].astype(jnp.float32)
        return jnp.min(jnp.where(use, values, jnp.inf), axis=-1)


class LSTMRL(nn.Module):
    """LSTM-RL value network (``lstm_rl.py: ValueNetwork1``, ``with_interaction_module = false``).

    The valid humans' joint states (all 13 features, self state included, as in CrowdNav) are fed
    to ``LSTM(13 -> global_state_dim)`` by decreasing ``da`` (feature 11), so the closest human is
    fed last; the final ``h`` is concatenated with the self state and ``mlp`` (CrowdNav's
    ``mlp2_dims``) gives the value. CrowdNav's ``mlp1_dims`` is only used with the interaction
    module and so is unused here. Padded rows are skipped (the carry is not updated). With no
    valid human ``h = 0``.

    Ordering differs slightly from CrowdNav: CrowdNav sorts the humans once in ``predict`` by
    their *current* distance to the robot, and with ``query_env = true`` the lookahead states
    arrive in the env's human order anyway (``onestep_lookahead`` does not re-sort); here every
    evaluated state is sorted by its own ``da``, which is what the model is meant to see (and
    what its training targets, ``transform`` of sorted states, contain). Ties keep row order.
    """

    global_state_dim: int = 50
    mlp_dims: Sequence[int] = (150, 100, 100, 1)
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    input_dim = JOINT_STATE_DIM

    @nn.compact
    def __call__(self, state: Array, mask: Array) -> Array:
        _check_scalar_head(self.mlp_dims, "mlp_dims", "LSTMRL")
        state, mask, self_state = prepare_set(state, mask, self.input_dim, "LSTMRL")
        distance = jnp.where(mask, state[..., features.DA_INDEX], jnp.inf)  # padded first (skipped)
        order = jnp.argsort(-distance, axis=-1, stable=True)
        state = jnp.take_along_axis(state, order[..., None], axis=-2)
        mask = jnp.take_along_axis(mask, order, axis=-1)
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        h = TorchLSTM(self.global_state_dim, name="lstm", **kw)(state, mask)
        joint = jnp.concatenate([self_state.astype(self.dtype), h], axis=-1)
        return MLP(self.mlp_dims, name="mlp", **kw)(joint)[..., 0].astype(jnp.float32)


# --------------------------------------------------------------------------------------------
# factory, inputs, params
# --------------------------------------------------------------------------------------------

NETWORKS = {"sarl": SARL, "lm_sarl": SARL, "cadrl": CADRL, "lstm_rl": LSTMRL}
_ALIASES = {"om_sarl": "lm_sarl", "lstm-rl": "lstm_rl", "lm-sarl": "lm_sarl", "om-sarl": "lm_sarl"}
_FIXED = {"lm_sarl": {"with_om": True}}


def _canonical(name: str) -> str:
    key = str(name).lower()
    key = _ALIASES.get(key, key)
    if key not in NETWORKS:
        raise ValueError(f"unknown value network {name!r}; choose one of {sorted(NETWORKS)}")
    return key


def make_value_network(name: str, **overrides: Any) -> nn.Module:
    """Build ``"sarl"``, ``"lm_sarl"`` (SARL with the occupancy map), ``"cadrl"`` or ``"lstm_rl"``.

    Defaults are CrowdNav's ``policy.config``; ``overrides`` set module fields (e.g.
    ``mlp3_dims=(64, 1)``, ``dtype=jnp.bfloat16``). Raises ``ValueError`` for an unknown name or
    field, or ``with_om=False`` for ``lm_sarl``.
    """
    key = _canonical(name)
    cls = NETWORKS[key]
    fields = {f.name for f in dataclasses.fields(cls)} - {"parent", "name"}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown option(s) {sorted(unknown)} for {key}; known: {sorted(fields)}")
    for field, value in _FIXED.get(key, {}).items():
        if field in overrides and overrides[field] != value:
            raise ValueError(f"{key} requires {field}={value}, got {overrides[field]!r}")
    kwargs = {**_FIXED.get(key, {}), **overrides}
    kwargs = {k: tuple(int(d) for d in v) if isinstance(v, (list, tuple)) else v for k, v in kwargs.items()}
    return cls(**kwargs)


def network_input(
    network: str | nn.Module,
    robot: RobotState,
    humans: ObservableAgents,
    kinematics: str = "holonomic",
) -> tuple[Array, Array]:
    """The ``(state, mask)`` a value network takes: ``(..., N, input_dim)`` features and ``(..., N)``.

    ``network`` is a module from :func:`make_value_network` or a name (default options). For
    LM-SARL the occupancy map (with the network's ``cell_num``, ``cell_size``, ``om_channels``) is
    appended to the joint state. Like :func:`features.joint_state`, robot fields may carry
    leading batch dimensions (e.g. 81 candidate next states); the occupancy map depends only on
    the humans, so under ``vmap`` over robots it is computed once.
    """
    net = make_value_network(network) if isinstance(network, str) else network
    state = features.joint_state(robot, humans, kinematics)
    mask = jnp.asarray(humans.mask, bool)
    mask = jnp.broadcast_to(mask, state.shape[:-1])
    if getattr(net, "with_om", False):
        om = features.occupancy_map(humans, net.cell_num, net.cell_size, net.om_channels)
        om = jnp.broadcast_to(om, state.shape[:-1] + om.shape[-1:])
        state = jnp.concatenate([state, om], axis=-1)
    return state, mask


def init_params(network: nn.Module, key: Array, num_humans: int = 1):
    """Initialise ``network``'s parameters (shapes do not depend on ``num_humans``)."""
    state = jnp.zeros((num_humans, network.input_dim), jnp.float32)
    return network.init(key, state, jnp.ones((num_humans,), bool))


def count_params(params) -> int:
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))
