#!/usr/bin/env bash
# Learning runs under the reference protocol (`sim-bridge run --protocol reference`: actions in
# [-1, 1], updates between episodes in the reference's blocks, same-seed resets), lockstep, at
# the reference's length with the configs/<Env>.toml settings, into results/<Env>/:
#   gpmpc_<METHOD>_reference_<SEED>.csv / .log, and gpmpc_<METHOD>_reference.png over the seeds.
# Usage: scripts/reference-runs.sh ENV KERNEL SEED...   (KERNEL: none | rbf | matern32 | ... |
# dkl-rbf | dkl-matern32 | ...; variants as +suffixes, combinable, e.g. rbf+softplus+hyper4:
# +prior rolls the planner's policy prior through the corrected model (method Matern-prior),
# +lsdata starts the ARD lengthscales at each input's spread (Matern-lsdata), +softplus steps
# the hyperparameters in GPyTorch's raw softplus coordinates (RBF-softplus), +hyperN takes N
# hyperparameter steps per world-model update instead of 1 (RBF-softplus-hyper4), +perout
# gives each output its own inducing points under its own kernel, as the reference's Z_b
# (RBF-perout), +summed trains on the loss as the reference's code computes it, every term
# weighted by the coefficients' sum (`training.summed_losses`; NA-summed), +maxheld enters new
# sequences into the replay at the largest priority held now, as the reference
# (`training.new_sequence_priority = "max_held"`; NA-maxheld))
# PROTOCOL=reference-unclipped runs `--protocol reference-unclipped` (the exploring action
# applied and stored unclipped, as the reference does) into gpmpc_<METHOD>_reference-unclipped_*;
# PROTOCOL=reference-faithful adds the reference's exploration floor, held through each episode
# where the episode before it began (gpmpc_<METHOD>_reference-faithful_*).
# AGENT_SEEDS="A B ..." runs each seed once per agent seed (`--agent-seed`: the same initial
# states, other draws of the learner) into results/<Env>/draws/gpmpc_<METHOD>_<PROTOCOL>_<SEED>_agent<A>.*
# A seed whose log already ends with the run's summary is skipped, so a stopped matrix resumes
# where it stopped. SIM_BRIDGE overrides the binary (default target/release/sim-bridge).
set -euo pipefail
cd "$(dirname "$0")/.."
env_id="$1"; kernel="$2"; shift 2
# dkl-<KERNEL>: deep kernel learning on 3 features per output (the reference's DKL runs).
dkl=()
extra=(); suffix=
settings=()  # "TABLE KEY = VALUE": lines for the env's config, under [agent.TABLE]
IFS=+ read -ra variants <<< "$kernel"
kernel="${variants[0]}"
for variant in "${variants[@]:1}"; do
  case "$variant" in
    prior) extra+=(--correct-policy-prior) ;;
    lsdata) extra+=(--lengthscales-from-data) ;;
    softplus) extra+=(--softplus-hyperparameters) ;;
    hyper[1-9]*) settings+=("gp hyper_steps_per_update = ${variant#hyper}") ;;
    perout) settings+=("gp per_output_inducing = true") ;;
    summed) settings+=("training summed_losses = true") ;;
    maxheld) settings+=('training new_sequence_priority = "max_held"') ;;
    *) echo "unknown variant +$variant (prior, lsdata, softplus, hyperN, perout, summed, maxheld)" >&2; exit 2 ;;
  esac
  suffix+="-$variant"
done
if [ ${#settings[@]} -gt 0 ]; then
  # The env's config with the variants' settings under their tables: a key the config sets
  # already is replaced (TOML refuses a key twice), any other added.
  config="$(mktemp)"; trap 'rm -f "$config"' EXIT
  cp "configs/$env_id.toml" "$config"
  for entry in "${settings[@]}"; do
    table="${entry%% *}"; setting="${entry#* }"; key="${setting%% =*}"
    if grep -q "^$key *=" "$config"; then
      sed -i "s/^$key *=.*/$setting/" "$config"
    else
      sed -i "/^\[agent.$table\]/a $setting" "$config"
    fi
  done
  extra+=(--config "$config")
fi
if [[ "$kernel" == dkl-* ]]; then
  kernel="${kernel#dkl-}"; dkl=(--dkl-latent 3); prefix=dkl_
fi
case "$kernel" in
  none) method=NA ;; rbf) method=RBF ;; matern32|matern) method=Matern ;; sm) method=SM ;; *) method="$kernel" ;;
esac
# A variant's plot stands beside the reference's runs of the method it varies.
reference_method="${prefix:-}$method"
method="$reference_method$suffix"
protocol="${PROTOCOL:-reference}"
bin="${SIM_BRIDGE:-target/release/sim-bridge}"
[ -x "$bin" ] || cargo build --release -p sim-bridge
mkdir -p "results/$env_id"
run() {  # BASE SEED [--agent-seed A]
  local base="$1" seed="$2"; shift 2
  if [ -f "$base.log" ] && grep -q '^CSV: ' "$base.log"; then
    echo "$base: done, skipped"
    return
  fi
  "$bin" run --env "$env_id" --seed "$seed" "$@" --protocol "$protocol" --kernel "$kernel" "${dkl[@]}" "${extra[@]}" --quiet \
    --csv "$base.csv" > "$base.log" 2>&1 || { echo "$base: failed, see $base.log"; exit 1; }
  tail -n 3 "$base.log"
}
if [ -n "${AGENT_SEEDS:-}" ]; then
  mkdir -p "results/$env_id/draws"
  for seed in "$@"; do
    for agent in $AGENT_SEEDS; do
      run "results/$env_id/draws/gpmpc_${method}_${protocol}_${seed}_agent${agent}" "$seed" --agent-seed "$agent"
    done
  done
  exit 0
fi
for seed in "$@"; do
  run "results/$env_id/gpmpc_${method}_${protocol}_${seed}" "$seed"
done
"$bin" plot --env "$env_id" --methods "$reference_method" --out "results/$env_id/gpmpc_${method}_${protocol}.png" \
  --runs results/"$env_id"/gpmpc_"${method}"_"${protocol}"_*.csv
