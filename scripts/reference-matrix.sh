#!/usr/bin/env bash
# The whole reference-protocol matrix behind results/README.md's table, short tasks first;
# each run commits nothing itself, so commit after each finishes if the session may stop.
# Rerunning resumes: finished seeds are skipped (scripts/reference-runs.sh).
# Usage: scripts/reference-matrix.sh [SEEDS...]   (default 1 2 3 4 5)
set -euo pipefail
cd "$(dirname "$0")/.."
seeds=("${@:-1 2 3 4 5}")
for env_id in Pendulum-v1 Reacher-v5 Pusher-v5; do
  for kernel in none matern32 rbf dkl-rbf dkl-matern32; do
    scripts/reference-runs.sh "$env_id" "$kernel" ${seeds[@]}
  done
done
for env_id in Swimmer-v5 HalfCheetah-v5; do
  for kernel in none matern32 dkl-matern32; do
    scripts/reference-runs.sh "$env_id" "$kernel" ${seeds[@]}
  done
done
