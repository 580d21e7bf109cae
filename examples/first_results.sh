#!/usr/bin/env bash
# The recipe behind docs/results/: train USDC (filter on) and DSAC on the intersection for one seed, evaluate both
# (and Dir-CBF, USDC w/o filter at test time) with 200 episodes per task at 10 Hz, and draw the learning curves.
# Usage: bash examples/first_results.sh [STEPS] [SEED]     (run from the repository root; resumable per method:
# rl-zoo3 saves checkpoints every --save-freq steps, pass -i logs/<algo>/<run>/rl_model_<N>_steps.zip to go on)
set -euo pipefail
STEPS=${1:-100000}
SEED=${2:-0}
OUT=docs/results
mkdir -p "$OUT" logs
for name in usdc dsac; do
  nohup python -m sb3_usdc.baselines "$name" --seed "$SEED" --steps "$STEPS" -f logs --save-freq 10000 \
      --eval-freq -1 > "logs/train_${name}_s${SEED}.log" 2>&1
done
usdc_zip=$(ls -d logs/usdc/sb3_usdc-Intersection-v0_* | tail -n 1)/sb3_usdc-Intersection-v0.zip
dsac_zip=$(ls -d logs/dsac/sb3_usdc-Intersection-v0_* | tail -n 1)/sb3_usdc-Intersection-v0.zip
python -m sb3_usdc.evaluate "$usdc_zip" --algo usdc --filter-mode usdc --name USDC --out "$OUT/usdc_s${SEED}"
python -m sb3_usdc.evaluate "$usdc_zip" --algo usdc --filter-mode direct --name Dir-CBF --out "$OUT/dircbf_s${SEED}"
python -m sb3_usdc.evaluate "$usdc_zip" --algo usdc --filter-mode off --name "USDC (filter off at test)" --out "$OUT/usdc_off_s${SEED}"
python -m sb3_usdc.evaluate "$dsac_zip" --algo dsac --filter-mode off --name DSAC --out "$OUT/dsac_s${SEED}"
python -m sb3_usdc.evaluate --table "$OUT"/*_s"${SEED}".json | tee "$OUT/table_s${SEED}.md"
python -m sb3_usdc.plots curves "$(dirname "$usdc_zip")" --out "$OUT/curves_usdc_s${SEED}.png"
python -m sb3_usdc.plots curves "$(dirname "$dsac_zip")" --out "$OUT/curves_dsac_s${SEED}.png"
