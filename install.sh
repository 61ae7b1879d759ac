#!/usr/bin/env bash
# Set up kittishape on a fresh machine: a virtual environment in .venv with the CPU build of torch.
#   bash install.sh            (VENV=path to put the environment elsewhere)
set -euo pipefail
cd "$(dirname "$0")"
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}

# open3d imports only with libusb-1.0 present (Debian package libusb-1.0-0)
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=$([ "$(id -u)" = 0 ] && echo "" || echo sudo)
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0
  else
    echo "install.sh: please install libusb-1.0 (needed by open3d)" >&2
    exit 1
  fi
fi

"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
# torch first and pinned: an unpinned torch resolves to multi-GB CUDA wheels
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[dev]"
"$VENV/bin/kittishape" --version
echo "kittishape installed in $VENV (activate: source $VENV/bin/activate)"
