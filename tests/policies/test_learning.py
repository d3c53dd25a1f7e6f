"""Learning test that can fail: the correct action depends only on the acoustic inputs.

The task (``acoustic_task`` in conftest.py): a hidden side c = +-1 sets the spatial map's peak
(left/right) and the spectrogram's band (low/high); RGB and state are noise independent of c;
the expert chunk is 0.8 c. Each policy trained on s2a2 inputs must fit it on held-out samples
and must follow the acoustics: on the same held-out RGB and state with the acoustic side flipped,
its prediction flips too. That the task cannot be solved without the acoustics is shown once,
for the data (a linear probe of RGB + state is at chance) and for a model (ACT trained on
baseline inputs stays at chance); the VQ-BeT and pi0 variants live in their test modules.
"""

import numpy as np
import pytest

import policies


def test_rgb_and_state_carry_no_information_about_the_side(acoustic_task):
    from sklearn.linear_model import LogisticRegression

    cfg = policies.config("act", "ci", "s2a2")
    (train, c_train), (test, c_test) = (
        acoustic_task.make_data(cfg, n, s) for n, s in ((128, 1), (64, 2))
    )

    def feats(batch, keys):
        return np.concatenate(
            [np.asarray(batch["obs"][k]).reshape(batch["actions"].shape[0], -1) for k in keys],
            axis=1,
        )

    for keys, lo, hi in (
        (("rgb", "state"), 0.0, 0.75),
        (("spatial_map", "spectrogram"), 0.95, 1.0),
    ):
        clf = LogisticRegression(C=1.0, max_iter=2000).fit(feats(train, keys), c_train)
        acc = clf.score(feats(test, keys), c_test)
        assert lo <= acc <= hi, (keys, acc)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, steps, lr, overrides, with_baseline",
    [
        ("act", 100, 1e-3, {}, True),
        # x0 prediction learns in a few hundred steps; epsilon prediction (the paper) needs
        # thousands. Both share the encoders and conditioning under test.
        ("diffusion", 120, 1e-3, {"prediction_type": "sample"}, False),
    ],
)
def test_acoustic_task_needs_acoustic_inputs(
    acoustic_task, name, steps, lr, overrides, with_baseline
):
    cfg = policies.config(name, "ci", "s2a2", **overrides)
    err, err_flip, (loss,), _ = acoustic_task.train_and_eval(cfg, ((None, steps),), lr)
    print(f"{name}: held-out |error| s2a2 {err:.3f}, acoustics flipped {err_flip:.3f}")
    assert err < 0.25, (err, loss[-10:])
    assert err_flip < 0.25, err_flip
    if with_baseline:
        cfg = policies.config(name, "ci", "baseline", **overrides)
        err_base, _, (loss_base,), _ = acoustic_task.train_and_eval(cfg, ((None, steps),), lr)
        print(f"{name}: held-out |error| baseline {err_base:.3f}")
        assert err_base > 0.5, (err_base, loss_base[-10:])
