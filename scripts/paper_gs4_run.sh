#!/usr/bin/env bash
# The paper's exact SAC configuration (configs/paper21_gs4.toml), started or resumed with its
# replay buffer in train_runs/paper21_gs4, in the background at nice 10 (one core; the run
# checkpoints every 5e4 steps and on SIGTERM). Progress: train_runs/paper21_gs4/progress.csv.
#   scripts/paper_gs4_run.sh          start or resume
#   kill -TERM "$(cat train_runs/paper21_gs4.pid)"   stop (checkpoints first)
set -euo pipefail
cd "$(dirname "$0")/.."
run=train_runs/paper21_gs4
mkdir -p train_runs
if [[ -f $run.pid ]] && kill -0 "$(cat $run.pid)" 2>/dev/null; then
    echo "already running: pid $(cat $run.pid)"; exit 0
fi
if [[ -f $run/checkpoints/last.zip ]]; then
    args=(--resume "$run")
else
    rm -rf "$run"; args=(--config configs/paper21_gs4.toml --seed 1 --out "$run")
fi
nohup nice -n 10 .venv/bin/g1reach train "${args[@]}" >>"$run.log" 2>&1 &
echo $! >"$run.pid"
echo "started pid $! (${args[*]}), log $run.log"
