"""Serve a LeRobot checkpoint (ACT, Diffusion Policy, ...) over openpi's websocket protocol.

Runs in the peer environment (``benchmarks/peers/setup_venv.sh``), not in wamcore's:

    .venv-peers/bin/python benchmarks/peers/serve_lerobot.py runs/peers/act --port 8000

The checkpoint is loaded with LeRobot's own classes: the policy class its ``config.json``
names (``get_policy_class``, ``from_pretrained``) and the pre/post-processor pipelines saved
beside it (``make_pre_post_processors(..., pretrained_path=...)``: batching, normalisation with
the training set's statistics, unnormalisation). CHECKPOINT is a ``pretrained_model`` folder,
lerobot-train's output_dir (its ``checkpoints/last/pretrained_model``) or a
``benchmarks/peers/train.py`` output folder (``lerobot/checkpoints/last/pretrained_model``).

Protocol (openpi's ``WebsocketPolicyServer``, as ``wamcore serve`` speaks it): on connect the
server sends a metadata dict (``name``, ``action_dim``, ``horizon``, ``checkpoint``, the key
map); each request is one unbatched observation dict packed with openpi's msgpack-numpy; each
reply is ``{"actions": (H, A) float32, "server_timing": {"infer_ms": ...}}``. A request that
fails (a missing observation key, an image or state of the wrong shape, a policy whose chunk is
not (H, A)) is answered with a text frame naming the problem, which openpi's client raises as
a RuntimeError and ``wamcore eval --policy-url`` records as that episode's failure; the
connection stays open. ``GET /healthz`` answers ``OK``.

Observation keys are mapped explicitly, openpi key -> LeRobot feature, defaults those of
openpi's LIBERO example and the LIBERO LeRobot datasets wamcore records:

    --image-key observation/image=observation.images.image
    --image-key observation/wrist_image=observation.images.wrist_image
    --state-key observation/state=observation.state
    --prompt-key prompt            (passed as LeRobot's "task"; ACT and Diffusion ignore it)

Every visual and state input feature of the policy must be mapped, or the server refuses to
start. Images arrive as uint8 (H, W, 3) (float in [0, 1] and channel-first are accepted) and
become float (3, H, W) in [0, 1], as LeRobot's dataset gives them in training. An image whose
size is not the policy's is an error unless ``--resize`` (PIL bilinear, as
``benchmarks/peers/train.py --image-size`` resizes a dataset).

The whole chunk ``predict_action_chunk`` returns is sent (ACT: chunk_size actions; Diffusion:
n_action_steps), unnormalised; the client's eval spec picks the executed prefix. Each request
is answered from that observation alone (the policy is reset first): policies with an
observation history (Diffusion's n_obs_steps > 1) see the current observation repeated, as
LeRobot's own rollout does at an episode's first step. When an observation carries
``wamcore/episode_id`` and ``wamcore/step`` (``wamcore eval --policy-url ... --episode-keys``),
the torch seed of that request is derived from them and ``--seed``, so reruns draw the same
diffusion noise.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import http
import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("serve_lerobot")
EPISODE_KEY, STEP_KEY = "wamcore/episode_id", "wamcore/step"
DEFAULT_IMAGES = {"observation/image": "observation.images.image",
                  "observation/wrist_image": "observation.images.wrist_image"}
DEFAULT_STATE = ("observation/state", "observation.state")


class CheckpointError(RuntimeError):
    pass


class RequestError(ValueError):
    pass


def find_checkpoint(path: str | Path) -> Path:
    """The ``pretrained_model`` folder that ``path`` names (itself, or under lerobot-train's layout)."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint {p}: no such file or folder")
    for c in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model",
              p / "lerobot" / "checkpoints" / "last" / "pretrained_model"):
        if (c / "config.json").is_file():
            missing = [f for f in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json")
                       if not (c / f).is_file()]
            if missing:
                raise CheckpointError(f"checkpoint {c}: has config.json but lacks {missing} "
                                      "(not a complete LeRobot pretrained_model folder)")
            return c
    raise CheckpointError(f"checkpoint {p}: no LeRobot config.json there, nor under pretrained_model/, "
                          "checkpoints/last/pretrained_model/ or lerobot/checkpoints/last/pretrained_model/")


def parse_map(items: list[str] | None, flag: str) -> dict[str, str]:
    out = {}
    for item in items or []:
        src, sep, dst = item.partition("=")
        if not sep or not src or not dst:
            raise ValueError(f"{flag} {item!r}: expected OPENPI_KEY=LEROBOT_FEATURE, "
                             "e.g. observation/image=observation.images.image")
        out[src] = dst
    return out


class LeRobotPeer:
    """A LeRobot checkpoint as a chunk predictor over openpi observation dicts."""

    def __init__(self, checkpoint: str | Path, image_keys: dict[str, str], state_key: tuple[str, str] | None,
                 prompt_key: str = "prompt", resize: bool = False, action_dim: int | None = 7, seed: int = 0,
                 device: str = "cpu"):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.configs.types import FeatureType
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.torch = torch
        self.path = find_checkpoint(checkpoint)
        try:
            cfg = PreTrainedConfig.from_pretrained(self.path, local_files_only=True)
        except Exception as exc:
            raise CheckpointError(f"checkpoint {self.path}: config.json does not load as a LeRobot policy config "
                                  f"({type(exc).__name__}: {exc})") from exc
        cfg.device = device
        self.cfg = cfg
        try:
            self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg, local_files_only=True)
            self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=str(self.path))
        except Exception as exc:
            raise CheckpointError(f"checkpoint {self.path}: LeRobot cannot load its {cfg.type} policy "
                                  f"({type(exc).__name__}: {exc})") from exc
        self.policy.eval()
        visual = {k: tuple(f.shape) for k, f in cfg.input_features.items() if f.type is FeatureType.VISUAL}
        state = {k: tuple(f.shape) for k, f in cfg.input_features.items() if f.type is FeatureType.STATE}
        mapped = set(image_keys.values()) | ({state_key[1]} if state_key else set())
        unmapped = sorted((set(visual) | set(state)) - mapped)
        if unmapped:
            raise CheckpointError(f"checkpoint {self.path}: the policy's input feature(s) {unmapped} have no openpi "
                                  "key mapped; pass --image-key/--state-key OPENPI_KEY=FEATURE for each")
        unknown = sorted(mapped - set(visual) - set(state))
        if unknown:
            raise CheckpointError(f"checkpoint {self.path}: mapped feature(s) {unknown} are not inputs of the policy "
                                  f"(its inputs: {sorted(visual) + sorted(state)})")
        self.image_keys = image_keys
        self.state_key = state_key
        self.prompt_key = prompt_key
        self.visual, self.state = visual, state
        self.resize, self.seed = resize, seed
        out = cfg.output_features.get("action")
        if out is None:
            raise CheckpointError(f"checkpoint {self.path}: the policy has no 'action' output feature")
        self.action_dim = int(out.shape[0])
        if action_dim is not None and self.action_dim != action_dim:
            raise CheckpointError(f"checkpoint {self.path}: the policy's actions are {self.action_dim}-D, "
                                  f"--action-dim says {action_dim}")
        self.name = f"lerobot-{cfg.type}"

    @property
    def horizon(self) -> int:
        c = self.cfg
        if c.type == "diffusion":
            return int(c.n_action_steps)
        return int(getattr(c, "chunk_size", None) or getattr(c, "n_action_steps", 1))

    def metadata(self) -> dict[str, Any]:
        return {"name": self.name, "policy_type": self.cfg.type, "action_dim": self.action_dim,
                "horizon": self.horizon, "checkpoint": str(self.path), "image_keys": dict(self.image_keys),
                "state_key": dict([self.state_key]) if self.state_key else {}, "prompt_key": self.prompt_key,
                "image_shapes": {k: list(v) for k, v in self.visual.items()}, "protocol": "openpi"}

    def _image(self, value: Any, key: str, feature: str):
        img = np.asarray(value)
        if img.dtype.kind == "f":
            img = np.clip(np.rint(255 * img), 0, 255).astype(np.uint8)
        if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
            img = np.transpose(img, (1, 2, 0))
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3 or 0 in img.shape:
            raise RequestError(f"observation key {key!r}: expected an image (H, W, 3) uint8 (or float in [0, 1]), "
                               f"got shape {img.shape} dtype {img.dtype}")
        _, h, w = self.visual[feature]
        if img.shape[:2] != (h, w):
            if not self.resize:
                raise RequestError(f"observation key {key!r}: image is {img.shape[0]}x{img.shape[1]}, the policy's "
                                   f"{feature!r} is {h}x{w} (serve with --resize to resize it)")
            from PIL import Image

            img = np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR))
        t = self.torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0
        return t.contiguous()

    def to_batch(self, obs: Any) -> dict[str, Any]:
        if not isinstance(obs, dict):
            raise RequestError(f"expected an observation dict, got {type(obs).__name__}")
        need = list(self.image_keys) + ([self.state_key[0]] if self.state_key else [])
        missing = [k for k in need if k not in obs]
        if missing:
            raise RequestError(f"observation lacks key(s) {missing} (has {sorted(map(str, obs))})")
        batch: dict[str, Any] = {feat: self._image(obs[key], key, feat) for key, feat in self.image_keys.items()}
        if self.state_key:
            key, feat = self.state_key
            s = np.asarray(obs[key])
            if s.dtype.kind not in "fiu" or s.ndim != 1 or (len(s),) != self.state[feat]:
                raise RequestError(f"observation key {key!r}: expected a state vector of shape {self.state[feat]}, "
                                   f"got shape {s.shape} dtype {s.dtype}")
            batch[feat] = self.torch.from_numpy(s.astype(np.float32))
        prompt = obs.get(self.prompt_key, "")
        batch["task"] = prompt.decode() if isinstance(prompt, bytes) else str(prompt)
        return batch

    def _seed_for(self, obs: dict) -> int | None:
        if EPISODE_KEY not in obs or STEP_KEY not in obs:
            return None
        h = hashlib.sha256(f"{self.seed}/{obs[EPISODE_KEY]}/{int(obs[STEP_KEY])}".encode()).digest()
        return int.from_bytes(h[:8], "little") & (2**63 - 1)

    def infer(self, obs: Any) -> np.ndarray:
        """(H, A) float32 unnormalised actions for one openpi observation."""
        torch = self.torch
        batch = self.to_batch(obs)
        seed = self._seed_for(obs)
        with torch.inference_mode():
            batch = self.pre(batch)
            self.policy.reset()
            if seed is not None:
                torch.manual_seed(seed)
            queues = getattr(self.policy, "_queues", None)
            if queues is not None:  # policies with an observation history (Diffusion): fill it as select_action does
                from lerobot.policies.utils import populate_queues
                from lerobot.utils.constants import OBS_IMAGES

                # as select_action: observations only (the preprocessed batch also carries action=None)
                batch = {k: v for k, v in batch.items() if k.startswith("observation.") and v is not None}
                if self.cfg.image_features:
                    batch[OBS_IMAGES] = torch.stack([batch[k] for k in self.cfg.image_features], dim=-4)
                self.policy._queues = populate_queues(queues, batch)
            chunk = self.policy.predict_action_chunk(batch)
            shape = tuple(getattr(chunk, "shape", ()))
            if len(shape) != 3 or shape[0] != 1 or shape[2] != self.action_dim:
                raise RuntimeError(f"{self.name}: predict_action_chunk returned actions of shape {shape}, "
                                   f"expected (1, H, {self.action_dim})")
            chunk = self.post(chunk)
        actions = np.asarray(chunk.detach().cpu().numpy() if hasattr(chunk, "detach") else chunk)
        if actions.ndim == 3 and actions.shape[0] == 1:
            actions = actions[0]
        if actions.ndim != 2 or actions.shape[1] != self.action_dim or actions.dtype.kind != "f":
            raise RuntimeError(f"{self.name}: predict_action_chunk returned actions of shape {actions.shape} "
                               f"dtype {actions.dtype}, expected (H, {self.action_dim}) floats")
        if not np.all(np.isfinite(actions)):
            raise RuntimeError(f"{self.name}: predict_action_chunk returned non-finite actions")
        return actions.astype(np.float32)


class Server:
    def __init__(self, peer: LeRobotPeer, host: str, port: int, max_frame_bytes: int = 64 * 2**20):
        self.peer, self.host, self.port, self.max_frame_bytes = peer, host, port, max_frame_bytes
        self._lock = threading.Lock()

    def _infer(self, obs):
        with self._lock:
            t0 = time.perf_counter()
            return self.peer.infer(obs), time.perf_counter() - t0

    async def handle(self, ws) -> None:
        from openpi_client import msgpack_numpy
        from websockets.exceptions import ConnectionClosed

        try:
            await ws.send(msgpack_numpy.packb(self.peer.metadata()))
            while True:
                raw = await ws.recv()
                t0 = time.monotonic()
                try:
                    if isinstance(raw, str):
                        raise RequestError("expected a binary msgpack frame, got text")
                    try:
                        obs = msgpack_numpy.unpackb(raw)
                    except Exception as exc:
                        raise RequestError(f"request is not openpi msgpack-numpy ({type(exc).__name__}: {exc})")
                    actions, dt = await asyncio.to_thread(self._infer, obs)
                    reply = msgpack_numpy.packb({"actions": actions, "server_timing": {
                        "infer_ms": dt * 1000.0, "total_ms": (time.monotonic() - t0) * 1000.0}})
                except Exception as exc:  # the client gets the reason; the connection and server go on
                    log.info("request failed: %s: %s", type(exc).__name__, exc)
                    reply = f"serve_lerobot: {type(exc).__name__}: {exc}"
                await ws.send(reply)
        except ConnectionClosed:
            pass

    @staticmethod
    def healthz(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def serve(self) -> None:
        from websockets.asyncio.server import serve

        async with serve(self.handle, self.host, self.port, max_size=self.max_frame_bytes, compression=None,
                         process_request=self.healthz) as server:
            port = server.sockets[0].getsockname()[1]
            print(json.dumps({"listening": f"ws://{self.host}:{port}", "metadata": self.peer.metadata()}), flush=True)
            await asyncio.Future()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="pretrained_model folder, lerobot-train output_dir or train.py --out folder")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000, help="0 picks a free port (printed on stdout)")
    p.add_argument("--image-key", action="append", metavar="OPENPI_KEY=FEATURE",
                   help="repeatable; default observation/image=observation.images.image "
                        "observation/wrist_image=observation.images.wrist_image")
    p.add_argument("--state-key", default="=".join(DEFAULT_STATE), metavar="OPENPI_KEY=FEATURE",
                   help="default observation/state=observation.state; '' for a policy without state")
    p.add_argument("--prompt-key", default="prompt")
    p.add_argument("--resize", action="store_true", help="resize images to the policy's size (PIL bilinear)")
    p.add_argument("--action-dim", type=int, default=7, help="the action size the client needs (0: any)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("-v", "--verbose", action="store_true", help="log each failed request")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    try:
        find_checkpoint(args.checkpoint)  # a bad path fails before torch and LeRobot are imported
        images = parse_map(args.image_key, "--image-key") or dict(DEFAULT_IMAGES)
        state = parse_map([args.state_key], "--state-key") if args.state_key else {}
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        torch.manual_seed(args.seed)
        with contextlib.redirect_stdout(sys.stderr):  # LeRobot prints while loading; stdout says where we listen
            peer = LeRobotPeer(args.checkpoint, images, next(iter(state.items())) if state else None,
                               args.prompt_key, resize=args.resize, action_dim=args.action_dim or None, seed=args.seed)
    except (CheckpointError, ValueError) as exc:
        print(f"serve_lerobot: error: {exc}", file=sys.stderr)
        return 2
    try:
        asyncio.run(Server(peer, args.host, args.port).serve())
    except OSError as exc:
        print(f"serve_lerobot: error: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
