"""NMF tests: scikit-learn NMF(init="custom", solver="mu", beta_loss="frobenius") is the oracle."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from audio import nmf


def _sk(V, W0, H0, max_iter, tol):
    from sklearn.decomposition import NMF

    model = NMF(
        W0.shape[1], init="custom", solver="mu", beta_loss="frobenius", max_iter=max_iter, tol=tol
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        W = model.fit_transform(V, W=W0, H=H0)
    return W, model.components_, model.n_iter_


@pytest.mark.parametrize(
    ("n", "m", "r", "max_iter", "tol"),
    [(40, 30, 5, 200, 1e-4), (257, 126, 50, 40, 2e-2), (30, 60, 8, 15, 2e-2), (20, 25, 3, 60, 0.0)],
)
def test_nmf_matches_sklearn(rng, n, m, r, max_iter, tol):
    V = (rng.random((n, m)) ** 2).astype(np.float32)
    V[rng.random((n, m)) < 0.1] = 0.0  # exact zeros
    W0 = rng.random((n, r)).astype(np.float32)
    H0 = rng.random((r, m)).astype(np.float32)
    W0[0] = 0.0  # a zero row makes zero denominators (-> float32 eps)
    Wr, Hr, it_ref = _sk(
        V.astype(np.float64), W0.astype(np.float64), H0.astype(np.float64), max_iter, tol
    )
    W, H, it = nmf.nmf(V, W0, H0, max_iter, tol)
    assert int(it) == it_ref
    ref = Wr @ Hr
    assert np.abs(np.asarray(W @ H) - ref).max() <= 1e-3 * np.abs(ref).max()


def test_nmf_batched_jit_with_per_element_iterations(rng):
    b, n, m, r = 3, 30, 20, 4
    V = rng.random((b, n, m)).astype(np.float32)
    W0 = rng.random((b, n, r)).astype(np.float32)
    H0 = rng.random((b, r, m)).astype(np.float32)
    caps = np.array([200, 15, 40])
    f = jax.jit(nmf.nmf, static_argnames="tol")
    W, H, it = f(V, W0, H0, jnp.asarray(caps), tol=1e-4)
    for i in range(b):
        Wr, Hr, it_ref = _sk(
            V[i].astype(np.float64),
            W0[i].astype(np.float64),
            H0[i].astype(np.float64),
            int(caps[i]),
            1e-4,
        )
        assert int(it[i]) == it_ref
        np.testing.assert_allclose(np.asarray(W[i] @ H[i]), Wr @ Hr, atol=1e-4)
    # Warm start: continuing from (W, H) equals scikit-learn continuing from the same factors.
    W2, H2, it2 = nmf.nmf(V[0], W[0], H[0], 15, 2e-2)
    Wr, Hr, it_ref = _sk(
        V[0].astype(np.float64),
        np.asarray(W[0], np.float64),
        np.asarray(H[0], np.float64),
        15,
        2e-2,
    )
    assert int(it2) == it_ref
    np.testing.assert_allclose(np.asarray(W2 @ H2), Wr @ Hr, atol=1e-4)


def test_nmf_bad_shapes():
    with pytest.raises(ValueError, match="shapes do not chain"):
        nmf.nmf(np.ones((4, 5)), np.ones((3, 2)), np.ones((2, 5)), 10)
    with pytest.raises(ValueError, match="components"):
        nmf.nmf(np.ones((4, 5)), np.ones((4, 2)), np.ones((3, 5)), 10)


def test_nmf_emulated_float32_precision_matches_highest(rng):
    V = np.abs(rng.standard_normal((2, 40, 30))).astype(np.float32)
    W0 = np.abs(rng.standard_normal((2, 40, 5))).astype(np.float32)
    H0 = np.abs(rng.standard_normal((2, 5, 30))).astype(np.float32)
    ref = nmf.nmf(V, W0, H0, 15, 0.0)
    got = nmf.nmf(V, W0, H0, 15, 0.0, precision=nmf.matmul_precision("bf16x6"))
    for a, b in zip(got[:2], ref[:2], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-6)
    with pytest.raises(ValueError, match="precision"):
        nmf.matmul_precision("fp8")
