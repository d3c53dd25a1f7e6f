"""Torch twin of the pi0-style policy's inference path (``policies.pi0``): ViT and acoustic
ResNet tokens, the two-expert Gemma-style backbone with the prefix keys/values cached, and the
Euler sampler of the flow.

Noise contract: ``noise (B, horizon, max_action_dim)``, the state at flow time t = 1.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from s2a2_jax.export.twins.common import (
    ConvTokens,
    ResNet18,
    as_images,
    modality_channels,
    obs_keys,
    sinusoidal_2d,
)


def pi0_prefix_len(cfg: dict) -> int:
    """Prefix tokens of a pi0 config dict (as ``Pi0Config.prefix_len``)."""
    keys = obs_keys(cfg)
    n = 0
    if "rgb" in keys:
        p = cfg["vit_patch"]
        n += cfg["n_cams"] * (cfg["image_hw"][0] // p) * (cfg["image_hw"][1] // p)
    for k, hw in (("spatial_map", cfg["map_hw"]), ("spectrogram", cfg["spec_hw"])):
        if k in keys:
            n += -(-hw[0] // 32) * -(-hw[1] // 32)
    return n


def pi0_time_table(n_steps: int, dim: int) -> np.ndarray:
    """Sinusoidal flow-time embeddings (n_steps, dim) of the Euler times ``t_i = 1 - i / n``.

    As ``policies.pi0.time_embedding`` (periods 4e-3 .. 4, ``[sin, cos]``), computed in float64.
    The exporter overwrites this buffer with the JAX function's own float32 values, since the
    arguments reach ~1.6e3 rad and one float32 rounding there is ~1e-4.
    """
    fraction = np.linspace(0.0, 1.0, dim // 2)
    period = 4e-3 * (4.0 / 4e-3) ** fraction
    t = 1.0 - np.arange(n_steps) / n_steps
    arg = t[:, None] * (2.0 * np.pi / period)[None, :]
    return np.concatenate([np.sin(arg), np.cos(arg)], axis=-1).astype(np.float32)


def rope_tables(n_pos: int, head_dim: int, max_wavelength: float = 10_000.0):
    """``(cos, sin)`` each (n_pos, head_dim / 2) of ``policies.pi0_blocks.apply_rope`` (float32
    math)."""
    exps = 2.0 * torch.arange(head_dim // 2, dtype=torch.float32) / head_dim
    timescale = torch.tensor(max_wavelength, dtype=torch.float32) ** exps
    radians = torch.arange(n_pos, dtype=torch.float32)[:, None] / timescale[None]
    return torch.cos(radians), torch.sin(radians)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """(B, L, H, D) rotated with tables (L, D/2) (Gemma layout: halves of D rotated)."""
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * c - x2 * s, x2 * c + x1 * s], dim=-1)


def grouped_attention(q, k, v, mask=None):
    """``policies.pi0_blocks.attention``: q (B, Lq, H, D), k/v (B, Lk, K, D), mask (Lq, Lk) bool or
    None (all allowed) -> (B, Lq, H * D)."""
    b, lq, h, d = q.shape
    kh = k.shape[2]
    qg = q.reshape(b, lq, kh, h // kh, d).permute(0, 2, 3, 1, 4)  # (B, K, G, Lq, D)
    kt = k.permute(0, 2, 3, 1)[:, :, None]  # (B, K, 1, D, Lk)
    logits = (qg @ kt) * (d**-0.5)
    if mask is not None:
        logits = logits.masked_fill(~mask, torch.finfo(logits.dtype).min)
    probs = torch.softmax(logits, dim=-1)
    out = probs @ v.permute(0, 2, 1, 3)[:, :, None]  # (B, K, G, Lq, D)
    return out.permute(0, 3, 1, 2, 4).reshape(b, lq, h * d)


class RMSNorm(nn.Module):
    """Gemma RMSNorm ``x / sqrt(mean(x^2) + eps) * (1 + scale)``."""

    def __init__(self, dim, eps=1e-6):
        super().__init__()
        self.scale = nn.Parameter(torch.zeros(dim))
        self.eps = eps

    def forward(self, x):
        y = x * torch.rsqrt(torch.mean(x * x, dim=-1, keepdim=True) + self.eps)
        return y * (1.0 + self.scale)


class GatedMLP(nn.Module):
    def __init__(self, width, hidden):
        super().__init__()
        self.gate = nn.Linear(width, hidden, bias=False)
        self.up = nn.Linear(width, hidden, bias=False)
        self.down = nn.Linear(hidden, width, bias=False)

    def forward(self, x):
        return self.down(F.gelu(self.gate(x), approximate="tanh") * self.up(x))


class ExpertLayer(nn.Module):
    """One expert's weights of one backbone layer (``policies.pi0_blocks.ExpertLayer``)."""

    def __init__(self, width, mlp_dim, n_heads, n_kv_heads, head_dim):
        super().__init__()
        self.n_heads, self.n_kv_heads, self.head_dim = n_heads, n_kv_heads, head_dim
        self.pre_attn_norm = RMSNorm(width)
        self.q_proj = nn.Linear(width, n_heads * head_dim, bias=False)
        self.kv_proj = nn.Linear(width, 2 * n_kv_heads * head_dim, bias=False)
        self.o_proj = nn.Linear(n_heads * head_dim, width, bias=False)
        self.pre_ffw_norm = RMSNorm(width)
        self.mlp = GatedMLP(width, mlp_dim)

    def qkv(self, x, cos, sin):
        b, n, _ = x.shape
        h = self.pre_attn_norm(x)
        q = self.q_proj(h).reshape(b, n, self.n_heads, self.head_dim)
        kv = self.kv_proj(h).reshape(b, n, 2, self.n_kv_heads, self.head_dim)
        return apply_rope(q, cos, sin), apply_rope(kv[:, :, 0], cos, sin), kv[:, :, 1]

    def finish(self, x, attn_out):
        x = x + self.o_proj(attn_out)
        return x + self.mlp(self.pre_ffw_norm(x))


class DualLayer(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        heads = (cfg["n_heads"], cfg["n_kv_heads"], cfg["head_dim"])
        self.prefix = ExpertLayer(cfg["width"], cfg["mlp_dim"], *heads)
        self.suffix = ExpertLayer(cfg["expert_width"], cfg["expert_mlp_dim"], *heads)


class DualBackbone(nn.Module):
    """The two-expert decoder; the prefix runs once (:meth:`prefix_kv`), the suffix per step."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.layers = nn.ModuleList([DualLayer(cfg) for _ in range(cfg["depth"])])
        self.prefix_norm = RMSNorm(cfg["width"])
        self.suffix_norm = RMSNorm(cfg["expert_width"])

    def prefix_kv(self, xp, cos, sin):
        """Per-layer keys/values [(k, v)] each (B, Lp, K, D) of the bidirectional prefix."""
        kv = []
        n = len(self.layers)
        for i, layer in enumerate(self.layers):
            q, k, v = layer.prefix.qkv(xp, cos, sin)
            kv.append((k, v))
            if i < n - 1:  # the last layer's prefix output is never read
                xp = layer.prefix.finish(xp, grouped_attention(q, k, v))
        return kv

    def suffix(self, xs, kv, cos, sin, mask):
        """Suffix stream (B, Ls, W) attending to the cached prefix and itself -> final-normed."""
        for layer, (kc, vc) in zip(self.layers, kv, strict=True):
            q, k, v = layer.suffix.qkv(xs, cos, sin)
            k = torch.cat([kc, k], dim=1)
            v = torch.cat([vc, v], dim=1)
            xs = layer.suffix.finish(xs, grouped_attention(q, k, v, mask))
        return self.suffix_norm(xs)


class ViTBlock(nn.Module):
    """Pre-LN block (``policies.pi0_blocks.ViTBlock``; Flax LayerNorm eps 1e-6, tanh GELU)."""

    def __init__(self, width, mlp_dim, n_heads):
        super().__init__()
        self.n_heads = n_heads
        self.ln1 = nn.LayerNorm(width, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width, eps=1e-6)
        self.fc1 = nn.Linear(width, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, width)

    def forward(self, x):
        b, n, w = x.shape
        qkv = self.qkv(self.ln1(x)).reshape(b, n, 3, self.n_heads, w // self.n_heads)
        x = x + self.out(grouped_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]))
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x)), approximate="tanh"))


class ViT(nn.Module):
    """SigLIP-style encoder: (N, H, W, 3) in [0, 1] -> (N, n_patches, width)."""

    def __init__(self, cfg: dict):
        super().__init__()
        p, w = cfg["vit_patch"], cfg["vit_width"]
        self.patch_embed = nn.Conv2d(3, w, p, stride=p)
        n_tok = (cfg["image_hw"][0] // p) * (cfg["image_hw"][1] // p)
        self.pos_embed = nn.Parameter(torch.zeros(n_tok, w))
        self.blocks = nn.ModuleList(
            [ViTBlock(w, cfg["vit_mlp_dim"], cfg["vit_heads"]) for _ in range(cfg["vit_depth"])]
        )
        self.norm = nn.LayerNorm(w, eps=1e-6)

    def forward(self, images):
        x = self.patch_embed(images.permute(0, 3, 1, 2) * 2.0 - 1.0)
        x = x.flatten(2).transpose(1, 2) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)


class AcousticTokens(nn.Module):
    """ResNet-18 + 1x1 conv tokens + 2-D sinusoidal positions (``policies.pi0``)."""

    def __init__(self, c_in, cfg: dict):
        super().__init__()
        self.trunk = ResNet18(c_in, cfg["resnet_norm"], cfg["resnet_width"])
        self.tokens = ConvTokens(self.trunk.out_channels, cfg["width"])
        self.dim = cfg["width"]

    def forward(self, x):
        f = self.trunk(x.permute(0, 3, 1, 2))
        h, w = int(f.shape[2]), int(f.shape[3])
        pos = sinusoidal_2d(h, w, self.dim, device=f.device).to(f.dtype)
        return self.tokens(f) + pos[None]


class Pi0(nn.Module):
    """pi0 inference: normalized obs + noise (B, horizon, max_action_dim) at t = 1 ->
    normalized chunk (B, horizon, d_action) by ``n_inference_steps`` Euler steps to t = 0.

    The prefix (ViT tokens of every camera, then the acoustic tokens) runs once and its per-layer
    keys/values are cached; each step runs the suffix (state token + action tokens) through the
    action expert, as ``Pi0.sample_actions`` with ``use_cache=True``.
    """

    def __init__(self, cfg: dict):
        super().__init__()
        self.keys = obs_keys(cfg)
        if "rgb" in self.keys:
            self.vit = ViT(cfg)
            self.img_proj = nn.Linear(cfg["vit_width"], cfg["width"])
        else:
            self.vit, self.img_proj = None, None
        self.acoustic = nn.ModuleDict(
            {
                k: AcousticTokens(modality_channels(k, cfg["n_map_channels"]), cfg)
                for k in ("spatial_map", "spectrogram")
                if k in self.keys
            }
        )
        self.backbone = DualBackbone(cfg)
        ew = cfg["expert_width"]
        self.max_state_dim, self.max_action_dim = cfg["max_state_dim"], cfg["max_action_dim"]
        self.state_proj = nn.Linear(self.max_state_dim, ew)
        self.action_in_proj = nn.Linear(self.max_action_dim, ew)
        self.action_time_mlp_in = nn.Linear(2 * ew, ew)
        self.action_time_mlp_out = nn.Linear(ew, ew)
        self.action_out_proj = nn.Linear(ew, self.max_action_dim)
        self.horizon, self.d_action = cfg["horizon"], cfg["d_action"]
        self.n_steps = int(cfg["n_inference_steps"])
        self.lp = pi0_prefix_len(cfg)
        ls = 1 + self.horizon
        self.register_buffer("time_emb", torch.from_numpy(pi0_time_table(self.n_steps, ew)))
        cos, sin = rope_tables(self.lp + ls, cfg["head_dim"])
        self.register_buffer("rope_cos", cos, persistent=False)
        self.register_buffer("rope_sin", sin, persistent=False)
        # Suffix queries: the state token sees the prefix and itself, actions see everything.
        mask = torch.ones(ls, self.lp + ls, dtype=torch.bool)
        mask[0, self.lp + 1 :] = False
        self.register_buffer("suffix_mask", mask, persistent=False)

    def embed_prefix(self, obs):
        toks = []
        if self.vit is not None:
            rgb = obs["rgb"][:, -1]  # (B, n_cams, H, W, 3)
            b, v = rgb.shape[:2]
            t = self.img_proj(self.vit(rgb.reshape(b * v, *rgb.shape[2:])))
            toks.append(t.reshape(b, v * t.shape[1], t.shape[-1]))
        for k, enc in self.acoustic.items():
            toks.append(enc(as_images(k, obs[k])[:, -1, 0]))
        return torch.cat(toks, dim=1)

    def forward(self, obs, noise):
        lp = self.lp
        xp = self.embed_prefix(obs)
        kv = self.backbone.prefix_kv(xp, self.rope_cos[:lp], self.rope_sin[:lp])
        state = obs["state"][:, -1]
        state = F.pad(state, (0, self.max_state_dim - state.shape[-1]))
        s_tok = self.state_proj(state)[:, None]
        cos, sin = self.rope_cos[lp:], self.rope_sin[lp:]
        dt = -1.0 / self.n_steps
        x = noise
        for i in range(self.n_steps):
            a = self.action_in_proj(x)
            temb = self.time_emb[i][None, None].expand(a.shape[0], a.shape[1], -1)
            h = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(torch.cat([a, temb], -1))))
            hs = self.backbone.suffix(torch.cat([s_tok, h], dim=1), kv, cos, sin, self.suffix_mask)
            x = x + dt * self.action_out_proj(hs[:, 1:])
        return x[..., : self.d_action]
