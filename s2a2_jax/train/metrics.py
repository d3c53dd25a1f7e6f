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
