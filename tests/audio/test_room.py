"""audio.room against pyroomacoustics 0.10.1 (HPF off), streaming, and input validation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

pra = pytest.importorskip("pyroomacoustics")

from audio import room as R  # noqa: E402
from audio.arrays import sim_layout  # noqa: E402

FS = 16000


@pytest.fixture(autouse=True, scope="module")
def _pra_hpf_off():
    old = pra.constants.get("rir_hpf_enable")
    pra.constants.set("rir_hpf_enable", False)
    yield
    pra.constants.set("rir_hpf_enable", old)


def snr_db(ref, est):
    ref = np.asarray(ref, np.float64)
    err = np.asarray(est, np.float64) - ref
    return 10 * np.log10(np.sum(ref**2) / max(np.sum(err**2), 1e-300))


def pra_room(size, absorption, order, src, mics, signal):
    r = pra.ShoeBox(list(size), fs=FS, materials=pra.Material(float(absorption)), max_order=order)
    r.add_source(list(src), signal=np.asarray(signal, np.float64))
    r.add_microphone_array(np.asarray(mics, np.float64).T)
    r.simulate()
    return r


def random_cases(n):
    rng = np.random.default_rng(1234)
    cases = []
    for t in range(n):
        size = rng.uniform([3.0, 3.0, 2.2], [10.0, 10.0, 4.0])
        absorption = float(rng.uniform(0.02, 0.95))
        order = 1 + t % 3
        src = rng.uniform(0.05, 0.95, 3) * size
        mics = rng.uniform(0.05, 0.95, (3, 3)) * size
        cases.append((tuple(size), absorption, order, src, mics))
    # The paper's room and layout, with a source near the workspace.
    g = sim_layout()
    cases.append(((10.0, 10.0, 3.0), 0.3, 3, np.array([5.12, 4.93, 0.81]), g.mic_pos))
    return cases


@pytest.mark.slow
def test_rir_and_simulate_match_pyroomacoustics():
    signal = np.random.default_rng(7).standard_normal(1200).astype(np.float32)
    for size, absorption, order, src, mics in random_cases(10):
        r = pra_room(size, absorption, order, src, mics, signal)
        room = R.ShoeBox(size, absorption, order)
        assert room.n_images == r.sources[0].images.shape[1]
        h = np.asarray(R.rir(room, src, mics))
        y = np.asarray(R.simulate(room, src, mics, signal))
        assert h.dtype == np.float32 and y.dtype == np.float32
        assert h.shape == (len(mics), room.n_taps)
        assert y.shape == (len(mics), len(signal) + room.n_taps - 1)
        ref_y = r.mic_array.signals
        for m in range(len(mics)):
            ref_h = r.rir[m][0]
            assert len(ref_h) <= room.n_taps
            assert snr_db(ref_h, h[m, : len(ref_h)]) >= 40, (size, absorption, order, m)
            assert np.all(h[m, len(ref_h) :] == 0)
            n = min(ref_y.shape[1], y.shape[1])
            assert snr_db(ref_y[m, :n], y[m, :n]) >= 40, (size, absorption, order, m)
            assert np.max(np.abs(y[m, n:]), initial=0) <= 1e-5 * np.max(np.abs(ref_y[m]))


def test_order_zero_is_direct_path_only():
    room = R.ShoeBox((4.0, 5.0, 3.0), 0.5, 0)
    src, mic = np.array([1.0, 1.0, 1.0]), np.array([[2.0, 3.0, 1.5]])
    h = np.asarray(R.rir(room, src, mic))[0]
    d = np.linalg.norm(src - mic[0])
    peak = np.argmax(np.abs(h))
    assert abs(peak - (FS * d / room.c + R.GLOBAL_DELAY)) <= 1
    # Sum of a windowed sinc fractional delay is ~1: the direct-path gain 1/d.
    np.testing.assert_allclose(h.sum(), 1 / d, rtol=1e-2)


def test_rir_vmaps_over_sources_and_jits():
    room = R.ShoeBox((6.0, 5.0, 3.0), 0.4, 2)
    mics = np.array([[3.0, 2.5, 1.0], [3.1, 2.5, 1.0]])
    srcs = np.array([[1.0, 1.0, 1.0], [4.0, 2.0, 2.0], [5.5, 4.5, 0.3]], np.float32)
    batched = jax.jit(jax.vmap(lambda s: R.rir(room, s, mics)))(srcs)
    for i, s in enumerate(srcs):
        np.testing.assert_allclose(batched[i], R.rir(room, s, mics), atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Streaming
# ----------------------------------------------------------------------------------------------

HOP = 1600


def stream(room, state, positions, actives, blocks):
    step = jax.jit(R.render_block)
    outs = []
    for p, a, x in zip(positions, actives, blocks, strict=True):
        state, out = step(room, state, jnp.asarray(p, jnp.float32), a, x)
        outs.append(np.asarray(out))
    return state, np.concatenate(outs, axis=-1)


def test_static_stream_equals_simulate_and_window():
    room = R.ShoeBox()
    mics = sim_layout().mic_pos[::4]  # 8 microphones, two per array
    src = np.array([5.2, 4.9, 0.9])
    k = 5
    x = np.random.default_rng(3).standard_normal(k * HOP).astype(np.float32)
    state = R.init_stream(room, mics, hop=HOP, window_s=0.3)
    state, y = stream(room, state, [src] * k, [True] * k, x.reshape(k, HOP))
    ref = np.asarray(R.simulate(room, src, mics, x))[:, : k * HOP]
    for m in range(len(mics)):
        assert snr_db(ref[m, HOP:], y[m, HOP:]) >= 40
        assert snr_db(ref[m, :HOP], y[m, :HOP]) >= 40
    # The ring buffer holds the last 0.3 s (3 hops), oldest first.
    np.testing.assert_allclose(np.asarray(R.read_window(state)), y[:, -3 * HOP :], atol=1e-6)
    assert int(state.n_blocks) == k


def test_source_switching_off_lets_tail_decay():
    room = R.ShoeBox(absorption=0.2)
    mics = sim_layout().mic_pos[:4]
    src = np.array([4.8, 5.3, 1.0])
    x = np.random.default_rng(4).standard_normal(5 * HOP).astype(np.float32)
    actives = [True, True, False, False, False]
    state = R.init_stream(room, mics)
    _, y = stream(room, state, [src] * 5, actives, x.reshape(5, HOP))
    on = np.concatenate([x[: 2 * HOP], np.zeros(3 * HOP, np.float32)])
    ref = np.asarray(R.simulate(room, src, mics, on))[:, : 5 * HOP]
    assert snr_db(ref[:, 2 * HOP : 4 * HOP], y[:, 2 * HOP : 4 * HOP]) >= 40
    energy = [np.sum(y[:, b * HOP : (b + 1) * HOP] ** 2) for b in range(5)]
    assert energy[2] > 0 and energy[3] < 0.5 * energy[2]
    # The tail is room.n_taps - 1 samples long: two hops after switching off, all is silent.
    assert room.n_taps - 1 <= 2 * HOP
    assert np.max(np.abs(y[:, 4 * HOP :])) <= 1e-6 * np.max(np.abs(y))


def test_moving_source_stream_is_continuous():
    room = R.ShoeBox()
    mics = sim_layout().mic_pos[::4]
    k = 8
    sos = scipy.signal.butter(8, 1000, fs=FS, output="sos")
    x = scipy.signal.sosfilt(sos, np.random.default_rng(5).standard_normal(k * HOP))
    blocks = x.astype(np.float32).reshape(k, HOP)
    ratios = {}
    for speed in (0.3, 1.0):  # m/s, the source moves speed * 0.1 s per block
        pos = [np.array([4.7 + speed * 0.1 * b, 5.1, 0.9]) for b in range(k)]
        _, y = stream(room, R.init_stream(room, mics), pos, [True] * k, blocks)
        ratios[speed] = R.boundary_jump_ratio(y, HOP)
    # The measure must catch a broken stream: drop the carried tail at every block.
    state, outs = R.init_stream(room, mics), []
    for b in range(k):
        state = dataclasses.replace(state, tail=jnp.zeros_like(state.tail))
        state, out = R.render_block(room, state, [4.7, 5.1, 0.9], True, blocks[b])
        outs.append(np.asarray(out))
    broken = R.boundary_jump_ratio(np.concatenate(outs, -1), HOP)
    assert all(r < 1.5 for r in ratios.values()), ratios
    assert broken > 3.0, broken


def test_render_block_vmaps_over_envs_with_noise():
    room = R.ShoeBox()
    mics = sim_layout().mic_pos[:2]
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states = jax.vmap(lambda k: R.init_stream(room, mics, snr_db=20.0, key=k))(keys)
    assert states.tail.shape == (3, 2, room.n_taps - 1)
    x = jnp.asarray(np.random.default_rng(6).standard_normal((3, HOP)), jnp.float32)
    src = jnp.asarray([[5.0, 5.0, 1.0], [5.2, 4.8, 1.1], [4.9, 5.3, 0.9]], jnp.float32)
    step = jax.jit(jax.vmap(lambda s, p, a, b: R.render_block(room, s, p, a, b)))
    new, out = step(states, src, jnp.array([True, True, False]), x)
    assert out.shape == (3, 2, HOP)
    for e in range(2):
        clean = np.asarray(R.simulate(room, src[e], mics, x[e]))[:, :HOP]
        noise = np.asarray(out[e]) - clean
        measured = 10 * np.log10(np.mean(clean**2) / np.mean(noise**2))
        assert abs(measured - 20.0) < 1.0
    # An inactive source with no tail yet: the clean block is silent, so is the noise.
    assert np.all(np.asarray(out[2]) == 0)
    # The keys advance, so the next block's noise differs.
    assert not np.array_equal(np.asarray(new.key), np.asarray(states.key))


def test_constant_noise_floor():
    room = R.ShoeBox()
    mics = sim_layout().mic_pos[:4]
    state = R.init_stream(room, mics, snr_db=10.0, noise_ref_power=1.0, key=1)
    _, out = R.render_block(room, state, [5.0, 5.0, 1.0], False, np.zeros(HOP, np.float32))
    np.testing.assert_allclose(np.var(np.asarray(out)), 0.1, rtol=0.1)


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"absorption": 1.0}, "absorption.*1.0"),
        ({"absorption": -0.1}, "absorption.*-0.1"),
        ({"max_order": -1}, "max_order.*-1"),
        ({"size_m": (10.0, -1.0, 3.0)}, "size_m"),
        ({"fs": 0}, "fs"),
    ],
)
def test_bad_room(kwargs, match):
    with pytest.raises(ValueError, match=match):
        R.ShoeBox(**kwargs)


def test_bad_positions_and_signals():
    room = R.ShoeBox()
    mics = sim_layout().mic_pos[:2]
    with pytest.raises(ValueError, match=r"source_pos \[11.0, 5.0, 1.0\].*outside"):
        R.rir(room, np.array([11.0, 5.0, 1.0]), mics)
    with pytest.raises(ValueError, match=r"mic_pos \[5.0, 5.0, -0.5\].*outside"):
        R.rir(room, np.array([5.0, 5.0, 1.0]), np.array([[5.0, 5.0, -0.5]]))
    with pytest.raises(ValueError, match="source_pos must be finite.*nan"):
        R.simulate(room, np.array([5.0, np.nan, 1.0]), mics, np.zeros(10))
    with pytest.raises(ValueError, match=r"signal.*rank 2"):
        R.simulate(room, np.array([5.0, 5.0, 1.0]), mics, np.zeros((2, 10)))
    with pytest.raises(ValueError, match="coincides with microphone 1"):
        R.rir(room, mics[1], mics)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        R.rir(room, np.array([5.0, 5.0]), mics)
    state = R.init_stream(room, mics)
    with pytest.raises(ValueError, match="1600 samples"):
        R.render_block(room, state, np.array([5.0, 5.0, 1.0]), True, np.zeros(100))
    with pytest.raises(ValueError, match="signal_block.*rank 2"):
        R.render_block(room, state, np.array([5.0, 5.0, 1.0]), True, np.zeros((1, 1600)))
    with pytest.raises(ValueError, match=r"source_pos \[5.0, 5.0, 3.5\]"):
        R.render_block(room, state, np.array([5.0, 5.0, 3.5]), True, np.zeros(1600))
    with pytest.raises(ValueError, match="window_s"):
        R.init_stream(room, mics, window_s=0.25)
    with pytest.raises(ValueError, match="key"):
        R.init_stream(room, mics, snr_db=20.0)


def test_checkify_path_inside_jit():
    from jax.experimental import checkify

    room = R.ShoeBox()
    mics = jnp.asarray(sim_layout().mic_pos[:2], jnp.float32)
    f = checkify.checkify(jax.jit(lambda s: R.rir(room, s, mics, checkify_checks=True)))
    err, h = f(jnp.array([5.0, 5.0, 1.0]))
    err.throw()  # inside: no error
    assert h.shape == (2, room.n_taps)
    err, _ = f(jnp.array([5.0, 5.0, 4.0]))
    with pytest.raises(Exception, match="source_pos.*inside the room"):
        err.throw()
