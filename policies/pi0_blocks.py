"""Transformer blocks of the pi0-style policy: rotary positions, grouped/multi-query
attention, the two-expert Gemma-style decoder (:class:`DualBackbone`) and the SigLIP-style
image encoder (:class:`ViT`), each a :class:`LayerStack` of its layers run by one ``lax.scan``.

Layers compute in ``dtype`` with float32 parameters; softmax and normalization statistics are
float32. See :mod:`policies.pi0` for how the policy wires them.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import nnx

from policies.encoders import conv2d

f32 = jnp.float32

# --------------------------------------------------------------------------------------------
# A stack of identical layers, run by one lax.scan
# --------------------------------------------------------------------------------------------


def _take(x, i: int):
    """Entry ``i`` of the leading (layer) axis of an array or a ``jax.ShapeDtypeStruct``."""
    if isinstance(x, jax.ShapeDtypeStruct):
        return jax.ShapeDtypeStruct(x.shape[1:], x.dtype)
    return x[i]


class LayerStack(nnx.Module):
    """``depth`` layers of one structure whose parameters are stacked on a leading axis.

    Built from ``depth`` calls of ``make()`` (so the parameters are drawn in the same order and
    take the same values as a Python list of the layers); :meth:`scan` runs them in one
    ``lax.scan``, which XLA lowers and compiles once instead of once per layer (the paper
    preset's 18 backbone and 27 ViT layers unrolled were 86 % of its training program).

    The parameter paths hold the stack: ``<name>.stack.<sub>.kernel`` of shape
    ``(depth, ...)``. ``stack[i]`` is a read-only view of layer ``i`` (a module with that
    layer's slice of every parameter, a copy: writing to it does not change the stack).
    """

    unroll: int | bool = 1
    """``lax.scan``'s ``unroll`` for every stack (class-wide): True lowers every layer, as a
    Python loop over the layers would (``benchmarks/compile_time.py`` sets it for its
    reference); results are the same either way."""

    def __init__(self, make, depth: int):
        if depth < 1:
            raise ValueError(f"a layer stack needs depth >= 1, got {depth}")
        layers = [make() for _ in range(depth)]
        graphdef, *_ = nnx.split(layers[0])
        states = [nnx.split(layer)[1] for layer in layers]
        self.depth = depth
        self.stack = nnx.merge(graphdef, jax.tree.map(lambda *xs: jnp.stack(xs), *states))

    def __len__(self) -> int:
        return self.depth

    def __getitem__(self, i: int) -> nnx.Module:
        if not -self.depth <= i < self.depth:
            raise IndexError(f"layer {i} of a stack of {self.depth}")
        graphdef, state = nnx.split(self.stack)
        return nnx.merge(graphdef, jax.tree.map(lambda x: _take(x, i % self.depth), state))

    def scan(self, body, carry, xs=None, *, remat: bool = False):
        """Runs ``body(layer, carry, x) -> (carry, y)`` over the layers in order.

        Args:
            body: one layer's step; ``layer`` is the module of that layer's parameters.
            carry: the pytree passed from layer to layer (None leaves allowed).
            xs: a pytree of per-layer inputs with a leading ``depth`` axis, or None.
            remat: recompute each layer's activations in the backward pass
                (``jax.checkpoint`` of the step: gradient checkpointing per layer).

        Returns:
            ``(carry, ys)`` with ``ys`` the per-layer outputs stacked (depth, ...).
        """
        graphdef, state = nnx.split(self.stack)

        def step(c, inp):
            st, x = inp
            return body(nnx.merge(graphdef, st), c, x)

        if remat:
            step = jax.checkpoint(step)
        return jax.lax.scan(step, carry, (state, xs), unroll=LayerStack.unroll)


# --------------------------------------------------------------------------------------------
# Rotary positions
# --------------------------------------------------------------------------------------------


def apply_rope(x: jax.Array, positions: jax.Array, max_wavelength: float = 10_000.0) -> jax.Array:
    """Rotary position embedding (Gemma layout: the two halves of the head dim are rotated).

    Args:
        x: (B, L, H, D) queries or keys, D even.
        positions: (B, L) integer or float token positions.

    Returns:
        (B, L, H, D) rotated, same dtype as ``x`` (the rotation is computed in float32).
    """
    d = x.shape[-1]
    freq_exponents = 2.0 * jnp.arange(d // 2, dtype=f32) / d
    timescale = max_wavelength**freq_exponents
    radians = positions.astype(f32)[..., None] / timescale  # (B, L, D/2)
    radians = radians[..., None, :]  # (B, L, 1, D/2)
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x.astype(f32), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


# --------------------------------------------------------------------------------------------
# Gemma-style blocks
# --------------------------------------------------------------------------------------------


class RMSNorm(nnx.Module):
    """Gemma RMSNorm: ``x / sqrt(mean(x^2) + eps) * (1 + scale)``, scale initialised to 0."""

    def __init__(self, dim: int, eps: float = 1e-6):
        self.scale = nnx.Param(jnp.zeros((dim,), f32))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        xf = x.astype(f32)
        y = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + self.eps)
        return (y * (1.0 + self.scale[...])).astype(x.dtype)


class GatedMLP(nnx.Module):
    """Gemma feed-forward: ``down(gelu_tanh(gate(x)) * up(x))``."""

    def __init__(self, width: int, hidden: int, *, dtype, rngs: nnx.Rngs):
        kw = dict(use_bias=False, dtype=dtype, rngs=rngs)
        self.gate = nnx.Linear(width, hidden, **kw)
        self.up = nnx.Linear(width, hidden, **kw)
        self.down = nnx.Linear(hidden, width, **kw)

    def __call__(self, x):
        return self.down(jax.nn.gelu(self.gate(x), approximate=True) * self.up(x))


@dataclasses.dataclass(frozen=True)
class ExpertShape:
    """Layer shape of one backbone expert.

    Attributes:
        width: residual stream width.
        mlp_dim: gated-MLP hidden size.
    """

    width: int
    mlp_dim: int


class ExpertLayer(nnx.Module):
    """One expert's weights of one backbone layer (the attention itself is shared)."""

    def __init__(self, shape: ExpertShape, n_heads, n_kv_heads, head_dim, *, dtype, rngs):
        kw = dict(use_bias=False, dtype=dtype, rngs=rngs)
        self.n_heads, self.n_kv_heads, self.head_dim = n_heads, n_kv_heads, head_dim
        self.pre_attn_norm = RMSNorm(shape.width)
        self.q_proj = nnx.Linear(shape.width, n_heads * head_dim, **kw)
        self.kv_proj = nnx.Linear(shape.width, 2 * n_kv_heads * head_dim, **kw)
        self.o_proj = nnx.Linear(n_heads * head_dim, shape.width, **kw)
        self.pre_ffw_norm = RMSNorm(shape.width)
        self.mlp = GatedMLP(shape.width, shape.mlp_dim, dtype=dtype, rngs=rngs)

    def qkv(self, x, positions):
        """(B, L, W) -> q (B, L, H, D), k and v (B, L, K, D); RoPE applied to q and k."""
        b, n, _ = x.shape
        h = self.pre_attn_norm(x)
        q = self.q_proj(h).reshape(b, n, self.n_heads, self.head_dim)
        kv = self.kv_proj(h).reshape(b, n, 2, self.n_kv_heads, self.head_dim)
        k, v = kv[:, :, 0], kv[:, :, 1]
        return apply_rope(q, positions), apply_rope(k, positions), v

    def finish(self, x, attn_out):
        """Residual after the shared attention, then the gated MLP block."""
        x = x + self.o_proj(attn_out.reshape(*attn_out.shape[:2], -1)).astype(x.dtype)
        return x + self.mlp(self.pre_ffw_norm(x)).astype(x.dtype)


def attention(q, k, v, mask):
    """Grouped/multi-query attention with a boolean mask, softmax in float32.

    Args:
        q: (B, Lq, H, D); k, v: (B, Lk, K, D) with H divisible by K.
        mask: (B, Lq, Lk) bool.

    Returns:
        (B, Lq, H, D) in q's dtype.
    """
    b, lq, h, d = q.shape
    kh = k.shape[2]
    qg = q.reshape(b, lq, kh, h // kh, d)
    logits = jnp.einsum("bqkgd,bskd->bkgqs", qg, k, preferred_element_type=f32)
    logits = logits * (d**-0.5)
    logits = jnp.where(mask[:, None, None], logits, jnp.finfo(f32).min)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bkgqs,bskd->bqkgd", probs, v)
    return out.reshape(b, lq, h, d)


class DualLayer(nnx.Module):
    """One backbone layer: prefix-expert and action-expert weights sharing one attention."""

    def __init__(
        self,
        prefix: ExpertShape,
        suffix: ExpertShape,
        n_heads,
        n_kv_heads,
        head_dim,
        *,
        dtype,
        rngs,
    ):
        self.prefix = ExpertLayer(prefix, n_heads, n_kv_heads, head_dim, dtype=dtype, rngs=rngs)
        self.suffix = ExpertLayer(suffix, n_heads, n_kv_heads, head_dim, dtype=dtype, rngs=rngs)

    def __call__(self, xp, xs, pos_p, pos_s, mask, cache):
        """Runs the layer on the prefix and/or suffix streams.

        Args:
            xp: (B, Lp, Wp) prefix stream or None.
            xs: (B, Ls, Ws) suffix stream or None.
            pos_p, pos_s: (B, Lp) / (B, Ls) positions (None with their stream).
            mask: (B, Lq, Lk) bool, queries = [prefix; suffix] present streams, keys = cached
                prefix (if ``cache``) followed by the present streams.
            cache: ``(k, v)`` of the prefix, each (B, Lp, K, D), or None.

        Returns:
            ``(xp, xs, (k, v))`` with the keys/values of the present streams (B, L, K, D).
        """
        qs, ks, vs = [], [], []
        if xp is not None:
            q, k, v = self.prefix.qkv(xp, pos_p)
            qs.append(q), ks.append(k), vs.append(v)
        if xs is not None:
            q, k, v = self.suffix.qkv(xs, pos_s)
            qs.append(q), ks.append(k.astype(qs[0].dtype)), vs.append(v.astype(qs[0].dtype))
        q = jnp.concatenate(qs, axis=1)
        k_new = jnp.concatenate(ks, axis=1)
        v_new = jnp.concatenate(vs, axis=1)
        if cache is not None:
            k = jnp.concatenate([cache[0].astype(k_new.dtype), k_new], axis=1)
            v = jnp.concatenate([cache[1].astype(v_new.dtype), v_new], axis=1)
        else:
            k, v = k_new, v_new
        out = attention(q, k, v, mask)
        lp = 0 if xp is None else xp.shape[1]
        if xp is not None:
            xp = self.prefix.finish(xp, out[:, :lp])
        if xs is not None:
            xs = self.suffix.finish(xs, out[:, lp:])
        return xp, xs, (k_new, v_new)


class DualBackbone(nnx.Module):
    """The two-expert Gemma-style decoder (PaliGemma + action expert)."""

    def __init__(
        self,
        prefix: ExpertShape,
        suffix: ExpertShape,
        depth,
        n_heads,
        n_kv_heads,
        head_dim,
        *,
        dtype,
        remat: bool,
        rngs,
    ):
        if n_heads % n_kv_heads:
            raise ValueError(f"n_heads={n_heads} must be a multiple of n_kv_heads={n_kv_heads}")
        if head_dim % 2:
            raise ValueError(f"head_dim must be even for rotary positions, got {head_dim}")
        self.layers = LayerStack(
            lambda: DualLayer(
                prefix, suffix, n_heads, n_kv_heads, head_dim, dtype=dtype, rngs=rngs
            ),
            depth,
        )
        self.prefix_norm = RMSNorm(prefix.width)
        self.suffix_norm = RMSNorm(suffix.width)
        self.remat = remat

    def __call__(self, xp, xs, pos_p, pos_s, mask, kv_cache=None, train: bool = False):
        """Runs all layers in one ``lax.scan`` (each layer rematerialized in the backward pass
        when ``self.remat`` and ``train``: gradient checkpointing is for training only).

        Args:
            xp, xs, pos_p, pos_s, mask: as :meth:`DualLayer.__call__`.
            kv_cache: per-layer prefix ``(k, v)`` stacked as (depth, B, Lp, K, D) arrays, or None.

        Returns:
            ``(xp, xs, kv)``: final-normed streams (None where absent) and the per-layer keys and
            values of the present streams, stacked (depth, B, L, K, D).
        """

        def body(layer, carry, cache):
            xp, xs, kv = layer(*carry, pos_p, pos_s, mask, cache)
            return (xp, xs), kv

        remat = self.remat and train
        (xp, xs), kv = self.layers.scan(body, (xp, xs), kv_cache, remat=remat)
        xp = None if xp is None else self.prefix_norm(xp)
        xs = None if xs is None else self.suffix_norm(xs)
        return xp, xs, kv


# --------------------------------------------------------------------------------------------
# SigLIP-style ViT
# --------------------------------------------------------------------------------------------


class ViTBlock(nnx.Module):
    """Pre-LN transformer block (LayerNorm, multi-head self-attention, GELU MLP, biases)."""

    def __init__(self, width: int, mlp_dim: int, n_heads: int, *, dtype, rngs: nnx.Rngs):
        if width % n_heads:
            raise ValueError(f"ViT width {width} must be divisible by its heads {n_heads}")
        self.n_heads = n_heads
        self.ln1 = nnx.LayerNorm(width, epsilon=1e-6, dtype=dtype, rngs=rngs)
        self.qkv = nnx.Linear(width, 3 * width, dtype=dtype, rngs=rngs)
        self.out = nnx.Linear(width, width, dtype=dtype, rngs=rngs)
        self.ln2 = nnx.LayerNorm(width, epsilon=1e-6, dtype=dtype, rngs=rngs)
        self.fc1 = nnx.Linear(width, mlp_dim, dtype=dtype, rngs=rngs)
        self.fc2 = nnx.Linear(mlp_dim, width, dtype=dtype, rngs=rngs)

    def __call__(self, x):
        b, n, w = x.shape
        qkv = self.qkv(self.ln1(x)).reshape(b, n, 3, self.n_heads, w // self.n_heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        full = jnp.ones((b, n, n), bool)
        x = x + self.out(attention(q, k, v, full).reshape(b, n, w))
        return x + self.fc2(jax.nn.gelu(self.fc1(self.ln2(x)), approximate=True))


class ViT(nnx.Module):
    """SigLIP-style image encoder: patch embedding, learned positions, pre-LN blocks, final LN.

    Images in [0, 1] are mapped to [-1, 1] (SigLIP's input range) inside.
    """

    def __init__(self, image_hw, patch, width, depth, mlp_dim, n_heads, *, dtype, remat, rngs):
        if image_hw[0] % patch or image_hw[1] % patch:
            raise ValueError(f"image_hw {image_hw} must be divisible by the ViT patch {patch}")
        self.patch_embed = nnx.Conv(
            3,
            width,
            (patch, patch),
            strides=(patch, patch),
            padding="VALID",
            dtype=dtype,
            rngs=rngs,
        )
        n_tok = (image_hw[0] // patch) * (image_hw[1] // patch)
        self.pos_embed = nnx.Param(
            jax.random.normal(rngs.params(), (n_tok, width), f32) * (1.0 / math.sqrt(width))
        )
        self.blocks = LayerStack(
            lambda: ViTBlock(width, mlp_dim, n_heads, dtype=dtype, rngs=rngs), depth
        )
        self.norm = nnx.LayerNorm(width, epsilon=1e-6, dtype=dtype, rngs=rngs)
        self.remat = remat

    def __call__(self, images, train: bool = False):
        """(B, H, W, 3) in [0, 1] -> (B, n_patches, width) tokens (remat only if ``train``)."""
        pe, p = self.patch_embed, self.patch_embed.kernel.shape[0]
        dt = pe.dtype or images.dtype
        # nnx.Conv's parameters and sums, through conv2d (a matmul of the patches under
        # encoders.convolutions_as_matmuls).
        x = conv2d((images * 2.0 - 1.0).astype(dt), pe.kernel[...].astype(dt), stride=p)
        x = x + pe.bias[...].astype(dt)
        x = x.reshape(x.shape[0], -1, x.shape[-1])
        x = x + self.pos_embed[...].astype(x.dtype)
        x, _ = self.blocks.scan(lambda blk, h, _: (blk(h), None), x, remat=self.remat and train)
        return self.norm(x)
