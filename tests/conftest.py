"""Test configuration: CPU only, 64-bit off, a `slow` marker (slow tests still run in CI)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import pytest  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: heavy tests (still run in CI)")


@pytest.fixture(scope="session")
def rng():
    import numpy as np

    return np.random.default_rng(0)
