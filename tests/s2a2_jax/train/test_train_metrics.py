"""Tests of s2a2_jax.train.metrics: metrics.jsonl, and TensorBoard event files (scalars, images,
histograms) read back record by record with tensorboardX's protobuf and CRC-32C."""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from tensorboardX.crc32c import crc32c
from tensorboardX.proto import event_pb2

from s2a2_jax.train.metrics import MetricsLogger


def masked_crc(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_event_file(path: Path) -> list:
    """Every ``Event`` of one file (TFRecord framing: length, its CRC, data, its CRC); raises
    ValueError on a record whose CRC does not match."""
    data, events, pos = path.read_bytes(), [], 0
    while pos < len(data):
        header = data[pos : pos + 8]
        (n,) = struct.unpack("<Q", header)
        if struct.unpack("<I", data[pos + 8 : pos + 12])[0] != masked_crc(header):
            raise ValueError(f"corrupted record header at byte {pos}")
        body = data[pos + 12 : pos + 12 + n]
        if struct.unpack("<I", data[pos + 12 + n : pos + 16 + n])[0] != masked_crc(body):
            raise ValueError(f"corrupted record body at byte {pos}")
        ev = event_pb2.Event()
        ev.ParseFromString(body)
        events.append(ev)
        pos += 16 + n
    return events


def event_files(logdir: Path) -> list[Path]:
    return sorted(logdir.glob("events.out.tfevents.*"))


def scalars_by_step(events) -> dict[int, dict[str, float]]:
    out: dict[int, dict[str, float]] = {}
    for ev in events:
        for v in ev.summary.value:
            if v.WhichOneof("value") == "simple_value":
                out.setdefault(ev.step, {})[v.tag] = v.simple_value
    return out


def test_event_file_parses_with_tensorboard_protobuf(tmp_path):
    logger = MetricsLogger(tmp_path, seeds=[0, 5])
    logger.log("train", 3, "train", {"loss": np.asarray([0.25, 0.5]), "lr": 1e-4}, {"x": 1})
    logger.log("eval", 300, "train", {"success": 0.5, "tag": "text"})
    logger.close()
    files = event_files(tmp_path / "tb" / "seed_0")
    assert len(files) == 1
    events = read_event_file(files[0])
    assert events[0].file_version == "brain.Event:2"
    got = scalars_by_step(events)
    assert sorted(got) == [3, 300]
    assert got[3] == pytest.approx({"train/loss": 0.25, "train/lr": 1e-4})
    assert got[300] == {"eval/success": 0.5}  # the string went to metrics.jsonl only
    other = scalars_by_step(read_event_file(event_files(tmp_path / "tb" / "seed_5")[0]))
    assert other[3] == pytest.approx({"train/loss": 0.5, "train/lr": 1e-4})
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["kind"], r["step"], r["seed"]) for r in lines] == [
        ("train", 3, 0),
        ("train", 3, 5),
        ("eval", 300, 0),
        ("eval", 300, 5),
    ]
    assert lines[1]["loss"] == 0.5 and lines[0]["x"] == 1 and lines[2]["tag"] == "text"
    raw = bytearray(files[0].read_bytes())  # corrupt one byte of the last record
    raw[-6] ^= 0xFF
    files[0].write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="corrupted"):
        read_event_file(files[0])


def test_images_and_histograms(tmp_path):
    acoustic_map = np.linspace(-2.0, 6.0, 12).reshape(3, 4)
    acoustic_map[0, 0] = np.nan
    rgb = np.arange(2 * 5 * 3, dtype=np.uint8).reshape(2, 5, 3)
    with MetricsLogger(tmp_path, seeds=[0, 1]) as logger:
        logger.images(7, {"eval/map": acoustic_map, "eval/rgb": rgb})
        logger.histogram(7, "eval/actions", np.asarray([0.0, 1.0, 1.0, np.inf, 3.0]), seed=1)
        with pytest.raises(ValueError, match=r"\(H, W\) or \(H, W, 3\)"):
            logger.images(7, {"bad": np.zeros((2, 2, 2))})
        with pytest.raises(ValueError, match="seed 9"):
            logger.histogram(7, "x", [1.0], seed=9)
    images = {}
    for ev in read_event_file(event_files(tmp_path / "tb" / "seed_0")[0]):
        for v in ev.summary.value:
            if v.WhichOneof("value") == "image":
                assert ev.step == 7
                images[v.tag] = np.asarray(Image.open(io.BytesIO(v.image.encoded_image_string)))
    assert images["eval/map"].shape == (3, 4, 3)
    gray = images["eval/map"][..., 0].astype(int)
    np.testing.assert_array_equal(images["eval/map"][..., 1], gray)  # gray as RGB
    assert gray[0, 0] == 0 and gray[0, 1] == 0 and gray[-1, -1] == 255  # NaN black; min..max
    assert np.all(np.diff(gray.reshape(-1)[1:]) >= 0)
    np.testing.assert_array_equal(images["eval/rgb"], rgb)
    hists = [
        (ev.step, v.tag, v.histo)
        for ev in read_event_file(event_files(tmp_path / "tb" / "seed_1")[0])
        for v in ev.summary.value
        if v.WhichOneof("value") == "histo"
    ]
    assert len(hists) == 1
    step, tag, histo = hists[0]
    assert (step, tag) == (7, "eval/actions")
    assert (histo.num, histo.min, histo.max, histo.sum) == (4, 0, 3, 5)  # Inf dropped


def test_resume_keeps_one_history(tmp_path):
    with MetricsLogger(tmp_path, seeds=[0]) as logger:
        for step in (2, 4, 6):
            logger.log("train", step, "train", {"loss": float(step)})
    with MetricsLogger(tmp_path, seeds=[0], resume_step=4) as logger:
        logger.log("train", 6, "train", {"loss": 60.0})
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["loss"]) for r in lines] == [(2, 2.0), (4, 4.0), (6, 60.0)]
    first, second = event_files(tmp_path / "tb" / "seed_0")
    assert scalars_by_step(read_event_file(first)) == {s: {"train/loss": s} for s in (2, 4, 6)}
    resumed = read_event_file(second)
    # TensorBoard drops the first file's events from step 5 on (SessionLog START at step 5)
    assert any(ev.step == 5 and ev.session_log.status == ev.session_log.START for ev in resumed)
    assert scalars_by_step(resumed) == {6: {"train/loss": 60.0}}
    # a fresh run replaces the history; tensorboard=False writes no event files
    with MetricsLogger(tmp_path / "b", seeds=[0], tensorboard=False) as logger:
        logger.log("train", 1, "train", {"loss": 1.0})
        logger.images(1, {"map": np.zeros((2, 2))})
    assert not (tmp_path / "b" / "tb").exists()
    with MetricsLogger(tmp_path, seeds=[0]) as logger:
        logger.log("train", 1, "train", {"loss": 1.0})
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 1
