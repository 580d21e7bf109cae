#!/bin/sh
# Prints the session-8 census table of docs/safety_filter.md ("Clearing rows and the Pareto search"); run from the
# repository root. before = after/ (89de42c, reproduced on main 94a784b: main_check/), clearing = 64f7669 (clearing
# rows and the keep-moving rule alone), session8 = cb58881 (with the Pareto search of the soft stage).
D=docs/results/census
args=""
for t in left straight right; do
  for m in usdc direct; do
    args="$args model_$m:before=$D/after/${t}_model_$m.json"
    [ -f $D/clearing/${t}_model_$m.json ] && args="$args model_$m:clearing=$D/clearing/${t}_model_$m.json"
    [ -f $D/session8/${t}_model_$m.json ] && args="$args model_$m:session8=$D/session8/${t}_model_$m.json"
  done
done
${PYTHON:-python} -m benchmarks.collision_census table $args | sed 's/model_usdc/model `usdc`/; s/model_direct/model `direct`/'
