#!/usr/bin/env bash
# Installs everything poserefine needs into ./.venv: the Debian library open3d links against, torch pinned first
# (an unpinned torch pulls a multi-GB CUDA build), then the package with its test extra.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
elif ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e ".[test]"
echo "poserefine installed in $(pwd)/.venv"
