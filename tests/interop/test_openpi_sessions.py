"""A served policy is the in-process policy, for openpi's real client as robots use it.

openpi's LIBERO client replans every N control steps, sends no episode id or step, never
resets, and runs many episodes on one connection; a fleet has many connections at once.
Chunk ensembling (the recipe's default) blends each chunk with the previous one of the same
episode shifted by the steps between them, so the server must keep episodes per connection,
see episode boundaries and count steps in control steps, or refuse.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

openpi_client = pytest.importorskip("openpi_client", reason="openpi-client is installed by scripts/setup.sh")
from openpi_client import image_tools  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from wamcore.eval.libero_env import resize_with_pad  # noqa: E402
from wamcore.export.loader import load_policy  # noqa: E402
from wamcore.protocol import ObservationBatch  # noqa: E402
from wamcore.serve import PolicyServer, RemotePolicy  # noqa: E402
from wamcore.serve.client import RemotePolicyError  # noqa: E402
from wamcore.serve.openpi import OpenpiLayout  # noqa: E402
from openpi_helpers import batch_of, libero_obs  # noqa: E402

N = 3  # actions the client executes per chunk (openpi's LIBERO example: 5)
ENSEMBLING = {"chunk_ensemble": 0.5, "sample_temperature": 1.0}  # noise on: the episode ids matter too


_obs, _batch = libero_obs, batch_of


@pytest.fixture(scope="module")
def ensembling(tiny_checkpoint):
    return load_policy(tiny_checkpoint, inference=ENSEMBLING)


def _script(seed: int, episodes: int = 2, calls: int = 4) -> list[list[dict]]:
    rng = np.random.default_rng(seed)
    return [[_obs(rng) for _ in range(calls)] for _ in range(episodes)]


def _in_process(policy, script) -> list[list[np.ndarray]]:
    """What the in-process policy answers: one session (a connection), episode k's calls at steps
    0, N, 2N, ... under the id openpi/k, the episode reset before the next begins."""
    own = policy.session()
    out = []
    for k, calls in enumerate(script):
        own.reset([f"openpi/{k}"])
        out.append([own.predict(_batch(o, f"openpi/{k}", j * N))[0] for j, o in enumerate(calls)])
    return out


def test_plain_openpi_clients_get_the_in_process_actions_across_episodes_and_connections(ensembling):
    scripts = {"a": _script(1), "b": _script(2)}
    want = {c: _in_process(ensembling, s) for c, s in scripts.items()}
    # the blend is real: a replan's chunk is not what the policy answers without its episode's past
    alone = ensembling.session().predict(_batch(scripts["a"][0][1], "openpi/0", N))[0]
    assert not np.allclose(alone, want["a"][0][1], atol=1e-4)
    server = PolicyServer(ensembling, port=0, replan_steps=N).start()
    try:
        clients = {c: WebsocketClientPolicy(host=server.url) for c in scripts}
        assert clients["a"].get_server_metadata()["wamcore/server"]["replan_steps"] == N
        # two connections talking in turns, each running two episodes with a reset between
        for k in range(2):
            for j in range(4):
                for c, client in clients.items():
                    got = client.infer(scripts[c][k][j])["actions"]
                    np.testing.assert_array_equal(got, want[c][k][j], err_msg=f"client {c} episode {k} call {j}")
            for client in clients.values():
                assert client.infer({"wamcore/reset": True})["episode"] == f"openpi/{k + 1}"
        # and a reconnect starts over: its first episode is a fresh openpi/0
        again = WebsocketClientPolicy(host=server.url)
        np.testing.assert_array_equal(again.infer(scripts["a"][0][0])["actions"], want["a"][0][0])
        for client in [*clients.values(), again]:
            client._ws.close()
    finally:
        server.stop()


def test_concurrent_connections_in_threads_keep_their_own_episodes(ensembling):
    scripts = {c: _script(10 + c, episodes=2, calls=3) for c in range(4)}
    want = {c: _in_process(ensembling, s) for c, s in scripts.items()}
    server = PolicyServer(ensembling, port=0, replan_steps=N).start()
    failures: list[str] = []
    barrier = threading.Barrier(len(scripts))

    def run(c: int) -> None:
        client = WebsocketClientPolicy(host=server.url)
        barrier.wait()
        for k, calls in enumerate(scripts[c]):
            for j, o in enumerate(calls):
                if not np.array_equal(client.infer(o)["actions"], want[c][k][j]):
                    failures.append(f"client {c} episode {k} call {j}")
            client.infer({"wamcore/reset": True})
        client._ws.close()

    try:
        threads = [threading.Thread(target=run, args=(c,)) for c in scripts]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not failures and not any(t.is_alive() for t in threads)
    finally:
        server.stop()


def test_an_ensembling_policy_refuses_steps_it_cannot_know(ensembling):
    server = PolicyServer(ensembling, port=0).start()  # no --replan-steps
    try:
        client = WebsocketClientPolicy(host=server.url)
        o = _obs(np.random.default_rng(3))
        with pytest.raises(RuntimeError, match=r"chunk_ensemble=0.5.*'wamcore/step'.*--replan-steps"):
            client.infer(o)
        # a client that sends the keys is aligned exactly
        keyed = {**o, "wamcore/episode_id": "ep", "wamcore/step": 8}
        want = ensembling.session().predict(_batch(o, "ep", 8))[0]
        np.testing.assert_array_equal(client.infer(keyed)["actions"], want)
        client._ws.close()
    finally:
        server.stop()


def test_openpi_clients_224_px_frames_give_the_evaluations_actions(learned_policy):
    """openpi's LIBERO client sends 224 px frames (resize_with_pad of 256 px renders); the policy
    read 32 px ones in training, which the evaluation makes with resize_with_pad_bilinear."""
    hw = learned_policy.observation.image_hw["main"]
    assert tuple(hw) != (224, 224)
    rng = np.random.default_rng(4)
    renders = {v: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for v in ("main", "wrist")}
    sent = {v: image_tools.resize_with_pad(im, 224, 224) for v, im in renders.items()}  # the client's own step
    obs = {"observation/image": sent["main"], "observation/wrist_image": sent["wrist"],
           "observation/state": rng.standard_normal(8).astype(np.float32), "prompt": "open the drawer"}
    evaluation = {**obs, "observation/image": resize_with_pad(sent["main"], hw[0]),
                  "observation/wrist_image": resize_with_pad(sent["wrist"], hw[0])}
    want = learned_policy.session().predict(_batch(evaluation, "openpi/0", 0))[0]
    server = PolicyServer(learned_policy, port=0).start()
    strict = PolicyServer(learned_policy, port=0, image_resize="none").start()
    try:
        client = WebsocketClientPolicy(host=server.url)
        np.testing.assert_array_equal(client.infer(obs)["actions"], want)
        client._ws.close()
        refusing = WebsocketClientPolicy(host=strict.url)
        with pytest.raises(RuntimeError, match=r"trained on \(B, 32, 32, 3\) images"):
            refusing.infer(obs)
        refusing._ws.close()
    finally:
        server.stop()
        strict.stop()


def test_episode_memory_is_bounded_for_clients_that_never_reset(tiny_checkpoint):
    policy = load_policy(tiny_checkpoint, inference=ENSEMBLING)
    policy.max_episodes = 4
    rng = np.random.default_rng(5)
    o = _obs(rng)
    policy.predict(_batch(o, "e0", 0))
    for e in range(1, 10):
        policy.predict(_batch(_obs(rng), f"e{e}", 0))
        assert len(policy._last) == min(e + 1, 4)
    assert list(policy._last) == ["e6", "e7", "e8", "e9"]  # the least recently used went first
    # a running episode is touched every replan: it keeps its memory while others come and go
    live = policy.session()
    live.max_episodes = 2
    live.predict(_batch(o, "live", 0))
    for e in range(6):
        live.predict(_batch(_obs(rng), f"other{e}", 0))
        live.predict(_batch(o, "live", N * (e + 1)))
        assert "live" in live._last and len(live._last) == 2


def test_remote_policy_without_episode_keys_replays_the_in_process_harness(ensembling):
    """``wamcore eval --policy-url`` as any openpi client: one connection per running episode (a new
    connection is the episode boundary), steps counted by the server's --replan-steps."""
    at_zero = load_policy(ensembling.source, inference={**ENSEMBLING, "sample_temperature": 0.0})
    rng = np.random.default_rng(6)
    frames = [[_obs(rng) for _ in range(3)] for _ in range(3)]
    server = PolicyServer(at_zero, port=0, replan_steps=N).start()
    try:
        remote = RemotePolicy(server.url)
        remote.check_replan(N)
        with pytest.raises(RemotePolicyError, match="--replan-steps 5"):
            remote.check_replan(5)
        ref = at_zero.session()
        # two episodes run side by side in one batch, then the first slot starts a third episode
        plan = [(["x", "y"], [0, 0]), (["x", "y"], [N, N]), (["z", "y"], [0, 2 * N]), (["z"], [N])]
        for ids, steps in plan:
            new = [e for e, s in zip(ids, steps) if s == 0]
            if new:
                remote.reset(new)
                ref.reset(new)
            obs = [frames["xyz".index(e)][s // N] for e, s in zip(ids, steps)]
            batch = ObservationBatch(
                instructions=[o["prompt"] for o in obs],
                images={"main": np.stack([o["observation/image"] for o in obs]),
                        "wrist": np.stack([o["observation/wrist_image"] for o in obs])},
                state=np.stack([o["observation/state"] for o in obs]), episode_ids=ids, steps=np.array(steps))
            want = np.concatenate([ref.predict(_batch(o, e, s)) for o, e, s in zip(obs, ids, steps)])
            np.testing.assert_array_equal(remote.predict(batch), want, err_msg=str((ids, steps)))
        remote.close()
    finally:
        server.stop()
    unaligned = PolicyServer(at_zero, port=0).start()
    try:
        remote = RemotePolicy(unaligned.url)
        with pytest.raises(RemotePolicyError, match=r"without --replan-steps.*--replan-steps 8"):
            remote.check_replan(8)
        remote.close()
        RemotePolicy(unaligned.url, layout=OpenpiLayout(send_episode_keys=True)).check_replan(8)  # keys: aligned
    finally:
        unaligned.stop()


def test_a_server_with_other_weights_reports_another_digest(tiny_checkpoint, learned_policy):
    other = load_policy(tiny_checkpoint)
    with torch.no_grad():
        next(other.policy.parameters()).add_(1e-3)
    other._digest = None
    assert learned_policy.metadata()["weights_digest"].startswith("sha256:")
    assert other.metadata()["weights_digest"] != learned_policy.metadata()["weights_digest"]
    assert learned_policy.metadata()["weights"] == "raw"  # the tiny run kept no average


def _tiny_spec(tmp_path):
    from wamcore.eval.spec import EvalSpec, SuiteSpec

    spec = EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=8),), trials_per_task=1,
                    render_cameras=True, render_size=64, policy_image_size=32, actions_per_chunk=4, hard_reset=False)
    path = tmp_path / "spec.json"
    path.write_text(spec.to_json())
    return str(path)


def test_eval_resume_against_a_server_now_serving_other_weights_is_refused(tmp_path, tiny_checkpoint,
                                                                         learned_policy, capsys):
    import json

    from wamcore.cli.main import main

    spec, out = _tiny_spec(tmp_path), tmp_path / "out"
    args = ["--spec", spec, "--out", str(out), "--no-progress"]
    server = PolicyServer(learned_policy, port=0, replan_steps=4).start()
    try:
        assert main(["eval", "--policy-url", server.url, *args]) == 0
    finally:
        server.stop()
    saved = json.loads((out / "policy.json").read_text())["server"]
    assert saved["weights_digest"] == learned_policy.weights_digest() and saved["source"] == learned_policy.source
    assert saved["inference"] == learned_policy.metadata()["inference"]
    results = (out / "results.jsonl").read_bytes()
    assert results.count(b"\n") == 1

    other = load_policy(tiny_checkpoint)
    with torch.no_grad():
        next(other.policy.parameters()).mul_(1.5)
    other._digest = None
    for policy, ok in ((other, False), (load_policy(tiny_checkpoint, inference={"chunk_ensemble": 0.25}), False),
                       (learned_policy, True)):  # the same policy on another port: a server may move
        server = PolicyServer(policy, port=0, replan_steps=4).start()
        try:
            rc = main(["eval", "--policy-url", server.url, *args])
        finally:
            server.stop()
        err = capsys.readouterr().err
        if ok:
            assert rc == 0, err
        else:
            assert rc == 2 and "holds a different policy" in err and "server." in err, err
    assert (out / "results.jsonl").read_bytes() == results  # nothing recorded is lost


def test_eval_sends_an_api_key_only_when_asked(tmp_path, monkeypatch, caplog):
    import logging

    from wamcore.serve.client import client_api_key
    from wamcore.serve.echo import EchoPolicy

    monkeypatch.setenv("WAMCORE_API_KEY", "env-key-1")
    keyed = PolicyServer(EchoPolicy(), port=0, api_key="env-key-1").start()
    try:
        assert client_api_key(keyed.url, None) is None  # the variable alone sends nothing
        with pytest.raises(RemotePolicyError, match="wants an API key"):
            RemotePolicy(keyed.url, api_key=client_api_key(keyed.url, None))
        RemotePolicy(keyed.url, api_key=client_api_key(keyed.url, None, from_env=True)).close()
    finally:
        keyed.stop()
    (tmp_path / "key").write_text("file-key\n")
    with caplog.at_level(logging.WARNING, logger="wamcore.serve"):
        assert client_api_key("ws://127.0.0.1:9", str(tmp_path / "key")) == "file-key"
        assert client_api_key("wss://robot.lab:8000", str(tmp_path / "key")) == "file-key"
        assert "plain text" not in caplog.text
        client_api_key("ws://robot.lab:8000", str(tmp_path / "key"))
    assert "sending the API key in plain text to robot.lab" in caplog.text
    monkeypatch.delenv("WAMCORE_API_KEY")
    with pytest.raises(Exception, match=r"--api-key-from-env: \$WAMCORE_API_KEY is not set"):
        client_api_key("ws://127.0.0.1:9", None, from_env=True)
