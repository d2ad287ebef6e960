#!/usr/bin/env bash
# Set up frepd for development on a fresh machine: the system packages its tests need
# (Debian's Chromium and its driver, for the browser test of the viewer) and a virtual
# environment in .venv with frepd and the extras its tests exercise (meshers, test tools,
# Ray for sweeps, NVIDIA Newton for the peer benchmark).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1; then
        echo "setup: installing Chromium and its driver with apt (for the viewer's browser test)"
        SUDO=""
        if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
        $SUDO apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium chromium-driver >/dev/null
    else
        echo "setup: Chromium not found and no apt-get; the viewer's browser test will be skipped" >&2
    fi
fi
echo "setup: installing frepd and its extras into .venv (TetGen, fTetWild, Ray, NVIDIA Newton, test tools)"
python3 -m venv .venv
.venv/bin/pip install -q -e '.[tetgen,ftetwild,test,cluster,peers]'
echo "setup: done; run the tests with .venv/bin/python -m pytest -q"
