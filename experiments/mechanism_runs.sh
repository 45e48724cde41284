#!/usr/bin/env bash
# The runs that compare settings of RPMAT's order and role mechanism, and the SMAX runs, behind
# docs/results.md ("The order and the roles", "SMAX 2s3z", "SMAX 3s5z_vs_3s6z", "Google Research Football"). Run folders land in
# ${LOGS:-logs/mechanism}/<group>/<setting>/<algo>/<env>_<k>/.
# Usage: bash experiments/mechanism_runs.sh [order_n4|order_n4_presets|order_tokens|order_n2|order_n2_rpmat|order_n2_baselines|smax|smax_scale5|smax_controls|smax_rpmat|smax_hetero|grf|mujoco|collect|smax_protocol]
#   order_n4, order_n4_presets, order_tokens, order_n2, order_n2_rpmat, order_n2_baselines, smax, smax_scale5, smax_controls, smax_rpmat, smax_hetero, grf, mujoco: run that group's runs,
#   ${JOBS:-2} at a time (one torch thread each).
#   collect (ONLY="group ..." for some groups): copy the finished runs (evaluations.npz, config.yml,
#   command.txt, the order and role diagnostics as liveness.csv; no zips) into
#   results/<group>/seeds/<label>/<algo>_s<seed>/ (label: the algorithm, with "_<setting>" for
#   a setting other than the default) and rebuild each group's report from them, one label each;
#   a run whose evaluations.npz and config.yml were copied before is skipped (FRESH=1 copies all).
#   smax_protocol: from collected results only, the 3s5z_vs_3s6z report at the budget rule "1M steps,
#   or 2M for a seed that had not reached 0.8 by 1M" (results/smax_3s5z_vs_3s6z_protocol/).
set -euo pipefail
cd "${CODE:-$(dirname "$0")/..}"   # CODE: run the code of another checkout (e.g. one fixed commit)
PY=${PY:-.venv/bin/python}
LOGS=${LOGS:-logs/mechanism}
SEEDS=${SEEDS:-"0 1 2"}
JOBS=${JOBS:-2}

# setting name -> --hyperparams items, separated by ";" (applied to whichever algorithm runs)
declare -A SETTINGS=(
    [default]=""
    [paper]="policy_kwargs:dict(role_assign='soft', score_form='paper')"
    [hard]="policy_kwargs:dict(role_assign='hard')"
    [hard_logit]="policy_kwargs:dict(role_assign='hard', score_form='logit')"
    [paper_scale5]="policy_kwargs:dict(role_assign='soft', score_form='paper', score_scale=5.0)"
    [paper_detach]="policy_kwargs:dict(role_assign='soft', score_form='paper', encoder_rank_grad=False)"
    [raw_rank]="rank_advantage:'raw'"
    [centred]="rank_advantage:'centred'"  # the default, named so its runs stand apart from the raw ones
    [centred_detach]="policy_kwargs:dict(encoder_rank_grad=False)"  # with the default, centred, rank advantage
    [rank1e-1]="rank_coef:0.1"   # smaller rank-loss weights: at 1 its gradient on the encoder is ~14x the
    [rank1e-2]="rank_coef:0.01"  # policy loss's on SMAX (experiments/rank_gradient.py)
    [rank1e-4]="rank_coef:0.0001"  # PMAT's rank-loss weight, for rpmat
    [rankclip0.05]="clip_range_rank:0.05"  # the rank ratio clipped as SMAX's actions are (PMAT's choice)
    # ablations of rpmat's parts, over its defaults
    [norank]="rank_coef:0.0"  # no rank loss: the scorer keeps its initial, near-uniform orders
    [noroles]="distinct_coef:0.0;consist_coef:0.0;balance_coef:0.0"  # no role losses (Eq 6-7, balance)
    [balanceonly]="distinct_coef:0.0;consist_coef:0.0"  # only the usage-balance term keeps the roles apart
    # SMAX update layouts for the transformer presets (default: 5 epochs of one 3,200-sample minibatch)
    [epochs15]="n_epochs:15"  # the epochs of MAT's train_smac.sh and of PMAT's MMM2 script
    [dense]="n_epochs:10;batch_size:800;clip_range:0.2"  # 40 minibatches per update, as the mappo section's
    [clip0.2]="clip_range:0.2"  # the default layout with PPO's usual clip
    [dense20]="n_epochs:5;batch_size:800;clip_range:0.2"  # 20 minibatches per update: dense at half the steps
    # sharper orders over rpmat's defaults: the paper's form with logits up to 5 (one agent first with
    # probability up to 0.95 for n = 8), or unbounded logits
    [scale5]="policy_kwargs:dict(score_scale=5.0)"
    [logit]="policy_kwargs:dict(score_form='logit')"
    # the same logits up to 5 with the rank ratio clipped at 0.2 (at rpmat's SMAX clip, 0.05, orders stayed
    # near uniform), with the rank loss on the shared encoder or kept off it (then at weight 1)
    [scale5_clip0.2]="policy_kwargs:dict(score_scale=5.0);clip_range_rank:0.2"
    [sharp]="policy_kwargs:dict(score_scale=5.0, encoder_rank_grad=False);clip_range_rank:0.2;rank_coef:1.0"
    # rpmat's SMAX section on any env: logits up to 5, rank ratio clipped at 0.2, rank-loss weight 0.1
    [smax_like]="policy_kwargs:dict(score_scale=5.0);clip_range_rank:0.2;rank_coef:0.1"
    # MAT's MA-MuJoCo settings for mat, which has a tuned halfcheetah6x1 section: more seeds of the
    # mat runs of results/halfcheetah/, labelled `mat` as those are
    [mat_mujoco]="learning_rate:5.0e-5;clip_range:0.05;n_epochs:10;ent_coef:0.001;batch_size:100"
    # what a decoder token says of the agent that acted before, over a preset's own tokens
    [action_tokens]="policy_kwargs:dict(tokens='action')"  # MAT's: which actions came before, not whose
    [agent_tokens]="policy_kwargs:dict(tokens='agent')"    # the acting agent's o_hat, no role vector
    # the order's form over rpmat's defaults (unbounded logits, entropy held above 0.5 of log n!)
    [notarget]="order_entropy_target:None"                  # unbounded logits, no entropy floor
    [paper5_tokens]="policy_kwargs:dict(score_form='paper', score_scale=5.0);order_entropy_target:None"
    [roleinfo]="role_info_coef:0.1"                         # the role information bonus
    [leader_rank]="policy_kwargs:dict(rank_places=1)"       # the rank ratio over who acts first only (top-1)
    [rank_detached]="policy_kwargs:dict(encoder_rank_grad=False)"  # the rank loss kept off the shared encoder
    # GRF update layouts for the transformer presets (default: MAT's, 10 epochs of one 1,600-sample minibatch,
    # clip 0.05): 5 epochs of 4 minibatches of 400 with clip 0.2, the layout of their SMAX sections
    [mb4_clip0.2]="n_epochs:5;batch_size:400;clip_range:0.2"
)
ORDER_N2=(--env order_game --eval-freq 5000 --eval-episodes 32
          --env-kwargs n_agents:2 n_symbols:4 episode_length:4 reveal:first)
ORDER_N4=(--env order_game --eval-freq 10000 --eval-episodes 32
          --env-kwargs n_agents:4 n_symbols:4 episode_length:4 reveal:first)
SMAX=(--env smax_2s3z --eval-freq 25000 --eval-episodes 32)

run() {  # run GROUP SETTING ALGO SEED STEPS train.py-args...
    local group=$1 setting=$2 algo=$3 seed=$4 steps=$5 hp=()
    shift 5
    [ -z "${SETTINGS[$setting]:-}" ] || IFS=';' read -ra hp <<< "${SETTINGS[$setting]}"
    "$PY" train.py --algo "$algo" -n "$steps" --seed "$seed" --no-progress -f "$LOGS/$group/$setting" \
        --save-freq 0 "$@" ${hp[@]+--hyperparams "${hp[@]}"} > /dev/null
}

queue() {  # read "run ..." lines on stdin, run them $JOBS at a time
    local line
    while read -r line; do
        while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || true; done
        eval "$line" &
    done
    wait
}

order_n4() {  # order game n=4, k=4, T=4, reveal="first", 150k steps
    for seed in $SEEDS; do
        for setting in paper hard hard_logit; do
            echo "run order_first_n4_150k $setting rpmat $seed 150000 \"\${ORDER_N4[@]}\""
        done
    done | queue
}

order_n4_presets() {  # the same game for the presets at their defaults (results/order_first_n4_150k_presets/):
    # those of ALGOS (default: rpmat pmat) for every seed, then those of LATER (default: rpmat_random
    # rpmat_fix mat) for every seed
    local algos algo seed
    for algos in "${ALGOS:-rpmat pmat}" "${LATER-rpmat_random rpmat_fix mat}"; do
        for seed in $SEEDS; do
            for algo in $algos; do
                echo "run order_first_n4_150k_presets default $algo $seed 150000 \"\${ORDER_N4[@]}\""
            done
        done
    done | queue
}

order_tokens() {  # order game n=4 at 150k: the presets with tokens that say who acted
    # (results/order_first_n4_150k_tokens/), ALGOS (default: rpmat mat_random) at SETTING (default: default)
    local algo seed
    for seed in $SEEDS; do
        for algo in ${ALGOS:-rpmat mat_random}; do
            echo "run order_first_n4_150k_tokens ${SETTING:-default} $algo $seed 150000 \"\${ORDER_N4[@]}\""
        done
    done | queue
}

order_n2() {  # order game n=2, k=4, T=4, reveal="first", 40k steps, every preset whose mechanism changed
    for seed in $SEEDS; do
        for setting in paper hard_logit; do
            echo "run order_first_n2_40k $setting rpmat $seed 40000 \"\${ORDER_N2[@]}\""
        done
    done | queue
}

order_n2_rpmat() {  # rpmat at SETTING (a SETTINGS name) on the same game, as in order_n2
    for seed in $SEEDS; do
        echo "run order_first_n2_40k ${SETTING:?SETTING names the rpmat setting} rpmat $seed 40000 \"\${ORDER_N2[@]}\""
    done | queue
}

order_n2_baselines() {  # the same for the other presets, with rpmat's defaults
    for seed in $SEEDS; do
        for algo in pmat rpmat_fix rpmat_random mat; do
            echo "run order_first_n2_40k default $algo $seed 40000 \"\${ORDER_N2[@]}\""
        done
    done | queue
}

smax() {  # SMAX 2s3z at 300k, MAT's SMAC layout for the transformer presets, 32 greedy episodes
    for seed in $SEEDS; do
        for setting in paper hard_logit; do
            echo "run smax_2s3z $setting rpmat $seed 300000 \"\${SMAX[@]}\""
        done
        for algo in pmat mat mappo; do
            echo "run smax_2s3z default $algo $seed 300000 \"\${SMAX[@]}\""
        done
    done | queue
}

smax_scale5() {  # the same with the paper's form at score_scale 5 (sharper orders)
    for seed in $SEEDS; do
        echo "run smax_2s3z paper_scale5 rpmat $seed 300000 \"\${SMAX[@]}\""
    done | queue
}

smax_controls() {  # MAT with a random order every step, and rpmat whose rank loss stops at the scorer
    # (encoder_rank_grad=False), to tell the order's part from the rest of RPMAT's
    for seed in $SEEDS; do
        echo "run smax_2s3z default mat_random $seed 300000 \"\${SMAX[@]}\""
        echo "run smax_2s3z paper_detach rpmat $seed 300000 \"\${SMAX[@]}\""
    done | queue
}

smax_rpmat() {  # rpmat at SETTING (a SETTINGS name) on SMAX 2s3z at 300k, as in smax
    for seed in $SEEDS; do
        echo "run smax_2s3z ${SETTING:?SETTING names the rpmat setting} rpmat $seed 300000 \"\${SMAX[@]}\""
    done | queue
}

smax_hetero() {  # SMAX 3s5z_vs_3s6z (8 against 9, two unit types: the paper's SMAC map) at 1M, one seed of
    # every algorithm before the next seed; ALGOS (default: the four presets), SETTING (default: the presets'
    # own settings; a SETTINGS name for rpmat), MAP, STEPS and GROUP (the results folder) change what runs
    local map=${MAP:-smax_3s5z_vs_3s6z} steps=${STEPS:-1000000} group
    group=${GROUP:-${map}_$((steps / 1000))k}
    for seed in $SEEDS; do
        for algo in ${ALGOS:-rpmat mat pmat mappo}; do
            echo "run $group ${SETTING:-default} $algo $seed $steps --env $map --eval-freq 25000 --eval-episodes 32"
        done
    done | queue
}

grf() {  # a Google Research Football scenario (MAP, default grf_3v1) at STEPS (default 1M), 32 greedy episodes (and 32 with sampled actions)
    # every 50k steps, one seed of every algorithm (ALGOS, default rpmat mat mat_random mappo) before the next
    # seed; SETTING (default: the presets' own), GROUP (the results folder) and VEC_ENV (default: auto, a
    # process per env; dummy keeps each run on about one core when two run at a time) change what runs
    local map=${MAP:-grf_3v1} steps=${STEPS:-1000000} group
    group=${GROUP:-${map}_$((steps / 1000))k}
    for seed in $SEEDS; do
        for algo in ${ALGOS:-rpmat mat mat_random mappo}; do
            echo "run $group ${SETTING:-default} $algo $seed $steps --env $map --eval-freq 50000 --eval-episodes 32 --vec-env ${VEC_ENV:-auto}"
        done
    done | queue
}

mujoco() {  # a MaMuJoCo env (ENV, default halfcheetah6x1) at STEPS (default 300k), evaluated every
    # EVAL_FREQ steps (default 25k; the paper's protocol at 1M: EVAL_FREQ=50000) with 5 greedy
    # episodes, one seed of every algorithm (ALGOS, default rpmat) and setting (SETTINGS_RUN, default
    # "default smax_like") before the next seed; GROUP: the results folder
    local env=${ENV:-halfcheetah6x1} steps=${STEPS:-300000} every=${EVAL_FREQ:-25000} group setting
    group=${GROUP:-${env}_$((steps / 1000))k}
    for seed in $SEEDS; do
        for algo in ${ALGOS:-rpmat}; do
            for setting in ${SETTINGS_RUN:-default smax_like}; do
                echo "run $group $setting $algo $seed $steps --env $env --eval-freq $every --eval-episodes 5"
            done
        done
    done | queue
}

collect() {
    local group run setting algo seed out labels metric label dir reference runs notes pairs i
    for group in ${ONLY:-order_first_n4_150k_tokens smax_3s5z_300k_tokens smax_3s5z_500k_tokens smax_3s5z_vs_3s6z_1000k_tokens halfcheetah6x1_300k_tokens order_first_n4_150k order_first_n4_150k_presets order_first_n2_40k smax_2s3z smax_3s5z_vs_3s6z_1000k smax_3s5z_vs_3s6z_2000k smax_3s5z_500k smax_2s3z_1000k grf_3v1_1000k grf_counterattack_easy_1000k grf_pass_shoot_1000k grf_pass_shoot_400k grf_pass_shoot_250k halfcheetah6x1_300k halfcheetah6x1_1000k ant8x1_1000k_tokens ant8x1_1000k}; do
        [ -d "$LOGS/$group" ] || continue
        labels=()
        # finished runs only (experiment.is_finished): a run still going has a partial evaluations.npz
        mapfile -t runs < <("$PY" -c 'import sys; from sb3_rpmat.experiment import is_finished
print("\n".join(d for d in sys.argv[1:] if is_finished(d)))' "$LOGS/$group"/*/*/*/)
        pairs=()  # run folder, results folder: the runs whose files are new or changed
        for run in "${runs[@]}"; do
            [ -f "$run/evaluations.npz" ] || continue
            setting=$(basename "$(dirname "$(dirname "$run")")")
            algo=$(basename "$(dirname "$run")")
            seed=$(sed -n 's/^seed: //p' "$run/config.yml")
            label=$algo
            case $setting in default | mat_mujoco) ;; *) label=${algo}_$setting ;; esac
            out=results/$group/seeds/$label/${algo}_s$seed
            # a finished run copied before is left as it is (FRESH=1 copies and re-reads every run)
            if [ -z "${FRESH:-}" ] && cmp -s "$run/evaluations.npz" "$out/evaluations.npz" \
                && cmp -s "$run/config.yml" "$out/config.yml"; then continue; fi
            mkdir -p "$out"
            cp "$run/config.yml" "$out/"  # evaluations.npz last, once its diagnostics are written
            # the run folder relative to a checkout, as a plain run of this script puts it
            if [ -f "$run/command.txt" ]; then sed "s|-f ${LOGS%/}/|-f logs/mechanism/|" "$run/command.txt" > "$out/command.txt"; fi
            pairs+=("$run" "$out")
        done
        # the diagnostics of every new run, read from its TensorBoard events in one process; then its
        # evaluations.npz, so that a collection stopped before this point redoes those runs
        if [ ${#pairs[@]} -gt 0 ]; then
            "$PY" -c 'import sys; from sb3_rpmat.analysis.liveness import save_liveness
for run, out in zip(sys.argv[1::2], sys.argv[2::2]): save_liveness(run, out)' "${pairs[@]}"
            for ((i = 0; i < ${#pairs[@]}; i += 2)); do cp "${pairs[i]}/evaluations.npz" "${pairs[i + 1]}/"; done
        fi
        for dir in results/"$group"/seeds/*/; do
            labels+=("$(basename "$dir")=$dir")
        done
        metric=return
        case $group in smax_* | grf_*) metric=success ;; esac  # win rate, score rate
        reference=rpmat  # rpmat's default setting, where its runs carry a setting's label
        [ -d "results/$group/seeds/rpmat_paper" ] && reference=rpmat_paper
        # these SMAX groups hold rpmat's current SMAX settings under the label of the setting they were run with
        case $group in smax_2s3z | smax_3s5z_vs_3s6z_1000k) reference=rpmat_scale5_clip0.2 ;; esac
        notes=()  # results/<group>/labels.csv: what each label runs, the table the report opens with
        [ -f "results/$group/labels.csv" ] && notes=(--labels "results/$group/labels.csv")
        "$PY" evaluate.py --report "${labels[@]}" --metric "$metric" --reference "$reference" \
            "${notes[@]}" --out "results/$group" --no-progress
    done
}

smax_protocol() {  # each preset's three 1M seeds on 3s5z_vs_3s6z, a seed rerun to 2M taking its 2M run
    local one=results/smax_3s5z_vs_3s6z_1000k/seeds two=results/smax_3s5z_vs_3s6z_2000k/seeds
    local out=results/smax_3s5z_vs_3s6z_protocol entry preset label seed run labels=()
    # preset = the label of its current SMAX settings among the 1M runs
    for entry in rpmat=rpmat_scale5_clip0.2 mat=mat_dense20 pmat=pmat_dense20 mappo=mappo; do
        preset=${entry%%=*} label=${entry#*=}
        for seed in 0 1 2; do
            run=$two/$preset/${preset}_s$seed
            [ -d "$run" ] || run=$one/$label/${preset}_s$seed
            [ -d "$run" ] || { echo "missing: $run" >&2; exit 1; }
            labels+=("$preset=$run")
        done
    done
    "$PY" evaluate.py --report "${labels[@]}" --metric success --reference rpmat \
        --labels "$out/labels.csv" --out "$out" --no-progress
}

"${1:-order_n4}"
