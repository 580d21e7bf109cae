#!/bin/sh
# one lock acquisition: before (1cbd1bb) and after (HEAD of h22) side by side
set -x
OUT=/tmp/h22/bench_$(date +%H%M)
mkdir -p $OUT
rm -rf /tmp/h22/snap /tmp/h22/before && mkdir -p /tmp/h22/snap /tmp/h22/before
git -C /work/wt_h22 rev-parse HEAD > $OUT/commit.txt
git -C /work/wt_h22 archive HEAD | tar -x -C /tmp/h22/snap
git -C /work/wt_h22 archive 1cbd1bb | tar -x -C /tmp/h22/before
export OMP_NUM_THREADS=1
PY=/work/main/.venv/bin/python
uptime > $OUT/load.txt
cd /tmp/h22/snap
PYTHONPATH=/tmp/h22/snap $PY benchmarks/speed_targets.py --before /tmp/h22/before --rounds 9 --updates 20 --learn-rounds 3 --learn-steps 100 > $OUT/speed_targets.txt 2>&1
uptime >> $OUT/load.txt
cd /tmp/h22/before && PYTHONPATH=/tmp/h22/before $PY benchmarks/learn_profile.py --steps 300 --warmup 300 > $OUT/profile_before.txt 2>&1
uptime >> $OUT/load.txt
cd /tmp/h22/snap && PYTHONPATH=/tmp/h22/snap $PY benchmarks/learn_profile.py --steps 300 --warmup 300 > $OUT/profile_after.txt 2>&1
uptime >> $OUT/load.txt
cd /tmp/h22/snap && PYTHONPATH=/tmp/h22/snap $PY benchmarks/qp_speed.py --scenes 300 --repeats 20 --pair daqp > $OUT/qp_speed.txt 2>&1
uptime >> $OUT/load.txt
cd /tmp/h22/before && PYTHONPATH=/tmp/h22/before timeout 600 $PY -m pytest -q -p no:cacheprovider tests/test_golden_behaviour.py > $OUT/golden_before.txt 2>&1
cd /tmp/h22/snap && PYTHONPATH=/tmp/h22/snap timeout 600 $PY -m pytest -q -p no:cacheprovider tests/test_golden_behaviour.py > $OUT/golden_after.txt 2>&1
uptime >> $OUT/load.txt
cd /tmp/h22/snap && PYTHONPATH=/tmp/h22/snap timeout 900 $PY -m pytest -q -p no:cacheprovider > $OUT/suite_after.txt 2>&1
uptime >> $OUT/load.txt
echo done > $OUT/DONE
