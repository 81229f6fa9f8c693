"""Checkpoints: a folder with safetensors weights, JSON config and normalisation stats.

::

    config.json            kind (stage1 / stage2), step, policy / train / data configs, versions
    model.safetensors      every state-dict key (tensors shared between keys stored once each key)
    normalization.json     the statistics actions and states were normalised with
    optimizer.safetensors  AdamW moments, keyed by parameter name, and the fp32 master weights
                           of bf16/fp16 parameters (for exact resume)
    optimizer.json         param groups and step counters
    ema.safetensors        with train.ema: the whole state dict with every trainable tensor
                           replaced by its moving average (ema_masters.safetensors: the fp32
                           averages of low-precision parameters, for exact resume)

Nothing is unpickled: loading reads safetensors and JSON only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

# the table of fields saved configs may lack lives in the root layer, so that the policy layer's
# config reader applies it too
from wamcore.deprecation import IMPLIED_BY_ABSENCE, with_implied_fields  # noqa: F401
from wamcore.errors import CheckpointError  # noqa: F401 (its home for the layers below training)
from wamcore.io import atomic_folder, atomic_write_json, library_versions

FORMAT = "wamcore-checkpoint"
FORMAT_VERSION = 1
MODEL_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"
EMA_MASTERS_FILE = "ema_masters.safetensors"
#: which weights a loader takes: "auto" is the EMA where the checkpoint has one (the run asked for
#: it with train.ema), else the raw weights
WEIGHTS = ("auto", "raw", "ema")


@dataclass
class Checkpoint:
    path: Path
    meta: dict[str, Any]

    @property
    def kind(self) -> str:
        return self.meta["kind"]

    @property
    def step(self) -> int:
        return int(self.meta["step"])

    @property
    def policy_config(self) -> dict:
        return self.meta["policy"]

    @property
    def has_ema(self) -> bool:
        return (self.path / EMA_FILE).is_file()

    def resolve_weights(self, which: str = "raw") -> str:
        """``raw`` or ``ema`` for ``which`` in WEIGHTS; asking for an EMA the checkpoint lacks is an error."""
        if which not in WEIGHTS:
            raise CheckpointError(f"weights={which!r}: expected one of {list(WEIGHTS)}")
        if which == "auto":
            return "ema" if self.has_ema else "raw"
        if which == "ema" and not self.has_ema:
            raise CheckpointError(f"{self.path / EMA_FILE}: missing; this checkpoint keeps no moving average "
                                  "(train it with train.ema.decay set, or load weights='raw')")
        return which

    def weights_file(self, which: str = "raw") -> Path:
        return self.path / (EMA_FILE if self.resolve_weights(which) == "ema" else MODEL_FILE)

    def weights(self, which: str = "raw") -> dict[str, torch.Tensor]:
        """The state dict: ``raw`` the trained weights, ``ema`` their moving average, ``auto`` see WEIGHTS."""
        return read_tensors(self.weights_file(which))

    def normalization(self) -> dict | None:
        p = self.path / "normalization.json"
        return json.loads(p.read_text()) if p.is_file() else None


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc


def unshared_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """safetensors refuses tensors that share memory; give every key its own contiguous copy."""
    seen: set[tuple[int, int]] = set()
    out = {}
    for k, t in state.items():
        t = t.detach()
        key = (t.untyped_storage().data_ptr(), t.storage_offset()) if t.numel() else (id(t), 0)
        if key in seen or not t.is_contiguous():
            t = t.contiguous().clone()
        else:
            seen.add(key)
        out[k] = t.cpu()
    return out


def optimizer_tensors(optimizer: torch.optim.Optimizer, names: dict[int, str],
                      masters: dict[str, torch.Tensor] | None = None) -> tuple[dict, dict]:
    """AdamW state keyed by parameter name, and the JSON side (groups, step counters).
    ``masters``: fp32 master weights of low-precision parameters (``name::master``)."""
    sd = optimizer.state_dict()
    tensors, steps = {f"{n}::master": m.detach().cpu().contiguous() for n, m in (masters or {}).items()}, {}
    for idx, st in sd["state"].items():
        name = names[idx]
        for k, v in st.items():
            if k == "step":
                steps[name] = float(v)
            elif isinstance(v, torch.Tensor):
                tensors[f"{name}::{k}"] = v.detach().cpu().contiguous()
    groups = [{k: v for k, v in g.items() if k != "params"} | {"params": [names[i] for i in g["params"]]}
              for g in sd["param_groups"]]
    return tensors, {"param_groups": groups, "steps": steps}


def save_checkpoint(folder: str | Path, *, kind: str, step: int, model: nn.Module, configs: dict[str, Any],
                    normalization: dict | None = None, optimizer: torch.optim.Optimizer | None = None,
                    param_names: dict[int, str] | None = None, extra: dict | None = None,
                    masters: dict[str, torch.Tensor] | None = None,
                    ema_state: dict[str, torch.Tensor] | None = None,
                    ema_masters: dict[str, torch.Tensor] | None = None) -> Path:
    """``ema_state``: the whole state dict with averaged trainable tensors (written as
    ``ema.safetensors``); ``ema_masters``: fp32 averages of low-precision parameters."""
    folder = Path(folder)
    with atomic_folder(folder, overwrite=True) as tmp:
        save_file(unshared_state(model.state_dict()), str(tmp / MODEL_FILE))
        if ema_state is not None:
            save_file(unshared_state(ema_state), str(tmp / EMA_FILE))
        if ema_masters:
            save_file({k: v.detach().cpu().contiguous() for k, v in ema_masters.items()}, str(tmp / EMA_MASTERS_FILE))
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind, "step": step, **configs,
                "versions": library_versions(), **(extra or {})}
        atomic_write_json(tmp / "config.json", meta)
        if normalization is not None:
            atomic_write_json(tmp / "normalization.json", normalization)
        if optimizer is not None:
            tensors, side = optimizer_tensors(optimizer, param_names or {}, masters)
            save_file(tensors, str(tmp / "optimizer.safetensors"))
            atomic_write_json(tmp / "optimizer.json", side)
    return folder


def open_checkpoint(folder: str | Path, kind: str | None = None) -> Checkpoint:
    folder = Path(folder)
    cfg = folder / "config.json"
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: checkpoint folder not found")
    if not cfg.is_file():
        raise CheckpointError(f"{cfg}: missing (not a wamcore checkpoint folder)")
    try:
        meta = json.loads(cfg.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{cfg}: not valid JSON ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{cfg}: field 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{cfg}: field 'format_version' is {meta.get('format_version')!r}, "
                              f"this wamcore reads {FORMAT_VERSION}")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{cfg}: field 'kind' is {meta.get('kind')!r}, expected {kind!r}")
    # every reader (evaluation, export, resume, stage-2 init, health) sees the values it was trained with
    return Checkpoint(folder, with_implied_fields(meta))


def load_into(module: nn.Module, tensors: dict[str, torch.Tensor], source: str | Path, prefix: str = "", *,
              error: type[Exception] = CheckpointError, mismatch: str = "does not fit this architecture") -> None:
    """Strictly copy ``tensors`` (keys under ``prefix``) into ``module``; every mismatch is an
    ``error`` naming ``source`` and the key (``mismatch`` says what a different key set means)."""
    own = module.state_dict()
    given = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(own) - set(given))
    unexpected = sorted(set(given) - set(own))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''} ({len(missing)})")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''} ({len(unexpected)})")
        raise error(f"{source}: {mismatch}: {'; '.join(parts)}")
    for k, t in own.items():
        if tuple(given[k].shape) != tuple(t.shape):
            raise error(f"{source}: key {prefix + k!r} has shape {tuple(given[k].shape)}, "
                        f"the model expects {tuple(t.shape)}")
        if given[k].dtype != t.dtype:
            raise error(f"{source}: key {prefix + k!r} has dtype {given[k].dtype}, the model expects {t.dtype}")
    module.load_state_dict(given, strict=True)


def load_optimizer(optimizer: torch.optim.Optimizer, folder: Path, names: dict[int, str]) -> dict[str, torch.Tensor]:
    """Restore the optimiser state; returns the saved fp32 master weights by parameter name."""
    side_path = folder / "optimizer.json"
    if not side_path.is_file():
        raise CheckpointError(f"{side_path}: missing (cannot resume the optimiser)")
    side = json.loads(side_path.read_text())
    tensors = read_tensors(folder / "optimizer.safetensors")
    index = {n: i for i, n in names.items()}
    sd = optimizer.state_dict()
    if len(side["param_groups"]) != len(sd["param_groups"]):
        raise CheckpointError(f"{side_path}: {len(side['param_groups'])} param groups, the optimiser has "
                              f"{len(sd['param_groups'])}")
    state: dict[int, dict] = {}
    masters: dict[str, torch.Tensor] = {}
    for key, t in tensors.items():
        name, field = key.split("::", 1)
        if name not in index:
            raise CheckpointError(f"{folder / 'optimizer.safetensors'}: key {key!r} names no trainable parameter")
        if field == "master":
            masters[name] = t
            continue
        state.setdefault(index[name], {})[field] = t
    for name, step in side["steps"].items():
        state.setdefault(index[name], {})["step"] = torch.tensor(step)
    groups = []
    for saved, live in zip(side["param_groups"], sd["param_groups"]):
        groups.append({**saved, "params": [index[n] for n in saved["params"]]})
        if sorted(groups[-1]["params"]) != sorted(live["params"]):
            raise CheckpointError(f"{side_path}: param group {saved.get('name')!r} holds other parameters than now")
    optimizer.load_state_dict({"state": state, "param_groups": groups})
    return masters
