#!/usr/bin/env bash
# Debian packages a fresh machine lacks: open3d needs libusb-1.0 and OpenGL/OpenMP runtimes.
set -euo pipefail
needed=(libusb-1.0-0 libgl1 libgomp1)
missing=()
for pkg in "${needed[@]}"; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing Debian packages: ${missing[*]}" >&2
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
