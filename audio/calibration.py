"""Setup (calibration) files: array geometry, the sound-card channel of every microphone, the rate.

A setup describes one rig: each array's centre, rotation and microphone order, the sound-card
channel of every microphone (device + channel), the sampling rate and optionally the room box.
``audio/setups/`` ships two, ``sim_circle`` (``audio.arrays.sim_layout()``) and
``real_rectangle`` (``audio.arrays.real_layout()``). A setup file (JSON; YAML with PyYAML) looks
like::

    {"format": "s2a2-array-setup", "version": 1, "name": "my_rig", "fs_hz": 16000,
     "room_bounds_m": [[0, 0, 0], [10, 10, 3]],
     "devices": [{"name": "UMC1820", "index": null, "n_channels": 32}],
     "arrays": [{"center_m": [5.2, 5.2, 0.75], "rotation_rad": 0.0, "radius_m": 0.035,
                 "mic_order": [0, 1, 2, 3, 4, 5, 6, 7], "device": "UMC1820",
                 "channels": [0, 1, 2, 3, 4, 5, 6, 7]}, ...]}

``room_bounds_m``, ``rotation_rad`` (0), ``radius_m`` (3.5 cm), ``mic_order`` (identity) and a
device's ``index`` (None: select by name) are optional. Microphone ``m`` of an array (the
front-end's order) sits on its circle at azimuth ``rotation_rad + 2 pi mic_order[m] /
mics_per_array`` (counter-clockwise from +x) and is recorded on channel ``channels[m]`` of
``device``. A recording of several devices holds their channels side by side in the order of
``devices``; :meth:`Setup.to_mic_order` maps such a frame to the front-end's order.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from audio.arrays import (
    ARRAY_RADIUS_M,
    MICS_PER_ARRAY,
    PLACEMENT_RADIUS_M,
    SETUPS_DIR,
    ArrayGeometry,
    circular_array,
    real_centers,
    sim_centers,
)
from s2a2_jax.vocab import unknown

#: ``format`` field of a setup file, and the version this module reads and writes.
SETUP_FORMAT = "s2a2-array-setup"
SETUP_VERSION = 1
_TOP_KEYS = ("format", "version", "name", "fs_hz", "room_bounds_m", "devices", "arrays")
_DEVICE_KEYS = ("name", "index", "n_channels")
_ARRAY_KEYS = ("center_m", "rotation_rad", "radius_m", "mic_order", "device", "channels")
_FS_RANGE_HZ = (8000, 384000)


@dataclasses.dataclass(frozen=True)
class Device:
    """One sound card (a PortAudio input device).

    Attributes:
        name: the name the setup refers to, and the PortAudio device name (a substring works)
            when ``index`` is None.
        n_channels: input channels opened on the device (a recording of it has this many).
        index: PortAudio device index, or None to select by ``name``.
    """

    name: str
    n_channels: int
    index: int | None = None


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """One circular microphone array of a setup.

    Attributes:
        center_m: (3,) array centre in metres.
        device: name of the :class:`Device` its microphones are recorded on.
        channels: (mics_per_array,) sound-card channel of each microphone (0-based).
        rotation_rad: azimuth of circle position 0 (counter-clockwise from +x).
        radius_m: array radius in metres.
        mic_order: (mics_per_array,) circle position of each microphone (a permutation).
    """

    center_m: tuple[float, float, float]
    device: str
    channels: tuple[int, ...]
    rotation_rad: float = 0.0
    radius_m: float = ARRAY_RADIUS_M
    mic_order: tuple[int, ...] = tuple(range(MICS_PER_ARRAY))


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _finite(what: str, values) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be numbers, got {values!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be finite, got {values!r}")
    return out


@dataclasses.dataclass(frozen=True)
class Setup:
    """A microphone rig: array geometry, the channel of every microphone, the sampling rate.

    Constructing one validates it (a ValueError naming the cause: wrong counts, duplicate
    channels, channels beyond a device, unknown devices, microphones outside the room,
    non-finite values, a bad rate).

    Attributes:
        name: setup name.
        fs_hz: sampling rate of the sound cards (Hz).
        devices: the sound cards, in the order their channels are concatenated in a recording.
        arrays: the arrays, in the front-end's order.
        room_bounds_m: ``((x0, y0, z0), (x1, y1, z1))`` room box in metres, or None (unchecked).
        geometry: the :class:`ArrayGeometry` (derived).
        channel_index: (n_mics,) int64 column of each front-end microphone in a recording with
            every device's channels side by side (derived).
    """

    name: str
    fs_hz: int
    devices: tuple[Device, ...]
    arrays: tuple[ArraySpec, ...]
    room_bounds_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    geometry: ArrayGeometry = dataclasses.field(init=False, repr=False, compare=False)
    channel_index: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        where = f"setup {self.name!r}"
        if not _is_int(self.fs_hz) or not _FS_RANGE_HZ[0] <= self.fs_hz <= _FS_RANGE_HZ[1]:
            raise ValueError(
                f"{where}: fs_hz must be an integer rate in {list(_FS_RANGE_HZ)} Hz, "
                f"got {self.fs_hz!r}"
            )
        devices = tuple(self.devices)
        if not devices:
            raise ValueError(f"{where}: needs at least one device")
        offsets, seen = {}, 0
        for d in devices:
            if not _is_int(d.n_channels) or d.n_channels < 1:
                raise ValueError(f"{where}: device {d.name!r} n_channels must be >= 1")
            if d.index is not None and (not _is_int(d.index) or d.index < 0):
                raise ValueError(f"{where}: device {d.name!r} index must be an int >= 0 or None")
            if d.name in offsets:
                raise ValueError(f"{where}: duplicate device name {d.name!r}")
            offsets[d.name] = seen
            seen += d.n_channels
        arrays_ = tuple(self.arrays)
        if not arrays_:
            raise ValueError(f"{where}: needs at least one array")
        k = len(arrays_[0].mic_order)
        centers, mic_pos, index, owner = [], [], [], {}
        for a, spec in enumerate(arrays_):
            at = f"{where}, array {a}"
            if len(spec.mic_order) != k or len(spec.channels) != k:
                raise ValueError(
                    f"{at}: wrong counts: {len(spec.mic_order)} mic_order entries and "
                    f"{len(spec.channels)} channels; every array needs {k} (array 0 has {k})"
                )
            if k < 2 or sorted(spec.mic_order) != list(range(k)):
                raise ValueError(
                    f"{at}: mic_order must be a permutation of 0..{k - 1}, got "
                    f"{list(spec.mic_order)}"
                )
            center = _finite(f"{at}: center_m", spec.center_m)
            if len(center) != 3:
                raise ValueError(f"{at}: center_m must have 3 entries, got {len(center)}")
            (rot,) = _finite(f"{at}: rotation_rad", [spec.rotation_rad])
            (radius,) = _finite(f"{at}: radius_m", [spec.radius_m])
            if not radius > 0:
                raise ValueError(f"{at}: radius_m must be > 0, got {radius}")
            if spec.device not in offsets:
                raise unknown(f"device of {at}", spec.device, list(offsets))
            n_ch = next(d.n_channels for d in devices if d.name == spec.device)
            for m, ch in enumerate(spec.channels):
                if not _is_int(ch) or not 0 <= ch < n_ch:
                    raise ValueError(
                        f"{at}, mic {m}: channel {ch!r} is not in 0..{n_ch - 1} of device "
                        f"{spec.device!r}"
                    )
                key = (spec.device, int(ch))
                if key in owner:
                    raise ValueError(
                        f"{where}: duplicate channel {int(ch)} of device {spec.device!r}: "
                        f"array {owner[key][0]} mic {owner[key][1]} and array {a} mic {m}"
                    )
                owner[key] = (a, m)
                index.append(offsets[spec.device] + int(ch))
            centers.append(center)
            mic_pos.append(circular_array(np.array(center), radius, k, rot, spec.mic_order))
        geometry = ArrayGeometry(np.concatenate(mic_pos), np.array(centers), len(arrays_), k)
        room = self.room_bounds_m
        if room is not None:
            lo = _finite(f"{where}: room_bounds_m[0]", room[0])
            hi = _finite(f"{where}: room_bounds_m[1]", room[1])
            if (
                len(room) != 2
                or len(lo) != 3
                or len(hi) != 3
                or not all(a < b for a, b in zip(lo, hi, strict=True))
            ):
                raise ValueError(
                    f"{where}: room_bounds_m must be ((x0,y0,z0), (x1,y1,z1)) with "
                    f"x0 < x1 etc., got {room!r}"
                )
            room = (lo, hi)
            check_inside(geometry, room, where)
        channel_index = np.asarray(index, np.int64)
        channel_index.setflags(write=False)
        object.__setattr__(self, "devices", devices)
        object.__setattr__(self, "arrays", arrays_)
        object.__setattr__(self, "room_bounds_m", room)
        object.__setattr__(self, "geometry", geometry)
        object.__setattr__(self, "channel_index", channel_index)

    @property
    def n_mics(self) -> int:
        """Microphones of the setup."""
        return self.geometry.n_mics

    @property
    def n_channels(self) -> int:
        """Channels of a recording of every device side by side."""
        return sum(d.n_channels for d in self.devices)

    def device_channel_index(self, device: str) -> tuple[np.ndarray, np.ndarray]:
        """``(mics, channels)``: the front-end microphones recorded on ``device`` and their
        channels on it, both (n,) int64."""
        names = [d.name for d in self.devices]
        if device not in names:
            raise unknown("device", device, names)
        mics, chans, m0 = [], [], 0
        for spec in self.arrays:
            if spec.device == device:
                mics.extend(range(m0, m0 + len(spec.channels)))
                chans.extend(int(c) for c in spec.channels)
            m0 += len(spec.channels)
        return np.asarray(mics, np.int64), np.asarray(chans, np.int64)

    def to_mic_order(self, frame) -> np.ndarray:
        """A sound-card frame in the front-end's microphone order.

        Args:
            frame: (n, n_channels) samples, every device's channels side by side in the order
                of ``devices`` (extra trailing channels are ignored).

        Returns:
            (n, n_mics) float32: column ``m`` is front-end microphone ``m``.
        """
        frame = np.asarray(frame)
        need = int(self.channel_index.max()) + 1
        if frame.ndim != 2 or frame.shape[1] < need:
            raise ValueError(
                f"frame has shape {frame.shape}; setup {self.name!r} needs (n, >= {need}) "
                f"channels ({self.n_channels} over devices {[d.name for d in self.devices]})"
            )
        return np.asarray(frame[:, self.channel_index], np.float32)

    def to_dict(self) -> dict:
        """The setup as a JSON-ready dict (the file format of :func:`save_setup`)."""
        out = {"format": SETUP_FORMAT, "version": SETUP_VERSION, "name": self.name}
        out["fs_hz"] = int(self.fs_hz)
        if self.room_bounds_m is not None:
            out["room_bounds_m"] = [list(self.room_bounds_m[0]), list(self.room_bounds_m[1])]
        out["devices"] = [
            {"name": d.name, "index": d.index, "n_channels": int(d.n_channels)}
            for d in self.devices
        ]
        out["arrays"] = [
            {
                "center_m": [float(v) for v in s.center_m],
                "rotation_rad": float(s.rotation_rad),
                "radius_m": float(s.radius_m),
                "mic_order": [int(v) for v in s.mic_order],
                "device": s.device,
                "channels": [int(v) for v in s.channels],
            }
            for s in self.arrays
        ]
        return out


def check_inside(geometry: ArrayGeometry, room_bounds_m, what: str = "geometry") -> None:
    """Raises ValueError naming the first microphone not strictly inside the room box.

    Args:
        geometry: the arrays.
        room_bounds_m: ``((x0, y0, z0), (x1, y1, z1))`` in metres; for an ``audio.room.ShoeBox``
            pass ``((0, 0, 0), room.size_m)``.
        what: name used in the message.
    """
    lo, hi = (np.asarray(b, np.float64) for b in room_bounds_m)
    bad = ~np.all((geometry.mic_pos > lo) & (geometry.mic_pos < hi), axis=-1)
    if np.any(bad):
        i = int(np.argmax(bad))
        a, m = divmod(i, geometry.mics_per_array)
        raise ValueError(
            f"{what}: microphone {i} (array {a} mic {m}) at {geometry.mic_pos[i].tolist()} m is "
            f"outside the room {lo.tolist()}..{hi.tolist()} m"
        )


def _keys(where: str, d, valid, required) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a mapping, got {type(d).__name__}")
    for k in d:
        if k not in valid:
            raise unknown(f"key in {where}", k, valid)
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"{where} misses required keys {missing}")


def setup_from_dict(d: dict, source: str = "<dict>") -> Setup:
    """A :class:`Setup` from the file format (see the module docstring); ``source`` names it in
    errors."""
    _keys(source, d, _TOP_KEYS, ("format", "version", "name", "fs_hz", "devices", "arrays"))
    if d["format"] != SETUP_FORMAT or d["version"] != SETUP_VERSION:
        raise ValueError(
            f"{source}: format {d['format']!r} version {d['version']!r}; this reader takes "
            f"format {SETUP_FORMAT!r} version {SETUP_VERSION}"
        )
    for key in ("devices", "arrays"):
        if not isinstance(d[key], list):
            raise ValueError(f"{source}: {key} must be a list, got {type(d[key]).__name__}")
    devices = []
    for i, dev in enumerate(d["devices"]):
        _keys(f"{source} devices[{i}]", dev, _DEVICE_KEYS, ("name", "n_channels"))
        devices.append(Device(str(dev["name"]), dev["n_channels"], dev.get("index")))
    specs = []
    for i, arr in enumerate(d["arrays"]):
        _keys(f"{source} arrays[{i}]", arr, _ARRAY_KEYS, ("center_m", "device", "channels"))
        kw = {k: arr[k] for k in ("rotation_rad", "radius_m") if k in arr}
        if "mic_order" in arr:
            kw["mic_order"] = tuple(arr["mic_order"])
        else:
            kw["mic_order"] = tuple(range(len(arr["channels"])))
        specs.append(
            ArraySpec(tuple(arr["center_m"]), str(arr["device"]), tuple(arr["channels"]), **kw)
        )
    room = d.get("room_bounds_m")
    if room is not None and (not isinstance(room, list) or len(room) != 2):
        raise ValueError(f"{source}: room_bounds_m must be [[x0, y0, z0], [x1, y1, z1]]")
    try:
        return Setup(str(d["name"]), d["fs_hz"], tuple(devices), tuple(specs), room)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def _resolve(path) -> Path:
    p = Path(os.fspath(path))
    if p.suffix == "" and p.parent == Path(".") and not p.exists():
        shipped = SETUPS_DIR / f"{p.name}.json"
        if shipped.is_file():
            return shipped
        raise unknown("setup", p.name, shipped_setups())
    return p


def shipped_setups() -> list[str]:
    """Names of the setups shipped with the package (``audio/setups/*.json``)."""
    return sorted(p.stem for p in SETUPS_DIR.glob("*.json"))


def load_setup(
    path,
    *,
    fs_hz: int | None = None,
    n_arrays: int | None = None,
    mics_per_array: int | None = None,
    room_bounds_m=None,
) -> Setup:
    """Reads and validates a setup file (JSON, or YAML when ``.yaml``/``.yml`` and PyYAML).

    Args:
        path: a file, or the name of a shipped setup (``"sim_circle"``, ``"real_rectangle"``).
        fs_hz: if given, the rate the setup must have (e.g. the front-end's ``fs_hz``).
        n_arrays, mics_per_array: if given, the counts the setup must have.
        room_bounds_m: if given, ``((x0, y0, z0), (x1, y1, z1))``: every microphone must be
            inside (in addition to the file's own ``room_bounds_m``).

    Returns:
        The :class:`Setup`.

    Raises:
        FileNotFoundError: no such file. ValueError: unreadable, or invalid (the cause named).
    """
    p = _resolve(path)
    if not p.is_file():
        raise FileNotFoundError(f"setup file not found: {str(p)!r}")
    text = p.read_text()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml  # optional: only for YAML setups

            d = yaml.safe_load(text)
        else:
            d = json.loads(text)
    except ImportError:
        raise ValueError(f"{str(p)!r} is YAML but PyYAML is not installed") from None
    except Exception as e:  # noqa: BLE001 - any parser error becomes a named ValueError
        raise ValueError(f"cannot parse setup file {str(p)!r}: {type(e).__name__}: {e}") from e
    setup = setup_from_dict(d, str(p))
    g = setup.geometry
    for what, want, got in (
        ("fs_hz", fs_hz, setup.fs_hz),
        ("n_arrays", n_arrays, g.n_arrays),
        ("mics_per_array", mics_per_array, g.mics_per_array),
    ):
        if want is not None and want != got:
            raise ValueError(f"{str(p)!r}: {what} is {got}, expected {want}")
    if room_bounds_m is not None:
        check_inside(g, room_bounds_m, str(p))
    return setup


def save_setup(setup: Setup, path) -> Path:
    """Writes ``setup`` atomically (a temporary file in the same directory, then a rename);
    YAML for ``.yaml``/``.yml``, else JSON. Returns the path."""
    if not isinstance(setup, Setup):
        raise ValueError(f"setup must be an audio.calibration.Setup, got {type(setup).__name__}")
    p = Path(os.fspath(path))
    d = setup.to_dict()
    if p.suffix.lower() in (".yaml", ".yml"):
        import yaml

        text = yaml.safe_dump(d, sort_keys=False)
    else:
        # One line per device and array keeps a 4-array file readable; floats are written with
        # repr, so they read back bit-identical.
        parts = []
        for k, v in d.items():
            if isinstance(v, list) and v and isinstance(v[0], dict):
                rows = ",\n".join(f"    {json.dumps(x)}" for x in v)
                parts.append(f'  "{k}": [\n{rows}\n  ]')
            else:
                parts.append(f'  "{k}": {json.dumps(v)}')
        text = "{\n" + ",\n".join(parts) + "\n}\n"
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def _one_device_setup(name, centers, array_radius_m, mics_per_array, device, fs_hz, room):
    k = int(mics_per_array)
    specs = tuple(
        ArraySpec(
            tuple(float(v) for v in c),
            device,
            tuple(range(a * k, (a + 1) * k)),
            radius_m=float(array_radius_m),
            mic_order=tuple(range(k)),
        )
        for a, c in enumerate(np.asarray(centers, np.float64))
    )
    return Setup(name, int(fs_hz), (Device(device, len(specs) * k),), specs, room)


def sim_setup(
    center_xy=(5.0, 5.0),
    z: float = 0.75,
    n_arrays: int = 4,
    placement_radius_m: float = PLACEMENT_RADIUS_M,
    array_radius_m: float = ARRAY_RADIUS_M,
    mics_per_array: int = MICS_PER_ARRAY,
    start_angle_rad: float = np.pi / 4,
    fs_hz: int = 16000,
    room_bounds_m=((0.0, 0.0, 0.0), (10.0, 10.0, 3.0)),
) -> Setup:
    """The simulation layout (``audio.arrays.sim_layout``'s arguments) as a setup: one device
    ``"sim"`` whose channels are the microphones in order, the paper's 10 x 10 x 3 m room.

    ``save_setup(sim_setup(), SETUPS_DIR / "sim_circle.json")`` regenerates the shipped file.
    """
    centers = sim_centers(center_xy, z, n_arrays, placement_radius_m, start_angle_rad)
    return _one_device_setup(
        "sim_circle", centers, array_radius_m, mics_per_array, "sim", fs_hz, room_bounds_m
    )


def real_setup(
    center_xy=(0.0, 0.0),
    z: float = 0.0,
    width_m: float = 1.2,
    depth_m: float = 0.6,
    array_radius_m: float = ARRAY_RADIUS_M,
    mics_per_array: int = MICS_PER_ARRAY,
    fs_hz: int = 16000,
    device: str = "default",
) -> Setup:
    """The robot's layout (``audio.arrays.real_layout``'s arguments) as a setup: one ``device``
    (PortAudio's default input unless renamed) carrying the microphones in order, no room box.

    ``save_setup(real_setup(), SETUPS_DIR / "real_rectangle.json")`` regenerates the shipped
    file; a rig's measured calibration is a copy of it with its own centres, rotations,
    microphone orders and channels.
    """
    centers = real_centers(center_xy, z, width_m, depth_m)
    return _one_device_setup(
        "real_rectangle", centers, array_radius_m, mics_per_array, device, fs_hz, None
    )
