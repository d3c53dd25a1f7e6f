"""Heavy imports stay lazy: audio pulls in neither torch nor mujoco; envs and policies no torch."""

import subprocess
import sys

import pytest

CHECK = """
import sys
import {mod}
bad = [m for m in {forbidden!r} if m in sys.modules]
assert not bad, f"import {mod} imported {{bad}}"
"""


@pytest.mark.parametrize(
    "mod, forbidden",
    [
        ("audio", ("torch", "mujoco")),
        ("audio.frontend", ("torch", "mujoco")),
        ("audio.room", ("torch", "mujoco")),
        ("envs", ("torch",)),
        ("policies", ("torch", "mujoco")),
        ("s2a2_jax.pipeline", ("torch",)),
    ],
)
def test_no_heavy_imports(mod, forbidden):
    code = CHECK.format(mod=mod, forbidden=forbidden)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
