#!/bin/sh
# Prints the expert's census tables of docs/safety_filter.md ("Item 5: the expert's left turn"); run from the repository root.
D=docs/results/census
${PYTHON:-python} -m benchmarks.collision_census table \
  "expert:before, seeds 20000=$D/now/expert.json" "expert:after, seeds 20000=$D/expert/after_20000.json" \
  "expert:before, fresh 910000=$D/expert/before_910000.json" "expert:after, fresh 910000=$D/expert/after_910000.json"
${PYTHON:-python} -m benchmarks.collision_census table \
  "expert (5 Hz):before, seeds 20000=$D/expert/before_20000_5hz.json" "expert (5 Hz):after, seeds 20000=$D/expert/after_20000_5hz.json"
