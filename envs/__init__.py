"""Vectorized MJX environments for the four S2A2 acoustic-aware manipulation tasks.

``envs.names()`` lists the tasks, ``envs.make(name, **overrides)`` builds one (overrides are
fields of ``envs.tasks.TaskConfig``), and ``envs.render(env, state, size=(H, W))`` draws the
``front`` and ``side`` cameras (the renderer is ``envs.camera``, imported on first call).
Importing this package imports neither mujoco nor torch; ``make`` imports mujoco and JAX.
"""

from __future__ import annotations

from s2a2_jax.vocab import TASKS, check_choice


def names() -> tuple[str, ...]:
    """The registered task names, in the paper's order (``s2a2_jax.vocab.TASKS``)."""
    return TASKS


def make(name: str, **overrides):
    """Builds the environment of task ``name``.

    Args:
        name: one of ``names()``.
        **overrides: ``envs.tasks.TaskConfig`` fields to change (e.g. ``episode_length=200``).

    Raises:
        ValueError: unknown task name (lists the valid ones and the closest) or bad override.
    """
    check_choice("task", name, TASKS)
    from envs import tasks

    return tasks.make_task(name, **overrides)


def render(env, state, size=(96, 96)):
    """RGB images of the ``front`` and ``side`` cameras: uint8 (2, H, W, 3) for one state.

    Leading batch axes of ``state`` are vmapped over. Delegates to ``envs.camera.render``.
    """
    from envs import camera

    return camera.render(env, state, size)


__all__ = ["make", "names", "render"]
