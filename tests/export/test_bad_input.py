"""Damaged or mismatched exports: an error naming the file and key, nothing returned."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from wamcore.export.loader import load_export
from wamcore.export.manifest import ExportError
from wamcore.export.loader import load_policy


def _rewrite(export, mutate) -> None:
    tensors = load_file(str(export / "model.safetensors"))
    mutate(tensors)
    save_file(tensors, str(export / "model.safetensors"))


def _fix_file_hash(export, name) -> None:
    """Make the manifest agree with a changed file (an attacker who edits both)."""
    m = json.loads((export / "manifest.json").read_text())
    data = (export / name).read_bytes()
    m["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (export / "manifest.json").write_text(json.dumps(m))


def test_truncated_safetensors(export_copy):
    _, export = export_copy
    path = export / "model.safetensors"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ExportError, match=r"model\.safetensors.*truncated") as err:
        load_export(export)
    assert "key '" in str(err.value)
    with pytest.raises(ExportError):
        load_policy(export)


def test_corrupted_bytes_name_the_key(export_copy):
    _, export = export_copy
    path = export / "model.safetensors"
    data = bytearray(path.read_bytes())
    header = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8:8 + header])
    key = "expert.action_out.weight"
    start = 8 + header + meta[key]["data_offsets"][0]
    data[start + 3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ExportError, match=rf"model\.safetensors: key '{key}' does not match its SHA-256"):
        load_export(export)


def test_tampered_tensor_with_valid_file(export_copy):
    _, export = export_copy
    key = "world.decoder.in_proj.weight"
    _rewrite(export, lambda t: t[key].add_(1e-3))
    _fix_file_hash(export, "model.safetensors")
    with pytest.raises(ExportError, match=rf"key '{key}' does not match its SHA-256"):
        load_export(export)


def test_manifest_lists_a_key_the_file_lacks(export_copy):
    _, export = export_copy
    key = "mapper.head.bias"
    _rewrite(export, lambda t: t.pop(key))
    with pytest.raises(ExportError, match=rf"model\.safetensors: missing key '{key}' listed in manifest\.json"):
        load_export(export)


def test_file_has_a_key_the_manifest_lacks(export_copy):
    _, export = export_copy
    _rewrite(export, lambda t: t.__setitem__("world.teacher.query", torch.zeros(1, 1, 64)))
    with pytest.raises(ExportError, match=r"unexpected key 'world\.teacher\.query' not listed"):
        load_export(export)


def test_changed_config_is_detected(export_copy):
    _, export = export_copy
    cfg = json.loads((export / "config.json").read_text())
    cfg["policy"]["expert"]["num_integration_steps"] = 3
    (export / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ExportError, match=r"config\.json: SHA-256 differs from manifest\.json"):
        load_export(export)


def test_invalid_manifest_names_the_field(export_copy):
    _, export = export_copy
    m = json.loads((export / "manifest.json").read_text())
    m["tensors"]["mapper.head.bias"]["shape"] = "wide"
    (export / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ExportError, match=r"manifest\.json: invalid manifest:\n  tensors\.mapper\.head\.bias\.shape"):
        load_export(export)


def test_export_from_another_architecture(exports, tmp_path):
    """qwen3vl weights and manifest under a qwen35 config (hashes made consistent): the
    inference build of the config does not fit the tensors."""
    _, vl_export, _ = exports["qwen3vl"]
    _, q35_export, _ = exports["qwen35"]
    export = tmp_path / "mixed"
    shutil.copytree(vl_export, export)
    shutil.copy(q35_export / "config.json", export / "config.json")
    _fix_file_hash(export, "config.json")
    with pytest.raises(ExportError, match=r"model\.safetensors: export from another architecture: .*keys \[") as err:
        load_export(export)
    assert "adapter.backbone." in str(err.value)
