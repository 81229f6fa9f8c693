#!/usr/bin/env bash
# Make the peer environment: a separate virtual environment (default .venv-peers/, gitignored)
# with LeRobot 0.4.4 and its own torch + torchvision pair, for training and serving LeRobot's
# ACT and Diffusion Policy beside wamcore (issue 25). It does not see or touch the main
# environment (.venv and the base interpreter's packages): LeRobot pins torch<2.11 and
# torchvision<0.26, while wamcore runs on CPU torch 2.13, beside which PyPI's torchvision does
# not load ('operator torchvision::nms does not exist').
#
#   bash benchmarks/peers/setup_venv.sh [VENV_DIR]
#
# Environment: PYTHON (default python3, must be 3.10+; 3.11 here), PEER_TORCH and
# PEER_TORCHVISION (default 2.10.0 / 0.25.0, the newest pair within LeRobot 0.4.4's pins; on
# Linux x86_64 PyPI serves only CUDA builds, so this is a multi-GB download: see
# docs/evaluate-a-lerobot-policy.md for the measured time and size). Everything runs under
# `nice -n 19`. Rerunning it on an existing venv only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV="${1:-.venv-peers}"
PY="${PYTHON:-python3}"
TORCH="${PEER_TORCH:-2.10.0}"
TORCHVISION="${PEER_TORCHVISION:-0.25.0}"
LEROBOT="${PEER_LEROBOT:-0.4.4}"
N=(nice -n 19)
t0=$(date +%s)

if [ ! -x "$VENV/bin/python" ]; then
  echo "[peers] creating $VENV (isolated: no system site packages)"
  "${N[@]}" "$PY" -m venv "$VENV"
fi
PIP=("${N[@]}" "$VENV/bin/python" -m pip --disable-pip-version-check)
"${PIP[@]}" install -q --upgrade "pip>=24"

echo "[peers] torch==$TORCH torchvision==$TORCHVISION"
"${PIP[@]}" install -q "torch==$TORCH" "torchvision==$TORCHVISION"
echo "[peers] lerobot==$LEROBOT (torch and torchvision held at the pair above)"
"${PIP[@]}" install -q "lerobot==$LEROBOT" "torch==$TORCH" "torchvision==$TORCHVISION"
# openpi's client, as scripts/setup.sh installs it (--no-deps: its metadata asks numpy<2), and
# what it and the peer server import.
"${PIP[@]}" install -q --no-deps openpi-client==0.1.2 dm-tree==0.1.10 "wrapt>=1.14"
"${PIP[@]}" install -q "websockets>=13" "msgpack>=1.0"

"$VENV/bin/python" - <<'PY'
import importlib.metadata as md
import torch, torchvision  # noqa: F401  (torchvision's C ops must load against this torch)
from torchvision.ops import nms  # noqa: F401
import lerobot  # noqa: F401
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: F401
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: F401
import openpi_client.websocket_client_policy  # noqa: F401
for name in ("lerobot", "torch", "torchvision", "openpi-client", "websockets"):
    print(f"[peers] {name}=={md.version(name)}")
PY
t1=$(date +%s)
echo "[peers] ready in $((t1 - t0)) s: $(du -sh "$VENV" | cut -f1) in $VENV"
