"""Re-featurization: a dataset's acoustic features recomputed for another front-end, without
running physics or cameras again.

The acoustics of an episode are a pure function of what the dataset keeps: each step's source
position and activity (``source_pos.npy``, ``source_active.npy``), the episode's sound id and the
point of the looped sound it started at (``sound_id``, ``sound_offset`` in its record), the room
and the arrays. :class:`Featurizer` renders the audio again through ``audio.room`` and runs the
front-end at the pipeline's update rate exactly as :class:`~s2a2_jax.pipeline.Pipeline` does
during collection (its pre-roll updates before step 0 with the source as reset, then update
``u`` at control step ``u * k``, ``k = 30 / audio_rate_hz``, with the source where it is at that
step; the features held in between), batched over episodes
(``jit(vmap(scan))``, one compiled shape). :func:`featurize` writes the result as a new dataset
next to the original: cameras, state, actions and the source track are hard-linked (copied where
links are not possible), the features are new, ``dataset.json`` names the config (``frontend``,
``audio_rate_hz`` and ``featurized``) and the statistics are recomputed. The original is only
read. A killed run resumes (recorded episodes are kept, the others are redone), and a source
extended since is completed.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from s2a2_jax import frontend_record
from s2a2_jax.data import atomic_json, compute_stats, quantize_frames, save_stats, write_chunked
from s2a2_jax.data.format import file_digests, stats_digest
from s2a2_jax.data.schema import (
    EPISODES_DIR,
    META_FILE,
    STEP_FIELDS,
    DatasetError,
    check_meta,
    episode_dir,
    episode_name,
    read_meta,
)

#: Stored fields a re-featurization keeps as they are (everything but the acoustic features).
KEPT_FIELDS = ("state", "action", "source_pos", "source_active", "rgb")
#: Stored fields it recomputes.
FEATURE_FIELDS = ("spatial_map", "spatial_map_range", "spectrogram", "spectrogram_range")


def n_updates(n_steps: int, steps_per_update: int) -> int:
    """Audio updates that cover ``n_steps`` control steps (one at step 0, then every
    ``steps_per_update``)."""
    return -(-int(n_steps) // int(steps_per_update))


class Featurizer:
    """The audio of episodes rendered again through a pipeline's room, arrays and front-end.

    Args:
        pipeline: a :class:`~s2a2_jax.pipeline.Pipeline` whose room, geometry, front-end,
            sounds and update rate the features are computed with (its environment is unused).
        n_steps: control steps of the longest episode to featurize (the compiled shape).
    """

    def __init__(self, pipeline, n_steps: int):
        from audio import room as room_lib

        self.pipe = pipeline
        self.k = int(pipeline.obs_config.steps_per_audio_update)
        self.n_updates = n_updates(n_steps, self.k)
        self.n_steps = self.n_updates * self.k
        fs = pipeline.room.fs
        # The pipeline's ring buffer: a whole number of hops >= the front-end's window.
        n_hops = -(-pipeline.window_samples // pipeline.hop)
        self._room_lib = room_lib
        self._stream0 = room_lib.init_stream(
            pipeline.room,
            pipeline.geometry.mic_pos,
            hop=pipeline.hop,
            window_s=n_hops * pipeline.hop / fs,
        )
        self._fe0 = pipeline.frontend.init(None)
        self._batched = jax.jit(jax.vmap(self.episode_updates))

    def episode_updates(self, source_pos, source_active, sound_id, sound_offset) -> dict:
        """The quantized features of every audio update of one episode (pure, jittable).

        Args:
            source_pos: (n_steps, 3) float32 source position (m) at each control step.
            source_active: (n_steps,) bool whether the source sounds at each step.
            sound_id: () int32 the episode's sound.
            sound_offset: () int32 the start sample in the looped sound.

        Returns:
            ``spatial_map`` uint8 (U, H, W, N), ``spatial_map_range`` float32 (U, N, 2),
            ``spectrogram`` uint8 (U, H, W), ``spectrogram_range`` float32 (U, 2), with
            ``U = n_updates``; update ``u`` holds for steps ``u k .. u k + k - 1``.
        """
        pipe, rl = self.pipe, self._room_lib
        hop, n = pipe.hop, pipe.sounds.shape[1]
        # The pipeline's pre-roll first: its updates before step 0 with the scene as reset.
        pre = pipe.preroll_hops
        pos = source_pos[:: self.k][: self.n_updates]
        act = source_active[:: self.k][: self.n_updates]
        pos = jnp.concatenate([jnp.repeat(pos[:1], pre, 0), pos])
        act = jnp.concatenate([jnp.repeat(act[:1], pre, 0), act])

        def body(carry, xs):
            stream, fe = carry
            u, p, a = xs
            idx = (sound_offset + u * hop + jnp.arange(hop)) % n
            stream, _ = rl.render_block(pipe.room, stream, p, a, pipe.sounds[sound_id, idx])
            window = rl.read_window(stream)[:, -pipe.window_samples :]
            fe, feats = pipe.frontend.update(fe, window)
            smap, smap_rng = quantize_frames(
                feats["spatial_map"].astype(jnp.float32), channels_last=True
            )
            spec, spec_rng = quantize_frames(
                feats["spectrogram"].astype(jnp.float32), channels_last=False
            )
            out = {
                "spatial_map": smap,
                "spatial_map_range": smap_rng,
                "spectrogram": spec,
                "spectrogram_range": spec_rng,
            }
            return (stream, fe), out

        us = jnp.arange(-pre, self.n_updates, dtype=jnp.int32)
        _, out = jax.lax.scan(body, (self._stream0, self._fe0), (us, pos, act))
        return jax.tree.map(lambda x: x[pre:], out)

    def __call__(self, source_pos, source_active, sound_id, sound_offset) -> dict[str, np.ndarray]:
        """:meth:`episode_updates` of a batch, on the default device.

        Args:
            source_pos: (B, n_steps, 3); source_active: (B, n_steps); sound_id, sound_offset:
                (B,) (shorter episodes padded to ``n_steps`` with their last step).

        Returns:
            Host arrays with a leading B axis.
        """
        out = self._batched(
            jnp.asarray(source_pos, jnp.float32),
            jnp.asarray(source_active, bool),
            jnp.asarray(sound_id, jnp.int32),
            jnp.asarray(sound_offset, jnp.int32),
        )
        return jax.device_get(out)

    def per_step(self, updates: dict[str, np.ndarray], length: int) -> dict[str, np.ndarray]:
        """One episode's per-update features (no batch axis) held over its ``length`` steps."""
        u = np.arange(int(length)) // self.k
        return {name: np.asarray(v)[u] for name, v in updates.items()}


def sound_offset_of(pipeline, record: dict[str, Any], seed: int) -> int:
    """The start sample in the looped sound of a stored episode: its record's
    ``sound_offset``, or (a dataset collected before records held it) the one
    ``pipeline.reset`` draws for attempt ``record["index"]`` of a collection seeded ``seed``."""
    if "sound_offset" in record:
        return int(record["sound_offset"])
    key = jax.random.fold_in(jax.random.key(int(seed)), int(record["index"]))
    return int(_offset_fn(pipeline)(key))


_OFFSET_FNS: dict[int, Any] = {}


def _offset_fn(pipeline):
    # Only the offset is returned, so XLA drops the reset's physics and audio.
    if id(pipeline) not in _OFFSET_FNS:
        _OFFSET_FNS[id(pipeline)] = jax.jit(lambda k: pipeline.reset(k).sound_offset)
    return _OFFSET_FNS[id(pipeline)]


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _field_file(name: str) -> str:
    return f"{name}.chk" if STEP_FIELDS[name][1] else f"{name}.npy"


def _write_featurized(src_root: Path, dst_root: Path, index: int, feats: dict) -> Path:
    """One episode folder of the variant, written under a temporary name and renamed."""
    final = episode_dir(dst_root, index)
    tmp = dst_root / EPISODES_DIR / f".tmp-{episode_name(index)}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    src = episode_dir(src_root, index)
    for name in KEPT_FIELDS:
        _link_or_copy(src / _field_file(name), tmp / _field_file(name))
    for name in FEATURE_FIELDS:
        arr = np.asarray(feats[name]).astype(STEP_FIELDS[name][0], copy=False)
        if STEP_FIELDS[name][1]:
            write_chunked(tmp / _field_file(name), arr)
        else:
            np.save(tmp / _field_file(name), arr)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def featurize(
    src_root: str | os.PathLike,
    dst_root: str | os.PathLike,
    pipeline,
    *,
    config: dict[str, Any] | None = None,
    batch: int = 8,
    progress: bool = False,
) -> Path:
    """Writes the dataset at ``src_root`` with its acoustic features recomputed by
    ``pipeline`` into ``dst_root`` (see the module doc); ``src_root`` is only read.

    Args:
        src_root: a complete dataset folder (any front-end; its source track is what counts).
        dst_root: the new dataset's folder (created; a partial one from a killed run of the
            same config is continued).
        pipeline: the :class:`~s2a2_jax.pipeline.Pipeline` of the new front-end config.
        config: what to record as the config asked for (e.g. the run's ``--audio.*``
            settings); stored under ``featurized.config``.
        batch: episodes rendered at once.
        progress: print one line per batch.

    Returns:
        ``dst_root``.

    Raises:
        DatasetError: ``src_root`` holds no complete dataset, ``dst_root`` is ``src_root``, or
            ``dst_root`` holds a dataset of another source or config.
        ValueError: ``batch < 1``.
    """
    src_root, dst_root = Path(src_root), Path(dst_root)
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if src_root.resolve() == dst_root.resolve():
        raise DatasetError(f"{dst_root}: re-featurization must write a new folder, not its source")
    src_path = src_root / META_FILE
    if not src_path.is_file():
        raise DatasetError(f"{src_path}: no dataset to re-featurize (run --stage collect first)")
    src = read_meta(src_path)
    check_meta(src, src_path)
    if not src.get("complete"):
        raise DatasetError(f"{src_path}: the source dataset is incomplete (finish collecting it)")
    info = {
        "source": src_root.name,
        "source_audio_rate_hz": src.get("audio_rate_hz"),
        "audio_rate_hz": int(pipeline.obs_config.audio_rate_hz),
        "config": config or {},
        "room": {
            "size_m": list(pipeline.room.size_m),
            "absorption": float(pipeline.room.absorption),
            "max_order": int(pipeline.room.max_order),
            "fs": int(pipeline.room.fs),
        },
    }
    meta = _open_variant(src, dst_root, info, pipeline)
    done = {e["index"] for e in meta["episodes"]}
    todo = [e for e in src["episodes"] if e["index"] not in done]
    if not todo and meta.get("complete"):
        return dst_root
    meta["complete"] = False
    t0 = time.perf_counter()
    if todo:
        n_steps = max(e["length"] for e in src["episodes"])
        fz = Featurizer(pipeline, n_steps)
        for b0 in range(0, len(todo), batch):
            recs = todo[b0 : b0 + batch]
            inputs = [_episode_inputs(src_root, fz, r, src.get("seed", 0)) for r in recs]
            inputs += [inputs[-1]] * (batch - len(inputs))  # one compiled batch shape
            ups = fz(*(np.stack(x) for x in zip(*inputs, strict=True)))
            for j, rec in enumerate(recs):
                one = fz.per_step({k: v[j] for k, v in ups.items()}, rec["length"])
                path = _write_featurized(src_root, dst_root, rec["index"], one)
                new = dict(rec)
                new["sound_offset"] = int(inputs[j][3])
                new["bytes"] = int(sum(f.stat().st_size for f in path.iterdir()))
                if "files" in rec:
                    new["files"] = file_digests(path)
                meta["episodes"].append(new)
            meta["episodes"].sort(key=lambda e: e["index"])
            atomic_json(dst_root / META_FILE, meta)
            if progress:
                print(f"featurize {dst_root.name}: {len(meta['episodes'])}/{len(src['episodes'])}")
    save_stats(dst_root, compute_stats(dst_root, meta["episodes"]))
    if "stats_digest" in src:
        meta["stats_digest"] = stats_digest(dst_root, meta["episodes"])
    meta["featurized"]["seconds"] = meta["featurized"].get("seconds", 0.0) + (
        time.perf_counter() - t0
    )
    meta["complete"] = True
    atomic_json(dst_root / META_FILE, meta)
    return dst_root


def _episode_inputs(src_root: Path, fz: Featurizer, rec: dict, seed: int) -> tuple:
    """``(source_pos (n_steps, 3), source_active (n_steps,), sound_id, sound_offset)`` of one
    stored episode, padded with its last step to the compiled length."""
    d = episode_dir(src_root, rec["index"])
    pos = np.load(d / "source_pos.npy")
    act = np.load(d / "source_active.npy")
    pad = fz.n_steps - len(pos)
    pos = np.concatenate([pos, np.repeat(pos[-1:], pad, 0)])
    act = np.concatenate([act, np.repeat(act[-1:], pad, 0)])
    offset = sound_offset_of(fz.pipe, rec, seed)
    return pos, act, np.int32(rec["sound_id"]), np.int32(offset)


def _open_variant(src: dict, dst_root: Path, info: dict, pipeline) -> dict:
    """The record of the variant to continue (same source and config), or a new one."""
    path = dst_root / META_FILE
    if path.is_file():
        meta = read_meta(path, hint="; delete the folder to start over")
        old = meta.get("featurized") or {}
        same = {k: old.get(k) for k in info} == info
        if not same:
            raise DatasetError(
                f"{path}: holds {'a collected dataset' if not old else 'features of'} "
                f"{ {k: old.get(k) for k in info} if old else '' }, this re-featurization asks "
                f"{info}; use another --data-dir or delete the folder"
            )
        recorded = {episode_name(e["index"]) for e in meta["episodes"]}
        eps = dst_root / EPISODES_DIR
        for d in eps.iterdir() if eps.is_dir() else ():
            if d.name not in recorded:
                shutil.rmtree(d) if d.is_dir() else d.unlink()
        return meta
    dst_root.mkdir(parents=True, exist_ok=True)
    meta = {k: v for k, v in src.items() if k not in ("episodes", "stats_digest")}
    meta.update(
        audio_rate_hz=info["audio_rate_hz"],
        audio_preroll=bool(pipeline.obs_config.audio_preroll),
        frontend=frontend_record.make(pipeline.audio_config, pipeline.geometry, None, "featurize"),
        featurized=dict(info),
        episodes=[],
        complete=False,
    )
    return meta
