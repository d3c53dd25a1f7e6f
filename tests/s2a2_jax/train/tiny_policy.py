"""A tiny policy following the contract of ``policies.base`` (:class:`TinyConfig`), its batches
and tree helpers, shared by the tests of ``s2a2_jax.train`` and test_multidevice.py (which puts
this folder on ``sys.path``). Keeps every compile small.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from policies.base import Buffer, OptimizerPreset, PolicyConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class TinyConfig(PolicyConfig):
    """MLP policy on mean RGB + state: Param, BatchNorm (BatchStat), a frozen Buffer, dropout."""

    name: ClassVar[str] = "tiny_mlp"
    hidden: int = 16
    """Hidden width."""
    dropout: float = 0.1
    """Dropout rate (uses the loss key, so seeds and steps matter)."""
    two_phase: bool = False
    """Train in two phases ("head" first: only the head; then "all")."""

    @classmethod
    def presets(cls) -> dict[str, dict[str, Any]]:
        base = dict(
            image_hw=(4, 4),
            map_hw=(4, 4),
            spec_hw=(4, 4),
            n_cams=1,
            horizon=3,
            n_action_steps=1,
            optimizer=OptimizerPreset(
                name="adamw",
                lr=3e-3,
                weight_decay=1e-2,
                schedule="cosine",
                warmup_steps=2,
                train_steps=10,
                grad_clip_norm=1.0,
            ),
        )
        return {"paper": base, "tiny": base, "ci": base}

    @property
    def phases(self):
        return (("head", 2), ("all", 2)) if self.two_phase else ()

    def optimizer_for(self, phase: str):
        return (
            self.optimizer
            if phase == "all"
            else dataclasses.replace(self.optimizer, name="adam", schedule="constant", lr=1e-2)
        )

    def create(self, key: jax.Array) -> TinyPolicy:
        return TinyPolicy(self, key)


class TinyPolicy(nnx.Module):
    def __init__(self, cfg: TinyConfig, key: jax.Array):
        rngs = nnx.Rngs(key)
        self.cfg = cfg
        d_in = 3 * cfg.n_cams + cfg.d_state
        self.body = nnx.Linear(d_in, cfg.hidden, use_bias=False, rngs=rngs)  # BN follows
        self.bn = nnx.BatchNorm(cfg.hidden, momentum=0.9, rngs=rngs)
        self.frozen_scale = Buffer(jnp.linspace(0.5, 1.5, cfg.hidden))
        self.head = nnx.Linear(cfg.hidden, cfg.horizon * cfg.d_action, rngs=rngs)
        # RNG state in the model (typed key + counter in ``rest``): advanced by every loss call.
        self.noise = nnx.Rngs(noise=jax.random.fold_in(key, 7))

    def features(self, obs):
        rgb = obs["rgb"][:, -1].mean(axis=(2, 3)).reshape(obs["rgb"].shape[0], -1)
        return jnp.concatenate([rgb, obs["state"][:, -1]], axis=-1)

    def _forward(self, obs, key, train):
        h = self.body(self.features(obs))
        self.bn.use_running_average = not train
        h = jax.nn.relu(self.bn(h)) * self.frozen_scale[...]
        if train:
            h = h + 1e-3 * jax.random.normal(self.noise.noise(), h.shape)
        if train and self.cfg.dropout > 0:
            keep = jax.random.bernoulli(key, 1.0 - self.cfg.dropout, h.shape)
            h = jnp.where(keep, h / (1.0 - self.cfg.dropout), 0.0)
        return self.head(h).reshape(-1, self.cfg.horizon, self.cfg.d_action)

    def loss(self, batch, key, phase: str = "all"):
        pred = self._forward(batch["obs"], key, train=True)
        err = jnp.abs(pred - batch["actions"]).mean(-1)
        mask = ~batch["action_is_pad"]
        l1 = (err * mask).sum() / jnp.maximum(mask.sum(), 1)
        if phase == "head":
            l1 = l1 + 0.0 * jax.lax.stop_gradient(self.body.kernel[...]).sum()
        return l1, {"l1": l1}

    def trainable(self, phase: str):
        return nnx.All(nnx.Param, nnx.PathContains("head")) if phase == "head" else nnx.Param

    def sample_actions(self, obs, key):
        return self._forward(obs, key, train=False)


def tiny_config(**overrides) -> TinyConfig:
    return TinyConfig.from_preset("tiny", "baseline", **overrides)


def make_batches(cfg, n: int, batch_size: int = 8, seed: int = 0, nan_at: int | None = None):
    """n host numpy batches with a learnable target; batch ``nan_at`` (0-based) holds a NaN."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        b = jax.tree.map(np.asarray, cfg.fake_batch(batch_size, jax.random.key(seed * 1000 + i)))
        b["actions"] = np.tanh(
            b["obs"]["state"][:, -1:, : cfg.d_action] + 0.1 * rng.normal(size=b["actions"].shape)
        ).astype(np.float32)
        if nan_at is not None and i == nan_at:
            b["obs"]["state"] = b["obs"]["state"].copy()
            b["obs"]["state"][0, 0, 0] = np.nan
        out.append(b)
    return out


class Interrupt(Exception):
    """Raised by the test streams to simulate a killed run."""


class CountingStream:
    """An endless deterministic stream with state_dict / load_state_dict."""

    def __init__(self, batches, stop_at: int | None = None):
        self.batches, self.i, self.stop_at = batches, 0, stop_at

    def __iter__(self):
        return self

    def __next__(self):
        if self.i == self.stop_at:
            raise Interrupt
        b = self.batches[self.i % len(self.batches)]
        self.i += 1
        return b

    def state_dict(self):
        return {"i": self.i}

    def load_state_dict(self, d):
        self.i = int(d["i"])


def to_numpy(x):
    """numpy copy of an array leaf (typed PRNG keys as their raw key data)."""
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.array(x)


def leaves(tree):
    return [to_numpy(x) for x in jax.tree.leaves(tree)]


def assert_trees_close(a, b, atol=1e-6, rtol=1e-6):
    la, lb = leaves(a), leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(x, y, atol=atol, rtol=rtol)


QUIET = dict(progress=False, log_every=2)


def interrupting(batches, after: int):
    """Yields ``batches`` and raises :class:`Interrupt` when asked for batch ``after``."""
    for i, b in enumerate(batches):
        if i == after:
            raise Interrupt
        yield b
