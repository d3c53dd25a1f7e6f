"""The robot side of the policy server: observations out, action chunks back, over a websocket.

Needs numpy, ``websockets`` and ``msgpack`` only (``pip install -e ".[server]"``; no torch, no
jax), so it runs on a robot computer without a GPU::

    with PolicyClient("ws://gpu-host:8765") as client:
        print(client.metadata)                  # the policy, its inputs, its front-end
        client.reset()
        chunk = client.infer({"rgb": frames, "audio": window, "state": state})
        # chunk: (horizon - exec_start, d_action) float32, robot units

Protocol (every message one msgpack map; numpy arrays as :func:`pack_array` maps): the server
greets with ``{"type": "metadata", ...}``; a request is ``{"type": "infer", "obs": {key:
array}}`` or ``{"type": "reset"}``; a reply is ``{"type": "actions", "actions": array,
"server_ms": float}``, ``{"type": "ok"}`` or ``{"type": "error", "error": message}`` (a bad
request never closes the connection). :class:`ServerError` carries an error reply.
"""

from __future__ import annotations

import time
from typing import Any

import msgpack
import numpy as np

#: Marker key of an encoded numpy array.
ARRAY_KEY = "__ndarray__"
#: dtypes an array may have on the wire.
WIRE_DTYPES = ("uint8", "int16", "int32", "int64", "float16", "float32", "float64", "bool")


def pack_array(x: np.ndarray) -> dict[str, Any]:
    """A numpy array as a msgpack-ready map (dtype, shape, C-order bytes)."""
    x = np.ascontiguousarray(x)
    if x.dtype.name not in WIRE_DTYPES:
        raise ValueError(f"array dtype {x.dtype} cannot be sent; allowed {list(WIRE_DTYPES)}")
    return {ARRAY_KEY: True, "dtype": x.dtype.name, "shape": list(x.shape), "data": x.tobytes()}


def unpack_array(d: dict[str, Any]) -> np.ndarray:
    """The array of a :func:`pack_array` map.

    Raises:
        ValueError: a dtype not allowed or bytes that do not fill the shape.
    """
    dtype, shape = d.get("dtype"), d.get("shape")
    if dtype not in WIRE_DTYPES or not isinstance(shape, list):
        raise ValueError(
            f"bad array: dtype {dtype!r} (allowed {list(WIRE_DTYPES)}), shape {shape!r}"
        )
    buf = d.get("data")
    n = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if not isinstance(buf, bytes) or len(buf) != n or any(int(s) < 0 for s in shape):
        raise ValueError(
            f"bad array: {len(buf) if isinstance(buf, bytes) else buf!r} bytes for "
            f"shape {shape} of {dtype}"
        )
    return np.frombuffer(buf, dtype=dtype).reshape(shape).copy()


def _default(o):
    if isinstance(o, np.ndarray):
        return pack_array(o)
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot send {type(o).__name__}")


def _hook(d):
    return unpack_array(d) if d.get(ARRAY_KEY) is True else d


def packb(obj: Any) -> bytes:
    """``obj`` (maps, lists, numbers, strings, numpy arrays) as msgpack bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """The object of :func:`packb` bytes (arrays decoded).

    Raises:
        ValueError: not msgpack, or a malformed array.
    """
    try:
        return msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=False)
    except (msgpack.UnpackException, ValueError, TypeError) as e:
        raise ValueError(f"undecodable message: {type(e).__name__}: {e}") from None


def no_delay(ws) -> None:
    """Sends small messages at once (TCP_NODELAY): Nagle's algorithm against delayed ACKs
    otherwise adds tens of milliseconds to a request/reply round trip."""
    import socket

    try:
        ws.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except (AttributeError, OSError):
        pass


class ServerError(RuntimeError):
    """The server answered a request with an error (the message is the server's)."""


class PolicyClient:
    """A connection to a policy server (see the module docstring).

    Args:
        uri: ``ws://host:port``.
        open_timeout_s: connection timeout.
        retries: connection attempts (one second apart) before giving up.
    """

    def __init__(self, uri: str, open_timeout_s: float = 10.0, retries: int = 1):
        from websockets.sync.client import connect

        last = None
        for i in range(max(1, int(retries))):
            try:
                self._conn = connect(uri, open_timeout=open_timeout_s, max_size=None)
                self._ws = self._conn.__enter__()
                no_delay(self._ws)
                break
            except OSError as e:
                last = e
                if i + 1 < retries:
                    time.sleep(1.0)
        else:
            raise ConnectionError(f"cannot connect to policy server {uri}: {last}") from last
        self.metadata = unpackb(self._ws.recv())
        self.uri = uri

    def _call(self, msg: dict) -> dict:
        self._ws.send(packb(msg))
        reply = unpackb(self._ws.recv())
        if reply.get("type") == "error":
            raise ServerError(reply.get("error", "unknown server error"))
        return reply

    def infer(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The action chunk (horizon - exec_start, d_action) float32 for one time step's raw
        observations (as ``S2A2Policy.select_action`` takes them).

        Raises:
            ServerError: the server refused the request (its message).
        """
        reply = self._call({"type": "infer", "obs": dict(obs)})
        self.last_server_ms = float(reply.get("server_ms", float("nan")))
        return reply["actions"]

    def reset(self) -> None:
        """Starts a new episode on the server (history, queue, NMF warm start)."""
        self._call({"type": "reset"})

    def close(self) -> None:
        """Closes the connection."""
        self._conn.__exit__(None, None, None)

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
