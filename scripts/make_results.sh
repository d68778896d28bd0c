#!/usr/bin/env bash
# Re-run every evaluation reported in the README (results/ JSON + plots).
# Usage: bash scripts/make_results.sh   (about 10-15 min on 2 free cores)
set -euo pipefail
cd "$(dirname "$0")/.."
G=.venv/bin/g1reach
DEFAULT=policy_runtime/models/g1reach_attractor_gain.pt
PAPER=policy_runtime/models/paper21_sac.pt
mkdir -p results
# kinematic simulation, n = 1000, report seed 2026 (never used for training or selection)
$G eval --controller minjerk --backend kinematic --episodes 1000 --seed 0 --json results/minjerk_kinematic_seed0.json
$G eval --controller policy --policy $DEFAULT --compare minjerk --episodes 1000 --seed 2026 --json results/policy_vs_minjerk_kinematic_seed2026.json
$G eval --controller policy --policy $PAPER --episodes 1000 --seed 2026 --json results/paper21_kinematic_seed2026.json
# MuJoCo, paper protocol (k_p 50, k_d 1.5, no feed-forward), joint-space targets n = 100
$G eval --controller policy --policy $DEFAULT --backend mujoco --paper --episodes 100 --seed 0 --json results/policy_mujoco_joint_n100.json
$G eval --controller policy --policy $PAPER --backend mujoco --paper --episodes 100 --seed 0 --json results/paper21_mujoco_joint_n100.json
$G eval --controller minjerk --backend mujoco --paper --episodes 100 --seed 0 --json results/minjerk_mujoco_joint_n100.json
# MuJoCo with gravity feed-forward, paper loop otherwise (stop at the first entry)
$G eval --controller policy --policy $DEFAULT --backend mujoco --episodes 100 --seed 0 --paper --gravity-ff --json results/policy_mujoco_joint_n100_gff.json
# reachable envelope, n = 200
$G eval --controller policy --policy $DEFAULT --backend mujoco --paper --targets envelope --episodes 200 --seed 7 --json results/policy_mujoco_envelope_n200.json
$G eval --controller policy --policy $DEFAULT --backend mujoco --targets envelope --episodes 200 --seed 7 --paper --gravity-ff --json results/policy_mujoco_envelope_n200_gff.json
$G eval --controller policy --policy $PAPER --backend mujoco --paper --targets envelope --episodes 200 --seed 7 --json results/paper21_mujoco_envelope_n200.json
# tab:kp_sweep and tab:reachability
$G sweep-gains --policy $DEFAULT --episodes 100 --out results/kp_sweep --force
$G sweep-gains --policy $PAPER --episodes 100 --out results/kp_sweep_paper21 --force
$G reachability --policy $DEFAULT --out results/reachability --force
# the service's loop (gravity feed-forward, integral action, settle and hold): first entry and settled
$G eval --controller policy --policy $DEFAULT --backend kinematic-loop --episodes 200 --seed 2026 --json results/policy_kinematic_loop_seed2026_n200.json
$G eval --controller policy --policy $DEFAULT --backend mujoco --targets envelope --episodes 200 --seed 7 --json results/policy_mujoco_envelope_n200_service.json
# settle and hold on foreign plants (issue 10): one axis at a time and the combined randomised plant
$G robustness --episodes 200 --seed 2026 --out results/robustness --force
$G robustness --episodes 200 --seed 2026 --out results/robustness --force --conditions combined_no_integral
