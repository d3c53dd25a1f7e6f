"""Shared pieces of the adversarial suite: the tiny trainer policy of tests/s2a2_jax/train and
the synthetic dataset writer of tests/s2a2_jax/data (no simulator), imported by path."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(TESTS / "s2a2_jax" / "train"))  # tiny_policy


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


#: tests/s2a2_jax/data/conftest.py: ``make(tmp_path, lengths, task, size)``, ``episode(rng, t)``.
data_fixtures = _load("adversarial_data_fixtures", TESTS / "s2a2_jax" / "data" / "conftest.py")


@pytest.fixture
def make_dataset(tmp_path):
    """``make_dataset(**kw)``: a complete synthetic dataset folder and its episodes."""
    return lambda **kw: data_fixtures.make(tmp_path, **kw)
