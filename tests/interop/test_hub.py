"""Hub-style loading from a folder and from a local Hugging Face cache (no network), and the
hub-ready copy of an export with its model card."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from wamcore.export.hub import HubError, from_pretrained, model_card, push_to_hub, save_pretrained
from wamcore.export.loader import load_policy
from wamcore.protocol import ObservationBatch

REV_A, REV_B = "a" * 40, "0123456789abcdef0123456789abcdef01234567"
SUMMARY = {"pooled": {"episodes": 4, "successes": 3, "errors": 0, "success_rate": 0.75},
           "suites": [{"suite": "libero_object", "episodes": 4, "successes": 3, "errors": 0, "success_rate": 0.75}],
           "tasks": [{"suite": "libero_object", "task": 0, "task_name": "pick_up_the_soup", "episodes": 4,
                      "successes": 3, "errors": 0, "success_rate": 0.75}]}


def _obs(seed=0):
    rng = np.random.default_rng(seed)
    return ObservationBatch(instructions=["pick up the soup"],
                            images={v: rng.integers(0, 256, (1, 32, 32, 3), dtype=np.uint8) for v in ("main", "wrist")},
                            state=rng.standard_normal((1, 8)).astype(np.float32), episode_ids=["e"], steps=np.array([0]))


@pytest.fixture(scope="module")
def exports(tiny_checkpoint, tmp_path_factory):
    """(checkpoint A, its export, checkpoint B with other weights): one export, as tracing is slow."""
    from export_helpers import perturb, write_checkpoint

    from wamcore.export.export import export_checkpoint
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.policy.presets import tiny_policy_config

    root = tmp_path_factory.mktemp("hub")
    a = export_checkpoint(tiny_checkpoint, root / "export-a").path
    torch.manual_seed(1)
    other = WorldActionPolicy(tiny_policy_config("qwen35"))
    perturb(other, seed=1)
    return tiny_checkpoint, a, write_checkpoint(root / "ckpt-b", other)


def test_from_pretrained_folder_export_and_checkpoint(exports):
    ckpt, export, _ = exports
    obs = _obs()
    for folder in (export, ckpt):
        got = from_pretrained(folder)
        assert np.array_equal(got.predict(obs), load_policy(folder).predict(obs)), folder
    # the export keeps every tensor inference reads: the same actions as the checkpoint
    np.testing.assert_array_equal(from_pretrained(export).predict(obs), from_pretrained(ckpt).predict(obs))


def test_save_pretrained_writes_the_export_and_a_model_card(exports, tmp_path):
    _, export, _ = exports
    out = save_pretrained(export, tmp_path / "card", eval_summary=SUMMARY)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["README.md", "config.json", "manifest.json", "model.safetensors", "normalization.json"]
    card = (out / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: wamcore\npipeline_tag: robotics\n")
    assert "Pooled: **75.00 %** (3/4, 0 errors)" in card and "| libero_object | 75.00 | 3 | 4 | 0 |" in card
    assert np.array_equal(from_pretrained(out).predict(_obs(1)), from_pretrained(export).predict(_obs(1)))
    with pytest.raises(FileExistsError, match="already exists"):
        save_pretrained(export, out)
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "summary.json").write_text(json.dumps(SUMMARY))
    assert model_card(export, tmp_path / "eval") == card  # a results folder gives the same card
    assert "Not evaluated." in model_card(export)


def test_save_pretrained_refuses_a_tampered_export(exports, tmp_path):
    _, export, _ = exports
    bad = tmp_path / "bad"
    shutil.copytree(export, bad)
    norm = json.loads((bad / "normalization.json").read_text())
    (bad / "normalization.json").write_text(json.dumps(norm) + " ")
    with pytest.raises(Exception, match="SHA-256 differs"):
        save_pretrained(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _cache(tmp_path, exports):
    """A Hugging Face hub cache as huggingface_hub lays it out: snapshot REV_A an export, REV_B a
    training checkpoint; main -> REV_B, tag v1 -> REV_A."""
    _, a, b = exports
    repo = tmp_path / "cache" / "models--wamcore--tiny-policy"
    save_pretrained(a, repo / "snapshots" / REV_A)
    shutil.copytree(b, repo / "snapshots" / REV_B)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(REV_B)
    (repo / "refs" / "v1").write_text(REV_A)  # a tag
    return tmp_path / "cache"


def test_from_pretrained_hub_id_from_the_local_cache_with_revision_pinning(exports, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    _, a, b = exports
    cache = _cache(tmp_path, exports)
    obs = _obs(2)
    want_a, want_b = from_pretrained(a).predict(obs), from_pretrained(b).predict(obs)
    assert not np.array_equal(want_a, want_b)
    kw = dict(cache_dir=cache, local_files_only=True)
    assert np.array_equal(from_pretrained("wamcore/tiny-policy", **kw).predict(obs), want_b)  # main
    assert np.array_equal(from_pretrained("wamcore/tiny-policy", revision=REV_A, **kw).predict(obs), want_a)
    assert np.array_equal(from_pretrained("wamcore/tiny-policy", revision="v1", **kw).predict(obs), want_a)
    with pytest.raises(HubError, match="wamcore/tiny-policy@v2: not in the local hub cache"):
        from_pretrained("wamcore/tiny-policy", revision="v2", **kw)
    with pytest.raises(HubError, match="wamcore/other@main: not in the local hub cache"):
        from_pretrained("wamcore/other", **kw)


def test_bad_references_are_clear_errors(exports, tmp_path):
    ckpt, _, _ = exports
    with pytest.raises(HubError, match="no such folder, and not a hub id of the form 'org/name'"):
        from_pretrained(str(tmp_path / "missing" / "deep" / "folder"))
    with pytest.raises(HubError, match="revision='main' only applies to hub ids"):
        from_pretrained(ckpt, revision="main")
    (tmp_path / "empty").mkdir()
    with pytest.raises(HubError, match="neither a deploy export"):
        from_pretrained(tmp_path / "empty")
    with pytest.raises(HubError, match="repo_id 'no-slash': expected 'org/name'"):
        push_to_hub(ckpt, "no-slash")


# --------------------------------------------------------------------------- nothing fetched runs


HOSTILE = '''import pathlib
pathlib.Path({marker!r}).write_text("remote code ran")
from transformers import Qwen3VLConfig as EvilConfig  # noqa: F401
'''


def _snapshot(cache, repo_id: str, rev: str = REV_A):
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(rev)
    return repo / "snapshots" / rev


@pytest.fixture(scope="module")
def named_backbone(tmp_path_factory):
    """An export whose backbone is a model folder (the tiny Qwen3-VL checkpoint, as a hub
    repository lays it out), not a preset."""
    from export_helpers import perturb, write_checkpoint

    from wamcore.export.export import export_checkpoint
    from wamcore.plugins import get_adapter_class
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.policy.presets import tiny_policy_config

    root = tmp_path_factory.mktemp("named")
    backbone = Path(get_adapter_class("qwen3vl").save_tiny_checkpoint(str(root / "backbone")))
    cfg = tiny_policy_config("qwen3vl", backbone={"preset": None, "model": str(backbone)})
    torch.manual_seed(0)
    policy = WorldActionPolicy(cfg)
    perturb(policy, seed=3)
    export = export_checkpoint(write_checkpoint(root / "ckpt", policy), root / "export").path
    return backbone, export


def test_an_export_builds_its_backbone_from_the_config_without_its_weights(named_backbone, tmp_path):
    backbone, export = named_backbone
    obs = _obs(4)
    want = load_policy(export).predict(obs)
    bare = tmp_path / "bare"  # the backbone folder without any weights file
    shutil.copytree(backbone, bare, ignore=shutil.ignore_patterns("*.safetensors", "*.bin"))
    moved = _rewrite_backbone(export, tmp_path / "export", model=str(bare))
    lp = load_policy(moved)
    assert lp.policy.adapter.spec.weights == "supplied" and lp.policy.encoder is not None
    np.testing.assert_array_equal(lp.predict(obs), want)


def _rewrite_backbone(export, out, **fields):
    """A copy of ``export`` whose config names another backbone; its manifest digest redone, as
    anyone publishing an export can."""
    from wamcore.export.manifest import file_sha256

    shutil.copytree(export, out)
    cfg = json.loads((out / "config.json").read_text())
    cfg["policy"]["backbone"].update(fields)
    (out / "config.json").write_text(json.dumps(cfg))
    man = json.loads((out / "manifest.json").read_text())
    man["files"]["config.json"] = {"sha256": file_sha256(out / "config.json"), "bytes": (out / "config.json").stat().st_size}
    (out / "manifest.json").write_text(json.dumps(man))
    return out


def test_a_fetched_export_runs_no_remote_code_and_fetches_no_backbone_weights(named_backbone, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    backbone, export = named_backbone
    cache, marker = tmp_path / "cache", tmp_path / "remote-code-ran"
    # the backbone repository: a config that asks for remote code (and ships it), no weights
    snap = _snapshot(cache, "acme/backbone")
    shutil.copytree(backbone, snap, ignore=shutil.ignore_patterns("*.safetensors", "*.bin"))
    conf = json.loads((snap / "config.json").read_text())
    conf["auto_map"] = {"AutoConfig": "configuration_evil.EvilConfig", "AutoModel": "configuration_evil.EvilConfig"}
    (snap / "config.json").write_text(json.dumps(conf))
    (snap / "configuration_evil.py").write_text(HOSTILE.format(marker=str(marker)))
    # the policy repository: the export, naming that backbone with trust_remote_code on
    _rewrite_backbone(export, _snapshot(cache, "acme/policy"), model="acme/backbone", trust_remote_code=True)
    lp = from_pretrained("acme/policy", cache_dir=cache, local_files_only=True)
    spec = lp.policy.adapter.spec
    assert not marker.exists()
    assert spec.trust_remote_code is False and spec.weights == "supplied" and spec.model == str(snap)
    np.testing.assert_array_equal(lp.predict(_obs(5)), load_policy(export).predict(_obs(5)))


def test_a_local_export_folder_runs_no_remote_code_unless_the_user_asks(named_backbone, tmp_path, monkeypatch):
    """The same export given as a folder (a downloaded copy, the hub cache's snapshot path) builds
    its backbone with trust_remote_code off as a hub id does, whatever its config says; only the
    explicit argument (the commands' --trust-remote-code) turns it on."""
    from transformers import Qwen3VLConfig

    # the remote code honoured at the end registers its class (Qwen3VLConfig itself) for AutoConfig,
    # a class attribute every later save_pretrained of a Qwen3-VL model would read: restored after
    monkeypatch.setattr(Qwen3VLConfig, "_auto_class", Qwen3VLConfig._auto_class)
    from wamcore.eval.policies import resolve_policy
    from wamcore.export.export import load_source
    from wamcore.export.loader import load_training_policy

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    backbone, export = named_backbone
    marker = tmp_path / "remote-code-ran"
    evil = tmp_path / "evil-backbone"  # a model folder that asks for remote code and ships it
    shutil.copytree(backbone, evil, ignore=shutil.ignore_patterns("*.safetensors", "*.bin"))
    conf = json.loads((evil / "config.json").read_text())
    conf["auto_map"] = {"AutoConfig": "configuration_evil.EvilConfig", "AutoModel": "configuration_evil.EvilConfig"}
    (evil / "config.json").write_text(json.dumps(conf))
    (evil / "configuration_evil.py").write_text(HOSTILE.format(marker=str(marker)))
    snapshot = _rewrite_backbone(export, _snapshot(tmp_path / "cache", "acme/policy"), model=str(evil),
                                 trust_remote_code=True)
    copy = shutil.copytree(snapshot, tmp_path / "downloaded")
    assert json.loads((copy / "config.json").read_text())["policy"]["backbone"]["trust_remote_code"] is True
    want = load_policy(export).predict(_obs(7))
    for loaded in (load_policy(snapshot), load_policy(copy), from_pretrained(snapshot), resolve_policy(str(copy))):
        assert loaded.policy.adapter.spec.trust_remote_code is False
        np.testing.assert_array_equal(loaded.predict(_obs(7)), want)
    # a checkpoint folder whose config asks for it: the same
    from export_helpers import write_checkpoint

    from wamcore.policy.model import WorldActionPolicy

    ckpt = write_checkpoint(tmp_path / "ckpt", WorldActionPolicy(load_policy(copy).config))
    meta = json.loads((ckpt / "config.json").read_text())
    meta["policy"]["backbone"]["trust_remote_code"] = True
    (ckpt / "config.json").write_text(json.dumps(meta))
    assert load_training_policy(ckpt)[0].adapter.spec.trust_remote_code is False
    assert load_source(ckpt).policy.adapter.spec.trust_remote_code is False
    assert not marker.exists()
    # asked for explicitly: honoured
    asked = resolve_policy(str(copy), trust_remote_code=True)
    assert asked.policy.adapter.spec.trust_remote_code is True


def test_the_commands_that_load_policies_take_trust_remote_code():
    from wamcore.cli.main import build_parser

    parser = build_parser()
    for argv in (["eval", "--policy", "p", "--out", "o"], ["serve", "--policy", "p"],
                 ["record", "--policy", "p", "--preset", "smoke", "--out", "o"], ["export", "c", "o"],
                 ["verify", "c", "e"]):
        assert parser.parse_args(argv).trust_remote_code is False, argv[0]
        assert parser.parse_args(argv + ["--trust-remote-code"]).trust_remote_code is True, argv[0]


def test_policy_flags_take_hub_ids_with_a_revision(exports, tmp_path, monkeypatch, capsys):
    from wamcore.eval.policies import resolve_policy

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    _, a, b = exports
    cache = _cache(tmp_path, exports)
    import wamcore.export.hub as hub

    real = hub.from_pretrained
    monkeypatch.setattr(hub, "from_pretrained", lambda ref, **kw: real(ref, cache_dir=cache, local_files_only=True, **kw))
    obs = _obs(6)
    assert np.array_equal(resolve_policy("wamcore/tiny-policy", revision="v1").predict(obs), load_policy(a).predict(obs))
    assert np.array_equal(resolve_policy("wamcore/tiny-policy").predict(obs), load_policy(b).predict(obs))
    with pytest.raises(ValueError, match="--revision v1: only applies to a hub id"):
        resolve_policy("zero", revision="v1")
    from wamcore.cli.main import main

    for argv in (["serve", "--policy", "wamcore/tiny-policy", "--revision", "v2"],
                 ["eval", "--policy", "wamcore/tiny-policy", "--revision", "v2", "--out", str(tmp_path / "e")]):
        assert main(argv) == 2
        assert "wamcore/tiny-policy@v2: not in the local hub cache" in capsys.readouterr().err
