"""A pi0-style flow-matching policy (Black et al. 2024) at configurable scale, in Flax NNX.

Structure (paper Appendix "pi0", openpi's ``pi0.py`` layout):

* **Prefix** (bidirectional): SigLIP-style ViT tokens of every camera (patches, learned positions,
  pre-LN blocks) linearly projected to the backbone width, then the tokens of the acoustic inputs:
  a ResNet-18 per acoustic modality (spatial map with N channels, spectrogram with 1), a 1x1
  projection of its feature map to the backbone width, plus 2-D sinusoidal positions. No text
  tokens: there is one task prompt per dataset here (deviation: the paper keeps a text prompt).
* **Suffix**: one state token (state zero-padded to ``max_state_dim`` = 32, linearly embedded) and
  ``horizon`` action tokens (noised actions zero-padded to ``max_action_dim`` = 32, embedded,
  concatenated with a sinusoidal embedding of the flow time and mixed by a swish MLP).
* **Backbone**: a Gemma-style decoder (RMSNorm with (1 + scale), rotary positions, GeGLU gated MLP,
  multi-query attention) made of two experts of equal depth and head layout: the prefix expert
  (PaliGemma's Gemma-2B in the paper preset) processes prefix tokens, the action expert
  (Gemma-300M) suffix tokens; in every layer both compute their own q/k/v from their own weights
  and attend *jointly* over the concatenated sequence, then apply their own output projection
  and MLP. The attention mask (:func:`make_attn_mask`) has the pi0 block pattern: prefix tokens
  see the whole prefix; the state token sees the prefix and itself; action tokens see everything.
* **Flow matching** (:func:`flow_matching_targets`): t ~ Beta(1.5, 1) * 0.999 + 0.001, x_t =
  t e + (1 - t) a, target velocity u = e - a, loss = mean over (real) action dims and unpadded
  steps of (v - u)^2.
* **Sampling**: 10 Euler steps from t = 1 (noise) to t = 0 (:func:`euler_integrate`); the prefix
  runs once and its keys/values are cached (:meth:`Pi0.prefix_kv`), each step runs only the suffix
  through the action expert (:meth:`Pi0.velocity_cached`).

Precision: ``cfg.dtype = "bfloat16"`` (paper preset) computes matmuls in bf16 with float32
parameters, float32 softmax/normalization statistics and a float32 loss. ``cfg.remat = True``
(paper preset) recomputes every backbone and ViT layer in the backward pass (gradient
checkpointing; the layers of each run in one ``lax.scan``, :class:`policies.pi0_blocks.LayerStack`).
Gradient clipping at 1.0 is in the optimizer preset (``OPTIMIZER_PRESETS["pi0"]``).

The paper fine-tunes pretrained weights (``lerobot/pi0_base``); none can be downloaded here, so
every preset trains from scratch. The ``paper`` preset has the pretrained model's shapes (SigLIP
So400m/14, Gemma-2B width 2048 / depth 18 / MLP 16384 / 8 query heads / 1 KV head / head 256,
Gemma-300M expert width 1024 / MLP 4096) for users who bring converted weights.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from policies import base, encoders
from policies.pi0_blocks import DualBackbone, ExpertShape, ViT
from s2a2_jax.vocab import check_choice

f32 = jnp.float32

# --------------------------------------------------------------------------------------------
# Masks, flow matching, Euler
# --------------------------------------------------------------------------------------------


def make_attn_mask(input_mask: jax.Array, ar_mask: jax.Array) -> jax.Array:
    """Block attention mask from per-token flags (openpi's ``make_attn_mask`` rule).

    Token i may attend to token j iff ``cumsum(ar)[j] <= cumsum(ar)[i]`` and both are valid: a
    token with ``ar = 1`` starts a new block that earlier tokens cannot see; tokens with
    ``ar = 0`` share the block of the token before them (bidirectional inside a block).

    Args:
        input_mask: (B, L) bool, True for real tokens.
        ar_mask: (L,) or (B, L) int/bool, 1 where a new causal block starts.

    Returns:
        (B, L, L) bool, ``mask[b, i, j]`` = query i may attend to key j.
    """
    ar = jnp.broadcast_to(jnp.asarray(ar_mask, jnp.int32), input_mask.shape)
    cum = jnp.cumsum(ar, axis=-1)
    allowed = cum[:, None, :] <= cum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return allowed & valid


def time_embedding(t: jax.Array, dim: int, min_period: float = 4e-3, max_period: float = 4.0):
    """Sinusoidal embedding of the flow time (openpi's ``posemb_sincos``).

    Args:
        t: (B,) times in [0, 1].
        dim: embedding size (even).

    Returns:
        (B, dim) float32 ``[sin(2 pi t / p), cos(2 pi t / p)]`` over log-spaced periods p.
    """
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2, dtype=f32)
    period = min_period * (max_period / min_period) ** fraction
    arg = t.astype(f32)[:, None] * (2.0 * jnp.pi / period)[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def sample_flow_time(key: jax.Array, batch_size: int, alpha: float = 1.5, beta: float = 1.0):
    """Flow time ``t = 0.999 * Beta(alpha, beta) + 0.001`` (pi0), shape (B,) float32."""
    return jax.random.beta(key, alpha, beta, (batch_size,), f32) * 0.999 + 0.001


def flow_matching_targets(actions: jax.Array, noise: jax.Array, t: jax.Array):
    """Noised actions and the target velocity of the linear path.

    Args:
        actions: (B, H, d) clean actions a.
        noise: (B, H, d) standard normal e.
        t: (B,) flow time.

    Returns:
        ``(x_t, u)``: x_t = t e + (1 - t) a and u = e - a, both (B, H, d).
    """
    tt = t[:, None, None]
    return tt * noise + (1.0 - tt) * actions, noise - actions


def euler_integrate(velocity_fn, x1: jax.Array, n_steps: int, has_aux: bool = False):
    """Integrates dx/dt = v(x, t) with ``n_steps`` Euler steps from t = 1 down to t = 0.

    Args:
        velocity_fn: ``v(x, t) -> dx/dt`` with x like ``x1`` and t a (B,) float32 array.
        x1: (B, ...) state at t = 1 (noise).
        n_steps: number of equal steps (dt = -1 / n_steps).
        has_aux: ``velocity_fn`` returns ``(v, aux)`` (aux a pytree); the aux of every step is
            then returned too, stacked in integration order (n_steps, ...).

    Returns:
        x at t = 0, same shape and dtype as ``x1`` (``(x, aux)`` with ``has_aux``).
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    dt = -1.0 / n_steps
    b = x1.shape[0]

    def step(x, i):
        t = jnp.full((b,), 1.0 + i * dt, f32)
        v = velocity_fn(x, t)
        v, aux = v if has_aux else (v, None)
        return x + dt * v.astype(x.dtype), aux

    x0, aux = jax.lax.scan(step, x1, jnp.arange(n_steps, dtype=f32))
    return (x0, aux) if has_aux else x0


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class Pi0Config(base.PolicyConfig):
    """pi0-style policy: ViT + acoustic ResNet tokens -> two-expert Gemma -> flow matching."""

    name = "pi0"

    optimizer: base.OptimizerPreset = base.OPTIMIZER_PRESETS["pi0"]
    """Paper table: AdamW 2.5e-5, wd 1e-2, 1k warm-up, cosine decay to 2.5e-6 over 30k, clip 1."""
    n_obs_steps: int = 1
    """Observation history (paper table: 1)."""
    horizon: int = 50
    """Action chunk H_pi (paper: 50)."""
    n_action_steps: int = 50
    """Actions executed per inference (paper table: 50)."""
    image_norm: str = "identity"
    """Visual normalization (paper table: identity; the ViT maps [0, 1] to [-1, 1] itself)."""
    map_norm: str = "mean_std"
    """Normalization of the spatial map (the camera images and the spectrogram follow
    ``image_norm``). The simulation map peaks near 0.003 with a spatial contrast of about 5e-4;
    at that raw scale the first GroupNorm's epsilon (1e-5) drowns the contrast (the encoder's
    output moves about 10x less between two source positions than for a unit-range map), so the
    dataset's per-channel mean / std brings it to unit scale ("identity": the raw map)."""
    state_norm: str = "mean_std"
    """State normalization (paper table: mean/std)."""
    action_norm: str = "mean_std"
    """Action normalization (paper table: mean/std)."""
    dtype: str = "bfloat16"
    """Compute dtype (paper: bf16 mixed precision; parameters stay float32)."""
    remat: bool = True
    """Gradient checkpointing of every ViT and backbone layer (``jax.checkpoint`` per layer)."""
    max_state_dim: int = 32
    """State is zero-padded to this size."""
    max_action_dim: int = 32
    """Actions are zero-padded to this size."""
    vit_patch: int = 14
    """ViT patch size, pixels (SigLIP So400m/14)."""
    vit_width: int = 1152
    """ViT width."""
    vit_depth: int = 27
    """ViT layers."""
    vit_mlp_dim: int = 4304
    """ViT MLP hidden size."""
    vit_heads: int = 16
    """ViT attention heads."""
    resnet_width: int = 64
    """Acoustic ResNet-18 stem width (64 = torchvision)."""
    resnet_norm: str = "group"
    """Norm of the randomly initialised acoustic ResNets."""
    width: int = 2048
    """Prefix expert (PaliGemma Gemma-2B) width."""
    mlp_dim: int = 16_384
    """Prefix expert gated-MLP hidden size."""
    expert_width: int = 1024
    """Action expert (Gemma-300M) width."""
    expert_mlp_dim: int = 4096
    """Action expert gated-MLP hidden size."""
    depth: int = 18
    """Backbone layers (shared by both experts)."""
    n_heads: int = 8
    """Query heads (both experts)."""
    n_kv_heads: int = 1
    """Key/value heads (1 = multi-query attention)."""
    head_dim: int = 256
    """Attention head size."""
    n_inference_steps: int = 10
    """Euler steps of the flow ODE at inference."""
    time_beta: tuple[float, float] = (1.5, 1.0)
    """Beta(alpha, beta) of the training flow time (then x 0.999 + 0.001)."""

    def __post_init__(self):
        super().__post_init__()
        if self.condition in base.DIAGNOSTIC_CONDITIONS:
            raise ValueError(
                f"pi0 attends from the state and actions to a prefix of image / audio tokens; "
                f"the vector-only diagnostic condition {self.condition!r} has none (valid for "
                "it: act, diffusion, vqbet)"
            )
        if self.d_state > self.max_state_dim:
            raise ValueError(f"d_state {self.d_state} exceeds max_state_dim {self.max_state_dim}")
        if self.d_action > self.max_action_dim:
            raise ValueError(
                f"d_action {self.d_action} exceeds max_action_dim {self.max_action_dim}"
            )
        for f in ("image_hw",):
            hw = getattr(self, f)
            if hw[0] % self.vit_patch or hw[1] % self.vit_patch:
                raise ValueError(f"{f} {hw} must be divisible by vit_patch {self.vit_patch}")
        if self.n_heads % self.n_kv_heads:
            raise ValueError(
                f"n_heads {self.n_heads} not a multiple of n_kv_heads {self.n_kv_heads}"
            )
        if self.head_dim % 2 or self.expert_width % 2:
            raise ValueError("head_dim and expert_width must be even")
        check_choice("resnet_norm", self.resnet_norm, encoders.NORMS)
        check_choice("map_norm", self.map_norm, base.NORM_MODES)
        if self.n_inference_steps < 1:
            raise ValueError(f"n_inference_steps must be >= 1, got {self.n_inference_steps}")

    @classmethod
    def presets(cls) -> dict[str, dict[str, Any]]:
        """paper (pretrained shapes), quick (CPU laptop), tiny (tests), ci (smallest)."""
        small = dict(
            image_hw=(32, 32),
            map_hw=(64, 64),
            spec_hw=(32, 32),
            dtype="float32",
            remat=False,
            vit_patch=8,
            vit_width=32,
            vit_depth=1,
            vit_mlp_dim=64,
            vit_heads=2,
            resnet_width=8,
            width=64,
            mlp_dim=128,
            expert_width=32,
            expert_mlp_dim=64,
            depth=2,
            n_heads=4,
            n_kv_heads=1,
            head_dim=16,
            horizon=8,
            n_action_steps=8,
        )
        return {
            "paper": {},
            "quick": dict(
                image_hw=(112, 112),
                map_hw=(112, 112),
                spec_hw=(112, 112),
                dtype="float32",
                remat=False,
                vit_patch=16,
                vit_width=192,
                vit_depth=4,
                vit_mlp_dim=768,
                vit_heads=3,
                resnet_width=32,
                width=256,
                mlp_dim=1024,
                expert_width=128,
                expert_mlp_dim=512,
                depth=4,
                n_heads=4,
                n_kv_heads=1,
                head_dim=64,
            ),
            "tiny": small,
            "ci": dict(small, depth=1, horizon=4, n_action_steps=4),
        }

    @property
    def prefix_len(self) -> int:
        """Number of prefix tokens: image patches of every camera + acoustic feature tokens."""
        n = 0
        if self.uses("rgb"):
            n += (
                self.n_cams
                * (self.image_hw[0] // self.vit_patch)
                * (self.image_hw[1] // self.vit_patch)
            )
        s = encoders.ResNet18.stride
        for k, hw in (("spatial_map", self.map_hw), ("spectrogram", self.spec_hw)):
            if self.uses(k):
                n += -(-hw[0] // s) * -(-hw[1] // s)
        return n

    def create(self, key: jax.Array) -> Pi0:
        """Builds the model with parameters drawn from ``key``."""
        return Pi0(self, nnx.Rngs(params=key))


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


def _pad_last(x: jax.Array, size: int) -> jax.Array:
    """Zero-pads the last axis of ``x`` to ``size``."""
    return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, size - x.shape[-1])])


class AcousticTokens(nnx.Module):
    """ResNet-18 of one acoustic modality + 1x1 conv to tokens + 2-D sinusoidal positions."""

    def __init__(self, c_in: int, cfg: Pi0Config, *, rngs: nnx.Rngs):
        dt = cfg.compute_dtype
        self.trunk = encoders.ResNet18(
            c_in, cfg.resnet_norm, rngs=rngs, dtype=dt, width=cfg.resnet_width
        )
        self.tokens = encoders.ConvTokens(self.trunk.out_channels, cfg.width, rngs=rngs, dtype=dt)

    def __call__(self, x, train: bool):
        tok, pos = self.tokens(self.trunk(x, train))
        return tok + pos.astype(tok.dtype)[None]


class Pi0(nnx.Module):
    """pi0-style flow-matching policy (see the module docstring)."""

    def __init__(self, cfg: Pi0Config, rngs: nnx.Rngs):
        self.cfg = cfg
        dt = cfg.compute_dtype
        if cfg.uses("rgb"):
            self.vit = ViT(
                cfg.image_hw,
                cfg.vit_patch,
                cfg.vit_width,
                cfg.vit_depth,
                cfg.vit_mlp_dim,
                cfg.vit_heads,
                dtype=dt,
                remat=cfg.remat,
                rngs=rngs,
            )
            self.img_proj = nnx.Linear(cfg.vit_width, cfg.width, dtype=dt, rngs=rngs)
        else:
            self.vit, self.img_proj = None, None
        acoustic = {}
        for k in ("spatial_map", "spectrogram"):
            if cfg.uses(k):
                acoustic[k] = AcousticTokens(
                    encoders.modality_channels(k, cfg.n_map_channels), cfg, rngs=rngs
                )
        self.acoustic = nnx.Dict(acoustic)
        self.backbone = DualBackbone(
            ExpertShape(cfg.width, cfg.mlp_dim),
            ExpertShape(cfg.expert_width, cfg.expert_mlp_dim),
            cfg.depth,
            cfg.n_heads,
            cfg.n_kv_heads,
            cfg.head_dim,
            dtype=dt,
            remat=cfg.remat,
            rngs=rngs,
        )
        ew = cfg.expert_width
        self.state_proj = nnx.Linear(cfg.max_state_dim, ew, dtype=dt, rngs=rngs)
        self.action_in_proj = nnx.Linear(cfg.max_action_dim, ew, dtype=dt, rngs=rngs)
        self.action_time_mlp_in = nnx.Linear(2 * ew, ew, dtype=dt, rngs=rngs)
        self.action_time_mlp_out = nnx.Linear(ew, ew, dtype=dt, rngs=rngs)
        self.action_out_proj = nnx.Linear(ew, cfg.max_action_dim, dtype=dt, rngs=rngs)

    # ---- token embedding ------------------------------------------------------------------

    def embed_prefix(self, obs, train: bool = False):
        """Prefix tokens (B, Lp, width), all bidirectional (ar = 0)."""
        cfg = self.cfg
        cfg.validate_obs(obs)
        toks = []
        if cfg.uses("rgb"):
            rgb = obs["rgb"][:, -1].astype(f32)  # (B, n_cams, H, W, 3), last obs step
            b, v = rgb.shape[:2]
            t = self.vit(rgb.reshape(b * v, *rgb.shape[2:]), train)
            t = self.img_proj(t)
            toks.append(t.reshape(b, v * t.shape[1], t.shape[-1]))
        for k, enc in self.acoustic.items():
            img = encoders.as_images(k, obs[k].astype(f32))[:, -1, 0]  # (B, H, W, C)
            toks.append(enc(img, train))
        return jnp.concatenate([t.astype(cfg.compute_dtype) for t in toks], axis=1)

    def embed_suffix(self, state, x_t, t):
        """Suffix tokens (B, 1 + H, expert_width) and their ar flags (1 + H,).

        Args:
            state: (B, d_state) current (normalized) state.
            x_t: (B, H, max_action_dim) noised actions.
            t: (B,) flow time.
        """
        cfg = self.cfg
        s = self.state_proj(_pad_last(state.astype(f32), cfg.max_state_dim))[:, None]
        a = self.action_in_proj(x_t)
        temb = time_embedding(t, cfg.expert_width).astype(a.dtype)
        temb = jnp.broadcast_to(temb[:, None], a.shape)
        h = self.action_time_mlp_in(jnp.concatenate([a, temb], axis=-1))
        h = self.action_time_mlp_out(jax.nn.swish(h))
        ar = jnp.zeros((1 + cfg.horizon,), jnp.int32).at[:2].set(1)
        return jnp.concatenate([s.astype(h.dtype), h], axis=1), ar

    def attn_mask(self, batch_size: int) -> jax.Array:
        """The full (B, Lp + 1 + H, Lp + 1 + H) boolean block mask of training."""
        cfg = self.cfg
        lp = cfg.prefix_len
        ar = jnp.zeros((lp + 1 + cfg.horizon,), jnp.int32).at[lp : lp + 2].set(1)
        return make_attn_mask(jnp.ones((batch_size, ar.shape[0]), bool), ar)

    # ---- velocity field -------------------------------------------------------------------

    def velocity_full(self, obs, x_t, t, train: bool = False):
        """v(x_t, t | obs) (B, H, max_action_dim) by one pass over prefix + suffix."""
        cfg = self.cfg
        xp = self.embed_prefix(obs, train)
        xs, _ = self.embed_suffix(obs["state"][:, -1], x_t, t)
        b, lp, ls = xp.shape[0], xp.shape[1], xs.shape[1]
        pos = jnp.broadcast_to(jnp.arange(lp + ls), (b, lp + ls))
        mask = self.attn_mask(b)
        _, hs, _ = self.backbone(xp, xs, pos[:, :lp], pos[:, lp:], mask, train=train)
        return self.action_out_proj(hs[:, -cfg.horizon :]).astype(f32)

    def prefix_kv(self, obs):
        """Runs the prefix once: per-layer keys/values, each (depth, B, Lp, K, D)."""
        return self._prefix(obs)[1]

    def _prefix(self, obs):
        """``(final-normed prefix hidden states (B, Lp, width), per-layer keys/values)``."""
        xp = self.embed_prefix(obs, train=False)
        b, lp = xp.shape[:2]
        pos = jnp.broadcast_to(jnp.arange(lp), (b, lp))
        mask = jnp.ones((b, lp, lp), bool)  # the prefix is bidirectional
        hp, _, kv = self.backbone(xp, None, pos, None, mask)
        return hp, kv

    def velocity_cached(self, kv, state, x_t, t):
        """v(x_t, t) (B, H, max_action_dim) from cached prefix keys/values: suffix-only pass."""
        return self.action_out_proj(self._action_features(kv, state, x_t, t)).astype(f32)

    def _action_features(self, kv, state, x_t, t):
        """Final-normed action-expert output at the action tokens (B, H, expert_width)."""
        cfg = self.cfg
        xs, ar = self.embed_suffix(state, x_t, t)
        b, ls = xs.shape[:2]
        lp = kv[0].shape[2]
        pos = jnp.broadcast_to(lp + jnp.arange(ls), (b, ls))
        cum = jnp.cumsum(ar)
        suffix_mask = cum[None, :] <= cum[:, None]  # (Ls, Ls)
        mask = jnp.concatenate([jnp.ones((ls, lp), bool), suffix_mask], axis=1)
        mask = jnp.broadcast_to(mask[None], (b, ls, lp + ls))
        _, hs, _ = self.backbone(None, xs, None, pos, mask, kv_cache=kv)
        return hs[:, -cfg.horizon :]

    # ---- loss and sampling ----------------------------------------------------------------

    def loss(self, batch, key):
        """Flow-matching loss (paper Eq. p) -> (loss, metrics)."""
        cfg = self.cfg
        cfg.validate_batch(batch)
        actions = _pad_last(batch["actions"].astype(f32), cfg.max_action_dim)
        b = actions.shape[0]
        k_noise, k_t = jax.random.split(key)
        noise = jax.random.normal(k_noise, actions.shape, f32)
        t = sample_flow_time(k_t, b, *cfg.time_beta)
        x_t, u = flow_matching_targets(actions, noise, t)
        v = self.velocity_full(batch["obs"], x_t.astype(cfg.compute_dtype), t, train=True)
        err = jnp.square(v - u)[..., : cfg.d_action]  # real action dims only
        w = (~batch["action_is_pad"]).astype(f32)[..., None]
        loss = jnp.sum(err * w) / (jnp.sum(w) * cfg.d_action + 1e-8)
        return loss, {"flow_mse": loss, "flow_time_mean": jnp.mean(t)}

    def sample_actions(self, obs, key, use_cache: bool = True):
        """(B, horizon, d_action) by ``n_inference_steps`` Euler steps from noise.

        With ``use_cache`` (default) the prefix runs once and each step reuses its keys and
        values; ``use_cache=False`` recomputes the whole sequence every step (reference).
        """
        cfg = self.cfg
        state = obs["state"][:, -1]
        b = state.shape[0]
        x1 = jax.random.normal(key, (b, cfg.horizon, cfg.max_action_dim), f32)
        if use_cache:
            kv = self.prefix_kv(obs)
            vel = lambda x, t: self.velocity_cached(kv, state, x.astype(cfg.compute_dtype), t)
        else:
            vel = lambda x, t: self.velocity_full(obs, x.astype(cfg.compute_dtype), t)
        return euler_integrate(vel, x1, cfg.n_inference_steps)[..., : cfg.d_action]

    def latents(self, obs_history, key):
        """Latent features of one inference for the paper's t-SNE analysis (Appendix B).

        Runs the cached-prefix Euler sampler of :meth:`sample_actions` (with the same ``key``
        the same noise, so the features belong to the chunk that call returns):

        * ``intermediate`` (B, width): the prefix expert's final hidden state (after its final
          RMSNorm) over the observation tokens (image patches and acoustic tokens), the
          "foundation-model side" of the paper, averaged over the prefix tokens;
        * ``final`` (B, expert_width): the action expert's final hidden state (after its final
          RMSNorm) at the ``horizon`` action tokens, the input of ``action_out_proj``, at the
          last Euler step (t = 1 / n_inference_steps), averaged over the action tokens.

        Args:
            obs_history: normalized observations ``{key: (B, n_obs_steps, ...)}``.
            key: PRNG key of the initial noise.

        Returns:
            ``{"intermediate": (B, D1), "final": (B, D2)}`` float32.
        """
        cfg = self.cfg
        cfg.validate_obs(obs_history)
        state = obs_history["state"][:, -1]
        b = state.shape[0]
        x1 = jax.random.normal(key, (b, cfg.horizon, cfg.max_action_dim), f32)
        hp, kv = self._prefix(obs_history)

        def vel(x, t):
            h = self._action_features(kv, state, x.astype(cfg.compute_dtype), t)
            return self.action_out_proj(h).astype(f32), jnp.mean(h.astype(f32), axis=1)

        _, final = euler_integrate(vel, x1, cfg.n_inference_steps, has_aux=True)
        return {"intermediate": jnp.mean(hp.astype(f32), axis=1), "final": final[-1]}
