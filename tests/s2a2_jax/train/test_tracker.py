"""The optional experiment tracker: chosen by $S2A2_TRACKER, its run id kept for resume."""

import json
import sys
import types

import pytest

from s2a2_jax.train import metrics


class _FakeWandb(types.ModuleType):
    def __init__(self):
        super().__init__("wandb")
        self.inits, self.logged = [], []

    def init(self, **kw):
        self.inits.append(kw)
        return types.SimpleNamespace(
            log=lambda d, step: self.logged.append((step, d)), finish=lambda: None
        )


def test_tracker_logs_scalars_and_resumes_its_run(tmp_path, monkeypatch):
    fake = _FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    monkeypatch.setenv(metrics.TRACKER_ENV, "wandb")
    with metrics.MetricsLogger(tmp_path, [0, 1], tensorboard=False) as ml:
        ml.log("train", 3, "main", {"loss": [0.5, 0.25]})
    run_id = json.loads((tmp_path / "tracker.json").read_text())["run_id"]
    assert fake.inits[0]["id"] == run_id and fake.inits[0]["mode"] == "offline"
    assert fake.logged == [(3, {"train/loss/seed_0": 0.5}), (3, {"train/loss/seed_1": 0.25})]
    with metrics.MetricsLogger(tmp_path, [0, 1], tensorboard=False, resume_step=3):
        pass
    assert fake.inits[1]["id"] == run_id  # the resumed run continues the tracked one
    with metrics.MetricsLogger(tmp_path, [0], tensorboard=False):
        pass
    assert fake.inits[2]["id"] != run_id  # a fresh run gets a new id
    monkeypatch.setenv(metrics.TRACKER_ENV, "mlflow")
    with pytest.raises(ValueError, match="unknown tracker 'mlflow'"):
        metrics.MetricsLogger(tmp_path, [0], tensorboard=False)
