"""The policy server: a loaded policy and its front-end on a GPU machine, answering a robot's
observations with action chunks over a websocket (msgpack messages; protocol in
:mod:`s2a2_jax.export.client`)::

    policy = S2A2Policy.from_exported("export/", device="auto", chunk_steps=30)
    PolicyServer(policy, host="0.0.0.0", port=8765).serve_forever()

Requests are served one at a time (the policy carries one episode's history); a request that
lacks a key, has a wrong shape or dtype, or holds NaN gets an error reply naming the problem,
and the server goes on.

From the command line (:func:`main`; the policy arguments are the runner's,
``s2a2_jax.export.runner.add_policy_arguments``)::

    python -m s2a2_jax.export.server runs/R/export --host 0.0.0.0 --port 8765 \
        --device auto --chunk-steps 30 --setup my_rig.json \
        [--frontend real --allow-frontend-mismatch]
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

import numpy as np

from s2a2_jax.export.client import no_delay, packb, unpackb


class PolicyServer:
    """Serves an ``S2A2Policy`` (see the module docstring).

    Args:
        policy: the loaded policy.
        host, port: where to listen (port 0: any free port, see :attr:`port` once started).
    """

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8765):
        self.policy = policy
        self.host = host
        self._port = int(port)
        self._lock = threading.Lock()
        self._server = None
        self._thread: threading.Thread | None = None
        self.requests = 0
        self.errors = 0

    def metadata(self) -> dict[str, Any]:
        """What the server tells a client on connection."""
        pol = self.policy
        fe = pol.frontend_config
        return {
            "type": "metadata",
            "policy": pol.cfg["policy"],
            "condition": pol.cfg["condition"],
            "inputs": {k: pol.meta["inputs"][k][2:] for k in pol.keys},
            "audio": None
            if fe is None
            else {
                "n_mics": int(pol.geometry["n_arrays"]) * int(pol.geometry["mics_per_array"]),
                "n_samples": fe.n_samples,
                "fs_hz": fe.fs_hz,
            },
            "chunk": [
                int(pol.cfg["horizon"]) - int(pol.cfg["exec_start"]),
                int(pol.cfg["d_action"]),
            ],
            "chunk_steps": pol.chunk_steps,
            "device": str(pol.device),
        }

    def handle(self, message: bytes) -> dict[str, Any]:
        """The reply to one request (never raises)."""
        t0 = time.perf_counter()
        self.requests += 1
        try:
            msg = unpackb(message) if isinstance(message, bytes) else None
            if not isinstance(msg, dict) or msg.get("type") not in ("infer", "reset"):
                raise ValueError(
                    "a request must be a msgpack map with type 'infer' or 'reset', got "
                    f"{msg if not isinstance(msg, dict) else msg.get('type')!r:.100}"
                )
            with self._lock:
                if msg["type"] == "reset":
                    self.policy.reset()
                    return {"type": "ok"}
                obs = msg.get("obs")
                if not isinstance(obs, dict):
                    raise ValueError("an 'infer' request needs 'obs': a map of key -> array")
                bad = [k for k, v in obs.items() if not isinstance(v, np.ndarray)]
                if bad:
                    raise ValueError(f"obs entries {bad} are not arrays")
                hist = self.policy.observe(obs)
                start = int(self.policy.cfg["exec_start"])
                chunk = self.policy.predict_chunk(hist)[0, start:].numpy()
            if not np.all(np.isfinite(chunk)):
                raise ValueError("the policy produced non-finite actions")
            ms = (time.perf_counter() - t0) * 1e3
            return {"type": "actions", "actions": chunk.astype(np.float32), "server_ms": ms}
        except Exception as e:  # noqa: BLE001 - a bad request gets a reply, not a dead server
            self.errors += 1
            return {"type": "error", "error": f"{type(e).__name__}: {e}"}

    def _connection(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        no_delay(ws)
        try:
            ws.send(packb(self.metadata()))
            for message in ws:
                ws.send(packb(self.handle(message)))
        except ConnectionClosed:
            pass

    def start(self) -> PolicyServer:
        """Starts serving on a background thread; returns self."""
        from websockets.sync.server import serve

        self._server = serve(self._connection, self.host, self._port, max_size=None)
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    @property
    def port(self) -> int:
        """The port listened on."""
        if self._server is None:
            return self._port
        return int(self._server.socket.getsockname()[1])

    def serve_forever(self) -> None:
        """Serves in this thread until interrupted."""
        self.start()
        try:
            self._thread.join()
        except KeyboardInterrupt:
            self.stop()

    def stop(self) -> None:
        """Stops serving."""
        if self._server is not None:
            self._server.shutdown()
            self._thread.join(timeout=10.0)
            self._server = None

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """``python -m s2a2_jax.export.server EXPORT_DIR [--host H] [--port P] [...]``: loads the
    export folder as the runner's command line does (``--frontend``, ``--setup``,
    ``--allow-frontend-mismatch``, ``--device``, ``--chunk-steps``...) and serves it until
    interrupted. Bad input exits with 2 and a message naming it, before anything is served.
    """
    from s2a2_jax.export import runner  # torch: only the serving side needs it

    p = argparse.ArgumentParser(
        prog="python -m s2a2_jax.export.server",
        description="Serve an exported policy to a robot over a websocket.",
    )
    runner.add_policy_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: all)")
    p.add_argument("--port", type=int, default=8765, help="port (0: any free port)")
    args = p.parse_args(argv)
    try:
        policy = runner.policy_from_args(args)
    except (OSError, ValueError) as e:
        p.error(str(e))
    server = PolicyServer(policy, host=args.host, port=args.port).start()
    info = runner.describe(policy)
    print(
        f"serving {info['policy']} ({info['condition']}) from {args.export_dir} on "
        f"ws://{args.host}:{server.port}; front-end {info['frontend']}, geometry "
        f"{info['geometry']}",
        flush=True,
    )
    try:
        server._thread.join()
    except KeyboardInterrupt:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
