#!/bin/sh
# queue_seed.sh WORKTREE OUTDIR SEED : runs OUTDIR/jobs.txt lines (NAME ARGS...), 200 episodes from SEED, skipping existing JSONs
WT=$1; OUT=$2; SEED=$3
while read NAME ARGS; do
  [ -f $OUT/$NAME.json ] && continue
  /work/runs/census.sh $WT $OUT $SEED 200 $NAME $ARGS
done < $OUT/jobs.txt
echo "QUEUE DONE $(date +%T)" >> $OUT/progress.log
