#!/usr/bin/env bash
# Install what labelkit needs into ./.venv: Debian libraries when run as root, then
# the Python packages. Usage: scripts/setup.sh [EXTRAS], e.g. scripts/setup.sh dev,torch
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
debs=(libegl1 libegl-mesa0 libgl1-mesa-dri libusb-1.0-0 libgomp1)

missing=()
for d in "${debs[@]}"; do
  dpkg-query -W -f='${Status}' "$d" 2>/dev/null | grep -q "install ok installed" || missing+=("$d")
done
if ((${#missing[@]})); then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: missing Debian packages (run as root, or: sudo apt-get install ${missing[*]})." >&2
    echo "setup: without them PyBullet falls back to the slower TinyRenderer and open3d may not load." >&2
  fi
fi

python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch is pinned: 2.13.0 is the CPU build this machine class provides.
if [ -n "$extras" ]; then
  .venv/bin/python -m pip install -q -e ".[$extras]"
else
  .venv/bin/python -m pip install -q -e .
fi
echo "setup: ready (.venv, extras: ${extras:-none})"
