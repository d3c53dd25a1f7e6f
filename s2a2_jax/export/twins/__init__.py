"""PyTorch twins of the policies' inference paths (imports only torch and numpy, never jax).

Every module mirrors a Flax module of ``policies/`` with the same attribute names, so a
checkpoint maps onto it by name (``s2a2_jax.export.convert`` does the layout changes: conv
kernels HWIO -> OIHW, dense kernels (in, out) -> (out, in), frozen / evaluation BatchNorm folded
into the preceding convolution, transposed 1-D convolutions flipped). Built from the exported
``config.json`` alone (:func:`build_model`, :class:`ExportedPolicy`), they need no project code.

* :mod:`~s2a2_jax.export.twins.common`: observation keys, :class:`Normalizer`, the encoders
  (:class:`ResNet18`, :class:`SpatialSoftmax`, :class:`KeypointEncoder`, :class:`ConvTokens`);
* one module per policy: :mod:`~s2a2_jax.export.twins.act` (latent 0, no CVAE encoder),
  :mod:`~s2a2_jax.export.twins.diffusion` (FiLM 1-D U-Net, DDPM or DDIM sampler),
  :mod:`~s2a2_jax.export.twins.vqbet` (GPT, code and offset heads, residual-VQ decoder) and
  :mod:`~s2a2_jax.export.twins.pi0` (ViT + acoustic tokens, two-expert backbone with the prefix
  keys/values cached, Euler sampler);
* :mod:`~s2a2_jax.export.twins.runtime`: the registry, the noise inputs
  (:func:`noise_shapes`), :class:`ExportedPolicy` and the execution wrappers
  (:class:`ObsHistory`, :class:`ActionQueue`, :class:`TemporalEnsembler`).

Noise contract (so torch and JAX can be compared on the same noise): every sampler takes its
randomness as explicit inputs, named and shaped by :func:`noise_shapes`; each policy module
documents what its noise means.

Precision: the twins compute in float32. A config with ``dtype = "bfloat16"`` (the pi0 paper
preset) is exported as its float32 weights computed in float32 (its outputs then differ from the
JAX bf16 program by bf16 rounding, not by 1e-4).
"""

from s2a2_jax.export.twins.act import ACT
from s2a2_jax.export.twins.common import (
    OBS_KEY_ORDER,
    ConvNorm,
    KeypointEncoder,
    Normalizer,
    ResNet18,
    obs_keys,
)
from s2a2_jax.export.twins.diffusion import Conv1d, DiffusionPolicy
from s2a2_jax.export.twins.pi0 import Pi0
from s2a2_jax.export.twins.runtime import (
    FORMAT,
    MODELS,
    ActionQueue,
    ExportedPolicy,
    ObsHistory,
    TemporalEnsembler,
    build_model,
    format_layout,
    noise_shapes,
)
from s2a2_jax.export.twins.vqbet import VQBeT

__all__ = [
    "ACT",
    "DiffusionPolicy",
    "VQBeT",
    "Pi0",
    "MODELS",
    "FORMAT",
    "format_layout",
    "OBS_KEY_ORDER",
    "ConvNorm",
    "Conv1d",
    "KeypointEncoder",
    "Normalizer",
    "ResNet18",
    "obs_keys",
    "build_model",
    "noise_shapes",
    "ExportedPolicy",
    "ObsHistory",
    "ActionQueue",
    "TemporalEnsembler",
]
