"""Heavy imports stay lazy and the packages keep their layers.

* audio pulls in neither torch nor mujoco; envs and policies no torch (envs imports mujoco only
  inside ``envs.make``);
* ``envs`` never imports ``audio`` and ``audio`` never imports ``envs`` (``s2a2_jax.pipeline``
  joins them);
* only ``s2a2_jax.export`` imports torch (its twins; ``convert`` imports them on first use),
  except one lazy import inside ``policies.encoders``' weight-file reader, which reads a user's
  torchvision ``.pth`` ResNet-18 file (torch's own pickle format) only when one is given;
* every module of the four packages imports alone, and their imports (lazy ones too) form no
  circle.
"""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("s2a2_jax", "envs", "audio", "policies")

CHECK = """
import sys
import {mod}
bad = [m for m in {forbidden!r} if sys.modules.get(m) is not None]
assert not bad, f"import {mod} imported {{bad}}"
"""


@pytest.mark.parametrize(
    "mod, forbidden",
    [
        ("audio", ("torch", "mujoco")),
        ("audio.frontend", ("torch", "mujoco")),
        ("audio.room", ("torch", "mujoco")),
        ("envs", ("torch", "mujoco")),
        ("policies", ("torch", "mujoco")),
        ("s2a2_jax.pipeline", ("torch",)),
    ],
)
def test_no_heavy_imports(mod, forbidden):
    code = CHECK.format(mod=mod, forbidden=forbidden)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]


def _modules() -> list[str]:
    mods = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            mods.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return mods


def _allowed_torch(mod: str) -> bool:
    return mod.startswith("s2a2_jax.export.") and mod != "s2a2_jax.export.convert"


# Imports every module in a child forked from a parent that holds only third-party libraries
# (numpy, jax, flax), so each module starts from none of the project's modules loaded.
DRIVER = """
import json, os, sys
import numpy, jax, flax.nnx  # noqa: F401  (shared by every child; none of the project's)
mods = json.loads(sys.argv[1])
out = {}
for mod in mods:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            __import__(mod)
            seen = sorted(m for m in ("torch", "mujoco", "audio", "envs")
                          if sys.modules.get(m) is not None)
            msg = json.dumps({"ok": True, "seen": seen})
        except BaseException as e:  # noqa: BLE001
            msg = json.dumps({"ok": False, "error": f"{type(e).__name__}: {e}"})
        os.write(w, msg.encode())
        os.close(w)
        os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 65536):
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    out[mod] = json.loads(data)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def imported() -> dict:
    mods = _modules()
    r = subprocess.run(
        [sys.executable, "-c", DRIVER, json.dumps(mods)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_every_module_imports_alone_and_keeps_its_layer(imported):
    problems = []
    for mod, res in imported.items():
        if not res["ok"]:
            problems.append(f"{mod}: {res['error']}")
            continue
        seen = set(res["seen"])
        top = mod.split(".")[0]
        if top == "envs" and "audio" in seen:
            problems.append(f"{mod} imports audio")
        if top == "audio" and seen & {"envs", "mujoco", "torch"}:
            problems.append(f"{mod} imports {sorted(seen & {'envs', 'mujoco', 'torch'})}")
        if mod in ("envs", "audio", "policies") and "mujoco" in seen:
            problems.append(f"import {mod} imports mujoco")
        if "torch" in seen and not _allowed_torch(mod):
            problems.append(f"{mod} imports torch")
    assert not problems, "\n".join(problems)


def _imports(path: Path, top_level_only: bool) -> set[str]:
    """The project modules ``path`` imports (module level only, or anywhere in the file)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


#: Modules allowed one lazy (in-function) torch import: reading torchvision ``.pth`` weights.
LAZY_TORCH = frozenset({"policies.encoders"})


def test_static_layers_and_no_import_circle():
    mods = set(_modules())
    files = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    problems = []
    for mod, path in files.items():
        everywhere = _imports(path, top_level_only=False)
        tops = {n.split(".")[0] for n in everywhere}
        if mod.split(".")[0] == "envs" and "audio" in tops:
            problems.append(f"{mod} imports audio")
        if mod.split(".")[0] == "audio" and "envs" in tops:
            problems.append(f"{mod} imports envs")
        top_level = {n.split(".")[0] for n in _imports(path, top_level_only=True)}
        lazy_ok = mod in LAZY_TORCH and "torch" not in top_level
        if "torch" in tops and not mod.startswith("s2a2_jax.export") and not lazy_ok:
            problems.append(f"{mod} imports torch")
    assert not problems, "\n".join(problems)
    graph = {m: {n for n in _imports(p, False) if n in mods and n != m} for m, p in files.items()}
    # A package's __init__ importing its own submodules is how packages work, not a circle.
    for m in graph:
        graph[m] = {
            n for n in graph[m] if not (n.startswith(m + ".") and files[m].stem == "__init__")
        }
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n) :] + [n]
            if n not in state and (cycle := visit(n)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            pytest.fail("import circle: " + " -> ".join(cycle))
