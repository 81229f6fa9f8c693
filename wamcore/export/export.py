"""``export_checkpoint``: a stage-2 checkpoint -> a deploy export folder.

The retained tensors are copied byte for byte from the checkpoint file (not from the live
model), once each. Before the folder is renamed into place it is loaded with the production
loader and every probe is replayed; the actions must equal the source policy's bitwise.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from safetensors.torch import save_file
from torch import nn

from wamcore.data.normalize import Normalizer
from wamcore.export.accounting import count_table
from wamcore.export.manifest import (
    CONFIG_FILE, FORMAT, FORMAT_VERSION, MANIFEST_FILE, MODEL_FILE, NORM_FILE, ExportError, Manifest,
    architecture_sha256, bitwise_equal, dtype_name, file_sha256, tensor_sha256,
)
from wamcore.export.reachability import (
    ALIAS, RETAINED, TRAINING_ONLY, Classification, ReachabilityTrace, _under, classify, probe_inputs,
    trace_reachability,
)
from wamcore.io import atomic_folder, atomic_write_json, library_versions
from wamcore.policy.config import PolicyConfig
from wamcore.train.checkpoint import CheckpointError, load_into, open_checkpoint

logger = logging.getLogger(__name__)

SourceBuilder = Callable[[PolicyConfig], nn.Module]


@dataclass
class SourcePolicy:
    path: Path
    step: int
    config: PolicyConfig
    policy: nn.Module
    tensors: dict[str, torch.Tensor]  # the checkpoint file's tensors, as stored
    normalizer: Normalizer
    normalization: dict
    weights: str = "raw"  # which of the checkpoint's files: raw (model.safetensors) or ema

    @property
    def weights_path(self) -> Path:
        from wamcore.train.checkpoint import EMA_FILE, MODEL_FILE

        return self.path / (EMA_FILE if self.weights == "ema" else MODEL_FILE)


def load_source(checkpoint: str | Path, device: str | torch.device = "cpu",
                build: SourceBuilder | None = None, weights: str = "auto",
                trust_remote_code: bool = False) -> SourcePolicy:
    """The training policy from a stage-2 checkpoint, loaded strictly, plus its tensors as
    stored: ``weights`` ``auto`` (the moving average where the run kept one), ``raw`` or ``ema``.
    The backbone is built with ``trust_remote_code`` off unless ``trust_remote_code``."""
    from wamcore.policy.model import WorldActionPolicy

    from wamcore.policy.config import with_supplied_weights

    ckpt = open_checkpoint(checkpoint, kind="stage2")
    config = PolicyConfig.from_dict(ckpt.policy_config, source=str(ckpt.path / "config.json"))
    # built without pretrained weights (the checkpoint supplies every tensor); the export records ``config``
    policy = (build or WorldActionPolicy)(with_supplied_weights(config, trust_remote_code=trust_remote_code))
    which = ckpt.resolve_weights(weights)
    tensors = ckpt.weights(which)
    load_into(policy, tensors, ckpt.weights_file(which))
    norm = ckpt.normalization()
    if norm is None:
        raise CheckpointError(f"{ckpt.path / 'normalization.json'}: missing (an export needs the statistics)")
    normalizer = Normalizer.from_json(norm, source=str(ckpt.path / "normalization.json"))
    policy.normalizer = normalizer
    return SourcePolicy(ckpt.path, ckpt.step, config, policy.to(device).eval(), tensors, normalizer, norm, which)


@dataclass
class ExportResult:
    path: Path
    trace: ReachabilityTrace
    classification: Classification
    counts: dict
    weights: str = "raw"

    def summary(self) -> dict:
        return {"path": str(self.path), **{k: v for k, v in self.counts.items() if k != "groups"}}


def inference_keys(classification: Classification) -> list[str]:
    """Keys of the inference build: retained keys and aliases outside the pruned modules."""
    return [k for k, c in classification.classes.items()
            if c == RETAINED or (c == ALIAS and not any(_under(k, p) for p in classification.pruned_modules))]


def export_checkpoint(checkpoint: str | Path, out: str | Path, *, device: str | torch.device = "cpu",
                      overwrite: bool = False, seed: int = 0, build_source: SourceBuilder | None = None,
                      build_inference: Callable | None = None, weights: str = "auto",
                      trust_remote_code: bool = False) -> ExportResult:
    out = Path(out)
    if out.exists() and not overwrite:  # before the (slow) trace
        raise FileExistsError(f"{out}: already exists (refusing to overwrite)")
    src = load_source(checkpoint, device=device, build=build_source, weights=weights,
                      trust_remote_code=trust_remote_code)
    probes = probe_inputs(src.policy, seed=seed, device=device)
    logger.info("tracing what inference reaches in %s", src.path)
    trace = trace_reachability(src.policy, probes)
    cls = classify(src.policy, trace)
    missing = sorted(set(src.tensors) - set(cls.classes))
    if missing:  # load_into is strict, so this means the live state dict lost a key
        raise ExportError(f"{src.weights_path}: keys {missing[:5]} are not in the policy's state dict")
    for k, twin in cls.twins.items():
        if not bitwise_equal(src.tensors[k], src.tensors[twin]):
            raise ExportError(f"{src.weights_path}: key {k!r} is an alias of {twin!r} in the policy "
                              "but the stored copies differ; refusing to drop it")
    retained = {k: src.tensors[k].contiguous() for k, c in cls.classes.items() if c == RETAINED}
    arch = architecture_sha256({k: src.tensors[k] for k in inference_keys(cls)})
    with atomic_folder(out, overwrite=overwrite) as tmp:
        save_file(retained, str(tmp / MODEL_FILE), metadata={"format": FORMAT})
        atomic_write_json(tmp / CONFIG_FILE, {"format": FORMAT, "kind": "deploy", "policy": src.config.to_json_dict(),
                                              "versions": library_versions()})
        atomic_write_json(tmp / NORM_FILE, src.normalization)
        manifest = Manifest(
            format=FORMAT, format_version=FORMAT_VERSION,
            policy_class="wamcore.export.inference.InferencePolicy",
            architecture_sha256=arch,
            source={"checkpoint": str(src.path), "step": src.step, "weights": src.weights,
                    "model_sha256": file_sha256(src.weights_path)},
            files={f: {"sha256": file_sha256(tmp / f), "bytes": (tmp / f).stat().st_size}
                   for f in (MODEL_FILE, CONFIG_FILE, NORM_FILE)},
            tensors={k: {"shape": list(t.shape), "dtype": dtype_name(t.dtype), "sha256": tensor_sha256(t),
                         "read": cls.read[k]} for k, t in retained.items()},
            removed={k: {"kind": c, "twin": cls.twins.get(k), "shape": list(src.tensors[k].shape),
                         "dtype": dtype_name(src.tensors[k].dtype)}
                     for k, c in cls.classes.items() if c in (TRAINING_ONLY, ALIAS)},
            pruned_modules=cls.pruned_modules,
            probes=trace.probes,
        )
        atomic_write_json(tmp / MANIFEST_FILE, manifest.to_json())
        _replay(tmp, trace, probes, device, build_inference, trust_remote_code)
    counts = count_table({k: t.numel() for k, t in src.tensors.items()}, cls.classes)
    logger.info("exported %s -> %s: %d tensors retained, %d removed", src.path, out, len(retained),
                len(cls.classes) - len(retained))
    return ExportResult(out, trace, cls, counts, src.weights)


def _replay(folder: Path, trace: ReachabilityTrace, probes, device, build_inference,
            trust_remote_code: bool = False) -> None:
    """Load the written folder with the production loader; every probe must give the
    source policy's actions bit for bit."""
    from wamcore.export.loader import load_export

    policy, _ = load_export(folder, device=device, build=build_inference, trust_remote_code=trust_remote_code)
    for p in probes:
        got = policy.predict(p.obs, p.state, noise=p.noise, fast=p.fast).detach().cpu()
        if not bitwise_equal(got, trace.outputs[p.name]):
            raise ExportError(f"{folder}: the loaded export does not reproduce the source actions on probe "
                              f"{p.name!r} (max |diff| {float((got - trace.outputs[p.name]).abs().max()):.3g})")
