"""A remote policy: an ActionChunkPolicy that forwards every call to a policy server.

The protocol follows from the server's first message: wamcore's batched protocol when it
is ``{"type": "metadata", ...}``, openpi's otherwise (any openpi-protocol server: openpi's
own, or ``wamcore serve``), where each episode of a batch is one call.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wamcore.errors import WamcoreError
from wamcore.protocol import ObservationBatch
from wamcore.serve.codec import WireError, pack, unpack
from wamcore.serve.openpi import OpenpiLayout, from_batch


class RemotePolicyError(WamcoreError, RuntimeError):
    pass


class RemotePolicy:
    """Connects once; ``last_inference_time_s`` holds the server's time for the last call.

    ``action_dim`` is what an openpi server's metadata is taken to declare when it does not
    say (openpi servers send no fixed keys); every reply is checked against it.
    """

    def __init__(self, url: str, open_timeout: float = 30.0, layout: OpenpiLayout | None = None,
                 action_dim: int = 7, max_frame_bytes: int | None = None, api_key: str | None = None):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        from wamcore.serve.server import API_KEY_ENV, auth_header

        self.url, self.layout = url, layout or OpenpiLayout()
        try:
            # the key travels as openpi's client sends it, so openpi servers accept it too
            self._ws = connect(url, max_size=max_frame_bytes, open_timeout=open_timeout, compression=None,
                               additional_headers=auth_header(api_key) if api_key else None)
        except InvalidStatus as exc:
            status = exc.response.status_code
            if status in (401, 403):
                said = "refused the API key" if api_key else f"wants an API key (--api-key-file FILE or {API_KEY_ENV})"
                raise RemotePolicyError(f"policy server {url} {said} (HTTP {status})") from exc
            raise RemotePolicyError(f"cannot connect to policy server {url}: HTTP {status}") from exc
        except (OSError, TimeoutError) as exc:
            raise RemotePolicyError(f"cannot connect to policy server {url}: {exc}") from exc
        except Exception as exc:  # websockets' handshake errors (InvalidURI, InvalidStatus, ...)
            raise RemotePolicyError(f"cannot connect to policy server {url}: {type(exc).__name__}: {exc}") from exc
        try:
            hello = unpack(self._recv())
        except WireError as exc:
            raise RemotePolicyError(f"{url}: the first message is not msgpack metadata ({exc})") from exc
        if not isinstance(hello, dict):
            raise RemotePolicyError(f"{url}: expected a metadata dict first, got {type(hello).__name__}")
        if hello.get("type") == "metadata" and isinstance(hello.get("metadata"), dict):
            self.protocol, self._metadata = "wamcore", dict(hello["metadata"])
        else:
            self.protocol = "openpi"
            self._metadata = {str(k): v for k, v in hello.items()}
            self._metadata.setdefault("action_dim", action_dim)
            self._metadata.setdefault("protocol", "openpi")
        self.last_inference_time_s = 0.0

    def _recv(self):
        from websockets.exceptions import ConnectionClosed

        try:
            return self._ws.recv()
        except ConnectionClosed as exc:
            raise RemotePolicyError(f"policy server {self.url} closed the connection: {exc}") from exc

    def _send(self, data) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(data)
        except ConnectionClosed as exc:
            raise RemotePolicyError(f"policy server {self.url} closed the connection: {exc}") from exc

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

    def health(self) -> dict[str, Any]:
        return self._request({"type": "health"})

    def reset(self, episode_ids: list[str]) -> None:
        if self.protocol == "wamcore":
            self._request({"type": "reset", "episode_ids": list(episode_ids)})
        # openpi's protocol has no reset: its client's reset() sends nothing either

    def predict(self, obs: ObservationBatch) -> np.ndarray:
        if self.protocol == "wamcore":
            from wamcore.serve.server import obs_to_wire

            return self._request({"type": "predict", "obs": obs_to_wire(obs)})["actions"]
        chunks, total = [], 0.0
        for i in range(obs.batch_size):
            self._send(pack(from_batch(obs, i, self.layout)))
            raw = self._recv()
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
        self._ws.close()
