#!/usr/bin/env bash
# Install what plantfuse-station needs on a fresh Debian machine: the system library Open3D
# and pyusb load (libusb), then the package with its test extras. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
# libusb (Open3D, pyusb); chromium + chromedriver: the page tests drive a real headless browser;
# cloudcompare: the PLY test loads the products with CloudCompare's command line (offscreen);
# gdal-bin: the cube test opens the ENVI cube with gdalinfo / gdallocationinfo
APT_PKGS=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || APT_PKGS+=(libusb-1.0-0)
command -v chromium >/dev/null 2>&1 || APT_PKGS+=(chromium)
command -v chromedriver >/dev/null 2>&1 || APT_PKGS+=(chromium-driver)
command -v CloudCompare >/dev/null 2>&1 || APT_PKGS+=(cloudcompare)
command -v gdalinfo >/dev/null 2>&1 || APT_PKGS+=(gdal-bin)
if [ "${#APT_PKGS[@]}" -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${APT_PKGS[@]}" >/dev/null
  else
    echo "setup: ${APT_PKGS[*]} missing and apt-get is not available; install them by hand" >&2
  fi
fi
python3 -m pip install --quiet --disable-pip-version-check -e ".[test,lint]"
