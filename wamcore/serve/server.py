"""``wamcore serve``: one policy behind a websocket, in openpi's protocol or wamcore's.

Both encode with openpi's msgpack-numpy (see codec).

``openpi`` (the default), as openpi's ``WebsocketPolicyServer``: on connect the server sends
the policy metadata dict itself; each request is one unbatched observation dict (layout in
:mod:`wamcore.serve.openpi`), each reply ``{"actions": (H, A), "server_timing": {...}}``. A
request that fails is answered with a text frame holding the error (openpi's client raises
it as a RuntimeError) and the connection stays open. ``GET /healthz`` answers ``OK``.

``wamcore``, batched: it carries the episode ids and steps the noise is drawn from, and
resets, so the harness replays a remote policy exactly as an in-process one, one call for
all running episodes. On connect ``{"type": "metadata", ...}``; requests
``{"type": "health"}``, ``{"type": "reset", "episode_ids": [...]}``,
``{"type": "predict", "obs": {...}}``; every reply carries ``inference_time_s``; a failed
request gets ``{"type": "error"}``.

Frames over ``max_frame_bytes`` close the connection with code 1009 (message too big); a
client that drops the connection is logged as one line.

An API key (``api_key``) is checked on every connection, as openpi's client sends it: the
``Authorization: Api-Key KEY`` header of the websocket handshake. A connection without it, or
with another key, is refused with HTTP 401 before any frame is read. A server without a key binds
only loopback addresses unless ``insecure`` says otherwise (:func:`check_bind`).
"""

from __future__ import annotations

import asyncio
import hmac
import http
import ipaddress
import logging
import threading
import time
from typing import Any

import numpy as np

from wamcore.errors import WamcoreError
from wamcore.protocol import ActionChunkPolicy, ObservationBatch
from wamcore.serve.codec import pack, unpack
from wamcore.serve.openpi import RESET_KEY, OpenpiLayout, OpenpiSession

log = logging.getLogger("wamcore.serve")

#: the metadata key where a wamcore server says how it feeds the policy (openpi clients ignore it)
SERVER_KEY = "wamcore/server"
OBS_FIELDS = ("instructions", "images", "state", "episode_ids", "steps", "privileged", "extra")
PROTOCOLS = ("openpi", "wamcore")
#: a LIBERO request is ~0.3 MB (two 224 px views) and a batch of 64 episodes ~20 MB
DEFAULT_MAX_FRAME_BYTES = 64 * 2**20
#: how openpi requests' images reach the policy's trained size (the eval spec's image_resize)
IMAGE_RESIZE, IMAGE_RESIZES = "resize_with_pad_bilinear", ("resize_with_pad_bilinear", "none")


def obs_to_wire(obs: ObservationBatch) -> dict[str, Any]:
    return {f: getattr(obs, f) for f in OBS_FIELDS}


def obs_from_wire(d: dict[str, Any]) -> ObservationBatch:
    if not isinstance(d, dict):
        raise ValueError(f"predict request: obs must be a dict, got {type(d).__name__}")
    missing = [f for f in ("instructions", "images", "state", "episode_ids", "steps") if f not in d]
    if missing:
        raise ValueError(f"predict request: obs lacks field(s) {missing}")
    return ObservationBatch(**{f: d.get(f) for f in OBS_FIELDS if f in d and d.get(f) is not None})


#: where ``wamcore serve`` and ``wamcore eval --policy-url`` read the API key when no file is named
API_KEY_ENV = "WAMCORE_API_KEY"


class ServeError(WamcoreError, RuntimeError):
    """The server cannot bind its host:port, or may not (a non-loopback address without a key)."""


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 or ``localhost``; any other name or address may be reachable from elsewhere."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, api_key: str | None, insecure: bool = False) -> None:
    """Refuse to serve a non-loopback address without an API key, unless ``insecure``."""
    if api_key or insecure or is_loopback(host):
        return
    raise ServeError(f"--host {host}: not a loopback address, and no API key: anyone who can reach this machine "
                     f"could drive the policy. Give --api-key-file FILE (or set {API_KEY_ENV}), or pass --insecure "
                     "to serve without a key on purpose")


def read_api_key(path: str | None, env: dict | None = None) -> str | None:
    """The key in ``path`` (surrounding whitespace dropped), else ``$WAMCORE_API_KEY``, else None."""
    import os
    from pathlib import Path

    if path:
        p = Path(path)
        try:
            key = p.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ServeError(f"--api-key-file {path}: cannot read it ({exc})") from exc
        if not key:
            raise ServeError(f"--api-key-file {path}: the file is empty")
        if any(c.isspace() for c in key):
            raise ServeError(f"--api-key-file {path}: the key must be one word (no spaces or newlines)")
        return key
    key = (os.environ if env is None else env).get(API_KEY_ENV, "").strip()
    return key or None


def auth_header(api_key: str) -> dict[str, str]:
    """The handshake header openpi's client sends (``WebsocketClientPolicy(api_key=...)``)."""
    return {"Authorization": f"Api-Key {api_key}"}


def _request_gate(healthz: bool, api_key: str | None):
    """The handshake check: ``GET /healthz`` answers OK (openpi protocol); without the right key
    every other request is refused with 401."""
    want = f"Api-Key {api_key}".encode() if api_key else None

    def gate(connection, request):
        if healthz and request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if want is not None:
            got = (request.headers.get("Authorization") or "").encode()
            if not hmac.compare_digest(got, want):
                peer = "%s:%s" % tuple(connection.remote_address[:2]) if connection.remote_address else "?"
                log.warning("client %s: %s API key, connection refused (401)", peer, "wrong" if got else "no")
                return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                          "wamcore serve: missing or wrong API key (send the header "
                                          "'Authorization: Api-Key KEY')\n")
        return None

    return gate


class PolicyServer:
    """Serve ``policy`` on ``host:port`` (port 0 picks a free one; see ``.port`` after ``start``)."""

    def __init__(self, policy: ActionChunkPolicy, host: str = "127.0.0.1", port: int = 8765,
                 protocol: str = "openpi", layout: OpenpiLayout | None = None,
                 max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, api_key: str | None = None,
                 insecure: bool = False, replan_steps: int | None = None, image_resize: str = IMAGE_RESIZE):
        check_bind(host, api_key, insecure)
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol {protocol!r}: expected one of {list(PROTOCOLS)}")
        if not isinstance(max_frame_bytes, int) or max_frame_bytes < 1:
            raise ValueError(f"max_frame_bytes must be a positive integer, got {max_frame_bytes!r}")
        if replan_steps is not None and (isinstance(replan_steps, bool) or not isinstance(replan_steps, int)
                                         or replan_steps < 1):
            raise ValueError(f"replan_steps (--replan-steps): expected a positive integer, got {replan_steps!r}")
        if image_resize not in IMAGE_RESIZES:
            raise ValueError(f"image_resize (--image-resize) {image_resize!r}: expected one of {list(IMAGE_RESIZES)}")
        self.policy, self.host, self.port = policy, host, port
        self.protocol, self.layout, self.max_frame_bytes = protocol, layout or OpenpiLayout(), max_frame_bytes
        self.api_key, self.replan_steps, self.image_resize = api_key, replan_steps, image_resize
        meta = policy.metadata()
        #: the policy's chunk_ensemble weight: chunks that depend on the previous one need its step
        self.ensemble = float((meta.get("inference") or {}).get("chunk_ensemble", 0.0) or 0.0)
        self.image_hw = ({v: tuple(hw) for v, hw in (meta.get("image_hw") or {}).items()}
                         if image_resize != "none" else None)
        self._lock = threading.Lock()  # one policy call at a time, whatever the number of clients
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()

    def _call(self, fn, *args):
        with self._lock:
            t0 = time.perf_counter()
            out = fn(*args)
            return out, time.perf_counter() - t0

    async def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed, ConnectionClosedOK

        peer = "%s:%s" % tuple(ws.remote_address[:2]) if ws.remote_address else "?"
        try:
            if self.protocol == "openpi":
                await self._serve_openpi(ws)
            else:
                await self._serve_wamcore(ws)
        except ConnectionClosedOK:
            pass
        except ConnectionClosed as exc:
            rcvd = exc.rcvd.code if exc.rcvd is not None else None
            sent = exc.sent.code if exc.sent is not None else None
            if sent == 1009:
                log.warning("client %s: frame over the %d-byte limit, connection closed (code 1009)",
                            peer, self.max_frame_bytes)
            else:
                log.warning("client %s disconnected without a close handshake (code %s)", peer, rcvd or 1006)

    def metadata(self) -> dict[str, Any]:
        """The policy's metadata and how this server feeds it (``wamcore/server``)."""
        return {**self.policy.metadata(), SERVER_KEY: {"protocol": self.protocol, "replan_steps": self.replan_steps,
                                                       "image_resize": self.image_resize,
                                                       "reset_message": {RESET_KEY: True}}}

    def _session_policy(self):
        """Each connection's own episode memory where the policy keeps one (``session()``)."""
        make = getattr(self.policy, "session", None)
        return make() if callable(make) else self.policy

    async def _serve_openpi(self, ws) -> None:
        await ws.send(pack(self.metadata()))
        policy = self._session_policy()
        session = OpenpiSession(self.layout, ensemble=self.ensemble, replan_steps=self.replan_steps,
                                image_hw=self.image_hw)
        while True:
            raw = await ws.recv()
            t0 = time.monotonic()
            try:
                msg = unpack(raw)
                if session.is_reset(msg):
                    _, dt = await asyncio.to_thread(self._call, policy.reset, session.reset())
                    await ws.send(pack({"reset": True, "episode": session.episode,
                                        "server_timing": {"infer_ms": dt * 1000.0}}))
                    continue
                obs = session.batch(msg)
                actions, dt = await asyncio.to_thread(self._call, policy.predict, obs)
                actions = np.asarray(actions)
                if actions.ndim != 3 or actions.shape[0] != 1:
                    raise RuntimeError(f"policy returned actions of shape {actions.shape}, expected (1, H, A)")
                reply = pack({"actions": actions[0], "server_timing": {"infer_ms": dt * 1000.0,
                                                                       "total_ms": (time.monotonic() - t0) * 1000.0}})
                session.answered()
            except Exception as exc:  # the client gets the reason; the connection and server go on
                log.info("request failed: %s: %s", type(exc).__name__, exc)
                reply = f"wamcore serve: {type(exc).__name__}: {exc}"
            await ws.send(reply)

    async def _serve_wamcore(self, ws) -> None:
        await ws.send(pack({"type": "metadata", "metadata": self.metadata(), "inference_time_s": 0.0}))
        policy = self._session_policy()
        while True:
            raw = await ws.recv()
            try:
                req = unpack(raw)
                kind = req.get("type") if isinstance(req, dict) else None
                if kind == "health":
                    reply = {"type": "health", "ok": True, "inference_time_s": 0.0}
                elif kind == "reset":
                    _, dt = await asyncio.to_thread(self._call, policy.reset, list(req["episode_ids"]))
                    reply = {"type": "reset", "ok": True, "inference_time_s": dt}
                elif kind == "predict":
                    obs = obs_from_wire(req.get("obs"))
                    actions, dt = await asyncio.to_thread(self._call, policy.predict, obs)
                    reply = {"type": "actions", "actions": np.asarray(actions), "inference_time_s": dt}
                else:
                    reply = {"type": "error", "error": f"unknown request type {kind!r}; expected health, reset or predict",
                             "inference_time_s": 0.0}
            except Exception as exc:
                reply = {"type": "error", "error": f"{type(exc).__name__}: {exc}", "inference_time_s": 0.0}
            await ws.send(pack(reply))

    async def serve_async(self) -> None:
        from websockets.asyncio.server import serve

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._handle, self.host, self.port, max_size=self.max_frame_bytes, compression=None,
                         process_request=_request_gate(self.protocol == "openpi", self.api_key)) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def serve_forever(self) -> None:
        asyncio.run(self.serve_async())

    def start(self) -> "PolicyServer":
        """Serve in a background thread; returns once the port is bound, raises ServeError if it cannot be."""
        failed: list[BaseException] = []

        def serve_reporting() -> None:
            try:
                self.serve_forever()
            except BaseException as exc:
                if self._ready.is_set():  # failed while serving: the thread's own report
                    raise
                failed.append(exc)  # failed to bind: start() raises it in the caller's thread
                self._ready.set()

        self._thread = threading.Thread(target=serve_reporting, daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout=30):
            raise RuntimeError(f"policy server did not start on {self.host}:{self.port}")
        if failed:
            if isinstance(failed[0], OSError):  # address in use, not assignable, or not permitted
                raise ServeError(f"cannot serve on {self.host}:{self.port}: {failed[0]}") from failed[0]
            raise failed[0]
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=10)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"
