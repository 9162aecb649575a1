"""SARL's value as one fused Pallas kernel: every layer of a block of candidate sets stays on chip.

XLA runs SARL as a chain of separate matrix products, each writing its activations to device memory and
the next reading them back (~0.9 MB per 81-candidate decision in bf16), so on a GPU the value network is
bound by memory traffic, not arithmetic. This kernel computes a block of ``block_sets`` sets (one set =
one candidate's next state: ``N`` workers x 13 features) from the features to the value without leaving
registers / shared memory; only the features go in and one float per set comes out.

Same function as :class:`jaxnav.value_networks.SARL` (``with_global_state=True``, no occupancy map), on
the same Flax parameters:

* ``e_i = mlp1(x_i)``, ``g = mean_valid e_i``, ``alpha_i = attention([e_i, g])``, weights = softmax of
  ``alpha`` over the valid workers, ``c = sum_i w_i mlp2(e_i)``, ``V = mlp3([self, c])``;
* the softmax is an online (running-max) softmax over the worker loop, float32; the attention's last bias
  is dropped (softmax is shift invariant) and mlp3's last bias is added outside the kernel;
* matrix products take ``dtype`` operands (bfloat16 by default) with float32 accumulation; the
  activations between layers are rounded to ``dtype`` as the Flax network rounds them.

Layer widths are zero-padded to chunks whose sizes are powers of two >= 16 (Triton's tile rule): zero
weights and biases keep the padded columns at 0 through every ReLU, so padding changes nothing.
``split="pow2"`` pads each width to one power of two (150 -> 256, 100 -> 128); ``split="binary"``
pads to a multiple of 16 and splits it into powers of two (150 -> 128 + 32, 100 -> 64 + 32 + 16): less
padding, more (smaller) products.

:func:`sarl_values` works under ``vmap`` (a :func:`jax.custom_batching.custom_vmap` rule folds the vmapped
axes into the kernel's set axis, so a vmapped planner still makes one launch over every candidate of every
environment). Batched parameters (vmapped sweeps) fall back to the same arithmetic as plain XLA ops, one
network per run. Inference only: it has no derivative; train through the Flax module. On a backend other
than a GPU it runs in Pallas' interpreter (slow, for tests). Speed: ``benchmarks/bench_fused_sarl.py``
and ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import dataclasses
import functools
import operator
from typing import Any, Sequence

import jax
import jax.numpy as jnp

from jaxnav import value_networks
from jaxnav.features import JOINT_STATE_DIM, SELF_STATE_DIM

SPLITS = ("pow2", "binary")
ORDERS = ("worker", "recompute", "layer", "two_pass", "mlp1_kernel")
_MIN_TILE = 16


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Static tiling choices of the fused kernel (none changes the function, only its speed).

    block_sets: candidate sets per program (the M dimension of every product; a power of two >= 16).
    num_warps, num_stages: Triton's warps per program and software-pipelining depth.
    split: how layer widths are padded into power-of-two chunks (``pow2`` or ``binary``, module doc).
    order: ``worker`` (each worker through mlp1, then each through attention and mlp2, keeping every
      ``e_i``), ``recompute`` (the same, recomputing ``e_i`` in the second pass instead of keeping it) or
      ``layer`` (each layer over all workers before the next: one weight block in use at a time) or
      ``two_pass`` (two kernels: mlp1 over blocks of ``row_block`` (set, worker) rows, its embeddings written
      to device memory in ``dtype``, ~0.2 KB a row; then the rest over blocks of sets, reading them back:
      each kernel holds half the working set) or ``mlp1_kernel`` (that first kernel only, then the Flax network
      from mlp1's output on, unpadded, in XLA: mlp1's two products and its 150-wide hidden layer, 37 % of the XLA
      network's device time in session 29's trace, become one kernel that reads 32 bytes a row and writes 256).
    row_block: the first kernel's rows per program with ``two_pass`` and ``mlp1_kernel`` (a power of two >= 16).
    cache_weights: read each weight block once per program and reuse the value (else once per use).
    interpret: run in Pallas' interpreter (``None``: only where the default backend is not a GPU).

    The default is the fastest of the variants timed on an H100 (``benchmarks/bench_fused_sarl.py``, session
    24: 32 sets a block 59.7 ms for 5.3 M sets, 64 sets 111 ms, 128 sets 114 ms; larger blocks spill). ``two_pass``
    was slower in every configuration timed (session 29, H100: 74 ms with 64-set blocks against 63.5 ms for the
    default in the same call, ~600 ms with 32-set blocks).
    """

    block_sets: int = 32
    num_warps: int = 4
    num_stages: int = 1
    split: str = "pow2"
    order: str = "worker"
    row_block: int = 128
    cache_weights: bool = False
    interpret: bool | None = None

    def __post_init__(self):
        if self.block_sets < _MIN_TILE or self.block_sets & (self.block_sets - 1):
            raise ValueError(f"block_sets must be a power of two >= {_MIN_TILE}, got {self.block_sets}")
        if self.row_block < _MIN_TILE or self.row_block & (self.row_block - 1):
            raise ValueError(f"row_block must be a power of two >= {_MIN_TILE}, got {self.row_block}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {self.order!r}")
        if self.num_warps < 1 or self.num_stages < 1:
            raise ValueError(f"num_warps and num_stages must be >= 1, got {self.num_warps}, {self.num_stages}")


def _next_pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def chunk_sizes(width: int, split: str) -> tuple[int, ...]:
    """The power-of-two column chunks a layer of ``width`` outputs is padded into."""
    if split == "pow2":
        return (max(_next_pow2(width), _MIN_TILE),)
    padded = -(-width // _MIN_TILE) * _MIN_TILE
    return tuple(1 << bit for bit in reversed(range(padded.bit_length())) if padded >> bit & 1)


# ------------------------------------------------------------------------------------------------
# parameter packing: Flax SARL params -> padded power-of-two blocks


def _blocks(kernel, in_segments, out_chunks, dtype):
    """Split a ``(fan_in, width)`` kernel into zero-padded blocks ``[row_chunk][col_chunk]``.

    ``in_segments``: ``(rows, chunks)`` per logical input piece, in row order (e.g. mlp3's self state then
    the crowd vector), ``rows`` its logical row count and ``chunks`` its padded chunk sizes."""
    width = kernel.shape[1]
    cols = jnp.zeros((kernel.shape[0], sum(out_chunks)), kernel.dtype).at[:, :width].set(kernel)
    blocks, start = [], 0
    for rows, chunks in in_segments:
        piece = jnp.zeros((sum(chunks), cols.shape[1]), kernel.dtype).at[:rows].set(cols[start:start + rows])
        start += rows
        r0 = 0
        for a in chunks:
            row, c0 = [], 0
            for b in out_chunks:
                row.append(piece[r0:r0 + a, c0:c0 + b].astype(dtype))
                c0 += b
            blocks.append(tuple(row))
            r0 += a
    if start != kernel.shape[0]:
        raise ValueError(f"segments cover {start} rows of a kernel with fan_in {kernel.shape[0]}")
    return tuple(blocks)


def _bias_chunks(bias, out_chunks):
    padded = jnp.zeros((sum(out_chunks),), jnp.float32).at[: bias.shape[0]].set(bias.astype(jnp.float32))
    out, c0 = [], 0
    for b in out_chunks:
        out.append(padded[c0:c0 + b])
        c0 += b
    return tuple(out)


def _vector(kernel, chunks):
    """A ``(fan_in, 1)`` kernel as padded float32 vectors per row chunk."""
    return _bias_chunks(kernel[:, 0], chunks)


def _dense_layers(tree) -> list[dict]:
    names = sorted(tree, key=lambda n: int(n.split("_")[-1]))
    return [tree[n] for n in names]


def pack_params(params, dtype=jnp.bfloat16, split: str = "pow2"):
    """Flax SARL ``params`` (``{'params': {...}}`` or its inside) -> ``(blocks, last_bias)``.

    ``blocks`` is a pytree of padded arrays the kernel reads; ``last_bias`` mlp3's output bias (added
    outside the kernel). Raises ``ValueError`` on a tree that is not SARL's (global state, no occupancy map).
    """
    tree = params.get("params", params)
    missing = {"mlp1", "mlp2", "attention", "mlp3"} - set(tree)
    if missing:
        raise ValueError(f"fused SARL needs SARL parameters; missing {sorted(missing)} in {sorted(tree)}")
    mlp1, mlp2 = _dense_layers(tree["mlp1"]), _dense_layers(tree["mlp2"])
    attention, mlp3 = _dense_layers(tree["attention"]), _dense_layers(tree["mlp3"])
    if mlp1[0]["kernel"].shape[0] != JOINT_STATE_DIM:
        raise ValueError(f"fused SARL takes the {JOINT_STATE_DIM}-feature joint state (no occupancy map), "
                         f"got mlp1 fan_in {mlp1[0]['kernel'].shape[0]}")
    if len(attention) < 2 or attention[-1]["kernel"].shape[1] != 1 or mlp3[-1]["kernel"].shape[1] != 1:
        raise ValueError("fused SARL needs an attention MLP of >= 2 layers and scalar attention / mlp3 heads")
    width_e = mlp1[-1]["kernel"].shape[1]
    if attention[0]["kernel"].shape[0] != 2 * width_e:
        raise ValueError("fused SARL needs the global state (attention fan_in = 2 x mlp1 width)")

    chunks = lambda w: chunk_sizes(w, split)  # noqa: E731
    packed: dict[str, Any] = {}

    def dense(layers, first_segments):
        out, segments = [], first_segments
        for layer in layers:
            out_chunks = chunks(layer["kernel"].shape[1])
            out.append({"w": _blocks(layer["kernel"], segments, out_chunks, dtype),
                        "b": _bias_chunks(layer["bias"], out_chunks)})
            segments = [(layer["kernel"].shape[1], out_chunks)]
        return out, segments

    packed["mlp1"], e_segments = dense(mlp1, [(JOINT_STATE_DIM, (_MIN_TILE,))])
    a0 = attention[0]
    a0_chunks = chunks(a0["kernel"].shape[1])
    packed["attention_e"] = _blocks(a0["kernel"][:width_e], e_segments, a0_chunks, dtype)
    packed["attention_g"] = {"w": _blocks(a0["kernel"][width_e:], e_segments, a0_chunks, dtype),
                             "b": _bias_chunks(a0["bias"], a0_chunks)}
    packed["attention"], a_segments = dense(attention[1:-1], [(a0["kernel"].shape[1], a0_chunks)])
    packed["attention_score"] = _vector(attention[-1]["kernel"], a_segments[0][1])
    packed["mlp2"], z_segments = dense(mlp2[:-1], e_segments)
    pooled_out = chunks(mlp2[-1]["kernel"].shape[1])
    packed["mlp2_pooled"] = {"w": _blocks(mlp2[-1]["kernel"], z_segments, pooled_out, dtype),
                             "b": _bias_chunks(mlp2[-1]["bias"], pooled_out)}
    crowd = mlp2[-1]["kernel"].shape[1]
    if mlp3[0]["kernel"].shape[0] != SELF_STATE_DIM + crowd:
        raise ValueError(f"mlp3 fan_in {mlp3[0]['kernel'].shape[0]} != {SELF_STATE_DIM} + mlp2 width {crowd}")
    packed["mlp3"], v_segments = dense(mlp3[:-1], [(SELF_STATE_DIM, (_MIN_TILE,)), (crowd, pooled_out)])
    packed["mlp3_value"] = _vector(mlp3[-1]["kernel"], v_segments[0][1])
    return packed, jnp.asarray(mlp3[-1]["bias"][0], jnp.float32)


# ------------------------------------------------------------------------------------------------
# the per-block computation, written once for the kernel (refs) and for plain arrays


def _product(load, inputs, blocks, dtype):
    """``concat(inputs) @ W`` as output chunks, ``W`` given as ``blocks[input chunk][output chunk]``."""
    def column(j):
        parts = (jnp.dot(x.astype(dtype), load(blocks[i][j]), preferred_element_type=jnp.float32)
                 for i, x in enumerate(inputs))
        return functools.reduce(operator.add, parts)

    return [column(j) for j in range(len(blocks[0]))]


def _dense(load, inputs, layer, dtype, relu=True, bias_scale=None):
    outs = []
    for acc, bias in zip(_product(load, inputs, layer["w"], dtype), layer["b"]):
        b = load(bias)[None, :]
        acc = acc + (b if bias_scale is None else bias_scale[:, None] * b)
        outs.append(jnp.maximum(acc, 0.0).astype(dtype) if relu else acc)
    return outs


def _through(load, h, layers, dtype):
    for layer in layers:
        h = _dense(load, h, layer, dtype)
    return h


def _embedding_rows(load, rows, dtype):
    """mlp1 of a block of rows ``(R, 16)``: the embedding's chunks in ``dtype`` (the first kernel of ``two_pass``
    and ``mlp1_kernel``)."""
    return _through(load, [rows], load.packed["mlp1"], dtype)


def _block_values(load, workers, masks, self_state, dtype, order: str, embeddings=None):
    """Values ``(C,)`` of one block of ``C`` sets.

    ``load(leaf)`` turns a packed leaf into an array (a ref load in the kernel, identity outside);
    ``workers[i]`` ``(C, 16)`` features of worker ``i``, ``masks[i]`` ``(C,)`` float 0/1; ``self_state``
    ``(C, 16)``. ``order`` (:class:`KernelConfig`) only reorders the same operations. ``embeddings[i]``:
    worker ``i``'s mlp1 chunks, if already computed (``two_pass``, ``mlp1_kernel``; ``workers`` is then unused)."""
    f32 = jnp.float32
    packed = load.packed
    product = lambda inputs, blocks: _product(load, inputs, blocks, dtype)  # noqa: E731
    dense = lambda inputs, layer, relu=True, bias_scale=None: _dense(load, inputs, layer, dtype, relu,  # noqa: E731
                                                                     bias_scale)
    through = lambda h, layers: _through(load, h, layers, dtype)  # noqa: E731

    def dot_vector(h, vector):
        return sum(jnp.sum(part.astype(f32) * load(v)[None, :], axis=1) for part, v in zip(h, vector))

    def each(fn, per_worker):
        return [fn(item) for item in per_worker]

    def attention_and_hidden(e, g_part):
        a = [jnp.maximum(p + q, 0.0).astype(dtype) for p, q in zip(product(e, packed["attention_e"]), g_part)]
        score = dot_vector(through(a, packed["attention"]), packed["attention_score"])
        return score, through(e, packed["mlp2"])

    count = sum(masks)
    if embeddings is None and order == "layer":  # each layer over every worker before the next layer
        embeddings = [[x] for x in workers]
        for layer in packed["mlp1"]:
            embeddings = each(lambda e, _l=layer: dense(e, _l), embeddings)
    elif embeddings is None:
        embeddings = each(lambda x: through([x], packed["mlp1"]), workers)
    e_sum = None
    for e, m in zip(embeddings, masks):
        weighted = [part.astype(f32) * m[:, None] for part in e]
        e_sum = weighted if e_sum is None else [s + w for s, w in zip(e_sum, weighted)]
    g = [(s / jnp.maximum(count, 1.0)[:, None]).astype(dtype) for s in e_sum]
    g_part = dense(g, packed["attention_g"], relu=False)

    if order == "layer":
        a = [[jnp.maximum(p + q, 0.0).astype(dtype) for p, q in zip(product(e, packed["attention_e"]), g_part)]
             for e in embeddings]
        for layer in packed["attention"]:
            a = each(lambda h, _l=layer: dense(h, _l), a)
        scores = each(lambda h: dot_vector(h, packed["attention_score"]), a)
        hidden = embeddings
        for layer in packed["mlp2"]:
            hidden = each(lambda h, _l=layer: dense(h, _l), hidden)
        per_worker = lambda i: (scores[i], hidden[i])  # noqa: E731
    elif order == "recompute":  # mlp1 again instead of keeping every e_i live
        per_worker = lambda i: attention_and_hidden(through([workers[i]], packed["mlp1"]), g_part)  # noqa: E731
    else:
        per_worker = lambda i: attention_and_hidden(embeddings[i], g_part)  # noqa: E731

    # online (running-max) softmax over the workers, float32
    top = jnp.full(count.shape, -1e30, f32)
    total = jnp.zeros(count.shape, f32)
    pooled = None
    for i, m in enumerate(masks):
        score, z = per_worker(i)
        valid = m > 0
        new_top = jnp.maximum(top, jnp.where(valid, score, -1e30))
        rescale = jnp.exp(top - new_top)
        weight = jnp.where(valid, jnp.exp(score - new_top), 0.0)
        total = total * rescale + weight
        contribution = [part.astype(f32) * weight[:, None] for part in z]
        pooled = contribution if pooled is None else [p * rescale[:, None] + c for p, c in zip(pooled, contribution)]
        top = new_top
    any_valid = total > 0
    share = jnp.where(any_valid, 1.0 / jnp.where(any_valid, total, 1.0), 0.0)
    crowd = dense([(p * share[:, None]).astype(dtype) for p in pooled], packed["mlp2_pooled"], relu=False,
                  bias_scale=any_valid.astype(f32))
    h = through([self_state] + [c.astype(dtype) for c in crowd], packed["mlp3"])
    return dot_vector(h, packed["mlp3_value"])


class _ArrayLoad:
    """``load`` for plain arrays (the reference path): identity, with the packed tree attached."""

    def __init__(self, packed):
        self.packed = packed

    def __call__(self, leaf):
        return leaf


class _RefLoad:
    """``load`` in the kernel: a ref read, once per ref with ``cache`` (the value is then reused)."""

    def __init__(self, packed_refs, cache: bool):
        self.packed = packed_refs
        self.cache = {} if cache else None

    def __call__(self, ref):
        if self.cache is None:
            return ref[...]
        if id(ref) not in self.cache:
            self.cache[id(ref)] = ref[...]
        return self.cache[id(ref)]


# ------------------------------------------------------------------------------------------------
# input preparation and the kernel call


def _prepare(state, mask, dtype, rows: int):
    """``(S, N, 13)``, ``(S, N)`` -> per-worker ``(rows, 16)`` features, ``(rows,)`` masks and the
    ``(rows, 16)`` self state (features 0..5 of the first valid worker, as :class:`SARL` reads them)."""
    sets, num = state.shape[0], state.shape[1]
    state, mask, self_state = value_networks.prepare_set(state, mask, JOINT_STATE_DIM, "fused SARL")
    pad_rows = rows - sets
    features = jnp.pad(state.astype(dtype), ((0, pad_rows), (0, 0), (0, _MIN_TILE - state.shape[-1])))
    masks = jnp.pad(mask.astype(jnp.float32), ((0, pad_rows), (0, 0)))
    self_state = jnp.pad(self_state.astype(dtype), ((0, pad_rows), (0, _MIN_TILE - SELF_STATE_DIM)))
    return [features[:, i] for i in range(num)], [masks[:, i] for i in range(num)], self_state


def _reference_flat(packed, last_bias, state, mask, dtype, order="worker"):
    """The kernel's arithmetic on whole arrays with XLA (a test reference and the batched-params path)."""
    workers, masks, self_state = _prepare(state, mask, dtype, state.shape[0])
    return _block_values(_ArrayLoad(packed), workers, masks, self_state, dtype, order) + last_bias


def _kernel_flat(packed, last_bias, state, mask, dtype, config: KernelConfig):
    from jax.experimental import pallas as pl

    if config.order == "mlp1_kernel":
        return _mlp1_kernel_values(packed, state, mask, dtype, config)
    sets, num = state.shape[0], state.shape[1]
    block = config.block_sets
    two_pass = config.order == "two_pass"
    unit = max(block, config.row_block) if two_pass else block  # both powers of two: a multiple of each
    rows = max(-(-sets // unit), 1) * unit
    workers, masks, self_state = _prepare(state, mask, dtype, rows)
    leaves, treedef = jax.tree.flatten(packed)
    if two_pass:
        return _two_pass(packed, leaves, treedef, workers, masks, self_state, rows, num, dtype, config)[:sets] \
            + last_bias

    def kernel(*refs):
        worker_refs, mask_refs = refs[:num], refs[num:2 * num]
        self_ref, leaf_refs, out_ref = refs[2 * num], refs[2 * num + 1:-1], refs[-1]
        load = _RefLoad(jax.tree.unflatten(treedef, leaf_refs), config.cache_weights)
        out_ref[...] = _block_values(load, [r[...] for r in worker_refs], [r[...] for r in mask_refs],
                                     self_ref[...], dtype, config.order)

    row_spec = pl.BlockSpec((block, _MIN_TILE), lambda j: (j, 0))
    vec_spec = pl.BlockSpec((block,), lambda j: (j,))
    values = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((rows,), jnp.float32),
        grid=(rows // block,),
        in_specs=[row_spec] * num + [vec_spec] * num + [row_spec] + [_whole(leaf) for leaf in leaves],
        out_specs=vec_spec,
        name="fused_sarl",
        **_call_options(config),
    )(*workers, *masks, self_state, *leaves)
    return values[:sets] + last_bias


def _call_options(config: KernelConfig) -> dict:
    """``pallas_call``'s ``interpret`` and ``compiler_params`` for ``config``: Pallas' interpreter where
    :attr:`KernelConfig.interpret` says so (by default where the backend is not a GPU), else Triton's warps
    and stages."""
    interpret = config.interpret if config.interpret is not None else jax.default_backend() != "gpu"
    if interpret:
        return dict(interpret=True, compiler_params=None)
    from jax.experimental.pallas import triton as plgpu

    return dict(interpret=False,
                compiler_params=plgpu.CompilerParams(num_warps=config.num_warps, num_stages=config.num_stages))


def _whole(leaf):
    from jax.experimental import pallas as pl

    return pl.BlockSpec(leaf.shape, lambda j, _n=leaf.ndim: (0,) * _n)


def _mlp1_kernel_values(packed, state, mask, dtype, config: KernelConfig):
    """``order="mlp1_kernel"``: mlp1 of every (set, worker) row in the embedding kernel, set-major, then the
    Flax SARL from its output on (:class:`jaxnav.value_networks.SARL` with ``embedding``)."""
    sets, num = state.shape[0], state.shape[1]
    rows = max(-(-sets // config.row_block), 1) * config.row_block
    workers, _, _ = _prepare(state, mask, dtype, rows)
    features = jnp.stack(workers, axis=1).reshape(rows * num, _MIN_TILE)  # set-major: no transpose afterwards
    mlp1 = {"mlp1": packed["mlp1"]}
    leaves, treedef = jax.tree.flatten(mlp1)
    embedded, _ = _embedding_kernel(mlp1, leaves, treedef, features, rows * num, dtype, config)
    tree = packed["flax"]
    network = _flax_sarl(tree, dtype)
    embedding = jnp.concatenate(embedded, axis=-1).reshape(rows, num, -1)[:sets, :, :network.mlp1_dims[-1]]
    return network.apply({"params": tree}, state, mask, embedding=embedding)


def _flax_sarl(tree, dtype):
    """The :class:`~jaxnav.value_networks.SARL` whose layer widths are those of the parameters ``tree``."""
    dims = lambda name: tuple(int(tree[name][f"dense_{i}"]["kernel"].shape[1]) for i in range(len(tree[name])))  # noqa: E731
    return value_networks.SARL(mlp1_dims=dims("mlp1"), mlp2_dims=dims("mlp2"), attention_dims=dims("attention"),
                               mlp3_dims=dims("mlp3"), dtype=dtype)


def _embedding_kernel(packed, leaves, treedef, features, count, dtype, config):
    """mlp1 of ``count`` rows ``features (count, 16)``, ``row_block`` rows a program: the embedding's chunks
    ``(count, c)`` in ``dtype``; and the chunk widths."""
    from jax.experimental import pallas as pl

    chunks = [leaf.shape[-1] for leaf in packed["mlp1"][-1]["b"]]
    row_block = config.row_block

    def embed(*refs):
        rows_ref, leaf_refs, out_refs = refs[0], refs[1:1 + len(leaves)], refs[1 + len(leaves):]
        load = _RefLoad(jax.tree.unflatten(treedef, leaf_refs), config.cache_weights)
        for out_ref, part in zip(out_refs, _embedding_rows(load, rows_ref[...], dtype)):
            out_ref[...] = part

    embedded = pl.pallas_call(
        embed,
        out_shape=[jax.ShapeDtypeStruct((count, c), dtype) for c in chunks],
        grid=(count // row_block,),
        in_specs=[pl.BlockSpec((row_block, _MIN_TILE), lambda j: (j, 0))] + [_whole(leaf) for leaf in leaves],
        out_specs=[pl.BlockSpec((row_block, c), lambda j: (j, 0)) for c in chunks],
        name="fused_sarl_mlp1",
        **_call_options(config),
    )(features, *leaves)
    return embedded, chunks


def _two_pass(packed, leaves, treedef, workers, masks, self_state, rows, num, dtype, config):
    """``order="two_pass"``: mlp1 of every (worker, set) row in a first kernel, whose embedding chunks go to device
    memory worker-major (``(num * rows, chunk)``); the second kernel reads each worker's block of them back."""
    from jax.experimental import pallas as pl

    features = jnp.concatenate(workers, axis=0)  # (num * rows, 16), worker-major
    embedded, chunks = _embedding_kernel(packed, leaves, treedef, features, num * rows, dtype, config)
    block = config.block_sets
    per_set = rows // block

    def rest(*refs):
        e_refs = refs[:num * len(chunks)]
        mask_refs = refs[num * len(chunks):num * len(chunks) + num]
        self_ref = refs[num * len(chunks) + num]
        leaf_refs, out_ref = refs[num * len(chunks) + num + 1:-1], refs[-1]
        load = _RefLoad(jax.tree.unflatten(treedef, leaf_refs), config.cache_weights)
        embeddings = [[e_refs[i * len(chunks) + k][...] for k in range(len(chunks))] for i in range(num)]
        out_ref[...] = _block_values(load, None, [r[...] for r in mask_refs], self_ref[...], dtype, config.order,
                                     embeddings)

    e_specs = [pl.BlockSpec((block, c), lambda j, _i=i: (_i * per_set + j, 0)) for i in range(num) for c in chunks]
    e_args = [embedded[k] for _ in range(num) for k in range(len(chunks))]
    vec_spec = pl.BlockSpec((block,), lambda j: (j,))
    return pl.pallas_call(
        rest,
        out_shape=jax.ShapeDtypeStruct((rows,), jnp.float32),
        grid=(per_set,),
        in_specs=e_specs + [vec_spec] * num + [pl.BlockSpec((block, _MIN_TILE), lambda j: (j, 0))]
        + [_whole(leaf) for leaf in leaves],
        out_specs=vec_spec,
        name="fused_sarl_rest",
        **_call_options(config),
    )(*e_args, *masks, self_state, *leaves)


def over_sets(flat_fn, state, mask):
    """``flat_fn(state (S, N, F), mask (S, N)) -> (S,)`` on ``state (..., N, F)``: leading axes flattened."""
    values = flat_fn(state.reshape((-1,) + state.shape[-2:]), mask.reshape((-1, mask.shape[-1])))
    return values.reshape(state.shape[:-2])


@jax.custom_batching.custom_vmap
def _values(packed, last_bias, state, mask, static):
    return over_sets(functools.partial(_kernel_flat, packed, last_bias, dtype=static.dtype, config=static.config),
                      state, mask)


@_values.def_vmap
def _values_vmap(axis_size, in_batched, packed, last_bias, state, mask, static):
    packed_b, bias_b, state_b, mask_b, _ = in_batched
    if any(jax.tree.leaves(packed_b)) or bias_b:
        # per-run parameters (a vmapped sweep): one XLA network per run, no fusion across runs
        in_axes = (jax.tree.map(lambda b: 0 if b else None, packed_b), 0 if bias_b else None,
                   0 if state_b else None, 0 if mask_b else None)

        def one(p, b, s, m):
            return over_sets(functools.partial(_reference_flat, p, b, dtype=static.dtype, order=static.config.order),
                              s, m)

        return jax.vmap(one, in_axes)(packed, last_bias, state, mask), True
    if not state_b:
        state = jnp.broadcast_to(state, (axis_size,) + state.shape)
    if not mask_b:
        mask = jnp.broadcast_to(mask, (axis_size,) + mask.shape)
    return _values(packed, last_bias, state, mask, static), True


@dataclasses.dataclass(frozen=True)
class _Static:
    dtype: Any
    config: KernelConfig


jax.tree_util.register_static(_Static)


def sarl_values(params, state, mask, dtype=jnp.bfloat16, config: KernelConfig | None = None):
    """SARL values ``(...)`` of ``state (..., N, 13)`` with ``mask (..., N)``, through the fused kernel.

    ``params``: the Flax SARL parameters (as :func:`jaxnav.value_networks.init_params` returns them).
    ``dtype``: the products' operand dtype (``bfloat16``, or ``float32`` for TF32-class products on a GPU).
    """
    config = KernelConfig() if config is None else config
    state = jnp.asarray(state, jnp.float32)
    mask = jnp.asarray(mask)
    if state.ndim < 2 or state.shape[-1] != JOINT_STATE_DIM:
        raise ValueError(f"fused SARL expects state of shape (..., N, {JOINT_STATE_DIM}), got {state.shape}")
    if mask.shape != state.shape[:-1]:
        raise ValueError(f"fused SARL: mask shape {mask.shape} must equal state.shape[:-1] = {state.shape[:-1]}")
    packed, last_bias = pack_params(params, jnp.dtype(dtype), config.split)
    if config.order == "mlp1_kernel":  # the Flax network runs the rest: it needs the unpadded parameters too
        packed = {**packed, "flax": params.get("params", params)}
    return _values(packed, last_bias, state, mask, _Static(jnp.dtype(dtype), config))


def reference_values(params, state, mask, dtype=jnp.bfloat16, split: str = "pow2", order: str = "worker"):
    """The kernel's padded arithmetic with plain XLA ops (for tests and comparisons)."""
    packed, last_bias = pack_params(params, jnp.dtype(dtype), split)
    return over_sets(functools.partial(_reference_flat, packed, last_bias, dtype=jnp.dtype(dtype), order=order),
                      jnp.asarray(state, jnp.float32), jnp.asarray(mask))


def supported(network, config: KernelConfig | None = None) -> bool:
    """Whether ``network`` (a Flax value network) is a SARL this kernel computes (whatever ``config``)."""
    return isinstance(network, value_networks.SARL) and network.with_global_state and not network.with_om


__all__: Sequence[str] = ("KernelConfig", "chunk_sizes", "pack_params", "sarl_values", "reference_values",
                          "supported")
