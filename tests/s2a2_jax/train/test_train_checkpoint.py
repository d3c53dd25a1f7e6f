"""Tests of s2a2_jax.train.checkpoint: a checkpoint loads and rebuilds its model with nothing but
its files (config JSON, seeds, keys, statistics, evaluation lines alongside)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from tiny_policy import QUIET, TinyConfig, make_batches, tiny_config

from policies.base import compute_norm_stats
from s2a2_jax.train import checkpoint
from s2a2_jax.train.configio import config_from_dict
from s2a2_jax.train.step import init_state, unstack_seed
from s2a2_jax.train.trainer import Trainer


@pytest.mark.slow
def test_load_checkpoint_without_run_objects(tmp_path):
    cfg = tiny_config()
    data = make_batches(cfg, 3)
    stats = compute_norm_stats(
        {
            "rgb": data[0]["obs"]["rgb"],
            "state": data[0]["obs"]["state"],
            "actions": data[0]["actions"],
        }
    )
    cfg = cfg.with_norm_stats(stats)
    extra_stats = {"rgb": {"mean": np.arange(3, dtype=np.float32)}}
    seen = []

    def eval_fn(state, step):
        seen.append(step)
        return {"score": np.asarray([1.0, 2.0]), "tag": "x"}

    res = Trainer(
        cfg,
        run_dir=tmp_path,
        seeds=(0, 7),
        checkpoint_every=0,
        norm_stats=extra_stats,
        eval_every=2,
        eval_fn=eval_fn,
        **QUIET,
    ).fit(list(data), 3)
    assert seen == [2, 3]
    ck = checkpoint.load_checkpoint(tmp_path, seed_index=1)
    assert ck.step == 3 and ck.seeds == [0, 7] and ck.phase == 0
    assert ck.rng_keys.shape[0] == 2 and ck.rng_keys.dtype == np.uint32
    np.testing.assert_array_equal(ck.norm_stats["rgb"]["mean"], np.arange(3))
    # the config JSON rebuilds the same config, norm stats included
    assert config_from_dict(json.loads(json.dumps(ck.config)), cls=TinyConfig) == cfg
    # restore_model gives seed 7's model: same predictions as the live state
    model = checkpoint.restore_model(ck, cfg=cfg)
    graphdef, _ = init_state(cfg, jax.random.key(0))
    one = unstack_seed(res.state, 1)
    live = nnx.merge(graphdef, one.params, one.rest)
    obs = jax.tree.map(jnp.asarray, data[0]["obs"])
    np.testing.assert_allclose(
        model.sample_actions(obs, jax.random.key(0)),
        live.sample_actions(obs, jax.random.key(0)),
        atol=1e-6,
    )
    # the step folder itself and the checkpoints folder are accepted too
    assert checkpoint.load_checkpoint(tmp_path / "checkpoints" / "3").step == 3
    evals = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in evals if r["kind"] == "eval"]
    assert [(r["step"], r["seed"], r["score"]) for r in evals] == [
        (2, 0, 1.0),
        (2, 7, 2.0),
        (3, 0, 1.0),
        (3, 7, 2.0),
    ]
    with pytest.raises(FileNotFoundError, match="available steps"):
        checkpoint.load_checkpoint(tmp_path, step=99)
    # without explicit statistics, the config's NormStats are stored (as arrays)
    Trainer(cfg, run_dir=tmp_path / "b", seeds=(0, 7), **QUIET).fit(list(data), 3)
    stored = checkpoint.load_checkpoint(tmp_path / "b").norm_stats
    for key, feats in cfg.norm_stats.to_dict().items():
        for name, values in feats.items():
            np.testing.assert_allclose(stored[key][name], values, rtol=1e-6)


def test_pi0_checkpoint_of_format_2_loads_with_its_layers_stacked(tmp_path):
    """Format 2 held the pi0-style policy's layers one subtree each: it loads (for evaluation
    and export) into today's stacked layers, and refuses to resume training."""
    import orbax.checkpoint as ocp

    import policies
    from s2a2_jax.train import configio

    cfg = policies.config("pi0", "ci", "s2a2", depth=2)
    model = cfg.create(jax.random.key(3))
    params = jax.tree.map(np.asarray, nnx.to_pure_dict(nnx.state(model, nnx.Param)))
    v2 = jax.tree.map(lambda x: np.stack([x, x]), params)  # a seed axis of two equal seeds
    for parent, name in ((v2["backbone"], "layers"), (v2["vit"], "blocks")):
        stack = parent[name].pop("stack")
        n = jax.tree.leaves(stack)[0].shape[1]
        parent[name] = {str(i): jax.tree.map(lambda x, i=i: x[:, i], stack) for i in range(n)}
    meta = {
        "format": "s2a2-trainer-2",
        "config": configio.config_to_dict(cfg),
        "step": 1,
        "phase": 0,
        "seeds": [0, 1],
        "num_steps": 1,
        "rng_keys": [[0, 0], [0, 1]],
        "has_norm_stats": False,
    }
    mgr = checkpoint.checkpoint_manager(tmp_path / "checkpoints")
    items = {
        "model": ocp.args.PyTreeSave({"params": v2}),
        "opt": ocp.args.PyTreeSave({"x": np.zeros(1)}),
        "meta": ocp.args.JsonSave(meta),
    }
    mgr.save(1, args=ocp.args.Composite(**items), force=True)
    mgr.wait_until_finished()
    mgr.close()
    batch = cfg.fake_batch(2, jax.random.key(1))
    want = model.sample_actions(batch["obs"], jax.random.key(2))
    for seed_index in (1, None):
        ck = checkpoint.load_checkpoint(tmp_path, seed_index=seed_index)
        got = checkpoint.restore_model(ck, seed_index=seed_index or 0)
        np.testing.assert_array_equal(got.sample_actions(batch["obs"], jax.random.key(2)), want)
    kw = dict(seeds=[0, 1], config=meta["config"], num_steps=1)
    with pytest.raises(ValueError, match="'s2a2-trainer-2'; resuming pi0 training needs"):
        checkpoint.check_resumable(meta, "here", **kw)
    # A format-2 checkpoint of a policy whose layout did not change resumes.
    tiny = configio.config_to_dict(tiny_config())
    checkpoint.check_resumable(
        {**meta, "config": tiny}, "here", seeds=[0, 1], config=tiny, num_steps=1
    )
