#!/usr/bin/env bash
# open3d's wheel links against libusb-1.0 (`import open3d` fails without it).
# Install it from Debian's packages when it is missing, and say so.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
echo "[setup] libusb-1.0-0 is missing (open3d needs it); installing it with apt-get" >&2
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq >/dev/null
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
echo "[setup] libusb-1.0-0 installed" >&2
