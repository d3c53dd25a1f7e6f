"""VQ-BeT (Lee et al. 2024) in Flax NNX: a residual VQ-VAE over action chunks and a GPT.

Architecture (paper Appendix "VQ-BeT", LeRobot's ``modeling_vqbet.py`` defaults):

* Encoders: per visual modality a :class:`policies.encoders.KeypointEncoder` (ResNet-18 with
  GroupNorm, random init; spatial softmax with 32 keypoints; ReLU-linear), as in Diffusion
  Policy; RGB is resized to ``encoder_hw`` (84 x 84) first, one encoder is shared by the
  cameras. Each camera / acoustic modality and the state give
  one token per observation step.
* Policy: a decoder-only GPT (8 layers, 512 wide, 8 heads, causal mask, dropout 0.1, learned
  positions) over ``n_obs_steps`` x (per-step tokens) followed by ``n_query_tokens`` = 3 learned
  action query tokens. The output at query token j predicts action chunk j (steps
  ``[5 j, 5 j + 5)`` of the 15-step horizon): logits of both residual-VQ levels (16 codes each)
  and, for every (level, code), a continuous offset of the whole chunk; the chunk is
  ``decode(codes) + sum_levels offset[level, code_level]``.
* Residual VQ-VAE (:class:`policies.rvq.ResidualVQVAE`): MLP encoder of a flattened 5-step
  chunk, 2-level residual quantization with 16 codes per level, MLP decoder.

Training runs in two explicit phases, ``cfg.phases = (("vqvae", 20_000), ("policy", N))``;
the trainer runs them in order and resumes inside the right one from its step counter:

1. ``model.loss(batch, key, phase="vqvae")`` (= :meth:`VQBeT.vqvae_loss`): L1 reconstruction of
   the batch's action chunks through the VQ bottleneck (straight-through) + codebook loss +
   ``vq_commit`` x commitment loss. Only VQ-VAE parameters receive gradients.
2. ``model.loss(batch, key, phase="policy")`` (the default; = :meth:`VQBeT.policy_loss`): the
   paper's Eq. (m), ``offset_weight`` (10000) x L1(offset-corrected chunk) + 5 x focal(primary
   code) + 0.5 x focal(secondary code), focal gamma 2, averaged over the 3 chunks; the targets
   are the frozen VQ-VAE's codes of the ground-truth chunks. The VQ-VAE is frozen by
   ``stop_gradient`` (its gradients are exactly zero).

The optimizer of each phase: :meth:`VQBeTConfig.optimizer_for` (LeRobot trains the VQ-VAE with its
own Adam, lr 1e-3, wd 1e-4; the policy with the paper's table). Start each phase with a fresh
optimizer state, and mask updates with ``model.trainable(phase)`` (an ``nnx`` filter) so that
nothing, not even weight decay, moves the frozen VQ-VAE. In LeRobot the 20,000 VQ-VAE steps count
towards the total training steps; the paper preset does the same (20,000 + 80,000 = 100,000).

Inference (:meth:`VQBeT.sample_actions`): codes are sampled at temperature 0.1 from each level's
predicted distribution, decoded and offset-corrected; the base action queue executes 5 steps.

Deviations from LeRobot, on purpose: the paper's loss (3 query tokens, disjoint chunks covering
the 15-step horizon) instead of LeRobot's extra per-observation-step predictions; the
codebooks are learned by the VQ-VAE losses (plus a "revive" term against dead codes) instead of
EMA updates with dead-code restarts, so the whole phase is one pure loss function.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from policies import base, encoders
from policies.layers import MLP, dropout
from policies.rvq import ResidualVQVAE
from s2a2_jax.vocab import check_choice, unknown

f32 = jnp.float32

# --------------------------------------------------------------------------------------------
# Focal loss
# --------------------------------------------------------------------------------------------


def focal_loss(logits: jax.Array, labels: jax.Array, gamma: float = 2.0) -> jax.Array:
    """Per-sample focal loss ``-(1 - p_c)^gamma log p_c`` (Lin et al. 2017; paper Eq. n).

    Args:
        logits: (..., C) unnormalized class scores.
        labels: (...) int class indices in [0, C).
        gamma: focusing exponent (0 gives the cross-entropy).

    Returns:
        (...) float32 losses (reduce them yourself).
    """
    logp_all = jax.nn.log_softmax(logits.astype(f32), axis=-1)
    logp = jnp.take_along_axis(logp_all, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]
    p = jnp.exp(logp)
    return -((1.0 - p) ** gamma) * logp


# --------------------------------------------------------------------------------------------
# minGPT
# --------------------------------------------------------------------------------------------


class GPTBlock(nnx.Module):
    """Pre-LN causal self-attention + GELU MLP (minGPT), dropout on residual branches."""

    def __init__(self, width: int, n_heads: int, n_layers: int, dropout: float, *, rngs):
        if width % n_heads:
            raise ValueError(f"GPT width {width} must be divisible by n_heads {n_heads}")
        init = nnx.initializers.normal(0.02)
        proj_init = nnx.initializers.normal(0.02 / math.sqrt(2 * n_layers))
        self.n_heads, self.dropout = n_heads, dropout
        self.ln1 = nnx.LayerNorm(width, rngs=rngs)
        self.qkv = nnx.Linear(width, 3 * width, kernel_init=init, rngs=rngs)
        self.proj = nnx.Linear(width, width, kernel_init=proj_init, rngs=rngs)
        self.ln2 = nnx.LayerNorm(width, rngs=rngs)
        self.fc = nnx.Linear(width, 4 * width, kernel_init=init, rngs=rngs)
        self.fc_out = nnx.Linear(4 * width, width, kernel_init=proj_init, rngs=rngs)

    def __call__(self, x, key=None):
        b, n, w = x.shape
        keys = [None] * 3 if key is None else list(jax.random.split(key, 3))
        qkv = self.qkv(self.ln1(x)).reshape(b, n, 3, self.n_heads, w // self.n_heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(w // self.n_heads)
        causal = jnp.tril(jnp.ones((n, n), bool))
        logits = jnp.where(causal, logits.astype(f32), jnp.finfo(f32).min)
        probs = dropout(jax.nn.softmax(logits, axis=-1), self.dropout, keys[0])
        att = jnp.einsum("bhqk,bkhd->bqhd", probs.astype(v.dtype), v).reshape(b, n, w)
        x = x + dropout(self.proj(att), self.dropout, keys[1])
        h = self.fc_out(jax.nn.gelu(self.fc(self.ln2(x)), approximate=False))
        return x + dropout(h, self.dropout, keys[2])


class GPT(nnx.Module):
    """Decoder-only transformer over pre-embedded tokens (learned positions, causal mask)."""

    def __init__(
        self,
        d_in: int,
        width: int,
        n_layers: int,
        n_heads: int,
        max_len: int,
        dropout: float,
        *,
        rngs: nnx.Rngs,
    ):
        self.embed = nnx.Linear(d_in, width, kernel_init=nnx.initializers.normal(0.02), rngs=rngs)
        self.pos = nnx.Param(jnp.zeros((max_len, width), f32))
        self.blocks = nnx.List(
            [GPTBlock(width, n_heads, n_layers, dropout, rngs=rngs) for _ in range(n_layers)]
        )
        self.ln_f = nnx.LayerNorm(width, rngs=rngs)
        self.dropout = dropout

    def __call__(self, tokens, key=None, return_middle: bool = False):
        """(B, L, d_in) -> (B, L, width); ``key`` None disables dropout.

        With ``return_middle`` also returns the output of the middle block, block
        ``max(n_layers // 2, 1) - 1`` (after half the blocks; the only block of a 1-layer GPT):
        the paper's intermediate-layer feature for its t-SNE analysis.
        """
        n = tokens.shape[1]
        if n > self.pos.shape[0]:
            raise ValueError(
                f"sequence of {n} tokens exceeds the GPT block size {self.pos.shape[0]}"
            )
        keys = [None] * (len(self.blocks) + 1)
        if key is not None:
            keys = list(jax.random.split(key, len(self.blocks) + 1))
        x = dropout(self.embed(tokens) + self.pos[...][:n], self.dropout, keys[0])
        middle = None
        for i, blk in enumerate(self.blocks):
            x = blk(x, keys[i + 1])
            if i == max(len(self.blocks) // 2, 1) - 1:
                middle = x
        x = self.ln_f(x)
        return (x, middle) if return_middle else x


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------

PHASES = ("vqvae", "policy")


@dataclasses.dataclass(frozen=True, kw_only=True)
class VQBeTConfig(base.PolicyConfig):
    """VQ-BeT: residual VQ-VAE over 5-step chunks + GPT with 3 action query tokens."""

    name = "vqbet"

    optimizer: base.OptimizerPreset = base.OPTIMIZER_PRESETS["vqbet"]
    """Optimizer of the policy phase (paper table: Adam 1e-4, wd 1e-6, 500 warm-up steps)."""
    vqvae_optimizer: base.OptimizerPreset = base.OptimizerPreset(
        name="adam", lr=1e-3, weight_decay=1e-4, batch_size=32, train_steps=20_000
    )
    """Optimizer of the VQ-VAE phase (LeRobot's VQ-VAE optimizer; the paper does not say)."""
    phases: tuple[tuple[str, int], ...] = (("vqvae", 20_000), ("policy", 80_000))
    """Training phases in order, (name, steps): the VQ-VAE alone, then the policy against it.
    The VQ-VAE phase runs on its own budget: ``train.py`` gives the policy phase the run's
    ``--steps`` after it (100k / 200k as in the paper; ``s2a2_jax.train.step.run_steps``)."""
    n_obs_steps: int = 5
    """Observation history (paper table: 5)."""
    horizon: int = 15
    """Predicted actions = n_query_tokens x action_chunk (paper table: 15)."""
    n_action_steps: int = 5
    """Actions executed per inference (paper table: 5)."""
    image_norm: str = "identity"
    """Visual normalization (paper table: identity)."""
    map_norm: str = "mean_std"
    """Normalization of the spatial map (the camera images and the spectrogram follow
    ``image_norm``). The simulation map peaks near 0.003 with a spatial contrast of about 5e-4;
    at that raw scale the first GroupNorm's epsilon (1e-5) drowns the contrast (the encoder's
    output moves about 5x less between two source positions than for a unit-range map), so the
    dataset's per-channel mean / std brings it to unit scale ("identity": the raw map)."""
    state_norm: str = "min_max"
    """State normalization (paper table: min/max)."""
    action_norm: str = "min_max"
    """Action normalization (paper table: min/max)."""
    encoder_hw: tuple[int, int] | None = (84, 84)
    """RGB is resized to this (H, W) before its encoder (paper: 84 x 84); None keeps image_hw."""
    resnet_width: int = 64
    """ResNet-18 stem width (64 = torchvision; stages are w, 2w, 4w, 8w)."""
    resnet_norm: str = "group"
    """Norm of the randomly initialised ResNets (LeRobot: GroupNorm)."""
    n_keypoints: int = 32
    """Spatial-softmax keypoints per encoder."""
    action_chunk: int = 5
    """Steps per VQ-VAE chunk / per action query token (H_q)."""
    n_query_tokens: int = 3
    """Action query tokens J."""
    vq_levels: int = 2
    """Residual VQ levels."""
    vq_codes: int = 16
    """Codebook size per level."""
    vq_hidden: int = 128
    """VQ-VAE MLP hidden width."""
    vq_embed: int = 256
    """VQ-VAE latent (code vector) size."""
    vq_commit: float = 0.25
    """Weight of the VQ commitment loss."""
    vq_revive: float = 0.1
    """Weight of the loss pulling every code towards its nearest batch residual (dead codes)."""
    gpt_width: int = 512
    """GPT width (also the token size)."""
    gpt_layers: int = 8
    """GPT layers."""
    gpt_heads: int = 8
    """GPT attention heads."""
    gpt_dropout: float = 0.1
    """GPT dropout (training only)."""
    head_hidden: int = 1024
    """Hidden width of the two-layer code and offset heads."""
    offset_weight: float = 10_000.0
    """lambda_off of the L1 loss on the offset-corrected chunk."""
    primary_code_weight: float = 5.0
    """lambda_1 of the first-level focal loss."""
    secondary_code_weight: float = 0.5
    """lambda_2 of the second-level focal loss."""
    focal_gamma: float = 2.0
    """Focal loss exponent."""
    temperature: float = 0.1
    """Code sampling temperature at inference."""

    def __post_init__(self):
        super().__post_init__()
        if self.horizon != self.n_query_tokens * self.action_chunk:
            raise ValueError(
                f"horizon = {self.horizon} must equal n_query_tokens x action_chunk = "
                f"{self.n_query_tokens} x {self.action_chunk}"
            )
        names = tuple(p[0] for p in self.phases)
        if names != PHASES or any(int(p[1]) < 0 for p in self.phases):
            raise ValueError(
                f"phases must be (('vqvae', steps), ('policy', steps)) with steps >= 0, got "
                f"{self.phases}"
            )
        check_choice("resnet_norm", self.resnet_norm, encoders.NORMS)
        check_choice("map_norm", self.map_norm, base.NORM_MODES)
        if self.gpt_width % self.gpt_heads:
            raise ValueError(f"gpt_width {self.gpt_width} not divisible by {self.gpt_heads} heads")
        if not 0.0 <= self.gpt_dropout < 1.0:
            raise ValueError(f"gpt_dropout must be in [0, 1), got {self.gpt_dropout}")
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")

    @classmethod
    def presets(cls) -> dict[str, dict[str, Any]]:
        """paper (the paper's numbers), quick (CPU laptop), tiny (tests), ci (smallest)."""
        small = dict(
            image_hw=(32, 32),
            map_hw=(64, 64),
            spec_hw=(32, 32),
            encoder_hw=None,
            resnet_width=8,
            n_keypoints=8,
            vq_hidden=32,
            vq_embed=16,
            gpt_width=32,
            gpt_layers=2,
            gpt_heads=2,
            gpt_dropout=0.0,
            head_hidden=64,
            phases=(("vqvae", 300), ("policy", 300)),
        )
        return {
            "paper": {},
            "quick": dict(
                image_hw=(96, 96),
                map_hw=(96, 96),
                spec_hw=(96, 96),
                encoder_hw=(84, 84),
                resnet_width=32,
                gpt_width=256,
                gpt_layers=4,
                gpt_heads=4,
                head_hidden=512,
                phases=(("vqvae", 2_000), ("policy", 18_000)),
                # All 15 predicted actions executed, not the paper's 5: with 5, the chunk
                # predicted from the still arm above the box puts the opening past the executed
                # steps, and the next chunk, from the same input, does again; measured with the
                # `oracle` condition (docs/learning.md): L&I 0/20 -> 19/20, localization
                # 2/100 -> 99/100 on the same checkpoints.
                n_action_steps=15,
            ),
            "tiny": dict(small, n_obs_steps=2),
            "ci": dict(small, n_obs_steps=1, gpt_layers=1, phases=(("vqvae", 50), ("policy", 50))),
        }

    def phase_steps(self) -> dict[str, int]:
        """``{phase: steps}`` in training order."""
        return {name: int(n) for name, n in self.phases}

    def phase_at(self, step: int) -> str:
        """The phase that global training step ``step`` (0-based) belongs to (for --resume)."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        end = 0
        for name, n in self.phases:
            end += int(n)
            if step < end:
                return name
        return self.phases[-1][0]

    def optimizer_for(self, phase: str) -> base.OptimizerPreset:
        """Optimizer settings of a training phase."""
        if phase not in PHASES:
            raise unknown("VQ-BeT phase", phase, PHASES)
        return self.vqvae_optimizer if phase == "vqvae" else self.optimizer

    @property
    def tokens_per_step(self) -> int:
        """Tokens per observation step: one per camera / acoustic modality, plus the state
        (with the diagnostic conditions' vectors)."""
        n = 1
        for k in self.obs_keys:
            if k not in self.vector_keys:
                n += self.n_cams if k == "rgb" else 1
        return n

    def create(self, key: jax.Array) -> VQBeT:
        """Builds the model with parameters drawn from ``key``."""
        return VQBeT(self, nnx.Rngs(params=key))


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


class VQBeT(nnx.Module):
    """VQ-BeT model (see the module docstring for the loss phases)."""

    def __init__(self, cfg: VQBeTConfig, rngs: nnx.Rngs):
        self.cfg = cfg
        w = cfg.gpt_width
        enc = {}
        proj = {}
        for k in cfg.obs_keys:
            if k in cfg.vector_keys:
                continue
            c_in = encoders.modality_channels(k, cfg.n_map_channels)
            # VQ-BeT resizes the camera images only.
            enc[k] = encoders.KeypointEncoder(
                c_in,
                norm=cfg.resnet_norm,
                width=cfg.resnet_width,
                n_keypoints=cfg.n_keypoints,
                resize_hw=cfg.encoder_hw if k == "rgb" else None,
                rngs=rngs,
            )
            proj[k] = nnx.Linear(2 * cfg.n_keypoints, w, rngs=rngs)
        self.encoders = nnx.Dict(enc)
        self.feature_proj = nnx.Dict(proj)
        self.state_proj = nnx.Linear(cfg.state_dim, w, rngs=rngs)
        self.query_tokens = nnx.Param(
            jax.random.normal(rngs.params(), (cfg.n_query_tokens, w), f32) * 0.02
        )
        n_tokens = cfg.n_obs_steps * cfg.tokens_per_step + cfg.n_query_tokens
        self.gpt = GPT(w, w, cfg.gpt_layers, cfg.gpt_heads, n_tokens, cfg.gpt_dropout, rngs=rngs)
        n_lc = cfg.vq_levels * cfg.vq_codes
        self.code_head = MLP((w, cfg.head_hidden, cfg.head_hidden, n_lc), rngs=rngs)
        self.offset_head = MLP(
            (w, cfg.head_hidden, cfg.head_hidden, n_lc * cfg.action_chunk * cfg.d_action),
            rngs=rngs,
        )
        self.vqvae = ResidualVQVAE(
            cfg.action_chunk,
            cfg.d_action,
            cfg.vq_hidden,
            cfg.vq_embed,
            cfg.vq_levels,
            cfg.vq_codes,
            rngs=rngs,
        )

    # ---- filters ------------------------------------------------------------------------

    def trainable(self, phase: str):
        """``nnx`` filter of the parameters a phase trains (use it to mask the optimizer)."""
        if phase not in PHASES:
            raise unknown("VQ-BeT phase", phase, PHASES)
        in_vq = nnx.PathContains("vqvae")
        if phase == "vqvae":
            return nnx.All(nnx.Param, in_vq)
        return nnx.All(nnx.Param, nnx.Not(in_vq))

    # ---- observation tokens ---------------------------------------------------------------

    def tokens(self, obs, train: bool) -> jax.Array:
        """Observation tokens (B, T_obs * tokens_per_step, gpt_width), step-major."""
        cfg = self.cfg
        cfg.validate_obs(obs)
        per_step = []
        for k in cfg.obs_keys:
            if k in cfg.vector_keys:
                if k == "state":  # one token: the state with the condition's other vectors
                    x = base.state_vector(cfg, obs).astype(f32)
                    per_step.append(self.state_proj(x)[:, :, None])
                continue
            x = obs[k].astype(f32)
            imgs = encoders.as_images(k, x)  # (B, T, V, H, W, C)
            b, t, v = imgs.shape[:3]
            feats = self.encoders[k](imgs.reshape(b * t * v, *imgs.shape[3:]), train)
            per_step.append(self.feature_proj[k](feats).reshape(b, t, v, -1))
        tok = jnp.concatenate(per_step, axis=2)  # (B, T, tokens_per_step, W)
        return tok.reshape(tok.shape[0], -1, tok.shape[-1])

    def heads(self, obs, key, train: bool):
        """GPT over [obs tokens, query tokens] -> code logits and offsets.

        Returns:
            ``logits (B, J, n_levels, n_codes)``, ``offsets (B, J, n_levels, n_codes, chunk,
            d_action)``.
        """
        cfg = self.cfg
        tok = self.tokens(obs, train)
        b = tok.shape[0]
        q = jnp.broadcast_to(self.query_tokens[...][None], (b, *self.query_tokens.shape))
        h = self.gpt(jnp.concatenate([tok, q], axis=1), key)[:, -cfg.n_query_tokens :]
        logits = self.code_head(h).reshape(b, cfg.n_query_tokens, cfg.vq_levels, cfg.vq_codes)
        offsets = self.offset_head(h).reshape(
            b, cfg.n_query_tokens, cfg.vq_levels, cfg.vq_codes, cfg.action_chunk, cfg.d_action
        )
        return logits, offsets

    def _chunks(self, batch):
        cfg = self.cfg
        actions = batch["actions"].astype(f32)
        b = actions.shape[0]
        chunks = actions.reshape(b, cfg.n_query_tokens, cfg.action_chunk, cfg.d_action)
        valid = ~batch["action_is_pad"].reshape(b, cfg.n_query_tokens, cfg.action_chunk)
        return chunks, valid.astype(f32)

    def decode_codes(self, codes, offsets):
        """Chunks from codes (..., n_levels) and offsets (..., n_levels, n_codes, chunk, d)."""
        vq = jax.lax.stop_gradient(self.vqvae.decode(self.vqvae.codes_to_latent(codes)))
        sel = jnp.take_along_axis(offsets, codes[..., None, None, None], axis=-3)[..., 0, :, :]
        return vq + jnp.sum(sel, axis=-3)

    def _sample_codes(self, logits, key):
        """Codes (..., n_levels) int32 sampled from softmax(logits / temperature)."""
        return jax.random.categorical(key, logits / self.cfg.temperature, axis=-1).astype(jnp.int32)

    # ---- losses ---------------------------------------------------------------------------

    def vqvae_loss(self, batch, key=None):
        """Phase 1: VQ-VAE loss on the batch's action chunks -> (loss, metrics)."""
        del key
        chunks, valid = self._chunks(batch)
        cfg = self.cfg
        flat = chunks.reshape(-1, cfg.action_chunk, cfg.d_action)
        return self.vqvae.loss(
            flat, valid.reshape(-1, cfg.action_chunk), cfg.vq_commit, cfg.vq_revive
        )

    def policy_loss(self, batch, key):
        """Phase 2: the paper's Eq. (m) against the frozen VQ-VAE -> (loss, metrics)."""
        cfg = self.cfg
        cfg.validate_batch(batch)
        chunks, valid = self._chunks(batch)
        b, j = chunks.shape[:2]
        codes, *_ = self.vqvae.encode(chunks.reshape(b * j, cfg.action_chunk, cfg.d_action))
        codes = jax.lax.stop_gradient(codes).reshape(b, j, cfg.vq_levels)
        k_drop, k_code = jax.random.split(key)
        logits, offsets = self.heads(batch["obs"], k_drop, train=True)
        # As LeRobot: the offset-corrected chunk uses codes sampled from the prediction (so the
        # offsets learn to correct the codes the policy actually picks).
        sampled = self._sample_codes(jax.lax.stop_gradient(logits), k_code)
        pred = self.decode_codes(sampled, offsets)  # (B, J, chunk, d)
        w = valid[..., None]
        l1 = jnp.sum(jnp.abs(pred - chunks) * w) / (jnp.sum(w) * cfg.d_action + 1e-8)
        fl = focal_loss(logits, codes, cfg.focal_gamma)  # (B, J, levels)
        chunk_w = (jnp.sum(valid, -1) > 0).astype(f32)[..., None]
        fl = jnp.sum(fl * chunk_w, axis=(0, 1)) / (jnp.sum(chunk_w) + 1e-8)  # (levels,)
        primary = fl[0]
        secondary = fl[1:].sum() if cfg.vq_levels > 1 else jnp.zeros((), f32)
        loss = (
            cfg.offset_weight * l1
            + cfg.primary_code_weight * primary
            + cfg.secondary_code_weight * secondary
        )
        acc = jnp.mean((jnp.argmax(logits, -1) == codes).astype(f32))
        return loss, {
            "offset_l1": l1,
            "focal_primary": primary,
            "focal_secondary": secondary,
            "code_accuracy": acc,
        }

    def loss(self, batch, key, phase: str = "policy"):
        """``(loss, metrics)`` of a training phase (``"vqvae"`` or ``"policy"``)."""
        if phase == "vqvae":
            return self.vqvae_loss(batch, key)
        if phase == "policy":
            return self.policy_loss(batch, key)
        raise unknown("VQ-BeT phase", phase, PHASES)

    # ---- inference ------------------------------------------------------------------------

    def sample_actions(self, obs, key):
        """(B, horizon, d_action) normalized actions; codes sampled at ``cfg.temperature``."""
        cfg = self.cfg
        logits, offsets = self.heads(obs, None, train=False)
        pred = self.decode_codes(self._sample_codes(logits, key), offsets)
        return pred.reshape(pred.shape[0], cfg.horizon, cfg.d_action)

    # ---- latent analysis ------------------------------------------------------------------

    def latent_tokens(self, obs, key=None):
        """Per-token GPT features of one inference (no dropout; ``key`` unused).

        Returns:
            ``{"intermediate": (B, L, gpt_width), "final": (B, n_query_tokens, gpt_width)}``
            float32: the middle GPT block's output over the whole sequence of L = T_obs x
            tokens_per_step observation tokens + n_query_tokens query tokens, and the GPT
            output (after its final LayerNorm) at the query tokens, the input of
            ``code_head`` and ``offset_head``.
        """
        del key
        cfg = self.cfg
        tok = self.tokens(obs, train=False)
        b = tok.shape[0]
        q = jnp.broadcast_to(self.query_tokens[...][None], (b, *self.query_tokens.shape))
        x, middle = self.gpt(jnp.concatenate([tok, q], axis=1), None, return_middle=True)
        return {
            "intermediate": middle.astype(f32),
            "final": x[:, -cfg.n_query_tokens :].astype(f32),
        }

    def latents(self, obs_history, key):
        """Latent features of one inference for the paper's t-SNE analysis (Appendix B).

        Args:
            obs_history: normalized observations ``{key: (B, n_obs_steps, ...)}``, as
                :meth:`sample_actions` takes them.
            key: PRNG key (unused: the features precede the code sampling).

        Returns:
            ``{"intermediate": (B, gpt_width), "final": (B, gpt_width)}`` float32:
            ``intermediate`` is the output of the middle GPT block (see :class:`GPT`) averaged
            over all observation and query tokens; ``final`` is the GPT output just before the
            code and offset heads, averaged over the ``n_query_tokens`` action query tokens.
        """
        return base.mean_tokens(self.latent_tokens(obs_history, key))
