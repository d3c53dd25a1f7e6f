"""The closed-loop evaluation of a run's policy as the stages of ``train.py`` run it: the
evaluation pipeline (:func:`eval_pipeline`) and :class:`RunEvaluator`, which compiles the
rollout once and reuses it at every ``--eval-every`` and in the eval stage.
"""

from __future__ import annotations

from s2a2_jax import workspace
from s2a2_jax.config import RunConfig


class RunEvaluator:
    """Compiles the evaluation rollout once and reuses it at every ``--eval-every``."""

    def __init__(self, cfg: RunConfig, pcfg, pipeline, n_video: int = 0):
        self.cfg, self.pcfg, self.pipeline, self.n_video = cfg, pcfg, pipeline, n_video
        self._fn = self._fn_seeds = None

    def seeds(self, graphdef, params, rest, key) -> list:
        """Every seed of ``params`` / ``rest`` (leading seed axis) on the same episodes, as one
        rollout on an accelerator (``evaluate.evaluate_seeds``; no video; the seeds' policies
        batched as ``--seed-batching`` says), compiled once."""
        import jax
        from flax import nnx

        from s2a2_jax import evaluate as ev

        if jax.default_backend() == "cpu":  # one episode per call, seed after seed
            return [
                self(nnx.merge(graphdef, p, r), key)
                for p, r in (
                    jax.tree.map(lambda x, s=s: x[s], (params, rest))
                    for s in range(jax.tree.leaves(params)[0].shape[0])
                )
            ]
        n_seeds = jax.tree.leaves(params)[0].shape[0]
        if self._fn_seeds is None:
            self._fn_seeds = ev.compile_seed_rollout(
                self.pipeline,
                self.pcfg,
                self.cfg.eval_episode_steps,
                n_seeds,
                self.cfg.seed_batching,
            )
        return ev.evaluate_seeds(
            self.pipeline,
            self.pcfg,
            (graphdef, params, rest),
            key,
            n_episodes=self.cfg.eval_episodes,
            n_steps=self.cfg.eval_episode_steps,
            compiled=self._fn_seeds,
            vmapped=True,
            seed_batching=self.cfg.seed_batching,
        )

    def __call__(self, model, key, progress: bool = False):

        from policies import base as pbase
        from s2a2_jax import evaluate as ev
        from s2a2_jax.train.metrics import progress_bar

        gd, params, rest = pbase.split(model)
        if self._fn is None:
            if progress:
                workspace.console().print(
                    "compiling the evaluation rollout (the first episode includes it) ..."
                )
            self._fn = ev.compile_rollout(
                self.pipeline,
                ev.make_rollout(
                    self.pipeline, self.pcfg, self.cfg.eval_episode_steps, self.n_video
                ),
            )
        with progress_bar(progress) as bar:
            job = bar.add_task("eval episodes", total=self.cfg.eval_episodes, info="")
            return ev.evaluate(
                self.pipeline,
                self.pcfg,
                (gd, params, rest),
                key,
                n_episodes=self.cfg.eval_episodes,
                n_steps=self.cfg.eval_episode_steps,
                n_video=self.n_video,
                compiled=self._fn,
                on_episodes=lambda done, _total: bar.update(job, completed=done),
            )


#: On the CPU, evaluations of fewer control steps than this in all (episodes x steps per
#: episode) run one jitted control step per call, with the physics substeps as a scan (as the
#: CPU's collection does); longer ones run the scanned rollout with the substeps unrolled.
#: Measured on the 2-core CPU (ci preset, localization, 32 px cameras and audio): the stepwise
#: form compiles in about 33 s and runs 23.5 ms per step, the scanned one about 88 s and 2 ms,
#: so 2 episodes of 60 steps take 34 s against 89 s and the two break even near 2,500 steps
#: (the quick preset's 10 episodes of 360 steps stay scanned).
CPU_STEPWISE_MAX_STEPS = 2_000


def eval_pipeline(cfg: RunConfig):
    """The pipeline of the closed-loop evaluation: :func:`workspace.make_pipeline`'s, except that
    on the CPU a short evaluation (:data:`CPU_STEPWISE_MAX_STEPS`) and every vector-only
    diagnostic condition (``oracle*``, not in the paper) keep the physics substeps as a scan
    (``evaluate`` then runs one jitted control step per call, which compiles in a fraction of
    the scanned rollout's time), and that a diagnostic condition renders no camera."""
    import jax

    from s2a2_jax import vocab

    pipe = workspace.make_pipeline(cfg)
    diagnostic = cfg.condition in vocab.DIAGNOSTIC_CONDITIONS
    changes = {"render": False} if diagnostic else {}
    short = cfg.eval_episodes * cfg.eval_episode_steps < CPU_STEPWISE_MAX_STEPS
    if jax.default_backend() == "cpu" and (diagnostic or short):
        changes["unroll_physics"] = False
    return pipe.with_obs_config(**changes) if changes else pipe
