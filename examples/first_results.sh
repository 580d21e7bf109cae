#!/usr/bin/env bash
# The recipe behind docs/results/first_100k/: train USDC (filter on) and DSAC on the intersection for one seed, one
# process per core, evaluate both (and Dir-CBF, USDC with the filter off at test time) with 200 episodes per task at
# 10 Hz, and draw the learning curves.
#
# Usage: bash examples/first_results.sh [STEPS] [SEED] [OUT]     (from the repository root, after the README install)
# EPISODES=N sets the test episodes per task (default 200, as in the paper), e.g. for a quick check of the recipe.
#
# Budget choices (docs/results/first_100k/README.md says how they were chosen): MlpPolicy [128, 128] for both methods
# (the AttentionPolicy of dsac.yml costs 150-220 ms per update here, 4-6x the MLP) and half an update per
# environment step (train_freq 2, gradient_steps 1); everything else is hyperparams/usdc.yml and dsac.yml (since
# session 15 usdc.yml is the from-scratch recipe: filter without the vote, intervention cost; docs/results/scratch/).
# Resumable: rl-zoo3 saves a checkpoint every 10k steps; pass -i logs/<algo>/<run>/rl_model_<N>_steps.zip to go on.
set -euo pipefail
STEPS=${1:-100000}
SEED=${2:-0}
OUT=${3:-docs/results/first_100k}
EPISODES=${EPISODES:-200}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
mkdir -p "$OUT" logs

train() {  # $1: baseline name
  python -m sb3_usdc.baselines "$1" --seed "$SEED" --steps "$STEPS" -f logs --save-freq 10000 --eval-freq -1 \
    --num-threads 1 --hyperparams policy:"'MlpPolicy'" policy_kwargs:"dict(net_arch=[128, 128])" train_freq:2 \
    gradient_steps:1 > "logs/train_$1_s${SEED}.log" 2>&1
}
latest_zip() {  # $1: algo
  echo "$(ls -d logs/"$1"/sb3_usdc-Intersection-v0_* | sort -t_ -k3 -n | tail -n 1)/sb3_usdc-Intersection-v0.zip"
}
evaluate() {  # $1: zip, $2: algo, $3: filter mode, $4: name, $5: output stem, $6...: more evaluate arguments
  python -m sb3_usdc.evaluate "$1" --algo "$2" --filter-mode "$3" --name "$4" --out "$OUT/$5_s${SEED}" --episodes "$EPISODES" --no-progress \
    "${@:6}" > "$OUT/$5_s${SEED}.log" 2>&1
}

(train dsac && evaluate "$(latest_zip dsac)" dsac off DSAC dsac) &
train usdc
usdc_zip=$(latest_zip usdc)
evaluate "$usdc_zip" usdc usdc USDC usdc --filter-config '{"vote": false}' &  # the filter of hyperparams/usdc.yml
evaluate "$usdc_zip" usdc direct Dir-CBF dircbf
wait
evaluate "$usdc_zip" usdc off "USDC (filter off at test)" usdc_off
python -m sb3_usdc.evaluate --table "$OUT"/*_s"${SEED}".json | tee "$OUT/table_s${SEED}.md"
python -m sb3_usdc.plots curves "$(dirname "$usdc_zip")" --out "$OUT/curves_usdc_s${SEED}.png"
python -m sb3_usdc.plots curves "$(dirname "$(latest_zip dsac)")" --out "$OUT/curves_dsac_s${SEED}.png"
