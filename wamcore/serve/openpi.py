"""openpi's observation layout: one unbatched dict per call, ``{"actions": (H, A)}`` back.

The defaults are openpi's LIBERO example client: ``observation/image`` and
``observation/wrist_image`` (uint8 H x W x 3, upright), ``observation/state`` (eef pos,
axis-angle, gripper qpos: wamcore's LIBERO state, 8 values) and ``prompt``. Images are
parsed as openpi's LIBERO policy parses them: float images in [0, 1] become uint8, and
channel-first (3, H, W) becomes channel-last.

``state_indices`` picks, in order, the elements of the sender's state vector that form
the receiver's state (the server applies it to the state it receives, the client to the
state it sends); ``None`` passes the vector through.

Episodes and steps: wamcore policies draw the flow noise per (episode, step), and chunk
ensembling blends a chunk with the previous chunk of the same episode, shifted by the steps
between them. openpi observations carry neither and openpi has no reset, so the server keeps
them per connection (:class:`OpenpiSession`): an observation may add ``wamcore/episode_id`` and
``wamcore/step``; without them the episode is the connection's ``openpi/K`` (K counts the
resets, ``{"wamcore/reset": true}``, a message of its own; a new connection starts at 0) and
the step is the number of earlier calls in that episode times ``replan_steps``, the actions the
client executes per chunk (``wamcore serve --replan-steps N``; openpi's LIBERO example
executes 5). A policy that ensembles and a request whose step the server cannot know is an
error naming the fields, never a blend of the wrong actions.

Images of another size than the policy was trained on are resized as the evaluation does
(``resize_with_pad_bilinear``, the eval spec's ``image_resize``): openpi's LIBERO client sends
224 px frames to a policy that may read 64 px ones.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wamcore.protocol import ObservationBatch

EPISODE_KEY, STEP_KEY, RESET_KEY = "wamcore/episode_id", "wamcore/step", "wamcore/reset"


def _libero_images() -> dict[str, str]:
    return {"main": "observation/image", "wrist": "observation/wrist_image"}


@dataclass(frozen=True)
class OpenpiLayout:
    #: wamcore view name -> openpi observation key
    image_keys: dict[str, str] = field(default_factory=_libero_images)
    state_key: str | None = "observation/state"
    prompt_key: str = "prompt"
    state_indices: tuple[int, ...] | None = None
    #: the client sends wamcore/episode_id and wamcore/step (a wamcore server then replays the
    #: harness's noise exactly); off by default, as other servers need not accept extra keys
    send_episode_keys: bool = False

    def __post_init__(self):
        if "main" not in self.image_keys:
            raise ValueError(f"openpi layout: image_keys must map the 'main' view, got {sorted(self.image_keys)}")
        keys = list(self.image_keys.values()) + [self.prompt_key] + ([self.state_key] if self.state_key else [])
        if len(set(keys)) != len(keys):
            raise ValueError(f"openpi layout: observation keys must differ, got {keys}")

    def pick_state(self, state: np.ndarray, where: str) -> np.ndarray:
        state = np.asarray(state)
        if state.ndim != 1:
            raise ValueError(f"{where}: expected a state vector (N,), got shape {state.shape}")
        if self.state_indices is None:
            return state
        bad = [i for i in self.state_indices if not -len(state) <= i < len(state)]
        if bad:
            raise ValueError(f"{where}: state_indices {bad} out of range for a state of {len(state)} values")
        return state[list(self.state_indices)]


def parse_image(value: Any, key: str) -> np.ndarray:
    """uint8 (H, W, 3) from what openpi clients send; anything else is an error naming ``key``."""
    img = np.asarray(value)
    if img.dtype.kind == "f":
        img = (255 * img).astype(np.uint8)
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = np.transpose(img, (1, 2, 0))
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3 or 0 in img.shape:
        raise ValueError(f"observation key {key!r}: expected an image of shape (H, W, 3), uint8 (or float in [0, 1]), "
                         f"got shape {img.shape} dtype {img.dtype}")
    return np.ascontiguousarray(img)


def resize_to(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``img`` at (height, width) as the evaluation brings renders to the policy size: aspect kept,
    bilinear, padded with black (``resize_with_pad_bilinear``; the same function for a square)."""
    from wamcore.eval.libero_env import resize_with_pad

    h, w = int(hw[0]), int(hw[1])
    if img.shape[:2] == (h, w):
        return img
    side = max(h, w)
    square = resize_with_pad(img, side)
    top, left = (side - h) // 2, (side - w) // 2
    return np.ascontiguousarray(square[top:top + h, left:left + w])


def to_batch(obs: Any, layout: OpenpiLayout, default_step: int | None,
             default_episode: str = "openpi/0", image_hw: dict[str, tuple[int, int]] | None = None,
             ) -> ObservationBatch:
    """One openpi observation -> an ObservationBatch of one. ``default_step`` None: the request
    must carry ``wamcore/step``. ``image_hw``: view -> (h, w) the images are resized to."""
    if not isinstance(obs, dict):
        raise ValueError(f"expected an observation dict, got {type(obs).__name__}")
    need = list(layout.image_keys.values()) + [layout.prompt_key] + ([layout.state_key] if layout.state_key else [])
    missing = [k for k in need if k not in obs]
    if missing:
        raise ValueError(f"observation lacks key(s) {missing} (has {sorted(map(str, obs))})")
    prompt = obs[layout.prompt_key]
    if isinstance(prompt, bytes):
        prompt = prompt.decode()
    if not isinstance(prompt, str):
        raise ValueError(f"observation key {layout.prompt_key!r}: expected a string, got {type(prompt).__name__}")
    # np.stack, not img[None]: numpy gives a new length-1 axis stride 0, which takes the policy's
    # tensors down another kernel path and changes the rounding against an in-process batch of one
    hw = image_hw or {}
    images = {}
    for view, key in layout.image_keys.items():
        img = parse_image(obs[key], key)
        images[view] = np.stack([resize_to(img, hw[view]) if view in hw else img])
    if layout.state_key:
        raw = np.asarray(obs[layout.state_key])
        if raw.dtype.kind not in "fiu":
            raise ValueError(f"observation key {layout.state_key!r}: expected numbers, got dtype {raw.dtype}")
        state = layout.pick_state(raw, f"observation key {layout.state_key!r}").astype(np.float32)[None]
    else:
        state = np.zeros((1, 0), np.float32)
    episode = obs.get(EPISODE_KEY, default_episode)
    step = obs.get(STEP_KEY, default_step)
    if step is None:
        raise ValueError(f"the request has no {STEP_KEY!r} and the server does not know the control step")
    if not isinstance(episode, str) or isinstance(step, bool) or not isinstance(step, (int, np.integer)):
        raise ValueError(f"{EPISODE_KEY!r} must be a string and {STEP_KEY!r} an integer, got {episode!r}, {step!r}")
    return ObservationBatch(instructions=[prompt], images=images, state=state, episode_ids=[episode],
                            steps=np.array([int(step)]))


class OpenpiSession:
    """One connection's episodes and steps (see the module docstring).

    ``ensemble``: the policy's ``chunk_ensemble`` weight (0: chunks do not depend on the previous
    one, so an unknown step only picks the noise). ``replan_steps``: the actions the client
    executes per chunk, or None when the server was not told.
    """

    def __init__(self, layout: OpenpiLayout, ensemble: float = 0.0, replan_steps: int | None = None,
                 image_hw: dict[str, tuple[int, int]] | None = None):
        if replan_steps is not None and (not isinstance(replan_steps, int) or replan_steps < 1):
            raise ValueError(f"replan_steps: expected a positive integer, got {replan_steps!r}")
        self.layout, self.ensemble, self.replan_steps, self.image_hw = layout, ensemble, replan_steps, image_hw
        self.episode_index, self.calls = 0, 0
        self._keyed_episode: str | None = None

    @property
    def episode(self) -> str:
        return f"openpi/{self.episode_index}"

    @staticmethod
    def is_reset(obs: Any) -> bool:
        return isinstance(obs, dict) and bool(obs.get(RESET_KEY, False))

    def reset(self) -> list[str]:
        """Start the connection's next episode; the ids whose memory the policy may drop."""
        done = [self.episode] + ([self._keyed_episode] if self._keyed_episode else [])
        self.episode_index, self.calls, self._keyed_episode = self.episode_index + 1, 0, None
        return done

    def batch(self, obs: Any) -> ObservationBatch:
        keyed = isinstance(obs, dict) and STEP_KEY in obs
        if self.replan_steps is not None:
            step = self.calls * self.replan_steps
        elif self.ensemble > 0 and not keyed:
            raise ValueError(
                f"the policy blends each chunk with the previous one (expert.chunk_ensemble={self.ensemble}), "
                f"which needs the control step each chunk starts at: send {STEP_KEY!r} (and {EPISODE_KEY!r}) "
                f"with every observation, or start the server with --replan-steps N (N: the actions the client "
                f"executes per chunk), or serve with --chunk-ensemble 0")
        else:
            step = self.calls  # picks the noise only: no chunk depends on another
        out = to_batch(obs, self.layout, default_step=step, default_episode=self.episode, image_hw=self.image_hw)
        if isinstance(obs, dict) and EPISODE_KEY in obs:
            self._keyed_episode = out.episode_ids[0]
        return out

    def answered(self) -> None:
        """A chunk went back: the client executes it, so the episode's next call is a replan later
        (a failed request executes nothing and counts no step)."""
        self.calls += 1


def from_batch(obs: ObservationBatch, i: int, layout: OpenpiLayout) -> dict[str, Any]:
    """Episode ``i`` of a batch -> the openpi observation a client sends."""
    missing = [v for v in layout.image_keys if v not in obs.images]
    if missing:
        raise ValueError(f"openpi layout maps view(s) {missing}, the observation has {sorted(obs.images)}")
    out: dict[str, Any] = {key: np.ascontiguousarray(obs.images[view][i]) for view, key in layout.image_keys.items()}
    if layout.state_key:
        out[layout.state_key] = layout.pick_state(np.asarray(obs.state[i], dtype=np.float32), "observation state")
    out[layout.prompt_key] = str(obs.instructions[i])
    if layout.send_episode_keys:
        out[EPISODE_KEY], out[STEP_KEY] = str(obs.episode_ids[i]), int(obs.steps[i])
    return out


def add_layout_args(p: argparse.ArgumentParser) -> None:
    """The layout flags, shared by ``wamcore serve`` and ``wamcore eval --policy-url``."""
    g = p.add_argument_group("openpi observation layout (defaults: openpi's LIBERO example)")
    g.add_argument("--image-key", action="append", metavar="VIEW=KEY",
                   help="openpi key of a wamcore view, repeatable (default main=observation/image "
                        "wrist=observation/wrist_image)")
    g.add_argument("--state-key", default="observation/state", help="openpi key of the state ('' for none)")
    g.add_argument("--prompt-key", default="prompt", help="openpi key of the instruction")
    g.add_argument("--state-indices", help="comma-separated indices of the sender's state forming the receiver's")
    g.add_argument("--episode-keys", action="store_true",
                   help=f"client: send {EPISODE_KEY} and {STEP_KEY} (a wamcore server then draws the harness's noise)")


def layout_from_args(args: argparse.Namespace) -> OpenpiLayout:
    images = _libero_images()
    if args.image_key:
        images = {}
        for item in args.image_key:
            view, sep, key = item.partition("=")
            if not sep or not view or not key:
                raise ValueError(f"--image-key {item!r}: expected VIEW=KEY, e.g. main=observation/image")
            images[view] = key
    indices = None
    if args.state_indices:
        try:
            indices = tuple(int(x) for x in args.state_indices.split(","))
        except ValueError as exc:
            raise ValueError(f"--state-indices {args.state_indices!r}: expected comma-separated integers") from exc
    return OpenpiLayout(image_keys=images, state_key=args.state_key or None, prompt_key=args.prompt_key,
                        state_indices=indices, send_episode_keys=bool(args.episode_keys))
