"""``wamcore verify``: every source key accounted for; any mismatch names the key."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from wamcore.cli.main import main
from wamcore.export.manifest import tensor_sha256
from wamcore.export.verify import verify_export

from export_helpers import ADAPTERS


def _edit(export, tensors_fn=None, manifest_fn=None):
    if tensors_fn:
        t = load_file(str(export / "model.safetensors"))
        tensors_fn(t)
        save_file(t, str(export / "model.safetensors"))
    if manifest_fn:
        m = json.loads((export / "manifest.json").read_text())
        manifest_fn(m)
        (export / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("name", ADAPTERS)
def test_verify_passes_with_counts(exports, name):
    ckpt, export, result = exports[name]
    rep = verify_export(ckpt, export)
    assert rep.ok, rep.problems
    k = rep.counts["keys"]
    assert rep.checked["retained_identical"] == k["retained"] == len(result.classification.keys_of("retained"))
    assert rep.checked["training_only_unread"] == k["training_only"] > 0
    assert rep.checked["accounted"] == rep.checked["source_keys"] == sum(k.values())
    src = load_file(str(ckpt / "model.safetensors"))
    assert rep.counts["raw_unique_params"] == sum(t.numel() for t in src.values())  # no aliases here
    teacher = sum(t.numel() for n, t in src.items() if n.startswith(("world.teacher.", "world.state_head.")))
    assert rep.counts["raw_unique_params"] - rep.counts["deploy_unique_params"] == teacher


def test_cli_verify_ok_writes_json(exports, tmp_path, capsys):
    ckpt, export, _ = exports["qwen35"]
    out = tmp_path / "verify.json"
    assert main(["verify", str(ckpt), str(export), "--json-out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Unique parameters" in text and "deploy export" in text and "OK" in text
    data = json.loads(out.read_text())
    assert data["ok"] is True and data["keys"]["training_only"] == 31


def test_tampered_retained_tensor(exports, export_copy, capsys):
    ckpt, export = export_copy
    key = "world.decoder.out_proj.weight"

    def bump(t):
        t[key] = t[key] + 1.0

    _edit(export, bump)
    # the manifest hash updated too: only the bitwise comparison with the source can tell
    new = load_file(str(export / "model.safetensors"))[key]
    _edit(export, manifest_fn=lambda m: m["tensors"][key].__setitem__("sha256", tensor_sha256(new)))
    assert main(["verify", str(ckpt), str(export), "--json"]) == 1
    data = json.loads(capsys.readouterr().out)
    assert data["ok"] is False
    assert any(f"key '{key}' differs from the source checkpoint" in p for p in data["problems"])


def test_missing_key(export_copy):
    ckpt, export = export_copy
    key = "mapper.head.weight"
    _edit(export, lambda t: t.pop(key), lambda m: m["tensors"].pop(key))
    rep = verify_export(ckpt, export)
    assert not rep.ok
    assert any(f"source key '{key}' is unaccounted for" in p for p in rep.problems)


def test_extra_key(export_copy):
    ckpt, export = export_copy
    _edit(export, lambda t: t.__setitem__("expert.extra", torch.zeros(3)))
    rep = verify_export(ckpt, export)
    assert any("extra key 'expert.extra'" in p for p in rep.problems)


def test_retained_key_claimed_training_only(export_copy):
    """A manifest that drops a key the graph reads is caught by the recomputed trace."""
    ckpt, export = export_copy
    key = "expert.action_out.bias"

    def claim(m):
        e = m["tensors"].pop(key)
        m["removed"][key] = {"class": "training_only", "shape": e["shape"], "dtype": e["dtype"]}

    _edit(export, lambda t: t.pop(key), claim)
    rep = verify_export(ckpt, export)
    assert any(f"key '{key}' was removed as training-only but the inference trace reads it" in p
               for p in rep.problems)


def test_cli_export_writes_and_verifies(exports, tmp_path, capsys):
    ckpt, _, _ = exports["minicpmv"]
    out = tmp_path / "deploy"
    assert main(["export", str(ckpt), str(out)]) == 0
    assert "31 training-only" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "manifest.json", "model.safetensors",
                                                      "normalization.json"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folder left
    assert main(["verify", str(ckpt), str(out)]) == 0


def test_export_of_a_policy_whose_expert_reads_the_wrist_view(tmp_path):
    # expert_views: the wrist frame is in every probe (the policy cannot run without it), and the
    # export keeps and verifies it like any other
    from export_helpers import perturb, write_checkpoint

    from wamcore.export.export import export_checkpoint
    from wamcore.export.reachability import probe_inputs
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.policy.presets import tiny_policy_config

    torch.manual_seed(0)
    policy = WorldActionPolicy(tiny_policy_config("qwen3vl", expert_views=["wrist"]))
    assert all("wrist" in p.obs.images for p in probe_inputs(policy))
    perturb(policy)
    ckpt = write_checkpoint(tmp_path / "ckpt", policy)
    result = export_checkpoint(ckpt, tmp_path / "export")
    rep = verify_export(ckpt, result.path)
    assert rep.ok, rep.problems
    assert rep.checked["retained_identical"] == len(result.classification.keys_of("retained"))
