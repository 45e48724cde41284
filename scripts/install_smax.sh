#!/usr/bin/env bash
# Install the SMAX extra (jaxmarl 0.2.0, JAX on the CPU) into the active virtual env.
#
# gymnax is pinned to 0.0.9: jaxmarl needs it only as a dependency, and gymnax 1.x caps
# gymnasium below 1.4 (1.0.x even below 1.2), which would downgrade the gymnasium the project
# runs on. Nothing else that is installed changes (torch and numpy stay as they are).
# About 1 GB of wheels (jaxlib is most of it); a second run returns in a second.
#
# Usage:  . .venv/bin/activate && bash scripts/install_smax.sh
# Env:    PYTHON   interpreter to install into (default: python of the active venv)
set -euo pipefail

JAXMARL_VERSION=0.2.0
GYMNAX_VERSION=0.0.9
PY=${PYTHON:-python}

if [[ -z "${VIRTUAL_ENV:-}" && -z "${PYTHON:-}" ]]; then
    echo "install_smax.sh: activate the project's venv first (. .venv/bin/activate) or set PYTHON" >&2
    exit 1
fi

if "$PY" - <<PYEOF 2>/dev/null
import importlib.metadata as m, sys
sys.exit(0 if m.version("jaxmarl") == "$JAXMARL_VERSION" else 1)
PYEOF
then
    echo "jaxmarl $JAXMARL_VERSION already installed in $("$PY" -c 'import sys; print(sys.prefix)')"
    exit 0
fi

"$PY" -m pip install -q "jaxmarl==$JAXMARL_VERSION" "gymnax==$GYMNAX_VERSION"
JAX_PLATFORMS=cpu "$PY" -c "import jaxmarl.environments.smax" >/dev/null
echo "jaxmarl $JAXMARL_VERSION installed (jax $("$PY" -c "import importlib.metadata as m; print(m.version('jax'))"), CPU)"
