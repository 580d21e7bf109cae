#!/bin/sh
# Prints the census table of docs/safety_filter.md ("Collision census"); run from the repository root.
D=docs/results/census
T="left straight right"
args=""
for t in $T; do
  args="$args model_usdc:before=$D/before/${t}_model_usdc.json model_usdc:after=$D/after/${t}_model_usdc.json"
done
for t in $T; do
  args="$args model_direct:before=$D/before/${t}_model_direct.json model_direct:after=$D/after/${t}_model_direct.json"
done
${PYTHON:-python} -m benchmarks.collision_census table $args \
  "never-yield_direct:before=$D/before/never_yield_direct.json" "never-yield_direct:after=$D/after/never_yield_direct.json" \
  "model_off:filter-independent=$D/now/model_off.json" "expert:filter-independent=$D/now/expert.json" \
  "never-yield:filter-independent=$D/now/never_yield.json" "stop-anywhere:filter-independent=$D/now/stop_anywhere.json" \
  | sed 's/model_usdc/model `usdc`/; s/model_direct/model `direct`/; s/never-yield_direct/never-yield `direct`/; s/model_off/model `off`/'
