"""The real backbone and DINOv3 configs ship inside the package: the paper-size benchmark
and the parameter accounting need no folder of the development machine."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wamcore.bench.latency import DINOV3_CONFIG_FOLDER, _resolve_folder
from wamcore.configs import (
    SHIPPED_CONFIGS_DIR,
    VISION_MODELS,
    adapter_config_folder,
    folder_name,
    shipped_config_folder,
    shipped_models,
)
from wamcore.plugins import list_adapters

SHIPPED = shipped_models()
#: the first-party adapters, whose default model's config ships
FIRST_PARTY = ("qwen35", "qwen3vl", "minicpmv")

ROOT = Path(__file__).resolve().parents[2]
MODEL_TYPES = {
    "Qwen3.5-0.8B": "qwen3_5",
    "Qwen3-VL-2B-Instruct": "qwen3_vl",
    "MiniCPM-V-4.6": "minicpmv4_6",
    "dinov3-vitb16-pretrain-lvd1689m": "dinov3_vit",
    "dinov3-vits16-pretrain-lvd1689m": "dinov3_vit",
}


@pytest.mark.parametrize("hub_id", sorted(SHIPPED))
def test_every_shipped_config_loads_as_its_model(hub_id):
    from transformers import AutoConfig

    folder = shipped_config_folder(hub_id)
    assert folder == shipped_config_folder(SHIPPED[hub_id]) == SHIPPED_CONFIGS_DIR / SHIPPED[hub_id]
    assert AutoConfig.from_pretrained(str(folder)).model_type == MODEL_TYPES[SHIPPED[hub_id]]
    for f in folder.glob("*.json"):  # every file is plain JSON
        assert isinstance(json.loads(f.read_text()), dict), f


def test_every_shipped_folder_is_named_by_an_adapter_default_or_a_vision_model():
    folders = {p.name for p in SHIPPED_CONFIGS_DIR.iterdir() if (p / "config.json").is_file()}
    assert set(SHIPPED.values()) == folders
    declared = {info.cls.default_model for info in list_adapters()} | set(VISION_MODELS)
    assert set(SHIPPED) <= declared and set(VISION_MODELS) <= set(SHIPPED)
    for info in list_adapters():
        if info.name in FIRST_PARTY:
            assert SHIPPED[info.cls.default_model] == adapter_config_folder(info.name)


def test_the_benchmark_defaults_resolve_to_shipped_folders():
    for name in [*(adapter_config_folder(a) for a in FIRST_PARTY), DINOV3_CONFIG_FOLDER]:
        assert _resolve_folder(None, name, None, "--model") == str(SHIPPED_CONFIGS_DIR / name)


def test_a_default_model_that_does_not_ship_is_an_error_naming_the_flag():
    # the example plugins (smolvlm) ship no config
    missing = [adapter_config_folder(info.name) for info in list_adapters() if info.cls.default_model not in SHIPPED]
    for folder in [*missing, "NotShipped-1B"]:
        with pytest.raises(FileNotFoundError, match="--model: no shipped config"):
            _resolve_folder(None, folder, None, "--model")


@given(org=st.sampled_from(["Qwen", "facebook", "a-b"]), name=st.from_regex(r"[A-Za-z0-9.\-]{1,20}", fullmatch=True))
def test_folder_name_is_the_part_after_the_organisation(org, name):
    assert folder_name(f"{org}/{name}") == folder_name(name) == name


def test_configs_dir_and_model_override_the_shipped_default(tmp_path):
    (tmp_path / "Qwen3.5-0.8B").mkdir()
    (tmp_path / "Qwen3.5-0.8B" / "config.json").write_text("{}")
    assert _resolve_folder(None, "Qwen3.5-0.8B", str(tmp_path), "--model") == str(tmp_path / "Qwen3.5-0.8B")
    assert _resolve_folder(str(tmp_path / "Qwen3.5-0.8B"), "x", None, "--model") == str(tmp_path / "Qwen3.5-0.8B")
    with pytest.raises(FileNotFoundError, match="--vision-model: no config.json"):
        _resolve_folder(None, DINOV3_CONFIG_FOLDER, str(tmp_path), "--vision-model")


@settings(max_examples=25, deadline=None)
@given(st.text(min_size=1, max_size=30).filter(lambda s: s not in SHIPPED and s not in SHIPPED.values()))
def test_an_unknown_name_is_an_error_listing_what_ships(name):
    with pytest.raises(FileNotFoundError, match="no shipped config") as err:
        shipped_config_folder(name)
    assert "Qwen/Qwen3.5-0.8B" in str(err.value)


def test_the_bench_cli_defaults_to_the_shipped_configs():
    import argparse

    from wamcore.cli import cmd_bench

    parser = argparse.ArgumentParser()
    cmd_bench.register(parser.add_subparsers())
    assert parser.parse_args(["bench", "--out", "x"]).configs_dir is None


def test_the_wheel_contains_the_shipped_configs(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True, cwd=tmp_path)
    (wheel,) = tmp_path.glob("wamcore-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    want = {f"wamcore/configs/{p.relative_to(SHIPPED_CONFIGS_DIR).as_posix()}"
            for p in SHIPPED_CONFIGS_DIR.glob("*/*.json")}
    assert len(want) == 8 and want <= names
    assert "wamcore/configs/__init__.py" in names


#: paths of the development machine (spelled in parts, so this file does not name them itself)
DEV_PATHS = ("/" + "work/", "/" + "root/", "/" + "home/", "shared" + "/configs", "../" + "shared", "/tmp/" + "pytest-")


def _tracked_files() -> list[Path]:
    """Every file git tracks (CI runs in a clone); outside a checkout, every file under the root."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        return [ROOT / n for n in out.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", "runs", "__pycache__"}
        return [p for p in ROOT.rglob("*") if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]


def dev_path_hits(files) -> list[str]:
    hits = []
    for path in files:
        data = path.read_bytes() if path.is_file() else b""
        if b"\0" in data[:8192]:  # binary (parquet, safetensors, png, mp4)
            continue
        text = data.decode("utf-8", errors="replace")
        hits += [f"{path.relative_to(ROOT)}: {b}" for b in DEV_PATHS if b in text]
    return hits


def test_no_development_machine_path_in_any_tracked_text_file():
    """Code, tests, docs, the READMEs and every committed result (JSON included)."""
    files = _tracked_files()
    assert any(p.suffix == ".json" and "results" in p.parts for p in files)  # results are covered
    assert not dev_path_hits(files), dev_path_hits(files)


def test_the_path_guard_finds_a_path_in_a_result(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "x.json").write_text(json.dumps({"model": "/" + "work/shared" + "/configs/Qwen3.5-0.8B"}))
    (tmp_path / "results" / "w.safetensors").write_bytes(b"\0\0/" + b"work/")  # binary: not text
    assert dev_path_hits([tmp_path / "results" / "x.json", tmp_path / "results" / "w.safetensors"]) == [
        f"results/x.json: {DEV_PATHS[0]}", f"results/x.json: {DEV_PATHS[3]}"]


def test_a_benchmark_result_names_shipped_configs_by_their_package_path(tmp_path):
    from wamcore.bench.latency import _portable, recorded_name

    folder = str(shipped_config_folder("Qwen3.5-0.8B"))
    assert recorded_name(folder) == "wamcore/configs/Qwen3.5-0.8B"
    assert recorded_name(str(tmp_path)) == str(tmp_path)  # a folder the user gave stays as given
    cfg = _portable({"backbone": {"model": folder}, "vision": {"model": None}})
    assert cfg == {"backbone": {"model": "wamcore/configs/Qwen3.5-0.8B"}, "vision": {"model": None}}
