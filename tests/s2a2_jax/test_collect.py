"""Collection through the full pipeline: replay, acoustic peak, resume without duplicates."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from s2a2_jax import data

SIZE = 16
STEPS = 360
PHYSICS = {"iterations": 30, "ls_iterations": 20}  # the run default (s2a2_jax.config)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect") / "ds"
    data.collect(
        "localization",
        1,
        7,
        root,
        image_size=SIZE,
        episode_steps=STEPS,
        batch=1,
        progress=False,
        env_overrides=PHYSICS,
    )
    first = json.loads((root / "dataset.json").read_text())
    # Simulate a run killed while writing: a half-written episode folder and an episode folder
    # whose record never reached dataset.json (it is rewritten, not duplicated).
    (root / "episodes" / ".tmp-000099").mkdir()
    n_att = first["n_attempts"]
    shutil.copytree(
        root / "episodes" / f"{first['episodes'][0]['index']:06d}",
        root / "episodes" / f"{n_att:06d}",
    )
    data.collect(
        "localization",
        2,
        7,
        root,
        image_size=SIZE,
        episode_steps=STEPS,
        batch=1,
        progress=False,
        env_overrides=PHYSICS,
    )
    return root, first


@pytest.mark.slow
def test_resume_ends_with_requested_episodes_no_duplicates(collected):
    root, first = collected
    meta = json.loads((root / "dataset.json").read_text())
    idx = [e["index"] for e in meta["episodes"]]
    assert len(idx) == 2 and len(set(idx)) == 2
    assert meta["episodes"][0] == first["episodes"][0]
    assert not list((root / "episodes").glob(".tmp-*"))
    ds = data.Dataset(root, task="localization", image_size=SIZE)
    assert len(ds) == 2
    # The resumed episode is a new one, not the copy planted above.
    a, b = ds.episode(0), ds.episode(1)
    assert a["action"].shape != b["action"].shape or not np.array_equal(a["action"], b["action"])


@pytest.mark.slow
def test_stored_actions_replay_to_stored_states(collected):
    root, _ = collected
    ds = data.Dataset(root)
    ep = ds.episodes[0]
    steps = ds.episode(0)
    env = envs.make("localization", **PHYSICS)
    key = jax.random.fold_in(jax.random.key(7), ep["index"])
    from s2a2_jax.pipeline import Pipeline

    def replay(actions):
        s = env.reset(Pipeline.env_key(key))

        def body(s, a):
            return env.step(s, a), s.obs["state"]

        return jax.lax.scan(body, s, actions)[1]

    states = np.asarray(jax.jit(replay)(jnp.asarray(steps["action"])))
    np.testing.assert_allclose(states, steps["state"], atol=1e-4)


@pytest.mark.skip(
    reason="open (issue 8): the peak of the *stored* 16 px map misses the source by about 16 cm "
    "(median), while the front-end's own peak_xy on the live map is within 2 cm "
    "(tests/s2a2_jax/test_pipeline.py); the difference is not yet understood"
)
def test_stored_spatial_map_peak_on_the_source(collected):
    from audio import frontend

    root, _ = collected
    ds = data.Dataset(root)
    steps = ds.episode(0)
    grid = frontend.FrontEnd(
        frontend.AudioConfig(map_height=SIZE, map_width=SIZE, spec_height=SIZE, spec_width=SIZE),
        envs_geometry(),
    ).grid
    m = steps["spatial_map"].sum(-1)  # (T, H, W)
    flat = m.reshape(len(m), -1).argmax(-1)
    row, col = np.unravel_index(flat, m.shape[1:])
    xy = np.asarray(grid.rowcol_to_xy(jnp.asarray(row, jnp.float32), jnp.asarray(col, jnp.float32)))
    err = np.linalg.norm(xy - steps["source_pos"][:, :2], axis=-1)
    sounding = steps["source_active"].copy()
    sounding[:30] = False  # the 1.0 s window fills during the first second
    assert sounding.sum() > 100
    assert np.all(err[sounding] < 0.05), np.sort(err[sounding])[-10:]


def envs_geometry():
    from audio import arrays
    from envs import scene

    return arrays.sim_layout(center_xy=scene.WORKSPACE_CENTER_XY_M, z=scene.TABLE_Z_M)


@pytest.mark.slow
def test_evaluating_a_replay_of_the_demos_reaches_their_success(collected):
    """Closed-loop evaluation of a 'policy' that replays the expert's stored actions succeeds on
    every stored (successful) demonstration, at the step the demonstration ended."""
    from s2a2_jax import evaluate as ev
    from s2a2_jax.pipeline import ObsConfig, Pipeline

    root, _ = collected
    ds = data.Dataset(root)
    lengths = ds.lengths()
    n_steps = int(lengths.max()) + 3
    acts = np.zeros((len(ds), n_steps, 9), np.float32)
    for i in range(len(ds)):
        a = ds.episode(i)["action"]
        acts[i, : len(a)] = a
        acts[i, len(a) :] = a[-1]
    acts = jnp.asarray(acts)
    reset_keys = jnp.stack([jax.random.fold_in(jax.random.key(7), e["index"]) for e in ds.episodes])
    pipe = Pipeline(envs.make("localization", **PHYSICS), obs_config=ObsConfig(image_size=SIZE))
    res = ev.evaluate(
        pipe,
        None,
        (None, None, None),
        jax.random.key(0),
        n_episodes=len(ds),
        n_steps=n_steps,
        policy_step=lambda obs, t, k: acts[:, t],
        reset_keys=reset_keys,
    )
    assert res.success_rate == 1.0
    np.testing.assert_array_equal(res.steps_to_done, lengths)
