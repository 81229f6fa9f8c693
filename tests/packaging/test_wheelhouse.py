"""The extras mechanism, proven with real wheels: ``pip install 'wamcore[qwen35]'`` from a
local wheelhouse into a fresh virtual environment discovers exactly the qwen35 adapter.

The fresh venv sees the base interpreter's heavy packages (torch, transformers, ...) through
``--system-site-packages``; wamcore and the adapters themselves come only from the wheels.
"""

import json
import os
import zipfile
from pathlib import Path

import pytest
from wheel_helpers import ROOT, build_wheels, fresh_venv, run

PROJECTS = {"wamcore": ROOT, **{f"wamcore-{n}": ROOT / "adapters" / n for n in ("qwen3vl", "qwen35", "minicpmv")}}


def _metadata(wheel: Path) -> str:
    with zipfile.ZipFile(wheel) as zf:
        name = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
        return zf.read(name).decode()


@pytest.fixture(scope="module")
def wheelhouse(tmp_path_factory) -> Path:
    house = tmp_path_factory.mktemp("wheelhouse")
    build_wheels(PROJECTS.values(), house)
    return house


def test_wheels_declare_the_extras(wheelhouse):
    wheels = {w.name.split("-")[0]: w for w in wheelhouse.glob("*.whl")}
    assert set(wheels) == {"wamcore", "wamcore_qwen3vl", "wamcore_qwen35", "wamcore_minicpmv"}
    meta = _metadata(wheels["wamcore"])
    for extra in ("qwen3vl", "qwen35", "minicpmv", "libero", "dev", "all"):
        assert f"Provides-Extra: {extra}" in meta
    assert 'Requires-Dist: wamcore-qwen35==0.1.0; extra == "qwen35"' in meta
    adapter_meta = _metadata(wheels["wamcore_qwen35"])
    assert "Requires-Dist: wamcore>=0.1.0" in adapter_meta


def test_extra_installs_and_discovers_exactly_that_adapter(wheelhouse, tmp_path):
    py = fresh_venv(tmp_path)
    venv = py.parents[1]
    run([str(py), "-m", "pip", "install", "-q", "--no-index", "--find-links", str(wheelhouse), "wamcore[qwen35]"],
        cwd=tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "WAMCORE_ADAPTERS")}
    listed = run([str(venv / "bin" / "wamcore"), "adapters", "--json"], cwd=tmp_path, env=env)
    got = json.loads(listed.stdout)
    assert [a["name"] for a in got["adapters"]] == ["qwen35"]
    assert got["adapters"][0]["distribution"] == "wamcore-qwen35"
    assert got["failures"] == []
    freeze = run([str(py), "-m", "pip", "list", "--format=json", "--local"], cwd=tmp_path, env=env)
    local = {p["name"].lower() for p in json.loads(freeze.stdout)}
    assert {"wamcore", "wamcore-qwen35"} <= local
    assert not ({"wamcore-qwen3vl", "wamcore-minicpmv"} & local)
