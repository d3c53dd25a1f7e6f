"""Test configuration: CPU only, 64-bit off, a `slow` marker (slow tests still run in CI) and
one persistent compilation cache per test session."""

import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import pytest  # noqa: E402

#: The session's compilation cache folder; set it to ``off`` to run the suite without one.
TEST_CACHE_ENV = "S2A2_TEST_COMPILATION_CACHE"
_OWNED: list[Path] = []


def _session_cache_dir() -> Path | None:
    """A fresh folder per test session, shared by its pytest-xdist workers (they inherit the
    variable the controlling process sets before it starts them), so a program one test
    compiled is read back by the others: the end-to-end tests build the same collection,
    training and evaluation programs, and many tests jit new closures of the same computation,
    which JAX's in-memory cache does not recognize. The process that made it removes it."""
    given = os.environ.get(TEST_CACHE_ENV, "").strip()
    if given.lower() in ("0", "off", "false", "no"):
        return None
    if given:
        return Path(given)
    folder = Path(tempfile.mkdtemp(prefix="s2a2_test_jax_cache_"))
    os.environ[TEST_CACHE_ENV] = str(folder)
    _OWNED.append(folder)
    return folder


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: heavy tests (still run in CI)")
    folder = _session_cache_dir()
    if folder is not None:
        from s2a2_jax import run

        # Before anything compiles; train.main's own call then reuses this folder, not the
        # user's cache.
        os.environ[run.CACHE_ENV] = str(folder)
        run.enable_compilation_cache(folder)


def pytest_collection_modifyitems(session, config, items):
    """The modules that hold a ``slow`` test run first, each module's tests kept together and in
    their order (module fixtures are built once per worker as before). pytest-xdist hands tests
    to its workers in this order, so the minutes-long tests start early and the suite ends on
    short ones instead of one worker finishing a long test alone."""
    heavy = {item.module.__name__ for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.module.__name__ not in heavy)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """``-n N`` (``--dist load``) hands out whole modules: pytest-xdist's load scheduler sends
    runs of consecutive tests, each run's end extended here to the end of its module. Split
    between the workers, a module's fixtures are built on each of them (test_export's
    ``exported``: minutes of compiling and exporting, built a second time for the module's last
    tests once the first worker's initial share ended inside the module); kept together, once.
    The order and the dynamic balance (how many tests each worker is sent, when) stay xdist's."""
    if config.getvalue("dist") != "load":
        return None
    from xdist.scheduler import LoadScheduling

    class ModuleLoadScheduling(LoadScheduling):
        def _send_tests(self, node, num):
            module = lambda i: self.collection[self.pending[i]].split("::", 1)[0]
            if 0 < num < len(self.pending):
                last = module(num - 1)
                while num < len(self.pending) and module(num) == last:
                    num += 1
            super()._send_tests(node, num)

    return ModuleLoadScheduling(config, log)


def pytest_unconfigure(config):
    for folder in _OWNED:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="session")
def rng():
    import numpy as np

    return np.random.default_rng(0)
