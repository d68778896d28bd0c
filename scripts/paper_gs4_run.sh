#!/usr/bin/env bash
# The paper's exact SAC configuration (configs/paper21_gs4.toml), started or resumed with its
# replay buffer, in the background at nice 19 (one core; the run checkpoints every 5e4 steps
# and on SIGTERM). LEARNER picks the SAC implementation (issue 29): sb3 (Stable-Baselines3,
# run train_runs/paper21_gs4) or sbx (sbx-rl on JAX, run train_runs/paper21_gs4_sbx, with the
# interpreter SBX_PYTHON that has the [train] extra's sbx-rl; default .venv-sbx/bin/python).
# Progress: <run>/status.json (steps, steps/s, ETA, last held-out evaluation; every 30 s) and
# <run>/progress.csv (every held-out evaluation).
#   scripts/paper_gs4_run.sh                 start or resume the SB3 run
#   LEARNER=sbx scripts/paper_gs4_run.sh     start or resume the SBX run
#   kill -TERM "$(cat train_runs/paper21_gs4_sbx.pid)"   stop (checkpoints first)
# The ablations of issue 29 run the same way in their own run folder (RUN), from their own
# config (CONFIG) and seed (SEED); a resumed run keeps the config and seed it started with:
#   LEARNER=sbx RUN=train_runs/paper21_gs4_sbx_seed2 SEED=2 scripts/paper_gs4_run.sh
#   LEARNER=sbx RUN=train_runs/paper21_gs4_sbx_ent0.02 CONFIG=configs/paper21_gs4_ent0.02.toml scripts/paper_gs4_run.sh
set -euo pipefail
cd "$(dirname "$0")/.."
learner=${LEARNER:-sb3}
case $learner in
    sb3) run=${RUN:-train_runs/paper21_gs4}; py=(.venv/bin/g1reach) ;;
    sbx) run=${RUN:-train_runs/paper21_gs4_sbx}; py=("${SBX_PYTHON:-.venv-sbx/bin/python}" -m cli.main) ;;
    *) echo "LEARNER must be sb3 or sbx, got $learner" >&2; exit 2 ;;
esac
run=$(realpath -m --relative-to=. "$run")
config=${CONFIG:-configs/paper21_gs4.toml}
seed=${SEED:-1}
[[ -f $config ]] || { echo "no config $config" >&2; exit 2; }
[[ $seed =~ ^[0-9]+$ ]] || { echo "SEED must be a non-negative integer, got $seed" >&2; exit 2; }
mkdir -p "$(dirname "$run")"
if [[ -f $run/config.json && ( -n ${CONFIG+x} || -n ${SEED+x} ) ]]; then
    # a run keeps the learner, config and seed it was started with
    echo "$run is a run already: it resumes with its own config and seed; unset CONFIG and SEED," \
         "or name a new RUN for another config or seed" >&2; exit 2
fi
if [[ -f $run.pid ]] && kill -0 "$(cat "$run.pid")" 2>/dev/null; then
    echo "already running: pid $(cat "$run.pid")"; exit 0
fi
if [[ -f $run/checkpoints/last.zip ]]; then
    args=(--resume "$run")
else
    if [[ -e $run && -n $(ls -A "$run" 2>/dev/null) ]]; then
        # a run that never checkpointed (or not a run at all): moved aside, never deleted
        aside="$run.stale-$(date +%Y%m%d-%H%M%S)"
        mv "$run" "$aside"; echo "moved $run (no checkpoint to resume) to $aside" >&2
    fi
    args=(--config "$config" --learner "$learner" --seed "$seed" --out "$run")
fi
# SCHED_IDLE where chrt is there: the run takes only CPU nothing else wants (a nice value is
# only a smaller share; see service.sync.lower_priority), so benchmarks and tests beside it
# keep their timing
idle=(); command -v chrt >/dev/null && idle=(chrt --idle 0)
PYTHONPATH=$PWD nohup "${idle[@]}" nice -n 19 "${py[@]}" train "${args[@]}" >>"$run.log" 2>&1 &
echo $! >"$run.pid"
echo "started pid $! (${args[*]}), log $run.log, progress $run/status.json"
