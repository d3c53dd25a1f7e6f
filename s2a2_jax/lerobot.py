"""``python -m s2a2_jax.lerobot``: LeRobotDataset v3.0 export and import, and the episode viewer.

::

    python -m s2a2_jax.lerobot export data/li_224px data/li_224px_lerobot [--no-audio]
    python -m s2a2_jax.lerobot import data/li_224px_lerobot data/li_224px_back [--task li]
    python -m s2a2_jax.lerobot view data/li_224px --episode 3 [--out ep3.mp4]
    python -m s2a2_jax.lerobot view data/li_224px_lerobot --episode 3

``view`` renders a stored episode as the evaluation video does (both cameras, the spatial map
and the spectrogram side by side, the step overlaid, the microphone mix as the sound track),
from a dataset folder of :mod:`s2a2_jax.data` (the sound re-rendered from its acoustic scene)
or from a LeRobot folder (the sound from its WAV). The library functions are
:func:`s2a2_jax.lerobot_export.export_dataset`, :func:`s2a2_jax.lerobot_import.read_lerobot`
and :func:`s2a2_jax.lerobot_import.import_dataset`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from s2a2_jax import lerobot_layout as L


def view(src: str | Path, episode: int, out: str | Path | None = None, scale: int = 2) -> Path:
    """Writes the mp4 of stored episode ``episode`` (its position in the dataset) of ``src``.

    Args:
        src: a dataset folder (``dataset.json``) or a LeRobot v3.0 folder (``meta/info.json``).
        episode: position of the episode (0 .. episodes - 1).
        out: the mp4 (default ``<src>/view/episode_<n>.mp4``).
        scale: integer upscaling.

    Returns:
        The mp4's path.

    Raises:
        ValueError: ``episode`` out of range, or ``src`` is neither kind of folder.
    """
    from s2a2_jax import mic_audio, video

    src = Path(src)
    out = Path(out) if out else src / "view" / f"episode_{episode:03d}.mp4"
    if (src / L.INFO_PATH).is_file():
        from s2a2_jax import lerobot_import

        info = L.read_info(src)
        if not 0 <= episode < info["total_episodes"]:
            raise ValueError(
                f"episode {episode} out of range; {src} holds 0..{info['total_episodes'] - 1}"
            )
        ep = lerobot_import.read_lerobot(src, episodes=[episode])[0]
        rgb = np.stack([ep.frames["front"], ep.frames["side"]], 1)
        smap, spec = _acoustic(ep.extra, len(ep))
        audio, rate = None, 16000
        if ep.wav_path is not None:
            import soundfile as sf

            sig, rate = sf.read(str(ep.wav_path), dtype="float32", always_2d=True)
            audio = mic_audio.mix(sig)
    elif (src / "dataset.json").is_file():
        from s2a2_jax import data

        ds = data.Dataset(src)
        if not 0 <= episode < len(ds):
            raise ValueError(f"episode {episode} out of range; {src} holds 0..{len(ds) - 1}")
        steps = ds.episode(episode)
        rec = ds.episodes[episode]
        rgb, smap, spec = steps["rgb"], steps["spatial_map"], steps["spectrogram"]
        pipe = mic_audio.audio_pipeline(ds.image_size, ds.meta.get("audio_rate_hz", 10))
        key = mic_audio.episode_key(rec.get("seed", ds.meta.get("seed", 0)), rec["index"])
        sig = mic_audio.render_episode(
            pipe,
            steps["source_pos"],
            steps["source_active"],
            int(rec.get("sound_id", 0)),
            mic_audio.sound_offset(pipe, key),
        )
        audio, rate = mic_audio.mix(sig), pipe.room.fs
    else:
        raise ValueError(f"{src}: neither a dataset (dataset.json) nor a LeRobot folder")
    frames = video.episode_frames(rgb, smap, spec, title=f"episode {episode}", scale=scale)
    return video.write_mp4(out, frames, L.FPS, audio=audio, audio_rate_hz=int(rate))


def _acoustic(extra: dict, t: int):
    """The float spatial map and spectrogram of a LeRobot episode's PNG features, or None."""
    smap = spec = None
    if L.SPATIAL_MAP in extra and L.SPATIAL_MAP_RANGE in extra:
        q = extra[L.SPATIAL_MAP].astype(np.float32) / 255.0
        r = np.asarray(extra[L.SPATIAL_MAP_RANGE], np.float32).reshape(t, q.shape[-1], 2)
        smap = r[:, None, None, :, 0] + q * (r[:, None, None, :, 1] - r[:, None, None, :, 0])
    if L.SPECTROGRAM in extra and L.SPECTROGRAM_RANGE in extra:
        q = extra[L.SPECTROGRAM][..., 0].astype(np.float32) / 255.0
        r = np.asarray(extra[L.SPECTROGRAM_RANGE], np.float32).reshape(t, 2)
        spec = r[:, None, None, 0] + q * (r[:, None, None, 1] - r[:, None, None, 0])
    return smap, spec


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring); returns the exit status."""
    p = argparse.ArgumentParser(
        prog="python -m s2a2_jax.lerobot", description=__doc__.split("\n")[0]
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="dataset folder -> LeRobotDataset v3.0 folder")
    e.add_argument("src")
    e.add_argument("dest")
    e.add_argument("--overwrite", action="store_true", help="replace dest once the new is done")
    e.add_argument("--no-audio", action="store_true", help="skip the 32-microphone WAVs")
    e.add_argument("--crf", type=int, default=18, help="x264 quality of the camera videos")
    i = sub.add_parser("import", help="LeRobotDataset v3.0 folder -> dataset folder")
    i.add_argument("src")
    i.add_argument("dest")
    i.add_argument("--task", default=None, help="the task (default: recorded by our export)")
    i.add_argument("--image-size", type=int, default=None, help="resize cameras to this (px)")
    i.add_argument("--overwrite", action="store_true")
    v = sub.add_parser("view", help="render a stored episode as an mp4 with sound")
    v.add_argument("src")
    v.add_argument("--episode", type=int, default=0)
    v.add_argument("--out", default=None)
    v.add_argument("--scale", type=int, default=2)
    a = p.parse_args(argv)
    if a.cmd == "export":
        from s2a2_jax.lerobot_export import export_dataset

        path = export_dataset(a.src, a.dest, overwrite=a.overwrite, audio=not a.no_audio, crf=a.crf)
    elif a.cmd == "import":
        from s2a2_jax.lerobot_import import import_dataset

        path = import_dataset(
            a.src, a.dest, task=a.task, image_size=a.image_size, overwrite=a.overwrite
        )
    else:
        path = view(a.src, a.episode, a.out, a.scale)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
