"""ResNet-18 vs a PyTorch ResNet-18 built here from torch.nn layers (no torchvision, no download),
spatial softmax and positional encodings vs numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from policies import encoders as E
from policies.base import Buffer, count_params

torch = pytest.importorskip("torch")
nn = torch.nn


class TorchBlock(nn.Module):
    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.downsample is None else self.downsample(x)))


class TorchResNet18(nn.Module):
    """torchvision's resnet18 layout and parameter names, trunk only (no avgpool / fc)."""

    def __init__(self, c_in=3):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c = 64
        for i, w in enumerate((64, 128, 256, 512)):
            s = 1 if i == 0 else 2
            setattr(self, f"layer{i + 1}", nn.Sequential(TorchBlock(c, w, s), TorchBlock(w, w, 1)))
            c = w

    def forward(self, x):
        x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
        return x


@pytest.fixture(scope="module")
def torch_net():
    torch.manual_seed(0)
    net = TorchResNet18()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):  # non-trivial statistics and affines
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    return net.eval()


def _state_dict(net):
    sd = {k: v.detach().numpy() for k, v in net.state_dict().items()}
    sd["fc.weight"] = np.zeros((1000, 512), np.float32)  # torchvision files carry fc: ignored
    sd["fc.bias"] = np.zeros((1000,), np.float32)
    return sd


def test_param_count_matches_torchvision(torch_net):
    n_torch = sum(p.numel() for p in torch_net.parameters())
    assert n_torch == 11_176_512  # torchvision resnet18: 11,689,512 minus fc (513,000)
    m = E.ResNet18(3, "bn", rngs=nnx.Rngs(0))
    assert count_params(nnx.state(m, nnx.Param)) == n_torch
    frozen = E.ResNet18(3, "frozen_bn", rngs=nnx.Rngs(0))
    n_conv = sum(p.numel() for k, p in torch_net.named_parameters() if p.ndim == 4)
    assert count_params(nnx.state(frozen, nnx.Param)) == n_conv


@pytest.mark.parametrize("norm", ["frozen_bn", "bn"])
def test_torchvision_weights_reproduce_features(torch_net, norm, tmp_path):
    x = np.random.default_rng(1).normal(size=(2, 3, 72, 56)).astype(np.float32)
    with torch.no_grad():
        ref = torch_net(torch.from_numpy(x)).numpy().transpose(0, 2, 3, 1)
    m = E.ResNet18(3, norm, rngs=nnx.Rngs(0))
    path = tmp_path / "resnet18.npz"
    np.savez(path, **_state_dict(torch_net))
    E.load_torchvision_resnet18(m, path)
    out = np.asarray(
        jax.jit(lambda m, x: m(x, train=False))(m, jnp.asarray(x.transpose(0, 2, 3, 1)))
    )
    assert out.shape == ref.shape == (2, 3, 2, 512)
    assert np.abs(ref).max() > 0.1  # a real comparison, not of zeros
    np.testing.assert_allclose(out, ref, atol=1e-4, rtol=0)

    # The convolutions as patches times kernel (E.conv2d's other form), traced in a jit of
    # their own: the same features.
    def as_matmuls(m, x):
        with E.convolutions_as_matmuls():
            return m(x, train=False)

    lowered = jax.jit(as_matmuls).lower(m, jnp.asarray(x.transpose(0, 2, 3, 1)))
    assert "convolution" not in lowered.as_text()
    out = np.asarray(lowered.compile()(m, jnp.asarray(x.transpose(0, 2, 3, 1))))
    np.testing.assert_allclose(out, ref, atol=1e-4, rtol=0)


def test_missing_key_and_other_in_channels(torch_net):
    sd = _state_dict(torch_net)
    m = E.ResNet18(3, "frozen_bn", rngs=nnx.Rngs(0))
    broken = {k: v for k, v in sd.items() if k != "layer3.1.bn2.running_var"}
    with pytest.raises(ValueError, match="layer3.1.bn2.running_var"):
        E.load_torchvision_resnet18(m, broken)
    m4 = E.ResNet18(4, "frozen_bn", rngs=nnx.Rngs(0))
    stem = np.asarray(m4.stem.conv.kernel[...]).copy()
    E.load_torchvision_resnet18(m4, sd)  # 4-channel stem keeps its init, the rest loads
    np.testing.assert_array_equal(np.asarray(m4.stem.conv.kernel[...]), stem)
    np.testing.assert_allclose(
        np.asarray(m4.blocks[7].c2.bn.var[...]), sd["layer4.1.bn2.running_var"]
    )
    assert isinstance(m4.blocks[7].c2.bn.var, Buffer)
    with pytest.raises(ValueError, match="does not exist"):
        E.load_torchvision_resnet18(m4, "/nonexistent/weights.npz")


def test_trainable_bn_updates_running_stats_like_torch():
    rng = np.random.default_rng(2)
    x = rng.normal(1.0, 2.0, size=(4, 5, 6, 8)).astype(np.float32)
    bn = E.BatchNorm(8)
    y = bn(jnp.asarray(x), train=True)
    tb = nn.BatchNorm2d(8).train()
    ty = tb(torch.from_numpy(x.transpose(0, 3, 1, 2))).detach().numpy().transpose(0, 2, 3, 1)
    np.testing.assert_allclose(np.asarray(y), ty, atol=1e-5)
    np.testing.assert_allclose(np.asarray(bn.mean[...]), tb.running_mean.numpy(), atol=1e-6)
    np.testing.assert_allclose(np.asarray(bn.var[...]), tb.running_var.numpy(), atol=1e-5)


def test_group_norm_matches_torch():
    x = np.random.default_rng(3).normal(size=(2, 5, 7, 32)).astype(np.float32)
    gn = E.GroupNorm(32, 2)
    ref = nn.GroupNorm(2, 32)(torch.from_numpy(x.transpose(0, 3, 1, 2))).detach().numpy()
    np.testing.assert_allclose(np.asarray(gn(jnp.asarray(x))), ref.transpose(0, 2, 3, 1), atol=1e-5)


def test_spatial_softmax_finds_peaks():
    h, w, k = 5, 7, 3
    ss = E.SpatialSoftmax(k, k, rngs=nnx.Rngs(0))
    ss.proj.kernel[...] = jnp.eye(k)[None, None]
    ss.proj.bias[...] = jnp.zeros(k)
    feat = np.zeros((1, h, w, k), np.float32)
    peaks = [(0, 0), (4, 6), (2, 3)]
    for c, (i, j) in enumerate(peaks):
        feat[0, i, j, c] = 50.0
    kp = np.asarray(ss(jnp.asarray(feat)))[0]
    want = [(np.linspace(-1, 1, w)[j], np.linspace(-1, 1, h)[i]) for i, j in peaks]
    np.testing.assert_allclose(kp, want, atol=1e-4)
    # uniform map -> centre
    kp0 = np.asarray(ss(jnp.zeros((1, h, w, k))))
    np.testing.assert_allclose(kp0, 0.0, atol=1e-6)


def test_conv_tokens_and_2d_positions():
    h, w, d = 3, 4, 16
    pos = np.asarray(E.sinusoidal_2d(h, w, d)).reshape(h, w, d)
    # first half depends only on the row, second only on the column; all positions distinct
    assert np.allclose(pos[:, :1, : d // 2], pos[:, :, : d // 2])
    assert np.allclose(pos[:1, :, d // 2 :], pos[:, :, d // 2 :])
    flat = pos.reshape(h * w, d)
    dist = np.linalg.norm(flat[:, None] - flat[None], axis=-1)
    assert dist[~np.eye(h * w, dtype=bool)].min() > 1e-3
    y = (np.arange(1, h + 1) / h * 2 * np.pi)[:, None] / 10_000 ** (
        2 * (np.arange(d // 2) // 2) / (d // 2)
    )
    ref_y = np.where(np.arange(d // 2) % 2 == 0, np.sin(y), np.cos(y))
    np.testing.assert_allclose(pos[:, 0, : d // 2], ref_y, atol=1e-5)
    ct = E.ConvTokens(8, d, rngs=nnx.Rngs(0))
    tok, p = ct(jnp.ones((2, h, w, 8)))
    assert tok.shape == (2, h * w, d) and p.shape == (h * w, d)


def test_keypoint_encoder_resizes_then_encodes():
    """The shared Diffusion / VQ-BeT encoder: resize (only when the size differs), ResNet trunk,
    keypoints in [-1, 1], ReLU'd Linear; equal to its parts applied by hand."""
    enc = E.KeypointEncoder(
        3, norm="group", width=4, n_keypoints=5, resize_hw=(64, 64), rngs=nnx.Rngs(0)
    )
    x = jax.random.uniform(jax.random.key(1), (2, 48, 40, 3))
    out = np.asarray(enc(x))
    assert out.shape == (2, 10) and out.min() >= 0.0
    big = jax.image.resize(x, (2, 64, 64, 3), "bilinear")
    kp = enc.keypoints(enc.trunk(big))
    assert np.abs(np.asarray(kp)).max() <= 1.0
    want = jax.nn.relu(enc.out(kp.reshape(2, -1)))
    np.testing.assert_allclose(out, np.asarray(want), atol=1e-6)
    np.testing.assert_allclose(np.asarray(enc(big)), out, atol=1e-6)  # already at resize_hw


def _conv1d_oracle(x, w, stride, padding, dilation):
    """The definition, in numpy loops: dilate the input, pad it, correlate with the kernel."""
    b, t, c_in = x.shape
    k, _, c_out = w.shape
    xd = np.zeros((b, (t - 1) * dilation + 1, c_in), x.dtype)
    xd[:, ::dilation] = x
    xp = np.pad(xd, ((0, 0), (padding, padding), (0, 0)))
    n = (xp.shape[1] - k) // stride + 1
    out = np.zeros((b, n, c_out))
    for i in range(n):
        window = xp[:, i * stride : i * stride + k, :]  # (b, k, c_in)
        out[:, i] = np.einsum("bkc,kcd->bd", window, w)
    return out


@pytest.mark.parametrize(
    ("k", "stride", "padding", "dilation"), [(5, 1, 2, 1), (3, 2, 1, 1), (4, 1, 2, 2), (1, 1, 0, 1)]
)
def test_conv1d_both_forms_match_the_definition(k, stride, padding, dilation):
    rng = np.random.default_rng(k + stride + dilation)
    x = rng.normal(size=(2, 9, 3)).astype(np.float32)
    w = rng.normal(size=(k, 3, 4)).astype(np.float32)
    ref = _conv1d_oracle(x, w, stride, padding, dilation)
    conv = jax.jit(lambda x, w: E.conv1d(x, w, stride, padding, dilation))
    np.testing.assert_allclose(conv(x, w), ref, atol=1e-5)
    lowered = jax.jit(E.traced_as_matmuls(lambda x, w: E.conv1d(x, w, stride, padding, dilation)))
    lowered = lowered.lower(x, w)
    assert "convolution" not in lowered.as_text()
    np.testing.assert_allclose(lowered.compile()(x, w), ref, atol=1e-5)


def _two_seeds(make, *inputs):
    """``make(rngs)``'s module of two seeds applied to ``inputs``, vmapped over the seeds,
    lowered plainly and under ``convolutions_as_matmuls``: ``(plain, matmuls, params)``."""
    graph = {}

    def init(key):
        graph["def"], params = nnx.split(make(nnx.Rngs(key)))
        return params

    params = jax.vmap(init)(jax.random.split(jax.random.key(0), 2))
    one = lambda p: nnx.merge(graph["def"], p)(*inputs)
    plain = jax.jit(jax.vmap(one)).lower(params)
    matmuls = jax.jit(E.traced_as_matmuls(jax.vmap(one))).lower(params)
    return plain, matmuls, params


@pytest.mark.parametrize("module", ["unet1d", "vit"])
def test_diffusion_unet_and_pi0_vit_of_two_seeds_have_no_convolution_under_matmuls(module):
    """Diffusion Policy's 1-D U-Net (strided and transposed convolutions) and pi0's patch
    embedding, vmapped over two seeds' parameters as the trainer vmaps its seeds: convolutions
    (grouped, ``feature_group_count = 2``, in the U-Net) in the plain form, none under
    ``convolutions_as_matmuls`` (the trainer's default), the same outputs."""
    rng = np.random.default_rng(3)
    if module == "unet1d":
        from policies.diffusion import UNet1d

        make = lambda rngs: UNet1d(2, 6, (8, 16), 5, 4, 8, True, rngs=rngs, dtype=jnp.float32)
        inputs = (rng.normal(size=(3, 8, 2)), np.array([1, 5, 9]), rng.normal(size=(3, 6)))
    else:
        from policies.pi0_blocks import ViT

        make = lambda rngs: ViT((8, 12), 4, 16, 1, 32, 2, dtype=jnp.float32, remat=False, rngs=rngs)
        inputs = (rng.uniform(size=(2, 8, 12, 3)),)
    inputs = tuple(
        jnp.asarray(x, jnp.int32 if x.dtype.kind == "i" else jnp.float32) for x in inputs
    )
    plain, matmuls, params = _two_seeds(make, *inputs)
    assert "convolution" in plain.as_text()
    if module == "unet1d":  # per-seed activations: grouped (the ViT's shared input: not)
        assert "feature_group_count = 2" in plain.as_text()
    assert "convolution" not in matmuls.as_text()
    out_p, out_m = plain.compile()(params), matmuls.compile()(params)
    assert not np.allclose(out_p[0], out_p[1])  # two distinct seeds
    np.testing.assert_allclose(out_m, out_p, rtol=1e-4, atol=1e-5)
