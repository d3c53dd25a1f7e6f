"""Torch twin of ACT's inference path (``policies.act``): latent 0, no CVAE encoder."""

from __future__ import annotations

import math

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


class Attention(nn.Module):
    """Multi-head attention with separate q/k/v/o projections (ACT's Flax ``Attention``)."""

    def __init__(self, dim, n_heads):
        super().__init__()
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)
        self.n_heads = n_heads

    def forward(self, q, k, v):
        b, tq, d = q.shape
        tk = k.shape[1]
        h = self.n_heads
        qh = self.q(q).reshape(b, tq, h, d // h).transpose(1, 2)
        kh = self.k(k).reshape(b, tk, h, d // h).transpose(1, 2)
        vh = self.v(v).reshape(b, tk, h, d // h).transpose(1, 2)
        att = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        out = (att @ vh).transpose(1, 2).reshape(b, tq, d)
        return self.o(out)


class FeedForward(nn.Module):
    def __init__(self, dim, d_ff):
        super().__init__()
        self.l1 = nn.Linear(dim, d_ff)
        self.l2 = nn.Linear(d_ff, dim)

    def forward(self, x):
        return self.l2(F.relu(self.l1(x)))


class EncoderLayer(nn.Module):
    def __init__(self, dim, n_heads, d_ff):
        super().__init__()
        self.attn = Attention(dim, n_heads)
        self.ff = FeedForward(dim, d_ff)
        self.n1 = nn.LayerNorm(dim, eps=1e-5)
        self.n2 = nn.LayerNorm(dim, eps=1e-5)

    def forward(self, x, pos):
        qk = x + pos
        x = self.n1(x + self.attn(qk, qk, x))
        return self.n2(x + self.ff(x))


class DecoderLayer(nn.Module):
    def __init__(self, dim, n_heads, d_ff):
        super().__init__()
        self.self_attn = Attention(dim, n_heads)
        self.cross_attn = Attention(dim, n_heads)
        self.ff = FeedForward(dim, d_ff)
        self.n1 = nn.LayerNorm(dim, eps=1e-5)
        self.n2 = nn.LayerNorm(dim, eps=1e-5)
        self.n3 = nn.LayerNorm(dim, eps=1e-5)

    def forward(self, x, mem, qpos, mpos):
        qk = x + qpos
        x = self.n1(x + self.self_attn(qk, qk, x))
        x = self.n2(x + self.cross_attn(x + qpos, mem + mpos, mem))
        return self.n3(x + self.ff(x))


class ACT(nn.Module):
    """ACT inference: normalized obs -> normalized chunk (B, horizon, d_action), latent 0."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.keys = obs_keys(cfg)
        d = cfg["dim_model"]
        self.dim = d
        self.latent_dim = cfg["latent_dim"]
        enc, proj = {}, {}
        for k in self.keys:
            if k == "state":
                continue
            norm = cfg["resnet_norm"] if k == "rgb" else cfg["acoustic_norm"]
            c_in = modality_channels(k, cfg["n_map_channels"])
            enc[k] = ResNet18(c_in, norm, cfg["resnet_width"])
            proj[k] = ConvTokens(enc[k].out_channels, d)
        self.encoders = nn.ModuleDict(enc)
        self.token_proj = nn.ModuleDict(proj)
        self.state_proj = nn.Linear(cfg["d_state"], d)
        self.latent_proj = nn.Linear(cfg["latent_dim"], d)
        self.pos_1d = nn.Parameter(torch.zeros(2, d))
        ff = cfg["dim_feedforward"]
        heads = cfg["n_heads"]
        self.enc_layers = nn.ModuleList(
            [EncoderLayer(d, heads, ff) for _ in range(cfg["n_encoder_layers"])]
        )
        self.dec_layers = nn.ModuleList(
            [DecoderLayer(d, heads, ff) for _ in range(cfg["n_decoder_layers"])]
        )
        self.dec_norm = nn.LayerNorm(d, eps=1e-5)
        self.query_pos = nn.Parameter(torch.zeros(cfg["horizon"], d))
        self.action_head = nn.Linear(d, cfg["d_action"])

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        state = obs["state"][:, -1]
        b = state.shape[0]
        toks, poss = [], []
        for k in self.keys:
            if k == "state":
                continue
            x = as_images(k, obs[k])[:, -1]  # (B, V, H, W, C)
            v = x.shape[1]
            x = x.reshape(b * v, *x.shape[2:]).permute(0, 3, 1, 2)
            f = self.encoders[k](x)
            h, w = int(f.shape[2]), int(f.shape[3])
            t = self.token_proj[k](f)  # (B V, n, D)
            toks.append(t.reshape(b, v * t.shape[1], self.dim))
            poss.append(sinusoidal_2d(h, w, self.dim, device=t.device).to(t.dtype).repeat(v, 1))
        z = torch.zeros(b, self.latent_dim, dtype=state.dtype, device=state.device)
        x = torch.cat([self.latent_proj(z)[:, None], self.state_proj(state)[:, None], *toks], 1)
        pos = torch.cat([self.pos_1d, *poss], dim=0)[None]
        for lyr in self.enc_layers:
            x = lyr(x, pos)
        qpos = self.query_pos[None]
        y = torch.zeros(b, self.query_pos.shape[0], self.dim, dtype=x.dtype, device=x.device)
        for lyr in self.dec_layers:
            y = lyr(y, x, qpos, pos)
        return self.action_head(self.dec_norm(y))
