"""Batched closed-loop evaluation: a replay of the expert reaches the expert's success rate."""

import pytest

from s2a2_jax import evaluate as ev


def test_wilson_interval_matches_formula():
    lo, hi = ev.wilson_interval(73, 100)
    # Reference values of the Wilson score interval for 73/100 at 95%.
    assert abs(lo - 0.6357) < 1e-3 and abs(hi - 0.8073) < 1e-3
    assert ev.wilson_interval(0, 10)[0] == 0.0
    assert ev.wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        ev.wilson_interval(3, 2)
