#!/usr/bin/env bash
# One-shot set-up on a fresh Debian/Ubuntu machine: system libraries for headless MuJoCo (EGL on Mesa llvmpipe)
# and Chromium (browser tests), then a virtual environment in .venv with the project installed editable.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libegl1 libgl1-mesa-dri libopengl0)
APT_PACKAGES+=(chromium)  # headless browser for tests/e2e (Playwright drives /usr/bin/chromium; no `playwright install`)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if ((${#missing[@]})); then
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
  echo "setup: installing system packages: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# torch first, pinned, so nothing later can pull a CUDA build.
.venv/bin/pip install -q --disable-pip-version-check torch==2.13.0
.venv/bin/pip install -q --disable-pip-version-check -e ".[dev]"
echo "setup: ready (.venv)"
