#!/usr/bin/env bash
# Issue 29, once the paper's exact run (scripts/paper_gs4_run.sh) has reached its step budget:
# the final artifact with its card, the n = 1000 report-seed evaluation of tab:sim_results,
# the diagnostics of the final and the best checkpoint, the learning curve beside the
# 1-gradient-step run, and the run's evaluations copied into results/.
# Refuses a run that is still training or not finished. Each step writes only outputs that
# are not there: a step whose outputs all exist is skipped (a finish that failed half-way runs
# again from where it stopped), one with only some of them refuses (remove them, or restore
# them from git) - a committed result is never written over.
#   RUN (default train_runs/paper21_gs4_sbx), NAME (artifact name, default paper21_sac_gs4),
#   SBX_PYTHON (interpreter with the [train] extra's sbx-rl, default .venv-sbx/bin/python),
#   PYTHON (the project's interpreter, default .venv/bin/python)
set -euo pipefail
cd "$(dirname "$0")/.."
run=$(realpath -m --relative-to=. "${RUN:-train_runs/paper21_gs4_sbx}")
name=${NAME:-paper21_sac_gs4}
sbx=${SBX_PYTHON:-.venv-sbx/bin/python}
py=${PYTHON:-.venv/bin/python}
export PYTHONPATH=$PWD
if [[ -f $run.pid ]] && kill -0 "$(cat "$run.pid")" 2>/dev/null; then
    echo "$run is still training (pid $(cat "$run.pid")): wait for it to end" >&2; exit 2
fi
read -r steps total < <("$py" -c "import json,sys; s=json.load(open(sys.argv[1])); c=json.load(open(sys.argv[2]))
print(s['steps'], c['config']['total_steps'])" "$run/state.json" "$run/config.json")
if (( steps < total )); then
    echo "$run has $steps of $total steps: resume it (scripts/paper_gs4_run.sh) first" >&2; exit 2
fi
model=policy_runtime/models/$name.pt

# step NAME OUTPUT... -- COMMAND...: run COMMAND unless every OUTPUT exists; refuse some of them
step() {
    local label=$1; shift
    local outs=() have=0
    while [[ $1 != -- ]]; do outs+=("$1"); shift; done; shift
    for f in "${outs[@]}"; do [[ -e $f ]] && have=$((have + 1)); done
    if (( have == ${#outs[@]} )); then echo "[$label] done already: ${outs[*]}"; return 0; fi
    if (( have > 0 )); then
        echo "[$label] only some of ${outs[*]} exist: not overwritten; remove them (or git checkout) and run again" >&2
        exit 2
    fi
    echo "[$label] $*"; "$@"
}

# the paper's protocol: the checkpoint at 5e6 steps, evaluated deterministically on n = 1000
step export "$model" "${model%.pt}.npz" "${model%.pt}.json" -- \
    "$sbx" -m cli.main export "$run" --checkpoint last --name "$name" --out "$model" --eval-episodes 1000 --eval-seed 2026
step eval "results/${name}_kinematic_seed2026.json" -- \
    "$py" -m cli.main eval --controller policy --policy "$model" --episodes 1000 --seed 2026 \
    --json "results/${name}_kinematic_seed2026.json"
for ck in last best; do
    step "diagnostics $ck" "results/training/${name}_diagnostics_$ck.json" -- \
        "$sbx" -m training.sac_diagnostics "$run" --checkpoint $ck --episodes 1000 --seed 2026 --samples 3 \
        --out "results/training/${name}_diagnostics_$ck.json"
done
step copy "results/ablation/${name}_progress.csv" "results/ablation/${name}_state.json" -- \
    bash -c 'cp -n "$1" "$2" && cp -n "$3" "$4"' _ "$run/progress.csv" "results/ablation/${name}_progress.csv" \
    "$run/state.json" "results/ablation/${name}_state.json"
step curve "results/training/${name}_curve.png" "results/training/${name}_curve.json" -- \
    "$py" -m analysis.learning_curve "$run" results/ablation/paper21_gs1_progress.csv \
    --label "SAC, 4 gradient steps (paper's config; SBX)" --label "SAC, 1 gradient step (SB3)" \
    --out "results/training/${name}_curve"
echo "done: $model (+ .npz, card), results/${name}_kinematic_seed2026.json, results/training/${name}_*"
