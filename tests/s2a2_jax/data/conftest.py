"""Small synthetic datasets written through the dataset format (no simulator)."""

import numpy as np
import pytest

from s2a2_jax import data


def episode(rng, t, size=8):
    """Every stored field of a ``t``-step episode at ``size`` px, features as float frames."""
    return {
        "state": rng.normal(size=(t, 9)).astype(np.float32),
        "action": rng.normal(size=(t, 9)).astype(np.float32),
        "source_pos": rng.normal(size=(t, 3)).astype(np.float32),
        "source_active": rng.random(t) > 0.5,
        "rgb": rng.integers(0, 256, size=(t, 2, size, size, 3), dtype=np.uint8),
        # Float features in the pipeline's units (the simulation map peaks near 0.003).
        "spatial_map": (3e-3 * rng.random((t, size, size, 4))).astype(np.float32),
        "spectrogram": rng.random((t, size, size)).astype(np.float32),
    }


def make(tmp_path, lengths=(5, 7), task="li", size=8):
    """A complete dataset folder ``tmp_path / "ds"``; returns it and the episodes written."""
    rng = np.random.default_rng(0)
    root = tmp_path / "ds"
    eps, records = [], []
    for i, t in enumerate(lengths):
        ep = episode(rng, t, size)
        data.write_episode(root, i, ep)
        eps.append(ep)
        records.append({"index": i, "length": t, "seed": i, "success": True})
    meta = {
        "format": data.FORMAT,
        "version": data.VERSION,
        "task": task,
        "image_size": size,
        "episodes": records,
        "n_failed": 0,
    }
    data.atomic_json(root / "dataset.json", meta)
    data.save_stats(root, data.compute_stats(root, records))
    return root, eps


@pytest.fixture
def make_dataset(tmp_path):
    """``make_dataset(**kw)``: :func:`make` in the test's temporary folder."""
    return lambda **kw: make(tmp_path, **kw)


@pytest.fixture
def make_episode():
    """``make_episode(rng, t, size=8)``: :func:`episode`."""
    return episode
