#!/usr/bin/env bash
# Copy what a finished run leaves worth committing (evaluations.npz, config.yml, command.txt; no zips)
# into results/<group>/seeds/<algo>_s<seed>/, then rebuild the group's report from every run committed there
# (so the report is the repo's: `python evaluate.py --report results/<group>/seeds/* --out results/<group>`).
# Usage: bash experiments/collect_runs.sh GROUP LOGDIR   (LOGDIR holds <algo>/<env>_<k>/ run folders)
# Finished = its final <env>.zip holds config.yml's n_timesteps (experiment.is_finished), so a run folder
# copied and resumed to a larger total is left out until the resumed run ends.
set -euo pipefail
group=$1 logs=$2
PY=${PY:-.venv/bin/python}
"$PY" -c 'import sys; from sb3_rpmat.experiment import is_finished
print("\n".join(d for d in sys.argv[1:] if is_finished(d)))' "$logs"/*/*/ |
while IFS= read -r run; do
    [ -f "$run/evaluations.npz" ] || continue
    algo=$(basename "$(dirname "$run")")
    seed=$(sed -n 's/^seed: //p' "$run/config.yml")
    out=results/$group/seeds/${algo}_s$seed
    mkdir -p "$out"
    cp "$run/evaluations.npz" "$run/config.yml" "$out/"
    if [ -f "$run/command.txt" ]; then cp "$run/command.txt" "$out/"; fi
done
"$PY" evaluate.py --report "results/$group"/seeds/* --out "results/$group"
