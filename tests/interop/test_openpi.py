"""openpi's protocol with the real ``openpi-client`` package, both directions.

openpi's client drives ``wamcore serve``; ``wamcore eval --policy-url`` drives a server written
as openpi's ``WebsocketPolicyServer`` is (openpi_client ships no server class), using
openpi_client's own msgpack_numpy. Loopback addresses only.
"""

from __future__ import annotations

import asyncio
import json
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

openpi_client = pytest.importorskip("openpi_client", reason="openpi-client is installed by scripts/setup.sh")
from openpi_client import msgpack_numpy  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from wamcore.protocol import ObservationBatch  # noqa: E402
from wamcore.serve import PolicyServer, RemotePolicy  # noqa: E402
from wamcore.serve.client import RemotePolicyError  # noqa: E402
from wamcore.serve.codec import pack, unpack  # noqa: E402
from wamcore.serve.openpi import OpenpiLayout  # noqa: E402
from openpi_helpers import batch_of, libero_obs  # noqa: E402

DTYPES = st.sampled_from(["uint8", "int16", "int32", "int64", "float16", "float32", "float64", "bool"])
ARRAYS = DTYPES.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)))
SCALARS = st.sampled_from([np.float32(1.5), np.int64(-3), np.uint8(7), np.bool_(True), np.float64(2.25)])
VALUES = st.recursive(ARRAYS | SCALARS | st.text(max_size=5) | st.integers(-5, 5),
                      lambda inner: st.dictionaries(st.text(max_size=4), inner, max_size=3) | st.lists(inner, max_size=3),
                      max_leaves=6)


def _same(a, b) -> bool:
    if isinstance(a, np.float64):  # a float subclass: msgpack packs it as a plain float, in openpi too
        return type(b) is float and b == float(a)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, (np.ndarray, np.generic)):
        return type(a) is type(b) and a.dtype == b.dtype and np.shape(a) == np.shape(b) and \
            np.asarray(a).tobytes() == np.asarray(b).tobytes()
    return a == b and type(a) is type(b)


@settings(max_examples=60, deadline=None)
@given(VALUES)
def test_codec_is_openpis_byte_for_byte(value):
    msg = {"v": value}
    assert pack(msg) == msgpack_numpy.packb(msg)
    assert _same(msg, unpack(msgpack_numpy.packb(msg)))
    assert _same(msg, msgpack_numpy.unpackb(pack(msg)))


_obs, _batch = libero_obs, batch_of


@pytest.fixture(scope="module")
def served(learned_policy):
    server = PolicyServer(learned_policy, port=0).start()  # openpi's protocol is the default
    yield learned_policy, server
    server.stop()


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**16), step=st.integers(0, 500), episode=st.text(min_size=1, max_size=12))
def test_openpi_client_gets_the_in_process_actions(served, seed, step, episode):
    policy, server = served
    client = WebsocketClientPolicy(host=server.url)
    try:
        meta = client.get_server_metadata()
        assert {k: v for k, v in meta.items() if k != "wamcore/server"} == policy.metadata()
        assert meta["wamcore/server"]["replan_steps"] is None
        rng = np.random.default_rng(seed)
        plain = _obs(rng)
        # without episode keys: the connection's episode "openpi/0", step = earlier calls on it
        for k in range(2):
            got = client.infer(plain)["actions"]
            want = policy.predict(_batch(plain, "openpi/0", k))[0]
            assert got.shape == (policy.config.action.horizon, 7) and got.dtype == np.float32
            assert np.array_equal(got, want)
        tagged = {**_obs(rng), "wamcore/episode_id": episode, "wamcore/step": step}
        got = client.infer(tagged)
        assert np.array_equal(got["actions"], policy.predict(_batch(tagged, episode, step))[0])
        assert got["server_timing"]["infer_ms"] > 0
    finally:
        client._ws.close()


@pytest.mark.parametrize("bad,message", [
    ({"observation/image": np.zeros((32, 32), np.uint8)}, "'observation/image': expected an image of shape (H, W, 3)"),
    ({"observation/wrist_image": np.zeros((1, 32, 32, 3), np.uint8)}, "'observation/wrist_image': expected an image"),
    ({"observation/image": np.zeros((32, 32, 4), np.uint8)}, "got shape (32, 32, 4)"),
    ({"observation/state": np.zeros((2, 4), np.float32)}, "'observation/state': expected a state vector (N,)"),
    ({"observation/state": np.zeros(5, np.float32)}, "observation state has shape (1, 5), the policy reads (1, 8)"),
    ({"prompt": 3}, "'prompt': expected a string"),
])
def test_bad_observation_is_a_clear_error_and_serving_goes_on(served, bad, message):
    policy, server = served
    client = WebsocketClientPolicy(host=server.url)
    try:
        good = _obs(np.random.default_rng(1))
        with pytest.raises(RuntimeError, match="Error in inference server") as err:
            client.infer({**good, **bad})
        assert message in str(err.value)
        # the failed request executed nothing: the good one is the connection's first step
        assert np.array_equal(client.infer(good)["actions"], policy.predict(_batch(good, "openpi/0", 0))[0])
    finally:
        client._ws.close()


@pytest.mark.parametrize("frame,message", [
    (b"\xc1\xc1\xc1", "frame is not valid msgpack"),
    ("not binary", "expected a binary msgpack frame, got a str frame"),
    (msgpack_numpy.packb([1, 2]), "expected an observation dict, got list"),
    (msgpack_numpy.packb({"prompt": "x"}), "lacks key(s) ['observation/image', 'observation/wrist_image'"),
    (msgpack_numpy.packb({b"__ndarray__": True, b"data": b"\0" * 5, b"dtype": "<f4", b"shape": [2]}),
     "needs 8 bytes, got 5"),
    (msgpack_numpy.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}), "dtype object is not allowed"),
])
def test_malformed_frame_is_a_clear_error_and_serving_goes_on(served, frame, message):
    policy, server = served
    client = WebsocketClientPolicy(host=server.url)
    try:
        client._ws.send(frame)
        reply = client._ws.recv()
        assert isinstance(reply, str) and message in reply  # openpi's client raises text frames as errors
        good = _obs(np.random.default_rng(2))
        assert client.infer(good)["actions"].shape == (policy.config.action.horizon, 7)
    finally:
        client._ws.close()
    other = WebsocketClientPolicy(host=server.url)  # and new clients are served
    assert other.get_server_metadata()["name"] == policy.metadata()["name"]
    other._ws.close()


def test_remote_policy_replays_in_process_batches_over_both_protocols(learned_policy):
    rng = np.random.default_rng(3)
    obs = ObservationBatch(instructions=["a", "open the drawer", "c"],
                           images={v: rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8) for v in ("main", "wrist")},
                           state=rng.standard_normal((3, 8)).astype(np.float32), episode_ids=["e0", "e1", "e2"],
                           steps=np.array([0, 8, 16]))
    batched = learned_policy.predict(obs)
    # openpi's protocol is one call per episode: it replays the unbatched predict bitwise (a batch
    # of 3 pads the instructions to one length, which changes the rounding, not the result)
    one_by_one = np.concatenate([learned_policy.predict(ObservationBatch(
        instructions=[obs.instructions[i]], images={v: x[i:i + 1] for v, x in obs.images.items()},
        state=obs.state[i:i + 1], episode_ids=[obs.episode_ids[i]], steps=obs.steps[i:i + 1])) for i in range(3)])
    np.testing.assert_allclose(one_by_one, batched, rtol=1e-5, atol=1e-5)
    for protocol, want in (("openpi", one_by_one), ("wamcore", batched)):
        server = PolicyServer(learned_policy, port=0, protocol=protocol).start()
        try:
            client = RemotePolicy(server.url, layout=OpenpiLayout(send_episode_keys=True))
            assert client.protocol == protocol
            assert np.array_equal(client.predict(obs), want), protocol
            client.close()
        finally:
            server.stop()


class OpenpiStyleServer:
    """openpi's WebsocketPolicyServer, as openpi writes it, around a policy with ``infer(obs) -> dict``."""

    def __init__(self, policy, metadata):
        self.policy, self.metadata, self.port = policy, metadata, None
        self._ready, self._stop = threading.Event(), None

    async def _handler(self, websocket):
        import websockets

        packer = msgpack_numpy.Packer()
        await websocket.send(packer.pack(self.metadata))
        while True:
            try:
                obs = msgpack_numpy.unpackb(await websocket.recv())
                action = self.policy.infer(obs)
                action["server_timing"] = {"infer_ms": 0.1}
                await websocket.send(packer.pack(action))
            except websockets.ConnectionClosed:
                break

    async def _run(self):
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        async with serve(self._handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def start(self):
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()
        assert self._ready.wait(30)
        return self

    def stop(self):
        self._stop._loop.call_soon_threadsafe(self._stop.set)  # noqa: SLF001 (the loop the event belongs to)
        self._thread.join(10)


class TinyOpenpiPolicy:
    """An openpi-side policy: unbatched obs, (H, 7) actions; closes the gripper once it has seen 2 calls."""

    def __init__(self):
        self.seen = []

    def infer(self, obs):
        self.seen.append({k: (v.shape, v.dtype.str) if isinstance(v, np.ndarray) else v for k, v in obs.items()})
        actions = np.zeros((10, 7), np.float32)
        actions[:, 6] = 1.0 if len(self.seen) > 2 else -1.0
        actions[:, 2] = 0.1 * float(np.mean(obs["observation/image"]) > 0)  # depends on the image: it arrived
        return {"actions": actions}


def test_wamcore_eval_completes_against_an_openpi_server(tmp_path):
    from wamcore.cli.main import main
    from wamcore.eval.results import read_records
    from wamcore.eval.spec import EvalSpec, SuiteSpec

    policy = TinyOpenpiPolicy()
    server = OpenpiStyleServer(policy, metadata={"reset_pose": [0.0] * 7}).start()
    try:
        spec = EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=12),), trials_per_task=1,
                        render_cameras=True, render_size=64, policy_image_size=48, actions_per_chunk=5,
                        hard_reset=False)
        (tmp_path / "spec.json").write_text(spec.to_json())
        out = tmp_path / "out"
        assert main(["eval", "--policy-url", f"ws://127.0.0.1:{server.port}", "--spec", str(tmp_path / "spec.json"),
                     "--out", str(out), "--no-progress"]) == 0
    finally:
        server.stop()
    (rec,) = read_records(out)
    assert rec["error"] is None and rec["steps"] == 12 and rec["success"] is False
    assert len(policy.seen) == 3  # 12 steps in chunks of 5
    first = policy.seen[0]
    assert first["observation/image"] == ((48, 48, 3), "|u1") and first["observation/wrist_image"] == ((48, 48, 3), "|u1")
    assert first["observation/state"] == ((8,), "<f4")
    assert first["prompt"] == "pick up the alphabet soup and place it in the basket"
    assert set(first) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
    assert json.loads((out / "policy.json").read_text())["url"] == f"ws://127.0.0.1:{server.port}"


def test_remote_policy_checks_openpi_replies():
    class Wrong(TinyOpenpiPolicy):
        def infer(self, obs):
            return {"actions": np.zeros((10, 6), np.float32)}

    server = OpenpiStyleServer(Wrong(), metadata={}).start()
    try:
        client = RemotePolicy(f"ws://127.0.0.1:{server.port}")
        assert client.protocol == "openpi" and client.metadata() == {"action_dim": 7, "protocol": "openpi"}
        rng = np.random.default_rng(0)
        obs = ObservationBatch(instructions=["a"], images={v: rng.integers(0, 256, (1, 8, 8, 3), dtype=np.uint8)
                                                          for v in ("main", "wrist")},
                               state=np.zeros((1, 8), np.float32), episode_ids=["e"], steps=np.array([0]))
        with pytest.raises(RemotePolicyError, match=r"expected 'actions' of shape \(H, 7\) floats, got shape \(10, 6\)"):
            client.predict(obs)
        with pytest.raises(ValueError, match=r"openpi layout maps view\(s\) \['main', 'wrist'\]"):
            client.predict(ObservationBatch(instructions=["a"], images={}, state=np.zeros((1, 8), np.float32),
                                            episode_ids=["e"], steps=np.array([0])))
        client.close()
    finally:
        server.stop()
