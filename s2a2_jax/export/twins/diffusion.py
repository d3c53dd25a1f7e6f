"""Torch twin of Diffusion Policy's inference path (``policies.diffusion``): the keypoint
encoders, the FiLM 1-D U-Net and the DDPM or DDIM sampler with its noise as explicit inputs.

Noise contract: DDPM takes ``x_T (B, horizon, d_action)`` and
``step_noise (T, B, horizon, d_action)``, ``step_noise[i]`` added at the i-th denoising step
(t = T - 1 - i); DDIM takes ``x_T`` only.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from s2a2_jax.export.twins.common import KeypointEncoder, as_images, modality_channels, obs_keys


def make_betas(num_steps: int, schedule: str) -> np.ndarray:
    """DDPM betas (float64), as ``policies.diffusion.make_betas``."""
    if schedule == "squaredcos_cap_v2":
        s = np.arange(num_steps + 1, dtype=np.float64) / num_steps
        abar = np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2
        return np.minimum(1.0 - abar[1:] / abar[:-1], 0.999)
    if schedule == "linear":
        return np.linspace(1e-4, 0.02, num_steps, dtype=np.float64)
    raise ValueError(f"unknown beta schedule {schedule!r}; valid: ['squaredcos_cap_v2', 'linear']")


class Conv1d(nn.Module):
    """(B, C, T) conv; ``transpose=True`` is torch's ConvTranspose1d (the Flax kernel flipped)."""

    def __init__(self, c_in, c_out, k, stride=1, padding=None, transpose=False):
        super().__init__()
        padding = k // 2 if padding is None else padding
        if transpose:
            self.conv = nn.ConvTranspose1d(c_in, c_out, k, stride, padding)
        else:
            self.conv = nn.Conv1d(c_in, c_out, k, stride, padding)

    def forward(self, x):
        return self.conv(x)


class Conv1dBlock(nn.Module):
    def __init__(self, c_in, c_out, k, n_groups):
        super().__init__()
        self.conv = Conv1d(c_in, c_out, k)
        self.norm = nn.GroupNorm(n_groups, c_out, eps=1e-5)

    def forward(self, x):
        return F.mish(self.norm(self.conv(x)))


class FiLMResBlock(nn.Module):
    def __init__(self, c_in, c_out, cond_dim, k, n_groups, use_scale):
        super().__init__()
        self.b1 = Conv1dBlock(c_in, c_out, k, n_groups)
        self.b2 = Conv1dBlock(c_out, c_out, k, n_groups)
        self.cond = nn.Linear(cond_dim, 2 * c_out if use_scale else c_out)
        self.res = Conv1d(c_in, c_out, 1) if c_in != c_out else None
        self.use_scale = use_scale
        self.c_out = c_out

    def forward(self, x, cond):
        out = self.b1(x)
        film = self.cond(F.mish(cond))[:, :, None]
        if self.use_scale:
            out = film[:, : self.c_out] * out + film[:, self.c_out :]
        else:
            out = out + film
        out = self.b2(out)
        return out + (x if self.res is None else self.res(x))


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(
        -math.log(10_000.0) / (half - 1) * torch.arange(half, dtype=torch.float32, device=t.device)
    )
    a = t.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


class UNet1d(nn.Module):
    """FiLM 1-D U-Net: ``(x (B, T, d), t (B,), cond (B, C)) -> (B, T, d)``."""

    def __init__(self, d_action, cond_dim, down_dims, k, n_groups, step_dim, use_scale):
        super().__init__()
        self.step_dim = step_dim
        self.step_l1 = nn.Linear(step_dim, 4 * step_dim)
        self.step_l2 = nn.Linear(4 * step_dim, step_dim)
        cd = step_dim + cond_dim

        def rb(a, b):
            return FiLMResBlock(a, b, cd, k, n_groups, use_scale)

        dims = (d_action, *down_dims)
        in_out = list(zip(dims[:-1], dims[1:], strict=True))
        downs = []
        for i, (a, b) in enumerate(in_out):
            mods = [rb(a, b), rb(b, b)]
            if i < len(in_out) - 1:
                mods.append(Conv1d(b, b, 3, 2, 1))
            downs.append(nn.ModuleList(mods))
        self.downs = nn.ModuleList(downs)
        self.mids = nn.ModuleList([rb(down_dims[-1], down_dims[-1]) for _ in range(2)])
        ups = []
        for a, b in reversed(in_out[1:]):
            ups.append(nn.ModuleList([rb(2 * b, a), rb(a, a), Conv1d(a, a, 4, 2, 1, True)]))
        self.ups = nn.ModuleList(ups)
        self.final_block = Conv1dBlock(down_dims[0], down_dims[0], k, n_groups)
        self.final = Conv1d(down_dims[0], d_action, 1)

    def forward(self, x, t, cond):
        emb = self.step_l2(F.mish(self.step_l1(timestep_embedding(t, self.step_dim))))
        cond = torch.cat([emb, cond], dim=-1)
        x = x.transpose(1, 2)
        skips = []
        for mods in self.downs:
            x = mods[1](mods[0](x, cond), cond)
            skips.append(x)
            if len(mods) > 2:
                x = mods[2](x)
        for m in self.mids:
            x = m(x, cond)
        for mods in self.ups:
            x = torch.cat([x, skips.pop()], dim=1)
            x = mods[2](mods[1](mods[0](x, cond), cond))
        return self.final(self.final_block(x)).transpose(1, 2)


class DiffusionPolicy(nn.Module):
    """Diffusion Policy inference: normalized obs + noise -> normalized chunk in [-clip, clip]."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.keys = obs_keys(cfg)
        hw = {"rgb": cfg["image_hw"], "spatial_map": cfg["map_hw"], "spectrogram": cfg["spec_hw"]}
        enc = {}
        feat = cfg["d_state"]
        for k in self.keys:
            if k == "state":
                continue
            c_in = modality_channels(k, cfg["n_map_channels"])
            enc[k] = KeypointEncoder(
                c_in,
                cfg["resnet_norm"],
                cfg["resnet_width"],
                cfg["n_keypoints"],
                hw[k],
                cfg.get("resize_hw") if k == "rgb" else None,
            )
            feat += 2 * cfg["n_keypoints"] * (cfg["n_cams"] if k == "rgb" else 1)
        self.encoders = nn.ModuleDict(enc)
        self.unet = UNet1d(
            cfg["d_action"],
            feat * cfg["n_obs_steps"],
            tuple(cfg["down_dims"]),
            cfg["kernel_size"],
            cfg["n_groups"],
            cfg["step_embed_dim"],
            cfg["use_film_scale"],
        )
        self.sampler = cfg["sampler"]
        self.clip = cfg.get("clip_sample")
        self.prediction = cfg.get("prediction_type", "epsilon")
        if self.prediction not in ("epsilon", "sample"):
            raise ValueError(f"unknown prediction_type {self.prediction!r}; valid: epsilon, sample")
        t_count = int(cfg["num_train_timesteps"])
        betas = make_betas(t_count, cfg["beta_schedule"])
        abar = np.cumprod(1.0 - betas)
        f32 = lambda a: torch.as_tensor(np.asarray(a, np.float64).astype(np.float32))
        if self.sampler == "ddpm":
            abar_prev = np.concatenate([[1.0], abar[:-1]])
            beta_t = 1.0 - abar / abar_prev
            sigma = np.sqrt(np.maximum((1.0 - abar_prev) / (1.0 - abar) * beta_t, 1e-20))
            sigma[0] = 0.0
            ts = np.arange(t_count - 1, -1, -1)
            consts = (
                np.sqrt(abar),
                np.sqrt(1.0 - abar),
                np.sqrt(abar_prev) * beta_t / (1.0 - abar),
                np.sqrt(1.0 - beta_t) * (1.0 - abar_prev) / (1.0 - abar),
                sigma,
            )
            table = np.stack([c[ts] for c in consts], axis=-1)  # (steps, 5) in step order
        else:
            n = int(cfg.get("num_inference_steps") or t_count)
            ts = (np.arange(n) * (t_count // n))[::-1]
            prev = ts - t_count // n
            abar_prev = np.where(prev >= 0, abar[np.maximum(prev, 0)], 1.0)
            table = np.stack(
                [
                    np.sqrt(abar[ts]),
                    np.sqrt(1 - abar[ts]),
                    np.sqrt(abar_prev),
                    np.sqrt(1 - abar_prev),
                ],
                axis=-1,
            )
        self.timesteps = [int(t) for t in ts]
        self.register_buffer("coeffs", f32(table))
        self.n_steps = len(self.timesteps)

    def global_cond(self, obs):
        state = obs["state"]
        b, t = state.shape[:2]
        feats = [state]
        for k in self.keys:
            if k == "state":
                continue
            x = as_images(k, obs[k])
            v = x.shape[2]
            f = self.encoders[k](x.reshape(b * t * v, *x.shape[3:]))
            feats.append(f.reshape(b, t, v * f.shape[-1]))
        return torch.cat(feats, dim=-1).reshape(b, -1)

    def forward(self, obs, x_t, step_noise=None):
        cond = self.global_cond(obs)
        b = cond.shape[0]
        x = x_t
        for i, t in enumerate(self.timesteps):
            tt = torch.full((b,), t, dtype=torch.int64, device=x.device)
            out = self.unet(x, tt, cond)
            c = self.coeffs[i]
            if self.prediction == "sample":
                x0, eps = out, (x - c[0] * out) / c[1]
            else:
                x0, eps = (x - c[1] * out) / c[0], out
            if self.clip is not None:
                x0 = torch.clamp(x0, -self.clip, self.clip)
            if self.sampler == "ddpm":
                x = c[2] * x0 + c[3] * x + c[4] * step_noise[i]
            else:
                x = c[2] * x0 + c[3] * eps
        return x
