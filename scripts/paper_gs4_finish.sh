#!/usr/bin/env bash
# Issue 29, once the paper's exact run (scripts/paper_gs4_run.sh) has reached its step budget:
# the final artifact with its card, the n = 1000 report-seed evaluation of tab:sim_results,
# the diagnostics of the final and the best checkpoint, the learning curve beside the
# 1-gradient-step run, and the run's evaluations copied into results/. Refuses a run that
# is not finished and never writes over a committed result (each step refuses an existing
# output).
#   run folder: RUN (default train_runs/paper21_gs4_sbx), artifact name: NAME
#   (default paper21_sac_gs4), interpreter with the [train] extra's sbx-rl: SBX_PYTHON.
set -euo pipefail
cd "$(dirname "$0")/.."
run=${RUN:-train_runs/paper21_gs4_sbx}
name=${NAME:-paper21_sac_gs4}
py=${SBX_PYTHON:-.venv-sbx/bin/python}
export PYTHONPATH=$PWD
if [[ -f $run.pid ]] && kill -0 "$(cat "$run.pid")" 2>/dev/null; then
    echo "$run is still training (pid $(cat "$run.pid")): wait for it to end" >&2; exit 2
fi
read -r steps total < <(.venv/bin/python -c "import json,sys; s=json.load(open(sys.argv[1])); c=json.load(open(sys.argv[2]))
print(s['steps'], c['config']['total_steps'])" "$run/state.json" "$run/config.json")
if (( steps < total )); then
    echo "$run has $steps of $total steps: resume it (scripts/paper_gs4_run.sh) first" >&2; exit 2
fi
model=policy_runtime/models/$name.pt
outputs=("$model" "${model%.pt}.npz" "${model%.pt}.json" "results/${name}_kinematic_seed2026.json"
         "results/training/${name}_diagnostics_last.json" "results/training/${name}_diagnostics_best.json"
         "results/ablation/${name}_progress.csv" "results/ablation/${name}_state.json"
         "results/training/${name}_curve.png" "results/training/${name}_curve.json")
for f in "${outputs[@]}"; do
    [[ -e $f ]] && { echo "$f exists: not overwritten" >&2; exit 2; }
done
# the paper's protocol: the checkpoint at 5e6 steps, evaluated deterministically on n = 1000
"$py" -m cli.main export "$run" --checkpoint last --name "$name" --out "$model" --eval-episodes 1000 --eval-seed 2026
.venv/bin/g1reach eval --controller policy --policy "$model" --episodes 1000 --seed 2026 \
    --json "results/${name}_kinematic_seed2026.json"
for ck in last best; do
    "$py" -m training.sac_diagnostics "$run" --checkpoint $ck --episodes 1000 --seed 2026 --samples 3 \
        --out "results/training/${name}_diagnostics_$ck.json"
done
cp "$run/progress.csv" "results/ablation/${name}_progress.csv"
cp "$run/state.json" "results/ablation/${name}_state.json"
.venv/bin/python -m analysis.learning_curve "$run" results/ablation/paper21_gs1_progress.csv \
    --label "SAC, 4 gradient steps (paper's config; SBX)" --label "SAC, 1 gradient step (SB3)" \
    --out "results/training/${name}_curve"
echo "done: $model (+ .npz, card), results/${name}_kinematic_seed2026.json, results/training/${name}_*"
