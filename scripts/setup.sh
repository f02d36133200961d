#!/usr/bin/env bash
# Sets citrusmap up on a fresh Debian machine (run as root, or with sudo available):
#  - Debian packages: libusb-1.0-0 (open3d needs it), libgl1 and libgomp1 (open3d's renderer and OpenMP);
#  - a virtual environment in ./.venv with citrusmap installed editable and its test extras.
# Idempotent: running it again only re-checks what is there.
set -euo pipefail
cd "$(dirname "$0")/.."
need_apt=()
for pkg in libusb-1.0-0 libgl1 libgomp1; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# the package versions the docs' figures were measured with (configs/constraints.txt), unless
# CITRUSMAP_UNPINNED=1 asks for the newest that pyproject.toml allows
PIN=(-c configs/constraints.txt)
[ "${CITRUSMAP_UNPINNED:-0}" = "1" ] && PIN=()
.venv/bin/python -m pip install -q -e '.[test]' "${PIN[@]}"
echo "citrusmap is set up in $(pwd)/.venv  (run: .venv/bin/citrusmap --help)"
