"""Diffusion Policy (Chi et al. 2023) with S2A2's acoustic encoders.

Architecture (paper Appendix "Diffusion Policy"; LeRobot's Diffusion where the paper is silent):

* Each visual modality (RGB, shared by the cameras; spatial map; spectrogram) is encoded by its
  own :class:`policies.encoders.KeypointEncoder`, the camera images resized to ``resize_hw``
  (84 x 84) first and the acoustic views at their own resolution (224 x 224), as the paper does:
  ResNet-18 (GroupNorm, from scratch), a spatial softmax with ``n_keypoints`` (32) keypoints,
  flattened to 64 values and passed through Linear(64, 64) + ReLU. The features of all
  modalities and the state are concatenated per observation step and flattened over the
  ``n_obs_steps`` (2) steps: the global conditioning.
* Noise model: a FiLM-conditioned 1-D U-Net with ``down_dims`` (512, 1024, 2048), kernel 5,
  8 groups, Mish, a 128-d sinusoidal step embedding; FiLM scale and bias from
  [step embedding, global conditioning].
* Training: DDPM with 100 steps, ``squaredcos_cap_v2`` betas, epsilon prediction, MSE loss
  (optionally masked on padded steps; the paper and LeRobot do not mask).
* Sampling: 100 DDPM steps (x0 clipped to [-1, 1], "fixed_small" variance) or DDIM
  (``sampler="ddim"``, ``num_inference_steps``, eta = 0) as a faster option. Execution takes
  ``n_action_steps`` (8) actions starting at index ``n_obs_steps - 1`` of the 16-step horizon.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from policies.base import OPTIMIZER_PRESETS, OptimizerPreset, PolicyConfig, state_vector
from policies.encoders import (
    NORMS,
    GroupNorm,
    KeypointEncoder,
    as_images,
    conv1d,
    modality_channels,
)
from policies.layers import Linear, init_uniform
from s2a2_jax.vocab import check_choice, unknown

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
SAMPLERS = ("ddpm", "ddim")
PREDICTIONS = ("epsilon", "sample")

# --------------------------------------------------------------------------------------------
# Noise schedule and samplers (pure functions)
# --------------------------------------------------------------------------------------------


def make_betas(
    num_steps: int, schedule: str = "squaredcos_cap_v2", beta_start=1e-4, beta_end=0.02
) -> np.ndarray:
    """DDPM betas (num_steps,) float64.

    ``squaredcos_cap_v2`` (Nichol & Dhariwal 2021): ``beta_t = min(1 - abar((t+1)/T) / abar(t/T),
    0.999)`` with ``abar(s) = cos((s + 0.008) / 1.008 * pi / 2) ** 2``.
    """
    if schedule == "squaredcos_cap_v2":
        s = np.arange(num_steps + 1, dtype=np.float64) / num_steps
        abar = np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2
        return np.minimum(1.0 - abar[1:] / abar[:-1], 0.999)
    if schedule == "linear":
        return np.linspace(beta_start, beta_end, num_steps, dtype=np.float64)
    raise unknown("beta schedule", schedule, BETA_SCHEDULES)


def alphas_cumprod(betas: np.ndarray) -> np.ndarray:
    """``abar_t = prod_{s <= t} (1 - beta_s)`` (float64)."""
    return np.cumprod(1.0 - np.asarray(betas, np.float64))


def ddpm_sample(
    eps_fn: Callable[[jax.Array, jax.Array], jax.Array],
    key: jax.Array,
    shape: tuple[int, ...],
    betas: np.ndarray,
    clip: float | None = 1.0,
    prediction: str = "epsilon",
    has_aux: bool = False,
):
    """Ancestral DDPM sampling (diffusers' DDPMScheduler, fixed_small variance).

    Noise: ``keys = jax.random.split(key, T + 1)``; ``x_T = normal(keys[0], shape)``; the step at
    t (T-1 down to 0) adds ``sigma_t * normal(keys[T - t], shape)`` when t > 0.

    Args:
        eps_fn: ``(x (shape), t (B,) int32) -> predicted noise (shape)`` (or the predicted x0
            when ``prediction == "sample"``).
        key: PRNG key.
        shape: sample shape, leading axis B.
        betas: (T,) beta schedule.
        clip: clip the predicted x0 to [-clip, clip] (None: no clipping).
        prediction: ``"epsilon"`` (the paper) or ``"sample"``.
        has_aux: ``eps_fn`` returns ``(output, aux)`` (aux a pytree); the sampler then also
            returns the aux of every step stacked in sampling order (T, ...).

    Returns:
        x_0 of ``shape`` (float32), or ``(x_0, aux)`` with ``has_aux``.
    """
    t_count = len(betas)
    abar = alphas_cumprod(betas)
    abar_prev = np.concatenate([[1.0], abar[:-1]])
    beta_t = 1.0 - abar / abar_prev
    c_x0 = np.sqrt(abar_prev) * beta_t / (1.0 - abar)
    c_xt = np.sqrt(1.0 - beta_t) * (1.0 - abar_prev) / (1.0 - abar)
    sigma = np.sqrt(np.maximum((1.0 - abar_prev) / (1.0 - abar) * beta_t, 1e-20))
    sigma[0] = 0.0
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    consts = (f32(np.sqrt(abar)), f32(np.sqrt(1.0 - abar)), f32(c_x0), f32(c_xt), f32(sigma))
    keys = jax.random.split(key, t_count + 1)
    x = jax.random.normal(keys[0], shape, jnp.float32)
    ts = jnp.arange(t_count - 1, -1, -1, dtype=jnp.int32)

    def step(x, inp):
        t, k = inp
        sa, s1a, cx0, cxt, sig = (c[t] for c in consts)
        out = eps_fn(x, jnp.full((shape[0],), t, jnp.int32))
        out, aux = out if has_aux else (out, None)
        out = out.astype(jnp.float32)
        x0 = out if prediction == "sample" else (x - s1a * out) / sa
        if clip is not None:
            x0 = jnp.clip(x0, -clip, clip)
        x = cx0 * x0 + cxt * x + sig * jax.random.normal(k, shape, jnp.float32)
        return x, aux

    x, aux = jax.lax.scan(step, x, (ts, keys[1:]))
    return (x, aux) if has_aux else x


def ddim_timesteps(num_train: int, num_inference: int) -> np.ndarray:
    """diffusers' "leading" DDIM timesteps, descending: ``arange(n) * (T // n)`` reversed."""
    if not 1 <= num_inference <= num_train:
        raise ValueError(f"num_inference_steps must be in [1, {num_train}], got {num_inference}")
    return (np.arange(num_inference) * (num_train // num_inference))[::-1].astype(np.int64)


def ddim_sample(
    eps_fn,
    key,
    shape,
    betas: np.ndarray,
    num_inference: int,
    clip: float | None = 1.0,
    prediction: str = "epsilon",
    has_aux: bool = False,
):
    """Deterministic DDIM sampling (eta = 0, ``set_alpha_to_one``): from ``x_T ~ normal(key)``,
    ``x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps`` at each of the DDIM timesteps.
    ``has_aux`` as :func:`ddpm_sample` (aux stacked over the ``num_inference`` steps)."""
    t_count = len(betas)
    abar = alphas_cumprod(betas)
    ts = ddim_timesteps(t_count, num_inference)
    prev = ts - t_count // num_inference
    abar_prev = np.where(prev >= 0, abar[np.maximum(prev, 0)], 1.0)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    sa, s1a = f32(np.sqrt(abar[ts])), f32(np.sqrt(1 - abar[ts]))
    sap, s1ap = f32(np.sqrt(abar_prev)), f32(np.sqrt(1 - abar_prev))
    x = jax.random.normal(key, shape, jnp.float32)

    def step(x, i):
        t = jnp.asarray(ts, jnp.int32)[i]
        out = eps_fn(x, jnp.full((shape[0],), t, jnp.int32))
        out, aux = out if has_aux else (out, None)
        out = out.astype(jnp.float32)
        if prediction == "sample":
            x0, eps = out, (x - sa[i] * out) / s1a[i]
        else:
            x0, eps = (x - s1a[i] * out) / sa[i], out
        if clip is not None:
            x0 = jnp.clip(x0, -clip, clip)
        return sap[i] * x0 + s1ap[i] * eps, aux

    x, aux = jax.lax.scan(step, x, jnp.arange(len(ts)))
    return (x, aux) if has_aux else x


# --------------------------------------------------------------------------------------------
# 1-D U-Net
# --------------------------------------------------------------------------------------------


def mish(x):
    return x * jnp.tanh(jax.nn.softplus(x))


class Conv1d(nnx.Module):
    """(B, T, C) 1-D convolution, 'same' padding for odd kernels, torch-style init."""

    def __init__(self, c_in, c_out, k, stride=1, padding=None, *, rngs, dtype, transpose=False):
        bound = 1.0 / math.sqrt(c_in * k)
        self.kernel = nnx.Param(init_uniform(rngs.params(), (k, c_in, c_out), -bound, bound))
        self.bias = nnx.Param(init_uniform(rngs.params(), (c_out,), -bound, bound))
        self.stride = stride
        self.padding = k // 2 if padding is None else padding
        self.transpose = transpose
        self.dtype = dtype

    def __call__(self, x):
        k = self.kernel.shape[0]
        x, kernel = x.astype(self.dtype), self.kernel[...].astype(self.dtype)
        if self.transpose:  # torch ConvTranspose1d(stride, padding): lhs-dilated convolution
            y = conv1d(x, kernel, 1, k - 1 - self.padding, lhs_dilation=self.stride)
        else:
            y = conv1d(x, kernel, self.stride, self.padding)
        return y + self.bias[...].astype(self.dtype)


class Conv1dBlock(nnx.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in, c_out, k, n_groups, *, rngs, dtype):
        self.conv = Conv1d(c_in, c_out, k, rngs=rngs, dtype=dtype)
        self.norm = GroupNorm(c_out, n_groups)

    def __call__(self, x):
        return mish(self.norm(self.conv(x)))


class FiLMResBlock(nnx.Module):
    """Two conv blocks with FiLM (scale, bias) from the conditioning after the first."""

    def __init__(self, c_in, c_out, cond_dim, k, n_groups, use_scale, *, rngs, dtype):
        self.b1 = Conv1dBlock(c_in, c_out, k, n_groups, rngs=rngs, dtype=dtype)
        self.b2 = Conv1dBlock(c_out, c_out, k, n_groups, rngs=rngs, dtype=dtype)
        self.cond = Linear(cond_dim, 2 * c_out if use_scale else c_out, rngs=rngs, dtype=dtype)
        self.res = Conv1d(c_in, c_out, 1, rngs=rngs, dtype=dtype) if c_in != c_out else None
        self.use_scale = use_scale
        self.c_out = c_out

    def __call__(self, x, cond):
        out = self.b1(x)
        film = self.cond(mish(cond))[:, None, :]
        if self.use_scale:
            out = film[..., : self.c_out] * out + film[..., self.c_out :]
        else:
            out = out + film
        out = self.b2(out)
        return out + (x if self.res is None else self.res(x))


def timestep_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Sinusoidal step embedding (B,) -> (B, dim): [sin, cos] with log-spaced frequencies."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10_000.0) / (half - 1) * jnp.arange(half))
    a = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.sin(a), jnp.cos(a)], axis=-1)


class UNet1d(nnx.Module):
    """FiLM-conditioned 1-D U-Net: ``(x (B, T, d_action), t (B,), cond (B, C)) -> (B, T, d)``."""

    def __init__(
        self, d_action, cond_dim, down_dims, k, n_groups, step_dim, use_scale, *, rngs, dtype
    ):
        self.step_dim = step_dim
        self.step_l1 = Linear(step_dim, 4 * step_dim, rngs=rngs, dtype=dtype)
        self.step_l2 = Linear(4 * step_dim, step_dim, rngs=rngs, dtype=dtype)
        cd = step_dim + cond_dim
        rb = lambda a, b: FiLMResBlock(a, b, cd, k, n_groups, use_scale, rngs=rngs, dtype=dtype)
        dims = (d_action, *down_dims)
        in_out = list(zip(dims[:-1], dims[1:], strict=True))
        downs = []
        for i, (a, b) in enumerate(in_out):
            last = i == len(in_out) - 1
            down = None if last else Conv1d(b, b, 3, 2, 1, rngs=rngs, dtype=dtype)
            downs.append(nnx.List([rb(a, b), rb(b, b)] + ([down] if down else [])))
        self.downs = nnx.List(downs)
        self.mids = nnx.List([rb(down_dims[-1], down_dims[-1]), rb(down_dims[-1], down_dims[-1])])
        ups = []
        for a, b in reversed(in_out[1:]):
            up = Conv1d(a, a, 4, 2, 1, rngs=rngs, dtype=dtype, transpose=True)
            ups.append(nnx.List([rb(2 * b, a), rb(a, a), up]))
        self.ups = nnx.List(ups)
        self.final_block = Conv1dBlock(
            down_dims[0], down_dims[0], k, n_groups, rngs=rngs, dtype=dtype
        )
        self.final = Conv1d(down_dims[0], d_action, 1, rngs=rngs, dtype=dtype)

    def __call__(self, x, t, cond):
        return self.features(x, t, cond)[0]

    def features(self, x, t, cond):
        """``(output (B, T, d_action) float32, mid (B, T / 2^(levels-1), down_dims[-1]),
        pre_final (B, T, down_dims[0]))``: the prediction, the bottleneck (output of the mid
        blocks) and the features entering the final 1x1 projection."""
        emb = self.step_l2(mish(self.step_l1(timestep_embedding(t, self.step_dim))))
        cond = jnp.concatenate([emb.astype(cond.dtype), cond], axis=-1)
        skips = []
        for mods in self.downs:
            x = mods[1](mods[0](x, cond), cond)
            skips.append(x)
            if len(mods) > 2:
                x = mods[2](x)
        for m in self.mids:
            x = m(x, cond)
        mid = x
        for mods in self.ups:
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = mods[2](mods[1](mods[0](x, cond), cond))
        pre_final = self.final_block(x)
        return self.final(pre_final).astype(jnp.float32), mid, pre_final


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class DiffusionConfig(PolicyConfig):
    """Diffusion Policy hyperparameters (defaults: the paper's table and LeRobot)."""

    name: ClassVar[str] = "diffusion"

    optimizer: OptimizerPreset = OPTIMIZER_PRESETS["diffusion"]
    """Adam, lr 1e-4, weight decay 1e-6, cosine with 500 warm-up steps, batch 32."""
    n_obs_steps: int = 2
    """Observation history."""
    horizon: int = 16
    """Predicted action sequence H_d (starting at the first observation step)."""
    n_action_steps: int = 8
    """Executed actions per inference."""
    exec_start: int = 1
    """Set to n_obs_steps - 1 (first executed action = the current step)."""
    state_norm: str = "min_max"
    """State normalization (min/max -> [-1, 1])."""
    action_norm: str = "min_max"
    """Action normalization (min/max -> [-1, 1], matching the [-1, 1] sample clip)."""
    resize_hw: tuple[int, int] | None = (84, 84)
    """Resize the camera images to this (H, W) before their encoder (None: no resize); the
    spatial map and the spectrogram keep their resolution."""
    resnet_width: int = 64
    """ResNet-18 stem width (64 = torchvision; stages are w, 2w, 4w, 8w)."""
    resnet_norm: str = "group"
    """ResNet-18 norm: group (LeRobot, from scratch), bn (trainable) or frozen_bn."""
    n_keypoints: int = 32
    """Spatial-softmax keypoints per modality."""
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    """U-Net channels per level."""
    kernel_size: int = 5
    """U-Net convolution kernel."""
    n_groups: int = 8
    """U-Net GroupNorm groups."""
    step_embed_dim: int = 128
    """Diffusion step embedding size."""
    use_film_scale: bool = True
    """FiLM with scale and bias (else bias only)."""
    num_train_timesteps: int = 100
    """DDPM steps."""
    beta_schedule: str = "squaredcos_cap_v2"
    """Noise schedule."""
    clip_sample: float | None = 1.0
    """Clip predicted x0 (and thus samples) to [-clip, clip]."""
    sampler: str = "ddpm"
    """ddpm (100 steps, the paper) or ddim."""
    num_inference_steps: int | None = None
    """Sampling steps (None: num_train_timesteps; DDIM only may use fewer)."""
    mask_loss: bool = False
    """Exclude padded action steps from the loss (paper/LeRobot: no)."""
    prediction_type: str = "epsilon"
    """What the U-Net predicts: epsilon (the paper) or sample (x0; learns faster, for tests)."""

    def __post_init__(self):
        object.__setattr__(self, "exec_start", self.n_obs_steps - 1)
        super().__post_init__()
        check_choice("beta schedule", self.beta_schedule, BETA_SCHEDULES)
        check_choice("prediction_type", self.prediction_type, PREDICTIONS)
        check_choice("sampler", self.sampler, SAMPLERS)
        check_choice("resnet_norm", self.resnet_norm, NORMS)
        n_inf = self.num_inference_steps
        if n_inf is not None and self.sampler == "ddpm" and n_inf != self.num_train_timesteps:
            raise ValueError(
                f"DDPM samples with all {self.num_train_timesteps} steps; got "
                f"num_inference_steps={n_inf} (use sampler='ddim' for fewer)"
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(f"horizon {self.horizon} must be divisible by {factor} (U-Net levels)")

    @classmethod
    def presets(cls) -> dict[str, dict[str, Any]]:
        opt = OPTIMIZER_PRESETS["diffusion"]
        return {
            "paper": {},
            # The spatial softmax needs a feature map of at least 2 x 2: inputs >= 64 pixels.
            "tiny": dict(
                image_hw=(64, 64),
                map_hw=(64, 64),
                spec_hw=(64, 64),
                resize_hw=None,
                resnet_width=8,
                n_keypoints=8,
                down_dims=(32, 64),
                step_embed_dim=16,
                n_groups=4,
                horizon=8,
                n_action_steps=4,
                num_train_timesteps=20,
                optimizer=dataclasses.replace(opt, lr=1e-3, warmup_steps=20, batch_size=16),
            ),
            "quick": dict(
                image_hw=(96, 96),
                map_hw=(96, 96),
                spec_hw=(96, 96),
                resize_hw=(84, 84),
                resnet_width=16,
                n_keypoints=16,
                down_dims=(64, 128, 256),
                step_embed_dim=64,
                optimizer=dataclasses.replace(opt, lr=3e-4, warmup_steps=100, batch_size=16),
            ),
            "ci": dict(  # RGB keypoints are degenerate at 16 px (1 x 1 map): smoke tests only
                image_hw=(16, 16),
                map_hw=(64, 64),
                spec_hw=(64, 64),
                resize_hw=None,
                resnet_width=4,
                n_keypoints=4,
                down_dims=(16, 32),
                step_embed_dim=8,
                n_groups=2,
                horizon=4,
                n_action_steps=2,
                num_train_timesteps=10,
                optimizer=dataclasses.replace(
                    opt, lr=1e-3, warmup_steps=2, batch_size=4, train_steps=20
                ),
            ),
        }

    @property
    def betas(self) -> np.ndarray:
        return make_betas(self.num_train_timesteps, self.beta_schedule)

    def create(self, key: jax.Array) -> DiffusionPolicy:
        return DiffusionPolicy(self, rngs=nnx.Rngs(key))


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


class DiffusionPolicy(nnx.Module):
    """Diffusion Policy model; inputs are normalized (policies.base)."""

    def __init__(self, cfg: DiffusionConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        enc = {}
        feat = cfg.state_dim
        for k in cfg.obs_keys:
            if k in cfg.vector_keys:
                continue
            enc[k] = KeypointEncoder(
                modality_channels(k, cfg.n_map_channels),
                norm=cfg.resnet_norm,
                width=cfg.resnet_width,
                n_keypoints=cfg.n_keypoints,
                resize_hw=cfg.resize_hw if k == "rgb" else None,
                dtype=cfg.compute_dtype,
                rngs=rngs,
            )
            feat += 2 * cfg.n_keypoints * (cfg.n_cams if k == "rgb" else 1)
        self.encoders = nnx.Dict(enc)
        self.global_cond_dim = feat * cfg.n_obs_steps
        self.unet = UNet1d(
            cfg.d_action,
            self.global_cond_dim,
            cfg.down_dims,
            cfg.kernel_size,
            cfg.n_groups,
            cfg.step_embed_dim,
            cfg.use_film_scale,
            rngs=rngs,
            dtype=cfg.compute_dtype,
        )

    def global_cond(self, obs, train=False):
        """(B, n_obs_steps * (d_state + features)) conditioning vector."""
        cfg = self.cfg
        state = state_vector(cfg, obs).astype(jnp.float32)
        b, t = state.shape[:2]
        feats = [state]
        for k in cfg.obs_keys:
            if k in cfg.vector_keys:  # already in ``state`` (the condition's other vectors)
                continue
            x = as_images(k, obs[k])  # (B, T, V, H, W, C)
            v = x.shape[2]
            f = self.encoders[k](x.reshape(b * t * v, *x.shape[3:]), train)
            feats.append(f.astype(jnp.float32).reshape(b, t, v * f.shape[-1]))
        return jnp.concatenate(feats, axis=-1).reshape(b, -1)

    def loss(self, batch, key):
        """Epsilon- (or x0-) prediction MSE; ``(loss, {"mse"})``."""
        cfg = self.cfg
        cfg.validate_batch(batch)
        x0 = batch["actions"].astype(jnp.float32)
        b = x0.shape[0]
        cond = self.global_cond(batch["obs"], train=True).astype(cfg.compute_dtype)
        k_eps, k_t = jax.random.split(key)
        eps = jax.random.normal(k_eps, x0.shape, jnp.float32)
        t = jax.random.randint(k_t, (b,), 0, cfg.num_train_timesteps)
        abar = jnp.asarray(alphas_cumprod(cfg.betas), jnp.float32)[t][:, None, None]
        xt = jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * eps
        pred = self.unet(xt, t, cond)
        err = jnp.square(pred - (x0 if cfg.prediction_type == "sample" else eps))
        if cfg.mask_loss:
            err = err * (~batch["action_is_pad"].astype(bool))[..., None]
        loss = err.mean()
        return loss, {"mse": loss}

    def sample_actions(self, obs, key):
        """Denoised action sequence (B, horizon, d_action) in [-clip, clip]."""
        cfg = self.cfg
        cfg.validate_obs(obs)
        cond = self.global_cond(obs, train=False).astype(cfg.compute_dtype)
        b = cond.shape[0]
        eps_fn = lambda x, t: self.unet(x, t, cond)
        shape = (b, cfg.horizon, cfg.d_action)
        if cfg.sampler == "ddim":
            n = cfg.num_inference_steps or cfg.num_train_timesteps
            return ddim_sample(
                eps_fn, key, shape, cfg.betas, n, cfg.clip_sample, cfg.prediction_type
            )
        return ddpm_sample(eps_fn, key, shape, cfg.betas, cfg.clip_sample, cfg.prediction_type)

    def latents(self, obs_history, key):
        """Latent features of one inference for the paper's t-SNE analysis (Appendix B).

        Runs the same sampler as :meth:`sample_actions` (with the same ``key`` the same noise,
        so the features belong to the chunk that call returns) and records the U-Net at two
        denoising steps:

        * ``intermediate`` (B, down_dims[-1]): the bottleneck, the output of the U-Net's mid
          blocks between encoder and decoder, at the middle sampling step (index
          ``n_steps // 2`` in sampling order, e.g. step 50 of 100 DDPM steps), averaged over
          its (downsampled) time axis;
        * ``final`` (B, down_dims[0]): the features entering the final 1x1 convolution that
          gives the noise (or x0) prediction, at the last sampling step (t = 0), averaged over
          the ``horizon`` time axis. That convolution is affine, so ``unet.final`` applied to
          ``final`` is the time-mean of the last step's prediction.

        Args:
            obs_history: normalized observations ``{key: (B, n_obs_steps, ...)}``.
            key: PRNG key of the sampler.

        Returns:
            ``{"intermediate": (B, D1), "final": (B, D2)}`` float32.
        """
        cfg = self.cfg
        cfg.validate_obs(obs_history)
        cond = self.global_cond(obs_history, train=False).astype(cfg.compute_dtype)
        b = cond.shape[0]

        def eps_fn(x, t):
            out, mid, pre = self.unet.features(x, t, cond)
            aux = {
                "intermediate": jnp.mean(mid.astype(jnp.float32), axis=1),
                "final": jnp.mean(pre.astype(jnp.float32), axis=1),
            }
            return out, aux

        shape = (b, cfg.horizon, cfg.d_action)
        if cfg.sampler == "ddim":
            n = cfg.num_inference_steps or cfg.num_train_timesteps
            _, aux = ddim_sample(
                eps_fn, key, shape, cfg.betas, n, cfg.clip_sample, cfg.prediction_type, True
            )
        else:
            n = cfg.num_train_timesteps
            _, aux = ddpm_sample(
                eps_fn, key, shape, cfg.betas, cfg.clip_sample, cfg.prediction_type, True
            )
        return {"intermediate": aux["intermediate"][n // 2], "final": aux["final"][n - 1]}
