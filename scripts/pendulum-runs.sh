#!/usr/bin/env bash
# The Pendulum-v1 learning runs behind results/Pendulum-v1/: 16 lockstep episodes, seeds 1-5.
# Usage: scripts/pendulum-runs.sh [KERNEL [PROTOCOL...]]
#   KERNEL: none (TD-MPC, files gpmpc_NA_*), rbf (gpmpc_RBF_*), matern32 (gpmpc_Matern_*), ...
#   PROTOCOL: same-seed (the reference's: every episode from the same initial state), fresh.
# Default: none, both protocols. SIM_BRIDGE overrides the binary (default target/release/sim-bridge).
set -euo pipefail
cd "$(dirname "$0")/.."
kernel="${1:-none}"
shift || true
protocols=("${@:-same-seed fresh}")
case "$kernel" in
  none) method=NA ;; rbf) method=RBF ;; matern32|matern) method=Matern ;; sm) method=SM ;; *) method="$kernel" ;;
esac
bin="${SIM_BRIDGE:-target/release/sim-bridge}"
[ -x "$bin" ] || cargo build --release --workspace
for protocol in ${protocols[@]}; do
  for seed in 1 2 3 4 5; do
    "$bin" run --env Pendulum-v1 --episodes 16 --seed "$seed" --reset "$protocol" --kernel "$kernel" --quiet \
      --csv "results/Pendulum-v1/gpmpc_${method}_${protocol}_${seed}.csv" 2>&1 | tee "results/Pendulum-v1/gpmpc_${method}_${protocol}_${seed}.log"
  done
  "$bin" plot --env Pendulum-v1 --methods "$method" --out "results/Pendulum-v1/gpmpc_${method}_${protocol}.png" \
    --runs results/Pendulum-v1/gpmpc_${method}_${protocol}_[1-5].csv
done
