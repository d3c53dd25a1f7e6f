"""What a training run reports: metrics as JSON lines and TensorBoard event files (scalars,
images, histograms, through tensorboardX), and the console progress bar.

Layout under ``run_dir``: ``metrics.jsonl`` (every seed's lines) and one TensorBoard run per
seed, ``tb/seed_<s>/``. Only process 0 of a multi-process run writes.
"""

from __future__ import annotations

import itertools
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from s2a2_jax.train.configio import to_jsonable

#: Makes event-file names unique within a process (tensorboardX names them by the second).
_FILE_NUMBER = itertools.count()


def _summary_writer_class() -> type:
    """``tensorboardX.SummaryWriter``, imported without importing torch.

    tensorboardX imports torch, when installed, only for a type alias; blocking that import
    spares a JAX training process the time and memory of loading torch.
    """
    if "torch" in sys.modules or "tensorboardX" in sys.modules:
        from tensorboardX import SummaryWriter

        return SummaryWriter
    sys.modules["torch"] = None  # type: ignore[assignment]  # `import torch` -> ImportError
    try:
        from tensorboardX import SummaryWriter
    finally:
        del sys.modules["torch"]
    return SummaryWriter


def _as_uint8_image(name: str, image: Any) -> np.ndarray:
    """(H, W) or (H, W, 1 | 3) array -> (H, W, 3) uint8; floats scaled from their min..max."""
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in (1, 3):
        raise ValueError(f"image {name!r} must be (H, W) or (H, W, 3), got shape {np.shape(image)}")
    if a.dtype != np.uint8:
        a = a.astype(np.float64)
        finite = np.isfinite(a)
        lo, hi = (a[finite].min(), a[finite].max()) if finite.any() else (0.0, 0.0)
        a = (a - lo) / (hi - lo) if hi > lo else np.zeros_like(a)
        a = np.round(np.where(finite, a, 0.0) * 255.0).astype(np.uint8)
    return np.repeat(a, 3, axis=-1) if a.shape[-1] == 1 else a


class MetricsLogger:
    """JSON lines (``metrics.jsonl``) plus one TensorBoard run per seed (``tb/seed_<s>``).

    Each JSON line: ``{"kind": "train" | "eval", "step": int, "seed": int, "phase": str,
    <metric>: float, ...}``. Numeric scalars also go to TensorBoard as ``<kind>/<metric>``.
    Only process 0 writes. On resume, lines past the resumed step are dropped so the file has
    one history, and TensorBoard is told to discard the old events past it. Events reach the
    disk within seconds; :meth:`close` writes everything. Usable as a context manager.

    Args:
        run_dir: the run's output folder (created).
        seeds: the run's integer seeds, in the order of the seed axis of logged values.
        tensorboard: write TensorBoard event files (else only ``metrics.jsonl``; images and
            histograms are then dropped).
        resume_step: the step a resumed run restarts from; None starts a fresh file.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        seeds: Sequence[int],
        tensorboard: bool = True,
        resume_step: int | None = None,
    ):
        self.enabled = jax.process_index() == 0
        self.run_dir = Path(run_dir)
        self.seeds = list(seeds)
        self.path = self.run_dir / "metrics.jsonl"
        self._tb: dict[int, Any] = {}
        if not self.enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.path.exists():
            kept = [
                line
                for line in self.path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= resume_step
            ]
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)
        elif resume_step is None and self.path.exists():
            self.path.unlink()
        self._f = open(self.path, "a")  # noqa: SIM115 (kept open for the run)
        self.tracker = Tracker.from_env(self.run_dir, resume=resume_step is not None)
        if tensorboard:
            writer = _summary_writer_class()
            self._tb = {
                s: writer(
                    logdir=str(self.run_dir / "tb" / f"seed_{s}"),
                    purge_step=None if resume_step is None else resume_step + 1,
                    flush_secs=5,
                    filename_suffix=f".{os.getpid()}.{next(_FILE_NUMBER)}",
                )
                for s in self.seeds
            }

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def log(
        self,
        kind: str,
        step: int,
        phase: str,
        per_seed: Mapping[str, Any],
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """Writes one line per seed.

        Args:
            kind: ``"train"`` or ``"eval"`` (any string; the TensorBoard tag prefix).
            step: the optimizer steps completed.
            phase: the training phase's name.
            per_seed: ``{name: (S,) values}``, or values shared by all seeds; numeric scalars go
                to TensorBoard too, anything else to the JSON line only.
            extra: JSON values written as is into every line (not to TensorBoard).
        """
        if not self.enabled:
            return
        for i, s in enumerate(self.seeds):
            rec: dict[str, Any] = {"kind": kind, "step": int(step), "seed": s, "phase": phase}
            for k, v in per_seed.items():
                a = np.asarray(v)
                x = a.reshape(-1)[i] if a.ndim and a.size == len(self.seeds) else a
                if np.ndim(x) == 0 and np.issubdtype(np.asarray(x).dtype, np.number):
                    rec[k] = float(x)
                    if s in self._tb:
                        self._tb[s].add_scalar(f"{kind}/{k}", rec[k], int(step))
                else:
                    rec[k] = to_jsonable(x)
            rec.update(extra or {})
            self._f.write(json.dumps(rec, allow_nan=True) + "\n")
            if self.tracker is not None:
                nums = {f"{kind}/{k}/seed_{s}": v for k, v in rec.items() if _is_metric(k, v)}
                self.tracker.log(nums, int(step))
        self._f.flush()

    def _writer(self, seed: int | None) -> Any:
        """The TensorBoard writer of ``seed`` (None: the first seed); None when not writing."""
        seed = self.seeds[0] if seed is None else seed
        if seed not in self.seeds:
            raise ValueError(f"seed {seed} is not a seed of this run; valid: {self.seeds}")
        return self._tb.get(seed)

    def images(self, step: int, images: Mapping[str, Any], *, seed: int | None = None) -> None:
        """Writes images (acoustic maps, spectrograms, camera frames) to TensorBoard.

        Args:
            step: the optimizer steps completed.
            images: ``{tag: (H, W) or (H, W, 3) array}``; uint8 is shown as is, any other dtype
                scaled from its own finite min..max to black..white (NaN/Inf black).
            seed: the seed whose TensorBoard run gets the images (None: the first seed).

        Raises:
            ValueError: an image of another shape, or a seed not in the run.
        """
        writer = self._writer(seed) if self.enabled else None
        for name, image in images.items():
            hwc = _as_uint8_image(name, image)
            if writer is not None:
                writer.add_image(name, hwc, int(step), dataformats="HWC")

    def histogram(self, step: int, name: str, values: Any, *, seed: int | None = None) -> None:
        """Writes a histogram of ``values`` (any shape; NaN/Inf dropped) to TensorBoard.

        Args:
            step: the optimizer steps completed.
            name: the tag.
            values: array of numbers; nothing is written when no finite value is left.
            seed: the seed whose TensorBoard run gets it (None: the first seed).
        """
        writer = self._writer(seed) if self.enabled else None
        a = np.asarray(values, np.float64).reshape(-1)
        a = a[np.isfinite(a)]
        if writer is not None and a.size:
            writer.add_histogram(name, a, int(step))

    def close(self) -> None:
        """Writes out and closes every file (idempotent)."""
        if self.enabled and not self._f.closed:
            self._f.close()
            for w in self._tb.values():
                w.close()
            if self.tracker is not None:
                self.tracker.finish()


def _is_metric(key: str, value: Any) -> bool:
    return key not in ("step", "seed", "time_unix") and isinstance(value, float)


#: Environment variable choosing an experiment tracker for :class:`MetricsLogger`.
TRACKER_ENV = "S2A2_TRACKER"


class Tracker:
    """An optional experiment tracker beside ``metrics.jsonl`` and TensorBoard: ``trackio``
    (local-first) or ``wandb`` in offline mode, chosen by ``$S2A2_TRACKER``. The run id is kept
    in ``<run>/tracker.json``, so a resumed run continues the same tracked run.

    Args:
        backend: ``"trackio"`` or ``"wandb"``.
        run_dir: the run folder (its name is the tracked run's name).
        resume: continue the run id stored in ``tracker.json`` (else a new id is stored).

    Raises:
        ValueError: an unknown backend.
        ImportError: the backend's package is not installed.
    """

    BACKENDS = ("trackio", "wandb")

    def __init__(self, backend: str, run_dir: Path, resume: bool = False):
        import uuid

        from s2a2_jax.vocab import check_choice

        self.backend = check_choice("tracker", backend, self.BACKENDS)
        path = Path(run_dir) / "tracker.json"
        rec = json.loads(path.read_text()) if resume and path.is_file() else {}
        if rec.get("backend") != backend:
            rec = {"backend": backend, "run_id": uuid.uuid4().hex[:12], "name": Path(run_dir).name}
            path.write_text(json.dumps(rec))
        self.run_id = rec["run_id"]
        if backend == "wandb":
            import wandb

            self._run = wandb.init(
                project="s2a2-jax",
                name=rec["name"],
                id=self.run_id,
                resume="allow",
                mode="offline",
                dir=str(run_dir),
            )
            self._log = self._run.log
        else:
            import trackio

            trackio.init(project="s2a2-jax", name=f"{rec['name']}-{self.run_id}", resume="allow")
            self._run = trackio
            self._log = trackio.log

    @classmethod
    def from_env(cls, run_dir: Path, resume: bool = False) -> Tracker | None:
        """The tracker ``$S2A2_TRACKER`` asks for, or None when it is unset or empty."""
        backend = os.environ.get(TRACKER_ENV, "").strip()
        return cls(backend, run_dir, resume) if backend else None

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        if metrics:
            self._log(dict(metrics), step=step)

    def finish(self) -> None:
        self._run.finish()


def frame_grid(frames: np.ndarray, n: int = 16, cols: int = 4) -> np.ndarray:
    """(T, H, W, 3) uint8 -> one (rows H, cols W, 3) image of ``n`` evenly spaced frames (a video
    shown as a still where TensorBoard cannot encode videos)."""
    frames = np.asarray(frames)
    idx = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))
    pick = list(frames[idx])
    while len(pick) % cols:
        pick.append(np.zeros_like(pick[0]))
    rows = [np.concatenate(pick[i : i + cols], axis=1) for i in range(0, len(pick), cols)]
    return np.concatenate(rows, axis=0)


def write_media(
    run_dir: str | os.PathLike,
    seed: int,
    step: int,
    *,
    images: Mapping[str, Any] | None = None,
    videos: Mapping[str, np.ndarray] | None = None,
    histograms: Mapping[str, Any] | None = None,
    fps: int = 30,
) -> None:
    """Writes one evaluation's media to TensorBoard, beside the training scalars of ``seed``
    (``run_dir/tb/seed_<seed>``, in an event file of its own).

    Args:
        run_dir: the run folder.
        seed: the seed whose TensorBoard run gets the media.
        step: the checkpoint's step.
        images: ``{tag: (H, W) or (H, W, 3)}`` (as :meth:`MetricsLogger.images`).
        videos: ``{tag: (T, H, W, 3) uint8}``: a TensorBoard video when moviepy is installed,
            else a still grid of 16 frames (:func:`frame_grid`) under ``<tag>_frames``.
        histograms: ``{tag: values}`` (NaN/Inf dropped).
        fps: frame rate of the videos.
    """
    if jax.process_index() != 0:
        return
    writer = _summary_writer_class()(
        logdir=str(Path(run_dir) / "tb" / f"seed_{seed}"),
        filename_suffix=f".media.{os.getpid()}.{next(_FILE_NUMBER)}",
    )
    try:
        for name, image in (images or {}).items():
            writer.add_image(name, _as_uint8_image(name, image), int(step), dataformats="HWC")
        for name, clip in (videos or {}).items():
            clip = np.asarray(clip, np.uint8)
            try:
                import moviepy  # noqa: F401  (tensorboardX encodes videos with it)

                writer.add_video(name, clip[None], int(step), fps=fps, dataformats="NTHWC")
            except ImportError:
                writer.add_image(f"{name}_frames", frame_grid(clip), int(step), dataformats="HWC")
        for name, values in (histograms or {}).items():
            a = np.asarray(values, np.float64).reshape(-1)
            a = a[np.isfinite(a)]
            if a.size:
                writer.add_histogram(name, a, int(step))
    finally:
        writer.close()


def progress_bar(enabled: bool):
    """A rich progress bar with steps done, rate (step/s), elapsed time and ETA, and a free
    ``info`` field (``progress.add_task(name, total=..., info="")``). Shows nothing unless
    ``enabled``."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class RateColumn(ProgressColumn):
        def render(self, task):
            speed = task.finished_speed or task.speed
            return Text("-- step/s" if speed is None else f"{speed:.2f} step/s")

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        disable=not enabled,
    )
