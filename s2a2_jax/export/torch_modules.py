"""PyTorch twins of the policies' inference paths (imports only torch and numpy).

Every module here mirrors a Flax module of ``policies/`` with the same attribute names, so a
checkpoint maps onto it by name (``s2a2_jax.export.convert`` does the layout changes: conv
kernels HWIO -> OIHW, dense kernels (in, out) -> (out, in), frozen / evaluation BatchNorm folded
into the preceding convolution, transposed 1-D convolutions flipped). Observations arrive in the
JAX layout (channels last) and are permuted to NCHW inside.

Built from the exported ``config.json`` alone (:func:`build_policy`), they need no project code.
What lives here:

* :class:`Normalizer` (mean/std, min/max, identity per key, the statistics as buffers);
* encoders: :class:`ResNet18` (frozen BN / BN folded, or GroupNorm), :class:`SpatialSoftmax`,
  :class:`ConvTokens` with 2-D sinusoidal positions;
* :class:`ACT` (inference: latent 0, no CVAE encoder), :class:`DiffusionPolicy` (FiLM 1-D U-Net
  with the DDPM or DDIM sampler taking its noise as explicit inputs) and :class:`VQBeT` (GPT,
  code and offset heads, residual-VQ decoder; code sampling from explicit Gumbel noise) and
  :class:`Pi0` (ViT + acoustic ResNet tokens, the two-expert Gemma-style backbone with the
  prefix keys/values cached, the Euler sampler of the flow);
* :class:`ExportedPolicy`: raw observations (+ noise) -> unnormalized action chunk, the module
  that is traced into ``policy.pt`` / ``policy.onnx``;
* execution wrappers: :class:`TemporalEnsembler` (ACT, weights ``exp(-k i)``, i = 0 the oldest
  prediction) and :class:`ActionQueue` (execute ``n_action_steps`` from each chunk).

Noise contract (so torch and JAX can be compared on the same noise): Diffusion DDPM takes
``x_T (B, horizon, d_action)`` and ``step_noise (T, B, horizon, d_action)`` where
``step_noise[i]`` is added at the i-th denoising step (t = T - 1 - i); DDIM takes ``x_T`` only;
VQ-BeT takes ``gumbel (B, n_query_tokens, vq_levels, vq_codes)`` (codes = argmax of
``logits / temperature + gumbel``, which is what ``jax.random.categorical`` computes); pi0 takes
``noise (B, horizon, max_action_dim)``, the state at flow time t = 1.

Precision: the twins compute in float32. A config with ``dtype = "bfloat16"`` (the pi0 paper
preset) is exported as its float32 weights computed in float32 (its outputs then differ from the
JAX bf16 program by bf16 rounding, not by 1e-4).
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


# --------------------------------------------------------------------------------------------
# ACT
# --------------------------------------------------------------------------------------------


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
            norm = cfg["backbone_norm"] if k == "rgb" else cfg["acoustic_norm"]
            c_in = modality_channels(k, cfg["n_map_channels"])
            enc[k] = ResNet18(c_in, norm, cfg["backbone_width"])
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


# --------------------------------------------------------------------------------------------
# Diffusion Policy
# --------------------------------------------------------------------------------------------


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


class KeypointEncoder(nn.Module):
    """(N, H, W, C) -> (N, 2K): [resize] -> ResNet-18 -> spatial softmax -> Linear -> ReLU.

    The resize (``jax.image.resize`` bilinear, antialiased when shrinking) is separable and
    linear, so it is two matrices ``resize_y (h_out, H)`` and ``resize_x (w_out, W)`` (buffers
    filled at export from the JAX function itself).
    """

    def __init__(self, c_in, cfg: dict, in_hw):
        super().__init__()
        self.backbone = ResNet18(c_in, cfg["backbone_norm"], cfg["backbone_width"])
        self.kp = SpatialSoftmax(self.backbone.out_channels, cfg["n_keypoints"])
        self.out = nn.Linear(2 * cfg["n_keypoints"], 2 * cfg["n_keypoints"])
        rhw = cfg.get("resize_hw")
        self.resize = rhw is not None and tuple(rhw) != tuple(in_hw)
        if self.resize:
            self.register_buffer("resize_y", torch.zeros(int(rhw[0]), int(in_hw[0])))
            self.register_buffer("resize_x", torch.zeros(int(rhw[1]), int(in_hw[1])))

    def forward(self, x):
        if self.resize:
            x = torch.einsum("yh,nhwc,xw->nyxc", self.resize_y, x, self.resize_x)
        kp = self.kp(self.backbone(x.permute(0, 3, 1, 2)))
        return F.relu(self.out(kp.reshape(kp.shape[0], -1)))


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
            enc[k] = KeypointEncoder(c_in, cfg, hw[k])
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


# --------------------------------------------------------------------------------------------
# VQ-BeT
# --------------------------------------------------------------------------------------------


class MLP(nn.Module):
    """Linear layers with ReLU between them (``policies.vqbet.MLP``)."""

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
    """The decoder half of ``policies.vqbet.ResidualVQVAE`` (codes -> chunk)."""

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


class VQBeTKeypointEncoder(nn.Module):
    """``policies.vqbet.KeypointEncoder``: ResNet-18 -> spatial softmax -> Linear -> ReLU."""

    def __init__(self, c_in, cfg: dict, in_hw, resize_hw):
        super().__init__()
        self.trunk = ResNet18(c_in, cfg["resnet_norm"], cfg["resnet_width"])
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, cfg["n_keypoints"])
        self.out = nn.Linear(2 * cfg["n_keypoints"], 2 * cfg["n_keypoints"])
        self.resize = resize_hw is not None and tuple(resize_hw) != tuple(in_hw)
        if self.resize:
            self.register_buffer("resize_y", torch.zeros(int(resize_hw[0]), int(in_hw[0])))
            self.register_buffer("resize_x", torch.zeros(int(resize_hw[1]), int(in_hw[1])))

    def forward(self, x):
        if self.resize:
            x = torch.einsum("yh,nhwc,xw->nyxc", self.resize_y, x, self.resize_x)
        kp = self.keypoints(self.trunk(x.permute(0, 3, 1, 2)))
        return F.relu(self.out(kp.reshape(kp.shape[0], -1)))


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
            enc[k] = VQBeTKeypointEncoder(c_in, cfg, hw[k], rhw)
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


# --------------------------------------------------------------------------------------------
# pi0-style flow-matching policy
# --------------------------------------------------------------------------------------------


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
    """``(cos, sin)`` each (n_pos, head_dim / 2) of ``policies.pi0.apply_rope`` (float32 math)."""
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
    """``policies.pi0.attention``: q (B, Lq, H, D), k/v (B, Lk, K, D), mask (Lq, Lk) bool or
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
    """One expert's weights of one backbone layer (``policies.pi0.ExpertLayer``)."""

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
    """Pre-LN block (``policies.pi0.ViTBlock``; Flax LayerNorm eps 1e-6, tanh GELU)."""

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


# --------------------------------------------------------------------------------------------
# Registry, the exported program, execution wrappers
# --------------------------------------------------------------------------------------------

MODELS = {"act": ACT, "diffusion": DiffusionPolicy, "vqbet": VQBeT, "pi0": Pi0}


def build_model(cfg: dict) -> nn.Module:
    """The twin of ``cfg["policy"]`` (a config dict as stored in ``config.json``)."""
    name = cfg.get("policy")
    if name not in MODELS:
        raise ValueError(f"no torch twin for policy {name!r}; exportable: {sorted(MODELS)}")
    return MODELS[name](cfg)


def noise_shapes(cfg: dict, batch_size: int) -> dict[str, tuple[int, ...]]:
    """Explicit noise inputs of a policy's sampler (name -> shape), in call order."""
    name = cfg["policy"]
    chunk = (batch_size, cfg["horizon"], cfg["d_action"])
    if name == "diffusion":
        if cfg["sampler"] == "ddpm":
            return {"x_t": chunk, "step_noise": (int(cfg["num_train_timesteps"]), *chunk)}
        return {"x_t": chunk}
    if name == "vqbet":
        return {"gumbel": (batch_size, cfg["n_query_tokens"], cfg["vq_levels"], cfg["vq_codes"])}
    if name == "pi0":
        return {"noise": (batch_size, cfg["horizon"], cfg["max_action_dim"])}
    return {}


class ExportedPolicy(nn.Module):
    """Raw observations (+ noise) -> unnormalized action chunk (B, horizon, d_action).

    ``forward(*obs_tensors, *noise)`` with the condition's keys in :data:`OBS_KEY_ORDER` order,
    each ``(B, T_obs, ...)`` float32 in the JAX layout (rgb in [0, 1]), then the noise tensors of
    :func:`noise_shapes`.
    """

    def __init__(self, cfg: dict, stats: dict | None):
        super().__init__()
        self.keys = obs_keys(cfg)
        self.noise_names = list(noise_shapes(cfg, 1))
        self.normalizer = make_normalizer(cfg, stats)
        self.model = build_model(cfg)

    def forward(self, *inputs):
        n = len(self.keys)
        obs = {
            k: self.normalizer.normalize(k, x) for k, x in zip(self.keys, inputs[:n], strict=True)
        }
        chunk = self.model(obs, *inputs[n:])
        return self.normalizer.unnormalize("actions", chunk)


class TemporalEnsembler:
    """ACT temporal ensembling (online): the action at time t is ``sum_i w_i a_i / sum_i w_i``
    over every chunk that predicted t, ``w_i = exp(-k i)``, i = 0 the oldest (as
    ``policies.base.ensemble_update``)."""

    def __init__(self, horizon: int, coeff: float):
        self.horizon = horizon
        self.coeff = coeff
        self.reset()

    def reset(self):
        self.sum_wa = None
        self.sum_w = torch.zeros(self.horizon)
        self.count = torch.zeros(self.horizon)

    def update(self, chunk: torch.Tensor) -> torch.Tensor:
        """Adds a chunk (B, horizon, d) predicted now; returns the action for now (B, d)."""
        w = torch.exp(-self.coeff * self.count).to(chunk.dtype)
        sum_wa = (0 if self.sum_wa is None else self.sum_wa) + w[None, :, None] * chunk
        sum_w = self.sum_w + w
        action = sum_wa[:, 0] / sum_w[0]
        self.sum_wa = torch.cat([sum_wa[:, 1:], torch.zeros_like(sum_wa[:, :1])], dim=1)
        self.sum_w = torch.cat([sum_w[1:], torch.zeros(1)])
        self.count = torch.cat([self.count[1:] + 1, torch.zeros(1)])
        return action


class ActionQueue:
    """Executes ``n_action_steps`` actions of each chunk starting at ``exec_start``."""

    def __init__(self, n_action_steps: int, exec_start: int):
        self.n = n_action_steps
        self.start = exec_start
        self.reset()

    def reset(self):
        self.actions = None
        self.idx = self.n

    @property
    def empty(self) -> bool:
        return self.idx >= self.n

    def push(self, chunk: torch.Tensor) -> None:
        self.actions = chunk[:, self.start : self.start + self.n]
        self.idx = 0

    def pop(self) -> torch.Tensor:
        a = self.actions[:, self.idx]
        self.idx += 1
        return a


class ObsHistory:
    """The last ``n`` observations per key, filled with copies of the first (as LeRobot)."""

    def __init__(self, n: int):
        self.n = n
        self.reset()

    def reset(self):
        self.hist: dict[str, torch.Tensor] = {}

    def push(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``obs {key: (B, ...)}`` -> ``{key: (B, n, ...)}`` (oldest first)."""
        for k, x in obs.items():
            if k not in self.hist:
                self.hist[k] = x[:, None].repeat_interleave(self.n, dim=1)
            else:
                self.hist[k] = torch.cat([self.hist[k][:, 1:], x[:, None]], dim=1)
        return dict(self.hist)
