#!/usr/bin/env bash
# Does a fresh install of the newest versions setup.cfg allows still pass the quick suite?
#
# Builds a scratch venv WITHOUT constraints.txt (torch stays pinned to the CPU build, also
# against the eager upgrade: an unpinned torch is a multi-GB CUDA download), installs the package with its test, sweep and video
# extras, prints every package whose version differs from the lock, then runs the quick suite.
# Exit status: the suite's. It never touches .venv or constraints.txt; CI runs it without
# letting it fail the build (make upgrade-check), so drift is reported before it breaks a clone.
#
# Usage:  bash scripts/upgrade_check.sh            (venv in ${UPGRADE_VENV:-.venv-upgrade})
#         TESTS=tests/test_envs.py bash scripts/upgrade_check.sh   (a part of the suite)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${UPGRADE_VENV:-.venv-upgrade}
PY=${PY:-python3}
TORCH=${TORCH:-torch==2.13.0}
MARKERS=${MARKERS:-not slow and not sweep}   # pytest -m expression of the suite to run
TESTS=${TESTS:-}                               # test files / node ids (default: the whole suite)

rm -rf "$VENV"
"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "$TORCH"
# torch stays where it is (an eager upgrade would fetch a multi-GB CUDA build); all else: newest
only_torch=$(mktemp)
trap 'rm -f "$only_torch"' EXIT
echo "$TORCH" > "$only_torch"
PIP_CONSTRAINT="$only_torch" "$VENV/bin/python" -m pip install -q --upgrade --upgrade-strategy eager -e ".[test,sweep,video]"

echo "== versions that differ from constraints.txt (lock -> newest allowed) =="
"$VENV/bin/python" - <<'PYEOF'
import importlib.metadata as md
import re

lock = {}
for line in open("constraints.txt"):
    line = line.split("#", 1)[0].strip()
    if "==" in line:
        name, version = line.split("==", 1)
        lock[re.sub(r"[-_.]+", "-", name).lower()] = version.strip()
drift = []
for dist in md.distributions():
    name = re.sub(r"[-_.]+", "-", dist.metadata["Name"]).lower()
    if name in lock and lock[name] != dist.version.split("+")[0]:
        drift.append(f"  {name}: {lock[name]} -> {dist.version}")
print("\n".join(sorted(drift)) if drift else "  none")
PYEOF

echo "== quick suite on the newest versions =="
# shellcheck disable=SC2086  # TESTS is a list of paths
"$VENV/bin/python" -m pytest -n 2 -q -m "$MARKERS" $TESTS
