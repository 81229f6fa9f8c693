"""The export folder format and its integrity checks.

::

    manifest.json        per retained tensor: shape, dtype, SHA-256; every removed key with
                         its class (and, for an alias, the retained key it reproduces);
                         SHA-256 of every other file; the source checkpoint it came from
    model.safetensors    the retained tensors, once each
    config.json          the policy config the inference build is made from
    normalization.json   the statistics actions and states are normalised with
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path
from typing import Literal

import torch
from pydantic import ValidationError

from wamcore.errors import WamcoreError
from wamcore.specs import StrictModel

FORMAT = "wamcore-deploy-export"
FORMAT_VERSION = 1
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
NORM_FILE = "normalization.json"
MANIFEST_FILE = "manifest.json"


class ExportError(WamcoreError, ValueError):
    """An export or checkpoint that fails a check; the message names the file and key."""


class TensorEntry(StrictModel):
    shape: list[int]
    dtype: str
    sha256: str
    #: False: never read by the trace, kept because its module is part of the inference build
    read: bool = True


class RemovedEntry(StrictModel):
    # "class" is a Python keyword; the JSON field is "class"
    kind: Literal["training_only", "alias"]
    twin: str | None = None
    shape: list[int]
    dtype: str


class FileEntry(StrictModel):
    sha256: str
    bytes: int


class SourceEntry(StrictModel):
    checkpoint: str
    step: int
    #: the checkpoint's weights the export was made from: raw (model.safetensors) or ema (ema.safetensors)
    weights: Literal["raw", "ema"] = "raw"
    #: SHA-256 of that file
    model_sha256: str


class Manifest(StrictModel):
    format: Literal["wamcore-deploy-export"]
    format_version: int
    policy_class: str
    architecture_sha256: str  # over the inference build's keys, shapes and dtypes
    source: SourceEntry
    files: dict[str, FileEntry]
    tensors: dict[str, TensorEntry]
    removed: dict[str, RemovedEntry]
    pruned_modules: list[str]
    probes: list[str]

    def to_json(self) -> dict:
        d = self.model_dump(mode="json")
        d["removed"] = {k: {("class" if f == "kind" else f): v for f, v in e.items() if not (f == "twin" and v is None)}
                        for k, e in d["removed"].items()}
        return d

    @classmethod
    def from_json(cls, data: dict, source: str) -> "Manifest":
        if not isinstance(data, dict):
            raise ExportError(f"{source}: expected a JSON object")
        data = dict(data)
        removed = data.get("removed")
        if isinstance(removed, dict):
            data["removed"] = {k: ({("kind" if f == "class" else f): v for f, v in e.items()} if isinstance(e, dict) else e)
                               for k, e in removed.items()}
        if data.get("format") != FORMAT:
            raise ExportError(f"{source}: field 'format' is {data.get('format')!r}, expected {FORMAT!r}")
        if data.get("format_version") != FORMAT_VERSION:
            raise ExportError(f"{source}: field 'format_version' is {data.get('format_version')!r}, "
                              f"this wamcore reads {FORMAT_VERSION}")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            lines = [f"  {'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:10]]
            raise ExportError(f"{source}: invalid manifest:\n" + "\n".join(lines)) from exc


def tensor_sha256(t: torch.Tensor) -> str:
    """SHA-256 of the tensor's bytes in C order (dtype and shape are checked separately)."""
    t = t.detach().to("cpu").contiguous().reshape(-1)
    return hashlib.sha256(t.view(torch.uint8).numpy().tobytes()).hexdigest()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def bitwise_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    if a.dtype != b.dtype or tuple(a.shape) != tuple(b.shape):
        return False
    a = a.detach().cpu().contiguous().reshape(-1).view(torch.uint8)
    b = b.detach().cpu().contiguous().reshape(-1).view(torch.uint8)
    return torch.equal(a, b)


def architecture_sha256(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(f"{k}|{tuple(state[k].shape)}|{dtype_name(state[k].dtype)}\n".encode())
    return h.hexdigest()


def read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file. A damaged file is an error naming the file and,
    where the header can still be read, the first key whose bytes are missing."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise ExportError(f"{path}: file not found")
    header = _header(path)
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ExportError(f"{path}: not a readable safetensors file ({exc}){header}") from exc


def _header(path: Path) -> str:
    """A note naming the first key the file is too short for ('' when none is found)."""
    size = path.stat().st_size
    try:
        with open(path, "rb") as fh:
            (n,) = struct.unpack("<Q", fh.read(8))
            if n > size:
                return f"; header claims {n} bytes but the file has {size}"
            meta = json.loads(fh.read(n))
    except (struct.error, json.JSONDecodeError, UnicodeDecodeError) as exc:
        return f"; header unreadable ({exc})"
    avail = size - 8 - n
    short = sorted((v["data_offsets"][1], k) for k, v in meta.items()
                   if k != "__metadata__" and isinstance(v, dict) and v.get("data_offsets", [0, 0])[1] > avail)
    if short:
        return f"; key {short[0][1]!r} (and {len(short) - 1} more) lies beyond the end of the file (truncated)"
    return ""


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise ExportError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ExportError(f"{path}: not valid JSON ({exc})") from exc
