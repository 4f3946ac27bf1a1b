#!/usr/bin/env bash
# RESULTS.md's "Reinforcement learning beside imitation": DAgger, IPPO and MAPPO for 80 episodes of
# the default random flock (4 flocks per round), training seeds 0, 1, 2, one job at a time, each
# tested on the 20 test flocks (eval.seed=1234) against both experts; then the table from the
# runs' own files (docs/results/rl_compare_table.py).
set -euo pipefail
cd "$(dirname "$0")/../.."
out=outputs/rl_compare
mkdir -p "$out"
for seed in 0 1 2; do
  for algo in dagger ippo mappo; do
    case $algo in
      dagger) args="policy.K=3 collector.num_envs=4 trainer.episodes=80 trainer.eval_every=20" ;;
      ippo) args="experiment=rl_demo" ;;
      mappo) args="algorithm=mappo experiment=rl_demo" ;;
    esac
    start=$(date +%s.%N)
    # shellcheck disable=SC2086
    nice -n 5 .venv/bin/flockrl-train $args seed=$seed record=off eval.plots=false \
      hydra.run.dir=$out/${algo}_s$seed > $out/${algo}_s$seed.log 2>&1
    echo "$algo seed=$seed wall_s=$(echo "$(date +%s.%N) - $start" | bc)" >> $out/walltimes.txt
  done
done
.venv/bin/python docs/results/rl_compare_table.py $out
