"""Fixtures shared by the end-to-end tests of ``train.py`` (test_run_ci, test_sweep, test_table).

Each of them used to collect the same ``--preset ci`` dataset (localization, 32 px, 2
demonstrations of up to 360 steps, seed 0) into a folder of its own: three simulations of the
same episodes. The dataset is now collected once per test process, through ``train.py --stage
collect``, and each test gets a fresh copy of it in its own data folder (its runs, re-featurized
variants and resumed collections stay its own).
"""

import shutil

import pytest

#: The ci preset's dataset folder name (``s2a2_jax.data.dataset_dir``).
CI_DATASET = "localization_32px"


@pytest.fixture(scope="session")
def _ci_dataset(tmp_path_factory):
    """The ``--preset ci`` dataset, collected by the real collection stage of ``train.py``."""
    import json

    import train

    data_dir = tmp_path_factory.mktemp("ci_dataset")
    assert train.main(["--stage", "collect", "--preset", "ci", "--data-dir", str(data_dir)]) == 0
    root = data_dir / CI_DATASET
    meta = json.loads((root / "dataset.json").read_text())
    assert meta["complete"] and len(meta["episodes"]) == 2, meta
    return root


@pytest.fixture
def ci_data_dir(_ci_dataset, tmp_path):
    """A data folder of the test's own holding a copy of the collected ci dataset."""
    data_dir = tmp_path / "data"
    shutil.copytree(_ci_dataset, data_dir / CI_DATASET)
    return data_dir
