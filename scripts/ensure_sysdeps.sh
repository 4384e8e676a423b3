#!/usr/bin/env bash
# System packages from Debian, installed when missing (and said so):
# - libusb-1.0-0: open3d's wheel links against it (`import open3d` fails without it);
# - chromium: the headless browser tests/viewer/test_viewer.py drives `pointweave view` with (optional: without it
#   that one test skips with the reason, so a failed install only warns).
set -euo pipefail
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
updated=0
apt_install() {
    if [ "$updated" -eq 0 ]; then
        $SUDO apt-get update -qq >/dev/null
        updated=1
    fi
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "[setup] libusb-1.0-0 is missing (open3d needs it); installing it with apt-get" >&2
    apt_install libusb-1.0-0
    echo "[setup] libusb-1.0-0 installed" >&2
fi
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    echo "[setup] chromium is missing (the viewer's browser test needs it); installing it with apt-get" >&2
    if apt_install chromium; then
        echo "[setup] chromium installed" >&2
    else
        echo "[setup] warning: chromium could not be installed; tests/viewer/test_viewer.py's browser test will skip" >&2
    fi
fi
