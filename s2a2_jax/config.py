"""Run configuration for ``train.py``: one frozen dataclass, named presets, validated names.

Every field has a one-line docstring; tyro turns them into ``--help``. A preset fixes a consistent
set of defaults (``quick`` for a CPU laptop, ``ci`` for the test machine, ``paper`` for the paper's
settings); any flag given after it overrides it.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Literal

TASKS = ("localization", "identification", "li", "exploratory")
POLICIES = ("act", "diffusion", "vqbet", "pi0")
CONDITIONS = ("baseline", "s2a2", "wo_spec", "wo_spat")
POLICY_PRESETS = ("paper", "tiny", "quick", "ci")
STAGES = ("collect", "train", "eval", "all", "analyze", "export")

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


def check_choice(kind: str, value: str, valid) -> str:
    """Returns ``value`` if it is in ``valid``; else raises ValueError naming the choices."""
    valid = tuple(valid)
    if value in valid:
        return value
    close = difflib.get_close_matches(str(value), valid, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown {kind} {value!r}; valid: {', '.join(valid)}.{hint}")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One S2A2 run: collect demonstrations, train a policy, evaluate it, export it."""

    stage: Literal["collect", "train", "eval", "all", "analyze", "export"] = "all"
    """What to run: collect demos, train, eval a checkpoint, all three, analyze latents, export."""
    preset: str = "quick"
    """Named preset that set these defaults (quick, ci, paper); recorded with the run."""
    task: str = "localization"
    """Task: localization, identification, li (localization & identification), exploratory."""
    policy: str = "act"
    """Policy network: act, diffusion, vqbet, pi0."""
    condition: str = "s2a2"
    """Input condition: baseline (RGB+state), s2a2 (all), wo_spec (no spectrogram), wo_spat."""
    policy_preset: str = "quick"
    """Policy size preset: paper (the paper's networks), tiny, quick (CPU laptop), ci (smallest)."""
    seed: int = 0
    """Base random seed; seed i of a multi-seed run uses seed + i."""
    n_seeds: int = 1
    """Seeds trained at once (vmapped over seeds; the paper runs 3 per cell)."""
    steps: int = 800
    """Training steps."""
    batch_size: int = 8
    """Training batch size (global, split over devices)."""
    lr_scale: float = 1.0
    """Multiplier on the policy preset's learning rate (1.0 = the paper's value)."""
    episodes: int = 12
    """Expert demonstrations to collect (only successful ones enter the dataset)."""
    episode_steps: int = 400
    """Control steps per episode at 30 Hz (the paper's limit: 700, about 23 s; the expert needs
    about 280 for localization, identification and li, up to 570 for exploratory)."""
    image_size: int = 64
    """Side of the square camera images, acoustic map and spectrogram fed to the policy (px)."""
    audio_rate_hz: int = 10
    """Acoustic feature update rate in Hz (1 to 30; the paper uses 10)."""
    solver_iterations: int = 5
    """MJX constraint-solver iterations (MuJoCo Playground's 5; the pads' soft contacts hold)."""
    solver_ls_iterations: int = 8
    """MJX line-search iterations (Playground's recipe: 8)."""
    collect_batch: int = 8
    """Environments simulated in parallel during collection."""
    data_dir: str = "data"
    """Where datasets live (one sub-folder per task and resolution)."""
    out_dir: str = "runs"
    """Where runs write checkpoints, metrics, plots and videos."""
    run_name: str = ""
    """Run folder name under out_dir (default: <task>_<policy>_<condition>_s<seed>)."""
    eval_every: int = 0
    """Evaluate every this many training steps (0: only at the end)."""
    eval_episodes: int = 10
    """Episodes evaluated in parallel (the paper evaluates 100)."""
    checkpoint_every: int = 1_000
    """Write a checkpoint every this many steps (and always at the end)."""
    keep_checkpoints: int = 3
    """How many of the latest checkpoints to keep."""
    log_every: int = 50
    """Fetch and log training metrics every this many steps."""
    resume: bool = False
    """Continue the run in run_name from its latest checkpoint."""
    overwrite: bool = False
    """Start the run in run_name afresh, deleting its checkpoints (else a finished run is kept)."""
    video_episodes: int = 2
    """Evaluation episodes written to the run's video (0 to skip)."""
    export_dir: str = ""
    """Export destination for --stage export (default: <run>/export)."""

    def __post_init__(self):
        check_choice("task", self.task, TASKS)
        check_choice("policy", self.policy, POLICIES)
        check_choice("condition", self.condition, CONDITIONS)
        check_choice("policy preset", self.policy_preset, POLICY_PRESETS)
        check_choice("preset", self.preset, PRESETS)
        positive = (
            "steps batch_size episodes episode_steps image_size collect_batch eval_episodes "
            "checkpoint_every keep_checkpoints log_every n_seeds solver_iterations "
            "solver_ls_iterations"
        ).split()
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a positive integer, got {v!r}"
                )
        if not 1 <= self.audio_rate_hz <= 30 or 30 % self.audio_rate_hz:
            raise ValueError(
                f"--audio-rate-hz must divide the 30 Hz control rate (1, 2, 3, 5, 6, 10, 15, 30), "
                f"got {self.audio_rate_hz}"
            )
        if self.eval_every < 0 or self.video_episodes < 0:
            raise ValueError("--eval-every and --video-episodes must be >= 0")
        if self.image_size < 16:
            raise ValueError(f"--image-size must be >= 16 px, got {self.image_size}")
        if not self.lr_scale > 0:
            raise ValueError(f"--lr-scale must be > 0, got {self.lr_scale}")

    @property
    def env_overrides(self) -> dict:
        """``envs.make`` overrides of this run (the physics solver's iterations)."""
        return {"iterations": self.solver_iterations, "ls_iterations": self.solver_ls_iterations}

    @property
    def name(self) -> str:
        """The run folder name."""
        return self.run_name or f"{self.task}_{self.policy}_{self.condition}_s{self.seed}"


def _paper(**kw) -> RunConfig:
    return RunConfig(
        preset="paper",
        episode_steps=700,
        policy_preset="paper",
        steps=PAPER_STEPS["localization"],
        batch_size=PAPER_BATCH["act"],
        episodes=PAPER_EPISODES["localization"],
        image_size=224,
        # The host holds a batch's records until its last episode ends: at 224 px, 128
        # episodes of up to 700 steps are at most 49 GB (256 would be 99 GB).
        collect_batch=128,
        eval_every=10_000,
        eval_episodes=100,
        checkpoint_every=10_000,
        n_seeds=3,
        log_every=100,
        video_episodes=4,
        **kw,
    )


#: Named presets. ``quick``: the whole loop on a 2-core CPU in minutes (small images and networks,
#: few demonstrations: it shows the machinery works, not the paper's numbers). ``ci``: seconds, for
#: tests. ``paper``: the paper's settings (GPU).
PRESETS: dict[str, RunConfig] = {}


def _build_presets() -> None:
    PRESETS["quick"] = RunConfig()
    PRESETS["ci"] = RunConfig(
        preset="ci",
        policy_preset="ci",
        steps=4,
        batch_size=2,
        episodes=2,
        episode_steps=360,
        image_size=32,
        collect_batch=2,
        eval_episodes=2,
        checkpoint_every=2,
        log_every=2,
        video_episodes=1,
    )
    PRESETS["paper"] = _paper()


def preset(name: str, **overrides) -> RunConfig:
    """The named preset with ``overrides`` applied; paper defaults follow the task and policy."""
    check_choice("preset", name, PRESETS)
    base = PRESETS[name]
    if name == "paper":
        task = overrides.get("task", base.task)
        policy = overrides.get("policy", base.policy)
        check_choice("task", task, TASKS)
        check_choice("policy", policy, POLICIES)
        base = dataclasses.replace(
            base,
            steps=PAPER_STEPS[task],
            episodes=PAPER_EPISODES[task],
            batch_size=PAPER_BATCH[policy],
            eval_every=PAPER_STEPS[task] // 10,
        )
    return dataclasses.replace(base, **overrides)


# PRESETS must exist before RunConfig instances validate their own preset name.
PRESETS.update(dict.fromkeys(("quick", "ci", "paper")))
_build_presets()
