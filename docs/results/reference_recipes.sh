#!/usr/bin/env bash
# The learner study at the original code's protocol (experiment=reference: 1000-step training and
# test episodes), as RESULTS.md reports it: every recipe trained with seeds 0, 1, 2 and 11 (the
# original code's), 8 flocks per round, two jobs side by side; each run tested on the 20 test
# flocks (eval.seed=1234) and validated on 100 other flocks (eval.validation_seed=777), both at
# 1000 steps. Then one table from the runs' results.json:
#   flockrl-report outputs/experiments/reference_recipes --no-figure
# Usage: docs/results/reference_recipes.sh [ROW ...]   (default: every row; a finished row is skipped)
set -euo pipefail
root=outputs/experiments/reference_recipes
common=(experiment=reference hydra/launcher=parallel collector.num_envs=8 record=off
        eval.validation_episodes=100 seed=0,1,2,11)
declare -A rows=(
  [paper]=""
  [paper_k4]="policy.K=4"
  [beta0]="collector.beta_min=0.0"
  [h64]="policy.hidden=[64]"
  [h64_k4]="policy.hidden=[64] policy.K=4"
  [h64_beta0]="policy.hidden=[64] collector.beta_min=0.0"
  [h128]="policy.hidden=[128]"
  [h128_k4]="policy.hidden=[128] policy.K=4"
  [h128_cos]="policy.hidden=[128] trainer.lr=2e-4 trainer.lr_schedule=cosine"
  [h128_cos_k4]="policy.hidden=[128] trainer.lr=2e-4 trainer.lr_schedule=cosine policy.K=4"
  [h256_cos_k4]="policy.hidden=[256] trainer.lr=2e-4 trainer.lr_schedule=cosine policy.K=4"
  [h128_cos_800_k4]="policy.hidden=[128] trainer.lr=2e-4 trainer.lr_schedule=cosine trainer.episodes=800 policy.K=4"
  [h128_cos_5e-4_k4]="policy.hidden=[128] trainer.lr=5e-4 trainer.lr_schedule=cosine policy.K=4"
  [h128_cos_buffer_k4]="policy.hidden=[128] trainer.lr=2e-4 trainer.lr_schedule=cosine trainer.buffer_capacity=50000 policy.K=4"
  [h256_cos]="policy.hidden=[256] trainer.lr=2e-4 trainer.lr_schedule=cosine"
)
order=(h128_cos h128_cos_k4 h256_cos_k4 h128_cos_800_k4 paper paper_k4 h256_cos h128_cos_buffer_k4
       h128_cos_5e-4_k4 h128 h64 h128_k4 h64_k4 beta0 h64_beta0)
chosen=("${@:-${order[@]}}")
for row in "${chosen[@]}"; do
  [[ -v "rows[$row]" ]] || { echo "unknown row $row; rows: ${order[*]}" >&2; exit 2; }
  if [ "$(ls "$root/$row"/*/results.json 2>/dev/null | wc -l)" -eq 4 ]; then continue; fi
  # shellcheck disable=SC2086  # a row's overrides are words
  flockrl-train -m "${common[@]}" ${rows[$row]} "hydra.sweep.dir=$root/$row"
done
flockrl-report "$root" --no-figure
