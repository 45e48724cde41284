#!/usr/bin/env bash
# Copy what a finished run (its final <env>.zip written) leaves worth committing (evaluations.npz, config.yml, command.txt; no
# zips) into results/<group>/seeds/<algo>_s<seed>/, then rebuild the group's report from every run committed there
# (so the report is the repo's: `python evaluate.py --report results/<group>/seeds/* --out results/<group>`).
# Usage: bash experiments/collect_runs.sh GROUP LOGDIR   (LOGDIR holds <algo>/<env>_<k>/ run folders)
set -euo pipefail
group=$1 logs=$2
PY=${PY:-.venv/bin/python}
for run in "$logs"/*/*/; do
    [ -f "$run/evaluations.npz" ] && [ -f "$run/config.yml" ] || continue
    [ -f "$run/$(sed -n 's/^env: //p' "$run/config.yml").zip" ] || continue
    algo=$(basename "$(dirname "$run")")
    seed=$(sed -n 's/^seed: //p' "$run/config.yml")
    out=results/$group/seeds/${algo}_s$seed
    mkdir -p "$out"
    cp "$run/evaluations.npz" "$run/config.yml" "$out/"
    [ -f "$run/command.txt" ] && cp "$run/command.txt" "$out/"
done
"$PY" evaluate.py --report "results/$group"/seeds/* --out "results/$group"
