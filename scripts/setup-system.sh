#!/usr/bin/env bash
# System packages drystone's stack needs on Debian/Ubuntu: open3d-cpu links against libusb-1.0.
# With --test, also what the test suite's browser test of the viewer needs: chromium and its driver.
# Installs only what is missing; uses sudo when not root. Other systems: install them yourself.
set -euo pipefail
packages=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    packages+=(libusb-1.0-0)
fi
if [ "${1:-}" = "--test" ]; then
    command -v chromium >/dev/null 2>&1 || packages+=(chromium)
    command -v chromedriver >/dev/null 2>&1 || packages+=(chromium-driver)
fi
if [ ${#packages[@]} -eq 0 ]; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "drystone: please install ${packages[*]} with your system's package manager" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${packages[@]}"
