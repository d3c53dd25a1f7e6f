"""Residual vector quantization of action chunks (VQ-BeT's VQ-VAE, Lee et al. 2024).

:func:`residual_quantize` is the pure nearest-neighbour quantizer with its codebook, commitment
and "revive" losses; :class:`ResidualVQVAE` wraps it between an MLP encoder and decoder of
flattened action chunks.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from policies.layers import MLP

f32 = jnp.float32


def residual_quantize(z: jax.Array, codebooks: jax.Array):
    """Residual vector quantization by nearest neighbours, level by level.

    Args:
        z: (N, D) vectors.
        codebooks: (n_levels, n_codes, D).

    Returns:
        ``(codes (N, n_levels) int32, quantized (N, D) = sum of the chosen codes, losses)`` with
        ``losses`` = {"codebook": sum_l mean((sg[r_l] - e_l)^2), "commit": sum_l mean((r_l -
        sg[e_l])^2), "revive": sum_l mean_k min_n |sg[r_l,n] - c_l,k|^2} where r_l is the
        residual entering level l, e_l its chosen code and c_l,k every code of level l. The
        "revive" term pulls every code, used or not, towards its nearest residual in the batch:
        a pure-loss replacement for the dead-code restarts of LeRobot's EMA codebooks.
    """
    residual = z
    quantized = jnp.zeros_like(z)
    codes = []
    losses = {"codebook": 0.0, "commit": 0.0, "revive": 0.0}
    for level in range(codebooks.shape[0]):
        cb = codebooks[level]
        r_sg = jax.lax.stop_gradient(residual)
        d2 = jnp.sum(r_sg**2, -1, keepdims=True) - 2.0 * r_sg @ cb.T + jnp.sum(cb**2, -1)[None]
        idx = jnp.argmin(jax.lax.stop_gradient(d2), axis=-1)
        e = cb[idx]
        losses["codebook"] = losses["codebook"] + jnp.mean((r_sg - e) ** 2)
        losses["commit"] = losses["commit"] + jnp.mean((residual - jax.lax.stop_gradient(e)) ** 2)
        losses["revive"] = losses["revive"] + jnp.mean(jnp.min(d2, axis=0)) / z.shape[-1]
        quantized = quantized + e
        residual = residual - jax.lax.stop_gradient(e)
        codes.append(idx.astype(jnp.int32))
    return jnp.stack(codes, axis=-1), quantized, losses


class ResidualVQVAE(nnx.Module):
    """MLP encoder -> residual VQ (``n_levels`` codebooks of ``n_codes``) -> MLP decoder.

    Operates on flattened action chunks (N, chunk * d_action).
    """

    def __init__(
        self,
        chunk: int,
        d_action: int,
        hidden: int,
        embed_dim: int,
        n_levels: int,
        n_codes: int,
        *,
        rngs: nnx.Rngs,
    ):
        d_in = chunk * d_action
        self.chunk, self.d_action = chunk, d_action
        self.encoder = MLP((d_in, hidden, hidden, embed_dim), rngs=rngs)
        self.decoder = MLP((embed_dim, hidden, hidden, d_in), rngs=rngs)
        self.codebooks = nnx.Param(
            jax.random.uniform(rngs.params(), (n_levels, n_codes, embed_dim), f32, -1.0, 1.0)
            / math.sqrt(embed_dim)
        )

    def encode(self, chunks: jax.Array):
        """(N, chunk, d) -> (codes (N, n_levels), z (N, D), quantized (N, D), losses)."""
        z = self.encoder(chunks.reshape(chunks.shape[0], -1))
        codes, zq, losses = residual_quantize(z, self.codebooks[...])
        return codes, z, zq, losses

    def codes_to_latent(self, codes: jax.Array) -> jax.Array:
        """(..., n_levels) int -> (..., D) sum of the chosen code vectors."""
        cb = self.codebooks[...]
        return sum(cb[level][codes[..., level]] for level in range(cb.shape[0]))

    def decode(self, latent: jax.Array) -> jax.Array:
        """(..., D) -> (..., chunk, d_action)."""
        out = self.decoder(latent)
        return out.reshape(*latent.shape[:-1], self.chunk, self.d_action)

    def loss(
        self, chunks: jax.Array, weights: jax.Array, commit_weight: float, revive_weight: float
    ):
        """Phase-1 loss on (N, chunk, d) chunks with per-step weights (N, chunk).

        Returns:
            ``(loss, metrics)``: masked L1 reconstruction (straight-through estimator) + codebook
            loss + ``commit_weight`` x commitment loss + ``revive_weight`` x revive loss (see
            :func:`residual_quantize`).
        """
        codes, z, zq, vq = self.encode(chunks)
        z_st = z + jax.lax.stop_gradient(zq - z)
        recon = self.decode(z_st)
        w = weights[..., None].astype(f32)
        l1 = jnp.sum(jnp.abs(recon - chunks) * w) / (jnp.sum(w) * chunks.shape[-1] + 1e-8)
        loss = l1 + vq["codebook"] + commit_weight * vq["commit"] + revive_weight * vq["revive"]
        n_codes = self.codebooks.shape[1]
        used = jax.nn.one_hot(codes, n_codes).max(axis=0)  # (n_levels, n_codes)
        return loss, {
            "vqvae_recon_l1": l1,
            "vqvae_codebook": vq["codebook"],
            "vqvae_commit": vq["commit"],
            "vqvae_revive": vq["revive"],
            "vqvae_codes_used": jnp.mean(jnp.sum(used, axis=-1)),
        }
