#!/usr/bin/env bash
# The Pendulum-v1 learning runs behind results/Pendulum-v1/: 16 lockstep episodes, seeds 1-5,
# for both reset protocols. Usage: scripts/pendulum-runs.sh [same-seed|fresh]...
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x target/release/sim-bridge ] || cargo build --release --workspace
protocols=("${@:-same-seed fresh}")
for protocol in ${protocols[@]}; do
  for seed in 1 2 3 4 5; do
    ./target/release/sim-bridge run --env Pendulum-v1 --episodes 16 --seed "$seed" --reset "$protocol" --quiet \
      --csv "results/Pendulum-v1/gpmpc_NA_${protocol}_${seed}.csv" 2>&1 | tee "results/Pendulum-v1/gpmpc_NA_${protocol}_${seed}.log"
  done
  ./target/release/sim-bridge plot --env Pendulum-v1 --methods NA --out "results/Pendulum-v1/gpmpc_NA_${protocol}.png" \
    --runs results/Pendulum-v1/gpmpc_NA_${protocol}_[1-5].csv
done
