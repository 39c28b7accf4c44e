#!/usr/bin/env bash
# Install molDT and its dependencies into the current Python environment.
#
#   bash scripts/setup.sh          # the package and what the main job needs
#   bash scripts/setup.sh test     # ... plus what the test suite needs
#
# PyTorch comes first, because a plain `pip install torch` on Linux pulls a multi-gigabyte
# CUDA build. With an NVIDIA GPU (nvidia-smi answers) that build is what you want; without
# one, a CPU build is taken: a CPU wheel that pip already sees locally (find-links) if there
# is one, else PyTorch's CPU wheel index (override with TORCH_INDEX_URL). An existing torch
# install is kept as it is.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
extra=""
[ "${1:-}" = "test" ] && extra="[test]"

if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then
    "$PY" -m pip install "torch>=2.2"
  else
    tmp=$(mktemp -d)
    # A local CPU wheel (no index is asked): pip's configured find-links only.
    if "$PY" -m pip download --no-deps --no-index --only-binary :all: -d "$tmp" \
        "torch>=2.2" >/dev/null 2>&1 && ls "$tmp"/torch-*+cpu-*.whl >/dev/null 2>&1; then
      "$PY" -m pip install "$tmp"/torch-*+cpu-*.whl
    else
      "$PY" -m pip install "torch>=2.2" \
        --index-url "${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}" \
        --extra-index-url https://pypi.org/simple
    fi
    rm -rf "$tmp"
  fi
fi
"$PY" -m pip install -e ".${extra}"
