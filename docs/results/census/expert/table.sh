#!/bin/sh
# Prints the expert's census tables of docs/safety_filter.md ("Item 5: the expert's left turn"); run from the repository root.
D=docs/results/census
${PYTHON:-python} -m benchmarks.collision_census table \
  "expert:before, seeds 20000=$D/now/expert.json" "expert:after, seeds 20000=$D/expert/after_20000.json" \
  "expert:before, fresh 910000=$D/expert/before_910000.json" "expert:after, fresh 910000=$D/expert/after_910000.json"
${PYTHON:-python} -m benchmarks.collision_census table \
  "expert (5 Hz):before, seeds 20000=$D/expert/before_20000_5hz.json" "expert (5 Hz):after, seeds 20000=$D/expert/after_20000_5hz.json"
${PYTHON:-python} -m benchmarks.collision_census table \
  "expert:main 1cbd1bb, seeds 20000=$D/expert/main_1cbd1bb_20000.json" "expert:fix 67e8fe6, seeds 20000=$D/expert/fix_67e8fe6_20000.json" \
  "expert:main 1cbd1bb, fresh 910000=$D/expert/main_1cbd1bb_910000.json" "expert:fix 67e8fe6, fresh 910000=$D/expert/fix_67e8fe6_910000.json"
