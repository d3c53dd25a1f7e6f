"""The batch stream of a training run, positioned for exact resume.

:meth:`Trainer.fit <s2a2_jax.train.trainer.Trainer.fit>` accepts batches as

* a callable ``start_step -> iterator`` (e.g. ``data.Sampler.iterate``): called once with the
  step the run starts (or resumes) at; exact resume if batch ``i`` depends only on ``i``;
* an iterable with ``state_dict()`` / ``load_state_dict(d)``: its state after the last trained
  batch is stored in each checkpoint and restored on resume;
* any other iterable: on resume the batches already consumed are skipped (exact for a
  deterministic stream). A re-iterable that runs out (a list, an epoch loader) is started
  again; an iterator that runs out is an error.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any


def batch_stream(batches: Any, start_step: int, data_position: Any = None) -> Iterator:
    """Endless stream of ``batches`` positioned after ``start_step`` consumed batches.

    Args:
        batches: any of the three forms of the module doc.
        start_step: batches the run has consumed (the step it starts or resumes at).
        data_position: the checkpoint's stored :func:`loader_position` (or None).

    Raises:
        ValueError: (while iterating) an iterator ran out, or a re-iterable yields nothing.
    """
    if callable(batches) and not isinstance(batches, Iterable):
        yield from batch_stream(batches(start_step), 0, None)
        return
    reiterable = not isinstance(batches, Iterator)
    restorable = hasattr(batches, "load_state_dict") and hasattr(batches, "state_dict")
    if start_step and restorable and data_position is not None:
        batches.load_state_dict(data_position)
        to_skip = 0
    else:
        to_skip = start_step
    it, n, fresh = iter(batches), 0, True
    while True:
        try:
            batch = next(it)
            fresh = False
        except StopIteration:
            if not reiterable or fresh:
                raise ValueError(
                    f"the batch iterator ran out after {n} batches (needed more to reach "
                    f"step {start_step + max(n - to_skip, 0) + 1}); give an endless iterator "
                    f"or a re-iterable (a list, an epoch loader)"
                ) from None
            it, fresh = iter(batches), True
            continue
        n += 1
        if n > to_skip:
            yield batch


def loader_position(batches: Any, consumed: int) -> Any:
    """What a checkpoint stores to resume ``batches``: its ``state_dict()`` when it has one,
    else ``{"batches_consumed": consumed}``."""
    if hasattr(batches, "state_dict"):
        return batches.state_dict()
    return {"batches_consumed": consumed}
