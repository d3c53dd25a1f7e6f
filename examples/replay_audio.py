"""Replay a multichannel recording through a rig's calibration and compute the acoustic features.

The robot's audio path without a sound card: ``audio.calibration.load_setup`` reads a setup
(array geometry, the sound-card channel of every microphone, the rate), ``save_setup`` writes a
calibrated copy, ``audio.replay.FileSource`` replays a WAV on the 10 Hz hop schedule of a live
capture (``audio.capture.LiveSource`` has the same interface), and ``audio.frontend.FrontEnd``
turns each window into the spatial map and the Spotforming spectrogram.

    JAX_PLATFORMS=cpu python examples/replay_audio.py [--wav REC.wav] [--setup real_rectangle]

Without ``--wav`` a 3 s recording is synthesized (a 1 kHz tone reaching the arrays with
per-microphone delays, plus noise) in the setup's sound-card channel order. Needs soundfile
(``pip install -e ".[robot]"``).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import soundfile

from audio.calibration import load_setup, save_setup, shipped_setups
from audio.frontend import AudioConfig, FrontEnd
from audio.replay import FileSource

SPEED_OF_SOUND_MPS = 343.0


def synthesize(path: Path, setup, seconds: float = 3.0, source_m=(0.3, 0.2, 0.1)) -> Path:
    """Writes a recording of a tone at ``source_m`` as the setup's sound cards would store it.

    Returns the WAV's path: (n_samples, n_channels) float32 at ``setup.fs_hz``, every device's
    channels side by side in the order of ``setup.devices``.
    """
    fs = setup.fs_hz
    t_s = np.arange(int(seconds * fs)) / fs
    mics_m = np.asarray(setup.geometry.mic_pos)  # (n_mics, 3), front-end order
    delay_s = np.linalg.norm(mics_m - np.asarray(source_m), axis=1) / SPEED_OF_SOUND_MPS
    rng = np.random.default_rng(0)
    mic_signals = 0.3 * np.sin(2 * np.pi * 1000.0 * (t_s[None, :] - delay_s[:, None]))
    mic_signals += 0.01 * rng.standard_normal(mic_signals.shape)
    n_channels = sum(d.n_channels for d in setup.devices)
    recording = np.zeros((t_s.size, n_channels), np.float32)
    recording[:, setup.channel_index] = mic_signals.T  # front-end order -> sound-card columns
    soundfile.write(path, recording, fs, subtype="FLOAT")
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--wav", default=None, help="multichannel WAV (default: synthesized)")
    p.add_argument("--setup", default="real_rectangle", help=f"file or one of {shipped_setups()}")
    p.add_argument("--size", type=int, default=32, help="map and spectrogram side (px)")
    p.add_argument("--workdir", default=None, help="output folder (default: a temporary one)")
    args = p.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="s2a2_example_"))

    # Calibration: a measured rig is a copy of the shipped setup with its own centres,
    # rotations, microphone orders and channels. Here array 0 is turned by 0.1 rad.
    setup = load_setup(args.setup)
    arrays = (dataclasses.replace(setup.arrays[0], rotation_rad=0.1), *setup.arrays[1:])
    calibrated = dataclasses.replace(setup, name="my_rig", arrays=arrays)
    setup_path = save_setup(calibrated, work / "my_rig.json")
    setup = load_setup(setup_path, fs_hz=16000, n_arrays=4, mics_per_array=8)
    print(f"setup {setup.name}: {setup.n_mics} microphones at {setup.fs_hz} Hz -> {setup_path}")

    config = dataclasses.replace(
        AudioConfig.preset("real"),
        map_height=args.size,
        map_width=args.size,
        spec_height=args.size,
        spec_width=args.size,
    )
    wav = Path(args.wav) if args.wav else synthesize(work / "recording.wav", setup)
    frontend = FrontEnd(config, setup.geometry)
    state = frontend.init()
    with FileSource(wav, setup, window_s=config.window_s) as source:
        source.check_config(config)  # the same rate and window length as the front-end
        print(f"replaying {wav} ({source.duration_s:.1f} s)")
        for window, t_s in source:  # (n_mics, n_samples) float32 every 0.1 s of audio
            state, feats = frontend.update(state, window)
            if round(t_s * 10) % 5 == 0:
                sm, sp = np.asarray(feats["spatial_map"]), np.asarray(feats["spectrogram"])
                peak = tuple(int(v) for v in np.unravel_index(np.argmax(sm.sum(-1)), sm.shape[:2]))
                print(
                    f"t={t_s:4.1f} s  spatial_map {sm.shape} peak at pixel {peak}  "
                    f"spectrogram {sp.shape} mean {sp.mean():.3f}"
                )
    print("source counters:", source.stats.as_dict())


if __name__ == "__main__":
    main()
