"""Serving: wamcore's batched protocol round trip (metadata on connect, health, reset, predict with the
server's inference time), the frame-size limit, and one log line for a client that drops."""

import logging
import socket
import time

import numpy as np
import pytest

from wamcore.eval.policies import ZeroPolicy
from wamcore.protocol import ObservationBatch
from wamcore.serve import PolicyServer, RemotePolicy
from wamcore.serve.client import RemotePolicyError
from wamcore.serve.codec import pack, unpack


class EchoStatePolicy(ZeroPolicy):
    """Action = first 7 state values repeated over the horizon, so a wrong decode shows."""

    def __init__(self):
        super().__init__(horizon=4)
        self.reset_ids = []

    def metadata(self):
        return {**super().metadata(), "name": "echo"}

    def reset(self, ids):
        self.reset_ids += ids

    def predict(self, obs):
        assert obs.images["main"].dtype == np.uint8
        return np.repeat(obs.state[:, None, :7], self.horizon, axis=1) + obs.images["main"].mean(axis=(1, 2, 3))[:, None, None]


@pytest.fixture
def served():
    policy = EchoStatePolicy()
    server = PolicyServer(policy, port=0, protocol="wamcore").start()
    client = RemotePolicy(server.url)
    yield policy, server, client
    client.close()
    server.stop()


def test_codec_roundtrip_keeps_dtype_and_shape():
    msg = {"a": np.arange(6, dtype=np.int16).reshape(2, 3), "b": [np.float32(1.5), "x"], "c": np.zeros((0, 2), np.float64)}
    back = unpack(pack(msg))
    assert back["a"].dtype == np.int16 and back["a"].shape == (2, 3) and back["a"].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert back["b"] == [1.5, "x"] and back["c"].shape == (0, 2) and back["b"][0].dtype == np.float32


def test_round_trip(served):
    policy, server, client = served
    assert server.host == "127.0.0.1" and server.url.startswith("ws://127.0.0.1:")
    assert client.metadata() == {"action_dim": 7, "horizon": 4, "name": "echo",
                                 "wamcore/server": {"protocol": "wamcore", "replan_steps": None,
                                                    "image_resize": "resize_with_pad_bilinear",
                                                    "reset_message": {"wamcore/reset": True}}}
    health = client.health()
    assert health["ok"] is True and "inference_time_s" in health
    client.reset(["libero_goal/0/0", "libero_goal/0/1"])
    assert policy.reset_ids == ["libero_goal/0/0", "libero_goal/0/1"]
    rng = np.random.default_rng(0)
    obs = ObservationBatch(
        instructions=["a", "b"], images={"main": rng.integers(0, 255, (2, 8, 8, 3), dtype=np.uint8)},
        state=rng.standard_normal((2, 8)).astype(np.float32), episode_ids=["x", "y"], steps=np.array([0, 8]),
        privileged=[{"pos": np.ones(3)}, {"pos": np.zeros(3)}], extra={"episode": [0, 1]},
    )
    actions = client.predict(obs)
    np.testing.assert_allclose(actions, policy.predict(obs), rtol=1e-6)
    assert actions.shape == (2, 4, 7)
    assert client.last_inference_time_s > 0


def test_server_error_reply(served):
    _, _, client = served
    with pytest.raises(RemotePolicyError, match="unknown request type 'bogus'"):
        client._request({"type": "bogus"})
    with pytest.raises(RemotePolicyError, match=r"obs lacks field\(s\) \['images', 'state'"):
        client._request({"type": "predict", "obs": {"instructions": ["a"]}})
    assert client.health()["ok"] is True  # the connection survives errors


def test_client_connect_error():
    with pytest.raises(RemotePolicyError, match="cannot connect"):
        RemotePolicy("ws://127.0.0.1:9", open_timeout=2)


def _obs(n_bytes_per_image: int) -> ObservationBatch:
    side = int(np.sqrt(n_bytes_per_image / 3)) + 1
    return ObservationBatch(instructions=["a"], images={v: np.zeros((1, side, side, 3), np.uint8) for v in ("main", "wrist")},
                            state=np.zeros((1, 8), np.float32), episode_ids=["x"], steps=np.array([0]))


def _wait_for(caplog, pred, what):
    for _ in range(200):  # the server logs from its own thread: poll, bounded
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"no {what} in {[r.getMessage() for r in caplog.records]}")


@pytest.mark.parametrize("protocol", ["wamcore", "openpi"])
def test_frame_over_the_limit_closes_that_connection_only(caplog, protocol):
    caplog.set_level(logging.DEBUG)
    server = PolicyServer(EchoStatePolicy(), port=0, protocol=protocol, max_frame_bytes=2**20).start()
    try:
        client = RemotePolicy(server.url)
        assert client.predict(_obs(2**18)).shape == (1, 4, 7)  # under the limit: answered
        with pytest.raises(RemotePolicyError, match="closed the connection.*1009"):
            client.predict(_obs(2**20))
        _wait_for(caplog, lambda: any("over the 1048576-byte limit" in r.getMessage() for r in caplog.records),
                  "frame-limit log line")
        # the server's records only: the test's own client thread may log its EOF at debug level
        server_side = [r for r in caplog.records if r.name.startswith(("wamcore", "websockets.server"))]
        assert not [r for r in server_side if r.exc_info], "a traceback was logged"
        again = RemotePolicy(server.url)  # the server keeps serving
        assert again.predict(_obs(100)).shape == (1, 4, 7)
        again.close()
    finally:
        server.stop()


def test_default_frame_limit_is_finite_and_on_the_cli():
    import argparse

    from wamcore.cli import cmd_serve
    from wamcore.serve.server import DEFAULT_MAX_FRAME_BYTES

    assert PolicyServer(EchoStatePolicy()).max_frame_bytes == DEFAULT_MAX_FRAME_BYTES < 256 * 2**20
    parser = argparse.ArgumentParser()
    cmd_serve.register(parser.add_subparsers())
    args = parser.parse_args(["serve", "--policy", "zero"])
    assert args.max_frame_mb * 2**20 == DEFAULT_MAX_FRAME_BYTES and args.protocol == "openpi"
    assert parser.parse_args(["serve", "--policy", "zero", "--max-frame-mb", "2"]).max_frame_mb == 2.0
    with pytest.raises(ValueError, match="max_frame_bytes must be a positive integer"):
        PolicyServer(EchoStatePolicy(), max_frame_bytes=0)
    with pytest.raises(ValueError, match="protocol 'grpc'"):
        PolicyServer(EchoStatePolicy(), protocol="grpc")


@pytest.mark.parametrize("argv,message", [
    (["--max-frame-mb", "0"], "--max-frame-mb 0.0: expected a positive size"),
    (["--image-key", "main"], "--image-key 'main': expected VIEW=KEY"),
    (["--image-key", "wrist=observation/wrist_image"], "image_keys must map the 'main' view"),
    (["--state-indices", "0,x"], "--state-indices '0,x': expected comma-separated integers"),
])
def test_serve_flag_errors(capsys, argv, message):
    from wamcore.cli.main import main

    assert main(["serve", "--policy", "zero", "--port", "0", *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("protocol", ["wamcore", "openpi"])
@pytest.mark.parametrize("when", ["idle", "mid_frame"])
def test_abrupt_disconnect_is_one_log_line(caplog, protocol, when):
    from websockets.sync.client import connect

    caplog.set_level(logging.DEBUG)
    server = PolicyServer(EchoStatePolicy(), port=0, protocol=protocol).start()
    try:
        ws = connect(server.url)
        ws.recv()  # the metadata
        sock = ws.socket
        if when == "mid_frame":  # a frame header announcing 1000 bytes, then 3 of them
            sock.sendall(bytes([0x82, 0xFE, 0x03, 0xE8, 0, 0, 0, 0]) + b"abc")
        sock.shutdown(socket.SHUT_RDWR)  # no close handshake
        sock.close()
        lines = lambda: [r for r in caplog.records if "disconnected without a close handshake" in r.getMessage()]
        _wait_for(caplog, lambda: lines(), "disconnect log line")
        assert len(lines()) == 1 and lines()[0].name == "wamcore.serve"
        # the server's records only: the test's own client thread may log its EOF at debug level
        server_side = [r for r in caplog.records if r.name.startswith(("wamcore", "websockets.server"))]
        assert not [r for r in server_side if r.exc_info], "a traceback was logged"
        again = RemotePolicy(server.url)
        assert again.predict(_obs(100)).shape == (1, 4, 7)
        again.close()
    finally:
        server.stop()


def test_port_in_use_is_raised_at_once():
    from wamcore.serve.server import ServeError

    first = PolicyServer(EchoStatePolicy(), port=0).start()
    try:
        with pytest.raises(ServeError, match="address already in use"):
            PolicyServer(EchoStatePolicy(), port=first.port).start()
    finally:
        first.stop()
