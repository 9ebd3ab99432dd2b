#!/usr/bin/env bash
# Create .venv on first use: system libraries for headless EGL (where missing and
# installable), the CPU torch wheel first, then the project in editable mode.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
EXTRAS=${EXTRAS:-dev}
PYTHON=${PYTHON:-python3}

need_egl=0
for lib in libEGL.so.1 libGL.so.1; do
    ldconfig -p 2>/dev/null | grep -q "$lib" || need_egl=1
done
[ -e /usr/share/glvnd/egl_vendor.d/50_mesa.json ] || need_egl=1
if [ "$need_egl" = 1 ]; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        echo "[setup] installing Debian libraries for headless EGL"
        apt-get update -qq || true
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1-mesa-dri libegl-mesa0 libgl1 >/dev/null
    else
        echo "[setup] warning: EGL libraries missing and apt-get unavailable (or not root);"
        echo "[setup]          install libegl1 libgl1-mesa-dri libegl-mesa0 for headless rendering"
    fi
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# torch first: the pinned CPU wheel (a looser spec would pull a multi-GB CUDA build).
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[$EXTRAS]"
touch "$VENV/.installed"
echo "[setup] done: $VENV"
