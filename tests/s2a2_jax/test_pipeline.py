"""The observation pipeline: shapes, the 30 Hz / 10 Hz schedule, localization through the stack."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from s2a2_jax.pipeline import ObsConfig, Pipeline

N_STEPS = 36  # 1.2 s: the 1.0 s window fills after 30 control steps


@pytest.fixture(scope="module")
def rollout():
    env = envs.make("localization")
    # Substeps as a scan: unrolling them compiles longer than this short rollout runs.
    pipe = Pipeline(env, obs_config=ObsConfig(image_size=16, unroll_physics=False))
    key = jax.random.key(3)
    ps0 = jax.jit(pipe.reset)(key)
    hold = jnp.tile(ps0.env.data.qpos[:9], (N_STEPS, 1))  # hold the start pose
    _, rec = jax.jit(pipe.rollout_actions)(key, hold)
    return pipe, jax.device_get(rec)


def test_obs_shapes_and_dtypes(rollout):
    pipe, rec = rollout
    o = rec["obs"]
    assert o["rgb"].shape == (N_STEPS, 2, 16, 16, 3) and o["rgb"].dtype == np.uint8
    assert o["spatial_map"].shape == (N_STEPS, 16, 16, 4) and o["spatial_map"].dtype == np.float32
    assert o["spectrogram"].shape == (N_STEPS, 16, 16)
    assert o["state"].shape == (N_STEPS, 9)
    for k, v in o.items():
        assert np.all(np.isfinite(v.astype(np.float64))), k
    # The cameras see something (not a blank frame) and the two views differ.
    assert o["rgb"][0].std() > 5
    assert np.abs(o["rgb"][0, 0].astype(int) - o["rgb"][0, 1].astype(int)).mean() > 1


def test_audio_updates_every_third_step_and_holds_between(rollout):
    _, rec = rollout
    m = rec["obs"]["spatial_map"]
    s = rec["obs"]["spectrogram"]
    for t in range(1, N_STEPS):
        same = np.array_equal(m[t], m[t - 1]) and np.array_equal(s[t], s[t - 1])
        if t % 3:
            assert same, f"features changed at step {t}, between audio updates"
    # Updates do change the features once the window carries sound.
    changed = [not np.array_equal(s[t], s[t - 1]) for t in range(3, N_STEPS, 3)]
    assert sum(changed) >= len(changed) - 2


def test_peak_follows_the_sounding_object(rollout):
    """From the first observation on (the audio pre-roll fills the 1.0 s window before step 0),
    the spatial-map peak sits on the sounding object."""
    _, rec = rollout
    err = np.linalg.norm(rec["peak_xy"] - rec["source_pos"][:, :2], axis=-1)
    assert np.all(rec["source_active"])
    assert np.median(err) < 0.02 and err.max() < 0.05, err


def test_the_first_window_is_full_after_the_preroll(rollout):
    """With ``audio_preroll`` the reset's window holds a whole window of sound (a robot whose
    microphones were already on); without it, one hop of sound after zeros."""
    from audio import room as room_mod

    pipe, _ = rollout
    key = jax.random.key(3)
    window = lambda p: np.asarray(room_mod.read_window(jax.jit(p.reset)(key).stream))[
        :, -p.window_samples :
    ]
    w = window(pipe)
    assert pipe.preroll_hops == -(-pipe.window_samples // pipe.hop) - 1 > 0
    tenth = pipe.window_samples // 10
    assert np.abs(w[:, :tenth]).max() > 1e-3 * np.abs(w).max()
    cold = pipe.with_obs_config(audio_preroll=False)
    assert cold.preroll_hops == 0
    w0 = window(cold)
    assert np.abs(w0[:, : pipe.window_samples - 2 * pipe.hop]).max() == 0
    assert np.abs(w0[:, -pipe.hop :]).max() > 0


def test_obs_config_validation():
    with pytest.raises(ValueError, match="audio_rate_hz must divide"):
        ObsConfig(audio_rate_hz=7)
    with pytest.raises(ValueError, match="image_size"):
        ObsConfig(image_size=4)
    assert ObsConfig(audio_rate_hz=5).steps_per_audio_update == 6


def test_privileged_vectors_carry_the_heading():
    """``objects``: each centre, then (cos 4 psi, sin 4 psi) of the cube's yaw psi (the same
    for psi + 90 degrees: a cube looks the same); ``heard``: the map's peak, band energies."""
    from s2a2_jax.pipeline import N_BANDS, privileged_obs

    def quat_z(psi):  # rotation by psi about z (w x y z)
        return np.array([np.cos(psi / 2), 0, 0, np.sin(psi / 2)])

    pos = np.array([[5.1, 5.2, 0.77], [4.9, 4.95, 0.77]], np.float32)
    psi = np.array([0.3, -1.0])
    info = {
        "object_pos": pos,
        "object_quat": np.stack([quat_z(p) for p in psi]).astype(np.float32),
        "target_object": 1,
        "sound_id": 0,
        "source_pos": np.array([4.9, 4.95, 0.8], np.float32),
    }
    spec = np.ones((16, 8), np.float32)
    feats = {"peak_xy": np.array([5.2, 4.8], np.float32), "spectrogram": spec}
    out = jax.device_get(privileged_obs(info, feats))
    obj = out["objects"].reshape(2, 5)
    np.testing.assert_allclose(obj[:, :3], pos, atol=1e-6)
    np.testing.assert_allclose(obj[:, 3], np.cos(4 * psi), atol=1e-5)
    np.testing.assert_allclose(obj[:, 4], np.sin(4 * psi), atol=1e-5)
    info["object_quat"] = np.stack([quat_z(p + np.pi / 2) for p in psi]).astype(np.float32)
    turned = jax.device_get(privileged_obs(info, feats))["objects"].reshape(2, 5)
    np.testing.assert_allclose(turned[:, 3:], obj[:, 3:], atol=1e-5)
    np.testing.assert_allclose(out["truth"], [0, 1, 1, 0, 4.9, 4.95], atol=1e-6)
    np.testing.assert_allclose(out["heard"][:2], [5.2, 4.8], atol=1e-6)
    np.testing.assert_allclose(out["heard"][2:], np.full(N_BANDS, 1 / N_BANDS), atol=1e-5)
