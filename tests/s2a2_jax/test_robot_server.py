"""The policy server on loopback: a bounded request loop (round-trip latency measured), bad
requests answered with errors while the server keeps serving, a client without torch or jax."""

from __future__ import annotations

import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import policies
from policies import base

torch = pytest.importorskip("torch")
pytest.importorskip("websockets")
pytest.importorskip("msgpack")
torch.set_num_threads(1)

from s2a2_jax.export import convert  # noqa: E402
from s2a2_jax.export.client import PolicyClient, ServerError, pack_array, packb  # noqa: E402
from s2a2_jax.export.runner import S2A2Policy  # noqa: E402
from s2a2_jax.export.server import PolicyServer  # noqa: E402

N_REQUESTS = 20


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    cfg = policies.config("act", "ci", "baseline")
    data = {k: np.asarray(v) * 1.5 + 0.2 for k, v in convert.example_inputs(cfg, 8, 7).items()}
    data["actions"] = np.random.default_rng(0).normal(0.3, 2.0, (64, cfg.d_action))
    cfg = cfg.with_norm_stats(base.compute_norm_stats(data))
    dest = tmp_path_factory.mktemp("srv") / "export"
    convert.export_model(cfg, cfg.create(jax.random.key(0)), dest, onnx=False, check=False)
    pol = S2A2Policy.from_exported(dest)
    ref = S2A2Policy.from_exported(dest)
    with PolicyServer(pol, port=0) as server:
        yield cfg, server, ref


def _obs(cfg, rng):
    return {
        "rgb": rng.integers(0, 256, (cfg.n_cams, *cfg.image_hw, 3), dtype=np.uint8),
        "state": rng.normal(size=(cfg.d_state,)).astype(np.float32),
    }


def test_loopback_round_trip(served):
    cfg, server, ref = served
    rng = np.random.default_rng(1)
    with PolicyClient(f"ws://127.0.0.1:{server.port}") as client:
        assert client.metadata["policy"] == "act"
        assert client.metadata["chunk"] == [cfg.horizon - cfg.exec_start, cfg.d_action]
        client.reset()
        ref.reset()
        rtt = []
        for _ in range(N_REQUESTS):
            obs = _obs(cfg, rng)
            t = time.perf_counter()
            chunk = client.infer(obs)
            rtt.append(time.perf_counter() - t)
            want = ref.predict_chunk(ref.observe(obs))[0, cfg.exec_start :].numpy()
            np.testing.assert_allclose(chunk, want, atol=1e-6, rtol=0)
    ms = np.array(rtt[1:]) * 1e3  # the first request includes the connection's warm-up
    print(
        f"loopback: first request {rtt[0] * 1e3:.1f} ms, then {N_REQUESTS - 1} requests: "
        f"median {np.median(ms):.2f} ms, mean {ms.mean():.2f} ms, p99 "
        f"{np.percentile(ms, 99):.2f} ms (server {client.last_server_ms:.2f} ms)"
    )
    assert np.all(np.isfinite(ms))


def test_bad_requests_get_error_replies(served):
    cfg, server, _ = served
    rng = np.random.default_rng(2)
    good = _obs(cfg, rng)
    with PolicyClient(f"ws://127.0.0.1:{server.port}") as client:
        with pytest.raises(ServerError, match="lacks 'state'"):
            client.infer({"rgb": good["rgb"]})
        with pytest.raises(ServerError, match="shape"):
            client.infer({**good, "state": np.zeros(3, np.float32)})
        with pytest.raises(ServerError, match="NaN"):
            client.infer({**good, "state": np.full(cfg.d_state, np.nan, np.float32)})
        for raw in (b"\xc1garbage", packb({"type": "fly"}), packb([1, 2])):
            client._ws.send(raw)
            assert "error" in client._ws.recv().decode("latin1")
        bad_array = pack_array(good["state"])
        bad_array["shape"] = [100]
        client._ws.send(packb({"type": "infer", "obs": {"state": bad_array}}))
        assert b"bad array" in client._ws.recv()
        client.reset()
        assert client.infer(good).shape == (cfg.horizon - cfg.exec_start, cfg.d_action)
    assert server.errors >= 7


def test_client_needs_neither_torch_nor_jax():
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['jax'] = None; "
        "import s2a2_jax.export.client as c; print('ok')"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
