"""ACT (Action Chunking with Transformers, Zhao et al. 2023) with S2A2's acoustic encoders.

Architecture (paper Appendix "ACT"; LeRobot's ACT where the paper is silent):

* RGB: one ResNet-18 (frozen BatchNorm, optionally ImageNet weights) shared by the cameras;
  spatial map (N channels) and spectrogram (1 channel): their own ResNet-18 trained from scratch.
  Each layer-4 feature map goes through a 1x1 convolution to ``dim_model`` tokens; 2-D
  sinusoidal positions are added to queries and keys in every attention layer (DETR style).
* CVAE encoder (training only): a transformer over [cls, state, action chunk] with fixed 1-D
  sinusoidal positions, padded actions masked out of the keys; the cls output gives the mean
  and log-variance of a ``latent_dim`` latent. At inference the latent is 0.
* Transformer: post-norm, ``n_encoder_layers`` encoder layers over
  [latent, state, image tokens...] (learned positions for the first two) and
  ``n_decoder_layers`` decoder layers (1: LeRobot's fix of the upstream bug that left six of
  seven decoder layers unused) with ``horizon`` learned query positions.
* Loss: masked L1 (mean over B x horizon x d_action, padded steps contribute 0) plus
  ``kl_weight`` x KL(q(z | a, s) || N(0, I)) (summed over latent dims, mean over batch).
* Execution: temporal ensembling with ``temporal_ensemble_coeff`` (k = 0.01), one executed
  action per inference; set it to None to execute ``n_action_steps`` from each chunk instead.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from flax import nnx

from policies import base
from policies.base import OPTIMIZER_PRESETS, OptimizerPreset, PolicyConfig
from policies.encoders import (
    NORMS,
    ConvTokens,
    ResNet18,
    as_images,
    load_torchvision_resnet18,
    modality_channels,
    sinusoidal_1d,
)
from policies.layers import Linear, dropout, init_normal, init_uniform
from s2a2_jax.vocab import check_choice

# --------------------------------------------------------------------------------------------
# Transformer pieces
# --------------------------------------------------------------------------------------------


class KeySeq:
    """Deterministic stream of keys from one key (``fold_in`` with a counter); each call gives
    the next key, so it can be passed as :func:`policies.layers.dropout`'s ``key``."""

    def __init__(self, key):
        self.key = key
        self.i = 0

    def __call__(self):
        self.i += 1
        return jax.random.fold_in(self.key, self.i)


def _xavier(rngs, d_in, d_out, dtype):
    lin = Linear(d_in, d_out, rngs=rngs, dtype=dtype)
    bound = math.sqrt(6.0 / (d_in + d_out))
    lin.kernel[...] = init_uniform(rngs.params(), (d_in, d_out), -bound, bound)
    return lin


class LayerNorm(nnx.Module):
    """LayerNorm over the last axis, statistics in float32."""

    def __init__(self, d, eps=1e-5):
        self.scale = nnx.Param(jnp.ones((d,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((d,), jnp.float32))
        self.eps = eps

    def __call__(self, x):
        xf = x.astype(jnp.float32)
        mean = xf.mean(-1, keepdims=True)
        var = jnp.square(xf - mean).mean(-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps) * self.scale[...] + self.bias[...]
        return y.astype(x.dtype)


class Attention(nnx.Module):
    """Multi-head attention (torch nn.MultiheadAttention semantics: separate q/k/v input
    projections with bias, output projection)."""

    def __init__(self, dim, n_heads, *, rngs, dtype):
        if dim % n_heads:
            raise ValueError(f"dim_model {dim} not divisible by n_heads {n_heads}")
        self.q = _xavier(rngs, dim, dim, dtype)
        self.k = _xavier(rngs, dim, dim, dtype)
        self.v = _xavier(rngs, dim, dim, dtype)
        self.o = _xavier(rngs, dim, dim, dtype)
        self.n_heads = n_heads

    def __call__(self, q, k, v, key_mask=None):
        """q (B, Tq, D), k/v (B, Tk, D), key_mask (B, Tk) bool True = attend."""
        b, tq, d = q.shape
        tk = k.shape[1]
        h = self.n_heads
        qh = self.q(q).reshape(b, tq, h, d // h)
        kh = self.k(k).reshape(b, tk, h, d // h)
        vh = self.v(v).reshape(b, tk, h, d // h)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = jax.nn.dot_product_attention(qh, kh, vh, mask=mask)
        return self.o(out.reshape(b, tq, d))


class FeedForward(nnx.Module):
    def __init__(self, dim, d_ff, *, rngs, dtype):
        self.l1 = _xavier(rngs, dim, d_ff, dtype)
        self.l2 = _xavier(rngs, d_ff, dim, dtype)

    def __call__(self, x, rate, keys):
        return self.l2(dropout(jax.nn.relu(self.l1(x)), rate, keys))


class EncoderLayer(nnx.Module):
    """Post-norm transformer encoder layer; positions added to queries and keys."""

    def __init__(self, dim, n_heads, d_ff, dropout_rate, *, rngs, dtype):
        self.attn = Attention(dim, n_heads, rngs=rngs, dtype=dtype)
        self.ff = FeedForward(dim, d_ff, rngs=rngs, dtype=dtype)
        self.n1 = LayerNorm(dim)
        self.n2 = LayerNorm(dim)
        self.rate = dropout_rate

    def __call__(self, x, pos, key_mask=None, keys=None):
        qk = x + pos
        x = self.n1(x + dropout(self.attn(qk, qk, x, key_mask), self.rate, keys))
        return self.n2(x + dropout(self.ff(x, self.rate, keys), self.rate, keys))


class DecoderLayer(nnx.Module):
    """Post-norm transformer decoder layer (self-attention, cross-attention, feed-forward)."""

    def __init__(self, dim, n_heads, d_ff, dropout_rate, *, rngs, dtype):
        self.self_attn = Attention(dim, n_heads, rngs=rngs, dtype=dtype)
        self.cross_attn = Attention(dim, n_heads, rngs=rngs, dtype=dtype)
        self.ff = FeedForward(dim, d_ff, rngs=rngs, dtype=dtype)
        self.n1 = LayerNorm(dim)
        self.n2 = LayerNorm(dim)
        self.n3 = LayerNorm(dim)
        self.rate = dropout_rate

    def __call__(self, x, mem, qpos, mpos, keys=None):
        qk = x + qpos
        x = self.n1(x + dropout(self.self_attn(qk, qk, x), self.rate, keys))
        x = self.n2(x + dropout(self.cross_attn(x + qpos, mem + mpos, mem), self.rate, keys))
        return self.n3(x + dropout(self.ff(x, self.rate, keys), self.rate, keys))


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class ACTConfig(PolicyConfig):
    """ACT hyperparameters (defaults: the paper's table and LeRobot's ACT)."""

    name: ClassVar[str] = "act"

    optimizer: OptimizerPreset = OPTIMIZER_PRESETS["act"]
    """AdamW, lr 1e-5, weight decay 1e-4, constant, batch 8."""
    horizon: int = 100
    """Action chunk length H_act."""
    n_action_steps: int = 1
    """Executed actions per inference (1 with temporal ensembling)."""
    n_obs_steps: int = 1
    """ACT sees only the current observation."""
    dim_model: int = 512
    """Transformer width."""
    n_heads: int = 8
    """Attention heads."""
    dim_feedforward: int = 3200
    """Feed-forward hidden width."""
    n_encoder_layers: int = 4
    """Transformer encoder layers."""
    n_decoder_layers: int = 1
    """Transformer decoder layers (1, see module docstring)."""
    n_vae_encoder_layers: int = 4
    """CVAE encoder layers."""
    latent_dim: int = 32
    """CVAE latent size."""
    use_vae: bool = True
    """Train with the CVAE (otherwise the latent is always 0 and there is no KL)."""
    kl_weight: float = 10.0
    """beta_KL."""
    dropout: float = 0.1
    """Transformer dropout."""
    resnet_width: int = 64
    """ResNet-18 stem width of every encoder (64 = torchvision; stages are w, 2w, 4w, 8w)."""
    resnet_norm: str = "frozen_bn"
    """Norm of the RGB ResNet-18."""
    acoustic_norm: str = "frozen_bn"
    """Norm of the spatial-map and spectrogram ResNet-18s (same constructor, from scratch)."""
    pretrained_backbone: str | None = None
    """Optional torchvision ResNet-18 weights (.npz / .safetensors) for the RGB encoder."""
    temporal_ensemble_coeff: float | None = 0.01
    """k of the temporal-ensembling weights exp(-k i); None disables ensembling."""

    def __post_init__(self):
        super().__post_init__()
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                f"temporal ensembling executes one action per inference: n_action_steps must be "
                f"1, got {self.n_action_steps} (or set temporal_ensemble_coeff=None)"
            )
        if self.n_obs_steps != 1:
            raise ValueError(f"ACT uses one observation step, got n_obs_steps={self.n_obs_steps}")
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model {self.dim_model} not divisible by n_heads {self.n_heads}")
        check_choice("resnet_norm", self.resnet_norm, NORMS)
        check_choice("acoustic_norm", self.acoustic_norm, NORMS)

    @classmethod
    def presets(cls) -> dict[str, dict[str, Any]]:
        small = dict(n_heads=2, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1)
        return {
            "paper": {},
            "tiny": dict(
                small,
                dim_model=32,
                dim_feedforward=64,
                latent_dim=8,
                horizon=8,
                resnet_width=8,
                image_hw=(32, 32),
                map_hw=(32, 32),
                spec_hw=(32, 32),
                optimizer=dataclasses.replace(OPTIMIZER_PRESETS["act"], lr=1e-3, batch_size=16),
            ),
            "quick": dict(
                n_heads=4,
                n_encoder_layers=2,
                n_vae_encoder_layers=2,
                dim_model=128,
                dim_feedforward=512,
                latent_dim=16,
                horizon=20,
                resnet_width=16,
                image_hw=(64, 64),
                map_hw=(64, 64),
                spec_hw=(64, 64),
                optimizer=dataclasses.replace(OPTIMIZER_PRESETS["act"], lr=1e-4, batch_size=16),
                # Heavier weight on the older predictions than the paper's 0.01: measured
                # better on the small runs this preset is for (docs/learning.md).
                temporal_ensemble_coeff=0.1,
            ),
            "ci": dict(
                small,
                dim_model=16,
                dim_feedforward=32,
                latent_dim=4,
                horizon=4,
                resnet_width=4,
                image_hw=(16, 16),
                map_hw=(16, 16),
                spec_hw=(16, 16),
                optimizer=dataclasses.replace(
                    OPTIMIZER_PRESETS["act"], lr=1e-3, batch_size=4, train_steps=20
                ),
            ),
        }

    def create(self, key: jax.Array) -> ACT:
        model = ACT(self, rngs=nnx.Rngs(key))
        if self.pretrained_backbone is not None:
            load_torchvision_resnet18(model.encoders["rgb"], self.pretrained_backbone)
        return model

    def exec_init(self, obs):
        if self.temporal_ensemble_coeff is None:
            return base.queue_init(self, obs)
        return base.ensemble_init(self, obs)

    def exec_step(self, model, state, obs, key):
        if self.temporal_ensemble_coeff is None:
            return base.queue_step(self, model, state, obs, key)
        return base.ensemble_step(self, model, state, obs, key, self.temporal_ensemble_coeff)


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


class ACT(nnx.Module):
    """ACT model; see the module docstring. Inputs are normalized (policies.base)."""

    def __init__(self, cfg: ACTConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dt = cfg.compute_dtype
        d = cfg.dim_model
        enc, proj = {}, {}
        for k in cfg.obs_keys:
            if k in cfg.vector_keys:
                continue
            norm = cfg.resnet_norm if k == "rgb" else cfg.acoustic_norm
            c_in = modality_channels(k, cfg.n_map_channels)
            enc[k] = ResNet18(c_in, norm, rngs=rngs, dtype=dt, width=cfg.resnet_width)
            proj[k] = ConvTokens(enc[k].out_channels, d, rngs=rngs, dtype=dt)
        self.encoders = nnx.Dict(enc)
        self.token_proj = nnx.Dict(proj)
        self.state_proj = Linear(cfg.state_dim, d, rngs=rngs, dtype=dt)
        self.latent_proj = Linear(cfg.latent_dim, d, rngs=rngs, dtype=dt)
        self.pos_1d = nnx.Param(init_normal(rngs.params(), (2, d)))
        layer = lambda: EncoderLayer(
            d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, rngs=rngs, dtype=dt
        )
        self.enc_layers = nnx.List([layer() for _ in range(cfg.n_encoder_layers)])
        self.dec_layers = nnx.List(
            [
                DecoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, rngs=rngs, dtype=dt)
                for _ in range(cfg.n_decoder_layers)
            ]
        )
        self.dec_norm = LayerNorm(d)
        self.query_pos = nnx.Param(init_normal(rngs.params(), (cfg.horizon, d)))
        self.action_head = Linear(d, cfg.d_action, rngs=rngs, dtype=dt)
        if cfg.use_vae:
            self.vae_cls = nnx.Param(init_normal(rngs.params(), (1, d)))
            self.vae_state_proj = Linear(cfg.state_dim, d, rngs=rngs, dtype=dt)
            self.vae_action_proj = Linear(cfg.d_action, d, rngs=rngs, dtype=dt)
            self.vae_layers = nnx.List([layer() for _ in range(cfg.n_vae_encoder_layers)])
            self.vae_out = Linear(d, 2 * cfg.latent_dim, rngs=rngs, dtype=dt)

    # ---- pieces ----------------------------------------------------------------------------

    def _tokens(self, obs):
        """Observation tokens (B, n, D) and their positions (n, D) (without latent/state)."""
        toks, poss = [], []
        for k in self.cfg.obs_keys:
            if k in self.cfg.vector_keys:
                continue
            x = as_images(k, obs[k])[:, -1]  # (B, V, H, W, C): current step
            b, v = x.shape[:2]
            f = self.encoders[k](x.reshape(b * v, *x.shape[2:]))
            t, p = self.token_proj[k](f)  # (B*V, n, D), (n, D)
            toks.append(t.reshape(b, v * t.shape[1], t.shape[2]))
            poss.append(jnp.tile(p, (v, 1)))
        return toks, poss

    def _vae(self, state, actions, is_pad, keys):
        """Posterior mean and log-variance (B, latent_dim) each."""
        cfg = self.cfg
        b = state.shape[0]
        cls = jnp.broadcast_to(self.vae_cls[...].astype(cfg.compute_dtype), (b, 1, cfg.dim_model))
        x = jnp.concatenate(
            [cls, self.vae_state_proj(state)[:, None], self.vae_action_proj(actions)], axis=1
        )
        pos = sinusoidal_1d(x.shape[1], cfg.dim_model).astype(x.dtype)
        mask = jnp.concatenate([jnp.ones((b, 2), bool), ~is_pad], axis=1)
        for lyr in self.vae_layers:
            x = lyr(x, pos, mask, keys)
        out = self.vae_out(x[:, 0]).astype(jnp.float32)
        return out[:, : cfg.latent_dim], out[:, cfg.latent_dim :]

    def _decode(self, obs, z, keys):
        """Predicted chunk (B, horizon, d_action) given latent z (B, latent_dim)."""
        _, y = self._features(obs, z, keys)
        return self.action_head(y).astype(jnp.float32)

    def _features(self, obs, z, keys):
        """Encoder output (B, 2 + n_tokens, D) and normed decoder output (B, horizon, D)."""
        cfg = self.cfg
        dt = cfg.compute_dtype
        state = base.state_vector(cfg, obs)[:, -1]
        b = state.shape[0]
        toks, poss = self._tokens(obs)
        x = jnp.concatenate(
            [self.latent_proj(z)[:, None], self.state_proj(state)[:, None], *toks], axis=1
        ).astype(dt)
        pos = jnp.concatenate([self.pos_1d[...], *poss], axis=0).astype(dt)[None]
        for lyr in self.enc_layers:
            x = lyr(x, pos, None, keys)
        qpos = self.query_pos[...].astype(dt)[None]
        y = jnp.zeros((b, cfg.horizon, cfg.dim_model), dt)
        for lyr in self.dec_layers:
            y = lyr(y, x, qpos, pos, keys)
        return x, self.dec_norm(y)

    # ---- contract --------------------------------------------------------------------------

    def loss(self, batch, key):
        """Masked L1 + kl_weight * KL; ``(loss, {"l1_loss", "kld_loss"})``."""
        cfg = self.cfg
        cfg.validate_batch(batch)
        obs = batch["obs"]
        actions = batch["actions"].astype(jnp.float32)
        is_pad = batch["action_is_pad"].astype(bool)
        keys = KeySeq(key)
        state = base.state_vector(cfg, obs)[:, -1]
        b = state.shape[0]
        if cfg.use_vae:
            mu, logvar = self._vae(state, actions, is_pad, keys)
            z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(keys(), mu.shape)
            kld = (-0.5 * (1 + logvar - mu**2 - jnp.exp(logvar))).sum(-1).mean()
        else:
            z = jnp.zeros((b, cfg.latent_dim), jnp.float32)
            kld = jnp.zeros((), jnp.float32)
        pred = self._decode(obs, z, keys)
        l1 = (jnp.abs(pred - actions) * (~is_pad)[..., None]).mean()
        loss = l1 + cfg.kl_weight * kld
        return loss, {"l1_loss": l1, "kld_loss": kld}

    def sample_actions(self, obs, key):
        """Chunk (B, horizon, d_action) with latent 0 and no dropout (``key`` unused)."""
        del key
        cfg = self.cfg
        cfg.validate_obs(obs)
        b = obs["state"].shape[0]
        return self._decode(obs, jnp.zeros((b, cfg.latent_dim), jnp.float32), None)

    def latent_tokens(self, obs, key):
        """Per-token features of one inference (latent 0, no dropout; ``key`` unused).

        Returns:
            ``{"intermediate": (B, 2 + n_tokens, dim_model), "final": (B, horizon, dim_model)}``
            float32: the transformer encoder output over [latent, state, observation tokens]
            and the decoder output after its final LayerNorm, the input of ``action_head``.
        """
        del key
        cfg = self.cfg
        cfg.validate_obs(obs)
        b = obs["state"].shape[0]
        mem, y = self._features(obs, jnp.zeros((b, cfg.latent_dim), jnp.float32), None)
        return {"intermediate": mem.astype(jnp.float32), "final": y.astype(jnp.float32)}

    def latents(self, obs_history, key):
        """Latent features of one inference for the paper's t-SNE analysis (Appendix B).

        Args:
            obs_history: normalized observations ``{key: (B, T_obs, ...)}``, as
                :meth:`sample_actions` takes them.
            key: PRNG key (unused: ACT's inference is deterministic).

        Returns:
            ``{"intermediate": (B, dim_model), "final": (B, dim_model)}`` float32:
            ``intermediate`` is the transformer encoder's output (the memory the decoder
            attends to) averaged over its [latent, state, image/acoustic] tokens; ``final`` is
            the decoder output just before the action head (after the decoder LayerNorm)
            averaged over the ``horizon`` query tokens. The action head is affine, so
            ``action_head(final)`` equals the mean over the chunk of :meth:`sample_actions`.
        """
        return base.mean_tokens(self.latent_tokens(obs_history, key))
