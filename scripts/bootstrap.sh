#!/usr/bin/env bash
# Creates the local virtual environment from the pinned requirements and installs binseg into it.
# System libraries: Open3D needs libusb-1.0; the label-editor browser tests need Debian's chromium.
set -euo pipefail
python=${1:-python3}
venv=${2:-.venv}

missing=()
ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 || missing+=(libusb-1.0-0)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: installing system packages: ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null \
      || echo "bootstrap: could not install ${missing[*]}; run: sudo apt-get install ${missing[*]}"
  else
    echo "bootstrap: missing system packages; run: sudo apt-get install ${missing[*]}"
  fi
fi

[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check -r requirements.txt
"$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
