"""Helpers for the packaging tests: real wheels installed into fresh virtual environments."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def base_python() -> str:
    """The interpreter this venv was made from: a fresh venv must not see this checkout."""
    for name in ("python3", "python"):
        cand = Path(sys.base_prefix) / "bin" / name
        if cand.exists():
            return str(cand)
    raise RuntimeError(f"no interpreter found under {sys.base_prefix}")


def run(cmd, cwd, env=None, check=True) -> subprocess.CompletedProcess:
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, env=env)
    if check and out.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} failed:\n{out.stdout[-4000:]}\n{out.stderr[-4000:]}")
    return out


def build_wheels(projects, house: Path) -> None:
    """Wheels of each project folder, without dependencies, into ``house``."""
    house.mkdir(parents=True, exist_ok=True)
    for project in projects:
        run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", house, project],
            cwd=house)


def fresh_venv(folder: Path) -> Path:
    """A venv at ``folder / "venv"`` over a base interpreter without wamcore; its python."""
    base = base_python()
    probe = run([base, "-c", "import importlib.util as u; print(u.find_spec('wamcore') is None)"], cwd=folder)
    assert probe.stdout.strip() == "True", f"the base interpreter {base} already has wamcore; this test needs one without"
    venv = folder / "venv"
    # without its own pip and setuptools, so the base's newer setuptools is not shadowed
    run([base, "-m", "venv", "--system-site-packages", "--without-pip", venv], cwd=folder)
    return venv / "bin" / "python"
