"""Adversarial command lines: values tyro accepts but the run cannot use, contradictory flags,
and runtime errors reported in one line (no simulator, no training)."""

from __future__ import annotations

import pytest

import train


def _err(capsys) -> str:
    return " ".join(capsys.readouterr().err.replace("│", " ").split())


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--lr-scale", "inf"], "--lr-scale must be a finite number > 0"),
        (["--lr-scale", "nan"], "--lr-scale must be a finite number > 0"),
        (["--lr-scale", "-1"], "--lr-scale must be a finite number > 0"),
        (["--image-size", "100000"], r"--image-size must be in \[16, 512\]"),
        (["--seed", "-1"], r"--seed must be an integer in \[0, 2\*\*32\)"),
        (["--seed", str(2**32)], r"--seed must be an integer in \[0, 2\*\*32\)"),
        (["--seed", str(2**32 - 1), "--n-seeds", "2"], "runs seeds past 2\\*\\*32 - 1"),
        (["--resume", "--overwrite"], "--resume continues .* --overwrite deletes"),
    ],
)
def test_unusable_flags_are_refused(capsys, flags, match):
    import re

    with pytest.raises(SystemExit) as e:
        train.parse(["--preset", "ci", *flags])
    assert e.value.code != 0
    assert re.search(match, _err(capsys))


def test_runtime_error_is_one_line_naming_the_cause(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(train.DEBUG_ENV, raising=False)
    monkeypatch.setenv("S2A2_COMPILATION_CACHE", "off")
    args = [
        "--preset",
        "ci",
        "--stage",
        "train",
        "--data-dir",
        str(tmp_path / "none"),
        "--out-dir",
        str(tmp_path / "runs"),
    ]
    assert train.main(args) == 1
    err = capsys.readouterr().err
    assert "train.py: error: DatasetError:" in err and "no dataset here" in err
    assert "Traceback" not in err and len(err.splitlines()) == 2
    from s2a2_jax.data import DatasetError

    with pytest.raises(DatasetError):  # --debug: the exception itself, with its traceback
        train.main([*args, "--debug"])
