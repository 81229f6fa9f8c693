"""Export + production loader: same actions as the source, nothing training-only inside."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from wamcore.export.inference import InferencePolicy
from wamcore.export.loader import load_export
from wamcore.export.manifest import ExportError, tensor_sha256
from wamcore.export.reachability import probe_inputs
from wamcore.export.loader import load_policy, load_training_policy
from wamcore.protocol import ObservationBatch

from export_helpers import ADAPTERS


@pytest.mark.parametrize("name", ADAPTERS)
def test_actions_identical_to_source(exports, name):
    ckpt, export, _ = exports[name]
    source, _ = load_training_policy(ckpt)
    deploy, normalizer = load_export(export, device="cpu")
    assert isinstance(deploy, InferencePolicy)
    # fresh inputs (another seed than the trace's probes), every view case, both samplers
    for p in probe_inputs(source, seed=123):
        a = source.predict(p.obs, p.state, noise=p.noise, fast=p.fast)
        b = deploy.predict(p.obs, p.state, noise=p.noise, fast=p.fast)
        assert a.dtype == b.dtype and torch.equal(a, b), p.name
    assert normalizer.to_json() == source.normalizer.to_json()


@pytest.mark.parametrize("name", ADAPTERS)
def test_no_training_only_modules(exports, name):
    _, export, _ = exports[name]
    deploy, _ = load_export(export)
    assert not hasattr(deploy.world, "teacher") and not hasattr(deploy.world, "state_head")
    keys = list(deploy.state_dict())
    assert keys and not any(k.startswith(("world.teacher", "world.state_head")) for k in keys)
    assert {"world.decoder.in_proj.weight", "mapper.head.weight", "adapter.flow_queries",
            "adapter.latent_action_queries", "expert.action_out.weight"} <= set(keys)
    with pytest.raises(RuntimeError, match="inference-only"):
        deploy.stage2_losses(None)


def test_manifest_describes_the_files(exports):
    ckpt, export, result = exports["qwen3vl"]
    manifest = json.loads((export / "manifest.json").read_text())
    tensors = load_file(str(export / "model.safetensors"))
    source = load_file(str(ckpt / "model.safetensors"))
    assert set(tensors) == set(manifest["tensors"])
    assert set(tensors) | set(manifest["removed"]) == set(source)
    for k, t in tensors.items():
        e = manifest["tensors"][k]
        assert e["shape"] == list(t.shape) and e["dtype"] == str(t.dtype).removeprefix("torch.")
        assert e["sha256"] == tensor_sha256(source[k])
    assert {e["class"] for e in manifest["removed"].values()} == {"training_only"}
    assert manifest["pruned_modules"] == ["world.state_head", "world.teacher"]
    assert json.loads((export / "config.json").read_text())["policy"]["backbone"]["adapter"] == "qwen3vl"


def test_load_policy_dispatches_to_the_export(exports):
    ckpt, export, _ = exports["qwen35"]
    rng = np.random.default_rng(0)
    obs = ObservationBatch(["put the bowl on the plate", "open the drawer"],
                           {"main": rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8),
                            "wrist": rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)},
                           rng.normal(size=(2, 8)).astype(np.float32), ["ep0", "ep1"], np.array([0, 5]))
    a = load_policy(ckpt).predict(obs)
    b = load_policy(export).predict(obs)
    assert isinstance(load_policy(export).policy, InferencePolicy)
    assert a.shape == (2, 8, 7) and np.array_equal(a, b)


def test_export_refuses_to_overwrite(exports, tmp_path):
    from wamcore.export.export import export_checkpoint

    ckpt, _, _ = exports["qwen35"]
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        export_checkpoint(ckpt, out)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_loader_errors_on_missing_folder(tmp_path):
    with pytest.raises(ExportError, match="export folder not found"):
        load_export(tmp_path / "nope")
