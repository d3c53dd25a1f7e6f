"""Torch twin of VQ-BeT's inference path (``policies.vqbet``): keypoint encoders, GPT, code
and offset heads, the residual-VQ decoder.

Noise contract: ``gumbel (B, n_query_tokens, vq_levels, vq_codes)``; codes are
``argmax(logits / temperature + gumbel)`` per level, which is what ``jax.random.categorical``
computes.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from s2a2_jax.export.twins.common import KeypointEncoder, as_images, modality_channels, obs_keys


class MLP(nn.Module):
    """Linear layers with ReLU between them (``policies.layers.MLP``)."""

    def __init__(self, sizes):
        super().__init__()
        self.layers = nn.ModuleList(
            [nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
        )

    def forward(self, x):
        n = len(self.layers)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < n - 1:
                x = F.relu(x)
        return x


class GPTBlock(nn.Module):
    """Pre-LN causal self-attention + exact-GELU MLP (minGPT; Flax LayerNorm eps 1e-6)."""

    def __init__(self, width, n_heads):
        super().__init__()
        self.n_heads = n_heads
        self.ln1 = nn.LayerNorm(width, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width, eps=1e-6)
        self.fc = nn.Linear(width, 4 * width)
        self.fc_out = nn.Linear(4 * width, width)

    def forward(self, x):
        b, n, w = x.shape
        h = self.n_heads
        qkv = self.qkv(self.ln1(x)).reshape(b, n, 3, h, w // h)
        q, k, v = (qkv[:, :, i].transpose(1, 2) for i in range(3))  # (B, h, n, d)
        logits = q @ k.transpose(-1, -2) / math.sqrt(w // h)
        causal = torch.ones(n, n, dtype=torch.bool, device=x.device).tril()
        logits = logits.masked_fill(~causal, torch.finfo(logits.dtype).min)
        att = (torch.softmax(logits, dim=-1) @ v).transpose(1, 2).reshape(b, n, w)
        x = x + self.proj(att)
        return x + self.fc_out(F.gelu(self.fc(self.ln2(x))))


class GPT(nn.Module):
    def __init__(self, d_in, width, n_layers, n_heads, max_len):
        super().__init__()
        self.embed = nn.Linear(d_in, width)
        self.pos = nn.Parameter(torch.zeros(max_len, width))
        self.blocks = nn.ModuleList([GPTBlock(width, n_heads) for _ in range(n_layers)])
        self.ln_f = nn.LayerNorm(width, eps=1e-6)

    def forward(self, tokens):
        x = self.embed(tokens) + self.pos[: tokens.shape[1]]
        for blk in self.blocks:
            x = blk(x)
        return self.ln_f(x)


class ResidualVQVAE(nn.Module):
    """The decoder half of ``policies.rvq.ResidualVQVAE`` (codes -> chunk)."""

    def __init__(self, chunk, d_action, hidden, embed_dim, n_levels, n_codes):
        super().__init__()
        self.chunk, self.d_action = chunk, d_action
        self.decoder = MLP((embed_dim, hidden, hidden, chunk * d_action))
        self.codebooks = nn.Parameter(torch.zeros(n_levels, n_codes, embed_dim))

    def decode_codes(self, codes):
        """(..., n_levels) int64 -> (..., chunk, d_action)."""
        one_hot = F.one_hot(codes, self.codebooks.shape[1]).to(self.codebooks.dtype)
        latent = torch.einsum("...lk,lkd->...d", one_hot, self.codebooks)
        out = self.decoder(latent)
        return out.reshape(*latent.shape[:-1], self.chunk, self.d_action)


class VQBeT(nn.Module):
    """VQ-BeT inference: normalized obs + Gumbel noise -> normalized chunk.

    Codes are ``argmax(logits / temperature + gumbel)`` per level (what
    ``jax.random.categorical`` computes), so the noise input is ``gumbel (B, J, levels, codes)``.
    """

    def __init__(self, cfg: dict):
        super().__init__()
        self.keys = obs_keys(cfg)
        w = cfg["gpt_width"]
        hw = {"rgb": cfg["image_hw"], "spatial_map": cfg["map_hw"], "spectrogram": cfg["spec_hw"]}
        enc, proj = {}, {}
        n_tok = 1
        for k in self.keys:
            if k == "state":
                continue
            c_in = modality_channels(k, cfg["n_map_channels"])
            rhw = cfg.get("encoder_hw") if k == "rgb" else None
            enc[k] = KeypointEncoder(
                c_in, cfg["resnet_norm"], cfg["resnet_width"], cfg["n_keypoints"], hw[k], rhw
            )
            proj[k] = nn.Linear(2 * cfg["n_keypoints"], w)
            n_tok += cfg["n_cams"] if k == "rgb" else 1
        self.encoders = nn.ModuleDict(enc)
        self.feature_proj = nn.ModuleDict(proj)
        self.state_proj = nn.Linear(cfg["d_state"], w)
        self.j = cfg["n_query_tokens"]
        self.query_tokens = nn.Parameter(torch.zeros(self.j, w))
        n_tokens = cfg["n_obs_steps"] * n_tok + self.j
        self.gpt = GPT(w, w, cfg["gpt_layers"], cfg["gpt_heads"], n_tokens)
        self.levels, self.codes = cfg["vq_levels"], cfg["vq_codes"]
        n_lc = self.levels * self.codes
        hh = cfg["head_hidden"]
        self.chunk, self.d_action = cfg["action_chunk"], cfg["d_action"]
        self.code_head = MLP((w, hh, hh, n_lc))
        self.offset_head = MLP((w, hh, hh, n_lc * self.chunk * self.d_action))
        self.vqvae = ResidualVQVAE(
            self.chunk, self.d_action, cfg["vq_hidden"], cfg["vq_embed"], self.levels, self.codes
        )
        self.temperature = float(cfg["temperature"])

    def forward(self, obs, gumbel):
        per_step = []
        for k in self.keys:
            x = obs[k]
            if k == "state":
                per_step.append(self.state_proj(x)[:, :, None])
                continue
            imgs = as_images(k, x)
            b, t, v = imgs.shape[:3]
            f = self.encoders[k](imgs.reshape(b * t * v, *imgs.shape[3:]))
            per_step.append(self.feature_proj[k](f).reshape(b, t, v, -1))
        tok = torch.cat(per_step, dim=2)
        b = tok.shape[0]
        tok = tok.reshape(b, -1, tok.shape[-1])
        q = self.query_tokens[None].expand(b, -1, -1)
        h = self.gpt(torch.cat([tok, q], dim=1))[:, -self.j :]
        logits = self.code_head(h).reshape(b, self.j, self.levels, self.codes)
        offsets = self.offset_head(h).reshape(
            b, self.j, self.levels, self.codes, self.chunk, self.d_action
        )
        codes = torch.argmax(logits / self.temperature + gumbel, dim=-1)  # (B, J, levels)
        vq = self.vqvae.decode_codes(codes)
        one_hot = F.one_hot(codes, self.codes).to(offsets.dtype)  # (B, J, L, K)
        sel = torch.einsum("bjlk,bjlkcd->bjcd", one_hot, offsets)
        pred = vq + sel
        return pred.reshape(b, self.j * self.chunk, self.d_action)
