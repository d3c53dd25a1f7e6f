"""Vectorized MJX environments for the four S2A2 acoustic-aware manipulation tasks.

``envs.names()`` lists the tasks, ``envs.make(name, **overrides)`` builds one (overrides are
fields of ``envs.tasks.TaskConfig``), and ``envs.render(env, state, size=(H, W))`` draws the
``front`` and ``side`` cameras (implemented in ``envs/render.py``, imported on first call).
Importing this package imports neither mujoco nor torch; ``make`` imports mujoco and JAX.
"""

from __future__ import annotations

import difflib
import sys
import types

#: Task names, in the paper's order.
_TASKS = ("localization", "identification", "li", "exploratory")


def names() -> tuple[str, ...]:
    """The registered task names."""
    return _TASKS


def make(name: str, **overrides):
    """Builds the environment of task ``name``.

    Args:
        name: one of ``names()``.
        **overrides: ``envs.tasks.TaskConfig`` fields to change (e.g. ``episode_length=200``).

    Raises:
        ValueError: unknown task name (lists the valid ones and the closest) or bad override.
    """
    if name not in _TASKS:
        close = difflib.get_close_matches(str(name), _TASKS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown task {name!r}; valid tasks: {list(_TASKS)}{hint}")
    from envs import tasks

    return tasks.make_task(name, **overrides)


def render(env, state, size=(96, 96)):
    """RGB images of the ``front`` and ``side`` cameras: uint8 (2, H, W, 3).

    Delegates to ``envs.render.render`` (the module ``envs/render.py``), imported on first call.
    """
    import importlib

    mod = importlib.import_module("envs.render")
    return mod.render(env, state, size)


class _CallableModule(types.ModuleType):
    """A module that can be called like its own ``render`` function."""

    def __call__(self, env, state, size=(96, 96)):
        return self.render(env, state, size)


class _EnvsPackage(types.ModuleType):
    # Importing the submodule ``envs.render`` makes Python set the package attribute ``render``
    # to that module, hiding the ``render`` function above. Make that module callable instead,
    # so ``envs.render(env, state, size)`` works however the submodule was first imported.
    def __setattr__(self, name, value):
        if name == "render" and isinstance(value, types.ModuleType):
            if not isinstance(value, _CallableModule):
                value.__class__ = _CallableModule
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _EnvsPackage


__all__ = ["make", "names", "render"]
