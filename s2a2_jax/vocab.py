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
Condition = Literal["baseline", "s2a2", "wo_spec", "wo_spat"]
PolicyPreset = Literal["paper", "tiny", "quick", "ci"]
Stage = Literal["collect", "train", "eval", "all", "analyze", "export", "table"]

#: Task names, in the paper's order.
TASKS: tuple[str, ...] = get_args(Task)
#: Policy names, in the paper's order.
POLICIES: tuple[str, ...] = get_args(Policy)
#: Input conditions of the paper's results table.
CONDITIONS: tuple[str, ...] = get_args(Condition)
#: Policy size presets.
POLICY_PRESETS: tuple[str, ...] = get_args(PolicyPreset)
#: Stages of ``train.py``.
STAGES: tuple[str, ...] = get_args(Stage)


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
