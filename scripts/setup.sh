#!/usr/bin/env bash
# Set up drrreg on a fresh Debian/Ubuntu machine: system GL libraries, then a
# virtual environment in .venv with drrreg and its test tools installed.
#
#   bash scripts/setup.sh            # idempotent; re-running is cheap
#
# System packages: Mesa's OSMesa (libosmesa6) and EGL (libegl1, libgl1-mesa-dri)
# give headless OpenGL without a display or GPU.  They are installed with
# apt-get when missing (as root, or through sudo when available).
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
for pkg in libosmesa6 libegl1 libgl1-mesa-dri libglapi-mesa; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
    if [ "$(id -u)" -eq 0 ]; then sudo=""; elif command -v sudo >/dev/null; then sudo="sudo"; else
        echo "drrreg setup: please install these Debian packages as root: ${need[*]}" >&2; exit 1
    fi
    echo "drrreg setup: installing ${need[*]}"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

python=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$python" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -m drrreg.render --check
