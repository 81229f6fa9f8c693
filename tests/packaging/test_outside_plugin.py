"""A third-party plugin, installed from wheels, passes the shipped contract suite outside
any checkout: ``pytest --pyargs wamcore.contract --adapter smolvlm`` in a fresh venv.

The example plugin is copied to a temporary folder first, so its wheel is built from a
tree that is not inside this repository (as a third-party author's would be). The fresh
venv sees the base interpreter's heavy packages (torch, transformers, pytest, ...) through
``--system-site-packages``; wamcore and the plugin come only from the wheels.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PLUGIN = ROOT / "examples" / "wamcore-smolvlm"


def _base_python() -> str:
    for name in ("python3", "python"):
        cand = Path(sys.base_prefix) / "bin" / name
        if cand.exists():
            return str(cand)
    raise RuntimeError(f"no interpreter found under {sys.base_prefix}")


def _run(cmd, cwd, env=None, check=True) -> subprocess.CompletedProcess:
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, env=env)
    if check and out.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} failed:\n{out.stdout[-4000:]}\n{out.stderr[-4000:]}")
    return out


def test_outside_plugin_passes_the_shipped_suite(tmp_path):
    base = _base_python()
    probe = _run([base, "-c", "import importlib.util as u; print(u.find_spec('wamcore') is None)"], cwd=tmp_path)
    assert probe.stdout.strip() == "True", f"the base interpreter {base} already has wamcore; this test needs one without"

    src = tmp_path / "wamcore-smolvlm"
    shutil.copytree(PLUGIN, src, ignore=shutil.ignore_patterns("*.egg-info", "build", "__pycache__"))
    house = tmp_path / "wheels"
    for project in (ROOT, src):
        _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", house, project],
             cwd=tmp_path)
    assert sorted(w.name.split("-")[0] for w in house.glob("*.whl")) == ["wamcore", "wamcore_smolvlm"]

    venv = tmp_path / "venv"
    # without its own pip and setuptools, so the base's newer setuptools is not shadowed
    _run([base, "-m", "venv", "--system-site-packages", "--without-pip", venv], cwd=tmp_path)
    py = venv / "bin" / "python"
    _run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--find-links", house,
          "wamcore", "wamcore-smolvlm"], cwd=tmp_path)

    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "WAMCORE_ADAPTERS", "VIRTUAL_ENV")}
    where = _run([py, "-c", "import wamcore, wamcore_smolvlm; print(wamcore.__file__); print(wamcore_smolvlm.__file__)"],
                 cwd=work, env=env)
    for line in where.stdout.split():
        assert str(venv) in line and str(ROOT) not in line, f"imported from outside the fresh venv: {line}"

    # default verbosity: -q would drop the report header this test reads
    res = _run([py, "-m", "pytest", "--pyargs", "wamcore.contract", "--adapter", "smolvlm",
                "-p", "no:cacheprovider"], cwd=work, env=env, check=False)
    text = res.stdout + res.stderr
    assert res.returncode == 0, f"contract suite failed outside the checkout:\n{text[-6000:]}"
    assert "wamcore adapter: smolvlm 0.1.0 (wamcore-smolvlm), backbone SmolVLMModel" in text
    assert "9 passed" in text
