#!/usr/bin/env bash
# Set up a fresh machine: system packages for offscreen MuJoCo rendering and Chromium (the
# rollout report's browser tests, wamcore report --screenshot), the pinned heavy
# dependencies in the base interpreter, and .venv (which sees them) with wamcore, the three
# first-party adapters and the example adapter installed editable.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"

if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  need=""
  for p in libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libglib2.0-0 chromium chromium-driver; do
    dpkg -s "$p" >/dev/null 2>&1 || need="$need $p"
  done
  if [ -n "$need" ]; then
    echo "[setup] apt-get install$need"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $need >/dev/null
  fi
fi

echo "[setup] pinned dependencies into $($PY -c 'import sys; print(sys.prefix)')"
# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
"$PY" -m pip install -q --disable-pip-version-check torch==2.13.0
"$PY" -m pip install -q --disable-pip-version-check -r scripts/requirements.txt
# openpi's client, for the interop tests: --no-deps, as its metadata asks numpy<2 (it runs on numpy 2)
"$PY" -m pip install -q --disable-pip-version-check --no-deps openpi-client==0.1.2 dm-tree==0.1.10 "wrapt>=1.14"

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv (with the base interpreter's packages visible)"
  "$PY" -m venv --system-site-packages .venv
fi
pkgs=(-e . -e adapters/qwen3vl -e adapters/qwen35 -e adapters/minicpmv)
for ex in examples/wamcore-*/pyproject.toml; do  # the plugin template is a skeleton: not installed
  [ -f "$ex" ] && pkgs+=(-e "$(dirname "$ex")")
done
echo "[setup] installing wamcore and adapters into .venv"
.venv/bin/pip install -q --disable-pip-version-check --no-build-isolation "${pkgs[@]}"
.venv/bin/wamcore adapters
