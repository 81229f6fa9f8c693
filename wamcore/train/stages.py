"""Stage 1 (latent world model) and stage 2 (policy): what each trains, on what data."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from wamcore.action import flow
from wamcore.adapter import MAIN_VIEW
from wamcore.data.lerobot import DatasetError, LeRobotDataset, camera_hw
from wamcore.data.normalize import Normalizer, check_stats_match, compute_stats
from wamcore.data.windows import ChunkWindowDataset, DecodedFrames, FramePairDataset, WindowConfig
from wamcore.policy.config import ConfigError, ObservationSpec, PolicyConfig
from wamcore.policy.model import Stage2Batch, WorldActionPolicy
from wamcore.specs import SpecError
from wamcore.train.checkpoint import CheckpointError, load_into, open_checkpoint
from wamcore.train.config import DataSpec, RunConfig, TrainSpec
from wamcore.train.loop import StepNoise
from wamcore.vision.cache import FeatureCache, dataset_fingerprint, feature_key
from wamcore.vision.encoder import FrozenDINOv3, encoder_fingerprint
from wamcore.world.model import LatentWorldModel, stage1_loss


def open_dataset(run: RunConfig) -> LeRobotDataset:
    return LeRobotDataset(run.data.dataset)


def check_data_fits(policy: PolicyConfig, ds: LeRobotDataset) -> None:
    """A config whose horizon, dimensions or rate contradict the data is an error naming both."""
    info = Path(ds.root) / "meta" / "info.json"
    a = policy.action
    wanted = [(a.action_key, a.action_dim, "action.action_dim")]
    if a.state_dim:
        wanted.append((a.state_key, a.state_dim, "action.state_dim"))
    for key, want, field in wanted:
        if key not in ds.features:
            raise DatasetError(f"{info}: the dataset has no feature {key!r} (needed for {field}={want})")
        shape = tuple(ds.features[key]["shape"])
        if shape != (want,):
            raise DatasetError(f"{info}: features.{key}.shape is {list(shape)} but the policy config has {field}={want}")
    if abs(float(ds.fps) - a.control_rate_hz) > 1e-6:
        raise DatasetError(f"{info}: fps is {ds.fps} but the policy config has action.control_rate_hz={a.control_rate_hz}")
    main = policy.views[MAIN_VIEW]
    if main not in ds.camera_keys:
        raise DatasetError(f"{info}: camera {main!r} (policy views.main) is not in the dataset {ds.camera_keys}")


def observation_contract(policy: PolicyConfig, data: DataSpec, ds: LeRobotDataset,
                         views: dict[str, str] | None = None) -> ObservationSpec:
    """What a run feeds the policy (``views``: all of ``policy.views`` by default). Every view
    must be a camera of the dataset: else an error naming what is missing. (The statistics of
    the normalised features are computed over the training episodes: :func:`dataset_normalizer`.)"""
    info = Path(ds.root) / "meta" / "info.json"
    views = dict(policy.views if views is None else views)
    missing = {v: k for v, k in views.items() if k not in ds.camera_keys}
    if missing:
        raise DatasetError(f"{info}: the dataset lacks the camera(s) {sorted(missing.values())} of policy "
                           + ", ".join(f"views.{v}" for v in sorted(missing))
                           + f" (it has {ds.camera_keys}); record them or remove the view(s) from policy.views")
    a = policy.action
    keys = [a.action_key] + ([a.state_key] if a.state_dim else [])
    size = data.image_size
    hw = {v: (size, size) if size else camera_hw(k, ds.features[k], str(info)) for v, k in views.items()}
    return ObservationSpec(views=views, image_hw=hw, resize="bilinear_square" if size else "none",
                           action_key=a.action_key, action_dim=a.action_dim,
                           state_key=a.state_key if a.state_dim else None, state_dim=a.state_dim,
                           normalization=a.normalization, normalization_keys=keys)


def frame_source(run: RunConfig, ds: LeRobotDataset, keys) -> DecodedFrames | None:
    """The decoded-frame cache of ``data.frame_cache`` for these cameras, or None (decode per sample)."""
    if not run.data.frame_cache:
        return None
    return DecodedFrames(ds, sorted(set(keys)), run.data.frame_cache, run.data.image_size)


def split_episodes(ds: LeRobotDataset, val: int) -> tuple[list[int], list[int]]:
    n = ds.num_episodes
    if val >= n:
        raise SpecError(f"data.val_episodes={val} leaves no training episode (the dataset has {n})")
    ids = list(range(n))
    return ids[: n - val], ids[n - val:]


def dataset_normalizer(policy: PolicyConfig, ds: LeRobotDataset, episodes: list[int]) -> Normalizer:
    """Action (and state) statistics over ``episodes`` (the training split: held-out episodes
    stay out of what the policy is normalised by), recorded with the normaliser."""
    keys = [policy.action.action_key] + ([policy.action.state_key] if policy.action.state_dim else [])
    stats = compute_stats(ds, keys, episodes)
    check_stats_match(stats, ds.features)
    return Normalizer(policy.action.normalization, stats, episodes=episodes)


# --------------------------------------------------------------------------- stage 1


class Stage1Model(nn.Module):
    """Frozen DINOv3 + the latent world model (teacher, decoder, state head)."""

    def __init__(self, policy: PolicyConfig):
        super().__init__()
        self.encoder = FrozenDINOv3(policy.vision)
        if (self.encoder.num_tokens, self.encoder.feature_dim) != (policy.world.num_tokens, policy.world.feature_dim):
            raise SpecError(f"the vision encoder gives {self.encoder.num_tokens} tokens of {self.encoder.feature_dim}, "
                            f"world.num_tokens={policy.world.num_tokens}, world.feature_dim={policy.world.feature_dim}")
        self.world = LatentWorldModel(policy.world)
        self.normalizer: Normalizer | None = None
        self.cache: FeatureCache | None = None

    def features(self, images: torch.Tensor, episodes: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        if self.cache is None:
            return self.encoder(images)
        out = []
        for img, ep, fr in zip(images, episodes.tolist(), frames.tolist()):
            hit = self.cache.get(ep, [fr])
            if hit is None:
                hit = self.encoder(img[None])
                self.cache.put(ep, [fr], hit)
            out.append(hit.to(img.device))
        return torch.cat(out)

    def posterior_and_prediction(self, batch: dict, eps: torch.Tensor | None):
        dev = self.encoder.mean.device
        ep, fr = batch["episode_index"], batch["frame_index"]
        h_t = self.features(batch["images"][MAIN_VIEW].to(dev), ep, fr)
        h_f = self.features(batch["future_images"][MAIN_VIEW].to(dev), ep, fr + batch["delta"])
        post = self.world.teacher(h_t, h_f)
        z = post.mu if eps is None else post.mu + torch.exp(0.5 * post.logvar) * eps
        return h_t, h_f, post, z, self.world.decoder(h_t, z)


class Stage1Runner:
    kind = "stage1"

    def __init__(self):
        self._datasets: tuple[Any, Any] | None = None
        self.observation: ObservationSpec | None = None

    def build(self, run: RunConfig, spec: TrainSpec) -> nn.Module:
        model = Stage1Model(run.policy)
        ds = open_dataset(run)
        check_data_fits(run.policy, ds)
        views = {MAIN_VIEW: run.policy.views[MAIN_VIEW]}
        frames = frame_source(run, ds, views.values())
        self.observation = observation_contract(run.policy, run.data, ds, views)
        model.normalizer = dataset_normalizer(run.policy, ds, split_episodes(ds, run.data.val_episodes)[0])
        if run.data.feature_cache:
            # every input of the features is in the key: encoder, size and resize, camera, data
            key = feature_key(encoder_fingerprint(model.encoder), image_size=run.data.image_size,
                              resize="bilinear_square" if run.data.image_size else "none",
                              camera=views[MAIN_VIEW], dataset=dataset_fingerprint(ds.root))
            model.cache = FeatureCache(run.data.feature_cache, dataset_id=str(Path(run.data.dataset).resolve()),
                                       fingerprint=key)
        train_eps, val_eps = split_episodes(ds, run.data.val_episodes)
        make = lambda eps: FramePairDataset(ds, run.data.delta, views=views, image_size=run.data.image_size,  # noqa: E731
                                            action_key=run.policy.action.action_key,
                                            state_key=run.policy.action.state_key, episodes=eps, frames=frames)
        self._datasets = (_WithDelta(make(train_eps), run.data.delta),
                          _WithDelta(make(val_eps), run.data.delta) if val_eps else None)
        return model

    def datasets(self, run: RunConfig):
        assert self._datasets is not None, "build() first"
        return self._datasets

    def optimizer_groups(self, model: Stage1Model, spec: TrainSpec) -> list[dict]:
        params = [p for p in model.world.parameters() if p.requires_grad]
        return [{"name": "world", "params": params, "lr": spec.optim.lr_world}]

    def losses(self, model: Stage1Model, batch: dict, noise: StepNoise) -> dict[str, torch.Tensor]:
        eps = noise.normal(model.world.spec.latent_dim)
        _, h_f, post, z, pred = model.posterior_and_prediction(batch, eps)
        dev = pred.device
        pred_ds = delta = mask = None
        if model.world.state_head is not None:
            s_t = batch["state"].to(dev)
            delta = batch["delta_state"].to(dev)
            mask = torch.ones_like(delta, dtype=torch.bool)
            pred_ds = model.world.state_head(s_t, z)
        parts = stage1_loss(pred, h_f, pred_ds, delta, mask, post.mu, post.logvar, model.world.spec)
        return {"loss": parts["total"], "future": parts["future"], "state": parts["state"], "kl": parts["kl"]}

    def normalization(self, model: Stage1Model) -> dict | None:
        return model.normalizer.to_json() if model.normalizer is not None else None


class _WithDelta(torch.utils.data.Dataset):
    """Adds Delta to each stage-1 sample (the cache key of the future frame)."""

    def __init__(self, inner: FramePairDataset, delta: int):
        self.inner, self.delta = inner, delta

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, i: int) -> dict:
        return {**self.inner[i], "delta": self.delta}


# --------------------------------------------------------------------------- stage 2


def load_stage1_world(policy: WorldActionPolicy, path: str | Path) -> None:
    """Start the policy's world model (and check its encoder) from a stage-1 checkpoint."""
    ckpt = open_checkpoint(path, kind="stage1")
    src = ckpt.policy_config
    for field in ("vision", "world"):
        mine = getattr(policy.config, field).model_dump(mode="json")
        if src.get(field) != mine:
            diff = sorted(k for k in set(mine) | set(src.get(field, {})) if mine.get(k) != src.get(field, {}).get(k))
            raise CheckpointError(f"{ckpt.path / 'config.json'}: policy.{field} differs from this config in {diff}")
    tensors = ckpt.weights()
    load_into(policy.world, tensors, ckpt.path / "model.safetensors", prefix="world.")
    enc = {k: v for k, v in tensors.items() if k.startswith("encoder.")}
    own = policy.encoder.state_dict()
    for k, v in own.items():
        if not torch.equal(enc.get("encoder." + k, torch.empty(0)), v):
            raise CheckpointError(f"{ckpt.path / 'model.safetensors'}: frozen encoder weight {'encoder.' + k!r} differs "
                                  "from this policy's vision encoder")


class Stage2Runner:
    kind = "stage2"

    def __init__(self):
        self._datasets: tuple[Any, Any] | None = None
        self.param_counts: dict | None = None
        self.observation: ObservationSpec | None = None

    def build(self, run: RunConfig, spec: TrainSpec) -> nn.Module:
        if not spec.init_from and not spec.allow_random_teacher:
            raise ConfigError("stage2.init_from is not set: stage 2 distils against the stage-1 teacher, so give "
                              "the stage-1 checkpoint folder there (or set stage2.allow_random_teacher: true to "
                              "train against a randomly initialised frozen teacher on purpose)")
        ds = open_dataset(run)
        check_data_fits(run.policy, ds)
        self.observation = observation_contract(run.policy, run.data, ds)
        policy = WorldActionPolicy(run.policy)
        unread = sorted(set(self.observation.views) - set(policy.adapter.supported_views))
        if unread:
            raise SpecError(f"policy.views has {unread}, which adapter {run.policy.backbone.adapter!r} does not "
                            f"read (it reads {list(policy.adapter.supported_views)})")
        if spec.init_from:
            load_stage1_world(policy, spec.init_from)
        self.param_counts = policy.apply_freeze()
        policy.normalizer = dataset_normalizer(run.policy, ds, split_episodes(ds, run.data.val_episodes)[0])
        views = dict(self.observation.views)
        a = run.policy.action
        window = WindowConfig(horizon=a.horizon, delta=run.data.delta, views=views, image_size=run.data.image_size,
                              action_key=a.action_key, state_key=a.state_key, normalize_state=a.state_dim > 0)
        train_eps, val_eps = split_episodes(ds, run.data.val_episodes)
        frames = frame_source(run, ds, views.values())
        make = lambda eps: ChunkWindowDataset(ds, window, normalizer=policy.normalizer, episodes=eps,  # noqa: E731
                                              frames=frames)
        self._datasets = (make(train_eps), make(val_eps) if val_eps else None)
        return policy

    def datasets(self, run: RunConfig):
        assert self._datasets is not None, "build() first"
        return self._datasets

    def optimizer_groups(self, model: WorldActionPolicy, spec: TrainSpec) -> list[dict]:
        o = spec.optim
        lrs = {"adapter": o.lr_backbone, "expert": o.lr_expert, "world": o.lr_world, "mapper": o.lr_mapper}
        groups: dict[str, list] = {k: [] for k in lrs}
        for name, p in model.named_parameters():
            if p.requires_grad:
                top = name.split(".", 1)[0]
                if top not in groups:
                    raise SpecError(f"trainable parameter {name!r} belongs to no optimiser group")
                groups[top].append(p)
        return [{"name": k, "params": v, "lr": lrs[k]} for k, v in groups.items() if v]

    def losses(self, model: WorldActionPolicy, batch: dict, noise: StepNoise) -> dict[str, torch.Tensor]:
        dev = next(model.expert.parameters()).device
        s2 = Stage2Batch.from_collated(batch, dev)
        e = model.config.expert
        n = model.config.loss.num_noise_samples
        b = s2.actions.shape[0]
        a0 = noise.normal(n, e.horizon, e.action_dim).reshape(b * n, e.horizon, e.action_dim)
        times = flow.sample_time(noise.global_batch * n, e.noise_at, e.time_sampling, e.time_beta_alpha,
                                 e.time_beta_beta, generator=noise.gen)
        t = times.view(noise.global_batch, n)[noise.rank * b : (noise.rank + 1) * b].reshape(-1).to(dev)
        # divide by the global number of valid futures (per rank), so DDP's mean is the global batch's
        count = s2.future_valid.sum().to(torch.float64)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(count)
            count = count / torch.distributed.get_world_size()
        return model.stage2_losses(s2, noise=a0, time=t, valid_count=count.float())

    def normalization(self, model: WorldActionPolicy) -> dict | None:
        return model.normalizer.to_json()
