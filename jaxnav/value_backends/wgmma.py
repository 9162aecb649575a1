"""The ``"wgmma"`` value backend: SARL as two persistent Hopper kernels (Pallas Mosaic GPU), weights in shared memory.

Why: a batched planner decision spends most of its time in the value network, and XLA's per-layer products are
memory-bound (every activation makes a round trip through device memory). These kernels keep the weights and every
activation on chip and run each product as a warpgroup ``wgmma``:

* one persistent program per SM loads the per-worker weights (bf16) into shared memory once, then walks over tiles
  of 64 candidate sets; a tile's features (``N`` workers x 64 sets x 16) come in by TMA (with ``registers``, the
  next tile's during this one);
* every product is a warpgroup ``wgmma`` (M = 64 sets, bf16 operands, float32 accumulators in registers), with
  bias, ReLU and the conversion to bf16 on the accumulators; the chained products' left operands come from
  registers (``registers``) or from a store to shared memory;
* per tile, pass 1 runs mlp1 over each worker and sums the embeddings (the global state's mean); pass 2 runs the
  attention and mlp2's hidden layer over each worker's embedding, recomputed or (``keep_embeddings``) kept in shared
  memory from pass 1, and pools with an online softmax (float32); a worker's validity comes from a 16th column of
  the score product (a reduction over 16 columns rather than the embedding's 112); out go the pooled hidden layers
  ``sum_i w_i z_i`` (with ``sum_i w_i`` in their ones column);
* mlp2's last layer and mlp3 run per set afterwards in a second kernel of the same shape (``tail="kernel"``: their
  weights in shared memory, tiles of 64 sets, the chained products' operands in registers; the value's own bias
  added in float32 outside) or in XLA (``tail="xla"``, float32 between layers).

The planner's path, :func:`agent_values`, builds the kernel's worker-major bf16 input from the robot and the
workers in two elementwise passes (the worker's own features as 32-bit words of two, then every row interleaved,
one select per word; the per-set frame passes an optimization barrier first), so that no float32 joint state is
stacked, transposed and converted on the way (XLA writes a minor-axis stack operand by operand).

Same function as :class:`jaxnav.value_networks.SARL` (global state, no occupancy map) on the same Flax
parameters, in bf16 products with float32 accumulation. Every bias rides in the product: each activation carries
a ones column (the features' column 13 is the worker's validity, so a padded worker's whole embedding is 0 and its
ones column counts the valid workers). Widths are padded: 13 -> 16, 150 -> 160, 100 -> 112 (or 128, ``width``).
Shared memory bounds the variants: an H100 block has 227 KB, and ``tests/test_wgmma_sarl.py`` lowers the tightest
one for a GPU on the CPU to keep it within that.

Inference only (no derivative), GPU only (``interpret=True`` runs it in Pallas' GPU interpreter on the CPU, for the
tests). Measured speed: ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from jaxnav import features as joint_features
from jaxnav import value_networks
from jaxnav.features import JOINT_STATE_DIM, SELF_STATE_DIM

TILE = 64  # candidate sets per tile: the M of every wgmma (one warpgroup)
FEATURES = 16  # 13 features, the validity column, 2 zero columns
VALID = JOINT_STATE_DIM  # the features' validity / ones column
HIDDEN = 160  # mlp1's 150-wide hidden layer with its ones column (150), padded to a multiple of 32
WIDTH = 112  # the 100-wide layers with their ones column (100), padded (the default; 128 is the other choice)
WIDTHS = (128, 112)
SCORE_COLUMNS = 16  # attention's last layer as a 16-column product: the score in column 0..14, the validity in 15
VALID_SCORE = SCORE_COLUMNS - 1
TAILS = ("kernel", "xla")
NEG = -1.0e30  # "no valid worker yet" in the online softmax (finite, so exp(NEG - NEG) is not NaN)


@dataclasses.dataclass(frozen=True)
class WgmmaConfig:
    """Static choices of the kernels (none changes the function beyond bf16 rounding); the default is the fastest
    measured (``benchmarks/RESULTS.md``).

    programs: persistent programs (``None``: the device's SM count, 132 on an H100 SXM).
    registers: the chained products (mlp1's second layer, attention's second and third) take their left operand
      from registers, as bf16 arrays, instead of a store to shared memory and a fence (GPU only: the interpreter
      has no register operands, so there it is ignored).
    width: the padded width of the 100-wide layers: 128 (128-byte swizzled operands) or 112 (32-byte swizzles,
      fewer products and less shared memory for the weights).
    keep_embeddings: keep each worker's embedding from pass 1 in shared memory for pass 2 instead of recomputing
      it (a fifth fewer products; on a GPU it fits only with ``registers`` and ``width=112``).
    warpgroups: warpgroups per program, each walking its own tiles over the shared weights (2: one's products run
      while the other's bias, ReLU and softmax do, the tensor core's idle time in a single chain of dependent
      ``wgmma``s); 2 needs ``registers`` (no staging buffer for the chained operands) and no ``keep_embeddings``.
    tail: where mlp2's last layer and mlp3 run per set: ``kernel`` (a second kernel with their weights in shared
      memory) or ``xla`` (XLA products, float32 between layers).
    interpret: run in Pallas' GPU interpreter (``None``: only where the default backend is not a GPU).
    """

    programs: int | None = None
    registers: bool = True
    width: int = WIDTH
    keep_embeddings: bool = False
    warpgroups: int = 2
    tail: str = "kernel"
    interpret: bool | None = None

    def __post_init__(self):
        if self.tail not in TAILS:
            raise ValueError(f"tail must be one of {TAILS}, got {self.tail!r}")
        if self.programs is not None and int(self.programs) < 1:
            raise ValueError(f"programs must be >= 1 (or None for the SM count), got {self.programs}")
        if self.width not in WIDTHS:
            raise ValueError(f"width must be one of {WIDTHS}, got {self.width}")
        if self.warpgroups not in (1, 2):
            raise ValueError(f"warpgroups must be 1 or 2, got {self.warpgroups}")
        if self.warpgroups > 1 and (self.keep_embeddings or not self.registers):
            raise ValueError(
                "warpgroups=2 needs registers=True and keep_embeddings=False (shared memory holds the "
                "weights and two warpgroups' tiles only without the staging and embedding buffers)"
            )


def _dense(tree, name):
    layer = tree[name]
    return jnp.asarray(layer["kernel"], jnp.float32), jnp.asarray(layer["bias"], jnp.float32)


def _block(rows, cols, kernel, bias=None, ones_from=None, ones_to=None):
    """``kernel`` zero-padded to ``(rows, cols)``, its bias in row ``ones_from`` (the input's ones column) and, with
    ``ones_to``, a 1 taking that column to the output's ones column ``ones_to``."""
    out = jnp.zeros((rows, cols), jnp.float32)
    out = out.at[: kernel.shape[0], : kernel.shape[1]].set(kernel)
    if bias is not None:
        out = out.at[ones_from, : kernel.shape[1]].set(bias)
    if ones_to is not None:
        out = out.at[ones_from, ones_to].set(1.0)
    return out


def pack_params(params, width: int = WIDTH):
    """The kernel's padded bf16 weights from Flax SARL parameters, and the per-set tail's float32 ones.

    Row ``K - 1``-style ones columns: ``w0 (16, 160)`` takes ``[x, valid]`` to ``[h, valid]`` (h at 0..149, the ones
    column at 150); ``w1 (160, width)`` to ``[e, valid]`` (e at 0..99, ones at 100); ``wg`` the global state's part of
    attention's first layer with its bias; ``wae`` the embedding's part (ones carried); ``wa1`` attention's hidden
    layer; ``wa2`` its score in columns 0..14 and, in column 15, the ones column (the worker's validity: a padded
    worker's embedding is 0 but attention's hidden layer, by the global state, is not); ``wm0`` mlp2's hidden
    layer.
    """
    tree = params.get("params", params)
    w0, b0 = _dense(tree["mlp1"], "dense_0")
    w1, b1 = _dense(tree["mlp1"], "dense_1")
    att0, att_b0 = _dense(tree["attention"], "dense_0")
    att1, att_b1 = _dense(tree["attention"], "dense_1")
    att2, att_b2 = _dense(tree["attention"], "dense_2")
    m0, m_b0 = _dense(tree["mlp2"], "dense_0")
    m1, m_b1 = _dense(tree["mlp2"], "dense_1")
    d_in, d_h = w0.shape
    d_e = w1.shape[1]
    if not (
        d_in == JOINT_STATE_DIM
        and d_h < HIDDEN
        and d_e < width
        and att1.shape[1] < width
        and m0.shape[1] < width
        and att0.shape[0] == 2 * d_e
        and att2.shape[1] == 1
    ):
        raise ValueError(
            f"the wgmma SARL kernel needs mlp1 widths < ({HIDDEN}, {width}), attention / mlp2 hidden "
            f"widths < {width} and the global state; got mlp1 {d_h, d_e}, attention {att1.shape}, "
            f"mlp2 {m0.shape}"
        )
    d_a, d_m = att1.shape[0], m0.shape[1]
    block = _block

    packed = {
        "w0": block(FEATURES, HIDDEN, w0, b0, VALID, d_h),
        "w1": block(HIDDEN, width, w1, b1, d_h, d_e),
        "wg": block(width, width, att0[d_e:], att_b0, d_e),
        "wae": block(width, width, att0[:d_e], None, d_e, d_a),
        "wa1": block(width, width, att1, att_b1, d_a, d_a),
        "wa2": block(
            width,
            SCORE_COLUMNS,
            jnp.concatenate([jnp.tile(att2, (1, VALID_SCORE)), 0.0 * att2], axis=1),
            jnp.concatenate([jnp.tile(att_b2, VALID_SCORE), jnp.ones(1)]),
            d_a,
        ),
        "wm0": block(width, width, m0, m_b0, d_e, d_m),
    }
    packed = {k: v.astype(jnp.bfloat16) for k, v in packed.items()}
    tail = {
        "mlp2_last": (m1, m_b1),
        "ones_column": d_m,
        "mlp3": [_dense(tree["mlp3"], f"dense_{i}") for i in range(len(tree["mlp3"]))],
    }
    return packed, tail


WEIGHTS = ("w0", "w1", "wg", "wae", "wa1", "wa2", "wm0")


# each weight's swizzle (bytes) is its product's left operand's: wgmma needs the two to match (x and mlp1's hidden
# layer: 32; the embedding: the widest a row allows; attention's activations share the hidden layer's buffer)
def _swizzles(width: int) -> dict[str, int]:
    embedding = 128 if width == 128 else 32
    return {"w0": 32, "w1": 32, "wg": embedding, "wae": embedding, "wa1": 32, "wa2": 32, "wm0": embedding}


def _transforms(minor: int, swizzle: int | None = None):
    """Tiling and swizzle of a bf16 shared-memory operand whose minor dimension is ``minor`` elements (default: the
    widest swizzle, 128, 64 or 32 bytes, that divides a row)."""
    swizzle = swizzle or next(s for s in (128, 64, 32) if (2 * minor) % s == 0)
    return (plgpu.TilingTransform((8, swizzle // 2)), plgpu.SwizzleTransform(swizzle))


def _load_weights(weights_gmem, w_smem, w_bar, group):
    """Warpgroup 0 copies the weights into shared memory (a barrier counts one warpgroup's arrivals); every
    warpgroup waits for them."""

    @pl.when(group == 0)
    def _():
        for i, (src, dst) in enumerate(zip(weights_gmem, w_smem)):
            plgpu.copy_gmem_to_smem(src, dst, w_bar.at[i])

    for i in range(len(w_smem)):
        plgpu.barrier_wait(w_bar.at[i])


def _staged(x, ref, registers: bool):
    """``x`` as the next product's left operand: a bf16 array (``registers``), or stored to ``ref`` (fenced)."""
    if registers:
        return x.astype(jnp.bfloat16)
    ref[...] = x.astype(jnp.bfloat16)
    plgpu.commit_smem()
    return ref


def _kernel_call(features, packed, num_workers: int, ones: int, programs: int, config: WgmmaConfig, interpret):
    """``features (N, S, 16)`` bf16 (S a multiple of 64) -> pooled ``(S, width)`` bf16; ``ones``: the embedding's
    (and every ``width``-wide activation's) ones column."""
    sets = features.shape[1]
    tiles = sets // TILE
    width, keep = config.width, config.keep_embeddings
    swizzles = _swizzles(width)
    weights = [packed[k] for k in WEIGHTS]
    row_layout = plgpu.Layout.WGMMA.reduce(1)
    on_gpu = interpret is None  # the interpreter has no register layouts
    prefetch, registers = config.registers, config.registers and on_gpu
    if on_gpu and keep and not (registers and width == 112):
        raise ValueError("keep_embeddings fits an H100's shared memory only with registers=True and width=112")
    # with register operands there is room to fetch the next tile's features during this one (in the interpreter,
    # which ignores ``registers``, the two slots are kept so that the prefetch is tested)
    slots = 2 if prefetch and not keep else 1  # (keeping the embeddings leaves no room for a second slot)
    groups = config.warpgroups  # every per-tile buffer and barrier below has one copy per warpgroup

    def cast(x, layout):
        return plgpu.layout_cast(x, layout) if on_gpu else x

    def mm(a_ref, b_ref, columns):
        def scope(acc_ref):
            plgpu.wgmma(acc_ref, a_ref, b_ref)
            return acc_ref[...]

        return pl.run_scoped(scope, plgpu.ACC((TILE, columns), jnp.float32))

    def relu(x):
        return jnp.maximum(x, 0.0)

    def column(x, index):
        """Column ``index`` of a WGMMA-layout ``(64, C)`` array, as a row vector ``(64,)``."""
        ids = (
            plgpu.broadcasted_iota(jnp.int32, x.shape, 1, layout=plgpu.Layout.WGMMA)
            if on_gpu
            else lax.broadcasted_iota(jnp.int32, x.shape, 1)
        )
        return jnp.where(ids == index, x, 0.0).sum(axis=1)

    def rows(v, shape):
        return lax.broadcast_in_dim(v, shape, [0])

    def body(x_gmem, out_gmem, weights_gmem, w_smem, x_smem, h0_smem, e_smem, w_bar, x_bar):
        group = lax.axis_index("warpgroup") if groups > 1 else 0
        _load_weights(weights_gmem, w_smem, w_bar, group)
        w0_s, w1_s, wg_s, wae_s, wa1_s, wa2_s, wm0_s = w_smem
        x_smem, e_smem = x_smem.at[group], e_smem.at[group]
        h0_smem = None if h0_smem is None else h0_smem.at[group]
        a_smem = None if registers else h0_smem.at[:, pl.ds(0, width)]  # attention's activations reuse h0's buffer
        out_smem = e_smem.at[0] if keep else e_smem  # staging for the tile's output

        staged = functools.partial(_staged, registers=registers)

        stored = functools.partial(_staged, registers=False)  # a left operand stored to shared memory, always

        def fetch(tile, slot):
            plgpu.copy_gmem_to_smem(
                x_gmem.at[:, pl.ds(tile * TILE, TILE)], x_smem.at[slot], x_bar.at[group * slots + slot]
            )

        first = lax.axis_index("program") * groups + group
        stride = programs * groups
        if slots > 1:

            @pl.when(first < tiles)
            def _():
                fetch(first, 0)

        @pl.loop(first, tiles, step=stride)
        def _tile(tile):
            if slots > 1:  # this tile's features were fetched during the previous one; fetch the next
                slot = lax.rem(lax.div(tile - first, stride), slots)

                @pl.when(tile + stride < tiles)
                def _():
                    fetch(tile + stride, 1 - slot)
            else:
                slot = 0
                fetch(tile, slot)
            plgpu.barrier_wait(x_bar.at[group * slots + slot])
            x_tile = x_smem.at[slot]

            def embedding(w):
                h0 = relu(mm(x_tile.at[w], w0_s, HIDDEN))
                return relu(mm(staged(h0, h0_smem), w1_s, width))

            if keep or not registers:  # the previous tile's output must have left the buffer pass 1 / the mean write
                plgpu.wait_smem_to_gmem(0, wait_read_only=True)
            total, operands = None, []
            for w in range(num_workers):
                e = embedding(w)
                total = e if total is None else total + e
                if keep:
                    operands.append(stored(e, e_smem.at[w]))
            count = column(total, ones)
            mean = total * rows(1.0 / jnp.maximum(count, 1.0), total.shape)
            per_set = (
                mm(staged(mean, None if keep else e_smem), wg_s, width)
                if registers or not keep
                else mm(stored(mean, h0_smem.at[:, pl.ds(0, width)]), wg_s, width)
            )

            top = cast(jnp.full((TILE,), NEG, jnp.float32), row_layout)
            norm = cast(jnp.zeros((TILE,), jnp.float32), row_layout)
            pooled = cast(jnp.zeros((TILE, width), jnp.float32), plgpu.Layout.WGMMA)
            for w in range(num_workers):
                e_operand = operands[w] if keep else staged(embedding(w), e_smem)
                a = relu(mm(e_operand, wae_s, width) + per_set)
                a = relu(mm(staged(a, a_smem), wa1_s, width))
                scored = mm(staged(a, a_smem), wa2_s, SCORE_COLUMNS)  # a reduction over 16 columns, not the 112 of e
                score, is_valid = column(scored, 0), column(scored, VALID_SCORE)
                hidden = relu(mm(e_operand, wm0_s, width))
                score = jnp.where(is_valid > 0, score, NEG)
                new_top = jnp.maximum(top, score)
                scale = jnp.exp(top - new_top)
                weight = jnp.exp(score - new_top) * is_valid
                norm = norm * scale + weight
                pooled = pooled * rows(scale, pooled.shape) + rows(weight, pooled.shape) * hidden
                top = new_top
            inverse = jnp.where(norm > 0, 1.0 / jnp.where(norm > 0, norm, 1.0), 0.0)
            if not keep:
                plgpu.wait_smem_to_gmem(0, wait_read_only=True)
            stored(pooled * rows(inverse, pooled.shape), out_smem)
            plgpu.copy_smem_to_gmem(out_smem, out_gmem.at[pl.ds(tile * TILE, TILE)])

        plgpu.wait_smem_to_gmem(0)

    embedding_swizzle = swizzles["wae"]
    scratch = (
        [
            plgpu.SMEM(packed[k].shape, jnp.bfloat16, transforms=_transforms(packed[k].shape[1], swizzles[k]))
            for k in WEIGHTS
        ],
        plgpu.SMEM((groups, slots, num_workers, TILE, FEATURES), jnp.bfloat16, transforms=_transforms(FEATURES)),
        None if registers else plgpu.SMEM((groups, TILE, HIDDEN), jnp.bfloat16, transforms=_transforms(HIDDEN, 32)),
        plgpu.SMEM(
            (groups,) + ((num_workers,) if keep else ()) + (TILE, width),
            jnp.bfloat16,
            transforms=_transforms(width, embedding_swizzle),
        ),
        plgpu.Barrier(num_barriers=len(weights)),
        plgpu.Barrier(num_barriers=groups * slots),
    )
    # a kernel of several warpgroups allocates its shared memory for all of them (each indexes its own copies)
    shared = {"collective_axes": "warpgroup"} if groups > 1 else {}
    threads = {"num_threads": groups, "thread_name": "warpgroup"} if groups > 1 else {}

    def entry(x_gmem, *refs):
        *weights_gmem, out_gmem = refs
        pl.run_scoped(lambda *s: body(x_gmem, out_gmem, weights_gmem, *s), *scratch, **shared)

    return plgpu.kernel(
        entry,
        out_type=jax.ShapeDtypeStruct((sets, width), jnp.bfloat16),
        grid=(programs,),
        grid_names=("program",),
        interpret=interpret,
        **threads,
    )(features, *weights)


def pack_tail(params, width: int = WIDTH):
    """The tail kernel's padded bf16 weights: mlp2's last layer on the pooled hidden layer, then mlp3 on
    ``[self state, c]``.

    ``mlp2 (width, C)`` takes the kernel's pooled output ``P`` (ones column ``s = sum_i w_i``) to
    ``c = P W2 + s b2`` (``C``: mlp2's width padded to a multiple of 16); mlp3's first layer is two blocks,
    ``self (16, 160)`` on ``[self state, 1, 0...]`` (the 1 at column 6 carries the bias and the hidden ones column)
    and ``crowd (C, 160)`` on ``c``; then one block per further layer, the last one's value in each of 16 columns
    (the last block has no bias row).
    (Folding mlp2's last layer into mlp3's first, both affine, would save no product here, 50 < 100, and measured
    no less rounding error.) The value's own bias is left out: :func:`_flat_values` adds it in float32, where
    rounded to bf16 it was the largest of the tail's errors on small values."""
    tree = params.get("params", params)
    m1, m_b1 = _dense(tree["mlp2"], "dense_1")
    layers = [_dense(tree["mlp3"], f"dense_{i}") for i in range(len(tree["mlp3"]))]
    k0, b0 = layers[0]
    d_m, d_c = m1.shape
    hidden = [k.shape[1] for k, _ in layers]
    if not (_tail_fits(hidden, width) and k0.shape[0] == SELF_STATE_DIM + d_c and d_m < width):
        raise ValueError(
            f"the wgmma SARL tail needs mlp3 widths (< {HIDDEN}, < {width}..., 1) on [self state, "
            f"mlp2 output] and mlp2's hidden width < {width}; got mlp3 {tuple(hidden)}, mlp2 {m1.shape}"
        )
    crowd = -(-d_c // 16) * 16
    blocks = {
        "mlp2": _block(width, crowd, m1, m_b1, d_m),
        "self": _block(FEATURES, HIDDEN, k0[:SELF_STATE_DIM], b0, SELF_STATE_DIM, hidden[0]),
        "crowd": _block(crowd, HIDDEN, k0[SELF_STATE_DIM:]),
    }
    rows, ones = HIDDEN, hidden[0]
    for i, (kernel, bias) in enumerate(layers[1:], 1):
        if i == len(layers) - 1:
            blocks[f"mlp3_{i}"] = _block(rows, SCORE_COLUMNS, jnp.tile(kernel, (1, SCORE_COLUMNS)))
        else:
            blocks[f"mlp3_{i}"] = _block(rows, width, kernel, bias, ones, kernel.shape[1])
            rows, ones = width, kernel.shape[1]
    return {k: v.astype(jnp.bfloat16) for k, v in blocks.items()}


def _tail_call(pooled, own, tail, programs: int, config: WgmmaConfig, interpret):
    """``pooled (S, width)`` bf16 (the SARL kernel's output) and ``own (S, 16)`` bf16 (``[self state, 1, 0...]``) ->
    values ``(S, 16)`` float32, every column the value: mlp3 over tiles of 64 sets with its weights in shared memory,
    the chained products' left operands from registers (shared memory in the interpreter)."""
    sets, width = pooled.shape
    tiles = sets // TILE
    names = list(tail)
    weights = [tail[k] for k in names]
    on_gpu = interpret is None
    registers = config.registers and on_gpu
    groups, slots = config.warpgroups, 2
    crowd_columns = tail["mlp2"].shape[1]

    def mm(pairs, columns):
        def scope(acc_ref):
            for a, b in pairs:
                plgpu.wgmma(acc_ref, a, b)
            return acc_ref[...]

        return pl.run_scoped(scope, plgpu.ACC((TILE, columns), jnp.float32))

    def body(
        p_gmem, o_gmem, out_gmem, weights_gmem, w_smem, p_smem, o_smem, c_smem, h_smem, a_smem, out_smem, w_bar, x_bar
    ):
        group = lax.axis_index("warpgroup") if groups > 1 else 0
        _load_weights(weights_gmem, w_smem, w_bar, group)
        mlp2_w, self_w, crowd_w, *chain = w_smem
        p_smem, o_smem, out_smem = p_smem.at[group], o_smem.at[group], out_smem.at[group]
        c_smem = None if c_smem is None else c_smem.at[group]
        h_smem = None if h_smem is None else h_smem.at[group]
        a_smem = None if a_smem is None else a_smem.at[group]

        staged = functools.partial(_staged, registers=registers)

        def fetch(tile, slot):  # pooled and own rows arrive on a barrier each (one arrival a barrier)
            rows = pl.ds(tile * TILE, TILE)
            plgpu.copy_gmem_to_smem(p_gmem.at[rows], p_smem.at[slot], x_bar.at[(group * slots + slot) * 2])
            plgpu.copy_gmem_to_smem(o_gmem.at[rows], o_smem.at[slot], x_bar.at[(group * slots + slot) * 2 + 1])

        first = lax.axis_index("program") * groups + group
        stride = programs * groups

        @pl.when(first < tiles)
        def _():
            fetch(first, 0)

        @pl.loop(first, tiles, step=stride)
        def _tile(tile):
            slot = lax.rem(lax.div(tile - first, stride), slots)

            @pl.when(tile + stride < tiles)
            def _():
                fetch(tile + stride, 1 - slot)

            plgpu.barrier_wait(x_bar.at[(group * slots + slot) * 2])
            plgpu.barrier_wait(x_bar.at[(group * slots + slot) * 2 + 1])
            crowd = staged(mm([(p_smem.at[slot], mlp2_w)], crowd_columns), c_smem)
            x = jnp.maximum(mm([(o_smem.at[slot], self_w), (crowd, crowd_w)], HIDDEN), 0.0)
            operand = staged(x, h_smem)
            for i, w in enumerate(chain):
                last = i == len(chain) - 1
                x = mm([(operand, w)], SCORE_COLUMNS if last else width)
                if not last:
                    operand = staged(jnp.maximum(x, 0.0), a_smem)
            plgpu.wait_smem_to_gmem(0, wait_read_only=True)  # the previous tile's values have left the buffer
            out_smem[...] = x
            plgpu.commit_smem()
            plgpu.copy_smem_to_gmem(out_smem, out_gmem.at[pl.ds(tile * TILE, TILE)])

        plgpu.wait_smem_to_gmem(0)

    scratch = (
        [plgpu.SMEM(w.shape, jnp.bfloat16, transforms=_transforms(w.shape[1], 32)) for w in weights],
        plgpu.SMEM((groups, slots, TILE, width), jnp.bfloat16, transforms=_transforms(width, 32)),
        plgpu.SMEM((groups, slots, TILE, FEATURES), jnp.bfloat16, transforms=_transforms(FEATURES, 32)),
        None
        if registers
        else plgpu.SMEM((groups, TILE, crowd_columns), jnp.bfloat16, transforms=_transforms(crowd_columns, 32)),
        None if registers else plgpu.SMEM((groups, TILE, HIDDEN), jnp.bfloat16, transforms=_transforms(HIDDEN, 32)),
        None if registers else plgpu.SMEM((groups, TILE, width), jnp.bfloat16, transforms=_transforms(width, 32)),
        plgpu.SMEM((groups, TILE, SCORE_COLUMNS), jnp.float32),
        plgpu.Barrier(num_barriers=len(weights)),
        plgpu.Barrier(num_barriers=groups * slots * 2),
    )
    shared = {"collective_axes": "warpgroup"} if groups > 1 else {}
    threads = {"num_threads": groups, "thread_name": "warpgroup"} if groups > 1 else {}

    def entry(p_gmem, o_gmem, *refs):
        *weights_gmem, out_gmem = refs
        pl.run_scoped(lambda *s: body(p_gmem, o_gmem, out_gmem, weights_gmem, *s), *scratch, **shared)

    return plgpu.kernel(
        entry,
        out_type=jax.ShapeDtypeStruct((sets, SCORE_COLUMNS), jnp.float32),
        grid=(programs,),
        grid_names=("program",),
        interpret=interpret,
        **threads,
    )(pooled, own, *weights)


def _programs(config: WgmmaConfig, tiles: int) -> int:
    """Persistent programs to launch: ``config.programs`` or the SM count, and never more than have a tile to take
    (a small batch launches no idle programs; in the interpreter each one costs about a second)."""
    programs = config.programs
    if programs is None:
        programs = int(getattr(jax.devices()[0], "core_count", 0) or 132)
    return max(1, min(programs, -(-tiles // config.warpgroups)))


def _interpreter_params():
    """Pallas' GPU interpreter parameters class, or ``None`` where this jax has none: from
    ``jax.experimental.pallas.mosaic_gpu`` where this jax exports it, else from the private module below."""
    public = getattr(plgpu, "InterpretGPUParams", None)
    if public is not None:
        return public
    try:  # the only private import of this backend: jax 0.10 does not export the GPU interpreter's parameters
        from jax._src.pallas.mosaic_gpu.interpret.params import InterpretGPUParams
    except ImportError:
        return None
    return InterpretGPUParams


def has_gpu_interpreter() -> bool:
    """Whether the kernel can run in Pallas' GPU interpreter (off a GPU) with this jax."""
    return _interpreter_params() is not None


def _interpret(config: WgmmaConfig):
    interpret = config.interpret if config.interpret is not None else jax.default_backend() != "gpu"
    if not interpret:
        return None
    params = _interpreter_params()
    if params is None:
        raise RuntimeError(
            f"the wgmma SARL kernel needs a GPU or Pallas' GPU interpreter, which jax "
            f"{jax.__version__} does not provide where expected"
        )
    return params()


WORDS = FEATURES // 2  # a row of the kernel's input as 32-bit words of two bf16 features


def _word(low, high):
    """Two float32 arrays rounded to bf16 and packed in one 32-bit word, ``low`` first in memory."""
    bits = lambda x: lax.bitcast_convert_type(x.astype(jnp.bfloat16), jnp.uint16).astype(jnp.uint32)  # noqa: E731
    return bits(low) | (bits(high) << 16)


def _interleaved(words):
    """``WORDS`` uint32 arrays of one shape ``X`` -> ``X + (FEATURES,)`` bf16, the features minor, in one
    elementwise pass in the output's order (so XLA writes it coalesced): one select per word.

    (A stack along the minor axis is written operand by operand, 2-byte stores 32 bytes apart; a select per bf16
    feature would compute every feature for each of the 16 entries of a row.)"""
    shape = words[0].shape
    index = lax.broadcasted_iota(jnp.int32, shape + (WORDS,), len(shape))
    out = words[0][..., None]
    for j in range(1, WORDS):
        out = jnp.where(index == j, words[j][..., None], out)
    return lax.bitcast_convert_type(out, jnp.bfloat16).reshape(shape + (FEATURES,))


def _kernel_inputs(columns, valid, own):
    """The kernels' inputs from the joint state's 13 feature ``columns`` (each worker-major, ``(N, S)`` float32),
    ``valid (N, S)`` and the self state's 6 columns ``own`` (each ``(S,)``): features ``(N, S', 16)`` bf16 (padded
    workers' rows all zero, the validity in column 13) and ``[own, 1, 0...]`` ``(S', 16)`` bf16, ``S'`` the sets
    padded to whole tiles.

    The worker's own four words (its seven features and the validity) are written once, through an optimization
    barrier, and the interleaving pass reads them: left to XLA, the pass either computes every feature for every
    word of a row or first writes five of the features as float32 planes."""
    sets = valid.shape[1]
    padded = -(-sets // TILE) * TILE
    masked = [jnp.where(valid, col, 0.0) for col in columns] + [valid.astype(jnp.float32)]
    per_set = [_word(masked[2 * j], masked[2 * j + 1]) for j in range(SELF_STATE_DIM // 2)]
    worker = lax.optimization_barrier([_word(masked[j], masked[j + 1]) for j in range(SELF_STATE_DIM, len(masked), 2)])
    words = per_set + list(worker)
    words += [jnp.zeros(valid.shape, jnp.uint32)] * (WORDS - len(words))
    features = jnp.pad(_interleaved(words), ((0, 0), (0, padded - sets), (0, 0)))
    own = [jnp.broadcast_to(jnp.asarray(col, jnp.float32), (sets,)) for col in own]
    own_words = [_word(own[2 * j], own[2 * j + 1]) for j in range(SELF_STATE_DIM // 2)]
    own_words.append(_word(jnp.ones((sets,), jnp.float32), jnp.zeros((sets,), jnp.float32)))
    own_words += [jnp.zeros((sets,), jnp.uint32)] * (WORDS - len(own_words))
    return features, jnp.pad(_interleaved(own_words), ((0, padded - sets), (0, 0)))


def _flat_values(params, features, own, sets: int, config: WgmmaConfig):
    """Kernel inputs (:func:`_kernel_inputs`) -> values ``(sets,)``: the per-worker kernel, then mlp2's last layer and
    mlp3 per set (the tail kernel, or XLA with bf16 operands and float32 accumulation as the Flax bf16 network)."""
    packed, tail = pack_params(params, config.width)
    programs = _programs(config, features.shape[1] // TILE)
    interpret = _interpret(config)
    pooled = _kernel_call(features, packed, features.shape[0], tail["ones_column"], programs, config, interpret)
    if config.tail == "kernel":
        values = _tail_call(pooled, own, pack_tail(params, config.width), programs, config, interpret)
        return values[:sets, 0] + tail["mlp3"][-1][1][0]
    pooled = pooled[:sets].astype(jnp.float32)
    kernel, bias = tail["mlp2_last"]
    ones = tail["ones_column"]
    bf16 = jnp.bfloat16

    def dense(x, kernel, bias):
        return jnp.dot(x.astype(bf16), kernel.astype(bf16), preferred_element_type=jnp.float32) + bias

    crowd = dense(pooled[:, :ones], kernel, 0.0) + pooled[:, ones : ones + 1] * bias
    x = jnp.concatenate([own[:sets, :SELF_STATE_DIM].astype(jnp.float32), crowd], axis=-1)
    layers = tail["mlp3"]
    for i, (k, b) in enumerate(layers):
        x = dense(x, k, b)
        if i < len(layers) - 1:
            x = jnp.maximum(x, 0.0)
    return x[:, 0]


def _state_values(params, state, mask, config: WgmmaConfig):
    """``(S, N, 13)``, ``(S, N)`` -> ``(S,)``."""
    state, mask, own = value_networks.prepare_set(state, mask, JOINT_STATE_DIM, "wgmma SARL")
    columns = [state[..., j].astype(jnp.float32).T for j in range(JOINT_STATE_DIM)]
    features, own = _kernel_inputs(columns, mask.T, [own[:, j] for j in range(SELF_STATE_DIM)])
    return _flat_values(params, features, own, state.shape[0], config)


@dataclasses.dataclass(frozen=True)
class _AgentStatic:
    kinematics: str
    config: WgmmaConfig


def _agent_values_flat(params, robot, humans, static: _AgentStatic):
    """Robot fields ``(S, ...)``, humans ``(S, N, ...)`` -> ``(S,)``: the joint state built straight into the
    kernel's layout (no ``(S, N, 13)`` float32 array, no gather of the self state from it)."""
    # the per-set frame is written out once (the features' fusion would otherwise recompute its trig per entry);
    # the columns are worker-major, the output's order
    workers = jax.tree.map(lambda a: jnp.moveaxis(a, 1, 0), humans)  # (N, S, ...)
    frame = lax.optimization_barrier(joint_features.robot_frame(robot, static.kinematics))
    columns = joint_features.frame_columns(joint_features.expand_frame(frame, lambda a: a[None]), workers)
    valid = jnp.broadcast_to(jnp.asarray(workers.mask, bool), columns[0].shape)
    features, own = _kernel_inputs(columns, valid, frame[1])
    return _flat_values(params, features, own, valid.shape[1], static.config)


def _over_sets(flat_fn, state, mask):
    """``flat_fn(state (S, N, F), mask (S, N)) -> (S,)`` on ``state (..., N, F)``: leading axes flattened."""
    values = flat_fn(state.reshape((-1,) + state.shape[-2:]), mask.reshape((-1, mask.shape[-1])))
    return values.reshape(state.shape[:-2])


def _fold(tree, axes: int):
    """Leading ``axes`` axes of every leaf folded into one."""
    return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[axes:]), tree)


@jax.custom_batching.custom_vmap
def _values(params, state, mask, config):
    return _over_sets(functools.partial(_state_values, params, config=config), state, mask)


@_values.def_vmap
def _values_vmap(axis_size, in_batched, params, state, mask, config):
    params_b, state_b, mask_b, _ = in_batched
    if any(jax.tree.leaves(params_b)):  # per-run parameters (a vmapped sweep): the Flax bf16 network per run
        network = value_networks.make_value_network("sarl", dtype=jnp.bfloat16)
        in_axes = (jax.tree.map(lambda b: 0 if b else None, params_b), 0 if state_b else None, 0 if mask_b else None)
        return jax.vmap(network.apply, in_axes)(params, state, mask), True
    if not state_b:
        state = jnp.broadcast_to(state, (axis_size,) + state.shape)
    if not mask_b:
        mask = jnp.broadcast_to(mask, (axis_size,) + mask.shape)
    return _values(params, state, mask, config), True


@jax.custom_batching.custom_vmap
def _agent_values(params, robot, humans, static):
    batch = jnp.shape(robot.position)[:-1]  # the robot's leading (vmapped, folded) axes
    values = _agent_values_flat(params, _fold(robot, len(batch)), _fold(humans, len(batch)), static)
    return values.reshape(batch)


@_agent_values.def_vmap
def _agent_values_vmap(axis_size, in_batched, params, robot, humans, static):
    params_b, robot_b, humans_b, _ = in_batched
    if any(jax.tree.leaves(params_b)):  # per-run parameters: the Flax bf16 network per run
        network = value_networks.make_value_network("sarl", dtype=jnp.bfloat16)

        def one(p, r, h):
            state, mask = value_networks.network_input(network, r, h, static.kinematics)
            return network.apply(p, state, mask)

        axes = lambda b: jax.tree.map(lambda x: 0 if x else None, b)  # noqa: E731
        return jax.vmap(one, (axes(params_b), axes(robot_b), axes(humans_b)))(params, robot, humans), True
    grow = lambda tree, batched: jax.tree.map(  # noqa: E731
        lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)), tree, batched
    )
    return _agent_values(params, grow(robot, robot_b), grow(humans, humans_b), static), True


jax.tree_util.register_static(WgmmaConfig)
jax.tree_util.register_static(_AgentStatic)


def sarl_values(params, state, mask, config: WgmmaConfig | None = None):
    """SARL values ``(...)`` of ``state (..., N, 13)`` with ``mask (..., N)`` through the kernel (bf16 products).

    Works under ``vmap``: the vmapped axes fold into the kernel's set axis (one launch for every candidate of every
    environment); batched parameters fall back to the Flax bf16 network, one per run."""
    config = WgmmaConfig() if config is None else config
    state = jnp.asarray(state, jnp.float32)
    mask = jnp.asarray(mask)
    if state.ndim < 2 or state.shape[-1] != JOINT_STATE_DIM:
        raise ValueError(f"wgmma SARL expects state of shape (..., N, {JOINT_STATE_DIM}), got {state.shape}")
    if mask.shape != state.shape[:-1]:
        raise ValueError(f"wgmma SARL: mask shape {mask.shape} must equal state.shape[:-1] = {state.shape[:-1]}")
    return _values(params, state, mask, config)


def agent_values(params, robot, humans, kinematics: str = "holonomic", config: WgmmaConfig | None = None):
    """SARL value of the joint state of ``robot`` and ``humans`` (what :func:`sarl_values` computes on
    ``features.joint_state(robot, humans)``), with the features built straight into the kernel's input (one pass,
    bf16, worker-major) and the self state from the robot; the planner's path. A single state (robot fields
    unbatched, humans ``(N, ...)``) or vmapped over any axes, which fold into one launch."""
    config = WgmmaConfig() if config is None else config
    robot = jax.tree.map(jnp.asarray, robot)
    humans = jax.tree.map(jnp.asarray, humans)
    if jnp.shape(robot.position) != (2,) or jnp.ndim(humans.position) != 2:
        raise ValueError(
            f"wgmma agent_values takes one state (vmap it for batches): robot position (2,), humans "
            f"(N, 2); got {jnp.shape(robot.position)}, {jnp.shape(humans.position)}"
        )
    return _agent_values(params, robot, humans, _AgentStatic(kinematics, config))


def supported(network, config: WgmmaConfig | None = None) -> bool:
    """Whether ``network`` is a SARL these kernels compute (global state, no occupancy map, widths that fit the
    padding of ``config``, the default's without one; mlp3's widths too where the tail is a kernel)."""
    width = (WgmmaConfig() if config is None else config).width
    return (
        isinstance(network, value_networks.SARL)
        and network.with_global_state
        and not network.with_om
        and network.mlp1_dims[0] < HIDDEN
        and network.mlp1_dims[-1] < width
        and len(network.mlp1_dims) == 2
        and len(network.attention_dims) == 3
        and network.attention_dims[0] < width
        and network.attention_dims[1] < width
        and len(network.mlp2_dims) == 2
        and network.mlp2_dims[0] < width
        and (config is not None and config.tail == "xla" or _tail_fits(network.mlp3_dims, width))
    )


def _tail_fits(mlp3_dims, width: int) -> bool:
    """Whether the tail kernel holds mlp3 of these widths (first < 160, the others < ``width``, a scalar last)."""
    dims = tuple(mlp3_dims)
    return len(dims) >= 2 and dims[0] < HIDDEN and all(d < width for d in dims[1:-1]) and dims[-1] == 1


@dataclasses.dataclass(frozen=True, init=False)
class WgmmaBackend:
    """The ``"wgmma"`` value backend (:class:`jaxnav.value_backends.ValueBackend`): :func:`agent_values` with
    ``config`` (default :class:`WgmmaConfig` ``()``). Computes the SARLs :func:`supported` accepts; bf16 products,
    no derivative."""

    config: WgmmaConfig
    name: str = "wgmma"
    differentiable: bool = False

    def __init__(self, config: WgmmaConfig | None = None):
        if config is not None and not isinstance(config, WgmmaConfig):
            raise TypeError(f"the wgmma value backend's options are a WgmmaConfig, got {config!r}")
        object.__setattr__(self, "config", WgmmaConfig() if config is None else config)

    def supports(self, network) -> bool:
        return supported(network, self.config)

    def values(self, network, params, robot, humans, kinematics):
        return agent_values(params, robot, humans, kinematics, self.config)
