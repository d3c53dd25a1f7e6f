"""Collection through the full pipeline: replay, acoustic peak, resume without duplicates."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from s2a2_jax import collect, data

SIZE = 16
STEPS = 360
# A stiffer solve than the run default (5/8, s2a2_jax.config); the expert holds grasps at both.
PHYSICS = {"iterations": 30, "ls_iterations": 20}


def _collect(root, n_episodes):
    collect.collect(
        "localization",
        n_episodes,
        7,
        root,
        image_size=SIZE,
        episode_steps=STEPS,
        batch=1,
        progress=False,
        env_overrides=PHYSICS,
    )


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect") / "ds"
    _collect(root, 1)
    first = json.loads((root / "dataset.json").read_text())
    # Simulate a run killed while writing: a half-written episode folder and an episode folder
    # whose record never reached dataset.json (it is rewritten, not duplicated).
    (root / "episodes" / ".tmp-000099").mkdir()
    n_att = first["n_attempts"]
    shutil.copytree(
        root / "episodes" / f"{first['episodes'][0]['index']:06d}",
        root / "episodes" / f"{n_att:06d}",
    )
    _collect(root, 2)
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
    from envs import tasks
    from s2a2_jax.pipeline import Pipeline

    # The environment's own flat rollout (one loop over physics steps, not the pipeline's
    # control step) replays the actions; traj[t] is the state after action t.
    s0 = jax.jit(env.reset)(Pipeline.env_key(key))
    _, traj = tasks.rollout_one(env, s0, jnp.asarray(steps["action"]))
    states = np.concatenate([np.asarray(s0.obs["state"])[None], np.asarray(traj["obs_state"])])
    np.testing.assert_allclose(states[:-1], steps["state"], atol=1e-4)
    # The stored episode ends where the environment reports success.
    assert np.asarray(traj["success"])[-1] > 0 and np.asarray(traj["done"])[:-1].max() == 0


@pytest.mark.slow
def test_action_noise_recorded_clean_labels_and_replayed(collected, tmp_path):
    """Collected with action noise: the record names it, the stored actions are the expert's
    clean commands, and the executed commands (stored + the noise regenerated from the
    episode's key) replay to the stored states, which the clean actions alone do not."""
    from envs import expert, tasks
    from s2a2_jax.data import DatasetError
    from s2a2_jax.pipeline import Pipeline

    clean_root, _ = collected
    root = tmp_path / "noisy"
    noise = expert.ActionNoise(joint_rad=0.01)
    kw = dict(image_size=SIZE, episode_steps=STEPS, batch=1, progress=False,
              env_overrides=PHYSICS)  # fmt: skip
    collect.collect("localization", 1, 7, root, action_noise=noise, **kw)
    meta = json.loads((root / "dataset.json").read_text())
    assert meta["action_noise"] == noise.record()
    ds, clean = data.Dataset(root), data.Dataset(clean_root)
    ep, steps = ds.episodes[0], ds.episode(0)
    key = collect.episode_reset_key(jax.random.key(7), ep["index"])
    executed = collect.executed_actions(ds.meta, key, steps["action"])
    env = envs.make("localization", **PHYSICS)
    s0 = jax.jit(env.reset)(Pipeline.env_key(key))

    def replay(actions):
        _, traj = tasks.rollout_one(env, s0, jnp.asarray(actions))
        states = np.concatenate([np.asarray(s0.obs["state"])[None], traj["obs_state"]])[:-1]
        return np.abs(states - steps["state"]).max()

    # Float rounding between the pipeline's control step and this flat physics loop grows to
    # about 1e-3 rad in the contacts of the grasp (1e-7 elsewhere); the noise is 1e-2.
    exec_err, clean_err = replay(executed), replay(steps["action"])
    assert exec_err < 2e-3 and clean_err > 5e-3 and clean_err > 5 * exec_err
    # The labels are the expert's clean commands: before the hand meets the object they equal
    # those of the same scene collected without noise (up to 1e-5: the resting objects' contacts
    # share the solver with the arm; the noise is 1e-2).
    same = [i for i, e in enumerate(clean.episodes) if e["index"] == ep["index"]]
    if same:
        np.testing.assert_allclose(
            steps["action"][:30], clean.episode(same[0])["action"][:30], atol=1e-4
        )
    np.testing.assert_array_equal(
        np.asarray(collect.executed_actions(clean.meta, key, steps["action"])), steps["action"]
    )
    # Continuing this dataset without the noise is refused, naming it.
    with pytest.raises(DatasetError, match="action noise"):
        collect.collect("localization", 2, 7, root, **kw)


@pytest.mark.slow
def test_stored_spatial_map_peak_on_the_source(collected):
    """The front-end's peak picking on the *stored* (quantized, reloaded) map finds the stored
    source position within 5 cm wherever the source sounds from a spot on the map.

    Checked: the steps where the source sounded and stayed within 2 cm of its position over the
    whole 1.0 s window and the features' hold (33 control steps). Left out: the first steps
    (the window fills), a carried source (the 1.0 s window localizes where it was over the last
    second: 6-9 cm behind at the expert's 0.25 m/s), and a source within 2 px of the map's edge
    or off it (the 0.6 m simulation map, ``AudioConfig.map_size_m``, covers the spawn region, not
    the boxes at y = 5.0 +- 0.36 m, and the local-maximum search skips the border pixels).
    """
    from audio import arrays, frontend, spotforming
    from envs import scene
    from s2a2_jax.pipeline import _with_size

    root, _ = collected
    ds = data.Dataset(root)
    cfg = _with_size(frontend.AudioConfig.preset("sim"), SIZE)  # the pipeline's audio config
    geometry = arrays.sim_layout(center_xy=scene.WORKSPACE_CENTER_XY_M, z=scene.TABLE_Z_M)
    grid = frontend.FrontEnd(cfg, geometry).grid
    n_checked = 0
    for i in range(len(ds)):
        steps = ds.episode(i)
        m = steps["spatial_map"].sum(-1)  # (T, H, W)
        row, col = spotforming.find_peak(
            jnp.asarray(m), cfg.peak_exponent, cfg.peak_sigma_px, cfg.peak_mode
        )
        xy = np.asarray(grid.rowcol_to_xy(row, col))
        src = steps["source_pos"][:, :2]
        err = np.linalg.norm(xy - src, axis=-1)
        margin = np.min(grid.size_m / 2 - np.abs(src - np.asarray(grid.center_xy)), axis=-1)
        w = 33
        still = np.array(
            [
                t >= w
                and steps["source_active"][t - w : t + 1].all()
                and np.abs(src[t - w : t + 1] - src[t]).max() < 0.02
                for t in range(len(src))
            ]
        )
        checked = still & (margin >= 2 * grid.size_m / grid.height)
        assert checked.sum() > 100
        assert np.all(err[checked] < 0.05), np.sort(err[checked])[-10:]
        n_checked += checked.sum()
    assert n_checked > 200


@pytest.mark.slow
def test_evaluating_a_replay_of_the_demos_reaches_their_success(collected):
    """Closed-loop evaluation of a 'policy' that replays the expert's stored actions succeeds on
    a stored (successful) demonstration, at the step the demonstration ended. One episode (the
    evaluator's single-environment path; a vmapped pair of MJX environments costs twice as long
    on the CPU)."""
    from s2a2_jax import evaluate as ev
    from s2a2_jax.pipeline import ObsConfig, Pipeline

    root, _ = collected
    ds = data.Dataset(root)
    length = int(ds.lengths()[0])
    n_steps = length + 3
    a = ds.episode(0)["action"]
    acts = jnp.asarray(np.concatenate([a, np.repeat(a[-1:], n_steps - length, axis=0)])[None])
    reset_keys = jax.random.fold_in(jax.random.key(7), ds.episodes[0]["index"])[None]
    # Substeps as a scan (the collector's physics; unrolling compiles longer than this short
    # episode runs).
    pipe = Pipeline(
        envs.make("localization", **PHYSICS),
        obs_config=ObsConfig(image_size=SIZE, unroll_physics=False),
    )
    res = ev.evaluate(
        pipe,
        None,
        (None, None, None),
        jax.random.key(0),
        n_episodes=1,
        n_steps=n_steps,
        policy_step=lambda obs, t, k: acts[:, t],
        reset_keys=reset_keys,
    )
    assert res.success_rate == 1.0
    # Another compiled program (the evaluator's scan) replays the contacts with float round-off
    # of its own: the episode ends where it did, to within a few steps.
    assert abs(int(res.steps_to_done[0]) - length) <= 3, (res.steps_to_done, length)


@pytest.mark.slow
def test_extending_refuses_another_experts_episodes(collected, tmp_path):
    """The expert's settings travel with the dataset; adding episodes of an expert with other
    settings (or to a record that predates the field) is refused by name, before any play,
    while a finished dataset of another expert can still be read."""
    from s2a2_jax.data import DatasetError

    root, _ = collected
    meta = json.loads((root / "dataset.json").read_text())
    assert meta["expert"] == collect.expert_record()
    kw = dict(image_size=SIZE, episode_steps=STEPS, batch=1, progress=False,
              env_overrides=PHYSICS)  # fmt: skip
    other = tmp_path / "other"
    shutil.copytree(root, other)
    changed = dict(meta, expert=dict(meta["expert"], grasp_s=0.6))
    (other / "dataset.json").write_text(json.dumps(changed))
    assert len(data.Dataset(other)) == len(meta["episodes"])
    collect.collect("localization", len(meta["episodes"]), 7, other, **kw)  # nothing to add
    now = collect.expert_record()["grasp_s"]
    with pytest.raises(DatasetError, match=rf"grasp_s: 0\.6 there, {now!r} now"):
        collect.collect("localization", len(meta["episodes"]) + 1, 7, other, **kw)
    older = {k: v for k, v in meta.items() if k != "expert"}
    (other / "dataset.json").write_text(json.dumps(older))
    with pytest.raises(DatasetError, match="recorded the expert"):
        collect.collect("localization", len(meta["episodes"]) + 1, 7, other, **kw)
    imported = dict(older, imported={"setup": {}, "source_pos": "unknown (zeros)"})
    (other / "dataset.json").write_text(json.dumps(imported))
    n = len(meta["episodes"])
    with pytest.raises(DatasetError, match=rf"imported .*--episodes at most {n}"):
        collect.collect("localization", len(meta["episodes"]) + 1, 7, other, **kw)


def test_keep_writes_exactly_the_first_successes_and_decides_early():
    """Whatever order a batch's episodes end in, the kept ones are its first ``needed``
    successes in attempt order (the rule a resumed collection relies on), none is written twice
    or dropped after being written, and in a batch without failures an early attempt is written
    as soon as it ends (before the batch is done)."""
    from s2a2_jax.collect import _Keep

    rng = np.random.default_rng(0)
    for trial in range(200):
        n = int(rng.integers(1, 12))
        needed = int(rng.integers(1, n + 2))
        success = rng.random(n) < rng.choice([0.3, 0.8, 1.0])
        order = rng.permutation(n)
        keep = _Keep(n, needed)
        kept = []
        for j in order:
            kept += [i for i, ep in keep.finished(int(j), {"success": bool(success[j]), "j": j})]
        want = [i for i in range(n) if success[i]][:needed]
        assert sorted(kept) == want and len(set(kept)) == len(kept), (trial, order, success)
    keep = _Keep(4, 2)
    assert keep.finished(0, {"success": True}) == [(0, {"success": True})]
    assert keep.finished(3, {"success": True}) == []  # held: attempts 1 and 2 still run
    assert keep.finished(1, {"success": True}) == [(1, {"success": True})]
    assert keep.finished(2, {"success": True}) == [] and not keep.held  # 3 dropped unwritten
