"""audio.calibration: setup files (read, validate, write) and the sound-card channel map."""

import copy
import json
import os

import numpy as np
import pytest

from audio import calibration as C


def sim_dict():
    return C.load_setup("sim_circle").to_dict()


def write(tmp_path, d, name="rig.json"):
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


def two_device_setup():
    """Arrays 0, 1 on a 16-channel card in reversed order, arrays 2, 3 on a second card."""
    base = C.sim_setup()
    specs = []
    for a, s in enumerate(base.arrays):
        if a < 2:
            chans = tuple(15 - (8 * a + m) for m in range(8))
            specs.append(C.ArraySpec(s.center_m, "cardA", chans, radius_m=s.radius_m))
        else:
            chans = tuple(2 * m + (a - 2) for m in range(8))  # interleaved
            specs.append(C.ArraySpec(s.center_m, "cardB", chans, radius_m=s.radius_m))
    devices = (C.Device("cardA", 16), C.Device("cardB", 18, index=3))
    return C.Setup("two_cards", 16000, devices, tuple(specs), base.room_bounds_m)


def test_round_trip_json_and_yaml(tmp_path):
    setup = two_device_setup()
    for name in ("rig.json", "rig.yaml"):
        if name.endswith("yaml"):
            pytest.importorskip("yaml")
        p = C.save_setup(setup, tmp_path / name)
        back = C.load_setup(p)
        assert back == setup
        np.testing.assert_array_equal(back.geometry.mic_pos, setup.geometry.mic_pos)
        np.testing.assert_array_equal(back.channel_index, setup.channel_index)
    assert sorted(os.listdir(tmp_path)) == ["rig.json", "rig.yaml"]  # no temporary file left


def test_channel_map_turns_a_sound_card_frame_into_mic_order():
    setup = two_device_setup()
    assert setup.n_channels == 34
    rng = np.random.default_rng(0)
    mics = rng.standard_normal((100, 32)).astype(np.float32)  # (n, 32) in front-end order
    frame = np.full((100, 34), np.nan, np.float32)  # unused channels stay NaN
    for a, spec in enumerate(setup.arrays):
        off = 0 if spec.device == "cardA" else 16
        for m, ch in enumerate(spec.channels):
            frame[:, off + ch] = mics[:, 8 * a + m]
    out = setup.to_mic_order(frame)
    assert out.shape == (100, 32) and out.dtype == np.float32
    np.testing.assert_array_equal(out, mics)
    m_b, ch_b = setup.device_channel_index("cardB")
    np.testing.assert_array_equal(m_b, np.arange(16, 32))
    np.testing.assert_array_equal(frame[:, 16 + ch_b], mics[:, m_b])
    with pytest.raises(ValueError, match=r"needs \(n, >= 32\) channels \(34 over devices"):
        setup.to_mic_order(frame[:, :20])
    with pytest.raises(ValueError, match="did you mean 'cardA'"):
        setup.device_channel_index("cardAA")


def test_mic_order_and_rotation_move_the_microphones(tmp_path):
    d = sim_dict()
    d["arrays"][0]["mic_order"] = [0, 7, 6, 5, 4, 3, 2, 1]
    d["arrays"][1]["rotation_rad"] = 0.25
    s = C.load_setup(write(tmp_path, d))
    ref = C.load_setup("sim_circle").geometry.mic_pos
    np.testing.assert_array_equal(s.geometry.mic_pos[:8], ref[:8][[0, 7, 6, 5, 4, 3, 2, 1]])
    assert not np.allclose(s.geometry.mic_pos[8:16], ref[8:16])
    np.testing.assert_array_equal(s.geometry.mic_pos[16:], ref[16:])


def bad(tmp_path, edit, match, **kw):
    d = copy.deepcopy(sim_dict())
    edit(d)
    with pytest.raises(ValueError, match=match):
        C.load_setup(write(tmp_path, d), **kw)


def test_validation_names_the_cause(tmp_path):
    def dup(d):
        d["arrays"][2]["channels"][3] = 5

    bad(tmp_path, dup, r"duplicate channel 5 of device 'sim': array 0 mic 5 and array 2 mic 3")

    def outside(d):
        d["arrays"][1]["center_m"] = [9.99, 5.0, 0.75]

    bad(tmp_path, outside, r"microphone 8 \(array 1 mic 0\) .* outside the room")
    # the room from an argument (the real rectangle has none in its file)
    with pytest.raises(ValueError, match="outside the room"):
        C.load_setup("real_rectangle", room_bounds_m=((0, 0, 0), (10, 10, 3)))

    def short(d):
        d["arrays"][3]["channels"] = d["arrays"][3]["channels"][:7]

    bad(tmp_path, short, r"array 3: wrong counts: 8 mic_order entries and 7 channels")

    def not_perm(d):
        d["arrays"][0]["mic_order"] = [0, 1, 2, 3, 4, 5, 6, 6]

    bad(tmp_path, not_perm, "mic_order must be a permutation")
    bad(tmp_path, lambda d: None, "n_arrays is 4, expected 3", n_arrays=3)
    bad(tmp_path, lambda d: None, "mics_per_array is 8, expected 6", mics_per_array=6)

    def nan(d):
        d["arrays"][0]["center_m"][1] = float("nan")

    bad(tmp_path, nan, r"array 0: center_m must be finite")

    def nan_rot(d):
        d["arrays"][0]["rotation_rad"] = float("inf")

    bad(tmp_path, nan_rot, "rotation_rad must be finite")

    def typo(d):
        d["arrays"][0]["chanels"] = d["arrays"][0].pop("channels")

    bad(tmp_path, typo, "unknown key in .* 'chanels'.*did you mean 'channels'")

    def typo_top(d):
        d["fs_hzz"] = d.pop("fs_hz")

    bad(tmp_path, typo_top, "unknown key .* 'fs_hzz'.*did you mean 'fs_hz'")

    def device_typo(d):
        d["arrays"][1]["device"] = "sin"

    bad(tmp_path, device_typo, "unknown device of .*array 1 'sin'.*did you mean 'sim'")

    def beyond(d):
        d["devices"][0]["n_channels"] = 30

    bad(tmp_path, beyond, r"array 3, mic 6: channel 30 is not in 0..29 of device 'sim'")

    def rate(d):
        d["fs_hz"] = 44100.0

    bad(tmp_path, rate, "fs_hz must be an integer rate")

    def rate_low(d):
        d["fs_hz"] = 100

    bad(tmp_path, rate_low, "fs_hz must be an integer rate")
    bad(tmp_path, lambda d: None, "fs_hz is 16000, expected 48000", fs_hz=48000)

    def version(d):
        d["version"] = 2

    bad(tmp_path, version, "version 2; this reader takes")

    def missing(d):
        del d["devices"]

    bad(tmp_path, missing, r"misses required keys \['devices'\]")


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        C.load_setup(tmp_path / "nope.json")
    with pytest.raises(ValueError, match="unknown setup 'sim_circel'.*did you mean 'sim_circle'"):
        C.load_setup("sim_circel")
    junk = tmp_path / "junk.json"
    junk.write_text("{not json")
    with pytest.raises(ValueError, match="cannot parse setup file"):
        C.load_setup(junk)
    with pytest.raises(ValueError, match="must be an audio.calibration.Setup"):
        C.save_setup({"name": "x"}, tmp_path / "x.json")


def test_save_is_atomic(tmp_path, monkeypatch):
    p = C.save_setup(C.sim_setup(), tmp_path / "rig.json")
    before = p.read_bytes()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(C.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        C.save_setup(two_device_setup(), p)
    assert p.read_bytes() == before  # the old file is intact
    assert os.listdir(tmp_path) == ["rig.json"]  # and the temporary file is gone
