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
# A run may start from another's last checkpoint and replay buffer (INIT_FROM) under the
# config's fixed temperature, to STEPS in total (the entropy ablation at the plateau):
#   LEARNER=sbx RUN=train_runs/paper21_gs4_sbx_5e6_ent0.02 INIT_FROM=train_runs/paper21_gs4_sbx \
#       CONFIG=configs/paper21_gs4_ent0.02.toml STEPS=5500000 scripts/paper_gs4_run.sh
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
if [[ -f $run/checkpoints/last.zip && ( -n ${CONFIG+x} || -n ${SEED+x} || -n ${INIT_FROM+x} || -n ${STEPS+x} ) ]]; then
    # a run keeps the learner, config and seed it was started with
    echo "$run is a run already: it resumes with its own config and seed; unset CONFIG, SEED, INIT_FROM and STEPS," \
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
    if [[ -n ${STEPS:-} ]]; then
        [[ $STEPS =~ ^[0-9]+$ ]] || { echo "STEPS must be a number of environment steps, got $STEPS" >&2; exit 2; }
        args+=(--steps "$STEPS")
    fi
    if [[ -n ${INIT_FROM:-} ]]; then
        [[ -n ${STEPS:-} ]] || { echo "INIT_FROM needs STEPS, the total steps (beyond the source's)" >&2; exit 2; }
        src=$(realpath -m --relative-to=. "$INIT_FROM")
        if [[ -f $src.pid ]] && kill -0 "$(cat "$src.pid")" 2>/dev/null; then
            echo "$src is still training (pid $(cat "$src.pid")): fork a run that has stopped" >&2; exit 2
        fi
        args+=(--init-from "$src")
    fi
fi
# SCHED_IDLE where chrt is there: the run takes only CPU nothing else wants (a nice value is
# only a smaller share; see service.sync.lower_priority), so benchmarks and tests beside it
# keep their timing
idle=(); command -v chrt >/dev/null && idle=(chrt --idle 0)
PYTHONPATH=$PWD nohup "${idle[@]}" nice -n 19 "${py[@]}" train "${args[@]}" >>"$run.log" 2>&1 &
echo $! >"$run.pid"
echo "started pid $! (${args[*]}), log $run.log, progress $run/status.json"
