#!/bin/sh
# runs lines of jobs.txt: NAME TASK MODE SEED FIELDS... (200 episodes, in /work/jobB, under the cpuA lock)
OUT=/work/runs/s10/wait
while read NAME TASK MODE SEED FIELDS; do
  [ -f $OUT/$NAME.json ] && continue
  cd /work/jobB && OMP_NUM_THREADS=1 PYTHONPATH=/work/jobB flock /work/runs/cpuA.lock /work/main/.venv/bin/python /work/runs/s10/sweep.py $OUT/$NAME.json $TASK $MODE 200 $SEED $FIELDS > $OUT/$NAME.log 2>&1
  echo "$NAME rc=$? $(date +%T)" >> $OUT/progress.log
done < $OUT/jobs.txt
echo "QUEUE DONE $(date +%T)" >> $OUT/progress.log
