"""The raw microphone signals of a recorded episode, re-rendered from its acoustic scene.

A dataset stores, per control step, where the source is (``source_pos``) and whether it emits
(``source_active``), plus the episode's sound id; collection does not store the 32-channel
signals (2 MB per second of audio). They are a pure function of those and of the episode's key:
the pipeline renders hop ``j`` (``fs / audio_rate_hz`` samples) with the source where it is at
control step ``j * 30 / audio_rate_hz``, emitting samples ``offset + j * hop ...`` of its looped
sound, through the same room and microphones (after its pre-roll hops ``j < 0`` with the source
as at reset, ``ObsConfig.audio_preroll``). :func:`render_episode` replays exactly that with
``audio.room.render_block``, so the result equals the stream the front-end saw during
collection (the tests check it against the pipeline's own stream).
"""

from __future__ import annotations

import numpy as np

from s2a2_jax.pipeline import CONTROL_HZ, ObsConfig, Pipeline


def audio_pipeline(image_size: int = 32, audio_rate_hz: int = 10) -> Pipeline:
    """The collection pipeline's acoustic half (default room, arrays and sounds; no env, no
    cameras): enough to re-render microphone signals. ``image_size`` only sizes the unused
    front-end."""
    return Pipeline(
        None, obs_config=ObsConfig(image_size=image_size, audio_rate_hz=audio_rate_hz, render=False)
    )


def sound_offset(pipeline: Pipeline, key) -> int:
    """The start sample in the looped sound that ``pipeline.reset(key)`` draws.

    Args:
        pipeline: the pipeline the episode was played with.
        key: the episode's reset key (collection: ``fold_in(jax.random.key(seed), index)``).
    """
    import jax

    if not pipeline.obs_config.random_sound_offset:
        return 0
    _, k_off = jax.random.split(key)
    return int(jax.random.randint(k_off, (), 0, pipeline.sounds.shape[1]))


def episode_key(seed: int, index: int):
    """The reset key of attempt ``index`` of a collection seeded with ``seed``."""
    import jax

    return jax.random.fold_in(jax.random.key(int(seed)), int(index))


def render_episode(
    pipeline: Pipeline,
    source_pos: np.ndarray,
    source_active: np.ndarray,
    sound_id: int,
    offset: int,
) -> np.ndarray:
    """The microphone signals of a ``T``-step episode.

    Args:
        pipeline: the pipeline the episode was played with (room, microphones, sounds, rate).
        source_pos: (T, 3) source position (m) at each control step.
        source_active: (T,) whether the source emits at each control step.
        sound_id: index of the episode's sound (0: A, 1: B).
        offset: start sample in the looped sound (:func:`sound_offset`).

    Returns:
        (N, n_mics) float32 at ``pipeline.room.fs``, N = round(T * fs / 30): the signal of
        the episode's T control steps.

    Raises:
        ValueError: mismatched lengths or an unknown sound id.
    """
    from audio import room as room_mod

    pos = np.asarray(source_pos, np.float32)
    active = np.asarray(source_active).astype(bool)
    if pos.ndim != 2 or pos.shape[1] != 3 or active.shape != (len(pos),) or not len(pos):
        raise ValueError(
            f"source_pos must be (T, 3) and source_active (T,), got {pos.shape} and {active.shape}"
        )
    sounds = np.asarray(pipeline.sounds)
    if not 0 <= int(sound_id) < len(sounds):
        raise ValueError(f"sound_id {sound_id} out of range; valid: 0..{len(sounds) - 1}")
    k = pipeline.obs_config.steps_per_audio_update
    hop, n = pipeline.hop, sounds.shape[1]
    stream = room_mod.init_stream(
        pipeline.room, pipeline.geometry.mic_pos, hop=hop, window_s=hop / pipeline.room.fs
    )
    blocks = []
    # The pipeline's pre-roll hops (source as at reset) only leave their reverberation tails.
    for j in range(-pipeline.preroll_hops, -(-len(pos) // k)):
        t = max(j, 0) * k
        idx = (int(offset) + j * hop + np.arange(hop)) % n
        stream, out = room_mod.render_block(
            pipeline.room, stream, pos[t], bool(active[t]), sounds[int(sound_id), idx]
        )
        if j >= 0:
            blocks.append(np.asarray(out))
    sig = np.concatenate(blocks, axis=1).T
    return np.ascontiguousarray(sig[: round(len(pos) * pipeline.room.fs / CONTROL_HZ)])


def mix(signals: np.ndarray, peak: float = 0.9) -> np.ndarray:
    """(N, M) microphone signals -> (N,) mean over microphones scaled to ``peak`` (a silent
    signal stays zero): the audio track a person listens to."""
    m = np.asarray(signals, np.float64).mean(axis=1)
    top = float(np.abs(m).max()) if m.size else 0.0
    return (m * (peak / top) if top > 0 else m).astype(np.float32)
