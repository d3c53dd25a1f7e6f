"""Small layers every policy shares: host-side parameter initialisers, a torch-style dense layer,
an MLP and the one dropout.

Parameters are float32; layers compute in a configurable ``dtype``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


def host_rng(key: jax.Array) -> np.random.Generator | None:
    """A numpy Generator seeded from a concrete key's bits, or None while tracing."""
    try:
        return np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    except jax.errors.TracerArrayConversionError:
        return None


def init_normal(key: jax.Array, shape: tuple[int, ...], std: float = 1.0) -> jax.Array:
    """N(0, std^2) float32 parameters drawn from ``key``.

    Parameters are drawn on the host (numpy, seeded from the key's bits) when the key is
    concrete: eager JAX initialisation of a ResNet-18 dispatches hundreds of small programs,
    which is slow on CPU. Same key, same parameters.
    """
    rng = host_rng(key)
    if rng is None:
        return jax.random.normal(key, shape, jnp.float32) * std
    return jnp.asarray(rng.standard_normal(shape, np.float32) * np.float32(std))


def init_uniform(key: jax.Array, shape: tuple[int, ...], lo: float, hi: float) -> jax.Array:
    """U(lo, hi) float32 parameters drawn from ``key`` (host-side like :func:`init_normal`)."""
    rng = host_rng(key)
    if rng is None:
        return jax.random.uniform(key, shape, jnp.float32, lo, hi)
    return jnp.asarray(rng.uniform(lo, hi, shape).astype(np.float32))


def dropout(
    x: jax.Array, rate: float, key: jax.Array | Callable[[], jax.Array] | None
) -> jax.Array:
    """Inverted dropout: zeroes each entry with probability ``rate``, scales the rest.

    Args:
        x: any shape.
        rate: drop probability in [0, 1).
        key: a PRNG key, or a zero-argument callable returning one (drawn only when dropout
            applies, so a key stream advances only for real dropout), or None for inference.

    Returns:
        ``x``'s shape and dtype; ``x`` itself when ``key`` is None or ``rate`` is 0.
    """
    if key is None or rate <= 0.0:
        return x
    if callable(key):
        key = key()
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


class Linear(nnx.Module):
    """Dense layer ``(..., d_in) -> (..., d_out)`` computing in ``dtype`` (torch-style uniform
    init)."""

    def __init__(self, d_in, d_out, *, rngs, bias=True, dtype=jnp.float32):
        bound = 1.0 / math.sqrt(d_in)
        self.kernel = nnx.Param(init_uniform(rngs.params(), (d_in, d_out), -bound, bound))
        self.bias = (
            nnx.Param(init_uniform(rngs.params(), (d_out,), -bound, bound)) if bias else None
        )
        self.dtype = dtype

    def __call__(self, x):
        y = jnp.dot(x.astype(self.dtype), self.kernel[...].astype(self.dtype))
        if self.bias is not None:
            y = y + self.bias[...].astype(self.dtype)
        return y


class MLP(nnx.Module):
    """``nnx.Linear`` layers of ``sizes`` with ReLU between them (none after the last):
    ``(..., sizes[0]) -> (..., sizes[-1])``."""

    def __init__(self, sizes: tuple[int, ...], *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.layers = nnx.List(
            [
                nnx.Linear(a, b, dtype=dtype, rngs=rngs)
                for a, b in zip(sizes[:-1], sizes[1:], strict=True)
            ]
        )

    def __call__(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = jax.nn.relu(x)
        return x
