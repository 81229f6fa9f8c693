"""A remote policy: an ActionChunkPolicy that forwards every call to a policy server.

The protocol follows from the server's first message: wamcore's batched protocol when it
is ``{"type": "metadata", ...}``, openpi's otherwise (any openpi-protocol server: openpi's
own, or ``wamcore serve``), where each episode of a batch is one call.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np

from wamcore.errors import WamcoreError
from wamcore.protocol import ObservationBatch
from wamcore.serve.codec import WireError, pack, unpack
from wamcore.serve.openpi import OpenpiLayout, from_batch


class RemotePolicyError(WamcoreError, RuntimeError):
    pass


def client_api_key(url: str, key_file: str | None, from_env: bool = False) -> str | None:
    """The key to send to ``url``: only when asked for (a file, or ``$WAMCORE_API_KEY`` by a flag),
    so a key never travels to a server it was not meant for. Warns when it would cross the
    network in plain text (``ws://`` to a host that is not loopback)."""
    import logging
    from urllib.parse import urlsplit

    from wamcore.serve.server import API_KEY_ENV, ServeError, is_loopback, read_api_key

    if not key_file and not from_env:
        return None
    key = read_api_key(key_file)
    if key is None:
        raise ServeError(f"--api-key-from-env: ${API_KEY_ENV} is not set or empty")
    parts = urlsplit(url)
    if parts.scheme == "ws" and not is_loopback(parts.hostname or ""):
        logging.getLogger("wamcore.serve").warning(
            "sending the API key in plain text to %s (ws:// to a host that is not loopback): anyone on the way "
            "can read it; use wss:// or a tunnel", parts.hostname)
    return key


class RemotePolicy:
    """Connects once; ``last_inference_time_s`` holds the server's time for the last call.

    ``action_dim`` is what an openpi server's metadata is taken to declare when it does not
    say (openpi servers send no fixed keys); every reply is checked against it.
    """

    #: openpi connections kept open at once without episode keys (one per running episode); the
    #: least recently used beyond this is closed (an eval runs one episode per simulator worker)
    MAX_EPISODE_CONNECTIONS = 64

    def __init__(self, url: str, open_timeout: float = 30.0, layout: OpenpiLayout | None = None,
                 action_dim: int = 7, max_frame_bytes: int | None = None, api_key: str | None = None):
        self.url, self.layout = url, layout or OpenpiLayout()
        self._connect_args = (open_timeout, max_frame_bytes, api_key)
        self._ws, hello = self._connect()
        #: episode id -> its own connection (openpi protocol without episode keys): a server keeps
        #: episode state per connection, and a new connection is the episode boundary it can see
        self._episodes: OrderedDict[str, Any] = OrderedDict()
        self._fresh: list = []
        if hello.get("type") == "metadata" and isinstance(hello.get("metadata"), dict):
            self.protocol, self._metadata = "wamcore", dict(hello["metadata"])
        else:
            self.protocol = "openpi"
            self._metadata = {str(k): v for k, v in hello.items()}
            self._metadata.setdefault("action_dim", action_dim)
            self._metadata.setdefault("protocol", "openpi")
            if not self.layout.send_episode_keys:
                self._fresh.append(self._ws)  # the first episode takes the connection that said hello
        self.last_inference_time_s = 0.0

    def _connect(self):
        """A new connection and the server's first message (its metadata)."""
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        from wamcore.serve.server import auth_header

        url, (open_timeout, max_frame_bytes, api_key) = self.url, self._connect_args
        try:
            # the key travels as openpi's client sends it, so openpi servers accept it too
            ws = connect(url, max_size=max_frame_bytes, open_timeout=open_timeout, compression=None,
                         additional_headers=auth_header(api_key) if api_key else None)
        except InvalidStatus as exc:
            status = exc.response.status_code
            if status in (401, 403):
                said = "refused the API key" if api_key else "wants an API key (--api-key-file FILE)"
                raise RemotePolicyError(f"policy server {url} {said} (HTTP {status})") from exc
            raise RemotePolicyError(f"cannot connect to policy server {url}: HTTP {status}") from exc
        except (OSError, TimeoutError) as exc:
            raise RemotePolicyError(f"cannot connect to policy server {url}: {exc}") from exc
        except Exception as exc:  # websockets' handshake errors (InvalidURI, InvalidStatus, ...)
            raise RemotePolicyError(f"cannot connect to policy server {url}: {type(exc).__name__}: {exc}") from exc
        try:
            hello = unpack(self._recv(ws))
        except WireError as exc:
            raise RemotePolicyError(f"{url}: the first message is not msgpack metadata ({exc})") from exc
        if not isinstance(hello, dict):
            raise RemotePolicyError(f"{url}: expected a metadata dict first, got {type(hello).__name__}")
        return ws, hello

    def _recv(self, ws=None):
        from websockets.exceptions import ConnectionClosed

        try:
            return (ws or self._ws).recv()
        except ConnectionClosed as exc:
            raise RemotePolicyError(f"policy server {self.url} closed the connection: {exc}") from exc

    def _send(self, data, ws=None) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            (ws or self._ws).send(data)
        except ConnectionClosed as exc:
            raise RemotePolicyError(f"policy server {self.url} closed the connection: {exc}") from exc

    def _episode_ws(self, episode_id: str):
        """The connection of this episode (openpi without episode keys), opened at its first call."""
        if self.layout.send_episode_keys:
            return self._ws
        ws = self._episodes.get(episode_id)
        if ws is None:
            ws = self._fresh.pop() if self._fresh else self._connect()[0]
            self._episodes[episode_id] = ws
            while len(self._episodes) > self.MAX_EPISODE_CONNECTIONS:
                _, old = self._episodes.popitem(last=False)
                if old is not self._ws:
                    old.close()
        self._episodes.move_to_end(episode_id)
        return ws

    def _request(self, msg: dict[str, Any]) -> dict[str, Any]:
        if self.protocol != "wamcore":
            raise RemotePolicyError(f"{self.url}: {msg.get('type')!r} requests need wamcore's protocol; "
                                    "this server speaks openpi's")
        self._send(pack(msg))
        reply = unpack(self._recv())
        if reply.get("type") == "error":
            raise RemotePolicyError(f"policy server {self.url}: {reply.get('error')}")
        self.last_inference_time_s = float(reply.get("inference_time_s", 0.0))
        return reply

    def metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    def check_replan(self, actions_per_chunk: int) -> None:
        """Refuse a run the server would answer with blended chunks of the wrong steps: a wamcore
        server whose policy ensembles (``chunk_ensemble`` > 0) counts a client's steps as
        ``--replan-steps`` per call when the client sends no episode keys."""
        from wamcore.serve.server import SERVER_KEY

        server = self._metadata.get(SERVER_KEY)
        w = float((self._metadata.get("inference") or {}).get("chunk_ensemble", 0) or 0)
        if not isinstance(server, dict) or w == 0 or self.protocol != "openpi" or self.layout.send_episode_keys:
            return
        n = server.get("replan_steps")
        if n is None:
            raise RemotePolicyError(
                f"policy server {self.url} blends each chunk with the previous one (chunk_ensemble={w}) and was "
                f"started without --replan-steps, so without episode keys it cannot know which steps overlap: "
                f"restart it with --replan-steps {actions_per_chunk} (the eval spec's actions_per_chunk) or "
                f"pass --episode-keys")
        if n != actions_per_chunk:
            raise RemotePolicyError(
                f"policy server {self.url} counts {n} steps per call (--replan-steps {n}) and blends chunks "
                f"(chunk_ensemble={w}), but this evaluation executes actions_per_chunk={actions_per_chunk}: "
                f"restart the server with --replan-steps {actions_per_chunk} or pass --episode-keys")

    def reported(self) -> dict[str, Any]:
        """What the server says it serves (its metadata, JSON values only): a results folder
        records it, and a resume against a server now serving other weights is refused."""
        return _jsonable({k: v for k, v in self._metadata.items()})

    def health(self) -> dict[str, Any]:
        return self._request({"type": "health"})

    def reset(self, episode_ids: list[str]) -> None:
        if self.protocol == "wamcore":
            self._request({"type": "reset", "episode_ids": list(episode_ids)})
            return
        # openpi's protocol has no reset: an episode that starts again gets a new connection
        for e in episode_ids:
            ws = self._episodes.pop(e, None)
            if ws is not None and ws is not self._ws:
                ws.close()

    def predict(self, obs: ObservationBatch) -> np.ndarray:
        if self.protocol == "wamcore":
            from wamcore.serve.server import obs_to_wire

            return self._request({"type": "predict", "obs": obs_to_wire(obs)})["actions"]
        chunks, total = [], 0.0
        for i in range(obs.batch_size):
            ws = self._episode_ws(str(obs.episode_ids[i]))
            self._send(pack(from_batch(obs, i, self.layout)), ws)
            raw = self._recv(ws)
            if isinstance(raw, str):  # openpi servers answer a failed request with a text frame
                raise RemotePolicyError(f"policy server {self.url}: {raw}")
            reply = unpack(raw)
            actions = np.asarray(reply.get("actions") if isinstance(reply, dict) else None)
            want = self._metadata["action_dim"]
            if actions.ndim != 2 or actions.shape[1] != want or actions.dtype.kind != "f":
                raise RemotePolicyError(f"policy server {self.url}: expected 'actions' of shape (H, {want}) floats, "
                                        f"got shape {actions.shape} dtype {actions.dtype}")
            if chunks and actions.shape != chunks[0].shape:
                raise RemotePolicyError(f"policy server {self.url}: chunks of shapes {chunks[0].shape} and "
                                        f"{actions.shape} in one batch")
            chunks.append(actions.astype(np.float32, copy=False))
            timing = reply.get("server_timing") if isinstance(reply.get("server_timing"), dict) else {}
            total += float(timing.get("infer_ms", 0.0)) / 1000.0
        self.last_inference_time_s = total
        return np.stack(chunks)

    def close(self) -> None:
        for ws in {id(w): w for w in [self._ws, *self._episodes.values(), *self._fresh]}.values():
            ws.close()
        self._episodes.clear()
        self._fresh.clear()


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return repr(value)
