"""Matrix-multiply FLOPs of a JAX program counted from its jaxpr, loops included.

XLA's cost analysis counts the body of a ``while`` loop once, so a ``lax.scan`` over 18 layers
(the pi0-style backbone), a 100-step DDPM sampler or a 10-step Euler sampler reports a fraction
of the work the program does. :func:`matmul_flops` walks the program's jaxpr instead and
multiplies each ``scan`` body by its length. It counts the multiply-adds of ``dot_general`` and
``conv_general_dilated`` (2 FLOPs each; a convolution's taps that fall on padding are left out,
as XLA leaves them out), the work a GPU's tensor cores do and the figure MFU is
quoted in; elementwise work, reductions and the rest are left out. A ``while`` loop of unknown
trip count (``fori_loop`` with traced bounds) is counted once and reported in
``FlopCount.while_loops``; of a ``cond`` the costliest branch is counted.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
from jax.extend import core as jex_core


class FlopCount(NamedTuple):
    """``flops``: matmul and convolution FLOPs per call; ``while_loops``: loops of unknown trip
    count met (each counted once: ``flops`` is then a lower bound)."""

    flops: float
    while_loops: int


def _dot_flops(eqn) -> float:
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    ls, rs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
    batch = math.prod(ls[i] for i in lb)
    contract = math.prod(ls[i] for i in lc)
    lfree = math.prod(d for i, d in enumerate(ls) if i not in lc and i not in lb)
    rfree = math.prod(d for i, d in enumerate(rs) if i not in rc and i not in rb)
    return 2.0 * batch * contract * lfree * rfree


def _taps(n_out, n_in, k, stride, pad_lo, lhs_dil, rhs_dil) -> int:
    """(output position, kernel tap) pairs of one spatial dimension that read a real input
    element (not padding, not a hole of ``lhs_dil``ation)."""
    top = (n_in - 1) * lhs_dil
    count = 0
    for o in range(n_out):
        for t in range(k):
            p = o * stride + t * rhs_dil - pad_lo
            count += 0 <= p <= top and p % lhs_dil == 0
    return count


def _conv_flops(eqn) -> float:
    lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
    out = eqn.outvars[0].aval.shape
    dn, prm = eqn.params["dimension_numbers"], eqn.params
    n_sp = len(dn.lhs_spec) - 2
    lhs_dil = prm.get("lhs_dilation") or (1,) * n_sp
    rhs_dil = prm.get("rhs_dilation") or (1,) * n_sp
    taps = 1
    for i in range(n_sp):
        taps *= _taps(
            out[dn.out_spec[2 + i]],
            lhs[dn.lhs_spec[2 + i]],
            rhs[dn.rhs_spec[2 + i]],
            prm["window_strides"][i],
            prm["padding"][i][0],
            lhs_dil[i],
            rhs_dil[i],
        )
    # per output (batch, feature) pair: taps x the input features of its group
    return 2.0 * out[dn.out_spec[0]] * out[dn.out_spec[1]] * taps * rhs[dn.rhs_spec[1]]


def _sub_jaxprs(value: Any):
    """The jaxprs held by one equation parameter (a jaxpr, a closed jaxpr, or a tuple of them)."""
    if isinstance(value, jex_core.ClosedJaxpr):
        yield value.jaxpr
    elif isinstance(value, jex_core.Jaxpr):
        yield value
    elif isinstance(value, tuple | list):
        for v in value:
            yield from _sub_jaxprs(v)


def _count(jaxpr) -> tuple[float, int]:
    flops, loops = 0.0, 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            flops += _dot_flops(eqn)
        elif name == "conv_general_dilated":
            flops += _conv_flops(eqn)
        elif name == "scan":
            f, n = _count(eqn.params["jaxpr"].jaxpr)
            flops += eqn.params["length"] * f
            loops += n
        elif name == "while":
            for key in ("cond_jaxpr", "body_jaxpr"):
                f, n = _count(eqn.params[key].jaxpr)
                flops, loops = flops + f, loops + n
            loops += 1
        elif name == "cond":
            counts = [_count(b.jaxpr) for b in eqn.params["branches"]]
            flops += max(c[0] for c in counts)
            loops += max(c[1] for c in counts)
        else:  # pjit, remat, custom_jvp / custom_vjp calls, shard_map ...: their bodies once
            for value in eqn.params.values():
                for sub in _sub_jaxprs(value):
                    f, n = _count(sub)
                    flops, loops = flops + f, loops + n
    return flops, loops


def matmul_flops(fn: Callable, *args, **kwargs) -> FlopCount:
    """Matmul and convolution FLOPs of one call of ``fn(*args, **kwargs)``.

    ``fn`` is traced (not compiled, not run): ``args`` may be arrays or
    ``jax.ShapeDtypeStruct``\\ s; a jitted function is traced as it would run.
    """
    jitted = fn if hasattr(fn, "trace") else jax.jit(fn)
    jaxpr = jitted.trace(*args, **kwargs).jaxpr
    return FlopCount(*_count(jaxpr.jaxpr))
