"""``wamcore serve`` beyond localhost: the API key as openpi's real client sends it, the bind
rules, concurrent clients each answered for their own observation, memory flat under load.
Loopback addresses only; nothing is bound on another address."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

openpi_client = pytest.importorskip("openpi_client", reason="openpi-client is installed by scripts/setup.sh")
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402
from websockets.exceptions import InvalidStatus  # noqa: E402

from wamcore.cli.main import main  # noqa: E402
from wamcore.protocol import ObservationBatch  # noqa: E402
from wamcore.serve import PolicyServer, RemotePolicy  # noqa: E402
from wamcore.serve.client import RemotePolicyError  # noqa: E402
from wamcore.serve.echo import EchoPolicy, echo_actions  # noqa: E402
from wamcore.serve.server import ServeError, check_bind, is_loopback, read_api_key  # noqa: E402

KEY = "k3y-for-the-test"


def _obs(seed: int, size: int = 16) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32), "prompt": "x" * (seed % 7)}


def _expected(obs: dict) -> np.ndarray:
    return echo_actions(obs["observation/state"], obs["observation/image"], obs["prompt"])


@pytest.fixture(scope="module")
def keyed():
    server = PolicyServer(EchoPolicy(), port=0, api_key=KEY).start()
    yield server
    server.stop()


def test_the_openpi_client_with_the_right_key_is_served(keyed):
    client = WebsocketClientPolicy("127.0.0.1", keyed.port, api_key=KEY)
    assert client.get_server_metadata()["name"] == "echo"
    obs = _obs(3)
    np.testing.assert_array_equal(client.infer(obs)["actions"], _expected(obs))


@pytest.mark.parametrize("key", ["wrong", None])
def test_a_wrong_or_missing_key_is_refused_at_the_handshake(keyed, key, caplog):
    with pytest.raises(InvalidStatus) as info:
        WebsocketClientPolicy("127.0.0.1", keyed.port, api_key=key)
    assert info.value.response.status_code == 401
    assert b"API key" in info.value.response.body
    assert "connection refused (401)" in caplog.text


def test_wamcores_client_sends_the_key_the_same_way(keyed):
    remote = RemotePolicy(keyed.url, api_key=KEY)
    obs = _obs(5)
    batch = ObservationBatch(instructions=[obs["prompt"]], images={"main": obs["observation/image"][None],
                             "wrist": obs["observation/wrist_image"][None]}, state=obs["observation/state"][None],
                             episode_ids=["e"], steps=np.array([0]))
    np.testing.assert_array_equal(remote.predict(batch)[0], _expected(obs))
    remote.close()
    with pytest.raises(RemotePolicyError, match="refused the API key"):
        RemotePolicy(keyed.url, api_key="wrong")
    with pytest.raises(RemotePolicyError, match="wants an API key"):
        RemotePolicy(keyed.url)


def test_eval_with_a_wrong_key_is_one_error_line(keyed, tmp_path, capsys):
    (tmp_path / "key").write_text("wrong\n")
    rc = main(["eval", "--policy-url", keyed.url, "--preset", "smoke", "--out", str(tmp_path / "r"),
               "--api-key-file", str(tmp_path / "key")])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and "wamcore.serve" not in ln]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "refused the API key" in lines[0], err
    assert not (tmp_path / "r").exists()


def test_concurrent_clients_each_get_their_own_answers(keyed):
    n_clients, requests = 8, 25
    failures: list[str] = []

    def client(c: int) -> None:
        policy = WebsocketClientPolicy("127.0.0.1", keyed.port, api_key=KEY)
        barrier.wait()
        for r in range(requests):
            obs = _obs(1000 * c + r)
            got = policy.infer(obs)["actions"]
            if not np.array_equal(got, _expected(obs)):
                failures.append(f"client {c} request {r}")

    barrier = threading.Barrier(n_clients)
    threads = [threading.Thread(target=client, args=(c,)) for c in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not failures and not any(t.is_alive() for t in threads)


@pytest.mark.parametrize("host,ok", [("127.0.0.1", True), ("127.3.2.1", True), ("localhost", True), ("::1", True),
                                     ("[::1]", True), ("0.0.0.0", False), ("::", False), ("10.1.2.3", False),
                                     ("robot.lab", False)])
def test_loopback(host, ok):
    assert is_loopback(host) is ok


def test_bind_rules():
    check_bind("127.0.0.1", None)
    check_bind("0.0.0.0", KEY)  # with a key: allowed
    check_bind("0.0.0.0", None, insecure=True)  # without, only on purpose
    with pytest.raises(ServeError, match="--insecure"):
        check_bind("0.0.0.0", None)
    with pytest.raises(ServeError, match="not a loopback address"):
        PolicyServer(EchoPolicy(), host="0.0.0.0", port=0)  # refused before binding


def test_serve_refuses_a_public_bind_without_a_key_in_one_line(capsys, monkeypatch):
    monkeypatch.delenv("WAMCORE_API_KEY", raising=False)
    rc = main(["serve", "--policy", "zero", "--host", "0.0.0.0", "--port", "0"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "--insecure" in lines[0] and lines[0].startswith("error: "), err


def test_the_key_comes_from_a_file_or_the_environment(tmp_path):
    (tmp_path / "k").write_text(f"  {KEY}\n")
    assert read_api_key(str(tmp_path / "k"), env={}) == KEY
    assert read_api_key(None, env={"WAMCORE_API_KEY": "abc"}) == "abc"
    assert read_api_key(None, env={}) is None
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ServeError, match="empty"):
        read_api_key(str(tmp_path / "empty"))
    with pytest.raises(ServeError, match="cannot read"):
        read_api_key(str(tmp_path / "missing"))


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads the server's RSS from /proc")
def test_server_memory_does_not_grow_with_requests(tmp_path):
    (tmp_path / "key").write_text(KEY)
    proc = subprocess.Popen([sys.executable, "-m", "wamcore.cli.main", "-q", "serve", "--policy",
                             "wamcore.serve.echo:echo_policy", "--port", "0", "--api-key-file", str(tmp_path / "key")],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        port = int(line.split(" on ws://127.0.0.1:")[1].split()[0])
        client = WebsocketClientPolicy("127.0.0.1", port, api_key=KEY)
        obs = _obs(1)

        def serve(n: int) -> None:
            for _ in range(n):
                client.infer(obs)

        serve(300)  # warm-up: allocator pools and caches reach their size
        before = _rss_kib(proc.pid)
        t0 = time.perf_counter()
        serve(3000)
        after = _rss_kib(proc.pid)
        assert after - before < 4096, (before, after, time.perf_counter() - t0)  # 10x the requests, < 4 MiB
    finally:
        proc.terminate()
        proc.wait(timeout=30)
