"""The data package stays light: no simulator, audio, pipeline or jax at import; the schema is a
leaf of the standard library."""

import ast
import subprocess
import sys
from pathlib import Path

import s2a2_jax.data.schema as schema

FORBIDDEN = ("jax", "mujoco", "torch", "envs", "audio", "policies", "s2a2_jax.pipeline")
CHECK = """
import sys
import s2a2_jax.data
bad = [m for m in {forbidden!r} if m in sys.modules]
assert not bad, f"import s2a2_jax.data imported {{bad}}"
"""


def test_data_package_imports_no_simulator_audio_or_jax():
    code = CHECK.format(forbidden=FORBIDDEN)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


def test_schema_is_a_leaf():
    """schema.py imports the standard library, numpy and the stdlib-only vocabulary alone."""
    tree = ast.parse(Path(schema.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module != "s2a2_jax.vocab":
            imported.add((node.module or "").split(".")[0])
    outside = sorted(m for m in imported if m not in sys.stdlib_module_names and m != "numpy")
    assert not outside, f"schema.py imports {outside}"
