#!/usr/bin/env bash
# The MuJoCo learning runs behind results/<Env>/: lockstep TD-MPC (kernel NA) at the reference's
# full length with the configs/<Env>.toml settings, every episode reset with the run's seed (the
# reference's protocol). Usage: scripts/mujoco-runs.sh ENV SEED... (e.g. Reacher-v5 1 2 3)
set -euo pipefail
cd "$(dirname "$0")/.."
# SIM_BRIDGE: another build of the binary (e.g. a copy kept fixed while the tree is rebuilt).
bin="${SIM_BRIDGE:-./target/release/sim-bridge}"
[ -x "$bin" ] || cargo build --release --workspace
env_id="$1"; shift
mkdir -p "results/$env_id"
for seed in "$@"; do
  "$bin" run --env "$env_id" --seed "$seed" --reset same-seed --quiet \
    --csv "results/$env_id/gpmpc_NA_same-seed_${seed}.csv" 2>&1 | tee "results/$env_id/gpmpc_NA_same-seed_${seed}.log"
done
"$bin" plot --env "$env_id" --methods NA --out "results/$env_id/gpmpc_NA_same-seed.png" \
  --runs results/"$env_id"/gpmpc_NA_same-seed_*.csv
