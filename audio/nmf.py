"""Frobenius (beta = 2) NMF by multiplicative updates, as scikit-learn's ``solver="mu"``.

Matches ``sklearn.decomposition.NMF(init="custom", solver="mu", beta_loss="frobenius")`` from the
same ``W0, H0`` (no regularization), iteration count included:

- each iteration updates W first, ``W *= (V H^T) / (W (H H^T))``, then H with the new W,
  ``H *= (W^T V) / ((W^T W) H)``; a denominator entry that is exactly zero becomes float32 eps;
- every 10 iterations (when ``tol > 0``) the error ``||V - W H||_F`` is computed and the loop stops
  when ``(previous_error - error) / error_at_init < tol``; otherwise it stops after ``max_iter``.

The function is batched natively over leading axes: the loop runs while any matrix of the batch is
still active, finished ones are frozen, and the iteration counter is a shared scalar, so the
every-10-iterations error check is a real ``lax.cond`` (computed only on those iterations) even for
a batch. ``max_iter`` may differ per batch element (a warm-started element stops earlier). A warm
start is just passing the previous ``W, H``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

#: scikit-learn's zero-denominator replacement (float32 machine epsilon, also for float64 input).
EPSILON = float(np.finfo(np.float32).eps)

#: Matmul precisions by name: full float32 ("highest") or float32 emulated on tensor cores from
#: several bf16 / tf32 products ("bf16x6" is close to float32; "bf16x3" and "tf32x3" keep about
#: 16 and 21 mantissa bits; "tf32x3" exists on GPUs only).
PRECISIONS = ("highest", "bf16x6", "bf16x3", "tf32x3")


def matmul_precision(name: str):
    """The ``precision=`` argument of ``jnp.matmul`` for a name of :data:`PRECISIONS`."""
    presets = {
        "highest": "highest",
        "bf16x6": jax.lax.DotAlgorithmPreset.BF16_BF16_F32_X6,
        "bf16x3": jax.lax.DotAlgorithmPreset.BF16_BF16_F32_X3,
        "tf32x3": jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3,
    }
    if name not in presets:
        raise ValueError(f"unknown matmul precision {name!r}; allowed: {PRECISIONS}")
    return presets[name]


def _frob(V, W, H, precision):
    WH = jnp.matmul(W, H, precision=precision)
    return jnp.sqrt(jnp.sum((V - WH) ** 2, axis=(-2, -1)))


def nmf(V, W0, H0, max_iter, tol: float = 1e-4, precision="highest"):
    """Multiplicative-update NMF ``V ~= W H`` (Frobenius loss).

    Args:
        V: (..., n_rows, n_cols) non-negative matrix.
        W0: (..., n_rows, n_components) non-negative start.
        H0: (..., n_components, n_cols) non-negative start.
        max_iter: int or (...,) int array: most iterations per matrix (>= 0).
        tol: stopping tolerance on the relative error decrease (checked every 10 iterations;
            ``tol <= 0`` disables the check, as in scikit-learn).
        precision: matmul precision (``"highest"`` keeps full float32 on accelerators).

    Returns:
        ``(W, H, n_iter)``: the factors (same shapes and dtype as ``W0, H0``) and the (...,) int32
        number of iterations done.
    """
    V = jnp.asarray(V)
    dtype = jnp.result_type(V.dtype, jnp.float32)
    V = V.astype(dtype)
    W0 = jnp.asarray(W0, dtype)
    H0 = jnp.asarray(H0, dtype)
    if V.ndim < 2 or W0.shape[-2] != V.shape[-2] or H0.shape[-1] != V.shape[-1]:
        raise ValueError(
            f"shapes do not chain: V {V.shape}, W0 {W0.shape}, H0 {H0.shape}; expected "
            "V (..., n, m), W0 (..., n, r), H0 (..., r, m)"
        )
    if W0.shape[-1] != H0.shape[-2]:
        raise ValueError(f"W0 has {W0.shape[-1]} components but H0 has {H0.shape[-2]}")
    batch = jnp.broadcast_shapes(V.shape[:-2], W0.shape[:-2], H0.shape[:-2])
    V = jnp.broadcast_to(V, (*batch, *V.shape[-2:]))
    W0 = jnp.broadcast_to(W0, (*batch, *W0.shape[-2:]))
    H0 = jnp.broadcast_to(H0, (*batch, *H0.shape[-2:]))
    max_iter = jnp.broadcast_to(jnp.asarray(max_iter, jnp.int32), batch)
    tol = float(tol)
    mm = lambda a, b: jnp.matmul(a, b, precision=precision)
    eps = jnp.asarray(EPSILON, dtype)

    err0 = _frob(V, W0, H0, precision)

    def cond(c):
        return jnp.any(c["active"])

    def body(c):
        i = c["i"] + 1
        act = c["active"]
        W, H = c["W"], c["H"]
        Ht = jnp.swapaxes(H, -1, -2)
        num_w = mm(V, Ht)
        den_w = mm(W, mm(H, Ht))
        W_new = W * (num_w / jnp.where(den_w == 0, eps, den_w))
        Wt = jnp.swapaxes(W_new, -1, -2)
        num_h = mm(Wt, V)
        den_h = mm(mm(Wt, W_new), H)
        H_new = H * (num_h / jnp.where(den_h == 0, eps, den_h))
        W = jnp.where(act[..., None, None], W_new, W)
        H = jnp.where(act[..., None, None], H_new, H)
        n_iter = c["n_iter"] + act.astype(jnp.int32)

        def check(_):
            err = _frob(V, W, H, precision)
            stop = (c["prev"] - err) / err0 < tol
            return err, stop

        def skip(_):
            return c["prev"], jnp.zeros(batch, bool)

        if tol > 0:
            err, stop = jax.lax.cond(i % 10 == 0, check, skip, None)
        else:
            err, stop = skip(None)
        prev = jnp.where(act, err, c["prev"])
        active = act & ~stop & (n_iter < max_iter)
        return {"i": i, "W": W, "H": H, "n_iter": n_iter, "prev": prev, "active": active}

    init = {
        "i": jnp.zeros((), jnp.int32),
        "W": W0,
        "H": H0,
        "n_iter": jnp.zeros(batch, jnp.int32),
        "prev": err0,
        "active": max_iter > 0,
    }
    out = jax.lax.while_loop(cond, body, init)
    return out["W"], out["H"], out["n_iter"]


def random_init(key, n_rows: int, n_cols: int, n_components: int, V=None, dtype=jnp.float32):
    """scikit-learn-style ``init="random"`` start: ``sqrt(mean(V) / r) * |N(0, 1)|``.

    Args:
        key: PRNG key (the pattern is shared by all batch elements).
        n_rows, n_cols, n_components: shapes of V (n_rows, n_cols) and the rank.
        V: optional (..., n_rows, n_cols) matrix whose mean sets the scale (1 if None).

    Returns:
        ``(W0, H0)``: (..., n_rows, r) and (..., r, n_cols).
    """
    kw, kh = jax.random.split(key)
    w = jnp.abs(jax.random.normal(kw, (n_rows, n_components), dtype))
    h = jnp.abs(jax.random.normal(kh, (n_components, n_cols), dtype))
    if V is None:
        return w, h
    scale = jnp.sqrt(jnp.mean(V, axis=(-2, -1)) / n_components)[..., None, None]
    return scale * w, scale * h
