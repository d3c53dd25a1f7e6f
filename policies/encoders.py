"""Per-modality encoders: ResNet-18 (any input channels, feature-map output), spatial softmax
keypoints, the keypoint encoder built from them (Diffusion Policy, VQ-BeT), 1x1-convolution
tokens with 2-D sinusoidal positions, and a torchvision-format weight loader.

All images are NHWC float arrays. Layers compute in a configurable ``dtype`` with float32
parameters. Norm types (``norm=``):

* ``"frozen_bn"``: BatchNorm with fixed statistics and affine (ACT, as torchvision's
  FrozenBatchNorm2d in DETR/LeRobot); stored as :class:`policies.base.Buffer` and *folded into the
  preceding convolution's kernel* (``W * s``, then ``+ b``), so it costs nothing at run time.
* ``"bn"``: trainable BatchNorm (``train=True`` uses batch statistics and updates the running
  ``nnx.BatchStat`` with momentum 0.1 as torch does).
* ``"group"``: GroupNorm with ``channels // 16`` groups (LeRobot's Diffusion replacement for BN).

Every convolution of the policies goes through :func:`conv2d` (the image encoders, pi0's patch
embedding) or :func:`conv1d` (Diffusion Policy's 1-D U-Net): XLA's convolution, or, inside
:func:`convolutions_as_matmuls`, the same product computed as patches times the flattened
kernel. The second is for a program vmapped over seeds with a kernel each: there XLA's
convolution becomes one grouped convolution of the seeds, the matmul form a batched matmul.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from policies.base import Buffer
from policies.layers import Linear, init_normal
from s2a2_jax.vocab import check_choice, unknown

NORMS = ("frozen_bn", "bn", "group")
_BN_EPS = 1e-5


_AS_MATMULS = contextvars.ContextVar("convolutions_as_matmuls", default=False)


@contextlib.contextmanager
def convolutions_as_matmuls(on: bool = True) -> Iterator[None]:
    """While active, functions *traced* compute :func:`conv2d` as patches times kernel.

    It changes what a trace contains, not a compiled program: wrap the traced function (the
    body of a ``jax.jit``), and give the two forms their own ``jax.jit`` objects.
    """
    token = _AS_MATMULS.set(bool(on))
    try:
        yield
    finally:
        _AS_MATMULS.reset(token)


def traced_as_matmuls(fn):
    """``fn`` traced inside :func:`convolutions_as_matmuls` (jit the result: the form is fixed
    when it is traced)."""

    def wrapped(*args, **kwargs):
        with convolutions_as_matmuls():
            return fn(*args, **kwargs)

    return wrapped


def conv2d(x: jax.Array, kernel: jax.Array, stride: int = 1, padding: int = 0) -> jax.Array:
    """NHWC x HWIO convolution, symmetric zero padding, as PyTorch's ``conv2d`` (cross-
    correlation): XLA's convolution, or inside :func:`convolutions_as_matmuls` the k x k
    shifted (strided) views of the padded image concatenated on the channel axis, times the
    kernel reshaped to ``(k * k * c_in, c_out)`` (the same sums in another order).

    Args:
        x: (B, H, W, c_in).
        kernel: (k, k, c_in, c_out), square.
        stride, padding: as PyTorch's (one value for both axes).

    Returns:
        (B, (H + 2 padding - k) // stride + 1, ..., c_out), in the inputs' dtype.
    """
    if not _AS_MATMULS.get():
        return jax.lax.conv_general_dilated(
            x,
            kernel,
            window_strides=(stride, stride),
            padding=((padding, padding), (padding, padding)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
    k, _, c_in, c_out = kernel.shape
    if padding:
        x = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    h = (x.shape[1] - k) // stride + 1
    w = (x.shape[2] - k) // stride + 1
    views = [
        x[:, i : i + stride * (h - 1) + 1 : stride, j : j + stride * (w - 1) + 1 : stride, :]
        for i in range(k)
        for j in range(k)
    ]
    patches = views[0] if len(views) == 1 else jnp.concatenate(views, axis=-1)
    return patches @ kernel.reshape(k * k * c_in, c_out)


def conv1d(
    x: jax.Array, kernel: jax.Array, stride: int = 1, padding: int = 0, lhs_dilation: int = 1
) -> jax.Array:
    """NWC x WIO 1-D convolution (cross-correlation), symmetric zero padding, the input dilated
    by ``lhs_dilation`` (``lhs_dilation - 1`` zeros between its steps: a transposed convolution):
    XLA's convolution, or inside :func:`convolutions_as_matmuls` the k shifted (strided) views of
    the dilated, padded sequence concatenated on the channel axis, times the kernel reshaped to
    ``(k * c_in, c_out)``, as :func:`conv2d` does.

    Args:
        x: (B, T, c_in).
        kernel: (k, c_in, c_out).
        stride, padding, lhs_dilation: as ``jax.lax.conv_general_dilated``'s (one axis).

    Returns:
        (B, ((T - 1) * lhs_dilation + 1 + 2 padding - k) // stride + 1, c_out).
    """
    if not _AS_MATMULS.get():
        return jax.lax.conv_general_dilated(
            x,
            kernel,
            window_strides=(stride,),
            padding=((padding, padding),),
            lhs_dilation=(lhs_dilation,),
            dimension_numbers=("NWC", "WIO", "NWC"),
        )
    k, c_in, c_out = kernel.shape
    if lhs_dilation > 1:
        t = x.shape[1]
        x = (
            jnp.zeros((x.shape[0], (t - 1) * lhs_dilation + 1, c_in), x.dtype)
            .at[:, ::lhs_dilation]
            .set(x)
        )
    if padding:
        x = jnp.pad(x, ((0, 0), (padding, padding), (0, 0)))
    n = (x.shape[1] - k) // stride + 1
    views = [x[:, i : i + stride * (n - 1) + 1 : stride, :] for i in range(k)]
    patches = views[0] if k == 1 else jnp.concatenate(views, axis=-1)
    return patches @ kernel.reshape(k * c_in, c_out)


def _kaiming_fan_out(key, shape):
    """torchvision's conv init: kaiming normal, fan_out, relu gain (HWIO kernel)."""
    kh, kw, _, cout = shape
    return init_normal(key, shape, math.sqrt(2.0 / (kh * kw * cout)))


class Conv2d(nnx.Module):
    """NHWC 2-D convolution with explicit symmetric padding (matches PyTorch at any stride).

    Kernel is HWIO ``(k, k, c_in, c_out)``.
    """

    def __init__(self, c_in, c_out, k, stride=1, padding=0, *, bias=False, rngs, dtype=None):
        self.kernel = nnx.Param(_kaiming_fan_out(rngs.params(), (k, k, c_in, c_out)))
        self.bias = nnx.Param(jnp.zeros((c_out,), jnp.float32)) if bias else None
        self.stride = stride
        self.padding = padding
        self.dtype = dtype or jnp.float32

    def apply(self, x, kernel, bias=None):
        """Convolution with a given (possibly BN-folded) kernel and bias."""
        y = conv2d(x.astype(self.dtype), kernel.astype(self.dtype), self.stride, self.padding)
        if bias is not None:
            y = y + bias.astype(self.dtype)
        return y

    def __call__(self, x):
        return self.apply(x, self.kernel[...], None if self.bias is None else self.bias[...])


class FrozenBatchNorm(nnx.Module):
    """BatchNorm with fixed scale, shift and statistics (all :class:`Buffer`)."""

    def __init__(self, c):
        self.scale = Buffer(jnp.ones((c,), jnp.float32))
        self.bias = Buffer(jnp.zeros((c,), jnp.float32))
        self.mean = Buffer(jnp.zeros((c,), jnp.float32))
        self.var = Buffer(jnp.ones((c,), jnp.float32))

    def folded(self):
        """``(s, b)`` with ``bn(x) = s * x + b`` per channel."""
        s = self.scale[...] * jax.lax.rsqrt(self.var[...] + _BN_EPS)
        return s, self.bias[...] - self.mean[...] * s

    def __call__(self, x, train=False):
        s, b = self.folded()
        return x * s.astype(x.dtype) + b.astype(x.dtype)


class BatchNorm(nnx.Module):
    """Trainable BatchNorm over the last axis (torch semantics: momentum 0.1, eps 1e-5, running
    variance updated with the unbiased batch variance)."""

    def __init__(self, c, momentum=0.1):
        self.scale = nnx.Param(jnp.ones((c,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((c,), jnp.float32))
        self.mean = nnx.BatchStat(jnp.zeros((c,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((c,), jnp.float32))
        self.momentum = momentum

    def __call__(self, x, train=False):
        if train:
            xf = x.astype(jnp.float32)
            axes = tuple(range(x.ndim - 1))
            mean = xf.mean(axes)
            var = jnp.square(xf - mean).mean(axes)
            n = math.prod(x.shape[:-1])
            m = self.momentum
            self.mean[...] = (1 - m) * self.mean[...] + m * jax.lax.stop_gradient(mean)
            unbiased = var * n / max(n - 1, 1)
            self.var[...] = (1 - m) * self.var[...] + m * jax.lax.stop_gradient(unbiased)
        else:
            mean, var = self.mean[...], self.var[...]
        s = self.scale[...] * jax.lax.rsqrt(var + _BN_EPS)
        b = self.bias[...] - mean * s
        return x * s.astype(x.dtype) + b.astype(x.dtype)


class GroupNorm(nnx.Module):
    """GroupNorm over the last (channel) axis, statistics in float32."""

    def __init__(self, c, groups, eps=1e-5):
        if c % groups:
            raise ValueError(f"GroupNorm: channels {c} not divisible by groups {groups}")
        self.scale = nnx.Param(jnp.ones((c,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((c,), jnp.float32))
        self.groups = groups
        self.eps = eps

    def __call__(self, x, train=False):
        shape = x.shape
        xg = x.astype(jnp.float32).reshape(*shape[:-1], self.groups, shape[-1] // self.groups)
        axes = tuple(range(1, xg.ndim - 2)) + (xg.ndim - 1,)
        mean = xg.mean(axes, keepdims=True)
        var = jnp.square(xg - mean).mean(axes, keepdims=True)
        y = ((xg - mean) * jax.lax.rsqrt(var + self.eps)).reshape(shape)
        return (y * self.scale[...] + self.bias[...]).astype(x.dtype)


def make_norm(norm: str, c: int):
    """A norm layer of type ``norm`` for ``c`` channels."""
    if norm == "frozen_bn":
        return FrozenBatchNorm(c)
    if norm == "bn":
        return BatchNorm(c)
    if norm == "group":
        return GroupNorm(c, max(1, c // 16))
    raise unknown("norm", norm, NORMS)


class ConvNorm(nnx.Module):
    """Conv (no bias) followed by a norm; a frozen BN is folded into the kernel."""

    def __init__(self, c_in, c_out, k, stride, padding, norm, *, rngs, dtype):
        self.conv = Conv2d(c_in, c_out, k, stride, padding, rngs=rngs, dtype=dtype)
        self.bn = make_norm(norm, c_out)

    def __call__(self, x, train=False):
        if isinstance(self.bn, FrozenBatchNorm):
            s, b = self.bn.folded()
            return self.conv.apply(x, self.conv.kernel[...] * s, b)
        return self.bn(self.conv(x), train)


class BasicBlock(nnx.Module):
    """torchvision BasicBlock: conv3x3-norm-relu-conv3x3-norm + (downsampled) identity, relu."""

    def __init__(self, c_in, c_out, stride, norm, *, rngs, dtype):
        self.c1 = ConvNorm(c_in, c_out, 3, stride, 1, norm, rngs=rngs, dtype=dtype)
        self.c2 = ConvNorm(c_out, c_out, 3, 1, 1, norm, rngs=rngs, dtype=dtype)
        if stride != 1 or c_in != c_out:
            self.down = ConvNorm(c_in, c_out, 1, stride, 0, norm, rngs=rngs, dtype=dtype)
        else:
            self.down = None

    def __call__(self, x, train=False):
        y = jax.nn.relu(self.c1(x, train))
        y = self.c2(y, train)
        idn = x if self.down is None else self.down(x, train)
        return jax.nn.relu(y + idn)


def max_pool_3x3_s2(x):
    """PyTorch MaxPool2d(3, stride=2, padding=1) on NHWC (padding with -inf)."""
    return jax.lax.reduce_window(
        x,
        -jnp.inf,
        jax.lax.max,
        (1, 3, 3, 1),
        (1, 2, 2, 1),
        ((0, 0), (1, 1), (1, 1), (0, 0)),
    )


class ResNet18(nnx.Module):
    """ResNet-18 trunk (no avgpool / fc) with ``in_channels`` inputs.

    ``__call__(x (B, H, W, in_channels), train=False) -> (B, ceil(H/32), ceil(W/32), 8 * width)``.
    Parameter count without ``fc``: 11,176,512 for 3 input channels and ``width=64`` (conv + norm
    affines). ``width`` (stem channels, torchvision: 64) scales every stage (w, 2w, 4w, 8w); small
    widths are for tests and CPU presets.
    """

    stride = 32

    def __init__(
        self, in_channels=3, norm="frozen_bn", *, rngs: nnx.Rngs, dtype=jnp.float32, width=64
    ):
        check_choice("norm", norm, NORMS)
        if in_channels < 1:
            raise ValueError(f"in_channels must be >= 1, got {in_channels}")
        self.in_channels = in_channels
        self.norm = norm
        self.out_channels = 8 * width
        self.stem = ConvNorm(in_channels, width, 7, 2, 3, norm, rngs=rngs, dtype=dtype)
        blocks = []
        c_in = width
        for i, c in enumerate((width, 2 * width, 4 * width, 8 * width)):
            stride = 1 if i == 0 else 2
            blocks.append(BasicBlock(c_in, c, stride, norm, rngs=rngs, dtype=dtype))
            blocks.append(BasicBlock(c, c, 1, norm, rngs=rngs, dtype=dtype))
            c_in = c
        self.blocks = nnx.List(blocks)

    def __call__(self, x, train=False):
        if x.shape[-1] != self.in_channels:
            raise ValueError(
                f"ResNet18 expects {self.in_channels} input channels (NHWC), got shape {x.shape}"
            )
        x = jax.nn.relu(self.stem(x, train))
        x = max_pool_3x3_s2(x)
        for blk in self.blocks:
            x = blk(x, train)
        return x


# --------------------------------------------------------------------------------------------
# torchvision-format weights
# --------------------------------------------------------------------------------------------


def _torch_names(model: ResNet18):
    """Yields ``(torch prefix, ConvNorm)`` pairs in torchvision's naming."""
    yield "conv1", "bn1", model.stem
    for i, blk in enumerate(model.blocks):
        pre = f"layer{i // 2 + 1}.{i % 2}"
        yield f"{pre}.conv1", f"{pre}.bn1", blk.c1
        yield f"{pre}.conv2", f"{pre}.bn2", blk.c2
        if blk.down is not None:
            yield f"{pre}.downsample.0", f"{pre}.downsample.1", blk.down


class WeightsNotFoundError(FileNotFoundError, ValueError):
    """A weights file that does not exist (a ``FileNotFoundError`` and a ``ValueError``, so
    callers reporting bad input in one line catch it with the others)."""


#: File suffixes :func:`load_state_dict` reads.
WEIGHT_SUFFIXES = (".pth", ".pt", ".npz", ".safetensors")


def load_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Reads a torchvision state dict: ``.pth`` / ``.pt`` (``torch.save`` of the state dict,
    read with torch, tensors only), ``.npz`` or ``.safetensors`` (no torch needed). A
    checkpoint holding the state dict under ``"state_dict"`` or ``"model"`` is unwrapped.

    Raises:
        WeightsNotFoundError: no file at ``path``.
        ValueError: another suffix, or a file that holds no mapping of names to arrays.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsNotFoundError(
            f"weights file {str(path)!r} does not exist (expected a torchvision ResNet-18 "
            f"state dict: {', '.join(WEIGHT_SUFFIXES)})"
        )
    if path.suffix in (".pth", ".pt"):
        try:
            import torch
        except ImportError:
            raise ValueError(
                f"weights file {str(path)!r}: reading .pth needs torch; convert it once with "
                "np.savez(f, **{k: v.numpy() for k, v in torch.load(p).items()})"
            ) from None
        sd = torch.load(path, map_location="cpu", weights_only=True)
        for wrapper in ("state_dict", "model"):
            if isinstance(sd, dict) and isinstance(sd.get(wrapper), dict):
                sd = sd[wrapper]
        if not isinstance(sd, dict):
            raise ValueError(
                f"weights file {str(path)!r} holds a {type(sd).__name__}, not a state dict"
            )
        return {k: v.detach().cpu().numpy() for k, v in sd.items() if hasattr(v, "detach")}
    if path.suffix == ".npz":
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    if path.suffix == ".safetensors":
        from safetensors.numpy import load_file

        return load_file(str(path))
    raise ValueError(f"weights file {str(path)!r}: expected one of {', '.join(WEIGHT_SUFFIXES)}")


def torchvision_state_dict(model: ResNet18) -> dict[str, np.ndarray]:
    """``model``'s weights in torchvision's ResNet-18 naming and layout (OIHW kernels; norm
    ``weight`` / ``bias`` and, for BatchNorm, ``running_mean`` / ``running_var``): what
    :func:`load_torchvision_resnet18` reads back (no ``fc.*``)."""
    out: dict[str, np.ndarray] = {}
    for conv_name, bn_name, cn in _torch_names(model):
        out[f"{conv_name}.weight"] = np.asarray(cn.conv.kernel[...]).transpose(3, 2, 0, 1)
        fields = {"weight": "scale", "bias": "bias"}
        if not isinstance(cn.bn, GroupNorm):
            fields.update({"running_mean": "mean", "running_var": "var"})
        for tk, attr in fields.items():
            out[f"{bn_name}.{tk}"] = np.asarray(getattr(cn.bn, attr)[...])
    return out


def load_torchvision_resnet18(
    model: ResNet18, state_dict: Mapping[str, Any] | str | Path, strict: bool = True
) -> ResNet18:
    """Copies torchvision ResNet-18 weights into ``model`` in place (``fc.*`` is ignored).

    Conv kernels OIHW -> HWIO (transpose (2, 3, 1, 0)). With ``in_channels != 3`` the stem
    kernel is not loaded (it keeps its random init) unless the file's stem matches.

    Args:
        model: the ResNet18 to fill.
        state_dict: ``{name: array}`` (numpy or anything np.asarray accepts) or a file path
            (:func:`load_state_dict`).
        strict: raise on missing keys (otherwise they are skipped).

    Returns:
        ``model``.

    Raises:
        WeightsNotFoundError: a path that does not exist.
        ValueError: keys missing (all of them named, with the ones found instead) or a kernel
            of another shape (another ``width``).
    """
    where = ""
    if isinstance(state_dict, str | Path):
        where = f"{str(state_dict)!r}: "
        state_dict = load_state_dict(state_dict)
    sd = {k: np.asarray(v, np.float32) for k, v in state_dict.items()}
    names = list(_torch_names(model))
    if strict:
        want = []
        for conv_name, bn_name, cn in names:
            want.append(f"{conv_name}.weight")
            want += [f"{bn_name}.weight", f"{bn_name}.bias"]
            if not isinstance(cn.bn, GroupNorm):
                want += [f"{bn_name}.running_mean", f"{bn_name}.running_var"]
        missing = [k for k in want if k not in sd]
        if missing:
            extra = sorted(k for k in sd if k not in want and not k.startswith("fc."))
            raise ValueError(
                f"{where}not a torchvision ResNet-18 state dict: {len(missing)} of {len(want)} "
                f"keys missing ({', '.join(missing[:4])}{', ...' if len(missing) > 4 else ''})"
                + (
                    f"; it holds {', '.join(extra[:4])}{', ...' if len(extra) > 4 else ''}"
                    if extra
                    else ""
                )
            )

    def get(k):
        return sd.get(k)

    for conv_name, bn_name, cn in names:
        w = get(f"{conv_name}.weight")
        if w is not None:
            w = w.transpose(2, 3, 1, 0)
            if w.shape != cn.conv.kernel[...].shape:
                if (
                    conv_name == "conv1"
                    and w.shape[:2] == cn.conv.kernel[...].shape[:2]
                    and (w.shape[3] == cn.conv.kernel[...].shape[3])
                ):
                    w = None  # different in_channels: keep the random stem
                else:
                    raise ValueError(
                        f"{where}{conv_name}.weight has HWIO shape {w.shape}, the model expects "
                        f"{cn.conv.kernel[...].shape} (a ResNet-18 of another width?)"
                    )
            if w is not None:
                cn.conv.kernel[...] = jnp.asarray(w)
        fields = {"weight": "scale", "bias": "bias"}
        if not isinstance(cn.bn, GroupNorm):
            fields.update({"running_mean": "mean", "running_var": "var"})
        for tk, attr in fields.items():
            v = get(f"{bn_name}.{tk}")
            if v is not None:
                getattr(cn.bn, attr)[...] = jnp.asarray(v)
    return model


# --------------------------------------------------------------------------------------------
# Feature-map heads
# --------------------------------------------------------------------------------------------


class SpatialSoftmax(nnx.Module):
    """Keypoints from a feature map (Levine et al.; LeRobot's Diffusion/VQ-BeT head).

    A 1x1 conv maps C channels to ``num_kp`` maps; each map is softmaxed over its H*W locations and
    the expected (x, y) position on a [-1, 1] grid is returned.

    ``__call__(x (B, H, W, C)) -> (B, num_kp, 2)`` with (x, y) order.
    """

    def __init__(self, c_in, num_kp=32, *, rngs, dtype=jnp.float32):
        self.proj = Conv2d(c_in, num_kp, 1, bias=True, rngs=rngs, dtype=dtype)
        self.num_kp = num_kp

    def __call__(self, x):
        b, h, w, _ = x.shape
        logits = self.proj(x).astype(jnp.float32).reshape(b, h * w, self.num_kp)
        p = jax.nn.softmax(logits, axis=1)
        gx, gy = jnp.meshgrid(jnp.linspace(-1, 1, w), jnp.linspace(-1, 1, h))
        grid = jnp.stack([gx.ravel(), gy.ravel()], axis=-1)  # (H*W, 2)
        return jnp.einsum("bnk,nc->bkc", p, grid)


def sinusoidal_2d(h: int, w: int, dim: int, temperature: float = 10_000.0) -> jax.Array:
    """DETR/ACT 2-D sinusoidal positions, ``(h * w, dim)`` in row-major (y, x) order.

    The first ``dim/2`` features encode y, the rest x; positions 1..n are normalized to
    ``(0, 2 pi]`` and each half interleaves sin (even) and cos (odd) features.
    """
    if dim % 4:
        raise ValueError(f"sinusoidal_2d needs dim divisible by 4, got {dim}")
    half = dim // 2
    y = jnp.arange(1, h + 1, dtype=jnp.float32) / (h + 1e-6) * 2 * jnp.pi
    x = jnp.arange(1, w + 1, dtype=jnp.float32) / (w + 1e-6) * 2 * jnp.pi
    inv = temperature ** (2 * (jnp.arange(half) // 2) / half)

    def enc(p):  # (n,) -> (n, half)
        a = p[:, None] / inv
        return jnp.where(jnp.arange(half) % 2 == 0, jnp.sin(a), jnp.cos(a))

    ey = jnp.broadcast_to(enc(y)[:, None, :], (h, w, half))
    ex = jnp.broadcast_to(enc(x)[None, :, :], (h, w, half))
    return jnp.concatenate([ey, ex], axis=-1).reshape(h * w, dim)


def sinusoidal_1d(n: int, dim: int) -> jax.Array:
    """Fixed 1-D sinusoidal positions ``(n, dim)`` (Attention Is All You Need)."""
    pos = jnp.arange(n, dtype=jnp.float32)[:, None]
    i = jnp.arange(dim)
    angle = pos / (10_000.0 ** (2 * (i // 2) / dim))
    return jnp.where(i % 2 == 0, jnp.sin(angle), jnp.cos(angle))


class ConvTokens(nnx.Module):
    """1x1 convolution from a feature map to a token sequence plus its 2-D positions.

    ``__call__(x (B, h, w, C)) -> (tokens (B, h*w, dim), positions (h*w, dim))``.
    """

    def __init__(self, c_in, dim, *, rngs, dtype=jnp.float32):
        self.proj = Conv2d(c_in, dim, 1, bias=True, rngs=rngs, dtype=dtype)
        self.dim = dim

    def __call__(self, x):
        b, h, w, _ = x.shape
        tok = self.proj(x).reshape(b, h * w, self.dim)
        return tok, sinusoidal_2d(h, w, self.dim)


class KeypointEncoder(nnx.Module):
    """[Resize] -> ResNet-18 -> spatial softmax -> flatten -> Linear(2K, 2K) -> ReLU (LeRobot's
    Diffusion Policy / VQ-BeT image encoder).

    ``__call__(x (N, H, W, c_in), train) -> (N, 2 * n_keypoints)``. With ``resize_hw`` set,
    inputs of another size are first resized bilinearly (``jax.image.resize``) to it.
    """

    def __init__(
        self,
        c_in: int,
        *,
        norm: str,
        width: int,
        n_keypoints: int,
        resize_hw: tuple[int, int] | None = None,
        dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.trunk = ResNet18(c_in, norm, rngs=rngs, dtype=dtype, width=width)
        self.keypoints = SpatialSoftmax(
            self.trunk.out_channels, n_keypoints, rngs=rngs, dtype=dtype
        )
        self.out = Linear(2 * n_keypoints, 2 * n_keypoints, rngs=rngs, dtype=dtype)
        self.resize_hw = None if resize_hw is None else tuple(resize_hw)

    def __call__(self, x, train: bool = False):
        if self.resize_hw is not None and tuple(x.shape[1:3]) != self.resize_hw:
            x = jax.image.resize(x, (x.shape[0], *self.resize_hw, x.shape[3]), "bilinear")
        kp = self.keypoints(self.trunk(x, train))
        return jax.nn.relu(self.out(kp.reshape(kp.shape[0], -1)))


# --------------------------------------------------------------------------------------------
# Observation -> encoder inputs
# --------------------------------------------------------------------------------------------


#: Observation keys that are images (each gets an image encoder).
VISUAL_KEYS = ("rgb", "spatial_map", "spectrogram")


def modality_channels(key: str, n_map_channels: int = 4) -> int:
    """Encoder input channels for a visual obs key."""
    return {"rgb": 3, "spatial_map": n_map_channels, "spectrogram": 1}[key]


def as_images(key: str, x: jax.Array) -> jax.Array:
    """Reshapes an observation to a stack of NHWC images.

    Args:
        key: ``rgb`` (B, T, n_cams, H, W, 3), ``spatial_map`` (B, T, H, W, N) or
            ``spectrogram`` (B, T, H, W).

    Returns:
        (B, T, V, H, W, C) with V = n_cams for rgb and 1 otherwise.
    """
    if key == "rgb":
        return x
    if key == "spatial_map":
        return x[:, :, None]
    if key == "spectrogram":
        return x[:, :, None, :, :, None]
    raise unknown("visual obs key", key, VISUAL_KEYS)
