"""Stage 1 (latent world model) and stage 2 (policy): what each trains, on what data."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from wamcore.action import flow
from wamcore.adapter import MAIN_VIEW, CanonicalBatch
from wamcore.data.lerobot import DatasetError, LeRobotDataset, camera_hw
from wamcore.data.normalize import Normalizer, check_stats_match, compute_stats
from wamcore.data.windows import ChunkWindowDataset, DecodedFrames, FramePairDataset, WindowConfig
from wamcore.policy.config import ConfigError, ObservationSpec, PolicyConfig
from wamcore.policy.model import Stage2Batch, WorldActionPolicy, blank_instructions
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
        # Delta s is divided by this in the state term (its spread over the training pairs,
        # set by the runner; saved with the checkpoint)
        self.register_buffer("delta_state_scale", torch.ones(max(policy.world.state_dim, 1)))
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
        self._run, self._val_eps = run, val_eps
        if model.world.state_head is not None and run.policy.world.state_delta_scale == "train_std":
            model.delta_state_scale.copy_(delta_state_scale(ds, run.policy.action.state_key, train_eps,
                                                            run.data.delta))
        return model

    def health(self, model: Stage1Model, step: int, spec: TrainSpec):
        """(report, line, error or None) of this checkpoint; None when the check is off."""
        from wamcore.world.health import collapse_message, collapse_reasons, stage1_line

        if not health_wanted(spec, self._val_eps, "stage1"):
            return None
        train_ds, val_ds = self._datasets
        report = stage1_health(model, train_ds, val_ds, step, spec.health)
        h = spec.health
        reasons = collapse_reasons(report, h.min_active_dims, h.max_true_over_shuffled,
                                   h.max_true_over_shuffled_same_episode, h.min_probe_r2)
        report["collapsed"] = bool(reasons)
        report["allow_collapsed_latent"] = spec.health.allow_collapsed_latent
        error = None
        if reasons:
            from wamcore.world.health import CollapsedLatentError

            error = CollapsedLatentError(collapse_message(report, reasons, f"{spec.output_dir} step {step}"))
        return report, stage1_line(report), error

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
            delta = batch["delta_state"].to(dev) / model.delta_state_scale
            mask = torch.ones_like(delta, dtype=torch.bool)
            pred_ds = model.world.state_head(s_t, z)
        parts = stage1_loss(pred, h_f, pred_ds, delta, mask, post.mu, post.logvar, model.world.spec)
        # logged under what they compute (the future term is SmoothL1, not an MSE)
        return {"loss": parts["total"], "future_smooth_l1": parts["future"], "state_mse": parts["state"],
                "kl": parts["kl"]}

    def normalization(self, model: Stage1Model) -> dict | None:
        return model.normalizer.to_json() if model.normalizer is not None else None


def delta_state_scale(ds: LeRobotDataset, state_key: str, episodes: list[int], delta: int) -> torch.Tensor:
    """Per-dimension standard deviation of s_{t+Delta} - s_t over the training pairs (floored
    so a constant dimension is not blown up)."""
    import numpy as np

    states = ds.column(state_key)
    deltas = []
    for e in episodes:
        lo, hi = ds.episode_range(e)
        if hi - lo > delta:
            deltas.append(states[lo + delta:hi] - states[lo:hi - delta])
    if not deltas:
        return torch.ones(states.shape[1])
    std = torch.from_numpy(np.concatenate(deltas).astype(np.float64).std(0))
    return std.clamp_min(max(float(std.max()) * 1e-3, 1e-8)).float()


def health_wanted(spec: TrainSpec, val_eps: list[int], kind: str) -> bool:
    """Whether this stage's health report runs; asked for without held-out episodes is an error."""
    check = spec.health.check
    if check is False:
        return False
    if not val_eps:
        if check:
            raise ConfigError(f"{kind}.health.check is true but data.val_episodes is 0: the health report is "
                              "computed on held-out episodes; set data.val_episodes >= 1")
        if not getattr(health_wanted, f"_warned_{kind}", False):
            import logging

            logging.getLogger(__name__).warning(
                "%s: no held-out episodes (data.val_episodes = 0), so the latent's health is not checked", kind)
            setattr(health_wanted, f"_warned_{kind}", True)
        return False
    return True


def _even(n: int, k: int) -> list[int]:
    """k indices spread evenly over range(n) (all of them when k >= n)."""
    if k >= n:
        return list(range(n))
    return sorted({int(i * n / k) for i in range(k)})


@torch.no_grad()
def _stage1_pass(model: "Stage1Model", ds, idx: list[int], batch_size: int = 64):
    from wamcore.data.windows import collate

    out: dict[str, list] = {k: [] for k in ("mu", "logvar", "h_t", "h_f", "state", "delta", "actions", "ep", "fr")}
    for lo in range(0, len(idx), batch_size):
        samples = [ds[i] for i in idx[lo:lo + batch_size]]
        if "actions" not in samples[0]:
            raise ValueError("stage-1 health: the samples carry no actions (the probe needs the action chunk)")
        batch = collate(samples)
        h_t, h_f, post, _, _ = model.posterior_and_prediction(batch, None)
        out["mu"].append(post.mu.float().cpu())
        out["logvar"].append(post.logvar.float().cpu())
        out["h_t"].append(h_t.float().cpu())
        out["h_f"].append(h_f.float().cpu())
        out["state"].append(batch["state"].float())
        out["delta"].append(batch["delta_state"].float())
        out["actions"].append(batch["actions"].float())
        out["ep"].extend(int(e) for e in batch["episode_index"])
        out["fr"].extend(int(f) for f in batch["frame_index"])
    return {k: (torch.cat(v) if k not in ("ep", "fr") else v) for k, v in out.items()}


@torch.no_grad()
def stage1_health(model: "Stage1Model", train_ds, val_ds, step: int, health) -> dict:
    """The stage-1 health report (wamcore.world.health.stage1_report) of ``model``."""
    from wamcore.world.health import HealthError, probe_r2, shuffled_partner, stage1_report

    if val_ds is None or len(val_ds) == 0:
        raise HealthError("stage-1 health needs held-out pairs (data.val_episodes >= 1)")
    dev = model.encoder.mean.device
    val = _stage1_pass(model, val_ds, _even(len(val_ds), health.max_pairs))
    tr = _stage1_pass(model, train_ds, _even(len(train_ds), health.probe_pairs))
    world = model.world
    decode = lambda h, z: world.decoder(h.to(dev), z.to(dev)).float().cpu()  # noqa: E731
    gap = 4 * int(val_ds[0]["delta"])
    partner = shuffled_partner(val["ep"], val["fr"], min_gap=gap)
    same = shuffled_partner(val["ep"], val["fr"], min_gap=gap, same_episode=True)
    probe = probe_r2(tr["mu"], tr["actions"], val["mu"], val["actions"])
    state = None
    if world.state_head is not None:
        scale = model.delta_state_scale.cpu()
        target = val["delta"] / scale
        pred = world.state_head(val["state"].to(dev), val["mu"].to(dev)).float().cpu()
        err, zero = float((pred - target).pow(2).mean()), float(target.pow(2).mean())
        state = {"mse": err, "zero_change_mse": zero, "ratio": err / zero if zero > 0 else float("nan"),
                 "units": "Delta s / its training-pair std per dimension"}
    return stage1_report(mu=val["mu"], logvar=val["logvar"], h_t=val["h_t"], h_future=val["h_f"], decode=decode,
                         partner=partner, probe=probe, state=state, step=step, episodes=val["ep"],
                         partner_same_episode=same, frames=val["fr"])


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
        spec = getattr(policy.config, field)
        mine = spec.model_dump(mode="json")
        try:  # through the spec, so a field added since the checkpoint was written reads as its default
            theirs = type(spec).model_validate(src.get(field, {})).model_dump(mode="json")
        except ValueError as e:
            raise CheckpointError(f"{ckpt.path / 'config.json'}: policy.{field} is not a valid {type(spec).__name__}: {e}") from e
        if theirs != mine:
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise CheckpointError(f"{ckpt.path / 'config.json'}: policy.{field} differs from this config in {diff}")
    tensors = ckpt.weights()
    load_into(policy.world, tensors, ckpt.path / "model.safetensors", prefix="world.")
    enc = {k: v for k, v in tensors.items() if k.startswith("encoder.")}
    own = policy.encoder.state_dict()
    for k, v in own.items():
        if not torch.equal(enc.get("encoder." + k, torch.empty(0)), v):
            raise CheckpointError(f"{ckpt.path / 'model.safetensors'}: frozen encoder weight {'encoder.' + k!r} differs "
                                  "from this policy's vision encoder")


def world_digest(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over the world model's tensors (``world.*``: teacher, decoder, state head), by
    name, dtype, shape and bytes: which D a frozen-decoder run (``stage2.world_from``) reads."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(k for k in tensors if k.startswith("world.")):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "sha256:" + h.hexdigest()


#: what a world model's feature space and latent are made of: a frozen D must match each
FROZEN_WORLD_FIELDS = ("world.latent_dim", "world.feature_dim", "world.num_tokens", "vision")


def load_frozen_world(policy: WorldActionPolicy, source, delta: int) -> None:
    """Load ``source`` (stage2.world_from) into ``policy.world`` and freeze it. Refused, naming the
    field: a checkpoint without a world model, another digest, another latent size, feature space
    (DINOv3 preset and input size, checked down to the encoder's weights) or Δ."""
    where = "stage2.world_from"
    ckpt = open_checkpoint(source.checkpoint)
    if ckpt.kind not in ("stage1", "stage2"):
        raise CheckpointError(f"{where}.checkpoint {source.checkpoint}: a {ckpt.kind} checkpoint; expected a stage-1 "
                              "or stage-2 one (a deploy export keeps no teacher)")
    tensors = ckpt.weights()
    got = world_digest(tensors)
    if got != source.digest:
        raise CheckpointError(f"{where}.digest: {source.checkpoint} holds the world model {got}, the config names "
                              f"{source.digest}")
    src = ckpt.policy_config
    for field in FROZEN_WORLD_FIELDS:
        top, _, sub = field.partition(".")
        spec = getattr(policy.config, top)
        try:  # through the spec, so a field added since the checkpoint was written reads as its default
            their_spec = type(spec).model_validate(src.get(top, {}))
        except ValueError as e:
            raise CheckpointError(f"{where}: {ckpt.path / 'config.json'}: policy.{top} is not a valid "
                                  f"{type(spec).__name__}: {e}") from e
        a, b = (getattr(spec, sub), getattr(their_spec, sub)) if sub else (spec.model_dump(mode="json"),
                                                                           their_spec.model_dump(mode="json"))
        if a != b:
            raise CheckpointError(f"{where}: policy.{field} is {a!r} here, the frozen world model of "
                                  f"{source.checkpoint} was trained with {b!r}")
    their_delta = (ckpt.meta.get("data") or {}).get("delta")
    if their_delta is not None and int(their_delta) != int(delta):
        raise CheckpointError(f"{where}: data.delta is {delta} here, the frozen world model of {source.checkpoint} "
                              f"predicts h_(t+{their_delta})")
    own = policy.encoder.state_dict()
    for k, v in own.items():
        if not torch.equal(tensors.get("encoder." + k, torch.empty(0)), v):
            raise CheckpointError(f"{where}: encoder weight {'encoder.' + k!r} of {source.checkpoint} differs from "
                                  "this policy's vision encoder: the decoder was trained in another feature space")
    load_into(policy.world, {k: v for k, v in tensors.items() if k.startswith("world.")},
              ckpt.path / "model.safetensors", prefix="world.")
    if world_digest({f"world.{k}": v for k, v in policy.world.state_dict().items()}) != source.digest:
        raise CheckpointError(f"{where}: the loaded world model does not reproduce {source.digest}")


def shift_images(images: torch.Tensor, offsets: torch.Tensor, pad: int) -> torch.Tensor:
    """Each (H, W, 3) uint8 image padded by ``pad`` pixels (edge replicated) and cropped back at
    its (dy, dx) offset in [0, 2 pad]: the content moves by (pad - dy, pad - dx) pixels."""
    x = images.permute(0, 3, 1, 2).float()
    h, w = x.shape[-2:]
    x = torch.nn.functional.pad(x, (pad, pad, pad, pad), mode="replicate")
    out = torch.stack([x[i, :, int(dy):int(dy) + h, int(dx):int(dx) + w] for i, (dy, dx) in enumerate(offsets)])
    return out.permute(0, 2, 3, 1).round().clamp(0, 255).to(images.dtype)


def jitter_images(images: torch.Tensor, factors: torch.Tensor) -> torch.Tensor:
    """Brightness then contrast (around each image's mean) scaled per sample by factors (B, 2)."""
    x = images.float() * factors[:, 0].view(-1, 1, 1, 1).to(images.device)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * factors[:, 1].view(-1, 1, 1, 1).to(images.device) + mean
    return x.round().clamp(0, 255).to(images.dtype)


def augment_batch(s2: Stage2Batch, aug, shift_u: torch.Tensor, jitter_u: torch.Tensor) -> Stage2Batch:
    """The training-time augmentation of ``stage2.augment``, from uniform draws (B, 2) each: every
    view gets the sample's shift and colour factors, the main view's future frame too (so the
    subgoal target moves with the input)."""
    from dataclasses import replace

    images = dict(s2.obs.images)
    future = s2.future_image
    if aug.random_shift:
        offsets = (shift_u * (2 * aug.random_shift + 1)).floor().long().clamp_max(2 * aug.random_shift)
        images = {v: shift_images(x, offsets, aug.random_shift) for v, x in images.items()}
        future = shift_images(future, offsets, aug.random_shift)
    if aug.color_jitter:
        factors = 1.0 + aug.color_jitter * (2.0 * jitter_u - 1.0)
        images = {v: jitter_images(x, factors) for v, x in images.items()}
        future = jitter_images(future, factors)
    return replace(s2, obs=replace(s2.obs, images=images), future_image=future)


@torch.no_grad()
def fit_visual_statistics(policy: WorldActionPolicy, dataset, max_samples: int = 512, batch_size: int = 64) -> None:
    """``expert.visual_standardize``'s statistics from evenly spaced samples of ``dataset``: the
    visual tokens as the expert reads them, with the main view's h_t in the h_hat slot (h_hat
    predicts a main-view frame; the subgoal ablation's zeros stay zeros)."""
    from wamcore.data.windows import collate

    idx = _even(len(dataset), max_samples)
    total = total_sq = None
    for lo in range(0, len(idx), batch_size):
        images = collate([dataset[i] for i in idx[lo : lo + batch_size]])["images"]
        h_t = policy.encoder(images[MAIN_VIEW])
        extra = [policy.encoder(images[v]) for v in policy.config.expert_views]
        v = policy.expert_visual(h_t, h_t, extra).double()
        total = v.sum(0) if total is None else total + v.sum(0)
        total_sq = v.pow(2).sum(0) if total_sq is None else total_sq + v.pow(2).sum(0)
    mean = total / len(idx)
    std = (total_sq / len(idx) - mean.pow(2)).clamp_min(0).sqrt()
    policy.expert.set_visual_statistics(mean.float(), std.float())


class Stage2Runner:
    kind = "stage2"

    def __init__(self):
        self._datasets: tuple[Any, Any] | None = None
        self._augment = None
        self._instructions = None
        self.param_counts: dict | None = None
        self.observation: ObservationSpec | None = None

    def build(self, run: RunConfig, spec: TrainSpec) -> nn.Module:
        if not spec.init_from and not spec.allow_random_teacher and spec.world_from is None:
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
        if spec.augment.random_shift:
            small = min(min(hw) for hw in self.observation.image_hw.values())
            if 2 * spec.augment.random_shift >= small:
                raise ConfigError(f"stage2.augment.random_shift={spec.augment.random_shift}: a shift must be below "
                                  f"half the smallest image side ({small} px, data.image_size / the cameras)")
        if spec.init_from:
            load_stage1_world(policy, spec.init_from)
        if spec.world_from is not None:
            load_frozen_world(policy, spec.world_from, run.data.delta)
        self.param_counts = policy.apply_freeze()
        if spec.world_from is not None:  # a freeze rule may reopen what the group closed: refused before step 1
            open_ = [n for n, p in policy.world.decoder.named_parameters() if p.requires_grad]
            if open_:
                raise ConfigError(f"stage2.world_from: the frozen decoder D would be updated (policy.freeze leaves "
                                  f"{['world.decoder.' + n for n in open_[:3]]}{' ...' if len(open_) > 3 else ''} "
                                  "trainable); freeze it")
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
        self._val_eps = val_eps
        self._augment = spec.augment
        self._instructions = spec.instructions
        if spec.instructions.enabled:  # every recorded instruction must read as the pattern says
            unread = sorted(t for t in {ds.episode_task(e) for e in train_eps} if spec.instructions.fields(t) is None)
            if unread:
                raise ConfigError(f"stage2.instructions.pattern {spec.instructions.pattern!r} does not read the "
                                  f"recorded instruction(s) {unread[:3]}")
        if run.policy.expert.visual_standardize:  # a resume then loads the saved statistics over these
            fit_visual_statistics(policy, self._datasets[0])
        return policy

    def health(self, model: WorldActionPolicy, step: int, spec: TrainSpec):
        """(report, line, None): the stage-2 health report; stage 2 never stops on it."""
        from wamcore.world.health import stage2_line

        if not health_wanted(spec, self._val_eps, "stage2"):
            return None
        report = stage2_health(model, self._datasets[1], step, spec.health)
        return report, stage2_line(report), None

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
        aug = self._augment
        e = model.config.expert
        n = model.config.loss.num_noise_samples
        b = s2.actions.shape[0]
        a0 = noise.normal(n, e.horizon, e.action_dim).reshape(b * n, e.horizon, e.action_dim)
        times = flow.sample_time(noise.global_batch * n, e.noise_at, e.time_sampling, e.time_beta_alpha,
                                 e.time_beta_beta, generator=noise.gen)
        t = times.view(noise.global_batch, n)[noise.rank * b : (noise.rank + 1) * b].reshape(-1).to(dev)
        if aug is not None and aug.enabled:  # drawn after the flow noise: runs without it are unchanged
            s2 = augment_batch(s2, aug, noise.uniform(2), noise.uniform(2))
        variation = self._instructions
        if variation is not None and variation.enabled:  # drawn after the augmentation: runs without it unchanged
            pick, which = noise.uniform(1)[:, 0], noise.uniform(1)[:, 0]
            k = len(variation.templates)
            s2.obs = CanonicalBatch(
                [variation.rephrase(t, min(int(w * k), k - 1)) if p < variation.probability else t
                 for t, p, w in zip(s2.obs.instructions, pick.tolist(), which.tolist())],
                s2.obs.images, s2.obs.view_mask)
        drop = model.config.loss.instruction_dropout
        if drop > 0:  # drawn last, so runs without it are unchanged
            s2.obs = blank_instructions(s2.obs, noise.uniform(1)[:, 0] < drop)
        # divide by the global number of valid futures (per rank), so DDP's mean is the global batch's
        count = s2.future_valid.sum().to(torch.float64)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(count)
            count = count / torch.distributed.get_world_size()
        return model.stage2_losses(s2, noise=a0, time=t, valid_count=count.float())

    def normalization(self, model: WorldActionPolicy) -> dict | None:
        return model.normalizer.to_json()


def future_batches(val_ds, idx: list[int], batch_size: int, device, max_pairs: int):
    """(collated batch, Stage2Batch, keep) for the windows ``idx`` of ``val_ds`` in batches, until
    ``max_pairs`` windows whose future frame is valid (``keep``) have been given; batches with
    none are passed over."""
    from wamcore.data.windows import collate

    given = 0
    for lo in range(0, len(idx), batch_size):
        if given >= max_pairs:
            return
        batch = collate([val_ds[i] for i in idx[lo:lo + batch_size]])
        s2 = Stage2Batch.from_collated(batch, device)
        keep = s2.future_valid.cpu()
        if bool(keep.any()):
            given += int(keep.sum())
            yield batch, s2, keep


@torch.no_grad()
def stage2_health(policy: WorldActionPolicy, val_ds, step: int, health, batch_size: int = 32) -> dict:
    """The stage-2 health report (wamcore.world.health.stage2_report) on held-out windows whose
    future frame is valid: the mapper's z_hat against the frozen teacher's z*, and the subgoal."""
    from wamcore.world.health import HealthError, shuffled_partner, stage2_report

    if val_ds is None or len(val_ds) == 0:
        raise HealthError("stage-2 health needs held-out windows (data.val_episodes >= 1)")
    idx = _even(len(val_ds), 4 * health.max_pairs)
    dev = next(policy.expert.parameters()).device
    acc: dict[str, list] = {k: [] for k in ("z_hat", "z_star", "h_t", "h_f")}
    eps, frs = [], []
    was = policy.training
    policy.eval()
    try:
        for batch, s2, keep in future_batches(val_ds, idx, batch_size, dev, health.max_pairs):
            out = policy.adapter(s2.obs)
            z_hat = policy.mapper(out.latent_action_states.float())
            h_t = policy.encoder(s2.obs.images[MAIN_VIEW])
            h_f = policy.encoder(s2.future_image)
            z_star = policy.world.teacher(h_t, h_f).mu
            for k, v in (("z_hat", z_hat), ("z_star", z_star), ("h_t", h_t), ("h_f", h_f)):
                acc[k].append(v.float().cpu()[keep])
            eps.extend(int(e) for e, k in zip(batch["episode_index"], keep) if k)
            frs.extend(int(f) for f, k in zip(batch["frame_index"], keep) if k)
    finally:
        policy.train(was)
    if not acc["z_hat"]:
        raise HealthError("stage-2 health: no held-out window has a valid future frame (episodes shorter than Delta)")
    t = {k: torch.cat(v)[: health.max_pairs] for k, v in acc.items()}
    eps, frs = eps[: len(t["z_hat"])], frs[: len(t["z_hat"])]
    decode = lambda h, z: policy.world.decoder(h.to(dev), z.to(dev)).float().cpu()  # noqa: E731
    partner = shuffled_partner(eps, frs, min_gap=4 * int(val_ds.config.delta))
    return stage2_report(z_hat=t["z_hat"], z_star=t["z_star"], h_t=t["h_t"], h_future=t["h_f"], decode=decode,
                         partner=partner, step=step, episodes=eps)


def checkpoint_runner(path: str | Path, dataset: str | Path | None = None, val_episodes: int | None = None,
                      weights: str = "auto"):
    """(runner, model, spec, checkpoint, weights) of a saved stage-1 or stage-2 checkpoint, built
    from its own config on ``dataset`` (default: the one it was trained on) split as
    ``val_episodes`` (default: as in training), with ``weights`` loaded (``auto``: the moving
    average where the run kept one, as evaluation, export and serving load it; ``raw``; ``ema``)."""
    from wamcore.train.config import RunConfig

    ckpt = open_checkpoint(path)
    kind = ckpt.kind
    which = ckpt.resolve_weights(weights)  # a bad name or a missing average fails before any work
    data = dict(ckpt.meta["data"])
    if dataset is not None:
        data["dataset"] = str(dataset)
    if val_episodes is not None:
        data["val_episodes"] = int(val_episodes)
    if int(data.get("val_episodes", 0)) < 1:
        raise ConfigError(f"{ckpt.path / 'config.json'}: data.val_episodes is {data.get('val_episodes', 0)}: the report "
                          "is computed on held-out episodes; give --val-episodes N (N >= 1)")
    policy = {k: v for k, v in ckpt.meta["policy"].items() if k != "observation"}
    # a saved config never runs remote code (as every checkpoint and export load; with_supplied_weights)
    policy["backbone"] = {**policy["backbone"], "trust_remote_code": False}
    train_spec = {**ckpt.meta["train"], "init_from": None, "allow_random_teacher": True, "world_from": None,
                  "health": {**ckpt.meta["train"].get("health", {}), "check": True}}
    run = RunConfig.model_validate({"policy": policy, "data": data, kind: train_spec})
    runner = Stage1Runner() if kind == "stage1" else Stage2Runner()
    spec = run.stage(kind)
    model = runner.build(run, spec)
    load_into(model, ckpt.weights(which), ckpt.weights_file(which))
    model.eval()
    return runner, model, spec, ckpt, which


def checkpoint_health(path: str | Path, dataset: str | Path | None = None, val_episodes: int | None = None,
                      weights: str = "auto") -> dict:
    """The health report of a saved stage-1 or stage-2 checkpoint, on the held-out episodes of
    ``dataset`` (default: the one it was trained on) split as ``val_episodes`` (default: as in
    training); the report's ``weights`` says which weights (:func:`checkpoint_runner`)."""
    runner, model, spec, ckpt, which = checkpoint_runner(path, dataset, val_episodes, weights)
    report, line, _ = runner.health(model, ckpt.step, spec)
    if which == "ema":
        line += " (ema weights)"
    return {"kind": ckpt.kind, "checkpoint": str(ckpt.path), "line": line, **report, "weights": which}
