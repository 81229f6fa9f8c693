"""Hub-style loading: ``from_pretrained(id_or_folder)`` for deploy exports and stage-2 checkpoints,
``save_pretrained`` / ``push_to_hub`` for exports, with a model card carrying the eval summary.

A hub id is fetched through ``huggingface_hub`` (its cache, ``revision`` pins a branch, tag or
commit). Only JSON, safetensors and the model card are fetched, and nothing fetched is ever
executed: the backbone is built with ``trust_remote_code`` off whatever the fetched config
says, and from its config alone (the export supplies every tensor), so of a backbone or DINOv3
repository the export names only the config, tokenizer and processor files are fetched, never
weights or code. What is loaded is checked as the local loaders check it (the export's manifest
and SHA-256 digests, the checkpoint's strict key set).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import torch

from wamcore.export.manifest import CONFIG_FILE, MANIFEST_FILE, ExportError, read_json
from wamcore.io import atomic_folder

#: what a snapshot download fetches: weights, configs, the card; never code
ALLOW_PATTERNS = ["*.json", "*.safetensors", "README.md"]
#: what is fetched of a backbone or vision model a fetched export names: config, tokenizer and
#: processor files (the export supplies the weights); never code
MODEL_FILE_PATTERNS = ["*.json", "*.txt", "*.model", "*.jinja"]
CARD_FILE = "README.md"
_REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*$")


class HubError(ExportError):
    """A hub id, revision or folder that cannot be resolved; names what was asked for."""


def is_hub_id(ref: str | Path) -> bool:
    """``org/name`` that is not an existing path."""
    return bool(_REPO_ID.match(str(ref))) and not Path(ref).exists()


def resolve(id_or_folder: str | Path, *, revision: str | None = None, cache_dir: str | Path | None = None,
            local_files_only: bool = False, token: str | bool | None = None,
            allow_patterns: list[str] | None = None) -> Path:
    """The local folder of an existing folder, or of a hub id's snapshot (downloaded into the cache if needed)."""
    path = Path(id_or_folder)
    if path.is_dir():
        if revision is not None:
            raise HubError(f"{path}: revision={revision!r} only applies to hub ids, this is a local folder")
        return path
    ref = str(id_or_folder)
    if not _REPO_ID.match(ref):
        raise HubError(f"{ref!r}: no such folder, and not a hub id of the form 'org/name'")
    try:
        from huggingface_hub import snapshot_download
        from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError
    except ImportError as exc:  # pragma: no cover - huggingface_hub comes with transformers
        raise HubError(f"{ref}: loading a hub id needs huggingface_hub ({exc})") from exc
    try:
        folder = snapshot_download(ref, revision=revision, cache_dir=cache_dir, local_files_only=local_files_only,
                                   allow_patterns=allow_patterns or ALLOW_PATTERNS, ignore_patterns=["optimizer.*"],
                                   token=token)
    except LocalEntryNotFoundError as exc:
        raise HubError(f"{ref}@{revision or 'main'}: not in the local hub cache"
                       f"{f' {cache_dir}' if cache_dir else ''} and downloads are off ({exc})") from exc
    except (HfHubHTTPError, OSError, ValueError) as exc:
        raise HubError(f"{ref}@{revision or 'main'}: {type(exc).__name__}: {exc}") from exc
    return Path(folder)


def from_pretrained(id_or_folder: str | Path, *, revision: str | None = None, cache_dir: str | Path | None = None,
                    local_files_only: bool = False, token: str | bool | None = None,
                    device: str | torch.device = "cpu", seed: int = 0, fast: bool = True,
                    trust_remote_code: bool = False):
    """A ready policy (:class:`wamcore.policy.runtime.LearnedPolicy`) from a deploy export or a stage-2
    checkpoint, given as a folder or a hub id (``revision`` pins it). The backbone is built with
    ``trust_remote_code`` off however the path is written (a hub id, its cache snapshot folder, a
    downloaded copy), unless ``trust_remote_code``: the user's explicit ``--trust-remote-code``
    (a hub id's code files are never fetched, so it can only run code already on disk)."""
    from wamcore.export.loader import load_policy

    hub = dict(cache_dir=cache_dir, local_files_only=local_files_only, token=token)
    fetched = not Path(id_or_folder).is_dir()
    folder = resolve(id_or_folder, revision=revision, **hub)
    if not (folder / MANIFEST_FILE).is_file() and not (folder / CONFIG_FILE).is_file():
        raise HubError(f"{folder}: neither a deploy export ({MANIFEST_FILE}) nor a checkpoint ({CONFIG_FILE})")
    prepare = (lambda config: fetched_config(config, trust_remote_code=trust_remote_code, **hub)) if fetched else None
    return load_policy(folder, device=device, seed=seed, fast=fast, prepare=prepare,
                       trust_remote_code=trust_remote_code)


def fetched_config(config, *, cache_dir: str | Path | None = None, local_files_only: bool = False,
                   token: str | bool | None = None, trust_remote_code: bool = False):
    """The config to build a fetched export or checkpoint from: ``trust_remote_code`` off (unless
    asked for), and a
    backbone or vision model named by hub id resolved through the same cache, config, tokenizer
    and processor files only (:data:`MODEL_FILE_PATTERNS`), pinned by its recorded revision."""
    from wamcore.policy.config import PolicyConfig

    data = config.model_dump(mode="json")
    data["backbone"]["trust_remote_code"] = bool(trust_remote_code)
    for section in (data["backbone"], data["vision"]):
        if section.get("model") and is_hub_id(section["model"]):
            section["model"] = str(resolve(section["model"], revision=section.get("revision"), cache_dir=cache_dir,
                                           local_files_only=local_files_only, token=token,
                                           allow_patterns=MODEL_FILE_PATTERNS))
            section["revision"] = None  # the snapshot folder is that revision
    return PolicyConfig.from_dict(data, source="fetched export")


def _summary(eval_summary: dict[str, Any] | str | Path | None) -> dict[str, Any] | None:
    if eval_summary is None or isinstance(eval_summary, dict):
        return eval_summary
    p = Path(eval_summary)
    p = p / "summary.json" if p.is_dir() else p
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise HubError(f"{p}: cannot read the eval summary ({exc})") from exc


def model_card(export: str | Path, eval_summary: dict[str, Any] | str | Path | None = None) -> str:
    """README.md with hub metadata, the policy's shape and, when given, ``wamcore eval``'s summary."""
    from wamcore.eval.results import summary_markdown

    folder = Path(export)
    cfg = read_json(folder / CONFIG_FILE)
    policy = cfg.get("policy", {})
    backbone = policy.get("backbone", {})
    action = policy.get("action", {})
    summary = _summary(eval_summary)
    front = ["---", "library_name: wamcore", "pipeline_tag: robotics", "tags:", "- robotics", "- world-action-model",
             "- libero"]
    if backbone.get("model"):
        front.append(f"base_model: {backbone['model']}")
    front.append("---")
    body = [f"# {policy.get('name', folder.name)}", "",
            "A compact latent world-action policy (wamcore deploy export: inference tensors only, "
            f"SHA-256 manifest in `{MANIFEST_FILE}`).", "",
            "| field | value |", "|---|---|",
            f"| backbone | {backbone.get('adapter', '?')} ({backbone.get('model') or backbone.get('preset', '?')}) |",
            f"| views | {', '.join(sorted(policy.get('views', {})))} |",
            f"| action | {action.get('action_dim', '?')}-D, chunks of {action.get('horizon', '?')} |", "",
            "```python", "from wamcore.export.hub import from_pretrained", "",
            "policy = from_pretrained(\"ORG/NAME\", revision=\"COMMIT\")  # or a local folder",
            "actions = policy.predict(observation_batch)", "```", ""]
    if summary is not None:
        eval_md = summary_markdown(summary).replace("# LIBERO evaluation summary", "## LIBERO evaluation")
        body += [eval_md]
    else:
        body += ["## LIBERO evaluation", "", "Not evaluated.", ""]
    return "\n".join(front + [""] + body)


def save_pretrained(export: str | Path, out: str | Path, *, eval_summary: dict[str, Any] | str | Path | None = None,
                    overwrite: bool = False) -> Path:
    """A hub-ready copy of a deploy export: its files (verified first) and a model card."""
    from wamcore.export.loader import load_export, read_manifest

    src = Path(export)
    manifest = read_manifest(src)
    load_export(src)  # every digest, key, shape and dtype checked before anything is published
    card = model_card(src, eval_summary)
    with atomic_folder(out, overwrite=overwrite) as tmp:
        for name in [MANIFEST_FILE, *manifest.files]:
            shutil.copy2(src / name, tmp / name)
        (tmp / CARD_FILE).write_text(card)
    return Path(out)


def push_to_hub(export: str | Path, repo_id: str, *, eval_summary: dict[str, Any] | str | Path | None = None,
                private: bool = False, revision: str | None = None, token: str | bool | None = None,
                commit_message: str = "Upload wamcore deploy export") -> str:
    """Upload a verified deploy export and its model card; returns the commit URL."""
    import tempfile

    if not _REPO_ID.match(repo_id):
        raise HubError(f"repo_id {repo_id!r}: expected 'org/name'")
    from huggingface_hub import HfApi

    with tempfile.TemporaryDirectory() as tmp:
        staged = save_pretrained(export, Path(tmp) / "export", eval_summary=eval_summary)
        api = HfApi(token=token)
        api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model")
        info = api.upload_folder(folder_path=str(staged), repo_id=repo_id, revision=revision,
                                 commit_message=commit_message, repo_type="model")
    return str(getattr(info, "commit_url", info))


__all__ = ["HubError", "fetched_config", "from_pretrained", "is_hub_id", "model_card", "push_to_hub", "resolve",
           "save_pretrained"]
