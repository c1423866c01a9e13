#!/usr/bin/env bash
# Install what plantfuse-station needs on a fresh Debian machine: the system library Open3D
# and pyusb load (libusb), then the package with its test extras. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: libusb-1.0 is missing and apt-get is not available; install libusb-1.0 by hand" >&2
  fi
fi
python3 -m pip install --quiet --disable-pip-version-check -e ".[test,lint]"
