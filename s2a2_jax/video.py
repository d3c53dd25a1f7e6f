"""MP4 files through PyAV: H.264 video with an optional audio track, decoding, and the episode
panel (both cameras, the acoustic spatial map and the spectrogram side by side, a caption).

PyAV (``pip install av``, the ``lerobot`` extra) is imported only when a file is written or
read. Writes are atomic: a temporary file in the same folder, then a rename.
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

#: Sample rate (Hz) of the audio track written by :func:`write_mp4`.
AUDIO_TRACK_RATE_HZ = 48000


def _av():
    try:
        import av
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "writing or reading mp4 needs PyAV: pip install av (or the 'lerobot' extra)"
        ) from e
    return av


def _even(frames: np.ndarray) -> np.ndarray:
    """Pads (T, H, W, 3) frames by edge replication to an even height and width (yuv420p)."""
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return frames


def write_mp4(
    path: str | os.PathLike,
    frames: np.ndarray,
    fps: int = 30,
    *,
    audio: np.ndarray | None = None,
    audio_rate_hz: int = 16000,
    crf: int = 18,
    gop: int = 2,
) -> Path:
    """Encodes frames as H.264 (yuv420p) in an mp4, frame ``i`` at time ``i / fps``.

    Args:
        path: the mp4 to write (atomically).
        frames: (T, H, W, 3) uint8 RGB; an odd height or width is padded by one edge row or
            column (yuv420p needs even sizes).
        fps: frames per second.
        audio: optional (N,) or (N, C) float samples in [-1, 1] (clipped), at ``audio_rate_hz``;
            written as an AAC track (mono or stereo; more channels are averaged to mono),
            resampled to :data:`AUDIO_TRACK_RATE_HZ`.
        audio_rate_hz: sample rate of ``audio``.
        crf: x264 constant rate factor (0 is lossless in luma, 18 visually transparent).
        gop: frames between key frames (small: any frame decodes quickly by timestamp).

    Returns:
        ``path``.

    Raises:
        ValueError: frames of another shape or dtype, or an empty video.
    """
    av = _av()
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(
            f"frames must be non-empty (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}"
        )
    frames = _even(frames)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    with av.open(str(tmp), mode="w", format="mp4") as container:
        vs = container.add_stream("libx264", rate=int(fps))
        vs.width, vs.height = int(frames.shape[2]), int(frames.shape[1])
        vs.pix_fmt = "yuv420p"
        vs.time_base = Fraction(1, int(fps))
        vs.options = {"crf": str(int(crf)), "g": str(int(gop)), "bf": "0"}
        astream, pcm = None, None
        if audio is not None:
            pcm = _audio_track(np.asarray(audio, np.float32), audio_rate_hz)
            layout = "stereo" if pcm.shape[0] == 2 else "mono"
            astream = container.add_stream("aac", rate=AUDIO_TRACK_RATE_HZ, layout=layout)
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts = i
            for packet in vs.encode(frame):
                container.mux(packet)
        for packet in vs.encode():
            container.mux(packet)
        if astream is not None:
            _encode_audio(av, container, astream, pcm)
    os.replace(tmp, path)
    return path


def _audio_track(audio: np.ndarray, rate_hz: int) -> np.ndarray:
    """(N,) or (N, C) samples -> (1 or 2, M) float32 at :data:`AUDIO_TRACK_RATE_HZ`."""
    from scipy.signal import resample_poly

    a = audio[:, None] if audio.ndim == 1 else audio
    if a.ndim != 2 or not len(a):
        raise ValueError(f"audio must be non-empty (N,) or (N, C), got shape {audio.shape}")
    if a.shape[1] > 2:
        a = a.mean(axis=1, keepdims=True)
    g = np.gcd(int(rate_hz), AUDIO_TRACK_RATE_HZ)
    a = resample_poly(a, AUDIO_TRACK_RATE_HZ // g, int(rate_hz) // g, axis=0)
    return np.ascontiguousarray(np.clip(a, -1.0, 1.0).T.astype(np.float32))


def _encode_audio(av, container, stream, pcm: np.ndarray, block: int = 1024) -> None:
    layout = "stereo" if pcm.shape[0] == 2 else "mono"
    for start in range(0, pcm.shape[1], block):
        chunk = np.ascontiguousarray(pcm[:, start : start + block])
        frame = av.AudioFrame.from_ndarray(chunk, format="fltp", layout=layout)
        frame.sample_rate = AUDIO_TRACK_RATE_HZ
        frame.pts = start
        for packet in stream.encode(frame):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)


def read_mp4(path: str | os.PathLike) -> np.ndarray:
    """All video frames of an mp4 as (T, H, W, 3) uint8 RGB, in presentation order.

    Raises:
        ValueError: the file is missing, unreadable or holds no video stream.
    """
    av = _av()
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing video file")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ValueError(f"{path}: no video stream")
            out = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    except av.error.FFmpegError as e:
        raise ValueError(f"{path}: unreadable video ({e})") from None
    if not out:
        return np.zeros((0, 0, 0, 3), np.uint8)
    return np.stack(out)


def read_span(path: str | os.PathLike, start_s: float, n_frames: int) -> np.ndarray:
    """``n_frames`` consecutive frames of an mp4 from time ``start_s`` (s), as (n, H, W, 3)
    uint8 RGB; seeks to the key frame before ``start_s`` (a file holding many episodes is not
    decoded whole).

    Raises:
        ValueError: the file is missing or unreadable, or holds fewer frames from ``start_s``.
    """
    av = _av()
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: missing video file")
    out: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ValueError(f"{path}: no video stream")
            vs = container.streams.video[0]
            rate = float(vs.average_rate or vs.guessed_rate or 30)
            eps = 0.5 / rate
            if start_s > 0 and vs.time_base:
                container.seek(int(max(0.0, start_s - eps) / vs.time_base), stream=vs)
            for frame in container.decode(vs):
                if frame.time is not None and frame.time < start_s - eps:
                    continue
                out.append(frame.to_ndarray(format="rgb24"))
                if len(out) == n_frames:
                    break
    except av.error.FFmpegError as e:
        raise ValueError(f"{path}: unreadable video ({e})") from None
    if len(out) < n_frames:
        raise ValueError(
            f"{path}: {len(out)} frames from {start_s:.3f} s, {n_frames} expected (the video is "
            "shorter than the episode)"
        )
    return np.stack(out) if out else np.zeros((0, 0, 0, 3), np.uint8)


def probe(path: str | os.PathLike) -> dict:
    """What an mp4 holds: ``{"video": {frames, width, height, fps, codec} | None,
    "audio": {duration_s, channels, sample_rate_hz, codec} | None}``."""
    av = _av()
    info: dict = {"video": None, "audio": None}
    with av.open(str(path)) as c:
        if c.streams.video:
            v = c.streams.video[0]
            n = sum(1 for _ in c.demux(v) if _.size)
            info["video"] = {
                "frames": n,
                "width": v.codec_context.width,
                "height": v.codec_context.height,
                "fps": float(v.average_rate) if v.average_rate else None,
                "codec": v.codec_context.name,
            }
    with av.open(str(path)) as c:
        if c.streams.audio:
            a = c.streams.audio[0]
            n = sum(f.samples for f in c.decode(audio=0))
            info["audio"] = {
                "duration_s": n / a.rate,
                "channels": a.codec_context.channels
                if hasattr(a.codec_context, "channels")
                else a.layout.nb_channels,
                "sample_rate_hz": a.rate,
                "codec": a.codec_context.name,
            }
    return info


# ------------------------------------------------------------------------------ panels


def heat(x: np.ndarray) -> np.ndarray:
    """(H, W) in any range -> (H, W, 3) uint8 with a perceptual colormap (inferno)."""
    import matplotlib

    x = np.asarray(x, np.float64)
    lo, hi = float(x.min()), float(x.max())
    x = (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)
    return (matplotlib.colormaps["inferno"](x)[..., :3] * 255).astype(np.uint8)


def caption(img: np.ndarray, text: str, color=(255, 255, 255)) -> np.ndarray:
    """``img`` (H, W, 3) uint8 with ``text`` drawn in its top-left corner on a dark band."""
    from PIL import Image, ImageDraw, ImageFont

    pil = Image.fromarray(np.ascontiguousarray(img))
    draw = ImageDraw.Draw(pil)
    font = ImageFont.load_default()
    box = draw.textbbox((0, 0), text, font=font)
    draw.rectangle((0, 0, box[2] + 4, box[3] + 4), fill=(0, 0, 0))
    draw.text((2, 2), text, fill=tuple(color), font=font)
    return np.asarray(pil)


def panel(
    rgb: np.ndarray, spatial_map: np.ndarray | None, spectrogram: np.ndarray | None
) -> np.ndarray:
    """One frame of an episode video: front | side | spatial map | spectrogram.

    Args:
        rgb: (2, H, W, 3) uint8, the front and side cameras.
        spatial_map: (H, W, N) in any units (summed over the N arrays and colour-mapped), or None.
        spectrogram: (H, W) in any units (colour-mapped, low frequencies at the bottom), or None.

    Returns:
        (H, k W, 3) uint8 with k = 2 to 4 tiles.
    """
    tiles = [rgb[0], rgb[1]]
    h = rgb.shape[1]
    if spatial_map is not None:
        tiles.append(_fit(heat(np.asarray(spatial_map).sum(-1)), h))
    if spectrogram is not None:
        tiles.append(_fit(heat(np.asarray(spectrogram)[::-1]), h))
    return np.concatenate(tiles, axis=1)


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    """Nearest-neighbour resize of a square-ish tile to height ``h`` (same aspect)."""
    if img.shape[0] == h:
        return img
    ys = (np.arange(h) * img.shape[0] / h).astype(int)
    w = max(1, round(img.shape[1] * h / img.shape[0]))
    xs = (np.arange(w) * img.shape[1] / w).astype(int)
    return img[ys][:, xs]


def episode_frames(
    rgb: np.ndarray,
    spatial_map: np.ndarray | None = None,
    spectrogram: np.ndarray | None = None,
    *,
    title: str = "",
    outcome: np.ndarray | None = None,
    scale: int = 2,
) -> np.ndarray:
    """The frames of one episode's video, each a :func:`panel` with a caption.

    Args:
        rgb: (T, 2, H, W, 3) uint8.
        spatial_map: (T, H, W, N) or None.
        spectrogram: (T, H, W) or None.
        title: text before the step counter (e.g. ``"episode 3"``).
        outcome: optional (T,) strings shown after the step (``"success"``, ``"failure"``,
            ``""`` while running); green for success, red for failure.
        scale: integer upscaling (small policy images are hard to see at 1x).

    Returns:
        (T, H', W', 3) uint8.
    """
    rgb = np.asarray(rgb)
    out = []
    for t in range(rgb.shape[0]):
        img = panel(
            rgb[t],
            None if spatial_map is None else spatial_map[t],
            None if spectrogram is None else spectrogram[t],
        )
        if scale > 1:
            img = img.repeat(scale, 0).repeat(scale, 1)
        status = "" if outcome is None else str(outcome[t])
        color = {"success": (80, 255, 80), "failure": (255, 80, 80)}.get(status, (255, 255, 255))
        text = f"{title}  step {t}" + (f"  {status}" if status else "")
        out.append(caption(img, text.strip(), color))
    return np.stack(out)
