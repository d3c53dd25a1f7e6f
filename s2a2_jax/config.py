"""Run configuration for ``train.py``: one frozen dataclass, its presets, its nested groups.

tyro turns :class:`RunConfig` into the command line (every field docstring is its ``--help``;
``Literal`` fields list their choices). The run-level fields default to None, meaning "not given":
:meth:`RunConfig.resolve` fills them, after parsing, from :data:`DEFAULTS`, then the named
preset's table (:data:`PRESETS`), then, for ``--preset paper``, the paper's per-task and
per-policy values, so ``--preset paper --task li --policy diffusion`` gets li's steps and
diffusion's batch, and any flag given explicitly wins. Knowing which flags were given also lets
the stages after ``train`` check them against the run's saved config
(:meth:`RunConfig.with_saved`).

The preset is a plain ``--preset NAME`` choice rather than a tyro subcommand
(``tyro.extras.overridable_config_cli`` makes it positional), so ``--preset NAME`` may stand
anywhere on the line.

Two nested groups reach the dataclasses below the run:

* ``--model.*`` (:class:`ModelOverrides`): fields of the policy's config dataclass (``--policy``
  stays the policy's name, so the group cannot be called ``--policy.*``), generated from the four
  policy config classes; a field the chosen policy lacks is an error naming the valid ones.
* ``--audio.*`` (:class:`AudioSettings`): the microphone arrays, the room and the fields of
  ``audio.frontend.AudioConfig`` (map variant, MUSIC, NMF, spectrogram).

Values of both groups that the run does not give are filled from the policy preset and the
front-end preset at :meth:`RunConfig.resolve`, so a saved run config holds every value.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import tyro

from s2a2_jax import vocab
from s2a2_jax.config_groups import (
    AudioSettings,
    ModelOverrides,
    SweepSettings,
    TableSettings,
    choice_arg,
    given,
    policy_config,
    resolve_audio,
    resolve_model,
    tupled,
)
from s2a2_jax.vocab import Condition, Policy, PolicyPreset, Stage, Task

RunPreset = Literal["quick", "ci", "paper"]
#: Run presets: ``quick`` (the whole loop on a CPU laptop in minutes: small images and networks,
#: few demonstrations; it shows the machinery works, not the paper's numbers), ``ci`` (seconds,
#: for tests), ``paper`` (the paper's settings, GPU).
RUN_PRESETS: tuple[str, ...] = get_args(RunPreset)
LrSchedule = Literal["preset", "constant", "cosine", "warmup", "cosine_decay"]
#: ``--lr-schedule`` choices: the policy preset's schedule, or one of the optimizer's.
LR_SCHEDULES: tuple[str, ...] = get_args(LrSchedule)
SamplerChoice = Literal["auto", "host", "device"]
#: ``--sampler`` choices: where training batches are gathered.
SAMPLERS: tuple[str, ...] = get_args(SamplerChoice)

#: The largest --image-size (px): the paper uses 224; 512 px already needs several GiB per
#: stored episode and per batch, larger sizes exhaust memory after minutes of work.
MAX_IMAGE_SIZE = 512

#: Stages that use a trained run and read its saved config.
AFTER_TRAIN: tuple[str, ...] = ("eval", "analyze", "export")

#: Fields a stage after ``train`` may take from the command line; any other flag must agree with
#: the run's saved config.
SAFE_AFTER_TRAIN = frozenset(
    "stage data_dir out_dir run_name resume overwrite eval_episodes eval_steps video_episodes "
    "export_dir setup table sweep shard_params flat_optimizer sampler seed_batching".split()
)

#: Paper (Appendix, simulation setup): demonstrations and training steps per task.
PAPER_EPISODES = {"localization": 100, "identification": 100, "li": 200, "exploratory": 200}
PAPER_STEPS = {
    "localization": 100_000,
    "identification": 100_000,
    "li": 200_000,
    "exploratory": 200_000,
}
#: Paper (hyperparameter table): batch size per policy.
PAPER_BATCH = {"act": 8, "diffusion": 32, "vqbet": 32, "pi0": 4}

#: The value of every run-level field nobody set (the ``quick`` preset).
DEFAULTS: dict[str, Any] = dict(
    preset="quick",
    task="localization",
    policy="act",
    condition="s2a2",
    policy_preset="quick",
    seed=0,
    n_seeds=1,
    steps=800,
    batch_size=8,
    lr_scale=1.0,
    lr_schedule="preset",
    episodes=12,
    episode_steps=400,
    image_size=64,
    audio_rate_hz=10,
    solver_iterations=5,
    solver_ls_iterations=8,
    collect_batch=8,
    eval_every=0,
    eval_episodes=10,
    eval_steps=0,
    checkpoint_every=1_000,
    keep_checkpoints=3,
    log_every=50,
    video_episodes=2,
    val_episodes=1,
    val_every=50,
    setup="",
)

#: What each run preset changes in :data:`DEFAULTS`.
PRESETS: dict[str, dict[str, Any]] = {
    # Measured on the 2-core CPU (docs/learning.md): 12 demonstrations at 64 px and 800 steps
    # at the preset's lr fit to a held-out loss of 0.86 and succeeded in 0/10; 32 at 32 px and
    # 5,000 steps at lr x 3 cosine fit to 0.079 and succeeded in 4/10 in 18 minutes.
    "quick": dict(
        image_size=32, episodes=24, steps=4000, lr_scale=3.0, lr_schedule="cosine", val_every=500
    ),
    "ci": dict(
        policy_preset="ci",
        steps=4,
        batch_size=2,
        episodes=2,
        episode_steps=360,
        image_size=32,
        collect_batch=2,
        eval_episodes=2,
        # The suite's policies are trained for a few steps and never succeed: their evaluation
        # episodes check the closed loop, not a success, in a fraction of the collection's 360.
        eval_steps=60,
        checkpoint_every=2,
        log_every=2,
        video_episodes=1,
        val_every=5,
    ),
    "paper": dict(
        episode_steps=700,
        policy_preset="paper",
        image_size=224,
        # The host holds a batch's records until its last episode ends: at 224 px, 128
        # episodes of up to 700 steps are at most 49 GB (256 would be 99 GB).
        collect_batch=128,
        eval_episodes=100,
        checkpoint_every=10_000,
        n_seeds=3,
        log_every=100,
        val_every=1_000,
        video_episodes=4,
    ),
}

#: ``--preset paper`` fields that follow the task or the policy.
_PAPER_PER = {
    "steps": "task",
    "episodes": "task",
    "eval_every": "task",
    "batch_size": "policy",
    "val_episodes": "task: 10% of its --episodes",
}


def _paper_values(task: str, policy: str) -> dict[str, Any]:
    steps = PAPER_STEPS[task]
    return dict(
        steps=steps,
        episodes=PAPER_EPISODES[task],
        eval_every=steps // 10,
        batch_size=PAPER_BATCH[policy],
    )


# ---------------------------------------------------------------------------------- flags


def _hint(name: str) -> str:
    """The ``(default: ...)`` text of a run-level field: its value under each preset."""
    values = {p: PRESETS[p].get(name, DEFAULTS[name]) for p in RUN_PRESETS}
    if name in _PAPER_PER:
        values["paper"] = f"per {_PAPER_PER[name]}"
    if len(set(map(str, values.values()))) == 1:
        return f"(default: {values['quick']})"
    rest = "; ".join(f"{p}: {v}" for p, v in values.items() if p != "quick")
    return f"(default: {values['quick']}; {rest})"


def _flag(name: str, metavar: str | None = None) -> Any:
    return tyro.conf.arg(metavar=metavar, help_behavior_hint=_hint(name))


def _pick(kind: str, valid: tuple[str, ...], name: str) -> tuple:
    return (choice_arg(kind, valid), tyro.conf.arg(help_behavior_hint=_hint(name)))


# ---------------------------------------------------------------------------------- the run


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One S2A2 run: collect demonstrations, train a policy, evaluate it, export it."""

    stage: Annotated[Stage, choice_arg("stage", vocab.STAGES)] = "all"
    """What to run: collect demos, train, eval a checkpoint, all three, analyze latents, export;
    featurize (recompute the acoustic features of a dataset for other --audio.* settings), sweep
    (the sensitivity grid)."""
    preset: Annotated[RunPreset | None, *_pick("preset", RUN_PRESETS, "preset")] = None
    """Named preset of the defaults below (quick, ci, paper); recorded with the run."""
    task: Annotated[Task | None, *_pick("task", vocab.TASKS, "task")] = None
    """Task: localization, identification, li (localization & identification), exploratory."""
    policy: Annotated[Policy | None, *_pick("policy", vocab.POLICIES, "policy")] = None
    """Policy network: act, diffusion, vqbet, pi0."""
    condition: Annotated[
        Condition | None, *_pick("condition", vocab.ALL_CONDITIONS, "condition")
    ] = None
    """Input condition: baseline (RGB+state), s2a2 (all), wo_spec (no spectrogram), wo_spat; and
    the vector-only diagnostics, NOT in the paper: oracle (state + object centres + which
    object sounds / the sound id), oracle_blind (without the acoustic facts), oracle_heard (the
    front-end's live estimate in their place)."""
    policy_preset: Annotated[
        PolicyPreset | None, *_pick("policy preset", vocab.POLICY_PRESETS, "policy_preset")
    ] = None
    """Policy size preset: paper (the paper's networks), tiny, quick (CPU laptop), ci (smallest)."""
    seed: Annotated[int | None, _flag("seed", "INT")] = None
    """Base random seed; seed i of a multi-seed run uses seed + i."""
    n_seeds: Annotated[int | None, _flag("n_seeds", "INT")] = None
    """Seeds trained at once (vmapped over seeds; the paper runs 3 per cell)."""
    steps: Annotated[int | None, _flag("steps", "INT")] = None
    """Training steps."""
    batch_size: Annotated[int | None, _flag("batch_size", "INT")] = None
    """Training batch size (global, split over devices)."""
    lr_scale: Annotated[float | None, _flag("lr_scale", "FLOAT")] = None
    """Multiplier on the policy preset's learning rate (1.0 = the paper's value)."""
    lr_schedule: Annotated[
        LrSchedule | None, *_pick("lr schedule", LR_SCHEDULES, "lr_schedule")
    ] = None
    """Learning-rate schedule: preset (the policy preset's: ACT constant, Diffusion cosine,
    VQ-BeT warm-up, pi0 cosine decay), or constant, cosine (warm-up over 5% of the steps, then
    cosine to 0 at the last step; a short run fits more precisely), warmup, cosine_decay."""
    episodes: Annotated[int | None, _flag("episodes", "INT")] = None
    """Expert demonstrations to collect (only successful ones enter the dataset)."""
    episode_steps: Annotated[int | None, _flag("episode_steps", "INT")] = None
    """Control steps per episode at 30 Hz (the paper's limit: 700, about 23 s; the expert needs
    about 280 for localization, identification and li, up to 570 for exploratory)."""
    image_size: Annotated[int | None, _flag("image_size", "INT")] = None
    """Side of the square camera images, acoustic map and spectrogram fed to the policy (px)."""
    audio_rate_hz: Annotated[int | None, _flag("audio_rate_hz", "INT")] = None
    """Acoustic feature update rate in Hz (1 to 30; the paper uses 10)."""
    solver_iterations: Annotated[int | None, _flag("solver_iterations", "INT")] = None
    """MJX constraint-solver iterations (MuJoCo Playground's 5; the pads' soft contacts hold)."""
    solver_ls_iterations: Annotated[int | None, _flag("solver_ls_iterations", "INT")] = None
    """MJX line-search iterations (Playground's recipe: 8)."""
    collect_batch: Annotated[int | None, _flag("collect_batch", "INT")] = None
    """Environments simulated in parallel during collection."""
    action_noise: Annotated[float, tyro.conf.arg(metavar="RAD")] = 0.0
    """Collection, not in the paper: standard deviation (rad) of a smooth random offset added to
    each executed arm joint command while the expert demonstrates (DART-style noise injection,
    ``envs.expert.ActionNoise``). The stored actions stay the expert's clean commands, so the
    demonstrations hold corrective labels around its path. 0 (default): off; the dataset folder
    is named after a non-zero value."""
    data_dir: str = "data"
    """Where datasets live (one sub-folder per task and resolution)."""
    out_dir: str = "runs"
    """Where runs write checkpoints, metrics, plots and videos."""
    run_name: str = ""
    """Run folder name under out_dir (default: <task>_<policy>_<condition>_s<seed>)."""
    eval_every: Annotated[int | None, _flag("eval_every", "INT")] = None
    """Evaluate every this many training steps (0: only at the end)."""
    eval_episodes: Annotated[int | None, _flag("eval_episodes", "INT")] = None
    """Episodes evaluated in parallel (the paper evaluates 100)."""
    eval_steps: Annotated[int | None, _flag("eval_steps", "INT")] = None
    """Control steps per evaluation episode (0: --episode-steps, the demonstrations' limit);
    may be given after training, e.g. to give a policy more time than the expert had."""
    checkpoint_every: Annotated[int | None, _flag("checkpoint_every", "INT")] = None
    """Write a checkpoint every this many steps (and always at the end)."""
    keep_checkpoints: Annotated[int | None, _flag("keep_checkpoints", "INT")] = None
    """How many of the latest checkpoints to keep."""
    log_every: Annotated[int | None, _flag("log_every", "INT")] = None
    """Fetch and log training metrics every this many steps."""
    val_episodes: Annotated[int | None, _flag("val_episodes", "INT")] = None
    """Demonstrations held out of training for the validation loss and open-loop action error
    (chosen from --seed, listed in the run's split.json; 0: none; a dataset of fewer than 4
    holds none out)."""
    val_every: Annotated[int | None, _flag("val_every", "INT")] = None
    """Validate on the held-out demonstrations every this many steps (0: only at the end)."""
    resume: bool = False
    """Continue the run in run_name from its latest checkpoint."""
    overwrite: bool = False
    """Start the run in run_name afresh, deleting its checkpoints (else a finished run is kept)."""
    shard_params: bool = False
    """Split the large arrays of the parameters and optimizer state over the devices (FSDP-style)
    instead of a full copy on each, for a policy whose seeds do not fit one device (the pi0-style
    policy at the paper preset needs 131 GB for 3 seeds before activations). The same results;
    a checkpoint restores under either layout."""
    flat_optimizer: bool = False
    """Run the optimizer on all parameters concatenated into one vector: the same updates in a
    few large kernels instead of a few per parameter array (ACT's paper-preset step at batch 64:
    10-20 % faster on an H200). A run resumes only with the setting it started with."""
    sampler: Annotated[SamplerChoice, choice_arg("sampler", SAMPLERS)] = "auto"
    """Where training batches are gathered: host (threads decompress the sampled frames and send
    float32 batches), device (the dataset loaded once into the accelerator's memory, still
    quantized, and each batch gathered there: the same batches), or auto (device on a GPU when
    the dataset takes at most half of its memory, else host; host on a CPU)."""
    seed_batching: Annotated[
        vocab.SeedBatching, choice_arg("seed_batching", vocab.SEED_BATCHING)
    ] = vocab.DEFAULT_SEED_BATCHING
    """How the seeds of a step (and of the periodic evaluation's one rollout) are batched: vmap
    (one vectorized program; a convolution whose kernel differs per seed becomes a grouped
    convolution), map (the seeds one after another in the same program, with plain
    convolutions) or matmul (vmapped, every convolution as patches times kernel: a matmul
    batched over the seeds; the default, the fastest measured on a GPU: docs/performance.md).
    The same updates to float32 rounding; a run resumes under any."""
    video_episodes: Annotated[int | None, _flag("video_episodes", "INT")] = None
    """Evaluation episodes written to the run's video (0 to skip)."""
    export_dir: str = ""
    """Export destination for --stage export (default: <run>/export)."""
    setup: Annotated[str | None, _flag("setup", "PATH")] = None
    """--stage export only: the robot rig's calibration, a setup JSON (the format of
    audio/setups/*.json) or a shipped setup's name (real_rectangle, sim_circle). Checked
    against the policy (array counts, rate) and written into the export as setup.json, whose
    geometry the runner then uses in place of the training geometry; it never changes the
    front-end config (the normalization). Empty: none (the training geometry)."""
    audio: AudioSettings = AudioSettings()
    """Microphone arrays, room and audio front-end."""
    pretrained_backbone: str = ""
    """A torchvision-format ResNet-18 state dict (.pth / .pt, .npz, .safetensors; e.g.
    ImageNet weights) that ACT's RGB encoder starts from, as the paper's ACT does ("": random
    init). ACT only: the paper trains the other policies' encoders from scratch."""
    model: ModelOverrides = ModelOverrides()
    """Fields of the policy's config."""
    table: TableSettings = TableSettings()
    """The grid of ``--stage table`` (tasks, policies, conditions, results folder)."""
    sweep: SweepSettings = SweepSettings()
    """The grid of ``--stage sweep`` (arrays, update rates, map variants, results folder)."""

    def __post_init__(self):
        for kind, value, valid in (
            ("stage", self.stage, vocab.STAGES),
            ("preset", self.preset, RUN_PRESETS),
            ("task", self.task, vocab.TASKS),
            ("policy", self.policy, vocab.POLICIES),
            ("condition", self.condition, vocab.ALL_CONDITIONS),
            ("policy preset", self.policy_preset, vocab.POLICY_PRESETS),
        ):
            if value is not None:
                vocab.check_choice(kind, value, valid)
        positive = (
            "steps batch_size episodes episode_steps image_size collect_batch eval_episodes "
            "checkpoint_every keep_checkpoints log_every n_seeds solver_iterations "
            "solver_ls_iterations"
        ).split()
        for name in positive:
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and v >= 1):
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a positive integer, got {v!r}"
                )
        hz = self.audio_rate_hz
        if hz is not None and (not 1 <= hz <= 30 or 30 % hz):
            raise ValueError(
                f"--audio-rate-hz must divide the 30 Hz control rate (1, 2, 3, 5, 6, 10, 15, 30), "
                f"got {hz}"
            )
        for name in ("eval_every", "eval_steps", "video_episodes", "val_episodes", "val_every"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0")
        if self.image_size is not None and not 16 <= self.image_size <= MAX_IMAGE_SIZE:
            raise ValueError(
                f"--image-size must be in [16, {MAX_IMAGE_SIZE}] px, got {self.image_size}"
            )
        if not (math.isfinite(self.action_noise) and 0.0 <= self.action_noise <= 0.2):
            raise ValueError(f"--action-noise must be in [0, 0.2] rad, got {self.action_noise}")
        if self.lr_scale is not None and not (math.isfinite(self.lr_scale) and self.lr_scale > 0):
            raise ValueError(f"--lr-scale must be a finite number > 0, got {self.lr_scale}")
        if self.seed is not None and not 0 <= self.seed < 2**32:
            raise ValueError(f"--seed must be an integer in [0, 2**32), got {self.seed}")
        if self.seed is not None and self.n_seeds is not None and self.seed + self.n_seeds > 2**32:
            raise ValueError(
                f"--seed {self.seed} with --n-seeds {self.n_seeds} runs seeds past 2**32 - 1"
            )
        if self.setup and self.stage != "export":
            raise ValueError(
                f"--setup {self.setup!r} is the robot rig's calibration, read by --stage export "
                f"only (stage {self.stage!r} simulates the arrays of --audio.*)"
            )
        if self.resume and self.overwrite:
            raise ValueError(
                "--resume continues the run's checkpoints and --overwrite deletes them: pass one"
            )

    # ---- resolution ------------------------------------------------------------------------

    @property
    def resolved(self) -> bool:
        """Whether every run-level field holds a value (see :meth:`resolve`)."""
        return all(getattr(self, k) is not None for k in DEFAULTS)

    def resolve(self) -> RunConfig:
        """Every field not given filled: :data:`DEFAULTS`, the preset's table, the paper's
        per-task and per-policy values (``--preset paper``), the policy preset's model fields
        and the front-end preset's audio fields. Fields given keep their values.

        Raises:
            ValueError: a ``--model.*`` field the policy lacks, or an invalid combination.
        """
        given = {k: getattr(self, k) for k in DEFAULTS if getattr(self, k) is not None}
        name = given.get("preset", DEFAULTS["preset"])
        vals = dict(DEFAULTS, **PRESETS[name])
        task, policy = given.get("task", vals["task"]), given.get("policy", vals["policy"])
        if name == "paper":
            vals.update(_paper_values(task, policy))
        vals.update(given)
        if name == "paper" and "val_episodes" not in given:
            vals["val_episodes"] = max(1, vals["episodes"] // 10)
        cfg = dataclasses.replace(self, **vals)
        audio = resolve_audio(self.audio)
        model = resolve_model(
            cfg.policy,
            cfg.policy_preset,
            cfg.condition,
            cfg.image_size,
            audio,
            _with_backbone(self.model, cfg.policy, self.pretrained_backbone),
        )
        return dataclasses.replace(cfg, audio=audio, model=model)

    def policy_config(self, norm_stats: Any = None) -> Any:
        """The run's policy config (its preset, condition, ``--model.*`` fields, resolution and
        map channels), with ``norm_stats`` when given."""
        r = self if self.resolved else self.resolve()
        pcfg = policy_config(
            r.policy, r.policy_preset, r.condition, r.image_size, r.audio, r.model, norm_stats
        )
        if r.lr_schedule in (None, "preset"):
            return pcfg
        opt = pcfg.optimizer
        kw = {"schedule": r.lr_schedule}
        if r.lr_schedule in ("cosine", "warmup"):  # warm up over 5% of the run
            kw["warmup_steps"] = max(1, int(r.steps) // 20)
        if r.lr_schedule == "cosine_decay" and opt.decay_steps <= opt.warmup_steps:
            kw.update(warmup_steps=max(1, int(r.steps) // 20), decay_steps=int(r.steps),
                      final_lr=opt.lr / 10)  # fmt: skip
        return dataclasses.replace(pcfg, optimizer=dataclasses.replace(opt, **kw))

    @property
    def env_overrides(self) -> dict:
        """``envs.make`` overrides of this run (the physics solver's iterations)."""
        r = self if self.resolved else self.resolve()
        return {"iterations": r.solver_iterations, "ls_iterations": r.solver_ls_iterations}

    @property
    def eval_episode_steps(self) -> int:
        """Control steps per evaluation episode: ``eval_steps``, or ``episode_steps`` when 0."""
        r = self if self.resolved else self.resolve()
        return r.eval_steps or r.episode_steps

    @property
    def name(self) -> str:
        """The run folder name."""
        if self.run_name:
            return self.run_name
        r = self if self.resolved else self.resolve()
        from envs.action_noise import suffix

        obs = r.model.obs_noise or 0.0
        tail = suffix(r.action_noise) + (f"_obsnoise{obs:g}" if obs > 0 else "")
        return f"{r.task}_{r.policy}_{r.condition}_s{r.seed}{tail}"

    # ---- saved configs ---------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (:meth:`from_dict` reads it back)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        """Reads :meth:`to_dict`'s output (also from runs saved before the nested groups).

        Raises:
            ValueError: a key that is no field (names the valid ones).
        """
        d = dict(d)
        groups = {
            "audio": AudioSettings,
            "model": ModelOverrides,
            "table": TableSettings,
            "sweep": SweepSettings,
        }
        for key, group in groups.items():
            sub = d.pop(key, None) or {}
            valid = [f.name for f in dataclasses.fields(group)]
            for k in sub:
                vocab.check_choice(f"saved {key} field", k, valid)
            d[key] = group(**{k: tupled(v) for k, v in sub.items()})
        valid = [f.name for f in dataclasses.fields(cls)]
        for k in d:
            vocab.check_choice("saved run config field", k, valid)
        return cls(**d)

    def explicit(self) -> dict[str, Any]:
        """The fields given (not None), with ``audio.`` / ``model.`` names for the groups."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("table", "sweep"):
                continue
            if f.name in ("audio", "model"):
                out.update({f"{f.name}.{k}": x for k, x in given(v).items()})
            elif v is not None:
                out[f.name] = v
        return out

    def with_saved(self, saved: RunConfig) -> RunConfig:
        """This command line applied to a trained run's saved config (stages after ``train``).

        The fields in :data:`SAFE_AFTER_TRAIN` come from this config when given; every other
        field is the saved one, and giving it with another value is an error.

        Raises:
            ValueError: a flag that contradicts the saved config, naming both values.
        """
        saved = saved if saved.resolved else saved.resolve()
        conflicts = []
        for key, value in self.explicit().items():
            if key in SAFE_AFTER_TRAIN:
                continue
            group, _, sub = key.rpartition(".")
            have = getattr(getattr(saved, group), sub) if group else getattr(saved, key)
            if tupled(have) != value:
                flag = "--" + key.replace("_", "-")
                conflicts.append(f"{flag} {value!r} (the run has {have!r})")
        if conflicts:
            raise ValueError(
                f"the run {saved.name!r} was trained with other settings: "
                + "; ".join(conflicts)
                + ". After training only --eval-episodes, --eval-steps, --video-episodes, "
                "--export-dir, --setup, --out-dir and --run-name may be given"
            )
        safe = {
            k: getattr(self, k)
            for k in SAFE_AFTER_TRAIN
            if getattr(self, k) is not None and getattr(self, k) != ""
        }
        safe["run_name"] = self.run_name or saved.run_name
        return dataclasses.replace(saved, **safe)


def _with_backbone(model: Any, policy: str, path: str) -> Any:
    """``model`` (the ``--model.*`` overrides) with ``--pretrained-backbone`` applied.

    Raises:
        ValueError: a policy other than ACT, a file that does not exist, or a different
            ``--model.pretrained-backbone`` given as well.
    """
    if not path:
        return model
    if policy != "act":
        raise ValueError(
            f"--pretrained-backbone initializes ACT's RGB ResNet-18 (the paper's ImageNet "
            f"weights); policy {policy!r} trains its encoders from scratch, as in the paper"
        )
    if not Path(path).expanduser().is_file():
        raise ValueError(
            f"--pretrained-backbone {path!r}: no such file (give a torchvision ResNet-18 state "
            "dict: .pth / .pt, .npz or .safetensors)"
        )
    given_path = getattr(model, "pretrained_backbone", None)
    if given_path not in (None, "none", path):
        raise ValueError(
            f"--pretrained-backbone {path!r} and --model.pretrained-backbone {given_path!r} "
            "differ; give one"
        )
    return dataclasses.replace(model, pretrained_backbone=path)


def preset(name: str, **overrides: Any) -> RunConfig:
    """The resolved run config of preset ``name`` with ``overrides`` given."""
    vocab.check_choice("preset", name, RUN_PRESETS)
    return RunConfig(preset=name, **overrides).resolve()
