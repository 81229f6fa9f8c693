"""The training loop shared by both stages: DDP, AdamW groups, clipping, checkpoints, resume.

Every random draw of a step comes from generators seeded by (seed, step), drawn for the
whole global batch and sliced per rank. So a resumed run repeats exactly what an
uninterrupted one does, and N ranks see the same noise as one process on the same batch.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm.auto import tqdm

from wamcore.data.windows import StartOversampled, collate
from wamcore.io import append_jsonl, atomic_write_json, atomic_write_text, library_versions
from wamcore.policy.config import RENAMED_LOSS_KEYS, ConfigError
from wamcore.train import distributed as D
from wamcore.train.checkpoint import (EMA_FILE, EMA_MASTERS_FILE, IMPLIED_BY_ABSENCE, load_into, load_optimizer,
                                      open_checkpoint, save_checkpoint)
from wamcore.train.config import RunConfig, TrainSpec
from wamcore.train.ema import WeightAverage
from wamcore.train.precision import MasterWeights
from wamcore.train.tracking import RESUME_FREE_FIELDS, open_tracker

logger = logging.getLogger(__name__)

_STEP_DIR = re.compile(r"^step-(\d{8})$")


class StepNoise:
    """Per-step randomness for the global batch; each rank takes its own rows."""

    def __init__(self, seed: int, step: int, global_batch: int, rank: int, local_batch: int, device: torch.device):
        self.gen = torch.Generator(device="cpu").manual_seed((seed * 1_000_003 + step) % (2**63))
        self.global_batch, self.rank, self.local_batch, self.device = global_batch, rank, local_batch, device

    def _rows(self, full: torch.Tensor) -> torch.Tensor:
        lo = self.rank * self.local_batch
        return full[lo : lo + self.local_batch].to(self.device)

    def normal(self, *shape: int) -> torch.Tensor:
        return self._rows(torch.randn((self.global_batch, *shape), generator=self.gen))

    def uniform(self, *shape: int) -> torch.Tensor:
        return self._rows(torch.rand((self.global_batch, *shape), generator=self.gen))


class StageRunner(Protocol):
    kind: str

    def build(self, run: RunConfig, spec: TrainSpec) -> nn.Module: ...

    def datasets(self, run: RunConfig) -> tuple[Any, Any]: ...

    def optimizer_groups(self, model: nn.Module, spec: TrainSpec) -> list[dict]: ...

    def losses(self, model: nn.Module, batch: dict, noise: StepNoise) -> dict[str, torch.Tensor]: ...

    def normalization(self, model: nn.Module) -> dict | None: ...


class _LossModule(nn.Module):
    """What DDP wraps: forward = the stage's losses, so gradient hooks fire on backward."""

    def __init__(self, model: nn.Module, runner: StageRunner):
        super().__init__()
        self.model = model
        self._runner = runner

    def forward(self, batch: dict, noise: StepNoise) -> dict[str, torch.Tensor]:
        return self._runner.losses(self.model, batch, noise)


def batch_indices(step: int, dataset_len: int, global_batch: int, seed: int) -> list[int]:
    """The global batch of ``step``: consecutive slices of per-epoch permutations."""
    out: list[int] = []
    start = step * global_batch
    while len(out) < global_batch:
        epoch, pos = divmod(start + len(out), dataset_len)
        perm = torch.randperm(dataset_len, generator=torch.Generator().manual_seed(seed * 7919 + epoch))
        take = min(global_batch - len(out), dataset_len - pos)
        out.extend(perm[pos : pos + take].tolist())
    return out


def step_batches(dataset, steps: range, spec: TrainSpec, rank: int, local_batch: int, num_workers: int = 0):
    """This rank's collated batch of each step in ``steps``, in order: loaded in the main process,
    or ahead of the loop by ``num_workers`` DataLoader processes (the same batches either way)."""
    def local(step: int) -> list[int]:
        idx = batch_indices(step, len(dataset), spec.batch_size, spec.seed)
        return idx[rank * local_batch : (rank + 1) * local_batch]

    if num_workers == 0:
        return (collate([dataset[j] for j in local(s)]) for s in steps)
    class Sampler:
        def __iter__(self):
            return (local(s) for s in steps)

        def __len__(self) -> int:
            return len(steps)

    # spawned, not forked: a fork copies locks other threads hold (a server, a logger, an
    # import) and can deadlock the worker; spawning costs a few seconds once per run
    return iter(torch.utils.data.DataLoader(dataset, batch_sampler=Sampler(), collate_fn=collate,
                                            num_workers=num_workers, prefetch_factor=4,
                                            multiprocessing_context="spawn"))


def learning_rate_factor(step: int, spec: TrainSpec) -> float:
    o = spec.optim
    if o.warmup_steps and step < o.warmup_steps:
        return (step + 1) / o.warmup_steps
    if o.schedule == "cosine":
        span = max(spec.steps - o.warmup_steps, 1)
        return 0.5 * (1 + math.cos(math.pi * min(step - o.warmup_steps, span) / span))
    return 1.0


def checkpoints(run_dir: Path) -> list[Path]:
    root = run_dir / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and _STEP_DIR.match(p.name))


def _truncate_metrics(path: Path, upto_step: int) -> None:
    """Drop log lines of steps after the checkpoint we resume from (they are redone), and a
    last line cut short by a crash. The log is replaced atomically: an interruption here
    leaves the old log whole."""
    if not path.is_file():
        return
    lines = path.read_text(encoding="utf-8").splitlines()
    keep = []
    for i, ln in enumerate(lines):
        if not ln.strip():
            continue
        try:
            row = json.loads(ln)
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:  # an append the crash cut short; its step is redone
                continue
            raise ValueError(f"{path}: line {i + 1} is not JSON ({exc})") from exc
        if row.get("step", 0) <= upto_step:
            keep.append(ln)
    atomic_write_text(path, "".join(ln + "\n" for ln in keep))


#: fields that do not change what a run computes: they may differ on resume
RESUME_FREE = {"train.log_every", "train.checkpoint_every", "train.keep_checkpoints", "train.allow_config_change",
               "data.num_workers", "data.frame_cache"}  # none of these changes what is trained
RESUME_FREE |= {f"train.health.{k}" for k in ("check", "max_pairs", "probe_pairs", "min_active_dims",
                                              "max_true_over_shuffled", "max_true_over_shuffled_same_episode",
                                              "min_probe_r2", "allow_collapsed_latent")}
RESUME_FREE |= RESUME_FREE_FIELDS  # experiment tracking (wamcore.train.tracking)


#: dotted old name -> new name of renamed fields, as saved in older checkpoints
RENAMED_FIELDS = {f"policy.loss.{old}": f"policy.loss.{new}" for old, new in RENAMED_LOSS_KEYS.items()}


#: dotted field -> the value a checkpoint saved before the field existed was trained with; the
#: table is the checkpoint reader's, which applies it to every saved config it opens
ADDED_FIELDS = IMPLIED_BY_ABSENCE


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def run_fingerprint(configs: dict) -> str:
    """SHA-256 of what a checkpoint was trained with (policy with its observation contract,
    data, this stage's train spec), without the fields in RESUME_FREE."""
    flat = {k: v for k, v in _flatten(configs).items() if k not in RESUME_FREE}
    return hashlib.sha256(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()


def config_changes(saved: dict, current: dict) -> dict[str, list]:
    """Dotted field -> [saved value, current value] for every field that differs (a field
    saved under its old name compares under its new one)."""
    a, b = _flatten(saved), _flatten(current)
    a = {RENAMED_FIELDS.get(k, k): v for k, v in a.items()}
    a = {**{k: v for k, v in ADDED_FIELDS.items() if k in b}, **a}
    return {k: [a.get(k), b.get(k)] for k in sorted(set(a) | set(b)) if k not in RESUME_FREE and a.get(k) != b.get(k)}


@dataclass
class TrainResult:
    run_dir: Path
    final_checkpoint: Path
    last_metrics: dict
    model: nn.Module


def train(run: RunConfig, runner: StageRunner, *, stop_after: int | None = None, progress: bool = True,
          on_step: Callable[[int, dict], None] | None = None, allow_config_change: bool = False) -> TrainResult:
    """Train ``runner``'s stage to ``spec.steps`` (resuming from the newest checkpoint in the
    run folder). ``stop_after`` ends the process early after that many steps of this call
    (0: none), as an interruption would, having checkpointed only on the regular schedule.

    Resuming with a config that differs from the checkpoint's is an error naming the fields,
    unless ``allow_config_change`` (or the stage's ``allow_config_change``) is set; the
    change is then appended to ``config_changes.jsonl`` in the run folder."""
    if stop_after is not None and stop_after < 0:
        raise ValueError(f"stop_after={stop_after}: expected a number of steps >= 0")
    spec = run.stage(runner.kind)
    info = D.init_distributed(spec.device)
    if spec.batch_size % info.world_size:
        raise ValueError(f"{runner.kind}.batch_size={spec.batch_size} is not divisible by the "
                         f"{info.world_size} ranks")
    local_batch = spec.batch_size // info.world_size
    run_dir = Path(spec.output_dir)
    if info.device.type == "cpu":
        from wamcore.train.allocator import keep_freed_memory

        keep_freed_memory()  # speed only: a CPU step stops page-faulting its buffers in
    torch.manual_seed(spec.seed)
    model = runner.build(run, spec).to(info.device)
    train_ds, _ = runner.datasets(run)
    if spec.sampling.enabled:
        train_ds = StartOversampled(train_ds, spec.sampling.start_frames, spec.sampling.start_weight,
                                    spec.sampling.at_gripper_changes, field=f"{runner.kind}.sampling",
                                    episode_repeats=spec.sampling.episode_repeats)
    configs = _configs(run, runner, spec)
    groups = runner.optimizer_groups(model, spec)
    names = {id(p): n for n, p in model.named_parameters()}
    index_names = {}
    i = 0
    for g in groups:
        for p in g["params"]:
            index_names[i] = names[id(p)]
            i += 1

    start = 0
    changes: dict[str, list] = {}
    existing = checkpoints(run_dir)
    if existing:
        ckpt = open_checkpoint(existing[-1], kind=runner.kind)
        saved = {k: ckpt.meta.get(k) for k in configs}
        if saved["dataset"] is None:  # saved before checkpoints recorded the dataset: unknown, not a change
            logger.warning("%s records no dataset fingerprint; cannot tell whether %s changed since",
                           ckpt.path / "config.json", run.data.dataset)
            saved["dataset"] = configs["dataset"]
        changes = config_changes(saved, configs)
        # the statistics the run normalises with now, against those it was trained with so far
        norm_saved, norm_now = ckpt.normalization(), runner.normalization(model)
        if norm_saved is not None and norm_now is not None and norm_saved != norm_now:
            digest = lambda d: hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()  # noqa: E731
            changes["normalization.sha256"] = [digest(norm_saved), digest(norm_now)]
        if changes and not (allow_config_change or spec.allow_config_change):
            listed = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in ((k, *v) for k, v in list(changes.items())[:8]))
            more = f" (and {len(changes) - 8} more)" if len(changes) > 8 else ""
            raise ConfigError(f"{ckpt.path / 'config.json'}: cannot resume, this run config differs from the one "
                              f"the checkpoint was trained with in {listed}{more}. Resume with the same config, "
                              f"use another {runner.kind}.output_dir, or allow the change explicitly "
                              f"({runner.kind}.allow_config_change: true, or --allow-config-change)")
        if changes:
            logger.warning("resuming with a changed config (allowed): %s",
                           "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in changes.items()))
        load_into(model, ckpt.weights(), existing[-1] / "model.safetensors")
        start = ckpt.step
        logger.info("%s: resuming from %s (step %d of %d)", runner.kind, existing[-1], start, spec.steps)
    # bf16 / fp16 trainable parameters are stepped through fp32 masters (made after loading)
    masters = MasterWeights(groups, names)
    opt = torch.optim.AdamW(masters.groups, betas=spec.optim.betas, eps=spec.optim.eps,
                            weight_decay=spec.optim.weight_decay)
    for g in opt.param_groups:
        g["base_lr"] = g["lr"]
    trainable = [p for g in masters.groups for p in g["params"]]
    if existing:
        # the saved state brings the saved hyper-parameters; this config's (lr, betas, eps,
        # weight decay: the same unless a change was allowed) replace them
        fresh = [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]
        saved_masters = load_optimizer(opt, existing[-1], index_names)
        for g, hyper in zip(opt.param_groups, fresh):
            g.update(hyper)
        masters.load(saved_masters, str(existing[-1] / "optimizer.safetensors"))
    ema = None
    if spec.ema.enabled:
        params = {names[id(p)]: p for g in groups for p in g["params"]}
        ema = WeightAverage(params, spec.ema.decay, spec.ema.warmup, sources=masters.by_name)
        if existing:
            side = existing[-1] / EMA_MASTERS_FILE
            if (existing[-1] / EMA_FILE).is_file():
                ema.load(existing[-1] / EMA_FILE, side if side.is_file() else None)
            else:  # the average was switched on at this resume (an allowed config change)
                logger.warning("%s: no %s; the moving average starts from the weights at step %d",
                               existing[-1], EMA_FILE, start)
    if info.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if changes:  # allowed explicitly: recorded with the run
            record = {"step": start, "checkpoint": str(existing[-1]), "changed": changes,
                      "fingerprint": run_fingerprint(configs), "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            append_jsonl(run_dir / "config_changes.jsonl", record)
        atomic_write_json(run_dir / "run_config.json", run.model_dump(mode="json"))
        atomic_write_json(run_dir / "versions.json", library_versions())
        _truncate_metrics(run_dir / "metrics.jsonl", start)
    D.barrier(info)
    tracker = open_tracker(spec, run_dir, runner.kind, start, run.model_dump(mode="json"),
                           configs["policy"].get("observation"), is_main=info.is_main)

    wrapped: nn.Module = _LossModule(model, runner)
    if info.enabled:
        wrapped = DistributedDataParallel(wrapped, device_ids=[info.device.index] if info.device.type == "cuda" else None)
    use_bf16 = spec.autocast == "bf16" or (spec.autocast == "auto" and info.device.type == "cuda")
    metrics_path = run_dir / "metrics.jsonl"
    bar = tqdm(total=spec.steps, initial=start, desc=f"{runner.kind}", disable=not (progress and info.is_main),
               dynamic_ncols=True)
    last: dict = {}
    done_here = 0
    model.train()
    t0 = time.perf_counter()
    batches = step_batches(train_ds, range(start, spec.steps), spec, info.rank, local_batch, run.data.num_workers)
    for step, batch in zip(range(start, spec.steps), batches):
        if stop_after is not None and done_here >= stop_after:
            break
        noise = StepNoise(spec.seed, step, spec.batch_size, info.rank, local_batch, info.device)
        factor = learning_rate_factor(step, spec)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * factor
        with torch.autocast(device_type=info.device.type, dtype=torch.bfloat16, enabled=use_bf16):
            losses = wrapped(batch, noise)
        losses["loss"].backward()
        masters.grads_to_masters()
        grad_norm = torch.nn.utils.clip_grad_norm_(trainable, spec.optim.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        masters.masters_to_model()
        if ema is not None:
            ema.update(step)
        done = step + 1
        row = {k: D.mean_across_ranks(float(v.detach()), info) for k, v in losses.items()}
        row.update(step=done, grad_norm=float(grad_norm), lr=opt.param_groups[0]["lr"],
                   seconds=round(time.perf_counter() - t0, 3))
        last = row
        if info.is_main:
            if done % spec.log_every == 0 or done == spec.steps or done == start + 1:
                append_jsonl(metrics_path, row)
                tracker.log(row)
            bar.update(1)
            bar.set_postfix(loss=f"{row['loss']:.4f}")
        if on_step is not None:
            on_step(done, row)
        if done % spec.checkpoint_every == 0 or done == spec.steps:
            collapsed = None
            if info.is_main:
                _save(configs, runner, model, opt, index_names, done, run_dir, spec, masters, ema)
                collapsed = _health(runner, model, done, run_dir, spec, ema)
            D.barrier(info)
            if collapsed is not None:
                bar.close()
                tracker.close(done)
                D.shutdown(info)
                raise collapsed
        done_here += 1
    bar.close()
    tracker.close(start + done_here)
    if done_here == 0 and start == spec.steps and info.is_main:
        # a finished run resumed: its verdict stands again (a collapsed stage 1 is not passed on)
        collapsed = _health(runner, model, start, run_dir, spec, ema)
        if collapsed is not None:
            D.shutdown(info)
            raise collapsed
    final = checkpoints(run_dir)
    if info.is_main and final:
        logger.info("%s: at step %d of %d; newest checkpoint %s", runner.kind, start + done_here, spec.steps, final[-1])
    D.shutdown(info)
    return TrainResult(run_dir, final[-1] if final else run_dir, last, model)


def _health(runner: StageRunner, model: nn.Module, step: int, run_dir: Path, spec: TrainSpec,
            ema: WeightAverage | None = None) -> Exception | None:
    """Write the stage's health report of this checkpoint (``<kind>_health.json``, and a line in
    ``<kind>_health.jsonl``) and print it; returns the error that ends a collapsed stage 1.

    The report is of the weights that evaluation, export and serving take by default (the
    moving average where the run keeps one: ``weights: auto``), and says which. A report that
    cannot be computed (too few held-out pairs) is a warning at an intermediate checkpoint;
    only at the end of stage 1, where the verdict is given, is it an error."""
    from contextlib import nullcontext

    from wamcore.world.health import HealthError

    report_fn = getattr(runner, "health", None)
    if report_fn is None:
        return None
    was_training = model.training
    model.eval()
    try:
        with ema.swapped_in() if ema is not None else nullcontext():
            result = report_fn(model, step, spec)
    except HealthError as exc:
        where = f"{run_dir} step {step}: the {runner.kind} health report cannot be computed: {exc}"
        if step == spec.steps and runner.kind == "stage1":
            return HealthError(f"{where}; stage 1 ends with a verdict on its latent, so give it more held-out "
                               f"pairs (data.val_episodes, stage1.health.max_pairs) or set "
                               f"stage1.health.check: false")
        logger.warning("%s (no report for this checkpoint)", where)
        return None
    finally:
        model.train(was_training)
    if result is None:
        return None
    report, line, error = result
    report["weights"] = "ema" if ema is not None else "raw"
    if ema is not None:
        line += " (ema weights)"
    atomic_write_json(run_dir / f"{runner.kind}_health.json", report)
    _truncate_metrics(run_dir / f"{runner.kind}_health.jsonl", step - 1)
    append_jsonl(run_dir / f"{runner.kind}_health.jsonl", report)
    logger.info("%s", line)
    if error is not None and step == spec.steps:
        if spec.health.allow_collapsed_latent:
            logger.warning("%s (kept: %s.health.allow_collapsed_latent is true)", error, runner.kind)
            return None
        return error
    return None


def _configs(run: RunConfig, runner: StageRunner, spec: TrainSpec) -> dict:
    """What a checkpoint records: the policy with the observation contract the runner fixed
    from the data, the data spec, the dataset's contents (its fingerprint: a re-recorded
    dataset at the same path is a change) and this stage's train spec."""
    from wamcore.vision.cache import dataset_fingerprint

    policy = run.policy
    observation = getattr(runner, "observation", None)
    if observation is not None:
        policy = policy.model_copy(update={"observation": observation})
        policy._check_observation(observation)
    return {"policy": policy.model_dump(mode="json"), "data": run.data.model_dump(mode="json"),
            "dataset": {"fingerprint": dataset_fingerprint(run.data.dataset)},
            "train": spec.model_dump(mode="json")}


def _save(configs: dict, runner: StageRunner, model: nn.Module, opt, names, step: int, run_dir: Path,
          spec: TrainSpec, masters: MasterWeights, ema: WeightAverage | None = None) -> Path:
    path = run_dir / "checkpoints" / f"step-{step:08d}"
    ema_state = ema_masters = None
    if ema is not None:
        with ema.swapped_in():
            ema_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        ema_masters = {n: a for n, a in ema.average.items() if ema.params[n].dtype != torch.float32}
    save_checkpoint(path, kind=runner.kind, step=step, model=model, configs=configs,
                    normalization=runner.normalization(model), optimizer=opt, param_names=names,
                    extra={"run_fingerprint": run_fingerprint(configs)}, masters=masters.by_name,
                    ema_state=ema_state, ema_masters=ema_masters)
    logger.debug("%s: saved %s", runner.kind, path)
    for old in checkpoints(run_dir)[: -spec.keep_checkpoints]:
        logger.debug("%s: removing %s (keep_checkpoints=%d)", runner.kind, old, spec.keep_checkpoints)
        shutil.rmtree(old, ignore_errors=True)
    return path
