"""A trained policy behind the evaluation protocol: observations in, env-space actions out.

Normalisation is applied here and only here, with the statistics saved in the checkpoint,
so a policy can never run with another dataset's statistics by accident. Noise is drawn
per (episode, step) from a seed, so the same episode replays identically.
"""

from __future__ import annotations

import copy
import hashlib
import logging
from collections import OrderedDict
from typing import Any

import numpy as np
import torch

from wamcore.adapter import CanonicalBatch
from wamcore.data.normalize import Normalizer
from wamcore.errors import CheckpointError, WamcoreError
from wamcore.policy.config import ObservationSpec, PolicyConfig
from wamcore.policy.model import WorldActionPolicy
from wamcore.protocol import ObservationBatch

logger = logging.getLogger(__name__)


def episode_noise(seed: int, episode_id: str, step: int, shape: tuple[int, ...]) -> torch.Tensor:
    digest = hashlib.sha256(f"{seed}|{episode_id}|{step}".encode()).digest()
    gen = torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))
    return torch.randn(shape, generator=gen)


class ObservationError(WamcoreError, ValueError):
    """An observation that breaks the policy's observation contract; names the view and what was expected."""


def observation_of(config: PolicyConfig, supported_views=None) -> ObservationSpec:
    """The contract saved with the policy; for a policy saved before contracts existed, the
    views of its config that the adapter reads, at any size."""
    if config.observation is not None:
        return config.observation
    a = config.action
    views = {v: k for v, k in config.views.items() if supported_views is None or v in supported_views}
    keys = [a.action_key] + ([a.state_key] if a.state_dim else [])
    return ObservationSpec.model_construct(views=views, image_hw={}, resize="none", action_key=a.action_key,
                                           action_dim=a.action_dim, state_key=a.state_key if a.state_dim else None,
                                           state_dim=a.state_dim, normalization=a.normalization,
                                           normalization_keys=keys)


class LearnedPolicy:
    """Implements :class:`wamcore.protocol.ActionChunkPolicy` for a :class:`WorldActionPolicy`."""

    #: episodes whose last chunk is kept for chunk_ensemble; the least recently used goes first, so a
    #: long-lived server whose clients never reset holds at most this many (a running episode is
    #: touched every replan, so it is never the one dropped while fewer than this many run at once)
    MAX_EPISODES = 256

    def __init__(self, policy: WorldActionPolicy, normalizer: Normalizer, device: str | torch.device = "cpu",
                 seed: int = 0, fast: bool = True, source: str = "", weights: str = "",
                 max_episodes: int = MAX_EPISODES):
        if not isinstance(max_episodes, int) or max_episodes < 1:
            raise ValueError(f"max_episodes: expected a positive integer, got {max_episodes!r}")
        self.policy = policy.to(device).eval()
        self.normalizer = normalizer
        self.device = torch.device(device)
        self.seed, self.fast, self.source, self.weights = seed, fast, source, weights
        self.max_episodes = max_episodes
        #: episode id -> (step its last chunk began at, that chunk as returned), for chunk_ensemble
        self._last: OrderedDict[str, tuple[int, np.ndarray]] = OrderedDict()
        self._digest: str | None = None
        self.observation = observation_of(policy.config, policy.adapter.supported_views)
        obs = self.observation
        missing = [k for k in obs.normalization_keys if k not in normalizer.stats]
        if missing:
            raise CheckpointError(f"{source or 'policy'}: normalisation statistics lack {missing}")
        if normalizer.mode != obs.normalization:
            raise CheckpointError(f"{source or 'policy'}: the statistics are for {normalizer.mode!r} normalisation, "
                                  f"the policy was trained with observation.normalization={obs.normalization!r}")

    @property
    def config(self) -> PolicyConfig:
        return self.policy.config

    def metadata(self) -> dict[str, Any]:
        a = self.config.action
        return {"name": self.config.name, "action_dim": a.action_dim, "horizon": a.horizon,
                "state_dim": a.state_dim, "control_rate_hz": a.control_rate_hz, "views": sorted(self.observation.views),
                "image_hw": {v: list(hw) for v, hw in self.observation.image_hw.items()},
                "backbone": self.config.backbone.adapter, "normalization": self.normalizer.mode,
                "inference": {f: getattr(self.config.expert, f) for f in INFERENCE_FIELDS},
                "source": self.source, "weights": self.weights, "weights_digest": self.weights_digest()}

    def weights_digest(self) -> str:
        """sha256 over every tensor's name, dtype, shape and bytes (computed once): which weights
        answer, so a results folder can refuse to mix two policies behind one server URL."""
        if self._digest is None:
            h = hashlib.sha256()
            for name, t in sorted(self.policy.state_dict().items()):
                t = t.detach().cpu().contiguous()
                h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
                h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
            self._digest = "sha256:" + h.hexdigest()
        return self._digest

    def session(self) -> "LearnedPolicy":
        """The same weights with their own episode memory: a server gives each connection one, so
        two clients (or two harnesses reusing episode ids) never blend into each other's chunks."""
        other = copy.copy(self)
        other._last = OrderedDict()
        return other

    def reset(self, episode_ids: list[str]) -> None:
        """Forget these episodes' last chunks (kept only when expert.chunk_ensemble > 0; without
        it each chunk depends on the observation and (episode, step) noise only)."""
        for e in episode_ids:
            self._last.pop(e, None)

    def ensemble(self, episode_ids: list[str], steps, chunks: np.ndarray) -> np.ndarray:
        """Blend each new chunk with the part of the episode's previous chunk that covers the
        same steps (expert.chunk_ensemble = w): out[k] = (1 - w) new[k] + w previous[s - s0 + k]."""
        w = self.config.expert.chunk_ensemble
        if w == 0:
            return chunks
        out = chunks.copy()
        for i, (e, s) in enumerate(zip(episode_ids, steps)):
            s = int(s)
            prev = self._last.get(e)
            if prev is not None and 0 < s - prev[0] < len(prev[1]):
                old = prev[1][s - prev[0]:]
                n = min(len(old), len(out[i]))
                out[i, :n] = (1.0 - w) * out[i, :n] + w * old[:n]
            self._last[e] = (s, out[i].copy())
            self._last.move_to_end(e)
            while len(self._last) > self.max_episodes:
                self._last.popitem(last=False)
        return out

    def canonical(self, obs: ObservationBatch) -> CanonicalBatch:
        """Exactly the views training fed, at the size it fed them (the observation contract);
        views it did not see are not passed on."""
        contract = self.observation
        missing = sorted(set(contract.views) - set(obs.images))
        if missing:
            raise ObservationError(f"{self.source or 'policy'}: the observation lacks the view(s) {missing}; the "
                                   f"policy was trained on {sorted(contract.views)} and reads exactly those "
                                   f"(got {sorted(obs.images)})")
        images = {}
        for v in contract.views:
            x = np.asarray(obs.images[v])
            want = contract.image_hw.get(v)
            if want is not None and (x.ndim != 4 or tuple(x.shape[1:3]) != tuple(want)):
                raise ObservationError(f"{self.source or 'policy'}: observation images[{v!r}] have shape "
                                       f"{list(x.shape)}, the policy was trained on (B, {want[0]}, {want[1]}, 3) "
                                       f"images (observation.image_hw); feed them at that size (the eval "
                                       f"spec's policy_image_size)")
            images[v] = torch.from_numpy(np.ascontiguousarray(x)).to(self.device)
        return CanonicalBatch(list(obs.instructions), images)

    def predict(self, obs: ObservationBatch) -> np.ndarray:
        a = self.config.action
        state = None
        if a.state_dim:
            s = np.asarray(obs.state, dtype=np.float32)
            if s.shape != (obs.batch_size, a.state_dim):
                raise ValueError(f"observation state has shape {s.shape}, the policy reads ({obs.batch_size}, {a.state_dim})")
            state = torch.from_numpy(np.asarray(self.normalizer.normalize(a.state_key, s), dtype=np.float32)).to(self.device)
        noise = torch.stack([episode_noise(self.seed, eid, int(st), (a.horizon, a.action_dim))
                             for eid, st in zip(obs.episode_ids, obs.steps)]).to(self.device)
        actions = self.policy.predict(self.canonical(obs), state, noise=noise, fast=self.fast)
        out = self.normalizer.unnormalize(a.action_key, actions.float().cpu().numpy())
        return self.ensemble(list(obs.episode_ids), obs.steps, np.asarray(out, dtype=np.float32))


#: expert fields that change only how chunks are sampled, not what was trained
INFERENCE_FIELDS = ("sample_temperature", "chunk_ensemble", "num_integration_steps", "guidance_scale")


def with_inference(config: PolicyConfig, inference: dict[str, float]) -> PolicyConfig:
    """``config`` with these inference-only expert fields replaced (validated; others are an error)."""
    from wamcore.action.spec import FlowExpertSpec

    bad = sorted(set(inference) - set(INFERENCE_FIELDS))
    if bad:
        raise ValueError(f"inference fields {bad}: only {list(INFERENCE_FIELDS)} change at inference")
    expert = FlowExpertSpec.model_validate({**config.expert.model_dump(), **inference})
    # validated as a whole: a guidance scale needs a policy trained with instruction dropout
    return PolicyConfig.model_validate({**config.model_dump(mode="json"), "expert": expert.model_dump(mode="json")})


#: moved to wamcore.export.loader (they read training checkpoints and deploy exports, layers above
#: this one); the old names still import, with a warning
_MOVED = ("load_policy", "load_training_policy")


def __getattr__(name: str):
    if name in _MOVED:
        import warnings

        from wamcore.deprecation import WamcoreDeprecationWarning
        from wamcore.export import loader

        warnings.warn(f"wamcore.policy.runtime.{name} is deprecated, it is now wamcore.export.loader.{name}",
                      WamcoreDeprecationWarning, stacklevel=2)
        return getattr(loader, name)
    raise AttributeError(f"module 'wamcore.policy.runtime' has no attribute {name!r}")
