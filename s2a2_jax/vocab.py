"""The project's one vocabulary: the names of tasks, policies, conditions and stages, and the one
choice check every package uses for them.

Standard library only, so ``envs``, ``audio`` and ``policies`` may import it without pulling in
anything heavy (``s2a2_jax/__init__.py`` imports nothing).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import Any, Literal, get_args

Task = Literal["localization", "identification", "li", "exploratory"]
Policy = Literal["act", "diffusion", "vqbet", "pi0"]
Condition = Literal[
    "baseline", "s2a2", "wo_spec", "wo_spat", "oracle", "oracle_blind", "oracle_heard"
]
PolicyPreset = Literal["paper", "tiny", "quick", "ci"]
Stage = Literal[
    "collect",
    "train",
    "eval",
    "all",
    "analyze",
    "export",
    "table",
    "featurize",
    "sweep",
    "export-dataset",
]

#: Task names, in the paper's order.
TASKS: tuple[str, ...] = get_args(Task)
#: Policy names, in the paper's order.
POLICIES: tuple[str, ...] = get_args(Policy)
#: Input conditions of the paper's results table (Sec. 4.1).
CONDITIONS: tuple[str, ...] = ("baseline", "s2a2", "wo_spec", "wo_spat")
#: Diagnostic input conditions of this stack, NOT in the paper (the learning ladder,
#: ``s2a2_jax.ladder``): vectors only, no image and no audio encoder. ``oracle``: the state
#: plus the simulator's privileged facts (object centres, which object sounds, which sound);
#: ``oracle_blind``: without the acoustic facts; ``oracle_heard``: the acoustic facts replaced
#: by the front-end's live estimate (spatial-map peak position, spectrogram band energies).
DIAGNOSTIC_CONDITIONS: tuple[str, ...] = ("oracle", "oracle_blind", "oracle_heard")
#: Widths of the diagnostic conditions' vector observations (besides ``state``; produced by
#: ``s2a2_jax.pipeline.privileged_obs``, stored by collection, concatenated to the state by the
#: policies): object centres (2 objects x 3, m), the simulator's acoustic facts (one-hot of the
#: sounding object, one-hot of the sound), the front-end's estimate (spatial-map peak x, y in m
#: + 4 spectrogram band energies).
VECTOR_DIMS: dict[str, int] = {"objects": 10, "truth": 6, "heard": 6}
#: Every input condition a policy accepts: the paper's, then the diagnostic ones.
ALL_CONDITIONS: tuple[str, ...] = get_args(Condition)
if ALL_CONDITIONS != CONDITIONS + DIAGNOSTIC_CONDITIONS:
    raise ImportError(f"vocab.Condition {ALL_CONDITIONS} != {CONDITIONS + DIAGNOSTIC_CONDITIONS}")
#: Policy size presets.
POLICY_PRESETS: tuple[str, ...] = get_args(PolicyPreset)
#: Stages of ``train.py``.
STAGES: tuple[str, ...] = get_args(Stage)
SeedBatching = Literal["vmap", "map", "matmul"]
#: How the seeds of one policy share a program (a training step, an evaluation rollout):
#: ``vmap`` (one vectorized program: a convolution whose kernel differs per seed becomes one
#: grouped convolution of S groups), ``map`` (``lax.map``: the seeds one after another in the
#: same program, each with plain convolutions) or ``matmul`` (vmapped, every convolution of the
#: policies computed as patches times its kernel: a matmul batched over the seeds,
#: ``policies.encoders.conv2d`` / ``conv1d``). The same results to float32 rounding.
SEED_BATCHING: tuple[str, ...] = get_args(SeedBatching)
#: The default: ``matmul``, the fastest measured on a GPU and on the CPU (the figures:
#: ``docs/performance.md``, "The paper-scale cell").
DEFAULT_SEED_BATCHING: SeedBatching = "matmul"


def closest(value: Any, valid: Iterable[Any]) -> str | None:
    """The valid choice closest to ``value`` (``difflib``), or None when nothing is close."""
    close = difflib.get_close_matches(str(value), [str(v) for v in valid], n=1)
    return close[0] if close else None


def unknown(kind: str, value: Any, valid: Iterable[Any]) -> ValueError:
    """A ValueError naming the bad ``value`` of ``kind``, the valid choices and the closest."""
    valid = list(valid)
    near = closest(value, valid)
    hint = f"; did you mean {near!r}?" if near is not None else ""
    return ValueError(f"unknown {kind} {value!r}; valid: {', '.join(map(str, valid))}{hint}")


def check_choice(kind: str, value: Any, valid: Iterable[Any]) -> Any:
    """Returns ``value`` if it is one of ``valid``; else raises :func:`unknown`'s error."""
    valid = list(valid)
    if value in valid:
        return value
    raise unknown(kind, value, valid)
