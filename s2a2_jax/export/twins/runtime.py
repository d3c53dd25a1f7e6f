"""The exported program and its runtime: the twin registry, the explicit noise inputs of each
sampler, :class:`ExportedPolicy` (raw observations + noise -> unnormalized action chunk, the
module traced into ``policy.pt`` / ``policy.onnx``) and the execution wrappers the robot runs
around it (:class:`ObsHistory`, :class:`ActionQueue`, ACT's :class:`TemporalEnsembler`).

Imports only torch (and the twins).
"""

from __future__ import annotations

import torch
from torch import nn

from s2a2_jax.export.twins.act import ACT
from s2a2_jax.export.twins.common import make_normalizer, obs_keys
from s2a2_jax.export.twins.diffusion import DiffusionPolicy
from s2a2_jax.export.twins.pi0 import Pi0
from s2a2_jax.export.twins.vqbet import VQBeT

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
    ``policies.wrapper.ensemble_update``)."""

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


# --------------------------------------------------------------------------------------------
# Export folder format
# --------------------------------------------------------------------------------------------

FORMAT = "s2a2-export-2"
"""Format tag of an export folder's ``config.json`` (``"format"``)."""

#: Readable export formats -> the policy layout version their config and weight names use
#: (``policies.compat``: layout 2 renamed ACT's and Diffusion Policy's encoder fields and
#: Diffusion Policy's keypoint-encoder submodules; layout 3 changed only JAX parameter paths,
#: which an export does not hold).
FORMAT_LAYOUTS = {"s2a2-export-1": 1, FORMAT: 2}


def format_layout(fmt: object) -> int:
    """The policy layout version of export format ``fmt``.

    Raises:
        ValueError: not a readable format (names the one found and the ones readable).
    """
    if fmt not in FORMAT_LAYOUTS:
        raise ValueError(
            f"export format {fmt!r} found; this code reads {list(FORMAT_LAYOUTS)} (expected "
            f"{FORMAT!r})"
        )
    return FORMAT_LAYOUTS[fmt]
