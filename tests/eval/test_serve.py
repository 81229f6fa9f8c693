"""Serving round trip: metadata on connect, health, reset, predict with the server's inference time."""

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
    server = PolicyServer(policy, port=0).start()
    client = RemotePolicy(server.url)
    yield policy, server, client
    client.close()
    server.stop()


def test_codec_roundtrip_keeps_dtype_and_shape():
    msg = {"a": np.arange(6, dtype=np.int16).reshape(2, 3), "b": [np.float32(1.5), "x"], "c": np.zeros((0, 2), np.float64)}
    back = unpack(pack(msg))
    assert back["a"].dtype == np.int16 and back["a"].shape == (2, 3) and back["a"].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert back["b"] == [1.5, "x"] and back["c"].shape == (0, 2)


def test_round_trip(served):
    policy, server, client = served
    assert server.host == "127.0.0.1" and server.url.startswith("ws://127.0.0.1:")
    assert client.metadata() == {"action_dim": 7, "horizon": 4, "name": "echo"}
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
