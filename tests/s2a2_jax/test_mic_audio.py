"""Re-rendering an episode's microphone signals from its stored acoustic scene."""

import numpy as np
import pytest

from audio import room as room_mod
from s2a2_jax import mic_audio


@pytest.fixture(scope="module")
def pipe():
    return mic_audio.audio_pipeline(8, 10)


def test_a_static_source_gives_the_room_simulation(pipe):
    # render_block of a static, always active source is the room's simulate of the sound.
    t, sid, offset = 12, 1, 123
    pos = np.tile(np.array([5.2, 4.9, 0.8], np.float32), (t, 1))
    sig = mic_audio.render_episode(pipe, pos, np.ones(t, bool), sid, offset)
    n = round(t * pipe.room.fs / 30)
    assert sig.shape == (n, 32)
    # The pipeline's pre-roll hops play before step 0: the sound starts P hops earlier.
    pre = pipe.preroll_hops * pipe.hop
    idx = (offset - pre + np.arange(pre + 4 * pipe.hop)) % pipe.sounds.shape[1]
    src = np.asarray(pipe.sounds)[sid, idx]
    ref = np.asarray(room_mod.simulate(pipe.room, pos[0], pipe.geometry.mic_pos, src)).T
    ref = ref[pre : pre + n]
    np.testing.assert_allclose(sig, ref, atol=1e-4 * np.abs(ref).max())


def test_hop_j_uses_the_scene_at_step_j_times_3(pipe):
    t = 9
    pos = np.tile(np.array([5.0, 5.0, 0.8], np.float32), (t, 1))
    active = np.zeros(t, bool)
    active[3] = True  # hop 1 (steps 3..5) reads step 3 only: steps 4, 5 do not matter
    sig = mic_audio.render_episode(pipe, pos, active, 0, 0)
    assert np.abs(sig[: pipe.hop]).max() == 0  # nothing emitted during hop 0
    assert np.abs(sig[pipe.hop : 2 * pipe.hop]).max() > 0
    active[4:6] = True
    np.testing.assert_array_equal(sig, mic_audio.render_episode(pipe, pos, active, 0, 0))


def test_offset_is_the_pipelines_and_bad_input_fails(pipe):
    import jax

    key = mic_audio.episode_key(3, 5)
    _, k_off = jax.random.split(key)
    want = int(jax.random.randint(k_off, (), 0, pipe.sounds.shape[1]))
    assert mic_audio.sound_offset(pipe, key) == want
    with pytest.raises(ValueError, match="sound_id 7 out of range"):
        mic_audio.render_episode(pipe, np.full((3, 3), 5.0), np.ones(3, bool), 7, 0)
    with pytest.raises(ValueError, match=r"source_pos must be \(T, 3\)"):
        mic_audio.render_episode(pipe, np.full((3, 2), 5.0), np.ones(3, bool), 0, 0)
    m = mic_audio.mix(np.ones((10, 4)) * 0.01)
    assert np.abs(m).max() == pytest.approx(0.9)
