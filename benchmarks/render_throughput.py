"""Camera renders per second of the JAX ray-cast renderer (``envs.render``) vs. MuJoCo C.

One render = both cameras (``front``, ``side``) of one environment state at H x W, RGB uint8
(``envs.camera.render_data``), batched with ``jax.vmap`` (GPU) or ``jax.lax.map`` (CPU, where the
measured vmap penalty makes a sequential loop inside one program faster); ``--batch-mode``
chooses, ``auto`` picks by backend. States are 8 distinct random arm/object poses (C
``mj_forward``) tiled to the batch: the cost does not depend on the pose.

References, in the same process, one state at a time on one CPU thread:
- ``mj_multiRay``: MuJoCo C casting the same rays (first-hit geom, distance and normal) for
  both cameras: the same work as the JAX renderer minus shading;
- ``mujoco.Renderer``: MuJoCo's OpenGL renderer (RGB, both cameras) when an OpenGL context can be
  made (``MUJOCO_GL=egl`` is set here unless already set; software EGL on a CPU-only machine).

Usage::

    python benchmarks/render_throughput.py                                    # quick CPU
    python benchmarks/render_throughput.py --batches 1,64,512,4096 --methods scan,grouped  # GPU
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from benchmarks._harness import parse_batches, print_table, time_fn, write_json  # noqa: E402

R = importlib.import_module("envs.camera")


def load_model(task: str):
    """The task's model (``envs.make(task).mj_model``), else the full scene."""
    try:
        import envs

        return envs.make(task).mj_model, task
    except ImportError:
        from envs import scene

        return scene.load_mj_model(), "scene"


def random_datas(m, n: int, seed: int = 0) -> list:
    from envs import scene

    rng = np.random.default_rng(seed)
    ids = scene.scene_ids(m)
    out = []
    for i in range(n):
        d = mujoco.MjData(m)
        if i == 0:
            q = np.asarray(scene.HOME_QPOS)
        else:
            q = np.concatenate(
                [rng.uniform(scene.Q_MIN, scene.Q_MAX), rng.uniform(0, scene.FINGER_MAX_M, 2)]
            )
        d.qpos[list(ids.arm_qpos + ids.finger_qpos)] = q
        for adr in ids.obj_qpos:
            d.qpos[adr : adr + 3] = [
                rng.uniform(*scene.SPAWN_X_M),
                rng.uniform(*scene.SPAWN_Y_M),
                scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M,
            ]
        mujoco.mj_forward(m, d)
        out.append(d)
    return out


def parse_sizes(text: str) -> list[tuple[int, int]]:
    try:
        out = [tuple(int(v) for v in s.lower().split("x")) for s in text.split(",") if s.strip()]
    except ValueError as e:
        raise ValueError(f"--sizes must look like 96x96,224x224, got {text!r}") from e
    if not out or any(len(s) != 2 or min(s) < 1 for s in out):
        raise ValueError(f"--sizes must look like 96x96,224x224, got {text!r}")
    return out


def time_jax(m, datas, batch, size, method, mode, n_repeat):
    one = [mjx.put_data(m, d) for d in datas]
    reps = -(-batch // len(one))
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *one)
    batch_data = jax.tree.map(lambda x: jnp.concatenate([x] * reps)[:batch], stacked)
    fn = lambda d: R.render_data(m, d, size, method=method)
    if mode == "vmap":
        f = jax.jit(jax.vmap(fn))
    else:
        f = jax.jit(lambda b: jax.lax.map(fn, b))
    return time_fn(f, batch_data, n_repeat=n_repeat, n_warmup=1)


def time_mj_multiray(m, datas, size, n_states: int = 4) -> float:
    """Seconds per render (both cameras) with mj_multiRay, one thread."""
    spec = R.build_spec(m)
    u, v = R.pixel_rays(spec.cam_fovy_deg, size)
    h, w = size
    group = np.asarray(R.DEFAULT_GEOMGROUP, np.uint8)
    n = h * w
    gid, dist, nrm = np.zeros(n, np.int32), np.zeros(n), np.zeros(3 * n)
    t0 = time.perf_counter()
    for d in datas[:n_states]:
        for c, cam in enumerate(spec.cam_ids):
            d_cam = np.stack(np.broadcast_arrays(u[c][None], v[c][:, None], -np.ones((h, 1))), -1)
            vec = d_cam.reshape(-1, 3) @ d.cam_xmat[cam].reshape(3, 3).T
            vec /= np.linalg.norm(vec, axis=-1, keepdims=True)
            pnt = d.cam_xpos[cam].copy()
            mujoco.mj_multiRay(m, d, pnt, vec.reshape(-1), group, 1, -1, gid, dist, nrm, n, 1e10)
    return (time.perf_counter() - t0) / n_states


def time_gl(m, datas, size, n_states: int = 8) -> float | None:
    """Seconds per render (both cameras) with mujoco.Renderer, or None without OpenGL."""
    try:
        r = mujoco.Renderer(m, size[0], size[1])
    except Exception as e:  # no OpenGL context on this machine
        print(f"mujoco.Renderer unavailable ({type(e).__name__}: {e}); GL reference skipped")
        return None
    try:
        for d in datas[:1]:
            for cam in R.CAMERAS:
                r.update_scene(d, cam)
                r.render()
        t0 = time.perf_counter()
        for d in datas[:n_states]:
            for cam in R.CAMERAS:
                r.update_scene(d, cam)
                r.render()
        return (time.perf_counter() - t0) / min(n_states, len(datas))
    finally:
        r.close()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batches", default="1,4,16", help="comma-separated batch sizes")
    p.add_argument("--sizes", default="96x96,224x224", help="image sizes HxW, comma-separated")
    p.add_argument("--methods", default="scan", help="nearest-hit search: scan, grouped")
    p.add_argument("--batch-mode", default="auto", choices=["auto", "vmap", "map"])
    p.add_argument("--task", default="li", help="task whose model is rendered")
    p.add_argument("--n-repeat", type=int, default=5)
    args = p.parse_args(argv)
    batches = parse_batches(args.batches)
    sizes = parse_sizes(args.sizes)
    methods = [s.strip() for s in args.methods.split(",") if s.strip()]
    mode = args.batch_mode
    if mode == "auto":
        mode = "map" if jax.default_backend() == "cpu" else "vmap"

    m, model_name = load_model(args.task)
    datas = random_datas(m, 8)
    n_geoms = len(R.build_spec(m).geom_ids)
    refs = {}
    for size in sizes:
        refs[size] = {
            "mj_multiRay_s": time_mj_multiray(m, datas, size),
            "gl_s": time_gl(m, datas, size),
        }

    rows, results = [], []
    for size in sizes:
        ref_ray, ref_gl = refs[size]["mj_multiRay_s"], refs[size]["gl_s"]
        for method in methods:
            for b in batches:
                try:
                    t = time_jax(m, datas, b, size, method, mode, args.n_repeat)
                except Exception as e:  # e.g. out of device memory at the largest sizes
                    print(f"{size} {method} batch {b}: failed: {type(e).__name__}: {e}"[:300])
                    results.append(dict(size=size, method=method, batch=b, error=repr(e)[:300]))
                    continue
                rps = b / t["median_s"]
                row = dict(
                    size=list(size), method=method, batch=b, mode=mode, renders_per_s=rps,
                    rays_per_s=rps * 2 * size[0] * size[1], **t,
                    speedup_vs_mj_multiray=rps * ref_ray,
                    speedup_vs_gl=(rps * ref_gl) if ref_gl else None,
                )  # fmt: skip
                results.append(row)
                rows.append([
                    f"{size[0]}x{size[1]}", method, b, rps, rps * 2 * size[0] * size[1] / 1e6,
                    t["compile_s"], 1 / ref_ray, (1 / ref_gl) if ref_gl else "-",
                    rps * ref_ray,
                ])  # fmt: skip
    print_table(
        f"envs.render: renders/s (2 cameras) of {model_name} ({n_geoms} geoms), batch via {mode}",
        ["size", "method", "B", "renders/s", "Mray/s", "compile_s", "C ray r/s", "C GL r/s",
         "x C ray"],
        rows,
    )  # fmt: skip
    write_json(
        "render_throughput",
        dict(
            model=model_name,
            n_geoms=n_geoms,
            batch_mode=mode,
            references={f"{s[0]}x{s[1]}": v for s, v in refs.items()},
            results=results,
        ),
    )


if __name__ == "__main__":
    main()
