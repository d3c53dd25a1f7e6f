"""What the torch twins share: observation keys and layouts, normalization, and the image
encoders (ResNet-18 with frozen / evaluation BatchNorm folded or GroupNorm, spatial-softmax
keypoints, the keypoint encoder, 1x1-convolution tokens with 2-D sinusoidal positions).

Imports only torch and numpy. Every module mirrors a Flax module of ``policies/`` with the
same attribute names, so a checkpoint maps onto it by name; observations arrive in the JAX
layout (channels last) and are permuted to NCHW inside.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

EPS_NORM = 1e-8
BN_EPS = 1e-5
VISUAL_KEYS = ("rgb", "spatial_map", "spectrogram")
OBS_KEY_ORDER = ("rgb", "spatial_map", "spectrogram", "state")
CONDITIONS = {
    "baseline": ("rgb", "state"),
    "s2a2": ("rgb", "spatial_map", "spectrogram", "state"),
    "wo_spec": ("rgb", "spatial_map", "state"),
    "wo_spat": ("rgb", "spectrogram", "state"),
}


def obs_keys(cfg: dict) -> tuple[str, ...]:
    """Observation keys of a config dict's condition."""
    cond = cfg["condition"]
    if cond not in CONDITIONS:
        raise ValueError(f"unknown condition {cond!r}; valid: {list(CONDITIONS)}")
    return CONDITIONS[cond]


def modality_channels(key: str, n_map_channels: int) -> int:
    return {"rgb": 3, "spatial_map": n_map_channels, "spectrogram": 1}[key]


def as_images(key: str, x: torch.Tensor) -> torch.Tensor:
    """(B, T, ...) observation -> (B, T, V, H, W, C) as ``policies.encoders.as_images``."""
    if key == "rgb":
        return x
    if key == "spatial_map":
        return x.unsqueeze(2)
    return x.unsqueeze(2).unsqueeze(-1)


# --------------------------------------------------------------------------------------------
# Normalization
# --------------------------------------------------------------------------------------------


class Normalizer(nn.Module):
    """Per-key normalization with the statistics as buffers ``<key>_{mean,std,min,max}``.

    Args:
        modes: ``{key: "mean_std" | "min_max" | "identity"}`` for the obs keys and "actions".
        stats: ``{key: {"mean", "std", "min", "max": array}}`` (needed for non-identity keys).
    """

    def __init__(self, modes: dict[str, str], stats: dict | None):
        super().__init__()
        self.modes = dict(modes)
        for key, mode in self.modes.items():
            if mode == "identity":
                continue
            if stats is None or key not in stats:
                raise ValueError(f"normalization of {key!r} is {mode!r} but no stats were given")
            for f in ("mean", "std", "min", "max"):
                v = torch.as_tensor(np.asarray(stats[key][f], np.float32).reshape(-1))
                self.register_buffer(f"{key}_{f}", v.reshape(()) if v.numel() == 1 else v)

    def _get(self, key: str, f: str) -> torch.Tensor:
        return getattr(self, f"{key}_{f}")

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes[key]
        if mode == "identity":
            return x
        if mode == "mean_std":
            return (x - self._get(key, "mean")) / (self._get(key, "std") + EPS_NORM)
        lo, hi = self._get(key, "min"), self._get(key, "max")
        return 2.0 * (x - lo) / (hi - lo + EPS_NORM) - 1.0

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes[key]
        if mode == "identity":
            return x
        if mode == "mean_std":
            return x * (self._get(key, "std") + EPS_NORM) + self._get(key, "mean")
        lo, hi = self._get(key, "min"), self._get(key, "max")
        return (x + 1.0) / 2.0 * (hi - lo + EPS_NORM) + lo


def make_normalizer(cfg: dict, stats: dict | None) -> Normalizer:
    modes = {}
    for k in obs_keys(cfg):
        modes[k] = cfg["state_norm"] if k == "state" else cfg["image_norm"]
        if k == "spatial_map" and cfg.get("map_norm"):
            modes[k] = cfg["map_norm"]
    modes["actions"] = cfg["action_norm"]
    return Normalizer(modes, stats)


# --------------------------------------------------------------------------------------------
# Encoders
# --------------------------------------------------------------------------------------------


class ConvNorm(nn.Module):
    """Conv + norm. ``frozen_bn`` / ``bn`` are folded into ``conv`` (weight and bias) at export;
    ``group`` keeps a GroupNorm with ``channels // 16`` groups."""

    def __init__(self, c_in, c_out, k, stride, padding, norm):
        super().__init__()
        folded = norm in ("frozen_bn", "bn")
        self.conv = nn.Conv2d(c_in, c_out, k, stride, padding, bias=folded)
        self.bn = None if folded else nn.GroupNorm(max(1, c_out // 16), c_out, eps=1e-5)

    def forward(self, x):
        y = self.conv(x)
        return y if self.bn is None else self.bn(y)


class BasicBlock(nn.Module):
    def __init__(self, c_in, c_out, stride, norm):
        super().__init__()
        self.c1 = ConvNorm(c_in, c_out, 3, stride, 1, norm)
        self.c2 = ConvNorm(c_out, c_out, 3, 1, 1, norm)
        self.down = (
            ConvNorm(c_in, c_out, 1, stride, 0, norm) if (stride != 1 or c_in != c_out) else None
        )

    def forward(self, x):
        y = self.c2(F.relu(self.c1(x)))
        idn = x if self.down is None else self.down(x)
        return F.relu(y + idn)


class ResNet18(nn.Module):
    """ResNet-18 trunk: (N, C, H, W) -> (N, 8 width, ceil(H/32), ceil(W/32))."""

    def __init__(self, in_channels, norm, width=64):
        super().__init__()
        self.stem = ConvNorm(in_channels, width, 7, 2, 3, norm)
        self.pool = nn.MaxPool2d(3, 2, 1)
        blocks = []
        c_in = width
        for i, c in enumerate((width, 2 * width, 4 * width, 8 * width)):
            blocks.append(BasicBlock(c_in, c, 1 if i == 0 else 2, norm))
            blocks.append(BasicBlock(c, c, 1, norm))
            c_in = c
        self.blocks = nn.ModuleList(blocks)
        self.out_channels = 8 * width

    def forward(self, x):
        x = self.pool(F.relu(self.stem(x)))
        for blk in self.blocks:
            x = blk(x)
        return x


def sinusoidal_2d(
    h: int, w: int, dim: int, temperature: float = 10_000.0, device=None
) -> torch.Tensor:
    """DETR/ACT 2-D positions (h * w, dim), as ``policies.encoders.sinusoidal_2d``."""
    half = dim // 2
    y = torch.arange(1, h + 1, dtype=torch.float32, device=device) / (h + 1e-6) * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32, device=device) / (w + 1e-6) * 2 * math.pi
    idx = torch.arange(half, device=device)
    inv = temperature ** (2 * torch.div(idx, 2, rounding_mode="floor").float() / half)
    even = (idx % 2 == 0).unsqueeze(0)

    def enc(p):
        a = p[:, None] / inv
        return torch.where(even, torch.sin(a), torch.cos(a))

    ey = enc(y)[:, None, :].expand(h, w, half)
    ex = enc(x)[None, :, :].expand(h, w, half)
    return torch.cat([ey, ex], dim=-1).reshape(h * w, dim)


class ConvTokens(nn.Module):
    """1x1 conv from a feature map (N, C, h, w) to tokens (N, h w, dim)."""

    def __init__(self, c_in, dim):
        super().__init__()
        self.proj = nn.Conv2d(c_in, dim, 1, bias=True)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class SpatialSoftmax(nn.Module):
    """Keypoints (N, K, 2) in (x, y) order on a [-1, 1] grid from (N, C, H, W)."""

    def __init__(self, c_in, num_kp):
        super().__init__()
        self.proj = nn.Conv2d(c_in, num_kp, 1, bias=True)

    def forward(self, x):
        n, _, h, w = x.shape
        logits = self.proj(x).flatten(2)  # (N, K, H W)
        p = torch.softmax(logits, dim=-1)
        # numpy grid: a constant in traced programs (ONNX's Range-based linspace gives NaN for
        # a 1-pixel axis, where np/jnp.linspace(-1, 1, 1) = [-1]).
        gx, gy = np.meshgrid(np.linspace(-1, 1, int(w)), np.linspace(-1, 1, int(h)))
        grid = np.stack([gx.ravel(), gy.ravel()], axis=-1).astype(np.float32)  # (H W, 2)
        grid = torch.as_tensor(grid, device=x.device).to(x.dtype)
        return p @ grid


class KeypointEncoder(nn.Module):
    """``policies.encoders.KeypointEncoder``: (N, H, W, C) -> (N, 2K) by [resize] -> ResNet-18
    -> spatial softmax -> Linear -> ReLU.

    The resize (``jax.image.resize`` bilinear, antialiased when shrinking) is separable and
    linear, so it is two matrices ``resize_y (h_out, H)`` and ``resize_x (w_out, W)`` (buffers
    filled at export from the JAX function itself); there is none when ``resize_hw`` is None or
    equals ``in_hw``.
    """

    def __init__(self, c_in, norm, width, n_keypoints, in_hw, resize_hw=None):
        super().__init__()
        self.trunk = ResNet18(c_in, norm, width)
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, n_keypoints)
        self.out = nn.Linear(2 * n_keypoints, 2 * n_keypoints)
        self.resize = resize_hw is not None and tuple(resize_hw) != tuple(in_hw)
        if self.resize:
            self.register_buffer("resize_y", torch.zeros(int(resize_hw[0]), int(in_hw[0])))
            self.register_buffer("resize_x", torch.zeros(int(resize_hw[1]), int(in_hw[1])))

    def forward(self, x):
        if self.resize:
            x = torch.einsum("yh,nhwc,xw->nyxc", self.resize_y, x, self.resize_x)
        kp = self.keypoints(self.trunk(x.permute(0, 3, 1, 2)))
        return F.relu(self.out(kp.reshape(kp.shape[0], -1)))
