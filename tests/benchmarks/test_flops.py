"""benchmarks._flops: matmul FLOPs from the jaxpr equal XLA's count where XLA counts every op
(no loops), and multiply a scan's body by its length where XLA counts it once."""

import jax
import jax.numpy as jnp
import pytest

from benchmarks._flops import matmul_flops


def _xla_flops(fn, *args):
    return jax.jit(fn).lower(*args).compile().cost_analysis()["flops"]


def _layers(x, w):
    for i in range(w.shape[0]):
        x = jnp.tanh(jnp.einsum("bd,de->be", x, w[i]))
    return x


def test_loop_free_dots_and_convs_match_xla():
    x, w = jnp.ones((6, 32)), jnp.ones((3, 32, 32))
    assert matmul_flops(_layers, x, w).flops == 3 * 2 * 6 * 32 * 32
    # batched dot_general (a leading batch dim) and a VALID convolution: XLA counts the same
    a, b = jnp.ones((5, 4, 8)), jnp.ones((5, 8, 3))
    bmm = lambda a, b: jnp.einsum("bij,bjk->bik", a, b)
    img, k = jnp.ones((2, 12, 12, 3)), jnp.ones((3, 3, 3, 7))
    nhwc = dict(dimension_numbers=("NHWC", "HWIO", "NHWC"))
    convs = [  # the taps that fall on padding or between dilated inputs do not count
        lambda x, k: jax.lax.conv_general_dilated(x, k, (2, 2), "VALID", **nhwc),
        lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", **nhwc),
        lambda x, k: jax.lax.conv_general_dilated(
            x, k, (2, 1), ((2, 1), (0, 3)), lhs_dilation=(2, 1), rhs_dilation=(1, 2), **nhwc
        ),
    ]
    for fn, args in [(bmm, (a, b))] + [(c, (img, k)) for c in convs]:
        assert matmul_flops(fn, *args).flops == pytest.approx(_xla_flops(fn, *args))


def test_scan_counts_every_step_where_xla_counts_one():
    x, w = jnp.ones((6, 32)), jnp.ones((9, 32, 32))

    def scanned(x, w):
        return jax.lax.scan(lambda h, wi: (jnp.tanh(h @ wi), None), x, w)[0]

    unrolled = matmul_flops(_layers, x, w)
    got = matmul_flops(scanned, x, w)
    assert got == (unrolled.flops, 0) and got.flops == 9 * 2 * 6 * 32 * 32
    assert _xla_flops(scanned, x, w) < got.flops / 4  # XLA: the body once
    # gradients (forward + two matmuls per layer backward) and vmap are counted through
    loss = lambda w, x: jnp.sum(scanned(x, w))
    assert matmul_flops(jax.grad(loss), w, x).flops == 3 * got.flops
    seeds = matmul_flops(jax.vmap(scanned, in_axes=(None, 0)), x, jnp.stack([w, w]))
    assert seeds.flops == 2 * got.flops


def test_while_loops_of_unknown_trip_count_are_flagged_and_cond_takes_the_costliest():
    x, w = jnp.ones((4, 16)), jnp.ones((16, 16))

    def loop(x, w, n):
        return jax.lax.fori_loop(0, n, lambda i, h: h @ w, x)

    got = matmul_flops(loop, x, w, 5)
    assert got == (2 * 4 * 16 * 16, 1)

    def branch(p, x, w):
        return jax.lax.cond(p, lambda: (x @ w) @ w, lambda: x)

    assert matmul_flops(branch, True, x, w) == (2 * 2 * 4 * 16 * 16, 0)
