#!/usr/bin/env bash
# Install the Google Research Football extra (gfootball 2.10.2) into the active virtual env.
#
# Steps (each skipped when already done, so a second run takes a few seconds):
#   1. Debian build/run-time packages (apt-get update once, only when one is missing).
#   2. psutil, six, gym==0.25.2 (gfootball's undeclared / old-API dependencies).
#   3. gfootball: built once into a wheel cache outside the repository
#      (${SB3_RPMAT_CACHE:-$HOME/.cache/sb3-rpmat}/wheels, about 4 minutes of C++ build),
#      then installed from that wheel on every later run, in any fresh venv.
#
# Usage:  . .venv/bin/activate && bash scripts/install_football.sh
# Env:    SB3_RPMAT_CACHE  cache root (default ~/.cache/sb3-rpmat)
#         PYTHON           interpreter to install into (default: python of the active venv)
set -euo pipefail

GFOOTBALL_VERSION=2.10.2
PY=${PYTHON:-python}
CACHE=${SB3_RPMAT_CACHE:-$HOME/.cache/sb3-rpmat}
# One wheel folder per interpreter: the engine links against that Python's Boost.Python.
PYTAG=$("${PYTHON:-python}" -c 'import sys; print(f"cp{sys.version_info[0]}{sys.version_info[1]}")')
WHEELS="$CACHE/wheels/$PYTAG"

if [[ -z "${VIRTUAL_ENV:-}" && -z "${PYTHON:-}" ]]; then
    echo "install_football.sh: activate the project's venv first (. .venv/bin/activate) or set PYTHON" >&2
    exit 1
fi

# Already installed and importable: nothing to do.
if "$PY" - <<EOF 2>/dev/null
import importlib.metadata as m, sys
sys.exit(0 if m.version("gfootball") == "$GFOOTBALL_VERSION" and m.version("gym") == "0.25.2" else 1)
EOF
then
    if "$PY" -c "import gfootball.env" 2>/dev/null; then
        echo "gfootball $GFOOTBALL_VERSION already installed in $("$PY" -c 'import sys; print(sys.prefix)')"
        exit 0
    fi
fi

# 1. Debian packages (build tools and the engine's SDL / OpenGL / Boost libraries).
DEB_PACKAGES=(git cmake build-essential libgl1-mesa-dev libsdl2-dev libsdl2-image-dev libsdl2-ttf-dev
    libsdl2-gfx-dev libboost-thread-dev libboost-system-dev libboost-filesystem-dev
    libboost-python-dev libegl-dev)
missing=()
for p in "${DEB_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
    SUDO=""
    [[ $(id -u) -ne 0 ]] && SUDO="sudo"
    echo "installing Debian packages: ${missing[*]}"
    mkdir -p "$CACHE"
    log="$CACHE/apt-football.log"
    if ! { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq \
        --no-install-recommends "${missing[@]}"; } >"$log" 2>&1; then
        tail -n 30 "$log" >&2
        echo "install_football.sh: apt-get failed (full log: $log)" >&2
        exit 1
    fi
fi

# 2. Python dependencies gfootball needs at build and run time (gym 0.26 breaks its reset).
"$PY" -m pip install -q psutil six "gym==0.25.2"

# 3. The wheel: build once (no build isolation: its setup.py imports psutil), reuse afterwards.
mkdir -p "$WHEELS"
shopt -s nullglob
wheels=("$WHEELS"/gfootball-"$GFOOTBALL_VERSION"-*.whl)
if ((${#wheels[@]} == 0)); then
    echo "building the gfootball $GFOOTBALL_VERSION wheel into $WHEELS (a few minutes)"
    start=$SECONDS
    "$PY" -m pip wheel -q --no-build-isolation --no-deps "gfootball==$GFOOTBALL_VERSION" -w "$WHEELS"
    echo "built in $((SECONDS - start)) s"
    wheels=("$WHEELS"/gfootball-"$GFOOTBALL_VERSION"-*.whl)
fi
# With its dependencies (pygame, opencv-python, scipy, absl-py); gym 0.25.2 is already there.
"$PY" -m pip install -q "${wheels[0]}"
"$PY" -c "import gfootball.env" && echo "gfootball $GFOOTBALL_VERSION installed from ${wheels[0]}"
