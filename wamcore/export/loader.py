"""The production loader: an export folder -> (inference policy, normaliser).

Everything is checked before anything is returned: the manifest, the SHA-256 of every file
and every tensor, the exact key set, shapes and dtypes against the inference build. Any
mismatch is an :class:`ExportError` naming the file and key.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

import torch
from torch import nn

from wamcore.data.normalize import NormalizationError, Normalizer
from wamcore.export.manifest import (
    CONFIG_FILE, FORMAT, MANIFEST_FILE, MODEL_FILE, NORM_FILE, ExportError, Manifest, architecture_sha256,
    dtype_name, file_sha256, read_json, read_safetensors, tensor_sha256,
)
from wamcore.policy.config import ConfigError, PolicyConfig
from wamcore.train.checkpoint import CheckpointError, load_into, open_checkpoint, with_implied_fields

logger = logging.getLogger(__name__)

InferenceBuilder = Callable[[PolicyConfig, list[str]], nn.Module]
#: turns the config an export or checkpoint records into the one its policy is built from
ConfigHook = Callable[[PolicyConfig], PolicyConfig]


def read_manifest(folder: str | Path) -> Manifest:
    folder = Path(folder)
    if not folder.is_dir():
        raise ExportError(f"{folder}: export folder not found")
    path = folder / MANIFEST_FILE
    return Manifest.from_json(read_json(path), source=str(path))


def check_tensors(folder: Path, manifest: Manifest, tensors: dict[str, torch.Tensor]) -> None:
    """The file holds exactly the manifest's tensors, each with its shape, dtype and hash."""
    path = folder / MODEL_FILE
    missing = sorted(set(manifest.tensors) - set(tensors))
    extra = sorted(set(tensors) - set(manifest.tensors))
    if missing:
        raise ExportError(f"{path}: missing key {missing[0]!r} listed in {MANIFEST_FILE}"
                          + (f" (and {len(missing) - 1} more: {missing[1:5]})" if len(missing) > 1 else ""))
    if extra:
        raise ExportError(f"{path}: unexpected key {extra[0]!r} not listed in {MANIFEST_FILE}"
                          + (f" (and {len(extra) - 1} more: {extra[1:5]})" if len(extra) > 1 else ""))
    for k, entry in manifest.tensors.items():
        t = tensors[k]
        if list(t.shape) != entry.shape or dtype_name(t.dtype) != entry.dtype:
            raise ExportError(f"{path}: key {k!r} is {dtype_name(t.dtype)} {list(t.shape)}, "
                              f"{MANIFEST_FILE} says {entry.dtype} {entry.shape}")
        if tensor_sha256(t) != entry.sha256:
            raise ExportError(f"{path}: key {k!r} does not match its SHA-256 in {MANIFEST_FILE} (tampered or corrupted)")


def load_export(path: str | Path, device: str | torch.device = "cpu",
                build: InferenceBuilder | None = None, prepare: ConfigHook | None = None,
                trust_remote_code: bool = False) -> tuple[nn.Module, Normalizer]:
    """The inference-only policy of an export folder, loaded strictly, and its normaliser.

    ``build(config, pruned_modules)`` makes the module to load into (default:
    :class:`wamcore.export.inference.InferencePolicy`), from the recorded config with the
    backbone and encoder built without pretrained weights (the export supplies every tensor;
    ``with_supplied_weights``), then ``prepare(config)`` if given (the hub loader's). The
    backbone's ``trust_remote_code`` is off whatever the export's config says, unless
    ``trust_remote_code`` (the user's explicit ``--trust-remote-code``).
    """
    from wamcore.policy.config import with_supplied_weights

    from wamcore.export.inference import build_inference_policy

    folder = Path(path)
    manifest = read_manifest(folder)
    for name in (CONFIG_FILE, NORM_FILE, MODEL_FILE):
        if name not in manifest.files:
            raise ExportError(f"{folder / MANIFEST_FILE}: field 'files' lacks {name!r}")
    for name in (CONFIG_FILE, NORM_FILE):
        p = folder / name
        if not p.is_file():
            raise ExportError(f"{p}: file not found")
        if file_sha256(p) != manifest.files[name].sha256:
            raise ExportError(f"{p}: SHA-256 differs from {MANIFEST_FILE} (the file was changed after export)")
    # an export saved before a field existed reads it at the value it was made with
    cfg_file = with_implied_fields(read_json(folder / CONFIG_FILE))
    if cfg_file.get("format") != FORMAT or "policy" not in cfg_file:
        raise ExportError(f"{folder / CONFIG_FILE}: not a deploy export config (field 'format' / 'policy')")
    try:
        config = PolicyConfig.from_dict(cfg_file["policy"], source=str(folder / CONFIG_FILE))
        normalizer = Normalizer.from_json(read_json(folder / NORM_FILE), source=str(folder / NORM_FILE))
    except (ConfigError, NormalizationError) as exc:
        raise ExportError(str(exc)) from exc

    tensors = read_safetensors(folder / MODEL_FILE)
    check_tensors(folder, manifest, tensors)
    if file_sha256(folder / MODEL_FILE) != manifest.files[MODEL_FILE].sha256:
        raise ExportError(f"{folder / MODEL_FILE}: SHA-256 differs from {MANIFEST_FILE} (header or metadata changed)")

    built = with_supplied_weights(config, trust_remote_code=trust_remote_code)
    policy = (build or build_inference_policy)(prepare(built) if prepare else built, list(manifest.pruned_modules))
    given = dict(tensors)
    pruned = list(manifest.pruned_modules)
    for k, entry in manifest.removed.items():
        # an alias outside the pruned modules is a second path the inference build must have
        if entry.kind == "alias" and not any(k == p or k.startswith(p + ".") for p in pruned):
            if entry.twin not in tensors:
                raise ExportError(f"{folder / MANIFEST_FILE}: alias {k!r} names twin {entry.twin!r}, "
                                  f"which is not in {MODEL_FILE}")
            given[k] = tensors[entry.twin]
    load_into(policy, given, folder / MODEL_FILE, error=ExportError, mismatch="export from another architecture")
    # the hash covers keys, shapes and dtypes only, so loading first does not change it
    if architecture_sha256(policy.state_dict()) != manifest.architecture_sha256:
        raise ExportError(f"{folder / MANIFEST_FILE}: field 'architecture_sha256' does not match the inference build "
                          f"of {folder / CONFIG_FILE}")
    policy.normalizer = normalizer
    return policy.to(device).eval(), normalizer


# ---------------------------------------------------------------- policies for evaluation
# (here, not in wamcore.policy: they read training checkpoints and deploy exports, two layers up)


def load_training_policy(path: str | Path, device: str | torch.device = "cpu", prepare=None, weights: str = "auto",
                         trust_remote_code: bool = False) -> tuple[WorldActionPolicy, Normalizer]:
    """The full (training) policy from a stage-2 checkpoint folder, loaded strictly; built
    without pretrained weights (the checkpoint supplies every tensor) and with the backbone's
    ``trust_remote_code`` off unless ``trust_remote_code``, then ``prepare(config)``.
    ``weights``: ``auto`` (the moving average where the run kept one), ``raw`` or ``ema``."""
    from wamcore.policy.config import with_supplied_weights
    from wamcore.policy.model import WorldActionPolicy

    ckpt = open_checkpoint(path, kind="stage2")
    config = with_supplied_weights(PolicyConfig.from_dict(ckpt.policy_config, source=str(ckpt.path / "config.json")),
                                   trust_remote_code=trust_remote_code)
    policy = WorldActionPolicy(prepare(config) if prepare else config)
    load_into(policy, ckpt.weights(weights), ckpt.weights_file(weights))
    norm = ckpt.normalization()
    if norm is None:
        raise CheckpointError(f"{ckpt.path / 'normalization.json'}: missing")
    normalizer = Normalizer.from_json(norm, source=str(ckpt.path / "normalization.json"))
    policy.normalizer = normalizer
    return policy.to(device).eval(), normalizer


def load_policy(path: str | Path, device: str | torch.device = "cpu", seed: int = 0, fast: bool = True,
                prepare=None, weights: str = "auto", inference: dict[str, float] | None = None,
                trust_remote_code: bool = False) -> LearnedPolicy:
    """A policy for evaluation from a stage-2 checkpoint or a deploy export folder (``prepare``:
    a config hook, see :func:`wamcore.export.loader.load_export`). ``weights`` (checkpoints
    only; an export holds the weights it was made from): ``auto`` takes the moving average
    where the run kept one (``train.ema``), ``raw`` the trained weights, ``ema`` the average
    or an error. ``inference``: inference-only fields of the expert to use instead of the saved
    ones (INFERENCE_FIELDS: ``sample_temperature``, ``chunk_ensemble``, ``num_integration_steps``).
    ``trust_remote_code``: build the backbone with the saved config's remote code allowed; off by
    default for every folder, whatever its config says (only the user's explicit flag turns it on)."""
    from wamcore.policy.runtime import LearnedPolicy, with_inference

    path = Path(path)
    if torch.device(device).type == "cpu":
        from wamcore.train.allocator import keep_freed_memory

        keep_freed_memory()  # speed only (see wamcore.train.allocator)
    if (path / "manifest.json").is_file():
        policy, normalizer = load_export(path, device=device, prepare=prepare, trust_remote_code=trust_remote_code)
        kind, used = "deploy export", "export"
    else:
        policy, normalizer = load_training_policy(path, device=device, prepare=prepare, weights=weights,
                                                  trust_remote_code=trust_remote_code)
        used = open_checkpoint(path).resolve_weights(weights)
        kind = f"stage-2 checkpoint ({used} weights)"
    if inference:
        # the config (chunk_ensemble, read here) and the expert's own spec (its sampler reads it)
        policy.config = with_inference(policy.config, inference)
        policy.expert.spec = policy.config.expert
    logger.info("loaded the %s %s (backbone %s) on %s", kind, path, policy.config.backbone.adapter, device)
    return LearnedPolicy(policy, normalizer, device=device, seed=seed, fast=fast, source=str(path),
                         weights=used)


__all__ = ["check_tensors", "load_export", "load_policy", "load_training_policy", "read_manifest"]
